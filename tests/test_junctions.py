"""Junction layouts for Stop/Go control, on netconvert-built nets and Colorado Springs."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from sumo_shell import junctions as jn
from sumo_shell.junctions import LEFT, N_MOVEMENTS, STRAIGHT, load_junctions
from sumo_shell.network import NetworkError
from tests.helpers_sumo import cross_and_t


@pytest.fixture(scope="module")
def small_nets(tmp_path_factory):
    folder = tmp_path_factory.mktemp("junction_nets")
    return {"tl": cross_and_t(folder, "traffic_light"), "priority": cross_and_t(folder, "priority")}


@pytest.fixture(scope="module")
def small_layout(small_nets):
    return load_junctions(small_nets["tl"]).by_id()


def _slot_of(j, edge):
    return next(s for s, inc in enumerate(j.approaches) if edge in inc)


def test_junctions__cross_has_eight_movements_ccw(small_layout):
    c = small_layout["C"]
    assert c.legs == 4 and c.movement_mask.all()
    assert c.approaches == (("E2C",), ("N2C",), ("W2C",), ("S2C",))  # from east, counter-clockwise
    np.testing.assert_allclose(c.approach_bearing_deg, [0.0, 90.0, 180.0, 270.0], atol=1.0)
    for m in c.movements:
        assert m.index == 2 * m.approach + m.turn and m.length_m > 0
    # From the east, straight goes west, left goes south.
    assert c.movements[0].to_edges == ("C2W",) and c.movements[1].to_edges == ("C2S",)
    assert c.edge_movement[("E2C", "C2W")] == 0 and ("E2C", "C2N") not in c.edge_movement  # right turn is free


def test_junctions__lane_to_movement_and_split_internal_lanes(small_layout):
    c = small_layout["C"]
    assert c.lane_movements["E2C_0"] == (0,)  # right lane: straight (its right turn is free)
    assert c.lane_movements["E2C_1"] == (0, 1)  # left lane: straight and left
    left = c.movements[1]
    assert len(left.internal_lanes) == 2  # the left turn waits at an internal junction halfway
    first, second = left.internal_lanes
    m0, off0, total = c.internal_position[first]
    m1, off1, total1 = c.internal_position[second]
    assert m0 == m1 == 1 and off0 == 0.0 and 0.0 < off1 < total == total1 == pytest.approx(left.length_m)


def test_junctions__conflicts_from_sumo_foes(small_layout):
    c = small_layout["C"]
    k = c.conflicts
    assert k.shape == (N_MOVEMENTS, N_MOVEMENTS) and k.dtype == bool
    np.testing.assert_array_equal(k, k.T)
    assert not k.diagonal().any()
    for a in range(4):
        s, crossing, opposite = 2 * a + STRAIGHT, 2 * ((a + 1) % 4) + STRAIGHT, 2 * ((a + 2) % 4) + STRAIGHT
        assert k[s, crossing], "straight vs crossing straight"
        assert not k[s, opposite], "straight vs opposing straight"
        assert k[2 * a + LEFT, opposite], "left vs opposing straight"
        assert not k[s, 2 * a + LEFT], "same approach"
    assert c.asymmetric_foes == 0


def test_junctions__t_junction_masks(small_layout):
    t = small_layout["T"]
    assert t.legs == 3
    empty = [s for s, inc in enumerate(t.approaches) if not inc]
    assert len(empty) == 1
    mask = t.movement_mask
    assert not mask[2 * empty[0]] and not mask[2 * empty[0] + 1]
    stem = _slot_of(t, "TS2T")
    assert not mask[2 * stem + STRAIGHT] and mask[2 * stem + LEFT]
    east_in = _slot_of(t, "E2T")  # travelling east: straight, and a free right into the stem
    assert mask[2 * east_in + STRAIGHT] and not mask[2 * east_in + LEFT]
    assert int(mask.sum()) == 4
    k = t.conflicts
    np.testing.assert_array_equal(k, k.T)
    assert not k[~mask].any() and not k[:, ~mask].any()
    assert k[2 * stem + LEFT, 2 * east_in + STRAIGHT]


def test_junctions__request_order_matches_link_index(small_nets):
    """Without ``linkIndex`` (priority junctions) rows follow incLanes order; check it on a TL net."""
    edges, edge_to, internal_len, junctions, conns, internal_next, _, _ = jn._parse(small_nets["tl"])
    for jid in ("C", "T"):
        incoming = [c for c in conns if edge_to.get(c.frm) == jid]
        with_tl = jn._request_indices(incoming, junctions[jid]["incLanes"])
        bare = [dataclasses.replace(c, link_index=None) for c in incoming]
        assert jn._request_indices(bare, junctions[jid]["incLanes"]) == with_tl


def test_junctions__priority_only_on_request(small_nets):
    assert load_junctions(small_nets["priority"]).controlled == ()
    layout = load_junctions(small_nets["priority"], include_priority=True).by_id()
    assert set(layout) == {"C", "T"}
    k = layout["C"].conflicts
    np.testing.assert_array_equal(k, k.T)
    assert k[0, 2] and not k[0, 4]
    assert int(layout["T"].movement_mask.sum()) == 4


def test_junctions__only_these_ids_whatever_their_type(small_nets):
    layout = load_junctions(small_nets["priority"], only=["C", "nowhere"])
    assert [j.id for j in layout.controlled] == ["C"]
    assert layout.uncontrolled == {"nowhere": "no such junction in the network"}
    # the crossing lengths cover every connection, controlled or not
    assert layout.crossing_m[("W2C", "C2E")] > 0 and ("E2T", "T2TE") in layout.crossing_m


def test_junctions__colorado_springs(colorado_net_path):
    layout = load_junctions(colorado_net_path)
    assert len(layout.controlled) + len(layout.uncontrolled) == 18
    assert len(layout.controlled) >= 12
    for reason in layout.uncontrolled.values():
        assert reason
    fours = 0
    for j in layout.controlled:
        assert j.type in jn.SIGNALIZED_TYPES and j.legs in (3, 4)
        k = j.conflicts
        np.testing.assert_array_equal(k, k.T)
        assert not k.diagonal().any()
        assert not k[~j.movement_mask].any()
        assert j.movement_mask.sum() >= 3
        for m in j.movements:
            if m is None:
                continue
            assert m.internal_lanes and m.link_indices and m.length_m > 0
            for lane in m.from_lanes:
                assert m.index in j.lane_movements[lane]
        if j.legs == 4 and j.movement_mask[0::2].all():
            fours += 1
            for a in range(4):
                assert k[2 * a, 2 * ((a + 1) % 4)], (j.id, a)
    assert fours >= 8


def test_junctions__not_a_network(tmp_path):
    bad = tmp_path / "x.net.xml"
    bad.write_text("<routes/>")
    with pytest.raises(NetworkError, match="not a SUMO network"):
        load_junctions(bad)


def test_junctions__internal_stops_are_sumos_internal_junctions(small_nets):
    import xml.etree.ElementTree as ET

    layout = load_junctions(small_nets["tl"])
    root = ET.parse(small_nets["tl"]).getroot()
    length = {ln.get("id"): float(ln.get("length")) for e in root.iter("edge") for ln in e.iter("lane")}
    expected = {}
    for j in root.iter("junction"):
        if j.get("type") == "internal":
            inc = j.get("incLanes").split()
            for lane in inc:
                if lane.startswith(":"):
                    expected[lane] = (length[lane], tuple(j.get("intLanes").split()), tuple(x for x in inc if x[0] != ":"))
    assert expected and layout.internal_stops == expected
    first, _ = layout.by_id()["C"].movements[1].internal_lanes  # the left turn from the east waits halfway
    assert first in layout.internal_stops and layout.internal_stops[first][1]
