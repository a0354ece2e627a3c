"""Does the evidence of one failed attempt help? A probe of the belief update, with a stand-in robot.

::

    python -m avatar_station.experiments.belief_probe [--objects box] [--errors 3,5,7] [--directions 8]
        [--seeds 1] [--particles 128] [--reperception bias|fresh] [--max-updates 30] [--workers 2]
        [--no-learn] [--out results.csv]

One **case** is an object truly at its demonstrated pose and perceived ``error`` metres off towards
``direction``. The avatar side knows only what the stand-in robot tells it:

1. the first perception ``y₁`` and the driver's stated standard deviation give the prior belief;
2. the DMP decoded for ``y₁`` (the DMP alone) is executed by the robot; a case where it grasps has
   nothing to learn from and is reported as ``dmp_alone``;
3. the failed attempt's :class:`~avatar_station.evidence.SensorRecord` is explained on the farm against
   every hypothesis in one batch, the robot perceives again (``y₂``, after the attempt: the object may
   have been pushed), and the belief is updated (:func:`~avatar_station.evidence.update_after_attempt`);
4. learning runs against the updated belief (the ``belief`` world) and its plan is executed by the robot
   on the object where the attempt left it.

The same is done for ``reperceive`` (the belief from ``y₂`` alone, no contact evidence) as the baseline.
The re-perception's error is either the same fixed error again (``bias``: a calibration error, what the
simulated robot does today) or a fresh draw with the stated standard deviation (``fresh``).

:class:`StandInRobot` stands in for the robot process (docs/architecture.md#what-knows-the-truth): it alone
holds the true pose and has
its own simulator. The truth is read here only to score the belief (the distance of its mean to the
truth), as the experiments' oracle mode does; nothing on the avatar side of a case sees it.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from avatar_station.belief import Belief, BeliefSettings
from avatar_station.evidence import (
    TIPPED,
    EvidenceModel,
    SensorRecord,
    predict_attempt,
    update_after_attempt,
)
from avatar_station.experiments.runner import Demo, demonstration
from avatar_station.farm import Evaluator, FarmConfig, open_evaluator
from avatar_station.grasp_task import GraspLearning, GraspSetup, belief_setup, decode, learn_grasp
from common import frames
from common.scene import DEFAULT_HAND_POSE, resolve_object
from common.sim import GraspSimulator, GraspTiming, build_episode, evaluate, finger_contacts

Array = NDArray[np.float64]
REPERCEPTION = ("bias", "fresh")


class StandInRobot:
    """The robot process's part, in this process: the true pose, a perception error, its own simulator.

    The first :meth:`perceive` reports the true pose plus ``bias`` (x, y metres); later ones the same
    (``reperception = "bias"``) or the true pose plus a fresh Gaussian error of ``noise`` metres per axis
    (``"fresh"``). :meth:`execute` simulates the reach at the true pose and returns the sensor record; the
    object then stays where a failed execution left it (upright again: a tipped one sets ``tipped``).
    """

    def __init__(
        self,
        target: str,
        true_pose: ArrayLike,
        bias: ArrayLike,
        *,
        reperception: str = "bias",
        noise: float = 0.0,
        rng: np.random.Generator | None = None,
    ) -> None:
        if reperception not in REPERCEPTION:
            raise ValueError(f"reperception must be one of {REPERCEPTION}, got {reperception!r}")
        self.target = resolve_object(target)
        self._true = np.array(true_pose, dtype=float)
        self._bias = np.array(bias, dtype=float)
        self._reperception = reperception
        self._noise = float(noise)
        self._rng = rng or np.random.default_rng(0)
        self._looks = 0
        self._sim = GraspSimulator.build(self.target, 1, objects=[self.target])
        self.tipped = False

    def __enter__(self) -> StandInRobot:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def perceive(self) -> Array:
        pose = self._true.copy()
        if self._looks == 0 or self._reperception == "bias":
            pose[:2] += self._bias
        else:
            pose[:2] += self._rng.normal(0.0, self._noise, 2)
        self._looks += 1
        return pose

    def execute(self, reach: ArrayLike, dt: float, timing: GraspTiming) -> SensorRecord:
        episode = build_episode(
            self._sim.scene, np.asarray(reach, dtype=float)[None], dt, timing, self._true[None]
        )
        sensordata, _ = self._sim.rollout(episode)
        result = evaluate(self._sim.scene, sensordata, episode.close_step)
        record = SensorRecord.from_result(result, 0, finger_contacts(self._sim.scene, sensordata)[0])
        rpy = frames.quat_to_euler(result.object_end_quat[0])
        self.tipped = bool(np.any(np.abs(rpy[:2]) > TIPPED))
        if not result.success[0]:
            self._true[:2] = result.object_end[0, :2]
            self._true[5] = rpy[2]
        return record

    def dry_run(self, reach: ArrayLike, dt: float, timing: GraspTiming) -> bool:
        """Whether ``reach`` would grasp the object where it is now (the world is not changed: plans
        compared on one case all start from the same world)."""
        result = self._sim.run(np.asarray(reach, dtype=float)[None], dt, timing, self._true[None])
        return bool(result.success[0])

    def truth(self) -> Array:
        """For scoring only (see the module docstring)."""
        return self._true.copy()

    def close(self) -> None:
        self._sim.close()


@dataclass(frozen=True)
class ProbeSettings:
    """The avatar's side of a case: belief size, the driver's stated standard deviation (m), the
    evidence model, the learning's update cap and robust check, and the re-perception's error model."""

    belief: BeliefSettings = field(default_factory=BeliefSettings)
    position_std: float = 0.04
    evidence: EvidenceModel = field(default_factory=EvidenceModel)
    max_updates: int = 30
    check_draws: int = 8
    check_success: float = 0.75
    reperception: str = "bias"
    correlation: float | None = None
    learn: bool = True
    learn_from: tuple[str, ...] = ("belief", "reperceive")

    def __post_init__(self) -> None:
        if self.reperception not in REPERCEPTION:
            raise ValueError(f"reperception must be one of {REPERCEPTION}, got {self.reperception!r}")

    @property
    def rho(self) -> float:
        """The correlation between looks the driver states: 0.9 for a persistent error (``bias``; stated
        below 1, a little conservative), 0 for fresh ones, unless ``correlation`` is given."""
        if self.correlation is not None:
            return self.correlation
        return 0.9 if self.reperception == "bias" else 0.0


def _distance(belief_mean: Array, truth: Array) -> float:
    return float(np.linalg.norm(belief_mean[:2] - truth[:2]))


def run_case(
    target: str,
    error: float,
    direction: float,
    seed: int,
    evaluator: Evaluator,
    settings: ProbeSettings | None = None,
    demo: Demo | None = None,
) -> dict[str, Any]:
    """One case (module docstring); ``direction`` in degrees. Returns a flat row of plain values."""
    s = settings or ProbeSettings()
    name = resolve_object(target)
    demo = demo or demonstration(name)
    started = time.perf_counter()
    key = [seed, round(error * 1000), round(direction)]  # every case draws its own numbers
    rng = np.random.default_rng(key)
    a = math.radians(direction)
    bias = error * np.array([math.cos(a), math.sin(a)])
    row: dict[str, Any] = {
        "object": name,
        "error_cm": round(error * 100, 3),
        "direction": direction,
        "seed": seed,
    }
    robot = StandInRobot(
        name,
        demo.pose,
        bias,
        reperception=s.reperception,
        noise=s.position_std,
        rng=np.random.default_rng([*key, 7]),
    )
    with robot:
        y1 = robot.perceive()
        prior = Belief.from_perception(y1, s.position_std, 0.0, rng, s.belief)
        setup = GraspSetup(name, DEFAULT_HAND_POSE, demo.pose, y1, demo.timing)
        decoded = decode(demo.policy, setup)
        _, reach = decoded.rollout()
        record = robot.execute(reach, decoded.dt, demo.timing)
        truth_after = robot.truth()
        row.update(
            dmp_alone=record.success,
            touched="".join("1" if t else "0" for t in record.touched),
            pushed_cm=round(100 * float(np.linalg.norm(truth_after[:2] - demo.pose[:2])), 3),
            tipped=robot.tipped,
            prior_err_cm=100 * _distance(prior.mean, demo.pose),
            prior_err_after_cm=100 * _distance(prior.mean, truth_after),
            prior_spread_cm=100 * prior.position_spread,
        )
        if record.success:
            row["status"] = "dmp_alone"
            row["wall_s"] = time.perf_counter() - started
            return row
        predicted = predict_attempt(evaluator, name, reach, decoded.dt, demo.timing, prior)
        y2 = robot.perceive()
        full = update_after_attempt(
            prior,
            record,
            predicted,
            rng,
            perception=y2,
            position_std=s.position_std,
            previous=y1,
            correlation=s.rho,
            model=s.evidence,
            settings=s.belief,
        )
        contacts_only = update_after_attempt(
            prior, record, predicted, np.random.default_rng([*key, 11]), model=s.evidence, settings=s.belief
        )
        reperceived = Belief.from_perception(
            y2, s.position_std, 0.0, np.random.default_rng([*key, 13]), s.belief
        )
        row.update(
            status="evidence",
            consistent=full.consistent,
            reset=full.reset,
            ess_contacts=full.ess_contacts,
            predicted_push_cm=100 * full.predicted_push,
            reperceive_err_cm=100 * _distance(reperceived.mean, truth_after),
            contacts_err_cm=100 * _distance(contacts_only.belief.mean, truth_after),
            contacts_spread_cm=100 * contacts_only.belief.position_spread,
            belief_err_cm=100 * _distance(full.belief.mean, truth_after),
            belief_spread_cm=100 * full.belief.position_spread,
            truth_in_2sd=bool(
                _distance(full.belief.mean, truth_after) <= 2 * max(full.belief.position_spread, 1e-9)
            ),
        )
        if s.learn:
            for label, belief in (("belief", full.belief), ("reperceive", reperceived)):
                if label not in s.learn_from:
                    continue
                plan = learn_grasp(
                    demo.policy,
                    belief_setup(replace(setup, perceived_pose=y2), belief),
                    evaluator,
                    GraspLearning(
                        world="belief",
                        max_updates=s.max_updates,
                        check_draws=s.check_draws,
                        check_success=s.check_success,
                    ),
                    seed=seed,
                )
                grasped = plan.succeeded and robot.dry_run(plan.trajectory, plan.dmp.dt, demo.timing)
                row[f"{label}_learned"] = plan.succeeded
                row[f"{label}_updates"] = plan.updates
                row[f"{label}_success"] = grasped
    row["wall_s"] = time.perf_counter() - started
    return row


# ---------------------------------------------------------------------------------------------- command line
def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="belief_probe", description=__doc__.split("\n\n")[0])
    p.add_argument("--objects", default="box")
    p.add_argument("--errors", default="3,5,7", help="perception errors, centimetres")
    p.add_argument("--directions", type=int, default=8, help="directions, evenly spaced from 0°")
    p.add_argument("--seeds", type=int, default=1)
    p.add_argument("--particles", type=int, default=128)
    p.add_argument("--std", type=float, default=0.04, help="the driver's stated standard deviation (m)")
    p.add_argument("--reperception", choices=REPERCEPTION, default="bias")
    p.add_argument("--onset-std", type=float, default=0.05)
    p.add_argument("--lift-std", type=float, default=0.0, help="0 leaves the lift term out")
    p.add_argument("--hand-std", type=float, default=0.0, help="0 leaves the hand term out")
    p.add_argument("--push-noise", type=float, default=0.0)
    p.add_argument("--correlation", type=float, default=None, help="default: 0.9 with bias, 0 with fresh")
    p.add_argument("--max-updates", type=int, default=30)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--no-learn", action="store_true")
    p.add_argument("--out", type=Path, default=None)
    args = p.parse_args(argv)
    settings = ProbeSettings(
        belief=BeliefSettings(particles=args.particles),
        position_std=args.std,
        evidence=EvidenceModel(
            onset_std=args.onset_std,
            lift_std=args.lift_std or None,
            hand_std=args.hand_std or None,
            push_noise=args.push_noise,
        ),
        max_updates=args.max_updates,
        reperception=args.reperception,
        correlation=args.correlation,
        learn=not args.no_learn,
    )
    rows: list[dict[str, Any]] = []
    writer = None
    out = open(args.out, "w", newline="") if args.out else None  # noqa: SIM115 (kept open for the run)
    try:
        with open_evaluator(FarmConfig(workers=args.workers)) as evaluator:
            for target in args.objects.split(","):
                demo = demonstration(resolve_object(target))
                for error in (float(e) / 100 for e in args.errors.split(",")):
                    for k in range(args.directions):
                        for seed in range(args.seeds):
                            row = run_case(
                                target, error, 360.0 * k / args.directions, seed, evaluator, settings, demo
                            )
                            rows.append(row)
                            print(_line(row), flush=True)
                            if out is not None:
                                if writer is None:
                                    writer = csv.DictWriter(
                                        out, fieldnames=list(_columns()), extrasaction="ignore"
                                    )
                                    writer.writeheader()
                                writer.writerow(row)
                                out.flush()
    finally:
        if out is not None:
            out.close()
    print(_summary(rows))
    return 0


def _columns() -> list[str]:
    return [
        "object",
        "error_cm",
        "direction",
        "seed",
        "status",
        "dmp_alone",
        "touched",
        "pushed_cm",
        "tipped",
        "prior_err_cm",
        "prior_err_after_cm",
        "prior_spread_cm",
        "consistent",
        "reset",
        "ess_contacts",
        "predicted_push_cm",
        "reperceive_err_cm",
        "contacts_err_cm",
        "contacts_spread_cm",
        "belief_err_cm",
        "belief_spread_cm",
        "truth_in_2sd",
        "belief_learned",
        "belief_updates",
        "belief_success",
        "reperceive_learned",
        "reperceive_updates",
        "reperceive_success",
        "wall_s",
    ]


def _line(row: dict[str, Any]) -> str:
    parts = [f"{k}={_fmt(row[k])}" for k in _columns() if k in row]
    return " ".join(parts)


def _fmt(v: Any) -> str:
    return f"{v:.2f}" if isinstance(v, float) else str(v)


def _summary(rows: list[dict[str, Any]]) -> str:
    ev = [r for r in rows if r.get("status") == "evidence"]
    lines = [f"{len(rows)} cases, {len(rows) - len(ev)} grasped by the DMP alone, {len(ev)} with evidence"]
    for key in (
        "prior_err_after_cm",
        "reperceive_err_cm",
        "contacts_err_cm",
        "belief_err_cm",
        "belief_spread_cm",
    ):
        vals = np.array([r[key] for r in ev], dtype=float)
        if vals.size:
            lines.append(
                f"  {key}: median {np.median(vals):.2f}, mean {vals.mean():.2f}, max {vals.max():.2f}"
            )
    for label in ("belief", "reperceive"):
        done = [r for r in ev if f"{label}_success" in r]
        if done:
            ok = sum(bool(r[f"{label}_success"]) for r in done)
            lines.append(f"  {label}: grasped the true pose in {ok} of {len(done)}")
    return "\n".join(lines)


if __name__ == "__main__":
    sys.exit(main())
