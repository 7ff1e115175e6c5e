"""``sumo_shell.envs.StopGoEnv``: PettingZoo's own API test on real SUMO runs, seeding, safety, bad input."""

from __future__ import annotations

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from sumo_shell.envs import GO, STOP, DecisionOutcome, StopGoEnv, junction_delay_reward
from sumo_shell.network import load_network
from tests.helpers_sumo import cross_and_t, run_tool


@pytest.fixture(scope="module")
def cross_net(tmp_path_factory):
    return load_network(cross_and_t(tmp_path_factory.mktemp("env"), "traffic_light"))


def _episode(env, policy, seed):
    """Observations (in order) and total rewards of one episode under ``policy(obs) -> action``."""
    obs, _ = env.reset(seed=seed)
    seen, total = [], 0.0
    while env.agents:
        for a in sorted(obs):
            seen.append((a, obs[a].copy()))
        obs, rew, term, trunc, _ = env.step({a: policy(obs[a]) for a in env.agents})
        total += sum(rew.values())
    return seen, total


def _near_go(o):
    return GO if o[-1] < 0.3 else STOP  # Go only once close to the line


def test_env__passes_pettingzoo_parallel_api_test_on_a_small_network(cross_net):
    env = StopGoEnv(cross_net, episode_steps=150, rv_rate=0.7)
    parallel_api_test(env, num_cycles=1000)
    assert len(env.possible_agents) > 5  # agents came and went
    assert all("@C" in a or "@T" in a for a in env.possible_agents)


def test_env__passes_the_api_test_on_colorado_springs(colorado_net_path):
    env = StopGoEnv(colorado_net_path, scenario="morning", episode_steps=60)
    parallel_api_test(env, num_cycles=1000)
    assert env.possible_agents


def test_env__same_seed_same_episode_and_infos_name_the_junction(cross_net):
    env = StopGoEnv(cross_net, episode_steps=120, rv_rate=0.7)
    first, r1 = _episode(env, _near_go, seed=4)
    again, r2 = _episode(env, _near_go, seed=4)
    assert len(first) > 20 and [a for a, _ in first] == [a for a, _ in again]
    assert all(np.array_equal(x, y) for (_, x), (_, y) in zip(first, again)) and r1 == r2
    other, _ = _episode(env, _near_go, seed=5)
    assert [a for a, _ in other] != [a for a, _ in first]
    obs, infos = env.reset(seed=4)
    a = next(iter(obs))
    assert obs[a].shape == env.observation_space(a).shape and env.observation_space(a).contains(obs[a])
    assert infos[a]["junction"] in ("C", "T") and 0 <= infos[a]["movement"] < 8 and infos[a]["vehicle"] in a
    env.close()


def test_env__go_always_through_the_reservation_never_collides(cross_net):
    env = StopGoEnv(cross_net, episode_steps=250, rv_rate=0.8)
    _episode(env, lambda o: GO, seed=1)
    st = env.stats()
    assert st["controller"]["granted"] > 30
    assert st["metrics"]["collisions"] == 0
    _episode(env, lambda o: STOP, seed=1)
    st = env.stats()["controller"]
    assert st["policy_stop"] > 100 and st["granted"] < 0.2 * st["policy_stop"]  # only re-checks and right turns go


def test_env__injected_reward_function_is_what_the_agents_get(cross_net):
    calls = []

    def reward_fn(o: DecisionOutcome):
        calls.append(o)
        return junction_delay_reward(o)

    env = StopGoEnv(cross_net, episode_steps=100, rv_rate=0.7, reward_fn=reward_fn)
    obs, _ = env.reset(seed=2)
    while env.agents:
        live = list(env.agents)
        obs, rew, *_ = env.step({a: GO for a in live})
        o = calls[-1]
        assert o.obs.shape[0] == len(live) and (o.action == GO).all() and o.junction_delay_s.shape == (len(live),)
        assert [rew[a] for a in live] == pytest.approx((-o.junction_delay_s / 60.0).tolist())
    assert any(o.junction_delay_s.sum() > 0 for o in calls)
    env.close()
    for bad, needle in ((lambda o: None, "returned 0 rewards"), (lambda o: np.full(len(o.action), np.nan), "NaN/inf"),
                        (lambda o: "x", "not .* numbers")):
        env = StopGoEnv(cross_net, episode_steps=100, rv_rate=0.7, reward_fn=bad)
        env.reset(seed=2)
        while not env.agents:
            env.reset(seed=env._seed + 1)
        with pytest.raises(ValueError, match=needle):
            env.step({a: GO for a in env.agents})
        env.close()


def test_env__bad_input_is_named(cross_net, tmp_path, monkeypatch):
    env = StopGoEnv(cross_net, episode_steps=60, rv_rate=0.7)
    obs, _ = env.reset(seed=0)
    while not env.agents:
        obs, _ = env.reset(seed=env._seed + 1)
    a = env.agents[0]
    for bad in (2, -1, 0.5, 1.0, "go", None, np.array([0, 1]), np.array([1]), complex(1, 0), True):
        with pytest.raises(ValueError, match="is not 0 \\(Stop\\) or 1 \\(Go\\)"):
            env.step({x: (bad if x == a else 0) for x in env.agents})
    live = list(env.agents)
    for seed in (-3, 2**31, 0.7, "3", True):  # refused before the running episode is touched
        with pytest.raises(ValueError, match="is not an integer in \\[0, 2147483647\\]"):
            env.reset(seed=seed)
    assert env.agents == live
    with pytest.raises(ValueError, match="'ghost@C' is not a live agent"):
        env.step({**{x: 0 for x in env.agents}, "ghost@C": 1})
    with pytest.raises(ValueError, match="no action for live agent"):
        env.step({})
    with pytest.raises(TypeError, match="actions must be a dict"):
        env.step([0] * len(env.agents))
    import jax.numpy as jnp

    env.step({x: (jnp.argmax(jnp.array([1.0, 0.0])) if x == a else np.int64(0)) for x in env.agents})  # 0-d arrays
    env.close()
    with pytest.raises(RuntimeError, match="call reset"):
        env.step({})
    monkeypatch.delenv("DISPLAY", raising=False)
    with pytest.raises(ValueError, match="needs a display"):
        StopGoEnv(cross_net, render_mode="human")
    with pytest.raises(ValueError, match="unknown scenario"):
        StopGoEnv(cross_net, scenario="noon")
    for kwargs, needle in (({"rv_rate": "x"}, "rv_rate 'x' is not a number"),
                           ({"episode_steps": float("nan")}, "episode_steps nan is not a positive whole"),
                           ({"demand_scale": "x"}, "demand_scale 'x' is not a finite number")):
        with pytest.raises(ValueError, match=needle):
            StopGoEnv(cross_net, **kwargs)
    # a straight road: no junction an RV could control
    nodes, edges = tmp_path / "line.nod.xml", tmp_path / "line.edg.xml"
    nodes.write_text('<nodes><node id="A" x="0" y="0"/><node id="B" x="200" y="0"/><node id="C" x="400" y="0"/></nodes>')
    edges.write_text('<edges><edge id="AB" from="A" to="B" numLanes="1"/><edge id="BC" from="B" to="C" numLanes="1"/></edges>')
    line = tmp_path / "line.net.xml"
    run_tool("netconvert", ["-n", str(nodes), "-e", str(edges), "-o", str(line), "--no-warnings", "true"])
    with pytest.raises(ValueError, match="line.net.xml: no junction RVs can control"):
        StopGoEnv(line)


def test_env_example__fits_a_rule_and_reports_it(capsys):
    from experiments.env_example import main

    assert main(["--steps", "60", "--episodes", "1", "--thetas", "0,1"]) == 0
    out = capsys.readouterr().out
    assert "chosen theta" in out and out.count("theta ") >= 2 and "collisions 0" in out


def test_env__runs_a_users_route_file(cross_net, tmp_path):
    from sumo_shell.scenarios import build_scenario, scenario_config

    built = build_scenario(cross_net, scenario_config("morning", spawn_rv_rate=0.0, seed=8), tmp_path / "user", end_s=200)
    env = StopGoEnv(cross_net, routes=[str(built.routes_file)], rv_rate=0.7, episode_steps=150)
    seen, _ = _episode(env, _near_go, seed=0)
    assert len(seen) > 10  # the draw made RVs of the user's cars, and they decided
    with pytest.raises(FileNotFoundError, match="route file"):
        StopGoEnv(cross_net, routes=[str(tmp_path / "missing.rou.xml")])
    one = StopGoEnv(cross_net, routes=str(built.routes_file), rv_rate=0.7, episode_steps=20)  # one path, not a list
    assert one.routes == (str(built.routes_file.resolve()),)
    one.close()
    unknown = tmp_path / "unknown.rou.xml"
    unknown.write_text('<routes><vehicle id="v" depart="0"><route edges="nowhere"/></vehicle></routes>')
    with pytest.raises(ValueError, match="edge.* the network .* lacks, e.g. nowhere"):
        StopGoEnv(cross_net, routes=[str(unknown)])
    for bad in ({"episode_steps": 2.7}, {"demand_scale": float("nan")}, {"demand_scale": 0.0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            StopGoEnv(cross_net, **bad)
