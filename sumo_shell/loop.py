"""The closed loop: step SUMO, read one snapshot, hand it to a controller, apply actions.

Controllers decide (their maths lives in ``mtjax``); this loop only moves
numpy arrays between them and the session. The shortest-route baseline is
the controller that never acts.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, Protocol

from sumo_shell.metrics import CollisionLog, RunMetrics
from sumo_shell.session import Snapshot, StepCounts, SumoSession

__all__ = ["Controller", "ShortestRouteBaseline", "Chain", "LoopResult", "run_loop"]


class Controller(Protocol):
    """Something that looks at each step's snapshot and may act on the session."""

    name: str

    def on_step(self, session: SumoSession, snapshot: Snapshot) -> None: ...

    def stats(self) -> dict: ...


class ShortestRouteBaseline:
    """Vehicles keep the SUMO shortest routes they departed with."""

    name = "baseline"

    def on_step(self, session: SumoSession, snapshot: Snapshot) -> None:
        return None

    def stats(self) -> dict:
        return {}


class Chain:
    """Runs controllers (and observers) in order each step; their stats merged (route selection first, then control)."""

    def __init__(self, controllers: list) -> None:
        self.controllers = list(controllers)
        self.name = "+".join(c.name for c in self.controllers) or "none"

    def on_step(self, session: SumoSession, snapshot: Snapshot) -> None:
        for c in self.controllers:
            c.on_step(session, snapshot)

    def stats(self) -> dict:
        out: dict = {}
        for c in self.controllers:
            out.update(c.stats())
        return out


@dataclass(frozen=True)
class LoopResult:
    metrics: dict
    controller: dict
    wall_s: float
    controller_s: float


def run_loop(
    session: SumoSession,
    steps: int,
    controller: Controller | None = None,
    *,
    on_progress: Callable[[int, StepCounts, Snapshot], None] | None = None,
    stop_when_empty: bool = True,
    collisions: CollisionLog | None = None,
) -> LoopResult:
    """Runs ``steps`` steps (or until no vehicle is left) on a started session.

    With ``collisions``, every step's collisions are logged there (``metrics["collision_pairs"]``).
    """
    controller = controller or ShortestRouteBaseline()
    metrics = RunMetrics(step_length_s=session.config.step_length_s)
    t0 = time.perf_counter()
    ctrl_s = 0.0
    for k in range(steps):
        counts = session.step()
        snap = session.snapshot()
        metrics.update(counts, snap)
        if collisions is not None and counts.collided:
            collisions.add(session.collisions())
        t1 = time.perf_counter()
        controller.on_step(session, snap)
        ctrl_s += time.perf_counter() - t1
        if on_progress is not None:
            on_progress(k + 1, counts, snap)
        if stop_when_empty and session.vehicles_remaining() == 0:
            break
    summary = metrics.summary()
    if collisions is not None:
        summary["collision_pairs"] = collisions.summary()
    return LoopResult(summary, controller.stats(), time.perf_counter() - t0, ctrl_s)
