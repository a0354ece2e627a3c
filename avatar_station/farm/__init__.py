"""The robot farm: grasp roll-outs simulated in this process, on spawned worker processes, or on Ray actors.

:class:`Evaluator` is the contract (evaluate a batch, health, close); :class:`InProcessEvaluator`,
:class:`ProcessFarm` and :class:`RayFarm` implement it and return bit-identical results for the same
inputs. :func:`open_evaluator` picks one from a :class:`FarmConfig` (``backend = "process"`` with
``workers = 0``: in process; ``backend = "ray"``: Ray actors, needing the ``ray`` extra).

Modules: :mod:`.base` (the contract, config, health, input checks, errors), :mod:`.inprocess`,
:mod:`.pool` (the process pool), :mod:`.worker` (the worker process and its protocol),
:mod:`.ray_backend` (the Ray actor pool; imports Ray only when one opens).
"""

from avatar_station.farm.base import (
    SCENE_KINDS,
    Evaluator,
    FarmClosedError,
    FarmConfig,
    FarmError,
    FarmHealth,
    WorkerError,
    WorkerHealth,
    check_batch,
)
from avatar_station.farm.inprocess import InProcessEvaluator
from avatar_station.farm.pool import ProcessFarm
from avatar_station.farm.ray_backend import RayFarm, RayUnavailableError


def open_evaluator(config: FarmConfig | None = None) -> InProcessEvaluator | ProcessFarm | RayFarm:
    """The evaluator ``config`` asks for: a :class:`RayFarm` for ``backend = "ray"``, else in this process
    for 0 workers and a :class:`ProcessFarm` otherwise. Close it (or use it as a context manager)."""
    config = config or FarmConfig()
    if config.backend == "ray":
        return RayFarm(config)
    return InProcessEvaluator(config) if config.workers == 0 else ProcessFarm(config)


__all__ = [
    "SCENE_KINDS",
    "Evaluator",
    "FarmClosedError",
    "FarmConfig",
    "FarmError",
    "FarmHealth",
    "InProcessEvaluator",
    "ProcessFarm",
    "RayFarm",
    "RayUnavailableError",
    "WorkerError",
    "WorkerHealth",
    "check_batch",
    "open_evaluator",
]
