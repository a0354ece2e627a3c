"""The operator console: its routes on a real input station, and a person teaching a grasp in headless
Chromium.

The browser is Debian's ``chromium``, driven over its DevTools protocol (a WebSocket, with the
``websockets`` package's synchronous client), its WebGL drawn by Chromium's own software renderer
(SwiftShader): no driver binary and no browser download. ``scripts/ensure-chromium.sh`` installs it when it
is missing and ``scripts/ensure-three.sh`` installs three.js (``make install`` runs both); without them the
browser tests skip, which under ``CI=true`` is a failure (``tests/conftest.py``).

The person is synthetic keyboard and mouse input (``Input.dispatchKeyEvent``, ``Input.dispatchMouseEvent``)
that reads only what the page shows (the hand's and the objects' coordinates in the panel, whether the
picture has caught up): it learns which keys move the hand which way by tapping them, records, drives the
hand over the box and down, closes it, lifts, stops, submits, and watches the job's delayed story until
the avatar reports success on the real daemons. Screenshots go to ``out/test-artifacts/`` (or
``$MMT_TEST_ARTIFACTS``); their paths are printed in the test summary.
"""

from __future__ import annotations

import json
import os
import subprocess
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest

from common.scene import GRASP_CLEARANCE
from common.scripted_operator import scripted_task_demo
from common.vocabulary import TASKS
from common.zenoh_config import ZenohSettings, free_loopback_endpoint
from input_station.config import InputConfig, InputHttp
from input_station.console import THREE_DIR, VENDOR
from input_station.daemon import InputDaemon
from input_station.device import DeviceClient
from input_station.recorder import Recording
from input_station.scenario import RunOptions, Stack
from tests.browser import Browser, find_chromium

ROOT = Path(__file__).resolve().parents[1]
TOKEN = "t0ken"


# ---------------------------------------------------------------------------------------------- routes
@pytest.fixture(scope="module")
def station(
    tmp_path_factory: pytest.TempPathFactory, free_port: Callable[[], int]
) -> Iterator[tuple[InputDaemon, str]]:
    """A real input station (no avatar behind it) with the device stream, HTTP on a free port."""
    port = free_port()
    config = InputConfig(
        store=tmp_path_factory.mktemp("console") / "input.sqlite",
        zenoh=ZenohSettings(listen=[free_loopback_endpoint()]),
        http=InputHttp(port=port, token=TOKEN),
    )
    with InputDaemon(config) as daemon:
        yield daemon, f"http://127.0.0.1:{port}"


AUTH = {"Authorization": f"Bearer {TOKEN}"}


def test_the_page_its_assets_and_three_js_are_served(station: tuple[InputDaemon, str], three: Path) -> None:
    _, url = station
    page = httpx.get(f"{url}/")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    assert 'id="view"' in page.text and "/static/vendor/three.module.js" in page.text
    js = httpx.get(f"{url}/static/console.js")
    assert js.status_code == 200 and 'from "three"' in js.text
    assert httpx.get(f"{url}/static/console.css").status_code == 200
    for name in VENDOR:
        asset = httpx.get(f"{url}/static/vendor/{name}")
        assert asset.status_code == 200 and asset.headers["content-type"].startswith("text/javascript")
        assert asset.content == (three / VENDOR[name]).read_bytes()
    assert httpx.get(f"{url}/static/secret.py").status_code == 404
    assert httpx.get(f"{url}/static/vendor/..%2Fpackage.json").status_code == 404
    assert httpx.get(f"{url}/static/..%2Fdaemon.py").status_code == 404


def test_the_scene_is_the_scene_builders_and_the_tasks_are_the_registry(
    station: tuple[InputDaemon, str],
) -> None:
    daemon, url = station
    scene = httpx.get(f"{url}/console/scene").json()
    model = daemon.device.haptics.renderer.model  # type: ignore[union-attr]
    visible = {g for g in range(model.ngeom) if model.geom_rgba[g, 3] > 0}
    assert {g["id"] for g in scene["geoms"]} == visible
    parts = {g["part"] for g in scene["geoms"]}
    assert {"hand", "table", "box", "cylinder", "cube1"} <= parts
    fingers = {g["finger"] for g in scene["geoms"] if g["finger"]}
    assert fingers == set(scene["fingers"]) == {"thumb", "index", "middle", "ring", "little"}
    assert len(scene["hand_bodies"]) > 10 and scene["objects"]["box"] == [0.0, 0.0, 0.035, 0.0, 0.0, 0.0]
    tasks = httpx.get(f"{url}/console/tasks").json()
    assert [t["name"] for t in tasks["tasks"]] == list(TASKS.names())
    assert "grasp" in tasks["submittable"] and tasks["default_task"] == "grasp"


def test_the_state_shows_the_device_the_world_and_jobs(station: tuple[InputDaemon, str]) -> None:
    daemon, url = station
    assert daemon.config.zenoh.listen
    with DeviceClient.connect(daemon.config.zenoh.listen[0]) as client:
        client.wait_ready([-0.25, -0.15, 0.30, 0.0, 0.0, 0.0])
        seq = client.send([-0.25, -0.15, 0.0, 0.0, 0.0, 0.0], 0.0)  # fingertips into the table
        deadline = time.monotonic() + 30
        while (fb := client.latest) is None or fb.seq < seq:
            assert time.monotonic() < deadline
            time.sleep(0.005)
        assert fb.fingers & 0b11111  # the fingertips are what touches the table
        deadline = time.monotonic() + 30
        while not (state := httpx.get(f"{url}/console/state").json())["device"]["contact"]:
            assert time.monotonic() < deadline, state["device"]
            time.sleep(0.05)
    device = state["device"]
    assert (
        device["force"][2] > 0
        and device["proxy"][2] > 0.0
        and set(device["touching"])
        <= {
            "thumb",
            "index",
            "middle",
            "ring",
            "little",
        }
    )
    assert device["loop"]["mode"] == "process" and device["loop"]["alive"]
    httpx.post(
        f"{url}/demonstrations", json={"object": "box", "scripted": {}}, headers=AUTH
    ).raise_for_status()
    state = httpx.get(f"{url}/console/state").json()
    job = state["jobs"][0]
    assert (
        job["state"] == "sent" and job["meta"]["object_kind"] == "box" and job["meta"]["source"] == "scripted"
    )
    assert state["world"]["world_seq"] is None and state["link"]["reachable"] is False
    plan = httpx.get(f"{url}/console/plan/{job['job_id']}").json()
    assert (
        len(plan["path"]) > 10
        and not plan["final"]
        and len(plan["bodies"]) == len(httpx.get(f"{url}/console/scene").json()["hand_bodies"])
    )
    np.testing.assert_allclose(plan["goal"][:3], [0.0, 0.0, GRASP_CLEARANCE], atol=0.005)


def test_the_event_stream_sends_states(station: tuple[InputDaemon, str]) -> None:
    _, url = station
    with httpx.stream("GET", f"{url}/console/events", params={"hz": 20}, timeout=10) as resp:
        assert resp.headers["content-type"].startswith("text/event-stream")
        events = []
        for line in resp.iter_lines():
            if line.startswith("data: "):
                events.append(json.loads(line[6:]))
            if len(events) == 2:
                break
    assert events[1]["t"] > events[0]["t"] and "jobs" in events[1] and "recording" in events[1]
    assert httpx.get(f"{url}/console/events", params={"hz": 99}).status_code == 422


def test_recording_routes_need_the_token_and_say_what_is_wrong(station: tuple[InputDaemon, str]) -> None:
    _, url = station
    assert httpx.post(f"{url}/console/record", json={"action": "start"}).status_code == 401
    bad = {"Authorization": "Bearer nope"}
    assert httpx.post(f"{url}/console/submit", json={}, headers=bad).status_code == 403
    r = httpx.post(f"{url}/console/record", json={"action": "stop"}, headers=AUTH)
    assert r.status_code == 422 and "not recording" in r.json()["detail"]
    r = httpx.post(f"{url}/console/record", json={"action": "fly"}, headers=AUTH)
    assert r.status_code == 422
    r = httpx.post(f"{url}/console/record", json={"action": "start", "object": "teapot"}, headers=AUTH)
    assert r.status_code == 422
    r = httpx.post(f"{url}/console/replay", headers=AUTH)
    assert r.status_code == 409 and "nothing recorded" in r.json()["detail"]
    r = httpx.post(f"{url}/console/submit", json={"task": "grasp"}, headers=AUTH)
    assert r.status_code == 409 and "record a demonstration first" in r.json()["detail"]
    assert httpx.get(f"{url}/console/plan/no-such-job").status_code == 404


def test_a_kept_recording_is_submitted_as_the_task_chosen_or_refused_with_the_reason(
    station: tuple[InputDaemon, str],
) -> None:
    """The task chosen at submit: a recorded tower is cut into its four steps where the grip changes and
    sent as one job; a recorded single grasp submitted as a tower is refused with the reason."""
    daemon, url = station
    tasks = httpx.get(f"{url}/console/tasks").json()
    assert set(tasks["submittable"]) == set(TASKS.names())
    console = daemon.console
    assert console is not None
    tower = scripted_task_demo("tower")
    console.kept = Recording(tower.demo, "cube", np.zeros(6), None, tower.demo.times.size)
    r = httpx.post(f"{url}/console/submit", json={"task": "tower"}, headers=AUTH)
    assert r.status_code == 201, r.text
    job = daemon.store.get(r.json()["job_id"])
    assert job is not None and job.meta["task_kind"] == "tower" and job.meta["source"] == "console"
    assert [(s["kind"], s["reference"]) for s in job.meta["steps"]] == [
        ("grasp", "cube2"),
        ("place", "cube1"),
        ("grasp", "cube3"),
        ("place", "cube2"),
    ]
    grasp = scripted_task_demo("grasp", target="box")
    console.kept = Recording(grasp.demo, "box", np.asarray(grasp.poses["box"]), None, grasp.demo.times.size)
    r = httpx.post(f"{url}/console/submit", json={"task": "tower"}, headers=AUTH)
    assert r.status_code == 422 and "not a tower task" in r.json()["detail"], r.text
    r = httpx.post(f"{url}/console/submit", json={"task": "grasp"}, headers=AUTH)
    assert r.status_code == 201, r.text
    assert daemon.store.get(r.json()["job_id"]).meta["task_kind"] in (None, "grasp")  # type: ignore[union-attr]


def test_the_device_socket_refuses_a_wrong_token(station: tuple[InputDaemon, str]) -> None:
    from websockets.sync.client import connect

    _, url = station
    with connect(url.replace("http", "ws") + "/console/device") as ws:
        ws.send(json.dumps({"type": "hello", "token": "nope"}))
        assert json.loads(ws.recv(timeout=10))["type"] == "refused"
    with connect(url.replace("http", "ws") + "/console/device") as ws:
        ws.send(json.dumps({"type": "hello", "token": TOKEN}))
        assert json.loads(ws.recv(timeout=30))["type"] == "ready"
        ws.send(json.dumps({"type": "pose", "id": 1, "pose": [0.0, 0.0], "grip": 0}))
        while (msg := json.loads(ws.recv(timeout=30)))["type"] == "force":
            pass
        assert msg["type"] == "error" and "six finite numbers" in msg["error"]


# ---------------------------------------------------------------------------------------------- browser
@pytest.fixture(scope="session")
def chromium() -> str:
    """Debian's Chromium, installed by ``scripts/ensure-chromium.sh`` if it is missing."""
    path = find_chromium()
    if path is None:
        subprocess.run(["bash", str(ROOT / "scripts" / "ensure-chromium.sh")], check=False, timeout=900)
        path = find_chromium()
    if path is None:
        pytest.skip("chromium is not installed and could not be (scripts/ensure-chromium.sh)")
    assert path is not None
    return path


@pytest.fixture(scope="session")
def three() -> Path:
    """three.js from the npm registry, installed by ``scripts/ensure-three.sh`` if it is missing."""
    if not all((THREE_DIR / p).is_file() for p in VENDOR.values()):
        subprocess.run(["bash", str(ROOT / "scripts" / "ensure-three.sh")], check=False, timeout=900)
    if not all((THREE_DIR / p).is_file() for p in VENDOR.values()):
        pytest.skip("three.js is not installed and could not be (scripts/ensure-three.sh)")
    return THREE_DIR


def _artifacts() -> Path:
    return Path(os.environ.get("MMT_TEST_ARTIFACTS") or ROOT / "out" / "test-artifacts")


FAKE_PAD = """
window.__pad = { axes: [0, 0, 0, 0], rumbles: [],
                 buttons: Array.from({ length: 16 }, () => ({ value: 0, pressed: false })) };
const rumble = (kind, p) => { window.__pad.rumbles.push(p); return Promise.resolve("complete"); };
navigator.getGamepads = () => [{ connected: true, id: "test pad", index: 0, mapping: "standard",
  axes: window.__pad.axes, buttons: window.__pad.buttons, vibrationActuator: { playEffect: rumble } }];
"""


def test_the_mouse_and_a_gamepad_drive_the_hand(
    station: tuple[InputDaemon, str], chromium: str, three: Path, tmp_path: Path
) -> None:
    """Ctrl+drag moves the hand in the view plane (sideways: horizontally; up: up); a gamepad's left
    stick moves it, its right stick lifts it, its right trigger closes the hand, and pressing into the
    table rumbles it. The gamepad is hardware: the page sees a stand-in through ``navigator.getGamepads``."""
    _, url = station
    browser = Browser(chromium, Path(tempfile.mkdtemp(dir=tmp_path)))
    try:
        browser.call("Page.addScriptToEvaluateOnNewDocument", source=FAKE_PAD)
        browser.call("Page.navigate", url=f"{url}/#token={TOKEN}")
        browser.wait_for("document.body.dataset.device === 'open'", "the device stream open", 120)
        person = Person(browser)
        browser.js("document.getElementById('home').click()")
        start = person.hand(120)
        view = browser.js(
            "(() => { const r = document.querySelector('#view canvas').getBoundingClientRect();"
            " return [r.x + r.width / 2, r.y + r.height / 2]; })()"
        )
        x, y = float(view[0]), float(view[1])

        def ctrl_drag(dx: float, dy: float) -> None:
            browser.call("Input.dispatchMouseEvent", type="mouseMoved", x=x, y=y, modifiers=2)
            browser.call(
                "Input.dispatchMouseEvent",
                type="mousePressed",
                x=x,
                y=y,
                button="left",
                clickCount=1,
                modifiers=2,
            )
            for k in range(1, 11):
                browser.call(
                    "Input.dispatchMouseEvent",
                    type="mouseMoved",
                    x=x + dx * k / 10,
                    y=y + dy * k / 10,
                    button="left",
                    buttons=1,
                    modifiers=2,
                )
            browser.call(
                "Input.dispatchMouseEvent",
                type="mouseReleased",
                x=x + dx,
                y=y + dy,
                button="left",
                clickCount=1,
                modifiers=2,
            )

        ctrl_drag(150, 0)
        side = person.hand()
        moved = np.linalg.norm(side[:2] - start[:2])
        assert moved > 0.02 and abs(side[2] - start[2]) < 0.2 * moved, (start, side)
        ctrl_drag(0, -100)
        up = person.hand()
        assert up[2] - side[2] > 0.02, (side, up)

        before = person.hand()
        browser.js("window.__pad.axes[0] = 1")
        time.sleep(0.4)
        browser.js("window.__pad.axes[0] = 0")
        after = person.hand()
        assert np.linalg.norm(after[:2] - before[:2]) > 0.01, (before, after)
        browser.js("window.__pad.axes[3] = 1")  # the right stick pulled back: down, into the table
        browser.wait_for("document.getElementById('force').dataset.contact === 'true'", "the table", 60)
        browser.js("window.__pad.axes[3] = 0")
        browser.wait_for("window.__pad.rumbles.length > 0", "a rumble")
        browser.js("window.__pad.buttons[7].value = 1")
        browser.wait_for("document.getElementById('hand-pos').dataset.grip === '1.000'", "the grip closed")
        assert browser.exceptions() == [] and browser.js("mmt.errors") == []
    finally:
        browser.close()


# ---------------------------------------------------------------------------------------------- the person
class Person:
    """Someone at the console: reads the hand's coordinates from the panel, presses keys until the hand is
    where they want it (long presses when far, short slow taps when close), waits for the picture to catch
    up between presses."""

    def __init__(self, browser: Browser) -> None:
        self.b = browser
        self.axes: dict[str, np.ndarray] = {}

    def hand(self, timeout: float = 60.0) -> np.ndarray:
        """Where the virtual hand is, once the picture shows the answer to the last key press."""
        pos = "document.getElementById('hand-pos').dataset"
        self.b.wait_for(f"{pos}.settled === 'true'", "the hand settle", timeout)
        d = self.b.js(f"({{...{pos}}})")
        return np.array([float(d["x"]), float(d["y"]), float(d["z"]), float(d["grip"])])

    def learn_keys(self) -> None:
        """Which way D (right) and W (depth) move the hand in the table's x-y plane: tap and look."""
        for code in ("KeyD", "KeyW"):
            before = self.hand()
            self.b.hold(code, 0.3)
            after = self.hand()
            step = after[:2] - before[:2]
            assert np.linalg.norm(step) > 0.005, (
                f"{code} did not move the hand ({before} → {after}; the page commands "
                f"{self.b.js('mmt.pose')})"
            )
            self.axes[code] = step / np.linalg.norm(step)

    def drive(self, plus: str, minus: str, error: Callable[[np.ndarray], float], tol: float) -> None:
        for _ in range(60):
            e = error(self.hand())
            if abs(e) <= tol:
                return
            slow = abs(e) < 0.03
            speed = 0.12 * (0.25 if slow else 1.0)
            self.b.hold(plus if e > 0 else minus, max(min(0.7 * abs(e) / speed, 1.5), 0.03), slow=slow)
        raise AssertionError(f"could not bring the hand to its target with {plus}/{minus}: error {e:.4f} m")

    def move_to(self, xyz: np.ndarray, tol: float = 0.002) -> None:
        """Over ``xyz``'s x-y first (along the view's right and depth), then to its height."""
        for _ in range(3):
            for plus, minus in (("KeyD", "KeyA"), ("KeyW", "KeyS")):
                axis = self.axes[plus]
                self.drive(plus, minus, lambda h, a=axis: float((xyz[:2] - h[:2]) @ a), tol)
            if np.linalg.norm(self.hand()[:2] - xyz[:2]) <= 1.5 * tol:
                break
        self.drive("KeyR", "KeyF", lambda h: float(xyz[2] - h[2]), tol)


def test_a_person_teaches_a_grasp_at_the_console_and_the_avatar_succeeds(
    chromium: str, three: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The real daemons on the ``moon`` link (1.3 s each way). The person opens the console, records,
    drives the hand over the box and down to the grasp height with key presses, closes it, lifts, stops,
    submits a grasp; the page shows the contact force at the touching fingers, the world as reported
    (more than one delay old), the job's states as they arrive one delay late up to ``succeeded``, and
    the grasp picture. Screenshots: the hand closed on the box, and the end."""
    opts = RunOptions("moon", workers=0, quiet=True, avatar_extra={"pipeline": {"world_interval": 1.0}})
    shots: list[Path] = []
    stack = Stack(opts)
    try:
        _teach(stack, chromium, tmp_path, shots, capsys)
    finally:
        stack.cleanup()


def _teach(
    stack: Stack, chromium: str, tmp_path: Path, shots: list[Path], capsys: pytest.CaptureFixture[str]
) -> None:
    with stack:
        browser = Browser(chromium, Path(tempfile.mkdtemp(dir=tmp_path)))
        try:
            browser.call("Page.navigate", url=f"{stack.input_url}/#token={stack.token}")
            browser.wait_for("document.body.dataset.ready === 'true'", "the scene", 120)
            browser.wait_for("document.body.dataset.device === 'open'", "the device stream open", 120)
            browser.wait_for("document.getElementById('link').dataset.reachable === 'true'", "the link up")
            browser.wait_for("document.getElementById('world-age').dataset.age", "a world report's age")
            person = Person(browser)
            start = person.hand(120)
            person.learn_keys()
            box = browser.js("({...document.querySelector('#objects li[data-object=box]').dataset})")
            target = np.array([float(box["x"]), float(box["y"]), GRASP_CLEARANCE])

            browser.click("#record")
            browser.wait_for("document.body.dataset.recording === 'true'", "recording")
            person.move_to(np.array([target[0], target[1], start[2]]), tol=0.003)
            person.move_to(np.array([target[0], target[1], 0.12]), tol=0.003)
            person.move_to(target, tol=0.002)
            browser.key("Space", True)  # close
            browser.key("Space", False)
            browser.wait_for(
                "document.getElementById('hand-pos').dataset.grip === '1.000'", "the hand closed", 60
            )
            browser.wait_for("/holding/.test(document.getElementById('force').textContent)", "a hold", 30)
            shots.append(browser.screenshot(_artifacts() / "console-grasp.png"))
            time.sleep(0.3)
            person.drive("KeyR", "KeyF", lambda h: 0.12 - h[2], 0.01)  # lift
            time.sleep(0.3)
            browser.click("#record")  # stop
            browser.wait_for("!document.getElementById('submit').disabled", "the recording kept")
            browser.click("#replay")  # the recording over the local model: down to the box and up again
            replay = "/replaying/.test(document.getElementById('hand-pos').textContent)"
            browser.wait_for(replay, "the replay start")
            lowest = 1.0
            while browser.js(replay):
                lowest = min(lowest, float(browser.js("document.getElementById('hand-pos').dataset.z")))
                time.sleep(0.1)
            assert lowest < 0.04, f"the replay never came down to the box (lowest {lowest:.3f} m)"
            browser.click("#submit")
            job_id = browser.wait_for("document.body.dataset.submitted", "the job submitted", 60)

            card = f"document.querySelector('.job[data-job-id=\"{job_id}\"]')"
            first = browser.wait_for(f"{card} && {card}.dataset.state", "the new job")
            browser.wait_for(f"{card} && {card}.dataset.state === 'succeeded'", "the job succeed", 300)
            history = browser.js(f"{card}.dataset.history").split()
            assert first != "succeeded" and history[0] == first and history[-1] == "succeeded", history
            assert "succeeded" in browser.js(f"{card}.querySelector('.story').textContent")
            browser.wait_for(
                f"document.body.dataset.plan === {job_id!r} && document.body.dataset.planFinal === 'true'",
                "the grasp picture",
            )
            assert float(browser.js("document.getElementById('world-age').dataset.age")) > 1.0
            assert "p99" in browser.js("document.getElementById('haptics').textContent")
            time.sleep(0.5)
            shots.append(browser.screenshot(_artifacts() / "console-end.png"))
            assert browser.exceptions() == [] and browser.js("mmt.errors") == []
            latencies = browser.js("mmt.latencies")
        finally:
            browser.close()
        view = stack.input_job(job_id)
        assert view["meta"]["source"] == "console" and view["result"]["state"] == "succeeded"
        avatar = stack.avatar_job(job_id)
        assert avatar["state"] == "succeeded" and avatar["summary"]["fingers"] >= 2
    assert stack.exit_codes == {"avatar": 0, "input": 0, "netem": 0}
    for shot in shots:
        assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and shot.stat().st_size > 20_000
    with capsys.disabled():  # shown in every run, not only on failure
        lat = np.array(latencies)
        print(
            f"\nconsole screenshots: {', '.join(map(str, shots))}; input → answer drawn "
            f"p50 {np.percentile(lat, 50):.0f} ms, p99 {np.percentile(lat, 99):.0f} ms over {lat.size} inputs"
        )


def test_the_console_tells_what_a_failed_attempt_taught(chromium: str, three: Path, tmp_path: Path) -> None:
    """The ``make demo`` job (box moved (10, 5) cm, perceived 4 cm off) on the ``lan`` link: its first
    deployment fails, the avatar re-plans from the attempt's evidence and the second succeeds. The job's
    card on the page shows the attempt it is on and the one-line story of what the failed attempt taught,
    as the delayed status carried it, and the avatar's own record agrees."""
    opts = RunOptions("lan", workers=0, quiet=True, shift=(0.10, 0.05), uncertainty=0.04, seed=2)
    stack = Stack(opts)
    try:
        with stack:
            browser = Browser(chromium, Path(tempfile.mkdtemp(dir=tmp_path)))
            try:
                browser.call("Page.navigate", url=f"{stack.input_url}/#token={stack.token}")
                browser.wait_for("document.body.dataset.ready === 'true'", "the scene", 120)
                job_id = stack.submit("box", seed=2)["job_id"]
                card = f"document.querySelector('.job[data-job-id=\"{job_id}\"]')"
                browser.wait_for(f"{card} && {card}.dataset.state === 'succeeded'", "the job succeed", 300)
                fields = browser.js(f"{card}.querySelector('.fields').textContent")
                assert browser.exceptions() == [] and browser.js("mmt.errors") == []
            finally:
                browser.close()
            view = stack.input_job(job_id)
            summary = stack.avatar_job(job_id)["summary"]
    finally:
        stack.cleanup()
    attempts = summary["attempts"]
    assert len(attempts) >= 2 and attempts[0]["deployment"]["success"] is False, "premise: a re-plan"
    story = view["status"]["story"]
    assert story and "belief" in story, story
    assert f"attempt {len(attempts)}" in fields and f"story {story}" in fields, fields
