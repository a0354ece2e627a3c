"""Early stop: a roll-out that stops once its outcome is decided keeps every decision of the full one.

The recorded set is made here, deterministically, the way learning makes its batches: the scripted
demonstration decoded for a perceived pose that is off (perception errors of 3–5 cm in eight directions)
or for a far shift on the arm (the cylinder at y +40 cm, which the lagging arm knocks over), with the goal
explored as a learner would (4 cm). It holds grasps, misses, pushes and objects knocked over. Every
roll-out is simulated in full (one native call) and with early stop, and the two results are compared
field by field: the success, finger counts, contacts at the end, contact onsets, forces and the arm's IK
residuals are equal bit for bit; the object's end pose, which a stopped roll-out reads at the stop, is
within the creep of a resting object. The slow test repeats this on the batches of real learning runs.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from dataclasses import dataclass, replace

import numpy as np
import pytest

from common import dmp
from common.scene import OBJECTS, Scene, build_scene
from common.scripted_operator import scripted_demo, split_demo
from common.sim import (
    LIFT_SUCCESS,
    GraspResult,
    GraspSimulator,
    GraspTiming,
    build_episode,
    evaluate,
)

EXACT = (
    "success",
    "fingers",
    "fingers_end",
    "contacts_end",
    "max_table_force",
    "max_object_force",
    "object_start",
    "ik_error",
    "ik_rot_error",
    "joint_margin",
    "ik_grasp_error",
)
CREEP = 1e-4  # metres: what a resting object may still move on its soft contact after a stop
CREEP_QUAT = 1e-3


@dataclass(frozen=True, eq=False)
class Case:
    """A batch to compare: its scene, reach trajectories, step, timing and the object's true poses."""

    scene: Scene
    trajectories: np.ndarray
    dt: float
    timing: GraspTiming
    objects: np.ndarray


def _decoded(target: str, perceived: np.ndarray) -> tuple[dmp.Dmp, GraspTiming]:
    demo_pose = OBJECTS[target].default_pose
    reach, timing = split_demo(scripted_demo(target, demo_pose))
    policy = dmp.fit(reach.times, reach.poses)
    start, goal = policy.retarget(demo_pose, perceived)
    return replace(policy, start=start, goal=goal), timing


def _case(kind: str, target: str, true: np.ndarray, errors: np.ndarray, explore: int, seed: int) -> Case:
    """Roll-outs of the DMP decoded for ``true`` minus each perception error ``errors`` ``(E, 2)``, each
    with ``explore`` goal-explored variants (4 cm in x and y, 1 cm in z) besides the noise-free one."""
    rng = np.random.default_rng(seed)
    scene = build_scene(target, objects=[target], scene=kind)
    trajectories, objects = [], []
    for err in errors:
        perceived = true.copy()
        perceived[:2] -= err
        policy, timing = _decoded(target, perceived)
        goals = np.repeat(policy.goal[None], 1 + explore, axis=0)
        goals[1:, :2] += rng.normal(0.0, 0.04, (explore, 2))
        goals[1:, 2] += rng.normal(0.0, 0.01, explore)
        weights = np.repeat(policy.weights[None], 1 + explore, axis=0)
        trajectories.append(policy.rollout_batch(weights, goals))
        objects.append(np.repeat(true[None], 1 + explore, axis=0))
    return Case(scene, np.concatenate(trajectories), policy.dt, timing, np.concatenate(objects))


def _errors(radius: float, n: int) -> np.ndarray:
    angles = 2.0 * math.pi * np.arange(n) / n
    return radius * np.stack([np.cos(angles), np.sin(angles)], axis=1)


@pytest.fixture(scope="module")
def recorded() -> list[Case]:
    box, cylinder = OBJECTS["box"].default_pose, OBJECTS["cylinder"].default_pose
    far = cylinder.copy()
    far[1] += 0.40
    return [
        _case("floating", "box", box, np.concatenate([_errors(0.03, 8), _errors(0.05, 4)]), 1, 0),
        _case("floating", "cylinder", cylinder, _errors(0.04, 4), 1, 1),
        _case("arm", "box", box, _errors(0.05, 4), 1, 2),
        _case("arm", "cylinder", far, np.zeros((1, 2)), 3, 3),
    ]


def _compare(case: Case) -> tuple[GraspResult, GraspResult, int, int]:
    """The full and the early-stopped result of ``case``, the steps simulated early and in full."""
    ep = build_episode(case.scene, case.trajectories, case.dt, case.timing, case.objects)
    with GraspSimulator(case.scene) as full, GraspSimulator(case.scene, early_stop=True) as early:
        a, _ = full.rollout(ep)
        b, _ = early.rollout(ep)
        steps = early.steps
    ra = evaluate(case.scene, a, ep.close_step, ik=ep.ik)
    rb = evaluate(case.scene, b, ep.close_step, ik=ep.ik)
    for i in range(a.shape[0]):  # up to its last simulated step a roll-out is the native one, bit for bit
        held = (b[i] == b[i, -1]).all(axis=1)
        last = held.shape[0] - int(np.argmin(held[::-1])) if not held.all() else 0  # the held tail's first
        np.testing.assert_array_equal(a[i, : last + 1], b[i, : last + 1])
    contacts = case.scene.finger_contact_adr
    np.testing.assert_array_equal(a[:, :, contacts], b[:, :, contacts])  # every onset, every count
    hand = case.scene.hand_pos_adr
    touched = (a[:, :, contacts] > 0).any(axis=2)
    first = np.where(touched.any(axis=1), touched.argmax(axis=1), 0)
    rows = np.arange(len(first))
    np.testing.assert_array_equal(a[rows, first, hand : hand + 3], b[rows, first, hand : hand + 3])
    quat = case.scene.object_quat_adr
    assert np.abs(a[:, -1, quat : quat + 4] - b[:, -1, quat : quat + 4]).max() <= CREEP_QUAT
    return ra, rb, steps, a.shape[0] * a.shape[1]


def _same_decisions(full: GraspResult, early: GraspResult) -> None:
    for name in EXACT:
        x, y = getattr(full, name), getattr(early, name)
        assert (x is None) == (y is None), name
        if x is not None:
            np.testing.assert_array_equal(x, y, err_msg=name)
    for name in ("lift", "displacement", "object_end"):
        np.testing.assert_allclose(
            getattr(early, name), getattr(full, name), rtol=0, atol=CREEP, err_msg=name
        )
    np.testing.assert_array_equal(full.lift >= LIFT_SUCCESS, early.lift >= LIFT_SUCCESS)


def test_early_stop_keeps_every_decision(recorded: list[Case]) -> None:
    steps = total = stopped_failures = failures = 0
    for case in recorded:
        full, early, simulated, n = _compare(case)
        _same_decisions(full, early)
        steps, total = steps + simulated, total + n
        failures += int((~full.success).sum())
        stopped_failures += int(simulated < n)
    # the set holds grasps and failures, and the rule does stop (otherwise this test would prove nothing)
    assert sum(int(c.trajectories.shape[0]) for c in recorded) > failures > 10
    assert steps < 0.95 * total


def test_a_grasp_runs_to_the_end_and_segments_equal_one_native_call() -> None:
    """Segments continued from the full state and the solver's warm start are the native roll-out bit for
    bit; a successful grasp is never stopped; a miss stops and holds its last row."""
    scene = build_scene("box", objects=["box"])
    reach, timing = split_demo(scripted_demo("box", scene.target_pose))
    policy = dmp.fit(reach.times, reach.poses)
    traj = np.repeat(policy.rollout()[1][None], 2, axis=0)
    objects = np.repeat(scene.target_pose[None], 2, axis=0)
    objects[1, 1] += 0.15  # far off: the hand closes on nothing and lifts away
    ep = build_episode(scene, traj, policy.dt, timing, objects)
    with (
        GraspSimulator(scene, nthread=2) as native,
        GraspSimulator(scene, nthread=2, early_stop=True) as early,
    ):
        a, sa = native.rollout(ep, with_states=True)
        b, sb = early.rollout(ep, with_states=True)
        assert early.steps < 2 * ep.nstep and native.steps == 2 * ep.nstep
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(sa[0], sb[0])
    result = evaluate(scene, b, ep.close_step)
    assert result.success.tolist() == [True, False]
    stop = np.nonzero((b[1] == b[1, -1]).all(axis=1))[0][0]  # the last step simulated, held after
    assert ep.lift_step is not None and ep.lift_step - 1 <= stop < ep.nstep - 1
    np.testing.assert_array_equal(a[1, : stop + 1], b[1, : stop + 1])
    np.testing.assert_array_equal(sa[1, : stop + 1], sb[1, : stop + 1])
    assert (sb[1, stop:] == sb[1, stop]).all()


@pytest.fixture
def arm_batch() -> Iterator[tuple[Scene, np.ndarray, float, GraspTiming]]:
    scene = build_scene("box", objects=["box"], scene="arm")
    reach, timing = split_demo(scripted_demo("box", scene.target_pose))
    policy = dmp.fit(reach.times, reach.poses)
    goals = np.repeat(policy.goal[None], 3, axis=0)
    goals[1, :2] += [0.03, -0.02]
    goals[2, :2] += [-0.02, 0.04]
    traj = policy.rollout_batch(np.repeat(policy.weights[None], 3, axis=0), goals)
    yield scene, traj, policy.dt, timing


def test_shared_ik_work_is_bit_for_bit(arm_batch: tuple[Scene, np.ndarray, float, GraspTiming]) -> None:
    """Identical trajectories solved once and a shared first pose searched once give exactly what
    :func:`common.arm.solve_ik` gives for the whole batch."""
    from common import arm

    scene, traj, _, _ = arm_batch
    assert scene.arm is not None
    model = scene.arm
    batch = traj[[0, 1, 0, 2, 1, 0], ::4]  # repeats, as the check's draws of one policy make them
    reference = arm.solve_ik(model.kinematics, batch, 0.04, model.home, model.home, model.settings)
    for _ in range(2):  # the second time the first pose's configuration comes from the cache
        shared = model.solve(batch, 0.04)
        for name in ("q", "position_error", "rotation_error", "joint_margin"):
            np.testing.assert_array_equal(getattr(shared, name), getattr(reference, name), err_msg=name)
    assert len(model._starts) >= 1
    moved = batch.copy()
    moved[2, :, 0] += 0.01  # a different start: searched with the batch, as solve_ik does
    reference = arm.solve_ik(model.kinematics, moved, 0.04, model.home, model.home, model.settings)
    np.testing.assert_array_equal(model.solve(moved, 0.04).q, reference.q)


@pytest.mark.slow
def test_early_stop_on_recorded_learning_runs() -> None:
    """The batches of real learning runs (the arm's adaptation cases, perception errors on the floating
    hand), every roll-out full and early: the same decisions."""
    from avatar_station.experiments.runner import Runner
    from avatar_station.experiments.sweeps import RunSpec
    from avatar_station.farm import FarmConfig, InProcessEvaluator
    from avatar_station.learning import LearningLoop

    specs = [
        RunSpec("shift", "arm", "cylinder", "y", 0.4, "pi2", 1, 4),
        RunSpec("uncertainty", "arm", "box", "-", 0.0, "pi2", 0, 3, error=0.05, direction=math.pi / 2),
        RunSpec("uncertainty", "floating", "box", "-", 0.0, "pi2", 0, 3, error=0.04, direction=math.pi / 2),
        RunSpec("uncertainty", "floating", "cylinder", "-", 0.0, "pi2", 0, 3, error=0.04),
    ]

    class Recorder(InProcessEvaluator):
        batches: list[Case]

        def evaluate(self, target, trajectories, dt, timing, object_poses):  # type: ignore[no-untyped-def]
            scene = build_scene(target, objects=[target], scene=self.config.scene)
            self.batches.append(Case(scene, np.array(trajectories), dt, timing, np.array(object_poses)))
            return super().evaluate(target, trajectories, dt, timing, object_poses)

    cases: list[Case] = []
    with Runner(workers=0) as runner:
        for spec in specs:
            recorder = Recorder(FarmConfig(workers=0, scene=spec.scene))
            recorder.batches = cases
            runner._evaluators[spec.scene] = recorder
            problem, _ = runner.problem(spec)
            LearningLoop(problem.dmp, problem.task, problem.settings, seed=spec.seed).run(
                max_steps=spec.cap + 1
            )
            runner.close()
    assert len(cases) >= 12
    for case in cases:
        full, early, _, _ = _compare(case)
        _same_decisions(full, early)


@pytest.mark.parametrize("kind", ["floating", "arm"])
@pytest.mark.parametrize("obstacle", ["box", "table"])
def test_the_rule_waits_while_any_part_of_the_robot_is_near(kind: str, obstacle: str) -> None:
    """The clearance itself: the hand held still with its finger row over the resting box (or beside it,
    over the table) is not decided while any robot geom is within ``STOP_CLEARANCE`` of the box (or the
    table), and is once it is farther (nothing touches at any height tried; the box rests level)."""
    import mujoco

    from common.sim import STOP_CLEARANCE, StopRule

    scene = build_scene("box", objects=["box"], scene=kind)
    rule = StopRule(scene)
    m = scene.model
    d = mujoco.MjData(m)
    box = scene.target_pose
    geoms = {n: mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, n) for n in ("box_geom", "table")}

    def verdict(height: float) -> tuple[dict[str, float], bool]:
        hand = box.copy()
        hand[1] -= 0.065  # the finger row (hand y = +0.065) over the box's centre line
        if obstacle == "table":
            hand[0] += 0.15  # beside the box: only the table below
        hand[2] = height
        mujoco.mj_setState(m, d, scene.initial_state(hand, box), mujoco.mjtState.mjSTATE_FULLPHYSICS)
        mujoco.mj_forward(m, d)
        gaps = {
            n: min(mujoco.mj_geomDistance(m, d, int(g), o, 1.0, None) for g in rule.robot_geoms)
            for n, o in geoms.items()
        }
        return gaps, rule.decided(d, d.sensordata.copy(), float(box[2]))

    seen = {True: 0, False: 0}
    for height in np.linspace(0.0, 0.12, 121):
        gaps, decided = verdict(float(height))
        if min(gaps.values()) <= 0.0:
            continue  # touching: the sensors say so already
        near = min(gaps.values()) <= STOP_CLEARANCE
        assert decided is not near, (height, gaps)
        seen[near] += 1
    assert seen[True] >= 3 and seen[False] >= 3  # both sides of the clearance were tried
