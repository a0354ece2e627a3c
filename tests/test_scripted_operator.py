"""The scripted operator: the shape of its demonstration, the split into reach and grasp, tremor."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest

import common.scripted_operator as operator_module
from common.scene import DEFAULT_HAND_POSE, GRASP_CLEARANCE, OBJECTS, grasp_pose
from common.scripted_operator import OperatorTiming, scripted_demo, split_demo
from common.sim import GraspTiming

BOX = OBJECTS["box"].default_pose


def test_demonstration_approaches_descends_closes_and_lifts() -> None:
    demo = scripted_demo("box", BOX)
    t, p, g = demo.times, demo.poses, demo.grip
    assert t.shape == (401,) and p.shape == (401, 6) and g.shape == (401,)
    assert np.allclose(np.diff(t), 0.01) and demo.duration == pytest.approx(4.0)
    assert np.allclose(p[0], DEFAULT_HAND_POSE)
    goal = grasp_pose("box", BOX)
    i_pre, i_goal, i_closed = 150, 200, 260
    assert np.allclose(p[i_pre], goal + np.array([0, 0, 0.10, 0, 0, 0]))  # 10 cm above the grasp
    assert np.allclose(p[i_pre:i_goal, :2], goal[:2])  # a vertical descent
    assert np.allclose(p[i_goal], goal) and goal[2] == pytest.approx(GRASP_CLEARANCE)
    assert np.all(g[: i_goal + 1] == 0.0) and g[i_closed] == pytest.approx(1.0)
    assert np.all(np.diff(g) >= 0) and np.all((g >= 0) & (g <= 1))
    assert p[-1, 2] == pytest.approx(goal[2] + 0.10) and np.allclose(p[-1, :2], goal[:2])
    assert np.all(np.linalg.norm(np.diff(p[:, :3], axis=0), axis=1) < 0.01)  # smooth: < 1 m/s


def test_demonstration_turns_to_the_object_yaw() -> None:
    turned = BOX + np.array([0.05, 0.1, 0.0, 0.0, 0.0, 0.7])
    demo = scripted_demo("box", turned, rate=200.0)
    assert np.allclose(np.diff(demo.times), 0.005)
    assert demo.poses[400, 5] == pytest.approx(0.7)
    assert np.allclose(demo.poses[400, :2], turned[:2])


def test_split_gives_the_reach_and_the_grasp_timing() -> None:
    demo = scripted_demo("cylinder")
    reach, timing = split_demo(demo)
    assert reach.times[-1] == pytest.approx(2.0) and reach.poses.shape == (201, 6)
    assert np.all(reach.grip == 0.0)
    assert np.allclose(reach.poses[-1], grasp_pose("cylinder", OBJECTS["cylinder"].default_pose))
    np.testing.assert_array_equal(reach.poses, demo.poses[:201])
    expected = GraspTiming()
    assert timing.close_duration == pytest.approx(expected.close_duration, abs=0.011)
    assert timing.hold_duration == pytest.approx(expected.hold_duration, abs=0.02)
    assert timing.lift_height == pytest.approx(expected.lift_height, abs=1e-3)
    assert timing.lift_duration == pytest.approx(expected.lift_duration, abs=0.02)
    assert timing.settle_duration == pytest.approx(expected.settle_duration, abs=0.02)


def test_split_follows_a_differently_paced_demonstration() -> None:
    pace = OperatorTiming(approach=1.2, descent=0.6, close=0.4, hold=0.5, lift=1.0, lift_height=0.06)
    reach, timing = split_demo(scripted_demo("box", BOX, timing=pace))
    assert reach.duration == pytest.approx(1.8)
    assert timing.close_duration == pytest.approx(0.4, abs=0.011)
    assert timing.hold_duration == pytest.approx(0.5, abs=0.02)
    assert timing.lift_duration == pytest.approx(1.0, abs=0.02)
    assert timing.lift_height == pytest.approx(0.06, abs=1e-3)


def test_tremor_is_seeded_small_and_optional() -> None:
    a = scripted_demo("box", BOX, tremor=0.001, rng=np.random.default_rng(7))
    b = scripted_demo("box", BOX, tremor=0.001, rng=np.random.default_rng(7))
    c = scripted_demo("box", BOX, tremor=0.001, rng=np.random.default_rng(8))
    clean = scripted_demo("box", BOX)
    np.testing.assert_array_equal(a.poses, b.poses)
    assert not np.array_equal(a.poses, c.poses)
    noise = a.poses - clean.poses
    assert np.std(noise[:, :3], axis=0) == pytest.approx([0.001] * 3, rel=1e-6)
    _, timing = split_demo(a)
    assert timing.lift_height == pytest.approx(0.10, abs=0.003)
    with pytest.raises(ValueError, match="random generator"):
        scripted_demo("box", BOX, tremor=0.001)


def test_bad_inputs_are_refused() -> None:
    with pytest.raises(ValueError, match="unknown object"):
        scripted_demo("teapot", BOX)
    with pytest.raises(ValueError, match="6-D pose"):
        scripted_demo("box", BOX[:3])
    with pytest.raises(ValueError, match="NaN"):
        scripted_demo("box", np.full(6, np.nan))
    with pytest.raises(ValueError, match="rate"):
        scripted_demo("box", BOX, rate=0.0)
    with pytest.raises(ValueError, match="tremor"):
        scripted_demo("box", BOX, tremor=0.5, rng=np.random.default_rng(0))
    with pytest.raises(ValueError, match="approach must be positive"):
        OperatorTiming(approach=0.0)
    demo = scripted_demo("box", BOX)
    with pytest.raises(ValueError, match="never closes"):
        split_demo(type(demo)(demo.times, demo.poses, np.zeros_like(demo.grip)))
    flat = demo.poses.copy()
    flat[:, 2] = flat[200, 2]
    with pytest.raises(ValueError, match="does not lift"):
        split_demo(type(demo)(demo.times, flat, demo.grip))
    with pytest.raises(ValueError, match="strictly increasing"):
        type(demo)(demo.times[::-1], demo.poses, demo.grip)
    with pytest.raises(ValueError, match=r"grip must lie in \[0, 1\]"):
        type(demo)(demo.times, demo.poses, demo.grip * 2)


def test_operator_stands_on_common_only() -> None:
    tree = ast.parse(Path(operator_module.__file__).read_text())
    imported = {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    imported |= {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    assert not any(m.split(".")[0] in {"input_station", "avatar_station"} for m in imported)
