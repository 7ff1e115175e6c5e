"""Scenario building: determinism, RV shares, bad input."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from sumo_shell.default_net import default_network
from sumo_shell.network import load_network
from sumo_shell.scenarios import (
    TIMES_OF_DAY,
    ScenarioError,
    build_scenario,
    choose_low_rv_spawns,
    pair_routes,
    scenario_config,
)
from tests.helpers_sumo import ring_network


@pytest.fixture(scope="module")
def city():
    return load_network(default_network())


def _vehicles(path):
    root = ET.parse(path).getroot()
    routes = {r.get("id"): r.get("edges").split() for r in root.iter("route")}
    return [(v.get("type"), routes[v.get("route")]) for v in root.iter("vehicle")]


def test_scenario__same_seed_byte_identical(city, tmp_path):
    cfg = scenario_config("evening", spawn_rv_rate=0.55, seed=3)
    a = build_scenario(city, cfg, tmp_path / "a")
    b = build_scenario(city, cfg, tmp_path / "b")
    assert a.routes_file.read_bytes() == b.routes_file.read_bytes()
    c = build_scenario(city, scenario_config("evening", seed=4), tmp_path / "c")
    assert a.routes_file.read_bytes() != c.routes_file.read_bytes()


@pytest.mark.parametrize("rate", [0.55, 0.85])
def test_scenario__rv_share_within_binomial_tolerance(city, tmp_path, rate):
    built = build_scenario(city, scenario_config("morning", spawn_rv_rate=rate, seed=1), tmp_path)
    veh = _vehicles(built.routes_file)
    low = set(built.low_rv_spawns)
    normal = [t == "rv" for t, r in veh if r[0] not in low]
    lowv = [t == "rv" for t, r in veh if r[0] in low]
    n = len(normal)
    assert abs(np.mean(normal) - rate) < 4 * math.sqrt(rate * (1 - rate) / n)
    if lowv:
        assert abs(np.mean(lowv) - 0.2) < 4 * math.sqrt(0.2 * 0.8 / len(lowv)) + 1e-9
    assert built.n_rv == sum(t == "rv" for t, _ in veh)


def test_scenario__routes_start_at_spawns_and_follow_graph(city, tmp_path):
    built = build_scenario(city, scenario_config("night", seed=0), tmp_path)
    arcs = set(zip(np.asarray(city.graph.senders).tolist(), np.asarray(city.graph.receivers).tolist()))
    for _, route in _vehicles(built.routes_file):
        idx = city.indices(route)
        assert city.is_spawn[idx[0]] and city.is_sink[idx[-1]]
        assert all((a, b) in arcs for a, b in zip(idx[:-1], idx[1:]))


def test_scenario__evening_concentrates_demand_at_busy_spawns(city, tmp_path):
    ev = build_scenario(city, scenario_config("evening", seed=0), tmp_path / "e")
    ni = build_scenario(city, scenario_config("night", seed=0), tmp_path / "n")
    assert ev.n_vehicles > 2 * ni.n_vehicles
    assert ev.low_rv_spawns and TIMES_OF_DAY["evening"].busy_weight > 1


def test_scenario__low_rv_spawns_keep_rvs_in_surplus(colorado_network, tmp_path):
    assert len(choose_low_rv_spawns(colorado_network, spawn_rv_rate=0.55)) >= 1
    for rate in (0.55, 0.65, 0.85):
        chosen = choose_low_rv_spawns(colorado_network, spawn_rv_rate=rate)
        assert all(colorado_network.is_spawn[colorado_network.index[e]] for e in chosen)
        built = build_scenario(colorado_network, scenario_config("evening", spawn_rv_rate=rate), tmp_path / str(rate))
        assert built.low_rv_spawns == chosen
        assert built.expected_rv_share >= rate - 0.05 - 1e-9


def test_scenario__colorado_pairs_only_reachable(colorado_network):
    pr = pair_routes(colorado_network)
    assert pr.routes and pr.n_pairs == len(pr.routes) + pr.dropped_unreachable + pr.dropped_not_in_graph


@pytest.mark.parametrize("field", ["spawn_rv_rate", "low_rv_rate"])
@pytest.mark.parametrize("value", [-0.1, 1.5, float("nan")])
def test_scenario__rate_outside_unit_interval_rejected(field, value):
    with pytest.raises(ScenarioError, match="must be in"):
        scenario_config("morning", **{field: value})


def test_scenario__unknown_name_rejected():
    with pytest.raises(ScenarioError, match="unknown scenario 'noon'"):
        scenario_config("noon")


def test_scenario__network_without_border_rejected(tmp_path):
    net = load_network(ring_network(tmp_path))
    with pytest.raises(ScenarioError, match="no border"):
        build_scenario(net, scenario_config("morning"), tmp_path / "out")
    assert not (tmp_path / "out" / "morning.rou.xml").exists()


def test_scenario__unknown_low_rv_spawn_rejected(city, tmp_path):
    with pytest.raises(ScenarioError, match="nope"):
        build_scenario(city, scenario_config("morning", low_rv_spawns=("nope",)), tmp_path)


def test_scenario__speed_factor_cut_is_written_and_bounds_every_driver(city, tmp_path):
    """An explicit, recorded physics choice: with a cut at 1.25 no driver is faster than the reservation assumes."""
    import libsumo

    from sumo_shell.scenarios import VehicleTypes

    default = build_scenario(city, scenario_config("evening", seed=1), tmp_path / "a")
    assert "speedFactor" not in default.routes_file.read_text()  # None: SUMO's own distribution, as before
    assert "speed_factor_max" not in default.routes_file.read_text()  # the header too: files as before the option
    cut = scenario_config("evening", seed=1, vtypes=VehicleTypes(speed_factor_max=1.25))
    built = build_scenario(city, cut, tmp_path / "b")
    assert built.routes_file.read_text().count('speedFactor="normc(1,0.1,0.2,1.25)"') == 2  # RV and HV types
    libsumo.start(["sumo", "-c", str(built.sumocfg), "--seed", "1", "--no-step-log", "true", "--no-warnings", "true"])
    try:
        factors = []
        for _ in range(200):
            libsumo.simulationStep()
            factors += [libsumo.vehicle.getSpeedFactor(v) for v in libsumo.simulation.getDepartedIDList()]
    finally:
        libsumo.close()
    assert len(factors) > 50 and max(factors) <= 1.25 and min(factors) >= 0.2
    with pytest.raises(ScenarioError, match="speed factor max must be in \\[1, 2\\]"):
        VehicleTypes(speed_factor_max=2.5)


def test_coordination_job_key__unchanged_without_a_speed_factor_cut(monkeypatch):
    from experiments.coordination import CoordinationJob
    from sumo_shell import phase_control

    job = CoordinationJob("n.net.xml", "evening", "phase", 0.6, 0)
    now = job.key()
    monkeypatch.setattr(phase_control, "CONTROLLER_VERSION", 9)
    assert job.key() == "evening_phase_r0.6_s0_1b37dedd"  # the key before the option existed (controller 9)
    assert now != job.key()  # a new controller version is a new job
    assert CoordinationJob("n.net.xml", "evening", "phase", 0.6, 0, speed_factor_max=1.25).key() != job.key()


@pytest.mark.parametrize("rate", [0.0, 0.1])
def test_scenario__low_rv_spawns_never_raise_a_low_rv_rate(city, tmp_path, rate):
    """Below the low-RV spawns' own 0.2 they draw the spawn rate too (they used to lift every rate to about 0.2)."""
    built = build_scenario(city, scenario_config("evening", spawn_rv_rate=rate, seed=0), tmp_path)
    share = built.n_rv / built.n_vehicles  # 0.208 at both rates before (seed 0)
    assert share <= rate + 4 * math.sqrt(max(rate * (1 - rate), 1e-9) / built.n_vehicles)
    assert built.expected_rv_share == pytest.approx(rate)  # what the floor run rebuilds at


def test_job_keys__change_only_where_the_low_rate_demand_changed():
    from experiments.coordination import CoordinationJob
    from experiments.route_selection import RouteJob

    assert "low_rv" not in str(CoordinationJob("n", "evening", "phase", 0.6, 0).key())
    low, high = CoordinationJob("n", "evening", "rv", 0.1, 0), CoordinationJob("n", "evening", "rv", 0.5, 0)
    from sumo_shell.demand import key_fields

    assert key_fields(low).get("low_rv_spawns_capped") and "low_rv_spawns_capped" not in key_fields(high)
    assert key_fields(RouteJob("n", "evening", 0.1, 0, "baseline", 60)).get("low_rv_spawns_capped")
