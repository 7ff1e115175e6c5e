"""Locating SUMO's binaries from the eclipse-sumo wheel (no SUMO_HOME hacks needed)."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

__all__ = ["sumo_home", "sumo_file", "binary", "run_tool", "SumoToolError"]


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
