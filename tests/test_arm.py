"""The arm scene: an iiwa-like arm carries the hand; its IK follows whole trajectories; native roll-outs."""

from __future__ import annotations

import json

import mujoco
import numpy as np
import pytest

from avatar_station.demo import main
from common import arm, dmp
from common.scene import DEFAULT_HAND_POSE, OBJECTS, Scene, build_scene
from common.scripted_operator import scripted_demo, split_demo
from common.sim import GraspSimulator, GraspTiming, build_episode, evaluate, simulate_reference

DemoSetup = tuple[dmp.Dmp, GraspTiming]


@pytest.fixture(scope="module")
def arm_scene() -> Scene:
    return build_scene("box", scene="arm")


@pytest.fixture(scope="module")
def demos() -> dict[str, DemoSetup]:
    """The scripted demonstration of each target at its default pose, as a DMP and a grasp timing."""
    out = {}
    for target in ("box", "cylinder"):
        reach, timing = split_demo(scripted_demo(target, OBJECTS[target].default_pose))
        out[target] = (dmp.fit(reach.times, reach.poses), timing)
    return out


def test_arm_scene_compiles_with_the_hand(arm_scene: Scene) -> None:
    m = arm_scene.model
    assert arm_scene.kind == "arm" and arm_scene.arm is not None
    assert m.nmocap == 0 and m.neq == 0 and arm_scene.mocap_id == -1
    assert m.nu == 5 + arm.NDOF and arm_scene.arm.ctrl_adr.tolist() == list(range(5, 12))
    link7 = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, arm.LINKS[-1])
    assert m.body_parentid[arm_scene.hand_body_id] == link7
    joints = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, j) for j in arm.JOINTS]
    assert np.all(m.jnt_limited[joints]) and np.allclose(m.jnt_range[joints, 1], arm.JOINT_LIMITS)
    assert np.allclose(m.actuator_forcerange[arm_scene.arm.ctrl_adr, 1], arm.TORQUE_LIMITS)
    d = mujoco.MjData(m)  # the default initial state holds the hand at the demonstrations' start pose
    mujoco.mj_setState(m, d, arm_scene.initial_state(), mujoco.mjtState.mjSTATE_FULLPHYSICS)
    mujoco.mj_kinematics(m, d)
    np.testing.assert_allclose(d.xpos[arm_scene.hand_body_id], DEFAULT_HAND_POSE[:3], atol=1e-6)
    assert build_scene("box").kind == "floating" and build_scene("box").arm is None
    with pytest.raises(ValueError, match="unknown scene"):
        build_scene("box", scene="gantry")


def test_kinematics_match_mujoco(arm_scene: Scene) -> None:
    """The numpy chain the IK uses is the compiled model's: tool pose, Jacobian, shoulder and wrist."""
    m, kin = arm_scene.model, arm_scene.arm.kinematics  # type: ignore[union-attr]
    d = mujoco.MjData(m)
    wrist = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, arm.LINKS[5])
    shoulder = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, arm.LINKS[1])
    jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    for q in np.random.default_rng(0).uniform(kin.lower, kin.upper, (4, arm.NDOF)):
        d.qpos[arm_scene.arm.qpos_adr] = q  # type: ignore[union-attr]
        mujoco.mj_forward(m, d)
        p, r, jac = kin.jacobian(q)
        np.testing.assert_allclose(p, d.xpos[arm_scene.hand_body_id], atol=1e-12)
        np.testing.assert_allclose(r, d.xmat[arm_scene.hand_body_id].reshape(3, 3), atol=1e-12)
        mujoco.mj_jacBody(m, d, jp, jr, arm_scene.hand_body_id)
        dofs = arm_scene.arm.dof_adr  # type: ignore[union-attr]
        np.testing.assert_allclose(jac, np.vstack([jp[:, dofs], jr[:, dofs]]), atol=1e-12)
        np.testing.assert_allclose(p + r @ kin.wrist_in_tool(), d.xpos[wrist], atol=1e-12)
        np.testing.assert_allclose(kin.shoulder(), d.xpos[shoulder], atol=1e-12)


@pytest.mark.parametrize("target", ["box", "cylinder"])
def test_ik_reaches_the_demonstrated_poses(arm_scene: Scene, target: str) -> None:
    """Every pose of the whole scripted demonstration (reach, close, lift), at its default place."""
    demo = scripted_demo(target, OBJECTS[target].default_pose)
    solution = arm_scene.arm.solve(demo.poses[None], float(demo.times[1] - demo.times[0]))  # type: ignore[union-attr]
    assert solution.position_error.max() < 1e-4
    assert solution.rotation_error.max() < 1e-3
    assert solution.joint_margin.min() > np.radians(10.0)  # comfortably inside every joint's range
    home_pose = arm_scene.arm.kinematics.pose(arm.HOME)  # type: ignore[union-attr]
    np.testing.assert_allclose(home_pose, DEFAULT_HAND_POSE, atol=1e-3)


def test_ik_respects_joint_and_speed_limits(arm_scene: Scene) -> None:
    """Wild targets (far away, under the table, spinning) never leave the joint ranges or the speeds."""
    kin = arm_scene.arm.kinematics  # type: ignore[union-attr]
    rng = np.random.default_rng(3)
    n, dt = 60, 0.02
    poses = np.empty((4, n, 6))
    poses[:, :, :3] = (
        rng.uniform([-1.5, -1.5, -0.5], [1.5, 1.5, 1.0], (4, 1, 3)) * np.linspace(0, 1, n)[:, None]
    )
    poses[:, :, :3] += DEFAULT_HAND_POSE[:3]
    poses[:, :, 3:] = rng.uniform(-np.pi, np.pi, (4, 1, 3)) * np.linspace(0, 1, n)[:, None]
    solution = arm.solve_ik(kin, poses, dt, arm.HOME)
    assert np.all(solution.q >= kin.lower) and np.all(solution.q <= kin.upper)
    assert np.all(np.abs(np.diff(solution.q, axis=1)) <= kin.velocity * dt + 1e-12)
    assert solution.position_error[:, -1].max() > 0.1  # out of reach, reported rather than raised
    # a goal beyond the reach is approached level, the arm stretched along the line towards it
    far = np.linspace([*DEFAULT_HAND_POSE[:3], 0, 0, 0], [1.2, 0.9, 0.1, 0, 0, 0], 50)[None]
    p, r = kin.forward(arm.solve_ik(kin, far, 0.1, arm.HOME).q[0, -1])
    assert arm.rotation_error(np.eye(3), r) < 0.005
    wrist, shoulder = p + r @ kin.wrist_in_tool(), kin.shoulder()
    assert np.linalg.norm(wrist - shoulder) == pytest.approx(kin.reach()[1], abs=0.003)
    aim = far[0, -1, :3] + kin.wrist_in_tool() - shoulder
    assert (wrist - shoulder) @ aim / np.linalg.norm(aim) > 0.81


@pytest.mark.parametrize("target", ["box", "cylinder"])
def test_the_arm_executes_the_demonstration(demos: dict[str, DemoSetup], target: str) -> None:
    policy, timing = demos[target]
    with GraspSimulator.build(target, scene="arm") as sim:
        r = sim.run(policy.rollout()[1][None], policy.dt, timing)
    assert r.success[0] and r.fingers[0] >= 4 and r.fingers_end[0] >= 4
    assert r.lift[0] > 0.05 and r.max_table_force[0] == 0.0
    assert r.ik_error is not None and r.ik_error[0] < 1e-4 and r.ik_grasp_error[0] < 1e-4  # type: ignore[index]
    assert r.row(0)["joint_margin"] > np.radians(10.0)  # type: ignore[operator]


def test_native_equals_the_python_loop_on_the_arm(arm_scene: Scene, demos: dict[str, DemoSetup]) -> None:
    policy, timing = demos["box"]
    objects = np.repeat(arm_scene.target_pose[None], 3, axis=0)
    objects[1, :2] += [0.03, -0.02]
    objects[2, 5] += 0.4
    trajectories = np.repeat(policy.rollout()[1][None], 3, axis=0)
    trajectories[2, :, 1] += np.linspace(0.0, 0.02, trajectories.shape[1])
    episode = build_episode(arm_scene, trajectories, policy.dt, timing, objects)
    assert episode.control_spec == mujoco.mjtState.mjSTATE_CTRL
    with GraspSimulator(arm_scene, nthread=2) as sim:
        native, native_states = sim.rollout(episode, with_states=True)
    python, python_states = simulate_reference(arm_scene, episode, with_states=True)
    np.testing.assert_array_equal(native, python)
    np.testing.assert_array_equal(native_states, python_states)
    assert not np.array_equal(native[0], native[2])


def test_an_unreachable_goal_fails_and_says_why(demos: dict[str, DemoSetup]) -> None:
    """The object stands 1.5 m from the arm's base: the arm stretches towards it and misses."""
    policy, timing = demos["box"]
    base = arm.BASE_POSE[:2]
    place = base + 1.5 * np.array([0.9, 0.4359])  # on the table, 1.5 m from the base
    object_pose = np.array([*place, OBJECTS["box"].rest_height, 0.0, 0.0, 0.0])
    _, goal = policy.retarget(OBJECTS["box"].default_pose, object_pose)
    with GraspSimulator.build("box", objects=["box"], scene="arm") as sim:
        trajectory = policy.rollout(goal=goal)[1][None]
        episode = build_episode(sim.scene, trajectory, policy.dt, timing, object_pose[None])
        sensordata, _ = sim.rollout(episode)
    r = evaluate(sim.scene, sensordata, episode.close_step, ik=episode.ik)
    assert not r.success[0] and r.fingers[0] == 0
    assert r.ik_grasp_error is not None and r.ik_grasp_error[0] > 0.5 and r.ik_error[0] > 0.5  # type: ignore[index]
    hand = sensordata[0, :, sim.scene.hand_pos_adr : sim.scene.hand_pos_adr + 2]
    reach = np.linalg.norm(hand - base, axis=-1)
    assert 0.65 < reach.max() < 0.9  # stretched out as far as the arm goes …
    assert np.abs(np.diff(hand, axis=0)).max() < 0.01  # … without jumping (< 1 cm per 2 ms step)


def test_floating_results_carry_no_ik_fields(demos: dict[str, DemoSetup]) -> None:
    policy, timing = demos["box"]
    with GraspSimulator.build("box", objects=["box"]) as sim:
        r = sim.run(policy.rollout()[1][None], policy.dt, timing)
    assert r.ik_error is None and r.joint_margin is None and "ik_error" not in r.row(0)


def test_cli_runs_the_arm_scene(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--scene", "arm", "--object", "cylinder", "--shift", "0.05", "-0.05", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["scene"] == "arm" and report["success"] is True and report["fingers"] >= 4
    assert report["ik_error"] < 1e-3 and report["joint_margin"] > 0.1
    assert main(["--scene", "arm", "--shift", "0.05", "0.0"]) == 0
    assert "IK residual" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        main(["--scene", "gantry"])


@pytest.mark.parametrize("target", ["box", "cylinder"])
def test_moved_objects_on_the_arm(demos: dict[str, DemoSetup], target: str) -> None:
    """The DMP alone with the goal transform: small shifts and turns succeed; 40 cm along the line to the
    base (x) is out of reach, reported as an unreachable grasp; 40 cm across it (y) is reached."""
    policy, timing = demos[target]
    offsets = np.zeros((8, 6))
    offsets[:4, :2] = [[0.1, 0.0], [-0.1, 0.0], [0.0, 0.1], [0.0, -0.1]]
    offsets[4:6, 5] = np.radians([90.0, -90.0])
    offsets[6:, 0] = [0.4, -0.4]
    pose0 = OBJECTS[target].default_pose
    objects = pose0 + offsets
    trajectories = np.stack([policy.rollout(goal=policy.retarget(pose0, o)[1])[1] for o in objects])
    with GraspSimulator.build(target, objects=[target], scene="arm") as sim:
        r = sim.run(trajectories, policy.dt, timing, objects)
    assert r.ik_grasp_error is not None
    assert np.all(r.success[:6]) and np.all(r.fingers[:6] >= 4)
    assert np.all(r.ik_grasp_error[:6] < arm.IK_TOLERANCE)  # turned: the hand lags, then catches up
    assert not np.any(r.success[6:]) and np.all(r.ik_grasp_error[6:] > 0.1)
    if target == "box":
        across = pose0 + np.array([[0.0, 0.4, 0, 0, 0, 0], [0.0, -0.4, 0, 0, 0, 0]])
        goals = [policy.retarget(pose0, o)[1] for o in across]
        with GraspSimulator.build(target, objects=[target], scene="arm") as sim:
            y = sim.run(np.stack([policy.rollout(goal=g)[1] for g in goals]), policy.dt, timing, across)
        assert np.all(y.success) and np.all(y.ik_grasp_error < arm.IK_TOLERANCE)  # type: ignore[operator]
