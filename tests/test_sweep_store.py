"""The sweep store and runner without SUMO: atomic rows, resume, failed rows, dead workers."""

from __future__ import annotations

import json
import os
import re
import signal
import sqlite3
import subprocess
import sys
import time
from contextlib import closing

import pytest

from experiments.sweep.runner import run_jobs
from experiments.sweep.store import StoreError, SweepStore, files_dir
from tests.sweep_fakes import FakeJob

# A writer that records rows 0..N-1 that are missing, each with a large result (so a kill lands mid-write).
WRITER = """
import sys
from experiments.sweep.store import SweepStore
path, n = sys.argv[1], int(sys.argv[2])
with SweepStore(path) as s:
    have = s.statuses()
    print("writing", flush=True)
    for i in range(n):
        k = f"k{i:04d}"
        if k not in have:
            s.record(k, "fake", {"i": i}, "done", result={"i": i, "blob": [i] * 20000})
"""


def test_store__record_counts_and_ignores_other_rows(tmp_path):
    with SweepStore(tmp_path / "s.sqlite") as s:
        assert s.record("a", "fake", {"x": 1}, "done", result={"v": 1}, files=["f.txt"], wall_s=0.5)
        assert s.record("b", "fake", {"x": 2}, "failed", error="ValueError: no")
        s.record("other", "fake", {}, "done", result={})
        assert s.counts(["a", "b", "c"]) == {"done": 1, "pending": 1, "failed": 1}
        row = s.get("a")
        assert (row.status, row.result, row.files, row.attempts, row.wall_s) == ("done", {"v": 1}, ["f.txt"], 1, 0.5)
        assert s.get("b").error.startswith("ValueError") and s.get("b").result is None
        assert s.get("c") is None
        with pytest.raises(ValueError, match="status"):
            s.record("d", "fake", {}, "running")


def test_store__readonly_reads_and_changes_nothing(tmp_path):
    empty = tmp_path / "empty.db"
    empty.write_bytes(b"")
    with SweepStore(empty, readonly=True) as s:  # an empty file: a database without the store's tables
        assert s.counts(["a"]) == {"done": 0, "pending": 1, "failed": 0} and s.rows() == [] and s.get("a") is None
    assert empty.read_bytes() == b""
    path = tmp_path / "s.sqlite"
    with SweepStore(path) as s:
        s.record("a", "fake", {"x": 1}, "done", result={"v": 1})
    before = path.read_bytes()
    with SweepStore(path, readonly=True) as s:
        assert s.counts(["a", "b"]) == {"done": 1, "pending": 1, "failed": 0}
        with pytest.raises(sqlite3.OperationalError, match="readonly"):
            s.record("b", "fake", {}, "done", result={})
    assert path.read_bytes() == before  # (SQLite's own -wal / -shm files may come and go)


def test_store__refuses_what_is_not_a_sweep_store_and_leaves_it_unchanged(tmp_path):
    user = tmp_path / "user.sqlite"
    with closing(sqlite3.connect(user)) as db:
        db.execute("CREATE TABLE notes (x)")
        db.commit()
    before = user.read_bytes()
    text = tmp_path / "text.sqlite"
    text.write_text("my notes\n")
    for path, message in ((user, "SQLite database of something else (tables notes)"),
                          (text, "cannot open it as an SQLite sweep store"), (tmp_path, "is a folder")):
        with pytest.raises(StoreError, match=re.escape(message)):
            SweepStore(path)
    assert user.read_bytes() == before and text.read_text() == "my notes\n"
    with SweepStore(tmp_path / "s.sqlite") as s:  # a store of its own reopens
        s.record("a", "fake", {}, "done", result={})
    with SweepStore(tmp_path / "s.sqlite") as s:
        assert s.counts(["a"])["done"] == 1


def test_store__done_row_is_final_failed_row_is_retried(tmp_path):
    with SweepStore(tmp_path / "s.sqlite") as s:
        s.record("a", "fake", {}, "done", result={"v": 1})
        assert not s.record("a", "fake", {}, "failed", error="late duplicate")  # kept as it was
        assert s.get("a").status == "done" and s.get("a").attempts == 1
        s.record("b", "fake", {}, "failed", error="E: first")
        s.record("b", "fake", {}, "done", result={"v": 2})
        b = s.get("b")
        assert (b.status, b.attempts, b.error, b.result) == ("done", 2, None, {"v": 2})
    with closing(sqlite3.connect(tmp_path / "s.sqlite")) as raw:
        assert raw.execute("SELECT COUNT(*) FROM jobs").fetchone()[0] == 2
        assert raw.execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def test_store__kill9_mid_write_leaves_whole_rows_only(tmp_path):
    path, n = tmp_path / "s.sqlite", 400
    counts = []
    for delay in (0.05, 0.15, 0.3):
        proc = subprocess.Popen([sys.executable, "-c", WRITER, str(path), str(n)], stdout=subprocess.PIPE, text=True)
        assert proc.stdout.readline().strip() == "writing"
        time.sleep(delay)
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        proc.stdout.close()
        with SweepStore(path) as s:
            assert s.integrity_ok()
            rows = s.rows()
            for r in rows:  # every row present is whole
                i = r.config["i"]
                assert r.key == f"k{i:04d}" and r.result == {"i": i, "blob": [i] * 20000}
        counts.append(len(rows))
    assert counts[0] < n, counts  # the kills landed while rows were being written
    subprocess.run([sys.executable, "-c", WRITER, str(path), str(n)], check=True, stdout=subprocess.DEVNULL)
    with closing(sqlite3.connect(path)) as raw:  # the rerun wrote only what was missing: each row once, first attempt
        assert raw.execute("SELECT COUNT(*), COUNT(DISTINCT key), MAX(attempts) FROM jobs").fetchone() == (n, n, 1)


def test_runner__failed_job_kept_others_done_rerun_retries(tmp_path):
    store = tmp_path / "s.sqlite"
    flag = tmp_path / "fail.flag"
    flag.write_text("")
    jobs = [FakeJob("a"), FakeJob("bb", "raise", str(flag)), FakeJob("ccc", "files"), FakeJob("a")]
    rep = run_jobs(jobs, store, workers=2, label="fake")
    assert (rep.total, rep.done, rep.failed, rep.pending, rep.ran) == (3, 2, 1, 0, 3)  # "a" twice: one job
    with SweepStore(store) as s:
        bad = s.get(jobs[1].key())
        assert bad.status == "failed" and "ValueError: bb was told to fail" in bad.error
        files = s.get(jobs[2].key()).files
    assert files == ["out.txt"] and (files_dir(store) / jobs[2].key() / "out.txt").read_text() == "ccc"
    assert not [p for p in files_dir(store).iterdir() if p.name.startswith(".tmp")]
    flag.unlink()
    with SweepStore(store) as s:
        stamp = s.get(jobs[0].key()).finished_at
    rep = run_jobs(jobs, store, workers=2, label="fake")
    assert (rep.done, rep.failed, rep.ran) == (3, 0, 1)  # only the failed job ran again
    with SweepStore(store) as s:
        assert s.get(jobs[1].key()).attempts == 2 and s.get(jobs[0].key()).finished_at == stamp


def test_runner__sigkilled_worker_is_survived(tmp_path):
    store = tmp_path / "s.sqlite"
    jobs = [FakeJob("ok1"), FakeJob("once", "kill_once", str(tmp_path / "killed")), FakeJob("ok2"),
            FakeJob("always", "kill")]  # fmt: skip
    rep = run_jobs(jobs, store, workers=2, label="fake", max_crashes=1)
    assert (rep.done, rep.failed, rep.pending) == (3, 1, 0)
    with SweepStore(store) as s:
        assert s.get(jobs[1].key()).status == "done"  # retried in a fresh pool
        dead = s.get(jobs[3].key())
        assert dead.status == "failed" and dead.error.startswith("WorkerDied")
        assert json.loads(json.dumps(dead.config)) == {"name": "always", "behaviour": "kill"}
        assert s.integrity_ok()


def test_pool__a_terminated_worker_removes_its_jobs_temporary_folders(tmp_path):
    """The pool stops workers with SIGTERM (a timeout, or the command's own SIGTERM / Ctrl-C): the job unwinds."""
    import multiprocessing as mp

    from experiments.sweep.pool import _serve
    from tests.sweep_fakes import temp_folder_then_sleep

    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe()
    worker = ctx.Process(target=_serve, args=(child, temp_folder_then_sleep, {}))
    worker.start()
    parent.send((str(tmp_path), 60.0))
    assert parent.recv() == ("started", None)
    deadline = time.monotonic() + 60
    while not any(tmp_path.iterdir()):
        assert time.monotonic() < deadline, "the job never made its folder"
        time.sleep(0.05)
    worker.terminate()
    worker.join(timeout=30)
    assert worker.exitcode == 128 + signal.SIGTERM  # unwound by SystemExit, not killed by the signal
    assert list(tmp_path.iterdir()) == []


def test_pool__a_jax_error_keeps_its_message_not_jaxs_note():
    import jax
    import jax.numpy as jnp

    from experiments.sweep.pool import _error_line

    try:
        jax.jit(lambda x: x.no_such_attribute)(jnp.ones(2))
    except AttributeError as exc:
        line = _error_line(exc)
    assert line.startswith("AttributeError:") and "no_such_attribute" in line and "JAX" not in line


def test_cpu_slots__disjoint_contiguous_shares_or_none():
    from experiments.sweep.pool import cpu_slots

    assert cpu_slots(2, [0, 1]) == [frozenset({0}), frozenset({1})]
    assert cpu_slots(2, [4, 5, 6, 7, 8]) == [frozenset({4, 5, 6}), frozenset({7, 8})]
    assert cpu_slots(3, range(16)) == [frozenset(range(0, 6)), frozenset(range(6, 11)), frozenset(range(11, 16))]
    assert cpu_slots(1, [0, 1]) is None  # one worker keeps every CPU
    assert cpu_slots(3, [0, 1]) is None  # more workers than CPUs: nothing to separate


@pytest.mark.skipif(len(getattr(os, "sched_getaffinity", lambda _: ())(0)) < 2, reason="needs 2 CPUs and affinity control")
def test_runner__each_worker_runs_on_its_own_cpus_and_a_replacement_takes_the_freed_ones(tmp_path):
    from experiments.sweep.pool import cpu_slots

    slots = [sorted(c) for c in cpu_slots(2)]
    jobs = [FakeJob("once", "kill_once", str(tmp_path / "killed"))] + [FakeJob(f"c{i}", "cpus", "0.3") for i in range(4)]
    rep = run_jobs(jobs, tmp_path / "pinned.sqlite", workers=2, label="fake", max_crashes=1)
    assert (rep.done, rep.failed) == (5, 0)
    with SweepStore(tmp_path / "pinned.sqlite") as s:
        seen = [s.get(j.key()).result["cpus"] for j in jobs[1:]]
    assert all(c in slots for c in seen) and {tuple(c) for c in seen} == {tuple(c) for c in slots}
    rep = run_jobs(jobs[1:], tmp_path / "free.sqlite", workers=2, label="fake", pin_cpus=False)
    with SweepStore(tmp_path / "free.sqlite") as s:
        assert all(s.get(j.key()).result["cpus"] == sorted(os.sched_getaffinity(0)) for j in jobs[1:])
