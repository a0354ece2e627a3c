"""``mmt-scenario``: run one demonstration end to end through a named delay scenario.

    mmt-scenario list
    mmt-scenario run NAME [--task grasp|place|tower] [--object box|cylinder|cube] [--shift DX DY]
                          [--uncertainty M] [--scene floating|arm] [--learner pi2|pibb|power|enac] [--seed N]
                          [--report FILE] [--workers N]
                          [--attach --input-url URL --avatar-url URL --token T] [--keep DIR]

``run`` starts the three daemons (avatar station, input station, netem relay) as subprocesses on free
loopback ports with generated configs, waits until heartbeats cross the link both ways, submits a scripted
demonstration of the object to the input station, follows the job in the input station's delayed view
(a progress line while it learns), checks it over the avatar's HTTP endpoint, stops the daemons with
SIGTERM, prints a summary and writes a JSON report. With ``--attach`` it uses daemons already running.

What the run sets up: the operator demonstrates against the object where the local model shows it; during
the delay the object moves by ``--shift`` (metres) and the avatar perceives it ``--uncertainty`` metres off
in a horizontal direction drawn from ``--seed``. On the floating hand the goal transform absorbs any shift,
so only the perception error makes learning necessary (docs/architecture.md#the-scenes); ``--scene arm`` puts
the avatar's hand
on the 7-DoF arm, whose reach and joint limits make large shifts fail too.

The report's ``timeline`` is seconds from the moment the demonstration is submitted (all daemons run on
this machine's clock): ``demo_sent`` (the input station sent it), ``received_at_avatar``, ``plan_ready``,
``deployed``, ``result_at_input``. ``one_way_delay_s`` is the mean uplink delay the relay measured.

``--task place`` or ``--task tower`` demonstrates a task of several steps instead
(docs/architecture.md#tasks-of-several-steps: cube1 put on the pad, or the three-cube tower): ``--shift``
then moves the task's support (the pad, or the tower's base cube1) after the demonstration, and
``--uncertainty`` applies to every perception (the driver's error is the same for every body). The
report's ``task`` names it and ``steps`` lists every step with its ``kind``, ``object``, ``status``,
``attempts`` and ``updates`` (a grasp's one step too).

A scenario with outage windows (``haptics2-outage``) is a test of custody: its report's ``outage`` says how
many samples the windows dropped in each direction and when an anchored window opened, and a run whose
outage dropped nothing (it never touched the job's traffic) fails (exit 1), whatever the job did.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import signal
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from common.records import JobSummary
from common.vocabulary import DEFAULT_LEARNER, DEFAULT_SCENE, LEARNERS, OBJECT_KINDS, SCENE_KINDS, TASKS
from common.zenoh_config import free_loopback_endpoint
from netem.scenario import load_scenario, scenario_names

DEFAULT_TIMEOUT = 600.0


class ScenarioError(RuntimeError):
    """The run could not be carried out (a daemon did not start, the link never came up, a timeout)."""


# ---------------------------------------------------------------------------------------------- HTTP
def http_json(method: str, url: str, body: Any = None, *, token: str = "", timeout: float = 10.0) -> Any:
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(url, data=data, method=method)
    req.add_header("Accept", "application/json")
    if data is not None:
        req.add_header("Content-Type", "application/json")
    if token:
        req.add_header("Authorization", f"Bearer {token}")
    with urllib.request.urlopen(req, timeout=timeout) as resp:
        return json.loads(resp.read().decode() or "null")


def _free_port() -> int:
    return int(free_loopback_endpoint().rsplit(":", 1)[1])


# ---------------------------------------------------------------------------------------------- configs
@dataclass
class RunOptions:
    scenario: str
    object: str = "box"
    task: str = "grasp"
    shift: tuple[float, float] = (0.0, 0.0)
    uncertainty: float = 0.0
    scene: str = DEFAULT_SCENE
    learner: str = DEFAULT_LEARNER
    seed: int = 0
    workers: int = 2
    report: Path | None = None
    timeout: float = DEFAULT_TIMEOUT
    keep: Path | None = None
    attach: bool = False
    input_url: str = "http://127.0.0.1:8460"
    avatar_url: str = "http://127.0.0.1:8470"
    token: str = ""
    quiet: bool = False
    avatar_extra: dict[str, Any] = field(default_factory=dict)
    input_extra: dict[str, Any] = field(default_factory=dict)
    relay_extra: dict[str, Any] = field(default_factory=dict)


def _toml(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, str | Path):
        return json.dumps(str(value))
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} as TOML")


def dump_toml(data: dict[str, Any], prefix: str = "") -> str:
    """Enough TOML for our generated configs: scalars and arrays, then tables (nested ones as dotted
    headers, ``[robot.world]``)."""
    lines = [f"{k} = {_toml(v)}" for k, v in data.items() if not isinstance(v, dict)]
    for name, table in data.items():
        if isinstance(table, dict):
            header = f"{prefix}{name}"
            lines.append(f"\n[{header}]")
            lines.append(dump_toml(table, f"{header}.").rstrip("\n"))
    return "\n".join(lines) + "\n"


@dataclass
class Layout:
    """Ports, files and tokens of one run."""

    workdir: Path
    input_endpoint: str
    avatar_endpoint: str
    input_port: int
    avatar_port: int
    token: str
    expected_delay: float

    @property
    def input_url(self) -> str:
        return f"http://127.0.0.1:{self.input_port}"

    @property
    def avatar_url(self) -> str:
        return f"http://127.0.0.1:{self.avatar_port}"


def make_layout(workdir: Path, expected_delay: float) -> Layout:
    return Layout(
        workdir=workdir,
        input_endpoint=free_loopback_endpoint(),
        avatar_endpoint=free_loopback_endpoint(),
        input_port=_free_port(),
        avatar_port=_free_port(),
        token=secrets.token_urlsafe(24),
        expected_delay=expected_delay,
    )


def write_configs(layout: Layout, opts: RunOptions) -> dict[str, Path]:
    w = layout.workdir
    avatar: dict[str, Any] = {
        "store": w / "avatar.sqlite",
        "expected_delay": layout.expected_delay,
        "zenoh": {"listen": [layout.avatar_endpoint]},
        "http": {"port": layout.avatar_port, "token": layout.token},
        "farm": {"workers": opts.workers},
        # The robot driver is the avatar's child process, on its own simulated world (the truth is there).
        "robot": {
            "world": {
                "scene": opts.scene,
                "shift": list(opts.shift),
                "perception_error": opts.uncertainty,
                "perception_seed": opts.seed,
                "uncertainty": max(opts.uncertainty, 0.02),
            },
        },
    }
    for table, values in opts.avatar_extra.items():
        if isinstance(values, dict):
            avatar.setdefault(table, {}).update(values)
        else:
            avatar[table] = values
    inp: dict[str, Any] = {
        "store": w / "input.sqlite",
        "expected_delay": layout.expected_delay,
        "zenoh": {"listen": [layout.input_endpoint]},
        "http": {"port": layout.input_port, "token": layout.token},
        "task": {"learner": opts.learner, "seed": opts.seed},
    }
    for table, values in opts.input_extra.items():
        if isinstance(values, dict):
            inp.setdefault(table, {}).update(values)
        else:
            inp[table] = values
    relay: dict[str, Any] = {
        "scenario": opts.scenario,
        "seed": opts.seed,
        "stats_file": w / "netem-stats.json",
        "stats_interval": 0.5,
        "input": {"connect": [layout.input_endpoint]},
        "avatar": {"connect": [layout.avatar_endpoint]},
        **opts.relay_extra,
    }
    paths = {"avatar": w / "avatar.toml", "input": w / "input.toml", "netem": w / "netem.toml"}
    for name, data in (("avatar", avatar), ("input", inp), ("netem", relay)):
        paths[name].write_text(dump_toml(data), encoding="utf-8")
    return paths


# ---------------------------------------------------------------------------------------------- processes
def stop_process(proc: subprocess.Popen[bytes], timeout: float = 20.0) -> int:
    """Stop a daemon the way its service manager would: SIGTERM, wait up to ``timeout`` seconds, then
    SIGKILL; its exit code (negative: the signal that ended it)."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)
    return proc.returncode


def log_tail(path: Path, lines: int = 15) -> str:
    """The last ``lines`` lines of a daemon's log file (``(no log)`` if there is none)."""
    try:
        text = path.read_text(errors="replace").splitlines()
    except OSError:
        return "(no log)"
    return "\n".join(text[-lines:])


class Daemons:
    """The three daemons as subprocesses, logs in the work folder; stopped with SIGTERM."""

    MODULES: ClassVar[dict[str, str]] = {
        "avatar": "avatar_station",
        "input": "input_station",
        "netem": "netem",
    }

    def __init__(self, workdir: Path, configs: dict[str, Path]) -> None:
        self.workdir = workdir
        self.configs = configs
        self.procs: dict[str, subprocess.Popen[bytes]] = {}

    def start(self, name: str) -> subprocess.Popen[bytes]:
        log = open(self.workdir / f"{name}.log", "ab")  # noqa: SIM115 - lives as long as the process
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        proc = subprocess.Popen(
            [sys.executable, "-m", self.MODULES[name], "--config", str(self.configs[name])],
            stdout=log,
            stderr=subprocess.STDOUT,
            env=env,
            cwd=self.workdir,
        )
        log.close()
        self.procs[name] = proc
        return proc

    def check_alive(self) -> None:
        for name, proc in self.procs.items():
            if proc.poll() is not None:
                raise ScenarioError(
                    f"the {name} daemon exited with code {proc.returncode}; see {self.log_tail(name)}"
                )

    def log_tail(self, name: str, lines: int = 15) -> str:
        return log_tail(self.workdir / f"{name}.log", lines)

    def stop(self, name: str, timeout: float = 20.0) -> int | None:
        proc = self.procs.get(name)
        return None if proc is None else stop_process(proc, timeout)

    def kill(self, name: str) -> int | None:
        """SIGKILL a daemon (a crash: no clean-up runs) and reap it; :meth:`start` brings it back."""
        proc = self.procs.get(name)
        if proc is None:
            return None
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        return proc.returncode

    def stop_all(self) -> dict[str, int | None]:
        return {name: self.stop(name) for name in list(self.procs)}


def wait_until(
    predicate: Any, timeout: float, what: str, daemons: Daemons | None = None, poll: float = 0.1
) -> Any:
    deadline = time.monotonic() + timeout
    last_error: Exception | None = None
    while time.monotonic() < deadline:
        if daemons is not None:
            daemons.check_alive()
        try:
            value = predicate()
            if value:
                return value
        except (urllib.error.URLError, ConnectionError, TimeoutError, OSError, ValueError) as exc:
            last_error = exc
        time.sleep(poll)
    raise ScenarioError(
        f"timed out after {timeout:.0f} s waiting for {what}" + (f" ({last_error})" if last_error else "")
    )


# ---------------------------------------------------------------------------------------------- the run
def _progress_line(job: dict[str, Any]) -> str:
    status = job.get("status") or {}
    cost = status.get("best_cost")
    parts = [f"{job['state']:<10}", f"updates {status.get('update_count', 0):>3}"]
    if cost is not None:
        parts.append(f"best cost {cost:.3f}")
    if status.get("fingers") is not None:
        parts.append(f"fingers {status['fingers']}")
    if status.get("step") is not None:
        parts.append(
            f"step {status['step']}/{status.get('steps')} {status.get('step_kind')} "
            f"{status.get('step_object')} ({status.get('step_status')})"
        )
    return "  ".join(parts)


class Stack:
    """The three daemons of a run, up and linked (or attached to running ones): a context manager.

    On entry it writes the configs, starts the daemons, and waits until both HTTP endpoints answer and
    heartbeats cross the link both ways; on exit it stops them with SIGTERM (``exit_codes``). Tests use
    it to drive the stations in ways a scenario run does not.
    """

    def __init__(self, opts: RunOptions, say: Any = None) -> None:
        self.opts = opts
        self.say = say or (lambda *_: None)
        self.scenario = load_scenario(opts.scenario)
        self.delay = self.scenario.one_way_delay
        self._tmp = tempfile.TemporaryDirectory(prefix="mmt-run-") if opts.keep is None else None
        # Absolute: the daemons run with the work folder as their cwd and read their configs by these paths.
        self.workdir = Path(self._tmp.name) if self._tmp else Path(opts.keep).absolute()  # type: ignore[arg-type]
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.daemons: Daemons | None = None
        self.layout: Layout | None = None
        self.exit_codes: dict[str, int | None] = {}
        self.input_url, self.avatar_url, self.token = opts.input_url, opts.avatar_url, opts.token

    @property
    def stats_file(self) -> Path | None:
        return None if self.daemons is None else self.workdir / "netem-stats.json"

    def __enter__(self) -> Stack:
        try:
            if not self.opts.attach:
                self.layout = make_layout(self.workdir, self.delay)
                self.daemons = Daemons(self.workdir, write_configs(self.layout, self.opts))
                self.input_url, self.avatar_url = self.layout.input_url, self.layout.avatar_url
                self.token = self.layout.token
                self.say(f"scenario {self.opts.scenario}: {self.scenario.description}")
                self.say(f"starting the avatar station, the input station and the relay in {self.workdir}")
                for name in ("avatar", "input", "netem"):
                    self.daemons.start(name)
            self.wait_up()
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self

    def wait_up(self) -> None:
        startup = 120.0 + 6 * self.delay
        for url, what in ((self.avatar_url, "avatar"), (self.input_url, "input")):
            wait_until(
                lambda url=url: http_json("GET", f"{url}/health", timeout=2)["status"] == "ok",
                startup,
                f"the {what} station's HTTP endpoint",
                self.daemons,
            )
        wait_until(
            lambda: (
                http_json("GET", f"{self.input_url}/health", timeout=2)["peer"]["reachable"]
                and http_json("GET", f"{self.avatar_url}/health", timeout=2)["peer"]["reachable"]
            ),
            60.0 + 20 * self.delay,
            "heartbeats to cross the link both ways",
            self.daemons,
        )
        self.say("link up: heartbeats cross both ways")

    def __exit__(self, *exc: object) -> None:
        if self.daemons is not None:
            self.exit_codes = self.daemons.stop_all()

    def cleanup(self) -> None:
        if self._tmp is not None:
            self._tmp.cleanup()

    # ------------------------------------------------------------------ driving it
    def submit(
        self,
        object_kind: str,
        *,
        seed: int = 0,
        learner: str = DEFAULT_LEARNER,
        object_pose: Sequence[float] | None = None,
        task_kind: str = "grasp",
        **task: Any,
    ) -> dict[str, Any]:
        """A scripted demonstration of ``object_kind`` (or of the task ``task_kind``: its objects are its
        own) through the input station's API (against the local model's view of the object unless
        ``object_pose`` is given)."""
        body: dict[str, Any] = {
            "object": object_kind,
            "scripted": {"seed": seed},
            "task": {"learner": learner, "seed": seed, **task},
        }
        if task_kind != "grasp":
            body["task_kind"] = task_kind
        if object_pose is not None:
            body["object_pose"] = [float(v) for v in object_pose]
        return http_json("POST", f"{self.input_url}/demonstrations", body, token=self.token)

    def input_job(self, job_id: str) -> dict[str, Any]:
        return http_json("GET", f"{self.input_url}/jobs/{job_id}")

    def avatar_job(self, job_id: str) -> dict[str, Any]:
        return http_json("GET", f"{self.avatar_url}/jobs/{job_id}")

    def follow(self, job_id: str, timeout: float, t0: float | None = None) -> dict[str, Any]:
        """Poll the input station's delayed view of ``job_id`` until its result arrives (progress lines
        through ``say``); return the view."""
        t0 = time.time() if t0 is None else t0
        last = ""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.daemons is not None:
                self.daemons.check_alive()
            job = self.input_job(job_id)
            line = _progress_line(job)
            if line != last:
                self.say(f"  [{time.time() - t0:7.2f} s] {line}")
                last = line
            if job.get("result") is not None:
                return job
            time.sleep(0.2)
        raise ScenarioError(f"job {job_id} did not finish within {timeout:.0f} s")


def run_scenario(opts: RunOptions) -> dict[str, Any]:
    """Run one scenario (see the module docstring) and return the report."""
    say = (lambda *_: None) if opts.quiet else (lambda msg: print(msg, flush=True))
    stack = Stack(opts, say)
    try:
        with stack:
            t0 = time.time()
            submitted = stack.submit(opts.object, seed=opts.seed, learner=opts.learner, task_kind=opts.task)
            job_id = submitted["job_id"]
            say(
                f"demonstration sent as job {job_id} ({submitted['request_bytes']} bytes on the wire, "
                f"{submitted['raw_bytes']} raw)"
            )
            job = stack.follow(job_id, opts.timeout, t0)
            avatar_job = stack.avatar_job(job_id)
        relay_stats = _read_json(stack.stats_file)  # the relay writes its final counters as it stops
    finally:
        stack.cleanup()
    report = build_report(opts, job_id, job, avatar_job, relay_stats, t0, stack.exit_codes)
    report["outage"] = outage_report(stack.scenario.outages, relay_stats)
    if opts.report is not None:
        opts.report.parent.mkdir(parents=True, exist_ok=True)
        opts.report.write_text(json.dumps(report, indent=2) + "\n", encoding="utf-8")
    say(summary(report))
    return report


def _read_json(path: Path | None) -> dict[str, Any] | None:
    if path is None:
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def build_report(
    opts: RunOptions,
    job_id: str,
    job: dict[str, Any],
    avatar_job: dict[str, Any],
    relay_stats: dict[str, Any] | None,
    t0: float,
    exit_codes: dict[str, int | None],
) -> dict[str, Any]:
    s = JobSummary.from_stored(avatar_job.get("summary") or {}, what=f"job {job_id} at the avatar")
    timings = s.timings
    result = job.get("result") or {}

    def rel(t: float | None) -> float | None:
        return None if t is None else round(t - t0, 4)

    up = (relay_stats or {}).get("up", {}).get("delay", {})
    steps = step_log(s, opts.object)
    return {
        "scenario": opts.scenario,
        "task": opts.task,
        "object": opts.object,
        "shift": list(opts.shift),
        "uncertainty": opts.uncertainty,
        "scene": opts.scene,
        "learner": opts.learner,
        "seed": opts.seed,
        "job_id": job_id,
        "status": result.get("state", job.get("state")),
        "dmp_only_success": s.dmp_only_success,
        "replan_mode": s.replan_mode,
        "updates": s.updates,
        "rollouts": s.rollouts,
        "attempts": len(s.attempts) if not s.steps else sum(x["attempts"] for x in steps),
        "steps": steps,
        "attempt_log": attempt_log(s),
        "final_cost": s.final_cost,
        "fingers": s.fingers,
        "lifted": s.lifted,
        "error": s.error,
        "one_way_delay_s": up.get("mean"),
        "timeline": {
            "demo_sent": rel(job.get("sent_at")),
            "received_at_avatar": rel(timings.received_at),
            "plan_ready": rel(timings.plan_ready_at),
            "deployed": rel(timings.deployed_at),
            "result_at_input": rel(job.get("result_received_at")),
        },
        "input_view": [
            {"seq": v["seq"], "state": v["state"], "at": rel(v["received_at"]), "sent": rel(v["sent_at"])}
            for v in job.get("views", [])
        ],
        "http_status": avatar_job,
        "relay": relay_stats,
        "exit_codes": exit_codes,
    }


def step_log(s: JobSummary, target: str) -> list[dict[str, Any]]:
    """Every step of the job with its ``kind``, ``object``, ``status`` (``succeeded``, ``failed``, or where
    it stopped), ``attempts`` (deployments) and ``updates`` (learning); a single grasp is its one step."""
    if s.steps:
        return [
            {
                "step": x.index + 1,
                "kind": x.kind,
                "object": x.object,
                "reference": x.reference,
                "status": x.status,
                "success": x.success,
                "attempts": x.attempts,
                "updates": x.updates,
                "dmp_only_success": x.dmp_only_success,
                "measured": x.measured,
            }
            for x in s.steps
        ]
    deployed = [a for a in s.attempts if a.deployment is not None]
    status = "succeeded" if s.success else ("failed" if deployed or s.error else "pending")
    return [
        {
            "step": 1,
            "kind": "grasp",
            "object": s.object_kind or target,
            "reference": s.object_kind or target,
            "status": status,
            "success": s.success if deployed else None,
            "attempts": len(deployed),
            "updates": s.updates,
            "dmp_only_success": s.dmp_only_success,
            "measured": {},
        }
    ]


def _cm(v: float | None) -> float | None:
    return None if v is None else round(100 * float(v), 2)


def _belief_entry(b: Any) -> dict[str, Any] | None:
    """A belief at a glance, in centimetres: its mean (x, y), spread and effective sample size."""
    if b is None or not b.mean:
        return None
    return {
        "mean_cm": [_cm(v) for v in b.mean[:2]],
        "spread_cm": _cm(b.position_spread),
        "ess": round(float(b.ess), 1),
    }


def attempt_log(s: JobSummary) -> list[dict[str, Any]]:
    """One entry per attempt: how its belief came to be (``mode``), what it said before and (after a
    failed deployment) after the update, the effective sample size after the contact evidence, the
    evidence used (which fingers touched when, seconds from the start), the learning it took and the
    outcome on the robot."""
    log: list[dict[str, Any]] = []
    for a in s.attempts:
        u = a.belief_update
        d = a.deployment
        evidence = None
        if u is not None and u.evidence is not None:
            evidence = {
                "touched": {f: round(t, 3) for f, t in u.evidence.onsets.items() if t is not None},
                "lift_cm": _cm(u.evidence.lift),
            }
        log.append(
            {
                "attempt": a.attempt + 1,
                "mode": a.mode,
                "world": a.world,
                "belief_before": _belief_entry(a.belief),
                "updates": a.updates,
                "robot_executions": a.robot_executions,
                "succeeded_in_simulation": a.succeeded_in_simulation,
                "outcome": None
                if d is None
                else {"success": d.success, "fingers": d.fingers, "lift_cm": _cm(d.lift)},
                "update": None
                if u is None
                else {
                    "mode": u.mode,
                    "evidence": evidence,
                    "ess_after_contacts": None if u.ess_contacts is None else round(u.ess_contacts, 1),
                    "consistent": u.consistent,
                    "predicted_push_cm": _cm(u.predicted_push),
                    "resampled": u.resampled,
                    "reset": u.reset,
                    "belief_after": _belief_entry(u.after),
                },
            }
        )
    return log


def story(report: dict[str, Any]) -> list[str]:
    """The attempts told in words: what each planned from, what happened, what the avatar learned."""
    lines = []
    for e in report.get("attempt_log") or []:
        b = e["belief_before"]
        where = (
            ""
            if b is None
            else f" against its belief (mean {b['mean_cm'][0]:.1f}, {b['mean_cm'][1]:.1f} cm, "
            f"spread {b['spread_cm']:.1f} cm)"
        )
        learned = f"{e['updates']} update(s)" + (
            f", {e['robot_executions']} roll-outs on the robot" if e["robot_executions"] else ""
        )
        out = e["outcome"]
        result = (
            "not deployed"
            if out is None
            else (
                "GRASPED"
                if out["success"]
                else f"failed ({out['fingers']} fingers, lift {out['lift_cm']} cm)"
            )
        )
        lines.append(
            f"  attempt {e['attempt']} ({e['mode']}, {e['world']} world): planned{where} in {learned}; "
            f"{result}"
        )
        u = e["update"]
        if u is None:
            continue
        after = u["belief_after"]
        if u["mode"] == "belief" and u["evidence"] is not None:
            touched = ", ".join(f"{f} at {t:.2f} s" for f, t in u["evidence"]["touched"].items()) or "nothing"
            lines.append(
                f"    learned from it: touched {touched}; {u['consistent']} hypotheses predicted exactly "
                f"that (ESS {u['ess_after_contacts']}), the farm predicted a push of "
                f"{u['predicted_push_cm']} cm"
                + (
                    "; the new look was explained by no hypothesis: belief restarted there"
                    if u["reset"]
                    else ""
                )
            )
        else:
            lines.append(f"    re-planned from a new look only ({u['mode']})")
        if after is not None:
            lines.append(
                f"    belief now: mean {after['mean_cm'][0]:.1f}, {after['mean_cm'][1]:.1f} cm, spread "
                f"{after['spread_cm']:.1f} cm, ESS {after['ess']}"
            )
    return lines


def outage_report(outages: Sequence[Any], relay_stats: dict[str, Any] | None) -> dict[str, Any] | None:
    """What a scenario's outage windows did: samples dropped per direction, the anchors of windows that
    count from a key's first message, and whether they touched traffic at all (``None``: no outage)."""
    if not outages:
        return None
    stats = relay_stats or {}
    dropped = {d: int(stats.get(d, {}).get("dropped_by", {}).get("outage", 0)) for d in ("up", "down")}
    return {
        "windows": [o.model_dump() for o in outages],
        "anchors": stats.get("outage_anchors", {}),
        "dropped": {**dropped, "total": dropped["up"] + dropped["down"]},
        "touched_traffic": dropped["up"] + dropped["down"] > 0,
    }


def summary(report: dict[str, Any]) -> str:
    t = report["timeline"]
    delay = report["one_way_delay_s"]

    def fmt(v: float | None) -> str:
        return "   —   " if v is None else f"{v:7.2f}"

    lines = [
        "",
        f"job {report['job_id']}: {report['status'].upper()}",
        f"  {_moved(report)} moved by {report['shift']} m, perceived {report['uncertainty']} m off; "
        f"{report.get('scene', 'floating')} scene, learner {report['learner']}, seed {report['seed']}",
        f"  DMP alone {'passed' if report['dmp_only_success'] else 'failed'} the check against the prior "
        f"belief; {report['updates']} learning updates, {report['rollouts']} simulated roll-outs, "
        f"{report['attempts']} deployment attempt(s), re-plan mode {report.get('replan_mode')}",
        *story(report),
        *_step_lines(report),
        *_grasp_lines(report),
        f"  one-way delay measured on the link: {'—' if delay is None else f'{delay * 1000:.1f} ms'}",
        "  timeline (s):  sent "
        + fmt(t["demo_sent"])
        + "  at avatar "
        + fmt(t["received_at_avatar"])
        + "  plan ready "
        + fmt(t["plan_ready"])
        + "  deployed "
        + fmt(t["deployed"])
        + "  result at input "
        + fmt(t["result_at_input"]),
    ]
    outage = report.get("outage")
    if outage is not None:
        d = outage["dropped"]
        lines.append(
            f"  outage: {d['total']} samples dropped (up {d['up']}, down {d['down']})"
            + ("" if outage["touched_traffic"] else ": the outage never touched traffic, the run FAILS")
        )
    if report.get("error"):
        lines.append(f"  error: {report['error']}")
    return "\n".join(lines)


def _moved(report: dict[str, Any]) -> str:
    task = report.get("task", "grasp")
    return f"object {report['object']}" if task == "grasp" else f"{task}: its support"


def _grasp_lines(report: dict[str, Any]) -> list[str]:
    cost = report["final_cost"]
    line = f"final cost {cost if cost is None else round(cost, 4)}"
    if report.get("task", "grasp") != "grasp":
        return [f"  {line}"]
    return [f"  fingers {report['fingers']}, lifted {report['lifted']}, {line}"]


def _step_lines(report: dict[str, Any]) -> list[str]:
    steps = report.get("steps") or []
    if report.get("task", "grasp") == "grasp":
        return []
    return [
        f"  step {x['step']}: {x['kind']} {x['object']}"
        + (f" on {x['reference']}" if x["kind"] == "place" else "")
        + f": {x['status']}, {x['attempts']} attempt(s), {x['updates']} update(s)"
        for x in steps
    ]


# ---------------------------------------------------------------------------------------------- CLI
def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="mmt-scenario", description="Run one demonstration through a delay scenario."
    )
    sub = p.add_subparsers(dest="command", required=True)
    sub.add_parser("list", help="the named delay scenarios")
    r = sub.add_parser(
        "run",
        help="run one scenario end to end",
        description="Start the three daemons on free loopback ports (or attach to running ones), submit one "
        "scripted demonstration, follow the job to its result, write a report.",
    )
    r.add_argument("name", help="a named scenario (mmt-scenario list) or a scenario TOML file")
    r.add_argument(
        "--task",
        choices=TASKS.names(),
        default="grasp",
        help="grasp one object (default), place cube1 on the pad, or build the tower of three cubes",
    )
    r.add_argument(
        "--object", choices=OBJECT_KINDS.names(), default="box", help="what to grasp (default box)"
    )
    r.add_argument(
        "--shift",
        nargs=2,
        type=float,
        metavar=("DX", "DY"),
        default=(0.0, 0.0),
        help="metres the object (a task: its support, the pad or the tower's base) moves from its resting "
        "pose during the delay (default 0 0)",
    )
    r.add_argument(
        "--uncertainty",
        type=float,
        default=0.0,
        metavar="M",
        help="metres off the avatar perceives the object (a task: every body), in a direction drawn from "
        "--seed (0 to 0.5)",
    )
    r.add_argument(
        "--scene",
        choices=SCENE_KINDS.names(),
        default=DEFAULT_SCENE,
        help="the avatar's hand, alone or on an arm",
    )
    r.add_argument(
        "--learner",
        choices=LEARNERS.names(),
        default=DEFAULT_LEARNER,
        help=f"the policy-search learner used when the DMP alone would fail (default {DEFAULT_LEARNER})",
    )
    r.add_argument("--seed", type=int, default=0, help="seeds the perception error, learning and the link")
    r.add_argument("--report", type=Path, help="write the JSON report to this file")
    r.add_argument("--workers", type=int, default=2, help="farm worker processes at the avatar")
    r.add_argument("--timeout", type=float, default=DEFAULT_TIMEOUT, help="seconds the job may take")
    r.add_argument(
        "--keep", type=Path, help="keep configs, stores and logs in this folder (relative paths are fine)"
    )
    r.add_argument("--attach", action="store_true", help="use running daemons instead of starting them")
    r.add_argument(
        "--input-url", default="http://127.0.0.1:8460", help="with --attach: the input station's HTTP API"
    )
    r.add_argument(
        "--avatar-url", default="http://127.0.0.1:8470", help="with --attach: the avatar station's HTTP API"
    )
    r.add_argument(
        "--token",
        default=os.environ.get("MMT_TOKEN", ""),
        help="with --attach: the input station's bearer token (or MMT_TOKEN; a station without a "
        "configured token prints the one it generated and writes it to <state folder>/input-http.token)",
    )
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.command == "list":
        for name in scenario_names():
            s = load_scenario(name)
            print(f"{name:18s} {s.one_way_delay * 1000:8.1f} ms  {s.description}")
        return 0
    try:
        load_scenario(args.name)
    except Exception as exc:
        print(f"mmt-scenario: {exc}", file=sys.stderr)
        return 2
    if not 0.0 <= args.uncertainty <= 0.5:
        print("mmt-scenario: --uncertainty must be between 0 and 0.5 m", file=sys.stderr)
        return 2
    if args.task != "grasp" and args.scene != "floating":
        print("mmt-scenario: tasks of several steps run in the floating scene only", file=sys.stderr)
        return 2
    opts = RunOptions(
        scenario=args.name,
        object=args.object,
        task=args.task,
        shift=(float(args.shift[0]), float(args.shift[1])),
        uncertainty=args.uncertainty,
        scene=args.scene,
        learner=args.learner,
        seed=args.seed,
        workers=args.workers,
        report=args.report,
        timeout=args.timeout,
        keep=args.keep,
        attach=args.attach,
        input_url=args.input_url,
        avatar_url=args.avatar_url,
        token=args.token,
    )
    try:
        report = run_scenario(opts)
    except ScenarioError as exc:
        print(f"mmt-scenario: {exc}", file=sys.stderr)
        return 1
    return exit_code(report)


def exit_code(report: dict[str, Any]) -> int:
    """0 for a run that succeeded and whose faults (outages) touched traffic, else 1 (said on stderr)."""
    outage = report.get("outage")
    if outage is not None and not outage["touched_traffic"]:
        print(
            "mmt-scenario: the scenario's outage dropped no sample: its fault was not tested", file=sys.stderr
        )
        return 1
    return 0 if report["status"] == "succeeded" else 1
