"""The scripted operator: a human-like grasp demonstration, for tests, scenario runs and experiments.

A demonstration of grasping an object from the top, as a person at the input station would give it:

1. **approach** — minimum-jerk from the start pose to a pre-grasp pose ``pregrasp_height`` above the grasp
   pose (the hand turns to the object's yaw on the way);
2. **descent** — straight down to the grasp pose (minimum jerk);
3. **close** — the grip channel ramps from 0 (open) to 1 (closed) while the hand stays still;
4. **hold**, then **lift** straight up by ``lift_height`` (minimum jerk), then hold at the top.

The grasp pose is :func:`common.scene.grasp_pose` (the tool point between the fingertips, just above the
table, under the object's centre). Optionally a small seeded tremor (band-limited noise around 8–12 Hz,
as physiological tremor) is added to the poses; the random generator is passed in.

:func:`split_demo` cuts a demonstration into what the DMP encodes (the reach, up to the moment the grip
starts to close) and the :class:`common.sim.GraspTiming` of the rest.

Tasks of several steps (docs/architecture.md#tasks-of-several-steps): :func:`scripted_task_demo` demonstrates
a whole ``grasp``, ``place``
or ``tower`` task in one continuous motion. Each pick is the grasp above (approach, descent, close, hold,
lift), then a **carry** (minimum jerk to ``pregrasp_height`` above the place pose), a **place descent**,
the hand starts to **open** (``open_still``, to ``OPEN_STILL_GRIP``) and **withdraws** straight up by
``retreat_height`` while it opens the rest of the way (this hand curls its fingertips over a cube it
holds: opening them with the hand still sweeps them into the cube resting on its support); the next
pick starts from there. The place pose (:func:`place_pose`) puts the carried object's centre over its
support's top centre, turned to the support's yaw, its bottom ``PLACE_GAP`` above the support's top, as the
operator sees the object in the hand: closing this hand on a cube scoops it up against the palm (its centre
ends about 7 cm above the tool point), so the operator puts it down where it really is in the hand
(:func:`held_pose`, measured once per object in a simulated grasp), and never with the tool point lower
than ``PLACE_FLOOR`` above the table (a cube put on the pad is let go about 6 cm above it). ``place`` puts
``cube1`` on the pad (``common.scene.PADS``); ``tower`` puts cube A (``cube2``) on cube B (``cube1``),
then cube C (``cube3``) on A, where the first place left it (:data:`TOWER`).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, fields
from typing import Final

import numpy as np
from numpy.typing import ArrayLike, NDArray

from common import frames
from common.scene import (
    DEFAULT_HAND_POSE,
    OBJECTS,
    body_spec,
    grasp_pose,
    resolve_object,
    support_top,
)
from common.sim import GraspTiming, min_jerk
from common.workspace import check_pose

Array = NDArray[np.float64]

DEMO_RATE = 100.0
GRIP_START = 0.01  # grip level that counts as "closing has started"
GRIP_CLOSED = 0.99
PLACE_GAP = 0.005  # m: the carried object's bottom is put this far above its support (no press)
PLACE_FLOOR = 0.012  # m: the lowest tool point of a place (2 mm above the safety envelope's table clearance)
OPEN_STILL_GRIP = 0.6  # the grip the hand has opened to when it starts to withdraw
PLACE: Final = (("cube1", "pad"),)
"""The place task's pick: cube1 onto the pad."""
TOWER: Final = (("cube2", "cube1"), ("cube3", "cube2"))
"""The tower's picks: cube A (cube2) onto cube B (cube1), then cube C (cube3) onto A."""


@dataclass(frozen=True)
class OperatorTiming:
    """How the scripted operator paces a demonstration (seconds, metres). The reach is
    ``approach + descent`` (2 s by default); the rest matches :class:`GraspTiming`'s defaults."""

    approach: float = 1.5
    descent: float = 0.5
    close: float = 0.6
    hold: float = 0.2
    lift: float = 0.8
    settle: float = 0.4
    pregrasp_height: float = 0.10
    lift_height: float = 0.10
    carry: float = 1.5
    place_descent: float = 0.6
    open_still: float = 0.2
    retreat: float = 0.6
    retreat_height: float = 0.10

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not (isinstance(value, int | float) and math.isfinite(value)):
                raise ValueError(f"OperatorTiming.{f.name} must be a finite number, got {value!r}")
            if value < 0:
                raise ValueError(f"OperatorTiming.{f.name} must not be negative, got {value!r}")
        for name in (
            "approach",
            "descent",
            "close",
            "lift",
            "carry",
            "place_descent",
            "open_still",
            "retreat",
        ):
            if getattr(self, name) <= 0:
                raise ValueError(f"OperatorTiming.{name} must be positive, got {getattr(self, name)!r}")


@dataclass(frozen=True)
class Demonstration:
    """A recorded demonstration: ``times`` ``(N,)`` seconds from its start, tool-point ``poses``
    ``(N, 6)`` and the ``grip`` channel ``(N,)`` in [0, 1]."""

    times: Array
    poses: Array
    grip: Array

    def __post_init__(self) -> None:
        t = np.asarray(self.times, dtype=float)
        p = np.asarray(self.poses, dtype=float)
        g = np.asarray(self.grip, dtype=float)
        if t.ndim != 1 or t.shape[0] < 2:
            raise ValueError(f"times must be a 1-D array of at least 2 samples, got shape {t.shape}")
        if p.shape != (t.shape[0], 6):
            raise ValueError(f"poses must have shape ({t.shape[0]}, 6), got {p.shape}")
        if g.shape != t.shape:
            raise ValueError(f"grip must have shape {t.shape}, got {g.shape}")
        for name, a in (("times", t), ("poses", p), ("grip", g)):
            if not np.all(np.isfinite(a)):
                raise ValueError(f"{name} contains NaN or infinite values")
        if np.any(np.diff(t) <= 0):
            raise ValueError("times must be strictly increasing")
        if np.any((g < 0) | (g > 1)):
            raise ValueError("grip must lie in [0, 1]")
        object.__setattr__(self, "times", t)
        object.__setattr__(self, "poses", p)
        object.__setattr__(self, "grip", g)

    @property
    def duration(self) -> float:
        return float(self.times[-1] - self.times[0])


def scripted_demo(
    target: str,
    object_pose: ArrayLike | None = None,
    start: ArrayLike | None = None,
    *,
    timing: OperatorTiming | None = None,
    rate: float = DEMO_RATE,
    tremor: float = 0.0,
    rng: np.random.Generator | None = None,
) -> Demonstration:
    """A top-grasp demonstration of ``target`` (object name or kind) standing at ``object_pose`` (default:
    where the scene puts it).

    ``start`` is the hand's pose when recording starts (default ``DEFAULT_HAND_POSE``); ``rate`` the
    recording rate in Hz; ``tremor`` the RMS tremor in metres (and as many milliradians per millimetre in
    orientation), which needs ``rng``.
    """
    timing = timing or OperatorTiming()
    name = resolve_object(target)
    pose = OBJECTS[name].default_pose if object_pose is None else check_pose("object_pose", object_pose)
    y0 = DEFAULT_HAND_POSE.copy() if start is None else check_pose("start", start)
    if not (math.isfinite(rate) and 10.0 <= rate <= 10000.0):
        raise ValueError(f"rate must be between 10 Hz and 10 kHz, got {rate!r}")
    if not (math.isfinite(tremor) and 0.0 <= tremor <= 0.01):
        raise ValueError(f"tremor must be between 0 and 0.01 m RMS, got {tremor!r}")
    if tremor > 0 and rng is None:
        raise ValueError("a tremor needs a random generator (rng)")
    goal = grasp_pose(target, pose)
    goal[3:6] = frames.nearest_angles(goal[3:6], y0[3:6])
    pre = goal.copy()
    pre[2] += timing.pregrasp_height
    top = goal.copy()
    top[2] += timing.lift_height
    segments = [
        (timing.approach, y0, pre, 0.0, 0.0),
        (timing.descent, pre, goal, 0.0, 0.0),
        (timing.close, goal, goal, 0.0, 1.0),
        (timing.hold, goal, goal, 1.0, 1.0),
        (timing.lift, goal, top, 1.0, 1.0),
        (timing.settle, top, top, 1.0, 1.0),
    ]
    times, poses, grip = _sample_segments(segments, 1.0 / rate)
    if tremor > 0:
        assert rng is not None
        poses = poses + _tremor(times.shape[0], rate, tremor, rng)
    return Demonstration(times=times, poses=poses, grip=grip)


@dataclass(frozen=True, eq=False)
class TaskDemo:
    """A demonstration of a task and the scene it was given in: ``poses`` every body's pose when the
    recording started (the input station's local model), ``task`` its name and ``picks`` the
    ``(object, support)`` pairs it moved (none for a grasp, whose object is ``target``)."""

    task: str
    demo: Demonstration
    poses: Mapping[str, Array]
    picks: tuple[tuple[str, str], ...] = ()
    target: str | None = None
    after: Mapping[str, Array] = field(default_factory=dict)
    """Where each body is at the end of the demonstration, as the operator left it."""


@functools.cache
def held_pose(carried: str) -> tuple[float, float, float]:
    """Where ``carried`` sits in the closed hand after the scripted grasp: its centre's offset from the
    tool point ``(x, y, z)`` in the hand's frame, measured once in a simulated grasp of it at its default
    pose (the local model shows the operator where the object is in the hand)."""
    from common.sim import GraspSimulator, build_episode  # MuJoCo only where a demonstration needs it

    name = resolve_object(carried)
    pose = OBJECTS[name].default_pose
    reach, timing = split_demo(scripted_demo(name, pose))
    with GraspSimulator.build(name, objects=[name]) as sim:
        episode = build_episode(sim.scene, reach.poses[None], float(reach.times[1] - reach.times[0]), timing)
        sensordata, _ = sim.rollout(episode)
    hand = reach.poses[-1] + np.array([0.0, 0.0, timing.lift_height, 0.0, 0.0, 0.0])
    centre = sensordata[0, -1, sim.scene.object_pos_adr : sim.scene.object_pos_adr + 3]
    offset = frames.euler_to_matrix(hand[3:6]).T @ (centre - hand[:3])
    return float(offset[0]), float(offset[1]), float(offset[2])


def place_pose(carried: str, support: str, support_pose: ArrayLike, *, gap: float = PLACE_GAP) -> Array:
    """The tool pose at which the hand opens to put ``carried`` (held as :func:`held_pose` says) on
    ``support`` at ``support_pose``: the carried object's centre over the support's top centre, its bottom
    ``gap`` above the support's top, turned to the support's yaw; the tool point never lower than
    ``PLACE_FLOOR`` above the table."""
    s = check_pose("support_pose", support_pose)
    top = support_top(support, s)
    held = np.array(held_pose(carried))
    turn = frames.euler_to_matrix([0.0, 0.0, s[5]])
    tool = top + np.array([0.0, 0.0, OBJECTS[carried].half_height + gap]) - turn @ held
    return np.array([tool[0], tool[1], max(tool[2], PLACE_FLOOR), 0.0, 0.0, s[5]])  # the table is z = 0


def resting_pose(carried: str, support: str, support_pose: ArrayLike) -> Array:
    """Where ``carried`` rests when put on ``support`` by :func:`place_pose` (centred, support's yaw)."""
    s = check_pose("support_pose", support_pose)
    top = support_top(support, s)
    return np.array([top[0], top[1], top[2] + OBJECTS[carried].half_height, 0.0, 0.0, s[5]])


def scripted_task_demo(
    task: str,
    poses: Mapping[str, ArrayLike] | None = None,
    start: ArrayLike | None = None,
    *,
    picks: Sequence[tuple[str, str]] | None = None,
    target: str = "box",
    timing: OperatorTiming | None = None,
    rate: float = DEMO_RATE,
    tremor: float = 0.0,
    rng: np.random.Generator | None = None,
) -> TaskDemo:
    """One continuous demonstration of ``task`` (``grasp``, ``place`` or ``tower``; module docstring).

    ``poses`` overrides bodies' poses by name (the others stand where the scene puts them); ``picks``
    replaces the task's ``(object, support)`` pairs (``place``: one pair; ``tower``: two, the second
    support the first object); ``target`` is the grasp task's object. The other arguments are
    :func:`scripted_demo`'s.
    """
    if task == "grasp":
        name = resolve_object(target)
        world = _world(poses, (name,))
        demo = scripted_demo(name, world[name], start, timing=timing, rate=rate, tremor=tremor, rng=rng)
        return TaskDemo(task, demo, world, (), name, dict(world))
    defaults = {"place": PLACE, "tower": TOWER}
    if task not in defaults:
        raise ValueError(f"unknown task {task!r}; expected grasp, place or tower")
    chosen: tuple[tuple[str, str], ...] = tuple(
        defaults[task] if picks is None else ((obj, support) for obj, support in picks)
    )
    want = len(defaults[task])
    if len(chosen) != want:
        raise ValueError(f"a {task} demonstration has {want} pick(s), got {len(chosen)}")
    for obj, support in chosen:
        if obj not in OBJECTS:
            raise ValueError(f"cannot pick {obj!r}: not an object of {sorted(OBJECTS)}")
        body_spec(support)
        if obj == support:
            raise ValueError(f"cannot put {obj} on itself")
    if task == "tower" and chosen[1][1] != chosen[0][0]:
        raise ValueError("the tower's second object goes on the first (cube C on cube A)")
    timing = timing or OperatorTiming()
    if not (math.isfinite(rate) and 10.0 <= rate <= 10000.0):
        raise ValueError(f"rate must be between 10 Hz and 10 kHz, got {rate!r}")
    if not (math.isfinite(tremor) and 0.0 <= tremor <= 0.01):
        raise ValueError(f"tremor must be between 0 and 0.01 m RMS, got {tremor!r}")
    if tremor > 0 and rng is None:
        raise ValueError("a tremor needs a random generator (rng)")
    world = _world(poses, tuple(n for pick in chosen for n in pick))
    initial = {n: p.copy() for n, p in world.items()}
    hand = DEFAULT_HAND_POSE.copy() if start is None else check_pose("start", start)
    segments: list[tuple[float, Array, Array, float, float]] = []
    for obj, support in chosen:
        segments += _pick_segments(timing, hand, obj, world[obj], support, world[support])
        hand = segments[-1][2]
        world[obj] = resting_pose(obj, support, world[support])
    segments.append((timing.settle, hand, hand, 0.0, 0.0))
    times, p, grip = _sample_segments(segments, 1.0 / rate)
    if tremor > 0:
        assert rng is not None
        p = p + _tremor(times.shape[0], rate, tremor, rng)
    return TaskDemo(task, Demonstration(times=times, poses=p, grip=grip), initial, chosen, None, world)


def _world(poses: Mapping[str, ArrayLike] | None, needed: tuple[str, ...]) -> dict[str, Array]:
    """The bodies' poses: every body ``needed`` (at its default pose unless given) and those given."""
    world = {n: body_spec(n).default_pose for n in needed}
    for name, pose in (poses or {}).items():
        body_spec(name)
        world[name] = check_pose(f"poses[{name!r}]", pose)
    return world


def _pick_segments(
    timing: OperatorTiming, hand: Array, obj: str, obj_pose: Array, support: str, support_pose: Array
) -> list[tuple[float, Array, Array, float, float]]:
    """Grasp ``obj``, carry it over ``support``, put it down, open and withdraw (from ``hand``)."""
    goal = grasp_pose(obj, obj_pose)
    goal[3:6] = frames.nearest_angles(goal[3:6], hand[3:6])
    pre = goal + np.array([0.0, 0.0, timing.pregrasp_height, 0.0, 0.0, 0.0])
    top = goal + np.array([0.0, 0.0, timing.lift_height, 0.0, 0.0, 0.0])
    place = place_pose(obj, support, support_pose)
    place[3:6] = frames.nearest_angles(place[3:6], goal[3:6])
    above = place + np.array([0.0, 0.0, timing.pregrasp_height, 0.0, 0.0, 0.0])
    away = place + np.array([0.0, 0.0, timing.retreat_height, 0.0, 0.0, 0.0])
    return [
        (timing.approach, hand, pre, 0.0, 0.0),
        (timing.descent, pre, goal, 0.0, 0.0),
        (timing.close, goal, goal, 0.0, 1.0),
        (timing.hold, goal, goal, 1.0, 1.0),
        (timing.lift, goal, top, 1.0, 1.0),
        (timing.carry, top, above, 1.0, 1.0),
        (timing.place_descent, above, place, 1.0, 1.0),
        (timing.open_still, place, place, 1.0, OPEN_STILL_GRIP),
        (timing.retreat, place, away, OPEN_STILL_GRIP, 0.0),
    ]


def split_demo(demo: Demonstration) -> tuple[Demonstration, GraspTiming]:
    """``(reach, timing)``: the reach (what the DMP encodes) up to the last sample before the grip starts
    to close, and the :class:`GraspTiming` of the rest, measured from the grip and height channels."""
    g, t, z = demo.grip, demo.times - demo.times[0], demo.poses[:, 2]
    closing = np.flatnonzero(g > GRIP_START)
    if closing.size == 0:
        raise ValueError("the demonstration never closes the hand (grip stays at 0)")
    i_close = max(int(closing[0]) - 1, 1)
    closed = np.flatnonzero(g >= GRIP_CLOSED)
    if closed.size == 0:
        raise ValueError(f"the demonstration never closes the hand fully (grip reaches {g.max():.2f} of 1)")
    i_closed = int(closed[0])
    lift_start, lift_duration, height = measure_lift(t[i_closed:], z[i_closed:])
    timing = GraspTiming(
        close_duration=float(t[i_closed] - t[i_close]),
        hold_duration=max(lift_start - float(t[i_closed]), 0.0),
        lift_height=height,
        lift_duration=lift_duration,
        settle_duration=max(float(t[-1]) - lift_start - lift_duration, 0.0),
    )
    reach = Demonstration(
        times=t[: i_close + 1].copy(), poses=demo.poses[: i_close + 1].copy(), grip=g[: i_close + 1].copy()
    )
    return reach, timing


# ---------------------------------------------------------------------------------------------- helpers
_LOW, _HIGH = 0.05, 0.95  # rise fractions timed on the (smoothed) height channel


def _min_jerk_inverse(fraction: float) -> float:
    """The phase ``s`` at which a minimum-jerk rise has covered ``fraction`` of its height."""
    grid = np.linspace(0.0, 1.0, 10001)
    return float(np.interp(fraction, min_jerk(grid), grid))


def measure_lift(t: Array, z: Array) -> tuple[float, float, float]:
    """``(start time, duration, height)`` of the lift in a height channel that begins with the hand closed.

    The channel is smoothed over 0.1 s (a tremor period or so); the rise is timed between 5 % and 95 % of
    its height and extended to its ends as a minimum-jerk rise would be, so a human-paced lift of another
    shape still gets a sensible duration.
    """
    dt = float(np.median(np.diff(t))) if t.shape[0] > 1 else 0.01
    width = max(round(0.1 / dt), 1)
    padded = np.pad(z, (width // 2, width - 1 - width // 2), mode="edge")
    smooth = np.convolve(padded, np.ones(width) / width, mode="valid")
    base, top = float(smooth[0]), float(smooth.max())
    height = top - base
    if height < 0.01:
        raise ValueError(
            f"the demonstration does not lift the object after closing the hand (rise {height:.3f} m)"
        )
    t_low = float(t[np.flatnonzero(smooth >= base + _LOW * height)[0]])
    t_high = float(t[np.flatnonzero(smooth >= base + _HIGH * height)[0]])
    s_low, s_high = _min_jerk_inverse(_LOW), _min_jerk_inverse(_HIGH)
    duration = max((t_high - t_low) / (s_high - s_low), 2.0 * dt)
    return t_low - s_low * duration, duration, height


def _sample_segments(
    segments: list[tuple[float, Array, Array, float, float]], step: float
) -> tuple[Array, Array, Array]:
    """Sample consecutive minimum-jerk segments (duration, from, to, grip from, grip to) at ``step``."""
    times, poses, grips = [np.zeros(1)], [segments[0][1][None, :]], [np.array([segments[0][3]])]
    t0 = 0.0
    for duration, a, b, g0, g1 in segments:
        n = round(duration / step)
        if n == 0:
            continue
        s = np.arange(1, n + 1) / n
        times.append(t0 + s * duration)
        poses.append(a[None, :] + min_jerk(s)[:, None] * (b - a)[None, :])
        grips.append(g0 + (g1 - g0) * s)  # the operator's hand closes at a steady rate
        t0 += duration
    return np.concatenate(times), np.concatenate(poses), np.concatenate(grips)


def _tremor(n: int, rate: float, rms: float, rng: np.random.Generator) -> Array:
    """Band-limited noise ``(n, 6)`` around 8–12 Hz with RMS ``rms`` m (``rms`` rad per metre for angles)."""
    freqs = np.fft.rfftfreq(n, d=1.0 / rate)
    band = ((freqs >= 8.0) & (freqs <= 12.0)).astype(float)
    if not band.any():
        return np.zeros((n, 6))
    spectrum = (rng.standard_normal((6, freqs.size)) + 1j * rng.standard_normal((6, freqs.size))) * band
    noise = np.fft.irfft(spectrum, n=n, axis=-1).T
    noise /= np.maximum(noise.std(axis=0, keepdims=True), 1e-12)
    scale = np.full(6, rms)
    return noise * scale
