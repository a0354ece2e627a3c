"""The input-station daemon: encode demonstrations, send them with custody, keep the delayed view.

- A demonstration (scripted, uploaded, or recorded) becomes a JobRequest (:mod:`input_station.demos`),
  is **stored before it is first sent**, and is re-sent with backoff until the avatar's JobAck arrives
  (DESIGN §8).
- Downlink statuses are whole snapshots: the freshest per job (highest ``seq``) is kept, with the local time
  it arrived; a final JobResult is stored once and acknowledged every time it arrives (the avatar re-sends
  it until it hears the acknowledgement).
- WorldState reports move the objects of the local model (:class:`input_station.local_model.LocalModel`),
  so the next demonstration is made against the latest known world.
- Heartbeats go out and come in; the API says whether the remote site is reachable.

Threads: Zenoh callbacks only queue; an intake thread applies samples; a timer thread re-sends and beats;
uvicorn serves :mod:`input_station.api` in its own thread.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import zenoh
from numpy.typing import ArrayLike

from common import codec, keys
from common.custody import Liveness, Outbox, heartbeat_interval
from common.messages import (
    Heartbeat,
    JobAck,
    JobCancel,
    JobRequest,
    JobResult,
    JobStatus,
    ResultAck,
    TaskSettings,
    WorldState,
)
from common.operator import Demonstration
from common.service import HttpServer
from common.transport import Received, Transport
from input_station.api import create_app
from input_station.config import InputConfig
from input_station.demos import encode_job
from input_station.haptics import DeviceStream
from input_station.local_model import LocalModel
from input_station.store import InputJob, InputStore

log = logging.getLogger(__name__)


class InputDaemon:
    """The input station: construct with a config, :meth:`start`, later :meth:`close`."""

    def __init__(self, config: InputConfig, *, clock: Callable[[], float] = time.time) -> None:
        self.config = config
        self.clock = clock
        self.started_at = clock()
        self.store = InputStore(config.store, clock=clock)
        self.model = LocalModel(clock=clock)
        self.peer = Liveness(expected_delay=config.expected_delay)
        self.outbox: Outbox[str] = Outbox(expected_delay=config.expected_delay)
        self.stop_event = threading.Event()
        self.counters: dict[str, int] = {
            "sent": 0,
            "resent": 0,
            "acks": 0,
            "statuses": 0,
            "stale_statuses": 0,
            "results": 0,
            "duplicate_results": 0,
            "world_states": 0,
            "heartbeats_received": 0,
            "bad_downlink": 0,
        }
        self._lock = threading.Lock()
        self._heartbeat_seq = 0
        self._threads: list[threading.Thread] = []
        self.transport: Transport | None = None
        self.http: HttpServer | None = None
        self.device: DeviceStream | None = None  # the haptic device stream (input_station.haptics)

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> InputDaemon:
        cfg = self.config
        self.transport = Transport(cfg.zenoh, max_size=cfg.max_message_size)
        for pattern in (keys.JOB_ACKS, keys.JOBS_DOWN, keys.WORLD, keys.HEARTBEATS_DOWN):
            self.transport.subscribe(pattern)
        now = self.clock()
        for job_id in self.store.unacknowledged():
            with self._lock:
                self.outbox.add(job_id, job_id, now - 1e9)  # due at once: custody still open
        self._spawn("intake", self._intake_loop)
        self._spawn("timers", self._timer_loop)
        if cfg.device.enabled:
            self.device = DeviceStream(self, cfg.device).start(self.transport.session)
        self.http = HttpServer(
            create_app(self, cfg.http.token, cfg.task), cfg.http.host, cfg.http.port
        ).start()
        log.info(
            "input station up: Zenoh %s, HTTP %s:%d",
            cfg.zenoh.listen or cfg.zenoh.connect,
            cfg.http.host,
            self.http.port,
        )
        return self

    def _spawn(self, name: str, target: Callable[[], None]) -> None:
        def run() -> None:
            while not self.stop_event.is_set():
                try:
                    target()
                    return
                except Exception:
                    log.exception("%s thread failed; restarting it", name)
                    time.sleep(0.5)

        t = threading.Thread(target=run, name=name, daemon=True)
        self._threads.append(t)
        t.start()

    def close(self) -> None:
        self.stop_event.set()
        if self.http is not None:
            self.http.stop()
        if self.device is not None:
            self.device.close()
        if self.transport is not None:
            self.transport.close()
        for t in self._threads:
            t.join(timeout=10.0)
        self.store.close()
        log.info("input station stopped")

    def __enter__(self) -> InputDaemon:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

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

    def submit_request(self, request: JobRequest, *, raw_bytes: int = 0, source: str = "api") -> InputJob:
        data = codec.encode(request, max_size=self.config.max_message_size)
        meta = {
            "object_kind": request.object_kind,
            "object_pose": [float(v) for v in request.object_pose],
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

    def _publish(self, key: str, message: Any) -> None:
        if self.transport is None:
            return
        try:
            self.transport.publish(key, message)
        except Exception:
            log.exception("could not publish on %s", key)

    # ------------------------------------------------------------------ downlink in
    def _intake_loop(self) -> None:
        assert self.transport is not None
        while not self.stop_event.is_set():
            item = self.transport.inbox.get()
            if item is None:
                return
            try:
                self._handle(item)
            except Exception:
                log.exception("could not handle a sample on %s", item.key)

    def _decode(self, item: Received, cls: type[Any]) -> Any:
        """The message on ``item``, or ``None`` (counted and logged) if it does not decode or names another
        job or site than its key does: a payload never redirects itself to someone else's job."""
        try:
            message = codec.decode(item.payload, expect=cls, max_size=self.config.max_message_size)
            link = keys.parse(item.key)
        except (codec.WireError, ValueError) as exc:
            return self._bad(item, cls, str(exc))
        if link.job_id is not None and getattr(message, "job_id", link.job_id) != link.job_id:
            return self._bad(item, cls, f"its job id {message.job_id} is not its key's")
        if link.site is not None and getattr(message, "sender", link.site) != link.site:
            return self._bad(item, cls, f"its sender {message.sender!r} is not its key's")
        return message

    def _bad(self, item: Received, cls: type[Any], why: str) -> None:
        with self._lock:
            self.counters["bad_downlink"] += 1
        log.warning("bad %s on %s: %s", cls.__name__, item.key, why)
        return None

    def _handle(self, item: Received) -> None:
        if keys.key_matches(keys.JOB_ACKS, item.key):
            ack = self._decode(item, JobAck)
            if ack is not None:
                self.store.mark_acked(ack.job_id)
                with self._lock:
                    self.outbox.acknowledge(ack.job_id)
                    self.counters["acks"] += 1
        elif keys.key_matches(keys.JOB_STATUSES, item.key):
            status = self._decode(item, JobStatus)
            if status is not None:
                self._on_status(status)
        elif keys.key_matches(keys.JOB_RESULTS, item.key):
            result = self._decode(item, JobResult)
            if result is not None:
                self._on_result(result)
        elif keys.key_matches(keys.WORLD, item.key):
            world = self._decode(item, WorldState)
            if world is not None and self.model.apply(world):
                with self._lock:
                    self.counters["world_states"] += 1
        elif keys.key_matches(keys.HEARTBEATS_DOWN, item.key):
            beat = self._decode(item, Heartbeat)
            if beat is not None:
                with self._lock:
                    self.peer.heard(self.clock(), beat.seq, beat.sent_at)
                    self.counters["heartbeats_received"] += 1

    def _on_status(self, status: JobStatus) -> None:
        if self.store.get(status.job_id) is None:
            return
        # A status implies custody: the ack may have been lost.
        if self.store.mark_acked(status.job_id):
            with self._lock:
                self.outbox.acknowledge(status.job_id)
        advanced = self.store.offer_status(status.job_id, status.seq, status.model_dump(mode="json"))
        with self._lock:
            self.counters["statuses" if advanced else "stale_statuses"] += 1

    def _on_result(self, result: JobResult) -> None:
        if self.store.get(result.job_id) is None:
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
            },
        )
        with self._lock:
            self.counters["results" if first else "duplicate_results"] += 1
        if first:
            log.info("job %s: %s (at the input station)", result.job_id, result.state)
        self._publish(keys.result_ack(result.job_id), ResultAck(job_id=result.job_id))

    # ------------------------------------------------------------------ timers
    def _timer_loop(self) -> None:
        beat = heartbeat_interval(self.config.expected_delay)
        next_beat = self.clock()
        while not self.stop_event.wait(0.05):
            now = self.clock()
            if now >= next_beat:
                self._heartbeat()
                next_beat = now + beat
            with self._lock:
                due = self.outbox.due(now)
            for job_id, _ in due:
                data = self.store.request(job_id)
                if data is None:
                    continue
                self._send(job_id, data)
                with self._lock:
                    self.counters["resent"] += 1
                log.info("job %s re-sent (attempt %d)", job_id, self.outbox.attempts(job_id))

    def _heartbeat(self) -> None:
        self._heartbeat_seq += 1
        with self._lock:
            last = self.peer.last_seq
        active = {
            j.job_id: j.status_seq for j in self.store.jobs()[-200:] if j.result is None and j.status_seq > 0
        }
        self._publish(
            keys.heartbeat_up(self.config.site),
            Heartbeat(
                sender=self.config.site,
                seq=self._heartbeat_seq,
                expected_delay=self.config.expected_delay,
                last_seen=last,
                status_seqs=active,
            ),
        )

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
            "status": "ok" if not self.stop_event.is_set() else "stopping",
            "site": self.config.site,
            "uptime_s": now - self.started_at,
            "peer": peer,
            "awaiting_ack": pending,
            "counters": counters,
            "local_model": self.model.snapshot(),
            "expected_delay_s": self.config.expected_delay,
            "device": None if self.device is None else self.device.snapshot(),
        }
