"""The reservation kernel (``mtjax.intersection.reservation``) against a plain-Python reference."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mtjax.intersection import reservation as rs

P = rs.ReservationParams()


# --- plain-Python reference -------------------------------------------------------------
def _cover(dist, v0, vcap, accel):
    dist = max(dist, 0.0)
    vcap = max(vcap, v0)
    t1 = (vcap - v0) / accel
    d1 = v0 * t1 + 0.5 * accel * t1 * t1
    if dist <= d1:
        return (math.sqrt(v0 * v0 + 2 * accel * dist) - v0) / accel
    return t1 + (dist - d1) / max(vcap, 1e-3)


def _arrive(dist, v, vmax):
    return 0.0 if dist <= 0 else _cover(dist, v, vmax, P.accel)


def _clear(dist, v, length, vmax, ego):
    remaining = dist + length + P.vehicle_m
    floor, accel = (P.ego_v_floor, P.ego_accel) if ego else (P.v_floor, P.accel_slow)
    vcap = max(min(vmax, max(floor, v)), v)
    t = _cover(remaining, v, vcap, accel)
    if dist <= 0 and v < 0.5:
        t = 1e9
    return 0.0 if remaining <= 0 else t


def reference_grant(t, veh, cand, cmask, exit_free):
    n = len(veh["junction"])
    granted = [bool(veh["granted"][i] and veh["mask"][i] and veh["junction"][i] >= 0) for i in range(n)]
    holdable = [bool(h) for h in veh["holdable"]]
    out = []
    for e, m in zip(cand, cmask):
        if not m:
            out.append(False)
            continue
        if veh["group"][e] < 0 or veh["junction"][e] < 0:
            out.append(False)
            continue
        je, ge = veh["junction"][e], veh["group"][e]
        whole = _clear(veh["dist"][e], veh["speed"][e], t["length"][je][ge], veh["vmax"][e], True)
        ok = bool(veh["mask"][e] and je >= 0 and exit_free[e] and whole <= P.horizon_s)
        for f in range(n):
            if not ok:
                break
            if f == e or not veh["mask"][f] or veh["junction"][f] != je or veh["group"][f] < 0:
                continue
            gf = veh["group"][f]
            if not t["foe"][je][ge][gf]:
                continue
            fa, fb = t["from"][je][gf][ge], t["to"][je][gf][ge]
            if veh["dist"][f] + fb + P.vehicle_m <= 0:
                continue  # past the shared area
            d, v = veh["dist"][f], veh["speed"][f]
            if d > 0:  # yields at its line, if it can still stop there
                can_stop = d >= v * v / (2 * P.decel) + v * P.reaction_s
            else:  # inside: only a vehicle waiting halted before the shared area
                can_stop = v < 0.5 and d + fa > 0
            will_not_yield = not holdable[f] and not (t["yields"][je][gf][ge] and can_stop)
            if not (granted[f] or will_not_yield):
                continue
            ea, eb = t["from"][je][ge][gf], t["to"][je][ge][gf]
            e_in = _arrive(veh["dist"][e] + ea, veh["speed"][e], veh["vmax"][e])
            e_out = _clear(veh["dist"][e] + ea, veh["speed"][e], eb - ea, veh["vmax"][e], True)
            f_in = _arrive(veh["dist"][f] + fa, veh["speed"][f], veh["vmax"][f])
            slowed = bool(veh.get("slowed", [False] * n)[f])
            f_out = _clear(veh["dist"][f] + fa, veh["speed"][f], fb - fa, veh["vmax"][f],
                           granted[f] and veh["dist"][f] > 0 and not slowed)
            if slowed:
                f_out = 1e9  # braked towards a halt: it may stay in the area
            if not (e_out + P.margin_s <= f_in or f_out + P.margin_s <= e_in):
                ok = False
        granted[e] = granted[e] or ok
        if not ok and veh.get("held_if_refused", [False] * n)[e]:
            holdable[e] = True  # held by the controller this step
        out.append(ok)
    return out


# --- helpers -------------------------------------------------------------------------------
def tables(length, foe, yields, span_from=None, span_to=None):
    length = np.asarray(length, np.float32)
    g = length.shape[-1]
    span_from = np.zeros((1, g, g), np.float32) if span_from is None else np.asarray(span_from, np.float32)
    span_to = np.broadcast_to(length[:, :, None], (1, g, g)).copy() if span_to is None else np.asarray(span_to, np.float32)
    return rs.LinkTables(jnp.asarray(length), jnp.asarray(foe), jnp.asarray(yields), jnp.asarray(span_from), jnp.asarray(span_to))


def vehicles(**cols):
    n = len(cols["dist"])
    base = dict(junction=np.zeros(n, np.int32), vmax=np.full(n, 15.0, np.float32), granted=np.zeros(n, bool),
                holdable=np.zeros(n, bool), mask=np.ones(n, bool))  # fmt: skip
    base.update({k: np.asarray(v) for k, v in cols.items()})
    return rs.Vehicles(
        jnp.asarray(base["junction"], jnp.int32), jnp.asarray(base["group"], jnp.int32),
        jnp.asarray(base["dist"], jnp.float32), jnp.asarray(base["speed"], jnp.float32),
        jnp.asarray(base["vmax"], jnp.float32), jnp.asarray(base["granted"], bool),
        jnp.asarray(base["holdable"], bool), jnp.asarray(base["mask"], bool),
        jnp.asarray(base["slowed"], bool) if "slowed" in base else None,
        jnp.asarray(base["held_if_refused"], bool) if "held_if_refused" in base else None,
    )  # fmt: skip


CROSS = dict(length=[[20.0, 20.0]], foe=[[[False, True], [True, False]]], yields=[[[False, False], [True, False]]])
# group 1 (minor) must yield to group 0 (major)


def _grant(t, v, cand, exit_free=None):
    n = v.junction.shape[0]
    exit_free = np.ones(n, bool) if exit_free is None else exit_free
    ok, blocker = rs.grant(t, v, jnp.asarray(cand, jnp.int32), jnp.ones(len(cand), bool), jnp.asarray(exit_free), P)
    return np.asarray(ok).tolist(), np.asarray(blocker).tolist()


# --- hand-made cases -----------------------------------------------------------------------
def test_reservation__a_priority_foe_arriving_in_the_window_blocks_the_go():
    t = tables(**CROSS)
    # ego: minor road at the line, halted; foe: major road, 40 m out at 15 m/s (arrives in ~2.7 s)
    v = vehicles(group=[1, 0], dist=[1.0, 40.0], speed=[0.0, 15.0])
    ok, blocker = _grant(t, v, [0])
    assert ok == [False] and blocker == [1]


def test_reservation__a_distant_priority_foe_leaves_room_for_the_go():
    t = tables(**CROSS)
    v = vehicles(group=[1, 0], dist=[1.0, 250.0], speed=[0.0, 15.0])
    assert _grant(t, v, [0])[0] == [True]


def test_reservation__a_yielding_foe_that_can_stop_is_skipped_one_that_cannot_is_not():
    t = tables(**CROSS)
    # ego on the major road (group 0): the minor-road foe yields to it by SUMO's rules
    can = vehicles(group=[0, 1], dist=[5.0, 30.0], speed=[10.0, 8.0])
    assert _grant(t, can, [0])[0] == [True]
    cannot = vehicles(group=[0, 1], dist=[5.0, 6.0], speed=[10.0, 14.0])  # 14 m/s, 6 m from its line
    assert _grant(t, cannot, [0])[0] == [False]
    # even with its conflict area far inside: it yields at the line or not at all
    span_from = [[[0.0, 2.0], [15.0, 0.0]]]
    span_to = [[[0.0, 8.0], [20.0, 0.0]]]
    far_area = tables(**CROSS, span_from=span_from, span_to=span_to)
    assert _grant(far_area, vehicles(group=[0, 1], dist=[2.0, 3.0], speed=[6.0, 8.0]), [0])[0] == [False]
    # moving inside: committed, whatever it would owe the ego
    moving = vehicles(group=[0, 1], dist=[2.0, -3.0], speed=[6.0, 6.0])
    assert _grant(far_area, moving, [0])[0] == [False]


def test_reservation__a_holdable_rv_is_skipped():
    t = tables(**CROSS)
    v = vehicles(group=[1, 0], dist=[1.0, 40.0], speed=[0.0, 15.0], holdable=[False, True])
    assert _grant(t, v, [0])[0] == [True]


def test_reservation__a_vehicle_halted_inside_blocks_until_past_its_conflict_area():
    span_from = [[[0.0, 8.0], [5.0, 0.0]]]  # group 0 meets group 1 at 8-12 m, group 1 meets group 0 at 5-10 m
    span_to = [[[0.0, 12.0], [10.0, 0.0]]]
    t = tables(**CROSS, span_from=span_from, span_to=span_to)
    # ego on the minor road; the major-road foe halted 4 m inside, before its area: it may go any moment
    before = vehicles(group=[1, 0], dist=[3.0, -4.0], speed=[5.0, 0.0])
    assert _grant(t, before, [0])[0] == [False]
    past = vehicles(group=[1, 0], dist=[3.0, -25.0], speed=[5.0, 0.0])  # 25 m in: area and own length behind it
    assert _grant(t, past, [0])[0] == [True]
    # a minor-road foe waiting inside before its area yields to a major-road ego by SUMO's rules
    waiting = vehicles(group=[0, 1], dist=[3.0, -2.0], speed=[5.0, 0.0])
    assert _grant(t, waiting, [0])[0] == [True]


def test_reservation__grants_in_one_call_enter_the_next_ones_reservation():
    t = tables(**CROSS)
    v = vehicles(group=[0, 1], dist=[2.0, 2.0], speed=[5.0, 5.0], holdable=[True, True])
    ok, _ = _grant(t, v, [0, 1])
    assert ok == [True, False]  # the second conflicts with the first's fresh grant


def test_reservation__a_refused_rv_the_controller_holds_blocks_no_later_candidate():
    """Two RVs halted at their lines on crossing movements, neither holdable (each leads a served movement) and
    neither yielding (no priority between them): each blocks the other. Told that a refused one is held, the call
    refuses the first and grants the second; without it, both are refused every step (a deadlock)."""
    t = tables(CROSS["length"], CROSS["foe"], [[[False, False], [False, False]]])
    both = dict(group=[0, 1], dist=[0.01, 0.01], speed=[0.0, 0.0])
    assert _grant(t, vehicles(**both), [0, 1])[0] == [False, False]
    assert _grant(t, vehicles(**both, held_if_refused=[True, True]), [0, 1]) == ([False, True], [1, -1])
    # one that will not be held (it could not stop) still blocks the candidates after it
    assert _grant(t, vehicles(**both, held_if_refused=[False, True]), [0, 1])[0] == [False, False]


def test_reservation__a_granted_rv_the_controller_slows_is_bounded_as_a_foe():
    t = tables(**CROSS)
    # the major-road RV holds a reservation, 2 m from its line at 6 m/s; the minor-road ego is 100 m out at 14 m/s.
    # Driving as planned (2 m/s^2 up to 14 m/s) the RV clears well before the ego arrives; slowed by the
    # controller (for an internal stop) it is bounded as a foe (1 m/s^2), and might still be there
    planned = vehicles(group=[1, 0], dist=[100.0, 2.0], speed=[14.0, 6.0], granted=[False, True])
    slowed = planned._replace(slowed=jnp.asarray([False, True]))
    assert _grant(t, planned, [0]) == ([True], [-1])
    assert _grant(t, slowed, [0]) == ([False], [1])
    assert _grant(t, slowed._replace(slowed=jnp.asarray([False, False])), [0]) == ([True], [-1])


def test_reservation__a_slowed_rv_may_halt_in_a_shared_area_so_its_window_never_ends():
    # Traced at evening 60 % (seed 1, margin 1.5 s): a granted major-road RV (group 0), 23 m out at 19.5 m/s, is
    # braked towards an internal stop 23 m inside, past the area it shares with a minor-road RV halted at its line
    # (group 1), whose own part of that area lies 35 m into its path. Bounded as a foe keeping its speed, it
    # "clears" in about 2.4 s, before the ego gets there; braked to a halt with its tail in the area, it never does.
    t = tables(length=[[50.0, 50.0]], foe=CROSS["foe"], yields=CROSS["yields"],
               span_from=[[[0.0, 4.8], [35.0, 0.0]]], span_to=[[[0.0, 15.8], [44.0, 0.0]]])  # fmt: skip
    planned = vehicles(group=[1, 0], dist=[1.0, 23.0], speed=[0.0, 19.5], vmax=[15.0, 25.0], granted=[False, True])
    assert _grant(t, planned, [0]) == ([True], [-1])  # driving on as planned it is through in time
    slowed = planned._replace(slowed=jnp.asarray([False, True]))
    assert _grant(t, slowed, [0]) == ([False], [1])


def test_reservation__exit_room_and_horizon_refuse_without_a_blocker():
    t = tables(**CROSS)
    v = vehicles(group=[0, 1], dist=[2.0, 300.0], speed=[5.0, 5.0])
    assert _grant(t, v, [0], exit_free=np.array([False, True])) == ([False], [-1])
    far = vehicles(group=[0, 1], dist=[200.0, 300.0], speed=[3.0, 5.0])  # clears far beyond horizon_s
    assert _grant(t, far, [0]) == ([False], [-1])


def test_reservation__other_junctions_and_padding_never_interact():
    t = rs.LinkTables(*(jnp.concatenate([a, a]) for a in tables(**CROSS)))
    v = vehicles(junction=[0, 1, 0], group=[1, 0, 0], dist=[1.0, 40.0, 40.0], speed=[0.0, 15.0, 15.0],
                 mask=[True, True, False])  # fmt: skip
    assert _grant(t, v, [0])[0] == [True]


# --- random parity -------------------------------------------------------------------------
def _random_case(rng, n_j=2, g=4, n=12, crowded=False):
    foe = rng.random((n_j, g, g)) < 0.5
    foe = foe | foe.transpose(0, 2, 1)
    foe[:, np.arange(g), np.arange(g)] = False
    yields = foe & (rng.random((n_j, g, g)) < 0.5)
    length = rng.uniform(8, 45, (n_j, g)).astype(np.float32)
    a = rng.uniform(0, 1, (n_j, g, g)) * length[:, :, None] * 0.6
    b = np.minimum(a + rng.uniform(2, 15, (n_j, g, g)), length[:, :, None])
    veh = dict(
        junction=np.where(rng.random(n) < 0.1, -1, rng.integers(0, n_j, n)),
        group=np.where(rng.random(n) < 0.1, -1, rng.integers(0, g, n)), dist=rng.uniform(-30, 150, n),
        speed=rng.uniform(0, 20, n) * (rng.random(n) < 0.8), vmax=rng.uniform(10, 30, n),
        granted=rng.random(n) < 0.2, holdable=rng.random(n) < 0.3, mask=rng.random(n) < 0.9,
    )  # fmt: skip
    veh["slowed"] = veh["granted"] & (rng.random(n) < 0.4)
    veh["held_if_refused"] = ~veh["granted"] & (rng.random(n) < 0.5)
    if crowded:  # everyone in their groups, near the line and slow: candidates that block each other
        veh.update(group=rng.integers(0, g, n), dist=rng.uniform(0.0, 25.0, n), speed=rng.uniform(0, 6, n),
                   mask=np.ones(n, bool), holdable=np.zeros(n, bool), granted=rng.random(n) < 0.05)  # fmt: skip
        veh["slowed"] = veh["granted"] & veh["slowed"]
        veh["held_if_refused"] = ~veh["granted"] & (rng.random(n) < 0.7)
    t = dict(length=length, foe=foe, yields=yields, **{"from": a.astype(np.float32), "to": b.astype(np.float32)})
    cand = rng.permutation(n)[: n if crowded else n // 2]
    exit_free = rng.random(n) < 0.9
    cmask = rng.random(cand.size) < 0.85
    return t, veh, cand, exit_free, cmask


_CASE_KEYS = ("junction", "group", "speed", "vmax", "granted", "holdable", "mask", "slowed", "held_if_refused")


def _grant_case(t, veh, cand, exit_free, cmask, keys=_CASE_KEYS):
    """The kernel on a ``_random_case`` with the given vehicle columns: ``(ok, blocker)`` as numpy."""
    jt = rs.LinkTables(*(jnp.asarray(t[k]) for k in ("length", "foe", "yields", "from", "to")))
    jv = vehicles(**{k: veh[k] for k in keys}, dist=veh["dist"])
    ok, blocker = rs.grant(jt, jv, jnp.asarray(cand, jnp.int32), jnp.asarray(cmask), jnp.asarray(exit_free), P)
    return np.asarray(ok), np.asarray(blocker)


def _reference_case(t, veh, cand, exit_free, cmask):
    """``reference_grant`` on a ``_random_case`` (plain lists, float32 kinematics as the kernel sees them)."""
    return reference_grant(
        {"length": t["length"].tolist(), "foe": t["foe"].tolist(), "yields": t["yields"].tolist(),
         "from": t["from"].tolist(), "to": t["to"].tolist()},
        {k: (np.asarray(veh[k], np.float32).tolist() if k in ("dist", "speed", "vmax") else veh[k].tolist()) for k in veh},
        cand.tolist(), cmask.tolist(), exit_free.tolist(),
    )  # fmt: skip


def test_reservation__refused_and_held_candidates_match_the_reference_on_crowded_cases():
    """``held_if_refused`` against the Python reference where candidates block each other; it changes grants."""
    changed = 0
    for seed in range(16):
        case = _random_case(np.random.default_rng(seed), n_j=1, crowded=True)
        ok, _ = _grant_case(*case)
        assert ok.tolist() == _reference_case(*case)
        changed += int((ok != _grant_case(*case, keys=_CASE_KEYS[:-1])[0]).any())
    assert changed >= 3  # the cases do exercise it


@pytest.mark.parametrize("seed", range(12))
def test_reservation__matches_the_python_reference_on_random_cases(seed):
    rng = np.random.default_rng(seed)
    t, veh, cand, exit_free, cmask = _random_case(rng)
    ok, blocker = _grant_case(t, veh, cand, exit_free, cmask)
    assert ok.tolist() == _reference_case(t, veh, cand, exit_free, cmask)
    assert np.all(blocker[ok] == -1) and np.all(blocker[~cmask] == -1)
    for k in np.flatnonzero(blocker >= 0):  # a named blocker is a real foe at the ego's junction
        e, b = cand[k], blocker[k]
        assert b != e and veh["mask"][b] and veh["junction"][b] == veh["junction"][e]
        assert t["foe"][veh["junction"][e], veh["group"][e], veh["group"][b]]


def test_reservation__vmaps_over_seeds_and_traces_once_per_shape():
    rng = np.random.default_rng(3)
    cases = [_random_case(rng) for _ in range(3)]
    traces = []

    def one(t, v, c, e):
        traces.append(1)
        return rs.grant(t, v, c, jnp.ones(c.shape[0], bool), e, P)[0]

    stack = lambda xs: jnp.stack([jnp.asarray(x) for x in xs])  # noqa: E731
    t = rs.LinkTables(*(stack([c[0][k] for c in cases]) for k in ("length", "foe", "yields", "from", "to")))
    v = rs.Vehicles(*(stack([np.asarray(c[1][k], dt) for c in cases]) for k, dt in (
        ("junction", np.int32), ("group", np.int32), ("dist", np.float32), ("speed", np.float32),
        ("vmax", np.float32), ("granted", bool), ("holdable", bool), ("mask", bool))))  # fmt: skip
    c = stack([np.asarray(cs[2], np.int32) for cs in cases])
    e = stack([cs[3] for cs in cases])
    f = jax.jit(jax.vmap(one))
    batched = np.asarray(f(t, v, c, e))
    f(t, v, c, e)
    assert len(traces) == 1
    for k in range(3):
        single = rs.grant(
            jax.tree.map(lambda x: x[k], t), jax.tree.map(lambda x: x[k], v), c[k], jnp.ones(c.shape[1], bool), e[k], P
        )[0]
        assert np.array_equal(batched[k], np.asarray(single))


@pytest.mark.parametrize("seed", range(4))
def test_reservation__stops_at_each_batch_element_s_last_candidate_and_accepts_none(seed):
    """Under vmap each element loops to its own last real candidate; padding is never granted; C = 0 is empty.

    One case batched three times with 0, 3 and all candidates real: a candidate's decision depends only on
    the ones before it, so the first three of the full run are the three-candidate run's.
    """
    t, veh, cand, exit_free, _ = _random_case(np.random.default_rng(seed))
    rep = lambda x: jnp.stack([jnp.asarray(x)] * 3)  # noqa: E731
    tb = rs.LinkTables(*(rep(t[k]) for k in ("length", "foe", "yields", "from", "to")))
    vb = rs.Vehicles(*(rep(np.asarray(veh[k], dt)) for k, dt in (
        ("junction", np.int32), ("group", np.int32), ("dist", np.float32), ("speed", np.float32),
        ("vmax", np.float32), ("granted", bool), ("holdable", bool), ("mask", bool))))  # fmt: skip
    n_c = cand.size
    mask = jnp.stack([jnp.arange(n_c) < k for k in (0, 3, n_c)])
    ok, blocker = (np.asarray(a) for a in jax.jit(jax.vmap(lambda t, v, c, m, e: rs.grant(t, v, c, m, e, P)))(
        tb, vb, rep(np.asarray(cand, np.int32)), mask, rep(exit_free)))
    for k in range(3):
        one = rs.grant(*jax.tree.map(lambda x: x[k], (tb, vb)), jnp.asarray(cand, jnp.int32), mask[k],
                       jnp.asarray(exit_free), P)
        assert np.array_equal(ok[k], np.asarray(one[0])) and np.array_equal(blocker[k], np.asarray(one[1]))
        pad = ~np.asarray(mask[k])
        assert not ok[k][pad].any() and (blocker[k][pad] == -1).all()
    assert np.array_equal(ok[1][:3], ok[2][:3]) and np.array_equal(blocker[1][:3], blocker[2][:3])
    assert (ok[2] | (blocker[2] >= 0)).any()  # the real candidates were decided (granted or blocked by a foe)
    v0 = jax.tree.map(lambda x: x[0], vb)
    empty = rs.grant(jax.tree.map(lambda x: x[0], tb), v0, jnp.zeros(0, jnp.int32), jnp.zeros(0, bool),
                     jnp.asarray(exit_free), P)
    assert empty[0].shape == (0,) and empty[1].shape == (0,)


def test_reservation__kinematic_bounds():
    assert float(rs.arrival_time_min(0.0, 5.0, 10.0)) == 0.0
    # from rest with 2.6 m/s^2: 13 m in sqrt(2 * 13 / 2.6) = sqrt(10) s
    assert float(rs.arrival_time_min(13.0, 0.0, 30.0)) == pytest.approx(math.sqrt(10.0), rel=1e-5)
    # cruising at the cap
    assert float(rs.arrival_time_min(100.0, 10.0, 10.0)) == pytest.approx(10.0, rel=1e-5)
    # a vehicle halted inside never clears; one past its area has cleared
    assert float(rs.clear_time_max(-5.0, 0.0, 20.0, 15.0)) >= 1e8
    assert float(rs.clear_time_max(-40.0, 0.0, 20.0, 15.0)) == 0.0
    assert float(rs.stop_distance(9.0)) == pytest.approx(81 / 9 + 4.5)
