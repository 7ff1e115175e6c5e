"""Reservation of a junction's conflict areas over time: a Go is granted only if it is safe.

A granted RV crosses with right-of-way (the shell lets it ignore approaching
foes' priority), so a Go must not be granted while any vehicle that will not
yield could reach a shared conflict area while the ego occupies it.

Conflict areas are SUMO's own: two link groups (``(from edge, to edge)`` of
one junction, ``sumo_shell.junctions.LinkGroups``) share one when SUMO lists
one of their connections as a foe of the other (crossing or merging). Each
vehicle occupies the junction during a window ``[t_in, t_out]``, seconds from
now, measured along its route:

* ``t_in``: the earliest it can reach the entrance line (``arrival_time_min``:
  accelerating at ``accel`` up to its cap ``vmax``); 0 once inside;
* ``t_out``: the latest it has cleared the junction (``clear_time_max``:
  accelerating only at ``accel_slow`` up to ``max(v, v_floor)`` over the
  distance to the line, the internal path and its own length; a granted RV,
  driven without dawdling, with ``ego_accel`` up to ``ego_v_floor``); a
  vehicle halted inside never clears (``inf``).

A foe of the ego counts when it holds a reservation (granted earlier, or in
this call), is inside the junction, or is approaching and will not yield: an
ungranted RV that the controller can still hold is skipped (``holdable``; also, for the
candidates after it, one this call refused that the controller then holds: ``held_if_refused``), and
so is a vehicle whose link must yield to the ego's by SUMO's rules while it
can still stop at its line (``stop distance = v^2 / (2 decel) + v * reaction``)
or, inside the junction, waits halted before the shared area. A granted RV
still before its line is bounded as it drives (``ego_*``); once inside, as a
foe; while the controller slows it (``slowed``: braked towards a halt at an
internal stop) it may stay in any area it reaches (its window there never ends).
A counted foe blocks the Go unless one window ends ``margin_s`` before the
other begins, and an ego is granted only once it clears within ``horizon_s``
(the host tracks foes over ``foe_reach_m``). Candidates are taken in the order given (a ``fori_loop`` up
to the last real one), each grant entering the reservation of the next.

Pure and jittable; shapes are fixed by the host's padding (``mask`` arrays).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp

__all__ = ["ReservationParams", "LinkTables", "Vehicles", "arrival_time_min", "clear_time_max", "stop_distance", "grant"]

INF = jnp.float32(1e9)


@dataclass(frozen=True)
class ReservationParams:
    """Kinematic bounds and margins (static).

    Attributes:
      accel: m/s^2, the fastest acceleration any vehicle may show (SUMO's default passenger ``accel`` 2.6).
      accel_slow: m/s^2, the slowest acceleration a foe (a human driver dawdling) is assumed to keep.
      v_floor: m/s, a foe is assumed to reach at least this speed through the junction.
      ego_accel: m/s^2, the slowest acceleration of a granted RV (driven without dawdling).
      ego_v_floor: m/s, a granted RV is assumed to reach at least this speed through the junction.
      decel: m/s^2, braking a yielding vehicle can still do (SUMO's default ``decel`` 4.5).
      reaction_s: seconds of reaction added to a yielding vehicle's stop distance.
      margin_s: seconds between one window's end and the next one's start.
      vehicle_m: metres, length assumed for every vehicle (trucks included).
      horizon_s: a Go is granted only to an ego that clears the junction within this many
        seconds (foes are tracked far enough to cover it: ``foe_reach_m``).
    """

    accel: float = 2.6
    accel_slow: float = 1.0
    v_floor: float = 3.0
    ego_accel: float = 2.0
    ego_v_floor: float = 8.0
    decel: float = 4.5
    reaction_s: float = 0.5
    margin_s: float = 2.5
    vehicle_m: float = 7.5
    horizon_s: float = 10.0

    def foe_reach_m(self, vmax: float) -> float:
        """Metres along the route a foe driving at most ``vmax`` m/s must be tracked from the line."""
        return vmax * (self.horizon_s + self.margin_s + 1.0) + self.vehicle_m


class LinkTables(NamedTuple):
    """Per-junction link-group tables padded to ``G`` groups (``J`` junctions).

    Attributes:
      length_m: ``(J, G) float32`` longest internal path of each group, metres.
      foe: ``(J, G, G) bool`` the groups share a conflict area.
      yields: ``(J, G, G) bool`` ``yields[j, a, b]``: group ``a`` must yield to group ``b``.
      span_from, span_to: ``(J, G, G) float32`` metres along group ``a``'s internal path
        where its conflict area with group ``b`` begins and ends.
    """

    length_m: jax.Array
    foe: jax.Array
    yields: jax.Array
    span_from: jax.Array
    span_to: jax.Array


class Vehicles(NamedTuple):
    """Vehicles approaching or inside controlled junctions, padded to ``N`` rows.

    Attributes:
      junction, group: ``(N,) int32`` junction and its local link group.
      dist_m: ``(N,) float32`` metres to the entrance line along the route; for a
        vehicle inside, minus the metres already driven inside.
      speed: ``(N,) float32`` m/s; vmax: ``(N,) float32`` m/s, the most it may drive
        (the approach's limit times a speed-factor cap).
      granted: ``(N,) bool`` holds a reservation (a granted Go not yet through).
      holdable: ``(N,) bool`` an RV the controller holds unless it grants it.
      mask: ``(N,) bool`` real rows.
      slowed: ``(N,) bool`` or None: a granted RV the controller brakes towards a halt at an internal stop;
        its window in any area it reaches never ends (it may halt there).
      held_if_refused: ``(N,) bool`` or None: an ungranted RV the controller holds if this call refuses it (it
        can still stop before its line); once refused it counts as ``holdable`` for the later candidates (two
        RVs that would each block the other are then taken one after the other, not both refused).
    """

    junction: jax.Array
    group: jax.Array
    dist_m: jax.Array
    speed: jax.Array
    vmax: jax.Array
    granted: jax.Array
    holdable: jax.Array
    mask: jax.Array
    slowed: jax.Array | None = None
    held_if_refused: jax.Array | None = None


def _cover_time(dist, v0, vcap, accel):
    """Seconds to drive ``dist`` m from ``v0`` m/s accelerating at ``accel`` up to ``vcap``."""
    dist = jnp.maximum(dist, 0.0)
    vcap = jnp.maximum(vcap, v0)
    t1 = (vcap - v0) / accel
    d1 = v0 * t1 + 0.5 * accel * t1 * t1
    t_acc = (jnp.sqrt(v0 * v0 + 2.0 * accel * dist) - v0) / accel
    t_cruise = t1 + (dist - d1) / jnp.maximum(vcap, 1e-3)
    return jnp.where(dist <= d1, t_acc, t_cruise)


def arrival_time_min(
    dist_m: jax.Array, speed: jax.Array, vmax: jax.Array, params: ReservationParams = ReservationParams()
) -> jax.Array:
    """Earliest seconds to the entrance line (0 when inside, ``dist_m <= 0``); any shape."""
    return jnp.where(dist_m <= 0.0, 0.0, _cover_time(dist_m, speed, vmax, params.accel))


def clear_time_max(
    dist_m: jax.Array, speed: jax.Array, length_m: float | jax.Array, vmax: jax.Array,
    params: ReservationParams = ReservationParams(), *, ego: bool = False, halted_inside_never: bool = True,
) -> jax.Array:
    """Latest seconds until the vehicle's tail has left the junction; any shape.

    ``dist_m`` as in ``Vehicles`` (negative inside); ``length_m`` the internal path.
    ``ego`` uses a granted RV's bounds (``ego_accel``, ``ego_v_floor``), else a foe's.
    A vehicle halted inside (``speed < 0.5``) never clears when ``halted_inside_never``.
    """
    remaining = dist_m + length_m + params.vehicle_m
    floor, accel = (params.ego_v_floor, params.ego_accel) if ego else (params.v_floor, params.accel_slow)
    vcap = jnp.maximum(jnp.minimum(vmax, jnp.maximum(floor, speed)), speed)
    t = _cover_time(remaining, speed, vcap, accel)
    if halted_inside_never:
        t = jnp.where((dist_m <= 0.0) & (speed < 0.5), INF, t)  # halted at or past the area's start
    return jnp.where(remaining <= 0.0, 0.0, t)


def stop_distance(speed: jax.Array, params: ReservationParams = ReservationParams()) -> jax.Array:
    """Metres a yielding vehicle needs to stop: ``v^2 / (2 decel) + v * reaction_s``; any shape."""
    return speed * speed / (2.0 * params.decel) + speed * params.reaction_s


def _area_window(dist, speed, vmax, span_from, span_to, params, ego):
    """Entry and exit seconds of a conflict area ``[span_from, span_to]`` m along the internal path."""
    t_in = arrival_time_min(dist + span_from, speed, vmax, params)
    t_out = clear_time_max(dist + span_from, speed, span_to - span_from, vmax, params, ego=ego)
    return t_in, t_out


def grant(
    tables: LinkTables, veh: Vehicles, cand_row: jax.Array, cand_mask: jax.Array, exit_free: jax.Array,
    params: ReservationParams = ReservationParams(),
) -> tuple[jax.Array, jax.Array]:
    """Grants Gos in the given order where no counted foe's window overlaps the ego's at a shared conflict area.

    Args:
      tables: the junctions' link tables; veh: every vehicle near a controlled junction.
      cand_row: ``(C,) int32`` rows of ``veh`` asking for a Go, in priority order (rows already
        granted may ask again: their reservation is checked anew).
      cand_mask: ``(C,) bool`` real candidates.
      exit_free: ``(N,) bool`` the vehicle's exit lane has room for it (host-side check).

    Returns:
      ``granted (C,) bool`` and ``blocker (C,) int32``: the row of the first foe that
      blocked a refused Go (-1 when granted, padded, or refused for the horizon or exit room).
    """
    j = jnp.clip(veh.junction, 0)
    g = jnp.clip(veh.group, 0)
    valid = veh.mask & (veh.junction >= 0) & (veh.group >= 0)
    rows = jnp.arange(veh.junction.shape[0])
    length = tables.length_m[j, g]
    t_whole = clear_time_max(veh.dist_m, veh.speed, length, veh.vmax, params, ego=True)

    def one(granted_now, holdable, c):
        e, m = c
        ej, eg = j[e], g[e]
        same = valid & (j == ej) & (rows != e)
        foe = same & tables.foe[ej, eg, g]
        # the ego's and each foe's window at the conflict area they share
        e_in, e_out = _area_window(
            veh.dist_m[e], veh.speed[e], veh.vmax[e], tables.span_from[ej, eg, g], tables.span_to[ej, eg, g], params, True
        )
        f_from, f_to = tables.span_from[ej, g, eg], tables.span_to[ej, g, eg]
        f_in, f_out_foe = _area_window(veh.dist_m, veh.speed, veh.vmax, f_from, f_to, params, False)
        _, f_out_ego = _area_window(veh.dist_m, veh.speed, veh.vmax, f_from, f_to, params, True)
        # a granted RV still before its line drives as planned; once inside it may be slowed: a foe's bound
        f_out = jnp.where(granted_now & (veh.dist_m > 0.0), f_out_ego, f_out_foe)
        if veh.slowed is not None:  # braked towards a halt (an internal stop): it may stay in any area it reaches
            f_out = jnp.where(veh.slowed, INF, f_out)
        # yielding by SUMO's rules happens at the line (approaching) or halted before the area (inside)
        approaching = veh.dist_m > 0.0
        can_stop = jnp.where(
            approaching, veh.dist_m >= stop_distance(veh.speed, params), (veh.speed < 0.5) & (veh.dist_m + f_from > 0.0)
        )
        yields_to_ego = tables.yields[ej, g, eg]
        will_not_yield = ~holdable & ~(yields_to_ego & can_stop)
        passed = veh.dist_m + f_to + params.vehicle_m <= 0.0  # its tail has left the shared area
        counted = foe & ~passed & (granted_now | will_not_yield)
        apart = (e_out + params.margin_s <= f_in) | (f_out + params.margin_s <= e_in)
        clash = counted & ~apart
        ok = m & valid[e] & exit_free[e] & (t_whole[e] <= params.horizon_s) & ~jnp.any(clash)
        refused = m & valid[e] & ~ok  # a real ego in a link group (an ego outside any names no blocker)
        blocker = jnp.where(refused & jnp.any(clash), jnp.argmax(clash), -1).astype(jnp.int32)
        # a refused re-check keeps its reservation for the rest of this call (the host may not be able to revoke it)
        granted_now = granted_now.at[e].set(granted_now[e] | ok)
        if veh.held_if_refused is not None:  # refused, it is held this step: no threat to the candidates after it
            holdable = holdable.at[e].set(holdable[e] | (refused & veh.held_if_refused[e]))
        return granted_now, holdable, (ok, blocker)

    cand_row, cand_mask = jnp.asarray(cand_row, jnp.int32), jnp.asarray(cand_mask, bool)
    if cand_mask.shape[0] == 0:  # static: no candidate slot at all
        return jnp.zeros(0, bool), jnp.zeros(0, jnp.int32)
    # Only up to the last real candidate: the padding after it is never granted and blocks nothing, so its
    # iterations are skipped (the host pads candidates to a size class; about half of them were padding).
    n_real = jnp.max(jnp.where(cand_mask, jnp.arange(cand_mask.shape[0]) + 1, 0))

    def body(i, carry):
        granted_now, holdable, ok, blocker = carry
        granted_now, holdable, (ok_i, blocker_i) = one(granted_now, holdable, (cand_row[i], cand_mask[i]))
        return granted_now, holdable, ok.at[i].set(ok_i), blocker.at[i].set(blocker_i)

    init = (veh.granted & valid, jnp.asarray(veh.holdable, bool), jnp.zeros(cand_mask.shape, bool),
            jnp.full(cand_mask.shape, -1, jnp.int32))  # fmt: skip
    _, _, ok, blocker = jax.lax.fori_loop(0, n_real, body, init)
    return ok, blocker
