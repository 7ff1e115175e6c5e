"""The only messages that cross between RVs and the coordinator.

Privacy is structural: these four frozen types are all the coordinator's
methods accept (``check_message`` raises for anything else), and none of
them can carry a route, a destination, a position or a vehicle id. Rows of a
batch are anonymous: a rate report has no sender; a score response carries
a *pseudonym* drawn fresh every round, so answers of one vehicle cannot be
linked over time. Arrays are copied read-only on construction.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import numpy as np

__all__ = ["RateReports", "RerouteTasks", "ScoreResponses", "Assignments", "ALLOWED_MESSAGES", "check_message", "CHANGE_ROUTE"]

CHANGE_ROUTE = "change_route"


def _frozen(a: Any, dtype) -> np.ndarray:
    out = np.array(a, dtype=dtype, copy=True).reshape(-1)
    out.setflags(write=False)
    return out


@dataclass(frozen=True, eq=False)
class RateReports:
    """One step's crowdsensing reports, one row per reporting RV (no sender).

    Attributes:
      segment: ``(R,) int32`` segment the reporting RV is on.
      rate: ``(R,) float32`` observed RV share within the sensing radius, [0, 1].
      own: ``(R,) bool`` the reporter is on ``segment`` (always True in the
        paper's mode; False for a neighbouring segment the RV can see).
      epsilon: local differential privacy budget per report (``None``: exact rates).
    """

    segment: np.ndarray
    rate: np.ndarray
    own: np.ndarray | None = None
    epsilon: float | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "segment", _frozen(self.segment, np.int32))
        object.__setattr__(self, "rate", _frozen(self.rate, np.float32))
        own = np.ones(self.segment.shape, bool) if self.own is None else self.own
        object.__setattr__(self, "own", _frozen(own, bool))
        if self.own.shape != self.segment.shape:
            raise ValueError("RateReports: own and segment differ in length")
        if self.segment.shape != self.rate.shape:
            raise ValueError(f"RateReports: {self.segment.shape[0]} segments but {self.rate.shape[0]} rates")
        if not np.all(np.isfinite(self.rate)):
            raise ValueError("RateReports: a rate is NaN or infinite")


@dataclass(frozen=True, eq=False)
class RerouteTasks:
    """Re-routing tasks, broadcast: RVs on ``donor[k]`` may answer task ``task_id[k]``.

    Attributes:
      round: coordinator round number.
      task_id: ``(M,) int64`` unique over the whole run.
      shortage: ``(M,) int32`` segment short of RVs.
      donor: ``(M,) int32`` segment whose RVs are asked.
    """

    round: int
    task_id: np.ndarray
    shortage: np.ndarray
    donor: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "task_id", _frozen(self.task_id, np.int64))
        object.__setattr__(self, "shortage", _frozen(self.shortage, np.int32))
        object.__setattr__(self, "donor", _frozen(self.donor, np.int32))

    def __len__(self) -> int:
        return int(self.task_id.shape[0])


@dataclass(frozen=True, eq=False)
class ScoreResponses:
    """RVs' answers to tasks (after Algorithm 1: one finite score per RV at most).

    Attributes:
      round: the round the tasks came from.
      task_id: ``(P,) int64``.
      pseudonym: ``(P,) int64`` the answering RV's pseudonym for this round.
      score: ``(P,) float32`` metres; ``+inf`` for tasks the RV declines.
    """

    round: int
    task_id: np.ndarray
    pseudonym: np.ndarray
    score: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "task_id", _frozen(self.task_id, np.int64))
        object.__setattr__(self, "pseudonym", _frozen(self.pseudonym, np.int64))
        object.__setattr__(self, "score", _frozen(self.score, np.float32))
        if not (self.task_id.shape == self.pseudonym.shape == self.score.shape):
            raise ValueError("ScoreResponses: task_id, pseudonym and score differ in length")


@dataclass(frozen=True, eq=False)
class Assignments:
    """Algorithm 2's decisions: the RVs behind these pseudonyms change route.

    Attributes:
      round: the round.
      pseudonym: ``(A,) int64``.
      action: always ``"change_route"``.
    """

    round: int
    pseudonym: np.ndarray
    action: str = CHANGE_ROUTE

    def __post_init__(self) -> None:
        object.__setattr__(self, "pseudonym", _frozen(self.pseudonym, np.int64))
        if self.action != CHANGE_ROUTE:
            raise ValueError(f"Assignments: unknown action {self.action!r}")


ALLOWED_MESSAGES = (RateReports, RerouteTasks, ScoreResponses, Assignments)


def check_message(msg: object, *expected: type) -> None:
    """Raises ``TypeError`` unless ``msg`` is exactly one of the ``expected`` message types."""
    if type(msg) not in expected:
        names = ", ".join(t.__name__ for t in expected)
        raise TypeError(f"the coordinator only accepts {names}; got {type(msg).__name__}")


def message_fields(msg: object) -> dict[str, Any]:
    """Field name -> value of a message (for audits)."""
    return {f.name: getattr(msg, f.name) for f in fields(msg)}
