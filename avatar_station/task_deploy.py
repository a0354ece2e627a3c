"""Running a task of several steps on the robot (docs/architecture.md#tasks-of-several-steps): the
pipeline's task path, beside its grasp path.

The avatar knows the world only from what the robot tells it: perceptions and what it measured of its own
steps (docs/architecture.md#what-knows-the-truth). A task job (:class:`TaskRun`) runs so:

1. **Begin and perceive.** The robot begins the task's world (``begin_task``: every body its steps name),
   and perceives each of those bodies; each becomes a prior :class:`~avatar_station.belief.Belief`
   (``avatar_station.replan.prior_belief``). The avatar's *model* of the world is a
   :class:`~common.sequence.TaskWorld` state with every body at its believed pose.
2. **Plan the rest of the task** from the model's state where the next step begins
   (:func:`avatar_station.task_plan.plan_task`): each step is decoded against what the robot sees of its
   reference object when the step begins (the perception: a body an earlier step of this plan puts down,
   where the model has it), the whole remaining sequence is checked in the model (the carried object in the
   hand, placed cubes where they are), and only the failing steps are learned, each from the model's state
   where it begins, with the loop's updates published (``update`` events name the step). Every step's
   final plan is judged by the safety envelope; a plan that fails in simulation, or that the envelope
   refuses, ends the job.
3. **Deploy the next step** on the robot (``execute_step``); the robot's world persists. The model
   simulates the same step from its own state (its prediction of what the robot did).
4. **Between steps, look again.** Every body not in the hand is perceived again. A body a step put on a
   support is believed where the support is believed to be plus the perceived offset between the two
   (two looks of the same camera share its persistent error, so their difference is what it sees best);
   every other body's belief is fused with the new look (``renew_belief`` without a record: the share of
   the error that persists, as the driver states it, is not counted twice). The model's bodies are moved
   to their new beliefs. If no body moved more than :data:`REPLAN_MOVE`, the next step keeps the plan
   made for it; else the rest of the task is planned again (step 2).
5. **A failed step is re-planned from the evidence of its attempt.** The robot looks again. After a
   failed place, where the carried object came to rest on its support is evidence about the support:
   under hypothesis *h* of the support's pose the object landed where the model's prediction put it, so
   it should be seen at that landing minus *h* relative to the support; every hypothesis is weighed by how
   well that matches the perceived offset (spread :data:`EVIDENCE_STD`) and the belief resampled
   (:meth:`~avatar_station.belief.Belief.reweighted`). A failed grasp's object is believed anew from the
   new look. Then the task is planned again (step 2) from the state the robot reports: a failed place
   starts again from the grasp of its object (the hand has let go of it), a failed grasp from itself.
   Since each step is still decoded against what the robot sees, the model (now where the evidence puts
   the support) is where the decoded step fails and learning moves it. A step deployed
   ``max_attempts`` times without success ends the job. With ``pipeline.replan_mode = "reperceive"`` (the
   baseline) a failed place's support and object are believed anew from the new look alone; the
   ``robot`` mode re-plans a task as ``belief`` does (learning on the robot is for single grasps).

A job's status names the step it is on (``step``, from 1) and every step's (``steps``:
:class:`common.records.StepStatus`); each change is a ``step`` event. A task job interrupted by a restart
of the avatar starts again from its first step: the robot's world begins afresh with it.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Final, cast

import numpy as np
from numpy.typing import NDArray

from avatar_station.belief import Belief, BeliefSettings
from avatar_station.grasp_task import GraspLearning, PerceptionUncertainty
from avatar_station.learning import UpdateReport
from avatar_station.replan import belief_view, prior_belief, renew_belief
from avatar_station.robot import Perception, StepCommand, StepDeployment, TaskRobot
from avatar_station.task_plan import (
    StepPlan,
    TaskLearning,
    TaskPlan,
    TaskStepPlan,
    plan_task,
    task_steps,
    task_world,
)
from common import frames
from common.messages import JobRequest
from common.records import LearningUpdate, StepEvent, StepStatus
from common.scene import OBJECTS, PADS, body_spec
from common.sequence import REST_TOLERANCE, TaskWorld
from common.vocabulary import JobState

if TYPE_CHECKING:
    from avatar_station.pipeline import Pipeline, _Job
    from avatar_station.store import JobRecord

log = logging.getLogger(__name__)
Array = NDArray[np.float64]
REPLAN_MOVE: Final = 0.003
"""m: a look between steps that moves a body of the model further than this re-plans the rest of the
task; a smaller one keeps the plan made for the next step (it was checked in nearly that world)."""
EVIDENCE_STD: Final = 0.005
"""m: the spread (per axis) of the offset the robot sees between a placed object and its support (two
looks whose persistent error cancels; what is left is the looks' noise and the model's error)."""


def task_fields(request: JobRequest) -> dict[str, Any]:
    """The summary fields a job of ``request`` starts with: its ``task_kind`` and, for a task of several
    steps, every step ``pending`` and ``step`` 1."""
    if not request.then:
        return {"task_kind": request.task_kind}
    steps = [
        StepStatus(index=s.index, kind=s.kind, object=s.obj, reference=s.reference)
        for s in task_steps(request)
    ]
    return {"task_kind": request.task_kind, "steps": steps, "step": 1}


def task_bodies(steps: list[TaskStepPlan]) -> list[str]:
    """Every body the steps name (objects first, then pads), each once."""
    names = list(dict.fromkeys([n for s in steps for n in (s.obj, s.reference)]))
    return [n for n in names if n in OBJECTS] + [n for n in names if n in PADS]


@dataclass
class _Model:
    """The avatar's model of the task's world: the simulated state where the next step begins, the
    hand's pose there, every body's belief, the latest perceptions, and what rests on what."""

    sim: TaskWorld
    state: Array
    hand: Array
    beliefs: dict[str, Belief]
    seen: dict[str, Perception]
    first: dict[str, Array]
    resting_on: dict[str, str] = field(default_factory=dict)
    held: str | None = None

    def believed(self, name: str) -> Array:
        """Where the model puts ``name``: its belief's mean pose."""
        return self.beliefs[name].mean_pose()


class TaskRun:
    """One task job on ``pipeline`` (module docstring): :meth:`run` it once."""

    def __init__(self, pipeline: Pipeline, job: _Job, rec: JobRecord) -> None:
        robot = pipeline.robot
        if not (hasattr(robot, "begin_task") and hasattr(robot, "execute_step")):
            raise RuntimeError("this robot interface runs single grasps only (no begin_task/execute_step)")
        self.p = pipeline
        self.job = job
        self.robot = cast(TaskRobot, robot)
        self.steps = task_steps(job.request)
        self.bodies = task_bodies(self.steps)
        self.support = next(s.reference for s in self.steps if s.kind == "place")
        self.status = [
            StepStatus(index=s.index, kind=s.kind, object=s.obj, reference=s.reference) for s in self.steps
        ]
        self.max_attempts = min(job.request.task.max_attempts, pipeline.settings.max_attempts)
        self.updates = 0
        self.rollouts = 0
        self.rec = rec
        self.looks = 0

    # ------------------------------------------------------------------ the job
    def run(self) -> None:
        p = self.p
        first = self.steps[0]
        p.robot.begin_job(first.obj, first.demo_pose)
        self.robot.begin_task(self.bodies, self.support)
        p.check_stop()
        model = self._perceive()
        try:
            k = 0
            ahead: list[StepPlan] = []  # the rest of the last plan, while the looks between steps agree
            while k < len(self.steps):
                p.check_stop()
                if not ahead:
                    ahead = list(self._plan(model, k).steps)
                step = ahead.pop(0)
                refused = self._refused(k, step)
                if refused is not None:
                    self._fail(k, refused)
                    return
                outcome = self._deploy(model, k, step)
                if outcome.success:
                    moved = self._look_again(model, k)
                    if moved > REPLAN_MOVE:
                        ahead = []
                    k += 1
                    continue
                ahead = []
                if self.status[k].attempts >= self.max_attempts:
                    self._fail(
                        k,
                        f"step {k + 1} ({self._name(k)}) failed on the robot in all {self.max_attempts} "
                        "attempt(s)",
                    )
                    return
                k = self._after_failure(model, k, step)
            self._succeed()
        finally:
            model.sim.close()

    # ------------------------------------------------------------------ the parts
    def _perceive(self) -> _Model:
        """Perceive every body of the task; the priors, stored (``task-beliefs-0``), and the model."""
        hand = self.robot_hand()
        seen = {b: self._perceive_body(b) for b in self.bodies}
        seed = self.job.request.task.seed
        beliefs = {
            b: prior_belief(s.pose, s.position_std, s.yaw_std, [seed, i], self.p.replan.particles)
            for i, (b, s) in enumerate(seen.items())
        }
        self.p.store.put_artifact(
            self.job.job_id, "task-beliefs-0", {b: v.to_plain() for b, v in beliefs.items()}
        )
        poses = {b: v.mean_pose() for b, v in beliefs.items()}
        sim = task_world(self.steps, poses)
        model = _Model(
            sim,
            sim.initial_state(hand, poses),
            hand,
            beliefs,
            seen,
            {b: s.pose.copy() for b, s in seen.items()},
        )
        ref = seen[self.steps[0].reference]
        self.rec = self.p._change(
            self.job.job_id,
            state=JobState.PLANNING,
            perceived_pose=[float(v) for v in ref.pose],
            perception_std=[float(ref.position_std), float(ref.yaw_std), float(ref.correlation)],
            replan_mode=self.p.replan.mode,
            hand_start=[float(v) for v in hand],
            steps=self.status,
            step=1,
            timings=self.p._timings(self.rec, planning_at=self.p.clock()),
        )
        return model

    def robot_hand(self) -> Array:
        return np.asarray(self.p.robot.hand_pose(), dtype=float)

    def _plan(self, model: _Model, k: int) -> TaskPlan:
        """Plan steps ``k`` to the end from the model's state (module docstring, step 2)."""
        self._step(k, "planning", state=JobState.SIMULATING)
        rest = self.steps[k:]
        task = self.job.request.task
        learning = GraspLearning.from_task(task, world="perceived")
        std = max(float(model.seen[s.reference].position_std) for s in rest)
        settings = TaskLearning(
            learning,
            uncertainty=PerceptionUncertainty(position=std),
            max_steps=min(task.max_updates, self.p.settings.task_step_max_updates),
            check_margin=True,
            progress=self._progress,
        )

        def source(step: TaskStepPlan, simulated: Mapping[str, Array]) -> Array:
            moved = any(s.kind == "place" and s.obj == step.reference for s in self.steps[k : step.index])
            if moved:
                return np.asarray(simulated[step.reference], dtype=float).copy()
            return np.asarray(model.seen[step.reference].pose, dtype=float).copy()

        plan = plan_task(
            rest,
            {},
            source,
            task_kind=self.job.request.task_kind,
            hand_start=model.hand,
            settings=settings,
            seed=task.seed + 1000 * sum(s.attempts for s in self.status),
            world=model.sim,
            state=model.state,
        )
        for planned in plan.steps:
            i = planned.step.index
            if self.status[i].dmp_only_success is None:
                self._set(i, dmp_only_success=bool(planned.alone["success"]))
        if k == 0 and self.rec.summary.dmp_only_success is None:
            self.rec = self.p._change(
                self.job.job_id,
                dmp_only_success=bool(plan.dmp_alone_success),
                timings=self.p._timings(self.rec, plan_ready_at=self.p.clock()),
            )
        return plan

    def _progress(self, step: TaskStepPlan, report: UpdateReport) -> None:
        """A learning update of ``step``: counted, published (an ``update`` event naming the step)."""
        k = step.index
        if report.update > 0:
            self.updates += 1
            self._set(k, updates=self.status[k].updates + 1)
        self.rollouts += len(report.rollout_costs) + 1
        with self.p._lock:
            self.p._stats["updates_total"] += 1 if report.update > 0 else 0
            self.p._stats["rollouts_total"] += len(report.rollout_costs) + 1
        self.status[k] = self.status[k].model_copy(update={"status": "learning"})
        self.rec = self.p._change(
            self.job.job_id,
            state=JobState.SIMULATING if report.update == 0 else JobState.LEARNING,
            kind="update",
            event=LearningUpdate.of(report, attempt=self.status[k].attempts, world="belief", step=k + 1),
            updates=self.updates,
            rollouts=self.rollouts,
            best_cost=float(report.best_cost),
            final_cost=float(report.mean_cost),
            steps=self.status,
            step=k + 1,
        )
        self.p.check_stop()

    def _refused(self, k: int, step: StepPlan) -> str | None:
        """Why the plan of step ``k`` may not be deployed (it fails in simulation, or the safety envelope
        refuses it), or None."""
        if not step.safety.ok:
            return f"the safety envelope rejected step {k + 1} ({self._name(k)}): {step.safety.reason}"
        if not step.succeeded:
            return (
                f"no successful {self._name(k)} in simulation within {step.updates} updates "
                f"(step {k + 1} of {len(self.steps)})"
            )
        return None

    def _deploy(self, model: _Model, k: int, step: StepPlan) -> StepDeployment:
        """Deploy step ``k``'s plan on the robot (``deploying``); the model simulates it too."""
        s = self.steps[k]
        self._step(k, "deploying", state=JobState.DEPLOYING, attempts=self.status[k].attempts + 1)
        run = step.run
        command = StepCommand(
            s.kind,
            s.obj,
            run.support,
            step.trajectory,
            float(step.policy_dmp.dt),
            run.timing,
            float(run.dwell),
        )
        outcome = self.robot.execute_step(command)
        with self.p._lock:
            self.p._stats["deployments_total"] += 1
        batch = model.sim.run(run, step.trajectory[None], step.policy_dmp.dt, model.state, keep_states=True)
        assert batch.final_states is not None
        model.state = batch.final_states[0].copy()
        model.hand = np.asarray(outcome.hand, dtype=float).copy()
        measured = {k2: round(float(v), 5) for k2, v in outcome.metrics.items()}
        self._set(k, success=outcome.success, measured=measured)
        log.info(
            "job %s: step %d (%s) on the robot: %s",
            self.job.job_id,
            k + 1,
            self._name(k),
            "succeeded" if outcome.success else "FAILED",
        )
        if outcome.success:
            self._step(k, "succeeded")
        return outcome

    def _look(self, model: _Model, skip: str | None) -> None:
        """Perceive every body again but ``skip`` (in the hand)."""
        self.looks += 1
        for b in self.bodies:
            if b != skip:
                model.seen[b] = self._perceive_body(b)

    def _perceive_body(self, name: str) -> Perception:
        """The robot's perception of ``name``; a cube's pose is put upright (:func:`upright`)."""
        seen = self.p.robot.perceive(name)
        pose = upright(name, seen.pose)
        return Perception(pose, seen.position_std, seen.yaw_std, seen.correlation)

    def _look_again(self, model: _Model, k: int) -> float:
        """After step ``k`` succeeded (module docstring, step 4); how far the look moved any body of the
        model (m)."""
        before = {b: model.believed(b) for b in self.bodies}
        s = self.steps[k]
        model.held = s.obj if s.kind == "grasp" else None
        if s.kind == "grasp":
            model.resting_on.pop(s.obj, None)
        else:
            model.resting_on[s.obj] = s.reference
        self._look(model, model.held)
        self._renew(model)
        moves = [
            float(np.linalg.norm(model.believed(b)[:2] - before[b][:2]))
            for b in self.bodies
            if b != model.held
        ]
        return max(moves, default=0.0)

    def _renew(self, model: _Model, *, fresh: tuple[str, ...] = ()) -> None:
        """Every body's belief after a new look (module docstring, step 4; ``fresh``: believed anew from
        the look), and the model's bodies moved to them."""
        seed = [self.job.request.task.seed, 7, self.looks]
        for i, b in enumerate(self.bodies):
            if b == model.held or b in model.resting_on:
                continue
            look = model.seen[b]
            if b in fresh:
                model.beliefs[b] = prior_belief(
                    look.pose, look.position_std, look.yaw_std, [*seed, i], self.p.replan.particles
                )
                continue
            renewal = renew_belief(
                "belief",
                model.beliefs[b],
                perception=look.pose,
                position_std=look.position_std,
                yaw_std=look.yaw_std,
                correlation=look.correlation,
                previous=model.first[b],
                record=None,
                explain=None,
                seed=[*seed, i],
                settings=self.p.replan,
            )
            model.beliefs[b] = renewal.belief
        for obj, support in _stacked(model.resting_on):
            model.beliefs[obj] = _on_support(model, obj, support, [*seed, 99])
        for b in self.bodies:
            if b != model.held:
                model.state = model.sim.moved(model.state[None], b, model.believed(b)[None])[0]

    def _after_failure(self, model: _Model, k: int, step: StepPlan) -> int:
        """Step ``k`` failed on the robot (module docstring, step 5): the evidence of its attempt, the
        beliefs renewed, and the step the task is planned again from."""
        s = self.steps[k]
        self._step(k, "replanning")
        model.held = None
        self._look(model, None)
        evidence: dict[str, Any]
        if s.kind == "place" and self.p.replan.mode == "reperceive":  # the baseline: a new look only
            evidence = {"kind": "place", "object": s.obj, "support": s.reference, "mode": "reperceive"}
            model.resting_on.pop(s.obj, None)
            restart = self._grasp_of(k)
            fresh: tuple[str, ...] = (s.obj, s.reference)
        elif s.kind == "place":
            evidence = self._placement_evidence(model, s)
            restart = self._grasp_of(k)
            fresh = () if evidence["rests_on_support"] else (s.obj,)
        else:
            evidence = {"kind": "grasp", "object": s.obj, "perception": _plain(model.seen[s.obj].pose)}
            model.resting_on.pop(s.obj, None)
            restart, fresh = k, (s.obj,)
        self._renew(model, fresh=fresh)
        self._set(k, evidence=evidence)
        self.p.store.put_artifact(
            self.job.job_id,
            f"task-beliefs-{self.looks}",
            {b: v.to_plain() for b, v in model.beliefs.items()},
        )
        log.info(
            "job %s: step %d failed; re-planning from step %d (%s)",
            self.job.job_id,
            k + 1,
            restart + 1,
            evidence,
        )
        return restart

    def _grasp_of(self, k: int) -> int:
        """The grasp step that picked up what place step ``k`` carries."""
        obj = self.steps[k].obj
        return max(i for i in range(k) if self.steps[i].kind == "grasp" and self.steps[i].obj == obj)

    def _placement_evidence(self, model: _Model, s: TaskStepPlan) -> dict[str, Any]:
        """What a failed place says about its support (module docstring, step 5): the support's belief
        weighed by the perceived offset of the object that rests on it, if it does."""
        obj, support = s.obj, s.reference
        seen_obj, seen_sup = model.seen[obj].pose, model.seen[support].pose
        offset = np.asarray(seen_obj[:2] - seen_sup[:2], dtype=float)
        rest = float(seen_sup[2] + body_spec(support).half_height + body_spec(obj).half_height)
        spec = body_spec(support)
        rests = bool(
            abs(float(seen_obj[2]) - rest) <= 2 * REST_TOLERANCE and np.all(np.abs(offset) <= spec.size[:2])
        )
        before = model.beliefs[support]
        out: dict[str, Any] = {
            "kind": "place",
            "object": obj,
            "support": support,
            "seen_offset": _plain(offset),
            "rests_on_support": rests,
            "before": belief_view(before),
        }
        if not rests:
            model.resting_on.pop(obj, None)
            return out
        landed = model.sim.body_poses(model.state)[obj][:2]  # the model's prediction of where it landed
        particles = before.particles[:, :2]
        predicted = landed[None, :] - particles
        ll = -0.5 * np.sum(((offset[None, :] - predicted) / EVIDENCE_STD) ** 2, axis=1)
        rng = np.random.default_rng([self.job.request.task.seed, 11, self.looks])
        after, _ = before.reweighted(ll).maybe_resampled(rng, self.p.replan.belief)
        model.beliefs[support] = after
        model.resting_on.pop(support, None)  # its belief now rests on this evidence, not on what it sits on
        model.resting_on[obj] = support
        out.update(predicted_landing=_plain(landed), after=belief_view(after))
        return out

    # ------------------------------------------------------------------ status
    def _name(self, k: int) -> str:
        s = self.steps[k]
        return f"grasp {s.obj}" if s.kind == "grasp" else f"place {s.obj} on {s.reference}"

    def _set(self, k: int, **fields: Any) -> None:
        self.status[k] = self.status[k].model_copy(update=fields)

    def _step(
        self, k: int, status: str, *, state: JobState | None = None, error: str | None = None, **fields: Any
    ) -> None:
        """Step ``k``'s status changes: stored, a ``step`` event, and the job announced."""
        self._set(k, status=status, **fields)
        now = self.status[k]
        event = StepEvent(
            step=k + 1,
            steps=len(self.steps),
            kind=now.kind,
            object=now.object,
            status=status,
            attempts=now.attempts,
            updates=now.updates,
            success=now.success,
            error=error,
        )
        self.rec = self.p._change(
            self.job.job_id, state=state, kind="step", event=event, steps=self.status, step=k + 1
        )

    def _fail(self, k: int, error: str) -> None:
        self._step(k, "failed", error=error)
        self.p._finish(
            self.job,
            JobState.FAILED,
            [],
            self.p._timings(self.rec),
            error=error,
            updates=self.updates,
            steps=self.status,
        )

    def _succeed(self) -> None:
        self.p._finish(
            self.job,
            JobState.SUCCEEDED,
            [],
            self.p._timings(self.rec, deployed_at=self.p.clock()),
            success=True,
            updates=self.updates,
            steps=self.status,
            step=len(self.steps),
        )


# ---------------------------------------------------------------------------------------------- helpers
def upright(name: str, pose: Array) -> Array:
    """``pose`` of body ``name`` as the avatar decodes and simulates against it: a cube rests on any of its
    faces and looks the same on each, so a cube lying on a side (fallen from a failed place) is the same
    cube upright, turned to the yaw of one of its horizontal axes; any other body as it is."""
    spec = body_spec(name)
    if spec.kind != "cube":
        return np.asarray(pose, dtype=float).copy()
    p = np.asarray(pose, dtype=float)
    r = frames.euler_to_matrix(p[3:6])
    up = int(np.argmax(np.abs(r[2])))  # the body axis nearest the vertical
    side = next(i for i in range(3) if i != up)
    out = p.copy()
    out[3:5] = 0.0
    out[5] = float(np.arctan2(r[1, side], r[0, side]))
    return out


def _stacked(resting_on: dict[str, str]) -> list[tuple[str, str]]:
    """``(object, support)`` pairs ordered so that a support's own belief is renewed before what rests on
    it (the tower's cube3 on cube2 after cube2 on cube1)."""
    done: list[tuple[str, str]] = []
    pending = dict(resting_on)
    while pending:
        ready = [(o, s) for o, s in pending.items() if s not in pending]
        if not ready:  # a cycle cannot rest on itself: keep the order as it is
            ready = list(pending.items())
        for o, s in ready:
            done.append((o, s))
            pending.pop(o)
    return done


def _on_support(model: _Model, obj: str, support: str, seed: list[int]) -> Belief:
    """The belief of ``obj`` resting on ``support``: the support's believed pose plus the perceived offset
    between the two (x, y, yaw), the object's perceived height; the support's spread."""
    seen_obj, seen_sup = model.seen[obj], model.seen[support]
    pose = np.asarray(seen_obj.pose, dtype=float).copy()
    sup = model.believed(support)
    pose[:2] = sup[:2] + (seen_obj.pose[:2] - seen_sup.pose[:2])
    spread = model.beliefs[support].std
    rng = np.random.default_rng(seed)
    return Belief.from_perception(
        pose,
        float(max(spread[0], spread[1])),
        float(spread[2]),
        rng,
        BeliefSettings(particles=model.beliefs[support].size),
    )


def _plain(a: Any) -> list[float]:
    return [round(float(v), 5) for v in np.asarray(a, dtype=float).ravel()]
