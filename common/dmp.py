"""Discrete Dynamic Movement Primitives for 6-D end-effector trajectories.

One DMP per dimension ``d`` of ``(x, y, z, roll, pitch, yaw)``, after Ijspeert et al. (2013), with the
notation of ``docs/algorithms.md#dmp``::

    canonical       τ ṡ = −α_s s,                      s(0) = 1, s(T) = s_end (0.01)
    transformation  τ² ÿ = α (β (g − y) − τ ẏ) + f(s),  α = 25, β = α / 4
    forcing         f(s) = k_d · s · Σ_k ψ_k(s) θ_dk / Σ_k ψ_k(s),   ψ_k(s) = exp(−h_k (s − c_k)²)

``k_d = 1`` in the default *shape-preserving* formulation. In the *scaled* formulation
``k_d = (g_d − y0_d) / (g_d − y0_d)_demo``: Ijspeert's ``(g − y0)`` scaling with the weights kept in the
demonstration's units, so both formulations share one weight space; a new goal that flips the sign of
``g − y0`` then mirrors the movement (``docs/algorithms.md#dmp`` explains why that is not the default).
Dimensions
whose demonstrated amplitude is below ``1e-6`` keep ``k_d = 1``.

Roll-outs need no time loop: ``s(t)`` is closed-form, so the forcing is known at every step; the
transformation system is then a linear time-invariant filter. Its free response from ``(y0, ẏ0 = 0)`` is
the critically damped closed form, and its forced response is the exact zero-order-hold discretisation
(forcing sampled at mid-step, second-order accurate) run as a second-order IIR filter over the time axis
of a whole batch (``scipy.signal.lfilter``).

A roll-out whose start-to-goal offset differs from the demonstration's (a moved goal, a new start) does
not hand the transformation system the whole difference at once: that step would be an acceleration
jump at t = 0 of α β Δ / τ² (about 40 m/s² per metre for a 2 s reach), which a safety envelope rightly
refuses once an object moved 30 cm. The goal instead starts where the demonstration's offset puts it,
``y0 + k ⊙ (g − y0)_demo``, and moves to ``g`` as ``exp(−α_g t / τ)``: Ijspeert's goal filter in closed
form (``α_g = goal_alpha``, three times α_s by default: the goal's own residual at ``T`` is s_end³ of
the step, a roll-out still ends within 0.1 mm of a goal moved 40 cm, and the start's acceleration for a
40 cm move drops from 13.5 to about 4 m/s²). Being a known input of the same linear system, it goes
through the same filter as the forcing. The demonstration's own roll-out is unchanged, and so is every
dimension of the scaled formulation (whose forcing scales with the offset, so there is no step);
``goal_alpha = 0`` turns the filter off (the goal steps). ``demo_amplitude`` must be the demonstration's
``g − y0`` (``fit`` sets it; the wire carries it).

Times are seconds from the start of the movement; ``duration`` is τ.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from functools import lru_cache
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import expm
from scipy.signal import butter, filtfilt, lfilter

from common import frames
from common.workspace import check_pose

Array = NDArray[np.float64]
Formulation = Literal["shape", "scaled"]

N_DIMS = 6
ANGLE_DIMS = slice(3, 6)
DIM_NAMES = ("x", "y", "z", "roll", "pitch", "yaw")
MIN_SAMPLES = 10
DEFAULT_DT = 0.01
DEFAULT_CUTOFF_HZ = 8.0
MAX_SMOOTH_SAMPLES = 200_000
_SMALL_AMPLITUDE = 1e-6


@dataclass(frozen=True)
class DmpParameters:
    """The constants of the dynamical system; they travel with the weights because the weights mean
    nothing without them."""

    alpha: float = 25.0
    beta: float = 25.0 / 4.0
    s_end: float = 0.01
    formulation: Formulation = "shape"
    goal_alpha: float | None = None
    """Rate of the goal filter (see the module docstring); ``None``: three times α_s; 0: no filter."""

    @property
    def alpha_s(self) -> float:
        return -math.log(self.s_end)

    @property
    def alpha_g(self) -> float:
        return 3.0 * self.alpha_s if self.goal_alpha is None else float(self.goal_alpha)


def basis_centres(n_basis: int, alpha_s: float) -> tuple[Array, Array]:
    """Centres ``c_k`` (equally spaced in normalised time, so ``exp(−α_s k/(K−1))`` in phase) and widths
    ``h_k`` chosen so that neighbouring kernels cross at half height."""
    c = np.exp(-alpha_s * np.linspace(0.0, 1.0, n_basis))
    if n_basis == 1:
        return c, np.ones(1)
    dc = np.abs(np.diff(c))
    dc = np.append(dc, dc[-1])
    return c, 4.0 * math.log(2.0) / dc**2


def phase(t: ArrayLike, duration: float, alpha_s: float) -> Array:
    """Canonical phase ``s(t) = exp(−α_s t / τ)``."""
    return np.exp(-alpha_s * np.asarray(t, dtype=float) / duration)


def features(s: ArrayLike, centres: Array, widths: Array) -> Array:
    """Normalised, phase-gated basis ``g_k(s) = s ψ_k(s) / Σ_j ψ_j(s)``, shape ``(..., K)``.

    ``f(s) = g(s) · θ``; PI² uses these vectors per time step.
    """
    s = np.asarray(s, dtype=float)[..., None]
    psi = np.exp(-widths * (s - centres) ** 2)
    return s * psi / np.maximum(psi.sum(axis=-1, keepdims=True), 1e-300)


def _filter_coefficients(dt: float, duration: float, p: DmpParameters) -> tuple[Array, Array]:
    """IIR coefficients ``(b, a)`` of the map from the forcing (held over each step) to ``y − g``."""
    tau = duration
    a_cont = np.array([[0.0, 1.0], [-p.alpha * p.beta / tau**2, -p.alpha / tau]])
    b_cont = np.array([0.0, 1.0 / tau**2])
    # Exact ZOH discretisation through the augmented matrix exponential.
    aug = np.zeros((3, 3))
    aug[:2, :2] = a_cont
    aug[:2, 2] = b_cont
    e = expm(aug * dt)
    ad, bd = e[:2, :2], e[:2, 2]
    c = np.array([1.0, 0.0])
    adj = np.array([[-ad[1, 1], ad[0, 1]], [ad[1, 0], -ad[0, 0]]])
    b = np.array([0.0, c @ bd, c @ adj @ bd])
    a = np.array([1.0, -np.trace(ad), np.linalg.det(ad)])
    return b, a


def _free_response(t: Array, e0: Array, duration: float, p: DmpParameters) -> Array:
    """``y − g`` from rest at ``e0 = y0 − g`` with no forcing: ``e0 (1 + ω t) e^{−ω t}``, ω = α / (2τ).

    Exact for the critically damped case β = α/4; other gains fall back to the general 2×2 solution.
    """
    if math.isclose(p.beta, p.alpha / 4.0):
        w = p.alpha / (2.0 * duration)
        return e0[..., None] * ((1.0 + w * t) * np.exp(-w * t))
    tau = duration
    a_cont = np.array([[0.0, 1.0], [-p.alpha * p.beta / tau**2, -p.alpha / tau]])
    evals, evecs = np.linalg.eig(a_cont)
    coeff = np.linalg.solve(evecs, np.array([1.0, 0.0]))
    unit = np.real((evecs[0] * coeff) @ np.exp(np.outer(evals, t)))
    return e0[..., None] * unit


@dataclass(frozen=True)
class Dmp:
    """Six DMPs fitted to one demonstration: the policy the input station sends and the avatar decodes.

    ``weights`` is ``(6, K)``; ``start`` and ``goal`` are the demonstrated start and goal poses; ``dt`` is
    the step of roll-outs (that of the resampled demonstration). ``demo_amplitude`` is ``goal − start`` at
    fit time. Both formulations use it: the goal filter starts the goal at ``y0 + k ⊙ demo_amplitude``
    (so a roll-out to the demonstrated goal has no step, and a moved goal only the difference), and the
    scaled formulation's ``k`` divides by it. Zeros would make the whole start-to-goal offset a step at
    t = 0 (an acceleration jump of α β Δ / τ²), which the safety envelope refuses; leaving it out of
    :meth:`from_arrays` gives ``goal − start``, the value ``fit`` sets.
    """

    weights: Array
    start: Array
    goal: Array
    duration: float
    dt: float
    params: DmpParameters = field(default_factory=DmpParameters)
    demo_amplitude: Array = field(default_factory=lambda: np.zeros(N_DIMS))

    def __post_init__(self) -> None:
        w = np.asarray(self.weights, dtype=float)
        if w.ndim != 2 or w.shape[0] != N_DIMS or w.shape[1] < 1:
            raise ValueError(f"weights must have shape (6, K), got {w.shape}")
        for name in ("start", "goal", "demo_amplitude"):
            v = np.asarray(getattr(self, name), dtype=float)
            if v.shape != (N_DIMS,):
                raise ValueError(f"{name} must have shape (6,), got {v.shape}")
            object.__setattr__(self, name, v)
        object.__setattr__(self, "weights", w)
        _require_finite("weights", w)
        _require_finite("start", self.start)
        _require_finite("goal", self.goal)
        if not (math.isfinite(self.duration) and self.duration > 0):
            raise ValueError(f"duration must be a positive finite number of seconds, got {self.duration!r}")
        if not (math.isfinite(self.dt) and 0 < self.dt <= self.duration):
            raise ValueError(f"dt must be positive and at most the duration, got {self.dt!r}")
        if self.params.formulation not in ("shape", "scaled"):
            raise ValueError(f"formulation must be 'shape' or 'scaled', got {self.params.formulation!r}")

    # ------------------------------------------------------------------ structure
    @property
    def n_basis(self) -> int:
        return int(self.weights.shape[1])

    def times(self, duration: float | None = None) -> Array:
        """The roll-out time grid ``0, dt, …, duration`` (the last step shortened to land on it)."""
        tau = self.duration if duration is None else float(duration)
        n = max(round(tau / self.dt), 1) + 1
        return np.linspace(0.0, tau, n)

    def features(self, duration: float | None = None) -> Array:
        """Basis vectors ``g_t`` at each roll-out step, ``(N, K)``."""
        tau = self.duration if duration is None else float(duration)
        c, h = basis_centres(self.n_basis, self.params.alpha_s)
        return features(phase(self.times(tau), tau, self.params.alpha_s), c, h)

    def weight_response(self, duration: float | None = None) -> Array:
        """The linear map ``G`` ``(N, K)`` from one dimension's weights to its trajectory offset.

        ``y(θ + δθ) − y(θ) = G δθ`` in the shape formulation (and times ``k_d`` in the scaled one). The
        learners use it to turn an exploration level given in metres or radians into weight units.
        """
        tau = self.duration if duration is None else float(duration)
        t = self.times(tau)
        eye = np.eye(self.n_basis)
        return _forced_response(eye, t, tau, self.n_basis, self.params).T

    # ------------------------------------------------------------------ roll-outs
    def rollout(
        self,
        start: ArrayLike | None = None,
        goal: ArrayLike | None = None,
        duration: float | None = None,
        weights: ArrayLike | None = None,
    ) -> tuple[Array, Array]:
        """One roll-out: ``(times (N,), poses (N, 6))`` from ``start`` to ``goal`` over ``duration``.

        Missing arguments take the demonstrated values. ``weights`` (6, K) replaces the fitted ones.
        """
        w = self.weights if weights is None else _check_weights(weights, self.n_basis, batched=False)
        g = None if goal is None else check_pose("goal", goal)
        poses = self.rollout_batch(
            w[None], goals=None if g is None else g[None], start=start, duration=duration
        )
        return self.times(duration), poses[0]

    def rollout_batch(
        self,
        weights: ArrayLike,
        goals: ArrayLike | None = None,
        start: ArrayLike | None = None,
        duration: float | None = None,
    ) -> Array:
        """``B`` roll-outs at once: weights ``(B, 6, K)``, goals ``(B, 6)`` (default: the demo goal for
        all), one shared start ``(6,)``; returns poses ``(B, N, 6)`` on :meth:`times`."""
        w = _check_weights(weights, self.n_basis, batched=True)
        b = w.shape[0]
        if goals is None:
            g = np.broadcast_to(self.goal, (b, N_DIMS))
        else:
            g = np.asarray(goals, dtype=float)
            if g.shape != (b, N_DIMS):
                raise ValueError(f"goals must have shape ({b}, 6) to match the weights, got {g.shape}")
            _require_finite("goals", g)
        y0 = self.start if start is None else check_pose("start", start)
        tau = self.duration if duration is None else float(duration)
        if not (math.isfinite(tau) and tau > 0):
            raise ValueError(f"duration must be a positive finite number of seconds, got {duration!r}")
        t = self.times(tau)
        if b == 0:
            return np.zeros((0, t.size, N_DIMS))
        k = self.amplitude_scale(y0, g)  # (B, 6)
        forced = _forced_response(w.reshape(b * N_DIMS, -1), t, tau, self.n_basis, self.params)
        forced = forced.reshape(b, N_DIMS, -1) * k[..., None]
        free = _free_response(t, y0[None, :] - g, tau, self.params)  # (B, 6, N)
        out = g[..., None] + free + forced
        # How far the start-to-goal offset differs from the demonstration's (as the forcing sees it): the
        # step the goal filter smooths. Zero for the demonstration itself and for every scaled dimension.
        shift = (g - y0[None, :]) - k * self.demo_amplitude[None, :]
        if self.params.alpha_g > 0 and np.any(shift):
            out += _goal_filter_response(shift, t, tau, self.n_basis, self.params)
        return np.ascontiguousarray(np.moveaxis(out, -1, 1))

    def amplitude_scale(self, start: ArrayLike, goals: ArrayLike) -> Array:
        """The forcing factor ``k_d`` ``(B, 6)`` for one start and goals ``(B, 6)``: ones in the shape
        formulation, ``(g − y0) / (g − y0)_demo`` in the scaled one (so a weight perturbation moves the
        trajectory by ``k_d · G δθ``)."""
        start = np.asarray(start, dtype=float)
        goals = np.atleast_2d(np.asarray(goals, dtype=float))
        if self.params.formulation == "shape":
            return np.ones_like(goals)
        demo = self.demo_amplitude
        safe = np.abs(demo) > _SMALL_AMPLITUDE
        ratio = (goals - start[None, :]) / np.where(safe, demo, 1.0)
        return np.where(safe[None, :], ratio, 1.0)

    # ------------------------------------------------------------------ goals and copies
    def retarget(
        self, object_then: ArrayLike, object_now: ArrayLike, start: ArrayLike | None = None
    ) -> tuple[Array, Array]:
        """The new start-to-goal problem after the object moved from ``object_then`` to ``object_now``.

        The goal is the demonstrated goal expressed in the object's frame at demo time and re-expressed in
        its frame now, so the grasp moves and turns with the object. ``start`` is where the hand is now
        (default: the demonstrated start). Returns ``(start, goal)``.
        """
        then = check_pose("object_then", object_then)
        now = check_pose("object_now", object_now)
        y0 = self.start.copy() if start is None else check_pose("start", start)
        return y0, frames.transfer_pose(self.goal, then, now)

    def with_weights(self, weights: ArrayLike) -> Dmp:
        return replace(self, weights=_check_weights(weights, self.n_basis, batched=False).copy())

    def with_formulation(self, formulation: Formulation) -> Dmp:
        return replace(self, params=replace(self.params, formulation=formulation))

    # ------------------------------------------------------------------ plain arrays
    def to_arrays(self) -> dict[str, Array | float | str | None]:
        """Plain numbers and arrays (what the wire message carries); inverse of :meth:`from_arrays`."""
        return {
            "weights": self.weights.copy(),
            "start": self.start.copy(),
            "goal": self.goal.copy(),
            "duration": float(self.duration),
            "dt": float(self.dt),
            "alpha": float(self.params.alpha),
            "beta": float(self.params.beta),
            "s_end": float(self.params.s_end),
            "formulation": self.params.formulation,
            "goal_alpha": self.params.goal_alpha,
            "demo_amplitude": self.demo_amplitude.copy(),
        }

    @classmethod
    def from_arrays(cls, d: dict[str, object]) -> Dmp:
        """Rebuild a DMP from :meth:`to_arrays` output, validating every field."""
        missing = {"weights", "start", "goal", "duration", "dt"} - set(d)
        if missing:
            raise ValueError(f"DMP arrays lack {sorted(missing)}")
        params = DmpParameters(
            alpha=float(d.get("alpha", 25.0)),  # type: ignore[arg-type]
            beta=float(d.get("beta", 25.0 / 4.0)),  # type: ignore[arg-type]
            s_end=float(d.get("s_end", 0.01)),  # type: ignore[arg-type]
            formulation=str(d.get("formulation", "shape")),  # type: ignore[arg-type]
            goal_alpha=None if d.get("goal_alpha") is None else float(d["goal_alpha"]),  # type: ignore[arg-type]
        )
        if not (math.isfinite(params.alpha_g) and params.alpha_g >= 0):
            raise ValueError(f"DMP parameter goal_alpha must be finite and >= 0, got {params.alpha_g!r}")
        for name in ("alpha", "beta", "s_end"):
            value = getattr(params, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"DMP parameter {name} must be positive and finite, got {value!r}")
        if params.s_end >= 1.0:
            raise ValueError(f"DMP parameter s_end must be below 1, got {params.s_end!r}")
        amplitude = d.get("demo_amplitude")
        return cls(
            weights=np.asarray(d["weights"], dtype=float),
            start=np.asarray(d["start"], dtype=float),
            goal=np.asarray(d["goal"], dtype=float),
            duration=float(d["duration"]),  # type: ignore[arg-type]
            dt=float(d["dt"]),  # type: ignore[arg-type]
            params=params,
            demo_amplitude=(
                np.asarray(d["goal"], dtype=float) - np.asarray(d["start"], dtype=float)
                if amplitude is None
                else np.asarray(amplitude, dtype=float)
            ),
        )


def _forced_response(w: Array, t: Array, duration: float, n_basis: int, p: DmpParameters) -> Array:
    """Trajectory offsets ``(R, N)`` caused by forcing with weights ``w`` ``(R, K)`` from rest."""
    basis_t, b, a = _forcing_system(len(t), float(t[-1] - t[0]), duration, n_basis, p)
    return lfilter(b, a, w @ basis_t, axis=-1)


def _goal_filter_response(shift: Array, t: Array, duration: float, n_basis: int, p: DmpParameters) -> Array:
    """Offsets ``(B, 6, N)`` from the goal moving to ``g`` from ``g − shift`` as ``exp(−α_g t/τ)``: the goal
    term's difference ``α β (g(t) − g)`` is a forcing of the same system (mid-step, zero-order hold)."""
    _basis, b, a = _forcing_system(len(t), float(t[-1] - t[0]), duration, n_basis, p)
    dt = float(t[1] - t[0]) if len(t) > 1 else duration
    mid = np.minimum(t - t[0] + 0.5 * dt, duration)
    decay = np.exp(-p.alpha_g * mid / duration)
    drive = -p.alpha * p.beta * shift[..., None] * decay  # (B, 6, N)
    return lfilter(b, a, drive, axis=-1)


@lru_cache(maxsize=16)
def _forcing_system(
    n: int, span: float, duration: float, n_basis: int, p: DmpParameters
) -> tuple[Array, ...]:
    """The mid-step basis ``(K, N)`` and filter coefficients for one time grid, cached because the
    learners roll out the same grid thousands of times (read-only arrays)."""
    dt = span / (n - 1) if n > 1 else duration
    c, h = basis_centres(n_basis, p.alpha_s)
    mid = np.minimum(np.linspace(0.0, span, n) + 0.5 * dt, duration)
    basis_t = np.ascontiguousarray(features(phase(mid, duration, p.alpha_s), c, h).T)
    b, a = _filter_coefficients(dt, duration, p)
    for arr in (basis_t, b, a):
        arr.flags.writeable = False
    return basis_t, b, a


def fit(
    times: ArrayLike,
    poses: ArrayLike,
    n_basis: int = 50,
    *,
    dt: float = DEFAULT_DT,
    cutoff_hz: float | None = DEFAULT_CUTOFF_HZ,
    formulation: Formulation = "shape",
    regularization: float = 1e-8,
    params: DmpParameters | None = None,
) -> Dmp:
    """Fit six DMPs to one demonstration in one shot.

    ``times`` ``(N,)`` strictly increasing seconds (any spacing, e.g. a device stream); ``poses``
    ``(N, 6)``. Angles are unwrapped; the demo is put on a uniform grid at its own median step and
    low-passed without phase lag (2nd-order Butterworth, forward and backward) at ``cutoff_hz``, because
    the forcing target needs the second derivative and a tremor of a fraction of a millimetre at 1 kHz
    otherwise dominates it (human reaching has little content above a few Hz; ``None`` disables the
    filter). It is then resampled to the roll-out step ``dt``, derivatives are taken by finite
    differences, and the weights solve a ridge-regularised global least-squares problem per dimension
    (``regularization`` relative to the mean diagonal of ``ΦᵀΦ``).
    """
    t = np.asarray(times, dtype=float)
    y = np.asarray(poses, dtype=float)
    if t.ndim != 1:
        raise ValueError(f"times must be a 1-D array, got shape {t.shape}")
    if y.ndim != 2 or y.shape[1] != N_DIMS:
        raise ValueError(f"poses must have shape (N, 6) for x, y, z, roll, pitch, yaw, got {y.shape}")
    if y.shape[0] != t.shape[0]:
        raise ValueError(f"times has {t.shape[0]} samples but poses has {y.shape[0]}")
    if t.shape[0] < MIN_SAMPLES:
        raise ValueError(f"a demonstration needs at least {MIN_SAMPLES} samples, got {t.shape[0]}")
    _require_finite("times", t)
    _require_finite("poses", y)
    if np.any(np.diff(t) <= 0):
        bad = int(np.argmax(np.diff(t) <= 0))
        raise ValueError(f"times must be strictly increasing (sample {bad + 1} is at or before sample {bad})")
    if not isinstance(n_basis, int | np.integer) or n_basis < 1:
        raise ValueError(f"n_basis must be a positive integer, got {n_basis!r}")
    if formulation not in ("shape", "scaled"):
        raise ValueError(f"formulation must be 'shape' or 'scaled', got {formulation!r}")
    p = replace(params or DmpParameters(), formulation=formulation)

    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive number of seconds, got {dt!r}")
    if cutoff_hz is not None and not (math.isfinite(cutoff_hz) and cutoff_hz > 0):
        raise ValueError(f"cutoff_hz must be positive or None, got {cutoff_hz!r}")
    t = t - t[0]
    duration = float(t[-1])
    if dt > duration:
        raise ValueError(f"dt ({dt} s) must not exceed the demonstration's duration ({duration} s)")
    y = y.copy()
    y[:, ANGLE_DIMS] = np.unwrap(y[:, ANGLE_DIMS], axis=0)
    t, y = _smooth(t, y, cutoff_hz)
    grid = np.linspace(0.0, duration, max(round(duration / dt), 1) + 1)
    step = float(grid[1] - grid[0])
    yr = _interp(grid, t, y)
    yd = np.gradient(yr, step, axis=0, edge_order=2)
    ydd = np.gradient(yd, step, axis=0, edge_order=2)

    y0, g = yr[0], yr[-1]
    tau = duration
    f_target = tau**2 * ydd - p.alpha * (p.beta * (g - yr) - tau * yd)  # (N, 6)
    c, h = basis_centres(n_basis, p.alpha_s)
    phi = features(phase(grid, tau, p.alpha_s), c, h)  # (N, K)
    gram = phi.T @ phi
    lam = regularization * float(np.mean(np.diag(gram)))
    weights = np.linalg.solve(gram + lam * np.eye(n_basis), phi.T @ f_target).T  # (6, K)
    return Dmp(
        weights=weights,
        start=y0,
        goal=g,
        duration=duration,
        dt=step,
        params=p,
        demo_amplitude=g - y0,
    )


def _interp(grid: Array, t: Array, y: Array) -> Array:
    return np.stack([np.interp(grid, t, y[:, d]) for d in range(y.shape[1])], axis=1)


def _smooth(t: Array, y: Array, cutoff_hz: float | None) -> tuple[Array, Array]:
    """The demo on a uniform grid at its median step, low-passed at ``cutoff_hz`` without phase lag,
    with its first and last samples kept."""
    # The demo's own step, but never finer than 0.1 ms nor more than MAX_SMOOTH_SAMPLES samples: a
    # long, densely sampled demo must not cost gigabytes.
    step = max(float(np.median(np.diff(t))), 1e-4, float(t[-1]) / MAX_SMOOTH_SAMPLES)
    grid = np.linspace(0.0, float(t[-1]), max(round(float(t[-1]) / step), 1) + 1)
    yu = _interp(grid, t, y)
    nyquist = 0.5 / float(grid[1] - grid[0])
    if cutoff_hz is None or cutoff_hz >= 0.9 * nyquist or grid.size <= 3 * 3:
        return grid, yu
    b, a = butter(2, cutoff_hz / nyquist)
    smooth = filtfilt(b, a, yu, axis=0)
    # Keep the demonstrated start and end poses exactly (they are the movement's start and goal): a
    # linear correction adds no acceleration.
    ramp = (grid / grid[-1])[:, None]
    return grid, smooth + (yu[0] - smooth[0]) * (1.0 - ramp) + (yu[-1] - smooth[-1]) * ramp


def _require_finite(name: str, a: Array) -> None:
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains NaN or infinite values")


def _check_weights(w: ArrayLike, n_basis: int, *, batched: bool) -> Array:
    a = np.asarray(w, dtype=float)
    want = (N_DIMS, n_basis)
    if batched:
        if a.ndim != 3 or a.shape[1:] != want:
            raise ValueError(f"weights must have shape (B, 6, {n_basis}), got {a.shape}")
    elif a.shape != want:
        raise ValueError(f"weights must have shape (6, {n_basis}), got {a.shape}")
    _require_finite("weights", a)
    return a
