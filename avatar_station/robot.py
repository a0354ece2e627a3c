"""The robot interface the avatar pipeline talks to, and the simulated remote world behind it.

:class:`RobotInterface` is what a hardware driver would implement: where the hand is, where the vision
system sees the objects, and executing a checked trajectory. :class:`SimulatedRobot` stands in for the
robot and its world here (docs/architecture.md#what-knows-the-truth):

- the **true** object poses are the scene's resting poses (its defaults). When a job begins, its target
  object moves from *its resting pose* by the configured ``shift`` (and ``shift_yaw``) — the object
  "moved during the delay" — and when the job ends every object is put back to rest. So every job meets
  the same world whatever earlier jobs sent: the pose a job *claims* for the object (its demonstration's
  ``object_pose``) never moves the simulated world, a bad job cannot poison the next one, and shifts do
  not add up from job to job. The world does not drift; a drift would have to be configured, and there
  is no such setting (``WorldSettings``);
- **perception** reports the true pose plus a fixed horizontal error of ``perception_error`` metres in a
  direction drawn once from ``perception_seed`` (the paper's uncertainty magnitude), plus optional fresh
  noise at every look; it states the spread ``uncertainty`` and, because most of its error persists
  between looks, a correlation (:data:`PERSISTENT`, less when fresh noise is configured);
- **execution** simulates the deployed trajectory in the true world, on the configured scene (the floating
  hand, or the arm whose reach and joint limits bite), and reports the grasp outcome with the sensor
  record; an execution that did not grasp leaves the object where it pushed it (upright: the pose is
  x, y and yaw) until the job ends, as a real table would.

A job of several steps (docs/architecture.md#tasks-of-several-steps) begins a **task world** instead
(:meth:`SimulatedRobot.begin_task`): every body the task names at rest, its first support (the pad, or
the tower's base cube) moved by ``shift``/``shift_yaw``, held as one full physics state
(:class:`common.sequence.TaskWorld`) that every step (:meth:`SimulatedRobot.execute_step`) continues from:
the carried object stays in the hand, a placed cube stays where it was put, and the hand starts each step
where the last one left it. Perception sees those bodies where the task world has them, with the same
fixed error.

Being a simulation it can also say what would have happened (:meth:`SimulatedRobot.dry_run`) and what
the true pose is (:meth:`SimulatedRobot.true_pose`); neither is part of the interface, and the avatar's
pipeline uses neither (docs/architecture.md#what-knows-the-truth: only the robot knows where the object truly
is).
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from avatar_station.config import WorldSettings
from avatar_station.evidence import SensorRecord
from common import frames
from common.scene import DEFAULT_HAND_POSE, OBJECTS, PADS, body_spec, resolve_object
from common.sequence import Step, StepTiming, TaskWorld
from common.sim import GraspResult, GraspSimulator, GraspTiming

Array = NDArray[np.float64]
PERSISTENT = 0.9
"""The correlation between looks the simulated driver states for its fixed error (below 1: a driver does
not know its error is exactly fixed)."""
TIPPED = 0.5  # rad: an object whose roll or pitch ends beyond this fell over; its yaw is left as it was


@dataclass(frozen=True, eq=False)
class Perception:
    """What the vision system reports about one object: its pose ``(6,)`` and the spread the driver states
    for it (standard deviations of the horizontal position, metres per axis, and of the yaw, radians), and
    ``correlation`` in [0, 1): how much of the error persists from one look to the next (a calibration
    offset). The avatar's belief starts from exactly this (``avatar_station.belief``)."""

    pose: Array
    position_std: float
    yaw_std: float = 0.0
    correlation: float = 0.0

    def __post_init__(self) -> None:
        pose = np.array(self.pose, dtype=float)
        if pose.shape != (6,) or not np.all(np.isfinite(pose)):
            raise ValueError(f"a perceived pose must be 6 finite numbers, got {self.pose!r}")
        for name in ("position_std", "yaw_std"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ValueError(f"perception {name} must be a non-negative finite number, got {value!r}")
        if not (isinstance(self.correlation, int | float) and 0.0 <= self.correlation < 1.0):
            raise ValueError(f"perception correlation must be in [0, 1), got {self.correlation!r}")
        pose.flags.writeable = False
        object.__setattr__(self, "pose", pose)


@dataclass(frozen=True)
class Deployment:
    """What the robot did with a trajectory: the outcome as the robot can observe it, and the sensor
    record of the execution (``None`` from a driver that records nothing) that evidence is drawn from."""

    success: bool
    fingers: int
    lift: float
    max_table_force: float
    detail: dict[str, object]
    record: SensorRecord | None = None

    @classmethod
    def from_result(cls, result: GraspResult, record: SensorRecord | None = None) -> Deployment:
        row = result.row(0)
        return cls(
            success=bool(row["success"]),
            fingers=int(row["fingers"]),  # type: ignore[call-overload]
            lift=float(row["lift"]),  # type: ignore[arg-type]
            max_table_force=float(row["max_table_force"]),  # type: ignore[arg-type]
            detail=row,
            record=record,
        )


@dataclass(frozen=True)
class StepCommand:
    """One step of a task for the robot to execute: its ``kind`` (``grasp`` or ``place``), the object the
    hand closes on or carries, the support it is put on (a place), the trajectory ``(N, 6)`` at ``dt``, what
    follows it (``timing``) and, for a place, how long to wait before judging it (``dwell``)."""

    kind: str
    obj: str
    support: str | None
    trajectory: Array
    dt: float
    timing: StepTiming
    dwell: float

    def step(self) -> Step:
        return Step(self.kind, self.obj, self.timing, self.support, dwell=self.dwell)  # type: ignore[arg-type]


@dataclass(frozen=True)
class StepDeployment:
    """What the robot did with one step: whether it succeeded as the robot judges it (``docs/algorithms.md``,
    "Several steps"), the quantities it measured, and where the hand is now (the next step starts there)."""

    success: bool
    metrics: dict[str, float]
    hand: Array


class RobotInterface(Protocol):
    """The remote robot as the pipeline sees it."""

    def hand_pose(self) -> Array:
        """The tool point's pose now (where a decoded trajectory starts)."""
        ...

    def begin_job(self, target: str, demo_pose: ArrayLike) -> None:
        """A job for ``target`` arrived (a simulated world may move the object here; ``demo_pose`` is the
        pose the job claims, for a driver's information, never where the world puts anything)."""
        ...

    def end_job(self) -> None:
        """The running job is over, whatever its outcome (a simulated world resets here)."""
        ...

    def perceive(self, target: str) -> Perception:
        """The object's pose as the vision system reports it now, with its stated uncertainty."""
        ...

    def world_state(self) -> dict[str, Array]:
        """Every known object's perceived pose (for the WorldState on the downlink)."""
        ...

    def execute(self, reach: Array, dt: float, timing: GraspTiming, target: str) -> Deployment:
        """Run a checked reach trajectory ``(N, 6)`` and the grasp; report what happened and the sensor
        record of it."""
        ...

    def close(self) -> None: ...


class TaskRobot(Protocol):
    """A robot that executes tasks of several steps, its world persisting between them."""

    def begin_task(self, bodies: list[str], support: str) -> None:
        """A task on ``bodies`` begins (a simulated world moves ``support`` here)."""
        ...

    def execute_step(self, command: StepCommand) -> StepDeployment:
        """Run one checked step from where the world and the hand are now."""
        ...


class SimulatedRobot:
    """The simulated remote world (see the module docstring). Thread-safe."""

    def __init__(self, settings: WorldSettings) -> None:
        self.settings = settings
        self._lock = threading.Lock()
        self._rest = {name: spec.default_pose.copy() for name, spec in OBJECTS.items()}
        self._true = {name: pose.copy() for name, pose in self._rest.items()}
        angle = float(np.random.default_rng(settings.perception_seed).uniform(0.0, 2.0 * math.pi))
        self.error_direction = angle
        self._error = settings.perception_error * np.array([math.cos(angle), math.sin(angle)])
        self._noise_rng = np.random.default_rng([settings.perception_seed, 1])
        self._sims: dict[str, GraspSimulator] = {}
        self._task: _TaskState | None = None
        self._task_worlds: dict[tuple[str, ...], TaskWorld] = {}

    # ------------------------------------------------------------------ the world
    def hand_pose(self) -> Array:
        with self._lock:
            task = self._task
            return DEFAULT_HAND_POSE.copy() if task is None else task.hand.copy()

    def begin_job(self, target: str, demo_pose: ArrayLike) -> None:
        """Every object at rest, then ``target`` moved from its resting pose by ``shift``/``shift_yaw``.
        ``demo_pose`` is ignored on purpose (module docstring): a job's input never moves the world."""
        name = resolve_object(target)
        pose = self._rest[name].copy()
        pose[:2] += np.asarray(self.settings.shift, dtype=float)
        pose[5] += self.settings.shift_yaw
        with self._lock:
            self._task = None
            self._true = {n: p.copy() for n, p in self._rest.items()}
            self._true[name] = pose

    def begin_task(self, bodies: list[str], support: str) -> None:
        """A task world (module docstring): ``bodies`` (objects and pads) at rest, ``support`` (one of
        them) moved from rest by ``shift``/``shift_yaw``, the hand where demonstrations start."""
        if self.settings.scene != "floating":
            raise ValueError(
                f"tasks of several steps run in the floating scene only, not {self.settings.scene!r}"
            )
        names = tuple(dict.fromkeys(bodies))
        for n in names:
            body_spec(n)
        if support not in names:
            raise ValueError(f"the task's support {support!r} is not one of its bodies {names}")
        objects = tuple(n for n in names if n in OBJECTS)
        pads = tuple(n for n in names if n in PADS)
        poses = {n: body_spec(n).default_pose.copy() for n in names}
        poses[support][:2] += np.asarray(self.settings.shift, dtype=float)
        poses[support][5] += self.settings.shift_yaw
        with self._lock:
            key = (*objects, "|", *pads)
            world = self._task_worlds.get(key)
            if world is None:
                world = self._task_worlds[key] = TaskWorld(objects, pads)
            state = world.initial_state(DEFAULT_HAND_POSE, poses)
            self._task = _TaskState(world, state, DEFAULT_HAND_POSE.copy())
            self._true = {n: p.copy() for n, p in self._rest.items()}

    def execute_step(self, command: StepCommand) -> StepDeployment:
        """One step in the task world from its state now; the world keeps what the step did (module
        docstring). A step whose bodies the task does not hold is refused (``ValueError``)."""
        with self._lock:
            task = self._task
        if task is None:
            raise ValueError("no task has begun: a step is executed within a task (begin_task)")
        step = command.step()
        batch = task.world.run(
            step, np.asarray(command.trajectory, dtype=float)[None], command.dt, task.state, keep_states=True
        )
        assert batch.final_states is not None
        row = batch.row(0)
        with self._lock:
            task.state = batch.final_states[0].copy()
            task.hand = batch.end_poses[0].copy()
            hand = task.hand.copy()
        metrics = {k: float(v) for k, v in row.items() if k != "success"}
        return StepDeployment(bool(row["success"]), metrics, hand)

    def end_job(self) -> None:
        """Every object back to its resting pose (and no task world)."""
        with self._lock:
            self._task = None
            self._true = {n: p.copy() for n, p in self._rest.items()}

    @property
    def task_bodies(self) -> tuple[str, ...]:
        """The bodies of the task world now (none outside a task)."""
        with self._lock:
            return () if self._task is None else self._task.world.bodies

    def true_pose(self, target: str) -> Array:
        with self._lock:
            task = self._task
            if task is not None and target in task.world.bodies:
                return task.world.body_poses(task.state)[target].copy()
            return self._true[resolve_object(target)].copy()

    def perceive(self, target: str) -> Perception:
        pose = self.true_pose(target)
        pose[:2] += self._error
        noise = self.settings.perception_noise
        if noise > 0:
            with self._lock:
                pose[:2] += self._noise_rng.normal(0.0, noise, 2)
        sigma = self.settings.uncertainty
        rho = min(PERSISTENT, sigma**2 / (sigma**2 + noise**2))  # the fixed error's share
        return Perception(pose=pose, position_std=sigma, correlation=rho)

    def world_state(self) -> dict[str, Array]:
        names = dict.fromkeys([*OBJECTS, *self.task_bodies])
        return {name: np.array(self.perceive(name).pose) for name in names}

    # ------------------------------------------------------------------ acting
    def execute(self, reach: Array, dt: float, timing: GraspTiming, target: str) -> Deployment:
        """:meth:`dry_run`, and a failed execution leaves the object where it ended (module docstring)."""
        name = resolve_object(target)
        sim = self._simulator(name)
        result = sim.run(np.asarray(reach, dtype=float)[None], dt, timing, self.true_pose(name)[None])
        if not bool(result.success[0]):
            roll, pitch, yaw = (float(v) for v in frames.quat_to_euler(result.object_end_quat[0]))
            with self._lock:
                pose = self._true[name]
                pose[:2] = result.object_end[0, :2]
                if abs(roll) <= TIPPED and abs(pitch) <= TIPPED:
                    pose[5] = yaw
        return Deployment.from_result(result, SensorRecord.from_result(result))

    def dry_run(self, reach: Array, dt: float, timing: GraspTiming, target: str) -> Deployment:
        """What executing ``reach`` would do in the true world (the simulation can tell), with the sensor
        record the robot would report."""
        name = resolve_object(target)
        sim = self._simulator(name)
        result = sim.run(np.asarray(reach, dtype=float)[None], dt, timing, self.true_pose(name)[None])
        return Deployment.from_result(result, SensorRecord.from_result(result))

    def _simulator(self, name: str) -> GraspSimulator:
        with self._lock:
            sim = self._sims.get(name)
            if sim is None:
                sim = GraspSimulator.build(name, 1, scene=self.settings.scene)
                self._sims[name] = sim
            return sim

    def close(self) -> None:
        with self._lock:
            for sim in self._sims.values():
                sim.close()
            self._sims.clear()
            for world in self._task_worlds.values():
                world.close()
            self._task_worlds.clear()
            self._task = None


@dataclass(eq=False)
class _TaskState:
    """The task world of a running task: its scenes, its full physics state now, the hand's pose."""

    world: TaskWorld
    state: Array
    hand: Array
