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
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np
from numpy.typing import ArrayLike, NDArray

from common import frames
from common.scene import DEFAULT_HAND_POSE, OBJECTS, grasp_pose, resolve_object
from common.sim import GraspTiming, min_jerk
from common.workspace import check_pose

Array = NDArray[np.float64]

DEMO_RATE = 100.0
GRIP_START = 0.01  # grip level that counts as "closing has started"
GRIP_CLOSED = 0.99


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

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if not (isinstance(value, int | float) and math.isfinite(value)):
                raise ValueError(f"OperatorTiming.{f.name} must be a finite number, got {value!r}")
            if value < 0:
                raise ValueError(f"OperatorTiming.{f.name} must not be negative, got {value!r}")
        for name in ("approach", "descent", "close", "lift"):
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
    lift_start, lift_duration, height = _measure_lift(t[i_closed:], z[i_closed:])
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


def _measure_lift(t: Array, z: Array) -> tuple[float, float, float]:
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
