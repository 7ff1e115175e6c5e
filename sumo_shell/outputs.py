"""SUMO's own outputs of a run: tripinfo and per-step edgeData, and readers for them.

``native_outputs(folder)`` writes an additional file with two ``edgeData``
definitions (every vehicle; RVs only, ``vTypes="rv"``), both with
``period="1"``, and returns the SUMO options that turn them and
``tripinfo`` (with unfinished trips) on; pass them as
``SessionConfig.extra_args``. The files are written when the session closes.
The readers use ElementTree (no SUMO needed), so a test or a report can
recompute mtjax's metrics from SUMO's own bookkeeping.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["NativeOutputs", "native_outputs", "read_tripinfo", "read_edge_seconds", "OUTPUT_FILES"]

OUTPUT_FILES = ("tripinfo.xml", "edgedata_all.xml", "edgedata_rv.xml", "outputs.add.xml")


@dataclass(frozen=True)
class NativeOutputs:
    """Where one run's SUMO outputs go, and the options that produce them.

    Attributes:
      folder: the output folder.
      args: SUMO command-line options (for ``SessionConfig.extra_args``).
    """

    folder: Path
    args: tuple[str, ...]

    @property
    def tripinfo(self) -> Path:
        return self.folder / "tripinfo.xml"

    @property
    def edgedata_all(self) -> Path:
        return self.folder / "edgedata_all.xml"

    @property
    def edgedata_rv(self) -> Path:
        return self.folder / "edgedata_rv.xml"


def native_outputs(folder: str | Path, *, rv_type: str = "rv") -> NativeOutputs:
    """Writes ``folder/outputs.add.xml`` and returns the options for tripinfo + edgeData."""
    folder = Path(folder).resolve()
    folder.mkdir(parents=True, exist_ok=True)
    add = folder / "outputs.add.xml"
    add.write_text(
        "<additional>\n"
        f'    <edgeData id="all" file="{folder / "edgedata_all.xml"}" period="1" excludeEmpty="true"/>\n'
        f'    <edgeData id="rv" file="{folder / "edgedata_rv.xml"}" period="1" excludeEmpty="true" vTypes="{rv_type}"/>\n'
        "</additional>\n"
    )
    args = (
        "--tripinfo-output", str(folder / "tripinfo.xml"),
        "--tripinfo-output.write-unfinished", "true",
        "--additional-files", str(add),
    )  # fmt: skip
    return NativeOutputs(folder, args)


def read_tripinfo(path: str | Path) -> list[dict]:
    """One dict per ``<tripinfo>``: ``id``, ``vType``, ``depart`` (s), ``waitingTime`` (s), ``arrival`` (s, -1 unfinished)."""
    out = []
    for el in ET.parse(path).getroot().iter("tripinfo"):
        out.append({
            "id": el.get("id"),
            "vType": el.get("vType"),
            "depart": float(el.get("depart", "-1")),
            "waitingTime": float(el.get("waitingTime", "0")),
            "arrival": float(el.get("arrival", "-1")),
        })  # fmt: skip
    return out


def read_edge_seconds(path: str | Path, index: dict[str, int], n_segments: int) -> np.ndarray:
    """Per-segment ``sampledSeconds`` summed over every interval of an edgeData file.

    Args:
      path: an edgeData file.
      index: SUMO edge id -> segment index (``RoadNetwork.index``); other edges are skipped.
      n_segments: number of segments.

    Returns:
      ``(n_segments,) float64`` vehicle-seconds spent on each segment.
    """
    total = np.zeros(n_segments, np.float64)
    for el in ET.parse(path).getroot().iter("edge"):
        i = index.get(el.get("id"))
        if i is not None:
            total[i] += float(el.get("sampledSeconds", "0"))
    return total
