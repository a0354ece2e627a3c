"""The avatar's side of the robot: a :class:`RobotInterface` over the site's local Zenoh keys, and the
driver child process the avatar starts by default.

:class:`RobotClient` asks the driver's queryables (:mod:`avatar_station.robot_protocol`) with a timeout per
request, and validates every reply: a reply that does not hold together (a NaN, a wrong shape, an object
the scene does not know, a sensor record that contradicts itself) raises :class:`RobotError` with its
reason, and the job that asked fails with it. No reply at all means the robot is **unreachable**: a job's
command then waits, looking again every ``robot.retry`` seconds, and goes on where it was when the driver
answers again (the driver re-enters the job from the context every command carries; a retried execution
is answered from the driver's memory, not run twice). While it waits the client says so
(:meth:`RobotClient.status`, the daemon's ``/health`` and ``/metrics``, and the waiting job's
``robot_wait``); the wait ends early only when the job is cancelled or the avatar stops (``interrupt``).
Calls that must not block (the periodic world state, the end of a job) try once.

:class:`RobotChild` runs ``python -m avatar_station.robot_driver`` as a subprocess (a fresh interpreter,
never a fork of this process with its Zenoh sessions) on a config written to the state folder, and starts
it again when it exits (after ``robot.restart_delay``, doubling while it keeps exiting). With
``robot.attach`` there is no child: the avatar attaches to a driver already running.
"""

from __future__ import annotations

import contextlib
import logging
import os
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from numpy.typing import ArrayLike, NDArray

from avatar_station.config import ROBOT_ENDPOINT, RobotDriverConfig, RobotSettings
from avatar_station.robot import Deployment, Perception, StepCommand, StepDeployment
from avatar_station.robot_protocol import (
    STATE_KEY,
    DriverState,
    JobContext,
    ProtocolError,
    Reply,
    command_key,
    decode_reply,
    deployment_from_plain,
    perception_from_plain,
    pose,
    request,
    step_deployment_from_plain,
    step_to_plain,
    timing_to_plain,
    world_from_plain,
)
from common.runner import close_within
from common.sim import GraspTiming
from common.zenoh_config import ZenohSettings, free_loopback_endpoint, open_session

log = logging.getLogger(__name__)
Array = NDArray[np.float64]
MAX_RESTART_DELAY = 30.0


class RobotUnavailable(RuntimeError):
    """The robot driver did not answer (it is down, restarting, or the call was not allowed to wait)."""


class RobotError(RuntimeError):
    """The robot refused a request, or replied with something the avatar refuses: ``reason`` is the
    protocol's code (``not_finite``, ``bad_shape``, ``unknown_object``, ``bad_record``, ...)."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


def robot_zenoh(settings: RobotSettings, state_dir: Path, site: str) -> ZenohSettings:
    """The avatar's session for the robot's keys: as configured, else (a child) a Unix socket in the state
    folder (a loopback port when that path is too long for a socket), else (attached) ``ROBOT_ENDPOINT``."""
    if settings.zenoh is not None:
        return settings.zenoh
    if settings.attach:
        return ZenohSettings(listen=[ROBOT_ENDPOINT])
    sock = Path(state_dir).absolute() / f"{site}-robot.sock"
    if len(str(sock)) < 100:
        return ZenohSettings(listen=[f"unixsock-stream/{sock}"])
    return ZenohSettings(listen=[free_loopback_endpoint()])


def driver_zenoh(avatar_side: ZenohSettings) -> ZenohSettings:
    """The child driver's session: connect where the avatar's robot session listens."""
    if not avatar_side.listen:
        return ZenohSettings(connect=list(avatar_side.connect))
    return ZenohSettings(connect=list(avatar_side.listen))


@dataclass
class Outage:
    """The robot unreachable: since when, what was asked, why."""

    since: float
    op: str
    reason: str


class RobotClient:
    """:class:`~avatar_station.robot.RobotInterface` over Zenoh (module docstring). Thread-safe; commands
    are sent one at a time.

    ``scene`` is what the avatar's farm simulates: a driver that reports another scene is refused.
    ``interrupt`` is called while a command waits for the robot and raises to end the wait (the pipeline's
    pending stop: a cancel or the avatar's shutdown). ``on_wait(op, reason)`` and ``on_back(op, waited_s)``
    are told when a command starts and stops waiting (the daemon records it on the running job)."""

    def __init__(
        self,
        settings: RobotSettings,
        zenoh_settings: ZenohSettings,
        *,
        scene: str,
        interrupt: Callable[[], None] | None = None,
        on_wait: Callable[[str, str], None] | None = None,
        on_back: Callable[[str, float], None] | None = None,
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.settings = settings
        self.zenoh_settings = zenoh_settings
        self.scene = scene
        self.interrupt = interrupt or (lambda: None)
        self.on_wait = on_wait
        self.on_back = on_back
        self.clock = clock
        self._session: zenoh.Session | None = None
        self._closed = threading.Event()
        self._lock = threading.Lock()  # the client's state
        self._commands = threading.Lock()  # one command at a time
        self._job: JobContext | None = None
        self._boot: str | None = None
        self._state: DriverState | None = None
        self._outage: Outage | None = None
        self._last_error: str | None = None
        self._counts = {"unreachable_total": 0, "driver_boots_total": 0, "refused_replies_total": 0}

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> RobotClient:
        self._session = open_session(self.zenoh_settings)
        return self

    def close(self) -> None:
        self._closed.set()
        session, self._session = self._session, None
        if session is not None:
            close_within(session.close, 5.0, "the robot client's Zenoh session")

    # ------------------------------------------------------------------ status
    def status(self) -> dict[str, Any]:
        """Reachability and what the driver last said about itself (for ``/health`` and ``/metrics``)."""
        with self._lock:
            outage, state = self._outage, self._state
            return {
                "reachable": self._boot is not None and outage is None,
                "unreachable_since": None if outage is None else outage.since,
                "waiting_op": None if outage is None else outage.op,
                "last_error": self._last_error,
                "boot": self._boot,
                "driver": None if state is None else state.driver,
                "pid": None if state is None else state.pid,
                "scene": None if state is None else state.scene,
                "busy": None if state is None else state.busy,
                "executions": None if state is None else state.executions,
                **self._counts,
            }

    def state(self) -> DriverState:
        """The driver's state (one try; :class:`RobotUnavailable` if it does not answer)."""
        reply = self._ask_once("state", STATE_KEY, request("state"), self.settings.timeout)
        state = DriverState.from_reply(self._valid(lambda: reply))
        if state.scene != self.scene:
            raise RobotError(
                "scene_mismatch",
                f"the robot driver runs the {state.scene!r} scene, the avatar simulates {self.scene!r}",
            )
        with self._lock:
            self._state = state
        return state

    def ping(self) -> bool:
        """Whether the driver answers now (updates :meth:`status`); never raises."""
        try:
            self.state()
            return True
        except (RobotUnavailable, RobotError):
            return False

    # ------------------------------------------------------------------ RobotInterface
    def hand_pose(self) -> Array:
        reply = self._command("hand_pose")
        return self._valid(lambda: pose(reply.data.get("pose"), "hand pose"))

    def begin_job(self, target: str, demo_pose: ArrayLike) -> None:
        """The job begins on the robot (waits for it while it is unreachable); a driver running another
        scene than the avatar simulates is refused (:class:`RobotError` ``scene_mismatch``)."""
        with contextlib.suppress(RobotUnavailable):  # the command below waits for it
            self.state()
        demo = np.asarray(demo_pose, dtype=float)
        job = JobContext(target, tuple(float(v) for v in demo.ravel()))
        with self._lock:
            self._job = job
        self._command("begin_job", target=target, demo_pose=list(job.demo_pose))

    def begin_task(self, bodies: list[str], support: str) -> None:
        """A task of several steps begins on the robot: its world holds ``bodies`` (waits for the robot
        while it is unreachable; a restarted driver re-enters it from the job context)."""
        with contextlib.suppress(RobotUnavailable):
            self.state()
        with self._lock:
            job = self._job
            if job is not None:
                job = JobContext(job.target, job.demo_pose, tuple(bodies), support)
                self._job = job
        self._command("begin_task", bodies=list(bodies), support=support)

    def execute_step(self, command: StepCommand) -> StepDeployment:
        reply = self._command(
            "execute_step",
            timeout=self.settings.execute_timeout,
            request=uuid.uuid4().hex,
            **step_to_plain(command),
        )
        return self._valid(lambda: step_deployment_from_plain(reply.data))

    def end_job(self) -> None:
        """The job is over: one try (a driver that is down has no job to end; the next begins afresh)."""
        with self._lock:
            self._job = None
        try:
            self._command("end_job", wait=False)
        except (RobotUnavailable, RobotError) as exc:
            log.info("could not tell the robot the job ended (%s); the next job begins afresh", exc)

    def perceive(self, target: str) -> Perception:
        reply = self._command("perceive", target=target)
        return self._valid(lambda: perception_from_plain(reply.data, target))

    def world_state(self) -> dict[str, Array]:
        """Every object's perceived pose: one try (the periodic world state never waits for the robot)."""
        reply = self._command("world_state", wait=False)
        return self._valid(lambda: world_from_plain(reply.data))

    def execute(self, reach: Array, dt: float, timing: GraspTiming, target: str) -> Deployment:
        r = np.asarray(reach, dtype=float)
        reply = self._command(
            "execute",
            timeout=self.settings.execute_timeout,
            target=target,
            reach=r.tolist(),
            dt=float(dt),
            timing=timing_to_plain(timing),
            request=uuid.uuid4().hex,
        )
        return self._valid(lambda: deployment_from_plain(reply.data))

    # ------------------------------------------------------------------ asking
    def _valid(self, decode: Callable[[], Any]) -> Any:
        """``decode()``, a :class:`ProtocolError` turned into :class:`RobotError` (and counted)."""
        try:
            return decode()
        except ProtocolError as exc:
            with self._lock:
                self._counts["refused_replies_total"] += 1
                self._last_error = str(exc)
            log.warning("refused a reply from the robot: %s", exc)
            raise RobotError(exc.reason, f"the robot's reply was refused: {exc}") from None

    def _command(self, op: str, *, wait: bool = True, timeout: float | None = None, **args: Any) -> Reply:
        """Send command ``op``; while the robot is unreachable, wait and send it again (``wait``) or raise
        :class:`RobotUnavailable`."""
        timeout = self.settings.timeout if timeout is None else timeout
        waited_since: float | None = None
        # One command at a time. A command that may not wait must not queue behind one that waits for an
        # unreachable robot either: the timer thread asks for the world state without waiting, and the same
        # thread is the one that restarts the driver the waiting command needs.
        if not self._commands.acquire(timeout=-1 if wait else timeout):
            raise self._lost(op, "another command is waiting for the robot")
        try:
            while True:
                with self._lock:
                    job = self._job
                try:
                    reply = self._ask_once(op, command_key(op), request(op, job, **args), timeout)
                except RobotUnavailable as exc:
                    if not wait or self._closed.is_set() or self._session is None:
                        raise  # (a link never opened has nothing to wait for)
                    if waited_since is None:
                        waited_since = self.clock()
                        log.warning("the robot is unreachable (%s); %s waits for it", exc, op)
                        if self.on_wait is not None:
                            self.on_wait(op, str(exc))
                    self.interrupt()  # a cancel or a shutdown ends the wait
                    if self._closed.wait(self.settings.retry):
                        raise
                    continue
                if waited_since is not None:
                    waited = self.clock() - waited_since
                    log.info("the robot is back after %.1f s; %s goes on", waited, op)
                    if self.on_back is not None:
                        self.on_back(op, waited)
                return reply
        finally:
            self._commands.release()

    def _ask_once(self, op: str, key: str, payload: bytes, timeout: float) -> Reply:
        """One query; the decoded reply, or :class:`RobotUnavailable` (no answer) / :class:`RobotError`
        (a refusal or a malformed reply)."""
        session = self._session
        if session is None:
            raise self._lost(op, "the robot link is not open")
        answer: bytes | None = None
        why = "no robot driver answers"
        try:
            for r in session.get(key, payload=payload, timeout=timeout):
                if r.ok is not None and answer is None:
                    answer = r.ok.payload.to_bytes()
                elif r.err is not None:
                    why = f"no answer: {r.err.payload.to_bytes()[:200].decode(errors='replace')}"
        except zenoh.ZError as exc:
            raise self._lost(op, f"the query failed: {exc}") from None
        if answer is None:
            raise self._lost(op, why)
        reply = self._valid(lambda: decode_reply(answer, op=op))
        self._heard(reply.boot)
        return reply

    def _lost(self, op: str, why: str) -> RobotUnavailable:
        with self._lock:
            if self._outage is None:
                self._outage = Outage(self.clock(), op, why)
                if self._boot is not None:  # not yet heard at all is no outage
                    self._counts["unreachable_total"] += 1
            self._last_error = why
        return RobotUnavailable(f"the robot did not answer {op}: {why}")

    def _heard(self, boot: str) -> None:
        with self._lock:
            self._outage = None
            if boot != self._boot:
                self._counts["driver_boots_total"] += 1
                if self._boot is not None:
                    log.warning("the robot driver restarted (boot %s, was %s)", boot, self._boot)
                self._boot = boot


def write_driver_config(path: Path, config: RobotDriverConfig) -> Path:
    """``config`` as the TOML file ``mmt-robot --config`` reads (the avatar writes its child's this way)."""
    from input_station.scenario import dump_toml  # the small TOML writer of the generated configs

    path.write_text(dump_toml(config.model_dump(mode="json", exclude_none=True)), encoding="utf-8")
    return path


class RobotChild:
    """The robot driver as a child process (module docstring). :meth:`watch` (called periodically) starts
    it again when it has exited; :meth:`stop` ends it (SIGTERM, then SIGKILL)."""

    def __init__(self, config_path: Path, log_path: Path, settings: RobotSettings) -> None:
        self.config_path = config_path
        self.log_path = log_path
        self.settings = settings
        self.proc: subprocess.Popen[bytes] | None = None
        self.restarts = 0
        self.last_exit: int | None = None
        self._delay = settings.restart_delay
        self._due: float | None = None
        self._started = 0.0
        self._stopped = False
        self._lock = threading.Lock()

    def start(self) -> RobotChild:
        with self._lock:
            self._spawn()
        return self

    def _spawn(self) -> None:
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self._started = time.monotonic()
        with open(self.log_path, "ab") as out:
            self.proc = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "avatar_station.robot_driver",
                    "--config",
                    str(self.config_path),
                    "--parent-pid",
                    str(os.getpid()),
                ],
                stdout=out,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                env=env,
                close_fds=True,
            )
        log.info("robot driver started (pid %d), log %s", self.proc.pid, self.log_path)

    @property
    def pid(self) -> int | None:
        proc = self.proc
        return None if proc is None or proc.poll() is not None else proc.pid

    def watch(self) -> None:
        """Start the driver again if it exited (after the restart delay)."""
        with self._lock:
            proc = self.proc
            if self._stopped or proc is None:
                return
            code = proc.poll()
            if code is None:
                if time.monotonic() - self._started > 10 * MAX_RESTART_DELAY:
                    self._delay = self.settings.restart_delay  # it has stayed up: next time, quickly
                return
            now = time.monotonic()
            if self._due is None:
                self.last_exit = code
                self._due = now + self._delay
                log.warning(
                    "the robot driver (pid %d) exited with code %s; starting it again in %.1f s",
                    proc.pid,
                    code,
                    self._delay,
                )
                return
            if now < self._due:
                return
            self._due = None
            self._delay = min(max(2 * self._delay, 0.5), MAX_RESTART_DELAY)
            self.restarts += 1
            self._spawn()

    def stop(self, timeout: float = 5.0) -> None:
        with self._lock:
            self._stopped = True
            proc = self.proc
        if proc is None or proc.poll() is not None:
            return
        proc.terminate()
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5.0)

    def status(self) -> dict[str, Any]:
        with self._lock:
            return {
                "child_pid": self.pid,
                "restarts_total": self.restarts,
                "last_exit": self.last_exit,
                "log": str(self.log_path),
            }
