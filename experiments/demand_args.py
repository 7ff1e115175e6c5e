"""The demand options every simulation command shares: ``--scenario`` or a user's ``--routes`` / ``--sumocfg``."""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

from experiments.common import CliError, scenario_list
from experiments.validate import RATE, SECONDS, nonempty_text, one_name
from sumo_shell.demand import RV_PARAMS, DemandError, UserDemand, check_demand, read_sumocfg

__all__ = ["add_demand_arguments", "user_demand", "check_against", "window_steps", "scenario_names"]


def _types(text: str) -> tuple[str, ...]:
    names = tuple(t.strip() for t in text.split(",") if t.strip())
    if not names:
        raise argparse.ArgumentTypeError("must name at least one vehicle type")
    return names


def add_demand_arguments(p: argparse.ArgumentParser) -> None:
    """``--routes``, ``--sumocfg``, ``--begin``, ``--end``, ``--rv-share``, ``--rv-types``, ``--rv-params``."""
    g = p.add_argument_group("a user's own demand (instead of --scenario; docs/usage.md)")
    g.add_argument("--routes", type=nonempty_text, default=None, metavar="FILE[,FILE]",
                   help="SUMO route file(s) with <vehicle>, <trip>, <flow> (.rou.xml, .gz too)")  # fmt: skip
    g.add_argument("--sumocfg", type=nonempty_text, default=None, metavar="FILE",
                   help="a .sumocfg: its route and additional files, its begin/end, and its net-file unless --net is given")
    g.add_argument("--begin", type=SECONDS, default=None, help="start of the simulated window, s (default 0)")
    g.add_argument("--end", type=SECONDS, default=None, help="end of the window, s (sets the steps to end - begin)")
    g.add_argument("--rv-share", type=RATE, default=None,
                   help="each passenger car is an RV with this probability (a seeded draw per vehicle id, the same for "
                   "every method); default: the command's RV rate")  # fmt: skip
    g.add_argument("--rv-types", type=_types, default=None, metavar="T1,T2",
                   help="vehicle types of the files that are RVs as they are")
    g.add_argument("--rv-params", type=one_name(RV_PARAMS, what="--rv-params"), default="keep",
                   help="keep (default: drawn RVs keep their type's car-following parameters) or mtjax (they drive "
                   "with mtjax's RV model, Krauss sigma 0)")  # fmt: skip


def user_demand(args: argparse.Namespace) -> tuple[str, UserDemand | None]:
    """``(the network to load, the user's demand or None)``; conflicting or bad options are a CliError.

    The network is ``--net``, or a sumocfg's own net-file when ``--net`` is not given. Check
    the demand's files against it with :func:`check_against` before anything runs.
    """
    net = getattr(args, "net", "default")
    routes, sumocfg = getattr(args, "routes", None), getattr(args, "sumocfg", None)
    if routes and sumocfg:
        raise CliError("give --routes or --sumocfg, not both")
    if not routes and not sumocfg:
        for flag in ("begin", "end", "rv_share", "rv_types"):
            if getattr(args, flag, None) is not None:
                raise CliError(f"--{flag.replace('_', '-')} needs a user's demand (--routes or --sumocfg)")
        return net, None
    if getattr(args, "scenario", None) is not None:
        raise CliError("give --scenario or a user's demand (--routes / --sumocfg), not both")
    try:
        if sumocfg:
            cfg_net, demand = read_sumocfg(sumocfg)
            if cfg_net is not None and net in (None, "default"):
                net = str(cfg_net)
        else:
            files = tuple(str(Path(f.strip()).resolve()) for f in routes.split(",") if f.strip())
            demand = UserDemand(files)
        begin = args.begin if args.begin is not None else demand.begin_s
        end = args.end if args.end is not None else demand.end_s
        demand = replace(demand, begin_s=float(begin), end_s=None if end is None else float(end),
                         rv_types=tuple(args.rv_types or ()), rv_params=args.rv_params)  # fmt: skip
    except DemandError as exc:
        raise CliError(str(exc)) from None
    return net, demand


def check_against(demand: UserDemand | None, net, steps: int | None = None) -> None:
    """Reads the demand's files against the loaded network; a problem is a one-line CliError.

    With ``steps`` (the run's window, from ``--begin``), a demand none of whose vehicles departs inside
    the window is refused too: every metric of such a run would read 0 (nothing drove), not a result.
    """
    if demand is None:
        return
    try:
        found = check_demand(demand, net)
    except DemandError as exc:
        raise CliError(str(exc)) from None
    end = demand.begin_s + steps if steps is not None else None
    if end is not None and found.first_depart_s is not None and found.first_depart_s >= end:
        raise CliError(f"no vehicle of the demand departs in the simulated window {demand.begin_s:g}-{end:g} s "
                       f"(the first at {found.first_depart_s:g} s); give a longer --steps or an earlier --begin")  # fmt: skip


def window_steps(demand: UserDemand | None, steps: int) -> int:
    """Steps to simulate: ``--end - --begin`` when the demand has an end, else ``steps``."""
    if demand is not None and demand.end_s is not None:
        return max(1, int(round(demand.end_s - demand.begin_s)))
    return steps


def scenario_names(args: argparse.Namespace, default: str) -> list[str]:
    """``--scenario`` as a list (its default when not given)."""
    value = getattr(args, "scenario", None)
    if value is None:
        return scenario_list(default)
    return list(value) if isinstance(value, (list, tuple)) else [value]
