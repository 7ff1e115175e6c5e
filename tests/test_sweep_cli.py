"""``mtjax sweep``: example, run, status, resume after kill -9, Ray (real SUMO, small)."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from experiments.cli import main
from experiments.sweep.config import load_sweep
from experiments.sweep.jobs import expand
from experiments.sweep.store import SweepStore, files_dir

SMALL = """
[sweep]
name = "small"
store = "small.sqlite"

[route_selection]
scenarios = ["evening"]
methods = ["baseline"]
seeds = 6
steps = 300
"""


def _status(capsys, path, *extra) -> dict:
    capsys.readouterr()
    assert main(["sweep", "status", str(path), "--json", *extra]) == 0
    return json.loads(capsys.readouterr().out)


def _one_line_error(capsys, argv, needle):
    capsys.readouterr()
    assert main(argv) == 2
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(lines) == 1 and needle in lines[0], lines


def test_sweep_example__tiny_and_full_are_valid_sweeps(tmp_path, capsys):
    for flag, kinds in ((["--tiny"], 12), ([], None)):
        out = tmp_path / f"s{len(flag)}.toml"
        assert main(["sweep", "example", *flag, "--out", str(out)]) == 0
        cfg = load_sweep(out)
        assert cfg.route_selection is not None and cfg.forecast_data is not None and cfg.coordination is not None
        if kinds:  # 1 scenario x 1 target x 2 seeds x 3 methods + 2 scenarios x 1 seed + 4 coordination, all short
            rs, fd, co = cfg.route_selection, cfg.forecast_data, cfg.coordination
            assert len(rs.scenarios) * len(rs.targets) * len(rs.seeds) * len(rs.methods) + len(fd.scenarios) * len(fd.seeds) + 4 == kinds
            assert len(expand(cfg)) == kinds
            assert rs.steps <= 120 and fd.steps <= 120 and co.steps <= 120 and rs.networks == ("default",)


def test_sweep_cli__bad_input_is_one_line(tmp_path, capsys, monkeypatch):
    bad = tmp_path / "bad.toml"
    bad.write_text("[coordination]\nrates = [2.0]\n")
    _one_line_error(capsys, ["sweep", "run", str(bad)], "coordination.rates must be a finite number in (0, 1], got 2.0")
    _one_line_error(capsys, ["sweep", "status", str(tmp_path / "none.toml")], "sweep file not found")
    bad.write_text("[route_selection\n")
    _one_line_error(capsys, ["sweep", "status", str(bad)], "not valid TOML")
    (tmp_path / "n.net.xml").write_text("<net/>")
    ok = tmp_path / "ok.toml"
    ok.write_text('[route_selection]\nnetworks = ["n.net.xml"]\nmethods = ["baseline"]\nsteps = 10\n')
    _one_line_error(capsys, ["sweep", "run", str(ok), "--workers", "0"], "--workers")
    # a network that cannot be read is one line before any job, not a failed row per job
    _one_line_error(capsys, ["sweep", "run", str(ok)], "route_selection.networks: ")
    assert not (tmp_path / "ok.sqlite").exists()
    from sumo_shell.default_net import default_network

    shutil.copyfile(default_network(), tmp_path / "n.net.xml")
    monkeypatch.setitem(sys.modules, "ray", None)  # as if ray were not installed
    _one_line_error(capsys, ["sweep", "run", str(ok), "--ray", "local"], "ray is not installed")
    assert not (tmp_path / "ok.sqlite").exists() or _status(capsys, ok)["done"] == 0


def test_sweep_cli__help():
    for argv in (["sweep", "--help"], ["sweep", "run", "--help"], ["sweep", "status", "--help"], ["sweep", "example", "--help"]):
        assert main(argv) == 0


@pytest.mark.slow
def test_sweep_cli__tiny_example_end_to_end(tmp_path, capsys):
    toml = tmp_path / "tiny.toml"
    assert main(["sweep", "example", "--tiny", "--out", str(toml)]) == 0
    assert _status(capsys, toml) == {"done": 0, "pending": 12, "failed": 0}
    assert main(["sweep", "run", str(toml), "--workers", "2"]) == 0
    assert "12 done, 0 failed, 0 pending of 12" in capsys.readouterr().out
    assert _status(capsys, toml) == {"done": 12, "pending": 0, "failed": 0}
    with SweepStore(tmp_path / "tiny.sqlite") as store:
        rows = store.rows()
    assert sorted(r.kind for r in rows) == ["coordination"] * 4 + ["forecast_data"] * 2 + ["route_selection"] * 6
    for r in rows:
        if r.kind == "coordination":
            assert r.result["metrics"]["steps"] == 100 and r.result["method"] in ("notl", "tl", "wang", "ours")
        elif r.kind == "route_selection":
            assert r.result["metrics"]["steps"] == 120 and r.result["metrics"]["vehicles"] > 0 and r.files == []
        else:
            assert r.files == ["run.npz"] and r.result["shape"][0] == 60
            with np.load(files_dir(tmp_path / "tiny.sqlite") / r.key / "run.npz") as z:
                assert z["true_mask"].shape == tuple(r.result["shape"]) and z["true_mask"].any()
    assert main(["sweep", "run", str(toml), "--workers", "2"]) == 0  # all done: runs nothing
    out = capsys.readouterr()
    assert "ran 0" in out.out and "resuming: 12 of 12" in out.err
    # an override makes other jobs: two pending, the rest of the file's jobs unaffected
    assert _status(capsys, toml, "--set", "forecast_data.steps=30") == {"done": 10, "pending": 2, "failed": 0}
    # the report reads exactly this sweep's rows
    report = tmp_path / "REPORT.md"
    assert main(["report", str(toml), "--out", str(report)]) == 0
    text = report.read_text()
    assert "12 of 12 jobs done" in text and "### city_s7_j70: shortage index (2 seeds per cell)" in text
    assert "**night**" in text and "| 60% | notl | 1 |" in text and "| evening | 50% |" in text
    assert "physics `priority`" in text and "**Targets (priority)**" in text
    for fig in ("rs_avg_si_city_s7_j70.png", "rs_map_city_s7_j70.png", "rs_hist_city_s7_j70.png", "coordination_city_s7_j70_priority.png"):
        assert (tmp_path / "report_figures" / fig).stat().st_size > 1000 and fig in text


@pytest.mark.slow
def test_sweep_cli__resume_after_kill9_of_the_whole_run(tmp_path, capsys):
    toml = tmp_path / "small.toml"
    toml.write_text(SMALL)
    exe = Path(sys.executable).with_name("mtjax")
    proc = subprocess.Popen([str(exe), "sweep", "run", str(toml), "--workers", "2"], start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)  # fmt: skip
    store_path = tmp_path / "small.sqlite"
    deadline = time.monotonic() + 120
    done = 0
    while done < 1 and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.2)
        if store_path.exists():
            with SweepStore(store_path) as store:
                done = sum(s == "done" for s in store.statuses().values())
    with contextlib.suppress(ProcessLookupError):
        os.killpg(proc.pid, signal.SIGKILL)  # the parent and its workers, mid-run
    proc.wait()
    first = _status(capsys, toml)
    assert first["done"] >= 1 and first["pending"] >= 1 and first["failed"] == 0, first
    with SweepStore(store_path) as store:
        assert store.integrity_ok()
        stamps = {r.key: r.finished_at for r in store.rows()}
    assert main(["sweep", "run", str(toml), "--workers", "2"]) == 0
    assert f"resuming: {first['done']} of 6 jobs already done" in capsys.readouterr().err
    assert _status(capsys, toml) == {"done": 6, "pending": 0, "failed": 0}
    with SweepStore(store_path) as store:
        rows = store.rows()
    assert len(rows) == 6 and all(r.attempts == 1 for r in rows)
    assert all(r.finished_at == stamps[r.key] for r in rows if r.key in stamps)  # finished jobs were not redone


@pytest.mark.slow
def test_sweep_cli__ray_local(tmp_path, capsys):
    pytest.importorskip("ray")
    toml = tmp_path / "ray.toml"
    toml.write_text('[route_selection]\nmethods = ["baseline"]\nseeds = 2\nsteps = 60\n')
    exe = Path(sys.executable).with_name("mtjax")  # a fresh process: Ray forks, and this one holds JAX's threads
    proc = subprocess.run([str(exe), "sweep", "run", str(toml), "--ray", "local", "--workers", "2"],
                          capture_output=True, text=True, timeout=300)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert _status(capsys, toml) == {"done": 2, "pending": 0, "failed": 0}
