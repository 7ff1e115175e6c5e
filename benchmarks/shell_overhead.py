"""Cost of the libsumo shell against the bare ``sumo`` binary.

Three ways to run the same 1000 steps of the same demand:
  bare      the ``sumo`` binary as a subprocess (no Python in the loop);
  libsumo   libsumo stepping from Python, reading nothing;
  snapshot  libsumo stepping and reading the per-step numpy snapshot
            (the default ``reckoned`` reader; it with lane positions; the
            ``getters`` reader, every vehicle's road read every step;
            subscriptions).
Prints medians over ``--repeats`` runs and the ratios, of wall time and of CPU
time (the CPU ratio is the robust one on a shared machine); the last line with
``--json`` is one JSON object (``bare_s``, ``libsumo_s``, ``snapshot_s``,
``snapshot_over_bare``, ...).

    python -m benchmarks.shell_overhead [--net NET --routes ROUTES] --json
"""

from __future__ import annotations

import json
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

from sumo_shell.network import load_network
from sumo_shell.session import SessionConfig, SumoSession
from sumo_shell.tools import binary, sumo_versions

REPO = Path(__file__).resolve().parents[1]
COLORADO = REPO.parent / "shared" / "data" / "colorado_springs"


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _bare(cfg: SessionConfig, steps: int) -> tuple[float, float]:
    """``(wall_s, cpu_s)`` of the sumo binary (CPU time of the child process)."""
    cmd = [binary("sumo"), *cfg.command()[1:], "--end", str(steps)]
    c0, t0 = _children_cpu(), time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True)
    return time.perf_counter() - t0, _children_cpu() - c0


def _libsumo(cfg: SessionConfig, net, steps: int, *, read: bool) -> tuple[float, float, int]:
    """``(wall_s, cpu_s, vehicle_steps)``; SUMO runs inside this process, so its CPU time counts."""
    seen = 0
    with SumoSession(cfg, net, rv_type="__none__") as s:
        c0, t0 = time.process_time(), time.perf_counter()
        for _ in range(steps):
            s.step()
            if read:
                seen += len(s.snapshot().vid)
        return time.perf_counter() - t0, time.process_time() - c0, seen


def main(argv: list[str] | None = None) -> int:
    from experiments.validate import COUNT, STEPS, OneLineParser

    p = OneLineParser(prog="python -m benchmarks.shell_overhead", description=__doc__.split("\n\n")[0])
    p.add_argument("--net", default=str(COLORADO / "colorado_springs.net.xml.gz"), help="network (default Colorado Springs)")
    p.add_argument("--routes", default=str(COLORADO / "colorado_springs_1000s.rou.xml.gz"), help="route file")
    p.add_argument("--steps", type=STEPS, default=1000, help="steps per run (default 1000)")
    p.add_argument("--repeats", type=COUNT, default=5, help="interleaved repeats (default 5)")
    p.add_argument("--json", action="store_true", help="end with one JSON line")
    args = p.parse_args(argv)
    for f in (args.net, args.routes):
        if not Path(f).exists():
            sys.stderr.write(f"benchmarks.shell_overhead: error: file not found: {f}\n")
            return 2
    versions = sumo_versions()
    if not versions.match:  # the ratios would compare two SUMO releases, not the shell's cost
        sys.stderr.write(f"benchmarks.shell_overhead: error: libsumo is SUMO {versions.libsumo}, the sumo binary "
                         f"{versions.tools}; install one release of both (pip install eclipse-sumo=={versions.libsumo})\n")
        return 2
    from sumo_shell.demand import DemandError, UserDemand, check_demand
    from sumo_shell.network import NetworkError

    try:
        net = load_network(args.net)
        check_demand(UserDemand((str(args.routes),)), net)  # routes of another network: one line, not sumo's exit 1
    except (NetworkError, DemandError) as exc:
        sys.stderr.write(f"benchmarks.shell_overhead: error: {exc}\n")
        return 2
    base = SessionConfig(net=Path(args.net), routes=Path(args.routes), seed=0)
    sub = SessionConfig(net=Path(args.net), routes=Path(args.routes), seed=0, reader="subscriptions")
    lanepos = SessionConfig(net=Path(args.net), routes=Path(args.routes), seed=0, lane_positions=True)
    getters = SessionConfig(net=Path(args.net), routes=Path(args.routes), seed=0, reader="getters")
    names = ("bare", "libsumo", "snapshot", "snapshot_lane_pos", "snapshot_getters", "snapshot_subscriptions")
    times: dict[str, list[float]] = {k: [] for k in names}  # wall seconds
    cpu: dict[str, list[float]] = {k: [] for k in names}  # CPU seconds: robust on a shared machine
    seen = 0
    for r in range(args.repeats):  # interleaved, so drift hits all variants alike
        for name, fn in (
            ("bare", lambda: _bare(base, args.steps)),
            ("libsumo", lambda: _libsumo(base, net, args.steps, read=False)[:2]),
            ("snapshot", lambda: _libsumo(base, net, args.steps, read=True)),
            ("snapshot_lane_pos", lambda: _libsumo(lanepos, net, args.steps, read=True)[:2]),
            ("snapshot_getters", lambda: _libsumo(getters, net, args.steps, read=True)[:2]),
            ("snapshot_subscriptions", lambda: _libsumo(sub, net, args.steps, read=True)[:2]),
        ):
            res = fn()
            times[name].append(res[0])
            cpu[name].append(res[1])
            if name == "snapshot":
                seen = res[2]
        print(f"repeat {r + 1}/{args.repeats}: " + ", ".join(f"{k} {times[k][-1]:.2f}s/{cpu[k][-1]:.2f}cpu" for k in names),
              file=sys.stderr)  # fmt: skip
    med = {k: statistics.median(v) for k, v in times.items()}
    mcpu = {k: statistics.median(v) for k, v in cpu.items()}
    out = {
        "net": args.net,
        "steps": args.steps,
        "repeats": args.repeats,
        "sumo": versions.libsumo,
        "vehicle_steps_read": seen,
        "bare_s": round(med["bare"], 4),
        "libsumo_s": round(med["libsumo"], 4),
        "snapshot_s": round(med["snapshot"], 4),
        "snapshot_lane_pos_s": round(med["snapshot_lane_pos"], 4),
        "snapshot_getters_s": round(med["snapshot_getters"], 4),
        "snapshot_subscriptions_s": round(med["snapshot_subscriptions"], 4),
        "getters_over_bare": round(med["snapshot_getters"] / med["bare"], 3),
        "reckoned_over_getters": round(med["snapshot"] / med["snapshot_getters"], 3),
        "lane_pos_over_bare": round(med["snapshot_lane_pos"] / med["bare"], 3),
        "libsumo_over_bare": round(med["libsumo"] / med["bare"], 3),
        "snapshot_over_bare": round(med["snapshot"] / med["bare"], 3),
        "subscriptions_over_getters": round(med["snapshot_subscriptions"] / med["snapshot_getters"], 3),
        "snapshot_us_per_vehicle": round(1e6 * (mcpu["snapshot"] - mcpu["libsumo"]) / max(seen, 1), 3),
        "bare_cpu_s": round(mcpu["bare"], 4),
        "libsumo_cpu_s": round(mcpu["libsumo"], 4),
        "snapshot_cpu_s": round(mcpu["snapshot"], 4),
        "snapshot_over_bare_cpu": round(mcpu["snapshot"] / mcpu["bare"], 3),
        "lane_pos_over_bare_cpu": round(mcpu["snapshot_lane_pos"] / mcpu["bare"], 3),
        "subscriptions_over_getters_cpu": round(mcpu["snapshot_subscriptions"] / mcpu["snapshot_getters"], 3),
        "reckoned_over_getters_cpu": round(mcpu["snapshot"] / mcpu["snapshot_getters"], 3),
    }
    print(f"median of {args.repeats} runs, {args.steps} steps on {Path(args.net).name}, SUMO {versions.libsumo} "
          "(wall; CPU time in brackets):")
    print(f"  bare sumo binary        {out['bare_s']:.3f} s  [{out['bare_cpu_s']:.3f} s]")
    print(f"  libsumo, no reads       {out['libsumo_s']:.3f} s  ({out['libsumo_over_bare']:.2f} x bare) [{out['libsumo_cpu_s']:.3f} s]")
    print(f"  libsumo + snapshot      {out['snapshot_s']:.3f} s  ({out['snapshot_over_bare']:.2f} x bare, target <= 1.3) "
          f"[{out['snapshot_cpu_s']:.3f} s, {out['snapshot_over_bare_cpu']:.2f} x bare]")
    print(f"  ... plus lane positions {out['snapshot_lane_pos_s']:.3f} s  ({out['lane_pos_over_bare']:.2f} x bare)")
    print(f"  ... every road read     {out['snapshot_getters_s']:.3f} s  ({out['getters_over_bare']:.2f} x bare; "
          f"reckoned {out['reckoned_over_getters']:.2f} x this)")
    print(f"  ... with subscriptions  {out['snapshot_subscriptions_s']:.3f} s  ({out['subscriptions_over_getters']:.2f} x getters)")
    print(f"  snapshot cost           {out['snapshot_us_per_vehicle']:.2f} us per vehicle-step")
    if args.json:
        print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
