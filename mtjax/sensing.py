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

Overflow policy: if a column run holds more than ``window`` vehicles, only
the first ``window`` (in cell order) are checked, counts become lower bounds,
and ``LocalRates.overflow`` is set; raise ``window`` (static) in that case.
The default 64 covers three 30 m cells (90 m) of a jammed 2+2-lane road
(about 48 vehicles); use 128 for wider jammed roads (about 2x the cost).

Vehicles on internal junction lanes have ``segment == -1``: they are observed
as neighbours (and may report ``P_v``) but contribute to no segment.
"""

from __future__ import annotations

from typing import NamedTuple, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mtjax.graph import RoadGraph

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


def _neighbours(vehicles: Vehicles, radius: float | jnp.ndarray, window: int):
    """Cell-list candidates: for each vehicle in cell order, its 3 x ``window`` candidates.

    Returns ``(order, cand, near, overflow)``: ``order`` ``(V,)`` the cell-order
    permutation; ``cand`` ``(V, 3*window) int32`` candidate positions in cell
    order; ``near`` ``(V, 3*window) bool`` candidate is a valid vehicle within
    ``radius`` of the (valid) query; ``overflow`` ``() bool``.
    """
    x = jnp.asarray(vehicles.x, jnp.float32)
    y = jnp.asarray(vehicles.y, jnp.float32)
    valid = jnp.asarray(vehicles.valid, bool)
    v = x.shape[0]
    r = jnp.asarray(radius, jnp.float32)
    big = jnp.float32(np.inf)
    x0 = jnp.min(jnp.where(valid, x, big))
    y0 = jnp.min(jnp.where(valid, y, big))
    x0, y0 = jnp.where(jnp.isfinite(x0), x0, 0.0), jnp.where(jnp.isfinite(y0), y0, 0.0)
    xr = jnp.where(valid, x - x0, 0.0)
    yr = jnp.where(valid, y - y0, 0.0)
    # +1 so that column/row - 1 is never negative.
    cx = jnp.floor(xr / r).astype(jnp.int32) + 1
    cy = jnp.floor(yr / r).astype(jnp.int32) + 1
    stride = jnp.max(jnp.where(valid, cy, 0)) + 2
    key = jnp.where(valid, cx * stride + cy, jnp.iinfo(jnp.int32).max)
    order = jnp.argsort(key)
    sorted_key = key[order]
    # Queries and candidates both run in cell order: neighbouring queries read
    # overlapping, contiguous candidate ranges (cache friendly, one gather level).
    xs, ys, vs = xr[order], yr[order], valid[order]
    cxs, cys = cx[order], cy[order]
    offsets = jnp.arange(window, dtype=jnp.int32)
    r2 = r * r
    cands, nears = [], []
    overflow = jnp.array(False)
    for dx in (-1, 0, 1):
        col = (cxs + dx) * stride
        lo = jnp.searchsorted(sorted_key, col + cys - 1, side="left").astype(jnp.int32)
        hi = jnp.searchsorted(sorted_key, col + cys + 1, side="right").astype(jnp.int32)
        idx = lo[:, None] + offsets[None, :]  # (V, window)
        j = jnp.minimum(idx, v - 1)
        d2 = jnp.square(xs[j] - xs[:, None]) + jnp.square(ys[j] - ys[:, None])
        cands.append(j)
        nears.append((idx < hi[:, None]) & vs[j] & (d2 <= r2) & vs[:, None])
        overflow = overflow | jnp.any(vs & (hi - lo > window))
    return order, jnp.concatenate(cands, axis=1), jnp.concatenate(nears, axis=1), overflow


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
    order, cand, near, overflow = _neighbours(vehicles, radius, window)
    count_s = near.sum(axis=1, dtype=jnp.int32)
    rv_count_s = (near & is_rv[order][cand]).sum(axis=1, dtype=jnp.int32)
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
    order, cand, near, overflow = _neighbours(vehicles, radius, window)
    seg_o = seg[order]
    big = jnp.iinfo(jnp.int32).max
    own = seg_o[:, None]
    cs = seg_o[cand]
    ok = near & (cs >= 0)
    rv_c = is_rv[order][cand] & ok
    # K small: extract the segments one at a time (min over the row) instead of sorting rows.
    on_own = ok & (cs == own)
    segs = [jnp.where(seg_o >= 0, seg_o, 0)]
    counts = [on_own.sum(axis=1, dtype=jnp.int32)]
    rvcs = [(rv_c & on_own).sum(axis=1, dtype=jnp.int32)]
    others = jnp.where(ok & (cs != own), cs, big)
    prev = jnp.full(seg_o.shape, -1, jnp.int32)
    for _ in range(max_segments - 1):
        nxt = jnp.min(jnp.where(others > prev[:, None], others, big), axis=1)
        hit = others == nxt[:, None]
        segs.append(jnp.where(nxt < big, nxt, 0))
        counts.append(jnp.where(nxt < big, hit.sum(axis=1, dtype=jnp.int32), 0))
        rvcs.append(jnp.where(nxt < big, (hit & rv_c).sum(axis=1, dtype=jnp.int32), 0))
        prev = jnp.where(nxt < big, nxt, big)
    overflow = overflow | jnp.any((others > prev[:, None]) & (others < big))
    seg_k, count_s, rvc_s = (jnp.stack(a, axis=1) for a in (segs, counts, rvcs))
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
