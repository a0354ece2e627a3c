"""The first end-to-end demo: demonstrate a grasp, encode it as DMPs, move the object, decode, simulate.

``python -m avatar_station.demo [--object box|cylinder|cube] [--shift DX DY] [--scene floating|arm]
[--render FILE.png] [--json]``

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

Exit status: 0 when the grasp succeeds, 1 when it fails, 2 on bad arguments, 3 when ``--render`` cannot
create an offscreen GL context here (any other error while drawing is a traceback, like any other bug).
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

import mujoco
import numpy as np
from numpy.typing import ArrayLike, NDArray

from common import dmp
from common.cost import CostTerms, rollout_cost
from common.operator import scripted_demo, split_demo
from common.render import Camera, RenderError, render_frames, save_png
from common.scene import FINGERS, Scene, build_scene, resolve_object
from common.sim import Episode, GraspResult, GraspSimulator, GraspTiming, build_episode, evaluate
from common.vocabulary import OBJECT_KINDS, SCENE_KINDS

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
        """A JSON-ready summary: ``success``, ``fingers``, ``lifted`` (metres), ``cost`` (total) and more."""
        r = self.result
        return {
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
    """The command line; returns the exit status (0 success, 1 failed grasp, 2 bad arguments, 3 no GL)."""
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    try:
        outcome = run_demo(
            args.object, args.shift, transform=not args.no_transform, render=args.render, scene=args.scene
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
        print(_summary(outcome))
    return 0 if outcome.success else 1


# ---------------------------------------------------------------------------------------------- helpers
def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m avatar_station.demo", description=__doc__.splitlines()[0])
    p.add_argument(
        "--object", default="box", choices=OBJECT_KINDS.names(), help="the object to grasp (default box)"
    )
    p.add_argument(
        "--shift",
        nargs=2,
        type=float,
        default=(0.0, 0.0),
        metavar=("DX", "DY"),
        help="move the object by DX, DY metres after the demonstration",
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
    p.add_argument("--render", metavar="FILE.png", help="save a picture of the final grasp")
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
