"""The operator console: a person at the input station teaches the avatar in the browser.

Served by the input station's HTTP API (:func:`create_router`):

- ``GET /``: the page (``input_station/static/console.html``, ``console.js``, ``console.css``): the local
  model in 3-D with three.js (served by the station from ``input_station/console/node_modules``, which
  ``scripts/ensure-three.sh`` installs from the npm registry; no CDN), orbit, pan and zoom; the hand driven
  by keyboard, mouse and gamepad; record, replay, choose the task, submit; the jobs' delayed stories.
- ``GET /static/{name}`` and ``GET /static/vendor/{name}``: the page's assets and three.js.
- ``GET /console/scene``: the scene builder's geometry (:func:`scene_geometry`): every visible geom with
  the body it is fixed to and its place on that body, the bodies, the objects' poses, the fingers.
- ``GET /console/tasks``: the task registry (:data:`common.vocabulary.TASKS`) and the learners.
- ``GET /console/state`` and ``GET /console/events`` (server-sent ``state`` events): the link, the world
  as last reported (with its age), the device, the recording, and the jobs as the station serves them
  (``InputDaemon.job_view``: states, their arrival, status and result, whatever fields they carry).
- ``GET /console/plan/{job_id}``: the ghost of what the avatar plans for a job (the demonstration's DMP
  rolled out and moved with the object to where the avatar last reported it) and the grasp picture at
  its end (the hand closed at the goal).
- ``WS /console/device`` (token in the first message): the console as a device. The page sends the
  operator's pose (6-D tool point and velocity, grip) whenever it changes; :class:`ConsoleDevice` streams
  it into the device stream (:data:`input_station.device.POSE_KEY`) at ``device.stream_rate``, like a
  hardware driver, and sends each force answer back at once (at most one per 8 ms, and always the first
  answer to a new input) with the virtual hand's bodies placed for drawing.
- ``POST /console/record`` (token): ``{"action": "start" | "stop" | "cancel", "object": ...}``; a stop
  keeps the recording for review. ``POST /console/replay`` (token): plays the kept recording through the
  device stream, so the local model answers it as it did live. ``POST /console/submit`` (token):
  ``{"task", "learner"}``: encodes the kept recording as a job (a ``place`` or ``tower`` cut into its steps
  where the grip changes, 422 with the reason if the recording is not that task).
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import json
import logging
import math
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from importlib import resources
from pathlib import Path
from typing import Annotated, Any

import mujoco
import numpy as np
import zenoh
from fastapi import APIRouter, Depends, HTTPException, Query, Request, WebSocket, WebSocketDisconnect
from fastapi.responses import HTMLResponse, Response, StreamingResponse
from pydantic import BaseModel, ConfigDict, Field
from starlette.concurrency import run_in_threadpool

from common import codec, frames
from common.messages import JobRequest, TaskSettings
from common.scene import DEFAULT_HAND_POSE, FINGERS, OBJECTS, resolve_object
from common.scripted_operator import Demonstration
from common.service import bearer_guard
from common.vocabulary import DEFAULT_TASK, LEARNERS, OBJECT_KINDS, TASKS, ObjectKindName
from input_station.device import FORCE_KEY, POSE_KEY, DeviceProtocolError, decode_force, encode_pose
from input_station.recorder import Recording, RecordingError
from input_station.steps import TaskError, encode_task

log = logging.getLogger(__name__)

ASSETS = {
    "console.html": "text/html",
    "console.js": "text/javascript",
    "console.css": "text/css",
}
THREE_DIR = Path(__file__).resolve().parent / "console" / "node_modules" / "three"
VENDOR = {  # what the page imports, and where npm put it
    "three.module.js": "build/three.module.js",
    "three.core.js": "build/three.core.js",
    "OrbitControls.js": "examples/jsm/controls/OrbitControls.js",
}
MAX_JOBS = 8
HOLD = 0.1  # s: how long the stream extrapolates the page's last pose with its velocity
ANSWER_GAP = 0.008  # s: at most one force answer per this to the page (besides each new input's first)


def _asset(name: str) -> bytes:
    return resources.files("input_station").joinpath("static", name).read_bytes()


# ---------------------------------------------------------------------------------------------- geometry
_GEOM_TYPES = {
    int(mujoco.mjtGeom.mjGEOM_PLANE): "plane",
    int(mujoco.mjtGeom.mjGEOM_SPHERE): "sphere",
    int(mujoco.mjtGeom.mjGEOM_CAPSULE): "capsule",
    int(mujoco.mjtGeom.mjGEOM_CYLINDER): "cylinder",
    int(mujoco.mjtGeom.mjGEOM_BOX): "box",
}


def _r(values: Any, digits: int = 5) -> list[float]:
    return [round(float(v), digits) for v in values]


def scene_geometry(renderer: Any) -> dict[str, Any]:
    """The scene builder's geometry as the page draws it: bodies (name, part: ``hand``, an object's name,
    ``table`` or ``world``), geoms on them (MuJoCo's types and sizes, their place in the body frame, their
    colour, and for the hand the finger they belong to), and where the objects are."""
    m = renderer.model
    hand_root = renderer.scene.hand_body_id
    object_body = {bid: name for name, bid in renderer.scene.object_body_ids.items()}
    rest = mujoco.MjData(m)
    mujoco.mj_kinematics(m, rest)
    bodies: list[dict[str, Any]] = []
    for b in range(m.nbody):
        if m.body_rootid[b] == hand_root:
            part = "hand"
        elif b in object_body:
            part = object_body[b]
        else:
            part = "world"
        bodies.append(
            {
                "id": b,
                "name": mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_BODY, b) or "",
                "part": part,
                "rest": _r([*rest.xpos[b], *rest.xquat[b]]),
            }
        )
    geoms = []
    for g in range(m.ngeom):
        kind = _GEOM_TYPES.get(int(m.geom_type[g]))
        if kind is None or m.geom_rgba[g, 3] == 0:
            continue
        b = int(m.geom_bodyid[g])
        finger = int(renderer.finger_of[g]) if renderer.is_hand[g] else -1
        part = bodies[b]["part"]
        if part == "world":
            part = "table"
        geoms.append(
            {
                "id": g,
                "body": b,
                "part": part,
                "finger": FINGERS[finger] if finger >= 0 else None,
                "type": kind,
                "size": _r(m.geom_size[g]),
                "rgba": _r(m.geom_rgba[g], 3),
                "pos": _r(m.geom_pos[g]),
                "quat": _r(m.geom_quat[g], 6),
            }
        )
    return {
        "bodies": bodies,
        "geoms": geoms,
        "hand_bodies": [b["id"] for b in bodies if b["part"] == "hand"],
        "objects": {n: _r(p) for n, p in renderer.objects.items()},
        "object_bodies": dict(renderer.scene.object_body_ids),
        "fingers": list(FINGERS),
        "hand_start": _r(DEFAULT_HAND_POSE),
    }


def hand_bodies(
    renderer: Any, hand_pose: Any, grip: float, objects: Any = None
) -> tuple[list[list[float]], list[str]]:
    """``[x, y, z, qw, qx, qy, qz]`` of each hand body (the order of ``scene_geometry``'s
    ``hand_bodies``) with the tool point at ``hand_pose`` and the grip closing the fingers only until they
    meet an object, as the tendon would (the picture; the haptic query keeps the commanded curl), and the
    fingers that closed on an object."""
    m = renderer.model
    ids = [b for b in range(m.nbody) if m.body_rootid[b] == renderer.scene.hand_body_id]
    with renderer._display_lock:
        d = renderer._display_data
        saved = None
        if objects is not None:
            saved = d.qpos.copy()
            for target, pose in objects.items():
                name = resolve_object(target)
                if name in renderer.scene.object_qpos_adrs:
                    adr = renderer.scene.object_qpos_adrs[name]
                    q = np.asarray(pose, dtype=float)
                    d.qpos[adr : adr + 3] = q[:3]
                    d.qpos[adr + 3 : adr + 7] = frames.euler_to_quat(q[3:6])
        hp = np.asarray(hand_pose, dtype=float)
        renderer._place_hand(d, hp[:3], hp[3:6], grip)
        held: list[str] = []
        if grip >= renderer.params.grasp_grip:
            stopped = renderer._close_on_objects(d)
            held = [f for f, s in zip(FINGERS, stopped, strict=True) if s]
        mujoco.mj_kinematics(m, d)
        out = [_r([*d.xpos[b], *d.xquat[b]], 5) for b in ids]
        if saved is not None:
            d.qpos[:] = saved
        return out, held


# ---------------------------------------------------------------------------------------------- device
class ConsoleDevice:
    """The console as one more device on the stream (module docstring).

    :meth:`set_input` takes the page's pose, velocity and grip (any thread); a thread streams
    ``pose + velocity · age`` (age at most :data:`HOLD`) at ``rate`` Hz on :data:`POSE_KEY` with its own
    seq, as a device driver samples its hardware, and publishes at once when a new input arrives. The force
    subscription's callback only keeps the newest answer and wakes the page's sender
    (:meth:`attach`). :meth:`play` replays a demonstration through the same stream.
    """

    def __init__(self, session: zenoh.Session, rate: float) -> None:
        self.rate = rate
        self._lock = threading.Lock()
        self._pose = np.array(DEFAULT_HAND_POSE, dtype=float)
        self._vel = np.zeros(6)
        self._grip = 0.0
        self._input_at = time.monotonic()
        self._input_id = 0
        self._seq = 0
        self._sent: OrderedDict[int, tuple[int, np.ndarray, float]] = OrderedDict()  # seq → input, pose, grip
        self._replay: tuple[float, Demonstration] | None = None
        self.replays = 0
        self.latest: Any = None
        self._wake: Callable[[], None] | None = None
        self._pub = session.declare_publisher(
            POSE_KEY,
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
        )
        self._sub = session.declare_subscriber(FORCE_KEY, self._on_force)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="console-device", daemon=True)
        self._thread.start()

    # ------------------------------------------------------------------ input
    def set_input(self, input_id: int, pose: Any, vel: Any, grip: float) -> None:
        p, v = np.asarray(pose, dtype=float), np.asarray(vel, dtype=float)
        if p.shape != (6,) or v.shape != (6,) or not (np.all(np.isfinite(p)) and np.all(np.isfinite(v))):
            raise ValueError("pose and vel must be six finite numbers each")
        if not math.isfinite(grip):
            raise ValueError("grip must be a finite number")
        with self._lock:
            if self._replay is not None:
                return  # the replay has the stream
            self._pose, self._vel, self._grip = p, v, min(max(float(grip), 0.0), 1.0)
            self._input_at, self._input_id = time.monotonic(), int(input_id)
        self._publish()

    def play(self, demo: Demonstration) -> float:
        """Replay ``demo`` through the stream from now (inputs are ignored meanwhile); its duration."""
        with self._lock:
            self._replay = (time.monotonic(), demo)
            self.replays += 1
        return demo.duration

    @property
    def replaying(self) -> bool:
        return self._replay is not None

    def attach(self, wake: Callable[[], None] | None) -> None:
        """``wake`` is called (from a Zenoh thread: it must only schedule) when a new answer is in."""
        self._wake = wake

    def sent(self, seq: int) -> tuple[int, np.ndarray, float] | None:
        """``(input id, pose, grip)`` of the pose this device sent as ``seq`` (input id −1: a replay)."""
        with self._lock:
            return self._sent.get(seq)

    # ------------------------------------------------------------------ stream
    def _current(self, now: float) -> tuple[np.ndarray, float, int]:
        if self._replay is not None:
            t0, demo = self._replay
            t = now - t0
            if t >= demo.duration:
                self._replay = None
                self._pose, self._vel, self._grip = demo.poses[-1].copy(), np.zeros(6), float(demo.grip[-1])
                self._input_at = now
            else:
                pose = np.array([np.interp(t, demo.times, demo.poses[:, k]) for k in range(6)])
                return pose, float(np.interp(t, demo.times, demo.grip)), -1
        age = min(now - self._input_at, HOLD)
        return self._pose + self._vel * age, self._grip, self._input_id

    def _publish(self) -> None:
        now = time.monotonic()
        with self._lock:
            pose, grip, input_id = self._current(now)
            self._seq += 1
            seq = self._seq
            self._sent[seq] = (input_id, pose, grip)
            while len(self._sent) > 4096:
                self._sent.popitem(last=False)
        with contextlib.suppress(Exception):  # the session may be closing
            self._pub.put(encode_pose(seq, now, pose, grip))

    def _run(self) -> None:
        period = 1.0 / self.rate
        next_at = time.monotonic()
        while not self._stop.is_set():
            next_at += period
            wait = next_at - time.monotonic()
            if wait > 0:
                time.sleep(wait)
            else:
                next_at = time.monotonic()  # late: send where the hand is now, no burst
            self._publish()

    def _on_force(self, sample: zenoh.Sample) -> None:
        try:
            fb = decode_force(sample.payload.to_bytes())
        except DeviceProtocolError:
            return
        self.latest = fb
        wake = self._wake
        if wake is not None:
            wake()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        for item in (self._sub, self._pub):
            with contextlib.suppress(Exception):  # best effort
                item.undeclare()


# ---------------------------------------------------------------------------------------------- the state
def _device_view(device: dict[str, Any] | None) -> dict[str, Any] | None:
    if device is None:
        return None
    return {k: v for k, v in device.items() if k != "objects"}


def state(control: Any, console: Console) -> dict[str, Any]:
    """What the page shows besides the live hand: link, world as reported, device, recording, jobs."""
    now = time.time()
    health = control.health()
    world = control.model.snapshot()
    jobs = [control.job_view(j) for j in control.store.jobs()[-MAX_JOBS:]][::-1]
    for j in jobs:
        j["age_s"] = now - float(j["created_at"])
    return {
        "t": now,
        "site": health.get("site"),
        "link": {
            "reachable": bool((health.get("peer") or {}).get("reachable")),
            "expected_delay_s": health.get("expected_delay_s"),
            "awaiting_ack": health.get("awaiting_ack"),
        },
        "world": world,
        "device": _device_view(health.get("device")),
        "recording": console.recording_view(),
        "jobs": jobs,
    }


# ---------------------------------------------------------------------------------------------- routes
class RecordBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    action: str = Field(pattern="^(start|stop|cancel)$")
    object: ObjectKindName = "box"


class SubmitBody(BaseModel):
    model_config = ConfigDict(extra="forbid")
    task: str = DEFAULT_TASK
    learner: str | None = None
    settings: dict[str, Any] | None = Field(None, description="TaskSettings fields overriding the defaults")


class Console:
    """The console's server side for one station: its device, the kept recording."""

    def __init__(self, control: Any) -> None:
        self.control = control
        self._lock = threading.Lock()
        self.device: ConsoleDevice | None = None
        self.kept: Recording | None = None
        self.kept_at: float | None = None
        self.driver: object | None = None  # the WebSocket that drives the hand now

    @property
    def stream(self) -> Any:
        return getattr(self.control, "device", None)

    def get_device(self) -> ConsoleDevice:
        with self._lock:
            if self.device is None:
                transport = getattr(self.control, "transport", None)
                stream = self.stream
                if transport is None or stream is None:
                    raise HTTPException(409, "this station has no device stream (device.enabled = false)")
                self.device = ConsoleDevice(transport.session, self.control.config.device.stream_rate)
            return self.device

    def close(self) -> None:
        with self._lock:
            if self.device is not None:
                self.device.close()
                self.device = None

    def recording_view(self) -> dict[str, Any]:
        stream = self.stream
        live = stream.recorder.status() if stream is not None else {"recording": False}
        kept = self.kept
        return {
            **live,
            "kept": None
            if kept is None
            else {
                "object": kept.object_kind,
                "samples": kept.samples,
                "duration_s": kept.demo.duration,
                "kept_at": self.kept_at,
            },
            "replaying": self.device is not None and self.device.replaying,
        }


def create_router(control: Any, token: str = "") -> APIRouter:
    """The console's routes for an input station (``control`` as in :mod:`input_station.api`)."""
    router = APIRouter(tags=["console"])
    console = Console(control)
    guard = bearer_guard(token)
    stop = getattr(control, "stop_event", None)
    with contextlib.suppress(AttributeError):  # the station closes the console's device before its link
        control.console = console

    @router.get("/", response_class=HTMLResponse, include_in_schema=False)
    def page() -> HTMLResponse:
        return HTMLResponse(_asset("console.html"), headers={"Cache-Control": "no-cache"})

    @router.get("/static/{name}", include_in_schema=False)
    def asset(name: str) -> Response:
        if name not in ASSETS:
            raise HTTPException(404, f"no asset {name}")
        return Response(_asset(name), media_type=ASSETS[name], headers={"Cache-Control": "no-cache"})

    @router.get("/static/vendor/{name}", include_in_schema=False)
    def vendor(name: str) -> Response:
        if name not in VENDOR:
            raise HTTPException(404, f"no asset {name}")
        path = THREE_DIR / VENDOR[name]
        if not path.is_file():
            raise HTTPException(
                503, f"three.js is not installed ({path}): run scripts/ensure-three.sh (make install does)"
            )
        return Response(path.read_bytes(), media_type="text/javascript")

    @router.get("/console/scene")
    def scene() -> dict[str, Any]:
        stream = console.stream
        renderer = stream.haptics.renderer if stream is not None else _fallback_renderer()
        return scene_geometry(renderer)

    @router.get("/console/tasks")
    def tasks() -> dict[str, Any]:
        default = getattr(getattr(control, "config", None), "task", None) or TaskSettings()
        return {
            "tasks": [{"name": t.name, "label": t.label, "description": t.description} for t in TASKS],
            "default_task": DEFAULT_TASK,
            "submittable": list(TASKS.names()),
            "learners": [{"name": x.name, "label": x.label} for x in LEARNERS],
            "default_learner": default.learner,
            "objects": list(OBJECT_KINDS.names()),
        }

    @router.get("/console/state")
    def get_state() -> dict[str, Any]:
        return state(control, console)

    @router.get("/console/events")
    async def events(
        request: Request, hz: Annotated[float, Query(gt=0.0, le=30.0)] = 5.0
    ) -> StreamingResponse:
        async def stream() -> Any:
            yield "retry: 1000\n\n"
            while not (stop is not None and stop.is_set()):
                if await request.is_disconnected():
                    return
                data = await run_in_threadpool(state, control, console)
                yield f"event: state\ndata: {json.dumps(data, separators=(',', ':'))}\n\n"
                await asyncio.sleep(1.0 / hz)

        return StreamingResponse(
            stream(),
            media_type="text/event-stream",
            headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
        )

    @router.get("/console/plan/{job_id}")
    def plan(job_id: str) -> dict[str, Any]:
        return _plan(control, console, job_id)

    @router.post("/console/record", dependencies=[Depends(guard)])
    def record(body: RecordBody) -> dict[str, Any]:
        stream = console.stream
        if stream is None:
            raise HTTPException(409, "this station has no device stream (device.enabled = false)")
        recorder = stream.recorder
        try:
            if body.action == "start":
                device = console.get_device()
                if device.replaying:
                    raise HTTPException(409, "a replay is running: wait for it to end")
                recorder.start(body.object, stream.haptics.object_pose(body.object))
            elif body.action == "cancel":
                recorder.cancel()
            else:
                device = console.get_device()
                with device._lock:
                    last = device._seq
                if not recorder.wait_for(last, 2.0):
                    log.warning("console stop: pose %d was not rendered within 2 s; stopping anyway", last)
                console.kept = recorder.stop()
                console.kept_at = time.time()
        except RecordingError as exc:
            raise HTTPException(422, str(exc)) from None
        return console.recording_view()

    @router.post("/console/replay", dependencies=[Depends(guard)])
    def replay() -> dict[str, Any]:
        kept = console.kept
        if kept is None:
            raise HTTPException(409, "nothing recorded to replay")
        stream = console.stream
        if stream is not None and stream.recorder.recording:
            raise HTTPException(409, "recording: stop it before replaying")
        duration = console.get_device().play(kept.demo)
        return {"duration_s": duration, **console.recording_view()}

    @router.post("/console/submit", status_code=201, dependencies=[Depends(guard)])
    def submit(body: SubmitBody) -> dict[str, Any]:
        kept = console.kept
        if kept is None:
            raise HTTPException(409, "nothing recorded to submit: record a demonstration first")
        if body.task not in TASKS:
            raise HTTPException(422, f"unknown task {body.task!r} (known: {', '.join(TASKS.names())})")
        base = getattr(getattr(control, "config", None), "task", None) or TaskSettings()
        fields = {**(kept.task.model_dump() if kept.task else base.model_dump()), **(body.settings or {})}
        if body.learner is not None:
            fields["learner"] = body.learner
        try:
            task = TaskSettings.model_validate(fields)
            if body.task == DEFAULT_TASK:
                job = control.submit(kept.demo, kept.object_kind, kept.object_pose, task, source="console")
            else:  # a task of several steps: the recording cut where the grip changes, against the model
                poses = {name: control.model.pose(name) for name in OBJECTS}
                n_basis = getattr(getattr(control, "config", None), "n_basis", 50)
                request = encode_task(kept.demo, poses, task_kind=body.task, task=task, n_basis=n_basis)
                job = control.submit_request(request, source="console")
        except TaskError as exc:
            raise HTTPException(422, f"not a {body.task} task: {exc}") from None
        except ValueError as exc:
            raise HTTPException(422, f"could not submit: {exc}") from None
        return {
            "job_id": job.job_id,
            "task": body.task,
            "object_kind": kept.object_kind,
            "learner": task.learner,
            "samples": kept.samples,
        }

    @router.websocket("/console/device")
    async def device_socket(ws: WebSocket) -> None:
        await ws.accept()
        try:
            hello = json.loads(await ws.receive_text())
        except (WebSocketDisconnect, ValueError):
            return
        given = str(hello.get("token", "")) if isinstance(hello, dict) else ""
        if not token or not hmac.compare_digest(given, token):
            await ws.send_text(json.dumps({"type": "refused", "error": "wrong or missing token"}))
            await ws.close(code=4403)
            return
        try:
            device = console.get_device()
        except HTTPException as exc:
            await ws.send_text(json.dumps({"type": "refused", "error": exc.detail}))
            await ws.close(code=4409)
            return
        stream = console.stream
        renderer = stream.haptics.renderer
        console.driver = ws
        loop = asyncio.get_running_loop()
        fresh = asyncio.Event()
        pending = threading.Event()

        def wake() -> None:  # a Zenoh thread: schedule only
            if not pending.is_set():
                pending.set()
                loop.call_soon_threadsafe(fresh.set)

        device.attach(wake)
        await ws.send_text(json.dumps({"type": "ready", "rate": device.rate}))

        async def send_answers() -> None:
            last_sent, last_input = 0.0, -2
            while True:
                await fresh.wait()
                fresh.clear()
                pending.clear()
                fb = device.latest
                sent = None if fb is None else device.sent(fb.seq)
                if sent is None:  # another device's answer, or one this device forgot
                    continue
                now = time.monotonic()
                if sent[0] == last_input and now - last_sent < ANSWER_GAP:
                    await asyncio.sleep(ANSWER_GAP - (now - last_sent))
                    fb = device.latest
                    sent = device.sent(fb.seq)
                    if sent is None:
                        continue
                input_id, pose, grip = sent
                hand = pose.copy()
                hand[:3] = fb.proxy
                bodies, held = hand_bodies(renderer, hand, grip)
                touching = [f for i, f in enumerate(FINGERS) if fb.fingers >> i & 1 or f in held]
                await ws.send_text(
                    json.dumps(
                        {
                            "type": "force",
                            "seq": fb.seq,
                            "input": input_id,
                            "force": _r(fb.force, 4),
                            "normal": _r(fb.normal, 4),
                            "depth": round(fb.depth, 6),
                            "proxy": _r(fb.proxy),
                            "contact": fb.contact,
                            "grasping": fb.grasping or bool(held),
                            "holding": held,
                            "recording": fb.recording,
                            "touching": touching,
                            "palm": bool(fb.fingers >> 5 & 1),
                            "latency_ms": round(fb.latency * 1e3, 3),
                            "device": _r(pose),
                            "grip": round(grip, 4),
                            "bodies": bodies,
                            "replaying": device.replaying,
                        },
                        separators=(",", ":"),
                    )
                )
                last_sent, last_input = time.monotonic(), input_id

        sender = asyncio.create_task(send_answers())
        try:
            while True:
                msg = json.loads(await ws.receive_text())
                if not isinstance(msg, dict) or msg.get("type") != "pose":
                    continue
                if console.driver is not ws:
                    await ws.send_text(json.dumps({"type": "taken"}))
                    continue
                try:
                    device.set_input(
                        int(msg.get("id", 0)),
                        msg["pose"],
                        msg.get("vel", [0.0] * 6),
                        float(msg.get("grip", 0)),
                    )
                except (KeyError, TypeError, ValueError) as exc:
                    await ws.send_text(json.dumps({"type": "error", "error": f"bad pose message: {exc}"}))
        except (WebSocketDisconnect, RuntimeError, ValueError):
            pass
        finally:
            sender.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await sender
            if console.driver is ws:
                console.driver = None
                device.attach(None)

    return router


class _Fallback:
    renderer: Any = None


def _fallback_renderer() -> Any:
    if _Fallback.renderer is None:
        from input_station.haptics import HapticRenderer

        _Fallback.renderer = HapticRenderer()
    return _Fallback.renderer


def _plan(control: Any, console: Console, job_id: str) -> dict[str, Any]:
    """The ghost of a job's plan: its DMP (the learned one if the result carries it, else the
    demonstration's) rolled out and moved with the object from where the operator saw it to where the
    avatar last reported it; the hand closed at its end is the grasp picture."""
    job = control.store.get(job_id)
    if job is None:
        raise HTTPException(404, f"no job {job_id}")
    data = control.store.request(job_id)
    try:
        request = codec.decode(data, expect=JobRequest, max_size=max(len(data), 1024)) if data else None
    except Exception:
        request = None
    if request is None:
        raise HTTPException(409, f"job {job_id} has no readable request")
    spec = request.dmp
    learned = (job.result or {}).get("dmp")
    if learned:
        with contextlib.suppress(Exception):
            spec = type(spec).model_validate(learned)
    _, poses = spec.to_dmp().rollout()
    seen = np.asarray(request.object_pose, dtype=float)
    name = request.object_kind
    world = control.model.snapshot()
    reported = world["objects"].get(name) if world["world_seq"] is not None else None
    if reported is None:
        reported = world["objects"].get(resolve_object(name), seen)
    move = frames.pose_to_matrix(np.asarray(reported, dtype=float)) @ np.linalg.inv(
        frames.pose_to_matrix(seen)
    )
    moved = np.array(
        [frames.matrix_to_pose(move @ frames.pose_to_matrix(p)) for p in poses[:: max(1, len(poses) // 80)]]
    )
    goal = frames.matrix_to_pose(move @ frames.pose_to_matrix(poses[-1]))
    stream = console.stream
    renderer = stream.haptics.renderer if stream is not None else _fallback_renderer()
    result = job.result or {}
    bodies, held = hand_bodies(renderer, goal, 1.0, {name: reported})
    return {
        "job_id": job_id,
        "object": name,
        "object_pose": _r(reported),
        "path": [_r(p[:3]) for p in moved],
        "goal": _r(goal),
        "learned": bool(learned),
        "final": job.result is not None,
        "state": job.state,
        "fingers": result.get("fingers"),
        "lifted": result.get("lifted"),
        "bodies": bodies,
        "holding": held,
    }
