"""The learned policy v2: its observation against a numpy reference, checkpoints, the controller and the environment."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mtjax.intersection import checkpoint as ckpt
from mtjax.intersection.dqn import DQNConfig, make_dqn
from mtjax.intersection.obs import ObsConfig
from mtjax.intersection.obs_v2 import SERVED_SLOT, V2Config, observe_v2, v2_dim
from sumo_shell.network import load_network
from tests.helpers_sumo import cross_and_t


def _random_rows(rng, n_rows=40, n_j=3):
    jn = rng.integers(0, n_j, n_rows).astype(np.int32)
    move = rng.integers(-1, 8, n_rows).astype(np.int32)
    dist = rng.uniform(-10, 150, n_rows).astype(np.float32)
    speed = rng.uniform(0, 14, n_rows).astype(np.float32)
    wait = rng.uniform(0, 200, n_rows).astype(np.float32)
    is_rv = rng.random(n_rows) < 0.5
    valid = rng.random(n_rows) < 0.9
    served = rng.random((n_j, 8)) < 0.4
    since = rng.uniform(0, 90, n_j).astype(np.float32)
    conflicts = rng.random((n_j, 8, 8)) < 0.5
    ego = np.flatnonzero(valid & (move >= 0) & (dist >= 0))[:6].astype(np.int32)
    extra = (rng.uniform(20, 60, ego.size).astype(np.float32), rng.uniform(10, 20, ego.size).astype(np.float32),
             rng.uniform(0, 1.5, ego.size).astype(np.float32))  # fmt: skip
    return (jn, move, dist, speed, wait, is_rv, valid, served, since, conflicts, ego, *extra)


def _reference(jn, move, dist, speed, wait, is_rv, valid, served, since, conflicts, ego, zone, vmax, occ, c=V2Config()):
    out = []
    for e in ego.tolist():
        j, m = int(jn[e]), int(move[e])
        row = []
        for k in range(8):
            mm = (m + k) % 8
            sel = valid & (jn == j) & (move == mm)
            appr = sel & (dist >= 0)
            q = appr & (dist <= c.queue_zone_m)
            n = q.sum()
            head_rv = head_hv = 0.0
            if appr.any():
                d = np.where(appr, dist, np.inf)
                heads = appr & (d == d.min())
                head_rv, head_hv = float((heads & is_rv).any()), float((heads & ~is_rv).any())
            eta = min(float((dist[appr] / np.maximum(speed[appr], 1.0)).min()), c.eta_cap_s) if appr.any() else c.eta_cap_s
            row += [min(n, c.queue_cap) / c.queue_cap, min(wait[q].mean() if n else 0.0, c.wait_cap_s) / c.wait_cap_s,
                    head_rv, head_hv, eta / c.eta_cap_s, float((sel & (dist < 0)).any()), float(served[j, mm]),
                    float(conflicts[j, m, mm])]  # fmt: skip
        k = ego.tolist().index(e)
        row += [min(max(speed[e] / max(vmax[k], 1.0), 0), 1), min(max(dist[e] / max(zone[k], 1.0), 0), 1),
                min(wait[e], c.wait_cap_s) / c.wait_cap_s, min(since[j], c.phase_cap_s) / c.phase_cap_s, min(max(occ[k], 0), 1)]
        out.append(row)
    return np.asarray(out, np.float32)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_obs_v2__matches_a_numpy_reference_and_works_under_vmap(seed):
    rng = np.random.default_rng(seed)
    args = _random_rows(rng)
    got = np.asarray(jax.jit(observe_v2)(*args))
    assert got.shape == (args[10].size, v2_dim()) and ((got >= 0) & (got <= 1)).all()
    np.testing.assert_allclose(got, _reference(*args), atol=1e-5)
    # a leading batch axis (seeds): the same numbers per element
    batch = [_random_rows(np.random.default_rng(100 + s)) for s in range(3)]
    n_e = min(b[10].size for b in batch)
    batch = [(*b[:10], b[10][:n_e], b[11][:n_e], b[12][:n_e], b[13][:n_e]) for b in batch]
    stacked = [jnp.stack([b[i] for b in batch]) for i in range(14)]
    out = np.asarray(jax.vmap(observe_v2)(*stacked))
    for s, b in enumerate(batch):
        np.testing.assert_allclose(out[s], _reference(*b), atol=1e-5)


def test_checkpoint__keeps_the_observation_variant(tmp_path):
    dqn = make_dqn(v2_dim(), DQNConfig(hidden=(8,)))
    params = dqn.init(jax.random.PRNGKey(0)).params
    ckpt.save(tmp_path / "v2", params, DQNConfig(hidden=(8,)), V2Config(), {"stop": "yield", "physics": "priority"})
    cp = ckpt.load(tmp_path / "v2")
    assert cp.observation == "v2" and cp.obs == V2Config() and cp.meta["stop"] == "yield"
    with pytest.raises(ckpt.CheckpointError, match="v2 observation size 69 does not match the controller's 97"):
        ckpt.load(tmp_path / "v2", expected_obs=ObsConfig())


@pytest.fixture(scope="module")
def cross(tmp_path_factory):
    from sumo_shell.unsignalize import unsignalized

    folder = tmp_path_factory.mktemp("v2")
    net = load_network(cross_and_t(folder, "traffic_light"))
    unet, layout = unsignalized(net, cache=folder)
    return net, unet, layout, folder


def test_env__yield_with_the_phase_rule_choices_is_the_phase_rule(cross):
    """``stop="yield"`` and ``go = phase_go``: the environment runs exactly the phase controller's run."""
    from sumo_shell.envs import StopGoEnv
    from sumo_shell.loop import run_loop
    from sumo_shell.phase_control import PhaseController
    from sumo_shell.physics import Physics
    from sumo_shell.scenarios import build_scenario, scenario_config
    from sumo_shell.session import SessionConfig, SumoSession

    net, unet, layout, folder = cross
    env = StopGoEnv(net, episode_steps=200, rv_rate=0.7, observation="v2", stop="yield")
    obs, infos = env.reset(seed=3)
    assert env.observation_space(next(iter(obs))).shape == (v2_dim(),)
    decisions = 0
    while env.agents:
        acts = {a: int(infos[a]["phase_go"]) for a in env.agents}
        decisions += len(acts)
        obs, _, _, _, infos = env.step(acts)
    built = build_scenario(unet, scenario_config("evening", spawn_rv_rate=0.7, seed=3), folder / "ref", end_s=201)
    cfg = SessionConfig(sumocfg=built.sumocfg, seed=3, lane_positions=True, extra_args=Physics("priority").sumo_args())
    with SumoSession(cfg, unet) as s:
        ref = run_loop(s, 200, PhaseController(unet, layout), stop_when_empty=False)
    assert decisions > 50
    assert env.stats()["metrics"]["avg_waiting_s"] == ref.metrics["avg_waiting_s"]
    assert env.stats()["controller"]["granted"] == ref.controller["granted"]


def test_learned_controller__a_policy_copying_the_served_bit_is_the_phase_rule(cross, tmp_path):
    """A v2 network whose Go logit is the ego's ``served`` feature decides as the phase rule; no collision."""
    from sumo_shell.learned_control import LearnedController
    from sumo_shell.loop import run_loop
    from sumo_shell.phase_control import PhaseController
    from sumo_shell.scenarios import build_scenario, scenario_config
    from sumo_shell.session import SessionConfig, SumoSession

    _, unet, layout, folder = cross
    cfg = DQNConfig(hidden=())
    params = make_dqn(v2_dim(), cfg).init(jax.random.PRNGKey(0)).params
    kernel = np.zeros((v2_dim(), 2), np.float32)
    kernel[SERVED_SLOT, 1] = 10.0  # slot 0 = the ego's movement: Go iff served
    params = {"params": {"Dense_0": {"kernel": jnp.asarray(kernel), "bias": jnp.asarray([5.0, 0.0])}}}
    ckpt.save(tmp_path / "copy", params, cfg, V2Config(), {"stop": "yield", "physics": "priority"})
    policy = ckpt.load(tmp_path / "copy")
    built = build_scenario(unet, scenario_config("morning", spawn_rv_rate=0.8, seed=6), folder / "lc", end_s=251)
    runs = {}
    for name, make in (("learned", lambda: LearnedController(unet, layout, policy)), ("phase", lambda: PhaseController(unet, layout))):
        with SumoSession(SessionConfig(sumocfg=built.sumocfg, seed=6, lane_positions=True), unet) as s:
            runs[name] = run_loop(s, 250, make(), stop_when_empty=False)
    learned, phase = runs["learned"], runs["phase"]
    assert learned.controller["policy_decisions"] > 50 and 0 < learned.controller["policy_go"] < learned.controller["policy_decisions"]
    assert learned.metrics["avg_waiting_s"] == phase.metrics["avg_waiting_s"] and learned.metrics["collisions"] == 0
    with pytest.raises(ckpt.CheckpointError, match="needs a v2 checkpoint"):
        paper = ckpt.Checkpoint(policy.params, cfg, ObsConfig(), {})
        LearnedController(unet, layout, paper)
