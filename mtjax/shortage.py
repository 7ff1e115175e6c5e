"""RV shortage detection, demand ``D_e`` and re-routing tasks.

``P_target`` and ``lam`` (the paper's lambda, 5 %) are traced arguments, so a
sweep can ``vmap`` over them; the hop count ``hops`` and the task budget
``max_tasks`` are static keyword options.

Unobserved segments (no RV reported, ``observed=False``) are handled
explicitly: their ``P_e`` is unknown and ``N_e = |RV_e| / P_e`` undefined, so
they get shortage index 0, are never shortage segments (``D_e = 0``) and
never task sources. To act on them, fill ``P_e``/``N_e`` from a forecast and
pass ``observed=True`` there (see :func:`detect_horizon`).
"""

from __future__ import annotations

from typing import Callable, Mapping, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mtjax.graph import RoadGraph, max_degree, padded_neighbours
from mtjax.ordering import lexsort_nonneg

__all__ = ["Detection", "Tasks", "Upstream", "upstream_table", "within_order", "shortage_index", "detect", "detect_horizon",
           "make_tasks", "make_tasks_within", "feed_weight", "tasks_per_rv", "DeficitVisibility", "deficit_visibility",
           "visibility_shares"]

DEMAND_TOLERANCE = 1e-4  # vehicles: float32 rounding must not turn an exact 2 into ceil(2.0000002) = 3


class Detection(NamedTuple):
    """Per-segment shortage state.

    Attributes:
      index: ``(n,) float32`` shortage index ``max(0, P_target - P_e)``;
        0 where ``P_e > P_target`` or unobserved.
      is_shortage: ``(n,) bool`` ``observed & (P_e < P_target - lam)``.
      demand: ``(n,) int32`` ``D_e = ceil((P_target - P_e) * N_e)`` on shortage
        segments, 0 elsewhere.
      surplus: ``(n,) bool`` ``observed & (P_e > P_target)``: may send RVs.
    """

    index: jnp.ndarray
    is_shortage: jnp.ndarray
    demand: jnp.ndarray
    surplus: jnp.ndarray


class Tasks(NamedTuple):
    """Fixed-size re-routing task list.

    A task asks RVs on ``source`` to re-route through ``shortage``.
    Padded rows have ``valid=False`` and zeros elsewhere.

    Attributes:
      shortage: ``(M,) int32`` shortage segment ``e``.
      source: ``(M,) int32`` upstream segment ``p`` whose RVs get the task.
      demand: ``(M,) int32`` ``D_e`` of the shortage segment.
      hops: ``(M,) int32`` arcs from ``p`` to ``e`` (1 = direct predecessor).
      valid: ``(M,) bool``.
      overflow: ``() bool`` more candidate tasks than ``M``; the kept ones are
        those of the largest shortage index (then fewer hops, lower indices).
    """

    shortage: jnp.ndarray
    source: jnp.ndarray
    demand: jnp.ndarray
    hops: jnp.ndarray
    valid: jnp.ndarray
    overflow: jnp.ndarray


def shortage_index(p_e: jnp.ndarray, observed: jnp.ndarray, p_target: float | jnp.ndarray) -> jnp.ndarray:
    """``(n,) float32`` ``max(0, P_target - P_e)``, 0 where unobserved.

    Args:
      p_e: ``(n,) float32`` RV rate per segment (fraction in [0, 1]).
      observed: ``(n,) bool``.
      p_target: target RV rate (traced scalar).
    """
    return jnp.where(observed, jnp.maximum(0.0, p_target - p_e), 0.0).astype(jnp.float32)


def detect(
    p_e: jnp.ndarray,
    n_e: jnp.ndarray,
    observed: jnp.ndarray,
    p_target: float | jnp.ndarray,
    lam: float | jnp.ndarray = 0.05,
) -> Detection:
    """Marks shortage segments ``P_e < P_target - lam`` and their demand ``D_e``.

    Args:
      p_e: ``(n,) float32`` RV rate per segment.
      n_e: ``(n,) float32`` estimated vehicles per segment.
      observed: ``(n,) bool`` segments with a valid estimate.
      p_target: target RV rate (traced).
      lam: shortage threshold (traced), 0.05 in the paper.

    Returns:
      :class:`Detection`. ``D_e`` subtracts ``DEMAND_TOLERANCE`` vehicles
      before the ceiling to absorb float32 rounding.
    """
    p_e = jnp.asarray(p_e, jnp.float32)
    n_e = jnp.where(observed, jnp.asarray(n_e, jnp.float32), 0.0)
    is_shortage = observed & (p_e < p_target - lam)
    gap = (p_target - p_e) * n_e
    demand = jnp.where(is_shortage, jnp.maximum(jnp.ceil(gap - DEMAND_TOLERANCE), 0.0), 0.0).astype(jnp.int32)
    return Detection(
        index=shortage_index(p_e, observed, p_target),
        is_shortage=is_shortage,
        demand=demand,
        surplus=observed & (p_e > p_target),
    )


def _mean(x: jnp.ndarray, axis: int) -> jnp.ndarray:
    return jnp.mean(x, axis=axis)


def detect_horizon(
    p_e: jnp.ndarray,
    n_e: jnp.ndarray,
    observed: jnp.ndarray,
    p_target: float | jnp.ndarray,
    lam: float | jnp.ndarray = 0.05,
    *,
    reduce: Callable[[jnp.ndarray, int], jnp.ndarray] = _mean,
) -> Detection:
    """Detection on a forecast: the horizon is reduced to one state, then :func:`detect`.

    The paper detects shortages on its 100-step forecast. We reduce the
    predicted ``P_e`` and ``N_e`` over the horizon with ``reduce`` (default:
    the mean, i.e. the expected rate while an RV sent now could arrive) and
    run one detection on it; pass e.g. ``lambda x, axis: jnp.min(x, axis)``
    for a worst-case rate (note it reduces ``N_e`` too).

    Args:
      p_e: ``(H, n) float32`` predicted RV rates (a rollout).
      n_e: ``(H, n)`` or ``(n,)`` float32 vehicles (a constant is fine).
      observed: ``(n,)`` or ``(H, n)`` bool; a 2-D mask must hold at every
        step. A forecast defines ``P_e`` everywhere, so ``ones`` is legitimate
        where ``n_e`` is known.
      p_target, lam: as in :func:`detect` (traced).
      reduce: static ``f(x, axis) -> x`` over the horizon axis.

    Returns:
      :class:`Detection` of shape ``(n,)``.

    Raises:
      ValueError: ``p_e`` not ``(H, n)`` with ``H >= 1``, or ``n_e`` / ``observed`` of another ``n``
        (static shapes: a 1-D ``p_e`` would be averaged over its segments).
    """
    shape = jnp.shape(p_e)
    if len(shape) != 2 or shape[0] < 1:
        raise ValueError(f"p_e must be a (H, n) forecast with H >= 1, got shape {shape}")
    for name, a in (("n_e", n_e), ("observed", observed)):
        if jnp.ndim(a) not in (1, 2) or jnp.shape(a)[-1] != shape[1] or (jnp.ndim(a) == 2 and jnp.shape(a)[0] != shape[0]):
            raise ValueError(f"{name} of shape {jnp.shape(a)} does not match p_e {shape}: give (n,) or (H, n)")
    p = reduce(jnp.asarray(p_e, jnp.float32), 0)
    n = reduce(jnp.asarray(n_e, jnp.float32), 0) if jnp.ndim(n_e) == 2 else jnp.asarray(n_e, jnp.float32)
    obs = jnp.all(observed, axis=0) if jnp.ndim(observed) == 2 else jnp.asarray(observed, bool)
    return detect(p, n, obs, p_target, lam)


def _upstream(graph: RoadGraph, hops: int, width: int) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """``(n, C)`` segments within ``hops`` arcs upstream, their hop count and mask (deduplicated)."""
    n = graph.n_segments
    pred, mask, _ = padded_neighbours(graph, width=width)
    cols, hop_cols, mask_cols = [pred], [jnp.ones_like(pred)], [mask]
    frontier, fmask = pred, mask
    for h in range(2, hops + 1):
        frontier_next = pred[frontier].reshape(n, -1)
        fmask = (fmask[:, :, None] & mask[frontier]).reshape(n, -1)
        frontier = frontier_next
        cols.append(frontier)
        hop_cols.append(jnp.full_like(frontier, h))
        mask_cols.append(fmask)
    up = jnp.concatenate(cols, axis=1)
    hop = jnp.concatenate(hop_cols, axis=1)
    ok = jnp.concatenate(mask_cols, axis=1) & (up != jnp.arange(n)[:, None])
    if hops > 1:
        # Keep each upstream segment once, at its smallest hop count.
        key = jnp.where(ok, up, n)
        order = jnp.lexsort((hop, key), axis=1)
        up, hop, key = (jnp.take_along_axis(a, order, axis=1) for a in (up, hop, key))
        dup = jnp.concatenate([jnp.zeros((n, 1), bool), key[:, 1:] == key[:, :-1]], axis=1)
        ok = (key < n) & ~dup
    return up, hop, ok


class Upstream(NamedTuple):
    """The segments within ``hops`` arcs upstream of every segment: topology only, built once per network.

    Attributes:
      segment: ``(n, C) int32`` upstream segment (each listed once, at its smallest hop count).
      hop: ``(n, C) int32`` its hop count.
      valid: ``(n, C) bool``.
      order: ``(n * C,) int32`` the flat entries (row-major) sorted by (hop, segment, upstream
        segment), the task order's tie-break, which is topology only; ``None``: :func:`make_tasks`
        builds it in every call. :func:`make_tasks` takes its tasks with one ``top_k`` over it.
    """

    segment: jnp.ndarray
    hop: jnp.ndarray
    valid: jnp.ndarray
    order: jnp.ndarray | None = None


def upstream_table(graph: RoadGraph, *, hops: int = 1, width: int | None = None) -> Upstream:
    """Host helper: :class:`Upstream` for ``graph``, columns cut to the largest row's count.

    The in-kernel table of :func:`make_tasks` has ``w + w^2 + ... + w^hops`` columns (``w`` the
    largest in-degree), most of them repeats; this one keeps ``C`` = the most distinct upstream
    segments any segment has (at least 1), valid entries first in each row. Pass it to
    :func:`make_tasks` as ``upstream`` to skip rebuilding and sorting the table on every call:
    the tasks are the same. Not jittable (``C`` depends on the topology).
    """
    if hops < 1:
        raise ValueError(f"hops must be >= 1, got {hops}")
    w = max_degree(graph) if width is None else int(width)
    up, hop, ok = (np.asarray(a) for a in _upstream(graph, hops, w))
    order = np.argsort(~ok, axis=1, kind="stable")  # valid first, row by row
    c = max(1, int(ok.sum(axis=1).max(initial=0)))
    take = lambda a: np.ascontiguousarray(np.take_along_axis(a, order, axis=1)[:, :c])  # noqa: E731
    up, hop = jnp.asarray(take(up), jnp.int32), jnp.asarray(take(hop), jnp.int32)
    return Upstream(up, hop, jnp.asarray(take(ok)), _upstream_order(up, hop))


@jax.jit
def _upstream_order(up: jnp.ndarray, hop: jnp.ndarray) -> jnp.ndarray:
    """``(n * C,) int32`` the flat ``(n, C)`` entries sorted by (hop, segment, upstream segment): the task
    order's tie-break (topology only). Every key is a non-negative int: packed radix passes."""
    row = jnp.broadcast_to(jnp.arange(up.shape[0], dtype=jnp.int32)[:, None], up.shape)
    return lexsort_nonneg((up.reshape(-1), row.reshape(-1), hop.reshape(-1)))


def within_order(distance_m: jnp.ndarray) -> jnp.ndarray:
    """``(n * n,) int32`` flat ``[p, e]`` entries sorted by (distance, ``e``, ``p``).

    The tie-break of :func:`make_tasks_within`'s task order, which depends only on the
    public distances: build it once per network and pass it there as ``order``, so each
    call picks its tasks with one ``top_k`` instead of sorting ``n^2`` entries (same tasks).
    Jittable (``make_tasks_within`` builds it in the kernel when not given).

    Args:
      distance_m: ``(n, n) float32`` ``[p, e]`` metres (``inf``: unreachable).
    """
    d = jnp.asarray(distance_m, jnp.float32)
    if d.ndim != 2 or d.shape[0] != d.shape[1]:
        raise ValueError(f"distance_m must be (n, n), got shape {d.shape}")
    n = d.shape[0]
    p, e = jnp.divmod(jnp.arange(n * n, dtype=jnp.int32), n)
    return jnp.lexsort((p, e, d.reshape(-1))).astype(jnp.int32)


def _top_tasks(key: jnp.ndarray, ok: jnp.ndarray, order: jnp.ndarray, max_tasks: int) -> tuple[jnp.ndarray, jnp.ndarray]:
    """``(take (M,) int32 flat entries, valid (M,) bool)``: the ``M`` largest ``key`` among ``ok`` entries.

    Entries are visited in ``order``; ``top_k`` keeps the lower position first among equal keys,
    so equal keys come out in ``order``: the result is that of a stable sort by ``(-key, order)``.
    """
    c = order.shape[0]
    k = min(int(max_tasks), c)
    ok_o = ok[order]
    _, pos = jax.lax.top_k(jnp.where(ok_o, key[order], -jnp.inf), k)
    take, valid = order[pos], ok_o[pos]
    pad = int(max_tasks) - k
    return jnp.pad(take, (0, pad)), jnp.pad(valid, (0, pad))


def make_tasks(
    graph: RoadGraph,
    detection: Detection,
    *,
    max_tasks: int,
    hops: int = 1,
    width: int | None = None,
    upstream: Upstream | None = None,
) -> Tasks:
    """Re-routing tasks: every shortage segment ``e`` paired with its surplus upstream segments.

    With ``hops=1`` (the paper) the sources are the direct predecessors ``p``
    of ``e`` with ``P_p > P_target``; with ``hops=k`` any segment at most ``k``
    arcs upstream (each listed once, at its smallest hop count).

    Args:
      graph: the road graph.
      detection: output of :func:`detect`.
      max_tasks: static task budget ``M`` (pad to a multiple of 64).
      hops: static upstream depth ``k >= 1``.
      width: static predecessor-table width (default: largest in-degree;
        required under ``jit`` with a traced graph).
      upstream: the table from :func:`upstream_table` for this graph and ``hops`` (then ``hops``
        and ``width`` are not used); without it the table is built in the kernel.

    Returns:
      :class:`Tasks` with ``M`` rows, largest shortage index first.
    """
    if upstream is None:
        if hops < 1:
            raise ValueError(f"hops must be >= 1, got {hops}")
        up, hop, ok = _upstream(graph, hops, max_degree(graph) if width is None else int(width))
        tie_order = None
    else:
        up, hop, ok, tie_order = upstream
    if tie_order is None:
        tie_order = _upstream_order(up, hop)
    n = detection.index.shape[0]
    e = jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32)[:, None], up.shape)
    ok = ok & detection.is_shortage[:, None] & (detection.demand[:, None] > 0) & detection.surplus[up]
    flat = lambda a: a.reshape(-1)  # noqa: E731
    e, up, hop, ok = flat(e), flat(up), flat(hop), flat(ok)
    # largest index first, ties by (hop, segment, donor): on Colorado Springs 0.31 ms with a cached order,
    # against 7.5 ms for the 4-key lexsort this replaced
    take, valid = _top_tasks(detection.index[e], ok, tie_order, max_tasks)

    def gather(a):
        return jnp.where(valid, a[take], 0).astype(jnp.int32)

    return Tasks(
        shortage=gather(e),
        source=gather(up),
        demand=gather(detection.demand[e]),
        hops=gather(hop),
        valid=valid,
        overflow=ok.sum() > max_tasks,
    )


def make_tasks_within(
    detection: Detection, reach: jnp.ndarray, weight: jnp.ndarray, distance_m: jnp.ndarray, *, max_tasks: int,
    order: jnp.ndarray | None = None,
) -> Tasks:
    """Re-routing tasks aimed at what the shortage segments feed, with donors by detour budget.

    Every shortage segment ``e`` is paired with every surplus segment ``p`` that can
    reach it (``reach[p, e]``: a shortest path within the detour budget, not only a
    predecessor). Tasks are kept in order of ``weight[e] * index[e]`` (largest first:
    approaches of RV-controlled junctions, by their traffic, before the rest), then the
    nearer donor, then ids.

    Args:
      detection: output of :func:`detect` / :func:`detect_horizon`.
      reach: ``(n, n) bool`` ``[p, e]``: ``p`` may donate to ``e`` (``p != e`` is enforced).
      weight: ``(n,) float32`` >= 0 per shortage segment (0: never a task target).
      distance_m: ``(n, n) float32`` ``[p, e]`` metres (ties between donors).
      max_tasks: static task budget ``M``.
      order: :func:`within_order` of ``distance_m`` ``(n * n,) int32``, built once per
        network; ``None``: built in every call (a sort of ``n^2`` entries). The tasks are
        the ``top_k`` over it either way.

    Returns:
      :class:`Tasks` with ``M`` rows; ``hops`` is 0 (a donor by distance, not by arcs).
    """
    n = detection.index.shape[0]
    e = jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32)[None, :], (n, n))
    p = jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32)[:, None], (n, n))
    ok = (reach & (p != e) & detection.surplus[:, None] & detection.is_shortage[None, :]
          & (detection.demand[None, :] > 0) & (weight[None, :] > 0))  # fmt: skip
    flat = lambda a: a.reshape(-1)  # noqa: E731
    e, p, ok = flat(e), flat(p), flat(ok)
    order = within_order(distance_m) if order is None else order
    take, valid = _top_tasks(weight[e] * detection.index[e], ok, order, max_tasks)

    def gather(a):
        return jnp.where(valid, a[take], 0).astype(jnp.int32)

    return Tasks(
        shortage=gather(e), source=gather(p), demand=gather(detection.demand[e]),
        hops=jnp.zeros(max_tasks, jnp.int32), valid=valid, overflow=ok.sum() > max_tasks,
    )  # fmt: skip


def feed_weight(approach: jnp.ndarray, n_e: jnp.ndarray, *, other: float = 0.1) -> jnp.ndarray:
    """``(n,) float32`` task weight: approaches of RV-controlled junctions by their traffic (``1 + N_e``), others ``other``.

    Args:
      approach: ``(n,) bool`` the segment ends at an RV-controlled junction (public map data).
      n_e: ``(n,) float32`` estimated vehicles on the segment.
      other: weight of a segment that feeds no controlled junction (0: never a target).
    """
    return jnp.where(approach, 1.0 + jnp.maximum(n_e, 0.0), other).astype(jnp.float32)


def tasks_per_rv(
    tasks: Tasks, rv_segment: jnp.ndarray, rv_valid: jnp.ndarray, *, max_per_rv: int
) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """Which tasks each RV receives: those whose source is the RV's segment.

    Args:
      tasks: the task list, ``M`` rows.
      rv_segment: ``(V,) int32`` segment of each RV (``-1``: internal lane,
        gets no task).
      rv_valid: ``(V,) bool`` real RVs.
      max_per_rv: static number of task slots per RV.

    Returns:
      ``(task, valid, overflow)``: ``(V, max_per_rv) int32`` row into
      ``tasks`` (0 where padded), ``(V, max_per_rv) bool``, and ``() bool``
      set when an RV had more tasks than slots (it keeps the first ones in
      task order, i.e. largest shortage index first).
    """
    m = tasks.source.shape[0]
    big = jnp.iinfo(jnp.int32).max
    key = jnp.where(tasks.valid, tasks.source, big)
    order = jnp.argsort(key, stable=True)
    sorted_key = key[order]
    seg = jnp.where(rv_valid & (rv_segment >= 0), rv_segment, big - 1).astype(jnp.int32)
    lo = jnp.searchsorted(sorted_key, seg, side="left")
    hi = jnp.searchsorted(sorted_key, seg, side="right")
    idx = lo[:, None] + jnp.arange(max_per_rv)[None, :]
    valid = (idx < hi[:, None]) & (rv_valid & (rv_segment >= 0))[:, None]
    task = jnp.where(valid, order[jnp.minimum(idx, m - 1)], 0).astype(jnp.int32)
    overflow = jnp.any((hi - lo > max_per_rv) & rv_valid & (rv_segment >= 0))
    return task, valid, overflow


class DeficitVisibility(NamedTuple):
    """How much of the true RV deficit an estimate sees: sums over every step and segment given.

    The deficit of a segment at a step is ``max(0, P_target * N - R)`` RVs (``N`` vehicles, ``R``
    of them RVs, ``R = round(P * N)``); its sum over all cells divided by :attr:`vehicle_steps` is
    the vehicle-weighted shortage index. Every field is a ``float32`` scalar (one per row under
    ``vmap``); shares are ratios of two fields, so runs pool exactly by adding their sums.

    Attributes:
      vehicle_steps: ``sum N`` over the cells the truth covers.
      deficit: ``sum max(0, P_target N - R)``, RV-steps missing.
      deficit_whole: the part on cells where at least one whole RV is missing (deficit >= 1).
      deficit_unobserved: the part on cells the estimate does not observe (``est_mask`` False).
      deficit_no_rv: the part on cells that hold no RV at all (nothing there could report).
      whole_cells: cells with deficit >= 1.
      whole_observed: of those, cells the estimate observes.
      whole_seen: of those, cells where the estimate too shows at least one whole RV missing.
    """

    vehicle_steps: jnp.ndarray
    deficit: jnp.ndarray
    deficit_whole: jnp.ndarray
    deficit_unobserved: jnp.ndarray
    deficit_no_rv: jnp.ndarray
    whole_cells: jnp.ndarray
    whole_observed: jnp.ndarray
    whole_seen: jnp.ndarray


def deficit_visibility(
    true_count: jnp.ndarray,
    true_rv_rate: jnp.ndarray,
    true_mask: jnp.ndarray,
    est_count: jnp.ndarray,
    est_rv_rate: jnp.ndarray,
    est_mask: jnp.ndarray,
    p_target: float | jnp.ndarray,
) -> DeficitVisibility:
    """Sums of the true deficit and of what an estimate shows of it (:class:`DeficitVisibility`).

    Args:
      true_count, true_rv_rate: ``(..., E) float`` vehicles and RV share per segment (any
        leading axes, e.g. ``(T, E)`` steps x segments), the ground truth.
      true_mask: ``(..., E) bool`` cells the truth covers (unmasked cells count nothing; NaN there
        is ignored).
      est_count, est_rv_rate, est_mask: the estimate on the same cells (e.g. the crowdsensed
        ``N_e``, ``P_e`` and their mask of a ``mtjax data collect`` dataset).
      p_target: target RV rate (traced).

    Pure and jittable; ``vmap`` over a leading run axis gives one row of sums per run.
    """
    m = jnp.asarray(true_mask, bool)
    n = jnp.where(m, jnp.asarray(true_count, jnp.float32), 0.0)
    r = jnp.round(jnp.where(m, jnp.asarray(true_rv_rate, jnp.float32), 0.0) * n)
    deficit = jnp.maximum(p_target * n - r, 0.0)
    whole = deficit >= 1.0 - DEMAND_TOLERANCE
    em = jnp.asarray(est_mask, bool)
    en = jnp.where(em, jnp.asarray(est_count, jnp.float32), 0.0)
    ep = jnp.where(em, jnp.asarray(est_rv_rate, jnp.float32), 0.0)
    est_whole = em & ((p_target - ep) * en >= 1.0 - DEMAND_TOLERANCE)
    f32 = lambda a: jnp.sum(a, dtype=jnp.float32)  # noqa: E731
    return DeficitVisibility(
        vehicle_steps=f32(n), deficit=f32(deficit), deficit_whole=f32(jnp.where(whole, deficit, 0.0)),
        deficit_unobserved=f32(jnp.where(em, 0.0, deficit)), deficit_no_rv=f32(jnp.where(r < 0.5, deficit, 0.0)),
        whole_cells=f32(whole), whole_observed=f32(whole & em), whole_seen=f32(whole & est_whole),
    )


def visibility_shares(sums: Mapping[str, float]) -> dict[str, float | None]:
    """Shares from :class:`DeficitVisibility` sums (host floats by field name; to pool runs, add their sums first).

    Returns ``index`` (the vehicle-weighted shortage index: deficit over vehicle-steps), ``whole_share``,
    ``unobserved_share`` and ``no_rv_share`` (parts of the deficit), ``whole_observed_share`` and
    ``whole_seen_share`` (of the cells missing a whole RV); ``None`` where there is nothing to divide.
    """
    def share(num: str, den: str) -> float | None:
        return float(sums[num]) / float(sums[den]) if float(sums[den]) > 0 else None

    return {"index": share("deficit", "vehicle_steps"), "whole_share": share("deficit_whole", "deficit"),
            "unobserved_share": share("deficit_unobserved", "deficit"), "no_rv_share": share("deficit_no_rv", "deficit"),
            "whole_observed_share": share("whole_observed", "whole_cells"),
            "whole_seen_share": share("whole_seen", "whole_cells")}  # fmt: skip
