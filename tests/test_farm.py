"""The robot farm: in process, on spawned workers and on Ray actors alike, bit for bit, through worker
deaths, timeouts and errors, refusing bad input and use after close.

Every test that takes ``farm`` (or ``backend``) runs once per backend through the same code: ``process``
(spawned workers) and ``ray`` (actors on a local Ray instance with 4 CPUs that this module opens, as an
application may, and shuts down at its end; the farms share it). What only Ray has (two nodes,
``ray.kill``, an unplaceable farm, the SIGTERM handler, the avatar daemon on a cluster) is in
``test_ray_farm.py``.
"""

from __future__ import annotations

import dataclasses
import os
import secrets
import signal
import subprocess
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pytest

from avatar_station.config import AvatarConfig
from avatar_station.farm import (
    Evaluator,
    FarmClosedError,
    FarmConfig,
    FarmError,
    FarmHealth,
    InProcessEvaluator,
    ProcessFarm,
    RayFarm,
    open_evaluator,
)
from avatar_station.farm.scheduler import Farm
from avatar_station.grasp_task import GraspLearning, GraspSetup, PerceptionUncertainty, grasp_problem
from common import dmp
from common.scene import DEFAULT_HAND_POSE, OBJECTS
from common.scripted_operator import scripted_demo, split_demo
from common.settings import SettingsError, parse_toml
from common.sim import GraspResult, GraspTiming

ROOT = Path(__file__).resolve().parents[1]
BOX = OBJECTS["box"].default_pose
BACKENDS = ("process", "ray")
LABELS = {"process": "processes (spawn)", "ray": "ray (local)"}
RAY_TOKEN = secrets.token_hex(32)
"""The authentication token of every Ray instance the tests start (here and in ``test_ray_farm.py``): a
process keeps the first token it used for all its later Ray connections."""


@dataclasses.dataclass(frozen=True)
class Demo:
    policy: dmp.Dmp
    timing: GraspTiming


def import_ray() -> ModuleType:
    """Ray (the ``ray`` extra, which ``make install`` installs): a skip without it, a failure under CI."""
    if os.environ.get("CI"):
        import ray

        return ray
    return pytest.importorskip("ray", reason="Ray is not installed (the ray extra: pip install -e '.[ray]')")


@pytest.fixture(scope="module")
def demo() -> Demo:
    reach, timing = split_demo(scripted_demo("box", BOX))
    return Demo(dmp.fit(reach.times, reach.poses), timing)


@pytest.fixture(scope="module")
def ray_instance() -> Iterator[ModuleType]:
    """A private local Ray instance (4 CPUs: the module's 2-actor farm and the tests' 1-actor farms fit
    beside it) with a fresh authentication token, its SIGTERM handler undone, shut down at the end."""
    ray = import_ray()
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("RAY_AUTH_TOKEN", RAY_TOKEN)
        mp.setenv("RAY_USAGE_STATS_ENABLED", "0")
        mp.delenv("RAY_AUTH_TOKEN_PATH", raising=False)
        mp.delenv("RAY_ADDRESS", raising=False)
        previous = signal.getsignal(signal.SIGTERM)
        ray.init(address="local", num_cpus=4, include_dashboard=False, configure_logging=False)
        signal.signal(signal.SIGTERM, previous)
        try:
            yield ray
        finally:
            ray.shutdown()


@pytest.fixture(scope="module", params=BACKENDS)
def backend(request: pytest.FixtureRequest) -> str:
    if request.param == "ray":
        request.getfixturevalue("ray_instance")
    return str(request.param)


def open_farm(backend: str, **settings: Any) -> Farm[Any]:
    """A farm of ``backend`` (Ray: on this process's Ray connection) with ``settings``."""
    farm = open_evaluator(FarmConfig(backend=backend, **settings))  # type: ignore[arg-type]
    assert isinstance(farm, ProcessFarm | RayFarm)
    return farm


@pytest.fixture(scope="module")
def farm(backend: str) -> Iterator[Farm[Any]]:
    with open_farm(backend, workers=2, seed=7) as f:
        yield f


@pytest.fixture(scope="module")
def local() -> Iterator[InProcessEvaluator]:
    with InProcessEvaluator() as e:
        yield e


def _batch(demo: Demo, n: int = 6, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``n`` copies of the demo's reach, the box up to 3 cm off in each (some grasp, some fail)."""
    trajectory = demo.policy.rollout()[1]
    objects = np.repeat(BOX[None], n, axis=0)
    objects[:, :2] += np.random.default_rng(seed).uniform(-0.03, 0.03, (n, 2))
    return np.repeat(trajectory[None], n, axis=0), objects


def _assert_identical(a: GraspResult, b: GraspResult) -> None:
    for f in dataclasses.fields(GraspResult):
        assert np.array_equal(getattr(a, f.name), getattr(b, f.name)), f.name


def _learning_costs(demo: Demo, evaluator: Evaluator, updates: int = 2) -> list[tuple[float, ...]]:
    """Costs of the first ``updates`` PI² updates of a grasp whose box is truly 5 cm off its perceived
    pose, on ``evaluator``."""
    true = BOX + np.array([0.0, 0.05, 0.0, 0.0, 0.0, 0.0])
    setup = GraspSetup(
        "box", DEFAULT_HAND_POSE, BOX, BOX, demo.timing, true, PerceptionUncertainty(position=0.05)
    )
    learning = GraspLearning(world="true", n_rollouts=4, goal_std=0.015)
    loop = grasp_problem(demo.policy, setup, evaluator, learning).loop(seed=3)
    loop.run(max_steps=updates)
    assert not loop.done  # the DMP alone fails here, so these are real learning updates
    return [(r.mean_cost, *r.rollout_costs, *r.reused_costs) for r in loop.history]


def kill_during_learning(
    demo: Demo, farm: Farm[Any], local: InProcessEvaluator, kill: Callable[[int, int], None]
) -> tuple[FarmHealth, FarmHealth]:
    """Learn on ``farm`` while ``kill(worker index, pid)`` takes out the worker that begins the first chunk
    of the second update: the costs must equal the undisturbed in-process run's, the lost chunk must run
    again during that batch, and the farm must have replaced the worker (same seed). Its health before
    and after."""
    undisturbed = _learning_costs(demo, local)
    chunks: list[int] = []
    farm.on_chunk_started = lambda index, pid: chunks.append(pid)
    try:
        assert _learning_costs(demo, farm) == undisturbed
    finally:
        farm.on_chunk_started = None
    started: list[int] = []
    killed: list[int] = []

    def kill_once(index: int, pid: int) -> None:
        started.append(pid)
        if len(started) == 3:  # the first chunk of the second update: mid-way through the run
            killed.append(pid)
            kill(index, pid)

    before = farm.health()
    farm.on_chunk_started = kill_once
    try:
        disturbed = _learning_costs(demo, farm)
    finally:
        farm.on_chunk_started = None
    assert disturbed == undisturbed
    assert len(started) == len(chunks) + 1  # the lost chunk was run again, during the batch
    after = farm.health()
    assert len(killed) == 1 and killed[0] not in farm.pids
    assert after.ok and after.restarts == before.restarts + 1
    assert [w.seed for w in after.workers] == [w.seed for w in before.workers]  # the replacement's too
    return before, after


def test_farm_equals_in_process_bit_for_bit_with_1_and_2_workers(
    demo: Demo, backend: str, farm: Farm[Any], local: InProcessEvaluator
) -> None:
    trajectories, objects = _batch(demo, 7)
    reference = local.evaluate("box", trajectories, demo.policy.dt, demo.timing, objects)
    assert 0 < reference.success.sum() < 7  # a batch with both outcomes
    with open_farm(backend, workers=1) as one:
        _assert_identical(one.evaluate("box", trajectories, demo.policy.dt, demo.timing, objects), reference)
        costs_one = _learning_costs(demo, one)
    _assert_identical(farm.evaluate("box", trajectories, demo.policy.dt, demo.timing, objects), reference)
    assert _learning_costs(demo, local) == costs_one == _learning_costs(demo, farm)


def test_a_worker_killed_mid_batch_is_replaced_and_its_rollouts_rerun(
    demo: Demo, farm: Farm[Any], local: InProcessEvaluator
) -> None:
    """SIGKILL by pid (a Ray actor's worker process runs on this host too)."""
    _, after = kill_during_learning(demo, farm, local, lambda index, pid: os.kill(pid, signal.SIGKILL))
    assert [w.seed for w in after.workers] == [7, 8]


def test_a_worker_that_raises_reports_to_the_caller_and_the_farm_lives_on(
    demo: Demo, farm: Farm[Any]
) -> None:
    trajectories, objects = _batch(demo, 4)
    bad = trajectories.copy()
    bad[3, 50:, 0] = 9.0  # leaves the scene: the worker's simulator refuses it
    pids = farm.pids
    with pytest.raises(ValueError, match="leave the scene") as info:
        farm.evaluate("box", bad, demo.policy.dt, demo.timing, objects)
    assert "roll-outs 2..3" in str(info.value) and any("Traceback" in n for n in info.value.__notes__)
    assert farm.pids == pids
    assert farm.evaluate("box", trajectories, demo.policy.dt, demo.timing, objects).fingers.shape == (4,)
    assert farm.health().ok


def test_an_interrupted_batch_leaves_the_farm_consistent(
    demo: Demo, farm: Farm[Any], local: InProcessEvaluator
) -> None:
    """The caller gives up mid-batch (here: its hook raises); the late answers of that batch are dropped
    and the next batch gets its own results. Health during a batch answers at once, without waiting."""
    trajectories, objects = _batch(demo, 6, seed=5)
    seen: list[FarmHealth] = []

    class Interrupt(Exception):
        pass

    def interrupt(index: int, pid: int) -> None:
        seen.append(farm.health())
        raise Interrupt

    farm.on_chunk_started = interrupt
    try:
        with pytest.raises(Interrupt):
            farm.evaluate("box", trajectories[::-1], demo.policy.dt, demo.timing, objects[::-1])
    finally:
        farm.on_chunk_started = None
    assert seen and any(w.busy for w in seen[0].workers)
    reference = local.evaluate("box", trajectories, demo.policy.dt, demo.timing, objects)
    _assert_identical(farm.evaluate("box", trajectories, demo.policy.dt, demo.timing, objects), reference)
    assert farm.health().ok


def test_a_chunk_that_keeps_killing_workers_fails_the_batch(demo: Demo, backend: str) -> None:
    """Here every worker overruns a tiny chunk timeout and is killed; after ``max_attempts`` the batch
    fails with FarmError, and the farm (its workers replaced) still serves what it can."""
    trajectories, objects = _batch(demo, 2)
    with open_farm(backend, workers=1, chunk_timeout=0.02, max_attempts=2) as slow:
        with pytest.raises(FarmError, match=r"lost with 2 (workers|actors) in a row .*timed out on a chunk"):
            slow.evaluate("box", trajectories, demo.policy.dt, demo.timing, objects)
        health = slow.health()
        assert health.ok and health.restarts == 2


def test_a_worker_that_cannot_start_in_time_fails_the_farm(backend: str) -> None:
    """No worker starts within 10 ms: each is killed and replaced, and after ``max_attempts`` the farm
    gives up opening with FarmError."""
    with pytest.raises(FarmError, match=r"failed to start 2 times .*timed out starting"):
        open_farm(backend, workers=1, start_timeout=0.01, max_attempts=2)


def test_bad_batches_are_refused_with_clear_errors(
    demo: Demo, farm: Farm[Any], local: InProcessEvaluator
) -> None:
    trajectories, objects = _batch(demo, 2)
    dt, timing = demo.policy.dt, demo.timing
    nan = trajectories.copy()
    nan[1, 7, 2] = np.nan
    cases = [
        (("box", trajectories[0], dt, timing, objects), "shape"),
        (("box", trajectories[..., :3], dt, timing, objects), "shape"),
        (("box", nan, dt, timing, objects), "NaN"),
        (("box", trajectories, 0.0, timing, objects), "dt"),
        (("box", trajectories, float("nan"), timing, objects), "dt"),
        (("box", trajectories, dt, timing, objects[:1]), "object_poses"),
        (("box", trajectories, dt, timing, objects + np.inf), "object_poses"),
        (("box", trajectories, dt, None, objects), "timing"),
        (("teapot", trajectories, dt, timing, objects), "unknown object"),
    ]
    batches = farm.health().batches
    evaluator: Evaluator
    for evaluator in (local, farm):
        for args, message in cases:
            with pytest.raises(ValueError, match=message):
                evaluator.evaluate(*args)  # type: ignore[arg-type]
    health = farm.health()
    assert health.ok and health.batches == batches  # refused before any worker saw them


def test_closed_evaluators_refuse_use(demo: Demo, backend: str) -> None:
    trajectories, objects = _batch(demo, 1)
    configs = [FarmConfig(workers=1, backend=backend)]  # type: ignore[arg-type]
    if backend == "process":
        configs.append(FarmConfig(workers=0))
    for config in configs:
        evaluator = open_evaluator(config)
        evaluator.close()
        evaluator.close()  # idempotent
        with pytest.raises(FarmClosedError, match="closed"):
            evaluator.evaluate("box", trajectories, demo.policy.dt, demo.timing, objects)
        assert evaluator.health().closed and not evaluator.health().ok
        if isinstance(evaluator, ProcessFarm | RayFarm):
            assert all(not w.alive and not w.ready for w in evaluator.health().workers)


def test_health_reports_workers_seeds_and_scenes(backend: str, farm: Farm[Any]) -> None:
    health = farm.health()
    assert health.ok and health.backend == LABELS[backend]
    assert all(w.alive and w.ready and not w.busy for w in health.workers)
    assert [w.seed for w in health.workers] == [7, 8]  # seed + index
    assert all(w.pid == pid for w, pid in zip(health.workers, farm.pids, strict=True))
    assert all((w.node is not None) == (backend == "ray") for w in health.workers)
    assert any("box/floating" in w.scenes for w in health.workers)
    assert sum(w.rollouts for w in health.workers) > 0 and health.batches > 0
    plain = health.to_plain()
    assert plain["workers"][0]["seed"] == 7 and isinstance(plain["workers"][0]["scenes"], list)


def test_the_config_model_is_validated_with_the_field_named() -> None:
    """One model: built directly (the farm's callers) or from the avatar's ``[farm]`` TOML table, with the
    same rules and the field named."""
    assert FarmConfig().backend == "process" and FarmConfig().ray_address is None
    cases: list[tuple[dict[str, Any], str]] = [
        ({"workers": -1}, "workers"),
        ({"workers": True}, "workers"),
        ({"scene": "moon"}, "scene"),
        ({"nthread": 0}, "nthread"),
        ({"chunk_timeout": 0.0}, "chunk_timeout"),
        ({"start_timeout": float("inf")}, "start_timeout"),
        ({"max_attempts": 0}, "max_attempts"),
        ({"backend": "dask"}, "backend\n.*'process' or 'ray'"),
        ({"backend": "ray", "workers": 0}, "backend 'ray' needs workers >= 1"),
        ({"backend": "ray", "ray_address": "ray://head:10001"}, "'local', 'auto' or 'host:port'"),
        ({"backend": "ray", "ray_address": "head:70000"}, "'local', 'auto' or 'host:port'"),
        ({"backend": "process", "ray_address": "auto"}, "only used with backend = 'ray'"),
        ({"wokers": 2}, "wokers"),
    ]
    for kwargs, message in cases:
        with pytest.raises(ValueError, match=message):
            FarmConfig(**kwargs)
    for address in ("local", "auto", "10.0.0.5:6379", "head.example:6379", "[::1]:6379"):
        assert FarmConfig(backend="ray", ray_address=address).ray_address == address
    with pytest.raises(ValueError, match="at least one worker"):
        ProcessFarm(FarmConfig(workers=0))
    assert isinstance(open_evaluator(FarmConfig(workers=0)), InProcessEvaluator)

    text = '[farm]\nworkers = 3\nbackend = "ray"\nray_address = "10.0.0.5:6379"\nchunk_timeout = 60\n'
    text += '[world]\nscene = "arm"\n'
    config = parse_toml(AvatarConfig, text, "avatar.toml")
    assert isinstance(config.farm, FarmConfig)
    assert config.farm == FarmConfig(
        workers=3, backend="ray", ray_address="10.0.0.5:6379", chunk_timeout=60.0, scene="arm"
    )
    bad = {
        '[farm]\nbackend = "ray"\nworkers = 0\n': "farm.backend: .*workers >= 1",
        '[farm]\nray_address = "auto"\n': "farm.ray_address: .*only used with backend = 'ray'",
        '[farm]\nbackend = "ray"\nray_address = "ray://head:10001"\n': "farm.ray_address: .*'host:port'",
        '[farm]\nbackend = "dask"\n': "farm.backend",
        '[farm]\nworkers = "2"\n': "farm.workers",
        '[farm]\nscene = "arm"\n': "farm.scene .* differs from world.scene",
    }
    for text, message in bad.items():
        with pytest.raises(SettingsError, match=message):
            parse_toml(AvatarConfig, text, "avatar.toml")


def test_a_farm_left_open_is_closed_at_exit() -> None:
    """The atexit safety net: an owner that forgets to close leaves no worker behind."""
    code = (
        "from avatar_station.farm import FarmConfig, ProcessFarm\n"
        "farm = ProcessFarm(FarmConfig(workers=1))\n"
        "print(farm.pids[0])\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120, check=True
    )
    pid = int(out.stdout.strip())
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)
