"""Demonstrations recorded from the device stream, and the record commands that start and stop them.

Between a record start and stop the haptic loop (:mod:`input_station.haptics`) hands every pose it renders
to the :class:`Recorder`: the device's stamp, the **virtual hand's** pose (the god-object, which stays on
surfaces the device presses into) and the grip command. At stop the samples are resampled at the
recording's fixed rate (linear interpolation on the device's own clock, angles unwrapped first) into a
:class:`common.scripted_operator.Demonstration`, exactly what a demonstration file becomes
(:mod:`input_station.demo_files`), and submitted as a job (``InputDaemon.submit``) with the object's pose as
the operator felt it when the recording started (the haptic scene does not follow WorldState reports while
recording).

:class:`RecordService` answers the record commands (queries on :data:`input_station.device.RECORD_KEY`,
the protocol in :mod:`input_station.device`). Its Zenoh callback only queues the query; a worker thread
handles it, waiting for the haptic loop to render the stop's ``last_seq`` and encoding the job, and replies.
"""

from __future__ import annotations

import contextlib
import logging
import math
import queue
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import zenoh
from numpy.typing import ArrayLike, NDArray

from common.messages import TaskSettings
from common.scene import resolve_object
from common.scripted_operator import Demonstration
from input_station.device import RECORD_KEY, DeviceProtocolError, RecordCommand, RecordReply

log = logging.getLogger(__name__)
Array = NDArray[np.float64]

MIN_RATE = 10.0
MAX_RATE = 1000.0


class RecordingError(ValueError):
    """A record command that cannot be carried out (not recording, too short, bad object or rate)."""


@dataclass(frozen=True)
class Recording:
    """A finished recording: the demonstration and what the job needs besides it."""

    demo: Demonstration
    object_kind: str
    object_pose: Array
    task: TaskSettings | None
    samples: int


def resample(stamps: ArrayLike, poses: ArrayLike, grip: ArrayLike, rate: float) -> Demonstration:
    """Samples at irregular ``stamps`` (s) → a demonstration at ``rate`` Hz from the first stamp (times from
    0). Angles are unwrapped before interpolating; repeated stamps keep their last sample."""
    t = np.asarray(stamps, dtype=float)
    p = np.asarray(poses, dtype=float)
    g = np.asarray(grip, dtype=float)
    order = np.argsort(t, kind="stable")
    t, p, g = t[order], p[order], g[order]
    keep = np.append(np.diff(t) > 0, True)  # last of each run of equal stamps
    t, p, g = t[keep], p[keep], g[keep]
    if t.shape[0] < 2:
        raise RecordingError(f"a recording needs at least two distinct samples, got {t.shape[0]}")
    t = t - t[0]
    n = math.floor(t[-1] * rate + 1e-9) + 1
    if n < 2:
        raise RecordingError(f"the recording is shorter than one sample period ({t[-1]:.4f} s at {rate} Hz)")
    grid = np.arange(n) / rate
    p = p.copy()
    p[:, 3:6] = np.unwrap(p[:, 3:6], axis=0)
    out = np.column_stack([np.interp(grid, t, p[:, k]) for k in range(6)])
    return Demonstration(times=grid, poses=out, grip=np.clip(np.interp(grid, t, g), 0.0, 1.0))


class Recorder:
    """Collects rendered poses between :meth:`start` and :meth:`stop` (thread-safe).

    :meth:`offer` is called by the haptic loop for every pose it renders, recording or not (it also keeps
    the last rendered seq, which :meth:`wait_for` waits on); it is cheap when not recording.
    """

    def __init__(self, *, default_rate: float = 100.0, max_duration: float = 300.0) -> None:
        self.default_rate = default_rate
        self.max_duration = max_duration
        self._cond = threading.Condition()
        self._recording = False
        self._stamps: list[float] = []
        self._poses: list[Array] = []
        self._grip: list[float] = []
        self._object = ""
        self._object_pose = np.zeros(6)
        self._rate = default_rate
        self._task: TaskSettings | None = None
        self._last_seq = 0
        self._overflow = False
        self._waiting = 0

    @property
    def recording(self) -> bool:
        return self._recording

    def start(
        self,
        object_kind: str,
        object_pose: ArrayLike,
        *,
        rate: float | None = None,
        task: TaskSettings | None = None,
    ) -> None:
        """Start a new recording (dropping one in progress)."""
        resolve_object(object_kind)
        r = self.default_rate if rate is None else float(rate)
        if not (math.isfinite(r) and MIN_RATE <= r <= MAX_RATE):
            raise RecordingError(f"the recording rate must be between {MIN_RATE} and {MAX_RATE} Hz, got {r}")
        with self._cond:
            self._stamps, self._poses, self._grip = [], [], []
            self._object, self._object_pose = object_kind, np.asarray(object_pose, dtype=float).copy()
            self._rate, self._task, self._overflow = r, task, False
            self._recording = True

    def offer(self, seq: int, stamp: float, pose: Array, grip: float) -> None:
        """One rendered pose (``pose`` the virtual hand's 6-D pose)."""
        with self._cond:
            self._last_seq = seq
            if self._recording:
                if self._stamps and stamp - self._stamps[0] > self.max_duration:
                    self._overflow = True
                    self._recording = False
                else:
                    self._stamps.append(stamp)
                    self._poses.append(pose)
                    self._grip.append(grip)
            if self._waiting:
                self._cond.notify_all()

    def wait_for(self, seq: int, timeout: float) -> bool:
        """Wait until the pose ``seq`` (or a later one) has been rendered; True if it has."""
        deadline = time.monotonic() + timeout
        with self._cond:
            self._waiting += 1
            try:
                while self._last_seq < seq:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        return False
                    self._cond.wait(left)
                return True
            finally:
                self._waiting -= 1

    def stop(self) -> Recording:
        """End the recording and return it; :class:`RecordingError` if there is none or it is unusable."""
        with self._cond:
            if not self._recording and not self._overflow and not self._stamps:
                raise RecordingError("not recording")
            self._recording = False
            stamps, poses, grip = self._stamps, self._poses, self._grip
            self._stamps, self._poses, self._grip = [], [], []
            overflow, self._overflow = self._overflow, False
        if overflow:
            raise RecordingError(f"the recording ran past {self.max_duration:.0f} s and was dropped")
        demo = resample(stamps, np.array(poses).reshape(-1, 6), grip, self._rate)
        return Recording(demo, self._object, self._object_pose, self._task, len(stamps))

    def cancel(self) -> None:
        with self._cond:
            self._recording, self._overflow = False, False
            self._stamps, self._poses, self._grip = [], [], []

    def status(self) -> dict[str, Any]:
        with self._cond:
            n = len(self._stamps)
            duration = self._stamps[-1] - self._stamps[0] if n > 1 else 0.0
            return {
                "recording": self._recording,
                "samples": n,
                "duration_s": duration,
                "object": self._object or None,
                "rate": self._rate,
            }


class RecordService:
    """Answers record commands on :data:`RECORD_KEY`; a stop submits the recording as a job.

    ``submit`` is ``InputDaemon.submit`` (``demo, object_kind, object_pose, task, source=...``);
    ``object_pose`` gives the haptic scene's pose of an object (what the operator feels now);
    ``default_task`` is the station's default TaskSettings, which a start's ``task`` fields override.
    """

    def __init__(
        self,
        recorder: Recorder,
        submit: Callable[..., Any],
        object_pose: Callable[[str], Array],
        default_task: TaskSettings,
        *,
        stop_wait: float = 2.0,
    ) -> None:
        self.recorder = recorder
        self.submit = submit
        self.object_pose = object_pose
        self.default_task = default_task
        self.stop_wait = stop_wait
        self.last_job_id: str | None = None
        self._queue: queue.Queue[zenoh.Query | None] = queue.Queue()
        self._queryable: Any = None
        self._thread: threading.Thread | None = None

    def start(self, session: zenoh.Session) -> RecordService:
        self._queryable = session.declare_queryable(RECORD_KEY, self._queue.put)
        self._thread = threading.Thread(target=self._run, name="recorder", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        if self._queryable is not None:
            with contextlib.suppress(Exception):  # best effort
                self._queryable.undeclare()
            self._queryable = None
        self._queue.put(None)
        if self._thread is not None:
            self._thread.join(timeout=5.0)

    def _run(self) -> None:
        while True:
            query = self._queue.get()
            if query is None:
                return
            try:
                payload = query.payload.to_bytes() if query.payload is not None else b""
                reply = self.handle(payload)
                query.reply(query.key_expr, reply.encode())
            except Exception:
                log.exception("record command failed")
                with contextlib.suppress(Exception):  # best effort
                    query.reply_err(b"internal error")
            finally:
                query.drop()

    def handle(self, payload: bytes) -> RecordReply:
        """Carry out one record command (msgpack ``payload``) and return the reply."""
        try:
            cmd = RecordCommand.decode(payload)
            return self._do(cmd)
        except (DeviceProtocolError, RecordingError, ValueError) as exc:
            return self._reply(ok=False, error=str(exc))

    def _reply(self, *, ok: bool, job_id: str | None = None, error: str | None = None) -> RecordReply:
        st = self.recorder.status()
        return RecordReply(
            ok=ok,
            recording=st["recording"],
            samples=st["samples"],
            duration_s=st["duration_s"],
            object=st["object"],
            job_id=job_id,
            error=error,
        )

    def _do(self, cmd: RecordCommand) -> RecordReply:
        if cmd.action == "status":
            return self._reply(ok=True)
        if cmd.action == "cancel":
            self.recorder.cancel()
            return self._reply(ok=True)
        if cmd.action == "start":
            task = self._task(cmd.task)
            self.recorder.start(cmd.object, self.object_pose(cmd.object), rate=cmd.rate, task=task)
            log.info("recording a demonstration of the %s", cmd.object)
            return self._reply(ok=True)
        # stop
        if cmd.last_seq is not None and not self.recorder.wait_for(cmd.last_seq, self.stop_wait):
            log.warning(
                "pose %d was not rendered within %.1f s; stopping anyway", cmd.last_seq, self.stop_wait
            )
        rec = self.recorder.stop()
        job = self.submit(rec.demo, rec.object_kind, rec.object_pose, rec.task, source="device")
        self.last_job_id = job.job_id
        log.info("recorded %d samples (%.2f s): job %s", rec.samples, rec.demo.duration, job.job_id)
        st = self._reply(ok=True, job_id=job.job_id)
        return RecordReply(**{**st.__dict__, "samples": rec.samples, "duration_s": rec.demo.duration})

    def _task(self, fields: Mapping[str, Any] | None) -> TaskSettings | None:
        if not fields:
            return None
        try:
            return TaskSettings.model_validate({**self.default_task.model_dump(), **dict(fields)})
        except ValueError as exc:
            raise RecordingError(f"bad task settings: {exc}") from None
