"""The SQLite job store: dedup, sequence numbers, events, checkpoints, persistence, concurrency."""

from __future__ import annotations

import sqlite3
import threading
from pathlib import Path

import pytest

from avatar_station.store import JobStore, StoreError


def test_add_is_idempotent_by_job_id(tmp_path: Path) -> None:
    with JobStore(tmp_path / "jobs.sqlite") as store:
        rec, created = store.add_job("a", b"req-a", {"object_kind": "box"})
        assert created and rec.state == "received" and rec.seq == 1 and rec.arrival == 1
        again, created_again = store.add_job("a", b"other", {"object_kind": "cylinder"})
        assert not created_again
        assert again.summary.object_kind == "box" and again.summary.stored() == {"object_kind": "box"}
        assert store.request("a") == b"req-a"


def test_update_bumps_sequence_merges_summary_and_logs_events(tmp_path: Path) -> None:
    with JobStore(tmp_path / "jobs.sqlite") as store:
        store.add_job("a", None, {"object_kind": "box"})
        r1 = store.update("a", state="planning")
        r2 = store.update("a", state="learning", kind="update", event={"update": 1, "cost": 0.4}, updates=1)
        assert (r1.seq, r2.seq) == (2, 3)
        assert r2.summary.stored() == {"object_kind": "box", "updates": 1}
        events = store.events("a")
        assert [e.seq for e in events] == [1, 2, 3]
        assert [e.kind for e in events] == ["state", "state", "update"]
        assert events[2].data == {"update": 1, "cost": 0.4, "state": "learning"}
        with pytest.raises(StoreError, match="unknown job"):
            store.update("nope", state="planning")
        with pytest.raises(StoreError, match="unknown job state"):
            store.update("a", state="exploded")


def test_queue_order_and_terminal_states(tmp_path: Path) -> None:
    with JobStore(tmp_path / "jobs.sqlite") as store:
        for job in "abc":
            store.add_job(job, None, {})
        store.update("a", state="succeeded")
        assert [r.job_id for r in store.unfinished()] == ["b", "c"]
        assert [r.job_id for r in store.unacknowledged_results()] == ["a"]
        assert store.acknowledge_result("a") and not store.acknowledge_result("zzz")
        assert store.unacknowledged_results() == []
        counts = store.counts()
        assert counts["received"] == 2 and counts["succeeded"] == 1 and counts["failed"] == 0


def test_survives_reopen_and_uses_wal(tmp_path: Path) -> None:
    path = tmp_path / "jobs.sqlite"
    with JobStore(path) as store:
        store.add_job("a", b"x", {"n_basis": 1})
        store.update("a", state="learning", updates=3)
        store.save_checkpoint("a", {"update": 3, "rng": {"state": [1, 2, 3]}})
    with JobStore(path) as store:
        rec = store.get("a")
        assert rec is not None and rec.state == "learning" and rec.summary.updates == 3
        assert store.load_checkpoint("a") == {"update": 3, "rng": {"state": [1, 2, 3]}}
        store.clear_checkpoint("a")
        assert store.load_checkpoint("a") is None
    mode = sqlite3.connect(path).execute("PRAGMA journal_mode").fetchone()[0]
    assert mode == "wal"


def test_rejections_are_recorded(tmp_path: Path) -> None:
    with JobStore(tmp_path / "jobs.sqlite") as store:
        store.record_rejection(None, "bad_msgpack", "could not unpack", 17)
        assert store.rejections()[0]["reason"] == "bad_msgpack"


def test_concurrent_writers_lose_nothing(tmp_path: Path) -> None:
    with JobStore(tmp_path / "jobs.sqlite") as store:
        store.add_job("a", None, {})

        def work(i: int) -> None:
            for k in range(50):
                store.update("a", kind="update", event={"w": i, "k": k})

        threads = [threading.Thread(target=work, args=(i,)) for i in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        rec = store.get("a")
        assert rec is not None and rec.seq == 1 + 200
        seqs = [e.seq for e in store.events("a")]
        assert seqs == sorted(seqs) and len(set(seqs)) == 201


def test_closed_store_refuses_use(tmp_path: Path) -> None:
    store = JobStore(tmp_path / "jobs.sqlite")
    store.close()
    with pytest.raises(StoreError, match="closed"):
        store.add_job("a", None, {})


@pytest.mark.parametrize("which", ["avatar", "input"])
def test_a_store_waits_for_another_writer_instead_of_failing(tmp_path: Path, which: str) -> None:
    """Both stores open SQLite alike (``common.sqlite.open_sqlite``): WAL, and a busy timeout, so a write
    made while another connection holds the write lock waits for it instead of failing at once."""
    from input_station.store import InputStore

    path = tmp_path / f"{which}.sqlite"
    store = JobStore(path) if which == "avatar" else InputStore(path)
    other = sqlite3.connect(path, isolation_level=None, check_same_thread=False)
    try:
        other.execute("BEGIN IMMEDIATE")  # the write lock, held for a moment
        release = threading.Timer(0.3, lambda: other.execute("COMMIT"))
        release.start()
        if isinstance(store, JobStore):
            store.add_job("a", b"req", {})
            assert store.request("a") == b"req"
        else:
            store.add("0b9a3c2e-7d4f-4a51-9c3e-2f6b8d1e4a70", b"req", {}, 0.0)
            assert store.request("0b9a3c2e-7d4f-4a51-9c3e-2f6b8d1e4a70") == b"req"
        release.join()
        assert other.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    finally:
        other.close()
        store.close()
