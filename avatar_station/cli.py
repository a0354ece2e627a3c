"""``avatar-station [--config F]``: the avatar daemon (``python -m avatar_station`` is the same).

Runs until SIGINT or SIGTERM (the first stops it cleanly, exit code 0; a second exits at once). A bad
config stops start-up with exit code 2 and a message naming the field.
"""

from __future__ import annotations

from collections.abc import Sequence

from avatar_station.config import AvatarConfig
from common.service import Daemon, run_daemon


def _make(config: AvatarConfig) -> Daemon:
    from avatar_station.daemon import AvatarDaemon  # the heavy imports once the config is known good

    return AvatarDaemon(config)


def main(argv: Sequence[str] | None = None) -> int:
    return run_daemon(
        argv,
        prog="avatar-station",
        description="The avatar (remote) station daemon.",
        config_model=AvatarConfig,
        make=_make,
    )
