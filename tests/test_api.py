"""The public API: imports, entry points, docstrings."""

from __future__ import annotations

import inspect

import jax.numpy as jnp
import networkx as nx
import numpy as np

import mtjax
from mtjax import RoadGraph, metrics, propagation, routing, sensing, shortage


def test_api__public_modules_and_all():
    assert set(["RoadGraph", "sensing", "propagation", "shortage", "routing", "metrics"]) <= set(mtjax.__all__)
    for module in (sensing, propagation, shortage, routing, metrics):
        for name in module.__all__:
            obj = getattr(module, name)
            if callable(obj):
                assert inspect.getdoc(obj), f"{module.__name__}.{name} has no docstring"


def test_api__networkx_example_from_docs():
    g = nx.DiGraph()
    for u, length in enumerate([100.0, 50.0, 75.0, 20.0]):
        g.add_node(u, length=length)
    g.add_edges_from([(0, 1), (1, 2), (0, 3), (3, 2)])
    graph = RoadGraph.from_networkx(g, length="length")
    d = np.asarray(routing.distances(graph, jnp.array([0, 2])))
    assert d.shape == (2, 4)
    np.testing.assert_allclose(d[0], [0.0, 50.0, 95.0, 20.0])  # 0 -> 3 -> 2 = 20 + 75
    assert d[1, 2] == 0.0 and np.isinf(d[1, 0])
    series = np.random.default_rng(0).uniform(0, 1, (50, 4)).astype(np.float32)
    params = propagation.fit(graph, series)
    ys = propagation.rollout(params, graph, series[-1], 5)
    assert ys.shape == (5, 4) and np.all(np.isfinite(np.asarray(ys)))
