"""Demonstration files and their encoding into JobRequests."""

from __future__ import annotations

import io
import tracemalloc
import zipfile

import numpy as np
import pytest

from common import codec
from common.messages import JobRequest, TaskSettings
from common.scripted_operator import Demonstration, scripted_demo
from input_station.demo_files import (
    MAX_NPZ_BYTES,
    DemoFormatError,
    DemoTooLarge,
    encode_job,
    parse_csv,
    parse_npz,
    to_csv,
)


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
    with pytest.raises(DemoFormatError, match=r"not an \.npz file"):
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


# ---------------------------------------------------------------------------------------------- hostile files
def _npy_header(shape: tuple[int, ...], descr: str = "<f8") -> bytes:
    """A version 1.0 .npy header declaring ``shape`` (what numpy.save writes before the data)."""
    header = f"{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape}, }}".encode()
    pad = 64 - (10 + len(header) + 1) % 64
    return b"\x93NUMPY\x01\x00" + (len(header) + pad + 1).to_bytes(2, "little") + header + b" " * pad + b"\n"


def test_an_npz_declaring_a_huge_shape_is_refused_before_anything_is_allocated() -> None:
    """A file of a few hundred bytes whose header claims 10¹² values (found: a MemoryError, HTTP 500)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("t.npy", _npy_header((10**12,)) + b"\0" * 64)
        z.writestr("poses.npy", _npy_header((10**12, 6)) + b"\0" * 64)
        z.writestr("grip.npy", _npy_header((10**12,)) + b"\0" * 64)
    data = buf.getvalue()
    assert len(data) < 1000
    tracemalloc.start()
    try:
        with pytest.raises(DemoTooLarge, match="declares shape"):
            parse_npz(data)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 1_000_000
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("t.npy", _npy_header((-5,)) + b"\0" * 64)
    with pytest.raises(DemoFormatError, match="shape"):
        parse_npz(buf.getvalue())


def test_an_npz_zip_bomb_is_refused_before_it_is_decompressed() -> None:
    """Under a megabyte that inflates to 200 MB (found: 950 kB took the station from 284 MB to 1.25 GB)."""
    buf = io.BytesIO()
    count = 25_000_000  # float64: 200 MB, more than MAX_NPZ_BYTES
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as z:
        with z.open("poses.npy", "w", force_zip64=True) as member:
            member.write(_npy_header((count // 6, 6)))
            zeros = bytes(1 << 20)
            for _ in range(count * 8 // len(zeros)):
                member.write(zeros)
        z.writestr("t.npy", _npy_header((2,)) + bytes(16))
        z.writestr("grip.npy", _npy_header((2,)) + bytes(16))
    data = buf.getvalue()
    assert len(data) < 1_000_000 < MAX_NPZ_BYTES < count * 8
    tracemalloc.start()
    try:
        with pytest.raises(DemoTooLarge, match="decompress to"):
            parse_npz(data)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 5_000_000  # the archive itself is copied once at most; nothing is inflated


@pytest.mark.parametrize(
    ("data", "match"),
    [
        (bytes(range(256)) * 8, r"not an \.npz file: an \.npz is a zip archive"),
        (b"t,x,y,z,roll,pitch,yaw,grip\n0,0,0,0,0,0,0,0\n", r"not an \.npz file"),
        (_npy_header((3,)) + bytes(24), r"a single \.npy array"),
        (b"PK\x03\x04" + bytes(100), r"not a readable \.npz file"),
    ],
)
def test_random_bytes_as_npz_get_a_clear_reason(data: bytes, match: str) -> None:
    with pytest.raises(DemoFormatError, match=match) as err:
        parse_npz(data)
    assert "allow_pickle" not in str(err.value)


def test_an_npz_whose_data_disagrees_with_its_header_or_holds_objects_is_refused() -> None:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("t.npy", _npy_header((100,)) + bytes(8))  # claims 800 bytes, holds 8
    with pytest.raises(DemoFormatError, match="holds 8 bytes"):
        parse_npz(buf.getvalue())
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as z:
        z.writestr("t.npy", _npy_header((2,), "|O") + bytes(16))
    with pytest.raises(DemoFormatError, match="dtype object"):
        parse_npz(buf.getvalue())


def test_a_csv_with_a_byte_order_mark_is_read(demo: Demonstration) -> None:
    """Spreadsheet programs write a BOM first (found: refused as 'missing column t')."""
    text = to_csv(demo)
    for data in (b"\xef\xbb\xbf" + text.encode(), "\ufeff" + text):
        back = parse_csv(data)
        np.testing.assert_array_equal(back.poses, demo.poses)


def test_poses_outside_the_workspace_are_refused_with_the_field_named(demo: Demonstration) -> None:
    """A demonstration 2.5 km off the table, or an object at 1e300, never becomes a job."""
    far = Demonstration(demo.times, demo.poses + np.array([-2500.0, 0, 0, 0, 0, 0]), demo.grip)
    with pytest.raises(DemoFormatError, match=r"poses row 0: x = -2500.25 m lies outside the workspace"):
        encode_job(far, "box", [0.0, 0.0, 0.035, 0, 0, 0])
    with pytest.raises(DemoFormatError, match=r"object_pose: y = 1e\+300 m lies outside the workspace"):
        encode_job(demo, "box", [0.0, 1e300, 0.035, 0, 0, 0])
    with pytest.raises(DemoFormatError, match=r"object_pose: yaw = 100 rad"):
        encode_job(demo, "box", [0.0, 0.0, 0.035, 0, 0, 100.0])
    encode_job(demo, "box", [0.75, -0.75, 0.035, 0, 0, 3.0])  # the table's corner is still the table
