"""The learning loop: a learner, a task and a DMP, with the paper's defaults, resumable after any update.

Update ``i`` (``i = 0, 1, …``) is one task call on one batch: row 0 is the noise-free policy ``θ_i``,
rows 1… are ``n_rollouts`` new roll-outs around it at exploration level ``γ_i``. If the noise-free policy
succeeds the loop stops (update 0 is the DMP alone: if it succeeds there is no learning). Otherwise the
learner turns the new roll-outs plus the ``n_reuse`` best roll-outs of the previous update (``ε``
recomputed against the current mean, costs re-used, not re-run) into ``θ_{i+1}``, and the best
``n_reuse`` of those roll-outs are kept for the next update. Update ``max_updates`` evaluates the last
policy without exploring. Defaults: 7 new roll-outs, 2 reused, 100 updates, linear decay with floor 0.1.

Randomness: one ``numpy.random.Generator`` from the job seed. Each update draws, in order, one task seed
per batch row (``[0, 2³²)``), then the exploration noise. :meth:`LearningLoop.state` is a plain dict of
lists, floats, ints, bools and strings (JSON and msgpack friendly, no NaN) holding the generator state,
the policy, the kept roll-outs with their costs, the update index and the history; a loop restored from it
(:meth:`LearningLoop.restore`) continues bit-identically to one that never stopped.
"""

from __future__ import annotations

import dataclasses
import functools
import importlib
import json
import logging
import math
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from avatar_station.learning.exploration import (
    ActionNoise,
    ExplorationSettings,
    decay,
    sample_actions,
    sample_parameters,
    weight_std,
)
from avatar_station.learning.policy import Policy, PolicyBasis
from avatar_station.learning.rollouts import Costs, RollOuts, control_costs, total_costs
from avatar_station.learning.task import GoalBounds, Task, check_result
from common.dmp import N_DIMS, Dmp
from common.vocabulary import DEFAULT_LEARNER, LEARNERS, Exploration, Learner

logger = logging.getLogger(__name__)

Array = NDArray[np.float64]
LearnerSettings = Any
"""A learner's settings: an instance of its module's ``SETTINGS`` dataclass."""
Update = Callable[[Policy, RollOuts, Costs, PolicyBasis, Any], Policy]
STATE_FORMAT = "mmt.learning.loop/2"
"""The format of :meth:`LearningLoop.state`; states of older formats are upgraded (:func:`upgrade_state`)."""


@dataclass(frozen=True)
class LearnerImplementation:
    """A registered learner (``common.vocabulary.LEARNERS``) with its module's ``SETTINGS`` and ``UPDATE``."""

    entry: Learner
    settings: type
    update: Update

    def make_settings(self, **shared: Any) -> LearnerSettings:
        """Its settings with the defaults, except the ``shared`` knobs its settings have a field for (e.g.
        the temperature ``h`` of the learners that weight roll-outs by exponentiated cost)."""
        names = {f.name for f in dataclasses.fields(self.settings)}
        return self.settings(**{k: v for k, v in shared.items() if k in names})


def learner_implementation(name: str) -> LearnerImplementation:
    """The learner registered as ``name``, its module imported (``UnknownName`` if there is none)."""
    return _implementation(LEARNERS[name])


@functools.cache
def _implementation(entry: Learner) -> LearnerImplementation:
    module = importlib.import_module(entry.module)
    settings, update = getattr(module, "SETTINGS", None), getattr(module, "UPDATE", None)
    if not (isinstance(settings, type) and dataclasses.is_dataclass(settings) and callable(update)):
        raise TypeError(
            f"learner {entry.name!r}: module {entry.module} must define SETTINGS (its settings dataclass) "
            "and UPDATE (its update function)"
        )
    return LearnerImplementation(entry, settings, update)


def learner_update(
    name: str,
    policy: Policy,
    rollouts: RollOuts,
    costs: Costs,
    basis: PolicyBasis,
    settings: LearnerSettings,
) -> Policy:
    """One update of the learner registered as ``name`` with its ``settings``."""
    impl = learner_implementation(name)
    if not isinstance(settings, impl.settings):
        raise ValueError(f"learner {name!r} takes {impl.settings.__name__}, got {type(settings).__name__}")
    return impl.update(policy, rollouts, costs, basis, settings)


@dataclass(frozen=True)
class LoopSettings:
    """The loop's configuration: the learner (a name in ``common.vocabulary.LEARNERS``) and its settings
    (default: its defaults), the exploration, the control cost and the update counts.

    ``control_cost`` is ``r`` in ``R = r I_K``: the weight of ``½ θᵀRθ`` per second of trajectory. Its
    default (1e-8) suits weights of order 10–100 (a DMP fitted to a reach of tens of centimetres in a few
    seconds): the term then changes by about a thousandth between roll-outs, so it breaks ties without
    hiding the task's cost. Scale it with the task.
    """

    learner: str = DEFAULT_LEARNER
    learner_settings: LearnerSettings | None = None
    exploration: ExplorationSettings = field(default_factory=ExplorationSettings)
    control_cost: float = 1e-8
    n_rollouts: int = 7
    n_reuse: int = 2
    max_updates: int = 100

    def __post_init__(self) -> None:
        if self.learner not in LEARNERS:
            raise ValueError(f"learner must be one of {LEARNERS.names()}, got {self.learner!r}")
        impl = learner_implementation(self.learner)
        kind = impl.settings
        if self.learner_settings is None:
            object.__setattr__(self, "learner_settings", kind())
        elif not isinstance(self.learner_settings, kind):
            got = type(self.learner_settings).__name__
            raise ValueError(f"learner {self.learner!r} takes {kind.__name__}, got {got}")
        if not (math.isfinite(self.control_cost) and self.control_cost >= 0):
            raise ValueError(f"control_cost must be non-negative and finite, got {self.control_cost!r}")
        for name, low in (("n_rollouts", 1), ("n_reuse", 0), ("max_updates", 0)):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < low:
                raise ValueError(f"{name} must be an integer >= {low}, got {value!r}")
        entry = impl.entry
        if self.exploration.learn_goal and not entry.learns_goal:
            able = ", ".join(e.name for e in LEARNERS if e.learns_goal)
            raise ValueError(f"{entry.label} learns the shape only: turn learn_goal off or pick {able}")
        if self.n_rollouts < entry.min_rollouts:
            raise ValueError(f"{entry.label} needs at least {entry.min_rollouts} roll-outs per update")

    def to_plain(self) -> dict[str, Any]:
        """Plain, JSON-normalised form (tuples become lists), used to check a restored state's settings."""
        return json.loads(json.dumps(dataclasses.asdict(self)))


@dataclass(frozen=True)
class UpdateReport:
    """What one update did. Costs are totals ``J`` (state, terminal and control). ``rollout_costs``: the
    new roll-outs of this update; ``reused_costs``: those kept from the previous one; ``best_cost``: the
    lowest of these and the noise-free policy's ``mean_cost``. ``success``, ``fingers`` and ``metrics`` are
    the noise-free policy's (``fingers`` from the task's metric of that name, ``None`` if it has none).
    ``gamma`` is the exploration level (variance scale); ``wall_time`` seconds for the whole update."""

    update: int
    rollout_costs: tuple[float, ...]
    reused_costs: tuple[float, ...]
    best_cost: float
    mean_cost: float
    fingers: float | None
    success: bool
    gamma: float
    wall_time: float
    metrics: Mapping[str, float | None] = field(default_factory=dict)

    def to_plain(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["rollout_costs"] = list(self.rollout_costs)
        d["reused_costs"] = list(self.reused_costs)
        d["metrics"] = dict(self.metrics)
        return d

    @classmethod
    def from_plain(cls, d: Mapping[str, Any]) -> UpdateReport:
        try:
            return cls(
                update=int(d["update"]),
                rollout_costs=tuple(float(x) for x in d["rollout_costs"]),
                reused_costs=tuple(float(x) for x in d["reused_costs"]),
                best_cost=float(d["best_cost"]),
                mean_cost=float(d["mean_cost"]),
                fingers=None if d["fingers"] is None else float(d["fingers"]),
                success=bool(d["success"]),
                gamma=float(d["gamma"]),
                wall_time=float(d["wall_time"]),
                metrics={str(k): None if v is None else float(v) for k, v in d["metrics"].items()},
            )
        except KeyError as exc:
            raise ValueError(f"update report lacks {exc.args[0]!r}") from exc


@dataclass(frozen=True)
class LoopResult:
    """The outcome: the last evaluated policy, whether it succeeded, the index of its update (the number
    of learner updates it took) and every update's report."""

    policy: Policy
    succeeded: bool
    updates: int
    history: tuple[UpdateReport, ...]


class LearningLoop:
    """Runs updates until the noise-free policy succeeds or ``max_updates`` is reached.

    ``callback(report)`` is called after every update, once the loop's state already includes it, so a
    callback may checkpoint :meth:`state`.
    """

    def __init__(
        self,
        dmp: Dmp,
        task: Task,
        settings: LoopSettings | None = None,
        *,
        seed: int = 0,
        initial_policy: Policy | None = None,
        callback: Callable[[UpdateReport], None] | None = None,
    ) -> None:
        self.settings = settings or LoopSettings()
        self.task = task
        self.basis = PolicyBasis.from_dmp(dmp)
        self.callback = callback
        self._bounds = task.goal_bounds()
        if self._bounds is not None and not isinstance(self._bounds, GoalBounds):
            raise ValueError(
                f"task goal_bounds must return GoalBounds or None, got {type(self._bounds).__name__}"
            )
        self._learner = learner_implementation(self.settings.learner)
        self._weight_std = weight_std(self.settings.exploration, self.basis.response)
        self._rng = np.random.default_rng(seed)
        policy = initial_policy or Policy.from_dmp(dmp)
        if policy.n_basis != self.basis.n_basis:
            raise ValueError(
                f"initial policy has {policy.n_basis} basis functions, the DMP {self.basis.n_basis}"
            )
        self._policy = self._bounded(policy, warn=True)
        self._kept: tuple[RollOuts, Costs] | None = None
        self._update = 0
        self._done = False
        self._succeeded = False
        self._history: list[UpdateReport] = []

    # ------------------------------------------------------------------ queries
    @property
    def policy(self) -> Policy:
        """The current policy: the next one to evaluate, or the final one once :attr:`done`."""
        return self._policy

    @property
    def update(self) -> int:
        """Index of the next update to run (of the last one once :attr:`done`)."""
        return self._update

    @property
    def done(self) -> bool:
        return self._done

    @property
    def succeeded(self) -> bool:
        return self._succeeded

    @property
    def history(self) -> tuple[UpdateReport, ...]:
        return tuple(self._history)

    def result(self) -> LoopResult:
        return LoopResult(self._policy, self._succeeded, self._update, self.history)

    # ------------------------------------------------------------------ running
    def run(self, max_steps: int | None = None) -> LoopResult:
        """Run updates until done (or ``max_steps`` more of them) and return the result so far."""
        steps = 0
        while not self._done and (max_steps is None or steps < max_steps):
            self.step()
            steps += 1
        return self.result()

    def step(self) -> UpdateReport:
        """Run one update: one task call, the report, and (unless finished) the learner's update.

        All or nothing: if the task or the learner raises, the loop (generator included) is left as it
        was, so calling :meth:`step` again repeats the same update with the same seeds and noise. The
        callback runs after the update is committed.
        """
        if self._done:
            raise RuntimeError("the learning loop has finished; there is no update left to run")
        rng_state = self._rng.bit_generator.state
        try:
            report, commit = self._run_update()
        except BaseException:
            self._rng.bit_generator.state = rng_state
            raise
        commit()
        self._history.append(report)
        logger.debug(
            "update %d: cost %.6g (best %.6g) gamma %.3f ok %s",
            report.update,
            report.mean_cost,
            report.best_cost,
            report.gamma,
            report.success,
        )
        if self._done:
            logger.info(
                "learning %s after update %d", "succeeded" if report.success else "stopped", report.update
            )
        if self.callback is not None:
            self.callback(report)
        return report

    def _run_update(self) -> tuple[UpdateReport, Callable[[], None]]:
        """Compute update ``i`` without touching the loop's state (except the generator); return its
        report and a function committing its effect."""
        started = time.perf_counter()
        s = self.settings
        i = self._update
        gamma = decay(i, s.max_updates, s.exploration.decay_floor)
        n_new = s.n_rollouts if i < s.max_updates else 0
        seeds = self._rng.integers(0, 2**32, size=1 + n_new, dtype=np.int64)
        mean_traj = self.basis.mean_trajectory(self._policy)
        new = self._sample(n_new, gamma, mean_traj)
        if new.count == 0:
            batch = mean_traj[None]
        elif new.trajectories is not None:
            batch = np.concatenate([mean_traj[None], new.trajectories])
        else:
            batch = np.concatenate([mean_traj[None], self.basis.trajectories(new.weights, new.goals)])
        n_steps = self.basis.n_steps
        result = check_result(
            self.task.evaluate(self.basis.times.copy(), batch, seeds.copy()), 1 + n_new, n_steps
        )
        costs = Costs(result.state_costs, result.terminal_costs, s.control_cost)
        mean_cost = float(
            costs.terminal[0]
            + costs.state[0].sum()
            + n_steps * control_costs(self._policy.weights[None], s.control_cost, self.basis.dt)[0]
        )
        parts = [(new, costs.select(np.arange(1, 1 + n_new)))]
        if self._kept is not None:
            parts.append(self._kept)
        learn = RollOuts.concat([p[0] for p in parts])
        learn_costs = Costs.concat([p[1] for p in parts])
        totals = total_costs(learn, learn_costs, self.basis)
        success = bool(result.success[0])

        if success or i >= s.max_updates:

            def commit() -> None:
                self._done = True
                self._succeeded = success

        else:
            update = self._learner.update(self._policy, learn, learn_costs, self.basis, s.learner_settings)
            nxt = self._bounded(update)
            keep = np.argsort(totals, kind="stable")[: s.n_reuse]
            kept = (learn.select(keep), learn_costs.select(keep)) if keep.size else None

            def commit() -> None:
                self._policy = nxt
                self._kept = kept
                self._update = i + 1

        metrics = {k: _plain_float(v[0]) for k, v in result.metrics.items()}
        report = UpdateReport(
            update=i,
            rollout_costs=tuple(float(c) for c in totals[:n_new]),
            reused_costs=tuple(float(c) for c in totals[n_new:]),
            best_cost=float(min(mean_cost, float(totals.min()))) if totals.size else mean_cost,
            mean_cost=mean_cost,
            fingers=metrics.get("fingers"),
            success=success,
            gamma=gamma,
            wall_time=time.perf_counter() - started,
            metrics=metrics,
        )
        return report, commit

    def _sample(self, n: int, gamma: float, mean_traj: Array) -> RollOuts:
        s = self.settings
        if self._learner.entry.explores is Exploration.ACTIONS:
            ex = s.exploration
            noise = ActionNoise(self.basis.dt, ex.action_time_constant)
            goals = ex.action_goal_mask()
            return sample_actions(
                self._policy, mean_traj, n, ex.action_std_vector(), gamma, self._rng, noise, goals
            )
        return sample_parameters(
            self._policy,
            n,
            self._weight_std,
            s.exploration.goal_std_vector(),
            gamma,
            self._rng,
            self._bounds if s.exploration.learn_goal else None,
        )

    def _bounded(self, policy: Policy, warn: bool = False) -> Policy:
        if self._bounds is None or not self.settings.exploration.learn_goal:
            return policy
        goal = self._bounds.clip(policy.goal)
        if np.array_equal(goal, policy.goal):
            return policy
        if warn:
            logger.warning("initial goal %s is outside the task's goal bounds; clipped", policy.goal.tolist())
        return Policy(policy.weights, goal)

    # ------------------------------------------------------------------ state
    def state(self) -> dict[str, Any]:
        """The loop's complete state after its last update, as plain data (see the module docstring)."""
        kept = None
        if self._kept is not None:
            kept = {"rollouts": self._kept[0].to_plain(), "costs": self._kept[1].to_plain()}
        return {
            "format": STATE_FORMAT,
            "settings": self.settings.to_plain(),
            "n_basis": self.basis.n_basis,
            "n_steps": self.basis.n_steps,
            "update": self._update,
            "done": self._done,
            "succeeded": self._succeeded,
            "rng": json.dumps(self._rng.bit_generator.state),
            "policy": self._policy.to_plain(),
            "kept": kept,
            "history": [r.to_plain() for r in self._history],
        }

    @classmethod
    def restore(
        cls,
        dmp: Dmp,
        task: Task,
        settings: LoopSettings | None,
        state: Mapping[str, Any],
        *,
        callback: Callable[[UpdateReport], None] | None = None,
    ) -> LearningLoop:
        """A loop continuing from :meth:`state` (or an older format's, upgraded); the DMP and settings
        must be those it was made with."""
        state = upgrade_state(state)
        loop = cls(dmp, task, settings, callback=callback)
        if state.get("settings") != loop.settings.to_plain():
            raise ValueError("the state was made with different loop settings")
        if state.get("n_basis") != loop.basis.n_basis or state.get("n_steps") != loop.basis.n_steps:
            raise ValueError(
                f"the state is for {state.get('n_basis')} basis functions on {state.get('n_steps')} steps, "
                f"the DMP has {loop.basis.n_basis} on {loop.basis.n_steps}"
            )
        try:
            rng_state = json.loads(state["rng"])
            bit_generator = getattr(np.random, rng_state["bit_generator"])()
            bit_generator.state = rng_state
            loop._rng = np.random.Generator(bit_generator)
            loop._policy = Policy.from_plain(state["policy"])
            kept = state["kept"]
            if kept is not None:
                loop._kept = (
                    RollOuts.from_plain(kept["rollouts"], loop.basis.n_basis),
                    Costs.from_plain(kept["costs"], loop.basis.n_steps),
                )
            loop._update = int(state["update"])
            loop._done = bool(state["done"])
            loop._succeeded = bool(state["succeeded"])
            loop._history = [UpdateReport.from_plain(r) for r in state["history"]]
        except (KeyError, TypeError, AttributeError, json.JSONDecodeError) as exc:
            raise ValueError(f"malformed learning-loop state: {exc!r}") from exc
        if loop._policy.n_basis != loop.basis.n_basis or loop._policy.goal.shape != (N_DIMS,):
            raise ValueError("the state's policy does not fit the DMP")
        return loop


def _settings_v1(state: Mapping[str, Any]) -> dict[str, Any]:
    """Format 1 named the learner ``algorithm`` and its settings ``learner`` (now ``learner`` and
    ``learner_settings``, the names used everywhere else)."""
    settings = dict(state.get("settings") or {})
    if "algorithm" in settings:
        settings["learner_settings"] = settings.pop("learner", None)
        settings["learner"] = settings.pop("algorithm")
    return {**state, "format": "mmt.learning.loop/2", "settings": settings}


_UPGRADES: dict[str, Callable[[Mapping[str, Any]], dict[str, Any]]] = {"mmt.learning.loop/1": _settings_v1}


def upgrade_state(state: Mapping[str, Any]) -> Mapping[str, Any]:
    """``state`` in :data:`STATE_FORMAT`, upgraded step by step from an older format (a checkpoint written
    by an older build resumes); ``ValueError`` if it is not a learning-loop state of a known format."""
    seen = 0
    while state.get("format") in _UPGRADES and seen <= len(_UPGRADES):
        state = _UPGRADES[state["format"]](state)
        seen += 1
    if state.get("format") != STATE_FORMAT:
        raise ValueError(f"not a learning-loop state (format {state.get('format')!r}, want {STATE_FORMAT!r})")
    return state


def _plain_float(v: float) -> float | None:
    f = float(v)
    return f if math.isfinite(f) else None
