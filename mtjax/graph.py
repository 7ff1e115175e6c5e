"""The road-segment graph pytree shared by every kernel.

Nodes are road segments (SUMO edges open to passenger cars); arcs are the
lane connections between segments (``senders[k] -> receivers[k]``: a vehicle
on segment ``senders[k]`` may continue onto ``receivers[k]``). Like jraph's
``GraphsTuple`` it only holds arrays, so it passes through ``jit`` and ``vmap``;
the number of segments is static (taken from ``length.shape``), never traced.
"""

from __future__ import annotations

from typing import Hashable, NamedTuple, Sequence

import jax
import jax.numpy as jnp
import networkx as nx
import numpy as np

from mtjax.ordering import lexsort_nonneg

__all__ = ["RoadGraph", "predecessor_table", "padded_neighbours", "max_degree", "junction_neighbourhood"]


class RoadGraph(NamedTuple):
    """Directed segment graph.

    Attributes:
      senders: ``(n_arcs,) int32`` upstream segment index of each arc.
      receivers: ``(n_arcs,) int32`` downstream segment index of each arc.
      length: ``(n_segments,) float32`` segment length, metres.
      speed: ``(n_segments,) float32`` speed limit, m/s.
      lanes: ``(n_segments,) int32`` number of lanes usable by passenger cars.
      is_border: ``(n_segments,) bool`` segment starts or ends at the network
        border (a spawn or sink segment).
    """

    senders: jnp.ndarray
    receivers: jnp.ndarray
    length: jnp.ndarray
    speed: jnp.ndarray
    lanes: jnp.ndarray
    is_border: jnp.ndarray

    @property
    def n_segments(self) -> int:
        """Static number of segments (from the array shape, not the data)."""
        return int(self.length.shape[-1])

    @property
    def n_arcs(self) -> int:
        """Static number of arcs."""
        return int(self.senders.shape[-1])

    @classmethod
    def from_arrays(
        cls,
        senders: Sequence[int] | np.ndarray,
        receivers: Sequence[int] | np.ndarray,
        length: Sequence[float] | np.ndarray,
        speed: Sequence[float] | np.ndarray | None = None,
        lanes: Sequence[int] | np.ndarray | None = None,
        is_border: Sequence[bool] | np.ndarray | None = None,
    ) -> "RoadGraph":
        """Builds a graph from host arrays, checking indices and casting dtypes.

        Args:
          senders, receivers: ``(n_arcs,)`` integer segment indices.
          length: ``(n_segments,)`` metres, finite and >= 0.
          speed: ``(n_segments,)`` m/s; defaults to 13.89 (50 km/h).
          lanes: ``(n_segments,)``; defaults to 1.
          is_border: ``(n_segments,)``; defaults to segments with no
            predecessor or no successor.

        Raises:
          ValueError: on mismatched shapes, out-of-range indices or bad lengths.
        """
        s = np.asarray(senders, dtype=np.int64).reshape(-1)
        r = np.asarray(receivers, dtype=np.int64).reshape(-1)
        ln = np.asarray(length, dtype=np.float64).reshape(-1)
        n = ln.shape[0]
        if s.shape != r.shape:
            raise ValueError(f"senders {s.shape} and receivers {r.shape} differ in shape")
        if s.size and (s.min() < 0 or r.min() < 0 or s.max() >= n or r.max() >= n):
            raise ValueError(f"arc endpoint outside 0..{n - 1}")
        if not np.all(np.isfinite(ln)) or np.any(ln < 0):
            raise ValueError("segment lengths must be finite and >= 0")
        sp = np.full(n, 13.89) if speed is None else np.asarray(speed, dtype=np.float64)
        la = np.ones(n, dtype=np.int64) if lanes is None else np.asarray(lanes, dtype=np.int64)
        if is_border is None:
            has_in = np.zeros(n, bool)
            has_out = np.zeros(n, bool)
            has_in[r] = True
            has_out[s] = True
            border = ~(has_in & has_out)
        else:
            border = np.asarray(is_border, dtype=bool)
        for name, arr in (("speed", sp), ("lanes", la), ("is_border", border)):
            if arr.shape != (n,):
                raise ValueError(f"{name} has shape {arr.shape}, expected ({n},)")
        return cls(
            senders=jnp.asarray(s, dtype=jnp.int32),
            receivers=jnp.asarray(r, dtype=jnp.int32),
            length=jnp.asarray(ln, dtype=jnp.float32),
            speed=jnp.asarray(sp, dtype=jnp.float32),
            lanes=jnp.asarray(la, dtype=jnp.int32),
            is_border=jnp.asarray(border),
        )

    @classmethod
    def from_networkx(
        cls,
        g: nx.DiGraph,
        *,
        length: str = "length",
        speed: str = "speed",
        lanes: str = "lanes",
        nodelist: Sequence[Hashable] | None = None,
    ) -> "RoadGraph":
        """Builds a graph from a networkx DiGraph whose nodes are road segments.

        Args:
          g: directed graph; an edge ``u -> v`` means traffic may go from
            segment ``u`` onto segment ``v``.
          length: node attribute holding the segment length in metres
            (required on every node).
          speed: node attribute with the speed limit in m/s (optional).
          lanes: node attribute with the lane count (optional).
          nodelist: node order; segment ``i`` is ``nodelist[i]``. Defaults to
            ``list(g.nodes)``.

        Raises:
          ValueError: if ``g`` is not directed or a node lacks ``length``.
        """
        if not g.is_directed():
            raise ValueError("RoadGraph.from_networkx needs a directed graph (nx.DiGraph)")
        nodes = list(g.nodes) if nodelist is None else list(nodelist)
        index = {u: i for i, u in enumerate(nodes)}
        missing = [u for u in nodes if length not in g.nodes[u]]
        if missing:
            raise ValueError(f"node {missing[0]!r} has no {length!r} attribute")
        arcs = [(index[u], index[v]) for u, v in g.edges if u != v]
        s = np.array([a for a, _ in arcs], dtype=np.int64)
        r = np.array([b for _, b in arcs], dtype=np.int64)
        attrs = g.nodes
        return cls.from_arrays(
            s,
            r,
            [float(attrs[u][length]) for u in nodes],
            speed=[float(attrs[u].get(speed, 13.89)) for u in nodes],
            lanes=[int(attrs[u].get(lanes, 1)) for u in nodes],
        )

    def to_networkx(self) -> nx.DiGraph:
        """Returns a networkx DiGraph with integer nodes and ``length`` attributes."""
        g = nx.DiGraph()
        length = np.asarray(self.length)
        for i in range(self.n_segments):
            g.add_node(i, length=float(length[i]))
        g.add_edges_from(zip(np.asarray(self.senders).tolist(), np.asarray(self.receivers).tolist()))
        return g


def predecessor_table(graph: RoadGraph, *, pad_to: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Padded predecessor lists, built on the host (not jittable: shape depends on data).

    Args:
      graph: the road graph.
      pad_to: width of the table; defaults to the largest in-degree (at least 1).

    Returns:
      ``(pred, mask)``: ``(n_segments, width) int32`` predecessor indices
      (0 where padded) and ``(n_segments, width) bool`` validity mask.
    """
    n = graph.n_segments
    s = np.asarray(graph.senders)
    r = np.asarray(graph.receivers)
    order = np.lexsort((s, r))
    width = max(1, int(np.bincount(r, minlength=n).max()) if r.size else 1)
    if pad_to is not None:
        if pad_to < width:
            raise ValueError(f"pad_to={pad_to} is below the largest in-degree {width}")
        width = pad_to
    return _pack_rows(r[order], s[order], n, width, np.zeros((n, width), dtype=np.int32))


def _pack_rows(head: np.ndarray, tail: np.ndarray, n: int, width: int, table: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Writes ``tail`` into the rows ``head`` of ``table (n, width)``, valid entries first; returns ``(table, mask)``.

    ``(head, tail)`` must be sorted by ``head`` (each row's entries keep their order).
    """
    counts = np.bincount(head, minlength=n)
    slot = np.arange(head.size) - np.concatenate([[0], np.cumsum(counts)[:-1]])[head]
    mask = np.zeros((n, width), dtype=bool)
    table[head, slot] = tail
    mask[head, slot] = True
    return table, mask


def junction_neighbourhood(graph: RoadGraph) -> tuple[np.ndarray, np.ndarray]:
    """Each segment's junction neighbours: predecessors, successors, and the segments sharing a successor.

    The segments whose state moves with ``e``'s at the two junctions it
    touches: traffic arriving (predecessors), the queue it feeds
    (successors) and the approaches it competes with for those successors.
    Host only (the width depends on the data).

    Returns:
      ``(table, mask)``: ``(n_segments, width) int32`` neighbour indices in
      ascending order, valid entries first, the segment itself where padded;
      ``(n_segments, width) bool`` validity. ``width`` is the largest
      neighbourhood (at least 1).
    """
    n = graph.n_segments
    s = np.asarray(graph.senders, np.int64)
    r = np.asarray(graph.receivers, np.int64)
    pairs = [np.stack([r, s], 1), np.stack([s, r], 1)]  # (segment, neighbour): predecessors, successors
    # Siblings: a and b both feed some segment v (arcs a -> v and b -> v).
    order = np.argsort(r, kind="stable")
    rs, ss = r[order], s[order]
    bounds = np.flatnonzero(np.diff(rs)) + 1
    for grp in np.split(ss, bounds):
        if grp.size > 1:
            a, b = np.meshgrid(grp, grp, indexing="ij")
            pairs.append(np.stack([a.ravel(), b.ravel()], 1))
    p = np.unique(np.concatenate(pairs), axis=0)  # sorted by segment, then neighbour
    p = p[p[:, 0] != p[:, 1]]
    width = max(1, int(np.bincount(p[:, 0], minlength=n).max()) if len(p) else 1)
    own = np.broadcast_to(np.arange(n, dtype=np.int32)[:, None], (n, width)).copy()  # padding: the segment itself
    return _pack_rows(p[:, 0], p[:, 1], n, width, own)


def max_degree(graph: RoadGraph, *, reverse: bool = False) -> int:
    """Largest in-degree (out-degree if ``reverse``), at least 1, on the host.

    Not jittable (the answer is a static size). Raises ``ValueError`` when the
    graph is traced, so that callers inside ``jit`` pass the width explicitly.
    """
    idx = graph.senders if reverse else graph.receivers
    if isinstance(idx, jax.core.Tracer):
        raise ValueError("graph is traced: pass the neighbour table width explicitly (e.g. width=4)")
    counts = np.bincount(np.asarray(idx), minlength=graph.n_segments)
    return max(1, int(counts.max()) if counts.size else 1)


def padded_neighbours(graph: RoadGraph, *, width: int, reverse: bool = False) -> tuple[jnp.ndarray, jnp.ndarray, jnp.ndarray]:
    """Jittable padded predecessor (or successor, if ``reverse``) table.

    The device counterpart of :func:`predecessor_table`: arcs are sorted by
    their head segment in-kernel, so only ``width`` has to be static. A segment
    with more than ``width`` neighbours keeps the first ``width`` (by index);
    the rest are dropped (use :func:`max_degree` to size the table).

    Args:
      graph: the road graph (may be traced).
      width: static number of columns.
      reverse: list successors instead of predecessors.

    Returns:
      ``(table, mask, arc_slot)``: ``(n_segments, width) int32`` neighbour
      indices (the segment itself where padded), ``(n_segments, width) bool``
      validity, and ``(n_arcs,) int32`` the column of each arc in the table of
      its head segment (``>= width`` where dropped).
    """
    n = graph.n_segments
    head = graph.senders if reverse else graph.receivers
    tail = graph.receivers if reverse else graph.senders
    n_arcs = head.shape[0]
    order = lexsort_nonneg((tail, head))  # = jnp.lexsort((tail, head)); 5x faster on CPU where it packs
    head_s, tail_s = head[order], tail[order]
    pos = jnp.arange(n_arcs, dtype=jnp.int32)
    first = jax.ops.segment_min(pos, head_s, num_segments=n, indices_are_sorted=True)
    slot = pos - first[head_s] if n_arcs else pos
    col = jnp.where(slot < width, slot, width)
    table = jnp.broadcast_to(jnp.arange(n, dtype=jnp.int32)[:, None], (n, width))
    table = table.at[head_s, col].set(tail_s.astype(jnp.int32), mode="drop")
    mask = jnp.zeros((n, width), bool).at[head_s, col].set(True, mode="drop")
    arc_slot = jnp.zeros((n_arcs,), jnp.int32).at[order].set(slot.astype(jnp.int32))
    return table, mask, arc_slot
