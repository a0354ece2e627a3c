"""Pictures of selected runs' grasps (``mmt-experiment --render``): ``grasps/<run>.png`` in the output folder.

Which runs: of every condition, the run of the sweep's first learner with seed 0, when the DMP alone
failed there and learning was tried (two rows: the DMP alone, then the learned policy, both executed
where the object truly is), and in the shift sweep the largest shift of each axis whose grasp is out of
reach (one row: the DMP alone). In the uncertainty sweep, only at the largest goal exploration.

Rendering happens in this process, so ``MUJOCO_GL`` must be set before MuJoCo is imported (the CLI sets
``egl`` unless it is set). A host that cannot create an offscreen GL context
(:class:`common.render.RenderError`) is told once on the log and the sweep goes on without pictures; any
other exception while drawing is a bug and stops the sweep (it resumes from ``results.csv``).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from avatar_station.experiments.figures import grasp_figure, learner_label
from avatar_station.experiments.runner import Outcome, Runner
from avatar_station.experiments.sweeps import RunSpec, SweepSize
from common.render import RenderError, grasp_strip
from common.scene import Scene, build_scene

log = logging.getLogger(__name__)


class GraspPictures:
    """The ``after_run`` hook of :func:`~avatar_station.experiments.runner.execute` that draws selected
    runs (module docstring) into ``folder / "grasps"``."""

    def __init__(self, folder: Path, size: SweepSize, runner: Runner) -> None:
        self.folder = Path(folder) / "grasps"
        self.size = size
        self.runner = runner
        self.enabled = True
        self.written: list[Path] = []
        self._scenes: dict[tuple[str, str], Scene] = {}

    def wanted(self, spec: RunSpec, row: dict[str, Any]) -> bool:
        """Whether ``spec``'s run gets a picture (module docstring)."""
        if spec.sweep == "curve" or spec.seed != 0 or spec.learner != self.size.learner_names[0]:
            return False
        if spec.sweep == "uncertainty" and spec.goal_std != max(self.size.goal_stds):
            return False
        if row["status"] in ("learned", "not_within_cap"):
            return True
        shifts = self.size.shifts.get(spec.axis, ())
        return row["status"] == "unreachable" and bool(shifts) and spec.shift == max(shifts)

    def __call__(self, spec: RunSpec, row: dict[str, Any], outcome: Outcome | None) -> None:
        if not self.enabled or not self.wanted(spec, row):
            return
        try:
            self.written.append(self.draw(spec, row, outcome))
        except RenderError as exc:  # no GL context here: the sweep goes on without pictures
            self.enabled = False
            log.warning("no grasp pictures on this host (%s: %s); the sweep goes on", type(exc).__name__, exc)

    def draw(self, spec: RunSpec, row: dict[str, Any], outcome: Outcome | None) -> Path:
        """Render ``spec``'s picture and return its path."""
        if outcome is None:
            problem, setup = self.runner.problem(spec)
        else:
            problem, setup = outcome.problem, outcome.setup
        assert setup.true_pose is not None
        scene = self._scene(spec)
        timing, true = setup.timing, setup.true_pose
        _, alone = problem.dmp.rollout()
        rows: list[tuple[str, np.ndarray]] = []
        pixels, ok = grasp_strip(scene, alone, problem.dmp.dt, timing, true)
        reach = " (the grasp is out of the arm's reach)" if row["status"] == "unreachable" else ""
        rows.append(
            (f"the DMP alone, goal moved with the object: {'grasped' if ok else 'failed'}{reach}", pixels)
        )
        if outcome is not None:
            learned = problem.trajectory(outcome.policy)
            pixels, ok = grasp_strip(scene, learned, problem.dmp.dt, timing, true)
            name = learner_label(spec.learner)
            rows.append(
                (f"{name} after {outcome.updates_run} updates: {'grasped' if ok else 'failed'}", pixels)
            )
        return grasp_figure(rows, spec.label(), self.folder / f"{spec.slug()}.png")

    def _scene(self, spec: RunSpec) -> Scene:
        key = (spec.target, spec.scene)
        if key not in self._scenes:
            self._scenes[key] = build_scene(spec.target, objects=[spec.target], scene=spec.scene)
        return self._scenes[key]
