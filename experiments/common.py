"""Shared CLI plumbing: one-line errors, network resolution, common flags."""

from __future__ import annotations

import argparse
import contextlib
import os
import signal
import sys
import threading
from pathlib import Path


from experiments.validate import OneLineParser, name_list
from sumo_shell.demand import DemandError
from sumo_shell.network import NetworkError, RoadNetwork, load_network
from sumo_shell.scenarios import ScenarioError
from sumo_shell.tools import SumoToolError

__all__ = ["CliError", "OneLineParser", "USER_ERRORS", "resolve_network", "scenario_list", "scenarios_arg",
           "add_overwrite", "compilation_cache", "run_cli", "is_default_net", "demand_scale_for", "DEMAND_SCALE_HELP"]  # fmt: skip

USER_ERRORS = (NetworkError, ScenarioError, SumoToolError, DemandError, FileNotFoundError, KeyError)


class CliError(Exception):
    """A bad command line or input; printed as one line, exit code 2."""


def resolve_network(net: str | None) -> RoadNetwork:
    """``None`` or ``default`` -> the embedded default city; ``sumo:REL`` -> a network shipped with SUMO; else a path."""
    if is_default_net(net):
        from sumo_shell.default_net import default_network

        return load_network(default_network())
    if net.startswith("sumo:"):
        from sumo_shell.tools import sumo_file

        return load_network(sumo_file(net[len("sumo:") :]))
    return load_network(Path(net))


def scenario_list(text: str) -> list[str]:
    """``--scenario`` value: a comma list of times of day, or ``all``; an unknown name is a CliError."""
    from sumo_shell.scenarios import TIMES_OF_DAY

    try:
        return name_list(tuple(TIMES_OF_DAY), what="scenario")(text)
    except argparse.ArgumentTypeError as exc:
        raise CliError(f"--scenario: {exc}") from None


def scenarios_arg(text: str) -> list[str]:
    """argparse type of ``--scenario`` lists (times of day, or ``all``)."""
    from sumo_shell.scenarios import TIMES_OF_DAY

    return name_list(tuple(TIMES_OF_DAY), what="scenario")(text)


def is_default_net(label: str | None) -> bool:
    """Whether a ``--net`` value names the embedded city."""
    return label in (None, "", "default")


def demand_scale_for(label: str | None, given: float | None) -> float:
    """``--demand-scale`` as given, else the network's own: the embedded city's calibrated scale, 1 elsewhere."""
    if given is not None:
        return float(given)
    from sumo_shell.default_net import EMBEDDED_DEMAND_SCALE

    return EMBEDDED_DEMAND_SCALE if is_default_net(label) else 1.0


DEMAND_SCALE_HELP = "multiplies every inflow of a generated scenario (default: 0.45 on the embedded city, calibrated; 1 elsewhere)"


def add_overwrite(p: argparse.ArgumentParser) -> None:
    """The ``--overwrite`` flag of every command that writes (see ``experiments.outdir``)."""
    p.add_argument("--overwrite", action="store_true",
                   help="replace an existing output that is not this configuration's (only mtjax's own files are removed)")  # fmt: skip


def compilation_cache() -> None:
    """Jobs run in fresh processes: share compiled kernels through JAX's persistent cache."""
    import jax

    from sumo_shell.default_net import cache_dir

    jax.config.update("jax_compilation_cache_dir", str(cache_dir() / "jax"))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)


class Terminated(SystemExit):
    """SIGTERM arrived: raised in the main thread so that ``finally`` blocks and context managers run."""


def _on_sigterm(signum, frame) -> None:
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # a second SIGTERM must not cut the clean-up short
    raise Terminated(128 + signum)


@contextlib.contextmanager
def on_sigterm_clean_up(prog: str = "mtjax"):
    """While inside, a SIGTERM (``kill``, a batch scheduler's time limit) ends the command as Ctrl-C does:
    ``finally`` blocks run (temporary folders, a claimed output folder that holds nothing yet), then one
    line and exit 143 (Python's default would exit without any clean-up). Set only in the main thread and
    where nobody else handles SIGTERM; the default is restored on the way out."""
    handle = threading.current_thread() is threading.main_thread() and signal.getsignal(signal.SIGTERM) == signal.SIG_DFL
    if handle:
        signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        yield
    except Terminated:  # a SystemExit of code 143: the process ends with it unless a caller returns it
        sys.stderr.write(f"{prog}: terminated (SIGTERM)\n")
        raise
    finally:
        if handle:
            signal.signal(signal.SIGTERM, signal.SIG_DFL)


def run_cli(fn, args: argparse.Namespace) -> int:
    """Runs a subcommand, turning known input errors into one line + exit 2 (and a SIGTERM into exit 143,
    after clean-up: :func:`on_sigterm_clean_up`)."""
    try:
        with on_sigterm_clean_up():
            return int(fn(args) or 0)
    except Terminated as exc:
        return int(exc.code)
    except BrokenPipeError:  # the reader went away (`mtjax net info NET --json | head -c 100`): as a shell tool ends
        try:
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at interpreter exit
        except OSError:
            pass
        return 128 + signal.SIGPIPE
    except CliError as exc:
        sys.stderr.write(f"mtjax: error: {exc}\n")
        return 2
    except USER_ERRORS as exc:
        msg = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        sys.stderr.write(f"mtjax: error: {msg}\n")
        return 2
