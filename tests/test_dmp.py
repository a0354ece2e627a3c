"""DMP fit, roll-out, goal change, formulations, batching, retargeting and bad input."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from common import dmp, frames


def minimum_jerk(t: np.ndarray, duration: float) -> np.ndarray:
    s = np.clip(t / duration, 0.0, 1.0)
    return 10 * s**3 - 15 * s**4 + 6 * s**5


def grasp_like_demo(n: int = 201, duration: float = 2.0) -> tuple[np.ndarray, np.ndarray]:
    """A reach with a lift-over bump in z and a turn in yaw, like an operator's approach."""
    t = np.linspace(0.0, duration, n)
    y0 = np.array([0.30, -0.20, 0.40, 0.05, -0.04, 0.30])
    g = np.array([0.55, 0.10, 0.12, 0.00, 0.06, 1.20])
    p = y0 + np.outer(minimum_jerk(t, duration), g - y0)
    p[:, 2] += 0.08 * np.sin(np.pi * t / duration) ** 2
    p[:, 3] += 0.05 * np.sin(2 * np.pi * t / duration)
    return t, p


def test_reconstruction_within_1mm_and_3mrad() -> None:
    t, p = grasp_like_demo()
    d = dmp.fit(t, p, n_basis=50)
    times, y = d.rollout()
    assert times.shape == t.shape
    pos_rmse = float(np.sqrt(np.mean((y[:, :3] - p[:, :3]) ** 2)))
    rot_rmse = float(np.sqrt(np.mean((y[:, 3:] - p[:, 3:]) ** 2)))
    assert pos_rmse <= 1e-3
    assert rot_rmse <= 3e-3


def test_reconstruction_of_a_noisy_irregular_demo() -> None:
    """A device stream: jittered sample times at ~1 kHz and tremor; the fit resamples and still tracks."""
    rng = np.random.default_rng(3)
    t = np.cumsum(rng.uniform(0.0008, 0.0012, 2000))
    t -= t[0]
    _, p_ref = grasp_like_demo(n=2000, duration=float(t[-1]))
    p = p_ref + rng.normal(0.0, 2e-4, p_ref.shape)
    d = dmp.fit(t, p)
    times, y = d.rollout()
    ref = np.stack([np.interp(times, t, p_ref[:, k]) for k in range(6)], axis=1)
    assert float(np.sqrt(np.mean((y[:, :3] - ref[:, :3]) ** 2))) <= 1e-3


def test_new_goal_reached_within_1mm() -> None:
    t, p = grasp_like_demo()
    d = dmp.fit(t, p)
    goal = d.goal + np.array([0.40, -0.30, 0.05, 0.1, -0.1, 1.0])
    for formulation in ("shape", "scaled"):
        _, y = d.with_formulation(formulation).rollout(goal=goal)
        assert np.all(np.abs(y[-1, :3] - goal[:3]) <= 1e-3), formulation
        assert np.all(np.abs(y[-1, 3:] - goal[3:]) <= 1e-3), formulation


def test_new_start_and_duration() -> None:
    t, p = grasp_like_demo()
    d = dmp.fit(t, p)
    start = d.start + np.array([0.05, 0.05, -0.02, 0, 0, 0.2])
    times, y = d.rollout(start=start, duration=4.0)
    assert times[-1] == pytest.approx(4.0)
    np.testing.assert_allclose(y[0], start, atol=1e-12)
    assert np.abs(y[-1] - d.goal).max() <= 1e-3
    # Temporal scaling: twice the duration traces the same path at half the speed.
    _, y_same = d.rollout(duration=4.0)
    _, y_ref = d.rollout()
    np.testing.assert_allclose(y_same[::2], y_ref, atol=2e-4)


def bump_demo() -> tuple[np.ndarray, np.ndarray]:
    """One dimension moving 0 → 0.2 with a large overshoot bump on the way (the anchors' case)."""
    t = np.linspace(0.0, 2.0, 201)
    p = np.zeros((t.size, 6))
    p[:, 0] = 0.2 * minimum_jerk(t, 2.0) + 0.4 * np.sin(np.pi * t / 2.0) ** 2
    return t, p


def _stepped(d: dmp.Dmp) -> dmp.Dmp:
    return dataclasses.replace(d, params=dataclasses.replace(d.params, goal_alpha=0.0))


def test_scaled_formulation_mirrors_when_goal_flips_sign_and_shape_does_not() -> None:
    t, p = bump_demo()
    goal = np.zeros(6)
    goal[0] = -0.2  # g − y0 flips sign
    # The closed forms below hold for a goal that steps (goal filter off); the filter is tested apart.
    shape_dmp = _stepped(dmp.fit(t, p, formulation="shape", cutoff_hz=None))
    scaled_dmp = _stepped(dmp.fit(t, p, formulation="scaled", cutoff_hz=None))
    times, demo = shape_dmp.rollout()
    _, shape = shape_dmp.rollout(goal=goal)
    _, scaled = scaled_dmp.rollout(goal=goal)
    # The scaled DMP multiplies the forcing by (g − y0)/(g − y0)_demo = −1: the whole movement is
    # mirrored, the upward bump (≈ +0.5) becomes a downward one.
    assert demo[:, 0].max() > 0.45
    np.testing.assert_allclose(scaled[:, 0], -demo[:, 0], atol=1e-9)
    # The shape-preserving DMP keeps the forcing: it differs from the demo only by the spring's
    # response to the goal change, a monotone critically damped step of −0.4, so the bump stays upward.
    w = shape_dmp.params.alpha / (2.0 * shape_dmp.duration)
    step = -0.4 * (1.0 - (1.0 + w * times) * np.exp(-w * times))
    np.testing.assert_allclose(shape[:, 0] - demo[:, 0], step, atol=1e-9)
    mid = times.size // 2
    assert shape[mid, 0] - shape[0, 0] > 0.0 > scaled[mid, 0] - scaled[0, 0]
    # Both still end at the new goal.
    assert abs(shape[-1, 0] + 0.2) < 1e-3
    assert abs(scaled[-1, 0] + 0.2) < 1e-3


def test_scaled_formulation_scales_amplitude_and_equals_shape_at_demo_goal() -> None:
    t, p = bump_demo()
    shape = dmp.fit(t, p, cutoff_hz=None)
    scaled = _stepped(dmp.fit(t, p, formulation="scaled", cutoff_hz=None))
    np.testing.assert_allclose(shape.rollout()[1], scaled.rollout()[1], atol=1e-12)
    goal = np.zeros(6)
    goal[0] = 0.4  # twice the demonstrated amplitude
    _, y = scaled.rollout(goal=goal)
    _, y_demo = scaled.rollout()
    np.testing.assert_allclose(y[:, 0], 2.0 * y_demo[:, 0], atol=1e-9)


def test_rollout_batch_equals_sequential_rollouts() -> None:
    t, p = grasp_like_demo()
    d = dmp.fit(t, p)
    rng = np.random.default_rng(0)
    w = d.weights[None] + rng.normal(0.0, 50.0, (7, 6, d.n_basis))
    goals = d.goal[None] + rng.normal(0.0, 0.03, (7, 6))
    start = d.start + 0.01
    for formulation in ("shape", "scaled"):
        dd = d.with_formulation(formulation)
        batch = dd.rollout_batch(w, goals=goals, start=start)
        assert batch.shape == (7, t.size, 6)
        for i in range(7):
            _, one = dd.rollout(start=start, goal=goals[i], weights=w[i])
            np.testing.assert_allclose(batch[i], one, atol=1e-9, rtol=0)


def test_empty_batch() -> None:
    t, p = grasp_like_demo()
    d = dmp.fit(t, p)
    assert d.rollout_batch(np.zeros((0, 6, d.n_basis))).shape == (0, t.size, 6)


def test_amplitude_scale() -> None:
    t, p = bump_demo()
    goals = np.array([[0.4, 0, 0, 0, 0, 0], [-0.2, 0, 0, 0, 0, 0]])
    scaled = dmp.fit(t, p, formulation="scaled", cutoff_hz=None)
    np.testing.assert_allclose(scaled.amplitude_scale(np.zeros(6), goals)[:, 0], [2.0, -1.0])
    np.testing.assert_array_equal(scaled.amplitude_scale(np.zeros(6), goals)[:, 1:], 1.0)
    np.testing.assert_array_equal(dmp.fit(t, p).amplitude_scale(np.zeros(6), goals), 1.0)


def test_weight_response_is_the_linear_map_of_the_weights() -> None:
    t, p = grasp_like_demo()
    d = dmp.fit(t, p)
    delta = np.random.default_rng(1).normal(0.0, 20.0, d.weights.shape)
    _, y0 = d.rollout()
    _, y1 = d.rollout(weights=d.weights + delta)
    g = d.weight_response()
    np.testing.assert_allclose(y1 - y0, (g @ delta.T), atol=1e-10)


def test_angle_unwrapping_across_pi() -> None:
    t = np.linspace(0.0, 2.0, 201)
    p = np.zeros((t.size, 6))
    yaw = 2.8 + 0.8 * minimum_jerk(t, 2.0)  # crosses π
    p[:, 5] = (yaw + np.pi) % (2 * np.pi) - np.pi  # as a sensor would report it
    d = dmp.fit(t, p)
    _, y = d.rollout()
    assert np.abs(y[:, 5] - yaw).max() < 3e-3
    assert d.goal[5] == pytest.approx(3.6, abs=1e-9)


def test_arrays_round_trip() -> None:
    t, p = grasp_like_demo()
    d = dmp.fit(t, p, n_basis=30, formulation="scaled")
    d2 = dmp.Dmp.from_arrays(d.to_arrays())
    np.testing.assert_array_equal(d2.weights, d.weights)
    assert d2.params == d.params
    np.testing.assert_array_equal(d2.rollout()[1], d.rollout()[1])


def test_retarget_moves_and_turns_the_goal_with_the_object() -> None:
    t, p = grasp_like_demo()
    d = dmp.fit(t, p)
    obj_then = np.array([0.55, 0.10, 0.05, 0.0, 0.0, 0.3])
    obj_now = np.array([0.35, 0.30, 0.05, 0.0, 0.0, 0.3 + math.pi / 2])
    start, goal = d.retarget(obj_then, obj_now)
    np.testing.assert_array_equal(start, d.start)
    # The goal keeps its pose relative to the object.
    rel_then = np.linalg.inv(frames.pose_to_matrix(obj_then)) @ frames.pose_to_matrix(d.goal)
    rel_now = np.linalg.inv(frames.pose_to_matrix(obj_now)) @ frames.pose_to_matrix(goal)
    np.testing.assert_allclose(rel_now, rel_then, atol=1e-12)
    # Yaw turned by the object's turn, continuous with the demo (no 2π jump).
    assert goal[5] == pytest.approx(d.goal[5] + math.pi / 2, abs=1e-9)
    _, y = d.rollout(start=start, goal=goal)
    assert np.abs(y[-1] - goal).max() < 1e-3


def test_retarget_with_no_motion_is_identity() -> None:
    t, p = grasp_like_demo()
    d = dmp.fit(t, p)
    obj = np.array([0.5, 0.1, 0.05, 0.0, 0.0, -2.9])
    _, goal = d.retarget(obj, obj)
    np.testing.assert_allclose(goal, d.goal, atol=1e-12)


@pytest.mark.parametrize(
    ("times", "poses", "match"),
    [
        (np.linspace(0, 1, 50), np.full((50, 6), np.nan), "NaN or infinite"),
        (np.linspace(0, 1, 50), np.full((50, 6), np.inf), "NaN or infinite"),
        (np.linspace(0, 1, 5), np.zeros((5, 6)), "at least 10 samples"),
        (np.r_[np.linspace(0, 1, 30), 0.5], np.zeros((31, 6)), "strictly increasing"),
        (np.linspace(0, 1, 50), np.zeros((50, 3)), r"shape \(N, 6\)"),
        (np.linspace(0, 1, 50)[:, None], np.zeros((50, 6)), "1-D"),
        (np.linspace(0, 1, 50), np.zeros((40, 6)), "50 samples but poses has 40"),
    ],
)
def test_fit_rejects_bad_input(times: np.ndarray, poses: np.ndarray, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        dmp.fit(times, poses)


def test_fit_rejects_bad_settings() -> None:
    t, p = grasp_like_demo()
    with pytest.raises(ValueError, match="n_basis"):
        dmp.fit(t, p, n_basis=0)
    with pytest.raises(ValueError, match="formulation"):
        dmp.fit(t, p, formulation="mirror")  # type: ignore[arg-type]


def test_rollout_rejects_bad_input() -> None:
    t, p = grasp_like_demo()
    d = dmp.fit(t, p)
    with pytest.raises(ValueError, match="goal"):
        d.rollout(goal=np.zeros(5))
    with pytest.raises(ValueError, match="NaN"):
        d.rollout(goal=np.full(6, np.nan))
    with pytest.raises(ValueError, match="weights"):
        d.rollout(weights=np.zeros((6, 3)))
    with pytest.raises(ValueError, match=r"\(B, 6, 50\)"):
        d.rollout_batch(np.zeros((6, 50)))
    with pytest.raises(ValueError, match="goals"):
        d.rollout_batch(np.zeros((2, 6, 50)), goals=np.zeros((3, 6)))
    with pytest.raises(ValueError, match="duration"):
        d.rollout(duration=-1.0)
    with pytest.raises(ValueError, match="NaN"):
        d.rollout_batch(np.full((1, 6, 50), np.inf))


def test_from_arrays_rejects_bad_fields() -> None:
    t, p = grasp_like_demo()
    arrays = dmp.fit(t, p).to_arrays()
    with pytest.raises(ValueError, match="lack"):
        dmp.Dmp.from_arrays({k: v for k, v in arrays.items() if k != "goal"})
    with pytest.raises(ValueError, match="NaN"):
        dmp.Dmp.from_arrays({**arrays, "weights": np.full((6, 50), np.nan)})
    with pytest.raises(ValueError, match="alpha"):
        dmp.Dmp.from_arrays({**arrays, "alpha": -1.0})
    with pytest.raises(ValueError, match="duration"):
        dmp.Dmp.from_arrays({**arrays, "duration": 0.0})


def test_a_long_dense_demo_is_smoothed_on_a_bounded_grid() -> None:
    """A 10-minute demo at 10 kHz (6 M samples) fits without building a 6 M-sample smoothing grid."""
    from common.dmp import MAX_SMOOTH_SAMPLES, _smooth

    t = np.linspace(0.0, 600.0, 6_000_001)
    y = np.zeros((t.size, 1))
    grid, smooth = _smooth(t, y, 8.0)
    assert grid.size <= MAX_SMOOTH_SAMPLES + 1 and smooth.shape == (grid.size, 1)


def _integrated(d: dmp.Dmp, goal: np.ndarray, substeps: int = 20) -> np.ndarray:
    """The transformation system integrated by RK4 on a grid ``substeps`` times finer from ``d.start``,
    with the goal moving as the module docstring says and the forcing of the fitted weights: the
    reference the closed form and the filter must match."""
    p, tau = d.params, d.duration
    c, h = dmp.basis_centres(d.n_basis, p.alpha_s)
    n = round(tau / d.dt)
    dt = tau / (n * substeps)
    shift = (goal - d.start) - d.demo_amplitude  # the shape formulation: k = 1

    def acc(t: float, y: np.ndarray, v: np.ndarray) -> np.ndarray:
        s_t = dmp.phase(np.array([t]), tau, p.alpha_s)
        f = (dmp.features(s_t, c, h) @ d.weights.T)[0]
        g_t = goal - shift * math.exp(-p.alpha_g * t / tau) if p.alpha_g > 0 else goal
        return (p.alpha * (p.beta * (g_t - y) - tau * v) + f) / tau**2

    y, v, out = d.start.copy(), np.zeros(6), [d.start.copy()]
    for i in range(n * substeps):
        t = i * dt
        k1y, k1v = v, acc(t, y, v)
        k2y, k2v = v + 0.5 * dt * k1v, acc(t + 0.5 * dt, y + 0.5 * dt * k1y, v + 0.5 * dt * k1v)
        k3y, k3v = v + 0.5 * dt * k2v, acc(t + 0.5 * dt, y + 0.5 * dt * k2y, v + 0.5 * dt * k2v)
        k4y, k4v = v + dt * k3v, acc(t + dt, y + dt * k3y, v + dt * k3v)
        y = y + dt / 6.0 * (k1y + 2 * k2y + 2 * k3y + k4y)
        v = v + dt / 6.0 * (k1v + 2 * k2v + 2 * k3v + k4v)
        if (i + 1) % substeps == 0:
            out.append(y.copy())
    return np.array(out)


@pytest.mark.parametrize("goal_alpha", [None, 0.0])
def test_rollout_matches_an_integration_of_the_system_with_and_without_the_goal_filter(
    goal_alpha: float | None,
) -> None:
    t, p = grasp_like_demo()
    d = dmp.fit(t, p, n_basis=20)
    d = dataclasses.replace(d, params=dataclasses.replace(d.params, goal_alpha=goal_alpha))
    goal = d.goal + np.array([0.30, -0.20, 0.05, 0.1, -0.1, 0.5])
    _, y = d.rollout(goal=goal)
    np.testing.assert_allclose(y, _integrated(d, goal), atol=2e-4)


def test_the_goal_filter_removes_the_start_jump_and_keeps_the_demo() -> None:
    """A goal moved 40 cm: stepped, the start accelerates by α β Δg / τ² at once; filtered, the start is
    as gentle as the demo's and the end still within 0.1 mm. At the demonstrated goal nothing changes."""
    t, p = grasp_like_demo()
    d = dmp.fit(t, p)
    goal = d.goal + np.array([0.40, 0.0, 0.0, 0.0, 0.0, 0.0])

    def start_acceleration(y: np.ndarray) -> float:
        return float(np.linalg.norm(y[2, :3] - 2 * y[1, :3] + y[0, :3]) / d.dt**2)

    _, filtered = d.rollout(goal=goal)
    _, stepped = _stepped(d).rollout(goal=goal)
    _, demo = d.rollout()
    expected_jump = d.params.alpha * d.params.beta * 0.40 / d.duration**2
    assert start_acceleration(stepped) > 0.5 * expected_jump
    assert start_acceleration(filtered) < 0.1 * expected_jump
    assert np.all(np.abs(filtered[-1] - goal) < 1e-4)
    np.testing.assert_array_equal(demo, _stepped(d).rollout()[1])


def test_a_decoded_dmp_is_filtered_like_a_roll_out_to_its_goal() -> None:
    """The avatar decodes by replacing start and goal (``dataclasses.replace``): the filter follows the
    start-to-goal offset, not the stored goal, so the decoded DMP's own roll-out is the filtered one, and a
    new start with the demonstrated offset needs no filter at all."""
    t, p = grasp_like_demo()
    d = dmp.fit(t, p)
    goal = d.goal + np.array([0.40, -0.20, 0.0, 0.0, 0.0, 0.3])
    decoded = dataclasses.replace(d, goal=goal)
    np.testing.assert_allclose(decoded.rollout()[1], d.rollout(goal=goal)[1], atol=1e-12)
    assert not np.allclose(decoded.rollout()[1], _stepped(decoded).rollout()[1], atol=1e-3)
    moved = dataclasses.replace(d, start=d.start + 0.1, goal=d.goal + 0.1)
    np.testing.assert_allclose(moved.rollout()[1], _stepped(moved).rollout()[1], atol=1e-12)


def test_the_scaled_formulation_has_no_step_to_filter() -> None:
    t, p = bump_demo()
    scaled = dmp.fit(t, p, formulation="scaled", cutoff_hz=None)
    goal = np.zeros(6)
    goal[0] = 0.4
    np.testing.assert_allclose(
        scaled.rollout(goal=goal)[1], _stepped(scaled).rollout(goal=goal)[1], atol=1e-12
    )
