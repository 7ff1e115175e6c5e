"""Per-junction delay: halted vehicle-seconds on the approaches of (and inside) each listed junction.

An observer (it never acts) for the hybrid selection and the per-junction
tables: a vehicle counts for junction ``j`` in a step when it is halted
(below 0.1 m/s) within ``zone_m`` of ``j``'s entrance line along its route, or
halted inside ``j``; with ``through_internal``, also while halted inside another junction on the way
(its distance dead-reckoned, ``RouteLookahead``). Works on signalized and unsignalized copies of a network
alike (junction and edge ids are the same).
"""

from __future__ import annotations

import numpy as np

from sumo_shell.actions import NO_ACTIONS, Actions
from sumo_shell.junction_state import RouteLookahead, inner_vehicles, link_tables
from sumo_shell.junctions import JunctionLayout
from sumo_shell.network import RoadNetwork
from sumo_shell.state import WAITING_SPEED, Snapshot, StateView

__all__ = ["JunctionDelay"]


class JunctionDelay:
    """A ``sumo_shell.loop.Controller`` that only measures; ``stats()["junction_delay_s"]`` maps id -> s.

    ``within_m``: shorter zones measured in the same pass (each at most ``zone_m``), in
    ``stats()["junction_delay_within_s"]`` as ``{"150": {id: s}, ...}``.
    """

    name = "delay"

    def __init__(self, network: RoadNetwork, layout: JunctionLayout, *, zone_m: float = 150.0,
                 through_internal: bool = False, within_m: tuple[float, ...] = ()) -> None:  # fmt: skip
        if any(not 0 < z <= zone_m for z in within_m):
            raise ValueError(f"within_m {within_m} must lie in (0, zone_m={zone_m}]")
        self.tables = link_tables(layout, network)
        self.lookahead = RouteLookahead(self.tables, network, reach_m=zone_m + 10.0, through_internal=through_internal)
        self.zone_m = zone_m
        self.within_m = tuple(float(z) for z in within_m)
        self.delay = np.zeros(self.tables.n, np.float64)
        self.delay_within = np.zeros((len(self.within_m), self.tables.n), np.float64)

    def on_step(self, snap: Snapshot, state: StateView) -> Actions:
        if self.tables.n == 0:
            return NO_ACTIONS
        appr = self.lookahead.update(state, snap)
        halted = snap.speed < WAITING_SPEED
        inner = inner_vehicles(snap, self.tables)
        outside = np.ones(snap.vid.size, bool)
        outside[inner.row] = False  # a vehicle inside a junction counts for that one only
        near = (appr.junction >= 0) & (appr.dist_m <= self.zone_m) & halted & outside
        dt = state.step_length_s
        np.add.at(self.delay, appr.junction[near], dt)
        stuck = halted[inner.row] if inner.row.size else np.zeros(0, bool)
        np.add.at(self.delay, inner.junction[stuck], dt)
        for k, z in enumerate(self.within_m):
            closer = near & (appr.dist_m <= z)
            np.add.at(self.delay_within[k], appr.junction[closer], dt)
            np.add.at(self.delay_within[k], inner.junction[stuck], dt)
        self.lookahead.forget_absent(snap.vid)
        return NO_ACTIONS

    def stats(self) -> dict:
        out: dict = {"junction_delay_s": {j: round(float(d), 1) for j, d in zip(self.tables.ids, self.delay)}}
        if self.within_m:
            out["junction_delay_within_s"] = {
                f"{z:g}": {j: round(float(d), 1) for j, d in zip(self.tables.ids, row)}
                for z, row in zip(self.within_m, self.delay_within)
            }
        return out
