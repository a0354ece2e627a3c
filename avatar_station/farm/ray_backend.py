"""The Ray farm: one Ray actor per worker behind the :class:`Evaluator` contract, on one host or a cluster.

When one avatar machine's cores are not enough, the farm runs on a Ray cluster (``farm.backend = "ray"``;
install the ``ray`` extra). Each worker is an actor that needs one CPU; actors are placed with Ray's
``SPREAD`` strategy, so a cluster's nodes share them. Like a process worker, actor ``i`` seeds anything
worker-local with ``seed + i`` and builds its scene once per target (on first use) and keeps it.

Scheduling (chunks, ordered results, retries on fresh actors, deadlines, health, close) is
:class:`~avatar_station.farm.scheduler.Farm`'s, the same as the process pool's. An actor that dies
(``ray.kill``, its process SIGKILLed, its node lost) makes its pending reply an error: the scheduler
replaces it and runs its chunk again. Actors are created with ``max_restarts=0``: the farm replaces them
itself, so it knows which chunk to re-run.

Connection (``FarmConfig.ray_address``): ``None`` or ``"local"`` starts a private Ray instance in this
process with ``workers`` CPUs (no dashboard; usage statistics off unless ``RAY_USAGE_STATS_ENABLED`` says
otherwise); ``"auto"`` or ``"host:port"`` joins an existing cluster, of which this host must be a node
(Ray drivers talk to their node's raylet). Ray is one connection per process: farms in one process share
it, and the last farm to close disconnects it if a farm opened it (a connection the application opened
itself is left alone). ``ray`` is imported only here, when such a farm opens, so the rest of the project
works without the extra; without it, :class:`RayFarm` raises :class:`RayUnavailableError`.
"""

from __future__ import annotations

import contextlib
import logging
import os
import secrets
import signal
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

from avatar_station.farm.base import Batch, FarmError, SimulatorCache, seed_worker, simulate
from avatar_station.farm.config import FarmConfig
from avatar_station.farm.scheduler import ChunkDone, ChunkStarted, Event, Farm, Info, Job, Lost, Ready, Slot

logger = logging.getLogger(__name__)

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
        seed_worker(seed)
        self.index = index
        self.cache = SimulatorCache(kind, nthread, target_only)
        self.rollouts = 0

    def info(self) -> tuple[int, str, tuple[str, ...], int]:
        """``(pid, node id, scenes, roll-outs run)``: the start-up handshake and the health ping."""
        import ray

        return os.getpid(), ray.get_runtime_context().get_node_id(), self.cache.scenes, self.rollouts

    def run(self, batch: Batch) -> tuple[Any, ...]:
        """``("result", {field: array})`` or ``("error", is_value_error, type name, message, traceback)``."""
        arrays, error = simulate(self.cache, batch)
        if error is not None:
            return ("error", *error)
        self.rollouts += batch.size
        return ("result", arrays)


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
class _Actor:
    """One actor and the replies the farm waits for from it."""

    handle: Any  # ray.actor.ActorHandle
    starting: Any  # the info() ref of the start-up handshake, until it answers
    running: tuple[Any, Job] | None = None  # the run() ref of the chunk in flight, and that chunk
    pings: dict[Any, int] = field(default_factory=dict)  # health info() refs and their tokens


class RayFarm(Farm[_Actor]):
    """``config.workers`` Ray actors; see the module docstring and
    :class:`~avatar_station.farm.scheduler.Farm` (``on_chunk_started`` fires when a chunk has been handed
    to an actor that is up and idle, so it starts on it at once)."""

    WORKER = "Ray farm actor"
    WORKERS = "actors"

    def __init__(
        self,
        config: FarmConfig | None = None,
        *,
        on_chunk_started: Callable[[int, int], None] | None = None,
    ) -> None:
        self._ray = import_ray()
        self._connected = False
        super().__init__(config or FarmConfig(workers=2, backend="ray"), on_chunk_started=on_chunk_started)
        logger.info("Ray farm of %d actors ready on nodes %s", len(self._slots), sorted(map(str, self.nodes)))

    @property
    def nodes(self) -> tuple[str | None, ...]:
        """The Ray node id hosting each actor, by worker index."""
        return tuple(s.node for s in self._slots)

    @property
    def actors(self) -> tuple[Any, ...]:
        """The actor handles, by worker index (e.g. for ``ray.kill``)."""
        return tuple(None if s.worker is None else s.worker.handle for s in self._slots)

    def _open(self) -> None:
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

    def _launch(self, slot: Slot[_Actor]) -> _Actor:
        c = self.config
        handle = self._actor_class.options(
            num_cpus=1,
            max_restarts=0,  # the farm replaces dead actors itself, so it knows which chunk to re-run
            scheduling_strategy="SPREAD",
            name=None,
        ).remote(slot.index, slot.seed, c.scene, c.nthread, c.target_only)
        return _Actor(handle, handle.info.remote())

    def _send_chunk(self, slot: Slot[_Actor], actor: _Actor, job: Job, batch: Batch) -> None:
        actor.running = (actor.handle.run.remote(batch), job)
        self._emit(ChunkStarted(slot.index, slot.generation, job))  # an idle actor starts it at once

    def _ping(self, slot: Slot[_Actor], actor: _Actor, token: int) -> None:
        actor.pings[actor.handle.info.remote()] = token

    def _wait(self, timeout: float | None) -> list[Event]:
        owners: dict[Any, tuple[Slot[_Actor], _Actor]] = {}
        for s in self._slots:
            if (actor := s.worker) is None:
                continue
            refs = [actor.starting, *actor.pings, actor.running[0] if actor.running else None]
            owners.update({ref: (s, actor) for ref in refs if ref is not None})
        if not owners:
            raise FarmError("the Ray farm has no live actors")
        done, _ = self._ray.wait(list(owners), num_returns=1, timeout=timeout)
        return [self._reply(*owners[ref], ref) for ref in done]

    def _reply(self, slot: Slot[_Actor], actor: _Actor, ref: Any) -> Event:
        """What the finished ``ref`` (a start-up, a health ping or a chunk) tells."""
        i, g, errors = slot.index, slot.generation, self._ray.exceptions
        if ref is actor.starting:
            actor.starting = None
            try:
                pid, node, _, _ = self._ray.get(ref)
            except errors.RayError as exc:
                return Lost(i, g, f"failed to start ({type(exc).__name__}: {_first_line(exc)})")
            return Ready(i, g, pid, node)
        if ref in actor.pings:
            token = actor.pings.pop(ref)
            try:
                pid, node, scenes, rollouts = self._ray.get(ref)
            except errors.RayError as exc:
                return Lost(i, g, f"did not answer the health check ({type(exc).__name__})")
            return Info(i, g, token, tuple(scenes), rollouts, pid, node)
        assert actor.running is not None and actor.running[0] is ref
        job, actor.running = actor.running[1], None
        try:
            reply = self._ray.get(ref)
        except errors.RayTaskError as exc:  # not from run() itself (it catches): a Ray fault
            return ChunkDone(i, g, job, error=(False, type(exc).__name__, _first_line(exc), str(exc)))
        except errors.RayError as exc:  # the actor died (killed, crashed, node lost)
            return Lost(i, g, f"died ({type(exc).__name__})")
        if reply[0] == "result":
            return ChunkDone(i, g, job, result=reply[1])
        return ChunkDone(i, g, job, error=(bool(reply[1]), str(reply[2]), str(reply[3]), str(reply[4])))

    def _discard(self, slot: Slot[_Actor], actor: _Actor, *, kill: bool) -> str:
        with contextlib.suppress(Exception):  # already dead, or Ray already shut down
            self._ray.kill(actor.handle, no_restart=True)
        return ""

    def _alive(self, slot: Slot[_Actor]) -> bool:
        return slot.worker is not None and slot.ready

    def _label(self) -> str:
        return f"ray ({self.config.ray_address or 'local'})"

    def _shutdown(self) -> None:
        super()._shutdown()
        if self._connected:
            self._connected = False
            _disconnect(self._ray)


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__
