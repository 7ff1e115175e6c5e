"""DCRNN: diffusion supports against a dense numpy reference; tiny training; save/load."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mtjax.forecast import dataset as fds
from mtjax.forecast import dcrnn
from mtjax.graph import RoadGraph

TINY = dcrnn.DcrnnConfig(units=8, layers=1, decoder_steps=5, batch_size=8, epochs=3, batches_per_epoch=4,
                         patience=3, val_windows=16, predict_batch=16, ss_decay=10.0, seed=1)


def _random_graph(seed: int, n: int = 9, arcs: int = 20) -> RoadGraph:
    rng = np.random.default_rng(seed)
    s = rng.integers(0, n - 1, size=arcs)  # node n-1 never sends (a sink); duplicates likely
    r = rng.integers(0, n, size=arcs)
    return RoadGraph.from_arrays(s, r, np.ones(n))


def _dense_reference(graph: RoadGraph, x: np.ndarray, steps: int) -> np.ndarray:
    n = graph.n_segments
    w = np.zeros((n, n))
    w[np.asarray(graph.senders), np.asarray(graph.receivers)] = 1.0  # duplicates count once
    out_deg, in_deg = w.sum(1), w.sum(0)
    p_fwd = np.divide(w, out_deg[:, None], out=np.zeros_like(w), where=out_deg[:, None] > 0)  # D_O^-1 W
    p_bwd = np.divide(w.T, in_deg[:, None], out=np.zeros_like(w), where=in_deg[:, None] > 0)  # D_I^-1 W^T
    feats = [x]
    for p in (p_fwd, p_bwd):
        z = x
        for _ in range(steps):
            z = p @ z
            feats.append(z)
    return np.concatenate(feats, axis=-1)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_diffusion_features__match_dense_random_walks(seed):
    graph = _random_graph(seed)
    x = np.random.default_rng(10 + seed).normal(size=(graph.n_segments, 3)).astype(np.float32)
    support = dcrnn.diffusion_support(graph)
    got = jax.jit(dcrnn.diffusion_features, static_argnames="steps")(support, jnp.asarray(x), steps=2)
    np.testing.assert_allclose(np.asarray(got), _dense_reference(graph, x.astype(np.float64), 2), rtol=1e-5,
                               atol=1e-6)


def test_diffusion_support__rows_are_stochastic():
    graph = _random_graph(5)
    sup = dcrnn.diffusion_support(graph)
    n = graph.n_segments
    fwd_rows = np.bincount(np.asarray(sup.senders), np.asarray(sup.fwd_weight), minlength=n)
    bwd_rows = np.bincount(np.asarray(sup.receivers), np.asarray(sup.bwd_weight), minlength=n)
    for rows, deg_of in ((fwd_rows, sup.senders), (bwd_rows, sup.receivers)):
        has = np.bincount(np.asarray(deg_of), minlength=n) > 0
        np.testing.assert_allclose(rows[has], 1.0, rtol=1e-6)
        assert np.all(rows[~has] == 0)


def test_teacher_probability__decays_from_one():
    p = [dcrnn.teacher_probability(i, 100.0) for i in (0, 100, 500, 1000)]
    assert p[0] > 0.99 and all(a > b for a, b in zip(p, p[1:])) and p[-1] < 0.01


@pytest.fixture(scope="module")
def parts():
    split = fds.split_by_run(fds.tiny_synthetic_dataset(runs=5, steps=50))
    return tuple(fds.target_series(p) for p in split[:3])


@pytest.fixture(scope="module")
def fitted(parts):
    lines: list[str] = []
    model = dcrnn.DcrnnForecaster(TINY, progress=lines.append).fit(parts[0], parts[1])
    assert len(lines) == model.info["epochs_run"] and lines[0].startswith("dcrnn epoch 1/3")
    return model


def test_dcrnn__fit_predicts_finite_forecasts(fitted, parts):
    test = parts[2]
    hist = test.inputs[:, 5:6]
    out = fitted.predict(hist, 12)
    assert out.shape == (hist.shape[0], 12, test.inputs.shape[-1]) and np.all(np.isfinite(out))
    assert fitted.info["best_val_mae"] < 1.0


def test_dcrnn__long_horizons_run_the_model_consecutively(fitted, parts):
    hist = parts[2].inputs[:, 5:6]
    long = fitted.predict(hist, 10)
    first = fitted.predict(hist, 5)
    second = fitted.predict(first[:, -1:], 5)
    np.testing.assert_allclose(long, np.concatenate([first, second], axis=1), rtol=1e-5, atol=1e-6)


def test_dcrnn__forecast_traces_once_across_batches_and_horizons(fitted, parts):
    x = parts[2].inputs
    for b, h in ((1, 3), (3, 12), (20, 7)):
        fitted.predict(np.repeat(x[:1, 5:6], b, axis=0), h)
    assert fitted._forecast._cache_size() == 1


def test_dcrnn__save_load_round_trip(fitted, parts, tmp_path):
    path = tmp_path / "dcrnn.npz"
    fitted.save(path)
    loaded = dcrnn.DcrnnForecaster().load(path, parts[0].graph)
    assert loaded.config == fitted.config
    jax.tree_util.tree_map(np.testing.assert_array_equal, fitted.params, loaded.params)
    hist = parts[2].inputs[:, 7:8]
    np.testing.assert_array_equal(loaded.predict(hist, 6), fitted.predict(hist, 6))


def test_dcrnn__same_seed_same_model(fitted, parts):
    again = dcrnn.DcrnnForecaster(TINY).fit(parts[0], parts[1])
    jax.tree_util.tree_map(np.testing.assert_array_equal, fitted.params, again.params)


def test_dcrnn__early_stopping_keeps_best_epoch(parts):
    cfg = dataclasses.replace(TINY, learning_rate=0.0, patience=1, epochs=5)
    model = dcrnn.DcrnnForecaster(cfg).fit(parts[0], parts[1])
    assert model.info["best_epoch"] == 1 and model.info["epochs_run"] == 2


def test_dcrnn__too_short_runs_are_rejected(parts):
    train, val, _ = parts
    short = val._replace(inputs=val.inputs[:, :5], targets=val.targets[:, :5], mask=val.mask[:, :5])
    with pytest.raises(ValueError, match="longer than history"):
        dcrnn.DcrnnForecaster(TINY).fit(train, short)
