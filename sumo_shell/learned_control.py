"""The learned Stop/Go policy v2 in the loop: the phase controller's machinery, a Q-network choosing.

``v2_observations`` turns one ``PhaseController.observe`` step into the v2
observation of each deciding RV (``mtjax.intersection.obs_v2``: who leads
each movement, RV or HV, what the junction serves and since when, who arrives
when, the ego's speed, distance and exit occupancy). ``LearnedController``
runs a v2 checkpoint (``mtjax.intersection.checkpoint``, ``observation: v2``): per step one jitted
observation and one jitted greedy choice for every deciding RV; a Go asks for
a reservation (so no choice can cause a collision), a Stop yields (it crosses
only where it blocks no one) or halts, as the checkpoint was trained.
The environment (``sumo_shell.envs``, ``observation="v2"``) uses the same
functions, so training and evaluation see the same numbers.
"""

from __future__ import annotations

import functools
import time

import jax
import numpy as np

from mtjax.intersection import obs_v2
from mtjax.intersection.checkpoint import Checkpoint, CheckpointError
from mtjax.intersection.dqn import QNetwork
from sumo_shell.actions import Actions
from sumo_shell.junction_state import bucket_size
from sumo_shell.junctions import JunctionLayout
from sumo_shell.network import RoadNetwork
from sumo_shell.phase_control import PhaseControlConfig, PhaseController, PhaseStep
from sumo_shell.state import Snapshot, StateView

__all__ = ["V2Observer", "LearnedController"]

_VEHICLE_SPACE_M = 7.5  # metres of lane a queued car takes


class V2Observer:
    """Builds v2 observations from a ``PhaseController``'s steps (jitted per padding size class)."""

    def __init__(self, ctrl: PhaseController, config: obs_v2.V2Config = obs_v2.V2Config()) -> None:
        self.ctrl = ctrl
        self.config = config
        graph = ctrl.network.graph
        self._capacity_m = np.maximum(np.asarray(graph.length, np.float64) * np.asarray(graph.lanes, np.float64), 1.0)
        self._conflicts = ctrl.movement_conflicts
        self._observe = functools.partial(_OBSERVE_V2, config=config)

    def __call__(self, step: PhaseStep, rows: np.ndarray) -> np.ndarray:
        """``(len(rows), v2_dim) float32`` for ``rows`` (indices into ``step.rows``)."""
        ctrl, snap = self.ctrl, step.snap
        n, a = step.rows.size, rows.size
        size, a_size = bucket_size(n, 64), bucket_size(a, _AGENT_ROWS)
        on = snap.segment >= 0
        per_seg = np.bincount(snap.segment[on], minlength=self._capacity_m.size)
        exit_seg = ctrl.exit_segment[step.jn[rows], step.grp[rows]]
        occ = np.where(exit_seg >= 0, per_seg[np.maximum(exit_seg, 0)] * _VEHICLE_SPACE_M / self._capacity_m[np.maximum(exit_seg, 0)], 0.0)
        out = self._observe(
            _pad(step.jn, size, -1), _pad(step.move, size, -1), _pad(step.dist, size, 0.0), _pad(step.speed, size, 0.0),
            _pad(step.wait, size, 0.0), _pad(step.is_rv, size, False), _pad(np.ones(n, bool), size, False),
            step.served_set, np.asarray(ctrl.phase_state.since_s, np.float32), self._conflicts,
            _pad(rows.astype(np.int32), a_size, 0), _pad(step.zone[rows].astype(np.float32), a_size, 1.0),
            _pad(ctrl.vmax[step.jn[rows], step.grp[rows]], a_size, 1.0), _pad(occ.astype(np.float32), a_size, 0.0),
        )  # fmt: skip
        return np.asarray(out)[:a]


# Shared by every controller of a process (a sweep worker's next job reuses the traces).
_OBSERVE_V2 = jax.jit(obs_v2.observe_v2, static_argnames=("config",))


@functools.lru_cache(maxsize=8)
def _greedy_actions(hidden: tuple[int, ...]):
    """Jitted ``(params, obs (B, D)) -> (B,) int`` greedy actions of a ``QNetwork(hidden)``."""
    net = QNetwork(hidden=hidden)
    return jax.jit(lambda p, o: net.apply(p, o).argmax(-1))


# Agents are padded to at least this many rows: each row count class is another compile of the observation and
# of the policy (16, 32 and 64 were three per process), and the policy's rows are independent.
_AGENT_ROWS = 64


def _pad(x: np.ndarray, size: int, value) -> np.ndarray:
    x = np.asarray(x)
    return np.concatenate([x, np.full(size - x.size, value, x.dtype)]) if size > x.size else x


class LearnedController:
    """A ``sumo_shell.loop.Controller``: the v2 policy chooses for every deciding RV; Gos through the reservation.

    Args:
      network, layout: the (unsignalized) network and its RV-controlled junctions.
      policy: a loaded v2 checkpoint (``meta["stop"]``: ``yield``, the default, or ``halt``).
      yields_by_rules: as ``PhaseController`` (False under ``allgreen`` physics); config: its settings (the speed bound).
    """

    name = "learned"

    def __init__(self, network: RoadNetwork, layout: JunctionLayout, policy: Checkpoint, *, yields_by_rules: bool = True,
                 config: PhaseControlConfig = PhaseControlConfig()) -> None:
        if policy.observation != "v2":
            raise CheckpointError(f"the learned controller needs a v2 checkpoint; this one observes {policy.observation!r}")
        self.ctrl = PhaseController(network, layout, config=config, yields_by_rules=yields_by_rules)
        self.observer = V2Observer(self.ctrl, policy.obs)
        self.policy = policy
        self._params = jax.device_put(policy.params)  # on the device once, not copied in every step's call
        self._greedy = _greedy_actions(tuple(policy.dqn.hidden))
        self.halt = policy.meta.get("stop", "yield") == "halt"
        self.counts = {"policy_decisions": 0, "policy_go": 0}
        self.policy_s = 0.0

    def on_step(self, snapshot: Snapshot, state: StateView) -> Actions:
        step = self.ctrl.observe(snapshot, state)
        agents = step.agents
        if agents.size == 0:
            return self.ctrl.act(step)
        t0 = time.perf_counter()
        obs = self.observer(step, agents)
        size = bucket_size(agents.size, _AGENT_ROWS)
        padded = np.concatenate([obs, np.zeros((size - agents.size, obs.shape[1]), np.float32)]) if size > agents.size else obs
        go = np.asarray(self._greedy(self._params, padded))[: agents.size] == 1
        self.counts["policy_decisions"] += int(agents.size)
        self.counts["policy_go"] += int(go.sum())
        self.policy_s += time.perf_counter() - t0
        return self.ctrl.act(step, go, halt=self.halt)

    def stats(self) -> dict:
        return {**self.ctrl.stats(), **self.counts, "policy_s": round(self.policy_s, 3)}
