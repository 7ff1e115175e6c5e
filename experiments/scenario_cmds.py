"""``mtjax scenario build``."""

from __future__ import annotations

import argparse
import json

from experiments.common import rate, resolve_network
from sumo_shell.scenarios import TIMES_OF_DAY, build_scenario, scenario_config


def add_build_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--net", default="default", help="SUMO network; default: the embedded city")
    p.add_argument("--scenario", required=True, help=f"time of day: {', '.join(TIMES_OF_DAY)}")
    p.add_argument("--spawn-rv-rate", type=rate, default=0.55, help="RV probability at spawn (default 0.55)")
    p.add_argument("--low-rv-rate", type=rate, default=0.20, help="RV probability at low-RV spawns (default 0.20)")
    p.add_argument(
        "--low-rv-spawns",
        default=None,
        help="comma-separated edge ids of low-RV spawn segments (default: chosen per network, keeping RVs in surplus)",
    )
    p.add_argument("--demand-scale", type=float, default=1.0, help="multiplies all inflows (default 1)")
    p.add_argument("--window", type=float, default=1000.0, help="departure window, s (default 1000)")
    p.add_argument("--seed", type=int, default=0, help="demand seed (default 0)")
    p.add_argument("--out", required=True, help="output folder for .rou.xml and .sumocfg")


def build(args: argparse.Namespace) -> int:
    net = resolve_network(args.net)
    low = tuple(e for e in args.low_rv_spawns.split(",") if e) if args.low_rv_spawns else ()
    cfg = scenario_config(
        args.scenario,
        spawn_rv_rate=args.spawn_rv_rate,
        low_rv_rate=args.low_rv_rate,
        low_rv_spawns=low,
        demand_scale=args.demand_scale,
        departure_window_s=args.window,
        seed=args.seed,
    )
    built = build_scenario(net, cfg, args.out)
    print(f"wrote {built.sumocfg}")
    print(
        f"{built.n_vehicles} vehicles ({built.n_rv} RV, expected network RV share {built.expected_rv_share:.3f}); "
        f"low-RV spawns: {', '.join(built.low_rv_spawns) or 'none'}"
    )
    print(
        f"{built.pairs} spawn/sink pairs: {built.dropped_unreachable} unreachable and "
        f"{built.dropped_not_in_graph} through connections cars may not use were dropped"
    )
    (built.sumocfg.parent / f"{cfg.name}.scenario.json").write_text(json.dumps(built.info(), indent=2, sort_keys=True) + "\n")
    return 0
