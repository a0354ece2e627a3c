"""The robot farm: grasp roll-outs simulated in this process or on a pool of spawned worker processes.

:class:`Evaluator` is the contract (evaluate a batch, health, close); :class:`InProcessEvaluator` and
:class:`ProcessFarm` implement it and return bit-identical results for the same inputs.
:func:`open_evaluator` picks one from a :class:`FarmConfig` (``workers = 0``: in process).

Modules: :mod:`.base` (the contract, config, health, input checks, errors), :mod:`.inprocess`,
:mod:`.pool` (the process pool), :mod:`.worker` (the worker process and its protocol).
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


def open_evaluator(config: FarmConfig | None = None) -> InProcessEvaluator | ProcessFarm:
    """The evaluator ``config`` asks for: in this process for 0 workers, else a :class:`ProcessFarm`.
    Close it (or use it as a context manager)."""
    config = config or FarmConfig()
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
    "WorkerError",
    "WorkerHealth",
    "check_batch",
    "open_evaluator",
]
