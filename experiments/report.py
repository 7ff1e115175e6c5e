"""``mtjax report SWEEP.toml [...]``: the sweep store(s) -> a Markdown report (``--out``, default ``results/REPORT.md``) with tables and figures.

Reads only rows of jobs the given sweeps expand to (a store may hold other
jobs too), so a report always matches its configs. Every cell gives the mean
and the 95 % confidence interval over seeds (Student t, ``n - 1`` degrees of
freedom); reductions are paired per seed (same demand). The forecasting
table comes from ``mtjax-bench forecast --json`` result files (errors pooled
over the test runs' windows, as the benchmark reports them).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from experiments.common import CliError, add_overwrite
from experiments.report_coordination import scenario_key
from experiments.validate import nonempty_text
from experiments.outdir import MANIFEST, claim_file, claim_folder
from mtjax.files import write_text_atomic
from experiments.stats import mean_ci

REPO = Path(__file__).resolve().parents[1]
DEFAULT_OUT = Path("results") / "REPORT.md"  # never the committed experiments/REPORT.md unless asked
TITLE = "# mtjax reproduction report"  # the first line: how an existing report is recognised as one to replace
DEFAULT_FORECASTS = sorted((REPO / "experiments" / "results" / "forecast").glob("*.json"))

PAPER_FORECAST = {  # the paper's Table "forecasting_comparison" (RV rate), CONST / VAR / DCRNN / Ours
    (10, "mae"): (0.898, 0.099, 0.069, 0.068), (10, "rmse"): (1.364, 0.201, 0.187, 0.117), (10, "mape"): (1.097, 0.123, 0.093, 0.092),
    (50, "mae"): (1.102, 0.125, 0.105, 0.101), (50, "rmse"): (1.672, 0.252, 0.237, 0.138), (50, "mape"): (1.341, 0.174, 0.149, 0.138),
    (100, "mae"): (1.505, 0.145, 0.119, 0.109), (100, "rmse"): (2.283, 0.273, 0.251, 0.144), (100, "mape"): (1.824, 0.195, 0.167, 0.150),
}  # fmt: skip
MODEL_ORDER = ("const", "var", "dcrnn", "propagation")


def fmt(m: float, h: float, digits: int = 3, pct: bool = False) -> str:
    if not np.isfinite(m):
        return "–"
    scale, unit = (100.0, " %") if pct else (1.0, "")
    text = f"{m * scale:.{digits}f}"
    return text + (f" ± {h * scale:.{digits}f}" if np.isfinite(h) else "") + unit


def _sweep_rows(paths: list[Path]):
    """``(configs, rows by kind, origin)`` for the jobs of the given sweep files; ``origin``: job key -> sweep file name."""
    from experiments.sweep.config import SweepConfigError, load_sweep
    from experiments.sweep.jobs import expand
    from experiments.sweep.store import SweepStore

    configs, rows, origin = [], defaultdict(list), {}
    for p in paths:
        try:
            cfg = load_sweep(p)
        except SweepConfigError as exc:
            raise CliError(str(exc)) from None
        jobs = {j.key(): j for j in expand(cfg)}
        found = {}
        if cfg.store.exists():
            with SweepStore(cfg.store) as store:
                found = {r.key: r for r in store.rows() if r.key in jobs}
        done = [r for r in found.values() if r.status == "done"]
        configs.append({"file": str(p), "toml": Path(p).read_text(), "jobs": len(jobs), "done": len(done),
                        "failed": sum(r.status == "failed" for r in found.values()),
                        "job_wall_s": round(sum(r.wall_s or 0 for r in done), 1),
                        "span_s": _span(done), "store": str(cfg.store)})  # fmt: skip
        for r in done:
            if r.key in origin:  # the same job in two sweeps (a shared store): reported once
                continue
            rows[r.kind].append(r)
            origin[r.key] = Path(p).name
    return configs, rows, origin


def _made_by(rows, kind: str, origin: dict[str, str]) -> str:
    """Caption suffix naming the sweep files and table the rows came from."""
    files = sorted({origin.get(r.key, "?") for r in rows})
    return f"made by `mtjax report` from the `[{kind}]` table of {', '.join(f'`{f}`' for f in files)}"


def _span(rows) -> float | None:
    """Seconds from the first to the last finished job (the sweep's wall time, when run in one go)."""
    stamps = sorted(r.finished_at for r in rows if r.finished_at)
    if len(stamps) < 2:
        return None
    first = next((r for r in rows if r.finished_at == stamps[0]), None)
    return round(float(stamps[-1]) - float(stamps[0]) + float(first.wall_s or 0), 1)


def _net_name(path: str) -> str:
    name = Path(path).name.split(".")[0]
    return "berlin_drt" if name == "osm" and "DRT" in path else name


# ---------------------------------------------------------------- forecasting
def _context_steps(doc: dict) -> int:
    """History steps every model of a result file had (older files: their ``history``)."""
    return int(doc.get("context_steps", doc.get("history", 1)))


def forecast_doc_problem(doc: dict) -> str | None:
    """What a ``forecast.json`` lacks for :func:`forecast_section`, in words, or None."""
    def number_or_none(v) -> bool:
        return v is None or (isinstance(v, (int, float)) and not isinstance(v, bool))

    horizons, results = doc.get("horizons"), doc.get("results")
    if not isinstance(doc.get("target"), str) or not isinstance(doc.get("data"), str):
        return "target and data must be strings"
    if not isinstance(horizons, list) or not horizons or not all(isinstance(h, int) for h in horizons):
        return f"horizons must be a list of step counts, got {horizons!r:.40}"
    if not isinstance(doc.get("windows"), int) or not isinstance(doc.get("split", ""), str):
        return "windows must be a count and split a string"
    if not isinstance(doc.get("models"), list) or not isinstance(results, dict):
        return "models must be a list and results an object"
    for model, per_h in results.items():
        if not isinstance(per_h, dict) or not all(isinstance(m, dict) for m in per_h.values()):
            return f"results.{model} must map horizons to metrics"
        for h, metrics in per_h.items():
            bad = [k for k, v in metrics.items() if not number_or_none(v)]
            if bad:
                return f"results.{model}.{h}.{bad[0]} is {metrics[bad[0]]!r:.30}, not a number"
    for key in ("fit_s", "context_steps", "history"):
        v = doc.get(key)
        if v is not None and not (isinstance(v, dict) if key == "fit_s" else isinstance(v, int)):
            return f"{key} is {v!r:.30}"
    return None


def forecast_section(files: list[Path]) -> list[str]:
    by_target: dict[str, dict] = defaultdict(dict)
    meta = {}
    for f in files:
        doc = json.loads(Path(f).read_text())
        by_target[doc["target"]].update(doc["results"])
        meta.setdefault(doc["target"], []).append((Path(f).name, doc))
    if not by_target:
        return ["No forecasting results were given (`--forecast`)."]
    out = []
    for target, results in by_target.items():
        models = [m for m in MODEL_ORDER if m in results]
        docs = meta[target]
        d0 = docs[0][1]
        windows = {(d["windows"], _context_steps(d)) for _, d in docs}
        if len(windows) == 1:
            (n_win, ctx), = windows
            where = f"{n_win} windows (each from step {ctx - 1} on, where every model has its {ctx} steps of input)"
        else:  # files scored on different windows: say so rather than merge silently
            where = "**different windows per file** (" + "; ".join(
                f"`{n}`: {d['windows']} from step {_context_steps(d) - 1}" for n, d in docs) + ")"
        out += [f"### Forecast target: `{target}`", "",
                f"Data `{Path(d0['data']).name}` ({d0['split']}), {where}, horizons {d0['horizons']}; "
                f"from {', '.join(f'`{n}`' for n, _ in docs)}. Errors are pooled over the test runs' windows "
                "(the benchmark's definition), so no seed interval is given. Best per row in **bold**.", ""]  # fmt: skip
        head = "| horizon | metric | " + " | ".join(m.upper() if m != "propagation" else "propagation (ours)" for m in models)
        paper = target == "rv_rate"
        out += [head + (" | paper: CONST / VAR / DCRNN / ours |" if paper else " |"),
                "|---|---|" + "---|" * len(models) + ("---|" if paper else "")]  # fmt: skip
        for h in d0["horizons"]:
            for metric in ("mae", "rmse", "mape"):
                vals = [results[m].get(str(h), {}).get(metric) for m in models]
                best = min((v for v in vals if v is not None), default=None)
                cells = [("–" if v is None else (f"**{v:.4f}**" if v == best else f"{v:.4f}")) for v in vals]
                row = f"| {h} | {metric.upper()} | " + " | ".join(cells) + " |"
                if paper and (h, metric) in PAPER_FORECAST:
                    row += " " + " / ".join(f"{x:.3f}" for x in PAPER_FORECAST[(h, metric)]) + " |"
                out.append(row)
        fit = {m: d.get("fit_s", {}).get(m) for _, d in docs for m in d.get("fit_s", {})}
        if "dcrnn" in models:
            size = next((d["info"]["dcrnn"].get("size") for _, d in docs if "dcrnn" in d.get("info", {})), None)
            ran = (f"{size['layers']} layers x {size['units']} units, K = {size['diffusion_steps']}" if size
                   else "not recorded in its result file (see the command in docs/forecasting.md)")
            out += ["", f"DCRNN size: {ran}; the published size is 2 layers x 64 units, K = 2."]
        cached = any(d.get("compile_cache") for _, d in docs)
        note = (" (the JAX models' times include XLA compilation unless JAX's persistent compilation cache, on "
                "in these runs, already held their shapes; see docs/forecasting.md)") if cached else ""
        prop = next((d["info"]["propagation"] for _, d in docs if "propagation" in d.get("info", {})), None)
        if prop and prop.get("val_mae"):
            scores = ", ".join(f"{k} {v:.4g}" for k, v in prop["val_mae"].items())
            out += ["", f"Propagation kept its `{prop.get('fit_on')}` fit (validation MAE: {scores}; see docs/forecasting.md)."]
        out += ["", "Fit seconds: " + ", ".join(f"{m} {fit[m]:.1f}" for m in models if fit.get(m) is not None)
                + note, ""]

    def command(d: dict) -> str:
        ctx = _context_steps(d)
        forced = f" --context {ctx}" if ctx > d.get("history", 1) and "propagation" not in d["models"] else ""
        horizons = f" --horizons {','.join(map(str, d['horizons']))}" if list(d["horizons"]) != [10, 50, 100] else ""
        quick = " --quick" if d.get("quick") else ""
        return (f"`mtjax-bench forecast --data {Path(d['data']).name} --models {','.join(d['models'])} "
                f"--target {d['target']}{forced}{horizons}{quick}`")

    quick = [n for docs in meta.values() for n, d in docs if d.get("quick")]
    if quick:  # a smoke run's numbers are not the benchmark's
        out.append(f"**{', '.join(f'`{n}`' for n in quick)}: `--quick` runs (a smoke test: a tiny DCRNN, at most "
                   "8 windows); not the benchmark's figures.**")
    out.append("Commands: " + "; ".join(command(d) for docs in meta.values() for _, d in docs))
    return out


# ---------------------------------------------------------- route selection
def route_section(rows, fig_dir: Path, rel: str, origin: dict[str, str]) -> list[str]:
    from experiments.figures import as_array, grouped_bars, shortage_histogram, shortage_map
    from sumo_shell.network import load_network

    if not rows:
        return ["No route-selection jobs in the given sweeps (their stores, if any, hold none of these jobs)."]
    cells: dict[tuple, dict[int, dict]] = defaultdict(dict)
    for r in rows:
        j = r.result["job"]
        cells[(j["net"], j["scenario"], j["target"], j["method"])][j["seed"]] = r.result
    nets = sorted({k[0] for k in cells})
    out = []
    for net_path in nets:
        name = _net_name(net_path)
        made_by = _made_by([r for r in rows if r.result["job"]["net"] == net_path], "route_selection", origin)
        keys = sorted({(k[1], k[2]) for k in cells if k[0] == net_path}, key=lambda x: (scenario_key(x[0]), x[1]))
        methods = [m for m in ("baseline", "paper", "ours", "aimed", "floor") if any((net_path, s, t, m) in cells for s, t in keys)]
        routed = [m for m in ("ours", "aimed") if m in methods]
        counts = sorted({len(v) for k, v in cells.items() if k[0] == net_path})
        n_seeds = f"{counts[0]}" if len(counts) == 1 else f"{counts[0]}-{counts[-1]}"
        out += [f"### {name}: shortage index ({n_seeds} seeds per cell)", "",
                "Primary definition ([3/6]): `vehicle_weighted`, the mean over vehicle-seconds of `max(0, P_target - P_e)` "
                "of the segment each vehicle is on (an empty road weighs nothing; `–`: runs from before it was measured). "
                "*Reduction* is `1 - SI_method / SI_baseline` paired per seed. Beside it the paper-era definition "
                "`segment_time_mean` (per segment over the steps it holds vehicles, then over segments: re-routed RVs "
                "touring empty roads lower it) and its common-segment variant, and the RV share of queue-head "
                "vehicle-seconds at the RV-controllable junctions (*head*).", ""]  # fmt: skip
        out += ["| scenario | target | " + " | ".join(f"S.I. {m}" for m in methods) + " | "
                + " | ".join(f"reduction {m}" for m in routed) + " | segment time-mean baseline / ours | "
                "reduction ours (segment time-mean) | common-segment reduction | head " + " / ".join(["baseline", *routed])
                + " | reroutes |",
                "|---|---|" + "---|" * (len(methods) + len(routed)) + "---|---|---|---|---|"]  # fmt: skip
        bars: dict[str, tuple[list, list]] = {m: ([], []) for m in methods}
        groups = []
        for scen, target in keys:
            by = {m: cells.get((net_path, scen, target, m), {}) for m in methods}
            row = [scen, f"{target:.0%}"]
            for m in methods:
                vals = [v["shortage"].get("vehicle_weighted") for v in by[m].values()]
                vals = [x for x in vals if x is not None]
                mu, h, _ = mean_ci(vals) if vals else (float("nan"), float("nan"), 0)
                row.append(fmt(mu, h, 4) if vals else "–")
                bars[m][0].append(mu)
                bars[m][1].append(h)
            groups.append(f"{scen} {target:.0%}")
            for m in routed:
                red = [1 - o["shortage"]["vehicle_weighted"] / b["shortage"]["vehicle_weighted"]
                       for sd, b in by.get("baseline", {}).items() if (o := by[m].get(sd)) is not None
                       and b["shortage"].get("vehicle_weighted") and o["shortage"].get("vehicle_weighted") is not None]  # fmt: skip
                row.append(fmt(*mean_ci(red)[:2], digits=1, pct=True) if red else "–")
            red, common, rer = [], [], []
            stm = {m: [v["shortage"]["segment_time_mean"] for v in by.get(m, {}).values()] for m in ("baseline", "ours")}
            for sd, base in by.get("baseline", {}).items():
                ours = by.get("ours", {}).get(sd)
                if ours is None:
                    continue
                b, o = base["shortage"]["segment_time_mean"], ours["shortage"]["segment_time_mean"]
                red.append(1 - o / b if b > 0 else np.nan)
                bv, ov = as_array(base["per_segment_si"]), as_array(ours["per_segment_si"])
                both = np.isfinite(bv) & np.isfinite(ov)
                common.append(1 - ov[both].mean() / bv[both].mean() if both.any() and bv[both].mean() > 0 else np.nan)
                rer.append(ours["controller"].get("reroutes", 0))
            heads = []
            for m in ["baseline", *routed]:
                hv = [v["controller"].get("rv_head_share") for v in by.get(m, {}).values()]
                hv = [x for x in hv if x is not None]
                heads.append(f"{np.mean(hv):.3f}" if hv else "–")
            row += [" / ".join(f"{np.mean(stm[m]):.4f}" if stm[m] else "–" for m in ("baseline", "ours")),
                    fmt(*mean_ci(red)[:2], digits=1, pct=True), fmt(*mean_ci(common)[:2], digits=1, pct=True),
                    " / ".join(heads), fmt(*mean_ci(rer)[:2], digits=0)]  # fmt: skip
            out.append("| " + " | ".join(row) + " |")
        out += [""] + _definition_table(cells, net_path, keys, [m for m in ("paper", "ours", "aimed", "floor") if m in methods])
        figs = []
        p = grouped_bars(groups, bars, fig_dir / f"rs_avg_si_{name}.png", ylabel="average shortage index",
                         title=f"{name}: average shortage index, mean ± 95 % CI over seeds")  # fmt: skip
        figs.append(("Average shortage index per scenario and target (the paper's Fig. shortplot)", p))
        net = load_network(net_path)
        scen, target = next(((s, t) for s, t in keys if s == "evening"), keys[0])  # the map: evening, else the first
        first = min(cells.get((net_path, scen, target, "baseline"), {0: None}))
        shown = {m: as_array(cells[(net_path, scen, target, m)][first]["per_segment_si"])
                 for m in ("baseline", "ours") if first in cells.get((net_path, scen, target, m), {})}  # fmt: skip
        if shown:
            p = shortage_map(net.shapes, shown, target, fig_dir / f"rs_map_{name}.png", title=f"{name}, {scen}, target {target}, seed {first}")
            figs.append((f"Shortage-index map, {scen}, target {target:.0%}, seed {first} (the paper's Fig. edge_shortage_illustration)", p))
        pooled = {m: np.concatenate([as_array(v["per_segment_si"]) for v in cells.get((net_path, scen, target, m), {}).values()])
                  for m in ("baseline", "ours") if cells.get((net_path, scen, target, m))}  # fmt: skip
        if pooled:
            p = shortage_histogram(pooled, fig_dir / f"rs_hist_{name}.png", f"{name}, {scen}, target {target}, all seeds pooled")
            figs.append((f"Per-segment shortage-index histogram, {scen}, target {target:.0%}, all seeds (the paper's Fig. edge_hist)", p))
        out.append("")
        for caption, p in figs:
            out += [f"![{caption}]({rel}/{Path(p).name})", f"*{caption}; {made_by}.*", ""]
    out += ["Paper: the average shortage index falls with our method, by up to 69.4 % (scenario 3, 50 % RV rate).", ""]
    return out


# crowdsensed (the coordinator's own estimates) is left out: the shortest-route baseline runs no coordinator
_DEFINITION_COLUMNS = ("vehicle_weighted", "fixed_set", "segment_time_mean", "common_segments", "pair_mean", "cumulative")


def _definition_si(result: dict, base: dict, definition: str) -> float | None:
    """One run's shortage index under ``definition``, the set-based ones against its seed's ``base`` run:
    ``fixed_set`` over the segments that held vehicles in the baseline (a segment empty in this run counts 0),
    ``common_segments`` over those that held vehicles in both."""
    from experiments.figures import as_array

    if definition in ("fixed_set", "common_segments"):
        b, v = as_array(base["per_segment_si"]), as_array(result["per_segment_si"])
        keep = np.isfinite(b) if definition == "fixed_set" else np.isfinite(b) & np.isfinite(v)
        return float(np.where(np.isfinite(v), v, 0.0)[keep].mean()) if keep.any() else None
    return result["shortage"].get(definition)


def _definition_table(cells: dict, net_path: str, keys: list, methods: list[str]) -> list[str]:
    """Markdown: each method's paired reduction against the baseline (``1 - SI_m / SI_baseline``, mean ± 95 % CI
    over seeds) under every shortage definition; ``–`` where runs from before a definition lack it."""
    if not methods:
        return []
    out = ["Reduction against the shortest-route baseline under every shortage definition (paired per seed; "
           "positive: less shortage). *fixed set*: the segments that held vehicles in the seed's baseline run, a "
           "segment the method's run left empty counting 0; *common segments*: those that held vehicles in both "
           "runs; *cumulative*: per segment RV-steps over vehicle-steps of the run, then the index.", "",
           "| scenario | target | method | seeds | " + " | ".join(d.replace("_", " ") for d in _DEFINITION_COLUMNS) + " |",
           "|---|---|---|---|" + "---|" * len(_DEFINITION_COLUMNS)]  # fmt: skip
    for scen, target in keys:
        base = cells.get((net_path, scen, target, "baseline"), {})
        for m in methods:
            runs = {sd: r for sd, r in cells.get((net_path, scen, target, m), {}).items() if sd in base}
            if not runs:
                continue
            row = [scen, f"{target:.0%}", m, str(len(runs))]
            for d in _DEFINITION_COLUMNS:
                red = []
                for sd, r in runs.items():
                    b, v = _definition_si(base[sd], base[sd], d), _definition_si(r, base[sd], d)
                    if b and v is not None:
                        red.append(1 - v / b)
                row.append(fmt(*mean_ci(red)[:2], digits=1, pct=True) if red else "–")
            out.append("| " + " | ".join(row) + " |")
    return out + [""]


# ------------------------------------------------------------- coordination
def coordination_section(rows, fig_dir: Path, rel: str, origin: dict[str, str]) -> list[str]:
    from experiments.coordination import METHODS, bar_chart, summarize

    if not rows:
        return ["No coordination jobs in the given sweeps (their stores, if any, hold none of these jobs)."]
    out = []
    physics_rows = [r for r in rows if "physics" in r.result]  # runs with an explicit junction physics ([1/6])
    rows = [r for r in rows if "physics" not in r.result]
    if physics_rows:
        from experiments.report_coordination import physics_section

        for net_path in sorted({r.result["job"]["net"] for r in physics_rows}):
            here = [r for r in physics_rows if r.result["job"]["net"] == net_path]
            out += physics_section([r.result for r in here], _net_name(net_path), _made_by(here, "coordination", origin), fig_dir, rel)
    if not rows:
        return out
    by_net = defaultdict(list)  # (network, Stop/Go checkpoint) -> results; NoTL / TL rows join every checkpoint's table
    for net_path in sorted({r.result["job"]["net"] for r in rows}):
        here = [r for r in rows if r.result["job"]["net"] == net_path]
        plain = [r for r in here if not r.result["job"].get("checkpoint")]
        for ck in sorted({r.result["job"]["checkpoint"] for r in here if r.result["job"].get("checkpoint")}) or [None]:
            by_net[(net_path, ck)] = plain + [r for r in here if ck and r.result["job"].get("checkpoint") == ck]
    for (net_path, ck), group_rows in by_net.items():
        results = [r.result for r in group_rows]
        name = _net_name(net_path)
        policy = Path(ck).name if ck else None
        made_by = _made_by(group_rows, "coordination", origin)
        summary = summarize(results, {})
        entered = {(x["scenario"], x["method"], x["rv_rate"], x["seed"]): x["metrics"]["vehicles"] for x in results}
        groups = defaultdict(list)
        for run in summary["runs"]:
            groups[(run["scenario"], run["method"], run["rv_rate"])].append(run)
        tl = {(k[0], k[2]): np.mean([x["avg_waiting_s"] for x in v]) for k, v in groups.items() if k[1] == "tl"}
        wang = {(k[0], k[2]): np.mean([x["avg_waiting_s"] for x in v]) for k, v in groups.items() if k[1] == "wang"}
        out += [f"### {name}: average waiting time of all vehicles over {results[0]['metrics']['steps']} steps"
                + (f", Stop/Go policy `{policy}`" if policy else ""), "",
                "Average waiting: over every vehicle that entered the network (SUMO's waiting definition, "
                "vehicles still driving included). *Entered* and *arrived* show throughput: a vehicle SUMO could "
                "not insert yet (its spawn lane full) waits outside the network and is not counted in the average. "
                "At each RV rate the four methods share one demand: NoTL and TL replay the RL runs' departures "
                "and destinations with every vehicle human-driven.", "",
                "| scenario | method | RV rate | seeds | avg waiting s | vs TL | vs Wang | entered | arrived | collisions | in RV-controlled junctions | teleports |",
                "|---|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
        order = sorted(groups, key=lambda k: (scenario_key(k[0]), k[2], METHODS.index(k[1])))
        for scen, method, rate in order:
            runs = groups[(scen, method, rate)]
            mu, h, n = mean_ci([x["avg_waiting_s"] for x in runs])
            vs_tl = f"{mu / tl[(scen, rate)] - 1:+.1%}" if (scen, rate) in tl and method != "tl" else ""
            vs_w = f"{mu / wang[(scen, rate)] - 1:+.1%}" if method == "ours" and (scen, rate) in wang else ""
            arr = mean_ci([x["arrived"] for x in runs])
            ent = mean_ci([entered[(scen, method, rate, x["seed"])] for x in runs])
            out.append(f"| {scen} | {method} | {rate:.0%} | {n} | {fmt(mu, h, 1)} | {vs_tl} | {vs_w} | "
                       f"{fmt(ent[0], ent[1], 0)} | {fmt(arr[0], arr[1], 0)} | {sum(x['collisions'] for x in runs)} | {sum(x['junction_collisions'] for x in runs)} | "
                       f"{sum(x['teleports'] for x in runs)} |")  # fmt: skip
        p = bar_chart(summary, fig_dir / (f"coordination_{name}" + (f"_{policy}" if policy else "") + ".png"))
        cap = "Average waiting time per method, RV rate and scenario, mean ± 95 % CI (the paper's Fig. eval)"
        out += ["", f"![{cap}]({rel}/{p.name})", f"*{cap}; {made_by}.*", ""]
    out += ["Paper: ours below Wang at every RV rate, below TL from 50 % (−27 % vs Wang at 50 %, scenario 3); Wang below TL from 60 %.", ""]
    return out


FIGURES = "report_figures"  # the folder beside the report that holds its figures


def build_report(sweeps: list[Path], forecasts: list[Path], out: Path, findings: Path | None = None) -> str:
    """The report's Markdown (``findings``: a Markdown file put first); figures go to ``report_figures/`` beside ``out``."""
    fig_dir = out.parent / FIGURES
    fig_dir.mkdir(parents=True, exist_ok=True)
    rel = os.path.relpath(fig_dir, out.parent)
    configs, rows, origin = _sweep_rows(sweeps)
    lines = [TITLE, "",
             f"Generated by `mtjax report {' '.join(str(s) for s in sweeps)}` on {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())} "
             f"({platform.machine()}, {os.cpu_count()} CPUs). Every number below is read from the sweep stores; "
             "mean ± 95 % CI over seeds unless stated.", ""]  # fmt: skip
    if findings is not None:
        lines += ["## Findings", "", f"*(hand-written, from `{findings.name}`; the tables below are generated)*", "",
                  findings.read_text(encoding="utf-8").strip(), ""]  # fmt: skip
    lines += ["## Sweeps", ""]
    for c in configs:
        span = f", {c['span_s'] / 60:.0f} min from first to last job" if c["span_s"] else ""
        lines += [f"- `{c['file']}`: {c['done']} of {c['jobs']} jobs done, {c['failed']} failed; "
                  f"{c['job_wall_s'] / 3600:.2f} h of job time{span}. Store `{Path(c['store']).name}`."]  # fmt: skip
    lines += ["", "## Forecasting (the paper's Table I)", ""] + forecast_section(forecasts)
    lines += ["", "## Route selection: shortage index", ""] + route_section(rows.get("route_selection", []), fig_dir, rel, origin)
    lines += ["", "## Intersection coordination", ""] + coordination_section(rows.get("coordination", []), fig_dir, rel, origin)
    lines += ["", "## Sweep configs", ""]
    for c in configs:
        lines += [f"`{c['file']}`:", "", "```toml", c["toml"].rstrip(), "```", ""]
    return "\n".join(lines) + "\n"


def _earlier_figures(fig_dir: Path, out: Path) -> bool:
    """A ``report_figures/`` written before the folder had a manifest: only ``.png`` files, beside an mtjax
    report. It is adopted (figures of the same names are replaced, nothing is removed)."""
    if not fig_dir.is_dir() or (fig_dir / MANIFEST).exists() or not (out.is_file() and _is_report(out)):
        return False
    return all(p.is_file() and p.suffix == ".png" for p in fig_dir.iterdir())


def _is_report(path: Path) -> bool:
    try:
        with open(path, encoding="utf-8", errors="replace") as fh:
            return fh.readline().rstrip("\n") == TITLE
    except OSError:
        return False


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("sweeps", nargs="+", help="sweep TOML files whose stores hold the results")
    p.add_argument("--forecast", action="append", default=None,
                   help="`mtjax-bench forecast --json` result file (repeatable; default: experiments/results/forecast/*.json)")
    p.add_argument("--findings", default=None, help="a Markdown file of hand-written findings to put first")
    p.add_argument("--out", type=nonempty_text, default=str(DEFAULT_OUT), help="report path (default results/REPORT.md); figures go to report_figures/ beside it; an existing file "
                   "is replaced only if it is an mtjax report (or with --overwrite)")
    add_overwrite(p)


def main(args: argparse.Namespace) -> int:
    sweeps = [Path(s) for s in args.sweeps]
    for s in sweeps:
        if not s.exists():
            raise CliError(f"sweep file not found: {s}")
    forecasts = [Path(f) for f in args.forecast] if args.forecast else DEFAULT_FORECASTS
    for f in forecasts:
        if not f.exists():
            raise CliError(f"forecast result file not found: {f}")
        try:
            doc = json.loads(f.read_text())
            problem = None if isinstance(doc, dict) and {"target", "results", "data", "command"} <= set(doc) \
                else "it lacks target, results, data or command"
        except (OSError, UnicodeDecodeError, ValueError):
            problem = "it is not JSON"
        problem = problem or forecast_doc_problem(doc)
        if problem:
            raise CliError(f"--forecast {f}: not a result file of `mtjax-bench forecast --out` (forecast.json): {problem}")
    findings = Path(args.findings) if args.findings else None
    if findings is not None:
        if not findings.is_file():
            raise CliError(f"--findings {findings}: " + ("a folder, not a file" if findings.is_dir() else "file not found"))
        try:
            findings.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise CliError(f"--findings {findings}: cannot read it as UTF-8 Markdown ({exc})") from None
    out = claim_file(args.out, overwrite=args.overwrite, ours=_is_report)
    # The figures folder is claimed too: a folder of the user's named report_figures is never written into.
    fig_dir = out.parent / FIGURES
    with claim_folder(fig_dir, "mtjax report", {"figures_of": out.name},
                      overwrite=args.overwrite or _earlier_figures(fig_dir, out), flag="the figures folder") as folder:
        text = build_report(sweeps, forecasts, out, findings)
        for name in sorted(set(re.findall(rf"\]\({re.escape(FIGURES)}/([^)/]+)\)", text))):
            folder.own(name)
    write_text_atomic(out, text)
    print(f"wrote {out} ({len(text.splitlines())} lines)", file=sys.stderr)
    return 0
