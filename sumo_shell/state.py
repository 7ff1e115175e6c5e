"""Reading the simulation's state: one numpy ``Snapshot`` per step, the route book, batched queries.

This is the read half of the session (``sumo_shell.session`` starts, steps and
acts). Controllers get a ``StateView`` (this module's ``SimState``, or a
recorded one in tests) next to each step's snapshot: it answers the few
questions a snapshot column does not (routes, leaders, this step's collisions)
and has no way to act. Only libsumo *getters* are called here.
"""

from __future__ import annotations

from itertools import chain, repeat
from typing import NamedTuple, Protocol, Sequence

import numpy as np

from sumo_shell.network import RoadNetwork

__all__ = ["Snapshot", "StateView", "RouteView", "SimState", "RouteBook", "Collision", "WAITING_SPEED"]

WAITING_SPEED = 0.1  # m/s: SUMO counts a vehicle as waiting below this speed
MOVE_SLACK_M = 0.01  # the reckoned reader reads a lane again when (x, y) moved more than speed * step + this


class Snapshot(NamedTuple):
    """All vehicles in the network at one step (numpy, ``V`` vehicles).

    Attributes:
      time_s: simulation time after the step, s.
      vid: ``(V,) int32`` stable vehicle index (order of first appearance).
      segment: ``(V,) int32`` segment index, -1 on an internal junction lane.
      lane_pos: ``(V,) float32`` position along the lane, m (NaN unless
        ``SessionConfig.lane_positions``).
      x, y: ``(V,) float32`` position, m.
      speed: ``(V,) float32`` m/s.
      waiting: ``(V,) float32`` seconds spent below 0.1 m/s since departure.
      is_rv: ``(V,) bool``.
      internal_lane: ``(V,) int32`` index into ``RoadNetwork.internal_lanes`` of a vehicle inside a
        junction, -1 on a segment (all -1 unless ``SessionConfig.lane_positions``).
      speed_factor: ``(V,) float32`` SUMO's speed factor of each vehicle, read once when it is first
        seen: it never drives faster than this times its lane's limit (its driver's top speed).
        ``None`` where not read (hand-built snapshots).
    """

    time_s: float
    vid: np.ndarray
    segment: np.ndarray
    lane_pos: np.ndarray
    x: np.ndarray
    y: np.ndarray
    speed: np.ndarray
    waiting: np.ndarray
    is_rv: np.ndarray
    internal_lane: np.ndarray | None = None
    speed_factor: np.ndarray | None = None


class Collision(NamedTuple):
    """One collision of the last step (SUMO ids: the host side only).

    ``after_teleport``: one of the two ended a teleport within ``TELEPORT_WINDOW_S`` before it (SUMO put it
    back on its route where it found room, which need not be clear of a junction's crossing traffic).
    """

    collider: str
    victim: str
    collider_rv: bool
    victim_rv: bool
    lane: str
    after_teleport: bool = False


TELEPORT_WINDOW_S = 5.0  # s: a collision this soon after a vehicle's teleport ended is marked as after it


class RouteView(Protocol):
    """Vehicles' routes as SUMO holds them (``RouteBook``; a recording in tests)."""

    def versions(self, vids: np.ndarray) -> np.ndarray:
        """``(n,) int32`` routes applied to each vehicle by the session so far (0: its departure route)."""
        ...

    def route(self, vid: int) -> tuple[int, list[int]]:
        """``(position on the route, segment indices of the route)`` of one vehicle."""
        ...


class StateView(Protocol):
    """What a controller may ask besides the snapshot; nothing here acts on the simulation."""

    step_length_s: float
    routes: RouteView

    def leaders(self, vids: np.ndarray, dist_m: np.ndarray) -> np.ndarray:
        """``(n,) float64`` gap to the vehicle ahead within ``dist_m`` along the route, m (inf: none)."""
        ...

    def collisions(self) -> list[Collision]:
        """Collisions of the last step."""
        ...


class RouteBook:
    """Every vehicle's route, read from SUMO once per change (``RouteView``).

    The session bumps a vehicle's version each time ``apply`` gives it a new route;
    a route is read again only then. With SUMO's own rerouting device on (a
    user's configuration), routes change behind our back, so nothing is cached.
    """

    def __init__(self, vehicle_api, names: list[str], edge_index: dict[str, int], *, cache: bool = True) -> None:
        self._veh = vehicle_api
        self._names = names
        self._edge_index = edge_index
        self.cache = cache
        self._version = np.zeros(0, np.int32)
        self._routes: dict[int, tuple[int, list[int]]] = {}  # vid -> (version, segments)
        self.reads = 0  # getRoute calls, for benchmarks

    def _grow(self, need: int) -> None:
        if self._version.size < need:
            self._version = np.pad(self._version, (0, max(need, 2 * self._version.size, 256) - self._version.size))

    def versions(self, vids: np.ndarray) -> np.ndarray:
        vids = np.asarray(vids, np.int64)
        if vids.size:
            self._grow(int(vids.max()) + 1)
        return self._version[vids]

    def changed(self, vid: int) -> None:
        """Records that the session gave ``vid`` a new route."""
        self._grow(vid + 1)
        self._version[vid] += 1

    def route(self, vid: int) -> tuple[int, list[int]]:
        name = self._names[vid]
        self._grow(vid + 1)
        version = int(self._version[vid])
        hit = self._routes.get(vid)
        if hit is None or hit[0] != version or not self.cache:
            self.reads += 1
            hit = (version, list(map(self._edge_index.get, self._veh.getRoute(name), repeat(-1))))
            self._routes[vid] = hit
        return int(self._veh.getRouteIndex(name)), hit[1]

    def forget(self, vids: Sequence[int]) -> None:
        """Drops the routes of vehicles that left the network."""
        for v in vids:
            self._routes.pop(v, None)


def _per_vehicle(column: np.ndarray, values: list) -> np.ndarray:
    """``column`` (indexed by vid, values read once per vehicle), rebuilt from ``values`` once vehicles were added."""
    return column if column.size >= len(values) else np.asarray(values, dtype=column.dtype)


class SimState:
    """The state-reading half of a started session (``StateView``); built by ``SumoSession.start``.

    Args:
      libsumo: the started libsumo module; network: the network it runs.
      rv_types: vehicle type ids that are RVs (grows as the session draws RVs).
      step_length_s: seconds per step.
      lane_positions: also read lane positions and, inside junctions, internal lanes.
      reader: ``reckoned``, ``getters`` or ``subscriptions`` (``SessionConfig.reader``).
    """

    def __init__(
        self, libsumo, network: RoadNetwork, rv_types: set[str], *, step_length_s: float, lane_positions: bool, reader: str
    ) -> None:
        self._sumo = libsumo
        self.network = network
        self.step_length_s = float(step_length_s)
        self.lane_positions = lane_positions
        self.reader = reader
        self._rv_types = rv_types
        self._vid: dict[str, int] = {}
        self._vid_rv: list[bool] = []
        self._factor: list[float] = []  # vid -> SUMO speed factor, read once when the vehicle is first seen
        self._factor_arr = np.zeros(0, np.float32)
        self._names: list[str] = []  # vid -> SUMO id
        self._edge_index = dict(network.index)
        self._subscribed: set[str] = set()
        self._rv_arr = np.zeros(0, bool)
        self._wait = np.zeros(0, np.float64)
        self.departed_type: dict[str, str] = {}  # type read by the RV draw, until the vehicle is registered
        rerouting = _option(libsumo, "device.rerouting.probability")
        self.routes = RouteBook(libsumo.vehicle, self._names, self._edge_index, cache=not (rerouting and float(rerouting) > 0))
        self._collisions: tuple[float, list[Collision]] | None = None
        self._teleport_end: dict[str, float] = {}  # SUMO id -> when its last teleport ended, s (recent ones)
        # The per-vehicle getters, called on SWIG's C functions directly: libsumo's Python wrappers
        # (``vehicle.getSpeed`` -> ``_libsumo.vehicle_getSpeed``) cost about a fifth of each read.
        raw, veh = getattr(libsumo, "_libsumo", None), libsumo.vehicle
        self._get_road = getattr(raw, "vehicle_getRoadID", veh.getRoadID)
        self._get_speed = getattr(raw, "vehicle_getSpeed", veh.getSpeed)
        self._get_lane_pos = getattr(raw, "vehicle_getLanePosition", veh.getLanePosition)
        c_pos = getattr(raw, "vehicle_getPosition", None)
        self._get_pos = (lambda ids: map(c_pos, ids, repeat(False))) if c_pos else (lambda ids: map(veh.getPosition, ids))
        self._get_lane = getattr(raw, "vehicle_getLaneID", veh.getLaneID)
        self._track = LaneTrack() if reader == "reckoned" and _reckoning_exact(libsumo, network) else None
        self._lane_info: dict[str, tuple[int, int, float]] = {}  # lane id -> (segment, internal lane, room m)
        self._edge_room: dict[str, float] | None = None  # normal edge -> its shortest lane, m (built on first use)

    @property
    def time_s(self) -> float:
        return float(self._sumo.simulation.getTime())

    def sumo_id(self, vid: int) -> str:
        """SUMO id of a stable vehicle index (host side only)."""
        return self._names[vid]

    def vid_of(self, names: Sequence[str]) -> np.ndarray:
        """``(n,) int32`` stable indices of SUMO ids (-1: never seen)."""
        return np.fromiter(map(self._vid.get, names, repeat(-1)), dtype=np.int32, count=len(names))

    @property
    def n_vehicles(self) -> int:
        """Vehicles registered so far (every valid ``vid`` is below this)."""
        return len(self._names)

    # the snapshot ---------------------------------------------------------
    def _register(self, ids: Sequence[str]) -> np.ndarray:
        # one C-level dict lookup per vehicle; only new vehicles take the Python path
        out = self.vid_of(ids)
        new = np.flatnonzero(out < 0)
        if new.size:
            veh = self._sumo.vehicle
            for k in new.tolist():
                v = ids[k]
                i = len(self._vid_rv)
                self._vid[v] = i
                self._names.append(v)
                vtype = self.departed_type.pop(v, None) or veh.getTypeID(v)  # read once: the draw may have read it
                self._vid_rv.append(vtype in self._rv_types)
                self._factor.append(veh.getSpeedFactor(v))  # fixed for the trip (the RV draw's setType came first)
                out[k] = i
        return out

    def snapshot(self) -> Snapshot:
        """Reads every vehicle once into numpy arrays.

        The ``reckoned`` reader (default; :meth:`_reckoned_snapshot`): two libsumo getters per
        vehicle (position, speed; SWIG's C functions called directly, without libsumo's
        forwarding wrappers) and, for the vehicles that may have left their lane, two more
        (lane, lane position): about 2.4-2.5 getters per vehicle-step on Colorado Springs instead
        of 3 (4 with ``lane_positions``), bit-equal results. The ``getters`` reader reads road,
        position and speed of every vehicle; with ``lane_positions`` a fourth (lane position)
        and, for the vehicles inside a junction only, their lane (NaN / -1 otherwise).
        ``benchmarks/shell_overhead.py`` times them side by side. Waiting time is
        accumulated here from the speeds: seconds below 0.1 m/s since departure
        (SUMO's definition, without its 100 s memory window).
        """
        veh = self._sumo.vehicle
        ids = veh.getIDList()
        n = len(ids)
        vid = self._register(ids)
        if self._track is not None:
            snap = self._reckoned_snapshot(ids, vid)
            if snap is not None:
                return snap
        if self.reader == "subscriptions":
            road, pos, speed, lane_pos = self._read_subscriptions(ids)
        else:
            road = map(self._get_road, ids)
            # flattened straight into the array: 2.3x faster than np.array over a list of (x, y) tuples
            pos = np.fromiter(chain.from_iterable(self._get_pos(ids)), dtype=np.float32, count=2 * n).reshape(n, 2)
            speed = np.fromiter(map(self._get_speed, ids), dtype=np.float32, count=n)
            if self.lane_positions:
                lane_pos = np.fromiter(map(self._get_lane_pos, ids), dtype=np.float32, count=n)
            else:
                lane_pos = np.full(n, np.nan, dtype=np.float32)
        segment = np.fromiter(map(self._edge_index.get, road, repeat(-1)), dtype=np.int32, count=n)
        internal = np.full(n, -1, np.int32)
        if self.lane_positions:
            inside = np.flatnonzero(segment < 0)
            lanes = self.network.internal_index
            internal[inside] = [lanes.get(veh.getLaneID(ids[k]), -1) for k in inside.tolist()]
        waiting = self._accumulate_waiting(vid, speed)
        rv = self._rv_of(vid)
        return Snapshot(self.time_s, vid, segment, lane_pos, pos[:, 0], pos[:, 1], speed, waiting, rv, internal,
                        self._factor_of(vid))

    def _reckoned_snapshot(self, ids: Sequence[str], vid: np.ndarray) -> Snapshot | None:
        """The ``reckoned`` reader: speed and position of every vehicle, the lane only where it may have changed.

        Under SUMO's Euler update a vehicle's lane position after a step is its position before
        plus ``speed * step``, exactly, for as long as it stays on its lane; it leaves the edge only
        by driving past the end of its lane (lane changes stay on the edge). So a vehicle on a
        normal edge whose new position is short of its edge's shortest lane keeps its segment,
        and its lane position is that sum (bit-equal to SUMO's: tested over whole runs). Its lane
        and lane position are read again (two getters) when it may have left the lane, when its
        (x, y) moved more than ``speed * step + 1 cm`` (a lane change, a teleport), when it came to
        a halt this step (SUMO may have put it at its lane's end), when it starts or ends a
        teleport, when it is inside a junction, and when it was not in the last snapshot (new,
        re-added, or a step without a snapshot). Once the run holds a vehicle type whose action
        step is longer than the simulation step (even one no vehicle uses), no position follows its
        speed exactly any more (measured): this returns ``None`` and the session reads every lane
        from then on. Not seen: what a user's own libsumo calls do behind the session's back
        (``vehicle.moveTo`` to within 1 cm of where the vehicle would have driven,
        ``setActionStepLength``); use ``reader="getters"`` with such calls.
        """
        n = len(ids)
        now = self.time_s
        dt = self.step_length_s
        track = self._track
        track.grow(len(self._names))
        types = self._sumo.vehicletype
        if types.getIDCount() != track.types_checked:  # route files load vehicle types as the run goes
            asl = types.getActionStepLength
            if any(asl(t) > dt + 1e-9 for t in types.getIDList()):
                # One vehicle type with a longer action step, even unused, and no vehicle's position follows
                # its speed exactly any more (measured): read every lane from here on.
                self._track = None
                return None
            track.types_checked = types.getIDCount()
        speed = np.fromiter(map(self._get_speed, ids), dtype=np.float64, count=n)
        pos = np.fromiter(chain.from_iterable(self._get_pos(ids)), dtype=np.float64, count=2 * n).reshape(n, 2)
        st = track.state[vid]  # (n, 6): lane position, room, x, y, speed, time after the last snapshot it was in
        ahead = st[:, 0] + speed * dt
        reach = speed * dt + MOVE_SLACK_M
        d = pos - st[:, 2:4]
        stay = ((ahead < st[:, 1]) & (np.einsum("ij,ij->i", d, d) <= reach * reach)  # room 0: not tracked
                & (np.abs(st[:, 5] - (now - dt)) < 1e-9) & ((speed > 0.0) | (st[:, 4] <= 0.0)))
        sim = self._sumo.simulation
        jumped = sim.getStartingTeleportIDList() + sim.getEndingTeleportIDList()
        if jumped:
            stay[np.isin(vid, self.vid_of(jumped))] = False
        segment = track.segment[vid]
        st[:, 0] = np.where(stay, ahead, np.nan)
        st[:, 2:4] = pos
        st[:, 4] = speed
        st[:, 5] = now
        internal = np.full(n, -1, np.int32)
        reread = np.flatnonzero(~stay)
        track.rereads += reread.size
        track.vehicle_steps += n
        if reread.size:
            names = [ids[k] for k in reread.tolist()]
            info, describe = self._lane_info, self._describe_lane
            hits = [info.get(lane) or info.setdefault(lane, describe(lane)) for lane in map(self._get_lane, names)]
            seg_new, inner_new, room_new = (np.array(col) for col in zip(*hits))
            for i in np.flatnonzero(seg_new == -2).tolist():  # no lane: a parked vehicle still has its road
                seg_new[i] = self._edge_index.get(self._get_road(names[i]), -1)
            segment[reread] = seg_new
            internal[reread] = inner_new
            st[reread, 1] = room_new
            # Lane positions of the vehicles read again: all of them with lane_positions, else only those
            # on a normal lane (tracked from here); inside a junction nobody reads them then.
            need = reread if self.lane_positions else reread[room_new > 0.0]
            if need.size:
                st[need, 0] = np.fromiter(map(self._get_lane_pos, [ids[k] for k in need.tolist()]),
                                          dtype=np.float64, count=need.size)
            track.segment[vid[reread]] = seg_new
        track.state[vid] = st
        if self.lane_positions:
            lane_pos = st[:, 0].astype(np.float32)
        else:
            lane_pos = np.full(n, np.nan, np.float32)
            internal[:] = -1
        speed32 = speed.astype(np.float32)
        waiting = self._accumulate_waiting(vid, speed32)
        pos32 = pos.astype(np.float32)
        return Snapshot(now, vid, segment, lane_pos, pos32[:, 0], pos32[:, 1], speed32, waiting, self._rv_of(vid),
                        internal, self._factor_of(vid))

    def _describe_lane(self, lane: str) -> tuple[int, int, float]:
        """``(segment or -1, internal lane index or -1, room)`` of a lane: room is the shortest lane of a
        normal edge, in metres (a vehicle short of it is still on the edge), 0 inside a junction or
        off the network (read every step there)."""
        if not lane:  # off its lane (teleporting, parked): the segment from the road, read again every step
            return -2, -1, 0.0
        api = self._sumo
        edge = api.lane.getEdgeID(lane)
        if edge.startswith(":"):
            return -1, self.network.internal_index.get(lane, -1), 0.0
        if self._edge_room is None:  # every lane once (lane ids need not be "<edge>_<i>")
            self._edge_room = {}
            for ln in api.lane.getIDList():
                e = api.lane.getEdgeID(ln)
                self._edge_room[e] = min(self._edge_room.get(e, np.inf), api.lane.getLength(ln))
        return self._edge_index.get(edge, -1), -1, float(self._edge_room[edge])

    def _rv_of(self, vid: np.ndarray) -> np.ndarray:
        self._rv_arr = _per_vehicle(self._rv_arr, self._vid_rv)
        return self._rv_arr[vid]

    def _factor_of(self, vid: np.ndarray) -> np.ndarray:
        self._factor_arr = _per_vehicle(self._factor_arr, self._factor)
        return self._factor_arr[vid]

    def _accumulate_waiting(self, vid: np.ndarray, speed: np.ndarray) -> np.ndarray:
        if self._wait.size < len(self._vid_rv):
            self._wait = np.pad(self._wait, (0, 2 * len(self._vid_rv) - self._wait.size))
        halted = vid[speed < WAITING_SPEED]
        self._wait[halted] += self.step_length_s
        return self._wait[vid].astype(np.float32)

    def _read_subscriptions(self, ids: Sequence[str]):
        tc = self._sumo  # libsumo exposes the TraCI constants at module level
        veh = self._sumo.vehicle
        wanted = [tc.VAR_ROAD_ID, tc.VAR_POSITION, tc.VAR_SPEED]
        if self.lane_positions:
            wanted.append(tc.VAR_LANEPOSITION)
        for v in ids:
            if v not in self._subscribed:
                veh.subscribe(v, wanted)
                self._subscribed.add(v)
        res = veh.getAllSubscriptionResults()
        n = len(ids)
        road, pos = [], np.empty((n, 2), np.float32)
        speed = np.empty(n, np.float32)
        lane_pos = np.full(n, np.nan, np.float32)
        for k, v in enumerate(ids):
            r = res.get(v)
            if not r or len(r) < len(wanted):  # subscribed this very step: read directly once
                r = {tc.VAR_ROAD_ID: veh.getRoadID(v), tc.VAR_POSITION: veh.getPosition(v), tc.VAR_SPEED: veh.getSpeed(v)}
                if self.lane_positions:
                    r[tc.VAR_LANEPOSITION] = veh.getLanePosition(v)
            road.append(r[tc.VAR_ROAD_ID])
            pos[k] = r[tc.VAR_POSITION]
            speed[k] = r[tc.VAR_SPEED]
            if self.lane_positions:
                lane_pos[k] = r[tc.VAR_LANEPOSITION]
        self._subscribed.intersection_update(ids)
        return road, pos, speed, lane_pos

    # batched queries -------------------------------------------------------
    def leaders(self, vids: np.ndarray, dist_m: np.ndarray) -> np.ndarray:
        """``(n,) float64`` gap to the vehicle ahead within ``dist_m`` along the route, m (inf: none); one getter each."""
        get = self._sumo.vehicle.getLeader
        out = np.full(len(vids), np.inf, np.float64)
        for i, (v, d) in enumerate(zip(np.asarray(vids).tolist(), np.asarray(dist_m, np.float64).tolist())):
            hit = get(self._names[v], d)
            if hit and hit[0]:
                out[i] = hit[1]
        return out

    def note_teleport_ends(self, names: Sequence[str]) -> None:
        """Records that ``names`` ended a teleport this step (the session calls it; ``Collision.after_teleport``)."""
        now = self.time_s
        ends = self._teleport_end
        if len(ends) > 4096:  # only recent ends matter
            for k in [k for k, t in ends.items() if now - t > TELEPORT_WINDOW_S]:
                del ends[k]
        ends.update(dict.fromkeys(names, now))

    def collisions(self) -> list[Collision]:
        """Collisions of the last step (read once per step)."""
        now = self.time_s
        if self._collisions is None or self._collisions[0] != now:
            rv = self._rv_types
            ends = self._teleport_end

            def recent(name: str) -> bool:
                return now - ends.get(name, -np.inf) <= TELEPORT_WINDOW_S

            found = [
                Collision(c.collider, c.victim, c.colliderType in rv, c.victimType in rv, c.lane,
                          recent(c.collider) or recent(c.victim))
                for c in self._sumo.simulation.getCollisions()
            ]
            self._collisions = (now, found)
        return self._collisions[1]


def _option(libsumo, name: str) -> str | None:
    """A SUMO option's value, or None where this SUMO cannot tell."""
    try:
        return libsumo.simulation.getOption(name)
    except Exception:
        return None


class LaneTrack:
    """Per vehicle index: what the ``reckoned`` reader carries from one step to the next (host arrays)."""

    def __init__(self) -> None:
        # lane position (m), room (m: the shortest lane of its edge; 0 where not tracked), x, y (m), speed (m/s)
        # and the time of the last snapshot it was in (s), after that snapshot
        self.state = np.zeros((0, 6), np.float64)
        self.segment = np.zeros(0, np.int32)
        self.types_checked = -1  # vehicle types whose action steps were checked
        self.rereads = 0  # vehicle-steps whose lane was read (counters for tests and benchmarks)
        self.vehicle_steps = 0

    def grow(self, need: int) -> None:
        have = self.segment.size
        if have >= need:
            return
        extra = max(need, 2 * have, 256) - have
        self.state = np.pad(self.state, ((0, extra), (0, 0)), constant_values=np.nan)
        self.state[have:, 1] = 0.0  # room 0: read the lane
        self.segment = np.pad(self.segment, (0, extra), constant_values=-1)


def _reckoning_exact(libsumo, network: RoadNetwork) -> bool:
    """Lane positions follow ``pos + speed * step`` exactly: SUMO's Euler update (not ballistic), no
    lanes for driving on the opposite side (where a vehicle's position runs backwards), and no default
    action step longer than the simulation step (each vehicle's own is checked when it appears)."""
    ballistic = _option(libsumo, "step-method.ballistic")
    action = _option(libsumo, "default.action-step-length")
    step = _option(libsumo, "step-length")
    try:
        long_action = action is not None and step is not None and float(action) > float(step) + 1e-9
    except ValueError:
        long_action = True  # an option we cannot read: do not reckon
    return (ballistic is not None and ballistic.lower() in ("false", "0") and not network.opposite_lanes
            and not long_action)
