"""``mtjax experiment route-selection``: baseline vs the paper's method vs ours.

Each job (scenario, target, seed, method) is one SUMO process; results are
written atomically per job into ``OUT/jobs/`` (so an interrupted experiment
resumes) and gathered into ``OUT/summary.json`` plus figures.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from experiments.common import (
    DEMAND_SCALE_HELP, CliError, add_overwrite, compilation_cache, demand_scale_for, resolve_network, scenarios_arg,
)
from experiments.demand_args import add_demand_arguments, check_against, scenario_names, user_demand, window_steps
from experiments.inputs import check_forecaster, forecaster_identity
from experiments.outdir import claim_folder, config_of
from experiments.validate import COUNT, DEMAND_SCALE, EPSILON, OPEN_RATE, PERIOD_STEPS, STEPS, WORKERS, name_list, number_list, nonempty_text
from mtjax.files import write_text_atomic
from sumo_shell.demand import UserDemand
from sumo_shell.shortage_tracker import DEFINITIONS, PRIMARY
from experiments.forecast_cmds import load_prior
from experiments.parallel import run_stored_jobs
from experiments.results import spec_fields, write_json_atomic

PRIMARY_SI = PRIMARY  # vehicle_weighted: no denominator effect, an empty road weighs nothing ([3/6])
METHODS = ("baseline", "paper", "ours", "floor", "aimed")
LEARNED = ("paper", "ours", "aimed")  # the framework routes them (a forecaster, a coordinator)


@dataclass(frozen=True)
class RouteJob:
    """One simulation of the route-selection experiment.

    ``floor``: the baseline on the same demand with every vehicle's type drawn
    at the network's overall RV share and no low-RV spawn points (what is not
    removable by re-balancing).
    """

    net: str
    scenario: str
    target: float
    seed: int
    method: str
    steps: int = 900
    forecaster: str | None = None
    ldp_epsilon: float | None = None
    period_steps: int = 10
    demand_scale: float = 1.0
    demand: UserDemand | None = None  # a user's demand instead of the generated scenario (``scenario`` is its label)

    @property
    def spawn_rate(self) -> float:
        """RV probability at spawn: target + 0.05 (a user's demand: its ``rv_share`` if given)."""
        if self.demand is not None and self.demand.rv_share is not None:
            return self.demand.rv_share
        return round(min(1.0, self.target + 0.05), 4)

    def key(self) -> str:
        blob = json.dumps(spec_fields(self), sort_keys=True)
        return f"{self.scenario}_t{self.target}_s{self.seed}_{self.method}" + (
            f"_eps{self.ldp_epsilon}" if self.ldp_epsilon is not None else ""
        ) + "_" + hashlib.sha256(blob.encode()).hexdigest()[:8]


def run_job(job: RouteJob, *, sumo_args: tuple[str, ...] = ()) -> dict:
    """Runs one job in this process and returns its result dict.

    ``sumo_args``: further SUMO options (e.g. ``sumo_shell.outputs.native_outputs``'s);
    they add output files and change nothing simulated, so they are not part of the job key.
    """
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    compilation_cache()
    from mtjax.forecast import propagation
    from sumo_shell.framework import FrameworkController, method_by_name
    from sumo_shell.junctions import load_junctions
    from sumo_shell.loop import Chain, ShortestRouteBaseline, run_loop
    from sumo_shell.queue_heads import QueueHeads
    from sumo_shell.network import load_network
    from sumo_shell.observe import ground_truth
    from sumo_shell.demand import user_run
    from sumo_shell.session import SessionConfig, SumoSession
    from sumo_shell.shortage_tracker import ShortageTracker

    net = load_network(job.net)
    with tempfile.TemporaryDirectory(prefix="mtjax_rs_") as tmp:
        rule, built = None, None
        if job.demand is not None:
            sumocfg, rule = user_run(net.path, job.demand, tmp, steps=job.steps, rv_share=job.spawn_rate, seed=job.seed)
        else:
            built = _generated(net, job, Path(tmp))
            sumocfg = built.sumocfg
        tracker = ShortageTracker(net.n_segments, job.target)
        if job.method in ("baseline", "floor"):
            controller = ShortestRouteBaseline()
        else:
            method = method_by_name(job.method)
            if job.ldp_epsilon is not None:
                method = replace(method, rv=replace(method.rv, ldp_epsilon=job.ldp_epsilon))
            method = replace(method, period_steps=job.period_steps)
            params = propagation.load(job.forecaster, net.graph) if job.forecaster else None
            prior = load_prior(job.forecaster, net.graph.n_segments) if job.forecaster else None
            controller = FrameworkController(
                net, method, job.target, params, prior=prior, seed=job.seed,
                on_estimate=lambda est: tracker.update_estimate(est["p_e"], est["observed"]),
                on_view=lambda v: tracker.update_view(v["p_e"], v["n_e"], v["observed"]),
            )  # fmt: skip
        n = net.n_segments
        controller = Chain([controller, QueueHeads(net, [j.id for j in load_junctions(net.path).controlled])])
        with SumoSession(SessionConfig(sumocfg=sumocfg, seed=job.seed, extra_args=tuple(sumo_args)), net, rv_rule=rule) as session:
            res = run_loop(
                session, job.steps, controller,
                on_progress=lambda k, c, s: tracker.update_truth(ground_truth(s, n)), stop_when_empty=False,
            )  # fmt: skip
        return {
            "job": asdict(job),
            "metrics": res.metrics,
            "controller": res.controller,
            "wall_s": round(res.wall_s, 3),
            "controller_s_per_step": round(res.controller_s / max(res.metrics["steps"], 1), 6),
            "shortage": tracker.summary(),
            "per_segment_si": [None if not np.isfinite(v) else round(float(v), 5) for v in tracker.per_segment()],
            "per_segment_rv_rate": [None if not np.isfinite(v) else round(float(v), 5) for v in tracker.cumulative_rates()],
            "expected_rv_share": built.expected_rv_share if built else job.spawn_rate,
            "low_rv_spawns": list(built.low_rv_spawns) if built else [],
        }


def _generated(net, job: RouteJob, folder: Path):
    """The generated scenario of a job (``floor``: every spawn at the overall RV share, no low-RV spawns)."""
    from sumo_shell.scenarios import build_scenario, scenario_config

    cfg = scenario_config(job.scenario, spawn_rv_rate=job.spawn_rate, seed=job.seed, demand_scale=job.demand_scale)
    built = build_scenario(net, cfg, folder / "base", end_s=job.steps + 1)
    if job.method == "floor":
        share = built.expected_rv_share
        built = build_scenario(net, replace(built.config, spawn_rv_rate=share, low_rv_rate=share), folder / "floor",
                               end_s=job.steps + 1)  # fmt: skip
    return built


def _run_and_store(job: RouteJob, path: str) -> str:
    write_json_atomic(path, run_job(job))
    return path


def run_jobs(jobs: list[RouteJob], jobs_dir: Path, workers: int, *, label: str = "jobs") -> list[str]:
    """Runs the jobs not yet stored; returns error lines of failed jobs."""
    return run_stored_jobs(jobs, jobs_dir, _run_and_store, workers, label=label)


def primary_si(shortage: dict) -> float:
    """The primary shortage index of a run: ``vehicle_weighted`` (``segment_time_mean`` for results from before it)."""
    v = shortage.get(PRIMARY_SI)
    return shortage["segment_time_mean"] if v is None else v


def summarize(jobs: list[RouteJob], jobs_dir: Path, config: dict) -> dict:
    """Gathers stored job results into the summary layout of the issue."""
    res = {j.key(): json.loads((jobs_dir / f"{j.key()}.json").read_text()) for j in jobs if (jobs_dir / f"{j.key()}.json").exists()}
    cells: dict[tuple, dict[str, dict]] = {}
    for j in jobs:
        if j.key() in res and j.ldp_epsilon is None:
            cells.setdefault((j.scenario, j.target, j.seed), {})[j.method] = res[j.key()]
    runs = []
    for (scen, target, seed), by in sorted(cells.items()):
        row = {"scenario": scen, "target": target, "seed": seed}
        base = by.get("baseline")
        if base is not None:
            row["overall_rv_share"] = base["metrics"]["rv_share"]
        defs = {}
        fixed = None
        if base is not None:  # the fixed set: every segment that carried traffic in this seed's baseline run
            fixed = np.isfinite(np.array([np.nan if v is None else v for v in base["per_segment_si"]], float))
        for m, r in by.items():
            row[f"si_{m}"] = primary_si(r["shortage"])
            row[f"si_vehicle_weighted_{m}"] = r["shortage"].get("vehicle_weighted")
            row[f"si_segment_time_mean_{m}"] = r["shortage"]["segment_time_mean"]
            fixed_si = None
            if fixed is not None and fixed.any():
                v = np.array([np.nan if x is None else x for x in r["per_segment_si"]], float)
                fixed_si = round(float(np.where(np.isfinite(v), v, 0.0)[fixed].mean()), 6)
                row[f"si_fixed_set_{m}"] = fixed_si
            row[f"rv_head_share_{m}"] = r["controller"].get("rv_head_share")
            if r["shortage"].get("visibility") is not None:  # routed methods: what the coordinator saw of the deficit
                row[f"visibility_{m}"] = r["shortage"]["visibility"]
            row[f"teleports_{m}"] = r["metrics"].get("teleports", 0)
            row[f"backlog_max_{m}"] = r["metrics"].get("backlog_max", 0)  # results from before it was measured: 0
            defs[m] = {k: r["shortage"].get(k) for k in DEFINITIONS}  # vehicle_weighted: None in results from before it
            defs[m]["fixed_set"] = fixed_si
            if m in LEARNED:
                row[f"reroutes_{m}"] = r["controller"].get("reroutes", 0)
                row[f"reroute_failed_{m}"] = r["controller"].get("reroute_failed", 0)
                row[f"framework_ms_per_step_{m}"] = round(1000 * r["controller_s_per_step"], 3)
                if base is not None and base["metrics"]["vehicle_km"] > 0:
                    row[f"extra_vkm_{m}"] = round(r["metrics"]["vehicle_km"] / base["metrics"]["vehicle_km"] - 1, 4)
        if base is not None:
            for m, tag in (("ours", "reduction"), ("paper", "reduction_paper"), ("aimed", "reduction_aimed")):
                if m in by and row["si_baseline"] > 0:
                    row[tag] = round(1 - row[f"si_{m}"] / row["si_baseline"], 4)
                    row[f"by_definition_{tag}"] = {
                        d: (round(1 - defs[m][d] / defs["baseline"][d], 4) if defs["baseline"][d] and defs[m][d] is not None
                            else None)
                        for d in (*DEFINITIONS, "fixed_set")
                    }
        if base is not None:
            # the primary definition averages over the segments that held vehicles in *that*
            # run; re-routed RVs touring empty roads add segments with index 0. This one uses
            # the segments that held vehicles in the baseline run and in the method's run.
            b = np.array([np.nan if v is None else v for v in base["per_segment_si"]], float)
            for m, r in by.items():
                v = np.array([np.nan if x is None else x for x in r["per_segment_si"]], float)
                common = np.isfinite(b) & np.isfinite(v)
                defs[m]["segment_time_mean_common"] = float(v[common].mean()) if common.any() else 0.0
            defs["baseline"]["segment_time_mean_common"] = defs["baseline"]["segment_time_mean"]
            for m, tag in (("ours", "reduction_common"), ("paper", "reduction_common_paper"), ("aimed", "reduction_common_aimed")):
                if m in by:
                    v = np.array([np.nan if x is None else x for x in by[m]["per_segment_si"]], float)
                    common = np.isfinite(b) & np.isfinite(v)
                    bm = b[common].mean() if common.any() else 0.0
                    row[tag] = round(1 - defs[m]["segment_time_mean_common"] / bm, 4) if bm > 0 else None
        row["by_definition"] = defs
        runs.append(row)
    ldp = []
    for j in jobs:
        if j.ldp_epsilon is not None and j.key() in res:
            r = res[j.key()]
            ldp.append({"scenario": j.scenario, "target": j.target, "seed": j.seed, "method": j.method,
                        "epsilon": j.ldp_epsilon, "si": r["shortage"]["segment_time_mean"],
                        "reroutes": r["controller"].get("reroutes", 0)})  # fmt: skip
    return {"config": config, "runs": runs, "ldp": ldp}


def _figures(summary: dict, jobs: list[RouteJob], jobs_dir: Path, out: Path, net) -> list[str]:
    from experiments.figures import as_array, shortage_histogram, shortage_map

    first = next((r for r in summary["runs"] if "si_baseline" in r and "si_ours" in r), None)
    if first is None:
        return []
    pick = {}
    for j in jobs:
        if (j.scenario, j.target, j.seed) == (first["scenario"], first["target"], first["seed"]) and j.ldp_epsilon is None:
            pick[j.method] = as_array(json.loads((jobs_dir / f"{j.key()}.json").read_text())["per_segment_si"])
    title = f"{first['scenario']}, target {first['target']}, seed {first['seed']}"
    hist = shortage_histogram(dict(sorted(pick.items())), out / "edge_hist.png", title)
    shown = {m: pick[m] for m in ("baseline", "ours") if m in pick}
    smap = shortage_map(net.shapes, shown, first["target"], out / "edge_shortage.png")
    return [str(hist), str(smap)]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--net", default="default", help="SUMO network; default: the embedded city")
    p.add_argument("--scenario", type=scenarios_arg, default=None, help="comma list of morning, evening, night, or 'all' (default evening)")
    p.add_argument("--target", type=number_list(OPEN_RATE), default="0.5",
                   help="comma list of target RV rates in (0, 1) (spawn rate = target + 0.05, at most 1.0; default 0.5)")  # fmt: skip
    p.add_argument("--seeds", type=COUNT, default=3, help="runs seeds 0..N-1 (default 3)")
    p.add_argument("--steps", type=STEPS, default=900, help="steps per run (default 900, as the paper)")
    p.add_argument("--methods", type=name_list(METHODS, what="method", everything=None), default=None,
                   help=f"comma list of {', '.join(METHODS)} (default baseline,paper,ours,floor; with a user's demand "
                   "without floor)")  # fmt: skip
    p.add_argument("--forecaster", default=None, help="fitted propagation parameters (.npz from `mtjax forecast fit`); "
                   "without it the coordinator detects on its current estimate")  # fmt: skip
    p.add_argument("--ldp-eps", type=number_list(EPSILON), default=[],
                   help="comma list of epsilons > 0: also run 'ours' with epsilon-LDP reports")  # fmt: skip
    p.add_argument("--period", type=PERIOD_STEPS, default=10, help="coordinator round every K steps (default 10)")
    p.add_argument("--demand-scale", type=DEMAND_SCALE, default=None, help=DEMAND_SCALE_HELP + "; 3x: near gridlock")
    p.add_argument("--workers", type=WORKERS, default=min(2, os.cpu_count() or 1),
                   help="parallel SUMO processes (default: min(2, CPUs) = %(default)s)")
    p.add_argument("--out", type=nonempty_text, required=True, help="output folder (jobs/, summary.json, figures)")
    add_overwrite(p)
    add_demand_arguments(p)


def main(args: argparse.Namespace) -> int:
    net_arg, demand = user_demand(args)
    if args.methods is None:
        args.methods = ["baseline", "paper", "ours"] + (["floor"] if demand is None else [])
    targets, methods, eps = args.target, args.methods, args.ldp_eps
    scenarios = scenario_names(args, "evening") if demand is None else [demand.label()]
    if demand is not None and "floor" in methods:
        raise CliError("--methods floor needs a generated scenario (a user's demand draws RVs uniformly already); drop it")
    if demand is not None and args.rv_share is not None and len(targets) > 1:
        raise CliError("--rv-share gives one RV share; give one --target with it")
    steps = window_steps(demand, args.steps)
    scale = demand_scale_for(net_arg, args.demand_scale)
    net = resolve_network(net_arg)
    check_against(demand, net, steps)
    fc = check_forecaster(args.forecaster, net)
    if demand is not None and args.rv_share is not None:
        demand = replace(demand, rv_share=args.rv_share)
    if demand is None or demand.rv_share is None:
        for t in targets:
            if t + 0.05 > 1.0:
                print(f"target {t}: RVs spawn at rate 1.0 (target + 0.05 = {t + 0.05:.4g} is capped)", file=sys.stderr)
    jobs = [
        RouteJob(str(net.path), s, t, seed, m, steps, fc if m in LEARNED else None, None, args.period,
                 scale, demand)
        for s in scenarios for t in targets for seed in range(args.seeds) for m in methods
    ]  # fmt: skip
    jobs += [
        RouteJob(str(net.path), s, t, seed, "ours", steps, fc, e, args.period, scale, demand)
        for s in scenarios for t in targets for seed in range(args.seeds) for e in eps
    ]  # fmt: skip
    identity = config_of(args, net_sha256=net.sha256, **forecaster_identity(fc), demand=demand.identity() if demand else None)
    with claim_folder(args.out, "mtjax experiment route-selection", identity, overwrite=args.overwrite) as folder:
        return _run(args, jobs, net, fc, folder, scenarios, steps, demand, scale)


def _run(args: argparse.Namespace, jobs: list[RouteJob], net, fc: str | None, folder, scenarios, steps, demand,
         scale: float) -> int:  # fmt: skip
    targets, methods, eps = args.target, args.methods, args.ldp_eps
    out = folder.path
    for name in ("jobs", "summary.json", "summary.md", "edge_hist.png", "edge_shortage.png"):
        folder.own(name)
    t0 = time.perf_counter()
    failed = run_jobs(jobs, out / "jobs", args.workers, label="route-selection")
    config = {
        "command": "mtjax experiment route-selection " + " ".join(sys.argv[3:]),
        "net": str(net.path), "net_sha256": net.sha256, "scenarios": scenarios, "targets": targets,
        "seeds": args.seeds, "steps": steps, "methods": methods, "demand": asdict(demand) if demand else None, "forecaster": fc, "ldp_eps": eps,
        "period_steps": args.period, "demand_scale": scale, "primary_definition": PRIMARY_SI,
    }  # fmt: skip
    summary = summarize(jobs, out / "jobs", config)
    summary["wall_s"] = round(time.perf_counter() - t0, 1)
    summary["failed"] = failed
    summary["aggregate"] = aggregate(summary)
    write_json_atomic(out / "summary.json", summary)
    write_text_atomic(out / "summary.md", aggregate_markdown(summary))
    figs = _figures(summary, jobs, out / "jobs", out, net)
    _print_table(summary)
    print(f"wrote {out / 'summary.json'}" + (f" and {', '.join(figs)}" if figs else ""))
    if failed:
        print(f"{len(failed)} job(s) failed; first: {failed[0]}", file=sys.stderr)
        return 1
    return 0


def aggregate(summary: dict) -> list[dict]:
    """Mean and standard deviation over seeds per (scenario, target)."""
    cells: dict[tuple, list[dict]] = {}
    for r in summary["runs"]:
        cells.setdefault((r["scenario"], r["target"]), []).append(r)
    keys = ("overall_rv_share", "si_baseline", "si_paper", "si_ours", "si_floor", "reduction", "reduction_paper",
            "reduction_common", "reduction_common_paper", "reroutes_paper", "reroutes_ours", "extra_vkm_paper",
            "extra_vkm_ours", "framework_ms_per_step_paper", "framework_ms_per_step_ours")  # fmt: skip
    out = []
    for (scen, target), rows in sorted(cells.items()):
        agg = {"scenario": scen, "target": target, "seeds": len(rows)}
        for k in keys:
            vals = [r[k] for r in rows if isinstance(r.get(k), (int, float))]
            if vals:
                agg[k] = {"mean": float(np.mean(vals)), "std": float(np.std(vals, ddof=1)) if len(vals) > 1 else 0.0}
        out.append(agg)
    return out


def aggregate_markdown(summary: dict) -> str:
    """The per-cell table (mean ± std over seeds) as markdown."""
    lines = [
        "| scenario | target | seeds | RV share | SI baseline | SI paper | SI ours | SI floor | reduction paper | "
        "reduction ours | reduction ours (common segments) | re-routings ours | extra veh-km ours | framework ms/step ours |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for a in aggregate(summary):
        def f(k, pct=False, digits=3):
            v = a.get(k)
            if v is None:
                return "-"
            m, sd = (100 * v["mean"], 100 * v["std"]) if pct else (v["mean"], v["std"])
            return f"{m:.{digits}f} ± {sd:.{digits}f}" + (" %" if pct else "")
        lines.append(
            f"| {a['scenario']} | {a['target']} | {a['seeds']} | {f('overall_rv_share')} | {f('si_baseline')} | "
            f"{f('si_paper')} | {f('si_ours')} | {f('si_floor')} | {f('reduction_paper', True, 1)} | "
            f"{f('reduction', True, 1)} | {f('reduction_common', True, 1)} | {f('reroutes_ours', digits=0)} | "
            f"{f('extra_vkm_ours', True, 2)} | {f('framework_ms_per_step_ours', digits=1)} |"
        )
    if summary.get("ldp"):
        lines += ["", "| scenario | target | epsilon | seeds | SI ours with LDP |", "|---|---|---|---|---|"]
        cells: dict[tuple, list[float]] = {}
        for r in summary["ldp"]:
            cells.setdefault((r["scenario"], r["target"], r["epsilon"]), []).append(r["si"])
        for (scen, t, e), v in sorted(cells.items()):
            sd = float(np.std(v, ddof=1)) if len(v) > 1 else 0.0
            lines.append(f"| {scen} | {t} | {e} | {len(v)} | {np.mean(v):.4f} ± {sd:.4f} |")
    return "\n".join(lines) + "\n"


def _print_table(summary: dict) -> None:
    """One line per (scenario, target, seed): the primary (vehicle-weighted) index per method, reductions, RV head share."""
    runs = summary["runs"]
    sw = max([8, *(len(r["scenario"]) for r in runs)])
    methods = [m for m in ("baseline", "paper", "ours", "aimed", "floor") if any(f"si_{m}" in r for r in runs)]
    head = [m for m in ("baseline", "ours", "aimed") if m in methods]
    print(f"{'scenario':{sw}} {'target':>6} {'seed':>4} {'share':>6} " + " ".join(f"{'SI ' + m:>12}" for m in methods)
          + f" {'red.ours':>8} {'red.aimed':>9} " + " ".join(f"{'head ' + m:>13}" for m in head)
          + f" {'reroutes':>8} {'+vkm':>7} {'telep':>5} {'backlog':>7}")  # fmt: skip
    for r in runs:
        f = lambda k, w=8: f"{r[k]:{w}.4f}" if isinstance(r.get(k), float) else f"{'-':>{w}}"  # noqa: E731
        telep = max([v for k, v in r.items() if k.startswith("teleports_")] or [0])
        backlog = max([v for k, v in r.items() if k.startswith("backlog_max_")] or [0])
        print(f"{r['scenario']:{sw}} {r['target']:6.2f} {r['seed']:4d} {r.get('overall_rv_share', float('nan')):6.3f} "
              + " ".join(f(f"si_{m}", 12) for m in methods) + f" {f('reduction')} {f('reduction_aimed', 9)} "
              + " ".join(f(f"rv_head_share_{m}", 13) for m in head)
              + f" {r.get('reroutes_ours', r.get('reroutes_aimed', '-')):>8} {f('extra_vkm_ours', 7)} {telep:5d} {backlog:7d}")  # fmt: skip
