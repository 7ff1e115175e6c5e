"""What the framework costs on top of SUMO: the same seed and demand as the baseline, as ``ours`` and as Stop/Go.

Five runs of one generated evening scenario (target 50 %, spawn RV rate 0.55,
seed 0) on Colorado Springs (or ``--net``), in this process one after the
other, repeated and interleaved, after one full-length warm-up run per controller
(every vehicle-count size class its kernels meet is compiled before the timed runs):

- ``baseline``: shortest routes, nothing steers (the network as it is);
- ``ours``: crowdsensing + the coordinator's route selection (``sumo_shell.framework.OURS``;
  the shipped Colorado forecaster when the network is Colorado Springs);
- ``rv``: the network unsignalized at its RV-controllable junctions, RVs uncontrolled;
- ``wang``: the same with the shipped Stop/Go policy deciding (``sumo_shell.stopgo``);
- ``phase``: the same with the phase rule and the reservation of [1/6] (``sumo_shell.phase_control``).

Every run checks junction collisions (``priority`` physics' SUMO options, recorded as ``physics``).

Prints medians of the wall times and ``ours_over_baseline``, ``stopgo_over_rv``, ``phase_over_rv``, the time
inside SUMO's own step per method (``sumo_s``: a controller that holds vehicles changes the
traffic SUMO simulates, and work between steps slows SUMO's next step on a busy machine) and
everything outside it in ms per step (``outside_sumo_ms_per_step``), and the framework's parts
in ms per step (sensing, coordinator reports, plan, private route reads, scoring, reroutes;
Stop/Go decisions; the phase controller's whole step). ``--json`` ends with one JSON line.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
COLORADO = REPO.parent / "shared" / "data" / "colorado_springs" / "colorado_springs.net.xml.gz"
FORECASTER = REPO / "experiments" / "models" / "colorado_prop.npz"
CHECKPOINT = REPO / "experiments" / "checkpoints" / "stopgo_colorado"
METHODS = ("baseline", "ours", "rv", "wang", "phase")
PHYSICS = "priority"  # every run: junction collisions checked (sumo_shell.physics)


def _run(method: str, net, unet, layout, steps: int, seed: int, params, prior) -> dict:
    """One run; returns wall seconds, SUMO-only seconds estimate and the controller's part timers."""
    from mtjax.intersection import checkpoint as ckpt
    from mtjax.intersection.dqn import QNetwork
    from sumo_shell.framework import OURS, FrameworkController
    from sumo_shell.loop import ShortestRouteBaseline, run_loop
    from sumo_shell.phase_control import PhaseController
    from sumo_shell.physics import Physics
    from sumo_shell.scenarios import build_scenario, scenario_config
    from sumo_shell.session import SessionConfig, SumoSession
    from sumo_shell.stopgo import StopGoController

    run_net = net if method in ("baseline", "ours") else unet
    if method == "ours":
        ctrl = FrameworkController(net, OURS, 0.5, params, prior=prior, seed=seed)
    elif method == "wang":
        cp = ckpt.load(CHECKPOINT)
        ctrl = StopGoController(unet, layout, cp.params, QNetwork(hidden=cp.dqn.hidden), obs_config=cp.obs, seed=seed)
    elif method == "phase":
        ctrl = PhaseController(unet, layout, yields_by_rules=Physics(PHYSICS).unsignalizes)
    else:
        ctrl = ShortestRouteBaseline()
    with tempfile.TemporaryDirectory(prefix="mtjax_bench_") as tmp:
        built = build_scenario(run_net, scenario_config("evening", spawn_rv_rate=0.55, seed=seed), tmp, end_s=steps + 1)
        cfg = SessionConfig(sumocfg=built.sumocfg, seed=seed, lane_positions=method in ("wang", "phase"),
                            extra_args=Physics(PHYSICS).sumo_args())  # fmt: skip
        t0 = time.perf_counter()
        with SumoSession(cfg, run_net) as session:
            res = run_loop(session, steps, ctrl, stop_when_empty=False)
            sumo_s = session.sumo_step_s
        wall = time.perf_counter() - t0
    stats = res.controller
    parts = dict(stats.get("part_s", {}))
    if "decide_s" in stats and method == "wang":
        parts["stopgo_decide"] = stats["decide_s"]
    if method == "phase":
        parts["phase_step"] = res.controller_s
    return {"wall_s": wall, "sumo_s": sumo_s, "controller_s": res.controller_s, "parts_s": parts, "steps": res.metrics["steps"]}


def main(argv: list[str] | None = None) -> int:
    from experiments.validate import COUNT, SEED, STEPS, OneLineParser

    p = OneLineParser(prog="python -m benchmarks.framework", description=__doc__.split("\n\n")[0])
    p.add_argument("--net", default=None, help="network file, or 'default' for the embedded city (default: Colorado Springs, else the embedded city)")
    p.add_argument("--steps", type=STEPS, default=900, help="steps per run (default 900)")
    p.add_argument("--repeats", type=COUNT, default=3, help="interleaved repeats (default 3)")
    p.add_argument("--seed", type=SEED, default=0, help="demand and SUMO seed, 0 to 2^31-1 (default 0)")
    p.add_argument("--json", action="store_true", help="end with one JSON line")
    try:
        args = p.parse_args(argv)
    except SystemExit as exc:
        return int(exc.code or 0) if not isinstance(exc.code, str) else 2
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    from experiments.common import compilation_cache
    from mtjax.forecast import propagation
    from sumo_shell.default_net import default_network
    from sumo_shell.network import NetworkError, load_network
    from sumo_shell.unsignalize import unsignalized

    compilation_cache()
    if args.net == "default":
        path = default_network()
    else:
        path = Path(args.net) if args.net else (COLORADO if COLORADO.exists() else default_network())
    try:
        net = load_network(path)
    except NetworkError as exc:
        sys.stderr.write(f"python -m benchmarks.framework: error: {exc}\n")
        return 2
    params = prior = None
    if FORECASTER.exists() and net.path.resolve() == COLORADO.resolve():
        params = propagation.load(FORECASTER, net.graph)
        prior = np.load(FORECASTER.with_name(FORECASTER.stem + ".prior.npy"))
    unet, layout = unsignalized(net)
    # One untimed run of each controller at the full length: its kernels compile once per vehicle-count
    # size class, and the fleet grows through several of them. A 60-step warm-up left the larger classes
    # to the first timed repeat (measured: ours 12.4 s there, 6.9-8.2 s in the next two).
    print(f"warming up (compilation, {args.steps} steps per controller) on {net.path.name} ...", file=sys.stderr,
          flush=True)
    for m in ("ours", "wang", "phase"):
        _run(m, net, unet, layout, args.steps, args.seed, params, prior)
    runs: dict[str, list[dict]] = {m: [] for m in METHODS}
    for r in range(args.repeats):
        for m in METHODS:  # interleaved: load drifts hit every method alike
            runs[m].append(_run(m, net, unet, layout, args.steps, args.seed, params, prior))
            print(f"repeat {r + 1}/{args.repeats} {m:8} {runs[m][-1]['wall_s']:6.1f} s", file=sys.stderr, flush=True)
    med = {m: float(np.median([x["wall_s"] for x in v])) for m, v in runs.items()}
    sumo = {m: float(np.median([x["sumo_s"] for x in v])) for m, v in runs.items()}
    # what is not SUMO's own step, per step: the shell's reads and actions plus the controller
    outside = {m: float(np.median([(x["wall_s"] - x["sumo_s"]) for x in v])) * 1000 / args.steps for m, v in runs.items()}
    parts: dict[str, float] = {}
    for m in ("ours", "wang", "phase"):
        keys = set().union(*(x["parts_s"] for x in runs[m]))
        for k in sorted(keys):
            parts[k] = round(1000 * float(np.median([x["parts_s"].get(k, 0.0) for x in runs[m]])) / args.steps, 3)
    out = {
        "net": net.path.name, "steps": args.steps, "repeats": args.repeats, "seed": args.seed,
        "baseline_s": round(med["baseline"], 2), "ours_s": round(med["ours"], 2), "rv_s": round(med["rv"], 2),
        "wang_s": round(med["wang"], 2), "phase_s": round(med["phase"], 2), "physics": PHYSICS,
        "ours_over_baseline": round(med["ours"] / med["baseline"], 3),
        "stopgo_over_rv": round(med["wang"] / med["rv"], 3),
        "phase_over_rv": round(med["phase"] / med["rv"], 3),
        "framework_ms_per_step": round(1000 * (med["ours"] - med["baseline"]) / args.steps, 3),
        "sumo_s": {m: round(v, 2) for m, v in sumo.items()},
        "outside_sumo_ms_per_step": {m: round(v, 3) for m, v in outside.items()},
        "parts_ms_per_step": parts,
        "forecaster": bool(params is not None),
    }  # fmt: skip
    print(f"{net.path.name}, {args.steps} steps, median of {args.repeats}: baseline {out['baseline_s']} s, ours {out['ours_s']} s "
          f"({out['ours_over_baseline']}x), rv {out['rv_s']} s, wang {out['wang_s']} s ({out['stopgo_over_rv']}x), "
          f"phase {out['phase_s']} s ({out['phase_over_rv']}x)")  # fmt: skip
    print("SUMO's own step, s: " + ", ".join(f"{m} {v}" for m, v in out["sumo_s"].items())
          + "; outside it, ms per step: " + ", ".join(f"{m} {v}" for m, v in out["outside_sumo_ms_per_step"].items()))
    print("parts, ms per step: " + ", ".join(f"{k} {v}" for k, v in parts.items()))
    if args.json:
        print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
