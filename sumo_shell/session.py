"""The libsumo session: start, step, apply a controller's ``Actions``, close.

The one place that acts on the simulation through libsumo: ``apply``
(routes, speed modes, speed commands), the RV draw of a user's demand
(``setType``) and ``force_green``. Reading is ``sumo_shell.state.SimState``
(``session.state``). libsumo allows one simulation per process; parallel runs
are separate processes. Policies (stated once, here): step length 1 s; a vehicle waiting
300 s is teleported (``time-to-teleport``); collisions are counted and the
vehicles kept (``collision.action warn``); routes that turn out invalid are
ignored by SUMO (``ignore-route-errors``) and counted by us in ``apply``.
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple, Sequence

import numpy as np

from sumo_shell.actions import Actions, ApplyResult, check_actions
from sumo_shell.demand import PASSENGER_CLASSES, RV_SUFFIX, RvRule
from sumo_shell.network import RoadNetwork
from sumo_shell.state import SimState, Snapshot
from sumo_shell.tools import note_mixed_sumo, sumo_home

__all__ = ["SessionConfig", "StepCounts", "SumoSession", "READERS"]

READERS = ("reckoned", "getters", "subscriptions")


@dataclass(frozen=True)
class SessionConfig:
    """Options of one simulation.

    Attributes:
      sumocfg: a ``.sumocfg`` (net and routes) or None with ``net`` + ``routes``.
      net, routes: network and route files when no sumocfg is given.
      seed: SUMO's random seed (driver imperfection, departure lanes).
      step_length_s: seconds per step.
      time_to_teleport_s: jam teleport threshold; <= 0 disables teleports.
      reader: ``reckoned`` (default: per-vehicle libsumo getters for speed and position;
        the lane and lane position read only where a vehicle may have left its lane, carried
        forward as ``position + speed * step`` elsewhere, which is exact under SUMO's Euler
        update; falls back to ``getters`` with the ballistic update or opposite-direction lanes),
        ``getters`` (every vehicle's road, position and speed read every step) or
        ``subscriptions`` (per-vehicle variable subscriptions; measured slower here).
      lane_positions: also give each vehicle's lane position and the lane of
        each vehicle inside a junction (what junction control needs; carried
        forward by the ``reckoned`` reader, one more getter per vehicle with
        ``getters``); NaN / -1 in the snapshot otherwise.
      extra_args: further SUMO command-line options (e.g. output files).
      gui: run ``sumo-gui`` (needs a display) instead of ``sumo``.
    """

    sumocfg: Path | None = None
    net: Path | None = None
    routes: Path | None = None
    seed: int = 0
    step_length_s: float = 1.0
    time_to_teleport_s: float = 300.0
    reader: str = "reckoned"
    lane_positions: bool = False
    extra_args: tuple[str, ...] = ()
    gui: bool = False

    def command(self) -> list[str]:
        if self.reader not in READERS:
            raise ValueError(f"unknown reader {self.reader!r}; choose from {READERS}")
        cmd = ["sumo-gui" if self.gui else "sumo"]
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


class StepCounts(NamedTuple):
    """Events of one step."""

    departed: int
    arrived: int
    teleported: int
    collided: int
    backlog: int = 0  # vehicles due to depart that could not be inserted yet (SUMO's pending vehicles)


class SumoSession:
    """One libsumo simulation: lifecycle, stepping and acting. Use as a context manager so it always closes.

    Args:
      config: the session options.
      network: the loaded network (maps SUMO edge ids to segment indices).
      rv_type: SUMO vehicle type id of robot vehicles (the generated scenarios' ``rv``).
      rv_rule: which vehicles are RVs in a user's demand (``sumo_shell.demand.RvRule``:
        RV types, and a seeded per-vehicle draw applied as vehicles depart); default: ``rv_type``.

    After ``start``, ``state`` (``sumo_shell.state.SimState``) reads the simulation.
    """

    _active = False  # libsumo: one simulation per process

    def __init__(self, config: SessionConfig, network: RoadNetwork, *, rv_type: str = "rv", rv_rule: RvRule | None = None) -> None:
        self.config = config
        self.network = network
        self.rv_type = rv_type
        self.rv_rule = rv_rule if rv_rule is not None else RvRule(types=frozenset({rv_type}))
        self._rv_types: set[str] = set(self.rv_rule.types)  # grows with the drawn RVs' types
        self._draw_type: dict[str, str | None] = {}  # original type -> its RV type (None: not a passenger car)
        self._sumo = None
        self._state: SimState | None = None
        self.sumo_step_s = 0.0  # wall seconds inside SUMO's own step (the rest of a run is ours)
        self.applied = ApplyResult()  # totals over the run
        self._speed_held = np.full(0, np.nan)  # per vid: the speed command it holds (NaN: none); see apply

    # lifecycle -----------------------------------------------------------
    def start(self) -> "SumoSession":
        if SumoSession._active:
            raise RuntimeError("a libsumo simulation is already running in this process (one per process)")
        sumo_home()
        note_mixed_sumo()
        import libsumo

        libsumo.start(self.config.command())
        SumoSession._active = True
        self._sumo = libsumo
        self._speed_held = np.full(0, np.nan)  # vehicle indices start again with the new simulation
        self._state = SimState(
            libsumo, self.network, self._rv_types, step_length_s=self.config.step_length_s,
            lane_positions=self.config.lane_positions, reader=self.config.reader,
        )  # fmt: skip
        return self

    def close(self) -> None:
        if self._sumo is not None:
            with contextlib.suppress(Exception):
                self._sumo.close()
            self._sumo = None
            SumoSession._active = False

    def __enter__(self) -> "SumoSession":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def _api(self):
        if self._sumo is None:
            raise RuntimeError("session is not started")
        return self._sumo

    @property
    def state(self) -> SimState:
        """The state reader (snapshot, routes, batched queries) of the started simulation."""
        if self._state is None or self._sumo is None:
            raise RuntimeError("session is not started")
        return self._state

    # stepping ------------------------------------------------------------
    @property
    def time_s(self) -> float:
        return float(self._api.simulation.getTime())

    def step(self) -> StepCounts:
        """Advances one step and returns its events."""
        sim = self._api.simulation
        t0 = time.perf_counter()
        sim.step()
        self.sumo_step_s += time.perf_counter() - t0
        if self.rv_rule.share:
            self._draw_rvs(sim.getDepartedIDList())
        if sim.getEndingTeleportNumber():
            self.state.note_teleport_ends(sim.getEndingTeleportIDList())
        arrived = sim.getArrivedNumber()
        if arrived:
            state = self.state
            state.routes.forget(state.vid_of(sim.getArrivedIDList()).tolist())
        return StepCounts(
            sim.getDepartedNumber(),
            arrived,
            sim.getStartingTeleportNumber(),
            sim.getCollidingVehiclesNumber(),
            len(sim.getPendingVehicles()),
        )

    def _draw_rvs(self, departed: Sequence[str]) -> None:
        """Turns the departed passenger cars the rule draws into RVs (one ``setType`` each)."""
        veh, vt = self._api.vehicle, self._api.vehicletype
        rule = self.rv_rule
        seen = self.state.departed_type
        for v in departed:
            orig = veh.getTypeID(v)
            seen[v] = orig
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
                seen[v] = new

    def vehicles_remaining(self) -> int:
        """Vehicles still to depart or in the network."""
        return int(self._api.simulation.getMinExpectedNumber())

    def snapshot(self) -> Snapshot:
        """This step's ``Snapshot`` (``state.snapshot()``)."""
        return self.state.snapshot()

    def sumo_id(self, vid: int) -> str:
        """SUMO id of a stable vehicle index (host side only)."""
        return self.state.sumo_id(vid)

    # acting --------------------------------------------------------------
    def apply(self, actions: Actions) -> ApplyResult:
        """Carries out a controller's ``Actions``: routes, then speed modes, then speed commands.

        A vehicle that left the network is skipped; a route SUMO refuses is
        counted as failed and the vehicle keeps its old one. A speed command
        equal to the one the vehicle already holds is not sent again (SUMO keeps
        a ``setSpeed`` until the next one; on Colorado Springs this skips 65-79 %
        of the Stop/Go controllers' calls, with the same results).
        Raises:
          ValueError: a malformed ``Actions`` (``sumo_shell.actions.check_actions``), before anything is applied.
        """
        if actions.empty:
            return ApplyResult()
        state = self.state
        check_actions(actions, self.network.n_segments, state.n_vehicles)
        api = self._api
        veh, error = api.vehicle, api.TraCIException
        applied = failed = 0
        if actions.route_vid.size:
            present = set(veh.getIDList())
            ids = self.network.segment_ids
            for vid, route in actions.routes():
                name = state.sumo_id(vid)
                if name not in present:
                    failed += 1
                    continue
                try:
                    veh.setRoute(name, [ids[i] for i in route.tolist()])
                except error:
                    failed += 1
                    continue
                applied += 1
                state.routes.changed(vid)
        for vid, mode in zip(actions.mode_vid.tolist(), actions.mode.tolist()):
            with contextlib.suppress(error):
                veh.setSpeedMode(state.sumo_id(vid), mode)
        if actions.speed_vid.size:
            if self._speed_held.size < state.n_vehicles:
                self._speed_held = np.pad(self._speed_held, (0, 2 * state.n_vehicles - self._speed_held.size),
                                          constant_values=np.nan)
            # A command equal to the one the vehicle already holds changes nothing in SUMO (a setSpeed lasts
            # until the next one), so it is not sent again: held RVs get the same 0 m/s every step. A vehicle
            # with several commands in one Actions gets all of them, in order, as before.
            vids, speeds = actions.speed_vid, actions.speed
            # over the commands in reverse: each vehicle's first hit there is its last command
            once, last_rev, inverse, count = np.unique(vids[::-1], return_index=True, return_inverse=True,
                                                       return_counts=True)
            send = (count[inverse][::-1] > 1) | (self._speed_held[vids] != speeds)
            for vid, speed in zip(vids[send].tolist(), speeds[send].tolist()):
                with contextlib.suppress(error):
                    veh.setSpeed(state.sumo_id(vid), speed)
            self._speed_held[once] = speeds[vids.size - 1 - last_rev]
        result = ApplyResult(applied, failed)
        self.applied = ApplyResult(self.applied.routes_applied + applied, self.applied.routes_failed + failed)
        return result

    def force_green(self, tls_ids) -> int:
        """Sets every signal of the given programs to ``G`` for the rest of the run; returns links changed."""
        tls = self._api.trafficlight
        n = 0
        for t in tls_ids:
            state = tls.getRedYellowGreenState(t)
            tls.setRedYellowGreenState(t, "G" * len(state))
            n += len(state)
        return n
