"""The paper's pipeline in the loop: RVs sense and report, the coordinator
estimates, forecasts and assigns, assigned RVs get new routes (returned as ``Actions``).

This controller is the simulated fleet's onboard computers plus the radio:
it reads private state (routes, ``StateView.routes``) for the RV side only, and passes
the coordinator nothing but ``mtjax.messages`` types (every delivery goes
through ``_deliver``, which an audit hook can watch).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from mtjax import routing
from mtjax.coordinator import Coordinator, CoordinatorConfig
from mtjax.forecast import propagation
from mtjax.graph import max_degree
from mtjax.messages import ALLOWED_MESSAGES
from mtjax.rv_side import RVFleet, RVPrivate, RVSideConfig
from sumo_shell.actions import NO_ACTIONS, ActionList, Actions, ApplyResult
from sumo_shell.network import RoadNetwork
from sumo_shell.observe import padded_vehicles
from sumo_shell.state import Snapshot, StateView

__all__ = ["RoutingMethod", "FrameworkController", "PAPER", "OURS", "AIMED", "method_by_name"]


@dataclass(frozen=True)
class RoutingMethod:
    """A route-selection method: coordinator and RV settings plus the round period.

    Attributes:
      name: label in results.
      coordinator: the coordinator's settings (its ``target`` is replaced per run).
      rv: the RVs' onboard settings.
      period_steps: a coordinator round every K steps.
    """

    name: str
    coordinator: CoordinatorConfig = field(default_factory=CoordinatorConfig)
    rv: RVSideConfig = field(default_factory=RVSideConfig)
    period_steps: int = 10


# The method as the paper states it: immediate predecessors with P_pre > P_target,
# detection on the 100-step forecast, D_e as given, every RV answers every task.
PAPER = RoutingMethod("paper", CoordinatorConfig(hops=1, donor_rule="surplus", horizon=100, window=1))
# Ours: RVs also report the RV share they see on up to 3 neighbouring segments (segments
# holding only HVs send no report of their own: the coordinator's blind spot), the rest of
# the blind spot filled from an offline occupancy prior; surplus donors up to 3 hops upstream;
# estimates averaged over a round; RVs already sent counted for 3 rounds; tasks declined when
# the RV goes there anyway or the detour is long.
OURS = RoutingMethod(
    "ours",
    CoordinatorConfig(hops=3, donor_rule="surplus", horizon=100, window=10, inflight_rounds=3, use_prior=True),
    RVSideConfig(skip_on_route=True, max_score_m=2500.0, neighbour_segments=3),
)


# Aimed ([3/6]): ours, but the control is what the routing serves. Shortage segments that end at an
# RV-controlled junction come first, by their traffic (an HV at a queue head cannot be held), and a
# donor is any surplus segment whose shortest path to the shortage is within 1.5 km, not only an
# upstream one. The RVs still score privately; the coordinator still sees rates, scores, task ids.
AIMED = RoutingMethod(
    "aimed",
    CoordinatorConfig(horizon=100, window=10, inflight_rounds=3, use_prior=True, donors="within",
                      detour_budget_m=1500.0, aim="approaches"),  # fmt: skip
    RVSideConfig(skip_on_route=True, max_score_m=2500.0, neighbour_segments=3),
)


def method_by_name(name: str) -> RoutingMethod:
    """The routing method called ``name`` (``paper``, ``ours`` or ``aimed``); ``KeyError`` naming the choices."""
    table = {"paper": PAPER, "ours": OURS, "aimed": AIMED}
    if name not in table:
        raise KeyError(f"unknown routing method {name!r}; choose from {', '.join(table)}")
    return table[name]


class FrameworkController:
    """Runs the route-selection pipeline every step on a live session.

    Args:
      network: the loaded network.
      method: the routing method.
      target: target RV rate for this run.
      forecaster: fitted propagation parameters, or None (then horizon 0).
      prior: offline occupancy prior for unobserved segments, or None (then
        the method's ``use_prior`` is switched off).
      seed: seeds pseudonyms and LDP noise.
      audit: if given, called with every message delivered to the coordinator.
      on_estimate: if given, called each step with the coordinator's estimate.
      on_view: if given, called each step with what the plan detects on (``Coordinator.view``: the
        estimate with the prior-filled blind spot).
      controlled: junction ids the RVs control (public; an ``aim="approaches"`` method sends RVs
        to the segments that end there first). Default: every RV-controllable junction of the network.
    """

    def __init__(
        self,
        network: RoadNetwork,
        method: RoutingMethod,
        target: float,
        forecaster: propagation.PropagationParams | None = None,
        *,
        prior: np.ndarray | None = None,
        seed: int = 0,
        audit: Callable[[object], None] | None = None,
        on_estimate: Callable[[dict], None] | None = None,
        on_view: Callable[[dict], None] | None = None,
        controlled: tuple[str, ...] | None = None,
    ) -> None:
        self.name = method.name
        self.network = network
        self.method = method
        cc = method.coordinator
        horizon = cc.horizon if forecaster is not None else 0
        use_prior = cc.use_prior and prior is not None
        cfg = CoordinatorConfig(**{**cc.__dict__, "target": target, "horizon": horizon, "use_prior": use_prior})
        approach = None
        if cc.aim == "approaches":
            if controlled is None:
                from sumo_shell.junctions import load_junctions

                controlled = tuple(j.id for j in load_junctions(network.path).controlled)
            approach = np.isin(np.asarray(network.to_junction), np.asarray(list(controlled) or [""]))
        self.coordinator = Coordinator(network.graph, cfg, forecaster, prior if use_prior else None, approach)
        self.fleet = RVFleet(network.graph, method.rv, seed=seed)
        self._audit = audit
        self._on_estimate = on_estimate
        self._on_view = on_view
        self._length = np.asarray(network.graph.length, np.float64)
        self._width = max_degree(network.graph)  # the reroutes' tree solve: topology, once per network
        self._order = routing.sweep_order(network.graph, width=self._width)
        self._step = 0
        self.counts = {"reroutes": 0, "reroute_failed": 0, "reroute_no_path": 0, "rounds": 0}
        self.round_s = 0.0
        self.part_s = {"sensing": 0.0, "reports": 0.0, "plan": 0.0, "scoring": 0.0, "private": 0.0, "reroutes": 0.0}

    def _deliver(self, method: Callable, msg: object):
        if type(msg) not in ALLOWED_MESSAGES:  # defence in depth; the coordinator checks too
            raise TypeError(f"refusing to send {type(msg).__name__} to the coordinator")
        if self._audit is not None:
            self._audit(msg)
        return method(msg)

    def on_step(self, snap: Snapshot, state: StateView) -> Actions:
        self._step += 1
        t0 = time.perf_counter()
        reports = self.fleet.reports(padded_vehicles(snap))
        t1 = time.perf_counter()
        self._deliver(self.coordinator.receive_reports, reports)
        self.part_s["sensing"] += t1 - t0
        self.part_s["reports"] += time.perf_counter() - t1
        if self._on_estimate is not None:
            self._on_estimate(self.coordinator.estimate())
        if self._on_view is not None:
            self._on_view(self.coordinator.view())
        if self._step % self.method.period_steps != 0:
            return NO_ACTIONS
        t0 = time.perf_counter()
        actions = self._round(state, snap)
        self.round_s += time.perf_counter() - t0
        return actions

    def on_applied(self, result: ApplyResult) -> None:
        """Counts the reroutes SUMO accepted and those it skipped."""
        self.counts["reroutes"] += result.routes_applied
        self.counts["reroute_failed"] += result.routes_failed

    def _round(self, state: StateView, snap: Snapshot) -> Actions:
        self.counts["rounds"] += 1
        clock = time.perf_counter
        t0 = clock()
        tasks = self.coordinator.plan()
        t1 = clock()
        rv_seg = np.where(snap.is_rv, snap.segment, -1)
        rows = self.fleet.candidates(tasks, rv_seg)
        private = self._private(state, snap, rows)
        t2 = clock()
        responses = self.fleet.respond(tasks, private)
        assignments = self._deliver(self.coordinator.assign, responses)
        t3 = clock()
        self.part_s["plan"] += t1 - t0
        self.part_s["private"] += t2 - t1
        self.part_s["scoring"] += t3 - t2
        out = ActionList()
        told = self.fleet.resolve(assignments)
        ks = [int(np.flatnonzero(private.row == row)[0]) for row, _ in told]
        routes = routing.routes_via(  # the round's reroutes in one tree solve
            self.network.graph, private.segment[ks], [via for _, via in told], private.destination[ks],
            width=self._width, order=self._order,
        )  # fmt: skip
        for (row, _), route in zip(told, routes):
            if route is None:
                self.counts["reroute_no_path"] += 1
                continue
            out.route(int(snap.vid[row]), route)
        self.part_s["reroutes"] += clock() - t3
        return out.build()

    def _private(self, state: StateView, snap: Snapshot, rows: np.ndarray) -> RVPrivate:
        """Route state of candidate RVs (RV side only)."""
        keep, dest, rem = [], [], []
        n = self.network.n_segments
        on_route = np.zeros((rows.size, n), bool)
        for i, row in enumerate(rows.tolist()):
            idx, route = state.routes.route(int(snap.vid[row]))
            rest = route[idx + 1 :]
            if not route or route[idx] != snap.segment[row] or min(route) < 0:
                continue
            keep.append(i)
            dest.append(route[-1])
            rem.append(float(self._length[rest].sum()) if rest else 0.0)
            on_route[i, rest] = True
        keep_arr = np.asarray(keep, np.int64)
        sel = rows[keep_arr] if keep else np.zeros(0, np.int64)
        return RVPrivate(
            row=sel.astype(np.int64),
            segment=snap.segment[sel].astype(np.int32),
            destination=np.asarray(dest, np.int32),
            remaining_m=np.asarray(rem, np.float32),
            on_route=on_route[keep_arr] if keep else np.zeros((0, n), bool),
        )

    def stats(self) -> dict:
        return {
            **self.counts,
            **{f"coordinator_{k}": v for k, v in self.coordinator.stats.items()},
            **{f"rv_{k}": v for k, v in self.fleet.stats.items()},
            "round_s": round(self.round_s, 4),
            "part_s": {k: round(v, 4) for k, v in self.part_s.items()},
        }
