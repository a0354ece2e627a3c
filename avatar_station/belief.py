"""The avatar's belief about where an object stands: weighted pose hypotheses (particles), pure math.

Notation (``docs/algorithms.md#belief-over-the-object-pose``)::

    x_i = (x, y, yaw)      the object's horizontal pose under hypothesis i, i = 1..M
    w_i                    its weight, Σ w_i = 1
    prior                  x_i ~ N(y₀, Σ), Σ = diag(σ_p², σ_p², σ_ψ²)  (a perception y₀, the driver's σ)
    perception y           p(y | x_i) = N(y − x_i; 0, Σ)               (yaw differences wrapped to ±π)
    ESS                    1 / Σ w_i²
    resampling             systematic, when ESS < M / 2, then roughening: every dimension d jittered by
                           N(0, s_d²), s_d = max(K · range_d · M^(−1/3), f · σ_d)   (Gordon et al. 1993)

A dimension whose stated standard deviation is 0 (a yaw the driver is sure of) is fixed: its particles all
equal the perception, a perception's likelihood ignores it, and it is not jittered while the hypotheses
agree on it (the jitter floor is a fraction of σ; only a spread the motion model made is roughened).

The rest of the object's pose (its height, roll and pitch: it stands upright on the table) is the
``base`` pose the belief was made from; :meth:`Belief.poses` returns full 6-D poses for the simulator.

A :class:`Belief` is immutable: every update returns a new one. Randomness comes in as a
``numpy.random.Generator`` (initialisation, resampling) or as integer seeds (:meth:`Belief.poses`, one
per roll-out, as the learning loop hands them out), so the same inputs give the same belief on any
machine. :meth:`Belief.to_plain` is JSON and msgpack friendly (lists of floats, no NaN) and
:meth:`Belief.from_plain` restores it bit for bit.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]
DIMS: tuple[str, ...] = ("x", "y", "yaw")
POSE_INDEX = (0, 1, 5)  # where (x, y, yaw) sit in a 6-D pose (x, y, z, roll, pitch, yaw)
FORMAT = "mmt.belief/1"


@dataclass(frozen=True)
class BeliefSettings:
    """How large the belief is and how it is kept healthy.

    ``particles``: M (64–256; each hypothesis costs one roll-out when an attempt is explained).
    ``resample_below``: resample when ESS < this fraction of M
    (``docs/algorithms.md#belief-over-the-object-pose``: ½).
    ``roughening``: K in the jitter rule above (Gordon's 0.2). ``jitter_floor``: f, the least jitter as
    a fraction of the stated standard deviation, so a belief that collapsed onto one hypothesis keeps some
    spread (with 4 cm stated: 4 mm). Measured after one failed attempt (36 box attempts at 3–7 cm, the
    probe in ``avatar_station.experiments.belief_probe``): f = 0.05, 0.1, 0.2 gave the same error of the
    mean, and the truth within two spreads in 81 %, 86 %, 92 % of them.
    """

    particles: int = 128
    resample_below: float = 0.5
    roughening: float = 0.2
    jitter_floor: float = 0.1

    def __post_init__(self) -> None:
        if not isinstance(self.particles, int) or isinstance(self.particles, bool) or self.particles < 2:
            raise ValueError(f"BeliefSettings.particles must be an integer >= 2, got {self.particles!r}")
        for name, low, high in (
            ("resample_below", 0.0, 1.0),
            ("roughening", 0.0, 10.0),
            ("jitter_floor", 0.0, 1.0),
        ):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and low <= value <= high):
                raise ValueError(f"BeliefSettings.{name} must be a number in [{low}, {high}], got {value!r}")


@dataclass(frozen=True, eq=False)
class Belief:
    """Weighted hypotheses ``particles`` ``(M, 3)`` = (x, y, yaw) with ``weights`` ``(M,)`` summing to 1,
    the full ``base`` pose ``(6,)`` they vary, and the stated standard deviations ``sigma`` ``(3,)``."""

    particles: Array
    weights: Array
    base: Array
    sigma: Array

    def __post_init__(self) -> None:
        p = np.array(self.particles, dtype=float)
        w = np.array(self.weights, dtype=float)
        base = np.array(self.base, dtype=float)
        sigma = np.array(self.sigma, dtype=float)
        if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 2:
            raise ValueError(f"belief particles must have shape (M >= 2, 3) (x, y, yaw), got {p.shape}")
        if w.shape != (p.shape[0],):
            raise ValueError(f"belief weights must have shape ({p.shape[0]},), got {w.shape}")
        if base.shape != (6,) or sigma.shape != (3,):
            raise ValueError(
                f"belief base must be a 6-D pose and sigma a 3-vector, got {base.shape}, {sigma.shape}"
            )
        for name, a in (("particles", p), ("weights", w), ("base", base), ("sigma", sigma)):
            if not np.all(np.isfinite(a)):
                raise ValueError(f"belief {name} contain NaN or infinite values")
        if np.any(w < 0) or not math.isclose(float(w.sum()), 1.0, rel_tol=0, abs_tol=1e-9):
            raise ValueError(f"belief weights must be non-negative and sum to 1, got sum {float(w.sum())!r}")
        if np.any(sigma < 0):
            raise ValueError(f"belief sigma must be non-negative, got {sigma.tolist()}")
        for name, a in (("particles", p), ("weights", w), ("base", base), ("sigma", sigma)):
            a.flags.writeable = False
            object.__setattr__(self, name, a)

    # ------------------------------------------------------------------ making one
    @classmethod
    def from_perception(
        cls,
        pose: ArrayLike,
        position_std: float,
        yaw_std: float,
        rng: np.random.Generator,
        settings: BeliefSettings | None = None,
    ) -> Belief:
        """The prior: M hypotheses drawn from N(perceived pose, diag(σ_p², σ_p², σ_ψ²)), equal weights."""
        s = settings or BeliefSettings()
        base = _pose(pose, "perceived pose")
        sigma = _sigma(position_std, yaw_std)
        noise = rng.standard_normal((s.particles, 3))
        particles = base[list(POSE_INDEX)][None, :] + noise * sigma[None, :]
        particles[:, 2] = _wrap(particles[:, 2])
        return cls(particles, np.full(s.particles, 1.0 / s.particles), base, sigma)

    # ------------------------------------------------------------------ what it says
    @property
    def size(self) -> int:
        return int(self.particles.shape[0])

    @property
    def ess(self) -> float:
        """The effective sample size ``1 / Σ w_i²`` (M for equal weights, 1 when one hypothesis is left)."""
        return float(1.0 / np.sum(self.weights**2))

    @property
    def mean(self) -> Array:
        """The weighted mean ``(3,)`` (the yaw a circular mean)."""
        xy = self.weights @ self.particles[:, :2]
        yaw = math.atan2(
            float(self.weights @ np.sin(self.particles[:, 2])),
            float(self.weights @ np.cos(self.particles[:, 2])),
        )
        return np.array([xy[0], xy[1], yaw])

    @property
    def covariance(self) -> Array:
        """The weighted covariance ``(3, 3)`` about :attr:`mean` (yaw deviations wrapped to ±π)."""
        d = self._deviations(self.mean)
        return (d * self.weights[:, None]).T @ d

    @property
    def std(self) -> Array:
        """Standard deviations ``(3,)`` of x, y and yaw."""
        return np.sqrt(np.maximum(np.diag(self.covariance), 0.0))

    @property
    def position_spread(self) -> float:
        """The horizontal spread in metres: ``sqrt(σ_x² + σ_y²)`` (the RMS distance from the mean)."""
        c = self.covariance
        return float(math.sqrt(max(c[0, 0] + c[1, 1], 0.0)))

    def mean_pose(self) -> Array:
        """The mean as a full 6-D pose (height, roll and pitch from :attr:`base`)."""
        pose = self.base.copy()
        pose[list(POSE_INDEX)] = self.mean
        return pose

    def particle_poses(self) -> Array:
        """Every hypothesis as a full 6-D pose ``(M, 6)``, in order (one roll-out each to explain an
        attempt)."""
        poses = np.repeat(self.base[None], self.size, axis=0)
        poses[:, list(POSE_INDEX)] = self.particles
        return poses

    def poses(self, seeds: ArrayLike) -> Array:
        """Draws by weight as full 6-D poses ``(B, 6)``, one per integer seed ``(B,)`` (the learning
        loop's per-roll-out seeds): the same seed always gives the same hypothesis."""
        s = np.asarray(seeds)
        if s.ndim != 1 or not np.issubdtype(s.dtype, np.integer):
            raise ValueError(f"seeds must be a 1-D integer array, got {s.dtype} {s.shape}")
        u = np.array([np.random.default_rng(int(seed)).random() for seed in s])
        return self.particle_poses()[self._indices(u)]

    def summary(self) -> dict[str, Any]:
        """Mean, spread and ESS as plain data: what a job record says about the belief."""
        return {
            "mean": [float(v) for v in self.mean_pose()],
            "std": [float(v) for v in self.std],
            "position_spread": self.position_spread,
            "ess": self.ess,
            "particles": self.size,
        }

    # ------------------------------------------------------------------ updating
    def reweighted(self, log_likelihood: ArrayLike) -> Belief:
        """``w_i ← w_i · exp(ℓ_i)``, normalised (in log space: only differences of ``ℓ`` matter)."""
        ll = np.asarray(log_likelihood, dtype=float)
        if ll.shape != (self.size,):
            raise ValueError(f"log-likelihood must have shape ({self.size},), got {ll.shape}")
        if np.any(np.isnan(ll)) or np.any(ll == np.inf):
            raise ValueError("log-likelihood contains NaN or +inf")
        with np.errstate(divide="ignore"):
            logw = np.log(self.weights) + ll
        top = float(np.max(logw))
        if not math.isfinite(top):
            raise ValueError("the evidence rules out every hypothesis (all likelihoods are zero)")
        w = np.exp(logw - top)
        return Belief(self.particles, w / w.sum(), self.base, self.sigma)

    def perception_log_likelihood(
        self, pose: ArrayLike, position_std: float, yaw_std: float, offsets: ArrayLike | None = None
    ) -> Array:
        """``log N(y − x_i − o_i; 0, Σ)`` ``(M,)`` up to a constant, for a perceived 6-D pose ``y``, with an
        expected perception error ``o_i`` ``(M, 3)`` per hypothesis (default none: an unbiased
        perception); dimensions with zero standard deviation are left out."""
        y = _pose(pose, "perceived pose")[list(POSE_INDEX)]
        sigma = _sigma(position_std, yaw_std)
        d = self.particles - y[None, :]
        if offsets is not None:
            o = np.asarray(offsets, dtype=float)
            if o.shape != self.particles.shape or not np.all(np.isfinite(o)):
                raise ValueError(f"perception offsets must be finite with shape {self.particles.shape}")
            d = d + o
        d[:, 2] = _wrap(d[:, 2])
        used = sigma > 0
        return -0.5 * np.sum((d[:, used] / sigma[used]) ** 2, axis=1)

    def fused(
        self, pose: ArrayLike, position_std: float, yaw_std: float, offsets: ArrayLike | None = None
    ) -> Belief:
        """The belief after a new perception ``pose`` with the driver's standard deviations (and the
        expected error ``offsets`` per hypothesis, see :meth:`perception_log_likelihood`)."""
        return self.reweighted(self.perception_log_likelihood(pose, position_std, yaw_std, offsets))

    def offsets_to(self, pose: ArrayLike) -> Array:
        """``y − x_i`` ``(M, 3)`` for a perceived 6-D pose ``y`` (yaw wrapped): the error that perception
        made if hypothesis ``i`` is the truth."""
        y = _pose(pose, "perceived pose")[list(POSE_INDEX)]
        d = y[None, :] - self.particles
        d[:, 2] = _wrap(d[:, 2])
        return d

    def moved(self, particles: ArrayLike) -> Belief:
        """The same weights on moved hypotheses ``(M, 3)`` (a predicted push: the motion model)."""
        p = np.array(particles, dtype=float)
        if p.shape != self.particles.shape:
            raise ValueError(f"moved particles must have shape {self.particles.shape}, got {p.shape}")
        p[:, 2] = _wrap(p[:, 2])
        return Belief(p, self.weights, self.base, self.sigma)

    def resampled(self, rng: np.random.Generator, settings: BeliefSettings | None = None) -> Belief:
        """Systematic resampling to equal weights, then roughening (module docstring)."""
        s = settings or BeliefSettings()
        m = self.size
        u = (rng.random() + np.arange(m)) / m
        chosen = self.particles[self._indices(u)]
        spread = np.ptp(self._deviations(self.mean)[self._indices(u)], axis=0)  # yaw: about the mean
        jitter = np.maximum(s.roughening * spread * m ** (-1.0 / 3.0), s.jitter_floor * self.sigma)
        p = chosen + rng.standard_normal(chosen.shape) * jitter[None, :]
        p[:, 2] = _wrap(p[:, 2])
        return Belief(p, np.full(m, 1.0 / m), self.base, self.sigma)

    def maybe_resampled(
        self, rng: np.random.Generator, settings: BeliefSettings | None = None
    ) -> tuple[Belief, bool]:
        """:meth:`resampled` if ESS < ``resample_below`` · M, else ``self``; and whether it resampled."""
        s = settings or BeliefSettings()
        if self.ess < s.resample_below * self.size:
            return self.resampled(rng, s), True
        return self, False

    # ------------------------------------------------------------------ plain data
    def to_plain(self) -> dict[str, Any]:
        """Plain data (lists of floats): JSON and msgpack keep every float64 exactly."""
        return {
            "format": FORMAT,
            "particles": [[float(v) for v in row] for row in self.particles],
            "weights": [float(v) for v in self.weights],
            "base": [float(v) for v in self.base],
            "sigma": [float(v) for v in self.sigma],
        }

    @classmethod
    def from_plain(cls, data: Mapping[str, Any]) -> Belief:
        """The belief :meth:`to_plain` made, bit for bit (``ValueError`` for anything else)."""
        if not isinstance(data, Mapping) or data.get("format") != FORMAT:
            got = data.get("format") if isinstance(data, Mapping) else type(data).__name__
            raise ValueError(f"not a belief (format {got!r}, want {FORMAT!r})")
        arrays = []
        for name in ("particles", "weights", "base", "sigma"):
            try:
                arrays.append(np.array(data[name], dtype=float))
            except KeyError:
                raise ValueError(f"malformed belief: no {name!r}") from None
            except (TypeError, ValueError) as exc:
                raise ValueError(f"malformed belief: {name} is not an array of numbers ({exc})") from exc
        return cls(*arrays)

    # ------------------------------------------------------------------ helpers
    def _indices(self, u: Array) -> NDArray[np.int64]:
        """Hypotheses at cumulative-weight positions ``u`` in [0, 1) (inverse CDF)."""
        cdf = np.cumsum(self.weights)
        return np.minimum(np.searchsorted(cdf, u, side="right"), self.size - 1).astype(np.int64)

    def _deviations(self, centre: Array) -> Array:
        d = self.particles - centre[None, :]
        d[:, 2] = _wrap(d[:, 2])
        return d


def _wrap(angle: ArrayLike) -> Array:
    """Angles wrapped to [−π, π) (those already inside are returned exactly as they are)."""
    a = np.asarray(angle, dtype=float)
    inside = (a >= -math.pi) & (a < math.pi)
    return np.where(inside, a, (a + math.pi) % (2.0 * math.pi) - math.pi)


def _pose(pose: ArrayLike, name: str) -> Array:
    a = np.array(pose, dtype=float)
    if a.shape != (6,):
        raise ValueError(f"{name} must be a 6-D pose (x, y, z, roll, pitch, yaw), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} contains NaN or infinite values")
    return a


def _sigma(position_std: float, yaw_std: float) -> Array:
    for name, value in (("position_std", position_std), ("yaw_std", yaw_std)):
        if not (isinstance(value, int | float | np.floating) and math.isfinite(value) and value >= 0):
            raise ValueError(f"{name} must be a non-negative finite number, got {value!r}")
    return np.array([position_std, position_std, yaw_std], dtype=float)
