"""A complete operator station for an mmt avatar, using only zenoh, msgpack and numpy.

Written from docs/wire.md alone (no mmt imports): it is what an outside team would write. It

1. opens a Zenoh session (listening on the operator site's endpoint, where the relay connects, or
   connecting straight to the avatar's), subscribes to everything the avatar says (``mmt/down/**``) and
   beats on ``mmt/up/heartbeat/<site>``;
2. waits for a WorldState to learn where the avatar perceives the object (or uses its default pose);
3. demonstrates a top grasp in numpy (a minimum-jerk reach from the hand's start pose to 10 cm above the
   grasp goal, then straight down), fits the DMP weights by least squares and builds a JobRequest;
4. keeps custody: re-sends the same bytes with exponential backoff until a JobAck (or any status) arrives;
5. keeps the highest-seq JobStatus, prints each new one;
6. receives the JobResult and answers every copy with a ResultAck, then waits a little (a re-sent result
   is acknowledged again) and exits.

It prints one JSON line per event on stdout (``sent``, ``ack``, ``status``, ``result``, ``result_ack``,
``done``), so a test or a person can follow it. Exit code 0 when the job's result arrived and was
acknowledged, 1 on a timeout.

    python examples/third_party_station.py --listen tcp/127.0.0.1:7461 --object box
    python examples/third_party_station.py --connect tcp/127.0.0.1:7471 --max-updates 0

Docs it needed (docs/wire.md): The link, Keys, Encoding and Arrays, Versions, the JobRequest, DmpSpec,
TaskSettings, JobAck, JobStatus, JobResult, ResultAck, WorldState and Heartbeat tables, Custody, The DMP
(phase, basis, fit), The scene (the hand's start pose, the top-grasp goal, the box's rest height).
"""

from __future__ import annotations

import argparse
import json
import math
import queue
import struct
import sys
import time
import uuid
from typing import Any

import msgpack
import numpy as np
import zenoh

# ---------------------------------------------------------------------------------------------- the contract
SCHEMA_VERSION = 2
SCHEMA_MINOR = 1
HAND_START = np.array([-0.25, -0.15, 0.30, 0.0, 0.0, 0.0])  # docs/wire.md#the-scene
TOOL_POINT_HEIGHT = 0.022  # the tool point's height above the table in a top grasp
DEFAULT_POSES = {  # where the scene puts each object (docs/wire.md#the-scene)
    "box": np.array([0.0, 0.0, 0.035, 0.0, 0.0, 0.0]),
    "cylinder": np.array([0.0, 0.30, 0.05, 0.0, 0.0, 0.0]),
    "cube1": np.array([0.30, 0.0, 0.025, 0.0, 0.0, 0.0]),
}
KIND = {"box": "box", "cylinder": "cylinder", "cube1": "cube"}
FINAL = {"succeeded", "failed", "rejected", "cancelled"}


def pack_array(a: Any) -> msgpack.ExtType:
    """A numpy array as msgpack extension type 1 (docs/wire.md#arrays)."""
    a = np.ascontiguousarray(a, dtype="<f8")
    return msgpack.ExtType(1, struct.pack(f"<BB{a.ndim}I", 0, a.ndim, *a.shape) + a.tobytes())


def unpack_array(code: int, data: bytes) -> Any:
    if code != 1:
        return msgpack.ExtType(code, data)
    dtype = {0: "<f8", 1: "<f4", 2: "<i8", 3: "<i4", 4: "u1"}[data[0]]
    ndim = data[1]
    shape = struct.unpack_from(f"<{ndim}I", data, 2)
    return np.frombuffer(data, dtype=dtype, offset=2 + 4 * ndim).reshape(shape).astype(float)


def encode(message: dict[str, Any]) -> bytes:
    return msgpack.packb(message, use_bin_type=True)


def decode(payload: bytes) -> dict[str, Any] | None:
    try:
        message = msgpack.unpackb(payload, raw=False, ext_hook=unpack_array)
    except Exception:
        return None
    return message if isinstance(message, dict) else None


def header(kind: str) -> dict[str, Any]:
    return {"schema_version": SCHEMA_VERSION, "schema_minor": SCHEMA_MINOR, "type": kind}


# ---------------------------------------------------------------------------------------------- the DMP
ALPHA, BETA, S_END = 25.0, 25.0 / 4.0, 0.01


def min_jerk(s: np.ndarray) -> np.ndarray:
    return 10 * s**3 - 15 * s**4 + 6 * s**5


def demonstration(start: np.ndarray, goal: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """A reach: 1.5 s to 10 cm above the goal, 0.5 s straight down (docs/wire.md#the-dmp)."""
    above = goal.copy()
    above[2] += 0.10
    parts = []
    for a, b, seconds in ((start, above, 1.5), (above, goal, 0.5)):
        n = round(seconds / dt)
        s = np.arange(1, n + 1) / n
        parts.append(a[None, :] + min_jerk(s)[:, None] * (b - a)[None, :])
    poses = np.concatenate([start[None, :], *parts])
    return np.arange(len(poses)) * dt, poses


def fit_weights(times: np.ndarray, poses: np.ndarray, n_basis: int) -> np.ndarray:
    """The (6, K) weights whose DMP reproduces ``poses`` (least squares with a small ridge)."""
    tau = float(times[-1])
    dt = float(times[1] - times[0])
    yd = np.gradient(poses, dt, axis=0, edge_order=2)
    ydd = np.gradient(yd, dt, axis=0, edge_order=2)
    goal = poses[-1]
    f_target = tau**2 * ydd - ALPHA * (BETA * (goal - poses) - tau * yd)
    alpha_s = -math.log(S_END)
    c = np.exp(-alpha_s * np.linspace(0.0, 1.0, n_basis))
    dc = np.abs(np.diff(c))
    h = 4.0 * math.log(2.0) / np.append(dc, dc[-1]) ** 2
    s = np.exp(-alpha_s * times / tau)[:, None]
    psi = np.exp(-h * (s - c) ** 2)
    g = s * psi / psi.sum(axis=1, keepdims=True)
    gram = g.T @ g
    ridge = 1e-8 * float(np.mean(np.diag(gram)))
    return np.linalg.solve(gram + ridge * np.eye(n_basis), g.T @ f_target).T


def job_request(job_id: str, obj: str, pose: np.ndarray, args: argparse.Namespace) -> dict[str, Any]:
    goal = np.array([pose[0], pose[1], TOOL_POINT_HEIGHT, 0.0, 0.0, pose[5]])
    dt = 0.01
    times, poses = demonstration(HAND_START, goal, dt)
    weights = fit_weights(times, poses, args.basis)
    return {
        **header("JobRequest"),
        "job_id": job_id,
        "created_at": time.time(),
        "dmp": {
            "weights": pack_array(weights),
            "start": pack_array(poses[0]),
            "goal": pack_array(poses[-1]),
            "duration": float(times[-1]),
            "dt": dt,
            "demo_amplitude": pack_array(poses[-1] - poses[0]),
        },
        "object_kind": KIND[obj],
        "object_name": obj,
        "object_pose": pack_array(pose),
        "task": {"max_updates": args.max_updates, "max_attempts": args.max_attempts, "seed": 0},
    }


# ---------------------------------------------------------------------------------------------- the station
class Station:
    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args
        self.inbox: queue.Queue[tuple[str, bytes]] = queue.Queue()
        config = zenoh.Config()
        config.insert_json5("mode", json.dumps("peer"))
        config.insert_json5("listen/endpoints", json.dumps(args.listen))
        config.insert_json5("connect/endpoints", json.dumps(args.connect))
        config.insert_json5("scouting/multicast/enabled", "false")
        self.session = zenoh.open(config)
        # Zenoh calls back on its own threads: only queue there, handle in the main loop.
        self.sub = self.session.declare_subscriber(
            "mmt/down/**", lambda sample: self.inbox.put((str(sample.key_expr), sample.payload.to_bytes()))
        )
        self.beat_seq = 0
        self.last_beat_heard: int | None = None

    def put(self, key: str, message: dict[str, Any] | bytes) -> None:
        data = message if isinstance(message, bytes) else encode(message)
        kind = message["type"] if isinstance(message, dict) else "JobRequest"
        self.session.put(key, data, encoding=zenoh.Encoding(f"application/msgpack;{kind}"))

    def heartbeat(self) -> None:
        self.beat_seq += 1
        self.put(
            f"mmt/up/heartbeat/{self.args.site}",
            {
                **header("Heartbeat"),
                "sender": self.args.site,
                "seq": self.beat_seq,
                "sent_at": time.time(),
                "expected_delay": self.args.delay,
                "last_seen": self.last_beat_heard,
            },
        )

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


def say(event: str, **fields: Any) -> None:
    print(json.dumps({"event": event, "t": round(time.time(), 3), **fields}), flush=True)


def run(args: argparse.Namespace) -> int:
    station = Station(args)
    delay = args.delay
    beat_every = min(max(0.5, delay / 2.0), 30.0)
    first_wait = max(0.25, 4.0 * delay + 0.5)
    cap = min(300.0, 64.0 * first_wait)
    job_id = str(uuid.uuid4())
    deadline = time.monotonic() + args.timeout
    world: dict[str, Any] = {}
    payload: bytes | None = None
    copies = 0
    next_send = next_beat = time.monotonic()
    wait = first_wait
    acked = False
    best_seq = 0
    result: dict[str, Any] | None = None
    result_acks = 0
    done_at: float | None = None
    world_deadline = time.monotonic() + args.world_wait
    try:
        while time.monotonic() < deadline:
            now = time.monotonic()
            if now >= next_beat:
                station.heartbeat()
                next_beat = now + beat_every
            if payload is None and (args.object in world or now >= world_deadline):
                pose = np.asarray(world.get(args.object, DEFAULT_POSES[args.object]), dtype=float)
                payload = encode(job_request(job_id, args.object, pose, args))
                say("job", job_id=job_id, object=args.object, pose=pose.round(4).tolist(), bytes=len(payload))
            if payload is not None and not acked and now >= next_send:
                station.put(f"mmt/up/jobs/{job_id}", payload)  # the same bytes every time
                copies += 1
                say("sent", job_id=job_id, copy=copies)
                next_send = now + wait
                wait = min(wait * 2.0, cap)
            if done_at is not None and now >= done_at:
                say("done", job_id=job_id, state=result["state"] if result else None, copies=copies)
                return 0
            try:
                _key, data = station.inbox.get(timeout=0.05)
            except queue.Empty:
                continue
            message = decode(data)
            if message is None or message.get("schema_version") not in (1, 2):
                continue  # not a message of a major we read
            kind = message.get("type")
            if kind == "WorldState":
                world = {k: v for k, v in message.get("objects", {}).items() if isinstance(v, np.ndarray)}
            elif kind == "Heartbeat":
                station.last_beat_heard = message.get("seq")
            elif message.get("job_id") != job_id:
                continue  # someone else's job
            elif kind == "JobAck":
                if not acked:
                    say("ack", job_id=job_id, duplicate=message.get("duplicate", False), after_copies=copies)
                acked = True
            elif kind in ("JobStatus", "JobResult"):
                acked = True  # a status implies custody: the ack may have been lost
                seq = message.get("seq", 0)
                if kind == "JobStatus" and seq > best_seq:
                    best_seq = seq
                    say("status", seq=seq, state=message.get("state"), reason=message.get("reason"))
                if kind == "JobResult":
                    if result is None:
                        result = message
                        dmp = message.get("dmp")
                        say(
                            "result",
                            seq=seq,
                            state=message.get("state"),
                            success=message.get("success"),
                            error=message.get("error"),
                            reason=message.get("reason"),
                            dmp_goal=None if not dmp else np.asarray(dmp["goal"]).round(4).tolist(),
                        )
                        done_at = time.monotonic() + args.linger
                    station.put(
                        f"mmt/up/acks/{job_id}",
                        {**header("ResultAck"), "job_id": job_id, "sent_at": time.time()},
                    )
                    result_acks += 1
                    say("result_ack", job_id=job_id, n=result_acks)
        say("timeout", job_id=job_id, copies=copies, acked=acked, best_seq=best_seq)
        return 1
    finally:
        station.close()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="a third-party operator station for an mmt avatar")
    parser.add_argument("--listen", action="append", default=[], help="Zenoh endpoint to listen on")
    parser.add_argument("--connect", action="append", default=[], help="Zenoh endpoint to connect to")
    parser.add_argument("--site", default="thirdparty")
    parser.add_argument("--object", default="box", choices=sorted(DEFAULT_POSES))
    parser.add_argument("--delay", type=float, default=0.01, help="expected one-way delay of the link, s")
    parser.add_argument("--basis", type=int, default=30, help="basis functions per dimension (1-500)")
    parser.add_argument("--max-updates", type=int, default=3)
    parser.add_argument("--max-attempts", type=int, default=1)
    parser.add_argument("--world-wait", type=float, default=10.0, help="s to wait for a WorldState")
    parser.add_argument("--linger", type=float, default=2.0, help="s to stay after the result")
    parser.add_argument("--timeout", type=float, default=600.0)
    args = parser.parse_args(argv)
    if not args.listen and not args.connect:
        parser.error("give --listen or --connect")
    return run(args)


if __name__ == "__main__":
    sys.exit(main())
