"""The avatar-station daemon: intake, the job queue, the downlink, heartbeats and the HTTP API.

Threads (all opened in :meth:`AvatarDaemon.start`, closed in :meth:`AvatarDaemon.close`):

- Zenoh's callbacks only queue samples (:class:`common.transport.Transport`);
- **intake** drains that queue: job requests are validated (:mod:`avatar_station.intake`), stored,
  acknowledged and queued; cancels, result acknowledgements and heartbeats are applied;
- **pipeline** runs jobs one at a time in arrival order (:class:`avatar_station.pipeline.Pipeline`),
  resuming any job a previous run left unfinished;
- **timers** send heartbeats and the perceived world state, and re-send final results until the input
  station acknowledges them (custody, DESIGN §8);
- **http** serves :mod:`avatar_station.api`.

Every change to a job is written to the job store first and published on the downlink second, so what the
operator has seen is always something the store holds.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any, TypeVar

from avatar_station.api import create_app
from avatar_station.config import AvatarConfig
from avatar_station.intake import Accepted, Rejected, parse_job_request
from avatar_station.metrics import render_metrics
from avatar_station.pipeline import Pipeline
from avatar_station.render import JobRenderer
from avatar_station.robot import RobotInterface, SimulatedRobot
from avatar_station.store import TERMINAL_STATES, JobRecord, JobStore
from common import codec, keys
from common.custody import Liveness, Outbox, heartbeat_interval
from common.messages import (
    Heartbeat,
    JobAck,
    JobCancel,
    JobResult,
    JobStatus,
    ResultAck,
    WorldState,
)
from common.service import HttpServer
from common.transport import Received, Transport

log = logging.getLogger(__name__)
M = TypeVar("M", JobCancel, ResultAck, Heartbeat)


class AvatarDaemon:
    """The avatar station: construct with a config, :meth:`start`, later :meth:`close`."""

    def __init__(
        self,
        config: AvatarConfig,
        *,
        robot: RobotInterface | None = None,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.config = config
        self.clock = clock
        self.started_at = clock()
        self.store = JobStore(config.store)
        self.robot: RobotInterface = robot or SimulatedRobot(config.world)
        self.renderer = JobRenderer(self.store, config.world.scene)
        self.stop_event = threading.Event()
        self.counters: dict[str, int] = {
            "received": 0,
            "accepted": 0,
            "duplicates": 0,
            "rejected": 0,
            "published": 0,
            "results_resent": 0,
            "heartbeats_received": 0,
        }
        self.rejections_by_reason: dict[str, int] = {}
        self.peer = Liveness(expected_delay=config.expected_delay)
        self.results: Outbox[str] = Outbox(expected_delay=config.expected_delay)
        self._lock = threading.Lock()
        self._wake = threading.Condition()
        self._heartbeat_seq = 0
        self._world_seq = 0
        self._threads: list[threading.Thread] = []
        self.transport: Transport | None = None
        self.http: HttpServer | None = None
        self.pipeline: Pipeline | None = None

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> AvatarDaemon:
        cfg = self.config
        # Worker processes first: they are spawned, but nothing should start while sessions open.
        self.pipeline = Pipeline(
            store=self.store,
            robot=self.robot,
            farm=cfg.farm,
            world=cfg.world,
            settings=cfg.pipeline,
            notify=self.publish_job,
            clock=self.clock,
        ).start()
        self.transport = Transport(cfg.zenoh, max_size=cfg.max_message_size)
        for pattern in (keys.JOB_REQUESTS, keys.JOB_CANCELS, keys.RESULT_ACKS, keys.HEARTBEATS_UP):
            self.transport.subscribe(pattern)
        for rec in self.store.unacknowledged_results():
            self.results.add(rec.job_id, rec.job_id, self.clock())
        self._spawn("intake", self._intake_loop)
        self._spawn("pipeline", self._pipeline_loop)
        self._spawn("timers", self._timer_loop)
        self.http = HttpServer(create_app(self, cfg.http.token), cfg.http.host, cfg.http.port).start()
        log.info(
            "avatar station up: Zenoh %s, HTTP %s:%d, store %s, %d farm workers",
            cfg.zenoh.listen or cfg.zenoh.connect,
            cfg.http.host,
            self.http.port,
            cfg.store,
            cfg.farm.workers,
        )
        return self

    def _spawn(self, name: str, target: Callable[[], None]) -> None:
        t = threading.Thread(target=self._guarded(name, target), name=name, daemon=True)
        self._threads.append(t)
        t.start()

    def _guarded(self, name: str, target: Callable[[], None]) -> Callable[[], None]:
        def run() -> None:
            while not self.stop_event.is_set():
                try:
                    target()
                    return
                except Exception:
                    log.exception("%s thread failed; restarting it", name)
                    time.sleep(0.5)

        return run

    def close(self) -> None:
        self.stop_event.set()
        with self._wake:
            self._wake.notify_all()
        if self.pipeline is not None:
            self.pipeline.cancel_running("the avatar station is shutting down", requeue=True)
        if self.http is not None:
            self.http.stop()
        if self.transport is not None:
            self.transport.close()
        for t in self._threads:
            t.join(timeout=10.0)
        if self.pipeline is not None:
            self.pipeline.close()
        self.robot.close()
        self.store.close()
        log.info("avatar station stopped")

    def __enter__(self) -> AvatarDaemon:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ intake
    def _intake_loop(self) -> None:
        assert self.transport is not None
        inbox = self.transport.inbox
        while not self.stop_event.is_set():
            item = inbox.get()
            if item is None:
                return
            try:
                self._handle(item)
            except Exception:
                log.exception("could not handle a sample on %s", item.key)

    def _handle(self, item: Received) -> None:
        with self._lock:
            self.counters["received"] += 1
        if keys.key_matches(keys.JOB_REQUESTS, item.key):
            self._on_job_request(item)
        elif keys.key_matches(keys.JOB_CANCELS, item.key):
            self._on_cancel(item)
        elif keys.key_matches(keys.RESULT_ACKS, item.key):
            self._on_result_ack(item)
        elif keys.key_matches(keys.HEARTBEATS_UP, item.key):
            self._on_heartbeat(item)

    def _on_job_request(self, item: Received) -> None:
        parsed = parse_job_request(item.key, item.payload, max_size=self.config.max_message_size)
        if isinstance(parsed, Rejected):
            self._reject(parsed, item)
            return
        assert isinstance(parsed, Accepted)
        req = parsed.request
        summary = {
            "object_kind": req.object_kind,
            "object_pose_demo": [float(v) for v in req.object_pose],
            "task": req.task.model_dump(mode="json"),
            "grasp": req.grasp.model_dump(mode="json"),
            "n_basis": req.dmp.n_basis,
            "created_at": req.created_at,
            "request_bytes": item.size,
            "timings": {"received_at": self.clock()},
        }
        rec, created = self.store.add_job(parsed.job_id, item.payload, summary)
        with self._lock:
            self.counters["accepted" if created else "duplicates"] += 1
        self._publish(keys.job_ack(rec.job_id), JobAck(job_id=rec.job_id, duplicate=not created))
        if created:
            log.info("job %s received (%s, %s)", rec.job_id, req.object_kind, req.task.learner)
            self.publish_job(rec)
            with self._wake:
                self._wake.notify_all()
        else:
            self.publish_job(rec)  # the retransmitting side gets the latest snapshot

    def _reject(self, rej: Rejected, item: Received) -> None:
        with self._lock:
            self.counters["rejected"] += 1
            self.rejections_by_reason[rej.reason] = self.rejections_by_reason.get(rej.reason, 0) + 1
        log.warning("rejected a job request on %s: %s: %s", item.key, rej.reason, rej.message)
        self.store.record_rejection(rej.job_id, rej.reason, rej.message, item.size)
        if rej.job_id is None:
            return
        existing = self.store.get(rej.job_id)
        if existing is not None:
            return  # a good job with this id exists: a bad copy changes nothing
        error = f"{rej.reason}: {rej.message}"
        rec, _ = self.store.add_job(
            rej.job_id,
            None,
            {
                "error": error,
                "reason": rej.reason,
                "request_bytes": item.size,
                "timings": {"received_at": self.clock()},
            },
            state="rejected",
        )
        self._publish(keys.job_ack(rec.job_id), JobAck(job_id=rec.job_id))
        self.publish_job(rec)

    def _on_cancel(self, item: Received) -> None:
        msg = self._decode_uplink(item, JobCancel)
        if msg is not None:
            self.cancel(msg.job_id, msg.reason or "cancelled by the operator")

    def _on_result_ack(self, item: Received) -> None:
        msg = self._decode_uplink(item, ResultAck)
        if msg is None:
            return
        self.store.acknowledge_result(msg.job_id)
        with self._lock:
            self.results.acknowledge(msg.job_id)

    def _on_heartbeat(self, item: Received) -> None:
        msg = self._decode_uplink(item, Heartbeat)
        if msg is None:
            return
        with self._lock:
            self.counters["heartbeats_received"] += 1
            self.peer.heard(self.clock(), msg.seq, msg.sent_at)

    def _decode_uplink(self, item: Received, cls: type[M]) -> M | None:
        """A cancel, result acknowledgement or heartbeat that decodes and names the job (or site) its key
        names; anything else is recorded as a rejection (``bad_key``, the codec's reason, or
        ``id_mismatch``) and gives ``None``."""
        name = cls.__name__
        try:
            link = keys.parse(item.key)
        except keys.BadKey as exc:
            return self._refuse(None, "bad_key", f"{name}: {exc}", item.size)
        try:
            msg = codec.decode(item.payload, expect=cls, max_size=self.config.max_message_size)
        except codec.WireError as exc:
            return self._refuse(link.job_id, str(exc.reason), f"{name}: {exc.message}", item.size)
        named = msg.sender if isinstance(msg, Heartbeat) else getattr(msg, "job_id", None)
        if named != (link.site if isinstance(msg, Heartbeat) else link.job_id):
            detail = f"{name}: the message names {named!r}, its key {item.key!r}"
            return self._refuse(link.job_id, "id_mismatch", detail, item.size)
        return msg

    def _refuse(self, job_id: str | None, reason: str, detail: str, size: int) -> None:
        """Record a refused uplink message and count it by reason (``/health``, ``/metrics``)."""
        with self._lock:
            self.counters["rejected"] += 1
            self.rejections_by_reason[reason] = self.rejections_by_reason.get(reason, 0) + 1
        log.warning("refused an uplink message: %s: %s", reason, detail)
        self.store.record_rejection(job_id, reason, detail, size)

    # ------------------------------------------------------------------ downlink
    def _publish(self, key: str, message: Any) -> None:
        if self.transport is None:
            return
        try:
            self.transport.publish(key, message)
            with self._lock:
                self.counters["published"] += 1
        except Exception:
            log.exception("could not publish on %s", key)

    def publish_job(self, rec: JobRecord) -> None:
        """Publish a job's snapshot (called after every store write); a final job also gets its result,
        re-sent until acknowledged."""
        s = rec.summary
        self._publish(
            keys.job_status(rec.job_id),
            JobStatus(
                job_id=rec.job_id,
                seq=rec.seq,
                state=rec.state,
                update_count=int(s.get("updates", 0)),
                best_cost=s.get("best_cost"),
                fingers=s.get("fingers"),
                error=_clip(s.get("error")),
            ),
        )
        if rec.state in TERMINAL_STATES:
            self._publish(keys.job_result(rec.job_id), self._result(rec))
            with self._lock:
                if rec.job_id not in self.results and not rec.result_acked:
                    self.results.add(rec.job_id, rec.job_id, self.clock())

    def _result(self, rec: JobRecord) -> JobResult:
        s = rec.summary
        return JobResult(
            job_id=rec.job_id,
            seq=rec.seq,
            state=rec.state,  # type: ignore[arg-type]
            success=bool(s.get("success", False)),
            lifted=bool(s.get("lifted", False)),
            fingers=s.get("fingers"),
            update_count=int(s.get("updates", 0)),
            best_cost=s.get("best_cost"),
            error=_clip(s.get("error")),
        )

    # ------------------------------------------------------------------ control (API)
    def cancel(self, job_id: str, reason: str) -> JobRecord | None:
        rec = self.store.get(job_id)
        if rec is None or rec.state in TERMINAL_STATES:
            return rec
        assert self.pipeline is not None
        if self.pipeline.running == job_id:
            self.pipeline.cancel_running(reason)
            return self.store.get(job_id)
        rec = self.store.update(job_id, state="cancelled", error=reason)
        self.publish_job(rec)
        return rec

    def render(self, job_id: str) -> bytes:
        """A PNG strip of ``job_id``'s last planned grasp (:class:`~avatar_station.render.JobRenderer`)."""
        return self.renderer.render(job_id)

    def health(self) -> dict[str, Any]:
        now = self.clock()
        unfinished = [r.job_id for r in self.store.unfinished()]
        running = self.pipeline.running if self.pipeline else None
        with self._lock:
            peer = self.peer.as_dict(now)
        return {
            "status": "ok" if not self.stop_event.is_set() else "stopping",
            "site": self.config.site,
            "uptime_s": now - self.started_at,
            "queue": [j for j in unfinished if j != running],
            "running": running,
            "peer": peer,
            "farm": self.pipeline.farm_health() if self.pipeline else {},
            "link": {
                "expected_delay_s": self.config.expected_delay,
                "counters": dict(self.counters),
                "rejections_by_reason": dict(self.rejections_by_reason),
            },
        }

    def metrics(self) -> str:
        with self._lock:
            counters = dict(self.counters)
            reasons = dict(self.rejections_by_reason)
            peer = self.peer.as_dict(self.clock())
        return render_metrics(
            self.store, counters, reasons, peer, self.pipeline.stats() if self.pipeline else {}
        )

    # ------------------------------------------------------------------ the job queue
    def _pipeline_loop(self) -> None:
        assert self.pipeline is not None
        while not self.stop_event.is_set():
            pending = self.store.unfinished()
            if not pending:
                with self._wake:
                    self._wake.wait(timeout=1.0)
                continue
            self.pipeline.run(pending[0].job_id)

    # ------------------------------------------------------------------ timers
    def _timer_loop(self) -> None:
        beat = heartbeat_interval(self.config.expected_delay)
        next_beat = next_world = self.clock()
        while not self.stop_event.wait(0.1):
            now = self.clock()
            if now >= next_beat:
                self._send_heartbeat()
                next_beat = now + beat
            if now >= next_world:
                self.publish_world()
                next_world = now + self.config.pipeline.world_interval
            with self._lock:
                due = self.results.due(now)
            for job_id, _ in due:
                rec = self.store.get(job_id)
                if rec is None or rec.result_acked:
                    with self._lock:
                        self.results.acknowledge(job_id)
                    continue
                with self._lock:
                    self.counters["results_resent"] += 1
                self._publish(keys.job_result(job_id), self._result(rec))

    def _send_heartbeat(self) -> None:
        self._heartbeat_seq += 1
        active = {r.job_id: r.seq for r in self.store.unfinished()[:200]}
        with self._lock:
            last = self.peer.last_seq
        self._publish(
            keys.heartbeat_down(self.config.site),
            Heartbeat(
                sender=self.config.site,
                seq=self._heartbeat_seq,
                expected_delay=self.config.expected_delay,
                last_seen=last,
                status_seqs=active,
            ),
        )

    def publish_world(self) -> None:
        """Publish the perceived poses of every object."""
        try:
            objects = {name: pose for name, pose in self.robot.world_state().items()}
        except Exception:
            log.exception("could not read the world state")
            return
        with self._lock:
            self._world_seq += 1
            seq = self._world_seq
        self._publish(keys.world(), WorldState(seq=seq, objects=objects))


def _clip(text: object) -> str | None:
    if text is None:
        return None
    s = str(text)
    return s if len(s) <= 1900 else s[:1897] + "..."
