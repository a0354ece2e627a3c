"""Delivered delay of the real relay against the configured one (fixed delays, no jitter).

Run: ``python bench/netem.py [--delays 0.01 0.1 0.3] [--count 200] [--rate 50] [--in-process]``.

Two "station" sessions listen on free loopback ports (the input and the avatar domain); the relay daemon
(``python -m netem``, a separate process, unless ``--in-process``) connects to both with a scenario of a
fixed one-way delay. The bench publishes ``count`` messages on ``mmt/up/bench/<i>`` at ``rate`` Hz and
timestamps each on arrival at the avatar side (both ends in this process, one monotonic clock). The error
is measured − configured delay, so it includes both Zenoh hops (~0.1 ms each) and the scheduler's
wake-up. Target: p99 ≤ 2 ms.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# This script is named like the package it measures, and as a script its own folder comes first on
# sys.path: put the repository root there instead so that ``import netem`` finds the package.
sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != ROOT / "bench"]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import zenoh  # noqa: E402

from common import keys  # noqa: E402
from common.zenoh_config import ZenohSettings, free_loopback_endpoint, open_session, wait_matching  # noqa: E402
from netem.config import RelayConfig  # noqa: E402
from netem.relay import Relay  # noqa: E402
from netem.scenario import LinkSpec, Scenario  # noqa: E402


def relay_stats(session: zenoh.Session, timeout: float) -> dict | None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for reply in session.get(keys.NETEM_STATS, timeout=1.0):
            if reply.ok is not None:
                return json.loads(reply.ok.payload.to_bytes())
    return None


class TimerProbe:
    """What any user-space scheduler can do on this machine right now: a thread that sleeps ``period``
    again and again and records how late it wakes. On a shared machine whose CPUs are taken away for tens
    of milliseconds at a time, this bounds the relay's tail from below."""

    def __init__(self, period: float = 0.005) -> None:
        self.period = period
        self.late: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            t = time.monotonic()
            time.sleep(self.period)
            self.late.append(time.monotonic() - t - self.period)

    def __enter__(self) -> TimerProbe:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()


def measure(
    delay: float, count: int, rate: float, in_process: bool
) -> tuple[np.ndarray, dict | None, np.ndarray]:
    """Errors (s) of ``count`` messages through a relay of fixed ``delay``, the relay's own stats, and
    the timer probe's lateness (s) over the same time."""
    e_in, e_av = free_loopback_endpoint(), free_loopback_endpoint()
    inp = open_session(ZenohSettings(listen=[e_in]))
    ava = open_session(ZenohSettings(listen=[e_av]))
    arrived: dict[int, float] = {}
    done = threading.Event()

    def on_sample(sample: zenoh.Sample) -> None:
        arrived[int(str(sample.key_expr).rsplit("/", 1)[1])] = time.monotonic()
        if len(arrived) == count:
            done.set()

    sub = ava.declare_subscriber("mmt/up/bench/*", on_sample)
    config = RelayConfig(input=ZenohSettings(connect=[e_in]), avatar=ZenohSettings(connect=[e_av]))
    scenario = Scenario(name="bench", link=LinkSpec(delay=delay))
    relay: Relay | None = None
    proc: subprocess.Popen[bytes] | None = None
    tmp = tempfile.TemporaryDirectory()
    try:
        if in_process:
            relay = Relay(config, scenario).start()
        else:
            scen_file = Path(tmp.name) / "bench.toml"
            scen_file.write_text(f'name = "bench"\n[link]\ndelay = {delay!r}\n')
            cfg_file = Path(tmp.name) / "relay.toml"
            cfg_file.write_text(f'[input]\nconnect = ["{e_in}"]\n[avatar]\nconnect = ["{e_av}"]\n')
            proc = subprocess.Popen(
                [sys.executable, "-m", "netem", "--scenario", str(scen_file), "--config", str(cfg_file)],
                cwd=ROOT,
                env=os.environ | {"PYTHONPATH": str(ROOT)},
                stderr=subprocess.DEVNULL,
            )
            if relay_stats(inp, 30.0) is None:
                raise SystemExit("the relay did not come up")
        publishers = [inp.declare_publisher(f"mmt/up/bench/{i}") for i in range(count)]
        if not all(wait_matching(p, 10.0) for p in publishers[:1]):
            raise SystemExit("the relay never subscribed")
        sent: dict[int, float] = {}
        period = 1.0 / rate
        with TimerProbe() as probe:
            start = time.monotonic()
            for i, pub in enumerate(publishers):
                while (wait := start + i * period - time.monotonic()) > 0:
                    time.sleep(wait)
                sent[i] = time.monotonic()
                pub.put(b"x" * 256)
            done.wait(delay + 10.0)
        stats = relay.stats() if relay is not None else relay_stats(inp, 5.0)
        errors = np.array([arrived[i] - sent[i] - delay for i in sorted(arrived)])
        return errors, stats, np.array(probe.late)
    finally:
        if relay is not None:
            relay.close()
        if proc is not None:
            proc.send_signal(signal.SIGTERM)
            proc.wait(20.0)
        sub.undeclare()
        inp.close()
        ava.close()
        tmp.cleanup()


def direct_hop(count: int, rate: float) -> tuple[np.ndarray, np.ndarray]:
    """Latency (s) of one plain Zenoh hop on loopback, no relay, same traffic, and the timer probe: the
    floor under the relay's error (which has two such hops)."""
    endpoint = free_loopback_endpoint()
    a = open_session(ZenohSettings(listen=[endpoint]))
    b = open_session(ZenohSettings(connect=[endpoint]))
    arrived: dict[int, float] = {}
    try:
        b.declare_subscriber(
            "mmt/bench/hop", lambda s: arrived.__setitem__(int(s.payload.to_bytes()), time.monotonic())
        )
        pub = a.declare_publisher("mmt/bench/hop")
        if not wait_matching(pub, 10.0):
            raise SystemExit("direct hop: no subscriber")
        sent: dict[int, float] = {}
        with TimerProbe() as probe:
            start = time.monotonic()
            for i in range(count):
                while (wait := start + i / rate - time.monotonic()) > 0:
                    time.sleep(wait)
                sent[i] = time.monotonic()
                pub.put(str(i).encode())
            deadline = time.monotonic() + 5.0
            while len(arrived) < count and time.monotonic() < deadline:
                time.sleep(0.01)
        return np.array([arrived[i] - sent[i] for i in sorted(arrived)]), np.array(probe.late)
    finally:
        a.close()
        b.close()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--delays", type=float, nargs="+", default=[0.01, 0.1, 0.3])
    p.add_argument("--count", type=int, default=200)
    p.add_argument("--rate", type=float, default=50.0, help="messages per second")
    p.add_argument("--in-process", action="store_true", help="run the relay object in this process")
    p.add_argument("--repeat", type=int, default=1, help="rows per delay")
    args = p.parse_args()
    zenoh.init_log_from_env_or("error")
    where = "in-process relay" if args.in_process else "relay daemon (separate process)"
    print(f"netem relay, {where}: {args.count} messages at {args.rate:g} Hz per delay, 256 B payload")
    print("all in ms; error = measured - configured one-way delay")
    header = (
        "configured",
        "received",
        "err p50",
        "err p99",
        "err max",
        "relay late p99",
        "timer p99",
        "timer max",
    )
    print(" ".join(f"{h:>14}" for h in header))

    def hop_row() -> None:
        lat, late = direct_hop(args.count, args.rate)
        ms, probe = 1e3 * lat, 1e3 * late
        row = ["1 hop, no relay", f"{len(lat)}/{args.count}", f"{np.percentile(ms, 50):.3f}"]
        row += [f"{np.percentile(ms, 99):.3f}", f"{ms.max():.3f}", "-"]
        row += [f"{np.percentile(probe, 99):.3f}", f"{probe.max():.3f}"]
        print(" ".join(f"{c:>14}" for c in row))

    hop_row()
    for delay in [d for d in args.delays for _ in range(args.repeat)]:
        errors, stats, late = measure(delay, args.count, args.rate, args.in_process)
        ms, probe = 1e3 * errors, 1e3 * late
        relay_late = stats["up"]["lateness"]["p99"] if stats else None
        row = [
            f"{delay * 1e3:.1f}",
            f"{len(errors)}/{args.count}",
            f"{np.percentile(ms, 50):.3f}",
            f"{np.percentile(ms, 99):.3f}",
            f"{ms.max():.3f}",
            "-" if relay_late is None else f"{relay_late * 1e3:.3f}",
            f"{np.percentile(probe, 99):.3f}",
            f"{probe.max():.3f}",
        ]
        print(" ".join(f"{c:>14}" for c in row))
    hop_row()
    print("target: error p99 <= 2 ms. 'relay late' is the relay's own scheduler, from its stats; 'timer'")
    print("is a plain 5 ms sleep loop in this process over the same time: when its tail is large the")
    print("machine itself was late (CPU taken away), whatever the relay does. '1 hop, no relay' is the")
    print("latency of one direct Zenoh hop (the relay path has two), before and after the relay runs.")


if __name__ == "__main__":
    main()
