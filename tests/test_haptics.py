"""The haptic model: the least-distance projection, the god-object hand in the real scene, the loop."""

from __future__ import annotations

import itertools
import threading
import time

import numpy as np
import pytest

from common import frames
from common.messages import WorldState
from common.scene import GRASP_CLEARANCE, OBJECTS, grasp_pose
from input_station.config import DeviceSettings
from input_station.haptics import (
    HapticParams,
    HapticRenderer,
    HapticService,
    LatestSlot,
    euler_quat,
    project_halfspaces,
)
from input_station.local_model import LocalModel
from input_station.recorder import Recorder

K = 500.0  # N/m: soft enough that the tests' depths stay under the force limit


def _reference_projection(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest feasible point by brute force: every set of ≤ 3 constraints made tight."""
    best = np.zeros(3) if np.all(b <= 1e-12) else None
    for k in (1, 2, 3):
        for rows in itertools.combinations(range(a.shape[0]), k):
            r = a[list(rows)]
            if np.linalg.matrix_rank(r) < k:
                continue
            lam = np.linalg.solve(r @ r.T, b[list(rows)])
            x = r.T @ lam
            if np.all(a @ x >= b - 1e-9) and (best is None or x @ x < best @ best - 1e-15):
                best = x
    assert best is not None
    return best


@pytest.mark.parametrize("spread", ["one side", "all around"])
def test_projection_matches_brute_force_on_random_problems(spread: str) -> None:
    rng = np.random.default_rng(3)
    for _ in range(300):
        m = int(rng.integers(1, 16 if spread == "all around" else 6))
        a = rng.standard_normal((m, 3))
        if spread == "one side":
            a[:, 2] = np.abs(a[:, 2]) + 0.3
        a /= np.linalg.norm(a, axis=1, keepdims=True)
        inside = rng.uniform(-0.03, 0.03, 3)  # a point that meets them all: the problem is feasible
        b = a @ inside - rng.uniform(0.0, 0.02, m)
        got = project_halfspaces(a, b)
        assert np.all(a @ got >= b - 1e-9)
        np.testing.assert_allclose(got, _reference_projection(a, b), atol=1e-8)


def test_projection_of_opposing_contacts_from_inside_a_cylinder() -> None:
    """Four fingers through a cylinder: contacts push out on both sides and up (the case that made a
    simpler active-set method cycle)."""
    t = np.linspace(0.2, 1.2, 6)
    a = np.concatenate(
        [np.column_stack([np.cos(t), np.sin(t), 0 * t]), np.column_stack([-np.cos(t), np.sin(t), 0 * t])]
    )
    a = np.vstack([a, [0, 0, 1], [0, -1, 0]])
    b = np.concatenate([np.full(12, 0.01), [0.02, -0.07]])
    got = project_halfspaces(a, b)
    np.testing.assert_allclose(got, _reference_projection(a, b), atol=1e-9)


def test_projection_of_parallel_and_satisfied_constraints() -> None:
    up = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    np.testing.assert_allclose(project_halfspaces(up, np.array([0.01, 0.02, -0.5])), [0, 0, 0.02])
    np.testing.assert_array_equal(project_halfspaces(up, np.array([-1.0, -1.0, -1.0])), np.zeros(3))
    np.testing.assert_array_equal(project_halfspaces(np.zeros((0, 3)), np.zeros(0)), np.zeros(3))


def test_scalar_quaternion_matches_the_frames_module() -> None:
    rpy = np.array([0.3, -0.4, 2.9])
    np.testing.assert_allclose(euler_quat(*rpy), frames.euler_to_quat(rpy), atol=1e-15)


@pytest.fixture(scope="module")
def renderer() -> HapticRenderer:
    return HapticRenderer(HapticParams(stiffness=K, damping=0.0, max_force=50.0))


def _free(r: HapticRenderer, pose: np.ndarray, grip: float = 0.0) -> bool:
    """Whether a fresh look at ``pose`` finds the hand out of every surface."""
    probe = HapticRenderer(r.params)
    probe.set_objects(r.objects)
    return not probe.step(pose, grip, 0.0).contact


def test_free_space_gives_no_force_and_the_proxy_is_the_device(renderer: HapticRenderer) -> None:
    renderer.reset()
    pose = np.array([-0.25, -0.15, 0.30, 0.0, 0.0, 0.4])
    res = renderer.step(pose, 0.0, 0.0)
    assert not res.contact and res.queries == 1 and res.depth == 0.0
    np.testing.assert_array_equal(res.force, np.zeros(3))
    np.testing.assert_array_equal(res.proxy, pose)


def test_the_virtual_hand_stays_on_the_table_while_the_device_sinks(renderer: HapticRenderer) -> None:
    renderer.reset()
    proxies, forces = [], []
    for z in (0.004, -0.002, -0.010):
        pose = np.array([-0.25, -0.15, z, 0.0, 0.0, 0.0])
        res = renderer.step(pose, 0.0, 0.0)
        assert res.contact
        np.testing.assert_allclose(res.normal, [0, 0, 1], atol=1e-9)
        assert res.depth == pytest.approx(res.proxy[2] - z, abs=1e-12)
        np.testing.assert_allclose(res.force, [0.0, 0.0, K * res.depth], atol=1e-9)
        proxies.append(res.proxy)
        forces.append(res.force[2])
    assert np.ptp([p[2] for p in proxies]) < 1e-4  # on the surface, wherever the device is
    assert forces[0] < forces[1] < forces[2]
    assert 0.0 < proxies[0][2] < 0.01  # the open fingertips rest on the table a little above the tool point
    assert _free(renderer, proxies[-1] + np.array([0, 0, 2e-4, 0, 0, 0]))


def test_a_finger_against_the_box_is_pushed_out_sideways(renderer: HapticRenderer) -> None:
    renderer.step(np.array([0.0, 0.25, 0.2, 0.0, 0.0, 0.0]), 0.0, 0.0)  # from free space
    pose = np.array([0.0, 0.09, 0.03, 0.0, 0.0, 0.0])  # the thumb 1 cm inside the box's +y side
    res = renderer.step(pose, 0.0, 0.0)
    assert res.contact and res.force[1] > 0.9 * np.linalg.norm(res.force)
    assert abs(res.force[0]) < 1e-6
    assert _free(renderer, res.proxy + np.array([0, 2e-4, 2e-4, 0, 0, 0]))


def test_in_a_corner_both_surfaces_push(renderer: HapticRenderer) -> None:
    renderer.step(np.array([0.0, 0.25, 0.2, 0.0, 0.0, 0.0]), 0.0, 0.0)
    res = renderer.step(np.array([0.0, 0.09, -0.01, 0.0, 0.0, 0.0]), 0.0, 0.0)  # into the box and table
    assert res.contact and res.force[1] > 0.2 * res.force[2] > 0 and res.force[2] > 0
    assert _free(renderer, res.proxy + np.array([0, 2e-4, 2e-4, 0, 0, 0]))


def test_pushing_past_the_middle_of_the_box_does_not_pop_through() -> None:
    r = HapticRenderer(HapticParams(stiffness=K, damping=0.0, max_force=50.0))
    top = OBJECTS["box"].size[2] * 2  # 7 cm
    seen = []
    for z in np.arange(0.12, 0.02, -0.001):  # the finger row over the box's centre line, going down
        res = r.step(np.array([0.0, -0.065, z, 0.0, 0.0, 0.0]), 0.0, 0.0)
        if res.contact:
            seen.append(res)
    assert seen, "the fingertips never reached the box"
    assert all(s.normal[2] > 0.99 for s in seen)  # always pushed up, never out through the bottom
    assert all(s.proxy[2] > top for s in seen)
    assert seen[-1].depth > 0.05  # deeper than the box's half height


def test_a_device_that_jumps_through_the_box_leaves_the_hand_outside_until_reset() -> None:
    r = HapticRenderer(HapticParams(stiffness=K, damping=0.0, max_force=50.0))
    assert not r.step(np.array([0.0, 0.16, 0.03, 0.0, 0.0, 0.0]), 0.0, 0.0).contact
    side = r.step(np.array([0.0, 0.09, 0.03, 0.0, 0.0, 0.0]), 0.0, 0.001)  # the thumb into the +y side
    assert side.contact and side.normal[1] > 0.9
    past = np.array([0.0, 0.045, 0.03, 0.0, 0.0, 0.0])  # the thumb past the box's middle
    through = r.step(past, 0.0, 0.002)
    assert through.contact and through.normal[1] > 0.9 and through.proxy[1] > 0.1  # still outside +y
    r.reset()
    assert r.step(past, 0.0, 5.0).normal[1] < -0.5  # from scratch: out through the nearest side, -y


def test_damping_adds_force_when_pressing_in_and_never_pulls() -> None:
    r = HapticRenderer(HapticParams(stiffness=K, damping=50.0, max_force=50.0))
    pose = np.array([-0.25, -0.15, 0.0, 0.0, 0.0, 0.0])
    r.step(pose + np.array([0, 0, 0.002, 0, 0, 0]), 0.0, 0.000)
    pressing = r.step(pose, 0.0, 0.001)  # 2 mm deeper within 1 ms: 2 m/s into the table
    static = r.step(pose, 0.0, 0.002)
    leaving = r.step(pose + np.array([0, 0, 0.004, 0, 0, 0]), 0.0, 0.003)  # out at 4 m/s, still in contact
    assert pressing.force[2] > static.force[2] > 0
    assert static.force[2] == pytest.approx(K * static.depth)
    assert leaving.contact and leaving.force[2] == 0.0  # the damper would pull: clipped


def test_the_force_is_limited() -> None:
    r = HapticRenderer(HapticParams(stiffness=5000.0, damping=0.0, max_force=12.0))
    res = r.step(np.array([-0.25, -0.15, -0.05, 0.0, 0.0, 0.0]), 0.0, 0.0)
    assert np.linalg.norm(res.force) == pytest.approx(12.0)


def test_closing_on_the_box_is_a_grasp_not_a_wall(renderer: HapticRenderer) -> None:
    renderer.reset()
    goal = grasp_pose("box", OBJECTS["box"].default_pose)
    open_hand = renderer.step(goal, 0.0, 0.0)
    assert not open_hand.contact and open_hand.grasp_fingers == ()  # the open hand straddles the box
    closing = renderer.step(goal, 0.3, 0.0)
    assert not closing.contact and np.all(closing.force == 0.0)
    assert "thumb" in closing.grasp_fingers and len(closing.grasp_fingers) == 5
    assert goal[2] == pytest.approx(GRASP_CLEARANCE)


def test_objects_follow_set_objects() -> None:
    r = HapticRenderer(HapticParams(stiffness=K, damping=0.0))
    pose = np.array([0.2, 0.09, 0.03, 0.0, 0.0, 0.0])  # where the thumb would be inside a moved box
    assert not r.step(pose, 0.0, 0.0).contact
    r.set_objects({"box": [0.2, 0.0, 0.035, 0.0, 0.0, 0.0], "nonexistent": [0, 0, 0, 0, 0, 0]})
    assert r.step(pose, 0.0, 0.0).contact


def test_frame_lists_visible_geoms_with_the_hand_where_asked() -> None:
    r = HapticRenderer()
    hand = [0.1, 0.2, 0.3, 0.0, 0.0, 0.0]
    geoms = r.frame(hand, 0.0)
    parts = {g["part"] for g in geoms}
    assert {"table", "box", "cylinder", "cube1", "hand"} <= parts
    assert {g["type"] for g in geoms} >= {"plane", "box", "cylinder", "capsule"}
    hand_z = [g["pos"][2] for g in geoms if g["part"] == "hand"]
    assert min(hand_z) > 0.3 - 0.01 and max(hand_z) < 0.3 + 0.2
    moved = r.frame(None, 0.0, {"box": [0.3, -0.2, 0.035, 0.0, 0.0, 0.0]})
    assert not any(g["part"] == "hand" for g in moved)
    box = next(g for g in moved if g["part"] == "box")
    assert box["pos"][:2] == [0.3, -0.2]
    again = next(g for g in r.frame(None, 0.0) if g["part"] == "box")
    assert again["pos"][:2] == [0.0, 0.0]  # a display frame does not move the haptic scene


def test_latest_slot_keeps_only_the_newest() -> None:
    slot: LatestSlot[int] = LatestSlot()
    for i in range(5):
        slot.put(i)
    assert slot.get(0.0) == 4 and slot.overwritten == 4
    assert slot.get(0.01) is None
    got: list[int | None] = []
    t = threading.Thread(target=lambda: got.append(slot.get(10.0)))
    t.start()
    slot.put(9)
    t.join(10.0)
    assert got == [9]
    slot.close()
    assert slot.get(10.0) is None


def _world(seq: int, box_xy: tuple[float, float]) -> WorldState:
    return WorldState(seq=seq, objects={"box": np.array([box_xy[0], box_xy[1], 0.035, 0.0, 0.0, 0.0])})


def test_the_scene_follows_world_reports_but_not_while_recording() -> None:
    model = LocalModel()
    recorder = Recorder()
    service = HapticService(DeviceSettings(), model, recorder)
    assert not service.sync_world()  # nothing reported yet
    assert model.apply(_world(1, (0.1, 0.05)))
    assert service.sync_world()
    np.testing.assert_allclose(service.object_pose("box")[:2], [0.1, 0.05])
    assert service.snapshot()["world_seq"] == 1
    recorder.start("box", service.object_pose("box"))
    assert model.apply(_world(2, (0.2, 0.0)))
    assert not service.sync_world()  # the operator demonstrates against a world that holds still
    np.testing.assert_allclose(service.object_pose("box")[:2], [0.1, 0.05])
    recorder.cancel()
    assert service.sync_world()
    np.testing.assert_allclose(service.object_pose("box")[:2], [0.2, 0.0])
    np.testing.assert_allclose(service.renderer.objects["box"][:2], [0.2, 0.0])


def test_the_running_loop_takes_a_report_without_any_pose() -> None:
    from common.zenoh_config import ZenohSettings, free_loopback_endpoint, open_session

    model = LocalModel()
    session = open_session(ZenohSettings(listen=[free_loopback_endpoint()]))
    service = HapticService(DeviceSettings(), model, Recorder()).start(session)
    try:
        model.apply(_world(5, (-0.1, 0.1)))
        deadline = time.monotonic() + 10.0
        while service.snapshot()["world_seq"] != 5:
            assert time.monotonic() < deadline, "the loop never applied the report"
            time.sleep(0.02)
        np.testing.assert_allclose(service.snapshot()["objects"]["box"][:2], [-0.1, 0.1])
        assert service.snapshot()["world_age_s"] is not None
    finally:
        service.close()
        session.close()
