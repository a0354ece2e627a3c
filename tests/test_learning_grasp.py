"""Learning to grasp under perception error on the farm (slow: ``pytest -m slow``; results are printed).

The box was demonstrated at its default pose and has since moved by ``SHIFT`` (20 cm in x, 10 cm in y).
On the floating hand a shift alone never needs learning: the DMP with the goal moved with the object grasps
for every shift up to ±40 cm in x and y and every yaw up to ±90° (the scene's measurements), because a
floating hand has no reach limits. What breaks the DMP alone is perception error: the avatar perceives the
box ``ERROR`` metres from where it truly is, in a direction where the hand does not absorb it (directions
are where the true box lies from the perceived one: 0° = +x along the finger row, 90° = +y towards the
fingers; at 3 cm the box fails in 90°, 225°, 270° and 315°). Learning runs in the ``true`` world (the
paper's evaluation mode): PI² with goal learning, 7 roll-outs per update plus 2 reused, at most 100.

The reward is sparser than Φ suggests: Φ counts the most fingers touching the box at once while closing
and lifting, so a box pushed away under five brushing fingers costs as little as a grasp (at 3 cm, 270°
and 315° fail with Φ = 0). Learning then finds the grasp by exploration alone: the goal noise must carry a
roll-out into a grasp. That is why small goal exploration fails at large errors (the hard regime).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Iterator

import numpy as np
import pytest
from numpy.typing import ArrayLike

from avatar_station.farm import Evaluator, FarmConfig, FarmHealth, ProcessFarm
from avatar_station.grasp_task import GraspLearning, GraspPlan, GraspSetup, PerceptionUncertainty, learn_grasp
from common import dmp
from common.cost import TABLE_FORCE_LIMIT
from common.scene import DEFAULT_HAND_POSE, OBJECTS
from common.scripted_operator import scripted_demo, split_demo
from common.sim import GraspResult, GraspTiming

pytestmark = pytest.mark.slow

BOX = OBJECTS["box"].default_pose
SHIFT = np.array([0.20, 0.10, 0.0, 0.0, 0.0, 0.0])
ERROR = 0.03
DIRECTIONS = (90, 225, 270, 315, 90)  # degrees; the DMP alone fails in each (checked)
SEEDS = (0, 1, 2, 3, 4)


class Recorder:
    """An evaluator that keeps every result it passes on (to check all roll-outs, not only the reports)."""

    def __init__(self, inner: Evaluator) -> None:
        self.inner = inner
        self.results: list[GraspResult] = []

    def evaluate(
        self, target: str, trajectories: ArrayLike, dt: float, timing: GraspTiming, object_poses: ArrayLike
    ) -> GraspResult:
        result = self.inner.evaluate(target, trajectories, dt, timing, object_poses)
        self.results.append(result)
        return result

    def health(self) -> FarmHealth:
        return self.inner.health()

    def close(self) -> None:
        self.inner.close()


@dataclasses.dataclass(frozen=True)
class Run:
    seed: int
    direction: int
    error: float
    plan: GraspPlan
    seconds: float

    def line(self) -> str:
        h = self.plan.result.history
        outcome = f"success after {self.plan.updates:3d} updates" if self.plan.succeeded else "FAILED in 100"
        moved = 100 * (self.plan.policy_dmp.goal - self.plan.dmp.goal)[:3]
        return (
            f"  seed {self.seed}  error {100 * self.error:.0f} cm at {self.direction:3d}°  {outcome}  "
            f"{self.seconds:5.1f} s  fingers {h[0].fingers:.0f} → {h[-1].fingers:.0f}  "
            f"goal moved ({moved[0]:+.1f}, {moved[1]:+.1f}, {moved[2]:+.1f}) cm"
        )


@pytest.fixture(scope="module")
def demo() -> tuple[dmp.Dmp, GraspTiming]:
    reach, timing = split_demo(scripted_demo("box", BOX))
    return dmp.fit(reach.times, reach.poses), timing


@pytest.fixture(scope="module")
def farm() -> Iterator[Recorder]:
    with ProcessFarm(FarmConfig(workers=2)) as f:
        yield Recorder(f)


def _learn(
    demo: tuple[dmp.Dmp, GraspTiming],
    farm: Recorder,
    goal_std: float,
    error: float,
    direction: int,
    seed: int,
) -> Run:
    policy, timing = demo
    true = BOX + SHIFT
    angle = np.deg2rad(direction)
    perceived = true.copy()
    perceived[:2] -= error * np.array([np.cos(angle), np.sin(angle)])
    setup = GraspSetup("box", DEFAULT_HAND_POSE, BOX, perceived, timing, true, PerceptionUncertainty(error))
    start = time.perf_counter()
    plan = learn_grasp(policy, setup, farm, GraspLearning(world="true", goal_std=goal_std), seed=seed)
    return Run(seed, direction, error, plan, time.perf_counter() - start)


def _report(capsys: pytest.CaptureFixture[str], title: str, runs: list[Run]) -> None:
    ok = [r for r in runs if r.plan.succeeded]
    with capsys.disabled():
        print(f"\n{title}: {len(ok)} of {len(runs)} succeeded; {sum(r.seconds for r in runs):.0f} s in all")
        print("\n".join(r.line() for r in runs))


def _assert_no_grasp_presses_into_the_table(farm: Recorder) -> None:
    forces = np.concatenate([r.max_table_force[r.success] for r in farm.results])
    assert forces.size > 0 and forces.max() <= TABLE_FORCE_LIMIT


def test_pi2_goal_learning_fixes_a_3cm_perception_error_in_5_of_5_seeds(
    demo: tuple[dmp.Dmp, GraspTiming], farm: Recorder, capsys: pytest.CaptureFixture[str]
) -> None:
    farm.results.clear()
    runs = [_learn(demo, farm, 0.04, ERROR, d, s) for s, d in zip(SEEDS, DIRECTIONS, strict=True)]
    _report(capsys, "PI², goal exploration 4 cm, 3 cm perception error, true world", runs)
    assert all(not r.plan.result.history[0].success for r in runs)  # the DMP alone fails every time
    assert all(r.plan.succeeded and r.plan.updates <= 100 for r in runs)
    _assert_no_grasp_presses_into_the_table(farm)


@pytest.mark.timeout(1800)  # 15 runs of up to 100 updates: 595 s measured on two shared cores
def test_pi2_with_small_goal_exploration_the_hard_regime(
    demo: tuple[dmp.Dmp, GraspTiming], farm: Recorder, capsys: pytest.CaptureFixture[str]
) -> None:
    """Goal exploration 1.5 cm against the same 3 cm errors (and, as a scan, 5 and 7 cm): the paper's
    sparse-reward regime, where a run may fail. What must hold: at 3 cm (twice the goal exploration)
    every run learns the grasp, and over the scan most do (bounds, not counts: measured once, seeded,
    5 of 5 at 3 cm within 1–4 updates, 5 of 5 at 5 cm within 1–20, 4 of 5 at 7 cm within 4–35 and one
    not within 100). How the updates grow with the error is a finding the experiments report."""
    farm.results.clear()
    runs = [_learn(demo, farm, 0.015, ERROR, d, s) for s, d in zip(SEEDS, DIRECTIONS, strict=True)]
    _report(capsys, "PI², goal exploration 1.5 cm, 3 cm perception error, true world", runs)
    scan = [
        _learn(demo, farm, 0.015, error, d, s)
        for error in (0.05, 0.07)
        for s, d in zip(SEEDS, (45, 90, 225, 270, 315), strict=True)
    ]
    _report(capsys, "PI², goal exploration 1.5 cm, 5 and 7 cm perception errors, true world", scan)
    assert all(not r.plan.result.history[0].success for r in runs + scan)
    assert all(r.plan.succeeded for r in runs), "at 3 cm every run learns the grasp"
    assert sum(r.plan.succeeded for r in scan) >= 7, "most runs at 5 and 7 cm learn it too"
    _assert_no_grasp_presses_into_the_table(farm)
