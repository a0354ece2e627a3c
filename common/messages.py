"""The messages that cross the link, as pydantic v2 models (the wire contract).

Every message carries ``schema_version`` (:data:`SCHEMA_VERSION`) and its ``type`` (the class name), so a
decoder can refuse what it does not understand before looking further. Models are frozen, refuse unknown
fields, refuse NaN and infinities anywhere, and are strict about types (a string is not a number, ``1.0``
is not an int). Arrays are NumPy ``float64`` arrays, validated for shape and finiteness, read-only once
validated; in JSON mode they serialise as nested lists.

Times are seconds: ``*_at`` fields and ``sent_at`` are the sender's wall clock (Unix time); durations are
positive seconds. Poses are 6-D ``(x, y, z, roll, pitch, yaw)`` in metres and radians, in the world frame.

Uplink (input → avatar): :class:`JobRequest`, :class:`JobCancel`, :class:`ResultAck`, :class:`Heartbeat`.
Downlink (avatar → input): :class:`JobAck`, :class:`JobStatus`, :class:`JobResult`, :class:`WorldState`,
:class:`Heartbeat`. ``common.keys`` names the key each is sent on; ``common.codec`` turns them into bytes.
"""

from __future__ import annotations

import dataclasses
import time
from typing import TYPE_CHECKING, Annotated, Any, Final, Literal

import numpy as np
from pydantic import (
    AfterValidator,
    BaseModel,
    ConfigDict,
    Field,
    PlainSerializer,
    PlainValidator,
    ValidationInfo,
    WithJsonSchema,
    model_validator,
)
from pydantic_core import PydanticCustomError

from common import keys
from common.vocabulary import (
    DEFAULT_LEARNER,
    FinalJobState,
    JobState,
    LearnerName,
    ObjectKindName,
    WorldName,
)

if TYPE_CHECKING:
    from common.dmp import Dmp
    from common.sim import GraspTiming as SimGraspTiming

SCHEMA_VERSION: Final = 1
N_DIMS: Final = 6
MAX_BASIS: Final = 500
"""Most basis functions per dimension a JobRequest may carry (K = 500 is 24 KB of weights)."""
MAX_DURATION: Final = 600.0
"""Longest movement a DMP may describe, seconds."""
MAX_STEPS: Final = 200_000
"""Most roll-out steps (duration / dt) a DMP may ask for: bounds the avatar's work per roll-out."""
MAX_BASIS_STEPS: Final = 5_000_000
"""Most roll-out steps times basis functions: a roll-out holds a ``(K, steps)`` float64 basis (about 23
bytes per entry at its peak), so without it K = 500 at 200,000 steps would make one 24 KB message cost the
avatar over 2 GB and 10 s at intake."""
MAX_TEXT: Final = 2000
MAX_ENTRIES: Final = 256


# ---------------------------------------------------------------------------------------------- arrays
def _array_validator(shape: tuple[int | None, ...]) -> Any:
    """A validator turning numbers, lists or arrays into a read-only finite float64 array of ``shape``
    (``None`` = any length). Errors carry the codes ``array_dtype``, ``array_shape`` and ``non_finite``."""

    def validate(value: Any, info: ValidationInfo) -> np.ndarray:
        field = info.field_name or "array"
        if isinstance(value, np.ndarray):
            raw = value
        elif isinstance(value, list | tuple):
            try:
                raw = np.asarray(value)
            except ValueError:
                raise PydanticCustomError(
                    "array_shape", "{field} is a ragged nested list", {"field": field}
                ) from None
        else:
            raise PydanticCustomError(
                "array_dtype",
                "{field} must be an array of numbers, got {got}",
                {"field": field, "got": type(value).__name__},
            )
        if raw.dtype.kind not in "fiu":
            raise PydanticCustomError(
                "array_dtype",
                "{field} must hold numbers, got dtype {dtype}",
                {"field": field, "dtype": str(raw.dtype)},
            )
        fits = raw.ndim == len(shape) and all(w in (None, g) for w, g in zip(shape, raw.shape, strict=True))
        if not fits:
            want = str(tuple("K" if w is None else w for w in shape)).replace("'", "")
            raise PydanticCustomError(
                "array_shape",
                "{field} must have shape {want}, got {got}",
                {"field": field, "want": want, "got": str(tuple(raw.shape))},
            )
        a = np.array(raw, dtype=np.float64, copy=True)
        if not np.all(np.isfinite(a)):
            raise PydanticCustomError(
                "non_finite", "{field} contains NaN or infinite values", {"field": field}
            )
        a.flags.writeable = False
        return a

    return validate


def _array_json_schema(shape: tuple[int | None, ...]) -> dict[str, Any]:
    schema: dict[str, Any] = {"type": "number"}
    for n in reversed(shape):
        schema = {"type": "array", "items": schema}
        if n is not None:
            schema |= {"minItems": n, "maxItems": n}
    return schema


def _to_list(a: np.ndarray) -> list[Any]:
    return a.tolist()


def _check_weights(w: np.ndarray) -> np.ndarray:
    if not 1 <= w.shape[1] <= MAX_BASIS:
        raise PydanticCustomError(
            "array_shape",
            "weights must have between 1 and {max} basis functions per dimension, got {k}",
            {"max": MAX_BASIS, "k": w.shape[1]},
        )
    return w


_POSE_SHAPE: Final = (N_DIMS,)
_WEIGHTS_SHAPE: Final = (N_DIMS, None)

Pose = Annotated[
    np.ndarray,
    PlainValidator(_array_validator(_POSE_SHAPE)),
    PlainSerializer(_to_list, when_used="json"),
    WithJsonSchema(_array_json_schema(_POSE_SHAPE)),
]
"""A 6-D pose ``(x, y, z, roll, pitch, yaw)`` as a read-only float64 array."""
Weights = Annotated[
    np.ndarray,
    PlainValidator(_array_validator(_WEIGHTS_SHAPE)),
    AfterValidator(_check_weights),
    PlainSerializer(_to_list, when_used="json"),
    WithJsonSchema(_array_json_schema(_WEIGHTS_SHAPE)),
]
"""DMP weights ``(6, K)``, ``1 ≤ K ≤ MAX_BASIS``."""
Text = Annotated[str, Field(max_length=MAX_TEXT)]
Seconds = Annotated[float, Field(gt=0.0)]
Stamp = Annotated[float, Field(ge=0.0)]
"""A wall-clock time (Unix seconds) on the sender's clock."""
Seq = Annotated[int, Field(ge=0, lt=2**63)]
"""A sequence number or count; below 2**63 so that it fits the stations' SQLite integers."""


def _job_id(v: str) -> str:
    try:
        return keys.validate_job_id(v)
    except keys.BadKey as exc:
        raise PydanticCustomError("job_id", "{msg}", {"msg": str(exc)}) from None


def _site(v: str) -> str:
    try:
        return keys.validate_site(v)
    except keys.BadKey as exc:
        raise PydanticCustomError("site", "{msg}", {"msg": str(exc)}) from None


JobId = Annotated[str, AfterValidator(_job_id)]
Site = Annotated[str, AfterValidator(_site)]


# ---------------------------------------------------------------------------------------------- base
class WireModel(BaseModel):
    """Shared model settings: frozen, strict, no extra fields, no NaN or infinity. Equality compares
    arrays by value."""

    model_config = ConfigDict(
        frozen=True, strict=True, extra="forbid", allow_inf_nan=False, arbitrary_types_allowed=True
    )

    def __eq__(self, other: object) -> bool:
        if type(other) is not type(self):
            return NotImplemented
        return all(_equal(getattr(self, f), getattr(other, f)) for f in type(self).model_fields)

    __hash__ = None  # type: ignore[assignment]  # arrays inside: not hashable


def _equal(a: Any, b: Any) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and np.array_equal(a, b)
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_equal(a[k], b[k]) for k in a)
    return bool(a == b)


class WireMessage(WireModel):
    """A top-level message: what the codec sends and receives."""

    schema_version: Literal[1] = SCHEMA_VERSION


# ---------------------------------------------------------------------------------------------- parts
class DmpSpec(WireModel):
    """The DMP of a demonstration, field for field what ``common.dmp.Dmp.to_arrays()`` gives."""

    weights: Weights
    start: Pose
    goal: Pose
    duration: Annotated[float, Field(gt=0.0, le=MAX_DURATION)]
    dt: Seconds
    alpha: Seconds = 25.0
    beta: Seconds = 25.0 / 4.0
    s_end: Annotated[float, Field(gt=0.0, lt=1.0)] = 0.01
    formulation: Literal["shape", "scaled"] = "shape"
    goal_alpha: Annotated[float, Field(ge=0.0, le=1000.0)] | None = None
    """Rate of the goal filter (``common.dmp``); absent: the default, three times α_s."""
    demo_amplitude: Pose = Field(default_factory=lambda: np.zeros(N_DIMS))

    @model_validator(mode="after")
    def _check_steps(self) -> DmpSpec:
        if self.dt > self.duration:
            raise PydanticCustomError(
                "value_error",
                "dt ({dt}) must not exceed the duration ({d})",
                {"dt": self.dt, "d": self.duration},
            )
        if self.duration / self.dt > MAX_STEPS:
            raise PydanticCustomError(
                "value_error",
                "duration / dt = {n:.0f} roll-out steps, more than the {max} allowed",
                {"n": self.duration / self.dt, "max": MAX_STEPS},
            )
        if self.duration / self.dt * self.n_basis > MAX_BASIS_STEPS:
            raise PydanticCustomError(
                "value_error",
                "duration / dt × basis functions = {n:.0f}, more than the {max} allowed",
                {"n": self.duration / self.dt * self.n_basis, "max": MAX_BASIS_STEPS},
            )
        return self

    @property
    def n_basis(self) -> int:
        return int(self.weights.shape[1])

    @classmethod
    def from_dmp(cls, dmp: Dmp) -> DmpSpec:
        return cls.model_validate(dmp.to_arrays())

    def to_arrays(self) -> dict[str, Any]:
        """The dict ``Dmp.from_arrays`` takes (arrays copied, writeable)."""
        d = self.model_dump()
        return {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in d.items()}

    def to_dmp(self) -> Dmp:
        from common.dmp import Dmp

        return Dmp.from_arrays(self.to_arrays())


class GraspTiming(WireModel):
    """How the hand closes, holds and lifts after the DMP reaches its goal (``common.sim.GraspTiming`` on
    the wire: same fields, same defaults; :meth:`to_sim` converts)."""

    close_duration: Annotated[float, Field(gt=0.0, le=10.0)] = 0.6
    hold_duration: Annotated[float, Field(ge=0.0, le=60.0)] = 0.2
    lift_height: Annotated[float, Field(ge=0.0, le=0.5)] = 0.10
    """Metres above the grasp pose."""
    lift_duration: Annotated[float, Field(gt=0.0, le=10.0)] = 0.8
    settle_duration: Annotated[float, Field(ge=0.0, le=60.0)] = 0.4

    @classmethod
    def from_sim(cls, timing: SimGraspTiming) -> GraspTiming:
        return cls(**dataclasses.asdict(timing))

    def to_sim(self) -> SimGraspTiming:
        from common.sim import GraspTiming as SimGraspTiming  # MuJoCo only where a simulation is wanted

        return SimGraspTiming(**self.model_dump())


class TaskSettings(WireModel):
    """How the avatar may learn if the decoded DMP fails in simulation (ALGORITHMS.md, DESIGN §2.6).

    ``learning_world``: roll-outs against the perceived object pose, against poses sampled from the
    perception uncertainty (robust grasp), or against the true pose (the paper's evaluation mode).
    Exploration levels are standard deviations in trajectory units: metres for position, radians for
    orientation and, with ``goal_learning``, metres for the goal. The defaults are the avatar's calibrated
    ones (``avatar_station.grasp_task.GraspLearning``): goal exploration 4 cm exceeds the 3–5 cm
    perception errors that break the DMP alone; 1 cm of shape exploration barely moves the end pose.
    The first attempt learns in ``learning_world``; after a failed deployment the avatar re-plans in its
    configured re-plan world (``true`` by default, the paper's stand-in for learning on the robot).

    These field names are the wire's (schema version 1) and stay; the rest of the project names the same
    settings as the learning loop does (``rollouts_per_update`` is ``n_rollouts``, ``goal_learning``
    ``learn_goal``, ``exploration_position``/``_orientation``/``_goal`` are ``shape_std``,
    ``shape_angle_std`` and ``goal_std``, ``learning_world`` is ``world``), mapped in one place:
    ``avatar_station.grasp_task.TASK_FIELDS``.
    """

    learner: LearnerName = DEFAULT_LEARNER
    max_updates: Annotated[int, Field(ge=0, le=1000)] = 100
    rollouts_per_update: Annotated[int, Field(ge=2, le=64)] = 7
    goal_learning: bool = True
    exploration_position: Annotated[float, Field(ge=0.0, le=0.5)] = 0.01
    exploration_orientation: Annotated[float, Field(ge=0.0, le=1.0)] = 0.01
    exploration_goal: Annotated[float, Field(ge=0.0, le=0.5)] = 0.04
    learning_world: WorldName = "perceived"
    seed: Annotated[int, Field(ge=0, lt=2**63)] = 0
    max_attempts: Annotated[int, Field(ge=1, le=100)] = 3
    """Deployments the avatar may try before reporting failure."""


Fingers = Annotated[int, Field(ge=0, le=5)]


def _now() -> float:
    return time.time()


# ---------------------------------------------------------------------------------------------- uplink
class JobRequest(WireMessage):
    """One demonstration, encoded: the DMP, the object as the operator saw it, grasp timing, task."""

    type: Literal["JobRequest"] = "JobRequest"
    job_id: JobId
    created_at: Stamp = Field(default_factory=_now)
    dmp: DmpSpec
    object_kind: ObjectKindName
    object_pose: Pose
    """The object's pose in the operator's local model when the demonstration was recorded."""
    grasp: GraspTiming = Field(default_factory=GraspTiming)
    task: TaskSettings = Field(default_factory=TaskSettings)


class JobCancel(WireMessage):
    """The operator asks the avatar to stop a job (it ends ``cancelled`` unless already final)."""

    type: Literal["JobCancel"] = "JobCancel"
    job_id: JobId
    sent_at: Stamp = Field(default_factory=_now)
    reason: Text = ""


class ResultAck(WireMessage):
    """The input has stored the final JobResult: the avatar stops re-sending it."""

    type: Literal["ResultAck"] = "ResultAck"
    job_id: JobId
    sent_at: Stamp = Field(default_factory=_now)


# ---------------------------------------------------------------------------------------------- downlink
class JobAck(WireMessage):
    """The avatar has stored the job (custody taken): the input stops re-sending the JobRequest.
    ``duplicate`` is true when the id was already known (the request was a retransmission)."""

    type: Literal["JobAck"] = "JobAck"
    job_id: JobId
    sent_at: Stamp = Field(default_factory=_now)
    duplicate: bool = False


class JobStatus(WireMessage):
    """A whole snapshot of a job. ``seq`` grows by one per state change of that job: the receiver keeps
    the highest it has seen, so loss, duplication and reordering cost only freshness."""

    type: Literal["JobStatus"] = "JobStatus"
    job_id: JobId
    seq: Seq
    state: Annotated[JobState, Field(strict=False)]  # from the wire it is a string
    sent_at: Stamp = Field(default_factory=_now)
    update_count: Seq = 0
    best_cost: float | None = None
    fingers: Fingers | None = None
    """Fingers in contact in the best roll-out (or the deployment) so far."""
    error: Annotated[str, Field(max_length=MAX_TEXT)] | None = None
    """Why the job was rejected or failed (human-readable)."""


class JobResult(WireMessage):
    """The final outcome of a job, re-sent until a ResultAck arrives. ``dmp`` is the DMP that was
    deployed when learning changed it (weights and possibly goal), else ``None``."""

    type: Literal["JobResult"] = "JobResult"
    job_id: JobId
    seq: Seq
    state: FinalJobState
    sent_at: Stamp = Field(default_factory=_now)
    success: bool = False
    lifted: bool = False
    fingers: Fingers | None = None
    update_count: Seq = 0
    best_cost: float | None = None
    error: Annotated[str, Field(max_length=MAX_TEXT)] | None = None
    dmp: DmpSpec | None = None


class WorldState(WireMessage):
    """Object poses as the avatar perceives them (name → pose), stamped on the avatar's clock."""

    type: Literal["WorldState"] = "WorldState"
    seq: Seq
    stamp: Stamp = Field(default_factory=_now)
    objects: Annotated[
        dict[Annotated[str, Field(pattern=r"^[a-z][a-z0-9_]{0,31}$")], Pose], Field(max_length=64)
    ]


class Heartbeat(WireMessage):
    """Liveness both ways. ``expected_delay`` is the sender's expected one-way delay (seconds), from
    which the receiver times its own liveness threshold; ``last_seen`` is the last heartbeat ``seq`` it
    received from the other side; ``status_seqs`` the highest JobStatus seq it holds per active job."""

    type: Literal["Heartbeat"] = "Heartbeat"
    sender: Site
    seq: Seq
    sent_at: Stamp = Field(default_factory=_now)
    expected_delay: Annotated[float, Field(ge=0.0, le=86_400.0)]
    last_seen: Seq | None = None
    status_seqs: Annotated[dict[JobId, Seq], Field(max_length=MAX_ENTRIES)] = Field(default_factory=dict)


Message = JobRequest | JobCancel | ResultAck | JobAck | JobStatus | JobResult | WorldState | Heartbeat
MESSAGE_TYPES: Final[dict[str, type[WireMessage]]] = {
    cls.__name__: cls
    for cls in (JobRequest, JobCancel, ResultAck, JobAck, JobStatus, JobResult, WorldState, Heartbeat)
}
"""Message class by its ``type`` tag."""
