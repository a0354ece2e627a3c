"""The haptic device's local Zenoh protocol, a client for it, and a replay driver.

A haptic device (or its driver process) joins the operator site's Zenoh domain (it connects to the input
station's listen endpoint) and speaks three local keys. They are under ``mmt/input/`` and never cross the
link; they are high-rate and private to the site, so they use a fixed binary layout instead of the wire
contract's msgpack messages (:mod:`common.messages`).

``mmt/input/device/pose`` — device → station, up to 1 kHz: :class:`DevicePose`, 72 bytes little-endian::

    offset size  field
      0     2    magic  b"MP"
      2     1    version (1)
      3     1    flags (reserved, 0)
      4     4    seq    u32, +1 per sample (the station answers with the same seq)
      8     8    stamp  f64, the device's monotonic clock in seconds (the recording's time axis)
     16    48    pose   6 × f64: tool point x, y, z (m, table frame) and roll, pitch, yaw (rad)
     64     8    grip   f64, hand closure command in [0, 1] (0 open)

``mmt/input/device/force`` — station → device, one per pose processed: :class:`ForceFeedback`, 124 bytes::

      0     2    magic  b"MF"
      2     1    version (1)
      3     1    flags  bit 0: in contact; bit 1: recording; bit 2: the hand is closed on an object
      4     4    seq    u32, the seq of the pose this answers
      8     8    stamp  f64, that pose's stamp (so the device measures its own round trip)
     16    24    force  3 × f64, newtons, table frame: what the device should render
     40    24    normal 3 × f64, unit contact normal (out of the surface), zeros when free
     64     8    depth  f64, how far the device is inside the surface (m)
     72    24    proxy  3 × f64, the god-object's tool point (where the virtual hand is)
     96     8    latency f64, seconds from the pose's arrival at the haptic loop to this answer's send
    104     1    fingers u8, bit i: finger ``common.scene.FINGERS[i]`` touches an object while the hand closes
    105    19    reserved (zeros)

(``fingers`` took the first of what were 20 reserved zero bytes: an older answer reads as no finger.)

The station's haptic loop processes the *latest* pose: when poses arrive faster than it renders, older
ones are skipped (their seq gets no answer). A device renders the newest force it has.

``mmt/input/device/record`` — a Zenoh query (``session.get``) whose payload is a msgpack map, answered by
one reply, also a msgpack map (:class:`RecordCommand`, :class:`RecordReply`):

- ``{"action": "start", "object": "box", "rate": 100.0, "task": {...}}`` starts recording the virtual
  hand's pose and the grip at ``rate`` Hz (default: the station's ``device.record_rate``); ``task`` holds
  optional :class:`common.messages.TaskSettings` fields for the job;
- ``{"action": "stop", "last_seq": N}`` stops after the pose with seq ``N`` has been rendered, turns the
  recording into a demonstration and submits it as a job; the reply carries ``job_id``;
- ``{"action": "cancel"}`` drops the recording; ``{"action": "status"}`` only reports.

The reply is ``{"ok", "recording", "samples", "duration_s", "object", "job_id", "error"}``.

Two more keys are the station's own, between its processes (the haptic loop may run in a process of its
own, :mod:`input_station.haptic_process`): ``mmt/input/device/scene`` (station → loop, msgpack
``{"seq", "stamp", "objects": {name: [6 floats]}}``: where the haptic scene's objects are) and
``mmt/input/device/loop`` (loop → station, msgpack, once a second: the loop's own counters and the
breakdown of its latency).

The replay driver plays a demonstration file (CSV or NPZ, :mod:`input_station.demo_files`) or the scripted
operator through the stream in real time, optionally recording it into a job::

    python -m input_station.device replay FILE [--connect tcp/127.0.0.1:7461] [--rate HZ] [--record OBJECT]
    python -m input_station.device replay --scripted box --record box
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import struct
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import msgpack
import numpy as np
import zenoh
from numpy.typing import ArrayLike, NDArray

from common import keys
from common.scripted_operator import Demonstration
from common.vocabulary import LEARNERS
from common.zenoh_config import INPUT_ENDPOINT, ZenohSettings, open_session, wait_matching

Array = NDArray[np.float64]

POSE_KEY: Final = keys.DEVICE_POSE
FORCE_KEY: Final = keys.FORCE_FEEDBACK
RECORD_KEY: Final = keys.local("input", "device", "record")
SCENE_KEY: Final = keys.local("input", "device", "scene")
LOOP_KEY: Final = keys.local("input", "device", "loop")
VERSION: Final = 1

_POSE = struct.Struct("<2sBBId6dd")
_FORCE = struct.Struct("<2sBBId3d3dd3ddB19x")
POSE_SIZE: Final = _POSE.size
FORCE_SIZE: Final = _FORCE.size
FLAG_CONTACT: Final = 1
FLAG_RECORDING: Final = 2
FLAG_GRASPING: Final = 4
RECORD_ACTIONS: Final = ("start", "stop", "cancel", "status")


class DeviceProtocolError(ValueError):
    """A device message that is not ours (wrong size, magic or version, non-finite numbers)."""


# ---------------------------------------------------------------------------------------------- messages
@dataclass(frozen=True)
class DevicePose:
    """One sample of the device: the tool point's 6-D pose and the grip command at ``stamp``."""

    seq: int
    stamp: float
    pose: Array
    grip: float

    def encode(self) -> bytes:
        return encode_pose(self.seq, self.stamp, self.pose, self.grip)


def encode_pose(seq: int, stamp: float, pose: ArrayLike, grip: float) -> bytes:
    """The 72-byte pose sample (the hot path of a device driver: no validation beyond struct's own)."""
    p = np.asarray(pose, dtype=float)
    return _POSE.pack(b"MP", VERSION, 0, seq & 0xFFFFFFFF, stamp, *p[:6], grip)


def decode_pose(data: bytes) -> DevicePose:
    """Parse a pose sample; :class:`DeviceProtocolError` if it is not one."""
    if len(data) != POSE_SIZE:
        raise DeviceProtocolError(f"a pose sample is {POSE_SIZE} bytes, got {len(data)}")
    magic, version, _flags, seq, stamp, *rest = _POSE.unpack(data)
    if magic != b"MP" or version != VERSION:
        raise DeviceProtocolError(f"not a version-{VERSION} pose sample (magic {magic!r}, version {version})")
    values = np.array(rest, dtype=float)
    if not (math.isfinite(stamp) and np.all(np.isfinite(values))):
        raise DeviceProtocolError("pose sample has non-finite numbers")
    return DevicePose(seq=seq, stamp=stamp, pose=values[:6], grip=float(np.clip(values[6], 0.0, 1.0)))


@dataclass(frozen=True)
class ForceFeedback:
    """The station's answer to one pose: the force to render and the contact it comes from."""

    seq: int
    stamp: float
    force: Array
    normal: Array
    depth: float
    proxy: Array
    latency: float
    flags: int = 0
    fingers: int = 0
    """Bit ``i`` set: finger ``common.scene.FINGERS[i]`` touches an object while the hand closes."""

    @property
    def contact(self) -> bool:
        return bool(self.flags & FLAG_CONTACT)

    @property
    def recording(self) -> bool:
        return bool(self.flags & FLAG_RECORDING)

    @property
    def grasping(self) -> bool:
        return bool(self.flags & FLAG_GRASPING)

    def encode(self) -> bytes:
        return encode_force(
            self.seq,
            self.stamp,
            self.force,
            self.normal,
            self.depth,
            self.proxy,
            self.latency,
            self.flags,
            self.fingers,
        )


def encode_force(
    seq: int,
    stamp: float,
    force: ArrayLike,
    normal: ArrayLike,
    depth: float,
    proxy: ArrayLike,
    latency: float,
    flags: int = 0,
    fingers: int = 0,
) -> bytes:
    """The 124-byte force answer."""
    f, n, p = (np.asarray(v, dtype=float) for v in (force, normal, proxy))
    return _FORCE.pack(
        b"MF",
        VERSION,
        flags & 0xFF,
        seq & 0xFFFFFFFF,
        stamp,
        *f[:3],
        *n[:3],
        depth,
        *p[:3],
        latency,
        fingers & 0xFF,
    )


def decode_force(data: bytes) -> ForceFeedback:
    if len(data) != FORCE_SIZE:
        raise DeviceProtocolError(f"a force answer is {FORCE_SIZE} bytes, got {len(data)}")
    magic, version, flags, seq, stamp, *rest = _FORCE.unpack(data)
    if magic != b"MF" or version != VERSION:
        raise DeviceProtocolError(
            f"not a version-{VERSION} force answer (magic {magic!r}, version {version})"
        )
    fingers = int(rest.pop())
    v = np.array(rest, dtype=float)
    return ForceFeedback(
        seq=seq,
        stamp=stamp,
        force=v[0:3],
        normal=v[3:6],
        depth=float(v[6]),
        proxy=v[7:10],
        latency=float(v[10]),
        flags=flags,
        fingers=fingers,
    )


@dataclass(frozen=True)
class RecordCommand:
    """A record command (the payload of a query on :data:`RECORD_KEY`)."""

    action: str
    object: str = "box"
    rate: float | None = None
    last_seq: int | None = None
    task: Mapping[str, Any] | None = None

    def encode(self) -> bytes:
        body: dict[str, Any] = {"action": self.action, "object": self.object}
        if self.rate is not None:
            body["rate"] = float(self.rate)
        if self.last_seq is not None:
            body["last_seq"] = int(self.last_seq)
        if self.task:
            body["task"] = dict(self.task)
        return msgpack.packb(body)

    @classmethod
    def decode(cls, data: bytes) -> RecordCommand:
        try:
            body = msgpack.unpackb(data, raw=False) if data else {}
        except (ValueError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError) as exc:
            raise DeviceProtocolError(f"record command is not msgpack: {exc}") from None
        if not isinstance(body, dict):
            raise DeviceProtocolError("record command must be a msgpack map")
        action = body.get("action", "status")
        if action not in RECORD_ACTIONS:
            raise DeviceProtocolError(f"record action must be one of {RECORD_ACTIONS}, got {action!r}")
        rate, last_seq, task = body.get("rate"), body.get("last_seq"), body.get("task")
        obj = body.get("object", "box")
        if not isinstance(obj, str):
            raise DeviceProtocolError("record object must be a string")
        if rate is not None and not (isinstance(rate, int | float) and math.isfinite(rate)):
            raise DeviceProtocolError(f"record rate must be a number, got {rate!r}")
        if last_seq is not None and not isinstance(last_seq, int):
            raise DeviceProtocolError(f"last_seq must be an integer, got {last_seq!r}")
        if task is not None and not isinstance(task, dict):
            raise DeviceProtocolError("task must be a map of TaskSettings fields")
        return cls(action=action, object=obj, rate=rate, last_seq=last_seq, task=task)


@dataclass(frozen=True)
class RecordReply:
    """The station's answer to a record command."""

    ok: bool
    recording: bool
    samples: int = 0
    duration_s: float = 0.0
    object: str | None = None
    job_id: str | None = None
    error: str | None = None

    def encode(self) -> bytes:
        return msgpack.packb(self.__dict__)

    @classmethod
    def decode(cls, data: bytes) -> RecordReply:
        body = msgpack.unpackb(data, raw=False)
        return cls(
            ok=bool(body.get("ok")),
            recording=bool(body.get("recording")),
            samples=int(body.get("samples") or 0),
            duration_s=float(body.get("duration_s") or 0.0),
            object=body.get("object"),
            job_id=body.get("job_id"),
            error=body.get("error"),
        )


# ---------------------------------------------------------------------------------------------- client
@dataclass
class ForceLog:
    """What a device client heard back: round trips (pose sent → force received) and the forces."""

    round_trips: list[float] = field(default_factory=list)
    station_latencies: list[float] = field(default_factory=list)
    max_force: float = 0.0
    contacts: int = 0
    last: ForceFeedback | None = None

    @property
    def count(self) -> int:
        return len(self.round_trips)


class DeviceClient:
    """A device's side of the protocol: publish poses, hear forces, send record commands.

    The force subscription's callback only decodes and appends (no rendering happens here); a device
    that renders forces reads :attr:`latest`.
    """

    def __init__(
        self,
        session: zenoh.Session,
        *,
        clock: Any = time.monotonic,
        own_session: bool = False,
    ) -> None:
        self.session = session
        self.clock = clock
        self._own = own_session
        self._lock = threading.Lock()
        self._sent: dict[int, float] = {}
        self.log = ForceLog()
        self._heard = threading.Event()
        self._sub = session.declare_subscriber(FORCE_KEY, self._on_force)
        self._pub = session.declare_publisher(
            POSE_KEY,
            congestion_control=zenoh.CongestionControl.DROP,
            priority=zenoh.Priority.REAL_TIME,
            express=True,
        )
        self.seq = 0

    @classmethod
    def connect(cls, endpoint: str = INPUT_ENDPOINT) -> DeviceClient:
        """A client with its own peer session connected to the input station's endpoint."""
        session = open_session(ZenohSettings(mode="peer", connect=[endpoint]))
        return cls(session, own_session=True)

    @property
    def latest(self) -> ForceFeedback | None:
        with self._lock:
            return self.log.last

    def _on_force(self, sample: zenoh.Sample) -> None:
        now = self.clock()
        try:
            fb = decode_force(sample.payload.to_bytes())
        except DeviceProtocolError:
            return
        with self._lock:
            sent = self._sent.pop(fb.seq, None)
            if sent is not None:
                self.log.round_trips.append(now - sent)
                self.log.station_latencies.append(fb.latency)
            self.log.last = fb
            self.log.max_force = max(self.log.max_force, float(np.linalg.norm(fb.force)))
            self.log.contacts += int(fb.contact)
            if len(self._sent) > 10_000:  # answers skipped by the station: forget the oldest
                for k in sorted(self._sent)[:5000]:
                    del self._sent[k]
        self._heard.set()

    def send(self, pose: ArrayLike, grip: float, stamp: float | None = None) -> int:
        """Publish one pose sample now; returns its seq."""
        self.seq += 1
        now = self.clock()
        with self._lock:
            self._sent[self.seq] = now
        self._pub.put(encode_pose(self.seq, now if stamp is None else stamp, pose, grip))
        return self.seq

    def wait_ready(self, pose: ArrayLike, grip: float = 0.0, timeout: float = 60.0) -> None:
        """Send ``pose`` every 20 ms until the station answers (its subscriber and publisher are both
        known then, and its haptic loop, which may be a process still starting, runs); :class:`TimeoutError`
        if it never does."""
        if not wait_matching(self._pub, timeout):
            raise TimeoutError("no input station subscribes to the device pose key")
        deadline = time.monotonic() + timeout
        self._heard.clear()
        while time.monotonic() < deadline:
            self.send(pose, grip)
            if self._heard.wait(0.02):
                return
        raise TimeoutError("the input station does not answer device poses")

    def reset_log(self) -> None:
        with self._lock:
            self.log = ForceLog()
            self._sent.clear()

    def record(self, command: RecordCommand, timeout: float = 20.0) -> RecordReply:
        """Send a record command and return the station's reply (retried while no station answers)."""
        deadline = time.monotonic() + timeout
        while True:
            for reply in self.session.get(RECORD_KEY, payload=command.encode(), timeout=timeout):
                if reply.ok is not None:
                    return RecordReply.decode(reply.ok.payload.to_bytes())
                raise RuntimeError(f"the station refused the record command: {reply.err}")
            if time.monotonic() > deadline:
                raise TimeoutError("no input station answers record commands")
            time.sleep(0.1)

    def close(self) -> None:
        for item in (self._sub, self._pub):
            with contextlib.suppress(Exception):  # best effort
                item.undeclare()
        if self._own:
            self.session.close()

    def __enter__(self) -> DeviceClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ---------------------------------------------------------------------------------------------- replay
@dataclass(frozen=True)
class ReplayReport:
    """How a replay went: poses sent, answers heard, timing, and the job if it was recorded."""

    sent: int
    late: int
    answered: int
    duration_s: float
    rate_hz: float
    round_trip_p50_ms: float | None
    round_trip_p99_ms: float | None
    max_force: float
    contacts: int
    record: RecordReply | None = None

    def as_dict(self) -> dict[str, Any]:
        out = dict(self.__dict__)
        out["record"] = None if self.record is None else self.record.__dict__
        return out


def resample_demo(demo: Demonstration, rate: float) -> Demonstration:
    """``demo`` sampled at ``rate`` Hz (linear interpolation; angles unwrapped first)."""
    t = demo.times - demo.times[0]
    n = math.floor(t[-1] * rate + 1e-9) + 1
    grid = np.arange(n) / rate
    poses = np.array(demo.poses, dtype=float)
    poses[:, 3:6] = np.unwrap(poses[:, 3:6], axis=0)
    out = np.column_stack([np.interp(grid, t, poses[:, k]) for k in range(6)])
    grip = np.clip(np.interp(grid, t, demo.grip), 0.0, 1.0)
    return Demonstration(times=grid, poses=out, grip=grip)


def replay(
    client: DeviceClient,
    demo: Demonstration,
    *,
    rate: float | None = None,
    record: str | None = None,
    record_rate: float | None = None,
    task: Mapping[str, Any] | None = None,
    speed: float = 1.0,
) -> ReplayReport:
    """Play ``demo`` through the device stream in real time (``speed`` × real time).

    ``rate`` resamples it first (a 100 Hz file played as a 1 kHz device); ``record`` names the object: the
    replay is then wrapped in record start/stop and the stop's reply (with the job id) is in the report.
    Sample ``i`` is sent at ``t0 + times[i] / speed`` on the monotonic clock. When the sender wakes late,
    it sends the newest sample that is due and skips the ones it superseded (counted in ``late``), as a
    device reporting where it is now would: no bursts of stale poses.
    """
    if rate is not None:
        demo = resample_demo(demo, rate)
    if not (math.isfinite(speed) and speed > 0):
        raise ValueError(f"speed must be positive, got {speed!r}")
    client.wait_ready(demo.poses[0], float(demo.grip[0]))
    client.reset_log()
    if record is not None:
        started = client.record(RecordCommand("start", object=record, rate=record_rate, task=task))
        if not started.ok:
            raise RuntimeError(f"the station would not start recording: {started.error}")
    times = (demo.times - demo.times[0]) / speed
    t0 = time.monotonic() + 0.005
    last, sent, i, n = 0, 0, 0, times.shape[0]
    while i < n:
        wait = t0 + times[i] - time.monotonic()
        if wait > 0:
            time.sleep(wait)
        # A device sends where it is now: samples already superseded when this one is late are skipped.
        i = max(i, int(np.searchsorted(times, time.monotonic() - t0, side="right")) - 1)
        last = client.send(demo.poses[i], float(demo.grip[i]))
        sent += 1
        i += 1
    duration = time.monotonic() - t0
    stop = None
    if record is not None:
        stop = client.record(RecordCommand("stop", object=record, last_seq=last))
    time.sleep(0.05)  # the last answers
    with client._lock:
        rt = np.array(client.log.round_trips)
        log = client.log
        answered, max_force, contacts = log.count, log.max_force, log.contacts
    return ReplayReport(
        sent=sent,
        late=n - sent,
        answered=answered,
        duration_s=duration,
        rate_hz=sent / duration if duration > 0 else 0.0,
        round_trip_p50_ms=float(np.percentile(rt, 50) * 1e3) if rt.size else None,
        round_trip_p99_ms=float(np.percentile(rt, 99) * 1e3) if rt.size else None,
        max_force=max_force,
        contacts=contacts,
        record=stop,
    )


def load_demo(path: Path) -> Demonstration:
    """A CSV or NPZ demonstration file (by its suffix; CSV unless it ends in ``.npz``)."""
    from input_station.demo_files import parse_csv, parse_npz

    data = path.read_bytes()
    return parse_npz(data) if path.suffix.lower() == ".npz" else parse_csv(data)


# ---------------------------------------------------------------------------------------------- CLI
def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m input_station.device", description="Haptic device stream tools (local Zenoh keys)."
    )
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("replay", help="play a demonstration file or the scripted operator as the device")
    src = r.add_mutually_exclusive_group(required=True)
    src.add_argument("file", nargs="?", type=Path, help="a CSV or NPZ demonstration file")
    src.add_argument("--scripted", metavar="OBJECT", help="the scripted operator's demonstration of OBJECT")
    r.add_argument("--connect", default=INPUT_ENDPOINT, help="the input station's Zenoh endpoint")
    r.add_argument("--rate", type=float, help="resample to this many poses per second (default: as given)")
    r.add_argument("--record", metavar="OBJECT", help="record the replay and submit it as a job for OBJECT")
    r.add_argument("--record-rate", type=float, help="recording rate in Hz (default: the station's)")
    r.add_argument("--learner", choices=LEARNERS.names(), help="the job's learner")
    r.add_argument("--speed", type=float, default=1.0, help="playback speed (1 = real time)")
    r.add_argument("--json", action="store_true", help="print the report as JSON")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.scripted is not None:
        from common.scripted_operator import scripted_demo

        demo = scripted_demo(args.scripted, rate=args.rate or 1000.0)
    else:
        try:
            demo = load_demo(args.file)
        except (OSError, ValueError) as exc:
            print(f"replay: {exc}", file=sys.stderr)
            return 2
    task = {"learner": args.learner} if args.learner else None
    with DeviceClient.connect(args.connect) as client:
        try:
            report = replay(
                client,
                demo,
                rate=args.rate,
                record=args.record,
                record_rate=args.record_rate,
                task=task,
                speed=args.speed,
            )
        except (TimeoutError, RuntimeError) as exc:
            print(f"replay: {exc}", file=sys.stderr)
            return 1
    if args.json:
        print(json.dumps(report.as_dict()))
    else:
        rt = report.round_trip_p50_ms
        print(
            f"sent {report.sent} poses in {report.duration_s:.2f} s ({report.rate_hz:.0f} Hz); "
            f"{report.answered} answered, round trip p50 "
            f"{'—' if rt is None else f'{rt:.3f}'} ms; max force {report.max_force:.2f} N"
        )
        if report.record is not None:
            rec = report.record
            print(f"recorded {rec.samples} samples: job {rec.job_id}" if rec.ok else f"no job: {rec.error}")
    return 0 if report.record is None or report.record.ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
