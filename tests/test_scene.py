"""The grasp scene: what it contains, its conventions, and the per-episode object poses."""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from common import frames
from common.scene import (
    FINGERS,
    GRASP_CLEARANCE,
    OBJECTS,
    PALM_HEIGHT,
    TIMESTEP,
    Scene,
    build_scene,
    grasp_pose,
    resolve_object,
)

FULL = mujoco.mjtState.mjSTATE_FULLPHYSICS
MOCAP = mujoco.mjtState.mjSTATE_MOCAP_POS | mujoco.mjtState.mjSTATE_MOCAP_QUAT


@pytest.fixture(scope="module")
def box_scene() -> Scene:
    return build_scene("box")


def _settle(
    scene: Scene,
    hand_pose: np.ndarray,
    object_pose: np.ndarray | None = None,
    steps: int = 250,
    grip: float = 0.0,
) -> mujoco.MjData:
    """Hold the hand (and its mocap target) at ``hand_pose`` for ``steps`` steps; return the data."""
    m = scene.model
    d = mujoco.MjData(m)
    mujoco.mj_setState(m, d, scene.initial_state(hand_pose, object_pose), FULL)
    d.mocap_pos[scene.mocap_id] = hand_pose[:3]
    d.mocap_quat[scene.mocap_id] = frames.euler_to_quat(hand_pose[3:6])
    d.ctrl[:] = scene.grip_to_ctrl(grip)
    for _ in range(steps):
        mujoco.mj_step(m, d)
    return d


def _fingertip(scene: Scene, d: mujoco.MjData, finger: str) -> np.ndarray:
    """World position of the far end of a finger's distal capsule."""
    g = mujoco.mj_name2id(scene.model, mujoco.mjtObj.mjOBJ_GEOM, f"{finger}_3_geom")
    half = scene.model.geom_size[g, 1]
    return d.geom_xpos[g] - d.geom_xmat[g].reshape(3, 3)[:, 2] * half


def test_options_and_contents(box_scene: Scene) -> None:
    m = box_scene.model
    assert m.opt.timestep == TIMESTEP == 0.002
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert m.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC
    assert m.nu == 5 and m.ntendon == 5 and m.nmocap == 1 and m.neq == 1
    assert box_scene.objects == tuple(OBJECTS)
    # radians, not degrees: the abduction limit is a quarter radian
    j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "index_abduction")
    assert m.jnt_range[j, 1] == pytest.approx(0.25)
    # one contact sensor per finger, watching the target; the addresses are distinct
    assert len(box_scene.finger_contact_adr) == len(FINGERS) == 5
    adrs = [*box_scene.finger_contact_adr, box_scene.table_force_adr, box_scene.object_force_adr]
    assert len(set(adrs)) == len(adrs)
    for finger in FINGERS:
        s = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, f"{finger}_contact")
        assert m.sensor_type[s] == mujoco.mjtSensor.mjSENS_CONTACT
        assert m.sensor_objtype[s] == mujoco.mjtObj.mjOBJ_XBODY  # the finger's subtree
        assert m.sensor_reftype[s] == mujoco.mjtObj.mjOBJ_GEOM
        assert m.sensor_refid[s] == mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "box_geom")
    pos = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, "object_pos")
    assert m.sensor_objtype[pos] == mujoco.mjtObj.mjOBJ_XBODY
    assert box_scene.rest_heights["box"] == pytest.approx(OBJECTS["box"].size[2])
    for name in box_scene.objects:
        j = box_scene.object_joint_ids[name]
        assert (
            m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE and m.jnt_bodyid[j] == box_scene.object_body_ids[name]
        )
        assert m.jnt_qposadr[j] == box_scene.object_qpos_adrs[name]


def test_object_names_and_kinds() -> None:
    assert resolve_object("cube") == "cube1"
    assert resolve_object("cube3") == "cube3"
    assert build_scene("cylinder").target == "cylinder"
    with pytest.raises(ValueError, match="unknown object 'sphere'"):
        build_scene("sphere")
    with pytest.raises(ValueError, match="unknown object 'pyramid'"):
        build_scene("box", object_poses={"pyramid": np.zeros(6)})
    with pytest.raises(ValueError, match="not in this scene"):
        build_scene("box", object_poses={"cylinder": np.zeros(6)}, objects=["box"])
    with pytest.raises(ValueError, match="6-D pose"):
        build_scene("box", object_poses={"box": np.zeros(3)})
    with pytest.raises(ValueError, match="NaN"):
        build_scene("box", object_poses={"box": [0, 0, np.nan, 0, 0, 0]})


def test_worlds_differ_only_in_object_poses(box_scene: Scene) -> None:
    moved = OBJECTS["box"].default_pose + np.array([0.05, -0.03, 0.0, 0.0, 0.0, 0.4])
    other = build_scene("box", object_poses={"box": moved})
    a, b = box_scene.model, other.model
    assert (a.nq, a.nv, a.nu, a.nbody, a.ngeom, a.nsensordata) == (
        b.nq,
        b.nv,
        b.nu,
        b.nbody,
        b.ngeom,
        b.nsensordata,
    )
    box = box_scene.object_body_id
    differs = np.flatnonzero(
        np.any(a.body_pos != b.body_pos, axis=1) | np.any(a.body_quat != b.body_quat, axis=1)
    )
    assert differs.tolist() == [box]
    assert np.array_equal(a.geom_size, b.geom_size)
    assert np.allclose(other.target_pose, moved)


def test_objects_rest_at_their_rest_height(box_scene: Scene) -> None:
    d = _settle(box_scene, np.array([0.0, -0.3, 0.3, 0.0, 0.0, 0.0]))
    for name in box_scene.objects:
        body = box_scene.object_body_ids[name]
        z = d.xpos[body, 2]
        assert z == pytest.approx(box_scene.rest_heights[name], abs=1e-3), name
        assert np.allclose(d.xpos[body, :2], OBJECTS[name].default_xy, atol=1e-4), name


def test_initial_state_places_hand_and_object(box_scene: Scene) -> None:
    hand = np.array([0.1, -0.2, 0.25, 0.0, 0.0, 0.3])
    obj = np.array([0.05, 0.04, OBJECTS["box"].rest_height, 0.0, 0.0, 0.5])
    m = box_scene.model
    d = mujoco.MjData(m)
    mujoco.mj_setState(m, d, box_scene.initial_state(hand, obj), FULL)
    mujoco.mj_forward(m, d)
    assert np.allclose(d.xpos[box_scene.hand_body_id], hand[:3])
    assert np.allclose(d.xpos[box_scene.object_body_id], obj[:3])
    assert frames.quat_to_euler(d.xquat[box_scene.object_body_id])[2] == pytest.approx(0.5)
    states = box_scene.initial_states(
        np.stack([hand, hand]), np.stack([obj, obj + np.array([0.1, 0, 0, 0, 0, 0])])
    )
    assert states.shape == (2, box_scene.nstate)
    with pytest.raises(ValueError, match=r"\(B, 6\)"):
        box_scene.initial_states(np.zeros((2, 5)))
    with pytest.raises(ValueError, match="2 rows"):
        box_scene.initial_states(np.zeros((2, 6)), np.zeros((3, 6)))


def test_hand_frame_is_palm_down_with_tool_point_between_fingertips(box_scene: Scene) -> None:
    pose = np.array([0.0, -0.3, 0.3, 0.0, 0.0, 0.0])
    d = _settle(box_scene, pose)
    hand = d.xpos[box_scene.hand_body_id]
    assert np.allclose(hand, pose[:3], atol=1e-3)  # the weld holds the hand on its mocap target
    palm = d.geom_xpos[mujoco.mj_name2id(box_scene.model, mujoco.mjtObj.mjOBJ_GEOM, "palm")]
    assert palm[2] - hand[2] == pytest.approx(PALM_HEIGHT + 0.012, abs=1e-3)  # palm above the tool point
    tips = np.array([_fingertip(box_scene, d, f) for f in FINGERS]) - hand
    assert np.all(np.abs(tips[:, 2]) < 0.01)  # open fingertips at the tool point's height
    assert tips[0, 1] < -0.03 and np.all(tips[1:, 1] > 0.03)  # thumb at −y opposes the fingers at +y
    centre = 0.5 * (tips[0, :2] + tips[1:, :2].mean(axis=0))
    assert np.abs(centre).max() < 0.005  # the tool point is between the thumb and the fingers


def test_hand_follows_a_turned_mocap_target(box_scene: Scene) -> None:
    pose = np.array([0.1, -0.25, 0.3, 0.2, -0.1, 0.8])
    d = _settle(box_scene, pose, steps=400)
    h = box_scene.hand_body_id
    assert np.allclose(d.xpos[h], pose[:3], atol=2e-3)
    assert np.allclose(frames.quat_to_euler(d.xquat[h]), pose[3:6], atol=1e-2)


def test_closing_the_empty_hand_curls_every_finger(box_scene: Scene) -> None:
    pose = np.array([0.0, -0.3, 0.3, 0.0, 0.0, 0.0])
    d_open = _settle(box_scene, pose)
    d_closed = _settle(box_scene, pose, grip=1.0)
    m = box_scene.model
    for f in FINGERS:
        t = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_TENDON, f"{f}_tendon")
        assert d_closed.ten_length[t] > d_open.ten_length[t] + 2.0, f
        tip_open = _fingertip(box_scene, d_open, f)
        tip_closed = _fingertip(box_scene, d_closed, f)
        assert tip_closed[2] > tip_open[2] + 0.02, f  # the fingertip curls up and in
    assert np.all(d_closed.sensordata[box_scene.finger_contact_adr] == 0)  # nothing to touch up here


def test_grasp_pose_moves_and_turns_with_the_object() -> None:
    obj = np.array([0.12, -0.07, OBJECTS["box"].rest_height, 0.0, 0.0, 0.6])
    goal = grasp_pose("box", obj)
    assert np.allclose(goal[:2], obj[:2])
    assert goal[2] == pytest.approx(GRASP_CLEARANCE)
    assert np.allclose(goal[3:6], [0.0, 0.0, 0.6])
    with pytest.raises(ValueError, match="unknown object"):
        grasp_pose("teapot", obj)
