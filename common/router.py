"""``python -m common.router --config FILE``: a Zenoh router from a JSON5 config file.

No ``zenohd`` binary is needed: a Python process that opens a session in ``mode: "router"`` is a full
Zenoh router (DESIGN §6). This is what each site's router runs in a deployment (``deploy/zenoh/*.json5``,
``deploy/systemd/mmt-*-router.service``). It stops like the daemons do: SIGINT or SIGTERM closes the
session (within ``--close-timeout`` seconds) and exits 0; a second signal exits at once. Exit codes:
2 for a config Zenoh refuses or one that is not a router, 1 if the session cannot be opened.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import threading
from collections.abc import Sequence
from pathlib import Path

import zenoh

from common.service import configure_logging, install_signal_handlers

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


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="mmt-router", description="Run a Zenoh router from a JSON5 file.")
    parser.add_argument("--config", type=Path, required=True, help="Zenoh config (JSON5), mode router")
    parser.add_argument("--log-level", default="INFO", help="DEBUG, INFO, WARNING or ERROR")
    parser.add_argument("--close-timeout", type=float, default=5.0, help="seconds to wait for the close")
    args = parser.parse_args(argv)
    try:
        config = load_router_config(args.config)
    except ValueError as exc:
        print(f"mmt-router: {exc}", file=sys.stderr)
        return 2
    configure_logging(args.log_level)
    stop = threading.Event()
    install_signal_handlers(stop)
    try:
        session = zenoh.open(config)
    except zenoh.ZError as exc:
        log.error("cannot open the router session: %s", exc)
        return 1
    listen = json.loads(config.get_json("listen/endpoints"))
    connect = json.loads(config.get_json("connect/endpoints"))
    log.info("router %s up; listen %s, connect %s", session.zid(), listen, connect)
    stop.wait()
    closer = threading.Thread(target=session.close, name="zenoh-close", daemon=True)
    closer.start()
    closer.join(args.close_timeout)
    if closer.is_alive():
        log.warning("the router session did not close within %.1f s; leaving it", args.close_timeout)
    return 0


if __name__ == "__main__":
    sys.exit(main())
