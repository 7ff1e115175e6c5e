"""SUMO ``.net.xml`` -> segment graph (``mtjax.RoadGraph``) plus host-side metadata.

Road segments are the non-internal SUMO edges with at least one lane open to
passenger cars. An arc ``a -> b`` exists when some connection from a
passenger lane of ``a`` reaches a passenger lane of ``b`` through an internal
lane a passenger car may use; turnarounds (``dir="t"`` or ``b`` leading straight
back to where ``a`` started) are dropped, since the paper prohibits U-turns.
"""

from __future__ import annotations

import gzip
import xml.etree.ElementTree as ET
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np

from mtjax import RoadGraph
from mtjax.files import file_sha256

__all__ = ["NetworkError", "Junction", "RoadNetwork", "load_network", "iter_net_elements", "lane_allows_passenger"]


class NetworkError(ValueError):
    """A network file is missing, malformed, or unusable; the message says which."""


@dataclass(frozen=True)
class Junction:
    """A SUMO junction with the number of road legs (distinct neighbour junctions)."""

    id: str
    type: str  # SUMO junction type: priority, traffic_light, dead_end, ...
    x: float  # metres
    y: float  # metres
    legs: int


def lane_allows_passenger(allow: str | None, disallow: str | None) -> bool:
    """SUMO permission rule for the ``passenger`` vehicle class on one lane."""
    if allow is not None:
        classes = set(allow.split())
        return bool(classes & {"passenger", "all"})
    if disallow is not None:
        classes = set(disallow.split())
        return not (classes & {"passenger", "all"})
    return True


@dataclass(frozen=True, eq=False)
class RoadNetwork:
    """A loaded network: the ``RoadGraph`` plus what only the host needs.

    Attributes:
      path: the network file.
      sha256: hash of the file bytes (to tie data and models to a network).
      segment_ids: SUMO edge id of each segment, index order of the graph.
      graph: the ``mtjax.RoadGraph`` pytree.
      from_junction, to_junction: junction id at either end of each segment.
      shapes: per segment, ``(k, 2) float64`` polyline in metres (for plots).
      is_spawn: ``(n_segments,) bool`` no predecessor in the graph.
      is_sink: ``(n_segments,) bool`` no successor in the graph.
      junctions: junction id -> ``Junction`` for every non-internal junction.
      passenger_lanes: per segment, the ids of its passenger lanes.
      dropped_connections: connections skipped because a car may not use them.
      all_edges: ids of every non-internal edge, car or not (what a route file may name).
      internal_lanes: ids of every internal (junction) lane, sorted; ``Snapshot.internal_lane`` indexes it.
      internal_index: internal lane id -> its index in ``internal_lanes``.
      opposite_lanes: some lane has a ``<neigh>`` (opposite-direction) lane: vehicles may overtake
        on the opposite side (the ``reckoned`` state reader then reads every lane each step).
    """

    path: Path
    sha256: str
    segment_ids: tuple[str, ...]
    graph: RoadGraph
    from_junction: tuple[str, ...]
    to_junction: tuple[str, ...]
    shapes: tuple[np.ndarray, ...]
    is_spawn: np.ndarray
    is_sink: np.ndarray
    junctions: dict[str, Junction]
    passenger_lanes: tuple[tuple[str, ...], ...]
    dropped_connections: int = 0
    index: dict[str, int] = field(default_factory=dict)
    all_edges: frozenset[str] = frozenset()
    internal_lanes: tuple[str, ...] = ()
    internal_index: dict[str, int] = field(default_factory=dict)
    opposite_lanes: bool = False

    @property
    def n_segments(self) -> int:
        return len(self.segment_ids)

    def segment_index(self, edge_id: str) -> int:
        """Index of a SUMO edge id; raises ``KeyError`` naming the unknown id."""
        try:
            return self.index[edge_id]
        except KeyError:
            raise KeyError(f"unknown edge id {edge_id!r} (not a passenger road segment of {self.path.name})") from None

    def indices(self, edge_ids: list[str] | tuple[str, ...]) -> np.ndarray:
        """``(len(edge_ids),) int32`` indices of SUMO edge ids."""
        return np.array([self.segment_index(e) for e in edge_ids], dtype=np.int32)

    def summary(self) -> dict:
        """Counts for ``mtjax net info``."""
        types = Counter(j.type for j in self.junctions.values())
        legs = Counter()
        for j in self.junctions.values():
            if j.type == "dead_end" or j.legs <= 1:
                continue
            legs[{2: "2-way", 3: "3-way", 4: "4-way"}.get(j.legs, "other")] += 1
        length = np.asarray(self.graph.length, dtype=np.float64)
        return {
            "network": str(self.path),
            "segments": self.n_segments,
            "arcs": self.graph.n_arcs,
            "junctions": len(self.junctions),
            "junction_types": dict(sorted(types.items())),
            "road_km": round(float(length.sum()) / 1000.0, 3),
            "border_segments": int(np.asarray(self.graph.is_border).sum()),
            "spawn_segments": int(self.is_spawn.sum()),
            "sink_segments": int(self.is_sink.sum()),
            "junction_legs": {k: legs.get(k, 0) for k in ("2-way", "3-way", "4-way", "other")},
            "dropped_connections": self.dropped_connections,
        }


def open_xml(path: str | Path):
    """A binary file object for a SUMO XML file, gunzipped when it is gzipped (by its magic bytes, not its name)."""
    with open(path, "rb") as fh:
        head = fh.read(2)
    return gzip.open(path, "rb") if head == b"\x1f\x8b" else open(path, "rb")


def _open_xml(path: Path):
    if not path.exists():
        raise NetworkError(f"network file not found: {path}")
    return open_xml(path)


def _parse_shape(text: str | None) -> np.ndarray:
    if not text or not text.strip():
        return np.zeros((0, 2))
    pts = [tuple(float(v) for v in p.split(",")[:2]) for p in text.split()]
    out = np.asarray(pts, dtype=np.float64)
    if out.ndim != 2 or out.shape[1] != 2 or not np.isfinite(out).all():
        raise ValueError("not a list of finite x,y points")
    return out


def _where(path: Path, el: ET.Element) -> str:
    return f"{path}: <{el.tag} id=\"{el.get('id')}\">"


def _number(path: Path, el: ET.Element, attr: str, default: float, *, nonnegative: bool = False) -> float:
    """``float(el.get(attr, default))``; a value that is not a finite number (or is negative, with
    ``nonnegative``) is a ``NetworkError`` naming the element and the attribute."""
    raw = el.get(attr)
    if raw is None:
        return default
    try:
        value = float(raw)
    except ValueError:
        value = float("nan")
    if not np.isfinite(value) or (nonnegative and value < 0):
        need = "a finite number >= 0" if nonnegative else "a finite number"
        raise NetworkError(f"{_where(path, el)} has {attr}=\"{raw}\", not {need}")
    return value


def _shape_of(path: Path, el: ET.Element, text: str | None) -> np.ndarray:
    try:
        return _parse_shape(text)
    except ValueError:
        raise NetworkError(f"{_where(path, el)} has shape=\"{(text or '')[:60]}\", not a list of x,y points") from None


def iter_net_elements(path: str | Path, tags: tuple[str, ...] = ("edge", "junction", "connection")) -> Iterator[ET.Element]:
    """Streams the completed top-level ``tags`` elements of a SUMO network (children intact).

    Each element is cleared after the caller has seen it, so memory stays flat
    on city-sized files. Raises ``NetworkError`` (one line) for a missing,
    empty, non-SUMO, malformed or unreadable file.
    """
    path = Path(path)
    if path.exists() and path.is_file() and path.stat().st_size == 0:
        raise NetworkError(f"{path}: empty file")
    if path.exists() and not path.is_file():
        raise NetworkError(f"{path}: not a file")
    root_tag = None
    try:
        with _open_xml(path) as fh:
            for event, el in ET.iterparse(fh, events=("start", "end")):
                if event == "start":
                    if root_tag is None:
                        root_tag = el.tag
                        if root_tag != "net":
                            raise NetworkError(f"{path}: not a SUMO network (root element <{root_tag}>, expected <net>)")
                    continue
                if el.tag in tags:
                    yield el
                    el.clear()
    except ET.ParseError as exc:
        raise NetworkError(f"{path}: malformed XML ({exc})") from None
    except (OSError, EOFError, gzip.BadGzipFile) as exc:
        raise NetworkError(f"{path}: cannot read ({exc})") from None
    if root_tag is None:
        raise NetworkError(f"{path}: empty file")


def load_network(path: str | Path) -> RoadNetwork:
    """Reads a SUMO network (``.net.xml`` or ``.net.xml.gz``) into a ``RoadNetwork``.

    Raises:
      NetworkError: file missing, not SUMO XML, or holding no passenger road.
    """
    path = Path(path)
    edges: dict[str, dict] = {}
    internal_ok: dict[str, bool] = {}  # internal lane id -> passenger allowed
    lane_ok: dict[str, bool] = {}
    conns: list[tuple[str, str, str, str, str | None, str]] = []
    junction_xml: dict[str, tuple[str, float, float]] = {}
    all_edges: set[str] = set()
    opposite = False
    for el in iter_net_elements(path):
        tag = el.tag
        if tag in ("edge", "junction") and not el.get("id"):
            raise NetworkError(f"{path}: an <{tag}> without an id")
        if tag == "edge":
            eid = el.get("id")
            if el.get("function") != "internal":
                all_edges.add(eid)
            lanes = el.findall("lane")
            if el.get("function") == "internal":
                for ln in lanes:
                    internal_ok[ln.get("id")] = lane_allows_passenger(ln.get("allow"), ln.get("disallow"))
            elif el.get("function") in (None, "normal"):
                good = []
                for ln in lanes:
                    opposite = opposite or ln.find("neigh") is not None
                    ok = lane_allows_passenger(ln.get("allow"), ln.get("disallow"))
                    lane_ok[ln.get("id")] = ok
                    if ok:
                        good.append(ln)
                if good:
                    shape = el.get("shape") or good[0].get("shape")
                    edges[eid] = {
                        "from": el.get("from"),
                        "to": el.get("to"),
                        "length": max(_number(path, ln, "length", 0.0, nonnegative=True) for ln in good),
                        "speed": max(_number(path, ln, "speed", 13.89, nonnegative=True) for ln in good),
                        "lanes": tuple(ln.get("id") for ln in good),
                        "shape": _shape_of(path, el, shape),
                    }
        elif tag == "junction":
            if el.get("type") != "internal":
                junction_xml[el.get("id")] = (el.get("type", "unknown"), _number(path, el, "x", 0.0),
                                              _number(path, el, "y", 0.0))
        else:  # connection
            conns.append((el.get("from"), el.get("to"), el.get("fromLane"), el.get("toLane"), el.get("via"), el.get("dir", "")))
    if not edges:
        raise NetworkError(f"{path}: no road segment open to passenger cars")

    ids = tuple(sorted(edges))
    index = {e: i for i, e in enumerate(ids)}
    arcs: set[tuple[int, int]] = set()
    dropped = 0
    for frm, to, fl, tl, via, direction in conns:
        if frm not in index or to not in index or frm == to:
            continue
        if direction in ("t", "T"):
            continue
        a, b = edges[frm], edges[to]
        if b["to"] == a["from"] and b["from"] == a["to"]:
            continue  # reverse edge: a U-turn
        ok = lane_ok.get(f"{frm}_{fl}", False) and lane_ok.get(f"{to}_{tl}", False)
        if via is not None:
            ok = ok and internal_ok.get(via, True)
        if not ok:
            dropped += 1
            continue
        arcs.add((index[frm], index[to]))
    arc_arr = np.array(sorted(arcs), dtype=np.int64).reshape(-1, 2)
    n = len(ids)
    has_in = np.zeros(n, bool)
    has_out = np.zeros(n, bool)
    has_in[arc_arr[:, 1]] = True
    has_out[arc_arr[:, 0]] = True
    is_spawn, is_sink = ~has_in, ~has_out

    neighbours: dict[str, set[str]] = {j: set() for j in junction_xml}
    for e in edges.values():
        if e["from"] in neighbours and e["to"] in neighbours and e["from"] != e["to"]:
            neighbours[e["from"]].add(e["to"])
            neighbours[e["to"]].add(e["from"])
    junctions = {
        jid: Junction(jid, t, x, y, len(neighbours[jid])) for jid, (t, x, y) in junction_xml.items() if neighbours[jid]
    }
    graph = RoadGraph.from_arrays(
        arc_arr[:, 0],
        arc_arr[:, 1],
        [edges[e]["length"] for e in ids],
        speed=[edges[e]["speed"] for e in ids],
        lanes=[len(edges[e]["lanes"]) for e in ids],
        is_border=is_spawn | is_sink,
    )
    return RoadNetwork(
        path=path,
        sha256=file_sha256(path),
        segment_ids=ids,
        graph=graph,
        from_junction=tuple(edges[e]["from"] for e in ids),
        to_junction=tuple(edges[e]["to"] for e in ids),
        shapes=tuple(edges[e]["shape"] for e in ids),
        is_spawn=is_spawn,
        is_sink=is_sink,
        junctions=junctions,
        passenger_lanes=tuple(edges[e]["lanes"] for e in ids),
        dropped_connections=dropped,
        index=index,
        all_edges=frozenset(all_edges),
        internal_lanes=(inner := tuple(sorted(internal_ok))),
        internal_index={lane: i for i, lane in enumerate(inner)},
        opposite_lanes=opposite,
    )

