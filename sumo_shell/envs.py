"""A PettingZoo ``ParallelEnv`` for Stop/Go control at RV-controlled junctions.

Agents are RVs deciding at a controlled junction: an agent appears when an RV
enters the control zone of a junction it has not been granted yet (leading
its lane, a movement the junction can hold) and leaves (``terminated``) when
its decision there is over: it was granted and crosses, or it left. Its id is
``"<SUMO vehicle id>@<junction id>"`` (``#2``, ``#3``, ... for a later visit
to the same junction). Each ``step`` takes one action per live agent,
``0`` (Stop: halt at the line) or ``1`` (Go: ask for a reservation), applies
them, and advances SUMO to the next step where some RV must decide.

**Go acts through the reservation** (``sumo_shell.phase_control``, the
``phase`` controller's machinery): a Go is granted only when the RV's path
through the junction is clear of every vehicle that has the right of way or
is already inside, so no action a policy takes can cause a collision. HVs
drive by SUMO's rules. Granted RVs that are re-checked, right turners and
U-turners are handled by the controller, not by the policy.

Observation: the policy's vector (``mtjax.intersection.obs``, Wang et al.'s
queue length, average wait and internal occupancy of the 8 movements rotated
to the ego's, and its distance), a ``Box(0, 1, (97,))``. Reward: an injected
``reward_fn(DecisionOutcome) -> (n,) float`` (default ``paper_reward``;
``junction_delay_reward`` pays for the junction's delay, all vehicles).
``infos`` carry the junction, movement, vehicle, distance and ``phase_go``
(the phase rule's choice for the agent: its movement is served; an imitation label).
``observation="v2"`` gives ``mtjax.intersection.obs_v2``'s 69 values instead;
``stop="yield"`` makes a Stop yield rather than halt (the phase rule's unserved
semantics: with ``go = phase_go`` the environment runs the phase rule exactly).

Built from a network (default: the embedded city), a generated time of day or
a user's route files, and the junction physics (``priority``: the junctions
unsignalized, human drivers yield by SUMO's rules; ``allgreen``: the paper's,
lights forced green). Seeding: ``reset(seed=s)`` runs demand and SUMO with
``s``; each later ``reset()`` without a seed takes the next seed.
``render_mode="human"`` runs ``sumo-gui`` (needs a display).
"""

from __future__ import annotations

import functools
import os
import shutil
import tempfile
from pathlib import Path
from typing import Callable, Mapping, NamedTuple

import jax
import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from mtjax.intersection.obs import JunctionTraffic, ObsConfig, obs_dim, observe_fleet
from mtjax.intersection.obs_v2 import V2Config, v2_dim
from sumo_shell.actions import NO_ACTIONS, Actions
from sumo_shell.demand import UserDemand, check_demand, user_run
from sumo_shell.junction_state import Approaches, InnerVehicles, traffic_arrays
from sumo_shell.junctions import load_junctions, why_none_controlled
from sumo_shell.learned_control import V2Observer
from sumo_shell.loop import StepLoop
from sumo_shell.network import NetworkError, RoadNetwork, load_network
from sumo_shell.phase_control import PhaseController, PhaseStep
from sumo_shell.physics import Physics
from sumo_shell.scenarios import TIMES_OF_DAY, build_scenario, scenario_config
from sumo_shell.session import SessionConfig, SumoSession
from sumo_shell.state import WAITING_SPEED, Snapshot, StateView

__all__ = ["StopGoEnv", "DecisionOutcome", "paper_reward", "junction_delay_reward", "STOP", "GO"]

STOP, GO = 0, 1


class DecisionOutcome(NamedTuple):
    """What the agents of one ``step`` did and what followed (``n`` agents, numpy).

    Attributes:
      obs: ``(n, D) float32`` the observation each agent acted on.
      action: ``(n,) int32`` 0 Stop / 1 Go.
      granted: ``(n,) bool`` a Go the reservation granted.
      junction: ``(n,) int32`` junction index; movement: ``(n,) int32`` 0..7.
      junction_delay_s: ``(n,) float32`` halted vehicle-seconds (every vehicle, approaches within the queue
        zone and inside) at the agent's junction from its decision to the next decision step.
      elapsed_s: ``()`` seconds simulated from the decision to the next decision step.
    """

    obs: np.ndarray
    action: np.ndarray
    granted: np.ndarray
    junction: np.ndarray
    movement: np.ndarray
    junction_delay_s: np.ndarray
    elapsed_s: float


RewardFn = Callable[[DecisionOutcome], np.ndarray]


def paper_reward(o: DecisionOutcome, *, penalty: float = 1.0) -> np.ndarray:
    """Wang et al.'s local reward: ``+w`` for Go, ``-w`` for Stop (``w`` the ego direction's normalised wait),
    ``-penalty`` for a Go the reservation refused."""
    w = o.obs[:, 1]
    r = np.where(o.action == GO, w, -w) - penalty * ((o.action == GO) & ~o.granted)
    return r.astype(np.float32)


def junction_delay_reward(o: DecisionOutcome, *, scale_s: float = 60.0) -> np.ndarray:
    """Minus the junction's delay (every vehicle's halted seconds there) until the next decision, per ``scale_s``."""
    return (-o.junction_delay_s / scale_s).astype(np.float32)


class _DecisionPoint:
    """The loop's controller: observes each step, acts alone when no RV must decide, else waits for the policy."""

    name = "stopgo_env"

    def __init__(self, ctrl: PhaseController, queue_zone_m: float) -> None:
        self.ctrl = ctrl
        self.queue_zone_m = queue_zone_m
        self.pending: PhaseStep | None = None
        self.delay = np.zeros(ctrl.tables.n, np.float64)  # halted vehicle-seconds per junction since the last decision
        self.elapsed_s = 0.0

    def on_step(self, snap: Snapshot, state: StateView) -> Actions:
        step = self.ctrl.observe(snap, state)
        halted = (step.speed < WAITING_SPEED) & (step.dist <= self.queue_zone_m)
        np.add.at(self.delay, step.jn[halted], step.dt)
        self.elapsed_s += step.dt
        if step.agents.size:
            self.pending = step
            return NO_ACTIONS
        return self.ctrl.act(step)

    def stats(self) -> dict:
        return self.ctrl.stats()


_MAX_SEED = 2**31 - 1  # SUMO's --seed is a C int


class StopGoEnv(ParallelEnv):
    """Stop/Go control as a PettingZoo ``ParallelEnv`` (see the module docstring).

    Args:
      net: a ``RoadNetwork``, a ``.net.xml[.gz]`` path, or None for the embedded default city.
      scenario: generated time of day (``sumo_shell.scenarios.TIMES_OF_DAY``), when no ``routes``.
      routes: a user's SUMO route files instead (``rv_rate`` of their passenger cars drawn as RVs).
      physics: ``priority`` or ``allgreen``.
      rv_rate: RV share of the demand (a generated scenario spawns RVs at this probability).
      episode_steps: SUMO steps (s) per episode.
      demand_scale: multiplies a generated scenario's inflows (default: 0.45 on the embedded city, else 1).
      reward_fn: ``DecisionOutcome -> (n,) float`` rewards.
      observation: ``paper`` (Wang et al.'s 97 values) or ``v2`` (``mtjax.intersection.obs_v2``, 69 values).
      stop: ``halt`` (a Stop halts at the line) or ``yield`` (it still asks for a reservation as a movement
        the phase does not serve: granted only where it blocks no one; the phase rule's semantics).
      render_mode: None or ``"human"`` (sumo-gui).
    """

    metadata = {"render_modes": ["human"], "name": "mtjax_stopgo_v0", "is_parallelizable": True}

    def __init__(
        self,
        net: RoadNetwork | str | Path | None = None,
        *,
        scenario: str = "evening",
        routes: tuple[str, ...] | list[str] | None = None,
        physics: str = "priority",
        rv_rate: float = 0.6,
        episode_steps: int = 600,
        demand_scale: float | None = None,
        reward_fn: RewardFn = paper_reward,
        observation: str = "paper",
        stop: str = "halt",
        render_mode: str | None = None,
    ) -> None:
        from sumo_shell.default_net import EMBEDDED_DEMAND_SCALE, default_network
        from sumo_shell.unsignalize import unsignalized

        if render_mode not in (None, "human"):
            raise ValueError(f"render_mode {render_mode!r}: choose None or 'human'")
        if render_mode == "human" and not os.environ.get("DISPLAY") and os.name != "nt":
            raise ValueError("render_mode='human' runs sumo-gui, which needs a display (DISPLAY is not set)")
        if not routes and scenario not in TIMES_OF_DAY:
            raise ValueError(f"unknown scenario {scenario!r}; choose from {', '.join(TIMES_OF_DAY)}")
        def real(v) -> bool:
            return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, (bool, np.bool_))

        if not (real(rv_rate) and 0.0 < float(rv_rate) <= 1.0):
            raise ValueError(f"rv_rate {rv_rate!r} is not a number in (0, 1]")
        if not (real(episode_steps) and np.isfinite(episode_steps) and int(episode_steps) == episode_steps
                and int(episode_steps) >= 1):  # fmt: skip
            raise ValueError(f"episode_steps {episode_steps!r} is not a positive whole number of steps")
        if demand_scale is not None and not (real(demand_scale) and np.isfinite(demand_scale) and demand_scale > 0):
            raise ValueError(f"demand_scale {demand_scale!r} is not a finite number > 0 (None: the default)")
        if observation not in ("paper", "v2"):
            raise ValueError(f"observation {observation!r}: choose 'paper' (Wang et al.'s) or 'v2'")
        if stop not in ("halt", "yield"):
            raise ValueError(f"stop {stop!r}: choose 'halt' or 'yield'")
        if not callable(reward_fn):
            raise TypeError("reward_fn must be a function DecisionOutcome -> (n,) rewards")
        base = net if isinstance(net, RoadNetwork) else load_network(default_network() if net is None else net)
        embedded = net is None or Path(base.path).resolve() == Path(default_network()).resolve()
        self.physics = Physics(physics)
        self._green: tuple[str, ...] = ()
        if self.physics.unsignalizes:
            self.network, self.layout = unsignalized(base)
        else:  # allgreen: the network keeps its lights, forced to G at the controlled junctions
            self.network, self.layout = base, load_junctions(base.path)
            self._green = tuple(sorted({t for j in self.layout.controlled for t in j.tl_ids}))
        if not self.layout.controlled:
            raise NetworkError(f"{Path(base.path).name}: no junction RVs can control ({why_none_controlled(self.layout)})")
        self.scenario = scenario
        if isinstance(routes, (str, os.PathLike)):  # one route file, not its characters
            routes = (routes,)
        self.routes = tuple(str(Path(r).resolve()) for r in routes) if routes else ()
        for r in self.routes:
            if not Path(r).is_file():
                raise FileNotFoundError(f"route file {r} not found")
        if self.routes:  # unknown edges, junk, unsorted departures: one line now, not libsumo's at reset()
            check_demand(UserDemand(self.routes), self.network)
        self.rv_rate = float(rv_rate)
        self.episode_steps = int(episode_steps)
        self.demand_scale = demand_scale if demand_scale is not None else (EMBEDDED_DEMAND_SCALE if embedded else 1.0)
        self.reward_fn = reward_fn
        self.render_mode = render_mode
        self.observation = observation
        self.halt = stop == "halt"
        self.obs_config = ObsConfig() if observation == "paper" else V2Config()
        dim = obs_dim(self.obs_config) if observation == "paper" else v2_dim(self.obs_config)
        self._observation_space = spaces.Box(0.0, 1.0, (dim,), np.float32)
        self._action_space = spaces.Discrete(2)
        self._observe = jax.jit(lambda t, j, d, m: observe_fleet(t, j, d, m, config=ObsConfig()))
        self._seed = 0
        self._episode = -1
        self._tmp: Path | None = None
        self._session: SumoSession | None = None
        self._loop: StepLoop | None = None
        self._point: _DecisionPoint | None = None
        self.agents: list[str] = []
        self.possible_agents: list[str] = []
        self._live: dict[str, dict] = {}  # agent -> its decision row, obs and info
        self._final: dict = {}  # stats of the last finished episode
        self._steps = 0

    # spaces ---------------------------------------------------------------
    @functools.lru_cache(maxsize=None)
    def observation_space(self, agent: str) -> spaces.Box:
        return self._observation_space

    @functools.lru_cache(maxsize=None)
    def action_space(self, agent: str) -> spaces.Discrete:
        return self._action_space

    # episodes -------------------------------------------------------------
    def reset(self, seed: int | None = None, options: dict | None = None):
        """Starts an episode (a fresh SUMO run); returns ``(observations, infos)`` of the first deciding RVs."""
        nxt = self._seed + (1 if self._episode >= 0 else 0) if seed is None else seed
        if isinstance(nxt, (bool, np.bool_)) or not isinstance(nxt, (int, np.integer)) or not 0 <= nxt <= _MAX_SEED:
            raise ValueError(f"seed {nxt!r} is not an integer in [0, {_MAX_SEED}] (SUMO's seed is a C int)")
        self._close_session()  # checked first: a refused seed leaves the running episode as it was
        self.agents = []
        self._seed = int(nxt)
        self._episode += 1
        self._tmp = Path(tempfile.mkdtemp(prefix="mtjax_env_"))
        rule = None
        if self.routes:
            sumocfg, rule = user_run(self.network.path, UserDemand(self.routes), self._tmp, steps=self.episode_steps,
                                     rv_share=self.rv_rate, seed=self._seed)  # fmt: skip
        else:
            cfg = scenario_config(self.scenario, spawn_rv_rate=self.rv_rate, seed=self._seed, demand_scale=self.demand_scale)
            sumocfg = build_scenario(self.network, cfg, self._tmp, end_s=self.episode_steps + 1).sumocfg
        config = SessionConfig(sumocfg=sumocfg, seed=self._seed, lane_positions=True, extra_args=self.physics.sumo_args(),
                               gui=self.render_mode == "human")  # fmt: skip
        try:
            self._session = SumoSession(config, self.network, rv_rule=rule).start()
        except RuntimeError as e:
            self._close_session()
            raise RuntimeError(f"{e}: close() the other environment or session first") from None
        if self._green:
            self._session.force_green(self._green)
        ctrl = PhaseController(self.network, self.layout, yields_by_rules=self.physics.unsignalizes)
        self._point = _DecisionPoint(ctrl, ctrl.config.queue_zone_m)
        self._v2 = V2Observer(ctrl, self.obs_config) if self.observation == "v2" else None
        self._loop = StepLoop(self._session, self._point)
        self._seen: dict[str, int] = {}
        self.agents, self.possible_agents, self._live = [], [], {}
        self._steps = 0
        ended = self._advance()
        obs, infos = self._new_agents(ended)
        return obs, infos

    def step(self, actions: dict):
        """One decision per live agent (0 Stop, 1 Go); returns ``(obs, rewards, terminations, truncations, infos)``."""
        if self._loop is None:
            raise RuntimeError("the episode is over (or never started): call reset()")
        if not isinstance(actions, Mapping):
            raise TypeError(f"actions must be a dict {{agent id: 0 or 1}}, got {type(actions).__name__}")
        live = list(self.agents)
        unknown = [a for a in actions if a not in self._live]
        if unknown:
            raise ValueError(f"{unknown[0]!r} is not a live agent ({len(live)} live now)")
        missing = [a for a in live if a not in actions]
        if missing:
            raise ValueError(f"no action for live agent {missing[0]!r} (every live agent acts each step)")
        go = np.zeros(len(live), bool)
        for k, a in enumerate(live):
            value = actions[a]
            if getattr(value, "shape", None) == ():  # a 0-d numpy or JAX array (jnp.argmax(q))
                value = np.asarray(value).item()
            if not isinstance(value, (int, np.integer)) or isinstance(value, (bool, np.bool_)) or value not in (STOP, GO):
                raise ValueError(f"action {value!r} for agent {a!r} is not 0 (Stop) or 1 (Go)")
            go[k] = value == GO
        point, ctrl = self._point, self._point.ctrl
        step = point.pending
        rows = np.array([self._live[a]["row"] for a in live], np.int64)
        assert np.array_equal(rows, step.agents), "live agents are kept in the order of step.agents"
        self._session.apply(ctrl.act(step, go, halt=self.halt))
        vids = step.snap.vid[step.rows[rows]]
        granted = np.array([ctrl.is_granted(int(v)) for v in vids], bool)
        point.pending = None
        point.delay[:] = 0.0
        point.elapsed_s = 0.0
        ended = self._advance()
        outcome = DecisionOutcome(
            np.stack([self._live[a]["obs"] for a in live]) if live else np.zeros((0, self._observation_space.shape[0]), np.float32),
            go.astype(np.int32), granted, step.jn[rows].astype(np.int32), step.move[rows].astype(np.int32),
            point.delay[step.jn[rows]].astype(np.float32), point.elapsed_s,
        )  # fmt: skip
        raw = self.reward_fn(outcome) if live else np.zeros(0, np.float32)
        try:
            rewards = np.asarray(raw, np.float32).reshape(-1)
        except (TypeError, ValueError):
            raise ValueError(f"reward_fn returned {type(raw).__name__} {raw!r:.40}, not {len(live)} numbers") from None
        if rewards.size != len(live) or raw is None:
            raise ValueError(f"reward_fn returned {0 if raw is None else rewards.size} rewards for {len(live)} agents")
        if not np.isfinite(rewards).all():
            raise ValueError(f"reward_fn returned {int(np.sum(~np.isfinite(rewards)))} NaN/inf of {len(live)} rewards")
        old = {a: self._live[a] for a in live}
        obs, infos = self._new_agents(ended, old)
        still = set(self.agents)
        out_obs = {a: old[a]["obs"] for a in live if a not in still}
        out_obs.update(obs)
        out_infos = {a: old[a]["info"] for a in live if a not in still}
        out_infos.update(infos)
        rew = {a: float(r) for a, r in zip(live, rewards.tolist())}
        rew.update({a: 0.0 for a in obs if a not in rew})
        keys = list(dict.fromkeys([*live, *obs]))
        terminated = {a: (a not in still) and not ended for a in keys}
        truncated = {a: ended for a in keys}
        return out_obs, rew, terminated, truncated, out_infos

    def _advance(self) -> bool:
        """Steps SUMO until an RV must decide; True when the episode is over (steps done or nobody left)."""
        point = self._point
        while self._steps < self.episode_steps:
            self._loop.step()
            self._steps += 1
            if point.pending is not None:
                return False
            if self._session.vehicles_remaining() == 0:
                break
        if point.pending is not None:  # the last step wants decisions: let the controller make them
            self._session.apply(point.ctrl.act(point.pending))
            point.pending = None
        self._final = self._stats_now()
        self._close_session()  # the episode is over: libsumo is free for another run in this process
        return True

    def _new_agents(self, ended: bool, old: dict | None = None) -> tuple[dict, dict]:
        """The deciding RVs of the pending step as agents (kept ids for RVs still deciding at the same junction)."""
        old = old or {}
        point = self._point
        if ended or point.pending is None:
            self.agents, self._live = [], {}
            return {}, {}
        step = point.pending
        rows = step.agents
        vids = step.snap.vid[step.rows[rows]]
        obs = self._observations(step, rows) if self._v2 is None else self._v2(step, rows)
        state = self._session.state
        live, out_obs, out_info = {}, {}, {}
        prev_by_key = {(o["vid"], o["junction"]): a for a, o in old.items()}
        for k, (r, v) in enumerate(zip(rows.tolist(), vids.tolist())):
            j = int(step.jn[r])
            agent = prev_by_key.get((v, j))
            if agent is None:
                name = f"{state.sumo_id(v)}@{self.layout.controlled[j].id}"
                visit = self._seen.get(name, 0) + 1
                self._seen[name] = visit
                agent = name if visit == 1 else f"{name}#{visit}"
                self.possible_agents.append(agent)
            info = {"junction": self.layout.controlled[j].id, "movement": int(step.move[r]), "vehicle": state.sumo_id(v),
                    "distance_m": float(step.dist[r]), "phase_go": bool(step.served[r])}  # fmt: skip
            live[agent] = {"row": r, "vid": v, "junction": j, "obs": obs[k], "info": info}
            out_obs[agent], out_info[agent] = obs[k], info
        self._live = live
        self.agents = list(live)
        return out_obs, out_info

    def _observations(self, step: PhaseStep, rows: np.ndarray) -> np.ndarray:
        """``(len(rows), 97) float32`` Wang et al.'s observation of each deciding RV (movement-level)."""
        ctrl = self._point.ctrl
        appr, inner = step.appr, step.inner
        j = appr.junction
        move = np.where(j >= 0, ctrl.movement[np.maximum(j, 0), np.maximum(appr.direction, 0)], -1).astype(np.int32)
        appr_m = Approaches(j, move, appr.dist_m, appr.wait_s)
        inner_m = InnerVehicles(inner.row, inner.junction, ctrl.movement[inner.junction, inner.direction] if inner.row.size
                                else inner.direction, inner.frac, inner.progress_m)  # fmt: skip
        fields = traffic_arrays(ctrl.tables, appr_m, inner_m, queue_zone_m=ctrl.config.queue_zone_m)
        traffic = JunctionTraffic(*fields)
        n = rows.size
        size = max(16, 1 << max(n - 1, 0).bit_length())
        ej = np.zeros(size, np.int32)
        ed = np.zeros(size, np.int32)
        dist = np.zeros(size, np.float32)
        ej[:n], ed[:n], dist[:n] = step.jn[rows], step.move[rows], step.dist[rows]
        return np.asarray(self._observe(traffic, ej, ed, dist))[:n]

    # lifecycle -----------------------------------------------------------
    def render(self) -> None:
        """Nothing to draw: ``render_mode="human"`` shows the run in sumo-gui as it goes."""
        return None

    def stats(self) -> dict:
        """This episode's controller counts (grants, refusals, holds, policy stops) and run metrics, so far or final."""
        return self._stats_now() if self._loop is not None else dict(self._final)

    def _stats_now(self) -> dict:
        res = self._loop.result()
        return {"controller": res.controller, "metrics": res.metrics, "seed": self._seed, "steps": self._steps}

    def _close_session(self) -> None:
        if self._session is not None:
            self._session.close()
            self._session = None
        if self._tmp is not None:
            shutil.rmtree(self._tmp, ignore_errors=True)
            self._tmp = None
        self._loop = None

    def close(self) -> None:
        self._close_session()
        self.agents = []

    def __del__(self) -> None:
        try:
            self._close_session()
        except Exception:
            pass
