"""One batched call per simulation step: observe, choose, coordinate for every deciding RV."""

from __future__ import annotations

import functools
from typing import Callable

import jax
import jax.numpy as jnp

from mtjax.intersection.coordination import coordinate
from mtjax.intersection.dqn import QNetwork, epsilon_greedy
from mtjax.intersection.obs import JunctionTraffic, ObsConfig, conflicting_wait, ego_direction_wait, observe_fleet
from mtjax.intersection.reward import REWARDS, conflict_penalty, pressure_reward, reward

__all__ = ["make_policy"]


@functools.lru_cache(maxsize=16)
def make_policy(
    network: QNetwork, config: ObsConfig = ObsConfig(), *, lambda_l: float = 1.0, penalty: float = 1.0,
    reward_kind: str = "paper",
) -> Callable:
    """Returns the jitted per-step policy (memoised: equal arguments give the same function, so the
    controllers of one process share its traces).

    ``policy(params, key, traffic, ego_junction, ego_dir, ego_dist_m, mask,
    conflicts, occupied, epsilon) -> (key, obs, action, executed, conflicted, reward)``;
    ``reward`` is ``lambda_l * r_L + p_c`` of the chosen action: ``r_L`` the paper's
    (``reward_kind="paper"``, ``reward.reward``) or ``reward.pressure_reward`` (``"pressure"``).

    Args (of the returned function):
      params: Q-network parameters.
      key: PRNG key for exploration.
      traffic: ``JunctionTraffic`` with a leading junction axis ``(n_junctions, ...)``.
      ego_junction, ego_dir: ``(n_rv,) int32``; ego_dist_m: ``(n_rv,) float32`` metres
        along the route to the entrance line, rows in the order the coordination
        takes them (nearest first); mask: ``(n_rv,) bool`` real rows.
      conflicts: ``(n_junctions, 8, 8) bool``; occupied: ``(n_junctions, 8) bool``
        (see ``coordination.coordinate``).
      epsilon: ``() float32`` exploration rate (0: greedy).

    Returns:
      the next PRNG key; obs ``(n_rv, obs_dim) float32``; action ``(n_rv,) int32``
      chosen (0 Stop, 1 Go); executed ``(n_rv,) int32`` after coordination;
      conflicted ``(n_rv,) bool``; reward ``(n_rv,) float32``.
    """

    if reward_kind not in REWARDS:
        raise ValueError(f"unknown reward {reward_kind!r}; choose from {', '.join(REWARDS)}")

    def policy(params, key, traffic: JunctionTraffic, ego_junction, ego_dir, ego_dist_m, mask, conflicts, occupied, epsilon):
        obs = observe_fleet(traffic, ego_junction, ego_dir, ego_dist_m, config=config)
        greedy = jnp.argmax(network.apply(params, obs), axis=-1).astype(jnp.int32)
        key, k_explore, k_random = jax.random.split(key, 3)
        action = epsilon_greedy(k_explore, k_random, greedy, epsilon)
        executed, conflicted, _ = coordinate(conflicts, occupied, ego_junction, ego_dir, action, mask)
        w = ego_direction_wait(obs)
        if reward_kind == "paper":
            r = reward(action, w, conflicted, lambda_l=lambda_l, penalty=penalty)
        else:
            w_c = conflicting_wait(obs, conflicts[ego_junction, ego_dir], ego_dir)
            r = lambda_l * pressure_reward(action, w, w_c) + conflict_penalty(action, conflicted, penalty=penalty)
        return key, obs, action, executed, conflicted, r

    return jax.jit(policy)
