"""The ``mtjax`` console script."""

from __future__ import annotations

import os
import sys
from typing import Callable

from experiments import (data_cmds, forecast_cmds, main_job, net_cmds, coordination, report, route_selection, scenario_cmds,
                         train_intersection, train_policy, visibility_cmds)
from experiments.common import OneLineParser, run_cli
from experiments.sweep import cli as sweep_cli

# (group, command, help, description, add_arguments, run); group None: a top-level command.
COMMANDS: tuple[tuple[str | None, str, str, str, Callable, Callable], ...] = (
    (None, "run", "run the main job on a scenario (default: embedded city, evening)",
     "Build a scenario, simulate it with the shortest-route baseline, print a summary and write "
     "DIR/result.json with the full config.", main_job.add_arguments, main_job.main),
    ("net", "info", "segments, arcs, junctions, km of road, border segments",
     "Print what mtjax sees in a SUMO network.", net_cmds.add_info_arguments, net_cmds.info),
    ("net", "import-osm", "OpenStreetMap extract -> simplified SUMO network",
     "Run netconvert with the paper's simplification: only main road types, no turnarounds, guessed "
     "traffic lights, joined close junctions, largest component.", net_cmds.add_import_arguments, net_cmds.import_cmd),
    ("scenario", "build", "write a runnable .sumocfg for a time-of-day scenario",
     "Routes between border spawn/sink segments (duarouter), RVs and HVs as distinct vehicle types; "
     "same seed, byte-identical route files.", scenario_cmds.add_build_arguments, scenario_cmds.build),
    ("data", "collect", "record per-step, per-segment crowdsensed and true series",
     "Run SUMO (parallel processes, resumable) and write a forecasting dataset: crowdsensed P_e, N_e "
     "with masks, true RV rate, count and mean speed per segment and step.",
     data_cmds.add_collect_arguments, data_cmds.collect),
    ("data", "visibility", "how much of the true RV shortage the crowdsensed estimate sees",
     "Split a dataset's true RV deficit max(0, P_target N - R) (per run and pooled) into the part on cells missing "
     "a whole RV, on segments no RV reports from and on segments holding no RV, and count how often a true "
     "whole-RV deficit shows in the crowdsensed estimate. Reads the dataset only.",
     visibility_cmds.add_arguments, visibility_cmds.main),
    ("forecast", "fit", "fit graph propagation on a dataset's training runs",
     "Least-squares fit of the graph-propagation model on the training runs (70 % by run) of a "
     "dataset; writes the parameters the coordinator loads.", forecast_cmds.add_fit_arguments, forecast_cmds.fit),
    ("experiment", "route-selection", "shortage index: baseline vs the paper's method vs ours",
     "Runs the shortest-route baseline, the paper's route selection, ours and the noise floor with "
     "identical demand and seeds; writes OUT/summary.json and figures.",
     route_selection.add_arguments, route_selection.main),
    ("experiment", "coordination", "average waiting and collisions: no-control baselines vs RV intersection control",
     "Runs, at several RV rates and under an explicit junction physics (--physics, SUMO's junction collision check "
     "always on): no lights, the network's signals, RVs without control (rv, tl_rv, hybrid_rv), the paper's RL "
     "Stop/Go (wang; ours adds route selection) and the reservation-based controllers (phase, hybrid); writes "
     "OUT/jobs/, OUT/summary.json, OUT/summary.csv and OUT/waiting_bar.png. Resumable.",
     coordination.add_arguments, coordination.main),
    ("train", "intersection", "train the shared Stop/Go RV policy (double DQN) on SUMO episodes",
     "Train one Stop/Go policy for every RV-controlled junction (the network's 3-/4-way signalized junctions, run "
     "unsignalized) with double DQN on SUMO episodes; writes OUT.msgpack (parameters), OUT.json (config, command, "
     "wall time, curve) and OUT.png (training curve).", train_intersection.add_arguments, train_intersection.main),
    ("train", "policy", "train the learned Stop/Go policy v2 through the PettingZoo environment",
     "Imitate the phase rule, then double DQN through sumo_shell.envs.StopGoEnv (v2 observation, every Go through "
     "the reservation, junction-delay reward); keeps the checkpoint of least validation waiting; writes "
     "OUT.msgpack, OUT.json (config, command, curve, wall time) and OUT.png.", train_policy.add_arguments, train_policy.main),
    (None, "report", "sweep stores -> a Markdown report (default results/REPORT.md) with the paper's tables and figures",
     "Turn the results stores of one or more sweep files into a Markdown report: the forecasting table, the "
     "shortage index (table, map, histogram, bars) and the coordination comparison, each with mean and 95 % CI over "
     "seeds, the paper's numbers beside them and the configs that made them.", report.add_arguments, report.main),
    ("sweep", "run", "run a TOML sweep of simulation jobs in parallel, resumable",
     "Expand SWEEP.toml (networks x scenarios x RV targets x methods x seeds per experiment kind) into jobs and "
     "run the ones not yet done in parallel processes; each finished job is one SQLite transaction.",
     sweep_cli.add_run_arguments, sweep_cli.run),
    ("sweep", "status", "done / pending / failed jobs of a sweep",
     "Count the sweep's jobs by their row in the store (no row: pending).", sweep_cli.add_status_arguments, sweep_cli.status),
    ("sweep", "example", "write an example sweep TOML",
     "Write a sweep file to start from (--tiny: a few short jobs on the embedded city).",
     sweep_cli.add_example_arguments, sweep_cli.example),
)  # fmt: skip

GROUPS = {
    "net": "inspect or import road networks",
    "scenario": "build mixed-traffic scenarios",
    "data": "collect forecasting data from SUMO",
    "forecast": "fit the coordinator's forecaster",
    "experiment": "the paper's experiments",
    "train": "train learned controllers",
    "sweep": "grids of simulation jobs with a resumable results store",
}


def build_parser() -> OneLineParser:
    parser = OneLineParser(
        prog="mtjax",
        description="Large-scale mixed traffic control: RV crowdsensing, graph-propagation forecasting, "
        "privacy-preserving route selection, on SUMO.",
    )
    sub = parser.add_subparsers(dest="command", required=True, parser_class=OneLineParser)
    groups = {}
    for group, name, help_, description, add_arguments, fn in COMMANDS:
        if group is None:
            target = sub
        else:
            if group not in groups:
                groups[group] = sub.add_parser(group, help=GROUPS[group]).add_subparsers(
                    dest=f"{group}_command", required=True, parser_class=OneLineParser
                )
            target = groups[group]
        p = target.add_parser(name, help=help_, description=description)
        add_arguments(p)
        p.set_defaults(fn=fn)
    return parser


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # --help (0) or a bad flag (2, one line already on stderr)
        return int(exc.code or 0) if not isinstance(exc.code, str) else 2
    return run_cli(args.fn, args)


if __name__ == "__main__":
    sys.exit(main())
