"""Propagation forecaster against numpy.linalg.lstsq and a numpy rollout."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tests.graphs import WIDTH, random_graph
from mtjax import RoadGraph, predecessor_table, propagation

_fit = jax.jit(propagation.fit, static_argnames=("self_loop", "ridge", "width", "chunk", "observed_inputs", "huber",
                                                 "iterations", "buckets"))


@pytest.fixture
def fit():
    """Jitted fit with a traced graph, by in-degree buckets (the "wide" layout is compared below)."""

    def run(graph, *args, **kw):
        kw["buckets"] = propagation.degree_buckets(graph, kw.get("width"))
        return _fit(graph, *args, **kw)

    return run
rollout = jax.jit(propagation.rollout, static_argnames=("horizon",))


def simulate(graph: RoadGraph, seed: int, runs: int = 2, steps: int = 150, features: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    n = graph.n_segments
    s, r = np.asarray(graph.senders), np.asarray(graph.receivers)
    w = rng.uniform(0.05, 0.3, (s.size, features))
    a_self = rng.uniform(0.2, 0.5, (n, features))
    c = rng.uniform(0.0, 0.2, (n, features))
    x = np.zeros((runs, steps, n, features))
    x[:, 0] = rng.uniform(0, 1, (runs, n, features))
    for t in range(steps - 1):
        flow = np.zeros((runs, n, features))
        np.add.at(flow, (slice(None), r), w[None] * x[:, t][:, s])
        x[:, t + 1] = np.clip(a_self * x[:, t] + 0.4 * flow + c + rng.normal(0, 0.05, (runs, n, features)), 0, 2)
    return x.astype(np.float32)


def ref_fit(graph, x, mask, self_loop=True):
    """numpy.linalg.lstsq per segment and feature; returns (self, alpha per arc, intercept)."""
    runs, t, n, f = x.shape
    pred, pm = predecessor_table(graph)
    s, r = np.asarray(graph.senders), np.asarray(graph.receivers)
    alpha = np.zeros((s.size, f))
    self_w, icpt = np.zeros((n, f)), np.zeros((n, f))
    for e in range(n):
        preds = pred[e][pm[e]].tolist()
        cols = ([e] if self_loop else []) + preds
        xin = x[:, :-1].reshape(-1, n, f)
        yout = x[:, 1:].reshape(-1, n, f)
        ok = mask[:, 1:].reshape(-1, n)[:, e] & mask[:, :-1].reshape(-1, n)[:, cols].all(1)
        for k in range(f):
            design = np.concatenate([xin[ok][:, cols, k], np.ones((ok.sum(), 1))], axis=1).astype(np.float64)
            coef = np.linalg.lstsq(design, yout[ok][:, e, k], rcond=None)[0]
            icpt[e, k] = coef[-1]
            if self_loop:
                self_w[e, k] = coef[0]
            for j, q in enumerate(preds):
                arc = np.flatnonzero((s == q) & (r == e))[0]
                alpha[arc, k] = coef[j + (1 if self_loop else 0)]
    return self_w, alpha, icpt


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fit__matches_numpy_lstsq_with_mask(seed, fit):
    graph = random_graph(seed)
    x = simulate(graph, seed)
    mask = np.random.default_rng(seed).random(x.shape[:3]) > 0.1
    params = fit(graph, x[..., 0], mask, width=WIDTH, chunk=64)
    self_w, alpha, icpt = ref_fit(graph, x, mask)
    np.testing.assert_allclose(np.asarray(params.self_weight), self_w, atol=2e-3)
    np.testing.assert_allclose(np.asarray(propagation.arc_weights(params, graph)), alpha, atol=2e-3)
    np.testing.assert_allclose(np.asarray(params.intercept), icpt, atol=2e-3)


def test_fit__multi_feature_and_no_self_term(fit):
    graph = random_graph(0)
    x = simulate(graph, 5, features=2)
    mask = np.ones(x.shape[:3], bool)
    params = fit(graph, x, mask, self_loop=False, width=WIDTH)
    self_w, alpha, icpt = ref_fit(graph, x, mask, self_loop=False)
    assert propagation.arc_weights(params, graph).shape == (graph.n_arcs, 2) and float(jnp.abs(params.self_weight).max()) == 0.0
    np.testing.assert_allclose(np.asarray(propagation.arc_weights(params, graph)), alpha, atol=2e-3)
    np.testing.assert_allclose(np.asarray(params.intercept), icpt, atol=2e-3)


def test_fit__rank_deficient_and_unobserved_segments_stay_finite(fit):
    graph = random_graph(1)
    x = simulate(graph, 1)
    x[:, :, 3] = 0.25  # constant segment: its self column is collinear with the intercept
    mask = np.ones(x.shape[:3], bool)
    mask[:, :, 5] = False  # never observed
    params = fit(graph, x[..., 0], mask, width=WIDTH)
    for leaf in params:
        assert np.all(np.isfinite(np.asarray(leaf, np.float64)))
    assert int(params.n_obs[5]) == 0 and float(params.intercept[5, 0]) == 0.0
    # no data: the segment holds its value (CONST), it does not fall to 0
    assert float(params.self_weight[5, 0]) == 1.0 and float(jnp.abs(params.weight[5]).max()) == 0.0
    y = propagation.predict(params, graph, jnp.asarray(x[0, 10, :, 0]))
    assert np.all(np.isfinite(np.asarray(y)))


def test_fit__colorado_reaches_lstsq_residual(colorado_network, fit):
    graph = colorado_network.graph
    x = simulate(graph, 0, runs=1, steps=120)
    mask = np.ones(x.shape[:3], bool)
    params = fit(graph, x[..., 0], mask, width=4)
    self_w, alpha, icpt = ref_fit(graph, x, mask)
    pred, pm = predecessor_table(graph, pad_to=params.neighbours.shape[1])
    s, r = np.asarray(graph.senders), np.asarray(graph.receivers)
    weight = np.zeros(params.weight.shape, np.float32)
    for arc, (a, b) in enumerate(zip(s, r)):
        weight[b, np.flatnonzero(pm[b] & (pred[b] == a))[0]] = alpha[arc]
    ref = params._replace(weight=jnp.asarray(weight), self_weight=jnp.asarray(self_w, jnp.float32), intercept=jnp.asarray(icpt, jnp.float32))
    xin, yout = jnp.asarray(x[0, :-1, :, 0]), x[0, 1:, :, 0]
    step = jax.jit(jax.vmap(propagation.predict, in_axes=(None, None, 0)))
    rss = float(np.sum((np.asarray(step(params, graph, xin)) - yout) ** 2))
    rss_ref = float(np.sum((np.asarray(step(ref, graph, xin)) - yout) ** 2))
    assert rss <= rss_ref * (1 + 1e-3)


def ref_rollout(params, graph, x0, horizon):
    s, r = np.asarray(graph.senders), np.asarray(graph.receivers)
    alpha, sw, c = (
        np.asarray(a, np.float64)[:, 0] for a in (propagation.arc_weights(params, graph), params.self_weight, params.intercept)
    )
    x, out = np.asarray(x0, np.float64), []
    for _ in range(horizon):
        flow = np.zeros_like(x)
        np.add.at(flow, r, alpha * x[s])
        x = sw * x + flow + c
        out.append(x)
    return np.stack(out)


def test_rollout__matches_numpy_loop_and_vmap_matches_batched(fit):
    graph = random_graph(2)
    x = simulate(graph, 2)
    params = fit(graph, x[..., 0], width=WIDTH)
    starts = jnp.asarray(x[0, :4, :, 0])
    ys = rollout(params, graph, starts[0], horizon=100)
    np.testing.assert_allclose(np.asarray(ys), ref_rollout(params, graph, starts[0], 100), atol=1e-4)
    batched = jax.jit(propagation.rollout_many, static_argnames=("horizon",))(params, graph, starts.T, horizon=100)
    batched = jnp.transpose(batched, (2, 0, 1))  # (H, n, B) -> (B, H, n)
    vm = jax.jit(jax.vmap(functools.partial(propagation.rollout, horizon=100), in_axes=(None, None, 0)))(params, graph, starts)
    np.testing.assert_allclose(np.asarray(batched), np.asarray(vm), atol=1e-5)
    for i in range(4):
        np.testing.assert_allclose(np.asarray(vm[i]), np.asarray(rollout(params, graph, starts[i], horizon=100)), atol=1e-5)


@pytest.mark.parametrize("batch", [4, 32])  # the repeated and the broadcast coefficient layouts of rollout_many
@pytest.mark.parametrize("features", [1, 2])
def test_rollout_many__each_coefficient_layout_matches_rollout_and_numpy(fit, batch, features):
    assert (batch >= propagation._BROADCAST_BATCH) == (batch == 32)
    graph = random_graph(3)
    x = simulate(graph, 3, features=features)
    params = fit(graph, x, width=WIDTH)
    starts = jnp.asarray(np.random.default_rng(batch).uniform(0, 1, (batch, graph.n_segments, features)), jnp.float32)
    many = jax.jit(propagation.rollout_many, static_argnames=("horizon",))
    out = many(params, graph, jnp.transpose(starts, (1, 2, 0)), horizon=60)  # (H, n, F, B)
    assert out.shape == (60, graph.n_segments, features, batch)
    vm = jax.jit(jax.vmap(functools.partial(propagation.rollout, horizon=60), in_axes=(None, None, 0)))(params, graph, starts)
    np.testing.assert_allclose(np.asarray(jnp.transpose(out, (3, 0, 1, 2))), np.asarray(vm), atol=1e-5)
    for f in range(features):  # each feature is its own propagation (no mixing across features)
        one = propagation.PropagationParams(params.neighbours, params.weight[..., f:f + 1], params.self_weight[:, f:f + 1],
                                            params.intercept[:, f:f + 1], params.n_obs)  # fmt: skip
        np.testing.assert_allclose(np.asarray(out[:, :, f, 0]), ref_rollout(one, graph, starts[0, :, f], 60), atol=1e-4)
    if features == 1:  # the (n, B) form without a feature axis gives the same numbers
        flat = many(params, graph, starts[..., 0].T, horizon=60)
        np.testing.assert_array_equal(np.asarray(flat), np.asarray(out[:, :, 0, :]))


def test_save_load__roundtrip(tmp_path, fit):
    graph = random_graph(0)
    params = fit(graph, simulate(graph, 0)[..., 0], width=WIDTH)
    propagation.save(tmp_path / "p.npz", params)
    back = propagation.load(tmp_path / "p.npz", graph)
    for a, b in zip(params, back):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError):
        propagation.load(tmp_path / "p.npz", RoadGraph.from_arrays([0], [1], [1.0, 1.0, 1.0]))
    arrays = {k: np.asarray(v) for k, v in params._asdict().items()}
    arrays["weight"] = np.full_like(arrays["weight"], np.nan)
    np.savez(tmp_path / "nan.npz", **arrays)
    with pytest.raises(ValueError, match="not finite .* in weight"):
        propagation.load(tmp_path / "nan.npz", graph)


def test_propagation__jitted_entry_points_trace_once_per_shape():
    graph = random_graph(0)
    traces = {"fit": 0, "rollout": 0}

    def f(graph, series):
        traces["fit"] += 1
        return propagation.fit(graph, series, width=WIDTH)

    def g(params, graph, x0):
        traces["rollout"] += 1
        return propagation.rollout(params, graph, x0, 10)

    jf, jg = jax.jit(f), jax.jit(g)
    for s in range(3):
        x = simulate(graph, s)[..., 0]
        jg(jf(graph, x), graph, jnp.asarray(x[0, 0]))
    assert traces == {"fit": 1, "rollout": 1}


def test_fit__target_only_mask_matches_numpy_lstsq(fit):
    graph = random_graph(3)
    x = simulate(graph, 3)
    mask = np.random.default_rng(3).random(x.shape[:3]) > 0.3
    params = fit(graph, x[..., 0], mask, width=WIDTH, observed_inputs=False)
    # Reference: rows kept where the target is observed, inputs taken as given.
    self_w, alpha, icpt = ref_fit_target_only(graph, x, mask)
    np.testing.assert_allclose(np.asarray(params.self_weight), self_w, atol=2e-3)
    np.testing.assert_allclose(np.asarray(propagation.arc_weights(params, graph)), alpha, atol=2e-3)
    np.testing.assert_allclose(np.asarray(params.intercept), icpt, atol=2e-3)


def ref_fit_target_only(graph, x, mask):
    runs, t, n, f = x.shape
    pred, pm = predecessor_table(graph)
    s, r = np.asarray(graph.senders), np.asarray(graph.receivers)
    alpha, self_w, icpt = np.zeros((s.size, f)), np.zeros((n, f)), np.zeros((n, f))
    xin, yout = x[:, :-1].reshape(-1, n, f), x[:, 1:].reshape(-1, n, f)
    for e in range(n):
        preds = pred[e][pm[e]].tolist()
        ok = mask[:, 1:].reshape(-1, n)[:, e]
        design = np.concatenate([xin[ok][:, [e] + preds, 0], np.ones((ok.sum(), 1))], axis=1).astype(np.float64)
        coef = np.linalg.lstsq(design, yout[ok][:, e, 0], rcond=None)[0]
        self_w[e, 0], icpt[e, 0] = coef[0], coef[-1]
        for j, q in enumerate(preds):
            alpha[np.flatnonzero((s == q) & (r == e))[0], 0] = coef[j + 1]
    return self_w, alpha, icpt


def test_fit__huber_matches_numpy_irls(fit):
    graph = random_graph(4)
    x = simulate(graph, 4)
    rng = np.random.default_rng(4)
    hit = rng.random(x.shape) < 0.03
    x[hit] += rng.choice([-1.0, 1.0], hit.sum())  # rare jumps, as in a crowdsensed estimate
    delta, iters = 0.05, 4
    params = fit(graph, x[..., 0], width=WIDTH, huber=delta, iterations=iters)
    pred, pm = predecessor_table(graph)
    s, r = np.asarray(graph.senders), np.asarray(graph.receivers)
    n = graph.n_segments
    xin, yout = x[:, :-1, :, 0].reshape(-1, n), x[:, 1:, :, 0].reshape(-1, n)
    alpha = np.zeros(s.size)
    for e in range(n):
        preds = pred[e][pm[e]].tolist()
        z = np.concatenate([xin[:, [e] + preds], np.ones((xin.shape[0], 1))], axis=1).astype(np.float64)
        y = yout[:, e].astype(np.float64)
        w = np.ones_like(y)
        for it in range(iters + 1):
            coef = np.linalg.solve((z * w[:, None]).T @ z, (z * w[:, None]).T @ y)
            w = np.minimum(1.0, delta / np.maximum(np.abs(y - z @ coef), 1e-12))
        np.testing.assert_allclose(float(params.self_weight[e, 0]), coef[0], atol=3e-3)
        np.testing.assert_allclose(float(params.intercept[e, 0]), coef[-1], atol=3e-3)
        for j, q in enumerate(preds):
            alpha[np.flatnonzero((s == q) & (r == e))[0]] = coef[j + 1]
    np.testing.assert_allclose(np.asarray(propagation.arc_weights(params, graph))[:, 0], alpha, atol=3e-3)


def test_fit__the_huber_threshold_is_an_argument_one_compilation_serves_every_value():
    graph = random_graph(5)
    x = jnp.asarray(simulate(graph, 5)[..., 0])
    buckets = propagation.degree_buckets(graph, WIDTH)
    traced = jax.jit(lambda g, series, h: propagation.fit(g, series, width=WIDTH, buckets=buckets, huber=h,
                                                          iterations=2))
    a, b = traced(graph, x, 0.05), traced(graph, x, 0.2)
    assert traced._cache_size() == 1  # a threshold from the data's spread does not compile per dataset
    for got, delta in ((a, 0.05), (b, 0.2)):  # the same numbers as the threshold given as a constant
        want = propagation.fit(graph, x, width=WIDTH, huber=delta, iterations=2)
        np.testing.assert_allclose(np.asarray(got.self_weight), np.asarray(want.self_weight), rtol=1e-5, atol=1e-6)
    assert not np.allclose(np.asarray(a.self_weight), np.asarray(b.self_weight))  # and the threshold is read


@pytest.mark.parametrize("bad", [0.0, -0.1, float("nan"), float("inf")])
def test_fit__a_huber_threshold_that_is_not_positive_is_a_clear_error(bad):
    graph = random_graph(5)
    with pytest.raises(ValueError, match="huber must be a positive finite number"):
        propagation.fit(graph, simulate(graph, 5)[..., 0], width=WIDTH, huber=bad)


@pytest.mark.parametrize("options", [{"self_loop": False}, {"huber": 0.05, "iterations": 2, "observed_inputs": False}])
def test_fit__buckets_match_the_wide_layout(options):
    graph = random_graph(2, n=16, m=30)  # small: the wide layout compiles every moment pair of WIDTH slots
    features = 2 if "huber" not in options else 1  # two features (and no self term), or Huber on a target-only mask
    x = simulate(graph, 2, features=features)
    x = x[..., 0] if features == 1 else x
    mask = np.random.default_rng(2).random(x.shape[:3]) > 0.2
    width = propagation.max_degree(graph)
    wide = _fit(graph, x, mask, width=width, **options)  # traced graph, no buckets: every segment `width` slots
    own = propagation.fit(graph, x, mask, width=width, chunk=37, **options)  # concrete: buckets computed here
    for a, b in zip(wide, own):
        np.testing.assert_allclose(np.asarray(a, np.float64), np.asarray(b, np.float64), atol=2e-4)


def test_fit__nan_counts_as_unobserved():
    graph = random_graph(2)
    x = simulate(graph, 2)[..., 0]
    mask = np.random.default_rng(2).random(x.shape) > 0.2
    holes = np.where(mask, x, np.nan)
    for a, b in zip(propagation.fit(graph, x, mask, width=WIDTH), propagation.fit(graph, holes, mask, width=WIDTH)):
        np.testing.assert_allclose(np.asarray(a, np.float64), np.asarray(b, np.float64), atol=2e-4)


def test_fit__a_non_finite_feature_makes_the_whole_entry_unobserved():
    graph = random_graph(5)
    x = simulate(graph, 5, features=2)
    rng = np.random.default_rng(5)
    mask = rng.random(x.shape[:3]) > 0.2
    hole = mask & (rng.random(x.shape[:3]) < 0.1)  # observed by the mask, but one feature is NaN or inf
    bad = x.copy()
    bad[..., 1] = np.where(hole, rng.choice([np.nan, np.inf], hole.shape), bad[..., 1])
    ref = propagation.fit(graph, x, mask & ~hole, width=WIDTH, chunk=37)
    for a, b in zip(ref, propagation.fit(graph, bad, mask, width=WIDTH, chunk=37)):
        np.testing.assert_allclose(np.asarray(a, np.float64), np.asarray(b, np.float64), atol=2e-4)


def test_fit__wrong_buckets_for_a_concrete_graph_are_refused():
    graph = random_graph(0)
    x = simulate(graph, 0)[..., 0]
    counts = list(propagation.degree_buckets(graph, WIDTH))
    counts[0], counts[-1] = counts[0] + 1, counts[-1] - 1
    with pytest.raises(ValueError, match="do not match"):
        propagation.fit(graph, x, width=WIDTH, buckets=tuple(counts))
    with pytest.raises(ValueError, match="traced"):
        jax.jit(lambda g: propagation.degree_buckets(g, WIDTH))(graph)


def test_fit__without_mask_a_nan_is_unobserved_and_bad_shapes_are_named():
    """mask=None: a NaN or inf counts as unobserved (as the docstring says), not as a NaN in the parameters."""
    graph = RoadGraph.from_arrays([0, 1, 0, 3], [1, 2, 3, 2], [100.0, 50.0, 75.0, 20.0])
    x = simulate(graph, 4)[..., 0]
    bad = x.copy()
    bad[0, 3, 1] = np.nan
    bad[1, 7, 2] = np.inf
    nomask = propagation.fit(graph, bad)
    masked = propagation.fit(graph, np.nan_to_num(bad, posinf=0.0), np.isfinite(bad))
    for a, b in zip(nomask, masked):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert np.isfinite(np.asarray(nomask.intercept)).all() and int(nomask.n_obs.sum()) < int(propagation.fit(graph, x).n_obs.sum())
    with pytest.raises(ValueError, match="width 1 is below the graph's largest in-degree 2"):
        propagation.fit(graph, x, width=1)
    other = RoadGraph.from_arrays([0, 1], [1, 2], [1.0, 1.0, 1.0, 1.0, 1.0])
    with pytest.raises(ValueError, match="params are for 4 segments, graph has 5"):
        propagation.rollout(nomask, other, jnp.ones(5), 2)
    with pytest.raises(ValueError, match="x0 has 3 segments"):
        propagation.rollout_many(nomask, graph, jnp.ones((3, 2)), 2)
    with pytest.raises(ValueError, match=r"not \(n,\) or \(n, F\)"):
        propagation.predict(nomask, graph, jnp.ones((4, 2)))
