"""Small real SUMO networks made with netconvert for tests."""

from __future__ import annotations

from pathlib import Path

from sumo_shell.tools import run_tool


def ring_network(folder: Path) -> Path:
    """A one-way triangle: every segment has a predecessor and a successor (no border)."""
    nodes = folder / "ring.nod.xml"
    edges = folder / "ring.edg.xml"
    nodes.write_text(
        '<nodes><node id="a" x="0" y="0"/><node id="b" x="200" y="0"/><node id="c" x="100" y="170"/></nodes>'
    )
    edges.write_text(
        '<edges><edge id="ab" from="a" to="b" numLanes="1" speed="13.9"/>'
        '<edge id="bc" from="b" to="c" numLanes="1" speed="13.9"/>'
        '<edge id="ca" from="c" to="a" numLanes="1" speed="13.9"/></edges>'
    )
    out = folder / "ring.net.xml"
    run_tool("netconvert", ["-n", str(nodes), "-e", str(edges), "-o", str(out), "--no-warnings", "true"])
    return out


def tiny_osm(folder: Path) -> Path:
    """A hand-written OpenStreetMap extract: a primary cross street and a residential spur."""
    lat0, lon0 = 38.85, -104.80
    d = 0.002
    nodes = {1: (0, -2), 2: (0, -1), 3: (0, 0), 4: (0, 1), 5: (0, 2), 6: (-2, 0), 7: (-1, 0), 8: (1, 0), 9: (2, 0), 10: (1, 1)}
    xml = ['<?xml version="1.0" encoding="UTF-8"?>', '<osm version="0.6" generator="mtjax-test">']
    xml.append(f'<bounds minlat="{lat0 - 3 * d}" minlon="{lon0 - 3 * d}" maxlat="{lat0 + 3 * d}" maxlon="{lon0 + 3 * d}"/>')
    for k, (i, j) in nodes.items():
        xml.append(f'<node id="{k}" version="1" lat="{lat0 + i * d}" lon="{lon0 + j * d}"/>')

    def way(wid, refs, kind):
        nds = "".join(f'<nd ref="{r}"/>' for r in refs)
        return f'<way id="{wid}" version="1">{nds}<tag k="highway" v="{kind}"/></way>'

    xml.append(way(100, [1, 2, 3, 4, 5], "primary"))
    xml.append(way(101, [6, 7, 3, 8, 9], "secondary"))
    xml.append(way(102, [4, 10, 8], "residential"))
    xml.append("</osm>")
    path = folder / "tiny.osm"
    path.write_text("\n".join(xml) + "\n")
    return path


def cross_and_t(folder, node_type: str):
    """A 4-way cross C (2 lanes per arm) and a 3-way T (1 lane), joined by one road."""
    nodes = folder / f"x_{node_type}.nod.xml"
    edges = folder / f"x_{node_type}.edg.xml"
    nodes.write_text(
        "<nodes>"
        f'<node id="C" x="0" y="0" type="{node_type}"/><node id="N" x="0" y="200"/><node id="S" x="0" y="-200"/>'
        '<node id="E" x="200" y="0"/><node id="W" x="-200" y="0"/>'
        f'<node id="T" x="600" y="0" type="{node_type}"/><node id="TE" x="800" y="0"/><node id="TS" x="600" y="-200"/>'
        "</nodes>"
    )
    pairs = [("N", "C", 2), ("S", "C", 2), ("W", "C", 2), ("E", "C", 2), ("E", "T", 1), ("TE", "T", 1), ("TS", "T", 1)]
    xml = ["<edges>"]
    for a, b, lanes in pairs:
        xml.append(f'<edge id="{a}2{b}" from="{a}" to="{b}" numLanes="{lanes}" speed="13.9"/>')
        xml.append(f'<edge id="{b}2{a}" from="{b}" to="{a}" numLanes="{lanes}" speed="13.9"/>')
    xml.append("</edges>")
    edges.write_text("".join(xml))
    out = folder / f"x_{node_type}.net.xml"
    run_tool("netconvert", ["-n", str(nodes), "-e", str(edges), "-o", str(out), "--no-warnings", "true"])
    return out
