"""The Ray farm: one Ray actor per worker behind the :class:`Evaluator` contract, on one host or a cluster.

When one avatar machine's cores are not enough, the farm runs on a Ray cluster (``farm.backend = "ray"``;
install the ``ray`` extra). Each worker is an actor that needs one CPU; actors are placed with Ray's
``SPREAD`` strategy, so a cluster's nodes share them. Like a process worker, actor ``i`` seeds anything
worker-local with ``seed + i`` and builds its scene once per target (on first use) and keeps it.

A batch is cut into contiguous chunks, one per actor, exactly as the process pool cuts it; the results
are joined in order. An actor that dies (``ray.kill``, its process SIGKILLed, its node lost) makes its
chunk's result an error: the actor is replaced (same index, same seed) and the chunk is run again by
whichever actor is ready first, so the batch is bit-identical to an undisturbed run. A chunk that loses
``max_attempts`` actors fails the batch with :class:`FarmError`; one that overruns ``chunk_timeout`` has
its actor killed and is retried like any other; an actor that raises sends the error back and lives on.

Connection (``FarmConfig.ray_address``): ``None`` or ``"local"`` starts a private Ray instance in this
process with ``workers`` CPUs (no dashboard; usage statistics off unless ``RAY_USAGE_STATS_ENABLED`` says
otherwise); ``"auto"`` or ``"host:port"`` joins an existing cluster, of which this host must be a node
(Ray drivers talk to their node's raylet). Ray is one connection per process: farms in one process share
it, and the last farm to close disconnects it if a farm opened it (a connection the application opened
itself is left alone). ``ray`` is imported only here, when such a farm opens, so the rest of the project
works without the extra; without it, :class:`RayFarm` raises :class:`RayUnavailableError`.

The farm is a context manager with an ``atexit`` safety net; a closed farm refuses use with
:class:`FarmClosedError`. One caller at a time (a lock serialises batches; :meth:`RayFarm.health` does not
wait for a running batch).
"""

from __future__ import annotations

import atexit
import contextlib
import logging
import os
import random
import secrets
import signal
import threading
import time
import traceback
import weakref
from collections import deque
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from avatar_station.farm.base import (
    Batch,
    FarmClosedError,
    FarmConfig,
    FarmError,
    FarmHealth,
    SimulatorCache,
    WorkerHealth,
    check_batch,
    merge_results,
    remote_error,
    result_arrays,
    split,
)
from common.sim import GraspResult, GraspTiming

logger = logging.getLogger(__name__)

HEALTH_TIMEOUT = 10.0
NAMESPACE = "mmt-farm"
INSTALL_HINT = "pip install 'mmt[ray]' (or, in a checkout, pip install -e '.[ray]')"


class RayUnavailableError(FarmError):
    """``backend = "ray"`` was asked for but Ray is not installed (the ``ray`` extra)."""


def import_ray() -> ModuleType:
    """The ``ray`` module, or :class:`RayUnavailableError` saying how to install it."""
    try:
        import ray
    except ImportError as exc:
        raise RayUnavailableError(
            f"farm backend 'ray' needs Ray, which is not installed: {INSTALL_HINT}"
        ) from exc
    return ray


# ---------------------------------------------------------------------------------------------- the actor
class FarmActor:
    """What runs in each Ray worker process: a :class:`SimulatorCache` and a roll-out counter.

    Wrapped with ``ray.remote`` when a farm opens (so this module imports without Ray). :meth:`run` never
    raises: an exception travels back as an error report, like a process worker's, and the actor lives on.
    """

    def __init__(self, index: int, seed: int, kind: str, nthread: int, target_only: bool) -> None:
        random.seed(seed)
        np.random.seed(seed % 2**32)
        self.index = index
        self.cache = SimulatorCache(kind, nthread, target_only)
        self.rollouts = 0

    def info(self) -> tuple[int, str, tuple[str, ...], int]:
        """``(pid, node id, scenes, roll-outs run)``: the start-up handshake and the health ping."""
        import ray

        return os.getpid(), ray.get_runtime_context().get_node_id(), self.cache.scenes, self.rollouts

    def run(self, batch: Batch) -> tuple[Any, ...]:
        """``("result", {field: array})`` or ``("error", is_value_error, type name, message, traceback)``."""
        try:
            result = self.cache.run(batch)
        except Exception as exc:  # every error goes back to the caller; the actor lives on
            return (
                "error",
                isinstance(exc, ValueError),
                type(exc).__name__,
                str(exc),
                traceback.format_exc(),
            )
        self.rollouts += batch.size
        return ("result", result_arrays(result))


# ----------------------------------------------------------------------------------------- the connection
_connection_lock = threading.Lock()
_users = 0  # open farms using this process's Ray connection
_owned = False  # whether a farm opened it (and the last one to close must shut it down)
_address: str | None = None  # what the farms connected to ("local" or a cluster address)


def _connect(ray: ModuleType, address: str | None, num_cpus: int) -> None:
    """Join (or start) this process's Ray connection for one more farm."""
    global _users, _owned, _address
    wanted = address or "local"
    with _connection_lock:
        if ray.is_initialized():
            if _users and _address != wanted:
                raise FarmError(
                    f"this process is already connected to Ray ({_address!r}) for another farm; "
                    f"close it before opening one on {wanted!r}"
                )
            if not _users:  # the application opened Ray itself: use it, never shut it down
                _owned, _address = False, wanted
                logger.info("Ray farm: using this process's existing Ray connection")
        else:
            kwargs: dict[str, Any] = {"namespace": NAMESPACE, "configure_logging": False}
            if wanted == "local":
                # A private instance: no dashboard (no HTTP API to secure) and no usage reports sent out.
                os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
                _private_token()
                kwargs.update(address="local", num_cpus=num_cpus, include_dashboard=False)
            else:
                kwargs.update(address=wanted)
            try:
                with _keeping_sigterm_handler():
                    ray.init(**kwargs)
            except Exception as exc:
                raise FarmError(f"cannot connect to Ray at {wanted!r}: {exc}") from exc
            _owned, _address = True, wanted
            logger.info("Ray farm: connected to %s", "a local Ray instance" if wanted == "local" else wanted)
        _users += 1


@contextlib.contextmanager
def _keeping_sigterm_handler() -> Iterator[None]:
    """Put back the SIGTERM handler that ``ray.init`` replaces with its own (``sys.exit``) when called in
    the main thread: the daemon's handler must keep deciding how the process stops (one shutdown event,
    closing the farm on the way out)."""
    main = threading.current_thread() is threading.main_thread()
    previous = signal.getsignal(signal.SIGTERM) if main else None
    try:
        yield
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _private_token() -> None:
    """Give a private local instance a fresh authentication token in this process's environment, unless
    one is configured (``RAY_AUTH_TOKEN``, ``RAY_AUTH_TOKEN_PATH``, Ray's default file
    ``~/.ray/auth_token``) or authentication is off (``RAY_AUTH_MODE=disabled``).

    Ray (≥ 2.52) authenticates every connection to a cluster with a shared token, and a local
    ``ray.init`` would otherwise write a new one to the home directory, which the station's systemd unit
    makes read-only. The instance's processes inherit the token with the environment."""
    if os.environ.get("RAY_AUTH_MODE") == "disabled":
        return
    if os.environ.get("RAY_AUTH_TOKEN") or os.environ.get("RAY_AUTH_TOKEN_PATH"):
        return
    with contextlib.suppress(RuntimeError, OSError):
        if (Path.home() / ".ray" / "auth_token").is_file():
            return
    os.environ["RAY_AUTH_TOKEN"] = secrets.token_hex(32)


def _disconnect(ray: ModuleType) -> None:
    """One farm fewer; the last one shuts down a connection a farm opened."""
    global _users, _owned, _address
    with _connection_lock:
        _users = max(0, _users - 1)
        if _users == 0:
            if _owned and ray.is_initialized():
                ray.shutdown()
            _owned, _address = False, None


# ----------------------------------------------------------------------------------------------- the farm
@dataclass(eq=False)
class _Slot:
    """One worker position: the actor in it, what it is doing, what it last reported."""

    index: int
    seed: int
    actor: Any = None  # ray.actor.ActorHandle
    starting: Any = None  # the info() ref that tells the actor is up, until it answers
    ready: bool = False
    job: tuple[int, int] | None = None  # (batch id, chunk) in flight
    ref: Any = None  # the run() ref of that job
    deadline: float | None = None  # start-up or chunk deadline (monotonic seconds)
    pid: int | None = None
    node: str | None = None
    restarts: int = 0
    start_failures: int = 0
    scenes: tuple[str, ...] = ()
    rollouts: int = 0


@dataclass(eq=False)
class _BatchRun:
    """The bookkeeping of one batch in flight."""

    id: int
    batch: Batch
    chunks: list[tuple[int, int]]
    pending: deque[int]
    results: list[dict[str, np.ndarray] | None]
    attempts: list[int]
    errors: dict[int, tuple[bool, str, str, str, int]] = field(default_factory=dict)
    fatal: FarmError | None = None

    def finished(self, slots: list[_Slot]) -> bool:
        if any(s.job is not None and s.job[0] == self.id for s in slots):
            return False
        if self.fatal is not None:
            return True
        return all(r is not None or i in self.errors for i, r in enumerate(self.results))


class RayFarm:
    """``config.workers`` Ray actors; see the module docstring.

    ``on_chunk_started(worker_index, pid)`` is called (in the caller's thread) when a chunk of the current
    batch has been handed to an actor that is up and idle, so it starts on it at once: a hook for
    monitoring and for tests that kill an actor mid-batch.
    """

    def __init__(
        self,
        config: FarmConfig | None = None,
        *,
        on_chunk_started: Callable[[int, int], None] | None = None,
    ) -> None:
        self.config = config or FarmConfig(workers=2, backend="ray")
        if self.config.workers < 1:
            raise ValueError("a RayFarm needs at least one worker (use InProcessEvaluator for none)")
        self.on_chunk_started = on_chunk_started
        self._ray = import_ray()
        self._slots = [_Slot(i, self.config.seed + i) for i in range(self.config.workers)]
        self._lock = threading.Lock()
        self._ids = 0
        self._run: _BatchRun | None = None
        self._closed = False
        self._connected = False
        self._batches = 0
        self._rollouts = 0
        self._restarts = 0
        ref = weakref.ref(self)
        self._atexit = lambda: _close_ref(ref)
        atexit.register(self._atexit)
        try:
            _connect(self._ray, self.config.ray_address, self.config.workers)
            self._connected = True
            self._actor_class = self._ray.remote(FarmActor)
            cpus = self._ray.cluster_resources().get("CPU", 0.0)
            if cpus < self.config.workers:
                logger.warning(
                    "Ray farm: %d actors need %d CPUs but the cluster has %g now; the rest wait for nodes "
                    "to join (up to start_timeout = %g s)",
                    self.config.workers,
                    self.config.workers,
                    cpus,
                    self.config.start_timeout,
                )
            for slot in self._slots:
                self._start(slot)
            self._await(lambda: all(s.ready for s in self._slots))
        except BaseException:
            self.close()
            raise
        logger.info("Ray farm of %d actors ready on nodes %s", len(self._slots), sorted(set(self.nodes)))

    # ------------------------------------------------------------------ public
    def __enter__(self) -> RayFarm:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def pids(self) -> tuple[int | None, ...]:
        """The actors' process ids, by worker index (on their own nodes)."""
        return tuple(s.pid for s in self._slots)

    @property
    def nodes(self) -> tuple[str | None, ...]:
        """The Ray node id hosting each actor, by worker index."""
        return tuple(s.node for s in self._slots)

    @property
    def actors(self) -> tuple[Any, ...]:
        """The actor handles, by worker index (e.g. for ``ray.kill``)."""
        return tuple(s.actor for s in self._slots)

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
            self._ids += 1
            n = len(chunks)
            run = _BatchRun(self._ids, batch, chunks, deque(range(n)), [None] * n, [0] * n)
            self._run = run
            try:
                while not run.finished(self._slots):
                    self._dispatch(run)
                    self._pump()
            finally:
                # An interrupted caller leaves chunks running: their actors stay busy until those answer
                # (the next batch's event loop collects them and drops the answers).
                self._run = None
            self._batches += 1
            self._rollouts += batch.size
        if run.fatal is not None:
            raise run.fatal
        if run.errors:
            first = min(run.errors)
            raise remote_error(run.errors[first], run.chunks[first])
        return merge_results([r for r in run.results if r is not None])

    def health(self, timeout: float = HEALTH_TIMEOUT) -> FarmHealth:
        """Ask every actor for its state (replacing dead ones) and report; during a running batch, report
        what is known without waiting for it."""
        if self._closed:
            return self._snapshot(ok=False)
        if not self._lock.acquire(blocking=False):
            return self._snapshot(ok=all(s.ready for s in self._slots))
        try:
            self._check_open()
            self._revive()
            end = time.monotonic() + timeout
            answered: set[int] = set()
            for _ in range(self.config.max_attempts):
                pings = {s.actor.info.remote(): s for s in self._slots if s.index not in answered and s.actor}
                if not pings:
                    break
                done, _ = self._ray.wait(
                    list(pings), num_returns=len(pings), timeout=max(end - time.monotonic(), 0.0)
                )
                for ref in done:
                    slot = pings[ref]
                    try:
                        self._note_info(slot, self._ray.get(ref))
                        answered.add(slot.index)
                    except self._ray.exceptions.RayError as exc:
                        self._died(slot, f"did not answer the health check ({type(exc).__name__})")
                if len(answered) == len(self._slots) or time.monotonic() >= end:
                    break
            return self._snapshot(ok=len(answered) == len(self._slots))
        except FarmError as exc:
            logger.warning("Ray farm health check: %s", exc)
            return self._snapshot(ok=False)
        finally:
            self._lock.release()

    def close(self) -> None:
        """Kill every actor and leave the Ray connection (shutting it down if this was its last farm);
        idempotent."""
        if self._closed:
            return
        locked = self._lock.acquire(timeout=5.0)
        try:
            self._closed = True
            atexit.unregister(self._atexit)
            for slot in self._slots:
                self._kill(slot)
            if self._connected:
                self._connected = False
                _disconnect(self._ray)
        finally:
            if locked:
                self._lock.release()
        logger.info("Ray farm closed")

    # ------------------------------------------------------------------ actors
    def _start(self, slot: _Slot) -> None:
        c = self.config
        slot.actor = self._actor_class.options(
            num_cpus=1,
            max_restarts=0,  # the farm replaces dead actors itself, so it knows which chunk to re-run
            scheduling_strategy="SPREAD",
            name=None,
        ).remote(slot.index, slot.seed, c.scene, c.nthread, c.target_only)
        slot.starting = slot.actor.info.remote()
        slot.ready, slot.job, slot.ref = False, None, None
        slot.pid = slot.node = None
        slot.scenes, slot.rollouts = (), 0
        slot.deadline = time.monotonic() + c.start_timeout

    def _kill(self, slot: _Slot) -> None:
        actor = slot.actor
        slot.actor = slot.starting = slot.ref = None
        slot.ready, slot.deadline = False, None
        if actor is not None:
            with contextlib.suppress(Exception):  # already dead, or Ray already shut down
                self._ray.kill(actor, no_restart=True)

    def _revive(self) -> None:
        """Start actors in slots left empty by failed start-ups (a fresh budget per call)."""
        for slot in self._slots:
            if slot.actor is None:
                slot.start_failures = 0
                self._start(slot)

    def _died(self, slot: _Slot, why: str) -> None:
        """Replace a dead (or killed) actor and requeue the chunk it held."""
        job, was_ready, pid = slot.job, slot.ready, slot.pid
        self._kill(slot)
        slot.restarts += 1
        self._restarts += 1
        slot.job = None
        run = self._run
        logger.warning(
            "Ray farm actor %d (pid %s, node %s) %s; replacing it", slot.index, pid, slot.node, why
        )
        if job is not None and run is not None and job[0] == run.id:
            chunk = job[1]
            if run.attempts[chunk] >= self.config.max_attempts:
                start, stop = run.chunks[chunk]
                run.fatal = FarmError(
                    f"roll-outs {start}..{stop - 1} of the batch were lost with {run.attempts[chunk]} "
                    f"actors in a row ({why}); giving up"
                )
            else:
                run.pending.appendleft(chunk)
        if not was_ready:
            slot.start_failures += 1
            if slot.start_failures >= self.config.max_attempts:
                error = FarmError(
                    f"Ray farm actor {slot.index} failed to start {slot.start_failures} times ({why})"
                )
                if run is not None:
                    run.fatal = run.fatal or error
                    return
                raise error
        self._start(slot)

    def _note_info(self, slot: _Slot, info: tuple[int, str, tuple[str, ...], int]) -> None:
        slot.pid, slot.node, scenes, slot.rollouts = info
        slot.scenes = tuple(scenes)
        if not slot.ready:
            slot.ready, slot.starting, slot.start_failures = True, None, 0
            if slot.job is None:
                slot.deadline = None

    # ------------------------------------------------------------------ the event loop
    def _dispatch(self, run: _BatchRun) -> None:
        if run.fatal is not None:
            return
        for slot in self._slots:
            if not run.pending:
                return
            if slot.ready and slot.job is None and slot.actor is not None:
                chunk = run.pending.popleft()
                start, stop = run.chunks[chunk]
                run.attempts[chunk] += 1
                slot.job = (run.id, chunk)
                slot.deadline = time.monotonic() + self.config.chunk_timeout
                slot.ref = slot.actor.run.remote(run.batch.chunk(start, stop))
                if self.on_chunk_started is not None and slot.pid is not None:
                    self.on_chunk_started(slot.index, slot.pid)

    def _await(self, done: Callable[[], bool]) -> None:
        while not done():
            self._pump()

    def _pump(self) -> None:
        """Wait for the next events (a start-up answered, a chunk's result, a deadline) and handle them."""
        owners: dict[Any, _Slot] = {}
        for s in self._slots:
            if s.starting is not None:
                owners[s.starting] = s
            if s.ref is not None:
                owners[s.ref] = s
        if not owners:
            raise FarmError("the Ray farm has no live actors")
        deadlines = [s.deadline for s in self._slots if s.deadline is not None]
        timeout = None if not deadlines else max(min(deadlines) - time.monotonic(), 0.0)
        done, _ = self._ray.wait(list(owners), num_returns=1, timeout=timeout)
        for ref in done:
            slot = owners[ref]
            if ref is slot.starting:
                self._started(slot, ref)
            elif ref is slot.ref:
                self._finished(slot, ref)
        now = time.monotonic()
        for s in self._slots:
            if s.deadline is not None and now > s.deadline and s.actor is not None:
                phase = "on a chunk" if s.ready else "starting"
                self._died(s, f"timed out {phase} and was killed")

    def _started(self, slot: _Slot, ref: Any) -> None:
        try:
            info = self._ray.get(ref)
        except self._ray.exceptions.RayError as exc:
            self._died(slot, f"failed to start ({type(exc).__name__}: {_first_line(exc)})")
            return
        self._note_info(slot, info)

    def _finished(self, slot: _Slot, ref: Any) -> None:
        job, run = slot.job, self._run
        slot.ref = None
        try:
            reply = self._ray.get(ref)
        except self._ray.exceptions.RayTaskError as exc:  # not from run() itself (it catches): a Ray fault
            slot.job, slot.deadline = None, None
            if job is not None and run is not None and job[0] == run.id:
                run.errors[job[1]] = (False, type(exc).__name__, _first_line(exc), str(exc), slot.index)
            return
        except self._ray.exceptions.RayError as exc:  # the actor died (killed, crashed, node lost)
            self._died(slot, f"died ({type(exc).__name__})")
            return
        slot.job, slot.deadline = None, None
        if job is None or run is None or job[0] != run.id:
            return
        chunk = job[1]
        if reply[0] == "result":
            run.results[chunk] = reply[1]
            slot.rollouts += run.chunks[chunk][1] - run.chunks[chunk][0]
        else:
            run.errors[chunk] = (*reply[1:5], slot.index)

    # ------------------------------------------------------------------ helpers
    def _check_open(self) -> None:
        if self._closed:
            raise FarmClosedError("this RayFarm is closed; open a new one")

    def _snapshot(self, ok: bool) -> FarmHealth:
        workers = tuple(
            WorkerHealth(
                index=s.index,
                pid=s.pid,
                alive=s.actor is not None and s.ready,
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
        where = self.config.ray_address or "local"
        return FarmHealth(
            ok=ok and not self._closed,
            closed=self._closed,
            backend=f"ray ({where})",
            workers=workers,
            batches=self._batches,
            rollouts=self._rollouts,
            restarts=self._restarts,
        )


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _close_ref(ref: weakref.ref[RayFarm]) -> None:
    farm = ref()
    if farm is not None:
        farm.close()
