"""``mtjax run``: the main job. The shortest-route baseline and the project's best method, same seed, side by side.

Both runs are jobs of ``experiments.coordination`` on the same demand (a
generated time of day, default the embedded city's evening rush, or a user's
``--routes`` / ``--sumocfg``) and seed:

- ``baseline`` = ``tl_rv``: the network's traffic lights, RVs on shortest routes, nothing controlled;
- ``best`` = ``hybrid_routed`` (default ``--method``): crowdsensing and route selection
  (the coordinator's re-routing, ``sumo_shell.framework.OURS``) plus RV intersection
  control where it helps, lights kept where they do better (``experiments.hybrid``);
- and, for a routed method, the same control without routing (``hybrid``), so the
  routing's own effect shows.

Prints average waiting, arrivals, the shortage index and collision pairs of
both, and writes ``OUT/result.json`` (both configs and metrics),
``OUT/shortage_map.png`` and the two jobs in ``OUT/jobs/`` (a rerun resumes).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import asdict

from experiments.common import DEMAND_SCALE_HELP, CliError, add_overwrite, demand_scale_for, resolve_network
from experiments.demand_args import add_demand_arguments, check_against, user_demand, window_steps
from experiments.inputs import check_forecaster, forecaster_identity
from experiments.outdir import claim_folder, config_of
from experiments.results import write_json_atomic
from experiments.validate import DEMAND_SCALE, RV_RATE, SEED, STEPS, WORKERS, nonempty_text, one_name
from sumo_shell.physics import PHYSICS
from sumo_shell.scenarios import TIMES_OF_DAY

BASELINE = "tl_rv"
BEST = "hybrid_routed"
CONTROL_OF = {"hybrid_routed": "hybrid", "hybrid_aimed": "hybrid", "phase_routed": "phase", "rv_routed": "rv"}  # the same, unrouted


def add_arguments(p: argparse.ArgumentParser) -> None:
    from experiments.coordination import METHODS, add_policy_arguments

    p.add_argument("--net", default="default", help="SUMO network (.net.xml[.gz]); default: the embedded city")
    p.add_argument("--scenario", default=None, type=one_name(tuple(TIMES_OF_DAY), what="scenario"),
                   help=f"time of day: {', '.join(TIMES_OF_DAY)} (default evening)")  # fmt: skip
    p.add_argument("--rv-rate", type=RV_RATE, default=0.6,
                   help="RV rate (generated demand: spawn RV probability rate + 0.05; default 0.6)")  # fmt: skip
    p.add_argument("--method", type=one_name(METHODS, what="method"), default=BEST,
                   help=f"the method to compare with the baseline ({BASELINE}); default {BEST} "
                   "(crowdsensing + route selection + RV control where it helps)")  # fmt: skip
    p.add_argument("--physics", type=one_name(PHYSICS, what="--physics"), default="priority",
                   help="junction physics (default priority: human drivers yield by SUMO's rules)")
    p.add_argument("--seed", type=SEED, default=0, help="seed of demand and SUMO (default 0)")
    p.add_argument("--steps", type=STEPS, default=1000, help="simulation steps of 1 s (default 1000)")
    p.add_argument("--demand-scale", type=DEMAND_SCALE, default=None, help=DEMAND_SCALE_HELP)
    p.add_argument("--forecaster", default=None, help="propagation parameters (.npz) for the coordinator (optional)")
    add_policy_arguments(p)
    p.add_argument("--workers", type=WORKERS, default=min(2, os.cpu_count() or 1), help="parallel SUMO processes (default 2)")
    p.add_argument("--out", type=nonempty_text, default="results/run", help="output folder (default results/run)")
    add_overwrite(p)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    add_demand_arguments(p)


def main(args: argparse.Namespace) -> int:
    from experiments.coordination import (HYBRID_METHODS, LEARNED_METHODS, ROUTED_METHODS, STOPGO_METHODS,
                                          CoordinationJob, checked_policies, policy_identity)
    from experiments.hybrid import CALIBRATION_SEED

    net_arg, demand = user_demand(args)
    scenario = demand.label() if demand is not None else (args.scenario or "evening")
    steps = window_steps(demand, args.steps)
    scale = demand_scale_for(net_arg, args.demand_scale)
    rate = args.rv_share if args.rv_share is not None else args.rv_rate
    net = resolve_network(net_arg)
    check_against(demand, net, steps)
    fc = check_forecaster(args.forecaster, net) if args.method in ROUTED_METHODS else None
    methods = [BASELINE] + ([CONTROL_OF[args.method]] if args.method in CONTROL_OF else []) + [args.method]
    if args.seed == CALIBRATION_SEED and any(m in HYBRID_METHODS for m in methods):
        raise CliError(f"--seed {CALIBRATION_SEED} is the hybrid calibration seed; evaluate {args.method} on another seed")
    checkpoint, policy, _ = checked_policies(methods, args.checkpoint, args.policy, args.physics)
    jobs = [
        CoordinationJob(str(net.path), scenario, m, rate, args.seed, steps,
                        checkpoint if m in STOPGO_METHODS else (policy if m in LEARNED_METHODS else None),
                        fc if m in ROUTED_METHODS else None, args.physics, None, scale, demand)  # fmt: skip
        for m in methods
    ]
    identity = config_of(args, drop=("checkpoint", "policy"), net_sha256=net.sha256, **forecaster_identity(fc),
                         **policy_identity(checkpoint, policy), demand=demand.identity() if demand else None)  # fmt: skip
    with claim_folder(args.out, "mtjax run", identity, overwrite=args.overwrite) as folder:
        for name in ("jobs", "result.json", "shortage_map.png"):
            folder.own(name)
        return _run(args, jobs, net, folder.path, scale)


def _run(args: argparse.Namespace, jobs: list, net, out, scale: float) -> int:
    from experiments.coordination import _run_and_store
    from experiments.figures import as_array, shortage_map
    from experiments.parallel import run_stored_jobs

    t0 = time.perf_counter()
    failed = run_stored_jobs(jobs, out / "jobs", _run_and_store, min(args.workers, len(jobs)), label="run",
                             progress=not args.quiet)  # fmt: skip
    if failed:
        raise CliError(f"{len(failed)} run(s) failed; first: {failed[0]}")
    wall = time.perf_counter() - t0
    res = [json.loads((out / "jobs" / f"{j.key()}.json").read_text()) for j in jobs]
    if not any(r["vehicles"] for r in res):  # every metric would read 0: nothing drove, not a result
        raise CliError(f"no vehicle entered the network in the {jobs[0].steps} s simulated (e.g. the demand's vehicle "
                       f"classes may not use its roads); the runs are kept in {out / 'jobs'}")  # fmt: skip
    names = ["baseline", *(j.method for j in jobs[1:])]
    payload = {
        "command": "mtjax run",
        "config": {
            "net": str(net.path), "net_sha256": net.sha256, "scenario": jobs[0].scenario, "rv_rate": jobs[0].rv_rate,
            "seed": args.seed, "steps": jobs[0].steps, "physics": args.physics, "demand_scale": scale,
            "demand": asdict(jobs[0].demand) if jobs[0].demand else None,
            "methods": {"baseline": jobs[0].method, "best": jobs[-1].method,
                        "control_only": jobs[1].method if len(jobs) == 3 else None},
        },  # fmt: skip
        "runs": {n: r for n, r in zip(names, res)},
        "wall_s": round(wall, 1),
    }
    path = write_json_atomic(out / "result.json", payload)
    png = shortage_map(net.shapes, {(n if n == j.method else f"{n} ({j.method})"): as_array(r["per_segment_si"])
                        for n, j, r in ((names[0], jobs[0], res[0]), (names[-1], jobs[-1], res[-1]))},
                       jobs[0].rv_rate, out / "shortage_map.png",
                       title=f"{net.path.name}, {jobs[0].scenario}, RV rate {jobs[0].rv_rate}, seed {args.seed}")  # fmt: skip
    print(f"network    {net.path.name}: {net.n_segments} segments, {net.graph.n_arcs} arcs")
    what = jobs[0].demand.label() + " (user demand)" if jobs[0].demand else f"{jobs[0].scenario} (demand scale {scale:g})"
    print(f"demand     {what}, RV rate {jobs[0].rv_rate:.2f}, seed {args.seed}, {jobs[0].steps} s, physics {args.physics}")
    rows = (
        ("average waiting, s/vehicle", "avg_waiting_s", "{:.1f}"),
        ("vehicles entered", "vehicles", "{:d}"),
        ("arrived", "arrived", "{:d}"),
        ("shortage index (vehicle-weighted)", ("shortage", "vehicle_weighted"), "{:.4f}"),
        ("shortage index (segment time-mean)", ("shortage", "segment_time_mean"), "{:.4f}"),
        ("collision pairs (all / in RV-controlled junctions)", "collisions", None),
        ("teleports", "teleports", "{:d}"),
        ("vehicles not yet inserted (most at a step)", "backlog_max", "{:d}"),
    )
    print(f"{'':52}" + "".join(f" {n:>14}" for n in names))
    for label, key, fmt in rows:
        cells = []
        for r in res:
            if key == "collisions":
                cells.append(f"{r['collisions']} / {r['collision_pairs']['inside_rv_controlled']['total']}")
            else:
                v = r[key[0]][key[1]] if isinstance(key, tuple) else r[key]
                cells.append(fmt.format(v))
        print(f"{label:52}" + "".join(f" {c:>14}" for c in cells))
    b = res[0]["avg_waiting_s"]
    for n, r in zip(names[1:], res[1:]):
        if b > 0:
            print(f"change     average waiting {100 * (r['avg_waiting_s'] / b - 1):+.1f} % ({n} vs baseline)")
    print(f"wall time  {wall:.1f} s")
    print(f"results    {path}, map {png}")
    return 0

