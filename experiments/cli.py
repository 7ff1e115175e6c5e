"""The ``mtjax`` console script."""

from __future__ import annotations

import os
import sys

from experiments import data_cmds, forecast_cmds, main_job, net_cmds, route_selection, scenario_cmds
from experiments.common import OneLineParser, run_cli


def build_parser() -> OneLineParser:
    parser = OneLineParser(
        prog="mtjax",
        description="Large-scale mixed traffic control: RV crowdsensing, graph-propagation forecasting, "
        "privacy-preserving route selection, on SUMO.",
    )
    sub = parser.add_subparsers(dest="command", required=True, parser_class=OneLineParser)

    p = sub.add_parser("run", help="run the main job on a scenario (default: embedded city, evening)",
                       description="Build a scenario, simulate it with the shortest-route baseline, print a summary "
                       "and write DIR/result.json with the full config.")  # fmt: skip
    main_job.add_arguments(p)
    p.set_defaults(fn=main_job.main)

    net = sub.add_parser("net", help="inspect or import road networks").add_subparsers(
        dest="net_command", required=True, parser_class=OneLineParser
    )
    p = net.add_parser("info", help="segments, arcs, junctions, km of road, border segments",
                       description="Print what mtjax sees in a SUMO network.")  # fmt: skip
    net_cmds.add_info_arguments(p)
    p.set_defaults(fn=net_cmds.info)
    p = net.add_parser("import-osm", help="OpenStreetMap extract -> simplified SUMO network",
                       description="Run netconvert with the paper's simplification: only main road types, no "
                       "turnarounds, guessed traffic lights, joined close junctions, largest component.")  # fmt: skip
    net_cmds.add_import_arguments(p)
    p.set_defaults(fn=net_cmds.import_cmd)

    scen = sub.add_parser("scenario", help="build mixed-traffic scenarios").add_subparsers(
        dest="scenario_command", required=True, parser_class=OneLineParser
    )
    p = scen.add_parser("build", help="write a runnable .sumocfg for a time-of-day scenario",
                        description="Routes between border spawn/sink segments (duarouter), RVs and HVs as "
                        "distinct vehicle types; same seed, byte-identical route files.")  # fmt: skip
    scenario_cmds.add_build_arguments(p)
    p.set_defaults(fn=scenario_cmds.build)
    data = sub.add_parser("data", help="collect forecasting data from SUMO").add_subparsers(
        dest="data_command", required=True, parser_class=OneLineParser
    )
    p = data.add_parser("collect", help="record per-step, per-segment crowdsensed and true series",
                        description="Run SUMO (parallel processes, resumable) and write a forecasting dataset: "
                        "crowdsensed P_e, N_e with masks, true RV rate, count and mean speed per segment and step.")  # fmt: skip
    data_cmds.add_collect_arguments(p)
    p.set_defaults(fn=data_cmds.collect)
    fc = sub.add_parser("forecast", help="fit the coordinator's forecaster").add_subparsers(
        dest="forecast_command", required=True, parser_class=OneLineParser
    )
    p = fc.add_parser("fit", help="fit graph propagation on a dataset's training runs",
                      description="Least-squares fit of the graph-propagation model on the training runs "
                      "(70 %% by run) of a dataset; writes the parameters the coordinator loads.")  # fmt: skip
    forecast_cmds.add_fit_arguments(p)
    p.set_defaults(fn=forecast_cmds.fit)

    exp = sub.add_parser("experiment", help="the paper's experiments").add_subparsers(
        dest="experiment_command", required=True, parser_class=OneLineParser
    )
    p = exp.add_parser("route-selection", help="shortage index: baseline vs the paper's method vs ours",
                       description="Runs the shortest-route baseline, the paper's route selection, ours and the "
                       "noise floor with identical demand and seeds; writes OUT/summary.json and figures.")  # fmt: skip
    route_selection.add_arguments(p)
    p.set_defaults(fn=route_selection.main)
    return parser


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    args = build_parser().parse_args(argv)
    return run_cli(args.fn, args)


if __name__ == "__main__":
    sys.exit(main())
