"""How the avatar plans an attempt and re-plans after a failed one, from what it can know
(docs/architecture.md#what-knows-the-truth).

The avatar's knowledge of the target object is a :class:`~avatar_station.belief.Belief`, never its true
pose (only the robot knows that, and it says only what it perceives and what it measured):

1. **The prior** (:func:`prior_belief`): hypotheses drawn around the first perception with the spread the
   robot's driver states for it.
2. **An attempt's plan** (:func:`attempt_setup`, :func:`attempt_learning`): the received DMP decoded for the
   belief's mean pose, its goal bounded by the belief's spread, then checked and learned on the farm in
   the ``belief`` world: every roll-out's object pose is a draw from the belief, and the noise-free
   policy counts as a success only if it grasps in at least ``check_success`` of ``check_draws`` draws
   (robust success).
3. **After a failed deployment** the belief is renewed as the re-plan mode says (:func:`renew_belief`):

   - ``belief``: the deployment's sensor record is explained on the farm (the executed trajectory
     against every hypothesis, one batch), the hypotheses are weighed by how well their predicted contacts
     match the measured ones and moved by their predicted push, a new perception is fused in and the
     belief resampled (:func:`avatar_station.evidence.update_after_attempt`);
   - ``reperceive``: a new prior from a new perception only (the baseline: what a second look alone says);
   - ``robot``: like ``reperceive``, and the next plan is learned with every roll-out *executed on the
     robot* (:class:`RobotEvaluator`), one at a time, each checked by the safety envelope first (the
     paper's remedy; slow by design: a roll-out costs a real execution).

   Then the next attempt plans from the renewed belief, as in step 2, until the job's attempts run out.

The experiments (``mmt-experiment belief``) run the same functions with a stand-in robot, and add the two
modes no avatar can have: ``dmp`` (the decoded DMP deployed, no learning) and ``oracle`` (re-planning
against the true pose, the paper's evaluation mode and the upper bound). They are not in
:data:`REPLAN_MODES`, and the avatar's config refuses them.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from avatar_station.belief import Belief, BeliefSettings
from avatar_station.evidence import (
    AttemptUpdate,
    EvidenceModel,
    SensorRecord,
    predict_attempt,
    update_after_attempt,
)
from avatar_station.farm.base import Evaluator, FarmHealth
from avatar_station.grasp_task import BELIEF_WORLD, GraspLearning, GraspSetup, belief_setup
from avatar_station.safety import SafetyLimits, check_deployments
from common.messages import TaskSettings
from common.scene import FINGERS, TIMESTEP
from common.sim import GraspResult, GraspTiming

Array = NDArray[np.float64]
REPLAN_MODES: tuple[str, ...] = ("belief", "reperceive", "robot")
"""The re-plan modes an avatar can be configured with (``pipeline.replan_mode``)."""
PRIOR = "prior"
"""The mode recorded for a job's first attempt: its belief is the prior from the first perception."""
ROBOT_WORLD = "robot"
"""The world recorded for an attempt learned on the robot itself."""


@dataclass(frozen=True)
class ReplanSettings:
    """The avatar's side of planning and re-planning (from ``PipelineSettings``): the re-plan ``mode``,
    the belief's size, the robust check (``check_draws`` belief draws, a success in ``check_success`` of
    them), re-planning's goal learning and update cap, the update cap of learning on the robot, and the
    evidence model."""

    mode: str = "belief"
    particles: int = 128
    check_draws: int = 8
    check_success: float = 0.25
    learn_goal: bool = True
    max_updates: int = 100
    robot_max_updates: int = 10
    evidence: EvidenceModel = field(default_factory=EvidenceModel)

    def __post_init__(self) -> None:
        if self.mode not in REPLAN_MODES:
            raise ValueError(f"re-plan mode must be one of {REPLAN_MODES}, got {self.mode!r}")

    @property
    def belief(self) -> BeliefSettings:
        return BeliefSettings(particles=self.particles)


# ---------------------------------------------------------------------------------------------- beliefs
def prior_belief(
    pose: ArrayLike, position_std: float, yaw_std: float, seed: int | list[int], particles: int
) -> Belief:
    """The prior from a perception ``pose`` and the driver's stated spread (seeded: the same job gets the
    same belief on a restarted avatar)."""
    rng = np.random.default_rng(seed)
    return Belief.from_perception(pose, position_std, yaw_std, rng, BeliefSettings(particles=particles))


def belief_view(belief: Belief) -> dict[str, Any]:
    """The belief's summary as a job records it (``common.records.BeliefView``)."""
    return belief.summary()


@dataclass(frozen=True, eq=False)
class Renewal:
    """A belief renewed after a failed attempt: the new belief and the story of how it was made
    (``common.records.BeliefUpdate`` fields)."""

    belief: Belief
    story: dict[str, Any]


def renew_belief(
    mode: str,
    belief: Belief,
    *,
    perception: ArrayLike,
    position_std: float,
    yaw_std: float,
    correlation: float,
    previous: ArrayLike,
    record: SensorRecord | None,
    explain: Callable[[Belief], GraspResult] | None,
    seed: int | list[int],
    settings: ReplanSettings,
) -> Renewal:
    """The belief after a failed attempt (module docstring, step 3), from the belief the attempt planned
    against, the new ``perception`` (6-D, with the driver's spread and correlation between looks), the
    ``previous`` perception, the deployment's sensor ``record`` and ``explain(belief)``: the executed
    trajectory simulated against every hypothesis (:func:`predict_attempt`, one farm batch).

    In ``belief`` mode a robot that recorded nothing (``record`` is ``None``) leaves only the new
    perception, fused with the old belief; the story says so (``evidence`` is ``None``)."""
    rng = np.random.default_rng(seed)
    before = belief.summary()
    look = [float(v) for v in np.asarray(perception, dtype=float)]
    if mode in ("reperceive", "robot"):
        new = Belief.from_perception(perception, position_std, yaw_std, rng, settings.belief)
        story: dict[str, Any] = {"mode": mode, "before": before, "after": new.summary(), "perception": look}
        return Renewal(new, story)
    if mode != "belief":
        raise ValueError(f"re-plan mode must be one of {REPLAN_MODES}, got {mode!r}")
    if record is None or explain is None:
        rho = correlation if correlation > 0 else 0.0
        offsets = None if rho == 0 else rho * belief.offsets_to(previous)
        shrink = math.sqrt(1.0 - rho**2)
        fused = belief.fused(perception, position_std * shrink, yaw_std * shrink, offsets)
        final, resampled = fused.maybe_resampled(rng, settings.belief)
        story = {
            "mode": mode,
            "before": before,
            "after": final.summary(),
            "resampled": resampled,
            "perception": look,
        }
        return Renewal(final, story)
    update: AttemptUpdate = update_after_attempt(
        belief,
        record,
        explain(belief),
        rng,
        perception=perception,
        position_std=position_std,
        yaw_std=yaw_std,
        previous=previous,
        correlation=correlation,
        model=settings.evidence,
        settings=settings.belief,
    )
    return Renewal(update.belief, {"mode": mode, **update.to_plain()})


def explainer(
    evaluator: Evaluator, target: str, reach: ArrayLike, dt: float, timing: GraspTiming
) -> Callable[[Belief], GraspResult]:
    """``explain(belief)`` for :func:`renew_belief`: the executed ``reach`` against every hypothesis."""
    return lambda belief: predict_attempt(evaluator, target, reach, dt, timing, belief)


# ---------------------------------------------------------------------------------------------- plans
def attempt_setup(setup: GraspSetup, belief: Belief) -> GraspSetup:
    """The attempt's grasp setup: decoded for the belief's mean, bounded by its spread, drawing from it."""
    return belief_setup(setup, belief)


def attempt_learning(
    task: TaskSettings, attempt: int, settings: ReplanSettings, *, world: str = BELIEF_WORLD
) -> GraspLearning:
    """How attempt ``attempt`` learns: the job's learning settings in the ``belief`` world with the
    avatar's robust check; a re-plan (``attempt`` > 0) with the avatar's goal learning and update cap, or
    (``robot`` mode) the robot's update cap and a check of the one execution per update (the robot's
    single world: no draws)."""
    values: dict[str, Any] = {"world": world, "check_draws": settings.check_draws}
    learning = GraspLearning.from_task(
        task,
        world=world,
        learn_goal=None if attempt == 0 else settings.learn_goal,
        max_updates=None if attempt == 0 else settings.max_updates,
    )
    if attempt > 0 and settings.mode == "robot":
        values.update(max_updates=settings.robot_max_updates, check_draws=1, world="perceived")
    return replace(learning, check_success=settings.check_success, **values)


# ---------------------------------------------------------------------------------------------- the robot
class RobotEvaluator:
    """An :class:`~avatar_station.farm.Evaluator` whose roll-outs are executions on the robot, one at a
    time (``robot`` mode): each trajectory is first judged by the safety envelope, and one it would refuse
    is not executed (it counts as a failed roll-out that touched nothing); the others are executed by
    ``execute(reach, dt, timing, target)`` (the robot interface's) and their outcome and sensor record
    become the roll-out's result. The object poses the learning world asks for are ignored: the object is
    wherever it really is. :attr:`executions` counts the executions, :attr:`refused` the refusals."""

    def __init__(
        self,
        execute: Callable[[Array, float, GraspTiming, str], Any],
        limits: SafetyLimits | None = None,
        *,
        on_execution: Callable[[int], None] | None = None,
    ) -> None:
        self._execute = execute
        self.limits = limits or SafetyLimits()
        self.executions = 0
        self.refused = 0
        self.on_execution = on_execution

    def evaluate(
        self,
        target: str,
        trajectories: ArrayLike,
        dt: float,
        timing: GraspTiming,
        object_poses: ArrayLike,
    ) -> GraspResult:
        traj = np.asarray(trajectories, dtype=float)
        poses = np.asarray(object_poses, dtype=float)
        if traj.ndim != 3 or traj.shape[2] != 6 or poses.shape != (traj.shape[0], 6):
            raise ValueError(f"robot roll-outs must be (B, N, 6) with (B, 6) poses, got {traj.shape}")
        judged = check_deployments(traj, dt, timing, self.limits)
        rows: list[Any] = []
        for i in range(traj.shape[0]):
            if not bool(judged.ok[i]):
                self.refused += 1
                rows.append(None)
                continue
            rows.append(self._execute(traj[i], dt, timing, target))
            self.executions += 1
            if self.on_execution is not None:
                self.on_execution(self.executions)
        return _robot_result(rows, poses)

    def health(self) -> FarmHealth:
        return FarmHealth(
            ok=True, closed=False, backend="robot", workers=(), batches=0, rollouts=0, restarts=0
        )

    def close(self) -> None:
        pass


def _robot_result(rows: list[Any], poses: Array) -> GraspResult:
    """Executions' outcomes (``Deployment``; ``None``: refused, not executed) as a :class:`GraspResult`.
    What a robot does not measure is left neutral: no object move it did not report, no object force."""
    b = len(rows)
    nf = len(FINGERS)
    out: dict[str, Any] = {
        "fingers": np.zeros(b, dtype=np.int64),
        "fingers_end": np.zeros(b, dtype=np.int64),
        "contacts_end": np.zeros((b, nf), dtype=bool),
        "lift": np.zeros(b),
        "displacement": np.zeros(b),
        "max_table_force": np.zeros(b),
        "max_object_force": np.zeros(b),
        "success": np.zeros(b, dtype=bool),
        "object_start": poses[:, :3].copy(),
        "object_end": poses[:, :3].copy(),
        "contact_onset": np.full((b, nf), -1, dtype=np.int64),
        "contact_hand": np.zeros((b, 3)),
        "object_end_quat": np.tile([1.0, 0.0, 0.0, 0.0], (b, 1)),
    }
    for i, d in enumerate(rows):
        if d is None:
            continue
        detail = d.detail if isinstance(d.detail, dict) else {}
        out["fingers"][i] = d.fingers
        out["fingers_end"][i] = int(detail.get("fingers_end", d.fingers))
        ends = detail.get("contacts_end")
        if isinstance(ends, dict):
            out["contacts_end"][i] = [bool(ends.get(f, False)) for f in FINGERS]
        out["lift"][i] = d.lift
        out["displacement"][i] = float(detail.get("displacement", 0.0))
        out["max_table_force"][i] = d.max_table_force
        out["max_object_force"][i] = float(detail.get("max_object_force", 0.0))
        out["success"][i] = d.success
        record = d.record
        if record is not None:
            step = float(getattr(record, "step", TIMESTEP))
            onsets = np.asarray(record.onsets, dtype=float)
            steps = np.where(np.isfinite(onsets), np.round(onsets / step) - 1, -1)
            out["contact_onset"][i] = steps.astype(np.int64)
            if record.hand_at_contact is not None:
                out["contact_hand"][i] = record.hand_at_contact
    return GraspResult(**out)
