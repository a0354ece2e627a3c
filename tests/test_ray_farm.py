"""The Ray farm on a real two-node Ray cluster: spread over both nodes and bit for bit as in process,
through actor deaths (``ray.kill`` and SIGKILL), an unplaceable farm, keeping the daemon's SIGTERM
handler, ending the connection it opened, and the real avatar daemon running a job on it.

What every backend must do (bit-identical results, worker deaths, timeouts, bad input, close) is tested
for Ray and for processes through the same code in ``test_farm.py``.

The cluster is started once for the module with Ray's own CLI: ``ray start --head --block`` and a second
``ray start --address=… --block`` joined to it, one CPU each, on loopback, with a private temp dir and a
fresh authentication token, each CLI in its own session. Teardown stops them with SIGTERM (``--block``
then stops what it started), SIGKILLs by pid whatever of those two sessions is still alive, and checks
that nothing of them is left. It never runs ``ray stop``, which would stop every Ray on the machine.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib.util
import json
import os
import queue
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from collections.abc import Callable, Iterator
from pathlib import Path
from types import ModuleType

import pytest

from avatar_station.config import AvatarConfig
from avatar_station.daemon import AvatarDaemon
from avatar_station.farm import (
    FarmClosedError,
    FarmConfig,
    FarmError,
    InProcessEvaluator,
    RayFarm,
    RayUnavailableError,
    open_evaluator,
)
from common import codec, dmp, keys
from common.messages import JobResult, TaskSettings
from common.scene import OBJECTS
from common.scripted_operator import scripted_demo, split_demo
from common.settings import parse_toml
from common.transport import Transport
from common.zenoh_config import ZenohSettings, free_loopback_endpoint, wait_matching
from input_station.demo_files import encode_job
from input_station.scenario import stop_process
from tests.test_farm import RAY_TOKEN, Demo, _assert_identical, _batch, import_ray, kill_during_learning

BOX = OBJECTS["box"].default_pose
START_TIMEOUT = 120.0  # seconds for a node to come up on a loaded 2-core machine
STOP_TIMEOUT = 30.0


@dataclasses.dataclass
class Cluster:
    """A running two-node cluster: the head's GCS address and the ``ray start`` processes (head first)."""

    address: str
    nodes: list[subprocess.Popen[bytes]]
    temp_dir: Path

    def logs(self) -> str:
        return "\n".join(
            f"--- {p.name}\n{p.read_text(errors='replace')[-3000:]}"
            for p in sorted(self.temp_dir.glob("*.log"))
        )


def _ray_cli() -> list[str]:
    """The ``ray`` console script installed beside this interpreter, else the same entry point run by it."""
    script = Path(sys.executable).with_name("ray")
    if script.exists():
        return [str(script)]
    return [sys.executable, "-c", "from ray.scripts.scripts import main; main()"]


def _session_processes(sessions: set[int]) -> list[tuple[int, str]]:
    """Live (not zombie) processes whose session id is one of ``sessions``: what our CLIs started."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        name = stat[stat.index("(") + 1 : stat.rindex(")")]
        state, _ppid, _pgrp, session = stat[stat.rindex(")") + 2 :].split()[:4]
        if int(session) in sessions and state != "Z":
            found.append((int(entry.name), name))
    return found


def _start_node(
    args: list[str], log: Path, env: dict[str, str], cluster: Cluster, wait_for_port: int | None
) -> None:
    with log.open("wb") as out:
        process = subprocess.Popen(
            [*_ray_cli(), "start", *args],
            stdout=out,
            stderr=subprocess.STDOUT,
            env=env,
            start_new_session=True,
        )
    cluster.nodes.append(process)
    if wait_for_port is None:
        return
    end = time.monotonic() + START_TIMEOUT
    while True:
        if process.poll() is not None:
            raise RuntimeError(f"ray start --head exited with {process.returncode}:\n{cluster.logs()}")
        with contextlib.suppress(OSError), socket.create_connection(("127.0.0.1", wait_for_port), 0.5):
            return
        if time.monotonic() > end:
            raise RuntimeError(f"the head's GCS did not listen within {START_TIMEOUT} s:\n{cluster.logs()}")
        time.sleep(0.2)


def _stop(cluster: Cluster) -> list[tuple[int, str]]:
    """SIGTERM the CLIs (worker node first), then SIGKILL by pid what is left of their sessions; what
    survives (nothing, or the assertion below fails)."""
    sessions = {p.pid for p in cluster.nodes}
    for process in reversed(cluster.nodes):
        stop_process(process, STOP_TIMEOUT)
    end = time.monotonic() + STOP_TIMEOUT
    while (left := _session_processes(sessions)) and time.monotonic() < end:
        for pid, _name in left:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        time.sleep(0.2)
    return _session_processes(sessions)


@pytest.fixture(scope="module")
def ray_module() -> ModuleType:
    return import_ray()


@pytest.fixture(scope="module")
def cluster(ray_module: ModuleType, free_port: Callable[[], int]) -> Iterator[Cluster]:
    temp_dir = Path(tempfile.mkdtemp(prefix="mmt-ray-"))  # short: Ray's unix socket paths live under it
    token = RAY_TOKEN  # fresh for this test run, and the one this process's Ray connections all use
    env = {k: v for k, v in os.environ.items() if k not in ("RAY_ADDRESS", "RAY_AUTH_TOKEN_PATH")}
    env.update(RAY_AUTH_TOKEN=token, RAY_USAGE_STATS_ENABLED="0")
    port = free_port()
    cluster = Cluster(f"127.0.0.1:{port}", [], temp_dir)
    common = [
        "--block",
        "--num-cpus=1",
        "--node-ip-address=127.0.0.1",
        f"--temp-dir={temp_dir}",
        "--disable-usage-stats",
        "--include-log-monitor=false",
        "--object-store-memory=150000000",
        "--min-worker-port=0",  # 0 and 0: workers take ports the OS picks (two raylets share this host)
        "--max-worker-port=0",
    ]
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("RAY_AUTH_TOKEN", token)  # this process is the driver: it needs the cluster's token
        mp.delenv("RAY_AUTH_TOKEN_PATH", raising=False)
        mp.delenv("RAY_ADDRESS", raising=False)
        try:
            head = [
                "--head",
                f"--port={port}",
                "--include-dashboard=false",
                f"--dashboard-agent-listen-port={free_port()}",
            ]
            if importlib.util.find_spec("grpc") is not None:
                # Ray Client's server (installed with ray[default] or ray[client]) would take port 10001;
                # the plain ray package has none, and refuses the option.
                head.append(f"--ray-client-server-port={free_port()}")
            _start_node([*head, *common], temp_dir / "head.log", env, cluster, port)
            worker = [f"--address={cluster.address}", f"--dashboard-agent-listen-port={free_port()}"]
            _start_node([*worker, *common], temp_dir / "worker.log", env, cluster, None)
            yield cluster
        finally:
            left = _stop(cluster)
            shutil.rmtree(temp_dir, ignore_errors=True)
            assert not left, f"Ray processes outlived the cluster's teardown: {left}"


@pytest.fixture(scope="module")
def demo() -> Demo:
    reach, timing = split_demo(scripted_demo("box", BOX))
    return Demo(dmp.fit(reach.times, reach.poses), timing)


@pytest.fixture(scope="module")
def local() -> Iterator[InProcessEvaluator]:
    with InProcessEvaluator() as e:
        yield e


OPENING: dict[str, object] = {}  # what the farm fixture saw while opening the module's farm


def _daemon_sigterm(signum: int, frame: object) -> None:
    """Stands in for a daemon's SIGTERM handler (never called)."""


@pytest.fixture(scope="module")
def farm(cluster: Cluster) -> Iterator[RayFarm]:
    config = FarmConfig(
        workers=2, seed=7, backend="ray", ray_address=cluster.address, start_timeout=START_TIMEOUT
    )
    previous = signal.signal(signal.SIGTERM, _daemon_sigterm)
    try:
        evaluator = open_evaluator(config)
        OPENING["sigterm"] = signal.getsignal(signal.SIGTERM)
    finally:
        signal.signal(signal.SIGTERM, previous)
    assert isinstance(evaluator, RayFarm)
    try:
        yield evaluator
    finally:
        evaluator.close()


# ---------------------------------------------------------------------------------------------- no cluster
def test_without_ray_installed_the_ray_backend_says_how_to_get_it(monkeypatch: pytest.MonkeyPatch) -> None:
    """Before any Ray connection of this module: ``import ray`` is made to fail, as without the extra."""
    monkeypatch.setitem(sys.modules, "ray", None)
    with pytest.raises(RayUnavailableError, match=r"pip install .*\[ray\]"):
        open_evaluator(FarmConfig(backend="ray", workers=1))


# -------------------------------------------------------------------------------------- on the cluster
def test_the_actors_are_spread_over_both_nodes_and_equal_in_process_bit_for_bit(
    demo: Demo, farm: RayFarm, local: InProcessEvaluator, ray_module: ModuleType
) -> None:
    trajectories, objects = _batch(demo, 7)
    reference = local.evaluate("box", trajectories, demo.policy.dt, demo.timing, objects)
    assert 0 < reference.success.sum() < 7  # a batch with both outcomes
    _assert_identical(farm.evaluate("box", trajectories, demo.policy.dt, demo.timing, objects), reference)
    nodes = [n for n in ray_module.nodes() if n["Alive"]]
    assert len(nodes) == 2, nodes
    assert sorted(map(str, farm.nodes)) == sorted(n["NodeID"] for n in nodes)  # one actor on each node
    health = farm.health()
    assert health.ok and health.backend.startswith("ray (127.0.0.1:")
    assert [w.seed for w in health.workers] == [7, 8]
    assert all(w.alive and w.ready and not w.busy and w.node for w in health.workers)
    assert health.to_plain()["workers"][0]["node"] == farm.nodes[0]


def test_opening_the_farm_keeps_the_daemons_sigterm_handler(farm: RayFarm) -> None:
    """``ray.init`` installs its own SIGTERM handler; the farm puts the daemon's back."""
    assert OPENING["sigterm"] is _daemon_sigterm


@pytest.mark.parametrize("how", ["ray.kill", "SIGKILL"])
def test_an_actor_killed_mid_batch_is_replaced_on_the_freed_node(
    demo: Demo, farm: RayFarm, local: InProcessEvaluator, ray_module: ModuleType, how: str
) -> None:
    """Killed through Ray or by its pid (both nodes run on this host), mid-way through learning: the costs
    are the undisturbed in-process run's, and the replacement takes the CPU the dead actor freed."""

    def kill(index: int, pid: int) -> None:
        if how == "ray.kill":
            ray_module.kill(farm.actors[index], no_restart=True)
        else:
            os.kill(pid, signal.SIGKILL)

    before, after = kill_during_learning(demo, farm, local, kill)
    assert [w.seed for w in after.workers] == [7, 8]
    assert sorted(map(str, farm.nodes)) == sorted(str(w.node) for w in before.workers)


def test_a_farm_the_cluster_cannot_place_fails_to_start_clearly(
    cluster: Cluster, farm: RayFarm, caplog: pytest.LogCaptureFixture
) -> None:
    """The module's farm holds both CPUs, so a second farm's actors can never be placed: each start-up
    times out, is retried on a fresh actor, and the farm gives up with FarmError; the first farm and the
    shared connection are untouched."""
    config = FarmConfig(
        workers=3, backend="ray", ray_address=cluster.address, start_timeout=1.0, max_attempts=2
    )
    with pytest.raises(FarmError, match="failed to start 2 times"):
        RayFarm(config)
    assert "3 actors need 3 CPUs but the cluster has 2" in caplog.text
    assert farm.health().ok


def test_after_close_the_farm_refuses_use(demo: Demo, farm: RayFarm, ray_module: ModuleType) -> None:
    """Last on the module's farm: closing it kills its actors and ends the connection it opened."""
    trajectories, objects = _batch(demo, 1)
    farm.close()
    farm.close()  # idempotent
    with pytest.raises(FarmClosedError, match="closed"):
        farm.evaluate("box", trajectories, demo.policy.dt, demo.timing, objects)
    health = farm.health()
    assert health.closed and not health.ok
    assert not ray_module.is_initialized()


def _result_of(link: Transport, job_id: str, timeout: float) -> JobResult:
    """The first JobResult for ``job_id`` that arrives on ``link`` within ``timeout`` seconds."""
    end = time.monotonic() + timeout
    while (left := end - time.monotonic()) > 0:
        try:
            item = link.inbox.get(timeout=left)
        except queue.Empty:
            break
        if item is not None and item.key == keys.job_result(job_id):
            return codec.decode(item.payload, expect=JobResult)
    raise AssertionError(f"no result for job {job_id} within {timeout} s")


@pytest.mark.timeout(900)
def test_the_avatar_daemon_learns_and_deploys_a_job_on_the_ray_farm(
    cluster: Cluster, farm: RayFarm, ray_module: ModuleType, tmp_path: Path, free_port: Callable[[], int]
) -> None:
    """With the module's farm closed (the cluster's two CPUs are free): the real avatar daemon, its
    settings parsed from TOML with ``farm.backend = "ray"`` on the cluster's address, its Zenoh session
    listening on loopback. A job whose box moved (10, 5) cm and is perceived 4 cm off (the DMP alone misses)
    comes in over Zenoh as the input station sends it; the daemon learns on the Ray actors, deploys, and
    the result comes back over Zenoh; its /health shows the Ray farm that did the work."""
    farm.close()
    endpoint = free_loopback_endpoint()
    port = free_port()
    text = (
        f'store = "{tmp_path / "avatar.sqlite"}"\n'
        f'[zenoh]\nlisten = ["{endpoint}"]\n'
        f"[http]\nport = {port}\n"
        f'[farm]\nworkers = 2\nbackend = "ray"\nray_address = "{cluster.address}"\n'
        f"start_timeout = {START_TIMEOUT}\n"
        "[world]\nshift = [0.10, 0.05]\nperception_error = 0.04\nperception_seed = 2\nuncertainty = 0.04\n"
        "[pipeline]\ncheck_success = 0.75\n"  # a robust plan: the DMP alone grasps in a third of the draws
    )
    config = parse_toml(AvatarConfig, text, "avatar.toml")  # what the daemon's command line does
    task = TaskSettings(exploration_goal=0.01, max_updates=40, max_attempts=3, seed=2)
    request = encode_job(scripted_demo("box"), "box", [0.0, 0.0, 0.035, 0.0, 0.0, 0.0], task=task)
    with (
        AvatarDaemon(config) as daemon,
        Transport(ZenohSettings(mode="client", connect=[endpoint])) as link,
    ):
        assert isinstance(daemon.pipeline and daemon.pipeline.evaluator, RayFarm)
        link.subscribe(keys.job_down_all(request.job_id))
        publisher = link.publisher(keys.job_request(request.job_id))
        assert wait_matching(publisher, 30.0), "the avatar's job subscriber is not visible"
        publisher.put(codec.encode(request))
        result = _result_of(link, request.job_id, timeout=600.0)
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/health", timeout=30) as response:
            health = json.loads(response.read())
        alive = sorted(n["NodeID"] for n in ray_module.nodes() if n["Alive"])
    assert result.state == "succeeded" and result.success, result
    assert result.update_count >= 1  # it learned: the DMP alone failed in simulation
    report = health["farm"]
    assert report["ok"] and report["backend"] == f"ray ({cluster.address})"
    assert report["batches"] >= 1 + result.update_count and report["rollouts"] >= 8 * result.update_count
    assert sorted(w["node"] for w in report["workers"]) == alive  # one actor on each node
    assert all(w["rollouts"] > 0 for w in report["workers"])  # both did work
    assert not ray_module.is_initialized()  # closing the daemon closed its farm and its connection
