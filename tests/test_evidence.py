"""Evidence from a failed attempt: the sensor record, its likelihood term by term, the farm's one-batch
prediction against every hypothesis, and the update (contacts on the pose before, push, perception after)."""

from __future__ import annotations

import json
import math
from collections.abc import Iterator

import numpy as np
import pytest

from avatar_station.belief import Belief, BeliefSettings
from avatar_station.evidence import (
    EvidenceModel,
    SensorRecord,
    consistent,
    log_likelihood,
    predict_attempt,
    pushed_particles,
    update_after_attempt,
)
from avatar_station.farm import FarmConfig, InProcessEvaluator, ProcessFarm
from avatar_station.grasp_task import GraspSetup, decode
from common import dmp, frames
from common.scene import DEFAULT_HAND_POSE, OBJECTS, TIMESTEP, Scene, build_scene
from common.scripted_operator import scripted_demo, split_demo
from common.sim import GraspResult, GraspSimulator, GraspTiming, evaluate, finger_contacts

BOX = OBJECTS["box"].default_pose


@pytest.fixture(scope="module")
def scene() -> Scene:
    return build_scene("box", objects=["box"])


@pytest.fixture(scope="module")
def evaluator() -> Iterator[InProcessEvaluator]:
    with InProcessEvaluator() as e:
        yield e


@pytest.fixture(scope="module")
def attempt() -> tuple[np.ndarray, float, GraspTiming, np.ndarray]:
    """The box DMP decoded for a perception 5 cm off (towards −y) and the true pose: the DMP alone fails."""
    reach, timing = split_demo(scripted_demo("box", BOX))
    policy = dmp.fit(reach.times, reach.poses)
    perceived = BOX + np.array([0.0, -0.05, 0.0, 0.0, 0.0, 0.0])
    decoded = decode(policy, GraspSetup("box", DEFAULT_HAND_POSE, BOX, perceived, timing))
    return decoded.rollout()[1], decoded.dt, timing, perceived


def _synthetic(scene: Scene, onsets: list[list[int]], lifts: list[float], n: int = 40) -> GraspResult:
    """Roll-outs whose sensors say: finger f touches from step ``onsets[b][f]`` on (−1 never), the object
    rises by ``lifts[b]``, the hand's x is the step index in centimetres."""
    data = np.zeros((len(onsets), n, scene.model.nsensordata))
    data[:, :, scene.hand_pos_adr] = np.arange(n) * 0.01
    data[:, :, scene.object_quat_adr] = 1.0
    pos = scene.object_pos_adr + 2
    for b, (row, lift) in enumerate(zip(onsets, lifts, strict=True)):
        data[b, :, pos] = 0.035 + np.linspace(0.0, lift, n)
        for f, k in enumerate(row):
            if k >= 0:
                data[b, k:, scene.finger_contact_adr[f]] = 1.0
    return evaluate(scene, data, close_step=n // 2)


def test_the_likelihood_prices_onsets_mismatches_the_hand_and_the_lift(scene: Scene) -> None:
    never = -1
    measured = _synthetic(scene, [[10, 20, never, never, never]], [0.0])
    record = SensorRecord.from_result(measured, 0)
    assert record.onsets[:2] == pytest.approx([11 * TIMESTEP, 21 * TIMESTEP]) and not record.touched[2:].any()
    assert record.hand_at_contact == pytest.approx([0.10, 0.0, 0.0])
    predicted = _synthetic(
        scene,
        [
            [10, 20, never, never, never],  # the same record
            [15, 20, never, never, never],  # the thumb 5 steps (10 ms) later
            [never, 20, never, never, never],  # the thumb never touched
            [10, 20, never, 30, never],  # the ring finger touched as well
            [10, 20, never, never, never],  # the same contacts, but the object rose 5 cm
        ],
        [0.0, 0.0, 0.0, 0.0, 0.05],
    )
    model = EvidenceModel(onset_std=0.02, mismatch=0.01, lift_std=0.01, hand_std=0.05)
    ll = log_likelihood(record, predicted, model)
    hand_late = -0.5 * (0.05 / 0.05) ** 2  # the thumb's late touch also moves the hand at first contact
    hand_index = -0.5 * (0.10 / 0.05) ** 2  # first touch by the index at step 20, not the thumb at 10
    assert ll == pytest.approx(
        [0.0, -0.5 * (0.010 / 0.02) ** 2 + hand_late, math.log(0.01) + hand_index, math.log(0.01), -12.5]
    )
    assert consistent(record, predicted).tolist() == [True, True, False, False, True]
    plain = log_likelihood(record, predicted, EvidenceModel(onset_std=0.02, lift_std=None))
    assert plain == pytest.approx([0.0, -0.125, math.log(0.01), math.log(0.01), 0.0])


def test_a_record_round_trips_and_bad_records_are_refused_with_the_reason(scene: Scene) -> None:
    measured = _synthetic(scene, [[10, 20, -1, -1, 30]], [0.01])
    series = finger_contacts(scene, np.zeros((1, 40, scene.model.nsensordata)))[0]
    series[10:, 0] = series[20:, 1] = series[30:, 4] = True
    record = SensorRecord.from_result(measured, 0, series)
    again = SensorRecord.from_plain(json.loads(json.dumps(record.to_plain(), allow_nan=False)))
    assert np.array_equal(again.onsets, record.onsets) and np.array_equal(again.contacts, record.contacts)
    assert again.hand_at_contact == pytest.approx(record.hand_at_contact) and again.lift == record.lift
    assert record.summary()["onsets"]["middle"] is None
    good = record.to_plain()
    for change, match in (
        ({"onsets": {**good["onsets"], "thumb": float("nan")}}, "NaN"),
        ({"onsets": {**good["onsets"], "thumb": -0.1}}, "non-negative"),
        ({"onsets": {"thumb": 0.1}}, "every finger"),
        ({"hand_at_contact": None}, "exactly when some finger touched"),
        ({"hand_at_contact": [0.0, float("inf"), 0.0]}, "finite 3-D"),
        ({"hand_at_contact": [0.0, 0.0]}, "finite 3-D"),
        ({"lift": float("nan")}, "lift"),
        ({"success": "yes"}, "success"),
        ({"step": 0.0}, "step"),
        ({"contacts": ["01"] * 4}, "one equally long"),
        ({"contacts": ["0x"] * 5}, "only '0' and '1'"),
        (
            {"onsets": {**good["onsets"], "middle": 0.05}},
            r"disagree with its contact series for \['middle'\]",
        ),
        ({"format": "nope"}, "not a sensor record"),
    ):
        with pytest.raises(ValueError, match=match):
            SensorRecord.from_plain({**good, **change})
    with pytest.raises(ValueError, match="malformed"):
        SensorRecord.from_plain({k: v for k, v in good.items() if k != "lift"})
    with pytest.raises(ValueError, match="one entry per finger"):
        SensorRecord(onsets=np.zeros(4), hand_at_contact=np.zeros(3), lift=0.0)


def test_the_farm_predicts_every_hypothesis_in_one_batch_and_the_truth_explains_best(
    evaluator: InProcessEvaluator, attempt: tuple[np.ndarray, float, GraspTiming, np.ndarray]
) -> None:
    reach, dt, timing, perceived = attempt
    belief = Belief.from_perception(
        perceived, 0.04, 0.0, np.random.default_rng(0), BeliefSettings(particles=8)
    )
    truth_index = 5
    particles = belief.particles.copy()
    particles[truth_index, :2] = BOX[:2]  # one hypothesis is the truth
    belief = belief.moved(particles)
    batches = evaluator.health().batches
    predicted = predict_attempt(evaluator, "box", reach, dt, timing, belief)
    assert evaluator.health().batches == batches + 1 and len(predicted) == 8
    with GraspSimulator.build("box", objects=["box"]) as robot:  # stands in for the robot: the true world
        executed = robot.run(reach[None], dt, timing, BOX[None])
    assert not executed.success[0]  # the DMP alone fails at the truth: an attempt to learn from
    for name in ("contact_onset", "contact_hand"):
        assert np.array_equal(getattr(predicted, name)[truth_index], getattr(executed, name)[0]), name
    # The farm stops a roll-out once its outcome is decided (early stop): the lift and the object's end
    # position it reports are the ones at the stop, within a tenth of a millimetre of the full roll-out's.
    for name in ("lift", "object_end"):
        gap = np.abs(getattr(predicted, name)[truth_index] - getattr(executed, name)[0])
        assert np.all(gap < 1e-4), (name, gap)
    record = SensorRecord.from_result(executed, 0)
    ll = log_likelihood(record, predicted, EvidenceModel(hand_std=0.01))
    assert ll[truth_index] > -1e-3 and np.all(np.delete(ll, truth_index) < ll[truth_index])
    with ProcessFarm(FarmConfig(workers=2)) as farm:  # the new fields travel back from the workers
        remote = predict_attempt(farm, "box", reach, dt, timing, belief)
    for name in ("contact_onset", "contact_hand", "object_end_quat"):
        assert np.array_equal(getattr(remote, name), getattr(predicted, name)), name


def test_contacts_weigh_the_pose_before_then_the_push_then_the_perception_after(
    evaluator: InProcessEvaluator, attempt: tuple[np.ndarray, float, GraspTiming, np.ndarray]
) -> None:
    reach, dt, timing, perceived = attempt
    belief = Belief.from_perception(
        perceived, 0.04, 0.0, np.random.default_rng(1), BeliefSettings(particles=16)
    )
    predicted = predict_attempt(evaluator, "box", reach, dt, timing, belief)
    with GraspSimulator.build("box", objects=["box"]) as robot:
        executed = robot.run(reach[None], dt, timing, BOX[None])
    record = SensorRecord.from_result(executed, 0)
    model = EvidenceModel(push_noise=0.0)
    keep = BeliefSettings(particles=16, resample_below=0.0)  # never resample: every step is visible
    contacts = update_after_attempt(
        belief, record, predicted, np.random.default_rng(2), model=model, settings=keep
    )
    weighed = belief.reweighted(log_likelihood(record, predicted, model))
    moved, push, _ = pushed_particles(belief, predicted)
    assert np.allclose(moved[:, :2], predicted.object_end[:, :2])
    assert moved[:, 2] == pytest.approx(frames.quat_to_euler(predicted.object_end_quat)[:, 2])
    assert float(np.max(push)) > 0.01  # the failed grasp pushes the box on some hypotheses
    assert not contacts.resampled and contacts.ess_contacts == pytest.approx(weighed.ess)
    assert np.array_equal(contacts.belief.weights, weighed.weights)  # contacts: on the pose before
    assert np.array_equal(contacts.belief.particles, weighed.moved(moved).particles)  # then the push
    assert contacts.predicted_push == pytest.approx(float(weighed.weights @ push))
    seen = BOX.copy()
    seen[:2] = executed.object_end[0, :2]  # the re-perception, after the attempt
    full = update_after_attempt(
        belief,
        record,
        predicted,
        np.random.default_rng(2),
        perception=seen,
        position_std=0.04,
        model=model,
        settings=keep,
    )
    fused = weighed.moved(moved).fused(seen, 0.04, 0.0)  # the perception weighs the moved hypotheses
    assert np.array_equal(full.belief.weights, fused.weights)
    assert full.after["ess"] == pytest.approx(full.belief.ess) and full.before == belief.summary()
    assert full.evidence == record.summary() and full.perception == pytest.approx(list(seen))
    default = update_after_attempt(
        belief, record, predicted, np.random.default_rng(2), perception=seen, position_std=0.04, model=model
    )
    assert default.resampled == (fused.ess < 8) and default.belief.ess == pytest.approx(
        16 if default.resampled else fused.ess
    )
    with pytest.raises(ValueError, match="roll-outs for 16 hypotheses"):
        update_after_attempt(belief, record, _take(predicted, 8), np.random.default_rng(0))


def _take(result: GraspResult, n: int) -> GraspResult:
    from avatar_station.farm.base import merge_results, result_arrays

    return merge_results([{k: v[:n] for k, v in result_arrays(result).items()}])


def _still(scene: Scene, belief: Belief, n: int = 30) -> GraspResult:
    """Predicted roll-outs in which nothing touches the object and it stays where each hypothesis has it."""
    data = np.zeros((belief.size, n, scene.model.nsensordata))
    poses = belief.particle_poses()
    data[:, :, scene.object_pos_adr : scene.object_pos_adr + 3] = poses[:, None, :3]
    data[:, :, scene.object_quat_adr : scene.object_quat_adr + 4] = frames.euler_to_quat(poses[:, 3:])[
        :, None
    ]
    return evaluate(scene, data, close_step=n // 2)


def test_a_persistent_perception_error_is_not_new_evidence_and_an_unexplained_look_resets(
    scene: Scene,
) -> None:
    """Nothing touched and nothing moved. Seen again where it was seen before: with independent looks
    (ρ = 0) that halves the variance; with a persistent error (ρ = 0.9) it says almost nothing. Seen 40 cm
    away, where no hypothesis can be: the belief starts again from that look."""
    y1 = BOX + np.array([0.05, 0.0, 0.0, 0.0, 0.0, 0.0])
    belief = Belief.from_perception(y1, 0.04, 0.0, np.random.default_rng(3), BeliefSettings(particles=4000))
    predicted = _still(scene, belief)
    record = SensorRecord.from_result(predicted, 0)
    assert not record.touched.any() and np.all(log_likelihood(record, predicted) == 0.0)

    def again(seen: np.ndarray, rho: float) -> tuple[Belief, bool]:
        u = update_after_attempt(
            belief,
            record,
            predicted,
            np.random.default_rng(4),
            perception=seen,
            position_std=0.04,
            previous=y1,
            correlation=rho,
        )
        return u.belief, u.reset

    independent, reset = again(y1, 0.0)
    assert not reset and independent.std[:2] == pytest.approx([0.04 / math.sqrt(2)] * 2, rel=0.06)
    persistent, reset = again(y1, 0.9)
    assert not reset and persistent.std[:2] == pytest.approx(belief.std[:2], rel=0.06)
    assert persistent.mean[:2] == pytest.approx(y1[:2], abs=0.005)
    far = y1 + np.array([0.0, 0.40, 0.0, 0.0, 0.0, 0.0])
    moved, reset = again(far, 0.0)
    assert reset and moved.mean[:2] == pytest.approx(far[:2], abs=0.005)
    assert moved.std[:2] == pytest.approx([0.04, 0.04], rel=0.06)
    moved, reset = again(far, 0.9)  # the look errs as the last one did, by ρ (y₁ − x): about 0.9 · 0
    assert reset and moved.mean[:2] == pytest.approx(far[:2] - 0.9 * (y1[:2] - belief.mean[:2]), abs=0.005)
    assert moved.std[:2] == pytest.approx([math.hypot(0.9 * 0.04, 0.04 * math.sqrt(1 - 0.81))] * 2, rel=0.06)
    with pytest.raises(ValueError, match="needs the previous perception"):
        update_after_attempt(
            belief, record, predicted, np.random.default_rng(0), perception=y1, correlation=0.5
        )
    with pytest.raises(ValueError, match=r"correlation must be in \[0, 1\)"):
        update_after_attempt(
            belief, record, predicted, np.random.default_rng(0), previous=y1, correlation=1.0
        )
