"""The avatar station's settings: one TOML file, validated at start-up, every field with a safe default.

::

    site = "avatar"
    store = "avatar.sqlite"            # the job store (SQLite, WAL)
    expected_delay = 1.3               # one-way delay to the operator site, seconds (timeouts derive from it)

    [zenoh]                            # this site's Zenoh domain (common.zenoh_config.ZenohSettings)
    listen = ["tcp/127.0.0.1:7471"]

    [http]
    host = "127.0.0.1"                 # loopback by default; another address needs a token
    port = 8470
    token = ""                         # bearer token for state-changing endpoints ("": generated per run)

    [farm]                             # the robot farm (avatar_station.farm.config.FarmConfig)
    workers = 2                        # simulation workers (process backend: 0 simulates in this process)
    backend = "process"                # "process" (workers on this host) | "ray" (Ray actors; .[ray] extra)
    # ray_address = "auto"             # backend "ray" only: "local" (the default), "auto" or "host:port"
    # chunk_timeout = 600.0            # also seed, nthread, target_only, start_timeout, max_attempts

    [world]                            # the simulated remote world (stands in for the robot)
    scene = "floating"
    shift = [0.0, 0.0]                 # each job's object moves this far (m) from its resting pose
    perception_error = 0.0             # the avatar perceives the object this far off (m) ...
    perception_seed = 0                # ... in a horizontal direction drawn from this seed
    uncertainty = 0.03                 # perception uncertainty the avatar assumes when it learns (m)

    [pipeline]
    max_attempts = 3                   # deployments per job (a failed one re-plans with what it taught)
    replan_world = "true"              # where re-planning learns: the paper's stand-in for the robot

A bad value stops start-up with a message naming the field (``common.settings``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import AliasChoices, BaseModel, ConfigDict, Field, model_validator

from avatar_station.farm.config import FarmConfig
from common.service import HttpSettings
from common.vocabulary import DEFAULT_SCENE, SceneName, WorldName
from common.workspace import TABLE_HALF
from common.zenoh_config import AVATAR_ENDPOINT, ZenohSettings


def _default_zenoh() -> ZenohSettings:
    return ZenohSettings(listen=[AVATAR_ENDPOINT])


class AvatarHttp(HttpSettings):
    port: Annotated[int, Field(ge=0, le=65535)] = 8470


FarmSettings = FarmConfig
"""The ``[farm]`` table is the farm's own :class:`~avatar_station.farm.config.FarmConfig` (workers,
backend, ray_address, seed, timeouts, …; one model, one set of rules); ``farm.scene`` follows
``world.scene``. Kept under this name for the settings' callers."""


class WorldSettings(BaseModel):
    """The simulated remote world behind the robot interface."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    scene: SceneName = DEFAULT_SCENE
    shift: tuple[float, float] = (0.0, 0.0)
    """Metres the job's object moves (x, y) from its resting pose when the job arrives ("during the
    delay"); it goes back to rest when the job ends, so every job sees the same move and nothing a job
    sends changes what a later one meets (``avatar_station.robot``)."""
    shift_yaw: Annotated[float, Field(ge=-3.2, le=3.2)] = 0.0
    perception_error: Annotated[float, Field(ge=0.0, le=0.5)] = 0.0
    perception_seed: Annotated[int, Field(ge=0, lt=2**63)] = 0
    perception_noise: Annotated[float, Field(ge=0.0, le=0.1)] = 0.0
    """Standard deviation (m) of a fresh horizontal error drawn at each perception, on top of the fixed
    ``perception_error``."""
    uncertainty: Annotated[float, Field(gt=0.0, le=0.5)] = 0.03
    """The perception uncertainty the avatar assumes (m): the spread of the randomized learning world and
    the half-width of the learned goal's horizontal bounds."""

    @model_validator(mode="after")
    def _finite_shift(self) -> WorldSettings:
        if any(abs(v) > 2 * TABLE_HALF for v in self.shift):
            raise ValueError(f"world.shift beyond {2 * TABLE_HALF:g} m moves every object off the table")
        return self


class PipelineSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")

    max_attempts: Annotated[int, Field(ge=1, le=20)] = 3
    """Upper limit on deployments per job (a job may ask for fewer)."""
    replan_world: WorldName = "true"
    replan_learn_goal: bool = Field(
        default=True, validation_alias=AliasChoices("replan_learn_goal", "replan_goal_learning")
    )
    """Whether re-planning learns the goal too (with a learner that can). ``replan_goal_learning``, its
    name before the learning settings had one set of names, is still read."""
    replan_max_updates: Annotated[int, Field(ge=1, le=1000)] = 100
    world_interval: Annotated[float, Field(gt=0.0, le=3600.0)] = 5.0
    """Seconds between WorldState publications (one is also sent after every perception)."""


class AvatarConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    site: Annotated[str, Field(pattern=r"^[a-z][a-z0-9_\-]{0,31}$")] = "avatar"
    store: Path = Path("avatar.sqlite")
    expected_delay: Annotated[float, Field(ge=0.0, le=86_400.0)] = 0.001
    """Expected one-way delay to the operator site, seconds (the scenario's)."""
    max_message_size: Annotated[int, Field(ge=1024, le=16 * 1024 * 1024)] = 64 * 1024
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
    zenoh: ZenohSettings = Field(default_factory=_default_zenoh)
    http: AvatarHttp = Field(default_factory=AvatarHttp)
    farm: FarmConfig = Field(default_factory=FarmConfig)
    world: WorldSettings = Field(default_factory=WorldSettings)
    pipeline: PipelineSettings = Field(default_factory=PipelineSettings)

    @model_validator(mode="after")
    def _farm_simulates_the_world_scene(self) -> AvatarConfig:
        """The farm simulates the world's scene: ``farm.scene`` follows ``world.scene`` (set only that)."""
        if self.farm.scene != self.world.scene:
            if "scene" in self.farm.model_fields_set:
                raise ValueError(
                    f"farm.scene ({self.farm.scene!r}) differs from world.scene ({self.world.scene!r}); "
                    "the farm simulates the world's scene: set world.scene only"
                )
            self.farm = self.farm.model_copy(update={"scene": self.world.scene})
        return self
