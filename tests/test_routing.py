"""Routing kernels against networkx Dijkstra and brute-force Algorithms 1-2."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import networkx as nx
import numpy as np
import pytest

from tests.graphs import WIDTH
from tests.graphs import random_graph as _random_graph
from mtjax import RoadGraph, routing

SEEDS = [0, 1, 2]

# Tests call jitted kernels: one compile per shape is far cheaper than eager op-by-op dispatch.


def _with_width(fn, static):
    jitted = jax.jit(fn, static_argnames=static)

    @functools.wraps(fn)
    def call(graph, *args, **kwargs):
        both = max(routing.max_degree(graph), routing.max_degree(graph, reverse=True))
        kwargs.setdefault("width", WIDTH if both <= WIDTH else both)
        return jitted(graph, *args, **kwargs)

    return call


distances = _with_width(routing.distances, ("width", "reverse"))
distance_table = _with_width(routing.distance_table, ("width",))
shortest_path_tree = _with_width(routing.shortest_path_tree, ("width", "reverse"))
score_tasks = _with_width(routing.score_tasks, ("width", "max_sources"))
keep_best_task = jax.jit(routing.keep_best_task)
select_routes = jax.jit(routing.select_routes)




def random_graph(seed: int, n: int = 24, m: int = 60) -> RoadGraph:
    """Random digraph with exactly ``m`` arcs and degrees <= WIDTH (fixed shapes across seeds)."""
    return _random_graph(seed, n, m, decimals=2)


def reference_graph(graph: RoadGraph) -> nx.DiGraph:
    """networkx graph with arc weight = length of the head segment, in mm-rounded metres."""
    length = np.round(np.asarray(graph.length, np.float64) * 1000.0) / 1000.0
    g = nx.DiGraph()
    g.add_nodes_from(range(graph.n_segments))
    for a, b in zip(np.asarray(graph.senders).tolist(), np.asarray(graph.receivers).tolist()):
        g.add_edge(a, b, weight=length[b])
    return g


def ref_dist(g: nx.DiGraph, s: int, t: int) -> float:
    try:
        return nx.dijkstra_path_length(g, s, t)
    except nx.NetworkXNoPath:
        return np.inf


def ref_rows(g: nx.DiGraph, sources) -> np.ndarray:
    n = g.number_of_nodes()
    out = np.full((len(sources), n), np.inf)
    for i, s in enumerate(sources):
        for t, d in nx.single_source_dijkstra_path_length(g, int(s)).items():
            out[i, t] = d
    return out


def ref_score(g, length, cur, sh, dst, curr_len):
    d_cs, d_sd = ref_dist(g, cur, sh), ref_dist(g, sh, dst)
    if not (np.isfinite(d_cs) and np.isfinite(d_sd) and np.isfinite(curr_len)):
        return np.inf
    dis = 0.0 if cur == sh else d_cs - length[sh]
    return dis + (d_cs + d_sd) - curr_len


def assert_dist_close(mine, ref, atol=2e-3):
    mine = np.asarray(mine, np.float64)
    np.testing.assert_array_equal(np.isinf(mine), np.isinf(ref))
    fin = np.isfinite(ref)
    np.testing.assert_allclose(mine[fin], ref[fin], atol=atol, rtol=2e-7)


@pytest.mark.parametrize("seed", SEEDS)
def test_distances__match_networkx_dijkstra_on_random_graphs(seed):
    graph = random_graph(seed)
    sources = np.arange(graph.n_segments)
    ref = ref_rows(reference_graph(graph), sources)
    assert_dist_close(distances(graph, jnp.asarray(sources)), ref)
    rev = distances(graph, jnp.asarray(sources), reverse=True)
    assert_dist_close(rev, ref.T)
    assert np.all(np.diag(np.asarray(distances(graph, jnp.asarray(sources)))) == 0)


def test_distances__match_networkx_on_colorado(colorado_network):
    graph = colorado_network.graph
    rng = np.random.default_rng(0)
    sources = rng.choice(graph.n_segments, 16, replace=False)
    ref = ref_rows(reference_graph(graph), sources)
    assert_dist_close(distances(graph, jnp.asarray(sources)), ref)
    table = np.asarray(distance_table(graph))
    mm = np.where(table >= routing.UNREACHABLE_MM, np.inf, table / 1000.0)
    assert_dist_close(mm[sources], ref)


def test_distances__padded_source_row_is_inf_and_no_nan():
    graph = random_graph(0)
    d = np.asarray(distances(graph, jnp.array([-1, 3], jnp.int32)))
    assert np.all(np.isinf(d[0])) and d[1, 3] == 0 and not np.isnan(d).any()


@pytest.mark.parametrize("seed", SEEDS)
def test_shortest_path_tree__paths_are_valid_and_shortest(seed):
    graph = random_graph(seed)
    g = reference_graph(graph)
    sources = np.arange(0, graph.n_segments, 3)
    tree = shortest_path_tree(graph, jnp.asarray(sources))
    rtree = shortest_path_tree(graph, jnp.asarray(sources), reverse=True)
    parent, rparent = np.asarray(tree.parent), np.asarray(rtree.parent)
    length = np.round(np.asarray(graph.length, np.float64) * 1000) / 1000
    for i, s in enumerate(sources):
        for t in range(graph.n_segments):
            # forward tree of s: path s -> t; reverse tree of s: path t -> s
            for path, a, b in (
                (routing.path_from_tree(parent[i], int(s), t), int(s), t),
                (routing.path_from_tree(rparent[i], int(s), t, reverse=True), t, int(s)),
            ):
                want = ref_dist(g, a, b)
                if not np.isfinite(want):
                    assert path is None
                    continue
                assert path is not None and path[0] == a and path[-1] == b
                assert all(g.has_edge(u, v) for u, v in zip(path[:-1], path[1:]))
                assert sum(length[v] for v in path[1:]) == pytest.approx(want, abs=2e-3)


def test_route_via__goes_through_the_shortage_segment(colorado_network):
    graph = colorado_network.graph
    g = reference_graph(graph)
    table = np.asarray(distance_table(graph))
    rng = np.random.default_rng(1)
    length = np.round(np.asarray(graph.length, np.float64) * 1000) / 1000
    found = 0
    for _ in range(24):
        cur, via, dst = (int(v) for v in rng.integers(0, graph.n_segments, 3))
        route = routing.route_via(graph, cur, via, dst)
        ok = table[cur, via] < routing.UNREACHABLE_MM and table[via, dst] < routing.UNREACHABLE_MM
        if not ok:
            assert route is None
            continue
        found += 1
        assert route[0] == cur and route[-1] == dst and via in route
        assert all(g.has_edge(a, b) for a, b in zip(route[:-1], route[1:]))
        want = ref_dist(g, cur, via) + ref_dist(g, via, dst)
        assert sum(length[v] for v in route[1:]) == pytest.approx(want, abs=2e-3)
    assert found > 3


@pytest.mark.parametrize("which", ["random", "colorado"])
def test_routes_via__one_batched_solve_gives_each_rvs_route(which, request):
    graph = random_graph(5) if which == "random" else request.getfixturevalue("colorado_network").graph
    g = reference_graph(graph)
    rng = np.random.default_rng(7)
    cur, via, dst = (rng.integers(0, graph.n_segments, 13) for _ in range(3))
    order = routing.sweep_order(graph)
    batched = routing.routes_via(graph, cur, via, dst, order=order)
    assert routing.routes_via(graph, [], [], []) == []
    length = np.round(np.asarray(graph.length, np.float64) * 1000) / 1000
    found = 0
    for i, route in enumerate(batched):
        assert route == routing.route_via(graph, int(cur[i]), int(via[i]), int(dst[i]))  # same as one at a time
        want = ref_dist(g, int(cur[i]), int(via[i])) + ref_dist(g, int(via[i]), int(dst[i]))
        if not np.isfinite(want):
            assert route is None
            continue
        found += 1
        assert route[0] == cur[i] and route[-1] == dst[i] and via[i] in route
        assert sum(length[v] for v in route[1:]) == pytest.approx(want, abs=2e-3)
    assert found > 3


def _pairs(graph, seed, p=48):
    rng = np.random.default_rng(seed)
    n = graph.n_segments
    cur, sh, dst = (rng.integers(0, n, p).astype(np.int32) for _ in range(3))
    return cur, sh, dst


@pytest.mark.parametrize("use_table", [True, False])
def test_score_tasks__matches_networkx_scores_on_colorado(colorado_network, use_table):
    graph = colorado_network.graph
    g = reference_graph(graph)
    length = np.round(np.asarray(graph.length, np.float64) * 1000) / 1000
    cur, sh, dst = _pairs(graph, 3)
    sh[:4] = cur[:4]  # RV already on the shortage segment
    curr = np.array([ref_dist(g, c, d) for c, d in zip(cur, dst)], np.float32)
    table = distance_table(graph) if use_table else None
    got = np.asarray(score_tasks(graph, cur, sh, dst, curr, table=table))
    want = np.array([ref_score(g, length, c, s, d, cl) for c, s, d, cl in zip(cur, sh, dst, curr.astype(np.float64))])
    np.testing.assert_array_equal(np.isinf(got), np.isinf(want))
    fin = np.isfinite(want)
    assert fin.sum() > 5
    np.testing.assert_allclose(got[fin], want[fin], atol=1e-3)
    # curr_len=None means "on a shortest route": same scores here.
    got_none = np.asarray(score_tasks(graph, cur, sh, dst, None, table=table))
    np.testing.assert_allclose(np.where(fin, got_none, 0), np.where(fin, got, 0), atol=1e-3)


@pytest.mark.parametrize("seed", SEEDS)
def test_score_tasks__table_and_sparse_paths_agree_on_random_graphs(seed):
    graph = random_graph(seed)
    cur, sh, dst = _pairs(graph, seed, p=32)
    valid = np.arange(32) % 5 != 0
    a = score_tasks(graph, cur, sh, dst, None, valid, table=distance_table(graph))
    b = score_tasks(graph, cur, sh, dst, None, valid)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert np.all(np.isinf(np.asarray(a)[~valid]))


def test_score_tasks__unreachable_and_invalid_are_inf_not_nan():
    graph = RoadGraph.from_arrays([0, 1], [1, 2], [10.0, 20.0, 30.0, 40.0])  # segment 3 isolated
    s = score_tasks(
        graph,
        jnp.array([0, 0, 3, 0, -1]),
        jnp.array([1, 3, 1, 1, 1]),
        jnp.array([2, 2, 2, 2, 2]),
        jnp.array([50.0, 50.0, 50.0, jnp.inf, 50.0]),
    )
    np.testing.assert_allclose(np.asarray(s), [0.0 + 50.0 - 50.0, np.inf, np.inf, np.inf, np.inf])


def test_score_tasks__source_budget_overflow_gives_inf():
    graph = random_graph(0)
    cur, sh, dst = _pairs(graph, 0, p=16)
    s = np.asarray(score_tasks(graph, cur, sh, dst, jnp.zeros(16), max_sources=2))
    kept = np.unique(sh)[:2]
    assert np.all(np.isinf(s[~np.isin(sh, kept)]))


def ref_algorithm1(scores: np.ndarray) -> np.ndarray:
    out = np.full_like(scores, np.inf)
    for v, row in enumerate(scores):
        smallest_id, smallest = -1, np.inf
        for i, sc in enumerate(row):
            if smallest >= sc:
                smallest, smallest_id = sc, i
        for i, sc in enumerate(row):
            out[v, i] = sc if i == smallest_id else np.inf
    return out


def ref_algorithm2(best: np.ndarray, shortage: np.ndarray, demand: np.ndarray) -> np.ndarray:
    sel = np.zeros(best.shape, bool)
    v, k = best.shape
    for e in np.unique(shortage):
        resp = [(best[i, j], i * k + j) for i in range(v) for j in range(k) if shortage[i, j] == e and np.isfinite(best[i, j])]
        resp.sort()
        for _, flat in resp[: max(int(demand[e]), 0)]:
            sel[flat // k, flat % k] = True
    return sel


@pytest.mark.parametrize("seed", SEEDS)
def test_keep_best_task__matches_algorithm_1(seed):
    rng = np.random.default_rng(seed)
    scores = np.round(rng.normal(0, 50, (40, 6)), 0).astype(np.float32)  # rounding creates ties
    scores[rng.random(scores.shape) < 0.3] = np.inf
    scores[0] = np.inf
    got = np.asarray(keep_best_task(jnp.asarray(scores)))
    np.testing.assert_array_equal(got, ref_algorithm1(scores))


@pytest.mark.parametrize("seed", SEEDS)
def test_select_routes__matches_algorithm_2(seed):
    rng = np.random.default_rng(seed)
    v, k, n = 40, 4, 10
    scores = np.round(rng.normal(0, 50, (v, k)), 0).astype(np.float32)
    scores[rng.random(scores.shape) < 0.3] = np.inf
    shortage = rng.integers(0, n, (v, k)).astype(np.int32)
    demand = rng.integers(0, 4, n).astype(np.int32)
    out = select_routes(jnp.asarray(scores), jnp.asarray(shortage), jnp.asarray(demand))
    want = ref_algorithm2(ref_algorithm1(scores), shortage, demand)
    np.testing.assert_array_equal(np.asarray(out.selected), want)
    sel = np.asarray(out.selected)
    assert sel.sum(axis=1).max() <= 1
    for i in range(v):
        j = int(out.slot[i])
        assert (j == -1) == (not sel[i].any())
        assert int(out.shortage[i]) == (shortage[i, j] if j >= 0 else -1)


def test_select_routes__empty_inputs_assign_nobody():
    out = select_routes(jnp.full((8, 3), jnp.inf), jnp.zeros((8, 3), jnp.int32), jnp.full((5,), 3, jnp.int32))
    assert not bool(out.selected.any()) and np.all(np.asarray(out.slot) == -1) and np.all(np.asarray(out.shortage) == -1)
    out = select_routes(jnp.zeros((8, 3)), jnp.zeros((8, 3), jnp.int32), jnp.zeros((5,), jnp.int32))
    assert not bool(out.selected.any())


def test_routing__vmap_matches_loop():
    graph = random_graph(1)
    batch = jnp.array([[0, 1, 2], [3, 4, 5]], jnp.int32)
    f = functools.partial(routing.distances, width=WIDTH)
    got = jax.jit(jax.vmap(f, in_axes=(None, 0)))(graph, batch)
    want = jnp.stack([f(graph, b) for b in batch])
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
    scores = jnp.asarray(np.random.default_rng(0).normal(size=(3, 8, 4)), jnp.float32)
    sh = jnp.zeros((3, 8, 4), jnp.int32)
    dem = jnp.array([[2], [0], [5]], jnp.int32)
    got = jax.jit(jax.vmap(routing.select_routes))(scores, sh, dem)
    for i in range(3):
        one = select_routes(scores[i], sh[i], dem[i])
        np.testing.assert_array_equal(np.asarray(got.selected[i]), np.asarray(one.selected))


def test_routing__jitted_entry_points_trace_once_per_shape():
    graph = random_graph(2)
    traces = {"dist": 0, "score": 0, "select": 0}
    width = WIDTH

    def dist(graph, sources):
        traces["dist"] += 1
        return routing.distances(graph, sources, width=width)

    def score(graph, cur, sh, dst, curr):
        traces["score"] += 1
        return routing.score_tasks(graph, cur, sh, dst, curr, width=width)

    def select(scores, shortage, demand):
        traces["select"] += 1
        return routing.select_routes(scores, shortage, demand)

    dist_j, score_j, select_j = jax.jit(dist), jax.jit(score), jax.jit(select)
    for seed in range(3):
        cur, sh, dst = (jnp.asarray(a) for a in _pairs(graph, seed, p=16))
        dist_j(graph, cur[:4]).block_until_ready()
        score_j(graph, cur, sh, dst, jnp.zeros(16)).block_until_ready()
        select_j(jnp.zeros((16, 2)) + seed, jnp.zeros((16, 2), jnp.int32), jnp.ones((graph.n_segments,), jnp.int32))
    assert traces == {"dist": 1, "score": 1, "select": 1}


def test_score_tasks_mm__is_the_exact_integer_form(colorado_network):
    graph = colorado_network.graph
    cur, sh, dst = _pairs(graph, 5)
    table = distance_table(graph)
    mm = np.asarray(jax.jit(lambda g, c, s, d, t: routing.score_tasks_mm(g, c, s, d, None, table=t))(graph, cur, sh, dst, table))
    m = np.asarray(score_tasks(graph, cur, sh, dst, None, table=table))
    assert mm.dtype == np.int32
    np.testing.assert_array_equal(mm >= routing.UNREACHABLE_MM, np.isinf(m))
    fin = np.isfinite(m)
    np.testing.assert_allclose(mm[fin] / 1000.0, m[fin], atol=2e-3)


sweep_order = _with_width(routing.sweep_order, ("width",))


def test_sweep_order__rows_are_permutations(colorado_network):
    for graph in (random_graph(0), colorado_network.graph):
        order = np.asarray(sweep_order(graph))
        assert order.shape == (2, graph.n_segments) and order.dtype == np.int32
        for row in order:
            np.testing.assert_array_equal(np.sort(row), np.arange(graph.n_segments))


@pytest.mark.parametrize("seed", SEEDS)
def test_distances__exact_whatever_the_sweep_order(seed):
    # The order only changes how fast the sweeps converge, never the result:
    # cached, identity and random orders all give networkx's distances.
    graph = random_graph(seed)
    n = graph.n_segments
    rng = np.random.default_rng(seed)
    sources = jnp.arange(n, dtype=jnp.int32)
    ref = ref_rows(reference_graph(graph), range(n))
    orders = (
        sweep_order(graph),
        jnp.stack([jnp.arange(n), jnp.arange(n)[::-1]]).astype(jnp.int32),
        jnp.asarray(np.stack([rng.permutation(n), rng.permutation(n)]), jnp.int32),
    )
    for order in orders:
        assert_dist_close(distances(graph, sources, order=order), ref)
        assert_dist_close(distances(graph, sources, reverse=True, order=order), ref.T)


def test_distances__exact_on_a_long_grid_and_a_disconnected_part():
    # A 12 x 12 two-way street grid (many sweeps' worth of hops) plus a separate
    # one-way ring that no root of the sweep order reaches.
    g = nx.DiGraph()
    rng = np.random.default_rng(7)
    k = 12
    seg = {}
    for x in range(k):
        for y in range(k):
            for dx, dy in ((1, 0), (0, 1), (-1, 0), (0, -1)):
                if 0 <= x + dx < k and 0 <= y + dy < k:
                    seg[(x, y, x + dx, y + dy)] = len(seg)
    for i in range(len(seg) + 5):
        g.add_node(i, length=float(np.round(rng.uniform(20.0, 200.0), 2)))
    for (x0, y0, x1, y1), a in seg.items():
        for (u0, v0, u1, v1), b in seg.items():
            if (u0, v0) == (x1, y1) and (u1, v1) != (x0, y0):
                g.add_edge(a, b)
    ring = list(range(len(seg), len(seg) + 5))
    g.add_edges_from(zip(ring, ring[1:] + ring[:1]))
    graph = RoadGraph.from_networkx(g)
    sources = np.array([0, 5, len(seg) // 2, len(seg) - 1, ring[0], ring[3]])
    ref = ref_rows(reference_graph(graph), sources)
    fn = jax.jit(functools.partial(routing.distances_mm, width=4))
    mm = np.asarray(fn(graph, jnp.asarray(sources, jnp.int32)))
    mine = np.where(mm >= routing.UNREACHABLE_MM, np.inf, mm / 1000.0)
    assert_dist_close(mine, ref, atol=1.5e-3)
    np.testing.assert_array_equal(mine[np.isfinite(ref)], np.round(ref[np.isfinite(ref)] * 1000) / 1000)


def _solve_mm(graph: RoadGraph, sources, *, reverse: bool, early_exit: bool) -> np.ndarray:
    """``(n, S)`` int32 mm from the sweep solver itself, with its early exit forced on or off."""
    width = max(routing.max_degree(graph), routing.max_degree(graph, reverse=True))
    table, w, _ = routing._relax_table(graph, width, reverse)
    order = routing.sweep_order(graph, width=width)
    d0 = routing._init(graph.n_segments, jnp.asarray(sources, jnp.int32))
    return np.asarray(routing._sweep_solve(table, w, d0, order, early_exit=early_exit))


@pytest.mark.parametrize("case", ["random0", "random1", "colorado"])
def test_distances__early_exit_gives_the_same_exact_distances(case, colorado_network):
    # The early exit (on by default for graphs above 4096 segments only) stops at the first sweep that
    # lowers nothing; the integer distances must be identical to the full schedules' and to networkx's.
    graph = colorado_network.graph if case == "colorado" else random_graph(int(case[-1]))
    rng = np.random.default_rng(3)
    sources = rng.choice(graph.n_segments, min(16, graph.n_segments), replace=False)
    ref = reference_graph(graph)
    for reverse in (False, True):
        on = _solve_mm(graph, sources, reverse=reverse, early_exit=True)
        off = _solve_mm(graph, sources, reverse=reverse, early_exit=False)
        np.testing.assert_array_equal(on, off)
        mine = np.where(on >= routing.UNREACHABLE_MM, np.inf, on / 1000.0).T
        # distances *to* the sources are networkx's from them on the reversed graph (arc weights unchanged)
        assert_dist_close(mine, ref_rows(ref.reverse(copy=True) if reverse else ref, sources))


def test_score_tasks__cached_order_gives_identical_scores(colorado_network):
    graph = colorado_network.graph
    cur, sh, dst = _pairs(graph, 11)
    order = sweep_order(graph)
    a = score_tasks(graph, cur, sh, dst, None)
    b = score_tasks(graph, cur, sh, dst, None, order=order)
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert np.isfinite(np.asarray(a)).sum() > 5


def test_select_routes__out_of_range_segments_never_selected_and_shapes_checked():
    scores = jnp.array([[1.0], [2.0], [3.0]])
    shortage = jnp.array([[9], [-1], [0]], jnp.int32)
    a = routing.select_routes(scores, shortage, jnp.array([2, 0, 0, 2], jnp.int32))
    np.testing.assert_array_equal(np.asarray(a.selected[:, 0]), [False, False, True])
    np.testing.assert_array_equal(np.asarray(a.shortage), [-1, -1, 0])
    with pytest.raises(ValueError, match="must both be"):
        routing.select_routes(jnp.ones((1, 2)), jnp.zeros((1, 1), jnp.int32), jnp.ones(4, jnp.int32))


def test_distances__a_width_that_would_drop_arcs_is_refused():
    g = RoadGraph.from_arrays([0, 1, 0, 3], [1, 2, 3, 2], [100.0, 50.0, 75.0, 20.0])
    with pytest.raises(ValueError, match="width 1 is below the graph's largest in-degree 2"):
        routing.distances(g, jnp.array([0]), width=1)
    assert float(routing.distances(g, jnp.array([0]), width=2)[0, 2]) == pytest.approx(95.0)
