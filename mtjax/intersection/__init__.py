"""RL Stop/Go control of RVs at unsignalized junctions (after Wang et al. 2023).

Public API::

    from mtjax.intersection import obs, reward, dqn
    from mtjax.intersection import ObsConfig, JunctionTraffic, DQNConfig, make_dqn
    from mtjax.intersection import coordination, policy, checkpoint, obs_v2, reservation, phases
"""

from mtjax.intersection import checkpoint, coordination, dqn, obs, obs_v2, phases, policy, reservation, reward
from mtjax.intersection.dqn import DQNConfig, DQNState, ReplayBuffer, Transitions, make_dqn
from mtjax.intersection.obs import JunctionTraffic, ObsConfig, obs_dim, observe, observe_fleet
from mtjax.intersection.reward import GO, STOP

__all__ = [
    "checkpoint",
    "coordination",
    "obs_v2",
    "phases",
    "policy",
    "reservation",
    "obs",
    "reward",
    "dqn",
    "ObsConfig",
    "JunctionTraffic",
    "obs_dim",
    "observe",
    "observe_fleet",
    "STOP",
    "GO",
    "DQNConfig",
    "DQNState",
    "ReplayBuffer",
    "Transitions",
    "make_dqn",
]
