"""The avatar's HTTP API: the truth about jobs at the remote site.

Read-only routes are open (the API binds to loopback by default); routes that change state need the bearer
token from the config. Routes are thin: they read the job store or ask the daemon through
:class:`AvatarControl`, and never wait for a job to progress, so the server stays responsive while a job
learns.

- ``GET /health``: the daemon's state, the queue, the operator site's reachability (heartbeats).
- ``GET /jobs``: every job in arrival order with its queue position.
- ``GET /jobs/{id}``: one job: state, updates, costs, fingers, timings, attempts, error.
- ``GET /jobs/{id}/events``: its history.
- ``GET /jobs/{id}/render``: a PNG strip of the job's deployed (or last planned) grasp, re-simulated
  (:mod:`avatar_station.render`); 409 while the job has planned nothing, 503 when this host cannot create
  an offscreen GL context; any other failure to draw is an error (500).
  Drawn in a worker thread, so the server keeps answering meanwhile.
- ``POST /jobs/{id}/cancel``: stop a job (token).
- ``GET /metrics``: Prometheus text format.
- ``GET /docs``: OpenAPI.
"""

from __future__ import annotations

import logging
from typing import Annotated, Protocol

import anyio.to_thread
from fastapi import APIRouter, Depends, FastAPI, HTTPException, Response
from pydantic import BaseModel, Field

from avatar_station.render import NoTrajectory, RenderFailed, RenderUnavailable
from avatar_station.store import JobRecord, JobStore
from common.records import EventView, Health, JobView
from common.service import bearer_guard

log = logging.getLogger(__name__)


class AvatarControl(Protocol):
    """What the API needs from the daemon besides the store."""

    store: JobStore

    def health(self) -> Health: ...

    def cancel(self, job_id: str, reason: str) -> JobRecord | None: ...

    def metrics(self) -> str: ...

    def render(self, job_id: str) -> bytes:
        """A PNG of the job's last planned grasp (``KeyError``: no such job; ``NoTrajectory``,
        ``RenderUnavailable``: no GL context here; anything else is an error)."""
        ...


class CancelRequest(BaseModel):
    reason: Annotated[str, Field(max_length=500)] = "cancelled over HTTP"


def _positions(store: JobStore) -> dict[str, int]:
    return {rec.job_id: i for i, rec in enumerate(store.unfinished())}


def _view(rec: JobRecord, positions: dict[str, int]) -> JobView:
    return JobView(
        job_id=rec.job_id,
        state=rec.state,
        seq=rec.seq,
        arrival=rec.arrival,
        queue_position=positions.get(rec.job_id),
        received_at=rec.received_at,
        updated_at=rec.updated_at,
        result_acknowledged=rec.result_acked,
        summary=rec.summary,
        step=rec.summary.step,
        steps=rec.summary.steps,
        unreadable=sorted(rec.summary.unreadable),
    )


def create_app(control: AvatarControl, token: str = "") -> FastAPI:
    app = FastAPI(
        title="mmt avatar station",
        description="Job status at the remote site: decoding, simulation checks, learning, deployment.",
        version="1",
    )
    guard = bearer_guard(token)
    jobs = APIRouter(prefix="/jobs", tags=["jobs"])

    @app.get("/health", response_model=Health, tags=["service"])
    def health() -> Health:
        return control.health()

    @app.get("/metrics", tags=["service"], response_class=Response)
    def metrics() -> Response:
        return Response(control.metrics(), media_type="text/plain; version=0.0.4; charset=utf-8")

    @jobs.get("", response_model=list[JobView])
    def list_jobs(
        state: str | None = None, limit: Annotated[int, Field(ge=1, le=10000)] = 1000
    ) -> list[JobView]:
        positions = _positions(control.store)
        return [_view(r, positions) for r in control.store.jobs(state=state, limit=limit)]

    @jobs.get("/{job_id}", response_model=JobView)
    def get_job(job_id: str) -> JobView:
        rec = control.store.get(job_id)
        if rec is None:
            raise HTTPException(404, f"no job {job_id}")
        return _view(rec, _positions(control.store))

    @jobs.get("/{job_id}/events", response_model=list[EventView])
    def job_events(job_id: str) -> list[EventView]:
        if control.store.get(job_id) is None:
            raise HTTPException(404, f"no job {job_id}")
        return [
            EventView(seq=e.seq, t=e.t, state=e.state, kind=e.kind, data=e.data)
            for e in control.store.events(job_id)
        ]

    @jobs.get(
        "/{job_id}/render",
        response_class=Response,
        responses={
            200: {"content": {"image/png": {}}, "description": "a strip of five moments of the grasp"},
            404: {"description": "no such job"},
            409: {"description": "the job has no planned trajectory yet"},
            503: {"description": "this host cannot create an offscreen GL context (the reason is given)"},
        },
    )
    async def render_job(job_id: str) -> Response:
        try:
            png = await anyio.to_thread.run_sync(control.render, job_id)
        except KeyError:
            raise HTTPException(404, f"no job {job_id}") from None
        except NoTrajectory as exc:
            raise HTTPException(409, str(exc)) from None
        except RenderUnavailable as exc:
            raise HTTPException(503, f"cannot render here: {exc}") from None
        except Exception as exc:  # an error, not "cannot render": a 500 that names it; the API goes on
            log.exception("rendering job %s failed", job_id)
            reason = str(exc) if isinstance(exc, RenderFailed) else f"{type(exc).__name__}: {exc}"
            raise HTTPException(500, f"rendering failed: {reason}") from None
        return Response(png, media_type="image/png")

    @jobs.post("/{job_id}/cancel", response_model=JobView, dependencies=[Depends(guard)])
    def cancel_job(job_id: str, body: CancelRequest | None = None) -> JobView:
        rec = control.cancel(job_id, (body or CancelRequest()).reason)
        if rec is None:
            raise HTTPException(404, f"no job {job_id}")
        return _view(rec, _positions(control.store))

    app.include_router(jobs)
    return app
