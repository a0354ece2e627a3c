"""One failed attempt's evidence, measured: does it move the belief towards the truth, shrink it, and make
learning against the belief grasp the object where it really is?

The robot is :class:`~avatar_station.experiments.belief_probe.StandInRobot`, a separate simulator at the
true pose standing in for the robot process; the avatar side (belief, farm, learning) sees only its
perceptions and its sensor record. The box is perceived 5 cm off, where the DMP alone fails; the error
persists between looks (a calibration offset), so a second look alone does not help.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from avatar_station.belief import BeliefSettings
from avatar_station.experiments.belief_probe import ProbeSettings, demonstration, run_case
from avatar_station.farm import FarmConfig, ProcessFarm


@pytest.fixture(scope="module")
def farm() -> Iterator[ProcessFarm]:
    with ProcessFarm(FarmConfig(workers=2)) as f:
        yield f


def test_one_failed_attempt_moves_the_belief_to_the_truth_and_learning_against_it_grasps(
    farm: ProcessFarm,
) -> None:
    row = run_case(
        "box",
        0.05,
        45.0,
        0,
        farm,
        ProbeSettings(max_updates=15, learn_from=("belief",)),
        demonstration("box"),
    )
    print(f"\n{row}")
    assert row["status"] == "evidence" and not row["dmp_alone"]  # the DMP alone failed on the robot
    assert row["pushed_cm"] > 5.0  # and pushed the box: the belief must follow it
    assert row["belief_err_cm"] < 0.3 * row["prior_err_after_cm"]  # towards the truth ...
    assert row["belief_err_cm"] < 0.3 * row["reperceive_err_cm"]  # ... which a second look alone misses
    assert row["belief_spread_cm"] < 0.5 * row["prior_spread_cm"] and row["truth_in_2sd"]
    assert row["belief_learned"] and row["belief_success"]  # the plan grasps the box where it is


@pytest.mark.slow
@pytest.mark.parametrize("reperception", ["bias", "fresh"])
def test_over_errors_and_directions_the_evidence_beats_a_second_look(
    farm: ProcessFarm, reperception: str
) -> None:
    """Box perceived 3, 5 and 7 cm off in 8 directions (24 conditions, one prior seed each); the cases the
    DMP alone grasps teach nothing and are left out."""
    demo = demonstration("box")
    settings = ProbeSettings(belief=BeliefSettings(particles=128), reperception=reperception, max_updates=30)
    rows = [
        run_case("box", error, 45.0 * k, 0, farm, settings, demo)
        for error in (0.03, 0.05, 0.07)
        for k in range(8)
    ]
    ev = [r for r in rows if r["status"] == "evidence"]
    belief = np.array([r["belief_err_cm"] for r in ev])
    second = np.array([r["reperceive_err_cm"] for r in ev])
    prior = np.array([r["prior_err_after_cm"] for r in ev])
    wins = sum(bool(r["belief_success"]) for r in ev)
    baseline = sum(bool(r["reperceive_success"]) for r in ev)
    print(
        f"\n{reperception}: {len(ev)} of {len(rows)} conditions failed with the DMP alone; error of the mean "
        f"(cm, median): prior {np.median(prior):.2f}, second look {np.median(second):.2f}, belief "
        f"{np.median(belief):.2f}; grasped the true pose after learning: belief {wins}, "
        f"second look {baseline}"
    )
    assert len(ev) >= 12
    assert np.median(belief) < np.median(prior)
    assert np.median(belief) <= np.median(second)
    assert wins >= baseline
