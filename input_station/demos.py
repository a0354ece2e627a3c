"""Demonstrations in and JobRequests out: file formats, validation, and DMP encoding.

File formats (both carry the same eight columns, one row per sample, SI units):

- **CSV**: a header line ``t,x,y,z,roll,pitch,yaw,grip`` (any order, extra columns ignored), then one row
  per sample. ``t`` in seconds, strictly increasing; ``x, y, z`` in metres; ``roll, pitch, yaw`` in
  radians (``R = Rz(yaw) Ry(pitch) Rx(roll)``); ``grip`` the hand-closure command in [0, 1] (0 open).
- **NPZ** (``numpy.savez``): arrays ``t`` ``(N,)``, ``poses`` ``(N, 6)`` and ``grip`` ``(N,)``; or the eight
  columns as separate 1-D arrays named as in the CSV header.

A demonstration is the tool point's approach, closing and lift. Encoding splits it where the grip starts to
close (:func:`common.operator.split_demo`): the reach becomes six DMPs (``common.dmp.fit``), the rest
becomes the grasp timing. The JobRequest carries both, the object's pose as the operator saw it, and the
task settings.
"""

from __future__ import annotations

import csv
import io
import time
import zipfile
from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from common import dmp, keys
from common.messages import MAX_DURATION, DmpSpec, GraspTiming, JobRequest, TaskSettings
from common.operator import Demonstration, split_demo

COLUMNS = ("t", "x", "y", "z", "roll", "pitch", "yaw", "grip")
MAX_SAMPLES = 1_000_000
MAX_FILE_BYTES = 64 * 1024 * 1024


class DemoFormatError(ValueError):
    """A demonstration file or array set that cannot be used (the message says why)."""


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
        raise DemoFormatError(f"{n} samples is more than the {MAX_SAMPLES} accepted")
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
    text = data.decode("utf-8") if isinstance(data, bytes) else data
    reader = csv.reader(io.StringIO(text))
    try:
        header = [h.strip().lower() for h in next(reader)]
    except StopIteration:
        raise DemoFormatError("empty CSV") from None
    missing = [c for c in COLUMNS if c not in header]
    if missing:
        raise DemoFormatError(f"CSV header lacks column(s) {missing}; want {','.join(COLUMNS)}")
    idx = [header.index(c) for c in COLUMNS]
    rows = []
    for line_no, row in enumerate(reader, start=2):
        if not row or all(not cell.strip() for cell in row):
            continue
        try:
            rows.append([float(row[i]) for i in idx])
        except (ValueError, IndexError):
            raise DemoFormatError(f"CSV line {line_no} is not {len(COLUMNS)} numbers") from None
        if len(rows) > MAX_SAMPLES:
            raise DemoFormatError(f"more than {MAX_SAMPLES} samples")
    if not rows:
        raise DemoFormatError("CSV has a header but no samples")
    a = np.asarray(rows)
    return from_arrays(a[:, 0], a[:, 1:7], a[:, 7])


def parse_npz(data: bytes) -> Demonstration:
    """A demonstration from an ``.npz`` file; :class:`DemoFormatError` for anything unusable (a ``.npy``,
    ragged columns, object arrays)."""
    try:
        loaded = np.load(io.BytesIO(data), allow_pickle=False)
    except (ValueError, OSError, zipfile.BadZipFile, EOFError) as exc:
        raise DemoFormatError(f"not a readable .npz file: {exc}") from None
    if not isinstance(loaded, np.lib.npyio.NpzFile):
        raise DemoFormatError("a single .npy array, not an .npz archive of named arrays")
    try:
        with loaded as z:
            arrays: Mapping[str, np.ndarray] = {k: z[k] for k in z.files}
    except (ValueError, OSError, zipfile.BadZipFile, EOFError) as exc:
        raise DemoFormatError(f"not a readable .npz file: {exc}") from None
    if {"t", "poses", "grip"} <= set(arrays):
        return from_arrays(arrays["t"], arrays["poses"], arrays["grip"])
    if set(COLUMNS) <= set(arrays):
        try:
            poses = np.column_stack([arrays[c] for c in COLUMNS[1:7]])
        except ValueError as exc:
            raise DemoFormatError(f"the .npz columns do not line up: {exc}") from None
        return from_arrays(arrays["t"], poses, arrays["grip"])
    raise DemoFormatError(f"the .npz holds {sorted(arrays)}; want t, poses, grip or the columns {COLUMNS}")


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
    """Encode a demonstration as a JobRequest (DMPs of the reach, grasp timing of the rest)."""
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
        "object_pose": np.asarray(object_pose, dtype=float),
        "grasp": GraspTiming.from_sim(timing),
        "task": task or TaskSettings(),
    }
    return JobRequest(**fields)
