"""The input station's settings: one TOML file, validated at start-up, every field with a safe default.

::

    site = "input"
    store = "input.sqlite"             # the job book (SQLite, WAL)
    expected_delay = 1.3               # one-way delay to the remote site, seconds (timeouts derive from it)
    n_basis = 50                       # DMP basis functions per dimension

    [zenoh]                            # this site's Zenoh domain (common.zenoh_config.ZenohSettings)
    listen = ["tcp/127.0.0.1:7461"]

    [http]
    host = "127.0.0.1"
    port = 8460
    token = ""                         # bearer token for uploads and cancels ("": one is generated per run)

    [task]                             # default task settings of new jobs (common.messages.TaskSettings)
    learner = "pi2"

    [device]                           # the haptic device stream (DeviceSettings)
    stiffness = 2000.0                 # N/m; damping = 5.0 N·s/m, max_force = 12.0 N, record_rate = 100.0 Hz
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

from common.messages import TaskSettings
from common.service import HttpSettings
from common.zenoh_config import INPUT_ENDPOINT, ZenohSettings


def _default_zenoh() -> ZenohSettings:
    return ZenohSettings(listen=[INPUT_ENDPOINT])


class InputHttp(HttpSettings):
    port: Annotated[int, Field(ge=0, le=65535)] = 8460


class DeviceSettings(BaseModel):
    """The haptic device stream (``input_station.device``, ``input_station.haptics``): local keys only.

    ``stiffness`` (N/m), ``damping`` (N·s/m) and ``max_force`` (N) shape the contact force; recordings
    from the stream are resampled at ``record_rate`` Hz and dropped past ``max_record_s``;
    ``switch_interval`` (s) caps the interpreter's thread switch interval so the rendering thread gets the
    GIL quickly (``sys.setswitchinterval``, process-wide). ``process`` runs the haptic loop in a process
    of its own (:mod:`input_station.haptic_process`: it then shares no interpreter lock with the station's
    API, console and recorder). ``realtime_priority`` (1–99) puts that process under the kernel's
    round-robin real-time scheduler (``SCHED_RR``) at that priority, so on a busy machine a pose that
    arrives does not wait behind every other runnable process for a CPU (the tail measured by
    ``bench/haptics.py``); 0 leaves it to the ordinary scheduler. It needs ``CAP_SYS_NICE`` (root) or an
    ``rtprio`` limit; without either the loop runs at ordinary priority and says so in its health and log.
    The kernel still keeps 5 % of every second for ordinary processes (``sched_rt_runtime_us``).
    ``stream_rate`` (Hz) is the rate of the station's own device, the operator
    console: it streams the operator's pose at this rate, as a hardware driver does, whatever the
    browser's frame rate.
    """

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    enabled: bool = True
    stiffness: Annotated[float, Field(gt=0.0, le=20_000.0)] = 2000.0
    damping: Annotated[float, Field(ge=0.0, le=200.0)] = 5.0
    max_force: Annotated[float, Field(gt=0.0, le=100.0)] = 12.0
    record_rate: Annotated[float, Field(ge=10.0, le=1000.0)] = 100.0
    max_record_s: Annotated[float, Field(gt=0.0, le=3600.0)] = 300.0
    switch_interval: Annotated[float, Field(ge=0.0, le=0.005)] = 0.0005
    process: bool = True
    realtime_priority: Annotated[int, Field(ge=0, le=99)] = 10
    stream_rate: Annotated[float, Field(ge=10.0, le=1000.0)] = 1000.0


class InputConfig(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    site: Annotated[str, Field(pattern=r"^[a-z][a-z0-9_\-]{0,31}$")] = "input"
    store: Path = Path("input.sqlite")
    expected_delay: Annotated[float, Field(ge=0.0, le=86_400.0)] = 0.001
    n_basis: Annotated[int, Field(ge=1, le=500)] = 50
    max_message_size: Annotated[int, Field(ge=1024, le=16 * 1024 * 1024)] = 64 * 1024
    log_level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"
    zenoh: ZenohSettings = Field(default_factory=_default_zenoh)
    http: InputHttp = Field(default_factory=InputHttp)
    task: TaskSettings = Field(default_factory=TaskSettings)
    device: DeviceSettings = Field(default_factory=DeviceSettings)
