"""Haptic feedback latency at the input station, against the link's round trip (direct teleoperation).

Run: ``python bench/haptics.py [--links lan moon] [--seconds 10] [--rate 1000] [--job] [--json]``.

For each link setting the three real daemons are started on loopback (``input_station.scenario.Stack``:
avatar, input station, netem relay with the named scenario; no farm workers), and a device client in this
process (its own Zenoh session, connected to the input station's domain like a device driver) streams
poses at ``rate`` Hz for ``seconds``: a sweep over the table that presses the fingers into the table and
the box's sides about a third of the time, so the contact path (2–3 collision queries and a projection per
pose) is measured as well as free space. ``--job`` also submits a scripted demonstration as the stream
starts, so job traffic crosses the link meanwhile.

Columns: ``station`` is what the station measures for each answered pose, from the pose's arrival in its
Zenoh callback to the force handed to Zenoh (the haptic loop's latency); ``device`` is the round trip the
device sees (pose put → force callback, both Zenoh hops and the GIL included); ``skipped`` poses were
overwritten in the station's latest-value slot before the loop took them (a device renders the newest
force); ``late`` samples were superseded before the device could send them (the sender woke late: it
sends where it is now, not a burst of stale poses); ``direct`` is what direct teleoperation would give
instead: the link's round trip (the scenario's nominal two-way delay, and the relay's measured mean).
Targets: station p99 ≤ 1 ms at 1 kHz, and no difference between the links.

``--json`` prints one JSON object per link setting: ``link, p50_ms, p99_ms, rate_hz`` (the station's
latency) and the rest of the row.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != ROOT / "bench"]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from common.operator import Demonstration  # noqa: E402
from input_station.device import DeviceClient, replay  # noqa: E402
from input_station.scenario import RunOptions, Stack, http_json  # noqa: E402
from netem.scenario import load_scenario  # noqa: E402


def sweep(seconds: float, rate: float) -> Demonstration:
    """A sweep over the box at ``rate`` Hz: the tool point between 5 mm below and 45 mm above the table
    top (the fingertips reach the table below ~8 mm), across the box's sides and over free table."""
    t = np.arange(round(seconds * rate)) / rate
    poses = np.zeros((t.shape[0], 6))
    poses[:, 0] = 0.15 * np.sin(2 * np.pi * 0.2 * t)
    poses[:, 1] = 0.12 * np.sin(2 * np.pi * 0.13 * t)
    poses[:, 2] = 0.02 + 0.025 * np.sin(2 * np.pi * 0.5 * t)
    poses[:, 5] = 0.3 * np.sin(2 * np.pi * 0.07 * t)
    return Demonstration(times=t, poses=poses, grip=np.zeros_like(t))


def _skipped(stack: Stack) -> int:
    """Poses the station's latest-value slot overwrote so far."""
    return int(http_json("GET", f"{stack.input_url}/health")["device"]["counters"]["skipped"])


def run_link(link: str, seconds: float, rate: float, job: bool) -> dict[str, Any]:
    scenario = load_scenario(link)
    stack = Stack(RunOptions(link, workers=0, quiet=True))
    try:
        with stack:
            assert stack.layout is not None
            motion = sweep(seconds, rate)
            with DeviceClient.connect(stack.layout.input_endpoint) as client:
                if job:
                    stack.submit("box")
                before = _skipped(stack)
                report = replay(client, motion)
                station_skipped = _skipped(stack) - before
                with client._lock:
                    station = np.array(client.log.station_latencies)
                    device = np.array(client.log.round_trips)
        relay = json.loads(stack.stats_file.read_text()) if stack.stats_file else {}
    finally:
        stack.cleanup()
    measured = None
    with contextlib.suppress(KeyError, TypeError, ValueError):
        measured = float(relay["up"]["delay"]["mean"]) + float(relay["down"]["delay"]["mean"])

    def pct(a: np.ndarray, q: float) -> float | None:
        return float(np.percentile(a, q) * 1e3) if a.size else None

    return {
        "link": link,
        "p50_ms": pct(station, 50),
        "p99_ms": pct(station, 99),
        "max_ms": float(station.max() * 1e3) if station.size else None,
        "rate_hz": report.answered / report.duration_s if report.duration_s > 0 else 0.0,
        "sent_hz": report.rate_hz,
        "poses": report.sent,
        "late_at_device": report.late,
        "answered": report.answered,
        "skipped": station_skipped,
        "unanswered": report.sent - report.answered,
        "contacts": report.contacts,
        "device_p50_ms": pct(device, 50),
        "device_p99_ms": pct(device, 99),
        "direct_rtt_ms": 2 * scenario.one_way_delay * 1e3,
        "direct_rtt_measured_ms": None if measured is None else measured * 1e3,
    }


def table(rows: list[dict[str, Any]]) -> str:
    def f(v: float | None, spec: str = "8.3f") -> str:
        return f"{'—':>8}" if v is None else format(v, spec)

    head = (
        f"{'link':<6} {'poses':>6} {'late':>5} {'rate Hz':>8} {'station':>8} {'p99':>8} {'max':>8} "
        f"{'device':>8} {'p99':>8} {'skipped':>8} {'contact':>8} {'direct':>10} {'measured':>10}"
    )
    sub = (
        f"{'':<6} {'':>6} {'':>5} {'':>8} {'p50 ms':>8} {'ms':>8} {'ms':>8} {'p50 ms':>8} {'ms':>8} "
        f"{'':>8} {'':>8} {'RTT ms':>10} {'RTT ms':>10}"
    )
    lines = [head, sub]
    for r in rows:
        lines.append(
            f"{r['link']:<6} {r['poses']:>6d} {r['late_at_device']:>5d} {r['rate_hz']:>8.1f} "
            f"{f(r['p50_ms'])} {f(r['p99_ms'])} {f(r['max_ms'])} {f(r['device_p50_ms'])} "
            f"{f(r['device_p99_ms'])} {r['skipped']:>8d} "
            f"{r['contacts']:>8d} {r['direct_rtt_ms']:>10.1f} {f(r['direct_rtt_measured_ms'], '10.1f')}"
        )
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--links", nargs="+", default=["lan", "moon"], help="scenario names")
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--rate", type=float, default=1000.0)
    parser.add_argument("--job", action="store_true", help="submit a job as the stream starts")
    parser.add_argument("--json", action="store_true", help="one JSON object per link setting")
    args = parser.parse_args()
    load_before = os.getloadavg()
    rows = []
    for link in args.links:
        rows.append(run_link(link, args.seconds, args.rate, args.job))
        if args.json:
            print(json.dumps(rows[-1]), flush=True)
        time.sleep(0.5)
    if not args.json:
        print(f"load average before: {' '.join(f'{x:.2f}' for x in load_before)} on {os.cpu_count()} cores")
        print(table(rows))
        print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
