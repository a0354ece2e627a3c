"""Steps from a demonstration: cut where the grip changes, find each step's reference object, encode.

Any demonstration (the scripted operator's, a file, a recording of the device stream) is one continuous
motion with a grip channel. :func:`grip_changes` finds where the hand closes and opens: a change is a
crossing of the grip's midpoint with hysteresis (up through ``CLOSE_LEVEL``, down through
``OPEN_LEVEL``), and it spans from the last sample still within ``LEVEL_TOLERANCE`` of the level before
to the first within it of the level after (for a single grasp exactly the samples
``common.scripted_operator.split_demo`` cuts at). :func:`cut_steps` turns the changes into steps
(docs/architecture.md#tasks-of-several-steps):

- a **grasp** step ends where the hand starts to close; its reference is the object the hand closes on,
  found from the demonstration's geometry: the scene body whose footprint holds the tool point
  horizontally with the tool point between its bottom and its top;
- a **place** step ends where the hand starts to open; its reference is the support: the topmost body
  other than the carried object under the hand (its footprint holds the tool point) whose top is below
  the palm (``common.scene.PALM_HEIGHT`` above the tool point: nothing the hand holds reaches higher) and
  at most ``RELEASE_DROP`` below the tool point. Where the object sits in the closed hand is not known
  here (this hand scoops a cube up against its palm as it closes; a person's grasp may differ), so the
  support is found from the hand, not from the object's bottom. After the place, the carried object
  stands on its support's top, upright, under the tool point, turned as the hand turned since the grasp:
  a later step refers to it there (the tower's last place goes on the cube the first one placed).

A step's trajectory is the motion from where the step before it finished rising to where its own grip
change starts; with or after the change comes a vertical rise (the lift, or the withdrawal) and, for the
last step, a wait, measured from the height channel as ``common.scripted_operator.measure_lift`` does
(:class:`common.sequence.StepTiming`). The rise of a step followed by another ends where the hand starts
to move sideways (``RISE_SIDEWAYS``). Each step's trajectory is encoded as six DMPs, with its reference
object and that object's pose when the step was demonstrated: :func:`encode_task` builds the JobRequest.

Bad demonstrations are refused with a :class:`TaskError` whose ``reason`` says why (the input station's
API answers 422 with it); the same rules hold again on the wire (``common.messages.task_problem``), so
the avatar refuses a bad task that crossed the link anyway.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import ValidationError

from common import dmp, frames, keys
from common.messages import (
    MAX_DURATION,
    MAX_TASK_STEPS,
    DmpSpec,
    GraspTiming,
    JobRequest,
    StepTiming,
    TaskSettings,
    TaskStep,
    task_problem,
)
from common.scene import OBJECTS, PALM_HEIGHT, body_spec, support_top
from common.scripted_operator import Demonstration, measure_lift
from common.sequence import StepTiming as SimStepTiming
from common.vocabulary import SCENE_OBJECTS, TASKS
from input_station.demo_files import DemoFormatError, encode_job

Array = NDArray[np.float64]
CLOSE_LEVEL = 0.6  # the grip rising through this is a close …
OPEN_LEVEL = 0.4  # … and falling through this an open (hysteresis: a trembling grip is one change)
LEVEL_TOLERANCE = 0.01  # a change spans from the last sample this close to the level before …
RELEASE_DROP = 0.10  # m: a support's top is at most this far below the tool point when the hand opens
FOOTPRINT_MARGIN = 0.01  # m: beyond a body's half extents that still counts as over it
RISE_SIDEWAYS = 0.01  # m: a rise ends where the hand has moved this far sideways
MIN_RISE = 0.01  # m: a step's rise must be at least this (a grasp lifts, a place withdraws)
STEP_KINDS_BY_CHANGE: dict[str, Literal["grasp", "place"]] = {"close": "grasp", "open": "place"}


class TaskError(DemoFormatError):
    """A demonstration that cannot be a task. ``reason`` is machine-readable: ``no_grip_change``,
    ``open_before_close``, ``unknown_reference``, ``too_many_steps``, ``no_rise``, ``too_short``,
    ``too_long``, ``task_mismatch``, ``bad_task``."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


@dataclass(frozen=True)
class GripChange:
    """The hand closing or opening: from sample ``start`` (the last at the old level) to ``end`` (the
    first at the new one)."""

    kind: Literal["close", "open"]
    start: int
    end: int


@dataclass(frozen=True, eq=False)
class DemoStep:
    """One step cut from a demonstration: its kind, the object the hand closes on or carries, its reference
    object (that object for a grasp, the support for a place) and the reference's pose when the step was
    demonstrated, its trajectory (``times`` from 0, ``poses``) and what it does after it."""

    kind: Literal["grasp", "place"]
    obj: str
    reference: str
    reference_pose: Array
    times: Array
    poses: Array
    timing: SimStepTiming

    @property
    def duration(self) -> float:
        return float(self.times[-1])


def grip_changes(grip: ArrayLike) -> list[GripChange]:
    """Where the grip channel closes and opens (module docstring), in order."""
    g = np.asarray(grip, dtype=float)
    crossings: list[tuple[Literal["close", "open"], int]] = []
    closed = bool(g[0] >= CLOSE_LEVEL)
    for i in range(1, g.shape[0]):
        if not closed and g[i] >= CLOSE_LEVEL:
            crossings.append(("close", i))
            closed = True
        elif closed and g[i] <= OPEN_LEVEL:
            crossings.append(("open", i))
            closed = False
    changes: list[GripChange] = []
    begin = 0
    for k, (kind, c) in enumerate(crossings):
        stop = crossings[k + 1][1] if k + 1 < len(crossings) else g.shape[0]
        before = float(g[begin])
        after = float(g[c:stop].max() if kind == "close" else g[c:stop].min())
        near_before = np.flatnonzero(np.abs(g[begin:c] - before) <= LEVEL_TOLERANCE)
        start = begin + int(near_before[-1]) if near_before.size else max(c - 1, begin)
        near_after = np.flatnonzero(np.abs(g[c:stop] - after) <= LEVEL_TOLERANCE)
        end = c + int(near_after[0])
        changes.append(GripChange(kind, start, end))
        begin = end
    return changes


def cut_steps(demo: Demonstration, poses: Mapping[str, ArrayLike]) -> list[DemoStep]:
    """The steps of ``demo`` (module docstring), given every scene body's pose when it was recorded
    (``poses``: name → pose, the input station's local model; bodies that are not named are not there).
    :class:`TaskError` when the demonstration cannot be a task."""
    world = {name: _pose(name, p) for name, p in poses.items()}
    for name in world:
        if name not in SCENE_OBJECTS:
            raise TaskError(
                "unknown_reference", f"the scene names {name!r}, which is not a known scene object"
            )
    changes = grip_changes(demo.grip)
    if not changes:
        raise TaskError("no_grip_change", "the demonstration never closes or opens the hand (no grip change)")
    if changes[0].kind == "open":
        raise TaskError(
            "open_before_close",
            "the demonstration opens the hand before it ever closed it (nothing to place)",
        )
    if len(changes) > MAX_TASK_STEPS:
        raise TaskError(
            "too_many_steps",
            f"the demonstration has {len(changes)} grip changes; a task has at most {MAX_TASK_STEPS}",
        )
    t = demo.times - demo.times[0]
    steps: list[DemoStep] = []
    begin = 0
    held: tuple[str, Array] | None = None  # the carried object and its pose in the hand's frame
    for k, change in enumerate(changes):
        last = k + 1 == len(changes)
        stop = changes[k + 1].start if not last else t.shape[0] - 1
        kind = STEP_KINDS_BY_CHANGE[change.kind]
        hand = demo.poses[change.start]
        if kind == "grasp":
            obj = _grasped(world, hand, k + 1)
            reference, reference_pose = obj, world[obj].copy()
            held = (obj, _relative(hand, world[obj]))
        else:
            assert held is not None
            obj, in_hand = held
            support = _support(world, obj, hand, k + 1)
            reference, reference_pose = support, world[support].copy()
            world[obj] = _rested(obj, _absolute(hand, in_hand), hand, support, world[support])
            held = None
        timing, resume = _after(t, demo.poses, change, stop, last, kind, k + 1)
        if change.start - begin + 1 < dmp.MIN_SAMPLES:
            raise TaskError(
                "too_short",
                f"step {k + 1} ({kind}) moves for only {change.start - begin + 1} samples before the grip",
            )
        seg_t = t[begin : change.start + 1] - t[begin]
        if seg_t[-1] > MAX_DURATION:
            raise TaskError(
                "too_long", f"step {k + 1} ({kind}) lasts {seg_t[-1]:.0f} s, more than {MAX_DURATION:.0f} s"
            )
        steps.append(
            DemoStep(
                kind,
                obj,
                reference,
                reference_pose,
                seg_t,
                demo.poses[begin : change.start + 1].copy(),
                timing,
            )
        )
        begin = resume
    return steps


def task_kind_of(steps: Sequence[DemoStep]) -> str:
    """The registered task (``common.vocabulary.TASKS``) whose steps these are, or :class:`TaskError`."""
    kinds = tuple(s.kind for s in steps)
    for entry in TASKS:
        if entry.steps == kinds and (not entry.stacks or _stacked(steps)):
            return entry.name
    names = ", ".join(f"{e.name} ({' → '.join(e.steps)})" for e in TASKS)
    raise TaskError(
        "task_mismatch", f"no task has the steps {' → '.join(kinds)} as demonstrated (known: {names})"
    )


def encode_task(
    demo: Demonstration,
    poses: Mapping[str, ArrayLike],
    *,
    task_kind: str | None = None,
    task: TaskSettings | None = None,
    n_basis: int = 50,
    job_id: str | None = None,
    created_at: float | None = None,
) -> JobRequest:
    """The JobRequest of a demonstrated task: the steps cut (:func:`cut_steps`), each encoded as six DMPs.
    ``task_kind`` is checked against the steps (default: the task they make, :func:`task_kind_of`).
    The pure function the input station's API calls; :class:`TaskError` (a ``DemoFormatError``) for a
    demonstration that cannot be that task."""
    steps = cut_steps(demo, poses)
    found = task_kind_of(steps)
    if task_kind is not None:
        if task_kind not in TASKS:
            raise TaskError(
                "task_mismatch", f"unknown task {task_kind!r} (known: {', '.join(TASKS.names())})"
            )
        if task_kind != found:
            raise TaskError("task_mismatch", f"the demonstration is a {found} task, not a {task_kind}")
    first, rest = steps[0], steps[1:]
    if not rest:  # a single grasp is encoded as it always was (schema version 1's fields only)
        return encode_job(
            demo,
            OBJECTS[first.obj].kind,
            first.reference_pose,
            task=task,
            n_basis=n_basis,
            job_id=job_id,
            created_at=created_at,
        )
    encoded = [_encode(s, i + 1, n_basis) for i, s in enumerate(steps)]
    fields: dict[str, Any] = {
        "job_id": job_id or keys.new_job_id(),
        "created_at": time.time() if created_at is None else created_at,
        "dmp": encoded[0],
        "object_kind": OBJECTS[first.obj].kind,
        "object_pose": first.reference_pose,
        "grasp": GraspTiming.from_sim(first.timing.to_grasp()),
        "task": task or TaskSettings(),
    }
    fields |= {
        "task_kind": found,
        "object_name": first.obj,
        "then": tuple(
            TaskStep(
                kind=s.kind,
                reference=s.reference,
                reference_pose=s.reference_pose,
                dmp=spec,
                timing=StepTiming.from_sim(s.timing),
            )
            for s, spec in zip(rest, encoded[1:], strict=True)
        ),
    }
    problem = task_problem(JobRequest.model_construct(**fields))
    if problem is not None:
        raise TaskError("bad_task", problem)
    try:
        return JobRequest(**fields)
    except ValidationError as exc:
        raise TaskError("bad_task", f"the task cannot be sent: {exc}") from None


# ---------------------------------------------------------------------------------------------- geometry
def _grasped(world: Mapping[str, Array], hand: Array, index: int) -> str:
    """The object the hand closes on at tool pose ``hand`` (its footprint holds the tool point)."""
    found = [
        n
        for n, p in world.items()
        if SCENE_OBJECTS[n].graspable and _over(n, p, hand[:3]) and _between(n, p, hand[2])
    ]
    if not found:
        x, y, z = (float(v) for v in hand[:3])
        raise TaskError(
            "unknown_reference",
            f"step {index} (grasp): the hand closes at ({x:.3f}, {y:.3f}, {z:.3f}) m, on no object there",
        )
    return min(found, key=lambda n: float(np.linalg.norm(world[n][:2] - hand[:2])))


def _support(world: Mapping[str, Array], obj: str, hand: Array, index: int) -> str:
    """The body ``obj`` is put on when the hand opens at tool pose ``hand`` (module docstring)."""
    tops = {n: float(support_top(n, p)[2]) for n, p in world.items() if n != obj and _over(n, p, hand[:3])}
    found = {n: z for n, z in tops.items() if hand[2] - RELEASE_DROP <= z <= hand[2] + PALM_HEIGHT}
    if not found:
        x, y, z = (float(v) for v in hand[:3])
        raise TaskError(
            "unknown_reference",
            f"step {index} (place): the hand opens at ({x:.3f}, {y:.3f}, {z:.3f}) m over no object or pad "
            f"to put {obj} on",
        )
    return max(found, key=lambda n: found[n])


def _over(name: str, pose: Array, point: Array) -> bool:
    """Whether ``point`` lies over the footprint of body ``name`` at ``pose`` (in its own frame)."""
    local = frames.euler_to_matrix(pose[3:6]).T @ (np.asarray(point[:3], dtype=float) - pose[:3])
    spec = body_spec(name)
    if spec.shape == "cylinder":
        return bool(np.hypot(local[0], local[1]) <= spec.size[0] + FOOTPRINT_MARGIN)
    return bool(
        abs(local[0]) <= spec.size[0] + FOOTPRINT_MARGIN and abs(local[1]) <= spec.size[1] + FOOTPRINT_MARGIN
    )


def _between(name: str, pose: Array, z: float) -> bool:
    """Whether height ``z`` lies between the bottom and the top of body ``name`` at ``pose``."""
    half = body_spec(name).half_height
    return bool(pose[2] - half - FOOTPRINT_MARGIN <= z <= pose[2] + half + FOOTPRINT_MARGIN)


def _relative(hand: Array, pose: Array) -> Array:
    """``pose`` in the hand's frame (the carried object's place in the hand)."""
    return np.linalg.inv(frames.pose_to_matrix(hand)) @ frames.pose_to_matrix(pose)


def _absolute(hand: Array, in_hand: Array) -> Array:
    return frames.matrix_to_pose(frames.pose_to_matrix(hand) @ in_hand)


def _rested(obj: str, carried: Array, hand: Array, support: str, support_pose: Array) -> Array:
    """Where ``obj`` stands once let go over ``support`` by the hand at ``hand``: on the support's top,
    upright, under the tool point, with the yaw it was carried at (``carried``)."""
    top = support_top(support, support_pose)
    return np.array([hand[0], hand[1], top[2] + OBJECTS[obj].half_height, 0.0, 0.0, carried[5]])


def _stacked(steps: Sequence[DemoStep]) -> bool:
    """Every place after the first puts its object on the object the place before it put down."""
    placed: str | None = None
    for s in steps:
        if s.kind == "place":
            if placed is not None and s.reference != placed:
                return False
            placed = s.obj
    return True


# ---------------------------------------------------------------------------------------------- timing
def _after(
    t: Array, poses: Array, change: GripChange, stop: int, last: bool, kind: str, index: int
) -> tuple[SimStepTiming, int]:
    """A step's timing after its trajectory, and the sample where the next step's trajectory starts.

    A grasp's rise is timed from the closed grip on (as ``common.scripted_operator.split_demo`` times the
    lift, so a demonstration of one grasp gives its timing exactly); a place's from the start of the
    opening, because the hand may start to withdraw while it opens."""
    begin = change.end if kind == "grasp" else change.start
    window = stop + 1 if last else _sideways(poses, change.end, stop)
    try:
        if window - begin < 2:
            raise ValueError("no samples")
        lift_start, rise_duration, height = measure_lift(t[begin:window], poses[begin:window, 2])
    except ValueError:
        what = (
            "lift the object after closing the hand" if kind == "grasp" else "withdraw after opening the hand"
        )
        raise TaskError(
            "no_rise", f"step {index} ({kind}): the hand does not {what} (by at least 1 cm)"
        ) from None
    if height < MIN_RISE:
        raise TaskError(
            "no_rise", f"step {index} ({kind}): the hand rises only {height:.3f} m after the grip change"
        )
    rise_end = lift_start + rise_duration
    grip = max(float(t[change.end] - t[change.start]), 1e-3)
    timing = SimStepTiming(
        grip_duration=grip,
        rise_delay=max(lift_start - float(t[change.start]), grip if kind == "grasp" else 0.0),
        rise_height=height,
        rise_duration=rise_duration,
        settle_duration=max(float(t[-1]) - rise_end, 0.0) if last else 0.0,
    )
    resume = int(np.clip(np.searchsorted(t, rise_end), change.end, stop))
    return timing, resume


def _sideways(poses: Array, end: int, stop: int) -> int:
    """The sample (exclusive) where the hand, rising after a grip change at ``end``, starts to move
    sideways (or ``stop``, the next change)."""
    moved = np.linalg.norm(poses[end : stop + 1, :2] - poses[end, :2], axis=-1) > RISE_SIDEWAYS
    hits = np.flatnonzero(moved)
    return end + int(hits[0]) if hits.size else stop + 1


def _encode(step: DemoStep, index: int, n_basis: int) -> DmpSpec:
    try:
        return DmpSpec.from_dmp(dmp.fit(step.times, step.poses, n_basis=n_basis))
    except ValueError as exc:
        raise TaskError("too_short", f"cannot fit DMPs to step {index} ({step.kind}): {exc}") from None


def _pose(name: str, pose: ArrayLike) -> Array:
    a = np.asarray(pose, dtype=float)
    if a.shape != (6,) or not np.all(np.isfinite(a)):
        raise TaskError(
            "unknown_reference", f"the pose of {name!r} must be a finite 6-D pose, got shape {a.shape}"
        )
    return a
