"""The one step loop: step SUMO, read one snapshot, hand it to the controllers, apply their actions.

Runs (``experiments``), data collection (``sumo_shell.collect``) and Stop/Go
training all go through ``run_loop``. Controllers decide (their maths lives in
``mtjax``) and return ``sumo_shell.actions.Actions``; only the session acts. The
shortest-route baseline is the controller that never acts.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, Protocol, Sequence

from sumo_shell.actions import NO_ACTIONS, Actions, ApplyResult
from sumo_shell.metrics import CollisionLog, RunMetrics
from sumo_shell.session import StepCounts, SumoSession
from sumo_shell.state import Snapshot, StateView

__all__ = ["Controller", "ShortestRouteBaseline", "Chain", "LoopResult", "StepLoop", "run_loop"]


class Controller(Protocol):
    """Looks at each step's snapshot (and may ask ``state``), returns the step's ``Actions``.

    A controller may also define ``on_applied(result: ApplyResult)``: the loop
    calls it with what the session did with its actions.
    """

    name: str

    def on_step(self, snapshot: Snapshot, state: StateView) -> Actions: ...

    def stats(self) -> dict: ...


class ShortestRouteBaseline:
    """Vehicles keep the SUMO shortest routes they departed with."""

    name = "baseline"

    def on_step(self, snapshot: Snapshot, state: StateView) -> Actions:
        return NO_ACTIONS

    def stats(self) -> dict:
        return {}


class Chain:
    """Controllers (and observers) run in order each step, stats merged (route selection first, then control).

    In ``run_loop`` each one's actions are applied before the next one looks, so
    a control that follows a route selection sees this step's new routes.
    """

    def __init__(self, controllers: Sequence[Controller]) -> None:
        self.controllers = list(controllers)
        self.name = "+".join(c.name for c in self.controllers) or "none"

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


class StepLoop:
    """One step at a time: step SUMO, read the snapshot, count metrics and collisions, run the controllers.

    ``run_loop`` drives it for a whole run; an environment (``sumo_shell.envs``) drives it a step at a
    time and acts between steps. Each controller's actions are applied before the next one looks.
    """

    def __init__(self, session: SumoSession, controller: Controller | Chain | None = None, *,
                 collisions: CollisionLog | None = None) -> None:  # fmt: skip
        self.session = session
        self.state = session.state
        self.controller = controller or ShortestRouteBaseline()
        self._parts = self.controller.controllers if isinstance(self.controller, Chain) else [self.controller]
        self._applied = [getattr(c, "on_applied", None) for c in self._parts]
        self.collisions = collisions
        self.metrics = RunMetrics(step_length_s=session.config.step_length_s)
        self.controller_s = 0.0
        self._t0 = time.perf_counter()

    def step(self) -> tuple[StepCounts, Snapshot]:
        """Advances one step; returns its events and the snapshot the controllers saw."""
        counts = self.session.step()
        snap = self.state.snapshot()
        self.metrics.update(counts, snap)
        if self.collisions is not None and counts.collided:
            self.collisions.add(self.state.collisions())
        t1 = time.perf_counter()
        for part, hook in zip(self._parts, self._applied):
            result: ApplyResult = self.session.apply(part.on_step(snap, self.state))
            if hook is not None:
                hook(result)
        self.controller_s += time.perf_counter() - t1
        return counts, snap

    def result(self) -> LoopResult:
        """Metrics so far (``collision_pairs`` with a collision log), controller stats, wall and controller seconds."""
        summary = self.metrics.summary()
        if self.collisions is not None:
            summary["collision_pairs"] = self.collisions.summary()
        return LoopResult(summary, self.controller.stats(), time.perf_counter() - self._t0, self.controller_s)


def run_loop(
    session: SumoSession,
    steps: int,
    controller: Controller | Chain | None = None,
    *,
    on_progress: Callable[[int, StepCounts, Snapshot], None] | None = None,
    stop_when_empty: bool = True,
    collisions: CollisionLog | None = None,
) -> LoopResult:
    """Runs ``steps`` steps (or, with ``stop_when_empty``, until no vehicle is left) on a started session.

    ``on_progress(k, counts, snapshot)`` runs after step ``k`` (1-based) and its actions.
    With ``collisions``, every step's collisions are logged there (``metrics["collision_pairs"]``).
    """
    loop = StepLoop(session, controller, collisions=collisions)
    for k in range(steps):
        counts, snap = loop.step()
        if on_progress is not None:
            on_progress(k + 1, counts, snap)
        if stop_when_empty and session.vehicles_remaining() == 0:
            break
    return loop.result()
