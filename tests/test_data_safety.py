"""Data safety: nothing lost, nothing silently wrong, every flag validated (issue [5/6]).

The property test drives every command's parser with hostile values and
asserts the promised behaviour: exit 2, one line on stderr, no traceback, no
file created. The other tests pin each case of the issue.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import stat
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from benchmarks.cli import build_parser as bench_parser
from benchmarks.cli import main as bench_main
from experiments.cli import build_parser, main
from experiments.outdir import MANIFEST
from experiments.validate import Number

# The least each command needs besides the flag under test (files need not exist: parsing fails first).
REQUIRED = {
    ("run",): [],
    ("net", "info"): ["default"],
    ("net", "import-osm"): ["x.osm"],
    ("scenario", "build"): ["--scenario", "evening", "--out", "o"],
    ("data", "collect"): ["--out", "o"],
    ("data", "visibility"): ["--data", "d"],
    ("forecast", "fit"): ["--data", "d", "--out", "o.npz"],
    ("experiment", "route-selection"): ["--out", "o"],
    ("experiment", "coordination"): ["--out", "o"],
    ("train", "intersection"): [],
    ("train", "policy"): [],
    ("report",): ["s.toml"],
    ("sweep", "run"): ["s.toml"],
    ("sweep", "status"): ["s.toml"],
    ("sweep", "example"): ["--out", "s.toml"],
}


def _commands(parser: argparse.ArgumentParser, prefix: tuple[str, ...] = ()):
    """(command path, its parser) for every leaf command."""
    subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    if not subs:
        yield prefix, parser
        return
    for name, sub in subs[0].choices.items():
        yield from _commands(sub, (*prefix, name))


def _typed_flags(parser: argparse.ArgumentParser):
    """(flag, type) of every option whose values are checked at parse time."""
    for a in parser._actions:
        if a.option_strings and a.type is not None and a.nargs is None:
            yield a.option_strings[-1], a.type


COMMANDS = {path: p for path, p in _commands(build_parser())}
CASES = [(path, flag, typ) for path, p in sorted(COMMANDS.items()) for flag, typ in _typed_flags(p)]
BENCH_CASES = [(flag, typ) for _, p in _commands(bench_parser()) for flag, typ in _typed_flags(p)]


def test_every_command_is_covered():
    assert set(COMMANDS) == set(REQUIRED), "a new command needs its required arguments in REQUIRED"
    assert len(CASES) >= 40  # numbers, lists and names of all commands


def _outside(rule: Number):
    """Numbers a rule must refuse: non-finite, beyond its range, or non-integers for integer rules."""
    bad = st.sampled_from(["nan", "inf", "-inf", "1e400", "NaN", "-nan"])
    nums = []
    if rule.lo is not None:
        nums.append(st.floats(max_value=rule.lo, allow_nan=False, allow_infinity=False, exclude_max=not rule.lo_open))
    if rule.hi is not None:
        nums.append(st.floats(min_value=rule.hi, allow_nan=False, allow_infinity=False, exclude_min=not rule.hi_open))
    if rule.integer:
        nums.append(st.floats(allow_nan=False, allow_infinity=False).filter(lambda v: not float(v).is_integer()))
        nums.append(st.integers(min_value=10**12))
    return st.one_of(bad, *[s.map(repr) for s in nums])


WORDS = st.text(alphabet="abcdefghijklmnopqrstuvwxyz_-,;[] ", min_size=0, max_size=12)


def _hostile(typ):
    if isinstance(typ, Number):
        return st.one_of(_outside(typ), WORDS.filter(lambda s: s.strip() not in ("inf", "nan", "infinity")))
    name = getattr(typ, "__name__", "")
    if name == "list":  # number lists and name lists: an empty list, junk, a non-finite member
        return st.one_of(st.sampled_from(["", ",", " , ", "nan", "0.5,nan", "inf,0.5", "1e400", "-1e9", "magic"]),
                         WORDS.filter(lambda s: s.strip() != "all"))  # fmt: skip
    if name == "nonempty_text":
        return st.sampled_from(["", " ", "\t"])
    return st.sampled_from(["", "nope", "NaN", "-1"])  # one name of a fixed set


def _assert_refused(capsys, rc: int, folder: Path) -> None:
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert rc == 2, err
    assert len(lines) == 1 and "error:" in lines[0], err
    assert "Traceback" not in err
    assert not any(folder.iterdir()), sorted(folder.iterdir())  # no file created


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(case=st.sampled_from(CASES), data=st.data())
def test_property__every_flag_refuses_hostile_values(case, data, capsys, tmp_path_factory, monkeypatch):
    path, flag, typ = case
    folder = tmp_path_factory.mktemp("cwd")
    monkeypatch.chdir(folder)
    value = data.draw(_hostile(typ), label="value")
    rc = main([*path, *REQUIRED[path], f"{flag}={value}"])
    _assert_refused(capsys, rc, folder)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(case=st.sampled_from(BENCH_CASES), data=st.data())
def test_property__bench_flags_refuse_hostile_values(case, data, capsys, tmp_path_factory, monkeypatch):
    flag, typ = case
    folder = tmp_path_factory.mktemp("cwd")
    monkeypatch.chdir(folder)
    value = data.draw(_hostile(typ), label="value")
    _assert_refused(capsys, bench_main(["forecast", f"{flag}={value}"]), folder)


@pytest.mark.parametrize("argv, needle", [
    (["data", "collect", "--out", "o", "--radius", "nan"], "--radius: must be a finite number in (0, 10000]"),
    (["data", "collect", "--out", "o", "--radius", "-5"], "--radius: must be a finite number in (0, 10000]"),
    (["scenario", "build", "--scenario", "night", "--out", "o", "--demand-scale", "nan"], "--demand-scale: must be"),
    (["scenario", "build", "--scenario", "night", "--out", "o", "--demand-scale", "inf"], "--demand-scale: must be"),
    (["scenario", "build", "--scenario", "night", "--out", "o", "--window", "nan"], "--window: must be"),
    (["run", "--steps", "0"], "--steps: must be an integer in [1, "),
    (["run", "--seed", "-1"], "--seed: must be an integer in [0, "),
    (["experiment", "route-selection", "--out", "o", "--scenario", ""], "--scenario: must name at least one"),
    (["experiment", "coordination", "--out", "o", "--rates", "0.5,abc"], "--rates: each value must be"),
    (["run", "--out", ""], "--out: must not be empty"),
    (["sweep", "run", "s.toml", "--job-timeout", "0"], "--job-timeout: must be a finite number in (0, "),
])  # fmt: skip
def test_issue_cases__one_line_exit_2_nothing_written(argv, needle, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 2 and needle in err and len(err.strip().splitlines()) == 1, err
    assert not any(tmp_path.iterdir())


def test_bench_argument_error_is_one_line(capsys):
    assert bench_main(["forecast", "--history", "0"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("mtjax-bench forecast: error: argument --history") and len(err.strip().splitlines()) == 1
    assert bench_main(["nonsense"]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


# ---------------------------------------------------------------- outputs never delete what mtjax did not write


def _user_folder(root: Path) -> Path:
    d = root / "mine"
    (d / "sub").mkdir(parents=True)
    (d / "thesis.txt").write_text("three years of work")
    (d / "sub" / "data.csv").write_text("1,2,3")
    return d


@pytest.mark.parametrize("argv", [
    ["data", "collect", "--runs", "1", "--steps", "5"],
    ["run", "--steps", "5", "--quiet"],
    ["scenario", "build", "--scenario", "night"],
    ["experiment", "route-selection", "--seeds", "1", "--steps", "5", "--methods", "baseline"],
    ["experiment", "coordination", "--seeds", "1", "--steps", "5", "--methods", "tl", "--rates", "0.5"],
])  # fmt: skip
def test_folder_outputs_refuse_a_folder_they_did_not_write(argv, tmp_path, capsys):
    d = _user_folder(tmp_path)
    assert main([*argv, "--out", str(d)]) == 2
    err = capsys.readouterr().err
    assert "is not empty and was not written by" in err and len(err.strip().splitlines()) == 1, err
    assert (d / "thesis.txt").read_text() == "three years of work" and (d / "sub" / "data.csv").exists()
    assert sorted(p.name for p in d.iterdir()) == ["sub", "thesis.txt"]
    f = tmp_path / "a_file.txt"
    f.write_text("keep me")
    assert main([*argv, "--out", str(f)]) == 2
    assert "is a file, not a folder" in capsys.readouterr().err
    assert f.read_text() == "keep me" and sorted(p.name for p in tmp_path.iterdir()) == ["a_file.txt", "mine"]
    assert main([*argv, "--out", str(f / "sub")]) == 2  # a file where a parent folder would go
    err = capsys.readouterr().err
    assert "is a file, so no folder can be made there" in err and len(err.strip().splitlines()) == 1, err
    assert f.read_text() == "keep me"


@pytest.mark.parametrize("argv", [
    ["train", "intersection", "--steps", "300", "--episode-steps", "100"],
    ["train", "policy", "--steps", "2"],
    ["sweep", "example"],
])  # fmt: skip
def test_file_outputs_under_a_file_are_refused_before_any_work(argv, tmp_path, capsys):
    f = tmp_path / "a_file.txt"
    f.write_text("keep me")
    assert main([*argv, "--out", str(f / "ckpt")]) == 2
    err = capsys.readouterr().err
    assert "is a file, so no folder can be made there" in err and len(err.strip().splitlines()) == 1, err
    assert f.read_text() == "keep me" and sorted(p.name for p in tmp_path.iterdir()) == ["a_file.txt"]


def test_overwrite_writes_into_a_foreign_folder_and_keeps_its_files(tmp_path, capsys):
    d = _user_folder(tmp_path)
    assert main(["scenario", "build", "--scenario", "night", "--out", str(d), "--overwrite"]) == 0
    assert (d / "thesis.txt").read_text() == "three years of work" and (d / "sub" / "data.csv").exists()
    assert (d / "night.sumocfg").exists() and (d / MANIFEST).exists()
    # another configuration into its own earlier output: refused, then replaced with --overwrite (own files only)
    assert main(["scenario", "build", "--scenario", "morning", "--out", str(d)]) == 2
    assert "holds an output of another configuration (scenario='night' there, 'morning' now" in capsys.readouterr().err
    assert main(["scenario", "build", "--scenario", "morning", "--out", str(d), "--overwrite"]) == 0
    names = sorted(p.name for p in d.iterdir())
    assert "night.sumocfg" not in names and "morning.sumocfg" in names and "thesis.txt" in names and "sub" in names
    # the same configuration again: its own output, refreshed without --overwrite
    assert main(["scenario", "build", "--scenario", "morning", "--out", str(d)]) == 0


def test_a_failed_run_leaves_no_folder(tmp_path, capsys):
    out = tmp_path / "new"
    assert main(["scenario", "build", "--scenario", "night", "--low-rv-spawns", "no_such_edge", "--out", str(out)]) == 2
    assert "no_such_edge" in capsys.readouterr().err
    assert main(["scenario", "build", "--scenario", "night", "--low-rv-spawns", ",", "--out", str(out)]) == 2
    assert "--low-rv-spawns ',' names no edge id" in capsys.readouterr().err
    for edge in ("1123", "-1005"):  # a sink, an interior segment of the embedded city: no vehicle departs there
        assert main(["scenario", "build", "--scenario", "night", f"--low-rv-spawns={edge}", "--out", str(out)]) == 2
        assert f"low-RV spawn '{edge}' is not a spawn segment" in capsys.readouterr().err
    assert not out.exists()


def test_run_out_naming_a_file_is_one_line(tmp_path, capsys):
    f = tmp_path / "result"
    f.write_text("x")
    assert main(["run", "--steps", "5", "--out", str(f)]) == 2
    err = capsys.readouterr().err
    assert "is a file, not a folder" in err and "Traceback" not in err and f.read_text() == "x"


def test_report_default_never_touches_the_committed_report(tmp_path, monkeypatch, capsys):
    from experiments import report

    assert report.DEFAULT_OUT == Path("results") / "REPORT.md"
    sweep = tmp_path / "s.toml"
    sweep.write_text('[sweep]\nname = "s"\nstore = "s.sqlite"\n[route_selection]\nsteps = 5\n')
    monkeypatch.chdir(tmp_path)
    assert main(["report", str(sweep), "--forecast", str(sweep)]) in (0, 2)
    capsys.readouterr()
    mine = tmp_path / "notes.md"
    mine.write_text("# my notes\n")
    assert main(["report", str(sweep), "--out", str(mine)]) == 2
    assert "exists and was not written by mtjax" in capsys.readouterr().err and mine.read_text() == "# my notes\n"


def test_sweep_example_keeps_an_edited_file(tmp_path, capsys):
    out = tmp_path / "s.toml"
    assert main(["sweep", "example", "--tiny", "--out", str(out)]) == 0
    assert main(["sweep", "example", "--out", str(out)]) == 0  # unedited example: replaced
    out.write_text(out.read_text() + "# my edit\n")
    assert main(["sweep", "example", "--tiny", "--out", str(out)]) == 2
    assert out.read_text().endswith("# my edit\n")


# ---------------------------------------------------------------- atomic writes


@pytest.mark.parametrize("mask, mode", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_atomic_writes_keep_the_umask(tmp_path, mask, mode):
    from mtjax.files import write_json_atomic

    old = os.umask(mask)
    try:
        p = write_json_atomic(tmp_path / "a.json", {"x": 1})
    finally:
        os.umask(old)
    assert stat.S_IMODE(p.stat().st_mode) == mode


def test_an_interrupted_write_leaves_no_temp_file(tmp_path):
    from mtjax.files import atomic_write

    def boom(tmp: Path) -> None:
        tmp.write_text("half")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        atomic_write(tmp_path / "x.npz", boom, suffix=".npz")
    assert not any(tmp_path.iterdir())


def test_stale_parts_of_dead_writers_are_removed_and_nothing_else(tmp_path):
    import subprocess
    import sys

    from mtjax.files import part_path, remove_stale_parts

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    pid = int(dead.stdout)
    stale = tmp_path / f".run_evening_s0_ab.npz.part-{pid}-0123abcd.npz"
    stale.write_bytes(b"half")
    live = part_path(tmp_path / "mine.json")
    live.write_text("being written")
    user = tmp_path / ".hidden.part-notes"
    user.write_text("the user's")
    assert remove_stale_parts(tmp_path) == [stale]
    assert live.exists() and user.exists() and not stale.exists()


# ---------------------------------------------------------------- input files checked before any job


def test_forecaster_of_random_bytes_fails_before_any_job(tmp_path, capsys):
    bad = tmp_path / "prop.npz"
    bad.write_bytes(os.urandom(2048))
    out = tmp_path / "o"
    argv = ["experiment", "route-selection", "--seeds", "1", "--steps", "5", "--forecaster", str(bad), "--out", str(out)]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "--forecaster" in err and "not a propagation parameter file" in err and "pickle" not in err, err
    assert not out.exists()


def test_forecaster_of_another_network_fails_before_any_job(tmp_path, capsys):
    from mtjax.forecast import propagation
    from tests.graphs import random_graph

    g = random_graph(0, 7, 12)
    series = np.random.default_rng(1).random((2, 30, 7, 1)).astype(np.float32)
    path = tmp_path / "other.npz"
    propagation.save(path, propagation.fit(g, series))
    out = tmp_path / "o"
    argv = ["experiment", "coordination", "--seeds", "1", "--steps", "5", "--methods", "ours", "--rates", "0.6",
            "--forecaster", str(path), "--out", str(out)]  # fmt: skip
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "--forecaster" in err and "parameters for 7 segments" in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()


def test_propagation_load_refuses_predecessors_of_another_network(tmp_path):
    from mtjax.forecast import propagation
    from tests.graphs import random_graph

    a = random_graph(0, 9, 20)
    b = random_graph(5, 9, 20)
    series = np.random.default_rng(1).random((2, 40, 9, 1)).astype(np.float32)
    path = tmp_path / "a.npz"
    propagation.save(path, propagation.fit(a, series))
    propagation.load(path, a)
    with pytest.raises(ValueError, match="fitted on another network"):
        propagation.load(path, b)


# ---------------------------------------------------------------- the run cache is keyed by every setting


@pytest.mark.slow
def test_data_collect_cache_is_keyed_by_every_setting(tmp_path, capsys):
    from mtjax.forecast.dataset import load_dataset

    out = tmp_path / "ds"
    base = ["data", "collect", "--runs", "1", "--workers", "1", "--scenario", "night", "--out", str(out)]
    assert main([*base, "--steps", "8"]) == 0
    assert load_dataset(out).n_steps == 8
    capsys.readouterr()
    # other --steps into the same folder: refused (not silently reused), then collected anew with --overwrite
    assert main([*base, "--steps", "12"]) == 2
    assert "steps=8 there, 12 now" in capsys.readouterr().err
    assert main([*base, "--steps", "12", "--overwrite"]) == 0
    assert load_dataset(out).n_steps == 12
    runs = sorted(p.name for p in (tmp_path / "ds.runs").glob("run_*.npz"))
    assert len(runs) == 2  # one cached run per configuration, neither reused for the other
    # --resume insists: a cached run under other settings is named, with the field
    capsys.readouterr()
    assert main([*base, "--steps", "16", "--overwrite", "--resume"]) == 2
    err = capsys.readouterr().err
    assert "--resume:" in err and "steps=" in err and len(err.strip().splitlines()) == 1, err
    # the same configuration again resumes from the cache
    assert main([*base, "--steps", "12"]) == 0
    assert "1 of 1 runs already collected" in capsys.readouterr().err
    assert not list(tmp_path.rglob(".*.part-*"))


# ---------------------------------------------------------------- sweep job timeouts


def test_sweep_job_timeout_is_a_failed_row_and_leaves_no_temp(tmp_path):
    from experiments.sweep.runner import run_jobs
    from experiments.sweep.store import SweepStore, files_dir
    from tests.sweep_fakes import FakeJob

    store = tmp_path / "s.sqlite"
    jobs = [FakeJob("quick"), FakeJob("stuck", behaviour="sleep", flag="30")]
    rep = run_jobs(jobs, store, workers=2, timeout_s=3.0)
    assert rep.done == 1 and rep.failed == 1
    with SweepStore(store) as s:
        row = s.get(jobs[1].key())
    assert row.status == "failed" and row.error.startswith("Timeout: ran longer than the job timeout of 3 s")
    assert not [p for p in files_dir(store).iterdir() if p.name.startswith(".")] if files_dir(store).exists() else True


def test_sweep_timeout_in_toml_and_flag(tmp_path, capsys):
    from experiments.sweep.config import SweepConfigError, load_sweep

    f = tmp_path / "s.toml"
    f.write_text('[sweep]\nname = "s"\ntimeout_s = 90\n[route_selection]\nsteps = 5\n')
    assert load_sweep(f).timeout_s == 90.0
    f.write_text('[sweep]\nname = "s"\ntimeout_s = nan\n[route_selection]\nsteps = 5\n')
    with pytest.raises(SweepConfigError, match="sweep.timeout_s must be a finite number"):
        load_sweep(f)
    f.write_text('[sweep]\nname = "s"\ntimeout_s = 90\n[route_selection]\nsteps = 5\n')
    assert main(["sweep", "run", str(f), "--ray", "local"]) == 2
    assert "not supported with --ray" in capsys.readouterr().err


@pytest.mark.parametrize("body, needle", [
    ("[forecast_data]\nradius_m = nan\n", "forecast_data.radius_m must be a finite number in (0, 10000], got nan"),
    ("[forecast_data]\nradius_m = -5\n", "forecast_data.radius_m must be a finite number"),
    ("[route_selection]\nseeds = [-1]\n", "route_selection.seeds must be an integer in [0, "),
    ("[route_selection]\nsteps = 0\n", "route_selection.steps must be an integer in [1, "),
    ("[coordination]\nrates = [inf]\n", "coordination.rates must be a finite number in (0, 1], got inf"),
    ('[sweep]\nstore = ""\n[route_selection]\nsteps = 5\n', "sweep.store must name a file"),
])  # fmt: skip
def test_sweep_values_use_the_cli_validators(tmp_path, body, needle):
    from experiments.sweep.config import SweepConfigError, load_sweep

    f = tmp_path / "s.toml"
    f.write_text(body)
    with pytest.raises(SweepConfigError) as exc:
        load_sweep(f)
    assert needle in str(exc.value)


def test_numbers_accept_their_range_exactly():
    from experiments.validate import OPEN_RATE, RATE, SEED, InvalidValue

    assert RATE.parse("0") == 0.0 and RATE.parse("1") == 1.0 and SEED.parse(" 7 ") == 7
    for rule, text in ((OPEN_RATE, "0"), (OPEN_RATE, "1"), (SEED, "2147483648"), (SEED, "1.5"), (RATE, "nan")):
        with pytest.raises(InvalidValue):
            rule.parse(text)
    assert math.isclose(OPEN_RATE.parse("0.999"), 0.999)


def test_layers_import_only_downwards():
    """mtjax never imports the shell or the CLIs; the shell never imports the CLIs."""
    import ast

    root = Path(__file__).resolve().parents[1]
    forbidden = {"mtjax": ("sumo_shell", "experiments", "benchmarks", "libsumo", "traci"),
                 "sumo_shell": ("experiments", "benchmarks")}  # fmt: skip
    for pkg, bad in forbidden.items():
        for f in (root / pkg).rglob("*.py"):
            for node in ast.walk(ast.parse(f.read_text())):
                names = [a.name for a in node.names] if isinstance(node, ast.Import) else (
                    [node.module or ""] if isinstance(node, ast.ImportFrom) else [])  # fmt: skip
                for n in names:
                    assert n.split(".")[0] not in bad, f"{f.relative_to(root)} imports {n}"


def test_docs_name_no_developer_paths():
    root = Path(__file__).resolve().parents[1]
    for f in [root / "README.md", *sorted((root / "docs").glob("*.md")), root / "experiments" / "REPORT.md"]:
        text = f.read_text()
        assert "/work/" not in text and "/root/" not in text, f.name


def test_json_of_a_dataset_records_its_data_hash(tmp_path):
    from mtjax.forecast import dataset as fds

    ds = fds.tiny_synthetic_dataset()
    d = fds.save_dataset(ds, tmp_path / "ds")
    meta = json.loads((d / "meta.json").read_text())
    assert meta["data_sha256"] == fds.file_sha256(d / "dataset.npz")
    (d / "dataset.npz").write_bytes((d / "dataset.npz").read_bytes())  # same bytes: still fine
    fds.load_dataset(d)
    other = fds.save_dataset(fds.tiny_synthetic_dataset(seed=1), tmp_path / "other")
    (d / "dataset.npz").write_bytes((other / "dataset.npz").read_bytes())  # a complete file, but not this meta's
    with pytest.raises(fds.DatasetError, match="does not match meta.json"):
        fds.load_dataset(d)


def test_sweep_forecaster_is_checked_before_any_job(tmp_path, capsys):
    bad = tmp_path / "prop.npz"
    bad.write_bytes(os.urandom(512))
    f = tmp_path / "s.toml"
    f.write_text('[sweep]\nname = "s"\n[route_selection]\nsteps = 5\nforecaster = "prop.npz"\n')
    assert main(["sweep", "run", str(f)]) == 2
    err = capsys.readouterr().err
    assert "route_selection.forecaster: " in err and "not a propagation parameter file" in err, err
    assert len(err.strip().splitlines()) == 1 and not (tmp_path / "s.sqlite").exists()


def test_sweep_keys_follow_the_forecaster_content(tmp_path):
    from experiments.sweep.config import load_sweep
    from experiments.sweep.jobs import expand
    from mtjax.forecast import propagation
    from sumo_shell.default_net import default_network
    from sumo_shell.network import load_network

    net = load_network(default_network())
    n = net.n_segments
    rng = np.random.default_rng(0)
    path = tmp_path / "prop.npz"
    f = tmp_path / "s.toml"
    f.write_text('[sweep]\nname = "s"\n[route_selection]\nsteps = 5\nmethods = ["ours"]\nforecaster = "prop.npz"\n')
    keys = []
    for _ in range(2):
        propagation.save(path, propagation.fit(net.graph, rng.random((1, 20, n, 1)).astype(np.float32)))
        keys.append(expand(load_sweep(f))[0].key())
    assert keys[0] != keys[1]  # same path, other content: another job


def test_flags__an_explicit_double_dash_value_is_refused_by_every_flag(capsys, tmp_path, monkeypatch):
    """``--flag=--``: Python 3.11's argparse would store an empty list without calling the flag's rule."""
    monkeypatch.chdir(tmp_path)
    for path, flag, _ in CASES:
        rc = main([*path, *REQUIRED[path], f"{flag}=--"])
        _assert_refused(capsys, rc, tmp_path)


def test_sigterm_removes_the_temporary_folders_of_a_run(tmp_path):
    """A SIGTERM mid-training ends the command as Ctrl-C does: exit 143, one line, its temp folder gone."""
    import subprocess
    import sys
    import time

    tmp = tmp_path / "tmp"
    tmp.mkdir()
    # PYTHONFAULTHANDLER: should the command crash instead (once in a CI run: exit -11, not reproduced in 40
    # runs since), its stderr, shown by the assertion below, holds every thread's Python stack
    env = {**os.environ, "TMPDIR": str(tmp), "JAX_PLATFORMS": "cpu", "PYTHONFAULTHANDLER": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "experiments.cli", "train", "intersection", "--steps", "100000",
                             "--out", str(tmp_path / "ckpt")], env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 240
    while not any(p.name.startswith("mtjax_train_") for p in tmp.iterdir()):
        assert proc.poll() is None and time.monotonic() < deadline, "training never started its temp folder"
        time.sleep(0.2)
    time.sleep(1.0)  # inside the run, SUMO going
    proc.terminate()
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143 and "mtjax: terminated (SIGTERM)" in err and "Traceback" not in err, err
    assert not any(p.name.startswith("mtjax_train_") for p in tmp.iterdir())
    assert not (tmp_path / "ckpt.msgpack").exists()
