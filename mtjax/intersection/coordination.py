"""The coordination mechanism: a Go is executed only if no conflicting movement holds the junction.

Deciding RVs are taken in the order given (the host sorts them by distance
to the entrance line, nearest first). A Go whose direction conflicts with a
direction already occupied at its junction (a vehicle inside, an RV granted
earlier and not yet through, or an RV granted earlier in this same call) is
overridden to Stop and flagged, so the reward's ``p_c`` can punish it. Pure
and jittable (a ``lax.scan`` over the padded deciders).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mtjax.intersection.reward import GO, STOP

__all__ = ["coordinate"]


def coordinate(
    conflicts: jax.Array, occupied: jax.Array, ego_junction: jax.Array, ego_dir: jax.Array, action: jax.Array,
    mask: jax.Array,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Executes Stop/Go choices without conflicts.

    Args:
      conflicts: ``(n_junctions, 8, 8) bool`` movement conflict matrices.
      occupied: ``(n_junctions, 8) bool`` directions holding each junction now.
      ego_junction, ego_dir: ``(n,) int32``; action: ``(n,) int32`` chosen (0 Stop, 1 Go).
      mask: ``(n,) bool`` real rows (padding rows never change ``occupied``).

    Returns:
      ``executed (n,) int32``, ``conflicted (n,) bool`` (a Go overridden),
      ``occupied (n_junctions, 8) bool`` after the granted Gos.
    """

    def one(occ, row):
        j, d, a, m = row
        clash = jnp.any(conflicts[j, d] & occ[j])
        go = m & (a == GO)
        granted = go & ~clash
        occ = occ.at[j, d].set(occ[j, d] | granted)
        return occ, (jnp.where(granted, GO, STOP).astype(jnp.int32), go & clash)

    rows = (
        jnp.asarray(ego_junction, jnp.int32),
        jnp.asarray(ego_dir, jnp.int32),
        jnp.asarray(action, jnp.int32),
        jnp.asarray(mask, bool),
    )
    conflicts = jnp.asarray(conflicts, bool)
    occupied, (executed, conflicted) = jax.lax.scan(one, jnp.asarray(occupied, bool), rows)
    return executed, conflicted, occupied
