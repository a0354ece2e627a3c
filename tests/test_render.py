"""GET /jobs/{id}/render: a PNG strip of a job's deployed grasp, from the real avatar daemon.

The first test runs the three daemons as a scenario does (subprocesses, the ``lan`` link, the farm in
process): a scripted box job is deployed, its picture is fetched over HTTP, an unknown job is 404 and a
job the avatar rejected (so it never planned) is 409. The second runs an :class:`AvatarDaemon` in this
process with its real store and pipeline behind the real FastAPI app: 409 while a job is queued, 503 with
the reason when the host cannot create a GL context (``MUJOCO_GL=disable`` for the renderer's child
process), the other routes still answering, then 200 once drawing works, and the same picture again from
a renderer that has no cache. A render that fails for any other reason (here: a corrupt policy in the
store) is a 500 naming the error, never "cannot render here".

Skips: only a 503 "cannot render here" (no GL context) skips, and under ``CI=true`` that fails too
(``tests/conftest.py``): the setup installs Mesa's EGL.
"""

from __future__ import annotations

import json
import time
import urllib.error
import urllib.request
import uuid
from pathlib import Path

import pytest

from avatar_station.config import AvatarConfig
from avatar_station.daemon import AvatarDaemon
from avatar_station.render import JobRenderer
from common import codec, keys
from common.messages import JobRequest
from common.render import FRAME_SIZE, GAP, STRIP_MOMENTS
from common.scripted_operator import scripted_demo
from common.transport import Received, Transport
from common.zenoh_config import ZenohSettings, wait_matching
from input_station.demo_files import encode_job
from input_station.scenario import Stack

PNG = b"\x89PNG\r\n\x1a\n"
STRIP_WIDTH = len(STRIP_MOMENTS) * FRAME_SIZE[1] + (len(STRIP_MOMENTS) - 1) * GAP

pytestmark = pytest.mark.filterwarnings("ignore:Using `httpx` with `starlette.testclient`")


def _get(url: str, timeout: float = 180.0) -> tuple[int, str, bytes]:
    """Status, content type and body of a GET, errors included."""
    try:
        with urllib.request.urlopen(url, timeout=timeout) as resp:
            return resp.status, resp.headers.get("content-type", ""), resp.read()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.headers.get("content-type", ""), exc.read()


def _png_size(data: bytes) -> tuple[int, int]:
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


def _skip_without_gl(status: int, body: bytes) -> None:
    """Skip when the daemon says it cannot create a GL context; any other failure is left to fail."""
    if status == 503 and "cannot render here" in json.loads(body).get("detail", ""):
        pytest.skip(f"no offscreen OpenGL here: {json.loads(body)['detail']}")


def test_render_of_a_deployed_job_on_the_real_daemons(lan_stack: Stack) -> None:
    job_id = lan_stack.submit("box")["job_id"]
    view = lan_stack.follow(job_id, timeout=180)
    assert view["result"]["state"] == "succeeded"
    status, ctype, body = _get(f"{lan_stack.avatar_url}/jobs/{job_id}/render")
    _skip_without_gl(status, body)
    assert status == 200, body[:300]
    assert ctype == "image/png" and body.startswith(PNG)
    assert _png_size(body) == (STRIP_WIDTH, FRAME_SIZE[0])
    again = _get(f"{lan_stack.avatar_url}/jobs/{job_id}/render")
    assert again[0] == 200 and again[2] == body  # served again (from the daemon's cache: see below)

    status, ctype, body = _get(f"{lan_stack.avatar_url}/jobs/{uuid.uuid4()}/render")
    assert status == 404 and ctype.startswith("application/json") and "no job" in json.loads(body)["detail"]


def test_a_rejected_job_has_nothing_to_render(lan_stack: Stack) -> None:
    """A request the avatar refuses (an unknown schema version) is stored as rejected: 409, not a crash."""
    assert lan_stack.layout is not None
    job_id = str(uuid.uuid4())
    good = encode_job(scripted_demo("box"), "box", [0.0, 0.0, 0.035, 0.0, 0.0, 0.0])
    bad = JobRequest.model_construct(**{**dict(good), "schema_version": 99, "job_id": job_id})
    probe = Transport(ZenohSettings(mode="client", connect=[lan_stack.layout.input_endpoint]))
    try:
        pub = probe.publisher(keys.job_request(job_id))
        assert wait_matching(pub, 10.0), "the relay's uplink subscriber is not visible"
        pub.put(codec.encode(bad))
        deadline = time.monotonic() + 60
        while _get(f"{lan_stack.avatar_url}/jobs/{job_id}")[0] != 200 and time.monotonic() < deadline:
            time.sleep(0.2)
    finally:
        probe.close()
    status, ctype, body = _get(f"{lan_stack.avatar_url}/jobs/{job_id}/render")
    assert status == 409 and ctype.startswith("application/json")
    assert "no planned trajectory" in json.loads(body)["detail"]
    assert _get(f"{lan_stack.avatar_url}/health")[0] == 200


def test_render_states_in_process_409_then_503_without_gl_then_200_then_500_when_drawing_fails(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from fastapi.testclient import TestClient

    from avatar_station.api import create_app

    config = AvatarConfig.model_validate({"store": tmp_path / "avatar.sqlite", "farm": {"workers": 0}})
    daemon = AvatarDaemon(config)  # not started: no link, no HTTP server, no threads ...
    daemon.pipeline = daemon.new_pipeline().start()
    daemon._open_robot()  # ... but its robot driver child, which executes the job
    try:
        request = encode_job(scripted_demo("box"), "box", [0.0, 0.0, 0.035, 0.0, 0.0, 0.0])
        payload = codec.encode(request)
        daemon._handle(Received(keys.job_request(request.job_id), payload, len(payload)))
        client = TestClient(create_app(daemon))
        url = f"/jobs/{request.job_id}/render"
        queued = client.get(url)
        assert queued.status_code == 409 and "state received" in queued.json()["detail"]

        daemon.pipeline.run(request.job_id)  # the real pipeline: decode, check, deploy
        assert daemon.store.get(request.job_id).state == "succeeded"  # type: ignore[union-attr]
        monkeypatch.setenv("MUJOCO_GL", "disable")
        blind = client.get(url)
        assert blind.status_code == 503 and "cannot render here" in blind.json()["detail"]
        assert client.get("/health").status_code == 200 and client.get(f"/jobs/{request.job_id}").json()

        monkeypatch.setenv("MUJOCO_GL", "egl")
        drawn = client.get(url)
        _skip_without_gl(drawn.status_code, drawn.content)
        assert drawn.status_code == 200 and drawn.headers["content-type"] == "image/png"
        assert drawn.content.startswith(PNG) and _png_size(drawn.content) == (STRIP_WIDTH, FRAME_SIZE[0])
        # The same grasp, the same picture: drawn again in a new child by a renderer without a cache.
        fresh = JobRenderer(daemon.store, config.world.scene).render(request.job_id)
        assert fresh == drawn.content

        # A picture that fails for another reason than GL is an error (500), not "cannot render here".
        daemon.store.put_artifact(request.job_id, "policy-0", {"weights": "not a DMP"})
        broken = client.get(url)
        assert broken.status_code == 500, broken.text
        detail = broken.json()["detail"]
        assert detail.startswith("rendering failed") and "cannot render" not in detail
        assert client.get("/health").status_code == 200
    finally:
        daemon.pipeline.close()
        daemon.robot.close()
        assert daemon.robot_child is not None
        daemon.robot_child.stop()
        daemon.store.close()
