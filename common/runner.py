"""The threads of a long-lived process: supervised, on timers, and closed within a time.

Nothing here knows what the process does. The station daemons (:mod:`common.station`), the netem relay and
the site router run on these parts so that they fail and stop the same way:

- :class:`Supervisor`: each thread runs its target until the process stops. A target that raises is
  logged and restarted after a short pause; one that keeps failing (``max_failures`` times within
  ``window`` seconds), dies of anything that is not an ``Exception``, or returns while the process is
  not stopping is given up on: the supervisor records why (:attr:`Supervisor.failure`) and sets the stop
  event, so that the daemon stops and says so (``common.service.run_daemon`` exits 1) instead of running
  on without it.
- :class:`Timers`: the duties that recur (heartbeats, re-sends, a stats file) on one thread.
- :func:`close_within`: a close that may block (a Zenoh session over a dead link can take about 10 s) run
  in a helper thread and waited for at most so long: the process is about to exit anyway.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

log = logging.getLogger(__name__)


def close_within(close: Callable[[], object], timeout: float, what: str) -> bool:
    """Run ``close`` in a daemon thread and wait at most ``timeout`` seconds for it. True if it finished
    (an exception in it is logged, not raised: closing is best effort); False, with a warning naming
    ``what``, if it is still running."""
    done = threading.Event()

    def run() -> None:
        try:
            close()
        except Exception:
            log.exception("closing %s failed", what)
        finally:
            done.set()

    threading.Thread(target=run, name=f"close-{what}", daemon=True).start()
    if done.wait(timeout):
        return True
    log.warning("%s did not close within %.1f s; leaving it", what, timeout)
    return False


@dataclass
class _Slot:
    name: str
    target: Callable[[], None]
    thread: threading.Thread | None = None
    restarts: int = 0
    last_error: str | None = None
    failed_at: deque[float] = field(default_factory=deque)


class Supervisor:
    """The threads of one daemon, all stopped by ``stop`` (see the module docstring for the policy).

    ``owner`` names the daemon in log lines; ``clock`` (monotonic seconds) is injectable for tests.
    """

    def __init__(
        self,
        stop: threading.Event,
        *,
        owner: str = "daemon",
        restart_delay: float = 0.5,
        max_failures: int = 5,
        window: float = 60.0,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if max_failures < 1 or restart_delay < 0 or window <= 0:
            raise ValueError("max_failures must be >= 1, restart_delay >= 0 and window > 0")
        self.stop = stop
        self.owner = owner
        self.restart_delay = restart_delay
        self.max_failures = max_failures
        self.window = window
        self._clock = clock
        self._slots: list[_Slot] = []
        self._lock = threading.Lock()
        self._failure: str | None = None

    def spawn(self, name: str, target: Callable[[], None]) -> None:
        """Start a daemon thread ``name`` running ``target`` under supervision."""
        slot = _Slot(name, target)
        slot.thread = threading.Thread(target=self._run, args=(slot,), name=name, daemon=True)
        with self._lock:
            self._slots.append(slot)
        slot.thread.start()

    @property
    def failure(self) -> str | None:
        """Why the supervisor gave up on a thread (and set the stop event), or None."""
        return self._failure

    def snapshot(self) -> dict[str, dict[str, Any]]:
        """Each thread: alive, restarts so far, the last error (for ``/health``)."""
        with self._lock:
            slots = list(self._slots)
        return {
            s.name: {
                "alive": s.thread is not None and s.thread.is_alive(),
                "restarts": s.restarts,
                "last_error": s.last_error,
            }
            for s in slots
        }

    def join(self, timeout: float) -> list[str]:
        """Wait at most ``timeout`` seconds in all for the threads to end; the names of those still running
        (logged)."""
        deadline = time.monotonic() + timeout
        with self._lock:
            slots = list(self._slots)
        for s in slots:
            if s.thread is not None:
                s.thread.join(max(0.0, deadline - time.monotonic()))
        alive = [s.name for s in slots if s.thread is not None and s.thread.is_alive()]
        if alive:
            log.warning("%s: thread(s) %s still running after %.1f s", self.owner, ", ".join(alive), timeout)
        return alive

    # ------------------------------------------------------------------ the policy
    def _run(self, slot: _Slot) -> None:
        while not self.stop.is_set():
            try:
                slot.target()
            except Exception as exc:
                slot.last_error = f"{type(exc).__name__}: {exc}"
                if self._too_many(slot):
                    log.exception("%s: the %s thread failed", self.owner, slot.name)
                    self._give_up(
                        f"the {slot.name} thread failed {len(slot.failed_at)} times within "
                        f"{self.window:.0f} s (last: {slot.last_error})"
                    )
                    return
                log.exception(
                    "%s: the %s thread failed; restarting it in %.1f s",
                    self.owner,
                    slot.name,
                    self.restart_delay,
                )
                slot.restarts += 1
                self.stop.wait(self.restart_delay)
            except BaseException as exc:
                slot.last_error = f"{type(exc).__name__}: {exc}"
                log.exception("%s: the %s thread died", self.owner, slot.name)
                self._give_up(f"the {slot.name} thread died ({slot.last_error})")
                return  # recorded and logged; re-raising would only print it again
            else:
                if not self.stop.is_set():
                    slot.last_error = "returned while the daemon was running"
                    self._give_up(f"the {slot.name} thread ended while the daemon was running")
                return

    def _too_many(self, slot: _Slot) -> bool:
        now = self._clock()
        slot.failed_at.append(now)
        while slot.failed_at and slot.failed_at[0] < now - self.window:
            slot.failed_at.popleft()
        return len(slot.failed_at) >= self.max_failures

    def _give_up(self, why: str) -> None:
        with self._lock:
            if self._failure is None:
                self._failure = why
        log.error("%s stops: %s", self.owner, why)
        self.stop.set()


@dataclass
class _Duty:
    interval: float
    run: Callable[[], None]
    at_once: bool


class Timers:
    """Duties that recur, run one after another on one thread by :meth:`run`.

    Every ``tick`` seconds each duty whose interval has passed since it last ran runs again (interval 0:
    every tick); a duty registered with ``at_once`` first runs at the first tick, otherwise one interval
    after the start. A duty that raises ends :meth:`run` (the supervisor logs and restarts it, and the
    intervals start over). ``clock`` is the daemon's.
    """

    def __init__(self, clock: Callable[[], float] = time.monotonic) -> None:
        self._clock = clock
        self._duties: list[_Duty] = []

    def every(self, interval: float, duty: Callable[[], None], *, at_once: bool = True) -> None:
        if interval < 0:
            raise ValueError(f"a timer interval must be >= 0, got {interval}")
        self._duties.append(_Duty(interval, duty, at_once))

    def __len__(self) -> int:
        return len(self._duties)

    def run(self, stop: threading.Event, tick: float) -> None:
        """Run the duties until ``stop`` is set."""
        now = self._clock()
        due = [now if d.at_once else now + d.interval for d in self._duties]
        while not stop.wait(tick):
            now = self._clock()
            for i, d in enumerate(self._duties):
                if now >= due[i]:
                    d.run()
                    due[i] = now + d.interval
