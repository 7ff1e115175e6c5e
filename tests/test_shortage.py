"""Shortage detection and task generation against plain numpy / networkx references."""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import networkx as nx
import numpy as np
import pytest

from tests.graphs import WIDTH, random_graph
from mtjax import shortage


def state(seed: int, n: int):
    rng = np.random.default_rng(seed)
    p = rng.uniform(0, 1, n).astype(np.float32)
    n_e = rng.integers(1, 30, n).astype(np.float32)
    obs = rng.random(n) < 0.8
    return p, n_e, obs


detect = jax.jit(shortage.detect)
make_tasks = jax.jit(shortage.make_tasks, static_argnames=("max_tasks", "hops", "width"))


def ref_tasks(graph, p, n_e, obs, p_target, lam, hops):
    g = graph.to_networkx()
    short = obs & (p < p_target - lam)
    out = set()
    for e in np.flatnonzero(short):
        demand = math.ceil((p_target - p[e]) * n_e[e] - 1e-4)
        if demand <= 0:
            continue
        up = nx.single_source_shortest_path_length(g.reverse(copy=False), int(e), cutoff=hops)
        for q, h in up.items():
            if q != e and obs[q] and p[q] > p_target:
                out.add((int(e), int(q), int(h), demand))
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_detect__matches_numpy(seed):
    p, n_e, obs = state(seed, 40)
    det = detect(p, n_e, obs, 0.5, 0.05)
    idx = np.where(obs, np.maximum(0, 0.5 - p), 0)
    short = obs & (p < 0.45)
    dem = np.where(short, np.ceil((0.5 - p.astype(np.float64)) * n_e - 1e-4), 0)
    np.testing.assert_allclose(np.asarray(det.index), idx, atol=1e-7)
    np.testing.assert_array_equal(np.asarray(det.is_shortage), short)
    np.testing.assert_array_equal(np.asarray(det.demand), dem)
    np.testing.assert_array_equal(np.asarray(det.surplus), obs & (p > 0.5))


def test_detect__exact_demand_is_not_rounded_up_and_masked_segments_are_inert():
    det = detect(jnp.array([0.1, 0.0, 0.3]), jnp.array([10.0, 0.0, 5.0]), jnp.array([True, False, True]), 0.3, 0.05)
    assert np.asarray(det.demand).tolist() == [2, 0, 0]
    assert np.asarray(det.index).tolist()[1:] == [0.0, 0.0] and not bool(det.is_shortage[1])


@pytest.mark.parametrize("hops", [1, 2])
@pytest.mark.parametrize("seed", [0, 1])
def test_make_tasks__matches_networkx_reference(seed, hops):
    graph = random_graph(seed)
    p, n_e, obs = state(seed + 10, graph.n_segments)
    det = detect(p, n_e, obs, 0.5, 0.05)
    tasks = make_tasks(graph, det, max_tasks=256, hops=hops, width=WIDTH)
    valid = np.asarray(tasks.valid)
    got = {
        (int(e), int(q), int(h), int(d))
        for e, q, h, d, v in zip(tasks.shortage, tasks.source, tasks.hops, tasks.demand, valid)
        if v
    }
    assert got == ref_tasks(graph, p, n_e, obs, 0.5, 0.05, hops)
    assert not bool(tasks.overflow) and len(got) == valid.sum() > 0
    idx = np.asarray(det.index)[np.asarray(tasks.shortage)[valid]]
    assert np.all(np.diff(idx) <= 0)  # largest shortage first


def test_make_tasks__budget_overflow_keeps_worst_shortages():
    graph = random_graph(0)
    p, n_e, obs = state(10, graph.n_segments)
    det = detect(p, n_e, obs, 0.5, 0.05)
    full = make_tasks(graph, det, max_tasks=256, width=WIDTH)
    small = make_tasks(graph, det, max_tasks=2, width=WIDTH)
    assert bool(small.overflow) and int(small.valid.sum()) == 2
    assert np.asarray(small.shortage).tolist() == np.asarray(full.shortage)[:2].tolist()


def test_make_tasks__no_shortage_gives_no_tasks(colorado_network):
    graph = colorado_network.graph
    n = graph.n_segments
    det = detect(jnp.full((n,), 0.6), jnp.ones((n,)), jnp.ones((n,), bool), 0.5, 0.05)
    tasks = jax.jit(functools.partial(shortage.make_tasks, max_tasks=64, width=4))(graph, det)
    assert not bool(tasks.valid.any()) and not bool(tasks.overflow)
    task, valid, overflow = shortage.tasks_per_rv(tasks, jnp.arange(16), jnp.ones(16, bool), max_per_rv=4)
    assert not bool(valid.any()) and not bool(overflow)


def test_make_tasks__on_colorado_matches_reference(colorado_network):
    graph = colorado_network.graph
    p, n_e, obs = state(3, graph.n_segments)
    det = detect(p, n_e, obs, 0.5, 0.05)
    tasks = jax.jit(functools.partial(shortage.make_tasks, max_tasks=1024, width=4))(graph, det)
    got = {
        (int(e), int(q), int(h), int(d))
        for e, q, h, d, v in zip(tasks.shortage, tasks.source, tasks.hops, tasks.demand, tasks.valid)
        if v
    }
    assert got == ref_tasks(graph, p, n_e, obs, 0.5, 0.05, 1)


@pytest.mark.parametrize("hops", [1, 3])
@pytest.mark.parametrize("which", ["random", "colorado"])
def test_make_tasks__precomputed_upstream_table_gives_the_same_tasks(which, hops, request):
    graph = random_graph(2) if which == "random" else request.getfixturevalue("colorado_network").graph
    width = shortage.max_degree(graph)
    table = shortage.upstream_table(graph, hops=hops, width=width)
    ref_up = nx.reverse(graph.to_networkx(), copy=False)
    for e in range(0, graph.n_segments, max(1, graph.n_segments // 40)):  # the table against networkx
        want = {q: h for q, h in nx.single_source_shortest_path_length(ref_up, e, cutoff=hops).items() if q != e}
        ok = np.asarray(table.valid[e])
        assert dict(zip(np.asarray(table.segment[e])[ok].tolist(), np.asarray(table.hop[e])[ok].tolist())) == want
    for seed in range(3):
        p, n_e, obs = state(20 + seed, graph.n_segments)
        det = detect(p, n_e, obs, 0.5, 0.05)
        built = make_tasks(graph, det, max_tasks=512, hops=hops, width=width)
        given = jax.jit(functools.partial(shortage.make_tasks, max_tasks=512))(graph, det, upstream=table)
        for a, b in zip(built, given):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        assert int(given.valid.sum()) > 0
    assert table.segment.shape[1] < width + width**2 + width**3 or hops == 1


def test_tasks_per_rv__brute_force():
    graph = random_graph(1)
    p, n_e, obs = state(11, graph.n_segments)
    tasks = make_tasks(graph, detect(p, n_e, obs, 0.5, 0.05), max_tasks=64, width=WIDTH)
    rv_seg = jnp.asarray(np.random.default_rng(0).integers(-1, graph.n_segments, 50), jnp.int32)
    rv_valid = jnp.arange(50) < 45
    task, valid, overflow = jax.jit(functools.partial(shortage.tasks_per_rv, max_per_rv=8))(tasks, rv_seg, rv_valid)
    assert not bool(overflow)
    src, tv = np.asarray(tasks.source), np.asarray(tasks.valid)
    for v in range(50):
        want = [i for i in range(64) if tv[i] and src[i] == int(rv_seg[v])] if v < 45 and int(rv_seg[v]) >= 0 else []
        assert np.asarray(task[v])[np.asarray(valid[v])].tolist() == want


def test_detect_horizon__mean_over_rollout():
    rng = np.random.default_rng(0)
    p_h = rng.uniform(0, 1, (100, 30)).astype(np.float32)
    det = jax.jit(shortage.detect_horizon)(p_h, jnp.full((30,), 10.0), jnp.ones(30, bool), 0.5, 0.05)
    ref = shortage.detect(p_h.mean(0), jnp.full((30,), 10.0), jnp.ones(30, bool), 0.5, 0.05)
    for a, b in zip(det, ref):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-6)


def test_detect__vmap_over_traced_target_and_lambda_matches_loop():
    p, n_e, obs = state(0, 40)
    targets, lams = jnp.array([0.3, 0.5, 0.7]), jnp.array([0.0, 0.05, 0.1])
    got = jax.jit(jax.vmap(shortage.detect, in_axes=(None, None, None, 0, 0)))(p, n_e, obs, targets, lams)
    for i in range(3):
        one = detect(p, n_e, obs, targets[i], lams[i])
        for a, b in zip(one, got):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[i])


def test_shortage__jitted_entry_points_trace_once_per_shape():
    graph = random_graph(2)
    traces = []

    def f(graph, p, n_e, obs, target, lam):
        traces.append(1)
        return shortage.make_tasks(graph, shortage.detect(p, n_e, obs, target, lam), max_tasks=64, width=WIDTH)

    jf = jax.jit(f)
    for s in range(3):
        p, n_e, obs = state(s, graph.n_segments)
        jf(graph, p, n_e, obs, 0.4 + 0.1 * s, 0.05)
    jf(random_graph(3), p, n_e, obs, 0.5, 0.05)  # same shapes, new topology: no retrace
    assert len(traces) == 1


# ------------------------------------------------------------- tasks aimed at the control, donors by detour budget
within = jax.jit(shortage.make_tasks_within, static_argnames=("max_tasks",))


def ref_within(graph, p, n_e, obs, p_target, lam, approach, budget_m, other=0.1):
    """networkx reference: every (shortage, surplus donor within budget) pair, with its sort key."""
    g = graph.to_networkx()
    length = np.asarray(graph.length, float)
    for u, v in g.edges:
        g[u][v]["w"] = length[v]  # the target's length counts, the source's does not
    short = obs & (p < p_target - lam)
    rows = []
    for e in np.flatnonzero(short):
        demand = math.ceil((p_target - p[e]) * n_e[e] - 1e-4)
        if demand <= 0:
            continue
        weight = (1.0 + n_e[e]) if approach[e] else other
        dist = nx.single_source_dijkstra_path_length(g.reverse(copy=True), int(e), weight="w")
        for q, d in dist.items():
            if q != e and obs[q] and p[q] > p_target and d <= budget_m:
                rows.append((-(weight * (p_target - p[e])), d, int(e), int(q)))
    return sorted(rows)


def _within_inputs(graph, seed, budget_m):
    from mtjax import routing

    p, n_e, obs = state(seed, graph.n_segments)
    det = detect(jnp.asarray(p), jnp.asarray(n_e), jnp.asarray(obs), 0.5, 0.05)
    mm = np.asarray(routing.distance_table(graph))
    reach = (mm > 0) & (mm <= budget_m * 1000)
    dist = np.where(mm >= routing.UNREACHABLE_MM, np.inf, mm / 1000.0).astype(np.float32)
    approach = np.random.default_rng(seed + 7).random(graph.n_segments) < 0.3
    return p, n_e, obs, det, reach, dist, approach


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_make_tasks_within__matches_networkx_reference(seed):
    graph = random_graph(seed, 30, 80)
    budget = 700.0
    p, n_e, obs, det, reach, dist, approach = _within_inputs(graph, seed, budget)
    weight = shortage.feed_weight(jnp.asarray(approach), jnp.asarray(n_e))
    t = within(det, jnp.asarray(reach), weight, jnp.asarray(dist), max_tasks=2048)
    ref = ref_within(graph, p, n_e, obs, 0.5, 0.05, approach, budget)
    v = np.asarray(t.valid)
    got = list(zip(np.asarray(t.shortage)[v].tolist(), np.asarray(t.source)[v].tolist()))
    assert sorted(got) == sorted((e, q) for _, _, e, q in ref) and len(ref) > 0
    # the order: weighted index first (approaches by their traffic), then the nearer donor
    keys = {(e, q): (round(k, 5), round(d, 1)) for k, d, e, q in ref}
    ordered = [keys[x] for x in got]
    assert ordered == sorted(ordered)
    assert not bool(t.overflow) and (np.asarray(t.hops) == 0).all()


def test_make_tasks_within__budget_and_weight_zero_exclude(colorado_network):
    graph = colorado_network.graph
    p, n_e, obs, det, reach, dist, approach = _within_inputs(graph, 3, 1500.0)
    w = shortage.feed_weight(jnp.asarray(approach), jnp.asarray(n_e), other=0.0)  # only approaches may be targets
    t = within(det, jnp.asarray(reach), w, jnp.asarray(dist), max_tasks=4096)
    v = np.asarray(t.valid)
    e, q = np.asarray(t.shortage)[v], np.asarray(t.source)[v]
    assert v.any() and approach[e].all() and (dist[q, e] <= 1500.0).all()
    ref = ref_within(graph, p, n_e, obs, 0.5, 0.05, approach, 1500.0, other=0.0)
    ref = [r for r in ref if approach[r[2]]]
    assert sorted(zip(e.tolist(), q.tolist())) == sorted((a, b) for _, _, a, b in ref)[: int(v.sum())] or bool(t.overflow)


def test_make_tasks_within__vmap_over_seeds_matches_loop():
    graph = random_graph(4, 24, 60)
    runs = [_within_inputs(graph, s, 600.0) for s in range(3)]
    reach, dist = jnp.asarray(runs[0][4]), jnp.asarray(runs[0][5])
    dets = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *[r[3] for r in runs])
    ws = jnp.stack([shortage.feed_weight(jnp.asarray(r[6]), jnp.asarray(r[1])) for r in runs])
    batched = jax.vmap(lambda d, w: shortage.make_tasks_within(d, reach, w, dist, max_tasks=512))(dets, ws)
    for k, r in enumerate(runs):
        one = within(r[3], reach, ws[k], dist, max_tasks=512)
        for a, b in zip(one, batched):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[k])


def _tied_detection(seed: int, n: int):
    """A detection whose shortage indices take only 3 values, so the task order is mostly tie-breaks."""
    rng = np.random.default_rng(seed)
    p = rng.choice(np.array([0.1, 0.2, 0.3, 0.7, 0.9], np.float32), n)
    n_e = rng.integers(1, 8, n).astype(np.float32)
    obs = rng.random(n) < 0.8
    return detect(jnp.asarray(p), jnp.asarray(n_e), jnp.asarray(obs), 0.5, 0.05), n_e


def _sorted_reference(ok, keys, max_tasks):
    """numpy: the flat entries where ``ok``, in ``np.lexsort(keys)`` order (last key primary), cut to ``max_tasks``."""
    sel = np.flatnonzero(ok)
    return sel[np.lexsort(tuple(k[sel] for k in keys))][:max_tasks]


def _assert_tasks_are(tasks, want, shortage_of, source_of, demand):
    v = np.asarray(tasks.valid)
    assert int(v.sum()) == want.size and v[: want.size].all()  # the valid rows first, as many as the reference
    np.testing.assert_array_equal(np.asarray(tasks.shortage)[v], shortage_of[want])
    np.testing.assert_array_equal(np.asarray(tasks.source)[v], source_of[want])
    np.testing.assert_array_equal(np.asarray(tasks.demand)[v], demand[shortage_of[want]])
    assert not np.asarray(tasks.shortage)[~v].any() and not np.asarray(tasks.source)[~v].any()


@pytest.mark.parametrize("max_tasks", [3, 40, 4096])
@pytest.mark.parametrize("which", ["random", "colorado"])
def test_make_tasks__top_k_over_the_tie_break_order_equals_a_numpy_full_sort_with_ties(which, max_tasks, request):
    graph = random_graph(5) if which == "random" else request.getfixturevalue("colorado_network").graph
    width = shortage.max_degree(graph)
    table = shortage.upstream_table(graph, hops=3, width=width)
    up, hop, valid = (np.asarray(a) for a in table[:3])
    e = np.broadcast_to(np.arange(graph.n_segments)[:, None], up.shape).reshape(-1)
    up, hop, valid = up.reshape(-1), hop.reshape(-1), valid.reshape(-1)
    fn = jax.jit(functools.partial(shortage.make_tasks, max_tasks=max_tasks))
    for seed in range(3):
        det, _ = _tied_detection(seed, graph.n_segments)
        idx, short, demand, surplus = (np.asarray(a) for a in (det.index, det.is_shortage, det.demand, det.surplus))
        ok = valid & short[e] & (demand[e] > 0) & surplus[up]
        want = _sorted_reference(ok, (up, e, hop, -idx[e]), max_tasks)  # the old in-kernel 4-key sort
        for given in (table, table._replace(order=None)):  # cached order, and built in the call
            got = fn(graph, det, upstream=given)
            _assert_tasks_are(got, want, e, up, demand)
            np.testing.assert_array_equal(np.asarray(got.hops)[np.asarray(got.valid)], hop[want])
        assert want.size > 0 and bool(got.overflow) == (ok.sum() > max_tasks)
    dets = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *[_tied_detection(s, graph.n_segments)[0] for s in range(3)])
    batched = jax.vmap(lambda d: shortage.make_tasks(graph, d, max_tasks=max_tasks, upstream=table))(dets)
    for k in range(3):
        one = fn(graph, jax.tree_util.tree_map(lambda a: a[k], dets), upstream=table)
        for a, b in zip(one, batched):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b)[k])


@pytest.mark.parametrize("max_tasks", [5, 64, 2048])
def test_make_tasks_within__top_k_over_within_order_equals_a_numpy_full_sort_with_ties(max_tasks):
    graph = random_graph(6, 30, 80)
    n = graph.n_segments
    _, _, _, _, reach, dist, approach = _within_inputs(graph, 0, 800.0)
    dist = np.round(dist / 200.0) * 200.0  # many equal donor distances too
    order = shortage.within_order(dist)
    p, e = (a.reshape(-1) for a in np.meshgrid(np.arange(n), np.arange(n), indexing="ij"))  # flat [p, e]
    for seed in range(3):
        det, n_e = _tied_detection(seed, n)
        w = shortage.feed_weight(jnp.asarray(approach), jnp.asarray(np.round(n_e)))
        idx, short, demand, surplus = (np.asarray(a) for a in (det.index, det.is_shortage, det.demand, det.surplus))
        wn = np.asarray(w)
        ok = reach.reshape(-1) & (p != e) & surplus[p] & short[e] & (demand[e] > 0) & (wn[e] > 0)
        key = (wn[e] * idx[e]).astype(np.float32)  # the kernel's float32 product
        want = _sorted_reference(ok, (p, e, dist.reshape(-1), -key), max_tasks)
        for given in (order, None):  # cached order, and built in the call
            got = within(det, jnp.asarray(reach), w, jnp.asarray(dist), max_tasks=max_tasks, order=given)
            _assert_tasks_are(got, want, e, p, demand)
        assert want.size > 0
    with pytest.raises(ValueError, match="distance_m must be"):
        shortage.within_order(np.zeros((3, 4), np.float32))


def test_detect_horizon__shapes_are_checked():
    with pytest.raises(ValueError, match=r"p_e must be a \(H, n\) forecast"):
        shortage.detect_horizon(jnp.array([0.0, 0.1, 0.2, 0.3]), jnp.full(4, 10.0), jnp.ones(4, bool), 0.5)
    with pytest.raises(ValueError, match="H >= 1"):
        shortage.detect_horizon(jnp.zeros((0, 4)), jnp.full(4, 10.0), jnp.ones(4, bool), 0.5)
    with pytest.raises(ValueError, match="observed of shape"):
        shortage.detect_horizon(jnp.zeros((3, 4)), jnp.full(4, 10.0), jnp.ones(5, bool), 0.5)
    d = shortage.detect_horizon(jnp.full((3, 4), 0.2), jnp.full((3, 4), 10.0), jnp.ones((3, 4), bool), 0.5)
    assert d.is_shortage.shape == (4,) and bool(d.is_shortage.all())


# ------------------------------------------------------------- how much of the true deficit an estimate sees
def ref_visibility(tn, tp, tm, en, ep, em, target):
    """Plain numpy, cell by cell."""
    out = dict.fromkeys(shortage.DeficitVisibility._fields, 0.0)
    for idx in np.ndindex(tn.shape):
        if not tm[idx]:
            continue
        n = float(tn[idx])
        r = round(float(tp[idx]) * n)
        d = max(0.0, target * n - r)
        out["vehicle_steps"] += n
        out["deficit"] += d
        whole = d >= 1.0 - 1e-4
        out["deficit_whole"] += d if whole else 0.0
        out["deficit_unobserved"] += 0.0 if em[idx] else d
        out["deficit_no_rv"] += d if r == 0 else 0.0
        out["whole_cells"] += whole
        out["whole_observed"] += whole and bool(em[idx])
        out["whole_seen"] += whole and bool(em[idx]) and (target - float(ep[idx])) * float(en[idx]) >= 1.0 - 1e-4
    return out


def visibility_case(seed: int, shape=(3, 40, 25)):
    rng = np.random.default_rng(seed)
    tn = rng.integers(0, 12, shape).astype(np.float32)
    rv = rng.binomial(tn.astype(int), 0.45)
    tp = np.where(tn > 0, rv / np.maximum(tn, 1), 0.0).astype(np.float32)
    tm = rng.random(shape) < 0.9
    tp[~tm] = np.nan  # masked cells may hold anything
    em = tm & (rv > 0) & (rng.random(shape) < 0.8)
    en = np.where(em, tn + rng.normal(0, 1.5, shape), 0.0).astype(np.float32)
    ep = np.where(em, np.clip(np.nan_to_num(tp) + rng.normal(0, 0.1, shape), 0, 1), 0.0).astype(np.float32)
    return tn, tp, tm, en, ep, em


@pytest.mark.parametrize("seed", [0, 1])
def test_deficit_visibility__matches_numpy_and_vmaps_over_runs(seed):
    tn, tp, tm, en, ep, em = visibility_case(seed)
    target = 0.6
    got = jax.jit(shortage.deficit_visibility)(tn, tp, tm, en, ep, em, target)
    ref = ref_visibility(tn, tp, tm, en, ep, em, target)
    for name in shortage.DeficitVisibility._fields:
        assert float(getattr(got, name)) == pytest.approx(ref[name], rel=1e-5, abs=1e-3), name
    per_run = jax.vmap(shortage.deficit_visibility, in_axes=(0, 0, 0, 0, 0, 0, None))(tn, tp, tm, en, ep, em, target)
    for name in shortage.DeficitVisibility._fields:
        col = np.asarray(getattr(per_run, name))
        assert col.shape == (3,)
        one = ref_visibility(tn[1], tp[1], tm[1], en[1], ep[1], em[1], target)[name]
        assert col[1] == pytest.approx(one, rel=1e-5, abs=1e-3), name
        assert col.sum() == pytest.approx(ref[name], rel=1e-5, abs=1e-3), name
    assert ref["deficit_whole"] > 0 and ref["deficit_unobserved"] > 0 and 0 < ref["whole_seen"] < ref["whole_cells"]


def test_deficit_visibility__hand_computed():
    # segment 0: 10 vehicles, 2 RVs at target 0.5 -> 3 RVs missing, observed, estimate says 4 missing;
    # segment 1: 3 vehicles, no RV -> 1.5 missing, unobserved; segment 2: 4 vehicles, 2 RVs -> none; 3: masked
    tn = np.array([10.0, 3.0, 4.0, 50.0], np.float32)
    tp = np.array([0.2, 0.0, 0.5, np.nan], np.float32)
    tm = np.array([True, True, True, False])
    en, ep, em = np.array([10.0, 0.0, 4.0, 0.0], np.float32), np.array([0.1, 0.0, 0.5, 0.0], np.float32), np.array(
        [True, False, True, False])
    v = shortage.deficit_visibility(tn, tp, tm, en, ep, em, 0.5)
    assert float(v.vehicle_steps) == 17.0 and float(v.deficit) == pytest.approx(4.5)
    assert float(v.deficit_whole) == pytest.approx(4.5) and float(v.deficit_unobserved) == pytest.approx(1.5)
    assert float(v.deficit_no_rv) == pytest.approx(1.5)
    assert (float(v.whole_cells), float(v.whole_observed), float(v.whole_seen)) == (2.0, 1.0, 1.0)
    shares = shortage.visibility_shares({k: float(x) for k, x in v._asdict().items()})
    assert shares["index"] == pytest.approx(4.5 / 17) and shares["whole_share"] == pytest.approx(1.0)
    assert shares["unobserved_share"] == pytest.approx(1.5 / 4.5) and shares["whole_seen_share"] == pytest.approx(0.5)
    empty = shortage.visibility_shares(dict.fromkeys(shortage.DeficitVisibility._fields, 0.0))
    assert all(x is None for x in empty.values())  # nothing to divide: no share, not NaN
