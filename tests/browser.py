"""Headless Chromium driven over its DevTools protocol, with a person's keyboard and mouse: the operator
console's browser test (``tests/test_console.py``) and its latency benchmark (``bench/console.py``).

The browser is Debian's ``chromium`` (``scripts/ensure-chromium.sh`` installs it), spoken to over a
WebSocket with the ``websockets`` package's synchronous client: no driver binary to keep in step with the
browser and no browser download. Its WebGL is drawn by Chromium's own software renderer (SwiftShader).
"""

from __future__ import annotations

import base64
import contextlib
import json
import os
import re
import shutil
import subprocess
import threading
import time
import urllib.request
from pathlib import Path
from typing import Any

CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-background-timer-throttling",
    "--disable-renderer-backgrounding",
    "--disable-component-update",
    "--disable-sync",
)


def find_chromium() -> str | None:
    for name in (os.environ.get("MMT_CHROMIUM"), "chromium", "chromium-browser", "google-chrome"):
        if name and (path := shutil.which(name)):
            return path
    return None


KEYS = {  # code → (key, Windows virtual key code)
    **{f"Key{c}": (c.lower(), ord(c)) for c in "ABCDEFGHIJKLMNOPQRSTUVWXYZ"},
    "Space": (" ", 32),
    "ShiftLeft": ("Shift", 16),
}


class Browser:
    """Headless Chromium driven over the DevTools protocol (one page), with a person's input."""

    def __init__(self, binary: str, profile: Path, size: tuple[int, int] = (1400, 1000)) -> None:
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
        self.shift = False
        self.call("Runtime.enable")
        self.call("Page.enable")

    def _devtools_port(self) -> int:
        assert self.proc.stderr is not None
        lines = []
        deadline = time.monotonic() + 60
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
            msg = json.loads(self.ws.recv(timeout=60))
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
        """Poll ``expression`` until it is truthy (an exception counts as not yet); its value."""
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

    # ------------------------------------------------------------------ a person's input
    def key(self, code: str, down: bool) -> None:
        key, vk = KEYS[code]
        if code == "ShiftLeft":
            self.shift = down
        self.call(
            "Input.dispatchKeyEvent",
            type="keyDown" if down else "keyUp",
            code=code,
            key=key.upper() if self.shift and len(key) == 1 and key != " " else key,
            windowsVirtualKeyCode=vk,
            modifiers=8 if self.shift else 0,
        )

    def hold(self, code: str, seconds: float, *, slow: bool = False) -> None:
        """Press ``code`` (with Shift when ``slow``), keep it down ``seconds``, release it."""
        if slow:
            self.key("ShiftLeft", True)
        self.key(code, True)
        time.sleep(seconds)
        self.key(code, False)
        if slow:
            self.key("ShiftLeft", False)

    def click(self, selector: str) -> None:
        """A left click in the middle of the element (as a mouse would: moved there, pressed, released)."""
        box = self.js(
            f"(() => {{ const r = document.querySelector({selector!r}).getBoundingClientRect();"
            " return [r.x + r.width / 2, r.y + r.height / 2]; })()"
        )
        x, y = float(box[0]), float(box[1])
        self.call("Input.dispatchMouseEvent", type="mouseMoved", x=x, y=y)
        for kind in ("mousePressed", "mouseReleased"):
            self.call("Input.dispatchMouseEvent", type=kind, x=x, y=y, button="left", clickCount=1)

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
