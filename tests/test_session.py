"""The libsumo session against per-vehicle libsumo getters (real SUMO, short runs)."""

from __future__ import annotations

import numpy as np
import pytest

from sumo_shell.actions import ActionList
from sumo_shell.default_net import default_network
from sumo_shell.loop import run_loop
from sumo_shell.network import load_network
from sumo_shell.scenarios import build_scenario, scenario_config
from sumo_shell.session import SessionConfig, SumoSession


@pytest.fixture(scope="module")
def city_scenario(tmp_path_factory):
    net = load_network(default_network())
    built = build_scenario(net, scenario_config("evening", seed=0), tmp_path_factory.mktemp("scen"))
    return net, built


@pytest.mark.parametrize("reader", ["reckoned", "getters", "subscriptions"])
def test_session__snapshot_equals_getters(city_scenario, reader):
    net, built = city_scenario
    cfg = SessionConfig(sumocfg=built.sumocfg, reader=reader, lane_positions=True)
    with SumoSession(cfg, net) as s:
        import libsumo

        assert (s.state._track is not None) == (reader == "reckoned")
        veh = libsumo.vehicle
        checked = 0
        for step in range(1, 121):
            s.step()
            snap = s.snapshot()
            if step % 40:
                continue
            ids = veh.getIDList()
            assert len(ids) == len(snap.vid) > 0
            for k, v in enumerate(ids):
                assert s.sumo_id(int(snap.vid[k])) == v
                road = veh.getRoadID(v)
                assert snap.segment[k] == (net.index[road] if road in net.index else -1)
                x, y = veh.getPosition(v)
                assert snap.x[k] == pytest.approx(x, abs=1e-2) and snap.y[k] == pytest.approx(y, abs=1e-2)
                assert snap.speed[k] == pytest.approx(veh.getSpeed(v), abs=1e-4)
                assert snap.lane_pos[k] == pytest.approx(veh.getLanePosition(v), abs=1e-3)
                assert snap.is_rv[k] == (veh.getTypeID(v) == "rv")
                lane = veh.getLaneID(v)
                assert snap.speed_factor[k] == pytest.approx(veh.getSpeedFactor(v), rel=1e-6)
                assert snap.internal_lane[k] == (net.internal_index[lane] if road not in net.index else -1)
                # our waiting counter never memory-expires, SUMO's does after 100 s
                assert snap.waiting[k] >= veh.getAccumulatedWaitingTime(v) - 1e-6
                checked += 1
    assert checked > 100
    assert np.unique(snap.speed_factor).size > 10  # drawn per driver, not one per type


def _read_directly(veh, net, ids, lane_positions: bool):
    """Every snapshot column straight from libsumo's getters (road, not lane: the getters reader's way)."""
    road = [veh.getRoadID(v) for v in ids]
    seg = np.array([net.index.get(r, -1) for r in road], np.int32)
    out = {
        "segment": seg,
        "speed": np.array([veh.getSpeed(v) for v in ids], np.float32),
        "xy": np.array([veh.getPosition(v) for v in ids], np.float32).reshape(-1, 2),
    }
    if lane_positions:
        out["lane_pos"] = np.array([veh.getLanePosition(v) for v in ids], np.float32)
        out["internal"] = np.array([net.internal_index.get(veh.getLaneID(v), -1) if seg[k] < 0 else -1
                                    for k, v in enumerate(ids)], np.int32)
    return out


@pytest.mark.parametrize("lane_positions", [True, False])
def test_session__reckoned_reader_is_bit_equal_every_step(tmp_path, colorado_network, lane_positions):
    """The reckoned reader carries lane positions forward as ``pos + speed * step`` and reads a lane only where
    a vehicle may have left it: every column, every step, bit-equal to the getters on Colorado Springs'
    unsignalized evening (vehicles changing lanes and edges, jams, teleports)."""
    from sumo_shell.physics import Physics
    from sumo_shell.unsignalize import unsignalized

    net = unsignalized(colorado_network)[0]
    built = build_scenario(net, scenario_config("evening", spawn_rv_rate=0.55, seed=0), tmp_path, end_s=401)
    cfg = SessionConfig(sumocfg=built.sumocfg, lane_positions=lane_positions, extra_args=Physics("priority").sumo_args())
    import libsumo

    checked = 0
    with SumoSession(cfg, net) as s:
        assert s.state._track is not None  # Euler update, no opposite lanes: the reckoned reader runs
        for _ in range(400):
            s.step()
            snap = s.snapshot()
            ids = libsumo.vehicle.getIDList()
            want = _read_directly(libsumo.vehicle, net, ids, lane_positions)
            np.testing.assert_array_equal(snap.segment, want["segment"])
            np.testing.assert_array_equal(snap.speed, want["speed"])
            np.testing.assert_array_equal(np.stack([snap.x, snap.y], 1), want["xy"])
            if lane_positions:
                np.testing.assert_array_equal(snap.lane_pos, want["lane_pos"])
                np.testing.assert_array_equal(snap.internal_lane, want["internal"])
            else:
                assert np.isnan(snap.lane_pos).all() and (snap.internal_lane == -1).all()
            checked += len(ids)
        # what it saves: lanes read for a minority of the vehicle-steps (about 12-15 % on this run)
        assert checked > 50_000
        track = s.state._track
        assert track.vehicle_steps == checked and 0 < track.rereads < 0.3 * checked


def test_session__reckoned_reader_after_steps_without_a_snapshot(city_scenario):
    """Steps taken without a snapshot (a warm-up, a user's loop) make the next one read every lane again."""
    net, built = city_scenario
    with SumoSession(SessionConfig(sumocfg=built.sumocfg, lane_positions=True), net) as s:
        import libsumo

        assert s.state._track is not None
        for step in range(1, 161):
            s.step()
            if step % 3 == 0 or step > 150:  # gaps of two steps, then every step
                snap = s.snapshot()
                ids = libsumo.vehicle.getIDList()
                want = _read_directly(libsumo.vehicle, net, ids, True)
                np.testing.assert_array_equal(snap.segment, want["segment"])
                np.testing.assert_array_equal(snap.lane_pos, want["lane_pos"])


@pytest.mark.parametrize("option", [("--step-method.ballistic", "true"), ("--default.action-step-length", "2")])
def test_session__reckoned_reader_falls_back_where_positions_do_not_follow_speeds(city_scenario, option):
    """Under the ballistic update, or with a longer action step, positions do not follow ``pos + speed * step``:
    every lane is read."""
    net, built = city_scenario
    cfg = SessionConfig(sumocfg=built.sumocfg, lane_positions=True, extra_args=option)
    with SumoSession(cfg, net) as s:
        import libsumo

        assert s.state._track is None
        for _ in range(60):
            s.step()
        snap = s.snapshot()
        want = _read_directly(libsumo.vehicle, net, libsumo.vehicle.getIDList(), True)
        np.testing.assert_array_equal(snap.segment, want["segment"])
        np.testing.assert_array_equal(snap.lane_pos, want["lane_pos"])


@pytest.mark.parametrize("slow_every", [0, 3])
def test_session__reckoned_reader_halts_and_long_action_steps(tmp_path, city_scenario, slow_every):
    """Bit-equal where positions jump without speed: vehicles whose speed mode is switched back to safe braking
    a few metres before a red light (SUMO puts one that cannot stop at its lane's end, speed 0). With a vehicle
    type whose action step is 2 s (every third vehicle), no position follows its speed exactly, not even those of
    the other vehicles: every lane is read."""
    net, built = city_scenario
    import libsumo

    routes = tmp_path / "r.rou.xml"
    edges = sorted(net.index)
    trips = "".join(f'<trip id="v{k}" type="{"slow" if slow_every and k % slow_every == 0 else "car"}" '
                    f'depart="{k * 0.8:.1f}" from="{edges[(7 * k) % len(edges)]}" to="{edges[(13 * k + 5) % len(edges)]}" '
                    'departPos="random" departLane="best" departSpeed="max"/>' for k in range(300))
    slow = '<vType id="slow" vClass="passenger" actionStepLength="2"/>' if slow_every else ""
    routes.write_text(f'<routes><vType id="car" vClass="passenger"/>{slow}{trips}</routes>')
    cfg = SessionConfig(net=net.path, routes=routes, lane_positions=True)
    revoked = 0
    with SumoSession(cfg, net) as s:
        veh = libsumo.vehicle
        for _ in range(300):
            s.step()
            for v in libsumo.simulation.getDepartedIDList():
                veh.setSpeedMode(v, 7)  # ignore the lights (a granted Go), until revoked below
            for v in veh.getIDList():
                tls = veh.getNextTLS(v) if veh.getSpeedMode(v) == 7 else ()
                if tls and tls[0][3] in "rR" and tls[0][2] < 4.0 and veh.getSpeed(v) > 5.0:
                    veh.setSpeedMode(v, 31)
                    revoked += 1
            snap = s.snapshot()
            want = _read_directly(veh, net, veh.getIDList(), True)
            np.testing.assert_array_equal(snap.segment, want["segment"])
            np.testing.assert_array_equal(snap.lane_pos, want["lane_pos"])
            np.testing.assert_array_equal(snap.internal_lane, want["internal"])
        assert (s.state._track is None) == bool(slow_every)
    assert revoked > 10


def test_session__vid_is_stable_and_waiting_accumulates(city_scenario):
    net, built = city_scenario
    with SumoSession(SessionConfig(sumocfg=built.sumocfg), net) as s:
        last = {}
        for _ in range(150):
            s.step()
            snap = s.snapshot()
            for vid, w, sp in zip(snap.vid.tolist(), snap.waiting.tolist(), snap.speed.tolist()):
                if vid in last:
                    assert w >= last[vid]
                last[vid] = w
        assert len(snap.x) == len(snap.vid) and np.isnan(snap.lane_pos).all()


def test_session__one_simulation_per_process(city_scenario):
    net, built = city_scenario
    with SumoSession(SessionConfig(sumocfg=built.sumocfg), net):
        with pytest.raises(RuntimeError, match="one per process"):
            SumoSession(SessionConfig(sumocfg=built.sumocfg), net).start()


def _reroute(vid, route):
    out = ActionList()
    out.route(vid, route)
    return out.build()


def test_session__apply_counts_failed_routes_and_the_book_rereads_only_changed_ones(city_scenario):
    net, built = city_scenario
    with SumoSession(SessionConfig(sumocfg=built.sumocfg), net) as s:
        for _ in range(30):
            s.step()
        snap = s.snapshot()
        on_road = np.flatnonzero(snap.segment >= 0)
        k = int(on_road[0])
        vid = int(snap.vid[k])
        book = s.state.routes
        idx, route = book.route(vid)
        reads = book.reads
        assert book.route(vid) == (idx, route) and book.reads == reads  # unchanged: not read again
        keep = route[idx:]
        assert s.apply(_reroute(vid, keep)) == (1, 0)
        assert book.versions(np.array([vid]))[0] == 1
        import libsumo

        name = s.sumo_id(vid)
        fresh = (libsumo.vehicle.getRouteIndex(name), [net.index[e] for e in libsumo.vehicle.getRoute(name)])
        assert book.route(vid) == fresh and book.reads == reads + 1  # changed: read once more
        assert fresh[1][fresh[0]:] == keep
        # a route that does not start at the vehicle's segment is rejected by SUMO
        far = [i for i in range(net.n_segments) if i not in route][:1]
        assert s.apply(_reroute(vid, far)) == (0, 1)
        assert book.versions(np.array([vid]))[0] == 1 and s.applied == (1, 1)


def test_session__apply_refuses_malformed_actions_before_acting(city_scenario):
    net, built = city_scenario
    with SumoSession(SessionConfig(sumocfg=built.sumocfg), net) as s:
        for _ in range(20):
            s.step()
        snap = s.snapshot()
        vid = int(snap.vid[0])
        bad = ActionList()
        bad.speed([vid], [float("nan")])
        with pytest.raises(ValueError, match="finite"):
            s.apply(bad.build())
        unknown = ActionList()
        unknown.speed([s.state.n_vehicles + 5], [1.0])
        with pytest.raises(ValueError, match="not a known vehicle"):
            s.apply(unknown.build())
        with pytest.raises(ValueError, match="segment index"):
            s.apply(_reroute(vid, [net.n_segments]))


def test_session__loop_metrics_are_consistent(city_scenario):
    net, built = city_scenario
    with SumoSession(SessionConfig(sumocfg=built.sumocfg), net) as s:
        res = run_loop(s, 200)
    m = res.metrics
    assert m["steps"] == 200 and m["vehicles"] == m["departed"] > 0
    assert 0 <= m["arrived"] <= m["departed"] and m["avg_waiting_s"] >= 0
    assert 0.3 < m["rv_share"] < 0.8


def test_sumo_versions__libsumo_and_the_tools_are_one_release():
    from sumo_shell.tools import sumo_versions

    v = sumo_versions()
    assert v.libsumo != "unknown" and v.tools != "unknown"
    assert v.match, f"libsumo {v.libsumo} but the SUMO tools {v.tools}: pyproject.toml pins one release for both"


def test_sumo_versions__a_mixed_install_is_named_once_on_stderr(monkeypatch, capsys):
    import sumo_shell.tools as tools

    monkeypatch.setattr(tools, "sumo_versions", lambda: tools.SumoVersions("1.28.0", "1.29.0"))
    assert not tools.note_mixed_sumo.__wrapped__().match
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "libsumo is SUMO 1.28.0 but the SUMO tools are 1.29.0" in err
    monkeypatch.setattr(tools, "sumo_versions", lambda: tools.SumoVersions("1.28.0", "1.28.0"))
    tools.note_mixed_sumo.__wrapped__()
    assert capsys.readouterr().err == ""


def test_session__records_teleport_ends_and_marks_collisions_after_them(city_scenario):
    """With a short jam teleport (10 s) SUMO teleports stuck vehicles; the session records when each teleport ended,
    and a collision counts as ``after_teleport`` exactly when one of its two vehicles ended one within the window."""
    import libsumo

    from sumo_shell.state import TELEPORT_WINDOW_S

    net, built = city_scenario
    started: dict[str, float] = {}
    ended: dict[str, float] = {}
    with SumoSession(SessionConfig(sumocfg=built.sumocfg, time_to_teleport_s=10.0,
                                   extra_args=("--collision.check-junctions", "true")), net) as s:  # fmt: skip
        for _ in range(400):
            s.step()
            now = libsumo.simulation.getTime()
            for v in libsumo.simulation.getStartingTeleportIDList():
                started.setdefault(v, now)
            for v in libsumo.simulation.getEndingTeleportIDList():
                ended[v] = now
            for c in s.state.collisions():
                recent = any(now - ended.get(v, -1e9) <= TELEPORT_WINDOW_S for v in (c.collider, c.victim))
                assert c.after_teleport == recent
        assert ended, "no teleport ended: the test needs a jam"
        assert ended.keys() <= started.keys() and all(started[v] <= t for v, t in ended.items())
        assert {v: t for v, t in s.state._teleport_end.items() if v in ended} == ended
