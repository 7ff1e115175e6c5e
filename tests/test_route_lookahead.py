"""RouteLookahead's batched route tables and route pool against a plain per-position reference, without SUMO."""

from __future__ import annotations

import numpy as np
import pytest

from sumo_shell.junction_state import _FAR, RouteLookahead, _RoutePool, junction_tables
from sumo_shell.network import load_network
from sumo_shell.state import Snapshot
from sumo_shell.unsignalize import unsignalized
from tests.helpers_sumo import cross_and_t


def _reference_table(look: RouteLookahead, route: list[int]):
    """The route table walked backwards position by position (the look-ahead's definition, in plain Python),
    the metres summed in float32 one segment and one crossing at a time, as the tables were first built: the
    controllers' decisions depend on every rounding, so the batched tables must equal these bit for bit."""
    tables, length = look.tables, look.length
    n = len(route)
    nj, nd, extra, limit = [-1] * n, [-1] * n, [float(_FAR)] * n, [0.0] * n
    j, d, metres, fastest = -1, -1, np.float32(np.inf), 0.0
    for i in range(n - 1, -1, -1):
        nxt = route[i + 1] if i + 1 < n else -1
        hit = tables.pair_move.get((route[i], nxt)) if nxt >= 0 else None
        if hit is not None:
            j, d, metres, fastest = hit[0], hit[1], np.float32(0.0), 0.0
        elif nxt >= 0:
            metres = np.float32(np.float32(metres + length[nxt]) + np.float32(tables.crossing_m.get((route[i], nxt), 0.0)))
        else:
            j, d, metres = -1, -1, np.float32(np.inf)
        fastest = max(fastest, float(look.speed[route[i]]) if route[i] >= 0 else 0.0)  # this segment to the approach
        if metres <= look.reach_m:
            nj[i], nd[i], extra[i], limit[i] = j, d, metres, fastest
    return np.array(nj), np.array(nd), np.array(extra, np.float32), np.array(limit, np.float32)


def _walks(net, rng, count: int, max_len: int) -> list[list[int]]:
    """Random walks along the network's lane connections, some with an unknown segment (-1) inside."""
    succ: dict[int, list[int]] = {}
    for a, b in zip(np.asarray(net.graph.senders).tolist(), np.asarray(net.graph.receivers).tolist()):
        succ.setdefault(a, []).append(b)
    out = []
    for _ in range(count):
        route = [int(rng.integers(net.n_segments))]
        for _ in range(int(rng.integers(0, max_len))):
            nxt = succ.get(route[-1])
            if not nxt:
                break
            route.append(int(rng.choice(nxt)))
        if len(route) > 2 and rng.random() < 0.2:
            route[int(rng.integers(1, len(route)))] = -1
        out.append(route)
    return out + [[]]  # an empty route too


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    folder = tmp_path_factory.mktemp("lookahead")
    unet, layout = unsignalized(load_network(cross_and_t(folder, "traffic_light")), cache=folder)
    return unet, layout


@pytest.fixture(scope="module")
def colorado(colorado_network, tmp_path_factory):
    return unsignalized(colorado_network, cache=tmp_path_factory.mktemp("lookahead_colorado"))


@pytest.mark.parametrize("which", ["small", "colorado"])
@pytest.mark.parametrize("reach_m", [60.0, 400.0])
def test_route_tables__match_the_per_position_reference(which, reach_m, request):
    net, layout = request.getfixturevalue(which)
    look = RouteLookahead(junction_tables(layout, net), net, reach_m=reach_m)
    rng = np.random.default_rng(7)
    routes = _walks(net, rng, 300, 40)
    sizes, seg, nj, nd, extra, limit = look._route_tables(routes)
    assert seg.size == sum(map(len, routes)) and sizes.tolist() == [len(r) for r in routes]
    at = 0
    moves = 0
    for route in routes:
        k = len(route)
        rj, rd, rx, rl = _reference_table(look, route)
        np.testing.assert_array_equal(seg[at : at + k], route)
        np.testing.assert_array_equal(nj[at : at + k], rj)
        np.testing.assert_array_equal(nd[at : at + k], rd)
        np.testing.assert_array_equal(extra[at : at + k], rx.astype(np.float32))  # bit for bit
        np.testing.assert_array_equal(limit[at : at + k], rl)
        moves += int((rj >= 0).sum())
        at += k
    assert moves > 50  # the walks do pass controlled junctions
    ahead = nj >= 0
    own = np.where(seg >= 0, look.speed[np.maximum(seg, 0)], 0.0)  # an unknown segment (-1) has no limit
    assert (limit[ahead] >= own[ahead]).all() and (limit[~ahead] == 0).all()
    if which == "colorado":  # limits vary there: some vehicles meet a faster road before their approach
        assert (limit[ahead] > own[ahead]).any()


def test_route_pool__keeps_every_held_route_through_drops_and_squeezes():
    pool = _RoutePool(capacity=8)
    pool.squeeze_above = 64
    rng = np.random.default_rng(1)
    held: dict[int, np.ndarray] = {}
    pool.grow(200)
    squeezed = False
    for _ in range(60):
        vids = rng.choice(200, size=int(rng.integers(1, 6)), replace=False)
        sizes = rng.integers(0, 12, vids.size)
        seg = rng.integers(0, 1000, int(sizes.sum())).astype(np.int32)
        pool.put(vids, sizes, seg, seg + 1, seg + 2, seg.astype(np.float32) / 2, seg.astype(np.float32) / 4)
        for v, part in zip(vids.tolist(), np.split(seg, np.cumsum(sizes)[:-1])):
            held[v] = part
        gone = [v for v in held if rng.random() < 0.3]
        used = pool.used
        pool.drop(np.asarray(gone, np.int64))
        squeezed |= pool.used < used
        for v in gone:
            del held[v]
        assert pool.held == sum(p.size for p in held.values())
        for v, part in held.items():
            got = slice(pool.off[v], pool.off[v] + pool.n[v])
            np.testing.assert_array_equal(pool.seg[got], part)
            np.testing.assert_array_equal(pool.j[got], part + 1)
            np.testing.assert_array_equal(pool.extra[got], part.astype(np.float32) / 2)
            np.testing.assert_array_equal(pool.limit[got], part.astype(np.float32) / 4)
    assert squeezed  # holes were squeezed out, and every held route survived it


class _Routes:
    def __init__(self, routes):
        self.table = routes
        self.version = np.zeros(8, np.int32)
        self.reads = 0

    def versions(self, vids):
        return self.version[np.asarray(vids)]

    def route(self, vid):
        self.reads += 1
        return 0, self.table[vid]


class _State:
    step_length_s = 1.0

    def __init__(self, routes):
        self.routes = _Routes(routes)


def _snap(vid, seg, lane_pos):
    n = len(vid)
    z = np.zeros(n, np.float32)
    return Snapshot(0.0, np.asarray(vid, np.int32), np.asarray(seg, np.int32), np.asarray(lane_pos, np.float32), z, z,
                    np.full(n, 5.0, np.float32), z, np.ones(n, bool), np.full(n, -1, np.int32))  # fmt: skip


def test_lookahead__follows_skips_losses_reroutes_and_forgets(small):
    net, layout = small
    tables = junction_tables(layout, net)
    look = RouteLookahead(tables, net, reach_m=1000.0)
    (a, b), (j, d) = next(iter(tables.pair_move.items()))
    free = [s for s in range(net.n_segments) if s not in (a, b)]
    before = next((p, q) for p in free for q in free
                  if p != q and (p, q) not in tables.pair_move and (q, a) not in tables.pair_move)
    route = [before[0], before[1], a, b]  # not a drivable route: only the table's arithmetic is checked
    state = _State({0: route})
    length = np.asarray(net.graph.length)
    appr = look.update(state, _snap([0], [before[0]], [1.0]))
    on_first = float(length[before[0]] - 1.0 + length[before[1]] + length[a] + tables.crossing_m.get((before[0], before[1]), 0.0)
                     + tables.crossing_m.get((before[1], a), 0.0))  # fmt: skip
    assert (appr.junction[0], appr.direction[0]) == (j, d)
    assert appr.dist_m[0] == pytest.approx(on_first, rel=1e-5)
    appr = look.update(state, _snap([0], [a], [2.0]))  # skipped a position: found by the search
    assert (appr.junction[0], appr.direction[0]) == (j, d)
    assert appr.dist_m[0] == pytest.approx(float(length[a] - 2.0), rel=1e-5)
    stray = next(s for s in range(net.n_segments) if s not in route)
    appr = look.update(state, _snap([0], [stray], [0.0]))  # off its route: no junction ahead
    assert appr.junction[0] == -1 and appr.dist_m[0] >= _FAR
    assert state.routes.reads == 1
    state.routes.table[0] = [stray, a, b]
    state.routes.version[0] = 1  # the session gave it a new route
    appr = look.update(state, _snap([0], [stray], [0.0]))
    assert state.routes.reads == 2 and appr.junction[0] == j
    look.forget_absent(np.zeros(0, np.int32))  # it left
    look.forget_absent({0})  # a set is accepted too
    assert look._pool.off[0] == -1 and look._pool.held == 0
