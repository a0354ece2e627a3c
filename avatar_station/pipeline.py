"""The pipeline of one job (DESIGN §2, steps 4–8): perceive, decode, check, learn, guard, deploy, re-plan.

1. **Perceive**: the robot interface reports where the object is now (``planning``). The perceived pose
   (and, in simulation, the true one) is stored before anything uses it, so a restarted avatar plans
   against the same world.
2. **Decode and check**: the DMP is rolled out from the hand's pose with its goal moved with the object
   and simulated on the farm (``simulating``: update 0 of the learning loop).
3. **Learn** if that fails (``learning``): the learning loop on the farm in the attempt's world; every
   update is checkpointed and published.
4. **Guard**: the trajectory to deploy must pass the safety envelope.
5. **Deploy** (``deploying``) on the robot. A failed deployment is not the end: the next attempt learns in
   the re-plan world (by default ``true``, the paper's stand-in for learning on the robot), starting from
   the policy that failed, until the job's attempts run out.

Every change is written to the job store and then announced through ``notify`` (the daemon publishes it
on the downlink). A job left unfinished by a crash resumes from its last completed update: the loop's
state is checkpointed after every update and restored bit for bit.
"""

from __future__ import annotations

import logging
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import numpy as np

from avatar_station.config import FarmSettings, PipelineSettings, WorldSettings
from avatar_station.farm import Evaluator, FarmConfig, open_evaluator
from avatar_station.grasp_task import GraspLearning, GraspPlan, GraspSetup, PerceptionUncertainty, learn_grasp
from avatar_station.learning import LearningLoop, UpdateReport
from avatar_station.robot import RobotInterface
from avatar_station.safety import check_deployment
from avatar_station.store import JobRecord, JobStore
from common import codec
from common.dmp import Dmp
from common.messages import JobRequest
from common.records import (
    Attempt,
    DeploymentFailed,
    DeploymentOutcome,
    FarmView,
    LearningUpdate,
    Record,
    Resumed,
    SafetyCheck,
    Timings,
)
from common.sim import LIFT_SUCCESS
from common.vocabulary import JobState

log = logging.getLogger(__name__)


class _Stop(Exception):
    """Raised inside the learning callback to leave a job: cancelled, or the daemon is stopping."""

    def __init__(self, reason: str, requeue: bool) -> None:
        super().__init__(reason)
        self.reason = reason
        self.requeue = requeue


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
        self._stats = {"jobs_run_total": 0, "updates_total": 0, "rollouts_total": 0, "deployments_total": 0}

    def start(self) -> Pipeline:
        if self.evaluator is None:
            farm = self.farm_settings
            cfg = FarmConfig(
                workers=farm.workers,
                scene=self.world.scene,
                seed=farm.seed,
                backend=farm.backend,
                ray_address=farm.ray_address,
            )
            self.evaluator = open_evaluator(cfg)
        return self

    def close(self) -> None:
        if self.evaluator is not None:
            self.evaluator.close()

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
        except Exception as exc:
            log.error("job %s failed with an internal error:\n%s", job_id, traceback.format_exc())
            self._change(job_id, state=JobState.FAILED, error=f"internal error: {type(exc).__name__}: {exc}")
        finally:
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
        job_id = rec.job_id
        data = self.store.request(job_id)
        assert data is not None, "an accepted job always has its request"
        request = codec.decode(data, expect=JobRequest, max_size=max(len(data), 1))
        received = request.dmp.to_dmp()
        timing = request.grasp.to_sim()
        rec = self._perceive(rec, request, received, timing)
        s = rec.summary
        setup = GraspSetup(
            target=request.object_kind,
            hand_start=np.asarray(s.hand_start),
            demo_object_pose=np.asarray(request.object_pose),
            perceived_pose=np.asarray(s.perceived_pose),
            timing=timing,
            true_pose=None if s.true_pose is None else np.asarray(s.true_pose),
            uncertainty=PerceptionUncertainty(position=self.world.uncertainty),
        )
        max_attempts = min(request.task.max_attempts, self.settings.max_attempts)
        attempts: list[Attempt] = list(s.attempts)
        while len(attempts) < max_attempts:
            a = len(attempts)
            plan = self._plan(rec, request, received, setup, a, attempts)
            record = Attempt(
                attempt=a,
                world=plan.world,
                updates=plan.updates,
                succeeded_in_simulation=plan.succeeded,
                best_cost=float(plan.result.history[-1].best_cost) if plan.result.history else None,
                goal=_floats(plan.policy_dmp.goal),
                rollouts=sum(len(h.rollout_costs) + 1 for h in plan.result.history),
                costs=[float(h.mean_cost) for h in plan.result.history],
            )
            self.store.put_artifact(job_id, f"policy-{a}", _dmp_json(plan.policy_dmp))
            timings = self._timings(self.store.get(job_id) or rec, plan_ready_at=self.clock())
            if not plan.succeeded:
                attempts.append(record)
                self._finish(
                    job_id,
                    JobState.FAILED,
                    attempts,
                    timings,
                    error=f"no successful grasp in simulation within {plan.updates} updates "
                    f"in the {plan.world} world",
                )
                return
            report = check_deployment(plan.trajectory, plan.dmp.dt, timing)
            record = record.model_copy(update={"safety": SafetyCheck.model_validate(report.as_dict())})
            if not report.ok:
                attempts.append(record)
                self._finish(
                    job_id,
                    JobState.FAILED,
                    attempts,
                    timings,
                    error=f"the safety envelope rejected the trajectory: {report.reason}",
                )
                return
            rec = self._change(
                job_id, state=JobState.DEPLOYING, attempts=[*attempts, record], timings=timings
            )
            outcome = self.robot.execute(plan.trajectory, plan.dmp.dt, timing, request.object_kind)
            with self._lock:
                self._stats["deployments_total"] += 1
            deployed = DeploymentOutcome(
                success=outcome.success,
                fingers=outcome.fingers,
                lift=outcome.lift,
                max_table_force=outcome.max_table_force,
            )
            record = record.model_copy(update={"deployment": deployed})
            attempts.append(record)
            timings = self._timings(rec, deployed_at=self.clock())
            self.store.clear_checkpoint(job_id)
            if outcome.success:
                self._finish(
                    job_id,
                    JobState.SUCCEEDED,
                    attempts,
                    timings,
                    success=True,
                    lifted=outcome.lift >= LIFT_SUCCESS,
                    fingers=outcome.fingers,
                    lift=outcome.lift,
                )
                return
            log.info(
                "job %s: deployment %d failed on the robot (%d fingers); re-planning",
                job_id,
                a + 1,
                outcome.fingers,
            )
            rec = self._change(
                job_id,
                kind="deployment_failed",
                attempts=attempts,
                timings=timings,
                fingers=outcome.fingers,
                lift=outcome.lift,
                event=DeploymentFailed(attempt=a, fingers=outcome.fingers, lift=outcome.lift),
            )
        self._finish(
            job_id,
            JobState.FAILED,
            attempts,
            self._timings(rec),
            error=f"the grasp failed on the robot in all {max_attempts} attempt(s)",
        )

    def _perceive(self, rec: JobRecord, request: JobRequest, received: Dmp, timing: Any) -> JobRecord:
        # The (simulated) world's part of the job happens again on a resumed job: it is deterministic,
        # and a restarted avatar's world must be the one the job was planned against.
        self.robot.begin_job(request.object_kind, request.object_pose)
        if rec.summary.perceived_pose is not None:
            return rec
        perceived = self.robot.perceive(request.object_kind)
        true = self.robot.true_pose(request.object_kind)
        hand = self.robot.hand_pose()
        start, goal = received.retarget(request.object_pose, perceived, start=hand)
        decoded = replace(received, start=start, goal=goal)
        _, reach = decoded.rollout()
        dry_run = getattr(self.robot, "dry_run", None)
        dmp_only = None
        if callable(dry_run):
            dmp_only = bool(dry_run(reach, decoded.dt, timing, request.object_kind).success)
        now = self.clock()
        return self._change(
            rec.job_id,
            state=JobState.PLANNING,
            perceived_pose=_floats(perceived),
            true_pose=None if true is None else _floats(true),
            hand_start=_floats(hand),
            decoded_goal=_floats(goal),
            dmp_only_success=dmp_only,
            timings=self._timings(rec, planning_at=now),
        )

    def _plan(
        self,
        rec: JobRecord,
        request: JobRequest,
        received: Dmp,
        setup: GraspSetup,
        attempt: int,
        attempts: list[Attempt],
    ) -> GraspPlan:
        job_id = rec.job_id
        if attempt == 0:
            base, plan_setup = received, setup
            learning = GraspLearning.from_task(request.task)
        else:
            last = self.store.artifact(job_id, f"policy-{attempt - 1}")
            assert last is not None, "every finished attempt stores its policy"
            base = replace(Dmp.from_arrays(last), start=setup.hand_start)
            plan_setup = replace(setup, demo_object_pose=setup.perceived_pose)  # already decoded
            learning = GraspLearning.from_task(
                request.task,
                world=self.settings.replan_world,
                learn_goal=self.settings.replan_learn_goal,
                max_updates=self.settings.replan_max_updates,
            )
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
        progress = self._progress(job_id, attempt, learning.world, before)
        return learn_grasp(
            base,
            plan_setup,
            self.evaluator,
            learning,
            seed=request.task.seed + 1000 * attempt,
            progress=progress,
            state=state,
        )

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
                event=LearningUpdate(
                    attempt=attempt,
                    world=world,
                    update=report.update,
                    rollout_costs=[float(c) for c in report.rollout_costs],
                    best_cost=float(report.best_cost),
                    mean_cost=float(report.mean_cost),
                    fingers=report.fingers,
                    success=bool(report.success),
                    gamma=float(report.gamma),
                    wall_time=float(report.wall_time),
                ),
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
        job_id: str,
        state: JobState,
        attempts: list[Attempt],
        timings: Timings,
        **summary: Any,
    ) -> None:
        self.store.clear_checkpoint(job_id)
        self._change(
            job_id,
            state=state,
            attempts=attempts,
            timings=timings.model_copy(update={"finished_at": self.clock()}),
            **summary,
        )
