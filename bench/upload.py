"""The input station's ``/health`` latency while it takes a large upload, against no upload, in one run.

Run: ``python bench/upload.py [--rows 1000000] [--quiet-requests 300] [--formats csv npz]``.

A real input station (``python -m input_station``, its own process, default settings but a token and free
ports) serves HTTP. The bench asks ``GET /health`` back to back (one keep-alive connection) ``quiet``
times with nothing else going on, then again and again while one demonstration file of ``rows`` samples
(a CSV of about 50 MB for a million rows, the size that once froze the station for 21 s, or the same
samples as an NPZ) is uploaded by another process, until its answer comes. Each row gives the
latency's median, p99 and maximum and how many requests were answered. The file is refused (422: its
reach lasts far longer than a job may), but only after being read, parsed and checked in full, which is
the work being measured. Target: p99 during the upload under 100 ms.
"""

from __future__ import annotations

import argparse
import io
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import httpx  # noqa: E402
import numpy as np  # noqa: E402

from common.zenoh_config import free_loopback_endpoint  # noqa: E402

TOKEN = "bench-token"
TARGET_P99_MS = 100.0


def make_file(kind: str, rows: int) -> bytes:
    """``rows`` samples of a slow reach (1 kHz): what a recorded device stream could look like."""
    rng = np.random.default_rng(0)
    a = np.zeros((rows, 8))
    a[:, 0] = np.arange(rows) * 0.001
    a[:, 1:4] = [-0.25, -0.15, 0.30]
    a[:, 1:4] += rng.normal(0.0, 1e-4, (rows, 3))
    if kind == "npz":
        out = io.BytesIO()
        np.savez(out, t=a[:, 0], poses=a[:, 1:7], grip=a[:, 7])
        return out.getvalue()
    text = io.StringIO()
    text.write("t,x,y,z,roll,pitch,yaw,grip\n")
    np.savetxt(text, a, delimiter=",", fmt=["%.3f", "%.7f", "%.7f", "%.7f", "%.1f", "%.1f", "%.1f", "%.1f"])
    return text.getvalue().encode()


def start_station(folder: Path) -> tuple[subprocess.Popen[bytes], str]:
    port = int(free_loopback_endpoint().rsplit(":", 1)[1])
    config = folder / "input.toml"
    config.write_text(
        f'store = "{folder / "input.sqlite"}"\n[zenoh]\nlisten = ["{free_loopback_endpoint()}"]\n'
        f'[http]\nport = {port}\ntoken = "{TOKEN}"\n'
    )
    log = open(folder / "input.log", "wb")  # noqa: SIM115 - lives as long as the process
    proc = subprocess.Popen(
        [sys.executable, "-m", "input_station", "--config", str(config)],
        stdout=log,
        stderr=subprocess.STDOUT,
        cwd=folder,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    log.close()
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"{url}/health", timeout=2).status_code == 200:
                return proc, url
        except httpx.HTTPError:
            pass
        if proc.poll() is not None:
            break
        time.sleep(0.2)
    proc.kill()
    raise SystemExit(f"the input station did not come up; see {folder / 'input.log'}")


def health_latencies(
    client: httpx.Client, url: str, until: threading.Event | None, count: int
) -> list[float]:
    """Seconds per ``GET /health``: ``count`` of them, or (``until``) as many as fit before it is set."""
    out = []
    while (len(out) < count) if until is None else not until.is_set():
        t = time.perf_counter()
        r = client.get(f"{url}/health")
        out.append(time.perf_counter() - t)
        assert r.status_code == 200, r.text
    return out


_UPLOADER = """
import sys, time, httpx
path, url, token, ctype = sys.argv[1:5]
body = open(path, "rb").read()
t = time.perf_counter()
headers = {"Authorization": "Bearer " + token, "Content-Type": ctype}
r = httpx.post(url, content=body, headers=headers, timeout=600)
print(r.status_code, time.perf_counter() - t)
"""


def during_upload(url: str, body: bytes, ctype: str, folder: Path) -> tuple[list[float], float, int]:
    """``/health`` latencies while another process uploads ``body`` (the uploader must not share this
    process's interpreter lock with the prober, or the bench measures itself)."""
    path = folder / "upload.bin"
    path.write_bytes(body)
    with httpx.Client(timeout=600) as client:
        client.get(f"{url}/health")  # the connection is open before the upload starts
        uploader = subprocess.Popen(
            [sys.executable, "-c", _UPLOADER, str(path), f"{url}/demonstrations?object=box", TOKEN, ctype],
            stdout=subprocess.PIPE,
            text=True,
        )
        done = threading.Event()
        waiter = threading.Thread(target=lambda: (uploader.wait(), done.set()))
        waiter.start()
        lat = health_latencies(client, url, done, 0)
    waiter.join()
    status, seconds = (uploader.stdout.read() if uploader.stdout else "0 0").split()
    return lat, float(seconds), int(status)


def row(name: str, lat: list[float], extra: str = "") -> str:
    ms = 1e3 * np.asarray(lat)
    cells = [name, f"{ms.size}", f"{np.percentile(ms, 50):.1f}", f"{np.percentile(ms, 99):.1f}"]
    cells += [f"{ms.max():.1f}", extra]
    return f"{cells[0]:<30} {cells[1]:>8} {cells[2]:>9} {cells[3]:>9} {cells[4]:>9}  {cells[5]}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=1_000_000)
    ap.add_argument("--quiet-requests", type=int, default=300)
    ap.add_argument("--formats", nargs="+", choices=("csv", "npz"), default=["csv", "npz"])
    args = ap.parse_args()
    files = {kind: make_file(kind, args.rows) for kind in args.formats}
    with tempfile.TemporaryDirectory(prefix="mmt-bench-upload-") as tmp:
        proc, url = start_station(Path(tmp))
        try:
            print(
                f"input station pid {proc.pid}; load average {os.getloadavg()[0]:.2f}, {os.cpu_count()} cores"
            )
            print(f"{'GET /health':<30} {'answers':>8} {'p50 ms':>9} {'p99 ms':>9} {'max ms':>9}  upload")
            with httpx.Client(timeout=60) as client:
                health_latencies(client, url, None, 20)  # warm-up
                quiet = health_latencies(client, url, None, args.quiet_requests)
            print(row("no upload", quiet))
            worst = 0.0
            for kind, body in files.items():
                ctype = "text/csv" if kind == "csv" else "application/x-npz"
                lat, seconds, status = during_upload(url, body, ctype, Path(tmp))
                worst = max(worst, float(np.percentile(1e3 * np.asarray(lat), 99)))
                mb = len(body) / 1e6
                print(row(f"during a {mb:.0f} MB {kind} upload", lat, f"HTTP {status} after {seconds:.1f} s"))
            with httpx.Client(timeout=60) as client:
                after = health_latencies(client, url, None, args.quiet_requests)
            print(row("no upload, after", after))
            q99 = float(np.percentile(1e3 * np.asarray(quiet), 99))
            verdict = "met" if worst < TARGET_P99_MS else "MISSED"
            print(
                f"target: p99 during an upload < {TARGET_P99_MS:.0f} ms: {verdict} (worst {worst:.1f} ms, "
                f"{worst / q99:.1f}x the quiet p99 of {q99:.1f} ms)"
            )
        finally:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()


if __name__ == "__main__":
    main()
