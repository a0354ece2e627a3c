"""Haptic feedback latency at the input station, against the link's round trip (direct teleoperation).

Run: ``python bench/haptics.py [--links lan moon] [--modes rt process thread] [--runs 3] [--seconds 10]
[--rate 1000] [--busy] [--job] [--json]``.

For each link setting and each way of running the haptic loop (``rt``: in a process of its own under the
real-time round-robin scheduler, the default, :mod:`input_station.haptic_process`; ``process``: the same
process at ordinary priority; ``thread``: in a thread of the station), ``runs`` times, the
three real daemons are started on loopback (``input_station.scenario.Stack``: avatar, input station, netem
relay with the named scenario; no farm workers), and a device client in this process (its own Zenoh
session, connected to the input station's domain like a device driver) streams poses at ``rate`` Hz for
``seconds``: a sweep over the table that presses the fingers into the table and the box's sides about a
third of the time, so the contact path (2–3 collision queries and a projection per pose) is measured as
well as free space. ``--busy`` keeps the station's Python busy meanwhile as an open operator console does
(its state polled at 20 Hz: health, job views, JSON); ``--job`` also submits a scripted demonstration as
the stream starts, so job traffic crosses the link meanwhile.

Columns: ``station`` is what the haptic loop measures for each answered pose, from the pose's arrival in
its Zenoh callback to the force handed to Zenoh; ``device`` is the round trip the device sees (pose put →
force callback, both Zenoh hops included); ``skipped`` poses were overwritten in the loop's latest-value
slot before it took them (a device renders the newest force); ``late`` samples were superseded before the
device could send them. ``tail`` says where the slowest 1 % of poses (above their p99) spent their time,
in ms on average: ``wait`` (arrival → the loop thread has the pose: the hand-over and the interpreter
lock), ``render`` (the god-object step, and whatever preempted it), ``publish``; ``gc`` is how many of
those poses had a garbage collection run during them. ``direct`` is what direct teleoperation would give
instead: the link's round trip (the scenario's nominal two-way delay, and the relay's measured mean).
Target: station p99 ≤ 1 ms at 1 kHz, and no difference between the links. The summary line gives each
setting's p99 of every run side by side (runs on a loaded machine differ more than settings do).

``--json`` prints one JSON object per run: ``link, mode, run, p50_ms, p99_ms, rate_hz`` and the rest.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import threading
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != ROOT / "bench"]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from common.scripted_operator import Demonstration  # noqa: E402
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


def _busy(url: str, stop: threading.Event) -> None:
    """What an open console costs the station: its state, 20 times a second."""
    while not stop.wait(0.05):
        with contextlib.suppress(Exception):
            http_json("GET", f"{url}/console/state", timeout=5)


def run_link(link: str, mode: str, seconds: float, rate: float, job: bool, busy: bool) -> dict[str, Any]:
    scenario = load_scenario(link)
    device = {"process": mode != "thread", "realtime_priority": 10 if mode == "rt" else 0}
    opts = RunOptions(link, workers=0, quiet=True, input_extra={"device": device})
    stack = Stack(opts)
    load = os.getloadavg()[0]
    stop = threading.Event()
    try:
        with stack:
            assert stack.layout is not None
            motion = sweep(seconds, rate)
            with DeviceClient.connect(stack.layout.input_endpoint) as client:
                client.wait_ready(motion.poses[0])
                if job:
                    stack.submit("box")
                if busy:
                    threading.Thread(target=_busy, args=(stack.input_url, stop), daemon=True).start()
                before = _skipped(stack)
                report = replay(client, motion)
                stop.set()
                time.sleep(1.2)  # the loop process reports its breakdown once a second
                device_health = http_json("GET", f"{stack.input_url}/health")["device"]
                station_skipped = int(device_health["counters"]["skipped"]) - before
                with client._lock:
                    station = np.array(client.log.station_latencies)
                    device = np.array(client.log.round_trips)
        relay = json.loads(stack.stats_file.read_text()) if stack.stats_file else {}
    finally:
        stop.set()
        stack.cleanup()
    measured = None
    with contextlib.suppress(KeyError, TypeError, ValueError):
        measured = float(relay["up"]["delay"]["mean"]) + float(relay["down"]["delay"]["mean"])
    loop = device_health.get("loop") or {}

    def pct(a: np.ndarray, q: float) -> float | None:
        return float(np.percentile(a, q) * 1e3) if a.size else None

    return {
        "link": link,
        "mode": mode,
        "sched": loop.get("sched", "other"),
        "busy": busy,
        "load": load,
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
        "tail_wait_ms": loop.get("wait_tail_ms"),
        "tail_render_ms": loop.get("render_tail_ms"),
        "tail_publish_ms": loop.get("publish_tail_ms"),
        "tail_poses": loop.get("tail_poses"),
        "tail_with_gc": loop.get("tail_with_gc"),
        "gc_runs": loop.get("gc_runs"),
        "direct_rtt_ms": 2 * scenario.one_way_delay * 1e3,
        "direct_rtt_measured_ms": None if measured is None else measured * 1e3,
    }


def table(rows: list[dict[str, Any]]) -> str:
    def f(v: float | None, spec: str = "8.3f") -> str:
        return f"{'—':>{int(spec.split('.')[0])}}" if v is None else format(v, spec)

    def i(v: int | None, w: int = 5) -> str:
        return f"{'—':>{w}}" if v is None else f"{v:>{w}d}"

    head = (
        f"{'mode':<8} {'link':<5} {'run':>3} {'load':>5} {'poses':>6} {'late':>5} {'rate Hz':>8} "
        f"{'station':>8} {'p99':>7} {'max':>7} {'device':>7} {'p99':>7} {'skip':>5} "
        f"{'tail:':>6} {'wait':>6} {'render':>6} {'pub':>6} {'gc':>4} {'direct':>8}"
    )
    sub = (
        f"{'':<8} {'':<5} {'':>3} {'':>5} {'':>6} {'':>5} {'':>8} {'p50 ms':>8} {'ms':>7} {'ms':>7} "
        f"{'p50 ms':>7} {'ms':>7} {'':>5} {'':>6} {'ms':>6} {'ms':>6} {'ms':>6} {'':>4} {'RTT ms':>8}"
    )
    lines = [head, sub]
    for r in rows:
        lines.append(
            f"{r['mode']:<8} {r['link']:<5} {r['run']:>3d} {r['load']:>5.1f} {r['poses']:>6d} "
            f"{r['late_at_device']:>5d} {r['rate_hz']:>8.1f} {f(r['p50_ms'])} {f(r['p99_ms'], '7.3f')} "
            f"{f(r['max_ms'], '7.2f')} {f(r['device_p50_ms'], '7.3f')} {f(r['device_p99_ms'], '7.3f')} "
            f"{r['skipped']:>5d} {i(r['tail_poses'], 6)} {f(r['tail_wait_ms'], '6.3f')} "
            f"{f(r['tail_render_ms'], '6.3f')} {f(r['tail_publish_ms'], '6.3f')} {i(r['tail_with_gc'], 4)} "
            f"{r['direct_rtt_ms']:>8.1f}"
        )
    return "\n".join(lines)


def summary(rows: list[dict[str, Any]]) -> str:
    """Each setting's station p99 of every run side by side, and their median."""
    out = []
    for key in dict.fromkeys((r["mode"], r["link"]) for r in rows):
        p99 = [r["p99_ms"] for r in rows if (r["mode"], r["link"]) == key and r["p99_ms"] is not None]
        runs = "  ".join(f"{v:6.3f}" for v in p99)
        med = f"{float(np.median(p99)):.3f}" if p99 else "—"
        out.append(f"station p99 ms, {key[0]:<7} {key[1]:<5}: {runs}   (median {med})")
    by_run = {(r["mode"], r["link"], r["run"]): r["p99_ms"] for r in rows}
    modes = list(dict.fromkeys(r["mode"] for r in rows))
    for mode in modes[1:]:  # each run's p99 against the first mode's in the same round, same link
        ratios = [
            by_run[(mode, r["link"], r["run"])] / r["p99_ms"]
            for r in rows
            if r["mode"] == modes[0] and r["p99_ms"] and by_run.get((mode, r["link"], r["run"]))
        ]
        if ratios:
            out.append(
                f"p99 {mode} / {modes[0]} (same round and link): "
                + "  ".join(f"{x:.2f}" for x in ratios)
                + f"   (median {float(np.median(ratios)):.2f}, {len(ratios)} pairs)"
            )
    return "\n".join(out)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--links", nargs="+", default=["lan", "moon"], help="scenario names")
    parser.add_argument(
        "--modes", nargs="+", default=["rt", "process", "thread"], choices=["rt", "process", "thread"]
    )
    parser.add_argument("--runs", type=int, default=3, help="runs of each setting")
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--rate", type=float, default=1000.0)
    parser.add_argument("--busy", action="store_true", help="poll the console's state meanwhile")
    parser.add_argument("--job", action="store_true", help="submit a job as the stream starts")
    parser.add_argument("--json", action="store_true", help="one JSON object per run")
    args = parser.parse_args()
    load_before = os.getloadavg()
    rows = []
    for run in range(1, args.runs + 1):  # interleaved: a change in the machine's load hits every setting
        for mode in args.modes:
            for link in args.links:
                row = {"run": run, **run_link(link, mode, args.seconds, args.rate, args.job, args.busy)}
                rows.append(row)
                if args.json:
                    print(json.dumps(row), flush=True)
                time.sleep(0.5)
    if not args.json:
        print(f"load average before: {' '.join(f'{x:.2f}' for x in load_before)} on {os.cpu_count()} cores")
        busy = "; console state polled at 20 Hz" if args.busy else ""
        print(f"{args.rate:.0f} Hz for {args.seconds:.0f} s per run{busy}")
        print(table(rows))
        scheds = sorted({(r["mode"], r["sched"]) for r in rows})
        print("the loop's scheduler: " + ", ".join(f"{m} {s}" for m, s in scheds))
        print(summary(rows))
        print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
