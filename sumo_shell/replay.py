"""Record a controller's inputs in a live run, then replay them to a controller without SUMO.

A controller sees only the step's ``Snapshot`` and the answers of its
``StateView`` (routes, leaders, collisions), and returns ``Actions``. So a
run recorded once (``Recorded``) can be replayed offline (``replay``) to the
same or a changed controller: the same controller gives the same actions,
step for step; a changed one shows where it decides differently. A replayed
controller that asks a question the recording did not hold fails with
``ReplayDiverged`` naming the step and the question.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import numpy as np

from sumo_shell.actions import Actions
from sumo_shell.state import Collision, Snapshot, StateView

__all__ = ["Recorded", "RecordedStep", "ReplayDiverged", "ReplayState", "replay"]


class RecordedStep(NamedTuple):
    """One step: the snapshot, every ``StateView`` question with its answer (in order), the actions returned."""

    snapshot: Snapshot
    calls: list[tuple[str, tuple, Any]]
    actions: Actions


class ReplayDiverged(RuntimeError):
    """A replayed controller asked what the recorded one did not."""


class _RecordingRoutes:
    def __init__(self, routes, calls: list) -> None:
        self._routes, self._calls = routes, calls

    def versions(self, vids: np.ndarray) -> np.ndarray:
        out = np.array(self._routes.versions(vids), copy=True)
        self._calls.append(("versions", (np.array(vids, copy=True),), out))
        return out

    def route(self, vid: int) -> tuple[int, list[int]]:
        idx, route = self._routes.route(vid)
        self._calls.append(("route", (int(vid),), (idx, list(route))))
        return idx, route


class _RecordingState:
    def __init__(self, state: StateView, calls: list) -> None:
        self._state, self._calls = state, calls
        self.step_length_s = state.step_length_s
        self.routes = _RecordingRoutes(state.routes, calls)

    def leaders(self, vids: np.ndarray, dist_m: np.ndarray) -> np.ndarray:
        out = np.array(self._state.leaders(vids, dist_m), copy=True)
        self._calls.append(("leaders", (np.array(vids, copy=True), np.array(dist_m, copy=True)), out))
        return out

    def collisions(self) -> list[Collision]:
        out = list(self._state.collisions())
        self._calls.append(("collisions", (), out))
        return out


class Recorded:
    """Wraps a controller; every step's snapshot, questions and actions go to ``steps`` (in memory)."""

    def __init__(self, controller) -> None:
        self.controller = controller
        self.name = controller.name
        self.steps: list[RecordedStep] = []

    def on_step(self, snapshot: Snapshot, state: StateView) -> Actions:
        calls: list = []
        actions = self.controller.on_step(snapshot, _RecordingState(state, calls))
        self.steps.append(RecordedStep(snapshot, calls, actions))
        return actions

    def on_applied(self, result) -> None:
        hook = getattr(self.controller, "on_applied", None)
        if hook is not None:
            hook(result)

    def stats(self) -> dict:
        return self.controller.stats()


def _same(a, b) -> bool:
    if isinstance(a, tuple) and isinstance(b, tuple):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b))
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.array_equal(np.asarray(a), np.asarray(b))
    return a == b


class _ReplayRoutes:
    def __init__(self, owner: "ReplayState") -> None:
        self._owner = owner

    def versions(self, vids: np.ndarray) -> np.ndarray:
        return self._owner._answer("versions", (np.asarray(vids),))

    def route(self, vid: int) -> tuple[int, list[int]]:
        return self._owner._answer("route", (int(vid),))


class ReplayState:
    """A ``StateView`` answering from one recorded step, in the order the questions were asked."""

    def __init__(self, step: RecordedStep, step_length_s: float, index: int = 0) -> None:
        self._calls = list(step.calls)
        self._k = 0
        self._index = index
        self.step_length_s = step_length_s
        self.routes = _ReplayRoutes(self)

    def _answer(self, name: str, args: tuple):
        if self._k >= len(self._calls):
            raise ReplayDiverged(f"step {self._index}: {name}{_short(args)} asked, the recording holds no more questions")
        rec_name, rec_args, answer = self._calls[self._k]
        if rec_name != name or not _same(rec_args, args):
            raise ReplayDiverged(f"step {self._index}: {name}{_short(args)} asked, the recording has {rec_name}{_short(rec_args)}")
        self._k += 1
        return answer

    def leaders(self, vids: np.ndarray, dist_m: np.ndarray) -> np.ndarray:
        return self._answer("leaders", (np.asarray(vids), np.asarray(dist_m)))

    def collisions(self) -> list[Collision]:
        return self._answer("collisions", ())


def _short(args: tuple) -> str:
    return "(" + ", ".join(f"{type(a).__name__}[{len(a)}]" if isinstance(a, np.ndarray) else repr(a) for a in args) + ")"


def replay(controller, steps: list[RecordedStep], *, step_length_s: float = 1.0) -> list[Actions]:
    """The actions ``controller`` returns for each recorded step (no SUMO)."""
    return [controller.on_step(s.snapshot, ReplayState(s, step_length_s, k)) for k, s in enumerate(steps)]
