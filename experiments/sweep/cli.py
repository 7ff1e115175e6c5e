"""``mtjax sweep run | status | example``: the command-line edge of the sweep runner."""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from experiments.common import CliError, add_overwrite
from experiments.outdir import claim_file
from experiments.validate import TIMEOUT_S, WORKERS, nonempty_text
from mtjax.files import write_text_atomic
from experiments.sweep.config import SweepConfig, SweepConfigError, load_sweep

TINY = """\
# A tiny sweep on the embedded default city: 6 route-selection jobs of 120 steps,
# 2 forecasting-data runs of 60 steps and 4 coordination jobs of 100 steps
# (under a minute with 2 free cores).
[sweep]
name = "tiny"
store = "tiny.sqlite"        # relative to this file; artefacts go to tiny.sqlite.files/
sumo_outputs = false         # true (or --sumo-outputs): SUMO tripinfo + per-step edgeData per job
timeout_s = 600              # a job running longer is stopped and recorded as failed (or --job-timeout)

[route_selection]
networks = ["default"]       # "default": the embedded city; otherwise .net.xml[.gz] paths
scenarios = ["evening"]
targets = [0.5]
methods = ["baseline", "paper", "ours"]
seeds = [0, 1]
steps = 120
period_steps = 10

[forecast_data]
networks = ["default"]
scenarios = ["morning", "night"]
spawn_rv_rates = [0.55]
seeds = [0]
steps = 60

[coordination]
networks = ["default"]
scenarios = ["night"]
rates = [0.6]
methods = ["notl", "tl", "wang", "ours"]
seeds = [0]
steps = 100
checkpoint = ""              # empty: the shipped Stop/Go policy (experiments/checkpoints/stopgo_colorado)
"""

FULL = """\
# The paper-sized sweep on the embedded default city (hours of CPU time).
[sweep]
name = "paper"
store = "paper.sqlite"
sumo_outputs = false

[route_selection]
networks = ["default"]
scenarios = ["morning", "evening", "night"]
targets = [0.5]
methods = ["baseline", "paper", "ours", "floor"]
seeds = 3                    # a count means seeds 0, 1, 2
steps = 900
period_steps = 10
# forecaster = "prop.npz"    # from `mtjax forecast fit`; without it the coordinator detects on its estimate

[forecast_data]
networks = ["default"]
scenarios = ["morning", "evening", "night"]
spawn_rv_rates = [0.55]
seeds = 7
steps = 2000
radius_m = 30.0

[coordination]
networks = ["default"]
scenarios = ["morning", "evening", "night"]
rates = [0.5, 0.6, 0.8]
methods = ["notl", "tl", "wang", "ours"]
seeds = 3
steps = 1000
checkpoint = ""              # or a stem written by `mtjax train intersection`
"""


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("sweep", help="the sweep's TOML file")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a value of the file, e.g. route_selection.steps=60 or 'route_selection.seeds=[0,1]' "
                   "(repeatable; give status the same overrides as run)")  # fmt: skip
    p.add_argument("--store", default=None, help="results store (default: the file's [sweep] store)")
    p.add_argument("--sumo-outputs", action="store_true",
                   help="SUMO tripinfo + per-step edgeData per job (same as --set sweep.sumo_outputs=true)")  # fmt: skip


def _load(args: argparse.Namespace) -> tuple[SweepConfig, list]:
    from experiments.sweep.jobs import expand

    overrides = list(args.overrides) + (["sweep.sumo_outputs=true"] if args.sumo_outputs else [])
    try:
        config = load_sweep(args.sweep, overrides, store=args.store)
    except SweepConfigError as exc:
        raise CliError(str(exc)) from None
    _check_inputs(config)
    return config, expand(config)


def _check_inputs(config: SweepConfig) -> None:
    """Each grid's networks are read, and its forecaster and user demands against each of them, before any job
    starts (a malformed network is one line, not a failed row per job)."""
    from experiments.common import resolve_network
    from experiments.inputs import check_forecaster
    from sumo_shell.demand import DemandError, check_demand, parse_demand_label
    from sumo_shell.network import NetworkError

    loaded: dict[str, object] = {}
    for kind, grid in config.grids().items():
        demands = [(s, parse_demand_label(s)) for s in grid.scenarios]
        demands = [(s, d) for s, d in demands if d is not None]
        forecaster = getattr(grid, "forecaster", None)
        for label in grid.networks:
            if label not in loaded:
                try:
                    loaded[label] = resolve_network(label)
                except NetworkError as exc:
                    raise CliError(f"{kind}.networks: {exc}") from None
            net = loaded[label]
            if forecaster:
                check_forecaster(forecaster, net, flag=f"{kind}.forecaster")
            for entry, demand in demands:
                try:
                    check_demand(demand, net)
                except DemandError as exc:
                    raise CliError(f"{kind}.scenarios {entry.split(':', 1)[0]}:{Path(demand.routes[0]).name}: {exc}") from None


def add_run_arguments(p: argparse.ArgumentParser) -> None:
    _common(p)
    p.add_argument("--workers", type=WORKERS, default=min(2, os.cpu_count() or 1), help="parallel SUMO processes")
    p.add_argument("--job-timeout", type=TIMEOUT_S, default=None, metavar="SECONDS",
                   help="stop a job that runs longer and record it as failed (default: the file's [sweep] timeout_s, "
                   "else none)")  # fmt: skip
    p.add_argument("--no-cpu-pinning", dest="pin_cpus", action="store_false",
                   help="let the OS place the workers (default: with 2+ workers and as many CPUs, each worker runs on "
                   "its own share of the CPUs; wall time only, results are the same)")  # fmt: skip
    p.add_argument("--ray", default=None, metavar="ADDRESS",
                   help="run the jobs as Ray tasks on a cluster (needs the 'ray' extra); 'local' starts one here")  # fmt: skip


def run(args: argparse.Namespace) -> int:
    from experiments.sweep.runner import RayUnavailable, run_jobs, run_jobs_ray

    config, jobs = _load(args)
    timeout = args.job_timeout if args.job_timeout is not None else config.timeout_s
    if args.ray and timeout is not None:
        raise CliError("a job timeout (--job-timeout / timeout_s) is not supported with --ray; drop one of them")
    if args.ray:
        try:
            rep = run_jobs_ray(jobs, config.store, address=args.ray, workers=args.workers, label=config.name)
        except RayUnavailable as exc:
            raise CliError(str(exc)) from None
    else:
        rep = run_jobs(jobs, config.store, workers=args.workers, label=config.name, timeout_s=timeout, pin_cpus=args.pin_cpus)
    rate = f", {rep.jobs_per_hour:.0f} jobs/hour" if rep.ran else ""
    print(f"{config.name}: {rep.done} done, {rep.failed} failed, {rep.pending} pending of {rep.total}; "
          f"ran {rep.ran} in {rep.wall_s:.1f} s{rate}; store {config.store}")  # fmt: skip
    if rep.failed:
        print(f"{rep.failed} job(s) failed (errors in the store; `mtjax sweep run` again retries them)", file=sys.stderr)
        return 1
    return 0


def add_status_arguments(p: argparse.ArgumentParser) -> None:
    _common(p)
    p.add_argument("--json", action="store_true", help='one JSON object {"done", "pending", "failed"}')


def status(args: argparse.Namespace) -> int:
    from experiments.sweep.store import SweepStore

    config, jobs = _load(args)
    keys = {j.key() for j in jobs}
    if config.store.exists():
        with SweepStore(config.store, readonly=True) as store:
            counts = store.counts(keys)
            errors = [r for r in store.rows() if r.status == "failed" and r.key in keys]
    else:
        counts, errors = {"done": 0, "pending": len(keys), "failed": 0}, []
    if args.json:
        print(json.dumps(counts))
        return 0
    print(f"{config.name}: {counts['done']} done, {counts['pending']} pending, {counts['failed']} failed "
          f"of {len(keys)} jobs; store {config.store}")  # fmt: skip
    for r in errors[:5]:
        print(f"  failed {r.kind} {r.key} (attempt {r.attempts}): {(r.error or '').splitlines()[0]}")
    return 0


def add_example_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--tiny", action="store_true", help="a few short jobs (under a minute with 2 workers)")
    p.add_argument("--out", type=nonempty_text, required=True, help="the TOML file to write (an existing file: only with --overwrite, "
                   "unless it is an unedited example)")  # fmt: skip
    add_overwrite(p)


def example(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if out.parent and not out.parent.exists():
        raise CliError(f"folder does not exist: {out.parent}")

    def unedited(p: Path) -> bool:
        try:
            return p.read_text() in (TINY, FULL)
        except (OSError, UnicodeDecodeError):
            return False

    claim_file(out, overwrite=args.overwrite, ours=unedited)
    write_text_atomic(out, TINY if args.tiny else FULL)
    print(f"wrote {out}; run it with: mtjax sweep run {out}")
    return 0
