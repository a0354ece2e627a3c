"""The process farm: spawned simulation workers on this host behind the :class:`Evaluator` contract.

Workers are started with the ``spawn`` context, never ``fork``: the avatar daemon that owns the farm has
Zenoh sessions open, and a forked child of such a process hangs or loses messages
(docs/architecture.md#constraints-the-code-is-built-around). Each worker
gets ``seed + index`` and keeps one simulator per target (built on first use, with only the target in the
scene by default); :mod:`.worker` is its side of the pipe.

Scheduling (chunks, ordered results, retries on fresh workers, deadlines, health, close) is
:class:`~avatar_station.farm.scheduler.Farm`'s. This backend waits on every worker's pipe and process
sentinel at once (``multiprocessing.connection.wait``), so a worker that dies — SIGKILL included — is
noticed the moment it goes, not after a poll interval. Closing asks each worker to stop and kills it after
``STOP_GRACE`` seconds.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import Connection, wait
from multiprocessing.context import SpawnContext
from multiprocessing.process import BaseProcess
from typing import Any, Final

from avatar_station.farm import worker
from avatar_station.farm.base import Batch, FarmError
from avatar_station.farm.config import FarmConfig
from avatar_station.farm.scheduler import (
    ChunkDone,
    ChunkStarted,
    Event,
    Farm,
    Info,
    Job,
    Lost,
    Ready,
    Slot,
    WorkerLost,
)

logger = logging.getLogger(__name__)

START_METHOD: Final = "spawn"
STOP_GRACE = 5.0  # seconds a stopping worker gets before it is killed


@dataclass(eq=False)
class _Process:
    """One worker process and the parent's end of its pipe."""

    process: BaseProcess
    conn: Connection


class ProcessFarm(Farm[_Process]):
    """A pool of ``config.workers`` spawned simulation processes; see the module docstring and
    :class:`~avatar_station.farm.scheduler.Farm` (``on_chunk_started`` fires when a worker reports that it
    has begun a chunk)."""

    def __init__(
        self,
        config: FarmConfig | None = None,
        *,
        on_chunk_started: Callable[[int, int], None] | None = None,
    ) -> None:
        self._ctx: SpawnContext = multiprocessing.get_context(START_METHOD)
        super().__init__(config or FarmConfig(), on_chunk_started=on_chunk_started)
        logger.info("farm of %d %s workers ready (pids %s)", len(self._slots), START_METHOD, self.pids)

    def _launch(self, slot: Slot[_Process]) -> _Process:
        parent, child = self._ctx.Pipe(duplex=True)
        c = self.config
        process = self._ctx.Process(
            target=worker.serve,
            args=(child, slot.seed, c.scene, c.nthread, c.target_only),
            name=f"mmt-farm-{slot.index}",
            daemon=True,
        )
        process.start()
        child.close()  # only the worker holds its end: its death is an EOF here
        slot.pid = process.pid
        return _Process(process, parent)

    def _send_chunk(self, slot: Slot[_Process], proc: _Process, job: Job, batch: Batch) -> None:
        _send(proc, (worker.RUN, job[0], job[1], batch))

    def _ping(self, slot: Slot[_Process], proc: _Process, token: int) -> None:
        _send(proc, (worker.PING, token))

    def _wait(self, timeout: float | None) -> list[Event]:
        live = [s for s in self._slots if s.worker is not None]
        if not live:
            raise FarmError("the farm has no live workers")
        owners: dict[Any, Slot[_Process]] = {}  # pipes and process sentinels
        for s in live:
            assert s.worker is not None
            owners[s.worker.conn] = s
            owners[s.worker.process.sentinel] = s
        ready = wait(list(owners), timeout)
        events: list[Event] = []
        lost: set[int] = set()
        for obj in ready:  # messages first: a worker may have answered just before it died
            slot = owners[obj]
            if slot.worker is not None and obj is slot.worker.conn:
                why = _drain(slot, slot.worker.conn, events)
                if why:
                    lost.add(slot.index)
                    events.append(Lost(slot.index, slot.generation, why))
        for obj in ready:
            slot = owners[obj]
            if slot.worker is not None and obj is not slot.worker.conn and slot.index not in lost:
                lost.add(slot.index)
                events.append(Lost(slot.index, slot.generation, "exited"))
        return events

    def _discard(self, slot: Slot[_Process], proc: _Process, *, kill: bool) -> str:
        process = proc.process
        if kill:
            process.kill()
        process.join(STOP_GRACE)
        if process.is_alive():
            process.kill()
            process.join(STOP_GRACE)
        code = process.exitcode
        if code is not None:
            process.close()
        proc.conn.close()
        return f" (exit code {code})"

    def _alive(self, slot: Slot[_Process]) -> bool:
        return slot.worker is not None and slot.worker.process.is_alive()

    def _label(self) -> str:
        return f"processes ({START_METHOD})"

    def _shutdown(self) -> None:
        for slot in self._slots:  # ask them all first: they stop side by side
            if slot.worker is not None:
                with contextlib.suppress(OSError):
                    slot.worker.conn.send((worker.STOP,))
        super()._shutdown()


def _send(proc: _Process, message: tuple[object, ...]) -> None:
    try:
        proc.conn.send(message)
    except OSError as exc:  # the worker is gone: its sentinel would tell us next; act now
        raise WorkerLost(f"closed its pipe ({exc.__class__.__name__})") from exc


def _drain(slot: Slot[_Process], conn: Connection, events: list[Event]) -> str | None:
    """Every message waiting on the slot's pipe, as events; the reason the worker is dead, if it is."""
    try:
        while conn.poll():
            event = _event(slot, conn.recv())
            if event is not None:
                events.append(event)
    except (EOFError, OSError) as exc:
        return f"closed its pipe ({exc.__class__.__name__})"
    return None


def _event(slot: Slot[_Process], message: tuple[Any, ...]) -> Event | None:
    """A worker's message (:mod:`.worker`'s protocol) as the scheduler's event."""
    op, i, g = message[0], slot.index, slot.generation
    if op == worker.READY:
        return Ready(i, g, message[1])
    if op == worker.STARTED:
        return ChunkStarted(i, g, (message[1], message[2]))
    if op == worker.RESULT:
        return ChunkDone(i, g, (message[1], message[2]), result=message[3])
    if op == worker.ERROR:
        report = (bool(message[3]), str(message[4]), str(message[5]), str(message[6]))
        return ChunkDone(i, g, (message[1], message[2]), error=report)
    if op == worker.PONG:
        return Info(i, g, message[1], tuple(message[2]), message[3])
    logger.warning("farm worker %d sent an unknown message %r; ignored", i, op)
    return None
