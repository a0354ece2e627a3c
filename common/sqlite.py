"""Opening a SQLite file the way every mmt store does, at its schema version.

Both job stores (``avatar_station.store``, ``input_station.store``) are written by several threads of one
daemon and read by its HTTP handlers, and must survive the daemon being killed at any moment. So every
connection is opened alike (:func:`open_sqlite`): the parent folder created, one connection shared across
threads (the store serialises its own use with a lock), autocommit (the store opens its own transactions),
write-ahead logging (readers do not block the writer, and a kill loses at most the transaction in flight),
``synchronous=NORMAL`` (safe with WAL; durable at checkpoints) and a busy timeout, so that a second
process reading the file (a test, an operator's ``sqlite3`` shell) makes a writer wait instead of fail.

Schema versions (:func:`open_store`): a store file outlives the build that made it. Its schema version is
SQLite's ``user_version`` (``PRAGMA user_version``, 0 in a file that never had one). A store is described
by its list of migrations: migration ``i`` takes a file from version ``i`` to ``i + 1``, and the store's
version is the number of migrations. Migration 0 creates the first version's tables (``CREATE … IF NOT
EXISTS``), so a new file and a file made before stores had versions (which already has those tables) both
start there. An older file is migrated in one transaction (all steps or none: a crash leaves the file as it
was); a file of a *newer* version than this build knows is refused (:class:`StoreVersionError`, naming the
file and both versions) rather than read by code that does not understand it or written with rows that
build would misread.

Adding a schema change: append one migration (e.g. ``ALTER TABLE jobs ADD COLUMN …``) to the store's list;
the version follows.
"""

from __future__ import annotations

import sqlite3
from collections.abc import Callable, Sequence
from pathlib import Path

BUSY_TIMEOUT_MS = 5000

Migration = Callable[[sqlite3.Connection], None]


class StoreVersionError(RuntimeError):
    """The store file's schema version is newer than this build's (or not a version at all)."""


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


def create_tables(schema: str) -> Migration:
    """A migration running ``schema``'s statements (``;``-separated, each ``… IF NOT EXISTS``) inside the
    migration's transaction (``executescript`` would commit it)."""

    def migrate(db: sqlite3.Connection) -> None:
        for statement in schema.split(";"):
            if statement.strip():
                db.execute(statement)

    return migrate


def schema_version(db: sqlite3.Connection) -> int:
    return int(db.execute("PRAGMA user_version").fetchone()[0])


def open_store(
    path: str | Path,
    migrations: Sequence[Migration],
    *,
    what: str,
    busy_timeout_ms: int = BUSY_TIMEOUT_MS,
) -> sqlite3.Connection:
    """:func:`open_sqlite`, at schema version ``len(migrations)``: an older file is migrated, a newer one
    refused (:class:`StoreVersionError`, naming the file, ``what`` it is and both versions)."""
    version = len(migrations)
    db = open_sqlite(path, busy_timeout_ms=busy_timeout_ms)
    try:
        db.execute("BEGIN IMMEDIATE")  # one opener at a time decides and migrates
        try:
            found = schema_version(db)
            if found > version:
                raise StoreVersionError(
                    f"{path}: this {what} has schema version {found}, newer than this build's {version}: "
                    "open it with a newer mmt, or give this one another store file"
                )
            if found < 0:
                raise StoreVersionError(f"{path}: {found} is not a schema version of a {what}")
            for step in range(found, version):
                migrations[step](db)
            if found != version:
                db.execute(f"PRAGMA user_version = {version}")
        except BaseException:
            db.execute("ROLLBACK")
            raise
        db.execute("COMMIT")
    except BaseException:
        db.close()
        raise
    return db
