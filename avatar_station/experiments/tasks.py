"""The task sweeps: ``mmt-experiment place`` and ``mmt-experiment tower``, in this process, resumable.

Every run is one scripted demonstration of the task at the scene's default poses (cut into steps and
encoded by the input station's cutter, once per task), then the task planned by the avatar's planner
(``avatar_station.task_plan``) for where the support now is: the pad for ``place``, the tower's base cube
(cube B, ``cube1``) for ``tower``. Two kinds of condition, as the grasp sweeps have:

- **shift**: the support moved by ``shift`` along ``axis`` (x or y in metres, yaw in radians) during the
  delay, perceived exactly;
- **uncertainty** (``axis`` ``-``): the support where it was demonstrated, perceived ``error`` metres
  off, the true support in the direction ``direction`` from the perceived one (seed ``s`` of ``n`` at
  ``90° + 360° s / n``, as in the grasp's uncertainty sweep).

The sequence is simulated from the true poses (the experiments' oracle, as the grasp sweeps learn in the
``true`` world) while every step is decoded against the perceived poses (objects no earlier step moved)
or where the simulation put them (objects a step put down). The DMP alone is the whole sequence decoded
and simulated without learning; it is checked once per condition. When it fails, every learner learns
the failing steps in order (the paper's loop, the exploration schedule of 100 updates, at most ``cap``
updates per step), with the goal bounded by three times the perception error (at least 2 cm).

A row (``results.COLUMNS``) has ``task``, the per-step columns and, in ``updates``, the updates of all the
task's learned steps together (0: the DMP alone succeeded). ``object`` is the moved support.
"""

from __future__ import annotations

import logging
import math
import statistics
import time
from collections import defaultdict
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from avatar_station.experiments import figures
from avatar_station.experiments.sweeps import SCHEDULE_UPDATES, RunSpec, seed_list
from avatar_station.grasp_task import GraspLearning, PerceptionUncertainty
from avatar_station.task_plan import (
    TaskLearning,
    TaskPlan,
    TaskStepPlan,
    perceived_poses,
    plan_task,
    task_steps,
    task_world,
)
from common.scripted_operator import TaskDemo, scripted_task_demo
from common.sequence import TaskWorld
from common.vocabulary import LEARNERS
from input_station.steps import encode_task

log = logging.getLogger(__name__)
Array = NDArray[np.float64]
Row = dict[str, Any]
TASK_SWEEPS: tuple[str, ...] = ("place", "tower")
AXIS_INDEX = {"x": 0, "y": 1, "yaw": 5}
SUPPORTS = {"place": "pad", "tower": "cube1"}
"""The body each task sweep moves (and perceives with error): the first place's support."""


def _cm(*values: float) -> tuple[float, ...]:
    return tuple(round(v / 100.0, 4) for v in values)


@dataclass(frozen=True)
class TaskSweepSize:
    """How big a task sweep is. Shifts in y go towards ``-y`` (cube A stands 30 cm towards ``+y``)."""

    name: str
    seeds: int
    cap: int
    shifts: dict[str, tuple[float, ...]]
    errors: tuple[float, ...]
    learners: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        for name in ("seeds", "cap"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if self.cap > SCHEDULE_UPDATES:
            raise ValueError(f"the update cap is at most {SCHEDULE_UPDATES} (the exploration schedule)")
        for learner in self.learners or ():
            LEARNERS.check(learner)
        if any(e <= 0 for e in self.errors):
            raise ValueError("perception errors of a task sweep must be > 0 (0 is the shift sweep's)")

    @property
    def learner_names(self) -> tuple[str, ...]:
        return LEARNERS.names() if self.learners is None else self.learners

    def with_overrides(self, **changes: object) -> TaskSweepSize:
        return replace(self, **{k: v for k, v in changes.items() if v is not None})  # type: ignore[arg-type]


TASK_REDUCED = TaskSweepSize(
    name="reduced",
    seeds=2,
    cap=15,
    shifts={
        "x": _cm(0, 10, 20, 30),
        "y": _cm(0, -10, -20, -30),
        "yaw": tuple(math.radians(d) for d in (45, 90)),
    },
    errors=_cm(1, 2, 3, 4),
)
TASK_FULL = TaskSweepSize(
    name="full",
    seeds=5,
    cap=100,
    shifts={
        "x": _cm(*range(0, 45, 5)),
        "y": _cm(*range(0, -45, -5)),
        "yaw": tuple(math.radians(d) for d in range(15, 105, 15)),
    },
    errors=_cm(1, 1.5, 2, 3, 4, 5, 6),
)
TASK_SIZES = {"reduced": TASK_REDUCED, "full": TASK_FULL}


def task_runs(sweep: str, size: TaskSweepSize) -> list[RunSpec]:
    """The runs of one task sweep: shifts (axes × shifts), then perception errors, × learners × seeds."""
    if sweep not in TASK_SWEEPS:
        raise ValueError(f"unknown task sweep {sweep!r} (known: {', '.join(TASK_SWEEPS)})")
    target = SUPPORTS[sweep]
    runs = [
        RunSpec(sweep, "floating", target, axis, shift, learner, seed, size.cap)
        for axis, shifts in size.shifts.items()
        for shift in shifts
        for learner in size.learner_names
        for seed in seed_list(size.seeds)
    ]
    n = size.seeds
    runs += [
        RunSpec(
            sweep,
            "floating",
            target,
            "-",
            0.0,
            learner,
            seed,
            size.cap,
            error=error,
            direction=round(math.radians(90.0 + 360.0 * seed / n) % (2 * math.pi), 6),
        )
        for error in size.errors
        for learner in size.learner_names
        for seed in seed_list(n)
    ]
    return runs


# ---------------------------------------------------------------------------------------------- running
@dataclass(frozen=True, eq=False)
class TaskOutcome:
    """What a task run produced besides its row: the plans of the DMP alone and (when it learned) the
    learned one, and the world they ran in (for pictures)."""

    spec: RunSpec
    alone: TaskPlan
    learned: TaskPlan | None
    true: Mapping[str, Array]


class TaskRunner:
    """Runs task specs in this process (the ``Runner`` of the task sweeps); close it after use."""

    def __init__(self, nthread: int = 2) -> None:
        self.nthread = nthread
        self._demos: dict[str, tuple[TaskDemo, list[TaskStepPlan], str]] = {}
        self._worlds: dict[str, TaskWorld] = {}
        self._baselines: dict[tuple[Any, ...], tuple[TaskPlan, float]] = {}

    def __enter__(self) -> TaskRunner:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        for w in self._worlds.values():
            w.close()
        self._worlds.clear()

    def demo(self, task: str) -> tuple[TaskDemo, list[TaskStepPlan], str]:
        """The scripted demonstration of ``task``, its steps as the avatar receives them, and its kind."""
        if task not in self._demos:
            demo = scripted_task_demo(task)
            request = encode_task(demo.demo, demo.poses)
            self._demos[task] = (demo, task_steps(request), request.task_kind)
        return self._demos[task]

    def world(self, task: str) -> TaskWorld:
        if task not in self._worlds:
            demo, steps, _ = self.demo(task)
            self._worlds[task] = task_world(steps, demo.poses, self.nthread)
        return self._worlds[task]

    def poses(self, spec: RunSpec) -> tuple[dict[str, Array], dict[str, Array]]:
        """The true poses (the support moved by the shift) and the perceived ones (the support off by the
        perception error towards ``direction``)."""
        demo, _, _ = self.demo(spec.sweep)
        true = {n: np.array(p, dtype=float) for n, p in demo.poses.items()}
        if spec.axis != "-":
            true[spec.target][AXIS_INDEX[spec.axis]] += spec.shift
        perceived = {n: p.copy() for n, p in true.items()}
        perceived[spec.target][:2] -= spec.error * np.array(
            [math.cos(spec.direction), math.sin(spec.direction)]
        )
        return true, perceived

    def settings(self, spec: RunSpec, *, learn: bool) -> TaskLearning:
        entry = LEARNERS[spec.learner]
        learning = GraspLearning(
            learner=spec.learner,
            world="perceived",
            max_updates=SCHEDULE_UPDATES,
            learn_goal=entry.learns_goal,
        )
        return TaskLearning(
            learning, uncertainty=PerceptionUncertainty(position=spec.error), learn=learn, max_steps=spec.cap
        )

    def plan(self, spec: RunSpec, *, learn: bool) -> TaskPlan:
        demo, steps, kind = self.demo(spec.sweep)
        true, perceived = self.poses(spec)
        return plan_task(
            steps,
            true,
            perceived_poses(perceived, steps),
            task_kind=kind,
            hand_start=demo.demo.poses[0],
            settings=self.settings(spec, learn=learn),
            seed=spec.seed,
            world=self.world(spec.sweep),
        )

    def baseline(self, spec: RunSpec) -> tuple[TaskPlan, float]:
        """The DMP alone in ``spec``'s condition (cached) and the seconds its check took."""
        key = (spec.sweep, *spec.condition)
        if key not in self._baselines:
            started = time.perf_counter()
            plan = self.plan(spec, learn=False)
            self._baselines[key] = (plan, time.perf_counter() - started)
        return self._baselines[key]

    def run(self, spec: RunSpec) -> tuple[Row, TaskOutcome]:
        """Run ``spec``: its result row and its :class:`TaskOutcome`."""
        alone, seconds = self.baseline(spec)
        true, _ = self.poses(spec)
        row = _spec_columns(spec) | _step_columns(alone, alone)
        row.update(dmp_alone_success=alone.dmp_alone_success)
        if alone.dmp_alone_success:
            row.update(
                status="dmp_alone", updates=0, success=True, rollouts=len(alone.steps), wall_time=seconds
            )
            return row, TaskOutcome(spec, alone, None, true)
        started = time.perf_counter()
        plan = self.plan(spec, learn=True)
        seconds = time.perf_counter() - started
        loops = [s.loop for s in plan.steps if s.loop is not None]
        row |= _step_columns(plan, alone)
        row.update(
            status="learned" if plan.success else "not_within_cap",
            updates=plan.updates if plan.success else None,
            success=plan.success,
            rollouts=sum(sum(len(h.rollout_costs) + 1 for h in loop.history) for loop in loops)
            + len(plan.steps),
            wall_time=seconds,
            initial_cost=loops[0].history[0].mean_cost if loops else None,
            final_cost=loops[0].history[-1].mean_cost if loops else None,
            best_cost=min(h.best_cost for h in loops[0].history) if loops else None,
            costs=[h.mean_cost for h in loops[0].history] if loops else [],
        )
        return row, TaskOutcome(spec, alone, plan, true)


def _spec_columns(spec: RunSpec) -> Row:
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
        "fixed_updates": False,
        "task": spec.sweep,
    }


def _step_columns(plan: TaskPlan, alone: TaskPlan) -> Row:
    def measure(name: str, of: TaskPlan = plan, kind: str = "place") -> list[float]:
        return [float(s.result[name]) if s.step.kind == kind else math.nan for s in of.steps]

    return {
        "steps": len(plan.steps),
        "step_kinds": [s.step.kind for s in plan.steps],
        "step_dmp_alone": [float(s.succeeded) for s in alone.steps],
        "step_success": [float(s.succeeded) for s in plan.steps],
        "step_updates": [float(s.updates) for s in plan.steps],
        "placement_error": measure("placement_error"),
        "tilt": measure("tilt"),
        "support_shift": measure("support_shift"),
        "dropped": measure("dropped"),
        "dmp_alone_placement_error": measure("placement_error", alone),
        "height_error": measure("height_error"),
        "drift": measure("drift"),
        "on_support": measure("on_support"),
        "knocked": measure("knocked"),
        "lift": measure("lift", kind="grasp"),
        "fingers": measure("fingers_end", kind="grasp"),
        "standing": all(bool(p["holds"]) for p in plan.placements),
        "end_placement_error": [float(p["placement_error"]) for p in plan.placements],
    }


# ---------------------------------------------------------------------------------------------- pictures
class TaskPictures:
    """The ``after_run`` hook that draws strips of tasks being done into ``folder / "grasps"``: the
    demonstrated condition (the first shift of the first axis, first learner, seed 0) and every condition
    where the first learner with seed 0 had to learn (the DMP alone, then the learned plan)."""

    def __init__(self, folder: Path, size: TaskSweepSize, runner: TaskRunner) -> None:
        self.folder = Path(folder) / "grasps"
        self.size = size
        self.runner = runner
        self.enabled = True
        self.written: list[Path] = []

    def wanted(self, spec: RunSpec, row: Row) -> bool:
        if spec.sweep not in TASK_SWEEPS or spec.seed != 0 or spec.learner != self.size.learner_names[0]:
            return False
        nominal = spec.axis != "-" and spec.shift == 0.0
        return nominal or row["status"] in ("learned", "not_within_cap")

    def __call__(self, spec: RunSpec, row: Row, outcome: Any) -> None:
        if not self.enabled or not isinstance(outcome, TaskOutcome) or not self.wanted(spec, row):
            return
        try:
            self.written.append(self.draw(outcome))
        except Exception as exc:  # a picture is never worth a sweep
            self.enabled = False
            log.warning("no task pictures on this host (%s: %s); the sweep goes on", type(exc).__name__, exc)

    def draw(self, outcome: TaskOutcome) -> Path:
        from common.render import task_strip

        spec = outcome.spec
        demo, _, _ = self.runner.demo(spec.sweep)
        world = self.runner.world(spec.sweep)
        start = world.initial_state(demo.demo.poses[0], outcome.true)
        rows: list[tuple[str, np.ndarray]] = []
        labels: list[str] = []
        for name, plan in (("the DMP alone", outcome.alone), ("learned", outcome.learned)):
            if plan is None:
                continue
            pixels, labels = task_strip(
                world, [(s.run, s.trajectory, s.policy_dmp.dt) for s in plan.steps], start
            )
            verdict = "done" if plan.success else "failed"
            if plan is outcome.learned:
                name = f"{figures.learner_label(spec.learner)} after {plan.updates} updates"
            rows.append((f"{name}: {verdict}", pixels))
        title = f"{spec.sweep}: {spec.label()}"
        return figures.grasp_figure(rows, title, self.folder / f"{spec.slug()}.png", labels)


# ---------------------------------------------------------------------------------------------- figure
def task_figure(rows: Sequence[Row], sweep: str, path: Path) -> Path | None:
    """``<task>.png``: updates to success per learner against the support's shift (x, y, yaw) and the
    perception error on it; the DMP alone's failures are where learning starts."""
    mine = [r for r in rows if r["sweep"] == sweep]
    if not mine:
        return None
    import matplotlib.pyplot as plt

    panels = [a for a in ("x", "y", "yaw") if any(r["axis"] == a for r in mine)]
    if any(r["axis"] == "-" for r in mine):
        panels.append("-")
    learners = figures.learner_order(r["learner"] for r in mine)
    colors = {n: figures.learner_color(n) for n in learners}
    # The cap is per learned step; a run's updates add up over its steps and may exceed it.
    cap = max([r["cap"] for r in mine] + [r["updates"] for r in mine if r["success"]])
    fig, axes = plt.subplots(
        1, len(panels), figsize=(max(4.0 * len(panels), 6.4), 3.6), dpi=figures.DPI, squeeze=False
    )
    for ax, axis in zip(axes[0], panels, strict=True):
        groups: dict[tuple[float, str], list[Row]] = defaultdict(list)
        for r in mine:
            if r["axis"] == axis:
                x = round(100 * r["error"], 1) if axis == "-" else figures.shift_value(r)
                groups[(x, r["learner"])].append(r)
        xs = sorted({x for x, _ in groups})
        figures._box_group(ax, groups, xs, learners, colors, cap)
        ax.set_xlabel("perception error on the support (cm)" if axis == "-" else figures.AXIS_NAMES[axis])
        ax.set_ylabel("updates to success")
    support = mine[0]["object"]
    fig.suptitle(f"{sweep}: {support} moved or seen off during the delay (floating hand)", fontsize=11)
    fig.legend(
        handles=figures._legend(learners, {n: figures.learner_label(n) for n in learners}, colors, cap)[:-1],
        loc="lower center",
        ncol=len(learners) + 1,
        fontsize=8,
        frameon=False,
    )
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    return figures._save(fig, path)


# ---------------------------------------------------------------------------------------------- report
def _num(v: float) -> str:
    return f"{v:.1f}".removesuffix(".0")


def _dist(values: Sequence[float]) -> str:
    if not values:
        return "—"
    med, lo, hi = statistics.median(values), min(values), max(values)
    return _num(med) if lo == hi else f"{_num(med)} [{_num(lo)}–{_num(hi)}]"


def _condition(r: Row) -> tuple[str, float]:
    if r["axis"] == "-":
        return ("error", round(100 * r["error"], 1))
    return (r["axis"], figures.shift_value(r))


def _unit(kind: str) -> str:
    return "°" if kind == "yaw" else " cm"


def section_task(rows: Sequence[Row], sweep: str, meta: Mapping[str, Any] | None = None) -> list[str]:
    """The report's section on one task sweep: where the DMP alone fails, with its measured placement
    error, and the updates to success per learner beyond that, with sample sizes; ``meta`` (the run's
    ``meta.json``) says how it was made."""
    mine = [r for r in rows if r["sweep"] == sweep]
    if not mine:
        return []
    support = mine[0]["object"]
    what = {"place": "cube1 put on the pad", "tower": "the tower: cube2 on cube1, then cube3 on cube2"}[sweep]
    made = (meta or {}).get("tasks", {}).get(sweep, {})
    size = made.get("size", {})
    out = [
        f"## Task `{sweep}` ({what})",
        "",
        f"Made by `{made.get('command', f'mmt-experiment {sweep}')}`: {len(mine)} runs, sweep size "
        f"**{size.get('name', '?')}** ({size.get('seeds', '?')} seeds per condition, at most "
        f"{size.get('cap', '?')} updates per learned step), {float(made.get('elapsed', 0.0)) / 60:.1f} min "
        f"on {made.get('threads', '?')} simulation threads of {made.get('cores', '?')} shared cores; MuJoCo "
        f"{made.get('mujoco', '?')}.",
        "",
        f"The support ({support}) moved along x, y or in yaw (perceived exactly), or perceived off by the "
        "error in a direction spread over the seeds; the sequence is simulated where the bodies truly are, "
        "each step decoded against the perceived support (or where the simulation put an object an earlier "
        "step placed). A place succeeds when the cube rests on its support centred within 1.5 cm, tilted "
        "under 10°, still there 1 s after the hand withdrew (the tower's last: 2 s), the support not "
        "knocked, and the task when every step did and every placement still holds at the end.",
        "",
        "Where the DMP alone fails (one check per condition; its outcome does not depend on the learner or "
        "the seed):",
        "",
        "| condition | DMP alone succeeds | failing steps | its placement error of every place (cm) |",
        "|---|---|---|---|",
    ]
    conditions: dict[tuple[str, float], list[Row]] = defaultdict(list)
    for r in mine:
        conditions[_condition(r)].append(r)
    order = {"x": 0, "y": 1, "yaw": 2, "error": 3}
    keys = sorted(conditions, key=lambda k: (order[k[0]], abs(k[1])))
    limits: dict[str, tuple[list[float], list[float]]] = defaultdict(lambda: ([], []))
    for key in keys:
        group = conditions[key]
        by_direction = {r["direction_deg"]: r for r in group}
        alone_ok = [bool(r["dmp_alone_success"]) for r in by_direction.values()]
        failing = sorted(
            {i + 1 for r in by_direction.values() for i, ok in enumerate(r["step_dmp_alone"]) if not ok}
        )
        errors = [
            100 * e
            for r in by_direction.values()
            for e, kind in zip(r["dmp_alone_placement_error"], r["step_kinds"], strict=True)
            if kind == "place"
        ]
        label = f"error {_num(key[1])} cm" if key[0] == "error" else f"{key[0]} {key[1]:+g}{_unit(key[0])}"
        out.append(
            f"| {label} | {sum(alone_ok)}/{len(alone_ok)} | {', '.join(map(str, failing)) or '—'} | "
            f"{_dist(errors)} |"
        )
        limits[key[0]][0 if all(alone_ok) else 1].append(abs(key[1]))
    out.append("")
    for kind, (ok, bad) in limits.items():
        unit = _unit(kind) if kind != "error" else " cm"
        name = "perception error" if kind == "error" else f"shift in {kind}"
        if not bad:
            out.append(
                f"- {name}: the DMP alone succeeds at every value tried (up to {_num(max(ok))}{unit})."
            )
        else:
            first = min(bad)
            below = [v for v in ok if v < first]
            upto = f"up to {_num(max(below))}{unit}" if below else "at no value tried"
            out.append(f"- {name}: the DMP alone succeeds {upto}; it first fails at {_num(first)}{unit}.")
    learned = [r for r in mine if r["status"] in ("learned", "not_within_cap")]
    if not learned:
        out += ["", "The DMP alone succeeded in every condition: no learning was needed.", ""]
        return out
    learners = figures.learner_order(r["learner"] for r in learned)
    out += [
        "",
        "Updates to success beyond that (all learned steps of a run together; median [min–max] over the runs "
        f"that succeeded within the cap of {max(r['cap'] for r in learned)} updates per step, and successes "
        "out of runs):",
        "",
        "| condition | " + " | ".join(figures.learner_label(n) for n in learners) + " |",
        "|---|" + "---|" * len(learners),
    ]
    for key in keys:
        group = [r for r in conditions[key] if r["status"] in ("learned", "not_within_cap")]
        if not group:
            continue
        cells = []
        for n in learners:
            runs = [r for r in group if r["learner"] == n]
            ok = [float(r["updates"]) for r in runs if r["success"]]
            cells.append(f"{_dist(ok)} ({len(ok)}/{len(runs)})" if runs else "—")
        label = f"error {_num(key[1])} cm" if key[0] == "error" else f"{key[0]} {key[1]:+g}{_unit(key[0])}"
        out.append(f"| {label} | " + " | ".join(cells) + " |")
    finals = [
        100 * e
        for r in learned
        if r["success"]
        for e, kind in zip(r["placement_error"], r["step_kinds"], strict=True)
        if kind == "place"
    ]
    out += [
        "",
        f"Placement error of every place in the learned runs that succeeded: {_dist(finals)} cm "
        f"(n = {len(finals)} places). The runs learn in the true world (the experiments' oracle); what a "
        "daemon learns against its belief is measured elsewhere.",
        "",
    ]
    return out
