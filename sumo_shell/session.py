"""The libsumo session: start, step, read a numpy snapshot, apply routes, close.

libsumo allows one simulation per process; parallel runs are separate
processes. Policies (stated once, here): step length 1 s; a vehicle waiting
300 s is teleported (``time-to-teleport``); collisions are counted and the
vehicles kept (``collision.action warn``); routes that turn out invalid are
ignored by SUMO (``ignore-route-errors``) and counted by us on ``set_routes``.
"""

from __future__ import annotations

import contextlib
from itertools import repeat
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple, Sequence

import numpy as np

from sumo_shell.demand import PASSENGER_CLASSES, RV_SUFFIX, RvRule
from sumo_shell.network import RoadNetwork
from sumo_shell.tools import sumo_home

__all__ = ["SessionConfig", "Snapshot", "StepCounts", "SumoSession", "READERS"]

READERS = ("getters", "subscriptions")
WAITING_SPEED = 0.1  # m/s: SUMO counts a vehicle as waiting below this speed


@dataclass(frozen=True)
class SessionConfig:
    """Options of one simulation.

    Attributes:
      sumocfg: a ``.sumocfg`` (net and routes) or None with ``net`` + ``routes``.
      net, routes: network and route files when no sumocfg is given.
      seed: SUMO's random seed (driver imperfection, departure lanes).
      step_length_s: seconds per step.
      time_to_teleport_s: jam teleport threshold; <= 0 disables teleports.
      reader: ``getters`` (per-vehicle libsumo getters; measured faster here)
        or ``subscriptions`` (per-vehicle variable subscriptions).
      lane_positions: also read each vehicle's lane position (one more
        getter per vehicle); NaN in the snapshot otherwise.
      extra_args: further SUMO command-line options (e.g. output files).
    """

    sumocfg: Path | None = None
    net: Path | None = None
    routes: Path | None = None
    seed: int = 0
    step_length_s: float = 1.0
    time_to_teleport_s: float = 300.0
    reader: str = "getters"
    lane_positions: bool = False
    extra_args: tuple[str, ...] = ()

    def command(self) -> list[str]:
        if self.reader not in READERS:
            raise ValueError(f"unknown reader {self.reader!r}; choose from {READERS}")
        cmd = ["sumo"]
        if self.sumocfg is not None:
            cmd += ["-c", str(self.sumocfg)]
        else:
            if self.net is None:
                raise ValueError("SessionConfig needs sumocfg or net")
            cmd += ["-n", str(self.net)]
            if self.routes is not None:
                cmd += ["-r", str(self.routes)]
        cmd += [
            "--seed", str(self.seed),
            "--step-length", str(self.step_length_s),
            "--time-to-teleport", str(self.time_to_teleport_s),
            "--collision.action", "warn",
            "--ignore-route-errors", "true",
            "--no-step-log", "true",
            "--no-warnings", "true",
            "--duration-log.disable", "true",
        ]  # fmt: skip
        return cmd + list(self.extra_args)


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


class StepCounts(NamedTuple):
    """Events of one step."""

    departed: int
    arrived: int
    teleported: int
    collided: int
    backlog: int = 0  # vehicles due to depart that could not be inserted yet (SUMO's pending vehicles)


class SumoSession:
    """One libsumo simulation. Use as a context manager so it always closes.

    Args:
      config: the session options.
      network: the loaded network (maps SUMO edge ids to segment indices).
      rv_type: SUMO vehicle type id of robot vehicles (the generated scenarios' ``rv``).
      rv_rule: which vehicles are RVs in a user's demand (``sumo_shell.demand.RvRule``:
        RV types, and a seeded per-vehicle draw applied as vehicles depart); default: ``rv_type``.
    """

    _active = False  # libsumo: one simulation per process

    def __init__(self, config: SessionConfig, network: RoadNetwork, *, rv_type: str = "rv", rv_rule: RvRule | None = None) -> None:
        self.config = config
        self.network = network
        self.rv_type = rv_type
        self.rv_rule = rv_rule if rv_rule is not None else RvRule(types=frozenset({rv_type}))
        self._rv_types: set[str] = set(self.rv_rule.types)  # grows with the drawn RVs' types
        self._draw_type: dict[str, str | None] = {}  # original type -> its RV type (None: not a passenger car)
        self._departed_type: dict[str, str] = {}  # type read by the draw, until the vehicle is registered
        self._traci = None
        self._vid: dict[str, int] = {}
        self._vid_rv: list[bool] = []
        self._names: list[str] = []  # vid -> SUMO id
        self._edge_index = dict(network.index)
        self._subscribed: set[str] = set()
        self._rv_arr = np.zeros(0, bool)
        self._wait = np.zeros(0, np.float64)
        self.route_changes: dict[int, int] = {}  # vid -> routes applied by set_routes (route caches check it)
        self.rerouted: list[int] = []  # vid of every applied set_routes, in order (caches read the new tail)

    # lifecycle -----------------------------------------------------------
    def start(self) -> "SumoSession":
        if SumoSession._active:
            raise RuntimeError("a libsumo simulation is already running in this process (one per process)")
        sumo_home()
        import libsumo

        libsumo.start(self.config.command())
        SumoSession._active = True
        self._traci = libsumo
        return self

    def close(self) -> None:
        if self._traci is not None:
            with contextlib.suppress(Exception):
                self._traci.close()
            self._traci = None
            SumoSession._active = False

    def __enter__(self) -> "SumoSession":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def traci(self):
        if self._traci is None:
            raise RuntimeError("session is not started")
        return self._traci

    # stepping ------------------------------------------------------------
    @property
    def time_s(self) -> float:
        return float(self.traci.simulation.getTime())

    def step(self) -> StepCounts:
        """Advances one step and returns its events."""
        sim = self.traci.simulation
        sim.step()
        if self.rv_rule.share:
            self._draw_rvs(sim.getDepartedIDList())
        return StepCounts(
            sim.getDepartedNumber(),
            sim.getArrivedNumber(),
            sim.getStartingTeleportNumber(),
            sim.getCollidingVehiclesNumber(),
            len(sim.getPendingVehicles()),
        )

    def _draw_rvs(self, departed: Sequence[str]) -> None:
        """Turns the departed passenger cars the rule draws into RVs (one ``setType`` each)."""
        veh, vt = self.traci.vehicle, self.traci.vehicletype
        rule = self.rv_rule
        for v in departed:
            orig = veh.getTypeID(v)
            self._departed_type[v] = orig
            if orig in self._rv_types or not rule.drawn(v):
                continue
            if orig not in self._draw_type:
                self._draw_type[orig] = None
                if vt.getVehicleClass(orig) in PASSENGER_CLASSES:
                    new = orig + RV_SUFFIX
                    vt.copy(orig, new)  # the user's car-following parameters, kept
                    if rule.params == "mtjax":
                        vt.setImperfection(new, 0.0)  # mtjax's RV: Krauss sigma 0 (sumo_shell.scenarios.VehicleTypes)
                        vt.setTau(new, 1.0)
                    self._draw_type[orig] = new
                    self._rv_types.add(new)
            new = self._draw_type[orig]
            if new is not None:
                veh.setType(v, new)
                self._departed_type[v] = new

    def vehicles_remaining(self) -> int:
        """Vehicles still to depart or in the network."""
        return int(self.traci.simulation.getMinExpectedNumber())

    # state ---------------------------------------------------------------
    def _register(self, ids: Sequence[str]) -> np.ndarray:
        # one C-level dict lookup per vehicle; only new vehicles take the Python path
        out = np.fromiter(map(self._vid.get, ids, repeat(-1)), dtype=np.int32, count=len(ids))
        new = np.flatnonzero(out < 0)
        if new.size:
            veh = self.traci.vehicle
            for k in new.tolist():
                v = ids[k]
                i = len(self._vid_rv)
                self._vid[v] = i
                self._names.append(v)
                vtype = self._departed_type.pop(v, None) or veh.getTypeID(v)  # read once: the draw may have read it
                self._vid_rv.append(vtype in self._rv_types)
                out[k] = i
        return out

    def snapshot(self) -> Snapshot:
        """Reads every vehicle once into numpy arrays.

        Three libsumo getters per vehicle (road, position, speed), the fastest
        way measured here (``benchmarks/shell_overhead.py``); lane positions
        are a fourth getter, read only with ``SessionConfig.lane_positions``
        (NaN otherwise). Waiting time is accumulated here from the speeds:
        seconds below 0.1 m/s since departure (SUMO's definition, without
        its 100 s memory window).
        """
        veh = self.traci.vehicle
        ids = veh.getIDList()
        n = len(ids)
        vid = self._register(ids)
        if self.config.reader == "subscriptions":
            road, pos, speed, lane_pos = self._read_subscriptions(ids)
        else:
            road = map(veh.getRoadID, ids)
            pos = np.array(list(map(veh.getPosition, ids)), dtype=np.float32).reshape(n, 2)
            speed = np.fromiter(map(veh.getSpeed, ids), dtype=np.float32, count=n)
            if self.config.lane_positions:
                lane_pos = np.fromiter(map(veh.getLanePosition, ids), dtype=np.float32, count=n)
            else:
                lane_pos = np.full(n, np.nan, dtype=np.float32)
        segment = np.fromiter(map(self._edge_index.get, road, repeat(-1)), dtype=np.int32, count=n)
        waiting = self._accumulate_waiting(vid, speed)
        rv = self._rv_of(vid)
        return Snapshot(self.time_s, vid, segment, lane_pos, pos[:, 0], pos[:, 1], speed, waiting, rv)

    def _rv_of(self, vid: np.ndarray) -> np.ndarray:
        if self._rv_arr.size < len(self._vid_rv):
            self._rv_arr = np.asarray(self._vid_rv, dtype=bool)
        return self._rv_arr[vid]

    def _accumulate_waiting(self, vid: np.ndarray, speed: np.ndarray) -> np.ndarray:
        if self._wait.size < len(self._vid_rv):
            self._wait = np.pad(self._wait, (0, 2 * len(self._vid_rv) - self._wait.size))
        halted = vid[speed < WAITING_SPEED]
        self._wait[halted] += self.config.step_length_s
        return self._wait[vid].astype(np.float32)

    def _read_subscriptions(self, ids: Sequence[str]):
        tc = self.traci  # libsumo exposes the TraCI constants at module level
        veh = self.traci.vehicle
        wanted = [tc.VAR_ROAD_ID, tc.VAR_POSITION, tc.VAR_SPEED]
        if self.config.lane_positions:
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
                if self.config.lane_positions:
                    r[tc.VAR_LANEPOSITION] = veh.getLanePosition(v)
            road.append(r[tc.VAR_ROAD_ID])
            pos[k] = r[tc.VAR_POSITION]
            speed[k] = r[tc.VAR_SPEED]
            if self.config.lane_positions:
                lane_pos[k] = r[tc.VAR_LANEPOSITION]
        self._subscribed.intersection_update(ids)
        return road, pos, speed, lane_pos

    def sumo_id(self, vid: int) -> str:
        """SUMO id of a stable vehicle index (host side only)."""
        return self._names[vid]

    # actions -------------------------------------------------------------
    def set_routes(self, vids: Sequence[int], routes: Sequence[Sequence[int]]) -> tuple[int, int]:
        """Gives vehicles new routes (segment index lists starting at their current segment).

        Returns:
          ``(applied, failed)``: routes SUMO accepted; vehicles skipped because
          they left the network or SUMO rejected the route (they keep the old one).
        """
        veh = self.traci.vehicle
        names = self._names
        present = set(veh.getIDList())
        ids = self.network.segment_ids
        applied = failed = 0
        for vid, route in zip(vids, routes):
            name = names[int(vid)]
            if name not in present:
                failed += 1
                continue
            try:
                veh.setRoute(name, [ids[int(i)] for i in route])
                applied += 1
                self.route_changes[int(vid)] = self.route_changes.get(int(vid), 0) + 1
                self.rerouted.append(int(vid))
            except self.traci.TraCIException:
                failed += 1
        return applied, failed

    def set_speeds(self, vids: Sequence[int], speeds: Sequence[float]) -> None:
        """Speed commands (m/s; -1 hands the vehicle back to SUMO's driving); absent vehicles are skipped."""
        veh = self.traci.vehicle
        for vid, v in zip(vids, speeds):
            try:
                veh.setSpeed(self._names[int(vid)], float(v))
            except self.traci.TraCIException:
                pass

    def set_speed_modes(self, vids: Sequence[int], mode: int) -> None:
        """SUMO speed mode bits for vehicles (31 default; 7 ignores approaching foes' right-of-way)."""
        veh = self.traci.vehicle
        for vid in vids:
            try:
                veh.setSpeedMode(self._names[int(vid)], int(mode))
            except self.traci.TraCIException:
                pass

    def force_green(self, tls_ids) -> int:
        """Sets every signal of the given programs to ``G`` for the rest of the run; returns links changed."""
        tls = self.traci.trafficlight
        n = 0
        for t in tls_ids:
            state = tls.getRedYellowGreenState(t)
            tls.setRedYellowGreenState(t, "G" * len(state))
            n += len(state)
        return n

    def collisions(self) -> list[tuple[str, str, bool, bool, str]]:
        """Collisions of the last step: ``(collider, victim, collider is RV, victim is RV, lane)``."""
        out = []
        for c in self.traci.simulation.getCollisions():
            out.append((c.collider, c.victim, c.colliderType == self.rv_type, c.victimType == self.rv_type, c.lane))
        return out

    def current_route(self, vid: int) -> tuple[int, list[int]]:
        """``(route_index, segment indices of the route)`` of a vehicle (RV side only)."""
        veh = self.traci.vehicle
        name = self._names[vid]
        return veh.getRouteIndex(name), [self._edge_index.get(e, -1) for e in veh.getRoute(name)]

