"""A daemon with no work of its own, run by ``tests/test_runner.py`` as ``python -m tests.daemon_toy``.

It exercises the shared process life (``common.service.run_daemon``: signals, exit codes) and the thread
supervisor (``common.runner.Supervisor``) in a real child process with real signals; the stations, the
relay and the router use the same two. ``--mode ok`` runs until signalled; ``failing`` runs one thread
that always raises; ``stuck`` blocks in :meth:`Toy.close` (so that a second signal must force the exit).
``ready`` and ``closing`` files in ``--folder`` mark the moments the test waits for.
"""

from __future__ import annotations

import argparse
import sys
import threading
from dataclasses import dataclass
from pathlib import Path

from common.runner import Supervisor
from common.service import run_daemon


@dataclass(frozen=True)
class ToySettings:
    folder: Path
    mode: str


class Toy:
    def __init__(self, settings: ToySettings) -> None:
        self.settings = settings
        self._stop = threading.Event()
        self._supervisor = Supervisor(self._stop, owner="toy", restart_delay=0.01, max_failures=3)

    def start(self) -> Toy:
        if self.settings.mode == "failing":
            self._supervisor.spawn("worker", self._broken)
        (self.settings.folder / "ready").touch()
        return self

    def _broken(self) -> None:
        raise RuntimeError("broken on purpose")

    @property
    def failure(self) -> str | None:
        return self._supervisor.failure

    def close(self) -> None:
        (self.settings.folder / "closing").touch()
        if self.settings.mode == "stuck":
            threading.Event().wait()
        self._stop.set()
        self._supervisor.join(5.0)


def _arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--folder", type=Path, required=True)
    parser.add_argument("--mode", choices=["ok", "failing", "stuck"], default="ok")


def _load(args: argparse.Namespace) -> ToySettings:
    if not args.folder.is_dir():
        raise ValueError(f"--folder {args.folder}: not a folder")
    return ToySettings(args.folder, args.mode)


if __name__ == "__main__":
    sys.exit(
        run_daemon(
            None, prog="toy", description="A daemon for tests.", load=_load, make=Toy, arguments=_arguments
        )
    )
