"""Propagation delay with correlated jitter.

``Delay(base, jitter, distribution, correlation)`` draws one delay per message, in seconds::

    z_n = ρ z_{n−1} + √(1 − ρ²) ε_n,   ε_n ~ N(0, 1)          (AR(1), stationary N(0, 1))
    u_n = Φ(z_n)                                               (Gaussian copula)
    d_n = max(0, base + jitter · Q(u_n))

``Q`` is the standardised quantile of the chosen distribution:

- ``uniform``: ``2u − 1``, so ``d ∈ [base − jitter, base + jitter]`` (Linux netem's ``delay T J``);
- ``normal``: ``Φ⁻¹(u) = z``, so ``jitter`` is the standard deviation;
- ``pareto``: a Pareto of shape ``a`` (default 3, heavy right tail) shifted and scaled to zero mean and
  unit variance, so ``jitter`` is again the standard deviation.

``correlation`` plays the part of netem's jitter correlation (the next delay leans towards the last), but
through the copula the marginal distribution stays exactly the configured one; netem's own weighted
average of successive random numbers shrinks the spread as the correlation grows. For ``normal`` the lag-1
autocorrelation of the delays is ``ρ``; for ``uniform`` it is ``(6/π) asin(ρ/2)``, within 0.02 of ``ρ``.

Pure: the random generator is passed in; the only state is the last ``z``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

Distribution = Literal["uniform", "normal", "pareto"]
_U_EPS = 1e-12


def standard_normal_cdf(z: float) -> float:
    return 0.5 * math.erfc(-z / math.sqrt(2.0))


def pareto_standardised(u: float, shape: float) -> float:
    """The ``u``-quantile of a Pareto(shape, x_m = 1), shifted and scaled to mean 0 and variance 1."""
    x = (1.0 - u) ** (-1.0 / shape)
    mean = shape / (shape - 1.0)
    std = math.sqrt(shape / ((shape - 1.0) ** 2 * (shape - 2.0)))
    return (x - mean) / std


@dataclass
class Delay:
    """Base one-way delay plus optional correlated jitter (seconds)."""

    base: float
    jitter: float = 0.0
    distribution: Distribution = "normal"
    correlation: float = 0.0
    pareto_shape: float = 3.0
    _z: float | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.base) and self.base >= 0):
            raise ValueError(f"base delay must be a non-negative number of seconds, got {self.base!r}")
        if not (math.isfinite(self.jitter) and self.jitter >= 0):
            raise ValueError(f"jitter must be a non-negative number of seconds, got {self.jitter!r}")
        if not 0.0 <= self.correlation < 1.0:
            raise ValueError(f"correlation must be in [0, 1), got {self.correlation!r}")
        if self.distribution not in ("uniform", "normal", "pareto"):
            raise ValueError(f"unknown jitter distribution {self.distribution!r}")
        if not self.pareto_shape > 2.0:
            raise ValueError(f"pareto_shape must exceed 2 (finite variance), got {self.pareto_shape!r}")

    def sample(self, rng: np.random.Generator) -> float:
        """The next delay."""
        if self.jitter == 0.0:
            return self.base
        eps = float(rng.standard_normal())
        rho = self.correlation
        z = eps if self._z is None else rho * self._z + math.sqrt(1.0 - rho * rho) * eps
        self._z = z
        return max(0.0, self.base + self.jitter * self._standardised(z))

    def _standardised(self, z: float) -> float:
        if self.distribution == "normal":
            return z
        u = min(max(standard_normal_cdf(z), _U_EPS), 1.0 - _U_EPS)
        if self.distribution == "uniform":
            return 2.0 * u - 1.0
        return pareto_standardised(u, self.pareto_shape)
