"""The relay daemon's settings (TOML, validated by pydantic; every field has a safe default).

::

    scenario = "haptics2"          # a shipped scenario name, or a path to a scenario TOML file
    seed = 0                       # fixes every loss, jitter and duplication draw
    stats_file = "netem-stats.json" # optional: the counters, rewritten every stats_interval seconds
    stats_interval = 5.0
    close_timeout = 5.0            # seconds to wait for each Zenoh session to close
    max_in_flight = 100000         # messages held at once; beyond, new ones are dropped ("overflow")

    [input]                        # the operator site's domain (common.zenoh_config.ZenohSettings)
    connect = ["tcp/127.0.0.1:7461"]

    [avatar]                       # the remote site's domain
    connect = ["tcp/127.0.0.1:7471"]

By default each station listens on its site's endpoint (``common.zenoh_config.INPUT_ENDPOINT`` and
``AVATAR_ENDPOINT``) and the relay connects to both; it keeps retrying until they are up. The two
domains must not share an endpoint: joined into one, the relay would forward its own output forever.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, model_validator

from common.zenoh_config import AVATAR_ENDPOINT, INPUT_ENDPOINT, ZenohSettings


def _default_input() -> ZenohSettings:
    return ZenohSettings(connect=[INPUT_ENDPOINT])


def _default_avatar() -> ZenohSettings:
    return ZenohSettings(connect=[AVATAR_ENDPOINT])


class RelayConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    scenario: str = "lan"
    seed: Annotated[int, Field(ge=0, lt=2**63)] = 0
    input: ZenohSettings = Field(default_factory=_default_input)
    avatar: ZenohSettings = Field(default_factory=_default_avatar)
    stats_file: Path | None = None
    stats_interval: Annotated[float, Field(gt=0.0, le=3600.0)] = 5.0
    close_timeout: Annotated[float, Field(gt=0.0, le=600.0)] = 5.0
    max_in_flight: Annotated[int, Field(ge=1, le=10_000_000)] = 100_000

    @model_validator(mode="after")
    def _separate_domains(self) -> RelayConfig:
        shared = set(self.input.listen + self.input.connect) & set(self.avatar.listen + self.avatar.connect)
        if shared:
            raise ValueError(
                f"the input and avatar domains share endpoint(s) {sorted(shared)}: they would be one "
                "domain and the relay would forward its own output"
            )
        return self
