"""The job table (SQLite, WAL): the one record of every job's state, shared by the service and its workers.

States: queued -> running -> succeeded | failed; queued or running -> cancelled; running -> interrupted
(the service stopped while it ran). A worker's last word only counts while the job is still running, so a
cancelled or interrupted job stays so.
"""

from __future__ import annotations

import json
import math
import sqlite3
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

SCHEMA = """
CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY, kind TEXT NOT NULL, state TEXT NOT NULL, params TEXT NOT NULL,
    progress REAL NOT NULL DEFAULT 0, message TEXT, result TEXT, error TEXT,
    created REAL NOT NULL, started REAL, finished REAL, pid INTEGER
);
CREATE INDEX IF NOT EXISTS jobs_state ON jobs (state, created);
"""
JOBS_DB = "jobs.sqlite"  # in the data directory
FINAL = ("succeeded", "failed", "cancelled", "interrupted")
FIELDS = ("id", "kind", "state", "params", "progress", "message", "result", "error", "created", "started",
          "finished", "pid")


class JobStore:
    def __init__(self, path: Path):
        self.path = path
        path.parent.mkdir(parents=True, exist_ok=True)
        with self._connect() as connection:
            connection.executescript(SCHEMA)

    @contextmanager
    def _connect(self) -> Iterator[sqlite3.Connection]:
        connection = sqlite3.connect(self.path, timeout=30.0, isolation_level=None)
        try:
            connection.execute("PRAGMA journal_mode = WAL")
            connection.execute("PRAGMA synchronous = FULL")
            yield connection
        finally:
            connection.close()

    def _update(self, sql: str, params: tuple) -> int:
        with self._connect() as connection:
            return connection.execute(sql, params).rowcount

    def create(self, kind: str, params: dict) -> dict:
        job_id = uuid.uuid4().hex[:16]
        self._update("INSERT INTO jobs (id, kind, state, params, created) VALUES (?, ?, 'queued', ?, ?)",
                     (job_id, kind, json.dumps(params), time.time()))
        return self.get(job_id)

    def get(self, job_id: str) -> dict | None:
        with self._connect() as connection:
            row = connection.execute(f"SELECT {', '.join(FIELDS)} FROM jobs WHERE id = ?", (job_id,)).fetchone()
        return None if row is None else _record(row)

    def list(self, state: str | None = None, limit: int = 1000) -> list[dict]:
        where, params = ("WHERE state = ?", (state,)) if state else ("", ())
        with self._connect() as connection:
            rows = connection.execute(
                f"SELECT {', '.join(FIELDS)} FROM jobs {where} ORDER BY created DESC LIMIT ?", (*params, limit))
            return [_record(row) for row in rows]

    def queued(self) -> list[dict]:
        return sorted(self.list("queued"), key=lambda job: job["created"])

    def count(self, state: str) -> int:
        with self._connect() as connection:
            return connection.execute("SELECT COUNT(*) FROM jobs WHERE state = ?", (state,)).fetchone()[0]

    def start(self, job_id: str, pid: int) -> bool:
        return self._update("UPDATE jobs SET state = 'running', started = ?, pid = ? WHERE id = ? AND state = 'queued'",
                            (time.time(), pid, job_id)) == 1

    def progress(self, job_id: str, fraction: float, message: str | None = None) -> None:
        self._update("UPDATE jobs SET progress = ?, message = ? WHERE id = ? AND state = 'running'",
                     (min(max(float(fraction), 0.0), 1.0), message, job_id))

    def finish(self, job_id: str, state: str, result: dict | None = None, error: str | None = None,
               message: str | None = None) -> bool:
        """Move a queued or running job to a final state; False when it is final already."""
        assert state in FINAL, state
        progress = ", progress = 1" if state == "succeeded" else ""
        return self._update(
            f"UPDATE jobs SET state = ?, result = ?, error = ?, message = COALESCE(?, message), finished = ?"
            f"{progress} WHERE id = ? AND state IN ('queued', 'running')",
            (state, None if result is None else json.dumps(jsonable(result)), error, message, time.time(), job_id)) == 1

    def interrupt_running(self) -> list[dict]:
        """After a restart: every job still marked running was cut off."""
        running = self.list("running")
        for job in running:
            self.finish(job["id"], "interrupted", error="the service stopped while this job ran; submit it again "
                                                        "(a build continues where it stopped)")
        return running


def jsonable(value):
    """`value` with NaN and infinities as None: JSON has no such numbers and responses must be valid JSON."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {key: jsonable(item) for key, item in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(item) for item in value]
    return value


def _record(row: tuple) -> dict:
    record = dict(zip(FIELDS, row, strict=True))
    record["params"] = json.loads(record["params"])
    record["result"] = None if record["result"] is None else json.loads(record["result"])
    return record
