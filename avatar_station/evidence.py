"""Evidence from a failed attempt: the robot's sensor record, explained on the farm, updates the belief.

A robot reports what it measured while executing a trajectory (:class:`SensorRecord`): when each finger
first touched the object (or that it never did), where the hand was at the first touch, the object's
measured lift, and each finger's contact over time. The avatar explains it
(docs/algorithms.md#evidence-from-a-failed-attempt, ``docs/algorithms.md#evidence-from-a-failed-attempt``):
the executed trajectory is simulated against every hypothesis of the :class:`~avatar_station.belief.Belief`
in **one** farm batch (:func:`predict_attempt`), and each hypothesis is weighted by how well its predicted
record matches the measured one (:func:`log_likelihood`)::

    log p(z | x_i) = Σ_f ℓ_f  +  ℓ_hand  +  ℓ_lift
    ℓ_f    = −½ ((c_f − ĉ_{i,f}) / σ_t)²   both touched          (c: onset, seconds from the start)
           = log ε                          one touched, the other not
           = 0                              neither touched
    ℓ_hand = −½ (‖h − ĥ_i‖ / σ_h)²          both touched at all (h: hand position at the first touch)
    ℓ_lift = −½ ((l − l̂_i) / σ_l)²                              (l: the object's measured lift)

The Gaussians are unnormalised (1 at a perfect match), so ``ε`` is the weight of a touched/untouched
disagreement relative to a perfect onset match. The lift and hand terms are optional (off by default:
measured, they did not improve on the onsets, :class:`EvidenceModel`).

**An attempt that pushed the object** (a failed grasp usually does: on the floating-hand box the fingers
landed on it and slid it 0.4–8 cm, tipped it over in 19 of 36 attempts and threw it 55 cm in 4 of them;
:func:`update_after_attempt`). Chosen: the contact evidence is weighed on the pose *before* the attempt
(where the contacts happened); then every hypothesis is moved to where the simulation of that hypothesis
left the object (the farm's physics as the motion model of a particle filter; optionally widened by a
fraction of its push); only then is the new perception, taken *after* the attempt, fused in. A perception
error that persists between looks (a calibration offset, stated by the driver as a correlation ρ) is not
counted twice: under hypothesis ``i`` the last look erred by ``e_i``, so the new one is expected ``ρ e_i``
off. A new perception that no hypothesis explains (beyond a gate of 4 standard deviations: the object went
where no simulation of the attempt put it) resets the belief to that look, less the error the contacts
said the last look made. Finally the belief is resampled if its effective sample size fell below half.
Everything but :func:`predict_attempt` is pure (arrays in, arrays out; randomness through a passed-in
generator).

What the belief cannot say: the pose is (x, y, yaw) of an upright object; a tipped object's roll and pitch
are not represented (``AttemptUpdate.tipped`` reports the weight of hypotheses that predict it).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from avatar_station.belief import Belief, BeliefSettings
from avatar_station.farm.base import Evaluator
from common import frames
from common.scene import FINGERS, TIMESTEP
from common.sim import GraspResult, GraspTiming, onset_times

Array = NDArray[np.float64]
BoolArray = NDArray[np.bool_]
RECORD_FORMAT = "mmt.sensor-record/1"
TIPPED = 0.5  # rad: an object whose roll or pitch ends beyond this has tipped over (not a pose in the belief)


# ---------------------------------------------------------------------------------------------- the record
@dataclass(frozen=True, eq=False)
class SensorRecord:
    """What the robot measured during one execution, in seconds from the start of the execution.

    ``onsets`` ``(5,)``: per finger (``common.scene.FINGERS`` order) when it first touched the object,
    ``inf`` if it never did. ``hand_at_contact`` ``(3,)``: the tool point's position at the first touch of
    any finger (``None`` when none touched). ``lift``: the object's measured rise (m). ``contacts``
    ``(T, 5)`` booleans: each finger's contact sampled every ``step`` seconds (sample ``k`` covers the time
    up to ``(k + 1) · step``), or ``None`` if the robot does not report the series. ``success``: the
    grasp as the robot could tell (lifted and held).
    """

    onsets: Array
    hand_at_contact: Array | None
    lift: float
    success: bool = False
    contacts: BoolArray | None = None
    step: float = TIMESTEP

    def __post_init__(self) -> None:
        onsets = np.array(self.onsets, dtype=float)
        if onsets.shape != (len(FINGERS),):
            raise ValueError(
                f"record onsets must have one entry per finger {FINGERS}, got shape {onsets.shape}"
            )
        if np.any(np.isnan(onsets)) or np.any(onsets < 0) or np.any(onsets == -np.inf):
            raise ValueError(
                "record onsets must be non-negative seconds (inf: never touched), got NaN or < 0"
            )
        touched = np.isfinite(onsets)
        hand = None if self.hand_at_contact is None else np.array(self.hand_at_contact, dtype=float)
        if hand is not None and (hand.shape != (3,) or not np.all(np.isfinite(hand))):
            raise ValueError(f"record hand_at_contact must be a finite 3-D position, got {hand!r}")
        if (hand is None) == bool(touched.any()):
            raise ValueError("record hand_at_contact is given exactly when some finger touched the object")
        if not (isinstance(self.lift, int | float | np.floating) and math.isfinite(self.lift)):
            raise ValueError(f"record lift must be a finite number of metres, got {self.lift!r}")
        if not isinstance(self.success, bool | np.bool_):
            raise ValueError(f"record success must be a boolean, got {self.success!r}")
        if not (
            isinstance(self.step, int | float | np.floating) and math.isfinite(self.step) and self.step > 0
        ):
            raise ValueError(f"record step must be a positive number of seconds, got {self.step!r}")
        contacts = None
        if self.contacts is not None:
            contacts = np.asarray(self.contacts)
            if contacts.ndim != 2 or contacts.shape[1] != len(FINGERS) or contacts.dtype != np.bool_:
                raise ValueError(
                    f"record contacts must be (T, {len(FINGERS)}) booleans, "
                    f"got {contacts.dtype} {contacts.shape}"
                )
            seen = onset_times(_first(contacts), float(self.step))
            both = np.isfinite(seen) & touched
            agree = (np.isinf(seen) == ~touched) & (
                ~both | (np.abs(seen - np.where(both, onsets, 0.0)) <= self.step)
            )
            if not np.all(agree):
                bad = [FINGERS[f] for f in np.flatnonzero(~agree)]
                raise ValueError(f"record onsets disagree with its contact series for {bad}")
            contacts = contacts.copy()
            contacts.flags.writeable = False
        onsets.flags.writeable = False
        if hand is not None:
            hand.flags.writeable = False
        object.__setattr__(self, "onsets", onsets)
        object.__setattr__(self, "hand_at_contact", hand)
        object.__setattr__(self, "lift", float(self.lift))
        object.__setattr__(self, "success", bool(self.success))
        object.__setattr__(self, "step", float(self.step))
        object.__setattr__(self, "contacts", contacts)

    @property
    def touched(self) -> BoolArray:
        """Which fingers touched the object at all ``(5,)``."""
        return np.isfinite(self.onsets)

    @classmethod
    def from_result(
        cls, result: GraspResult, i: int = 0, contacts: ArrayLike | None = None, step: float = TIMESTEP
    ) -> SensorRecord:
        """The record of roll-out ``i`` of a simulated execution (what a simulated robot reports), with its
        per-finger contact series ``(T, 5)`` if given (``common.sim.finger_contacts``)."""
        onsets = onset_times(result.contact_onset[i], step)
        touched = bool(np.isfinite(onsets).any())
        return cls(
            onsets=onsets,
            hand_at_contact=result.contact_hand[i].copy() if touched else None,
            lift=float(result.lift[i]),
            success=bool(result.success[i]),
            contacts=None if contacts is None else np.asarray(contacts, dtype=bool),
            step=step,
        )

    def summary(self) -> dict[str, Any]:
        """Which fingers touched when, where the hand was, the lift: plain data for a job's story."""
        return {
            "onsets": {
                f: (float(c) if math.isfinite(c) else None) for f, c in zip(FINGERS, self.onsets, strict=True)
            },
            "hand_at_contact": None
            if self.hand_at_contact is None
            else [float(v) for v in self.hand_at_contact],
            "lift": self.lift,
            "success": self.success,
        }

    def to_plain(self) -> dict[str, Any]:
        """Plain data (``None`` for "never"; the contact series as one 0/1 string per finger)."""
        return {
            "format": RECORD_FORMAT,
            **self.summary(),
            "step": self.step,
            "contacts": None
            if self.contacts is None
            else ["".join("1" if c else "0" for c in self.contacts[:, f]) for f in range(len(FINGERS))],
        }

    @classmethod
    def from_plain(cls, data: Mapping[str, Any]) -> SensorRecord:
        """The record :meth:`to_plain` made (``ValueError`` naming what is wrong otherwise)."""
        if not isinstance(data, Mapping) or data.get("format") != RECORD_FORMAT:
            raise ValueError(f"not a sensor record (want format {RECORD_FORMAT!r})")
        try:
            onsets_in = data["onsets"]
            if not isinstance(onsets_in, Mapping) or set(onsets_in) != set(FINGERS):
                raise ValueError(f"record onsets must name every finger {FINGERS}")
            onsets = [math.inf if onsets_in[f] is None else float(onsets_in[f]) for f in FINGERS]
            series = data["contacts"]
            contacts = None
            if series is not None:
                if (
                    not isinstance(series, list)
                    or len(series) != len(FINGERS)
                    or len({len(s) for s in series}) != 1
                ):
                    raise ValueError("record contacts must be one equally long 0/1 string per finger")
                if any(set(s) - {"0", "1"} for s in series):
                    raise ValueError("record contacts may hold only '0' and '1'")
                contacts = np.array([[c == "1" for c in s] for s in series], dtype=bool).T
            hand = data["hand_at_contact"]
            return cls(
                onsets=np.array(onsets),
                hand_at_contact=None if hand is None else np.array(hand, dtype=float),
                lift=float(data["lift"]),
                success=data["success"],
                contacts=contacts,
                step=float(data["step"]),
            )
        except (KeyError, TypeError) as exc:
            raise ValueError(f"malformed sensor record: {exc!r}") from exc


# ---------------------------------------------------------------------------------------------- likelihood
@dataclass(frozen=True)
class EvidenceModel:
    """The likelihood's parameters (module docstring): ``onset_std`` σ_t (s), ``mismatch`` ε,
    ``hand_std`` σ_h (m; ``None`` leaves the hand term out), ``lift_std`` σ_l (m; ``None`` leaves the lift
    term out), ``push_noise``: the standard deviation of a hypothesis's move, as a fraction of its
    predicted push, added to the simulated push, and ``gate``: a new perception farther than this many
    standard deviations from every hypothesis's expectation resets the belief to that perception (the
    object went where no hypothesis predicted: thrown by the attempt, or moved by someone).

    Defaults, measured on the floating-hand box (the probe in ``avatar_station.experiments.belief_probe``,
    36 failed attempts at 3–7 cm perception errors): σ_t = 50 ms did as well as 100 ms and better than 10
    or 20 ms; the lift and hand terms did not reduce the error further (the onsets already rule out
    hypotheses on which the attempt would have grasped), so they are off; any push noise made it worse
    (the stand-in robot and the farm share one simulator, so this trusts the simulated push more than a
    real robot's physics may deserve)."""

    onset_std: float = 0.05
    mismatch: float = 0.01
    hand_std: float | None = None
    lift_std: float | None = None
    push_noise: float = 0.0
    gate: float = 4.0

    def __post_init__(self) -> None:
        for name in ("onset_std", "hand_std", "lift_std"):
            value = getattr(self, name)
            if value is None and name != "onset_std":
                continue
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"EvidenceModel.{name} must be a positive number, got {value!r}")
        if not (isinstance(self.mismatch, int | float) and 0.0 < self.mismatch <= 1.0):
            raise ValueError(f"EvidenceModel.mismatch must be in (0, 1], got {self.mismatch!r}")
        if not (isinstance(self.gate, int | float) and math.isfinite(self.gate) and self.gate > 0):
            raise ValueError(
                f"EvidenceModel.gate must be a positive number of standard deviations, got {self.gate!r}"
            )
        if not (
            isinstance(self.push_noise, int | float)
            and math.isfinite(self.push_noise)
            and self.push_noise >= 0
        ):
            raise ValueError(
                f"EvidenceModel.push_noise must be a non-negative number, got {self.push_noise!r}"
            )


def log_likelihood(
    record: SensorRecord, predicted: GraspResult, model: EvidenceModel | None = None, step: float = TIMESTEP
) -> Array:
    """``log p(z | x_i)`` ``(M,)`` of the measured ``record`` for every hypothesis's predicted roll-out
    (``predicted``, M rows; its onsets are physics steps of ``step`` seconds)."""
    m = model or EvidenceModel()
    c_hat = onset_times(predicted.contact_onset, step)  # (M, 5), inf: never
    c = record.onsets[None, :]
    hit, hit_hat = np.isfinite(c), np.isfinite(c_hat)
    both = hit & hit_hat
    diff = np.where(both, c - np.where(hit_hat, c_hat, 0.0), 0.0)
    ll = np.where(both, -0.5 * (diff / m.onset_std) ** 2, 0.0)
    ll = ll + np.where(hit != hit_hat, math.log(m.mismatch), 0.0)
    out = ll.sum(axis=1)
    if m.hand_std is not None and record.hand_at_contact is not None:
        any_hat = hit_hat.any(axis=1)
        d = np.linalg.norm(predicted.contact_hand - record.hand_at_contact[None, :], axis=1)
        out = out + np.where(any_hat, -0.5 * (d / m.hand_std) ** 2, 0.0)
    if m.lift_std is not None:
        out = out - 0.5 * ((predicted.lift - record.lift) / m.lift_std) ** 2
    return out


def consistent(record: SensorRecord, predicted: GraspResult) -> NDArray[np.bool_]:
    """Hypotheses ``(M,)`` whose predicted roll-out touched with exactly the fingers the record did."""
    return np.all((predicted.contact_onset >= 0) == record.touched[None, :], axis=1)


# ---------------------------------------------------------------------------------------------- the farm
def predict_attempt(
    evaluator: Evaluator,
    target: str,
    reach: ArrayLike,
    dt: float,
    timing: GraspTiming,
    belief: Belief,
) -> GraspResult:
    """The executed ``reach`` ``(N, 6)`` (step ``dt``, then the grasp of ``timing``) simulated against every
    hypothesis of ``belief``, in one farm batch: row ``i`` is hypothesis ``i``."""
    r = np.asarray(reach, dtype=float)
    if r.ndim != 2 or r.shape[1] != 6:
        raise ValueError(f"the executed reach must have shape (N, 6), got {r.shape}")
    trajectories = np.repeat(r[None], belief.size, axis=0)
    result = evaluator.evaluate(target, trajectories, dt, timing, belief.particle_poses())
    if len(result) != belief.size:
        raise RuntimeError(f"the evaluator returned {len(result)} results for {belief.size} hypotheses")
    return result


# ---------------------------------------------------------------------------------------------- the update
@dataclass(frozen=True, eq=False)
class AttemptUpdate:
    """A belief updated by one failed attempt, and what explains it to a reader: the belief's summary
    (:meth:`Belief.summary`) before, after the contact evidence (on the pre-attempt poses) and at the end;
    the effective sample size right after the contact evidence; whether it resampled; the evidence used;
    how many hypotheses predicted exactly the fingers that touched; the weighted mean predicted push (m);
    the weight of hypotheses predicting that the object tipped over."""

    belief: Belief
    before: dict[str, Any]
    after_contacts: dict[str, Any]
    after: dict[str, Any]
    ess_contacts: float
    resampled: bool
    evidence: dict[str, Any]
    consistent: int
    predicted_push: float
    tipped: float
    perception: list[float] | None = None
    reset: bool = False

    def to_plain(self) -> dict[str, Any]:
        """The story of the update as plain data (without the particles: :meth:`Belief.to_plain` has them)."""
        return {
            "before": self.before,
            "after_contacts": self.after_contacts,
            "after": self.after,
            "ess_contacts": self.ess_contacts,
            "resampled": self.resampled,
            "evidence": self.evidence,
            "consistent": self.consistent,
            "predicted_push": self.predicted_push,
            "tipped": self.tipped,
            "perception": self.perception,
            "reset": self.reset,
        }


def pushed_particles(belief: Belief, predicted: GraspResult) -> tuple[Array, Array, Array]:
    """Where each hypothesis's simulation left the object: ``(M, 3)`` (x, y, yaw), the horizontal push
    ``(M,)`` (m), and whether it tipped over ``(M,)`` (roll or pitch beyond ``TIPPED``)."""
    end = np.asarray(predicted.object_end, dtype=float)
    rpy = frames.quat_to_euler(predicted.object_end_quat)
    moved = np.column_stack([end[:, 0], end[:, 1], rpy[:, 2]])
    push = np.linalg.norm(end[:, :2] - belief.particles[:, :2], axis=1)
    tipped = np.any(np.abs(rpy[:, :2]) > TIPPED, axis=1)
    return moved, push, tipped


def update_after_attempt(
    belief: Belief,
    record: SensorRecord,
    predicted: GraspResult,
    rng: np.random.Generator,
    *,
    perception: ArrayLike | None = None,
    position_std: float = 0.0,
    yaw_std: float = 0.0,
    previous: ArrayLike | None = None,
    correlation: float = 0.0,
    model: EvidenceModel | None = None,
    settings: BeliefSettings | None = None,
    step: float = TIMESTEP,
) -> AttemptUpdate:
    """Weigh ``belief`` by the attempt's ``record`` against the farm's ``predicted`` roll-outs (one per
    hypothesis, :func:`predict_attempt`), move every hypothesis by its predicted push, fuse the new
    ``perception`` (a 6-D pose taken after the attempt, with the driver's standard deviations; ``None``:
    contacts only), and resample if needed (module docstring).

    ``correlation`` ρ ∈ [0, 1) is how much of the perception's error persists between looks (a
    calibration offset rather than fresh noise), with ``previous`` the perception the belief was last
    updated with: if hypothesis ``i`` is the truth, that look erred by ``e_i = y_prev − x_i``, so the new
    one is expected ``ρ e_i`` off with standard deviation ``σ √(1 − ρ²)``. ρ = 0 (the default) treats the
    looks as independent."""
    m = model or EvidenceModel()
    if len(predicted) != belief.size:
        raise ValueError(f"predicted has {len(predicted)} roll-outs for {belief.size} hypotheses")
    if not (isinstance(correlation, int | float) and 0.0 <= correlation < 1.0):
        raise ValueError(f"correlation must be in [0, 1), got {correlation!r}")
    if correlation > 0 and previous is None:
        raise ValueError("a correlated perception needs the previous perception (previous=...)")
    offsets = None if correlation == 0 or previous is None else correlation * belief.offsets_to(previous)
    shrink = math.sqrt(1.0 - correlation**2)
    before = belief.summary()
    weighed = belief.reweighted(log_likelihood(record, predicted, m, step))
    moved, push, tipped = pushed_particles(belief, predicted)
    if m.push_noise > 0:
        moved[:, :2] += rng.standard_normal((belief.size, 2)) * (m.push_noise * push)[:, None]
    now = weighed.moved(moved)
    reset = False
    if perception is not None:
        ll = now.perception_log_likelihood(perception, position_std * shrink, yaw_std * shrink, offsets)
        if float(np.max(ll)) < -0.5 * m.gate**2:  # no hypothesis explains where the object is seen now
            reset = True
            now = _seen_anew(weighed, perception, position_std, yaw_std, offsets, shrink, rng)
        else:
            now = now.reweighted(ll)
    final, resampled = now.maybe_resampled(rng, settings)
    return AttemptUpdate(
        belief=final,
        before=before,
        after_contacts=weighed.summary(),
        after=final.summary(),
        ess_contacts=weighed.ess,
        resampled=resampled,
        evidence=record.summary(),
        consistent=int(consistent(record, predicted).sum()),
        predicted_push=float(weighed.weights @ push),
        tipped=float(weighed.weights @ tipped),
        perception=None if perception is None else [float(v) for v in np.asarray(perception, dtype=float)],
        reset=reset,
    )


def _seen_anew(
    weighed: Belief,
    perception: ArrayLike,
    position_std: float,
    yaw_std: float,
    offsets: Array | None,
    shrink: float,
    rng: np.random.Generator,
) -> Belief:
    """The belief reset to a perception no hypothesis explains: the object is where it is seen, less the
    error that look is expected to make. With correlated looks that error is ``ρ e_i`` for a hypothesis
    ``i`` drawn by the contact evidence's weight (what the contacts said the first look's error was), plus
    the uncorrelated rest ``σ √(1 − ρ²)``; with independent looks it is a fresh ``N(0, σ²)``."""
    m = weighed.size
    y = np.asarray(perception, dtype=float)[[0, 1, 5]]
    u = (rng.random() + np.arange(m)) / m
    chosen = np.minimum(np.searchsorted(np.cumsum(weighed.weights), u, side="right"), m - 1)
    expected = np.zeros((m, 3)) if offsets is None else offsets[chosen]
    sigma = np.array([position_std, position_std, yaw_std]) * shrink
    particles = y[None, :] - expected + rng.standard_normal((m, 3)) * sigma[None, :]
    return Belief(particles, np.full(m, 1.0 / m), weighed.base, weighed.sigma).moved(particles)


def _first(flags: BoolArray) -> NDArray[np.int64]:
    """The first true row per column of ``flags`` ``(T, F)``, ``-1`` where none is."""
    first = np.argmax(flags, axis=0)
    return np.where(flags.any(axis=0), first, -1).astype(np.int64)
