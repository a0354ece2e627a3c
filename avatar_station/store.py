"""The avatar's job store: one SQLite file in WAL mode, the truth about every job at the remote site.

Every state change and learning update is written here *before* it is published on the downlink, so an
avatar killed at any moment restarts with everything it ever announced. Three kinds of rows:

- ``jobs``: one per job id, in arrival order; the request exactly as it crossed the link (bytes), the
  current state, a per-job sequence number (bumped on every change, it orders the downlink's snapshots),
  the job's ``summary`` (updates, costs, fingers, timings, attempts, error, result…), a
  :class:`common.records.JobSummary` kept as JSON (only the fields written, and any this build does not
  know, so another build's fields survive).
- ``events``: the job's history, one row per change, with the sequence number it produced.
- ``checkpoints``: the learning loop's serialised state after its last completed update, so a restarted
  avatar resumes instead of starting over.
- ``artifacts``: larger per-job data the summary should not carry (learned policies, the deployed
  trajectory), by name.

Rejected messages that carry no usable job id are kept in ``rejections`` so bad input is never silent.

The store is shared by the daemon's threads (Zenoh intake, the pipeline worker, the HTTP server): one
connection guarded by a lock, each public call one transaction.

The file carries its schema version (:data:`SCHEMA_VERSION`, ``common.sqlite``): a store of an older
version (or one made before versions were recorded) is migrated when it is opened; one of a newer version
is refused with ``common.sqlite.StoreVersionError`` naming the file and both versions.
"""

from __future__ import annotations

import json
import sqlite3
import threading
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pydantic import BaseModel, ValidationError

from common.records import JobSummary
from common.sqlite import Migration, create_tables, open_store
from common.vocabulary import ACTIVE_STATES, FINAL_STATES, JobState

_SCHEMA_1 = """
CREATE TABLE IF NOT EXISTS jobs (
    job_id      TEXT PRIMARY KEY,
    arrival     INTEGER NOT NULL,
    state       TEXT NOT NULL,
    seq         INTEGER NOT NULL,
    received_at REAL NOT NULL,
    updated_at  REAL NOT NULL,
    request     BLOB,
    summary     TEXT NOT NULL,
    result_acked INTEGER NOT NULL DEFAULT 0
);
CREATE INDEX IF NOT EXISTS jobs_arrival ON jobs(arrival);
CREATE TABLE IF NOT EXISTS events (
    id      INTEGER PRIMARY KEY AUTOINCREMENT,
    job_id  TEXT NOT NULL,
    seq     INTEGER NOT NULL,
    t       REAL NOT NULL,
    state   TEXT NOT NULL,
    kind    TEXT NOT NULL,
    data    TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS events_job ON events(job_id, id);
CREATE TABLE IF NOT EXISTS checkpoints (
    job_id  TEXT PRIMARY KEY,
    t       REAL NOT NULL,
    data    TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS artifacts (
    job_id  TEXT NOT NULL,
    name    TEXT NOT NULL,
    t       REAL NOT NULL,
    data    TEXT NOT NULL,
    PRIMARY KEY (job_id, name)
);
CREATE TABLE IF NOT EXISTS rejections (
    id      INTEGER PRIMARY KEY AUTOINCREMENT,
    t       REAL NOT NULL,
    job_id  TEXT,
    reason  TEXT NOT NULL,
    detail  TEXT NOT NULL,
    size    INTEGER NOT NULL
);
"""


MIGRATIONS: tuple[Migration, ...] = (create_tables(_SCHEMA_1),)
"""Migration ``i`` takes a store from schema version ``i`` to ``i + 1`` (``common.sqlite``); 0 is the first
version's tables, which stores made before versions were recorded already have."""
SCHEMA_VERSION = len(MIGRATIONS)


class StoreError(RuntimeError):
    """A store operation that cannot be done (unknown job, a state that does not exist)."""


@dataclass(frozen=True)
class JobRecord:
    """One job as stored: what the HTTP API and the downlink snapshots are made from."""

    job_id: str
    arrival: int
    state: JobState
    seq: int
    received_at: float
    updated_at: float
    summary: JobSummary = field(default_factory=JobSummary)
    result_acked: bool = False

    @property
    def terminal(self) -> bool:
        return self.state.final


@dataclass(frozen=True)
class Event:
    job_id: str
    seq: int
    t: float
    state: JobState
    kind: str
    data: dict[str, Any]


class JobStore:
    """SQLite-backed job store (WAL). Use as a context manager or call :meth:`close`."""

    def __init__(self, path: str | Path, *, clock: Any = time.time) -> None:
        self.path = Path(path)
        self._clock = clock
        self._lock = threading.RLock()
        self._db = open_store(self.path, MIGRATIONS, what="avatar job store")  # StoreVersionError
        self._closed = False

    # ------------------------------------------------------------------ lifecycle
    def close(self) -> None:
        with self._lock:
            if not self._closed:
                self._db.close()
                self._closed = True

    def __enter__(self) -> JobStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
        with self._lock:
            if self._closed:
                raise StoreError("the job store is closed")
            self._db.execute("BEGIN IMMEDIATE")
            try:
                yield self._db
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
            self._db.execute("COMMIT")

    # ------------------------------------------------------------------ jobs
    def add_job(
        self,
        job_id: str,
        request: bytes | None,
        summary: JobSummary | Mapping[str, Any],
        *,
        state: JobState | str = JobState.RECEIVED,
    ) -> tuple[JobRecord, bool]:
        """Insert a new job; if the id is known, return the stored one. ``(record, created)``.
        ``summary``: a :class:`JobSummary` or its fields."""
        state = _check_state(state)
        first = summary if isinstance(summary, JobSummary) else _summary_patch(summary)
        data = json.dumps(first.stored(), allow_nan=False)
        now = float(self._clock())
        with self._tx() as db:
            row = db.execute("SELECT * FROM jobs WHERE job_id = ?", (job_id,)).fetchone()
            if row is not None:
                return _record(row), False
            arrival = db.execute("SELECT COALESCE(MAX(arrival), 0) + 1 FROM jobs").fetchone()[0]
            db.execute(
                "INSERT INTO jobs (job_id, arrival, state, seq, received_at, updated_at, request, summary)"
                " VALUES (?, ?, ?, 1, ?, ?, ?, ?)",
                (job_id, arrival, state, now, now, request, data),
            )
            db.execute(
                "INSERT INTO events (job_id, seq, t, state, kind, data) VALUES (?, 1, ?, ?, 'state', ?)",
                (job_id, now, state, json.dumps({"state": state})),
            )
            return _record(db.execute("SELECT * FROM jobs WHERE job_id = ?", (job_id,)).fetchone()), True

    def update(
        self,
        job_id: str,
        *,
        state: JobState | str | None = None,
        kind: str = "state",
        event: BaseModel | Mapping[str, Any] | None = None,
        checkpoint: Mapping[str, Any] | None = None,
        **summary: Any,
    ) -> JobRecord:
        """Change a job: set ``summary`` fields (:class:`JobSummary`'s; ``StoreError`` for a name it does
        not have or a value that does not fit), optionally move it to ``state``, bump its sequence number,
        append one event (``kind``, ``event`` or the changed fields) and, if given, replace its checkpoint.
        One transaction: a crash leaves either all of it or none."""
        if state is not None:
            state = _check_state(state)
        changes = _summary_patch(summary).stored()
        if isinstance(event, BaseModel):
            event = event.model_dump(mode="json")
        now = float(self._clock())
        with self._tx() as db:
            row = db.execute("SELECT * FROM jobs WHERE job_id = ?", (job_id,)).fetchone()
            if row is None:
                raise StoreError(f"unknown job {job_id!r}")
            current = _record(row)
            merged = {**json.loads(row[7]), **changes}  # as stored: fields this build cannot read stay
            new_state = current.state if state is None else state
            seq = current.seq + 1
            db.execute(
                "UPDATE jobs SET state = ?, seq = ?, updated_at = ?, summary = ? WHERE job_id = ?",
                (new_state, seq, now, json.dumps(merged, allow_nan=False), job_id),
            )
            payload = dict(event) if event is not None else dict(changes)
            if state is not None:
                payload.setdefault("state", state)
            db.execute(
                "INSERT INTO events (job_id, seq, t, state, kind, data) VALUES (?, ?, ?, ?, ?, ?)",
                (job_id, seq, now, new_state, kind, json.dumps(payload, allow_nan=False)),
            )
            if checkpoint is not None:
                db.execute(
                    "INSERT INTO checkpoints (job_id, t, data) VALUES (?, ?, ?)"
                    " ON CONFLICT(job_id) DO UPDATE SET t = excluded.t, data = excluded.data",
                    (job_id, now, json.dumps(dict(checkpoint), allow_nan=False)),
                )
            return _record(db.execute("SELECT * FROM jobs WHERE job_id = ?", (job_id,)).fetchone())

    def get(self, job_id: str) -> JobRecord | None:
        with self._lock:
            row = self._db.execute("SELECT * FROM jobs WHERE job_id = ?", (job_id,)).fetchone()
        return None if row is None else _record(row)

    def request(self, job_id: str) -> bytes | None:
        """The job's request exactly as it arrived."""
        with self._lock:
            row = self._db.execute("SELECT request FROM jobs WHERE job_id = ?", (job_id,)).fetchone()
        return None if row is None else row[0]

    def jobs(self, *, state: JobState | str | None = None, limit: int = 1000) -> list[JobRecord]:
        """Jobs in arrival order (optionally in one state)."""
        with self._lock:
            if state is None:
                rows = self._db.execute("SELECT * FROM jobs ORDER BY arrival LIMIT ?", (limit,)).fetchall()
            else:
                rows = self._db.execute(
                    "SELECT * FROM jobs WHERE state = ? ORDER BY arrival LIMIT ?", (state, limit)
                ).fetchall()
        return [_record(r) for r in rows]

    def unfinished(self) -> list[JobRecord]:
        """Jobs not yet in a terminal state, in arrival order: the queue (and the one running)."""
        marks = ",".join("?" * len(ACTIVE_STATES))
        with self._lock:
            rows = self._db.execute(
                f"SELECT * FROM jobs WHERE state IN ({marks}) ORDER BY arrival", tuple(sorted(ACTIVE_STATES))
            ).fetchall()
        return [_record(r) for r in rows]

    def unacknowledged_results(self) -> list[JobRecord]:
        """Finished jobs whose result the input station has not acknowledged (to be re-sent)."""
        marks = ",".join("?" * len(FINAL_STATES))
        with self._lock:
            rows = self._db.execute(
                f"SELECT * FROM jobs WHERE state IN ({marks}) AND result_acked = 0 ORDER BY arrival",
                tuple(sorted(FINAL_STATES)),
            ).fetchall()
        return [_record(r) for r in rows]

    def acknowledge_result(self, job_id: str) -> bool:
        """Mark a job's result as received by the input station; False if the job is unknown."""
        with self._tx() as db:
            cur = db.execute("UPDATE jobs SET result_acked = 1 WHERE job_id = ?", (job_id,))
            return cur.rowcount == 1

    def events(self, job_id: str) -> list[Event]:
        with self._lock:
            rows = self._db.execute(
                "SELECT job_id, seq, t, state, kind, data FROM events WHERE job_id = ? ORDER BY id",
                (job_id,),
            ).fetchall()
        return [Event(r[0], r[1], r[2], JobState(r[3]), r[4], json.loads(r[5])) for r in rows]

    def counts(self) -> dict[str, int]:
        """Number of jobs per state (every state present, zeros included)."""
        with self._lock:
            rows = self._db.execute("SELECT state, COUNT(*) FROM jobs GROUP BY state").fetchall()
        out: dict[str, int] = dict.fromkeys((s.value for s in sorted(JobState)), 0)
        out.update({state: n for state, n in rows})
        return out

    # ------------------------------------------------------------------ checkpoints
    def save_checkpoint(self, job_id: str, data: Mapping[str, Any]) -> None:
        now = float(self._clock())
        with self._tx() as db:
            db.execute(
                "INSERT INTO checkpoints (job_id, t, data) VALUES (?, ?, ?)"
                " ON CONFLICT(job_id) DO UPDATE SET t = excluded.t, data = excluded.data",
                (job_id, now, json.dumps(dict(data), allow_nan=False)),
            )

    def load_checkpoint(self, job_id: str) -> dict[str, Any] | None:
        with self._lock:
            row = self._db.execute("SELECT data FROM checkpoints WHERE job_id = ?", (job_id,)).fetchone()
        return None if row is None else json.loads(row[0])

    def clear_checkpoint(self, job_id: str) -> None:
        with self._tx() as db:
            db.execute("DELETE FROM checkpoints WHERE job_id = ?", (job_id,))

    # ------------------------------------------------------------------ artifacts
    def put_artifact(self, job_id: str, name: str, data: Mapping[str, Any]) -> None:
        now = float(self._clock())
        with self._tx() as db:
            db.execute(
                "INSERT INTO artifacts (job_id, name, t, data) VALUES (?, ?, ?, ?)"
                " ON CONFLICT(job_id, name) DO UPDATE SET t = excluded.t, data = excluded.data",
                (job_id, name, now, json.dumps(dict(data), allow_nan=False)),
            )

    def artifact(self, job_id: str, name: str) -> dict[str, Any] | None:
        with self._lock:
            row = self._db.execute(
                "SELECT data FROM artifacts WHERE job_id = ? AND name = ?", (job_id, name)
            ).fetchone()
        return None if row is None else json.loads(row[0])

    # ------------------------------------------------------------------ rejections
    def record_rejection(self, job_id: str | None, reason: str, detail: str, size: int) -> None:
        now = float(self._clock())
        with self._tx() as db:
            db.execute(
                "INSERT INTO rejections (t, job_id, reason, detail, size) VALUES (?, ?, ?, ?, ?)",
                (now, job_id, reason, detail, size),
            )

    def rejections(self, limit: int = 100) -> list[dict[str, Any]]:
        with self._lock:
            rows = self._db.execute(
                "SELECT t, job_id, reason, detail, size FROM rejections ORDER BY id DESC LIMIT ?", (limit,)
            ).fetchall()
        return [{"t": r[0], "job_id": r[1], "reason": r[2], "detail": r[3], "size": r[4]} for r in rows]


def _check_state(state: JobState | str) -> JobState:
    try:
        return JobState(state)
    except ValueError:
        known = ", ".join(sorted(JobState))
        raise StoreError(f"unknown job state {state!r} (known: {known})") from None


def _summary_patch(fields: Mapping[str, Any]) -> JobSummary:
    """``fields`` as a :class:`JobSummary` holding just them, or ``StoreError``: a name the summary does not
    have (a misspelt field would otherwise be stored as an unknown one) or a value that does not fit."""
    unknown = sorted(set(fields) - set(JobSummary.model_fields))
    if unknown:
        raise StoreError(f"not job summary fields: {', '.join(unknown)}")
    try:
        return JobSummary.model_validate(dict(fields))
    except ValidationError as exc:
        raise StoreError(f"bad job summary fields: {exc}") from exc


def _record(row: tuple[Any, ...]) -> JobRecord:
    job_id, arrival, state, seq, received_at, updated_at, _request, summary, acked = row
    return JobRecord(
        job_id=job_id,
        arrival=arrival,
        state=JobState(state),
        seq=seq,
        received_at=received_at,
        updated_at=updated_at,
        summary=JobSummary.from_stored(json.loads(summary), what=f"job {job_id}"),
        result_acked=bool(acked),
    )
