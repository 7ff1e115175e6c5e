"""Running a sweep's pending jobs: spawned processes (or Ray tasks), rows written by the workers.

``execute`` is the one job function, run in a worker process: it runs the
job, moves its artefacts into ``<store>.files/<key>/`` (one rename) and then
writes the job's row in one transaction, ``done`` with its result or
``failed`` with its error. The parent only schedules and shows progress, so a
``kill -9`` of the parent or of a worker at any moment loses at most the jobs
that were running, never leaves a partial row, and the next run starts
exactly the jobs without a ``done`` row (failed ones are retried).

A worker that dies (signal, segfault in SUMO) is pinned on the one job it
held (``experiments.sweep.pool``): that job is retried in a fresh worker, and
recorded as failed after ``max_crashes`` retries, so one bad job cannot stall
a sweep and the others are not disturbed.
"""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
import time
import traceback
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

from experiments.progress import Progress
from experiments.sweep.schedule import longest_first
from experiments.sweep.pool import cpu_slots, run_pool
from experiments.sweep.store import SweepStore, files_dir
from mtjax.files import part_path, remove_stale_parts

__all__ = ["execute", "run_jobs", "run_jobs_ray", "SweepReport", "RayUnavailable", "worker_env"]


# One XLA thread per worker: N workers on N cores. JAX's default thread pool spans every core,
# so parallel workers fought over the cores (tiny sweep at 600 steps, 2 cores: 27 s with 1 worker
# either way; 2 workers 29 s with XLA's threads, 17 s with these). Kept when the user sets XLA_FLAGS.
SINGLE_THREAD_XLA = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"


def worker_env() -> dict[str, str]:
    """Environment of sweep workers (set before their first import of JAX)."""
    env = {"JAX_PLATFORMS": os.environ.get("JAX_PLATFORMS", "cpu")}
    if "XLA_FLAGS" not in os.environ:
        env["XLA_FLAGS"] = SINGLE_THREAD_XLA
    return env


class RayUnavailable(RuntimeError):
    """``--ray`` was asked for but ``ray`` cannot be imported."""


@dataclass(frozen=True)
class SweepReport:
    """What one ``run_jobs`` call did (counts over the sweep's distinct jobs)."""

    total: int
    done: int
    failed: int
    pending: int
    ran: int
    wall_s: float

    @property
    def jobs_per_hour(self) -> float:
        return 3600.0 * self.ran / self.wall_s if self.wall_s > 0 else 0.0


def _publish(tmp: Path, final: Path) -> None:
    """Moves a finished job's artefact folder into place (a leftover from an uncommitted attempt is replaced)."""
    if final.exists():
        shutil.rmtree(final)
    os.replace(tmp, final)


def execute(store_path: str, job) -> str:
    """Runs one job in this (worker) process and records its row; returns ``done`` or ``failed``."""
    os.environ.setdefault("JAX_PLATFORMS", "cpu")
    key = job.key()
    root = files_dir(store_path)
    tmp = part_path(root / key)  # a killed worker's leftover is removed by the parent (remove_stale_parts)
    scratch = part_path(root / f"{key}.scratch")  # the job's temp files (tempfile's folder) live here too
    scratch.mkdir(parents=True)
    saved_tempdir, tempfile.tempdir = tempfile.tempdir, str(scratch)
    t0 = time.perf_counter()
    result, files, error = None, [], None
    try:
        result, files = job.run(tmp)
        if tmp.exists():
            _publish(tmp, root / key)
    except Exception as exc:  # the job's error goes into its row; the sweep goes on
        tail = "".join(traceback.format_exception(exc)[-6:])
        error = f"{type(exc).__name__}: {exc}\n{tail}"
        files = []
    finally:
        tempfile.tempdir = saved_tempdir
        for leftover in (tmp, scratch):
            if leftover.exists():
                shutil.rmtree(leftover, ignore_errors=True)
    status = "failed" if error is not None else "done"
    with SweepStore(store_path) as store:
        store.record(key, job.kind, job.config(), status, result=result, error=error, files=files,
                     wall_s=round(time.perf_counter() - t0, 3))  # fmt: skip
    return status


def _distinct(jobs: Sequence) -> list:
    seen: dict[str, object] = {}
    for j in jobs:
        seen.setdefault(j.key(), j)
    return list(seen.values())


def _start(jobs: Sequence, store_path: Path, label: str) -> tuple[list, list, dict[str, int]]:
    with SweepStore(store_path) as store:  # creates the file and schema before any worker opens it
        before = store.statuses()
        attempts = store.attempts()
        rows = store.rows()
    todo = longest_first([j for j in jobs if before.get(j.key()) != "done"], rows)  # the tail does not run alone
    if len(todo) < len(jobs):
        retried = sum(before.get(j.key()) == "failed" for j in todo)
        print(f"{label}: resuming: {len(jobs) - len(todo)} of {len(jobs)} jobs already done"
              + (f", retrying {retried} failed" if retried else ""), file=sys.stderr)  # fmt: skip
    return todo, list(jobs), attempts


def _report(jobs: Sequence, store_path: Path, ran: int, t0: float) -> SweepReport:
    with SweepStore(store_path) as store:
        c = store.counts(j.key() for j in jobs)
    return SweepReport(len(jobs), c["done"], c["failed"], c["pending"], ran, time.perf_counter() - t0)


def run_jobs(
    jobs: Sequence, store_path: str | Path, *, workers: int, label: str = "sweep",
    job_fn: Callable[[str, object], str] = execute, max_crashes: int = 2, timeout_s: float | None = None,
    pin_cpus: bool = True,
) -> SweepReport:  # fmt: skip
    """Runs the jobs without a ``done`` row in ``workers`` spawned processes, with a progress bar and ETA.

    Args:
      jobs: the sweep's jobs (``experiments.sweep.jobs.Job``); duplicates by key run once.
      store_path: the SQLite store.
      workers: parallel processes (one libsumo simulation each).
      job_fn: the worker function ``(store_path, job) -> status`` (tests inject one).
      max_crashes: times a job may take its worker process down (signal, segfault) and be
        retried in a fresh worker before it is recorded as failed.
      timeout_s: a job running longer is stopped (its worker killed, its temp folder removed)
        and recorded as failed with the reason; None: no limit.
      pin_cpus: pin each worker to its own share of the CPUs (``pool.cpu_slots``; only
        with 2 or more workers and at least as many CPUs). Wall time only, never results.
    """
    store_path = Path(store_path)
    t0 = time.perf_counter()
    jobs = _distinct(jobs)
    todo, jobs, _ = _start(jobs, store_path, label)
    crashes: Counter = Counter()
    tally = {"done": len(jobs) - len(todo), "failed": 0, "ran": 0}

    with Progress(len(jobs), label) as bar:
        bar.update(tally["done"])

        def on_result(job, kind: str, value) -> list:
            status = value if kind == "ok" else "failed"
            if kind == "crashed":
                with SweepStore(store_path) as store:
                    row = store.get(job.key())
                    if row is not None and row.status == "done":  # it committed, then its worker died
                        status = "done"
                    else:
                        crashes[job.key()] += 1
                        print(f"{label}: a worker died (exit code {value}) running {job.kind} {job.key()}", file=sys.stderr)
                        if crashes[job.key()] <= max_crashes:
                            return [job]  # retried in a fresh worker
                        store.record(job.key(), job.kind, job.config(), "failed",
                                     error=f"WorkerDied: its worker process died {crashes[job.key()]} times "
                                     f"(last exit code {value})")  # fmt: skip
            elif kind == "timeout":
                remove_stale_parts(files_dir(store_path))
                print(f"{label}: {job.kind} {job.key()} ran past {value:g} s and was stopped", file=sys.stderr)
                with SweepStore(store_path) as store:
                    store.record(job.key(), job.kind, job.config(), "failed",
                                 error=f"Timeout: ran longer than the job timeout of {value:g} s and was stopped",
                                 wall_s=float(value))  # fmt: skip
            elif kind == "error":  # job_fn itself failed (execute records the job's own errors)
                with SweepStore(store_path) as store:
                    store.record(job.key(), job.kind, job.config(), "failed", error=str(value))
            tally["done"] += 1
            tally["ran"] += 1
            tally["failed"] += status == "failed"
            bar.update(tally["done"], f"({tally['failed']} failed)")
            return []

        try:
            run_pool(todo, workers, job_fn, lambda j: (str(store_path), j), on_result, env=worker_env(), timeout_s=timeout_s,
                     cpu_sets=cpu_slots(workers) if pin_cpus else None)  # fmt: skip
        finally:
            remove_stale_parts(files_dir(store_path))  # temp folders of workers that died or were stopped
    return _report(jobs, store_path, tally["ran"], t0)


def run_jobs_ray(
    jobs: Sequence, store_path: str | Path, *, address: str, workers: int, label: str = "sweep", max_crashes: int = 2
) -> SweepReport:
    """The same ``execute`` as Ray tasks (``address="local"`` starts a local instance of ``workers`` CPUs).

    The store must be on a file system every Ray node sees (the workers write their rows).
    """
    try:
        import ray
    except ImportError:
        raise RayUnavailable("ray is not installed; install the extra: pip install 'mtjax[ray]'") from None
    store_path = Path(store_path)
    t0 = time.perf_counter()
    jobs = _distinct(jobs)
    todo, jobs, _ = _start(jobs, store_path, label)
    if not todo:
        return _report(jobs, store_path, 0, t0)
    local = address == "local"
    ray.init(address=None if local else address, num_cpus=workers if local else None, include_dashboard=False,
             log_to_driver=False, ignore_reinit_error=True, runtime_env={"env_vars": worker_env()})  # fmt: skip
    try:
        task = ray.remote(num_cpus=1, max_retries=max_crashes)(execute)
        pending = {task.remote(str(store_path), j): j for j in todo}
        done, failed = len(jobs) - len(todo), 0
        with Progress(len(jobs), label + " (ray)") as bar:
            bar.update(done)
            while pending:
                ready, _ = ray.wait(list(pending), num_returns=1)
                for ref in ready:
                    job = pending.pop(ref)
                    try:
                        status = ray.get(ref)
                    except ray.exceptions.RayError as exc:  # the worker died max_retries + 1 times
                        with SweepStore(store_path) as store:
                            store.record(job.key(), job.kind, job.config(), "failed", error=f"{type(exc).__name__}: {exc}")
                        status = "failed"
                    done, failed = done + 1, failed + (status == "failed")
                    bar.update(done, f"({failed} failed)")
    finally:
        if local:
            ray.shutdown()
    return _report(jobs, store_path, len(todo), t0)
