"""``input-station [--config F]``: the operator daemon (``python -m input_station`` is the same).

Runs until SIGINT or SIGTERM (the first stops it cleanly, exit code 0; a second exits at once). A bad
config stops start-up with exit code 2 and a message naming the field; a thread the daemon cannot keep
running stops it with exit code 1 (``common.service.run_daemon``).
"""

from __future__ import annotations

from collections.abc import Sequence

from common.service import Daemon, run_daemon, toml_settings
from input_station.config import InputConfig


def _make(config: InputConfig) -> Daemon:
    from input_station.daemon import InputDaemon  # the heavy imports once the config is known good

    return InputDaemon(config)


def main(argv: Sequence[str] | None = None) -> int:
    return run_daemon(
        argv,
        prog="input-station",
        description="The input (operator) station daemon.",
        load=toml_settings(InputConfig),
        make=_make,
    )
