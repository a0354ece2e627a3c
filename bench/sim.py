"""Grasp roll-out speed: native batches (``mujoco.rollout``) against a plain Python ``mj_step`` loop.

Run: ``python bench/sim.py`` (part of ``make bench``). Four-second roll-outs (2 s DMP reach of the scripted
box demonstration, then close, hold, lift, hold) with a different object pose in each roll-out, in the
default scene (all five objects) and, with ``--alone``, in a scene holding only the target. Batches of 7
and 64 on 1 and 2 threads; each number is the median of ``--repeats`` runs. The Python loop steps the same
controls through ``mj_setState`` + ``mj_step`` on one thread (its rate does not depend on the batch size,
so it is measured once on 7 roll-outs). Targets (issue "core"): native ≥ 1.5× the Python loop on 2
threads, and ≥ 10 roll-outs/s per core.

``--arm`` also times the arm scene (the hand on the 7-DoF arm, :mod:`common.arm`), whose episodes carry the
inverse kinematics of every roll-out's whole trajectory: the ``prep ms`` column is the cost of building a
batch's inputs (resampling, and in the arm scene the IK and the joint servo controls) per roll-out, and
``steps/s`` the physics steps per second per thread.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable
from functools import partial

import numpy as np

from common import dmp
from common.operator import scripted_demo, split_demo
from common.scene import Scene, build_scene
from common.sim import Episode, GraspSimulator, GraspTiming, build_episode, simulate_reference


def inputs(scene: Scene, batch: int, seed: int = 0) -> tuple[np.ndarray, float, GraspTiming, np.ndarray]:
    """``batch`` roll-outs of the box demonstration's DMP, the object up to 2 cm off in each (and the
    trajectory with it, so that the arm's IK has different work in every roll-out)."""
    reach, timing = split_demo(scripted_demo(scene.target, scene.target_pose))
    policy = dmp.fit(reach.times, reach.poses)
    rng = np.random.default_rng(seed)
    objects = np.repeat(scene.target_pose[None], batch, axis=0)
    objects[:, :2] += rng.uniform(-0.02, 0.02, (batch, 2))
    goals = [policy.retarget(scene.target_pose, o)[1] for o in objects]
    trajectories = np.stack([policy.rollout(goal=g)[1] for g in goals])
    return trajectories, policy.dt, timing, objects


def episode(scene: Scene, batch: int, seed: int = 0) -> Episode:
    return build_episode(scene, *inputs(scene, batch, seed))


def median_seconds(fn: Callable[[], object], repeats: int) -> float:
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - start)
    return statistics.median(samples)


def table(scene: Scene, repeats: int) -> list[str]:
    """One line per (batch, threads): roll-outs/s native, per thread, Python loop, ratio, the cost of
    preparing a batch per roll-out and the physics steps per second per thread."""
    python_rate = 7 / median_seconds(lambda: simulate_reference(scene, episode(scene, 7)), repeats)
    nstep = episode(scene, 1).nstep
    seconds = float(nstep * scene.model.opt.timestep)
    lines = [
        f"scene: {scene.kind}, {', '.join(scene.objects)} (target {scene.target}); {seconds:.1f} s roll-outs",
        f"{'batch':>5} {'threads':>7} {'native/s':>9} {'per core':>9} {'python/s':>9} {'ratio':>6} "
        f"{'prep ms':>8} {'steps/s':>8}",
    ]
    for batch in (7, 64):
        args = inputs(scene, batch)
        ep = build_episode(scene, *args)
        prep = 1e3 * median_seconds(partial(build_episode, scene, *args), repeats) / batch
        for threads in (1, 2):
            with GraspSimulator(scene, nthread=threads) as sim:
                sim.rollout(ep)  # warm-up (thread pool, caches)
                rate = batch / median_seconds(partial(sim.rollout, ep), repeats)
            lines.append(
                f"{batch:>5} {threads:>7} {rate:>9.1f} {rate / threads:>9.1f} {python_rate:>9.1f} "
                f"{rate / python_rate:>5.2f}× {prep:>8.2f} {rate * nstep / threads:>8.0f}"
            )
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--alone", action="store_true", help="also time a scene holding only the target")
    parser.add_argument("--arm", action="store_true", help="also time the arm scene")
    args = parser.parse_args()
    kinds = ["floating", "arm"] if args.arm else ["floating"]
    scenes = [build_scene("box", scene=kind) for kind in kinds]
    if args.alone:
        scenes += [build_scene("box", objects=["box"], scene=kind) for kind in kinds]
    for i, scene in enumerate(scenes):
        if i:
            print()
        print("\n".join(table(scene, args.repeats)))


if __name__ == "__main__":
    main()
