"""The ``phase`` controller: RVs hold or cross by a max-pressure phase, each Go through a reservation.

Per step (``on_step``), host side:

1. route look-ahead over every link group of the RV-controlled junctions
   (right turns included) and the vehicles inside them;
2. the phase of each junction (``mtjax.intersection.phases.select_phase``,
   jitted) from the movement pressures of the queued vehicles;
3. candidates: RVs in the control zone that lead their lane and hold no
   reservation, served movements first, nearest first; one jitted
   ``mtjax.intersection.reservation.grant`` decides every Go;
4. actions: a granted RV gets speed mode 7 (it ignores approaching foes'
   right-of-way, still brakes for vehicles inside the junction) and drives;
   a refused RV that can still stop is held with a braking speed command; one
   that cannot is handed back to SUMO's rules. An RV behind another vehicle in
   its zone is kept on the braking curve to its line, so it can still stop once
   it leads. A re-checked reservation that clashes is revoked while the RV can
   still stop (always, when it halts within one step). A granted RV's reservation
   ends when it is on a segment past the junction (speed mode back to 31).

The control zone of an approach is sized to its speed limit: ``v^2 / (2 b) +
v * 1 s + 5 m`` with comfortable deceleration ``b``, at least ``min_zone_m``
(and for a vehicle driving faster than that, the same from its own speed).
HVs are never commanded. With ``always_go`` every zone RV asks for a Go (no
phase); that is the reservation without a rule.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass, field
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mtjax.intersection import phases as ph
from mtjax.intersection import reservation as rs
from sumo_shell.actions import RELEASE, SPEED_MODE_DEFAULT, SPEED_MODE_RIGHT_OF_WAY, ActionList, Actions
from sumo_shell.junction_state import (RouteLookahead, bucket_size, hold_speeds, ids_in, inner_vehicles, lane_leaders,
                                      link_tables, rows_of)
from sumo_shell.junctions import JunctionLayout, why_none_controlled
from sumo_shell.network import NetworkError, RoadNetwork
from sumo_shell.physics import SPEED_BOUNDS
from sumo_shell.state import Snapshot, StateView

# bump when the controller's behaviour changes: jobs that ran it are keyed by it (their stored results stay valid)
# 2, 3 (never shipped): first forms of 4; 4: granted RVs wait at internal stop lines for the vehicles SUMO's drivers
# expect them to let pass. (5, measured and not shipped: a 2.0 s reservation margin.) 6: an RV slowed for an internal
# stop never clears the areas it reaches (it may halt there), and the reservation margin 1.5 s instead of 2.5 s
# (measured, not shipped). 7 (not shipped): 6, and only RVs that lead their lane ask for a Go. 8 (measured, not
# shipped): 7, an RV behind another in its zone is kept able to stop even on a served movement, and a granted RV halted
# at its line loses its Go when a foe clashes. 9: 8 with the 2.5 s margin again (1.5 s let granted RVs brake hard at
# their line for foes still inside, and the vehicles behind them collided outside the junction). 10: each vehicle's
# top speed in the reservation's bounds is its own (SUMO's speed factor, ``speed_bound="vehicle"``) instead of 1.25x the
# limit for all (``"cap"``, versions up to 9). 11: an ungranted RV halted right at its line (closer than the stop slack,
# e.g. on a 0.2 m approach edge of a joined OSM cluster, where SUMO's own yielding stopped it) is held there; up to 10 it
# counted as unable to stop, got no command, and SUMO's right-of-way let it in (an RV-HV pair inside, Colorado Springs);
# and an approaching RV's distance is at least 1 cm, so one halted at its line is not read as halted inside (no Go ever).
# 12: an RV slow enough to halt within one step (below its braking decel x step) stops where it is, so one creeping within
# the stop slack of its line is held, or loses its Go, too (up to 11 only one below 0.5 m/s was); and an ungranted RV
# the reservation refuses and the controller then holds no longer blocks the candidates after it in the same call (two
# halted RVs on crossing served movements each refused for the other forever, under ``allgreen`` with ``resv_go``)
# (measured, not shipped). 13: 12, and an RV the controller holds is not also released from an internal stop in the same
# step (a Go revoked at the line of an RV slowed for an internal stop got its hold, then a release that cancelled it).
CONTROLLER_VERSION = 13

__all__ = ["CONTROLLER_VERSION", "SPEED_BOUNDS", "PhaseControlConfig", "PhaseController", "PhaseStep", "zone_length_m", "euler_stop_m",
           "euler_brake_speed"]


@dataclass(frozen=True)
class PhaseControlConfig:
    """Controller settings.

    Attributes:
      comfort_decel: m/s^2, sizes the control zone and plans Stops.
      hold_decel: m/s^2, an RV that needs more than this to stop at the line is not held (or revoked).
      max_decel: m/s^2, an RV already held keeps being held while it can stop with this (its vType's decel).
      stop_slack_m: metres added to the stopping distance (the line itself is ``stop_margin_m`` away).
      min_zone_m: the smallest control zone, metres.
      queue_zone_m: vehicles this close to the line add to their movement's pressure.
      speed_bound: the top speed the reservation bounds each vehicle by: ``"vehicle"`` (default) its own, SUMO's
        speed factor (``Snapshot.speed_factor``) times the fastest limit on its way (the approach's, the exit's, and
        those of the segments between a vehicle upstream and the approach), which no driver exceeds; ``"cap"`` ``speed_factor_cap`` times that limit for every vehicle (controller versions up to 9; a
        driver above the cap breaks the bound). A snapshot without speed factors falls back to ``"cap"``.
      speed_factor_cap: ``"cap"``'s factor; with either bound it sizes how far upstream foes are tracked.
      stop_margin_m: a held RV halts this far before the line.
      commit_timeout_s: a granted RV that has not crossed after this long asks again.
      always_go: every zone RV asks for a Go (no phase rule).
      phase: timing of the phase rule; reservation: kinematic bounds and margins.
    """

    comfort_decel: float = 2.5
    hold_decel: float = 3.5
    max_decel: float = 4.5
    stop_slack_m: float = 0.5
    min_zone_m: float = 30.0
    queue_zone_m: float = 100.0
    speed_bound: str = "vehicle"
    speed_factor_cap: float = 1.25
    stop_margin_m: float = 1.0
    commit_timeout_s: float = 30.0
    always_go: bool = False
    phase: ph.PhaseParams = field(default_factory=ph.PhaseParams)
    reservation: rs.ReservationParams = field(default_factory=rs.ReservationParams)

    def __post_init__(self) -> None:
        if self.speed_bound not in SPEED_BOUNDS:
            raise ValueError(f"unknown speed_bound {self.speed_bound!r}; choose from {', '.join(SPEED_BOUNDS)}")


def zone_length_m(speed_limit, comfort_decel: float, min_zone_m: float):
    """Control zone per approach: stopping distance at the limit plus 1 s reaction and 5 m, at least ``min_zone_m``."""
    v = np.asarray(speed_limit, np.float32)
    return np.maximum(v * v / (2.0 * comfort_decel) + v + 5.0, min_zone_m).astype(np.float32)


def euler_brake_speed(room_m: float, decel: float, dt: float) -> float:
    """The fastest speed for the next step from which braking at ``decel`` under SUMO's Euler update halts within
    ``room_m`` metres, this step's move included: the largest ``v`` with ``dt * sum_i max(v - i decel dt, 0) <= room``."""
    if room_m <= 0.0:
        return 0.0
    step = decel * dt
    k = 1
    while True:  # k positive terms: v in ((k - 1) step, k step]
        v = (room_m / dt + step * k * (k - 1) / 2.0) / k
        if v <= k * step + 1e-9:
            return max(v, (k - 1) * step)
        k += 1


def euler_stop_m(speed, decel, dt: float):
    """Metres to a halt braking at ``decel`` with SUMO's Euler update (``x += v_next * dt``); any shape.

    With ``n = floor(v / (decel dt))`` whole braking steps: ``n v dt - decel dt^2 n (n + 1) / 2``.
    """
    v = np.asarray(speed, np.float64)
    b = np.asarray(decel, np.float64)
    n = np.floor(v / (b * dt))
    return (n * v * dt - b * dt * dt * n * (n + 1) / 2.0).astype(np.float32)


class PhaseStep(NamedTuple):
    """One step of ``PhaseController.observe`` (host arrays; ``R`` rows = vehicles near or inside a controlled junction).

    ``rows`` index the snapshot; ``jn``/``grp`` junction and link group, ``dist`` metres to the line (negative
    inside), ``move`` the movement (-1: a right or U-turn), ``wait`` halted seconds on the approach, ``served``
    by the phase, ``cand`` the rows that decide this step (zone RVs before their line), ``stop_m`` stopping
    distance, ``zone`` the control zone of each row's approach, m; ``served_set`` ``(J, 8) bool`` the movements
    each junction's phase serves; ``leads`` ``(R,) bool`` False for a zone RV with another vehicle between it and its line
    (None: all lead); ``vmax`` ``(R,) float32`` the top speed the reservation bounds each row by, m/s (None: the
    cap's). ``agents``: the candidates a policy decides for (not yet granted, a movement the phase holds).
    """

    snap: Snapshot
    dt: float
    appr: object
    inner: object
    present: set
    out: ActionList
    near: np.ndarray
    rows: np.ndarray
    jn: np.ndarray
    grp: np.ndarray
    dist: np.ndarray
    speed: np.ndarray
    granted: np.ndarray
    move: np.ndarray
    wait: np.ndarray
    served: np.ndarray
    approaching: np.ndarray
    is_rv: np.ndarray
    cand: np.ndarray
    stop_m: np.ndarray
    pad: int
    zone: np.ndarray
    served_set: np.ndarray
    leads: np.ndarray | None = None
    vmax: np.ndarray | None = None

    @property
    def agents(self) -> np.ndarray:
        """Row indices (into ``rows``) of the candidates a policy chooses for."""
        return self.cand[~self.granted[self.cand] & (self.move[self.cand] >= 0)]


class PhaseController:
    """A ``sumo_shell.loop.Controller`` running the phase rule with reservations at ``layout``'s junctions."""

    name = "phase"

    def __init__(
        self, network: RoadNetwork, layout: JunctionLayout, *, config: PhaseControlConfig = PhaseControlConfig(),
        yields_by_rules: bool = True,
    ) -> None:
        """``yields_by_rules=False`` (allgreen physics): no driver yields at these junctions, whatever SUMO's
        right-of-way table says, so the reservation never counts on it."""
        if not layout.controlled:
            raise NetworkError(f"{layout.path.name}: no RV-controllable junction ({why_none_controlled(layout)})")
        self.network = network
        self.config = config
        self.tables = link_tables(layout, network)
        speed = np.asarray(network.graph.speed, np.float32)
        self.zone_m = zone_length_m(speed, config.comfort_decel, config.min_zone_m)  # per segment
        foe_reach = config.reservation.foe_reach_m(float(speed.max()) * config.speed_factor_cap)
        self.lookahead = RouteLookahead(
            self.tables, network, reach_m=float(max(self.zone_m.max(), config.queue_zone_m, foe_reach)) + 20.0,
            through_internal=True,
        )
        n_j = len(layout.controlled)
        g = max(j.links.n for j in layout.controlled)
        length = np.zeros((n_j, g), np.float32)
        foe = np.zeros((n_j, g, g), bool)
        yields = np.zeros((n_j, g, g), bool)
        span_from = np.zeros((n_j, g, g), np.float32)
        span_to = np.zeros((n_j, g, g), np.float32)
        movement = np.full((n_j, g), -1, np.int32)
        self.exit_segment = np.full((n_j, g), -1, np.int32)
        vmax = np.zeros((n_j, g), np.float32)
        for k, j in enumerate(layout.controlled):
            L = j.links
            length[k, : L.n] = L.length_m
            foe[k, : L.n, : L.n] = L.foe
            yields[k, : L.n, : L.n] = L.yields
            span_from[k, : L.n, : L.n] = L.span_from
            span_to[k, : L.n, : L.n] = L.span_to
            movement[k, : L.n] = L.movement
            for q, (a, b) in enumerate(L.pairs):
                sa, sb = network.index.get(a, -1), network.index.get(b, -1)
                self.exit_segment[k, q] = sb
                vmax[k, q] = max(speed[sa] if sa >= 0 else 0.0, speed[sb] if sb >= 0 else 0.0)
        if not yields_by_rules:
            yields[:] = False
        self.movement = movement
        self.movement_conflicts = np.stack([j.conflicts for j in layout.controlled]).astype(bool)  # (J, 8, 8)
        self.group_zone = zone_length_m(vmax, config.comfort_decel, config.min_zone_m)  # (J, G) by the faster side
        self.limit = vmax.astype(np.float32)  # (J, G) the faster of approach and exit limits, m/s
        self.vmax = np.maximum(vmax * config.speed_factor_cap, 5.0).astype(np.float32)
        self.links = rs.LinkTables(*(jnp.asarray(a) for a in (length, foe, yields, span_from, span_to)))
        self._length_np, self._foe_np, self._span_from_np, self._span_to_np = length, foe, span_from, span_to
        sets, set_mask = ph.stack_phase_sets([ph.phase_sets(j.conflicts, j.movement_mask) for j in layout.controlled])
        self.sets, self.set_mask = jnp.asarray(sets), jnp.asarray(set_mask)
        self._sets_np = sets
        self.phase_state = ph.init_state(n_j)
        params_r, params_p = config.reservation, config.phase
        # Module-level jitted kernels with the parameters static: every controller of a process (a sweep
        # worker's next job, a benchmark's next run) reuses their traces instead of tracing its own closures.
        self._grant = functools.partial(_GRANT, params=params_r)
        self._select = functools.partial(_SELECT, params=params_p)
        self._clear_ego = functools.partial(_CLEAR_EGO, params=params_r)
        self._pressure = functools.partial(_PRESSURE, n_junctions=n_j, wait_scale_s=params_p.wait_scale_s)
        self._granted: dict[int, tuple[int, int, float]] = {}  # vid -> (junction, group, time granted)
        self._held: set[int] = set()
        self._stops = _InternalStops(self.tables, network.internal_index)
        self._at_stop: set[int] = set()  # granted RVs slowed for (or halted at) an internal stop line
        self._recheck: dict[int, bool] = {}  # this step's grant check of RVs waiting at an internal stop
        self.counts = {"decisions": 0, "granted": 0, "refused": 0, "held": 0, "released_unstoppable": 0,
                       "permissive": 0, "revoked": 0, "phase_switches": 0}  # fmt: skip
        self.decide_s = 0.0

    # ------------------------------------------------------------------
    def on_step(self, snap: Snapshot, state: StateView) -> Actions:
        return self.act(self.observe(snap, state))

    def observe(self, snap: Snapshot, state: StateView) -> "PhaseStep":
        """Everything up to the decisions: route look-ahead, the phase of each junction, the candidates."""
        t0 = time.perf_counter()
        if snap.vid.size and np.isnan(snap.lane_pos).all():
            raise ValueError("PhaseController needs lane positions: run the session with SessionConfig(lane_positions=True)")
        dt = state.step_length_s
        appr = self.lookahead.update(state, snap)
        inner = inner_vehicles(snap, self.tables)
        present = set(snap.vid.tolist())
        out = ActionList()
        self._end_passed(out, snap, appr, inner, present)

        # every vehicle near or inside a controlled junction
        in_junction = np.zeros(snap.vid.size, bool)
        in_junction[inner.row] = True
        near = np.flatnonzero((appr.junction >= 0) & ~in_junction)
        rows = np.concatenate([near, inner.row]).astype(np.int64)
        jn = np.concatenate([appr.junction[near], inner.junction]).astype(np.int32)
        grp = np.concatenate([appr.direction[near], inner.direction]).astype(np.int32)
        # an RV at its line is still before it: at 0 m the reservation would read it as inside (and, halted there, as
        # never clearing), so an RV that SUMO's own yielding halted at its line could never get a Go (version 11)
        at_line = np.where(snap.is_rv[near], np.maximum(appr.dist_m[near], _AT_LINE_M), appr.dist_m[near])
        dist = np.concatenate([at_line, -np.maximum(inner.progress_m, 0.01)]).astype(np.float32)
        speed = snap.speed[rows].astype(np.float32)
        vids = snap.vid[rows]
        granted = ids_in(vids, self._granted)
        move = self.movement[jn, grp] if jn.size else np.zeros(0, np.int32)

        # the phase of each junction from the queued vehicles' pressure
        n_rows = rows.size
        pad = bucket_size(n_rows, 64) - n_rows
        queued = (dist >= 0.0) & (dist <= self.config.queue_zone_m) & (move >= 0)
        wait = np.zeros(n_rows, np.float32)
        wait[: near.size] = appr.wait_s[near]
        pressure = self._pressure(_pad(jn, pad, -1), _pad(move, pad, -1), _pad(wait, pad, 0.0), _pad(queued, pad, False))
        old = np.asarray(self.phase_state.phase)
        self.phase_state = self._select(self.phase_state, pressure, self.sets, self.set_mask, np.float32(dt))
        phase = np.asarray(self.phase_state.phase)
        self.counts["phase_switches"] += int((phase != old).sum())
        served_set = self._sets_np[np.arange(phase.size), phase]  # (J, 8)
        served = (move >= 0) & served_set[jn, np.maximum(move, 0)] if n_rows else np.zeros(0, bool)
        if self.config.always_go:
            served = move >= 0

        # candidates: every zone RV before its line; reservations held (not yet inside) are checked again first
        approaching = np.arange(n_rows) < near.size
        seg = snap.segment[rows]
        zone = np.maximum(np.where(seg >= 0, self.zone_m[np.maximum(seg, 0)], 0.0), self.group_zone[jn, grp] if n_rows else 0.0)
        # a vehicle faster than the approach's limit (a faster segment upstream) decides from its own stopping distance
        zone = np.maximum(zone, zone_length_m(speed, self.config.comfort_decel, self.config.min_zone_m))
        is_rv = snap.is_rv[rows]
        cand = np.flatnonzero(approaching & is_rv & (dist <= zone))
        # a new Go only for an RV that leads its lane (one behind a vehicle waiting at the line cannot cross first)
        fresh = cand[~granted[cand]]
        leads = np.ones(n_rows, bool)
        if fresh.size:  # candidates are approaching rows: their distance is the look-ahead's
            leads[fresh] = lane_leaders(state, snap, appr.dist_m, rows[fresh])
            cand = np.union1d(cand[granted[cand]], fresh[leads[fresh]])
        served = served | (move < 0)  # right and U-turns: never held by the phase, still reserved
        # can it still stop at the line? a held RV may brake up to its vType's decel, a new hold only up to hold_decel
        held_now = ids_in(vids, self._held)
        decel = np.where(held_now, self.config.max_decel, self.config.hold_decel)
        brake_m = euler_stop_m(speed, decel, dt)  # 0: it halts within one step (speed below decel x dt), where it is
        stop_m = np.where(brake_m > 0.0, brake_m + self.config.stop_slack_m, 0.0).astype(np.float32)
        self.decide_s += time.perf_counter() - t0
        return PhaseStep(snap, dt, appr, inner, present, out, near, rows, jn, grp, dist, speed, granted, move, wait,
                         served, approaching, is_rv, cand, stop_m, pad, zone, served_set, leads,
                         self._top_speed(snap, appr, near, rows, jn, grp))  # fmt: skip

    def _top_speed(self, snap: Snapshot, appr, near: np.ndarray, rows: np.ndarray, jn: np.ndarray,
                   grp: np.ndarray) -> np.ndarray | None:
        """``(R,) float32`` each row's own top speed until it has crossed, m/s (None: ``speed_bound="cap"``).

        Its speed factor times the fastest limit it can meet: the approach's and exit's, and for a vehicle
        still upstream every segment between it and the approach (a faster road before a slow approach).
        """
        if self.config.speed_bound != "vehicle" or snap.speed_factor is None:
            return None
        limit = self.limit[jn, grp]
        if appr.limit_ahead is not None and near.size:
            limit = limit.copy()
            limit[: near.size] = np.maximum(limit[: near.size], appr.limit_ahead[near])
        return np.maximum(limit * snap.speed_factor[rows], 5.0).astype(np.float32)

    def act(self, step: "PhaseStep", go: np.ndarray | None = None, *, halt: bool = True) -> Actions:
        """The step's actions: each candidate asks for a reservation, by the phase rule or by ``go``.

        Args:
          step: this step's ``observe``.
          go: ``(len(step.agents),) bool``, a policy's choice for each of ``step.agents`` (True: Go, ask for a
            reservation as a served movement); None: the phase rule decides.
          halt: a policy's Stop halts at the line (True), or yields (False): it still asks, as the phase rule's
            unserved movements do, and is granted only where it blocks no one (so ``go`` = the phase's
            served bits reproduces the phase rule).
        """
        t0 = time.perf_counter()
        snap, dt, rows, jn, grp, dist, speed, granted = step.snap, step.dt, step.rows, step.jn, step.grp, step.dist, step.speed, step.granted
        served, cand, pad, out = step.served, step.cand, step.pad, step.out
        if go is not None:
            agents = step.agents
            go = np.asarray(go, bool).reshape(-1)
            if go.size != agents.size:
                raise ValueError(f"act: {go.size} choices for {agents.size} agents")
            served = served.copy()
            served[agents] = go
            if halt:
                cand = cand[~np.isin(cand, agents[~go])]
            self.counts["policy_stop"] = self.counts.get("policy_stop", 0) + int((~go).sum())
        # an ungranted RV that can still stop is held at its line; beyond its zone the hold is only the braking
        # curve's speed cap (it binds only for a vehicle faster than the zone assumes), so it can stop once there
        # (and one behind another vehicle in its zone, even on a served movement, so it can still stop once it leads)
        leads = np.ones(rows.size, bool) if step.leads is None else step.leads
        held_if_refused = step.approaching & step.is_rv & ~granted & (dist >= step.stop_m)  # as ``_act`` holds
        holdable = held_if_refused & (~served | ~leads)
        order = np.lexsort((dist[cand], ~served[cand], ~granted[cand])) if cand.size else np.zeros(0, np.int64)
        cand = cand[order]
        n_rows = rows.size
        exit_free = self._exit_free(snap, jn, grp)
        at_stop = ids_in(snap.vid[rows], self._at_stop)  # (R,) slowed for an internal stop last step
        veh = rs.Vehicles(
            _pad(jn, pad, -1), _pad(grp, pad, -1), _pad(dist, pad, 1e6), _pad(speed, pad, 0.0),
            _pad(step.vmax if step.vmax is not None else self.vmax[jn, grp], pad, 0.0),
            _pad(granted, pad, False), _pad(holdable, pad, False), _pad(np.ones(n_rows, bool), pad, False),
            _pad(at_stop, pad, False), _pad(held_if_refused, pad, False),
        )  # fmt: skip
        ok = np.zeros(0, bool)
        if cand.size:
            c_size = bucket_size(cand.size, 64)  # padding costs no iterations (reservation.grant stops at the last)
            c_row = _pad(cand.astype(np.int32), c_size - cand.size, 0)
            c_mask = np.arange(c_size) < cand.size
            ok_all, blocker = self._grant(self.links, veh, c_row, c_mask, _pad(exit_free, pad, False))
            ok = np.asarray(ok_all)[: cand.size]
            self._tally_refusals(ok, np.asarray(blocker)[: cand.size], cand, exit_free, dist, speed, granted, step.is_rv, served)
        self._recheck = self._check_waiting(step, at_stop)
        beyond = np.setdiff1d(np.flatnonzero(holdable), cand)
        self._act(out, dt, snap, rows, jn, grp, dist, served, granted, cand, ok, step.stop_m, step.present, beyond)
        self._yield_inside(out, step)
        self.lookahead.forget_absent(step.snap.vid)
        self.decide_s += time.perf_counter() - t0
        return out.build()

    def _act(self, out: ActionList, dt: float, snap, rows, jn, grp, dist, served, granted, cand, ok, stop_m, present, beyond) -> None:
        c = self.counts
        go_vids, hold_vids, hold_rows, free_vids, revoked = [], [], [], [], []
        for k, r in enumerate(cand.tolist()):
            vid = int(snap.vid[rows[r]])
            if granted[r]:  # a reservation checked again: kept, or revoked while the RV can still stop
                if ok[k] or dist[r] < stop_m[r]:  # kept while it cannot stop (one that halts within a step always can)
                    continue
                del self._granted[vid]
                revoked.append(vid)
                c["revoked"] += 1
            else:
                c["decisions"] += 1
                if ok[k]:
                    self._granted[vid] = (int(jn[r]), int(grp[r]), snap.time_s)
                    go_vids.append(vid)
                    c["granted"] += 1
                    c["permissive"] += int(not served[r])
                    self._held.discard(vid)
                    continue
                c["refused"] += 1
            if dist[r] >= stop_m[r]:
                hold_vids.append(vid)
                hold_rows.append(r)
                self._held.add(vid)
                c["held"] += 1
            elif vid in self._held:
                free_vids.append(vid)
                self._held.discard(vid)
                c["released_unstoppable"] += 1
        out.mode(revoked, SPEED_MODE_DEFAULT)
        if beyond.size:  # holdable RVs before their zone: the braking curve as a speed cap
            beyond_vids = snap.vid[rows[beyond]].tolist()
            hold_vids.extend(beyond_vids)
            hold_rows.extend(beyond.tolist())
            self._held.update(beyond_vids)
        hold = np.asarray(hold_rows, np.int64)
        cfg = self.config  # the braking curve, or the constant deceleration that still stops above it
        speeds = hold_speeds(dist[hold], dt, margin_m=cfg.stop_margin_m, comfort_decel=cfg.comfort_decel, speed=snap.speed[rows[hold]])
        decided = set(snap.vid[rows[np.concatenate([cand, beyond]).astype(np.int64)]].tolist())
        for v in [v for v in self._held if v not in decided]:  # left the zone
            self._held.discard(v)
            if v in present:
                free_vids.append(v)
        out.mode(go_vids, SPEED_MODE_RIGHT_OF_WAY)
        out.speed(go_vids, RELEASE)
        out.speed(hold_vids, speeds)
        out.speed(free_vids, RELEASE)

    def _yield_inside(self, out: ActionList, step: "PhaseStep") -> None:
        """Granted RVs wait at internal stop lines as SUMO's drivers expect (a left turn's wait inside a junction).

        A human driver whose link must yield to an RV's at the entrance no longer does so once the RV is inside:
        SUMO has the RV wait at the internal junction for the vehicles on that junction's foe lanes. So a granted
        RV whose path has such a stop ahead is halted there while a vehicle on one of its foe lanes has not yet
        left the area they share (one halted before that area does not count: it waits too). While it approaches,
        it is slowed on the braking curve to that stop whenever such a vehicle is inside or a human driver is ready
        to enter a foe lane (halted or slow just before its line), so it can halt there once that driver enters.
        (Waiting at the stop for ready drivers too was measured: 2x the waiting, as they often wait for others.)
        Once clear, its speed is released. An RV that cannot stop there any more is left alone. RVs are taken in
        id order; one released this step counts as moving for the rest.
        """
        if not self._granted and not self._at_stop:
            return
        snap, rows, dt = step.snap, step.rows, step.dt
        stops, cfg = self._stops, self.config
        lane = np.where(step.approaching, -1, snap.internal_lane[rows])  # (R,) internal lane of rows inside
        ready_lanes = np.zeros(stops.n_lanes + 1, bool)  # lanes a halted or slow human driver is about to enter
        ready = step.approaching & ~step.is_rv & (step.dist <= _READY_M) & (step.speed < _READY_SPEED)
        for r in np.flatnonzero(ready).tolist():
            ready_lanes[stops.first_lanes(int(step.jn[r]), int(step.grp[r]))] = True
        ready_lanes[-1] = False
        row_of = dict(zip(snap.vid[rows].tolist(), range(rows.size)))
        moving = step.speed >= 0.5
        # rows by internal lane, for one lookup per granted RV: lane n_lanes is the foe tables' padding, rows on
        # no internal lane read the slot past it (never a foe)
        lane_slot = np.where(lane >= 0, lane, stops.n_lanes + 1)
        others = np.ones(rows.size, bool)
        slowed, speeds = [], []
        for vid in sorted(self._granted):
            r = row_of.get(vid)
            if r is None:
                continue
            speed = float(step.speed[r])
            if step.approaching[r]:
                to_stop, foes = stops.ahead(int(step.jn[r]), int(step.grp[r]))
                d = float(step.dist[r]) + to_stop
            else:
                here = int(lane[r])
                if here < 0 or stops.stop_m[here] < 0:
                    continue
                foes = stops.foes[here]
                d = float(stops.stop_m[here] - snap.lane_pos[rows[r]])
            if foes.size == 0:
                continue
            is_foe = np.zeros(stops.n_lanes + 2, bool)
            is_foe[foes] = True
            others[r] = False
            threat = self._blocked(step, r, np.flatnonzero(is_foe[lane_slot] & others), moving)
            others[r] = True
            threat = threat or not self._recheck.get(vid, True)
            if step.approaching[r]:
                threat = threat or bool(ready_lanes[foes].any())
            if not threat or euler_stop_m(speed, cfg.max_decel, dt) > max(d - cfg.stop_margin_m, 0.0) + _STOP_TOL_M:
                moving[r] = True  # released (or never held): it drives on
                continue
            v = euler_brake_speed(d - cfg.stop_margin_m, cfg.hold_decel, dt)
            if v < 0.1:
                v = 0.0
            if v < speed + _BIND_ACCEL * dt:  # the curve binds (a cap above what it would drive is no command)
                slowed.append(vid)
                speeds.append(v)
            moving[r] = v >= 0.5
        kept = set(slowed)
        # released from its internal stop, unless ``_act`` holds it this step (a Go revoked at its line): a release
        # sent after the hold would cancel it
        release = [v for v in self._at_stop if v not in kept and v in step.present and v not in self._held]
        self._at_stop = kept
        self.counts["internal_stop_steps"] = self.counts.get("internal_stop_steps", 0) + len(slowed)
        out.speed(release, RELEASE)
        out.speed(slowed, speeds)

    def _check_waiting(self, step: "PhaseStep", at_stop: np.ndarray) -> dict[int, bool]:
        """``{vid: clear}`` for the granted RVs waiting at an internal stop (``at_stop``: ``(R,) bool`` rows the
        controller slowed last step): whether each could clear the junction before any vehicle approaching on the
        lanes that internal junction lets go first (SUMO's ``incLanes``) on a conflicting link reaches its line
        at its present speed, ``_WAIT_MARGIN_S`` apart (the first window may have passed while it waited).
        Ungranted RVs are held by the controller and do not count; vehicles inside are ``_blocked``'s."""
        snap, rows = step.snap, step.rows
        waiting = np.flatnonzero(~step.approaching & step.granted & at_stop)
        if waiting.size == 0:
            return {}
        length = self._length_np[step.jn[waiting], step.grp[waiting]]
        pad = bucket_size(waiting.size, 16) - waiting.size
        t_clear = np.asarray(self._clear_ego(_pad(step.dist[waiting], pad, 0.0), _pad(step.speed[waiting], pad, 0.0),
                                             _pad(length, pad, 0.0)))[:waiting.size]
        coming = np.flatnonzero(step.approaching & (~step.is_rv | step.granted))
        out = {}
        for r, t in zip(waiting.tolist(), t_clear.tolist()):
            segs = self._stops.approaches[int(snap.internal_lane[rows[r]])]
            x = coming[(step.jn[coming] == step.jn[r]) & np.isin(snap.segment[rows[coming]], segs[segs >= 0])]
            x = x[self._foe_np[step.jn[r], step.grp[x], step.grp[r]]]
            t_in = step.dist[x] / np.maximum(step.speed[x], 1.0)
            out[int(snap.vid[rows[r]])] = bool((t_in >= t + _WAIT_MARGIN_S).all())
        return out

    def _blocked(self, step: "PhaseStep", ego: int, others: np.ndarray, moving: np.ndarray) -> bool:
        """Whether a vehicle inside (rows ``others``, on the ego's foe lanes) has not yet left the area it shares
        with the ego's link group and is not halted before it."""
        if others.size == 0:
            return False
        j, ge, gx = int(step.jn[ego]), int(step.grp[ego]), step.grp[others]
        progress = -step.dist[others]  # metres driven inside
        shared = self._foe_np[j, gx, ge]
        start = np.where(shared, self._span_from_np[j, gx, ge], 0.0)
        end = np.where(shared, self._span_to_np[j, gx, ge], self._length_np[j, gx])
        left = progress - self.config.reservation.vehicle_m >= end
        waiting_before = ~moving[others] & (progress < start)
        return bool((~left & ~waiting_before).any())

    def _tally_refusals(self, ok, blocker, cand, exit_free, dist, speed, granted, is_rv, served) -> None:
        """Why Gos were refused: ``refused_by`` counts per reason (for diagnostics and the report)."""
        tally = self.counts.setdefault("refused_by", {})
        for k in np.flatnonzero(~ok).tolist():
            c, b = int(cand[k]), int(blocker[k])
            if not exit_free[c]:
                why = "exit_full"
            elif b < 0:
                why = "other"
            elif dist[b] <= 0.0:
                why = "inside_halted" if speed[b] < 0.5 else "inside_moving"
            elif granted[b]:
                why = "granted_foe"
            else:
                why = ("rv" if is_rv[b] else "hv") + ("_served" if served[b] else "") + "_approaching"
            why = ("served:" if served[c] else "unserved:") + why
            tally[why] = tally.get(why, 0) + 1

    def _exit_free(self, snap: Snapshot, jn: np.ndarray, grp: np.ndarray) -> np.ndarray:
        """Per row: the exit segment's last vehicle leaves room for one more (or is moving)."""
        if jn.size == 0:
            return np.zeros(0, bool)
        n_seg = self.network.graph.length.shape[0]
        on = snap.segment >= 0
        last = np.full(n_seg, np.inf, np.float32)
        np.minimum.at(last, snap.segment[on], snap.lane_pos[on])
        slow = np.zeros(n_seg, bool)
        crawl = on & (snap.speed < 2.0) & (snap.lane_pos < self.config.reservation.vehicle_m + 5.0)
        slow[snap.segment[crawl]] = True
        ex = self.exit_segment[jn, grp]
        room = last[np.maximum(ex, 0)] >= self.config.reservation.vehicle_m + 2.0
        return (ex >= 0) & (room | ~slow[np.maximum(ex, 0)])

    def _end_passed(self, out: ActionList, snap, appr, inner, present) -> None:
        """Ends the reservations of granted RVs that crossed (or left, or timed out)."""
        if not self._granted:
            return
        granted = np.fromiter(self._granted, np.int64, count=len(self._granted))
        inside = {int(snap.vid[r]): (int(j), int(g)) for r, j, g in zip(inner.row.tolist(), inner.junction, inner.direction)}
        done = []
        for (vid, (j, g, since)), k in zip(self._granted.items(), rows_of(granted, snap.vid).tolist()):
            if k < 0:
                done.append(vid)
                continue
            if vid in inside:
                continue
            crossed = snap.segment[k] >= 0 and (appr.junction[k] != j or appr.direction[k] != g)
            if crossed or snap.time_s - since > self.config.commit_timeout_s:
                done.append(vid)
        for vid in done:
            del self._granted[vid]
        out.mode([v for v in done if v in present], SPEED_MODE_DEFAULT)

    def is_granted(self, vid: int) -> bool:
        """Whether ``vid`` holds a reservation now."""
        return int(vid) in self._granted

    def stats(self) -> dict:
        return {**self.counts, "controlled_junctions": self.tables.n, "decide_s": round(self.decide_s, 3),
                "controller_version": CONTROLLER_VERSION, "speed_bound": self.config.speed_bound}


_AT_LINE_M = 0.01  # m: the least distance to its line of an approaching RV (inside vehicles count from -0.01)
_WAIT_MARGIN_S = 1.0  # s: an RV leaving an internal stop clears before an approaching foe arrives, this far apart
_READY_M = 8.0  # m: a human driver this close to its line ...
_READY_SPEED = 3.0  # m/s: ... and this slow may enter as soon as the RV it yielded to is inside
_STOP_TOL_M = 0.05  # m: an RV this far past its halting point still counts as halted there
_BIND_ACCEL = 2.6  # m/s^2: a speed command above speed + this * dt would not slow the RV


class _InternalStops:
    """Static lookups of the internal stop lines (``JunctionTables.stop_m`` / ``stop_foes``) by link group."""

    def __init__(self, tables, internal_index: dict[str, int]) -> None:
        self.n_lanes = tables.stop_m.shape[0]
        self.stop_m = tables.stop_m
        self.foes = np.where(tables.stop_foes >= 0, tables.stop_foes, self.n_lanes)  # padding -> a spare empty lane
        self.approaches = tables.stop_approaches  # (L, A) segments, -1 padded
        first: dict[tuple[int, int], list[int]] = {}
        ahead: dict[tuple[int, int], list[tuple[float, np.ndarray]]] = {}
        for lane, (k, g, offset, _) in tables.internal.items():
            i = internal_index.get(lane)
            if i is None:
                continue
            if offset <= 1e-6:
                first.setdefault((k, g), []).append(i)
            if self.stop_m[i] >= 0:
                ahead.setdefault((k, g), []).append((float(offset + self.stop_m[i]), self.foes[i]))
        self._first = {key: np.asarray(v, np.int64) for key, v in first.items()}
        self._ahead = {key: (min(d for d, _ in items), np.unique(np.concatenate([f for _, f in items])))
                       for key, items in ahead.items()}
        self._none = np.zeros(0, np.int64)

    def first_lanes(self, junction: int, group: int) -> np.ndarray:
        """Internal lane indices a vehicle of ``group`` enters first."""
        return self._first.get((junction, group), self._none)

    def ahead(self, junction: int, group: int) -> tuple[float, np.ndarray]:
        """``(metres from the line to the nearest internal stop of the group, foe lanes of all its stops)``."""
        return self._ahead.get((junction, group), (0.0, self._none))


def _clear_ego(dist_m, speed, length_m, params: rs.ReservationParams):
    """A granted RV's bound to clear the junction: ego_accel up to max(ego_v_floor, v), no approach cap."""
    return rs.clear_time_max(dist_m, speed, length_m, np.inf, params, ego=True, halted_inside_never=False)


# Called on padded rows (bucket sizes), so each compiles once per size class; eagerly on ragged rows
# the waiting check compiled every op per new length (3 s of a 600-step run).
_GRANT = jax.jit(rs.grant, static_argnames=("params",))
_SELECT = jax.jit(ph.select_phase, static_argnames=("params",))
_CLEAR_EGO = jax.jit(_clear_ego, static_argnames=("params",))
_PRESSURE = jax.jit(ph.movement_pressure, static_argnames=("n_junctions", "wait_scale_s"))


def _pad(a: np.ndarray, pad: int, value) -> np.ndarray:
    a = np.asarray(a)
    return np.concatenate([a, np.full(pad, value, a.dtype)]) if pad else a
