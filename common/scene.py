"""The grasp scene, built in code with ``mujoco.MjSpec``: a table, the task objects and a floating hand.

One builder serves every world of the project (the input station's local model, the avatar's perceived
world on the farm, the simulated "true" robot world); they differ only in where the objects are.

Frames and conventions (``common.frames``): poses are ``(x, y, z, roll, pitch, yaw)``; quaternions
``(w, x, y, z)``. The table top is the plane ``z = 0``.

The hand
--------
A floating five-finger hand follows a mocap body (``hand_target``) through a weld constraint, as a robot
arm under Cartesian impedance control would. **The commanded frame is the tool point**: the 6-D trajectory's
pose *is* the mocap pose, and the hand's root body frame coincides with it. At orientation ``(0, 0, 0)``
the hand is palm-down, ready for a top grasp:

- the palm lies ``PALM_HEIGHT`` above the tool point (its underside facing ``−z``);
- the four fingers (index … little) hang from the ``+y`` edge of the palm in a row along ``x``; the thumb
  hangs from the ``−y`` edge at ``x = 0`` and opposes them; closing moves the fingertips towards the hand's
  ``y = 0`` plane;
- the tool point is between the open fingertips: centred in ``x`` and ``y``, at the height of the open
  fingertips. A top-grasp goal therefore puts the tool point where the object should be pinched, a little
  above the table (see :func:`grasp_pose`).

Each finger has a passive, spring-loaded abduction joint and three flexion joints coupled by one fixed
tendon under a position servo (underactuated, adaptive closing: when a phalanx is blocked the others go on
curling). The thumb's distal phalanx carries a flat pad (a thin capsule alone misses at small sideways
errors). Closing is commanded by one grip channel in ``[0, 1]`` (see :meth:`Scene.grip_to_ctrl`).

The arm scene
-------------
``build_scene(..., scene="arm")`` puts the same hand on the flange of a 7-DoF arm with the KUKA iiwa 14's
kinematics, joint limits and joint speed limits (:mod:`common.arm`, which also says where it stands and
why). The hand's root body is then a child of the arm's last link, the tool point convention is the same,
there is no mocap body and no weld (``mocap_id`` and ``hand_qpos_adr`` are −1), and ``ctrl`` holds the
hand's five channels followed by the seven joint servos. ``Scene.arm`` describes the arm (``None`` in the
floating scene). The hand–table and hand–object force sensors watch the whole arm (its links included).

Sensors (all native, read from ``sensordata``): per finger a contact sensor (the finger's subtree against
the target object's geom, ``found`` = number of contacts), the net hand–table and net hand–object contact
forces (world frame; a squeeze cancels in the latter, a push does not), and frame sensors on the target
object and the hand (``mjOBJ_XBODY``: the body frame, not the centre of mass).

The model is built once; per-episode object poses go into the initial state (:meth:`Scene.initial_state`),
so a farm worker builds its scene once and may draw a different object pose for every roll-out.

How forgiving the hand is, against a perception error (the DMP alone decoded for the perceived pose,
the object truly 1-5 cm off in eight directions), is measured in docs/measurements.md ("The DMP alone on
the floating hand, against a perception error"), with the script that measures it: the box fails across
the grasp first, the cylinder along the finger row from 2 cm. Moving the object, with the goal moved with
it, costs nothing on the floating hand (``tests/test_demo.py``).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import mujoco
import numpy as np
from numpy.typing import ArrayLike, NDArray

from common import arm as arm_module
from common import frames
from common.mujoco_log import route_log
from common.vocabulary import OBJECT_KINDS, SCENE_KINDS, SCENE_OBJECTS
from common.workspace import TABLE_HALF, check_pose, check_poses

route_log()  # a process a daemon spawned writes MuJoCo's warnings where the daemon's go (common.mujoco_log)

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]

TIMESTEP = 0.002
FINGERS = ("thumb", "index", "middle", "ring", "little")
HAND_BODY = "hand"
MOCAP_BODY = "hand_target"
TABLE_GEOM = "table"

# Hand geometry (metres, hand frame; see the module docstring).
PALM_HEIGHT = 0.10
PALM_HALF = (0.058, 0.077, 0.012)
FINGER_ROW_Y = 0.065
FINGER_X = (-0.033, -0.011, 0.011, 0.033)
FINGER_RADIUS = 0.0085
FINGER_SEGMENTS = (0.045, 0.030, 0.025)
THUMB_RADIUS = 0.0095
THUMB_SEGMENTS = (0.040, 0.030, 0.028)
THUMB_PAD_HALF = (0.020, 0.003, 0.013)
FLEX_RANGE = (0.0, 1.6)
ABDUCTION_RANGE = 0.25
ABDUCTION_STIFFNESS = 0.5  # Nm/rad: the open fingers keep their spread
FLEX_STIFFNESS = 0.03  # Nm/rad per flexion joint, towards PRESHAPE: shares the tendon's travel evenly
SERVO_KP = 1.0  # Nm/rad of tendon length: the open hand is stiff, not a brush
SERVO_FORCE = 0.5  # Nm: the most the tendon servo pulls (a fingertip force of a few newtons)
PRESHAPE = 0.05  # rest angle of each flexion joint (rad): the open hand, fingers nearly straight
GRIP_OPEN = 3 * PRESHAPE  # tendon length (sum of the three flexion angles, rad) commanded at grip = 0
GRIP_CLOSED = 3.9  # … and at grip = 1

# Contact classes: the hand collides with the world and the objects, never with itself.
_HAND_CONTYPE, _HAND_CONAFFINITY = 2, 1
_WORLD_CONTYPE, _WORLD_CONAFFINITY = 1, 3
_HAND_RGBA = (0.85, 0.75, 0.65, 1.0)


@dataclass(frozen=True)
class ObjectSpec:
    """A task object: its kind (``common.vocabulary.OBJECT_KINDS``, which gives its primitive shape), its
    size (MuJoCo geom sizes: half-extents of a box, radius and half-height of a cylinder), mass and colour,
    and its default place."""

    name: str
    kind: str
    size: tuple[float, ...]
    mass: float
    rgba: tuple[float, float, float, float]
    default_xy: tuple[float, float]

    def __post_init__(self) -> None:
        want = 2 if self.shape == "cylinder" else 3
        if len(self.size) != want:
            raise ValueError(f"object {self.name!r} ({self.shape}) needs {want} sizes, got {self.size!r}")

    @property
    def shape(self) -> str:
        """Its primitive: ``"box"`` or ``"cylinder"`` (its kind's)."""
        return OBJECT_KINDS[self.kind].shape

    @property
    def half_height(self) -> float:
        """Half its height when it stands upright on the table."""
        return self.size[1] if self.shape == "cylinder" else self.size[2]

    @property
    def rest_height(self) -> float:
        """Height of its body frame (its centre) above the table top when it rests upright."""
        return self.half_height

    @property
    def default_pose(self) -> Array:
        return np.array([self.default_xy[0], self.default_xy[1], self.rest_height, 0.0, 0.0, 0.0])


# The box (9 × 7.2 × 7 cm) lies with its long side along x (the finger row); its 7.2 cm side spans the grasp.
OBJECTS: dict[str, ObjectSpec] = {
    spec.name: spec
    for spec in (
        ObjectSpec("box", "box", (0.045, 0.036, 0.035), 0.20, (0.85, 0.45, 0.15, 1.0), (0.0, 0.0)),
        ObjectSpec("cylinder", "cylinder", (0.035, 0.05), 0.20, (0.2, 0.5, 0.85, 1.0), (0.0, 0.30)),
        ObjectSpec("cube1", "cube", (0.025, 0.025, 0.025), 0.10, (0.85, 0.2, 0.2, 1.0), (0.30, 0.0)),
        ObjectSpec("cube2", "cube", (0.025, 0.025, 0.025), 0.10, (0.2, 0.75, 0.3, 1.0), (0.30, 0.30)),
        ObjectSpec("cube3", "cube", (0.025, 0.025, 0.025), 0.10, (0.9, 0.8, 0.2, 1.0), (-0.30, 0.30)),
    )
}


@dataclass(frozen=True)
class PadSpec:
    """A flat target pad on the table: something to put an object on, which the hand does not grasp.

    It is a thin, heavy free body (so that its place, like an object's, is part of a roll-out's initial
    state and may differ per roll-out), not a mark painted on the table. ``size`` is its half-extents."""

    name: str
    size: tuple[float, float, float]
    mass: float
    rgba: tuple[float, float, float, float]
    default_xy: tuple[float, float]
    kind: None = None
    shape: str = "box"

    @property
    def half_height(self) -> float:
        return self.size[2]

    @property
    def rest_height(self) -> float:
        return self.size[2]

    @property
    def default_pose(self) -> Array:
        return np.array([self.default_xy[0], self.default_xy[1], self.rest_height, 0.0, 0.0, 0.0])


# The pad (10 × 10 cm, 4 mm thick, 1 kg) lies in front of the box, 30 cm towards -y; a place task puts an
# object on it. It is only in the scenes that ask for it (``build_scene(..., pads=("pad",))``).
PADS: dict[str, PadSpec] = {
    spec.name: spec
    for spec in (PadSpec("pad", (0.05, 0.05, 0.002), 1.0, (0.3, 0.35, 0.6, 1.0), (0.0, -0.30)),)
}
DEFAULT_HAND_POSE = np.array([-0.25, -0.15, 0.30, 0.0, 0.0, 0.0])  # where demonstrations start
DEFAULT_HAND_POSE.flags.writeable = False
GRASP_CLEARANCE = 0.022  # tool point height above the table in a top grasp


def _check_registered() -> None:
    """The scene's objects and pads are the vocabulary's scene objects, with the same kinds (the wire
    validates the names a task refers to against the vocabulary, which cannot import this module)."""
    bodies: list[tuple[str, ObjectSpec | PadSpec]] = [*OBJECTS.items(), *PADS.items()]
    for name, spec in bodies:
        entry = SCENE_OBJECTS.get(name)
        if entry is None or entry.kind != spec.kind:
            raise RuntimeError(
                f"scene body {name!r} ({spec.kind}) is not registered as such in SCENE_OBJECTS"
            )


_check_registered()


def body_spec(name: str) -> ObjectSpec | PadSpec:
    """The geometry of a scene body a task may refer to, by name: an object (``OBJECTS``) or a pad
    (``PADS``). Kinds are not resolved here: a step names its object exactly."""
    spec = OBJECTS.get(name) or PADS.get(name)
    if spec is None:
        known = sorted({*OBJECTS, *PADS})
        raise ValueError(f"unknown scene object {name!r}; expected one of {known}")
    return spec


def support_top(name: str, pose: ArrayLike) -> Array:
    """The centre of the top face of body ``name`` at ``pose`` ``(3,)``, world frame: where the centre of
    the bottom of an object put on it goes (the body's own ``+z`` face, as it rests upright)."""
    spec = body_spec(name)
    p = check_pose("pose", pose)
    return frames.pose_to_matrix(p)[:3, :3] @ np.array([0.0, 0.0, spec.half_height]) + p[:3]


def resolve_object(target: str) -> str:
    """The object name for ``target``, which may be a name (``cube2``) or a kind (``cube`` → ``cube1``)."""
    if target in OBJECTS:
        return target
    for spec in OBJECTS.values():
        if spec.kind == target:
            return spec.name
    known = sorted({*OBJECTS, *OBJECT_KINDS.names()})
    raise ValueError(f"unknown object {target!r}; expected one of {known}")


def grasp_pose(target: str, object_pose: ArrayLike) -> Array:
    """The top-grasp goal pose of the tool point for ``target`` at ``object_pose``.

    The tool point goes ``GRASP_CLEARANCE`` above the table under the object's centre, with the hand's yaw
    equal to the object's (the finger row along the object's x axis). The offset is expressed in the
    object's frame, so for an object that is upright it is the same grasp wherever the object stands.
    """
    spec = OBJECTS[resolve_object(target)]
    pose = check_pose("object_pose", object_pose)
    offset = np.array([0.0, 0.0, GRASP_CLEARANCE - spec.rest_height, 0.0, 0.0, 0.0])
    goal = frames.matrix_to_pose(frames.pose_to_matrix(pose) @ frames.pose_to_matrix(offset))
    goal[3:6] = frames.nearest_angles(goal[3:6], pose[3:6])
    return goal


@dataclass(frozen=True)
class Scene:
    """A compiled grasp scene and the names and addresses the rest of the project needs.

    ``finger_contact_adr[i]`` is the ``sensordata`` index of the number of contacts between finger
    ``FINGERS[i]`` and the target object; ``table_force_adr`` and ``object_force_adr`` start the
    3-vectors of the net hand–table and hand–object contact forces (world frame);
    ``object_pos_adr``/``object_quat_adr`` the target's body-frame position and orientation;
    ``hand_pos_adr`` the hand's root (tool point) position. ``mocap_id`` indexes ``MjData.mocap_pos``;
    ``object_body_ids``, ``object_joint_ids`` (free joints), ``object_qpos_adrs`` and ``rest_heights``
    are by object name (pads included, when the scene has any: ``pads``). ``body_pos_adr`` and
    ``body_quat_adr`` start every task body's position and orientation sensors, when the scene was built
    with ``pose_sensors`` (else they are empty).
    """

    model: mujoco.MjModel
    target: str
    objects: tuple[str, ...]
    object_poses: Mapping[str, Array]
    mocap_id: int
    hand_body_id: int
    hand_qpos_adr: int
    object_body_ids: Mapping[str, int]
    object_joint_ids: Mapping[str, int]
    object_qpos_adrs: Mapping[str, int]
    finger_contact_adr: IntArray
    table_force_adr: int
    object_force_adr: int
    object_pos_adr: int
    object_quat_adr: int
    hand_pos_adr: int
    fingers: tuple[str, ...] = FINGERS
    rest_heights: Mapping[str, float] = field(default_factory=dict)
    arm: arm_module.ArmModel | None = None
    pads: tuple[str, ...] = ()
    body_pos_adr: Mapping[str, int] = field(default_factory=dict)
    body_quat_adr: Mapping[str, int] = field(default_factory=dict)

    @property
    def bodies(self) -> tuple[str, ...]:
        """Every task body: the objects, then the pads (the order of their free joints in ``qpos``)."""
        return (*self.objects, *self.pads)

    @property
    def kind(self) -> str:
        """``"floating"`` (the hand follows a mocap body) or ``"arm"`` (the hand is carried by the arm)."""
        return "floating" if self.arm is None else "arm"

    @property
    def target_spec(self) -> ObjectSpec:
        return OBJECTS[self.target]

    @property
    def target_pose(self) -> Array:
        """The target's pose this scene was built with (the pose of this world)."""
        return self.object_poses[self.target].copy()

    @property
    def object_body_id(self) -> int:
        return self.object_body_ids[self.target]

    @property
    def object_qpos_adr(self) -> int:
        return self.object_qpos_adrs[self.target]

    @property
    def nu(self) -> int:
        return int(self.model.nu)

    @property
    def nstate(self) -> int:
        return int(mujoco.mj_stateSize(self.model, mujoco.mjtState.mjSTATE_FULLPHYSICS))

    def grip_to_ctrl(self, grip: ArrayLike) -> Array:
        """The hand's actuator controls ``(..., 5)`` for a grip command ``(...)`` in [0, 1] (0 open, 1
        closed): all of ``ctrl`` in the floating scene, its first five channels in the arm scene."""
        g = np.clip(np.asarray(grip, dtype=float), 0.0, 1.0)
        return np.repeat(g[..., None], len(FINGERS), axis=-1) * (GRIP_CLOSED - GRIP_OPEN) + GRIP_OPEN

    def initial_state(
        self, hand_pose: ArrayLike | None = None, object_pose: ArrayLike | None = None
    ) -> Array:
        """A full-physics state ``(nstate,)``: everything at rest, the hand at ``hand_pose`` (default
        ``DEFAULT_HAND_POSE``), the target object at ``object_pose`` (default: this world's pose).

        The mocap target is not part of a MuJoCo state: whoever steps the model commands it (the
        simulator does so at every step, starting at the trajectory's first pose, where the hand is).
        In the arm scene the arm takes the inverse-kinematics configuration of ``hand_pose``.
        """
        hand = DEFAULT_HAND_POSE if hand_pose is None else check_pose("hand_pose", hand_pose)
        obj = None if object_pose is None else check_pose("object_pose", object_pose)
        return self.initial_states(hand[None], None if obj is None else obj[None])[0]

    def initial_states(
        self,
        hand_poses: ArrayLike,
        object_poses: ArrayLike | None = None,
        arm_qpos: ArrayLike | None = None,
    ) -> Array:
        """Initial states ``(B, nstate)`` for hand poses ``(B, 6)`` and optional target poses ``(B, 6)``.

        In the arm scene ``arm_qpos`` ``(B, 7)`` gives the arm's joints directly (the simulator passes the
        first sample of its joint trajectory); without it they come from the inverse kinematics of the hand
        poses (the nearest configuration when a pose is out of reach).
        """
        hands = check_poses("hand_poses", hand_poses)
        b = hands.shape[0]
        objs = None if object_poses is None else check_poses("object_poses", object_poses, b)
        joints = None if self.arm is None else self._arm_qpos(hands, arm_qpos)
        data = mujoco.MjData(self.model)
        spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
        out = np.empty((b, self.nstate))
        for i in range(b):
            mujoco.mj_resetData(self.model, data)
            if joints is None:
                _set_free_pose(data, self.hand_qpos_adr, hands[i])
            else:
                assert self.arm is not None
                data.qpos[self.arm.qpos_adr] = joints[i]
            if objs is not None:
                _set_free_pose(data, self.object_qpos_adr, objs[i])
            mujoco.mj_getState(self.model, data, out[i], spec)
        return out

    def _arm_qpos(self, hands: Array, arm_qpos: ArrayLike | None) -> Array:
        assert self.arm is not None
        if arm_qpos is None:
            return self.arm.solve(hands[:, None, :], TIMESTEP).q[:, 0]
        q = np.asarray(arm_qpos, dtype=float)
        if q.shape != (hands.shape[0], arm_module.NDOF) or not np.all(np.isfinite(q)):
            raise ValueError(f"arm_qpos must be finite with shape ({hands.shape[0]}, 7), got {q.shape}")
        return q


def build_scene(
    target: str = "box",
    object_poses: Mapping[str, ArrayLike] | None = None,
    objects: Sequence[str] | None = None,
    scene: str = "floating",
    *,
    pads: Sequence[str] = (),
    pose_sensors: bool = False,
) -> Scene:
    """Build and compile the grasp scene.

    ``target`` is the object the fingers' contact sensors watch (a name or a kind, see
    :func:`resolve_object`); ``object_poses`` overrides default poses by name (or kind, or a pad's name);
    ``objects`` selects which task objects exist (default all five; the target is always included);
    ``scene`` is ``"floating"`` (the hand on a mocap body) or ``"arm"`` (the hand on the 7-DoF arm,
    :mod:`common.arm`). ``pads`` adds target pads (``PADS``; none by default). ``pose_sensors`` adds a
    position and an orientation sensor on every task body (what a task of several steps judges its
    placements by; off by default, so the grasp scenes keep their sensors).

    Scenes built with the same ``objects`` and ``pads`` (in the same order) have the same bodies and the
    same state layout whatever their target, so a state of one is a state of the other.
    """
    if scene not in SCENE_KINDS:
        raise ValueError(f"unknown scene {scene!r}; expected one of {list(SCENE_KINDS.names())}")
    name = resolve_object(target)
    names = tuple(OBJECTS) if objects is None else tuple(dict.fromkeys(resolve_object(o) for o in objects))
    if name not in names:
        names = (name, *names)
    pad_names = tuple(dict.fromkeys(pads))
    for pad in pad_names:
        if pad not in PADS:
            raise ValueError(f"unknown pad {pad!r}; expected one of {sorted(PADS)}")
    poses = {n: OBJECTS[n].default_pose for n in names} | {n: PADS[n].default_pose for n in pad_names}
    for key, pose in (object_poses or {}).items():
        obj = key if key in PADS else resolve_object(key)
        if obj not in poses:
            raise ValueError(
                f"object_poses names {key!r}, which is not in this scene's objects {(*names, *pad_names)}"
            )
        poses[obj] = check_pose(f"object_poses[{key!r}]", pose)
    spec = _make_spec(name, names, poses, scene, pad_names, pose_sensors)
    model = spec.compile()
    return _describe(model, name, names, poses, scene, pad_names, pose_sensors)


# ---------------------------------------------------------------------------------------------- building
def _make_spec(
    target: str,
    names: tuple[str, ...],
    poses: Mapping[str, Array],
    kind: str = "floating",
    pads: tuple[str, ...] = (),
    pose_sensors: bool = False,
) -> mujoco.MjSpec:
    spec = mujoco.MjSpec()
    spec.modelname = "mmt_grasp"
    spec.compiler.degree = False
    _set_options(spec)
    _add_visuals(spec)
    _add_table(spec)
    for n in names:
        _add_object(spec, OBJECTS[n], poses[n])
    for n in pads:
        _add_object(spec, PADS[n], poses[n])
    if kind == "arm":
        _add_arm_hand(spec)
    else:
        _add_hand(spec)
    _add_sensors(spec, target, kind)
    if pose_sensors:
        _add_pose_sensors(spec, (*names, *pads))
    return spec


def _set_options(spec: mujoco.MjSpec) -> None:
    opt = spec.option
    opt.timestep = TIMESTEP
    opt.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    opt.cone = mujoco.mjtCone.mjCONE_ELLIPTIC
    opt.impratio = 5.0
    opt.iterations = 50
    opt.ls_iterations = 20
    opt.jacobian = mujoco.mjtJacobian.mjJAC_SPARSE  # ~10 % faster than dense with five free objects


def _add_visuals(spec: mujoco.MjSpec) -> None:
    spec.visual.global_.offwidth = 1280
    spec.visual.global_.offheight = 960
    spec.visual.headlight.ambient = [0.35, 0.35, 0.35]
    spec.visual.headlight.diffuse = [0.45, 0.45, 0.45]
    spec.worldbody.add_light(pos=[0.3, -0.5, 1.5], dir=[-0.2, 0.3, -1.0], castshadow=True)
    spec.worldbody.add_camera(
        name="overview", pos=[0.55, -0.75, 0.55], xyaxes=[0.8, 0.6, 0.0, -0.25, 0.33, 0.91]
    )


def _add_table(spec: mujoco.MjSpec) -> None:
    """The table top is a plane (cheap contacts); a box below it only shows the table's thickness."""
    spec.worldbody.add_geom(
        name=TABLE_GEOM,
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=[TABLE_HALF, TABLE_HALF, 0.05],
        rgba=[0.55, 0.45, 0.35, 1.0],
        contype=_WORLD_CONTYPE,
        conaffinity=_WORLD_CONAFFINITY,
    )
    spec.worldbody.add_geom(
        name="table_body",
        type=mujoco.mjtGeom.mjGEOM_BOX,
        size=[TABLE_HALF, TABLE_HALF, 0.02],
        pos=[0.0, 0.0, -0.0205],
        rgba=[0.45, 0.36, 0.28, 1.0],
        contype=0,
        conaffinity=0,
    )


def _add_object(spec: mujoco.MjSpec, obj: ObjectSpec | PadSpec, pose: Array) -> None:
    body = spec.worldbody.add_body(name=obj.name, pos=pose[:3], quat=frames.euler_to_quat(pose[3:6]))
    body.add_freejoint(name=f"{obj.name}_free")
    cylinder = obj.shape == "cylinder"
    gtype = mujoco.mjtGeom.mjGEOM_CYLINDER if cylinder else mujoco.mjtGeom.mjGEOM_BOX
    size = [obj.size[0], obj.size[1], 0.0] if cylinder else list(obj.size)
    body.add_geom(
        name=f"{obj.name}_geom",
        type=gtype,
        size=size,
        mass=obj.mass,
        rgba=list(obj.rgba),
        friction=[1.0, 0.01, 0.0001],
        contype=_WORLD_CONTYPE,
        conaffinity=_WORLD_CONAFFINITY,
    )


def _add_hand(spec: mujoco.MjSpec) -> None:
    pose = DEFAULT_HAND_POSE
    quat = frames.euler_to_quat(pose[3:6])
    spec.worldbody.add_body(name=MOCAP_BODY, mocap=True, pos=pose[:3], quat=quat)
    hand = spec.worldbody.add_body(name=HAND_BODY, pos=pose[:3], quat=quat, gravcomp=1.0)
    hand.add_freejoint(name=f"{HAND_BODY}_free")
    _build_hand(spec, hand)
    eq = spec.add_equality(
        name="hand_weld",
        type=mujoco.mjtEq.mjEQ_WELD,
        objtype=mujoco.mjtObj.mjOBJ_BODY,
        name1=HAND_BODY,
        name2=MOCAP_BODY,
    )
    eq.data = np.array([0, 0, 0, 0, 0, 0, 1, 0, 0, 0, 1, 0], dtype=float)
    eq.solref = [0.02, 1.0]


def _add_arm_hand(spec: mujoco.MjSpec) -> None:
    """The arm (:func:`common.arm.add_arm`) with the hand on its flange, then the arm's servos."""
    link7 = arm_module.add_arm(spec, contype=_HAND_CONTYPE, conaffinity=_HAND_CONAFFINITY)
    pos, quat = arm_module.tool_mount()
    hand = link7.add_body(name=HAND_BODY, pos=pos, quat=quat, gravcomp=1.0)
    _build_hand(spec, hand)
    arm_module.add_servos(spec)


def _build_hand(spec: mujoco.MjSpec, hand: mujoco.MjsBody) -> None:
    """The hand's tool site, palm, wrist stand-in and fingers on its root body ``hand``."""
    hand.add_site(name="tool", size=[0.004, 0.0, 0.0], rgba=[1.0, 0.0, 0.0, 0.6])
    _hand_geom(
        hand,
        "palm",
        mujoco.mjtGeom.mjGEOM_BOX,
        size=list(PALM_HALF),
        pos=[0.0, 0.0, PALM_HEIGHT + PALM_HALF[2]],
    )
    hand.add_geom(  # the palm's mass, not colliding: a wrist stand-in that keeps the hand's inertia sane
        type=mujoco.mjtGeom.mjGEOM_CYLINDER,
        size=[0.03, 0.03, 0.0],
        pos=[0.0, 0.0, PALM_HEIGHT + 0.055],
        mass=0.4,
        contype=0,
        conaffinity=0,
        rgba=[0.3, 0.3, 0.35, 1.0],
    )
    base_z = PALM_HEIGHT
    for i, x in enumerate(FINGER_X):
        _add_finger(spec, hand, FINGERS[i + 1], np.array([x, FINGER_ROW_Y, base_z]), side=+1.0)
    _add_finger(spec, hand, "thumb", np.array([0.0, -FINGER_ROW_Y, base_z]), side=-1.0)


def _add_finger(spec: mujoco.MjSpec, hand: mujoco.MjsBody, finger: str, base: Array, side: float) -> None:
    """One finger hanging down from ``base``; ``side`` +1 for the fingers (at +y, closing towards −y),
    −1 for the thumb (at −y, closing towards +y)."""
    is_thumb = finger == "thumb"
    segments = THUMB_SEGMENTS if is_thumb else FINGER_SEGMENTS
    radius = THUMB_RADIUS if is_thumb else FINGER_RADIUS
    root = hand.add_body(name=f"{finger}_base", pos=base, gravcomp=1.0)
    root.add_joint(
        name=f"{finger}_abduction",
        type=mujoco.mjtJoint.mjJNT_HINGE,
        axis=[0.0, 1.0, 0.0],
        range=[-ABDUCTION_RANGE, ABDUCTION_RANGE],
        limited=mujoco.mjtLimited.mjLIMITED_TRUE,
        stiffness=ABDUCTION_STIFFNESS,
        damping=0.02,
        armature=0.0005,
    )
    root.add_geom(  # visual only: the knuckle never reaches an object in a top grasp
        name=f"{finger}_knuckle",
        type=mujoco.mjtGeom.mjGEOM_SPHERE,
        size=[radius * 1.05, 0, 0],
        density=600.0,
        contype=0,
        conaffinity=0,
        rgba=list(_HAND_RGBA),
    )
    parent = root
    tendon = spec.add_tendon(name=f"{finger}_tendon")
    for k, length in enumerate(segments):
        body = parent.add_body(name=f"{finger}_{k + 1}", pos=[0.0, 0.0, 0.0 if k == 0 else -segments[k - 1]])
        body.gravcomp = 1.0
        body.add_joint(
            name=f"{finger}_flex{k + 1}",
            type=mujoco.mjtJoint.mjJNT_HINGE,
            axis=[-side, 0.0, 0.0],
            range=list(FLEX_RANGE),
            limited=mujoco.mjtLimited.mjLIMITED_TRUE,
            stiffness=FLEX_STIFFNESS,
            springref=PRESHAPE,
            damping=0.004,
            armature=0.0003,
        )
        _hand_geom(
            body,
            f"{finger}_{k + 1}_geom",
            mujoco.mjtGeom.mjGEOM_CAPSULE,
            size=[radius, 0, 0],
            fromto=[0.0, 0.0, 0.0, 0.0, 0.0, -length],
        )
        if is_thumb and k == len(segments) - 1:
            _hand_geom(
                body,
                "thumb_pad",
                mujoco.mjtGeom.mjGEOM_BOX,
                size=list(THUMB_PAD_HALF),
                pos=[0.0, side * -(radius - THUMB_PAD_HALF[1]), -0.55 * length],
            )
        tendon.wrap_joint(f"{finger}_flex{k + 1}", 1.0)
        parent = body
    act = spec.add_actuator(
        name=f"{finger}_close", target=f"{finger}_tendon", trntype=mujoco.mjtTrn.mjTRN_TENDON
    )
    act.set_to_position(kp=SERVO_KP, kv=0.02)
    act.ctrlrange = [GRIP_OPEN, GRIP_CLOSED]
    act.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
    act.forcerange = [-SERVO_FORCE, SERVO_FORCE]
    act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE


def _hand_geom(body: mujoco.MjsBody, name: str, gtype: mujoco.mjtGeom, **kw: object) -> None:
    body.add_geom(
        name=name,
        type=gtype,
        contype=_HAND_CONTYPE,
        conaffinity=_HAND_CONAFFINITY,
        condim=4,
        friction=[1.0, 0.01, 0.0001],
        density=600.0,
        rgba=list(_HAND_RGBA),
        **kw,
    )


def _add_sensors(spec: mujoco.MjSpec, target: str, kind: str = "floating") -> None:
    found = 1  # contact data bit "found": the number of matching contacts
    force = 2
    robot = arm_module.LINKS[0] if kind == "arm" else HAND_BODY  # subtree: the arm carries the hand
    for finger in FINGERS:
        spec.add_sensor(
            name=f"{finger}_contact",
            type=mujoco.mjtSensor.mjSENS_CONTACT,
            objtype=mujoco.mjtObj.mjOBJ_XBODY,
            objname=f"{finger}_base",
            reftype=mujoco.mjtObj.mjOBJ_GEOM,
            refname=f"{target}_geom",
            intprm=[found, 0, 1],
        )
    spec.add_sensor(  # net hand–table contact force (world frame): reduce = netforce
        name="table_force",
        type=mujoco.mjtSensor.mjSENS_CONTACT,
        objtype=mujoco.mjtObj.mjOBJ_XBODY,
        objname=robot,
        reftype=mujoco.mjtObj.mjOBJ_GEOM,
        refname=TABLE_GEOM,
        intprm=[force, 3, 1],
    )
    spec.add_sensor(  # net hand–object contact force (world frame): a squeeze cancels out, a push does not
        name="object_force",
        type=mujoco.mjtSensor.mjSENS_CONTACT,
        objtype=mujoco.mjtObj.mjOBJ_XBODY,
        objname=robot,
        reftype=mujoco.mjtObj.mjOBJ_GEOM,
        refname=f"{target}_geom",
        intprm=[force, 3, 1],
    )
    for sensor, stype in (
        ("object_pos", mujoco.mjtSensor.mjSENS_FRAMEPOS),
        ("object_quat", mujoco.mjtSensor.mjSENS_FRAMEQUAT),
    ):
        spec.add_sensor(name=sensor, type=stype, objtype=mujoco.mjtObj.mjOBJ_XBODY, objname=target)
    spec.add_sensor(
        name="hand_pos",
        type=mujoco.mjtSensor.mjSENS_FRAMEPOS,
        objtype=mujoco.mjtObj.mjOBJ_XBODY,
        objname=HAND_BODY,
    )


def _add_pose_sensors(spec: mujoco.MjSpec, bodies: tuple[str, ...]) -> None:
    """A position and an orientation sensor (the body frame, ``mjOBJ_XBODY``) on each of ``bodies``."""
    for body in bodies:
        for suffix, stype in (
            ("pos", mujoco.mjtSensor.mjSENS_FRAMEPOS),
            ("quat", mujoco.mjtSensor.mjSENS_FRAMEQUAT),
        ):
            spec.add_sensor(
                name=f"{body}_{suffix}", type=stype, objtype=mujoco.mjtObj.mjOBJ_XBODY, objname=body
            )


def _describe(
    model: mujoco.MjModel,
    target: str,
    names: tuple[str, ...],
    poses: Mapping[str, Array],
    kind: str = "floating",
    pads: tuple[str, ...] = (),
    pose_sensors: bool = False,
) -> Scene:
    def find(kind: mujoco.mjtObj, n: str) -> int:
        i = int(mujoco.mj_name2id(model, kind, n))
        if i < 0:  # a builder bug, not a user error: every name below is created by this module
            raise RuntimeError(f"the grasp scene has no {kind.name} named {n!r}")
        return i

    def body(n: str) -> int:
        return find(mujoco.mjtObj.mjOBJ_BODY, n)

    def joint(n: str) -> int:
        return find(mujoco.mjtObj.mjOBJ_JOINT, n)

    def qadr(n: str) -> int:
        return int(model.jnt_qposadr[joint(n)])

    def sadr(n: str) -> int:
        return int(model.sensor_adr[find(mujoco.mjtObj.mjOBJ_SENSOR, n)])

    floating = kind == "floating"
    bodies = (*names, *pads)
    return Scene(
        model=model,
        target=target,
        objects=names,
        object_poses={n: np.array(p, dtype=float) for n, p in poses.items()},
        mocap_id=int(model.body_mocapid[body(MOCAP_BODY)]) if floating else -1,
        hand_body_id=body(HAND_BODY),
        hand_qpos_adr=qadr(f"{HAND_BODY}_free") if floating else -1,
        object_body_ids={n: body(n) for n in bodies},
        object_joint_ids={n: joint(f"{n}_free") for n in bodies},
        object_qpos_adrs={n: qadr(f"{n}_free") for n in bodies},
        finger_contact_adr=np.array([sadr(f"{f}_contact") for f in FINGERS], dtype=np.int64),
        table_force_adr=sadr("table_force"),
        object_force_adr=sadr("object_force"),
        object_pos_adr=sadr("object_pos"),
        object_quat_adr=sadr("object_quat"),
        hand_pos_adr=sadr("hand_pos"),
        rest_heights={n: OBJECTS[n].rest_height for n in names} | {n: PADS[n].rest_height for n in pads},
        arm=None
        if floating
        else arm_module.ArmModel.from_model(model, arm_module.ArmKinematics.iiwa14(), arm_module.HOME),
        pads=pads,
        body_pos_adr={n: sadr(f"{n}_pos") for n in bodies} if pose_sensors else {},
        body_quat_adr={n: sadr(f"{n}_quat") for n in bodies} if pose_sensors else {},
    )


# ---------------------------------------------------------------------------------------------- helpers
def _set_free_pose(data: mujoco.MjData, adr: int, pose: Array) -> None:
    data.qpos[adr : adr + 3] = pose[:3]
    data.qpos[adr + 3 : adr + 7] = frames.euler_to_quat(pose[3:6])
