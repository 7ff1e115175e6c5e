"""Shortest paths on the segment graph, route scores, and Algorithms 1 and 2.

Distance convention (used by every function here): the distance from segment
``s`` to segment ``t`` is the length of the segments *after* ``s`` up to and
including ``t``, i.e. from the end of ``s`` (the RV's next junction) to the
end of ``t``. The source's own length is not counted, the target's is, and
the distance from a segment to itself is 0. An arc ``u -> v`` therefore
weighs ``length[v]``.

Distances are computed exactly in integer millimetres (``int32``; SUMO writes
lengths to 0.01 m, so rounding to the millimetre loses nothing) by block
Gauss-Seidel sweeps (the "fast sweeping" idea): segments are visited in two
fixed orders, by hop count from two peripheral roots (:func:`sweep_order`,
topology only, so it can be cached per network), forwards and backwards, each
step *pulling* ``d[v] <- min(d[v], d[p] + w)`` for a block of segments over a
padded neighbour table (gathers and in-place block updates; the only
scatter is one permutation per order and schedule; no dense adjacency). Later
blocks see the values earlier blocks just wrote, so one sweep carries a
distance along a whole path that is monotone in the order: on a 60 x 60 street
grid two schedules of four sweeps converge and a third confirms, where the
former Jacobi Bellman-Ford needed about 120 full rounds (measured 3-5x faster
there, the same speed on Colorado Springs). Sweeps repeat until nothing
changes, so the result is the exact fixpoint whatever the order. Many sources
run at once, the batch on the trailing axis. Integer arithmetic keeps scores exact to
the millimetre where float32 would drift by centimetres over 10 km routes, and
makes ties exact. Paths must stay below about 500 km (``int32`` headroom).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mtjax.graph import RoadGraph, max_degree, padded_neighbours
from mtjax.ordering import argsort_nonneg

__all__ = [
    "UNREACHABLE_MM",
    "PathTree",
    "Assignment",
    "lengths_mm",
    "distances_mm",
    "distances",
    "distance_table",
    "sweep_order",
    "shortest_path_tree",
    "path_from_tree",
    "route_via",
    "routes_via",
    "score_tasks",
    "score_tasks_mm",
    "keep_best_task",
    "select_routes",
]

UNREACHABLE_MM = 2**30  # int32 sentinel for "no path", about 1,074 km


class PathTree(NamedTuple):
    """Shortest-path trees from (or, reversed, towards) a batch of roots.

    Attributes:
      dist: ``(n_roots, n_segments) float32`` metres, ``inf`` where unreachable.
      parent: ``(n_roots, n_segments) int32``. Forward tree: the segment before
        ``v`` on a shortest path from the root. Reverse tree: the segment after
        ``v`` on a shortest path towards the root (the next hop). ``-1`` at the
        root, where unreachable, and for padded roots.
    """

    dist: jnp.ndarray
    parent: jnp.ndarray


class Assignment(NamedTuple):
    """Result of Algorithm 2 on a ``(n_rvs, n_slots)`` response matrix.

    Attributes:
      selected: ``(n_rvs, n_slots) bool`` the responses sent 'change_route'.
      slot: ``(n_rvs,) int32`` selected column per RV, ``-1`` if none.
      shortage: ``(n_rvs,) int32`` shortage segment the RV is sent through,
        ``-1`` if none.
    """

    selected: jnp.ndarray
    slot: jnp.ndarray
    shortage: jnp.ndarray


def lengths_mm(graph: RoadGraph) -> jnp.ndarray:
    """``(n_segments,) int32`` segment lengths rounded to millimetres."""
    return jnp.round(graph.length.astype(jnp.float32) * 1000.0).astype(jnp.int32)


def _width(graph: RoadGraph, width: int | None, reverse: bool) -> int:
    """The neighbour-table width; one below a concrete graph's largest degree (it would drop arcs and
    give wrong distances) is a ValueError."""
    if width is None:
        return max_degree(graph, reverse=reverse)
    if not isinstance(graph.receivers, jax.core.Tracer) and int(width) < max_degree(graph, reverse=reverse):
        raise ValueError(f"width {int(width)} is below the graph's largest {'out' if reverse else 'in'}-degree "
                         f"{max_degree(graph, reverse=reverse)}: arcs would be dropped (leave width out)")
    return int(width)


def _relax_table(graph: RoadGraph, width: int, reverse: bool) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    # Pull form. Forward: d[v] <- d[p] + len[v] over predecessors p.
    # Reverse (distance *to* a root): d[u] <- d[v] + len[v] over successors v.
    table, mask, _ = padded_neighbours(graph, width=width, reverse=reverse)
    ln = lengths_mm(graph)
    w = ln[table] if reverse else jnp.broadcast_to(ln[:, None], table.shape)
    # Padded slots point at the segment itself with weight 0: a harmless no-op.
    return table, jnp.where(mask, w, 0), mask


def _hop_levels(nb: jnp.ndarray, root: jnp.ndarray) -> jnp.ndarray:
    """Undirected hop count from ``root`` over a self-padded ``(n, K)`` neighbour table; ``n`` if unreachable."""
    n = nb.shape[0]
    big = jnp.int32(n)
    lvl0 = jnp.full((n,), big, jnp.int32).at[root].set(0)

    def relax(lvl):
        # Padded slots point at the segment itself: lvl + 1 never wins there.
        return jnp.minimum(lvl, jnp.minimum(lvl.at[nb].get(mode="promise_in_bounds").min(axis=1) + 1, big))

    def body(carry):
        lvl, _ = carry
        new = relax(relax(lvl))  # two rounds per test: the test costs about one
        return new, jnp.any(new != lvl)

    lvl, _ = jax.lax.while_loop(lambda c: c[1], body, (lvl0, jnp.array(True)))
    return lvl


def sweep_order(graph: RoadGraph, *, width: int | None = None) -> jnp.ndarray:
    """Two segment orders for the Gauss-Seidel sweeps of :func:`distances_mm`.

    Each order sorts the segments by undirected hop count from a peripheral
    root: one root at the end of a (double-sweep) diameter, the other at the
    far end of the band half-way along it. On a street grid these are the two
    diagonal directions, so every shortest path is monotone in one of them and
    a forward plus a backward sweep in that order settles it. Depends only on
    the topology: compute it once per network and pass it as ``order=`` to
    skip its three breadth-first searches per call (about a third of a cold
    :func:`score_tasks` on a 14k-segment grid). Jittable.

    Args:
      graph: the road graph.
      width: static neighbour-table width covering in- and out-degrees
        (default: computed from a concrete graph).

    Returns:
      ``(2, n_segments) int32``, each row a permutation of the segments.
    """
    n = graph.n_segments
    if width is None:
        width = max(max_degree(graph), max_degree(graph, reverse=True))
    pred, _, _ = padded_neighbours(graph, width=width)
    succ, _, _ = padded_neighbours(graph, width=width, reverse=True)
    nb = jnp.concatenate([pred, succ], axis=1)
    a = _hop_levels(nb, jnp.int32(0))
    r1 = jnp.argmax(jnp.where(a < n, a, -1))
    l1 = _hop_levels(nb, r1)
    reach = l1 < n
    half = jnp.max(jnp.where(reach, l1, 0)) // 2
    band = reach & (jnp.abs(l1 - half) <= 1)
    r2 = jnp.argmax(jnp.where(band & (a < n), a, -1))
    l2 = _hop_levels(nb, r2)
    return jnp.stack([argsort_nonneg(l1), argsort_nonneg(l2)])  # = stable argsorts


# Eager callers reuse one compiled order per shape (inlined under an outer jit).
_sweep_order_jit = jax.jit(sweep_order, static_argnames=("width",))


def _chunk_for(n: int) -> int:
    """Segments relaxed together per Gauss-Seidel step (static, from the graph size).

    Measured with 64 sources: on Colorado Springs (611 segments) 16 is 3x
    faster than 64 (finer steps propagate further per sweep); on a 14k-segment
    grid 16 to 128 are within 15 %, 64 the best (fewer, larger steps).
    """
    return 16 if n <= 4096 else 64


def _early_exit_for(n: int) -> bool:
    """Whether the sweeps stop at the first sweep that lowers nothing (static, from the graph size).

    Measured with 64 sources (``benchmarks.kernels``' scoring inputs): on a 14k-segment grid it
    cuts the confirming schedule from 4 sweeps to 1-2 (scoring 104 -> 96 ms); on Colorado Springs
    (611 segments, cheap sweeps) the per-sweep comparisons cost more than they save (6.8 -> 8.0 ms).
    """
    return n > 4096


@functools.partial(jax.jit, static_argnames=("chunk", "early_exit"))
def _sweep_solve(
    table: jnp.ndarray, w: jnp.ndarray, d0: jnp.ndarray, order: jnp.ndarray, *, chunk: int | None = None,
    early_exit: bool | None = None,
) -> jnp.ndarray:
    """Relaxes ``d0`` of shape ``(n, S)`` int32 to the exact fixpoint by block Gauss-Seidel sweeps.

    For each order, ``d`` is permuted so that the order is contiguous, then
    relaxed chunk by chunk (``chunk`` segments pull from their neighbours
    at once; later chunks see the values earlier chunks just wrote), first
    forwards, then backwards. One such schedule settles every path that is
    monotone in one of the orders; schedules repeat until nothing changes, so
    the result is exact whatever the order (a bad order only costs time).
    With ``early_exit`` (static; default :func:`_early_exit_for`) the loop
    stops at the first sweep that lowers nothing: every segment then already
    satisfies its relaxation, which is the fixpoint, so the result is the same.
    Jitted at module level so eager callers reuse one compiled loop per shape.
    """
    n, width = table.shape
    s = d0.shape[1]
    k_ord = order.shape[0]
    chunk = _chunk_for(n) if chunk is None else int(chunk)
    early_exit = _early_exit_for(n) if early_exit is None else bool(early_exit)
    n_chunks = -(-n // chunk)
    n_pad = n_chunks * chunk
    inv = jnp.zeros_like(order).at[jnp.arange(k_ord)[:, None], order].set(jnp.arange(n, dtype=jnp.int32)[None])
    tabs, ws = [], []
    for k in range(k_ord):
        p = order[k]
        # Padded rows pull from the padded row n (always UNREACHABLE_MM) with weight 0.
        t = jnp.concatenate([inv[k][table[p]], jnp.full((n_pad - n, width), n, jnp.int32)])
        wk = jnp.concatenate([w[p], jnp.zeros((n_pad - n, width), w.dtype)])
        tabs.append(t.reshape(n_chunks, chunk, width))
        ws.append(wk.reshape(n_chunks, chunk, width))

    def sweep(dp, t, wk, backwards):
        def step(dp, i):
            pulled = dp.at[t[i]].get(mode="promise_in_bounds") + wk[i][:, :, None]  # (chunk, W, S)
            cur = jax.lax.dynamic_slice_in_dim(dp, i * chunk, chunk)
            # No change flag is carried here: it stops XLA updating dp in place.
            return jax.lax.dynamic_update_slice_in_dim(dp, jnp.minimum(cur, pulled.min(axis=1)), i * chunk, 0), None

        idx = jnp.arange(n_chunks - 1, -1, -1) if backwards else jnp.arange(n_chunks)
        return jax.lax.scan(step, dp, idx)[0]

    def pair_until_still(x, k):
        """Order ``k``'s forward then backward sweep, skipping the backward one if the forward lowered nothing;
        ``(x, both lowered something)``. Whole-array comparisons: a change flag inside the sweep's scan (as output
        or carry) stopped XLA updating dp in place and measured 12x slower."""
        y = sweep(x, tabs[k], ws[k], False)
        fwd = jnp.any(y != x)
        z = jax.lax.cond(fwd, lambda v: sweep(v, tabs[k], ws[k], True), lambda v: v, y)
        return z, fwd & jnp.any(z != y)

    def schedule(d):
        """Every order's sweeps; ``(d, moved)``. With ``early_exit`` the sweeps after the first one that lowered
        nothing are skipped and ``moved`` says whether every sweep lowered something (else it is unused)."""
        moved = jnp.array(True)
        for k in range(k_ord):
            p = order[k]
            dp = jnp.concatenate([d[p], jnp.full((n_pad - n, s), UNREACHABLE_MM, d.dtype)])
            if early_exit:
                dp, lowered = jax.lax.cond(moved, functools.partial(pair_until_still, k=k),
                                           lambda x: (x, jnp.array(False)), dp)
                moved = moved & lowered
            else:
                dp = sweep(sweep(dp, tabs[k], ws[k], False), tabs[k], ws[k], True)
            d = d.at[p].set(dp[:n], unique_indices=True)
        return d, moved

    def body(carry):
        d, _, it = carry
        new, moved = schedule(d)
        return new, moved if early_exit else jnp.any(new != d), it + 1

    # Each schedule includes a full Jacobi round, so n schedules always suffice.
    d, _, _ = jax.lax.while_loop(lambda c: c[1] & (c[2] < n), body, (d0, jnp.array(True), jnp.array(0, jnp.int32)))
    return d


def _solve(graph: RoadGraph, d0: jnp.ndarray, width: int, reverse: bool, order: jnp.ndarray | None):
    table, w, mask = _relax_table(graph, width, reverse)
    if order is None:
        order = _sweep_order_jit(graph, width=width)
    return _sweep_solve(table, w, d0, jnp.asarray(order, jnp.int32)), table, w, mask


def _init(n: int, sources: jnp.ndarray) -> jnp.ndarray:
    sources = jnp.asarray(sources, jnp.int32)
    s = sources.shape[0]
    col = jnp.where((sources >= 0) & (sources < n), sources, n)  # padded roots: dropped
    return jnp.full((n, s), UNREACHABLE_MM, jnp.int32).at[col, jnp.arange(s)].set(0, mode="drop")


def distances_mm(
    graph: RoadGraph,
    sources: jnp.ndarray,
    *,
    width: int | None = None,
    reverse: bool = False,
    order: jnp.ndarray | None = None,
) -> jnp.ndarray:
    """Exact shortest-path distances in integer millimetres.

    Args:
      graph: the road graph.
      sources: ``(S,) int32`` root segments; ``-1`` marks a padded root (its
        row is all ``UNREACHABLE_MM``).
      width: static neighbour-table width; defaults to the graph's largest
        in-degree (out-degree if ``reverse``), which needs a concrete graph.
        Pass it when calling under ``jit`` with a traced graph.
      reverse: distances *to* the roots instead of from them.
      order: optional cached :func:`sweep_order` ``(2, n_segments) int32``;
        computed in-kernel when ``None`` (any permutations give the same,
        exact result; good ones converge in fewer sweeps).

    Returns:
      ``(S, n_segments) int32`` millimetres; ``[i, v]`` is the distance from
      ``sources[i]`` to ``v`` (from ``v`` to ``sources[i]`` if ``reverse``),
      ``UNREACHABLE_MM`` where there is no path.
    """
    w_ = _width(graph, width, reverse)
    d = _solve(graph, _init(graph.n_segments, sources), w_, reverse, order)[0]
    return d.T


def distances(
    graph: RoadGraph,
    sources: jnp.ndarray,
    *,
    width: int | None = None,
    reverse: bool = False,
    order: jnp.ndarray | None = None,
) -> jnp.ndarray:
    """Shortest-path distances in metres from many source segments at once.

    The source's own length is not counted, the target's is; a segment's
    distance to itself is 0 (see the module docstring).

    Args:
      graph: the road graph.
      sources: ``(S,) int32`` source segments (``-1``: padded, row all inf).
      width: static neighbour-table width (see :func:`distances_mm`).
      reverse: distances *to* the sources instead (``[i, v]``: from ``v`` to
        ``sources[i]``).
      order: optional cached :func:`sweep_order`.

    Returns:
      ``(S, n_segments) float32`` metres, ``inf`` where unreachable.
    """
    d = distances_mm(graph, sources, width=width, reverse=reverse, order=order)
    return jnp.where(d >= UNREACHABLE_MM, jnp.inf, d.astype(jnp.float32) / 1000.0)


def distance_table(graph: RoadGraph, *, width: int | None = None, order: jnp.ndarray | None = None) -> jnp.ndarray:
    """All-pairs table ``(n, n) int32`` millimetres, ``[s, t]`` = from s to t.

    Worth caching per network when ``n`` is small (Colorado Springs: 611
    segments, 1.5 MB); at 14,000 segments it would take 0.8 GB, so use
    :func:`score_tasks` without a table there.
    """
    return distances_mm(graph, jnp.arange(graph.n_segments, dtype=jnp.int32), width=width, order=order)


def shortest_path_tree(
    graph: RoadGraph,
    sources: jnp.ndarray,
    *,
    width: int | None = None,
    reverse: bool = False,
    order: jnp.ndarray | None = None,
) -> PathTree:
    """Distances plus parent (or next-hop, if ``reverse``) pointers.

    Among equally short choices the neighbour with the lowest table column
    (lowest segment index) wins. Zero-length segments can make ties cyclic;
    :func:`path_from_tree` detects that.

    Args:
      graph: the road graph.
      sources: ``(S,) int32`` roots (``-1``: padded).
      width: static neighbour-table width (see :func:`distances_mm`).
      reverse: build trees towards the roots (next-hop pointers).
      order: optional cached :func:`sweep_order`.

    Returns:
      A :class:`PathTree` with ``(S, n_segments)`` arrays.
    """
    w_ = _width(graph, width, reverse)
    sources = jnp.asarray(sources, jnp.int32)
    d0 = _init(graph.n_segments, sources)
    d, table, w, mask = _solve(graph, d0, w_, reverse, order)  # (n, S)
    cand = d[table] + w[:, :, None]  # (n, W, S)
    not_root = jnp.ones_like(d0, bool).at[jnp.where(sources >= 0, sources, graph.n_segments), jnp.arange(d0.shape[1])].set(
        False, mode="drop"
    )
    hit = mask[:, :, None] & (cand == d[:, None, :]) & (d < UNREACHABLE_MM)[:, None, :] & not_root[:, None, :]
    first = jnp.argmax(hit, axis=1)  # (n, S)
    parent = jnp.where(hit.any(axis=1), jnp.take_along_axis(table, first, axis=1), -1)
    dist = jnp.where(d >= UNREACHABLE_MM, jnp.inf, d.astype(jnp.float32) / 1000.0)
    return PathTree(dist=dist.T, parent=parent.T.astype(jnp.int32))


def path_from_tree(parent: np.ndarray, root: int, other: int, *, reverse: bool = False) -> list[int] | None:
    """Host helper: the segment list of one path, ready for SUMO's ``setRoute``.

    Args:
      parent: ``(n_segments,)`` one row of ``PathTree.parent`` (the tree of
        ``root``).
      root: the tree's root segment.
      other: the other end (target of a forward tree, start of a reverse one).
      reverse: ``parent`` is a next-hop row of a reverse tree.

    Returns:
      Segment indices from start to end, both included (``[root]`` if
      ``other == root``), or ``None`` if ``other`` is unreachable.

    Raises:
      ValueError: if the pointers loop (zero-length cycles).
    """
    parent = np.asarray(parent)
    if other == root:
        return [int(root)]
    seq = [int(other)]
    for _ in range(parent.shape[0]):
        nxt = int(parent[seq[-1]])
        if nxt < 0:
            return None
        seq.append(nxt)
        if nxt == root:
            return seq if reverse else seq[::-1]
    raise ValueError("parent pointers form a cycle (zero-length segments?)")


def routes_via(
    graph: RoadGraph,
    current: np.ndarray,
    via: np.ndarray,
    destination: np.ndarray,
    *,
    width: int | None = None,
    order: jnp.ndarray | None = None,
) -> list[list[int] | None]:
    """Host helper: the new routes ``current[i] -> via[i] -> destination[i]`` of a whole round.

    One batched tree solve for all of them (roots: every ``current`` and ``via``, padded to a
    power of two, so a few shapes compile); the paths are then read off on the host. Not
    jittable (the output lengths depend on the data). Both legs are shortest paths under the
    module's distance convention, so a route's length after ``current`` equals
    ``Len(new_route)`` in :func:`score_tasks`.

    Args:
      graph: the road graph.
      current, via, destination: ``(R,)`` segment indices.
      width: static in-degree table width (default: the graph's).
      order: optional cached :func:`sweep_order`.

    Returns:
      ``R`` segment lists, each starting with ``current[i]`` and ending with
      ``destination[i]``, or ``None`` where a leg is unreachable.
    """
    current, via, destination = (np.asarray(a, np.int64).reshape(-1) for a in (current, via, destination))
    r = current.size
    if r == 0:
        return []
    roots = np.concatenate([current, via])
    size = max(8, 1 << int(roots.size - 1).bit_length())
    padded = np.full(size, -1, np.int32)
    padded[: roots.size] = roots
    tree = _tree_jit(graph, padded, width=_width(graph, width, False), order=order)
    parent = np.asarray(tree.parent)
    out: list[list[int] | None] = []
    for i in range(r):
        first = path_from_tree(parent[i], int(current[i]), int(via[i]))
        second = path_from_tree(parent[r + i], int(via[i]), int(destination[i]))
        out.append(None if first is None or second is None else first + second[1:])
    return out


def route_via(graph: RoadGraph, current: int, via: int, destination: int, *, width: int | None = None) -> list[int] | None:
    """Host helper: the new route ``current -> via -> destination`` as segment indices
    (:func:`routes_via` for one RV).

    Returns:
      The segment list starting with ``current`` and ending with
      ``destination``, or ``None`` if a leg is unreachable.
    """
    return routes_via(graph, [current], [via], [destination], width=width)[0]


_tree_jit = jax.jit(shortest_path_tree, static_argnames=("width", "reverse"))


def _unique_rows(x: jnp.ndarray, valid: jnp.ndarray, n: int, size: int) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Unique valid values of ``x`` padded to ``size`` with -1, and each entry's row."""
    keyed = jnp.where(valid, x, n)
    uniq = jnp.unique(keyed, size=size, fill_value=n)
    row = jnp.clip(jnp.searchsorted(uniq, keyed), 0, size - 1)
    return jnp.where(uniq >= n, -1, uniq).astype(jnp.int32), row


def score_tasks_mm(
    graph: RoadGraph,
    current: jnp.ndarray,
    shortage: jnp.ndarray,
    destination: jnp.ndarray,
    curr_len: jnp.ndarray | None = None,
    valid: jnp.ndarray | None = None,
    *,
    table: jnp.ndarray | None = None,
    width: int | None = None,
    max_sources: int | None = None,
    order: jnp.ndarray | None = None,
) -> jnp.ndarray:
    """:func:`score_tasks` in exact integer millimetres.

    Returns:
      ``(P,) int32`` millimetres, ``UNREACHABLE_MM`` where :func:`score_tasks`
      gives ``+inf``. Use it where scores beyond 16 km must stay exact to the
      millimetre (float32 metres have a 2 mm step there).
    """
    s = score_tasks(
        graph, current, shortage, destination, curr_len, valid, table=table, width=width, max_sources=max_sources, order=order, _mm=True
    )
    return s


def score_tasks(
    graph: RoadGraph,
    current: jnp.ndarray,
    shortage: jnp.ndarray,
    destination: jnp.ndarray,
    curr_len: jnp.ndarray | None = None,
    valid: jnp.ndarray | None = None,
    *,
    table: jnp.ndarray | None = None,
    width: int | None = None,
    max_sources: int | None = None,
    order: jnp.ndarray | None = None,
    _mm: bool = False,
) -> jnp.ndarray:
    """Route score of RV-task pairs, the paper's ``S = Dis + Len(new) - Len(curr)``.

    All three terms are measured from the end of the RV's current segment
    (its next junction), with the module's distance convention:

    * ``Dis = dist(current, shortage) - length[shortage]``: metres to the
      *start* of the shortage segment (0 if the RV is already on it);
    * ``Len(new_route) = dist(current, shortage) + dist(shortage, destination)``:
      the shortest route via the shortage segment, up to the end of the
      destination;
    * ``Len(curr_route) = curr_len``: the remaining length of the RV's current
      route measured the same way (from the end of its current segment to the
      end of its destination). The RV knows it; if ``None`` it is taken as
      ``dist(current, destination)``, i.e. the RV is assumed to be on a
      shortest route (costs one more batch of shortest paths without a table).

    Args:
      graph: the road graph.
      current: ``(P,) int32`` RV segment of each pair.
      shortage: ``(P,) int32`` requested shortage segment.
      destination: ``(P,) int32`` RV's destination segment.
      curr_len: ``(P,) float32`` metres, or ``None`` (see above).
      valid: ``(P,) bool`` pair mask; defaults to all valid.
      table: optional cached :func:`distance_table` ``(n, n) int32`` mm;
        then scoring is pure gathers.
      width: static neighbour-table width when ``table`` is ``None``; used
        for predecessor and successor tables, so it must cover the largest
        in- and out-degree (default: computed from a concrete graph).
      max_sources: static budget of distinct shortage (and, if needed,
        current) segments when ``table`` is ``None``; defaults to ``P``.
        Pairs whose segment does not fit get ``+inf``.
      order: optional cached :func:`sweep_order` (without a table); computed
        once per call, shared by all searches, when ``None``.

    Returns:
      ``(P,) float32`` score in metres; ``+inf`` where the pair is invalid,
      ``curr_len`` is not finite, or a leg is unreachable. Computed exactly in
      millimetres, then rounded once to float32 (step 1 mm below 16 km; see
      :func:`score_tasks_mm` for the exact integers).
    """
    n = graph.n_segments
    current = jnp.asarray(current, jnp.int32)
    shortage = jnp.asarray(shortage, jnp.int32)
    destination = jnp.asarray(destination, jnp.int32)
    p = current.shape[0]
    ok = jnp.ones((p,), bool) if valid is None else jnp.asarray(valid, bool)
    ok = ok & (current >= 0) & (current < n) & (shortage >= 0) & (shortage < n)
    ok = ok & (destination >= 0) & (destination < n)
    cur, sh, dst = (jnp.clip(a, 0, n - 1) for a in (current, shortage, destination))
    if table is not None:
        d_cs, d_sd, d_cd = table[cur, sh], table[sh, dst], table[cur, dst]
    else:
        size = p if max_sources is None else int(max_sources)
        if width is None:
            width = max(max_degree(graph), max_degree(graph, reverse=True))
        if order is None:
            order = _sweep_order_jit(graph, width=width)
        uniq, row = _unique_rows(sh, ok, n, size)
        fwd = distances_mm(graph, uniq, width=width, order=order)  # from each shortage segment
        rev = distances_mm(graph, uniq, width=width, reverse=True, order=order)  # to each shortage segment
        fits = uniq[row] == sh
        ok = ok & fits
        d_sd, d_cs = fwd[row, dst], rev[row, cur]
        if curr_len is None:
            uniq_c, row_c = _unique_rows(cur, ok, n, size)
            d_cd = distances_mm(graph, uniq_c, width=width, order=order)[row_c, dst]
            ok = ok & (uniq_c[row_c] == cur)
        else:
            d_cd = jnp.zeros((p,), jnp.int32)
    if curr_len is None:
        ok = ok & (d_cd < UNREACHABLE_MM)
        curr_mm = d_cd
    else:
        curr_len = jnp.asarray(curr_len, jnp.float32)
        ok = ok & jnp.isfinite(curr_len) & (jnp.abs(curr_len) < 1e6)
        safe = jnp.where(ok, curr_len, 0.0)
        # Whole metres and the (exact) fraction separately: curr * 1000 in
        # float32 would round to 2 mm beyond 16 km.
        whole = jnp.floor(safe)
        curr_mm = whole.astype(jnp.int32) * 1000 + jnp.round((safe - whole) * 1000.0).astype(jnp.int32)
    ok = ok & (d_cs < UNREACHABLE_MM) & (d_sd < UNREACHABLE_MM)
    d_cs, d_sd, curr_mm = (jnp.where(ok, a, 0) for a in (d_cs, d_sd, curr_mm))
    dis = jnp.where(cur == sh, 0, d_cs - lengths_mm(graph)[sh])
    score_mm = dis + (d_cs + d_sd - curr_mm)
    if _mm:
        return jnp.where(ok, score_mm, UNREACHABLE_MM)
    return jnp.where(ok, score_mm.astype(jnp.float32) / 1000.0, jnp.inf)


def keep_best_task(scores: jnp.ndarray, valid: jnp.ndarray | None = None) -> jnp.ndarray:
    """Algorithm 1: per RV keep only the minimum-score task, set the others to +inf.

    Follows the paper's ``smallest_score >= response.score`` test, so among
    equal minima the *last* task wins. Rows with no finite score stay +inf.

    Args:
      scores: ``(..., n_slots) float32`` metres, one row of task scores per RV.
      valid: optional mask of the same shape; invalid slots count as +inf.

    Returns:
      Same shape: at most one finite entry per row.
    """
    s = jnp.where(jnp.isnan(scores), jnp.inf, scores)
    if valid is not None:
        s = jnp.where(valid, s, jnp.inf)
    k = s.shape[-1]
    last = k - 1 - jnp.argmin(jnp.flip(s, axis=-1), axis=-1)
    keep = jnp.arange(k).reshape((1,) * last.ndim + (k,)) == last[..., None]
    return jnp.where(keep, s, jnp.inf)


def select_routes(scores: jnp.ndarray, shortage: jnp.ndarray, demand: jnp.ndarray) -> Assignment:
    """Algorithm 2: per shortage segment send the ``D_e`` lowest scores; each RV at most once.

    Algorithm 1 is applied first (it is idempotent), so every RV answers with
    at most one finite score and can be selected at most once. Equal scores
    for the same segment go to the lower ``(rv, slot)`` index first.
    Non-finite scores are never selected.

    Args:
      scores: ``(n_rvs, n_slots) float32`` metres (``+inf``: no response).
      shortage: ``(n_rvs, n_slots) int32`` shortage segment of each response.
      demand: ``(n_segments,) int32`` ``D_e`` per segment (from
        ``shortage.detect``); values ``<= 0`` select nobody.
        A response whose shortage segment is outside ``[0, n_segments)`` is
        never selected.

    Returns:
      An :class:`Assignment`.

    Raises:
      ValueError: ``scores`` and ``shortage`` of different shapes, or not 2-D.
    """
    if jnp.ndim(scores) != 2 or jnp.shape(scores) != jnp.shape(shortage):
        raise ValueError(f"scores {jnp.shape(scores)} and shortage {jnp.shape(shortage)} must both be (n_rvs, n_slots)")
    best = keep_best_task(scores)
    v, k = best.shape
    n = demand.shape[0]
    flat = best.reshape(-1)
    raw = shortage.reshape(-1).astype(jnp.int32)
    seg = jnp.clip(raw, 0, n - 1)
    finite = jnp.isfinite(flat) & (raw >= 0) & (raw < n)
    key_seg = jnp.where(finite, seg, n)  # non-finite responses sort last
    order = jnp.lexsort((jnp.arange(v * k), flat, key_seg))
    seg_sorted = key_seg[order]
    pos = jnp.arange(v * k)
    start = jnp.where(jnp.concatenate([jnp.array([True]), seg_sorted[1:] != seg_sorted[:-1]]), pos, 0)
    rank = pos - jax.lax.cummax(start)
    take = (seg_sorted < n) & (rank < demand[jnp.clip(seg_sorted, 0, n - 1)])
    selected = jnp.zeros((v * k,), bool).at[order].set(take).reshape(v, k)
    any_sel = selected.any(axis=1)
    slot = jnp.where(any_sel, jnp.argmax(selected, axis=1), -1).astype(jnp.int32)
    chosen = jnp.take_along_axis(shortage.astype(jnp.int32), jnp.maximum(slot, 0)[:, None], axis=1)[:, 0]
    return Assignment(selected=selected, slot=slot, shortage=jnp.where(any_sel, chosen, -1))
