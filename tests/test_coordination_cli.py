"""``mtjax experiment coordination`` end to end on the embedded city (short runs)."""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import pytest

from experiments.cli import main as cli
from experiments.coordination import DEFAULT_METHODS
from mtjax.intersection import checkpoint as ckpt
from mtjax.intersection.dqn import DQNConfig, make_dqn
from mtjax.intersection.obs import ObsConfig, obs_dim


@pytest.fixture(scope="module")
def go_checkpoint(tmp_path_factory):
    cfg = DQNConfig(hidden=(8,))
    p = make_dqn(obs_dim(), cfg).init(jax.random.PRNGKey(0)).params
    last = sorted(p["params"])[-1]
    p["params"][last]["kernel"] = jnp.zeros_like(p["params"][last]["kernel"])
    p["params"][last]["bias"] = jnp.array([0.0, 1.0])
    stem = tmp_path_factory.mktemp("cp") / "always_go"
    ckpt.save(stem, p, cfg, ObsConfig(), {"note": "always Go"})
    return stem


@pytest.mark.slow
def test_coordination__summary_layout_and_resume(tmp_path, go_checkpoint, capsys):
    args = ["experiment", "coordination", "--scenario", "night", "--rates", "0.6", "--seeds", "1", "--steps", "80",
            "--checkpoint", str(go_checkpoint), "--workers", "2", "--out", str(tmp_path)]  # fmt: skip
    assert cli(args) == 0
    doc = json.loads((tmp_path / "summary.json").read_text())
    assert doc["config"]["methods"] == list(DEFAULT_METHODS) and doc["config"]["steps"] == 80
    assert doc["config"]["physics"] == "priority"
    assert len(doc["config"]["controlled_junctions"]) == 14 and len(doc["config"]["uncontrolled_junctions"]) == 4
    runs = doc["runs"]
    assert sorted(r["method"] for r in runs) == sorted(DEFAULT_METHODS)
    for r in runs:
        assert set(r) >= {"method", "physics", "rv_rate", "scenario", "seed", "avg_waiting_s", "vehicles", "arrived",
                          "collisions", "teleports", "coll_inside_rv_hv", "rv_controlled_collisions"}  # fmt: skip
        assert r["rv_rate"] == 0.6  # notl / tl: the shared demand's rate, without RVs
        assert r["avg_waiting_s"] >= 0 and r["collisions"] == 0
    assert (tmp_path / "summary.csv").read_text().startswith("method,physics,rv_rate,scenario,seed,avg_waiting_s")
    assert (tmp_path / "waiting_bar.png").stat().st_size > 1000
    capsys.readouterr()
    assert cli(args) == 0  # resumes: nothing to run again
    n = len(DEFAULT_METHODS)
    assert f"{n} of {n} jobs already done" in capsys.readouterr().err


def test_coordination__bad_input_is_one_line(tmp_path, capsys):
    base = ["experiment", "coordination", "--out", str(tmp_path)]
    assert cli([*base, "--methods", "tl,magic"]) == 2
    assert "unknown method 'magic'" in capsys.readouterr().err
    assert cli([*base, "--checkpoint", str(tmp_path / "none")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("mtjax: error: --checkpoint: checkpoint file") and "\n" not in err
    assert cli([*base, "--rates", "0.5,abc"]) == 2
    from experiments.coordination import DEFAULT_POLICY

    capsys.readouterr()
    assert cli([*base, "--methods", "wang", "--checkpoint", str(DEFAULT_POLICY)]) == 2  # v2 where wang needs the paper's
    err = capsys.readouterr().err.strip()
    assert "a v2 policy checkpoint; wang and ours take the paper's observation" in err and "\n" not in err
    assert cli([*base, "--methods", "rv", "--keep-lights", "C"]) == 2
    assert "--keep-lights applies to the hybrid methods" in capsys.readouterr().err
    assert cli([*base, "--speed-factor-max", "2.5"]) == 2
    assert "--speed-factor-max" in capsys.readouterr().err
    routes = tmp_path / "r.rou.xml"
    routes.write_text('<routes><trip id="t" depart="0" from="-1123" to="1136"/></routes>')
    assert cli([*base, "--routes", str(routes), "--speed-factor-max", "1.25", "--methods", "tl"]) == 2
    assert "a user's demand keeps its own vTypes'" in capsys.readouterr().err
    from experiments.coordination import DEFAULT_CHECKPOINT, checked_policies

    for suffix in ("", ".msgpack", ".json"):  # any of a checkpoint's names gives its stem (the files hashed)
        stem, pol, _ = checked_policies(("wang", "learned"), f"{DEFAULT_CHECKPOINT}{suffix}", f"{DEFAULT_POLICY}{suffix}",
                                        "priority")  # fmt: skip
        assert (stem, pol) == (str(DEFAULT_CHECKPOINT), str(DEFAULT_POLICY))


def test_coordination__notl_and_tl_replay_the_rl_demand_without_rvs(tmp_path):
    import re

    from experiments.coordination import CoordinationJob, _scenario
    from sumo_shell.default_net import default_network
    from sumo_shell.network import load_network
    from sumo_shell.scenarios import build_scenario

    net = load_network(default_network())
    trips = {}
    for method in ("notl", "wang"):
        job = CoordinationJob(str(net.path), "evening", method, 0.6, 4)
        built = build_scenario(net, _scenario(net, job), tmp_path / method, end_s=200)
        text = built.routes_file.read_text()
        trips[method] = re.findall(r'<vehicle id="(v\d+)" type="(\w+)" route="(\w+)" depart="([\d.]+)"', text)
    assert len(trips["notl"]) == len(trips["wang"]) > 100
    assert [(v, r, d) for v, _, r, d in trips["notl"]] == [(v, r, d) for v, _, r, d in trips["wang"]]
    types = {m: {t for _, t, _, _ in trips[m]} for m in trips}
    assert types["notl"] == {"hv"} and types["wang"] == {"hv", "rv"}


def test_coordination__speed_bound_is_a_recorded_choice(tmp_path, capsys):
    """``--speed-bound cap`` runs the reservation with one cap for every driver, recorded in each run."""
    base = ["experiment", "coordination", "--methods", "phase", "--scenario", "evening", "--rates", "0.6", "--seeds", "1",
            "--steps", "60"]  # fmt: skip
    runs = {}
    for bound in ("vehicle", "cap"):
        out = tmp_path / bound
        assert cli([*base, "--speed-bound", bound, "--out", str(out)]) == 0
        (job,) = (out / "jobs").glob("*.json")
        runs[bound] = json.loads(job.read_text())
    assert {b: r["controller"]["speed_bound"] for b, r in runs.items()} == {"vehicle": "vehicle", "cap": "cap"}
    from sumo_shell.phase_control import CONTROLLER_VERSION

    assert runs["cap"]["controller"]["controller_version"] == CONTROLLER_VERSION >= 12
    capsys.readouterr()
    assert cli([*base, "--speed-bound", "fast", "--out", str(tmp_path / "x")]) == 2
    assert "invalid choice: 'fast'" in capsys.readouterr().err


def test_rv_controlled_delay_share__is_the_delay_at_the_runs_controlled_junctions_over_all_waiting():
    from experiments.coordination import rv_controlled_delay_share

    r = {"avg_waiting_s": 10.0, "vehicles": 20, "rv_controlled": ["a", "c"],
         "controller": {"junction_delay_s": {"a": 30.0, "b": 100.0, "c": 10.0}}}  # fmt: skip
    assert rv_controlled_delay_share(r) == 0.2  # (30 + 10) / (10 s x 20 vehicles)
    assert rv_controlled_delay_share({**r, "rv_controlled": []}) == 0.0  # no control: nothing to feed
    assert rv_controlled_delay_share({**r, "controller": {}}) is None  # not measured
    assert rv_controlled_delay_share({**r, "vehicles": 0}) is None  # nobody waited
    r["controller"]["junction_delay_within_s"] = {"150": {"a": 10.0, "b": 50.0, "c": 0.0}}
    assert rv_controlled_delay_share(r, 150.0) == 0.05  # only the approaches: (10 + 0) / 200
    assert rv_controlled_delay_share(r, 400.0) is None  # a zone not measured


def test_rv_head_share_controlled__counts_only_the_runs_rv_controlled_junctions():
    from experiments.coordination import rv_head_share_controlled

    c = {"head_s_by_junction": {"a": 10.0, "b": 90.0, "c": 30.0}, "rv_head_s_by_junction": {"a": 9.0, "b": 9.0, "c": 15.0}}
    r = {"rv_controlled": ["a", "c"], "controller": c}
    assert rv_head_share_controlled(r) == 0.6  # (9 + 15) / (10 + 30); b keeps its lights
    assert rv_head_share_controlled({**r, "rv_controlled": []}) is None  # nothing controlled
    assert rv_head_share_controlled({**r, "controller": {"rv_head_share": 0.3}}) is None  # before the per-junction seconds
    assert rv_head_share_controlled({**r, "rv_controlled": ["a"], "controller": {**c, "head_s_by_junction": {"a": 0.0}}}) is None


@pytest.mark.slow
def test_coordination__junction_delay_measures_every_candidate_and_changes_no_number(tmp_path, capsys):
    """``--junction-delay`` adds the per-junction delay of every candidate and the share at the RV-controlled ones."""
    from sumo_shell.default_net import default_network
    from sumo_shell.junctions import load_junctions

    base = ["experiment", "coordination", "--methods", "rv,phase", "--scenario", "evening", "--rates", "0.6",
            "--seeds", "1", "--steps", "200"]  # fmt: skip
    runs = {}
    for flag in ((), ("--junction-delay",)):
        out = tmp_path / ("on" if flag else "off")
        assert cli([*base, *flag, "--out", str(out)]) == 0
        for f in (out / "jobs").glob("*.json"):
            r = json.loads(f.read_text())
            runs[(bool(flag), r["method"])] = (f.name, r)
    assert "share of the waiting at RV-controlled junctions" in capsys.readouterr().err
    candidates = {j.id for j in load_junctions(default_network()).controlled}
    for m in ("rv", "phase"):
        (name_off, off), (name_on, on) = runs[(False, m)], runs[(True, m)]
        assert name_on != name_off and "junction_delay_s" not in off["controller"]  # keyed apart; off: not measured
        assert on["avg_waiting_s"] == off["avg_waiting_s"] and on["arrived"] == off["arrived"]  # an observer only
        delay, near = on["controller"]["junction_delay_s"], on["controller"]["junction_delay_within_s"]["150"]
        assert set(delay) == set(near) == candidates
        assert all(near[j] <= delay[j] for j in delay)  # the approach is part of the queue
        # a halted vehicle counts for one junction at most (its next one, or the one it is inside)
        assert 0 < sum(delay.values()) <= on["avg_waiting_s"] * on["vehicles"] + 1e-6
    summary = json.loads((tmp_path / "on" / "summary.json").read_text())
    share = {c["method"]: c["rv_controlled_delay_share"] for c in summary["cells"]}
    phase = runs[(True, "phase")][1]
    expect = sum(phase["controller"]["junction_delay_s"][j] for j in phase["rv_controlled"]) / (
        phase["avg_waiting_s"] * phase["vehicles"])
    assert share["rv"] == 0.0 and share["phase"] == pytest.approx(expect, abs=1e-4) and 0 < share["phase"] < 1
    approach = {c["method"]: c["rv_controlled_delay_share_approach"] for c in summary["cells"]}
    assert 0 < approach["phase"] <= share["phase"]
    off = json.loads((tmp_path / "off" / "summary.json").read_text())
    assert {c["rv_controlled_delay_share"] for c in off["cells"]} == {None}


def test_junction_delay__shorter_zones_must_lie_within_the_zone():
    from sumo_shell.junction_delay import JunctionDelay

    with pytest.raises(ValueError, match=r"within_m \(200.0,\) must lie in \(0, zone_m=150.0\]"):
        JunctionDelay(None, None, zone_m=150.0, within_m=(200.0,))
