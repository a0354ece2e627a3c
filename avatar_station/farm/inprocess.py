"""The in-process evaluator: one simulator per target in this process (tests, and a farm of size 0)."""

from __future__ import annotations

import threading

from numpy.typing import ArrayLike

from avatar_station.farm.base import FarmClosedError, FarmHealth, SimulatorCache, check_batch
from avatar_station.farm.config import FarmConfig
from common.sim import GraspResult, GraspTiming


class InProcessEvaluator:
    """Simulates in the calling process with :class:`~common.sim.GraspSimulator` (``config.nthread``
    MuJoCo threads). The reference every other backend must equal bit for bit."""

    def __init__(self, config: FarmConfig | None = None) -> None:
        self.config = config or FarmConfig(workers=0)
        self._cache: SimulatorCache | None = SimulatorCache(
            self.config.scene, self.config.nthread, self.config.target_only
        )
        self._lock = threading.Lock()
        self._batches = 0
        self._rollouts = 0

    def __enter__(self) -> InProcessEvaluator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def evaluate(
        self,
        target: str,
        trajectories: ArrayLike,
        dt: float,
        timing: GraspTiming,
        object_poses: ArrayLike,
    ) -> GraspResult:
        """See :meth:`avatar_station.farm.Evaluator.evaluate`."""
        batch = check_batch(target, trajectories, dt, timing, object_poses)
        with self._lock:
            if self._cache is None:
                raise FarmClosedError("this InProcessEvaluator is closed")
            result = self._cache.run(batch)
            self._batches += 1
            self._rollouts += batch.size
            return result

    def health(self) -> FarmHealth:
        return FarmHealth(
            ok=self._cache is not None,
            closed=self._cache is None,
            backend="in-process",
            workers=(),
            batches=self._batches,
            rollouts=self._rollouts,
            restarts=0,
        )

    def close(self) -> None:
        with self._lock:
            if self._cache is not None:
                self._cache.close()
                self._cache = None
