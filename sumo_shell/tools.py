"""Locating SUMO's binaries from the eclipse-sumo wheel (no SUMO_HOME hacks needed)."""

from __future__ import annotations

import functools
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import NamedTuple

__all__ = ["sumo_home", "sumo_file", "binary", "run_tool", "SumoToolError", "SumoVersions", "sumo_versions",
           "note_mixed_sumo"]


class SumoToolError(RuntimeError):
    """A SUMO command-line tool failed; the message holds its last stderr line."""


def sumo_home() -> Path:
    """Returns the SUMO installation of the eclipse-sumo wheel and exports SUMO_HOME.

    Called when a tool or a simulation starts (never at import time), so SUMO
    does not warn about a missing SUMO_HOME.
    """
    try:
        import sumo  # the eclipse-sumo wheel; importing it sets SUMO_HOME if unset
    except ImportError:  # pragma: no cover - depends on the install
        home = os.environ.get("SUMO_HOME")
        if not home:
            raise SumoToolError("SUMO not found: install the eclipse-sumo wheel (pip install eclipse-sumo)")
        return Path(home)
    os.environ.setdefault("SUMO_HOME", sumo.SUMO_HOME)
    return Path(sumo.SUMO_HOME)


def binary(name: str) -> str:
    """Path of a SUMO binary such as ``sumo``, ``netconvert`` or ``duarouter``."""
    candidate = sumo_home() / "bin" / name
    if candidate.exists():
        return str(candidate)
    found = shutil.which(name)
    if found is None:
        raise SumoToolError(f"SUMO binary {name!r} not found")
    return found


def run_tool(name: str, args: list[str], *, cwd: str | Path | None = None) -> subprocess.CompletedProcess:
    """Runs a SUMO tool, raising SumoToolError with its error line on failure."""
    proc = subprocess.run([binary(name), *args], cwd=cwd, capture_output=True, text=True)
    if proc.returncode < 0 or proc.returncode in (134, 139):  # killed by a signal (segfault, abort): SUMO's own crash
        import signal

        sig = -proc.returncode if proc.returncode < 0 else proc.returncode - 128
        raise SumoToolError(f"{name} crashed ({signal.Signals(sig).name}) on {' '.join(Path(a).name for a in args[:4])}; "
                            "a SUMO bug with this input, not a setting mtjax can change")  # fmt: skip
    if proc.returncode != 0:
        lines = [ln for ln in (proc.stderr or proc.stdout).splitlines() if ln.strip()]
        errs = [ln for ln in lines if ln.startswith("Error")] or lines or ["(no output)"]
        raise SumoToolError(f"{name} failed: {errs[0]}")
    return proc


def sumo_file(relative: str) -> Path:
    """A file shipped inside the SUMO installation (``SUMO_HOME``), e.g. ``tools/game/DRT/osm.net.xml``.

    Raises:
      FileNotFoundError: naming the path looked for.
    """
    path = sumo_home() / relative
    if not path.exists():
        raise FileNotFoundError(f"no file {relative!r} in the SUMO installation ({sumo_home()})")
    return path


class SumoVersions(NamedTuple):
    """SUMO releases in use: ``libsumo`` simulates the runs, ``tools`` (the ``sumo`` binary of the
    eclipse-sumo wheel) is the release of netconvert, duarouter and the bare ``sumo`` the benchmarks
    compare against. Results depend on the release; ``pyproject.toml`` pins one for all of them."""

    libsumo: str
    tools: str

    @property
    def match(self) -> bool:
        return self.libsumo == self.tools


@functools.lru_cache(maxsize=1)
def sumo_versions() -> SumoVersions:
    """The installed releases, e.g. ``SumoVersions("1.28.0", "1.28.0")`` (``"unknown"`` where one cannot tell)."""
    sumo_home()  # SUMO_HOME from the eclipse-sumo wheel before libsumo's import can set it elsewhere
    try:
        import libsumo

        lib = str(libsumo.getVersion()[1]).split()[-1]
    except Exception:  # pragma: no cover - depends on the install
        lib = "unknown"
    try:
        out = subprocess.run([binary("sumo"), "--version"], capture_output=True, text=True, timeout=60).stdout
        tools = out.splitlines()[0].split()[-1] if out.strip() else "unknown"
    except (OSError, SumoToolError, subprocess.TimeoutExpired):  # pragma: no cover - depends on the install
        tools = "unknown"
    return SumoVersions(lib, tools)


@functools.lru_cache(maxsize=1)
def note_mixed_sumo() -> SumoVersions:
    """Says once per process, on stderr, when libsumo and the SUMO tools are different releases."""
    v = sumo_versions()
    if not v.match:
        sys.stderr.write(f"mtjax: note: libsumo is SUMO {v.libsumo} but the SUMO tools are {v.tools}: networks and "
                         f"demand are built by one release and simulated by another (pip install "
                         f"eclipse-sumo=={v.libsumo} matches them)\n")
    return v
