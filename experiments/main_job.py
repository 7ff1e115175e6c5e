"""``mtjax run``: the main job on a scenario (default: the embedded city)."""

from __future__ import annotations

import argparse
import time

from experiments.common import add_overwrite, resolve_network
from experiments.outdir import claim_folder, config_of
from experiments.progress import Progress
from experiments.results import write_json_atomic
from experiments.validate import RATE, SEED, STEPS, one_name, nonempty_text
from sumo_shell.loop import ShortestRouteBaseline, run_loop
from sumo_shell.scenarios import TIMES_OF_DAY, build_scenario, scenario_config
from sumo_shell.session import SessionConfig, SumoSession


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--net", default="default", help="SUMO network (.net.xml[.gz]); default: the embedded city")
    p.add_argument("--scenario", default="evening", type=one_name(tuple(TIMES_OF_DAY), what="scenario"),
                   help=f"time of day: {', '.join(TIMES_OF_DAY)} (default evening)")
    p.add_argument("--spawn-rv-rate", type=RATE, default=0.55, help="RV probability at spawn (default 0.55)")
    p.add_argument("--seed", type=SEED, default=0, help="seed of demand and SUMO (default 0)")
    p.add_argument("--steps", type=STEPS, default=1000, help="simulation steps of 1 s (default 1000)")
    p.add_argument("--out", type=nonempty_text, default="results/run", help="output folder (default results/run)")
    add_overwrite(p)
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def main(args: argparse.Namespace) -> int:
    net = resolve_network(args.net)
    cfg = scenario_config(args.scenario, spawn_rv_rate=args.spawn_rv_rate, seed=args.seed)
    with claim_folder(args.out, "mtjax run", config_of(args, net_sha256=net.sha256), overwrite=args.overwrite) as folder:
        return _run(args, net, cfg, folder)


def _run(args: argparse.Namespace, net, cfg, folder) -> int:
    built = build_scenario(net, cfg, folder.own("scenario"), end_s=args.steps)
    session_cfg = SessionConfig(sumocfg=built.sumocfg, seed=args.seed)
    t0 = time.perf_counter()
    with Progress(args.steps, "simulating", enabled=not args.quiet) as bar, SumoSession(session_cfg, net) as session:
        result = run_loop(
            session,
            args.steps,
            ShortestRouteBaseline(),
            on_progress=lambda k, c, s: bar.update(k, f"vehicles {len(s.vid)}") if k % 10 == 0 or k == args.steps else None,
        )
    wall = time.perf_counter() - t0
    payload = {
        "command": "mtjax run",
        "config": {
            "net": str(net.path),
            "net_sha256": net.sha256,
            "scenario": built.info(),
            "steps": args.steps,
            "seed": args.seed,
            "method": "baseline",
        },
        "metrics": result.metrics,
        "wall_s": round(wall, 3),
    }
    path = write_json_atomic(folder.own("result.json"), payload)
    m = result.metrics
    print(f"network    {net.path.name}: {net.n_segments} segments, {net.graph.n_arcs} arcs")
    print(f"scenario   {cfg.name}, spawn RV rate {cfg.spawn_rv_rate:.2f}, seed {args.seed}, low-RV spawns {len(built.low_rv_spawns)}")
    print(f"vehicles   {m['vehicles']} entered, {m['arrived']} arrived, RV share {m['rv_share']:.3f}")
    print(f"waiting    {m['avg_waiting_s']:.2f} s average per vehicle")
    print(f"teleports  {m['teleports']}, collisions {m['collisions']}")
    print(f"wall time  {wall:.1f} s for {m['steps']} steps")
    print(f"results    {path}")
    return 0

