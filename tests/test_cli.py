"""The mtjax console script: error paths and short real runs."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from experiments.cli import main
from tests.helpers_sumo import ring_network, tiny_osm


def _run(capsys, *argv):
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def _one_line_error(code, err, needle):
    assert code == 2
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert needle in lines[0]
    assert "Traceback" not in err


def test_cli__missing_network(capsys, tmp_path):
    code, _, err = _run(capsys, "net", "info", str(tmp_path / "nope.net.xml"))
    _one_line_error(code, err, "not found")


def test_cli__malformed_network(capsys, tmp_path):
    bad = tmp_path / "bad.net.xml"
    bad.write_text("<net><edge id='x'")
    code, _, err = _run(capsys, "scenario", "build", "--net", str(bad), "--scenario", "morning", "--out", str(tmp_path / "o"))
    _one_line_error(code, err, "malformed")
    assert not (tmp_path / "o").exists()


def test_cli__unknown_scenario(capsys, tmp_path):
    code, _, err = _run(capsys, "scenario", "build", "--scenario", "noon", "--out", str(tmp_path / "o"))
    _one_line_error(code, err, "unknown scenario 'noon'")
    assert not list((tmp_path).glob("o/*.rou.xml"))


@pytest.mark.parametrize("rate", ["1.5", "-0.2", "abc"])
def test_cli__rv_rate_outside_unit_interval(capsys, tmp_path, rate):
    assert main(["scenario", "build", "--scenario", "morning", "--spawn-rv-rate", rate, "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "--spawn-rv-rate" in err


def test_cli__network_without_border(capsys, tmp_path):
    net = ring_network(tmp_path)
    code, _, err = _run(capsys, "scenario", "build", "--net", str(net), "--scenario", "night", "--out", str(tmp_path / "o"))
    _one_line_error(code, err, "no border")


def test_cli__net_info_of_a_network_shipped_with_sumo(capsys):
    code, out, _ = _run(capsys, "net", "info", "sumo:tools/game/DRT/osm.net.xml", "--json")
    assert code == 0 and json.loads(out)["segments"] == 740
    code, _, err = _run(capsys, "net", "info", "sumo:tools/nothing.net.xml")
    assert code == 2 and "no file 'tools/nothing.net.xml' in the SUMO installation" in err


def test_cli__net_info_json(capsys, colorado_net_path):
    code, out, _ = _run(capsys, "net", "info", str(colorado_net_path), "--json")
    assert code == 0
    info = json.loads(out.strip().splitlines()[-1])
    assert info["segments"] == 611 and info["junction_types"]["traffic_light"] == 18


def test_cli__scenario_build_is_reproducible(capsys, tmp_path, colorado_net_path):
    for d in ("a", "b"):
        code, out, _ = _run(capsys, "scenario", "build", "--net", str(colorado_net_path), "--scenario", "evening",
                            "--spawn-rv-rate", "0.55", "--seed", "3", "--out", str(tmp_path / d))  # fmt: skip
        assert code == 0 and "dropped" in out
    assert (tmp_path / "a" / "evening.rou.xml").read_bytes() == (tmp_path / "b" / "evening.rou.xml").read_bytes()
    assert (tmp_path / "a" / "evening.sumocfg").exists()


def test_cli__import_osm(capsys, tmp_path):
    osm = tiny_osm(tmp_path)
    code, out, err = _run(capsys, "net", "import-osm", str(osm), "--out", str(tmp_path / "tiny.net.xml"))
    assert code == 0, err
    from sumo_shell.network import load_network

    net = load_network(tmp_path / "tiny.net.xml")
    # the residential spur is removed, the primary and secondary roads are kept
    assert net.n_segments >= 4 and net.graph.n_arcs > 0
    assert "wrote" in out


def test_cli__import_osm_with_no_car_road_leaves_nothing_behind(capsys, tmp_path):
    """An extract with no road of a kept type fails in one line, and writes no network that blocks a retry."""
    osm = tiny_osm(tmp_path)
    before = sorted(p.name for p in tmp_path.iterdir())
    out = tmp_path / "new" / "only_spur.net.xml"
    code, _, err = _run(capsys, "net", "import-osm", str(osm), "--keep", "residential,service", "--out", str(out))
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert f"{out} (imported from {osm}): no road segment open to passenger cars" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # not the output, not its new folder, no scratch


def test_cli__run_refuses_before_any_simulation(capsys, tmp_path):
    """The calibration seed, or a checkpoint of the wrong kind, is one line before anything runs or is written."""
    from experiments.coordination import DEFAULT_POLICY

    for argv, needle in ((["--seed", "1000"], "--seed 1000 is the hybrid calibration seed"),
                         (["--method", "wang", "--checkpoint", str(DEFAULT_POLICY)], "a v2 policy checkpoint"),
                         (["--method", "learned", "--policy", str(tmp_path / "none")], "--policy: checkpoint file")):
        code, _, err = _run(capsys, "run", *argv, "--steps", "30", "--out", str(tmp_path / "out"))
        _one_line_error(code, err, needle)
        assert not (tmp_path / "out").exists()


def test_cli__a_closed_pipe_ends_quietly():
    """``mtjax net info NET | head -c 10``: the reader leaves; no BrokenPipeError traceback."""
    import subprocess

    proc = subprocess.Popen([sys.executable, "-m", "experiments.cli", "net", "info", "default"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)  # fmt: skip
    proc.stdout.close()
    with proc.stderr:
        err = proc.stderr.read().decode()
    assert proc.wait(timeout=120) == 141 and "Traceback" not in err, err


def test_cli__import_osm_missing_file(capsys, tmp_path):
    code, _, err = _run(capsys, "net", "import-osm", str(tmp_path / "none.osm"))
    _one_line_error(code, err, "not found")


def test_cli__import_osm_unknown_highway_type_is_named(capsys, tmp_path):
    osm = tmp_path / "a.osm"
    osm.write_text("<osm/>")
    code, _, err = _run(capsys, "net", "import-osm", str(osm), "--keep", "primary,bogus_type")
    _one_line_error(code, err, "--keep 'bogus_type' is not an OSM highway type SUMO's type map knows")


@pytest.mark.slow
def test_cli__run_main_job_short(tmp_path):
    """The console script end to end: a short run on the embedded city."""
    exe = Path(sys.executable).with_name("mtjax")
    proc = subprocess.run([str(exe), "run", "--steps", "120", "--out", str(tmp_path), "--quiet"],
                          capture_output=True, text=True, timeout=300)  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "average waiting, s/vehicle" in proc.stdout and "hybrid_routed" in proc.stdout and "results" in proc.stdout
    res = json.loads((tmp_path / "result.json").read_text())
    assert res["config"]["steps"] == 120 and res["config"]["demand_scale"] == 0.45  # the embedded city's calibration
    assert set(res["runs"]) == {"baseline", "hybrid", "hybrid_routed"}  # the routing's own effect shows
    for r in res["runs"].values():
        assert r["vehicles"] > 0 and r["seed"] == 0 and "vehicle_weighted" in r["shortage"]
    assert res["runs"]["baseline"]["vehicles"] == res["runs"]["hybrid_routed"]["vehicles"]  # the same demand
    assert (tmp_path / "shortage_map.png").stat().st_size > 1000


def test_cli__help_for_every_command():
    for argv in (["--help"], ["run", "--help"], ["net", "info", "--help"], ["net", "import-osm", "--help"],
                 ["scenario", "build", "--help"]):  # fmt: skip
        assert main(argv) == 0


def test_list_flags__a_repeat_counts_once():
    from experiments.validate import RATE, name_list, number_list

    assert number_list(RATE)("0.5,0.6,0.5") == [0.5, 0.6]
    assert number_list(RATE, unique=False)("0.6,0.6,0.8") == [0.6, 0.6, 0.8]  # train policy's cycle: repeats weigh
    assert name_list(("a", "b", "c"))("b,a,b") == ["b", "a"]


def test_training_seeds__every_episode_seed_fits_sumos_int():
    from experiments.validate import last_episode_seed_problem

    assert last_episode_seed_problem(2147482, 999) is None  # 2147482999 < 2^31 - 1
    problem = last_episode_seed_problem(2147482, 1671)
    assert "last episode seed 2147483670" in problem and "at most 2147481" in problem
    assert last_episode_seed_problem(2147481, 1671) is None
