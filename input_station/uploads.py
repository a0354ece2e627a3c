"""Uploads for ``POST /demonstrations``: bodies read with a cap, taken apart and turned into JobRequests
in a process of their own.

- :func:`spool_body` writes a request body to a temporary file as it streams in and stops with 413 as soon
  as it passes the cap (a ``Content-Length`` over the cap is refused before anything is read); the
  station never holds the body in memory, and the parser process reads it from the file.
- :func:`parse_multipart` splits a ``multipart/form-data`` body (what ``curl -F file=@demo.csv`` and HTML
  forms send) into its parts. It is small and strict on purpose: parts are found by the boundary the
  header names, at most :data:`MAX_PARTS` of them, and a malformed body is an :class:`UploadError` naming
  what is wrong, never an echo of the body.
- :func:`file_format` tells a CSV from an NPZ by the file name, then the part's content type, then the
  first bytes (a zip archive or a ``.npy`` is NPZ, anything else is read as CSV).
- :func:`prepare` turns one upload (a JSON body, a raw CSV or NPZ, a multipart form) into an encoded
  JobRequest, or raises :class:`Refused` with the HTTP status and the reason (413 over a limit, 422
  unusable). It is pure: the local model's poses and the defaults come in as arguments.
- A ``task_kind`` (``grasp``, ``place``, ``tower``: JSON field, query parameter or form field) makes the
  demonstration a task (docs/architecture.md#tasks-of-several-steps): it is cut into steps where the grip
  changes and each step is encoded
  against its reference object where the local model has it (:func:`input_station.steps.encode_task`;
  the scripted operator then demonstrates the whole task). A demonstration that cannot be that task (no
  grip change, a grip that opens before it ever closed, a step over no known object, more steps than a
  task may have, the steps of another task) is 422 with the cutter's reason code and message
  (``task_kind=tower: no_grip_change: …``). Without ``task_kind`` the upload is the single grasp it has
  always been.
- :class:`UploadWorker` runs :func:`prepare` for a body over :data:`INLINE_BYTES` in one spawned process,
  started with the station and kept for its life (about 150 MB: numpy, MuJoCo, the codec). The parsing
  of 50 MB of CSV or the check of an NPZ holds the interpreter's lock for seconds in all; in a thread that
  would still stall the station's HTTP and device threads, in a process it cannot. A parser process that
  dies (killed, out of memory) is replaced and the upload refused, the station goes on. A small body (a
  scripted demonstration, a few seconds of samples) is prepared in the calling thread: its lock holds are
  a few milliseconds, and it does not wait for the process.
"""

from __future__ import annotations

import base64
import binascii
import logging
import multiprocessing
import os
import tempfile
import threading
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from email.message import Message
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import HTTPException, Request
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from common import codec
from common.messages import JobRequest, TaskSettings
from common.scene import PADS, resolve_object
from common.scripted_operator import Demonstration, scripted_demo, scripted_task_demo
from common.vocabulary import OBJECT_KINDS, TASKS, ObjectKindName, TaskName
from common.workspace import RECORDING_SLACK, PoseError, check_pose, check_poses
from input_station.demo_files import (
    DemoFormatError,
    DemoTooLarge,
    encode_job,
    from_arrays,
    parse_csv,
    parse_npz,
)
from input_station.steps import TaskError, encode_task

log = logging.getLogger(__name__)

MAX_PARTS = 16
INLINE_BYTES = 1024 * 1024
"""Bodies up to this size are prepared in the calling (worker) thread, larger ones in the upload process."""
MULTIPART_OVERHEAD = 64 * 1024
"""Bytes a multipart body may carry beyond its file: boundaries, part headers, small form fields."""


class UploadError(ValueError):
    """A malformed upload body (the message says what is wrong)."""


class Refused(Exception):
    """An upload refused with an HTTP ``status`` (413, 422) and the reason (``detail``)."""

    def __init__(self, status: int, detail: str) -> None:
        super().__init__(status, detail)
        self.status = status
        self.detail = detail

    def __reduce__(self) -> tuple[Any, ...]:  # crosses the process boundary intact
        return (Refused, (self.status, self.detail))


@dataclass(frozen=True)
class FormPart:
    """One part of a multipart form: its field name, file name (``None`` for a plain field), declared
    content type, and bytes."""

    name: str
    filename: str | None
    content_type: str
    data: bytes


async def spool_body(request: Request, limit: int) -> Path:
    """The request's body in a new temporary file (the caller deletes it), at most ``limit`` bytes: 413
    at once for a larger ``Content-Length``, and as soon as a streamed (chunked) body passes the limit."""
    declared = request.headers.get("content-length")
    if declared is not None:
        try:
            length = int(declared)
        except ValueError:
            raise HTTPException(400, "Content-Length is not a number") from None
        if length > limit:
            raise HTTPException(413, f"body of {length} bytes is over the {limit} accepted")
    fd, name = tempfile.mkstemp(prefix="mmt-upload-")
    path = Path(name)
    try:
        with os.fdopen(fd, "wb") as f:
            size = 0
            async for chunk in request.stream():
                size += len(chunk)
                if size > limit:
                    raise HTTPException(413, f"body over the {limit} bytes accepted")
                f.write(chunk)
    except BaseException:
        path.unlink(missing_ok=True)
        raise
    return path


def _param(header: str, name: str) -> str | None:
    msg = Message()
    msg["content-type"] = header
    value = msg.get_param(name, header="content-type")
    if isinstance(value, tuple):  # RFC 2231 encoded
        value = value[2]
    return None if value is None else str(value)


def parse_multipart(body: bytes, content_type: str) -> dict[str, FormPart]:
    """The parts of a ``multipart/form-data`` body by field name (the first part of a name wins)."""
    boundary = _param(content_type, "boundary")
    if not boundary or len(boundary) > 200:
        raise UploadError("multipart/form-data without a usable boundary parameter in its Content-Type")
    delimiter = b"--" + boundary.encode("latin-1")
    pieces = body.split(delimiter)
    if len(pieces) < 3 or not pieces[-1].startswith(b"--"):
        raise UploadError("the multipart body does not end with its closing boundary")
    if len(pieces) - 2 > MAX_PARTS:
        raise UploadError(f"the multipart body has {len(pieces) - 2} parts; at most {MAX_PARTS} accepted")
    parts: dict[str, FormPart] = {}
    for number, raw in enumerate(pieces[1:-1], start=1):
        if not raw.startswith(b"\r\n") or not raw.endswith(b"\r\n"):
            raise UploadError(f"multipart part {number} is not framed by CRLF")
        head, sep, data = raw[2:-2].partition(b"\r\n\r\n")
        if not sep:
            raise UploadError(f"multipart part {number} has no blank line after its headers")
        headers: dict[str, str] = {}
        for line in head.decode("latin-1").split("\r\n"):
            key, colon, value = line.partition(":")
            if not colon:
                raise UploadError(f"multipart part {number} has a malformed header line")
            headers[key.strip().lower()] = value.strip()
        disposition = headers.get("content-disposition", "")
        if not disposition.lower().startswith("form-data"):
            raise UploadError(f"multipart part {number} is not form-data (Content-Disposition)")
        name = _param(disposition, "name")
        if name is None:
            raise UploadError(f"multipart part {number} has no field name")
        part = FormPart(
            name=name,
            filename=_param(disposition, "filename"),
            content_type=headers.get("content-type", "text/plain").split(";")[0].strip().lower(),
            data=data,
        )
        parts.setdefault(name, part)
    return parts


def file_format(filename: str | None, content_type: str, data: bytes) -> Literal["csv", "npz"]:
    """``"csv"`` or ``"npz"`` for an uploaded file (see the module docstring)."""
    suffix = (filename or "").lower().rsplit(".", 1)[-1] if filename and "." in filename else ""
    if suffix in ("csv", "txt"):
        return "csv"
    if suffix in ("npz", "npy", "zip"):
        return "npz"
    if content_type in ("text/csv", "text/plain"):
        return "csv"
    if content_type in ("application/x-npz", "application/zip"):
        return "npz"
    return "npz" if data[:2] == b"PK" or data[:6] == b"\x93NUMPY" else "csv"


# ---------------------------------------------------------------------------------------------- uploads
class Scripted(BaseModel):
    model_config = ConfigDict(extra="forbid")
    tremor: Annotated[float, Field(ge=0.0, le=0.01)] = 0.0
    seed: Annotated[int, Field(ge=0)] = 0
    rate: Annotated[float, Field(ge=10.0, le=10_000.0)] = 100.0


class Samples(BaseModel):
    model_config = ConfigDict(extra="forbid")
    t: list[float]
    poses: list[list[float]]
    grip: list[float]


class DemoFile(BaseModel):
    model_config = ConfigDict(extra="forbid")
    format: Literal["csv", "npz"]
    data_base64: str


class DemonstrationUpload(BaseModel):
    """Exactly one of ``scripted``, ``samples`` or ``file``."""

    model_config = ConfigDict(extra="forbid")
    object: ObjectKindName = "box"
    object_pose: list[float] | None = Field(None, description="default: where the local model has it")
    scripted: Scripted | None = None
    samples: Samples | None = None
    file: DemoFile | None = None
    task: dict[str, Any] | None = Field(None, description="TaskSettings fields overriding the defaults")
    task_kind: TaskName | None = Field(
        None, description="grasp, place or tower: cut the demonstration into the task's steps"
    )


@dataclass(frozen=True)
class Prepared:
    """An upload turned into a JobRequest: its wire bytes, the raw size of the demonstration, its source."""

    request: bytes
    raw_bytes: int
    source: str


def prepare(
    content_type: str,
    body: bytes | Path,
    object_kind: str | None,
    learner: str | None,
    task: dict[str, Any],
    poses: dict[str, list[float]],
    n_basis: int,
    task_kind: str | None = None,
) -> Prepared:
    """One upload as an encoded JobRequest (or :class:`Refused`): ``task`` the default task settings
    (JSON), ``poses`` where the operator's local model has each object (the default ``object_pose``);
    ``body`` the bytes or the file holding them; ``task_kind`` the query string's (for raw bodies)."""
    try:
        if isinstance(body, Path):
            body = body.read_bytes()
        settings = TaskSettings.model_validate(task)
        return _prepare(content_type, body, object_kind, learner, settings, poses, n_basis, task_kind)
    except Refused:
        raise
    except Exception as exc:  # a parser bug must not be a 500, nor kill the worker; it is logged
        log.exception("could not prepare an upload")
        raise Refused(422, f"could not read the upload: {type(exc).__name__}: {exc}") from None


def _prepare(
    content_type: str,
    body: bytes,
    object_kind: str | None,
    learner: str | None,
    base_task: TaskSettings,
    poses: dict[str, list[float]],
    n_basis: int,
    task_kind: str | None = None,
) -> Prepared:
    ctype = content_type.split(";")[0].strip().lower()
    if ctype in ("text/csv", "application/x-npz", "application/octet-stream"):
        kind = _task_kind(task_kind)
        demo = _parse_file("csv" if ctype == "text/csv" else "npz", body)
        task = _task({"learner": learner} if learner else None, base_task)
        if kind is not None:
            return _encode_task(demo, kind, task, poses, n_basis, f"upload:{ctype}")
        return _encode(demo, object_kind or "box", None, task, poses, n_basis, f"upload:{ctype}")
    if ctype == "multipart/form-data":
        return _prepare_form(content_type, body, object_kind, learner, base_task, poses, n_basis, task_kind)
    try:
        upload = DemonstrationUpload.model_validate_json(body or b"{}")
    except ValidationError as exc:
        raise Refused(422, f"bad upload: {_errors(exc)}") from None
    kind = _task_kind(upload.task_kind or task_kind)
    if kind is not None and upload.object_pose is not None:
        raise Refused(
            422,
            "object_pose is for a single grasp; a task's steps are encoded against the local model's poses",
        )
    demo, source = _demo_from(upload, poses, kind)
    task = _task(upload.task, base_task)
    if kind is not None:
        return _encode_task(demo, kind, task, poses, n_basis, source)
    return _encode(demo, upload.object, upload.object_pose, task, poses, n_basis, source)


def _task_kind(value: str | None) -> str | None:
    """``value`` as a registered task name (``None``: the single grasp of old), 422 otherwise."""
    if value is None or value == "":
        return None
    if value not in TASKS.names():
        raise Refused(422, f"task_kind must be one of {', '.join(TASKS.names())}, got {value[:40]!r}")
    return value


def _demo_from(
    upload: DemonstrationUpload, poses: dict[str, list[float]], task_kind: str | None = None
) -> tuple[Demonstration, str]:
    given = [name for name in ("scripted", "samples", "file") if getattr(upload, name) is not None]
    if len(given) != 1:
        raise Refused(422, f"give exactly one of scripted, samples or file (got {given or 'none'})")
    try:
        if upload.scripted is not None and task_kind is not None:
            s = upload.scripted
            rng = np.random.default_rng(s.seed)
            made = scripted_task_demo(
                task_kind, _scene_poses(poses), target=upload.object, tremor=s.tremor, rng=rng, rate=s.rate
            )
            return made.demo, f"scripted:{task_kind}"
        if upload.scripted is not None:
            s = upload.scripted
            seen = poses[resolve_object(upload.object)] if upload.object_pose is None else upload.object_pose
            pose = check_pose("object_pose", seen, workspace=True)
            rng = np.random.default_rng(s.seed)
            return scripted_demo(upload.object, pose, tremor=s.tremor, rng=rng, rate=s.rate), "scripted"
        if upload.samples is not None:
            return from_arrays(upload.samples.t, upload.samples.poses, upload.samples.grip), "samples"
        assert upload.file is not None
        try:
            data = base64.b64decode(upload.file.data_base64, validate=True)
        except (binascii.Error, ValueError):
            raise Refused(422, "file.data_base64 is not valid base64") from None
        return _parse_file(upload.file.format, data), f"file:{upload.file.format}"
    except DemoTooLarge as exc:
        raise Refused(413, f"demonstration too large: {exc}") from None
    except (DemoFormatError, ValueError) as exc:
        raise Refused(422, f"unusable demonstration: {exc}") from None


def _parse_file(kind: str, data: bytes) -> Demonstration:
    """A CSV or NPZ demonstration; whatever the parsers choke on (a CSV the csv module refuses, a .npy
    instead of an .npz, ragged columns) is the upload's fault: 422; one over the limits (rows, declared
    shapes, decompressed size) 413."""
    try:
        return parse_csv(data) if kind == "csv" else parse_npz(data)
    except DemoTooLarge as exc:
        raise Refused(413, f"demonstration too large: {exc}") from None
    except DemoFormatError as exc:
        raise Refused(422, f"unusable demonstration: {exc}") from None


def _errors(exc: ValidationError) -> str:
    """A validation error's problems by field, without the input values (a bad upload is not echoed)."""
    return "; ".join(
        f"{'.'.join(str(p) for p in e['loc']) or 'body'}: {e['msg']}"
        for e in exc.errors(include_input=False, include_url=False)[:10]
    )


def _task(fields: dict[str, Any] | None, default: TaskSettings) -> TaskSettings:
    if not fields:
        return default
    try:
        return TaskSettings.model_validate({**default.model_dump(), **fields})
    except ValueError as exc:
        raise Refused(422, f"bad task settings: {exc}") from None


def _prepare_form(
    content_type: str,
    body: bytes,
    object_kind: str | None,
    learner: str | None,
    base_task: TaskSettings,
    poses: dict[str, list[float]],
    n_basis: int,
    task_kind: str | None = None,
) -> Prepared:
    """A multipart form: the ``file`` part (CSV or NPZ), ``object``, ``learner`` and ``task_kind`` as
    fields or in the query string."""
    try:
        parts = parse_multipart(body, content_type)
    except UploadError as exc:
        raise Refused(422, f"bad multipart upload: {exc}") from None
    file = parts.get("file")
    if file is None:
        raise Refused(
            422, f"the form has no 'file' part (got {sorted(parts) or 'none'}): send -F file=@demo.csv"
        )
    fields = {name: p.data.decode("utf-8", "replace").strip() for name, p in parts.items() if name != "file"}
    kind = fields.get("object") or object_kind or "box"
    if kind not in OBJECT_KINDS.names():
        raise Refused(422, f"object must be one of {', '.join(OBJECT_KINDS.names())}, got {kind[:40]!r}")
    chosen = fields.get("learner") or learner
    task = _task({"learner": chosen} if chosen else None, base_task)
    steps = _task_kind(fields.get("task_kind") or task_kind)
    fmt = file_format(file.filename, file.content_type, file.data)
    demo = _parse_file(fmt, file.data)
    if steps is not None:
        return _encode_task(demo, steps, task, poses, n_basis, f"form:{fmt}")
    return _encode(demo, kind, None, task, poses, n_basis, f"form:{fmt}")


def _encode(
    demo: Demonstration,
    kind: str,
    pose: list[float] | None,
    task: TaskSettings,
    poses: dict[str, list[float]],
    n_basis: int,
    source: str,
) -> Prepared:
    """The demonstration encoded against ``pose`` (default: where the local model has the object)."""
    try:
        seen = poses[resolve_object(kind)] if pose is None else pose
        checked = check_pose("object_pose", seen, workspace=True)
    except PoseError as exc:
        raise Refused(422, str(exc)) from None
    try:
        request = encode_job(demo, kind, checked, task=task, n_basis=n_basis)
    except (DemoFormatError, ValueError) as exc:
        raise Refused(422, f"unusable demonstration: {exc}") from None
    return Prepared(codec.encode(request, max_size=1 << 24), int(demo.times.size * 8 * 8), source)


def _scene_poses(poses: dict[str, list[float]]) -> dict[str, Any]:
    """Every scene body's pose for the cutter: the local model's objects, the pads where they stand (the
    local model does not track the pads; they do not move)."""
    return {name: PADS[name].default_pose for name in PADS} | dict(poses)


def _encode_task(
    demo: Demonstration,
    task_kind: str,
    task: TaskSettings,
    poses: dict[str, list[float]],
    n_basis: int,
    source: str,
) -> Prepared:
    """The demonstration cut into ``task_kind``'s steps and encoded (``input_station.steps``): 422 with
    the cutter's reason (``no_grip_change``, ``open_before_close``, ``unknown_reference``,
    ``too_many_steps``, ...) when it cannot be that task."""
    try:
        check_poses("the demonstration's poses", demo.poses, workspace=True, slack=RECORDING_SLACK)
        request = encode_task(demo, _scene_poses(poses), task_kind=task_kind, task=task, n_basis=n_basis)
    except PoseError as exc:
        raise Refused(422, f"unusable demonstration: {exc}") from None
    except TaskError as exc:
        raise Refused(422, f"not a {task_kind} task: {exc.reason}: {exc}") from None
    except (DemoFormatError, ValueError) as exc:
        raise Refused(422, f"unusable demonstration: {exc}") from None
    return Prepared(codec.encode(request, max_size=1 << 24), int(demo.times.size * 8 * 8), source)


def decode_prepared(prepared: Prepared) -> JobRequest:
    """The JobRequest a :class:`Prepared` carries."""
    return codec.decode(prepared.request, expect=JobRequest, max_size=max(len(prepared.request), 1))


def _ready() -> bool:
    """Run in the worker to have it import everything :func:`prepare` needs before the first upload."""
    return True


class UploadWorker:
    """:func:`prepare` in one spawned process, kept for the station's life; thread-safe. :meth:`warm`
    starts it ahead of the first upload (its imports take seconds on a loaded machine)."""

    def __init__(self, timeout: float = 600.0) -> None:
        self.timeout = timeout
        self._pool: ProcessPoolExecutor | None = None
        self._lock = threading.Lock()
        self._closed = False

    def _executor(self) -> ProcessPoolExecutor:
        with self._lock:
            if self._closed:
                raise Refused(503, "the input station is shutting down")
            if self._pool is None:
                self._pool = ProcessPoolExecutor(
                    max_workers=1, mp_context=multiprocessing.get_context("spawn")
                )
            return self._pool

    def warm(self) -> None:
        """Start the worker process now, without waiting for it."""
        self._executor().submit(_ready)

    def prepare(
        self,
        content_type: str,
        body: bytes | Path,
        object_kind: str | None,
        learner: str | None,
        task: TaskSettings,
        poses: dict[str, list[float]],
        n_basis: int,
        task_kind: str | None = None,
    ) -> Prepared:
        """:func:`prepare` in the worker process, or here for a small body (:class:`Refused` as it
        raises it)."""
        settings = task.model_dump(mode="json")
        args = (content_type, body, object_kind, learner, settings, poses, n_basis, task_kind)
        size = body.stat().st_size if isinstance(body, Path) else len(body)
        if size <= INLINE_BYTES:
            return prepare(*args)
        pool = self._executor()
        try:
            return pool.submit(prepare, *args).result(timeout=self.timeout)
        except BrokenProcessPool:
            with self._lock:
                if self._pool is pool:
                    self._pool = None  # the next upload gets a fresh process
            log.error("the upload parser process died; it is replaced")
            raise Refused(422, "the upload could not be read: its parser process died") from None

    def close(self) -> None:
        with self._lock:
            self._closed = True
            pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
