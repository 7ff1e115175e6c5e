"""``mtjax-bench``: the benchmark command line (one subcommand per benchmark).

Subcommands register themselves in :func:`build_parser`; each module exposes
``add_arguments(parser)`` and ``main_from_args(args) -> int``. Exit codes: 0
success, 1 every model/benchmark failed, 2 bad input (one line on stderr).
"""

from __future__ import annotations

import argparse
import sys
from typing import Sequence

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    """The ``mtjax-bench`` parser with all subcommands."""
    from benchmarks import forecast
    from experiments.validate import OneLineParser

    parser = OneLineParser(prog="mtjax-bench", description="mtjax benchmarks")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True, parser_class=OneLineParser)
    fp = sub.add_parser(
        "forecast",
        help="forecasting benchmark (CONST, VAR, DCRNN, graph propagation)",
        description="Fit forecasting models on a dataset's training runs and score rolling windows "
        "over its test runs (MAE, RMSE, MAPE per horizon). See docs/forecasting.md.",
    )
    forecast.add_arguments(fp)
    fp.set_defaults(func=forecast.main_from_args)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``mtjax-bench`` console script; returns the exit code."""
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # --help (0) or a bad flag (2, one line already on stderr)
        return int(exc.code or 0) if not isinstance(exc.code, str) else 2
    from experiments.common import on_sigterm_clean_up

    with on_sigterm_clean_up(prog="mtjax-bench"):
        return int(args.func(args))


if __name__ == "__main__":
    sys.exit(main())
