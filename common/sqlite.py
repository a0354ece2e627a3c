"""Opening a SQLite file the way every mmt store does.

Both job stores (``avatar_station.store``, ``input_station.store``) are written by several threads of one
daemon and read by its HTTP handlers, and must survive the daemon being killed at any moment. So every
connection is opened alike: the parent folder created, one connection shared across threads (the store
serialises its own use with a lock), autocommit (the store opens its own transactions), write-ahead
logging (readers do not block the writer, and a kill loses at most the transaction in flight),
``synchronous=NORMAL`` (safe with WAL; durable at checkpoints) and a busy timeout, so that a second
process reading the file (a test, an operator's ``sqlite3`` shell) makes a writer wait instead of fail.
"""

from __future__ import annotations

import sqlite3
from pathlib import Path

BUSY_TIMEOUT_MS = 5000


def open_sqlite(path: str | Path, *, busy_timeout_ms: int = BUSY_TIMEOUT_MS) -> sqlite3.Connection:
    """A connection to the SQLite file at ``path`` (created, with its folder, if missing), set up as the
    module docstring says."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    # sqlite3's timeout is SQLite's busy timeout.
    db = sqlite3.connect(
        str(p), timeout=busy_timeout_ms / 1000, check_same_thread=False, isolation_level=None
    )
    try:
        db.execute("PRAGMA journal_mode=WAL")
        db.execute("PRAGMA synchronous=NORMAL")
    except sqlite3.Error:
        db.close()
        raise
    return db
