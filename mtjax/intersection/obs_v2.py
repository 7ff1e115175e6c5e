"""Observation v2 of one deciding RV: who leads each movement, what the junction serves, who arrives when.

Beyond Wang et al.'s vector (``obs.py``, kept as the ``paper`` variant), the
policy sees what the reservation and the phase rule act on. Per movement
``m`` of the ego's junction, rotated so slot 0 is the ego's own movement
(``k`` holds ``(ego + k) mod 8``), 8 features:

* ``count``: vehicles approaching within ``queue_zone_m``, ``min(n, queue_cap) / queue_cap``;
* ``wait``: their mean halted seconds, ``min(s, wait_cap_s) / wait_cap_s``;
* ``head_rv`` / ``head_hv``: the vehicle nearest the line is an RV / an HV (an HV cannot be held);
* ``eta``: the earliest arrival at the line, ``min(dist / max(speed, 1), eta_cap_s) / eta_cap_s`` (1: none);
* ``inside``: a vehicle of the movement is inside the junction;
* ``served``: the junction's current phase serves it;
* ``conflict``: it conflicts with the ego's movement.

Then 5 ego features: speed ``/ vmax``, distance ``/ zone`` (both clipped to 1),
its own halted seconds ``/ wait_cap_s``, seconds since the junction's phase
changed ``/ phase_cap_s``, and its exit segment's occupancy (0..1). ``8 * 8 + 5
= 69`` values in [0, 1]. Pure and jittable; rows are padded with a mask.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp

__all__ = ["V2Config", "v2_dim", "observe_v2", "N_MOVEMENTS", "SERVED_SLOT"]

N_MOVEMENTS = 8
_PER_MOVEMENT = 8
SERVED_SLOT = 6  # index of ``served`` among a movement's features (slot 0 = the ego's movement)


@dataclass(frozen=True)
class V2Config:
    """Normalisation caps (static): vehicles, seconds, metres."""

    queue_cap: float = 20.0
    wait_cap_s: float = 120.0
    eta_cap_s: float = 30.0
    phase_cap_s: float = 60.0
    queue_zone_m: float = 100.0


def v2_dim(config: V2Config = V2Config()) -> int:
    """Length of one v2 observation: per-movement features for the 8 movements, then 5 ego features."""
    return N_MOVEMENTS * _PER_MOVEMENT + 5


def observe_v2(
    jn: jax.Array, move: jax.Array, dist: jax.Array, speed: jax.Array, wait: jax.Array, is_rv: jax.Array,
    valid: jax.Array, served: jax.Array, since_s: jax.Array, conflicts: jax.Array, ego_row: jax.Array,
    ego_zone_m: jax.Array, ego_vmax: jax.Array, ego_exit_occ: jax.Array, *, config: V2Config = V2Config(),
) -> jax.Array:
    """Observations of ``A`` deciding RVs.

    Args:
      jn, move: ``(R,) int32`` junction and movement (-1: a right or U-turn) of every vehicle near or inside
        a controlled junction; dist: ``(R,) float32`` metres to the line (negative inside); speed ``(R,)`` m/s;
        wait ``(R,)`` halted s on the approach; is_rv, valid: ``(R,) bool`` (padding rows invalid).
      served: ``(J, 8) bool`` the current phase's movements; since_s: ``(J,) float32`` seconds it has been served.
      conflicts: ``(J, 8, 8) bool`` movement conflicts.
      ego_row: ``(A,) int32`` rows of the deciding RVs; ego_zone_m, ego_vmax, ego_exit_occ: ``(A,) float32``.

    Returns:
      ``(A, v2_dim(config)) float32``.
    """
    n_j = served.shape[0]
    n_keys = n_j * N_MOVEMENTS
    ok = valid & (move >= 0) & (move < N_MOVEMENTS) & (jn >= 0)
    key = jnp.where(ok, jn * N_MOVEMENTS + jnp.clip(move, 0, N_MOVEMENTS - 1), n_keys)
    appr = ok & (dist >= 0.0)
    queued = appr & (dist <= config.queue_zone_m)
    seg = lambda x: jax.ops.segment_sum(x, key, num_segments=n_keys + 1)[:n_keys]  # noqa: E731
    count = seg(queued.astype(jnp.float32))
    wait_sum = seg(jnp.where(queued, wait, 0.0).astype(jnp.float32))
    inside = seg((ok & (dist < 0.0)).astype(jnp.float32)) > 0
    big = jnp.float32(1e9)
    d_appr = jnp.where(appr, dist, big)
    nearest = jax.ops.segment_min(d_appr, key, num_segments=n_keys + 1)[:n_keys]
    is_head = appr & (d_appr <= nearest[jnp.minimum(key, n_keys - 1)]) & (key < n_keys)
    head_rv = seg((is_head & is_rv).astype(jnp.float32)) > 0
    head_hv = seg((is_head & ~is_rv).astype(jnp.float32)) > 0
    eta = jnp.where(appr, dist / jnp.maximum(speed, 1.0), big)
    first = jax.ops.segment_min(eta, key, num_segments=n_keys + 1)[:n_keys]

    per = jnp.stack([
        jnp.minimum(count, config.queue_cap) / config.queue_cap,
        jnp.minimum(wait_sum / jnp.maximum(count, 1.0), config.wait_cap_s) / config.wait_cap_s,
        head_rv.astype(jnp.float32),
        head_hv.astype(jnp.float32),
        jnp.minimum(first, config.eta_cap_s) / config.eta_cap_s,
        inside.astype(jnp.float32),
        served.reshape(-1).astype(jnp.float32),
        jnp.zeros(n_keys, jnp.float32),  # conflict with the ego: filled per ego below
    ], axis=-1).reshape(n_j, N_MOVEMENTS, _PER_MOVEMENT)  # fmt: skip

    ej = jnp.clip(jn[ego_row], 0, n_j - 1)
    em = jnp.clip(move[ego_row], 0, N_MOVEMENTS - 1)
    order = (jnp.arange(N_MOVEMENTS, dtype=jnp.int32)[None, :] + em[:, None]) % N_MOVEMENTS  # (A, 8)
    feats = per[ej[:, None], order]  # (A, 8, F)
    conflict = conflicts[ej[:, None], em[:, None], order].astype(jnp.float32)
    feats = feats.at[:, :, _PER_MOVEMENT - 1].set(conflict)
    ego = jnp.stack([
        jnp.clip(speed[ego_row] / jnp.maximum(ego_vmax, 1.0), 0.0, 1.0),
        jnp.clip(dist[ego_row] / jnp.maximum(ego_zone_m, 1.0), 0.0, 1.0),
        jnp.minimum(wait[ego_row], config.wait_cap_s) / config.wait_cap_s,
        jnp.minimum(since_s[ej], config.phase_cap_s) / config.phase_cap_s,
        jnp.clip(ego_exit_occ, 0.0, 1.0),
    ], axis=-1)  # fmt: skip
    return jnp.concatenate([feats.reshape(ego_row.shape[0], -1), ego], axis=-1).astype(jnp.float32)
