"""The Stop/Go controller: RVs at RV-controlled junctions decide with one shared policy.

Per step (``on_step``): route look-ahead for every vehicle, the lane of each
vehicle inside a controlled junction, the padded ``JunctionTraffic``, then
one jitted call (``mtjax.intersection.policy``) observes, chooses and
coordinates for every deciding RV (an RV within ``control_zone_m`` of the
entrance line along its route, not yet granted). Stop is returned as a speed
command that halts the RV at the line with a comfortable deceleration
(one each step), Go releases it to SUMO's own driving (``RELEASE``) and
commits it until it has crossed. HVs follow SUMO's
priority rules. Transitions for learning are kept only when ``learn=True``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from mtjax.intersection import reward as rw
from mtjax.intersection.dqn import QNetwork, Transitions
from mtjax.intersection.obs import JunctionTraffic, ObsConfig
from mtjax.intersection.policy import make_policy
from sumo_shell.actions import RELEASE, ActionList, Actions
from sumo_shell.junction_state import (RouteLookahead, hold_speeds, ids_in, inner_vehicles, junction_tables, lane_leaders,
                                      rows_of, traffic_arrays)
from sumo_shell.junctions import JunctionLayout, why_none_controlled
from sumo_shell.network import NetworkError, RoadNetwork
from sumo_shell.state import WAITING_SPEED, Snapshot, StateView

__all__ = ["StopGoConfig", "StopGoController"]


@dataclass(frozen=True)
class StopGoConfig:
    """Controller settings.

    Attributes:
      control_zone_m: an RV decides while within this distance (along its route) of the line.
      queue_zone_m: vehicles this close to the line count in their direction's queue.
      comfort_decel: m/s^2, the deceleration a Stop plans with.
      stop_margin_m: metres before the line where a stopped RV halts.
      commit_block_m: a granted RV blocks conflicting Gos once this close to the line (and while inside).
      commit_timeout_s: a granted RV that has not entered after this long decides again.
      halted_inside_blocks: a vehicle halted inside the junction (a left-turner yielding at
        SUMO's internal stop line, say) holds its direction too; off by default: it yields
        by SUMO's rules, and counting it blocked most Gos at the large OSM junctions.
      lambda_l: weight of the local reward ``r_L``.
      conflict_penalty: ``-p_c`` for an overridden Go.
      reward: ``paper`` (``r_L = +-w``) or ``pressure`` (``mtjax.intersection.reward.pressure_reward``);
        only used when learning.
    """

    control_zone_m: float = 30.0
    queue_zone_m: float = 100.0
    comfort_decel: float = 2.5
    stop_margin_m: float = 1.0
    commit_block_m: float = 10.0
    commit_timeout_s: float = 20.0
    halted_inside_blocks: bool = False
    lambda_l: float = 1.0
    conflict_penalty: float = 1.0
    reward: str = "paper"


class StopGoController:
    """A ``sumo_shell.loop.Controller`` running Stop/Go control at ``layout``'s junctions.

    Args:
      network: the (unsignalized) network the session runs.
      layout: the controlled junctions of that network.
      params: Q-network parameters; network: the ``QNetwork`` they belong to.
      obs_config: observation caps (the checkpoint's).
      config: controller settings.
      epsilon: exploration rate (may be changed between steps; 0 evaluates).
      seed: PRNG seed of exploration.
      learn: keep transitions for ``drain_transitions``.
    """

    name = "stopgo"

    def __init__(
        self,
        network: RoadNetwork,
        layout: JunctionLayout,
        params,
        q_network: QNetwork,
        *,
        obs_config: ObsConfig = ObsConfig(),
        config: StopGoConfig = StopGoConfig(),
        epsilon: float = 0.0,
        seed: int = 0,
        learn: bool = False,
    ) -> None:
        if not layout.controlled:
            raise NetworkError(f"{layout.path.name}: no RV-controllable junction ({why_none_controlled(layout)})")
        self.network = network
        self.tables = junction_tables(layout, network)
        self.lookahead = RouteLookahead(self.tables, network, reach_m=max(config.queue_zone_m, config.control_zone_m) + 50.0)
        self.params = jax.device_put(params)  # on the device once, not copied in every step's call
        self.config = config
        self.obs_config = obs_config
        self.epsilon = float(epsilon)
        self.learn = learn
        self._policy = make_policy(
            q_network, obs_config, lambda_l=config.lambda_l, penalty=config.conflict_penalty, reward_kind=config.reward
        )
        self._key = jax.random.PRNGKey(seed)
        self._conflicts = jnp.asarray(self.tables.conflicts)
        self._committed: dict[int, tuple[int, int, float]] = {}  # vid -> (junction, direction, time) granted Go
        self._held: set[int] = set()  # vids under a Stop speed command
        self._pending: dict[int, tuple[np.ndarray, int, float]] = {}  # vid -> (obs, action, reward)
        self._out: list[Transitions] = []
        self.counts = {"decisions": 0, "go": 0, "stop": 0, "overridden": 0, "granted": 0, "junction_collisions": 0}
        self.decide_s = 0.0

    # ------------------------------------------------------------------
    def on_step(self, snap: Snapshot, state: StateView) -> Actions:
        t0 = time.perf_counter()
        if snap.vid.size and np.isnan(snap.lane_pos).all():
            raise ValueError("StopGoController needs lane positions: run the session with SessionConfig(lane_positions=True)")
        self._count_collisions(state)
        appr = self.lookahead.update(state, snap)
        inner = inner_vehicles(snap, self.tables)
        self._release_passed(snap, appr)
        out = ActionList()

        occupied = np.zeros((self.tables.n, 8), bool)
        holding = np.ones(inner.row.size, bool) if self.config.halted_inside_blocks else snap.speed[inner.row] >= WAITING_SPEED
        occupied[inner.junction[holding], inner.direction[holding]] = True
        committed = ids_in(snap.vid, self._committed)
        near = committed & (appr.dist_m <= self.config.commit_block_m)
        occupied[appr.junction[near], appr.direction[near]] = True

        zone = np.flatnonzero(snap.is_rv & (appr.junction >= 0) & (appr.dist_m <= self.config.control_zone_m) & ~committed)
        deciding = zone[lane_leaders(state, snap, appr.dist_m, zone)]
        deciding = deciding[np.argsort(appr.dist_m[deciding], kind="stable")]
        decided_vids: set[int] = set()
        if deciding.size:
            decided_vids = self._decide(out, state.step_length_s, snap, appr, inner, occupied, deciding)
        for v in list(self._pending):  # an RV that left the zone without a granted Go ends its decision
            if v not in decided_vids:
                obs, a, r = self._pending.pop(v)
                self._emit(obs, a, r, obs, True)
        undecided = [v for v in self._held if v not in decided_vids]
        if undecided:
            present = set(snap.vid[ids_in(snap.vid, undecided)].tolist())
            for v in undecided:
                self._release(out, v, present)
        self.lookahead.forget_absent(snap.vid)
        self.decide_s += time.perf_counter() - t0
        return out.build()

    def _decide(self, out: ActionList, dt: float, snap, appr, inner, occupied, rows) -> set[int]:
        n = rows.size
        # One padded size for nearly every step: each new size is another trace and lowering of the
        # policy (~0.8 s a size per process); 128 rows cost about what 32 do.
        size = max(128, 1 << (n - 1).bit_length())
        pad = size - n

        def padded(a, dtype):
            return np.concatenate([a.astype(dtype), np.zeros(pad, dtype)])

        ej = padded(appr.junction[rows], np.int32)
        ed = padded(appr.direction[rows], np.int32)
        dist = padded(appr.dist_m[rows], np.float32)
        mask = np.arange(size) < n
        q_dir, q_wait, q_mask, i_dir, i_frac, i_mask, movement_mask = traffic_arrays(
            self.tables, appr, inner, queue_zone_m=self.config.queue_zone_m
        )
        traffic = JunctionTraffic(q_dir, q_wait, q_mask, i_dir, i_frac, i_mask, movement_mask)
        self._key, *policy_out = self._policy(
            self.params, self._key, traffic, ej, ed, dist, mask, self._conflicts, occupied, np.float32(self.epsilon)
        )
        obs, action, executed, conflicted, reward = (x[:n] for x in jax.device_get(policy_out))
        c = self.counts
        c["decisions"] += n
        c["go"] += int((action == rw.GO).sum())
        c["stop"] += int((action == rw.STOP).sum())
        c["overridden"] += int(conflicted.sum())
        c["granted"] += int((executed == rw.GO).sum())
        vids = snap.vid[rows].tolist()
        decided = set(vids)
        go = executed == rw.GO
        if self.learn:  # transitions in row order: the one a decision ends, then the new one
            for k, vid in enumerate(vids):
                prev = self._pending.pop(vid, None)
                if prev is not None:
                    self._emit(prev[0], prev[1], prev[2], obs[k], False)
                if go[k]:
                    self._emit(obs[k], int(action[k]), float(reward[k]), obs[k], True)
                else:
                    self._pending[vid] = (obs[k], int(action[k]), float(reward[k]))
        for k in np.flatnonzero(go).tolist():
            vid = vids[k]
            self._committed[vid] = (int(ej[k]), int(ed[k]), snap.time_s)
            if vid in self._held:
                self._release(out, vid)
            decided.discard(vid)
        stop = np.flatnonzero(~go)
        if stop.size:
            stopped = [vids[k] for k in stop.tolist()]
            cfg = self.config  # Stop: the braking curve to the line
            out.speed(stopped, hold_speeds(dist[stop], dt, margin_m=cfg.stop_margin_m, comfort_decel=cfg.comfort_decel))
            self._held.update(stopped)
        return decided

    def _release(self, out: ActionList, vid: int, present: set[int] | None = None) -> None:
        """Hands a held RV back to SUMO's driving (``present``: vehicles in the network, if known)."""
        self._held.discard(vid)
        if present is None or vid in present:
            out.speed([vid], RELEASE)

    def _release_passed(self, snap, appr) -> None:
        """Ends the commitment of granted RVs that crossed (now heading elsewhere) or left."""
        if not self._committed:
            return
        vids = np.fromiter(self._committed, np.int64, count=len(self._committed))
        for vid, k in zip(vids.tolist(), rows_of(vids, snap.vid).tolist()):
            j, d, since = self._committed[vid]
            if k < 0:
                del self._committed[vid]
            elif snap.segment[k] >= 0 and (appr.junction[k] != j or appr.direction[k] != d):
                del self._committed[vid]  # crossed: heading for another junction now
            elif snap.segment[k] >= 0 and snap.time_s - since > self.config.commit_timeout_s:
                del self._committed[vid]  # still before the line: decide again

    def _count_collisions(self, state: StateView) -> None:
        for col in state.collisions():
            if col.lane in self.tables.internal:
                self.counts["junction_collisions"] += 1

    # learning ---------------------------------------------------------
    def _emit(self, obs, action, reward, next_obs, done) -> None:
        if self.learn:
            self._out.append((obs, action, reward, next_obs, done))

    def drain_transitions(self) -> Transitions | None:
        """Transitions completed since the last call (numpy), or None."""
        if not self._out:
            return None
        obs, a, r, nxt, done = zip(*self._out)
        self._out = []
        return Transitions(
            np.stack(obs).astype(np.float32),
            np.asarray(a, np.int32),
            np.asarray(r, np.float32),
            np.stack(nxt).astype(np.float32),
            np.asarray(done, bool),
        )

    def stats(self) -> dict:
        return {**self.counts, "controlled_junctions": self.tables.n, "decide_s": round(self.decide_s, 3)}
