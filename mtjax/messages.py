"""The only messages that cross between RVs and the coordinator.

Privacy is structural: these four frozen types are all the coordinator's
methods accept (``check_message`` raises for anything else), and none of
them can carry a route, a destination, a position or a vehicle id. Rows of a
batch are anonymous: a rate report has no sender; a score response carries
a *pseudonym* drawn fresh every round, so answers of one vehicle cannot be
linked over time. Arrays are copied read-only on construction.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import jax
import numpy as np

__all__ = ["RateReports", "RerouteTasks", "ScoreResponses", "Assignments", "ALLOWED_MESSAGES", "check_message", "CHANGE_ROUTE"]

CHANGE_ROUTE = "change_route"


def _frozen(a: Any, dtype) -> np.ndarray:
    out = np.array(a, dtype=dtype, copy=True).reshape(-1)
    out.setflags(write=False)
    return out


def _frozen_device(a: jax.Array, dtype) -> jax.Array:
    """Device arrays are immutable already: kept where they are (no copy, no wait for the kernel)."""
    if not isinstance(a, jax.Array):
        raise TypeError(f"RateReports: mixes device and host arrays ({type(a).__name__})")
    a = a if a.dtype == dtype else a.astype(dtype)
    return a if a.ndim == 1 else a.reshape(-1)  # an eager reshape is a dispatch (~16 us), even to the same shape


@dataclass(frozen=True, eq=False)
class RateReports:
    """One step's crowdsensing reports, one row per report (no sender).

    Attributes:
      segment: ``(R,) int32`` segment the report is about.
      rate: ``(R,) float32`` observed RV share within the sensing radius, [0, 1].
      own: ``(R,) bool`` the reporter is on ``segment`` (always True in the
        paper's mode; False for a neighbouring segment the RV can see).
      valid: ``(R,) bool`` real rows (default: all). The RV side sends fixed-shape
        batches: every RV's report slots, the unused ones masked.
      epsilon: local differential privacy budget per report (``None``: exact rates).

    Host arrays are copied read-only and checked here (equal lengths, finite rates).
    Device arrays (``jax.Array``, the RV side's jitted reports) stay on the device and are
    checked for their lengths only, so sending never waits for the kernel; the coordinator
    drops and counts valid rows with a segment outside the graph or a non-finite rate, and
    its next ``estimate`` raises ``ValueError`` naming them.
    """

    segment: np.ndarray
    rate: np.ndarray
    own: np.ndarray | None = None
    valid: np.ndarray | None = None
    epsilon: float | None = None

    def __post_init__(self) -> None:
        device = isinstance(self.segment, jax.Array)
        freeze = _frozen_device if device else _frozen
        object.__setattr__(self, "segment", freeze(self.segment, np.int32))
        n = self.segment.shape[0]
        for name in ("own", "valid"):
            value = getattr(self, name)
            if value is None:
                value = jax.numpy.ones(n, bool) if device else np.ones(n, bool)
            object.__setattr__(self, name, freeze(value, bool))
        object.__setattr__(self, "rate", freeze(self.rate, np.float32))
        for name in ("own", "valid", "rate"):
            if getattr(self, name).shape[0] != n:
                raise ValueError(f"RateReports: {n} segments but {getattr(self, name).shape[0]} {name} values")
        if not device and not np.all(np.isfinite(self.rate[self.valid])):
            raise ValueError("RateReports: a rate is NaN or infinite")

    @property
    def on_device(self) -> bool:
        """The arrays are device arrays (checked by the coordinator, not here)."""
        return isinstance(self.segment, jax.Array)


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

