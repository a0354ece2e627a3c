"""The process farm: a pool of spawned simulation workers behind the :class:`Evaluator` contract.

Workers are started with the ``spawn`` context, never ``fork``: the avatar daemon that owns the farm has
Zenoh sessions open, and a forked child of such a process hangs or loses messages (DESIGN §6). Each worker
gets ``seed + index`` and keeps one simulator per target (built on first use, with only the target in the
scene by default).

A batch is cut into contiguous chunks, one per worker; each worker runs one chunk at a time and the
results are joined in order. The parent waits on every worker's pipe and process sentinel at once
(``multiprocessing.connection.wait``), so a worker that dies — SIGKILL included — is noticed the moment it
goes, not after a poll interval: it is replaced (same index, same seed) and the chunk it held is run
again, by whichever worker is free first. Physics is deterministic and roll-outs are independent, so the
batch's result is bit-identical to an undisturbed run. A chunk that kills ``max_attempts`` workers fails
the batch with :class:`FarmError`; a chunk that exceeds ``chunk_timeout`` has its worker killed (and is
retried like any other). A worker that raises sends the error back and lives on.

The farm is a context manager; an ``atexit`` hook closes it if its owner forgets, and a closed farm refuses
use with :class:`FarmClosedError`. One caller at a time (a lock serialises batches; :meth:`health` does not
wait for a running batch).
"""

from __future__ import annotations

import atexit
import contextlib
import itertools
import logging
import multiprocessing
import threading
import time
import weakref
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait
from multiprocessing.context import SpawnContext
from multiprocessing.process import BaseProcess
from typing import Any, Final

from numpy.typing import ArrayLike

from avatar_station.farm import worker
from avatar_station.farm.base import (
    Batch,
    FarmClosedError,
    FarmConfig,
    FarmError,
    FarmHealth,
    WorkerHealth,
    check_batch,
    merge_results,
    remote_error,
    split,
)
from common.sim import GraspResult, GraspTiming

logger = logging.getLogger(__name__)

START_METHOD: Final = "spawn"
STOP_GRACE = 5.0  # seconds a stopping worker gets before it is killed
HEALTH_TIMEOUT = 10.0


@dataclass(eq=False)
class _Slot:
    """One worker position: the current process in it and what it is doing."""

    index: int
    seed: int
    process: BaseProcess | None = None
    conn: Connection | None = None
    pid: int | None = None
    ready: bool = False
    job: tuple[int, int] | None = None  # (batch id, chunk id) in flight
    deadline: float | None = None  # start-up or chunk deadline (monotonic seconds)
    restarts: int = 0
    start_failures: int = 0
    pong: int = -1
    scenes: tuple[str, ...] = ()
    rollouts: int = 0


@dataclass(eq=False)
class _BatchRun:
    """The bookkeeping of one batch in flight."""

    id: int
    batch: Batch
    chunks: list[tuple[int, int]]
    pending: deque[int]
    results: list[dict | None]
    errors: dict[int, tuple[bool, str, str, str, int]] = field(default_factory=dict)
    attempts: list[int] = field(default_factory=list)
    fatal: FarmError | None = None

    def in_flight(self, slots: list[_Slot]) -> bool:
        return any(s.job is not None and s.job[0] == self.id for s in slots)

    def finished(self, slots: list[_Slot]) -> bool:
        if self.in_flight(slots):
            return False
        if self.fatal is not None:
            return True
        return all(r is not None or i in self.errors for i, r in enumerate(self.results))


class ProcessFarm:
    """A pool of ``config.workers`` simulation processes; see the module docstring.

    ``on_chunk_started(worker_index, pid)`` is called (in the caller's thread) when a worker reports
    that it has begun a chunk of the current batch: a hook for monitoring and for tests that kill a worker
    mid-batch.
    """

    def __init__(
        self,
        config: FarmConfig | None = None,
        *,
        on_chunk_started: Callable[[int, int], None] | None = None,
    ) -> None:
        self.config = config or FarmConfig()
        if self.config.workers < 1:
            raise ValueError("a ProcessFarm needs at least one worker (use InProcessEvaluator for none)")
        self.on_chunk_started = on_chunk_started
        self._ctx: SpawnContext = multiprocessing.get_context(START_METHOD)
        self._slots = [_Slot(i, self.config.seed + i) for i in range(self.config.workers)]
        self._lock = threading.Lock()
        self._ids = itertools.count()
        self._run: _BatchRun | None = None
        self._closed = False
        self._batches = 0
        self._rollouts = 0
        self._restarts = 0
        ref = weakref.ref(self)
        self._atexit = lambda: _close_ref(ref)
        atexit.register(self._atexit)
        try:
            for slot in self._slots:
                self._start(slot)
            self._await(lambda: all(s.ready for s in self._slots))
        except BaseException:
            self.close()
            raise
        logger.info("farm of %d %s workers ready (pids %s)", len(self._slots), START_METHOD, self.pids)

    # ------------------------------------------------------------------ public
    def __enter__(self) -> ProcessFarm:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def pids(self) -> tuple[int | None, ...]:
        """The worker processes' ids, by worker index."""
        return tuple(s.pid for s in self._slots)

    @property
    def closed(self) -> bool:
        return self._closed

    def evaluate(
        self,
        target: str,
        trajectories: ArrayLike,
        dt: float,
        timing: GraspTiming,
        object_poses: ArrayLike,
    ) -> GraspResult:
        """See :meth:`avatar_station.farm.Evaluator.evaluate`."""
        batch = check_batch(target, trajectories, dt, timing, object_poses)
        with self._lock:
            self._check_open()
            self._revive()
            chunks = split(batch.size, len(self._slots))
            run = _BatchRun(next(self._ids), batch, chunks, deque(range(len(chunks))), [None] * len(chunks))
            run.attempts = [0] * len(chunks)
            self._run = run
            try:
                while not run.finished(self._slots):
                    self._dispatch(run)
                    self._pump()
            finally:
                self._run = None
            self._batches += 1
            self._rollouts += batch.size
        if run.fatal is not None:
            raise run.fatal
        if run.errors:
            raise remote_error(run.errors[min(run.errors)], run.chunks[min(run.errors)])
        return merge_results([r for r in run.results if r is not None])

    def health(self, timeout: float = HEALTH_TIMEOUT) -> FarmHealth:
        """Ping every worker (replacing dead ones) and report; during a running batch, report what is
        known without waiting for it."""
        if self._closed:
            return self._snapshot(ok=False)
        if not self._lock.acquire(blocking=False):
            return self._snapshot(ok=all(s.process is not None and s.process.is_alive() for s in self._slots))
        try:
            self._check_open()
            self._revive()
            token = next(self._ids)
            pinged: set[int] = set()

            def answered() -> bool:
                for s in self._slots:
                    if s.ready and s.job is None and s.index not in pinged and s.conn is not None:
                        pinged.add(s.index)
                        self._send(s, (worker.PING, token))
                return all(s.pong == token for s in self._slots)

            try:
                self._await(answered, timeout)
            except (FarmError, TimeoutError) as exc:
                logger.warning("farm health check: %s", exc)
            return self._snapshot(ok=all(s.pong == token for s in self._slots))
        finally:
            self._lock.release()

    def close(self) -> None:
        """Stop every worker (asking first, killing after ``STOP_GRACE`` seconds); idempotent."""
        if self._closed:
            return
        locked = self._lock.acquire(timeout=STOP_GRACE)
        try:
            self._closed = True
            atexit.unregister(self._atexit)
            for slot in self._slots:
                if slot.conn is not None:
                    with contextlib.suppress(OSError):
                        slot.conn.send((worker.STOP,))
            for slot in self._slots:
                self._reap(slot)
        finally:
            if locked:
                self._lock.release()
        logger.info("farm closed")

    # ------------------------------------------------------------------ workers
    def _start(self, slot: _Slot) -> None:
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
        slot.process, slot.conn, slot.pid = process, parent, process.pid
        slot.ready, slot.job, slot.pong = False, None, -1
        slot.scenes, slot.rollouts = (), 0
        slot.deadline = time.monotonic() + c.start_timeout

    def _reap(self, slot: _Slot) -> int | None:
        """Make sure the slot's process is gone and its pipe closed; its exit code."""
        process, conn = slot.process, slot.conn
        slot.process = slot.conn = None
        slot.ready, slot.deadline = False, None
        code = None
        if process is not None:
            process.join(STOP_GRACE)
            if process.is_alive():
                process.kill()
                process.join(STOP_GRACE)
            code = process.exitcode
            if code is not None:
                process.close()
        if conn is not None:
            conn.close()
        return code

    def _revive(self) -> None:
        """Start workers in slots left empty by failed start-ups (a fresh budget per call)."""
        for slot in self._slots:
            if slot.process is None:
                slot.start_failures = 0
                self._start(slot)

    def _died(self, slot: _Slot, why: str) -> None:
        """Replace a dead (or killed) worker and requeue the chunk it held."""
        job, was_ready, pid = slot.job, slot.ready, slot.pid
        code = self._reap(slot)
        why = f"{why} (exit code {code})"
        slot.restarts += 1
        self._restarts += 1
        slot.job = None
        run = self._run
        logger.warning("farm worker %d (pid %s) %s; replacing it", slot.index, pid, why)
        if job is not None and run is not None and job[0] == run.id:
            chunk = job[1]
            if run.attempts[chunk] >= self.config.max_attempts:
                start, stop = run.chunks[chunk]
                run.fatal = FarmError(
                    f"roll-outs {start}..{stop - 1} of the batch were lost with {run.attempts[chunk]} "
                    f"workers in a row ({why}); giving up"
                )
            else:
                run.pending.appendleft(chunk)
        if not was_ready:
            slot.start_failures += 1
            if slot.start_failures >= self.config.max_attempts:
                error = FarmError(f"farm worker {slot.index} failed to start {slot.start_failures} times")
                if run is not None:
                    run.fatal = run.fatal or error
                    return
                raise error
        self._start(slot)

    def _send(self, slot: _Slot, message: tuple[object, ...]) -> None:
        assert slot.conn is not None
        try:
            slot.conn.send(message)
        except OSError as exc:  # the worker is gone: its sentinel would tell us next; act now
            self._died(slot, f"closed its pipe ({exc.__class__.__name__})")

    # ------------------------------------------------------------------ the event loop
    def _dispatch(self, run: _BatchRun) -> None:
        if run.fatal is not None:
            return
        for slot in self._slots:
            if not run.pending:
                return
            if slot.ready and slot.job is None and slot.conn is not None:
                chunk = run.pending.popleft()
                start, stop = run.chunks[chunk]
                run.attempts[chunk] += 1
                slot.job = (run.id, chunk)
                slot.deadline = time.monotonic() + self.config.chunk_timeout
                self._send(slot, (worker.RUN, run.id, chunk, run.batch.chunk(start, stop)))

    def _await(self, done: Callable[[], bool], timeout: float | None = None) -> None:
        """Process events until ``done()``; ``TimeoutError`` after ``timeout`` seconds."""
        end = None if timeout is None else time.monotonic() + timeout
        while not done():
            if end is not None and time.monotonic() > end:
                raise TimeoutError(f"the farm did not answer within {timeout} s")
            self._pump(end)

    def _pump(self, until: float | None = None) -> None:
        """Wait for the next events (a message, a worker's death, a deadline) and handle them."""
        live = [s for s in self._slots if s.process is not None and s.conn is not None]
        if not live:
            raise FarmError("the farm has no live workers")
        deadlines = [s.deadline for s in live if s.deadline is not None]
        if until is not None:
            deadlines.append(until)
        timeout = None if not deadlines else max(min(deadlines) - time.monotonic(), 0.0)
        owners: dict[Any, _Slot] = {}  # pipes and process sentinels
        for s in live:
            assert s.conn is not None and s.process is not None
            owners[s.conn] = s
            owners[s.process.sentinel] = s
        ready = wait(list(owners), timeout)
        dead: dict[int, str] = {}
        for obj in ready:  # messages first: a worker may have answered just before it died
            slot = owners[obj]
            if obj is slot.conn and slot.index not in dead:
                why = self._drain(slot)
                if why:
                    dead[slot.index] = why
        for obj in ready:
            slot = owners[obj]
            if obj is not slot.conn and slot.index not in dead:
                dead[slot.index] = "exited"
        now = time.monotonic()
        for s in live:
            if s.index not in dead and s.deadline is not None and now > s.deadline:
                assert s.process is not None
                s.process.kill()
                phase = "on a chunk" if s.ready else "starting"
                dead[s.index] = f"timed out {phase} and was killed"
        for index, why in dead.items():
            self._died(self._slots[index], why)

    def _drain(self, slot: _Slot) -> str | None:
        """Handle every message waiting on the slot's pipe; the reason it is dead, if it is."""
        assert slot.conn is not None
        try:
            while slot.conn.poll():
                self._handle(slot, slot.conn.recv())
        except (EOFError, OSError) as exc:
            return f"closed its pipe ({exc.__class__.__name__})"
        return None

    def _handle(self, slot: _Slot, message: tuple) -> None:
        op = message[0]
        run = self._run
        if op == worker.READY:
            slot.ready, slot.pid, slot.deadline, slot.start_failures = True, message[1], None, 0
        elif op == worker.STARTED:
            current = run is not None and message[1] == run.id and slot.job == (message[1], message[2])
            if current and self.on_chunk_started is not None and slot.pid is not None:
                self.on_chunk_started(slot.index, slot.pid)
        elif op in (worker.RESULT, worker.ERROR):
            key = (message[1], message[2])
            if slot.job != key:
                return  # not what this worker was asked for: ignore
            slot.job, slot.deadline = None, None
            if run is None or key[0] != run.id:
                return  # a batch abandoned earlier (interrupted caller): drop its late answer
            if op == worker.RESULT:
                run.results[key[1]] = message[3]
                slot.rollouts += run.chunks[key[1]][1] - run.chunks[key[1]][0]
            else:
                run.errors[key[1]] = (*message[3:7], slot.index)
        elif op == worker.PONG:
            slot.pong, slot.scenes, slot.rollouts = message[1], tuple(message[2]), message[3]

    # ------------------------------------------------------------------ helpers
    def _check_open(self) -> None:
        if self._closed:
            raise FarmClosedError("this ProcessFarm is closed; open a new one")

    def _snapshot(self, ok: bool) -> FarmHealth:
        workers = tuple(
            WorkerHealth(
                index=s.index,
                pid=s.pid,
                alive=s.process is not None and s.process.is_alive(),
                ready=s.ready,
                busy=s.job is not None,
                restarts=s.restarts,
                seed=s.seed,
                scenes=s.scenes,
                rollouts=s.rollouts,
            )
            for s in self._slots
        )
        return FarmHealth(
            ok=ok and not self._closed,
            closed=self._closed,
            backend=f"processes ({START_METHOD})",
            workers=workers,
            batches=self._batches,
            rollouts=self._rollouts,
            restarts=self._restarts,
        )


def _close_ref(ref: weakref.ref[ProcessFarm]) -> None:
    farm = ref()
    if farm is not None:
        farm.close()
