"""The cost of a grasp roll-out (``docs/algorithms.md#cost-of-a-roll-out``), pure: arrays in, arrays out, no
simulator.

::

    J = φ + Σ_t q_t,        q_t = (w_a ‖ẍ_t‖² + ½ θ_tᵀ R θ_t) dt
    φ = Φ + P_table + P_env,  Φ = 1 − N_fingers / 5,      P_table = w_F min((F_max / F_limit)², 4)
    P_env = w_E min(1 + E, 4) if E > 0 else 0

- ``ẍ_t`` is the commanded tool-point acceleration of the 6-D trajectory (second differences on its grid,
  the trajectory taken at rest before its start and after its end), in m/s² and rad/s² alike.
- ``θ_t`` is the policy's weights seen at step ``t``: the unprojected ``θ`` at every step (what the
  learners add themselves, ``avatar_station.learning``), or, with ``projected=True``, the part of ``θ``
  that acts at step ``t``, ``M_t θ`` with ``M_t = R⁻¹ g_t g_tᵀ / (g_tᵀ R⁻¹ g_t)`` (PI²'s projection; ``g_t``
  the basis features of step ``t``). ``R`` is a scalar or the diagonal ``(K,)``, the same for all six
  dimensions.
- ``P_table`` penalises pressing the hand into the table: ``F_max`` is the largest hand–table contact force
  of the roll-out. Without it, goal learning drives the goal into the table and still "succeeds"
  (``docs/algorithms.md#cost-of-a-roll-out``, physically valid grasps only); the simulator also refuses
  success above ``F_limit``.

Choice of weights, measured on the scripted 2 s demonstrations (box, cylinder, cube; DMP roll-outs at
10 ms): ``∫‖ẍ‖² dt`` is 1.9–3.1 (m²/s³) noise-free and 11–12 with 1 mm (and 1 mrad) RMS tremor; with
Gaussian exploration of the box DMP's weights scaled to a peak trajectory deviation (one standard
deviation) of 1, 2 and 4 cm (and as many centiradians) it is 6, 17 and 62 (median of 200 roll-outs; 95th
percentile 7, 22, 82). With ``w_a = 0.002`` the acceleration term is 0.004–0.006 for the demonstrations,
≈ 0.02 with tremor and 0.011 / 0.034 / 0.125 under exploration (95th percentile 0.164 at 4 cm). It orders
roll-outs that grasp with the same number of fingers (PI² normalises costs by their range, so a small term
still decides ties) but stays below one finger's worth of ``Φ`` (0.2) even under 4 cm exploration.
``w_F = 0.5`` makes a force at the limit cost more than two fingers, while the few newtons of an
incidental touch cost almost nothing (7 N, a goal 1.5 cm too low: 0.04); the penalty saturates at twice the
limit (2.0, more than any ``Φ``), so one roll-out that slams into the table (a goal 8 cm too low: 820 N)
cannot flatten the cost range PI² normalises by. ``R`` defaults to 0: the learners add the control cost
themselves.

- ``P_env`` prices a roll-out the safety envelope would refuse (``avatar_station.safety``: workspace,
  table clearance, speed and acceleration): ``E`` is its summed excess beyond the limits, each relative to
  its bound (``safety.EnvelopeBatch``). Any violation costs at least ``w_E`` (0.5 by default, like a table
  force at the limit: more than two fingers), so a plan that grasps in simulation but cannot be deployed
  never ties with one that can; the penalty grows with the excess and saturates at 4 ``w_E``. Without an
  envelope excess (``None``) the term is 0.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

N_FINGERS = 5
TABLE_FORCE_LIMIT = 25.0  # N; above it a grasp is not physically valid (the simulator refuses success)
ACCEL_WEIGHT = 0.002
TABLE_WEIGHT = 0.5
TABLE_RATIO_CAP = 2.0  # the penalty stops growing at twice the force limit
ENVELOPE_WEIGHT = 0.5
ENVELOPE_CAP = 4.0  # P_env stops growing at 4 w_E


@dataclass(frozen=True)
class CostWeights:
    """The weights of :func:`rollout_cost`: ``accel`` is ``w_a`` (s³/m², s³/rad²); ``control`` is ``R`` (a
    scalar or the diagonal ``(K,)``); ``table`` is ``w_F``; ``force_limit`` is ``F_limit`` (N);
    ``envelope`` is ``w_E``."""

    accel: float = ACCEL_WEIGHT
    control: float | tuple[float, ...] = 0.0
    table: float = TABLE_WEIGHT
    force_limit: float = TABLE_FORCE_LIMIT
    projected: bool = False
    envelope: float = ENVELOPE_WEIGHT

    def __post_init__(self) -> None:
        for name in ("accel", "table", "envelope"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"cost weight {name} must be finite and non-negative, got {value!r}")
        if not (math.isfinite(self.force_limit) and self.force_limit > 0):
            raise ValueError(f"force_limit must be a positive number of newtons, got {self.force_limit!r}")
        r = np.atleast_1d(np.asarray(self.control, dtype=float))
        if r.ndim != 1 or not np.all(np.isfinite(r)) or np.any(r < 0):
            raise ValueError(
                f"control weight R must be a non-negative scalar or diagonal, got {self.control!r}"
            )
        if self.projected and np.any(r <= 0):
            raise ValueError("the projected control cost needs a positive R (it uses R⁻¹)")


@dataclass(frozen=True)
class CostTerms:
    """The cost of ``B`` roll-outs, term by term. Per-step arrays ``(B, N)`` are already multiplied by
    ``dt``; their sums over steps are the scalar terms ``(B,)``. ``envelope`` is ``P_env`` (zeros when
    no envelope was judged)."""

    fingers: Array
    table: Array
    accel_steps: Array
    control_steps: Array
    accel: Array = field(init=False)
    control: Array = field(init=False)
    envelope: Array | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "accel", self.accel_steps.sum(axis=-1))
        object.__setattr__(self, "control", self.control_steps.sum(axis=-1))
        if self.envelope is None:
            object.__setattr__(self, "envelope", np.zeros_like(self.fingers))

    @property
    def terminal(self) -> Array:
        """``φ = Φ + P_table + P_env`` ``(B,)``: what PI² adds at the last step."""
        assert self.envelope is not None
        return self.fingers + self.table + self.envelope

    @property
    def state_steps(self) -> Array:
        """``q_t dt`` ``(B, N)``: acceleration plus control terms per step."""
        return self.accel_steps + self.control_steps

    @property
    def total(self) -> Array:
        """``J`` ``(B,)``."""
        return self.terminal + self.accel + self.control

    def row(self, i: int) -> dict[str, float]:
        """Roll-out ``i``'s terms as plain floats (for logs and JSON)."""
        return {
            "total": float(self.total[i]),
            "fingers": float(self.fingers[i]),
            "table": float(self.table[i]),
            "accel": float(self.accel[i]),
            "control": float(self.control[i]),
        }


def finger_cost(fingers: ArrayLike) -> Array:
    """``Φ = 1 − N_fingers / 5`` ``(B,)`` for finger counts ``(B,)`` in 0…5."""
    n = np.asarray(fingers, dtype=float)
    if n.ndim != 1:
        raise ValueError(f"fingers must be a 1-D array of counts, got shape {n.shape}")
    if not np.all(np.isfinite(n)) or np.any((n < 0) | (n > N_FINGERS)):
        raise ValueError(f"fingers must be counts between 0 and {N_FINGERS}")
    return 1.0 - n / N_FINGERS


def table_penalty(max_force: ArrayLike, weights: CostWeights | None = None) -> Array:
    """``P_table = w_F min(F_max / F_limit, 2)²`` ``(B,)`` for the largest hand–table forces ``(B,)`` (N)."""
    w = weights or CostWeights()
    f = np.asarray(max_force, dtype=float)
    if f.ndim != 1 or not np.all(np.isfinite(f)) or np.any(f < 0):
        raise ValueError(f"max_force must be a 1-D array of non-negative finite forces, got shape {f.shape}")
    return w.table * np.minimum(f / w.force_limit, TABLE_RATIO_CAP) ** 2


def envelope_penalty(excess: ArrayLike, weights: CostWeights | None = None) -> Array:
    """``P_env = w_E min(1 + E, 4)`` where ``E > 0``, else 0, ``(B,)`` for summed envelope excesses ``E``
    ``(B,)`` (``avatar_station.safety.EnvelopeBatch.total_excess``)."""
    w = weights or CostWeights()
    e = np.asarray(excess, dtype=float)
    if e.ndim != 1 or not np.all(np.isfinite(e)) or np.any(e < 0):
        raise ValueError(
            f"envelope excess must be a 1-D array of non-negative finite values, got shape {e.shape}"
        )
    return np.where(e > 0, w.envelope * np.minimum(1.0 + e, ENVELOPE_CAP), 0.0)


def acceleration_steps(poses: ArrayLike, dt: float) -> Array:
    """``‖ẍ_t‖² dt`` ``(B, N)`` of trajectories ``(B, N, 6)``, at rest before the start and after the end."""
    x = _check_poses(poses)
    dt = _check_dt(dt)
    padded = np.concatenate([x[:, :1], x, x[:, -1:]], axis=1)
    acc = (padded[:, 2:] - 2.0 * padded[:, 1:-1] + padded[:, :-2]) / dt**2
    return np.sum(acc**2, axis=-1) * dt


def control_steps(
    weights: ArrayLike, features: ArrayLike, dt: float, cost: CostWeights | None = None
) -> Array:
    """``½ θ_tᵀ R θ_t dt`` ``(B, N)`` for weights ``(B, 6, K)`` and basis features ``(N, K)``."""
    c = cost or CostWeights()
    w = np.asarray(weights, dtype=float)
    g = np.asarray(features, dtype=float)
    if w.ndim != 3 or w.shape[1] != 6:
        raise ValueError(f"weights must have shape (B, 6, K), got {w.shape}")
    if g.ndim != 2 or g.shape[1] != w.shape[2]:
        raise ValueError(f"features must have shape (N, {w.shape[2]}) to match the weights, got {g.shape}")
    if not (np.all(np.isfinite(w)) and np.all(np.isfinite(g))):
        raise ValueError("weights or features contain NaN or infinite values")
    dt = _check_dt(dt)
    r = np.broadcast_to(np.atleast_1d(np.asarray(c.control, dtype=float)), (w.shape[2],))
    if not c.projected:
        per_step = 0.5 * np.einsum("bdk,k,bdk->b", w, r, w)
        return np.repeat(per_step[:, None], g.shape[0], axis=1) * dt
    # ½ (M_t θ)ᵀ R (M_t θ) = ½ (g_tᵀ θ)² / (g_tᵀ R⁻¹ g_t): the forcing of step t, priced by R.
    forcing = np.einsum("nk,bdk->bnd", g, w)
    norm = np.maximum(np.einsum("nk,k,nk->n", g, 1.0 / r, g), 1e-300)
    return 0.5 * np.sum(forcing**2, axis=-1) / norm[None, :] * dt


def rollout_cost(
    poses: ArrayLike,
    dt: float,
    fingers: ArrayLike,
    max_table_force: ArrayLike,
    weights: ArrayLike | None = None,
    features: ArrayLike | None = None,
    cost: CostWeights | None = None,
    envelope_excess: ArrayLike | None = None,
) -> CostTerms:
    """The cost of ``B`` roll-outs: reach trajectories ``(B, N, 6)`` at step ``dt``, the grasp outcome
    (``fingers`` and ``max_table_force``, ``(B,)`` each, from the simulator), for the control term the
    DMP weights ``(B, 6, K)`` and basis features ``(N, K)`` (both or neither; no control term without),
    and for ``P_env`` the summed envelope excesses ``(B,)`` (``None``: no envelope term)."""
    c = cost or CostWeights()
    accel = c.accel * acceleration_steps(poses, dt)
    b, n = accel.shape
    phi = finger_cost(fingers)
    table = table_penalty(max_table_force, c)
    if phi.shape != (b,) or table.shape != (b,):
        raise ValueError(
            f"fingers and max_table_force must have shape ({b},), got {phi.shape} and {table.shape}"
        )
    if weights is None or features is None:
        if (weights is None) != (features is None):
            raise ValueError("the control term needs both the DMP weights and the basis features")
        control = np.zeros((b, n))
    else:
        control = control_steps(weights, features, dt, c)
        if control.shape != (b, n):
            raise ValueError(
                f"weights and features give a control term of shape {control.shape}, expected {(b, n)}"
            )
    envelope = None
    if envelope_excess is not None:
        envelope = envelope_penalty(envelope_excess, c)
        if envelope.shape != (b,):
            raise ValueError(f"envelope_excess must have shape ({b},), got {envelope.shape}")
    return CostTerms(fingers=phi, table=table, accel_steps=accel, control_steps=control, envelope=envelope)


def _check_poses(poses: ArrayLike) -> Array:
    x = np.asarray(poses, dtype=float)
    if x.ndim != 3 or x.shape[2] != 6 or x.shape[1] < 1:
        raise ValueError(f"poses must have shape (B, N, 6), got {x.shape}")
    if not np.all(np.isfinite(x)):
        raise ValueError("poses contain NaN or infinite values")
    return x


def _check_dt(dt: float) -> float:
    if not (isinstance(dt, int | float | np.floating) and math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive finite number of seconds, got {dt!r}")
    return float(dt)
