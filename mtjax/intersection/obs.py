"""Fixed-length Stop/Go observation of one RV at a junction (Wang et al. 2023).

``o = concat_j <l_j, w_j>  ++  concat_j m_j  ++  <d>`` over the ``J = 8``
movement directions ``j = 2 * approach + turn`` (turn 0 straight, 1 left; the
layout of ``sumo_shell.junctions``):

* ``l_j``: queue length, vehicles queued for direction ``j``, ``min(n, queue_cap) / queue_cap``;
* ``w_j``: their average waiting time, ``min(mean_s, wait_cap_s) / wait_cap_s``;
* ``m_j``: ``(n_cells,)`` occupancy of direction ``j``'s internal lanes, cell
  ``k`` is 1 if a vehicle's fraction along the internal path lies in
  ``[k / n_cells, (k + 1) / n_cells)``;
* ``d``: the ego's distance to the entrance line, ``min(dist_m, zone_m) / zone_m``.

Directions are rotated relative to the ego's own movement: feature slot
``k`` holds direction ``(ego_dir + k) mod 8``, so slot 0 is always the ego's
own direction and one shared policy serves every approach. Absent movements
(a 3-way junction) read as zeros. All functions are pure and jittable; batch
over deciding RVs with ``jax.vmap`` or ``observe_fleet``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp

__all__ = [
    "N_DIRECTIONS",
    "ObsConfig",
    "JunctionTraffic",
    "obs_dim",
    "direction_features",
    "encode",
    "observe",
    "observe_fleet",
    "ego_direction_wait",
    "conflicting_wait",
]

N_DIRECTIONS = 8


@dataclass(frozen=True)
class ObsConfig:
    """Normalisation caps (static).

    Attributes:
      queue_cap: vehicles; a queue this long or longer reads 1.
      wait_cap_s: seconds; an average wait this long or longer reads 1.
      zone_m: metres; the coordination zone, an ego this far or farther reads 1.
      n_cells: occupancy cells per direction.
    """

    queue_cap: float = 20.0
    wait_cap_s: float = 120.0
    zone_m: float = 75.0
    n_cells: int = 10


class JunctionTraffic(NamedTuple):
    """What is at one junction, padded on the host; entries with a false mask are ignored.

    Direction indices outside ``[0, 8)`` (a right turn, say) are ignored too.
    """

    queue_dir: jax.Array  # (n_queue,) int32, direction of each queued vehicle
    queue_wait_s: jax.Array  # (n_queue,) float32, seconds each has waited
    queue_mask: jax.Array  # (n_queue,) bool
    inner_dir: jax.Array  # (n_inner,) int32, direction of each vehicle inside the junction
    inner_frac: jax.Array  # (n_inner,) float32 in [0, 1], fraction along its internal path
    inner_mask: jax.Array  # (n_inner,) bool
    movement_mask: jax.Array  # (8,) bool, direction exists at this junction


def obs_dim(config: ObsConfig = ObsConfig()) -> int:
    """Length of one observation: ``2 * 8 + 8 * n_cells + 1``."""
    return 2 * N_DIRECTIONS + N_DIRECTIONS * config.n_cells + 1


def direction_features(traffic: JunctionTraffic, *, config: ObsConfig = ObsConfig()):
    """Per-direction features in junction order (not rotated).

    Returns:
      queue: ``(8,) float32`` in [0, 1]; wait: ``(8,) float32`` in [0, 1];
      occupancy: ``(8, n_cells) float32`` in {0, 1}. Absent directions are 0.
    """
    n_cells = config.n_cells
    qd = traffic.queue_dir.astype(jnp.int32)
    q_ok = traffic.queue_mask & (qd >= 0) & (qd < N_DIRECTIONS)
    q_seg = jnp.where(q_ok, qd, N_DIRECTIONS)  # invalid rows go to a spare segment
    count = jax.ops.segment_sum(q_ok.astype(jnp.float32), q_seg, num_segments=N_DIRECTIONS + 1)[:N_DIRECTIONS]
    wait_sum = jax.ops.segment_sum(
        jnp.where(q_ok, traffic.queue_wait_s, 0.0).astype(jnp.float32), q_seg, num_segments=N_DIRECTIONS + 1
    )[:N_DIRECTIONS]
    mean_wait = wait_sum / jnp.maximum(count, 1.0)
    queue = jnp.minimum(count, config.queue_cap) / config.queue_cap
    wait = jnp.minimum(mean_wait, config.wait_cap_s) / config.wait_cap_s

    idr = traffic.inner_dir.astype(jnp.int32)
    i_ok = traffic.inner_mask & (idr >= 0) & (idr < N_DIRECTIONS)
    cell = jnp.clip(jnp.floor(traffic.inner_frac * n_cells).astype(jnp.int32), 0, n_cells - 1)
    flat = jnp.where(i_ok, idr * n_cells + cell, N_DIRECTIONS * n_cells)
    hits = jax.ops.segment_sum(i_ok.astype(jnp.float32), flat, num_segments=N_DIRECTIONS * n_cells + 1)
    occupancy = jnp.minimum(hits[: N_DIRECTIONS * n_cells], 1.0).reshape(N_DIRECTIONS, n_cells)

    present = traffic.movement_mask.astype(jnp.float32)
    return queue * present, wait * present, occupancy * present[:, None]


def encode(
    queue: jax.Array, wait: jax.Array, occupancy: jax.Array, ego_dir: jax.Array, ego_dist_m: jax.Array, *,
    config: ObsConfig = ObsConfig(),
) -> jax.Array:
    """Rotates junction-order features to the ego's direction and concatenates them.

    Args:
      queue, wait: ``(8,) float32``; occupancy: ``(8, n_cells) float32`` (from
        ``direction_features``).
      ego_dir: ``() int32`` in [0, 8), the ego's movement.
      ego_dist_m: ``() float32``, metres to the entrance line.

    Returns:
      ``(obs_dim(config),) float32``.
    """
    order = (jnp.arange(N_DIRECTIONS, dtype=jnp.int32) + jnp.asarray(ego_dir, jnp.int32)) % N_DIRECTIONS
    lw = jnp.stack([queue[order], wait[order]], axis=-1).reshape(-1)
    occ = occupancy[order].reshape(-1)
    d = jnp.clip(jnp.asarray(ego_dist_m, jnp.float32), 0.0, config.zone_m) / config.zone_m
    return jnp.concatenate([lw, occ, d[None]]).astype(jnp.float32)


def observe(traffic: JunctionTraffic, ego_dir, ego_dist_m, *, config: ObsConfig = ObsConfig()) -> jax.Array:
    """One RV's observation, ``(obs_dim(config),) float32``; vmap over RVs of one junction."""
    queue, wait, occ = direction_features(traffic, config=config)
    return encode(queue, wait, occ, ego_dir, ego_dist_m, config=config)


def observe_fleet(
    traffic: JunctionTraffic, ego_junction: jax.Array, ego_dir: jax.Array, ego_dist_m: jax.Array, *,
    config: ObsConfig = ObsConfig(),
) -> jax.Array:
    """Observations of many deciding RVs at many junctions in one call.

    Features are computed once per junction, then gathered per RV.

    Args:
      traffic: ``JunctionTraffic`` with a leading junction axis ``(n_junctions, ...)``.
      ego_junction: ``(n_rv,) int32`` junction of each RV (padding may use 0).
      ego_dir: ``(n_rv,) int32`` its movement; ego_dist_m: ``(n_rv,) float32`` metres.

    Returns:
      ``(n_rv, obs_dim(config)) float32``.
    """
    queue, wait, occ = jax.vmap(lambda t: direction_features(t, config=config))(traffic)
    j = jnp.asarray(ego_junction, jnp.int32)
    return jax.vmap(lambda q, w, o, e, d: encode(q, w, o, e, d, config=config))(queue[j], wait[j], occ[j], ego_dir, ego_dist_m)


def ego_direction_wait(obs: jax.Array) -> jax.Array:
    """The normalised average wait ``w`` of the ego's own direction, read from observations ``(..., obs_dim)``."""
    return obs[..., 1]


def conflicting_wait(obs: jax.Array, conflict_row: jax.Array, ego_dir: jax.Array) -> jax.Array:
    """The longest normalised wait among directions conflicting with the ego's.

    Args:
      obs: ``(n, obs_dim)`` observations (slot ``k`` = direction ``(ego_dir + k) mod 8``).
      conflict_row: ``(n, 8) bool`` conflicts of each ego's direction, junction order.
      ego_dir: ``(n,) int32``.

    Returns:
      ``(n,) float32`` in [0, 1]; 0 where nothing conflicts.
    """
    order = (jnp.asarray(ego_dir, jnp.int32)[:, None] + jnp.arange(N_DIRECTIONS, dtype=jnp.int32)[None, :]) % N_DIRECTIONS
    rotated = jnp.take_along_axis(jnp.asarray(conflict_row, bool), order, axis=1)
    waits = obs[:, 1 : 2 * N_DIRECTIONS : 2]
    return jnp.max(jnp.where(rotated, waits, 0.0), axis=1)
