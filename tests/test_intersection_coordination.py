"""The coordination kernel and the batched policy call, against a plain Python reference."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mtjax.intersection import JunctionTraffic, ObsConfig
from mtjax.intersection.coordination import coordinate
from mtjax.intersection.dqn import DQNConfig, make_dqn
from mtjax.intersection.obs import obs_dim
from mtjax.intersection.policy import make_policy
from mtjax.intersection.reward import GO, STOP


def _reference(conflicts, occupied, ej, ed, action, mask):
    occ = occupied.copy()
    executed, conflicted = [], []
    for j, d, a, m in zip(ej, ed, action, mask):
        go = bool(m) and a == GO
        clash = bool((conflicts[j, d] & occ[j]).any())
        granted = go and not clash
        if granted:
            occ[j, d] = True
        executed.append(GO if granted else STOP)
        conflicted.append(go and clash)
    return np.array(executed), np.array(conflicted), occ


def _random_case(rng, n_junctions=4, n=24):
    raw = rng.random((n_junctions, 8, 8)) < 0.4
    conflicts = (raw | raw.transpose(0, 2, 1)) & ~np.eye(8, dtype=bool)[None]
    occupied = rng.random((n_junctions, 8)) < 0.15
    ej = rng.integers(0, n_junctions, n).astype(np.int32)
    ed = rng.integers(0, 8, n).astype(np.int32)
    action = rng.integers(0, 2, n).astype(np.int32)
    mask = rng.random(n) < 0.8
    return conflicts, occupied, ej, ed, action, mask


@pytest.mark.parametrize("seed", range(5))
def test_coordinate__matches_sequential_reference(seed):
    case = _random_case(np.random.default_rng(seed))
    want = _reference(*case)
    got = jax.jit(coordinate)(*case)
    for g, w in zip(got, want):
        np.testing.assert_array_equal(np.asarray(g), w)


def test_coordinate__no_two_granted_conflicting_gos():
    rng = np.random.default_rng(7)
    conflicts, occupied, ej, ed, action, mask = _random_case(rng, n=64)
    occupied[:] = False
    executed, _, _ = coordinate(conflicts, occupied, ej, ed, np.ones_like(action), np.ones_like(mask))
    executed = np.asarray(executed)
    granted = np.flatnonzero(executed == GO)
    for a in granted:
        for b in granted:
            if ej[a] == ej[b]:
                assert not conflicts[ej[a], ed[a], ed[b]]
    assert granted.size > 0


def test_coordinate__vmaps_over_seeds():
    cases = [_random_case(np.random.default_rng(s)) for s in range(3)]
    stacked = [np.stack(x) for x in zip(*cases)]
    got = jax.vmap(coordinate)(*stacked)
    for k, case in enumerate(cases):
        want = _reference(*case)
        for g, w in zip(got, want):
            np.testing.assert_array_equal(np.asarray(g)[k], w)


def _traffic(n_junctions, width=8):
    z = lambda dt: jnp.zeros((n_junctions, width), dt)  # noqa: E731
    return JunctionTraffic(z(jnp.int32), z(jnp.float32), z(bool), z(jnp.int32), z(jnp.float32), z(bool),
                           jnp.ones((n_junctions, 8), bool))  # fmt: skip


def test_policy__greedy_and_exploring_batch_in_one_call():
    dqn = make_dqn(obs_dim(), DQNConfig(hidden=(16,)))
    params = dqn.init(jax.random.PRNGKey(0)).params
    policy = make_policy(dqn.network, ObsConfig())
    n = 32
    args = (_traffic(3), jnp.zeros(n, jnp.int32), jnp.arange(n, dtype=jnp.int32) % 8, jnp.full(n, 10.0),
            jnp.ones(n, bool), jnp.zeros((3, 8, 8), bool), jnp.zeros((3, 8), bool))  # fmt: skip
    key, obs, action, executed, conflicted, reward = policy(params, jax.random.PRNGKey(1), *args, 0.0)
    assert obs.shape == (n, obs_dim()) and action.shape == (n,)
    np.testing.assert_array_equal(np.asarray(action), np.asarray(dqn.greedy(params, obs)))
    np.testing.assert_array_equal(np.asarray(executed), np.asarray(action))  # nothing conflicts
    assert not np.asarray(conflicted).any()
    _, _, explored, _, _, _ = policy(params, key, *args, 1.0)
    assert 0 < int(np.asarray(explored).sum()) < n  # epsilon 1: uniform random actions
    np.testing.assert_allclose(np.asarray(reward), 0.0)  # no queue: w = 0


def test_conflicting_wait_and_pressure_reward_match_a_plain_reference():
    from mtjax.intersection.obs import conflicting_wait
    from mtjax.intersection.reward import pressure_reward

    rng = np.random.default_rng(3)
    n = 16
    obs = rng.random((n, obs_dim())).astype(np.float32)
    row = rng.random((n, 8)) < 0.4
    ego = rng.integers(0, 8, n).astype(np.int32)
    got = np.asarray(conflicting_wait(jnp.asarray(obs), jnp.asarray(row), jnp.asarray(ego)))
    for i in range(n):
        # slot k of the observation holds direction (ego + k) % 8; its wait is obs[2k + 1]
        want = max([obs[i, 2 * k + 1] for k in range(8) if row[i, (ego[i] + k) % 8]], default=0.0)
        assert got[i] == pytest.approx(want)
    action = rng.integers(0, 2, n)
    r = np.asarray(pressure_reward(action, obs[:, 1], got))
    np.testing.assert_allclose(r, np.where(action == GO, 1, -1) * (obs[:, 1] - got), rtol=1e-6)


def test_policy__unknown_reward_is_refused():
    dqn = make_dqn(obs_dim(), DQNConfig(hidden=(4,)))
    with pytest.raises(ValueError, match="unknown reward 'magic'"):
        make_policy(dqn.network, ObsConfig(), reward_kind="magic")
