"""Stable orderings that avoid XLA's comparator sort with a payload on CPU.

On XLA:CPU a sort that carries a second array (what ``jnp.argsort`` and
``jnp.lexsort`` lower to) runs about 5x slower than sorting one int32 array
alone (measured 2.7 against 0.5 ms for 6,721 entries on this 2-core machine).
These helpers give the same indices as ``jnp.argsort(..., stable=True)``:

- :func:`argsort_nonneg`: non-negative int32 keys, packed with their index
  into one int32 and sorted alone where the keys are small enough (checked at
  run time), else the ordinary stable argsort;
- :func:`lexsort_nonneg`: ``jnp.lexsort`` of non-negative int32 keys as one
  such stable pass per key, least significant first (a radix sort);
- :func:`true_first`: the stable partition ``argsort(~mask, stable=True)``
  from a prefix sum, no sort at all.

Both are pure, jittable and work under ``vmap``.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp

__all__ = ["argsort_nonneg", "lexsort_nonneg", "true_first"]


def argsort_nonneg(key: jnp.ndarray) -> jnp.ndarray:
    """``(V,) int32`` stable argsort of ``(V,) int32`` keys ``>= 0`` (ties in index order).

    Where every key is below ``2^31 / 2^b`` (``b`` bits hold an index below ``V``) the keys
    and indices are packed into one int32 and sorted alone; otherwise (or for a negative
    key) it falls back to ``jnp.argsort(key, stable=True)``. Either way the result is that.
    """
    key = jnp.asarray(key, jnp.int32)
    if key.ndim != 1:
        raise ValueError(f"key must be 1-D, got shape {key.shape}")
    v = key.shape[0]
    if v <= 1:
        return jnp.zeros((v,), jnp.int32)
    bits = int(v - 1).bit_length()
    if bits >= 31:
        return jnp.argsort(key, stable=True).astype(jnp.int32)
    limit = 1 << (31 - bits)
    idx = jnp.arange(v, dtype=jnp.int32)

    def packed(k):
        return jnp.sort((k << bits) | idx) & ((1 << bits) - 1)

    def general(k):
        return jnp.argsort(k, stable=True).astype(jnp.int32)

    fits = (jnp.max(key) < limit) & (jnp.min(key) >= 0)
    return jax.lax.cond(fits, packed, general, key)


def lexsort_nonneg(keys: Sequence[jnp.ndarray]) -> jnp.ndarray:
    """``(V,) int32`` indices sorting by ``keys`` as ``jnp.lexsort(keys)`` does (the last key is the primary one).

    One stable :func:`argsort_nonneg` pass per key, least significant first: each pass packs
    where its key is small enough (an index needs ``ceil(log2 V)`` bits), else takes the
    ordinary stable argsort, so the result is always ``jnp.lexsort``'s for keys ``>= 0``.
    """
    keys = [jnp.asarray(k, jnp.int32) for k in keys]
    if not keys:
        raise ValueError("lexsort_nonneg needs at least one key")
    v = keys[0].shape
    if len(v) != 1 or any(k.shape != v for k in keys):
        raise ValueError(f"keys must be 1-D and of one length, got shapes {[k.shape for k in keys]}")
    perm = jnp.arange(v[0], dtype=jnp.int32)
    for k in keys:
        perm = perm[argsort_nonneg(k[perm])]
    return perm


def true_first(mask: jnp.ndarray) -> jnp.ndarray:
    """``(V,) int32`` indices of the True entries in order, then the False ones in order.

    The same as ``jnp.argsort(~mask, stable=True)``, from one prefix sum and one scatter.
    """
    mask = jnp.asarray(mask, bool)
    if mask.ndim != 1:
        raise ValueError(f"mask must be 1-D, got shape {mask.shape}")
    v = mask.shape[0]
    m = mask.astype(jnp.int32)
    n_true = jnp.sum(m)
    before_true = jnp.cumsum(m) - m  # True entries before this one
    before_false = jnp.arange(v, dtype=jnp.int32) - before_true  # False entries before this one
    pos = jnp.where(mask, before_true, n_true + before_false)
    return jnp.zeros((v,), jnp.int32).at[pos].set(jnp.arange(v, dtype=jnp.int32), unique_indices=True)
