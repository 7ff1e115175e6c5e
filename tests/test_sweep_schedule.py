"""Longest jobs first, from the store's recorded wall times."""

from __future__ import annotations

from dataclasses import dataclass

from experiments.sweep.schedule import longest_first
from experiments.sweep.store import Row


@dataclass(frozen=True)
class _Job:
    kind: str
    method: str
    steps: int
    net: str = "n"
    scenario: str = "evening"

    def config(self) -> dict:
        return {"method": self.method, "steps": self.steps, "net": self.net, "scenario": self.scenario}


def _row(kind, method, steps, wall, status="done", scenario="evening"):
    return Row("k", kind, {"method": method, "steps": steps, "net": "n", "scenario": scenario}, status, None, None, [], 1, wall, 0.0)


def test_longest_first__orders_by_recorded_wall_time_unknown_first():
    rows = [
        _row("coordination", "phase", 1000, 60.0), _row("coordination", "phase", 1000, 80.0),
        _row("coordination", "tl", 1000, 10.0), _row("coordination", "wang", 1000, 40.0),
        _row("coordination", "learned", 1000, 500.0, status="failed"),  # failed rows are no estimate
        _row("route_selection", "ours", 900, 90.0),
    ]
    jobs = [
        _Job("coordination", "tl", 1000), _Job("coordination", "learned", 1000), _Job("coordination", "phase", 1000),
        _Job("coordination", "wang", 1000), _Job("coordination", "tl", 1000, scenario="morning"),
        _Job("route_selection", "paper", 1800), _Job("forecast_data", "x", 100),
    ]
    order = longest_first(jobs, rows)
    assert sorted(map(id, order)) == sorted(map(id, jobs))  # nothing lost or duplicated
    names = [(j.kind, j.method, j.steps, j.scenario) for j in order]
    # forecast_data has no row of its kind: unknown, first. learned has only a failed row: the kind's median
    # 0.05 s/step x 1000 = 50 s; route_selection paper 1800 steps: its kind's 0.1 s/step x 1800 = 180 s
    assert names == [("forecast_data", "x", 100, "evening"), ("route_selection", "paper", 1800, "evening"),
                     ("coordination", "phase", 1000, "evening"), ("coordination", "learned", 1000, "evening"),
                     ("coordination", "wang", 1000, "evening"), ("coordination", "tl", 1000, "evening"),
                     ("coordination", "tl", 1000, "morning")]  # fmt: skip
