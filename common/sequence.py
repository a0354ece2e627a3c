"""Tasks of several steps in simulation: one step at a time, each from the state where the last one ended.

A task (docs/architecture.md#tasks-of-several-steps) is a sequence of steps cut from one demonstration where
the grip changes:

- a **grasp** step reaches an object with the hand open (a 6-D tool-point trajectory, e.g. a DMP roll-out),
  closes the hand on it, holds, and lifts it straight up;
- a **place** step carries the object in the closed hand to its support, opens the hand, holds, withdraws
  straight up and waits (``dwell``) so that "still there a moment later" can be judged.

Both are the same shape of roll-out: the trajectory, then a grip change, a vertical rise that starts a set
time after the change began (after it, for a grasp; during it, for a place) and a wait
(:class:`StepTiming`); only the direction of the grip change differs (:func:`step_commands`). A grasp step's
controls are exactly ``common.sim``'s for the same grasp.

**The state after step k is the start of step k + 1.** :class:`TaskWorld` holds one compiled scene per
object the hand acts on, all with the same bodies (the task's objects and pads, with a position and an
orientation sensor on each), so that a full physics state of one is a state of every other: the carried
object stays in the hand, the lower cubes stay where the earlier steps left them. Each step is one native
``mujoco.rollout`` call on a batch of initial states (``B`` roll-outs of one step from one state, or from
per-roll-out states); Python only builds the controls before it and reduces the recorded ``sensordata``
with array operations after it. Only the floating-hand scene runs tasks of several steps (the arm's
inverse kinematics would have to continue from the joints where the last step left them).

Success per step (``docs/algorithms.md``, "Several steps"), each with its measured quantities
(:class:`StepBatch`):

- grasp: ``common.sim.evaluate``'s: lifted at least 3 cm, held by the thumb and a finger at the end, no
  hand–table force above the limit (``fingers``, ``lift``, ``max_table_force``, …);
- place: held until the hand opens (else ``dropped``), released (no finger on it at the end), resting on
  the support (its centre over the support's top face and its ``height_error`` within ``REST_TOLERANCE``
  of the support's top plus its own
  half height), centred (``placement_error``, the horizontal distance of its centre from the support's top
  centre, within ``PLACE_TOLERANCE``), upright (``tilt`` below ``TILT_LIMIT``), still there ``dwell``
  seconds after the hand withdrew (``drift`` within ``STILL_TOLERANCE``), the support itself not knocked
  (``support_shift`` within ``PLACE_TOLERANCE`` and ``support_tilt`` below ``TILT_LIMIT``) and no
  hand–table force above the limit;
- the task (:func:`placements_hold`): every step succeeded and, at the end, every object a step placed
  still rests centred and upright on its support (for the tower: all three stacked and standing
  ``TOWER_DWELL`` seconds after the last release).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields, replace
from typing import Literal

import mujoco
import mujoco.rollout
import numpy as np
from numpy.typing import ArrayLike, NDArray

from common import frames
from common.cost import TABLE_FORCE_LIMIT
from common.scene import (
    DEFAULT_HAND_POSE,
    OBJECTS,
    PADS,
    TIMESTEP,
    Scene,
    body_spec,
    build_scene,
    support_top,
)
from common.sim import CONTROL_SPEC, THUMB, GraspResult, GraspTiming, evaluate, min_jerk
from common.vocabulary import STEP_KINDS

Array = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
StepKind = Literal["grasp", "place"]

PLACE_TOLERANCE = 0.015
"""m: how far from its support's top centre a placed object's centre may be (horizontally); also how far
the support may be pushed by the step."""
REST_TOLERANCE = 0.01
"""m: a placed object rests on its support when its centre is within this of the support's top plus its
own half height."""
TILT_LIMIT = math.radians(10.0)
"""A placed object (and its support) is upright when tilted less than this."""
STILL_TOLERANCE = 0.005
"""m: a placed object is "still there" when it moved less than this while the hand waited."""
PLACE_DWELL = 1.0
"""s: how long after withdrawing a place step waits before it is judged ("still there 1 s later")."""
TOWER_DWELL = 2.0
"""s: the wait after the last release of the tower ("standing 2 s after the last release")."""


@dataclass(frozen=True)
class StepTiming:
    """What a step does after its trajectory (seconds, metres): the grip changes over ``grip_duration``
    (closing in a grasp, opening in a place) from where the trajectory ended; ``rise_delay`` after the
    change *began* the hand starts to rise straight up by ``rise_height`` (the lift, or the withdrawal) in
    ``rise_duration`` (minimum jerk), then it waits ``settle_duration``.

    A grasp rises after its grip has closed (``rise_delay`` = closing plus a hold: ``common.sim``'s grasp,
    :meth:`from_grasp`); a place starts to withdraw while the hand is still opening: closing this hand on a
    cube curls the fingertips over it, and opening them with the hand still would sweep them into the cube
    now resting on its support (measured: the tower's placements then slide or topple in about half the
    cases, against none when the rise starts 0.2 s into a 0.5–0.8 s opening). The defaults are a grasp's.
    """

    grip_duration: float = 0.6
    rise_delay: float = 0.8
    rise_height: float = 0.10
    rise_duration: float = 0.8
    settle_duration: float = 0.4

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ValueError(f"StepTiming.{f.name} must be a non-negative finite number, got {value!r}")
        for name in ("grip_duration", "rise_duration"):
            if getattr(self, name) <= 0:
                raise ValueError(f"StepTiming.{name} must be positive, got {getattr(self, name)!r}")

    @classmethod
    def from_grasp(cls, timing: GraspTiming) -> StepTiming:
        """The grasp of ``common.sim`` (close, hold, lift, settle) as a step's timing."""
        return cls(
            timing.close_duration,
            timing.close_duration + timing.hold_duration,
            timing.lift_height,
            timing.lift_duration,
            timing.settle_duration,
        )

    def to_grasp(self) -> GraspTiming:
        """This timing as ``common.sim``'s grasp (what its single-grasp code and the safety envelope's
        deployment check take); only a rise that starts after the grip change has one."""
        if self.rise_delay < self.grip_duration:
            raise ValueError("a rise that starts during the grip change is not a GraspTiming")
        return GraspTiming(
            close_duration=self.grip_duration,
            hold_duration=self.rise_delay - self.grip_duration,
            lift_height=self.rise_height,
            lift_duration=self.rise_duration,
            settle_duration=self.settle_duration,
        )

    @property
    def duration(self) -> float:
        """Seconds from the end of the trajectory to the end of the step."""
        return max(self.grip_duration, self.rise_delay + self.rise_duration) + self.settle_duration

    def with_dwell(self, dwell: float) -> StepTiming:
        """This timing waiting at least ``dwell`` seconds after the rise."""
        return replace(self, settle_duration=max(self.settle_duration, float(dwell)))

    def profiles(self, h: float) -> tuple[Array, Array, int]:
        """Per physics step ``h`` after the trajectory: the fraction of the grip change done ``(M,)``, the
        rise ``(M,)`` (metres) and the step at which the rise is complete. For a rise after the grip change
        these are ``common.sim``'s grasp profiles exactly."""
        n_grip = max(round(self.grip_duration / h), 1)
        if self.rise_delay >= self.grip_duration:
            n_delay = n_grip + round((self.rise_delay - self.grip_duration) / h)
        else:
            n_delay = round(self.rise_delay / h)
        n_rise = max(round(self.rise_duration / h), 1)
        n = max(n_grip, n_delay + n_rise) + round(self.settle_duration / h)
        k = np.arange(1, n + 1)
        change = np.minimum(k / n_grip, 1.0)
        rise = self.rise_height * min_jerk(np.clip((k - n_delay) / n_rise, 0.0, 1.0))
        return change, rise, n_delay + n_rise


@dataclass(frozen=True)
class Step:
    """One step as the simulation runs it: its ``kind``, the object the hand closes on (grasp) or carries
    (place), the ``support`` it is put on (place only), its timing, and (place) how long to wait after
    withdrawing before it is judged (at least ``PLACE_DWELL``)."""

    kind: StepKind
    obj: str
    timing: StepTiming
    support: str | None = None
    dwell: float = PLACE_DWELL

    def __post_init__(self) -> None:
        if self.kind not in STEP_KINDS:
            raise ValueError(f"a step's kind must be one of {STEP_KINDS}, got {self.kind!r}")
        if self.obj not in OBJECTS:
            raise ValueError(
                f"a step acts on an object the hand can grasp ({sorted(OBJECTS)}), got {self.obj!r}"
            )
        if self.kind == "place":
            if self.support is None:
                raise ValueError(f"placing {self.obj} needs a support")
            body_spec(self.support)
            if self.support == self.obj:
                raise ValueError(f"{self.obj} cannot be put on itself")
        elif self.support is not None:
            raise ValueError("a grasp step has no support")
        if not (math.isfinite(self.dwell) and self.dwell >= 0):
            raise ValueError(f"dwell must be a non-negative number of seconds, got {self.dwell!r}")

    @property
    def run_timing(self) -> StepTiming:
        """The timing the simulation runs: a place waits at least ``dwell`` after withdrawing."""
        return self.timing.with_dwell(self.dwell) if self.kind == "place" else self.timing

    @property
    def reference(self) -> str:
        """The body the step's trajectory is decoded against: the grasped object, or the support."""
        return self.obj if self.kind == "grasp" else str(self.support)


@dataclass(frozen=True, eq=False)
class StepBatch:
    """The outcome of ``B`` roll-outs of one step.

    ``success`` ``(B,)``; ``metrics`` the measured quantities by name, ``(B,)`` each (module docstring);
    ``end_poses`` ``(B, 6)`` the commanded tool pose at the end (where the next step's trajectory starts);
    ``final_states`` ``(B, nstate)`` the full physics states at the end (the next step's initial states),
    when asked for; ``grasp`` the grasp outcome of a grasp step (``common.sim.GraspResult``).
    """

    step: Step
    success: BoolArray
    metrics: Mapping[str, Array]
    end_poses: Array
    final_states: Array | None = None
    grasp: GraspResult | None = None

    def __len__(self) -> int:
        return int(self.success.shape[0])

    def row(self, i: int = 0) -> dict[str, float | bool]:
        """Roll-out ``i``'s success and measured quantities as plain Python values."""
        return {"success": bool(self.success[i]), **{k: float(v[i]) for k, v in self.metrics.items()}}


class TaskWorld:
    """The scenes of one task and a native roll-out pool: see the module docstring.

    ``objects`` are the task objects the scenes hold (every object a step acts on must be among them),
    ``pads`` its target pads; ``nthread`` threads run a batch. Build it once and reuse it; close it (or use
    it as a context manager) to stop its threads.
    """

    def __init__(self, objects: Sequence[str], pads: Sequence[str] = (), *, nthread: int = 1) -> None:
        if not isinstance(nthread, int) or isinstance(nthread, bool) or nthread < 1:
            raise ValueError(f"nthread must be a positive integer, got {nthread!r}")
        names = tuple(dict.fromkeys(objects))
        if not names:
            raise ValueError("a task world needs at least one object")
        for n in names:
            if n not in OBJECTS:
                raise ValueError(f"unknown object {n!r}; a task world holds objects of {sorted(OBJECTS)}")
        for p in pads:
            if p not in PADS:
                raise ValueError(f"unknown pad {p!r}; expected one of {sorted(PADS)}")
        self.objects = names
        self.pads = tuple(dict.fromkeys(pads))
        self.nthread = nthread
        self._scenes: dict[str, Scene] = {}
        first = self.scene(names[0])
        self.model_step = float(first.model.opt.timestep)
        self.nstate = first.nstate
        self._data = [mujoco.MjData(first.model) for _ in range(nthread)]
        self._pool: mujoco.rollout.Rollout | None = mujoco.rollout.Rollout(
            nthread=nthread if nthread > 1 else 0
        )

    def __enter__(self) -> TaskWorld:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Stop the roll-out threads; the world refuses further roll-outs."""
        if self._pool is not None:
            self._pool.close()
            self._pool = None

    @property
    def bodies(self) -> tuple[str, ...]:
        return (*self.objects, *self.pads)

    def scene(self, target: str) -> Scene:
        """The scene whose finger sensors watch ``target`` (built once, with the world's bodies)."""
        if target not in self.objects:
            raise ValueError(f"{target!r} is not one of this world's objects {self.objects}")
        if target not in self._scenes:
            self._scenes[target] = build_scene(
                target, objects=self.objects, pads=self.pads, pose_sensors=True
            )
        return self._scenes[target]

    # ------------------------------------------------------------------ states
    def initial_state(
        self, hand_pose: ArrayLike | None = None, poses: Mapping[str, ArrayLike] | None = None
    ) -> Array:
        """A full physics state ``(nstate,)``: everything at rest, the hand at ``hand_pose`` (default
        ``DEFAULT_HAND_POSE``), the bodies named in ``poses`` there (the others at their default poses)."""
        scene = self.scene(self.objects[0])
        m = scene.model
        d = mujoco.MjData(m)
        hand = DEFAULT_HAND_POSE if hand_pose is None else _pose("hand_pose", hand_pose)
        _set_free(d.qpos, scene.hand_qpos_adr, hand)
        for name, pose in (poses or {}).items():
            if name not in scene.object_qpos_adrs:
                raise ValueError(
                    f"poses names {name!r}, which is not one of this world's bodies {self.bodies}"
                )
            _set_free(d.qpos, scene.object_qpos_adrs[name], _pose(f"poses[{name!r}]", pose))
        mujoco.mj_forward(m, d)
        out = np.empty(self.nstate)
        mujoco.mj_getState(m, d, out, mujoco.mjtState.mjSTATE_FULLPHYSICS)
        return out

    def body_poses(self, state: ArrayLike) -> dict[str, Array]:
        """Every body's pose ``(6,)`` in a full physics state (the simulation's own prediction of where the
        bodies are: the avatar's model of the world, not the world)."""
        s = np.asarray(state, dtype=float)
        if s.shape != (self.nstate,):
            raise ValueError(f"a state must have shape ({self.nstate},), got {s.shape}")
        scene = self.scene(self.objects[0])
        qpos = s[1 : 1 + scene.model.nq]  # a full physics state starts with the time, then qpos
        return {n: _free_pose(qpos, scene.object_qpos_adrs[n]) for n in self.bodies}

    def moved(self, states: ArrayLike, name: str, poses: ArrayLike) -> Array:
        """``states`` ``(B, nstate)`` with body ``name`` put at ``poses`` ``(B, 6)`` (at rest), per roll-out:
        the roll-outs of a learning world that draws the reference object's pose."""
        s = np.array(states, dtype=float)
        p = np.asarray(poses, dtype=float)
        if s.ndim != 2 or s.shape[1] != self.nstate or p.shape != (s.shape[0], 6):
            raise ValueError(
                f"states must be (B, {self.nstate}) and poses (B, 6), got {s.shape} and {p.shape}"
            )
        scene = self.scene(self.objects[0])
        adr = scene.object_qpos_adrs[name]
        nq = scene.model.nq
        dof = int(scene.model.jnt_dofadr[scene.object_joint_ids[name]])
        for row, pose in zip(s, p, strict=True):
            _set_free(row[1 : 1 + nq], adr, pose)
            row[1 + nq + dof : 1 + nq + dof + 6] = 0.0
        return s

    # ------------------------------------------------------------------ roll-outs
    def episode(self, step: Step, trajectories: ArrayLike, dt: float, states: ArrayLike) -> StepEpisode:
        """The precomputed inputs of ``B`` roll-outs of ``step``: trajectories ``(B, N, 6)`` (step ``dt``)
        from ``states`` (one ``(nstate,)`` for all, or ``(B, nstate)``)."""
        if step.obj not in self.objects or (step.support is not None and step.support not in self.bodies):
            raise ValueError(f"the step ({step.kind} {step.obj}) names a body this world does not hold")
        timing = step.run_timing
        poses, grips, n_reach, risen = step_commands(trajectories, dt, step.kind, timing, self.model_step)
        b, n = poses.shape[:2]
        state0 = np.asarray(states, dtype=float)
        if state0.shape == (self.nstate,):
            state0 = np.repeat(state0[None], b, axis=0)
        if state0.shape != (b, self.nstate) or not np.all(np.isfinite(state0)):
            raise ValueError(
                f"states must be finite, ({self.nstate},) or ({b}, {self.nstate}), got {state0.shape}"
            )
        scene = self.scene(step.obj)
        control = np.empty((b, n, scene.nu + 7))
        control[:, :, : scene.nu] = scene.grip_to_ctrl(grips)[None]
        control[:, :, scene.nu : scene.nu + 3] = poses[:, :, :3]
        control[:, :, scene.nu + 3 :] = frames.euler_to_quat(poses[:, :, 3:6])
        return StepEpisode(
            step, scene, np.ascontiguousarray(state0), control, poses[:, -1].copy(), n_reach, risen
        )

    def run(
        self,
        step: Step,
        trajectories: ArrayLike,
        dt: float,
        states: ArrayLike,
        *,
        keep_states: bool = False,
    ) -> StepBatch:
        """Roll out ``step`` with the trajectories ``(B, N, 6)`` (step ``dt``) from ``states`` (one state
        ``(nstate,)`` for all, or ``(B, nstate)``); ``keep_states`` returns the final states too."""
        if self._pool is None:
            raise RuntimeError("this TaskWorld is closed")
        episode = self.episode(step, trajectories, dt, states)
        sensordata, out_states = self.rollout(episode, keep_states=keep_states)
        final = None if out_states is None else out_states[:, -1].copy()
        return judge(episode, sensordata, final)

    def rollout(self, episode: StepEpisode, *, keep_states: bool = False) -> tuple[Array, Array | None]:
        """The raw native roll-out of an episode: ``sensordata`` ``(B, n, nsensordata)`` and, if asked,
        the full physics states ``(B, n, nstate)``."""
        if self._pool is None:
            raise RuntimeError("this TaskWorld is closed")
        m = episode.scene.model
        b, n = episode.control.shape[:2]
        sensordata = np.empty((b, n, m.nsensordata))
        out_states = np.empty((b, n, self.nstate)) if keep_states else None
        self._pool.rollout(
            [m] * b,
            self._data,
            episode.initial_state,
            episode.control,
            control_spec=CONTROL_SPEC,
            skip_checks=True,
            nstep=n,
            state=out_states,
            sensordata=sensordata,
            chunk_size=max(1, b // (self.nthread * 4)) if self.nthread > 1 else None,
        )
        return sensordata, out_states


@dataclass(frozen=True, eq=False)
class StepEpisode:
    """The precomputed inputs of a batch of one step: initial states ``(B, nstate)``, controls
    ``(B, n, 12)`` (the hand's actuators, the mocap position and quaternion: ``common.sim.CONTROL_SPEC``),
    the commanded end poses ``(B, 6)``, the number of trajectory steps and the steps after them until the
    rise is complete, in the scene that watches the step's object."""

    step: Step
    scene: Scene
    initial_state: Array
    control: Array
    end_poses: Array
    n_reach: int
    risen: int


def judge(episode: StepEpisode, sensordata: Array, final_states: Array | None = None) -> StepBatch:
    """The outcome of a step's roll-outs from their recorded sensor data (module docstring)."""
    step, scene, n_reach = episode.step, episode.scene, episode.n_reach
    n = sensordata.shape[1]
    if step.kind == "grasp":
        result = evaluate(scene, sensordata, n_reach)
        metrics = {
            "fingers": result.fingers.astype(float),
            "fingers_end": result.fingers_end.astype(float),
            "lift": result.lift,
            "displacement": result.displacement,
            "max_table_force": result.max_table_force,
            "max_object_force": result.max_object_force,
        }
        return StepBatch(step, result.success.copy(), metrics, episode.end_poses, final_states, result)
    marks = (max(n_reach - 1, 0), min(n_reach + episode.risen - 1, n - 1))
    success, metrics = _judge_place(scene, step, sensordata, marks)
    return StepBatch(step, success, metrics, episode.end_poses, final_states)


# ---------------------------------------------------------------------------------------------- commands
def step_commands(
    trajectories: ArrayLike, dt: float, kind: str, timing: StepTiming, h: float = TIMESTEP
) -> tuple[Array, Array, int, int]:
    """The whole commanded motion of a step's roll-outs at the physics step ``h``: poses ``(B, n, 6)``, the
    grip channel ``(n,)`` (0 open, 1 closed: a grasp closes, a place opens), the number of trajectory steps
    and the steps after them until the rise is complete. The trajectory is resampled as ``common.sim``
    resamples a reach (the pose at the end of each physics step, linearly interpolated); this is what the
    hand is asked to do, and what the safety envelope judges."""
    traj = np.asarray(trajectories, dtype=float)
    if traj.ndim != 3 or traj.shape[2] != 6 or traj.shape[0] < 1 or traj.shape[1] < 2:
        raise ValueError(f"trajectories must have shape (B, N, 6) with N >= 2, got {traj.shape}")
    if not np.all(np.isfinite(traj)):
        raise ValueError("trajectories contain NaN or infinite values")
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive number of seconds, got {dt!r}")
    if kind not in STEP_KINDS:
        raise ValueError(f"kind must be one of {STEP_KINDS}, got {kind!r}")
    duration = dt * (traj.shape[1] - 1)
    n_reach = max(round(duration / h), 1)
    t = np.minimum(np.arange(1, n_reach + 1) * h, duration)
    grid = np.arange(traj.shape[1]) * dt
    idx = np.clip(np.searchsorted(grid, t, side="right") - 1, 0, traj.shape[1] - 2)
    w = ((t - grid[idx]) / dt)[None, :, None]
    reach = traj[:, idx, :] * (1.0 - w) + traj[:, idx + 1, :] * w
    change, rise, risen = timing.profiles(h)
    after = np.repeat(reach[:, -1:, :], change.shape[0], axis=1)
    after[:, :, 2] += rise[None, :]
    held = 1.0 if kind == "place" else 0.0
    grips = np.concatenate([np.full(n_reach, held), np.abs(held - change)])
    return np.concatenate([reach, after], axis=1), grips, n_reach, risen


# ---------------------------------------------------------------------------------------------- judging
def _judge_place(
    scene: Scene, step: Step, sensordata: Array, marks: tuple[int, int]
) -> tuple[BoolArray, dict[str, Array]]:
    before_open, withdrawn = marks
    assert step.support is not None
    obj, support = step.obj, step.support
    contacts = sensordata[:, :, scene.finger_contact_adr] > 0
    others = np.asarray(np.delete(contacts, THUMB, axis=-1).any(axis=-1))
    held = contacts[:, before_open, THUMB] & others[:, before_open]
    released = ~contacts[:, -1, :].any(axis=-1)
    pos = _series(sensordata, scene.body_pos_adr[obj], 3)
    quat_end = _series(sensordata, scene.body_quat_adr[obj], 4)[:, -1]
    sup_pos = _series(sensordata, scene.body_pos_adr[support], 3)
    sup_quat = _series(sensordata, scene.body_quat_adr[support], 4)
    error_xy, error_z, tilt = placement(obj, pos[:, -1], quat_end, support, sup_pos[:, -1], sup_quat[:, -1])
    drift = np.linalg.norm(pos[:, -1] - pos[:, withdrawn], axis=-1)
    support_shift = np.linalg.norm(sup_pos[:, -1, :2] - sup_pos[:, 0, :2], axis=-1)
    support_tilt = tilt_of(support, sup_quat[:, -1])
    adr = scene.table_force_adr
    table = np.linalg.norm(sensordata[:, :, adr : adr + 3], axis=-1).max(axis=-1)
    on_support = (np.abs(error_z) <= REST_TOLERANCE) & over(
        support, sup_pos[:, -1], sup_quat[:, -1], pos[:, -1]
    )
    knocked = (support_shift > PLACE_TOLERANCE) | (support_tilt > TILT_LIMIT)
    success = (
        held
        & released
        & on_support
        & (error_xy <= PLACE_TOLERANCE)
        & (tilt <= TILT_LIMIT)
        & (drift <= STILL_TOLERANCE)
        & ~knocked
        & (table <= TABLE_FORCE_LIMIT)
    )
    metrics = {
        "placement_error": error_xy,
        "height_error": error_z,
        "tilt": tilt,
        "drift": drift,
        "support_shift": support_shift,
        "support_tilt": support_tilt,
        "max_table_force": table,
        "dropped": (~held).astype(float),
        "released": released.astype(float),
        "on_support": on_support.astype(float),
        "knocked": knocked.astype(float),
    }
    return success, metrics


def placement(
    obj: str, pos: ArrayLike, quat: ArrayLike, support: str, support_pos: ArrayLike, support_quat: ArrayLike
) -> tuple[Array, Array, Array]:
    """How ``obj`` (centre ``pos`` ``(B, 3)``, orientation ``quat`` ``(B, 4)``) sits on ``support``:
    ``(error_xy, error_z, tilt)`` ``(B,)`` each: the horizontal distance of its centre from the support's
    top centre, its height above where it would rest there (signed), and its tilt (radians). A cube's top
    is whichever face is up (it rests on any face); another body's is its own ``+z`` face."""
    p = np.atleast_2d(np.asarray(pos, dtype=float))
    sp = np.atleast_2d(np.asarray(support_pos, dtype=float))
    sq = np.atleast_2d(np.asarray(support_quat, dtype=float))
    if body_spec(support).kind == "cube":
        tops = sp + np.array([0.0, 0.0, body_spec(support).half_height])
    else:
        tops = np.array(
            [
                support_top(support, np.concatenate([s, frames.quat_to_euler(q)]))
                for s, q in zip(sp, sq, strict=True)
            ]
        )
    error_xy = np.linalg.norm(p[:, :2] - tops[:, :2], axis=-1)
    error_z = p[:, 2] - (tops[:, 2] + body_spec(obj).half_height)
    return error_xy, error_z, tilt_of(obj, quat)


def over(
    support: str, support_pos: ArrayLike, support_quat: ArrayLike, point: ArrayLike
) -> NDArray[np.bool_]:
    """Whether each ``point`` ``(B, 3)`` lies over the top face of ``support`` (its footprint: within its
    half extents in its own horizontal axes, or its radius): with the height, what tells an object resting
    on a 4 mm pad from one beside it on the table."""
    sp = np.atleast_2d(np.asarray(support_pos, dtype=float))
    sq = np.atleast_2d(np.asarray(support_quat, dtype=float))
    p = np.atleast_2d(np.asarray(point, dtype=float))
    yaw = np.array([frames.quat_to_euler(q)[2] for q in sq])
    dx, dy = p[:, 0] - sp[:, 0], p[:, 1] - sp[:, 1]
    lx, ly = np.cos(yaw) * dx + np.sin(yaw) * dy, -np.sin(yaw) * dx + np.cos(yaw) * dy
    spec = body_spec(support)
    if spec.shape == "cylinder":
        return np.hypot(lx, ly) <= spec.size[0]
    return (np.abs(lx) <= spec.size[0]) & (np.abs(ly) <= spec.size[1])


def tilt_of(name: str, quat: ArrayLike) -> Array:
    """The tilt (radians) of body ``name`` with orientation ``quat`` ``(B, 4)`` (w, x, y, z): the angle of
    its own z axis from the vertical, or, for a cube (which rests on any face), of its most vertical axis."""
    q = np.atleast_2d(np.asarray(quat, dtype=float))
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q.T
    up = np.stack([2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)], axis=1)
    spec = body_spec(name)
    vertical = np.abs(up).max(axis=1) if spec.kind == "cube" else up[:, 2]
    return np.arccos(np.clip(vertical, -1.0, 1.0))


def placements_hold(
    poses: Mapping[str, ArrayLike], placed: Sequence[tuple[str, str]]
) -> tuple[bool, list[dict[str, float | bool]]]:
    """Whether every ``(object, support)`` of ``placed`` still rests centred and upright on its support
    in the body ``poses`` (e.g. at the end of the task), and each placement's measures."""
    ok, measures = True, list[dict[str, float | bool]]()
    for obj, support in placed:
        p, s = np.asarray(poses[obj], dtype=float), np.asarray(poses[support], dtype=float)
        e_xy, e_z, tilt = placement(
            obj,
            p[None, :3],
            frames.euler_to_quat(p[3:6])[None],
            support,
            s[None, :3],
            frames.euler_to_quat(s[3:6])[None],
        )
        holds = bool(e_xy[0] <= PLACE_TOLERANCE and abs(e_z[0]) <= REST_TOLERANCE and tilt[0] <= TILT_LIMIT)
        # (within PLACE_TOLERANCE of the top centre is over every support's top face)
        ok &= holds
        measures.append(
            {
                "placement_error": float(e_xy[0]),
                "height_error": float(e_z[0]),
                "tilt": float(tilt[0]),
                "holds": holds,
            }
        )
    return ok, measures


# ---------------------------------------------------------------------------------------------- helpers
def _series(sensordata: Array, adr: int, width: int) -> Array:
    return sensordata[:, :, adr : adr + width]


def _set_free(qpos: Array, adr: int, pose: Array) -> None:
    qpos[adr : adr + 3] = pose[:3]
    qpos[adr + 3 : adr + 7] = frames.euler_to_quat(pose[3:6])


def _free_pose(qpos: Array, adr: int) -> Array:
    return np.concatenate([qpos[adr : adr + 3], frames.quat_to_euler(qpos[adr + 3 : adr + 7])])


def _pose(name: str, pose: ArrayLike) -> Array:
    a = np.asarray(pose, dtype=float)
    if a.shape != (6,) or not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be a finite 6-D pose (x, y, z, roll, pitch, yaw), got shape {a.shape}")
    return a
