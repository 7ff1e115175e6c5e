"""Running independent simulation jobs in parallel processes, with progress and failures kept."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any, Callable, Sequence

from experiments.progress import Progress
from experiments.sweep.pool import cpu_slots, run_pool
from experiments.sweep.runner import worker_env
from mtjax.files import remove_stale_parts


def _call(fn: Callable, args: tuple) -> Any:
    return fn(*args)


def run_parallel(
    tasks: Sequence[tuple[str, Callable, tuple]], workers: int, *, label: str, already_done: int = 0, progress: bool = True
) -> list[str]:
    """Runs ``fn(*args)`` for each ``(name, fn, args)`` in spawned worker processes.

    Uses the sweep runner's pool (``experiments.sweep.pool``): each worker on its
    own share of the CPUs (``cpu_slots``), and a worker that dies is blamed for
    exactly its task. A failing task does not stop the others.

    Returns:
      One ``"name: Error: message"`` line per failed task.
    """
    failed: list[str] = []
    state = {"done": already_done}
    with Progress(len(tasks) + already_done, label, enabled=progress) as bar:
        bar.update(state["done"])
        if not tasks:
            return failed

        def on_result(task, kind: str, value) -> list:
            if kind == "error":
                failed.append(f"{task[0]}: {str(value).strip().splitlines()[-1] if value else 'error'}")
            elif kind == "crashed":
                failed.append(f"{task[0]}: WorkerDied: exit code {value}")
            state["done"] += 1
            bar.update(state["done"], f"({len(failed)} failed)")
            return []

        run_pool(list(tasks), max(1, workers), _call, lambda t: (t[1], t[2]), on_result, env=worker_env(),
                 cpu_sets=cpu_slots(max(1, workers)))  # fmt: skip
    return failed


def run_stored_jobs(
    jobs: Sequence, jobs_dir: Path, store: Callable[[Any, str], str], workers: int, *, label: str, progress: bool = True
) -> list[str]:
    """Runs ``store(job, path)`` for every job without ``jobs_dir/<job.key()>.json`` yet (resumable).

    ``store`` runs the job and writes its JSON atomically; it must be a
    module-level function (workers are spawned). Returns the failed jobs' lines.
    """
    jobs_dir.mkdir(parents=True, exist_ok=True)
    remove_stale_parts(jobs_dir)  # half-written results of killed workers
    todo = [j for j in jobs if not (jobs_dir / f"{j.key()}.json").exists()]
    if len(todo) < len(jobs):
        print(f"resuming: {len(jobs) - len(todo)} of {len(jobs)} jobs already done", file=sys.stderr)
    tasks = [(j.key(), store, (j, str(jobs_dir / f"{j.key()}.json"))) for j in todo]
    try:
        return run_parallel(tasks, workers, label=label, already_done=len(jobs) - len(todo), progress=progress)
    finally:
        remove_stale_parts(jobs_dir)
