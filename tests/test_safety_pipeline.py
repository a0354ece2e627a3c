"""Nothing unchecked reaches the robot (docs/reliability.md, safety): many random policies through the
pipeline never deploy outside the safety envelope; a plan that failed in simulation is never deployed;
and what a learned plan deploys is the noise-free policy, never one of the roll-outs explored around it."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from avatar_station.config import FarmSettings, PipelineSettings, WorldSettings
from avatar_station.farm import FarmConfig, InProcessEvaluator
from avatar_station.pipeline import Pipeline
from avatar_station.robot import Deployment, SimulatedRobot
from avatar_station.safety import CHECK_STEP, SafetyLimits
from avatar_station.store import JobStore
from common import codec, keys
from common.messages import DmpSpec, TaskSettings
from common.scripted_operator import scripted_demo
from common.sim import GraspTiming, commanded_poses
from input_station.demo_files import encode_job


class RecordingEvaluator(InProcessEvaluator):
    """The in-process farm, remembering every batch of reach trajectories it simulated."""

    def __init__(self, config: FarmConfig) -> None:
        super().__init__(config)
        self.batches: list[np.ndarray] = []

    def evaluate(
        self, target: str, trajectories: Any, dt: float, timing: GraspTiming, object_poses: Any
    ) -> Any:
        self.batches.append(np.array(trajectories, dtype=float))
        return super().evaluate(target, trajectories, dt, timing, object_poses)


class RecordingRobot(SimulatedRobot):
    """The simulated robot, remembering every trajectory it was asked to execute."""

    def __init__(self, settings: WorldSettings) -> None:
        super().__init__(settings)
        self.executed: list[tuple[np.ndarray, float, GraspTiming]] = []

    def execute(self, reach: np.ndarray, dt: float, timing: GraspTiming, target: str) -> Deployment:
        self.executed.append((np.array(reach), dt, timing))
        return super().execute(reach, dt, timing, target)


def independently_safe(reach: np.ndarray, dt: float, timing: GraspTiming, lim: SafetyLimits) -> bool:
    """The envelope's limits recomputed here from the commanded motion, not through the checker."""
    poses = commanded_poses(reach[None], dt, timing)[0][0]
    every = round(CHECK_STEP / 0.002)
    p = poses[::every]
    v = np.diff(p[:, :3], axis=0) / CHECK_STEP
    a = np.diff(v, axis=0) / CHECK_STEP
    return bool(
        np.all(p[:, :3] >= np.asarray(lim.workspace_low))
        and np.all(p[:, :3] <= np.asarray(lim.workspace_high))
        and p[:, 2].min() >= lim.min_height
        and np.linalg.norm(v, axis=1).max() <= lim.max_speed
        and np.linalg.norm(a, axis=1).max() <= lim.max_acceleration
    )


def _pipeline(store: JobStore, robot: SimulatedRobot, farm: InProcessEvaluator) -> Pipeline:
    """The real pipeline in the default world, one deployment per job, on ``farm``; started."""
    return Pipeline(
        store=store,
        robot=robot,
        farm=FarmSettings(workers=0),
        world=WorldSettings(),
        settings=PipelineSettings(max_attempts=1),
        notify=lambda rec: None,
        evaluator=farm,
    ).start()


def test_random_policies_never_deploy_outside_the_envelope(tmp_path: Path) -> None:
    rng = np.random.default_rng(11)
    base = encode_job(scripted_demo("box"), "box", [0.0, 0.0, 0.035, 0.0, 0.0, 0.0])
    dmp = base.dmp.to_dmp()
    gain = float(np.linalg.norm(dmp.weight_response(), axis=1).max())  # metres per unit weight, at worst
    store = JobStore(tmp_path / "jobs.sqlite")
    robot = RecordingRobot(WorldSettings())
    pipeline = _pipeline(store, robot, InProcessEvaluator(FarmConfig(workers=0)))
    n = 40
    try:
        for i in range(n):
            # Peak deviations from 0 to 12 cm: the gentle ones still grasp, the wild ones swing through
            # the workspace fast enough to break the speed and acceleration limits or dip to the table.
            level = 0.12 * i / (n - 1)
            weights = dmp.weights + rng.normal(0.0, level / gain, dmp.weights.shape)
            weights[3:] = dmp.weights[3:]  # keep the orientation: the question is the envelope
            goal = dmp.goal + np.r_[rng.normal(0.0, 0.004, 2), rng.normal(0.0, 0.004), 0, 0, 0]
            spec = DmpSpec.from_dmp(dmp.with_weights(weights)).model_copy(update={"goal": goal})
            request = base.model_copy(
                update={"job_id": keys.new_job_id(), "dmp": spec, "task": TaskSettings(max_updates=0)}
            )
            store.add_job(request.job_id, codec.encode(request), {"object_kind": "box"})
            pipeline.run(request.job_id)
        jobs = store.jobs()
    finally:
        pipeline.close()
        robot.close()
        store.close()
    limits = SafetyLimits()
    assert robot.executed, "some random policies were deployed"
    unsafe = [
        i
        for i, (reach, dt, timing) in enumerate(robot.executed)
        if not independently_safe(reach, dt, timing, limits)
    ]
    assert unsafe == [], "every deployed trajectory lies inside the envelope"
    rejected = [j.summary for j in jobs if "safety envelope" in str(j.summary.error)]
    assert rejected, "some random policies were stopped by the envelope"
    for s in rejected:
        record = s.attempts[-1]
        assert record.safety is not None and record.safety.ok is False and record.safety.violations
        assert record.deployment is None  # it never reached the robot
    states = {j.state for j in jobs}
    assert states <= {"succeeded", "failed"} and len(jobs) == n
    attempts = [a for j in jobs for a in j.summary.attempts]
    assert len(robot.executed) == sum(a.deployment is not None for a in attempts)
    assert all(a.succeeded_in_simulation for a in attempts if a.deployment is not None)
    print(
        f"\n{n} random policies: {len(robot.executed)} deployed (all inside the envelope), "
        f"{len(rejected)} stopped by the envelope, "
        f"{sum('no successful grasp' in str(j.summary.error) for j in jobs)} failed in simulation"
    )


def test_a_plan_that_failed_in_simulation_is_never_deployed_and_exploration_noise_never_reaches_the_robot(
    tmp_path: Path,
) -> None:
    """Two jobs whose DMP ends 4 cm beside the box (across the fingers: gentle, inside the envelope, but
    the hand closes beside the box). Without learning (``max_updates`` 0) the plan fails in simulation: it
    must be reported and never reach the robot. With learning, the deployed trajectory is the noise-free
    policy that succeeded in simulation (row 0 of the farm's last batch), none of the explored roll-outs.
    The farm's first batch of each job is the first check's one roll-out."""
    base = encode_job(scripted_demo("box"), "box", [0.0, 0.0, 0.035, 0.0, 0.0, 0.0])
    beside = base.dmp.model_copy(
        update={"goal": np.asarray(base.dmp.goal) + np.array([0.0, 0.04, 0, 0, 0, 0])}
    )
    store = JobStore(tmp_path / "jobs.sqlite")
    robot = RecordingRobot(WorldSettings())
    farm = RecordingEvaluator(FarmConfig(workers=0))
    pipeline = _pipeline(store, robot, farm)
    records = {}
    try:
        for name, updates in (("no learning", 0), ("learning", 30)):
            task = TaskSettings(max_updates=updates, max_attempts=1)
            request = base.model_copy(update={"job_id": keys.new_job_id(), "dmp": beside, "task": task})
            store.add_job(request.job_id, codec.encode(request), {"object_kind": "box"})
            farm.batches.clear()
            deployed_before = len(robot.executed)
            pipeline.run(request.job_id)
            records[name] = (store.get(request.job_id), list(farm.batches), robot.executed[deployed_before:])
    finally:
        pipeline.close()
        robot.close()
        store.close()

    job, batches, deployed = records["no learning"]
    assert (
        job is not None
        and job.state == "failed"
        and "no successful grasp in simulation" in str(job.summary.error)
    )
    # the first check's one roll-out (the job's first batch), then update 0 of the learning loop
    assert job.summary.first_check is not None and job.summary.first_check.success is False
    assert len(batches) == 2 and batches[0].shape[0] == 1
    assert job.summary.attempts[0].succeeded_in_simulation is False
    assert deployed == [], "a plan that failed in simulation reached the robot"

    job, batches, deployed = records["learning"]
    assert job is not None and job.state == "succeeded", job.summary.error
    assert job.summary.updates >= 1 and len(batches) == job.summary.updates + 2  # the first check's too
    ((reach, _, _),) = deployed
    noise_free = batches[-1][0]
    assert np.array_equal(reach, noise_free), "the deployed trajectory is the noise-free policy"
    explored = [row for b in batches for row in b[1:] if not np.array_equal(row, b[0])]
    assert explored and not any(np.allclose(reach, row, atol=1e-9) for row in explored)
