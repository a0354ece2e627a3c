"""What tasks of several steps add to the vocabulary, the scene builder and the scripted operator."""

from __future__ import annotations

import numpy as np
import pytest

from common.scene import OBJECTS, PADS, build_scene, support_top
from common.scripted_operator import (
    PLACE_FLOOR,
    PLACE_GAP,
    TOWER,
    held_pose,
    place_pose,
    scripted_task_demo,
)
from common.sequence import TaskWorld
from common.vocabulary import SCENE_OBJECTS, STEP_KINDS, TASKS, SceneObject, TaskKind


def test_tasks_and_scene_objects_are_registered() -> None:
    assert TASKS.names() == ("grasp", "place", "tower")
    assert TASKS["tower"].steps == ("grasp", "place", "grasp", "place") and TASKS["tower"].stacks
    assert TASKS["place"].steps == ("grasp", "place") and not TASKS["place"].stacks
    assert set(SCENE_OBJECTS.names()) == {*OBJECTS, *PADS}
    assert not SCENE_OBJECTS["pad"].graspable and SCENE_OBJECTS["cube2"].graspable
    assert all(SCENE_OBJECTS[n].kind == spec.kind for n, spec in OBJECTS.items())
    with pytest.raises(ValueError, match="alternate"):
        TaskKind(name="bad", steps=("grasp", "grasp"))
    with pytest.raises(ValueError, match=str(STEP_KINDS[0])):
        TaskKind(name="bad", steps=("place",))
    with pytest.raises(ValueError, match="unknown object kind"):
        SceneObject(name="ball", kind="sphere")


def test_pads_and_pose_sensors_only_where_asked() -> None:
    plain = build_scene("cube1", objects=["cube1"])
    task = build_scene("cube1", objects=["cube1"], pads=["pad"], pose_sensors=True)
    assert plain.pads == () and plain.body_pos_adr == {} and "pad" not in plain.object_qpos_adrs
    assert task.pads == ("pad",) and task.bodies == ("cube1", "pad")
    assert task.nstate == plain.nstate + 13  # one more free body
    assert task.model.nsensordata == plain.model.nsensordata + 2 * 7
    assert set(task.body_pos_adr) == {"cube1", "pad"}
    with pytest.raises(ValueError, match="unknown pad"):
        build_scene("cube1", pads=["mat"])
    moved = build_scene("cube1", {"pad": [0.2, -0.3, 0.002, 0, 0, 0]}, objects=["cube1"], pads=["pad"])
    assert moved.object_poses["pad"][0] == 0.2
    np.testing.assert_allclose(support_top("pad", PADS["pad"].default_pose), [0.0, -0.3, 0.004])


def test_the_scene_holds_the_pad_where_the_state_says() -> None:
    with TaskWorld(["cube1"], ["pad"]) as world:
        state = world.initial_state(None, {"pad": [0.1, -0.2, 0.002, 0, 0, 0.3]})
        np.testing.assert_allclose(world.body_poses(state)["pad"], [0.1, -0.2, 0.002, 0, 0, 0.3], atol=1e-12)


def test_the_operator_puts_the_cube_down_where_it_is_in_the_hand() -> None:
    held = held_pose("cube1")
    assert held[2] > 0.06 and abs(held[0]) < 0.005 and abs(held[1]) < 0.005  # scooped up to the palm
    on_cube = place_pose("cube2", "cube1", OBJECTS["cube1"].default_pose)
    bottom = on_cube[2] + held[2] - OBJECTS["cube2"].half_height
    assert on_cube[2] == pytest.approx(PLACE_FLOOR)  # as low as it may go: still 2 cm above cube1
    assert bottom - 0.05 == pytest.approx(max(PLACE_GAP, PLACE_FLOOR + held[2] - 0.025 - 0.05), abs=1e-9)
    top = OBJECTS["cube1"].default_pose + np.array([0, 0, 0.05, 0, 0, 0])
    high = place_pose("cube3", "cube2", top)  # on a cube that stands on another: exactly PLACE_GAP above
    assert high[2] + held_pose("cube3")[2] - 0.025 == pytest.approx(0.10 + PLACE_GAP)
    turned = place_pose("cube2", "cube1", OBJECTS["cube1"].default_pose + np.array([0, 0, 0, 0, 0, 0.5]))
    assert turned[5] == 0.5


def test_a_tower_demonstration_is_one_continuous_motion() -> None:
    demo = scripted_task_demo("tower")
    d = demo.demo
    assert demo.picks == TOWER and d.duration == pytest.approx(13.4)
    assert np.all(np.linalg.norm(np.diff(d.poses[:, :3], axis=0), axis=1) < 0.012)  # no jumps: < 1.2 m/s
    assert d.grip[0] == 0.0 and d.grip[-1] == 0.0 and d.grip.max() == 1.0
    assert demo.after["cube3"][2] == pytest.approx(0.125) and demo.after["cube2"][2] == pytest.approx(0.075)
    with pytest.raises(ValueError, match="cube C on cube A"):
        scripted_task_demo("tower", picks=[("cube2", "cube1"), ("cube3", "cube1")])
    with pytest.raises(ValueError, match="has 1 pick"):
        scripted_task_demo("place", picks=[("cube1", "pad"), ("cube2", "pad")])
    with pytest.raises(ValueError, match="unknown task"):
        scripted_task_demo("stack")
