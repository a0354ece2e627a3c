"""The evaluator contract: what the learning task asks of a robot farm, and the checks every backend runs.

An :class:`Evaluator` simulates a batch of grasp roll-outs: reach trajectories ``(B, N, 6)`` at step
``dt``, then the grasp of a :class:`~common.sim.GraspTiming`, each roll-out with its own object pose
``(B, 6)``, in the scene of one target object. It answers one :class:`~common.sim.GraspResult` whose rows
are the roll-outs in the order given. Physics is deterministic and a roll-out's outcome does not depend on
the other roll-outs of its batch, so every backend (in-process, a pool of processes, a pool of Ray
actors) returns bit-identical results for the same inputs.

Errors (all raised to the caller of :meth:`Evaluator.evaluate`):

- ``ValueError``: bad input (shapes, NaN, an unknown object), whether found here before dispatch or by a
  worker (a trajectory that leaves the scene);
- :class:`WorkerError`: a worker raised anything else; the pool stays usable;
- :class:`FarmError`: the farm cannot run the batch (workers keep dying on it, or fail to start);
- :class:`FarmClosedError`: the evaluator was used after :meth:`Evaluator.close`.
"""

from __future__ import annotations

import math
import os
import random
import traceback
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from avatar_station.farm.config import SCENE_KINDS
from common.scene import resolve_object
from common.sim import GraspResult, GraspSimulator, GraspTiming

Array = NDArray[np.float64]
RESULT_FIELDS: tuple[str, ...] = tuple(f.name for f in fields(GraspResult))
ErrorReport = tuple[bool, str, str, str]
"""A worker's error: ``(is ValueError, type name, message, remote traceback)``."""
EARLY_STOP_ENV = "MMT_FARM_EARLY_STOP"


class FarmError(RuntimeError):
    """The farm could not run a batch (a worker keeps dying on it, or cannot start)."""


class WorkerError(RuntimeError):
    """A worker raised an exception other than ``ValueError``; the remote traceback is in the notes."""


class FarmClosedError(RuntimeError):
    """The evaluator was used after it was closed."""


@dataclass(frozen=True)
class WorkerHealth:
    """One worker as last seen: its process id, whether it is alive and ready, how often it was replaced,
    its seed, the scenes it holds (``"target/kind"``), the roll-outs it ran since it started, and (Ray)
    the id of the cluster node that hosts it."""

    index: int
    pid: int | None
    alive: bool
    ready: bool
    busy: bool
    restarts: int
    seed: int
    scenes: tuple[str, ...] = ()
    rollouts: int = 0
    node: str | None = None


@dataclass(frozen=True)
class FarmHealth:
    """The farm at a glance: ``ok`` when open and every worker answered (or there are none)."""

    ok: bool
    closed: bool
    backend: str
    workers: tuple[WorkerHealth, ...]
    batches: int
    rollouts: int
    restarts: int

    def to_plain(self) -> dict[str, Any]:
        """Plain data (JSON friendly), e.g. for a health route."""
        d = asdict(self)
        d["workers"] = [{**w, "scenes": list(w["scenes"])} for w in d["workers"]]
        return d


@runtime_checkable
class Evaluator(Protocol):
    """Simulates batches of grasp roll-outs; see the module docstring."""

    def evaluate(
        self,
        target: str,
        trajectories: ArrayLike,
        dt: float,
        timing: GraspTiming,
        object_poses: ArrayLike,
    ) -> GraspResult:
        """Roll-outs ``(B, N, 6)`` at step ``dt`` with the target's pose per roll-out ``(B, 6)``."""
        ...

    def health(self) -> FarmHealth:
        """A snapshot of the evaluator's state (cheap; never blocks on a running batch for long)."""
        ...

    def close(self) -> None:
        """Release processes and simulators; later use raises :class:`FarmClosedError`."""
        ...


@dataclass(frozen=True, eq=False)
class Batch:
    """A validated batch: what travels to the workers."""

    target: str
    trajectories: Array
    dt: float
    timing: GraspTiming
    object_poses: Array

    @property
    def size(self) -> int:
        return int(self.trajectories.shape[0])

    def chunk(self, start: int, stop: int) -> Batch:
        return Batch(
            self.target,
            self.trajectories[start:stop],
            self.dt,
            self.timing,
            self.object_poses[start:stop],
        )


def check_batch(
    target: str, trajectories: ArrayLike, dt: float, timing: GraspTiming, object_poses: ArrayLike
) -> Batch:
    """The inputs of :meth:`Evaluator.evaluate` validated (``ValueError`` naming what is wrong)."""
    if not isinstance(target, str):
        raise ValueError(f"target must be an object name or kind, got {target!r}")
    name = resolve_object(target)
    traj = np.ascontiguousarray(trajectories, dtype=float)
    if traj.ndim != 3 or traj.shape[2] != 6 or traj.shape[0] < 1 or traj.shape[1] < 2:
        raise ValueError(
            f"trajectories must have shape (B, N, 6) with B >= 1 and N >= 2 (x, y, z, roll, pitch, yaw), "
            f"got {traj.shape}"
        )
    if not np.all(np.isfinite(traj)):
        bad = np.argwhere(~np.isfinite(traj))[0]
        raise ValueError(f"trajectories contain NaN or infinite values (roll-out {bad[0]}, step {bad[1]})")
    if not (isinstance(dt, int | float | np.floating) and math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive finite number of seconds, got {dt!r}")
    if not isinstance(timing, GraspTiming):
        raise ValueError(f"timing must be a GraspTiming, got {type(timing).__name__}")
    objs = np.ascontiguousarray(object_poses, dtype=float)
    if objs.shape != (traj.shape[0], 6):
        raise ValueError(
            f"object_poses must have shape ({traj.shape[0]}, 6), one pose per roll-out, got {objs.shape}"
        )
    if not np.all(np.isfinite(objs)):
        raise ValueError("object_poses contain NaN or infinite values")
    return Batch(name, traj, float(dt), timing, objs)


def split(batch_size: int, parts: int) -> list[tuple[int, int]]:
    """Contiguous ``(start, stop)`` chunks of ``batch_size`` rows over at most ``parts`` workers, sizes
    differing by at most one (the first chunks are the larger)."""
    n = max(1, min(parts, batch_size))
    base, extra = divmod(batch_size, n)
    bounds, start = [], 0
    for i in range(n):
        stop = start + base + (1 if i < extra else 0)
        bounds.append((start, stop))
        start = stop
    return bounds


def remote_error(error: tuple[bool, str, str, str, int], chunk: tuple[int, int]) -> Exception:
    """The exception to raise for a worker's error report ``(is_value_error, type name, message, remote
    traceback, worker index)`` on the roll-outs ``chunk`` = ``(start, stop)``: ``ValueError`` for bad
    input found by the worker, :class:`WorkerError` for anything else, the remote traceback as a note."""
    is_value_error, kind, message, remote_traceback, index = error
    where = f"farm worker {index}, roll-outs {chunk[0]}..{chunk[1] - 1}"
    exc: Exception
    if is_value_error:
        exc = ValueError(f"{message} ({where})")
    else:
        exc = WorkerError(f"{kind}: {message} ({where})")
    exc.add_note(f"remote traceback:\n{remote_traceback}")
    return exc


def result_arrays(result: GraspResult) -> dict[str, np.ndarray]:
    """A result as plain arrays (what a worker sends back); optional fields that are ``None`` (the arm
    scene's IK residuals in the floating scene) are left out."""
    out = {}
    for name in RESULT_FIELDS:
        value = getattr(result, name)
        if value is not None:
            out[name] = np.asarray(value)
    return out


def merge_results(parts: Sequence[Mapping[str, np.ndarray]]) -> GraspResult:
    """Chunks' results (in order) joined into one :class:`GraspResult`; an optional field is kept only if
    every chunk has it."""
    joined = {
        name: np.concatenate([p[name] for p in parts])
        for name in RESULT_FIELDS
        if all(name in p for p in parts)
    }
    return GraspResult(**joined)


def build_simulator(target: str, kind: str, nthread: int = 1, target_only: bool = True) -> GraspSimulator:
    """A simulator for ``target`` in a scene of ``kind`` (``SCENE_KINDS``), holding only the target if
    ``target_only``. Its roll-outs stop once their outcome is decided (``common.sim``, "Early stop"): the
    results the farm returns are those of the full roll-outs but for the creep of a resting object.
    ``MMT_FARM_EARLY_STOP=0`` in the environment of the process that starts the farm (its workers inherit
    it) runs every roll-out to its end: what ``bench/sim.py`` times early stop against."""
    SCENE_KINDS.check(kind)  # UnknownName (a ValueError) listing the known kinds
    objects = [target] if target_only else None
    early = os.environ.get(EARLY_STOP_ENV, "1") != "0"
    return GraspSimulator.build(target, nthread=nthread, objects=objects, scene=kind, early_stop=early)


class SimulatorCache:
    """Simulators built on first use and kept, one per target (the scene kind is fixed per cache): a
    worker builds its scene once and reuses it for every batch."""

    def __init__(self, kind: str, nthread: int = 1, target_only: bool = True) -> None:
        self.kind = kind
        self.nthread = nthread
        self.target_only = target_only
        self._sims: dict[str, GraspSimulator] = {}

    @property
    def scenes(self) -> tuple[str, ...]:
        return tuple(f"{t}/{self.kind}" for t in self._sims)

    def run(self, batch: Batch) -> GraspResult:
        sim = self._sims.get(batch.target)
        if sim is None:
            sim = build_simulator(batch.target, self.kind, self.nthread, self.target_only)
            self._sims[batch.target] = sim
        return sim.run(batch.trajectories, batch.dt, batch.timing, batch.object_poses)

    def close(self) -> None:
        for sim in self._sims.values():
            sim.close()
        self._sims.clear()


def seed_worker(seed: int) -> None:
    """Seed anything worker-local (Python's and numpy's global generators) with the worker's own seed."""
    random.seed(seed)
    np.random.seed(seed % 2**32)


def simulate(
    cache: SimulatorCache, batch: Batch
) -> tuple[dict[str, np.ndarray], None] | tuple[None, ErrorReport]:
    """A worker's run of one chunk: ``(result arrays, None)``, or ``(None, report)`` of the exception it
    raised (a worker never raises: it sends the error back to the caller and lives on)."""
    try:
        result = cache.run(batch)
    except Exception as exc:
        return None, (isinstance(exc, ValueError), type(exc).__name__, str(exc), traceback.format_exc())
    return result_arrays(result), None
