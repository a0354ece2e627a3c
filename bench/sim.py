"""Grasp roll-out speed against the physics limit: the same roll-outs stepped by MuJoCo alone, by the
simulator as it was (every roll-out to its end), by the simulator with early stop, and on the 2-worker farm.

Run: ``python bench/sim.py [--scene floating|arm|both] [--repeats 3] [--json]`` (part of ``make bench``).

The batch is what learning sends: the scripted box demonstration decoded for a perceived pose 4 cm off
in eight directions (the object stands where it truly is), each the noise-free roll-out and one with the
goal explored by 4 cm as a learner does: 16 four-second roll-outs (2 s reach, close, hold, lift, hold), a
mix of grasps and misses. Rows, all on that batch, taking turns repeat by repeat (so a change in the
machine's load hits them alike), each the best of ``--repeats`` turns after a warm-up turn (on a shared
machine the least disturbed turn is the closest to what the code does; the median is in the JSON):

- ``limit``: the physics limit, ``mujoco.rollout`` replaying the batch's precomputed controls with the
  sensors switched off (``mjDSBL_SENSOR``): no inverse kinematics, no episode building, no sensors, no cost,
  no per-roll-out Python; on 1 thread (``limit 2t``: 2 threads, what the farm's two cores compare with);
- ``python``: the same controls through a Python ``mj_setState`` + ``mj_step`` loop (``simulate_reference``);
- ``full``: the simulator as it was, on 1 thread, the batch's whole path (episode building with the
  arm's IK searching every first pose afresh, every roll-out to its end, evaluation);
- ``early``: the simulator as the farm's workers now run it (early stop, ``common.sim``; the arm's IK
  sharing work across roll-outs, ``common.arm``), 1 thread;
- ``farm full``: the 2-worker process farm with every roll-out run to its end
  (``MMT_FARM_EARLY_STOP=0``), the batch from the caller's side;
- ``farm``: the 2-worker process farm as it runs.

Per row: roll-outs/s, per core, ``limit_ratio`` (per core, against the limit on as many cores: ``limit``
or ``limit 2t``) and ``speedup_vs_full`` (against ``full``, or ``farm full`` for the farm); ``steps`` is
the share of the batch's physics steps simulated. The same ratios from CPU time (``cpu_limit_ratio``,
``cpu_speedup_vs_full``; ``per_cpu_second``: roll-outs per CPU second of this process and, for the farm,
its workers, median over the turns) hold still on a loaded machine, where the wall-clock ones swing with
other work; they leave out what CPU time cannot see (a farm's workers idling while they wait). Targets
(issue "adaptation faster than the link"): the farm ≥ 0.8 × the limit and ≥ 1.5 × the full roll-outs.
``--json`` prints one JSON object per row.

The closing note profiles one roll-out (the noise-free one 4 cm off): MuJoCo's own timers of a stepped
roll-out (collision, constraint solver, the rest of the step) scaled to its native time, the episode's
building (the arm's IK, the controls) and the evaluation (Python) for a batch of 1 and per roll-out in the
farm's chunks. The machine's load average is printed: other work on it skews every rate.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import json
import math
import os
import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import mujoco
import mujoco.rollout
import numpy as np

from avatar_station.farm import FarmConfig, ProcessFarm
from avatar_station.farm.base import EARLY_STOP_ENV
from common import dmp
from common.scene import OBJECTS, Scene, build_scene
from common.scripted_operator import scripted_demo, split_demo
from common.sim import (
    IK_STRIDE,
    Episode,
    GraspSimulator,
    GraspTiming,
    build_episode,
    commanded_poses,
    evaluate,
    simulate_reference,
)

TARGET = "box"
ERROR = 0.04
GOAL_STD = 0.04


@dataclass(frozen=True, eq=False)
class Batch:
    """A learning-like batch: reach trajectories, their step, the grasp timing and the true object poses."""

    trajectories: np.ndarray
    dt: float
    timing: GraspTiming
    objects: np.ndarray

    @property
    def size(self) -> int:
        return int(self.trajectories.shape[0])


def learning_batch(directions: int = 8, seed: int = 0) -> Batch:
    """The box demonstration decoded for a perceived pose ``ERROR`` off in ``directions`` directions, each
    noise-free and with the goal explored by ``GOAL_STD`` (module docstring)."""
    true = OBJECTS[TARGET].default_pose
    reach, timing = split_demo(scripted_demo(TARGET, true))
    policy = dmp.fit(reach.times, reach.poses)
    rng = np.random.default_rng(seed)
    trajectories = []
    for k in range(directions):
        angle = 2.0 * math.pi * k / directions
        perceived = true.copy()
        perceived[:2] -= ERROR * np.array([math.cos(angle), math.sin(angle)])
        start, goal = policy.retarget(true, perceived)
        decoded = replace(policy, start=start, goal=goal)
        goals = np.repeat(goal[None], 2, axis=0)
        goals[1, :2] += rng.normal(0.0, GOAL_STD, 2)
        trajectories.append(decoded.rollout_batch(np.repeat(decoded.weights[None], 2, axis=0), goals))
    traj = np.concatenate(trajectories)
    return Batch(traj, policy.dt, timing, np.repeat(true[None], traj.shape[0], axis=0))


def physics_only(scene: Scene) -> mujoco.MjModel:
    """The scene's model with the sensors switched off: what the physics needs and nothing else."""
    model = copy.copy(scene.model)
    model.opt.disableflags |= int(mujoco.mjtDisableBit.mjDSBL_SENSOR)
    return model


class Limit:
    """``mujoco.rollout`` of an episode's precomputed controls on the sensor-less model (no outputs)."""

    def __init__(self, scene: Scene, episode: Episode, nthread: int) -> None:
        self.model = physics_only(scene)
        self.episode = episode
        self.data = [mujoco.MjData(self.model) for _ in range(nthread)]
        self.pool = mujoco.rollout.Rollout(nthread=nthread if nthread > 1 else 0)

    def __call__(self) -> None:
        ep = self.episode
        b = ep.control.shape[0]
        self.pool.rollout(
            [self.model] * b,
            self.data,
            ep.initial_state,
            ep.control,
            control_spec=ep.control_spec,
            skip_checks=True,
            nstep=ep.nstep,
            chunk_size=max(1, b // (len(self.data) * 4)) if len(self.data) > 1 else None,
        )

    def close(self) -> None:
        self.pool.close()


def table(kind: str, repeats: int) -> tuple[list[dict[str, Any]], list[str]]:
    """The rows of one scene kind and its lines."""
    scene = build_scene(TARGET, objects=[TARGET], scene=kind)
    batch = learning_batch()
    args = (batch.trajectories, batch.dt, batch.timing, batch.objects)
    episode = build_episode(scene, *args)
    before = build_scene(TARGET, objects=[TARGET], scene=kind)  # its own arm model: no shared IK cache
    full = GraspSimulator(before)
    early = GraspSimulator(scene, early_stop=True)
    limits = {1: Limit(scene, episode, 1), 2: Limit(scene, episode, 2)}
    python_ep = Episode(
        episode.initial_state[:2], episode.control[:2], episode.close_step, episode.control_spec
    )
    outcome = full.run(*args)
    with contextlib.ExitStack() as stack:
        farm = stack.enter_context(ProcessFarm(FarmConfig(workers=2, scene=kind)))
        os.environ[EARLY_STOP_ENV] = "0"  # the workers started now inherit it
        try:
            farm_full = stack.enter_context(ProcessFarm(FarmConfig(workers=2, scene=kind)))
        finally:
            del os.environ[EARLY_STOP_ENV]
        stack.callback(full.close)
        stack.callback(early.close)
        for lim in limits.values():
            stack.callback(lim.close)
        runs: dict[str, tuple[Callable[[], object], int, int]] = {  # name: (run, roll-outs, cores)
            "limit": (limits[1], batch.size, 1),
            "limit 2t": (limits[2], batch.size, 2),
            "python": (lambda: simulate_reference(scene, python_ep), 2, 1),
            "full": (lambda: as_before(before, full, args), batch.size, 1),
            "early": (lambda: early.run(*args), batch.size, 1),
            "farm full": (lambda: farm_full.evaluate(TARGET, *args), batch.size, 2),
            "farm": (lambda: farm.evaluate(TARGET, *args), batch.size, 2),
        }
        workers = {"farm": farm.pids, "farm full": farm_full.pids}
        samples: dict[str, list[float]] = {name: [] for name in runs}
        cpu: dict[str, list[float]] = {name: [] for name in runs}
        steps = (early.steps, early.rollouts)
        for turn in range(repeats + 1):
            for name, (fn, _, _) in runs.items():
                pids = workers.get(name, ())
                cpu0 = time.process_time() + _cpu_seconds(pids)
                started = time.perf_counter()
                fn()
                if turn:  # turn 0 warms up (thread pools, caches, the farm's scenes)
                    samples[name].append(time.perf_counter() - started)
                    cpu[name].append(time.process_time() + _cpu_seconds(pids) - cpu0)
            if turn == 0:
                steps = (early.steps, early.rollouts)
        simulated = (early.steps - steps[0]) / ((early.rollouts - steps[1]) * episode.nstep)
    rate = {name: n / min(samples[name]) for name, (_, n, _) in runs.items()}
    median = {name: n / statistics.median(samples[name]) for name, (_, n, _) in runs.items()}
    per_core = {name: rate[name] / runs[name][2] for name in runs}
    per_cpu = {name: n / statistics.median(cpu[name]) for name, (_, n, _) in runs.items()}
    rows = []
    for name in runs:
        cores = runs[name][2]
        base = "farm full" if name.startswith("farm") else "full"
        rows.append(
            {
                "scene": kind,
                "row": name,
                "batch": runs[name][1],
                "cores": cores,
                "rollouts_per_s": round(rate[name], 3),
                "median_rollouts_per_s": round(median[name], 3),
                "per_core": round(per_core[name], 3),
                "limit_ratio": round(per_core[name] / per_core["limit" if cores == 1 else "limit 2t"], 3),
                "speedup_vs_full": round(rate[name] / rate[base], 3),
                "steps": round(simulated if name in ("early", "farm") else 1.0, 3),
                "per_cpu_second": round(per_cpu[name], 3),
                "cpu_limit_ratio": round(per_cpu[name] / per_cpu["limit" if cores == 1 else "limit 2t"], 3),
                "cpu_speedup_vs_full": round(per_cpu[name] / per_cpu[base], 3),
            }
        )
    failures = int((~outcome.success).sum())
    lines = [
        f"scene: {kind}, {TARGET} alone; {episode.nstep * scene.model.opt.timestep:.1f} s roll-outs; "
        f"batch of {batch.size} ({failures} fail: the perceived pose {100 * ERROR:g} cm off, goal explored "
        f"{100 * GOAL_STD:g} cm)",
        f"{'row':>9} {'batch':>5} {'cores':>5} {'roll-outs/s':>11} {'per core':>8} {'limit_ratio':>11} "
        f"{'speedup_vs_full':>15} {'steps':>6}",
    ]
    lines[-1] += f" {'per CPU s':>9} {'CPU: limit':>10} {'CPU: vs full':>12}"
    for r in rows:
        lines.append(
            f"{r['row']:>9} {r['batch']:>5} {r['cores']:>5} {r['rollouts_per_s']:>11.2f} "
            f"{r['per_core']:>8.2f} {r['limit_ratio']:>10.2f}× {r['speedup_vs_full']:>14.2f}× "
            f"{r['steps']:>6.2f} {r['per_cpu_second']:>9.2f} {r['cpu_limit_ratio']:>9.2f}× "
            f"{r['cpu_speedup_vs_full']:>11.2f}×"
        )
    farm_row = rows[-1]
    lines.append(
        f"farm: {farm_row['limit_ratio']:.2f}× the physics limit on 2 cores (target ≥ 0.80×), "
        f"{farm_row['speedup_vs_full']:.2f}× the farm's full roll-outs and "
        f"{rate['farm'] / (2 * rate['full']):.2f}× twice the simulator as it was (target ≥ 1.50×); "
        f"native {rate['full'] / rate['python']:.2f}× the Python loop"
    )
    return rows, lines


def as_before(scene: Scene, sim: GraspSimulator, args: tuple[Any, ...]) -> object:
    """``sim.run`` (no early stop) with the arm's IK searching the first pose afresh, as before it kept
    them: the same arithmetic as the simulator before this work."""
    if scene.arm is not None:
        scene.arm._starts.clear()
    return sim.run(*args)


def profile(kind: str) -> tuple[list[dict[str, Any]], list[str]]:
    """Where one roll-out's time goes (module docstring)."""
    scene = build_scene(TARGET, objects=[TARGET], scene=kind)
    batch = learning_batch(directions=1)
    one = (batch.trajectories[:1], batch.dt, batch.timing, batch.objects[:1])
    four = (
        np.repeat(batch.trajectories[:1], 4, axis=0) + _wiggle(4),
        batch.dt,
        batch.timing,
        np.repeat(batch.objects[:1], 4, axis=0),
    )
    build_episode(scene, *one)  # warm-up (and the arm's first-pose search, kept afterwards)
    prep_one = _best(lambda: build_episode(scene, *one), 3)
    prep_four = _best(lambda: build_episode(scene, *four), 3) / 4
    episode = build_episode(scene, *one)
    with GraspSimulator(scene) as sim:
        sim.rollout(episode)
        native = _best(lambda: sim.rollout(episode), 3)
        sensordata, _ = sim.rollout(episode)
    python = _best(lambda: evaluate(scene, sensordata, episode.close_step, ik=episode.ik), 5)
    m = scene.model
    d = mujoco.MjData(m)
    mujoco.mj_setState(m, d, episode.initial_state[0], mujoco.mjtState.mjSTATE_FULLPHYSICS)
    for t in range(episode.nstep):
        mujoco.mj_setState(m, d, episode.control[0, t], episode.control_spec)
        mujoco.mj_step(m, d)
    timer = mujoco.mjtTimer
    total = d.timer[timer.mjTIMER_STEP].duration
    share = {
        "collision": d.timer[timer.mjTIMER_POS_COLLISION].duration / total,
        "constraint solver": d.timer[timer.mjTIMER_CONSTRAINT].duration / total,
    }
    share["other physics"] = 1.0 - sum(share.values())
    ik, control = 0.0, prep_one
    if scene.arm is not None:  # each part timed on its own (a difference of two timings can go negative)
        ik = _best(lambda: _track(scene, one), 3)
        q = _track(scene, one)
        control = _best(lambda: _arm_controls(scene, one, q), 3)
    parts = {name: s * native for name, s in share.items()}
    parts["IK (batch of 1)"] = ik
    parts["control (episode)"] = control
    parts["python (evaluate)"] = python
    whole = sum(parts.values())
    rows = [
        {"scene": kind, "row": "profile", "part": name, "ms": round(1e3 * v, 2), "share": round(v / whole, 3)}
        for name, v in parts.items()
    ]
    rows.append(
        {
            "scene": kind,
            "row": "profile",
            "part": "episode per roll-out in chunks of 4",
            "ms": round(1e3 * prep_four, 2),
        }
    )
    lines = [f"profile of one roll-out ({kind}): {1e3 * whole:.0f} ms"]
    lines += [f"  {name:<22} {1e3 * v:8.1f} ms {100 * v / whole:5.1f} %" for name, v in parts.items()]
    lines.append(f"  (episode building per roll-out in the farm's chunks of 4: {1e3 * prep_four:.1f} ms)")
    return rows, lines


def _track(scene: Scene, args: tuple[Any, ...]) -> np.ndarray:
    """The arm's IK of a batch as ``build_episode`` runs it (its commanded poses, then ``track``): the
    joint positions at every step."""
    assert scene.arm is not None
    traj, dt, timing = args[0], args[1], args[2]
    h = float(scene.model.opt.timestep)
    poses, _, _ = commanded_poses(traj, dt, timing, h)
    return scene.arm.track(np.concatenate([traj[:, :1], poses], axis=1), h, IK_STRIDE)[0]


def _arm_controls(scene: Scene, args: tuple[Any, ...], q: np.ndarray) -> None:
    """The rest of the arm's episode building as ``build_episode`` runs it, given the IK's joints ``q``:
    the commanded poses and grip, the hand's and the joint servos' controls, the initial states."""
    assert scene.arm is not None
    traj, dt, timing, objects = args
    h = float(scene.model.opt.timestep)
    poses, grips, _ = commanded_poses(traj, dt, timing, h)
    control = np.empty((poses.shape[0], poses.shape[1], scene.nu))
    hand = scene.grip_to_ctrl(grips)
    control[:, :, : hand.shape[-1]] = hand[None]
    control[:, :, scene.arm.ctrl_adr] = scene.arm.joint_controls(q, h)[:, 1:]
    scene.initial_states(traj[:, 0, :], objects, arm_qpos=q[:, 0])


def _cpu_seconds(pids: tuple[int | None, ...]) -> float:
    """The CPU seconds (user and system) the processes ``pids`` have used so far (Linux ``/proc``)."""
    total = 0.0
    for pid in pids:
        with contextlib.suppress(OSError, ValueError, IndexError):
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
            total += (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return total


def _wiggle(b: int) -> np.ndarray:
    """Small different offsets per roll-out (after the start), so a chunk's IK has distinct rows."""
    ramp = np.linspace(0.0, 1.0, learning_batch(directions=1).trajectories.shape[1])[None, :, None]
    return np.random.default_rng(1).normal(0.0, 0.002, (b, 1, 6)) * ramp


def _best(fn: Callable[[], object], repeats: int) -> float:
    """The best of ``repeats`` timings of ``fn`` (seconds; the least disturbed by other work)."""
    samples = []
    for _ in range(repeats):
        started = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - started)
    return min(samples)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", choices=["floating", "arm", "both"], default="both")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--json", action="store_true", help="one JSON object per row")
    parser.add_argument("--no-profile", action="store_true", help="leave out the profile of one roll-out")
    args = parser.parse_args()
    kinds = ["floating", "arm"] if args.scene == "both" else [args.scene]
    load = [round(x, 2) for x in os.getloadavg()]
    if not args.json:
        print(f"load average before: {' '.join(f'{x:.2f}' for x in load)} on {os.cpu_count()} cores")
    notes: list[str] = []
    for kind in kinds:
        rows, lines = table(kind, args.repeats)
        if not args.no_profile:
            prof_rows, prof_lines = profile(kind)
            rows += prof_rows
            notes += prof_lines
        for r in rows:
            if args.json:
                print(json.dumps({**r, "load": load}), flush=True)
        if not args.json:
            print("\n".join(lines), end="\n\n", flush=True)
    if not args.json:
        print("\n".join(notes))
        print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
