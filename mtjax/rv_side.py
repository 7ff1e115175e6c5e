"""The RV side of route selection: sensing reports and private scoring (Algorithm 1).

Everything here runs "on the vehicles": it sees positions, routes and
destinations, and emits only ``mtjax.messages`` types. In simulation all RVs
are served by one batched call; the mapping pseudonym -> RV row lives in
``RVFleet`` only and is replaced every round.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mtjax import ldp, routing, sensing
from mtjax.graph import RoadGraph
from mtjax.messages import Assignments, RateReports, RerouteTasks, ScoreResponses

__all__ = ["RVSideConfig", "RVPrivate", "RVFleet"]


@dataclass(frozen=True)
class RVSideConfig:
    """Settings of the RVs' onboard logic.

    Attributes:
      radius_m: sensing radius (the paper: 30 m).
      ldp_epsilon: if set, each rate report is epsilon-LDP (``mtjax.ldp``).
      max_per_rv: task slots an RV considers per round.
      skip_on_route: decline a task whose shortage segment is already on the
        RV's remaining route (it goes there anyway; the paper does not skip).
      max_score_m: decline tasks whose score exceeds this (``inf``: never).
      table_max_segments: cache an all-pairs distance table up to this size.
      neighbour_segments: also report the RV share seen on up to this many
        neighbouring segments (0: the paper, one report on the own segment).
    """

    radius_m: float = 30.0
    ldp_epsilon: float | None = None
    max_per_rv: int = 4
    skip_on_route: bool = False
    max_score_m: float = float("inf")
    table_max_segments: int = 4000
    neighbour_segments: int = 0


class RVPrivate(NamedTuple):
    """Private state of the RVs that hold tasks (host numpy, ``C`` RVs).

    Attributes:
      row: ``(C,) int64`` the RV's row in the caller's vehicle arrays.
      segment: ``(C,) int32`` current segment.
      destination: ``(C,) int32`` last segment of its route.
      remaining_m: ``(C,) float32`` length of the rest of its route after the
        current segment, metres.
      on_route: ``(C, n_segments) bool`` or None: segments on the rest of its route.
    """

    row: np.ndarray
    segment: np.ndarray
    destination: np.ndarray
    remaining_m: np.ndarray
    on_route: np.ndarray | None = None


def _fixed_reports(
    vehicles: sensing.Vehicles, radius: jnp.ndarray, key: jax.Array, epsilon: jnp.ndarray, count: jnp.ndarray, *,
    neighbour_segments: int, noisy: bool,
) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """One step's rate reports as fixed-shape arrays: every RV's, ``R = V * (1 + neighbour_segments)`` slots.

    Returns ``(segment, rate, own, valid, count)``: ``(R,) int32`` (0 where not valid), ``(R,) float32``,
    ``(R,) bool`` the reporter is on the segment, ``(R,) bool`` a real report (row-major over
    vehicles, then their segments: the order of the host-packed reports), and ``count`` plus the
    valid reports (a running total kept on the device).
    """
    on_seg = jnp.asarray(vehicles.segment, jnp.int32) >= 0
    if neighbour_segments > 0:
        views = sensing.segment_views(vehicles, radius, max_segments=1 + neighbour_segments)
        is_rv = jnp.asarray(vehicles.is_rv, bool) & jnp.asarray(vehicles.valid, bool)
        valid = views.valid & (is_rv & on_seg)[:, None]
        rate = views.rv_count.astype(jnp.float32) / jnp.maximum(views.count, 1).astype(jnp.float32)
        own = jnp.zeros(valid.shape, bool).at[:, 0].set(True)
        segment = views.segment
    else:
        local = sensing.local_rates(vehicles, radius)
        valid, rate, own = local.reports & on_seg, local.p_v, jnp.ones(on_seg.shape, bool)
        segment = jnp.asarray(vehicles.segment, jnp.int32)
    valid, rate, own = valid.reshape(-1), rate.reshape(-1), own.reshape(-1)
    if noisy:
        rate = ldp.laplace_rates(key, rate, epsilon)
    segment = jnp.where(valid, segment.reshape(-1), 0)
    return segment, jnp.where(valid, rate, 0.0), own & valid, valid, count + valid.sum(dtype=jnp.int32)


_reports_kernel = jax.jit(_fixed_reports, static_argnames=("neighbour_segments", "noisy"))
_keep_best = jax.jit(routing.keep_best_task)
_score_tasks = jax.jit(routing.score_tasks, static_argnames=("width", "max_sources"))  # shared by every fleet


class RVFleet:
    """All RVs' onboard logic, batched.

    Args:
      graph: the public road graph (for shortest paths).
      config: onboard settings.
      seed: seeds pseudonyms and LDP noise.
    """

    def __init__(self, graph: RoadGraph, config: RVSideConfig = RVSideConfig(), *, seed: int = 0) -> None:
        self.graph = graph
        self.config = config
        self._rng = np.random.default_rng(seed)
        self._key = jax.random.PRNGKey(seed)
        self._table = routing.distance_table(graph) if graph.n_segments <= config.table_max_segments else None
        # Without a table, the Gauss-Seidel sweep order (topology only) is built once per network here
        # instead of inside every scoring call (about a third of a cold call on a 14k-segment grid).
        self._width = max(routing.max_degree(graph), routing.max_degree(graph, reverse=True))  # static, for jit
        self._order = routing.sweep_order(graph, width=self._width) if self._table is None else None
        self._pseudonyms: dict[int, tuple[int, int]] = {}  # pseudonym -> (row, shortage)
        self._used: set[int] = set()
        self._report_count = jnp.zeros((), jnp.int32)  # on the device: read when stats are asked for
        self._counts = {"responses": 0, "declined_on_route": 0}

    # sensing ---------------------------------------------------------------
    def reports(self, vehicles: sensing.Vehicles) -> RateReports:
        """Each RV on a segment reports the RV share it sees within the radius.

        With ``neighbour_segments > 0`` an RV sends one report per segment it
        sees (its own first), each the RV share among the vehicles it sees there.

        One jitted call; the message holds fixed-shape device arrays with a ``valid``
        mask (``RateReports``), so nothing waits for the kernel here: the
        coordinator's aggregation is queued behind it and the simulation steps on.
        With ``ldp_epsilon`` set, every report slot gets its own Laplace draw.
        """
        eps = self.config.ldp_epsilon
        sub = self._key
        if eps is not None:
            self._key, sub = jax.random.split(self._key)
        segment, rate, own, valid, self._report_count = _reports_kernel(
            vehicles, np.float32(self.config.radius_m), sub, np.float32(eps if eps is not None else 1.0),
            self._report_count, neighbour_segments=self.config.neighbour_segments, noisy=eps is not None,
        )  # fmt: skip
        return RateReports(segment=segment, rate=rate, own=own, valid=valid, epsilon=eps)

    @property
    def stats(self) -> dict[str, int]:
        """Counts: rate reports sent, score responses, tasks declined as already on the route."""
        return {"reports": int(self._report_count), **self._counts}

    # route selection -------------------------------------------------------
    def candidates(self, tasks: RerouteTasks, rv_segment: np.ndarray) -> np.ndarray:
        """Rows (into ``rv_segment``) of RVs on a donor segment of some task."""
        if len(tasks) == 0:
            return np.zeros(0, np.int64)
        return np.flatnonzero(np.isin(rv_segment, tasks.donor) & (rv_segment >= 0))

    def respond(self, tasks: RerouteTasks, private: RVPrivate) -> ScoreResponses:
        """Algorithm 1 for every RV in ``private``: score its tasks, keep the best."""
        self._pseudonyms = {}
        empty = ScoreResponses(round=tasks.round, task_id=np.zeros(0), pseudonym=np.zeros(0), score=np.zeros(0))
        if private.row.size == 0 or len(tasks) == 0:
            return empty
        k = self.config.max_per_rv
        by_donor: dict[int, list[int]] = {}
        for t, d in enumerate(tasks.donor.tolist()):
            by_donor.setdefault(d, []).append(t)
        c = private.row.size
        slots = np.full((c, k), -1, np.int64)
        for i, seg in enumerate(private.segment.tolist()):
            mine = by_donor.get(seg, [])[:k]
            slots[i, : len(mine)] = mine
        has = slots >= 0
        pairs_rv, pairs_slot = np.nonzero(has)
        task_rows = slots[pairs_rv, pairs_slot]
        p = pairs_rv.size
        size = max(64, -(-p // 64) * 64)
        pad = size - p

        def padded(a, dtype):
            return jnp.asarray(np.pad(np.asarray(a, dtype), (0, pad)))

        sh = tasks.shortage[task_rows]
        valid = np.ones(p, bool)
        if self.config.skip_on_route and private.on_route is not None:
            on = private.on_route[pairs_rv, sh]
            self._counts["declined_on_route"] += int(on.sum())
            valid &= ~on
        score = _score_tasks(
            self.graph, padded(private.segment[pairs_rv], np.int32), padded(sh, np.int32),
            padded(private.destination[pairs_rv], np.int32), padded(private.remaining_m[pairs_rv], np.float32),
            jnp.asarray(np.pad(valid, (0, pad))), table=self._table, order=self._order,
            width=self._width,
        )  # fmt: skip
        score = np.asarray(score)[:p]
        score = np.where(score > self.config.max_score_m, np.inf, score)
        rows_padded = max(64, -(-c // 64) * 64)  # fixed size classes: one compile each
        mat = np.full((rows_padded, k), np.inf, np.float32)
        mat[pairs_rv, pairs_slot] = score
        best = np.asarray(_keep_best(jnp.asarray(mat)))[:c]  # Algorithm 1
        pseud = self._fresh_pseudonyms(c)
        best_slot = np.argmin(best, axis=1)
        for i in range(c):
            if np.isfinite(best[i, best_slot[i]]):
                self._pseudonyms[int(pseud[i])] = (int(private.row[i]), int(tasks.shortage[slots[i, best_slot[i]]]))
        out_scores = best[pairs_rv, pairs_slot]
        self._counts["responses"] += p
        return ScoreResponses(round=tasks.round, task_id=tasks.task_id[task_rows], pseudonym=pseud[pairs_rv], score=out_scores)

    def resolve(self, assignments: Assignments) -> list[tuple[int, int]]:
        """``(row, shortage segment)`` of each RV told to change route (RV side only)."""
        return [self._pseudonyms[p] for p in assignments.pseudonym.tolist() if p in self._pseudonyms]

    def _fresh_pseudonyms(self, c: int) -> np.ndarray:
        out = []
        while len(out) < c:
            for v in self._rng.integers(1, 2**62, size=c - len(out)).tolist():
                if v not in self._used:
                    self._used.add(v)
                    out.append(v)
        return np.asarray(out, np.int64)
