"""What the avatar and a robot driver say to each other over the remote site's local Zenoh keys.

The robot driver (:mod:`avatar_station.robot_driver`, or a hardware driver speaking the same protocol)
serves queryables under ``mmt/avatar/robot``; the avatar's :class:`~avatar_station.robot_client.RobotClient`
asks them. These keys are local to the remote site: the netem relay forwards only ``mmt/up/**`` and
``mmt/down/**``, and the site router's access control keeps ``mmt/avatar/**`` between the site's own nodes,
so nothing here crosses the link (docs/architecture.md#the-stations-and-the-link)::

    mmt/avatar/robot/state             the driver's state: boot id, scene, hand, joints, busy, job
    mmt/avatar/robot/cmd/<op>          begin_job, end_job, hand_pose, perceive, world_state, execute,
                                       begin_task, execute_step

Every payload is a msgpack map. A request carries ``v`` (:data:`VERSION`) and its arguments; a command
also carries the ``job`` it belongs to (``{"target", "demo_pose"}`` or nil), so a driver restarted in the
middle of a job re-enters it before it acts (a restart never makes a job run in a world it did not begin);
an ``execute`` carries a ``request`` id, so a retried one is answered from the driver's memory instead of
being run twice. A reply carries ``ok``, the driver's ``boot`` id (new at every start) and either the
result or ``reason`` (a short code) and ``error`` (for people).

A task of several steps (docs/architecture.md#tasks-of-several-steps) begins with ``begin_task``
(``bodies``: the objects and pads it names, ``support``: the body the world may move) and runs one
``execute_step`` per step (``kind``, ``object``, ``support``, ``trajectory``, ``dt``, ``timing`` a
:class:`~common.sequence.StepTiming` map, ``dwell``, a ``request`` id); the driver's world persists from
one step to the next, and the reply carries the step's ``success``, its measured ``metrics`` and the
``hand`` pose it ended at. Its job context carries ``bodies`` and ``support``: a driver restarted in the
middle of a task begins its world afresh (the steps done before the restart are lost with the process).

Both sides validate everything they receive (:class:`ProtocolError`, with a reason code): a pose that is
not 6 finite numbers, an array of the wrong shape, a NaN anywhere, an object the scene does not know, a
sensor record that does not hold together (:class:`~avatar_station.evidence.SensorRecord`). The driver
refuses a bad request with a reply saying why; the avatar refuses a bad reply, and the job that asked fails
with that reason (the daemon keeps running). Everything here is pure: bytes in, typed values out.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any, Final, TypeVar

import msgpack
import numpy as np
from numpy.typing import NDArray

from avatar_station.evidence import SensorRecord
from avatar_station.robot import Deployment, Perception, StepCommand, StepDeployment
from common.scene import OBJECTS, PADS, resolve_object
from common.sequence import StepTiming
from common.sim import GraspTiming
from common.vocabulary import STEP_KINDS

Array = NDArray[np.float64]
T = TypeVar("T")
VERSION: Final = 1
ROBOT_ROOT: Final = "mmt/avatar/robot"
STATE_KEY: Final = f"{ROBOT_ROOT}/state"
COMMANDS: Final = (
    "begin_job",
    "end_job",
    "hand_pose",
    "perceive",
    "world_state",
    "execute",
    "begin_task",
    "execute_step",
)
COMMAND_KEYS: Final = f"{ROBOT_ROOT}/cmd/*"
MAX_PAYLOAD: Final = 8 * 1024 * 1024
MAX_STEPS: Final = 100_000
"""The longest reach trajectory a driver accepts (steps)."""
MAX_BODIES: Final = 8
"""The most bodies a task world holds."""
MAX_DWELL: Final = 10.0
"""s: the longest wait after a place a driver accepts."""
MAX_METRICS: Final = 32
"""The most measured quantities a step's reply may carry."""


def command_key(op: str) -> str:
    """The key of command ``op`` (one of :data:`COMMANDS`)."""
    if op not in COMMANDS:
        raise ValueError(f"unknown robot command {op!r} (known: {', '.join(COMMANDS)})")
    return f"{ROBOT_ROOT}/cmd/{op}"


class ProtocolError(ValueError):
    """A request or reply that is refused: ``reason`` is a short code (``bad_payload``, ``bad_pose``,
    ``bad_shape``, ``not_finite``, ``unknown_object``, ``bad_record``, ``unknown_command``, ``version``,
    ``refused``), the message says what exactly."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(f"{reason}: {message}")
        self.reason = reason
        self.message = message


# ---------------------------------------------------------------------------------------------- bytes
def pack(data: Mapping[str, Any]) -> bytes:
    """A map as msgpack bytes (floats stay floats; NaN is packed as it is, and refused on the other side)."""
    return msgpack.packb(dict(data), use_bin_type=True)


def unpack(payload: bytes, *, what: str) -> dict[str, Any]:
    """The msgpack map in ``payload`` (:class:`ProtocolError` ``bad_payload`` otherwise)."""
    if len(payload) > MAX_PAYLOAD:
        raise ProtocolError("bad_payload", f"{what} is {len(payload)} bytes, over {MAX_PAYLOAD}")
    try:
        data = msgpack.unpackb(payload, raw=False, strict_map_key=True)
    except Exception as exc:
        raise ProtocolError("bad_payload", f"{what} is not msgpack: {exc}") from None
    if not isinstance(data, dict):
        raise ProtocolError("bad_payload", f"{what} must be a map, got {type(data).__name__}")
    return data


# ---------------------------------------------------------------------------------------------- values
def _number(value: Any, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ProtocolError("bad_payload", f"{name} must be a number, got {type(value).__name__}")
    if not math.isfinite(value):
        raise ProtocolError("not_finite", f"{name} is {value!r}")
    return float(value)


def floats(value: Any, shape: tuple[int, ...], name: str) -> Array:
    """``value`` (nested lists of numbers) as a float array of ``shape`` (-1: any length ≥ 1), finite."""
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ProtocolError("bad_shape", f"{name} must be an array of numbers of shape {shape}") from None
    if isinstance(value, str | bytes) or arr.ndim != len(shape):
        raise ProtocolError("bad_shape", f"{name} must have shape {shape}, got {arr.shape}")
    for got, want in zip(arr.shape, shape, strict=True):
        if (want == -1 and got < 1) or (want != -1 and got != want):
            raise ProtocolError("bad_shape", f"{name} must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ProtocolError("not_finite", f"{name} holds NaN or infinite values")
    return arr


def pose(value: Any, name: str = "pose") -> Array:
    """A 6-D pose (x, y, z, roll, pitch, yaw): 6 finite numbers."""
    try:
        return floats(value, (6,), name)
    except ProtocolError as exc:
        raise ProtocolError("bad_pose" if exc.reason == "bad_shape" else exc.reason, exc.message) from None


def object_name(value: Any, name: str = "object") -> str:
    """An object the scene knows (its canonical name)."""
    if not isinstance(value, str):
        raise ProtocolError("unknown_object", f"{name} must be an object name, got {type(value).__name__}")
    try:
        return resolve_object(value)
    except (KeyError, ValueError):
        known = ", ".join(OBJECTS)
        message = f"{name} {value[:64]!r} is not an object of the scene ({known})"
        raise ProtocolError("unknown_object", message) from None


def body_name(value: Any, name: str = "body") -> str:
    """An object (its canonical name) or a pad the scene knows: what a task's perception may name."""
    if isinstance(value, str) and value in PADS:
        return value
    try:
        return object_name(value, name)
    except ProtocolError:
        known = ", ".join([*OBJECTS, *PADS])
        shown = value[:64] if isinstance(value, str) else type(value).__name__
        raise ProtocolError(
            "unknown_object", f"{name} {shown!r} is not a body of the scene ({known})"
        ) from None


def _plain(a: Array) -> list[Any]:
    return np.asarray(a, dtype=float).tolist()


# ---------------------------------------------------------------------------------------------- requests
@dataclass(frozen=True)
class JobContext:
    """The job a command belongs to: the object it is for and the pose its demonstration claims; for a
    task of several steps, its ``bodies`` and the ``support`` its world may move (module docstring)."""

    target: str
    demo_pose: tuple[float, ...]
    bodies: tuple[str, ...] = ()
    support: str | None = None

    def to_plain(self) -> dict[str, Any]:
        out: dict[str, Any] = {"target": self.target, "demo_pose": list(self.demo_pose)}
        if self.bodies:
            out.update(bodies=list(self.bodies), support=self.support)
        return out

    @classmethod
    def from_plain(cls, data: Any) -> JobContext | None:
        if data is None:
            return None
        if not isinstance(data, Mapping):
            raise ProtocolError("bad_payload", "job must be a map with target and demo_pose, or nil")
        bodies: tuple[str, ...] = ()
        support: str | None = None
        if data.get("bodies") is not None:
            bodies, support = task_bodies(data.get("bodies"), data.get("support"), "job ")
        return cls(
            object_name(data.get("target"), "job target"),
            tuple(pose(data.get("demo_pose"), "job demo_pose").tolist()),
            bodies,
            support,
        )


def task_bodies(value: Any, support: Any, prefix: str = "") -> tuple[tuple[str, ...], str]:
    """A task's bodies (1..``MAX_BODIES`` known objects and pads, at least one object, no repeats) and its
    support (one of them)."""
    if not isinstance(value, list) or not 1 <= len(value) <= MAX_BODIES:
        raise ProtocolError("bad_payload", f"{prefix}bodies must be a list of 1..{MAX_BODIES} body names")
    names = tuple(body_name(v, f"{prefix}body") for v in value)
    if len(set(names)) != len(names):
        raise ProtocolError("bad_payload", f"{prefix}bodies names a body twice: {list(names)}")
    if not any(n in OBJECTS for n in names):
        raise ProtocolError("bad_payload", f"{prefix}bodies hold no object the hand can act on")
    chosen = body_name(support, f"{prefix}support")
    if chosen not in names:
        raise ProtocolError("unknown_object", f"{prefix}support {chosen!r} is not one of the bodies")
    return names, chosen


def _timing_to_plain(timing: GraspTiming | StepTiming) -> dict[str, float]:
    return {k: float(v) for k, v in asdict(timing).items()}


def _timing_from_plain(cls: type[T], data: Any, what: str) -> T:
    """``data`` as the timing dataclass ``cls``: exactly its fields, each a finite number."""
    if not isinstance(data, Mapping) or set(data) != {f.name for f in fields(cls)}:  # type: ignore[arg-type]
        names = ", ".join(f.name for f in fields(cls))  # type: ignore[arg-type]
        raise ProtocolError("bad_payload", f"{what} must be a map of exactly {names}")
    values = {k: _number(v, f"timing.{k}") for k, v in data.items()}
    try:
        return cls(**values)
    except ValueError as exc:
        raise ProtocolError("bad_payload", str(exc)) from None


def step_timing_to_plain(timing: StepTiming) -> dict[str, float]:
    return _timing_to_plain(timing)


def step_timing_from_plain(data: Any) -> StepTiming:
    return _timing_from_plain(StepTiming, data, "step timing")


def timing_to_plain(timing: GraspTiming) -> dict[str, float]:
    return _timing_to_plain(timing)


def timing_from_plain(data: Any) -> GraspTiming:
    return _timing_from_plain(GraspTiming, data, "timing")


def request(op: str, job: JobContext | None = None, **args: Any) -> bytes:
    """A command (or, with ``op="state"``, a state query) as bytes."""
    return pack({"v": VERSION, "op": op, "job": None if job is None else job.to_plain(), **args})


@dataclass(frozen=True, eq=False)
class Request:
    """A decoded, validated command request (driver side)."""

    op: str
    job: JobContext | None
    target: str | None = None
    demo_pose: Array | None = None
    reach: Array | None = None
    dt: float | None = None
    timing: GraspTiming | None = None
    request_id: str | None = None
    bodies: tuple[str, ...] = ()
    support: str | None = None
    step: StepCommand | None = None


def _trajectory(value: Any, name: str) -> Array:
    traj = floats(value, (-1, 6), name)
    if traj.shape[0] > MAX_STEPS:
        raise ProtocolError("bad_shape", f"{name} has {traj.shape[0]} steps, over {MAX_STEPS}")
    return traj


def _dt(value: Any) -> float:
    dt = _number(value, "dt")
    if not 0.0 < dt <= 1.0:
        raise ProtocolError("bad_payload", f"dt must be in (0, 1] s, got {dt!r}")
    return dt


def _request_id(value: Any, what: str) -> str:
    if not (isinstance(value, str) and 0 < len(value) <= 64):
        raise ProtocolError("bad_payload", f"an {what} request needs a request id (1..64 characters)")
    return value


def _step_command(data: Mapping[str, Any]) -> StepCommand:
    kind = data.get("kind")
    if kind not in STEP_KINDS:
        raise ProtocolError("bad_payload", f"step kind must be one of {', '.join(STEP_KINDS)}, got {kind!r}")
    obj = object_name(data.get("object"), "step object")
    raw_support = data.get("support")
    support = None
    if kind == "place":
        support = body_name(raw_support, "step support")
        if support == obj:
            raise ProtocolError("bad_payload", f"step support {support!r} is the object it carries")
    elif raw_support is not None:
        raise ProtocolError("bad_payload", "a grasp step has no support")
    trajectory = _trajectory(data.get("trajectory"), "trajectory")
    if trajectory.shape[0] < 2:
        raise ProtocolError("bad_shape", "a step's trajectory needs at least 2 poses")
    dwell = _number(data.get("dwell"), "dwell")
    if not 0.0 <= dwell <= MAX_DWELL:
        raise ProtocolError("bad_payload", f"dwell must be in [0, {MAX_DWELL}] s, got {dwell!r}")
    return StepCommand(
        str(kind),
        obj,
        support,
        trajectory,
        _dt(data.get("dt")),
        step_timing_from_plain(data.get("timing")),
        dwell,
    )


def decode_request(op: str, payload: bytes) -> Request:
    """The command ``op`` (from its key) in ``payload``, validated (:class:`ProtocolError` otherwise)."""
    if op not in (*COMMANDS, "state"):
        raise ProtocolError("unknown_command", f"{op[:64]!r} is not a robot command")
    data = unpack(payload, what=f"the {op} request")
    if data.get("v") != VERSION:
        raise ProtocolError("version", f"request version {data.get('v')!r}, this driver speaks {VERSION}")
    if data.get("op", op) != op:
        raise ProtocolError("bad_payload", f"the request names op {data.get('op')!r}, its key {op!r}")
    job = JobContext.from_plain(data.get("job"))
    target = None
    if op in ("begin_job", "execute"):
        target = object_name(data.get("target"), "target")
    if op == "perceive":
        target = body_name(data.get("target"), "target")
    if op == "begin_job":
        return Request(op, job, target=target, demo_pose=pose(data.get("demo_pose"), "demo_pose"))
    if op == "begin_task":
        bodies, support = task_bodies(data.get("bodies"), data.get("support"))
        return Request(op, job, bodies=bodies, support=support)
    if op == "execute":
        reach = _trajectory(data.get("reach"), "reach")
        dt = _dt(data.get("dt"))
        rid = _request_id(data.get("request"), "execute")
        timing = timing_from_plain(data.get("timing"))
        return Request(op, job, target=target, reach=reach, dt=dt, timing=timing, request_id=rid)
    if op == "execute_step":
        rid = _request_id(data.get("request"), "execute_step")
        return Request(op, job, step=_step_command(data), request_id=rid)
    return Request(op, job, target=target)


def step_to_plain(command: StepCommand) -> dict[str, Any]:
    """An ``execute_step`` request's arguments."""
    return {
        "kind": command.kind,
        "object": command.obj,
        "support": command.support,
        "trajectory": _plain(command.trajectory),
        "dt": float(command.dt),
        "timing": step_timing_to_plain(command.timing),
        "dwell": float(command.dwell),
    }


def step_deployment_to_plain(d: StepDeployment) -> dict[str, Any]:
    return {"success": bool(d.success), "metrics": dict(d.metrics), "hand": _plain(d.hand)}


def step_deployment_from_plain(data: Mapping[str, Any]) -> StepDeployment:
    """A step's outcome, validated (reason ``bad_record`` / ``not_finite`` / ``bad_pose``)."""
    success = data.get("success")
    if not isinstance(success, bool):
        raise ProtocolError("bad_record", "step success must be a boolean")
    raw = data.get("metrics")
    if not isinstance(raw, Mapping) or len(raw) > MAX_METRICS:
        raise ProtocolError("bad_record", f"step metrics must be a map of at most {MAX_METRICS} numbers")
    metrics: dict[str, float] = {}
    for k, v in raw.items():
        if not (isinstance(k, str) and 0 < len(k) <= 32):
            raise ProtocolError("bad_record", "step metric names must be strings of 1..32 characters")
        metrics[k] = _number(v, f"step metric {k}")
    return StepDeployment(success, metrics, pose(data.get("hand"), "step hand pose"))


# ---------------------------------------------------------------------------------------------- replies
def reply_ok(boot: str, **result: Any) -> bytes:
    return pack({"ok": True, "boot": boot, **result})


def reply_refused(boot: str, reason: str, error: str) -> bytes:
    return pack({"ok": False, "boot": boot, "reason": reason, "error": error[:1000]})


@dataclass(frozen=True)
class Reply:
    """A decoded reply: the driver's boot id and its result map (a refusal raises instead)."""

    boot: str
    data: dict[str, Any]


def decode_reply(payload: bytes, *, op: str) -> Reply:
    """The reply to ``op``; :class:`ProtocolError` if it is malformed, or with the driver's own reason if
    the driver refused the request."""
    data = unpack(payload, what=f"the robot's {op} reply")
    boot = data.get("boot")
    if not (isinstance(boot, str) and 0 < len(boot) <= 64):
        raise ProtocolError("bad_payload", f"the robot's {op} reply has no boot id")
    ok = data.get("ok")
    if ok is False:
        reason, error = data.get("reason"), data.get("error")
        reason = reason if isinstance(reason, str) and reason else "refused"
        raise ProtocolError(reason[:64], f"the robot refused {op}: {str(error)[:1000]}")
    if ok is not True:
        raise ProtocolError("bad_payload", f"the robot's {op} reply has no ok flag")
    return Reply(boot, data)


def perception_to_plain(target: str, p: Perception) -> dict[str, Any]:
    return {
        "object": target,
        "pose": _plain(p.pose),
        "position_std": float(p.position_std),
        "yaw_std": float(p.yaw_std),
        "correlation": float(p.correlation),
    }


def perception_from_plain(data: Mapping[str, Any], target: str) -> Perception:
    """A perception of ``target`` (the reply must name that object)."""
    seen = body_name(data.get("object"), "perceived object")
    if seen != (target if target in PADS else resolve_object(target)):
        raise ProtocolError("unknown_object", f"asked to perceive {target!r}, the robot reported {seen!r}")
    p = pose(data.get("pose"), "perceived pose")
    stds = {k: _number(data.get(k, 0.0), k) for k in ("position_std", "yaw_std", "correlation")}
    try:
        return Perception(pose=p, **stds)
    except ValueError as exc:
        raise ProtocolError("bad_payload", str(exc)) from None


def world_to_plain(objects: Mapping[str, Array]) -> dict[str, Any]:
    return {"objects": {name: _plain(p) for name, p in objects.items()}}


def world_from_plain(data: Mapping[str, Any]) -> dict[str, Array]:
    objects = data.get("objects")
    if not isinstance(objects, Mapping) or not objects:
        raise ProtocolError("bad_payload", "world_state must map object names to poses")
    out: dict[str, Array] = {}
    for name, value in objects.items():
        canonical = body_name(name, "world_state object")
        out[canonical] = pose(value, f"world_state pose of {canonical}")
    return out


def _detail(value: Any) -> dict[str, object]:
    if not isinstance(value, Mapping):
        raise ProtocolError("bad_record", "deployment detail must be a map")
    out: dict[str, object] = {}
    for k, v in value.items():
        if isinstance(v, bool | str):
            out[k] = v
        elif isinstance(v, int | float):
            out[k] = _number(v, f"deployment detail {k}")
        elif isinstance(v, Mapping) and all(isinstance(x, bool) for x in v.values()):
            out[k] = dict(v)
        else:
            raise ProtocolError("bad_record", f"deployment detail {k!r} is not a plain value")
    return out


def _non_finite(value: Any) -> bool:
    """Whether plain data holds a float that is NaN or infinite, anywhere."""
    if isinstance(value, float):
        return not math.isfinite(value)
    if isinstance(value, Mapping):
        return any(_non_finite(v) for v in value.values())
    if isinstance(value, list | tuple):
        return any(_non_finite(v) for v in value)
    return False


def deployment_to_plain(d: Deployment) -> dict[str, Any]:
    return {
        "success": bool(d.success),
        "fingers": int(d.fingers),
        "lift": float(d.lift),
        "max_table_force": float(d.max_table_force),
        "detail": d.detail,
        "record": None if d.record is None else d.record.to_plain(),
    }


def deployment_from_plain(data: Mapping[str, Any]) -> Deployment:
    """A deployment and its sensor record, validated (reason ``bad_record`` / ``not_finite`` /
    ``bad_shape``)."""
    success = data.get("success")
    if not isinstance(success, bool):
        raise ProtocolError("bad_record", "deployment success must be a boolean")
    fingers = data.get("fingers")
    if isinstance(fingers, bool) or not isinstance(fingers, int) or not 0 <= fingers <= 5:
        raise ProtocolError("bad_record", f"deployment fingers must be an integer 0..5, got {fingers!r}")
    lift = _number(data.get("lift"), "deployment lift")
    force = _number(data.get("max_table_force"), "deployment max_table_force")
    raw = data.get("record")
    record = None
    if raw is not None:
        if _non_finite(raw):  # plain records say "never" with nil: no number in one may be NaN or infinite
            raise ProtocolError("not_finite", "sensor record holds NaN or infinite values")
        try:
            record = SensorRecord.from_plain(raw)
        except ValueError as exc:
            text = str(exc)
            reason = "bad_shape" if "shape" in text else "bad_record"
            raise ProtocolError(reason, f"sensor record: {text}") from None
    return Deployment(
        success=success,
        fingers=fingers,
        lift=lift,
        max_table_force=force,
        detail=_detail(data.get("detail", {})),
        record=record,
    )


@dataclass(frozen=True)
class DriverState:
    """What ``state`` reports: the driver's boot id, process id, kind (``simulated`` or a hardware name),
    scene, the hand's pose, joint positions (None for the floating hand), the command running now, the
    job it is in, and how many trajectories it has executed since it started."""

    boot: str
    pid: int
    driver: str
    scene: str
    hand: tuple[float, ...]
    joints: tuple[float, ...] | None
    busy: str | None
    job: str | None
    executions: int

    def to_plain(self) -> dict[str, Any]:
        return {
            "pid": self.pid,
            "driver": self.driver,
            "scene": self.scene,
            "hand": list(self.hand),
            "joints": None if self.joints is None else list(self.joints),
            "busy": self.busy,
            "job": self.job,
            "executions": self.executions,
        }

    @classmethod
    def from_reply(cls, reply: Reply) -> DriverState:
        d = reply.data
        joints = d.get("joints")
        pid, executions = d.get("pid"), d.get("executions")
        if not all(isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in (pid, executions)):
            raise ProtocolError("bad_payload", "state pid and executions must be non-negative integers")
        for name in ("driver", "scene"):
            if not isinstance(d.get(name), str):
                raise ProtocolError("bad_payload", f"state {name} must be a string")
        busy, job = d.get("busy"), d.get("job")
        if not all(v is None or isinstance(v, str) for v in (busy, job)):
            raise ProtocolError("bad_payload", "state busy and job must be strings or nil")
        return cls(
            boot=reply.boot,
            pid=int(pid),  # type: ignore[arg-type]
            driver=str(d["driver"]),
            scene=str(d["scene"]),
            hand=tuple(pose(d.get("hand"), "state hand").tolist()),
            joints=None if joints is None else tuple(floats(joints, (-1,), "state joints").tolist()),
            busy=busy,
            job=job,
            executions=int(executions),  # type: ignore[arg-type]
        )
