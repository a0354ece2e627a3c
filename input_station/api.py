"""The input station's HTTP API: submit demonstrations, watch the delayed view of jobs.

- ``POST /demonstrations`` (token): a JSON body naming the object and either ``scripted`` (the scripted
  operator makes the demonstration against the local model), ``samples`` (arrays inline) or ``file``
  (a CSV or NPZ file, base64) — or a raw CSV (``text/csv``) / NPZ (``application/x-npz``) body with the
  object in the query string. The demonstration is encoded, stored and sent; the answer is the new job.
- ``GET /jobs``, ``GET /jobs/{id}``: jobs as the operator sees them, delayed by the link.
- ``POST /jobs/{id}/cancel`` (token).
- ``GET /health``: the remote site's reachability, counters, the local model.
- ``GET /`` and ``GET /display/...``: the predictive display (:mod:`input_station.display`).
"""

from __future__ import annotations

import base64
import binascii
from typing import Annotated, Any, Literal, Protocol

import numpy as np
from fastapi import APIRouter, Depends, FastAPI, HTTPException, Query, Request
from pydantic import BaseModel, ConfigDict, Field

from common.messages import TaskSettings
from common.operator import Demonstration, scripted_demo
from common.service import bearer_guard
from common.vocabulary import ObjectKindName
from input_station.demos import MAX_FILE_BYTES, DemoFormatError, from_arrays, parse_csv, parse_npz
from input_station.display import create_router as create_display_router
from input_station.local_model import LocalModel
from input_station.store import InputJob, InputStore


class InputControl(Protocol):
    store: InputStore
    model: LocalModel

    def submit(
        self,
        demo: Demonstration,
        object_kind: str,
        object_pose: Any = None,
        task: TaskSettings | None = None,
        *,
        source: str = "api",
    ) -> InputJob: ...

    def cancel(self, job_id: str, reason: str) -> InputJob | None: ...

    def job_view(self, job: InputJob) -> dict[str, Any]: ...

    def health(self) -> dict[str, Any]: ...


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


class SubmittedJob(BaseModel):
    job_id: str
    request_bytes: int
    raw_bytes: int
    object_kind: str
    object_pose: list[float]


def _demo_from(upload: DemonstrationUpload, model: LocalModel) -> tuple[Demonstration, str]:
    given = [name for name in ("scripted", "samples", "file") if getattr(upload, name) is not None]
    if len(given) != 1:
        raise HTTPException(422, f"give exactly one of scripted, samples or file (got {given or 'none'})")
    try:
        if upload.scripted is not None:
            s = upload.scripted
            pose = model.pose(upload.object) if upload.object_pose is None else np.asarray(upload.object_pose)
            rng = np.random.default_rng(s.seed)
            return scripted_demo(upload.object, pose, tremor=s.tremor, rng=rng, rate=s.rate), "scripted"
        if upload.samples is not None:
            return from_arrays(upload.samples.t, upload.samples.poses, upload.samples.grip), "samples"
        assert upload.file is not None
        try:
            data = base64.b64decode(upload.file.data_base64, validate=True)
        except (binascii.Error, ValueError):
            raise HTTPException(422, "file.data_base64 is not valid base64") from None
        return _parse_file(upload.file.format, data), f"file:{upload.file.format}"
    except (DemoFormatError, ValueError) as exc:
        raise HTTPException(422, f"unusable demonstration: {exc}") from None


def _parse_file(kind: str, data: bytes) -> Demonstration:
    """A CSV or NPZ demonstration; whatever the parsers choke on (a CSV the csv module refuses, a .npy
    instead of an .npz, ragged columns) is the upload's fault: 422."""
    try:
        return parse_csv(data) if kind == "csv" else parse_npz(data)
    except DemoFormatError as exc:
        raise HTTPException(422, f"unusable demonstration: {exc}") from None


def _task(fields: dict[str, Any] | None, default: TaskSettings) -> TaskSettings:
    if not fields:
        return default
    try:
        return TaskSettings.model_validate({**default.model_dump(), **fields})
    except ValueError as exc:
        raise HTTPException(422, f"bad task settings: {exc}") from None


def create_app(control: InputControl, token: str = "", default_task: TaskSettings | None = None) -> FastAPI:
    app = FastAPI(
        title="mmt input station",
        description="Demonstrations in; the delayed view of the avatar's jobs out.",
        version="1",
    )
    guard = bearer_guard(token)
    jobs = APIRouter(prefix="/jobs", tags=["jobs"])
    base_task = default_task or TaskSettings()

    def submitted(job: InputJob) -> SubmittedJob:
        return SubmittedJob(
            job_id=job.job_id,
            request_bytes=int(job.meta["request_bytes"]),
            raw_bytes=int(job.meta.get("raw_bytes", 0)),
            object_kind=str(job.meta["object_kind"]),
            object_pose=list(job.meta["object_pose"]),
        )

    @app.post(
        "/demonstrations",
        response_model=SubmittedJob,
        status_code=201,
        tags=["demonstrations"],
        dependencies=[Depends(guard)],
    )
    async def post_demonstration(
        request: Request,
        object: Annotated[ObjectKindName | None, Query(description="for raw file bodies")] = None,
        learner: Annotated[str | None, Query(description="for raw file bodies")] = None,
    ) -> SubmittedJob:
        ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
        body = await request.body()
        if len(body) > MAX_FILE_BYTES:
            raise HTTPException(413, f"body over {MAX_FILE_BYTES} bytes")
        if ctype in ("text/csv", "application/x-npz", "application/octet-stream"):
            demo = _parse_file("csv" if ctype == "text/csv" else "npz", body)
            task = _task({"learner": learner} if learner else None, base_task)
            kind = object or "box"
            job = _submit(control, demo, kind, None, task, f"upload:{ctype}")
            return submitted(job)
        try:
            upload = DemonstrationUpload.model_validate_json(body or b"{}")
        except ValueError as exc:
            raise HTTPException(422, f"bad upload: {exc}") from None
        demo, source = _demo_from(upload, control.model)
        job = _submit(control, demo, upload.object, upload.object_pose, _task(upload.task, base_task), source)
        return submitted(job)

    @jobs.get("")
    def list_jobs() -> list[dict[str, Any]]:
        return [control.job_view(j) for j in control.store.jobs()]

    @jobs.get("/{job_id}")
    def get_job(job_id: str) -> dict[str, Any]:
        job = control.store.get(job_id)
        if job is None:
            raise HTTPException(404, f"no job {job_id}")
        return control.job_view(job)

    @jobs.post("/{job_id}/cancel", dependencies=[Depends(guard)])
    def cancel_job(job_id: str) -> dict[str, Any]:
        job = control.cancel(job_id, "cancelled by the operator over HTTP")
        if job is None:
            raise HTTPException(404, f"no job {job_id}")
        return control.job_view(job)

    @app.get("/health", tags=["service"])
    def health() -> dict[str, Any]:
        return control.health()

    app.include_router(jobs)
    app.include_router(create_display_router(control))  # GET /, /display/*: the predictive display
    return app


def _submit(
    control: InputControl,
    demo: Demonstration,
    kind: str,
    pose: list[float] | None,
    task: TaskSettings,
    source: str,
) -> InputJob:
    if pose is not None and (len(pose) != 6 or not np.all(np.isfinite(pose))):
        raise HTTPException(422, "object_pose must be six finite numbers")
    try:
        return control.submit(demo, kind, pose, task, source=source)
    except (DemoFormatError, ValueError) as exc:
        raise HTTPException(422, f"unusable demonstration: {exc}") from None
