"""The robot farm: in process and on spawned workers alike, bit for bit, through worker deaths and errors."""

from __future__ import annotations

import dataclasses
import os
import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from avatar_station.farm import (
    Evaluator,
    FarmClosedError,
    FarmConfig,
    FarmError,
    FarmHealth,
    InProcessEvaluator,
    ProcessFarm,
    open_evaluator,
)
from avatar_station.grasp_task import GraspLearning, GraspSetup, PerceptionUncertainty, grasp_problem
from common import dmp
from common.operator import scripted_demo, split_demo
from common.scene import DEFAULT_HAND_POSE, OBJECTS
from common.sim import GraspResult, GraspTiming

ROOT = Path(__file__).resolve().parents[1]
BOX = OBJECTS["box"].default_pose


@dataclasses.dataclass(frozen=True)
class Demo:
    policy: dmp.Dmp
    timing: GraspTiming


@pytest.fixture(scope="module")
def demo() -> Demo:
    reach, timing = split_demo(scripted_demo("box", BOX))
    return Demo(dmp.fit(reach.times, reach.poses), timing)


@pytest.fixture(scope="module")
def farm() -> Iterator[ProcessFarm]:
    with ProcessFarm(FarmConfig(workers=2, seed=7)) as f:
        yield f


@pytest.fixture(scope="module")
def local() -> Iterator[InProcessEvaluator]:
    with InProcessEvaluator() as e:
        yield e


def _batch(demo: Demo, n: int = 6, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``n`` copies of the demo's reach, the box up to 3 cm off in each (some grasp, some fail)."""
    trajectory = demo.policy.rollout()[1]
    objects = np.repeat(BOX[None], n, axis=0)
    objects[:, :2] += np.random.default_rng(seed).uniform(-0.03, 0.03, (n, 2))
    return np.repeat(trajectory[None], n, axis=0), objects


def _assert_identical(a: GraspResult, b: GraspResult) -> None:
    for f in dataclasses.fields(GraspResult):
        assert np.array_equal(getattr(a, f.name), getattr(b, f.name)), f.name


def _learning_costs(demo: Demo, evaluator: Evaluator, updates: int = 2) -> list[tuple[float, ...]]:
    """Costs of the first ``updates`` PI² updates of a grasp whose box is truly 5 cm off its perceived
    pose, on ``evaluator``."""
    true = BOX + np.array([0.0, 0.05, 0.0, 0.0, 0.0, 0.0])
    setup = GraspSetup(
        "box", DEFAULT_HAND_POSE, BOX, BOX, demo.timing, true, PerceptionUncertainty(position=0.05)
    )
    learning = GraspLearning(world="true", n_rollouts=4, goal_std=0.015)
    loop = grasp_problem(demo.policy, setup, evaluator, learning).loop(seed=3)
    loop.run(max_steps=updates)
    assert not loop.done  # the DMP alone fails here, so these are real learning updates
    return [(r.mean_cost, *r.rollout_costs, *r.reused_costs) for r in loop.history]


def test_farm_equals_in_process_bit_for_bit_with_0_1_and_2_workers(
    demo: Demo, farm: ProcessFarm, local: InProcessEvaluator
) -> None:
    trajectories, objects = _batch(demo, 7)
    reference = local.evaluate("box", trajectories, demo.policy.dt, demo.timing, objects)
    assert 0 < reference.success.sum() < 7  # a batch with both outcomes
    with ProcessFarm(FarmConfig(workers=1)) as one:
        _assert_identical(one.evaluate("box", trajectories, demo.policy.dt, demo.timing, objects), reference)
        costs_one = _learning_costs(demo, one)
    _assert_identical(farm.evaluate("box", trajectories, demo.policy.dt, demo.timing, objects), reference)
    assert _learning_costs(demo, local) == costs_one == _learning_costs(demo, farm)


def test_a_worker_killed_mid_batch_is_replaced_and_its_rollouts_rerun(
    demo: Demo, farm: ProcessFarm, local: InProcessEvaluator
) -> None:
    undisturbed = _learning_costs(demo, local)
    started: list[int] = []
    killed: list[int] = []

    def kill_once(index: int, pid: int) -> None:
        started.append(pid)
        if len(started) == 3:  # the first chunk of the second update: mid-way through the run
            killed.append(pid)
            os.kill(pid, signal.SIGKILL)

    restarts = farm.health().restarts
    farm.on_chunk_started = kill_once
    try:
        disturbed = _learning_costs(demo, farm)
    finally:
        farm.on_chunk_started = None
    assert len(killed) == 1 and killed[0] not in farm.pids
    assert disturbed == undisturbed
    health = farm.health()
    assert health.ok and health.restarts == restarts + 1
    assert [w.seed for w in health.workers] == [7, 8]  # a replacement keeps its index's seed


def test_a_worker_that_raises_reports_to_the_caller_and_the_pool_lives_on(
    demo: Demo, farm: ProcessFarm
) -> None:
    trajectories, objects = _batch(demo, 4)
    bad = trajectories.copy()
    bad[3, 50:, 0] = 9.0  # leaves the scene: the worker's simulator refuses it
    pids = farm.pids
    with pytest.raises(ValueError, match="leave the scene"):
        farm.evaluate("box", bad, demo.policy.dt, demo.timing, objects)
    assert farm.pids == pids
    assert farm.evaluate("box", trajectories, demo.policy.dt, demo.timing, objects).fingers.shape == (4,)
    assert farm.health().ok


def test_an_interrupted_batch_leaves_the_farm_consistent(
    demo: Demo, farm: ProcessFarm, local: InProcessEvaluator
) -> None:
    """The caller gives up mid-batch (here: its hook raises); the late answers of that batch are dropped
    and the next batch gets its own results. Health during a batch answers at once, without waiting."""
    trajectories, objects = _batch(demo, 6, seed=5)
    seen: list[FarmHealth] = []

    class Interrupt(Exception):
        pass

    def interrupt(index: int, pid: int) -> None:
        seen.append(farm.health())
        raise Interrupt

    farm.on_chunk_started = interrupt
    try:
        with pytest.raises(Interrupt):
            farm.evaluate("box", trajectories[::-1], demo.policy.dt, demo.timing, objects[::-1])
    finally:
        farm.on_chunk_started = None
    assert seen and any(w.busy for w in seen[0].workers)
    reference = local.evaluate("box", trajectories, demo.policy.dt, demo.timing, objects)
    _assert_identical(farm.evaluate("box", trajectories, demo.policy.dt, demo.timing, objects), reference)


def test_a_chunk_that_keeps_killing_workers_fails_the_batch(demo: Demo) -> None:
    """Here every worker overruns a tiny chunk timeout and is killed; after ``max_attempts`` the batch
    fails with FarmError, and the farm (its workers replaced) still serves what it can."""
    trajectories, objects = _batch(demo, 2)
    with ProcessFarm(FarmConfig(workers=1, chunk_timeout=0.02, max_attempts=2)) as slow:
        with pytest.raises(FarmError, match="lost with 2 workers"):
            slow.evaluate("box", trajectories, demo.policy.dt, demo.timing, objects)
        health = slow.health()
        assert health.ok and health.restarts == 2


@pytest.mark.parametrize("backend", ["local", "farm"])
def test_bad_batches_are_refused_with_clear_errors(
    demo: Demo, backend: str, request: pytest.FixtureRequest
) -> None:
    evaluator: Evaluator = request.getfixturevalue(backend)
    trajectories, objects = _batch(demo, 2)
    dt, timing = demo.policy.dt, demo.timing
    nan = trajectories.copy()
    nan[1, 7, 2] = np.nan
    cases = [
        (("box", trajectories[0], dt, timing, objects), "shape"),
        (("box", trajectories[..., :3], dt, timing, objects), "shape"),
        (("box", nan, dt, timing, objects), "NaN"),
        (("box", trajectories, 0.0, timing, objects), "dt"),
        (("box", trajectories, float("nan"), timing, objects), "dt"),
        (("box", trajectories, dt, timing, objects[:1]), "object_poses"),
        (("box", trajectories, dt, timing, objects + np.inf), "object_poses"),
        (("box", trajectories, dt, None, objects), "timing"),
        (("teapot", trajectories, dt, timing, objects), "unknown object"),
    ]
    for args, message in cases:
        with pytest.raises(ValueError, match=message):
            evaluator.evaluate(*args)  # type: ignore[arg-type]


def test_closed_evaluators_refuse_use(demo: Demo) -> None:
    trajectories, objects = _batch(demo, 1)
    for config in (FarmConfig(workers=0), FarmConfig(workers=1)):
        evaluator = open_evaluator(config)
        evaluator.close()
        evaluator.close()  # idempotent
        with pytest.raises(FarmClosedError, match="closed"):
            evaluator.evaluate("box", trajectories, demo.policy.dt, demo.timing, objects)
        assert evaluator.health().closed and not evaluator.health().ok


def test_config_is_validated() -> None:
    for bad in ({"workers": -1}, {"scene": "moon"}, {"nthread": 0}, {"chunk_timeout": 0.0}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            FarmConfig(**bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="at least one worker"):
        ProcessFarm(FarmConfig(workers=0))
    assert isinstance(open_evaluator(FarmConfig(workers=0)), InProcessEvaluator)


def test_health_reports_workers_seeds_and_scenes(farm: ProcessFarm) -> None:
    health = farm.health()
    assert health.ok and health.backend.startswith("processes")
    assert all(w.alive and w.ready and not w.busy for w in health.workers)
    assert any("box/floating" in w.scenes for w in health.workers)
    plain = health.to_plain()
    assert plain["workers"][0]["seed"] == 7 and isinstance(plain["workers"][0]["scenes"], list)


def test_a_farm_left_open_is_closed_at_exit() -> None:
    """The atexit safety net: an owner that forgets to close leaves no worker behind."""
    code = (
        "from avatar_station.farm import FarmConfig, ProcessFarm\n"
        "farm = ProcessFarm(FarmConfig(workers=1))\n"
        "print(farm.pids[0])\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120, check=True
    )
    pid = int(out.stdout.strip())
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)
