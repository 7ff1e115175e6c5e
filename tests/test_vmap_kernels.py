"""Every public kernel under ``jax.vmap`` over a leading batch axis (seeds) equals a loop over the batch.

The kernels' own test files check values against numpy / networkx references; this file checks the
design card's other promise for the kernels those files did not batch, and gives the two kernels that
had no test of their own (``aggregate_reports``, ``padded_neighbours``) a plain reference.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import networkx as nx
import numpy as np
import pytest

from mtjax import coordinator, graph, ordering, routing, sensing, shortage
from mtjax.forecast import dcrnn
from mtjax.intersection import dqn, obs, phases
from mtjax.intersection import reservation as rs
from mtjax.intersection.policy import make_policy
from tests.graphs import WIDTH, random_graph

B = 3  # batch rows (seeds)


def assert_vmap_equals_loop(fn, *batched, rtol: float = 1e-6) -> None:
    """``jax.vmap(fn)(*batched)`` leaf by leaf against ``fn`` called on each row (both jitted: one trace each)."""
    got = jax.tree_util.tree_leaves(jax.jit(jax.vmap(fn))(*batched))
    one = jax.jit(fn)
    assert got, "the kernel returned no arrays"
    for i in range(B):
        row = [jax.tree_util.tree_map(lambda x, i=i: x[i], a) for a in batched]
        want = jax.tree_util.tree_leaves(one(*row))
        assert len(want) == len(got)
        for g, w in zip(got, want):
            np.testing.assert_allclose(np.asarray(g[i]), np.asarray(w), rtol=rtol, atol=1e-6)


@pytest.fixture(scope="module")
def g():
    return random_graph(1)


@pytest.fixture(scope="module")
def rng():
    return np.random.default_rng(0)


def _ints(rng, lo, hi, shape):
    return jnp.asarray(rng.integers(lo, hi, shape), jnp.int32)


def _floats(rng, lo, hi, shape):
    return jnp.asarray(rng.uniform(lo, hi, shape), jnp.float32)


def _bools(rng, p, shape):
    return jnp.asarray(rng.random(shape) < p)


# ----------------------------------------------------------------------------- routing


def test_routing_kernels_vmap(g, rng):
    n = g.n_segments
    cur, sh, dst = (_ints(rng, 0, n, (B, 10)) for _ in range(3))
    assert_vmap_equals_loop(lambda c, s, d: routing.score_tasks(g, c, s, d, width=WIDTH), cur, sh, dst)
    table = routing.distance_table(g, width=WIDTH)
    assert_vmap_equals_loop(lambda c, s, d: routing.score_tasks(g, c, s, d, table=table), cur, sh, dst)
    assert_vmap_equals_loop(lambda s: routing.shortest_path_tree(g, s, width=WIDTH), cur[:, :3])
    scores = jnp.asarray(rng.normal(size=(B, 5, 4)), jnp.float32)
    assert_vmap_equals_loop(routing.keep_best_task, scores)


# ----------------------------------------------------------------------------- shortage and coordinator


def test_shortage_kernels_vmap(g, rng):
    n = g.n_segments
    p_e, n_e = _floats(rng, 0, 1, (B, 5, n)), _floats(rng, 0, 10, (B, 5, n))
    observed = _bools(rng, 0.8, (B, n))
    assert_vmap_equals_loop(lambda p, e, o: shortage.detect_horizon(p, e, o, 0.5), p_e, n_e, observed)
    det = jax.vmap(lambda p, e, o: shortage.detect(p, e, o, 0.5))(p_e[:, 0], n_e[:, 0], observed)
    tasks = jax.vmap(lambda d: shortage.make_tasks(g, d, max_tasks=64))(det)
    rv_seg, rv_ok = _ints(rng, -1, n, (B, 20)), _bools(rng, 0.8, (B, 20))
    assert_vmap_equals_loop(lambda t, s, v: shortage.tasks_per_rv(t, s, v, max_per_rv=4), tasks, rv_seg, rv_ok)
    assert_vmap_equals_loop(shortage.feed_weight, observed, n_e[:, 0])
    assert_vmap_equals_loop(shortage.within_order, _floats(rng, 0, 100, (B, n, n)))


def _aggregate_reference(segment, rate, own, valid, n):
    total, count, own_count = np.zeros(n), np.zeros(n), np.zeros(n)
    for s, r, o, v in zip(segment, rate, own, valid):
        if v:
            total[s] += r
            count[s] += 1
            own_count[s] += bool(o)
    return total, count, own_count


def test_aggregate_reports_matches_numpy_and_vmap(rng):
    n, r = 17, 40
    seg = _ints(rng, 0, n, (B, r))
    rate, own, valid = _floats(rng, 0, 1, (B, r)), _bools(rng, 0.5, (B, r)), _bools(rng, 0.7, (B, r))
    # padding rows point anywhere, even outside the segments: they must not count
    seg = jnp.where(valid, seg, 10 * n)
    for i in range(B):
        got = coordinator.aggregate_reports(seg[i], rate[i], own[i], valid[i], n=n)
        want = _aggregate_reference(*(np.asarray(a[i]) for a in (seg, rate, own, valid)), n)
        for a, b in zip(got, want):
            np.testing.assert_allclose(np.asarray(a), b, rtol=1e-6)
    assert_vmap_equals_loop(lambda s, a, o, v: coordinator.aggregate_reports(s, a, o, v, n=n), seg, rate, own, valid)


# ----------------------------------------------------------------------------- graph and ordering


def _padded_reference(nxg: nx.DiGraph, n: int, width: int, reverse: bool):
    table = np.tile(np.arange(n)[:, None], (1, width))
    mask = np.zeros((n, width), bool)
    for v in range(n):
        nb = sorted(nxg.successors(v) if reverse else nxg.predecessors(v))[:width]
        table[v, : len(nb)], mask[v, : len(nb)] = nb, True
    return table, mask


@pytest.mark.parametrize("reverse", [False, True])
@pytest.mark.parametrize("seed", [0, 3])
def test_padded_neighbours_matches_networkx(seed, reverse):
    g = random_graph(seed)
    nxg = nx.DiGraph()
    nxg.add_nodes_from(range(g.n_segments))
    nxg.add_edges_from(zip(np.asarray(g.senders).tolist(), np.asarray(g.receivers).tolist()))
    for width in (WIDTH, 2):  # 2 drops neighbours past the second (by index)
        table, mask, slot = graph.padded_neighbours(g, width=width, reverse=reverse)
        want_t, want_m = _padded_reference(nxg, g.n_segments, width, reverse)
        np.testing.assert_array_equal(np.asarray(table), want_t)
        np.testing.assert_array_equal(np.asarray(mask), want_m)
        head = np.asarray(g.senders if reverse else g.receivers)
        tail = np.asarray(g.receivers if reverse else g.senders)
        for k, (h, t) in enumerate(zip(head, tail)):  # each kept arc sits in its slot
            if slot[k] < width:
                assert want_t[h, slot[k]] == t


def test_padded_neighbours_on_the_real_network(colorado_network):
    g = colorado_network.graph
    width = graph.max_degree(g)
    table, mask, _ = graph.padded_neighbours(g, width=width)
    ref_table, ref_mask = graph.predecessor_table(g, pad_to=width)
    np.testing.assert_array_equal(np.asarray(mask), ref_mask)
    np.testing.assert_array_equal(np.where(mask, table, -1), np.where(ref_mask, ref_table, -1))
    assert ref_mask.sum() == g.senders.shape[0]  # nothing dropped at the graph's own largest in-degree


def test_graph_and_ordering_kernels_vmap(g, rng):
    snd = jnp.stack([g.senders] * B)
    rcv = jnp.stack([jnp.asarray(rng.permutation(np.asarray(g.receivers)), jnp.int32) for _ in range(B)])
    assert_vmap_equals_loop(lambda s, r: graph.padded_neighbours(g._replace(senders=s, receivers=r), width=2 * WIDTH),
                            snd, rcv)  # fmt: skip
    keys = (_ints(rng, 0, 5, (B, 30)), _ints(rng, 0, 50, (B, 30)))
    assert_vmap_equals_loop(lambda a, b: ordering.lexsort_nonneg((a, b)), *keys)


# ----------------------------------------------------------------------------- sensing and forecasting


def test_segment_views_and_diffusion_vmap(g, rng):
    v, n = 64, g.n_segments
    veh = sensing.Vehicles(_floats(rng, 0, 100, (B, v)), _floats(rng, 0, 100, (B, v)), _ints(rng, -1, n, (B, v)),
                           _bools(rng, 0.5, (B, v)), _bools(rng, 0.9, (B, v)))  # fmt: skip
    assert_vmap_equals_loop(sensing.segment_views, veh)
    support = dcrnn.diffusion_support(g)
    assert_vmap_equals_loop(lambda x: dcrnn.diffusion_features(support, x, steps=2), _floats(rng, 0, 1, (B, n, 2)),
                            rtol=1e-5)  # fmt: skip


# ----------------------------------------------------------------------------- intersection


def test_intersection_kernels_vmap(rng):
    q, j = 20, 3
    assert_vmap_equals_loop(lambda a, d, w, m: phases.movement_pressure(a, d, w, m, j),
                            _ints(rng, -1, j, (B, q)), _ints(rng, -1, 9, (B, q)), _floats(rng, 0, 50, (B, q)),
                            _bools(rng, 0.8, (B, q)))  # fmt: skip
    dist, speed, vmax = _floats(rng, -20, 200, (B, 9)), _floats(rng, 0, 15, (B, 9)), _floats(rng, 5, 20, (B, 9))
    assert_vmap_equals_loop(rs.arrival_time_min, dist, speed, vmax)
    assert_vmap_equals_loop(lambda d, s, m: rs.clear_time_max(d, s, 25.0, m), dist, speed, vmax)
    assert_vmap_equals_loop(rs.stop_distance, speed)
    keys = jax.random.split(jax.random.PRNGKey(0), B)
    assert_vmap_equals_loop(lambda k, a: dqn.epsilon_greedy(k, k, a, 0.3), keys, _ints(rng, 0, 2, (B, 7)))


def _traffic(rng, batch: tuple[int, ...], n_j: int = 3, q: int = 8):
    shape = batch + (n_j,)
    return obs.JunctionTraffic(
        _ints(rng, -1, 9, shape + (q,)), _floats(rng, 0, 60, shape + (q,)), _bools(rng, 0.7, shape + (q,)),
        _ints(rng, -1, 9, shape + (q,)), _floats(rng, 0, 1, shape + (q,)), _bools(rng, 0.5, shape + (q,)),
        jnp.ones(shape + (8,), bool),
    )  # fmt: skip


def test_observe_fleet_and_policy_vmap(rng):
    n_rv = 8
    traffic = _traffic(rng, (B,))
    ego_j, ego_d, ego_m = _ints(rng, 0, 3, (B, n_rv)), _ints(rng, 0, 8, (B, n_rv)), _floats(rng, 0, 60, (B, n_rv))
    assert_vmap_equals_loop(obs.observe_fleet, traffic, ego_j, ego_d, ego_m)

    net = dqn.make_dqn(obs.obs_dim(), dqn.DQNConfig(hidden=(16,)))
    params = net.init(jax.random.PRNGKey(0)).params
    policy = make_policy(net.network, obs.ObsConfig())
    conflict = _bools(rng, 0.3, (3, 8, 8))
    keys = jax.random.split(jax.random.PRNGKey(1), B)

    def act(key, tr, junction, direction, dist):
        return policy(params, key, tr, junction, direction, dist, jnp.ones(n_rv, bool), conflict,
                      jnp.zeros((3, 8), bool), 0.5)  # fmt: skip

    assert_vmap_equals_loop(act, keys, traffic, ego_j, ego_d, ego_m)
