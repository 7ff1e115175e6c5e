"""Selective unsignalization (``hybrid``): which junctions keep their lights, from a calibration run.

For one network, time of day and RV rate, two calibration runs on a seed that
no evaluation uses (``CALIBRATION_SEED``): ``tl_rv`` (every junction lit, RVs
driving) and ``phase`` (every candidate RV-controlled), each with the
per-junction delay observer (``sumo_shell.junction_delay``). A junction keeps
its lights where its delay under the lights was lower than under RV control
(by ``MARGIN``). The choice is cached on disk, keyed by everything that
changes it (network content, scenario, rate, steps, seed, physics, code
version), and recorded in every hybrid run's result.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import replace
from pathlib import Path

__all__ = ["CALIBRATION_SEED", "MARGIN", "hybrid_selection", "choose_lights"]

CALIBRATION_SEED = 1000
MARGIN = 1.0  # keep the lights unless RV control measured strictly lower delay
_VERSION = 2  # bump when the calibration's controller or delay probe changes behaviour


def choose_lights(delay_lit: dict[str, float], delay_rv: dict[str, float], *, margin: float = MARGIN) -> list[str]:
    """Junction ids whose delay with lights is at most ``margin`` times their delay under RV control."""
    return sorted(j for j in delay_rv if j in delay_lit and delay_lit[j] <= margin * delay_rv[j])


def _cache_file(job) -> Path:
    from sumo_shell.default_net import cache_dir

    h = hashlib.sha256(Path(job.net).read_bytes())
    from sumo_shell.phase_control import PhaseControlConfig

    h.update(json.dumps([job.scenario, job.rv_rate, job.steps, CALIBRATION_SEED, job.physics, MARGIN, _VERSION]).encode())
    h.update(repr(PhaseControlConfig()).encode())  # the calibration's controller settings
    folder = cache_dir() / "hybrid"
    folder.mkdir(parents=True, exist_ok=True)
    return folder / f"{Path(job.net).name.split('.')[0]}_{job.scenario}_r{job.rv_rate}_{h.hexdigest()[:12]}.json"


def hybrid_selection(job) -> dict:
    """``{"keep_lights": [...], "delay_lit_s": {...}, "delay_rv_s": {...}, "seed", ...}`` for ``job``'s cell (cached)."""
    from experiments.coordination import run_job
    from experiments.results import write_json_atomic

    if job.seed == CALIBRATION_SEED:
        raise ValueError(f"seed {CALIBRATION_SEED} is the hybrid calibration seed; evaluate on other seeds")
    path = _cache_file(job)
    if path.exists():
        return json.loads(path.read_text())
    base = replace(job, seed=CALIBRATION_SEED, checkpoint=None, forecaster=None)
    lit = run_job(replace(base, method="tl_rv"), probe_delay=True)
    rv = run_job(replace(base, method="phase"), probe_delay=True)
    d_lit = lit["controller"]["junction_delay_s"]
    d_rv = rv["controller"]["junction_delay_s"]
    out = {
        "keep_lights": choose_lights(d_lit, d_rv),
        "delay_lit_s": d_lit,
        "delay_rv_s": d_rv,
        "seed": CALIBRATION_SEED,
        "scenario": job.scenario,
        "rv_rate": job.rv_rate,
        "steps": job.steps,
        "physics": job.physics,
        "calibration_waiting_s": {"tl_rv": lit["avg_waiting_s"], "phase": rv["avg_waiting_s"]},
    }
    write_json_atomic(path, out)
    return out
