"""Batched solves of small dense systems, cheap to trace.

``jnp.linalg.solve`` wraps its LU solve in ``custom_linear_solve`` under
``vmap`` (for its transpose rule), which costs tens of milliseconds to trace
and lower per new shape; the fits call it once per degree group, so it was a
large part of their tracing time. The fits never differentiate through the
solve, so the same LU factorisation and triangular solves are called directly:
the same primitives, the same numbers bit for bit (tested).

Also the fits' shared check of a Huber threshold (:func:`huber_threshold`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["huber_threshold", "lu_solve_batched"]


def lu_solve_batched(a: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """``x`` with ``a @ x = b``: ``a (..., k, k)``, ``b (..., k, m)`` -> ``(..., k, m)``, partial pivoting.

    Not differentiable (use ``jnp.linalg.solve`` where gradients are needed).
    """
    lu, _, perm = jax.lax.linalg.lu(a)
    rows = jnp.take_along_axis(b, perm[..., None], axis=-2)
    y = jax.lax.linalg.triangular_solve(lu, rows, left_side=True, lower=True, unit_diagonal=True)
    return jax.lax.linalg.triangular_solve(lu, y, left_side=True, lower=False)


def huber_threshold(huber: float | jax.Array | None) -> jnp.ndarray:
    """``()`` float32 threshold, an argument of the compiled fit rather than a static one: a threshold
    taken from the data's spread would otherwise compile the fit again for every dataset.

    Raises:
      ValueError: a concrete threshold that is not a positive finite number.
    """
    if huber is None:
        return jnp.zeros((), jnp.float32)
    if not isinstance(huber, jax.core.Tracer):
        value = np.asarray(huber, dtype=np.float64)
        if value.shape != () or not np.isfinite(value) or value <= 0:
            raise ValueError(f"huber must be a positive finite number or None, got {huber!r}")
    return jnp.asarray(huber, jnp.float32)
