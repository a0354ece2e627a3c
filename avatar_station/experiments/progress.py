"""A progress bar on stderr for sweeps: runs done of all, elapsed, an estimate of what is left, the last run.

On a terminal it redraws one line; otherwise (a log file, CI) it prints one line per finished run. The
estimate is the mean wall time of the runs done in this invocation times the runs left (runs resumed from
an earlier invocation count as done but not in the mean). No dependency: a few lines are enough here.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO

WIDTH = 24


def _clock(seconds: float) -> str:
    s = max(round(seconds), 0)
    h, rem = divmod(s, 3600)
    m, s = divmod(rem, 60)
    return f"{h}h{m:02d}m" if h else f"{m}m{s:02d}s"


class ProgressBar:
    """``start(total, done)``, then ``advance(...)`` per finished run, then ``finish()``."""

    def __init__(self, title: str, stream: TextIO | None = None, *, enabled: bool = True) -> None:
        self.title = title
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.total = 0
        self.done = 0
        self.resumed = 0
        self.run_time = 0.0
        self.started = time.monotonic()

    def start(self, total: int, done: int = 0) -> None:
        self.total, self.done, self.resumed = total, done, done
        self.started = time.monotonic()
        if self.enabled:
            resumed = f" ({done} already in results.csv)" if done else ""
            self._write(f"[{self.title}] {total} runs{resumed}", newline=True)

    def advance(self, label: str, outcome: str, seconds: float) -> None:
        self.done += 1
        self.run_time += seconds
        if self.enabled:
            self._write(self.line(label, outcome), newline=not self.tty)

    def line(self, label: str, outcome: str) -> str:
        frac = self.done / self.total if self.total else 1.0
        filled = round(WIDTH * frac)
        bar = "#" * filled + "-" * (WIDTH - filled)
        elapsed = time.monotonic() - self.started
        ran = self.done - self.resumed
        left = (self.total - self.done) * (elapsed / ran) if ran else 0.0
        return (
            f"[{self.title}] {bar} {self.done}/{self.total}  {_clock(elapsed)} elapsed, ~{_clock(left)} left"
            f"  | {label}: {outcome}"
        )

    def finish(self) -> None:
        if self.enabled:
            if self.tty:
                self._write("", newline=True)
            self._write(
                f"[{self.title}] done: {self.done - self.resumed} runs in "
                f"{_clock(time.monotonic() - self.started)}",
                newline=True,
            )

    def _write(self, text: str, *, newline: bool) -> None:
        if self.tty and not newline:
            self.stream.write("\r\x1b[2K" + text)
        else:
            self.stream.write(text + "\n")
        self.stream.flush()
