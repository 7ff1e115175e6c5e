"""The coordination part of the report under explicit junction physics ([1/6]).

For every network and physics mode: per scenario a table of every method at every RV rate (average
waiting with its 95 % CI, the ratio to TL and to the best no-control baseline, entered and arrived
vehicles, collisions as distinct vehicle pairs split by who and where, teleports); a targets table
(the best RV-controlled method against the best no-control baseline and TL, with the throughput
condition); the hybrid selection per cell; and the bar chart. Pure reading of sweep results.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np

from experiments.stats import mean_ci

__all__ = ["physics_section", "NO_CONTROL", "RV_CONTROLLED", "targets", "scenario_key", "ordered_scenarios"]

NO_CONTROL = ("notl", "tl", "rv", "tl_rv", "hybrid_rv")
RV_CONTROLLED = ("phase", "hybrid", "wang", "ours", "resv_go", "phase_routed", "hybrid_routed", "hybrid_aimed", "learned")
PHYSICS_TEXT = {
    "priority": "the RV-controlled junctions unsignalized (priority junctions): human drivers yield by SUMO's rules",
    "allgreen": "the paper's reference code: the lights at the RV-controlled junctions forced to all-green `G`, "
                "so no driver yields there",
}  # fmt: skip
SCENARIOS = ("morning", "evening", "night")


def scenario_key(name: str) -> tuple:
    """Sort key of scenario labels: the times of day first, in order, then users' demands by name."""
    return (SCENARIOS.index(name), "") if name in SCENARIOS else (len(SCENARIOS), name)


def ordered_scenarios(cells) -> list[str]:
    """The scenario labels of ``cells`` (keys ``(scenario, ...)``), in report order."""
    return sorted({k[0] for k in cells}, key=scenario_key)
THROUGHPUT_TOLERANCE = 0.005  # entered / arrived at least 99.5 % of the baseline's (a vehicle or two of insertion jitter)


def _cells(results: list[dict]) -> dict:
    """``(scenario, method, rate) -> {"wait": [...], "entered", "arrived", ...}`` over seeds."""
    out: dict = defaultdict(lambda: defaultdict(list))
    for r in results:
        c = out[(r["scenario"], r["method"], r["rv_rate"])]
        pairs = r.get("collision_pairs") or {}
        c["wait"].append(r["avg_waiting_s"])
        c["entered"].append(r["metrics"]["vehicles"])
        c["arrived"].append(r["arrived"])
        c["teleports"].append(r["teleports"])
        c["vkm"].append(r["metrics"].get("vehicle_km", float("nan")))
        if (r.get("shortage") or {}).get("vehicle_weighted") is not None:
            c["si_vw"].append(r["shortage"]["vehicle_weighted"])
        if (r.get("controller") or {}).get("rv_head_share") is not None:
            c["head"].append(r["controller"]["rv_head_share"])
        c["in_rv"].append((pairs.get("inside_rv_controlled") or {}).get("total", 0))
        for k in ("inside_rv_rv", "inside_rv_hv", "inside_hv_hv", "outside"):
            c[k].append(pairs.get(k, 0))
        if r.get("hybrid_selection"):
            c["selection"].append(r["hybrid_selection"])
    return out


def _mean(xs) -> float:
    return float(np.mean(xs)) if len(xs) else float("nan")


def targets(cells: dict, scenario: str, rate: float) -> dict | None:
    """The best RV-controlled method against the best no-control baseline and TL in one cell."""
    base = {m: cells[(scenario, m, rate)] for m in NO_CONTROL if (scenario, m, rate) in cells}
    ctrl = {m: cells[(scenario, m, rate)] for m in RV_CONTROLLED if (scenario, m, rate) in cells}
    if not base or not ctrl:
        return None
    bm = min(base, key=lambda m: _mean(base[m]["wait"]))
    cm = min(ctrl, key=lambda m: _mean(ctrl[m]["wait"]))
    b, c = base[bm], ctrl[cm]
    tl = _mean(base["tl"]["wait"]) if "tl" in base else float("nan")
    notl = _mean(base["notl"]["wait"]) if "notl" in base else float("nan")
    return {
        "best_baseline": bm, "baseline_s": _mean(b["wait"]), "best_control": cm, "control_s": _mean(c["wait"]),
        "vs_baseline": _mean(c["wait"]) / _mean(b["wait"]), "vs_tl": _mean(c["wait"]) / tl, "vs_notl": _mean(c["wait"]) / notl,
        "throughput_ok": _mean(c["entered"]) >= (1.0 - THROUGHPUT_TOLERANCE) * _mean(b["entered"])
        and _mean(c["arrived"]) >= (1.0 - THROUGHPUT_TOLERANCE) * _mean(b["arrived"]),
        "entered": (_mean(c["entered"]), _mean(b["entered"])), "arrived": (_mean(c["arrived"]), _mean(b["arrived"])),
        "in_rv_collisions": int(sum(c["in_rv"])),
        "in_rv_collisions_all": {m: int(sum(ctrl[m]["in_rv"])) for m in ctrl},
    }  # fmt: skip


def _goal(scenario: str, rate: float) -> tuple[str, callable]:
    if scenario == "night":
        return "≤ 1.1x NoTL", lambda t: t["vs_notl"] <= 1.1
    if rate >= 0.95:
        return "≤ 0.6x TL", lambda t: t["vs_tl"] <= 0.6
    if rate >= 0.8:
        return "≤ 0.85x best baseline and ≤ 0.7x TL", lambda t: t["vs_baseline"] <= 0.85 and t["vs_tl"] <= 0.7
    if rate >= 0.6:
        return "≤ 0.85x best baseline", lambda t: t["vs_baseline"] <= 0.85
    return "–", lambda t: True


def physics_section(results: list[dict], name: str, made_by: str, fig_dir: Path, rel: str) -> list[str]:
    """Markdown lines for one network: a block per physics mode."""
    from experiments.coordination import METHODS, bar_chart, summarize

    out: list[str] = []
    for physics in sorted({r.get("physics", "priority") for r in results}, key=lambda p: (p != "priority", p)):
        here = [r for r in results if r.get("physics", "priority") == physics]
        cells = _cells(here)
        steps = here[0]["metrics"]["steps"]
        out += [f"### {name}, physics `{physics}`: average waiting of all vehicles over {steps} steps", "",
                f"Physics `{physics}`: {PHYSICS_TEXT.get(physics, physics)}; SUMO's junction collision check on "
                "(`--collision.check-junctions true`). Collisions are distinct vehicle pairs: *in RV-ctrl* inside "
                "the junctions the run's RVs controlled; *in cand.* inside any of the candidate (formerly signalized "
                "3-/4-leg) junctions, split RV-RV / RV-HV / HV-HV; *outside* elsewhere. Average waiting is over "
                "every vehicle that entered; *entered* and *arrived* show throughput. At one RV rate every method "
                "shares one demand (NoTL and TL with every vehicle human-driven).", ""]  # fmt: skip
        for scen in ordered_scenarios(cells):
            out += [f"**{scen}**", "",
                    "| RV rate | method | seeds | avg waiting s | vs TL | vs best no-control | entered | arrived | "
                    "in RV-ctrl | in cand. RV-RV/RV-HV/HV-HV | outside | teleports |",
                    "|---|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
            rates = sorted({k[2] for k in cells if k[0] == scen})
            for rate in rates:
                t = targets(cells, scen, rate)
                tl = _mean(cells[(scen, "tl", rate)]["wait"]) if (scen, "tl", rate) in cells else float("nan")
                for m in [m for m in METHODS if (scen, m, rate) in cells]:
                    c = cells[(scen, m, rate)]
                    mu, h, n = mean_ci(c["wait"])
                    ent, arr = mean_ci(c["entered"]), mean_ci(c["arrived"])
                    vs_tl = f"{mu / tl:.2f}x" if np.isfinite(tl) and m != "tl" else ""
                    vs_b = f"{mu / t['baseline_s']:.2f}x" if t and m != t["best_baseline"] else ("best" if t else "")
                    out.append(
                        f"| {rate:.0%} | {m} | {n} | {_fmt(mu, h)} | {vs_tl} | {vs_b} | {ent[0]:.0f} | {arr[0]:.0f} | "
                        f"{sum(c['in_rv'])} | {sum(c['inside_rv_rv'])}/{sum(c['inside_rv_hv'])}/{sum(c['inside_hv_hv'])} | "
                        f"{sum(c['outside'])} | {sum(c['teleports'])} |"
                    )  # fmt: skip
            out.append("")
        out += [f"**Targets ({physics})**: the best RV-controlled method against the best no-control baseline "
                "(`notl`, `tl`, `rv`, `tl_rv`, `hybrid_rv`) and TL; it must let at least as many vehicles enter and "
                "arrive as that baseline (within 0.5 %: insertion jitter of a vehicle or two), with no collision "
                "inside the junctions it controlled.", "",
                "| scenario | RV rate | best no-control | s | best RV-controlled | s | vs baseline | vs TL | vs NoTL | "
                "entered / arrived vs baseline | its collisions in RV-ctrl | every controller's | goal | met |",
                "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
        for scen in ordered_scenarios(cells):
            for rate in sorted({k[2] for k in cells if k[0] == scen}):
                t = targets(cells, scen, rate)
                if t is None:
                    continue
                goal, ok = _goal(scen, rate)
                met = ok(t) and t["throughput_ok"] and t["in_rv_collisions"] == 0
                out.append(
                    f"| {scen} | {rate:.0%} | {t['best_baseline']} | {t['baseline_s']:.1f} | {t['best_control']} | "
                    f"{t['control_s']:.1f} | {t['vs_baseline']:.2f}x | {t['vs_tl']:.2f}x | {t['vs_notl']:.2f}x | "
                    f"{t['entered'][0]:.0f} / {t['arrived'][0]:.0f} vs {t['entered'][1]:.0f} / {t['arrived'][1]:.0f}"
                    f" ({'ok' if t['throughput_ok'] else 'fewer'}) | {t['in_rv_collisions']} | "
                    f"{', '.join(f'{m} {n}' for m, n in t['in_rv_collisions_all'].items())} | {goal} | {'yes' if met else 'no'} |"
                )  # fmt: skip
        sel = [(k, c["selection"][0]) for k, c in sorted(cells.items()) if c["selection"] and k[1] == "hybrid"]
        if sel:
            out += ["", f"**Hybrid selection ({physics})**, from calibration runs on seed "
                    f"{sel[0][1].get('seed')} (no evaluation seed): junctions keeping their lights / RV-controlled / "
                    "unsignalized without control.", "", "| scenario | RV rate | lights | RV-controlled | no control |",
                    "|---|---|---|---|---|"]  # fmt: skip
            for (scen, _, rate), s in sel:
                out.append(f"| {scen} | {rate:.0%} | {len(s['keep_lights'])} | {len(s.get('rv_controlled', []))} | "
                           f"{len(s.get('uncontrolled', []))} |")  # fmt: skip
        out += ablation_lines(cells, physics)
        summary = summarize(here, {})
        p = bar_chart(summary, fig_dir / f"coordination_{name}_{physics}.png")
        cap = f"Average waiting per method, RV rate and scenario under `{physics}` physics, mean ± 95 % CI"
        out += ["", f"![{cap}]({rel}/{p.name})", f"*{cap}; {made_by}.*", ""]
    return out


ABLATION = (("rv", "rv_routed"), ("phase", "phase_routed"), ("hybrid", "hybrid_routed"), ("hybrid", "hybrid_aimed"))


def ablation_lines(cells: dict, physics: str) -> list[str]:
    """The routing ablation ([3/6]): each controller without and with routing, same demand and seeds."""
    rows = []
    for scen in ordered_scenarios(cells):
        for rate in sorted({k[2] for k in cells if k[0] == scen}):
            for plain, routed in ABLATION:
                a, b = cells.get((scen, plain, rate)), cells.get((scen, routed, rate))
                if not a or not b:
                    continue
                wa, wb = _mean(a["wait"]), _mean(b["wait"])
                vkm = _mean(b["vkm"]) / _mean(a["vkm"]) - 1 if _mean(a["vkm"]) > 0 else float("nan")
                head = (f"{_mean(a['head']):.3f} -> {_mean(b['head']):.3f}" if a["head"] and b["head"] else "–")
                si = (f"{_mean(a['si_vw']):.4f} -> {_mean(b['si_vw']):.4f}" if a["si_vw"] and b["si_vw"] else "–")
                rows.append(f"| {scen} | {rate:.0%} | {plain} | {routed} | {len(a['wait'])}/{len(b['wait'])} | {wa:.1f} | "
                            f"{wb:.1f} | {wb / wa:.2f}x | {vkm:+.1%} | {si} | {head} | {sum(b['in_rv'])} |")  # fmt: skip
    if not rows:
        return []
    return ["", f"**Routing ablation ({physics})**: each controller without and with route selection (`_routed`: the "
            "`ours` routing; `hybrid_aimed`: the control-aimed routing), same demand and seeds. Goal ([3/6]): with "
            "routing at or below 0.9x without, at most 5 % extra vehicle-km. *S.I.* is the vehicle-weighted shortage "
            "index, *head* the RV share of queue-head vehicle-seconds at the candidate junctions (both measured from "
            "[3/6] on; `–` for runs from before).", "",
            "| scenario | RV rate | without | with | seeds | wait s without | wait s with | ratio | extra veh-km | "
            "S.I. without -> with | RV head share without -> with | collisions in RV-ctrl (with) |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|", *rows]  # fmt: skip


def _fmt(mu: float, h: float) -> str:
    return f"{mu:.1f}" + (f" ± {h:.1f}" if np.isfinite(h) else "")
