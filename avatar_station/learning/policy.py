"""The learned policy (DMP weights and goal) and the DMP-derived matrices the learners need.

A :class:`Policy` is immutable: learners return a new one. A :class:`PolicyBasis` is built once per DMP
and time grid (``g_t``, ``ψ_j(t)``, ``G``), so updates never recompute them.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from common.dmp import N_DIMS, Dmp, basis_centres, phase

Array = NDArray[np.float64]


def _frozen(a: ArrayLike, name: str, shape: tuple[int, ...]) -> Array:
    """A read-only float copy of ``a`` with the given shape and finite values (``ValueError`` otherwise)."""
    out = np.array(a, dtype=float, copy=True)
    if out.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {out.shape}")
    if not np.all(np.isfinite(out)):
        raise ValueError(f"{name} contains NaN or infinite values")
    out.flags.writeable = False
    return out


@dataclass(frozen=True, eq=False)
class Policy:
    """DMP weights ``θ`` ``(6, K)`` and goal ``g`` ``(6,)``; both read-only copies."""

    weights: Array
    goal: Array

    def __post_init__(self) -> None:
        w = np.asarray(self.weights)
        if w.ndim != 2 or w.shape[0] != N_DIMS or w.shape[1] < 1:
            raise ValueError(f"policy weights must have shape (6, K), got {w.shape}")
        object.__setattr__(self, "weights", _frozen(w, "policy weights", w.shape))
        object.__setattr__(self, "goal", _frozen(self.goal, "policy goal", (N_DIMS,)))

    @classmethod
    def from_dmp(cls, dmp: Dmp) -> Policy:
        """The DMP's own weights and goal: the policy before any learning."""
        return cls(dmp.weights, dmp.goal)

    @property
    def n_basis(self) -> int:
        return int(self.weights.shape[1])

    def vector(self, with_goal: bool) -> Array:
        """The flat parameter vector ``[vec θ]`` or ``[vec θ, g]`` (row-major: dimension, then basis)."""
        parts = [self.weights.ravel()]
        if with_goal:
            parts.append(self.goal)
        return np.concatenate(parts)

    def with_vector(self, vector: ArrayLike, with_goal: bool) -> Policy:
        """A policy with parameters from a flat vector laid out as :meth:`vector`; without the goal the
        current goal is kept."""
        v = np.asarray(vector, dtype=float)
        n_w = N_DIMS * self.n_basis
        want = n_w + (N_DIMS if with_goal else 0)
        if v.shape != (want,):
            raise ValueError(f"parameter vector must have shape ({want},), got {v.shape}")
        goal = v[n_w:] if with_goal else self.goal
        return Policy(v[:n_w].reshape(N_DIMS, self.n_basis), goal)

    def to_plain(self) -> dict[str, Any]:
        """Nested lists of floats (JSON and msgpack friendly); exact inverse :meth:`from_plain`."""
        return {"weights": self.weights.tolist(), "goal": self.goal.tolist()}

    @classmethod
    def from_plain(cls, d: Mapping[str, Any]) -> Policy:
        try:
            return cls(np.asarray(d["weights"], dtype=float), np.asarray(d["goal"], dtype=float))
        except KeyError as exc:
            raise ValueError(f"policy state lacks {exc.args[0]!r}") from exc

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Policy):
            return NotImplemented
        return bool(np.array_equal(self.weights, other.weights) and np.array_equal(self.goal, other.goal))

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True, eq=False)
class PolicyBasis:
    """What the learners need from the DMP, computed once for its roll-out grid.

    ``features`` ``g_t`` ``(N, K)``, ``kernels`` ``ψ_j(t)`` ``(N, K)`` (raw Gaussians, used by PI²'s
    time averaging), ``response`` ``G`` ``(N, K)`` and ``times`` ``(N,)`` with step ``dt``.
    """

    dmp: Dmp
    times: Array
    features: Array
    kernels: Array
    response: Array

    @classmethod
    def from_dmp(cls, dmp: Dmp) -> PolicyBasis:
        times = dmp.times()
        centres, widths = basis_centres(dmp.n_basis, dmp.params.alpha_s)
        s = phase(times, dmp.duration, dmp.params.alpha_s)
        kernels = np.exp(-widths * (s[:, None] - centres) ** 2)
        arrays = [times, dmp.features(), kernels, dmp.weight_response()]
        for a in arrays:
            a.flags.writeable = False
        return cls(dmp, *arrays)

    @property
    def n_steps(self) -> int:
        return int(self.times.shape[0])

    @property
    def n_basis(self) -> int:
        return int(self.features.shape[1])

    @property
    def dt(self) -> float:
        return float(self.times[1] - self.times[0]) if self.n_steps > 1 else float(self.dmp.duration)

    def trajectories(self, weights: ArrayLike, goals: ArrayLike) -> Array:
        """Roll-outs ``(B, N, 6)`` of weights ``(B, 6, K)`` towards goals ``(B, 6)`` from the DMP's start."""
        return self.dmp.rollout_batch(weights, goals)

    def mean_trajectory(self, policy: Policy) -> Array:
        """The noise-free trajectory ``μ_θ(t)`` ``(N, 6)`` of a policy."""
        return self.trajectories(policy.weights[None], policy.goal[None])[0]
