"""Sweep jobs: one SUMO simulation each, keyed by a hash of its config.

Each job knows its kind, its config (a JSON-able dict, stored with the row),
its key and how to run itself in a worker process into a folder for its
artefacts. The key hashes the config with the network's *content* hash in
place of its path, so moving a network file does not redo finished jobs and
editing it does.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path
from typing import Protocol

from experiments.results import spec_fields
from experiments.sweep.config import SweepConfig
from mtjax.files import file_sha256

__all__ = ["Job", "RouteSelectionJob", "ForecastDataJob", "CoordinationSweepJob", "expand", "job_key"]


class Job(Protocol):
    """What the runner and the store need of a job."""

    kind: str

    def config(self) -> dict: ...

    def key(self) -> str: ...

    def run(self, folder: Path) -> tuple[dict, list[str]]:
        """Runs in this process; artefacts go into ``folder``; returns (result, artefact names)."""
        ...


def job_key(kind: str, config: dict) -> str:
    """16 hex digits of sha256 over the kind and the config (without the network's path label)."""
    blob = json.dumps({"kind": kind, **{k: v for k, v in config.items() if k != "net"}}, sort_keys=True)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


@lru_cache(maxsize=None)
def _network(label: str) -> tuple[str, str]:
    """``(path, sha256 of the file)`` of a network label (``default``: the embedded city)."""
    if label == "default":
        from sumo_shell.default_net import default_network

        path = Path(default_network())
    elif label.startswith("sumo:"):
        from sumo_shell.tools import sumo_file

        path = sumo_file(label[len("sumo:") :])
    else:
        path = Path(label)
        if not path.exists():
            raise FileNotFoundError(f"network not found: {label}")
    return str(path), file_sha256(path)


def _sumo_args(folder: Path, on: bool) -> tuple[str, ...]:
    if not on:
        return ()
    from sumo_shell.outputs import native_outputs

    return native_outputs(folder).args


def _artefacts(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir()) if folder.exists() else []


@dataclass(frozen=True)
class _SpecJob:
    """A job made of a spec dataclass on one network; its config is the spec's fields plus the network."""

    net_label: str
    net_sha256: str
    spec: "object"
    sumo_outputs: bool = False

    def config(self) -> dict:
        cfg = {**spec_fields(self.spec), "net": self.net_label, "net_sha256": self.net_sha256}
        cfg.update(self._identity(cfg))
        if self.sumo_outputs:  # only then: the key of a job without outputs stays as it was
            cfg["sumo_outputs"] = True
        return cfg

    def _identity(self, cfg: dict) -> dict:
        """Config entries to replace (e.g. a file path by the file's hash)."""
        return {}

    def key(self) -> str:
        return job_key(self.kind, self.config())


@dataclass(frozen=True)
class RouteSelectionJob(_SpecJob):
    """A route-selection simulation (``experiments.route_selection.run_job``); spec a ``RouteJob``."""

    kind: str = "route_selection"

    def _identity(self, cfg: dict) -> dict:
        return _forecaster_identity(cfg)

    def run(self, folder: Path) -> tuple[dict, list[str]]:
        from experiments.route_selection import run_job

        return run_job(self.spec, sumo_args=_sumo_args(folder, self.sumo_outputs)), _artefacts(folder)


@dataclass(frozen=True)
class ForecastDataJob(_SpecJob):
    """A forecasting-data run (``sumo_shell.collect.collect_run``); spec a ``RunSpec``; arrays go to ``run.npz``."""

    kind: str = "forecast_data"

    def run(self, folder: Path) -> tuple[dict, list[str]]:
        os.environ.setdefault("JAX_PLATFORMS", "cpu")  # before sumo_shell.collect imports jax
        from sumo_shell.collect import collect_run

        arrays = collect_run(self.spec, folder / "run.npz", extra_args=_sumo_args(folder, self.sumo_outputs))
        true_mask, est_mask = arrays["true_mask"], arrays["est_mask"]
        result = {
            "job": asdict(self.spec),
            "shape": list(true_mask.shape),
            "occupied_pairs": int(true_mask.sum()),
            "observed_pairs": int(est_mask.sum()),
            "mean_true_rv_rate": float(arrays["true_rv_rate"][true_mask].mean()) if true_mask.any() else 0.0,
            "arrays": "run.npz",
        }
        return result, _artefacts(folder)


@dataclass(frozen=True)
class CoordinationSweepJob(_SpecJob):
    """A coordination simulation (``experiments.coordination.run_job``); spec a ``CoordinationJob``."""

    kind: str = "coordination"

    def _identity(self, cfg: dict) -> dict:
        # the checkpoint's and forecaster's content, not their paths, identify them
        ident = {"checkpoint": _file_sha(cfg["checkpoint"] + ".msgpack")} if cfg.get("checkpoint") else {}
        return {**ident, **_forecaster_identity(cfg)}

    def config(self) -> dict:
        cfg = super().config()
        if cfg.get("keep_lights", 0) is None:
            del cfg["keep_lights"]  # the calibration's choice: keys of jobs from before the option stay valid
        from experiments.coordination import HYBRID_METHODS, controller_identity

        if cfg.get("method") in HYBRID_METHODS:
            from experiments.hybrid import selection_version

            cfg["hybrid_selection"] = selection_version()  # the calibration's code and settings
        cfg.update(controller_identity(cfg.get("method", "")))  # the reservation controller's behaviour
        return cfg

    def run(self, folder: Path) -> tuple[dict, list[str]]:
        from experiments.coordination import run_job

        return run_job(self.spec, sumo_args=_sumo_args(folder, self.sumo_outputs)), _artefacts(folder)


def _file_sha(path: str) -> str:
    return file_sha256(path)[:16]


def _forecaster_identity(cfg: dict) -> dict:
    """A forecaster by the content of its parameters and its occupancy prior (the file the coordinator also reads)."""
    if not cfg.get("forecaster"):
        return {}
    from experiments.forecast_cmds import prior_path

    prior = prior_path(cfg["forecaster"])
    return {"forecaster": _file_sha(cfg["forecaster"]), "forecaster_prior": _file_sha(str(prior)) if prior.exists() else None}


def _scale(label: str) -> float:
    """A network's own demand scale (the embedded city's calibrated one, 1 elsewhere)."""
    from experiments.common import demand_scale_for

    return demand_scale_for(label, None)


def _demand(entry: str):
    """A scenarios entry -> ``(label, UserDemand or None)``."""
    from sumo_shell.demand import parse_demand_label

    demand = parse_demand_label(entry)
    return (entry, None) if demand is None else (demand.label(), demand)


def expand(config: SweepConfig) -> list[Job]:
    """Every job of a sweep, in a stable order (kind, network, scenario, target, seed, method)."""
    from experiments.route_selection import LEARNED, RouteJob
    from sumo_shell.collect import RunSpec

    jobs: list[Job] = []
    rs = config.route_selection
    if rs is not None:
        for label in rs.networks:
            path, sha = _network(label)
            for entry in rs.scenarios:
                scen, demand = _demand(entry)
                for target in rs.targets:
                    for seed in rs.seeds:
                        for m in rs.methods:
                            if m == "floor" and demand is not None:
                                continue  # a user's demand draws RVs uniformly: no floor run
                            learned = m in LEARNED
                            spec = RouteJob(
                                path, scen, target, seed, m, rs.steps, rs.forecaster if learned else None,
                                rs.ldp_epsilon if learned else None, rs.period_steps, demand=demand,
                                demand_scale=_scale(label),
                            )  # fmt: skip
                            jobs.append(RouteSelectionJob(label, sha, spec, config.sumo_outputs))
    fd = config.forecast_data
    if fd is not None:
        for label in fd.networks:
            path, sha = _network(label)
            for entry in fd.scenarios:
                scen, demand = _demand(entry)
                for rate in fd.spawn_rv_rates:
                    for seed in fd.seeds:
                        spec = RunSpec(path, scen, seed, fd.steps, rate, fd.radius_m, demand, _scale(label))
                        jobs.append(ForecastDataJob(label, sha, spec, config.sumo_outputs))
    co = config.coordination
    if co is not None:
        from experiments.coordination import build_jobs

        for label in co.networks:
            path, sha = _network(label)
            for entry in co.scenarios:
                scen, demand = _demand(entry)
                specs = build_jobs(
                    path, [scen], co.rates, co.methods, len(co.seeds), co.steps, co.checkpoint_path, co.forecaster,
                    seeds_list=co.seeds, physics=co.physics, demand=demand, demand_scale=_scale(label), policy=co.policy_path,
                    speed_factor_max=co.speed_factor_max, speed_bound=co.speed_bound, junction_delay=co.junction_delay,
                )  # fmt: skip
                jobs.extend(CoordinationSweepJob(label, sha, spec, config.sumo_outputs) for spec in specs)
    return jobs
