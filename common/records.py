"""The avatar's job records, typed: the job summary, its attempts, its learning updates, and the views the
avatar's HTTP API serves (a job, its events, the station's health).

Who uses them: the pipeline writes a job's summary and events (``avatar_station.pipeline``) through the job
store (``avatar_station.store``), which keeps them as JSON; the HTTP API (``avatar_station.api``) serves
them; the renderer (``avatar_station.render``) reads a job's attempts and poses from them; the scenario
report (``input_station.scenario``) reads a job's summary from the avatar's API.

Compatibility: a store outlives the build that wrote it, so a record must be readable whatever build
wrote it. Every field has a default (a field an older build did not write reads as its default), a field
this build does not know is kept and served as it was stored (``extra="allow"``), and a stored field whose
value does not fit its type is left out of the typed record (:meth:`Record.from_stored` logs it; the
job's :class:`JobView` names it in ``unreadable``), and kept as it was in the store. Models are lax (not
the wire's strict models): JSON has no difference between ``1`` and ``1.0``.

Adding a job field: one field with a default on :class:`JobSummary` (or :class:`Attempt`, ...); the store
refuses summary changes that name no field, so a misspelt one fails where it is written.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from typing import Any, Self

from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, ValidationError

from common.messages import GraspTiming, TaskSettings
from common.vocabulary import JobState

log = logging.getLogger(__name__)


class Record(BaseModel):
    """Shared settings of the stored records (module docstring): lax, frozen, unknown fields kept."""

    model_config = ConfigDict(extra="allow", frozen=True)

    _unreadable: dict[str, Any] = PrivateAttr(default_factory=dict)

    @classmethod
    def from_stored(cls, data: Mapping[str, Any], *, what: str = "record") -> Self:
        """The record in ``data`` (a stored JSON object), leaving out the top-level fields whose values do
        not fit (logged; :attr:`unreadable` holds them as they were)."""
        raw = dict(data) if isinstance(data, Mapping) else {}
        bad: dict[str, Any] = {}
        while True:
            try:
                record = cls.model_validate(raw)
                break
            except ValidationError as exc:
                names = {e["loc"][0] for e in exc.errors() if e["loc"] and e["loc"][0] in raw}
                if not names:
                    raise
                for name in names:
                    bad[str(name)] = raw.pop(name)
        if bad:
            log.warning(
                "%s: stored fields this build cannot read, left out: %s", what, ", ".join(sorted(bad))
            )
        record._unreadable = bad
        return record

    @property
    def unreadable(self) -> dict[str, Any]:
        """The stored fields :meth:`from_stored` left out, by name, as they were stored."""
        return dict(self._unreadable)

    def stored(self) -> dict[str, Any]:
        """What the store keeps: the fields that were set (and the unknown ones), as JSON data."""
        return self.model_dump(mode="json", exclude_unset=True)


# ---------------------------------------------------------------------------------------------- parts
class Timings(Record):
    """When the job reached each step, on the avatar's clock (Unix seconds)."""

    received_at: float | None = None
    planning_at: float | None = None
    first_check_at: float | None = None
    plan_ready_at: float | None = None
    deployed_at: float | None = None
    finished_at: float | None = None


class SafetyViolation(Record):
    """One safety limit broken (``avatar_station.safety.Violation``); ``value`` is ``None`` if it was not
    finite."""

    limit: str
    value: float | None = None
    bound: float
    time: float


class SafetyCheck(Record):
    """The safety envelope's verdict on a trajectory (``avatar_station.safety.SafetyReport``)."""

    ok: bool
    violations: list[SafetyViolation] = Field(default_factory=list)
    peaks: dict[str, float] = Field(default_factory=dict)


class DeploymentOutcome(Record):
    """What the robot did with a deployed trajectory."""

    success: bool
    fingers: int
    lift: float
    max_table_force: float


class FirstCheck(Record):
    """The first simulation check of a job, announced at once (``kind = "first_check"``): the decoded
    DMP's one roll-out on the farm with the object at the perceived pose, and the safety envelope's
    verdict on its commanded motion (``reason`` names what it breaks)."""

    success: bool
    fingers: int
    deployable: bool
    reason: str | None = None


class BeliefView(Record):
    """The avatar's belief about the target object at a glance (``avatar_station.belief.Belief.summary``):
    its weighted mean pose (6-D), the standard deviations of x, y (m) and yaw (rad), the horizontal
    spread ``sqrt(σx² + σy²)`` (m), the effective sample size and the number of hypotheses."""

    mean: list[float] = Field(default_factory=list)
    std: list[float] = Field(default_factory=list)
    position_spread: float = 0.0
    ess: float = 0.0
    particles: int = 0


class Evidence(Record):
    """What the robot measured during a failed deployment (``avatar_station.evidence.SensorRecord``):
    per finger, when it first touched the object (seconds from the start; ``None``: never), where the hand
    was at the first touch, the measured lift, and the grasp as the robot could tell."""

    onsets: dict[str, float | None] = Field(default_factory=dict)
    hand_at_contact: list[float] | None = None
    lift: float = 0.0
    success: bool = False


class BeliefUpdate(Record):
    """How a failed attempt changed the belief, as the re-plan mode did it: ``belief`` (the sensor record
    explained on the farm against every hypothesis, then a new perception), ``reperceive`` and ``robot``
    (a new belief from a new perception only). ``after_contacts`` and ``ess_contacts``: right after the
    contact evidence; ``consistent``: hypotheses whose predicted contacts were exactly the measured ones;
    ``predicted_push``: the weighted mean push (m) the farm predicted; ``reset``: the new perception was
    explained by no hypothesis and restarted the belief there. Also the kind ``belief_update`` event."""

    attempt: int
    mode: str
    before: BeliefView | None = None
    after_contacts: BeliefView | None = None
    after: BeliefView | None = None
    ess_contacts: float | None = None
    resampled: bool = False
    reset: bool = False
    consistent: int | None = None
    predicted_push: float | None = None
    tipped: float | None = None
    evidence: Evidence | None = None
    perception: list[float] | None = None


class Attempt(Record):
    """One planning attempt of a job: how its belief came to be (``mode``: ``prior`` for the first, else
    the re-plan mode) and what it said (``belief``), where it learned, how long, the policy's goal and its
    costs per update, roll-outs executed on the robot while learning (``robot`` mode), the safety check,
    (if it got that far) the deployment, and, when that failed, how the belief was updated from it."""

    attempt: int
    world: str
    mode: str | None = None
    belief: BeliefView | None = None
    robot_executions: int = 0
    updates: int = 0
    succeeded_in_simulation: bool = False
    best_cost: float | None = None
    goal: list[float] = Field(default_factory=list)
    rollouts: int = 0
    costs: list[float] = Field(default_factory=list)
    safety: SafetyCheck | None = None
    deployment: DeploymentOutcome | None = None
    belief_update: BeliefUpdate | None = None


# ---------------------------------------------------------------------------------------------- events
class LearningUpdate(Record):
    """The event of one learning update (``kind = "update"``): the noise-free policy's cost, fingers and
    success, the new roll-outs' costs, the exploration level and the update's wall time; in a task of
    several steps, the ``step`` (from 1) it learns."""

    attempt: int
    step: int | None = None
    world: str
    update: int
    rollout_costs: list[float] = Field(default_factory=list)
    best_cost: float
    mean_cost: float
    fingers: float | None = None
    success: bool = False
    gamma: float
    wall_time: float

    @classmethod
    def of(cls, report: Any, *, attempt: int, world: str, step: int | None = None) -> LearningUpdate:
        """The event of a learning loop's update report (``avatar_station.learning.UpdateReport``)."""
        return cls(
            attempt=attempt,
            step=step,
            world=world,
            update=report.update,
            rollout_costs=[float(c) for c in report.rollout_costs],
            best_cost=float(report.best_cost),
            mean_cost=float(report.mean_cost),
            fingers=report.fingers,
            success=bool(report.success),
            gamma=float(report.gamma),
            wall_time=float(report.wall_time),
        )


class Resumed(Record):
    """The event of a job resumed after a restart (``kind = "resumed"``), at the update it had reached."""

    attempt: int
    update: int | None = None


class RobotWait(Record):
    """The event of a job waiting for the robot (``kind = "robot_unreachable"``: ``op`` could not be
    sent, ``reason`` says why) and of its end (``kind = "robot_back"``, after ``waited_s`` seconds)."""

    op: str
    reason: str | None = None
    waited_s: float | None = None


class DeploymentFailed(Record):
    """The event of a deployment that did not grasp (``kind = "deployment_failed"``): the job re-plans."""

    attempt: int
    fingers: int
    lift: float


class StepStatus(Record):
    """One step of a task of several steps as the job runs it (docs/architecture.md#tasks-of-several-steps):
    its position (``index``, from 0), ``kind`` (``grasp`` or ``place``), the ``object`` the hand closes on or
    carries, its ``reference`` (that object, or the support), its ``status`` (``pending``, ``planning``,
    ``learning``, ``deploying``, ``replanning``, ``succeeded``, ``failed``), whether its last deployment
    succeeded on the robot (``success``; None before one), how many times it was deployed (``attempts``),
    the learning updates it took over all its plans (``updates``), what the robot measured on its last
    deployment (``measured``), and the evidence its last failed deployment gave (``evidence``)."""

    index: int
    kind: str
    object: str
    reference: str
    status: str = "pending"
    success: bool | None = None
    attempts: int = 0
    updates: int = 0
    dmp_only_success: bool | None = None
    measured: dict[str, float] = Field(default_factory=dict)
    evidence: dict[str, Any] | None = None


class StepEvent(Record):
    """The event of a step changing its status (``kind = "step"``): the step (``step``, from 1, of
    ``steps``), its kind, object and new status, and its attempts and updates so far."""

    step: int
    steps: int
    kind: str
    object: str
    status: str
    attempts: int = 0
    updates: int = 0
    success: bool | None = None
    error: str | None = None


# ---------------------------------------------------------------------------------------------- the job
class JobSummary(Record):
    """Everything the avatar knows about a job besides its state (the store's ``summary``)."""

    # From the request, at intake.
    object_kind: str | None = None
    object_pose_demo: list[float] | None = None
    """The object's pose at demonstration time (the operator's local model)."""
    task: TaskSettings | None = None
    grasp: GraspTiming | None = None
    n_basis: int | None = None
    created_at: float | None = None
    """When the input station made the request (its clock)."""
    request_bytes: int | None = None
    timings: Timings = Field(default_factory=Timings)
    # Why it was rejected, failed or cancelled.
    error: str | None = None
    reason: str | None = None
    """The machine-readable reason of a rejection (the codec's or the intake's)."""
    # Perception and decoding.
    perceived_pose: list[float] | None = None
    """The first perception of the target object (what the prior belief was made from)."""
    perception_std: list[float] | None = None
    """The spread the robot's driver stated for it: position (m, per axis), yaw (rad), and the share of
    the error that persists between looks."""
    replan_mode: str | None = None
    """How this job re-plans after a failed deployment (the avatar's ``pipeline.replan_mode``)."""
    belief: BeliefView | None = None
    """The avatar's belief about the target object now."""
    hand_start: list[float] | None = None
    decoded_goal: list[float] | None = None
    dmp_only_success: bool | None = None
    """Whether the decoded DMP alone passed the first check: the farm's verdict at update 0, against the
    prior belief's draws (no one asks the robot: only it knows where the object truly is)."""
    robot_wait: str | None = None
    """Why the job is waiting for the robot now (it is unreachable), or None."""
    ik_grasp_error: float | None = None
    """The arm's inverse-kinematics residual at the grasp (m), when the job failed as out of reach."""
    first_check: FirstCheck | None = None
    # Learning, summed over attempts.
    attempt: int | None = None
    """The attempt now learning."""
    updates: int = 0
    rollouts: int = 0
    best_cost: float | None = None
    final_cost: float | None = None
    fingers: int | None = None
    costs: list[float] = Field(default_factory=list)
    """The noise-free policy's cost at every update, attempt after attempt."""
    attempts: list[Attempt] = Field(default_factory=list)
    # A task of several steps.
    task_kind: str | None = None
    """``grasp`` for a single grasp; ``place`` or ``tower`` for a task of several steps."""
    step: int | None = None
    """The step the job is on (from 1), for a task of several steps."""
    steps: list[StepStatus] = Field(default_factory=list)
    """Every step of a task of several steps and how it went (empty for a single grasp)."""
    # The outcome.
    success: bool = False
    lifted: bool = False
    lift: float | None = None


class JobView(BaseModel):
    """One job as the avatar's HTTP API serves it."""

    job_id: str
    state: JobState
    seq: int
    arrival: int
    queue_position: int | None = Field(None, description="0 = running, 1 = next, … (None once finished)")
    received_at: float
    updated_at: float
    result_acknowledged: bool
    summary: JobSummary
    step: int | None = Field(None, description="a task of several steps: the step it is on (from 1)")
    steps: list[StepStatus] = Field(
        default_factory=list, description="a task of several steps: every step and how it went"
    )
    unreadable: list[str] = Field(
        default_factory=list,
        description="summary fields the store holds that this build cannot read (written by another build)",
    )


class EventView(BaseModel):
    """One entry of a job's history: the state it left the job in, and what happened (``data``: a
    :class:`LearningUpdate` for ``update``, :class:`Resumed` for ``resumed``, :class:`DeploymentFailed`
    for ``deployment_failed``, :class:`FirstCheck` for ``first_check``, the changed summary fields for


    for ``deployment_failed``, :class:`BeliefUpdate` for ``belief_update``, the changed summary fields for
    ``state``)."""

    seq: int
    t: float
    state: JobState
    kind: str
    data: dict[str, Any]


EVENT_DATA: dict[str, type[Record]] = {
    "update": LearningUpdate,
    "resumed": Resumed,
    "deployment_failed": DeploymentFailed,
    "first_check": FirstCheck,
    "belief_update": BeliefUpdate,
    "robot_unreachable": RobotWait,
    "robot_back": RobotWait,
    "step": StepEvent,
}
"""The model of each event kind's data (``state`` events carry changed summary fields)."""


# ---------------------------------------------------------------------------------------------- health
class PeerView(BaseModel):
    """The other site as heard through its heartbeats (``common.custody.Liveness``)."""

    reachable: bool
    last_heard_age_s: float | None = None
    timeout_s: float
    last_seq: int | None = None
    expected_delay_s: float


class LinkView(BaseModel):
    """The link as this station has used it: its expected delay and message counters."""

    expected_delay_s: float
    counters: dict[str, int] = Field(default_factory=dict)
    rejections_by_reason: dict[str, int] = Field(default_factory=dict)


class FarmView(BaseModel):
    """The robot farm at a glance (the farm's own health report, served as it gives it; ``error`` when it
    could not be asked)."""

    model_config = ConfigDict(extra="allow")

    ok: bool | None = None
    error: str | None = None


class RobotView(BaseModel):
    """The robot driver as the avatar sees it (``avatar_station.robot_client``): whether it answers, since
    when it does not, what it last said about itself, the child process (when the avatar started it)."""

    model_config = ConfigDict(extra="allow")

    mode: str | None = None
    """``child`` (the avatar starts and restarts it), ``attach`` (a driver already running) or ``local``
    (a robot object handed to the daemon in-process)."""
    reachable: bool | None = None
    unreachable_since: float | None = None
    last_error: str | None = None


class Health(BaseModel):
    """The avatar station's ``GET /health``."""

    status: str
    site: str
    uptime_s: float
    queue: list[str]
    running: str | None = None
    peer: PeerView
    farm: FarmView = Field(default_factory=FarmView)
    robot: RobotView = Field(default_factory=RobotView)
    link: LinkView
    threads: dict[str, Any] = Field(default_factory=dict)
    """The supervised threads (alive, restarts, last error) and ``failure``: why the station stopped
    itself, if it did (then ``status`` is ``failed``)."""
