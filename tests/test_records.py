"""Typed job records across builds, and the stores' schema versions, on real SQLite files.

A store outlives the build that wrote it: a store made before schema versions existed opens (migrated) and
its jobs, written with fewer, more or differently typed summary fields, are served by a running avatar
daemon's HTTP API; a store of a newer version is refused, naming the file and both versions, by the store
classes and by the daemon's command line.
"""

from __future__ import annotations

import json
import os
import sqlite3
import subprocess
import sys
import urllib.request
from pathlib import Path
from typing import Any

import pytest

from avatar_station.config import AvatarConfig
from avatar_station.daemon import AvatarDaemon
from avatar_station.store import SCHEMA_VERSION as AVATAR_VERSION
from avatar_station.store import JobStore, StoreError
from common.records import Attempt, JobSummary, Timings
from common.sqlite import StoreVersionError, create_tables, open_store, schema_version
from common.zenoh_config import free_loopback_endpoint
from input_station.store import SCHEMA_VERSION as INPUT_VERSION
from input_station.store import InputStore

# The avatar store's tables exactly as the build before schema versions created them (no user_version).
AVATAR_SCHEMA_BEFORE_VERSIONS = """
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
INPUT_SCHEMA_BEFORE_VERSIONS = """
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

# Summaries as older (or other) builds wrote them.
SPARSE = {"object_kind": "box", "timings": {"received_at": 100.0}}  # a build that wrote less
FOREIGN = {  # a build with a field this one does not know, and an attempt with one too
    "object_kind": "cylinder",
    "updates": 4,
    "best_cost": 0.25,
    "fingers": 3,
    "contact_map": {"cells": 64},
    "attempts": [{"attempt": 0, "world": "true", "updates": 4, "costs": [0.5, 0.25], "robot": "arm-2"}],
    "timings": {"received_at": 100.0, "finished_at": 130.0, "replanned_at": 120.0},
}
UNFIT = {"object_kind": "box", "updates": "many", "fingers": 2, "attempts": [{"attempt": "first"}]}


def _old_avatar_store(path: Path) -> None:
    """An avatar store as the build before schema versions left it: three finished jobs and an event."""
    db = sqlite3.connect(path)
    db.executescript(AVATAR_SCHEMA_BEFORE_VERSIONS)
    db.execute("PRAGMA journal_mode=WAL")
    rows = [
        ("sparse", 1, "succeeded", SPARSE),
        ("foreign", 2, "failed", FOREIGN),
        ("unfit", 3, "failed", UNFIT),
    ]
    for job_id, arrival, state, summary in rows:
        db.execute(
            "INSERT INTO jobs (job_id, arrival, state, seq, received_at, updated_at, request, summary,"
            " result_acked) VALUES (?, ?, ?, 2, 100.0, 130.0, NULL, ?, 1)",
            (job_id, arrival, state, json.dumps(summary)),
        )
    db.execute(
        "INSERT INTO events (job_id, seq, t, state, kind, data) VALUES ('foreign', 2, 110.0, 'learning',"
        " 'update', ?)",
        (
            json.dumps(
                {
                    "attempt": 0,
                    "world": "true",
                    "update": 1,
                    "best_cost": 0.25,
                    "mean_cost": 0.3,
                    "gamma": 0.99,
                    "wall_time": 1.5,
                    "temperature": 7,
                }
            ),
        ),
    )
    db.commit()
    db.close()


def _version(path: Path) -> int:
    with sqlite3.connect(path) as db:
        return schema_version(db)


def _get(url: str) -> Any:
    with urllib.request.urlopen(url, timeout=10) as resp:
        assert resp.status == 200
        return json.loads(resp.read())


def _port() -> int:
    return int(free_loopback_endpoint().rsplit(":", 1)[1])


def test_a_store_from_before_versions_is_migrated_and_its_jobs_are_served(tmp_path: Path) -> None:
    path = tmp_path / "avatar.sqlite"
    _old_avatar_store(path)
    assert _version(path) == 0
    port = _port()
    config = AvatarConfig.model_validate(
        {
            "store": path,
            "farm": {"workers": 0},
            "zenoh": {"listen": [free_loopback_endpoint()]},
            "http": {"port": port},
        }
    )
    daemon = AvatarDaemon(config).start()
    try:
        url = f"http://127.0.0.1:{port}"
        jobs = {j["job_id"]: j for j in _get(f"{url}/jobs")}
        assert set(jobs) == {"sparse", "foreign", "unfit"}
        sparse = _get(f"{url}/jobs/sparse")
        assert sparse["state"] == "succeeded" and sparse["unreadable"] == []
        s = sparse["summary"]  # what the older build did not write reads as the defaults
        assert (
            s["object_kind"] == "box" and s["updates"] == 0 and s["attempts"] == [] and s["fingers"] is None
        )
        assert s["timings"]["received_at"] == 100.0 and s["timings"]["finished_at"] is None
        f = _get(f"{url}/jobs/foreign")["summary"]  # unknown fields are kept and served as stored
        assert f["contact_map"] == {"cells": 64} and f["timings"]["replanned_at"] == 120.0
        assert f["attempts"][0]["robot"] == "arm-2" and f["attempts"][0]["costs"] == [0.5, 0.25]
        assert f["updates"] == 4 and f["best_cost"] == 0.25
        unfit = _get(f"{url}/jobs/unfit")  # fields that do not fit are left out and named
        assert unfit["unreadable"] == ["attempts", "updates"]
        assert unfit["summary"]["fingers"] == 2 and unfit["summary"]["updates"] == 0
        events = _get(f"{url}/jobs/foreign/events")
        assert events[0]["kind"] == "update" and events[0]["data"]["temperature"] == 7
        health = _get(f"{url}/health")
        assert health["status"] == "ok" and health["queue"] == [] and "counters" in health["link"]
    finally:
        daemon.close()
    assert _version(path) == AVATAR_VERSION
    with JobStore(path) as store:  # a change keeps what this build could not read, as it was stored
        store.update("unfit", error="looked at")
        stored = json.loads(
            sqlite3.connect(path).execute("SELECT summary FROM jobs WHERE job_id = 'unfit'").fetchone()[0]
        )
        assert stored == {**UNFIT, "error": "looked at"}
        rec = store.get("foreign")
        assert rec is not None and rec.summary.attempts[0].updates == 4
        assert rec.summary.model_extra == {"contact_map": {"cells": 64}}


def test_stores_of_a_newer_version_are_refused_naming_file_and_versions(tmp_path: Path) -> None:
    for cls, version, what in (
        (JobStore, AVATAR_VERSION, "avatar job store"),
        (InputStore, INPUT_VERSION, "input job book"),
    ):
        path = tmp_path / f"{cls.__name__}.sqlite"
        cls(path).close()
        with sqlite3.connect(path) as db:
            db.execute(f"PRAGMA user_version = {version + 1}")
        with pytest.raises(StoreVersionError) as refused:
            cls(path)
        message = str(refused.value)
        assert str(path) in message and what in message
        assert f"schema version {version + 1}, newer than this build's {version}" in message
        assert _version(path) == version + 1  # untouched


def test_the_avatar_daemon_refuses_a_newer_store_with_a_clear_message(tmp_path: Path) -> None:
    path = tmp_path / "avatar.sqlite"
    JobStore(path).close()
    with sqlite3.connect(path) as db:
        db.execute(f"PRAGMA user_version = {AVATAR_VERSION + 3}")
    config = tmp_path / "avatar.toml"
    config.write_text(
        f'store = "{path}"\n\n[farm]\nworkers = 0\n\n[http]\nport = {_port()}\n', encoding="utf-8"
    )
    done = subprocess.run(
        [sys.executable, "-m", "avatar_station", "--config", str(config)],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
        check=False,
    )
    assert done.returncode == 1
    assert (
        str(path) in done.stderr and f"version {AVATAR_VERSION + 3}, newer than this build's" in done.stderr
    )
    assert "Traceback" not in done.stderr
    assert _version(path) == AVATAR_VERSION + 3


def test_an_input_book_from_before_versions_is_migrated_and_read(tmp_path: Path) -> None:
    path = tmp_path / "input.sqlite"
    db = sqlite3.connect(path)
    db.executescript(INPUT_SCHEMA_BEFORE_VERSIONS)
    db.execute(
        "INSERT INTO jobs (job_id, n, created_at, request, meta, sends, status_seq) VALUES ('j', 1, 5.0,"
        " x'00', ?, 1, 0)",
        (json.dumps({"object_kind": "box", "learner": "pi2"}),),
    )
    db.commit()
    db.close()
    store = InputStore(path)
    try:
        job = store.get("j")
        assert job is not None and job.meta["learner"] == "pi2" and job.state == "sent"
        assert store.request("j") == b"\x00"
    finally:
        store.close()
    assert _version(path) == INPUT_VERSION


def test_a_failed_migration_leaves_the_file_as_it_was(tmp_path: Path) -> None:
    path = tmp_path / "x.sqlite"
    with sqlite3.connect(path) as db:  # a file from before versions: version 0, no table yet
        db.execute("CREATE TABLE b (z INTEGER)")

    def broken(db: sqlite3.Connection) -> None:
        db.execute("ALTER TABLE a ADD COLUMN y INTEGER")
        raise RuntimeError("power cut")

    steps = [create_tables("CREATE TABLE IF NOT EXISTS a (x INTEGER)"), broken]
    with pytest.raises(RuntimeError, match="power cut"):
        open_store(path, steps, what="test store")
    assert _version(path) == 0  # neither step stayed: not the table of the first, not the column
    with sqlite3.connect(path) as db:
        assert [r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")] == ["b"]
    steps[1] = create_tables("ALTER TABLE a ADD COLUMN y INTEGER")  # the fixed build
    open_store(path, steps, what="test store").close()
    assert _version(path) == 2


def test_the_store_refuses_summary_fields_that_do_not_exist_or_fit(tmp_path: Path) -> None:
    with JobStore(tmp_path / "jobs.sqlite") as store:
        store.add_job("a", None, JobSummary(object_kind="box", timings=Timings(received_at=1.0)))
        with pytest.raises(StoreError, match="not job summary fields: fingrs"):
            store.update("a", fingrs=3)
        with pytest.raises(StoreError, match="bad job summary fields"):
            store.update("a", updates="many")
        with pytest.raises(StoreError, match="not job summary fields"):
            store.add_job("b", None, {"object": "box"})
        rec = store.update("a", attempts=[Attempt(attempt=0, world="true", updates=2)], updates=2)
        assert rec.summary.attempts[0].updates == 2 and rec.seq == 2
        assert store.get("b") is None
