"""Planning a task of several steps offline: decode, check the whole sequence, learn the failing steps.

What the avatar does with a task (docs/architecture.md#tasks-of-several-steps) before it deploys anything, as
a library the pipeline calls:

1. **Decode** each step against its reference object's pose at the start of that step: the demonstrated
   goal expressed in the reference's frame at demonstration time (a grasp's object, a place's support) and
   re-expressed in its frame now; the start is where the hand is. Where "now" comes from is a parameter
   (:data:`PoseSource`): :func:`perceived_poses` takes the perceived pose of an object no earlier step moved
   and, for one an earlier step put down, where the simulation of that step left it (what the robot
   would be expected to have done); the pipeline may pass a belief's instead.
2. **Check the whole sequence** in simulation (:class:`common.sequence.TaskWorld`): the state after step
   k is the start of step k + 1 (the carried object in the hand, the lower cubes where the earlier steps
   left them). This is the DMP alone: every step decoded and simulated in turn, failing or not.
3. **Learn only the failing steps**, in order, each from the simulated state where it begins
   (:class:`StepTask`, the learning loop and learners as they are): a step before the first failure keeps
   its plan and its simulated end state; from the first failure on, each step is decoded again from the
   state the (learned) steps before it leave, checked, and learned if it fails.
4. **Each step through the safety envelope** (``avatar_station.safety``): a roll-out whose commanded
   motion the envelope refuses fails and pays ``ENVELOPE_PENALTY`` (learning looks for deployable
   plans), and the final plan of every step is judged again.

A step's cost (``docs/algorithms.md``, "Several steps"): a grasp's is the grasp cost (``common.cost``: the
finger
term and the table-force penalty, plus the acceleration term per step); a place's terminal cost
(:func:`place_cost`) weighs the placement error and the tilt, each by its tolerance, a penalty for a
dropped object, one for an object that does not rest on its support, one for a knocked support, the same
table-force penalty, with the same acceleration term per step; the learners add the control term. The
learned goal of a place is bounded (:func:`place_goal_bounds`) as a grasp's is (``grasp_goal_bounds``).

Where a step's roll-outs start (:class:`StepWorld`): ``perceived`` (the simulated state where the step
begins, with every body where the sequence put it: the world the plan was decoded in) or ``randomized``
(that state with the reference object moved per roll-out by a draw, a Gaussian of the perception
uncertainty by default or a belief's draws: ``draws``). The experiments' oracle (``mmt-experiment``)
simulates the sequence from the true poses instead, as the grasp experiments learn in the ``true`` world.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Final

import numpy as np
from numpy.typing import ArrayLike, NDArray

from avatar_station.grasp_task import (
    MIN_XY_BOUND,
    MIN_YAW_BOUND,
    TILT_BOUND,
    GraspLearning,
    PerceptionUncertainty,
    grasp_goal_bounds,
)
from avatar_station.learning import GoalBounds, LearningLoop, LoopResult, TaskResult, UpdateReport
from avatar_station.safety import CHECK_STEP, SafetyLimits, SafetyReport, check_trajectory
from common.cost import CostWeights, acceleration_steps, rollout_cost, table_penalty
from common.dmp import Dmp
from common.messages import JobRequest
from common.scene import DEFAULT_HAND_POSE, OBJECTS, PADS, TIMESTEP, body_spec
from common.sequence import (
    PLACE_DWELL,
    PLACE_TOLERANCE,
    TILT_LIMIT,
    TOWER_DWELL,
    Step,
    StepBatch,
    StepTiming,
    TaskWorld,
    placements_hold,
    step_commands,
)
from common.vocabulary import TASKS

Array = NDArray[np.float64]
ENVELOPE_PENALTY: Final = 1.0
"""Terminal cost added to a roll-out whose commanded motion the safety envelope refuses."""
PlaceZBounds: Final = (-0.01, 0.03)
"""m: a learned place goal's height stays this close to the decoded one (below: it presses; above: drops)."""


# ---------------------------------------------------------------------------------------------- steps
@dataclass(frozen=True, eq=False)
class TaskStepPlan:
    """One step of a received task, ready to decode: its kind, the object the hand closes on or carries,
    its reference (that object, or the support) and the reference's pose when it was demonstrated, the
    step's DMP and its timing."""

    index: int
    kind: str
    obj: str
    reference: str
    demo_pose: Array
    dmp: Dmp
    timing: StepTiming

    def step(self, dwell: float = PLACE_DWELL) -> Step:
        """The step as the simulation runs it."""
        support = self.reference if self.kind == "place" else None
        return Step(self.kind, self.obj, self.timing, support, dwell=dwell)  # type: ignore[arg-type]


def task_steps(request: JobRequest) -> list[TaskStepPlan]:
    """The steps of a (validated) JobRequest, the carried object of each place filled in."""
    out: list[TaskStepPlan] = []
    held = ""
    for i, s in enumerate(request.steps()):
        if s.kind == "grasp":
            held = s.reference
        out.append(
            TaskStepPlan(
                i, s.kind, held, s.reference, np.array(s.reference_pose), s.dmp.to_dmp(), s.timing.to_sim()
            )
        )
    return out


def placed_pairs(steps: Sequence[TaskStepPlan]) -> list[tuple[str, str]]:
    """``(object, support)`` of every place of ``steps``."""
    return [(s.obj, s.reference) for s in steps if s.kind == "place"]


PoseSource = Callable[[TaskStepPlan, Mapping[str, Array]], Array]
"""Where a step's reference object is "now", to decode the step against: given the step and every body's
pose in the simulated state where it begins."""


def perceived_poses(perceived: Mapping[str, ArrayLike], steps: Sequence[TaskStepPlan]) -> PoseSource:
    """The pose source of an offline plan (module docstring): the perceived pose of a body no step before
    this one put down, else the simulated one."""
    seen = {n: np.asarray(p, dtype=float).copy() for n, p in perceived.items()}

    def source(step: TaskStepPlan, simulated: Mapping[str, Array]) -> Array:
        moved = any(s.kind == "place" and s.obj == step.reference for s in steps[: step.index])
        if moved or step.reference not in seen:
            return np.asarray(simulated[step.reference], dtype=float).copy()
        return seen[step.reference].copy()

    return source


# ---------------------------------------------------------------------------------------------- cost
@dataclass(frozen=True)
class PlaceCostWeights:
    """Weights of :func:`place_cost`: ``error`` per (placement error / ``PLACE_TOLERANCE``)², ``tilt`` per
    (tilt / ``TILT_LIMIT``)², both capped at ``cap`` tolerances; ``dropped`` when the object left the hand
    before it opened, ``off`` when it does not rest on its support, ``knocked`` when the support was
    pushed or tipped; ``table`` the hand–table penalty's weights (``common.cost``).

    Scale: a place within tolerance costs at most 0.25 + 0.25; an object that slid off a cube (its centre
    2.5 cm or more from the top centre) at least 0.69 + 1; so the penalties order failures by how bad they
    are and the error term still orders the roll-outs that all land (PI² normalises by the range)."""

    error: float = 0.25
    tilt: float = 0.25
    cap: float = 3.0
    dropped: float = 1.0
    off: float = 1.0
    knocked: float = 1.0
    table: CostWeights = field(default_factory=CostWeights)


def place_cost(metrics: Mapping[str, Array], weights: PlaceCostWeights | None = None) -> Array:
    """The terminal cost ``(B,)`` of place roll-outs from their measured quantities (module docstring)."""
    w = weights or PlaceCostWeights()
    e = np.minimum(np.asarray(metrics["placement_error"]) / PLACE_TOLERANCE, w.cap)
    t = np.minimum(np.asarray(metrics["tilt"]) / TILT_LIMIT, w.cap)
    return (
        w.error * e**2
        + w.tilt * t**2
        + w.dropped * np.asarray(metrics["dropped"])
        + w.off * (1.0 - np.asarray(metrics["on_support"]))
        + w.knocked * np.asarray(metrics["knocked"])
        + table_penalty(np.asarray(metrics["max_table_force"]), w.table)
    )


def place_goal_bounds(
    goal: ArrayLike, uncertainty: PerceptionUncertainty | None = None, *, sigmas: float = 3.0
) -> GoalBounds:
    """Limits of a learned place goal around the decoded ``goal``: x and y within ``sigmas`` standard
    deviations of the position uncertainty (at least ``MIN_XY_BOUND``), the height within
    ``PlaceZBounds`` of the decoded one and never below the safety envelope's table clearance, yaw within
    ``sigmas`` yaw deviations (at least ``MIN_YAW_BOUND``), roll and pitch within ``TILT_BOUND``."""
    g = np.asarray(goal, dtype=float)
    if g.shape != (6,) or not np.all(np.isfinite(g)):
        raise ValueError(f"goal must be a finite 6-D pose, got shape {g.shape}")
    u = uncertainty or PerceptionUncertainty()
    xy = max(sigmas * u.position, MIN_XY_BOUND)
    yaw = max(sigmas * u.yaw, MIN_YAW_BOUND)
    z_low = max(g[2] + PlaceZBounds[0], SafetyLimits().min_height)
    z_high = max(g[2] + PlaceZBounds[1], z_low)
    lower = np.array([g[0] - xy, g[1] - xy, z_low, g[3] - TILT_BOUND, g[4] - TILT_BOUND, g[5] - yaw])
    upper = np.array([g[0] + xy, g[1] + xy, z_high, g[3] + TILT_BOUND, g[4] + TILT_BOUND, g[5] + yaw])
    return GoalBounds(lower, upper)


# ---------------------------------------------------------------------------------------------- the task
Draws = Callable[[NDArray[np.int64]], Array]
"""Reference poses ``(B, 6)`` for roll-outs with seeds ``(B,)`` (a randomized world's, or a belief's)."""


@dataclass(frozen=True, eq=False)
class StepWorld:
    """Where a step's roll-outs start (module docstring): ``state`` the simulated state where the step
    begins; with ``draws`` the reference body ``reference`` is moved per roll-out to the drawn pose."""

    state: Array
    reference: str
    draws: Draws | None = None

    def states(self, world: TaskWorld, seeds: NDArray[np.int64]) -> Array:
        s = np.repeat(np.asarray(self.state, dtype=float)[None], seeds.shape[0], axis=0)
        if self.draws is None:
            return s
        return world.moved(s, self.reference, self.draws(seeds))


def gaussian_draws(pose: ArrayLike, uncertainty: PerceptionUncertainty) -> Draws:
    """Draws of a pose from the perception uncertainty (x, y and yaw), deterministic per seed."""
    centre = np.asarray(pose, dtype=float).copy()

    def draw(seeds: NDArray[np.int64]) -> Array:
        out = np.repeat(centre[None], seeds.shape[0], axis=0)
        for row, seed in zip(out, seeds, strict=True):
            noise = np.random.default_rng(int(seed)).standard_normal(3)
            row[:2] += uncertainty.position * noise[:2]
            row[5] += uncertainty.yaw * noise[2]
        return out

    return draw


class StepTask:
    """One step of a task as a learning ``Task``: trajectories → roll-outs of the step from where it begins
    → state and terminal costs (module docstring). ``check_draws`` > 1 (with ``draws``) checks the
    noise-free row against that many draws, as ``GraspTask`` does; ``limits`` is the safety envelope.

    ``place_margin``: learning a place stops only when the object lands within this fraction of
    ``PLACE_TOLERANCE`` of its support's centre. Learning stops at its first success, and a placement that
    barely passes does not stay passed (measured on the tower with its base perceived 3 cm off: cube A
    learned to 14.95 mm from B's centre was at 15.2 mm once cube C had been put on it)."""

    def __init__(
        self,
        world: TaskWorld,
        step: Step,
        start: StepWorld,
        *,
        bounds: GoalBounds | None = None,
        cost: CostWeights | None = None,
        place_weights: PlaceCostWeights | None = None,
        limits: SafetyLimits | None = None,
        check_draws: int = 1,
        check_success: float = 1.0,
        place_margin: float = 2.0 / 3.0,
    ) -> None:
        if not (0.0 < place_margin <= 1.0):
            raise ValueError(f"place_margin must be a fraction in (0, 1], got {place_margin!r}")
        self.place_margin = float(place_margin)
        self.world = world
        self.step = step
        self.start = start
        self.bounds = bounds
        self.cost = cost or CostWeights()
        self.place_weights = place_weights or PlaceCostWeights(table=self.cost)
        self.limits = limits or SafetyLimits()
        self.check_draws = check_draws if start.draws is not None else 1
        self.check_success = float(check_success)

    def goal_bounds(self) -> GoalBounds | None:
        return self.bounds

    def evaluate(self, times: Array, trajectories: Array, seeds: NDArray[np.int64]) -> TaskResult:
        t = np.asarray(times, dtype=float)
        traj = np.asarray(trajectories, dtype=float)
        s = np.asarray(seeds, dtype=np.int64)
        dt = float(t[-1] - t[0]) / (t.shape[0] - 1)
        m = self.check_draws
        if m > 1:
            draws = np.random.default_rng(int(s[0])).integers(0, 2**32, size=m, dtype=np.int64)
            traj = np.concatenate([np.repeat(traj[:1], m, axis=0), traj[1:]])
            s = np.concatenate([draws, s[1:]])
        batch = self.world.run(self.step, traj, dt, self.start.states(self.world, s))
        safe = envelope_ok(traj, dt, self.step, self.limits)
        state, terminal = self.costs(traj, dt, batch)
        terminal = terminal + ENVELOPE_PENALTY * (~safe)
        success = batch.success & safe
        if self.step.kind == "place":
            success &= batch.metrics["placement_error"] <= self.place_margin * PLACE_TOLERANCE
        metrics = {k: np.asarray(v, dtype=float) for k, v in batch.metrics.items()}
        metrics["success_rate"] = success.astype(float)
        metrics["envelope_ok"] = safe.astype(float)
        if m > 1:
            fold = {k: np.concatenate([[v[:m].mean()], v[m:]]) for k, v in metrics.items()}
            ok = success[m - 1 :].copy()
            ok[0] = fold["success_rate"][0] >= self.check_success
            return TaskResult(state[m - 1 :], np.concatenate([[terminal[:m].mean()], terminal[m:]]), ok, fold)
        return TaskResult(state, terminal, success, metrics)

    def costs(self, trajectories: Array, dt: float, batch: StepBatch) -> tuple[Array, Array]:
        """State costs ``(B, N)`` and terminal costs ``(B,)`` of a simulated batch (module docstring)."""
        if self.step.kind == "grasp":
            assert batch.grasp is not None
            terms = rollout_cost(
                trajectories, dt, batch.grasp.fingers, batch.grasp.max_table_force, cost=self.cost
            )
            return terms.accel_steps, terms.terminal
        accel = self.cost.accel * acceleration_steps(trajectories, dt)
        return accel, place_cost(batch.metrics, self.place_weights)


def envelope_ok(
    trajectories: ArrayLike, dt: float, step: Step, limits: SafetyLimits | None = None
) -> NDArray[np.bool_]:
    """Whether the safety envelope accepts each roll-out's whole commanded motion ``(B,)``."""
    return np.array([r.ok for r in envelope_reports(trajectories, dt, step, limits)])


def envelope_reports(
    trajectories: ArrayLike, dt: float, step: Step, limits: SafetyLimits | None = None
) -> list[SafetyReport]:
    """The safety envelope's verdict on each roll-out's commanded motion (the trajectory, the grip change
    and the rise), judged at the robot's command rate."""
    poses, _grips, _n, _risen = step_commands(trajectories, dt, step.kind, step.run_timing, TIMESTEP)
    every = max(round(CHECK_STEP / TIMESTEP), 1)
    return [check_trajectory(p[::every], every * TIMESTEP, limits) for p in poses]


# ---------------------------------------------------------------------------------------------- planning
@dataclass(frozen=True)
class TaskLearning:
    """How to plan a task: ``learning`` the loop's settings for every step (``GraspLearning``: learner,
    counts, exploration; its ``world`` is ``perceived`` or ``randomized`` here, see :class:`StepWorld`),
    ``uncertainty`` the perception's (the randomized world's draws and the goal bounds), ``learn`` whether
    to learn failing steps at all, ``final_dwell`` the wait after the last release of a stacking task
    (``TOWER_DWELL``), ``limits`` the safety envelope, ``nthread`` simulation threads."""

    learning: GraspLearning = field(default_factory=lambda: GraspLearning(world="perceived"))
    uncertainty: PerceptionUncertainty = field(default_factory=PerceptionUncertainty)
    learn: bool = True
    final_dwell: float = TOWER_DWELL
    limits: SafetyLimits = field(default_factory=SafetyLimits)
    nthread: int = 1
    place_margin: float = 2.0 / 3.0
    """A place learns until it lands within this fraction of the tolerance (:class:`StepTask`)."""
    check_margin: bool = False
    """Whether a place's check (the DMP alone, and the final plan) asks for the same margin: a plan that is
    to be deployed on a robot whose world the simulation only approximates should not pass by a hair."""
    max_steps: int | None = None
    """Updates at most per learned step (``None``: the loop's ``max_updates``); the exploration still
    follows the schedule of ``max_updates`` (a capped run is the start of the full one)."""
    draws: Callable[[TaskStepPlan, Array], Draws] | None = None
    """Per step, given its decoded reference pose: the draws of a randomized world (default Gaussian)."""
    progress: Callable[[TaskStepPlan, UpdateReport], None] | None = field(default=None, compare=False)
    """Told after every learning update of a step (a pipeline publishes it; raising stops the planning)."""

    def __post_init__(self) -> None:
        if self.learning.world not in ("perceived", "randomized"):
            raise ValueError("a task's steps learn in the 'perceived' or the 'randomized' world")


@dataclass(frozen=True, eq=False)
class StepPlan:
    """A planned step: the decoded DMP (start at the hand, goal moved with the reference), the reference
    pose it was decoded against, the DMP alone's check (``alone``), the final plan's simulated outcome
    (``result``), the DMP to deploy (``policy_dmp``, its trajectory at ``policy_dmp.dt``), the updates it
    took (0: the DMP alone), the learning loop's result (``None`` when it did not learn), and the safety
    envelope's verdict on the plan."""

    step: TaskStepPlan
    decoded: Dmp
    reference_pose: Array
    alone: dict[str, float | bool]
    result: dict[str, float | bool]
    policy_dmp: Dmp
    trajectory: Array
    updates: int
    loop: LoopResult | None
    safety: SafetyReport
    run: Step
    """The step as it was simulated (its dwell included): with ``trajectory`` and ``policy_dmp.dt``, what
    re-simulates it (pictures)."""

    @property
    def succeeded(self) -> bool:
        return bool(self.result["success"]) and self.safety.ok

    def to_json(self) -> dict[str, Any]:
        return {
            "index": self.step.index,
            "kind": self.step.kind,
            "object": self.step.obj,
            "reference": self.step.reference,
            "success": self.succeeded,
            "dmp_alone_success": bool(self.alone["success"]),
            "updates": self.updates,
            "safety": self.safety.ok,
            "measured": {k: _round(v) for k, v in self.result.items() if k != "success"},
        }


@dataclass(frozen=True, eq=False)
class TaskPlan:
    """A planned task: its steps, whether every step and (at the end) every placement succeeded in
    simulation (``success``), the same for the DMP alone, and the bodies' simulated end poses."""

    task_kind: str
    steps: tuple[StepPlan, ...]
    success: bool
    dmp_alone_success: bool
    end_poses: Mapping[str, Array]
    placements: tuple[dict[str, float | bool], ...]

    @property
    def updates(self) -> int:
        return sum(s.updates for s in self.steps)

    def to_json(self) -> dict[str, Any]:
        return {
            "task": self.task_kind,
            "success": self.success,
            "dmp_alone_success": self.dmp_alone_success,
            "updates": self.updates,
            "steps": [s.to_json() for s in self.steps],
            "placements": [{k: _round(v) for k, v in p.items()} for p in self.placements],
            "end_poses": {n: [round(float(v), 4) for v in p] for n, p in self.end_poses.items()},
        }


def task_world(steps: Sequence[TaskStepPlan], poses: Mapping[str, ArrayLike], nthread: int = 1) -> TaskWorld:
    """The simulated world of a task: every object and pad its steps refer to, and those in ``poses``."""
    names = [*poses, *(s.obj for s in steps), *(s.reference for s in steps)]
    objects = [n for n in dict.fromkeys(names) if n in OBJECTS]
    pads = [n for n in dict.fromkeys(names) if n in PADS]
    return TaskWorld(objects, pads, nthread=nthread)


def plan_task(
    steps: Sequence[TaskStepPlan],
    poses: Mapping[str, ArrayLike],
    source: PoseSource,
    *,
    task_kind: str = "grasp",
    hand_start: ArrayLike | None = None,
    settings: TaskLearning | None = None,
    seed: int = 0,
    world: TaskWorld | None = None,
    state: ArrayLike | None = None,
) -> TaskPlan:
    """Plan ``steps`` (module docstring). ``poses``: every body's pose where the simulation starts (the
    perceived world, or for the experiments' oracle the true one); ``source``: the pose each step is
    decoded against; ``hand_start``: where the hand is (default ``DEFAULT_HAND_POSE``); ``world``: a
    :class:`TaskWorld` to reuse (else one is built and closed); ``state``: the full physics state of
    ``world`` where the first step begins, instead of one built from ``poses`` and ``hand_start`` (a task
    planned again from the middle: the carried object in the hand, the placed cubes where they are)."""
    settings = settings or TaskLearning()
    if not steps:
        raise ValueError("a task has at least one step")
    for b in poses:
        body_spec(b)
    hand0 = np.array(DEFAULT_HAND_POSE if hand_start is None else hand_start, dtype=float)
    own = world is None
    sim = world if world is not None else task_world(steps, poses, settings.nthread)
    try:
        state0 = sim.initial_state(hand0, poses) if state is None else np.asarray(state, dtype=float).copy()
        dwells = _dwells(steps, task_kind, settings.final_dwell)
        alone = _check(sim, steps, dwells, state0, hand0, source, settings)
        plans: list[StepPlan] = []
        state, hand = state0, hand0
        first_failure = next((k for k, a in enumerate(alone) if not a.succeeded), len(steps))
        for k, step in enumerate(steps):
            if k < first_failure or not settings.learn:
                plan = alone[k]
                plans.append(plan.plan)
                state, hand = plan.end_state, plan.end_pose
                continue
            checked = _simulate_step(sim, step, dwells[k], state, hand, source, settings)
            learned = (
                checked
                if checked.succeeded
                else _learn_step(sim, step, dwells[k], checked, settings, seed + k)
            )
            plans.append(replace(learned.plan, alone=alone[k].plan.alone))
            state, hand = learned.end_state, learned.end_pose
        end = sim.body_poses(state)
        hold, measures = placements_hold(end, placed_pairs(steps))
        alone_end = sim.body_poses(alone[-1].end_state)
        alone_hold, _ = placements_hold(alone_end, placed_pairs(steps))
        return TaskPlan(
            task_kind,
            tuple(plans),
            all(p.succeeded for p in plans) and hold,
            all(a.succeeded for a in alone) and alone_hold,
            end,
            tuple(measures),
        )
    finally:
        if own:
            sim.close()


def plan_request(
    request: JobRequest,
    perceived: Mapping[str, ArrayLike],
    *,
    world_poses: Mapping[str, ArrayLike] | None = None,
    hand_start: ArrayLike | None = None,
    settings: TaskLearning | None = None,
    seed: int = 0,
) -> TaskPlan:
    """Plan a received JobRequest against ``perceived`` poses (:func:`perceived_poses`), simulating from
    ``world_poses`` (default: the perceived ones)."""
    steps = task_steps(request)
    return plan_task(
        steps,
        perceived if world_poses is None else world_poses,
        perceived_poses(perceived, steps),
        task_kind=request.task_kind,
        hand_start=hand_start,
        settings=settings,
        seed=seed,
    )


# ---------------------------------------------------------------------------------------------- helpers
@dataclass(frozen=True, eq=False)
class _Simulated:
    """A step decoded and simulated: its plan so far, and the state and commanded pose it ends at."""

    plan: StepPlan
    end_state: Array
    end_pose: Array
    start_state: Array

    @property
    def succeeded(self) -> bool:
        return self.plan.succeeded


def _dwells(steps: Sequence[TaskStepPlan], task_kind: str, final: float) -> list[float]:
    """The wait after each place: ``PLACE_DWELL``, and ``final`` after a stacking task's last release."""
    stacks = task_kind in TASKS and TASKS[task_kind].stacks
    out = [PLACE_DWELL] * len(steps)
    if stacks and steps[-1].kind == "place":
        out[-1] = max(final, PLACE_DWELL)
    return out


def _decode(step: TaskStepPlan, reference_pose: Array, hand: Array) -> Dmp:
    start, goal = step.dmp.retarget(step.demo_pose, reference_pose, start=hand)
    return replace(step.dmp, start=start, goal=goal)


def _simulate_step(
    sim: TaskWorld,
    step: TaskStepPlan,
    dwell: float,
    state: Array,
    hand: Array,
    source: PoseSource,
    settings: TaskLearning,
    policy_dmp: Dmp | None = None,
    decoded: Dmp | None = None,
    reference_pose: Array | None = None,
    updates: int = 0,
    loop: LoopResult | None = None,
) -> _Simulated:
    """Decode ``step`` from ``state`` (unless given), simulate ``policy_dmp`` (default: the decoded one)."""
    if decoded is None or reference_pose is None:
        reference_pose = source(step, sim.body_poses(state))
        decoded = _decode(step, reference_pose, hand)
    policy = decoded if policy_dmp is None else policy_dmp
    _, trajectory = policy.rollout()
    run = step.step(dwell)
    batch = sim.run(run, trajectory[None], policy.dt, state, keep_states=True)
    assert batch.final_states is not None
    (report,) = envelope_reports(trajectory[None], policy.dt, run, settings.limits)
    row = batch.row(0)
    if settings.check_margin and step.kind == "place":
        row["success"] = (
            bool(row["success"]) and row["placement_error"] <= settings.place_margin * PLACE_TOLERANCE
        )
    plan = StepPlan(step, decoded, reference_pose, row, row, policy, trajectory, updates, loop, report, run)
    return _Simulated(plan, batch.final_states[0], batch.end_poses[0], state)


def _check(
    sim: TaskWorld,
    steps: Sequence[TaskStepPlan],
    dwells: Sequence[float],
    state: Array,
    hand: Array,
    source: PoseSource,
    settings: TaskLearning,
) -> list[_Simulated]:
    """The DMP alone over the whole sequence, each step from where the one before left the world."""
    out = []
    for k, step in enumerate(steps):
        done = _simulate_step(sim, step, dwells[k], state, hand, source, settings)
        out.append(done)
        state, hand = done.end_state, done.end_pose
    return out


def _learn_step(
    sim: TaskWorld, step: TaskStepPlan, dwell: float, checked: _Simulated, settings: TaskLearning, seed: int
) -> _Simulated:
    """Learn ``step`` from the state where it begins (its failing check ``checked``), then simulate the
    learned plan from there."""
    plan = checked.plan
    decoded, reference_pose = plan.decoded, plan.reference_pose
    learning = settings.learning
    if step.kind == "grasp":
        bounds = grasp_goal_bounds(
            step.obj, decoded.goal, reference_pose, settings.uncertainty, sigmas=learning.bound_sigmas
        )
    else:
        bounds = place_goal_bounds(decoded.goal, settings.uncertainty, sigmas=learning.bound_sigmas)
    draws = None
    if learning.world == "randomized":
        make = settings.draws or (lambda _s, pose: gaussian_draws(pose, settings.uncertainty))
        draws = make(step, reference_pose)
    task = StepTask(
        sim,
        step.step(dwell),
        StepWorld(checked.start_state, step.reference, draws),
        bounds=bounds,
        limits=settings.limits,
        check_draws=learning.check_draws,
        check_success=learning.check_success,
        place_margin=settings.place_margin,
    )
    steps = None if settings.max_steps is None else settings.max_steps + 1  # update 0 is the DMP alone
    told = settings.progress
    callback = None if told is None else (lambda report: told(step, report))
    loop = LearningLoop(decoded, task, learning.loop_settings(), seed=seed, callback=callback)
    result = loop.run(max_steps=steps)
    policy = replace(decoded, weights=result.policy.weights.copy(), goal=result.policy.goal.copy())
    hand = decoded.start
    return _simulate_step(
        sim,
        step,
        dwell,
        checked.start_state,
        hand,
        lambda _s, _p: reference_pose,
        settings,
        policy_dmp=policy,
        decoded=decoded,
        reference_pose=reference_pose,
        updates=result.updates,
        loop=result,
    )


def _round(v: float | bool) -> float | bool:
    return v if isinstance(v, bool) else round(float(v), 5)


def measured(plan: TaskPlan, name: str) -> list[float]:
    """One measured quantity of every step of ``plan`` (NaN where a step does not measure it)."""
    return [float(s.result.get(name, math.nan)) for s in plan.steps]
