"""Offscreen pictures of a grasp: one frame, or a strip of frames along a roll-out, as PNG.

A grasp is simulated once with its full physics states recorded (:meth:`GraspSimulator.rollout` with
``with_states``), and chosen steps are drawn by MuJoCo's offscreen renderer from a fixed camera looking at
where the object stood at the start, so the frames of a strip line up and the motion reads left to right.
:func:`grasp_strip` picks the moments that tell a grasp's story: the start, mid-reach, the end of the
reach (the hand open at the grasp pose), the hand closed, and the end of the lift. :func:`task_strip` does
the same for a task of several steps: the start and the end of every step (the tower being built).

The GL backend is chosen when MuJoCo is first imported (``MUJOCO_GL``; ``egl`` works headless on this
kind of machine, ``scripts/ensure-render-libs.sh`` installs it). This module does not set it: a caller
that renders must set it before anything imports MuJoCo (the demo and ``mmt-experiment`` do; the avatar
daemon renders in a child process that it starts with the variable set, :mod:`avatar_station.render`).
Without a usable GL context :func:`render_frames` raises :class:`RenderError`.

PNGs are written by a small encoder of our own (:func:`png_bytes`), so no imaging library is needed.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
from numpy.typing import ArrayLike, NDArray

from common.scene import Scene
from common.sequence import Step, TaskWorld
from common.sim import CONTROL_SPEC, Episode, GraspSimulator, GraspTiming, build_episode, evaluate

Array = NDArray[np.float64]
Pixels = NDArray[np.uint8]
FRAME_SIZE = (240, 320)  # rows, columns of one frame in a strip
STRIP_MOMENTS = ("start", "mid-reach", "at the grasp", "closed", "lifted")
TASK_MOMENTS = {"grasp": "grasped", "place": "placed"}  # a task's strip: the start, then each step's end
GAP = 4  # white pixels between the frames of a strip


class RenderError(RuntimeError):
    """No offscreen GL context can be created here (the only failure that means "cannot render"); the
    message says why. Any other exception while drawing is an error and is not turned into this."""


@dataclass(frozen=True)
class Camera:
    """A free camera: the point it looks at, its distance (m) and its azimuth and elevation (degrees)."""

    lookat: tuple[float, float, float]
    distance: float = 0.75
    azimuth: float = 130.0
    elevation: float = -22.0

    def mjv(self) -> mujoco.MjvCamera:
        cam = mujoco.MjvCamera()
        cam.lookat[:] = self.lookat
        cam.distance, cam.azimuth, cam.elevation = self.distance, self.azimuth, self.elevation
        return cam


def grasp_camera(scene: Scene, object_pose: ArrayLike, hand_start: ArrayLike | None = None) -> Camera:
    """A camera on the target object at ``object_pose``, pulled towards where the hand starts (so the
    whole reach is in view); the arm scene is viewed from farther away so that the arm shows."""
    p = np.asarray(object_pose, dtype=float)[:3].copy()
    if hand_start is not None:
        p += 0.5 * (np.asarray(hand_start, dtype=float)[:3] - p)
    p[2] = max(p[2], 0.1)
    distance = 1.35 if scene.arm is not None else 0.95
    return Camera((float(p[0]), float(p[1]), float(p[2])), distance)


def render_frames(
    scene: Scene,
    episode: Episode,
    states: Array,
    steps: Sequence[int],
    camera: Camera,
    size: tuple[int, int] = FRAME_SIZE,
    row: int = 0,
) -> list[Pixels]:
    """Frames ``(rows, cols, 3)`` of roll-out ``row`` of ``episode`` at ``steps``, from its recorded full
    physics ``states`` ``(B, nstep, nstate)``."""
    model = scene.model
    data = mujoco.MjData(model)
    full = mujoco.mjtState.mjSTATE_FULLPHYSICS
    frames: list[Pixels] = []
    try:
        renderer = mujoco.Renderer(model, *size)
    except Exception as exc:  # no GL context: say so plainly, whatever the backend raised
        raise RenderError(f"offscreen rendering is unavailable ({type(exc).__name__}: {exc})") from exc
    with renderer:
        for step in steps:
            k = int(np.clip(step, 0, states.shape[1] - 1))
            mujoco.mj_setState(model, data, states[row, k], full)
            mujoco.mj_setState(model, data, episode.control[row, k], episode.control_spec)
            mujoco.mj_forward(model, data)
            renderer.update_scene(data, camera.mjv())
            frames.append(renderer.render().copy())
    return frames


def strip(frames: Sequence[Pixels], gap: int = GAP) -> Pixels:
    """Frames side by side, separated by ``gap`` white columns."""
    if not frames:
        raise ValueError("a strip needs at least one frame")
    rows = frames[0].shape[0]
    white = np.full((rows, gap, 3), 255, dtype=np.uint8)
    parts: list[Pixels] = []
    for i, f in enumerate(frames):
        if f.shape[0] != rows:
            raise ValueError("the frames of a strip must have the same height")
        if i:
            parts.append(white)
        parts.append(f)
    return np.concatenate(parts, axis=1)


def strip_steps(episode: Episode, timing: GraspTiming, step: float) -> list[int]:
    """The physics steps of :data:`STRIP_MOMENTS` in ``episode``."""
    n_reach = episode.close_step
    closed = n_reach + round((timing.close_duration + timing.hold_duration) / step)
    return [0, n_reach // 2, max(n_reach - 1, 0), closed, episode.nstep - 1]


def simulate_with_states(
    scene: Scene, trajectory: ArrayLike, dt: float, timing: GraspTiming, object_pose: ArrayLike
) -> tuple[Episode, Array, bool]:
    """One grasp roll-out (reach ``(N, 6)`` at ``dt``, then ``timing``) with its states recorded;
    returns the episode, the states ``(1, nstep, nstate)`` and whether the grasp succeeded."""
    reach = np.asarray(trajectory, dtype=float)[None]
    obj = np.asarray(object_pose, dtype=float)[None]
    episode = build_episode(scene, reach, dt, timing, obj)
    with GraspSimulator(scene) as sim:
        sensordata, states = sim.rollout(episode, with_states=True)
    assert states is not None
    result = evaluate(scene, sensordata, episode.close_step, ik=episode.ik)
    return episode, states, bool(result.success[0])


def grasp_strip(
    scene: Scene,
    trajectory: ArrayLike,
    dt: float,
    timing: GraspTiming,
    object_pose: ArrayLike,
    size: tuple[int, int] = FRAME_SIZE,
) -> tuple[Pixels, bool]:
    """A strip of :data:`STRIP_MOMENTS` of the grasp of ``trajectory`` with the target at
    ``object_pose``, and whether that grasp succeeded."""
    episode, states, success = simulate_with_states(scene, trajectory, dt, timing, object_pose)
    steps = strip_steps(episode, timing, float(scene.model.opt.timestep))
    camera = grasp_camera(scene, object_pose, np.asarray(trajectory, dtype=float)[0])
    frames = render_frames(scene, episode, states, steps, camera, size)
    return strip(frames), success


def task_strip(
    world: TaskWorld,
    steps: Sequence[tuple[Step, ArrayLike, float]],
    state: ArrayLike,
    size: tuple[int, int] = FRAME_SIZE,
) -> tuple[Pixels, list[str]]:
    """A strip of a task being done: the start, then the end of every step (e.g. the tower being built:
    cube A grasped, A on B, C grasped, C on A), and the frames' labels. ``steps`` are the steps as
    simulated with their trajectories ``(N, 6)`` and steps ``dt``; they are simulated again natively from
    ``state`` with their states recorded, each from where the last one ended, and drawn from one camera
    over the task's bodies."""
    s = np.asarray(state, dtype=float)
    shots: list[tuple[Scene, Array, Array]] = []
    labels = ["start"]
    for i, (step, trajectory, dt) in enumerate(steps):
        episode = world.episode(step, np.asarray(trajectory, dtype=float)[None], dt, s)
        if i == 0:
            shots.append((episode.scene, s, episode.control[0, 0]))
        _, states = world.rollout(episode, keep_states=True)
        assert states is not None
        s = states[0, -1]
        shots.append((episode.scene, s, episode.control[0, -1]))
        labels.append(f"{step.obj} {TASK_MOMENTS[step.kind]}")
    scene = shots[0][0]
    poses = world.body_poses(np.asarray(state, dtype=float))
    centre = np.mean([p[:3] for n, p in poses.items() if n in world.objects], axis=0)
    camera = Camera((float(centre[0]), float(centre[1]), 0.07), 1.0, 150.0, -14.0)
    frames: list[Pixels] = []
    data = mujoco.MjData(scene.model)
    try:
        renderer = mujoco.Renderer(scene.model, *size)
    except Exception as exc:  # no GL context: say so plainly, whatever the backend raised
        raise RenderError(f"offscreen rendering is unavailable ({type(exc).__name__}: {exc})") from exc
    with renderer:
        for shot_scene, shot_state, control in shots:
            mujoco.mj_setState(shot_scene.model, data, shot_state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
            mujoco.mj_setState(shot_scene.model, data, control, CONTROL_SPEC)
            mujoco.mj_forward(shot_scene.model, data)
            renderer.update_scene(data, camera.mjv())
            frames.append(renderer.render().copy())
    return strip(frames), labels


def png_bytes(pixels: Pixels) -> bytes:
    """An RGB image ``(rows, cols, 3)`` of ``uint8`` as PNG (a minimal encoder, no imaging library)."""
    a = np.ascontiguousarray(pixels, dtype=np.uint8)
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"pixels must have shape (rows, cols, 3), got {a.shape}")
    rows, cols = a.shape[:2]
    raw = b"".join(b"\x00" + a[r].tobytes() for r in range(rows))

    def chunk(kind: bytes, body: bytes) -> bytes:
        crc = struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF)
        return struct.pack(">I", len(body)) + kind + body + crc

    header = struct.pack(">IIBBBBB", cols, rows, 8, 2, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(raw, 9))
        + chunk(b"IEND", b"")
    )


def save_png(path: str | Path, pixels: Pixels) -> Path:
    """Write ``pixels`` as a PNG file (parent folders created)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    p.write_bytes(png_bytes(pixels))
    return p
