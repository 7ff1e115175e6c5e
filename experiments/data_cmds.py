"""``mtjax data collect``: SUMO runs -> a forecasting dataset (parallel, resumable)."""

from __future__ import annotations

import argparse
import json
import os
import sys
import zipfile
from pathlib import Path

import numpy as np

from experiments.common import DEMAND_SCALE_HELP, CliError, add_overwrite, demand_scale_for, resolve_network, scenarios_arg
from experiments.demand_args import add_demand_arguments, check_against, scenario_names, user_demand, window_steps
from experiments.outdir import claim_folder, config_of
from experiments.parallel import run_parallel
from experiments.validate import COUNT, DEMAND_SCALE, RADIUS_M, RATE, SEED, STEPS, WORKERS, nonempty_text
from mtjax.files import remove_stale_parts, write_json_atomic
from mtjax.forecast.dataset import DATA_FILE, META_FILE, ForecastDataset, save_dataset
from sumo_shell.collect import RUN_ARRAYS, RunSpec, collect_run

CACHE_COMMAND = "mtjax data collect (run cache)"


def add_collect_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--net", default="default", help="SUMO network; default: the embedded city")
    p.add_argument("--scenario", type=scenarios_arg, default=None,
                   help="time of day, or a comma list / 'all': run r uses scenario r mod len(list) (default evening)")  # fmt: skip
    p.add_argument("--runs", type=COUNT, default=20, help="number of runs (default 20, as the paper)")
    p.add_argument("--steps", type=STEPS, default=2000, help="steps per run (default 2000, as the paper)")
    p.add_argument("--seed", type=SEED, default=0, help="run r uses seed + r (default 0)")
    p.add_argument("--spawn-rv-rate", type=RATE, default=0.55, help="RV probability at spawn (default 0.55)")
    p.add_argument("--demand-scale", type=DEMAND_SCALE, default=None, help=DEMAND_SCALE_HELP)
    p.add_argument("--radius", type=RADIUS_M, default=30.0, help="sensing radius, m, in (0, 10000] (default 30)")
    p.add_argument("--workers", type=WORKERS, default=min(2, os.cpu_count() or 1),
                   help="parallel SUMO processes (default: min(2, CPUs) = %(default)s)")
    p.add_argument("--out", type=nonempty_text, required=True,
                   help="dataset folder; finished runs are cached in OUT.runs/, keyed by every setting that changes them")  # fmt: skip
    p.add_argument("--resume", action="store_true",
                   help="insist on resuming: refuse (naming the setting) when OUT.runs/ holds these runs under other settings")  # fmt: skip
    add_overwrite(p)
    add_demand_arguments(p)


def _run_one(spec: RunSpec, path: str) -> str:
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    collect_run(spec, path)
    return path


def _cached_identities(runs_dir: Path) -> dict[str, dict]:
    """File name -> identity of every run recorded in the cache's index."""
    index = runs_dir / "index.json"
    if not index.exists():
        return {}
    try:
        data = json.loads(index.read_text())
        return data if isinstance(data, dict) else {}
    except (OSError, json.JSONDecodeError):
        return {}


def _check_resume(specs: list[RunSpec], sha: str, runs_dir: Path) -> None:
    """``--resume``: every missing run must not exist under other settings (else one line naming the field)."""
    cached = _cached_identities(runs_dir)
    for s in specs:
        if (runs_dir / s.filename(sha)).exists():
            continue
        want = s.identity(sha)
        for name, have in cached.items():
            if have.get("scenario") == s.scenario and have.get("seed") == s.seed and (runs_dir / name).exists():
                diff = sorted(k for k in set(want) | set(have) if want.get(k) != have.get(k))
                k = diff[0] if diff else "?"
                raise CliError(f"--resume: {runs_dir / name} was collected with {k}={have.get(k)!r}, this run asks "
                               f"{k}={want.get(k)!r}; drop --resume to collect it again")  # fmt: skip


def _drop_if_damaged(path: Path) -> None:
    """A cached run (a file of this command's own cache) that no longer opens whole is collected again.

    Runs are written atomically, so this is damage from outside (a truncated copy, a full disk); the
    note names the file. Only the archive's directory is read here (no array is decompressed: the
    assembly reads each run once, and names a run whose contents are still bad).
    """
    if not path.exists():
        return
    problem = None
    try:
        with open(path, "rb") as fh, np.load(fh, allow_pickle=False) as z:  # numpy leaks its own handle on a bad zip
            missing = [k for k in RUN_ARRAYS if k not in z.files]
            if missing:
                problem = f"no {missing[0]}"
    except Exception as exc:  # noqa: BLE001 - zip and format errors all mean a damaged file
        problem = f"{type(exc).__name__}: {str(exc)[:60]}"
    if problem:
        print(f"note: cached run {path.name} is damaged ({problem}); collecting it again", file=sys.stderr)
        path.unlink()


def _collect_runs(specs: list[RunSpec], sha: str, cache, workers: int) -> None:
    """Runs the specs not cached yet into the cache folder, recording each finished one in its index."""
    runs_dir = cache.path
    remove_stale_parts(runs_dir)  # half-written runs of killed workers
    for s in specs:
        _drop_if_damaged(runs_dir / s.filename(sha))
    todo = [s for s in specs if not (runs_dir / s.filename(sha)).exists()]
    if len(todo) < len(specs):
        print(f"resuming: {len(specs) - len(todo)} of {len(specs)} runs already collected", file=sys.stderr)
    for s in todo:
        cache.own(s.filename(sha))
    tasks = [(s.filename(sha), _run_one, (s, str(runs_dir / s.filename(sha)))) for s in todo]
    try:
        failed = run_parallel(tasks, workers, label="runs", already_done=len(specs) - len(todo))
    finally:
        remove_stale_parts(runs_dir)
        index = _cached_identities(runs_dir)
        index.update({s.filename(sha): s.identity(sha) for s in specs if (runs_dir / s.filename(sha)).exists()})
        if index:
            cache.own("index.json")
            write_json_atomic(runs_dir / "index.json", index)
    if failed:
        raise CliError(f"{len(failed)} run(s) failed, dataset not assembled; first: {failed[0]}")


def collect(args: argparse.Namespace) -> int:
    net_arg, demand = user_demand(args)
    names = scenario_names(args, "evening") if demand is None else [demand.label()]
    steps = window_steps(demand, args.steps)
    share = args.rv_share if args.rv_share is not None else args.spawn_rv_rate
    net = resolve_network(net_arg)
    check_against(demand, net, steps)
    out = Path(args.out)
    runs_dir = out.with_name(out.name + ".runs")
    specs = [
        RunSpec(str(net.path), names[r % len(names)], args.seed + r, steps, share, args.radius, demand,
                demand_scale_for(net_arg, args.demand_scale))
        for r in range(args.runs)
    ]
    sha = net.sha256
    if args.resume:
        _check_resume(specs, sha, runs_dir)
    config = config_of(args, net_sha256=sha, demand=demand.identity() if demand else None)
    with claim_folder(out, "mtjax data collect", config, overwrite=args.overwrite) as folder:
        cache = claim_folder(runs_dir, CACHE_COMMAND, {"cache": "runs", "output_format": config["output_format"]},
                             overwrite=args.overwrite, flag="the run cache")  # fmt: skip
        with cache:
            _collect_runs(specs, sha, cache, args.workers)
        arrays = {k: [] for k in RUN_ARRAYS}
        for s in specs:
            run = runs_dir / s.filename(sha)
            try:
                with np.load(run, allow_pickle=False) as z:
                    for k in RUN_ARRAYS:
                        arrays[k].append(z[k])
                        if arrays[k][-1].dtype != np.bool_ and not np.isfinite(arrays[k][-1]).all():
                            raise ValueError(f"{k} holds NaN/inf")
            except (OSError, ValueError, zipfile.BadZipFile) as exc:  # damaged inside a whole archive
                raise CliError(f"cached run {run} is damaged ({exc}); delete it to collect that run again") from None
        g = net.graph
        ds = ForecastDataset(
            **{k: np.stack(v) for k, v in arrays.items()},
            senders=np.asarray(g.senders),
            receivers=np.asarray(g.receivers),
            length=np.asarray(g.length),
            network=str(net.path),
            network_sha256=sha,
            scenario=",".join(names),
            seeds=tuple(s.seed for s in specs),
            created_by="mtjax data collect " + " ".join(sys.argv[3:] if len(sys.argv) > 3 else []),
        )
        folder.own(DATA_FILE)
        folder.own(META_FILE)
        path = save_dataset(ds, folder.path)
    print(f"wrote {path}: {ds.n_runs} runs x {ds.n_steps} steps x {ds.n_segments} segments ({', '.join(names)})")
    return 0
