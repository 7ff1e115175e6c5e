"""``mtjax net info`` and ``mtjax net import-osm``."""

from __future__ import annotations

import argparse
import json
import os
import shutil
import tempfile
from pathlib import Path

from experiments.common import CliError, add_overwrite, resolve_network
from experiments.validate import nonempty_text
from experiments.outdir import claim_file
from sumo_shell.network import NetworkError, load_network
from sumo_shell.osm import KEPT_HIGHWAY_TYPES, import_osm, known_highway_types


def add_info_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("net", help="SUMO network (.net.xml or .net.xml.gz), or 'default'")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def info(args: argparse.Namespace) -> int:
    s = resolve_network(args.net).summary()
    if args.json:
        print(json.dumps(s))
        return 0
    print(f"network           {s['network']}")
    print(f"road segments     {s['segments']} (passenger-car edges)")
    print(f"arcs              {s['arcs']} (segment-to-segment connections, no U-turns)")
    print(f"road length       {s['road_km']:.1f} km")
    print(f"junctions         {s['junctions']}: " + ", ".join(f"{k} {v}" for k, v in s["junction_types"].items()))
    legs = s["junction_legs"]
    print(f"junction legs     2-way {legs['2-way']}, 3-way {legs['3-way']}, 4-way {legs['4-way']}, other {legs['other']}")
    print(f"border segments   {s['border_segments']} ({s['spawn_segments']} spawn, {s['sink_segments']} sink)")
    print(f"dropped links     {s['dropped_connections']} connections not open to passenger cars")
    return 0


def add_import_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("osm", help="OpenStreetMap extract (.osm or .osm.gz)")
    p.add_argument("--out", type=nonempty_text, help="output network (default: next to the input, .net.xml)")
    p.add_argument(
        "--keep",
        default=",".join(KEPT_HIGHWAY_TYPES),
        help="comma-separated OSM highway types to keep (default: motorway..tertiary and their links)",
    )
    add_overwrite(p)


def import_cmd(args: argparse.Namespace) -> int:
    osm = Path(args.osm)
    out = Path(args.out) if args.out else osm.with_name(osm.name.split(".")[0] + ".net.xml")
    keep = tuple(t.strip() for t in args.keep.split(",") if t.strip())
    if not keep:
        raise CliError("--keep names no highway type")
    known = known_highway_types()
    unknown = [t for t in keep if known and t not in known]
    if unknown:
        raise CliError(f"--keep {unknown[0]!r} is not an OSM highway type SUMO's type map knows "
                       f"(known: {', '.join(sorted(known)[:12])}, ...)")
    if not osm.is_file():
        raise CliError(f"OpenStreetMap file not found: {osm}")
    claim_file(out, overwrite=args.overwrite)
    # Imported and checked in a scratch folder beside --out, moved into place only when it loads as a road
    # network: a failed import leaves nothing behind (and so does not block the next try).
    made = [p for p in (out.parent, *out.parent.parents) if not p.exists()]
    out.parent.mkdir(parents=True, exist_ok=True)
    scratch = Path(tempfile.mkdtemp(prefix=".mtjax_import_", dir=out.parent))
    try:
        part = import_osm(osm, scratch / out.name, keep=keep)
        try:
            s = load_network(part).summary()
        except NetworkError as exc:  # named as the user's --out, not the scratch file
            raise CliError(f"{out} (imported from {osm}): {str(exc).replace(str(part) + ': ', '')}") from None
        os.replace(part, out)
    except BaseException:
        shutil.rmtree(scratch, ignore_errors=True)
        for p in made:  # the folders this command created, innermost first
            try:
                p.rmdir()
            except OSError:
                break
        raise
    shutil.rmtree(scratch, ignore_errors=True)
    s["network"] = str(out)
    print(f"wrote {out}: {s['segments']} segments, {s['arcs']} arcs, {s['road_km']:.1f} km, {s['border_segments']} border segments")
    return 0
