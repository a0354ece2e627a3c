"""Re-planning from what the avatar can know (issue 14): the re-plan modes in the config, the farm's scenes
built from the belief and never from the robot's truth, the evidence of a failed attempt, the job's story,
and learning on the robot inside the safety envelope.

The pipeline runs for real: the simulated robot (its own simulator at the true pose), the in-process farm
(real MuJoCo), a real SQLite job store. Beliefs are small (16 hypotheses) and learning short, to keep the
file fast; the experiment (``mmt-experiment belief``) measures the modes at full size.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pydantic import ValidationError

from avatar_station.belief import Belief
from avatar_station.config import AvatarConfig, FarmSettings, PipelineSettings, WorldSettings
from avatar_station.evidence import SensorRecord
from avatar_station.farm import FarmConfig, InProcessEvaluator
from avatar_station.pipeline import Pipeline
from avatar_station.replan import REPLAN_MODES, ReplanSettings, RobotEvaluator, renew_belief
from avatar_station.robot import Deployment, SimulatedRobot
from avatar_station.store import JobStore
from common import codec, keys
from common.messages import TaskSettings
from common.records import EVENT_DATA, BeliefUpdate
from common.scene import OBJECTS
from common.scripted_operator import scripted_demo
from common.settings import SettingsError, parse_toml
from common.sim import GraspTiming
from input_station.demo_files import encode_job
from input_station.scenario import attempt_log, story

BOX = OBJECTS["box"].default_pose


# ---------------------------------------------------------------------------------------------- the config
def test_the_replan_modes_are_belief_reperceive_and_robot_and_belief_is_the_default() -> None:
    assert PipelineSettings().replan_mode == "belief"
    for mode in REPLAN_MODES:
        assert PipelineSettings(replan_mode=mode).replan_mode == mode
    assert set(REPLAN_MODES) == {"belief", "reperceive", "robot"}


@pytest.mark.parametrize("mode", ["oracle", "true", "perceived", ""])
def test_no_config_can_select_the_oracle(mode: str) -> None:
    with pytest.raises(ValidationError, match="replan_mode"):
        AvatarConfig.model_validate({"pipeline": {"replan_mode": mode}})
    with pytest.raises(ValueError, match="re-plan mode"):
        ReplanSettings(mode=mode)


def test_an_old_config_with_replan_world_is_refused_saying_what_replaced_it() -> None:
    text = '[pipeline]\nmax_attempts = 3\nreplan_world = "true"\n'
    with pytest.raises(SettingsError) as stop:
        parse_toml(AvatarConfig, text, "avatar.toml")
    message = str(stop.value)
    assert "replan_world" in message and "removed" in message and "replan_mode" in message, message
    for world in ("perceived", "randomized"):  # whatever it named
        with pytest.raises(ValidationError, match=r"replan_world .* was removed"):
            AvatarConfig.model_validate({"pipeline": {"replan_world": world}})


# ---------------------------------------------------------------------------------------------- the pipeline
class RecordingFarm(InProcessEvaluator):
    """The in-process farm, remembering the object pose of every roll-out it simulated."""

    def __init__(self) -> None:
        super().__init__(FarmConfig(workers=0))
        self.poses: list[np.ndarray] = []

    def evaluate(
        self, target: str, trajectories: Any, dt: float, timing: GraspTiming, object_poses: Any
    ) -> Any:
        self.poses.append(np.array(object_poses, dtype=float))
        return super().evaluate(target, trajectories, dt, timing, object_poses)


class CountingRobot(SimulatedRobot):
    """The simulated robot, counting the executions it was asked for."""

    def __init__(self, settings: WorldSettings) -> None:
        super().__init__(settings)
        self.executed = 0

    def execute(self, reach: np.ndarray, dt: float, timing: GraspTiming, target: str) -> Deployment:
        self.executed += 1
        return super().execute(reach, dt, timing, target)


def _run_job(
    tmp_path: Path,
    world: WorldSettings,
    settings: PipelineSettings,
    task: TaskSettings,
    farm: InProcessEvaluator | None = None,
) -> tuple[Any, JobStore, CountingRobot, list[Any], str]:
    """One box job through the real pipeline; its record, the store (open), the robot and the events
    the pipeline announced."""
    store = JobStore(tmp_path / "jobs.sqlite")
    robot = CountingRobot(world)
    seen: list[Any] = []
    pipeline = Pipeline(
        store=store,
        robot=robot,
        farm=FarmSettings(workers=0),
        world=world,
        settings=settings,
        notify=seen.append,
        evaluator=farm or InProcessEvaluator(FarmConfig(workers=0)),
    ).start()
    request = encode_job(scripted_demo("box"), "box", list(BOX), task=task)
    request = request.model_copy(update={"job_id": keys.new_job_id()})
    store.add_job(request.job_id, codec.encode(request), {"object_kind": "box"})
    try:
        pipeline.run(request.job_id)
    finally:
        pipeline.close()
        robot.close()
    rec = store.get(request.job_id)
    assert rec is not None
    return rec, store, robot, seen, request.job_id


def _stored_beliefs(store: JobStore, job_id: str) -> list[Belief]:
    beliefs = []
    for k in range(10):
        data = store.artifact(job_id, f"belief-{k}")
        if data is not None:
            beliefs.append(Belief.from_plain(data))
    return beliefs


FAR = WorldSettings(perception_error=0.15, perception_seed=3, uncertainty=0.01)
"""The box seen 15 cm off with a stated spread of 1 cm: the truth is far from every hypothesis."""


def test_the_farm_simulates_belief_draws_and_never_the_robots_truth(tmp_path: Path) -> None:
    """Every object pose the farm receives in a job (the first check, learning, the evidence batch, the
    re-plan) is one of the hypotheses of a belief the job stored; none is near where the object truly is,
    though the robot executed the job's plans there."""
    farm = RecordingFarm()
    rec, store, robot, _, job_id = _run_job(
        tmp_path,
        FAR,
        PipelineSettings(max_attempts=2, belief_particles=16, check_draws=4),
        TaskSettings(seed=1, max_updates=1, max_attempts=2),
        farm,
    )
    try:
        beliefs = _stored_beliefs(store, job_id)
    finally:
        store.close()
    assert robot.executed == 2 and len(rec.summary.attempts) == 2, rec.summary.error
    assert len(beliefs) >= 2, "the prior and the belief renewed after the failed attempt"
    hypotheses = np.concatenate([b.particle_poses() for b in beliefs])
    # The first check's one roll-out is at the pose the robot reported (the prior's centre); every other
    # pose the farm simulates is one of the stored hypotheses.
    first, *rest = farm.poses
    assert np.array_equal(first, [rec.summary.perceived_pose]), "the first check runs at the perception"
    poses = np.concatenate(rest)
    assert len(poses) > 2 * 16, "the checks, learning and the evidence batch all ran on the farm"
    nearest = np.min(np.linalg.norm(poses[:, None, :] - hypotheses[None, :, :], axis=2), axis=1)
    assert np.all(nearest < 1e-12), "every simulated pose is a stored hypothesis"
    poses = np.concatenate([first, poses])
    robot.begin_job("box", BOX)  # where the robot puts the box for a job: the truth, for scoring only
    truth = robot.true_pose("box")
    robot.close()
    assert np.min(np.linalg.norm(poses[:, :2] - truth[:2], axis=1)) > 0.08
    assert "true_pose" not in rec.summary.model_dump(exclude_unset=True)


def test_a_failed_attempt_renews_the_belief_from_its_evidence_and_the_job_tells_the_story(
    tmp_path: Path,
) -> None:
    """The box seen 4 cm off (stated 4 cm): the first plan misses and pushes it; the belief is renewed from
    the sensor record (which fingers touched when) and a new look, and every step is on the record, in
    the events and in the scenario report's attempt log."""
    world = WorldSettings(shift=(0.10, 0.05), perception_error=0.04, perception_seed=2, uncertainty=0.04)
    rec, store, _, seen, job_id = _run_job(
        tmp_path,
        world,
        PipelineSettings(max_attempts=2, belief_particles=32, check_draws=4),
        TaskSettings(seed=2, max_updates=2, max_attempts=2),
    )
    try:
        events = store.events(job_id)
    finally:
        store.close()
    s = rec.summary
    first = s.attempts[0]
    assert s.replan_mode == "belief" and s.perception_std is not None and s.perception_std[0] == 0.04
    assert first.mode == "prior" and first.world == "belief" and first.belief is not None
    assert first.belief.particles == 32 and first.belief.mean[:2] == pytest.approx(
        s.perceived_pose[:2], abs=0.02
    )
    assert first.deployment is not None and not first.deployment.success, "the first deployment failed"
    u = first.belief_update
    assert u is not None and u.mode == "belief" and u.evidence is not None
    assert any(t is not None for t in u.evidence.onsets.values()), "fingers touched the box"
    assert u.before is not None and u.after is not None and u.ess_contacts is not None
    assert u.before.mean == first.belief.mean and u.after.mean != u.before.mean
    assert u.ess_contacts < 32, "the contacts weighed the hypotheses"
    second = s.attempts[1]
    assert second.mode == "belief" and second.belief is not None and second.belief.mean == u.after.mean
    kinds = [e.kind for e in events]
    assert "belief_update" in kinds and EVENT_DATA["belief_update"] is BeliefUpdate
    event = next(e for e in events if e.kind == "belief_update")
    assert BeliefUpdate.model_validate(event.data).after == u.after
    assert any(r.summary.belief is not None for r in seen), "the belief was announced"
    log = attempt_log(s)
    assert [e["attempt"] for e in log] == [1, 2] and log[0]["update"]["evidence"]["touched"]
    told = "\n".join(story({"attempt_log": log}))
    assert "learned from it: touched thumb" in told and "belief now" in told, told


def test_reperceive_renews_the_belief_from_a_new_look_only(tmp_path: Path) -> None:
    rec, store, _, _, _ = _run_job(
        tmp_path,
        FAR,
        PipelineSettings(replan_mode="reperceive", max_attempts=2, belief_particles=16, check_draws=4),
        TaskSettings(seed=1, max_updates=1, max_attempts=2),
    )
    store.close()
    first, second = rec.summary.attempts
    u = first.belief_update
    assert u is not None and u.mode == "reperceive" and u.evidence is None and u.ess_contacts is None
    assert u.after is not None and u.after.mean[:2] == pytest.approx(u.perception[:2], abs=0.01)
    assert second.mode == "reperceive"


def test_robot_mode_learns_with_its_rollouts_executed_on_the_robot(tmp_path: Path) -> None:
    rec, store, robot, _, _ = _run_job(
        tmp_path,
        FAR,
        PipelineSettings(replan_mode="robot", max_attempts=2, belief_particles=16, robot_max_updates=1),
        TaskSettings(seed=1, max_updates=1, max_attempts=2, rollouts_per_update=3),
    )
    store.close()
    first, second = rec.summary.attempts
    assert first.world == "belief" and first.robot_executions == 0
    assert second.mode == "robot" and second.world == "robot" and second.robot_executions > 0
    deployed = sum(a.deployment is not None for a in rec.summary.attempts)
    assert robot.executed == deployed + second.robot_executions, "every learning roll-out ran on the robot"


def test_the_robot_evaluator_never_executes_a_rollout_the_envelope_refuses() -> None:
    robot = SimulatedRobot(WorldSettings())
    demo = scripted_demo("box")
    from common import dmp as dmp_module
    from common.scripted_operator import split_demo

    reach, timing = split_demo(demo)
    policy = dmp_module.fit(reach.times, reach.poses)
    _, good = policy.rollout()
    low = good.copy()
    low[:, 2] -= 0.2  # through the table
    executed: list[np.ndarray] = []

    def execute(r: np.ndarray, dt: float, t: GraspTiming, target: str) -> Deployment:
        executed.append(r)
        return robot.execute(r, dt, t, target)

    try:
        robot.begin_job("box", BOX)
        farm = RobotEvaluator(execute)
        result = farm.evaluate("box", np.stack([good, low, good]), policy.dt, timing, np.stack([BOX] * 3))
    finally:
        robot.close()
    assert farm.executions == 2 and farm.refused == 1 and len(executed) == 2
    assert not np.any([np.allclose(r, low) for r in executed]), "the refused roll-out never ran"
    assert bool(result.success[0]) and not bool(result.success[1]) and result.fingers[1] == 0
    assert result.fingers[0] >= 4 and np.all(result.contact_onset[0] >= 0)


# ---------------------------------------------------------------------------------------------- pure parts
def test_renew_belief_in_belief_mode_without_a_record_fuses_the_new_look_only() -> None:
    rng = np.random.default_rng(0)
    prior = Belief.from_perception(BOX, 0.02, 0.0, rng)
    look = BOX.copy()
    look[0] += 0.02
    settings = ReplanSettings()
    out = renew_belief(
        "belief",
        prior,
        perception=look,
        position_std=0.02,
        yaw_std=0.0,
        correlation=0.0,
        previous=BOX,
        record=None,
        explain=None,
        seed=1,
        settings=settings,
    )
    assert out.story["mode"] == "belief" and "evidence" not in out.story
    assert 0.0 < out.belief.mean[0] - BOX[0] < 0.02, "between the two looks"
    fresh = renew_belief(
        "reperceive",
        prior,
        perception=look,
        position_std=0.02,
        yaw_std=0.0,
        correlation=0.0,
        previous=BOX,
        record=SensorRecord(np.full(5, np.inf), None, 0.0),
        explain=None,
        seed=1,
        settings=settings,
    )
    assert fresh.belief.mean[0] == pytest.approx(look[0], abs=0.008)
    with pytest.raises(ValueError, match="re-plan mode"):
        renew_belief(
            "oracle",
            prior,
            perception=look,
            position_std=0.02,
            yaw_std=0.0,
            correlation=0.0,
            previous=BOX,
            record=None,
            explain=None,
            seed=1,
            settings=settings,
        )


# ---------------------------------------------------------------------------------------------- no oracle
ROOT = Path(__file__).resolve().parents[1]
TRUTH_READERS = ("true_pose", "dry_run", ".truth(", "_true[", "replan_world")
"""What reading the truth looks like: the simulated robot's true pose and dry run, the stand-in robot's
truth, the setting that made re-planning learn against the true pose."""
ALLOWED = {
    "avatar_station/robot.py",  # the simulated robot: the truth is its own
    "avatar_station/config.py",  # names replan_world only to refuse it
    "avatar_station/grasp_task.py",  # the learning worlds, 'true' among them for the experiments
}


def test_no_avatar_or_operator_code_reads_a_true_pose() -> None:
    """Outside the robot (and the experiments, whose ``oracle`` mode is the one place that learns against
    the truth), nothing in the avatar's or the operator's code names a reader of the true pose."""
    found = []
    for folder in ("avatar_station", "input_station", "common"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            rel = path.relative_to(ROOT).as_posix()
            if rel in ALLOWED or rel.startswith("avatar_station/experiments/"):
                continue
            text = path.read_text(encoding="utf-8")
            found += [f"{rel}: {word}" for word in TRUTH_READERS if word in text]
    assert found == [], found
