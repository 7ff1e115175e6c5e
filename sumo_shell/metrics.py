"""Run metrics accumulated from per-step snapshots (numpy, no SUMO calls)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sumo_shell.session import StepCounts
from sumo_shell.state import Snapshot

__all__ = ["RunMetrics", "CollisionLog"]


@dataclass
class RunMetrics:
    """Network-wide counters of one run.

    ``backlog_max`` / ``backlog_end``: the most vehicles waiting to be inserted
    (due to depart, no room at their first lane) at any step, and at the last.
    ``avg_waiting_s`` is the mean, over every vehicle that entered the network,
    of the seconds it spent below 0.1 m/s (SUMO's waiting definition, the same
    as tripinfo's ``waitingTime``), vehicles still driving at the end included.
    """

    step_length_s: float = 1.0
    steps: int = 0
    departed: int = 0
    arrived: int = 0
    teleported: int = 0
    collided: int = 0
    backlog_max: int = 0
    backlog_end: int = 0
    vehicle_m: float = 0.0
    _waiting: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float64))
    _seen: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    _rv: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))

    def update(self, counts: StepCounts, snap: Snapshot) -> None:
        self.steps += 1
        self.departed += counts.departed
        self.arrived += counts.arrived
        self.teleported += counts.teleported
        self.collided += counts.collided
        self.backlog_end = counts.backlog
        self.backlog_max = max(self.backlog_max, counts.backlog)
        self.vehicle_m += float(snap.speed.sum()) * self.step_length_s
        if snap.vid.size:
            need = int(snap.vid.max()) + 1
            if need > self._waiting.size:
                grow = max(need, 2 * self._waiting.size)
                self._waiting = np.pad(self._waiting, (0, grow - self._waiting.size))
                self._seen = np.pad(self._seen, (0, grow - self._seen.size))
                self._rv = np.pad(self._rv, (0, grow - self._rv.size))
            self._seen[snap.vid] = True
            self._rv[snap.vid] = snap.is_rv
            self._waiting[snap.vid] = snap.waiting  # the session accumulates it per vehicle

    @property
    def vehicles(self) -> int:
        return int(self._seen.sum())

    @property
    def avg_waiting_s(self) -> float:
        n = self.vehicles
        return float(self._waiting[self._seen].sum() / n) if n else 0.0

    @property
    def rv_share(self) -> float:
        n = self.vehicles
        return float(self._rv[self._seen].sum() / n) if n else 0.0

    def summary(self) -> dict:
        return {
            "steps": self.steps,
            "vehicles": self.vehicles,
            "departed": self.departed,
            "arrived": self.arrived,
            "avg_waiting_s": round(self.avg_waiting_s, 4),
            "teleports": self.teleported,
            "collisions": self.collided,
            "backlog_max": self.backlog_max,
            "backlog_end": self.backlog_end,
            "rv_share": round(self.rv_share, 4),
            "vehicle_km": round(self.vehicle_m / 1000.0, 3),
        }


class CollisionLog:
    """Distinct colliding vehicle pairs of a run, split by who and where (no SUMO calls).

    A pair counts once, at its first report (SUMO reports a lasting overlap every
    step). ``kind`` is ``rv_rv``, ``rv_hv`` or ``hv_hv``; ``inside`` means the
    first report lay on an internal lane of an RV-controlled junction
    (``controlled`` ids; internal lanes are named ``:<junction>_<link>_<lane>``).
    Pairs first reported just after one of the two ended a teleport (SUMO put it
    back where it found room) are counted as every pair, and also as ``after_teleport``.
    """

    def __init__(self, controlled: tuple[str, ...] | list[str] = ()) -> None:
        self.controlled = frozenset(controlled)
        self.pairs: dict[tuple[str, str], tuple[str, bool, str, bool]] = {}

    def junction_of(self, lane: str) -> str | None:
        if not lane.startswith(":"):
            return None
        parts = lane[1:].rsplit("_", 2)
        return parts[0] if len(parts) == 3 else None

    def add(self, events) -> None:
        """``events``: ``(collider, victim, collider_rv, victim_rv, lane[, after_teleport])`` tuples
        (``SumoSession.collisions``)."""
        for a, b, a_rv, b_rv, lane, *after in events:
            key = (a, b) if a <= b else (b, a)
            if key in self.pairs:
                continue
            kind = "rv_rv" if a_rv and b_rv else ("rv_hv" if a_rv or b_rv else "hv_hv")
            self.pairs[key] = (kind, self.junction_of(lane) in self.controlled, lane, bool(after and after[0]))

    def inside_of(self, ids) -> dict:
        """Pairs first seen inside the given junctions: ``{"total", "rv_rv", "rv_hv", "hv_hv", "after_teleport"}``."""
        ids = frozenset(ids)
        out = {"total": 0, "rv_rv": 0, "rv_hv": 0, "hv_hv": 0, "after_teleport": 0}
        for kind, _, lane, after in self.pairs.values():
            if self.junction_of(lane) in ids:
                out["total"] += 1
                out[kind] += 1
                out["after_teleport"] += after
        return out

    def summary(self) -> dict:
        """``{"pairs", "inside", "outside", "inside_rv_rv", ..., "outside_hv_hv", "after_teleport",
        "inside_after_teleport"}`` counts."""
        out = {"pairs": len(self.pairs), "inside": 0, "outside": 0, "after_teleport": 0, "inside_after_teleport": 0}
        for where in ("inside", "outside"):
            for kind in ("rv_rv", "rv_hv", "hv_hv"):
                out[f"{where}_{kind}"] = 0
        for kind, inside, _, after in self.pairs.values():
            where = "inside" if inside else "outside"
            out[where] += 1
            out[f"{where}_{kind}"] += 1
            out["after_teleport"] += after
            out["inside_after_teleport"] += after and inside
        return out
