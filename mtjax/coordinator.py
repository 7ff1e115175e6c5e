"""The central coordinator: estimates, forecasts, detects shortage, assigns RVs.

It is built from the public map (the ``RoadGraph``) and a config only, never
from the simulation, a vehicle snapshot, routes or destinations; its methods
accept nothing but the message types of ``mtjax.messages`` (checked), so
private data cannot reach it by construction. It imports kernels and message
types only.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mtjax import routing, shortage
from mtjax.forecast import propagation
from mtjax.graph import RoadGraph, max_degree
from mtjax.messages import Assignments, RateReports, RerouteTasks, ScoreResponses, check_message

__all__ = ["CoordinatorConfig", "Estimate", "Coordinator", "aggregate_reports"]


@dataclass(frozen=True)
class CoordinatorConfig:
    """How the coordinator decides.

    Attributes:
      target: target RV rate ``P_target``.
      lam: shortage threshold ``lambda`` (the paper: 0.05).
      hops: donors up to this many arcs upstream (the paper: 1).
      donor_rule: ``"surplus"``: donors need ``P_p > P_target`` (the paper);
        ``"not_short"``: any observed donor not itself in shortage.
      horizon: forecast steps for detection (0: detect on the current estimate).
      window: steps of reports averaged into one estimate (the paper: 1).
      demand_scale: multiplies ``D_e`` (>1 over-asks to cover RVs that decline).
      inflight_rounds: RVs assigned to ``e`` in the last rounds are subtracted
        from ``D_e`` for this many rounds (0: off, the paper).
      max_tasks: static task budget per round.
      use_prior: treat an unobserved segment with an offline occupancy prior
        as holding ``prior`` HVs and no RV (the coordinator's blind spot:
        segments with HVs only send no report).
      prior_min: only segments whose prior is at least this many vehicles.
      donors: ``"upstream"`` (donors up to ``hops`` arcs upstream; the paper) or ``"within"``
        (any surplus segment whose shortest path to the shortage is within ``detour_budget_m``).
      detour_budget_m: the ``"within"`` donors' largest distance to the shortage segment, m.
      aim: ``"all"`` (every shortage segment alike; the paper) or ``"approaches"`` (segments
        feeding RV-controlled junctions first, by their traffic: ``shortage.feed_weight``;
        needs the coordinator's ``approach`` mask).
    """

    target: float = 0.5
    lam: float = 0.05
    hops: int = 1
    donor_rule: str = "surplus"
    horizon: int = 100
    window: int = 1
    demand_scale: float = 1.0
    inflight_rounds: int = 0
    max_tasks: int = 512
    use_prior: bool = False
    prior_min: float = 0.3
    donors: str = "upstream"
    detour_budget_m: float = 1500.0
    aim: str = "all"

    def __post_init__(self) -> None:
        if self.donors not in ("upstream", "within"):
            raise ValueError(f"unknown donors {self.donors!r}; choose upstream or within")
        if self.aim not in ("all", "approaches"):
            raise ValueError(f"unknown aim {self.aim!r}; choose all or approaches")
        if self.aim == "approaches" and self.donors != "within":
            raise ValueError('aim="approaches" orders tasks by what they feed; it needs donors="within"')
        if not self.detour_budget_m > 0:
            raise ValueError(f"detour_budget_m must be > 0, got {self.detour_budget_m}")
        if not 0.0 <= self.target <= 1.0:
            raise ValueError(f"target must be in [0, 1], got {self.target}")
        if self.donor_rule not in ("surplus", "not_short"):
            raise ValueError(f"unknown donor rule {self.donor_rule!r}")
        if self.hops < 1 or self.window < 1 or self.horizon < 0:
            raise ValueError("hops and window must be >= 1 and horizon >= 0")


class Estimate(dict):
    """``p_e``, ``n_e`` ``(n,) float32`` and ``observed`` ``(n,) bool`` (numpy)."""


class _Sensing(NamedTuple):
    """The coordinator's crowdsensing state, on the device between steps (``W`` window steps, ``n`` segments).

    ``sums``, ``counts``, ``own``: ``(W, n) float32`` per-step report sums, report counts and reports
    from RVs on the segment, in ring slots; ``filled``: ``(n,) float32`` the last observed ``P_e`` of
    each segment (``target`` before any); ``p_e``, ``n_e``, ``observed``: the window's estimate;
    ``bad_segment`` / ``has_bad_segment``: the first report from outside the graph; ``bad_rate``: a
    report with a non-finite rate arrived. Bad rows are dropped from the sums.
    """

    sums: jnp.ndarray
    counts: jnp.ndarray
    own: jnp.ndarray
    filled: jnp.ndarray
    p_e: jnp.ndarray
    n_e: jnp.ndarray
    observed: jnp.ndarray
    bad_segment: jnp.ndarray
    has_bad_segment: jnp.ndarray
    bad_rate: jnp.ndarray


def _in_order_sum(a: jnp.ndarray) -> jnp.ndarray:
    """``(W, n) -> (n,)`` row after row, the order numpy's ``sum(axis=0)`` adds in (same bits)."""
    out = a[0]
    for i in range(1, a.shape[0]):
        out = out + a[i]
    return out


@partial(jax.jit, donate_argnums=(0,))
def _ingest(state: _Sensing, segment, rate, own, valid, slot, k, fallback) -> _Sensing:
    """One step's reports into ring slot ``slot``, then the estimate over the last ``k`` steps.

    ``segment``/``rate``/``own``/``valid``: ``(R,)`` a ``RateReports``' arrays; ``slot``, ``k``: ``()``
    int32; ``fallback``: ``(n,) float32`` vehicles assumed on a segment seen only from a neighbour.
    """
    n = state.filled.shape[0]
    in_graph = (segment >= 0) & (segment < n)
    finite = jnp.isfinite(rate)
    ok = valid & in_graph & finite
    total, count, own_count = aggregate_reports(segment, rate, own, ok, n=n)  # rows not ``ok`` are masked there
    sums, counts, owns = (a.at[slot].set(b) for a, b in ((state.sums, total), (state.counts, count), (state.own, own_count)))
    sum_w, count_w, own_w = _in_order_sum(sums), _in_order_sum(counts), _in_order_sum(owns)
    observed = count_w > 0
    p_e = jnp.where(observed, sum_w / jnp.maximum(count_w, 1.0), 0.0)
    n_rv = own_w / k.astype(jnp.float32)  # reports per step from RVs on the segment: |RV_e|
    n_e = jnp.where((n_rv > 0) & (p_e > 0), n_rv / jnp.where(p_e > 0, p_e, 1.0), 0.0)
    n_e = jnp.where(observed & (n_e <= 0), fallback, n_e)
    off = valid & ~in_graph
    first = jnp.where(state.has_bad_segment, state.bad_segment, segment[jnp.argmax(off)])
    return _Sensing(
        sums, counts, owns, jnp.where(observed, p_e, state.filled), p_e, n_e, observed,
        first, state.has_bad_segment | off.any(), state.bad_rate | (valid & ~finite).any(),
    )  # fmt: skip


@partial(jax.jit, static_argnames=("n",))
def aggregate_reports(
    segment: jnp.ndarray, rate: jnp.ndarray, own: jnp.ndarray, valid: jnp.ndarray, *, n: int
) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """Per-segment sum of reported rates, number of reports, and reports from RVs on it.

    Args:
      segment: ``(R,) int32`` padded report segments.
      rate: ``(R,) float32``.
      own: ``(R,) bool`` reporter is on the segment.
      valid: ``(R,) bool`` real reports.
      n: static number of segments.

    Returns:
      ``(rate_sum, count, own_count)``, each ``(n,) float32``.
    """
    idx = jnp.where(valid, segment, n)
    total = jax.ops.segment_sum(jnp.where(valid, rate, 0.0), idx, num_segments=n + 1)[:n]
    count = jax.ops.segment_sum(valid.astype(jnp.float32), idx, num_segments=n + 1)[:n]
    own_count = jax.ops.segment_sum((valid & own).astype(jnp.float32), idx, num_segments=n + 1)[:n]
    return total, count, own_count


def _detect_kernel(graph, params, p_e, n_e, observed, filled, target, lam, demand_scale, inflight, reported, *, horizon,
                   donor_rule):  # fmt: skip
    """Shortage on the forecast horizon (or the estimate), demand less RVs in flight, and the donors allowed."""
    if horizon > 0:
        pred = propagation.rollout(params, graph, filled[:, None], horizon)[..., 0]
        det = shortage.detect_horizon(jnp.clip(pred, 0.0, 1.0), n_e, observed, target, lam)
    else:
        det = shortage.detect(p_e, n_e, observed, target, lam)
    demand = jnp.maximum(jnp.ceil(det.demand * demand_scale) - inflight, 0).astype(jnp.int32)
    demand = jnp.where(det.is_shortage, demand, 0)
    surplus = det.surplus & reported if donor_rule == "surplus" else reported & ~det.is_shortage
    return det._replace(demand=demand, surplus=surplus)


@partial(jax.jit, static_argnames=("max_tasks", "horizon", "donor_rule"))
def _plan_kernel(graph, params, p_e, n_e, observed, filled, target, lam, demand_scale, inflight, reported, upstream, *,
                 max_tasks, horizon, donor_rule):  # fmt: skip
    """Detection, then tasks to the upstream donors of the coordinator's precomputed ``upstream`` table."""
    det = _detect_kernel(graph, params, p_e, n_e, observed, filled, target, lam, demand_scale, inflight, reported,
                         horizon=horizon, donor_rule=donor_rule)  # fmt: skip
    return det, shortage.make_tasks(graph, det, max_tasks=max_tasks, upstream=upstream)


@partial(jax.jit, static_argnames=("max_tasks", "horizon", "donor_rule"))
def _plan_within_kernel(graph, params, p_e, n_e, observed, filled, target, lam, demand_scale, inflight, reported, reach,
                        distance_m, order, approach, aim_other, *, max_tasks, horizon, donor_rule):  # fmt: skip
    """``_plan_kernel`` with donors by detour budget and tasks weighted by what the shortage segments feed."""
    det = _detect_kernel(graph, params, p_e, n_e, observed, filled, target, lam, demand_scale, inflight, reported,
                         horizon=horizon, donor_rule=donor_rule)  # fmt: skip
    weight = shortage.feed_weight(approach, n_e, other=aim_other)
    return det, shortage.make_tasks_within(det, reach, weight, distance_m, max_tasks=max_tasks, order=order)


class Coordinator:
    """Receives messages, returns messages; holds only what they told it.

    Args:
      graph: the public road graph.
      config: decision settings.
      forecaster: fitted ``propagation`` parameters (``F = 1``: the RV rate);
        required when ``config.horizon > 0``.
      prior: ``(n,) float32`` offline mean vehicle count of each segment at
        steps no RV reported from it (public statistics from earlier runs).
      approach: ``(n,) bool`` segments that end at an RV-controlled junction (public map
        data: which junctions the RVs control); used by ``aim="approaches"``.
    """

    def __init__(
        self,
        graph: RoadGraph,
        config: CoordinatorConfig,
        forecaster: propagation.PropagationParams | None = None,
        prior: np.ndarray | None = None,
        approach: np.ndarray | None = None,
    ) -> None:
        if config.use_prior and prior is None:
            raise ValueError("use_prior needs an occupancy prior (from `mtjax forecast fit`)")
        self._prior = None if prior is None else np.asarray(prior, np.float32).reshape(graph.n_segments)
        if config.horizon > 0 and forecaster is None:
            raise ValueError("a forecast horizon needs fitted propagation parameters (or set horizon=0)")
        self.graph = graph
        self.config = config
        self.forecaster = forecaster
        n = graph.n_segments
        self._n = n
        if config.aim == "approaches" and approach is None:
            raise ValueError('aim="approaches" needs the approach mask of the RV-controlled junctions')
        self._approach = jnp.asarray(np.zeros(n, bool) if approach is None else np.asarray(approach, bool).reshape(n))
        self._reach = self._distance_m = self._within_order = None
        if config.donors == "within":  # the public map's all-pairs distances, once
            mm = np.asarray(routing.distance_table(graph))
            distance_m = np.where(mm >= routing.UNREACHABLE_MM, np.inf, mm / 1000.0).astype(np.float32)
            self._distance_m = jnp.asarray(distance_m)
            self._reach = jnp.asarray((mm > 0) & (mm <= config.detour_budget_m * 1000.0))
            self._within_order = shortage.within_order(distance_m)  # the tasks' tie-break: topology only
        self._width = max_degree(graph)
        # The donors' table depends on the topology only: built once here, not on every plan.
        self._upstream = shortage.upstream_table(graph, hops=config.hops, width=self._width) if config.donors == "upstream" else None
        ring = lambda: np.zeros((config.window, n), np.float32)  # noqa: E731  (separate buffers: donated)
        self._sensing = jax.device_put(_Sensing(
            ring(), ring(), ring(), np.full(n, config.target, np.float32), np.zeros(n, np.float32),
            np.zeros(n, np.float32), np.zeros(n, bool), np.int32(0), np.False_, np.False_,
        ))  # fmt: skip
        self._fallback = jnp.asarray(np.maximum(1.0, self._prior) if self._prior is not None else np.ones(n, np.float32))
        self._steps = 0
        self._estimate: Estimate | None = None
        self.round = 0
        self._task_shortage: dict[int, int] = {}
        self._demand = np.zeros(n, np.int32)
        self._inflight = np.zeros((max(config.inflight_rounds, 1), n), np.int32)
        self._next_task = 0
        self.stats = {"rounds": 0, "tasks": 0, "shortage_segments": 0, "assigned": 0, "demand": 0}

    # crowdsensing --------------------------------------------------------------
    def receive_reports(self, reports: RateReports) -> None:
        """One step's rate reports, aggregated on the device (nothing waits for them here).

        Raises ValueError for a segment outside the graph: at once for host arrays; for the
        device arrays of the RV side's jitted reports at the next :meth:`estimate` (those rows
        are dropped from the sums meanwhile), as for a non-finite rate.
        """
        check_message(reports, RateReports)
        seg, rate, own, valid = reports.segment, reports.rate, reports.own, reports.valid
        if not reports.on_device:
            bad = valid & ((seg < 0) | (seg >= self._n))
            if bad.any():
                raise ValueError(f"rate report from segment {int(seg[bad][0])}, outside the graph (0..{self._n - 1})")
            pad = max(256, -(-seg.size // 256) * 256) - seg.size  # few shapes: few compiles
            seg, rate, own, valid = (np.pad(a, (0, pad)) for a in (seg, rate, own, valid))
        slot = np.int32(self._steps % self.config.window)
        self._steps += 1
        k = np.int32(min(self._steps, self.config.window))
        self._sensing = _ingest(self._sensing, seg, rate, own, valid, slot, k, self._fallback)
        self._estimate = None

    def estimate(self) -> Estimate:
        """``P_e`` (mean reported rate over the window), ``N_e = |RV_e| / P_e`` and the mask.

        ``|RV_e|`` counts reports from RVs on ``e`` per step. A segment seen only
        from a neighbouring segment (no RV on it: ``P_e`` is 0 or from others'
        views) gets ``N_e`` = its occupancy prior, at least 1 vehicle. Before any
        report: zeros, nothing observed. Copies the device estimate to the host once
        per step of reports, however often asked.
        """
        if self._estimate is not None:
            return self._estimate
        s = self._sensing  # the estimate and the checks; the window's rings stay on the device
        p_e, n_e, observed, filled, bad, has_bad, bad_rate = jax.device_get(
            (s.p_e, s.n_e, s.observed, s.filled, s.bad_segment, s.has_bad_segment, s.bad_rate))
        if has_bad:
            raise ValueError(f"rate report from segment {int(bad)}, outside the graph (0..{self._n - 1})")
        if bad_rate:
            raise ValueError("a rate report holds a NaN or infinite rate")
        self._filled = filled  # the last observed P_e of each segment, for the plan's forecast
        self._estimate = Estimate(p_e=p_e, n_e=n_e, observed=observed)
        return self._estimate

    def view(self) -> Estimate:
        """The state the plan detects shortage on: :meth:`estimate`, and with ``use_prior`` each blind
        segment (unobserved, prior at least ``prior_min``) as holding ``prior`` HVs and no RV
        (``p_e`` 0, ``n_e`` the prior, observed). Host numpy, ``(n,)`` each; also ``filled``, the
        last observed ``P_e`` the forecast starts from (0 on blind segments)."""
        est = self.estimate()
        p_e, n_e, observed, filled = est["p_e"], est["n_e"], est["observed"], self._filled
        if self.config.use_prior:
            blind = ~observed & (self._prior >= self.config.prior_min)
            p_e = np.where(blind, 0.0, p_e).astype(np.float32)
            n_e = np.where(blind, self._prior, n_e).astype(np.float32)
            filled = np.where(blind, 0.0, filled).astype(np.float32)
            observed = observed | blind
        return Estimate(p_e=p_e, n_e=n_e, observed=observed, filled=filled)

    # route selection -----------------------------------------------------------
    def plan(self) -> RerouteTasks:
        """Detects shortage (on the forecast horizon) and broadcasts re-routing tasks."""
        self.round += 1
        cfg = self.config
        est = self.estimate()
        seen = self.view()
        p_e, n_e, observed, filled = seen["p_e"], seen["n_e"], seen["observed"], seen["filled"]
        args = (
            self.graph, self.forecaster, jnp.asarray(p_e), jnp.asarray(n_e),
            jnp.asarray(observed), jnp.asarray(filled), jnp.float32(cfg.target), jnp.float32(cfg.lam),
            jnp.float32(cfg.demand_scale), jnp.asarray(self._inflight.sum(0)), jnp.asarray(est["observed"]),
        )  # fmt: skip
        if cfg.donors == "within":
            aimed = cfg.aim == "approaches"  # else every segment weighs 1: the paper's order by shortage index
            approach = self._approach if aimed else jnp.zeros(self._n, bool)
            det, tasks = _plan_within_kernel(
                *args, self._reach, self._distance_m, self._within_order, approach, jnp.float32(0.1 if aimed else 1.0),
                max_tasks=cfg.max_tasks, horizon=cfg.horizon, donor_rule=cfg.donor_rule,
            )  # fmt: skip
        else:
            det, tasks = _plan_kernel(
                *args, self._upstream, max_tasks=cfg.max_tasks, horizon=cfg.horizon, donor_rule=cfg.donor_rule
            )  # fmt: skip
        valid = np.asarray(tasks.valid)
        sh = np.asarray(tasks.shortage)[valid]
        donor = np.asarray(tasks.source)[valid]
        ids = np.arange(self._next_task, self._next_task + sh.size, dtype=np.int64)
        self._next_task += sh.size
        self._task_shortage = dict(zip(ids.tolist(), sh.tolist()))
        self._demand = np.asarray(det.demand)
        self.stats["rounds"] += 1
        self.stats["tasks"] += int(sh.size)
        self.stats["shortage_segments"] += int(np.asarray(det.is_shortage).sum())
        self.stats["demand"] += int(self._demand.sum())
        return RerouteTasks(round=self.round, task_id=ids, shortage=sh, donor=donor)

    def assign(self, responses: ScoreResponses) -> Assignments:
        """Algorithm 2 over the round's responses."""
        check_message(responses, ScoreResponses)
        if responses.round != self.round:
            raise ValueError(f"responses for round {responses.round}, current round is {self.round}")
        known = np.array([t in self._task_shortage for t in responses.task_id.tolist()], bool)
        task_id, pseud, score = responses.task_id[known], responses.pseudonym[known], responses.score[known]
        if self.config.inflight_rounds:
            self._inflight = np.roll(self._inflight, 1, axis=0)
            self._inflight[0] = 0
        if pseud.size == 0:
            return Assignments(round=self.round, pseudonym=np.zeros(0, np.int64))
        uniq, row = np.unique(pseud, return_inverse=True)
        order = np.argsort(row, kind="stable")
        slot = np.empty_like(row)
        counts = np.bincount(row)
        starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
        slot[order] = np.arange(row.size) - np.repeat(starts, counts)
        n_rows = max(64, -(-uniq.size // 64) * 64)
        n_slots = max(4, 1 << int(counts.max() - 1).bit_length())  # power of two: few compiles
        scores = np.full((n_rows, n_slots), np.inf, np.float32)
        segs = np.zeros((n_rows, n_slots), np.int32)
        scores[row, slot] = score
        segs[row, slot] = [self._task_shortage[t] for t in task_id.tolist()]
        sel = _select(jnp.asarray(scores), jnp.asarray(segs), jnp.asarray(self._demand))
        chosen = np.asarray(sel.slot)[: uniq.size] >= 0
        if self.config.inflight_rounds:
            np.add.at(self._inflight[0], np.asarray(sel.shortage)[: uniq.size][chosen], 1)
        self.stats["assigned"] += int(chosen.sum())
        return Assignments(round=self.round, pseudonym=uniq[chosen])


_select = jax.jit(routing.select_routes)
