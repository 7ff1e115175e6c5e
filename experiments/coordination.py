"""``mtjax experiment coordination``: NoTL / TL / Wang / ours, average waiting time over the network.

Methods (the paper's Fig. "eval"):

* ``notl``: the controlled junctions run unsignalized (priority), no RVs;
* ``tl``: the network's own signal programs, no RVs;
* ``wang``: unsignalized, RVs at the given rate run the Stop/Go policy (Wang
  et al. 2023) on their shortest routes;
* ``ours``: as ``wang`` plus our route selection (``sumo_shell.framework.OURS``)
  keeping each road's RV rate near the target.

Each job is one SUMO process, stored atomically in ``OUT/jobs/`` (resumable);
``OUT/summary.json``, ``OUT/summary.csv`` and ``OUT/waiting_bar.png`` gather them.

Same demand for all four methods at one RV rate: the demand of the RL methods
(spawns at ``rate + 0.05``, the network's low-RV spawns at 20 %) decides which
spawns are the busy ones and so the inflow per spawn; ``notl``/``tl`` replay
exactly these departures and destinations (same seed, same draws) with every
vehicle human-driven. Their rows carry the ``rv_rate`` of the demand they share.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import hashlib
import io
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
from experiments.inputs import check_checkpoint, check_forecaster, forecaster_identity
from experiments.figures import savefig_atomic
from experiments.outdir import claim_folder, config_of
from experiments.validate import COUNT, DEMAND_SCALE, RV_RATE, SPEED_FACTOR_MAX, STEPS, WORKERS, name_list, number_list, one_name, nonempty_text
from experiments.parallel import run_stored_jobs
from experiments.results import spec_fields, write_json_atomic
from mtjax.files import file_sha256, write_text_atomic
from experiments.stats import mean_ci
from sumo_shell.demand import UserDemand
from sumo_shell.physics import SPEED_BOUNDS

METHODS = ("notl", "tl", "rv", "tl_rv", "hybrid_rv", "wang", "ours", "phase", "hybrid", "resv_go",
           "rv_routed", "phase_routed", "hybrid_routed", "hybrid_aimed", "learned")  # fmt: skip
# + crowdsensing and route selection: the routing method each uses (sumo_shell.framework)
ROUTING_OF = {"ours": "ours", "rv_routed": "ours", "phase_routed": "ours", "hybrid_routed": "ours", "hybrid_aimed": "aimed"}
ROUTED_METHODS = tuple(ROUTING_OF)
RV_METHODS = ("rv", "tl_rv", "hybrid_rv", "wang", "ours", "phase", "hybrid", "resv_go", *ROUTED_METHODS[1:], "learned")  # demand with RVs
STOPGO_METHODS = ("wang", "ours")  # the paper's RL Stop/Go; need a checkpoint
LEARNED_METHODS = ("learned",)  # the learned policy v2 (`mtjax train policy`) choosing, Gos through the reservation
RESERVATION_METHODS = ("phase", "hybrid", "resv_go", "phase_routed", "hybrid_routed", "hybrid_aimed")  # Go through the reservation
BOUND_METHODS = RESERVATION_METHODS + LEARNED_METHODS + ("hybrid_rv",)  # depend on the speed bound (hybrid_rv: its calibration)
CONTROLLED_METHODS = STOPGO_METHODS + RESERVATION_METHODS + LEARNED_METHODS
LIT_METHODS = ("tl", "tl_rv")  # every junction keeps its lights
HYBRID_METHODS = ("hybrid_rv", "hybrid", "hybrid_routed", "hybrid_aimed")  # lights kept where the calibration chose them
DEFAULT_METHODS = ("notl", "tl", "rv", "tl_rv", "hybrid_rv", "wang", "ours", "phase", "hybrid")  # resv_go: a diagnostic
DEFAULT_CHECKPOINT = Path(__file__).resolve().parent / "checkpoints" / "stopgo_colorado"
DEFAULT_POLICY = Path(__file__).resolve().parent / "checkpoints" / "policy_v2_colorado"  # `learned`'s v2 checkpoint


# --junction-delay: a halted vehicle counts for its next candidate junction within this far along its route (the
# whole queue, spilled back past other junctions too; the hybrid calibration keeps 150 m), in the jobs' keys
QUEUE_ZONE_M = 1000.0
APPROACH_ZONE_M = 150.0  # and the approach alone (the calibration's zone): the two bracket the junction's delay


@dataclass(frozen=True)
class CoordinationJob:
    """One simulation of the coordination comparison (for notl / tl, ``rv_rate`` names the shared demand; no RVs)."""

    net: str
    scenario: str
    method: str
    rv_rate: float
    seed: int
    steps: int = 1000
    checkpoint: str | None = None
    forecaster: str | None = None
    physics: str = "priority"
    keep_lights: tuple[str, ...] | None = None  # hybrid methods: the user's choice instead of the calibration
    demand_scale: float = 1.0  # multiplies every inflow of a generated scenario
    demand: UserDemand | None = None  # a user's demand instead of the generated scenario (``scenario`` is its label)
    speed_factor_max: float | None = None  # generated demand: drivers' speed factors cut here (None: SUMO's default)
    speed_bound: str = "vehicle"  # the reservation's top speed of each driver (PhaseControlConfig.speed_bound)
    junction_delay: bool = False  # also measure every candidate junction's delay (sumo_shell.junction_delay)

    def key(self) -> str:
        spec = spec_fields(self)  # physics always: runs from before it lacked the junction collision check
        if self.keep_lights is None:
            spec.pop("keep_lights")
        if self.method in HYBRID_METHODS:
            from experiments.hybrid import selection_version

            spec["hybrid_selection"] = selection_version()
        spec.update(controller_identity(self.method))
        if self.junction_delay:
            spec["junction_delay_zone_m"] = [APPROACH_ZONE_M, QUEUE_ZONE_M]
        blob = json.dumps(spec, sort_keys=True)
        return f"{self.scenario}_{self.method}_r{self.rv_rate}_s{self.seed}_" + hashlib.sha256(blob.encode()).hexdigest()[:8]


def controller_identity(method: str) -> dict:
    """``{"controller": version}`` for methods that run the reservation controller (its behaviour keys their jobs);
    ``{}`` for the rest, so their keys from before the version existed stay valid."""
    if method in RESERVATION_METHODS + LEARNED_METHODS:
        from sumo_shell.phase_control import CONTROLLER_VERSION

        return {"controller": CONTROLLER_VERSION}
    return {}


def _scenario(net, job: CoordinationJob):
    """The demand at ``job.rv_rate``; without RVs for notl / tl (same departures, all HVs)."""
    from sumo_shell.scenarios import VehicleTypes, choose_low_rv_spawns, scenario_config

    # as the route-selection experiment: spawns at rate + 0.05, the low-RV spawns at 0.2
    cfg = scenario_config(job.scenario, spawn_rv_rate=round(min(1.0, job.rv_rate + 0.05), 4), seed=job.seed,
                          demand_scale=job.demand_scale, vtypes=VehicleTypes(speed_factor_max=job.speed_factor_max))  # fmt: skip
    if job.method in RV_METHODS:
        return cfg
    busy = choose_low_rv_spawns(net, spawn_rv_rate=cfg.spawn_rv_rate, low_rv_rate=cfg.low_rv_rate)
    return replace(cfg, spawn_rv_rate=0.0, low_rv_rate=0.0, low_rv_spawns=busy)


def _networks(base, job: CoordinationJob, keep_lights: tuple[str, ...], rv_controlled: tuple[str, ...] | None = None):
    """``(network to run, RV-controlled layout or None, programs to force green)`` for the job's method and physics.

    ``rv_controlled`` (hybrid): the unsignalized junctions that RVs control; the rest run without control.
    """
    from sumo_shell.junctions import load_junctions
    from sumo_shell.physics import Physics
    from sumo_shell.unsignalize import unsignalized

    physics = Physics(job.physics)
    if job.method in LIT_METHODS:
        return base, None, ()
    keep = keep_lights if job.method in HYBRID_METHODS else ()
    if physics.unsignalizes:
        net, layout = unsignalized(base, keep_lights=keep)
        if rv_controlled is not None and job.method in HYBRID_METHODS:
            layout = _only(layout, rv_controlled)
        return net, layout, ()
    original = load_junctions(base.path)
    layout = _only(original, [j.id for j in original.controlled if j.id not in set(keep)])
    green = tuple(sorted({t for j in layout.controlled for t in j.tl_ids}))  # every junction that loses its lights
    if rv_controlled is not None and job.method in HYBRID_METHODS:
        layout = _only(layout, rv_controlled)
    return base, layout, green


def _only(layout, ids):
    """``layout`` with only the junctions ``ids`` controlled (the others listed as left uncontrolled)."""
    keep = set(ids)
    rest = {j.id: "not RV-controlled (hybrid selection)" for j in layout.controlled if j.id not in keep}
    return dataclasses.replace(
        layout, controlled=tuple(j for j in layout.controlled if j.id in keep), uncontrolled={**layout.uncontrolled, **rest}
    )


def run_job(job: CoordinationJob, *, sumo_args: tuple[str, ...] = (), probe_delay: bool = False) -> dict:
    """Runs one job in this process and returns its result dict.

    ``probe_delay`` adds the per-junction delay observer (``stats``'s ``junction_delay_s``).
    """
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    compilation_cache()
    from experiments.forecast_cmds import load_prior
    from mtjax.forecast import propagation
    from mtjax.intersection import checkpoint as ckpt
    from mtjax.intersection.dqn import QNetwork
    from sumo_shell.framework import FrameworkController, method_by_name
    from sumo_shell.junction_delay import JunctionDelay
    from sumo_shell.junctions import load_junctions
    from sumo_shell.loop import Chain, run_loop
    from sumo_shell.queue_heads import QueueHeads
    from sumo_shell.metrics import CollisionLog
    from sumo_shell.network import load_network
    from sumo_shell.phase_control import PhaseControlConfig, PhaseController
    from sumo_shell.physics import Physics
    from sumo_shell.demand import user_run
    from sumo_shell.observe import ground_truth
    from sumo_shell.scenarios import build_scenario
    from sumo_shell.shortage_tracker import ShortageTracker
    from sumo_shell.session import SessionConfig, SumoSession
    from sumo_shell.stopgo import StopGoController

    physics = Physics(job.physics)
    base = load_network(job.net)
    keep: tuple[str, ...] = ()
    selection = None
    if job.method in HYBRID_METHODS and job.keep_lights is not None:
        keep = tuple(sorted(job.keep_lights))
        selection = {"keep_lights": list(keep), "source": "--keep-lights",
                     "rv_controlled": [j.id for j in load_junctions(base.path).controlled if j.id not in set(job.keep_lights)],
                     "uncontrolled": []}  # fmt: skip
    elif job.method in HYBRID_METHODS:
        from experiments.hybrid import hybrid_selection

        selection = hybrid_selection(job)
        keep = tuple(selection["keep_lights"])
    net, layout, green = _networks(base, job, keep, tuple(selection["rv_controlled"]) if selection else None)
    controllers = []
    if job.method in ROUTED_METHODS:
        params = propagation.load(job.forecaster, net.graph) if job.forecaster else None
        prior = load_prior(job.forecaster, net.graph.n_segments) if job.forecaster else None
        routed = tuple(j.id for j in layout.controlled) if layout is not None else ()
        controllers.append(FrameworkController(net, method_by_name(ROUTING_OF[job.method]), job.rv_rate, params, prior=prior,
                                               seed=job.seed, controlled=routed))  # fmt: skip
    if job.method in STOPGO_METHODS:
        if job.checkpoint is None:
            raise CliError(f"method {job.method} needs a Stop/Go checkpoint")
        cp = ckpt.load(job.checkpoint)
        controllers.append(
            StopGoController(net, layout, cp.params, QNetwork(hidden=cp.dqn.hidden), obs_config=cp.obs, seed=job.seed)
        )
    if job.method in LEARNED_METHODS:
        from sumo_shell.learned_control import LearnedController

        if job.checkpoint is None:
            raise CliError(f"method {job.method} needs a v2 policy checkpoint (`mtjax train policy`)")
        controllers.append(LearnedController(net, layout, ckpt.load(job.checkpoint), yields_by_rules=physics.unsignalizes,
                                             config=PhaseControlConfig(speed_bound=job.speed_bound)))  # fmt: skip
    if job.method in RESERVATION_METHODS and layout is not None and layout.controlled:
        config = PhaseControlConfig(always_go=job.method == "resv_go", speed_bound=job.speed_bound)
        controllers.append(PhaseController(net, layout, config=config, yields_by_rules=physics.unsignalizes))
    # the junctions whose collisions count as "inside": every candidate, so all methods are split alike
    base_layout = load_junctions(base.path)
    candidates = tuple(j.id for j in base_layout.controlled)
    if probe_delay:
        controllers.append(JunctionDelay(net, layout if layout is not None else base_layout))
    elif job.junction_delay:  # every candidate, lit, controlled or not, on the network that runs: where the waiting stands
        controllers.append(JunctionDelay(net, load_junctions(net.path, only=candidates), zone_m=QUEUE_ZONE_M,
                                         through_internal=True, within_m=(APPROACH_ZONE_M,)))  # fmt: skip
    log = CollisionLog(candidates)
    n = net.n_segments
    tracker = ShortageTracker(n, job.rv_rate)  # the shortage index against the job's RV rate, every method alike
    with tempfile.TemporaryDirectory(prefix="mtjax_coord_") as tmp:
        rule = None
        if job.demand is not None:
            sumocfg, rule = user_run(net.path, job.demand, tmp, steps=job.steps, rv_share=job.rv_rate, seed=job.seed,
                                     rvs=job.method in RV_METHODS)  # fmt: skip
        else:
            sumocfg = build_scenario(net, _scenario(net, job), Path(tmp), end_s=job.steps + 1).sumocfg
        cfg = SessionConfig(
            sumocfg=sumocfg, seed=job.seed, lane_positions=bool(controllers),
            extra_args=physics.sumo_args() + tuple(sumo_args),
        )  # fmt: skip
        controllers.append(QueueHeads(net, candidates))  # an observer: who leads each approach of the candidates
        with SumoSession(cfg, net, rv_rule=rule) as session:
            if green:
                session.force_green(green)
            res = run_loop(session, job.steps, Chain(controllers), stop_when_empty=False, collisions=log,
                           on_progress=lambda k, c, s: tracker.update_truth(ground_truth(s, n)))  # fmt: skip
    m = res.metrics
    pairs = m["collision_pairs"]
    rv_controlled = [j.id for j in layout.controlled] if layout is not None and job.method in CONTROLLED_METHODS else []
    pairs["inside_rv_controlled"] = log.inside_of(rv_controlled)
    return {
        "job": asdict(job),
        "method": job.method,
        "physics": job.physics,
        "rv_rate": job.rv_rate,
        "scenario": job.scenario,
        "seed": job.seed,
        "avg_waiting_s": m["avg_waiting_s"],
        "vehicles": m["vehicles"],
        "arrived": m["arrived"],
        "collisions": pairs["pairs"],
        "collision_pairs": pairs,
        "teleports": m["teleports"],
        "backlog_max": m["backlog_max"],
        "backlog_end": m["backlog_end"],
        "shortage": tracker.summary(),
        "per_segment_si": [None if not np.isfinite(v) else round(float(v), 5) for v in tracker.per_segment()],
        "junction_collisions": pairs["inside"],
        "metrics": m,
        "controller": res.controller,
        "controlled_junctions": len(layout.controlled) if layout is not None else 0,
        "rv_controlled": rv_controlled,
        "forced_green": list(green),
        "hybrid_selection": selection,
        "wall_s": round(res.wall_s, 2),
    }


def _run_and_store(job: CoordinationJob, path: str) -> str:
    write_json_atomic(path, run_job(job))
    return path


RUN_FIELDS = ("method", "physics", "rv_rate", "scenario", "seed", "avg_waiting_s", "vehicles", "arrived", "collisions", "teleports")
COLLISION_FIELDS = ("inside", "outside", "inside_rv_rv", "inside_rv_hv", "inside_hv_hv", "outside_rv_rv", "outside_rv_hv", "outside_hv_hv")


def _run_row(r: dict) -> dict:
    pairs = r.get("collision_pairs") or {}
    row = {k: r.get(k, "priority" if k == "physics" else None) for k in RUN_FIELDS}
    row["junction_collisions"] = r["junction_collisions"]
    row["backlog_max"] = int(r.get("backlog_max") or 0)  # results from before it was measured: 0
    row["si_vehicle_weighted"] = (r.get("shortage") or {}).get("vehicle_weighted")  # None before it was measured
    row["rv_head_share"] = (r.get("controller") or {}).get("rv_head_share")
    row["rv_controlled_collisions"] = (pairs.get("inside_rv_controlled") or {}).get("total", 0)
    row["rv_controlled_delay_share"] = rv_controlled_delay_share(r)
    row["rv_controlled_delay_share_approach"] = rv_controlled_delay_share(r, APPROACH_ZONE_M)
    row["rv_head_share_controlled"] = rv_head_share_controlled(r)
    for k in COLLISION_FIELDS:
        row[f"coll_{k}"] = pairs.get(k, 0)
    return row


def rv_controlled_delay_share(result: dict, within_m: float | None = None) -> float | None:
    """Share of the run's waiting (vehicle-seconds below 0.1 m/s) that stands at its RV-controlled junctions.

    The delay of each junction is ``sumo_shell.junction_delay``'s: its whole queue (halted within ``QUEUE_ZONE_M``
    of its line along the route, also inside other junctions on the way, or inside it), or with ``within_m``
    (``APPROACH_ZONE_M``) its approach alone. The waiting is ``avg_waiting_s`` times the vehicles that entered.
    The whole queue over-counts (a vehicle halted at a junction that is no candidate counts for the next
    candidate), the approach under-counts (a long queue spills past it): the two bracket the share. RVs placed
    anywhere act on waiting through the control only there, so ``1 - share`` bounds how far a routing can bring
    an unrouted controller's waiting down by feeding its junctions. None where the delay was not measured
    (``--junction-delay``). A cell holds the mean of its runs' shares.
    """
    c = result.get("controller") or {}
    delay = c.get("junction_delay_s") if within_m is None else (c.get("junction_delay_within_s") or {}).get(f"{within_m:g}")
    total = (result.get("avg_waiting_s") or 0.0) * (result.get("vehicles") or 0)
    if delay is None or total <= 0:
        return None
    return round(sum(delay.get(j, 0.0) for j in result.get("rv_controlled") or ()) / total, 4)


def rv_head_share_controlled(result: dict) -> float | None:
    """The RV share of queue-head vehicle-seconds at the run's RV-controlled junctions only (``QueueHeads``).

    ``rv_head_share`` counts every candidate junction; under ``hybrid`` most of them keep their lights or run
    without control, so this is the share where the control can use an RV at the head. None where the run
    controlled no junction, no head was seen there, or the result predates the per-junction seconds.
    """
    c = result.get("controller") or {}
    head, rv = c.get("head_s_by_junction"), c.get("rv_head_s_by_junction")
    ids = result.get("rv_controlled") or ()
    if head is None or rv is None or not ids:
        return None
    total = sum(head.get(j, 0.0) for j in ids)
    return round(sum(rv.get(j, 0.0) for j in ids) / total, 4) if total > 0 else None


def _mean_known(values) -> float | None:
    """Mean of the values that were measured (None: none was)."""
    known = [v for v in values if v is not None]
    return round(float(np.mean(known)), 4) if known else None


def summarize(results: list[dict], config: dict) -> dict:
    """``{"config", "runs": [...], "cells": [...]}``; cells hold the mean and 95 % Student-t CI over seeds.

    Collisions are distinct vehicle pairs (SUMO's junction check on): ``coll_inside_*`` inside the
    candidate (formerly signalized 3-/4-way) junctions, ``rv_controlled_collisions`` inside the
    junctions the run's RVs controlled.
    """
    runs = [_run_row(r) for r in results]
    order = {m: k for k, m in enumerate(METHODS)}
    runs.sort(key=lambda r: (r["physics"], r["scenario"], order.get(r["method"], 99), r["rv_rate"], r["seed"]))
    cells = []
    groups: dict[tuple, list[dict]] = {}
    for r in runs:
        groups.setdefault((r["physics"], r["scenario"], r["method"], r["rv_rate"]), []).append(r)
    for (phys, scen, method, rate_), rows in groups.items():
        mean, ci, _ = mean_ci([r["avg_waiting_s"] for r in rows])
        cell = {
            "physics": phys, "scenario": scen, "method": method, "rv_rate": rate_, "seeds": len(rows),
            "avg_waiting_s": round(mean, 3), "ci95_s": None if not np.isfinite(ci) else round(float(ci), 3),
            "vehicles": round(float(np.mean([r["vehicles"] or 0 for r in rows])), 1),
            "arrived": round(float(np.mean([r["arrived"] for r in rows])), 1),
            "collisions": int(sum(r["collisions"] for r in rows)),
            "junction_collisions": int(sum(r["junction_collisions"] for r in rows)),
            "rv_controlled_collisions": int(sum(r["rv_controlled_collisions"] for r in rows)),
            "teleports": int(sum(r["teleports"] for r in rows)),
            "backlog_max": int(max(r["backlog_max"] for r in rows)),
            "si_vehicle_weighted": _mean_known(r["si_vehicle_weighted"] for r in rows),
            "rv_head_share": _mean_known(r["rv_head_share"] for r in rows),
            "rv_controlled_delay_share": _mean_known(r["rv_controlled_delay_share"] for r in rows),
            "rv_controlled_delay_share_approach": _mean_known(r["rv_controlled_delay_share_approach"] for r in rows),
            "rv_head_share_controlled": _mean_known(r["rv_head_share_controlled"] for r in rows),
        }  # fmt: skip
        for k in COLLISION_FIELDS:
            cell[f"coll_{k}"] = int(sum(r[f"coll_{k}"] for r in rows))
        cells.append(cell)
    return {"config": config, "runs": runs, "cells": cells}


def write_csv(summary: dict, path: Path) -> Path:
    fields = [*RUN_FIELDS, "backlog_max", "si_vehicle_weighted", "rv_head_share", "rv_head_share_controlled", "rv_controlled_delay_share", "rv_controlled_delay_share_approach", "junction_collisions", "rv_controlled_collisions", *(f"coll_{k}" for k in COLLISION_FIELDS)]
    buf = io.StringIO(newline="")
    w = csv.DictWriter(buf, fieldnames=fields)
    w.writeheader()
    for r in summary["runs"]:
        w.writerow({k: r[k] for k in fields})
    return write_text_atomic(path, buf.getvalue())


def bar_chart(summary: dict, path: Path) -> Path:
    """The paper's Fig. "eval": average waiting per method, grouped by RV rate, one panel per scenario.

    A red number over a bar is the count of distinct collision pairs inside candidate junctions, all seeds.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cells = summary["cells"]
    order = ("morning", "evening", "night")
    scenarios = sorted({c["scenario"] for c in cells}, key=lambda x: (order.index(x) if x in order else 9, x))
    rates = sorted({c["rv_rate"] for c in cells})
    fig, axes = plt.subplots(1, len(scenarios), figsize=(4.6 * len(scenarios), 3.6), squeeze=False)
    colours = {"notl": "0.55", "tl": "0.3", "rv": "0.75", "tl_rv": "0.15", "hybrid_rv": "tab:brown", "wang": "tab:orange",
               "ours": "tab:blue", "phase": "tab:green", "hybrid": "tab:red", "resv_go": "tab:olive",
               "rv_routed": "tab:gray", "phase_routed": "tab:cyan", "hybrid_routed": "tab:purple", "hybrid_aimed": "tab:pink",
               "learned": "gold"}
    present = [m for m in METHODS if any(c["method"] == m for c in cells)]
    for ax, scen in zip(axes[0], scenarios):
        by = {(c["method"], c["rv_rate"]): c for c in cells if c["scenario"] == scen}
        groups = rates or [0.0]
        width = 0.8 / max(len(present), 1)
        for k, m in enumerate(present):
            xs, ys, es, coll = [], [], [], []
            for g, r in enumerate(groups):
                c = by.get((m, r))
                if c is None:
                    continue
                xs.append(g + (k - (len(present) - 1) / 2) * width)
                ys.append(c["avg_waiting_s"])
                es.append(c["ci95_s"] or 0.0)
                coll.append(c.get("junction_collisions", 0))
            if xs:
                ax.bar(xs, ys, width=width, yerr=es, capsize=2, color=colours[m], label={"notl": "NoTL", "tl": "TL", "wang": "Wang"}.get(m, m))
                for x, y, e, n in zip(xs, ys, es, coll):  # collision pairs inside junctions, all seeds
                    if n:
                        ax.annotate(str(n), (x, y + e), ha="center", va="bottom", fontsize=6, color="crimson")
        ax.set_xticks(range(len(groups)))
        ax.set_xticklabels([f"{r:.0%}" for r in groups])
        ax.set_xlabel("RV rate")
        ax.set_ylabel("average waiting time (s)")
        ax.set_title(scen)
        ax.grid(axis="y", alpha=0.3)
    axes[0][0].legend(fontsize=7, ncol=2)
    fig.tight_layout()
    savefig_atomic(fig, path, dpi=120)
    plt.close(fig)
    return path


def build_jobs(
    net_path: str, scenarios, rates, methods, seeds: int, steps: int, checkpoint, forecaster, *, seeds_list=None,
    physics: str = "priority", keep_lights: tuple[str, ...] | None = None, demand_scale: float = 1.0,
    demand: UserDemand | None = None, policy: str | None = None, speed_factor_max: float | None = None,
    speed_bound: str = "vehicle", junction_delay: bool = False,
) -> list[CoordinationJob]:
    """The grid: every method at every scenario, RV rate (its demand) and seed (``policy``: ``learned``'s checkpoint)."""
    jobs = []
    for s in scenarios:
        for seed in seeds_list if seeds_list is not None else range(seeds):
            for r in rates:
                for m in methods:
                    cp = checkpoint if m in STOPGO_METHODS else (policy if m in LEARNED_METHODS else None)
                    fc = forecaster if m in ROUTED_METHODS else None
                    kl = keep_lights if m in HYBRID_METHODS else None
                    sb = speed_bound if m in BOUND_METHODS else "vehicle"  # the others never read it: their keys stay
                    jobs.append(CoordinationJob(net_path, s, m, r, seed, steps, cp, fc, physics, kl, demand_scale, demand,
                                                speed_factor_max, sb, junction_delay))  # fmt: skip
    return jobs


def checkpoint_physics(cp) -> str:
    """The physics a Stop/Go checkpoint was trained under (checkpoints from before the choice: ``priority``)."""
    return str(cp.meta.get("physics", "priority"))


def check_checkpoint_physics(cp, physics: str, path: str) -> None:
    """A checkpoint trained under another physics than the run's is a ``CliError``."""
    trained = checkpoint_physics(cp)
    if trained != physics:
        raise CliError(f"checkpoint {Path(path).name} was trained under --physics {trained}, not {physics}; "
                       f"train one with `mtjax train intersection --physics {physics}`")  # fmt: skip


def checked_policies(methods, checkpoint: str, policy: str, physics: str):
    """The Stop/Go checkpoint and the v2 policy the methods need, loaded and checked before any job.

    Returns ``(checkpoint, policy, cp)``: resolved stems, suffix dropped (None where no method needs one), and the loaded
    Stop/Go checkpoint (None likewise). A wrong kind, physics or an unreadable file is a ``CliError``.
    """
    path, pol_path, cp = None, None, None
    if any(m in STOPGO_METHODS for m in methods):
        cp = check_checkpoint(checkpoint)
        if cp.observation != "paper":
            raise CliError(f"--checkpoint {checkpoint}: a {cp.observation} policy checkpoint; wang and ours take "
                           "the paper's observation (`mtjax train intersection`); give a v2 policy as --policy with "
                           "the learned method")  # fmt: skip
        check_checkpoint_physics(cp, physics, checkpoint)
        path = _stem(checkpoint)
    if any(m in LEARNED_METHODS for m in methods):
        pol = check_checkpoint(policy, flag="--policy")
        if pol.observation != "v2":
            raise CliError(f"--policy {policy}: not a v2 policy checkpoint (it observes {pol.observation!r})")
        check_checkpoint_physics(pol, physics, policy)
        pol_path = _stem(policy)
    return path, pol_path, cp


def policy_identity(checkpoint: str | None, policy: str | None) -> dict:
    """What identifies the checkpoints of :func:`checked_policies` in an output's configuration: their content."""
    out = {"checkpoint_sha256": file_sha256(checkpoint + ".msgpack")} if checkpoint else {}
    if policy:
        out["policy_sha256"] = file_sha256(policy + ".msgpack")
    return out


def _stem(path: str) -> str:
    """A checkpoint's resolved stem: ``X``, ``X.msgpack`` and ``X.json`` all name ``X`` (its two files)."""
    p = Path(path).resolve()
    return str(p.with_suffix("") if p.suffix in (".msgpack", ".json") else p)


def add_policy_arguments(p: argparse.ArgumentParser) -> None:
    """``--checkpoint`` (wang, ours) and ``--policy`` (learned), defaulting to the shipped ones."""
    p.add_argument("--checkpoint", default=str(DEFAULT_CHECKPOINT),
                   help="Stop/Go checkpoint stem from `mtjax train intersection` (default: the shipped Colorado Springs one)")
    p.add_argument("--policy", default=str(DEFAULT_POLICY),
                   help="v2 policy checkpoint stem from `mtjax train policy`, for the learned method (default: the shipped one)")


def add_arguments(p: argparse.ArgumentParser) -> None:
    from sumo_shell.physics import PHYSICS

    p.add_argument("--net", default="default", help="SUMO network; default: the embedded city")
    p.add_argument("--scenario", type=scenarios_arg, default=None, help="comma list of morning, evening, night, or 'all' (default)")
    p.add_argument("--rates", type=number_list(RV_RATE), default=None,
                   help="comma list of RV rates in (0, 1] (default 0.5,0.6,0.8; with a user's demand: --rv-share); "
                   "notl / tl replay each rate's demand without RVs")  # fmt: skip
    p.add_argument("--methods", type=name_list(METHODS, what="method", everything=None), default=",".join(DEFAULT_METHODS),
                   help=f"comma list of {', '.join(METHODS)} (default {','.join(DEFAULT_METHODS)}); see docs/intersection.md")
    p.add_argument("--physics", default="priority", type=one_name(PHYSICS, what="--physics"),
                   help="junction physics: priority (default; the controlled junctions unsignalized, HVs yield by "
                        "SUMO's rules) or allgreen (the paper's reference code: lights forced to all-green G); "
                        "junction collision checks are on in both")
    p.add_argument("--speed-factor-max", type=SPEED_FACTOR_MAX, default=None,
                   help="generated demand: cut every driver's speed factor (SUMO's normc(1, 0.1, 0.2, 2)) at this, "
                        "in [1, 2]; 1.25 makes the reservation's assumed bound exact (default: SUMO's distribution)")
    p.add_argument("--speed-bound", choices=SPEED_BOUNDS, default="vehicle",
                   help="the top speed the reservation assumes for each driver: vehicle (default: its own, SUMO's "
                        "speed factor times the limit, as a junction that knows every driver would) or cap (1.25x the "
                        "limit for all, the controller before version 10); read by the reservation methods (phase, hybrid and "
                        "their routed forms, hybrid_aimed, resv_go), learned, and hybrid_rv's calibration")
    p.add_argument("--junction-delay", action="store_true",
                   help="also measure each candidate junction's delay (halted vehicle-seconds on its approach, within "
                        "150 m of its entrance along the route, and in its whole queue, within 1 km, or inside it) and report "
                        "the share of all waiting that stands at "
                        "the run's RV-controlled junctions: the most that placing RVs there can act on through the control "
                        "(an observer: numbers unchanged; jobs keyed apart)")
    p.add_argument("--keep-lights", default=None,
                   help="hybrid / hybrid_rv: comma list of candidate junction ids that keep their lights (the rest "
                        "RV-controlled), instead of the calibration's choice")
    p.add_argument("--seeds", type=COUNT, default=3, help="runs seeds 0..N-1 (default 3)")
    p.add_argument("--steps", type=STEPS, default=1000, help="steps of 1 s per run (default 1000)")
    p.add_argument("--demand-scale", type=DEMAND_SCALE, default=None, help=DEMAND_SCALE_HELP + "; 3x: near gridlock")
    add_policy_arguments(p)
    p.add_argument("--forecaster", default=None, help="propagation parameters (.npz) for ours' coordinator (optional)")
    p.add_argument("--workers", type=WORKERS, default=min(2, os.cpu_count() or 1),
                   help="parallel SUMO processes (default: min(2, CPUs) = %(default)s)")
    p.add_argument("--out", type=nonempty_text, required=True, help="output folder (jobs/, summary.json, summary.csv, waiting_bar.png)")
    add_overwrite(p)
    add_demand_arguments(p)


def main(args: argparse.Namespace) -> int:
    net_arg, demand = user_demand(args)
    methods = args.methods
    scenarios = scenario_names(args, "all") if demand is None else [demand.label()]
    if demand is not None and args.speed_factor_max is not None:
        raise CliError("--speed-factor-max cuts the generated demand's speed factors; a user's demand keeps its "
                       "own vTypes' (set speedFactor there)")  # fmt: skip
    if demand is not None and args.rates is not None and args.rv_share is not None:
        raise CliError("give --rates or --rv-share, not both")
    rates = args.rates or ([args.rv_share] if args.rv_share is not None else [0.5, 0.6, 0.8])
    if demand is not None and demand.rv_types and args.rv_share is None and args.rates is None:
        rates = [0.0]  # RVs by type only: no draw
    steps = window_steps(demand, args.steps)
    scale = demand_scale_for(net_arg, args.demand_scale)
    checkpoint, policy, cp = checked_policies(methods, args.checkpoint, args.policy, args.physics)
    net = resolve_network(net_arg)
    check_against(demand, net, steps)
    fc = check_forecaster(args.forecaster, net) if any(m in ROUTED_METHODS for m in methods) else None
    keep = None
    if args.keep_lights is not None and not any(m in HYBRID_METHODS for m in methods):
        raise CliError(f"--keep-lights applies to the hybrid methods ({', '.join(HYBRID_METHODS)}); none is in --methods")
    if args.keep_lights is not None:
        from sumo_shell.unsignalize import UnknownJunctionError, unsignalized

        keep = tuple(sorted({k.strip() for k in args.keep_lights.split(",") if k.strip()}))
        try:
            unsignalized(net, keep_lights=keep)
        except UnknownJunctionError as exc:
            raise CliError(str(exc)) from None
    if checkpoint and cp.meta.get("net_sha256") not in (None, net.sha256):
        print(f"note: checkpoint trained on {Path(cp.meta.get('net', '?')).name}; applying the shared policy to "
              f"{net.path.name}", file=sys.stderr)  # fmt: skip
    layout = None
    if any(m != "tl" for m in methods):
        from sumo_shell.unsignalize import unsignalized

        _, layout = unsignalized(net)
        print(f"RV-controlled junctions: {len(layout.controlled)}; left uncontrolled: {len(layout.uncontrolled)}", file=sys.stderr)
        for jid, why in sorted(layout.uncontrolled.items()):
            print(f"  {jid}: {why}", file=sys.stderr)
        needs = [m for m in methods if m in CONTROLLED_METHODS]
        if needs and not layout.controlled:
            from sumo_shell.junctions import why_none_controlled

            raise CliError(f"--methods {','.join(needs)}: {net.path.name} has no junction RVs can control "
                           f"({why_none_controlled(layout)}); run tl, notl or rv there")
    from experiments.hybrid import CALIBRATION_SEED

    if any(m in HYBRID_METHODS for m in methods) and args.seeds > CALIBRATION_SEED:
        raise CliError(f"--seeds must stay below {CALIBRATION_SEED}, the hybrid calibration seed")
    jobs = build_jobs(str(net.path), scenarios, rates, methods, args.seeds, steps, checkpoint, fc,
                      physics=args.physics, keep_lights=keep, demand_scale=scale, demand=demand, policy=policy,
                      speed_factor_max=args.speed_factor_max, speed_bound=args.speed_bound,
                      junction_delay=args.junction_delay)  # fmt: skip
    cp_identity = policy_identity(checkpoint, policy)
    unset = (("speed_factor_max",) if args.speed_factor_max is None else ()) + (
        ("speed_bound",) if args.speed_bound == "vehicle" else ()) + (
        ("junction_delay",) if not args.junction_delay else ())  # folders from before the flags stay valid
    identity = config_of(args, drop=unset, net_sha256=net.sha256, **forecaster_identity(fc), **cp_identity,
                         demand=demand.identity() if demand else None)  # fmt: skip
    with claim_folder(args.out, "mtjax experiment coordination", identity, overwrite=args.overwrite) as folder:
        for name in ("jobs", "summary.json", "summary.csv", "waiting_bar.png"):
            folder.own(name)
        return _run(args, jobs, net, layout, keep, checkpoint, fc, folder.path, scenarios, rates, steps, demand, scale)


def _run(args: argparse.Namespace, jobs: list, net, layout, keep, checkpoint, fc, out: Path, scenarios, rates, steps,
         demand, scale: float) -> int:  # fmt: skip
    methods = args.methods
    jobs_dir = out / "jobs"
    t0 = time.perf_counter()
    from experiments.hybrid import CALIBRATION_SEED, calibrations_due

    due = calibrations_due([j for j in jobs if not (jobs_dir / f"{j.key()}.json").exists()])
    if due:  # they run inside the first hybrid job of each cell, before the bar can move
        print(f"hybrid: {due} calibration(s) to run first (3 runs each on seed {CALIBRATION_SEED}, inside the "
              f"first hybrid job of each cell; cached for later runs)", file=sys.stderr)
    failed = run_stored_jobs(jobs, jobs_dir, _run_and_store, args.workers, label="coordination")
    results = [json.loads((jobs_dir / f"{j.key()}.json").read_text()) for j in jobs if (jobs_dir / f"{j.key()}.json").exists()]
    config = {
        "command": "mtjax experiment coordination " + " ".join(sys.argv[3:]),
        "net": str(net.path), "net_sha256": net.sha256, "scenarios": scenarios, "rates": rates,
        "methods": methods, "physics": args.physics, "keep_lights": list(keep) if keep is not None else None,
        "seeds": args.seeds, "steps": steps, "demand_scale": scale, "checkpoint": checkpoint, "forecaster": fc,
        "speed_bound": args.speed_bound, "speed_factor_max": args.speed_factor_max, "junction_delay": args.junction_delay,
        "demand": asdict(demand) if demand else None,
        "controlled_junctions": [j.id for j in layout.controlled] if layout else [],
        "uncontrolled_junctions": dict(layout.uncontrolled) if layout else {},
    }  # fmt: skip
    summary = summarize(results, config)
    summary["wall_s"] = round(time.perf_counter() - t0, 1)
    summary["failed"] = failed
    write_json_atomic(out / "summary.json", summary)
    write_csv(summary, out / "summary.csv")
    png = bar_chart(summary, out / "waiting_bar.png") if summary["cells"] else None
    sw = max([8, *(len(c["scenario"]) for c in summary["cells"])])
    mw = max([9, *(len(c["method"]) for c in summary["cells"])])
    print(f"{'physics':8} {'scenario':{sw}} {'method':{mw}} {'rate':>5} {'seeds':>5} {'wait s':>8} {'ci95':>6} {'entered':>8} "
          f"{'arrived':>8} {'coll':>5} {'in-jn':>5} {'in-RV':>5} {'telep':>5} {'backlog':>7}")  # fmt: skip
    for c in summary["cells"]:
        ci = "" if c["ci95_s"] is None else f"{c['ci95_s']:.2f}"
        print(f"{c['physics']:8} {c['scenario']:{sw}} {c['method']:{mw}} {c['rv_rate']:>5g} {c['seeds']:5d} {c['avg_waiting_s']:8.2f} "
              f"{ci:>6} {c['vehicles']:8.1f} {c['arrived']:8.1f} {c['collisions']:5d} {c['junction_collisions']:5d} "
              f"{c['rv_controlled_collisions']:5d} {c['teleports']:5d} {c['backlog_max']:7d}")  # fmt: skip
    shares = [c for c in summary["cells"] if c["rv_controlled_delay_share"] is not None]
    if shares:  # --junction-delay: how much of the waiting the control (and so a routing feeding it) can act on
        print(f"share of the waiting at RV-controlled junctions, their approaches ({APPROACH_ZONE_M:g} m) to their whole "
              f"queues ({QUEUE_ZONE_M:g} m); for a controller without routing, 1 - share is the least waiting ratio that "
              "feeding its junctions RVs can reach through the control:", file=sys.stderr)  # fmt: skip
        for c in shares:
            low = c["rv_controlled_delay_share_approach"]
            print(f"  {c['scenario']} {c['method']} {c['rv_rate']:g}: {'?' if low is None else f'{low:.3f}'} to "
                  f"{c['rv_controlled_delay_share']:.3f}", file=sys.stderr)  # fmt: skip
    print(f"wrote {out / 'summary.json'}, {out / 'summary.csv'}" + (f", {png}" if png else ""))
    if failed:
        print(f"{len(failed)} job(s) failed; first: {failed[0]}", file=sys.stderr)
        return 1
    return 0
