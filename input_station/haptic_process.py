"""The haptic loop in a process of its own, and the station's side of it.

Why a process
-------------
The haptic loop (:class:`input_station.haptics.HapticService`) answers every device pose within a
millisecond. In the station's process it shares one interpreter lock with everything else the station does
in Python: the intake and timer threads, uvicorn's event loop serving the API, the operator console's
WebSocket and its snapshots (which compute the scene's geoms and encode JSON several times a second), the
recorder. Whenever one of those holds the lock, a pose that has arrived waits (the ``wait`` part of the
loop's :class:`input_station.haptics.Breakdown`), and a step that is running is preempted at every switch
interval (its ``render`` part grows). In a process of its own the loop's only company is Zenoh's callback
threads, which hand it the poses; a garbage collection there is rare and short (the objects of the
set-up are frozen out of it, :func:`gc.freeze`).

What a process alone does not fix is the machine: measured on a shared 2-core machine
(``bench/haptics.py``), the slowest poses spent their time neither in a garbage collection nor waiting for
an interpreter lock the station held, but in the render step and the hand-over being preempted by other
processes (the ``render`` and ``wait`` parts of the tail grew with the load average, in the process as
in the thread). So the process asks for the kernel's real-time round-robin scheduler
(:func:`realtime`, ``device.realtime_priority``): a pose that arrives then runs at once instead of
queueing behind every runnable process.

How it is wired
---------------
The child (:func:`serve`, started with the ``spawn`` context) opens its own Zenoh session connected to the
station's listen endpoint, like a device driver, and runs the same :class:`HapticService` there: it hears
the poses on :data:`input_station.device.POSE_KEY` and answers on :data:`input_station.device.FORCE_KEY`.
Where the haptic scene's objects are comes from the station on :data:`input_station.device.SCENE_KEY`
(:class:`SceneFeed` stands in for the local model); once a second the child publishes its counters and its
latency breakdown on :data:`input_station.device.LOOP_KEY`.

The station's side (:class:`HapticProcess`) has the interface of :class:`HapticService` that the rest of
the station uses (``snapshot``, ``object_pose``, ``sync_world``, ``renderer`` for the display's frames). It
observes the stream as any listener on the site's domain could: it joins each force answer to its pose by
``seq`` (orientation and grip from the pose, the virtual hand's position, force and contact from the
answer), feeds the recorder with the virtual hand's poses, keeps the device state for displays, and
publishes the scene when the local model has taken a newer WorldState — except while recording, as in
the thread.
"""

from __future__ import annotations

import contextlib
import gc
import logging
import multiprocessing as mp
import os
import queue
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import msgpack
import numpy as np
import zenoh

from common.scene import FINGERS, resolve_object
from input_station.device import (
    FORCE_KEY,
    LOOP_KEY,
    POSE_KEY,
    SCENE_KEY,
    DeviceProtocolError,
    ForceFeedback,
    decode_force,
    decode_pose,
)
from input_station.haptics import (
    DeviceState,
    HapticParams,
    HapticRenderer,
    HapticService,
    LatencyLog,
    state_snapshot,
)

if TYPE_CHECKING:
    from input_station.config import DeviceSettings
    from input_station.local_model import LocalModel
    from input_station.recorder import Recorder

log = logging.getLogger(__name__)
Array = np.ndarray
SCENE_REPEAT = 1.0  # s: the scene is published again this often (a child that subscribed late gets it)
POSES_KEPT = 4096  # poses waiting for their answer (by seq)
EARLY_KEPT = 256  # answers waiting for their pose


# ---------------------------------------------------------------------------------------------- child
class SceneFeed:
    """Where the station has the haptic scene's objects, from :data:`SCENE_KEY`: what
    :class:`HapticService` reads from a local model (``world_seq``, ``world_stamp``, ``pose``).

    The Zenoh callback (:meth:`offer`) only keeps the newest payload; the loop thread decodes it when it
    asks for ``world_seq``."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._raw: bytes | None = None
        self._seq: int | None = None
        self._stamp: float | None = None
        self._poses: dict[str, Array] = {}

    def offer(self, sample: zenoh.Sample) -> None:
        data = sample.payload.to_bytes()
        with self._lock:
            self._raw = data

    def _take(self) -> None:
        with self._lock:
            raw, self._raw = self._raw, None
        if raw is None:
            return
        try:
            msg = msgpack.unpackb(raw, raw=False)
            seq = int(msg["seq"])
            poses = {str(k): np.asarray(v, dtype=float) for k, v in msg["objects"].items()}
            stamp = None if msg.get("stamp") is None else float(msg["stamp"])
        except (ValueError, KeyError, TypeError, AttributeError, msgpack.ExtraData) as exc:
            log.warning("bad scene message: %s", exc)
            return
        if seq != self._seq and all(p.shape == (6,) and np.all(np.isfinite(p)) for p in poses.values()):
            self._seq, self._stamp, self._poses = seq, stamp, poses

    @property
    def world_seq(self) -> int | None:
        self._take()
        return self._seq

    @property
    def world_stamp(self) -> float | None:
        return self._stamp

    def pose(self, name: str) -> Array:
        return self._poses[name].copy()


def realtime(priority: int) -> str:
    """Put this process under ``SCHED_RR`` at ``priority`` (0: leave it alone); what it runs under now,
    for the health report: ``"rr:<priority>"``, ``"other"`` or ``"other (<why not>)"``.

    Called before the process opens its Zenoh session: the session's threads (which receive the poses
    and hand them over) are created afterwards and inherit the policy, as does the loop thread."""
    if priority <= 0:
        return "other"
    try:
        os.sched_setscheduler(0, os.SCHED_RR, os.sched_param(priority))
    except (OSError, AttributeError) as exc:  # no CAP_SYS_NICE / rtprio limit, or not Linux
        log.warning("haptic loop: no real-time priority (%s); it runs at ordinary priority", exc)
        return f"other ({exc.__class__.__name__}: {exc})"
    return f"rr:{os.sched_getparam(0).sched_priority}"


def serve(endpoint: str, settings: dict[str, Any], stop: Any, ready: Any) -> None:
    """The child process: the haptic loop on its own Zenoh session, connected to ``endpoint``, until
    ``stop`` (a multiprocessing event) is set or the station's process is gone."""
    from common.service import configure_logging
    from common.zenoh_config import ZenohSettings, open_session
    from input_station.config import DeviceSettings

    configure_logging("WARNING")
    device = DeviceSettings.model_validate(settings)
    sched = realtime(device.realtime_priority)
    session = open_session(ZenohSettings(mode="client", connect=[endpoint]))
    feed = SceneFeed()
    scene_sub = session.declare_subscriber(SCENE_KEY, feed.offer)
    service = HapticService(device, feed)  # type: ignore[arg-type]  # the feed reads as a local model
    stats = session.declare_publisher(LOOP_KEY)
    parent = mp.parent_process()
    gc.collect()
    gc.freeze()  # the scene, the modules and the session: nothing a collection needs to look at again
    service.start(session)
    ready.set()
    try:
        while not stop.wait(1.0):
            if parent is not None and not parent.is_alive():
                break
            snap = service.snapshot()
            stats.put(
                msgpack.packb(
                    {
                        "counters": snap["counters"],
                        "latency": snap["latency"],
                        "loop": {**snap["loop"], "mode": "process", "sched": sched},
                        "world_seq": snap["world_seq"],
                    }
                )
            )
    finally:
        service.close()
        for item in (stats, scene_sub):
            with contextlib.suppress(Exception):  # best effort
                item.undeclare()
        session.close()


# ---------------------------------------------------------------------------------------------- station
class HapticProcess:
    """The haptic loop in a child process, seen from the station (module docstring).

    Construct like :class:`HapticService` plus the station's Zenoh ``endpoint`` the child connects to;
    :meth:`start` with the station's session; :meth:`close` before the session closes.
    """

    def __init__(
        self,
        settings: DeviceSettings,
        model: LocalModel,
        recorder: Recorder | None = None,
        *,
        endpoint: str,
        clock: Callable[[], float] = time.time,
        start_timeout: float = 120.0,
    ) -> None:
        self.settings = settings
        self.local_model = model
        self.recorder = recorder
        self.endpoint = endpoint
        self.clock = clock
        self.start_timeout = start_timeout
        # The display's frames and the objects' poses; this copy of the scene is never stepped.
        self.renderer = HapticRenderer(HapticParams.from_settings(settings))
        self.latency = LatencyLog()
        self.state = DeviceState()
        self.counters = {"poses": 0, "answered": 0, "unmatched": 0, "bad": 0, "world_updates": 0}
        self.world_seq: int | None = None
        self.world_stamp: float | None = None
        self.loop_stats: dict[str, Any] = {}
        self._scene_seq = 0
        self._scene_sent = 0.0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._queue: queue.SimpleQueue[tuple[int, bytes]] = queue.SimpleQueue()
        self._poses: OrderedDict[int, tuple[float, Array, float]] = OrderedDict()
        self._early: OrderedDict[int, ForceFeedback] = OrderedDict()
        self._subs: list[Any] = []
        self._scene_pub: Any = None
        self._thread: threading.Thread | None = None
        self._proc: Any = None
        self._proc_stop: Any = None
        self._ready: Any = None

    # ------------------------------------------------------------------ lifecycle
    def start(self, session: zenoh.Session) -> HapticProcess:
        ctx = mp.get_context("spawn")
        self._proc_stop, self._ready = ctx.Event(), ctx.Event()
        self._proc = ctx.Process(
            target=serve,
            args=(self.endpoint, self.settings.model_dump(mode="json"), self._proc_stop, self._ready),
            name="mmt-haptics",
            daemon=True,
        )
        self._proc.start()
        self._scene_pub = session.declare_publisher(SCENE_KEY)
        q = self._queue
        for kind, key in enumerate((POSE_KEY, FORCE_KEY, LOOP_KEY)):

            def enqueue(sample: Any, k: int = kind) -> None:  # the callback only hands the bytes over
                q.put((k, sample.payload.to_bytes()))

            self._subs.append(session.declare_subscriber(key, enqueue))
        self.sync_world(force=True)
        self._thread = threading.Thread(target=self._observe, name="haptics-observer", daemon=True)
        self._thread.start()
        log.info("haptic loop in process %d, connected to %s", self._proc.pid, self.endpoint)
        return self

    def wait_ready(self, timeout: float | None = None) -> bool:
        """True once the child's loop runs (it then answers poses)."""
        return bool(self._ready is not None and self._ready.wait(timeout))

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

    def close(self) -> None:
        self._stop.set()
        if self._proc_stop is not None:
            self._proc_stop.set()
        for item in (*self._subs, self._scene_pub):
            if item is not None:
                with contextlib.suppress(Exception):  # best effort
                    item.undeclare()
        self._subs, self._scene_pub = [], None
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        if self._proc is not None:
            self._proc.join(10.0)
            if self._proc.is_alive():
                log.warning("the haptic process did not stop; terminating it")
                self._proc.terminate()
                self._proc.join(5.0)

    # ------------------------------------------------------------------ observing the stream
    def _observe(self) -> None:
        while not self._stop.is_set():
            try:
                kind, data = self._queue.get(timeout=0.1)
            except queue.Empty:
                kind, data = -1, b""
            try:
                self.sync_world()
                if kind == 0:
                    self._on_pose(data)
                elif kind == 1:
                    self._on_force(data)
                elif kind == 2:
                    self.loop_stats = msgpack.unpackb(data, raw=False)
            except Exception:
                log.exception("haptic observer: could not handle a sample")

    def _on_pose(self, data: bytes) -> None:
        try:
            pose = decode_pose(data)
        except DeviceProtocolError:
            self.counters["bad"] += 1
            return
        early = self._early.pop(pose.seq, None)
        if early is not None:  # its answer was queued first (the two callbacks race for the GIL)
            self._answered(early, (pose.stamp, pose.pose, pose.grip))
            return
        poses = self._poses
        poses[pose.seq] = (pose.stamp, pose.pose, pose.grip)
        while len(poses) > POSES_KEPT:
            poses.popitem(last=False)

    def _on_force(self, data: bytes) -> None:
        try:
            fb = decode_force(data)
        except DeviceProtocolError:
            self.counters["bad"] += 1
            return
        self.latency.add(fb.latency)
        sent = self._poses.pop(fb.seq, None)
        if sent is None:  # its pose is not here yet (or never reached this session): wait for it a while
            self._early[fb.seq] = fb
            while len(self._early) > EARLY_KEPT:
                self._early.popitem(last=False)
                self.counters["unmatched"] += 1
            return
        self._answered(fb, sent)

    def _answered(self, fb: ForceFeedback, sent: tuple[float, Array, float]) -> None:
        stamp, device, grip = sent
        proxy = device.copy()
        proxy[:3] = fb.proxy
        if self.recorder is not None:
            self.recorder.offer(fb.seq, stamp, proxy, grip)
        grasp = tuple(f for i, f in enumerate(FINGERS) if fb.grasping and fb.fingers >> i & 1)
        with self._lock:
            self.counters["poses"] += 1
            self.counters["answered"] += 1
            s = self.state
            s.device, s.proxy, s.grip, s.force = device, proxy, grip, fb.force
            s.depth, s.contact, s.grasp_fingers, s.touching = fb.depth, fb.contact, grasp, fb.fingers
            s.seq, s.at = fb.seq, self.clock()

    # ------------------------------------------------------------------ the scene
    def sync_world(self, *, force: bool = False) -> bool:
        """Publish the local model's poses to the loop if it has taken a newer WorldState (not while
        recording unless ``force``); True if they moved. The scene is re-published every
        :data:`SCENE_REPEAT` seconds as well."""
        seq = self.local_model.world_seq
        moved = False
        if force or (seq != self.world_seq and not (self.recorder is not None and self.recorder.recording)):
            poses = {name: self.local_model.pose(name) for name in self.renderer.objects}
            self.renderer.set_objects(poses)
            with self._lock:
                moved = seq != self.world_seq
                self.world_seq, self.world_stamp = seq, self.local_model.world_stamp
                self.counters["world_updates"] += int(moved)
                self._scene_seq += 1
            self._scene_sent = 0.0
        now = time.monotonic()
        pub = self._scene_pub
        if pub is not None and now - self._scene_sent >= SCENE_REPEAT:
            self._scene_sent = now
            msg = {
                "seq": self._scene_seq,
                "stamp": self.world_stamp,
                "objects": {n: [float(v) for v in p] for n, p in self.renderer.objects.items()},
            }
            with contextlib.suppress(Exception):  # the session may be closing
                pub.put(msgpack.packb(msg))
        return moved

    # ------------------------------------------------------------------ views
    def object_pose(self, target: str) -> Array:
        """Where the haptic scene has ``target`` (a name or kind) now: what the operator feels."""
        return self.renderer.objects[resolve_object(target)].copy()

    def snapshot(self) -> dict[str, Any]:
        """As :meth:`HapticService.snapshot`; ``loop`` is the child's own breakdown (its latest report)."""
        now = self.clock()
        with self._lock:
            out = state_snapshot(self.state, now, self.world_seq, self.world_stamp)
            counters = dict(self.counters)
        child = self.loop_stats.get("counters") or {}
        counters["skipped"] = int(child.get("skipped", 0))
        out["counters"] = counters
        out["latency"] = self.latency.summary()
        out["loop"] = {
            "mode": "process",
            "pid": self.pid,
            "alive": bool(self._proc is not None and self._proc.is_alive()),
            **(self.loop_stats.get("loop") or {}),
        }
        out["objects"] = {n: [float(v) for v in p] for n, p in self.renderer.objects.items()}
        return out
