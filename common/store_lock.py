"""One daemon per store: an exclusive, advisory lock next to a station's SQLite file.

Two avatar stations on one job store would both run its queue, deploy the same job twice and interleave
their sequence numbers; SQLite's own locking only serialises their writes. So a station takes
:class:`StoreLock` on ``<store>.lock`` before it opens its store and holds it until it closes; a second one
on the same store fails to start with :class:`StoreLocked`, which names the store and the process
holding it. The lock is ``flock(2)``: the kernel drops it when the holder exits, even by SIGKILL, so a
crashed station never leaves a stale lock behind (the file stays; only the lock on it counts).
"""

from __future__ import annotations

import fcntl
import os
from pathlib import Path
from typing import IO


class StoreLocked(RuntimeError):
    """The store is held by another process (the message says which store and which process)."""


class StoreLock:
    """An exclusive lock on ``<store>.lock`` for ``what`` (e.g. ``"avatar station"``)."""

    def __init__(self, store: str | Path, what: str) -> None:
        self.store = Path(store)
        self.path = self.store.with_name(self.store.name + ".lock")
        self.what = what
        self._file: IO[str] | None = None

    def acquire(self) -> StoreLock:
        """Take the lock or raise :class:`StoreLocked` at once (never waits)."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        f = open(self.path, "a+", encoding="utf-8")  # noqa: SIM115 - held for the daemon's life
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            f.seek(0)
            holder = f.read().strip() or "unknown"
            f.close()
            raise StoreLocked(
                f"the store {self.store} is in use by another {self.what} (pid {holder}); stop that one, "
                f"or give this one a store of its own"
            ) from None
        f.seek(0)
        f.truncate()
        f.write(f"{os.getpid()}\n")
        f.flush()
        self._file = f
        return self

    def release(self) -> None:
        if self._file is not None:
            fcntl.flock(self._file.fileno(), fcntl.LOCK_UN)
            self._file.close()
            self._file = None

    @property
    def held(self) -> bool:
        return self._file is not None
