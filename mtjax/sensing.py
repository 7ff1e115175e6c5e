"""Privacy-protecting crowdsensing: local RV rates ``P_v`` and segment estimates.

Every RV counts the vehicles within ``radius`` (30 m in the paper) and the
RVs among them, and reports only the share ``P_v``. **The RV counts itself**
(it is a vehicle at distance 0 and an RV): then ``P_v >= 1/count > 0``, so
``N_e = |RV_e| / P_e`` is always defined where an RV is present, and when all
vehicles of a segment see each other ``N_e`` recovers the true vehicle count
exactly (``|RV_e| / (|RV_e| / N) = N``); excluding itself would bias ``P_v``
down and give ``P_v = 0`` (division by zero) for an RV alone among HVs.

Neighbour search is a sort-and-window cell list, never ``O(V^2)`` memory:
vehicles are sorted by the key of their ``radius``-sized grid cell
(``column * stride + row``), so the three cells ``(c-1..c+1, r-1..r+1)`` of one
grid column are one contiguous run of the sorted array, found by
``searchsorted``. Each vehicle checks at most ``window`` candidates per column,
3 columns, so work and memory are ``O(V * 3 * window)``.

Most column runs are short, so the search runs in tiers (``_per_row``): every
vehicle first checks 16 candidates per column, those with longer runs 32, and
those past that ``window``; the result is bit for bit that of one pass with
``window`` (about 1.6x faster on Colorado Springs' evening traffic).

Overflow policy: if a column run holds more than ``window`` vehicles, only
the first ``window`` (in cell order) are checked, counts become lower bounds,
and ``LocalRates.overflow`` is set; raise ``window`` (static) in that case.
The default 64 covers three 30 m cells (90 m) of a jammed 2+2-lane road
(about 48 vehicles); use 128 for wider jammed roads (about 2x the cost).

Vehicles on internal junction lanes have ``segment == -1``: they are observed
as neighbours (and may report ``P_v``) but contribute to no segment.
"""

from __future__ import annotations

from typing import Callable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mtjax.graph import RoadGraph
from mtjax.ordering import argsort_nonneg, true_first

__all__ = ["Vehicles", "LocalRates", "SegmentRates", "SegmentViews", "local_rates", "segment_views", "segment_rates", "crowdsense"]


class Vehicles(NamedTuple):
    """Padded vehicle snapshot.

    Attributes:
      x: ``(V,) float32`` metres.
      y: ``(V,) float32`` metres.
      segment: ``(V,) int32`` segment index, ``-1`` on internal junction lanes.
      is_rv: ``(V,) bool`` robot vehicle.
      valid: ``(V,) bool`` real vehicle (``False`` for padding).
    """

    x: jnp.ndarray
    y: jnp.ndarray
    segment: jnp.ndarray
    is_rv: jnp.ndarray
    valid: jnp.ndarray

    @classmethod
    def pad(
        cls,
        x: Sequence[float] | np.ndarray,
        y: Sequence[float] | np.ndarray,
        segment: Sequence[int] | np.ndarray,
        is_rv: Sequence[bool] | np.ndarray,
        *,
        size: int | None = None,
        multiple: int = 64,
    ) -> "Vehicles":
        """Host helper: pads host arrays to ``size`` (default: next multiple of ``multiple``).

        The fields are host numpy arrays: a jitted kernel takes them as they are (copying
        them in with its call, cheaper than one device transfer per field). Not jittable
        (the padded size depends on the data). Raises ``ValueError`` if ``size`` is
        smaller than the number of vehicles.
        """
        x = np.asarray(x, np.float32).reshape(-1)
        v = x.shape[0]
        size = max(multiple, -(-v // multiple) * multiple) if size is None else int(size)
        if size < v:
            raise ValueError(f"size={size} is below the number of vehicles {v}")

        def fill(a, dtype, value):
            out = np.full(size, value, dtype)
            out[:v] = np.asarray(a, dtype).reshape(-1)
            return out

        return cls(
            x=fill(x, np.float32, 0.0),
            y=fill(y, np.float32, 0.0),
            segment=fill(segment, np.int32, -1),
            is_rv=fill(is_rv, bool, False),
            valid=fill(np.ones(v, bool), bool, False),
        )


class LocalRates(NamedTuple):
    """What each vehicle sees within the radius (itself included).

    Attributes:
      count: ``(V,) int32`` vehicles within the radius, itself included
        (0 for padding).
      rv_count: ``(V,) int32`` RVs among them.
      p_v: ``(V,) float32`` ``rv_count / count`` for reporting RVs, else 0.
      reports: ``(V,) bool`` valid RVs (those that send ``P_v``).
      overflow: ``() bool`` some window was full; counts are lower bounds.
    """

    count: jnp.ndarray
    rv_count: jnp.ndarray
    p_v: jnp.ndarray
    reports: jnp.ndarray
    overflow: jnp.ndarray


class SegmentRates(NamedTuple):
    """Coordinator's per-segment estimates.

    Attributes:
      p_e: ``(n_segments,) float32`` mean ``P_v`` over RVs on the segment;
        0 where ``observed`` is False.
      n_rv: ``(n_segments,) int32`` ``|RV_e|``.
      n_e: ``(n_segments,) float32`` estimated vehicles ``|RV_e| / P_e``;
        0 where not observed.
      observed: ``(n_segments,) bool`` at least one RV reported on it.
    """

    p_e: jnp.ndarray
    n_rv: jnp.ndarray
    n_e: jnp.ndarray
    observed: jnp.ndarray


class _Cells(NamedTuple):
    """Vehicles in cell order: ``order`` ``(V,)`` the permutation; ``x``, ``y`` metres from the grid origin
    and ``valid``, ``(V,)`` in cell order; ``lo``, ``hi``: ``(V, 3)`` each vehicle's candidate run
    ``[lo, hi)`` of the sorted array in its own grid column and the two beside it."""

    order: jnp.ndarray
    x: jnp.ndarray
    y: jnp.ndarray
    valid: jnp.ndarray
    lo: jnp.ndarray
    hi: jnp.ndarray


def _cells(vehicles: Vehicles, radius: jnp.ndarray) -> _Cells:
    """Sorts the vehicles by ``radius``-sized grid cell and finds each one's three column runs."""
    x = jnp.asarray(vehicles.x, jnp.float32)
    y = jnp.asarray(vehicles.y, jnp.float32)
    valid = jnp.asarray(vehicles.valid, bool)
    big = jnp.float32(np.inf)
    x0 = jnp.min(jnp.where(valid, x, big))
    y0 = jnp.min(jnp.where(valid, y, big))
    x0, y0 = jnp.where(jnp.isfinite(x0), x0, 0.0), jnp.where(jnp.isfinite(y0), y0, 0.0)
    xr = jnp.where(valid, x - x0, 0.0)
    yr = jnp.where(valid, y - y0, 0.0)
    # +1 so that column/row - 1 is never negative.
    cx = jnp.floor(xr / radius).astype(jnp.int32) + 1
    cy = jnp.floor(yr / radius).astype(jnp.int32) + 1
    stride = jnp.max(jnp.where(valid, cy, 0)) + 2
    key = jnp.where(valid, cx * stride + cy, jnp.iinfo(jnp.int32).max)
    # the padded rows last, as with the key above: one packed int32 sort (the same order as a stable argsort)
    order = argsort_nonneg(jnp.where(valid, key, jnp.max(jnp.where(valid, key, 0)) + 1))
    sorted_key = key[order]
    cxs, cys = cx[order], cy[order]
    los, his = [], []
    for dx in (-1, 0, 1):
        col = (cxs + dx) * stride
        los.append(jnp.searchsorted(sorted_key, col + cys - 1, side="left").astype(jnp.int32))
        his.append(jnp.searchsorted(sorted_key, col + cys + 1, side="right").astype(jnp.int32))
    return _Cells(order, xr[order], yr[order], valid[order], jnp.stack(los, 1), jnp.stack(his, 1))


def _candidates(cells: _Cells, rows: jnp.ndarray, radius: jnp.ndarray, window: int) -> tuple[jnp.ndarray, jnp.ndarray]:
    """For query ``rows`` ``(Q,)`` (positions in cell order): ``(Q, 3*window)`` candidate positions and
    whether each is a valid vehicle within ``radius`` of the (valid) query. Queries and candidates
    both run in cell order: neighbouring queries read overlapping, contiguous ranges."""
    v = cells.x.shape[0]
    offsets = jnp.arange(window, dtype=jnp.int32)
    qx, qy, qv = cells.x[rows], cells.y[rows], cells.valid[rows]
    r2 = radius * radius
    cands, nears = [], []
    for c in range(3):
        idx = cells.lo[rows, c][:, None] + offsets[None, :]  # (Q, window)
        j = jnp.minimum(idx, v - 1)
        d2 = jnp.square(cells.x[j] - qx[:, None]) + jnp.square(cells.y[j] - qy[:, None])
        cands.append(j)
        nears.append((idx < cells.hi[rows, c][:, None]) & cells.valid[j] & (d2 <= r2) & qv[:, None])
    return jnp.concatenate(cands, axis=1), jnp.concatenate(nears, axis=1)


TIER_WINDOWS = (16, 32)  # candidates per column checked first; longer runs get the next tier, then ``window``


def _per_row(cells: _Cells, radius: jnp.ndarray, window: int, rows_fn: Callable):
    """``rows_fn(rows, cand, near) -> pytree of (Q, ...)`` for every vehicle (cell order), exactly as with
    ``window`` candidates per column, at a fraction of its cost in ordinary traffic.

    Most vehicles' column runs are short, so every vehicle is checked with 16 candidates per column
    first, which is exact where its runs are no longer; the vehicles with longer runs are checked
    again with 32 (up to ``V // 4`` of them), those past 32 with ``window`` (up to ``V // 16``), and
    scattered back. If a tier holds more vehicles than that, everything runs with ``window``. So the
    result is the same as one pass with ``window``, whatever the traffic (tested bit for bit).
    """
    v = cells.x.shape[0]
    every = jnp.arange(v, dtype=jnp.int32)

    def full(w: int):
        return rows_fn(every, *_candidates(cells, every, radius, w))

    windows = [w for w in TIER_WINDOWS if w < window] + [window]
    if len(windows) == 1:
        return full(window)
    run = jnp.where(cells.valid, jnp.max(cells.hi - cells.lo, axis=1), 0)
    spills = [min(v, max(64, v // 4 ** (i + 1))) for i in range(len(windows) - 1)]
    needs = [run > w for w in windows[:-1]]

    def tiered():
        out = full(windows[0])
        for need, w, spill in zip(needs, windows[1:], spills):
            rows = true_first(need)[:spill]  # the longer runs first
            again = rows_fn(rows, *_candidates(cells, rows, radius, w))
            keep = need[rows]
            out = jax.tree_util.tree_map(
                lambda a, b: a.at[rows].set(jnp.where(keep.reshape((-1,) + (1,) * (b.ndim - 1)), b, a[rows])), out, again
            )
        return out

    fits = jnp.all(jnp.stack([need.sum() <= spill for need, spill in zip(needs, spills)]))
    return jax.lax.cond(fits, tiered, lambda: full(window))


def _overflow(cells: _Cells, window: int) -> jnp.ndarray:
    return jnp.any(cells.valid[:, None] & (cells.hi - cells.lo > window))


def local_rates(vehicles: Vehicles, radius: float | jnp.ndarray = 30.0, *, window: int = 64) -> LocalRates:
    """Counts neighbours within ``radius`` for every vehicle with a cell list.

    Args:
      vehicles: padded snapshot, ``V`` slots.
      radius: sensing radius in metres (traced; > 0). A neighbour at exactly
        ``radius`` counts.
      window: static candidates checked per grid column (see module
        docstring for the overflow policy).

    Returns:
      :class:`LocalRates`. The grid key needs ``(extent / radius)^2 < 2^31``
      (a 1,000 km square at 30 m).
    """
    valid = jnp.asarray(vehicles.valid, bool)
    is_rv = jnp.asarray(vehicles.is_rv, bool) & valid
    v = valid.shape[0]
    r = jnp.asarray(radius, jnp.float32)
    cells = _cells(vehicles, r)
    rv_o = is_rv[cells.order]

    def counts(rows, cand, near):
        return near.sum(axis=1, dtype=jnp.int32), (near & rv_o[cand]).sum(axis=1, dtype=jnp.int32)

    count_s, rv_count_s = _per_row(cells, r, window, counts)
    overflow = _overflow(cells, window)
    order = cells.order
    count = jnp.zeros((v,), jnp.int32).at[order].set(count_s)
    rv_count = jnp.zeros((v,), jnp.int32).at[order].set(rv_count_s)
    p_v = jnp.where(is_rv, rv_count.astype(jnp.float32) / jnp.maximum(count, 1).astype(jnp.float32), 0.0)
    return LocalRates(count=count, rv_count=rv_count, p_v=p_v, reports=is_rv, overflow=overflow)


class SegmentViews(NamedTuple):
    """What each vehicle sees within the radius, broken down by segment (``K`` slots).

    Slot 0 is always the vehicle's own segment (if it is on one); the others
    are the further segments its neighbours are on, in ascending index.

    Attributes:
      segment: ``(V, K) int32`` segment index (0 where not valid).
      count: ``(V, K) int32`` vehicles seen on that segment (itself included on its own).
      rv_count: ``(V, K) int32`` RVs among them.
      valid: ``(V, K) bool``.
      overflow: ``() bool`` a window was full or a vehicle saw more than ``K`` segments.
    """

    segment: jnp.ndarray
    count: jnp.ndarray
    rv_count: jnp.ndarray
    valid: jnp.ndarray
    overflow: jnp.ndarray


def segment_views(
    vehicles: Vehicles, radius: float | jnp.ndarray = 30.0, *, window: int = 64, max_segments: int = 4
) -> SegmentViews:
    """Per-vehicle, per-segment neighbour counts within ``radius`` (an extension beyond the paper).

    An RV near a junction sees vehicles on the neighbouring segments too; a
    segment holding only HVs sends no report of its own, and this is how it
    can still be observed. Vehicles on internal lanes (``segment == -1``) are
    not attributed to any segment.

    Args:
      vehicles: padded snapshot, ``V`` slots.
      radius: metres (traced).
      window: static candidates per grid column.
      max_segments: static ``K`` segments kept per vehicle.

    Returns:
      :class:`SegmentViews` in the original vehicle order.
    """
    valid = jnp.asarray(vehicles.valid, bool)
    is_rv = jnp.asarray(vehicles.is_rv, bool) & valid
    seg = jnp.asarray(vehicles.segment, jnp.int32)
    r = jnp.asarray(radius, jnp.float32)
    cells = _cells(vehicles, r)
    order = cells.order
    seg_o = seg[order]
    rv_o = is_rv[order]
    big = jnp.iinfo(jnp.int32).max

    def views(rows, cand, near):
        own = seg_o[rows][:, None]
        cs = seg_o[cand]
        ok = near & (cs >= 0)
        rv_c = rv_o[cand] & ok
        # K small: extract the segments one at a time (min over the row) instead of sorting rows.
        on_own = ok & (cs == own)
        segs = [jnp.where(own[:, 0] >= 0, own[:, 0], 0)]
        counts = [on_own.sum(axis=1, dtype=jnp.int32)]
        rvcs = [(rv_c & on_own).sum(axis=1, dtype=jnp.int32)]
        others = jnp.where(ok & (cs != own), cs, big)
        prev = jnp.full(rows.shape, -1, jnp.int32)
        for _ in range(max_segments - 1):
            nxt = jnp.min(jnp.where(others > prev[:, None], others, big), axis=1)
            hit = others == nxt[:, None]
            segs.append(jnp.where(nxt < big, nxt, 0))
            counts.append(jnp.where(nxt < big, hit.sum(axis=1, dtype=jnp.int32), 0))
            rvcs.append(jnp.where(nxt < big, (hit & rv_c).sum(axis=1, dtype=jnp.int32), 0))
            prev = jnp.where(nxt < big, nxt, big)
        more = jnp.any((others > prev[:, None]) & (others < big), axis=1)
        return jnp.stack(segs, axis=1), jnp.stack(counts, axis=1), jnp.stack(rvcs, axis=1), more

    seg_k, count_s, rvc_s, more = _per_row(cells, r, window, views)
    overflow = _overflow(cells, window) | jnp.any(more)
    valid_k = count_s > 0
    inv = lambda a: jnp.zeros_like(a).at[order].set(a)  # noqa: E731
    return SegmentViews(inv(seg_k), inv(count_s), inv(rvc_s), inv(valid_k), overflow)


def segment_rates(graph: RoadGraph, vehicles: Vehicles, local: LocalRates) -> SegmentRates:
    """Aggregates ``P_v`` into ``P_e``, ``|RV_e|`` and ``N_e`` per segment.

    Args:
      graph: the road graph (only its static segment count is used).
      vehicles: the snapshot ``local`` was computed on.
      local: output of :func:`local_rates`.

    Returns:
      :class:`SegmentRates`; segments without a reporting RV have
      ``observed=False`` and zeros (never NaN).
    """
    n = graph.n_segments
    seg = jnp.asarray(vehicles.segment, jnp.int32)
    rep = local.reports & (seg >= 0) & (seg < n)
    idx = jnp.where(rep, seg, n)  # extra bucket for non-contributing vehicles
    total = jax.ops.segment_sum(jnp.where(rep, local.p_v, 0.0), idx, num_segments=n + 1)[:n]
    n_rv = jax.ops.segment_sum(rep.astype(jnp.int32), idx, num_segments=n + 1)[:n]
    observed = n_rv > 0
    p_e = jnp.where(observed, total / jnp.maximum(n_rv, 1).astype(jnp.float32), 0.0)
    safe_p = jnp.where(observed & (p_e > 0), p_e, 1.0)
    n_e = jnp.where(observed, n_rv.astype(jnp.float32) / safe_p, 0.0)
    return SegmentRates(p_e=p_e, n_rv=n_rv, n_e=n_e, observed=observed)


def crowdsense(
    graph: RoadGraph, vehicles: Vehicles, radius: float | jnp.ndarray = 30.0, *, window: int = 64
) -> tuple[LocalRates, SegmentRates]:
    """:func:`local_rates` then :func:`segment_rates`: one crowdsensing round.

    Args:
      graph: the road graph.
      vehicles: padded snapshot.
      radius: metres (traced).
      window: static candidates per grid column.

    Returns:
      ``(LocalRates, SegmentRates)``.
    """
    local = local_rates(vehicles, radius, window=window)
    return local, segment_rates(graph, vehicles, local)
