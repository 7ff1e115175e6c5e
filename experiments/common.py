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
