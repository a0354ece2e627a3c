"""Learning a grasp on the robot farm: the grasp task, its learning worlds, and the entry the pipeline calls.

The task (:class:`GraspTask`) implements the learning loop's ``Task`` protocol on top of an
:class:`~avatar_station.farm.Evaluator`: a batch of reach trajectories on the DMP's grid is simulated with
the grasp after it, and scored with ``common.cost``::

    q_t = w_a ‖ẍ_t‖² dt                  state cost per DMP step (the learners add ½ θᵀRθ dt themselves)
    φ   = Φ + P_table + P_env,  Φ = 1 − N_fingers / 5,  P_table = w_F min(F_max / F_limit, 2)²

Success is the simulator's (lifted, held by the thumb and a finger, and no hand–table force above the
limit: physically valid grasps only) **and** the safety envelope's (``avatar_station.safety``): a
roll-out whose commanded motion the envelope would refuse before a deployment (workspace, table
clearance, speed, acceleration) is no success, and ``P_env`` (``common.cost``) says so in its cost, so
what learning returns is deployable. The learned goal is bounded (:func:`grasp_goal_bounds`).

Learning worlds (docs/algorithms.md#learning-worlds), where the object stands in each roll-out
(:class:`LearningWorld`):

- ``perceived``: at the pose the avatar perceives now;
- ``randomized``: drawn per roll-out from the perception uncertainty around the perceived pose,
  deterministically from the roll-out's seed (learning a grasp robust to the uncertainty);
- ``true``: at its true pose (the paper's evaluation mode, standing in for learning on the robot);
- ``belief``: drawn per roll-out by weight from the avatar's belief about the object
  (:class:`~avatar_station.belief.Belief`, docs/architecture.md#what-knows-the-truth), deterministically from
  the roll-out's seed; the
  noise-free policy is checked on several draws (robust success, as in ``randomized``).

:func:`learn_grasp` is what the avatar pipeline and the experiments call: the received DMP decoded for the
perceived object and the hand's start (goal transform), then the learning loop on the farm until the
noise-free policy succeeds in the chosen world. Update 0 is the DMP alone, so a grasp that needs no
learning costs one batch. The loop is resumable: pass back a checkpointed ``loop.state()``.

Defaults (:class:`GraspLearning`), chosen on the floating-hand box scene (see its docstring for why).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from types import MappingProxyType
from typing import Any, Final

import numpy as np
from numpy.typing import ArrayLike, NDArray

from avatar_station.belief import Belief
from avatar_station.farm.base import Evaluator
from avatar_station.learning import (
    ExplorationSettings,
    GoalBounds,
    LearningLoop,
    LoopResult,
    LoopSettings,
    Policy,
    TaskResult,
    UpdateReport,
    learner_implementation,
)
from avatar_station.learning.loop import LearnerSettings
from avatar_station.safety import EnvelopeBatch, SafetyLimits, check_deployments
from common.cost import CostTerms, CostWeights, rollout_cost
from common.dmp import Dmp
from common.messages import TaskSettings
from common.scene import OBJECTS, resolve_object
from common.sim import GraspResult, GraspTiming
from common.vocabulary import DEFAULT_LEARNER, LEARNERS, WORLDS
from common.workspace import check_pose

Array = NDArray[np.float64]
World = str
"""A learning world's name (``common.vocabulary.WORLDS``, or :data:`BELIEF_WORLD`)."""
BELIEF_WORLD = "belief"
"""Roll-outs drawn from the avatar's belief (docs/architecture.md#what-knows-the-truth). Not in
``common.vocabulary.WORLDS`` yet: no job
and no config can ask for it until the pipeline holds a belief about the object; the grasp task takes it."""
ROBUST_WORLDS: tuple[str, ...] = ("randomized", BELIEF_WORLD)  # their check runs on several draws
TILT_BOUND = 0.15  # rad: roll and pitch of the learned goal stay this close to the decoded top grasp
MIN_XY_BOUND = 0.02  # m: the learned goal may always move this far in x and y
MIN_YAW_BOUND = 0.15  # rad: … and turn this far in yaw
OPTIONAL_METRICS = ("ik_error", "ik_rot_error", "joint_margin")


# ---------------------------------------------------------------------------------------------- worlds
@dataclass(frozen=True)
class PerceptionUncertainty:
    """How uncertain the perceived object pose is: standard deviations of its horizontal position
    (metres, per axis) and of its yaw (radians)."""

    position: float = 0.0
    yaw: float = 0.0

    def __post_init__(self) -> None:
        for name in ("position", "yaw"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ValueError(f"uncertainty {name} must be a non-negative finite number, got {value!r}")


@dataclass(frozen=True, eq=False)
class LearningWorld:
    """Where the target object stands in the roll-outs of one learning world (module docstring)."""

    kind: World
    perceived: Array
    true: Array | None = None
    uncertainty: PerceptionUncertainty = field(default_factory=PerceptionUncertainty)
    belief: Belief | None = None

    def __post_init__(self) -> None:
        if self.kind not in WORLDS and self.kind != BELIEF_WORLD:
            raise ValueError(
                f"learning world must be one of {(*WORLDS.names(), BELIEF_WORLD)}, got {self.kind!r}"
            )
        object.__setattr__(self, "perceived", check_pose("perceived pose", self.perceived))
        if self.true is not None:
            object.__setattr__(self, "true", check_pose("true pose", self.true))
        elif self.kind == "true":
            raise ValueError("the 'true' learning world needs the object's true pose")
        if self.belief is not None and not isinstance(self.belief, Belief):
            raise ValueError(f"belief must be a Belief, got {type(self.belief).__name__}")
        if self.kind == BELIEF_WORLD and self.belief is None:
            raise ValueError("the 'belief' learning world needs the avatar's belief about the object")

    def object_poses(self, seeds: ArrayLike) -> Array:
        """The object's pose ``(B, 6)`` for roll-outs with ``seeds`` ``(B,)``."""
        s = np.asarray(seeds)
        if s.ndim != 1 or not np.issubdtype(s.dtype, np.integer):
            raise ValueError(f"seeds must be a 1-D integer array, got {s.dtype} {s.shape}")
        if self.kind == "true":
            assert self.true is not None
            return np.repeat(self.true[None], s.shape[0], axis=0)
        if self.kind == BELIEF_WORLD:
            assert self.belief is not None
            return self.belief.poses(s)
        poses = np.repeat(self.perceived[None], s.shape[0], axis=0)
        if self.kind == "randomized":
            u = self.uncertainty
            for row, seed in zip(poses, s, strict=True):
                noise = np.random.default_rng(int(seed)).standard_normal(3)
                row[:2] += u.position * noise[:2]
                row[5] += u.yaw * noise[2]
        return poses


def grasp_goal_bounds(
    target: str,
    goal: ArrayLike,
    object_pose: ArrayLike,
    uncertainty: PerceptionUncertainty | None = None,
    *,
    sigmas: float = 3.0,
) -> GoalBounds:
    """Limits of a learned grasp goal around the decoded ``goal`` (physically valid grasps only).

    x and y within ``sigmas`` standard deviations of the position uncertainty (at least
    ``MIN_XY_BOUND``); z within half the object's height of the decoded (demonstrated) grasp height, and
    never lower than the safety envelope's table clearance above the table the object stands on; yaw
    within ``sigmas`` yaw deviations (at least ``MIN_YAW_BOUND``); roll and pitch within ``TILT_BOUND``.
    """
    spec = OBJECTS[resolve_object(target)]
    g = check_pose("goal", goal)
    obj = check_pose("object pose", object_pose)
    u = uncertainty or PerceptionUncertainty()
    if not (math.isfinite(sigmas) and sigmas > 0):
        raise ValueError(f"sigmas must be positive, got {sigmas!r}")
    xy = max(sigmas * u.position, MIN_XY_BOUND)
    yaw = max(sigmas * u.yaw, MIN_YAW_BOUND)
    table = obj[2] - spec.rest_height
    floor = table + SafetyLimits().min_height
    z_low = max(g[2] - spec.half_height, floor)
    z_high = max(g[2] + spec.half_height, z_low)
    lower = np.array([g[0] - xy, g[1] - xy, z_low, g[3] - TILT_BOUND, g[4] - TILT_BOUND, g[5] - yaw])
    upper = np.array([g[0] + xy, g[1] + xy, z_high, g[3] + TILT_BOUND, g[4] + TILT_BOUND, g[5] + yaw])
    return GoalBounds(lower, upper)


# ---------------------------------------------------------------------------------------------- the task
class GraspTask:
    """The grasp as a learning ``Task``: trajectories → farm roll-outs → state and terminal costs.

    ``evaluator`` runs the roll-outs, ``target`` names the object, ``timing`` the grasp after the reach,
    ``world`` places the object per roll-out, ``bounds`` limits the learned goal (``None``: unbounded),
    ``cost`` weighs acceleration, table force and envelope excess (its control weight is ignored: the
    learners add it). ``envelope``: the safety envelope's limits every roll-out must keep to count as a
    success (``True``: the default :class:`~avatar_station.safety.SafetyLimits`, what the pipeline
    deploys through; ``False``: not judged, the behaviour before the envelope was a constraint).

    In the ``randomized`` and ``belief`` worlds one draw of the object pose says little about whether the
    noise-free policy (row 0, the loop's stopping test) is robust: a lucky draw would stop learning at
    once. With ``check_draws > 1`` row 0 is therefore simulated against that many draws (from its seed);
    its success is "succeeds in at least ``check_success`` of them", its costs and metrics are their
    means, and the metric ``success_rate`` says how often it grasped. Exploration roll-outs keep one draw
    each.
    """

    def __init__(
        self,
        evaluator: Evaluator,
        target: str,
        timing: GraspTiming,
        world: LearningWorld,
        *,
        bounds: GoalBounds | None = None,
        cost: CostWeights | None = None,
        check_draws: int = 1,
        check_success: float = 1.0,
        envelope: SafetyLimits | bool = True,
    ) -> None:
        if not isinstance(envelope, SafetyLimits | bool):
            raise ValueError(f"envelope must be SafetyLimits or a bool, got {type(envelope).__name__}")
        if not isinstance(timing, GraspTiming):
            raise ValueError(f"timing must be a GraspTiming, got {type(timing).__name__}")
        if not isinstance(check_draws, int) or isinstance(check_draws, bool) or check_draws < 1:
            raise ValueError(f"check_draws must be a positive integer, got {check_draws!r}")
        if not (isinstance(check_success, int | float) and 0.0 < check_success <= 1.0):
            raise ValueError(f"check_success must be a fraction in (0, 1], got {check_success!r}")
        self.evaluator = evaluator
        self.target = resolve_object(target)
        self.timing = timing
        self.world = world
        self.bounds = bounds
        self.cost = cost or CostWeights()
        self.check_draws = check_draws if world.kind in ROBUST_WORLDS else 1
        self.check_success = float(check_success)
        self.envelope: SafetyLimits | None = (
            envelope if isinstance(envelope, SafetyLimits) else SafetyLimits() if envelope else None
        )

    def goal_bounds(self) -> GoalBounds | None:
        return self.bounds

    def evaluate(self, times: Array, trajectories: Array, seeds: NDArray[np.int64]) -> TaskResult:
        """Simulate and score ``trajectories`` ``(B, N, 6)`` on the grid ``times`` ``(N,)``."""
        _, traj, s, _ = self._check(times, trajectories, seeds)
        m = self.check_draws
        if m > 1:  # row 0 against m draws of its own
            draws = np.random.default_rng(int(s[0])).integers(0, 2**32, size=m, dtype=np.int64)
            traj = np.concatenate([np.repeat(traj[:1], m, axis=0), traj[1:]])
            s = np.concatenate([draws, s[1:]])
        result, terms, judged = self._simulate(times, traj, s)
        deployable = None if judged is None else judged.ok
        grasped = result.success if deployable is None else result.success & deployable
        metrics = {
            "fingers": result.fingers.astype(float),
            "fingers_end": result.fingers_end.astype(float),
            "lift": result.lift,
            "displacement": result.displacement,
            "max_table_force": result.max_table_force,
            "max_object_force": result.max_object_force,
            "table_penalty": terms.table,
            "accel": terms.accel,
            "success_rate": grasped.astype(float),
        }
        if deployable is not None:
            metrics["envelope_penalty"] = np.asarray(terms.envelope, dtype=float)
            metrics["deployable"] = deployable.astype(float)
        for name in OPTIONAL_METRICS:  # the arm scene's inverse-kinematics residuals, when present
            value = getattr(result, name, None)
            if value is not None:
                metrics[name] = np.asarray(value, dtype=float)
        metrics = {k: _first_mean(v, m) for k, v in metrics.items()}
        success = grasped[m - 1 :].copy()
        success[0] = metrics["success_rate"][0] >= self.check_success
        return TaskResult(terms.accel_steps[m - 1 :], _first_mean(terms.terminal, m), success, metrics)

    def simulate(
        self, times: ArrayLike, trajectories: ArrayLike, seeds: ArrayLike
    ) -> tuple[GraspResult, CostTerms]:
        """The raw outcome and cost terms of a batch, one object pose per roll-out (from its seed); the
        terms include the envelope's penalty when the task judges the envelope."""
        result, terms, _ = self._simulate(times, trajectories, seeds)
        return result, terms

    def _simulate(
        self, times: ArrayLike, trajectories: ArrayLike, seeds: ArrayLike
    ) -> tuple[GraspResult, CostTerms, EnvelopeBatch | None]:
        _, traj, s, dt = self._check(times, trajectories, seeds)
        objects = self.world.object_poses(s)
        result = self.evaluator.evaluate(self.target, traj, dt, self.timing, objects)
        if len(result) != traj.shape[0]:
            raise RuntimeError(f"the evaluator returned {len(result)} results for {traj.shape[0]} roll-outs")
        judged = None if self.envelope is None else self.judge(traj, dt)
        terms = rollout_cost(
            traj,
            dt,
            result.fingers,
            result.max_table_force,
            cost=self.cost,
            envelope_excess=None if judged is None else judged.total_excess,
        )
        return result, terms, judged

    def judge(self, trajectories: Array, dt: float) -> EnvelopeBatch:
        """The safety envelope's verdict on each roll-out's whole commanded motion (reach, close, lift)."""
        return check_deployments(trajectories, dt, self.timing, self.envelope)

    @staticmethod
    def _check(
        times: ArrayLike, trajectories: ArrayLike, seeds: ArrayLike
    ) -> tuple[Array, Array, NDArray[Any], float]:
        t = np.asarray(times, dtype=float)
        traj = np.asarray(trajectories, dtype=float)
        s = np.asarray(seeds)
        if t.ndim != 1 or t.shape[0] < 2 or not np.all(np.isfinite(t)):
            raise ValueError(f"times must be a finite 1-D grid of at least 2 steps, got shape {t.shape}")
        if traj.ndim != 3 or traj.shape[1:] != (t.shape[0], 6) or traj.shape[0] < 1:
            raise ValueError(
                f"trajectories must have shape (B, {t.shape[0]}, 6) on the grid, got {traj.shape}"
            )
        if s.shape != (traj.shape[0],) or not np.issubdtype(s.dtype, np.integer):
            raise ValueError(
                f"seeds must be ({traj.shape[0]},) integers, one per roll-out, got {s.dtype} {s.shape}"
            )
        dt = float(t[-1] - t[0]) / (t.shape[0] - 1)
        if not (dt > 0 and np.allclose(np.diff(t), dt, rtol=1e-6, atol=1e-12)):
            raise ValueError("times must be a uniform, increasing grid")
        return t, traj, s, dt


def _first_mean(a: Array, m: int) -> Array:
    """``a`` with its first ``m`` rows replaced by their mean (row 0's draws folded into one row)."""
    a = np.asarray(a, dtype=float)
    return a if m == 1 else np.concatenate([[a[:m].mean()], a[m:]])


# ---------------------------------------------------------------------------------------------- learning
TASK_FIELDS: Final[Mapping[str, str]] = MappingProxyType(
    {
        "learner": "learner",
        "max_updates": "max_updates",
        "rollouts_per_update": "n_rollouts",
        "goal_learning": "learn_goal",
        "exploration_position": "shape_std",
        "exploration_orientation": "shape_angle_std",
        "exploration_goal": "goal_std",
        "learning_world": "world",
    }
)
"""Wire name (``TaskSettings``, which cannot rename its fields within schema version 1) → the
:class:`GraspLearning` field it sets. ``seed`` and ``max_attempts`` are the job's, not the learning's."""
JOB_FIELDS: Final = frozenset({"seed", "max_attempts"})


@dataclass(frozen=True)
class GraspLearning:
    """How to learn a grasp (exploration levels in metres and radians at the first update).

    Defaults, measured on the floating-hand box scene (see the module and test docs):

    - ``pi2`` with goal learning, 7 roll-outs + 2 reused, at most 100 updates (the paper's loop);
    - goal exploration 4 cm in x and y (the paper's 0.04 read as metres): it exceeds the 3–5 cm
      perception errors that break the DMP alone, so the first roll-outs already find contact; 1 cm in z
      (the height band is 7 cm at most and the table is below); no yaw unless the yaw is uncertain;
    - shape exploration 1 cm / 0.01 rad peak deviation: it barely moves the end pose (the forcing term
      fades with the phase) and more makes the acceleration term rival a finger;
    - ``control_cost`` r = 1e-8 (``R = r I``): with the box DMP's weights (‖θ‖² ≈ 3.3·10⁶ over its 2 s
      reach) the control term ``N dt ½ r ‖θ‖²`` is ≈ 0.033, and under this exploration it differs between
      roll-outs by ≈ 4·10⁻⁴ (standard deviation), a quarter of the acceleration term's spread (≈ 1.4·10⁻³
      around 0.012) and a five-hundredth of one finger of Φ (0.2): it orders roll-outs that tie on Φ and
      never hides Φ (a larger r also pulls the weights towards zero, flattening the demonstrated descent);
    - ``world`` ``randomized``: the one a real robot can learn in (``true`` is for experiments). Its
      stopping test checks the noise-free policy on ``check_draws`` = 8 draws and asks for a grasp in
      ``check_success`` = 75 % of them (one draw would stop on luck). Measured with a 3 cm position
      uncertainty, learning there does not make the grasp more robust than the DMP decoded at the
      perceived pose (which is centred in the uncertainty); with 1.5 cm the DMP alone passes the check;
    - ``envelope``: a roll-out the safety envelope would refuse is no success and pays ``P_env``
      (module docstring), so the plan learning returns is one the pipeline can deploy.

    The field names are the project's names for these settings (the learning loop, the exploration and
    the experiments use the same ones). A job's wire settings (``common.messages.TaskSettings``, schema
    version 1) spell some of them differently; :data:`TASK_FIELDS` maps them, once, and
    :meth:`from_task` applies it.
    """

    learner: str = DEFAULT_LEARNER
    world: World = "randomized"
    max_updates: int = 100
    n_rollouts: int = 7
    n_reuse: int = 2
    learn_goal: bool = True
    goal_std: float = 0.04
    goal_z_std: float = 0.01
    goal_yaw_std: float = 0.0
    shape_std: float = 0.01
    shape_angle_std: float = 0.01
    action_std: float = 0.01
    action_angle_std: float = 0.02
    action_time_constant: float = 0.1
    control_cost: float = 1e-8
    h: float = 10.0
    bound_sigmas: float = 3.0
    check_draws: int = 8
    check_success: float = 0.75
    learner_settings: LearnerSettings | None = None
    envelope: bool = True

    def __post_init__(self) -> None:
        if self.world not in WORLDS and self.world != BELIEF_WORLD:
            raise ValueError(f"world must be one of {(*WORLDS.names(), BELIEF_WORLD)}, got {self.world!r}")
        for name in (
            "goal_std",
            "goal_z_std",
            "goal_yaw_std",
            "shape_std",
            "shape_angle_std",
            "action_std",
            "action_angle_std",
            "action_time_constant",
        ):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ValueError(f"GraspLearning.{name} must be a non-negative finite number, got {value!r}")
        if (
            not isinstance(self.check_draws, int)
            or isinstance(self.check_draws, bool)
            or self.check_draws < 1
        ):
            raise ValueError(
                f"GraspLearning.check_draws must be a positive integer, got {self.check_draws!r}"
            )
        if not (isinstance(self.check_success, int | float) and 0.0 < self.check_success <= 1.0):
            raise ValueError(f"GraspLearning.check_success must be in (0, 1], got {self.check_success!r}")
        if not isinstance(self.envelope, bool):
            raise ValueError(f"GraspLearning.envelope must be true or false, got {self.envelope!r}")
        self.loop_settings()  # validates the rest (learner, counts, goal learning only if it can)

    @classmethod
    def from_task(
        cls,
        task: TaskSettings,
        *,
        world: str | None = None,
        learn_goal: bool | None = None,
        max_updates: int | None = None,
    ) -> GraspLearning:
        """The learning a job's wire settings ask for (:data:`TASK_FIELDS`), with the avatar's own
        ``world``, ``learn_goal`` and ``max_updates`` where given (re-planning after a failed deployment).
        Goal learning is asked of a learner only if it can learn the goal (every registered learner can;
        eNAC learns it from its action noise); the other settings keep these defaults."""
        values: dict[str, Any] = {ours: getattr(task, wire) for wire, ours in TASK_FIELDS.items()}
        overrides = {"world": world, "learn_goal": learn_goal, "max_updates": max_updates}
        values.update({k: v for k, v in overrides.items() if v is not None})
        values["learn_goal"] = values["learn_goal"] and LEARNERS[values["learner"]].learns_goal
        return cls(**values)

    def loop_settings(self) -> LoopSettings:
        """The learning loop's settings for these choices (``h`` goes to the learners that have one)."""
        settings = self.learner_settings
        if settings is None and self.learner in LEARNERS:
            settings = learner_implementation(self.learner).make_settings(h=self.h)
        p, a = self.shape_std, self.shape_angle_std
        exploration = ExplorationSettings(
            shape_std=(p, p, p, a, a, a),
            learn_goal=self.learn_goal,
            goal_std=(self.goal_std, self.goal_std, self.goal_z_std, 0.0, 0.0, self.goal_yaw_std),
            action_std=(self.action_std,) * 3 + (self.action_angle_std,) * 3,
            action_time_constant=self.action_time_constant,
        )
        return LoopSettings(
            learner=self.learner,
            learner_settings=settings,
            exploration=exploration,
            control_cost=self.control_cost,
            n_rollouts=self.n_rollouts,
            n_reuse=self.n_reuse,
            max_updates=self.max_updates,
        )


@dataclass(frozen=True, eq=False)
class GraspSetup:
    """What the avatar knows when it plans: the object (name or kind), where the hand is now, where the
    object stood at demo time, where it is perceived now (and truly is, for the ``true`` world), how
    uncertain the perception is, the grasp timing that came with the demonstration, and (for the
    ``belief`` world) the avatar's belief about the object (:func:`belief_setup` makes such a setup)."""

    target: str
    hand_start: Array
    demo_object_pose: Array
    perceived_pose: Array
    timing: GraspTiming
    true_pose: Array | None = None
    uncertainty: PerceptionUncertainty = field(default_factory=PerceptionUncertainty)
    belief: Belief | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "target", resolve_object(self.target))
        for name in ("hand_start", "demo_object_pose", "perceived_pose"):
            object.__setattr__(self, name, check_pose(name, getattr(self, name)))
        if self.true_pose is not None:
            object.__setattr__(self, "true_pose", check_pose("true_pose", self.true_pose))
        if not isinstance(self.timing, GraspTiming):
            raise ValueError(f"timing must be a GraspTiming, got {type(self.timing).__name__}")
        if not isinstance(self.uncertainty, PerceptionUncertainty):
            raise ValueError(f"uncertainty must be a PerceptionUncertainty, got {self.uncertainty!r}")

    def world(self, kind: World) -> LearningWorld:
        return LearningWorld(kind, self.perceived_pose, self.true_pose, self.uncertainty, self.belief)


def belief_setup(setup: GraspSetup, belief: Belief) -> GraspSetup:
    """``setup`` planned from ``belief``: the grasp decoded for the belief's mean pose, the learned goal
    bounded by its spread (:func:`grasp_goal_bounds`: ``bound_sigmas`` standard deviations, at least
    ``MIN_XY_BOUND``), and the ``belief`` world's draws taken from it. The true pose is dropped: a plan
    from the belief never needs it."""
    if not isinstance(belief, Belief):
        raise ValueError(f"belief must be a Belief, got {type(belief).__name__}")
    std = belief.std
    return replace(
        setup,
        perceived_pose=belief.mean_pose(),
        true_pose=None,
        uncertainty=PerceptionUncertainty(position=float(max(std[0], std[1])), yaw=float(std[2])),
        belief=belief,
    )


Progress = Callable[[UpdateReport, LearningLoop], None]


@dataclass(frozen=True, eq=False)
class GraspProblem:
    """A decoded grasp ready to learn: the DMP (start at the hand, goal moved with the perceived object),
    the task on the farm, the loop settings and the goal bounds."""

    dmp: Dmp
    task: GraspTask
    settings: LoopSettings
    bounds: GoalBounds

    def loop(
        self, seed: int = 0, progress: Progress | None = None, state: Mapping[str, Any] | None = None
    ) -> LearningLoop:
        """A fresh learning loop (``seed``), or one continuing from a checkpointed ``state``.

        ``progress(report, loop)`` runs after every committed update; ``loop.state()`` may be saved there.
        """
        if state is None:
            loop = LearningLoop(self.dmp, self.task, self.settings, seed=seed)
        else:
            loop = LearningLoop.restore(self.dmp, self.task, self.settings, state)
        if progress is not None:
            loop.callback = lambda report: progress(report, loop)
        return loop

    def trajectory(self, policy: Policy) -> Array:
        """The reach ``(N, 6)`` of ``policy`` from the decoded start."""
        return self.dmp.rollout_batch(policy.weights[None], policy.goal[None])[0]


@dataclass(frozen=True, eq=False)
class GraspPlan:
    """The outcome of :func:`learn_grasp`: the decoded DMP, the loop's result, the DMP with the final
    policy (what to deploy or send on), its reach ``trajectory`` ``(N, 6)`` at ``dmp.dt``, and the world
    it was learned in. ``succeeded``: the final policy grasped in that world."""

    dmp: Dmp
    result: LoopResult
    policy_dmp: Dmp
    trajectory: Array
    world: World
    bounds: GoalBounds

    @property
    def succeeded(self) -> bool:
        return self.result.succeeded

    @property
    def updates(self) -> int:
        """Learner updates it took (0: the DMP alone grasped)."""
        return self.result.updates


def decode(dmp: Dmp, setup: GraspSetup) -> Dmp:
    """The received DMP with its start at the hand and its goal moved with the object (demo → perceived)."""
    start, goal = dmp.retarget(setup.demo_object_pose, setup.perceived_pose, start=setup.hand_start)
    return replace(dmp, start=start, goal=goal)


def grasp_problem(
    dmp: Dmp, setup: GraspSetup, evaluator: Evaluator, learning: GraspLearning | None = None
) -> GraspProblem:
    """Decode ``dmp`` for ``setup`` and build the task and loop settings of ``learning``."""
    learning = learning or GraspLearning()
    decoded = decode(dmp, setup)
    bounds = grasp_goal_bounds(
        setup.target, decoded.goal, setup.perceived_pose, setup.uncertainty, sigmas=learning.bound_sigmas
    )
    task = GraspTask(
        evaluator,
        setup.target,
        setup.timing,
        setup.world(learning.world),
        bounds=bounds,
        check_draws=learning.check_draws,
        check_success=learning.check_success,
        envelope=learning.envelope,
    )
    return GraspProblem(decoded, task, learning.loop_settings(), bounds)


def learn_grasp(
    dmp: Dmp,
    setup: GraspSetup,
    evaluator: Evaluator,
    learning: GraspLearning | None = None,
    *,
    seed: int = 0,
    progress: Progress | None = None,
    state: Mapping[str, Any] | None = None,
) -> GraspPlan:
    """Decode ``dmp`` for ``setup`` and learn on ``evaluator`` until the grasp succeeds in
    ``learning.world`` or the updates run out; resume from ``state`` (a checkpointed ``loop.state()``)."""
    learning = learning or GraspLearning()
    problem = grasp_problem(dmp, setup, evaluator, learning)
    result = problem.loop(seed, progress, state).run()
    policy_dmp = replace(problem.dmp, weights=result.policy.weights.copy(), goal=result.policy.goal.copy())
    return GraspPlan(
        problem.dmp,
        result,
        policy_dmp,
        problem.trajectory(result.policy),
        learning.world,
        problem.bounds,
    )
