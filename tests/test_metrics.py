"""Metrics against plain numpy."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mtjax import metrics


@pytest.mark.parametrize("seed", [0, 1])
def test_metrics__match_numpy_masked_and_per_horizon(seed):
    rng = np.random.default_rng(seed)
    pred = rng.normal(size=(3, 5, 7)).astype(np.float32)
    truth = rng.normal(size=(3, 5, 7)).astype(np.float32)
    truth[0, 0, :3] = 0.0
    mask = rng.random((3, 5, 7)) > 0.2
    err = pred - truth
    np.testing.assert_allclose(float(metrics.mae(pred, truth, mask)), np.abs(err)[mask].mean(), rtol=1e-5)
    np.testing.assert_allclose(float(metrics.rmse(pred, truth, mask)), np.sqrt((err**2)[mask].mean()), rtol=1e-5)
    ok = mask & (truth != 0)
    np.testing.assert_allclose(float(metrics.mape(pred, truth, mask)), np.abs(err / np.where(ok, truth, 1))[ok].mean(), rtol=1e-5)
    got = jax.jit(lambda p, t, m: metrics.per_horizon(metrics.mae, p, t, m, horizon_axis=1))(pred, truth, mask)
    want = [np.abs(err[:, h])[mask[:, h]].mean() for h in range(5)]
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-5)


def test_metrics__empty_mask_and_all_zero_truth_give_zero_not_nan():
    x = jnp.ones((4, 3))
    none = jnp.zeros((4, 3), bool)
    for m in (metrics.mae, metrics.rmse, metrics.mape):
        assert float(m(x, x + 1, none)) == 0.0
    assert float(metrics.mape(x, jnp.zeros((4, 3)))) == 0.0
    assert int(metrics.valid_count(x, none)) == 0


def test_metrics__vmap_matches_loop():
    rng = np.random.default_rng(0)
    pred, truth = rng.normal(size=(2, 4, 6)), rng.normal(size=(2, 4, 6))
    got = jax.vmap(metrics.rmse)(pred, truth)
    np.testing.assert_allclose(np.asarray(got), [float(metrics.rmse(pred[i], truth[i])) for i in range(2)], rtol=1e-6)
