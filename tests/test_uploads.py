"""Uploads to a real input station (uvicorn, a Zenoh session on loopback, a SQLite job book), as a newcomer
and an attacker send them: ``curl -F``, raw CSV and NPZ bodies, hostile files, absurd poses, and a large
upload while the station must keep answering."""

from __future__ import annotations

import io
import json
import resource
import shutil
import socket
import subprocess
import threading
import zipfile
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from common.scripted_operator import scripted_demo
from common.zenoh_config import ZenohSettings, free_loopback_endpoint
from input_station.config import InputConfig, InputHttp
from input_station.daemon import InputDaemon
from input_station.demo_files import MAX_FILE_BYTES, to_csv
from tests.test_demo_files import _npy_header

TOKEN = "t0ken"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture(scope="module")
def station(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A real input station with no avatar behind it (jobs are stored and sent into the void)."""
    port = int(free_loopback_endpoint().rsplit(":", 1)[1])
    config = InputConfig(
        store=tmp_path_factory.mktemp("uploads") / "input.sqlite",
        zenoh=ZenohSettings(listen=[free_loopback_endpoint()]),
        http=InputHttp(port=port, token=TOKEN),
        device={"enabled": False},
    )
    with InputDaemon(config):
        yield f"http://127.0.0.1:{port}"


@pytest.fixture(scope="module")
def demo_files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("files")
    demo = scripted_demo("box")
    csv_text = to_csv(demo)
    (folder / "demo.csv").write_text(csv_text)
    (folder / "bom.csv").write_bytes(b"\xef\xbb\xbf" + csv_text.encode())
    np.savez(folder / "demo.npz", t=demo.times, poses=demo.poses, grip=demo.grip)
    far = demo.poses.copy()
    far[:, 0] -= 2500.0
    (folder / "far.csv").write_text(to_csv(type(demo)(demo.times, far, demo.grip)))
    (folder / "random.npz").write_bytes(np.random.default_rng(0).bytes(4096))
    return {p.name: p for p in folder.iterdir()}


def _curl(*args: str) -> tuple[int, dict[str, object]]:
    curl = shutil.which("curl")
    assert curl is not None, "curl is part of the machine image"
    out = subprocess.run(
        [curl, "-sS", "-w", "\n%{http_code}", "-H", f"Authorization: Bearer {TOKEN}", *args],
        capture_output=True,
        text=True,
        timeout=120,
        check=True,
    ).stdout
    body, _, code = out.rpartition("\n")
    return int(code), json.loads(body)


def test_curl_multipart_csv_bom_and_npz_uploads_are_accepted(
    station: str, demo_files: dict[str, Path]
) -> None:
    """What a newcomer tries first (found: ``curl -F`` got a 422 echoing the body; a BOM CSV 'missing
    column t')."""
    url = f"{station}/demonstrations"
    files = {name: str(path) for name, path in demo_files.items()}
    code, job = _curl("-F", f"file=@{files['demo.csv']}", url)
    assert code == 201 and job["object_kind"] == "box", job
    code, job = _curl("-F", f"file=@{files['bom.csv']}", "-F", "object=cylinder", "-F", "learner=power", url)
    assert code == 201 and job["object_kind"] == "cylinder", job
    code, job = _curl("-H", "Content-Type: text/csv", "--data-binary", f"@{files['bom.csv']}", url)
    assert code == 201, job
    npz = ("-H", "Content-Type: application/x-npz", "--data-binary", f"@{files['demo.npz']}")
    code, job = _curl(*npz, f"{url}?object=cube")
    assert code == 201 and job["object_kind"] == "cube", job
    code, job = _curl("-F", f"file=@{files['demo.npz']}", url)
    assert code == 201, job
    code, err = _curl("-F", f"upload=@{files['demo.csv']}", url)
    assert code == 422 and "no 'file' part" in str(err["detail"]), err


def test_hostile_and_absurd_uploads_get_4xx_with_the_reason(
    station: str, demo_files: dict[str, Path]
) -> None:
    url = f"{station}/demonstrations"
    random = ("-H", "Content-Type: application/x-npz", "--data-binary", f"@{demo_files['random.npz']}")
    code, err = _curl(*random, url)
    assert code == 422 and "not an .npz file" in str(err["detail"]) and "allow_pickle" not in str(err)
    code, err = _curl("-F", f"file=@{demo_files['far.csv']}", url)
    assert code == 422 and "x = -2500.25 m lies outside the workspace" in str(err["detail"]), err
    body = {"object": "box", "object_pose": [0.0, 1e300, 0.035, 0, 0, 0], "scripted": {}}
    r = httpx.post(url, json=body, headers=AUTH, timeout=30)
    assert r.status_code == 422 and "object_pose: y = 1e+300 m" in r.json()["detail"], r.text
    r = httpx.post(url, content=b'{"object": "box", "scripted": {"seed": "SECRET-INPUT"}}', headers=AUTH)
    assert r.status_code == 422 and "SECRET-INPUT" not in r.text and "scripted.seed" in r.text, r.text
    huge = io.BytesIO()
    with zipfile.ZipFile(huge, "w") as z:
        for name, shape in (("t", (10**12,)), ("poses", (10**12, 6)), ("grip", (10**12,))):
            z.writestr(f"{name}.npy", _npy_header(shape) + bytes(64))
    r = httpx.post(url, content=huge.getvalue(), headers={**AUTH, "Content-Type": "application/x-npz"})
    assert r.status_code == 413 and "declares shape" in r.json()["detail"], r.text
    host, port = station.removeprefix("http://").split(":")
    with socket.create_connection((host, int(port)), timeout=30) as sock:  # a length, and no body to follow
        sock.sendall(
            f"POST /demonstrations HTTP/1.1\r\nHost: {host}\r\nAuthorization: Bearer {TOKEN}\r\n"
            f"Content-Type: text/csv\r\nContent-Length: {MAX_FILE_BYTES + 1}\r\n\r\nt,x".encode()
        )
        assert sock.recv(4096).startswith(b"HTTP/1.1 413 ")
    assert httpx.get(f"{station}/health", timeout=10).json()["status"] == "ok"


def test_a_zip_bomb_is_refused_without_the_memory_it_would_take(station: str) -> None:
    """950 kB once took the station from 284 MB to 1.25 GB before a limit was checked."""
    buf = io.BytesIO()
    values = 40_000_000  # 320 MB of float64 zeros, under a megabyte compressed
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as z:
        with z.open("poses.npy", "w", force_zip64=True) as member:
            member.write(_npy_header((values // 6, 6)))
            zeros = bytes(1 << 22)
            for _ in range(values * 8 // len(zeros)):
                member.write(zeros)
        z.writestr("t.npy", _npy_header((2,)) + bytes(16))
    assert len(buf.getvalue()) < 2_000_000
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss  # kB: the peak, this process included
    r = httpx.post(
        f"{station}/demonstrations",
        content=buf.getvalue(),
        headers={**AUTH, "Content-Type": "application/x-npz"},
        timeout=60,
    )
    after = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    assert r.status_code == 413 and "decompress to" in r.json()["detail"], r.text
    assert after - before < 200_000, f"the peak grew by {(after - before) / 1000:.0f} MB"


def _big_csv(rows: int) -> bytes:
    """A syntactically fine CSV of ``rows`` samples (its reach lasts far too long to be a job: 422)."""
    t = np.arange(rows) * 0.001
    a = np.zeros((rows, 8))
    a[:, 0], a[:, 1], a[:, 3] = t, -0.25, 0.3
    out = io.StringIO()
    out.write("t,x,y,z,roll,pitch,yaw,grip\n")
    np.savetxt(out, a, delimiter=",", fmt="%.6f")
    return out.getvalue().encode()


def test_health_keeps_answering_while_a_large_upload_is_parsed(station: str) -> None:
    """Found: a 50 MB CSV froze the station's HTTP for 21 s (the parsing ran on the event loop). Here the
    upload is sent whole, then /health is asked again and again until the upload's answer arrives: the
    station must answer many of them meanwhile (with the parsing on the event loop it answers at most
    the one or two that arrive before the body is read). The speed target is bench/upload.py's."""
    body = _big_csv(400_000)
    host, port = station.removeprefix("http://").split(":")
    sock = socket.create_connection((host, int(port)), timeout=120)
    head = (
        f"POST /demonstrations HTTP/1.1\r\nHost: {host}\r\nAuthorization: Bearer {TOKEN}\r\n"
        f"Content-Type: text/csv\r\nContent-Length: {len(body)}\r\nConnection: close\r\n\r\n"
    ).encode()
    answered = threading.Event()
    reply: list[bytes] = []

    def read_reply() -> None:
        chunks = []
        while chunk := sock.recv(65536):
            chunks.append(chunk)
        reply.append(b"".join(chunks))
        answered.set()

    sock.sendall(head + body)
    reader = threading.Thread(target=read_reply, daemon=True)
    reader.start()
    healthy = 0
    with httpx.Client(timeout=120) as client:
        while not answered.is_set():
            assert client.get(f"{station}/health").status_code == 200
            if not answered.is_set():
                healthy += 1
    reader.join(10)
    sock.close()
    status = reply[0].split(b"\r\n", 1)[0]
    assert b" 422 " in status or b" 413 " in status, reply[0][:300]
    assert healthy >= 5, f"only {healthy} /health answers while the upload was parsed"
