"""The robot farm: grasp roll-outs simulated in this process, on spawned worker processes, or on Ray actors.

:class:`Evaluator` is the contract (evaluate a batch, health, close); :class:`InProcessEvaluator`,
:class:`ProcessFarm` and :class:`RayFarm` implement it and return bit-identical results for the same
inputs. :func:`open_evaluator` picks one from a :class:`FarmConfig` (``backend = "process"`` with
``workers = 0``: in process; ``backend = "ray"``: Ray actors, needing the ``ray`` extra).

Modules: :mod:`.config` (:class:`FarmConfig`, the one settings model), :mod:`.base` (the contract,
health, input checks, errors, the simulator cache), :mod:`.inprocess`, :mod:`.scheduler` (chunks,
retries, deadlines, health and close, for every pool), :mod:`.pool` (the process pool), :mod:`.worker`
(the worker process and its protocol), :mod:`.ray_backend` (the Ray actor pool; imports Ray only when one
opens).

Only :mod:`.config` is imported with the package: the rest (numpy, MuJoCo) loads on first use of one of
its names, so the station's settings (``avatar_station.config``) validate a ``[farm]`` table without
loading the simulator.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from avatar_station.farm.config import BACKENDS, SCENE_KINDS, FarmConfig, check_ray_address

if TYPE_CHECKING:
    from avatar_station.farm.base import (
        Evaluator,
        FarmClosedError,
        FarmError,
        FarmHealth,
        WorkerError,
        WorkerHealth,
        check_batch,
    )
    from avatar_station.farm.inprocess import InProcessEvaluator
    from avatar_station.farm.pool import ProcessFarm
    from avatar_station.farm.ray_backend import RayFarm, RayUnavailableError

_LAZY: dict[str, str] = {
    "Evaluator": "base",
    "FarmClosedError": "base",
    "FarmError": "base",
    "FarmHealth": "base",
    "WorkerError": "base",
    "WorkerHealth": "base",
    "check_batch": "base",
    "InProcessEvaluator": "inprocess",
    "ProcessFarm": "pool",
    "RayFarm": "ray_backend",
    "RayUnavailableError": "ray_backend",
}


def __getattr__(name: str) -> Any:
    """The names of the heavier modules, imported on first use (PEP 562)."""
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


def open_evaluator(config: FarmConfig | None = None) -> InProcessEvaluator | ProcessFarm | RayFarm:
    """The evaluator ``config`` asks for: a :class:`RayFarm` for ``backend = "ray"``, else in this process
    for 0 workers and a :class:`ProcessFarm` otherwise. Close it (or use it as a context manager)."""
    from avatar_station.farm.inprocess import InProcessEvaluator
    from avatar_station.farm.pool import ProcessFarm
    from avatar_station.farm.ray_backend import RayFarm

    config = config or FarmConfig()
    if config.backend == "ray":
        return RayFarm(config)
    return InProcessEvaluator(config) if config.workers == 0 else ProcessFarm(config)


__all__ = [
    "BACKENDS",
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
    "check_ray_address",
    "open_evaluator",
]
