"""Cost of the libsumo shell against the bare ``sumo`` binary.

Three ways to run the same 1000 steps of the same demand:
  bare      the ``sumo`` binary as a subprocess (no Python in the loop);
  libsumo   libsumo stepping from Python, reading nothing;
  snapshot  libsumo stepping and reading the per-step numpy snapshot
            (getters; getters plus lane positions; subscriptions).
Prints medians over ``--repeats`` runs and the ratios; the last line with
``--json`` is one JSON object (``bare_s``, ``libsumo_s``, ``snapshot_s``,
``snapshot_over_bare``, ...).

    python -m benchmarks.shell_overhead [--net NET --routes ROUTES] --json
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

from sumo_shell.network import load_network
from sumo_shell.session import SessionConfig, SumoSession
from sumo_shell.tools import binary

REPO = Path(__file__).resolve().parents[1]
COLORADO = REPO.parent / "shared" / "data" / "colorado_springs"


def _bare(cfg: SessionConfig, steps: int) -> float:
    cmd = [binary("sumo"), *cfg.command()[1:], "--end", str(steps)]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, capture_output=True)
    return time.perf_counter() - t0


def _libsumo(cfg: SessionConfig, net, steps: int, *, read: bool) -> tuple[float, int]:
    seen = 0
    with SumoSession(cfg, net, rv_type="__none__") as s:
        t0 = time.perf_counter()
        for _ in range(steps):
            s.step()
            if read:
                seen += len(s.snapshot().vid)
        return time.perf_counter() - t0, seen


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.shell_overhead", description=__doc__.split("\n\n")[0])
    p.add_argument("--net", default=str(COLORADO / "colorado_springs.net.xml.gz"), help="network (default Colorado Springs)")
    p.add_argument("--routes", default=str(COLORADO / "colorado_springs_1000s.rou.xml.gz"), help="route file")
    p.add_argument("--steps", type=int, default=1000)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--json", action="store_true", help="end with one JSON line")
    args = p.parse_args(argv)
    for f in (args.net, args.routes):
        if not Path(f).exists():
            sys.stderr.write(f"benchmarks.shell_overhead: error: file not found: {f}\n")
            return 2
    net = load_network(args.net)
    base = SessionConfig(net=Path(args.net), routes=Path(args.routes), seed=0)
    sub = SessionConfig(net=Path(args.net), routes=Path(args.routes), seed=0, reader="subscriptions")
    lanepos = SessionConfig(net=Path(args.net), routes=Path(args.routes), seed=0, lane_positions=True)
    times: dict[str, list[float]] = {
        "bare": [], "libsumo": [], "snapshot": [], "snapshot_lane_pos": [], "snapshot_subscriptions": []
    }  # fmt: skip
    seen = 0
    for r in range(args.repeats):  # interleaved, so drift hits all variants alike
        times["bare"].append(_bare(base, args.steps))
        times["libsumo"].append(_libsumo(base, net, args.steps, read=False)[0])
        t, seen = _libsumo(base, net, args.steps, read=True)
        times["snapshot"].append(t)
        times["snapshot_lane_pos"].append(_libsumo(lanepos, net, args.steps, read=True)[0])
        times["snapshot_subscriptions"].append(_libsumo(sub, net, args.steps, read=True)[0])
        print(f"repeat {r + 1}/{args.repeats}: " + ", ".join(f"{k} {v[-1]:.2f}s" for k, v in times.items()), file=sys.stderr)
    med = {k: statistics.median(v) for k, v in times.items()}
    out = {
        "net": args.net,
        "steps": args.steps,
        "repeats": args.repeats,
        "vehicle_steps_read": seen,
        "bare_s": round(med["bare"], 4),
        "libsumo_s": round(med["libsumo"], 4),
        "snapshot_s": round(med["snapshot"], 4),
        "snapshot_lane_pos_s": round(med["snapshot_lane_pos"], 4),
        "snapshot_subscriptions_s": round(med["snapshot_subscriptions"], 4),
        "lane_pos_over_bare": round(med["snapshot_lane_pos"] / med["bare"], 3),
        "libsumo_over_bare": round(med["libsumo"] / med["bare"], 3),
        "snapshot_over_bare": round(med["snapshot"] / med["bare"], 3),
        "subscriptions_over_getters": round(med["snapshot_subscriptions"] / med["snapshot"], 3),
        "snapshot_us_per_vehicle": round(1e6 * (med["snapshot"] - med["libsumo"]) / max(seen, 1), 3),
    }
    print(f"median of {args.repeats} runs, {args.steps} steps on {Path(args.net).name}:")
    print(f"  bare sumo binary        {out['bare_s']:.3f} s")
    print(f"  libsumo, no reads       {out['libsumo_s']:.3f} s  ({out['libsumo_over_bare']:.2f} x bare)")
    print(f"  libsumo + snapshot      {out['snapshot_s']:.3f} s  ({out['snapshot_over_bare']:.2f} x bare, target <= 1.3)")
    print(f"  ... plus lane positions {out['snapshot_lane_pos_s']:.3f} s  ({out['lane_pos_over_bare']:.2f} x bare)")
    print(f"  ... with subscriptions  {out['snapshot_subscriptions_s']:.3f} s  ({out['subscriptions_over_getters']:.2f} x getters)")
    print(f"  snapshot cost           {out['snapshot_us_per_vehicle']:.2f} us per vehicle-step")
    if args.json:
        print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
