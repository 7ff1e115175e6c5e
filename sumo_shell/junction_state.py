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
from itertools import chain
from typing import NamedTuple

import numpy as np

from sumo_shell.junctions import JunctionLayout
from sumo_shell.network import RoadNetwork
from sumo_shell.state import WAITING_SPEED, Snapshot, StateView

__all__ = ["JunctionTables", "junction_tables", "link_tables", "lane_leaders", "bucket_size", "Approaches", "RouteLookahead", "InnerVehicles", "inner_vehicles", "traffic_arrays", "rows_of", "ids_in"]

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
    ``wait_s`` ``(V,) float32`` seconds halted since it began approaching it,
    ``limit_ahead`` ``(V,) float32`` the fastest speed limit of the segments from the vehicle's
    to the junction's approach, both included, m/s (0 without a junction; None where not tracked).
    """

    junction: np.ndarray
    direction: np.ndarray
    dist_m: np.ndarray
    wait_s: np.ndarray
    limit_ahead: np.ndarray | None = None


class RouteLookahead:
    """Tracks each vehicle's position on its route and its next controlled junction.

    Each route's table (per route position: next junction, movement, metres to its line) is built
    once per route read and kept in one flat pool, so the per-step advance of the vehicles that
    moved onto a new segment is a few numpy gathers; only a vehicle that needs its route read
    (new, or given a new route) or that is not on its next route position takes a Python path.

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
        self.speed = np.asarray(network.graph.speed, np.float32)
        self.reach_m = reach_m
        self.through_internal = through_internal
        e = self._n_segments = int(self.length.size)
        moves = sorted((a * e + b, jd) for (a, b), jd in tables.pair_move.items())
        self._move_codes = np.asarray([c for c, _ in moves], np.int64)  # sorted (from * E + to) codes
        self._move_j = np.asarray([jd[0] for _, jd in moves], np.int32)
        self._move_d = np.asarray([jd[1] for _, jd in moves], np.int32)
        cross = sorted((a * e + b, m) for (a, b), m in tables.crossing_m.items())
        self._cross_codes = np.asarray([c for c, _ in cross], np.int64)
        self._cross_m = np.append(np.asarray([m for _, m in cross], np.float64), 0.0)  # [-1]: no crossing, 0 m
        self._pool = _RoutePool()
        size = 0
        self._version = np.zeros(size, np.int32)  # per vid: the route version last seen
        self._seg = np.full(size, -2, np.int32)  # per vid: segment the cached values belong to
        self._j = np.full(size, -1, np.int32)
        self._d = np.full(size, -1, np.int32)
        self._extra = np.full(size, _FAR, np.float32)  # metres from the segment's end to the line
        self._limit = np.zeros(size, np.float32)  # fastest limit from the segment to the approach, m/s
        self._key = np.full(size, -1, np.int32)  # junction * 8 + direction being approached
        self._wait = np.zeros(size, np.float32)
        self._dist = np.full(size, _FAR, np.float32)  # last distance to the line
        self._route_version = np.full(size, -1, np.int32)  # per vid: version of the pooled route (-1: none)
        self._ptr = np.zeros(size, np.int64)  # per vid: position on the pooled route

    def _grow(self, need: int) -> None:
        have = self._seg.size
        if need <= have:
            return
        extra = max(need, 2 * have, 256) - have
        self._seg = np.pad(self._seg, (0, extra), constant_values=-2)
        self._j = np.pad(self._j, (0, extra), constant_values=-1)
        self._d = np.pad(self._d, (0, extra), constant_values=-1)
        self._extra = np.pad(self._extra, (0, extra), constant_values=_FAR)
        self._limit = np.pad(self._limit, (0, extra))
        self._key = np.pad(self._key, (0, extra), constant_values=-1)
        self._wait = np.pad(self._wait, (0, extra))
        self._dist = np.pad(self._dist, (0, extra), constant_values=_FAR)
        self._version = np.pad(self._version, (0, extra))
        self._route_version = np.pad(self._route_version, (0, extra), constant_values=-1)
        self._ptr = np.pad(self._ptr, (0, extra))
        self._pool.grow(self._seg.size)

    def _route_tables(self, routes: list[list[int]]):
        """The tables of several routes at once, laid end to end: ``(sizes (R,), seg, j, d, extra, limit)``,
        each table column ``(sum sizes,)``.

        A position's line is that of the first junction movement at or after it on its route; the
        metres are the segments and junction crossings driven to reach it, ``limit`` the fastest speed
        limit of the segments from the position to that movement's approach (both included). A segment
        not in the network (-1) ends the look-ahead, as the route's end does; farther than ``reach_m``: none.
        """
        sizes = np.fromiter(map(len, routes), np.int64, count=len(routes))
        r = np.fromiter(chain.from_iterable(routes), np.int64, count=int(sizes.sum()))
        n = r.size
        nj = np.full(n, -1, np.int32)
        nd = np.full(n, -1, np.int32)
        extra = np.full(n, _FAR, np.float32)
        limit = np.zeros(n, np.float32)
        if n == 0:
            return sizes, r.astype(np.int32), nj, nd, extra, limit
        nxt = np.append(r[1:], -1)  # the segment after each position, -1 past its route's end
        nxt[np.cumsum(sizes)[sizes > 0] - 1] = -1
        ends = nxt < 0  # nothing known beyond
        code = np.where(ends, -1, r * self._n_segments + nxt)
        is_move, move = _lookup(self._move_codes, code)
        _, cross = _lookup(self._cross_codes, code)
        step_len = np.where(ends | is_move, 0.0, self.length[np.maximum(nxt, 0)]).astype(np.float32)
        step_in = np.where(ends | is_move, 0.0, self._cross_m[cross]).astype(np.float32)
        reset = is_move | ends  # where the distance to the next line restarts: 0 at a movement, none past the end
        at = np.arange(n)
        k = np.minimum.accumulate(np.where(reset, at, n)[::-1])[::-1]  # nearest reset at or after: on the same route
        # which positions are within reach, from a float64 estimate (a suffix sum; off by float rounding only)
        after = np.append(np.cumsum((step_len.astype(np.float64) + step_in)[::-1])[::-1], 0.0)
        near = is_move[k] & (after[at] - after[k] <= self.reach_m * (1.0 + 1e-4) + 1e-3)
        # the fastest limit from each position to its reset, a suffix max within each run of positions sharing k:
        # offsets that grow as k falls keep every later run's values below this one's
        run_off = (n - k).astype(np.float64) * _LIMIT_SPAN
        own = np.where(r >= 0, self.speed[np.maximum(r, 0)], 0.0).astype(np.float64)
        ahead_max = np.maximum.accumulate((own + run_off)[::-1])[::-1] - run_off
        metres = _walk_metres(k[near], k[near] - at[near], step_len, step_in)
        within = metres <= self.reach_m
        keep = np.flatnonzero(near)[within]
        hit = move[k[keep]]
        nj[keep], nd[keep], extra[keep] = self._move_j[hit], self._move_d[hit], metres[within]
        limit[keep] = ahead_max[keep]
        return sizes, r.astype(np.int32), nj, nd, extra, limit

    def _advance(self, state: StateView, vid: np.ndarray, seg: np.ndarray, version: np.ndarray) -> None:
        """Places vehicles ``vid`` that moved onto segment ``seg`` (or were rerouted) on their routes.

        A route is read (and its table pooled) when the vehicle has none or a newer version; then the
        vehicle's position is the first match of ``seg`` at or after its last one: its last or next
        position (numpy), or found by a search of the rest of the route (Python, rare). A segment not
        on the route leaves no junction ahead.
        """
        pool = self._pool
        read = np.flatnonzero((pool.off[vid] < 0) | (self._route_version[vid] != version))
        if read.size:
            readers = vid[read]
            places, routes = zip(*map(state.routes.route, readers.tolist()))
            pool.put(readers, *self._route_tables(routes))
            self._route_version[readers] = version[read]
            self._ptr[readers] = np.maximum(np.asarray(places, np.int64), 0)
        off, n, start = pool.off[vid], pool.n[vid], self._ptr[vid]
        last = max(pool.used - 1, 0)
        here = (start < n) & (pool.seg[np.minimum(off + start, last)] == seg)
        found = here | ((start + 1 < n) & (pool.seg[np.minimum(off + start + 1, last)] == seg))
        pos = np.where(here, start, start + 1)
        for k in np.flatnonzero(~found).tolist():  # not at its last or next position: search the rest
            hits = np.flatnonzero(pool.seg[off[k] + start[k] : off[k] + n[k]] == seg[k])
            if hits.size:
                pos[k], found[k] = start[k] + int(hits[0]), True
        self._seg[vid] = seg
        v, at = vid[found], off[found] + pos[found]
        self._ptr[v] = pos[found]
        self._j[v], self._d[v], self._extra[v], self._limit[v] = pool.j[at], pool.d[at], pool.extra[at], pool.limit[at]
        lost = vid[~found]
        self._j[lost], self._d[lost], self._extra[lost], self._limit[lost] = -1, -1, _FAR, 0.0

    def update(self, state: StateView, snap: Snapshot) -> Approaches:
        """Advances every vehicle's route position to this snapshot; needs ``snap.lane_pos``."""
        vid, seg = snap.vid, snap.segment
        if vid.size:
            self._grow(int(vid.max()) + 1)
        on_road = seg >= 0
        version = state.routes.versions(vid)
        rerouted = version != self._version[vid]  # given a new route since the last step: read it again
        self._version[vid] = version
        stale = np.flatnonzero(on_road & ((self._seg[vid] != seg) | rerouted))
        if stale.size:
            self._advance(state, vid[stale], seg[stale], version[stale])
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
        limit = np.where(j >= 0, self._limit[vid], 0.0).astype(np.float32)
        return Approaches(j, d, dist, wait, limit)

    def forget_absent(self, present: np.ndarray | set[int]) -> None:
        """Drops the pooled routes of vehicles not in ``present`` (vehicle indices: they left the network)."""
        vids = present if isinstance(present, np.ndarray) else np.fromiter(present, np.int64, count=len(present))
        held = self._pool.off >= 0
        held[vids[vids < held.size]] = False
        self._pool.drop(np.flatnonzero(held))


_LIMIT_SPAN = 1.0e4  # m/s: above any speed limit (the suffix max's offset between runs)


def _walk_metres(head: np.ndarray, depth: np.ndarray, step_len: np.ndarray, step_in: np.ndarray) -> np.ndarray:
    """``(m,) float32``: metres from each of ``m`` positions to its line, summed in float32 as a walk back from the
    line does, one addition per segment length and one per junction crossing (so every float rounds as it
    did when the tables were built route by route: the runs' decisions depend on these metres bit for bit).

    Position ``head - depth`` is ``depth >= 0`` positions before its line's position ``head``; ``step_len`` /
    ``step_in`` ``(n,) float32`` the segment after each position and the metres inside the junction to it.
    """
    if head.size == 0 or int(depth.max()) == 0:
        return np.zeros(head.size, np.float32)
    heads, row = np.unique(head, return_inverse=True)
    width = int(depth.max())
    pos = heads[:, None] - np.arange(1, width + 1)[None, :]  # (H, width): positions walked back from each line
    ok = pos >= 0
    terms = np.zeros((heads.size, 2 * width), np.float32)
    terms[:, 0::2] = np.where(ok, step_len[np.maximum(pos, 0)], 0.0)
    terms[:, 1::2] = np.where(ok, step_in[np.maximum(pos, 0)], 0.0)
    walked = np.add.accumulate(terms, axis=1, dtype=np.float32)  # sequential, as the walk adds
    return np.where(depth > 0, walked[row, np.maximum(2 * depth - 1, 0)], np.float32(0.0))


def _lookup(sorted_codes: np.ndarray, codes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(found (n,) bool, index (n,) int64)`` of ``codes`` in ``sorted_codes`` (index -1 where not found)."""
    if sorted_codes.size == 0:
        return np.zeros(codes.shape, bool), np.full(codes.shape, -1, np.int64)
    pos = np.minimum(np.searchsorted(sorted_codes, codes), sorted_codes.size - 1)
    found = sorted_codes[pos] == codes
    return found, np.where(found, pos, -1)


class _RoutePool:
    """Route tables of many vehicles in flat arrays: vehicle ``v``'s positions are ``[off[v], off[v] + n[v])``
    of ``seg`` (segment), ``j`` / ``d`` (next junction and movement, -1: none within reach), ``extra``
    (metres from the position's end to that line) and ``limit`` (the fastest limit on the way there, m/s).
    Dropped routes leave holes, squeezed out once they outnumber the held positions."""

    squeeze_above = 65536  # positions written before holes are squeezed out

    def __init__(self, capacity: int = 4096) -> None:
        self.off = np.full(0, -1, np.int64)  # per vid, -1: no route held
        self.n = np.zeros(0, np.int64)
        self.seg = np.zeros(capacity, np.int32)
        self.j = np.zeros(capacity, np.int32)
        self.d = np.zeros(capacity, np.int32)
        self.extra = np.zeros(capacity, np.float32)
        self.limit = np.zeros(capacity, np.float32)
        self.used = 0  # positions written (held or dropped)
        self.held = 0  # positions of held routes

    def grow(self, vehicles: int) -> None:
        if self.off.size < vehicles:
            self.off = np.pad(self.off, (0, vehicles - self.off.size), constant_values=-1)
            self.n = np.pad(self.n, (0, vehicles - self.n.size))

    def put(self, vids: np.ndarray, sizes: np.ndarray, seg: np.ndarray, j: np.ndarray, d: np.ndarray,
            extra: np.ndarray, limit: np.ndarray) -> None:
        """Holds the route tables of ``vids`` (distinct; replacing those they held), laid end to end in
        ``seg`` / ``j`` / ``d`` / ``extra`` / ``limit`` with ``sizes`` positions each."""
        k = seg.size
        if self.used + k > self.seg.size:
            self._resize(max(2 * self.seg.size, self.used + k))
        self.held -= int(self.n[vids].sum())  # 0 where none was held
        a = self.used
        self.seg[a : a + k], self.j[a : a + k], self.d[a : a + k], self.extra[a : a + k] = seg, j, d, extra
        self.limit[a : a + k] = limit
        self.off[vids] = a + np.concatenate([[0], np.cumsum(sizes)[:-1]])
        self.n[vids] = sizes
        self.used += k
        self.held += k

    def drop(self, vids: np.ndarray) -> None:
        """Forgets the routes of ``vids`` (each holding one)."""
        if vids.size:
            self.held -= int(self.n[vids].sum())
            self.off[vids], self.n[vids] = -1, 0
        if self.used > self.squeeze_above and self.used > 2 * self.held:
            self._squeeze()

    def _resize(self, capacity: int) -> None:
        for name in ("seg", "j", "d", "extra", "limit"):
            old = getattr(self, name)
            new = np.zeros(capacity, old.dtype)
            new[: self.used] = old[: self.used]
            setattr(self, name, new)

    def _squeeze(self) -> None:
        live = np.flatnonzero(self.off >= 0)
        n = self.n[live]
        new_off = np.concatenate([[0], np.cumsum(n)[:-1]]).astype(np.int64) if live.size else np.zeros(0, np.int64)
        src = np.repeat(self.off[live] - new_off, n) + np.arange(int(n.sum()))
        for name in ("seg", "j", "d", "extra", "limit"):
            arr = getattr(self, name)
            arr[: src.size] = arr[src]  # the gather copies before the write
        self.off[live] = new_off
        self.used = self.held = int(src.size)


def rows_of(vids: np.ndarray, snapshot_vid: np.ndarray) -> np.ndarray:
    """``(n,) int64`` row of each of ``vids`` (vehicle indices, >= 0) in a snapshot's ``vid``, -1 where absent."""
    vids = np.asarray(vids, np.int64)
    row = np.full(max(int(vids.max(initial=-1)), int(snapshot_vid.max(initial=-1))) + 1, -1, np.int64)
    row[snapshot_vid] = np.arange(snapshot_vid.size)
    return row[vids]


def ids_in(vids: np.ndarray, ids) -> np.ndarray:
    """``(R,) bool``: each of ``vids`` (vehicle indices, >= 0) is one of ``ids`` (a dict's keys or a set of them)."""
    vids = np.asarray(vids, np.int64)
    if not len(ids) or not vids.size:
        return np.zeros(vids.shape, bool)
    keys = np.fromiter(ids, np.int64, count=len(ids))
    table = np.zeros(max(int(vids.max()), int(keys.max())) + 1, bool)  # a lookup table: cheaper than np.isin's sort
    table[keys] = True
    return table[vids]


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
