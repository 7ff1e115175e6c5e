"""The fits' batched small solve against numpy and jnp.linalg.solve."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mtjax.forecast.linsolve import lu_solve_batched


def _systems(seed: int, batch: tuple[int, ...], k: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    a = rng.normal(size=batch + (k, k)).astype(np.float32) + 3 * np.eye(k, dtype=np.float32)
    a[..., 0, 0] = 0.0  # the first pivot is 0: solved only with row exchanges
    return a, rng.normal(size=batch + (k, m)).astype(np.float32)


@pytest.mark.parametrize("batch,k,m", [((), 1, 1), ((7,), 3, 1), ((5, 2), 6, 2), ((40,), 11, 1)])
def test_lu_solve_batched__matches_numpy_and_jnp_linalg_solve_bit_for_bit(batch, k, m):
    if k == 1:
        a, b = np.full(batch + (1, 1), 2.0, np.float32), np.full(batch + (1, 1), 3.0, np.float32)
    else:
        a, b = _systems(k, batch, k, m)
    got = np.asarray(jax.jit(lu_solve_batched)(a, b))
    np.testing.assert_allclose(got, np.linalg.solve(a.astype(np.float64), b.astype(np.float64)), rtol=2e-4, atol=2e-5)
    np.testing.assert_array_equal(got, np.asarray(jax.jit(jnp.linalg.solve)(a, b)))  # the same primitives


def test_lu_solve_batched__works_under_vmap_over_a_leading_batch_axis():
    a, b = _systems(3, (4, 9), 5, 1)
    np.testing.assert_array_equal(np.asarray(jax.jit(jax.vmap(lu_solve_batched))(a, b)),
                                  np.asarray(jax.jit(lu_solve_batched)(a, b)))
