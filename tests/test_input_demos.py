"""Demonstration files and their encoding into JobRequests."""

from __future__ import annotations

import io

import numpy as np
import pytest

from common import codec
from common.messages import JobRequest, TaskSettings
from common.operator import Demonstration, scripted_demo
from input_station.demos import DemoFormatError, encode_job, parse_csv, parse_npz, to_csv


@pytest.fixture(scope="module")
def demo() -> Demonstration:
    return scripted_demo("box")


def test_csv_round_trip(demo: Demonstration) -> None:
    back = parse_csv(to_csv(demo))
    np.testing.assert_array_equal(back.times, demo.times)
    np.testing.assert_array_equal(back.poses, demo.poses)
    np.testing.assert_array_equal(back.grip, demo.grip)


def test_csv_columns_in_any_order_with_extras(demo: Demonstration) -> None:
    lines = ["grip,yaw,pitch,roll,z,y,x,t,comment"]
    for t, p, g in zip(demo.times, demo.poses, demo.grip, strict=True):
        lines.append(",".join(str(v) for v in [g, *p[::-1], t]) + ",hello")
    back = parse_csv("\n".join(lines))
    np.testing.assert_allclose(back.poses, demo.poses)


@pytest.mark.parametrize("layout", ["arrays", "columns"])
def test_npz_layouts(demo: Demonstration, layout: str) -> None:
    buf = io.BytesIO()
    if layout == "arrays":
        np.savez(buf, t=demo.times, poses=demo.poses, grip=demo.grip)
    else:
        names = ("x", "y", "z", "roll", "pitch", "yaw")
        np.savez(buf, t=demo.times, grip=demo.grip, **{n: demo.poses[:, i] for i, n in enumerate(names)})
    back = parse_npz(buf.getvalue())
    np.testing.assert_array_equal(back.poses, demo.poses)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("", "empty CSV"),
        ("t,x,y\n0,1,2\n", "lacks column"),
        ("t,x,y,z,roll,pitch,yaw,grip\n", "no samples"),
        ("t,x,y,z,roll,pitch,yaw,grip\n0,1,2,3,4,5,6,oops\n", "line 2"),
        ("t,x,y,z,roll,pitch,yaw,grip\n0,0,0,0,0,0,0,0\n0,0,0,0,0,0,0,0\n", "strictly increasing"),
        ("t,x,y,z,roll,pitch,yaw,grip\n0,0,0,0,0,0,0,0\n1,nan,0,0,0,0,0,0\n", "NaN"),
        ("t,x,y,z,roll,pitch,yaw,grip\n0,0,0,0,0,0,0,0\n1,0,0,0,0,0,0,2\n", r"\[0, 1\]"),
    ],
)
def test_bad_csv(text: str, match: str) -> None:
    with pytest.raises(DemoFormatError, match=match):
        parse_csv(text)


def test_bad_npz() -> None:
    with pytest.raises(DemoFormatError, match="readable"):
        parse_npz(b"not a zip")
    buf = io.BytesIO()
    np.savez(buf, something=np.zeros(3))
    with pytest.raises(DemoFormatError, match="want t, poses, grip"):
        parse_npz(buf.getvalue())


def test_encoding_is_compact_and_decodes(demo: Demonstration) -> None:
    request = encode_job(demo, "box", [0.0, 0.0, 0.035, 0, 0, 0], task=TaskSettings(learner="power"))
    data = codec.encode(request)
    raw = demo.times.size * 8 * 8
    assert len(data) <= 8 * 1024 < raw
    back = codec.decode(data, expect=JobRequest)
    assert back == request
    d = back.dmp.to_dmp()
    _, reach = d.rollout()
    np.testing.assert_allclose(reach[-1], d.goal, atol=1e-3)
    assert back.grasp.to_sim().close_duration == pytest.approx(0.6, abs=0.02)


def test_a_demo_that_never_closes_is_refused(demo: Demonstration) -> None:
    open_hand = Demonstration(demo.times, demo.poses, np.zeros_like(demo.grip))
    with pytest.raises(DemoFormatError, match="never closes"):
        encode_job(open_hand, "box", np.zeros(6))
