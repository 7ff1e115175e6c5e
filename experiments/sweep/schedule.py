"""Longest jobs first: the order a sweep hands its jobs to the workers.

A worker pool finishes when its last job does; a long job started last runs
alone while the other workers idle. So jobs are started in decreasing order of
their expected wall time, estimated from the store's finished rows of the same
kind: the median ``wall_s`` of done rows that share the job's shape (kind,
method, network, scenario, steps; then kind, method and steps; then kind),
scaled by steps where only the kind matches. Jobs with no estimate go first
(they may be the long ones), in their given order. The order changes nothing
but when a job starts; every job's result is its own.
"""

from __future__ import annotations

from collections import defaultdict
from statistics import median
from typing import Sequence

__all__ = ["shape_keys", "estimate_s", "longest_first"]

_SHAPES = (("kind", "method", "net", "scenario", "steps"), ("kind", "method", "steps"), ("kind",))


def shape_keys(kind: str, config: dict) -> list[tuple]:
    """The job's shape at each level of ``_SHAPES`` (most specific first)."""
    fields = {"kind": kind, **config}
    return [tuple((f, str(fields.get(f))) for f in shape) for shape in _SHAPES]


def estimate_s(rows) -> dict[tuple, float]:
    """Shape -> median seconds (per step at the kind level) of the done rows with a wall time."""
    by: dict[tuple, list[float]] = defaultdict(list)
    for r in rows:
        if r.status != "done" or not r.wall_s:
            continue
        keys = shape_keys(r.kind, r.config)
        for k in keys[:-1]:
            by[k].append(float(r.wall_s))
        steps = float(r.config.get("steps") or 1)
        by[keys[-1]].append(float(r.wall_s) / max(steps, 1.0))
    return {k: median(v) for k, v in by.items()}


def _expected(job, table: dict[tuple, float]) -> float | None:
    keys = shape_keys(job.kind, job.config())
    for k in keys[:-1]:
        if k in table:
            return table[k]
    if keys[-1] in table:
        return table[keys[-1]] * float(job.config().get("steps") or 1)
    return None


def longest_first(jobs: Sequence, rows) -> list:
    """``jobs`` reordered: unknown first (stable), then by expected wall time, longest first."""
    table = estimate_s(rows)
    expected = [(_expected(j, table), k, j) for k, j in enumerate(jobs)]
    unknown = [j for e, _, j in expected if e is None]
    known = sorted(((e, k, j) for e, k, j in expected if e is not None), key=lambda t: (-t[0], t[1]))
    return unknown + [j for _, _, j in known]
