"""The first end-to-end demo: demonstrate a grasp, encode it as DMPs, move the object, decode, simulate.

``python -m avatar_station.demo [--task grasp|place|tower] [--object box|cylinder|cube] [--shift DX DY]
[--scene floating|arm] [--learn] [--render FILE.png] [--json]``

1. The scripted operator demonstrates a top grasp of the object at its default pose (the input station's
   local model).
2. The reach (up to the grip starting to close) is encoded as six DMPs; the rest becomes a grasp timing.
3. The object is moved by ``--shift`` (metres, x and y); the DMP is decoded with the goal transform
   (the demonstrated goal re-expressed in the object's new frame), or without it (``--no-transform``).
4. The decoded trajectory is simulated in the world where the object now stands, and the outcome (fingers
   in contact, lift, table force, cost) is printed; ``--json`` prints exactly one JSON object instead.
   ``--scene arm`` puts the hand on the 7-DoF arm (:mod:`common.arm`), which follows the trajectory by
   inverse kinematics and reports its residual; the default is the floating hand.
5. ``--render FILE.png`` saves an offscreen picture of the final grasp (``MUJOCO_GL=egl`` on a headless
   machine; it is the default here when unset).

``--task place`` or ``--task tower`` demonstrates a task of several steps instead
(docs/architecture.md#tasks-of-several-steps): the
scripted operator puts cube1 on the pad, or builds the tower (cube2 on cube1, cube3 on cube2) in one
continuous motion; the input station's cutter (``input_station.steps``) cuts it into steps where the grip
changes and encodes each as DMPs; ``--shift`` moves the support (the pad, or the tower's base cube) after
the demonstration; the avatar's planner (``avatar_station.task_plan``) decodes each step against its
reference object where the simulation has it when the step begins and simulates the whole sequence (the
floating hand only). ``--learn`` learns the steps that fail (PI²). ``--json`` prints ``success``,
``steps`` (a list of ``{kind, object, success, …}``) and the measured quantities; ``--render`` saves a
strip of the task being done (the start and the end of every step). For the grasp, ``steps`` has its one
step.

Exit status: 0 when the grasp (or the task) succeeds, 1 when it fails, 2 on bad arguments, 3 when
``--render`` cannot create an offscreen GL context here (any other error while drawing is a traceback,
like any other bug).
"""

from __future__ import annotations

import os

# Offscreen rendering needs its GL backend chosen before MuJoCo is imported; EGL works headless.
os.environ.setdefault("MUJOCO_GL", "egl")

import argparse
import json
import logging
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import mujoco
import numpy as np
from numpy.typing import ArrayLike, NDArray

from common import dmp
from common.cost import CostTerms, rollout_cost
from common.render import Camera, RenderError, render_frames, save_png
from common.scene import FINGERS, Scene, build_scene, resolve_object
from common.scripted_operator import scripted_demo, split_demo
from common.sim import Episode, GraspResult, GraspSimulator, GraspTiming, build_episode, evaluate
from common.vocabulary import OBJECT_KINDS, SCENE_KINDS, TASKS

if TYPE_CHECKING:
    from avatar_station.task_plan import TaskPlan

log = logging.getLogger(__name__)
Array = NDArray[np.float64]
IMAGE_SIZE = (480, 640)  # rows, columns


@dataclass(frozen=True)
class DemoOutcome:
    """What one demo run did and measured."""

    target: str
    shift: tuple[float, float]
    transform: bool
    demo_pose: Array
    object_pose: Array
    goal: Array
    result: GraspResult
    cost: CostTerms
    render: Path | None = None

    @property
    def success(self) -> bool:
        return bool(self.result.success[0])

    @property
    def contacts_end(self) -> dict[str, bool]:
        """Which fingers touch the object at the end."""
        return {f: bool(c) for f, c in zip(FINGERS, self.result.contacts_end[0], strict=True)}

    def to_json(self) -> dict[str, object]:
        """A JSON-ready summary: ``success``, ``fingers``, ``lifted`` (metres), ``cost`` (total) and more;
        ``task`` and ``steps`` (its one step) as a task's summary has them."""
        r = self.result
        return {
            "task": "grasp",
            "steps": [{"kind": "grasp", "object": self.target, "success": self.success}],
            "object": self.target,
            "shift": list(self.shift),
            "goal_transform": self.transform,
            "success": self.success,
            "fingers": int(r.fingers[0]),
            "fingers_end": int(r.fingers_end[0]),
            "contacts_end": self.contacts_end,
            "lifted": round(float(r.lift[0]), 4),
            "displacement": round(float(r.displacement[0]), 4),
            "max_table_force": round(float(r.max_table_force[0]), 2),
            "max_object_force": round(float(r.max_object_force[0]), 2),
            "cost": round(float(self.cost.total[0]), 5),
            "cost_terms": {k: round(v, 5) for k, v in self.cost.row(0).items()},
            "demo_object_pose": _rounded(self.demo_pose),
            "object_pose": _rounded(self.object_pose),
            "goal": _rounded(self.goal),
            "render": None if self.render is None else str(self.render),
            "scene": "floating" if r.ik_error is None else "arm",
            **_ik_json(r),
        }


@dataclass(frozen=True)
class Demonstrated:
    """A demonstration as the avatar receives it: the scene it was given in, the DMP of its reach, the
    grasp timing of the rest, and the object's pose at demo time."""

    scene: Scene
    policy: dmp.Dmp
    timing: GraspTiming
    demo_pose: Array


def demonstrate(target: str = "box", scene: str = "floating") -> Demonstrated:
    """The scripted operator grasps ``target`` at its default pose; the reach is encoded as DMPs. ``scene``
    is the kind of world the demonstration is then executed in (``"floating"`` or ``"arm"``)."""
    world = build_scene(target, scene=scene)
    demo_pose = world.target_pose
    reach, timing = split_demo(scripted_demo(world.target, demo_pose))
    return Demonstrated(world, dmp.fit(reach.times, reach.poses), timing, demo_pose)


def decode(demo: Demonstrated, object_pose: ArrayLike, *, transform: bool = True) -> Array:
    """The reach ``(N, 6)`` for the object at ``object_pose``: the goal moved with the object (or not)."""
    policy = demo.policy
    start, goal = policy.retarget(demo.demo_pose, object_pose) if transform else (policy.start, policy.goal)
    return policy.rollout(start=start, goal=goal)[1]


def run_demo(
    target: str = "box",
    shift: Sequence[float] = (0.0, 0.0),
    *,
    transform: bool = True,
    render: str | Path | None = None,
    scene: str = "floating",
) -> DemoOutcome:
    """Demonstrate, encode, shift the object by ``shift`` (x, y metres), decode, simulate (and render) in
    the floating-hand or the arm ``scene``."""
    dx, dy = _check_shift(shift)
    demo = demonstrate(resolve_object(target), scene)
    world, policy = demo.scene, demo.policy
    object_pose = demo.demo_pose + np.array([dx, dy, 0.0, 0.0, 0.0, 0.0])
    trajectory = decode(demo, object_pose, transform=transform)
    episode = build_episode(world, trajectory[None], policy.dt, demo.timing, object_pose[None])
    with GraspSimulator(world) as simulator:
        sensordata, states = simulator.rollout(episode, with_states=render is not None)
    result = evaluate(world, sensordata, episode.close_step, ik=episode.ik)
    cost = rollout_cost(
        trajectory[None],
        policy.dt,
        result.fingers,
        result.max_table_force,
        weights=policy.weights[None],
        features=policy.features(),
    )
    path = None
    if render is not None:
        assert states is not None
        path = render_final(world, episode, states[0, -1], Path(render))
    goal = policy.retarget(demo.demo_pose, object_pose)[1] if transform else policy.goal.copy()
    return DemoOutcome(
        world.target, (dx, dy), transform, demo.demo_pose, object_pose, goal, result, cost, path
    )


@dataclass(frozen=True)
class TaskOutcome:
    """What a task demo did: the task, the support's shift, the plan (its steps' outcomes) and the picture."""

    task: str
    shift: tuple[float, float]
    support: str
    plan: TaskPlan
    render: Path | None = None

    @property
    def success(self) -> bool:
        return self.plan.success

    def to_json(self) -> dict[str, object]:
        """A JSON-ready summary: ``success``, ``steps`` (``kind``, ``object``, ``success`` and more) and the
        placements' measures."""
        out = self.plan.to_json()
        return {
            "task": self.task,
            "shift": list(self.shift),
            "moved": self.support,
            **{k: v for k, v in out.items() if k != "task"},
            "render": None if self.render is None else str(self.render),
        }


def run_task_demo(
    task: str,
    shift: Sequence[float] = (0.0, 0.0),
    *,
    transform: bool = True,
    learn: bool = False,
    render: str | Path | None = None,
) -> TaskOutcome:
    """Demonstrate ``task`` (``place`` or ``tower``), cut and encode it, move the support by ``shift``
    (x, y metres) and plan it (module docstring); the support is seen where it truly is."""
    from avatar_station.grasp_task import GraspLearning
    from avatar_station.task_plan import TaskLearning, perceived_poses, plan_task, task_steps, task_world
    from common.scripted_operator import scripted_task_demo
    from input_station.steps import encode_task

    if task not in TASKS or task == "grasp":
        raise ValueError(f"run_task_demo runs place or tower, got {task!r}")
    dx, dy = _check_shift(shift)
    demo = scripted_task_demo(task)
    request = encode_task(demo.demo, demo.poses)
    steps = task_steps(request)
    support = steps[1].reference  # the first place's support: the pad, or the tower's base cube
    world = {n: np.array(p, dtype=float) for n, p in demo.poses.items()}
    world[support] = world[support] + np.array([dx, dy, 0.0, 0.0, 0.0, 0.0])
    source = perceived_poses(world, steps) if transform else (lambda step, _sim: step.demo_pose.copy())
    settings = TaskLearning(GraspLearning(world="perceived"), learn=learn)
    with task_world(steps, world) as sim:
        plan = plan_task(
            steps,
            world,
            source,
            task_kind=request.task_kind,
            hand_start=demo.demo.poses[0],
            settings=settings,
            world=sim,
        )
        path = None
        if render is not None:
            from common.render import save_png, task_strip

            pixels, _labels = task_strip(
                sim,
                [(s.run, s.trajectory, s.policy_dmp.dt) for s in plan.steps],
                sim.initial_state(demo.demo.poses[0], world),
            )
            path = save_png(Path(render), pixels)
    return TaskOutcome(task, (dx, dy), support, plan, path)


def render_final(scene: Scene, episode: Episode, state: Array, path: Path) -> Path:
    """Save a PNG of the scene in ``state`` (the last step of ``episode``), looking at the target."""
    model = scene.model
    data = mujoco.MjData(model)
    mujoco.mj_setState(model, data, state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    mujoco.mj_forward(model, data)
    camera = Camera(tuple(float(v) for v in data.xpos[scene.object_body_id]), 0.6)  # type: ignore[arg-type]
    states = np.asarray(state, dtype=float)[None, None]
    last = Episode(episode.initial_state[:1], episode.control[:1, -1:], 0, episode.control_spec)
    (pixels,) = render_frames(scene, last, states, [0], camera, IMAGE_SIZE)
    return save_png(path, pixels)


def main(argv: Sequence[str] | None = None) -> int:
    """The command line; returns the exit status (0 success, 1 failed grasp or task, 2 bad arguments, 3 no
    GL)."""
    parser = _parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    outcome: DemoOutcome | TaskOutcome
    try:
        if args.task == "grasp":
            if args.learn:
                parser.error("--learn is for tasks of several steps (--task place or tower)")
            outcome = run_demo(
                args.object or "box",
                args.shift,
                transform=not args.no_transform,
                render=args.render,
                scene=args.scene,
            )
        else:
            if args.object is not None:
                parser.error(f"--object is for --task grasp; the {args.task} task's objects are fixed")
            if args.scene != "floating":
                parser.error("tasks of several steps run in the floating scene only")
            outcome = run_task_demo(
                args.task, args.shift, transform=not args.no_transform, learn=args.learn, render=args.render
            )
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except RenderError as exc:
        print(f"cannot render here: {exc}", file=sys.stderr)
        return 3
    if args.json:
        print(json.dumps(outcome.to_json()))
    else:
        print(_summary(outcome) if isinstance(outcome, DemoOutcome) else _task_summary(outcome))
    return 0 if outcome.success else 1


# ---------------------------------------------------------------------------------------------- helpers
def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m avatar_station.demo", description=__doc__.splitlines()[0])
    p.add_argument(
        "--task",
        default="grasp",
        choices=TASKS.names(),
        help="grasp (default), place (cube1 on the pad) or tower (three cubes)",
    )
    p.add_argument(
        "--object", choices=OBJECT_KINDS.names(), help="the object to grasp (--task grasp; default box)"
    )
    p.add_argument(
        "--shift",
        nargs=2,
        type=float,
        default=(0.0, 0.0),
        metavar=("DX", "DY"),
        help="move the object (a task's support: the pad, the tower's base) by DX, DY metres after the "
        "demonstration",
    )
    p.add_argument(
        "--no-transform", action="store_true", help="decode without moving the goal with the object"
    )
    p.add_argument(
        "--scene",
        default="floating",
        choices=SCENE_KINDS.names(),
        help="the floating hand (default) or the hand on the 7-DoF arm",
    )
    p.add_argument("--learn", action="store_true", help="learn the steps of a task that fail (PI²)")
    p.add_argument(
        "--render",
        metavar="FILE.png",
        help="save a picture of the final grasp (a task: a strip of its steps)",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the summary")
    return p


def _summary(o: DemoOutcome) -> str:
    r, c = o.result, o.cost
    contacts = ", ".join(f for f, touching in o.contacts_end.items() if touching) or "none"
    lines = [
        f"object        {o.target} moved by ({o.shift[0]:+.3f}, {o.shift[1]:+.3f}) m "
        f"({'goal moved with it' if o.transform else 'goal not transformed'})",
        f"grasp         {'SUCCESS' if o.success else 'FAILED'}",
        f"fingers       {r.fingers[0]} of 5 at most during closing and lifting; at the end: {contacts}",
        f"lifted        {r.lift[0]:.3f} m (object moved {r.displacement[0]:.3f} m sideways)",
        f"table force   {r.max_table_force[0]:.1f} N at most",
        f"cost          {c.total[0]:.4f} (fingers {c.fingers[0]:.2f}, table {c.table[0]:.3f}, "
        f"acceleration {c.accel[0]:.4f}, control {c.control[0]:.4f})",
    ]
    if r.ik_error is not None and r.ik_grasp_error is not None and r.joint_margin is not None:
        lines.append(
            f"arm           IK residual {100 * r.ik_error[0]:.2f} cm at most "
            f"({100 * r.ik_grasp_error[0]:.2f} cm from the grasp on), "
            f"joints at least {np.degrees(r.joint_margin[0]):.1f}° from their limits"
        )
    if o.render is not None:
        lines.append(f"picture       {o.render}")
    return "\n".join(lines)


def _task_summary(o: TaskOutcome) -> str:
    plan = o.plan
    lines = [
        f"task          {o.task}: {o.support} moved by ({o.shift[0]:+.3f}, {o.shift[1]:+.3f}) m",
        f"result        {'SUCCESS' if o.success else 'FAILED'}"
        f"{'' if plan.dmp_alone_success or not o.success else f' after {plan.updates} updates'}",
    ]
    for s in plan.steps:
        r = s.result
        if s.step.kind == "grasp":
            what = f"lifted {r['lift']:.3f} m with {int(r['fingers'])} fingers"
        else:
            what = (
                f"on {s.step.reference} {100 * r['placement_error']:.1f} cm off centre, "
                f"tilted {np.degrees(r['tilt']):.1f}°"
            )
        learned = f", {s.updates} updates" if s.loop is not None else ""
        verdict = "ok" if s.succeeded else "FAILED"
        lines.append(
            f"step {s.step.index + 1}        {s.step.kind:5s} {s.step.obj}: {verdict} ({what}{learned})"
        )
    if o.render is not None:
        lines.append(f"picture       {o.render}")
    return "\n".join(lines)


def _check_shift(shift: Sequence[float]) -> tuple[float, float]:
    s = np.asarray(shift, dtype=float)
    if s.shape != (2,) or not np.all(np.isfinite(s)):
        raise ValueError(f"shift must be two finite numbers (DX, DY in metres), got {shift!r}")
    if np.any(np.abs(s) > 0.6):
        raise ValueError(f"shift {tuple(s)} would move the object off the table (|DX|, |DY| ≤ 0.6 m)")
    return float(s[0]), float(s[1])


def _ik_json(r: GraspResult) -> dict[str, float]:
    """The arm's inverse-kinematics fields of the first roll-out (none for the floating hand)."""
    fields = {
        "ik_error": r.ik_error,
        "ik_rot_error": r.ik_rot_error,
        "ik_grasp_error": r.ik_grasp_error,
        "joint_margin": r.joint_margin,
    }
    return {k: round(float(v[0]), 5) for k, v in fields.items() if v is not None}


def _rounded(a: Array) -> list[float]:
    return [round(float(v), 4) for v in a]


if __name__ == "__main__":
    sys.exit(main())
