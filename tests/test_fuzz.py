"""Bad input never crashes anything: property-based fuzz of the codec, the avatar's intake and uplink
handler, and the input station's downlink handler (hypothesis, derandomized: every run feeds the same
inputs).

What is fed, family by family (each a strategy below):

- ``bytes``: random bytes, msgpack headers that claim huge lengths, nests thousands deep;
- ``byte_mutations``: a valid message of every type, truncated, bit-flipped, with bytes overwritten,
  inserted or deleted, or followed by trailing bytes;
- ``structures``: a valid message of every type changed at the msgpack level, at any depth (array elements
  too): a field replaced by a value of a wrong type, by NaN or an infinity, by a huge or mis-shaped array or a
  deep nest; fields removed; unknown fields added; wrong schema versions; other or unknown ``type`` tags;
- ``intake`` and ``handler``: uplink samples, a random key (good, wrong-kind, non-canonical and random job
  ids, random text) with a payload from any family above, or a valid message whose job id (or site) is not
  its key's;
- ``dmp``: JobRequests whose DMP takes extreme values the field types allow (huge weights, gains, poses,
  tiny steps, phases near 0 and 1): what reaches the roll-out at intake;
- ``downlink``: what the avatar sends, for known and unknown jobs, with extreme numbers, or anything.

What must hold:

- :func:`common.codec.decode` raises only :class:`~common.codec.WireError` with a documented reason, and
  never through its catch-all safety net; or it returns a message that re-encodes and decodes back equal;
- :func:`avatar_station.intake.parse_job_request` never raises, and returns ``Accepted`` (key id = message
  id, a finite roll-out) or ``Rejected`` with a reason and a message;
- ``AvatarDaemon._handle`` (a real daemon on a temporary store, not started: no Zenoh, no HTTP, the
  pipeline idle) never raises; every refused sample leaves exactly one ``rejections`` row with its reason,
  and a ``rejected`` job when its key names a job not seen before; an accepted one is stored byte for byte;
  a job stored before the fuzz stays exactly as it was; everything published encodes; and the daemon's HTTP
  API still answers every route afterwards;
- ``InputDaemon._handle`` (likewise not started) never raises and counts every payload that does not decode
  as its key's message; its HTTP API still answers afterwards.

The default suite feeds :data:`BUDGET` inputs (counted and printed by ``test_every_family_ran_its_budget``);
``-m slow`` runs ten times as many.
"""

from __future__ import annotations

import math
import sqlite3
import struct
import uuid
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, note, settings
from hypothesis import strategies as st

from avatar_station.api import create_app
from avatar_station.config import AvatarConfig
from avatar_station.daemon import AvatarDaemon
from avatar_station.intake import Accepted, Rejected, parse_job_request
from common import codec, keys
from common import messages as m
from common.codec import Reason, WireError
from common.transport import Received
from input_station.api import create_app as create_input_app
from input_station.config import InputConfig
from input_station.daemon import InputDaemon

BUDGET: dict[str, int] = {
    "bytes": 1500,
    "byte_mutations": 2500,
    "structures": 3000,
    "intake": 1500,
    "dmp": 500,
    "handler": 2500,
    "downlink": 1500,
}
"""Inputs per family in the default suite (13,000 in all)."""
SLOW_FACTOR = 10
COUNTS: Counter[str] = Counter()
MAX_SIZE = codec.DEFAULT_MAX_SIZE

FUZZ = settings(
    derandomize=True,
    database=None,
    deadline=None,
    print_blob=False,
    suppress_health_check=[
        HealthCheck.too_slow,
        HealthCheck.data_too_large,
        HealthCheck.filter_too_much,
        HealthCheck.large_base_example,
    ],
)

pytestmark = [
    pytest.mark.filterwarnings("ignore::RuntimeWarning"),  # numpy on the extreme (refused) DMPs
    pytest.mark.filterwarnings("ignore:Using `httpx` with `starlette.testclient`"),
]

DECODE_REASONS = frozenset(Reason) - {Reason.UNENCODABLE}
INTAKE_REASONS = frozenset(r.value for r in DECODE_REASONS) | {
    "bad_key",
    "id_mismatch",
    "bad_dmp",
    "bad_pose",
}
UPLINK_REASONS = frozenset(r.value for r in DECODE_REASONS) | {"bad_key", "id_mismatch"}


# ---------------------------------------------------------------------------------------------- seeds
def _ids(n: int, salt: str) -> list[str]:
    return [str(uuid.uuid5(uuid.NAMESPACE_URL, f"mmt-fuzz-{salt}-{i}")) for i in range(n)]


GOOD_ID = _ids(1, "good")[0]
"""The job stored before the handler fuzz; no generated message names it (only keys do)."""
SEED_IDS = _ids(4, "seed")


def _dmp(n_basis: int, seed: int = 0) -> m.DmpSpec:
    rng = np.random.default_rng(seed)
    start = np.array([0.0, 0.0, 0.3, 0.0, 0.0, 0.0])
    return m.DmpSpec(
        weights=rng.normal(scale=5.0, size=(6, n_basis)),
        start=start,
        goal=start + np.array([0.1, -0.05, -0.2, 0.0, 0.1, 0.2]),
        duration=1.0,
        dt=0.01,
    )


def _request(job_id: str, n_basis: int = 8) -> m.JobRequest:
    return m.JobRequest(
        job_id=job_id,
        created_at=1.7e9,
        dmp=_dmp(n_basis),
        object_kind="box",
        object_pose=np.array([0.5, 0.0, 0.035, 0.0, 0.0, 0.3]),
    )


def _seed_messages() -> list[m.WireMessage]:
    jid = SEED_IDS[0]
    return [
        _request(jid),
        _request(SEED_IDS[1], n_basis=50),
        m.JobCancel(job_id=jid, sent_at=1.7e9, reason="stop"),
        m.ResultAck(job_id=jid, sent_at=1.7e9),
        m.JobAck(job_id=jid, sent_at=1.7e9, duplicate=True),
        m.JobStatus(job_id=jid, seq=3, state=m.JobState.LEARNING, sent_at=1.7e9, best_cost=0.5, fingers=3),
        m.JobResult(job_id=jid, seq=9, state="succeeded", sent_at=1.7e9, success=True, dmp=_dmp(4)),
        m.WorldState(seq=2, stamp=1.7e9, objects={"box": np.arange(6.0), "cube_1": np.ones(6)}),
        m.Heartbeat(sender="input", seq=5, sent_at=1.7e9, expected_delay=1.3, status_seqs={jid: 2}),
    ]


SEEDS = _seed_messages()
SEED_BYTES = [codec.encode(s) for s in SEEDS]
EXPECTS: list[Any] = [None, None, m.JobRequest, (m.JobCancel, m.ResultAck), m.Heartbeat, m.WorldState]


# ---------------------------------------------------------------------------------------------- values
_FLOATS = [0.0, -0.0, 5e-324, 1e-300, 1e-5, 0.01, 0.5, 0.9999999, 1.0, 600.0, 600.0001, 1e6, 1e308]
_FLOATS += [-1e308, -1.0, math.nan, math.inf, -math.inf]
_INTS = [
    0,
    1,
    -1,
    2,
    5,
    6,
    7,
    64,
    65,
    257,
    501,
    1000,
    2**31,
    2**53 + 1,
    2**63 - 1,
    2**63,
    2**64 - 1,
    -(2**63),
]
_WORDS = [
    *m.MESSAGE_TYPES,
    "shape",
    "scaled",
    "pi2",
    "pibb",
    "power",
    "enac",
    "perceived",
    "randomized",
    "true",
    "box",
    "cylinder",
    "cube",
    *(s.value for s in m.JobState),
    "avatar",
    "input",
    "",
    "Box",
    "a" * 2001,
    "é" * 300,
    "\x00",
    *SEED_IDS,
    SEED_IDS[0].upper(),
]
NON_FINITE = st.sampled_from([math.nan, -math.nan, math.inf, -math.inf])


_DTYPE_CODES: dict[int, str] = {0: "<f8", 1: "<f4", 2: "<i8", 3: "<i4", 4: "u1"}
"""The codec's array dtype codes (``common.codec``); 5 and 255 are unknown."""


def _ext(code: int, shape: tuple[int, ...], data: bytes) -> msgpack.ExtType:
    return msgpack.ExtType(1, struct.pack(f"<BB{len(shape)}I", code, len(shape), *shape) + data)


@st.composite
def ext_arrays(draw: st.DrawFn) -> msgpack.ExtType:
    """Array payloads: right or wrong dtype codes, shapes (huge ones included) and lengths."""
    code = draw(st.sampled_from([0, 0, 0, 1, 2, 3, 4, 5, 255]))
    ndim = draw(st.sampled_from([0, 1, 1, 2, 2, 3, 8, 9]))
    dims = st.sampled_from([0, 1, 2, 5, 6, 7, 8, 50, 500, 501, 2**16, 2**32 - 1])
    shape = tuple(draw(st.lists(dims, min_size=ndim, max_size=ndim)))
    dtype = np.dtype(_DTYPE_CODES.get(code, "<f8"))
    if math.prod(shape) * dtype.itemsize <= 60_000 and draw(st.booleans()):
        fill = draw(st.sampled_from(_FLOATS))
        with np.errstate(invalid="ignore", over="ignore"):
            data = np.full(math.prod(shape), fill).astype(dtype).tobytes()
        if data and draw(st.booleans()):
            at = draw(st.integers(0, len(data) - 1))
            data = data[:at] + bytes([draw(st.integers(0, 255))]) + data[at + 1 :]
    else:
        data = draw(st.binary(max_size=64))
    return _ext(code, shape, data)


def arrays_of(shape: tuple[int, ...]) -> st.SearchStrategy[msgpack.ExtType]:
    """Float64 arrays of one shape with any values (NaN and infinities included)."""
    values = st.lists(
        st.floats(allow_nan=True, allow_infinity=True) | st.sampled_from(_FLOATS),
        min_size=math.prod(shape),
        max_size=math.prod(shape),
    )
    return values.map(lambda v: _ext(0, shape, np.asarray(v, dtype="<f8").tobytes()))


SCALARS: st.SearchStrategy[Any] = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(2**63), 2**64 - 1),
    st.sampled_from(_INTS),
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from(_FLOATS),
    st.text(max_size=40),
    st.sampled_from(_WORDS),
    st.binary(max_size=40),
    ext_arrays(),
    arrays_of((6,)),
)
VALUES: st.SearchStrategy[Any] = st.recursive(
    SCALARS,
    lambda inner: st.lists(inner, max_size=7) | st.dictionaries(st.text(max_size=12), inner, max_size=5),
    max_leaves=10,
)
"""Anything msgpack can carry: what a wrong-typed field may hold."""
HUGE: st.SearchStrategy[Any] = st.sampled_from(
    [
        lambda: [[0.1] * 1000 for _ in range(6)],  # 6 × 1000 weights as lists: too many, inside the limit
        lambda: [0.0] * 7000,
        lambda: _ext(0, (6, 1200), np.zeros(6 * 1200).tobytes()),
        lambda: _ext(0, (6, 501), np.zeros(6 * 501).tobytes()),
        lambda: _ext(0, (6, 500), np.full(6 * 500, 1e300).tobytes()),
        lambda: _ext(4, (60_000,), bytes(60_000)),
        lambda: {f"k{i}": i for i in range(3000)},
        lambda: {f"obj_{i}": [0.0] * 6 for i in range(300)},
        lambda: {SEED_IDS[i % 4][:-4] + f"{i:04x}": i for i in range(1000)},
        lambda: "x" * 60_000,
        lambda: b"\0" * 60_000,
        lambda: "x" * 70_000,  # over the size limit once packed
    ]
).map(lambda make: make())
"""Big values (fresh on every draw: later mutations may write into them)."""


# ---------------------------------------------------------------------------------------------- structures
_NEST = "\x00nest\x00"


def _tree(data: bytes) -> Any:
    """A message's msgpack tree with arrays kept as extension objects."""
    return msgpack.unpackb(data, raw=False, ext_hook=msgpack.ExtType)


def _paths(obj: Any, prefix: tuple[Any, ...] = ()) -> Iterator[tuple[Any, ...]]:
    """Every place in a tree (of a long list or map, only its first and last few)."""
    items = (
        list(obj.items()) if isinstance(obj, dict) else list(enumerate(obj)) if isinstance(obj, list) else []
    )
    if len(items) > 12:
        items = items[:6] + items[-6:]
    for k, v in items:
        yield (*prefix, k)
        yield from _paths(v, (*prefix, k))


def _get(obj: Any, path: tuple[Any, ...]) -> Any:
    for p in path:
        obj = obj[p]
    return obj


def _explode(value: Any) -> Any:
    """An array extension as a nested list (so its elements can be mutated); anything else unchanged."""
    if isinstance(value, msgpack.ExtType):
        try:
            return codec.unpack_array(value.data).tolist()
        except WireError:
            return value
    return value


@st.composite
def mutated_trees(draw: st.DrawFn) -> bytes:
    """A seed message changed at one to three places of its msgpack tree, packed again."""
    tree = _tree(draw(st.sampled_from(SEED_BYTES)))
    nest_depth = 0
    for _ in range(draw(st.integers(1, 3))):
        op = draw(
            st.sampled_from(
                ["replace", "replace", "non_finite", "delete", "unknown", "version", "type", "huge", "deep"]
            )
        )
        paths = list(_paths(tree))
        if op == "version":
            tree["schema_version"] = draw(
                st.sampled_from([0, 2, -1, 1.0, True, "1", None, 2**64 - 1]) | VALUES
            )
            continue
        if op == "type":
            tree["type"] = draw(st.sampled_from(_WORDS) | VALUES)
            continue
        if not paths:
            continue
        path = draw(st.sampled_from(paths))
        parent = _get(tree, path[:-1])
        if op == "replace":
            parent[path[-1]] = draw(VALUES)
        elif op == "huge":
            parent[path[-1]] = draw(HUGE)
        elif op == "deep":
            parent[path[-1]] = _NEST
            nest_depth = draw(st.sampled_from([2, 63, 64, 65, 500, 1023, 1024, 1025, 5000]))
        elif op == "non_finite":
            value = _explode(parent[path[-1]])
            if isinstance(value, list) and value and not isinstance(value[0], list | dict):
                value[draw(st.integers(0, len(value) - 1))] = draw(NON_FINITE)
            elif rows := [r for r in value if isinstance(r, list) and r] if isinstance(value, list) else []:
                # A row of a nested list (a mutation before may have replaced other rows by scalars).
                draw(st.sampled_from(rows))[0] = draw(NON_FINITE)
            else:
                value = draw(NON_FINITE)
            parent[path[-1]] = value
        elif op == "delete":
            del parent[path[-1]]
        elif op == "unknown":
            target = parent if isinstance(parent, dict) else tree
            target[draw(st.text(max_size=12) | st.sampled_from(["extra", "jobId", "Type"]))] = draw(VALUES)
    data = msgpack.packb(tree, use_bin_type=True)
    if nest_depth:
        data = data.replace(msgpack.packb(_NEST), b"\x91" * nest_depth + b"\x01", 1)
    return data


@st.composite
def mutated_bytes(draw: st.DrawFn) -> bytes:
    """A seed message's bytes truncated, bit-flipped, overwritten, spliced or extended."""
    data = bytearray(draw(st.sampled_from(SEED_BYTES)))
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(["truncate", "flip", "flip", "overwrite", "insert", "delete", "trail"]))
        if not data and op != "trail":
            continue
        at = draw(st.integers(0, max(len(data) - 1, 0)))
        if op == "truncate":
            del data[at:]
        elif op == "flip":
            data[at] ^= 1 << draw(st.integers(0, 7))
        elif op == "overwrite":
            data[at] = draw(st.integers(0, 255))
        elif op == "insert":
            data[at:at] = draw(st.binary(min_size=1, max_size=8))
        elif op == "delete":
            del data[at : at + draw(st.integers(1, 16))]
        else:
            data += draw(st.binary(min_size=1, max_size=8) | st.sampled_from(SEED_BYTES))
    return bytes(data)


_HEADERS = [
    b"\xdd\xff\xff\xff\xff",  # array of 2**32 - 1
    b"\xdf\xff\xff\xff\xff",  # map of 2**32 - 1
    b"\xdb\xff\xff\xff\xff",  # str of 2**32 - 1
    b"\xc6\xff\xff\xff\xff",  # bin of 2**32 - 1
    b"\xc9\xff\xff\xff\xff\x01",  # ext 1 of 2**32 - 1
    b"\xc7\x02\x01\x00\x09",  # ext 1 claiming 9 dimensions
    b"\xd4\x05\x00",  # fixext of an unknown extension type
    b"\x81\xaeschema_version\x01",
    b"\x82\xaeschema_version\x01\xa4type",
]
RANDOM_BYTES: st.SearchStrategy[bytes] = st.one_of(
    st.binary(max_size=256),
    st.builds(lambda h, tail: h + tail, st.sampled_from(_HEADERS), st.binary(max_size=64)),
    st.integers(1, 5000).map(lambda n: b"\x91" * n + b"\xc0"),
    st.integers(1, 3000).map(lambda n: b"\x81\xa1k" * n + b"\xc0"),
    st.just(b"\0" * (MAX_SIZE + 1)),
)
ANY_PAYLOAD = st.one_of(RANDOM_BYTES, mutated_bytes(), mutated_trees(), st.sampled_from(SEED_BYTES))


POSITIVE = st.floats(min_value=5e-324, max_value=1e308) | st.sampled_from([5e-324, 1e-300, 1e-9, 0.5, 1e308])


@st.composite
def dmp_requests(draw: st.DrawFn) -> tuple[str, bytes]:
    """JobRequests whose DMP fields take extreme values that the field types allow (or just miss):
    what reaches the roll-out at intake."""
    tree = _tree(SEED_BYTES[0])
    n_basis = draw(st.sampled_from([1, 2, 8, 50, 500]))
    fill = draw(st.sampled_from([0.0, 1.0, -1e3, 1e6, 1e150, 1e300, -1e308, 5e-324]))
    weights = np.full((6, n_basis), fill)
    weights[draw(st.integers(0, 5)), draw(st.integers(0, n_basis - 1))] = draw(st.floats(-1e308, 1e308))
    spec = tree["dmp"]
    spec["weights"] = _ext(0, weights.shape, weights.astype("<f8").tobytes())
    duration = draw(st.sampled_from([1e-3, 0.5, 1.0, 2.0, 60.0, 600.0]) | st.floats(1e-6, 600.0))
    spec["duration"] = duration
    spec["dt"] = min(duration, draw(st.sampled_from([1e-4, 1e-3, 0.01, 0.1]) | POSITIVE))
    for name in ("alpha", "beta"):
        spec[name] = draw(st.sampled_from([25.0, 6.25, 1e-3, 1e3, 1e9]) | POSITIVE)
    spec["s_end"] = draw(st.sampled_from([0.01, 0.5, 1e-300, 0.9999999999]) | st.floats(5e-324, 0.9999999))
    spec["formulation"] = draw(st.sampled_from(["shape", "scaled"]))
    for name in ("start", "goal", "demo_amplitude"):
        pose = np.array(
            draw(st.lists(st.sampled_from([0.0, 1e-12, 0.3, -5.0, 1e200, -1e308]), min_size=6, max_size=6))
        )
        spec[name] = _ext(0, (6,), pose.astype("<f8").tobytes())
    return keys.job_request(SEED_IDS[0]), msgpack.packb(tree, use_bin_type=True)


# ---------------------------------------------------------------------------------------------- checks
def check_decode(data: bytes, expect: Any = None, max_size: int = MAX_SIZE) -> m.WireMessage | None:
    """``codec.decode`` refuses with a documented reason, or returns a message that round-trips."""
    try:
        msg = codec.decode(data, max_size=max_size) if expect is None else codec.decode(data, expect=expect)
    except WireError as exc:
        assert exc.reason in DECODE_REASONS, exc
        assert exc.message, exc
        assert not exc.message.startswith("undecodable input"), f"the safety net caught a crash: {exc}"
        assert exc.field is None or isinstance(exc.field, str)
        return None
    assert isinstance(msg, m.WireMessage)
    if expect is not None:
        assert isinstance(msg, expect)
    again = codec.encode(msg, max_size=4 * max_size)
    assert codec.decode(again, max_size=4 * max_size) == msg
    return msg


def check_intake(key: str, payload: bytes) -> Accepted | Rejected:
    """``parse_job_request`` never raises; its verdict is consistent with the key and the payload."""
    out = parse_job_request(key, payload, max_size=MAX_SIZE)
    try:
        link = keys.parse(key)
    except keys.BadKey:
        link = None
    key_id = link.job_id if link is not None and link.kind == keys.Kind.JOB_REQUEST else None
    if isinstance(out, Accepted):
        assert key_id is not None and out.job_id == key_id == out.request.job_id
        assert np.all(np.isfinite(out.dmp.rollout()[1]))
    else:
        assert isinstance(out, Rejected)
        assert out.reason in INTAKE_REASONS and out.message, out
        assert out.job_id == key_id
        assert (out.reason == "bad_key") == (key_id is None), out
    return out


def _fuzz(family: str, strategy: st.SearchStrategy[Any], check: Callable[[Any], object], n: int) -> None:
    @settings(FUZZ, max_examples=n)
    @given(strategy)
    def run(value: Any) -> None:
        COUNTS[family] += 1
        note(f"input: {value!r:.3000}")
        check(value)

    run()


# ---------------------------------------------------------------------------------------------- keys
_KEY_CHARS = st.characters(codec="ascii", exclude_characters="/")
BAD_IDS = st.one_of(
    st.uuids().map(lambda u: str(u).upper()),
    st.uuids().map(lambda u: u.hex),
    st.uuids().map(lambda u: "{" + str(u) + "}"),
    st.text(_KEY_CHARS, max_size=40),
    st.just(""),
)
KNOWN_IDS = st.sampled_from([GOOD_ID, *SEED_IDS])
IDS = st.one_of(KNOWN_IDS, st.uuids().map(str), BAD_IDS)
SITES = st.sampled_from(["input", "input", "avatar", "Input", "", "a" * 33]) | st.text(
    _KEY_CHARS, max_size=12
)
KINDS = ["jobs", "cancel", "acks", "heartbeat"]
UPLINK_TYPES: dict[str, type[m.WireMessage]] = {
    "cancel": m.JobCancel,
    "acks": m.ResultAck,
    "heartbeat": m.Heartbeat,
}
OTHER_KEYS: st.SearchStrategy[str] = st.one_of(
    st.builds(lambda jid: f"mmt/up/jobs/{jid}/extra", IDS),
    st.builds(lambda jid: f"mmt/down/jobs/{jid}/status", IDS),
    st.sampled_from(
        ["mmt/up/jobs", "mmt/up", "mmt/up/jobs/*", "mmt/down/world", "@/admin", "", "/", "mmt//up"]
    ),
    st.text(max_size=80),
)


@st.composite
def uplink_keys(draw: st.DrawFn) -> str:
    """Mostly job request keys, then cancels, acks and heartbeats, some anything; ids mostly fresh."""
    kind = draw(st.sampled_from(["jobs", "jobs", "jobs", "jobs", "cancel", "acks", "heartbeat", "other"]))
    if kind == "other":
        return draw(OTHER_KEYS)
    if kind == "heartbeat":
        return f"mmt/up/heartbeat/{draw(SITES)}"
    source = draw(st.sampled_from(["known", "fresh", "fresh", "fresh", "bad"]))
    jid = draw(KNOWN_IDS if source == "known" else BAD_IDS if source == "bad" else st.uuids().map(str))
    return f"mmt/up/{kind}/{jid}"


def _kind_of(key: str) -> str | None:
    for kind, pattern in zip(
        KINDS, (keys.JOB_REQUESTS, keys.JOB_CANCELS, keys.RESULT_ACKS, keys.HEARTBEATS_UP), strict=True
    ):
        if keys.key_matches(pattern, key):
            return kind
    return None


def _last(key: str) -> str:
    return key.rsplit("/", 1)[-1]


def _valid_for(kind: str, name: str) -> m.WireMessage:
    """The message a key of ``kind`` carries, naming ``name`` (unvalidated: ``name`` may be any string)."""
    if kind == "jobs":
        return SEEDS[0].model_copy(update={"job_id": name})
    if kind == "cancel":
        return SEEDS[2].model_copy(update={"job_id": name})
    if kind == "acks":
        return SEEDS[3].model_copy(update={"job_id": name})
    return SEEDS[-1].model_copy(update={"sender": name})


@st.composite
def uplink_samples(draw: st.DrawFn) -> tuple[str, bytes]:
    """A key and a payload: a valid message for the key, one for another id or site, or anything."""
    key = draw(uplink_keys())
    kind = _kind_of(key) or draw(st.sampled_from(KINDS))
    choice = draw(st.sampled_from(["match", "match", "match", "mismatch", "any", "any", "any", "any"]))
    if choice == "any":
        return key, draw(ANY_PAYLOAD)
    if choice == "match":
        name = _last(key)
    else:
        name = draw(st.uuids().map(str) if kind != "heartbeat" else st.sampled_from(["avatar", "other"]))
    if name == GOOD_ID:  # no generated message names the good job: only keys may
        name = SEED_IDS[3]
    return key, codec.encode(_valid_for(kind, name), max_size=1 << 20)


# ---------------------------------------------------------------------------------------------- the daemon
class RecordingTransport:
    """Stands in for the Zenoh transport: encodes what the daemon publishes, as the real one does, and keeps
    any failure (the daemon logs and swallows publishing errors, so they would go unseen)."""

    def __init__(self, *, uplink: bool = False) -> None:
        self.uplink = uplink
        self.published = 0
        self.failures: list[str] = []

    def publish(self, key: str, message: m.WireMessage) -> int:
        try:
            link = keys.parse(key)
            assert link.kind.uplink == self.uplink, key
            assert type(message).__name__ == link.kind.message_type, (key, message)
            data = codec.encode(message)
            assert codec.decode(data) == message
        except Exception as exc:
            self.failures.append(f"{key}: {exc!r}")
            raise
        self.published += 1
        return len(data)

    def close(self) -> None:
        pass


class Avatar:
    """A real :class:`AvatarDaemon` on a temporary store, fed by hand; a second read-only connection to
    its store sees the rejections it records."""

    def __init__(self, workdir: Path) -> None:
        config = AvatarConfig.model_validate(
            {"store": workdir / "avatar.sqlite", "farm": {"workers": 0}, "http": {"token": "t0ken"}}
        )
        self.daemon = AvatarDaemon(config)
        d = self.daemon
        d.pipeline = d.new_pipeline()  # never started: jobs stay queued, cancels go straight to the store
        self.transport = RecordingTransport()
        d.transport = self.transport  # type: ignore[assignment]
        self.reader = sqlite3.connect(f"file:{config.store}?mode=ro", uri=True)
        good = codec.encode(_request(GOOD_ID, n_basis=50))
        d._handle(Received(keys.job_request(GOOD_ID), good, len(good)))
        self.good = self.snapshot(GOOD_ID)
        assert self.good[0] is not None and self.good[0].state == "received"

    def snapshot(self, job_id: str) -> tuple[Any, ...]:
        store = self.daemon.store
        return store.get(job_id), store.request(job_id), len(store.events(job_id))

    def last_rejection(self) -> int:
        return int(self.reader.execute("SELECT COALESCE(MAX(id), 0) FROM rejections").fetchone()[0])

    def rejections_since(self, row: int) -> list[tuple[str | None, str, str]]:
        sql = "SELECT job_id, reason, detail FROM rejections WHERE id > ? ORDER BY id"
        return list(self.reader.execute(sql, (row,)).fetchall())

    def close(self) -> None:
        self.reader.close()
        self.daemon.close()

    # ------------------------------------------------------------------ the property
    def check(self, sample: tuple[str, bytes]) -> None:
        key, payload = sample
        d = self.daemon
        kind = _kind_of(key)
        try:
            link: keys.LinkKey | None = keys.parse(key)
        except keys.BadKey:
            link = None
        key_id = link.job_id if link is not None else None
        before = self.snapshot(key_id) if key_id is not None else None
        row = self.last_rejection()
        received = d.counters["received"]

        d._handle(Received(key, payload, len(payload)))

        new = self.rejections_since(row)
        assert d.counters["received"] == received + 1
        assert not self.transport.failures, self.transport.failures
        for job_id, reason, detail in new:
            assert reason in UPLINK_REASONS | {"bad_dmp"} and detail, (reason, detail)
            assert job_id is None or job_id == key_id
        if kind is None:
            assert not new, new
        elif kind == "jobs":
            self._check_job_request(key_id, payload, before, new)
        else:
            self._check_other(kind, key, link, payload, new)
        assert self.snapshot(GOOD_ID) == self.good, "the good job changed"

    def _check_job_request(
        self, key_id: str | None, payload: bytes, before: tuple[Any, ...] | None, new: list[Any]
    ) -> None:
        store = self.daemon.store
        rec = store.get(key_id) if key_id is not None else None
        known = before is not None and before[0] is not None
        if new:
            assert len(new) == 1, new
            _, reason, _ = new[0]
            assert (reason == "bad_key") == (key_id is None), (reason, key_id)
            if key_id is None:
                return
            assert rec is not None
            if known:
                assert self.snapshot(key_id) == before, "a bad copy changed a known job"
            else:
                assert rec.state == "rejected" and rec.summary.reason == reason
                assert store.request(key_id) is None
        else:
            assert key_id is not None and rec is not None, "a job request was neither stored nor rejected"
            if known:
                assert self.snapshot(key_id) == before, "a duplicate changed a known job"
            else:
                assert rec.state == "received" and store.request(key_id) == payload

    def _check_other(
        self, kind: str, key: str, link: keys.LinkKey | None, payload: bytes, new: list[Any]
    ) -> None:
        cls = UPLINK_TYPES[kind]
        if link is None:
            assert [r for _, r, _ in new] == ["bad_key"], new
            return
        try:
            msg = codec.decode(payload, expect=cls)
        except WireError as exc:
            assert [r for _, r, _ in new] == [exc.reason.value], (new, exc)
            return
        named = getattr(msg, "sender" if kind == "heartbeat" else "job_id")
        if named != (link.site if kind == "heartbeat" else link.job_id):
            assert [r for _, r, _ in new] == ["id_mismatch"], new
        else:
            assert not new, new


@pytest.fixture(scope="module")
def avatar(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Avatar]:
    a = Avatar(tmp_path_factory.mktemp("fuzz-avatar"))
    try:
        yield a
    finally:
        a.close()


# ------------------------------------------------------------------------------------------- the input side
DOWN_PATTERNS: dict[str, tuple[str, type[m.WireMessage]]] = {
    "acks": (keys.JOB_ACKS, m.JobAck),
    "status": (keys.JOB_STATUSES, m.JobStatus),
    "result": (keys.JOB_RESULTS, m.JobResult),
    "world": (keys.WORLD, m.WorldState),
    "heartbeat": (keys.HEARTBEATS_DOWN, m.Heartbeat),
}
_EXTREMES = st.sampled_from(_INTS + _FLOATS) | st.integers(0, 2**64 - 1)


def _down_kind(key: str) -> str | None:
    return next((k for k, (pattern, _) in DOWN_PATTERNS.items() if keys.key_matches(pattern, key)), None)


@st.composite
def downlink_samples(draw: st.DrawFn) -> tuple[str, bytes]:
    """A downlink key and a payload: the message for the key (its numbers sometimes extreme), one for
    another job, or anything."""
    kind = draw(st.sampled_from(["acks", "status", "status", "result", "result", "world", "heartbeat", "x"]))
    # Half the ids name a known job, so the accepting paths (fresh, stale) see enough traffic to count.
    jid = draw(st.sampled_from(SEED_IDS) | st.sampled_from(SEED_IDS) | st.uuids().map(str) | BAD_IDS)
    key = {
        "acks": f"mmt/down/acks/{jid}",
        "status": f"mmt/down/jobs/{jid}/status",
        "result": f"mmt/down/jobs/{jid}/result",
        "world": "mmt/down/world",
        "heartbeat": f"mmt/down/heartbeat/{draw(SITES)}",
    }.get(kind) or draw(OTHER_KEYS)
    choice = draw(st.sampled_from(["match", "match", "match", "mismatch", "any", "any"]))
    if kind not in DOWN_PATTERNS or choice == "any":
        return key, draw(ANY_PAYLOAD)
    cls = DOWN_PATTERNS[kind][1]
    tree = _tree(next(b for s, b in zip(SEEDS, SEED_BYTES, strict=True) if type(s) is cls))
    if "job_id" in tree:
        tree["job_id"] = jid if choice == "match" else draw(st.sampled_from(SEED_IDS))
    # One field in four extreme: with more, hardly a status is valid, and the accepting path (fresh or
    # stale status for a known job) would go untested now that a payload must name its key's job.
    for name in ("seq", "update_count", "fingers", "best_cost", "sent_at", "stamp", "last_seen"):
        if name in tree and draw(st.integers(0, 3)) == 0:
            tree[name] = draw(_EXTREMES)
    if "state" in tree and draw(st.booleans()):
        tree["state"] = draw(st.sampled_from([s.value for s in m.JobState]))
    return key, msgpack.packb(tree, use_bin_type=True)


class Operator:
    """A real :class:`InputDaemon` on a temporary store, not started (no Zenoh, no HTTP), holding one job
    per seed id, fed downlink samples by hand."""

    def __init__(self, workdir: Path) -> None:
        config = InputConfig.model_validate({"store": workdir / "input.sqlite", "http": {"token": "t0ken"}})
        self.daemon = InputDaemon(config)
        for jid in SEED_IDS:
            self.daemon.submit_request(_request(jid))  # stored; with no transport, not sent
        self.transport = RecordingTransport(uplink=True)
        self.daemon.transport = self.transport  # type: ignore[assignment]

    def close(self) -> None:
        self.daemon.close()

    def check(self, sample: tuple[str, bytes]) -> None:
        """The handler never raises; a payload that does not decode as its key's message, or that names
        another job (or site) than its key, is counted."""
        key, payload = sample
        d = self.daemon
        bad = d.counters["bad_downlink"]
        d._handle(Received(key, payload, len(payload)))
        kind = _down_kind(key)
        refused = 0
        if kind is not None:
            try:
                msg = codec.decode(payload, expect=DOWN_PATTERNS[kind][1])
                link = keys.parse(key)
            except (WireError, keys.BadKey):
                refused = 1
            else:
                named_job = getattr(msg, "job_id", link.job_id)
                named_site = getattr(msg, "sender", link.site)
                refused = int(
                    (link.job_id is not None and named_job != link.job_id)
                    or (link.site is not None and named_site != link.site)
                )
        assert d.counters["bad_downlink"] == bad + refused
        assert not self.transport.failures, self.transport.failures


@pytest.fixture(scope="module")
def operator(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Operator]:
    o = Operator(tmp_path_factory.mktemp("fuzz-input"))
    try:
        yield o
    finally:
        o.close()


def _api_still_answers(a: Avatar) -> None:
    """After the fuzz every read route answers 200 with JSON (no NaN, nothing unserialisable)."""
    from fastapi.testclient import TestClient  # imported here so that the module's warning filters apply

    client = TestClient(create_app(a.daemon, "t0ken"))
    assert client.get("/health").json()["status"] == "ok"
    assert client.get("/metrics").status_code == 200
    jobs = client.get("/jobs", params={"limit": 10000}).json()
    states = Counter(j["state"] for j in jobs)
    assert states["rejected"] > 0 and states["received"] > 0, states
    for job in [j for j in jobs if j["job_id"] == GOOD_ID] + jobs[:: max(len(jobs) // 40, 1)]:
        assert client.get(f"/jobs/{job['job_id']}").status_code == 200
        assert client.get(f"/jobs/{job['job_id']}/events").status_code == 200


def _input_api_still_answers(o: Operator) -> None:
    """After the fuzz the input station's read routes answer 200 with JSON."""
    from fastapi.testclient import TestClient

    client = TestClient(create_input_app(o.daemon, "t0ken"))
    assert client.get("/health").json()["status"] == "ok"
    jobs = client.get("/jobs").json()
    assert {j["job_id"] for j in jobs} == set(SEED_IDS)
    for jid in SEED_IDS:
        assert client.get(f"/jobs/{jid}").status_code == 200


# ---------------------------------------------------------------------------------------------- the tests
def _decode_bytes(data: bytes) -> None:
    check_decode(data)


def _decode_with(pair: tuple[bytes, Any]) -> None:
    check_decode(*pair)


def _intake(sample: tuple[str, bytes]) -> None:
    check_intake(*sample)


FAMILIES: dict[str, st.SearchStrategy[Any]] = {
    "bytes": RANDOM_BYTES,
    "byte_mutations": st.tuples(mutated_bytes(), st.sampled_from(EXPECTS)),
    "structures": st.tuples(mutated_trees(), st.sampled_from(EXPECTS)),
    "intake": st.tuples(
        st.one_of(
            st.builds(lambda jid: f"mmt/up/jobs/{jid}", IDS), st.sampled_from(SEED_IDS).map(keys.job_request)
        ),
        ANY_PAYLOAD,
    )
    | uplink_samples(),
    "dmp": dmp_requests(),
}
CHECKS: dict[str, Callable[[Any], None]] = {
    "bytes": _decode_bytes,
    "byte_mutations": _decode_with,
    "structures": _decode_with,
    "intake": _intake,
    "dmp": _intake,
}


@pytest.mark.parametrize("family", list(CHECKS))
def test_codec_and_intake_refuse_bad_input_with_a_reason(family: str) -> None:
    _fuzz(family, FAMILIES[family], CHECKS[family], BUDGET[family])


def test_the_avatar_handler_records_every_rejection_and_keeps_the_good_job(avatar: Avatar) -> None:
    _fuzz("handler", uplink_samples(), avatar.check, BUDGET["handler"])
    assert avatar.daemon.counters["accepted"] > 50 and avatar.daemon.counters["rejected"] > 500
    assert avatar.transport.published > 0
    _api_still_answers(avatar)


def test_the_input_stations_downlink_handler_never_raises(operator: Operator) -> None:
    _fuzz("downlink", downlink_samples(), operator.check, BUDGET["downlink"])
    counters = operator.daemon.counters
    assert counters["bad_downlink"] > 200 and counters["results"] > 0, counters
    assert counters["statuses"] + counters["stale_statuses"] > 20 and counters["world_states"] > 0, counters
    _input_api_still_answers(operator)


def test_every_family_ran_its_budget(capsys: pytest.CaptureFixture[str]) -> None:
    """Counts the inputs fed by the tests above (when they ran in this session) and prints them."""
    ran = {f: COUNTS[f] for f in BUDGET if COUNTS[f]}
    total = sum(ran.values())
    with capsys.disabled():
        print(f"\nfuzz inputs: {total} ({', '.join(f'{f} {n}' for f, n in ran.items())})")
    if set(ran) != set(BUDGET):
        pytest.skip("not every fuzz family ran in this session")
    for family, n in ran.items():
        assert n >= 0.95 * BUDGET[family], (family, n)
    assert total >= 10_000


# ---------------------------------------------------------------------------------------------- regressions
def test_regression_a_dmp_whose_basis_would_take_gigabytes_is_refused() -> None:
    """K = 500 at 150,000 steps was a valid 24 KB JobRequest; its roll-out at intake needs about 23 bytes
    per step and basis function at its peak: 1.7 GB (measured: 460 MB for 20 million)."""
    heavy = _request(SEED_IDS[0], n_basis=500).model_dump()
    heavy["dmp"] |= {"duration": 600.0, "dt": 0.004}
    with pytest.raises(ValueError, match="basis functions"):
        m.JobRequest.model_validate(heavy)
    tree = _tree(codec.encode(_request(SEED_IDS[0], n_basis=500)))
    tree["dmp"] |= {"duration": 600.0, "dt": 0.004}
    out = parse_job_request(keys.job_request(SEED_IDS[0]), msgpack.packb(tree), max_size=MAX_SIZE)
    assert isinstance(out, Rejected) and out.reason == "invalid" and "basis functions" in out.message
    at_limit = _request(SEED_IDS[0], n_basis=50).model_dump()
    at_limit["dmp"] |= {"duration": 2.0, "dt": 2.0 * 50 / m.MAX_BASIS_STEPS}
    assert m.JobRequest.model_validate(at_limit).dmp.n_basis == 50


def test_regression_cancels_acks_and_heartbeats_must_name_their_keys_job_or_site(tmp_path: Path) -> None:
    """A JobCancel (or ResultAck) on another job's key acted on the job its payload named, and one on a
    key with no valid job id was applied too; a heartbeat's sender was not compared with its key's site."""
    a = Avatar(tmp_path)
    try:
        victim, other = SEED_IDS[0], SEED_IDS[1]
        for jid in (victim, other):
            data = codec.encode(_request(jid))
            a.daemon._handle(Received(keys.job_request(jid), data, len(data)))
        row = a.last_rejection()
        cancel = codec.encode(m.JobCancel(job_id=victim))
        ack = codec.encode(m.ResultAck(job_id=victim))
        beat = codec.encode(m.Heartbeat(sender="intruder", seq=1, expected_delay=0.1))
        for key, payload in (
            (keys.job_cancel(other), cancel),
            (f"mmt/up/cancel/{victim.upper()}", cancel),
            (keys.result_ack(other), ack),
            (keys.heartbeat_up("input"), beat),
        ):
            a.daemon._handle(Received(key, payload, len(payload)))
        assert [r for _, r, _ in a.rejections_since(row)] == [
            "id_mismatch",
            "bad_key",
            "id_mismatch",
            "id_mismatch",
        ]
        assert a.daemon.store.get(victim).state == "received"  # type: ignore[union-attr]
        assert a.daemon.counters["heartbeats_received"] == 0
        a.daemon._handle(Received(keys.job_cancel(victim), cancel, len(cancel)))  # the right key: applied
        assert a.daemon.store.get(victim).state == "cancelled"  # type: ignore[union-attr]
        assert a.daemon.store.get(other).state == "received"  # type: ignore[union-attr]
    finally:
        a.close()


def test_regression_sequence_numbers_beyond_sqlites_integers_are_refused(tmp_path: Path) -> None:
    """A JobStatus with ``seq`` 2**63 decoded, then crashed the input station's store (OverflowError)."""
    status = _tree(codec.encode(m.JobStatus(job_id=SEED_IDS[0], seq=1, state=m.JobState.LEARNING)))
    with pytest.raises(WireError) as refused:
        codec.decode(msgpack.packb(status | {"seq": 2**63}))
    assert refused.value.reason == Reason.INVALID and refused.value.field == "seq"
    o = Operator(tmp_path)
    try:
        for seq in (2**63, 2**64 - 1, 2**63 - 1):
            o.check((keys.job_status(SEED_IDS[0]), msgpack.packb(status | {"seq": seq})))
        assert o.daemon.counters["bad_downlink"] == 2
        assert o.daemon.store.get(SEED_IDS[0]).status_seq == 2**63 - 1  # type: ignore[union-attr]
    finally:
        o.close()


@pytest.mark.slow
@pytest.mark.parametrize("family", list(BUDGET))
def test_ten_times_the_inputs(family: str, avatar: Avatar, operator: Operator) -> None:
    strategy: st.SearchStrategy[Any]
    check: Callable[[Any], object]
    if family == "handler":
        strategy, check = uplink_samples(), avatar.check
    elif family == "downlink":
        strategy, check = downlink_samples(), operator.check
    else:
        strategy, check = FAMILIES[family], CHECKS[family]
    n = SLOW_FACTOR * BUDGET[family]
    _fuzz(f"slow_{family}", strategy, check, n)
    assert COUNTS[f"slow_{family}"] >= 0.95 * n
