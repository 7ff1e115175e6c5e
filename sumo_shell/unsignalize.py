"""An unsignalized copy of a network: the controlled junctions run as priority junctions.

NoTL and the RL runs need the junctions that Stop/Go control takes over to
have no traffic lights at all (not all-green programs). netconvert's
``--tls.unset`` only acts while lights are being guessed, so this module
patches the loaded ``.net.xml`` instead: a node file giving each junction
``type="priority"`` is applied with ``netconvert -s NET -n PATCH.nod.xml``
(SUMO's documented way to modify a loaded network). Junction and edge ids
are kept, the junction's ``tlLogic`` disappears, and SUMO recomputes the
right-of-way (``<request>`` rows) for priority operation. Junctions that are
not controlled (5+ legs, say) keep their signals.
"""

from __future__ import annotations

import hashlib
import os
import tempfile
from dataclasses import replace
from pathlib import Path
from typing import Iterable
from xml.sax.saxutils import quoteattr

from mtjax.files import atomic_write
from sumo_shell.default_net import cache_dir
from sumo_shell.junctions import JunctionLayout, load_junctions
from sumo_shell.network import RoadNetwork, load_network
from sumo_shell.tools import run_tool, sumo_versions

__all__ = ["unsignalized_net_path", "unsignalized", "UnknownJunctionError"]


def unsignalized_net_path(net_path: str | Path, junction_ids: Iterable[str], *, cache: Path | None = None) -> Path:
    """Path of ``net_path`` with ``junction_ids`` turned into priority junctions (cached by content).

    Raises:
      SumoToolError: netconvert rejected the network or an id.
    """
    src = Path(net_path)
    ids = sorted(set(junction_ids))
    h = hashlib.sha256(src.read_bytes())
    h.update("\0".join(ids).encode())
    h.update(f"\0sumo {sumo_versions().tools}".encode())  # netconvert's output is its release's
    folder = (cache or cache_dir()) / "unsignalized"
    folder.mkdir(parents=True, exist_ok=True)
    stem = src.name.split(".")[0]
    target = folder / f"{stem}_{h.hexdigest()[:12]}.net.xml"
    if target.exists():
        return target
    with tempfile.TemporaryDirectory(dir=folder) as tmp:
        patch = Path(tmp) / "priority.nod.xml"
        rows = "".join(f'  <node id={quoteattr(i)} type="priority"/>\n' for i in ids)
        patch.write_text(f"<nodes>\n{rows}</nodes>\n")
        out = Path(tmp) / "out.net.xml"
        run_tool("netconvert", ["-s", str(src), "-n", str(patch), "-o", str(out), "--no-warnings", "true"])
        atomic_write(target, lambda part: os.replace(out, part))
    return target


class UnknownJunctionError(ValueError):
    """A junction id given to keep its lights is not an RV-controllable junction of the network."""


def unsignalized(
    net: RoadNetwork, *, cache: Path | None = None, keep_lights: Iterable[str] = ()
) -> tuple[RoadNetwork, JunctionLayout]:
    """The unsignalized network and the layout of its RV-controlled junctions.

    The candidates are the 3-/4-way signalized junctions of ``net``
    (``load_junctions``); on the converted network they are priority junctions
    with SUMO's priority right-of-way. The layout's ``uncontrolled`` keeps the
    reasons for the signalized junctions left out (they keep their lights).
    ``keep_lights`` names candidates that keep their signals (the hybrid
    selection); an id that is not a candidate raises ``UnknownJunctionError``.
    """
    original = load_junctions(net.path)
    keep = set(keep_lights)
    candidates = {j.id for j in original.controlled}
    unknown = sorted(keep - candidates)
    if unknown:
        raise UnknownJunctionError(
            f"{net.path.name}: {len(unknown)} junction(s) to keep lit are not RV-controllable junctions: {', '.join(unknown[:3])}"
        )
    ids = [j.id for j in original.controlled if j.id not in keep]
    kept = {i: "keeps its lights (hybrid selection)" for i in sorted(keep)}
    if not ids:
        return net, replace(original, controlled=(), uncontrolled={**original.uncontrolled, **kept})
    path = unsignalized_net_path(net.path, ids, cache=cache)
    layout = load_junctions(path, only=ids)
    merged = replace(layout, uncontrolled={**original.uncontrolled, **layout.uncontrolled, **kept})
    return load_network(path), merged
