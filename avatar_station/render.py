"""Pictures of a job's grasp for the avatar's HTTP API (``GET /jobs/{id}/render``).

What is drawn: the job's last planned trajectory, i.e. the policy of its last finished planning attempt
(the store's ``policy-<attempt>`` artifact, a DMP whose start is the hand's), executed after the job's
grasp timing with the object where the avatar believed it to be when it planned that attempt (the mean
of the attempt's belief; the first perception for a job stored before beliefs were). The avatar does not
know where the object truly is (docs/architecture.md#what-knows-the-truth), so the picture shows the grasp as
planned, not as it went on
the robot. The picture is a strip of five moments (:func:`common.render.grasp_strip`).

Where it is drawn: in a child process (``python -m avatar_station.render``, the job's data as JSON on
stdin, the PNG on stdout) started with ``MUJOCO_GL`` set (default ``egl``), because the GL backend is
fixed when MuJoCo is first imported and the daemon imported it long before; and because a GL driver that
fails hard (no library, a crash in native code) must not take the daemon down with it. The daemon calls
:meth:`JobRenderer.render` from a worker thread, one render at a time, and keeps the last pictures (a
policy never changes once stored, so a picture of it stays right).

Errors: :class:`NoTrajectory` (the job has planned nothing yet: HTTP 409), :class:`RenderUnavailable`
(this host cannot create an offscreen GL context, the one failure that means "cannot render here": HTTP
503) and :class:`RenderFailed` (anything else went wrong while drawing, a bug or a renderer that crashed
or hung: HTTP 500). An unknown job is ``KeyError`` (HTTP 404).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import subprocess
import sys
import threading
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from avatar_station.store import JobStore

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
NO_GL_EXIT = 3  # the child's exit status when no offscreen GL context can be created
RENDER_TIMEOUT = 120.0  # seconds a child may take (it imports MuJoCo, simulates one roll-out, draws)
CACHE_SIZE = 32


class NoTrajectory(LookupError):
    """The job has no planned trajectory yet (it is queued, still planning its first attempt, or was
    rejected)."""


class RenderUnavailable(RuntimeError):
    """This host cannot create an offscreen GL context (:class:`common.render.RenderError`); the message
    says why."""


class RenderFailed(RuntimeError):
    """Drawing failed for another reason than a missing GL context (an error in the render code, a child
    that crashed, hung or wrote no PNG): an error, never "cannot render here"."""


@dataclass(frozen=True)
class RenderInput:
    """Everything the child needs to re-simulate a job's grasp: the target object, the scene kind, the
    policy DMP (``Dmp.to_arrays`` as JSON), the grasp timing (``common.sim.GraspTiming`` fields), where
    the object stands, and which attempt's policy it is (and whether it was deployed)."""

    target: str
    scene: str
    dmp: dict[str, Any]
    timing: dict[str, float]
    object_pose: list[float]
    attempt: int
    deployed: bool

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> RenderInput:
        return cls(**json.loads(text))

    def digest(self) -> str:
        return hashlib.sha256(self.to_json().encode()).hexdigest()


def job_render_input(store: JobStore, job_id: str, scene: str) -> RenderInput:
    """The render input of ``job_id``'s last planned trajectory in a ``scene`` world.

    Raises ``KeyError`` for an unknown job and :class:`NoTrajectory` when no attempt has finished
    planning.
    """
    from common import codec  # the wire decoder (pydantic models); only needed once a job exists
    from common.messages import JobRequest

    rec = store.get(job_id)
    if rec is None:
        raise KeyError(job_id)
    if rec.summary.steps:
        raise NoTrajectory(f"job {job_id} is a task of several steps: this route draws single grasps only")
    attempts = rec.summary.attempts
    policy, attempt = None, -1
    for a in range(len(attempts), -1, -1):  # the newest stored policy (one may be stored just now)
        policy = store.artifact(job_id, f"policy-{a}")
        if policy is not None:
            attempt = a
            break
    data = store.request(job_id)
    if policy is None or data is None:
        raise NoTrajectory(f"job {job_id} has no planned trajectory yet (state {rec.state})")
    request = codec.decode(data, expect=JobRequest, max_size=max(len(data), 1))
    planned = attempts[attempt].belief if 0 <= attempt < len(attempts) else rec.summary.belief
    pose = (planned.mean if planned is not None and planned.mean else None) or (
        rec.summary.perceived_pose or list(request.object_pose)
    )
    deployed = attempt < len(attempts) and attempts[attempt].deployment is not None
    return RenderInput(
        target=request.object_kind,
        scene=scene,
        dmp=policy,
        timing={k: float(v) for k, v in request.grasp.model_dump().items()},
        object_pose=[float(v) for v in pose],
        attempt=attempt,
        deployed=bool(deployed),
    )


def render_in_child(inp: RenderInput, timeout: float = RENDER_TIMEOUT) -> bytes:
    """Draw ``inp`` in a child process (module docstring); the PNG's bytes, :class:`RenderUnavailable`
    (no GL context) or :class:`RenderFailed` (anything else)."""
    env = dict(os.environ)
    env.setdefault("MUJOCO_GL", "egl")
    try:
        done = subprocess.run(
            [sys.executable, "-m", "avatar_station.render"],
            input=inp.to_json().encode(),
            capture_output=True,
            env=env,
            timeout=timeout,
            check=False,
        )
    except subprocess.TimeoutExpired as exc:
        raise RenderFailed(f"rendering took longer than {timeout:.0f} s") from exc
    except OSError as exc:
        raise RenderFailed(f"cannot start the renderer: {exc}") from exc
    if done.returncode == 0 and done.stdout.startswith(PNG_MAGIC):
        return done.stdout
    lines = done.stderr.decode(errors="replace").strip().splitlines()
    reason = (lines[-1] if lines else f"the renderer exited with status {done.returncode}")[:500]
    if done.returncode == NO_GL_EXIT:
        raise RenderUnavailable(reason)
    raise RenderFailed(reason)


class JobRenderer:
    """Renders jobs' grasps for the API: one at a time (a render competes with the farm for the cores),
    the last :data:`CACHE_SIZE` pictures kept by the content they show."""

    def __init__(self, store: JobStore, scene: str, *, timeout: float = RENDER_TIMEOUT) -> None:
        self.store = store
        self.scene = scene
        self.timeout = timeout
        self._lock = threading.Lock()
        self._cache: OrderedDict[str, bytes] = OrderedDict()

    def render(self, job_id: str) -> bytes:
        """The PNG of ``job_id``'s last planned grasp (``KeyError``, :class:`NoTrajectory`,
        :class:`RenderUnavailable`, :class:`RenderFailed`)."""
        inp = job_render_input(self.store, job_id, self.scene)
        key = inp.digest()
        with self._lock:
            png = self._cache.get(key)
            if png is None:
                png = render_in_child(inp, self.timeout)
                self._cache[key] = png
                while len(self._cache) > CACHE_SIZE:
                    self._cache.popitem(last=False)
            else:
                self._cache.move_to_end(key)
            return png


def draw(inp: RenderInput) -> bytes:
    """The child's work: re-simulate ``inp`` and draw its strip (PNG bytes). Imports MuJoCo."""
    import numpy as np

    from common.dmp import Dmp
    from common.render import grasp_strip, png_bytes
    from common.scene import build_scene, resolve_object
    from common.sim import GraspTiming

    target = resolve_object(inp.target)
    policy = Dmp.from_arrays(inp.dmp)
    _, reach = policy.rollout()
    scene = build_scene(target, objects=[target], scene=inp.scene)
    pixels, _ = grasp_strip(scene, reach, policy.dt, GraspTiming(**inp.timing), np.asarray(inp.object_pose))
    return png_bytes(pixels)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m avatar_station.render``: a :class:`RenderInput` as JSON on stdin, the PNG on stdout.
    Exit 0 on success, :data:`NO_GL_EXIT` when no offscreen GL context can be created, 1 on any other
    failure (the reason is the last line on stderr)."""
    del argv
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        inp = RenderInput.from_json(sys.stdin.read())
    except (TypeError, ValueError) as exc:
        print(f"bad render input: {exc}", file=sys.stderr)
        return 1
    from common.render import RenderError

    try:
        png = draw(inp)
    except RenderError as exc:
        print(str(exc), file=sys.stderr)
        return NO_GL_EXIT
    except Exception as exc:
        print(f"{type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    sys.stdout.buffer.write(png)
    sys.stdout.buffer.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
