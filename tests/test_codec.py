"""The msgpack codec: round trips, compactness, and every class of bad input mapped to its reason."""

from __future__ import annotations

import contextlib
import math

import msgpack
import numpy as np
import pytest

from common import codec, keys
from common import messages as m
from common.codec import Reason, WireError
from tests.test_messages import demo_dmp, request

JOB = keys.new_job_id()


def every_message() -> list[m.WireMessage]:
    spec = m.DmpSpec.from_dmp(demo_dmp())
    return [
        request(dmp=spec),
        m.JobCancel(job_id=JOB, reason="operator pressed stop"),
        m.ResultAck(job_id=JOB),
        m.JobAck(job_id=JOB, duplicate=True),
        m.JobStatus(job_id=JOB, seq=4, state=m.JobState.LEARNING, update_count=9, best_cost=1.25, fingers=3),
        m.JobStatus(job_id=JOB, seq=0, state=m.JobState.REJECTED, error="weights contain NaN"),
        m.JobResult(job_id=JOB, seq=7, state="succeeded", success=True, lifted=True, fingers=5, dmp=spec),
        m.WorldState(seq=2, objects={"box": np.arange(6.0), "cube_1": np.ones(6)}),
        m.Heartbeat(sender="avatar", seq=10, expected_delay=1.3, last_seen=8, status_seqs={JOB: 4}),
    ]


@pytest.mark.parametrize("message", every_message(), ids=lambda msg: type(msg).__name__)
def test_round_trip(message: m.WireMessage) -> None:
    data = codec.encode(message)
    back = codec.decode(data)
    assert type(back) is type(message)
    assert back == message
    assert codec.decode(data, expect=type(message)) == message
    assert codec.encoding_for(message) == f"application/msgpack;{type(message).__name__}"


def test_job_request_k50_is_small() -> None:
    size = len(codec.encode(request(dmp=m.DmpSpec.from_dmp(demo_dmp(50)))))
    raw_100hz = 201 * 7 * 8  # 2 s at 100 Hz, 6-D pose + hand closure, float64
    raw_1khz = 2001 * 7 * 8
    print(
        f"\nJobRequest K=50: {size} B; raw demo 2 s × 7 float64: "
        f"{raw_100hz} B at 100 Hz, {raw_1khz} B at 1 kHz"
    )
    assert size <= 8000
    assert size < raw_100hz < raw_1khz


def test_arrays_travel_as_raw_bytes() -> None:
    w = np.random.default_rng(0).normal(size=(6, 50))
    r = request(dmp=m.DmpSpec.from_dmp(demo_dmp()).model_copy(update={"weights": w}))
    data = codec.encode(r)
    assert w.astype("<f8").tobytes() in data  # contiguous, not per element
    for a in (
        np.arange(12, dtype=np.int32).reshape(3, 4),
        np.ones((2, 0)),
        np.array([1.5, -2.0], dtype=">f4"),
    ):
        back = codec.unpack_array(codec.pack_array(a))
        assert back.dtype == a.dtype.newbyteorder("=") and back.shape == a.shape
        np.testing.assert_array_equal(back, a)


def _raw(message: m.WireMessage) -> dict:
    """The decoded map of a message, arrays as arrays, for tampering."""
    return msgpack.unpackb(codec.encode(message), ext_hook=lambda c, p: codec.unpack_array(p))


def _pack(obj: object) -> bytes:
    return msgpack.packb(obj, default=codec._pack_default, use_bin_type=True)


def _bad_inputs() -> list[tuple[str, object, Reason]]:
    good = codec.encode(request())
    status = _raw(m.JobStatus(job_id=JOB, seq=1, state=m.JobState.PLANNING))
    req = _raw(request())
    nan_w = req | {"dmp": req["dmp"] | {"weights": np.full((6, 50), np.nan)}}
    inf_w = req | {"dmp": req["dmp"] | {"weights": np.full((6, 50), -np.inf)}}
    bad_shape = req | {"dmp": req["dmp"] | {"weights": np.zeros((5, 50))}}
    bad_dtype = req | {"object_pose": ["x"] * 6}
    ext_bad = msgpack.ExtType(1, b"\x00\x02\x06\x00\x00\x00\x32\x00\x00\x00" + b"\x00" * 16)  # too short
    return [
        ("oversized", good + b"\x00" * (codec.DEFAULT_MAX_SIZE - len(good) + 1), Reason.TOO_LARGE),
        ("garbage", b"\xc1\xc1\xc1", Reason.MALFORMED),
        ("truncated", good[:-10], Reason.MALFORMED),
        ("trailing", good + b"\x01", Reason.MALFORMED),
        ("empty", b"", Reason.MALFORMED),
        ("not bytes", "JobRequest", Reason.MALFORMED),
        ("none", None, Reason.MALFORMED),
        ("bad utf-8", b"\xa2\xff\xfe", Reason.MALFORMED),
        ("int map key", _pack({1: 2}), Reason.MALFORMED),
        ("unknown ext", _pack({"a": msgpack.ExtType(9, b"")}), Reason.MALFORMED),
        ("bad array ext", _pack(status | {"x": ext_bad}), Reason.MALFORMED),
        ("list", _pack([1, 2, 3]), Reason.NOT_A_MESSAGE),
        ("number", _pack(3), Reason.NOT_A_MESSAGE),
        (
            "no version",
            _pack({k: v for k, v in status.items() if k != "schema_version"}),
            Reason.SCHEMA_VERSION,
        ),
        ("future version", _pack(status | {"schema_version": 3}), Reason.SCHEMA_VERSION),
        ("version zero", _pack(status | {"schema_version": 0}), Reason.SCHEMA_VERSION),
        ("bool version", _pack(status | {"schema_version": True}), Reason.SCHEMA_VERSION),
        ("unknown type", _pack(status | {"type": "LaunchMissiles"}), Reason.UNKNOWN_TYPE),
        ("no type", _pack({k: v for k, v in status.items() if k != "type"}), Reason.UNKNOWN_TYPE),
        ("NaN weights", _pack(nan_w), Reason.NON_FINITE),
        ("inf weights", _pack(inf_w), Reason.NON_FINITE),
        ("NaN float", _pack(status | {"best_cost": math.nan}), Reason.NON_FINITE),
        ("weights shape", _pack(bad_shape), Reason.BAD_ARRAY),
        ("pose dtype", _pack(bad_dtype), Reason.BAD_ARRAY),
        ("wrong type", _pack(status | {"seq": "1"}), Reason.INVALID),
        ("float for int", _pack(status | {"seq": 1.0}), Reason.INVALID),
        ("missing field", _pack({k: v for k, v in status.items() if k != "job_id"}), Reason.INVALID),
        ("extra field", _pack(status | {"admin": True}), Reason.INVALID),
        ("bad job id", _pack(status | {"job_id": "../x"}), Reason.INVALID),
        ("bad state", _pack(status | {"state": "exploded"}), Reason.INVALID),
        ("deep nesting", b"\x91" * 100_000 + b"\x00", Reason.TOO_LARGE),
        ("deep nesting, small", b"\x91" * 60_000 + b"\x00", Reason.MALFORMED),
    ]


@pytest.mark.parametrize(("name", "data", "reason"), _bad_inputs(), ids=[b[0] for b in _bad_inputs()])
def test_bad_input_gives_one_error_type_with_its_reason(name: str, data: bytes, reason: Reason) -> None:
    with pytest.raises(WireError) as info:
        codec.decode(data)  # type: ignore[arg-type]
    assert info.value.reason is reason, info.value.message
    assert info.value.message


def test_error_names_the_field() -> None:
    req = _raw(request())
    req["dmp"]["weights"] = np.full((6, 50), np.nan)
    with pytest.raises(WireError) as info:
        codec.decode(_pack(req))
    assert info.value.field == "dmp.weights"
    assert "NaN" in info.value.message


def test_expect_refuses_other_types() -> None:
    data = codec.encode(m.ResultAck(job_id=JOB))
    with pytest.raises(WireError) as info:
        codec.decode(data, expect=(m.JobRequest, m.JobCancel))
    assert info.value.reason is Reason.UNEXPECTED_TYPE


def test_size_limit_is_configurable_both_ways() -> None:
    r = request()
    data = codec.encode(r)
    with pytest.raises(WireError) as info:
        codec.decode(data, max_size=len(data) - 1)
    assert info.value.reason is Reason.TOO_LARGE
    with pytest.raises(WireError) as info:
        codec.encode(r, max_size=1000)
    assert info.value.reason is Reason.TOO_LARGE
    with pytest.raises(WireError) as info:
        codec.encode({"type": "JobRequest"})  # type: ignore[arg-type]
    assert info.value.reason is Reason.UNENCODABLE


def test_random_bytes_never_escape_as_another_exception() -> None:
    rng = np.random.default_rng(1)
    good = codec.encode(request())
    for _ in range(300):
        mutated = bytearray(good)
        for i in rng.integers(0, len(mutated), size=rng.integers(1, 8)):
            mutated[i] = int(rng.integers(0, 256))
        with contextlib.suppress(WireError):
            codec.decode(bytes(mutated))
    for n in range(0, 64):
        with contextlib.suppress(WireError):
            codec.decode(rng.bytes(n))
