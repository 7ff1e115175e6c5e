"""CONST, VAR and the propagation adapter on tiny synthetic data; registry; save/load."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mtjax.forecast import const, models, var
from mtjax.forecast import dataset as fds
from mtjax.forecast.base import ModelFileError


@pytest.fixture(scope="module")
def parts() -> tuple[fds.ForecastSeries, fds.ForecastSeries, fds.ForecastSeries]:
    split = fds.split_by_run(fds.tiny_synthetic_dataset(runs=5, steps=60))
    return tuple(fds.target_series(p) for p in split[:3])


def _history(series: fds.ForecastSeries, k: int = 1) -> np.ndarray:
    return series.inputs[:, 10 - k + 1:11]  # (R, k, E) windows ending at t = 10


def test_const__repeats_last_history_step(parts):
    train, val, test = parts
    fitted = const.ConstForecaster().fit(train, val)
    hist = _history(test, 3)
    out = fitted.predict(hist, 4)
    assert out.shape == (hist.shape[0], 4, hist.shape[2])
    np.testing.assert_array_equal(out, np.repeat(hist[:, -1:], 4, axis=1))


def test_var__matches_statsmodels_forecast(parts):
    from statsmodels.tsa.api import VAR

    train, val, test = parts
    fitted = var.VarForecaster(var.VarConfig(history=2)).fit(train, val)
    assert fitted.info["solver"] == "statsmodels" and fitted.info["stable"]
    r, t, e = train.inputs.shape
    res = VAR(train.inputs.reshape(r * t, e).astype(np.float64)).fit(maxlags=2, trend="c")
    hist = _history(test, 2)
    ref = res.forecast(hist[0].astype(np.float64), 5)
    np.testing.assert_allclose(fitted.predict(hist, 5)[0], ref, rtol=1e-5, atol=1e-6)


def test_var__constant_and_zero_segments_are_dropped_and_held(parts):
    train, val, test = parts
    x = train.inputs.copy()
    x[:, :, 0] = 0.0  # never observed
    x[:, :, 3] = 0.25  # constant
    fitted = var.VarForecaster().fit(train._replace(inputs=x), val)
    assert fitted.info["dropped_constant"] == 2
    assert 0 not in fitted.kept and 3 not in fitted.kept
    hist = _history(test)
    out = fitted.predict(hist, 6)
    np.testing.assert_array_equal(out[:, :, 0], np.repeat(hist[:, -1:, 0], 6, axis=1))
    np.testing.assert_array_equal(out[:, :, 3], np.repeat(hist[:, -1:, 3], 6, axis=1))
    assert np.all(np.isfinite(out))


def test_var__all_constant_is_const(parts):
    train, val, test = parts
    fitted = var.VarForecaster().fit(train._replace(inputs=np.zeros_like(train.inputs)), val)
    hist = _history(test)
    np.testing.assert_array_equal(fitted.predict(hist, 3), np.repeat(hist[:, -1:], 3, axis=1))


@pytest.mark.parametrize("case", ["duplicate", "underdetermined"])
def test_var__rank_deficiency_falls_back_to_ridge(parts, case):
    train, val, test = parts
    x = train.inputs.copy()
    if case == "duplicate":
        x[:, :, 1] = x[:, :, 2]
    else:
        x = x[:1, :8]  # 7 rows for 1 + 14 regressors
    fitted = var.VarForecaster().fit(train._replace(inputs=x), val)
    assert fitted.info["solver"] == "ridge", fitted.info
    out = fitted.predict(_history(test), 20)
    assert np.all(np.isfinite(out))


def test_var__ridge_design_does_not_cross_runs():
    series = np.arange(2 * 4 * 1, dtype=np.float64).reshape(2, 4, 1)
    z, y = var.lagged_design(series, 1)
    np.testing.assert_array_equal(z[:, 1], [0, 1, 2, 4, 5, 6])
    np.testing.assert_array_equal(y[:, 0], [1, 2, 3, 5, 6, 7])


@pytest.mark.parametrize("name", ["const", "var", "propagation"])
def test_models__save_load_round_trip(parts, name, tmp_path):
    if name == "propagation":
        pytest.importorskip("mtjax.forecast.propagation")
    train, val, test = parts
    fitted = models.make_forecaster(name).fit(train, val)
    path = tmp_path / f"{name}.npz"
    fitted.save(path)
    loaded = models.load_fitted(path, train.graph)
    assert loaded.name == name
    hist = _history(test)
    np.testing.assert_allclose(loaded.predict(hist, 7), fitted.predict(hist, 7), rtol=1e-6, atol=1e-7)


def test_models__load_checks_model_name(parts, tmp_path):
    train, val, _ = parts
    path = tmp_path / "m.npz"
    models.make_forecaster("const").fit(train, val).save(path)
    with pytest.raises(ModelFileError, match="holds a 'const' model"):
        var.VarForecaster().load(path, train.graph)
    with pytest.raises(ModelFileError, match="not found"):
        models.load_fitted(tmp_path / "missing.npz", train.graph)


def test_propagation_adapter__rollout_shape_and_one_step(parts):
    prop = pytest.importorskip("mtjax.forecast.propagation")
    train, val, test = parts
    fitted = models.make_forecaster("propagation").fit(train, val)
    hist = _history(test, 2)
    out = fitted.predict(hist, 5)
    assert out.shape == (hist.shape[0], 5, hist.shape[2])
    one = np.asarray(prop.predict(fitted.params, fitted.graph, hist[0, -1]))
    np.testing.assert_allclose(out[0, 0], one, rtol=1e-5, atol=1e-6)


def test_models__registry_lists_and_rejects_unknown():
    assert list(models.MODELS) == ["const", "var", "dcrnn", "propagation"]
    with pytest.raises(models.UnknownModelError, match="unknown model 'lstm'"):
        models.make_forecaster("lstm")
    f = models.make_forecaster("dcrnn", models.ModelOptions(history=3, seed=7))
    assert f.config.history == 3 and f.config.seed == 7


def test_models__history_shorter_than_lags_is_rejected(parts):
    train, val, test = parts
    fitted = var.VarForecaster(var.VarConfig(history=2)).fit(train, val)
    with pytest.raises(ValueError, match="needs 2"):
        fitted.predict(_history(test, 1), 3)
    assert dataclasses.is_dataclass(fitted)
