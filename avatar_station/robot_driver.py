"""``mmt-robot [--config F]``: the robot driver process, here the simulated robot and its world.

The remote world (:class:`~avatar_station.robot.SimulatedRobot`: the object's true pose, how it moved
between demonstration and perception, the perception's error and noise, the uncertainty the driver states
with every perception) lives in this process and nowhere else (docs/architecture.md#what-knows-the-truth): the
avatar only sees what a
hardware driver would give it, over the site's local Zenoh keys (:mod:`avatar_station.robot_protocol`).
``avatar-station`` starts one as its child by default (``robot.attach = false``, restarting it when it
exits); a driver already running (a hardware driver, or this one under its own service) is attached to
with ``robot.attach = true``.

A task of several steps (``begin_task``, then one ``execute_step`` per step) runs in one world that
persists from step to step in this process (:meth:`~avatar_station.robot.SimulatedRobot.begin_task`); a
step outside a task, or one naming a body the task does not hold, is refused (``refused``).

Two threads serve two queryables, each draining its own channel (Zenoh's callbacks never run MuJoCo):
``state`` answers at once, even while a trajectory executes; commands run one at a time, in order. A
request that does not validate gets a reply that says why (``ok = false``, a reason code); nothing a
request holds can stop the driver.

Settings (TOML)::

    log_level = "INFO"
    [zenoh]                      # the driver's session (default: connect to the avatar's robot endpoint)
    connect = ["tcp/127.0.0.1:7472"]
    [world]                      # avatar_station.config.WorldSettings: the simulated world
    scene = "floating"
    shift = [0.10, 0.05]         # each job's object moves this far from rest (the truth: only here)
    perception_error = 0.04
    perception_seed = 2
    uncertainty = 0.04           # the spread the driver states with each perception

``--parent-pid N``: exit when process N (the avatar that started it) is gone, so a killed avatar leaves no
driver behind.
"""

from __future__ import annotations

import argparse
import logging
import os
import threading
import time
import uuid
from collections.abc import Callable, Sequence
from typing import Any

import zenoh

from avatar_station.config import RobotDriverConfig
from avatar_station.robot import SimulatedRobot
from avatar_station.robot_protocol import (
    COMMAND_KEYS,
    ROBOT_ROOT,
    STATE_KEY,
    DriverState,
    JobContext,
    ProtocolError,
    Request,
    decode_request,
    deployment_to_plain,
    perception_to_plain,
    reply_ok,
    reply_refused,
    step_deployment_to_plain,
    world_to_plain,
)
from common.runner import Supervisor, close_within
from common.service import run_daemon, toml_settings
from common.zenoh_config import open_session

log = logging.getLogger(__name__)


class RobotDriver:
    """The simulated robot served over Zenoh: :meth:`start`, later :meth:`close` (a ``Daemon``)."""

    def __init__(self, config: RobotDriverConfig) -> None:
        self.config = config
        self.boot = uuid.uuid4().hex
        self.robot = SimulatedRobot(config.world)
        self.stop_event = threading.Event()
        self._supervisor = Supervisor(self.stop_event, owner="robot driver")
        self._session: zenoh.Session | None = None
        self._queryables: list[Any] = []
        self._job: JobContext | None = None
        self._busy: str | None = None
        self._executions = 0
        self._last_execute: tuple[str, bytes] | None = None
        self._lock = threading.Lock()

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> RobotDriver:
        self._session = session = open_session(self.config.zenoh)
        state = session.declare_queryable(STATE_KEY)
        commands = session.declare_queryable(COMMAND_KEYS)
        self._queryables = [state, commands]
        self._supervisor.spawn("state", lambda: self._serve(state, self._state_reply))
        self._supervisor.spawn("commands", lambda: self._serve(commands, self._command_reply))
        if self.config.parent_pid:
            self._supervisor.spawn("parent", self._watch_parent)
        log.info(
            "robot driver up (simulated, scene %s, boot %s) on %s under %s",
            self.config.world.scene,
            self.boot,
            self.config.zenoh.connect or self.config.zenoh.listen,
            ROBOT_ROOT,
        )
        return self

    def close(self) -> None:
        self.stop_event.set()
        session, self._session = self._session, None
        self._queryables = []
        if session is not None:  # closing the session undeclares the queryables and ends their channels
            close_within(session.close, 5.0, "the robot driver's Zenoh session")
        self._supervisor.join(5.0)
        self.robot.close()
        log.info("robot driver stopped")

    @property
    def failure(self) -> str | None:
        return self._supervisor.failure

    def _watch_parent(self) -> None:
        """Stop when the avatar that started this driver is gone (its children are re-parented)."""
        while not self.stop_event.wait(0.5):
            if os.getppid() != self.config.parent_pid:
                log.warning("the avatar (pid %d) is gone: the robot driver stops", self.config.parent_pid)
                return  # a supervised thread that returns stops the driver (exit code 1)

    # ------------------------------------------------------------------ serving
    def _serve(self, queryable: Any, answer: Callable[[str, bytes], bytes]) -> None:
        """Drain one queryable's channel until it closes; every query gets exactly one reply."""
        while not self.stop_event.is_set():
            try:
                query = queryable.recv()
            except Exception:  # the channel closed: the driver is stopping
                return
            try:
                key = str(query.key_expr)
                payload = query.payload.to_bytes() if query.payload is not None else b""
                query.reply(query.key_expr, answer(key, payload))
            except Exception:
                log.exception("could not answer a query on %s", query.key_expr)
            finally:
                query.drop()

    def _state_reply(self, key: str, payload: bytes) -> bytes:
        try:
            decode_request("state", payload)
        except ProtocolError as exc:
            return reply_refused(self.boot, exc.reason, exc.message)
        return reply_ok(self.boot, **self.state().to_plain())

    def state(self) -> DriverState:
        """The driver's state now (what ``state`` answers)."""
        with self._lock:
            busy, job, executions = self._busy, self._job, self._executions
        return DriverState(
            boot=self.boot,
            pid=os.getpid(),
            driver="simulated",
            scene=self.config.world.scene,
            hand=tuple(float(v) for v in self.robot.hand_pose()),
            joints=None,
            busy=busy,
            job=None if job is None else job.target,
            executions=executions,
        )

    def _command_reply(self, key: str, payload: bytes) -> bytes:
        op = key.rsplit("/", 1)[-1]
        try:
            req = decode_request(op, payload)
        except ProtocolError as exc:
            log.warning("refused a %s request: %s", op[:64], exc)
            return reply_refused(self.boot, exc.reason, exc.message)
        with self._lock:
            self._busy = op
        try:
            return self._run(req)
        except ProtocolError as exc:
            log.warning("refused a %s request: %s", op, exc)
            return reply_refused(self.boot, exc.reason, exc.message)
        except Exception as exc:  # the robot could not do it: said, not fatal
            log.exception("the robot could not %s", op)
            return reply_refused(self.boot, "robot_error", f"{type(exc).__name__}: {exc}")
        finally:
            with self._lock:
                self._busy = None

    def _run(self, req: Request) -> bytes:
        robot = self.robot
        if req.job is not None and req.op != "begin_job" and req.job != self._job:
            # A command of a job this driver has not begun: it was restarted in the middle of the job.
            log.info("re-entering the job for %s (the driver started after it began)", req.job.target)
            if req.job.bodies and req.job.support is not None:
                robot.begin_task(list(req.job.bodies), req.job.support)  # afresh: module docstring
            else:
                robot.begin_job(req.job.target, req.job.demo_pose)
            with self._lock:
                self._job = req.job
        match req.op:
            case "begin_job":
                assert req.target is not None and req.demo_pose is not None
                robot.begin_job(req.target, req.demo_pose)
                with self._lock:
                    self._job = JobContext(req.target, tuple(req.demo_pose.tolist()))
                return reply_ok(self.boot)
            case "begin_task":
                assert req.support is not None
                try:
                    robot.begin_task(list(req.bodies), req.support)
                except ValueError as exc:
                    raise ProtocolError("refused", str(exc)) from None
                with self._lock:
                    self._job = req.job
                return reply_ok(self.boot)
            case "execute_step":
                assert req.step is not None and req.request_id is not None
                last = self._last_execute
                if last is not None and last[0] == req.request_id:
                    return last[1]  # a retried request: answered, not run twice
                t0 = time.monotonic()
                try:
                    done = robot.execute_step(req.step)
                except ValueError as exc:  # no task begun, or a body the task does not hold
                    raise ProtocolError("refused", str(exc)) from None
                duration = self.config.pace * (
                    req.step.trajectory.shape[0] * req.step.dt + req.step.step().run_timing.duration
                )
                self.stop_event.wait(max(0.0, duration - (time.monotonic() - t0)))
                answer = reply_ok(self.boot, **step_deployment_to_plain(done))
                with self._lock:
                    self._last_execute = (req.request_id, answer)
                    self._executions += 1
                log.info(
                    "executed a %s step of %s in %.2f s: success %s",
                    req.step.kind,
                    req.step.obj,
                    time.monotonic() - t0,
                    done.success,
                )
                return answer
            case "end_job":
                robot.end_job()
                with self._lock:
                    self._job = None
                return reply_ok(self.boot)
            case "hand_pose":
                return reply_ok(self.boot, pose=[float(v) for v in robot.hand_pose()])
            case "perceive":
                assert req.target is not None
                return reply_ok(self.boot, **perception_to_plain(req.target, robot.perceive(req.target)))
            case "world_state":
                return reply_ok(self.boot, **world_to_plain(robot.world_state()))
            case "execute":
                assert req.reach is not None and req.dt is not None and req.timing is not None
                assert req.target is not None and req.request_id is not None
                last = self._last_execute
                if last is not None and last[0] == req.request_id:
                    return last[1]  # a retried request: answered, not run twice
                t0 = time.monotonic()
                deployment = robot.execute(req.reach, req.dt, req.timing, req.target)
                duration = self.config.pace * (req.reach.shape[0] * req.dt + req.timing.duration)
                self.stop_event.wait(max(0.0, duration - (time.monotonic() - t0)))  # a robot's own time
                answer = reply_ok(self.boot, **deployment_to_plain(deployment))
                with self._lock:
                    self._last_execute = (req.request_id, answer)
                    self._executions += 1
                log.info(
                    "executed %d steps for %s in %.2f s: success %s",
                    req.reach.shape[0],
                    req.target,
                    time.monotonic() - t0,
                    deployment.success,
                )
                return answer
        raise ProtocolError("unknown_command", req.op)


def _arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--parent-pid", type=int, default=0, help="exit when this process is gone")


def _load(args: argparse.Namespace) -> RobotDriverConfig:
    config = toml_settings(RobotDriverConfig)(args)
    if args.parent_pid:
        config = config.model_copy(update={"parent_pid": int(args.parent_pid)})
    return config


def main(argv: Sequence[str] | None = None) -> int:
    return run_daemon(
        argv,
        prog="mmt-robot",
        description="The robot driver (the simulated robot and its world).",
        load=_load,
        make=RobotDriver,
        arguments=_arguments,
    )


if __name__ == "__main__":
    raise SystemExit(main())
