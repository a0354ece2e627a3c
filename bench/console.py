"""The operator console's feedback latency: a key press in the page → the local model's answer drawn.

Run: ``python bench/console.py [--runs 3] [--inputs 200] [--link lan] [--json]``.

The three real daemons are started on loopback (``input_station.scenario.Stack``, no farm workers) and
headless Chromium (Debian's, ``scripts/ensure-chromium.sh``; WebGL in its software renderer) opens the
console at ``GET /`` with the station's token. Each run is a fresh page; after a warm-up, a person taps the
driving keys (D, A, W, S: about 80 ms down, 60–200 ms apart, in free space and never far from the start) so
that every key-down and key-up is one timed input. The page times each input itself
(``console.js``): from the event's own time stamp to the end of the first frame that draws the answer to
it (the virtual hand's bodies, the force, the touching fingers), and to the answer's arrival over the
device WebSocket. The answer's path is the page → WebSocket → the station's console device → the device
stream on Zenoh → the haptic loop (its own process) → back the same way.

Columns: ``drawn`` is input → answer drawn (p50, p90, p99, max); ``received`` is input → answer received (the
rest of ``drawn`` is waiting for the next frame and drawing it); ``frame`` is the time between two frames
(p50, p99), ``render`` the time the page's three.js render call takes (a moving average), ``px`` the page's
pixel ratio (it draws fewer pixels while drawing is slow): a headless browser without a GPU draws with the
CPU, so on a loaded machine its frames come slower than the 60 Hz a display gives. Target: ``drawn`` p99
within one frame at 60 Hz (16.7 ms). ``drawn`` ends when the frame's draw calls are made on the page's thread;
the compositor puts the picture on the screen after that (not measured: a headless browser has no screen). The
summary line gives the p99 of every run side by side, and how much of each run's median is the answer's trip
and how much the wait for a frame. ``--json`` prints one JSON object per page.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != ROOT / "bench"]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from input_station.scenario import RunOptions, Stack  # noqa: E402
from tests.browser import Browser, find_chromium  # noqa: E402

FRAME_60HZ_MS = 1000.0 / 60.0
TAPS = (("KeyD", "KeyA"), ("KeyW", "KeyS"))  # each pair taps there and back: the hand stays near its start


def run_page(browser: Browser, url: str, inputs: int, rng: random.Random) -> dict[str, Any]:
    """One page at ``url``: load, warm up, ``inputs`` timed key events; the page's own timings."""
    browser.call("Page.navigate", url=url)
    browser.wait_for("document.body.dataset.ready === 'true'", "the scene", 120)
    browser.wait_for("document.body.dataset.device === 'open'", "the device stream open", 120)
    browser.wait_for("document.getElementById('hand-pos').dataset.settled === 'true'", "the hand", 120)
    for code in ("KeyD", "KeyA") * 5:  # warm-up: the first answers pay for JIT, shader compiles, caches
        browser.hold(code, 0.05)
        time.sleep(0.1)
    time.sleep(0.5)
    browser.js("mmt.latencies = []; mmt.arrivals = []; mmt.frameGaps = []; mmt.pendingInputs = []")
    load = os.getloadavg()[0]
    taps = 0
    while 2 * taps < inputs:
        pair = TAPS[taps % 4 // 2]
        browser.hold(pair[taps % 2], 0.08)
        time.sleep(rng.uniform(0.06, 0.2))
        taps += 1
    browser.wait_for("mmt.pendingInputs.length === 0", "every input answered", 30)
    drawn = np.array(browser.js("mmt.latencies"), dtype=float)
    received = np.array(browser.js("mmt.arrivals"), dtype=float)
    gaps = np.array(browser.js("mmt.frameGaps"), dtype=float)
    errors = browser.js("mmt.errors")
    if errors or browser.exceptions():
        raise RuntimeError(f"the page reported errors: {errors} {browser.exceptions()}")

    def pct(a: np.ndarray, q: float) -> float | None:
        return float(np.percentile(a, q)) if a.size else None

    return {
        "load": load,
        "inputs": int(drawn.size),
        "drawn_p50_ms": pct(drawn, 50),
        "drawn_p90_ms": pct(drawn, 90),
        "drawn_p99_ms": pct(drawn, 99),
        "drawn_max_ms": float(drawn.max()) if drawn.size else None,
        "received_p50_ms": pct(received, 50),
        "received_p99_ms": pct(received, 99),
        "frame_p50_ms": pct(gaps, 50),
        "frame_p99_ms": pct(gaps, 99),
        "within_frame": float(np.mean(drawn <= FRAME_60HZ_MS)) if drawn.size else None,
        "pixel_ratio": browser.js("mmt.pixelRatio"),
        "render_ms": browser.js("mmt.renderMs"),
    }


def table(rows: list[dict[str, Any]]) -> str:
    def f(v: float | None, w: int = 7) -> str:
        return f"{'—':>{w}}" if v is None else f"{v:>{w}.1f}"

    lines = [
        f"{'run':>3} {'load':>5} {'inputs':>6} {'drawn':>7} {'p90':>7} {'p99':>7} {'max':>7} "
        f"{'recvd':>7} {'p99':>7} {'frame':>7} {'p99':>7} {'≤16.7':>6} {'px':>5} {'render':>6}",
        f"{'':>3} {'':>5} {'':>6} {'p50 ms':>7} {'ms':>7} {'ms':>7} {'ms':>7} {'p50 ms':>7} "
        f"{'ms':>7} {'p50 ms':>7} {'ms':>7} {'ms':>6} {'ratio':>5} {'ms':>6}",
    ]
    for r in rows:
        within = "—" if r["within_frame"] is None else f"{100 * r['within_frame']:.0f}%"
        lines.append(
            f"{r['run']:>3d} {r['load']:>5.1f} {r['inputs']:>6d} {f(r['drawn_p50_ms'])} "
            f"{f(r['drawn_p90_ms'])} {f(r['drawn_p99_ms'])} {f(r['drawn_max_ms'])} {f(r['received_p50_ms'])} "
            f"{f(r['received_p99_ms'])} {f(r['frame_p50_ms'])} {f(r['frame_p99_ms'])} {within:>6} "
            f"{r['pixel_ratio'] or 0:>5.2f} {f(r['render_ms'], 6)}"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3, help="pages, one after the other")
    parser.add_argument("--inputs", type=int, default=200, help="timed key events per page")
    parser.add_argument("--link", default="lan", help="scenario name (the console's latency is local)")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--json", action="store_true", help="one JSON object per run")
    args = parser.parse_args()
    binary = find_chromium()
    if binary is None:
        sys.exit("chromium is not installed (scripts/ensure-chromium.sh)")
    rng = random.Random(args.seed)
    load_before = os.getloadavg()
    rows: list[dict[str, Any]] = []
    stack = Stack(RunOptions(args.link, workers=0, quiet=True))
    try:
        with stack, tempfile.TemporaryDirectory() as tmp:
            url = f"{stack.input_url}/#token={stack.token}"
            for run in range(1, args.runs + 1):
                browser = Browser(binary, Path(tempfile.mkdtemp(dir=tmp)))
                try:
                    row = {"run": run, **run_page(browser, url, args.inputs, rng)}
                finally:
                    browser.close()
                rows.append(row)
                if args.json:
                    print(json.dumps(row), flush=True)
    finally:
        stack.cleanup()
    if not args.json:
        print(f"load average before: {' '.join(f'{x:.2f}' for x in load_before)} on {os.cpu_count()} cores")
        target = f"target: drawn p99 ≤ {FRAME_60HZ_MS:.1f} ms"
        print(f"{args.inputs} key events per page, link {args.link}; {target}")
        print(table(rows))
        p99 = [r["drawn_p99_ms"] for r in rows if r["drawn_p99_ms"] is not None]
        print("input → drawn p99 ms per run: " + "  ".join(f"{v:.1f}" for v in p99))
        share = [r["received_p50_ms"] / r["drawn_p50_ms"] for r in rows if r["drawn_p50_ms"]]
        print(
            "received p50 / drawn p50 per run (the rest waits for a frame): "
            + "  ".join(f"{x:.2f}" for x in share)
        )
        print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
