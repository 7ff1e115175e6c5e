"""``mtjax data collect``: SUMO runs -> a forecasting dataset (parallel, resumable)."""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import numpy as np

from experiments.common import CliError, rate, resolve_network, scenario_list
from experiments.parallel import run_parallel
from mtjax.forecast.dataset import ForecastDataset, save_dataset
from sumo_shell.collect import RUN_ARRAYS, RunSpec, collect_run


def add_collect_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--net", default="default", help="SUMO network; default: the embedded city")
    p.add_argument("--scenario", default="evening",
                   help="time of day, or a comma list / 'all': run r uses scenario r mod len(list)")  # fmt: skip
    p.add_argument("--runs", type=int, default=20, help="number of runs (default 20, as the paper)")
    p.add_argument("--steps", type=int, default=2000, help="steps per run (default 2000, as the paper)")
    p.add_argument("--seed", type=int, default=0, help="run r uses seed + r (default 0)")
    p.add_argument("--spawn-rv-rate", type=rate, default=0.55, help="RV probability at spawn (default 0.55)")
    p.add_argument("--radius", type=float, default=30.0, help="sensing radius, m (default 30)")
    p.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1), help="parallel SUMO processes")
    p.add_argument("--out", required=True, help="dataset folder (finished runs are kept in OUT.runs/ for resuming)")


def _run_one(spec: RunSpec, path: str) -> str:
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    collect_run(spec, path)
    return path


def collect(args: argparse.Namespace) -> int:
    names = scenario_list(args.scenario)
    if args.runs < 1 or args.steps < 1 or args.workers < 1:
        raise CliError("--runs, --steps and --workers must be >= 1")
    net = resolve_network(args.net)
    out = Path(args.out)
    runs_dir = out.with_name(out.name + ".runs")  # per-run cache beside the dataset (save replaces OUT whole)
    runs_dir.mkdir(parents=True, exist_ok=True)
    specs = [
        RunSpec(str(net.path), names[r % len(names)], args.seed + r, args.steps, args.spawn_rv_rate, args.radius)
        for r in range(args.runs)
    ]
    todo = [s for s in specs if not (runs_dir / s.filename()).exists()]
    if len(todo) < len(specs):
        print(f"resuming: {len(specs) - len(todo)} of {len(specs)} runs already collected", file=sys.stderr)
    tasks = [(s.filename(), _run_one, (s, str(runs_dir / s.filename()))) for s in todo]
    failed = run_parallel(tasks, args.workers, label="runs", already_done=len(specs) - len(todo))
    if failed:
        raise CliError(f"{len(failed)} run(s) failed, dataset not assembled; first: {failed[0]}")
    arrays = {k: [] for k in RUN_ARRAYS}
    for s in specs:
        with np.load(runs_dir / s.filename()) as z:
            for k in RUN_ARRAYS:
                arrays[k].append(z[k])
    g = net.graph
    ds = ForecastDataset(
        **{k: np.stack(v) for k, v in arrays.items()},
        senders=np.asarray(g.senders),
        receivers=np.asarray(g.receivers),
        length=np.asarray(g.length),
        network=str(net.path),
        network_sha256=net.sha256,
        scenario=",".join(names),
        seeds=tuple(s.seed for s in specs),
        created_by="mtjax data collect " + " ".join(sys.argv[3:] if len(sys.argv) > 3 else []),
    )
    path = save_dataset(ds, out)
    print(f"wrote {path}: {ds.n_runs} runs x {ds.n_steps} steps x {ds.n_segments} segments ({', '.join(names)})")
    return 0
