"""Random segment graphs with fixed shapes across seeds (so kernels compile once)."""

from __future__ import annotations

import networkx as nx
import numpy as np

from mtjax import RoadGraph

WIDTH = 6  # static table width shared by every random graph: one compile per kernel


def random_graph(seed: int, n: int = 24, m: int = 60, *, decimals: int | None = None) -> RoadGraph:
    """Random digraph with exactly ``m`` arcs and degrees <= WIDTH; lengths 5-500 m
    (rounded to ``decimals`` if given, as SUMO writes them)."""
    rng = np.random.default_rng(seed)
    g = nx.DiGraph()
    for u in range(n):
        length = rng.uniform(5.0, 500.0)
        g.add_node(u, length=float(np.round(length, decimals) if decimals is not None else length))
    while g.number_of_edges() < m:
        a, b = (int(v) for v in rng.integers(0, n, 2))
        if a != b and g.out_degree(a) < WIDTH and g.in_degree(b) < WIDTH:
            g.add_edge(a, b)
    return RoadGraph.from_networkx(g)
