"""A 7-DoF arm with the KUKA LBR iiwa 14's kinematics, built in code, and its inverse kinematics.

The arm (no meshes: capsules) follows the public kinematic description of the iiwa 14 (link offsets, joint
axes, joint ranges; BSD-3, as published in mujoco_menagerie's ``kuka_iiwa_14``) with the link masses and
inertias of that description; the LWR 4+ has the same layout. Joint velocity and torque limits are the
iiwa 14's data-sheet values. Every joint turns about its local ``z`` axis.

Frames (``common.frames``: poses ``(x, y, z, roll, pitch, yaw)``, quaternions ``(w, x, y, z)``): the arm
stands on the table at ``BASE_POSE``; the five-finger hand hangs from the flange so that its root frame,
the **tool point** (:mod:`common.scene`), sits ``FLANGE_TO_TOOL`` beyond the flange with its ``z`` axis
pointing back at the arm. A palm-down hand (orientation ``(0, 0, 0)``) therefore needs the flange pointing
straight down.

The arm is commanded in joint space: :func:`solve_ik` turns a whole tool-point trajectory into joint
positions before the roll-out (damped least squares, warm-started along the trajectory, joint limits and
joint speed limits respected), and joint position servos with velocity feed-forward follow them inside
the native roll-out (:func:`joint_controls`). A pose out of reach is not an error: the solution is the
nearest configuration the arm can take (least squares), the residual is reported and the grasp simply
fails in the simulation, as it would on the robot.

Notation: ``q`` joint positions ``(…, 7)`` in radians; the tool pose as a position ``(…, 3)`` and a
rotation matrix ``(…, 3, 3)``. Position residuals are metres, rotation residuals radians (the angle of
``R_target R_toolᵀ``).

Where the arm stands
--------------------
At the table's ``−x`` edge, ``BASE_POSE = (−0.6, 0.15, 0)``, facing ``+x``: midway between the box's and
the cylinder's default places, so both are 0.62 m from the base (the elbow bent ~80° at the grasp) and the
demonstrations' start pose is reachable too (elbow ~100°); over the whole scripted demonstrations every
joint stays ≥ 14° from the end of its range. The hand is mounted so that joint 7 is near 0 when the arm
grasps straight ahead. The elbow lets the wrist centre be 0.42–0.815 m from the shoulder, so for a top
grasp near the table the tool can be 0.42–0.81 m from the base's axis: a window of about ±0.2 m along the
line to the base (here ``x``), much more across it (``y``).

What the DMP alone (its goal moved with the object) does on the arm is measured, not written here: the
committed experiments (``docs/results/``) and ``docs/measurements.md`` have the shifts it grasps, the
ones out of reach (beyond about ±25 cm in ``x`` the grasp itself is: the elbow folded to its limit
towards the base, or the arm stretched away from it; no learning can fix those) and the ones it fails.
The ``y`` shifts stay reachable but approach the joint limits, and the joint speed limits bite: a
retargeted DMP starts fast (about twice the demonstration's speed for a 40 cm shift), the arm lags
behind and catches up. Rotated objects are reached (joint 7 turns ±175°), but a 90° turn makes the DMP
turn the hand faster at first than joint 7's 2.4 rad/s allows, so the hand lags and catches up.

Putting the arm on the operator's side (``−y``, where the thumb side of the hand and the demonstrations'
start pose put the demonstrator) makes ``y`` the hard direction, as in the paper, but the box and the
cylinder are 0.3 m apart in ``y``, so both then sit at the ends of the ±0.2 m window (the box's elbow
within 9° of its limit, the cylinder 5 cm short of full stretch: a 10 cm shift already out of reach), and
nearly every failure is an unreachable grasp rather than a learnable one.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import mujoco
import numpy as np
from numpy.typing import ArrayLike, NDArray

from common import frames

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

NDOF = 7
BASE_BODY = "arm_base"
LINKS = tuple(f"arm_link{i}" for i in range(1, NDOF + 1))
JOINTS = tuple(f"arm_joint{i}" for i in range(1, NDOF + 1))
ACTUATORS = tuple(f"arm_servo{i}" for i in range(1, NDOF + 1))

# The iiwa 14's kinematic chain: each link's frame in its parent's (position, quaternion), joint about z.
_S = float(np.sqrt(0.5))
LINK_POS = np.array(
    [
        [0.0, 0.0, 0.1575],
        [0.0, 0.0, 0.2025],
        [0.0, 0.2045, 0.0],
        [0.0, 0.0, 0.2155],
        [0.0, 0.1845, 0.0],
        [0.0, 0.0, 0.2155],
        [0.0, 0.081, 0.0],
    ]
)
LINK_QUAT = np.array(
    [
        [1.0, 0.0, 0.0, 0.0],
        [0.0, 0.0, _S, _S],
        [0.0, 0.0, _S, _S],
        [_S, _S, 0.0, 0.0],
        [0.0, 0.0, _S, _S],
        [_S, _S, 0.0, 0.0],
        [0.0, 0.0, _S, _S],
    ]
)
FLANGE = 0.045  # flange face along link 7's z axis
JOINT_LIMITS = np.radians([170.0, 120.0, 170.0, 120.0, 170.0, 120.0, 175.0])
VELOCITY_LIMITS = np.radians([85.0, 85.0, 100.0, 75.0, 130.0, 135.0, 135.0])
TORQUE_LIMITS = np.array([320.0, 320.0, 176.0, 176.0, 110.0, 40.0, 40.0])
# Link masses (kg), centres of mass and principal inertias (kg m²), link frames; base first.
BASE_INERTIAL = (5.0, (-0.1, 0.0, 0.07), (0.05, 0.06, 0.03))
LINK_INERTIALS = (
    (5.76, (0.0, -0.03, 0.12), (0.0333, 0.033, 0.0123)),
    (6.35, (0.0003, 0.059, 0.042), (0.0305, 0.0304, 0.011)),
    (3.5, (0.0, 0.03, 0.13), (0.025, 0.0238, 0.0076)),
    (3.5, (0.0, 0.067, 0.034), (0.017, 0.0164, 0.006)),
    (3.5, (0.0001, 0.021, 0.076), (0.01, 0.0087, 0.00449)),
    (1.8, (0.0, 0.0006, 0.0004), (0.0049, 0.0047, 0.0036)),
    (1.2, (0.0, 0.0, 0.02), (0.001, 0.001, 0.001)),
)
# Collision capsules along each link (from the joint to the next link's origin), radii in metres.
LINK_RADII = (0.07, 0.07, 0.065, 0.065, 0.055, 0.06, 0.045)

# Mounting (see "Where the arm stands" in the module docstring).
BASE_POSE = np.array([-0.6, 0.15, 0.0, 0.0, 0.0, 0.0])
BASE_POSE.flags.writeable = False
FLANGE_TO_TOOL = 0.185  # flange face to the tool point (the hand's palm, wrist and fingers in between)
TOOL_MOUNT_YAW = float(np.pi)  # the hand's turn about the flange: joint 7 near 0 grasping straight ahead
# The configuration of the demonstrations' start pose (common.scene.DEFAULT_HAND_POSE), elbow up; the IK
# starts here and pulls the redundancy towards it.
HOME = np.array([-0.782, 0.2257, 0.086, -1.7531, -0.0209, 1.1638, -0.6899])
HOME.flags.writeable = False

# Joint servos: stiffness (Nm/rad), damping (Nm s/rad) and reflected rotor inertia (armature, kg m²).
SERVO_KP = np.array([6000.0, 6000.0, 3000.0, 3000.0, 1500.0, 800.0, 800.0])
SERVO_KV = np.array([150.0, 150.0, 60.0, 60.0, 25.0, 10.0, 10.0])
ARMATURE = np.array([0.4, 0.4, 0.2, 0.2, 0.1, 0.05, 0.05])

_RGBA = (0.92, 0.92, 0.9, 1.0)
_ACCENT = (1.0, 0.45, 0.05, 1.0)


# ---------------------------------------------------------------------------------------------- kinematics
@dataclass(frozen=True)
class ArmKinematics:
    """The arm's kinematic chain in the world, for forward and inverse kinematics without MuJoCo.

    ``link_pos``/``link_rot`` ``(7, 3)``/``(7, 3, 3)`` place each joint frame in its parent's (before the
    joint turns); ``tool_pos``/``tool_rot`` the tool point in link 7's frame; ``base_pos``/``base_rot`` the
    base in the world. The same numbers build the MuJoCo model (:func:`add_arm`), and tests check that both
    agree.
    """

    base_pos: Array
    base_rot: Array
    link_pos: Array
    link_rot: Array
    tool_pos: Array
    tool_rot: Array
    lower: Array
    upper: Array
    velocity: Array

    @classmethod
    def iiwa14(
        cls,
        base_pose: ArrayLike | None = None,
        flange_to_tool: float = FLANGE_TO_TOOL,
        mount_yaw: float | None = None,
    ) -> ArmKinematics:
        """The iiwa 14 standing at ``base_pose`` (default ``BASE_POSE``) with the hand mounted
        ``flange_to_tool`` beyond the flange, turned by ``mount_yaw`` (default ``TOOL_MOUNT_YAW``)."""
        base = np.asarray(BASE_POSE if base_pose is None else base_pose, dtype=float)
        link_rot = np.stack([_quat_to_matrix(q) for q in LINK_QUAT])
        return cls(
            base_pos=base[:3].copy(),
            base_rot=frames.euler_to_matrix(base[3:6]),
            link_pos=LINK_POS.copy(),
            link_rot=link_rot,
            tool_pos=np.array([0.0, 0.0, FLANGE + flange_to_tool]),
            tool_rot=tool_rotation(TOOL_MOUNT_YAW if mount_yaw is None else mount_yaw),
            lower=-JOINT_LIMITS.copy(),
            upper=JOINT_LIMITS.copy(),
            velocity=VELOCITY_LIMITS.copy(),
        )

    def shoulder(self) -> Array:
        """The shoulder centre in the world (where joint axes 1–3 meet; it never moves)."""
        return self.base_pos + self.base_rot @ (self.link_pos[0] + self.link_rot[0] @ self.link_pos[1])

    def wrist_in_tool(self) -> Array:
        """The wrist centre (where joint axes 5–7 meet) in the tool frame: fixed, whatever ``q``."""
        wrist_link7 = -self.link_rot[6].T @ self.link_pos[6]
        return self.tool_rot.T @ (wrist_link7 - self.tool_pos)

    def reach(self, margin: float = 0.0) -> tuple[float, float]:
        """The shoulder-to-wrist distances the elbow allows: folded to its limit (less ``margin``
        radians) and stretched (less ``REACH_MARGIN``), from the upper arm and forearm lengths."""
        upper = float(np.linalg.norm(self.link_pos[2]) + np.linalg.norm(self.link_pos[3]))
        fore = float(np.linalg.norm(self.link_pos[4]) + np.linalg.norm(self.link_pos[5]))
        fold = self.upper[3] - margin
        shortest = np.sqrt(upper**2 + fore**2 + 2.0 * upper * fore * np.cos(fold))
        return float(shortest), upper + fore - REACH_MARGIN

    def into_reach(self, position: Array, rotation: Array, margin: float = 0.0) -> Array:
        """Tool positions ``(…, 3)`` moved, orientation kept, until the wrist centre is within the elbow's
        reach of the shoulder (:meth:`reach`): along the shoulder–wrist line, the nearest pose the arm can
        take with that orientation. Reachable positions come back unchanged.

        This is exact for this arm's geometry (a spherical shoulder and wrist, the elbow alone setting
        their distance); the other joint limits are the least-squares solver's business.
        """
        wrist = position + rotation @ self.wrist_in_tool()
        v = wrist - self.shoulder()
        d = np.linalg.norm(v, axis=-1, keepdims=True)
        shortest, longest = self.reach(margin)
        scale = np.clip(d, shortest, longest) / np.maximum(d, 1e-9)
        return position + v * (scale - 1.0)

    def forward(self, q: ArrayLike) -> tuple[Array, Array]:
        """The tool point's position ``(…, 3)`` and rotation ``(…, 3, 3)`` for joints ``q`` ``(…, 7)``."""
        p, r, _, _ = self._chain(np.asarray(q, dtype=float))
        return p, r

    def jacobian(self, q: ArrayLike) -> tuple[Array, Array, Array]:
        """Tool position, rotation and the geometric Jacobian ``(…, 6, 7)`` (linear rows first, world
        frame, about the tool point)."""
        p, r, origins, axes = self._chain(np.asarray(q, dtype=float))
        jac = np.empty((*p.shape[:-1], 6, NDOF))
        jac[..., :3, :] = _cross(axes, p[..., None, :] - origins).swapaxes(-1, -2)
        jac[..., 3:, :] = axes.swapaxes(-1, -2)
        return p, r, jac

    def pose(self, q: ArrayLike) -> Array:
        """The tool pose ``(…, 6)`` for joints ``q``."""
        p, r = self.forward(q)
        return np.concatenate([p, frames.matrix_to_euler(r)], axis=-1)

    def _chain(self, q: Array) -> tuple[Array, Array, Array, Array]:
        """Tool position and rotation, and each joint's world origin and axis ``(…, 7, 3)``."""
        c, s = np.cos(q), np.sin(q)
        a = self.link_rot
        local = np.empty((*q.shape, 3, 3))  # link_rot[i] @ Rz(q_i)
        local[..., :, 0] = a[:, :, 0] * c[..., None] + a[:, :, 1] * s[..., None]
        local[..., :, 1] = a[:, :, 1] * c[..., None] - a[:, :, 0] * s[..., None]
        local[..., :, 2] = a[:, :, 2]
        origins = np.empty((*q.shape, 3))
        axes = np.empty((*q.shape, 3))
        rot = np.broadcast_to(self.base_rot, (*q.shape[:-1], 3, 3))
        pos = np.broadcast_to(self.base_pos, (*q.shape[:-1], 3))
        for i in range(NDOF):
            pos = pos + rot @ self.link_pos[i]
            origins[..., i, :] = pos
            rot = rot @ local[..., i, :, :]
            axes[..., i, :] = rot[..., :, 2]  # the joint turns about its own z, which it leaves in place
        return pos + rot @ self.tool_pos, rot @ self.tool_rot, origins, axes


def tool_rotation(mount_yaw: float) -> Array:
    """The tool frame's rotation in link 7's frame: turned over (its ``z`` back at the flange), then by
    ``mount_yaw`` about that axis."""
    flip = np.diag([1.0, -1.0, -1.0])
    return flip @ frames.euler_to_matrix([0.0, 0.0, mount_yaw])


def rotation_error(target: Array, current: Array) -> Array:
    """The angle ``(…)`` of ``target @ currentᵀ`` (radians, stable at small and large angles)."""
    rel = target @ np.swapaxes(current, -1, -2)
    sin = 0.5 * np.linalg.norm(_vee(rel - np.swapaxes(rel, -1, -2)), axis=-1)
    cos = 0.5 * (np.trace(rel, axis1=-2, axis2=-1) - 1.0)
    return np.arctan2(sin, cos)


# ---------------------------------------------------------------------------------------------- IK
@dataclass(frozen=True)
class IkSettings:
    """Damped least squares (Levenberg–Marquardt steps ``Δq = z + J⁺(e − J z)``, ``J⁺ = Jᵀ(JJᵀ + λ²I)⁻¹``,
    ``z`` a small pull towards ``rest`` in the null space) on the weighted error ``(e_pos, w e_rot)``,
    aiming at the goal moved into the elbow's reach (:meth:`ArmKinematics.into_reach`: an unreachable goal
    is approached level, the arm stretched towards it).

    ``rotation_weight`` ``w`` (metres per radian) trades orientation against position where the other
    joint limits do not allow both; ``damping`` λ (metres) keeps steps sane near singular poses (the
    fixed point is still exact, so it costs iterations, not accuracy); ``null_gain`` is the posture pull
    per step and ``max_step`` the largest joint step (radians). The first pose gets up to
    ``start_iterations`` steps from the seed, then ``final_iterations`` without the posture pull. The
    trajectory is then swept every ``sweep_stride`` samples (``sweep_iterations`` each, warm-started from
    the sample before), every sample is refined ``refine_iterations`` times at once from the interpolated
    sweep (without the posture pull, whose damped projection would leave a residual of ~λ²/σ² of its
    step), and the result is held to the joint speed limits. ``margin`` keeps the solution this far inside
    the joint ranges.
    """

    damping: float = 0.03
    rotation_weight: float = 0.3
    null_gain: float = 0.02
    max_step: float = 0.3
    start_iterations: int = 100
    final_iterations: int = 5
    sweep_stride: int = 4
    sweep_iterations: int = 3
    refine_iterations: int = 2
    margin: float = float(np.radians(1.0))


@dataclass(frozen=True)
class IkSolution:
    """Joint positions ``q`` ``(B, n, 7)`` for tool poses ``(B, n, 6)``; per sample the position and
    rotation residuals ``(B, n)`` and the smallest distance of any joint to its range's end ``(B, n)``."""

    q: Array
    position_error: Array
    rotation_error: Array
    joint_margin: Array

    def report(self, grasp_from: int = 0) -> IkReport:
        """The per-roll-out worst case (what a grasp result carries); ``grasp_from`` is the first sample
        of the grasp (closing, lifting, holding)."""
        return IkReport(
            position_error=self.position_error.max(axis=-1),
            rotation_error=self.rotation_error.max(axis=-1),
            joint_margin=self.joint_margin.min(axis=-1),
            grasp_error=self.position_error[:, grasp_from:].max(axis=-1),
        )


@dataclass(frozen=True)
class IkReport:
    """Per roll-out ``(B,)``: the largest position residual (m) and rotation residual (rad) over the
    commanded trajectory, the closest any joint came to the end of its range (rad), and the largest
    position residual from the grasp on (m: large when the grasp or the lift itself is out of reach,
    small when only the reach lagged, e.g. behind the joint speed limits, and caught up)."""

    position_error: Array
    rotation_error: Array
    joint_margin: Array
    grasp_error: Array


START_CACHE = 64  # first-pose configurations an ArmModel keeps
REACH_MARGIN = 0.005  # metres short of the fully stretched elbow (a singular pose) the IK aims at
IK_TOLERANCE = 0.005  # metres: a larger residual means the pose is out of reach (or beyond the limits)
IK_ROT_TOLERANCE = 0.05  # radians


def solve_ik(
    kin: ArmKinematics,
    poses: ArrayLike,
    dt: float,
    seed: ArrayLike,
    rest: ArrayLike | None = None,
    settings: IkSettings | None = None,
    *,
    start: ArrayLike | None = None,
) -> IkSolution:
    """Joint trajectories for tool-pose trajectories ``(B, n, 6)`` sampled every ``dt`` seconds.

    ``seed`` ``(7,)`` or ``(B, 7)`` is where the search for the first pose starts; ``rest`` ``(7,)`` the
    posture the redundancy is pulled towards (default: ``seed``). Out-of-reach poses give the nearest
    configuration, never an exception; the first sample is the arm's starting configuration and is not
    speed-limited. ``start`` ``(B, 7)``: the first pose's configuration already found from the same
    seed, rest and settings (:func:`start_configuration`), which skips that search (up to
    ``start_iterations`` steps: most of the work when the other samples are few or many roll-outs share
    the start).
    """
    cfg = settings or IkSettings()
    target = np.asarray(poses, dtype=float)
    if target.ndim != 3 or target.shape[-1] != 6 or target.shape[1] < 1:
        raise ValueError(f"poses must have shape (B, n, 6) with n ≥ 1, got {target.shape}")
    if not np.all(np.isfinite(target)):
        raise ValueError("poses contain NaN or infinite values")
    if not (np.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive number of seconds, got {dt!r}")
    b, n = target.shape[:2]
    r_tgt = frames.euler_to_matrix(target[..., 3:6])
    p_goal = target[..., :3]
    p_tgt = kin.into_reach(p_goal, r_tgt, cfg.margin)  # out of reach: aim at the nearest reachable pose
    q0 = np.broadcast_to(np.asarray(seed, dtype=float), (b, NDOF))
    q_rest = q0[0] if rest is None else np.asarray(rest, dtype=float)
    lo, hi = kin.lower + cfg.margin, kin.upper - cfg.margin
    if start is None:
        q = _start(kin, p_tgt[:, 0], r_tgt[:, 0], q0, q_rest, cfg)
    else:
        q = np.array(np.broadcast_to(np.asarray(start, dtype=float), (b, NDOF)))
    # sweep: every sweep_stride-th sample, warm-started from the one before
    knots = np.unique(np.concatenate([np.arange(0, n, cfg.sweep_stride), [n - 1]]))
    swept = np.empty((b, knots.size, NDOF))
    swept[:, 0] = q
    for k in range(1, knots.size):
        i = knots[k]
        q = _iterate(kin, q, p_tgt[:, i], r_tgt[:, i], q_rest, lo, hi, cfg, cfg.sweep_iterations)
        swept[:, k] = q
    # refine every sample at once from the interpolated sweep, then hold to the joint speed limits
    flat = _iterate(
        kin,
        _interp_knots(knots, swept, n).reshape(b * n, NDOF),
        p_tgt.reshape(b * n, 3),
        r_tgt.reshape(b * n, 3, 3),
        q_rest,
        lo,
        hi,
        cfg,
        cfg.refine_iterations,
        null=False,
    )
    qs = _speed_limit(flat.reshape(b, n, NDOF), kin.velocity * dt)
    p, r = kin.forward(qs)
    margin = np.minimum(qs - kin.lower, kin.upper - qs).min(axis=-1)
    return IkSolution(
        q=qs,
        position_error=np.linalg.norm(p_goal - p, axis=-1),
        rotation_error=rotation_error(r_tgt, r),
        joint_margin=margin,
    )


def start_configuration(
    kin: ArmKinematics,
    poses: ArrayLike,
    seed: ArrayLike,
    rest: ArrayLike | None = None,
    settings: IkSettings | None = None,
) -> Array:
    """The configurations ``(B, 7)`` :func:`solve_ik` starts trajectories whose first poses are ``poses``
    ``(B, 6)`` from (its search from ``seed``, pulled towards ``rest``)."""
    cfg = settings or IkSettings()
    target = np.asarray(poses, dtype=float)
    if target.ndim != 2 or target.shape[-1] != 6 or not np.all(np.isfinite(target)):
        raise ValueError(f"poses must be finite with shape (B, 6), got {target.shape}")
    r_tgt = frames.euler_to_matrix(target[:, 3:6])
    p_tgt = kin.into_reach(target[:, :3], r_tgt, cfg.margin)
    q0 = np.broadcast_to(np.asarray(seed, dtype=float), (target.shape[0], NDOF))
    return _start(kin, p_tgt, r_tgt, q0, q0[0] if rest is None else np.asarray(rest, dtype=float), cfg)


def _start(kin: ArmKinematics, p_tgt: Array, r_tgt: Array, q0: Array, rest: Array, cfg: IkSettings) -> Array:
    """The first pose's search: up to ``start_iterations`` steps with the posture pull (stopping once
    every row is within 1e-10), then ``final_iterations`` without it."""
    lo, hi = kin.lower + cfg.margin, kin.upper - cfg.margin
    q = np.clip(q0, lo, hi)
    q = _iterate(kin, q, p_tgt, r_tgt, rest, lo, hi, cfg, cfg.start_iterations, tol=1e-10)
    return _iterate(kin, q, p_tgt, r_tgt, rest, lo, hi, cfg, cfg.final_iterations, null=False)


def _iterate(
    kin: ArmKinematics,
    q: Array,
    p_tgt: Array,
    r_tgt: Array,
    rest: Array,
    lo: Array,
    hi: Array,
    cfg: IkSettings,
    iterations: int,
    *,
    null: bool = True,
    tol: float = 0.0,
) -> Array:
    """``iterations`` damped least-squares steps for every row of ``q`` ``(M, 7)`` at once; ``null``
    adds the posture pull (whose damped null-space projection leaves a small residual, so the last
    steps go without it)."""
    weights = np.array([1.0, 1.0, 1.0, *([cfg.rotation_weight] * 3)])
    gain = cfg.null_gain if null else 0.0
    for _ in range(iterations):
        p, r, jac = kin.jacobian(q)
        err = np.empty((q.shape[0], 6))
        err[:, :3] = p_tgt - p
        rel = r_tgt @ r.swapaxes(-1, -2)
        err[:, 3:] = 0.5 * _vee(rel - rel.swapaxes(-1, -2))  # sin(angle) · axis
        err *= weights
        if tol > 0.0 and np.abs(err).max() < tol:
            break
        jac *= weights[:, None]
        z = gain * (rest - q)
        dq = _dls(jac, err, z, cfg.damping)
        # A joint that would leave its range is held at the end of it and the others solve without it
        # (otherwise the clipped step stalls against the limit).
        stuck = ((q + dq > hi) & (dq > 0)) | ((q + dq < lo) & (dq < 0))
        if stuck.any():
            free = ~stuck
            dq = np.where(free, _dls(jac * free[:, None, :], err, z * free, cfg.damping), dq)
        big = np.abs(dq).max(axis=-1, keepdims=True)
        dq *= np.minimum(1.0, cfg.max_step / np.maximum(big, 1e-12))
        q = np.clip(q + dq, lo, hi)
    return q


def _dls(jac: Array, err: Array, z: Array, damping: float) -> Array:
    """``Δq = z + Jᵀ(JJᵀ + λ²I)⁻¹(e − J z)`` for every row: the error ``e`` removed in the least-squares
    sense, the posture step ``z`` kept where it does not disturb the tool."""
    rhs = err - np.einsum("mij,mj->mi", jac, z)
    jjt = jac @ jac.swapaxes(-1, -2) + (damping**2) * _EYE6
    y = np.linalg.solve(jjt, rhs[..., None])[..., 0]
    return z + np.einsum("mji,mj->mi", jac, y)


def _interp_knots(knots: IntArray, values: Array, n: int) -> Array:
    """Linear interpolation of ``values`` ``(B, K, 7)`` at sample indices ``knots`` onto ``0 … n−1``."""
    t = np.arange(n)
    k = np.clip(np.searchsorted(knots, t, side="right") - 1, 0, max(knots.size - 2, 0))
    if knots.size == 1:
        return np.repeat(values[:, :1], n, axis=1)
    span = (knots[k + 1] - knots[k]).astype(float)
    w = ((t - knots[k]) / span)[None, :, None]
    return values[:, k] * (1.0 - w) + values[:, k + 1] * w


def _speed_limit(q: Array, step: Array) -> Array:
    """``q`` ``(B, n, 7)`` with each sample-to-sample change clipped to ``±step`` (the first sample kept)."""
    out = q.copy()
    delta = np.diff(q, axis=1)
    if np.all(np.abs(delta) <= step):
        return out
    for t in range(1, q.shape[1]):
        out[:, t] = out[:, t - 1] + np.clip(q[:, t] - out[:, t - 1], -step, step)
    return out


# ---------------------------------------------------------------------------------------------- model
@dataclass(frozen=True)
class ArmModel:
    """The arm as compiled into a scene: its kinematics and where its joints and servos live.

    ``qpos_adr``/``dof_adr`` index ``qpos``/``qvel``; ``ctrl_adr`` the servos in ``ctrl``; ``kp``/``kv`` the
    servos' stiffness and damping (what the velocity feed-forward needs); ``home`` the configuration the
    IK starts from and pulls the redundancy towards.
    """

    kinematics: ArmKinematics
    qpos_adr: IntArray
    dof_adr: IntArray
    ctrl_adr: IntArray
    kp: Array
    kv: Array
    home: Array
    settings: IkSettings = field(default_factory=IkSettings)
    _starts: dict[bytes, Array] = field(default_factory=dict, init=False, repr=False, compare=False)

    @classmethod
    def from_model(cls, model: mujoco.MjModel, kinematics: ArmKinematics, home: ArrayLike) -> ArmModel:
        joints = [_find(model, mujoco.mjtObj.mjOBJ_JOINT, j) for j in JOINTS]
        acts = np.array([_find(model, mujoco.mjtObj.mjOBJ_ACTUATOR, a) for a in ACTUATORS], dtype=np.int64)
        return cls(
            kinematics=kinematics,
            qpos_adr=np.array([model.jnt_qposadr[j] for j in joints], dtype=np.int64),
            dof_adr=np.array([model.jnt_dofadr[j] for j in joints], dtype=np.int64),
            ctrl_adr=acts,
            kp=-model.actuator_biasprm[acts, 1].copy(),
            kv=-model.actuator_biasprm[acts, 2].copy(),
            home=np.asarray(home, dtype=float).copy(),
        )

    def solve(self, poses: ArrayLike, dt: float) -> IkSolution:
        """:func:`solve_ik` from ``home`` for tool-pose trajectories ``(B, n, 6)``, bit for bit, with less
        work where roll-outs share it.

        Identical trajectories (the check's draws of one policy, one trajectory against many object
        poses) are solved once: every step of the solver works row by row, and the one batch-wide
        test (the first pose's search stops when every row has converged) sees the same rows. When every
        roll-out starts at the same pose (the hand's pose now, as a decoded DMP does), the first pose's
        configuration is searched once per pose and kept (up to ``START_CACHE`` poses).
        """
        target = np.asarray(poses, dtype=float)
        if target.ndim != 3 or target.shape[0] < 1 or target.shape[1] < 1:
            return solve_ik(self.kinematics, target, dt, self.home, self.home, self.settings)
        groups: dict[bytes, int] = {}  # each distinct trajectory → its index among the distinct ones
        index = np.array([groups.setdefault(r.tobytes(), len(groups)) for r in target], dtype=np.int64)
        firsts = np.unique(index, return_index=True)[1]  # the first row of each
        unique = target[firsts] if len(groups) < len(index) else target
        solution = solve_ik(
            self.kinematics, unique, dt, self.home, self.home, self.settings, start=self._start(unique)
        )
        if unique is target:
            return solution
        return IkSolution(
            q=solution.q[index],
            position_error=solution.position_error[index],
            rotation_error=solution.rotation_error[index],
            joint_margin=solution.joint_margin[index],
        )

    def _start(self, poses: Array) -> Array | None:
        """The shared first pose's configuration (searched once, then kept), ``None`` if the roll-outs
        start at different poses or the poses are not valid (``solve_ik`` then says why)."""
        first = poses[:, 0]
        if first.shape[-1] != 6 or not np.all(first == first[0]) or not np.all(np.isfinite(first[0])):
            return None
        key = first[0].tobytes()
        q = self._starts.get(key)
        if q is None:
            q = start_configuration(self.kinematics, first[:1], self.home, self.home, self.settings)[0]
            if len(self._starts) >= START_CACHE:
                self._starts.pop(next(iter(self._starts)))
            self._starts[key] = q
        return q

    def track(self, path: ArrayLike, step: float, stride: int = 1) -> tuple[Array, IkSolution, IntArray]:
        """Joint positions ``(B, n, 7)`` for a tool-pose path ``(B, n, 6)`` sampled every ``step``
        seconds: the IK solves every ``stride``-th sample (and the last), the joints are interpolated
        linearly in between. Returns them with the IK solution at the solved samples and their indices
        (the speed limits hold per ``stride · step``; a shorter last interval is held to the same step)."""
        poses = np.asarray(path, dtype=float)
        n = poses.shape[1]
        knots = np.unique(np.concatenate([np.arange(0, n, stride), [n - 1]]))
        solution = self.solve(poses[:, knots], stride * step)
        return _interp_knots(knots, solution.q, n), solution, knots

    def joint_controls(self, q: Array, dt: float) -> Array:
        """Servo controls ``(B, n, 7)`` that make the servos follow ``q`` ``(B, n, 7)`` (one row per
        physics step of length ``dt``, each the target at the end of its step).

        A position servo ``kp (u − q) − kv q̇`` with ``u = q_d + (kv / kp) q̇_d`` is the servo with velocity
        feed-forward ``kp (q_d − q) + kv (q̇_d − q̇)``: it tracks without the lag of damping alone, and stays
        one control per joint (native roll-outs with ``control_spec = CTRL``).
        """
        qd = np.gradient(q, dt, axis=1) if q.shape[1] > 1 else np.zeros_like(q)
        return q + (self.kv / self.kp) * qd


def add_arm(
    spec: mujoco.MjSpec,
    base_pose: ArrayLike | None = None,
    *,
    contype: int = 2,
    conaffinity: int = 1,
) -> mujoco.MjsBody:
    """Add the arm's bodies, joints and collision capsules to ``spec``; returns link 7 (the hand's parent).

    Add the servos with :func:`add_servos` after everything else that has actuators, so that ``ctrl``
    starts with the hand's channels. With the default contact classes the arm collides with the table and
    the objects, never with itself or the hand. The links are gravity-compensated (as the robot's own
    controller does), so the servos only carry the motion and the load.
    """
    pose = np.asarray(BASE_POSE if base_pose is None else base_pose, dtype=float)
    base = spec.worldbody.add_body(name=BASE_BODY, pos=pose[:3], quat=frames.euler_to_quat(pose[3:6]))
    _inertial(base, BASE_INERTIAL)
    base.add_geom(
        name="arm_base_geom",
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        size=[0.11, 0.075, 0.0],
        pos=[0.0, 0.0, 0.075],
        rgba=list(_RGBA),
        contype=contype,
        conaffinity=conaffinity,
    )
    parent = base
    for i in range(NDOF):
        link = parent.add_body(name=LINKS[i], pos=LINK_POS[i], quat=LINK_QUAT[i], gravcomp=1.0)
        _inertial(link, LINK_INERTIALS[i])
        link.add_joint(
            name=JOINTS[i],
            type=mujoco.mjtJoint.mjJNT_HINGE,
            axis=[0.0, 0.0, 1.0],
            range=[-JOINT_LIMITS[i], JOINT_LIMITS[i]],
            limited=mujoco.mjtLimited.mjLIMITED_TRUE,
            armature=float(ARMATURE[i]),
        )
        end = LINK_POS[i + 1] if i + 1 < NDOF else np.array([0.0, 0.0, FLANGE])
        link.add_geom(
            name=f"{LINKS[i]}_geom",
            type=mujoco.mjtGeom.mjGEOM_CAPSULE,
            size=[LINK_RADII[i], 0.0, 0.0],
            fromto=[0.0, 0.0, 0.0, *end],
            rgba=list(_ACCENT if i % 2 == 1 else _RGBA),
            contype=contype,
            conaffinity=conaffinity,
        )
        parent = link
    return parent


def add_servos(spec: mujoco.MjSpec) -> None:
    """One position servo per joint (``SERVO_KP``, damping ``SERVO_KV``, torque-limited), unbounded
    controls (they carry the velocity feed-forward, see :meth:`ArmModel.joint_controls`)."""
    for i in range(NDOF):
        act = spec.add_actuator(name=ACTUATORS[i], target=JOINTS[i], trntype=mujoco.mjtTrn.mjTRN_JOINT)
        act.set_to_position(kp=float(SERVO_KP[i]), kv=float(SERVO_KV[i]))
        act.ctrllimited = mujoco.mjtLimited.mjLIMITED_FALSE
        act.forcerange = [-TORQUE_LIMITS[i], TORQUE_LIMITS[i]]
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE


def tool_mount() -> tuple[Array, Array]:
    """The tool point's position and quaternion in link 7's frame (where the hand's root body goes)."""
    quat = np.empty(4)
    mujoco.mju_mat2Quat(quat, tool_rotation(TOOL_MOUNT_YAW).ravel())
    return np.array([0.0, 0.0, FLANGE + FLANGE_TO_TOOL]), quat


def _inertial(body: mujoco.MjsBody, inertial: tuple[float, tuple[float, ...], tuple[float, ...]]) -> None:
    mass, ipos, inertia = inertial
    body.mass = mass
    body.ipos = list(ipos)
    body.inertia = list(inertia)
    body.explicitinertial = True


def _find(model: mujoco.MjModel, kind: mujoco.mjtObj, name: str) -> int:
    i = int(mujoco.mj_name2id(model, kind, name))
    if i < 0:
        raise RuntimeError(f"the arm scene has no {kind.name} named {name!r}")
    return i


def _cross(a: Array, b: Array) -> Array:
    """``a × b`` along the last axis (``np.cross`` is several times slower on small arrays): component
    ``k`` is ``a[k+1] b[k+2] − a[k+2] b[k+1]``, all three in one pass."""
    return a[..., _NEXT] * b[..., _AFTER] - a[..., _AFTER] * b[..., _NEXT]


_NEXT, _AFTER = np.array([1, 2, 0]), np.array([2, 0, 1])
_VEE_ROWS, _VEE_COLS = np.array([2, 0, 1]), np.array([1, 2, 0])
_EYE6 = np.eye(6)


def _vee(m: Array) -> Array:
    return m[..., _VEE_ROWS, _VEE_COLS]  # (m[2, 1], m[0, 2], m[1, 0])


def _quat_to_matrix(q: Sequence[float]) -> Array:
    out = np.empty(9)
    mujoco.mju_quat2Mat(out, np.asarray(q, dtype=float) / np.linalg.norm(q))
    return out.reshape(3, 3)
