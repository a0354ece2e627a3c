"""Robot-farm throughput: grasp roll-outs per second in process, on 1 and 2 spawned workers and on 2 Ray
actors, and a whole PI² learning run on the farm.

Run: ``python bench/farm.py``. Four-second roll-outs (the 2 s DMP reach of the scripted box demonstration,
then close, hold, lift, hold) in the floating-hand scene holding only the box, the box up to 3 cm off in
each roll-out (a mix of grasps and misses, as during learning). Batches of 8 (a learning update: the
noise-free policy and 7 roll-outs) and 32; each rate is the median of ``--repeats`` batches after a warm-up
batch. Targets (issue "learning"): 2 workers ≥ 1.7× one worker; one worker within 10 % of in-process; a
100-update × 7-roll-out PI² run on 2 workers under 60 s (the task is told never to succeed, so every
update runs). The Ray row (issue "beyond one machine"; needs the ``ray`` extra, else it is left out) is a
local Ray instance started by the bench with 2 CPUs and 2 actors; target: within 15 % of the 2-worker
process pool. Roll-outs/s per core (1 worker; and 2 workers / 2, with the cores contending) is what
docs/deploy-ray.md sizes a farm by.
The machine's load average is printed before and after: other work on it skews the rates.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.util
import os
import statistics
import time

import numpy as np
from numpy.typing import NDArray

from avatar_station.farm import Evaluator, FarmConfig, InProcessEvaluator, ProcessFarm, RayFarm
from avatar_station.grasp_task import (
    GraspLearning,
    GraspSetup,
    GraspTask,
    PerceptionUncertainty,
    grasp_problem,
)
from avatar_station.learning import GoalBounds, LearningLoop, TaskResult
from common import dmp
from common.scene import DEFAULT_HAND_POSE, OBJECTS
from common.scripted_operator import scripted_demo, split_demo
from common.sim import GraspTiming

BOX = OBJECTS["box"].default_pose


def box_demo() -> tuple[dmp.Dmp, GraspTiming]:
    reach, timing = split_demo(scripted_demo("box", BOX))
    return dmp.fit(reach.times, reach.poses), timing


def batch(policy: dmp.Dmp, size: int, seed: int = 0) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    objects = np.repeat(BOX[None], size, axis=0)
    objects[:, :2] += np.random.default_rng(seed).uniform(-0.03, 0.03, (size, 2))
    return np.repeat(policy.rollout()[1][None], size, axis=0), objects


def throughput(repeats: int, ray: bool) -> list[str]:
    """Roll-outs/s per backend and batch size: the backends take turns batch by batch (all open at once,
    idle workers cost nothing), so a change in the machine's load hits them alike; medians of
    ``repeats`` turns after a warm-up turn. ``ray``: add 2 actors on a local Ray instance."""
    policy, timing = box_demo()
    sizes = (8, 32)
    names = ["in-process", "1 worker", "2 workers"] + (["ray 2 actors"] if ray else [])
    with contextlib.ExitStack() as stack:
        farms: list[Evaluator] = [
            stack.enter_context(InProcessEvaluator()),
            stack.enter_context(ProcessFarm(FarmConfig(workers=1))),
            stack.enter_context(ProcessFarm(FarmConfig(workers=2))),
        ]
        if ray:
            farms.append(
                stack.enter_context(RayFarm(FarmConfig(workers=2, backend="ray", ray_address="local")))
            )
        backends: dict[str, Evaluator] = dict(zip(names, farms, strict=True))
        samples: dict[tuple[str, int], list[float]] = {(n, b): [] for n in names for b in sizes}
        for size in sizes:
            trajectories, objects = batch(policy, size)
            for turn in range(repeats + 1):
                for name, evaluator in backends.items():
                    start = time.perf_counter()
                    evaluator.evaluate("box", trajectories, policy.dt, timing, objects)
                    if turn:  # turn 0 warms up (scene build, caches)
                        samples[name, size].append(size / (time.perf_counter() - start))
    rates = {key: statistics.median(v) for key, v in samples.items()}
    lines = [
        f"{'backend':>12} {'batch':>5} {'roll-outs/s':>11} {'vs in-proc':>10} {'vs 1 worker':>11} "
        f"{'vs 2 workers':>12}"
    ]
    for (name, size), r in rates.items():
        local_rate, one_rate, two_rate = (rates[n, size] for n in ("in-process", "1 worker", "2 workers"))
        lines.append(
            f"{name:>12} {size:>5} {r:>11.1f} {r / local_rate:>9.2f}× {r / one_rate:>10.2f}× "
            f"{r / two_rate:>11.2f}×"
        )
    for size in sizes:
        scaling = rates["2 workers", size] / rates["1 worker", size]
        overhead = 1.0 - rates["1 worker", size] / rates["in-process", size]
        line = (
            f"batch {size}: scaling 1 → 2 workers {scaling:.2f}× (target ≥ 1.70×), "
            f"farm overhead on 1 worker {100 * overhead:+.1f} % (target ≤ 10 %)"
        )
        if ray:
            ray_overhead = 1.0 - rates["ray 2 actors", size] / rates["2 workers", size]
            line += f", Ray overhead vs 2 workers {100 * ray_overhead:+.1f} % (target ≤ 15 %)"
        lines.append(line)
        lines.append(
            f"batch {size}: roll-outs/s per core {rates['1 worker', size]:.1f} (1 worker), "
            f"{rates['2 workers', size] / 2:.1f} (2 workers / 2 cores)"
        )
    return lines


class NeverSucceeds:
    """A grasp task whose roll-outs never count as successes, so the loop runs every update."""

    def __init__(self, inner: GraspTask) -> None:
        self.inner = inner

    def goal_bounds(self) -> GoalBounds | None:
        return self.inner.goal_bounds()

    def evaluate(
        self, times: NDArray[np.float64], trajectories: NDArray[np.float64], seeds: NDArray[np.int64]
    ) -> TaskResult:
        r = self.inner.evaluate(times, trajectories, seeds)
        return TaskResult(r.state_costs, r.terminal_costs, np.zeros_like(r.success), r.metrics)


def learning_run(workers: int, updates: int) -> list[str]:
    policy, timing = box_demo()
    true = BOX + np.array([0.0, 0.05, 0.0, 0.0, 0.0, 0.0])
    setup = GraspSetup("box", DEFAULT_HAND_POSE, BOX, BOX, timing, true, PerceptionUncertainty(0.05))
    learning = GraspLearning(world="true", max_updates=updates)
    with ProcessFarm(FarmConfig(workers=workers)) as farm:
        problem = grasp_problem(policy, setup, farm, learning)
        loop = LearningLoop(problem.dmp, NeverSucceeds(problem.task), problem.settings, seed=0)
        start = time.perf_counter()
        result = loop.run()
        seconds = time.perf_counter() - start
    rollouts = sum(1 + len(r.rollout_costs) for r in result.history)
    return [
        f"PI² {updates} updates × {learning.n_rollouts} roll-outs (+ the noise-free policy) on {workers} "
        f"workers: {seconds:.1f} s wall, {rollouts} roll-outs, {rollouts / seconds:.1f} roll-outs/s "
        f"(target under 60 s); final cost {result.history[-1].mean_cost:.3f}"
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--updates", type=int, default=100)
    parser.add_argument("--skip-learning", action="store_true")
    parser.add_argument("--skip-ray", action="store_true", help="leave out the Ray row")
    args = parser.parse_args()
    ray = not args.skip_ray and importlib.util.find_spec("ray") is not None
    print(f"load average before: {' '.join(f'{x:.2f}' for x in os.getloadavg())} on {os.cpu_count()} cores")
    if not ray and not args.skip_ray:
        print("Ray is not installed (the ray extra): the Ray row is left out")
    print("\n".join(throughput(args.repeats, ray)))
    if not args.skip_learning:
        print("\n".join(learning_run(2, args.updates)))
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
