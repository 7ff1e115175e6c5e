"""Double DQN pieces: replay buffer pytree, epsilon-greedy acting, learning a contextual bandit."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mtjax.intersection.dqn import (
    N_ACTIONS,
    DQNConfig,
    Transitions,
    make_dqn,
    replay_add,
    replay_init,
    replay_sample,
)

OBS = 6


def _batch(n, start=0):
    obs = np.arange(start, start + n, dtype=np.float32)[:, None] * np.ones((1, OBS), np.float32)
    return Transitions(obs, np.arange(n, dtype=np.int32) % 2, np.arange(start, start + n, dtype=np.float32), obs, np.zeros(n, bool))


def test_replay__circular_with_mask():
    buf = replay_init(8, OBS)
    add = jax.jit(replay_add)
    buf = add(buf, _batch(5), np.array([1, 0, 1, 1, 1], bool))  # rewards 0, 2, 3, 4 kept
    assert int(buf.size) == 4 and int(buf.pos) == 4
    np.testing.assert_array_equal(np.asarray(buf.data.reward[:4]), [0, 2, 3, 4])
    buf = add(buf, _batch(6, start=10))  # wraps: rows 4..7 then 0..1
    assert int(buf.size) == 8 and int(buf.pos) == 2
    np.testing.assert_array_equal(np.asarray(buf.data.reward), [14, 15, 3, 4, 10, 11, 12, 13])
    s = replay_sample(buf, jax.random.PRNGKey(0), 32)
    assert s.obs.shape == (32, OBS) and set(np.asarray(s.reward).tolist()) <= {14, 15, 3, 4, 10, 11, 12, 13}


def test_replay__samples_only_filled_rows():
    buf = replay_add(replay_init(64, OBS), _batch(3, start=1))
    s = replay_sample(buf, jax.random.PRNGKey(1), 256)
    assert set(np.asarray(s.reward).tolist()) <= {1.0, 2.0, 3.0}


def test_dqn__act_epsilon_and_shapes():
    dqn = make_dqn(OBS, DQNConfig(hidden=(16,)))
    state = dqn.init(jax.random.PRNGKey(0))
    obs = jax.random.normal(jax.random.PRNGKey(1), (512, OBS))
    greedy = dqn.greedy(state.params, obs)
    a0 = dqn.act(state.params, jax.random.PRNGKey(2), obs, 0.0)
    a1 = dqn.act(state.params, jax.random.PRNGKey(2), obs, 1.0)
    assert a0.shape == (512,) and a0.dtype == jnp.int32
    np.testing.assert_array_equal(np.asarray(a0), np.asarray(greedy))
    frac_go = float(np.asarray(a1).mean())
    assert 0.4 < frac_go < 0.6 and set(np.asarray(a1).tolist()) <= set(range(N_ACTIONS))


def _bandit_reward(obs, action):
    """Go (1) pays where feature 2 is positive, Stop (0) where it is not; 1 or 0."""
    best = (obs[:, 2] > 0).astype(jnp.int32)
    return (action == best).astype(jnp.float32)


def test_dqn__learns_contextual_bandit():
    cfg = DQNConfig(hidden=(32, 32), learning_rate=3e-3, gamma=0.9, batch_size=64, target_period=20)
    dqn = make_dqn(OBS, cfg)
    key = jax.random.PRNGKey(0)
    state = dqn.init(key)
    buf = replay_init(4096, OBS)
    add = jax.jit(replay_add)
    losses = []
    for it in range(300):
        key, k_obs, k_act, k_train = jax.random.split(key, 4)
        obs = jax.random.normal(k_obs, (32, OBS))
        action = dqn.act(state.params, k_act, obs, 0.5)
        r = _bandit_reward(obs, action)
        buf = add(buf, Transitions(obs, action, r, obs, jnp.ones((32,), bool)))  # one-step episodes
        state, metrics = dqn.train_step(state, buf, k_train)
        losses.append(float(metrics["loss"]))
    assert int(state.steps) == 300
    test_obs = jax.random.normal(jax.random.PRNGKey(99), (2000, OBS))
    greedy_r = float(_bandit_reward(test_obs, dqn.greedy(state.params, test_obs)).mean())
    random_r = float(_bandit_reward(test_obs, jax.random.randint(jax.random.PRNGKey(5), (2000,), 0, 2)).mean())
    assert greedy_r > random_r + 0.3, (greedy_r, random_r)
    assert np.mean(losses[-30:]) < 0.5 * np.mean(losses[:30])
    # The target network has been refreshed (period 20, 300 steps): equal to online at step 300.
    leaves = jax.tree_util.tree_leaves(jax.tree_util.tree_map(lambda a, b: jnp.abs(a - b).max(), state.params, state.target_params))
    assert max(float(x) for x in leaves) == 0.0


def test_dqn__double_dqn_target_uses_target_net():
    """With gamma > 0 and done False, the loss depends on the target params."""
    dqn = make_dqn(OBS, DQNConfig(hidden=(8,), batch_size=16, target_period=1000))
    state = dqn.init(jax.random.PRNGKey(0))
    obs = jax.random.normal(jax.random.PRNGKey(1), (16, OBS))
    buf = replay_add(replay_init(16, OBS), Transitions(obs, jnp.zeros(16, jnp.int32), jnp.zeros(16), obs, jnp.zeros(16, bool)))
    _, m1 = dqn.train_step(state, buf, jax.random.PRNGKey(2))
    shifted = state._replace(target_params=jax.tree_util.tree_map(lambda x: x + 0.5, state.target_params))
    _, m2 = dqn.train_step(shifted, buf, jax.random.PRNGKey(2))
    assert float(m1["loss"]) != float(m2["loss"])


def test_dqn__train_step_traces_once():
    dqn = make_dqn(OBS, DQNConfig(hidden=(8,), batch_size=8))
    state = dqn.init(jax.random.PRNGKey(0))
    buf = replay_add(replay_init(32, OBS), _batch(10))
    for k in range(3):
        state, _ = dqn.train_step(state, buf, jax.random.PRNGKey(k))
    assert dqn.train_step._cache_size() == 1
