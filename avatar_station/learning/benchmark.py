"""Sanity benchmark of the learners on the via-point task: ``python -m avatar_station.learning.benchmark``.

For each learner and seed: the noise-free policy's cost after ``updates`` updates relative to the DMP
alone (the task never counts as solved, so every run has the same length), and the number of updates
until the via-point is met within 5 mm (``None`` if not within ``max_updates``).
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
from collections.abc import Sequence
from dataclasses import dataclass

from avatar_station.learning.loop import LearningLoop, LoopSettings
from avatar_station.learning.viapoint import standard_problem
from common.vocabulary import LEARNERS


@dataclass(frozen=True)
class BenchmarkRow:
    learner: str
    seed: int
    cost_ratio: float
    updates_to_success: int | None


def run_viapoint_benchmark(
    learners: Sequence[str] | None = None, seeds: Sequence[int] = range(10), updates: int = 30
) -> list[BenchmarkRow]:
    """One row per learner (default: every registered one) and seed (default settings, 5 cm via-point
    offset)."""
    learners = LEARNERS.names() if learners is None else learners
    dmp, task = standard_problem()
    never = dataclasses.replace(task, tolerance=1e-12)
    rows = []
    for name in learners:
        settings = LoopSettings(learner=name)
        for seed in seeds:
            h = LearningLoop(dmp, never, settings, seed=seed).run(max_steps=updates + 1).history
            solved = LearningLoop(dmp, task, settings, seed=seed).run()
            rows.append(
                BenchmarkRow(
                    name,
                    seed,
                    h[-1].mean_cost / h[0].mean_cost,
                    solved.updates if solved.succeeded else None,
                )
            )
    return rows


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10)
    parser.add_argument("--updates", type=int, default=30)
    args = parser.parse_args(argv)
    rows = run_viapoint_benchmark(seeds=range(args.seeds), updates=args.updates)
    header = f"cost/initial after {args.updates}"
    print(f"{'learner':8s} {header:28s} updates to 5 mm (median, failures)")
    for name in LEARNERS.names():
        mine = [r for r in rows if r.learner == name]
        ratios = [r.cost_ratio for r in mine]
        solved = [r.updates_to_success for r in mine if r.updates_to_success is not None]
        median = statistics.median(solved) if solved else float("nan")
        spread = f"{statistics.median(ratios):.3f} [{min(ratios):.3f}, {max(ratios):.3f}]"
        print(f"{name:8s} {spread:28s} {median:.1f}, {len(mine) - len(solved)} of {len(mine)} failed")


if __name__ == "__main__":
    main()
