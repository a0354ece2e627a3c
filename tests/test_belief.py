"""The belief over an object's pose: prior, perception fusion against the Gaussian closed form, weighted
draws, systematic resampling with roughening, and plain data restored bit for bit (also through the store)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import msgpack
import numpy as np
import pytest

from avatar_station.belief import Belief, BeliefSettings
from avatar_station.store import JobStore

POSE = np.array([0.10, -0.05, 0.035, 0.0, 0.0, 0.3])


def _belief(m: int = 256, seed: int = 0, pos: float = 0.04, yaw: float = 0.1) -> Belief:
    return Belief.from_perception(POSE, pos, yaw, np.random.default_rng(seed), BeliefSettings(particles=m))


def test_the_prior_is_the_perception_with_the_stated_spread() -> None:
    b = _belief(m=20_000)
    assert b.size == 20_000 and b.ess == pytest.approx(20_000)
    assert b.mean == pytest.approx([0.10, -0.05, 0.3], abs=2e-3)
    assert b.std == pytest.approx([0.04, 0.04, 0.1], rel=0.03)
    assert b.position_spread == pytest.approx(0.04 * math.sqrt(2), rel=0.03)
    pose = b.mean_pose()
    assert pose[[2, 3, 4]] == pytest.approx([0.035, 0.0, 0.0])  # height, roll, pitch from the perception
    assert np.all(b.particle_poses()[:, 2] == 0.035)


def test_a_yaw_the_driver_is_sure_of_stays_fixed() -> None:
    b = _belief(yaw=0.0)
    assert np.all(b.particles[:, 2] == 0.3) and b.std[2] < 1e-12
    r = b.reweighted(np.random.default_rng(1).normal(0, 3, b.size)).resampled(np.random.default_rng(2))
    assert np.all(r.particles[:, 2] == 0.3)  # roughening leaves it alone
    yawed = POSE.copy()
    yawed[5] = 1.0  # a perception's yaw is then not evidence
    same = b.perception_log_likelihood(POSE, 0.04, 0.0)
    assert np.array_equal(b.perception_log_likelihood(yawed, 0.04, 0.0), same)


def test_fusing_a_perception_matches_the_gaussian_product() -> None:
    """Prior N(y₀, σ²) times N(y₁, σ²): mean halfway, standard deviation σ/√2, per axis."""
    b = _belief(m=20_000, seed=3, yaw=0.0)
    y = POSE.copy()
    y[:2] += [0.04, -0.02]
    post = b.fused(y, 0.04, 0.0)
    assert post.mean[:2] == pytest.approx([0.12, -0.06], abs=2e-3)
    assert post.std[:2] == pytest.approx([0.04 / math.sqrt(2)] * 2, rel=0.05)
    # Importance weights of N(0, σ²) draws under N(d, σ²): ESS/M = (E w)² / E w² = (√3/2) exp(−d²/6σ²)
    expected = math.prod(math.sqrt(3) / 2 * math.exp(-(d**2) / (6 * 0.04**2)) for d in (0.04, -0.02))
    assert post.ess / b.size == pytest.approx(expected, abs=0.03)
    resampled = post.resampled(np.random.default_rng(4))
    assert resampled.mean[:2] == pytest.approx(post.mean[:2], abs=2e-3)
    assert resampled.std[:2] == pytest.approx(post.std[:2], rel=0.05)


def test_yaw_is_circular() -> None:
    pose = POSE.copy()
    pose[5] = math.pi - 0.01
    b = Belief.from_perception(pose, 0.01, 0.05, np.random.default_rng(5), BeliefSettings(particles=4000))
    assert np.all(np.abs(b.particles[:, 2]) <= math.pi)
    assert abs(math.remainder(b.mean[2] - (math.pi - 0.01), 2 * math.pi)) < 5e-3
    assert b.std[2] == pytest.approx(0.05, rel=0.05)  # not ~π from hypotheses on both sides of ±π


def test_draws_are_by_weight_and_deterministic_in_their_seeds() -> None:
    b = _belief(m=4, yaw=0.0)
    w = b.reweighted(np.log([0.7, 0.2, 0.1, 1e-300]))
    seeds = np.arange(4000, dtype=np.int64)
    poses = w.poses(seeds)
    assert poses.shape == (4000, 6)
    assert np.array_equal(poses, w.poses(seeds)) and np.array_equal(poses[7], w.poses(seeds[7:8])[0])
    counts = [int(np.sum(np.all(poses == p, axis=1))) for p in w.particle_poses()]
    assert counts[3] == 0 and sum(counts) == 4000
    assert np.array(counts[:3]) / 4000 == pytest.approx([0.7, 0.2, 0.1], abs=0.03)
    with pytest.raises(ValueError, match="1-D integer"):
        w.poses(np.array([0.5]))


def test_systematic_resampling_keeps_each_hypothesis_in_proportion() -> None:
    b = _belief(m=200, seed=6)
    w = b.reweighted(np.random.default_rng(7).normal(0.0, 2.0, 200))
    settings = BeliefSettings(particles=200, roughening=0.0, jitter_floor=0.0)
    r = w.resampled(np.random.default_rng(8), settings)
    assert r.ess == pytest.approx(200) and np.all(r.weights == 1 / 200)
    for i, p in enumerate(w.particles):
        n = int(np.sum(np.all(r.particles == p, axis=1)))
        assert math.floor(200 * w.weights[i]) <= n <= math.ceil(200 * w.weights[i])  # systematic's bound


def test_roughening_spreads_a_collapsed_belief_by_the_floor() -> None:
    b = _belief(m=128, seed=9)
    one = np.full(128, -1e6)
    one[17] = 0.0
    collapsed = b.reweighted(one)
    assert collapsed.ess == pytest.approx(1.0)
    r, did = collapsed.maybe_resampled(np.random.default_rng(10))
    assert did and np.all(np.isfinite(r.particles))
    assert r.mean == pytest.approx(b.particles[17], abs=2e-3)
    assert r.std == pytest.approx(0.1 * np.array([0.04, 0.04, 0.1]), rel=0.2)  # the jitter floor, 10 % of σ
    same, did = b.maybe_resampled(np.random.default_rng(10))  # ESS = M: nothing to do
    assert not did and same is b


def test_plain_data_restores_bit_for_bit_through_json_msgpack_and_the_job_store(tmp_path: Path) -> None:
    b = _belief(seed=11).fused(POSE + np.array([0.03, 0, 0, 0, 0, 0.05]), 0.04, 0.1)
    b = b.resampled(np.random.default_rng(12)).fused(POSE, 0.04, 0.1)
    plain = b.to_plain()
    for restored in (
        Belief.from_plain(json.loads(json.dumps(plain, allow_nan=False))),
        Belief.from_plain(msgpack.unpackb(msgpack.packb(plain))),
    ):
        for name in ("particles", "weights", "base", "sigma"):
            assert np.array_equal(getattr(restored, name), getattr(b, name)), name
    store = JobStore(tmp_path / "jobs.sqlite")
    try:
        store.add_job("j1", b"request", {"object_kind": "box"})
        store.save_checkpoint("j1", {"attempt": 1, "belief": plain})
        again = Belief.from_plain(store.load_checkpoint("j1")["belief"])  # type: ignore[index]
    finally:
        store.close()
    assert np.array_equal(again.particles, b.particles) and np.array_equal(again.weights, b.weights)
    draws = np.arange(50, dtype=np.int64)
    assert np.array_equal(again.poses(draws), b.poses(draws))


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"format": "other"}, "not a belief"),
        ({"particles": [[0.0, 0.0, float("nan")]] * 4}, "NaN"),
        ({"weights": [0.5, 0.5]}, "weights must have shape"),
        ({"weights": [0.5, 0.5, 0.5, 0.5]}, "sum to 1"),
        ({"weights": [1.5, -0.5, 0.0, 0.0]}, "non-negative"),
        ({"base": [0.0, 0.0]}, "6-D pose"),
        ({"sigma": [0.1, 0.1, -0.1]}, "non-negative"),
        ({"particles": [[0.0, 0.0]] * 4}, r"shape \(M >= 2, 3\)"),
        ({"particles": "many"}, "shape|malformed"),
    ],
)
def test_bad_plain_data_is_refused_with_the_reason(change: dict[str, object], match: str) -> None:
    plain = _belief(m=4).to_plain()
    plain.update(change)
    with pytest.raises(ValueError, match=match):
        Belief.from_plain(plain)


def test_bad_updates_are_refused() -> None:
    b = _belief(m=8)
    with pytest.raises(ValueError, match="shape"):
        b.reweighted(np.zeros(7))
    with pytest.raises(ValueError, match="NaN"):
        b.reweighted(np.full(8, np.nan))
    with pytest.raises(ValueError, match="rules out every hypothesis"):
        b.reweighted(np.full(8, -np.inf))
    with pytest.raises(ValueError, match="position_std"):
        b.fused(POSE, -0.01, 0.0)
    with pytest.raises(ValueError, match="6-D pose"):
        b.fused(POSE[:3], 0.01, 0.0)
    with pytest.raises(ValueError, match="shape"):
        b.moved(np.zeros((8, 2)))
    with pytest.raises(ValueError, match="particles"):
        BeliefSettings(particles=1)
    with pytest.raises(ValueError, match="NaN"):
        Belief.from_perception(POSE * np.nan, 0.01, 0.0, np.random.default_rng(0))
