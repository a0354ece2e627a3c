"""The input-station daemon: encode demonstrations, send them with custody, keep the delayed view.

- A demonstration (scripted, uploaded, or recorded) becomes a JobRequest (:mod:`input_station.demo_files`),
  is **stored before it is first sent**, and is re-sent with backoff until the avatar's JobAck arrives
  (docs/architecture.md#delivery-over-a-lossy-link).
- Downlink statuses are whole snapshots: the freshest per job (highest ``seq``) is kept, with the local time
  it arrived; a final JobResult is stored once and acknowledged every time it arrives (the avatar re-sends
  it until it hears the acknowledgement).
- WorldState reports move the objects of the local model (:class:`input_station.local_model.LocalModel`),
  so the next demonstration is made against the latest known world.
- Heartbeats go out and come in; the API says whether the remote site is reachable.

Threads (the shared station machinery, :class:`common.station.Station`, supervised): Zenoh callbacks only
queue; an intake thread dispatches each sample on its key's kind, decoded and checked once
(:func:`common.station.decode_sample`); a timer thread re-sends and beats; uvicorn serves
:mod:`input_station.api` in its own thread.

The store's folder is the daemon's state folder: the store is locked before it opens (one input station
per job book, :mod:`common.store_lock`), MuJoCo's warnings log and this run's generated HTTP token (when
none is configured, :func:`common.service.http_token`) go there. Uploads are parsed and encoded in a
process of their own (:class:`input_station.uploads.UploadWorker`).
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Final

import numpy as np
import zenoh
from numpy.typing import ArrayLike

from common import codec, keys
from common.custody import Outbox
from common.messages import (
    JobAck,
    JobCancel,
    JobRequest,
    JobResult,
    JobStatus,
    ResultAck,
    TaskSettings,
    WorldState,
)
from common.mujoco_log import LOG_NAME, reset_log, route_log
from common.scene import OBJECTS
from common.scripted_operator import Demonstration
from common.service import http_token
from common.station import Refusal, Station
from common.store_lock import StoreLock
from common.transport import Received
from input_station.api import create_app
from input_station.config import InputConfig
from input_station.demo_files import encode_job
from input_station.haptics import DeviceStream
from input_station.local_model import LocalModel
from input_station.store import InputJob, InputStore
from input_station.uploads import UploadWorker, decode_prepared

log = logging.getLogger(__name__)


# What a result does not carry but the final status does (the attempt, its story, the step of a task):
# kept from the last status held, so the view is the same whether the final status or the result arrives
# first (both have the final seq; the first one in is kept).
CARRIED_STATUS_FIELDS: Final = ("attempt", "story", "step", "steps", "step_kind", "step_object")


def _carried(held: dict[str, Any] | None, final_state: str) -> dict[str, Any]:
    """The fields of the last held status that a result's status keeps; a task's step ends in the job's
    final state."""
    out = {k: held[k] for k in CARRIED_STATUS_FIELDS if held is not None and held.get(k) is not None}
    if out.get("step") is not None:
        out["step_status"] = final_state
    return out


class InputDaemon(Station):
    """The input station: construct with a config, :meth:`start`, later :meth:`close`."""

    def __init__(self, config: InputConfig, *, clock: Callable[[], float] = time.time) -> None:
        super().__init__(
            name="input station",
            site=config.site,
            uplink=True,
            expected_delay=config.expected_delay,
            max_size=config.max_message_size,
            counters=(
                "sent",
                "resent",
                "acks",
                "statuses",
                "stale_statuses",
                "results",
                "duplicate_results",
                "world_states",
                "bad_downlink",
            ),
            tick=0.05,
            clock=clock,
        )
        self.config = config
        self.state_dir = Path(config.store).absolute().parent
        self.store_lock = StoreLock(config.store, "input station").acquire()  # before the store opens
        self.store = InputStore(config.store, clock=clock)
        self.token_file: Path | None = None  # this run's generated HTTP token, if none is configured
        self.model = LocalModel(clock=clock)
        self.outbox: Outbox[str] = Outbox(expected_delay=config.expected_delay)
        self.device: DeviceStream | None = None  # the haptic device stream (input_station.haptics)
        self.uploads = UploadWorker()  # uploads are parsed in a process of their own
        self.console: Any = (
            None  # the operator console's server side (input_station.console), set by its routes
        )
        self.route(keys.Kind.JOB_ACK, JobAck, self._on_ack)
        self.route(keys.Kind.JOB_STATUS, JobStatus, self._on_status)
        self.route(keys.Kind.JOB_RESULT, JobResult, self._on_result)
        self.route(keys.Kind.WORLD, WorldState, self._on_world)
        self.every(0.0, self._resend_jobs)

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> InputDaemon:
        cfg = self.config
        route_log(self.state_dir / LOG_NAME)
        self.uploads.warm()
        now = self.clock()
        for job_id in self.store.unacknowledged():
            with self._lock:
                self.outbox.add(job_id, job_id, now - 1e9)  # due at once: custody still open
        transport = self.open_link(cfg.zenoh)
        if cfg.device.enabled:
            self.device = DeviceStream(self, cfg.device).start(transport.session)
        token_file = self.state_dir / f"{cfg.site}-http.token"
        token, generated = http_token(cfg.http, token_file)
        self.token_file = token_file if generated else None
        http = self.serve_http(create_app(self, token, cfg.task), cfg.http)
        log.info(
            "input station up: Zenoh %s, HTTP %s:%d",
            cfg.zenoh.listen or cfg.zenoh.connect,
            cfg.http.host,
            http.port,
        )
        return self

    def close(self) -> None:
        parts = (self.console, self.device)  # the console is a device on the stream: it goes first
        self.close_link(unlink=[part.close for part in parts if part is not None])
        self.uploads.close()
        self.store.close()
        if self.token_file is not None:
            self.token_file.unlink(missing_ok=True)
        reset_log()
        self.store_lock.release()
        log.info("input station stopped")

    # ------------------------------------------------------------------ jobs out
    def submit(
        self,
        demo: Demonstration,
        object_kind: str,
        object_pose: ArrayLike | None = None,
        task: TaskSettings | None = None,
        *,
        source: str = "api",
    ) -> InputJob:
        """Encode ``demo`` against the local model (or the given object pose), store it, send it."""
        pose = self.model.pose(object_kind) if object_pose is None else np.asarray(object_pose, dtype=float)
        request = encode_job(
            demo, object_kind, pose, task=task or self.config.task, n_basis=self.config.n_basis
        )
        return self.submit_request(request, raw_bytes=int(demo.times.size * 8 * 8), source=source)

    def submit_upload(
        self,
        content_type: str,
        body: Path,
        object_kind: str | None,
        learner: str | None,
        task: TaskSettings,
        task_kind: str | None = None,
    ) -> InputJob:
        """An uploaded body in a file (JSON, CSV, NPZ or a multipart form), parsed and encoded in the upload
        process against the local model's poses (cut into steps for a ``task_kind``), then stored and sent
        (``input_station.uploads.Refused`` if it is unusable)."""
        poses = {name: [float(v) for v in self.model.pose(name)] for name in OBJECTS}
        prepared = self.uploads.prepare(
            content_type, body, object_kind, learner, task, poses, self.config.n_basis, task_kind
        )
        return self.submit_request(
            decode_prepared(prepared), raw_bytes=prepared.raw_bytes, source=prepared.source
        )

    def submit_request(self, request: JobRequest, *, raw_bytes: int = 0, source: str = "api") -> InputJob:
        data = codec.encode(request, max_size=self.config.max_message_size)
        meta = {
            "object_kind": request.object_kind,
            "object_pose": [float(v) for v in request.object_pose],
            "task_kind": request.task_kind,
            "steps": [{"kind": s.kind, "reference": s.reference} for s in request.steps()],
            "learner": request.task.learner,
            "request_bytes": len(data),
            "raw_bytes": raw_bytes,
            "source": source,
        }
        job = self.store.add(request.job_id, data, meta, request.created_at)
        self._send(request.job_id, data)
        with self._lock:
            self.outbox.add(request.job_id, request.job_id, self.clock())
            self.counters["sent"] += 1
        log.info("job %s sent (%d bytes, %s)", request.job_id, len(data), request.object_kind)
        return job

    def cancel(self, job_id: str, reason: str) -> InputJob | None:
        job = self.store.get(job_id)
        if job is None:
            return None
        self._publish(keys.job_cancel(job_id), JobCancel(job_id=job_id, reason=reason))
        return job

    def _send(self, job_id: str, data: bytes) -> None:
        if self.transport is None:
            return
        try:
            self.transport.session.put(
                keys.job_request(job_id), data, encoding=zenoh.Encoding(codec.encoding_for(JobRequest))
            )
            self.store.mark_sent(job_id)
        except Exception:
            log.exception("could not send job %s", job_id)

    # ------------------------------------------------------------------ downlink in
    def _refused(self, refusal: Refusal, item: Received) -> None:
        """A downlink sample that does not decode as its key's message, or names another job or site than
        its key does: counted and logged, never applied."""
        self._count("bad_downlink")
        log.warning("bad downlink sample on %s: %s: %s", item.key[:200], refusal.reason, refusal.message)

    def _on_ack(self, ack: JobAck) -> None:
        self.store.mark_acked(ack.job_id)
        with self._lock:
            self.outbox.acknowledge(ack.job_id)
            self.counters["acks"] += 1

    def _on_world(self, world: WorldState) -> None:
        if self.model.apply(world):
            self._count("world_states")

    def _on_status(self, status: JobStatus) -> None:
        if self.store.get(status.job_id) is None:
            log.debug("ignored a JobStatus for job %s, which this station did not send", status.job_id)
            return
        # A status implies custody: the ack may have been lost.
        if self.store.mark_acked(status.job_id):
            with self._lock:
                self.outbox.acknowledge(status.job_id)
        advanced = self.store.offer_status(status.job_id, status.seq, status.model_dump(mode="json"))
        with self._lock:
            self.counters["statuses" if advanced else "stale_statuses"] += 1

    def _on_result(self, result: JobResult) -> None:
        held = self.store.get(result.job_id)
        if held is None:
            log.info("ignored a JobResult for job %s, which this station did not send", result.job_id)
            return
        if self.store.mark_acked(result.job_id):
            with self._lock:
                self.outbox.acknowledge(result.job_id)
        first = self.store.set_result(result.job_id, result.model_dump(mode="json", exclude={"dmp"}))
        self.store.offer_status(
            result.job_id,
            result.seq,
            {
                "state": result.state,
                "seq": result.seq,
                "sent_at": result.sent_at,
                "update_count": result.update_count,
                "best_cost": result.best_cost,
                "fingers": result.fingers,
                "error": result.error,
                "reason": result.reason,
                **_carried(held.status, result.state),
            },
        )
        with self._lock:
            self.counters["results" if first else "duplicate_results"] += 1
        if first:
            log.info("job %s: %s (at the input station)", result.job_id, result.state)
        self._publish(keys.result_ack(result.job_id), ResultAck(job_id=result.job_id))

    # ------------------------------------------------------------------ timers
    def _resend_jobs(self) -> None:
        """Re-send each job whose backoff has passed, until the avatar's JobAck (or a status) arrives."""
        with self._lock:
            due = self.outbox.due(self.clock())
        for job_id, _ in due:
            data = self.store.request(job_id)
            if data is None:
                continue
            self._send(job_id, data)
            self._count("resent")
            log.info("job %s re-sent (attempt %d)", job_id, self.outbox.attempts(job_id))

    def _status_seqs(self) -> dict[str, int]:
        return {
            j.job_id: j.status_seq for j in self.store.jobs()[-200:] if j.result is None and j.status_seq > 0
        }

    # ------------------------------------------------------------------ views (API)
    def job_view(self, job: InputJob) -> dict[str, Any]:
        return {
            "job_id": job.job_id,
            "state": job.state,
            "created_at": job.created_at,
            "sent_at": job.sent_at,
            "sends": job.sends,
            "acknowledged_at": job.acked_at,
            "status_seq": job.status_seq,
            "status": job.status,
            "status_received_at": job.status_at,
            "result": job.result,
            "result_received_at": job.result_at,
            "meta": job.meta,
            "views": self.store.views(job.job_id),
        }

    def health(self) -> dict[str, Any]:
        now = self.clock()
        with self._lock:
            peer = self.peer.as_dict(now)
            counters = dict(self.counters)
            pending = len(self.outbox)
        return {
            "status": self.status,
            "site": self.config.site,
            "uptime_s": now - self.started_at,
            "peer": peer,
            "awaiting_ack": pending,
            "counters": counters,
            "local_model": self.model.snapshot(),
            "expected_delay_s": self.config.expected_delay,
            "device": None if self.device is None else self.device.snapshot(),
            "threads": self.threads(),
        }
