"""Context propagation (junction neighbourhood, self lags, network mean) against numpy and networkx."""

from __future__ import annotations

import dataclasses
import json

import jax
import jax.numpy as jnp
import networkx as nx
import numpy as np
import pytest

from mtjax.forecast import context, models, propagation
from mtjax.forecast import dataset as fds
from mtjax.graph import RoadGraph, junction_neighbourhood, max_degree
from tests.graphs import random_graph


def _reference_neighbourhood(graph: RoadGraph) -> list[set[int]]:
    g = nx.DiGraph()
    g.add_nodes_from(range(graph.n_segments))
    g.add_edges_from(zip(np.asarray(graph.senders).tolist(), np.asarray(graph.receivers).tolist()))
    out = []
    for e in g.nodes:
        near = set(g.predecessors(e)) | set(g.successors(e))
        for v in g.successors(e):
            near |= set(g.predecessors(v))
        out.append(near - {e})
    return out


def _check_table(graph: RoadGraph) -> None:
    table, mask = junction_neighbourhood(graph)
    ref = _reference_neighbourhood(graph)
    assert table.shape == mask.shape and table.shape[0] == graph.n_segments
    assert table.shape[1] == max(1, max(len(s) for s in ref))
    for e, want in enumerate(ref):
        row = table[e][mask[e]]
        assert set(row.tolist()) == want and np.all(np.diff(row) > 0)  # each once, ascending
        assert mask[e, :len(want)].all() and not mask[e, len(want):].any()  # valid first
        assert np.all(table[e][~mask[e]] == e)  # padding is the segment itself


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_junction_neighbourhood__matches_networkx_on_random_graphs(seed):
    _check_table(random_graph(seed))


def test_junction_neighbourhood__matches_networkx_on_colorado_springs(colorado_network):
    _check_table(colorado_network.graph)


def _table(graph: RoadGraph):
    return junction_neighbourhood(graph)


def _features(x_hist: np.ndarray, nb, nbm, lags, use_mean=True) -> np.ndarray:
    """numpy reference regressors ``(n, K)`` for one step: self, neighbours, lags, mean, 1."""
    x = x_hist[-1]
    cols = [x[:, None], np.where(nbm, x[nb], 0.0)]
    cols += [x_hist[-1 - lag][:, None] for lag in lags]
    if use_mean:
        cols.append(np.full((x.size, 1), x.mean()))
    cols.append(np.ones((x.size, 1)))
    return np.concatenate(cols, 1)


def _graph(seed: int) -> RoadGraph:
    """A road-like random graph: 40 segments, 56 arcs (junction neighbourhoods of a few segments)."""
    return random_graph(seed, n=40, m=56)


def _simulate(graph: RoadGraph, seed: int, runs: int = 3, steps: int = 120) -> np.ndarray:
    """A stable context process with noise, so every coefficient is identifiable."""
    rng = np.random.default_rng(seed)
    nb, nbm = _table(graph)
    n = graph.n_segments
    x = np.zeros((runs, steps, n))
    x[:, :6] = rng.uniform(0, 1, (runs, 6, n))
    w = np.where(nbm, rng.uniform(0.02, 0.08, nbm.shape), 0.0)
    for t in range(5, steps - 1):
        cur = x[:, t]
        nxt = 0.4 * cur + np.einsum("nw,rnw->rn", w, cur[:, nb]) + 0.1 * x[:, t - 5] + 0.2 * cur.mean(1, keepdims=True)
        x[:, t + 1] = nxt + 0.1 + rng.normal(0, 0.3, cur.shape)  # noise enough to tell the regressors apart
    return x.astype(np.float32)


def _numpy_fit(x: np.ndarray, nb, nbm, lags, mask=None, ridge=0.0) -> np.ndarray:
    """``(n, K)`` coefficients by per-segment lstsq over the usable transitions (ridge 0)."""
    r, t, n = x.shape
    lmax = max(lags)
    rows_z, rows_y, rows_w = [], [], []
    for run in range(r):
        for s in range(lmax, t - 1):
            rows_z.append(_features(x[run, :s + 1].astype(np.float64), nb, nbm, lags))
            rows_y.append(x[run, s + 1])
            rows_w.append(np.ones(n, bool) if mask is None else mask[run, s + 1])
    z, y, w = np.stack(rows_z), np.stack(rows_y), np.stack(rows_w)  # (rows, n, K), (rows, n)
    out = np.zeros(z.shape[1:])
    for e in range(n):
        cols = np.concatenate([[True], nbm[e], np.ones(len(lags) + 2, bool)])
        ze, ye = z[w[:, e], e][:, cols], y[w[:, e], e]
        out[e, cols] = np.linalg.lstsq(ze, ye, rcond=None)[0]
    return out


def _as_matrix(params: context.ContextParams) -> np.ndarray:
    return np.concatenate([np.asarray(params.self_weight)[:, None], np.asarray(params.neighbour_weight),
                           np.asarray(params.lag_weight), np.asarray(params.mean_weight)[:, None],
                           np.asarray(params.intercept)[:, None]], 1)


@pytest.mark.parametrize("seed", [0, 3])
@pytest.mark.parametrize("masked", [False, True])
def test_context_fit__matches_numpy_lstsq(seed, masked):
    graph = _graph(seed)
    nb, nbm = _table(graph)
    x = _simulate(graph, seed)
    mask = np.random.default_rng(seed + 7).random(x.shape) > 0.3 if masked else None
    params = context.fit(x, nb, nbm, mask, lags=(5,), ridge=0.0, chunk=37)
    want = _numpy_fit(x, nb, nbm, (5,), mask)
    np.testing.assert_allclose(_as_matrix(params), want, atol=2e-3, rtol=2e-3)
    n_obs = np.asarray(params.n_obs)
    expect = (x.shape[1] - 6) * x.shape[0] if mask is None else mask[:, 6:].sum((0, 1))
    np.testing.assert_array_equal(n_obs, expect)


def test_context_fit__recovers_the_generating_process():
    graph = _graph(4)
    nb, nbm = _table(graph)
    x = _simulate(graph, 4, runs=6, steps=300)
    params = context.fit(x, nb, nbm, lags=(5,))
    np.testing.assert_allclose(np.asarray(params.self_weight), 0.4, atol=0.08)
    np.testing.assert_allclose(np.asarray(params.lag_weight)[:, 0], 0.1, atol=0.08)


def test_context_fit__segment_without_data_holds_its_value():
    graph = _graph(5)
    nb, nbm = _table(graph)
    x = _simulate(graph, 5)
    mask = np.ones(x.shape, bool)
    mask[..., 3] = False
    params = context.fit(x, nb, nbm, mask, lags=(5,))
    assert int(params.n_obs[3]) == 0 and float(params.self_weight[3]) == 1.0
    row = _as_matrix(params)[3]
    assert np.all(row[1:] == 0.0)


def _numpy_rollout(params: context.ContextParams, hist: np.ndarray, horizon: int) -> np.ndarray:
    nb = np.asarray(params.neighbours)
    lags = np.asarray(params.lags).tolist()
    buf = list(hist.astype(np.float64))
    coef = _as_matrix(params).astype(np.float64)
    for _ in range(horizon):
        z = _features(np.stack(buf), nb, np.ones(nb.shape, bool), lags)  # padded slots weigh 0
        buf.append(np.sum(z * coef, 1))
    return np.stack(buf[len(hist):])


def test_context_rollout__matches_numpy_and_vmaps_over_seeds():
    graph = _graph(6)
    nb, nbm = _table(graph)
    x = _simulate(graph, 6)
    params = context.fit(x, nb, nbm, lags=(2, 5))
    hist = x[:, -8:]  # (R, H, n), H = 8 >= max lag + 1
    roll = jax.jit(context.rollout, static_argnums=2)
    single = np.asarray(roll(params, jnp.asarray(hist[0]), 12))
    np.testing.assert_allclose(single, _numpy_rollout(params, hist[0], 12), rtol=1e-4, atol=1e-5)
    batched = np.asarray(jax.jit(jax.vmap(context.rollout, in_axes=(None, 0, None)), static_argnums=2)(
        params, jnp.asarray(hist), 12))
    many = np.asarray(jax.jit(context.rollout_many, static_argnums=2)(params, jnp.asarray(np.moveaxis(hist, 0, -1)), 12))
    np.testing.assert_allclose(batched[0], single, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.moveaxis(many, -1, 0), batched, rtol=1e-5, atol=1e-6)
    one = np.asarray(context.predict(params, jnp.asarray(hist[1])))
    np.testing.assert_allclose(one, batched[1, 0], rtol=1e-5, atol=1e-6)


def test_context_fit__bad_input_is_a_clear_error():
    graph = _graph(7)
    nb, nbm = _table(graph)
    x = _simulate(graph, 7)
    with pytest.raises(ValueError, match="NaN"):
        context.fit(np.where(np.arange(x.shape[-1]) == 2, np.nan, x), nb, nbm, lags=(5,))
    with pytest.raises(ValueError, match="lags must be >= 1"):
        context.fit(x, nb, nbm, lags=(0,))
    with pytest.raises(ValueError, match="too short"):
        context.fit(x[:, :6], nb, nbm, lags=(5,))
    with pytest.raises(ValueError, match="valid neighbours first"):
        context.fit(x, nb, nbm[:, ::-1], lags=(5,))
    with pytest.raises(ValueError, match="do not fit"):
        context.fit(x[..., :-1], nb, nbm, lags=(5,))


def test_propagation_forecaster__context_candidate_saves_loads_and_pads_short_history(tmp_path):
    split = fds.split_by_run(fds.tiny_synthetic_dataset(runs=5, steps=120))
    train, val, test = (fds.target_series(p) for p in split[:3])
    forecaster = models.PropagationForecaster(context_lags=(4,), context_huber_scale=0.25)
    assert forecaster.context_steps == 5 and forecaster.limited_to(3).context_steps == 1
    fitted = forecaster.fit(train, val)
    assert set(fitted.info["val_mae"]) == {"filled", "observed", "context", "context_huber"}
    nb, nbm = junction_neighbourhood(train.graph)
    ctx = models.FittedPropagation(context.fit(train.inputs, nb, nbm, lags=(4,)), train.graph, {"fit_on": "context"})
    path = tmp_path / "ctx.npz"
    ctx.save(path)
    loaded = models.load_fitted(path, train.graph)
    hist = test.inputs[:, 20:25]  # (R, 5, E)
    np.testing.assert_allclose(loaded.predict(hist, 6), ctx.predict(hist, 6), rtol=1e-6, atol=1e-7)
    assert loaded.context_steps == 5
    short = ctx.predict(hist[:, -2:], 3)  # padded at the front with the oldest step given
    padded = ctx.predict(np.concatenate([np.repeat(hist[:, -2:-1], 3, axis=1), hist[:, -2:]], axis=1), 3)
    np.testing.assert_allclose(short, padded, rtol=1e-6, atol=1e-7)


def test_context_huber__resists_outliers_where_least_squares_does_not():
    graph = _graph(8)
    nb, nbm = _table(graph)
    x = _simulate(graph, 8, runs=4, steps=200)
    dirty = x.copy()
    spikes = np.random.default_rng(1).random(x.shape) < 0.002
    dirty[spikes] += 25.0  # rare large jumps, as a crowdsensed estimate has
    ls, hub = context.fit(dirty, nb, nbm, lags=(5,)), context.fit(dirty, nb, nbm, lags=(5,), huber=0.3, iterations=4)
    np.testing.assert_array_equal(_as_matrix(ls), _as_matrix(context.fit(dirty, nb, nbm, lags=(5,))))  # same seed, same bits
    # the generating self weight is 0.4 (the clean fit is within 0.03 of it); a jump is also a
    # regressor (leverage), which Huber only bounds in the residual, so the gain is partial
    err_ls = np.abs(np.asarray(ls.self_weight) - 0.4).mean()
    err_hub = np.abs(np.asarray(hub.self_weight) - 0.4).mean()
    assert err_hub < 0.75 * err_ls
    with pytest.raises(TypeError, match="unexpected keyword argument 'lag'"):
        context.fit(x, nb, nbm, lag=(5,))


def test_context_huber__the_threshold_is_an_argument_one_compilation_serves_every_value():
    graph = _graph(9)
    nb, nbm = _table(graph)
    x = _simulate(graph, 9, runs=2, steps=120)
    before = context._fit_compiled._cache_size()
    a = context.fit(x, nb, nbm, lags=(5,), huber=0.1, iterations=2)
    b = context.fit(x, nb, nbm, lags=(5,), huber=0.4, iterations=2)
    assert context._fit_compiled._cache_size() == before + 1  # not one compilation per dataset's spread
    assert not np.allclose(_as_matrix(a), _as_matrix(b))
    for bad in (0.0, -1.0, float("nan")):
        with pytest.raises(ValueError, match="huber must be a positive finite number"):
            context.fit(x, nb, nbm, lags=(5,), huber=bad)


def test_context_rollout__a_lag_past_the_history_reads_its_first_step():
    # one segment, x_{t+1} = x_{t-4}, history [10, 20, 30] (shorter than the lag needs)
    params = context.ContextParams(
        neighbours=jnp.zeros((1, 1), jnp.int32), neighbour_weight=jnp.zeros((1, 1)), self_weight=jnp.zeros(1),
        lags=jnp.array([4], jnp.int32), lag_weight=jnp.ones((1, 1)), mean_weight=jnp.zeros(1),
        intercept=jnp.zeros(1), n_obs=jnp.ones(1, jnp.int32))
    hist = jnp.array([[10.0], [20.0], [30.0]])
    assert float(context.predict(params, hist)[0]) == 10.0
    out = np.asarray(context.rollout(params, hist, 4))[:, 0]
    np.testing.assert_array_equal(out, [10.0, 10.0, 10.0, 20.0])  # never the empty future slots


def test_propagation_forecaster__one_call_fits_and_scores_every_candidate_as_separate_calls_do():
    split = fds.split_by_run(fds.tiny_synthetic_dataset(runs=5, steps=120))
    train, val, _ = (fds.target_series(p) for p in split[:3])
    forecaster = models.PropagationForecaster(context_lags=(4,), context_huber_scale=0.25)
    fitted = forecaster.fit(train, val)
    spread = float(np.std(train.targets[train.mask]))
    x = jnp.asarray(train.inputs)
    width = int(max_degree(train.graph))
    nb, nbm = junction_neighbourhood(train.graph)
    alone = {  # each candidate fitted by its own public call, as the forecaster documents them
        "filled": propagation.fit(train.graph, x, width=width, observed_inputs=False, chunk=512),
        "observed": propagation.fit(train.graph, x, train.mask, width=width, observed_inputs=False, chunk=512,
                                    huber=0.5 * spread, iterations=3),
        "context": context.fit(x, nb, nbm, lags=(4,)),
        "context_huber": context.fit(x, nb, nbm, lags=(4,), huber=0.25 * spread, iterations=3),
    }
    windows = models._validation_windows(val, 100, 5)
    for name, params in alone.items():
        want = models._validation_mae(models.FittedPropagation(params, train.graph), windows)
        np.testing.assert_allclose(fitted.info["val_mae"][name], want, rtol=1e-5)
    kept = alone[fitted.info["fit_on"]]
    for got, want in zip(fitted.params, kept):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("options,names,kept", [
    ({"select_on_val": False}, {"observed"}, "observed"),  # one candidate, nothing scored
    ({"huber_scale": None, "context_lags": ()}, {"filled", "observed"}, None),  # least squares on both
])
def test_propagation_forecaster__candidate_options_fit_what_they_name(options, names, kept):
    split = fds.split_by_run(fds.tiny_synthetic_dataset(runs=5, steps=120))
    train, val, test = (fds.target_series(p) for p in split[:3])
    fitted = models.PropagationForecaster(**options).fit(train, val)
    assert set(fitted.info["val_mae"]) == names
    assert kept is None or fitted.info["fit_on"] == kept
    if options.get("huber_scale", 0.5) is None:
        assert fitted.info["huber"] is None and fitted.info["iterations"] == 0
        seen = jnp.asarray(train.mask)
        want = propagation.fit(train.graph, jnp.asarray(train.inputs), seen, width=int(max_degree(train.graph)),
                               observed_inputs=False, chunk=512)  # `observed` without Huber: masked least squares
        windows = models._validation_windows(val, 100, 1)
        np.testing.assert_allclose(fitted.info["val_mae"]["observed"], models._validation_mae(
            models.FittedPropagation(want, train.graph), windows), rtol=1e-5)
    assert np.isfinite(fitted.predict(test.inputs[:, :5], 3)).all()


def test_propagation_forecaster__short_validation_runs_leave_the_context_candidate_out():
    split = fds.split_by_run(fds.tiny_synthetic_dataset(runs=2, steps=400))  # by time: validation 40 steps
    train, val, _ = (fds.target_series(p) for p in split[:3])
    fitted = models.PropagationForecaster().fit(train, val)
    assert set(fitted.info["val_mae"]) == {"filled", "observed"}
    assert all(np.isfinite(v) for v in fitted.info["val_mae"].values())
    assert models.PropagationForecaster().limited_to(500, val_steps=val.inputs.shape[1]).context_steps == 1


def test_validation_mae__a_rollout_that_blows_up_scores_inf_not_nan():
    split = fds.split_by_run(fds.tiny_synthetic_dataset(runs=5, steps=120))
    train, val, _ = (fds.target_series(p) for p in split[:3])
    nb, nbm = junction_neighbourhood(train.graph)
    params = context.fit(train.inputs, nb, nbm, lags=(4,))
    exploding = params._replace(self_weight=jnp.full_like(params.self_weight, 1e4))
    with np.errstate(all="ignore"):
        score = models._validation_mae(models.FittedPropagation(exploding, train.graph),
                                       models._validation_windows(val, 100, 5))
    assert score == float("inf")


def test_guard_windows__at_most_per_run_windows_of_each_run_from_the_validation_start():
    split = fds.split_by_run(fds.tiny_synthetic_dataset(runs=5, steps=120))
    train = fds.target_series(split.train)
    runs = train.inputs.shape[0]
    w = models._guard_windows(train, 100, 5, per_run=4)
    h = w.truth.shape[1]
    assert h == min(100, 120 - 5) and w.hist.shape[0] % runs == 0 and w.hist.shape[0] // runs <= 4
    # run-major: the first window of run 1 is run 1's history from step 0 (context 5: steps 0..4)
    per = w.hist.shape[0] // runs
    np.testing.assert_array_equal(w.hist[per], train.inputs[1, :5])
    np.testing.assert_array_equal(w.truth[per], train.targets[1, 5:5 + h])
    assert models._guard_windows(train, 200, 120, per_run=4) is None  # the history fills the run: no window


def test_per_run_mae__pools_each_runs_windows_and_is_inf_for_a_run_without_points():
    abs_sum = np.array([1.0, 3.0, 2.0, 0.0])
    count = np.array([1, 1, 4, 0])
    np.testing.assert_allclose(models._per_run_mae(abs_sum, count, 2), [2.0, 0.5])
    assert models._per_run_mae(np.zeros(2), np.zeros(2), 2).tolist() == [np.inf, np.inf]


@pytest.mark.parametrize("val_mae,in_sample,kept", [
    # the embedded city's vehicle count (seed 21; per training run, MAE over CONST's): `observed` is best on the
    # evening validation run but loses to CONST and to `filled` on the night training run; `context` is kept
    ({"filled": 1.382, "observed": 1.311, "context": 1.348},
     {"filled": [0.79, 0.83, 0.88, 0.80], "observed": [0.82, 0.79, 1.47, 0.82], "context": [0.78, 0.77, 0.84, 0.78]},
     "context"),
    # Colorado Springs' count: `context` loses to CONST on a night run (1.02x) but beats `filled` there: kept
    ({"filled": 1.69, "observed": 2.24, "context": 1.57},
     {"filled": [0.80, 1.19], "observed": [0.93, 2.34], "context": [0.79, 1.02]}, "context"),
    ({"filled": 1.382, "observed": 1.311, "context": 1.348}, {}, "observed"),  # no guard scores: validation alone
    ({"filled": 1.0, "observed": 0.995}, {"filled": [0.9], "observed": [0.8]}, "filled"),  # within the margin
])
def test_select_candidate__leaves_out_fits_that_lose_to_const_and_filled_on_a_training_run(val_mae, in_sample, kept):
    runs = {k: np.asarray(v) for k, v in in_sample.items()}
    const = np.ones(len(next(iter(in_sample.values())))) if in_sample else None
    assert models._select_candidate(val_mae, runs, const, 0.01) == kept


def test_propagation_forecaster__in_sample_ratios_are_each_candidates_training_runs_against_const():
    split = fds.split_by_run(fds.tiny_synthetic_dataset(runs=5, steps=120))
    train, val, _ = (fds.target_series(p) for p in split[:3])
    forecaster = models.PropagationForecaster(context_lags=(4,), guard_windows=3)
    fitted = forecaster.fit(train, val)
    ratios = fitted.info["in_sample_vs_const"]
    assert set(ratios) == {"filled", "observed", "context"}
    spread = float(np.std(train.targets[train.mask]))
    x = jnp.asarray(train.inputs)
    width = int(max_degree(train.graph))
    nb, nbm = junction_neighbourhood(train.graph)
    alone = {
        "filled": propagation.fit(train.graph, x, width=width, observed_inputs=False, chunk=512),
        "observed": propagation.fit(train.graph, x, train.mask, width=width, observed_inputs=False, chunk=512,
                                    huber=0.5 * spread, iterations=3),
        "context": context.fit(x, nb, nbm, lags=(4,)),
    }
    runs = train.inputs.shape[0]
    w = models._guard_windows(train, 100, 5, per_run=3)
    per = w.hist.shape[0] // runs
    for name, params in alone.items():
        pred = models.FittedPropagation(params, train.graph).predict(w.hist, w.truth.shape[1])
        want = []
        for r in range(runs):  # plain numpy per run: the model's MAE over CONST's
            sl = slice(r * per, (r + 1) * per)
            m = w.mask[sl]
            want.append(np.abs(pred[sl] - w.truth[sl])[m].mean() / np.abs(w.hist[sl, -1:] - w.truth[sl])[m].mean())
        np.testing.assert_allclose(ratios[name], want, rtol=1e-3)
    r = {k: np.asarray(v) for k, v in ratios.items()}
    assert fitted.info["left_out_in_sample"] == sorted(
        k for k in r if k != "filled" and np.any((r[k] > 1.0) & (r[k] > r["filled"])))
    off = dataclasses.replace(forecaster, in_sample_guard=False).fit(train, val)
    assert "in_sample_vs_const" not in off.info and off.info["val_mae"] == pytest.approx(fitted.info["val_mae"])


def test_propagation_forecaster__a_training_run_without_points_or_with_exact_const_is_reported_none_and_never_counts():
    split = fds.split_by_run(fds.tiny_synthetic_dataset(runs=5, steps=120))
    train, val, _ = (fds.target_series(p) for p in split[:3])
    mask = train.mask.copy()
    mask[1] = False  # run 1: no observed point
    inputs, targets = train.inputs.copy(), train.targets.copy()
    inputs[2], targets[2] = 0.0, 0.0  # run 2: constant, so CONST is exact there
    mask[2] = True
    odd = train._replace(inputs=inputs, targets=targets, mask=mask)
    info = models.PropagationForecaster(context_lags=(4,), guard_windows=3).fit(odd, val).info
    for ratios in info["in_sample_vs_const"].values():
        assert ratios[1] is None and ratios[2] is None and all(r is not None for r in ratios[:1] + ratios[3:])
    json.dumps(info, allow_nan=False)  # strict JSON: no NaN or inf in what the guard adds
    runs = {"filled": np.array([1.0, 0.5]), "observed": np.array([0.9, 0.7])}
    assert not models._dominated("observed", runs, np.array([1.0, 0.0]))  # worse only where CONST is exact
    assert models._dominated("observed", runs, np.array([1.0, 0.6]))


def test_propagation_forecaster__guard_windows_below_one_is_a_clear_error():
    split = fds.split_by_run(fds.tiny_synthetic_dataset(runs=5, steps=120))
    train, val, _ = (fds.target_series(p) for p in split[:3])
    with pytest.raises(ValueError, match="guard_windows must be at least 1"):
        models.PropagationForecaster(guard_windows=0).fit(train, val)
    models.PropagationForecaster(guard_windows=0, in_sample_guard=False, context_lags=()).fit(train, val)
