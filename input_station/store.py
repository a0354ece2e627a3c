"""The input station's job book (SQLite, WAL): every JobRequest is stored before it is first sent, and the
delayed view of each job is kept as it arrives from the downlink.

- ``jobs``: the request bytes (re-sent until the avatar acknowledges custody), when it was sent, acked,
  how often it was sent; the freshest status snapshot (highest ``seq``) and the final result.
- ``views``: every status snapshot that advanced the view, with the local time it arrived: the operator's
  delayed timeline of the job.

The file carries its schema version (:data:`SCHEMA_VERSION`, ``common.sqlite``): an older book (or one
made before versions were recorded) is migrated when it is opened; one of a newer version is refused with
``common.sqlite.StoreVersionError`` naming the file and both versions.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.sqlite import Migration, create_tables, open_store
from common.vocabulary import CustodyState

_SCHEMA_1 = """
CREATE TABLE IF NOT EXISTS jobs (
    job_id     TEXT PRIMARY KEY,
    n          INTEGER NOT NULL,
    created_at REAL NOT NULL,
    request    BLOB NOT NULL,
    meta       TEXT NOT NULL,
    sent_at    REAL,
    sends      INTEGER NOT NULL DEFAULT 0,
    acked_at   REAL,
    status_seq INTEGER NOT NULL DEFAULT 0,
    status     TEXT,
    status_at  REAL,
    result     TEXT,
    result_at  REAL
);
CREATE TABLE IF NOT EXISTS views (
    id         INTEGER PRIMARY KEY AUTOINCREMENT,
    job_id     TEXT NOT NULL,
    seq        INTEGER NOT NULL,
    state      TEXT NOT NULL,
    received_at REAL NOT NULL,
    sent_at    REAL NOT NULL
);
CREATE INDEX IF NOT EXISTS views_job ON views(job_id, id);
"""


MIGRATIONS: tuple[Migration, ...] = (create_tables(_SCHEMA_1),)
"""Migration ``i`` takes the job book from schema version ``i`` to ``i + 1`` (``common.sqlite``); 0 is the
first version's tables, which books made before versions were recorded already have."""
SCHEMA_VERSION = len(MIGRATIONS)


@dataclass(frozen=True)
class InputJob:
    job_id: str
    n: int
    created_at: float
    meta: dict[str, Any]
    sent_at: float | None
    sends: int
    acked_at: float | None
    status_seq: int
    status: dict[str, Any] | None
    status_at: float | None
    result: dict[str, Any] | None
    result_at: float | None

    @property
    def state(self) -> str:
        """The avatar's state as last heard (``common.vocabulary.JobState``), or before any status arrived
        whether the avatar has taken custody (``CustodyState``)."""
        if self.result is not None:
            return str(self.result["state"])
        if self.status is not None:
            return str(self.status["state"])
        return CustodyState.SENT if self.acked_at is None else CustodyState.ACKNOWLEDGED


class InputStore:
    def __init__(self, path: str | Path, *, clock: Callable[[], float] = time.time) -> None:
        self.path = Path(path)
        self._clock = clock
        self._lock = threading.RLock()
        self._db = open_store(self.path, MIGRATIONS, what="input job book")  # StoreVersionError

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def _one(self, sql: str, args: tuple[Any, ...]) -> tuple[Any, ...] | None:
        with self._lock:
            return self._db.execute(sql, args).fetchone()

    def add(self, job_id: str, request: bytes, meta: dict[str, Any], created_at: float) -> InputJob:
        with self._lock:
            n = self._db.execute("SELECT COALESCE(MAX(n), 0) + 1 FROM jobs").fetchone()[0]
            self._db.execute(
                "INSERT INTO jobs (job_id, n, created_at, request, meta) VALUES (?, ?, ?, ?, ?)",
                (job_id, n, created_at, request, json.dumps(meta, allow_nan=False)),
            )
        job = self.get(job_id)
        assert job is not None
        return job

    def mark_sent(self, job_id: str) -> None:
        now = self._clock()
        with self._lock:
            self._db.execute(
                "UPDATE jobs SET sent_at = COALESCE(sent_at, ?), sends = sends + 1 WHERE job_id = ?",
                (now, job_id),
            )

    def mark_acked(self, job_id: str) -> bool:
        """Record the avatar's custody; True the first time."""
        with self._lock:
            cur = self._db.execute(
                "UPDATE jobs SET acked_at = ? WHERE job_id = ? AND acked_at IS NULL", (self._clock(), job_id)
            )
            return cur.rowcount == 1

    def offer_status(self, job_id: str, seq: int, status: dict[str, Any]) -> bool:
        """Keep ``status`` if it is newer than the held one; True if the view advanced."""
        now = self._clock()
        with self._lock:
            cur = self._db.execute(
                "UPDATE jobs SET status_seq = ?, status = ?, status_at = ?"
                " WHERE job_id = ? AND status_seq < ?",
                (seq, json.dumps(status, allow_nan=False), now, job_id, seq),
            )
            if cur.rowcount != 1:
                return False
            self._db.execute(
                "INSERT INTO views (job_id, seq, state, received_at, sent_at) VALUES (?, ?, ?, ?, ?)",
                (job_id, seq, status["state"], now, float(status.get("sent_at", now))),
            )
            return True

    def set_result(self, job_id: str, result: dict[str, Any]) -> bool:
        """Store the final result; True the first time (later copies are duplicates)."""
        with self._lock:
            cur = self._db.execute(
                "UPDATE jobs SET result = ?, result_at = ? WHERE job_id = ? AND result IS NULL",
                (json.dumps(result, allow_nan=False), self._clock(), job_id),
            )
            return cur.rowcount == 1

    def request(self, job_id: str) -> bytes | None:
        row = self._one("SELECT request FROM jobs WHERE job_id = ?", (job_id,))
        return None if row is None else bytes(row[0])

    def get(self, job_id: str) -> InputJob | None:
        row = self._one(
            "SELECT job_id, n, created_at, meta, sent_at, sends, acked_at, status_seq, status, status_at,"
            " result, result_at FROM jobs WHERE job_id = ?",
            (job_id,),
        )
        return None if row is None else _job(row)

    def jobs(self, limit: int = 1000) -> list[InputJob]:
        with self._lock:
            rows = self._db.execute(
                "SELECT job_id, n, created_at, meta, sent_at, sends, acked_at, status_seq, status, status_at,"
                " result, result_at FROM jobs ORDER BY n LIMIT ?",
                (limit,),
            ).fetchall()
        return [_job(r) for r in rows]

    def unacknowledged(self) -> list[str]:
        with self._lock:
            rows = self._db.execute("SELECT job_id FROM jobs WHERE acked_at IS NULL ORDER BY n").fetchall()
        return [r[0] for r in rows]

    def views(self, job_id: str) -> list[dict[str, Any]]:
        with self._lock:
            rows = self._db.execute(
                "SELECT seq, state, received_at, sent_at FROM views WHERE job_id = ? ORDER BY id", (job_id,)
            ).fetchall()
        return [{"seq": r[0], "state": r[1], "received_at": r[2], "sent_at": r[3]} for r in rows]


def _loads(text: str | None) -> dict[str, Any] | None:
    return None if text is None else json.loads(text)


def _job(row: tuple[Any, ...]) -> InputJob:
    return InputJob(
        job_id=row[0],
        n=row[1],
        created_at=row[2],
        meta=json.loads(row[3]),
        sent_at=row[4],
        sends=row[5],
        acked_at=row[6],
        status_seq=row[7],
        status=_loads(row[8]),
        status_at=row[9],
        result=_loads(row[10]),
        result_at=row[11],
    )
