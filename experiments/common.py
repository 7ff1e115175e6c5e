"""Shared CLI plumbing: one-line errors, network resolution, common flags."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from sumo_shell.network import NetworkError, RoadNetwork, load_network
from sumo_shell.scenarios import ScenarioError
from sumo_shell.tools import SumoToolError

USER_ERRORS = (NetworkError, ScenarioError, SumoToolError, FileNotFoundError, KeyError)


class CliError(Exception):
    """A bad command line or input; printed as one line, exit code 2."""


class OneLineParser(argparse.ArgumentParser):
    """argparse that reports errors as a single ``mtjax: error: ...`` line."""

    def error(self, message: str) -> None:  # noqa: D401 - argparse API
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise SystemExit(2)


def resolve_network(net: str | None) -> RoadNetwork:
    """``None`` or ``default`` -> the embedded default city; ``sumo:REL`` -> a network shipped with SUMO; else a path."""
    if net in (None, "", "default"):
        from sumo_shell.default_net import default_network

        return load_network(default_network())
    if net.startswith("sumo:"):
        from sumo_shell.tools import sumo_file

        return load_network(sumo_file(net[len("sumo:") :]))
    return load_network(Path(net))


def rate(text: str) -> float:
    """argparse type for a rate in [0, 1]."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (0.0 <= v <= 1.0):
        raise argparse.ArgumentTypeError(f"must be in [0, 1], got {v}")
    return v


def scenario_list(text: str) -> list[str]:
    """``--scenario`` value: a comma list of times of day, or ``all``; an unknown name is a CliError."""
    from sumo_shell.scenarios import TIMES_OF_DAY

    names = list(TIMES_OF_DAY) if text == "all" else [s.strip() for s in text.split(",") if s.strip()]
    for s in names:
        if s not in TIMES_OF_DAY:
            raise CliError(f"unknown scenario {s!r}; choose from {', '.join(TIMES_OF_DAY)} or 'all'")
    return names


def float_list(text: str, what: str) -> list[float]:
    """A comma list of numbers for flag ``--what``; anything else is a CliError."""
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise CliError(f"--{what} must be a comma list of numbers, got {text!r}") from None


def compilation_cache() -> None:
    """Jobs run in fresh processes: share compiled kernels through JAX's persistent cache."""
    import jax

    from sumo_shell.default_net import cache_dir

    jax.config.update("jax_compilation_cache_dir", str(cache_dir() / "jax"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)


def run_cli(fn, args: argparse.Namespace) -> int:
    """Runs a subcommand, turning known input errors into one line + exit 2."""
    try:
        return int(fn(args) or 0)
    except CliError as exc:
        sys.stderr.write(f"mtjax: error: {exc}\n")
        return 2
    except USER_ERRORS as exc:
        msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        sys.stderr.write(f"mtjax: error: {msg}\n")
        return 2
