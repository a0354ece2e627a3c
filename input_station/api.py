"""The input station's HTTP API: submit demonstrations, watch the delayed view of jobs.

- ``POST /demonstrations`` (token): a JSON body naming the object and either ``scripted`` (the scripted
  operator makes the demonstration against the local model), ``samples`` (arrays inline) or ``file``
  (a CSV or NPZ file, base64) — or a raw CSV (``text/csv``) / NPZ (``application/x-npz``) body with the
  object in the query string — or a multipart form (``curl -F file=@demo.csv -F object=box``) whose
  ``file`` part is a CSV or NPZ file. The demonstration is encoded, stored and sent; the answer is the
  new job. ``task_kind`` (``place``, ``tower``, ``grasp``; JSON field, query parameter or form field)
  cuts it into the task's steps where the grip changes (:mod:`input_station.steps`); a demonstration that
  cannot be that task is 422 with the reason. The job's ``task_kind`` and ``steps`` (kind and reference
  object of each) are in the answer and in the job's ``meta``. Bodies are capped as they stream in
  (413); parsing and encoding run in a separate process (:mod:`input_station.uploads`), one upload at a
  time, so the station keeps answering (``/health``, the display, the device) during a large upload. A
  file over the limits is 413, an unusable one 422, with the reason and never an echo of the body.
- ``GET /jobs``, ``GET /jobs/{id}``: jobs as the operator sees them, delayed by the link.
- ``POST /jobs/{id}/cancel`` (token).
- ``GET /health``: the remote site's reachability, counters, the local model.
- ``GET /`` and ``/console/...``: the operator console (:mod:`input_station.console`).
"""

from __future__ import annotations

from functools import partial
from pathlib import Path
from typing import Annotated, Any, Protocol

import anyio
from fastapi import APIRouter, Depends, FastAPI, HTTPException, Query, Request
from pydantic import BaseModel

from common.messages import TaskSettings
from common.scripted_operator import Demonstration
from common.service import bearer_guard
from common.vocabulary import ObjectKindName
from input_station.console import create_router as create_console_router
from input_station.demo_files import MAX_FILE_BYTES
from input_station.local_model import LocalModel
from input_station.store import InputJob, InputStore
from input_station.uploads import MULTIPART_OVERHEAD, DemonstrationUpload, Refused, spool_body

__all__ = ["DemonstrationUpload", "InputControl", "SubmittedJob", "create_app"]  # the upload's JSON model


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

    def submit_upload(
        self,
        content_type: str,
        body: Path,
        object_kind: str | None,
        learner: str | None,
        task: TaskSettings,
        task_kind: str | None = None,
    ) -> InputJob: ...

    def cancel(self, job_id: str, reason: str) -> InputJob | None: ...

    def job_view(self, job: InputJob) -> dict[str, Any]: ...

    def health(self) -> dict[str, Any]: ...


class SubmittedJob(BaseModel):
    job_id: str
    request_bytes: int
    raw_bytes: int
    object_kind: str
    object_pose: list[float]
    task_kind: str = "grasp"
    steps: list[dict[str, str]] = []
    """Each step's ``kind`` and ``reference`` object (a single grasp: its one step)."""


def create_app(control: InputControl, token: str = "", default_task: TaskSettings | None = None) -> FastAPI:
    app = FastAPI(
        title="mmt input station",
        description="Demonstrations in; the delayed view of the avatar's jobs out.",
        version="1",
    )
    guard = bearer_guard(token)
    jobs = APIRouter(prefix="/jobs", tags=["jobs"])
    base_task = default_task or TaskSettings()
    uploads = anyio.CapacityLimiter(1)  # one upload parsed at a time: memory is bounded by one body

    def submitted(job: InputJob) -> SubmittedJob:
        return SubmittedJob(
            job_id=job.job_id,
            request_bytes=int(job.meta["request_bytes"]),
            raw_bytes=int(job.meta.get("raw_bytes", 0)),
            object_kind=str(job.meta["object_kind"]),
            object_pose=list(job.meta["object_pose"]),
            task_kind=str(job.meta.get("task_kind", "grasp")),
            steps=list(job.meta.get("steps", [])),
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
        task_kind: Annotated[
            str | None, Query(description="grasp, place or tower: cut into the task's steps")
        ] = None,
    ) -> SubmittedJob:
        ctype = request.headers.get("content-type", "")
        multipart = ctype.split(";")[0].strip().lower() == "multipart/form-data"
        body = await spool_body(request, MAX_FILE_BYTES + (MULTIPART_OVERHEAD if multipart else 0))
        work = partial(control.submit_upload, ctype, body, object, learner, base_task, task_kind)
        try:
            job = await anyio.to_thread.run_sync(work, limiter=uploads)
        except Refused as exc:
            raise HTTPException(exc.status, exc.detail) from None
        finally:
            body.unlink(missing_ok=True)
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
    app.include_router(create_console_router(control, token))  # GET /, /console/*: the operator console
    return app
