"""What the paper's experiments run, on our scenes: one :class:`RunSpec` per learning run.

Every run is one demonstrated grasp (the scripted operator at the object's default pose, encoded as
DMPs), decoded for where the object is now and learned on the farm in the ``true`` world (the paper's
evaluation mode, standing in for learning on the robot), seeded by ``seed``:

- ``shift``: the object moved by ``shift`` along ``axis`` (x or y in metres, yaw in radians) during the
  delay, perceived exactly; learners × objects × axes × shifts × seeds → updates to success;
- ``uncertainty``: the box where it was demonstrated, perceived ``error`` metres off, with the true box
  in the direction ``direction`` from the perceived one; PI² with shape and goal learning, the goal
  exploration ``goal_std`` as the parameter. Seed ``s`` of ``n`` puts the error at ``90° + 360° s / n``
  (seed 0 across the fingers, the direction where the DMP alone breaks first; the others spread evenly);
- ``curve``: every learner at one shift, a fixed number of updates (it does not stop at success), for
  the cost-per-update figure.

The exploration schedule is always that of a 100-update run (the paper's), so a capped run (``cap``
updates at most, the reduced sweep's budget) is exactly the start of the full one: a run that succeeds
within the cap has the same outcome in both.

:class:`SweepSize` holds the two presets: ``REDUCED`` (``make experiments``, under 20 minutes on two
cores) and ``FULL`` (the paper's grid: 0–40 cm every 5 cm, yaw every 15°, 5 seeds, 100 updates).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

from avatar_station.reach import OUT_OF_REACH
from common.vocabulary import LEARNERS, OBJECT_KINDS

SWEEPS: tuple[str, ...] = ("shift", "uncertainty", "curve")
OBJECTS: tuple[str, ...] = ("box", "cylinder")
"""The object kinds the shift sweep runs by default (any registered kind may be asked for)."""
AXES: tuple[str, ...] = ("x", "y", "yaw")
SCHEDULE_UPDATES = 100  # the exploration decays over this many updates, whatever the cap
DEFAULT_GOAL_STD = 0.04  # GraspLearning's default goal exploration (m)
UNCERTAINTY_LEARNER = "pi2"  # the paper's uncertainty experiment: PI² with shape and goal learning
CURVE_CONDITION = ("cylinder", "y", 0.40)  # the curve's object and shift: the DMP alone knocks it over
UNCERTAINTY_TARGET = "box"
UNREACHABLE = OUT_OF_REACH  # 0.04
"""m: a DMP-alone grasp whose inverse-kinematics residual at the grasp exceeds this is out of reach for
learning (the learned goal moves at most 2 cm in x and y from the decoded one, ``MIN_XY_BOUND``)."""


def _cm(*values: float) -> tuple[float, ...]:
    return tuple(round(v / 100.0, 4) for v in values)


def _deg(*values: float) -> tuple[float, ...]:
    return tuple(round(math.radians(v), 6) for v in values)


@dataclass(frozen=True)
class SweepSize:
    """How big a sweep is: seeds, the update cap, the grids, and whether out-of-reach grasps are learned.

    ``skip_unreachable``: a grasp the DMP alone cannot reach (its inverse-kinematics residual at the grasp
    beyond :data:`UNREACHABLE` m) is recorded as out of reach without learning: the learned goal may
    move only 2 cm from the decoded one, so no learner can fix it, and learning would spend the whole cap.
    """

    name: str
    seeds: int
    cap: int
    shifts: dict[str, tuple[float, ...]]
    errors: tuple[float, ...]
    goal_stds: tuple[float, ...]
    curve_updates: int
    curve_seeds: int
    learners: tuple[str, ...] | None = None
    """``None``: every learner registered (``common.vocabulary.LEARNERS``) when the runs are planned."""
    objects: tuple[str, ...] = OBJECTS
    skip_unreachable: bool = True

    def __post_init__(self) -> None:
        for name in ("seeds", "cap", "curve_updates", "curve_seeds"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if self.cap > SCHEDULE_UPDATES or self.curve_updates > SCHEDULE_UPDATES:
            raise ValueError(f"the update cap is at most {SCHEDULE_UPDATES} (the exploration schedule)")
        for learner in self.learners or ():
            LEARNERS.check(learner)
        for target in self.objects:
            OBJECT_KINDS.check(target)
        for axis in self.shifts:
            if axis not in AXES:
                raise ValueError(f"unknown axis {axis!r} (known: {', '.join(AXES)})")
        if any(e < 0 for e in self.errors) or any(g <= 0 for g in self.goal_stds):
            raise ValueError("perception errors must be >= 0 and goal exploration levels > 0")

    @property
    def learner_names(self) -> tuple[str, ...]:
        """The learners the sweeps run, in registration order when not chosen."""
        return LEARNERS.names() if self.learners is None else self.learners

    def with_overrides(self, **changes: object) -> SweepSize:
        """This size with some fields replaced (``None`` values are ignored)."""
        return replace(self, **{k: v for k, v in changes.items() if v is not None})  # type: ignore[arg-type]


REDUCED = SweepSize(
    name="reduced",
    seeds=3,
    cap=30,
    shifts={"x": _cm(0, 10, 20, 30, 40), "y": _cm(0, 10, 20, 30, 40), "yaw": _deg(0, 45, 90)},
    errors=_cm(1, 3, 5, 7),
    goal_stds=(0.015, 0.04),
    curve_updates=25,
    curve_seeds=3,
)
FULL = SweepSize(
    name="full",
    seeds=5,
    cap=100,
    shifts={
        "x": _cm(*range(0, 45, 5)),
        "y": _cm(*range(0, 45, 5)),
        "yaw": _deg(*range(0, 105, 15)),
    },
    errors=_cm(1, 2, 3, 4, 5, 6, 7),
    goal_stds=(0.015, 0.025, 0.04),
    curve_updates=100,
    curve_seeds=5,
    skip_unreachable=False,
)
SIZES = {"reduced": REDUCED, "full": FULL}


@dataclass(frozen=True)
class RunSpec:
    """One learning run (module docstring). ``cap``: updates at most (update 0 is the DMP alone);
    ``fixed_updates``: run all of them (the curve) instead of stopping at the first success."""

    sweep: str
    scene: str
    target: str
    axis: str
    shift: float
    learner: str
    seed: int
    cap: int
    error: float = 0.0
    direction: float = 0.0
    goal_std: float = DEFAULT_GOAL_STD
    fixed_updates: bool = False

    @property
    def key(self) -> str:
        """A run's identity in the results: everything that decides its outcome."""
        return "|".join(
            [
                self.sweep,
                self.scene,
                self.target,
                self.axis,
                f"{self.shift:.4f}",
                f"{self.error:.4f}",
                f"{math.degrees(self.direction):.1f}",
                f"{self.goal_std:.4f}",
                self.learner,
                str(self.seed),
                str(self.cap),
                "fixed" if self.fixed_updates else "stop",
            ]
        )

    @property
    def condition(self) -> tuple[str, str, str, float, float, float]:
        """What decides the DMP alone's outcome (the same for every learner, seed and exploration)."""
        return (self.scene, self.target, self.axis, self.shift, self.error, self.direction)

    def label(self) -> str:
        """A short human description (progress lines, picture names)."""
        parts = [self.target]
        if self.axis != "-":
            value = math.degrees(self.shift) if self.axis == "yaw" else 100 * self.shift
            parts.append(f"{self.axis}{value:+.0f}{'°' if self.axis == 'yaw' else 'cm'}")
        if self.error:
            parts.append(f"err {100 * self.error:.0f}cm@{math.degrees(self.direction):.0f}°")
            parts.append(f"goal σ {100 * self.goal_std:.1f}cm")
        parts += [self.learner, f"seed {self.seed}"]
        return " ".join(parts)

    def slug(self) -> str:
        """A file-name-safe label."""
        bits = [self.sweep, self.target]
        if self.axis != "-":
            value = round(math.degrees(self.shift)) if self.axis == "yaw" else round(100 * self.shift)
            bits.append(f"{self.axis}{'p' if value >= 0 else 'm'}{abs(value)}")
        if self.error:
            bits.append(f"err{round(100 * self.error)}cm-goal{round(1000 * self.goal_std)}mm")
        return "_".join([*bits, self.learner, f"s{self.seed}"])


def seed_list(n: int) -> tuple[int, ...]:
    return tuple(range(n))


def shift_runs(size: SweepSize, scene: str) -> list[RunSpec]:
    """Learners × objects × axes × shifts × seeds (the DMP alone's conditions first, learners inside)."""
    return [
        RunSpec("shift", scene, target, axis, shift, learner, seed, size.cap)
        for target in size.objects
        for axis, shifts in size.shifts.items()
        for shift in shifts
        for learner in size.learner_names
        for seed in seed_list(size.seeds)
    ]


def uncertainty_runs(size: SweepSize, scene: str) -> list[RunSpec]:
    """PI² with goal learning × goal exploration levels × perception errors × seeds (directions)."""
    n = size.seeds
    return [
        RunSpec(
            "uncertainty",
            scene,
            UNCERTAINTY_TARGET,
            "-",
            0.0,
            UNCERTAINTY_LEARNER,
            seed,
            size.cap,
            error=error,
            direction=round(math.radians(90.0 + 360.0 * seed / n) % (2 * math.pi), 6),
            goal_std=goal_std,
        )
        for goal_std in size.goal_stds
        for error in size.errors
        for seed in seed_list(n)
    ]


def curve_runs(size: SweepSize, scene: str) -> list[RunSpec]:
    """Every learner at :data:`CURVE_CONDITION` for ``curve_updates`` updates, ``curve_seeds`` seeds."""
    target, axis, shift = CURVE_CONDITION
    return [
        RunSpec("curve", scene, target, axis, shift, learner, seed, size.curve_updates, fixed_updates=True)
        for learner in size.learner_names
        for seed in seed_list(size.curve_seeds)
    ]


def plan(sweeps: Sequence[str], size: SweepSize, scene: str) -> list[RunSpec]:
    """The runs of ``sweeps`` (in that order) at ``size`` on ``scene``."""
    builders = {"shift": shift_runs, "uncertainty": uncertainty_runs, "curve": curve_runs}
    out: list[RunSpec] = []
    for sweep in sweeps:
        if sweep not in builders:
            raise ValueError(f"unknown sweep {sweep!r} (known: {', '.join(SWEEPS)})")
        out += builders[sweep](size, scene)
    return out
