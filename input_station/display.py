"""The predictive display: what the operator's model shows now beside what the remote site last reported.

Served by the input station's HTTP API (read-only routes, no token):

- ``GET /``: the page (``input_station/static/index.html`` with ``display.js``): two 3-D views drawn on
  canvases from the scene's own geoms — the **local model now** (the virtual hand where the god-object is,
  the device's position and the force when it presses into a surface, the objects where the haptic scene
  has them) and the **remote world as last reported** (the objects at the WorldState poses, marked with
  the report's age) — and the jobs with their delayed states and learning progress, the link and the
  haptic loop's latency beside the link's round trip.
- ``GET /display/state``: the same snapshot as JSON (:func:`snapshot`).
- ``GET /display/events``: the snapshot as server-sent events (``event: state``), ``hz`` per second
  (default 5, at most 30), until the client goes away or the station stops.
- ``GET /static/{name}``: the page's assets.

A snapshot's geoms are ``{type, part, size, rgba, pos, mat}`` with MuJoCo's conventions (``size`` as in
``geom_size``: half extents; ``mat`` the row-major world rotation), computed by
:meth:`input_station.haptics.HapticRenderer.frame` on its own ``MjData``, in a worker thread, never in the
event loop or a Zenoh callback.
"""

from __future__ import annotations

import asyncio
import json
import time
from importlib import resources
from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Query, Request
from fastapi.responses import HTMLResponse, Response, StreamingResponse
from starlette.concurrency import run_in_threadpool

ASSETS = {"index.html": "text/html", "display.js": "text/javascript", "display.css": "text/css"}
MAX_JOBS = 8


def _asset(name: str) -> bytes:
    return resources.files("input_station").joinpath("static", name).read_bytes()


class _Frames:
    """A renderer for frames when the station runs without the device stream (built on first use)."""

    renderer: Any = None

    @classmethod
    def get(cls, control: Any) -> Any:
        device = getattr(control, "device", None)
        if device is not None:
            return device.haptics.renderer
        if cls.renderer is None:
            from input_station.haptics import HapticRenderer

            cls.renderer = HapticRenderer()
        return cls.renderer


def _job_view(job: Any, now: float) -> dict[str, Any]:
    status = job.status or {}
    result = job.result or {}
    sent = status.get("sent_at")
    return {
        "job_id": job.job_id,
        "state": job.state,
        "object_kind": job.meta.get("object_kind"),
        "source": job.meta.get("source"),
        "learner": job.meta.get("learner"),
        "created_at": job.created_at,
        "sent_at": job.sent_at,
        "acknowledged": job.acked_at is not None,
        "update_count": status.get("update_count", 0),
        "best_cost": status.get("best_cost"),
        "fingers": result.get("fingers", status.get("fingers")),
        "error": result.get("error", status.get("error")),
        "final": job.result is not None,
        "status_age_s": None if sent is None else now - float(sent),
        "received_age_s": None if job.status_at is None else now - job.status_at,
    }


def snapshot(control: Any) -> dict[str, Any]:
    """Everything the page draws: the local model now, the remote world as reported, jobs, link."""
    now = time.time()
    health = control.health()
    world = control.model.snapshot()
    device = health.get("device")
    renderer = _Frames.get(control)
    hand = None if device is None else device.get("proxy")
    if hand is None:  # no device has spoken yet: the hand where demonstrations start
        from common.scene import DEFAULT_HAND_POSE

        hand = [float(v) for v in DEFAULT_HAND_POSE]
    grip = 0.0 if device is None else float(device.get("grip") or 0.0)
    local_objects = None if device is None else device.get("objects")
    jobs = control.store.jobs()[-MAX_JOBS:]
    views = []
    for job in reversed(jobs):
        v = _job_view(job, now)
        v["history"] = [
            {"state": h["state"], "age_s": now - h["received_at"]} for h in control.store.views(job.job_id)
        ]
        views.append(v)
    max_updates = getattr(getattr(getattr(control, "config", None), "task", None), "max_updates", 100)
    return {
        "t": now,
        "site": health.get("site"),
        "link": {
            "reachable": bool((health.get("peer") or {}).get("reachable")),
            "expected_delay_s": health.get("expected_delay_s"),
            "direct_rtt_s": 2 * float(health.get("expected_delay_s") or 0.0),
            "awaiting_ack": health.get("awaiting_ack"),
        },
        "local": {
            "geoms": renderer.frame(hand, grip, local_objects),
            "device": device,
        },
        "remote": {
            "geoms": renderer.frame(None, 0.0, world["objects"]),
            "world_seq": world["world_seq"],
            "report_age_s": world["report_age_s"],
            "received_age_s": world["received_age_s"],
        },
        "jobs": views,
        "max_updates": max_updates,
    }


def create_router(control: Any) -> APIRouter:
    """The display's routes for an input station (``control`` as in :mod:`input_station.api`)."""
    router = APIRouter(tags=["display"])

    @router.get("/", response_class=HTMLResponse, include_in_schema=False)
    def page() -> HTMLResponse:
        return HTMLResponse(_asset("index.html"))

    @router.get("/static/{name}", include_in_schema=False)
    def asset(name: str) -> Response:
        if name not in ASSETS:
            raise HTTPException(404, f"no asset {name}")
        return Response(_asset(name), media_type=ASSETS[name], headers={"Cache-Control": "no-cache"})

    @router.get("/display/state")
    def state() -> dict[str, Any]:
        return snapshot(control)

    @router.get("/display/events")
    async def events(
        request: Request, hz: Annotated[float, Query(gt=0.0, le=30.0)] = 5.0
    ) -> StreamingResponse:
        stop = getattr(control, "stop_event", None)

        async def stream() -> Any:
            yield "retry: 1000\n\n"
            while not (stop is not None and stop.is_set()):
                if await request.is_disconnected():
                    return
                data = await run_in_threadpool(snapshot, control)
                yield f"event: state\ndata: {json.dumps(data, separators=(',', ':'))}\n\n"
                await asyncio.sleep(1.0 / hz)

        return StreamingResponse(
            stream(),
            media_type="text/event-stream",
            headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
        )

    return router
