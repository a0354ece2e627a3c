"""Batched grasp roll-outs in the grasp scene, natively, with the grasp outcome measured by sensors.

A roll-out is: the reach (a 6-D tool-point trajectory, e.g. a DMP roll-out, sampled at step ``dt``), then
the hand closes, holds, lifts the object straight up and holds it there (:class:`GraspTiming`). The whole
control sequence (grip → actuator controls, and the mocap pose) is precomputed and replayed by
``mujoco.rollout`` with ``control_spec = CTRL | MOCAP_POS | MOCAP_QUAT`` on a pool of threads, one
``MjData`` per thread. Contacts are counted by the scene's contact sensors inside MuJoCo; Python only
reduces the recorded ``sensordata`` with array operations.

In the arm scene (``build_scene(..., scene="arm")``) the same commanded tool-point motion goes through the
arm's inverse kinematics first (:mod:`common.arm`: the whole trajectory, before the roll-out, every
``IK_STRIDE`` physics steps with the joints interpolated in between), and the roll-out replays the hand's
and the joint servos' controls with ``control_spec = CTRL``. A pose the arm cannot take is not an error:
the arm goes where it can and the grasp fails in the simulation, with the residual reported.

:func:`simulate_reference` runs the same inputs through a plain Python ``mj_step`` loop; the native path
must equal it exactly (tests check this).

Outcome (:class:`GraspResult`, one entry per roll-out):

- ``fingers``: the most distinct fingers in simultaneous contact with the object during closing and
  lifting (what ``Φ = 1 − N_fingers / 5`` counts);
- ``fingers_end``/``contacts_end``: fingers in contact at the last step;
- ``lift``: the object's rise from its initial height at the end; ``displacement``: its horizontal travel;
- ``max_table_force``: the largest net hand–table contact force over the roll-out (newtons);
- ``max_object_force``: the largest net hand–object force (reported, not judged: a fingertip that lands on
  the object's edge during the descent can briefly exceed 100 N and still end in a good grasp);
- ``contact_onset``: per finger ``(B, 5)``, the first physics step (0-based, from the start of the
  roll-out) at which its contact sensor saw the target, ``-1`` if it never touched it; the step ends at
  ``(k + 1) · timestep`` seconds (:func:`onset_times`);
- ``contact_hand``: the hand's (tool point's) measured position ``(B, 3)`` at the first step any finger
  touched the target (its position at the first step when none did: ``contact_onset`` tells which);
- ``object_end_quat``: the target's orientation ``(w, x, y, z)`` at the end (with ``object_end``, where an
  attempt left it: the push a failed grasp gave it, and whether it tipped over);
- ``success``: lifted by at least ``LIFT_SUCCESS``, held by the thumb and at least one finger at the end,
  and ``max_table_force ≤ TABLE_FORCE_LIMIT`` (physically valid grasps only);
- arm scene only (``None`` in the floating scene): ``ik_error``/``ik_rot_error``, the largest position
  (m) and rotation (rad) residual of the inverse kinematics over the commanded motion (the joint speed
  limits make a fast reach lag, so this can be large in a grasp that still succeeds); ``ik_grasp_error``,
  the largest position residual from the grasp pose on (large: the grasp itself is out of reach);
  ``joint_margin``, the closest any joint came to the end of its range (rad). In the arm scene the
  table and object forces are those of the whole arm (links and hand).

A roll-out that diverges (MuJoCo warns and resets the data) keeps its last outputs for the remaining
steps, natively and in the reference alike.

Early stop (``GraspSimulator(..., early_stop=True)``, what the farm's workers use): a roll-out stops as soon
as its outcome is decided, and its remaining sensor rows hold the last ones (as a diverged roll-out's do).
Decided means, at a check every ``STOP_STRIDE`` steps from the start of the lift on (from there the hand
is only commanded upwards, with the grip held): no part of the robot is within ``STOP_CLEARANCE`` of any
task object or of the table, every task object rests (speed below ``REST_SPEED``, spin below
``REST_SPIN``) with a face down (or, a cylinder, upright or lying), and the target is below the lift
that would count. From then on nothing can touch the object or the table: the finger counts, contact
onsets, the hand's position at first contact, the table and object forces and the contacts at the end
are exactly those of the full roll-out, and success is exactly ``False`` (no finger holds the object at
the end). Only the object's end pose (``lift``, ``displacement``, ``object_end``) is read at the stop
instead of the end: a resting object still creeps on the soft contact, by at most tens of micrometres
in what is left of a roll-out (measured; ``tests/test_early_stop.py`` compares early and full roll-outs
on a recorded set), far from the 3 cm that decide a lift. A successful grasp is never stopped early: its
outcome is read at the last step (held at the end of the hold), so it runs to the end. See
:class:`StopRule`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, fields, replace

import mujoco
import mujoco.rollout
import numpy as np
from numpy.typing import ArrayLike, NDArray

from common import frames
from common.arm import LINKS as ARM_LINKS
from common.arm import IkReport
from common.cost import TABLE_FORCE_LIMIT
from common.scene import FINGERS, OBJECTS, TABLE_GEOM, TIMESTEP, Scene, build_scene

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

CONTROL_SPEC = int(
    mujoco.mjtState.mjSTATE_CTRL | mujoco.mjtState.mjSTATE_MOCAP_POS | mujoco.mjtState.mjSTATE_MOCAP_QUAT
)
ARM_CONTROL_SPEC = int(mujoco.mjtState.mjSTATE_CTRL)  # the arm scene: hand and joint servo controls only
IK_STRIDE = 10  # the arm's inverse kinematics solves every 10th physics step (20 ms), joints interpolated
LIFT_SUCCESS = 0.03
# TABLE_FORCE_LIMIT (common.cost, 25 N): a grasp that presses the hand into the table harder is not valid.
# The scripted grasps do not touch the table at all; a goal driven 2 cm into it exceeds the limit (tests).
THUMB = FINGERS.index("thumb")
MAX_REACH = 5.0  # metres from the table centre: farther is not a grasp trajectory (and would diverge)
STOP_STRIDE = 20  # physics steps (40 ms) between two early-stop checks
STOP_CLEARANCE = 0.01  # metres every robot geom keeps from the objects and the table when a roll-out stops
REST_SPEED = 1e-3  # m/s: a task object slower than this (and spinning slower than REST_SPIN) rests
REST_SPIN = 1e-2  # rad/s
REST_TILT = math.radians(10.0)  # a resting object's face (or a cylinder's axis) is this close to level


@dataclass(frozen=True)
class GraspTiming:
    """The grasp after the reach: close the hand, hold, lift, hold (seconds and metres).

    Defaults make a 4 s roll-out out of a 2 s reach: 0.6 s close, 0.2 s hold, 0.8 s lift by 10 cm,
    0.4 s hold at the top.
    """

    close_duration: float = 0.6
    hold_duration: float = 0.2
    lift_height: float = 0.10
    lift_duration: float = 0.8
    settle_duration: float = 0.4

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not (isinstance(value, int | float) and math.isfinite(value)):
                raise ValueError(f"GraspTiming.{f.name} must be a finite number, got {value!r}")
        for name in ("close_duration", "lift_duration"):
            if getattr(self, name) <= 0:
                raise ValueError(f"GraspTiming.{name} must be positive, got {getattr(self, name)!r}")
        for name in ("hold_duration", "settle_duration", "lift_height"):
            if getattr(self, name) < 0:
                raise ValueError(f"GraspTiming.{name} must not be negative, got {getattr(self, name)!r}")

    @property
    def duration(self) -> float:
        return self.close_duration + self.hold_duration + self.lift_duration + self.settle_duration


@dataclass(frozen=True)
class GraspResult:
    """Per-roll-out outcome, struct of arrays (length B). See the module docstring."""

    fingers: IntArray
    fingers_end: IntArray
    contacts_end: BoolArray
    lift: Array
    displacement: Array
    max_table_force: Array
    max_object_force: Array
    success: BoolArray
    object_start: Array
    object_end: Array
    contact_onset: IntArray
    contact_hand: Array
    object_end_quat: Array
    ik_error: Array | None = None
    ik_rot_error: Array | None = None
    joint_margin: Array | None = None
    ik_grasp_error: Array | None = None

    def __len__(self) -> int:
        return int(self.fingers.shape[0])

    def row(self, i: int) -> dict[str, object]:
        """Roll-out ``i`` as plain Python values (for logs and JSON)."""
        return {
            "success": bool(self.success[i]),
            "fingers": int(self.fingers[i]),
            "fingers_end": int(self.fingers_end[i]),
            "contacts_end": {f: bool(c) for f, c in zip(FINGERS, self.contacts_end[i], strict=True)},
            "lift": float(self.lift[i]),
            "displacement": float(self.displacement[i]),
            "max_table_force": float(self.max_table_force[i]),
            "max_object_force": float(self.max_object_force[i]),
            **self._ik_row(i),
        }

    def _ik_row(self, i: int) -> dict[str, float]:
        names = ("ik_error", "ik_rot_error", "joint_margin", "ik_grasp_error")
        values = [getattr(self, n) for n in names]
        return {n: float(v[i]) for n, v in zip(names, values, strict=True) if v is not None}


@dataclass(frozen=True)
class Episode:
    """The precomputed inputs of a batch: initial states ``(B, nstate)`` and per-step controls
    ``(B, nstep, 12)`` in the layout ``control_spec`` names, and the first step of the closing phase.

    Floating scene: the hand's actuator controls, the mocap position and quaternion. Arm scene: the hand's
    actuator controls and the seven joint servo controls (``control_spec`` = CTRL), with ``ik`` the
    inverse kinematics' per-roll-out residuals. ``lift_step`` is the first step of the lift (from there on
    the hand is commanded only upwards and the grip is held; early stop checks from there), ``None`` when
    unknown (no early stop).
    """

    initial_state: Array
    control: Array
    close_step: int
    control_spec: int = CONTROL_SPEC
    ik: IkReport | None = None
    lift_step: int | None = None

    @property
    def nstep(self) -> int:
        return int(self.control.shape[1])


def build_episode(
    scene: Scene,
    trajectories: ArrayLike,
    dt: float,
    timing: GraspTiming | None = None,
    object_poses: ArrayLike | None = None,
) -> Episode:
    """Turn reach trajectories ``(B, N, 6)`` at step ``dt`` into the controls of whole roll-outs.

    The reach is resampled to the physics step (linear interpolation of the pose; the step-``k`` command
    is the pose at the end of step ``k``); the hand then stays at the last reach pose while the grip
    ramps from open to closed, holds, rises by ``lift_height`` along world ``z`` (minimum jerk) and holds.
    ``object_poses`` ``(B, 6)`` places the target object per roll-out (default: the scene's pose). In the
    arm scene these commanded poses go through the arm's IK (the episode's ``ik`` reports its residuals)
    and the arm starts at rest in the configuration of the trajectory's first pose.
    """
    traj = _check_trajectories(trajectories)
    b = traj.shape[0]
    h = float(scene.model.opt.timestep)
    poses, grips, n_reach = commanded_poses(traj, dt, timing, h)
    lift = n_reach + lift_offset(timing or GraspTiming(), h)
    if scene.arm is not None:
        return replace(_arm_episode(scene, traj, poses, grips, n_reach, object_poses), lift_step=lift)
    control = np.empty((b, poses.shape[1], scene.nu + 7))
    control[:, :, : scene.nu] = scene.grip_to_ctrl(grips)[None]
    control[:, :, scene.nu : scene.nu + 3] = poses[:, :, :3]
    control[:, :, scene.nu + 3 :] = frames.euler_to_quat(poses[:, :, 3:6])
    objs = None if object_poses is None else _check_object_poses(object_poses, b)
    state0 = scene.initial_states(traj[:, 0, :], objs)
    return Episode(initial_state=state0, control=control, close_step=n_reach, lift_step=lift)


def _arm_episode(
    scene: Scene,
    traj: Array,
    poses: Array,
    grips: Array,
    n_reach: int,
    object_poses: ArrayLike | None,
) -> Episode:
    """The arm scene's episode: the commanded tool poses (and the trajectory's first pose, where the arm
    starts) through the inverse kinematics every ``IK_STRIDE`` steps, joints interpolated to every step,
    then joint servo controls with velocity feed-forward."""
    assert scene.arm is not None
    arm = scene.arm
    b, n = poses.shape[:2]
    h = float(scene.model.opt.timestep)
    path = np.concatenate([traj[:, :1], poses], axis=1)  # sample k is the pose at time k·h
    q, solution, samples = arm.track(path, h, IK_STRIDE)
    control = np.empty((b, n, scene.nu))
    hand = scene.grip_to_ctrl(grips)
    control[:, :, : hand.shape[-1]] = hand[None]
    control[:, :, arm.ctrl_adr] = arm.joint_controls(q, h)[:, 1:]
    objs = None if object_poses is None else _check_object_poses(object_poses, b)
    state0 = scene.initial_states(traj[:, 0, :], objs, arm_qpos=q[:, 0])
    return Episode(
        initial_state=state0,
        control=control,
        close_step=n_reach,
        control_spec=ARM_CONTROL_SPEC,
        ik=solution.report(grasp_from=int(np.searchsorted(samples, n_reach))),
    )


def commanded_poses(
    trajectories: ArrayLike, dt: float, timing: GraspTiming | None = None, step: float = TIMESTEP
) -> tuple[Array, Array, int]:
    """The whole commanded tool-point motion of roll-outs, at the physics ``step``: poses ``(B, n, 6)``,
    the grip channel ``(n,)`` and the number of reach steps. This is what the hand is asked to do (and
    what the safety envelope judges before a deployment)."""
    timing = timing or GraspTiming()
    traj = _check_trajectories(trajectories)
    reach = _resample(traj, _check_dt(dt, traj.shape[1]), step)
    n_reach = reach.shape[1]
    grip, lift = _grasp_profiles(timing, step)
    after = np.repeat(reach[:, -1:, :], grip.shape[0], axis=1)
    after[:, :, 2] += lift[None, :]
    poses = np.concatenate([reach, after], axis=1)
    grips = np.concatenate([np.zeros(n_reach), grip])
    return poses, grips, n_reach


class StopRule:
    """When a roll-out's outcome is decided (module docstring, "Early stop"), for one scene.

    Built once per scene: the robot's colliding geoms (the subtree the table and object force sensors
    watch: the hand, or the arm with the hand), every task object's geom, free joint and kind, and the
    table plane. :meth:`decided` reads an ``MjData`` whose state is the one after a step (and computes its
    kinematics: the simulator hands it a copy of the roll-out's state, never the roll-out's own data).
    """

    def __init__(self, scene: Scene) -> None:
        m = scene.model
        root = scene.hand_body_id if scene.arm is None else _body(m, ARM_LINKS[0])
        self.scene = scene
        colliding = (m.geom_contype != 0) | (m.geom_conaffinity != 0)
        robot = [g for g in range(m.ngeom) if colliding[g] and _in_subtree(m, int(m.geom_bodyid[g]), root)]
        self.robot_geoms = np.array(robot, dtype=np.int64)
        objects = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, f"{n}_geom") for n in scene.objects]
        self.object_geoms = np.array(objects, dtype=np.int64)
        self.object_dofs = np.array(
            [int(m.jnt_dofadr[scene.object_joint_ids[n]]) for n in scene.objects], dtype=np.int64
        )
        self.object_qpos = np.array([int(scene.object_qpos_adrs[n]) for n in scene.objects], dtype=np.int64)
        self.cylinders = np.array([OBJECTS[n].kind == "cylinder" for n in scene.objects])
        self.table_geom = int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, TABLE_GEOM))
        self.robot_rbound = m.geom_rbound[self.robot_geoms].copy()
        self.object_rbound = m.geom_rbound[self.object_geoms].copy()
        self.target_z = scene.object_pos_adr + 2
        forces = [np.arange(3) + scene.table_force_adr, np.arange(3) + scene.object_force_adr]
        self.touch = np.concatenate([scene.finger_contact_adr, *forces])

    def decided(self, d: mujoco.MjData, row: Array, start_z: float) -> bool:
        """Whether nothing can touch the objects or the table any more, given the state in ``d`` after a
        step of the lift, that step's sensor row ``row`` and the target's height at the first step."""
        if np.any(row[self.touch] != 0.0):
            return False  # touching now
        if row[self.target_z] - start_z >= LIFT_SUCCESS - STOP_CLEARANCE:
            return False  # up where a lift counts: it is held, or falling
        qvel = d.qvel[self.object_dofs[:, None] + np.arange(6)]
        if np.any(np.linalg.norm(qvel[:, :3], axis=1) >= REST_SPEED) or np.any(
            np.linalg.norm(qvel[:, 3:], axis=1) >= REST_SPIN
        ):
            return False
        if not self._level(d.qpos[self.object_qpos[:, None] + np.arange(3, 7)]):
            return False
        m = self.scene.model
        mujoco.mj_kinematics(m, d)
        return self._clear(m, d)

    def _level(self, quats: Array) -> bool:
        """Every object rests on a face: a box's axis (or a cylinder's, upright or lying) near vertical."""
        w, x, y, z = quats.T  # world z in each object's frame: the last row of the rotation matrix
        up = np.stack([2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)], axis=1)
        face = np.abs(up).max(axis=1) >= math.cos(REST_TILT)
        lying = np.abs(up[:, 2]) <= math.sin(REST_TILT)
        return bool(np.all(face | (self.cylinders & lying)))

    def _clear(self, m: mujoco.MjModel, d: mujoco.MjData) -> bool:
        """Every robot geom at least ``STOP_CLEARANCE`` from every object geom and from the table plane
        (bounding spheres first, the exact distance only where they overlap)."""
        xr = d.geom_xpos[self.robot_geoms]
        xo = d.geom_xpos[self.object_geoms]
        gap = np.linalg.norm(xr[:, None, :] - xo[None, :, :], axis=-1)
        gap -= self.robot_rbound[:, None] + self.object_rbound[None, :]
        for i, j in zip(*np.nonzero(gap <= STOP_CLEARANCE), strict=True):
            g, o = int(self.robot_geoms[i]), int(self.object_geoms[j])
            if mujoco.mj_geomDistance(m, d, g, o, 2.0 * STOP_CLEARANCE, None) <= STOP_CLEARANCE:
                return False
        normal = d.geom_xmat[self.table_geom].reshape(3, 3)[:, 2]
        height = (xr - d.geom_xpos[self.table_geom]) @ normal - self.robot_rbound
        for i in np.nonzero(height <= STOP_CLEARANCE)[0]:
            g = int(self.robot_geoms[i])
            if mujoco.mj_geomDistance(m, d, g, self.table_geom, 2.0 * STOP_CLEARANCE, None) <= STOP_CLEARANCE:
                return False
        return True


class GraspSimulator:
    """Runs batches of grasp roll-outs in one scene with a pool of ``nthread`` threads.

    Build it once and reuse it (a farm worker keeps one): the model, the per-thread ``MjData`` and the
    thread pool live as long as the simulator. Use as a context manager or call :meth:`close`. One
    simulator serves one caller at a time (its ``MjData`` are reused by every batch).

    ``early_stop``: stop each roll-out once its outcome is decided (module docstring; :class:`StopRule`).
    The roll-out then runs in segments, each continued from the full state and the solver's warm start
    of the last, bit-identical to one native call until it stops. :attr:`steps` and :attr:`rollouts`
    count the physics steps simulated and the roll-outs run since the simulator was built.
    """

    @classmethod
    def build(
        cls,
        target: str = "box",
        nthread: int = 1,
        object_poses: Mapping[str, ArrayLike] | None = None,
        objects: Sequence[str] | None = None,
        scene: str = "floating",
        *,
        early_stop: bool = False,
    ) -> GraspSimulator:
        """Build the scene (:func:`common.scene.build_scene`; ``scene`` is ``"floating"`` or ``"arm"``)
        and a simulator for it."""
        return cls(build_scene(target, object_poses, objects, scene), nthread, early_stop=early_stop)

    def __init__(self, scene: Scene, nthread: int = 1, *, early_stop: bool = False) -> None:
        if not isinstance(nthread, int) or nthread < 1:
            raise ValueError(f"nthread must be a positive integer, got {nthread!r}")
        self.scene = scene
        self.nthread = nthread
        self.early_stop = bool(early_stop)
        self.steps = 0
        self.rollouts = 0
        self._data = [mujoco.MjData(scene.model) for _ in range(nthread)]
        self._pool: mujoco.rollout.Rollout | None = mujoco.rollout.Rollout(
            nthread=nthread if nthread > 1 else 0
        )
        self._rule: StopRule | None = None
        self._lanes: list[mujoco.rollout.Rollout] = []
        self._scratch: list[mujoco.MjData] = []
        self._threads: ThreadPoolExecutor | None = None

    def __enter__(self) -> GraspSimulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Stop the thread pool; the simulator refuses further use."""
        if self._pool is not None:
            self._pool.close()
            self._pool = None
        for lane in self._lanes:
            lane.close()
        self._lanes = []
        if self._threads is not None:
            self._threads.shutdown()
            self._threads = None

    def run(
        self,
        trajectories: ArrayLike,
        dt: float,
        timing: GraspTiming | None = None,
        object_poses: ArrayLike | None = None,
    ) -> GraspResult:
        """Simulate reach trajectories ``(B, N, 6)`` (step ``dt``) followed by the grasp; see
        :func:`build_episode` for the arguments."""
        episode = build_episode(self.scene, trajectories, dt, timing, object_poses)
        sensordata, _ = self.rollout(episode)
        return evaluate(self.scene, sensordata, episode.close_step, ik=episode.ik)

    def rollout(
        self, episode: Episode, *, with_states: bool = False, early_stop: bool | None = None
    ) -> tuple[Array, Array | None]:
        """The raw native roll-out: ``sensordata`` ``(B, nstep, nsensordata)`` and, if asked, the full
        physics states ``(B, nstep, nstate)`` (large: only for tests and rendering). ``early_stop``
        (default: the simulator's) stops decided roll-outs, their remaining rows holding the last ones."""
        if self._pool is None:
            raise RuntimeError("this GraspSimulator is closed")
        m = self.scene.model
        b, n = episode.control.shape[:2]
        sensordata = np.empty((b, n, m.nsensordata))
        states = np.empty((b, n, self.scene.nstate)) if with_states else None
        stop = self.early_stop if early_stop is None else early_stop
        self.rollouts += b
        if stop and episode.lift_step is not None and episode.lift_step < n:
            self.steps += self._segmented(episode, sensordata, states)
            return sensordata, states
        self.steps += b * n
        self._pool.rollout(
            [m] * b,
            self._data,
            np.ascontiguousarray(episode.initial_state),
            np.ascontiguousarray(episode.control),
            control_spec=episode.control_spec,
            skip_checks=True,
            nstep=n,
            state=states,
            sensordata=sensordata,
            chunk_size=max(1, b // (self.nthread * 4)) if self.nthread > 1 else None,
        )
        return sensordata, states

    # ------------------------------------------------------------------ early stop
    def _segmented(self, episode: Episode, sensordata: Array, states: Array | None) -> int:
        """Every roll-out of ``episode`` in segments with the early-stop checks, on ``nthread`` threads
        (one ``MjData`` each); returns the physics steps simulated."""
        if self._rule is None:
            self._rule = StopRule(self.scene)
            self._lanes = [mujoco.rollout.Rollout(nthread=0) for _ in range(self.nthread)]
            self._scratch = [mujoco.MjData(self.scene.model) for _ in range(self.nthread)]
            if self.nthread > 1:
                self._threads = ThreadPoolExecutor(self.nthread, thread_name_prefix="mmt-sim")
        b = episode.control.shape[0]

        def lane(k: int) -> int:
            return sum(self._segments(k, episode, r, sensordata, states) for r in range(k, b, self.nthread))

        if self._threads is None:
            return lane(0)
        return sum(self._threads.map(lane, range(min(self.nthread, b))))

    def _segments(
        self,
        k: int,
        episode: Episode,
        r: int,
        sensordata: Array,
        states: Array | None,
    ) -> int:
        """Roll-out ``r`` on lane ``k`` (its thread's roll-out runner, ``MjData`` and scratch data for the
        checks): straight to the lift, then ``STOP_STRIDE`` steps at a time until it is decided
        (or diverges, or ends). Each segment starts from the last one's full physics state and solver warm
        start, as an uninterrupted native roll-out would step on. Returns the steps simulated."""
        assert self._rule is not None and episode.lift_step is not None
        m = self.scene.model
        n = episode.control.shape[1]
        full = mujoco.mjtState.mjSTATE_FULLPHYSICS
        lane, d, scratch = self._lanes[k], self._data[k], self._scratch[k]
        state = episode.initial_state[r : r + 1]
        warm: Array | None = None
        start = 0
        stop = max(episode.lift_step, 1)
        while True:
            lane.rollout(
                [m],
                [d],
                np.ascontiguousarray(state),
                episode.control[r : r + 1, start:stop],
                control_spec=episode.control_spec,
                skip_checks=True,
                nstep=stop - start,
                initial_warmstart=warm,
                state=None if states is None else states[r : r + 1, start:stop],
                sensordata=sensordata[r : r + 1, start:stop],
            )
            last = stop - 1
            if stop >= n:
                return n
            state = np.empty((1, self.scene.nstate))
            mujoco.mj_getState(m, d, state[0], full)
            warm = d.qacc_warmstart[None].copy()
            decided = bool(d.warning.number.any())  # diverged: the outputs hold from here, as natively
            if not decided and last >= episode.lift_step - 1:
                mujoco.mj_setState(m, scratch, state[0], full)  # the check never touches the roll-out's data
                start_z = float(sensordata[r, 0, self._rule.target_z])
                decided = self._rule.decided(scratch, sensordata[r, last], start_z)
            if decided:
                sensordata[r, stop:] = sensordata[r, last]
                if states is not None:
                    states[r, stop:] = states[r, last]
                return stop
            start, stop = stop, min(stop + STOP_STRIDE, n)


def simulate_reference(
    scene: Scene, episode: Episode, *, with_states: bool = False
) -> tuple[Array, Array | None]:
    """The same roll-outs as :meth:`GraspSimulator.rollout`, in a plain sequential Python ``mj_step`` loop."""
    m = scene.model
    d = mujoco.MjData(m)
    b, n = episode.control.shape[:2]
    sensordata = np.empty((b, n, m.nsensordata))
    states = np.empty((b, n, scene.nstate)) if with_states else None
    full = mujoco.mjtState.mjSTATE_FULLPHYSICS
    for r in range(b):
        mujoco.mj_resetData(m, d)
        mujoco.mj_setState(m, d, episode.initial_state[r], full)
        for t in range(n):
            if d.warning.number.any():  # diverged (MuJoCo reset the data): hold the last outputs, as natively
                sensordata[r, t:] = d.sensordata
                if states is not None:
                    mujoco.mj_getState(m, d, states[r, t], full)
                    states[r, t + 1 :] = states[r, t]
                break
            mujoco.mj_setState(m, d, episode.control[r, t], episode.control_spec)
            mujoco.mj_step(m, d)
            sensordata[r, t] = d.sensordata
            if states is not None:
                mujoco.mj_getState(m, d, states[r, t], full)
    return sensordata, states


def finger_contacts(scene: Scene, sensordata: Array) -> BoolArray:
    """Per finger and step, whether it touches the target ``(B, nstep, 5)`` (from its contact sensor)."""
    return sensordata[:, :, scene.finger_contact_adr] > 0


def first_steps(flags: BoolArray) -> IntArray:
    """The first index along axis 1 where ``flags`` ``(B, nstep, ...)`` is true, ``-1`` where it never is."""
    first = np.argmax(flags, axis=1)
    return np.where(flags.any(axis=1), first, -1).astype(np.int64)


def onset_times(onset_steps: ArrayLike, step: float = TIMESTEP) -> Array:
    """Contact onset steps (``-1`` never) as seconds from the start, ``inf`` for never: step ``k`` ends at
    ``(k + 1) · step``, the time the contact is first seen."""
    k = np.asarray(onset_steps)
    return np.where(k >= 0, (k + 1.0) * step, np.inf)


def evaluate(scene: Scene, sensordata: Array, close_step: int, *, ik: IkReport | None = None) -> GraspResult:
    """Reduce recorded sensor data ``(B, nstep, nsensordata)`` to the grasp outcome (with the arm's
    inverse-kinematics residuals ``ik``, when there is an arm)."""
    contacts = finger_contacts(scene, sensordata)  # (B, nstep, 5)
    onset = first_steps(contacts)
    touched = onset.max(axis=-1) >= 0
    first = np.where(onset >= 0, onset, contacts.shape[1]).min(axis=-1)
    first = np.where(touched, first, 0)
    hand = sensordata[:, :, scene.hand_pos_adr : scene.hand_pos_adr + 3]
    contact_hand = hand[np.arange(hand.shape[0]), first]
    quat = sensordata[:, -1, scene.object_quat_adr : scene.object_quat_adr + 4]
    fingers = contacts[:, close_step:, :].sum(axis=-1).max(axis=-1)
    end = contacts[:, -1, :]
    adr = scene.table_force_adr
    table = np.linalg.norm(sensordata[:, :, adr : adr + 3], axis=-1).max(axis=-1)
    adr = scene.object_force_adr
    push = np.linalg.norm(sensordata[:, :, adr : adr + 3], axis=-1).max(axis=-1)
    pos = sensordata[:, :, scene.object_pos_adr : scene.object_pos_adr + 3]
    start, stop = pos[:, 0, :], pos[:, -1, :]
    lift = stop[:, 2] - start[:, 2]
    others = np.delete(end, THUMB, axis=-1).any(axis=-1)
    success = (lift >= LIFT_SUCCESS) & end[:, THUMB] & others & (table <= TABLE_FORCE_LIMIT)
    return GraspResult(
        fingers=fingers.astype(np.int64),
        fingers_end=end.sum(axis=-1).astype(np.int64),
        contacts_end=end,
        lift=lift,
        displacement=np.linalg.norm(stop[:, :2] - start[:, :2], axis=-1),
        max_table_force=table,
        max_object_force=push,
        success=success,
        object_start=start,
        object_end=stop,
        contact_onset=onset,
        contact_hand=contact_hand,
        object_end_quat=quat.copy(),
        ik_error=None if ik is None else ik.position_error,
        ik_rot_error=None if ik is None else ik.rotation_error,
        joint_margin=None if ik is None else ik.joint_margin,
        ik_grasp_error=None if ik is None else ik.grasp_error,
    )


# ---------------------------------------------------------------------------------------------- helpers
def _body(m: mujoco.MjModel, name: str) -> int:
    i = int(mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name))
    if i < 0:
        raise RuntimeError(f"the scene has no body named {name!r}")
    return i


def _in_subtree(m: mujoco.MjModel, body: int, root: int) -> bool:
    while body > 0:
        if body == root:
            return True
        body = int(m.body_parentid[body])
    return False


def _grasp_profiles(timing: GraspTiming, h: float) -> tuple[Array, Array]:
    """Grip ``(M,)`` and lift offset ``(M,)`` for every physics step after the reach."""
    n_close = max(round(timing.close_duration / h), 1)
    n_hold = round(timing.hold_duration / h)
    n_lift = max(round(timing.lift_duration / h), 1)
    n_settle = round(timing.settle_duration / h)
    ramp = np.arange(1, n_close + 1) / n_close
    grip = np.concatenate([ramp, np.ones(n_hold + n_lift + n_settle)])
    rise = timing.lift_height * min_jerk(np.arange(1, n_lift + 1) / n_lift)
    lift = np.concatenate([np.zeros(n_close + n_hold), rise, np.full(n_settle, timing.lift_height)])
    return grip, lift


def lift_offset(timing: GraspTiming, h: float) -> int:
    """Physics steps from the end of the reach to the first step of the lift (closing and holding)."""
    return max(round(timing.close_duration / h), 1) + round(timing.hold_duration / h)


def min_jerk(s: ArrayLike) -> Array:
    """The minimum-jerk profile ``10 s³ − 15 s⁴ + 6 s⁵`` on ``s ∈ [0, 1]``."""
    u = np.clip(np.asarray(s, dtype=float), 0.0, 1.0)
    return u**3 * (10.0 - 15.0 * u + 6.0 * u**2)


def _resample(traj: Array, dt: float, h: float) -> Array:
    """Poses at the end of each physics step of the reach, ``(B, n_reach, 6)``."""
    duration = dt * (traj.shape[1] - 1)
    n = max(round(duration / h), 1)
    t = np.minimum(np.arange(1, n + 1) * h, duration)
    grid = np.arange(traj.shape[1]) * dt
    idx = np.clip(np.searchsorted(grid, t, side="right") - 1, 0, traj.shape[1] - 2)
    w = ((t - grid[idx]) / dt)[None, :, None]
    return traj[:, idx, :] * (1.0 - w) + traj[:, idx + 1, :] * w


def _check_trajectories(trajectories: ArrayLike) -> Array:
    a = np.asarray(trajectories, dtype=float)
    if a.ndim != 3 or a.shape[2] != 6 or a.shape[0] < 1 or a.shape[1] < 2:
        raise ValueError(
            f"trajectories must have shape (B, N, 6) with B ≥ 1 and N ≥ 2 (x, y, z, roll, pitch, yaw), "
            f"got {a.shape}"
        )
    if not np.all(np.isfinite(a)):
        bad = np.argwhere(~np.isfinite(a))[0]
        raise ValueError(
            f"trajectories contain NaN or infinite values (first at roll-out {bad[0]}, step {bad[1]})"
        )
    far = np.abs(a[:, :, :3]) > MAX_REACH
    if far.any():
        bad = np.argwhere(far)[0]
        raise ValueError(
            f"trajectories leave the scene: |position| > {MAX_REACH} m at roll-out {bad[0]}, step {bad[1]}"
        )
    return a


def _check_dt(dt: float, n: int) -> float:
    if not (isinstance(dt, int | float | np.floating) and math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive finite number of seconds, got {dt!r}")
    if dt * (n - 1) > 60.0:
        raise ValueError(f"the reach lasts {dt * (n - 1):.1f} s; more than 60 s is not a grasp reach")
    return float(dt)


def _check_object_poses(object_poses: ArrayLike, b: int) -> Array:
    a = np.asarray(object_poses, dtype=float)
    if a.shape != (b, 6):
        raise ValueError(f"object_poses must have shape ({b}, 6) to match the trajectories, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError("object_poses contain NaN or infinite values")
    return a
