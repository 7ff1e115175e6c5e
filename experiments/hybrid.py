"""Selective unsignalization (``hybrid``): which junctions keep their lights, from a calibration run.

For one network, time of day and RV rate, three calibration runs on a seed
that no evaluation uses (``CALIBRATION_SEED``): ``tl_rv`` (every junction lit,
RVs driving), ``rv`` (every candidate unsignalized, RVs uncontrolled) and
``phase`` (every candidate RV-controlled), each with the per-junction delay
observer (``sumo_shell.junction_delay``). Each junction takes the option with
the least delay there (``choose``): it keeps its lights, runs RV control, or
runs unsignalized without control (ties go to the lights, then to no control).
The choice is cached on disk, keyed by everything that changes it (network
content, scenario or the user's demand files, demand scale, rate, steps, seed, physics,
controller settings, code version), and recorded in every hybrid run's result. ``hybrid_rv`` keeps the
same lights and controls nothing.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import replace
from pathlib import Path

__all__ = ["CALIBRATION_SEED", "MARGIN", "calibrations_due", "hybrid_selection", "choose", "selection_version"]

CALIBRATION_SEED = 1000
MARGIN = 1.0  # an option must measure strictly less delay than the lights to replace them
_VERSION = 5  # bump when the calibration's controller or delay probe changes behaviour


def selection_version() -> str:
    """What changes a hybrid choice beyond the job's own fields (goes into hybrid jobs' keys)."""
    from sumo_shell.phase_control import CONTROLLER_VERSION, PhaseControlConfig

    config = hashlib.sha256(repr(PhaseControlConfig()).encode()).hexdigest()[:8]
    return f"v{_VERSION}-c{CONTROLLER_VERSION}-m{MARGIN}-s{CALIBRATION_SEED}-{config}"


def choose(
    delay_lit: dict[str, float], delay_free: dict[str, float], delay_control: dict[str, float], *, margin: float = MARGIN
) -> dict[str, list[str]]:
    """Per junction the option of least delay (vehicle-seconds): ``{"keep_lights", "rv_controlled", "uncontrolled"}``.

    Lights win ties and anything within ``margin`` (a factor); then no control beats RV control on ties.
    A junction missing from any of the three measurements keeps its lights.
    """
    out: dict[str, list[str]] = {"keep_lights": [], "rv_controlled": [], "uncontrolled": []}
    for j in sorted(delay_lit):
        lit, free, ctrl = delay_lit[j], delay_free.get(j), delay_control.get(j)
        if free is None or ctrl is None or lit <= margin * min(free, ctrl):
            out["keep_lights"].append(j)
        elif free <= ctrl:
            out["uncontrolled"].append(j)
        else:
            out["rv_controlled"].append(j)
    return out


def _cache_file(job) -> Path:
    from experiments.results import spec_fields

    from sumo_shell.default_net import cache_dir

    h = hashlib.sha256(Path(job.net).read_bytes())
    from sumo_shell.phase_control import CONTROLLER_VERSION, PhaseControlConfig
    from sumo_shell.tools import sumo_versions

    sumo = sumo_versions()
    h.update(f"controller {CONTROLLER_VERSION}".encode())
    h.update(f"sumo {sumo.libsumo} {sumo.tools}".encode())  # the release the calibration runs ran on
    h.update(json.dumps([job.scenario, job.rv_rate, job.steps, CALIBRATION_SEED, job.physics, MARGIN, _VERSION]).encode())
    extra = {k: v for k, v in spec_fields(job).items()
             if k in ("demand_scale", "demand", "low_rv_spawns_capped", "speed_factor_max", "speed_bound")}  # not default
    if extra:
        h.update(json.dumps(extra, sort_keys=True).encode())  # a user's demand or another demand scale: its own choice
    h.update(repr(PhaseControlConfig()).encode())  # the calibration's controller settings
    folder = cache_dir() / "hybrid"
    folder.mkdir(parents=True, exist_ok=True)
    return folder / f"{Path(job.net).name.split('.')[0]}_{job.scenario}_r{job.rv_rate}_{h.hexdigest()[:12]}.json"


def calibrations_due(jobs) -> int:
    """How many distinct calibrations the hybrid jobs among ``jobs`` (without ``keep_lights``) will run first."""
    from experiments.coordination import HYBRID_METHODS

    files = {_cache_file(j) for j in jobs if j.method in HYBRID_METHODS and j.keep_lights is None}
    return sum(not f.exists() for f in files)


def hybrid_selection(job) -> dict:
    """``{"keep_lights", "rv_controlled", "uncontrolled", "delay_*_s", "seed", ...}`` for ``job``'s cell (cached)."""
    if job.seed == CALIBRATION_SEED:
        raise ValueError(f"seed {CALIBRATION_SEED} is the hybrid calibration seed; evaluate on other seeds")
    import fcntl

    path = _cache_file(job)
    with open(path.with_suffix(".lock"), "w") as lock:  # parallel workers of one sweep calibrate once
        fcntl.flock(lock, fcntl.LOCK_EX)
        if path.exists():
            return json.loads(path.read_text())
        return _calibrate(job, path)


def _calibrate(job, path: Path) -> dict:
    from experiments.coordination import run_job
    from experiments.results import write_json_atomic

    base = replace(job, seed=CALIBRATION_SEED, checkpoint=None, forecaster=None)
    runs = {m: run_job(replace(base, method=m), probe_delay=True) for m in ("tl_rv", "rv", "phase")}
    d = {m: r["controller"]["junction_delay_s"] for m, r in runs.items()}
    out = {
        **choose(d["tl_rv"], d["rv"], d["phase"]),
        "delay_lit_s": d["tl_rv"],
        "delay_uncontrolled_s": d["rv"],
        "delay_rv_controlled_s": d["phase"],
        "seed": CALIBRATION_SEED,
        "scenario": job.scenario,
        "rv_rate": job.rv_rate,
        "steps": job.steps,
        "physics": job.physics,
        "calibration_waiting_s": {m: r["avg_waiting_s"] for m, r in runs.items()},
    }
    write_json_atomic(path, out)
    return out
