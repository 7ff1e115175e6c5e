"""Graph import against sumolib's own view of the network."""

from __future__ import annotations

import re

import numpy as np
import pytest
import sumolib

from sumo_shell.default_net import default_network
from sumo_shell.network import NetworkError, load_network
from tests.helpers_sumo import ring_network


def _sumolib_arcs(path):
    net = sumolib.net.readNet(str(path), withInternal=True)
    edges = [e for e in net.getEdges() if e.getFunction() == "" and e.allows("passenger")]
    ids = {e.getID() for e in edges}
    arcs = set()
    for e in edges:
        for conns in e.getOutgoing().values():
            for c in conns:
                to = c.getTo()
                if to.getID() not in ids or c.getDirection() in ("t", "T"):
                    continue
                if to.getToNode() == e.getFromNode() and to.getFromNode() == e.getToNode():
                    continue
                if not (c.getFromLane().allows("passenger") and c.getToLane().allows("passenger")):
                    continue
                via = c.getViaLaneID()
                if via and not net.getLane(via).allows("passenger"):
                    continue
                arcs.add((e.getID(), to.getID()))
    return ids, arcs


@pytest.fixture(scope="module", params=["default", "colorado"])
def network_path(request, colorado_net_path):
    return default_network() if request.param == "default" else colorado_net_path


def test_network__matches_sumolib(network_path):
    net = load_network(network_path)
    ids, arcs = _sumolib_arcs(network_path)
    assert set(net.segment_ids) == ids
    ours = {(net.segment_ids[a], net.segment_ids[b]) for a, b in zip(np.asarray(net.graph.senders), np.asarray(net.graph.receivers))}
    assert ours == arcs
    assert net.graph.n_arcs == len(arcs)


def test_network__no_uturn_arcs(network_path):
    net = load_network(network_path)
    for a, b in zip(np.asarray(net.graph.senders), np.asarray(net.graph.receivers)):
        assert not (net.from_junction[a] == net.to_junction[b] and net.to_junction[a] == net.from_junction[b])
        assert a != b


def test_network__graph_dtypes_and_attributes(network_path):
    net = load_network(network_path)
    g = net.graph
    assert g.senders.dtype == np.int32 and g.receivers.dtype == np.int32
    assert g.length.shape == (net.n_segments,) and np.all(np.asarray(g.length) > 0)
    assert np.all(np.asarray(g.speed) > 0) and np.all(np.asarray(g.lanes) >= 1)
    assert len(net.shapes) == net.n_segments and all(s.shape[1] == 2 for s in net.shapes)
    assert np.array_equal(np.asarray(g.is_border), net.is_spawn | net.is_sink)
    assert net.is_spawn.sum() > 0 and net.is_sink.sum() > 0


def test_network__colorado_counts(colorado_network):
    s = colorado_network.summary()
    # 621 road edges, 10 of them footpaths/cycle lanes; 810 segment pairs, 24 not for cars, the rest minus U-turns.
    assert s["segments"] == 611
    assert s["junction_types"]["traffic_light"] == 18
    assert 75 < s["road_km"] < 85


def test_network__default_has_3way_4way_and_lights():
    s = load_network(default_network()).summary()
    assert s["junction_legs"]["3-way"] > 0 and s["junction_legs"]["4-way"] > 0
    assert s["junction_types"].get("traffic_light", 0) > 0
    assert s["border_segments"] > 0


def test_network__default_is_deterministic(tmp_path):
    a = default_network(cache=tmp_path / "a")
    b = default_network(cache=tmp_path / "b")
    assert a.read_bytes() == b.read_bytes()


def test_network__ring_has_no_border(tmp_path):
    net = load_network(ring_network(tmp_path))
    assert net.n_segments == 3 and net.graph.n_arcs == 3
    assert not np.asarray(net.graph.is_border).any()


@pytest.mark.parametrize(
    "content, message",
    [(None, "not found"), ("<net><edge", "malformed"), ("<routes/>", "not a SUMO network"), ("", "empty")],
)
def test_network__bad_files_give_clear_errors(tmp_path, content, message):
    path = tmp_path / "bad.net.xml"
    if content is not None:
        path.write_text(content)
    with pytest.raises(NetworkError, match=message):
        load_network(path)


_ONE_EDGE = ('<net><junction id="A" type="priority" x="{x}" y="0"/><junction id="B" type="priority" x="100" y="0"/>'
             '<edge id="{eid}" from="A" to="B" shape="{shape}"><lane id="e_0" length="{length}" speed="13.9"/></edge></net>')


@pytest.mark.parametrize(
    "field, value, message",
    [("length", "abc", 'lane id="e_0"> has length="abc", not a finite number >= 0'),
     ("length", "nan", 'length="nan"'), ("length", "-5", 'length="-5"'),
     ("x", "qq", 'junction id="A"> has x="qq", not a finite number'),
     ("shape", "0,0 zz", 'edge id="e"> has shape="0,0 zz", not a list of x,y points'),
     ("eid", "", "an <edge> without an id")],
)
def test_network__bad_numbers_name_the_element(tmp_path, field, value, message):
    fields = {"x": "0", "eid": "e", "shape": "0,0 100,0", "length": "100", field: value}
    path = tmp_path / "bad.net.xml"
    path.write_text(_ONE_EDGE.format(**fields))
    with pytest.raises(NetworkError, match=re.escape(message)):
        load_network(path)
    fields[field] = {"length": "100", "x": "0", "shape": "0,0 100,0", "eid": "e"}[field]
    path.write_text(_ONE_EDGE.format(**fields))
    assert load_network(path).n_segments == 1  # the same file with a good value loads


def test_network__blank_shape_is_no_shape(tmp_path):
    path = tmp_path / "blank.net.xml"
    path.write_text(_ONE_EDGE.format(x="0", eid="e", shape=" ", length="100"))
    assert load_network(path).shapes[0].shape == (0, 2)


def test_network__unknown_edge_id_names_it(colorado_network):
    with pytest.raises(KeyError, match="no_such_edge"):
        colorado_network.segment_index("no_such_edge")


def test_network__opposite_lanes_are_noticed(tmp_path, colorado_network):
    """A lane with a ``<neigh>`` (overtaking on the opposite side) is recorded: positions there run backwards,
    so the session's reckoned reader then reads every lane."""
    assert not colorado_network.opposite_lanes
    path = tmp_path / "opp.net.xml"
    path.write_text(_ONE_EDGE.format(x="0", eid="e", shape="0,0 100,0", length="100").replace(
        'speed="13.9"/>', 'speed="13.9"><neigh lane="-e_0"/></lane>'))
    assert load_network(path).opposite_lanes
