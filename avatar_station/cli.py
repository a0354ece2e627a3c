"""``avatar-station [--config F]``: the avatar daemon (``python -m avatar_station`` is the same).

Runs until SIGINT or SIGTERM (the first stops it cleanly, exit code 0; a second exits at once). A bad
config stops start-up with exit code 2 and a message naming the field; a thread the daemon cannot keep
running stops it with exit code 1 (``common.service.run_daemon``).
"""

from __future__ import annotations

from collections.abc import Sequence

from avatar_station.config import AvatarConfig
from common.service import Daemon, run_daemon, toml_settings


def _make(config: AvatarConfig) -> Daemon:
    from avatar_station.daemon import AvatarDaemon  # the heavy imports once the config is known good

    return AvatarDaemon(config)


def main(argv: Sequence[str] | None = None) -> int:
    return run_daemon(
        argv,
        prog="avatar-station",
        description="The avatar (remote) station daemon.",
        load=toml_settings(AvatarConfig),
        make=_make,
    )
