"""What a station keeps in its state folder (the folder of its store), with the real daemons as
subprocesses: the lock that keeps a second station off the same store, the HTTP token generated when none
is configured, and MuJoCo's warnings log."""

from __future__ import annotations

import multiprocessing
import os
import re
import stat
import subprocess
import sys
import time
import urllib.error
import urllib.request
from collections.abc import Callable
from pathlib import Path

import mujoco
import pytest

from common import mujoco_log
from common.zenoh_config import ZenohSettings, free_loopback_endpoint
from input_station.config import InputConfig, InputHttp
from input_station.daemon import InputDaemon

MODULES = {"avatar": "avatar_station", "input": "input_station"}


def _port() -> int:
    return int(free_loopback_endpoint().rsplit(":", 1)[1])


def _config(folder: Path, station: str, store: Path, port: int, token: str = "") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    extra = "\n[farm]\nworkers = 0\n" if station == "avatar" else "\n[device]\nenabled = false\n"
    path = folder / f"{station}.toml"
    path.write_text(
        f'store = "{store}"\nexpected_delay = 0.01\n[zenoh]\nlisten = ["{free_loopback_endpoint()}"]\n'
        f'[http]\nport = {port}\ntoken = "{token}"\n{extra}'
    )
    return path


def _start(station: str, config: Path, cwd: Path) -> subprocess.Popen[bytes]:
    with open(config.with_suffix(".log"), "wb") as log:
        return subprocess.Popen(
            [sys.executable, "-m", MODULES[station], "--config", str(config)],
            stdout=log,
            stderr=subprocess.STDOUT,
            cwd=cwd,
        )


def _status(method: str, url: str, token: str | None = None, body: bytes | None = None) -> int:
    req = urllib.request.Request(url, data=body if method != "GET" else None, method=method)
    if token is not None:
        req.add_header("Authorization", f"Bearer {token}")
    try:
        with urllib.request.urlopen(req, timeout=10) as resp:
            return int(resp.status)
    except urllib.error.HTTPError as exc:
        return exc.code
    except OSError:
        return 0


def _wait(predicate: Callable[[], bool], timeout: float = 120.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.2)
    return False


def _stop(proc: subprocess.Popen[bytes]) -> int:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
    return int(proc.returncode)


@pytest.mark.parametrize("station", ["avatar", pytest.param("input", marks=pytest.mark.slow)])
def test_a_second_station_on_the_same_store_refuses_to_start(tmp_path: Path, station: str) -> None:
    """Found: a second avatar opened the same SQLite store without any lock (both would run its queue)."""
    store = tmp_path / "state" / f"{station}.sqlite"
    first_port, second_port = _port(), _port()
    first = _start(station, _config(tmp_path / "a", station, store, first_port, "t"), tmp_path)
    second: subprocess.Popen[bytes] | None = None
    try:
        assert _wait(lambda: _status("GET", f"http://127.0.0.1:{first_port}/health") == 200), (
            tmp_path / "a" / f"{station}.log"
        ).read_text()
        second_config = _config(tmp_path / "b", station, store, second_port, "t")
        second = _start(station, second_config, tmp_path)
        assert second.wait(120) == 1
        log = second_config.with_suffix(".log").read_text()
        assert f"the store {store} is in use by another {station} station (pid {first.pid})" in log, log
        assert "Traceback" not in log
        assert _status("GET", f"http://127.0.0.1:{first_port}/health") == 200  # the first one goes on
        assert _stop(first) == 0
        second = _start(station, second_config, tmp_path)  # the lock died with its holder
        assert _wait(lambda: _status("GET", f"http://127.0.0.1:{second_port}/health") == 200)
        assert _stop(second) == 0
    finally:
        _stop(first)
        if second is not None:
            _stop(second)


def test_a_station_without_a_configured_token_generates_one_and_prints_it(tmp_path: Path) -> None:
    """Found: the default token is "" and then every POST was 403, even on loopback. Now one rule: every
    state-changing request needs a token; with none configured the station makes one at start, prints
    it and writes it (0600) to its state folder."""
    state, port = tmp_path / "state", _port()
    config = _config(tmp_path, "input", state / "input.sqlite", port)
    proc = _start("input", config, tmp_path)
    url = f"http://127.0.0.1:{port}/demonstrations"
    try:
        assert _wait(lambda: _status("GET", f"http://127.0.0.1:{port}/health") == 200)
        token_file = state / "input-http.token"
        token = token_file.read_text().strip()
        assert len(token) >= 24 and stat.S_IMODE(token_file.stat().st_mode) == 0o600
        assert f"the token of this run is {token}" in config.with_suffix(".log").read_text()
        assert _status("POST", url, None, b"{}") == 401
        assert _status("POST", url, "not-" + token, b"{}") == 403
        assert _status("POST", url, token, b"{}") == 422  # past the guard: an empty upload
    finally:
        assert _stop(proc) == 0
    assert not (state / "input-http.token").exists()  # the token was this run's


def _warn_in_a_child() -> None:  # a spawned process, as a farm worker is
    import numpy as np

    import common.scene  # noqa: F401 - applies the log route the parent's environment names

    xml = "<mujoco><worldbody><body><freejoint/><geom size='.1'/></body></worldbody></mujoco>"
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    data.qpos[0] = np.inf
    mujoco.mj_step(model, data)


def test_mujocos_log_goes_to_the_state_folder_in_the_station_and_its_children(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Found: MuJoCo wrote MUJOCO_LOG.TXT into whatever folder the daemon was started from."""
    cwd, state = tmp_path / "cwd", tmp_path / "state"
    cwd.mkdir()
    monkeypatch.chdir(cwd)
    config = InputConfig(
        store=state / "input.sqlite",
        zenoh=ZenohSettings(listen=[free_loopback_endpoint()]),
        http=InputHttp(port=_port(), token="t"),
        device={"enabled": False},
    )
    try:
        with InputDaemon(config):
            assert mujoco_log.current_log() == str(state / "MUJOCO_LOG.TXT")
            child = multiprocessing.get_context("spawn").Process(target=_warn_in_a_child)
            child.start()
            child.join(120)
            assert child.exitcode == 0
        text = (state / "MUJOCO_LOG.TXT").read_text()
        assert re.search(r"WARNING .*Nan, Inf or huge value in QPOS", text), text
        assert not (cwd / "MUJOCO_LOG.TXT").exists()
        assert mujoco_log.current_log() == mujoco_log.LOG_NAME and mujoco_log.ENV not in os.environ
    finally:
        mujoco_log.reset_log()
