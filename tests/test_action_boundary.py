"""The action boundary: controllers return Actions, only the session acts, one step loop; controllers replayed without SUMO."""

from __future__ import annotations

import ast
import inspect
from pathlib import Path

import numpy as np
import pytest

import sumo_shell
from sumo_shell.actions import RELEASE, SPEED_MODE_RIGHT_OF_WAY, ActionList, Actions, check_actions
from sumo_shell.network import load_network
from sumo_shell.replay import Recorded, ReplayDiverged, ReplayState, replay
from sumo_shell.state import Snapshot
from tests.helpers_sumo import cross_and_t

SHELL = Path(sumo_shell.__file__).parent
ROOT = SHELL.parent


def _libsumo_actors() -> set[str]:
    """Names of every libsumo function that is not a read (``get*``) in any domain."""
    import libsumo

    names = set()
    for domain in ("vehicle", "vehicletype", "simulation", "trafficlight", "lane", "edge", "route", "person", "junction",
                   "poi", "polygon", "inductionloop", "lanearea", "calibrator", "routeprobe", "variablespeedsign"):  # fmt: skip
        mod = getattr(libsumo, domain, None)
        for name in dir(mod) if mod is not None else ():
            if not name.startswith(("get", "_")) and callable(getattr(mod, name)) and name[0].islower():
                names.add(name)
    return names


def _calls(path: Path) -> list[tuple[str, str, int]]:
    """``(receiver source, attribute, line)`` of every method call in a module."""
    tree = ast.parse(path.read_text())
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute):
            out.append((ast.unparse(node.func.value), node.func.attr, node.lineno))
    return out


def test_boundary__no_shell_module_but_the_session_calls_a_libsumo_setter():
    actors = _libsumo_actors()
    assert {"setSpeed", "setRoute", "setSpeedMode", "setType", "setRedYellowGreenState"} <= actors
    # python idioms that share a libsumo name; their receivers below are never libsumo objects
    python = {"add", "remove", "copy", "clear", "update", "pop", "close", "step", "load", "start", "subscribe"}
    found = []
    for path in sorted(SHELL.glob("*.py")):
        if path.name == "session.py":
            continue
        for recv, attr, line in _calls(path):
            if attr in actors and not (attr in python and "libsumo" not in recv and "_sumo" not in recv):
                found.append(f"{path.name}:{line} {recv}.{attr}")
            if attr == "subscribe" and path.name != "state.py":
                found.append(f"{path.name}:{line} {recv}.{attr}")
    assert found == []


def test_boundary__controllers_never_reach_libsumo_or_the_session():
    for path in sorted(SHELL.glob("*.py")):
        if path.name in ("session.py", "state.py", "tools.py"):
            continue
        text = path.read_text()
        assert "session.traci" not in text and ".traci" not in text, path.name
        assert "import libsumo" not in text, path.name
    from sumo_shell.collect import SeriesRecorder
    from sumo_shell.framework import FrameworkController
    from sumo_shell.junction_delay import JunctionDelay
    from sumo_shell.loop import ShortestRouteBaseline
    from sumo_shell.phase_control import PhaseController
    from sumo_shell.queue_heads import QueueHeads
    from sumo_shell.stopgo import StopGoController

    for cls in (SeriesRecorder, FrameworkController, JunctionDelay, ShortestRouteBaseline, PhaseController, QueueHeads, StopGoController):
        params = list(inspect.signature(cls.on_step).parameters)
        assert params == ["self", "snapshot" if cls is ShortestRouteBaseline else params[1], "state"], cls
        assert inspect.signature(cls.on_step).return_annotation in ("Actions", Actions), cls


def test_boundary__one_step_loop():
    """Only ``StepLoop.step`` advances a simulation (``session.step()``) in the shell and the experiments."""
    found = []
    for path in [*SHELL.glob("*.py"), *(ROOT / "experiments").glob("*.py")]:
        for recv, attr, line in _calls(path):
            if attr == "step" and ("session" in recv or recv in ("s", "sim")):
                found.append(f"{path.relative_to(ROOT)}:{line} {recv}.step()")
    assert sorted(found) == ["sumo_shell/loop.py:%d self.session.step()" % _line_of(SHELL / "loop.py", "self.session.step()"),
                             "sumo_shell/session.py:%d sim.step()" % _line_of(SHELL / "session.py", "sim.step()")]  # fmt: skip


def _line_of(path: Path, text: str) -> int:
    return next(k for k, line in enumerate(path.read_text().splitlines(), 1) if text in line)


def test_actions__builder_keeps_order_and_check_names_the_bad_field():
    out = ActionList()
    out.route(3, [1, 2, 5])
    out.mode([3, 4], SPEED_MODE_RIGHT_OF_WAY)
    out.speed([4], RELEASE)
    out.speed([3], [2.5])
    a = out.build()
    assert [(v, s.tolist()) for v, s in a.routes()] == [(3, [1, 2, 5])]
    assert a.speed_vid.tolist() == [4, 3] and a.speed.tolist() == [-1.0, 2.5] and a.mode.tolist() == [7, 7]
    check_actions(a, n_segments=6, n_vehicles=5)
    with pytest.raises(ValueError, match="route_segments"):
        check_actions(a, n_segments=5, n_vehicles=5)
    with pytest.raises(ValueError, match="not a known vehicle"):
        check_actions(a, n_segments=6, n_vehicles=4)
    with pytest.raises(ValueError, match="speed must be finite"):
        check_actions(a._replace(speed=np.array([-3.0, 1.0])), n_segments=6, n_vehicles=5)
    with pytest.raises(ValueError, match="speed has 1 entries"):
        check_actions(a._replace(speed=np.array([1.0])), n_segments=6, n_vehicles=5)
    assert ActionList().build().empty


# -- controllers without SUMO ---------------------------------------------------


@pytest.fixture(scope="module")
def cross(tmp_path_factory):
    from sumo_shell.unsignalize import unsignalized

    folder = tmp_path_factory.mktemp("boundary")
    net = load_network(cross_and_t(folder, "traffic_light"))
    unet, layout = unsignalized(net, cache=folder)
    return unet, layout, folder


class _FixedRoutes:
    def __init__(self, routes: dict[int, list[int]]) -> None:
        self._routes = routes

    def versions(self, vids):
        return np.zeros(len(vids), np.int32)

    def route(self, vid):
        return 0, self._routes[vid]


class _FixedState:
    """A StateView over hand-written routes: no leaders, no collisions."""

    step_length_s = 1.0

    def __init__(self, routes: dict[int, list[int]]) -> None:
        self.routes = _FixedRoutes(routes)

    def leaders(self, vids, dist_m):
        return np.full(len(vids), np.inf)

    def collisions(self):
        return []


def _approaching(unet, entries: list[tuple[str, str, float]], *, speed=8.0) -> tuple[Snapshot, dict]:
    """RVs on ``from`` edges, ``metres`` before the line, routed on to ``to``."""
    n = len(entries)
    seg = np.array([unet.index[a] for a, _, _ in entries], np.int32)
    length = np.asarray(unet.graph.length)[seg]
    pos = (length - np.array([m for _, _, m in entries])).astype(np.float32)
    snap = Snapshot(10.0, np.arange(n, dtype=np.int32), seg, pos, np.zeros(n, np.float32), np.zeros(n, np.float32),
                    np.full(n, speed, np.float32), np.zeros(n, np.float32), np.ones(n, bool), np.full(n, -1, np.int32))  # fmt: skip
    routes = {k: [unet.index[a], unet.index[b]] for k, (a, b, _) in enumerate(entries)}
    return snap, routes


def test_phase_controller__decides_from_arrays_alone(cross):
    from sumo_shell.phase_control import PhaseController

    unet, layout, _ = cross
    # one RV from the west going straight: nothing conflicts, it is granted (speed mode 7, released)
    ctrl = PhaseController(unet, layout)
    snap, routes = _approaching(unet, [("W2C", "C2E", 20.0)])
    a = ctrl.on_step(snap, _FixedState(routes))
    assert a.mode.tolist() == [SPEED_MODE_RIGHT_OF_WAY] and a.mode_vid.tolist() == [0]
    assert a.speed_vid.tolist() == [0] and a.speed.tolist() == [RELEASE]
    # two RVs on crossing movements, both 20 m out: one granted, the other held with a braking command
    ctrl = PhaseController(unet, layout)
    snap, routes = _approaching(unet, [("W2C", "C2E", 20.0), ("N2C", "C2S", 20.0)])
    a = ctrl.on_step(snap, _FixedState(routes))
    granted = set(a.mode_vid[a.mode == SPEED_MODE_RIGHT_OF_WAY].tolist())
    assert len(granted) == 1
    (held,) = {0, 1} - granted
    k = a.speed_vid.tolist().index(held)
    assert a.speed[k] != RELEASE and 0.0 <= a.speed[k] <= np.sqrt(2 * 2.5 * (20.0 - 1.0)) + 1e-6  # on the braking curve to the line


def test_phase_controller__bounds_each_driver_by_its_own_top_speed(cross):
    """A human driver 100 / 120 m out on the crossing road at 13 m/s: whether the RV 15 m out gets its Go depends on
    the driver's top speed (speed factor x limit), not on one 1.25x cap for all."""
    from sumo_shell.phase_control import PhaseControlConfig, PhaseController

    unet, layout, _ = cross

    def granted(dist_hv: float, factor: float | None, bound: str = "vehicle") -> bool:
        ctrl = PhaseController(unet, layout, config=PhaseControlConfig(speed_bound=bound))
        seg = np.array([unet.index["W2C"], unet.index["N2C"]], np.int32)
        pos = (np.asarray(unet.graph.length)[seg] - np.array([15.0, dist_hv])).astype(np.float32)
        snap = Snapshot(10.0, np.arange(2, dtype=np.int32), seg, pos, np.zeros(2, np.float32), np.zeros(2, np.float32),
                        np.array([8.0, 13.0], np.float32), np.zeros(2, np.float32), np.array([True, False]),
                        np.full(2, -1, np.int32), None if factor is None else np.array([1.0, factor], np.float32))
        routes = {0: [unet.index["W2C"], unet.index["C2E"]], 1: [unet.index["N2C"], unet.index["C2S"]]}
        a = ctrl.on_step(snap, _FixedState(routes))
        return 0 in a.mode_vid[a.mode == SPEED_MODE_RIGHT_OF_WAY].tolist()

    assert not granted(100.0, None) and granted(100.0, 0.8) and granted(100.0, 1.0)  # the cap refuses: too pessimistic
    assert granted(120.0, None) and not granted(120.0, 1.6)  # the cap grants, but a 1.6x driver could still clash
    assert not granted(100.0, 0.8, "cap") and granted(120.0, 1.6, "cap")  # the old bound, kept as an option
    with pytest.raises(ValueError, match="unknown speed_bound 'fast'"):
        PhaseControlConfig(speed_bound="fast")
    # a driver still upstream is bounded by the fastest limit between it and its approach, if that is faster
    from sumo_shell.junction_state import Approaches

    ctrl = PhaseController(unet, layout)
    jn, grp = np.zeros(2, np.int32), np.zeros(2, np.int32)
    base = float(ctrl.limit[0, 0])
    appr = Approaches(jn, grp, np.array([50.0, 80.0], np.float32), np.zeros(2, np.float32),
                      np.array([base, base + 10.0], np.float32))
    snap = Snapshot(0.0, np.arange(2, dtype=np.int32), np.zeros(2, np.int32), np.zeros(2, np.float32),
                    np.zeros(2, np.float32), np.zeros(2, np.float32), np.zeros(2, np.float32), np.zeros(2, np.float32),
                    np.zeros(2, bool), np.full(2, -1, np.int32), np.array([1.0, 1.2], np.float32))
    top = ctrl._top_speed(snap, appr, np.arange(2), np.arange(2), jn, grp)
    np.testing.assert_allclose(top, [max(base, 5.0), (base + 10.0) * 1.2], rtol=1e-6)


def test_replay__the_same_controller_gives_the_same_actions_without_sumo(cross):
    from sumo_shell.loop import run_loop
    from sumo_shell.phase_control import PhaseController
    from sumo_shell.scenarios import build_scenario, scenario_config
    from sumo_shell.session import SessionConfig, SumoSession

    unet, layout, folder = cross
    built = build_scenario(unet, scenario_config("evening", spawn_rv_rate=0.7, seed=4), folder / "scen", end_s=260)
    rec = Recorded(PhaseController(unet, layout))
    with SumoSession(SessionConfig(sumocfg=built.sumocfg, seed=4, lane_positions=True), unet) as s:
        run_loop(s, 250, rec, stop_when_empty=False)
    assert sum(st.actions.speed_vid.size for st in rec.steps) > 50  # the run acted
    again = replay(PhaseController(unet, layout), rec.steps)
    for k, (st, a) in enumerate(zip(rec.steps, again)):
        for name in Actions._fields:
            assert np.array_equal(getattr(st.actions, name), getattr(a, name)), (k, name)
    # a controller that asks other questions is told where it diverged
    step = next(st for st in rec.steps if st.calls)
    with pytest.raises(ReplayDiverged, match="step 7"):
        ReplayState(step, 1.0, index=7).leaders(np.array([999]), np.array([1.0]))


def test_session_apply__sends_a_speed_command_only_when_it_changes(cross, monkeypatch):
    from sumo_shell.scenarios import build_scenario, scenario_config
    from sumo_shell.session import SessionConfig, SumoSession

    unet, _, folder = cross
    built = build_scenario(unet, scenario_config("evening", spawn_rv_rate=0.7, seed=5), folder / "scen_speed", end_s=120)
    with SumoSession(SessionConfig(sumocfg=built.sumocfg, seed=5), unet) as s:
        snap = s.snapshot()
        while snap.vid.size < 2:
            s.step()
            snap = s.snapshot()
        a, b = (int(v) for v in snap.vid[:2])
        sent = []
        real = s._api.vehicle.setSpeed
        monkeypatch.setattr(s._api.vehicle, "setSpeed", lambda name, v: (sent.append((name, v)), real(name, v)))

        def apply(vids, speeds):
            sent.clear()
            s.apply(Actions(*(np.zeros(0, np.int32), np.zeros(1, np.int64), np.zeros(0, np.int32)),
                            np.asarray(vids, np.int32), np.asarray(speeds, np.float64),
                            np.zeros(0, np.int32), np.zeros(0, np.int32)))
            return list(sent)

        name_a, name_b = s.sumo_id(a), s.sumo_id(b)
        assert apply([a, b], [0.0, 2.0]) == [(name_a, 0.0), (name_b, 2.0)]
        assert apply([a, b], [0.0, 2.0]) == []  # both already hold these: nothing sent
        assert apply([a, b], [0.0, 3.0]) == [(name_b, 3.0)]
        assert apply([a, a], [5.0, 0.0]) == [(name_a, 5.0), (name_a, 0.0)]  # several in one step: all, in order
        assert apply([a], [0.0]) == []  # its last command was 0
        assert apply([a], [RELEASE]) == [(name_a, RELEASE)]
        for _ in range(5):
            s.step()
        snap = s.snapshot()
        speed = dict(zip(snap.vid.tolist(), snap.speed.tolist()))
        assert b not in speed or speed[b] <= 3.0 + 1e-6  # the skipped repeats did not lift the command
    with s:  # started again: a new simulation, whose vehicles hold no command yet
        snap = s.snapshot()
        while snap.vid.size < 2:
            s.step()
            snap = s.snapshot()
        assert [int(v) for v in snap.vid[:2]] == [a, b]  # the same indices as before, held RELEASE and 3.0 there
        assert apply([a, b], [RELEASE, 3.0]) == [(s.sumo_id(a), RELEASE), (s.sumo_id(b), 3.0)]


def test_phase_controller__a_go_revoked_at_the_line_is_held_even_from_an_internal_stop(cross):
    """A granted RV creeping at its line whose reservation now clashes loses its Go and is held at 0 m/s; if the
    controller slowed it for an internal stop the step before, that stop's release must not cancel the hold (up
    to controller version 12 the release was sent after the hold, so SUMO drove it by its own rules)."""
    from sumo_shell.phase_control import PhaseController

    unet, layout, _ = cross
    routes = {0: [unet.index["W2C"], unet.index["C2E"]], 1: [unet.index["N2C"], unet.index["C2S"]]}

    def snap(t: float, rv_dist_m: float, hv_dist_m: float | None) -> Snapshot:
        n = 1 if hv_dist_m is None else 2
        seg = np.array([unet.index["W2C"], unet.index["N2C"]][:n], np.int32)
        pos = (np.asarray(unet.graph.length)[seg] - np.array([rv_dist_m, hv_dist_m or 0.0])[:n]).astype(np.float32)
        return Snapshot(t, np.arange(n, dtype=np.int32), seg, pos, np.zeros(n, np.float32), np.zeros(n, np.float32),
                        np.array([2.0, 13.0][:n], np.float32), np.zeros(n, np.float32), np.array([True, False][:n]),
                        np.full(n, -1, np.int32), np.ones(n, np.float32))  # fmt: skip

    for slowed_before in (False, True):
        ctrl = PhaseController(unet, layout)
        ctrl.on_step(snap(10.0, 3.0, None), _FixedState(routes))  # nobody near: granted
        assert ctrl.is_granted(0)
        if slowed_before:
            ctrl._at_stop = {0}  # as if it had been slowed for an internal stop last step
        out = ctrl.on_step(snap(11.0, 0.3, 12.0), _FixedState(routes))  # a crossing driver arrives
        assert not ctrl.is_granted(0) and ctrl.counts["revoked"] == 1
        assert list(zip(out.speed_vid.tolist(), out.speed.tolist())) == [(0, 0.0)]  # held, and nothing after it


@pytest.mark.parametrize("rv_dist_m, rv_speed", [(0.0, 0.0), (0.3, 3.0), (0.45, 1.2)])
def test_phase_controller__holds_an_rv_right_at_its_line_that_it_refuses(cross, rv_dist_m, rv_speed):
    """An RV at its line (closer than the stop slack) is held while a crossing driver is near, halted (SUMO's own
    yielding stopped it there, on a 0.2 m approach edge of a joined cluster on Colorado Springs) or creeping slower
    than one step's braking. Up to controller version 10 the halted one, up to 11 the creeping one, counted as unable
    to stop, got no command, and SUMO's right-of-way could let it in."""
    from sumo_shell.phase_control import PhaseController

    unet, layout, _ = cross

    def act(hv_dist_m: float | None):
        ctrl = PhaseController(unet, layout)
        n = 1 if hv_dist_m is None else 2
        seg = np.array([unet.index["W2C"], unet.index["N2C"]][:n], np.int32)
        pos = (np.asarray(unet.graph.length)[seg] - np.array([rv_dist_m, hv_dist_m or 0.0])[:n]).astype(np.float32)
        snap = Snapshot(10.0, np.arange(n, dtype=np.int32), seg, pos, np.zeros(n, np.float32), np.zeros(n, np.float32),
                        np.array([rv_speed, 13.0][:n], np.float32), np.zeros(n, np.float32), np.array([True, False][:n]),
                        np.full(n, -1, np.int32), np.ones(n, np.float32))  # fmt: skip
        routes = {0: [unet.index["W2C"], unet.index["C2E"]], 1: [unet.index["N2C"], unet.index["C2S"]]}
        return ctrl.on_step(snap, _FixedState(routes))

    near = act(12.0)  # the driver is at the junction within a second
    assert 0 not in near.mode_vid[near.mode == SPEED_MODE_RIGHT_OF_WAY].tolist()
    assert near.speed_vid.tolist() == [0] and near.speed.tolist() == [0.0]  # held where it stands
    far = act(None)  # nobody near: the same RV is a candidate and gets its Go
    assert 0 in far.mode_vid[far.mode == SPEED_MODE_RIGHT_OF_WAY].tolist()
