"""Coordinator and RV side without SUMO: messages in, messages out."""

from __future__ import annotations

import inspect

import networkx as nx
import numpy as np
import pytest

from mtjax import RoadGraph
from mtjax.coordinator import Coordinator, CoordinatorConfig
from mtjax.messages import Assignments, RateReports, RerouteTasks, ScoreResponses
from mtjax.rv_side import RVFleet, RVPrivate, RVSideConfig


def _graph():
    # 0 -> 1 -> 2 -> 3 -> 4 and a bypass 1 -> 5 -> 4; 6 is an island
    g = nx.DiGraph()
    for i in range(7):
        g.add_node(i, length=100.0)
    g.add_edges_from([(0, 1), (1, 2), (2, 3), (3, 4), (1, 5), (5, 4)])
    return RoadGraph.from_networkx(g)


def _coordinator(**kw):
    return Coordinator(_graph(), CoordinatorConfig(target=0.5, horizon=0, **kw))


def _reports(seg_rates):
    seg = [s for s, r, k in seg_rates for _ in range(k)]
    rate = [r for s, r, k in seg_rates for _ in range(k)]
    return RateReports(segment=np.array(seg), rate=np.array(rate))


def test_coordinator__estimate_is_mean_rate_and_count():
    c = _coordinator()
    c.receive_reports(_reports([(1, 0.8, 4), (5, 0.2, 2)]))
    est = c.estimate()
    assert est["p_e"][1] == pytest.approx(0.8) and est["p_e"][5] == pytest.approx(0.2)
    assert est["n_e"][1] == pytest.approx(4 / 0.8) and est["n_e"][5] == pytest.approx(2 / 0.2)
    assert est["observed"].tolist() == [False, True, False, False, False, True, False]


def test_coordinator__view_fills_the_blind_spot_from_the_prior_and_plans_on_it():
    prior = np.array([0.0, 0.0, 6.0, 0.1, 0.0, 0.0, 0.0], np.float32)
    c = Coordinator(_graph(), CoordinatorConfig(target=0.5, horizon=0, use_prior=True, prior_min=0.3), prior=prior)
    c.receive_reports(_reports([(1, 0.9, 3), (5, 0.1, 1)]))
    view, est = c.view(), c.estimate()
    assert view["observed"].tolist() == [False, True, True, False, False, True, False]  # 2 blind with prior 6; 3 below prior_min
    assert view["p_e"][2] == 0.0 and view["n_e"][2] == pytest.approx(6.0) and view["filled"][2] == 0.0
    np.testing.assert_array_equal(view["p_e"][est["observed"]], est["p_e"][est["observed"]])
    tasks = c.plan()
    assert 2 in tasks.shortage.tolist()  # the plan detects on the view
    without = _coordinator()
    without.receive_reports(_reports([(1, 0.9, 3), (5, 0.1, 1)]))
    assert without.view()["observed"].tolist() == without.estimate()["observed"].tolist()


def test_coordinator__tasks_go_to_surplus_predecessors_only():
    c = _coordinator()
    c.receive_reports(_reports([(1, 0.9, 3), (5, 0.1, 1), (2, 0.3, 1)]))
    tasks = c.plan()
    assert isinstance(tasks, RerouteTasks)
    pairs = set(zip(tasks.shortage.tolist(), tasks.donor.tolist()))
    assert pairs == {(5, 1), (2, 1)}  # 1 is the only surplus predecessor
    assert len(set(tasks.task_id.tolist())) == len(tasks)


def test_coordinator__assigns_lowest_scores_up_to_demand():
    c = _coordinator()
    c.receive_reports(_reports([(1, 0.9, 3), (5, 0.1, 1)]))
    tasks = c.plan()  # D_5 = ceil((0.5 - 0.1) * 10) = 4
    t = int(tasks.task_id[0])
    resp = ScoreResponses(round=tasks.round, task_id=[t] * 6, pseudonym=[11, 12, 13, 14, 15, 16],
                          score=[50.0, 10.0, np.inf, 30.0, 20.0, 40.0])  # fmt: skip
    got = c.assign(resp)
    assert isinstance(got, Assignments)
    assert sorted(got.pseudonym.tolist()) == [12, 14, 15, 16]  # the 4 lowest finite scores


def test_coordinator__rejects_other_types_and_bad_segments():
    c = _coordinator()
    with pytest.raises(TypeError, match="only accepts RateReports"):
        c.receive_reports({"segment": [1], "rate": [0.5]})
    with pytest.raises(ValueError, match="segment 99, outside the graph"):
        c.receive_reports(RateReports(segment=[1, 99], rate=[0.5, 0.5]))
    with pytest.raises(ValueError, match="NaN"):
        RateReports(segment=[1], rate=[float("nan")])


def test_coordinator__device_reports_are_checked_at_the_next_estimate():
    import jax.numpy as jnp

    c = _coordinator()
    msg = RateReports(segment=jnp.array([1, 99, 5]), rate=jnp.array([0.5, 0.5, 0.2]), valid=jnp.array([True, True, False]))
    assert msg.on_device
    c.receive_reports(msg)  # sending does not wait for the device
    with pytest.raises(ValueError, match="segment 99, outside the graph"):
        c.estimate()
    c = _coordinator()
    c.receive_reports(RateReports(segment=jnp.array([1, 2]), rate=jnp.array([0.5, jnp.nan]), valid=jnp.array([True, False])))
    assert c.estimate()["observed"].tolist() == [False, True] + [False] * 5  # a masked NaN is never read
    c.receive_reports(RateReports(segment=jnp.array([1, 2]), rate=jnp.array([0.5, jnp.nan])))
    with pytest.raises(ValueError, match="NaN or infinite"):
        c.estimate()
    with pytest.raises(TypeError, match="mixes device and host"):
        RateReports(segment=jnp.array([1]), rate=np.array([0.5]))
    with pytest.raises(ValueError, match="1 segments but 2 rate"):
        RateReports(segment=jnp.array([1]), rate=jnp.array([0.5, 0.1]))


def test_coordinator__device_and_host_reports_give_the_same_estimate_bits():
    import jax.numpy as jnp

    rng = np.random.default_rng(4)
    host, dev = _coordinator(window=4), _coordinator(window=4)
    for step in range(9):
        r = int(rng.integers(1, 40))
        seg, rate = rng.integers(0, 7, r).astype(np.int32), rng.random(r).astype(np.float32)
        own, valid = rng.random(r) < 0.7, rng.random(r) < 0.8
        host.receive_reports(RateReports(segment=seg[valid], rate=rate[valid], own=own[valid]))
        dev.receive_reports(RateReports(segment=jnp.asarray(seg), rate=jnp.asarray(rate), own=jnp.asarray(own), valid=jnp.asarray(valid)))
        a, b = host.estimate(), dev.estimate()
        for k in ("p_e", "n_e", "observed"):
            assert a[k].tobytes() == b[k].tobytes(), (step, k)
    assert host.estimate()["observed"].any() and np.isfinite(host.estimate()["n_e"]).all()


def test_coordinator__constructed_without_private_data():
    params = set(inspect.signature(Coordinator.__init__).parameters) - {"self"}
    # approach: a (n_segments,) bool mask of which roads end at an RV-controlled junction, public map data
    assert params == {"graph", "config", "forecaster", "prior", "approach"}
    c = Coordinator(_graph(), CoordinatorConfig(target=0.5, horizon=0, donors="within", aim="approaches"),
                    approach=np.zeros(_graph().n_segments, bool))  # fmt: skip
    with pytest.raises(ValueError):  # a mask of another length (e.g. per vehicle) is refused
        Coordinator(_graph(), CoordinatorConfig(target=0.5, horizon=0, donors="within", aim="approaches"),
                    approach=np.zeros(_graph().n_segments + 3, bool))  # fmt: skip
    assert c.config.aim == "approaches"


def test_coordinator__aimed_tasks_go_to_approaches_from_donors_within_budget():
    g = _graph()
    n = g.n_segments
    approach = np.zeros(n, bool)
    approach[5] = True
    c = Coordinator(g, CoordinatorConfig(target=0.5, horizon=0, donors="within", detour_budget_m=10_000.0,
                                         aim="approaches"), approach=approach)  # fmt: skip
    c.receive_reports(_reports([(1, 0.9, 3), (5, 0.1, 1), (2, 0.1, 1)]))
    tasks = c.plan()
    assert tasks.shortage.size and tasks.shortage[0] == 5  # the approach first, whatever its index
    assert set(tasks.donor.tolist()) == {1}
    with pytest.raises(ValueError, match="needs donors"):
        CoordinatorConfig(aim="approaches")


@pytest.mark.parametrize("table_max_segments", [4000, 0])  # all-pairs table, or searches with the cached order
def test_rv_side__unreachable_shortage_scores_inf_and_is_never_assigned(table_max_segments):
    g = _graph()
    fleet = RVFleet(g, RVSideConfig(table_max_segments=table_max_segments))
    c = Coordinator(g, CoordinatorConfig(target=0.5, horizon=0, hops=1))
    c.receive_reports(_reports([(1, 0.9, 3), (5, 0.1, 1)]))
    tasks = c.plan()
    # RV 0 on segment 1 heading to 4 (reachable via 5); RV 1 on 1 heading to island 6 (unreachable)
    priv = RVPrivate(row=np.array([0, 1]), segment=np.array([1, 1], np.int32), destination=np.array([4, 6], np.int32),
                     remaining_m=np.array([300.0, np.inf], np.float32))  # fmt: skip
    resp = fleet.respond(tasks, priv)
    scores = dict(zip(resp.pseudonym.tolist(), resp.score.tolist()))
    assert len(scores) == 2 and sum(np.isfinite(list(scores.values()))) == 1
    got = c.assign(resp)
    assert len(got.pseudonym) == 1
    rows = fleet.resolve(got)
    assert rows == [(0, 5)]


@pytest.mark.parametrize("table_max_segments", [4000, 0])
def test_rv_side__score_matches_paper_formula(table_max_segments):
    g = _graph()
    fleet = RVFleet(g, RVSideConfig(table_max_segments=table_max_segments))
    tasks = RerouteTasks(round=1, task_id=[7], shortage=[5], donor=[1])
    # on 1, destination 4 via 2-3-4 (300 m); via 5: Dis = 0 (5 follows 1), new = 5 + 4 = 200 m
    priv = RVPrivate(row=np.array([0]), segment=np.array([1], np.int32), destination=np.array([4], np.int32),
                     remaining_m=np.array([300.0], np.float32))  # fmt: skip
    resp = fleet.respond(tasks, priv)
    assert resp.score.tolist() == [pytest.approx(0.0 + 200.0 - 300.0)]


def test_rv_side__pseudonyms_rotate_every_round():
    g = _graph()
    fleet = RVFleet(g, seed=1)
    tasks = RerouteTasks(round=1, task_id=[7], shortage=[5], donor=[1])
    priv = RVPrivate(row=np.array([0]), segment=np.array([1], np.int32), destination=np.array([4], np.int32),
                     remaining_m=np.array([300.0], np.float32))  # fmt: skip
    seen = set()
    for r in range(20):
        resp = fleet.respond(tasks, priv)
        p = int(resp.pseudonym[0])
        assert p not in seen and p != 0
        seen.add(p)
