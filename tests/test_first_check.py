"""The first simulation check of a job: decode, one roll-out at the perceived pose and the envelope,
announced before the learning loop's first batch (the pipeline on a real store, farm in process)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from avatar_station.config import FarmSettings, PipelineSettings, WorldSettings
from avatar_station.farm import FarmConfig, InProcessEvaluator
from avatar_station.pipeline import Pipeline
from avatar_station.robot import SimulatedRobot
from avatar_station.safety import check_deployment
from avatar_station.store import JobStore
from common import codec, keys
from common.messages import DmpSpec, JobRequest, TaskSettings
from common.scene import OBJECTS
from common.scripted_operator import scripted_demo
from common.sim import GraspSimulator
from input_station.demo_files import encode_job

BOX = OBJECTS["box"].default_pose


def _run(tmp_path: Path, world: WorldSettings, requests: list[JobRequest]) -> JobStore:
    store = JobStore(tmp_path / "jobs.sqlite")
    robot = SimulatedRobot(world)
    pipeline = Pipeline(
        store=store,
        robot=robot,
        farm=FarmSettings(workers=0),
        world=world,
        settings=PipelineSettings(max_attempts=1),
        notify=lambda rec: None,
        evaluator=InProcessEvaluator(FarmConfig(workers=0)),
    ).start()
    try:
        for request in requests:
            store.add_job(request.job_id, codec.encode(request), {"object_kind": "box"})
            pipeline.run(request.job_id)
    finally:
        pipeline.close()
        robot.close()
    return store


def _expected(request: JobRequest, perceived: np.ndarray, hand: np.ndarray) -> tuple[bool, int, bool]:
    """The check recomputed here: the decoded reach simulated with the object at ``perceived``."""
    received = request.dmp.to_dmp()
    start, goal = received.retarget(request.object_pose, perceived, start=hand)
    decoded = replace(received, start=start, goal=goal)
    reach = decoded.rollout()[1]
    timing = request.grasp.to_sim()
    with GraspSimulator.build("box", objects=["box"]) as sim:
        result = sim.run(reach[None], decoded.dt, timing, perceived[None])
    return bool(result.success[0]), int(result.fingers[0]), check_deployment(reach, decoded.dt, timing).ok


def test_the_first_check_answers_before_the_learning_loop(tmp_path: Path) -> None:
    base = encode_job(scripted_demo("box"), "box", BOX, task=TaskSettings(max_updates=0))
    dmp = base.dmp.to_dmp()
    gain = float(np.linalg.norm(dmp.weight_response(), axis=1).max())
    wild = dmp.weights + np.random.default_rng(5).normal(0.0, 0.12 / gain, dmp.weights.shape)
    wild[3:] = dmp.weights[3:]
    unsafe = base.model_copy(
        update={"job_id": keys.new_job_id(), "dmp": DmpSpec.from_dmp(dmp.with_weights(wild))}
    )
    world = WorldSettings(perception_error=0.05, perception_seed=2)  # the perceived pose is 5 cm off
    store = _run(tmp_path, world, [base, unsafe])
    try:
        verdicts = []
        for request in (base, unsafe):
            rec = store.get(request.job_id)
            assert rec is not None
            s = rec.summary
            events = store.events(request.job_id)
            kinds = [e.kind for e in events]
            assert "first_check" in kinds and "update" in kinds
            assert kinds.index("first_check") < kinds.index("update")  # it answers before learning starts
            t = s.timings
            assert t.planning_at is not None and t.first_check_at is not None and t.plan_ready_at is not None
            assert rec.received_at <= t.planning_at <= t.first_check_at <= t.plan_ready_at
            check = s.first_check
            assert check is not None and events[kinds.index("first_check")].data == check.stored()
            assert s.perceived_pose is not None and s.hand_start is not None
            success, fingers, deployable = _expected(
                request, np.asarray(s.perceived_pose), np.asarray(s.hand_start)
            )
            assert (check.success, check.fingers, check.deployable) == (success, fingers, deployable)
            assert (check.reason is None) == deployable
            assert isinstance(s.dmp_only_success, bool)  # the robot's own verdict is still recorded
            verdicts.append(check)
        assert verdicts[0].deployable and verdicts[0].fingers > 0
        assert not verdicts[1].deployable and verdicts[1].reason
    finally:
        store.close()
