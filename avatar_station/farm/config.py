"""The farm's one configuration model: what the avatar's ``[farm]`` TOML table validates into and what
every farm backend takes.

This module imports only pydantic and the vocabulary (no numpy, no MuJoCo), so the station's settings can
be checked before the heavy imports (``avatar_station.cli``).
"""

from __future__ import annotations

import re
from typing import Annotated, Literal, get_args

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator

from common.vocabulary import DEFAULT_SCENE, SCENE_KINDS, SceneName

__all__ = ["BACKENDS", "SCENE_KINDS", "FarmConfig", "check_ray_address"]
Backend = Literal["process", "ray"]
BACKENDS: tuple[str, ...] = get_args(Backend)
_HOST_PORT = re.compile(
    r"^(?P<host>\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9](?:[A-Za-z0-9.\-]*[A-Za-z0-9])?):(?P<port>[0-9]{1,5})$"
)
Seconds = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]


class FarmConfig(BaseModel):
    """How to run the farm (immutable; every field has a safe default; a bad value is a ``ValueError``,
    pydantic's ``ValidationError``, naming the field).

    ``workers``: simulation workers (process backend: 0 simulates in this process). ``scene``: the scene
    kind every worker builds (``common.vocabulary.SCENE_KINDS``; in the avatar's TOML it follows
    ``world.scene``).
    ``seed``: worker ``i`` seeds anything worker-local with ``seed + i``. ``nthread``: MuJoCo threads per
    simulator (1 per process is what scales). ``target_only``: build scenes holding only the target
    object (~35 % faster than all five; the others stand far from the grasp). ``start_timeout``: seconds a
    worker may take to start; ``chunk_timeout``: seconds one chunk of roll-outs may take before its worker
    is killed and replaced; ``max_attempts``: how often a chunk (or a worker's start) is tried on fresh
    workers before the batch (or the farm) fails.

    ``backend``: ``"process"`` (spawned worker processes on this host) or ``"ray"`` (one Ray actor per
    worker, at least one, on a Ray cluster: :mod:`avatar_station.farm.ray_backend`, the ``ray`` extra).
    ``ray_address`` (Ray only; see :func:`check_ray_address`): unset or ``"local"`` starts a private Ray
    instance in this process with ``workers`` CPUs; ``"auto"`` joins the cluster this host is a node of;
    ``"host:port"`` joins the cluster whose head (GCS) listens there (docs/deploy-ray.md).
    """

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)

    workers: Annotated[int, Field(ge=0, le=256)] = 2
    scene: SceneName = DEFAULT_SCENE
    seed: Annotated[int, Field(ge=0, lt=2**31)] = 0
    nthread: Annotated[int, Field(ge=1, le=64)] = 1
    target_only: bool = True
    start_timeout: Seconds = 120.0
    chunk_timeout: Seconds = 600.0
    max_attempts: Annotated[int, Field(ge=1, le=100)] = 3
    backend: Backend = "process"
    ray_address: str | None = None

    @field_validator("backend")
    @classmethod
    def _ray_needs_workers(cls, backend: str, info: ValidationInfo) -> str:
        if backend == "ray" and info.data.get("workers") == 0:
            raise ValueError("backend 'ray' needs workers >= 1 (one Ray actor per worker)")
        return backend

    @field_validator("ray_address")
    @classmethod
    def _ray_address(cls, address: str | None, info: ValidationInfo) -> str | None:
        if address is None:
            return None
        if info.data.get("backend", "ray") != "ray":
            raise ValueError(
                f"ray_address ({address!r}) is only used with backend = 'ray'; set that or drop the address"
            )
        return check_ray_address(address)


def check_ray_address(address: object, field: str = "ray_address") -> str:
    """``address`` if it is a Ray address the farm accepts, else ``ValueError`` naming ``field``:
    ``"local"``, ``"auto"``, or ``"host:port"`` (a host name, IPv4 address or bracketed IPv6 address, and
    the head's GCS port, 1–65535). Ray Client addresses (``ray://``) are refused: the farm is a driver on a
    node of the cluster, not a remote client."""
    if isinstance(address, str) and address in ("local", "auto"):
        return address
    match = _HOST_PORT.match(address) if isinstance(address, str) else None
    if not isinstance(address, str) or match is None or not 1 <= int(match["port"]) <= 65535:
        raise ValueError(
            f"{field} must be 'local', 'auto' or 'host:port' (the head node's GCS address, e.g. "
            f"'10.0.0.5:6379'), got {address!r}"
        )
    return address
