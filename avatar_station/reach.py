"""Is the grasp within the arm's reach? Checked once per job, before any learning.

On the arm scene (``world.scene = "arm"``) the commanded tool-point motion goes through the arm's inverse
kinematics (:mod:`common.arm`). A grasp whose pose the arm cannot take is not learnable: the learned goal
moves only within its bounds around the decoded one (:func:`avatar_station.grasp_task.grasp_goal_bounds`,
at most a few centimetres), so learning would spend its whole budget and fail. :func:`check_reach` runs
the IK on the decoded DMP's whole deployment (reach, closing, lift; exactly what the simulation and the
robot get) and reports the largest position residual from the grasp on. Beyond :data:`OUT_OF_REACH` the
job fails at once, as ``out of reach`` with the residual (``avatar_station.pipeline``); the experiments
skip such runs by the same rule. The floating hand reaches everywhere: no residual, always reachable.

Kinematics only: no simulation, no true pose (the perceived one decoded the trajectory).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike

from avatar_station.grasp_task import GraspSetup, decode
from common.dmp import Dmp
from common.scene import Scene, build_scene
from common.sim import GraspTiming, build_episode

OUT_OF_REACH = 0.04
"""Metres of IK residual at the grasp beyond which no learning helps: twice the smallest bound of the
learned goal (``MIN_XY_BOUND``, 2 cm); the experiments' ``UNREACHABLE`` is this value."""


@dataclass(frozen=True)
class ReachReport:
    """``residual``: the arm's largest IK position residual from the grasp on (m; ``None`` on the floating
    hand); ``limit``: the most it may be for learning to have a chance (m); ``ok``: within it."""

    residual: float | None
    limit: float

    @property
    def ok(self) -> bool:
        """Reachable (or no arm to ask)."""
        return self.residual is None or self.residual <= self.limit

    @property
    def reason(self) -> str:
        if self.ok:
            return ""
        assert self.residual is not None
        return (
            f"out of reach: the arm's inverse kinematics misses the grasp by {100 * self.residual:.1f} cm "
            f"(residual {self.residual:.4f} m, more than the {100 * self.limit:.1f} cm learning could "
            "make up); nothing was learned"
        )


@lru_cache(maxsize=8)
def _arm_scene(target: str) -> Scene:
    return build_scene(target, scene="arm")


def check_reach(
    scene: str, target: str, reach: ArrayLike, dt: float, timing: GraspTiming, limit: float = OUT_OF_REACH
) -> ReachReport:
    """Whether the deployment of ``reach`` ``(N, 6)`` (step ``dt``, then ``timing``'s grasp) is within
    ``limit`` metres of the arm's reach on ``scene`` (``"floating"``: always)."""
    if scene != "arm":
        return ReachReport(None, limit)
    episode = build_episode(_arm_scene(target), np.asarray(reach, dtype=float)[None], dt, timing)
    assert episode.ik is not None, "the arm scene's episode carries the IK residuals"
    return ReachReport(float(episode.ik.grasp_error[0]), limit)


def check_job(scene: str, received: Dmp, setup: GraspSetup) -> ReachReport:
    """:func:`check_reach` for a job: its received DMP decoded for ``setup`` (start at the hand, goal
    moved with the perceived object), as the first simulation of the job would run it."""
    decoded = decode(received, setup)
    _, reach = decoded.rollout()
    return check_reach(scene, setup.target, reach, decoded.dt, setup.timing)
