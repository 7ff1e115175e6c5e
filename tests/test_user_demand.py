"""A user's own SUMO demand (issue [4/6]): route files with <trip>, <flow> and non-car vehicles, RVs drawn per vehicle."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from experiments.cli import main
from sumo_shell.demand import DemandError, RvRule, UserDemand, check_demand, read_sumocfg, user_run

# border segments of the embedded city (spawns have no predecessor, sinks no successor)
SPAWNS = ("-1123", "-1136", "-1241", "-1407", "-1717", "-1721")
SINKS = ("1123", "1136", "1241", "1407", "1717", "1721")


def user_routes(folder: Path, *, sorted_departures: bool = True) -> Path:
    """A small hand-written demand: cars and typed RVs as <flow> and <trip>, a bicycle, a truck and a pedestrian."""
    flows = (
        '    <flow id="f0" type="car" begin="0" end="200" vehsPerHour="900" from="-1717" to="1721"/>\n'
        '    <flow id="f1" type="car" begin="0" end="200" vehsPerHour="600" from="-1721" to="1123"/>\n'
        '    <flow id="f2" type="robot" begin="0" end="200" period="20" from="-1123" to="1717"/>\n'
        '    <person id="p0" depart="0"><walk from="-1123" to="-1136"/></person>\n'
    )
    trips = (
        '    <trip id="t0" type="car" depart="0" from="-1123" to="1136"/>\n'
        '    <trip id="t1" type="robot" depart="1" from="-1136" to="1241"/>\n'
        '    <trip id="b0" type="bike" depart="2" from="-1241" to="1407"/>\n'
        '    <trip id="k0" type="truck" depart="3" from="-1407" to="1123"/>\n'
    )
    body = flows + trips if sorted_departures else trips + flows
    f = folder / "mine.rou.xml"
    f.write_text(
        "<routes>\n"
        '    <vType id="car" vClass="passenger" sigma="0.7" tau="1.2"/>\n'
        '    <vType id="bike" vClass="bicycle"/>\n'
        '    <vType id="truck" vClass="truck" length="12"/>\n'
        '    <vType id="robot" vClass="passenger" sigma="0"/>\n' + body + "</routes>\n"
    )
    return f


@pytest.fixture(scope="module")
def net():
    from sumo_shell.default_net import default_network
    from sumo_shell.network import load_network

    return load_network(default_network())


def test_check_demand_counts_what_the_files_hold(tmp_path, net):
    c = check_demand(UserDemand((str(user_routes(tmp_path)),)), net)
    assert (c.vehicles, c.trips, c.flows) == (0, 4, 3)
    assert c.types == {"car": "passenger", "bike": "bicycle", "truck": "truck", "robot": "passenger"}


def test_check_demand_takes_named_routes_sumo_types_and_a_flow_named_like_a_vehicle(tmp_path, net):
    """What SUMO runs is not refused: a flow may share a vehicle's id (its vehicles are f.0, f.1, ...)."""
    f = tmp_path / "ok.rou.xml"
    f.write_text('<routes>\n  <route id="r1" edges="-1005 -848"/>\n'
                 '  <vehicle id="a" depart="0" route="r1" type="DEFAULT_VEHTYPE"/>\n'
                 '  <flow id="a" begin="1" end="5" number="2" route="r1"/>\n'
                 '  <vehicle id="b" depart="6"><route id="r1" edges="-1005 -848"/></vehicle>\n'
                 '  <vehicle id="c" depart="7"><route id="r1" edges="-1005 -848"/></vehicle>\n</routes>\n')  # fmt: skip
    c = check_demand(UserDemand((str(f),)), net)  # SUMO ignores the ids of routes inside a vehicle
    assert (c.vehicles, c.flows) == (3, 1)


@pytest.mark.parametrize("case, needle", [
    ("edges", "names 3 edge(s) the network city_s7_j70.net.xml lacks, e.g. nowhere1, nowhere2, nowhere3"),
    ("not_xml", "not SUMO XML"),
    ("not_routes", "not a SUMO route file (root element <net>"),
    ("unsorted", "departures are not sorted ('f0' at 0 s after 'k0' at 3 s); SUMO would skip it"),
    ("types", "--rv-types ghost: not defined in the demand's files"),
    ("empty", "holds no <vehicle>, <trip> or <flow>"),
    ("dup_trip", "trip id 't0' is defined twice in mine.rou.xml; SUMO refuses a repeated id"),
    ("dup_flow", "flow id 'f0' is defined twice in mine.rou.xml"),
    ("dup_type", "vType id 'car' is defined twice in mine.rou.xml"),
    ("no_type", "mine.rou.xml: <trip id='t0'> names type='cab', which no file of the demand defines"),
    ("no_route", "mine.rou.xml: <vehicle id='v9'> names route='r9', which no file of the demand defines"),
])  # fmt: skip
def test_check_demand_refuses_with_one_line(tmp_path, net, case, needle):
    f = user_routes(tmp_path, sorted_departures=case != "unsorted")
    types: tuple[str, ...] = ()
    if case == "edges":
        f.write_text(f.read_text().replace('to="1721"', 'to="nowhere1"').replace('to="1717"', 'to="nowhere2"')
                     .replace('to="1136"', 'to="nowhere3"'))  # fmt: skip
    elif case == "not_xml":
        f.write_text("this is not xml <")
    elif case == "not_routes":
        f.write_text("<net></net>")
    elif case == "types":
        types = ("ghost",)
    elif case == "empty":
        f.write_text('<routes><vType id="car"/></routes>')
    elif case.startswith("dup_"):  # SUMO stops on each of these only once the run has started
        line = {"dup_trip": '    <trip id="t0" type="car" depart="9" from="-1123" to="1136"/>\n',
                "dup_flow": '    <flow id="f0" type="car" begin="9" end="20" period="5" from="-1717" to="1721"/>\n',
                "dup_type": '    <vType id="car"/>\n'}[case]  # fmt: skip
        f.write_text(f.read_text().replace("</routes>", line + "</routes>"))
    elif case == "no_type":
        f.write_text(f.read_text().replace('<trip id="t0" type="car"', '<trip id="t0" type="cab"'))
    elif case == "no_route":
        f.write_text(f.read_text().replace("</routes>", '    <vehicle id="v9" depart="9" route="r9"/>\n</routes>'))
    with pytest.raises(DemandError) as exc:
        check_demand(UserDemand((str(f),), rv_types=types), net)
    assert needle in str(exc.value) and "\n" not in str(exc.value)


@pytest.mark.parametrize("depart, needle", [
    ("nan", 'depart="nan" is not a time in seconds >= 0'), ("-5", 'depart="-5"'), ("abc", 'depart="abc"'),
    ("triggered", None), ("0:00:02", None), ("2.5", None),
])  # fmt: skip
def test_check_demand_reads_departure_times_strictly(tmp_path, net, depart, needle):
    f = tmp_path / "d.rou.xml"
    f.write_text(f'<routes><trip id="t" depart="{depart}" from="-1123" to="1136"/></routes>')
    if needle is None:  # SUMO's keywords and its h:m:s form are times too
        assert check_demand(UserDemand((str(f),)), net).trips == 1
        return
    with pytest.raises(DemandError) as exc:
        check_demand(UserDemand((str(f),)), net)
    assert f'd.rou.xml: <trip id="t"> {needle}' in str(exc.value)


@pytest.mark.parametrize("time_xml, needle", [
    ('<begin value="abc"/>', '<begin value="abc"/> is not a time in seconds >= 0'),
    ('<begin value="nan"/>', '<begin value="nan"/>'),
    ('<end value="inf"/>', '<end value="inf"/>'),
])  # fmt: skip
def test_sumocfg_times_that_are_not_times_are_one_line(tmp_path, time_xml, needle):
    user_routes(tmp_path)
    cfg = tmp_path / "a.sumocfg"
    cfg.write_text(f'<configuration><input><route-files value="mine.rou.xml"/></input><time>{time_xml}</time>'
                   '</configuration>')
    with pytest.raises(DemandError, match=re.escape(needle)):
        read_sumocfg(cfg)


def test_sumocfg_end_minus_one_is_no_end(tmp_path):
    user_routes(tmp_path)
    cfg = tmp_path / "a.sumocfg"
    cfg.write_text('<configuration><input><route-files value="mine.rou.xml"/></input>'
                   '<time><begin value="0"/><end value="-1"/></time></configuration>')
    assert read_sumocfg(cfg)[1].end_s is None  # SUMO's default end: the command's --end or --steps decide


def test_a_window_past_the_step_cap_is_refused(tmp_path, net):
    with pytest.raises(DemandError, match="over 10000000 s"):
        check_demand(UserDemand((str(user_routes(tmp_path)),), end_s=1e9), net)


def test_sumocfg_with_missing_files_is_one_line(tmp_path):
    cfg = tmp_path / "a.sumocfg"
    cfg.write_text('<configuration><input><net-file value="x.net.xml"/><route-files value="gone.rou.xml"/></input></configuration>')
    with pytest.raises(DemandError, match="net-file x.net.xml not found"):
        read_sumocfg(cfg)


@pytest.mark.parametrize("argv, needle", [
    (["--routes", "R", "--scenario", "night"], "give --scenario or a user's demand (--routes / --sumocfg), not both"),
    (["--routes", "R", "--sumocfg", "C"], "give --routes or --sumocfg, not both"),
    (["--routes", "R", "--begin", "50", "--end", "10"], "--begin 50 is not before --end 10"),
    (["--routes", "R", "--rv-types", "ghost"], "--rv-types ghost: not defined"),
    (["--rv-share", "0.5"], "--rv-share needs a user's demand"),
    (["--routes", "R", "--methods", "baseline,floor"], "--methods floor needs a generated scenario"),
    (["--sumocfg", "C"], "route-files gone.rou.xml not found"),
    (["--routes", "L"], "no vehicle of the demand departs in the simulated window 0-5 s (the first at 5000 s)"),
])  # fmt: skip
def test_cli_bad_demand_is_one_line_and_writes_nothing(tmp_path, capsys, argv, needle):
    routes = user_routes(tmp_path)
    cfg = tmp_path / "c.sumocfg"
    cfg.write_text('<configuration><input><route-files value="gone.rou.xml"/></input></configuration>')
    late = tmp_path / "late.rou.xml"
    late.write_text('<routes><trip id="t" depart="5000" from="-1123" to="1136"/></routes>')
    argv = [str(routes) if a == "R" else str(cfg) if a == "C" else str(late) if a == "L" else a for a in argv]
    out = tmp_path / "o"
    assert main(["experiment", "route-selection", "--seeds", "1", "--steps", "5", "--out", str(out), *argv]) == 2
    err = capsys.readouterr().err
    assert needle in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()


def test_rv_draw_is_seeded_per_vehicle():
    a, b = RvRule(share=0.6, seed=3), RvRule(share=0.6, seed=4)
    ids = [f"f0.{k}" for k in range(2000)]
    da, db = [a.drawn(v) for v in ids], [b.drawn(v) for v in ids]
    assert da == [RvRule(share=0.6, seed=3).drawn(v) for v in ids]  # same seed, same RVs
    assert da != db and abs(np.mean(da) - 0.6) < 0.04 and abs(np.mean(db) - 0.6) < 0.04


def _rv_ids(net, routes: Path, folder: Path, rule: RvRule, steps: int = 150) -> tuple[set, set, dict]:
    import libsumo

    from sumo_shell.session import SessionConfig, SumoSession

    cfg, _ = user_run(net.path, UserDemand((str(routes),)), folder, steps=steps, rv_share=None, seed=0)
    rvs, everyone, types = set(), set(), {}
    with SumoSession(SessionConfig(sumocfg=cfg, seed=0), net, rv_rule=rule) as s:
        for _ in range(steps):
            s.step()
            snap = s.snapshot()
            names = [s.sumo_id(v) for v in snap.vid.tolist()]  # SUMO ids of this step's vehicles
            everyone.update(names)
            rvs.update(n for n, r in zip(names, snap.is_rv) if r)
            for n in names:
                types[n] = libsumo.vehicle.getTypeID(n)
    return rvs, everyone, types


def test_session_draws_rvs_among_cars_only_and_keeps_others(tmp_path, net):
    routes = user_routes(tmp_path)
    rule = RvRule(types=frozenset({"robot"}), share=0.6, seed=5)
    rvs, everyone, types = _rv_ids(net, routes, tmp_path / "a", rule)
    again, _, _ = _rv_ids(net, routes, tmp_path / "b", rule)
    assert rvs == again  # same file, same seed: the same RVs
    assert {"b0", "k0"} <= everyone and not {"b0", "k0"} & rvs  # bicycle and truck drive, as HVs
    assert types["b0"] == "bike" and types["k0"] == "truck"
    robots = {v for v in everyone if v.startswith(("f2.", "t1"))}
    assert robots <= rvs and all(types[v] == "robot" for v in robots)  # typed RVs as they are
    cars = [v for v in everyone if v.startswith(("f0.", "f1.", "t0"))]
    drawn = [v for v in cars if v in rvs]
    assert all(types[v] == "car@rv" for v in drawn)  # the user's car parameters, copied
    assert 0.35 < len(drawn) / len(cars) < 0.85


@pytest.mark.slow
def test_user_demand_end_to_end_same_numbers_for_same_seed(tmp_path, capsys):
    routes = user_routes(tmp_path)
    base = ["experiment", "coordination", "--routes", str(routes), "--rv-share", "0.6", "--rv-types", "robot",
            "--seeds", "1", "--steps", "150", "--methods", "notl,tl,rv,phase", "--workers", "2"]  # fmt: skip
    assert main([*base, "--out", str(tmp_path / "a")]) == 0
    assert main([*base, "--out", str(tmp_path / "b")]) == 0
    sa = json.loads((tmp_path / "a" / "summary.json").read_text())
    sb = json.loads((tmp_path / "b" / "summary.json").read_text())
    key = lambda s: [(c["method"], c["avg_waiting_s"], c["vehicles"], c["arrived"]) for c in s["cells"]]  # noqa: E731
    assert key(sa) == key(sb)
    cells = {c["method"]: c for c in sa["cells"]}
    assert cells["notl"]["vehicles"] == cells["rv"]["vehicles"] > 20 and cells["notl"]["scenario"] == "mine"
    runs = {r["method"]: r for r in sa["runs"]}
    assert runs["rv"]["seed"] == 0
    jobs = {json.loads(p.read_text())["method"]: json.loads(p.read_text()) for p in (tmp_path / "a" / "jobs").glob("*.json")}
    assert jobs["notl"]["metrics"]["rv_share"] == 0.0 and 0.4 < jobs["rv"]["metrics"]["rv_share"] < 0.9
    assert jobs["rv"]["job"]["demand"]["rv_types"] == ["robot"]
    capsys.readouterr()
    # route selection and data collection on the same file
    rs = ["experiment", "route-selection", "--routes", str(routes), "--seeds", "1", "--steps", "100",
          "--methods", "baseline,ours", "--workers", "2", "--out", str(tmp_path / "rs")]  # fmt: skip
    assert main(rs) == 0
    summary = json.loads((tmp_path / "rs" / "summary.json").read_text())
    assert summary["runs"][0]["scenario"] == "mine" and "vehicle_weighted" in summary["runs"][0]["by_definition"]["baseline"]
    dc = ["data", "collect", "--routes", str(routes), "--rv-share", "0.5", "--runs", "1", "--steps", "60",
          "--workers", "1", "--out", str(tmp_path / "ds")]  # fmt: skip
    assert main(dc) == 0
    from mtjax.forecast.dataset import load_dataset

    ds = load_dataset(tmp_path / "ds")
    assert ds.n_steps == 60 and ds.true_mask.any() and ds.scenario == "mine"


def test_sweep_demands_mix_generated_and_user_files_keyed_by_content(tmp_path):
    from experiments.sweep.config import load_sweep
    from experiments.sweep.jobs import expand

    routes = user_routes(tmp_path)
    f = tmp_path / "s.toml"
    f.write_text('[sweep]\nname = "u"\n[coordination]\ndemands = ["night", "routes:mine.rou.xml"]\n'
                 'rates = [0.6]\nmethods = ["tl", "phase"]\nseeds = [0]\nsteps = 50\n')  # fmt: skip
    jobs = expand(load_sweep(f))
    assert sorted({j.spec.scenario for j in jobs}) == ["mine", "night"] and len(jobs) == 4
    user = [j for j in jobs if j.spec.demand is not None]
    assert user[0].spec.demand.routes == (str(routes.resolve()),)
    key = user[0].key()
    routes.write_text(routes.read_text().replace('vehsPerHour="900"', 'vehsPerHour="800"'))
    assert expand(load_sweep(f))[[j.spec.demand is not None for j in jobs].index(True)].key() != key
    generated = [j.key() for j in jobs if j.spec.demand is None]
    assert [j.key() for j in expand(load_sweep(f)) if j.spec.demand is None] == generated  # the others unchanged


def test_sweep_with_a_broken_sumocfg_is_one_line(tmp_path, capsys):
    cfg = tmp_path / "broken.sumocfg"
    cfg.write_text('<configuration><input><route-files value="gone.rou.xml"/></input></configuration>')
    f = tmp_path / "s.toml"
    f.write_text('[sweep]\nname = "u"\n[coordination]\ndemands = ["sumocfg:broken.sumocfg"]\nmethods = ["tl"]\nsteps = 10\n')
    assert main(["sweep", "status", str(f)]) == 2
    err = capsys.readouterr().err
    assert "route-files gone.rou.xml not found" in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
