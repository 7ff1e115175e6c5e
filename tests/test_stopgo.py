"""Stop/Go control on real SUMO runs of a small cross + T network (netconvert-built)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mtjax.intersection.dqn import DQNConfig, make_dqn
from mtjax.intersection.obs import obs_dim
from sumo_shell.junction_state import RouteLookahead, inner_vehicles, junction_tables
from sumo_shell.network import load_network
from sumo_shell.scenarios import build_scenario, scenario_config
from sumo_shell.session import SessionConfig, SumoSession
from sumo_shell.stopgo import StopGoController
from sumo_shell.unsignalize import unsignalized
from tests.helpers_sumo import cross_and_t

CFG = DQNConfig(hidden=(8,))


@pytest.fixture(scope="module")
def cross(tmp_path_factory):
    folder = tmp_path_factory.mktemp("stopgo")
    net = load_network(cross_and_t(folder, "traffic_light"))
    unet, layout = unsignalized(net, cache=folder)
    built = build_scenario(unet, scenario_config("evening", spawn_rv_rate=0.7, seed=3), folder / "scen", end_s=400)
    return net, unet, layout, built


def _fixed_policy(action: int):
    """Parameters whose greedy action is always ``action`` (0 Stop, 1 Go)."""
    net = make_dqn(obs_dim(), CFG)
    p = net.init(jax.random.PRNGKey(0)).params
    last = sorted(p["params"])[-1]
    p["params"][last]["kernel"] = jnp.zeros_like(p["params"][last]["kernel"])
    p["params"][last]["bias"] = jnp.array([1.0, 0.0] if action == 0 else [0.0, 1.0])
    return p, net.network


def test_unsignalize__priority_junctions_same_ids(cross):
    net, unet, layout, _ = cross
    text = unet.path.read_text()
    assert "<tlLogic" not in text and 'type="traffic_light"' not in text
    assert unet.segment_ids == net.segment_ids
    assert sorted(j.id for j in layout.controlled) == ["C", "T"]
    assert all(j.type == "priority" for j in layout.controlled)
    assert unsignalized(net, cache=unet.path.parent.parent)[0].path == unet.path  # cached


def test_lookahead__distance_along_route_matches_sumo(cross):
    _, unet, layout, built = cross
    tables = junction_tables(layout, unet)
    look = RouteLookahead(tables, unet, reach_m=400.0)
    checked = multi_segment = 0
    entry = {(a, b): layout.controlled[j].id for (a, b), (j, _) in tables.pair_move.items()}
    with SumoSession(SessionConfig(sumocfg=built.sumocfg, seed=3, lane_positions=True), unet) as s:
        import libsumo

        veh = libsumo.vehicle
        for _ in range(150):
            s.step()
            snap = s.snapshot()
            appr = look.update(s.state, snap)
            for k in np.flatnonzero(appr.junction >= 0)[:20].tolist():
                name = s.sumo_id(int(snap.vid[k]))
                route, idx = veh.getRoute(name), veh.getRouteIndex(name)
                segs = [unet.index[e] for e in route]
                hop = next(i for i in range(idx, len(segs) - 1) if (segs[i], segs[i + 1]) in entry)
                approach = route[hop]
                want = veh.getDrivingDistance(name, approach, libsumo.lane.getLength(f"{approach}_0"))
                assert appr.dist_m[k] == pytest.approx(want, abs=1.0 + 0.5 * (hop - idx))  # internal lanes add < 1 m each
                checked += 1
                multi_segment += hop > idx
    assert checked > 100 and multi_segment > 10


def _run(built, unet, layout, params, network, steps=300, **kw):
    ctrl = StopGoController(unet, layout, params, network, **kw)
    rv_inside = 0
    with SumoSession(SessionConfig(sumocfg=built.sumocfg, seed=3, lane_positions=True), unet) as s:
        from sumo_shell.loop import run_loop

        def watch(k, counts, snap):
            nonlocal rv_inside
            inner = inner_vehicles(snap, ctrl.tables)
            rv_inside += int(snap.is_rv[inner.row].sum())

        res = run_loop(s, steps, ctrl, on_progress=watch, stop_when_empty=False)
    return ctrl, res, rv_inside


def test_stopgo__always_stop_holds_every_rv_at_the_line(cross):
    _, unet, layout, built = cross
    ctrl, res, rv_inside = _run(built, unet, layout, *_fixed_policy(0))
    st = res.controller
    assert st["decisions"] > 100 and st["stop"] == st["decisions"] and st["granted"] == 0
    assert rv_inside == 0  # no RV entered a controlled junction


def test_stopgo__always_go_is_conflict_free_and_lets_rvs_through(cross):
    _, unet, layout, built = cross
    ctrl, res, rv_inside = _run(built, unet, layout, *_fixed_policy(1))
    st = res.controller
    assert st["go"] == st["decisions"] and st["granted"] > 50 and rv_inside > 50
    assert st["overridden"] > 0  # conflicting Gos were held back
    assert res.metrics["collisions"] == 0 and st["junction_collisions"] == 0


def test_stopgo__transitions_resolve_each_decision(cross):
    _, unet, layout, built = cross
    p, network = _fixed_policy(1)
    ctrl, res, _ = _run(built, unet, layout, p, network, steps=200, epsilon=1.0, learn=True)
    tr = ctrl.drain_transitions()
    assert tr is not None and tr.obs.shape[1] == obs_dim()
    assert ((tr.obs >= 0) & (tr.obs <= 1)).all()
    assert tr.done.sum() >= res.controller["granted"] - 5  # every granted Go ends a decision (last steps may be pending)
    go = tr.action == 1
    np.testing.assert_allclose(tr.reward[~go], -tr.obs[~go, 1], atol=1e-6)  # Stop: -w
    assert ctrl.drain_transitions() is None


def test_stopgo__needs_lane_positions(cross):
    _, unet, layout, built = cross
    ctrl = StopGoController(unet, layout, *_fixed_policy(1))
    with SumoSession(SessionConfig(sumocfg=built.sumocfg, seed=3), unet) as s:
        for _ in range(30):
            s.step()
        with pytest.raises(ValueError, match="lane_positions=True"):
            ctrl.on_step(s.snapshot(), s.state)


def test_stopgo__pressure_reward_pays_a_stop_for_a_longer_waiting_conflict(cross):
    from sumo_shell.stopgo import StopGoConfig

    _, unet, layout, built = cross
    p, network = _fixed_policy(0)
    ctrl, _, _ = _run(built, unet, layout, p, network, steps=250, learn=True, config=StopGoConfig(reward="pressure"))
    tr = ctrl.drain_transitions()
    stop = tr.action == 0
    gain = tr.reward[stop] + tr.obs[stop, 1]  # = w_c, the longest conflicting wait, >= 0
    assert (gain >= -1e-6).all() and (gain > 0.01).any()


def test_lookahead__reads_the_route_again_after_a_reroute(cross):
    from sumo_shell.actions import ActionList

    _, unet, layout, built = cross
    tables = junction_tables(layout, unet)
    look = RouteLookahead(tables, unet)
    idx = unet.index
    with SumoSession(SessionConfig(sumocfg=built.sumocfg, seed=3, lane_positions=True), unet) as s:
        for _ in range(200):
            s.step()
            snap = s.snapshot()
            appr = look.update(s.state, snap)
            on_w = np.flatnonzero((snap.segment == idx["W2C"]) & (appr.junction >= 0))
            if on_w.size:
                break
        k = int(on_w[0])
        _, route = s.state.routes.route(int(snap.vid[k]))
        new_to = "C2N" if unet.segment_ids[route[1]] != "C2N" else "C2E"  # a left turn or straight on
        reroute = ActionList()
        reroute.route(int(snap.vid[k]), [idx["W2C"], idx[new_to]])
        assert s.apply(reroute.build()) == (1, 0)
        appr = look.update(s.state, snap)  # same snapshot: only the new route differs
        assert (appr.junction[k], appr.direction[k]) == tables.pair_move[(idx["W2C"], idx[new_to])]
