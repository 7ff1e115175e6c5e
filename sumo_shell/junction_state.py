"""Per-step junction state for Stop/Go control, read from a Snapshot (numpy, host side).

For every vehicle this module knows, from its route, the next RV-controlled
junction it will enter, its movement there and its distance to the entrance
line measured along the route (not only on the current segment, which can be
a few metres long on OSM networks). Routes are read from SUMO once per
vehicle (``sumo_shell.state.RouteBook``) and again only after the session
gave it a new route; per step, only vehicles that moved onto a new segment
take a Python path. Everything here reads a ``Snapshot`` and a ``StateView``;
nothing acts on the simulation.

``JunctionTraffic`` arrays for the policy are built with numpy scatters
(vehicles in the 100 m approach zone per direction, vehicles inside the
junction with their fraction along the internal path).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from sumo_shell.junctions import JunctionLayout
from sumo_shell.network import RoadNetwork
from sumo_shell.state import WAITING_SPEED, Snapshot, StateView

__all__ = ["JunctionTables", "junction_tables", "link_tables", "lane_leaders", "bucket_size", "Approaches", "RouteLookahead", "InnerVehicles", "inner_vehicles", "traffic_arrays"]

_FAR = np.float32(1e9)


@dataclass(frozen=True)
class JunctionTables:
    """Static lookup tables of the controlled junctions (``J`` of them).

    Attributes:
      ids: junction ids, index order.
      conflicts: ``(J, 8, 8) bool``; movement_mask: ``(J, 8) bool``.
      pair_move: ``(from segment, to segment) -> (junction, direction)``.
      internal: internal lane id -> ``(junction, direction, offset_m, chain_m)``.
      crossing_m: ``(from segment, to segment) -> metres`` driven inside the junction between them.
      inner: per ``RoadNetwork.internal_lanes`` entry, ``(L, 4)`` columns junction (-1: not a
        controlled junction's), direction, offset along the chain m, chain length m (``internal`` as an array; float64).
      stop_m: ``(L,) float32`` per internal lane of a controlled junction that ends at an internal junction (a left
        turn's wait inside), its length m (where that wait is); -1 elsewhere.
      stop_foes: ``(L, K) int32`` the internal lanes (``RoadNetwork.internal_lanes`` indices, -1 padded) whose
        vehicles SUMO's drivers expect a vehicle waiting there to let pass.
      stop_approaches: ``(L, A) int32`` the segments (-1 padded) whose approaching vehicles it must let pass there.
    """

    ids: tuple[str, ...]
    conflicts: np.ndarray
    movement_mask: np.ndarray
    pair_move: dict[tuple[int, int], tuple[int, int]]
    internal: dict[str, tuple[int, int, float, float]]
    crossing_m: dict[tuple[int, int], float]
    inner: np.ndarray = field(default_factory=lambda: np.zeros((0, 4), np.float64))
    stop_m: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    stop_foes: np.ndarray = field(default_factory=lambda: np.zeros((0, 1), np.int32))
    stop_approaches: np.ndarray = field(default_factory=lambda: np.zeros((0, 1), np.int32))

    @property
    def n(self) -> int:
        return len(self.ids)


def junction_tables(layout: JunctionLayout, network: RoadNetwork) -> JunctionTables:
    """Tables for ``layout`` with segment ids resolved through ``network``."""
    pair_move, internal = {}, {}
    for k, j in enumerate(layout.controlled):
        for (a, b), d in j.edge_movement.items():
            if a in network.index and b in network.index:
                pair_move[(network.index[a], network.index[b])] = (k, d)
        for lane, (d, off, total) in j.internal_position.items():
            internal[lane] = (k, d, off, total)
    n = len(layout.controlled)
    conflicts = np.stack([j.conflicts for j in layout.controlled]) if n else np.zeros((0, 8, 8), bool)
    mask = np.stack([j.movement_mask for j in layout.controlled]) if n else np.zeros((0, 8), bool)
    idx = network.index
    crossing = {(idx[a], idx[b]): m for (a, b), m in layout.crossing_m.items() if a in idx and b in idx}
    ids = tuple(j.id for j in layout.controlled)
    stop_m, stop_foes, stop_approaches = _internal_stops(layout, network)
    return JunctionTables(ids, conflicts, mask, pair_move, internal, crossing, _inner_array(internal, network), stop_m,
                          stop_foes, stop_approaches)  # fmt: skip


def _internal_stops(layout: JunctionLayout, network: RoadNetwork) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``JunctionTables.stop_m``, ``stop_foes`` and ``stop_approaches`` for ``layout``'s controlled junctions."""
    mine = {ln for j in layout.controlled for ln in j.internal_position}
    mine |= {ln for j in layout.controlled if j.links is not None for ln in j.links.internal}
    index, n_lanes = network.internal_index, len(network.internal_lanes)
    rows = {}
    for ln, (_, foes, inc) in layout.internal_stops.items():
        if ln in mine and ln in index:
            edges = sorted({network.index[e] for e in (x.rsplit("_", 1)[0] for x in inc) if e in network.index})
            rows[index[ln]] = ([index[f] for f in foes if f in index], edges)
    stop_m = np.full(n_lanes, -1.0, np.float32)
    stop_foes = np.full((n_lanes, max([len(f) for f, _ in rows.values()] + [1])), -1, np.int32)
    stop_approaches = np.full((n_lanes, max([len(e) for _, e in rows.values()] + [1])), -1, np.int32)
    for k, (foes, edges) in rows.items():
        stop_m[k] = layout.internal_stops[network.internal_lanes[k]][0]
        stop_foes[k, : len(foes)] = foes
        stop_approaches[k, : len(edges)] = edges
    return stop_m, stop_foes, stop_approaches


def _inner_array(internal: dict[str, tuple[int, int, float, float]], network: RoadNetwork) -> np.ndarray:
    out = np.zeros((len(network.internal_lanes), 4), np.float64)
    out[:, 0] = -1.0
    for lane, row in internal.items():
        k = network.internal_index.get(lane)
        if k is not None:
            out[k] = row
    return out


def link_tables(layout: JunctionLayout, network: RoadNetwork) -> JunctionTables:
    """Tables over every link group (``ControlledJunction.links``), right turns included.

    ``pair_move`` and ``internal`` map to ``(junction, group)`` instead of
    ``(junction, movement)``, so a ``RouteLookahead`` over these tables reports
    each vehicle's link group in ``Approaches.direction``.
    """
    base = junction_tables(layout, network)
    pair_move, internal = {}, {}
    for k, j in enumerate(layout.controlled):
        for g, (a, b) in enumerate(j.links.pairs):
            if a in network.index and b in network.index:
                pair_move[(network.index[a], network.index[b])] = (k, g)
        for lane, (g, off, total) in j.links.internal.items():
            internal[lane] = (k, g, off, total)
    return JunctionTables(
        base.ids, base.conflicts, base.movement_mask, pair_move, internal, base.crossing_m, _inner_array(internal, network),
        base.stop_m, base.stop_foes, base.stop_approaches,
    )


_VEHICLE_M = 5.0  # a leader whose gap plus this is short of the line is still before it


def lane_leaders(state: StateView, snap: Snapshot, dist_m: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Mask over ``rows``: no other vehicle between the vehicle and its entrance line (``state.leaders``)."""
    if rows.size == 0:
        return np.ones(0, bool)
    dist = dist_m[rows].astype(np.float64)
    gap = state.leaders(snap.vid[rows], dist)
    return ~(gap + _VEHICLE_M < dist)


class Approaches(NamedTuple):
    """Per snapshot row: the next controlled junction on the vehicle's route.

    ``junction``/``direction`` ``(V,) int32`` (-1: none within reach or not on
    a road segment), ``dist_m`` ``(V,) float32`` to the entrance line,
    ``wait_s`` ``(V,) float32`` seconds halted since it began approaching it.
    """

    junction: np.ndarray
    direction: np.ndarray
    dist_m: np.ndarray
    wait_s: np.ndarray


class RouteLookahead:
    """Tracks each vehicle's position on its route and its next controlled junction.

    Args:
      tables: the junction tables; network: segment lengths.
      reach_m: junctions farther than this along the route are ignored.
      through_internal: a vehicle on an internal lane (of a junction not in the
        tables) keeps the junction it was approaching, its distance dead-reckoned
        from its speed; otherwise it reports none until it is on a segment again.
    """

    def __init__(
        self, tables: JunctionTables, network: RoadNetwork, *, reach_m: float = 200.0, through_internal: bool = False
    ) -> None:
        self.tables = tables
        self.length = np.asarray(network.graph.length, np.float32)
        self.reach_m = reach_m
        self.through_internal = through_internal
        self._routes: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]] = {}
        self._ptr: dict[int, int] = {}
        size = 0
        self._version = np.zeros(size, np.int32)  # per vid: the route version last seen
        self._seg = np.full(size, -2, np.int32)  # per vid: segment the cached values belong to
        self._j = np.full(size, -1, np.int32)
        self._d = np.full(size, -1, np.int32)
        self._extra = np.full(size, _FAR, np.float32)  # metres from the segment's end to the line
        self._key = np.full(size, -1, np.int32)  # junction * 8 + direction being approached
        self._wait = np.zeros(size, np.float32)
        self._dist = np.full(size, _FAR, np.float32)  # last distance to the line

    def _grow(self, need: int) -> None:
        have = self._seg.size
        if need <= have:
            return
        extra = max(need, 2 * have, 256) - have
        self._seg = np.pad(self._seg, (0, extra), constant_values=-2)
        self._j = np.pad(self._j, (0, extra), constant_values=-1)
        self._d = np.pad(self._d, (0, extra), constant_values=-1)
        self._extra = np.pad(self._extra, (0, extra), constant_values=_FAR)
        self._key = np.pad(self._key, (0, extra), constant_values=-1)
        self._wait = np.pad(self._wait, (0, extra))
        self._dist = np.pad(self._dist, (0, extra), constant_values=_FAR)
        self._version = np.pad(self._version, (0, extra))

    def _route_table(self, route: list[int]):
        """Per route position: next junction, direction and metres from the position's end to its line."""
        n = len(route)
        nj = np.full(n, -1, np.int32)
        nd = np.full(n, -1, np.int32)
        extra = np.full(n, _FAR, np.float32)
        nxt_j, nxt_d, nxt_extra = -1, -1, _FAR
        for i in range(n - 1, -1, -1):
            hit = self.tables.pair_move.get((route[i], route[i + 1])) if i + 1 < n else None
            if hit is not None:
                nxt_j, nxt_d, nxt_extra = hit[0], hit[1], np.float32(0.0)
            elif i + 1 < n and route[i + 1] >= 0:
                inside = self.tables.crossing_m.get((route[i], route[i + 1]), 0.0)
                nxt_extra = np.float32(nxt_extra + self.length[route[i + 1]] + inside)
            else:
                nxt_j, nxt_d, nxt_extra = -1, -1, _FAR
            if nxt_extra <= self.reach_m:
                nj[i], nd[i], extra[i] = nxt_j, nxt_d, nxt_extra
        return np.asarray(route, np.int32), nj, nd, extra

    def _refresh(self, state: StateView, vid: int, seg: int, version: int) -> None:
        cached = self._routes.get(vid)
        if cached is None or cached[4] != version:
            idx, route = state.routes.route(vid)
            cached = (*self._route_table(route), version)
            self._routes[vid] = cached
            self._ptr[vid] = max(int(idx), 0)
        segs, nj, nd, extra, _ = cached
        start = self._ptr.get(vid, 0)
        self._seg[vid] = seg
        if start < segs.size and segs[start] == seg:  # the first match at or after ``start``: usually here
            p = start
        elif start + 1 < segs.size and segs[start + 1] == seg:  # or the next one
            p = start + 1
        else:
            hits = np.flatnonzero(segs[start:] == seg)
            if hits.size == 0:
                self._j[vid], self._d[vid], self._extra[vid] = -1, -1, _FAR
                return
            p = start + int(hits[0])
        self._ptr[vid] = p
        self._j[vid], self._d[vid], self._extra[vid] = nj[p], nd[p], extra[p]

    def update(self, state: StateView, snap: Snapshot) -> Approaches:
        """Advances every vehicle's route position to this snapshot; needs ``snap.lane_pos``."""
        vid, seg = snap.vid, snap.segment
        if vid.size:
            self._grow(int(vid.max()) + 1)
        on_road = seg >= 0
        version = state.routes.versions(vid)
        rerouted = version != self._version[vid]  # given a new route since the last step: read it again
        self._version[vid] = version
        stale = on_road & ((self._seg[vid] != seg) | rerouted)
        for k in np.flatnonzero(stale).tolist():
            self._refresh(state, int(vid[k]), int(seg[k]), int(version[k]))
        # on an internal lane: no junction, or (through_internal) the one ahead, dead-reckoned
        carried = ~on_road & self.through_internal & (self._dist[vid] < _FAR)
        j = np.where(on_road | carried, self._j[vid], -1).astype(np.int32)
        d = np.where(on_road | carried, self._d[vid], -1).astype(np.int32)
        seg_len = self.length[np.maximum(seg, 0)]
        dist = np.where(j >= 0, np.maximum(seg_len - snap.lane_pos, 0.0) + self._extra[vid], _FAR).astype(np.float32)
        if self.through_internal:
            reckoned = np.maximum(self._dist[vid] - snap.speed * state.step_length_s, 0.0)
            dist = np.where(carried & (j >= 0), reckoned, dist).astype(np.float32)
            self._dist[vid] = np.where(j >= 0, dist, _FAR)
        # halted seconds since the vehicle began approaching this junction movement
        key = np.where(j >= 0, j * 1024 + d, -1).astype(np.int32)  # d: a movement (< 8) or a link group
        moved_on = on_road & (self._key[vid] != key)
        self._wait[vid[moved_on]] = 0.0
        self._key[vid[on_road]] = key[on_road]
        halted = (j >= 0) & (snap.speed < WAITING_SPEED)
        self._wait[vid[halted]] += state.step_length_s
        wait = np.where(j >= 0, self._wait[vid], 0.0).astype(np.float32)
        return Approaches(j, d, dist, wait)

    def forget_absent(self, present: set[int]) -> None:
        """Drops cached routes of vehicles not in ``present`` (they left the network)."""
        for v in [v for v in self._routes if v not in present]:
            del self._routes[v]
            self._ptr.pop(v, None)


def ids_in(vids: np.ndarray, ids) -> np.ndarray:
    """``(R,) bool``: each of ``vids`` is one of ``ids`` (a dict's keys or a set of vehicle indices)."""
    return np.isin(vids, np.fromiter(ids, np.int64, count=len(ids)))


def hold_speeds(dist_m: np.ndarray, dt: float, *, margin_m: float, comfort_decel: float, speed: np.ndarray | None = None) -> np.ndarray:
    """Speeds for the next step that halt each vehicle ``margin_m`` before its line (``(H,)`` m -> m/s, float64).

    On the comfortable braking curve ``sqrt(2 b room)``, capped at ``room / dt`` (SUMO moves ``v * dt`` per
    step); 0 within 0.1 m. With ``speed`` (m/s), a vehicle above the curve instead brakes at the constant
    deceleration that still stops in ``room`` (the phase controller); without, every vehicle gets the curve.
    """
    room = np.maximum(np.asarray(dist_m, np.float64) - margin_m, 0.0)
    out = np.minimum(np.sqrt(2.0 * comfort_decel * room), room / dt)
    if speed is not None:
        v = np.asarray(speed, np.float64)
        with np.errstate(divide="ignore", invalid="ignore"):
            needed = v * v / (2.0 * room)
        out = np.where(needed <= comfort_decel, out, np.maximum(v - needed * dt, 0.0))
    return np.where(room < 0.1, 0.0, out)


class InnerVehicles(NamedTuple):
    """Vehicles inside controlled junctions: snapshot ``row``, ``junction``, ``direction``, ``frac`` along the path,
    ``progress_m`` metres driven along it."""

    row: np.ndarray
    junction: np.ndarray
    direction: np.ndarray
    frac: np.ndarray
    progress_m: np.ndarray


def inner_vehicles(snap: Snapshot, tables: JunctionTables) -> InnerVehicles:
    """Places each vehicle inside a controlled junction from ``snap.internal_lane`` (numpy, no SUMO call)."""
    if snap.internal_lane is None:
        raise ValueError("junction control needs internal lanes: run the session with SessionConfig(lane_positions=True)")
    rows = np.flatnonzero((snap.segment < 0) & (snap.internal_lane >= 0))
    hit = tables.inner[snap.internal_lane[rows]] if tables.inner.size else np.zeros((rows.size, 4))
    keep = hit[:, 0] >= 0
    rows, hit = rows[keep], hit[keep]
    along = hit[:, 2] + snap.lane_pos[rows]
    frac = np.clip(along / np.maximum(hit[:, 3], 1e-6), 0.0, 1.0)
    return InnerVehicles(
        rows.astype(np.int64), hit[:, 0].astype(np.int32), hit[:, 1].astype(np.int32), frac.astype(np.float32),
        np.maximum(along, 0.0).astype(np.float32),
    )


def bucket_size(n: int, minimum: int) -> int:
    """The smallest ``minimum * 2**k`` that holds ``n`` rows (padding size classes, so kernels compile once per class)."""
    size = minimum
    while size < n:
        size *= 2
    return size


def _scatter(junction: np.ndarray, n_junctions: int, columns: list[np.ndarray], minimum: int):
    """Rows grouped by junction into ``(J, width)`` arrays plus a mask (width a power-of-two bucket)."""
    counts = np.bincount(junction, minlength=n_junctions) if junction.size else np.zeros(n_junctions, np.int64)
    width = bucket_size(int(counts.max()) if counts.size else 0, minimum)
    order = np.argsort(junction, kind="stable")
    js = junction[order]
    first = np.concatenate([[0], np.cumsum(counts)[:-1]]) if n_junctions else np.zeros(0, np.int64)
    rank = np.arange(js.size) - first[js] if js.size else np.zeros(0, np.int64)
    mask = np.zeros((n_junctions, width), bool)
    mask[js, rank] = True
    outs = []
    for col in columns:
        out = np.zeros((n_junctions, width), col.dtype)
        out[js, rank] = col[order]
        outs.append(out)
    return outs, mask


def traffic_arrays(tables: JunctionTables, appr: Approaches, inner: InnerVehicles, *, queue_zone_m: float):
    """Numpy fields of a batched ``mtjax.intersection.JunctionTraffic`` (leading axis ``J``)."""
    q = np.flatnonzero((appr.junction >= 0) & (appr.dist_m <= queue_zone_m))
    (q_dir, q_wait), q_mask = _scatter(appr.junction[q], tables.n, [appr.direction[q], appr.wait_s[q]], 32)
    (i_dir, i_frac), i_mask = _scatter(inner.junction, tables.n, [inner.direction, inner.frac], 16)
    return q_dir, q_wait, q_mask, i_dir, i_frac, i_mask, tables.movement_mask
