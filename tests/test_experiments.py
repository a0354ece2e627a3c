"""mmt-experiment: a tiny sweep end to end (results.csv, figures, report.md), resuming an interrupted sweep
without re-running finished runs, grasp pictures with --render, and the command line's help.

Real MuJoCo on the arm scene, the farm in process (``--workers 0``); the sweeps are cut down to a handful
of conditions and one or two updates so that each test takes seconds, not minutes.
"""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from pathlib import Path

import pytest

from avatar_station.experiments.cli import main
from avatar_station.experiments.results import COLUMNS, ResultsStore
from avatar_station.experiments.runner import Runner, execute
from avatar_station.experiments.sweeps import REDUCED, RunSpec, plan

ROOT = Path(__file__).resolve().parents[1]
PNG = b"\x89PNG\r\n\x1a\n"
TINY = [
    "--reduced",
    "--workers",
    "0",
    "--seeds",
    "1",
    "--learners",
    "pi2",
    "--quiet",
]
"""One seed, PI² only, the farm in this process."""


def _rows(folder: Path) -> list[dict[str, str]]:
    with (folder / "results.csv").open(newline="") as f:
        return list(csv.DictReader(f))


def test_a_tiny_sweep_writes_results_figures_and_report(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Shift (box and cylinder, x and y, 0 and 40 cm), uncertainty (5 cm) and a two-update curve."""
    out = tmp_path / "results"
    args = [
        "all",
        *TINY,
        "--out",
        str(out),
        "--objects",
        "box,cylinder",
        "--axes",
        "x,y",
        "--shifts",
        "0,40",
        "--max-updates",
        "2",
        "--errors",
        "5",
        "--goal-stds",
        "4",
        "--curve-updates",
        "2",
        "--curve-seeds",
        "1",
    ]
    assert main(args) == 0
    rows = _rows(out)
    assert list(rows[0]) == list(COLUMNS)
    by = {(r["sweep"], r["object"], r["axis"], r["shift"]): r for r in rows}
    assert len(rows) == 8 + 1 + 1
    # the DMP alone grasps where nothing moved and when the box moves 40 cm across the arm (y) ...
    for key in [("shift", t, a, "0") for t in ("box", "cylinder") for a in ("x", "y")]:
        assert by[key]["status"] == "dmp_alone" and by[key]["updates"] == "0"
    assert by[("shift", "box", "y", "0.4")]["status"] == "dmp_alone"
    # ... 40 cm along the line to the base is out of the arm's reach: not learned ...
    for t in ("box", "cylinder"):
        r = by[("shift", t, "x", "0.4")]
        assert r["status"] == "unreachable" and float(r["ik_grasp_error"]) > 0.04
    # ... and the cylinder knocked over at y +40 cm needs learning, which fixes it within the 2 updates and
    # cuts the cost by at least half (measured: learned at update 1, the cost down 89 %)
    learned = by[("shift", "cylinder", "y", "0.4")]
    assert learned["dmp_alone_success"] == "false" and learned["status"] == "learned", learned
    costs = [float(c) for c in learned["costs"].split()]
    assert 1 <= int(learned["updates"]) <= 2 and min(costs[1:]) <= 0.5 * costs[0], costs
    assert int(learned["rollouts"]) == 8 * len(costs)  # 1 + 7 roll-outs per update
    curve = next(r for r in rows if r["sweep"] == "curve")
    assert len(curve["costs"].split()) == 3  # updates 0, 1 and 2: a curve does not stop at success
    unc = next(r for r in rows if r["sweep"] == "uncertainty")
    assert unc["dmp_alone_success"] == "false"  # 5 cm across the fingers breaks the DMP alone
    for name in ("shift_box.png", "shift_cylinder.png", "uncertainty.png", "curve.png"):
        assert (out / name).read_bytes().startswith(PNG), name
    if any(r["status"] == "learned" and r["sweep"] != "curve" for r in rows):  # adaptations to time
        assert (out / "wall_time.png").read_bytes().startswith(PNG)
    report = (out / "report.md").read_text()
    for heading in (
        "Where the DMP alone fails",
        "Is y harder than x",
        "best on the cylinder",
        "Learning cost",
    ):
        assert heading.lower() in report.lower()
    assert "mmt-experiment all --reduced" in report and "moon" in report
    assert "**disagrees**" in report.lower() or "**agrees**" in report.lower()
    # The same command again runs nothing and leaves the results as they are.
    before = (out / "results.csv").read_bytes()
    capsys.readouterr()
    assert main([a for a in args if a != "--quiet"]) == 0
    assert (out / "results.csv").read_bytes() == before
    err = capsys.readouterr().err
    assert "[shift] 8 runs (8 already in results.csv)" in err
    assert err.count("done: 0 runs") == 3


@pytest.mark.slow
def test_enac_learns_the_cylinder_moved_y_40cm() -> None:
    """The one committed shift where learning is needed: eNAC's cost falls on every seed and it grasps
    within the reduced sweep's cap on some. Measured (seeds 0–4, cap 30, with a success rule that also
    bounded the hold): the cost from 3.05 to 0.246–0.247 on all five, success on three (after 6, 15 and
    28 updates); before its noise was coloured and it learned the goal, 0 of 3 and the cost stayed at
    2.86–3.07."""
    rows = []
    with Runner(workers=2) as runner:
        for seed in range(3):
            row, _ = runner.run(RunSpec("shift", "arm", "cylinder", "y", 0.4, "enac", seed, 30))
            rows.append(row)
    for row in rows:
        assert not row["dmp_alone_success"]
        assert row["best_cost"] <= 0.5 * row["initial_cost"], row["costs"]
    assert any(row["success"] for row in rows), [row["costs"] for row in rows]


class Interrupt(Exception):
    """Raised by the test's hook to stop a sweep the way Ctrl-C does."""


def test_an_interrupted_sweep_resumes_without_rerunning_finished_runs(tmp_path: Path) -> None:
    size = REDUCED.with_overrides(
        seeds=1, learners=("pi2",), objects=("box", "cylinder"), shifts={"y": (0.0, 0.1, 0.2)}
    )
    specs = plan(["shift"], size, "arm")
    assert len(specs) == 6
    store = ResultsStore(tmp_path)
    finished: list[str] = []

    def stop_after_two(spec, row, outcome):  # type: ignore[no-untyped-def]
        finished.append(spec.key)
        if len(finished) == 2:
            raise Interrupt

    with Runner(0) as runner, pytest.raises(Interrupt):
        execute(specs, store, runner, after_run=stop_after_two)
    # a kill in the middle of writing the third row leaves a torn line behind
    with (tmp_path / "results.csv").open("a") as f:
        f.write(specs[2].key + ",shift,arm,box,y,0.2,0,0,0.04,pi2,0")
    kept = _rows(tmp_path)
    assert [r["key"] for r in kept[:2]] == finished

    resumed = ResultsStore(tmp_path)
    assert len(resumed) == 2 and finished[0] in resumed and specs[2].key not in resumed
    with Runner(0) as runner:
        ran = execute(specs, resumed, runner)
    assert ran == [s.key for s in specs[2:]]  # the two finished runs are not run again
    rows = _rows(tmp_path)
    assert [r["key"] for r in rows] == [s.key for s in specs]
    assert rows[:2] == kept[:2]  # byte for byte what the first invocation wrote
    with Runner(0) as runner:
        assert execute(specs, ResultsStore(tmp_path), runner) == []


def test_render_saves_pictures_of_selected_runs(tmp_path: Path) -> None:
    """In a fresh process: the GL backend is chosen when MuJoCo is imported."""
    out = tmp_path / "pictures"
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
    cmd = [
        sys.executable,
        "-m",
        "avatar_station.experiments",
        "shift",
        *TINY,
        "--out",
        str(out),
        "--objects",
        "cylinder",
        "--axes",
        "y",
        "--shifts",
        "40",
        "--max-updates",
        "1",
        "--render",
    ]
    done = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    if "no grasp pictures on this host" in done.stderr:
        pytest.skip(f"no offscreen OpenGL here: {done.stderr.strip().splitlines()[-1]}")
    picture = out / "grasps" / "shift_cylinder_yp40_pi2_s0.png"
    data = picture.read_bytes()
    assert data.startswith(PNG) and len(data) > 20_000
    assert "grasps/shift_cylinder_yp40_pi2_s0.png" in (out / "report.md").read_text()


def test_help_names_the_sweeps_and_the_reduced_flag() -> None:
    script = Path(sys.executable).with_name("mmt-experiment")
    cmd = [str(script)] if script.exists() else [sys.executable, "-m", "avatar_station.experiments"]
    done = subprocess.run([*cmd, "--help"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    for word in (
        "shift",
        "uncertainty",
        "curve",
        "all",
        "--reduced",
        "--out",
        "--workers",
        "--scene",
        "--render",
    ):
        assert word in done.stdout
