"""The pipeline in a real SUMO run: the privacy boundary and the re-routing effect."""

from __future__ import annotations

import ast
import dataclasses
from pathlib import Path

import jax
import numpy as np
import pytest

from mtjax.messages import ALLOWED_MESSAGES, Assignments, RateReports, RerouteTasks, ScoreResponses
from sumo_shell.default_net import default_network
from sumo_shell.framework import OURS, PAPER, FrameworkController
from sumo_shell.loop import run_loop
from sumo_shell.network import load_network
from sumo_shell.scenarios import build_scenario, scenario_config
from sumo_shell.session import SessionConfig, SumoSession

ALLOWED_FIELDS = {
    RateReports: {"segment", "rate", "own", "valid", "epsilon"},
    RerouteTasks: {"round", "task_id", "shortage", "donor"},
    ScoreResponses: {"round", "task_id", "pseudonym", "score"},
    Assignments: {"round", "pseudonym", "action"},
}


@pytest.fixture(scope="module")
def audited_run(tmp_path_factory):
    net = load_network(default_network())
    built = build_scenario(net, scenario_config("evening", seed=2), tmp_path_factory.mktemp("fw"), end_s=400)
    seen: list[object] = []
    method = dataclasses.replace(PAPER, period_steps=5)
    ctrl = FrameworkController(net, method, 0.5, None, seed=0, audit=seen.append)
    with SumoSession(SessionConfig(sumocfg=built.sumocfg, seed=2), net) as s:
        res = run_loop(s, 250, ctrl)
        sumo_ids = {s.sumo_id(v) for v in range(s.state.n_vehicles)}  # host-side names, to prove none leaked
        n_vids = s.state.n_vehicles
    # the coordinator's outgoing messages are audited too (tasks, assignments)
    return net, seen, res, sumo_ids, n_vids, ctrl


@pytest.mark.slow
def test_privacy__only_allowed_messages_reach_the_coordinator(audited_run):
    net, seen, res, sumo_ids, n_vids, ctrl = audited_run
    assert seen and {type(m) for m in seen} <= set(ALLOWED_MESSAGES)
    kinds = {type(m) for m in seen}
    assert RateReports in kinds and ScoreResponses in kinds
    for m in seen:
        names = {f.name for f in dataclasses.fields(m)}
        assert names == ALLOWED_FIELDS[type(m)]
        for name in names:
            v = getattr(m, name)
            if isinstance(v, (np.ndarray, jax.Array)):
                assert v.dtype.kind in "ifb" and v.ndim == 1, f"{type(m).__name__}.{name} holds {v.dtype}"
            else:
                assert v is None or isinstance(v, (int, float, str)), f"{type(m).__name__}.{name} holds {type(v)}"
            assert not (isinstance(v, str) and v in sumo_ids)
        if isinstance(m, RateReports):
            assert m.on_device  # the RV side's jitted reports: fixed shape, masked
            ok = np.asarray(m.valid)
            seg, rate = np.asarray(m.segment)[ok], np.asarray(m.rate)[ok]
            assert seg.min(initial=0) >= 0 and seg.max(initial=0) < net.n_segments
            assert np.all((rate >= 0) & (rate <= 1))  # a rate, not a coordinate


@pytest.mark.slow
def test_privacy__pseudonyms_never_repeat_and_are_not_vehicle_ids(audited_run):
    _, seen, _, _, n_vids, _ = audited_run
    by_round: dict[int, set[int]] = {}
    for m in seen:
        if isinstance(m, ScoreResponses):
            by_round.setdefault(m.round, set()).update(m.pseudonym.tolist())
    assert len(by_round) >= 3
    rounds = list(by_round.values())
    for i in range(len(rounds)):
        for j in range(i + 1, len(rounds)):
            assert not (rounds[i] & rounds[j])
    everything = set().union(*rounds)
    assert not (everything & set(range(n_vids)))  # pseudonyms are not vehicle indices


@pytest.mark.slow
def test_framework__reroutes_happen_and_are_counted(audited_run):
    _, _, res, _, _, ctrl = audited_run
    c = res.controller
    assert c["rounds"] == 50 and c["coordinator_tasks"] > 0
    assert c["reroutes"] > 0 and c["reroutes"] + c["reroute_failed"] + c["reroute_no_path"] == c["coordinator_assigned"]


def test_privacy__coordinator_imports_only_kernels_and_messages():
    src = (Path(__file__).resolve().parents[1] / "mtjax" / "coordinator.py").read_text()
    mods = set()
    for node in ast.walk(ast.parse(src)):
        if isinstance(node, ast.ImportFrom):
            mods.add(node.module)
        elif isinstance(node, ast.Import):
            mods.update(a.name for a in node.names)
    allowed = {"__future__", "dataclasses", "functools", "typing", "jax", "jax.numpy", "numpy", "mtjax", "mtjax.forecast",
               "mtjax.graph", "mtjax.messages"}  # fmt: skip
    assert mods <= allowed, mods - allowed


def test_framework__ours_differs_from_paper_in_documented_ways():
    assert OURS.coordinator.hops > PAPER.coordinator.hops and PAPER.coordinator.hops == 1
    assert PAPER.coordinator.donor_rule == "surplus" and not PAPER.rv.skip_on_route


@pytest.mark.slow
def test_benchmark_framework__quick_run_reports_every_key(capsys):
    """The benchmark runs end to end (timing bounds live in the benchmark, not here)."""
    import json

    from benchmarks.framework import main as bench

    assert bench(["--net", "default", "--steps", "40", "--repeats", "1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for k in ("baseline_s", "ours_s", "ours_over_baseline", "stopgo_over_rv", "phase_over_rv", "framework_ms_per_step"):
        assert out[k] > 0, k
    for k in ("sumo_s", "outside_sumo_ms_per_step"):
        assert set(out[k]) == {"baseline", "ours", "rv", "wang", "phase"} and min(out[k].values()) > 0, k
    assert {"sensing", "plan", "scoring", "reroutes", "stopgo_decide", "phase_step"} <= set(out["parts_ms_per_step"])
    assert out["physics"] == "priority"
    assert bench(["--steps", "0"]) == 2
