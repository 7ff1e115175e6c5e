"""The sort-free / packed orderings against numpy's stable argsort."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mtjax.ordering import argsort_nonneg, lexsort_nonneg, true_first


@pytest.mark.parametrize("v", [0, 1, 2, 7, 300, 3072, 5000])
@pytest.mark.parametrize("high", [3, 1 << 18, 1 << 30])  # many ties; packed; too large to pack (general path)
def test_argsort_nonneg__equals_numpy_stable_argsort(v, high):
    rng = np.random.default_rng(v + high)
    key = rng.integers(0, high, v).astype(np.int32)
    got = np.asarray(jax.jit(argsort_nonneg)(jnp.asarray(key)))
    np.testing.assert_array_equal(got, np.argsort(key, kind="stable"))


def test_argsort_nonneg__negative_keys_take_the_general_path_and_vmap():
    key = np.array([5, -3, 5, 0, -3, 2], np.int32)
    np.testing.assert_array_equal(np.asarray(argsort_nonneg(jnp.asarray(key))), np.argsort(key, kind="stable"))
    rng = np.random.default_rng(1)
    keys = rng.integers(0, 50, (4, 257)).astype(np.int32)
    keys[2, 5] = 1 << 29  # one row too large to pack: vmap runs both branches and picks per row
    got = np.asarray(jax.vmap(argsort_nonneg)(jnp.asarray(keys)))
    np.testing.assert_array_equal(got, np.argsort(keys, axis=1, kind="stable"))
    with pytest.raises(ValueError, match="1-D"):
        argsort_nonneg(jnp.zeros((2, 2), jnp.int32))


@pytest.mark.parametrize("v", [0, 1, 5, 1000])
def test_true_first__equals_stable_argsort_of_not_mask(v):
    rng = np.random.default_rng(v)
    for p in (0.0, 0.1, 0.5, 1.0):
        mask = rng.random(v) < p
        got = np.asarray(jax.jit(true_first)(jnp.asarray(mask)))
        np.testing.assert_array_equal(got, np.argsort(~mask, kind="stable"))
    masks = rng.random((3, 64)) < 0.3
    np.testing.assert_array_equal(np.asarray(jax.vmap(true_first)(jnp.asarray(masks))),
                                  np.argsort(~masks, axis=1, kind="stable"))


@pytest.mark.parametrize("v,high", [(1, 5), (810, 611), (5000, 14160), (3000, 1 << 28)])
def test_lexsort_nonneg__equals_jnp_lexsort(v, high):
    rng = np.random.default_rng(v)
    a, b, c = (rng.integers(0, h, v).astype(np.int32) for h in (high, high, 3))
    got = np.asarray(jax.jit(lambda *k: lexsort_nonneg(k))(a, b, c))
    np.testing.assert_array_equal(got, np.lexsort((a, b, c)))
    np.testing.assert_array_equal(np.asarray(lexsort_nonneg([a])), np.argsort(a, kind="stable"))
    with pytest.raises(ValueError, match="one length"):
        lexsort_nonneg([a, b[:-1]] if v > 1 else [a, np.zeros(2, np.int32)])
    with pytest.raises(ValueError, match="at least one"):
        lexsort_nonneg([])
