"""``mmt-experiment belief``: re-planning from what the avatar can know, measured against the oracle.

::

    mmt-experiment belief [--objects box,cylinder] [--errors CM,...] [--seeds N] [--robot-seeds N]
                          [--modes dmp,reperceive,belief,robot,oracle] [--max-attempts N]
                          [--max-updates N] [--particles N] [--std CM] [--workers N] [--out DIR]

One **case** is an object at its demonstrated pose, perceived ``error`` cm off in a horizontal direction
drawn from the case's seed; the error persists from one look to the next (a calibration offset, what the
simulated robot does), and the driver states a spread of ``--std`` cm (default 4) and a correlation of
0.9 between looks. The stand-in robot (:class:`StandInRobot`: its own simulator at the true pose) is the
only holder of the truth; a failed execution leaves the object where it pushed it.

Each **mode** runs the case for up to ``--max-attempts`` deployments, with the functions the avatar's
pipeline runs (:mod:`avatar_station.replan`):

- ``dmp``: the DMP decoded for the latest perception, deployed; no learning (the floor);
- ``reperceive``, ``belief``, ``robot``: the avatar's re-plan modes. The first attempt learns against the
  prior belief (the same plan and deployment for all three, computed once per case); after a failure the
  belief is renewed (``belief``: the sensor record explained on the farm and a new look fused in;
  ``reperceive`` and ``robot``: a new look only) and the next plan learned against it (``robot``: with every
  roll-out executed on the stand-in robot; between roll-outs the object is put back where the re-plan found
  it, as an operator resetting the scene would, so learning sees one world);
- ``oracle``: after a failure, learning in the ``true`` world at the object's true pose (the paper's
  evaluation mode; the upper bound, and the only place in the project that learns against the truth).

``results.csv`` gets one row per (mode, object, error, seed) as soon as it is done; the same command skips
the rows already there, so an interrupted run continues. Then ``belief.png`` (the share of runs that
succeeded within k attempts, per mode) and ``report.md`` are written from all of ``results.csv``.
"""

from __future__ import annotations

import argparse
import csv
import datetime
import json
import math
import os
import sys
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from avatar_station.belief import Belief
from avatar_station.evidence import TIPPED, SensorRecord
from avatar_station.experiments.runner import Demo, demonstration
from avatar_station.farm import Evaluator, FarmConfig, open_evaluator
from avatar_station.grasp_task import GraspPlan, GraspSetup, decode, learn_grasp
from avatar_station.replan import (
    ReplanSettings,
    RobotEvaluator,
    attempt_learning,
    attempt_setup,
    explainer,
    prior_belief,
    renew_belief,
)
from avatar_station.robot import Deployment, Perception
from avatar_station.safety import check_deployment
from common import frames
from common.messages import TaskSettings
from common.scene import DEFAULT_HAND_POSE, resolve_object
from common.sim import GraspSimulator, GraspTiming, build_episode, evaluate, finger_contacts

Array = NDArray[np.float64]
MODES: tuple[str, ...] = ("dmp", "reperceive", "belief", "robot", "oracle")
LEARNED = ("reperceive", "belief", "robot", "oracle")
COLUMNS: tuple[str, ...] = (
    "mode",
    "object",
    "error_cm",
    "seed",
    "attempts",
    "success",
    "updates",
    "robot_executions",
    "wall_s",
    "direction_deg",
    "first_success",
    "dmp_check",
    "belief_err_cm",
    "outcomes",
)
RHO = 0.9  # the correlation between looks the stand-in driver states (the error persists; stated below 1)


# ---------------------------------------------------------------------------------------------- the robot
class StandInRobot:
    """The robot's part, in this process: the true pose, a persistent perception error, its own simulator.

    It answers the avatar's robot interface (:class:`~avatar_station.robot.RobotInterface`): ``perceive``
    reports the true pose plus the fixed ``bias`` (x, y metres) with the stated spread ``std`` and
    correlation :data:`RHO`; ``execute`` simulates the reach at the true pose and returns the outcome with
    its sensor record; a failed execution leaves the object where it ended (upright again). :meth:`truth`
    is for the oracle mode and for scoring only."""

    def __init__(self, target: str, true_pose: ArrayLike, bias: ArrayLike, std: float) -> None:
        self.target = resolve_object(target)
        self._true = np.array(true_pose, dtype=float)
        self._bias = np.array(bias, dtype=float)
        self.std = float(std)
        self._sim = GraspSimulator.build(self.target, 1, objects=[self.target])
        self.executions = 0

    def perceive(self, target: str) -> Perception:
        pose = self._true.copy()
        pose[:2] += self._bias
        return Perception(pose=pose, position_std=self.std, yaw_std=0.0, correlation=RHO)

    def execute(self, reach: Array, dt: float, timing: GraspTiming, target: str) -> Deployment:
        self.executions += 1
        episode = build_episode(
            self._sim.scene, np.asarray(reach, dtype=float)[None], dt, timing, self._true[None]
        )
        sensordata, _ = self._sim.rollout(episode)
        result = evaluate(self._sim.scene, sensordata, episode.close_step)
        record = SensorRecord.from_result(result, 0, finger_contacts(self._sim.scene, sensordata)[0])
        if not result.success[0]:
            rpy = frames.quat_to_euler(result.object_end_quat[0])
            self._true[:2] = result.object_end[0, :2]
            self._true[5] = rpy[2] if np.all(np.abs(rpy[:2]) <= TIPPED) else self._true[5]
        return Deployment.from_result(result, record)

    def truth(self) -> Array:
        return self._true.copy()

    def restore(self, pose: ArrayLike) -> None:
        """Put the object back at ``pose`` (the scene reset between robot-mode learning roll-outs)."""
        self._true = np.array(pose, dtype=float)

    def fork(self) -> StandInRobot:
        """The same world, its own simulator (each mode continues a case from the same state)."""
        other = StandInRobot(self.target, self._true, self._bias, self.std)
        other.executions = self.executions
        return other

    def close(self) -> None:
        self._sim.close()


# ---------------------------------------------------------------------------------------------- a case
@dataclass(frozen=True)
class CaseSettings:
    """What every case shares: the stated spread (m), attempts, the re-plan settings, the update caps."""

    std: float = 0.04
    max_attempts: int = 3
    particles: int = 128
    max_updates: int = 30
    robot_max_updates: int = 10

    def replan(self, mode: str) -> ReplanSettings:
        return ReplanSettings(
            mode=mode if mode in ("belief", "reperceive", "robot") else "reperceive",
            particles=self.particles,
            max_updates=self.max_updates,
            robot_max_updates=self.robot_max_updates,
        )

    def task(self, seed: int) -> TaskSettings:
        return TaskSettings(seed=seed, max_updates=self.max_updates, max_attempts=self.max_attempts)


def direction(seed: int, error_cm: float) -> float:
    """The error's direction (degrees) for a case: drawn from its seed and error, so cases differ."""
    rng = np.random.default_rng([seed, round(error_cm * 1000), 17])
    return float(rng.uniform(0.0, 360.0))


def run_case(
    target: str,
    error_cm: float,
    seed: int,
    modes: Sequence[str],
    evaluator: Evaluator,
    settings: CaseSettings,
    demo: Demo | None = None,
) -> list[dict[str, Any]]:
    """Every mode of ``modes`` on one case (module docstring); a row per mode (:data:`COLUMNS`)."""
    name = resolve_object(target)
    demo = demo or demonstration(name)
    deg = direction(seed, error_cm)
    a = math.radians(deg)
    bias = error_cm / 100 * np.array([math.cos(a), math.sin(a)])
    base = {"object": name, "error_cm": error_cm, "seed": seed, "direction_deg": round(deg, 2)}
    rows: list[dict[str, Any]] = []
    root = StandInRobot(name, demo.pose, bias, settings.std)
    try:
        if "dmp" in modes:
            rows.append({**base, **_dmp_only(root.fork(), demo, settings)})
        learned = [m for m in modes if m in LEARNED]
        if not learned:
            return rows
        started = time.perf_counter()
        robot = root.fork()
        y1 = robot.perceive(name)
        prior = prior_belief(y1.pose, y1.position_std, y1.yaw_std, [seed, 0], settings.particles)
        setup = GraspSetup(name, DEFAULT_HAND_POSE, demo.pose, y1.pose, demo.timing)
        first = _plan(demo, setup, prior, evaluator, settings, "belief", seed, 0)
        shared = time.perf_counter() - started
        first_out = (
            robot.execute(first.trajectory, first.dmp.dt, demo.timing, name)
            if _deployable(first, demo)
            else None
        )
        shared = time.perf_counter() - started
        for mode in learned:
            t0 = time.perf_counter()
            row = _continue(
                mode, robot.fork(), demo, setup, prior, y1, first, first_out, evaluator, settings, seed
            )
            row["wall_s"] = round(shared + time.perf_counter() - t0, 2)
            rows.append({**base, **row})
        robot.close()
    finally:
        root.close()
    return rows


def _deployable(plan: GraspPlan, demo: Demo) -> bool:
    return plan.succeeded and check_deployment(plan.trajectory, plan.dmp.dt, demo.timing).ok


def _plan(
    demo: Demo,
    setup: GraspSetup,
    belief: Belief,
    evaluator: Evaluator,
    settings: CaseSettings,
    mode: str,
    seed: int,
    attempt: int,
    *,
    world: str = "belief",
    truth: Array | None = None,
) -> GraspPlan:
    rs = settings.replan(mode)
    learning = attempt_learning(settings.task(seed), attempt, rs, world=world)
    plan_setup = attempt_setup(setup, belief)
    if truth is not None:
        plan_setup = replace(plan_setup, true_pose=truth)
    return learn_grasp(demo.policy, plan_setup, evaluator, learning, seed=seed + 1000 * attempt)


def _dmp_only(robot: StandInRobot, demo: Demo, settings: CaseSettings) -> dict[str, Any]:
    """``dmp``: the DMP decoded for the latest look, deployed, up to the attempts; no learning."""
    started = time.perf_counter()
    outcomes = []
    success = False
    try:
        for _ in range(settings.max_attempts):
            seen = robot.perceive(robot.target)
            setup = GraspSetup(robot.target, DEFAULT_HAND_POSE, demo.pose, seen.pose, demo.timing)
            decoded = decode(demo.policy, setup)
            _, reach = decoded.rollout()
            if not check_deployment(reach, decoded.dt, demo.timing).ok:
                outcomes.append("refused")
                break
            out = robot.execute(reach, decoded.dt, demo.timing, robot.target)
            outcomes.append("ok" if out.success else f"fail{out.fingers}")
            if out.success:
                success = True
                break
    finally:
        robot.close()
    return {
        "mode": "dmp",
        "attempts": len(outcomes),
        "success": success,
        "updates": 0,
        "robot_executions": robot.executions,
        "wall_s": round(time.perf_counter() - started, 2),
        "first_success": outcomes[:1] == ["ok"],
        "dmp_check": "",
        "belief_err_cm": "",
        "outcomes": " ".join(outcomes),
    }


def _continue(
    mode: str,
    robot: StandInRobot,
    demo: Demo,
    setup: GraspSetup,
    prior: Belief,
    y1: Perception,
    first: GraspPlan,
    first_out: Deployment | None,
    evaluator: Evaluator,
    settings: CaseSettings,
    seed: int,
) -> dict[str, Any]:
    """One learned mode from the shared first attempt on (its plan ``first`` and outcome ``first_out``,
    ``None`` when it could not be deployed); the stand-in robot continues from after that deployment."""
    name = robot.target
    rs = settings.replan(mode)
    updates = first.updates
    outcomes: list[str] = []
    errors: list[float] = []
    plan, out, belief, previous = first, first_out, prior, y1.pose
    success = False
    on_robot = 0
    try:
        for attempt in range(settings.max_attempts):
            if attempt > 0:
                seen = robot.perceive(name)
                assert out is not None and out.record is not None
                if mode == "oracle":
                    belief = Belief.from_perception(
                        seen.pose,
                        seen.position_std,
                        0.0,
                        np.random.default_rng([seed, attempt, 1]),
                        rs.belief,
                    )
                    plan = _plan(
                        demo,
                        setup,
                        belief,
                        evaluator,
                        settings,
                        mode,
                        seed,
                        attempt,
                        world="true",
                        truth=robot.truth(),
                    )
                else:
                    renewal = renew_belief(
                        rs.mode,
                        belief,
                        perception=seen.pose,
                        position_std=seen.position_std,
                        yaw_std=seen.yaw_std,
                        correlation=seen.correlation,
                        previous=previous,
                        record=out.record,
                        explain=explainer(evaluator, name, plan.trajectory, plan.dmp.dt, demo.timing),
                        seed=[seed, attempt, 1],
                        settings=rs,
                    )
                    belief, previous = renewal.belief, seen.pose
                    errors.append(100 * float(np.linalg.norm(belief.mean[:2] - robot.truth()[:2])))
                    if mode == "robot":
                        plan, n = _plan_on_robot(demo, setup, belief, robot, settings, seed, attempt)
                        on_robot += n
                    else:
                        plan = _plan(demo, setup, belief, evaluator, settings, mode, seed, attempt)
                updates += plan.updates
                out = (
                    robot.execute(plan.trajectory, plan.dmp.dt, demo.timing, name)
                    if _deployable(plan, demo)
                    else None
                )
            if out is None:
                outcomes.append("unplanned")
                break
            outcomes.append("ok" if out.success else f"fail{out.fingers}")
            if out.success:
                success = True
                break
    finally:
        robot.close()
    return {
        "mode": mode,
        "attempts": len(outcomes),
        "success": success,
        "updates": updates,
        "robot_executions": on_robot + len([o for o in outcomes if o != "unplanned"]),
        "first_success": outcomes[:1] == ["ok"],
        "dmp_check": bool(first.result.history[0].success) if first.result.history else "",
        "belief_err_cm": " ".join(f"{e:.2f}" for e in errors),
        "outcomes": " ".join(outcomes),
    }


def _plan_on_robot(
    demo: Demo,
    setup: GraspSetup,
    belief: Belief,
    robot: StandInRobot,
    settings: CaseSettings,
    seed: int,
    attempt: int,
) -> tuple[GraspPlan, int]:
    """``robot`` mode's re-plan: learning with every roll-out executed on the stand-in robot, the object
    put back where this re-plan found it after each one (module docstring)."""
    start = robot.truth()

    def execute(reach: Array, dt: float, timing: GraspTiming, target: str) -> Deployment:
        try:
            return robot.execute(reach, dt, timing, target)
        finally:
            robot.restore(start)

    farm = RobotEvaluator(execute)
    plan = _plan(demo, setup, belief, farm, settings, "robot", seed, attempt)
    return plan, farm.executions


# ---------------------------------------------------------------------------------------------- results
def read_rows(path: Path) -> list[dict[str, Any]]:
    if not path.exists():
        return []
    with path.open(newline="") as f:
        return [_typed(r) for r in csv.DictReader(f)]


def _typed(r: dict[str, str]) -> dict[str, Any]:
    out: dict[str, Any] = dict(r)
    for k in ("error_cm", "wall_s", "direction_deg"):
        out[k] = float(r[k])
    for k in ("seed", "attempts", "updates", "robot_executions"):
        out[k] = int(r[k])
    for k in ("success", "first_success"):
        out[k] = r[k] == "True"
    return out


def _key(row: dict[str, Any]) -> tuple[str, str, float, int]:
    return (str(row["mode"]), str(row["object"]), round(float(row["error_cm"]), 3), int(row["seed"]))


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval (95 %) of a proportion ``k / n``."""
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, c - h), min(1.0, c + h))


def mcnemar(pairs: Iterable[tuple[bool, bool]]) -> tuple[int, int, float]:
    """Exact two-sided McNemar test on paired outcomes ``(a, b)``: the discordant counts (a only, b only)
    and the p-value of "a and b succeed equally often"."""
    a_only = b_only = 0
    for a, b in pairs:
        a_only += a and not b
        b_only += b and not a
    n = a_only + b_only
    if n == 0:
        return 0, 0, 1.0
    k = min(a_only, b_only)
    p = sum(math.comb(n, i) for i in range(k + 1)) / 2**n
    return a_only, b_only, min(1.0, 2 * p)


def within(rows: Sequence[dict[str, Any]], k: int) -> int:
    return sum(bool(r["success"]) and int(r["attempts"]) <= k for r in rows)


def figure(rows: Sequence[dict[str, Any]], path: Path, max_attempts: int) -> Path | None:
    """Share of runs that succeeded within k attempts against k, per mode (3–7 cm errors, both objects)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    hard = [r for r in rows if r["error_cm"] >= 3.0]
    if not hard:
        return None
    fig, ax = plt.subplots(figsize=(6.0, 4.0))
    ks = list(range(1, max_attempts + 1))
    for mode in MODES:
        runs = [r for r in hard if r["mode"] == mode]
        if not runs:
            continue
        rates = [within(runs, k) / len(runs) for k in ks]
        lo = [max(0.0, rates[i] - wilson(within(runs, k), len(runs))[0]) for i, k in enumerate(ks)]
        hi = [max(0.0, wilson(within(runs, k), len(runs))[1] - rates[i]) for i, k in enumerate(ks)]
        ax.errorbar(ks, rates, yerr=[lo, hi], marker="o", capsize=3, label=f"{mode} (n={len(runs)})")
    ax.axhline(0.9, color="grey", linestyle=":", linewidth=1)
    ax.set_xticks(ks)
    ax.set_xlabel("attempts (deployments on the robot)")
    ax.set_ylabel("share of runs grasped within k attempts")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title("Re-planning after a failed grasp, perception errors 3–7 cm")
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def report(rows: Sequence[dict[str, Any]], meta: dict[str, Any], max_attempts: int) -> str:
    """The report section (markdown) from ``rows``: numbers with sample sizes and 95 % intervals."""
    modes = [m for m in MODES if any(r["mode"] == m for r in rows)]
    lines = [
        "# Re-planning from what the avatar can know (issue 14)",
        "",
        f"Command: `{meta.get('command', 'mmt-experiment belief')}`; {meta.get('cores', '?')} cores shared "
        f"with other work; {meta.get('elapsed', '?')} s. Generated from `results.csv` by the same command.",
        "",
        "Each run: an object at its demonstrated pose, perceived `error_cm` off in a direction drawn from "
        "the seed; the error persists between looks; the driver states 4 cm and a correlation of 0.9. A run "
        f"deploys at most {max_attempts} times. `success within k`: the object was grasped by deployment "
        "k. Intervals are 95 % Wilson intervals; paired differences use an exact McNemar test on the same "
        "cases.",
        "",
        "## Success within k attempts, errors 3–7 cm (both objects)",
        "",
        "| mode | runs | "
        + " | ".join(f"within {k}" for k in range(1, max_attempts + 1))
        + " | updates (mean) "
        "| robot executions (mean) | wall s (mean) |",
        "|---|---|" + "---|" * max_attempts + "---|---|---|",
    ]
    hard = [r for r in rows if r["error_cm"] >= 3.0]
    for mode in modes:
        runs = [r for r in hard if r["mode"] == mode]
        if not runs:
            continue
        cells = []
        for k in range(1, max_attempts + 1):
            w = within(runs, k)
            lo, hi = wilson(w, len(runs))
            cells.append(f"{w}/{len(runs)} = {w / len(runs):.0%} [{lo:.0%}, {hi:.0%}]")
        lines.append(
            f"| {mode} | {len(runs)} | "
            + " | ".join(cells)
            + f" | {np.mean([r['updates'] for r in runs]):.1f} | "
            f"{np.mean([r['robot_executions'] for r in runs]):.1f} | "
            f"{np.mean([r['wall_s'] for r in runs]):.0f} |"
        )
    lines += ["", f"## Success within {max_attempts} attempts by error and object", ""]
    errors = sorted({r["error_cm"] for r in rows})
    objects = sorted({r["object"] for r in rows})
    lines.append("| mode | object | " + " | ".join(f"{e:g} cm" for e in errors) + " |")
    lines.append("|---|---|" + "---|" * len(errors))
    for mode in modes:
        for obj in objects:
            cells = []
            for e in errors:
                runs = [r for r in rows if r["mode"] == mode and r["object"] == obj and r["error_cm"] == e]
                cells.append(f"{within(runs, max_attempts)}/{len(runs)}" if runs else "—")
            lines.append(f"| {mode} | {obj} | " + " | ".join(cells) + " |")
    lines += ["", "## Against the target", ""]
    k = min(3, max_attempts)
    by_mode = {m: {_key(r)[1:]: r for r in hard if r["mode"] == m} for m in modes}
    belief = by_mode.get("belief", {})
    if belief:
        w = within(list(belief.values()), k)
        n = len(belief)
        lo, hi = wilson(w, n)
        verdict = "meets" if lo >= 0.9 else ("is consistent with" if hi >= 0.9 else "misses")
        lines.append(
            f"- `belief` succeeded within {k} attempts in {w} of {n} runs at 3–7 cm ({w / n:.0%}, 95 % "
            f"interval {lo:.0%}–{hi:.0%}): it {verdict} the target of 90 %"
            + (
                " (the interval's lower end is below 90 %: not shown at this sample size)."
                if verdict == "is consistent with"
                else "."
            )
        )
        for other, target in (("oracle", 0.9), ("reperceive", None)):
            other_runs = by_mode.get(other, {})
            common = sorted(set(belief) & set(other_runs))
            if not common:
                lines.append(f"- `{other}`: not run.")
                continue
            b = within([belief[c] for c in common], k)
            o = within([other_runs[c] for c in common], k)
            pairs = [
                (
                    bool(belief[c]["success"]) and belief[c]["attempts"] <= k,
                    bool(other_runs[c]["success"]) and other_runs[c]["attempts"] <= k,
                )
                for c in common
            ]
            b_only, o_only, p = mcnemar(pairs)
            if target is not None:
                ratio = b / o if o else float("nan")
                lines.append(
                    f"- against `{other}` on the same {len(common)} cases: belief {b}, oracle {o}: ratio "
                    f"{ratio:.2f} (target ≥ {target}); belief only {b_only}, oracle only {o_only} "
                    f"(McNemar p = {p:.3g})."
                )
            else:
                lines.append(
                    f"- against `{other}` on the same {len(common)} cases: belief {b}, reperceive {o}; "
                    f"belief only {b_only}, reperceive only {o_only} (McNemar p = {p:.3g})."
                )
    robot = [r for r in hard if r["mode"] == "robot"]
    if robot:
        lines.append(
            f"- `robot` ran on {len(robot)} runs at 3–7 cm (fewer seeds: every learning roll-out is an "
            f"execution on the robot, {np.mean([r['robot_executions'] for r in robot]):.0f} per run on "
            "average)."
        )
    notes = meta.get("notes")
    if notes:
        lines += ["", "## What the numbers say", "", *[str(n) for n in notes]]
    lines += [
        "",
        "![success within k attempts](belief.png)",
        "",
        "Columns of `results.csv`: mode, object, error_cm, seed, attempts (deployments made), success, "
        "updates (learner updates over all attempts), robot_executions (deployments plus, in `robot` mode, "
        "learning roll-outs executed on the robot), wall_s (seconds; the first attempt, shared by the "
        "learned modes, is counted in each), direction_deg, first_success, dmp_check (the farm's verdict "
        "on the DMP alone against the prior belief), belief_err_cm (the renewed belief's error after each "
        "failed attempt, scoring only), outcomes (per deployment: ok, fail<N fingers>, or unplanned: "
        "learning found no plan to deploy).",
        "",
    ]
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------- command line
def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="mmt-experiment belief", description=__doc__.split("\n\n")[0])
    p.add_argument("--objects", default="box,cylinder")
    p.add_argument("--errors", default="1,2,3,4,5,6,7", help="perception errors, centimetres")
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--robot-seeds", type=int, default=None, help="seeds for the robot mode (default --seeds)")
    p.add_argument("--modes", default=",".join(MODES))
    p.add_argument("--max-attempts", type=int, default=3)
    p.add_argument("--max-updates", type=int, default=30, help="learner updates per attempt")
    p.add_argument("--robot-max-updates", type=int, default=10)
    p.add_argument("--particles", type=int, default=128)
    p.add_argument("--std", type=float, default=4.0, help="the driver's stated spread, centimetres")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--out", type=Path, default=Path("out/belief"))
    p.add_argument("--report-only", action="store_true", help="only redraw the figure and the report")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = parser().parse_args(argv)
    try:
        modes = [m.strip() for m in args.modes.split(",") if m.strip()]
        bad = [m for m in modes if m not in MODES]
        if bad or not modes:
            raise ValueError(f"--modes: choose from {', '.join(MODES)} (got {args.modes!r})")
        objects = [resolve_object(o.strip()) for o in args.objects.split(",") if o.strip()]
        errors = [round(float(e), 3) for e in args.errors.split(",") if e.strip()]
        if not errors or not all(0 <= e <= 50 for e in errors):
            raise ValueError(f"--errors must be centimetres between 0 and 50, got {args.errors!r}")
        if args.seeds < 1 or args.max_attempts < 1 or args.max_updates < 0:
            raise ValueError("--seeds and --max-attempts must be >= 1, --max-updates >= 0")
        settings = CaseSettings(
            std=args.std / 100,
            max_attempts=args.max_attempts,
            particles=args.particles,
            max_updates=args.max_updates,
            robot_max_updates=args.robot_max_updates,
        )
    except (ValueError, KeyError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    robot_seeds = args.seeds if args.robot_seeds is None else args.robot_seeds
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    path = out / "results.csv"
    meta_path = out / "meta.json"
    meta: dict[str, Any] = json.loads(meta_path.read_text()) if meta_path.exists() else {}
    started = time.monotonic()
    if not args.report_only:
        meta.update(command="mmt-experiment belief " + " ".join(argv), cores=os.cpu_count())
        done = {_key(r) for r in read_rows(path)}
        status = _sweep(args, modes, objects, errors, robot_seeds, settings, path, done)
        meta["elapsed"] = round(float(meta.get("elapsed", 0.0)) + time.monotonic() - started, 1)
        meta["finished"] = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
        meta_path.write_text(json.dumps(meta, indent=2) + "\n")
        if status:
            return status
    rows = read_rows(path)
    if not rows:
        print(f"error: no results in {path}", file=sys.stderr)
        return 2
    figure(rows, out / "belief.png", args.max_attempts)
    (out / "report.md").write_text(report(rows, meta, args.max_attempts), encoding="utf-8")
    print(out / "results.csv", out / "belief.png", out / "report.md", sep="\n")
    return 0


def _sweep(
    args: argparse.Namespace,
    modes: Sequence[str],
    objects: Sequence[str],
    errors: Sequence[float],
    robot_seeds: int,
    settings: CaseSettings,
    path: Path,
    done: set[tuple[str, str, float, int]],
) -> int:
    new = not path.exists()
    with path.open("a", newline="") as f, open_evaluator(FarmConfig(workers=args.workers)) as farm:
        writer = csv.DictWriter(f, fieldnames=list(COLUMNS), extrasaction="ignore")
        if new:
            writer.writeheader()
        demos = {o: demonstration(o) for o in objects}
        try:
            for seed in range(args.seeds):  # seeds outermost: a run stopped early is balanced
                for error in errors:
                    for obj in objects:
                        todo = [
                            m
                            for m in modes
                            if (m != "robot" or seed < robot_seeds)
                            and (m, obj, round(error, 3), seed) not in done
                        ]
                        if not todo:
                            continue
                        for row in run_case(obj, error, seed, todo, farm, settings, demos[obj]):
                            writer.writerow(row)
                            f.flush()
                            print(_line(row), flush=True)
        except KeyboardInterrupt:
            print(f"\ninterrupted: the finished runs are kept in {path}", file=sys.stderr)
            return 130
    return 0


def _line(row: dict[str, Any]) -> str:
    keys = (
        "mode",
        "object",
        "error_cm",
        "seed",
        "attempts",
        "success",
        "updates",
        "robot_executions",
        "wall_s",
    )
    return " ".join(f"{k}={row[k]}" for k in keys) + f" outcomes={row['outcomes']}"


if __name__ == "__main__":
    sys.exit(main())
