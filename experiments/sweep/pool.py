"""A small pool of spawned worker processes that knows which job each worker holds.

``concurrent.futures.ProcessPoolExecutor`` breaks as a whole when one worker
dies (every pending future fails, the other workers are terminated), so a
crash cannot be pinned on the job that caused it. Here each worker has its own
pipe and takes one job at a time; when a worker's process ends unexpectedly,
exactly its job is reported as crashed and a fresh worker takes its place.
Workers are spawned, never forked (libsumo is one simulation per process; JAX
is not fork-safe), and reused for further jobs (imports and JAX's compilation
cache are paid once per worker).

With ``cpu_sets`` each worker slot is pinned to its own CPUs (``cpu_slots``):
on the 2-core machine, 2 workers pinned one per core ran a 16-job sweep in
23.3-27.0 s against 25.3-28.6 s unpinned, faster in every paired repeat
(XLA's threads of one worker no longer preempt the other worker's SUMO;
docs/sweeps.md, Throughput).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import signal
import time
import traceback
from collections import deque
from dataclasses import dataclass, field
from multiprocessing.connection import wait
from typing import Any, Callable, Iterable, Sequence

__all__ = ["run_pool", "cpu_slots"]


def cpu_slots(workers: int, cpus: Sequence[int] | None = None) -> list[frozenset[int]] | None:
    """Disjoint CPU sets, one per worker slot: contiguous equal shares of ``cpus``.

    Args:
      workers: worker processes at once.
      cpus: the CPUs to share out; default: those this process may run on.

    Returns:
      ``workers`` sets (the first ``len(cpus) % workers`` one CPU larger), or None
      where there is nothing to separate: fewer than 2 workers, more workers than
      CPUs, or no affinity control on this platform.
    """
    if cpus is None:
        if not hasattr(os, "sched_getaffinity"):
            return None
        cpus = sorted(os.sched_getaffinity(0))
    cpus = list(cpus)
    if workers < 2 or workers > len(cpus):
        return None
    share, extra = divmod(len(cpus), workers)
    out, start = [], 0
    for k in range(workers):
        size = share + (k < extra)
        out.append(frozenset(cpus[start:start + size]))
        start += size
    return out


def _exit_on_sigterm(signum, frame) -> None:
    """A worker's SIGTERM (the pool stopping it): unwind, so the job's ``finally`` blocks and temporary folders
    are cleaned up, instead of dying where it stands. A second SIGTERM is ignored; the pool sends SIGKILL
    when the clean-up overruns (5 s for a job past its time, 10 s when the pool itself stops)."""
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    raise SystemExit(128 + signum)


def _serve(conn, fn: Callable, env: dict[str, str], cpus: frozenset[int] | None = None) -> None:
    """Worker loop: receive ``args``, send back ``("ok", value)`` or ``("error", text)``; ``None`` ends it."""
    signal.signal(signal.SIGTERM, _exit_on_sigterm)
    os.environ.update(env)  # before any job's imports (JAX reads XLA_FLAGS once)
    if cpus:  # before JAX starts its threads: they inherit the mask
        os.sched_setaffinity(0, cpus)
    while True:
        try:
            args = conn.recv()
        except EOFError:  # the parent is gone: stop after the job in hand
            return
        if args is None:
            return
        conn.send(("started", None))  # the job's time (for a timeout) counts from here, not from the worker's start
        try:
            reply = ("ok", fn(*args))
        except Exception as exc:  # noqa: BLE001 - reported to the parent, the worker lives on
            reply = ("error", _error_line(exc))
        conn.send(reply)


def _error_line(exc: BaseException) -> str:
    """``Type: message`` of a failed job. JAX appends a note on its filtered frames after the message; the
    parent keeps the last line, so the note is dropped here and the message stays."""
    text = "".join(traceback.format_exception_only(exc)).strip()
    kept = [ln for ln in text.splitlines() if ln.strip() and not ln.startswith(_JAX_NOTE)
            and "JAX_TRACEBACK_FILTERING" not in ln and not set(ln.strip()) <= {"-"}]  # fmt: skip
    return " ".join(ln.strip() for ln in kept) or text


_JAX_NOTE = "For simplicity, JAX has removed its internal frames"


@dataclass
class _Worker:
    process: Any
    conn: Any
    item: Any = field(default=None)
    slot: int = 0  # index into the pool's CPU sets
    started: float | None = None  # when the worker began the item (None: not yet)


def _give(w: _Worker, queue: deque, args_of: Callable) -> None:
    item = queue.popleft()
    try:
        w.conn.send(args_of(item))
    except (BrokenPipeError, OSError):  # the worker is gone; the item goes back, its death shows on the sentinel
        queue.appendleft(item)
        return
    w.item = item
    w.started = None


def _stop(w: _Worker) -> None:
    """Ends a worker that overran its job's time: SIGTERM, then SIGKILL after 5 s."""
    w.process.terminate()
    w.process.join(timeout=5)
    if w.process.is_alive():
        w.process.kill()
        w.process.join()
    w.conn.close()


def run_pool(
    items: Iterable, workers: int, fn: Callable, args_of: Callable[[Any], tuple],
    on_result: Callable[[Any, str, Any], Iterable], *, env: dict[str, str] | None = None, ctx=None,
    timeout_s: float | None = None, cpu_sets: Sequence[frozenset[int]] | None = None,
) -> None:  # fmt: skip
    """Runs ``fn(*args_of(item))`` for every item in at most ``workers`` spawned processes.

    Args:
      items: the work, in order.
      workers: processes at once.
      fn: a module-level function (picklable by reference).
      args_of: item -> the arguments sent to the worker.
      on_result: called in the parent as ``on_result(item, kind, value)`` with kind
        ``ok`` (``value`` = what ``fn`` returned), ``error`` (an exception's text)
        , ``crashed`` (``value`` = the process's exit code) or ``timeout``
        (``value`` = the limit; the worker was stopped); it returns items to
        queue again (e.g. a crashed one to retry), usually none.
      env: environment variables set in each worker before its first job.
      timeout_s: seconds one item may take; None: no limit.
      cpu_sets: one CPU set per worker slot (``cpu_slots``); a worker runs pinned to
        its slot's set and a replacement takes the slot of the worker it replaces.
        None: not pinned. Results do not depend on it, only wall time.
    """
    if cpu_sets is not None and len(cpu_sets) < workers:
        raise ValueError(f"{len(cpu_sets)} CPU sets for {workers} workers")
    ctx = ctx or mp.get_context("spawn")
    queue = deque(items)
    pool: list[_Worker] = []

    def start() -> _Worker:
        taken = {w.slot for w in pool}
        slot = min(k for k in range(workers) if k not in taken)
        cpus = cpu_sets[slot] if cpu_sets is not None else None
        parent, child = ctx.Pipe()
        proc = ctx.Process(target=_serve, args=(child, fn, dict(env or {}), cpus), daemon=True)
        proc.start()
        child.close()
        return _Worker(proc, parent, slot=slot)

    try:
        while queue or any(w.item is not None for w in pool):
            for w in [w for w in pool if w.item is None and not w.process.is_alive()]:
                pool.remove(w)  # died between jobs: nothing to blame it on
            for w in pool:  # hand out work to idle workers, starting workers up to the limit
                if w.item is None and queue:
                    _give(w, queue, args_of)
            while queue and len(pool) < workers:
                w = start()
                pool.append(w)
                _give(w, queue, args_of)
            busy = [w for w in pool if w.item is not None]
            if not busy:  # only dead idle workers: drop them and start fresh ones
                continue
            limit = None
            running = [w.started for w in busy if w.started is not None]
            if timeout_s is not None and running:
                limit = max(0.0, min(running) + timeout_s - time.monotonic())
            ready = set(wait([w.conn for w in busy] + [w.process.sentinel for w in busy], timeout=limit))
            if timeout_s is not None:
                now = time.monotonic()
                late = [w for w in busy if w.conn not in ready and w.started is not None and now - w.started >= timeout_s]
                for w in late:
                    item, w.item = w.item, None
                    _stop(w)
                    pool.remove(w)
                    busy.remove(w)
                    queue.extend(on_result(item, "timeout", timeout_s) or ())
            for w in busy:
                if w.conn not in ready and w.process.sentinel not in ready:
                    continue
                try:
                    kind, value = w.conn.recv()
                    if kind == "started":
                        w.started = time.monotonic()
                        continue
                except (EOFError, OSError):  # the process died with the job in hand
                    kind, value = "crashed", None
                item, w.item = w.item, None
                if kind == "crashed":
                    w.process.join()
                    kind, value = "crashed", w.process.exitcode
                    w.conn.close()
                    pool.remove(w)
                queue.extend(on_result(item, kind, value) or ())
    finally:
        for w in pool:
            if w.item is not None:  # interrupted (Ctrl-C, SIGTERM) with a job in hand: it will not read the pipe
                w.process.terminate()
                continue
            try:
                w.conn.send(None)
            except (BrokenPipeError, OSError):
                pass
        for w in pool:
            w.process.join(timeout=10)
            if w.process.is_alive():  # its job's clean-up overran (workers ignore a second SIGTERM): SIGKILL
                w.process.kill()
                w.process.join()
