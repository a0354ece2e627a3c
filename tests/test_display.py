"""The predictive display: its routes on a real input station, and the page in headless Chromium.

The browser is Debian's ``chromium``, driven over its DevTools protocol (a WebSocket, with the
``websockets`` package's synchronous client): no driver binary to keep in step with the browser and no
browser download. ``scripts/ensure-chromium.sh`` installs it when it is missing (as root with apt-get);
without it the browser test skips, which under ``CI=true`` is a failure (``tests/conftest.py``).

The screenshot goes to ``out/test-artifacts/display.png`` (or ``$MMT_TEST_ARTIFACTS``); its path is
printed in the test summary.
"""

from __future__ import annotations

import base64
import contextlib
import json
import os
import re
import shutil
import subprocess
import tempfile
import threading
import time
import urllib.request
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from common.zenoh_config import ZenohSettings, free_loopback_endpoint
from input_station.config import InputConfig, InputHttp
from input_station.daemon import InputDaemon
from input_station.device import DeviceClient
from input_station.scenario import RunOptions, Stack

ROOT = Path(__file__).resolve().parents[1]
CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
)


# ---------------------------------------------------------------------------------------------- routes
@pytest.fixture(scope="module")
def station(
    tmp_path_factory: pytest.TempPathFactory, free_port: Callable[[], int]
) -> Iterator[tuple[InputDaemon, str]]:
    """A real input station (no avatar behind it) with the device stream, HTTP on a free port."""
    port = free_port()
    config = InputConfig(
        store=tmp_path_factory.mktemp("display") / "input.sqlite",
        zenoh=ZenohSettings(listen=[free_loopback_endpoint()]),
        http=InputHttp(port=port, token="t0ken"),
    )
    with InputDaemon(config) as daemon:
        yield daemon, f"http://127.0.0.1:{port}"


def test_the_page_and_its_assets_are_served(station: tuple[InputDaemon, str]) -> None:
    _, url = station
    page = httpx.get(f"{url}/")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert 'id="local-canvas"' in page.text and 'id="remote-canvas"' in page.text
    js = httpx.get(f"{url}/static/display.js")
    assert js.status_code == 200 and "EventSource" in js.text
    assert httpx.get(f"{url}/static/display.css").status_code == 200
    assert httpx.get(f"{url}/static/secret.py").status_code == 404
    assert httpx.get(f"{url}/static/..%2Fdaemon.py").status_code == 404


def test_the_state_shows_the_device_the_reported_world_and_jobs(station: tuple[InputDaemon, str]) -> None:
    daemon, url = station
    assert daemon.config.zenoh.listen
    with DeviceClient.connect(daemon.config.zenoh.listen[0]) as client:
        client.wait_ready([-0.25, -0.15, 0.30, 0.0, 0.0, 0.0])
        seq = client.send([-0.25, -0.15, 0.0, 0.0, 0.0, 0.0], 0.0)  # fingertips into the table
        deadline = time.monotonic() + 10
        while (fb := client.latest) is None or fb.seq < seq:
            assert time.monotonic() < deadline
            time.sleep(0.005)
    httpx.post(
        f"{url}/demonstrations",
        json={"object": "box", "scripted": {}},
        headers={"Authorization": "Bearer t0ken"},
    ).raise_for_status()
    state = httpx.get(f"{url}/display/state").json()
    local = state["local"]
    assert local["device"]["contact"] and local["device"]["force"][2] > 0
    hand = [g for g in local["geoms"] if g["part"] == "hand"]
    assert hand and min(g["pos"][2] for g in hand) > -0.01  # the virtual hand stays above the table
    assert {g["part"] for g in state["remote"]["geoms"]} >= {"table", "box", "cylinder"}
    assert state["remote"]["world_seq"] is None and state["remote"]["report_age_s"] is None
    (job,) = state["jobs"]
    assert job["state"] == "sent" and job["object_kind"] == "box" and job["source"] == "scripted"
    assert state["link"]["reachable"] is False  # no avatar behind this station


def test_the_event_stream_sends_snapshots(station: tuple[InputDaemon, str]) -> None:
    _, url = station
    with httpx.stream("GET", f"{url}/display/events", params={"hz": 20}, timeout=10) as resp:
        assert resp.headers["content-type"].startswith("text/event-stream")
        events = []
        for line in resp.iter_lines():
            if line.startswith("data: "):
                events.append(json.loads(line[6:]))
            if len(events) == 2:
                break
    assert events[1]["t"] > events[0]["t"] and "jobs" in events[1]
    assert httpx.get(f"{url}/display/events", params={"hz": 99}).status_code == 422


# ---------------------------------------------------------------------------------------------- browser
def _find_chromium() -> str | None:
    for name in (os.environ.get("MMT_CHROMIUM"), "chromium", "chromium-browser", "google-chrome"):
        if name and (path := shutil.which(name)):
            return path
    return None


@pytest.fixture(scope="session")
def chromium() -> str:
    """Debian's Chromium, installed by ``scripts/ensure-chromium.sh`` if it is missing."""
    path = _find_chromium()
    if path is None:
        subprocess.run(["bash", str(ROOT / "scripts" / "ensure-chromium.sh")], check=False, timeout=900)
        path = _find_chromium()
    if path is None:
        pytest.skip("chromium is not installed and could not be (scripts/ensure-chromium.sh)")
    return path


class Browser:
    """Headless Chromium driven over the DevTools protocol (one page)."""

    def __init__(self, binary: str, profile: Path, size: tuple[int, int] = (1320, 1060)) -> None:
        from websockets.sync.client import connect

        self.proc = subprocess.Popen(
            [
                binary,
                *CHROMIUM_FLAGS,
                f"--user-data-dir={profile}",
                "--remote-debugging-address=127.0.0.1",
                "--remote-debugging-port=0",
                f"--window-size={size[0]},{size[1]}",
                "about:blank",
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        port = self._devtools_port()
        pages = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10).read())
        target = next(p for p in pages if p["type"] == "page")
        self._exit = contextlib.ExitStack()
        self.ws = self._exit.enter_context(connect(target["webSocketDebuggerUrl"], max_size=None))
        self.events: list[dict[str, Any]] = []
        self._id = 0
        self.call("Runtime.enable")
        self.call("Page.enable")

    def _devtools_port(self) -> int:
        assert self.proc.stderr is not None
        lines = []
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            line = self.proc.stderr.readline()
            if not line and self.proc.poll() is not None:
                break
            lines.append(line)
            m = re.search(r"DevTools listening on ws://127\.0\.0\.1:(\d+)/", line)
            if m:
                threading.Thread(target=self.proc.stderr.read, daemon=True).start()  # keep the pipe drained
                return int(m.group(1))
        raise RuntimeError("Chromium did not start its DevTools endpoint:\n" + "".join(lines[-20:]))

    def call(self, method: str, **params: Any) -> dict[str, Any]:
        self._id += 1
        mid = self._id
        self.ws.send(json.dumps({"id": mid, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv(timeout=30))
            if msg.get("id") == mid:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})
            self.events.append(msg)

    def js(self, expression: str) -> Any:
        result = self.call("Runtime.evaluate", expression=expression, returnByValue=True)
        if "exceptionDetails" in result:
            raise RuntimeError(f"{expression}: {result['exceptionDetails']}")
        return result["result"].get("value")

    def wait_for(self, expression: str, what: str, timeout: float = 60.0) -> Any:
        """Poll ``expression`` until it is truthy (an exception counts as not yet: the page may be
        loading); its value."""
        deadline = time.monotonic() + timeout
        error: Exception | None = None
        while time.monotonic() < deadline:
            try:
                value = self.js(expression)
            except RuntimeError as exc:
                error, value = exc, None
            if value:
                return value
            time.sleep(0.05)
        raise AssertionError(f"the page never showed {what} ({expression}; last error: {error})")

    def exceptions(self) -> list[dict[str, Any]]:
        return [e for e in self.events if e.get("method") == "Runtime.exceptionThrown"]

    def screenshot(self, path: Path) -> Path:
        data = base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
        return path

    def close(self) -> None:
        try:
            self._exit.close()
        finally:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)


def _artifacts() -> Path:
    return Path(os.environ.get("MMT_TEST_ARTIFACTS") or ROOT / "out" / "test-artifacts")


def _painted(browser: Browser, canvas: str) -> int:
    """How many of a canvas's pixels show something (not the empty background, rgb 13 15 18)."""
    return int(
        browser.js(
            f"""(() => {{
            const c = document.getElementById({canvas!r}), d = c.getContext('2d')
              .getImageData(0, 0, c.width, c.height).data;
            let n = 0;
            for (let i = 0; i < d.length; i += 4) if (d[i] !== 13 || d[i + 1] !== 15 || d[i + 2] !== 18) n++;
            return n; }})()"""
        )
    )


def test_the_page_follows_a_running_job_through_the_moon_link(
    chromium: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The real daemons on the ``moon`` link (1.3 s each way): the page loads, shows the link up, the
    device's contact, the world as reported 1.3 s late, and a job going from its first state to
    ``succeeded``; a screenshot is saved."""
    opts = RunOptions("moon", workers=0, quiet=True, avatar_extra={"pipeline": {"world_interval": 1.0}})
    with Stack(opts) as stack:
        assert stack.layout is not None
        browser = Browser(chromium, Path(tempfile.mkdtemp(dir=tmp_path)))
        try:
            browser.call("Page.navigate", url=f"{stack.input_url}/")
            browser.wait_for("document.body.dataset.connected === 'true'", "the event stream")
            browser.wait_for("document.getElementById('link').dataset.reachable === 'true'", "the link up")
            browser.wait_for("document.getElementById('world-age').dataset.age", "a world report's age")

            with DeviceClient.connect(stack.layout.input_endpoint) as client:
                client.wait_ready([0.0, 0.20, 0.06, 0.0, 0.0, 0.0])
                for _ in range(20):  # the thumb pressed against the box's +y side
                    client.send([0.0, 0.095, 0.045, 0.0, 0.0, 0.0], 0.0)
                    time.sleep(0.005)
            browser.wait_for("/in contact/.test(document.getElementById('device').textContent)", "contact")

            job_id = stack.submit("box")["job_id"]
            row = f"document.querySelector('tr[data-job-id=\"{job_id}\"]')"
            first = browser.wait_for(f"{row} && {row}.dataset.state", "the new job")
            browser.wait_for(f"{row} && {row}.dataset.state === 'succeeded'", "the job succeed", 120)
            history = browser.js(f"{row}.dataset.history").split()
            assert first != "succeeded" and history[0] == first and history[-1] == "succeeded", history
            assert len(history) >= 2
            assert "→ succeeded" in browser.js(f"{row}.querySelector('.history').textContent")
            age = float(browser.js("document.getElementById('world-age').dataset.age"))
            assert age > 1.0  # the report is at least one moon delay old when it arrives
            assert "p99" in browser.js("document.getElementById('haptics').textContent")
            assert _painted(browser, "local-canvas") > 50_000 and _painted(browser, "remote-canvas") > 50_000
            shot = browser.screenshot(_artifacts() / "display.png")
            assert browser.exceptions() == []
        finally:
            browser.close()
    assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and shot.stat().st_size > 20_000
    with capsys.disabled():  # shown in every run, not only on failure
        print(f"\ndisplay screenshot: {shot}")
