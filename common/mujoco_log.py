"""Where MuJoCo writes its warnings log (``MUJOCO_LOG.TXT``): the daemon's state folder, not its cwd.

MuJoCo appends every warning (an unstable simulation, a huge value in ``qpos``) to ``MUJOCO_LOG.TXT`` in
the process's working directory unless told otherwise. A daemon started by hand would leave that file
wherever the operator happened to stand, and a daemon under systemd may not be allowed to write there at
all. :func:`route_log` points MuJoCo's log file (``mujoco.MjLogConfig``) at a path and records it in the
environment variable :data:`ENV`, so processes the daemon spawns (farm workers, the render child, a
local Ray instance) inherit it; :mod:`common.scene`, which every process that simulates imports, applies
the variable at import.
"""

from __future__ import annotations

import os
from pathlib import Path

import mujoco

ENV = "MMT_MUJOCO_LOG"
LOG_NAME = "MUJOCO_LOG.TXT"


def route_log(path: str | Path | None = None) -> Path | None:
    """Send MuJoCo's log to ``path`` (and tell child processes through :data:`ENV`); with ``None``, to
    what :data:`ENV` says, if anything. Returns the log's path, or ``None`` when MuJoCo keeps its default
    (the working directory)."""
    if path is not None:
        target = Path(path)
        target.parent.mkdir(parents=True, exist_ok=True)
        os.environ[ENV] = str(target)
    value = os.environ.get(ENV)
    if not value:
        return None
    config = mujoco.MjLogConfig.get()
    config.logfile = value
    config.set()
    return Path(value)


def current_log() -> str:
    """The file MuJoCo writes its warnings to now."""
    return str(mujoco.MjLogConfig.get().logfile)


def reset_log() -> None:
    """Back to MuJoCo's default (``MUJOCO_LOG.TXT`` in the working directory), for this process and the
    ones it starts from now on."""
    os.environ.pop(ENV, None)
    config = mujoco.MjLogConfig.get()
    config.logfile = LOG_NAME
    config.set()
