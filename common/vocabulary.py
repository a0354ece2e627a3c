"""The project's vocabulary: every named choice the stations, the wire, the configs and the CLIs share.

Each kind of name has one registry here, and only here; everything else derives from it:

- :data:`LEARNERS` (pi2, pibb, power, enac): wire and config validation (``TaskSettings.learner``), the
  CLIs' ``--learner`` choices, the experiments' sweeps and figure labels, the learning loop's dispatch;
- :data:`OBJECT_KINDS` (box, cylinder, cube): ``JobRequest.object_kind``, the input API's uploads, the
  ``--object`` choices, the scene's objects (``common.scene.OBJECTS``);
- :data:`SCENE_KINDS` (floating, arm): ``world.scene`` in the avatar's config, the ``--scene`` choices;
- :data:`WORLDS` (perceived, randomized, true): where learning places the object (``TaskSettings``, the
  grasp task and the experiments; the avatar's pipeline learns in the grasp task's ``belief`` world);
- :data:`SCENE_OBJECTS` (box, cylinder, cube1 … cube3, pad): the named bodies of the task scene a step of a
  task may refer to (``common.messages.TaskStep.reference``; their geometry is ``common.scene``'s);
- :data:`TASKS` (grasp, place, tower): what a job asks the avatar to do, and the kinds of its steps;
- :class:`JobState` (received … cancelled): the wire's ``JobStatus.state`` and ``JobResult.state``, the
  avatar's job store, the APIs.

A registry is read when it is used, not when a module is imported: a learner registered at start-up (or in a
test) is accepted by every validator and offered by every command-line parser built after that.

**Adding a learner** is one new module and one line in :data:`LEARNERS`. The module (e.g.
``avatar_station/learning/pi2.py``) defines ``SETTINGS``, its settings dataclass (every field with a
default), and ``UPDATE(policy, rollouts, costs, basis, settings) -> Policy``, its pure update
(``avatar_station.learning.loop`` resolves both). What the rest of the code needs to know about a learner is
a property of its entry, never an ``if`` on its name: how it explores (:class:`Exploration`), whether it
can learn the goal, the roll-outs an update needs at least, and its label and colour in figures.

**Adding an object kind** is one line in :data:`OBJECT_KINDS` (its name and primitive shape) and its
objects' geometry and default places in ``common.scene.OBJECTS``; each such object (or a pad) is also one
line in :data:`SCENE_OBJECTS`, the names a task's steps may refer to. **Adding a scene kind** is one line in
:data:`SCENE_KINDS` and its construction in ``common.scene``. **Adding a task** is one line in
:data:`TASKS` (with the kinds of its steps) and its implementation. **Adding a job state** is one member
of :class:`JobState` (with its finality and meaning on the same line).

Names are lower-case identifiers (``[a-z][a-z0-9_]*``, at most 32 characters): they travel in JSON,
msgpack, TOML, CSV columns and file names. This module imports nothing of the project and nothing heavy.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from enum import StrEnum
from typing import TYPE_CHECKING, Annotated, Any, Final, Generic, Literal, TypeVar

from pydantic import GetCoreSchemaHandler, GetJsonSchemaHandler, Strict
from pydantic_core import PydanticCustomError, core_schema

if TYPE_CHECKING:
    from pydantic.json_schema import JsonSchemaValue

NAME_PATTERN: Final = re.compile(r"^[a-z][a-z0-9_]{0,31}$")


class UnknownName(ValueError):
    """A name no registry entry has; the message lists the known ones."""


# ---------------------------------------------------------------------------------------------- registry
@dataclass(frozen=True, kw_only=True)
class Entry:
    """What every registered name has: the name itself, a label for people, and what it means."""

    name: str
    label: str = ""
    """How figures, reports and help texts write it (default: the name)."""
    description: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not NAME_PATTERN.match(self.name):
            raise ValueError(f"a registered name must match {NAME_PATTERN.pattern}, got {self.name!r}")
        if not self.label:
            object.__setattr__(self, "label", self.name)


E = TypeVar("E", bound=Entry)


class Registry(Generic[E]):
    """The entries of one kind of name, in registration order (which is the order of CLI choices, sweeps
    and figure legends).

    ``registry[name]`` is the entry (:class:`UnknownName` if there is none), ``name in registry`` tests,
    :meth:`names` lists, :meth:`check` validates a value, and :meth:`field` is the pydantic type of a
    field holding one of the names.
    """

    def __init__(self, noun: str, entries: Iterable[E] = ()) -> None:
        self.noun = noun
        self._entries: dict[str, E] = {}
        for entry in entries:
            self.register(entry)

    # ------------------------------------------------------------------ changing it
    def register(self, entry: E) -> E:
        """Add ``entry``; a name may be registered once."""
        if entry.name in self._entries:
            raise ValueError(f"{self.noun} {entry.name!r} is already registered")
        self._entries[entry.name] = entry
        return entry

    def unregister(self, name: str) -> E:
        """Remove ``name`` (and return its entry)."""
        return self._entries.pop(self[name].name)

    @contextmanager
    def registered(self, entry: E) -> Iterator[E]:
        """``entry`` registered for the duration of a ``with`` block (tests, experiments with a learner
        that is not part of the project)."""
        self.register(entry)
        try:
            yield entry
        finally:
            self._entries.pop(entry.name, None)

    # ------------------------------------------------------------------ reading it
    def __getitem__(self, name: str) -> E:
        entry = self._entries.get(name) if isinstance(name, str) else None
        if entry is None:
            raise UnknownName(f"unknown {self.noun} {name!r} (known: {', '.join(self._entries)})")
        return entry

    def get(self, name: str) -> E | None:
        return self._entries.get(name) if isinstance(name, str) else None

    def __contains__(self, name: object) -> bool:
        return isinstance(name, str) and name in self._entries

    def __iter__(self) -> Iterator[E]:
        return iter(tuple(self._entries.values()))

    def __len__(self) -> int:
        return len(self._entries)

    def names(self) -> tuple[str, ...]:
        """Every name, in registration order (use as ``argparse`` ``choices``)."""
        return tuple(self._entries)

    def check(self, name: object) -> str:
        """``name`` if it is registered, else :class:`UnknownName` listing the known names."""
        return self[name].name  # type: ignore[index]

    def field(self) -> Any:
        """The pydantic type of a field holding one of the names (module docstring: read at validation)."""
        return Annotated[str, OneOf(self)]

    def __repr__(self) -> str:
        return f"Registry({self.noun!r}, {list(self._entries)})"


@dataclass(frozen=True)
class OneOf:
    """Pydantic metadata: the string must be a name of ``registry`` *at validation time*.

    Refusals carry pydantic's own ``literal_error`` code (what a ``Literal`` field gives), so the wire's
    error codes are those of the literal types this replaces. The JSON schema lists the names registered
    when the schema is generated.
    """

    registry: Registry[Any]

    def __get_pydantic_core_schema__(
        self, source: Any, handler: GetCoreSchemaHandler
    ) -> core_schema.CoreSchema:
        return core_schema.no_info_after_validator_function(self._validate, handler(source))

    def __get_pydantic_json_schema__(
        self, schema: core_schema.CoreSchema, handler: GetJsonSchemaHandler
    ) -> JsonSchemaValue:
        out = handler(schema)
        out["enum"] = list(self.registry.names())
        return out

    def _validate(self, value: str) -> str:
        if value not in self.registry:
            expected = _either(self.registry.names())
            raise PydanticCustomError("literal_error", "Input should be {expected}", {"expected": expected})
        return value


def _either(names: Iterable[str]) -> str:
    """``'a', 'b' or 'c'``: how pydantic words the values a literal accepts."""
    quoted = [repr(n) for n in names]
    return quoted[0] if len(quoted) == 1 else f"{', '.join(quoted[:-1])} or {quoted[-1]}"


# ---------------------------------------------------------------------------------------------- learners
class Exploration(StrEnum):
    """Where a learner's roll-outs explore (``avatar_station.learning.exploration``)."""

    PARAMETERS = "parameters"
    """``θ + ε`` (and ``g + ε^g`` when learning the goal): the policy's weights are perturbed."""
    ACTIONS = "actions"
    """The mean trajectory plus noise at every step (coloured in time): the weights are not perturbed."""


@dataclass(frozen=True, kw_only=True)
class Learner(Entry):
    """A policy-search learner (module docstring: adding one).

    ``module``: where its ``SETTINGS`` and ``UPDATE`` live. ``explores``: parameter or action space.
    ``learns_goal``: whether it can learn the goal as well as the shape (a job asking for goal learning
    with a learner that cannot gets shape learning only). ``min_rollouts``: new roll-outs per update it
    needs at least. ``color``: its colour in figures.
    """

    module: str
    explores: Exploration = Exploration.PARAMETERS
    learns_goal: bool = True
    min_rollouts: int = 1
    color: str = "#7f7f7f"

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.module:
            raise ValueError(f"learner {self.name!r} names no module")
        if not isinstance(self.min_rollouts, int) or self.min_rollouts < 1:
            raise ValueError(f"learner {self.name!r}: min_rollouts must be a positive integer")


LEARNERS: Final[Registry[Learner]] = Registry(
    "learner",
    [
        Learner(
            name="pi2",
            label="PI²",
            module="avatar_station.learning.pi2",
            color="#1f77b4",
            description="PI² per time step, with goal learning (Theodorou 2010, Stulp 2011)",
        ),
        Learner(
            name="pibb",
            label="PI^BB",
            module="avatar_station.learning.pibb",
            color="#2ca02c",
            description="PI^BB: black-box PI² over whole roll-outs, with goal learning (Stulp 2012)",
        ),
        Learner(
            name="power",
            label="PoWER",
            module="avatar_station.learning.power",
            color="#ff7f0e",
            description="PoWER: reward-weighted exploration (Kober and Peters 2009)",
        ),
        Learner(
            name="enac",
            label="eNAC",
            module="avatar_station.learning.enac",
            color="#9467bd",
            explores=Exploration.ACTIONS,
            min_rollouts=2,
            description="eNAC: episodic natural actor-critic, action-space exploration (Peters 2008)",
        ),
    ],
)
DEFAULT_LEARNER: Final = "pi2"


# ---------------------------------------------------------------------------------------------- objects
Shape = Literal["box", "cylinder"]


@dataclass(frozen=True, kw_only=True)
class ObjectKind(Entry):
    """A kind of object the operator can demonstrate a grasp of. ``shape``: its primitive (a box's sizes
    are half-extents x, y, z; a cylinder's radius and half-height). Its objects (one or more of the kind,
    with geometry and default places) are in ``common.scene.OBJECTS``."""

    shape: Shape

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.shape not in ("box", "cylinder"):
            raise ValueError(f"object kind {self.name!r}: shape must be 'box' or 'cylinder'")


OBJECT_KINDS: Final[Registry[ObjectKind]] = Registry(
    "object kind",
    [
        ObjectKind(name="box", shape="box", description="a 9 × 7.2 × 7 cm box"),
        ObjectKind(
            name="cylinder", shape="cylinder", description="an upright cylinder, 7 cm wide, 10 cm high"
        ),
        ObjectKind(name="cube", shape="box", description="a 5 cm cube (three of them: cube1, cube2, cube3)"),
    ],
)


# ---------------------------------------------------------------------------------------------- scene objects
@dataclass(frozen=True, kw_only=True)
class SceneObject(Entry):
    """A named body of the task scene that a step of a task may refer to
    (docs/architecture.md#tasks-of-several-steps): an object of a
    kind in :data:`OBJECT_KINDS`, which the hand can grasp, carry and stack, or (``kind`` ``None``) a
    support the hand cannot grasp, such as a target pad on the table. Its geometry and default place are
    ``common.scene``'s (``OBJECTS`` and ``PADS``), which checks that the two agree."""

    kind: str | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.kind is not None and self.kind not in OBJECT_KINDS:
            raise ValueError(f"scene object {self.name!r}: unknown object kind {self.kind!r}")

    @property
    def graspable(self) -> bool:
        """Whether the hand can grasp it (a pad cannot: it only supports what is put on it)."""
        return self.kind is not None


SCENE_OBJECTS: Final[Registry[SceneObject]] = Registry(
    "scene object",
    [
        SceneObject(name="box", kind="box", description="the box"),
        SceneObject(name="cylinder", kind="cylinder", description="the cylinder"),
        SceneObject(name="cube1", kind="cube", description="the red cube (the tower's base)"),
        SceneObject(name="cube2", kind="cube", description="the green cube (the tower's middle)"),
        SceneObject(name="cube3", kind="cube", description="the yellow cube (the tower's top)"),
        SceneObject(name="pad", description="a flat target pad on the table, to put an object on"),
    ],
)


# ---------------------------------------------------------------------------------------------- scenes
@dataclass(frozen=True, kw_only=True)
class SceneKind(Entry):
    """A kind of remote world the avatar's hand acts in (``common.scene.build_scene``)."""


SCENE_KINDS: Final[Registry[SceneKind]] = Registry(
    "scene kind",
    [
        SceneKind(
            name="floating", label="floating hand", description="the hand alone, following a mocap body"
        ),
        SceneKind(name="arm", description="the hand on the flange of a 7-DoF arm (reach and joint limits)"),
    ],
)
DEFAULT_SCENE: Final = "floating"


# ---------------------------------------------------------------------------------------------- worlds
@dataclass(frozen=True, kw_only=True)
class World(Entry):
    """Where the target object stands in learning roll-outs (``avatar_station.grasp_task.LearningWorld``)."""


WORLDS: Final[Registry[World]] = Registry(
    "learning world",
    [
        World(name="perceived", description="at the pose the avatar perceives now"),
        World(name="randomized", description="drawn per roll-out from the perception uncertainty"),
        World(name="true", description="at its true pose (the paper's evaluation mode)"),
    ],
)


# ---------------------------------------------------------------------------------------------- tasks
STEP_KINDS: Final = ("grasp", "place")
"""The kinds of step a task is made of (docs/architecture.md#tasks-of-several-steps): ``grasp`` (reach and
grasp an object; it ends when
the hand has closed on it and lifted it) and ``place`` (carry the object in the hand and put it on a
support; it ends when the hand has opened and withdrawn)."""


@dataclass(frozen=True, kw_only=True)
class TaskKind(Entry):
    """Something a job asks the avatar to do. ``steps``: the kinds of its steps, in order (each a segment
    of one demonstration cut where the grip changes; a grasp always comes first, and grasps and places
    alternate: the hand holds one object at a time). ``stacks``: every place after the first puts its
    object on the object the place before it put down (a tower)."""

    steps: tuple[str, ...] = ("grasp",)
    stacks: bool = False

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.steps or any(k not in STEP_KINDS for k in self.steps):
            raise ValueError(f"task {self.name!r}: steps must be a non-empty sequence of {STEP_KINDS}")
        expected = tuple(STEP_KINDS[i % 2] for i in range(len(self.steps)))
        if self.steps != expected:
            raise ValueError(f"task {self.name!r}: steps must alternate grasp and place from a grasp")


TASKS: Final[Registry[TaskKind]] = Registry(
    "task",
    [
        TaskKind(name="grasp", description="reach the object, close the hand on it and lift it"),
        TaskKind(
            name="place",
            steps=("grasp", "place"),
            description="pick an object and put it on a support (a target pad or another object)",
        ),
        TaskKind(
            name="tower",
            steps=("grasp", "place", "grasp", "place"),
            stacks=True,
            description="the paper's tower of three cubes: cube A on cube B, then cube C on A",
        ),
    ],
)
DEFAULT_TASK: Final = "grasp"


# ---------------------------------------------------------------------------------------------- job states
class JobState(StrEnum):
    """A job's state at the avatar. Adding one: a member here, and in :data:`FINAL_STATES` if it ends the
    job."""

    RECEIVED = "received"
    """Stored at the avatar, waiting in the queue."""
    PLANNING = "planning"
    """Perceiving the object and decoding the DMP for it."""
    SIMULATING = "simulating"
    """Checking the decoded DMP in simulation (update 0 of learning)."""
    LEARNING = "learning"
    """Learning in simulation because the check failed."""
    DEPLOYING = "deploying"
    """Executing on the robot."""
    SUCCEEDED = "succeeded"
    """The robot grasped and lifted the object."""
    FAILED = "failed"
    """No grasp: none found in simulation, refused by the safety envelope, or none on the robot."""
    REJECTED = "rejected"
    """The request could not be accepted (its error says why)."""
    CANCELLED = "cancelled"
    """Stopped by the operator (or over the avatar's API)."""

    @property
    def final(self) -> bool:
        """Nothing happens to the job any more (its result is sent until acknowledged)."""
        return self in FINAL_STATES


FINAL_STATES: Final = frozenset({JobState.SUCCEEDED, JobState.FAILED, JobState.REJECTED, JobState.CANCELLED})
ACTIVE_STATES: Final = frozenset(JobState) - FINAL_STATES


def _final_state(state: JobState) -> JobState:
    if not state.final:
        expected = _either([s.value for s in JobState if s.final])
        raise PydanticCustomError("literal_error", "Input should be {expected}", {"expected": expected})
    return state


@dataclass(frozen=True)
class _FinalOnly:
    """Pydantic metadata: a :class:`JobState` that is final."""

    def __get_pydantic_core_schema__(
        self, source: Any, handler: GetCoreSchemaHandler
    ) -> core_schema.CoreSchema:
        return core_schema.no_info_after_validator_function(_final_state, handler(source))

    def __get_pydantic_json_schema__(
        self, schema: core_schema.CoreSchema, handler: GetJsonSchemaHandler
    ) -> JsonSchemaValue:
        return {"type": "string", "enum": [s.value for s in JobState if s.final]}


FinalJobState = Annotated[JobState, Strict(False), _FinalOnly()]
"""The pydantic type of a final :class:`JobState` (``JobResult.state``); its value as a string is accepted
(from the wire it is one) even in strict models."""


class CustodyState(StrEnum):
    """What the input station shows for a job before the avatar's first status arrives."""

    SENT = "sent"
    """Sent (and re-sent) until the avatar acknowledges custody."""
    ACKNOWLEDGED = "acknowledged"
    """The avatar has stored it; no status has arrived yet."""


# The pydantic field types (``Annotated[str, OneOf(...)]``): the type checker sees a ``str``.
if TYPE_CHECKING:
    LearnerName = str
    ObjectKindName = str
    SceneName = str
    WorldName = str
    TaskName = str
    SceneObjectName = str
else:
    LearnerName = LEARNERS.field()
    ObjectKindName = OBJECT_KINDS.field()
    SceneName = SCENE_KINDS.field()
    WorldName = WORLDS.field()
    TaskName = TASKS.field()
    SceneObjectName = SCENE_OBJECTS.field()
