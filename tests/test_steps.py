"""Steps from a demonstration (input station): cut where the grip changes, reference objects from the
demonstration's geometry, timing after each grip change, encoding, and bad demonstrations refused with a
reason."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from common import codec
from common.messages import MAX_TASK_STEPS, JobRequest
from common.scene import OBJECTS, PADS, grasp_pose
from common.scripted_operator import Demonstration, TaskDemo, scripted_task_demo, split_demo
from input_station.demo_files import DemoFormatError, encode_job, from_arrays
from input_station.steps import TaskError, cut_steps, encode_task, grip_changes, task_kind_of


@pytest.fixture(scope="module")
def tower() -> TaskDemo:
    return scripted_task_demo("tower")


@pytest.fixture(scope="module")
def place() -> TaskDemo:
    return scripted_task_demo("place")


def test_grip_changes_are_found_with_their_ramps() -> None:
    g = np.concatenate([np.zeros(10), np.linspace(0, 1, 11), np.ones(10), np.linspace(1, 0, 6), np.zeros(5)])
    changes = grip_changes(g)
    assert [(c.kind, c.start, c.end) for c in changes] == [("close", 10, 20), ("open", 31, 36)]
    trembling = g + 0.05 * np.sin(np.arange(g.size) * 2.7) * (g > 0.5)  # a shaky closed hand: no extra change
    assert [c.kind for c in grip_changes(np.clip(trembling, 0, 1))] == ["close", "open"]


def test_a_grasp_demonstration_is_one_step_cut_as_split_demo_cuts_it() -> None:
    demo = scripted_task_demo("grasp", target="cylinder")
    (step,) = cut_steps(demo.demo, demo.poses)
    reach, timing = split_demo(demo.demo)
    assert step.kind == "grasp" and step.obj == step.reference == "cylinder"
    np.testing.assert_array_equal(step.poses, reach.poses)
    np.testing.assert_array_equal(step.times, reach.times)
    for name, value in vars(step.timing.to_grasp()).items():
        assert value == pytest.approx(getattr(timing, name), abs=1e-12), name
    single = encode_job(demo.demo, "cylinder", demo.poses["cylinder"], job_id=None, created_at=1.0)
    task = encode_task(demo.demo, demo.poses, created_at=1.0, job_id=single.job_id)
    assert task.then == () and task.task_kind == "grasp"
    assert task.dmp == single.dmp and task.grasp == single.grasp and task == single


def test_a_tower_is_four_steps_with_their_reference_objects(tower: TaskDemo) -> None:
    steps = cut_steps(tower.demo, tower.poses)
    assert task_kind_of(steps) == "tower"
    assert [(s.kind, s.obj, s.reference) for s in steps] == [
        ("grasp", "cube2", "cube2"),
        ("place", "cube2", "cube1"),
        ("grasp", "cube3", "cube3"),
        ("place", "cube3", "cube2"),
    ]
    np.testing.assert_array_equal(steps[0].reference_pose, OBJECTS["cube2"].default_pose)
    np.testing.assert_array_equal(steps[1].reference_pose, OBJECTS["cube1"].default_pose)
    # The last place's support is cube A where the first place left it: on cube B.
    np.testing.assert_allclose(steps[3].reference_pose, tower.after["cube2"], atol=1e-3)
    assert steps[3].reference_pose[2] == pytest.approx(0.075)
    # Each grasp step ends where the hand starts to close, over its object.
    np.testing.assert_allclose(
        steps[0].poses[-1], grasp_pose("cube2", OBJECTS["cube2"].default_pose), atol=1e-9
    )
    # A step begins where the step before it finished rising (the lift, the withdrawal).
    for before, after in itertools.pairwise(steps):
        assert after.poses[0, 2] == pytest.approx(before.poses[-1, 2] + before.timing.rise_height, abs=5e-3)
    for s in steps:
        assert s.times[0] == 0.0 and s.poses.shape == (s.times.shape[0], 6)
    # Places start to withdraw while the hand opens; grasps lift after closing.
    grasp, put = steps[0].timing, steps[1].timing
    assert grasp.rise_delay >= grasp.grip_duration and put.rise_delay < put.grip_duration
    assert put.rise_height == pytest.approx(0.10, abs=2e-3)


def test_a_place_on_the_pad_encodes_and_round_trips(place: TaskDemo) -> None:
    request = encode_task(place.demo, place.poses, n_basis=30)
    assert request.task_kind == "place" and request.object_name == "cube1"
    (put,) = request.then
    assert put.kind == "place" and put.reference == "pad"
    np.testing.assert_array_equal(put.reference_pose, PADS["pad"].default_pose)
    assert put.dmp.weights.shape == (6, 30)
    assert codec.decode(codec.encode(request), expect=JobRequest) == request


def test_a_device_stream_with_tremor_and_jitter_cuts_the_same(tower: TaskDemo) -> None:
    rng = np.random.default_rng(3)
    shaky = scripted_task_demo("tower", rate=500.0, tremor=0.001, rng=rng)
    t = shaky.demo.times + rng.uniform(0.0, 0.0015, shaky.demo.times.shape)  # a stream's uneven stamps
    t = np.maximum.accumulate(t) + np.arange(t.size) * 1e-9
    stream = from_arrays(t, shaky.demo.poses, shaky.demo.grip)
    steps = cut_steps(stream, shaky.poses)
    assert [(s.kind, s.reference) for s in steps] == [
        (s.kind, s.reference) for s in cut_steps(tower.demo, tower.poses)
    ]
    request = encode_task(stream, shaky.poses)
    assert request.task_kind == "tower" and len(request.then) == 3


def _demo(grip: np.ndarray, poses: np.ndarray | None = None) -> Demonstration:
    n = grip.shape[0]
    p = np.tile(np.array([0.0, 0.0, 0.2, 0.0, 0.0, 0.0]), (n, 1)) if poses is None else poses
    return Demonstration(times=np.arange(n) * 0.01, poses=p, grip=grip)


def test_bad_demonstrations_are_refused_with_a_reason(tower: TaskDemo, place: TaskDemo) -> None:
    with pytest.raises(TaskError) as info:
        cut_steps(_demo(np.zeros(100)), tower.poses)
    assert info.value.reason == "no_grip_change" and "never closes or opens" in str(info.value)

    opening = np.concatenate([np.ones(50), np.linspace(1, 0, 20), np.zeros(50)])
    with pytest.raises(TaskError) as info:
        cut_steps(_demo(opening), tower.poses)
    assert info.value.reason == "open_before_close"

    toggles = np.tile(np.concatenate([np.zeros(30), np.ones(30)]), MAX_TASK_STEPS // 2 + 1)
    with pytest.raises(TaskError) as info:
        cut_steps(_demo(toggles), tower.poses)
    assert info.value.reason == "too_many_steps" and f"at most {MAX_TASK_STEPS}" in str(info.value)

    # The hand closes where no object stands (the cubes are somewhere else now).
    elsewhere = {n: p + np.array([0.0, 0.2, 0.0, 0.0, 0.0, 0.0]) for n, p in tower.poses.items()}
    with pytest.raises(TaskError) as info:
        cut_steps(tower.demo, elsewhere)
    assert info.value.reason == "unknown_reference" and "step 1 (grasp)" in str(info.value)

    # The cube is put down on the bare table (no pad in the scene).
    with pytest.raises(TaskError) as info:
        cut_steps(place.demo, {"cube1": place.poses["cube1"]})
    assert info.value.reason == "unknown_reference" and "step 2 (place)" in str(info.value)

    # A grasp that never lifts.
    flat = tower.demo.poses.copy()
    flat[:, 2] = np.minimum(flat[:, 2], flat[200, 2])
    with pytest.raises(TaskError) as info:
        cut_steps(Demonstration(times=tower.demo.times, poses=flat, grip=tower.demo.grip), tower.poses)
    assert info.value.reason == "no_rise"

    with pytest.raises(TaskError) as info:
        encode_task(place.demo, place.poses, task_kind="tower")
    assert info.value.reason == "task_mismatch" and "is a place task, not a tower" in str(info.value)

    # A scene body the vocabulary does not know.
    with pytest.raises(TaskError) as info:
        cut_steps(place.demo, {**place.poses, "cube9": np.zeros(6)})
    assert info.value.reason == "unknown_reference"
    assert issubclass(TaskError, DemoFormatError)  # the input API answers 422 for both


def test_three_steps_make_no_task(tower: TaskDemo) -> None:
    """Grasp, place, grasp: every step is fine, but no registered task has these steps."""
    cut = np.flatnonzero(tower.demo.times >= tower.demo.times[1000])[0]  # after the second close and lift
    demo = Demonstration(
        times=tower.demo.times[:cut], poses=tower.demo.poses[:cut], grip=tower.demo.grip[:cut]
    )
    steps = cut_steps(demo, tower.poses)
    assert [s.kind for s in steps] == ["grasp", "place", "grasp"]
    with pytest.raises(TaskError) as info:
        encode_task(demo, tower.poses)
    assert info.value.reason == "task_mismatch"
