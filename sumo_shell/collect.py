"""Recording per-step, per-segment traffic series from SUMO for forecasting.

One run = one scenario, one seed, ``steps`` seconds: per step the crowdsensed
estimates (``mtjax.sensing``: P_e, N_e and their mask) and the ground truth
(RV share, vehicle count, mean speed). Runs are independent processes' work;
each is written atomically to its own ``.npz``, so an interrupted collection
resumes by skipping the files that exist.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import jax
import numpy as np

from mtjax import sensing
from mtjax.files import atomic_write
from sumo_shell.actions import NO_ACTIONS, Actions
from sumo_shell.demand import UserDemand, key_fields, user_run
from sumo_shell.loop import run_loop
from sumo_shell.network import RoadNetwork, load_network
from sumo_shell.observe import ground_truth, padded_vehicles
from sumo_shell.scenarios import build_scenario, scenario_config
from sumo_shell.session import SessionConfig, SumoSession
from sumo_shell.state import Snapshot, StateView

__all__ = ["RunSpec", "SeriesRecorder", "collect_run", "RUN_ARRAYS", "RUN_FORMAT", "collect_rv_rate"]

RUN_FORMAT = 1  # bump when a run's arrays change meaning: cached runs of another format are not reused
RUN_ARRAYS = ("est_rv_rate", "est_count", "est_mask", "true_rv_rate", "true_count", "true_mask", "mean_speed")


@dataclass(frozen=True)
class RunSpec:
    """One collection run.

    Attributes:
      net: network file.
      scenario: time-of-day name.
      seed: demand and SUMO seed.
      steps: simulated seconds recorded.
      spawn_rv_rate: RV probability at spawn.
      radius_m: sensing radius.
      demand: a user's demand instead of the generated scenario.
      demand_scale: multiplies every inflow of a generated scenario.
    """

    net: str
    scenario: str
    seed: int
    steps: int
    spawn_rv_rate: float = 0.55
    radius_m: float = 30.0
    demand: UserDemand | None = None  # a user's demand (``scenario`` is its label); spawn_rv_rate is its RV share
    demand_scale: float = 1.0  # multiplies every inflow of a generated scenario

    def identity(self, net_sha256: str) -> dict:
        """Everything that changes this run's arrays: the spec with the network's content in place of its path."""
        d = {k: v for k, v in key_fields(self).items() if k != "net"}
        return {**d, "net_sha256": net_sha256, "format": RUN_FORMAT}

    def filename(self, net_sha256: str) -> str:
        """Cache file name: scenario and seed to read, and a hash of :meth:`identity`."""
        h = hashlib.sha256(json.dumps(self.identity(net_sha256), sort_keys=True).encode()).hexdigest()[:12]
        return f"run_{self.scenario}_s{self.seed}_{h}.npz"


class SeriesRecorder:
    """An observer (a ``sumo_shell.loop.Controller`` that never acts) filling ``arrays``: ``RUN_ARRAYS``, ``(steps, E)`` each.

    Per step: the crowdsensed estimates (``mtjax.sensing.crowdsense`` within ``radius_m``) and the ground truth.
    """

    name = "series"

    def __init__(self, net: RoadNetwork, steps: int, radius_m: float) -> None:
        n = net.n_segments
        self.n = n
        self._sense = jax.jit(lambda v: sensing.crowdsense(net.graph, v, radius_m)[1])
        self.arrays = {k: np.zeros((steps, n), np.bool_ if k.endswith("mask") else np.float32) for k in RUN_ARRAYS}
        self._t = 0

    def on_step(self, snap: Snapshot, state: StateView) -> Actions:
        t, out = self._t, self.arrays
        est = self._sense(padded_vehicles(snap))
        truth = ground_truth(snap, self.n)
        out["est_rv_rate"][t] = np.asarray(est.p_e)
        out["est_count"][t] = np.asarray(est.n_e)
        out["est_mask"][t] = np.asarray(est.observed)
        out["true_rv_rate"][t] = truth.rv_rate
        out["true_count"][t] = truth.count
        out["true_mask"][t] = truth.occupied
        out["mean_speed"][t] = truth.mean_speed
        self._t += 1
        return NO_ACTIONS

    def stats(self) -> dict:
        return {"recorded_steps": self._t}


def collect_run(
    spec: RunSpec, out_file: str | Path | None = None, *, workdir: str | Path | None = None, extra_args: tuple[str, ...] = ()
) -> dict[str, np.ndarray]:
    """Simulates one run and returns (and optionally writes atomically) its ``(T, E)`` arrays.

    ``extra_args``: further SUMO options (output files, ``sumo_shell.outputs``).
    """
    net = load_network(spec.net)
    cfg = None if spec.demand is not None else scenario_config(
        spec.scenario, spawn_rv_rate=spec.spawn_rv_rate, seed=spec.seed, departure_window_s=float(spec.steps),
        demand_scale=spec.demand_scale,
    )
    tmp = Path(tempfile.mkdtemp(prefix="mtjax_collect_", dir=workdir))
    try:
        rule = None
        if spec.demand is not None:
            sumocfg, rule = user_run(net.path, spec.demand, tmp, steps=spec.steps, rv_share=spec.spawn_rv_rate, seed=spec.seed)
        else:
            sumocfg = build_scenario(net, cfg, tmp, end_s=spec.steps + 1).sumocfg
        recorder = SeriesRecorder(net, spec.steps, spec.radius_m)
        session_cfg = SessionConfig(sumocfg=sumocfg, seed=spec.seed, extra_args=tuple(extra_args))
        with SumoSession(session_cfg, net, rv_rule=rule) as session:
            run_loop(session, spec.steps, recorder, stop_when_empty=False)
        out = recorder.arrays
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    if out_file is not None:
        atomic_write(out_file, lambda part: np.savez_compressed(part, **out), suffix=".npz")
    return out


def collect_rv_rate(net_path: str | Path, routes_path: str | Path | None, steps: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``(T, E)`` crowdsensed RV rate and its mask for one evening run (benchmarks' fallback).

    ``routes_path`` is ignored: demand comes from the evening scenario so that
    RVs and HVs are distinct types.
    """
    arrays = collect_run(RunSpec(str(net_path), "evening", seed, steps))
    return arrays["est_rv_rate"], arrays["est_mask"]
