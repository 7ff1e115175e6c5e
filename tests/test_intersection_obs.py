"""Stop/Go observation and reward: numpy reference, rotation, jit/vmap, masks."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mtjax.intersection import reward as rw
from mtjax.intersection.obs import (
    JunctionTraffic,
    ObsConfig,
    direction_features,
    ego_direction_wait,
    obs_dim,
    observe,
    observe_fleet,
)

CFG = ObsConfig(queue_cap=10.0, wait_cap_s=60.0, zone_m=50.0, n_cells=10)


def _random_traffic(rng, n_queue=64, n_inner=32, movement_mask=None) -> JunctionTraffic:
    mm = rng.random(8) < 0.8 if movement_mask is None else np.asarray(movement_mask, bool)
    return JunctionTraffic(
        queue_dir=rng.integers(-1, 9, n_queue).astype(np.int32),  # includes invalid -1 and 8
        queue_wait_s=(rng.random(n_queue) * 100).astype(np.float32),
        queue_mask=rng.random(n_queue) < 0.7,
        inner_dir=rng.integers(0, 8, n_inner).astype(np.int32),
        inner_frac=rng.random(n_inner).astype(np.float32),
        inner_mask=rng.random(n_inner) < 0.6,
        movement_mask=mm,
    )


def _reference(t: JunctionTraffic, ego_dir: int, dist: float, cfg: ObsConfig) -> np.ndarray:
    queue, wait = np.zeros(8), np.zeros(8)
    occ = np.zeros((8, cfg.n_cells))
    for j in range(8):
        if not t.movement_mask[j]:
            continue
        sel = t.queue_mask & (t.queue_dir == j)
        n = int(sel.sum())
        queue[j] = min(n, cfg.queue_cap) / cfg.queue_cap
        wait[j] = min(float(t.queue_wait_s[sel].mean()) if n else 0.0, cfg.wait_cap_s) / cfg.wait_cap_s
        for d, f, m in zip(t.inner_dir, t.inner_frac, t.inner_mask):
            if m and d == j:
                occ[j, min(int(np.floor(f * cfg.n_cells)), cfg.n_cells - 1)] = 1.0
    parts = []
    for k in range(8):
        j = (ego_dir + k) % 8
        parts += [queue[j], wait[j]]
    for k in range(8):
        parts += list(occ[(ego_dir + k) % 8])
    parts.append(min(max(dist, 0.0), cfg.zone_m) / cfg.zone_m)
    return np.asarray(parts, np.float32)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_obs__matches_numpy_reference(seed):
    rng = np.random.default_rng(seed)
    t = _random_traffic(rng)
    egos = rng.integers(0, 8, 16).astype(np.int32)
    dists = (rng.random(16) * 80 - 5).astype(np.float32)
    got = jax.jit(jax.vmap(lambda e, d: observe(t, e, d, config=CFG)))(egos, dists)
    assert got.shape == (16, obs_dim(CFG)) == (16, 97)
    want = np.stack([_reference(t, int(e), float(d), CFG) for e, d in zip(egos, dists)])
    np.testing.assert_allclose(np.asarray(got), want, rtol=1e-6, atol=1e-6)
    assert float(got.min()) >= 0.0 and float(got.max()) <= 1.0


def _rotate(t: JunctionTraffic, s: int) -> JunctionTraffic:
    """Relabels direction j as (j + s) mod 8: the same scene seen from another approach."""
    shift = lambda d: np.where((d >= 0) & (d < 8), (d + s) % 8, d).astype(np.int32)  # noqa: E731
    return t._replace(queue_dir=shift(t.queue_dir), inner_dir=shift(t.inner_dir), movement_mask=np.roll(t.movement_mask, s))


@pytest.mark.parametrize("shift", [1, 2, 5, 6])
def test_obs__rotation_invariance(shift):
    rng = np.random.default_rng(7)
    t = _random_traffic(rng)
    fn = jax.jit(lambda tr, e, d: observe(tr, e, d, config=CFG))
    for ego in range(8):
        a = fn(t, ego, 12.0)
        b = fn(_rotate(t, shift), (ego + shift) % 8, 12.0)
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-7)


def test_obs__ego_direction_first_and_wait_reader():
    t = JunctionTraffic(
        queue_dir=np.array([3, 3, 5], np.int32),
        queue_wait_s=np.array([30.0, 90.0, 10.0], np.float32),
        queue_mask=np.array([True, True, True]),
        inner_dir=np.array([3], np.int32),
        inner_frac=np.array([0.25], np.float32),
        inner_mask=np.array([True]),
        movement_mask=np.ones(8, bool),
    )
    o = np.asarray(observe(t, 3, 100.0, config=CFG))
    assert o[0] == pytest.approx(2 / 10) and o[1] == pytest.approx(1.0)  # mean 60 s = cap
    assert o[4] == pytest.approx(1 / 10) and o[5] == pytest.approx(10 / 60)  # direction 5 is slot 2
    assert o[16 + 2] == 1.0 and o[16:26].sum() == 1.0  # cell 2 of the ego direction
    assert o[-1] == 1.0
    assert float(ego_direction_wait(jnp.asarray(o))) == pytest.approx(1.0)


def test_obs__absent_movements_read_zero():
    rng = np.random.default_rng(3)
    mask = np.array([1, 1, 0, 0, 1, 0, 0, 1], bool)  # a T junction
    t = _random_traffic(rng, movement_mask=mask)
    q, w, occ = direction_features(t, config=CFG)
    assert not np.asarray(q)[~mask].any() and not np.asarray(w)[~mask].any() and not np.asarray(occ)[~mask].any()


def test_obs__fleet_matches_per_junction_and_traces_once():
    rng = np.random.default_rng(11)
    ts = [_random_traffic(rng) for _ in range(3)]
    stacked = jax.tree_util.tree_map(lambda *xs: np.stack(xs), *ts)
    traces = []

    def fleet(tr, j, e, d):
        traces.append(1)
        return observe_fleet(tr, j, e, d, config=CFG)

    fleet = jax.jit(fleet)
    for n in (64, 64):
        junction = rng.integers(0, 3, n).astype(np.int32)
        ego = rng.integers(0, 8, n).astype(np.int32)
        dist = (rng.random(n) * 60).astype(np.float32)
        got = np.asarray(fleet(stacked, junction, ego, dist))
        want = np.stack([_reference(ts[j], int(e), float(d), CFG) for j, e, d in zip(junction, ego, dist)])
        np.testing.assert_allclose(got, want, atol=1e-6)
    assert len(traces) == 1


def test_reward__local_and_conflict():
    action = jnp.array([rw.GO, rw.STOP, rw.GO, rw.STOP])
    w = jnp.array([0.5, 0.5, 0.2, 0.0])
    conflicted = jnp.array([False, True, True, False])
    np.testing.assert_allclose(rw.local_reward(action, w), [0.5, -0.5, 0.2, 0.0])
    np.testing.assert_allclose(rw.conflict_penalty(action, conflicted, penalty=2.0), [0.0, 0.0, -2.0, 0.0])
    np.testing.assert_allclose(
        rw.reward(action, w, conflicted, lambda_l=0.5, penalty=2.0), [0.25, -0.25, 0.1 - 2.0, 0.0], rtol=1e-6
    )


def test_reward__vmaps_over_lambda():
    lams = jnp.array([0.0, 1.0, 2.0])
    r = jax.vmap(lambda lam: rw.reward(jnp.array([rw.GO]), jnp.array([0.4]), jnp.array([False]), lambda_l=lam))(lams)
    np.testing.assert_allclose(np.asarray(r)[:, 0], [0.0, 0.4, 0.8], rtol=1e-6)
