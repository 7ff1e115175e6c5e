"""Input files opened and checked against the network before any job starts.

A forecaster, a checkpoint or a dataset that is unreadable, of another kind,
or made for another network fails here with one line (exit 2), not inside a
worker after the first jobs ran.
"""

from __future__ import annotations

from pathlib import Path

from experiments.common import CliError
from mtjax.files import file_sha256

__all__ = ["check_forecaster", "check_checkpoint", "forecaster_identity"]


def check_forecaster(path: str | None, net, *, flag: str = "--forecaster") -> str | None:
    """Loads the propagation parameters at ``path`` and their prior against ``net``'s graph; returns the resolved path (None: none)."""
    if not path:
        return None
    from mtjax.forecast import propagation

    p = Path(path)
    if not p.is_file():
        raise CliError(f"{flag}: forecaster file not found: {path}")
    from experiments.forecast_cmds import load_prior

    try:
        propagation.load(p, net.graph)
        load_prior(p, net.graph.n_segments)
    except ValueError as exc:
        raise CliError(f"{flag}: {exc}") from None
    return str(p.resolve())


def forecaster_identity(path: str | None) -> dict:
    """What identifies a forecaster in a configuration: the content of its parameter and prior files."""
    if not path:
        return {}
    from experiments.forecast_cmds import prior_path

    prior = prior_path(path)
    return {"forecaster_sha256": file_sha256(path), "prior_sha256": file_sha256(prior) if prior.exists() else None}


def check_checkpoint(path: str, *, flag: str = "--checkpoint"):
    """Loads a Stop/Go checkpoint; a missing or malformed one is a CliError naming the flag."""
    from mtjax.intersection import checkpoint as ckpt

    try:
        return ckpt.load(path)
    except ckpt.CheckpointError as exc:
        raise CliError(f"{flag}: {exc}") from None
