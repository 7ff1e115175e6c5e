"""The sweep results store: one SQLite file, one row per finished job.

Why SQLite: the whole sweep is one file to copy or inspect (``sqlite3``
CLI, pandas); every finished job is written in one transaction, so a
``kill -9`` at any moment leaves either the whole row or none (never a
partial one); the job key is the primary key, so there is never a duplicate;
with WAL journaling, worker processes write concurrently with the parent
and with ``mtjax sweep status`` reading; and it is in the standard library
(no extra dependency, no server).

Rows have status ``done`` or ``failed``; a job without a row is pending. A
``done`` row is final (a late or concurrent second run of the same job does
not replace it); a ``failed`` row is replaced when the job is retried.
"""

from __future__ import annotations

import json
import os
import socket
import sqlite3
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

from experiments.common import CliError

__all__ = ["SweepStore", "StoreError", "Row", "SCHEMA", "STATUSES", "files_dir"]

STATUSES = ("done", "failed")
SCHEMA_VERSION = "1"
SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    key         TEXT PRIMARY KEY,            -- experiments.sweep.jobs.job_key: hash of kind + config
    kind        TEXT NOT NULL,               -- route_selection | forecast_data
    config      TEXT NOT NULL,               -- the job config, JSON
    status      TEXT NOT NULL CHECK (status IN ('done', 'failed')),
    result      TEXT,                        -- the job's result dict, JSON (done)
    error       TEXT,                        -- 'Type: message' and the traceback's tail (failed)
    files       TEXT NOT NULL DEFAULT '[]',  -- artefact names in <store>.files/<key>/, JSON list
    attempts    INTEGER NOT NULL DEFAULT 1,  -- runs that reached a row (a retry of a failed job adds one)
    wall_s      REAL,                        -- seconds the job took in its worker
    host        TEXT,
    pid         INTEGER,
    finished_at REAL NOT NULL                -- unix time of the commit
);
CREATE TABLE IF NOT EXISTS meta (name TEXT PRIMARY KEY, value TEXT NOT NULL);
"""

_UPSERT = """
INSERT INTO jobs (key, kind, config, status, result, error, files, attempts, wall_s, host, pid, finished_at)
VALUES (?, ?, ?, ?, ?, ?, ?, 1, ?, ?, ?, ?)
ON CONFLICT(key) DO UPDATE SET
    status = excluded.status, result = excluded.result, error = excluded.error, files = excluded.files,
    attempts = jobs.attempts + 1, wall_s = excluded.wall_s, host = excluded.host, pid = excluded.pid,
    finished_at = excluded.finished_at, config = excluded.config, kind = excluded.kind
WHERE jobs.status != 'done'
"""


def files_dir(store_path: str | Path) -> Path:
    """Folder of the jobs' artefacts beside the store: ``<store>.files/``."""
    p = Path(store_path)
    return p.with_name(p.name + ".files")


@dataclass(frozen=True)
class Row:
    """One stored job."""

    key: str
    kind: str
    config: dict
    status: str
    result: dict | None
    error: str | None
    files: list[str]
    attempts: int
    wall_s: float | None
    finished_at: float


class StoreError(CliError):
    """The store path is a folder, not SQLite, or a database that is not a sweep store."""


class SweepStore:
    """A connection to the store (one per process: connections never cross ``spawn``).

    Args:
      path: the SQLite file; created with its schema if missing.
      timeout_s: how long a writer waits for another's transaction.
      readonly: only read (``sweep status``): the file must exist, nothing is created or
        changed in it, and a database without the store's tables reads as holding no job.
    """

    def __init__(self, path: str | Path, *, timeout_s: float = 60.0, readonly: bool = False) -> None:
        self.path = Path(path)
        self.readonly = readonly
        if self.path.is_dir():
            raise StoreError(f"store {self.path} is a folder, not a file; give the path of a .sqlite file")
        try:
            if readonly:
                self._db = sqlite3.connect(f"{self.path.resolve().as_uri()}?mode=ro", uri=True, timeout=timeout_s,
                                           isolation_level=None)  # fmt: skip
            else:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                self._db = sqlite3.connect(self.path, timeout=timeout_s, isolation_level=None)
            tables = {r[0] for r in self._db.execute("SELECT name FROM sqlite_master WHERE type='table'")}
        except (OSError, sqlite3.Error) as exc:
            raise StoreError(f"store {self.path}: cannot open it as an SQLite sweep store ({exc})") from None
        if tables and not {"jobs", "meta"} <= tables:  # never add tables to a database of the user's
            self._db.close()
            raise StoreError(f"store {self.path} is an SQLite database of something else (tables "
                             f"{', '.join(sorted(tables)[:3])}); give another store")
        if readonly and tables:
            return
        if readonly:  # a database without the store's tables holds no job: read an empty store in memory
            self._db.close()
            self._db = sqlite3.connect(":memory:", isolation_level=None)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")  # a commit is on disk when record() returns
        with self._transaction():
            for statement in SCHEMA.split(";"):  # executescript would commit outside the transaction
                if statement.strip():
                    self._db.execute(statement)
            self._db.execute("INSERT OR IGNORE INTO meta VALUES ('schema_version', ?)", (SCHEMA_VERSION,))
        if readonly:
            self._db.execute("PRAGMA query_only=ON")

    def _transaction(self):
        db = self._db

        class _Tx:
            def __enter__(self):
                db.execute("BEGIN IMMEDIATE")

            def __exit__(self, exc_type, *_):
                db.execute("COMMIT" if exc_type is None else "ROLLBACK")

        return _Tx()

    def close(self) -> None:
        self._db.close()

    def __enter__(self) -> "SweepStore":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # writing ---------------------------------------------------------------
    def record(
        self, key: str, kind: str, config: dict, status: str, *, result: dict | None = None,
        error: str | None = None, files: Iterable[str] = (), wall_s: float | None = None,
    ) -> bool:  # fmt: skip
        """Writes one finished job in one transaction.

        Returns:
          False when the job already has a ``done`` row (kept as it is), else True.
        """
        if status not in STATUSES:
            raise ValueError(f"status must be one of {STATUSES}, got {status!r}")
        payload = (
            key, kind, json.dumps(config, sort_keys=True), status,
            None if result is None else json.dumps(result, sort_keys=True, default=str), error,
            json.dumps(list(files)), wall_s, socket.gethostname(), os.getpid(), time.time(),
        )  # fmt: skip
        with self._transaction():
            cur = self._db.execute(_UPSERT, payload)
        return cur.rowcount == 1

    # reading ---------------------------------------------------------------
    def statuses(self) -> dict[str, str]:
        """Key -> status of every stored job."""
        return dict(self._db.execute("SELECT key, status FROM jobs").fetchall())

    def attempts(self) -> dict[str, int]:
        return dict(self._db.execute("SELECT key, attempts FROM jobs").fetchall())

    def counts(self, keys: Iterable[str]) -> dict[str, int]:
        """``{"done", "pending", "failed"}`` over the given job keys (rows of other jobs are ignored)."""
        st = self.statuses()
        out = {"done": 0, "pending": 0, "failed": 0}
        for k in keys:
            out[st.get(k, "pending")] += 1
        return out

    def get(self, key: str) -> Row | None:
        r = self._db.execute(
            "SELECT key, kind, config, status, result, error, files, attempts, wall_s, finished_at FROM jobs WHERE key = ?",
            (key,),
        ).fetchone()
        return None if r is None else _row(r)

    def rows(self) -> list[Row]:
        cur = self._db.execute(
            "SELECT key, kind, config, status, result, error, files, attempts, wall_s, finished_at FROM jobs ORDER BY finished_at"
        )
        return [_row(r) for r in cur.fetchall()]

    def integrity_ok(self) -> bool:
        return self._db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"


def _row(r: tuple) -> Row:
    key, kind, config, status, result, error, files, attempts, wall_s, finished_at = r
    return Row(key, kind, json.loads(config), status, None if result is None else json.loads(result), error,
               json.loads(files), attempts, wall_s, finished_at)  # fmt: skip
