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


def test_valid_count__with_truth_counts_what_mae_averages():
    pred, truth = jnp.asarray([1.0, 2.0, 3.0]), jnp.asarray([1.5, jnp.nan, 0.0])
    assert int(metrics.valid_count(pred)) == 3  # the mask alone
    n = int(metrics.valid_count(pred, truth=truth))
    assert n == 2
    assert float(metrics.mae(pred, truth)) * n == 0.5 + 3.0  # the mean over exactly those n points


def test_metrics__vmap_matches_loop():
    rng = np.random.default_rng(0)
    pred, truth = rng.normal(size=(2, 4, 6)), rng.normal(size=(2, 4, 6))
    got = jax.vmap(metrics.rmse)(pred, truth)
    np.testing.assert_allclose(np.asarray(got), [float(metrics.rmse(pred[i], truth[i])) for i in range(2)], rtol=1e-6)


def test_queue_heads__nearest_vehicle_per_approach_counts_and_rv_share():
    from types import SimpleNamespace

    from sumo_shell.default_net import default_network
    from sumo_shell.junctions import load_junctions
    from sumo_shell.network import load_network
    from sumo_shell.queue_heads import QueueHeads
    from sumo_shell.state import Snapshot

    net = load_network(default_network())
    jid = load_junctions(net.path).controlled[0].id
    approaches = [i for i, j in enumerate(net.to_junction) if j == jid][:2]
    assert len(approaches) == 2
    jx, jy = net.junctions[jid].x, net.junctions[jid].y
    qh = QueueHeads(net, [jid], head_m=50.0)
    # approach A: an RV 10 m out (the head) and an HV 30 m out; approach B: an HV 20 m out; one HV 200 m out (too far)
    seg = np.array([approaches[0], approaches[0], approaches[1], approaches[1]], np.int32)
    d = np.array([10.0, 30.0, 20.0, 200.0])
    snap = Snapshot(1.0, np.arange(4, dtype=np.int32), seg, np.full(4, np.nan, np.float32), (jx + d).astype(np.float32),
                    np.full(4, jy, np.float32), np.zeros(4, np.float32), np.zeros(4, np.float32),
                    np.array([True, False, False, True]))  # fmt: skip
    state = SimpleNamespace(step_length_s=1.0)  # a StateView: QueueHeads asks nothing of it but the step length
    for _ in range(3):
        assert qh.on_step(snap, state).empty
    s = qh.stats()
    assert s["head_s"] == 6.0 and s["rv_head_share"] == 0.5 and s["rv_head_share_by_junction"][jid] == 0.5
    assert s["head_s_by_junction"] == {jid: 6.0} and s["rv_head_s_by_junction"] == {jid: 3.0}


def test_shortage_tracker__vehicle_weighted_ignores_empty_roads():
    from sumo_shell.observe import GroundTruth
    from sumo_shell.shortage_tracker import ShortageTracker

    def truth(rate, count):
        count = np.asarray(count, np.float32)
        rate = np.asarray(rate, np.float32)
        return GroundTruth(rv_rate=rate, count=count, rv_count=rate * count, occupied=count > 0,
                           mean_speed=np.zeros_like(count))  # fmt: skip

    a, b = ShortageTracker(3, 0.5), ShortageTracker(3, 0.5)
    a.update_truth(truth([0.25, 0.5, 0.0], [4, 4, 0]))  # index 0.25 on a road with 4 vehicles
    b.update_truth(truth([0.25, 0.5, 0.5], [4, 4, 1]))  # the same, and a re-routed RV tours an empty road
    assert a.summary()["vehicle_weighted"] == pytest.approx(0.25 * 4 / 8)
    assert b.summary()["vehicle_weighted"] == pytest.approx(0.25 * 4 / 9)  # one more vehicle, no more shortage
    assert b.summary()["segment_time_mean"] < a.summary()["segment_time_mean"]  # the denominator effect


def test_shortage_tracker__visibility_of_the_coordinators_view():
    from sumo_shell.observe import GroundTruth
    from sumo_shell.shortage_tracker import ShortageTracker

    count = np.array([10.0, 3.0, 4.0], np.float32)  # truth: 2 of 10 RVs, 0 of 3, 2 of 4 at target 0.5
    rate = np.array([0.2, 0.0, 0.5], np.float32)
    truth = GroundTruth(rv_rate=rate, count=count, rv_count=rate * count, occupied=count > 0,
                        mean_speed=np.zeros_like(count))  # fmt: skip
    t = ShortageTracker(3, 0.5)
    t.update_truth(truth)  # no view yet: nothing scored
    assert "visibility" not in t.summary()
    t.update_view(np.array([0.1, 0.0, 0.5]), np.array([10.0, 0.0, 4.0]), np.array([True, False, True]))
    t.update_truth(truth)
    t.update_truth(truth)  # a step without a new view is not scored again
    vis = t.summary()["visibility"]
    assert vis["steps"] == 1 and vis["deficit_rv_steps"] == pytest.approx(4.5)
    assert vis["whole_share"] == pytest.approx(1.0) and vis["unobserved_share"] == pytest.approx(1.5 / 4.5, abs=1e-5)
    assert vis["whole_observed_share"] == pytest.approx(0.5) and vis["whole_seen_share"] == pytest.approx(0.5)
