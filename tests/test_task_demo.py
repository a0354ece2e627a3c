"""``python -m avatar_station.demo --task grasp|place|tower``: the tower built at the demonstrated poses, a
moved support, the JSON's steps, the strip of the task being done, and bad arguments."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from avatar_station.demo import main
from common.scripted_operator import scripted_task_demo
from common.sequence import PLACE_TOLERANCE

ROOT = Path(__file__).resolve().parents[1]


def _run(*args: str, timeout: float = 300.0) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    cmd = [sys.executable, "-m", "avatar_station.demo", *args]
    return subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=timeout)


def test_the_tower_is_built_at_the_demonstrated_poses(tmp_path: Path) -> None:
    target = tmp_path / "tower.png"
    done = _run("--task", "tower", "--json", "--render", str(target))
    assert done.returncode == 0, done.stderr
    assert done.stdout.count("\n") == 1
    report = json.loads(done.stdout)
    assert report["success"] is True and report["task"] == "tower" and report["shift"] == [0.0, 0.0]
    assert [(s["kind"], s["object"], s["success"]) for s in report["steps"]] == [
        ("grasp", "cube2", True),
        ("place", "cube2", True),
        ("grasp", "cube3", True),
        ("place", "cube3", True),
    ]
    assert [s["reference"] for s in report["steps"]] == ["cube2", "cube1", "cube3", "cube2"]
    assert all(p["holds"] for p in report["placements"])
    end = report["end_poses"]
    assert end["cube3"][2] == pytest.approx(0.125, abs=3e-3) and end["cube2"][2] == pytest.approx(
        0.075, abs=3e-3
    )
    # Where the operator left each cube at the end of the demonstration, within the place tolerance.
    demonstrated = scripted_task_demo("tower").after
    for cube in ("cube1", "cube2", "cube3"):
        assert end[cube][:3] == pytest.approx(list(demonstrated[cube][:3]), abs=PLACE_TOLERANCE), cube
    data = target.read_bytes()  # the strip: the start and the end of each of the four steps
    width, height = int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")
    assert data.startswith(b"\x89PNG") and (width, height) == (5 * 320 + 4 * 4, 240)


def test_a_place_onto_the_moved_pad(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--task", "place", "--shift", "0.1", "-0.05", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["success"] is True and report["moved"] == "pad"
    grasp, put = report["steps"]
    assert (grasp["kind"], put["kind"], put["reference"]) == ("grasp", "place", "pad")
    assert put["measured"]["placement_error"] < 0.015 and put["updates"] == 0
    assert report["end_poses"]["cube1"][:2] == pytest.approx([0.1, -0.35], abs=0.015)


def test_without_the_goal_transform_the_moved_tower_fails(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--task", "tower", "--shift", "0.0", "0.08", "--no-transform"]) == 1
    out = capsys.readouterr().out
    assert "FAILED" in out and "step 2        place cube2: FAILED" in out


def test_the_grasp_reports_its_one_step(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--task", "grasp", "--object", "cylinder", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["task"] == "grasp" and report["steps"] == [
        {"kind": "grasp", "object": "cylinder", "success": True}
    ]


def test_task_arguments_are_checked(capsys: pytest.CaptureFixture[str]) -> None:
    for argv in (
        ["--task", "tower", "--object", "box"],
        ["--task", "place", "--scene", "arm"],
        ["--task", "grasp", "--learn"],
        ["--task", "stack"],
    ):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        assert exc.value.code == 2, argv
    assert main(["--task", "tower", "--shift", "0.9", "0"]) == 2
    assert "off the table" in capsys.readouterr().err
