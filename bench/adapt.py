"""Adaptation time against the link: a fixed set of grasps that need learning, on the 2-worker farm, each
against the ``moon`` link's one-way delay; and the first simulation check of a job, from its arrival.

Run: ``python bench/adapt.py [--cap 30] [--learners pi2 pibb power] [--json]`` (part of ``make bench``).

The cases are those of the experiments' reduced sweep (``make experiments``, docs/results) that need
learning, on the arm scene, learning in the ``true`` world (the paper's evaluation mode) with the
paper's loop (7 roll-outs + 2 reused per update) and at most ``--cap`` updates:

- the cylinder moved 40 cm in y (the lagging arm knocks it over): each learner, seeds 0–2;
- perception errors of 5 and 7 cm on the box, towards 90°, 210° and 330° (seeds 0–2), with the goal
  explored by 1.5 and 4 cm (PI²).

A case's adaptation time is the learning loop's wall time from update 0 (the DMP alone) to the first
update whose noise-free policy grasps, as ``mmt-experiment`` times it; ``adapt_over_delay`` is that time
over the one-way delay (1.3 s). Cases the DMP alone grasps are not adaptations and are left out; cases
that find no grasp within the cap are listed with their (censored) time and left out of the median.
Targets (issue "adaptation faster than the link"): median ≤ 1.0 × the delay, 90th percentile ≤ 3 ×.

The first check: a job (the cylinder demonstration, the object moved 40 cm in y on the arm) through the
avatar's pipeline (a real job store, the simulated robot, its own 2-worker farm), timed from the job's
arrival (``received_at``) to its ``first_check`` event; beside it one roll-out of the same decoded
DMP on the same farm and the decode alone. ``check_over_rollout`` is the first check over the two;
``overhead_over_rollout`` what the check costs beyond them, over the roll-out (target ≤ 0.5).
``--json`` prints one JSON object per row. The machine's load average is printed (other work skews it).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
# bench/netem.py is named like the netem package, and as a script this folder comes first on sys.path:
# put the repository root there instead so that ``import netem`` finds the package.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != ROOT / "bench"]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from avatar_station.config import FarmSettings, PipelineSettings, WorldSettings  # noqa: E402
from avatar_station.experiments.runner import Runner  # noqa: E402
from avatar_station.experiments.sweeps import RunSpec  # noqa: E402
from avatar_station.farm import FarmConfig, ProcessFarm  # noqa: E402
from avatar_station.pipeline import Pipeline  # noqa: E402
from avatar_station.robot import SimulatedRobot  # noqa: E402
from avatar_station.store import JobStore  # noqa: E402
from common import codec  # noqa: E402
from common.messages import TaskSettings  # noqa: E402
from common.scene import OBJECTS  # noqa: E402
from common.scripted_operator import scripted_demo  # noqa: E402
from input_station.demo_files import encode_job  # noqa: E402
from netem.scenario import load_scenario  # noqa: E402

SCENE = "arm"
DELAY_SCENARIO = "moon"


def cases(cap: int, learners: list[str]) -> list[RunSpec]:
    """The fixed set (module docstring)."""
    out = [
        RunSpec("shift", SCENE, "cylinder", "y", 0.40, learner, seed, cap)
        for learner in learners
        for seed in range(3)
    ]
    out += [
        RunSpec(
            "uncertainty",
            SCENE,
            "box",
            "-",
            0.0,
            "pi2",
            seed,
            cap,
            error=error,
            direction=round(math.radians(90.0 + 120.0 * seed) % (2 * math.pi), 6),
            goal_std=goal_std,
        )
        for goal_std in (0.015, 0.04)
        for error in (0.05, 0.07)
        for seed in range(3)
    ]
    return out


def adaptations(cap: int, learners: list[str], delay: float, emit: Any) -> list[dict[str, Any]]:
    rows = []
    with Runner(workers=2) as runner:
        runner.evaluator(SCENE)  # start the farm before any case is timed
        for spec in cases(cap, learners):
            row, _ = runner.run(spec)
            if row["status"] == "dmp_alone":
                continue
            out = {
                "row": "case",
                "case": spec.label(),
                "status": row["status"],
                "updates": row["updates"],
                "rollouts": row["rollouts"],
                "seconds": round(float(row["wall_time"]), 3),
                "adapt_over_delay": round(float(row["wall_time"]) / delay, 3),
            }
            rows.append(out)
            emit(out)
    return rows


def summary(rows: list[dict[str, Any]], delay: float) -> dict[str, Any]:
    learned = sorted(r["seconds"] for r in rows if r["status"] == "learned")
    if not learned:
        return {"row": "summary", "learned": 0, "cases": len(rows)}
    median = statistics.median(learned)
    p90 = learned[max(math.ceil(0.9 * len(learned)) - 1, 0)]
    return {
        "row": "summary",
        "cases": len(rows),
        "learned": len(learned),
        "within_delay": sum(1 for t in learned if t <= delay),
        "median_s": round(median, 3),
        "p90_s": round(p90, 3),
        "adapt_over_delay": round(median / delay, 3),
        "p90_over_delay": round(p90 / delay, 3),
        "delay_s": delay,
    }


def first_check(repeats: int) -> dict[str, Any]:
    """The first check through the pipeline, from the job's arrival (module docstring)."""
    world = WorldSettings(scene=SCENE, shift=(0.0, 0.40))
    pose = OBJECTS["cylinder"].default_pose
    checks, rollouts, decodes = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        store = JobStore(Path(tmp) / "jobs.sqlite")
        robot = SimulatedRobot(world)
        farm = ProcessFarm(FarmConfig(workers=2, scene=SCENE))
        pipeline = Pipeline(
            store=store,
            robot=robot,
            farm=FarmSettings(workers=2),
            world=world,
            settings=PipelineSettings(max_attempts=1),
            notify=lambda rec: None,
            evaluator=farm,
        ).start()
        try:
            demo = scripted_demo("cylinder", pose)
            for i in range(repeats + 1):
                request = encode_job(demo, "cylinder", pose, task=TaskSettings(max_updates=0))
                store.add_job(
                    request.job_id, codec.encode(request), {"timings": {"received_at": time.time()}}
                )
                pipeline.run(request.job_id)
                rec = store.get(request.job_id)
                assert rec is not None
                s = rec.summary
                received = request.dmp.to_dmp()
                started = time.perf_counter()
                assert s.perceived_pose is not None and s.hand_start is not None
                perceived = np.asarray(s.perceived_pose)
                start, goal = received.retarget(pose, perceived, start=np.asarray(s.hand_start))
                decoded = replace(received, start=start, goal=goal)
                reach = decoded.rollout()[1]
                decode = time.perf_counter() - started
                timing = request.grasp.to_sim()
                started = time.perf_counter()
                farm.evaluate("cylinder", reach[None], decoded.dt, timing, perceived[None])
                rollout = time.perf_counter() - started
                if i:  # job 0 warms the farm's scenes up
                    assert s.timings.first_check_at is not None
                    checks.append(s.timings.first_check_at - rec.received_at)
                    rollouts.append(rollout)
                    decodes.append(decode)
        finally:
            pipeline.close()
            robot.close()
            store.close()
    check, rollout, decode = (statistics.median(v) for v in (checks, rollouts, decodes))
    return {
        "row": "first_check",
        "jobs": repeats,
        "first_check_s": round(check, 4),
        "rollout_s": round(rollout, 4),
        "decode_s": round(decode, 4),
        "check_over_rollout": round(check / (rollout + decode), 3),
        "overhead_over_rollout": round((check - rollout - decode) / rollout, 3),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cap", type=int, default=30, help="updates at most per case")
    parser.add_argument("--learners", nargs="+", default=["pi2", "pibb", "power"])
    parser.add_argument("--checks", type=int, default=3, help="jobs timed for the first check")
    parser.add_argument("--json", action="store_true", help="one JSON object per row")
    args = parser.parse_args()
    delay = float(load_scenario(DELAY_SCENARIO).link.delay)
    load = [round(x, 2) for x in os.getloadavg()]

    def emit(row: dict[str, Any]) -> None:
        if args.json:
            print(json.dumps({**row, "load": load}), flush=True)
        elif row["row"] == "case":
            print(
                f"{row['case']:<44} {row['status']:<15} {row['updates']!s:>7} {row['rollouts']:>8} "
                f"{row['seconds']:>8.2f} {row['adapt_over_delay']:>9.2f}×",
                flush=True,
            )

    if not args.json:
        print(f"load average before: {' '.join(f'{x:.2f}' for x in load)} on {os.cpu_count()} cores")
        print(f"one-way delay ({DELAY_SCENARIO}): {delay:g} s; scene {SCENE}, 2 workers, cap {args.cap}")
    check = first_check(args.checks)
    emit(check)
    if not args.json:
        print(
            f"first check from the job's arrival: {check['first_check_s']:.3f} s; one roll-out on the "
            f"farm {check['rollout_s']:.3f} s, decode {1e3 * check['decode_s']:.1f} ms: "
            f"{check['check_over_rollout']:.2f}× (overhead {check['overhead_over_rollout']:.2f}× the "
            "roll-out, target ≤ 0.50×)"
        )
        print(f"{'case':<44} {'status':<15} {'updates':>7} {'roll-outs':>8} {'seconds':>8} {'/ delay':>10}")
    rows = adaptations(args.cap, args.learners, delay, emit)
    total = {**summary(rows, delay), "load_after": [round(x, 2) for x in os.getloadavg()]}
    emit(total)
    if not args.json and total.get("learned"):
        print(
            f"{total['learned']} of {total['cases']} cases learned a grasp: median "
            f"{total['median_s']:.2f} s = {total['adapt_over_delay']:.2f}× the delay (target ≤ 1.00×), "
            f"90th percentile {total['p90_s']:.2f} s = {total['p90_over_delay']:.2f}× (target ≤ 3.00×); "
            f"{total['within_delay']} within the delay"
        )
        print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
