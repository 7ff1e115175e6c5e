"""``mtjax scenario build``."""

from __future__ import annotations

import argparse

from experiments.common import DEMAND_SCALE_HELP, CliError, add_overwrite, demand_scale_for, resolve_network
from experiments.outdir import claim_folder, config_of
from experiments.results import write_json_atomic
from experiments.validate import DEMAND_SCALE, RATE, SEED, WINDOW_S, one_name, nonempty_text
from sumo_shell.scenarios import TIMES_OF_DAY, build_scenario, scenario_config


def add_build_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--net", default="default", help="SUMO network; default: the embedded city")
    p.add_argument("--scenario", required=True, type=one_name(tuple(TIMES_OF_DAY), what="scenario"),
                   help=f"time of day: {', '.join(TIMES_OF_DAY)}")
    p.add_argument("--spawn-rv-rate", type=RATE, default=0.55, help="RV probability at spawn (default 0.55)")
    p.add_argument("--low-rv-rate", type=RATE, default=0.20, help="RV probability at low-RV spawns (default 0.20)")
    p.add_argument(
        "--low-rv-spawns",
        default=None,
        help="comma-separated edge ids of low-RV spawn segments (default: chosen per network, keeping RVs in surplus)",
    )
    p.add_argument("--demand-scale", type=DEMAND_SCALE, default=None, help=DEMAND_SCALE_HELP)
    p.add_argument("--window", type=WINDOW_S, default=1000.0, help="departure window, s (default 1000)")
    p.add_argument("--seed", type=SEED, default=0, help="demand seed (default 0)")
    p.add_argument("--out", type=nonempty_text, required=True, help="output folder for .rou.xml and .sumocfg")
    add_overwrite(p)


def build(args: argparse.Namespace) -> int:
    net = resolve_network(args.net)
    low = tuple(e.strip() for e in args.low_rv_spawns.split(",") if e.strip()) if args.low_rv_spawns is not None else ()
    if args.low_rv_spawns is not None and not low:  # "" or ",": not the default chosen per network, silently
        raise CliError(f"--low-rv-spawns {args.low_rv_spawns!r} names no edge id; leave it out for the default")
    cfg = scenario_config(
        args.scenario,
        spawn_rv_rate=args.spawn_rv_rate,
        low_rv_rate=args.low_rv_rate,
        low_rv_spawns=low,
        demand_scale=demand_scale_for(args.net, args.demand_scale),
        departure_window_s=args.window,
        seed=args.seed,
    )
    with claim_folder(args.out, "mtjax scenario build", config_of(args, net_sha256=net.sha256), overwrite=args.overwrite) as folder:
        for name in (f"{cfg.name}.rou.xml", f"{cfg.name}.sumocfg", f"{cfg.name}.scenario.json"):
            folder.own(name)
        built = build_scenario(net, cfg, folder.path)
        write_json_atomic(folder.path / f"{cfg.name}.scenario.json", built.info())
    print(f"wrote {built.sumocfg}")
    print(
        f"{built.n_vehicles} vehicles ({built.n_rv} RV, expected network RV share {built.expected_rv_share:.3f}); "
        f"low-RV spawns: {', '.join(built.low_rv_spawns) or 'none'}"
    )
    print(
        f"{built.pairs} spawn/sink pairs: {built.dropped_unreachable} unreachable and "
        f"{built.dropped_not_in_graph} through connections cars may not use were dropped"
    )
    return 0
