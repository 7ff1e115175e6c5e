"""Running independent simulation jobs in parallel processes, with progress and failures kept."""

from __future__ import annotations

import multiprocessing as mp
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Callable, Sequence

from experiments.progress import Progress


def run_parallel(
    tasks: Sequence[tuple[str, Callable, tuple]], workers: int, *, label: str, already_done: int = 0
) -> list[str]:
    """Runs ``fn(*args)`` for each ``(name, fn, args)`` in a process pool.

    Processes are spawned, never forked (libsumo allows one simulation per
    process; JAX is not fork-safe). A failing task does not stop the others.

    Returns:
      One ``"name: Error: message"`` line per failed task.
    """
    failed: list[str] = []
    total = len(tasks) + already_done
    done = already_done
    with Progress(total, label) as bar:
        bar.update(done)
        if not tasks:
            return failed
        ctx = mp.get_context("spawn")
        with ProcessPoolExecutor(max_workers=max(1, min(workers, len(tasks))), mp_context=ctx) as pool:
            futures = {pool.submit(fn, *args): name for name, fn, args in tasks}
            for fut in as_completed(futures):
                try:
                    fut.result()
                except Exception as exc:  # a failed task keeps its error; the others go on
                    failed.append(f"{futures[fut]}: {type(exc).__name__}: {exc}")
                done += 1
                bar.update(done, f"({len(failed)} failed)")
    return failed
