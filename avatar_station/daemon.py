"""The avatar-station daemon: intake, the job queue, the downlink, heartbeats and the HTTP API.

The link, the threads, heartbeats and HTTP are the shared station machinery (:class:`common.station.Station`);
this module says what the avatar does with each kind of sample and which duties recur. Threads (all
opened in :meth:`AvatarDaemon.start`, closed in :meth:`AvatarDaemon.close`, supervised):

- Zenoh's callbacks only queue samples (:class:`common.transport.Transport`);
- **intake** drains that queue and dispatches on the key's kind: job requests are validated
  (:mod:`avatar_station.intake`), stored, acknowledged and queued; cancels, result acknowledgements and
  heartbeats are decoded and checked once (:func:`common.station.decode_sample`), then applied;
- **pipeline** runs jobs one at a time in arrival order (:class:`avatar_station.pipeline.Pipeline`),
  resuming any job a previous run left unfinished;
- **timers** send heartbeats and the perceived world state, and re-send final results until the input
  station acknowledges them (custody, docs/architecture.md#delivery-over-a-lossy-link);
- **http** serves :mod:`avatar_station.api`.

The robot is its own process (:mod:`avatar_station.robot_driver`), reached over the site's local Zenoh keys
through :class:`~avatar_station.robot_client.RobotClient`: by default the daemon starts it as a child and
starts it again whenever it exits (the timers look every second); with ``robot.attach`` it attaches to a
driver already running. While the robot does not answer, ``/health`` (``robot``) and ``/metrics`` say so and
the running job waits where it is (``robot_wait`` on the job, a ``robot_unreachable`` event, and the
downlink status's error), then goes on when the robot is back: no job is lost.

Every change to a job is written to the job store first and published on the downlink second, so what the
operator has seen is always something the store holds.

The store's folder is the daemon's state folder: an exclusive lock on the store is taken before it is
opened (a second avatar on the same store refuses to start, :mod:`common.store_lock`), MuJoCo's warnings
log goes there (:mod:`common.mujoco_log`), and so does this run's HTTP token when none is configured
(:func:`common.service.http_token`).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from avatar_station.api import create_app
from avatar_station.config import AvatarConfig, RobotDriverConfig
from avatar_station.intake import Accepted, parse_job_request
from avatar_station.metrics import render_metrics
from avatar_station.pipeline import Pipeline
from avatar_station.render import JobRenderer
from avatar_station.robot import RobotInterface
from avatar_station.robot_client import (
    RobotChild,
    RobotClient,
    RobotError,
    RobotUnavailable,
    driver_zenoh,
    robot_zenoh,
    write_driver_config,
)
from avatar_station.store import JobRecord, JobStore
from avatar_station.task_deploy import task_fields
from common import keys
from common.custody import Outbox
from common.dmp import Dmp
from common.messages import DmpSpec, JobAck, JobCancel, JobResult, JobState, JobStatus, ResultAck, WorldState
from common.mujoco_log import LOG_NAME, reset_log, route_log
from common.records import FarmView, Health, JobSummary, LinkView, PeerView, RobotView, RobotWait, Timings
from common.service import http_token
from common.station import Refusal, Station
from common.store_lock import StoreLock
from common.transport import Received

log = logging.getLogger(__name__)


def attempt_story(s: JobSummary) -> str | None:
    """The last failed attempt's lesson in one line (``JobStatus.story``), ``None`` before there is one."""
    done = [a for a in s.attempts if a.belief_update is not None]
    if not done:
        return None
    a = done[-1]
    u = a.belief_update
    assert u is not None
    d = a.deployment
    head = f"attempt {a.attempt + 1} failed" + ("" if d is None else f" ({d.fingers} fingers touched)")
    if u.evidence is not None:
        touched = [f"{f} {t:.2f} s" for f, t in u.evidence.onsets.items() if t is not None]
        lesson = f"contacts {', '.join(touched) or 'none'} explained on the farm, then a new look"
    else:
        lesson = "a new look only"
    spread = ""
    if u.before is not None and u.after is not None:
        spread = (
            f"; belief spread {100 * u.before.position_spread:.1f} -> {100 * u.after.position_spread:.1f} cm"
            f", ESS {u.after.ess:.0f}"
        )
    return f"{head}; re-planned ({u.mode}) from {lesson}{spread}"


class AvatarDaemon(Station):
    """The avatar station: construct with a config, :meth:`start`, later :meth:`close`."""

    def __init__(
        self,
        config: AvatarConfig,
        *,
        robot: RobotInterface | None = None,
        clock: Callable[[], float] = time.time,
    ) -> None:
        super().__init__(
            name="avatar station",
            site=config.site,
            uplink=False,
            expected_delay=config.expected_delay,
            max_size=config.max_message_size,
            counters=("received", "accepted", "duplicates", "rejected", "published", "results_resent"),
            tick=0.1,
            clock=clock,
        )
        self.config = config
        self.state_dir = Path(config.store).absolute().parent
        self.store_lock = StoreLock(config.store, "avatar station").acquire()  # before the store opens
        self.store = JobStore(config.store)
        self.token_file: Path | None = None  # this run's generated HTTP token, if none is configured
        self.robot_child: RobotChild | None = None
        self.robot_client: RobotClient | None = None
        self.robot_mode = "local" if robot is not None else "attach" if config.robot.attach else "child"
        if robot is None:
            self.robot_client = robot = RobotClient(
                config.robot,
                robot_zenoh(config.robot, self.state_dir, config.site),
                scene=config.world.scene,
                interrupt=self._robot_interrupt,
                on_wait=self._robot_wait,
                on_back=self._robot_back,
                clock=clock,
            )
        self.robot: RobotInterface = robot
        self.renderer = JobRenderer(self.store, config.world.scene)
        self.rejections_by_reason: dict[str, int] = {}
        self.results: Outbox[str] = Outbox(expected_delay=config.expected_delay)
        self._wake = threading.Condition()
        self._world_seq = 0
        self.pipeline: Pipeline | None = None
        self.route_raw(keys.Kind.JOB_REQUEST, self._on_job_request)
        self.route(keys.Kind.JOB_CANCEL, JobCancel, self._on_cancel)
        self.route(keys.Kind.RESULT_ACK, ResultAck, self._on_result_ack)
        self.every(config.pipeline.world_interval, self.publish_world)
        self.every(0.0, self._resend_results)
        self.every(1.0, self._watch_robot)

    # ------------------------------------------------------------------ lifecycle
    def new_pipeline(self) -> Pipeline:
        """The job pipeline on this daemon's store, robot and settings, not yet started."""
        cfg = self.config
        return Pipeline(
            store=self.store,
            robot=self.robot,
            farm=cfg.farm,
            world=cfg.world,
            settings=cfg.pipeline,
            notify=self.publish_job,
            clock=self.clock,
        )

    def start(self) -> AvatarDaemon:
        cfg = self.config
        route_log(self.state_dir / LOG_NAME)  # before the farm: its workers inherit where the log goes
        # Worker processes first: they are spawned, but nothing should start while sessions open.
        self.pipeline = self.new_pipeline().start()
        self._open_robot()
        for rec in self.store.unacknowledged_results():
            self.results.add(rec.job_id, rec.job_id, self.clock())
        self.open_link(cfg.zenoh)
        self.spawn("pipeline", self._pipeline_loop)
        token_file = self.state_dir / f"{cfg.site}-http.token"
        token, generated = http_token(cfg.http, token_file)
        self.token_file = token_file if generated else None
        http = self.serve_http(create_app(self, token), cfg.http)
        log.info(
            "avatar station up: Zenoh %s, HTTP %s:%d, store %s, %d farm workers",
            cfg.zenoh.listen or cfg.zenoh.connect,
            cfg.http.host,
            http.port,
            cfg.store,
            cfg.farm.workers,
        )
        return self

    def close(self) -> None:
        self.stop_event.set()
        with self._wake:
            self._wake.notify_all()
        if self.pipeline is not None:
            self.pipeline.cancel_running("the avatar station is shutting down", requeue=True)
        self.close_link()
        if self.pipeline is not None:
            self.pipeline.close()
        self.robot.close()
        if self.robot_child is not None:
            self.robot_child.stop()
        self.store.close()
        if self.token_file is not None:
            self.token_file.unlink(missing_ok=True)
        reset_log()
        self.store_lock.release()
        log.info("avatar station stopped")

    # ------------------------------------------------------------------ the robot
    def _open_robot(self) -> None:
        """The robot link: the client's session, and (unless attached) the driver child connected to it."""
        client = self.robot_client
        if client is None:
            return
        for endpoint in client.zenoh_settings.listen:  # a socket a crashed run left behind (the lock is ours)
            if endpoint.startswith("unixsock-stream/"):
                Path(endpoint.split("/", 1)[1]).unlink(missing_ok=True)
        client.open()
        if self.config.robot.attach:
            return
        cfg = self.config
        driver = RobotDriverConfig(
            zenoh=driver_zenoh(client.zenoh_settings),
            world=cfg.world,
            log_level=cfg.log_level,
            pace=cfg.robot.pace,
        )
        path = write_driver_config(self.state_dir / f"{cfg.site}-robot.toml", driver)
        self.robot_child = RobotChild(path, self.state_dir / f"{cfg.site}-robot.log", cfg.robot).start()

    def _watch_robot(self) -> None:
        """Every second: start the child again if it exited; ask the driver whether it is there."""
        if self.robot_child is not None:
            self.robot_child.watch()
        if self.robot_client is not None:
            self.robot_client.ping()

    def _robot_interrupt(self) -> None:
        """While a command waits for the robot: the running job's cancel or the shutdown ends the wait."""
        if self.pipeline is not None:
            self.pipeline.check_stop()

    def _robot_wait(self, op: str, reason: str) -> None:
        job_id = self.pipeline.running if self.pipeline else None
        if job_id is not None:
            rec = self.store.update(
                job_id, kind="robot_unreachable", event=RobotWait(op=op, reason=reason), robot_wait=reason
            )
            self.publish_job(rec)

    def _robot_back(self, op: str, waited: float) -> None:
        job_id = self.pipeline.running if self.pipeline else None
        if job_id is not None:
            rec = self.store.update(
                job_id, kind="robot_back", event=RobotWait(op=op, waited_s=waited), robot_wait=None
            )
            self.publish_job(rec)

    def robot_view(self) -> RobotView:
        """The robot for ``/health``."""
        data: dict[str, object] = {"mode": self.robot_mode}
        if self.robot_client is not None:
            data.update(self.robot_client.status())
        if self.robot_child is not None:
            data.update(self.robot_child.status())
        return RobotView.model_validate(data)

    # ------------------------------------------------------------------ intake
    def _handle(self, item: Received) -> None:
        self._count("received")
        super()._handle(item)

    def _on_job_request(self, item: Received) -> None:
        parsed = parse_job_request(item.key, item.payload, max_size=self.max_size)
        if not isinstance(parsed, Accepted):
            self._reject(parsed, item)
            return
        req = parsed.request
        summary = JobSummary(
            object_kind=req.object_kind,
            object_pose_demo=[float(v) for v in req.object_pose],
            task=req.task,
            grasp=req.grasp,
            n_basis=req.dmp.n_basis,
            created_at=req.created_at,
            request_bytes=item.size,
            timings=Timings(received_at=self.clock()),
            **task_fields(req),
        )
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

    def _reject(self, rej: Refusal, item: Received) -> None:
        """A refused job request: recorded; with a usable id and no good job of that id, a ``rejected``
        job is stored, acknowledged and published, so that the operator learns why."""
        self._refused(rej, item)
        if rej.job_id is None:
            return
        existing = self.store.get(rej.job_id)
        if existing is not None:  # the id is known (sticky): a bad copy changes nothing, but is answered
            self._publish(keys.job_ack(existing.job_id), JobAck(job_id=existing.job_id, duplicate=True))
            self.publish_job(existing)  # as any re-send is: its ack may have been lost
            return
        error = f"{rej.reason}: {rej.message}"
        rec, _ = self.store.add_job(
            rej.job_id,
            None,
            JobSummary(
                error=error,
                reason=rej.reason,
                request_bytes=item.size,
                timings=Timings(received_at=self.clock()),
            ),
            state=JobState.REJECTED,
        )
        self._publish(keys.job_ack(rec.job_id), JobAck(job_id=rec.job_id))
        self.publish_job(rec)

    def _on_cancel(self, msg: JobCancel) -> None:
        if self.store.get(msg.job_id) is None:
            log.info("ignored a JobCancel for job %s, which this avatar does not hold", msg.job_id)
            return
        self.cancel(msg.job_id, msg.reason or "cancelled by the operator")

    def _on_result_ack(self, msg: ResultAck) -> None:
        if self.store.get(msg.job_id) is None:
            log.info("ignored a ResultAck for job %s, which this avatar does not hold", msg.job_id)
            return
        self.store.acknowledge_result(msg.job_id)
        with self._lock:
            self.results.acknowledge(msg.job_id)

    def _refused(self, refusal: Refusal, item: Received) -> None:
        """Record a refused uplink sample and count it by reason (``/health``, ``/metrics``)."""
        with self._lock:
            self.counters["rejected"] += 1
            self.rejections_by_reason[refusal.reason] = self.rejections_by_reason.get(refusal.reason, 0) + 1
        log.warning("refused an uplink sample on %s: %s: %s", item.key[:200], refusal.reason, refusal.message)
        self.store.record_rejection(refusal.job_id, refusal.reason, refusal.message, item.size)

    # ------------------------------------------------------------------ downlink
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
                update_count=s.updates,
                best_cost=s.best_cost,
                fingers=s.fingers,
                error=_clip(s.error or (f"waiting for the robot: {s.robot_wait}" if s.robot_wait else None)),
                reason=s.reason if rec.state is JobState.REJECTED else None,
                attempt=len(s.attempts),
                story=_clip(attempt_story(s)),
                **_step_fields(s),
            ),
        )
        if rec.state.final:
            self._publish(keys.job_result(rec.job_id), self._result(rec))
            with self._lock:
                if rec.job_id not in self.results and not rec.result_acked:
                    self.results.add(rec.job_id, rec.job_id, self.clock())

    def _result(self, rec: JobRecord) -> JobResult:
        s = rec.summary
        return JobResult(
            job_id=rec.job_id,
            seq=rec.seq,
            state=rec.state,
            success=s.success,
            lifted=s.lifted,
            fingers=s.fingers,
            update_count=s.updates,
            best_cost=s.best_cost,
            error=_clip(s.error),
            dmp=self._deployed_dmp(rec),
            reason=s.reason if rec.state is JobState.REJECTED else None,
        )

    def _deployed_dmp(self, rec: JobRecord) -> DmpSpec | None:
        """The DMP the job's last deployment executed (its ``policy-<attempt>`` artifact), or None."""
        deployed = [a.attempt for a in rec.summary.attempts if a.deployment is not None]
        if not deployed:
            return None
        data = self.store.artifact(rec.job_id, f"policy-{deployed[-1]}")
        if data is None:
            log.warning(
                "job %s: no stored policy for attempt %d; its result carries no dmp", rec.job_id, deployed[-1]
            )
            return None
        try:
            return DmpSpec.from_dmp(Dmp.from_arrays(data))
        except ValueError as exc:
            log.warning(
                "job %s: its deployed policy does not fit the wire (%s); no dmp in the result",
                rec.job_id,
                exc,
            )
            return None

    # ------------------------------------------------------------------ control (API)
    def cancel(self, job_id: str, reason: str) -> JobRecord | None:
        rec = self.store.get(job_id)
        if rec is None or rec.state.final:
            return rec
        assert self.pipeline is not None
        if self.pipeline.running == job_id:
            self.pipeline.cancel_running(reason)
            return self.store.get(job_id)
        rec = self.store.update(job_id, state=JobState.CANCELLED, error=reason)
        self.publish_job(rec)
        return rec

    def render(self, job_id: str) -> bytes:
        """A PNG strip of ``job_id``'s last planned grasp (:class:`~avatar_station.render.JobRenderer`)."""
        return self.renderer.render(job_id)

    def health(self) -> Health:
        now = self.clock()
        unfinished = [r.job_id for r in self.store.unfinished()]
        running = self.pipeline.running if self.pipeline else None
        with self._lock:
            peer = PeerView.model_validate(self.peer.as_dict(now))
            link = LinkView(
                expected_delay_s=self.config.expected_delay,
                counters=dict(self.counters),
                rejections_by_reason=dict(self.rejections_by_reason),
            )
        return Health(
            status=self.status,
            site=self.config.site,
            uptime_s=now - self.started_at,
            queue=[j for j in unfinished if j != running],
            running=running,
            peer=peer,
            farm=self.pipeline.farm_health() if self.pipeline else FarmView(),
            robot=self.robot_view(),
            link=link,
            threads=self.threads(),
        )

    def metrics(self) -> str:
        with self._lock:
            counters = dict(self.counters)
            reasons = dict(self.rejections_by_reason)
            peer = self.peer.as_dict(self.clock())
        return render_metrics(
            self.store,
            counters,
            reasons,
            peer,
            self.pipeline.stats() if self.pipeline else {},
            self.robot_view().model_dump(),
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
            self.publish_world()  # the world is back at rest: the operator's model follows at once

    # ------------------------------------------------------------------ timers
    def _resend_results(self) -> None:
        """Re-send each final result whose backoff has passed, until the input station acknowledges it."""
        with self._lock:
            due = self.results.due(self.clock())
        for job_id, _ in due:
            rec = self.store.get(job_id)
            if rec is None or rec.result_acked:
                with self._lock:
                    self.results.acknowledge(job_id)
                continue
            self._count("results_resent")
            self._publish(keys.job_result(job_id), self._result(rec))

    def _status_seqs(self) -> dict[str, int]:
        return {r.job_id: r.seq for r in self.store.unfinished()[:200]}

    def publish_world(self) -> None:
        """Publish the perceived poses of every object."""
        try:
            objects = {name: pose for name, pose in self.robot.world_state().items()}
        except (RobotUnavailable, RobotError) as exc:
            log.debug("no world state to publish: %s", exc)
            return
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


def _step_fields(s: JobSummary) -> dict[str, Any]:
    """The JobStatus fields of the step a task of several steps is on (none for a single grasp)."""
    if s.step is None or not s.steps or not 1 <= s.step <= len(s.steps):
        return {}
    now = s.steps[s.step - 1]
    return {
        "step": s.step,
        "steps": len(s.steps),
        "step_kind": now.kind,
        "step_object": now.object,
        "step_status": now.status,
    }
