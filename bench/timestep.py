"""What a longer physics step would buy and what it would change: the grasp outcomes of a recorded set at
other time steps against the scene's own (``common.scene.TIMESTEP``), and the roll-outs' CPU cost.

Run: ``python bench/timestep.py [--steps 0.003 0.004] [--json]`` (not part of ``make bench``: it informs a
decision, it checks no target).

The physics is what limits the roll-out rate (``bench/sim.py``: the simulator runs at the raw-stepping
limit and the constraint solver, collision and the rest of the step are most of a roll-out; the Newton
solver already needs about 1.3 iterations a step, so its tolerance is not where the time goes). Fewer
steps per roll-out is then what would make it faster, and the scene's settings change physics only
with the grasp outcomes re-checked: this is that check. The recorded set is made the way learning makes
its batches (the scripted demonstration decoded for perception errors of 3–5 cm in several directions,
or the cylinder moved 40 cm in y on the arm, each noise-free and with the goal explored by 4 cm in x and
y and 1 cm in z): grasps, misses, pushes and objects knocked over, on both scenes. For each case and step:
the successes, how many outcomes (success, finger count) equal those at the scene's step, the largest
change of a lift, and the CPU time's ratio (``rate_ratio``: roll-outs per CPU second over those at the
scene's step). The baseline for ``agree`` is how many outcomes flip at the scene's own step when every
trajectory moves by ±10 µm in x (``flips_10um``): a flip beyond that is the step's, not chance's.
``--json`` prints one JSON object per row.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from dataclasses import replace
from typing import Any

import numpy as np

from common import dmp
from common.scene import OBJECTS, TIMESTEP, build_scene
from common.scripted_operator import scripted_demo, split_demo
from common.sim import GraspResult, GraspSimulator, build_episode, evaluate

Case = tuple[str, str, np.ndarray, np.ndarray, int, int]
"""scene kind, target, its true pose, perception errors ``(E, 2)``, explored goals per error, seed."""


def _errors(radius: float, n: int) -> np.ndarray:
    angles = 2.0 * math.pi * np.arange(n) / n
    return radius * np.stack([np.cos(angles), np.sin(angles)], axis=1)


def recorded() -> list[Case]:
    """The recorded set (module docstring)."""
    box, cylinder = OBJECTS["box"].default_pose, OBJECTS["cylinder"].default_pose
    far = cylinder.copy()
    far[1] += 0.40
    errors = np.concatenate([_errors(0.03, 8), _errors(0.05, 4)])
    return [
        ("floating", "box", box, errors, 3, 0),
        ("floating", "cylinder", cylinder, _errors(0.04, 8), 3, 1),
        ("arm", "box", box, errors, 3, 2),
        ("arm", "cylinder", far, np.zeros((1, 2)), 7, 3),
        ("arm", "cylinder", cylinder, _errors(0.04, 8), 3, 4),
    ]


def run(case: Case, step: float, shift: float = 0.0) -> tuple[GraspResult, float]:
    """The case's roll-outs at physics step ``step`` (every trajectory moved by ``shift`` in x after its
    start): the result and the CPU seconds of the roll-outs."""
    kind, target, true, errors, explore, seed = case
    rng = np.random.default_rng(seed)
    reach, timing = split_demo(scripted_demo(target, OBJECTS[target].default_pose))
    policy = dmp.fit(reach.times, reach.poses)
    trajectories, objects = [], []
    for err in errors:
        perceived = true.copy()
        perceived[:2] -= err
        start, goal = policy.retarget(OBJECTS[target].default_pose, perceived)
        decoded = replace(policy, start=start, goal=goal)
        goals = np.repeat(goal[None], 1 + explore, axis=0)
        goals[1:, :2] += rng.normal(0.0, 0.04, (explore, 2))
        goals[1:, 2] += rng.normal(0.0, 0.01, explore)
        trajectories.append(
            decoded.rollout_batch(np.repeat(decoded.weights[None], 1 + explore, axis=0), goals)
        )
        objects.append(np.repeat(true[None], 1 + explore, axis=0))
    traj = np.concatenate(trajectories)
    traj[:, 1:, 0] += shift
    scene = build_scene(target, objects=[target], scene=kind)
    scene.model.opt.timestep = step
    episode = build_episode(scene, traj, policy.dt, timing, np.concatenate(objects))
    with GraspSimulator(scene) as sim:
        started = time.process_time()
        sensordata, _ = sim.rollout(episode)
        cpu = time.process_time() - started
    return evaluate(scene, sensordata, episode.close_step, ik=episode.ik), cpu


def rows(steps: list[float]) -> list[dict[str, Any]]:
    out = []
    for case in recorded():
        base, base_cpu = run(case, TIMESTEP)
        flips = np.zeros(base.success.shape, dtype=bool)
        for shift in (1e-5, -1e-5):
            moved, _ = run(case, TIMESTEP, shift)
            flips |= moved.success != base.success
        for step in steps:
            result, cpu = run(case, step)
            out.append(
                {
                    "scene": case[0],
                    "target": case[1],
                    "rollouts": int(base.success.size),
                    "step_ms": round(1e3 * step, 3),
                    "successes": int(result.success.sum()),
                    "successes_at_scene_step": int(base.success.sum()),
                    "agree": int((result.success == base.success).sum()),
                    "fingers_agree": int((result.fingers == base.fingers).sum()),
                    "flips_10um": int(flips.sum()),
                    "max_lift_change_m": round(float(np.abs(result.lift - base.lift).max()), 4),
                    "rate_ratio": round(base_cpu / cpu, 3),
                }
            )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=float, nargs="+", default=[0.003, 0.004], help="seconds")
    parser.add_argument("--json", action="store_true", help="one JSON object per row")
    args = parser.parse_args()
    if any(not (math.isfinite(s) and 0.0 < s <= 0.01) for s in args.steps):
        parser.error(f"--steps must be in (0, 0.01] seconds, got {args.steps}")
    load = [round(x, 2) for x in os.getloadavg()]
    table = rows(args.steps)
    if args.json:
        for r in table:
            print(json.dumps({**r, "load": load}))
        return
    print(f"load average before: {' '.join(f'{x:.2f}' for x in load)} on {os.cpu_count()} cores")
    print(f"scene step {1e3 * TIMESTEP:g} ms; outcomes against it (success, finger count), CPU rate ratio")
    print(
        f"{'scene':<9} {'target':<9} {'n':>3} {'step':>7} {'succ':>9} {'agree':>7} {'fingers':>7} "
        f"{'±10µm flips':>11} {'max Δlift':>9} {'rate':>6}"
    )
    for r in table:
        print(
            f"{r['scene']:<9} {r['target']:<9} {r['rollouts']:>3} {r['step_ms']:>5g}ms "
            f"{r['successes']:>3} ({r['successes_at_scene_step']:>3}) {r['agree']:>7} "
            f"{r['fingers_agree']:>7} "
            f"{r['flips_10um']:>11} {100 * r['max_lift_change_m']:>7.2f}cm {r['rate_ratio']:>5.2f}×"
        )
    for step in args.steps:
        sel = [r for r in table if r["step_ms"] == round(1e3 * step, 3)]
        n = sum(r["rollouts"] for r in sel)
        print(
            f"{1e3 * step:g} ms: {n - sum(r['agree'] for r in sel)} of {n} outcomes differ "
            f"(±10 µm at the scene's step flips {sum(r['flips_10um'] for r in sel)}); "
            f"{min(r['rate_ratio'] for r in sel):.2f}–{max(r['rate_ratio'] for r in sel):.2f}× the rate"
        )
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
