"""The ``mtjax`` console script."""

from __future__ import annotations

import os
import sys

from experiments import main_job, net_cmds, scenario_cmds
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
    return parser


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    args = build_parser().parse_args(argv)
    return run_cli(args.fn, args)


if __name__ == "__main__":
    sys.exit(main())
