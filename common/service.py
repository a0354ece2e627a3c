"""Running a long-lived process: logging, signals, and an HTTP server beside the work.

Nothing here knows what the process does; the station daemons and the relay share it so that they stop the
same way (DESIGN §3, STYLE "daemons"): SIGINT and SIGTERM set one shutdown event, a second signal forces
an immediate exit with ``128 + signum``. The HTTP server (uvicorn) runs in a thread of its own, so the
main thread keeps the signal handlers and the work never waits on a request.
"""

from __future__ import annotations

import logging
import os
import signal
import sys
import threading
import time
from typing import Any

import uvicorn

log = logging.getLogger(__name__)


def configure_logging(level: str = "INFO") -> None:
    """One format for every daemon, to stderr; Zenoh's own logs at ``error`` unless ``RUST_LOG`` says."""
    logging.basicConfig(
        level=level.upper(),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
        force=True,
    )
    try:
        import zenoh

        zenoh.init_log_from_env_or("error")
    except Exception:  # pragma: no cover - logging must never stop a daemon
        pass


def install_signal_handlers(stop: threading.Event) -> None:
    """SIGINT/SIGTERM set ``stop``; a second one exits at once with ``128 + signum``."""

    def handler(signum: int, _frame: object) -> None:
        if stop.is_set():
            os._exit(128 + signum)
        stop.set()

    signal.signal(signal.SIGINT, handler)
    signal.signal(signal.SIGTERM, handler)


class HttpServer:
    """A uvicorn server for an ASGI app, in a background thread. :meth:`start` returns once it listens
    (or raises if it could not bind); :meth:`stop` asks it to finish and joins the thread."""

    def __init__(self, app: Any, host: str, port: int, *, log_level: str = "warning") -> None:
        config = uvicorn.Config(
            app, host=host, port=port, log_level=log_level, lifespan="off", access_log=False
        )
        self._server = uvicorn.Server(config)
        self._thread = threading.Thread(target=self._run, name=f"http-{port}", daemon=True)
        self._error: BaseException | None = None
        self.host, self.port = host, port

    def _run(self) -> None:
        try:
            self._server.run()
        except BaseException as exc:  # uvicorn exits via SystemExit when it cannot bind
            self._error = exc

    def start(self, timeout: float = 15.0) -> HttpServer:
        self._thread.start()
        deadline = time.monotonic() + timeout
        while not self._server.started:
            if not self._thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError(
                    f"HTTP server could not start on {self.host}:{self.port}"
                    + (f": {self._error!r}" if self._error else "")
                )
            time.sleep(0.01)
        log.info("HTTP on http://%s:%d", self.host, self.port)
        return self

    def stop(self, timeout: float = 5.0) -> None:
        self._server.should_exit = True
        if self._thread.is_alive():
            self._thread.join(timeout)
