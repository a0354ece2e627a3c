"""Batched grasp roll-outs: native equals the Python loop, inputs are validated, outcomes are honest."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from common import dmp
from common.cost import TABLE_FORCE_LIMIT
from common.scene import Scene, build_scene
from common.scripted_operator import scripted_demo, split_demo
from common.sim import (
    LIFT_SUCCESS,
    GraspSimulator,
    GraspTiming,
    build_episode,
    evaluate,
    finger_contacts,
    onset_times,
    simulate_reference,
)

BoxSetup = tuple[Scene, dmp.Dmp, GraspTiming]


@pytest.fixture(scope="module")
def box() -> BoxSetup:
    """The box scene, a DMP of the scripted box demonstration and its grasp timing."""
    scene = build_scene("box")
    reach, timing = split_demo(scripted_demo("box", scene.target_pose))
    return scene, dmp.fit(reach.times, reach.poses), timing


@pytest.fixture(scope="module")
def simulator(box: BoxSetup) -> Iterator[GraspSimulator]:
    with GraspSimulator(box[0], nthread=2) as sim:
        yield sim


def _batch(policy: dmp.Dmp, b: int) -> np.ndarray:
    return np.repeat(policy.rollout()[1][None], b, axis=0)


def test_timing_defaults_make_a_four_second_rollout(box: BoxSetup) -> None:
    scene, policy, _ = box
    timing = GraspTiming()
    assert timing.duration == pytest.approx(2.0)
    episode = build_episode(scene, _batch(policy, 1), policy.dt, timing)
    assert episode.nstep * scene.model.opt.timestep == pytest.approx(4.0)
    assert episode.close_step == round(policy.duration / scene.model.opt.timestep)
    grip = episode.control[0, :, 0]
    assert grip[episode.close_step - 1] == pytest.approx(scene.grip_to_ctrl(0.0)[0])
    assert grip[-1] == pytest.approx(scene.grip_to_ctrl(1.0)[0])
    z = episode.control[0, :, scene.nu + 2]
    assert z[-1] - z[episode.close_step] == pytest.approx(timing.lift_height)


def test_native_batch_equals_the_python_loop(box: BoxSetup, simulator: GraspSimulator) -> None:
    """Bit for bit, with per-roll-out object poses, on two threads."""
    scene, policy, timing = box
    objects = np.repeat(scene.target_pose[None], 3, axis=0)
    objects[1, :2] += [0.02, -0.01]
    objects[2, 5] += 0.3
    trajectories = _batch(policy, 3)
    trajectories[2, :, 0] += np.linspace(0.0, 0.01, trajectories.shape[1])
    episode = build_episode(scene, trajectories, policy.dt, timing, objects)
    native, native_states = simulator.rollout(episode, with_states=True)
    python, python_states = simulate_reference(scene, episode, with_states=True)
    np.testing.assert_array_equal(native, python)
    np.testing.assert_array_equal(native_states, python_states)
    # the object poses really were per roll-out
    pos = scene.object_pos_adr
    assert np.allclose(native[:, 0, pos : pos + 2], objects[:, :2], atol=1e-4)
    assert not np.array_equal(native[0], native[1])


def test_simulator_is_reusable_and_refuses_use_after_close(box: BoxSetup) -> None:
    scene, policy, timing = box
    trajectories = _batch(policy, 2)
    sim = GraspSimulator(scene, nthread=1)
    first = sim.run(trajectories, policy.dt, timing)
    second = sim.run(trajectories, policy.dt, timing)
    np.testing.assert_array_equal(first.lift, second.lift)
    np.testing.assert_array_equal(first.fingers, second.fingers)
    sim.close()
    with pytest.raises(RuntimeError, match="closed"):
        sim.run(trajectories, policy.dt, timing)
    with pytest.raises(ValueError, match="nthread"):
        GraspSimulator(scene, nthread=0)
    with GraspSimulator.build("cylinder", objects=["cylinder"]) as alone:
        assert alone.scene.target == "cylinder" and alone.scene.objects == ("cylinder",)


def test_demonstrated_grasp_lifts_the_box_with_every_finger(box: BoxSetup, simulator: GraspSimulator) -> None:
    _, policy, timing = box
    r = simulator.run(_batch(policy, 1), policy.dt, timing)
    assert r.success[0] and r.fingers[0] == 5 and r.fingers_end[0] == 5
    assert r.lift[0] >= timing.lift_height - 0.01
    assert r.max_table_force[0] <= TABLE_FORCE_LIMIT
    assert r.displacement[0] < 0.03


@pytest.mark.parametrize(
    ("bad", "match"),
    [
        (np.zeros((10, 6)), r"\(B, N, 6\)"),
        (np.zeros((2, 10, 5)), r"\(B, N, 6\)"),
        (np.zeros((2, 1, 6)), r"N ≥ 2"),
        (np.full((2, 10, 6), np.nan), "NaN or infinite"),
    ],
)
def test_bad_trajectories_are_refused(simulator: GraspSimulator, bad: np.ndarray, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        simulator.run(bad, 0.01)


def test_bad_values_name_the_problem(box: BoxSetup, simulator: GraspSimulator) -> None:
    _, policy, timing = box
    traj = _batch(policy, 2)
    inf = traj.copy()
    inf[1, 7, 3] = np.inf
    with pytest.raises(ValueError, match="roll-out 1, step 7"):
        simulator.run(inf, policy.dt, timing)
    far = traj.copy()
    far[0, 3, 1] = 40.0
    with pytest.raises(ValueError, match=r"leave the scene.*roll-out 0, step 3"):
        simulator.run(far, policy.dt, timing)
    for dt in (0.0, -0.01, np.nan):
        with pytest.raises(ValueError, match="dt must be"):
            simulator.run(traj, dt, timing)
    with pytest.raises(ValueError, match=r"object_poses must have shape \(2, 6\)"):
        simulator.run(traj, policy.dt, timing, np.zeros((3, 6)))
    with pytest.raises(ValueError, match="object_poses contain NaN"):
        simulator.run(traj, policy.dt, timing, np.full((2, 6), np.nan))
    with pytest.raises(ValueError, match="close_duration must be positive"):
        GraspTiming(close_duration=0.0)
    with pytest.raises(ValueError, match="lift_height must not be negative"):
        GraspTiming(lift_height=-0.1)
    with pytest.raises(ValueError, match="hold_duration must be a finite"):
        GraspTiming(hold_duration=float("nan"))


def test_pressing_into_the_table_is_never_a_success(box: BoxSetup, simulator: GraspSimulator) -> None:
    """A goal driven into the table still lifts the box, but the contact force voids the grasp."""
    _, policy, timing = box
    drops = np.array([0.0, 0.03, 0.05])
    goals = np.repeat(policy.goal[None], 3, axis=0)
    goals[:, 2] -= drops
    trajectories = policy.rollout_batch(np.repeat(policy.weights[None], 3, axis=0), goals)
    r = simulator.run(trajectories, policy.dt, timing)
    assert r.success[0]
    assert np.all(r.max_table_force[1:] > TABLE_FORCE_LIMIT)
    assert np.all(r.lift[1:] >= LIFT_SUCCESS) and np.all(r.contacts_end[1:, 0])  # lifted and held …
    assert not np.any(r.success[1:])  # … but not valid
    assert np.all(r.max_table_force[r.success] <= TABLE_FORCE_LIMIT)


def test_a_missed_object_is_a_failure(box: BoxSetup, simulator: GraspSimulator) -> None:
    scene, policy, timing = box
    far = scene.target_pose
    far[1] += 0.15  # the object stands 15 cm beside the grasp
    r = simulator.run(_batch(policy, 1), policy.dt, timing, far[None])
    assert not r.success[0] and r.fingers[0] == 0 and abs(r.lift[0]) < 0.005


def test_evaluate_reads_the_sensors(box: BoxSetup) -> None:
    scene, _, _ = box
    n = 20
    data = np.zeros((2, n, scene.model.nsensordata))
    pos = scene.object_pos_adr
    data[:, :, pos + 2] = np.linspace(0.035, 0.1, n)
    data[0, 10:, scene.finger_contact_adr[[0, 1, 2]]] = 1.0  # thumb, index, middle from step 10
    data[1, 12, scene.finger_contact_adr] = 2.0  # all five, but only at step 12
    data[1, 5, scene.table_force_adr : scene.table_force_adr + 3] = [3.0, 0.0, 4.0]
    r = evaluate(scene, data, close_step=8)
    assert r.fingers.tolist() == [3, 5]
    assert r.fingers_end.tolist() == [3, 0]
    assert r.success.tolist() == [True, False]
    assert r.max_table_force.tolist() == [0.0, 5.0]
    assert r.lift == pytest.approx([0.065, 0.065])
    assert r.row(0)["contacts_end"] == {
        "thumb": True,
        "index": True,
        "middle": True,
        "ring": False,
        "little": False,
    }


def test_evaluate_reports_each_fingers_contact_onset_and_the_hand_at_first_contact(box: BoxSetup) -> None:
    scene, _, _ = box
    n = 20
    data = np.zeros((3, n, scene.model.nsensordata))
    hand = scene.hand_pos_adr
    data[:, :, hand] = np.arange(n) * 0.01  # the hand's x says which step it is
    data[:, :, hand + 2] = 0.3
    data[:, -1, scene.object_quat_adr] = 1.0
    data[0, 10:, scene.finger_contact_adr[[0, 2]]] = 1.0  # thumb and middle from step 10 on
    data[0, 14:16, scene.finger_contact_adr[4]] = 1.0  # the little finger briefly, at steps 14-15
    data[1, 7, scene.finger_contact_adr[1]] = 3.0  # the index alone, at step 7 only
    r = evaluate(scene, data, close_step=8)  # roll-out 2 never touches the object
    assert r.contact_onset.tolist() == [[10, -1, 10, -1, 14], [-1, 7, -1, -1, -1], [-1] * 5]
    assert r.contact_hand[:, 0] == pytest.approx([0.10, 0.07, 0.0])  # at the first contact (none: step 0)
    assert r.contact_hand[:, 2] == pytest.approx([0.3] * 3)
    assert r.object_end_quat.tolist() == [[1.0, 0.0, 0.0, 0.0]] * 3
    times = onset_times(r.contact_onset[0], 0.002)
    assert times[:3] == pytest.approx([0.022, np.inf, 0.022]) and times[4] == pytest.approx(0.030)


def test_a_real_rollouts_onsets_are_where_its_contact_sensors_first_fire(
    box: BoxSetup, simulator: GraspSimulator
) -> None:
    """The box 3 cm towards the thumb: the thumb lands on it during the descent, the fingers only when the
    hand closes; the reduced onsets and hand position agree with the raw per-step sensor data."""
    scene, policy, timing = box
    objects = np.repeat(scene.target_pose[None], 2, axis=0)
    objects[1, 1] -= 0.03
    episode = build_episode(scene, _batch(policy, 2), policy.dt, timing, objects)
    sensordata, _ = simulator.rollout(episode)
    r = evaluate(scene, sensordata, episode.close_step)
    contacts = finger_contacts(scene, sensordata)
    for b in range(2):
        for f in range(5):
            fired = np.flatnonzero(contacts[b, :, f])
            assert r.contact_onset[b, f] == (fired[0] if fired.size else -1)
        first = min(k for k in r.contact_onset[b] if k >= 0)
        assert np.array_equal(
            r.contact_hand[b], sensordata[b, first, scene.hand_pos_adr : scene.hand_pos_adr + 3]
        )
    assert r.contact_onset[1, 0] < episode.close_step < r.contact_onset[1, 1:].min()  # thumb first
    assert np.all(r.contact_onset[0] >= episode.close_step)  # at the demonstrated pose: only when closing
    assert np.allclose(np.linalg.norm(r.object_end_quat, axis=1), 1.0)
