"""One validation layer for every number a user gives: CLI flags and sweep TOML values alike.

A :class:`Number` says what a value may be (integer or real, finite, its
range); the same object is the ``type=`` of an argparse flag (one-line error,
exit 2, before anything runs) and checks a sweep file's value
(``Number.check``), so ``--steps 0`` and ``steps = 0`` fail with the same
words. :func:`number_list` and :func:`name_list` do the same for comma lists.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from typing import Callable, Sequence

__all__ = [
    "OneLineParser", "InvalidValue", "Number", "number_list", "name_list", "one_name", "nonempty_text",
    "SEED", "STEPS", "COUNT", "WORKERS", "RATE", "OPEN_RATE", "RV_RATE", "RADIUS_M", "DEMAND_SCALE", "WINDOW_S",
    "PERIOD_STEPS", "EPSILON", "RIDGE", "TIMEOUT_S", "SECONDS",
]  # fmt: skip


class OneLineParser(argparse.ArgumentParser):
    """argparse that reports errors as a single ``PROG: error: ...`` line (exit 2), without the usage block."""

    def error(self, message: str) -> None:  # noqa: D401 - argparse API
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        raise SystemExit(2)

    def parse_known_args(self, args=None, namespace=None):
        """As argparse's, but ``--flag=--`` is refused: Python 3.11's argparse drops the ``--`` and stores
        an empty list without calling the flag's type, so no rule would ever see the value."""
        for a in sys.argv[1:] if args is None else args:
            flag, eq, value = a.partition("=") if isinstance(a, str) else ("", "", "")
            if flag.startswith("--") and eq and value == "--":
                self.error(f"argument {flag}: expected one value, got '--'")
        return super().parse_known_args(args, namespace)


class InvalidValue(ValueError):
    """A value outside what its flag or key allows; the message names the rule and the value."""


@dataclass(frozen=True)
class Number:
    """A number's rule: integer or real, finite, within ``[lo, hi]`` (ends open where asked).

    Calling it parses a command-line string (argparse ``type=``); ``check``
    validates an already-typed value (a sweep file's).
    """

    integer: bool
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False

    def describe(self) -> str:
        kind = "an integer" if self.integer else "a finite number"
        if self.lo is not None and self.hi is not None:
            return f"{kind} in {'(' if self.lo_open else '['}{_fmt(self.lo)}, {_fmt(self.hi)}{')' if self.hi_open else ']'}"
        if self.lo is not None:
            return f"{kind} {'>' if self.lo_open else '>='} {_fmt(self.lo)}"
        if self.hi is not None:
            return f"{kind} {'<' if self.hi_open else '<='} {_fmt(self.hi)}"
        return kind

    def check(self, value: object) -> int | float:
        """Returns ``value`` as int/float, or raises :class:`InvalidValue`."""
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InvalidValue(f"must be {self.describe()}, got {value!r}")
        if self.integer and not isinstance(value, int):
            if not (isinstance(value, float) and math.isfinite(value) and value.is_integer()):
                raise InvalidValue(f"must be {self.describe()}, got {value!r}")
            value = int(value)
        if not self.integer:
            value = float(value)
            if not math.isfinite(value):
                raise InvalidValue(f"must be {self.describe()}, got {value!r}")
        if self.lo is not None and (value < self.lo or (self.lo_open and value == self.lo)):
            raise InvalidValue(f"must be {self.describe()}, got {value!r}")
        if self.hi is not None and (value > self.hi or (self.hi_open and value == self.hi)):
            raise InvalidValue(f"must be {self.describe()}, got {value!r}")
        return value

    def parse(self, text: str) -> int | float:
        """A command-line string -> the number; raises :class:`InvalidValue`."""
        s = text.strip()
        try:
            value: int | float = int(s) if self.integer else float(s)
        except ValueError:
            raise InvalidValue(f"must be {self.describe()}, got {text!r}") from None
        return self.check(value)

    def __call__(self, text: str) -> int | float:  # argparse type=
        try:
            return self.parse(text)
        except InvalidValue as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    @property
    def __name__(self) -> str:  # argparse names the type in some messages
        return "integer" if self.integer else "number"


def _fmt(x: float) -> str:
    return str(int(x)) if float(x).is_integer() else str(x)


def number_list(rule: Number, *, unique: bool = True) -> Callable[[str], list]:
    """argparse type for a non-empty comma list of numbers that each follow ``rule``.

    ``unique``: a repeat counts once (a grid); False keeps repeats (a cycle where they weigh).
    """

    def parse(text: str) -> list:
        items = [s for s in text.split(",") if s.strip()]
        if not items:
            raise argparse.ArgumentTypeError(f"must be a comma list of {rule.describe()}, got {text!r}")
        try:
            values = [rule.parse(s) for s in items]
            return list(dict.fromkeys(values)) if unique else values
        except InvalidValue as exc:
            raise argparse.ArgumentTypeError(f"each value {exc}") from None

    parse.__name__ = "list"
    return parse


def name_list(allowed: Sequence[str], *, what: str = "name", everything: str | None = "all") -> Callable[[str], list[str]]:
    """argparse type for a non-empty comma list of ``what`` names from ``allowed`` (``everything``: all of them;
    a repeat counts once)."""

    def parse(text: str) -> list[str]:
        if everything is not None and text.strip() == everything:
            return list(allowed)
        names = [s.strip() for s in text.split(",") if s.strip()]
        if not names:
            raise argparse.ArgumentTypeError(f"must name at least one of {', '.join(allowed)}, got {text!r}")
        for s in names:
            if s not in allowed:
                extra = f" or '{everything}'" if everything else ""
                raise argparse.ArgumentTypeError(f"unknown {what} {s!r}; choose from {', '.join(allowed)}{extra}")
        return list(dict.fromkeys(names))

    parse.__name__ = "list"
    return parse


def one_name(allowed: Sequence[str], *, what: str = "name") -> Callable[[str], str]:
    """argparse type for one ``what`` name from ``allowed``."""

    def parse(text: str) -> str:
        if text not in allowed:
            raise argparse.ArgumentTypeError(f"unknown {what} {text!r}; choose from {', '.join(allowed)}")
        return text

    parse.__name__ = what
    return parse


def nonempty_text(text: str) -> str:
    """argparse type for a string that must not be empty or blank (a path, an id)."""
    if not text.strip():
        raise argparse.ArgumentTypeError("must not be empty")
    if "\x00" in text:
        raise argparse.ArgumentTypeError("must not contain a NUL byte")
    return text


SEED = Number(True, 0, 2**31 - 1)  # SUMO's --seed is a C int
STEPS = Number(True, 1, 10_000_000)  # 1 s steps: about 116 days
COUNT = Number(True, 1, 100_000)  # runs, seeds, repeats
COUNT_OR_ZERO = Number(True, 0, 100_000)  # an optional count (0: none)
WORKERS = Number(True, 1, 1024)
RATE = Number(False, 0.0, 1.0)  # a probability
OPEN_RATE = Number(False, 0.0, 1.0, lo_open=True, hi_open=True)  # a target RV rate in (0, 1)
RV_RATE = Number(False, 0.0, 1.0, lo_open=True)  # an RV rate in (0, 1]
RADIUS_M = Number(False, 0.0, 10_000.0, lo_open=True)
DEMAND_SCALE = Number(False, 0.0, 100.0, lo_open=True)
WINDOW_S = Number(False, 0.0, 10_000_000.0, lo_open=True)
SECONDS = Number(False, 0.0, 10_000_000.0)
PERIOD_STEPS = Number(True, 1, 1_000_000)
EPSILON = Number(False, 0.0, 1e6, lo_open=True)  # an LDP epsilon
RIDGE = Number(False, 0.0, 1e6)
TIMEOUT_S = Number(False, 0.0, 10_000_000.0, lo_open=True)
SPEED_FACTOR_MAX = Number(False, 1.0, 2.0)  # a cutoff of SUMO's speed factor distribution (its own is 2)


def last_episode_seed_problem(seed: int, episodes: int) -> str | None:
    """Why episode seeds ``seed * 1000 + k``, ``k < episodes``, would not all fit SUMO's int, or None."""
    last = seed * 1000 + max(episodes, 1) - 1
    if last > 2**31 - 1:
        return (f"--seed {seed} with {episodes} episodes: the last episode seed {last} passes SUMO's 2147483647; "
                f"give a --seed of at most {max(0, (2**31 - max(episodes, 1)) // 1000)}")
    return None

