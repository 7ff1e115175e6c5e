"""Junction physics, collision pairs, the hybrid selection and the phase controller ([1/6])."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from experiments.cli import main as cli
from experiments.hybrid import choose
from mtjax.intersection import checkpoint as ckpt
from mtjax.intersection.dqn import DQNConfig, make_dqn
from mtjax.intersection.obs import ObsConfig, obs_dim
from sumo_shell.metrics import CollisionLog
from sumo_shell.phase_control import euler_stop_m, zone_length_m
from sumo_shell.physics import Physics, PhysicsError


# --- pure pieces ----------------------------------------------------------------------------
def test_physics__modes_are_explicit_and_always_check_junction_collisions():
    assert Physics().mode == "priority" and Physics().unsignalizes
    assert not Physics("allgreen").unsignalizes
    for mode in ("priority", "allgreen"):
        assert Physics(mode).sumo_args() == ("--collision.check-junctions", "true")
    with pytest.raises(PhysicsError, match="unknown physics 'magic'"):
        Physics("magic")


def test_collision_log__counts_distinct_pairs_by_who_and_where():
    log = CollisionLog(["J1", "cluster_a_b"])
    log.add([("v1", "v2", True, False, ":J1_3_0"), ("v2", "v1", False, True, ":J1_3_0")])  # one pair, twice
    log.add([("v3", "v4", True, True, ":cluster_a_b_12_1")])
    log.add([("v5", "v6", False, False, "edge7_0"), ("v7", "v8", False, False, ":J9_0_0")])
    s = log.summary()
    assert s["pairs"] == 4 and s["inside"] == 2 and s["outside"] == 2
    assert s["inside_rv_hv"] == 1 and s["inside_rv_rv"] == 1 and s["outside_hv_hv"] == 2
    assert log.inside_of(["J1"]) == {"total": 1, "rv_rv": 0, "rv_hv": 1, "hv_hv": 0, "after_teleport": 0}
    assert log.inside_of([]) == {"total": 0, "rv_rv": 0, "rv_hv": 0, "hv_hv": 0, "after_teleport": 0}
    assert s["after_teleport"] == 0 and s["inside_after_teleport"] == 0


def test_collision_log__marks_pairs_first_seen_just_after_a_teleport():
    log = CollisionLog(["J1"])
    log.add([("v1", "v2", True, True, ":J1_0_0", True)])  # one of them was just put back by a teleport
    log.add([("v2", "v1", True, True, ":J1_0_0", False)])  # the same pair later: still the first report's mark
    log.add([("v3", "v4", True, False, ":J1_1_0", False), ("v5", "v6", False, False, "e_0", True)])
    s = log.summary()
    assert s["pairs"] == 3 and s["after_teleport"] == 2 and s["inside_after_teleport"] == 1
    assert log.inside_of(["J1"]) == {"total": 2, "rv_rv": 1, "rv_hv": 1, "hv_hv": 0, "after_teleport": 1}


def test_hybrid_choose__takes_the_least_delay_and_lets_the_lights_win_ties():
    lit = {"a": 100.0, "b": 100.0, "c": 100.0, "d": 100.0, "e": 5.0}
    free = {"a": 300.0, "b": 20.0, "c": 50.0, "d": 100.0}  # e missing: keeps its lights
    ctrl = {"a": 200.0, "b": 50.0, "c": 20.0, "d": 100.0, "e": 1.0}
    out = choose(lit, free, ctrl)
    assert out == {"keep_lights": ["a", "d", "e"], "rv_controlled": ["c"], "uncontrolled": ["b"]}


def test_zone__covers_the_stopping_distance_at_the_limit():
    z = zone_length_m(np.array([5.0, 13.9, 27.8]), 2.5, 30.0)
    assert z[0] == 30.0  # never below the minimum
    assert z[2] == pytest.approx(27.8**2 / 5.0 + 27.8 + 5.0, rel=1e-5)  # 100 km/h: about 187 m
    assert np.all(np.diff(z) > 0)


def test_euler_stop__matches_a_step_by_step_brake():
    for v in (0.0, 3.0, 7.9, 13.1, 24.9):
        x, speed = 0.0, v
        while speed > 0:
            speed = max(speed - 4.5, 0.0)
            x += speed
        assert float(euler_stop_m(v, 4.5, 1.0)) == pytest.approx(x, abs=1e-4)


def test_euler_brake_speed__is_the_fastest_speed_that_still_halts_within_the_room():
    from sumo_shell.phase_control import euler_brake_speed

    def driven(v: float, decel: float) -> float:  # this step at v, then braking at decel (SUMO's Euler update)
        x = 0.0
        while v > 0:
            x += v
            v = max(v - decel, 0.0)
        return x

    assert euler_brake_speed(0.0, 3.5, 1.0) == 0.0
    for room in (0.3, 1.44, 3.5, 5.0, 7.64, 20.0, 120.0):
        v = euler_brake_speed(room, 3.5, 1.0)
        assert driven(v, 3.5) == pytest.approx(room, abs=1e-6)  # exactly the room ...
        assert driven(v + 0.05, 3.5) > room  # ... and no faster


# --- the command line ----------------------------------------------------------------------
@pytest.fixture(scope="module")
def allgreen_checkpoint(tmp_path_factory):
    cfg = DQNConfig(hidden=(8,))
    p = make_dqn(obs_dim(), cfg).init(jax.random.PRNGKey(0)).params
    stem = tmp_path_factory.mktemp("cp") / "allgreen"
    ckpt.save(stem, p, cfg, ObsConfig(), {"physics": "allgreen"})
    return stem


def test_coordination__bad_physics_junction_and_checkpoint_are_one_line(tmp_path, capsys, allgreen_checkpoint):
    base = ["experiment", "coordination", "--out", str(tmp_path / "o"), "--seeds", "1", "--steps", "5"]
    assert cli([*base, "--physics", "sideways"]) == 2
    err = capsys.readouterr().err.strip()
    assert "unknown --physics 'sideways'" in err and "\n" not in err
    assert cli([*base, "--methods", "hybrid", "--keep-lights", "no_such_junction"]) == 2
    err = capsys.readouterr().err.strip()
    assert "not RV-controllable junctions: no_such_junction" in err and "\n" not in err
    assert cli([*base, "--methods", "wang", "--checkpoint", str(allgreen_checkpoint)]) == 2
    err = capsys.readouterr().err.strip()
    assert "trained under --physics allgreen, not priority" in err and "\n" not in err
    assert not (tmp_path / "o").exists()  # nothing written


def test_sweep__physics_is_validated_and_recorded(tmp_path):
    from experiments.sweep.config import SweepConfigError, load_sweep

    body = '[sweep]\nname = "p"\nstore = "s.sqlite"\n[coordination]\nmethods = ["tl", "phase"]\nphysics = "{}"\n'
    good = tmp_path / "good.toml"
    good.write_text(body.format("allgreen"))
    assert load_sweep(good).coordination.physics == "allgreen"
    bad = tmp_path / "bad.toml"
    bad.write_text(body.format("wobbly"))
    with pytest.raises(SweepConfigError, match="coordination.physics must be one of priority, allgreen"):
        load_sweep(bad)


# --- link groups and the controller on real SUMO -------------------------------------------
@pytest.mark.parametrize("which", ["default", "colorado"])
def test_link_groups__cover_every_connection_with_sumo_foes_and_conflict_spans(which, request):
    from sumo_shell.default_net import default_network
    from sumo_shell.network import load_network
    from sumo_shell.unsignalize import unsignalized

    path = default_network() if which == "default" else request.getfixturevalue("colorado_net_path")
    net, layout = unsignalized(load_network(path))
    assert layout.controlled
    for j in layout.controlled:
        L = j.links
        assert L.n >= int(j.movement_mask.sum())
        assert np.array_equal(L.foe, L.foe.T) and not L.foe.diagonal().any()
        assert not (L.yields & ~L.foe).any()  # only foes yield
        s, e = L.span_from[L.foe], L.span_to[L.foe]
        assert np.all(s >= 0) and np.all(e >= s) and np.all(e <= np.repeat(L.length_m[:, None], L.n, 1)[L.foe] + 1e-3)
        moves = {int(m) for m in L.movement if m >= 0}
        assert moves == set(np.flatnonzero(j.movement_mask).tolist())
        for lane, (g, off, total) in L.internal.items():
            assert lane.startswith(":") and 0 <= g < L.n and 0 <= off <= total + 1e-6


@pytest.mark.slow
def test_phase_controller__holds_and_grants_on_the_embedded_city_without_collisions_inside():
    from experiments.coordination import CoordinationJob, run_job
    from sumo_shell.default_net import default_network

    r = run_job(CoordinationJob(str(default_network()), "evening", "phase", 0.8, 0, 300))
    c = r["controller"]
    assert c["granted"] > 0 and c["held"] > 0 and c["decisions"] >= c["granted"]
    assert r["collision_pairs"]["inside_rv_controlled"]["total"] == 0
    assert r["rv_controlled"] and r["physics"] == "priority"
    from sumo_shell import phase_control as pc

    kernels = (pc._GRANT, pc._SELECT, pc._CLEAR_EGO, pc._PRESSURE)
    traces = [k._cache_size() for k in kernels]
    again = run_job(CoordinationJob(str(default_network()), "evening", "phase", 0.8, 0, 300))
    assert again["avg_waiting_s"] == r["avg_waiting_s"] and again["controller"]["granted"] == c["granted"]
    # the second job's controller reuses the first one's traces (a sweep worker runs many jobs)
    assert [k._cache_size() for k in kernels] == traces and traces[0] > 0


def test_networks__hybrid_keeps_the_chosen_lights_and_allgreen_forces_the_rest_green():
    from experiments.coordination import CoordinationJob, _networks
    from sumo_shell.default_net import default_network
    from sumo_shell.junctions import load_junctions
    from sumo_shell.network import load_network

    base = load_network(default_network())
    cands = [j.id for j in load_junctions(base.path).controlled]
    keep = (cands[0],)
    job = CoordinationJob(str(base.path), "evening", "hybrid", 0.8, 0, 10, keep_lights=keep)
    net, layout, green = _networks(base, job, keep, tuple(cands[1:3]))
    lit = {j.id for j in load_junctions(net.path).controlled}  # signalized junctions of the network that runs
    assert keep[0] in lit and not (set(cands[1:]) & lit) and green == ()
    assert [j.id for j in layout.controlled] == cands[1:3]
    ag = CoordinationJob(str(base.path), "evening", "hybrid", 0.8, 0, 10, physics="allgreen", keep_lights=keep)
    net2, layout2, green2 = _networks(base, ag, keep, tuple(cands[1:3]))
    assert net2.path == base.path and [j.id for j in layout2.controlled] == cands[1:3]
    expected = {t for j in load_junctions(base.path).controlled if j.id != keep[0] for t in j.tl_ids}
    assert set(green2) == expected  # every candidate but the kept one loses its program, controlled or not


def test_hybrid_calibrations_due__counts_uncached_cells_once(tmp_path, monkeypatch):
    """The run says up front how many calibrations its hybrid jobs will run (they hold the progress bar)."""
    from experiments.coordination import CoordinationJob
    from experiments.hybrid import _cache_file, calibrations_due
    from sumo_shell.default_net import default_network

    monkeypatch.setenv("MTJAX_CACHE", str(tmp_path))
    net = str(default_network())
    jobs = [CoordinationJob(net, "evening", m, 0.6, s, 10) for m in ("hybrid", "hybrid_rv", "phase") for s in (0, 1)]
    jobs.append(CoordinationJob(net, "morning", "hybrid", 0.6, 0, 10))
    jobs.append(CoordinationJob(net, "night", "hybrid", 0.6, 0, 10, keep_lights=()))  # given lights: no calibration
    assert calibrations_due(jobs) == 2  # evening and morning at 0.6, whatever the method and seed
    _cache_file(jobs[0]).write_text("{}")
    assert calibrations_due(jobs) == 1


def test_phase_controller__under_allgreen_counts_on_no_yielding():
    from sumo_shell.default_net import default_network
    from sumo_shell.network import load_network
    from sumo_shell.phase_control import PhaseController
    from sumo_shell.unsignalize import unsignalized

    net, layout = unsignalized(load_network(default_network()))
    assert np.asarray(PhaseController(net, layout).links.yields).any()
    assert not np.asarray(PhaseController(net, layout, yields_by_rules=False).links.yields).any()


def _left_turn_controller(tmp_path):
    """A PhaseController on the unsignalized cross of ``cross_and_t``, and its left turn from the east's lanes."""
    from sumo_shell.network import load_network
    from sumo_shell.phase_control import PhaseController
    from sumo_shell.unsignalize import unsignalized
    from tests.helpers_sumo import cross_and_t

    net, layout = unsignalized(load_network(cross_and_t(tmp_path, "traffic_light")))
    ctrl = PhaseController(net, layout)
    c = next(j for j in layout.controlled if j.id == "C")
    first = next(m.internal_lanes[0] for m in c.movements if m.internal_lanes[0] in layout.internal_stops)  # a left turn
    return net, layout, ctrl, first


def _step(ctrl, snap, jn, grp, dist, approaching):
    from sumo_shell.actions import ActionList
    from sumo_shell.phase_control import PhaseStep

    n = snap.vid.size
    z = np.zeros(n, np.float32)
    return PhaseStep(snap, 1.0, None, None, set(range(n)), ActionList(), np.zeros(0, np.int64), np.arange(n),
                     np.asarray(jn, np.int32), np.asarray(grp, np.int32), np.asarray(dist, np.float32), snap.speed,
                     np.array([True] + [False] * (n - 1)), np.zeros(n, np.int32), z, np.ones(n, bool),
                     np.asarray(approaching, bool), snap.is_rv, np.zeros(0, np.int64), z, 0, z, np.zeros((1, 8), bool))  # fmt: skip


def _snap(lane_idx, pos, speed, is_rv):
    from sumo_shell.state import Snapshot

    n = len(pos)
    f = lambda a: np.asarray(a, np.float32)  # noqa: E731
    return Snapshot(10.0, np.arange(n, dtype=np.int32), np.where(np.asarray(lane_idx) >= 0, -1, 0).astype(np.int32), f(pos),
                    f(np.zeros(n)), f(np.zeros(n)), f(speed), f(np.zeros(n)), np.asarray(is_rv), np.asarray(lane_idx, np.int32))  # fmt: skip


def _inside_step(ctrl, net, lane: str, pos: float, speed: float, foe_lane: str | None):
    """A PhaseStep with a granted RV (vid 0) inside on ``lane`` and, on ``foe_lane``, a human driver (vid 1)."""
    k, g, off, _ = ctrl.tables.internal[lane]
    lanes = [net.internal_index[lane]] + ([net.internal_index[foe_lane]] if foe_lane else [])
    n = len(lanes)
    snap = _snap(lanes, [pos, 3.0][:n], [speed, 5.0][:n], [True, False][:n])
    return _step(ctrl, snap, [k] * n, [g] * n, [-(off + pos), -3.0][:n], [False] * n)


def test_phase_controller__granted_rv_waits_at_the_internal_stop_while_a_foe_lane_is_occupied(tmp_path):
    from sumo_shell.actions import RELEASE

    net, layout, ctrl, first = _left_turn_controller(tmp_path)
    stop_len, foes, _ = layout.internal_stops[first]
    ctrl._granted[0] = (0, 0, 0.0)
    # a human driver on one of the internal junction's foe lanes: the RV is braked to halt before the stop line
    step = _inside_step(ctrl, net, first, 1.0, 3.0, foes[0])
    ctrl._yield_inside(step.out, step)
    acts = step.out.build()
    assert acts.speed_vid.tolist() == [0]
    v = float(acts.speed[0])
    assert 0.0 <= v < 3.0 + 2.6 and v <= stop_len - 1.0 - ctrl.config.stop_margin_m + 1e-4  # one step stays before it
    assert 0 in ctrl._at_stop
    # the foe lane clear again: the speed is released
    step = _inside_step(ctrl, net, first, 1.0 + v, v, None)
    ctrl._yield_inside(step.out, step)
    acts = step.out.build()
    assert acts.speed_vid.tolist() == [0] and float(acts.speed[0]) == RELEASE and not ctrl._at_stop
    # an RV too fast to stop before the line is left alone
    step = _inside_step(ctrl, net, first, 0.5, 40.0, foes[0])
    ctrl._yield_inside(step.out, step)
    assert step.out.build().speed_vid.size == 0


def test_phase_controller__granted_rv_approaching_slows_for_a_human_driver_ready_to_enter_a_foe_lane(tmp_path):
    net, layout, ctrl, first = _left_turn_controller(tmp_path)
    k, g, _, _ = ctrl.tables.internal[first]
    foes = {net.internal_index[f] for f in layout.internal_stops[first][1]}
    h = next(q for q in range(ctrl.links.length_m.shape[1]) if set(ctrl._stops.first_lanes(k, q).tolist()) & foes)
    ctrl._granted[0] = (k, g, 0.0)
    # the RV 20 m before its line at 12 m/s; a human driver halted 2 m before a line whose first lane is a foe lane
    step = _step(ctrl, _snap([-1, -1], [100.0, 100.0], [12.0, 0.0], [True, False]), [k, k], [g, h], [20.0, 2.0], [True, True])
    ctrl._yield_inside(step.out, step)
    acts = step.out.build()
    assert acts.speed_vid.tolist() == [0] and float(acts.speed[0]) < 12.0  # on the braking curve to the internal stop
    # the human driver far away and driving: no command
    ctrl._at_stop.clear()
    step = _step(ctrl, _snap([-1, -1], [100.0, 10.0], [12.0, 12.0], [True, False]), [k, k], [g, h], [20.0, 90.0], [True, True])
    ctrl._yield_inside(step.out, step)
    assert step.out.build().speed_vid.size == 0


def test_phase_controller__rv_waiting_at_an_internal_stop_leaves_only_before_a_priority_approach_arrives(tmp_path):
    net, layout, ctrl, first = _left_turn_controller(tmp_path)
    k, g, off, _ = ctrl.tables.internal[first]
    lane = net.internal_index[first]
    segs = [int(x) for x in ctrl.tables.stop_approaches[lane] if x >= 0]
    assert segs  # the approaches the internal junction lets go first (SUMO's incLanes)
    h = next(q for q in range(ctrl.links.length_m.shape[1])
             if ctrl._foe_np[k, q, g] and (k, q) in {ctrl.tables.pair_move[p] for p in ctrl.tables.pair_move if p[0] == segs[0]})  # fmt: skip
    ctrl._granted[0] = (k, g, 0.0)
    ctrl._at_stop.add(0)

    def clear(hv_dist: float, hv_speed: float) -> bool:
        snap = _snap([lane, -1], [4.0, 50.0], [0.0, hv_speed], [True, False])
        snap = snap._replace(segment=np.array([-1, segs[0]], np.int32))
        step = _step(ctrl, snap, [k, k], [g, h], [-(off + 4.0), hv_dist], [False, True])
        return ctrl._check_waiting(step, np.array([True, False]))[0]

    assert not clear(40.0, 13.9)  # arrives in about 3 s: the halted RV could not clear before it
    assert clear(400.0, 13.9)  # about 29 s away: it can go
