"""The pipeline of one job (docs/architecture.md#one-job-end-to-end): perceive, believe, check, learn, guard,
deploy, re-plan.

:meth:`Pipeline._run` reads as these steps, one method each:

1. **Perceive** (:meth:`~Pipeline._perceive`): the robot interface reports where it sees the object and
   how sure it is (a :class:`~avatar_station.robot.Perception`); the avatar's knowledge of the object is
   the prior :class:`~avatar_station.belief.Belief` made from it (``belief-0``), stored (``planning``)
   before anything uses it, so a restarted avatar plans against the same belief. The avatar never asks
   where the object truly is: only the robot knows (docs/architecture.md#what-knows-the-truth).
2. **Decode and check** (:meth:`~Pipeline._plan`): the DMP is rolled out from the hand's pose with its
   goal moved to the belief's mean and simulated on the farm against draws from the belief
   (``simulating``: update 0 of the learning loop; robust success: a grasp in ``check_success`` of the
   draws). Its verdict is the job's ``dmp_only_success``.
   The first check answers at once (:meth:`~Pipeline._first_check`, a ``first_check`` event, timed
   ``first_check_at``): the decoded DMP's one roll-out on the farm with the object at the perceived pose
   (the prior's mean) and the safety envelope's verdict on it, before the learning loop starts.
3. **Learn** if that fails (``learning``, still :meth:`~Pipeline._plan`): the learning loop on the farm
   in the ``belief`` world; every update is checkpointed and published. The plan is recorded as the job's
   next attempt with the belief it planned against (:meth:`~Pipeline._record_plan`).
   A grasp out of the arm's reach is not learned: the job fails at once as ``out of reach``, with the
   IK residual (:mod:`avatar_station.reach`).
4. **Guard** (:meth:`~Pipeline._guard`): the trajectory to deploy must pass the safety envelope.
A task of several steps (``place``, ``tower``) takes its own path beside this one (:meth:`Pipeline._run_task`,
:mod:`avatar_station.task_deploy`): perceive every body, plan the task, deploy step by step, look again
between steps, re-plan a failed step from the evidence of its attempt.

5. **Deploy** (``deploying``, :meth:`~Pipeline._deploy`) on the robot, which returns the outcome and the
   sensor record of the execution. A failed deployment is not the end (:meth:`~Pipeline._replan`): the
   robot looks again and the belief is renewed as ``pipeline.replan_mode`` says (``belief``: the record
   explained on the farm against every hypothesis and fused with the new look; ``reperceive``: the new
   look alone; ``robot``: the new look, and the next plan learned with its roll-outs executed on the
   robot; :mod:`avatar_station.replan`), stored as the next attempt's (``belief-<n>``) and told in the
   attempt's ``belief_update`` and a ``belief_update`` event; then the next attempt plans from it, until
   the job's attempts run out (:meth:`~Pipeline._finish`).

Every change is written to the job store and then announced through ``notify`` (the daemon publishes it
on the downlink). A job left unfinished by a crash resumes from its last completed update: the loop's
state is checkpointed after every update and restored bit for bit, and every belief is stored before it
is used.
"""

from __future__ import annotations

import logging
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from avatar_station.belief import Belief
from avatar_station.config import FarmSettings, PipelineSettings, WorldSettings
from avatar_station.evidence import SensorRecord
from avatar_station.farm import Evaluator, open_evaluator
from avatar_station.grasp_task import GraspPlan, GraspSetup, decode, learn_grasp
from avatar_station.learning import LearningLoop, UpdateReport
from avatar_station.reach import check_job
from avatar_station.replan import (
    PRIOR,
    ROBOT_WORLD,
    ReplanSettings,
    RobotEvaluator,
    attempt_learning,
    attempt_setup,
    belief_view,
    explainer,
    prior_belief,
    renew_belief,
)
from avatar_station.robot import RobotInterface
from avatar_station.robot_client import RobotError
from avatar_station.safety import SafetyReport, check_deployment
from avatar_station.store import JobRecord, JobStore
from avatar_station.task_deploy import TaskRun
from common import codec
from common.dmp import Dmp
from common.messages import JobRequest
from common.records import (
    Attempt,
    BeliefUpdate,
    BeliefView,
    DeploymentFailed,
    DeploymentOutcome,
    FarmView,
    FirstCheck,
    LearningUpdate,
    Record,
    Resumed,
    SafetyCheck,
    Timings,
)
from common.sim import LIFT_SUCCESS, GraspTiming
from common.vocabulary import JobState

log = logging.getLogger(__name__)


class _Stop(Exception):
    """Raised inside the learning callback to leave a job: cancelled, or the daemon is stopping."""

    def __init__(self, reason: str, requeue: bool) -> None:
        super().__init__(reason)
        self.reason = reason
        self.requeue = requeue


@dataclass(frozen=True, eq=False)
class _Job:
    """A job being run: its id, its request as it arrived, the DMP it carries and its grasp timing."""

    job_id: str
    request: JobRequest
    received: Dmp
    timing: GraspTiming

    @property
    def target(self) -> str:
        """The object to grasp (its kind)."""
        return self.request.object_kind


def _dmp_json(d: Dmp) -> dict[str, Any]:
    """A DMP as JSON-ready data (``Dmp.from_arrays`` reads it back)."""
    return {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in d.to_arrays().items()}


def _floats(a: Any) -> list[float]:
    return [float(v) for v in np.asarray(a, dtype=float).ravel()]


class Pipeline:
    """Runs jobs one at a time on a farm it owns. :meth:`start` opens the farm, :meth:`close` closes it."""

    def __init__(
        self,
        *,
        store: JobStore,
        robot: RobotInterface,
        farm: FarmSettings,
        world: WorldSettings,
        settings: PipelineSettings,
        notify: Callable[[JobRecord], None],
        clock: Callable[[], float] = time.time,
        evaluator: Evaluator | None = None,
    ) -> None:
        self.store = store
        self.robot = robot
        self.farm_settings = farm
        self.world = world
        self.settings = settings
        self.notify = notify
        self.clock = clock
        self.evaluator = evaluator
        self.running: str | None = None
        self._stop: _Stop | None = None
        self._lock = threading.Lock()
        self._stats = {
            "jobs_run_total": 0,
            "updates_total": 0,
            "rollouts_total": 0,
            "deployments_total": 0,
            "robot_rollouts_total": 0,
        }
        self.replan = ReplanSettings(
            mode=settings.replan_mode,
            particles=settings.belief_particles,
            check_draws=settings.check_draws,
            check_success=settings.check_success,
            learn_goal=settings.replan_learn_goal,
            max_updates=settings.replan_max_updates,
            robot_max_updates=settings.robot_max_updates,
        )

    def start(self) -> Pipeline:
        if self.evaluator is None:  # the farm simulates the world's scene
            self.evaluator = open_evaluator(self.farm_settings.model_copy(update={"scene": self.world.scene}))
        return self

    def close(self) -> None:
        if self.evaluator is not None:
            self.evaluator.close()

    @property
    def _farm(self) -> Evaluator:
        if self.evaluator is None:
            raise RuntimeError("the pipeline's farm is not open: call start() first")
        return self.evaluator

    def farm_health(self) -> FarmView:
        if self.evaluator is None:
            return FarmView()
        try:
            return FarmView.model_validate(self.evaluator.health().to_plain())
        except Exception as exc:  # health must never break the API
            return FarmView(ok=False, error=str(exc))

    def stats(self) -> dict[str, float]:
        with self._lock:
            return {k: float(v) for k, v in self._stats.items()}

    def cancel_running(self, reason: str, *, requeue: bool = False) -> None:
        """Stop the running job at its next update: ``cancelled``, or (``requeue``) left to resume."""
        with self._lock:
            if self.running is not None:
                self._stop = _Stop(reason, requeue)

    def check_stop(self) -> None:
        """Raise the running job's pending stop (a cancel, or the daemon stopping), if there is one: for
        waits outside the learning loop (a command waiting for an unreachable robot)."""
        with self._lock:
            stop = self._stop
        if stop is not None:
            raise stop

    # ------------------------------------------------------------------ one job
    def run(self, job_id: str) -> None:
        rec = self.store.get(job_id)
        if rec is None or rec.state.final:
            return
        with self._lock:
            self.running, self._stop = job_id, None
            self._stats["jobs_run_total"] += 1
        try:
            self._run(rec)
        except _Stop as stop:
            if not stop.requeue:
                self._change(job_id, state=JobState.CANCELLED, error=stop.reason)
            else:
                log.info("job %s interrupted (%s); it resumes at the next start", job_id, stop.reason)
        except RobotError as exc:  # the robot refused a request, or its reply was refused: this job only
            log.error("job %s failed: %s", job_id, exc)
            self._change(job_id, state=JobState.FAILED, error=f"robot: {exc}", reason=exc.reason)
        except Exception as exc:
            log.error("job %s failed with an internal error:\n%s", job_id, traceback.format_exc())
            self._change(job_id, state=JobState.FAILED, error=f"internal error: {type(exc).__name__}: {exc}")
        finally:
            self.robot.end_job()  # the simulated world goes back to rest: no job changes the next one's
            with self._lock:
                self.running, self._stop = None, None

    def _change(
        self,
        job_id: str,
        *,
        state: JobState | None = None,
        kind: str = "state",
        event: Record | None = None,
        **summary: Any,
    ) -> JobRecord:
        rec = self.store.update(job_id, state=state, kind=kind, event=event, **summary)
        self.notify(rec)
        return rec

    def _timings(self, rec: JobRecord, **marks: float) -> Timings:
        return rec.summary.timings.model_copy(update=marks)

    def _run(self, rec: JobRecord) -> None:
        """Run one job to its end: a task of several steps on its own path (:meth:`_run_task`), a single
        grasp here (module docstring). Every step stores what it did before the next one starts, so a
        job interrupted anywhere resumes from the store."""
        job = self._load(rec.job_id)
        if job.request.then:
            self._run_task(rec, job)
            return
        rec = self._perceive(rec, job)
        rec = self._first_check(rec, job)
        setup = self._grasp_setup(rec, job)
        attempts = list(rec.summary.attempts)
        max_attempts = min(job.request.task.max_attempts, self.settings.max_attempts)
        belief = self._belief(job, rec, len(attempts))
        reach = check_job(self.world.scene, job.received, attempt_setup(setup, belief))
        if not reach.ok:  # an unreachable grasp is not learned
            self._finish(
                job,
                JobState.FAILED,
                attempts,
                self._timings(rec),
                error=reach.reason,
                reason="out of reach",
                ik_grasp_error=reach.residual,
            )
            return
        while len(attempts) < max_attempts:
            belief = self._belief(job, rec, len(attempts))
            plan, executions = self._plan(job, setup, attempts, belief)
            attempt, timings = self._record_plan(job, plan, len(attempts), belief, executions)
            attempt, safety = self._guard(job, plan, attempt)
            if not plan.succeeded:
                n = plan.updates
                refused = "" if safety.ok else f"; the safety envelope would refuse its plan: {safety.reason}"
                error = (
                    f"no successful grasp in simulation within {n} updates in the {attempt.world} "
                    f"world{refused}"
                )
                self._finish(job, JobState.FAILED, [*attempts, attempt], timings, error=error)
                return
            if not safety.ok:
                error = f"the safety envelope rejected the trajectory: {safety.reason}"
                self._finish(job, JobState.FAILED, [*attempts, attempt], timings, error=error)
                return
            attempt, rec, record = self._deploy(job, plan, attempts, attempt, timings)
            timings = self._timings(rec, deployed_at=self.clock())
            self.store.clear_checkpoint(job.job_id)
            deployed = attempt.deployment
            assert deployed is not None, "a deployed attempt records its outcome"
            if deployed.success:
                attempts.append(attempt)
                lifted = deployed.lift >= LIFT_SUCCESS
                self._finish(
                    job,
                    JobState.SUCCEEDED,
                    attempts,
                    timings,
                    success=True,
                    lifted=lifted,
                    fingers=deployed.fingers,
                    lift=deployed.lift,
                )
                return
            attempt, rec = self._replan(job, rec, attempts, attempt, timings, belief, plan, record)
            attempts.append(attempt)
        error = f"the grasp failed on the robot in all {max_attempts} attempt(s)"
        self._finish(job, JobState.FAILED, attempts, self._timings(rec), error=error)

    def _run_task(self, rec: JobRecord, job: _Job) -> None:
        """A task of several steps, step by step on the robot (:mod:`avatar_station.task_deploy`)."""
        TaskRun(self, job, rec).run()

    # ------------------------------------------------------------------ the steps of a job
    def _load(self, job_id: str) -> _Job:
        """The job's request as it arrived (accepted at intake, so it decodes)."""
        data = self.store.request(job_id)
        assert data is not None, "an accepted job always has its request"
        request = codec.decode(data, expect=JobRequest, max_size=max(len(data), 1))
        return _Job(job_id, request, request.dmp.to_dmp(), request.grasp.to_sim())

    def _perceive(self, rec: JobRecord, job: _Job) -> JobRecord:
        """Perceive: where the object and the hand are now, as the robot reports them, and the prior
        belief made from that perception (stored, ``planning``, before anything uses it)."""
        # The (simulated) world's part of the job happens again on a resumed job: it is deterministic,
        # and a restarted avatar's world must be the one the job was planned against.
        request = job.request
        self.robot.begin_job(job.target, request.object_pose)
        if rec.summary.perceived_pose is not None:
            return rec
        seen = self.robot.perceive(job.target)
        hand = self.robot.hand_pose()
        belief = prior_belief(
            seen.pose, seen.position_std, seen.yaw_std, [request.task.seed, 0], self.replan.particles
        )
        self.store.put_artifact(job.job_id, "belief-0", belief.to_plain())
        setup = attempt_setup(self._setup(job, seen.pose, hand), belief)
        now = self.clock()
        return self._change(
            rec.job_id,
            state=JobState.PLANNING,
            perceived_pose=_floats(seen.pose),
            perception_std=[float(seen.position_std), float(seen.yaw_std), float(seen.correlation)],
            replan_mode=self.replan.mode,
            belief=BeliefView.model_validate(belief_view(belief)),
            hand_start=_floats(hand),
            decoded_goal=_floats(decode(job.received, setup).goal),
            timings=self._timings(rec, planning_at=now),
        )

    def _first_check(self, rec: JobRecord, job: _Job) -> JobRecord:
        """The first check, announced at once (``first_check``): the DMP decoded from the stored
        perception, one roll-out on the farm at the perceived pose and the envelope.
        Skipped on a resumed job that has it already."""
        s = rec.summary
        if s.first_check is not None or s.perceived_pose is None or s.hand_start is None:
            return rec
        perceived = np.asarray(s.perceived_pose)
        decoded = decode(job.received, self._grasp_setup(rec, job))
        _, reach = decoded.rollout()
        result = self._farm.evaluate(job.target, reach[None], decoded.dt, job.timing, perceived[None])
        safety = check_deployment(reach, decoded.dt, job.timing)
        check = FirstCheck(
            success=bool(result.success[0]),
            fingers=int(result.fingers[0]),
            deployable=safety.ok,
            reason=safety.reason or None,
        )
        return self._change(
            rec.job_id,
            kind="first_check",
            event=check,
            first_check=check,
            timings=self._timings(rec, first_check_at=self.clock()),
        )

    def _setup(self, job: _Job, perceived: Any, hand: Any) -> GraspSetup:
        return GraspSetup(
            target=job.target,
            hand_start=np.asarray(hand, dtype=float),
            demo_object_pose=np.asarray(job.request.object_pose),
            perceived_pose=np.asarray(perceived, dtype=float),
            timing=job.timing,
        )

    def _grasp_setup(self, rec: JobRecord, job: _Job) -> GraspSetup:
        """What decoding the DMP needs, from the stored perception: the hand's start, the object's pose at
        demonstration time and as first perceived, and the timing (each attempt's belief adds the rest)."""
        s = rec.summary
        return self._setup(job, s.perceived_pose, s.hand_start)

    def _belief(self, job: _Job, rec: JobRecord, attempt: int) -> Belief:
        """The belief attempt ``attempt`` plans against: stored when it was made (``belief-<attempt>``).
        A job interrupted between a failed deployment and its renewed belief plans from the last stored
        one."""
        for k in range(attempt, -1, -1):
            data = self.store.artifact(job.job_id, f"belief-{k}")
            if data is not None:
                return Belief.from_plain(data)
        s = rec.summary  # a job stored before beliefs were: the prior from its perception
        assert s.perceived_pose is not None, "a job is perceived before it plans"
        std = s.perception_std or [self.world.uncertainty, 0.0, 0.0]
        return prior_belief(
            s.perceived_pose, std[0], std[1], [job.request.task.seed, 0], self.replan.particles
        )

    def _plan(
        self, job: _Job, setup: GraspSetup, attempts: list[Attempt], belief: Belief
    ) -> tuple[GraspPlan, int]:
        """Decode, check and learn (``simulating``, then ``learning``): the next attempt's plan, and how
        many roll-outs learning executed on the robot (``robot`` mode's re-plans; 0 otherwise).

        Every attempt decodes the received DMP for the belief's mean and learns against the belief
        (``avatar_station.replan``); a re-plan in ``robot`` mode learns with its roll-outs executed on the
        robot. A checkpoint of this attempt (a restarted avatar) is resumed.
        """
        job_id, attempt = job.job_id, len(attempts)
        learning = attempt_learning(job.request.task, attempt, self.replan)
        evaluator: Evaluator = self._farm
        on_robot = attempt > 0 and self.replan.mode == "robot"
        robot = RobotEvaluator(self._execute_rollout(job)) if on_robot else None
        if robot is not None:
            evaluator = robot
        world = ROBOT_WORLD if on_robot else learning.world
        checkpoint = self.store.load_checkpoint(job_id)
        state = checkpoint["loop"] if checkpoint and checkpoint.get("attempt") == attempt else None
        if state is not None:
            log.info("job %s: resuming attempt %d after update %s", job_id, attempt, state.get("update"))
            self._change(job_id, kind="resumed", event=Resumed(attempt=attempt, update=state.get("update")))
        before = {
            "updates": sum(a.updates for a in attempts),
            "rollouts": sum(a.rollouts for a in attempts),
            "costs": [c for a in attempts for c in a.costs],
            "best_cost": min((a.best_cost for a in attempts if a.best_cost is not None), default=None),
        }
        progress = self._progress(job_id, attempt, world, before)
        plan = learn_grasp(
            job.received,
            attempt_setup(setup, belief),
            evaluator,
            learning,
            seed=job.request.task.seed + 1000 * attempt,
            progress=progress,
            state=state,
        )
        return plan, 0 if robot is None else robot.executions

    def _execute_rollout(self, job: _Job) -> Callable[[Any, float, GraspTiming, str], Any]:
        """One learning roll-out executed on the robot (``robot`` mode), counted as a deployment."""

        def execute(reach: Any, dt: float, timing: GraspTiming, target: str) -> Any:
            outcome = self.robot.execute(reach, dt, timing, target)
            with self._lock:
                self._stats["deployments_total"] += 1
                self._stats["robot_rollouts_total"] += 1
            return outcome

        return execute

    def _record_plan(
        self, job: _Job, plan: GraspPlan, attempt: int, belief: Belief, executions: int
    ) -> tuple[Attempt, Timings]:
        """Record the attempt's plan: its summary (with the belief it planned against), and its policy
        (the ``policy-<attempt>`` artifact the renderer starts from)."""
        mode = PRIOR if attempt == 0 else self.replan.mode
        on_robot = attempt > 0 and self.replan.mode == "robot"
        record = Attempt(
            attempt=attempt,
            world=ROBOT_WORLD if on_robot else plan.world,
            mode=mode,
            belief=BeliefView.model_validate(belief_view(belief)),
            robot_executions=executions,
            updates=plan.updates,
            succeeded_in_simulation=plan.succeeded,
            best_cost=float(plan.result.history[-1].best_cost) if plan.result.history else None,
            goal=_floats(plan.policy_dmp.goal),
            rollouts=sum(len(h.rollout_costs) + 1 for h in plan.result.history),
            costs=[float(h.mean_cost) for h in plan.result.history],
        )
        self.store.put_artifact(job.job_id, f"policy-{attempt}", _dmp_json(plan.policy_dmp))
        rec = self.store.get(job.job_id)  # the learning updates have changed it
        assert rec is not None, "a running job stays in the store"
        if attempt == 0 and plan.result.history:  # the farm's verdict on the DMP alone (update 0)
            rec = self._change(job.job_id, dmp_only_success=bool(plan.result.history[0].success))
        return record, self._timings(rec, plan_ready_at=self.clock())

    def _guard(self, job: _Job, plan: GraspPlan, attempt: Attempt) -> tuple[Attempt, SafetyReport]:
        """Guard: the safety envelope's verdict on what the deployment would command, recorded."""
        report = check_deployment(plan.trajectory, plan.dmp.dt, job.timing)
        return attempt.model_copy(update={"safety": SafetyCheck.model_validate(report.as_dict())}), report

    def _deploy(
        self, job: _Job, plan: GraspPlan, attempts: list[Attempt], attempt: Attempt, timings: Timings
    ) -> tuple[Attempt, JobRecord, SensorRecord | None]:
        """Deploy (``deploying``) the planned trajectory on the robot; the attempt with its outcome, and
        the sensor record of the execution (stored as ``record-<attempt>``)."""
        rec = self._change(
            job.job_id, state=JobState.DEPLOYING, attempts=[*attempts, attempt], timings=timings
        )
        outcome = self.robot.execute(plan.trajectory, plan.dmp.dt, job.timing, job.target)
        with self._lock:
            self._stats["deployments_total"] += 1
        if outcome.record is not None:
            self.store.put_artifact(job.job_id, f"record-{attempt.attempt}", outcome.record.to_plain())
        deployed = DeploymentOutcome(
            success=outcome.success,
            fingers=outcome.fingers,
            lift=outcome.lift,
            max_table_force=outcome.max_table_force,
        )
        return attempt.model_copy(update={"deployment": deployed}), rec, outcome.record

    def _replan(
        self,
        job: _Job,
        rec: JobRecord,
        attempts: list[Attempt],
        attempt: Attempt,
        timings: Timings,
        belief: Belief,
        plan: GraspPlan,
        record: SensorRecord | None,
    ) -> tuple[Attempt, JobRecord]:
        """After a deployment that did not grasp: look again, renew the belief as the re-plan mode says
        (``avatar_station.replan.renew_belief``; in ``belief`` mode the sensor record is explained on the
        farm), store it as the next attempt's (``belief-<attempt + 1>``) and record the story."""
        deployed = attempt.deployment
        assert deployed is not None, "only a deployed attempt is re-planned"
        k = attempt.attempt
        log.info(
            "job %s: deployment %d failed on the robot (%d fingers); re-planning (%s)",
            job.job_id,
            k + 1,
            deployed.fingers,
            self.replan.mode,
        )
        self._change(
            job.job_id,
            kind="deployment_failed",
            attempts=[*attempts, attempt],
            timings=timings,
            fingers=deployed.fingers,
            lift=deployed.lift,
            event=DeploymentFailed(attempt=k, fingers=deployed.fingers, lift=deployed.lift),
        )
        seen = self.robot.perceive(job.target)
        previous = rec.summary.perceived_pose
        for earlier in reversed(attempts):
            if earlier.belief_update is not None and earlier.belief_update.perception is not None:
                previous = earlier.belief_update.perception
                break
        renewal = renew_belief(
            self.replan.mode,
            belief,
            perception=seen.pose,
            position_std=seen.position_std,
            yaw_std=seen.yaw_std,
            correlation=seen.correlation,
            previous=np.asarray(previous, dtype=float),
            record=record,
            explain=explainer(self._farm, job.target, plan.trajectory, plan.dmp.dt, job.timing),
            seed=[job.request.task.seed, k + 1, 1],
            settings=self.replan,
        )
        self.store.put_artifact(job.job_id, f"belief-{k + 1}", renewal.belief.to_plain())
        update = BeliefUpdate.model_validate({"attempt": k, **renewal.story})
        attempt = attempt.model_copy(update={"belief_update": update})
        rec = self._change(
            job.job_id,
            kind="belief_update",
            attempts=[*attempts, attempt],
            belief=BeliefView.model_validate(belief_view(renewal.belief)),
            event=update,
        )
        return attempt, rec

    def _progress(
        self, job_id: str, attempt: int, world: str, before: dict[str, Any]
    ) -> Callable[[UpdateReport, LearningLoop], None]:
        """The learning callback: checkpoint the loop and publish the update, in one store transaction.

        Totals are derived from the loop's own history (restored with it) plus the finished attempts'
        ``before``, so a job resumed after a crash counts exactly as one that never stopped.
        """

        def progress(report: UpdateReport, loop: LearningLoop) -> None:
            history = loop.history
            with self._lock:
                self._stats["updates_total"] += 1 if report.update > 0 else 0
                self._stats["rollouts_total"] += len(report.rollout_costs) + 1
            costs = [*before["costs"], *(float(h.mean_cost) for h in history)]
            best = min(float(h.best_cost) for h in history)
            if before["best_cost"] is not None:
                best = min(best, before["best_cost"])
            self._change(
                job_id,
                state=JobState.SIMULATING if report.update == 0 else JobState.LEARNING,
                kind="update",
                checkpoint={"attempt": attempt, "world": world, "loop": loop.state()},
                event=LearningUpdate.of(report, attempt=attempt, world=world),
                updates=before["updates"] + report.update,
                rollouts=before["rollouts"] + sum(len(h.rollout_costs) + 1 for h in history),
                best_cost=best,
                final_cost=float(report.mean_cost),
                fingers=None if report.fingers is None else int(report.fingers),
                costs=costs,
                attempt=attempt,
            )
            with self._lock:
                stop = self._stop
            if stop is not None:
                raise stop

        return progress

    def _finish(
        self,
        job: _Job,
        state: JobState,
        attempts: list[Attempt],
        timings: Timings,
        **summary: Any,
    ) -> None:
        """The job's end: its final state, attempts and outcome, and no checkpoint left to resume."""
        self.store.clear_checkpoint(job.job_id)
        self._change(
            job.job_id,
            state=state,
            attempts=attempts,
            timings=timings.model_copy(update={"finished_at": self.clock()}),
            **summary,
        )
