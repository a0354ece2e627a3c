"""Fixtures shared by the test modules (pytest finds them by name; nothing here is imported)."""

from __future__ import annotations

import itertools
import os
import re
import subprocess
import sys
from collections.abc import Callable, Generator, Iterator
from pathlib import Path
from typing import Any, Literal

import pytest

from common.zenoh_config import free_loopback_endpoint
from input_station.scenario import RunOptions, Stack, dump_toml, http_json, log_tail, stop_process, wait_until

# =========================================================================================================
# Daemons on loopback: free ports, station configs, daemons as subprocesses, waiting for HTTP, a lan stack.
# This block is one piece; other shared fixtures and hooks go outside it.
# =========================================================================================================
ROOT = Path(__file__).resolve().parents[1]
STATION_MODULES = {"avatar": "avatar_station", "input": "input_station"}


@pytest.fixture(scope="session")
def free_port() -> Callable[[], int]:
    """A TCP port on 127.0.0.1 that is free right now (another process may still take it first)."""
    return lambda: int(free_loopback_endpoint().rsplit(":", 1)[1])


StationConfig = Callable[..., Path]


@pytest.fixture(scope="session")
def station_config() -> StationConfig:
    """``station_config(station, folder, **tables)``: a TOML config for the ``"avatar"`` or ``"input"``
    station alone on loopback, written to ``folder/<station>.toml``: its store in ``folder``, a 10 ms
    expected delay, Zenoh listening on a free loopback endpoint, no farm workers; each keyword (``http``,
    ``zenoh``, ``farm``, ...) adds to or replaces that part of the settings."""

    def write(station: Literal["avatar", "input"], folder: Path, **tables: Any) -> Path:
        settings: dict[str, Any] = {
            "store": folder / f"{station}.sqlite",
            "expected_delay": 0.01,
            "zenoh": {"listen": [free_loopback_endpoint()]},
        }
        if station == "avatar":
            settings["farm"] = {"workers": 0}
        for name, value in tables.items():
            if isinstance(value, dict) and isinstance(settings.get(name), dict):
                settings[name] = settings[name] | value
            else:
                settings[name] = value
        path = folder / f"{station}.toml"
        path.write_text(dump_toml(settings), encoding="utf-8")
        return path

    return write


class DaemonProcess:
    """One daemon as a child process (``python -m MODULE ARGS...``), stdout and stderr in :attr:`log`."""

    def __init__(self, module: str, args: tuple[str, ...], log: Path, cwd: Path) -> None:
        self.module = module
        self.log = log
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH")) if p)
        with open(log, "wb") as out:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", module, *args], stdout=out, stderr=subprocess.STDOUT, cwd=cwd, env=env
            )

    def alive(self) -> bool:
        return self.proc.poll() is None

    def text(self) -> str:
        """The whole log so far."""
        return self.log.read_text(errors="replace") if self.log.exists() else ""

    def tail(self, lines: int = 25) -> str:
        return f"{self.module} (exit {self.proc.poll()}), {self.log}:\n{log_tail(self.log, lines)}"

    def wait(self, timeout: float) -> int:
        """Its exit code once it has exited on its own (within ``timeout`` seconds)."""
        return self.proc.wait(timeout)

    def stop(self, timeout: float = 20.0) -> int:
        """SIGTERM, then SIGKILL after ``timeout`` seconds; the exit code."""
        return stop_process(self.proc, timeout)


class DaemonLauncher:
    """What the ``daemon_process`` fixture gives: call it to start a daemon; :meth:`station` for a station
    on a config file; everything it started is stopped at the end of the test."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.started: list[DaemonProcess] = []
        self._numbers = itertools.count()

    def __call__(
        self, module: str, *args: str, log: Path | None = None, cwd: Path | None = None
    ) -> DaemonProcess:
        """``python -m module args...``; its log by default in the test's folder, working directory the
        repository."""
        log = log or self.folder / f"{module.replace('.', '-')}-{next(self._numbers)}.log"
        process = DaemonProcess(module, args, log, cwd or ROOT)
        self.started.append(process)
        return process

    def station(self, station: Literal["avatar", "input"], config: Path) -> DaemonProcess:
        """The ``"avatar"`` or ``"input"`` station daemon on ``config``, its log beside it."""
        return self(
            STATION_MODULES[station],
            "--config",
            str(config),
            log=config.with_suffix(".log"),
            cwd=config.parent,
        )

    def stop_all(self) -> None:
        for process in self.started:
            process.stop()


@pytest.fixture
def daemon_process(tmp_path: Path) -> Iterator[DaemonLauncher]:
    """Start daemons as child processes (:class:`DaemonLauncher`); whatever still runs at the end of the
    test is stopped (SIGTERM, then SIGKILL)."""
    launcher = DaemonLauncher(tmp_path)
    try:
        yield launcher
    finally:
        launcher.stop_all()


@pytest.fixture(scope="session")
def wait_for_http() -> Callable[..., Any]:
    """``wait_for_http(url, timeout=90, process=None)``: GET ``url`` until it answers 200 and return its
    JSON; fails at once, with the log, if ``process`` (a :class:`DaemonProcess`) exits meanwhile."""

    def wait(url: str, timeout: float = 90.0, process: DaemonProcess | None = None) -> Any:
        def answer() -> Any:
            assert process is None or process.alive(), process.tail() if process else ""
            return http_json("GET", url, timeout=2)

        return wait_until(answer, timeout, f"HTTP on {url}", poll=0.05)

    return wait


@pytest.fixture(scope="module")
def lan_stack() -> Iterator[Stack]:
    """The avatar station, the input station and the relay (``lan``, no farm workers) as subprocesses,
    linked, one per test module; at the end each must have stopped cleanly (exit code 0)."""
    stack = Stack(RunOptions("lan", workers=0, quiet=True))
    try:
        with stack:
            yield stack
        assert stack.exit_codes == {"avatar": 0, "input": 0, "netem": 0}, stack.exit_codes
    finally:
        stack.cleanup()


# ================================================================================ end of the daemons block


# ------------------------------------------------------------------------------------- CI: no silent skips
# Under ``CI=true`` a skipped test is a failed one: everything the suite needs is installed by ``make
# install`` (pip extras, and scripts/ensure-*.sh: Mesa EGL, Chromium, iproute2, openssl, systemd-analyze),
# so a skip there means the setup or the host is broken and the promise that test checks went unchecked.
# Only what cannot exist on some hosts whatever is installed is allowed to skip (SKIP_ALLOWED, each with
# its reason). Every run ends with a skip summary naming each skip and whether it was allowed.
SKIP_ALLOWED: tuple[tuple[str, str], ...] = (
    (
        r"network namespaces need root",
        "test_two_hosts puts each site in its own network namespace; a CI runner that is not root cannot "
        "make one, and no package changes that",
    ),
    (
        r"cannot (make|link) network namespaces here",
        "a container without CAP_SYS_ADMIN (or without veth support in its kernel) cannot make or link "
        "network namespaces, even as root",
    ),
    (
        r"not every fuzz family ran in this session",
        "the fuzz budget check sums the other test_fuzz tests of the same process; it has nothing to "
        "check when only a selection of them ran (the whole suite always runs them all)",
    ),
)
"""(pattern matched against the skip reason, why no setup can avoid it)."""


def _ci() -> bool:
    return os.environ.get("CI", "").strip().lower() not in ("", "0", "false", "no")


def _skip_reason(report: pytest.TestReport | pytest.CollectReport) -> str:
    longrepr = report.longrepr
    if isinstance(longrepr, tuple) and len(longrepr) == 3:  # (path, line, "Skipped: reason")
        return str(longrepr[2]).removeprefix("Skipped: ")
    return str(longrepr)


def skip_allowed(reason: str) -> str | None:
    """Why a skip with ``reason`` is acceptable under CI (its SKIP_ALLOWED entry), or ``None``."""
    for pattern, why in SKIP_ALLOWED:
        if re.search(pattern, reason):
            return why
    return None


def _fail_skip_under_ci(report: pytest.TestReport | pytest.CollectReport) -> None:
    if not (_ci() and report.skipped) or getattr(report, "wasxfail", None) is not None:
        return
    reason = _skip_reason(report)
    if skip_allowed(reason) is not None:
        return
    report.outcome = "failed"
    report.longrepr = (
        f"skipped under CI=true: {reason}\n"
        "The setup (make install: pip extras and scripts/ensure-*.sh) installs everything the suite needs, "
        "so this skip means a broken setup or host; tests/conftest.py's SKIP_ALLOWED lists the only skips "
        "that are accepted in CI."
    )


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> Generator[None]:
    outcome = yield
    _fail_skip_under_ci(outcome.get_result())


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector: pytest.Collector) -> Generator[None]:
    outcome = yield
    _fail_skip_under_ci(outcome.get_result())


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter) -> None:
    """The skip summary: how many tests skipped, each with its reason and whether CI accepts it."""
    skipped = [r for r in terminalreporter.stats.get("skipped", []) if getattr(r, "wasxfail", None) is None]
    refused = [
        r
        for r in terminalreporter.stats.get("failed", []) + terminalreporter.stats.get("error", [])
        if str(getattr(r, "longrepr", "")).startswith("skipped under CI=true")
    ]
    terminalreporter.section("skip summary", sep="-")
    terminalreporter.write_line(
        f"{len(skipped)} skipped, {len(refused)} skips refused (CI={os.environ.get('CI', '')!r})"
    )
    for r in skipped:
        reason = _skip_reason(r)
        why = skip_allowed(reason)
        tag = "allowed in CI" if why is not None else "would fail in CI"
        terminalreporter.write_line(f"  SKIP [{tag}] {r.nodeid}: {reason}")
    for r in refused:
        terminalreporter.write_line(f"  FAIL [skip refused in CI] {r.nodeid}")


# ------------------------------------------------------------------------------------- end of the CI block
