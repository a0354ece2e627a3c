"""Tasks of several steps in simulation: native roll-outs of a step from a mid-task state, state carried
from step to step, a grasp step equal to the single-grasp simulator, and success per step with its
measured quantities."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator

import mujoco
import numpy as np
import pytest

from common import dmp, frames
from common.scene import OBJECTS, PADS, Scene
from common.scripted_operator import scripted_task_demo
from common.sequence import (
    PLACE_TOLERANCE,
    TILT_LIMIT,
    Step,
    StepTiming,
    TaskWorld,
    placement,
    placements_hold,
    step_commands,
    tilt_of,
)
from common.sim import CONTROL_SPEC, GraspSimulator, GraspTiming, commanded_poses
from input_station.steps import DemoStep, cut_steps

PlaceDemo = tuple[dict[str, np.ndarray], list[DemoStep]]


@pytest.fixture(scope="module")
def place_demo() -> PlaceDemo:
    demo = scripted_task_demo("place")
    return dict(demo.poses), cut_steps(demo.demo, demo.poses)


@pytest.fixture(scope="module")
def world() -> Iterator[TaskWorld]:
    with TaskWorld(["cube1"], ["pad"], nthread=2) as w:
        yield w


def _decoded(step: DemoStep, reference_pose: np.ndarray, hand: np.ndarray) -> tuple[np.ndarray, float]:
    policy = dmp.fit(step.times, step.poses)
    start, goal = policy.retarget(step.reference_pose, reference_pose, start=hand)
    return policy.rollout(start=start, goal=goal)[1], policy.dt


def _as_step(s: DemoStep) -> Step:
    return Step(s.kind, s.obj, s.timing, s.reference if s.kind == "place" else None)


def _python_rollout(world: TaskWorld, step: Step, control: np.ndarray, state: np.ndarray) -> np.ndarray:
    """The reference: the same controls from the same state in a plain ``mj_step`` loop."""
    scene = world.scene(step.obj)
    m = scene.model
    d = mujoco.MjData(m)
    mujoco.mj_setState(m, d, state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    out = np.empty((control.shape[0], m.nsensordata))
    for t in range(control.shape[0]):
        mujoco.mj_setState(m, d, control[t], CONTROL_SPEC)
        mujoco.mj_step(m, d)
        out[t] = d.sensordata
    return out


def test_the_state_after_a_step_is_the_start_of_the_next(world: TaskWorld, place_demo: PlaceDemo) -> None:
    poses, (grasp, put) = place_demo
    state0 = world.initial_state(None, poses)
    traj, dt = _decoded(grasp, poses["cube1"], scripted_task_demo("place").demo.poses[0])
    first = world.run(_as_step(grasp), traj[None], dt, state0, keep_states=True)
    assert first.success[0] and first.final_states is not None
    held = world.body_poses(first.final_states[0])["cube1"]
    assert held[2] > OBJECTS["cube1"].rest_height + 0.1  # the carried cube is in the lifted hand
    traj2, dt2 = _decoded(put, poses["pad"], first.end_poses[0])
    np.testing.assert_allclose(traj2[0], first.end_poses[0], atol=1e-12)  # the next step starts there
    episode = world.episode(_as_step(put), traj2[None], dt2, first.final_states[0])
    native, _ = world.rollout(episode)
    reference = _python_rollout(world, episode.step, episode.control[0], first.final_states[0])
    np.testing.assert_array_equal(native[0], reference)  # native from a mid-task state = the Python loop
    second = world.run(_as_step(put), traj2[None], dt2, first.final_states[0], keep_states=True)
    assert second.success[0] and second.row(0)["placement_error"] < PLACE_TOLERANCE
    assert second.final_states is not None
    end = world.body_poses(second.final_states[0])
    ok, (measure,) = placements_hold(end, [("cube1", "pad")])
    assert ok and measure["placement_error"] == pytest.approx(second.row(0)["placement_error"], abs=1e-3)


def test_a_grasp_step_is_the_single_grasp_simulator_exactly(world: TaskWorld, place_demo: PlaceDemo) -> None:
    poses, (grasp, _) = place_demo
    timing = GraspTiming()
    traj = np.repeat(grasp.poses[None], 3, axis=0)
    traj[1, :, 0] += 0.01 * np.linspace(0, 1, traj.shape[1])  # three different reaches
    traj[2, :, 1] -= 0.03 * np.linspace(0, 1, traj.shape[1])
    dt = float(grasp.times[1])
    step_poses, grips, n_reach, _ = step_commands(traj, dt, "grasp", StepTiming.from_grasp(timing))
    sim_poses, sim_grips, sim_reach = commanded_poses(traj, dt, timing)
    np.testing.assert_array_equal(step_poses, sim_poses)
    np.testing.assert_array_equal(grips, sim_grips)
    assert n_reach == sim_reach
    with GraspSimulator.build("cube1", objects=["cube1"], object_poses={}) as sim:
        single = sim.run(traj, dt, timing, np.repeat(poses["cube1"][None], 3, axis=0))
    with TaskWorld(["cube1"]) as alone:  # same bodies as the grasp scene (no pad): same physics
        step = alone.run(
            Step("grasp", "cube1", StepTiming.from_grasp(timing)),
            traj,
            dt,
            alone.initial_state(traj[0, 0], {"cube1": poses["cube1"]}),
        )
    assert step.grasp is not None
    for name in ("fingers", "fingers_end", "success", "lift", "max_table_force"):
        np.testing.assert_array_equal(getattr(step.grasp, name), getattr(single, name), err_msg=name)


def test_a_place_is_judged_on_its_support_with_its_measures(world: TaskWorld, place_demo: PlaceDemo) -> None:
    poses, (grasp, put) = place_demo
    state0 = world.initial_state(None, poses)
    traj, dt = _decoded(grasp, poses["cube1"], scripted_task_demo("place").demo.poses[0])
    first = world.run(_as_step(grasp), traj[None], dt, state0, keep_states=True)
    assert first.final_states is not None
    start = first.final_states[0]
    traj2, dt2 = _decoded(put, poses["pad"], first.end_poses[0])
    batch = np.repeat(traj2[None], 3, axis=0)
    ramp = np.clip(np.linspace(-0.5, 1.5, traj2.shape[0]), 0, 1)[:, None]
    batch[1, :, :2] += ramp * [0.035, 0.0]  # 3.5 cm off along x: lands on the pad, off its centre
    batch[2, :, :2] += ramp * [0.0, 0.09]  # 9 cm off: misses the pad and lands on the table
    out = world.run(_as_step(put), batch, dt2, start)
    rows = [out.row(i) for i in range(3)]
    assert rows[0]["success"] and rows[0]["placement_error"] < PLACE_TOLERANCE and rows[0]["on_support"] == 1
    assert not rows[1]["success"] and rows[1]["placement_error"] > PLACE_TOLERANCE
    assert rows[1]["on_support"] == 1.0 and rows[1]["dropped"] == 0.0
    assert not rows[2]["success"] and rows[2]["on_support"] == 0.0 and rows[2]["height_error"] < -0.003
    for r in rows:
        assert r["released"] == 1.0 and set(r) >= {
            "tilt",
            "drift",
            "support_shift",
            "support_tilt",
            "knocked",
        }
    # A place from a state where nothing is held: the object was dropped.
    empty = world.run(_as_step(put), traj2[None], dt2, state0)
    assert not empty.success[0] and empty.row(0)["dropped"] == 1.0


def test_a_place_waits_its_dwell_before_it_is_judged() -> None:
    timing = StepTiming(
        grip_duration=0.8, rise_delay=0.2, rise_height=0.1, rise_duration=0.6, settle_duration=0.0
    )
    step = Step("place", "cube1", timing, "pad", dwell=1.5)
    assert step.run_timing.settle_duration == 1.5 and step.run_timing.duration == pytest.approx(2.3)
    change, rise, risen = timing.profiles(0.002)
    assert (
        risen == 400
        and change[99] == pytest.approx(0.25)
        and rise[99] == 0.0
        and rise[-1] == pytest.approx(0.1)
    )
    poses, grips, n_reach, _ = step_commands(
        np.tile([0.0, 0.0, 0.1, 0.0, 0.0, 0.0], (1, 11, 1)), 0.1, "place", timing
    )
    assert np.all(grips[:n_reach] == 1.0) and grips[-1] == 0.0 and poses[0, -1, 2] == pytest.approx(0.2)


def test_tilt_and_placement_are_measured_in_the_world_frame() -> None:
    q = frames.euler_to_quat(np.array([[0.0, 0.0, 0.3], [math.pi / 2, 0, 0], [0.3, 0, 0], [0.0, 0.15, 0.0]]))
    cube = tilt_of("cube1", q)
    assert cube[0] == pytest.approx(0.0, abs=1e-9) and cube[1] == pytest.approx(
        0.0, abs=1e-9
    )  # any face down
    assert cube[2] == pytest.approx(0.3) and cube[2] > TILT_LIMIT  # 17°: tilted
    assert cube[3] == pytest.approx(0.15) and cube[3] < TILT_LIMIT  # 8.6°: upright enough
    assert tilt_of("box", q)[1] == pytest.approx(math.pi / 2)  # a box on its side is not upright
    pad = PADS["pad"].default_pose
    e_xy, e_z, tilt = placement(
        "cube1",
        [[0.01, -0.3, 0.029]],
        frames.euler_to_quat(np.zeros(3))[None],
        "pad",
        [pad[:3]],
        [[1, 0, 0, 0]],
    )
    assert (
        e_xy[0] == pytest.approx(0.01) and e_z[0] == pytest.approx(0.029 - 0.004 - 0.025) and tilt[0] == 0.0
    )
    on_cube = {
        "cube1": OBJECTS["cube1"].default_pose,
        "cube2": OBJECTS["cube1"].default_pose + np.array([0.02, 0, 0.05, 0, 0, 0]),
    }
    ok, (m,) = placements_hold(on_cube, [("cube2", "cube1")])
    assert not ok and m["placement_error"] == pytest.approx(0.02) and m["height_error"] == pytest.approx(0.0)


def test_bodies_are_moved_per_roll_out(world: TaskWorld) -> None:
    state = world.initial_state()
    moved = world.moved(
        np.repeat(state[None], 2, axis=0), "pad", [[0.1, -0.2, 0.002, 0, 0, 0.5], PADS["pad"].default_pose]
    )
    assert np.allclose(world.body_poses(moved[0])["pad"], [0.1, -0.2, 0.002, 0, 0, 0.5])
    np.testing.assert_array_equal(moved[1], state)
    with pytest.raises(ValueError, match="not one of this world's bodies"):
        world.initial_state(None, {"cube3": OBJECTS["cube3"].default_pose})
    with pytest.raises(ValueError, match="names a body this world does not hold"):
        world.episode(Step("place", "cube1", StepTiming(), "cube2"), np.zeros((1, 5, 6)), 0.01, state)


def _stack_record(scene: Scene, n: int = 12) -> np.ndarray:
    """Recorded sensor data of one place of cube2 on cube1 that meets every criterion: held by the thumb
    and a finger until the hand opens, no finger on it at the end, resting centred and upright on cube1's
    top, not moving after the withdrawal, cube1 unmoved, no table force."""
    data = np.zeros((1, n, scene.model.nsensordata))
    cube1 = OBJECTS["cube1"].default_pose[:3]
    for name, pos in (("cube1", cube1), ("cube2", cube1 + np.array([0.0, 0.0, 0.05]))):
        a, q = scene.body_pos_adr[name], scene.body_quat_adr[name]
        data[0, :, a : a + 3] = pos
        data[0, :, q : q + 4] = [1.0, 0.0, 0.0, 0.0]
    contact = scene.finger_contact_adr
    data[0, : n // 3 + 1, contact[0]] = 1.0  # the thumb ...
    data[0, : n // 3 + 1, contact[1]] = 1.0  # ... and a finger, until the hand opens
    return data


def test_a_place_succeeds_only_when_every_criterion_holds() -> None:
    """Each of ``docs/algorithms.md``'s conditions for a place, broken alone on recorded sensor data, fails
    the
    place and shows in its own measured quantity."""
    from common.sequence import _judge_place

    with TaskWorld(["cube1", "cube2"]) as w:
        scene = w.scene("cube2")
    step = Step("place", "cube2", StepTiming(), "cube1")
    n = 12
    marks = (n // 3, 2 * n // 3)  # the last sample before the hand opens; the one when it has withdrawn
    pos2, quat2 = scene.body_pos_adr["cube2"], scene.body_quat_adr["cube2"]
    pos1 = scene.body_pos_adr["cube1"]

    def judged(edit: Callable[[np.ndarray], None] | None = None) -> tuple[bool, dict[str, float]]:
        data = _stack_record(scene, n)
        if edit is not None:
            edit(data)
        ok, metrics = _judge_place(scene, step, data, marks)
        return bool(ok[0]), {k: float(v[0]) for k, v in metrics.items()}

    ok, m = judged()
    assert ok and m["placement_error"] == pytest.approx(0.0, abs=1e-9) and m["on_support"] == 1.0

    def off_centre(d: np.ndarray) -> None:
        d[0, :, pos2] += 0.02  # 2 cm off the top centre, still on the cube's top face

    def tilted(d: np.ndarray) -> None:
        d[0, marks[1] :, quat2 : quat2 + 4] = frames.euler_to_quat(np.array([math.radians(20), 0.0, 0.0]))

    def moving(d: np.ndarray) -> None:
        d[0, marks[1] : -1, pos2] -= 0.01  # still sliding after the withdrawal: ends centred, 1 cm later

    def knocked(d: np.ndarray) -> None:
        d[0, 1:, pos1] += 0.03  # the support pushed 3 cm (the cube on it goes along)
        d[0, 1:, pos2] += 0.03

    def dropped(d: np.ndarray) -> None:
        d[0, :, scene.finger_contact_adr[1:]] = 0.0  # only the thumb touched it: it was not held

    def not_released(d: np.ndarray) -> None:
        d[0, -1, scene.finger_contact_adr[2]] = 1.0  # a finger still on it at the end

    def hovering(d: np.ndarray) -> None:
        d[0, :, pos2 + 2] += 0.02  # 2 cm above cube1's top: not resting on it

    def pressing(d: np.ndarray) -> None:
        d[0, 3, scene.table_force_adr] = 1e3  # the hand pressed the table

    for edit, measure, bad in (
        (off_centre, "placement_error", PLACE_TOLERANCE),
        (tilted, "tilt", TILT_LIMIT),
        (moving, "drift", 0.005),
        (knocked, "knocked", 0.5),
        (dropped, "dropped", 0.5),
        (not_released, "released", None),
        (hovering, "on_support", None),
        (pressing, "max_table_force", 100.0),
    ):
        ok, m = judged(edit)
        assert not ok, edit.__name__
        if bad is None:
            assert m[measure] == 0.0, (edit.__name__, m)
        else:
            assert m[measure] > bad, (edit.__name__, m)
