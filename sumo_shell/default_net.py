"""The embedded default network: a small deterministic city made by ``netgenerate``.

A random planar grid (seeded) with 3-way and 4-way junctions, no turnarounds,
one- and two-lane roads (the two-lane ones act as arterials) and traffic lights
guessed at busy junctions so the TL baseline exists. It is generated once per
SUMO release into a cache folder (``$MTJAX_CACHE`` or ``~/.cache/mtjax``,
``sumo-<release>/``) and reused.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from mtjax.files import atomic_write
from sumo_shell.tools import run_tool, sumo_versions

__all__ = ["DefaultNetConfig", "cache_dir", "default_network", "EMBEDDED_DEMAND_SCALE"]

# The embedded city's demand: every generated scenario on it runs at this scale unless a command's
# --demand-scale says otherwise (recorded in every job). Calibrated so its evening rush is busy but not
# congested: at 0.45 (seeds 0-2, 1000 s, RV rate 0.6) the lights give 58.1 s average waiting in the
# evening, 46.5 s in the morning, 41.8 s at night, with about 2 vehicles waiting to be inserted; at 1.0
# the evening waited 121 s with 400 vehicles backed up at the spawns, at 0.65 104 s and 138.
EMBEDDED_DEMAND_SCALE = 0.45


@dataclass(frozen=True)
class DefaultNetConfig:
    """Options of the generated city (all passed to ``netgenerate --rand``)."""

    seed: int = 7
    junctions: int = 70  # rand.iterations: number of junction insertion steps
    min_edge_m: float = 160.0
    max_edge_m: float = 260.0
    p_3way: float = 3.0  # relative weight of junctions with at most 3 neighbours
    p_4way: float = 6.0  # relative weight of junctions with at most 4 neighbours
    connectivity: float = 0.95
    max_lanes: int = 2  # lane numbers drawn from 1..max_lanes
    speed_ms: float = 13.89
    tls_threshold_kmh: float = 80.0  # tls.guess.threshold: sum of incoming lane speeds

    def tag(self) -> str:
        return f"city_s{self.seed}_j{self.junctions}"

    def args(self) -> list[str]:
        return [
            "--rand", "--rand.grid",
            "--rand.iterations", str(self.junctions),
            "--rand.min-distance", str(self.min_edge_m),
            "--rand.max-distance", str(self.max_edge_m),
            "--rand.neighbor-dist1", "0", "--rand.neighbor-dist2", "0",
            "--rand.neighbor-dist3", str(self.p_3way), "--rand.neighbor-dist4", str(self.p_4way),
            "--rand.neighbor-dist5", "0", "--rand.neighbor-dist6", "0",
            "--rand.connectivity", str(self.connectivity),
            "--seed", str(self.seed),
            "--no-turnarounds", "true",
            "--tls.guess", "true", "--tls.guess.threshold", str(self.tls_threshold_kmh),
            "--default.lanenumber", str(self.max_lanes), "--random-lanenumber",
            "--default.speed", str(self.speed_ms),
            "--default.junctions.keep-clear", "true",
        ]  # fmt: skip


def cache_dir() -> Path:
    """Cache folder for generated networks: ``$MTJAX_CACHE`` or ``~/.cache/mtjax``."""
    root = os.environ.get("MTJAX_CACHE") or Path.home() / ".cache" / "mtjax"
    path = Path(root)
    path.mkdir(parents=True, exist_ok=True)
    return path


def _strip_header_comment(path: Path) -> None:
    """Drops the generator's comment (it holds a timestamp), so the bytes are reproducible."""
    text = path.read_text()
    start = text.find("<!--")
    end = text.find("-->", start)
    if start != -1 and end != -1 and start < text.find("<net"):
        text = text[:start] + text[end + 3 :].lstrip("\n")
    path.write_text(text)


def default_network(config: DefaultNetConfig = DefaultNetConfig(), *, cache: Path | None = None) -> Path:
    """Path of the default network, generating it atomically on first use."""
    # One folder per SUMO release: netgenerate's output is that release's (the name stays the report's label).
    folder = (cache or cache_dir()) / f"sumo-{sumo_versions().tools}"
    target = folder / f"{config.tag()}.net.xml"
    if target.exists():
        return target
    folder.mkdir(parents=True, exist_ok=True)

    def generate(tmp: Path) -> None:
        run_tool("netgenerate", [*config.args(), "--output-file", str(tmp), "--no-warnings", "true"])
        _strip_header_comment(tmp)

    return atomic_write(target, generate, suffix=".net.xml")
