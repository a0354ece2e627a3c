"""The grasp demo end to end: demonstration → DMP → goal transform → simulation, and its command line."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import ArrayLike

from avatar_station.demo import Demonstrated, decode, demonstrate, main, run_demo
from common.scene import build_scene
from common.sim import GraspSimulator

ROOT = Path(__file__).resolve().parents[1]
DIRECTIONS = np.arange(8) * np.pi / 4  # 0°, 45°, … 315°; 90° is +y (towards the fingers)


@pytest.fixture(scope="module")
def box_demo() -> Demonstrated:
    return demonstrate("box")


def _offsets(demo: Demonstrated, offsets: ArrayLike) -> np.ndarray:
    """Object poses: the demo pose moved by ``offsets`` ``(B, 2)`` (x, y) or ``(B, 6)``."""
    o = np.asarray(offsets, dtype=float)
    poses = np.repeat(demo.demo_pose[None], len(o), axis=0)
    poses[:, : o.shape[1]] += o
    return poses


def _circle(radius: float) -> np.ndarray:
    return radius * np.stack([np.cos(DIRECTIONS), np.sin(DIRECTIONS)], axis=1)


@pytest.mark.parametrize("target", ["box", "cylinder"])
def test_demonstration_replayed_through_the_dmp_grasps_with_at_least_four_fingers(target: str) -> None:
    outcome = run_demo(target)
    assert outcome.success
    assert outcome.result.fingers[0] >= 4 and outcome.result.fingers_end[0] >= 4
    assert outcome.result.lift[0] > 0.05
    assert outcome.cost.total[0] < 0.2


def test_goal_transform_is_what_makes_a_moved_object_graspable(box_demo: Demonstrated) -> None:
    shifts = np.array([[0.08, 0.0], [0.0, 0.08], [0.08, 0.05]])
    objects = _offsets(box_demo, shifts)
    plain = np.stack([decode(box_demo, o, transform=False) for o in objects])
    small = _offsets(box_demo, [[0.02, 0.0], [0.0, -0.03], [0.05, 0.05], [-0.1, 0.08]])
    moved = np.stack([decode(box_demo, o) for o in small])
    with GraspSimulator(box_demo.scene, nthread=2) as sim:
        without = sim.run(plain, box_demo.policy.dt, box_demo.timing, objects)
        with_transform = sim.run(moved, box_demo.policy.dt, box_demo.timing, small)
    assert not np.any(without.success)
    assert np.all(with_transform.success) and np.all(with_transform.fingers == 5)


def test_perception_error_across_the_grasp_breaks_the_dmp_alone(box_demo: Demonstrated) -> None:
    """Decoded for the perceived pose, executed on an object 1 cm or 4 cm off in eight directions."""
    trajectory = decode(box_demo, box_demo.demo_pose)
    objects = _offsets(box_demo, np.concatenate([_circle(0.01), _circle(0.04)]))
    with GraspSimulator(box_demo.scene, nthread=2) as sim:
        r = sim.run(np.repeat(trajectory[None], 16, axis=0), box_demo.policy.dt, box_demo.timing, objects)
    near, far = r.success[:8], r.success[8:]
    assert np.all(near)  # a centimetre is absorbed
    assert far.sum() <= 5  # four centimetres fail in at least three of eight directions …
    assert not far[2] and not far[6]  # … always across the grasp (±y: a finger or the thumb lands on it)
    assert r.fingers[8] < 5 and r.fingers[12] < 5  # along the finger row: too few fingers at best
    assert np.all(r.max_table_force[r.success] <= 25.0)


def test_cli_prints_exactly_one_json_object(capsys: pytest.CaptureFixture[str]) -> None:
    status = main(["--object", "cylinder", "--shift", "0.05", "-0.04", "--json"])
    out = capsys.readouterr().out
    assert status == 0
    assert out.count("\n") == 1
    report = json.loads(out)
    assert {"success", "fingers", "lifted", "cost"} <= set(report)
    assert report["success"] is True and report["fingers"] >= 4 and report["lifted"] > 0.03
    assert report["object_pose"][:2] == pytest.approx([0.05, 0.26])


def test_cli_summary_and_failure_status(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--object", "box", "--shift", "0.08", "0.0", "--no-transform"]) == 1
    out = capsys.readouterr().out
    assert "FAILED" in out and "goal not transformed" in out


def test_cli_refuses_bad_arguments(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["--object", "sphere"])
    assert exc.value.code == 2
    assert main(["--shift", "nan", "0"]) == 2
    assert "shift must be two finite numbers" in capsys.readouterr().err
    assert main(["--shift", "2.0", "0"]) == 2


def test_render_writes_a_png_of_the_final_grasp(tmp_path: Path) -> None:
    """Offscreen, in a fresh process (the GL backend is chosen when MuJoCo is imported)."""
    target = tmp_path / "pictures" / "grasp.png"
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    cmd = [sys.executable, "-m", "avatar_station.demo", "--object", "cube", "--render", str(target), "--json"]
    done = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    if done.returncode == 3 and "cannot render here" in done.stderr:  # no GL context (fails under CI)
        pytest.skip(f"no offscreen OpenGL here: {done.stderr.strip().splitlines()[-1]}")
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["render"] == str(target)
    data = target.read_bytes()
    assert data.startswith(b"\x89PNG\r\n\x1a\n") and len(data) > 10_000
    width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    assert (width, height) == (640, 480)


@pytest.mark.parametrize("target", ["box", "cylinder"])
def test_floating_hand_absorbs_every_shift_with_the_goal_transform(target: str) -> None:
    """docs/architecture.md#the-scenes: shifts up to ±40 cm in x and y and yaws up to ±90° all succeed, with
    five fingers."""
    demo = demonstrate(target)
    steps = np.linspace(-0.4, 0.4, 9)
    offsets = np.zeros((2 * len(steps) + 6, 6))
    offsets[: len(steps), 0] = steps
    offsets[len(steps) : 2 * len(steps), 1] = steps
    offsets[2 * len(steps) :, 5] = np.radians([-90, -60, -30, 30, 60, 90])
    objects = _offsets(demo, offsets)
    trajectories = np.stack([decode(demo, o) for o in objects])
    alone = build_scene(target, objects=[target])  # a 40 cm shift would hit the neighbouring objects
    with GraspSimulator(alone, nthread=2) as sim:
        r = sim.run(trajectories, demo.policy.dt, demo.timing, objects)
    assert np.all(r.success), offsets[~r.success]
    assert np.all(r.fingers == 5)
