"""Per-junction delay: halted vehicle-seconds on the approaches of (and inside) each listed junction.

An observer (it never acts) for the hybrid selection and the per-junction
tables: a vehicle counts for junction ``j`` in a step when it is halted
(below 0.1 m/s) within ``zone_m`` of ``j``'s entrance line along its route, or
halted inside ``j``. Works on signalized and unsignalized copies of a network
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
    """A ``sumo_shell.loop.Controller`` that only measures; ``stats()["junction_delay_s"]`` maps id -> s."""

    name = "delay"

    def __init__(self, network: RoadNetwork, layout: JunctionLayout, *, zone_m: float = 150.0) -> None:
        self.tables = link_tables(layout, network)
        self.lookahead = RouteLookahead(self.tables, network, reach_m=zone_m + 10.0)
        self.zone_m = zone_m
        self.delay = np.zeros(self.tables.n, np.float64)

    def on_step(self, snap: Snapshot, state: StateView) -> Actions:
        if self.tables.n == 0:
            return NO_ACTIONS
        appr = self.lookahead.update(state, snap)
        halted = snap.speed < WAITING_SPEED
        near = (appr.junction >= 0) & (appr.dist_m <= self.zone_m) & halted
        dt = state.step_length_s
        np.add.at(self.delay, appr.junction[near], dt)
        inner = inner_vehicles(snap, self.tables)
        stuck = halted[inner.row] if inner.row.size else np.zeros(0, bool)
        np.add.at(self.delay, inner.junction[stuck], dt)
        self.lookahead.forget_absent(snap.vid)
        return NO_ACTIONS

    def stats(self) -> dict:
        return {"junction_delay_s": {j: round(float(d), 1) for j, d in zip(self.tables.ids, self.delay)}}
