"""Running a long-lived process: its command line, logging, signals, and an HTTP server beside the work.

Nothing here knows what the process does; the station daemons, the relay and the site router all run
through :func:`run_daemon`, so that they start, fail and stop the same way
(docs/architecture.md#processes-and-threads, docs/architecture.md#processes-and-threads):
SIGINT and SIGTERM set one shutdown event, a second signal forces an immediate exit with ``128 + signum``.
The HTTP server (uvicorn) runs in a thread of its own, so the main thread keeps the signal handlers and the
work never waits on a request. Threads, timers and closing within a time are :mod:`common.runner`.
"""

from __future__ import annotations

import argparse
import hmac
import ipaddress
import logging
import os
import secrets
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Annotated, Any, Protocol, TypeVar

import uvicorn
from fastapi import Header, HTTPException
from pydantic import BaseModel, ConfigDict, Field, model_validator

from common.settings import load_toml

log = logging.getLogger(__name__)
C = TypeVar("C")
M = TypeVar("M", bound=BaseModel)


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


class HttpSettings(BaseModel):
    """Where a daemon serves HTTP, and the bearer token of its state-changing endpoints.

    Loopback by default. A daemon refuses to start on any other address without a token: endpoints that
    change state must never be open to a network by accident. On loopback without a configured token the
    daemon makes one for the run (:func:`http_token`): every state-changing request needs a token, always.
    """

    model_config = ConfigDict(extra="forbid")

    host: str = "127.0.0.1"
    port: Annotated[int, Field(ge=0, le=65535)] = 0
    token: str = ""
    """Bearer token for endpoints that change state; empty: a fresh one is generated at each start
    (loopback only), logged and written to the daemon's state folder (:func:`http_token`)."""

    @model_validator(mode="after")
    def _exposure(self) -> HttpSettings:
        if not is_loopback(self.host) and not self.token:
            raise ValueError(
                f"http.host {self.host!r} is not a loopback address: set http.token so that state-changing "
                "endpoints are not open to the network"
            )
        return self


def http_token(settings: HttpSettings, token_file: Path) -> tuple[str, bool]:
    """The bearer token of a daemon's state-changing endpoints, and whether it was generated.

    The configured ``http.token`` if there is one. Otherwise (only possible on loopback) a random token for
    this run, written to ``token_file`` (mode 0600, for scripts: ``curl -H "Authorization: Bearer $(cat
    FILE)"``) and logged at start. Why not "no token on loopback": every local process and every web page
    the operator's browser opens can reach loopback, and a page can POST a multipart form to it; a token
    it cannot know stops that, while a person at the console reads it from the log or the file."""
    if settings.token:
        return settings.token, False
    token = secrets.token_urlsafe(24)
    token_file.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(token_file, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(token + "\n")
    os.chmod(token_file, 0o600)  # an existing file keeps its mode through O_CREAT
    log.warning(
        "no http.token configured: the token of this run is %s (also in %s); state-changing requests "
        "need 'Authorization: Bearer <token>'",
        token,
        token_file,
    )
    return token, True


def bearer_guard(token: str) -> Callable[[str | None], None]:
    """A FastAPI dependency refusing requests without ``Authorization: Bearer <token>`` (401) or with a
    wrong one (403); with no token configured every state-changing request is refused (403)."""

    def guard(authorization: Annotated[str | None, Header()] = None) -> None:
        if not token:
            raise HTTPException(403, "state-changing endpoints are disabled: no http.token is configured")
        if authorization is None or not authorization.startswith("Bearer "):
            raise HTTPException(401, "missing bearer token", headers={"WWW-Authenticate": "Bearer"})
        if not hmac.compare_digest(authorization.removeprefix("Bearer ").strip(), token):
            raise HTTPException(403, "wrong bearer token")

    return guard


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
    """SIGINT/SIGTERM set ``stop``; a second one exits at once with ``128 + signum`` (counted by signal,
    so a daemon that set ``stop`` itself can still be stopped cleanly by the first one)."""
    received = 0

    def handler(signum: int, _frame: object) -> None:
        nonlocal received
        received += 1
        if received > 1:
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


class Daemon(Protocol):
    """What :func:`run_daemon` runs: opened by :meth:`start`, undone by :meth:`close` (which bounds its own
    waits), and :attr:`failure` set when it stopped itself (a thread it could not keep running)."""

    def start(self) -> object: ...

    def close(self) -> None: ...

    @property
    def failure(self) -> str | None: ...


def toml_settings(model: type[M]) -> Callable[[argparse.Namespace], M]:
    """The usual way to read a daemon's settings: ``--config F`` as TOML into ``model``, or its defaults."""

    def load(args: argparse.Namespace) -> M:
        return load_toml(model, args.config) if args.config else model()

    return load


def run_daemon(
    argv: Sequence[str] | None,
    *,
    prog: str,
    description: str,
    load: Callable[[argparse.Namespace], C],
    make: Callable[[C], Daemon],
    arguments: Callable[[argparse.ArgumentParser], None] | None = None,
    config_help: str = "settings (TOML); defaults for everything not given",
    config_required: bool = False,
    poll: float = 0.2,
) -> int:
    """The whole life of a daemon.

    The command line is ``--config F``, ``--log-level LEVEL`` (else the settings' ``log_level``, else INFO)
    and whatever ``arguments`` adds; ``load`` turns it into settings (a :class:`SettingsError` or
    ``ValueError`` exits 2 with the message, which names the field). Then logging, the signal handlers,
    ``make``, ``start`` (exit 1 if it cannot), and the wait: until the first SIGINT/SIGTERM (exit 0 after
    :meth:`Daemon.close`), or until the daemon reports a :attr:`Daemon.failure` (looked at every ``poll``
    seconds; logged, closed, exit 1, so that a service manager restarts it).
    """
    parser = argparse.ArgumentParser(prog=prog, description=description)
    parser.add_argument("--config", type=Path, required=config_required, help=config_help)
    parser.add_argument("--log-level", help="DEBUG, INFO, WARNING or ERROR (default: the settings' or INFO)")
    if arguments is not None:
        arguments(parser)
    args = parser.parse_args(argv)
    try:
        config = load(args)
    except ValueError as exc:  # SettingsError is one
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    configure_logging(str(args.log_level or getattr(config, "log_level", "INFO")))
    stop = threading.Event()
    install_signal_handlers(stop)
    try:
        # opens the station's store: a store of a newer build, or one another daemon holds
        # (common.store_lock), is refused here
        daemon = make(config)
    except Exception as exc:
        log.error("%s could not start: %s", prog, exc)
        return 1
    try:
        daemon.start()
    except Exception as exc:
        log.error("%s could not start: %s", prog, exc)
        daemon.close()
        return 1
    try:
        while not stop.wait(poll) and daemon.failure is None:
            pass
    finally:
        daemon.close()
    if daemon.failure is not None:
        log.error("%s stopped itself: %s", prog, daemon.failure)
        return 1
    return 0
