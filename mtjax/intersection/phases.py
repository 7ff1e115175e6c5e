"""The ``phase`` rule: max-pressure selection over a junction's conflict-free movement sets.

Each RV-controlled junction serves one *phase* at a time: a maximal set of its
8 movements (``2 * approach + turn``) no two of which conflict
(``phase_sets``). RVs on served movements ask for a Go (granted through the
reservation, ``mtjax.intersection.reservation``); RVs elsewhere are held
unless the reservation finds their Go conflicts with nothing (a permissive
movement).

Per step (``select_phase``) every junction keeps its phase for at least
``min_hold_s``; after that it switches to the phase of highest pressure when
that beats the served one's by ``hysteresis`` (so at once when the served
phase has no demand left: gap-out); after ``max_hold_s`` it switches to the best other
phase with demand. Pressure of a movement is the sum over its vehicles in the
queue zone of ``1 + wait_s / wait_scale_s``.

``phase_sets`` is host-side numpy (static topology); ``movement_pressure`` and
``select_phase`` are pure and jittable, batched over junctions.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["PhaseParams", "PhaseState", "phase_sets", "stack_phase_sets", "movement_pressure", "select_phase", "init_state"]

N_MOVEMENTS = 8


@dataclass(frozen=True)
class PhaseParams:
    """Timing of the phase rule (seconds) and pressure weights."""

    min_hold_s: float = 6.0
    max_hold_s: float = 40.0
    hysteresis: float = 0.3
    wait_scale_s: float = 20.0


class PhaseState(NamedTuple):
    """Per junction: ``phase (J,) int32`` index into its sets, ``since_s (J,) float32`` seconds served."""

    phase: jax.Array
    since_s: jax.Array


def phase_sets(conflicts: np.ndarray, movement_mask: np.ndarray) -> np.ndarray:
    """Every maximal conflict-free set of present movements, ``(P, 8) bool`` (host side).

    Args:
      conflicts: ``(8, 8) bool`` symmetric movement conflicts of one junction.
      movement_mask: ``(8,) bool`` movements present.

    Returns:
      the sets in a fixed order (larger first, then lexicographic); one empty set if no movement exists.
    """
    present = [m for m in range(N_MOVEMENTS) if movement_mask[m]]
    free = []
    for size in range(len(present), 0, -1):
        for combo in combinations(present, size):
            if any(conflicts[a, b] for a, b in combinations(combo, 2)):
                continue
            s = set(combo)
            if any(s < f for f in free):
                continue
            free.append(s)
    if not free:
        return np.zeros((1, N_MOVEMENTS), bool)
    out = np.zeros((len(free), N_MOVEMENTS), bool)
    for k, s in enumerate(free):
        out[k, sorted(s)] = True
    return out


def stack_phase_sets(per_junction: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Pads each junction's sets to a common ``P``: ``sets (J, P, 8) bool``, ``mask (J, P) bool``."""
    p = max((s.shape[0] for s in per_junction), default=1)
    sets = np.zeros((len(per_junction), p, N_MOVEMENTS), bool)
    mask = np.zeros((len(per_junction), p), bool)
    for k, s in enumerate(per_junction):
        sets[k, : s.shape[0]] = s
        mask[k, : s.shape[0]] = True
    return sets, mask


def init_state(n_junctions: int) -> PhaseState:
    """Every junction serving set 0, ``since_s`` 0: ``(J,) int32`` and ``(J,) float32``."""
    return PhaseState(jnp.zeros(n_junctions, jnp.int32), jnp.zeros(n_junctions, jnp.float32))


def movement_pressure(
    junction: jax.Array, direction: jax.Array, wait_s: jax.Array, mask: jax.Array, n_junctions: int, *,
    wait_scale_s: float = 20.0,
) -> jax.Array:
    """``(J, 8) float32``: per movement, the sum of ``1 + wait_s / wait_scale_s`` of its queued vehicles.

    Args:
      junction, direction: ``(Q,) int32``; wait_s: ``(Q,) float32``; mask: ``(Q,) bool`` real rows.
    """
    ok = mask & (junction >= 0) & (direction >= 0) & (direction < N_MOVEMENTS)
    flat = jnp.where(ok, junction * N_MOVEMENTS + direction, 0)
    w = jnp.where(ok, 1.0 + wait_s / wait_scale_s, 0.0)
    return jax.ops.segment_sum(w, flat, num_segments=n_junctions * N_MOVEMENTS).reshape(n_junctions, N_MOVEMENTS)


def select_phase(
    state: PhaseState, pressure: jax.Array, sets: jax.Array, set_mask: jax.Array, dt_s: float | jax.Array,
    params: PhaseParams = PhaseParams(),
) -> PhaseState:
    """One step of the phase rule for every junction.

    Args:
      state: the served phases; pressure: ``(J, 8)``; sets: ``(J, P, 8) bool``; set_mask: ``(J, P) bool``.
      dt_s: seconds since the last call.

    Returns:
      the new ``PhaseState`` (``since_s`` restarts at 0 on a switch).
    """
    score = jnp.einsum("jpm,jm->jp", sets.astype(jnp.float32), pressure)
    score = jnp.where(set_mask, score, -1.0)
    rows = jnp.arange(score.shape[0])
    current = score[rows, state.phase]
    since = state.since_s + dt_s
    best = jnp.argmax(score, axis=1).astype(jnp.int32)
    others = score.at[rows, state.phase].set(-1.0)
    best_other = jnp.argmax(others, axis=1).astype(jnp.int32)
    best_other_score = others[rows, best_other]
    held = since >= params.min_hold_s
    better = score[rows, best] > current * (1.0 + params.hysteresis) + 1e-6  # current = 0: gap-out
    switch_best = held & better & (best != state.phase)
    switch_max = (since >= params.max_hold_s) & (best_other_score > 0.0) & ~switch_best
    phase = jnp.where(switch_best, best, jnp.where(switch_max, best_other, state.phase)).astype(jnp.int32)
    switched = phase != state.phase
    return PhaseState(phase, jnp.where(switched, 0.0, since).astype(jnp.float32))
