"""Double DQN for the shared Stop/Go policy: Q-network, replay buffer, acting, training.

Pure functions over pytrees (optax style): ``init`` builds a ``DQNState``,
``act`` picks epsilon-greedy actions for a padded batch of deciding RVs,
``train_step`` samples the replay buffer and takes one Adam step on the
double-DQN Huber loss (online net picks ``a'``, target net values it); the
target network is copied from the online one every ``target_period`` steps.
Jit at the outside: ``make_dqn`` returns the three functions already jitted.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import optax

__all__ = [
    "N_ACTIONS",
    "DQNConfig",
    "QNetwork",
    "ReplayBuffer",
    "Transitions",
    "DQNState",
    "DQN",
    "replay_init",
    "replay_add",
    "replay_sample",
    "epsilon_greedy",
    "make_dqn",
]

N_ACTIONS = 2  # 0 Stop, 1 Go


@dataclass(frozen=True)
class DQNConfig:
    """Static training settings.

    Attributes:
      hidden: widths of the MLP's hidden layers.
      learning_rate: Adam step size.
      gamma: discount per decision.
      batch_size: transitions per train step.
      target_period: train steps between target-network copies.
      huber_delta: Huber loss threshold.
      max_grad_norm: global gradient clipping.
    """

    hidden: tuple[int, ...] = (128, 128)
    learning_rate: float = 1e-3
    gamma: float = 0.99
    batch_size: int = 128
    target_period: int = 100
    huber_delta: float = 1.0
    max_grad_norm: float = 10.0


class QNetwork(nn.Module):
    """MLP ``(..., obs_dim) -> (..., 2)`` Q-values (Stop, Go)."""

    hidden: tuple[int, ...] = (128, 128)

    @nn.compact
    def __call__(self, obs):
        x = obs
        for width in self.hidden:
            x = nn.relu(nn.Dense(width)(x))
        return nn.Dense(N_ACTIONS)(x)


class Transitions(NamedTuple):
    obs: jax.Array  # (n, obs_dim) float32
    action: jax.Array  # (n,) int32
    reward: jax.Array  # (n,) float32
    next_obs: jax.Array  # (n, obs_dim) float32
    done: jax.Array  # (n,) bool, episode (decision) ended: no bootstrap


class ReplayBuffer(NamedTuple):
    """Circular buffer of fixed capacity; ``data`` rows ``[0, size)`` are filled."""

    data: Transitions  # leading axis (capacity,)
    pos: jax.Array  # () int32, next row to write
    size: jax.Array  # () int32, filled rows, <= capacity


def replay_init(capacity: int, obs_dim: int) -> ReplayBuffer:
    """An empty buffer of ``capacity`` rows."""
    z = jnp.zeros
    data = Transitions(
        z((capacity, obs_dim), jnp.float32),
        z((capacity,), jnp.int32),
        z((capacity,), jnp.float32),
        z((capacity, obs_dim), jnp.float32),
        z((capacity,), bool),
    )
    return ReplayBuffer(data, jnp.zeros((), jnp.int32), jnp.zeros((), jnp.int32))


def replay_add(buffer: ReplayBuffer, batch: Transitions, mask: jax.Array | None = None) -> ReplayBuffer:
    """Writes the masked rows of a padded batch ``(n, ...)`` after ``pos``, wrapping around.

    If more than ``capacity`` valid rows come at once, which of them are kept
    is unspecified; keep ``n <= capacity``.
    """
    capacity = buffer.data.action.shape[0]
    n = batch.action.shape[0]
    mask = jnp.ones((n,), bool) if mask is None else jnp.asarray(mask, bool)
    offset = jnp.cumsum(mask.astype(jnp.int32)) - 1
    rows = jnp.where(mask, (buffer.pos + offset) % capacity, capacity)  # row `capacity` is dropped
    data = jax.tree_util.tree_map(
        lambda store, new: store.at[rows].set(new.astype(store.dtype), mode="drop"), buffer.data, batch
    )
    added = mask.sum().astype(jnp.int32)
    return ReplayBuffer(data, (buffer.pos + added) % capacity, jnp.minimum(buffer.size + added, capacity))


def replay_sample(buffer: ReplayBuffer, key: jax.Array, batch_size: int) -> Transitions:
    """``batch_size`` rows drawn uniformly with replacement from the filled part (needs ``size >= 1``)."""
    idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(buffer.size, 1))
    return jax.tree_util.tree_map(lambda x: x[idx], buffer.data)


def epsilon_greedy(k_explore: jax.Array, k_random: jax.Array, greedy: jax.Array, epsilon) -> jax.Array:
    """``(n,) int32`` actions: a uniform random action with probability ``epsilon``, else ``greedy``."""
    n = greedy.shape[0]
    explore = jax.random.uniform(k_explore, (n,)) < epsilon
    return jnp.where(explore, jax.random.randint(k_random, (n,), 0, N_ACTIONS), greedy).astype(jnp.int32)


class DQNState(NamedTuple):
    params: dict
    target_params: dict
    opt_state: optax.OptState
    steps: jax.Array  # () int32, train steps taken


class DQN(NamedTuple):
    """The jitted entry points built by ``make_dqn``.

    ``init(key) -> DQNState``;
    ``act(params, key, obs (n, obs_dim), epsilon) -> (n,) int32`` epsilon-greedy;
    ``greedy(params, obs) -> (n,) int32``;
    ``train_step(state, buffer, key) -> (DQNState, {"loss", "q_mean"})``.
    """

    init: Callable
    act: Callable
    greedy: Callable
    train_step: Callable
    network: QNetwork


def make_dqn(obs_dim: int, config: DQNConfig = DQNConfig()) -> DQN:
    """Builds the network, the optimiser and the jitted DQN functions."""
    net = QNetwork(hidden=tuple(config.hidden))
    tx = optax.chain(optax.clip_by_global_norm(config.max_grad_norm), optax.adam(config.learning_rate))

    def init(key):
        params = net.init(key, jnp.zeros((1, obs_dim), jnp.float32))
        return DQNState(params, params, tx.init(params), jnp.zeros((), jnp.int32))

    def greedy(params, obs):
        return jnp.argmax(net.apply(params, obs), axis=-1).astype(jnp.int32)

    def act(params, key, obs, epsilon):
        k_explore, k_random = jax.random.split(key)
        return epsilon_greedy(k_explore, k_random, greedy(params, obs), epsilon)

    def loss_fn(params, target_params, batch: Transitions):
        q = net.apply(params, batch.obs)
        q_taken = jnp.take_along_axis(q, batch.action[:, None], axis=-1)[:, 0]
        next_a = jnp.argmax(net.apply(params, batch.next_obs), axis=-1)  # online net chooses
        next_q = jnp.take_along_axis(net.apply(target_params, batch.next_obs), next_a[:, None], axis=-1)[:, 0]
        target = batch.reward + config.gamma * (1.0 - batch.done.astype(jnp.float32)) * next_q
        td = q_taken - jax.lax.stop_gradient(target)
        return optax.huber_loss(td, delta=config.huber_delta).mean(), q_taken.mean()

    def train_step(state: DQNState, buffer: ReplayBuffer, key):
        batch = replay_sample(buffer, key, config.batch_size)
        (loss, q_mean), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params, state.target_params, batch)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        steps = state.steps + 1
        target = optax.periodic_update(params, state.target_params, steps, config.target_period)
        return DQNState(params, target, opt_state, steps), {"loss": loss, "q_mean": q_mean}

    return DQN(jax.jit(init), jax.jit(act), jax.jit(greedy), jax.jit(train_step), net)
