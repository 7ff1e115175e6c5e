"""Crowdsensing kernels against a brute-force O(V^2) numpy reference."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mtjax import RoadGraph, sensing

V = 256
N_SEG = 12
GRAPH = RoadGraph.from_arrays(np.arange(N_SEG - 1), np.arange(1, N_SEG), np.full(N_SEG, 100.0))
crowdsense = jax.jit(sensing.crowdsense, static_argnames=("window",))


def snapshot(seed: int, v: int = 200, extent: float = 300.0) -> sensing.Vehicles:
    rng = np.random.default_rng(seed)
    x = rng.uniform(0, extent, v) + 5000.0
    y = rng.uniform(0, extent / 3, v) - 2000.0
    seg = rng.integers(-1, N_SEG, v)
    rv = rng.random(v) < 0.4
    return sensing.Vehicles.pad(x, y, seg, rv, size=V)


def reference(veh: sensing.Vehicles, radius: float):
    x, y = np.asarray(veh.x, np.float64), np.asarray(veh.y, np.float64)
    valid, rv, seg = np.asarray(veh.valid), np.asarray(veh.is_rv) & np.asarray(veh.valid), np.asarray(veh.segment)
    d2 = (x[:, None] - x[None]) ** 2 + (y[:, None] - y[None]) ** 2
    near = (d2 <= radius**2) & valid[:, None] & valid[None]
    count = near.sum(1)
    rv_count = (near & rv[None]).sum(1)
    p_v = np.where(rv, rv_count / np.maximum(count, 1), 0.0)
    p_e, n_rv, n_e = np.zeros(N_SEG), np.zeros(N_SEG, int), np.zeros(N_SEG)
    for e in range(N_SEG):
        on = rv & (seg == e)
        n_rv[e] = on.sum()
        if on.any():
            p_e[e] = p_v[on].mean()
            n_e[e] = n_rv[e] / p_e[e]
    return count, rv_count, p_v, p_e, n_rv, n_e


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_crowdsense__matches_brute_force(seed):
    veh = snapshot(seed)
    local, seg = crowdsense(GRAPH, veh, 30.0)
    count, rv_count, p_v, p_e, n_rv, n_e = reference(veh, 30.0)
    assert not bool(local.overflow)
    np.testing.assert_array_equal(np.asarray(local.count), count)
    np.testing.assert_array_equal(np.asarray(local.rv_count), rv_count)
    np.testing.assert_allclose(np.asarray(local.p_v), p_v, rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(seg.n_rv), n_rv)
    np.testing.assert_allclose(np.asarray(seg.p_e), p_e, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(seg.n_e), n_e, rtol=1e-5)
    np.testing.assert_array_equal(np.asarray(seg.observed), n_rv > 0)


def test_crowdsense__rv_counts_itself():
    veh = sensing.Vehicles.pad([0.0, 100.0, 10.0], [0.0, 0.0, 0.0], [0, 1, 1], [True, True, False], size=64)
    local, seg = crowdsense(GRAPH, veh, 30.0)
    assert np.asarray(local.count)[:3].tolist() == [2, 1, 2]  # the HV at 10 m sees the RV at 0 m
    assert np.asarray(local.p_v)[:3].tolist() == [0.5, 1.0, 0.0]
    assert float(seg.n_e[0]) == 2.0 and float(seg.n_e[1]) == 1.0


def test_crowdsense__no_rvs_and_empty_give_zeros_not_nan():
    for veh in (
        sensing.Vehicles.pad([1.0, 2.0], [1.0, 2.0], [0, 1], [False, False], size=64),
        sensing.Vehicles.pad([], [], [], [], size=64),
    ):
        local, seg = crowdsense(GRAPH, veh, 30.0)
        for leaf in jax.tree_util.tree_leaves((local, seg)):
            assert not np.isnan(np.asarray(leaf, np.float64)).any()
        assert not bool(seg.observed.any()) and float(jnp.abs(seg.p_e).sum()) == 0.0


def test_crowdsense__internal_lane_vehicles_are_observed_but_not_aggregated():
    veh = sensing.Vehicles.pad([0.0, 5.0], [0.0, 0.0], [3, -1], [True, True], size=64)
    local, seg = crowdsense(GRAPH, veh, 30.0)
    assert np.asarray(local.count)[:2].tolist() == [2, 2]
    assert int(seg.n_rv.sum()) == 1 and int(seg.n_rv[3]) == 1


def test_crowdsense__window_overflow_is_flagged():
    x = np.zeros(100)
    veh = sensing.Vehicles.pad(x, x, np.zeros(100, int), np.ones(100, bool), size=V)
    local, _ = crowdsense(GRAPH, veh, 30.0, window=32)
    assert bool(local.overflow) and int(local.count[0]) == 32
    local, _ = crowdsense(GRAPH, veh, 30.0, window=128)
    assert not bool(local.overflow) and int(local.count[0]) == 100


def test_crowdsense__vmap_over_seeds_and_radius_matches_loop():
    vehs = [snapshot(s) for s in range(3)]
    batch = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *vehs)
    radii = jnp.array([20.0, 30.0, 45.0])
    f = jax.jit(jax.vmap(functools.partial(sensing.crowdsense, GRAPH)))
    got = f(batch, radii)
    for i, veh in enumerate(vehs):
        one = crowdsense(GRAPH, veh, radii[i])
        for a, b in zip(jax.tree_util.tree_leaves(one), jax.tree_util.tree_leaves(got)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[i])
        assert np.asarray(one[0].count).tolist() == reference(veh, float(radii[i]))[0].tolist()


def test_crowdsense__on_colorado_segments(colorado_network):
    graph = colorado_network.graph
    rng = np.random.default_rng(0)
    shapes = colorado_network.shapes
    seg = rng.integers(0, graph.n_segments, 400)
    pts = np.array([shapes[s][0] if len(shapes[s]) else (0.0, 0.0) for s in seg]) + rng.normal(0, 10, (400, 2))
    veh = sensing.Vehicles.pad(pts[:, 0], pts[:, 1], seg, rng.random(400) < 0.3, size=448)
    local, est = jax.jit(sensing.crowdsense)(graph, veh)
    x, y = np.asarray(veh.x, np.float64), np.asarray(veh.y, np.float64)
    valid = np.asarray(veh.valid)
    near = ((x[:, None] - x[None]) ** 2 + (y[:, None] - y[None]) ** 2 <= 900.0) & valid[:, None] & valid[None]
    np.testing.assert_array_equal(np.asarray(local.count), near.sum(1))
    assert est.p_e.shape == (graph.n_segments,) and not np.isnan(np.asarray(est.n_e)).any()


def test_crowdsense__traces_once_per_shape():
    traces = []

    def f(graph, veh, radius):
        traces.append(1)
        return sensing.crowdsense(graph, veh, radius)

    jf = jax.jit(f)
    for s in range(3):
        jf(GRAPH, snapshot(s), 30.0 + s)
    assert len(traces) == 1
