"""The learning loop: batches and seeds, stopping, reuse, reports, resumable state, bad task output."""

from __future__ import annotations

import dataclasses
import itertools
import json
from collections.abc import Callable
from typing import Any

import msgpack
import numpy as np
import pytest

from avatar_station.learning import (
    ExplorationSettings,
    GoalBounds,
    LearningLoop,
    LoopSettings,
    Pi2Settings,
    PowerSettings,
    TaskResult,
    UpdateReport,
)
from avatar_station.learning.viapoint import ViaPointTask, standard_problem
from common.dmp import Dmp

Problem = tuple[Dmp, ViaPointTask]


class Recorder:
    """Wraps a task, recording every call and optionally reporting a ``fingers`` metric."""

    def __init__(self, inner: Any, fingers: bool = False) -> None:
        self.inner = inner
        self.fingers = fingers
        self.calls: list[tuple[np.ndarray, np.ndarray]] = []

    def evaluate(self, times: np.ndarray, trajectories: np.ndarray, seeds: np.ndarray) -> TaskResult:
        self.calls.append((trajectories.copy(), seeds.copy()))
        r = self.inner.evaluate(times, trajectories, seeds)
        if not self.fingers:
            return r
        return dataclasses.replace(
            r, metrics={**r.metrics, "fingers": np.arange(len(seeds), dtype=float) + 2}
        )

    def goal_bounds(self) -> GoalBounds | None:
        return self.inner.goal_bounds()


@pytest.fixture(scope="module")
def problem() -> tuple[Dmp, ViaPointTask]:
    dmp, task = standard_problem()
    return dmp, dataclasses.replace(task, target_std=0.002)  # seeds matter: per-roll-out via-points


def _never(task: ViaPointTask) -> ViaPointTask:
    return dataclasses.replace(task, tolerance=1e-12)


def test_one_task_call_per_update_with_the_mean_first_and_fresh_seeds(problem: Problem) -> None:
    dmp, task = problem
    rec = Recorder(_never(task))
    loop = LearningLoop(dmp, rec, LoopSettings(max_updates=3), seed=11)
    result = loop.run()
    assert [c[0].shape[0] for c in rec.calls] == [8, 8, 8, 1]  # the last update only evaluates
    assert not result.succeeded and result.updates == 3 and loop.done
    seeds = np.concatenate([c[1] for c in rec.calls])
    assert seeds.dtype == np.int64 and np.all((seeds >= 0) & (seeds < 2**32))
    assert len(set(seeds.tolist())) == seeds.size
    np.testing.assert_array_equal(rec.calls[0][0][0], dmp.rollout()[1])  # row 0: the noise-free DMP
    np.testing.assert_array_equal(rec.calls[-1][0][0], loop.basis.mean_trajectory(result.policy))
    h = result.history
    assert [r.gamma for r in h] == pytest.approx([1.0, 2 / 3, 1 / 3, 0.1])
    assert [len(r.rollout_costs) for r in h] == [7, 7, 7, 0]
    assert [len(r.reused_costs) for r in h] == [0, 2, 2, 2]
    with pytest.raises(RuntimeError, match="finished"):
        loop.step()


def test_reused_rollouts_are_the_best_two_of_the_previous_update(problem: Problem) -> None:
    dmp, task = problem
    h = LearningLoop(dmp, _never(task), LoopSettings(max_updates=5), seed=2).run().history
    for prev, cur in itertools.pairwise(h):
        pool = sorted(prev.rollout_costs + prev.reused_costs)
        assert list(cur.reused_costs) == pool[:2]
        assert cur.best_cost == min(cur.mean_cost, *cur.rollout_costs, *cur.reused_costs)


def test_the_dmp_alone_succeeding_means_no_learning(problem: Problem) -> None:
    dmp, _ = problem
    mid = dmp.rollout()[1][50, :3]
    rec = Recorder(ViaPointTask(viapoint=tuple(mid)), fingers=True)
    seen: list[UpdateReport] = []
    loop = LearningLoop(dmp, rec, callback=seen.append)
    result = loop.run()
    assert result.succeeded and result.updates == 0 and len(rec.calls) == 1
    np.testing.assert_array_equal(result.policy.weights, dmp.weights)
    (report,) = seen
    assert report.update == 0 and report.success and report.gamma == 1.0
    assert report.fingers == 2.0 and report.metrics["fingers"] == 2.0  # the noise-free row's metric
    assert report.mean_cost < 0.05 and report.wall_time > 0  # acceleration and control terms only
    assert len(report.rollout_costs) == 7


def test_stops_at_the_first_update_whose_mean_succeeds(problem: Problem) -> None:
    dmp, task = problem
    seen: list[UpdateReport] = []
    result = LearningLoop(dmp, task, callback=seen.append, seed=0).run()
    assert result.succeeded and seen[-1].success and not any(r.success for r in seen[:-1])
    assert result.updates == seen[-1].update == len(seen) - 1 > 0
    assert seen[-1].mean_cost < 0.05 * seen[0].mean_cost


def _strip_wall(state: dict[str, Any]) -> dict[str, Any]:
    s = json.loads(json.dumps(state))
    for r in s["history"]:
        r.pop("wall_time")
    return s


@pytest.mark.parametrize(
    ("learner", "exploration"),
    [
        ("pi2", ExplorationSettings(learn_goal=True)),
        ("pibb", ExplorationSettings(learn_goal=True)),
        ("power", ExplorationSettings(learn_goal=True, shape_mask=(True, True, True, False, False, True))),
        ("enac", ExplorationSettings()),
        ("enac", ExplorationSettings(learn_goal=True)),
    ],
)
def test_resumed_loop_is_bit_identical_to_an_uninterrupted_one(
    problem: Problem, learner: str, exploration: ExplorationSettings
) -> None:
    dmp, task = problem
    task = dataclasses.replace(_never(task), bounds=GoalBounds(dmp.goal - 0.01, dmp.goal + 0.01))
    settings = LoopSettings(learner=learner, exploration=exploration, max_updates=12)
    straight = LearningLoop(dmp, task, settings, seed=7)
    straight.run()

    first = LearningLoop(dmp, task, settings, seed=7)
    first.run(max_steps=5)
    wire = json.dumps(first.state(), allow_nan=False)  # what the job store keeps
    assert msgpack.unpackb(msgpack.packb(first.state())) == first.state()
    second = LearningLoop.restore(dmp, task, settings, json.loads(wire))
    assert second.update == 5 and not second.done
    second.run()

    assert second.policy == straight.policy
    assert _strip_wall(second.state()) == _strip_wall(straight.state())
    a = [dataclasses.replace(r, wall_time=0.0) for r in second.history]
    b = [dataclasses.replace(r, wall_time=0.0) for r in straight.history]
    assert a == b and len(a) == 13


def test_a_checkpoint_of_the_older_state_format_resumes_bit_identically(problem: Problem) -> None:
    """Format 1 (before the learning settings had one set of names) called the learner ``algorithm`` and
    its settings ``learner``: a job checkpointed by that build resumes after an upgrade."""
    dmp, task = problem
    settings = LoopSettings(learner="pibb", max_updates=8)
    straight = LearningLoop(dmp, _never(task), settings, seed=3)
    straight.run()
    first = LearningLoop(dmp, _never(task), settings, seed=3)
    first.run(max_steps=4)
    old = json.loads(json.dumps(first.state()))
    old["format"] = "mmt.learning.loop/1"
    s = old["settings"]
    old["settings"] = {"algorithm": s.pop("learner"), "learner": s.pop("learner_settings"), **s}
    resumed = LearningLoop.restore(dmp, _never(task), settings, old)
    assert resumed.update == 4
    resumed.run()
    assert resumed.policy == straight.policy
    assert _strip_wall(resumed.state()) == _strip_wall(straight.state())
    with pytest.raises(ValueError, match="different loop settings"):  # still checked after the upgrade
        LearningLoop.restore(dmp, _never(task), LoopSettings(learner="pi2", max_updates=8), old)


class FlakyTask:
    """Fails once on a chosen call, like a farm worker dying mid-update."""

    def __init__(self, inner: ViaPointTask, fail_on: int) -> None:
        self.inner = inner
        self.fail_on = fail_on
        self.calls = 0

    def evaluate(self, times: np.ndarray, trajectories: np.ndarray, seeds: np.ndarray) -> TaskResult:
        self.calls += 1
        if self.calls == self.fail_on:
            raise RuntimeError("worker lost")
        return self.inner.evaluate(times, trajectories, seeds)

    def goal_bounds(self) -> GoalBounds | None:
        return None


def test_a_failed_update_leaves_the_loop_unchanged_and_can_be_retried(problem: Problem) -> None:
    dmp, task = problem
    settings = LoopSettings(learner="pibb", max_updates=6)
    straight = LearningLoop(dmp, _never(task), settings, seed=4)
    straight.run()
    flaky = LearningLoop(dmp, FlakyTask(_never(task), fail_on=3), settings, seed=4)
    flaky.run(max_steps=2)
    before = flaky.state()
    with pytest.raises(RuntimeError, match="worker lost"):
        flaky.step()
    assert flaky.state() == before
    flaky.run()
    assert flaky.policy == straight.policy
    assert _strip_wall(flaky.state()) == _strip_wall(straight.state())


def test_restore_refuses_other_settings_and_malformed_state(problem: Problem) -> None:
    dmp, task = problem
    loop = LearningLoop(dmp, task, LoopSettings(max_updates=4), seed=1)
    loop.step()
    state = loop.state()
    with pytest.raises(ValueError, match="different loop settings"):
        LearningLoop.restore(dmp, task, LoopSettings(max_updates=5), state)
    with pytest.raises(ValueError, match="format"):
        LearningLoop.restore(dmp, task, LoopSettings(max_updates=4), {**state, "format": "x"})
    broken = dict(state)
    del broken["policy"]
    with pytest.raises(ValueError, match="malformed"):
        LearningLoop.restore(dmp, task, LoopSettings(max_updates=4), broken)


class BadTask:
    def __init__(self, mutate: Any) -> None:
        self.mutate = mutate

    def evaluate(self, times: np.ndarray, trajectories: np.ndarray, seeds: np.ndarray) -> TaskResult:
        b, n = trajectories.shape[:2]
        return self.mutate(TaskResult(np.zeros((b, n)), np.ones(b), np.zeros(b, dtype=bool), {}))

    def goal_bounds(self) -> None:
        return None


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda r: dataclasses.replace(r, state_costs=np.full_like(r.state_costs, np.nan)), "NaN"),
        (lambda r: dataclasses.replace(r, terminal_costs=np.append(r.terminal_costs, 1.0)), "terminal_costs"),
        (lambda r: dataclasses.replace(r, state_costs=r.state_costs[:, 1:]), "state_costs must have shape"),
        (lambda r: dataclasses.replace(r, success=r.success.astype(float)), "booleans"),
        (lambda r: dataclasses.replace(r, metrics={"fingers": [1.0]}), "metric 'fingers'"),
        (lambda r: "nope", "TaskResult"),
    ],
)
def test_bad_task_output_raises_a_clear_error(
    problem: Problem, mutate: Callable[[TaskResult], Any], message: str
) -> None:
    dmp, _ = problem
    with pytest.raises(ValueError, match=message):
        LearningLoop(dmp, BadTask(mutate)).step()


def test_settings_validation() -> None:
    with pytest.raises(ValueError, match="learner must be one of"):
        LoopSettings(learner="sgd")
    with pytest.raises(ValueError, match="takes PowerSettings"):
        LoopSettings(learner="power", learner_settings=Pi2Settings())
    assert LoopSettings(
        learner="enac", exploration=ExplorationSettings(learn_goal=True)
    ).exploration.learn_goal
    with pytest.raises(ValueError, match="n_rollouts"):
        LoopSettings(n_rollouts=0)
    with pytest.raises(ValueError, match="control_cost"):
        LoopSettings(control_cost=float("nan"))
    assert isinstance(LoopSettings(learner="power").learner_settings, PowerSettings)
    assert json.loads(json.dumps(LoopSettings().to_plain())) == LoopSettings().to_plain()
