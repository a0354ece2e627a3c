"""The farm's scheduler, shared by every pool of workers (spawned processes, Ray actors).

A batch is cut into contiguous chunks, one per worker (:func:`~avatar_station.farm.base.split`); each
worker runs one chunk at a time and the results are joined in chunk order, so the result does not depend
on which worker ran what. A worker that dies (noticed the moment it goes: its pipe or process sentinel,
or its actor's failed reply) is replaced in its slot (same index, same seed ``seed + index``) and the
chunk it held goes back to the front of the queue, for whichever worker is free first. Physics is
deterministic and roll-outs are independent, so the batch is bit-identical to an undisturbed run, and to
the in-process evaluator. A chunk that has been tried on ``max_attempts`` workers fails the batch with
:class:`FarmError`; a worker that overruns ``start_timeout`` or ``chunk_timeout`` is killed and replaced
like a dead one; a worker that raises sends the error back (``ValueError`` or :class:`WorkerError` to the
caller) and lives on.

:class:`Farm` holds all of that: the slots, the batch bookkeeping, dispatch, the event loop, deaths and
deadlines, health and close. A backend subclass only starts, stops and talks to its workers: it
implements :meth:`Farm._launch`, :meth:`Farm._send_chunk`, :meth:`Farm._ping`, :meth:`Farm._wait`
(block for the next replies and translate them into :data:`Event` values), :meth:`Farm._discard` and
:meth:`Farm._alive`. Events carry the slot's *generation* (bumped at every start), so a late reply of a
worker already replaced is dropped; they wait in a queue and are handled one at a time, so a caller's
hook that raises (an interrupted batch) loses none of them.

A farm is a context manager with an ``atexit`` safety net; a closed farm refuses use with
:class:`FarmClosedError`. One caller at a time: a lock serialises batches, and :meth:`Farm.health`
answers at once with what is known while a batch runs.
"""

from __future__ import annotations

import atexit
import itertools
import logging
import threading
import time
import weakref
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import ClassVar, Generic, Self, TypeVar

import numpy as np
from numpy.typing import ArrayLike

from avatar_station.farm.base import (
    Batch,
    ErrorReport,
    FarmClosedError,
    FarmError,
    FarmHealth,
    WorkerHealth,
    check_batch,
    merge_results,
    remote_error,
    split,
)
from avatar_station.farm.config import FarmConfig
from common.sim import GraspResult, GraspTiming

logger = logging.getLogger(__name__)

HEALTH_TIMEOUT = 10.0  # seconds health() waits for every worker to answer
CLOSE_TIMEOUT = 5.0  # seconds close() waits for a running batch to let go of the farm

W = TypeVar("W")
Job = tuple[int, int]
"""A chunk in flight: ``(batch id, chunk index)``."""
Arrays = dict[str, np.ndarray]


class WorkerLost(Exception):
    """Raised by a backend when a message cannot reach a worker (it is gone); the message says how."""


# ---------------------------------------------------------------------------------------------- events
@dataclass(frozen=True)
class Ready:
    """The worker in ``slot`` (of that ``generation``) is up."""

    slot: int
    generation: int
    pid: int | None
    node: str | None = None


@dataclass(frozen=True)
class Info:
    """The worker's answer to the health ping ``token``."""

    slot: int
    generation: int
    token: int
    scenes: tuple[str, ...]
    rollouts: int
    pid: int | None = None
    node: str | None = None


@dataclass(frozen=True)
class ChunkStarted:
    """The worker has begun ``job``."""

    slot: int
    generation: int
    job: Job


@dataclass(frozen=True)
class ChunkDone:
    """The worker finished ``job``: its ``result`` arrays, or the ``error`` it raised."""

    slot: int
    generation: int
    job: Job
    result: Arrays | None = None
    error: ErrorReport | None = None


@dataclass(frozen=True)
class Lost:
    """The worker is gone (``why``: exited, closed its pipe, its actor died, …)."""

    slot: int
    generation: int
    why: str


Event = Ready | Info | ChunkStarted | ChunkDone | Lost


# ----------------------------------------------------------------------------------------- bookkeeping
@dataclass(eq=False)
class Slot(Generic[W]):
    """One worker position: the backend's handle of the worker in it (``None`` while empty) and what the
    scheduler knows of it."""

    index: int
    seed: int
    worker: W | None = None
    generation: int = 0
    pid: int | None = None
    node: str | None = None
    ready: bool = False
    job: Job | None = None
    deadline: float | None = None  # start-up or chunk deadline (monotonic seconds)
    restarts: int = 0
    start_failures: int = 0
    pong: int = -1
    scenes: tuple[str, ...] = ()
    rollouts: int = 0


@dataclass(eq=False)
class BatchRun:
    """The bookkeeping of one batch in flight."""

    id: int
    batch: Batch
    chunks: list[tuple[int, int]]
    pending: deque[int]
    results: list[Arrays | None]
    attempts: list[int]
    errors: dict[int, tuple[bool, str, str, str, int]] = field(default_factory=dict)
    fatal: FarmError | None = None

    @classmethod
    def of(cls, id: int, batch: Batch, workers: int) -> BatchRun:
        chunks = split(batch.size, workers)
        n = len(chunks)
        return cls(id, batch, chunks, deque(range(n)), [None] * n, [0] * n)

    def finished(self, slots: list[Slot[W]]) -> bool:
        if any(s.job is not None and s.job[0] == self.id for s in slots):
            return False
        if self.fatal is not None:
            return True
        return all(r is not None or i in self.errors for i, r in enumerate(self.results))

    def outcome(self) -> GraspResult:
        """The joined result, or the batch's failure: the farm's, else the first chunk's error."""
        if self.fatal is not None:
            raise self.fatal
        if self.errors:
            first = min(self.errors)
            raise remote_error(self.errors[first], self.chunks[first])
        return merge_results([r for r in self.results if r is not None])


# ------------------------------------------------------------------------------------------- the farm
class Farm(ABC, Generic[W]):
    """A pool of ``config.workers`` workers behind the :class:`~avatar_station.farm.Evaluator` contract;
    see the module docstring. ``W`` is the backend's handle of one worker.

    ``on_chunk_started(worker_index, pid)`` is called (in the caller's thread) when a worker has begun a
    chunk of the current batch: a hook for monitoring and for tests that kill a worker mid-batch.
    """

    WORKER: ClassVar[str] = "farm worker"
    """What one worker is called in messages (``"farm worker 1 failed to start 3 times"``)."""
    WORKERS: ClassVar[str] = "workers"

    def __init__(
        self, config: FarmConfig, *, on_chunk_started: Callable[[int, int], None] | None = None
    ) -> None:
        if config.workers < 1:
            raise ValueError(
                f"a {type(self).__name__} needs at least one worker (use InProcessEvaluator for none)"
            )
        self.config = config
        self.on_chunk_started = on_chunk_started
        self._slots: list[Slot[W]] = [Slot(i, config.seed + i) for i in range(config.workers)]
        self._lock = threading.Lock()
        self._ids = itertools.count(1)
        self._events: deque[Event] = deque()
        self._run: BatchRun | None = None
        self._closed = False
        self._batches = 0
        self._rollouts = 0
        self._restarts = 0
        ref = weakref.ref(self)
        self._atexit = lambda: _close_ref(ref)
        atexit.register(self._atexit)
        try:
            self._open()
            for slot in self._slots:
                self._start(slot)
            self._await(lambda: all(s.ready for s in self._slots))
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------------ the backend's part
    def _open(self) -> None:
        """Prepare what every worker needs (before the first start); nothing by default."""

    @abstractmethod
    def _launch(self, slot: Slot[W]) -> W:
        """Start a worker for ``slot`` (seed ``slot.seed``); its handle. It reports :class:`Ready` once up.
        May set ``slot.pid`` when it is known at once."""

    @abstractmethod
    def _send_chunk(self, slot: Slot[W], worker: W, job: Job, batch: Batch) -> None:
        """Hand ``batch`` (one chunk) to the worker; it reports :class:`ChunkStarted` (when it begins) and
        :class:`ChunkDone`. :class:`WorkerLost` if it cannot be reached."""

    @abstractmethod
    def _ping(self, slot: Slot[W], worker: W, token: int) -> None:
        """Ask the worker for its state; it answers :class:`Info` with ``token``. :class:`WorkerLost` if it
        cannot be reached."""

    @abstractmethod
    def _wait(self, timeout: float | None) -> list[Event]:
        """Block until the workers have something to report (or ``timeout`` seconds pass: then ``[]``);
        what they reported, oldest first, a worker's death after its last replies. :class:`FarmError` if
        nothing could ever be reported."""

    @abstractmethod
    def _discard(self, slot: Slot[W], worker: W, *, kill: bool) -> str:
        """Make sure the worker is gone (``kill``: at once, it overran a deadline) and release it; a note
        for the log (e.g. its exit code), or ``""``."""

    @abstractmethod
    def _alive(self, slot: Slot[W]) -> bool:
        """Whether the slot's worker is alive, as far as the backend knows without asking it."""

    @abstractmethod
    def _label(self) -> str:
        """The backend as :attr:`FarmHealth.backend` names it."""

    def _shutdown(self) -> None:
        """Stop every worker (``close``); backends may first ask them all to stop, or leave a cluster."""
        for slot in self._slots:
            if slot.worker is not None:
                self._discard(slot, slot.worker, kill=False)
            self._empty(slot)

    def _emit(self, event: Event) -> None:
        """Queue an event the backend knows of without waiting (e.g. a chunk that starts at once)."""
        self._events.append(event)

    # ------------------------------------------------------------------ public
    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def pids(self) -> tuple[int | None, ...]:
        """The workers' process ids, by worker index (on their own hosts)."""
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
            run = BatchRun.of(next(self._ids), batch, len(self._slots))
            self._run = run
            try:
                while not run.finished(self._slots):
                    self._dispatch(run)
                    self._pump()
            finally:
                # An interrupted caller leaves chunks running: their workers stay busy until they answer
                # (the next batch's event loop collects those answers and drops them).
                self._run = None
            self._batches += 1
            self._rollouts += batch.size
        return run.outcome()

    def health(self, timeout: float = HEALTH_TIMEOUT) -> FarmHealth:
        """Ask every worker for its state (replacing dead ones) and report; ``ok`` when every worker
        answered within ``timeout`` seconds. During a running batch, report what is known at once."""
        if self._closed:
            return self._snapshot(ok=False)
        if not self._lock.acquire(blocking=False):
            return self._snapshot(ok=all(self._alive(s) for s in self._slots))
        try:
            self._check_open()
            self._revive()
            token = next(self._ids)
            pinged: set[tuple[int, int]] = set()

            def answered() -> bool:
                for s in self._slots:
                    key = (s.index, s.generation)
                    if s.ready and s.job is None and s.worker is not None and key not in pinged:
                        pinged.add(key)
                        try:
                            self._ping(s, s.worker, token)
                        except WorkerLost as exc:
                            self._died(s, str(exc))
                return all(s.pong == token for s in self._slots)

            try:
                self._await(answered, timeout)
            except (FarmError, TimeoutError) as exc:
                logger.warning("%s health check: %s", self._label(), exc)
            return self._snapshot(ok=all(s.pong == token for s in self._slots))
        finally:
            self._lock.release()

    def close(self) -> None:
        """Stop every worker and release what the backend holds; idempotent."""
        if self._closed:
            return
        locked = self._lock.acquire(timeout=CLOSE_TIMEOUT)
        try:
            self._closed = True
            atexit.unregister(self._atexit)
            self._shutdown()
            self._events.clear()
        finally:
            if locked:
                self._lock.release()
        logger.info("%s closed", type(self).__name__)

    # ------------------------------------------------------------------ workers
    def _start(self, slot: Slot[W]) -> None:
        slot.generation += 1
        slot.ready, slot.job, slot.pong = False, None, -1
        slot.pid = slot.node = None
        slot.scenes, slot.rollouts = (), 0
        slot.deadline = time.monotonic() + self.config.start_timeout
        slot.worker = self._launch(slot)

    @staticmethod
    def _empty(slot: Slot[W]) -> None:
        slot.worker, slot.ready, slot.job, slot.deadline = None, False, None, None

    def _revive(self) -> None:
        """Start workers in slots left empty by failed start-ups (a fresh budget per call)."""
        for slot in self._slots:
            if slot.worker is None:
                slot.start_failures = 0
                self._start(slot)

    def _died(self, slot: Slot[W], why: str, *, kill: bool = False) -> None:
        """Replace a dead (or, ``kill``, overdue) worker and requeue the chunk it held."""
        job, was_ready, pid, node, worker = slot.job, slot.ready, slot.pid, slot.node, slot.worker
        if worker is not None:
            why += self._discard(slot, worker, kill=kill)
        self._empty(slot)
        slot.restarts += 1
        self._restarts += 1
        run = self._run
        where = f"pid {pid}" + (f", node {node}" if node else "")
        logger.warning("%s %d (%s) %s; replacing it", self.WORKER, slot.index, where, why)
        if job is not None and run is not None and job[0] == run.id:
            chunk = job[1]
            if run.attempts[chunk] >= self.config.max_attempts:
                start, stop = run.chunks[chunk]
                run.fatal = run.fatal or FarmError(
                    f"roll-outs {start}..{stop - 1} of the batch were lost with {run.attempts[chunk]} "
                    f"{self.WORKERS} in a row ({why}); giving up"
                )
            else:
                run.pending.appendleft(chunk)
        if self._closed:  # close() ran while a batch was stuck: no replacements
            if run is not None:
                run.fatal = run.fatal or FarmError("the farm was closed during the batch")
            return
        if not was_ready:
            slot.start_failures += 1
            if slot.start_failures >= self.config.max_attempts:
                error = FarmError(
                    f"{self.WORKER} {slot.index} failed to start {slot.start_failures} times ({why})"
                )
                if run is not None:
                    run.fatal = run.fatal or error
                    return
                raise error
        self._start(slot)

    # ------------------------------------------------------------------ the event loop
    def _dispatch(self, run: BatchRun) -> None:
        if run.fatal is not None:
            return
        for slot in self._slots:
            if not run.pending:
                return
            worker = slot.worker
            if slot.ready and slot.job is None and worker is not None:
                chunk = run.pending.popleft()
                start, stop = run.chunks[chunk]
                run.attempts[chunk] += 1
                slot.job = (run.id, chunk)
                slot.deadline = time.monotonic() + self.config.chunk_timeout
                try:
                    self._send_chunk(slot, worker, slot.job, run.batch.chunk(start, stop))
                except WorkerLost as exc:
                    self._died(slot, str(exc))

    def _await(self, done: Callable[[], bool], timeout: float | None = None) -> None:
        """Handle events until ``done()``; ``TimeoutError`` after ``timeout`` seconds."""
        end = None if timeout is None else time.monotonic() + timeout
        while not done():
            if end is not None and time.monotonic() > end:
                raise TimeoutError(f"the farm did not answer within {timeout} s")
            self._pump(end)

    def _pump(self, until: float | None = None) -> None:
        """Handle the queued events, or wait for the next ones (at most until the nearest deadline or
        ``until``); then kill and replace workers past their deadline."""
        if not self._events:
            deadlines = [s.deadline for s in self._slots if s.worker is not None and s.deadline is not None]
            if until is not None:
                deadlines.append(until)
            timeout = None if not deadlines else max(min(deadlines) - time.monotonic(), 0.0)
            self._events.extend(self._wait(timeout))
        while self._events:
            self._handle(self._events.popleft())
        now = time.monotonic()
        for s in self._slots:
            if s.worker is not None and s.deadline is not None and now > s.deadline:
                phase = "on a chunk" if s.ready else "starting"
                self._died(s, f"timed out {phase} and was killed", kill=True)

    def _handle(self, event: Event) -> None:
        slot = self._slots[event.slot]
        if slot.worker is None or event.generation != slot.generation:
            return  # from a worker that has been replaced since
        run = self._run
        if isinstance(event, Ready):
            slot.ready, slot.start_failures = True, 0
            slot.pid = event.pid if event.pid is not None else slot.pid
            slot.node = event.node
            if slot.job is None:
                slot.deadline = None
        elif isinstance(event, Info):
            slot.pong = max(slot.pong, event.token)
            slot.scenes, slot.rollouts = event.scenes, event.rollouts
            slot.pid = event.pid if event.pid is not None else slot.pid
            slot.node = event.node if event.node is not None else slot.node
        elif isinstance(event, ChunkStarted):
            current = run is not None and event.job[0] == run.id and slot.job == event.job
            if current and self.on_chunk_started is not None and slot.pid is not None:
                self.on_chunk_started(slot.index, slot.pid)
        elif isinstance(event, ChunkDone):
            if slot.job != event.job:
                return  # not what this worker was asked for: ignore
            slot.job, slot.deadline = None, None
            if run is None or event.job[0] != run.id:
                return  # a batch abandoned earlier (interrupted caller): drop its late answer
            chunk = event.job[1]
            if event.result is not None:
                run.results[chunk] = event.result
                start, stop = run.chunks[chunk]
                slot.rollouts += stop - start
            else:
                assert event.error is not None
                run.errors[chunk] = (*event.error, slot.index)
        else:
            self._died(slot, event.why)

    # ------------------------------------------------------------------ helpers
    def _check_open(self) -> None:
        if self._closed:
            raise FarmClosedError(f"this {type(self).__name__} is closed; open a new one")

    def _snapshot(self, ok: bool) -> FarmHealth:
        workers = tuple(
            WorkerHealth(
                index=s.index,
                pid=s.pid,
                alive=self._alive(s),
                ready=s.ready,
                busy=s.job is not None,
                restarts=s.restarts,
                seed=s.seed,
                scenes=s.scenes,
                rollouts=s.rollouts,
                node=s.node,
            )
            for s in self._slots
        )
        return FarmHealth(
            ok=ok and not self._closed,
            closed=self._closed,
            backend=self._label(),
            workers=workers,
            batches=self._batches,
            rollouts=self._rollouts,
            restarts=self._restarts,
        )


def _close_ref(ref: weakref.ref[Farm[W]]) -> None:
    farm = ref()
    if farm is not None:
        farm.close()
