"""The messages that cross the link, as pydantic v2 models (the wire contract).

Every message carries ``schema_version`` (:data:`SCHEMA_VERSION`) and its ``type`` (the class name), so a
decoder can refuse what it does not understand before looking further. Models are frozen, refuse unknown
fields, refuse NaN and infinities anywhere, and are strict about types (a string is not a number, ``1.0``
is not an int). Arrays are NumPy ``float64`` arrays, validated for shape and finiteness, read-only once
validated; in JSON mode they serialise as nested lists.

Times are seconds: ``*_at`` fields and ``sent_at`` are the sender's wall clock (Unix time); durations are
positive seconds. Poses are 6-D ``(x, y, z, roll, pitch, yaw)`` in metres and radians, in the world frame.

Versions (docs/wire.md#versions): ``schema_version`` is the major, ``schema_minor`` the minor (absent: 0).
A minor adds only optional fields whose absence keeps a message's meaning, so a reader of an older minor
may drop them: :mod:`common.codec` accepts a newer minor of a major it reads, ignores the fields it does
not know and logs each once. Anything else is a new major, and a major this build does not read is refused
(``schema_version``). This build writes :data:`SCHEMA_VERSION`. :data:`SCHEMA_MINOR` and reads the majors in
:data:`SUPPORTED_VERSIONS`: 1 (1.0, a single grasp) and 2 (2.0 adds tasks of several steps to the
:class:`JobRequest`: ``task_kind``, ``object_name``, ``then``, docs/architecture.md#tasks-of-several-steps,
which a single-grasp reader must not ignore, hence a major; 2.1 adds the rejection ``reason`` code to
:class:`JobStatus` and :class:`JobResult`). A version-1 message cannot carry the version-2 fields (it is
refused if it tries). :meth:`WireMessage.at_version` stamps a message with another supported major (e.g.
to answer a peer in the version it speaks), refusing what that version cannot carry.

Uplink (input → avatar): :class:`JobRequest`, :class:`JobCancel`, :class:`ResultAck`, :class:`Heartbeat`.
Downlink (avatar → input): :class:`JobAck`, :class:`JobStatus`, :class:`JobResult`, :class:`WorldState`,
:class:`Heartbeat`. ``common.keys`` names the key each is sent on; ``common.codec`` turns them into bytes.
"""

from __future__ import annotations

import dataclasses
import time
from typing import TYPE_CHECKING, Annotated, Any, ClassVar, Final, Literal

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
    DEFAULT_TASK,
    SCENE_OBJECTS,
    STEP_KINDS,
    TASKS,
    FinalJobState,
    JobState,
    LearnerName,
    ObjectKindName,
    SceneObjectName,
    TaskName,
    WorldName,
)

if TYPE_CHECKING:
    from common.dmp import Dmp
    from common.sequence import StepTiming as SimStepTiming
    from common.sim import GraspTiming as SimGraspTiming

SCHEMA_VERSION: Final = 2
"""The major version this build writes (module docstring)."""
SCHEMA_MINOR: Final = 1
"""The minor version this build writes (of :data:`SCHEMA_VERSION`)."""
SUPPORTED_VERSIONS: Final = (1, 2)
"""The majors this build reads: 1 (a single grasp) and 2 (tasks of several steps)."""
KNOWN_MINORS: Final[dict[int, int]] = {1: 0, 2: SCHEMA_MINOR}
"""The newest minor this build knows of each major it reads: a message of a newer minor may carry
optional fields this build does not know (ignored, ``common.codec``)."""
MAX_MINOR: Final = 2**31 - 1
MAX_TASK_STEPS: Final = 8
"""Most steps a task may have (four picks and places): bounds the avatar's planning per job."""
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

REJECT_REASONS: Final[dict[str, str]] = {
    "too_large": "more bytes than the receiver's size limit (64 KiB by default)",
    "malformed": "not msgpack, truncated, trailing bytes, non-UTF-8 text, a bin map key, a bad array payload",
    "not_a_message": "the top level is not a map",
    "schema_version": "schema_version missing, not an integer, or a major this avatar does not read",
    "unknown_type": "type missing or not a known message class",
    "unexpected_type": "a known message, but not the one its key carries",
    "bad_array": "an array of the wrong shape or dtype (e.g. weights that are not (6, K), 1 <= K <= 500)",
    "non_finite": "NaN or infinity in a number or an array",
    "invalid": "anything else the model refuses: a missing field, a wrong type, out of range, a bad id",
    "bad_key": "the key expression is malformed (e.g. a job id that is not a canonical UUID)",
    "id_mismatch": "the message names another job (or site) than its key",
    "bad_dmp": "a DMP that cannot be rebuilt or rolls out to NaN or infinite poses",
    "bad_pose": "a pose, DMP start or goal, or roll-out outside the workspace",
    "unsupported_task": "a valid task this avatar cannot deploy (tasks of several steps, for now)",
}
"""The machine-readable reasons a job is rejected (``JobStatus.reason`` and ``JobResult.reason`` when
``state`` is ``rejected``), each with what it means. A newer minor may add codes: a reader treats a code it
does not know as a rejection it cannot classify (the prose in ``error`` still says why)."""
ReasonCode = Annotated[str, Field(pattern=r"^[a-z][a-z0-9_]{0,31}$")]
"""A rejection reason: one of :data:`REJECT_REASONS` (a newer minor may add others)."""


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


def _array_json_schema(
    shape: tuple[int | None, ...], free: tuple[int, int] = (0, 2**32 - 1)
) -> dict[str, Any]:
    """The array as the nested lists of its numbers (docs/wire.md#arrays); a ``None`` length lies in
    ``free``. ``x-mmt-ndarray`` says it travels as msgpack extension type 1."""
    schema: dict[str, Any] = {"type": "number"}
    for n in reversed(shape):
        low, high = free if n is None else (n, n)
        schema = {"type": "array", "items": schema, "minItems": low, "maxItems": high}
    want = ["K" if n is None else n for n in shape]
    return schema | {"x-mmt-ndarray": {"shape": want, "dtype": "float64 (float32, int64, int32, uint8 read)"}}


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
    WithJsonSchema(_array_json_schema(_WEIGHTS_SHAPE, (1, MAX_BASIS))),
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


_UUID_PATTERN: Final = r"^[0-9a-f]{8}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{12}$"
JobId = Annotated[
    str,
    AfterValidator(_job_id),
    WithJsonSchema({"type": "string", "pattern": _UUID_PATTERN, "description": "a canonical UUID"}),
]
"""A job id: a canonical UUID string (lower-case, hyphenated), as ``common.keys.validate_job_id``."""
Site = Annotated[
    str, AfterValidator(_site), WithJsonSchema({"type": "string", "pattern": r"^[a-z][a-z0-9_\-]{0,31}$"})
]


# ---------------------------------------------------------------------------------------------- base
class WireModel(BaseModel):
    """Shared model settings: frozen, strict, no extra fields, no NaN or infinity. Equality compares
    arrays by value."""

    model_config = ConfigDict(
        frozen=True,
        strict=True,
        extra="forbid",
        allow_inf_nan=False,
        arbitrary_types_allowed=True,
        use_attribute_docstrings=True,  # the generated schemas carry each field's docstring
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
    """A top-level message: what the codec sends and receives. ``schema_version`` is its major,
    ``schema_minor`` its minor: a message built here is :data:`SCHEMA_VERSION`. :data:`SCHEMA_MINOR`; one
    that states a major but no minor (read from the wire) is minor 0."""

    schema_version: Literal[1, 2] = SCHEMA_VERSION
    schema_minor: Annotated[int, Field(ge=0, le=MAX_MINOR)] = 0

    @model_validator(mode="before")
    @classmethod
    def _stamp_minor(cls, data: Any) -> Any:
        if isinstance(data, dict) and "schema_version" not in data and "schema_minor" not in data:
            return {**data, "schema_minor": SCHEMA_MINOR}
        return data

    def at_version(self, version: int) -> WireMessage:
        """This message stamped with schema major ``version`` (one of :data:`SUPPORTED_VERSIONS`) and that
        major's newest known minor, validated again: ``ValueError`` when it carries what that version
        cannot (a task of steps in version 1)."""
        if version not in SUPPORTED_VERSIONS:
            raise ValueError(f"schema version {version!r} is not one of {SUPPORTED_VERSIONS}")
        fields = {name: getattr(self, name) for name in type(self).model_fields}
        minor = KNOWN_MINORS[version]
        return type(self).model_validate({**fields, "schema_version": version, "schema_minor": minor})


# ---------------------------------------------------------------------------------------------- parts
class DmpSpec(WireModel):
    """The DMP of a demonstration, field for field what ``common.dmp.Dmp.to_arrays()`` gives.

    ``demo_amplitude`` is the demonstration's ``goal − start`` (what ``Dmp.fit`` sets): the goal filter of
    both formulations starts from it and the scaled formulation scales by it, so a wrong one changes the
    movement (zeros make the whole start-to-goal offset a step at t = 0). A message that leaves it out
    gets ``goal − start`` of the same message, computed here (the receiver's side)."""

    _computed: ClassVar[dict[str, str]] = {"demo_amplitude": "goal - start"}
    """Fields that may be absent on the wire although the model has no default: computed on arrival."""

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
    demo_amplitude: Pose
    """The demonstration's ``goal − start`` (class docstring); absent: this message's ``goal − start``."""

    @model_validator(mode="before")
    @classmethod
    def _computed_amplitude(cls, data: Any) -> Any:
        if isinstance(data, dict) and "demo_amplitude" not in data:
            try:
                goal = np.asarray(data["goal"], dtype=np.float64)
                start = np.asarray(data["start"], dtype=np.float64)
                amplitude = goal - start if goal.shape == start.shape == _POSE_SHAPE else np.zeros(N_DIMS)
            except Exception:  # start or goal is itself wrong: their own errors say so
                amplitude = np.zeros(N_DIMS)
            return {**data, "demo_amplitude": amplitude}
        return data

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


class StepTiming(WireModel):
    """What one step of a task does after its trajectory (``common.sequence.StepTiming`` on the wire, same
    fields; :meth:`to_sim` converts): the grip changes over ``grip_duration`` (closing in a grasp, opening
    in a place); ``rise_delay`` after the change began the hand rises straight up by ``rise_height`` metres
    (the lift, or the withdrawal) in ``rise_duration``, then waits ``settle_duration``."""

    grip_duration: Annotated[float, Field(gt=0.0, le=10.0)] = 0.8
    rise_delay: Annotated[float, Field(ge=0.0, le=60.0)] = 0.2
    rise_height: Annotated[float, Field(ge=0.0, le=0.5)] = 0.10
    rise_duration: Annotated[float, Field(gt=0.0, le=10.0)] = 0.6
    settle_duration: Annotated[float, Field(ge=0.0, le=60.0)] = 0.0

    @classmethod
    def from_sim(cls, timing: SimStepTiming) -> StepTiming:
        return cls(**dataclasses.asdict(timing))

    def to_sim(self) -> SimStepTiming:
        from common.sequence import StepTiming as SimStepTiming  # MuJoCo only where a simulation is wanted

        return SimStepTiming(**self.model_dump())


class TaskStep(WireModel):
    """One step of a task after the first (docs/architecture.md#tasks-of-several-steps): its kind, its
    reference object (the object a grasp
    closes on, or the support a place puts the carried object on: a name in
    ``common.vocabulary.SCENE_OBJECTS``) and that object's pose when the step was demonstrated, the DMP of
    its trajectory and what it does after it."""

    kind: Literal["grasp", "place"]
    reference: SceneObjectName
    reference_pose: Pose
    """The reference object's pose in the operator's local model when the step was demonstrated."""
    dmp: DmpSpec
    timing: StepTiming = Field(default_factory=StepTiming)


class TaskSettings(WireModel):
    """How the avatar may learn if the decoded DMP fails in simulation (``docs/algorithms.md#policy-search``,
    docs/architecture.md#learn-on-the-farm).

    ``learning_world``: roll-outs against the perceived object pose, against poses sampled from the
    perception uncertainty (robust grasp), or against the true pose (the paper's evaluation mode).
    Exploration levels are standard deviations in trajectory units: metres for position, radians for
    orientation and, with ``goal_learning``, metres for the goal. The defaults are the avatar's calibrated
    ones (``avatar_station.grasp_task.GraspLearning``): goal exploration 4 cm exceeds the 3–5 cm
    perception errors that break the DMP alone; 1 cm of shape exploration barely moves the end pose.
    The avatar plans every attempt against its belief about the object (``avatar_station.replan``): a
    job's ``learning_world`` stays on the wire (schema version 1) for the experiments, which read it, but
    the avatar's pipeline does not serve it, and ``true`` never (no avatar can know the true pose); after
    a failed deployment it re-plans as its ``pipeline.replan_mode`` says.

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
    """One demonstration, encoded: the DMP, the object as the operator saw it, grasp timing, task.

    A task of several steps (schema version 2, docs/architecture.md#tasks-of-several-steps) keeps its first
    step, always a reach and grasp,
    in the fields a single grasp has (``dmp``, ``object_kind``, ``object_pose``, ``grasp``), names that
    object exactly in ``object_name`` (there are three cubes) and carries the steps after it in ``then``.
    ``task_kind`` (``common.vocabulary.TASKS``) says what the steps are for and fixes their kinds; a task
    has at most :data:`MAX_TASK_STEPS` steps; each step refers to a known scene object, a grasp to one the
    hand can grasp that nothing stands on, a place to a support other than the object in the hand; in a
    stack (the tower) each later place puts its object on the one placed before. :meth:`steps` lists every
    step.
    """

    type: Literal["JobRequest"] = "JobRequest"
    job_id: JobId
    created_at: Stamp = Field(default_factory=_now)
    dmp: DmpSpec
    object_kind: ObjectKindName
    object_pose: Pose
    """The object's pose in the operator's local model when the demonstration was recorded."""
    grasp: GraspTiming = Field(default_factory=GraspTiming)
    task: TaskSettings = Field(default_factory=TaskSettings)
    task_kind: TaskName = DEFAULT_TASK
    """What the job asks (version 2): ``grasp`` (one step), ``place`` or ``tower``."""
    object_name: SceneObjectName | None = None
    """The first step's object by name (version 2; required with ``then``); default: the first object of
    ``object_kind``."""
    then: Annotated[tuple[TaskStep, ...], Field(strict=False, max_length=MAX_ENTRIES)] = ()
    """The steps after the first (version 2), in order."""

    @model_validator(mode="after")
    def _check_task(self) -> JobRequest:
        problem = task_problem(self)
        if problem is not None:
            raise PydanticCustomError("task", "{msg}", {"msg": problem})
        return self

    @property
    def first_object(self) -> str:
        """The first step's object: ``object_name``, else the first scene object of ``object_kind``."""
        if self.object_name is not None:
            return self.object_name
        return next(e.name for e in SCENE_OBJECTS if e.kind == self.object_kind)

    def steps(self) -> tuple[TaskStep, ...]:
        """Every step of the job, the first (the single grasp's fields) included."""
        first = TaskStep(
            kind="grasp",
            reference=self.first_object,
            reference_pose=self.object_pose,
            dmp=self.dmp,
            timing=StepTiming(
                grip_duration=self.grasp.close_duration,
                rise_delay=self.grasp.close_duration + self.grasp.hold_duration,
                rise_height=self.grasp.lift_height,
                rise_duration=self.grasp.lift_duration,
                settle_duration=self.grasp.settle_duration,
            ),
        )
        return (first, *self.then)


def task_problem(request: JobRequest) -> str | None:
    """What is wrong with ``request``'s task, in words, or ``None`` (the rules of :class:`JobRequest`)."""
    if request.schema_version == 1 and (
        request.then or request.task_kind != DEFAULT_TASK or request.object_name
    ):
        return (
            "schema version 1 carries a single grasp; a task of several steps (task_kind, object_name, then) "
            "needs schema version 2"
        )
    n = 1 + len(request.then)
    if n > MAX_TASK_STEPS:
        return f"a task has at most {MAX_TASK_STEPS} steps, this one has {n}"
    if request.object_name is not None:
        entry = SCENE_OBJECTS[request.object_name]
        if entry.kind != request.object_kind:
            return (
                f"object_name {request.object_name!r} is a {entry.kind or 'pad'}, not a {request.object_kind}"
            )
    elif request.then:
        return "a task of several steps names its first object exactly (object_name)"
    kinds = ("grasp", *(s.kind for s in request.then))
    for i in range(1, len(kinds)):  # the hand holds one object at a time: closes and opens alternate
        if kinds[i] == kinds[i - 1] == "place":
            return f"step {i + 1} opens the hand to place, but it opened at step {i} and never closed again"
        if kinds[i] == kinds[i - 1] == "grasp":
            return f"step {i + 1} closes the hand to grasp, but it still holds what step {i} grasped"
    expected = TASKS[request.task_kind].steps
    if kinds != expected:
        return f"a {request.task_kind} task has the steps {', '.join(expected)}; got {', '.join(kinds)}"
    held: str | None = request.first_object
    supporting: set[str] = set()
    placed: str | None = None
    for i, step in enumerate(request.then, start=2):
        if step.kind == "grasp":
            if not SCENE_OBJECTS[step.reference].graspable:
                return f"step {i} grasps {step.reference!r}, which the hand cannot grasp"
            if step.reference in supporting:
                return f"step {i} grasps {step.reference!r}, which another object stands on"
            held = step.reference
            continue
        assert held is not None and step.kind in STEP_KINDS
        if step.reference == held:
            return f"step {i} puts {held!r} on itself"
        if TASKS[request.task_kind].stacks and placed is not None and step.reference != placed:
            return f"step {i} of a {request.task_kind} puts {held!r} on {step.reference!r}, not on {placed!r}"
        supporting.add(step.reference)
        placed, held = held, None
    return None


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
    reason: ReasonCode | None = None
    """Why the job was rejected, machine-readable (2.1): one of :data:`REJECT_REASONS`; ``None`` unless
    ``state`` is ``rejected``."""
    attempt: Seq = 0
    """Deployments planned so far (the attempt now planning or deployed is this one, counting from 1)."""
    story: Annotated[str, Field(max_length=MAX_TEXT)] | None = None
    """What the last failed attempt taught the avatar, in one line (human-readable; the predictive
    display shows it): the re-plan mode, the evidence used, the belief's spread before and after."""
    step: Annotated[int, Field(ge=1, le=MAX_TASK_STEPS)] | None = None
    """A task of several steps: the step the job is on (from 1). Absent for a single grasp (and from an
    avatar that predates it: every step field is optional, so both sides of schema version 2 read both)."""
    steps: Annotated[int, Field(ge=1, le=MAX_TASK_STEPS)] | None = None
    """How many steps the task has."""
    step_kind: Literal["grasp", "place"] | None = None
    """What the step does."""
    step_object: SceneObjectName | None = None
    """The object the step's hand closes on or carries."""
    step_status: Annotated[str, Field(max_length=32, pattern=r"^[a-z_]{1,32}$")] | None = None
    """The step's own status (``planning``, ``learning``, ``deploying``, ``replanning``, ...)."""

    @model_validator(mode="after")
    def _steps_need_version_2(self) -> JobStatus:
        fields = (self.step, self.steps, self.step_kind, self.step_object, self.step_status)
        if self.schema_version == 1 and any(f is not None for f in fields):
            raise PydanticCustomError(
                "schema_version", "schema version 1 carries no step of a task; the step fields need version 2"
            )
        if self.step is not None and self.steps is not None and self.step > self.steps:
            raise PydanticCustomError(
                "step",
                "step {step} is beyond the task's {steps} steps",
                {"step": self.step, "steps": self.steps},
            )
        return self


class JobResult(WireMessage):
    """The final outcome of a job, re-sent until a ResultAck arrives. ``dmp`` is the DMP the last
    deployment executed (after learning: its weights and goal, retargeted to the object the avatar
    perceived), ``None`` when nothing was deployed."""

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
    reason: ReasonCode | None = None
    """As :attr:`JobStatus.reason` (2.1)."""


class WorldState(WireMessage):
    """Object poses as the avatar perceives them (name → pose), stamped on the avatar's clock."""

    type: Literal["WorldState"] = "WorldState"
    seq: Seq
    stamp: Stamp = Field(default_factory=_now)
    objects: Annotated[
        dict[Annotated[str, Field(pattern=r"^[a-z][a-z0-9_]{0,31}$")], Pose], Field(max_length=64)
    ]


class Heartbeat(WireMessage):
    """Liveness both ways. ``expected_delay`` is the sender's expected one-way delay (seconds), which also
    sets how often it beats (``common.custody.heartbeat_interval``): the receiver times its liveness
    threshold from the larger of its own and this one (``common.station.Station``); ``last_seen`` is the
    last heartbeat ``seq`` it received from the other side; ``status_seqs`` the highest JobStatus seq it
    holds per active job."""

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
