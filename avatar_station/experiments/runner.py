"""Running the experiments' learning runs on the farm, in this process (no daemons), and resuming sweeps.

:class:`Runner` turns a :class:`~avatar_station.experiments.sweeps.RunSpec` into a result row
(:data:`~avatar_station.experiments.results.COLUMNS`): the scripted demonstration of the object (encoded
once per object), the grasp decoded for where the object is now (:func:`grasp_problem`), then the learning
loop on the farm in the ``true`` world, at most ``cap`` updates.

The DMP alone is checked first, once per condition (scene, object, shift, perception error and
direction): it is update 0 of every run of that condition, the noise-free policy simulated in the true
world, whose outcome depends on nothing a learner or seed chooses (physics is deterministic and a
roll-out does not depend on the rest of its batch). When it grasps, the run's row is that check
(``dmp_alone``, 0 updates) and no learning loop is started; when its grasp is out of the arm's reach
(inverse-kinematics residual at the grasp above :data:`UNREACHABLE`) and the sweep skips such runs, the row
says ``unreachable``. Every other run learns; a ``fixed_updates`` run (the learning curve) keeps
updating after its first success, with the task's success hidden from the loop and recorded aside.

:func:`execute` runs a list of specs against a :class:`ResultsStore`, skipping runs already in it, so an
interrupted sweep continues where it stopped.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from avatar_station.experiments.results import ResultsStore
from avatar_station.experiments.sweeps import SCHEDULE_UPDATES, UNREACHABLE, RunSpec
from avatar_station.farm import Evaluator, FarmConfig, open_evaluator
from avatar_station.grasp_task import (
    GraspLearning,
    GraspProblem,
    GraspSetup,
    GraspTask,
    PerceptionUncertainty,
    grasp_problem,
)
from avatar_station.learning import LearningLoop, Policy, TaskResult
from avatar_station.learning.rollouts import control_costs
from common import dmp
from common.scene import DEFAULT_HAND_POSE, OBJECTS, resolve_object
from common.scripted_operator import scripted_demo, split_demo
from common.sim import GraspTiming
from common.vocabulary import LEARNERS

log = logging.getLogger(__name__)
Array = NDArray[np.float64]
AXIS_INDEX = {"x": 0, "y": 1, "yaw": 5}


@dataclass(frozen=True, eq=False)
class Demo:
    """An object's scripted demonstration at its default pose: the reach as a DMP, and the grasp timing."""

    policy: dmp.Dmp
    timing: GraspTiming
    pose: Array


@dataclass(frozen=True)
class Baseline:
    """The DMP alone in one condition: success, most fingers, its cost (as the loop's update 0 counts
    it), the IK residual at the grasp (m; 0 on the floating hand) and the seconds the check took."""

    success: bool
    fingers: int
    cost: float
    ik_grasp_error: float
    seconds: float


@dataclass(frozen=True, eq=False)
class Outcome:
    """What a run produced besides its row: the problem it learned on and its final policy (for
    pictures); ``None`` when no learning loop ran."""

    problem: GraspProblem
    setup: GraspSetup
    policy: Policy
    updates_run: int


class KeepGoing:
    """A task wrapper for fixed-length runs: the loop never sees a success (so it keeps updating); the
    noise-free policy's real success at every update is kept in :attr:`successes`."""

    def __init__(self, task: GraspTask) -> None:
        self.task = task
        self.successes: list[bool] = []

    def evaluate(self, times: Array, trajectories: Array, seeds: NDArray[np.int64]) -> TaskResult:
        r = self.task.evaluate(times, trajectories, seeds)
        self.successes.append(bool(r.success[0]))
        return TaskResult(r.state_costs, r.terminal_costs, np.zeros_like(r.success), r.metrics)

    def goal_bounds(self) -> Any:
        return self.task.goal_bounds()


def demonstration(target: str) -> Demo:
    """The scripted operator's grasp of ``target`` at its default pose, encoded."""
    pose = OBJECTS[resolve_object(target)].default_pose.copy()
    reach, timing = split_demo(scripted_demo(target, pose))
    return Demo(dmp.fit(reach.times, reach.poses), timing, pose)


def poses(spec: RunSpec, demo_pose: Array) -> tuple[Array, Array]:
    """The object's true pose (moved by the shift) and where it is perceived (the true pose minus the
    perception error towards ``direction``)."""
    true = np.array(demo_pose, dtype=float)
    if spec.axis != "-":
        true[AXIS_INDEX[spec.axis]] += spec.shift
    perceived = true.copy()
    perceived[:2] -= spec.error * np.array([math.cos(spec.direction), math.sin(spec.direction)])
    return true, perceived


class Runner:
    """Runs specs on a farm of ``workers`` processes per scene (0: in this process); close it after use."""

    def __init__(self, workers: int = 2, *, skip_unreachable: bool = True, farm_seed: int = 0) -> None:
        self.workers = workers
        self.skip_unreachable = skip_unreachable
        self.farm_seed = farm_seed
        self._evaluators: dict[str, Evaluator] = {}
        self._demos: dict[str, Demo] = {}
        self._baselines: dict[tuple[Any, ...], Baseline] = {}

    def __enter__(self) -> Runner:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        for ev in self._evaluators.values():
            ev.close()
        self._evaluators.clear()

    def evaluator(self, scene: str) -> Evaluator:
        ev = self._evaluators.get(scene)
        if ev is None:
            ev = open_evaluator(FarmConfig(workers=self.workers, scene=scene, seed=self.farm_seed))
            self._evaluators[scene] = ev
        return ev

    def demo(self, target: str) -> Demo:
        if target not in self._demos:
            self._demos[target] = demonstration(target)
        return self._demos[target]

    def setup(self, spec: RunSpec) -> GraspSetup:
        demo = self.demo(spec.target)
        true, perceived = poses(spec, demo.pose)
        return GraspSetup(
            spec.target,
            DEFAULT_HAND_POSE.copy(),
            demo.pose,
            perceived,
            demo.timing,
            true,
            PerceptionUncertainty(position=spec.error),
        )

    @staticmethod
    def learning(spec: RunSpec) -> GraspLearning:
        """The paper's loop (7 roll-outs + 2 reused, 100-update schedule) in the true world, learning the
        goal with every learner that can (eNAC explores actions, not the goal: it learns the shape only)."""
        return GraspLearning(
            learner=spec.learner,
            world="true",
            max_updates=SCHEDULE_UPDATES,
            learn_goal=LEARNERS[spec.learner].learns_goal,
            goal_std=spec.goal_std,
        )

    def problem(self, spec: RunSpec) -> tuple[GraspProblem, GraspSetup]:
        setup = self.setup(spec)
        problem = grasp_problem(
            self.demo(spec.target).policy, setup, self.evaluator(spec.scene), self.learning(spec)
        )
        return problem, setup

    def baseline(self, spec: RunSpec) -> Baseline:
        """The DMP alone in ``spec``'s condition (cached; module docstring)."""
        cached = self._baselines.get(spec.condition)
        if cached is not None:
            return cached
        started = time.perf_counter()
        problem, _ = self.problem(spec)
        loop = LearningLoop(problem.dmp, problem.task, problem.settings, seed=0)
        basis, policy = loop.basis, loop.policy
        trajectory = basis.mean_trajectory(policy)[None]
        result, terms = problem.task.simulate(basis.times, trajectory, np.zeros(1, dtype=np.int64))
        control = basis.n_steps * control_costs(policy.weights[None], problem.settings.control_cost, basis.dt)
        cost = float(terms.terminal[0] + terms.accel_steps[0].sum() + control[0])
        ik = 0.0 if result.ik_grasp_error is None else float(result.ik_grasp_error[0])
        base = Baseline(
            bool(result.success[0]), int(result.fingers[0]), cost, ik, time.perf_counter() - started
        )
        self._baselines[spec.condition] = base
        return base

    def run(self, spec: RunSpec) -> tuple[dict[str, Any], Outcome | None]:
        """Run ``spec``: its result row and (when a loop ran) its :class:`Outcome`."""
        row = _spec_columns(spec)
        base = self.baseline(spec)
        row.update(
            dmp_alone_success=base.success,
            dmp_alone_fingers=base.fingers,
            ik_grasp_error=base.ik_grasp_error,
            initial_cost=base.cost,
        )
        if not spec.fixed_updates and base.success:
            row.update(
                status="dmp_alone",
                updates=0,
                success=True,
                final_cost=base.cost,
                best_cost=base.cost,
                final_fingers=base.fingers,
                rollouts=1,
                wall_time=base.seconds,
                costs=[base.cost],
            )
            return row, None
        if not spec.fixed_updates and self.skip_unreachable and base.ik_grasp_error > UNREACHABLE:
            row.update(status="unreachable", success=False, rollouts=1, wall_time=base.seconds)
            return row, None
        return self._learn(spec, row)

    def _learn(self, spec: RunSpec, row: dict[str, Any]) -> tuple[dict[str, Any], Outcome]:
        started = time.perf_counter()
        problem, setup = self.problem(spec)
        keep = KeepGoing(problem.task) if spec.fixed_updates else None
        loop = LearningLoop(problem.dmp, keep or problem.task, problem.settings, seed=spec.seed)
        result = loop.run(max_steps=spec.cap + 1)  # update 0 (the DMP alone) and at most cap updates
        seconds = time.perf_counter() - started
        history = result.history
        successes = keep.successes if keep is not None else [h.success for h in history]
        first = next((i for i, ok in enumerate(successes) if ok), None)
        if first == 0:
            status = "dmp_alone"
        elif first is not None:
            status = "learned"
        else:
            status = "not_within_cap"
        last = history[-1]
        row.update(
            status=status,
            updates=first,
            success=first is not None,
            initial_cost=history[0].mean_cost,
            final_cost=last.mean_cost,
            best_cost=min(h.best_cost for h in history),
            final_fingers=None if last.fingers is None else int(last.fingers),
            rollouts=sum(len(h.rollout_costs) + 1 for h in history),
            wall_time=seconds,
            costs=[h.mean_cost for h in history],
        )
        return row, Outcome(problem, setup, result.policy, len(history) - 1)


def _spec_columns(spec: RunSpec) -> dict[str, Any]:
    return {
        "key": spec.key,
        "sweep": spec.sweep,
        "scene": spec.scene,
        "object": spec.target,
        "axis": spec.axis,
        "shift": spec.shift,
        "error": spec.error,
        "direction_deg": round(math.degrees(spec.direction), 1),
        "goal_std": spec.goal_std,
        "learner": spec.learner,
        "seed": spec.seed,
        "cap": spec.cap,
        "fixed_updates": spec.fixed_updates,
    }


AfterRun = Callable[[RunSpec, dict[str, Any], "Outcome | None"], None]


def execute(
    specs: Sequence[RunSpec],
    store: ResultsStore,
    runner: Runner,
    *,
    progress: Any = None,
    after_run: AfterRun | None = None,
) -> list[str]:
    """Run every spec not yet in ``store``, appending each row as it finishes; the keys run now.

    ``progress`` (a :class:`~avatar_station.experiments.progress.ProgressBar`) is told about every run;
    ``after_run(spec, row, outcome)`` runs after a row is stored (pictures), and may raise to stop.
    """
    todo = [s for s in specs if s.key not in store]
    if progress is not None:
        progress.start(len(specs), len(specs) - len(todo))
    ran: list[str] = []
    for spec in todo:
        row, outcome = runner.run(spec)
        store.append(row)
        ran.append(spec.key)
        if progress is not None:
            progress.advance(spec.label(), _outcome_text(row), float(row["wall_time"]))
        if after_run is not None:
            after_run(spec, row, outcome)
    if progress is not None:
        progress.finish()
    return ran


def _outcome_text(row: dict[str, Any]) -> str:
    status = row["status"]
    if status == "dmp_alone":
        return "DMP alone grasps"
    if status == "learned":
        return f"grasps after {row['updates']} updates"
    if status == "unreachable":
        return "out of reach (not learned)"
    if row["fixed_updates"]:
        return f"{row['cap']} updates, no success"
    return f"no success within {row['cap']} updates"
