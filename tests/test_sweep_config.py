"""Sweep TOML configs and job keys (no SUMO: networks are stand-in files, only hashed)."""

from __future__ import annotations

import re

import pytest

from experiments.route_selection import RouteJob
from experiments.sweep.config import ForecastDataGrid, RouteSelectionGrid, SweepConfigError, load_sweep
from experiments.sweep.jobs import expand

SWEEP = """
[sweep]
name = "t"
store = "out/t.sqlite"

[route_selection]
networks = ["a.net.xml"]
scenarios = ["evening", "night"]
targets = [0.4, 0.5]
methods = ["baseline", "ours"]
seeds = 2
steps = 30

[forecast_data]
networks = ["a.net.xml"]
scenarios = ["morning"]
spawn_rv_rates = [0.55, 0.6]
seeds = [3]
steps = 20
"""


@pytest.fixture()
def sweep_file(tmp_path):
    (tmp_path / "a.net.xml").write_text("<net/>")
    path = tmp_path / "t.toml"
    path.write_text(SWEEP)
    return path


def test_sweep_config__reads_grid_and_paths(sweep_file):
    cfg = load_sweep(sweep_file)
    assert cfg.name == "t" and cfg.store == (sweep_file.parent / "out" / "t.sqlite").resolve()
    assert cfg.route_selection == RouteSelectionGrid(
        networks=(str((sweep_file.parent / "a.net.xml").resolve()),), scenarios=("evening", "night"),
        targets=(0.4, 0.5), methods=("baseline", "ours"), seeds=(0, 1), steps=30,
    )  # fmt: skip
    assert cfg.forecast_data.spawn_rv_rates == (0.55, 0.6) and cfg.forecast_data.seeds == (3,)
    jobs = expand(cfg)
    assert len(jobs) == 2 * 2 * 2 * 2 + 2
    assert len({j.key() for j in jobs}) == len(jobs)
    assert [j.kind for j in jobs].count("forecast_data") == 2


def test_sweep_config__overrides(sweep_file):
    cfg = load_sweep(sweep_file, ["route_selection.steps=60", "route_selection.methods=['paper']", "sweep.sumo_outputs=true",
                                  "forecast_data.radius_m=25"])  # fmt: skip
    assert cfg.route_selection.steps == 60 and cfg.route_selection.methods == ("paper",)
    assert cfg.sumo_outputs and cfg.forecast_data.radius_m == 25.0
    assert all(j.config().get("sumo_outputs") for j in expand(cfg))


@pytest.mark.parametrize(
    "extra, needle",
    [
        ("[coordination]\nrates = [2.0]\n", "coordination.rates must be a finite number in (0, 1], got 2.0"),
        ("[coordination]\ncheckpoint = 'nowhere'\n", "coordination.checkpoint: checkpoint file"),
        ("[elsewhere]\n", "unknown table"),
        ("", None),
    ],
)
def test_sweep_config__tables(sweep_file, extra, needle):
    sweep_file.write_text(SWEEP + extra)
    if needle is None:
        load_sweep(sweep_file)
        return
    with pytest.raises(SweepConfigError, match=re.escape(needle)):
        load_sweep(sweep_file)


@pytest.mark.parametrize(
    "override, needle",
    [
        ("route_selection.steps=0", r"steps must be an integer in \[1, "),
        ("route_selection.steps='ten'", "must be an integer"),
        ("route_selection.targets=[1.5]", r"targets must be a finite number in \(0, 1\)"),
        ("route_selection.methods=['magic']", "unknown 'magic'"),
        ("route_selection.scenarios=['noon']", "unknown 'noon'"),
        ("route_selection.colour=3", "unknown key"),
        ("forecast_data.spawn_rv_rates=[2]", "spawn_rv_rates"),
        ("route_selection.forecaster='none.npz'", "forecaster not found"),
        ("nokey", "KEY=VALUE"),
        ("route_selection=5", "\\[route_selection\\] must be a table"),
        ("sweep=1", "\\[sweep\\] must be a table"),
    ],
)
def test_sweep_config__bad_values(sweep_file, override, needle):
    with pytest.raises(SweepConfigError, match=needle):
        load_sweep(sweep_file, [override])


def test_sweep_jobs__key_hashes_network_content_not_path(sweep_file, tmp_path):
    base = {j.key() for j in expand(load_sweep(sweep_file))}
    moved = tmp_path / "moved"
    moved.mkdir()
    (moved / "b.net.xml").write_text("<net/>")  # same bytes, other path
    same = load_sweep(sweep_file, [f"route_selection.networks=['{moved / 'b.net.xml'}']",
                                   f"forecast_data.networks=['{moved / 'b.net.xml'}']"])  # fmt: skip
    assert {j.key() for j in expand(same)} == base
    (moved / "b.net.xml").write_text("<net>edited</net>")
    from experiments.sweep import jobs as jobs_mod

    jobs_mod._network.cache_clear()
    assert not {j.key() for j in expand(same)} & base
    outputs = load_sweep(sweep_file, ["sweep.sumo_outputs=true"])
    assert not {j.key() for j in expand(outputs)} & base  # outputs requested: distinct jobs


def test_route_job__key_unchanged():
    # RouteJob keys name the per-job files of `mtjax experiment route-selection`; the sweep must not move them
    assert RouteJob("n.net.xml", "evening", 0.5, 0, "ours", 120).key() == "evening_t0.5_s0_ours_486ffef1"
    assert ForecastDataGrid().steps == 2000


def test_sweep_config__speed_factor_max_reaches_every_coordination_job(sweep_file):
    cfg = load_sweep(sweep_file, ["coordination.methods=['tl']", "coordination.speed_factor_max=1.25"])
    jobs = [j for j in expand(cfg) if j.kind == "coordination"]
    assert jobs and all(j.spec.speed_factor_max == 1.25 for j in jobs)
    plain = [j for j in expand(load_sweep(sweep_file, ["coordination.methods=['tl']"])) if j.kind == "coordination"]
    assert all(j.spec.speed_factor_max is None for j in plain) and not {j.key() for j in jobs} & {j.key() for j in plain}
    for override, needle in (("coordination.speed_factor_max=2.5", "speed_factor_max"),
                             ("coordination.speed_factor_max='fast'", "speed_factor_max")):
        with pytest.raises(SweepConfigError, match=needle):
            load_sweep(sweep_file, ["coordination.methods=['tl']", override])
    (sweep_file.parent / "x.rou.xml").write_text('<routes><trip id="t" depart="0" from="a" to="b"/></routes>')
    with pytest.raises(SweepConfigError, match="cuts generated demand only"):
        load_sweep(sweep_file, ["coordination.methods=['tl']", "coordination.speed_factor_max=1.25",
                                "coordination.scenarios=['routes:x.rou.xml']"])  # fmt: skip


def test_coordination_sweep_job__keys_unchanged_without_a_speed_factor_cut(tmp_path, monkeypatch):
    """The keys of sweep jobs from before ``speed_factor_max`` existed (stored rows stay found; phase's with its
    controller version of then)."""
    from sumo_shell import phase_control

    monkeypatch.setattr(phase_control, "CONTROLLER_VERSION", 9)
    (tmp_path / "a.net.xml").write_text("<net/>")
    (tmp_path / "t.toml").write_text('[sweep]\nname = "t"\nstore = "out/t.sqlite"\n[coordination]\nnetworks = ["a.net.xml"]\n'
                                     'scenarios = ["evening"]\nrates = [0.6]\nmethods = ["tl", "phase"]\nseeds = [0]\n'
                                     'steps = 30\n')  # fmt: skip
    assert sorted(j.key() for j in expand(load_sweep(tmp_path / "t.toml"))) == ["474eb63c5c410622", "ae8348a78c8e30f3"]



def test_sweep_config__speed_bound_reaches_the_jobs_that_read_it(sweep_file):
    """``coordination.speed_bound = "cap"`` keys the reservation methods anew; the others keep their keys."""
    methods = "coordination.methods=['tl', 'wang', 'phase', 'hybrid_rv', 'learned']"
    cap = [j for j in expand(load_sweep(sweep_file, [methods, "coordination.speed_bound='cap'"])) if j.kind == "coordination"]
    plain = [j for j in expand(load_sweep(sweep_file, [methods])) if j.kind == "coordination"]
    bound = {j.key(): j.spec.speed_bound for j in cap}
    assert {j.spec.method for j in cap if j.spec.speed_bound == "cap"} == {"phase", "hybrid_rv", "learned"}
    assert {j.key() for j in plain if j.spec.method in ("tl", "wang")} <= set(bound)  # never read it: same jobs
    assert not {j.key() for j in plain if j.spec.method == "phase"} & set(bound)
    with pytest.raises(SweepConfigError, match="coordination.speed_bound must be one of vehicle, cap, got 'fast'"):
        load_sweep(sweep_file, ["coordination.speed_bound='fast'"])


def test_sweep_config__junction_delay_reaches_every_coordination_job_and_keys_it_apart(sweep_file):
    """``coordination.junction_delay = true`` measures in every job; off, the keys are those from before the option."""
    methods = "coordination.methods=['tl', 'phase']"
    on = [j for j in expand(load_sweep(sweep_file, [methods, "coordination.junction_delay=true"])) if j.kind == "coordination"]
    off = [j for j in expand(load_sweep(sweep_file, [methods])) if j.kind == "coordination"]
    assert on and {j.spec.junction_delay for j in on} == {True} and {j.spec.junction_delay for j in off} == {False}
    assert not {j.key() for j in on} & {j.key() for j in off}
    assert off[0].spec.method == on[0].spec.method and off[0].spec.key() != on[0].spec.key()
    with pytest.raises(SweepConfigError, match="junction_delay"):
        load_sweep(sweep_file, ["coordination.junction_delay=1"])
