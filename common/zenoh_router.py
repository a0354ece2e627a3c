"""``python -m common.zenoh_router --config FILE``: a Zenoh router from a JSON5 config file.

No ``zenohd`` binary is needed: a Python process that opens a session in ``mode: "router"`` is a full
Zenoh router (docs/architecture.md#constraints-the-code-is-built-around). This is what each site's router runs
in a deployment (``deploy/zenoh/*.json5``,
``deploy/systemd/mmt-*-router.service``). It runs like the daemons do (``common.service.run_daemon``):
SIGINT or SIGTERM closes the session (within ``--close-timeout`` seconds) and exits 0; a second signal
exits at once. Exit codes: 2 for a config Zenoh refuses or one that is not a router, 1 if the session
cannot be opened.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import zenoh

from common.runner import close_within
from common.service import run_daemon

log = logging.getLogger("mmt.router")


def load_router_config(path: Path) -> zenoh.Config:
    """The JSON5 file as a ``zenoh.Config``; ``ValueError`` if Zenoh refuses it or it is not a router."""
    try:
        config = zenoh.Config.from_file(str(path))
    except (zenoh.ZError, OSError) as exc:
        raise ValueError(f"{path}: not a usable Zenoh config: {exc}") from None
    mode = json.loads(config.get_json("mode"))
    if mode != "router":
        raise ValueError(f'{path}: mode is {mode!r}; a site router needs mode: "router"')
    return config


@dataclass(frozen=True)
class RouterSettings:
    config: zenoh.Config
    close_timeout: float


class RouterDaemon:
    """The router session as a daemon: opened by :meth:`start`, closed within ``close_timeout``."""

    def __init__(self, settings: RouterSettings) -> None:
        self.config = settings.config
        self.close_timeout = settings.close_timeout
        self.session: zenoh.Session | None = None
        self.failure: str | None = None  # a router has no threads of its own to give up on

    def start(self) -> RouterDaemon:
        try:
            self.session = zenoh.open(self.config)
        except zenoh.ZError as exc:
            raise RuntimeError(f"cannot open the router session: {exc}") from None
        listen = json.loads(self.config.get_json("listen/endpoints"))
        connect = json.loads(self.config.get_json("connect/endpoints"))
        log.info("router %s up; listen %s, connect %s", self.session.zid(), listen, connect)
        return self

    def close(self) -> None:
        if self.session is not None:
            close_within(self.session.close, self.close_timeout, "the router session")
            self.session = None


def _arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--close-timeout", type=float, default=5.0, help="seconds to wait for the close")


def _load(args: argparse.Namespace) -> RouterSettings:
    return RouterSettings(load_router_config(args.config), args.close_timeout)


def main(argv: Sequence[str] | None = None) -> int:
    return run_daemon(
        argv,
        prog="mmt-router",
        description="Run a Zenoh router from a JSON5 file.",
        load=_load,
        make=RouterDaemon,
        arguments=_arguments,
        config_help="Zenoh config (JSON5), mode router",
        config_required=True,
    )


if __name__ == "__main__":
    sys.exit(main())
