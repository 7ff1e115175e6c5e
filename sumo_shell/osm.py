"""OpenStreetMap extract -> SUMO network, with the paper's simplification."""

from __future__ import annotations

from pathlib import Path

from mtjax.files import atomic_write
from sumo_shell.tools import run_tool

__all__ = ["KEPT_HIGHWAY_TYPES", "import_osm"]

# The paper removes secondary (minor) roads; these OSM highway types are kept.
KEPT_HIGHWAY_TYPES: tuple[str, ...] = (
    "motorway", "motorway_link", "trunk", "trunk_link", "primary", "primary_link",
    "secondary", "secondary_link", "tertiary", "tertiary_link",
)  # fmt: skip


def netconvert_args(osm: Path, out: Path, *, keep: tuple[str, ...] = KEPT_HIGHWAY_TYPES) -> list[str]:
    """netconvert options: kept road types only, no turnarounds, guessed traffic
    lights, joined close junctions, largest connected part, ramps and roundabouts guessed."""
    return [
        "--osm-files", str(osm),
        "--output-file", str(out),
        "--keep-edges.by-type", ",".join(f"highway.{t}" for t in keep),
        "--no-turnarounds", "true",
        "--tls.guess", "true",
        "--tls.guess-signals", "true",
        "--tls.join", "true",
        "--junctions.join", "true",
        "--geometry.remove", "true",
        "--roundabouts.guess", "true",
        "--ramps.guess", "true",
        "--remove-edges.isolated", "true",
        "--keep-edges.components", "1",
        "--no-warnings", "true",
    ]  # fmt: skip


def known_highway_types() -> frozenset[str]:
    """The OSM ``highway`` types SUMO's netconvert type map knows (``data/typemap/osmNetconvert.typ.xml``);
    empty if that file cannot be read."""
    import xml.etree.ElementTree as ET

    from sumo_shell.tools import sumo_file

    try:
        root = ET.parse(sumo_file("data/typemap/osmNetconvert.typ.xml")).getroot()
    except (OSError, ET.ParseError, ValueError, FileNotFoundError):
        return frozenset()
    ids = (t.get("id") or "" for t in root.iter("type"))
    return frozenset(i[len("highway."):] for i in ids if i.startswith("highway.") and "|" not in i)


def import_osm(osm: str | Path, out: str | Path, *, keep: tuple[str, ...] = KEPT_HIGHWAY_TYPES) -> Path:
    """Runs netconvert on an ``.osm`` file; raises SumoToolError with netconvert's error."""
    osm, out = Path(osm), Path(out)
    if not osm.exists():
        raise FileNotFoundError(f"OSM file not found: {osm}")
    out.parent.mkdir(parents=True, exist_ok=True)
    suffix = ".net.xml.gz" if out.name.endswith(".gz") else ".net.xml"  # netconvert picks gzip by the name
    return atomic_write(out, lambda tmp: run_tool("netconvert", netconvert_args(osm, tmp, keep=keep)), suffix=suffix)
