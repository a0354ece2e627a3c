"""Demonstrations in and JobRequests out: file formats, validation, and DMP encoding.

File formats (both carry the same eight columns, one row per sample, SI units):

- **CSV**: a header line ``t,x,y,z,roll,pitch,yaw,grip`` (any order, extra columns ignored), then one row
  per sample. ``t`` in seconds, strictly increasing; ``x, y, z`` in metres; ``roll, pitch, yaw`` in
  radians (``R = Rz(yaw) Ry(pitch) Rx(roll)``); ``grip`` the hand-closure command in [0, 1] (0 open).
- **NPZ** (``numpy.savez``): arrays ``t`` ``(N,)``, ``poses`` ``(N, 6)`` and ``grip`` ``(N,)``; or the eight
  columns as separate 1-D arrays named as in the CSV header.

Both are read without trusting what they declare: a CSV may start with a byte-order mark and has at most
:data:`MAX_SAMPLES` rows; an NPZ is opened with :mod:`zipfile` (never :func:`numpy.load`), and its members'
declared sizes, the arrays' declared shapes and dtypes are checked against the limits *before* anything is
decompressed or allocated, so a zip bomb or a 700-byte file claiming a 10¹² element array is refused
(:class:`DemoTooLarge`) without taking memory. Every pose must lie in the workspace
(:mod:`common.workspace`, checked by :func:`encode_job`).

A demonstration is the tool point's approach, closing and lift. Encoding splits it where the grip starts to
close (:func:`common.scripted_operator.split_demo`): the reach becomes six DMPs (``common.dmp.fit``), the rest
becomes the grasp timing. The JobRequest carries both, the object's pose as the operator saw it, and the
task settings.
"""

from __future__ import annotations

import csv
import io
import math
import time
import zipfile
from collections.abc import Mapping
from typing import IO, Any

import numpy as np
from numpy.typing import ArrayLike

from common import dmp, keys
from common.messages import MAX_DURATION, DmpSpec, GraspTiming, JobRequest, TaskSettings
from common.scripted_operator import Demonstration, split_demo
from common.workspace import RECORDING_SLACK, PoseError, check_pose, check_poses

COLUMNS = ("t", "x", "y", "z", "roll", "pitch", "yaw", "grip")
MAX_SAMPLES = 1_000_000
MAX_FILE_BYTES = 64 * 1024 * 1024
MAX_NPZ_BYTES = MAX_SAMPLES * len(COLUMNS) * 8 + 1024 * 1024
"""Most bytes the members of an NPZ may decompress to: the eight columns of MAX_SAMPLES float64 samples,
plus room for the .npy headers."""
MAX_NPZ_MEMBERS = 32
_CSV_CHUNK = 8192  # rows converted to an array at a time (short GIL holds, not one long one)
_NPY_MAGIC = b"\x93NUMPY"


class DemoFormatError(ValueError):
    """A demonstration file or array set that cannot be used (the message says why)."""


class DemoTooLarge(DemoFormatError):
    """A demonstration beyond the size limits (more samples, bytes or array elements than accepted)."""


def from_arrays(t: ArrayLike, poses: ArrayLike, grip: ArrayLike) -> Demonstration:
    """Validate raw arrays into a :class:`Demonstration`."""
    try:
        times = np.asarray(t, dtype=float)
        p = np.asarray(poses, dtype=float)
        g = np.asarray(grip, dtype=float)
    except (TypeError, ValueError, OverflowError) as exc:
        raise DemoFormatError(f"demonstration arrays are not numeric: {exc}") from None
    if times.ndim != 1:
        raise DemoFormatError(f"t must be 1-D, got shape {times.shape}")
    n = times.shape[0]
    if n > MAX_SAMPLES:
        raise DemoTooLarge(f"{n} samples is more than the {MAX_SAMPLES} accepted")
    if p.shape != (n, 6):
        raise DemoFormatError(f"poses must have shape ({n}, 6), got {p.shape}")
    if g.shape != (n,):
        raise DemoFormatError(f"grip must have shape ({n},), got {g.shape}")
    for name, a in (("t", times), ("poses", p), ("grip", g)):
        if not np.all(np.isfinite(a)):
            raise DemoFormatError(f"{name} contains NaN or infinite values")
    if n >= 2 and np.any(np.diff(times) <= 0):
        raise DemoFormatError("t must be strictly increasing")
    if np.any(g < -1e-9) or np.any(g > 1 + 1e-9):
        raise DemoFormatError("grip must lie in [0, 1]")
    try:
        return Demonstration(times=times, poses=p, grip=np.clip(g, 0.0, 1.0))
    except ValueError as exc:
        raise DemoFormatError(str(exc)) from None


def parse_csv(data: bytes | str) -> Demonstration:
    """A demonstration from CSV text; :class:`DemoFormatError` for anything unusable."""
    try:
        return _parse_csv(data)
    except (UnicodeDecodeError, csv.Error) as exc:
        raise DemoFormatError(f"not a readable CSV file: {exc}") from None


def _parse_csv(data: bytes | str) -> Demonstration:
    # utf-8-sig: a byte-order mark (what spreadsheet programs write first) is not part of the header.
    text = data.decode("utf-8-sig") if isinstance(data, bytes) else data.removeprefix("\ufeff")
    reader = csv.reader(io.StringIO(text))
    try:
        header = [h.strip().lower() for h in next(reader)]
    except StopIteration:
        raise DemoFormatError("empty CSV") from None
    missing = [c for c in COLUMNS if c not in header]
    if missing:
        raise DemoFormatError(f"CSV header lacks column(s) {missing}; want {','.join(COLUMNS)}")
    idx = [header.index(c) for c in COLUMNS]
    chunks: list[np.ndarray] = []
    rows: list[list[float]] = []
    count = 0
    for line_no, row in enumerate(reader, start=2):
        if not row or all(not cell.strip() for cell in row):
            continue
        try:
            rows.append([float(row[i]) for i in idx])
        except (ValueError, IndexError):
            raise DemoFormatError(f"CSV line {line_no} is not {len(COLUMNS)} numbers") from None
        count += 1
        if count > MAX_SAMPLES:
            raise DemoTooLarge(f"more than {MAX_SAMPLES} samples")
        if len(rows) == _CSV_CHUNK:
            chunks.append(np.asarray(rows))
            rows = []
    if rows:
        chunks.append(np.asarray(rows))
    if not chunks:
        raise DemoFormatError("CSV has a header but no samples")
    a = chunks[0] if len(chunks) == 1 else np.concatenate(chunks)
    return from_arrays(a[:, 0], a[:, 1:7], a[:, 7])


def parse_npz(data: bytes) -> Demonstration:
    """A demonstration from an ``.npz`` file; :class:`DemoFormatError` for anything unusable (random
    bytes, a ``.npy``, ragged columns, object arrays), :class:`DemoTooLarge` for an archive that would
    decompress or allocate beyond the limits (checked before either happens)."""
    if data[:6] == _NPY_MAGIC:
        raise DemoFormatError("a single .npy array, not an .npz archive of named arrays (numpy.savez)")
    if data[:4] not in (b"PK\x03\x04", b"PK\x05\x06"):
        raise DemoFormatError(
            "not an .npz file: an .npz is a zip archive of .npy arrays (what numpy.savez writes), and these "
            "bytes do not start like a zip archive"
        )
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as z:
            arrays = _npz_arrays(z)
    except DemoFormatError:
        raise
    except Exception as exc:  # zipfile and zlib raise many kinds for a damaged archive
        raise DemoFormatError(f"not a readable .npz file: {type(exc).__name__}: {exc}") from None
    if {"t", "poses", "grip"} <= set(arrays):
        return from_arrays(arrays["t"], arrays["poses"], arrays["grip"])
    if set(COLUMNS) <= set(arrays):
        try:
            poses = np.column_stack([arrays[c] for c in COLUMNS[1:7]])
        except ValueError as exc:
            raise DemoFormatError(f"the .npz columns do not line up: {exc}") from None
        return from_arrays(arrays["t"], poses, arrays["grip"])
    raise DemoFormatError(f"the .npz holds {sorted(arrays)}; want t, poses, grip or the columns {COLUMNS}")


def _npz_arrays(z: zipfile.ZipFile) -> Mapping[str, np.ndarray]:
    """The archive's arrays, each read only after its declared size, shape and dtype passed the limits."""
    infos = z.infolist()
    if len(infos) > MAX_NPZ_MEMBERS:
        raise DemoFormatError(f"the .npz holds {len(infos)} files, more than the {MAX_NPZ_MEMBERS} accepted")
    declared = sum(info.file_size for info in infos)
    if declared > MAX_NPZ_BYTES:
        raise DemoTooLarge(
            f"the .npz would decompress to {declared} bytes, more than the {MAX_NPZ_BYTES} accepted"
        )
    arrays: dict[str, np.ndarray] = {}
    for info in infos:
        name = info.filename.removesuffix(".npy")
        with z.open(info) as member:
            arrays[name] = _read_npy(member, name)
    return arrays


def _read_npy(f: IO[bytes], name: str) -> np.ndarray:
    """One ``.npy`` member: its header first (format version, dtype, shape), its data only if they fit
    the limits. What is read is bounded by the declared shape, which is bounded before the read."""
    try:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
        elif version in ((2, 0), (3, 0)):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
        else:
            raise DemoFormatError(f"array {name!r}: unsupported .npy format version {version}")
    except ValueError as exc:
        raise DemoFormatError(f"array {name!r} is not a readable .npy array: {exc}") from None
    if dtype.hasobject or dtype.kind not in "biuf" or dtype.itemsize > 8:
        raise DemoFormatError(f"array {name!r} has dtype {dtype}; want plain numbers (float or integer)")
    if len(shape) > 2 or any(int(d) < 0 for d in shape):
        raise DemoFormatError(f"array {name!r} has shape {shape}; want 1-D or 2-D")
    count = math.prod(shape)
    if count > MAX_SAMPLES * 6:
        raise DemoTooLarge(
            f"array {name!r} declares shape {shape} ({count} values), "
            f"more than the {MAX_SAMPLES * 6} accepted"
        )
    nbytes = count * dtype.itemsize
    raw = f.read(nbytes + 1)  # at most what the header declared, and one byte more to see excess
    if len(raw) != nbytes:
        more = " or more" if len(raw) > nbytes else ""
        raise DemoFormatError(
            f"array {name!r} declares shape {shape} of {dtype} ({nbytes} bytes) "
            f"but holds {len(raw)} bytes{more}"
        )
    flat = np.frombuffer(raw, dtype=dtype, count=count)
    return flat.reshape(shape, order="F" if fortran else "C").astype(float)


def to_csv(demo: Demonstration) -> str:
    """The CSV form of a demonstration (round-trips through :func:`parse_csv`)."""
    out = io.StringIO()
    w = csv.writer(out, lineterminator="\n")
    w.writerow(COLUMNS)
    for t, p, g in zip(demo.times, demo.poses, demo.grip, strict=True):
        w.writerow([repr(float(t)), *(repr(float(v)) for v in p), repr(float(g))])
    return out.getvalue()


def encode_job(
    demo: Demonstration,
    object_kind: str,
    object_pose: ArrayLike,
    *,
    task: TaskSettings | None = None,
    n_basis: int = 50,
    job_id: str | None = None,
    created_at: float | None = None,
) -> JobRequest:
    """Encode a demonstration as a JobRequest (DMPs of the reach, grasp timing of the rest).

    The object's pose and every pose of the demonstration must lie in the workspace
    (:mod:`common.workspace`; the demonstration within :data:`~common.workspace.RECORDING_SLACK` of it):
    :class:`DemoFormatError` naming the field otherwise."""
    try:
        pose = check_pose("object_pose", object_pose, workspace=True)
        check_poses("the demonstration's poses", demo.poses, workspace=True, slack=RECORDING_SLACK)
    except PoseError as exc:
        raise DemoFormatError(str(exc)) from None
    try:
        reach, timing = split_demo(demo)
    except ValueError as exc:
        raise DemoFormatError(f"cannot split the demonstration into reach and grasp: {exc}") from None
    if reach.duration > MAX_DURATION:  # before the fit, whose work grows with the reach
        raise DemoFormatError(
            f"the reach lasts {reach.duration:.0f} s, more than the {MAX_DURATION:.0f} s allowed"
        )
    try:
        fitted = dmp.fit(reach.times, reach.poses, n_basis=n_basis)
    except ValueError as exc:
        raise DemoFormatError(f"cannot fit DMPs to the reach: {exc}") from None
    fields: dict[str, Any] = {
        "job_id": job_id or keys.new_job_id(),
        "created_at": time.time() if created_at is None else created_at,
        "dmp": DmpSpec.from_dmp(fitted),
        "object_kind": object_kind,
        "object_pose": pose,
        "grasp": GraspTiming.from_sim(timing),
        "task": task or TaskSettings(),
    }
    return JobRequest(**fields)
