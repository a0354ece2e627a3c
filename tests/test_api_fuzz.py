"""schemathesis against both stations' HTTP APIs, served by the real daemons on loopback: no 5xx, ever.

The three daemons run as in a scenario (``Stack``, the ``lan`` link, farm in process). Each API's OpenAPI
schema is read from the live server; for every operation schemathesis generates requests that fit the
schema (positive) and requests that break it (negative), with the bearer token and without it (then the
``authorization`` header is whatever schemathesis makes of it), and, for routes naming a job, also with the
id of a job that exists. Every answer must be below 500. Event streams (the live display) are read up to
their first event.

``POST /demonstrations`` reads its body by hand (JSON, CSV or NPZ), so its OpenAPI has no request body;
the test describes one (the route's :class:`~input_station.api.DemonstrationUpload` model as JSON, CSV text,
raw bytes) before loading the schema, so that schemathesis generates bodies too.
"""

from __future__ import annotations

import base64
import io
import time
from collections import Counter, defaultdict
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import requests
import schemathesis
from hypothesis import HealthCheck, given, note, settings
from hypothesis.errors import Unsatisfiable
from schemathesis import GenerationMode
from schemathesis.core.result import Err
from schemathesis.schemas import APIOperation, BaseSchema

from avatar_station.render import RENDER_TIMEOUT
from common.scripted_operator import Demonstration, scripted_demo
from input_station.api import DemonstrationUpload, create_app
from input_station.config import InputConfig
from input_station.daemon import InputDaemon
from input_station.demo_files import to_csv
from input_station.scenario import Stack, http_json, wait_until

EXAMPLES = 40
"""Examples per operation, generation mode and authorisation in the default suite..."""
MORE = {"POST /demonstrations": 4}
"""... times this for the routes that parse bodies of their own."""
SLOW_FACTOR = 5

pytestmark = pytest.mark.filterwarnings("ignore:Using `httpx` with `starlette.testclient`")


@dataclass
class Api:
    """One station's API as schemathesis sees it, and what the fuzz made of it."""

    name: str
    url: str
    schema: BaseSchema
    token: str
    job_id: str
    statuses: Counter[int] = field(default_factory=Counter)
    by_operation: defaultdict[str, Counter[int]] = field(default_factory=lambda: defaultdict(Counter))
    server_errors: list[str] = field(default_factory=list)
    session: requests.Session = field(default_factory=requests.Session)


_NUMBER = r"-?[0-9]{1,3}(\.[0-9]{1,4})?"
_ROW = rf"{_NUMBER}(,{_NUMBER}){{7}}"
CSV_PATTERN = rf"^t,x,y,z,roll,pitch,yaw,grip(\n{_ROW}){{0,40}}\n?$"
"""CSV text with the right header and rows of eight numbers (what the route parses)."""


def describe_demonstration_body(spec: dict[str, Any]) -> None:
    """Give ``POST /demonstrations`` the request body its route reads by hand (unless it has one): the
    upload model as JSON with exactly one of ``scripted``, ``samples`` or ``file`` (as the route requires)
    and a 6-number pose, CSV text, or raw bytes (taken as NPZ)."""
    op = spec["paths"]["/demonstrations"]["post"]
    if "requestBody" in op:
        return
    schema = DemonstrationUpload.model_json_schema(ref_template="#/components/schemas/{model}")
    models = spec.setdefault("components", {}).setdefault("schemas", {})
    models.update(schema.pop("$defs", {}))
    sources = {"scripted": "Scripted", "samples": "Samples", "file": "DemoFile"}
    pose = {"type": "array", "items": {"type": "number"}, "minItems": 6, "maxItems": 6}
    variants = []
    for source, model in sources.items():
        properties = {k: v for k, v in schema["properties"].items() if k not in sources}
        properties |= {"object_pose": {"anyOf": [pose, {"type": "null"}]}}
        properties[source] = {"$ref": f"#/components/schemas/{model}"}
        variants.append({**schema, "properties": properties, "required": [source]})
    models["DemonstrationUpload"] = {"oneOf": variants, "description": schema.get("description", "")}
    op["requestBody"] = {
        "required": False,
        "content": {
            "application/json": {"schema": {"$ref": "#/components/schemas/DemonstrationUpload"}},
            "text/csv": {"schema": {"type": "string", "pattern": CSV_PATTERN}},
            "application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
        },
    }


def _load(name: str, url: str, token: str, job_id: str, patch: Callable[[dict[str, Any]], None]) -> Api:
    spec = http_json("GET", f"{url}/openapi.json")
    patch(spec)
    schema = schemathesis.openapi.from_dict(spec)
    schema.config.max_stream_events = 1  # an event stream (the live display) is read up to its first event
    return Api(name, url, schema, token, job_id)


@pytest.fixture(scope="module")
def apis(lan_stack: Stack) -> Iterator[dict[str, Api]]:
    """Both APIs of a linked stack (which must stop cleanly afterwards: the ``lan_stack`` fixture)."""
    # One real job, known at both sites, so that generated requests may name a job that exists.
    job_id = lan_stack.submit("box")["job_id"]
    wait_until(lambda: lan_stack.avatar_job(job_id), 60.0, "the job to reach the avatar")
    yield {
        "avatar": _load("avatar", lan_stack.avatar_url, lan_stack.token, job_id, lambda spec: None),
        "input": _load("input", lan_stack.input_url, lan_stack.token, job_id, describe_demonstration_body),
    }
    for api in ("avatar", "input"):  # the daemons survived the fuzz
        url = lan_stack.avatar_url if api == "avatar" else lan_stack.input_url
        assert http_json("GET", f"{url}/health")["status"] == "ok"


def _operations(api: Api) -> list[APIOperation]:
    out = []
    for result in api.schema.get_all_operations():
        if isinstance(result, Err):
            raise AssertionError(f"schemathesis cannot use an operation: {result.err()}")
        out.append(result.ok())
    return out


def _variants(op: APIOperation, api: Api) -> list[tuple[str, GenerationMode, dict[str, Any]]]:
    """(label, mode, fixed parts) for one operation: both modes, with and without the token, and with the
    id of a job that exists where the path names one."""
    auth = {"headers": {"authorization": f"Bearer {api.token}"}}
    out: list[tuple[str, GenerationMode, dict[str, Any]]] = []
    for mode in GenerationMode:
        out.append((f"{mode.value}", mode, {}))
        out.append((f"{mode.value}+token", mode, auth))
    if "{job_id}" in op.path:
        known = {"path_parameters": {"job_id": api.job_id}}
        out.append(("known job", GenerationMode.POSITIVE, known))
        out.append(("known job+token", GenerationMode.POSITIVE, known | auth))
    return out


def fuzz_variant(
    api: Api, op: APIOperation, label: str, mode: GenerationMode, fixed: dict[str, Any], n: int
) -> int:
    """Send ``n`` generated requests (fewer if the operation has fewer); return how many were sent."""
    sent = 0

    @settings(
        max_examples=n,
        derandomize=True,
        database=None,
        deadline=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
    )
    @given(op.as_strategy(generation_mode=mode, **fixed))
    def run(case: Any) -> None:
        nonlocal sent
        # A job's first picture is drawn in a child process (MuJoCo import, a roll-out, the frames): seconds
        # on an idle machine, more on a loaded one; every other route answers at once.
        timeout = RENDER_TIMEOUT if op.label.endswith("/render") else 10
        try:
            response = case.call(base_url=api.url, session=api.session, timeout=timeout)
        except requests.RequestException as exc:  # no answer at all: as much a failure as a 5xx
            api.server_errors.append(f"{op.label} [{label}]: {exc!r}: {case.as_curl_command()}")
            return
        sent += 1
        api.statuses[response.status_code] += 1
        api.by_operation[f"{op.label} [{label}]"][response.status_code] += 1
        body = response.content[:500].decode(errors="replace")  # some routes answer binary (PNG)
        note(f"{op.label} [{label}]: {response.status_code} {body}")
        if response.status_code == 503 and op.label.endswith("/render") and "cannot render here" in body:
            return  # the documented answer of a host without offscreen GL, not a server error
        # Recorded, not raised: a raise makes hypothesis replay the case, and schemathesis' strategies do not
        # replay exactly, so the failure would surface as a FlakyStrategyDefinition instead of itself. The
        # test asserts on the record (every failing request, with its curl command) after the fuzz.
        if response.status_code >= 500:
            api.server_errors.append(
                f"{op.label} [{label}]: {response.status_code} {body}: {case.as_curl_command()}"
            )

    try:
        run()
    except Unsatisfiable:
        # Nothing in the operation can be made invalid (no parameters, or unconstrained strings only).
        assert mode is GenerationMode.NEGATIVE, (op.label, label)
    return sent


def fuzz_api(api: Api, examples: int) -> int:
    """Every operation, every variant; returns how many requests were sent."""
    return sum(
        fuzz_variant(api, op, label, mode, fixed, examples * MORE.get(op.label, 1))
        for op in _operations(api)
        for label, mode, fixed in _variants(op, api)
    )


@pytest.mark.parametrize("name", ["avatar", "input"])
def test_no_generated_request_gets_a_server_error(apis: dict[str, Api], name: str) -> None:
    api = apis[name]
    t0 = time.monotonic()
    sent = fuzz_api(api, EXAMPLES)
    print(f"\n{name}: {sent} requests in {time.monotonic() - t0:.1f} s, statuses {dict(api.statuses)}")
    assert not api.server_errors, api.server_errors
    assert sent >= 100 and api.statuses[200] > 0 and api.statuses[422] > 0, api.statuses
    assert api.statuses[401] > 0 and api.statuses[404] > 0, api.statuses
    if name == "input":  # some generated uploads are good demonstrations: the encoder was reached
        assert api.by_operation["POST /demonstrations [positive+token]"][201] > 0, dict(api.by_operation)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["avatar", "input"])
def test_no_server_error_in_a_larger_run(apis: dict[str, Api], name: str) -> None:
    api = apis[name]
    fuzz_api(api, SLOW_FACTOR * EXAMPLES)
    print(f"\n{name}: " + "\n".join(f"{k}: {dict(v)}" for k, v in api.by_operation.items()))
    assert not api.server_errors, api.server_errors


# ---------------------------------------------------------------------------------------------- regressions
@pytest.fixture
def input_api(tmp_path: Path) -> Iterator[Any]:
    """The input station's app in process, on a daemon that is not started (nothing is sent)."""
    from fastapi.testclient import TestClient

    daemon = InputDaemon(InputConfig.model_validate({"store": tmp_path / "input.sqlite"}))
    try:
        yield TestClient(create_app(daemon, "t0ken"), raise_server_exceptions=False)
    finally:
        daemon.close()


def _npy() -> bytes:
    out = io.BytesIO()
    np.save(out, np.zeros(3))
    return out.getvalue()


def _ragged_npz() -> bytes:
    out, z = io.BytesIO(), np.zeros(3)
    np.savez(out, t=z, x=z, y=z, z=z, roll=z, pitch=z, yaw=np.zeros(4), grip=z)
    return out.getvalue()


def _as_file(fmt: str, data: bytes) -> bytes:
    return (
        DemonstrationUpload.model_validate(
            {"file": {"format": fmt, "data_base64": base64.b64encode(data).decode()}}
        )
        .model_dump_json()
        .encode()
    )


@pytest.mark.parametrize(
    ("ctype", "body"),
    [
        ("text/csv", b"\r0"),  # csv.Error: new-line character seen in unquoted field
        ("text/csv", b"t" * 200_000),  # csv.Error: field larger than field limit
        ("application/x-npz", _npy()),  # np.load gives an array, not an archive: TypeError
        ("application/octet-stream", _ragged_npz()),  # np.column_stack: ValueError
        ("application/json", _as_file("csv", b"\r0")),
        ("application/json", _as_file("npz", _npy())),
    ],
    ids=["csv-newline", "csv-huge-field", "npy", "ragged-columns", "file-csv-newline", "file-npy"],
)
def test_regression_unreadable_demonstration_files_are_422_not_500(
    input_api: Any, ctype: str, body: bytes
) -> None:
    """Each of these was a 500 (found by schemathesis: the first one)."""
    r = input_api.post(
        "/demonstrations", content=body, headers={"content-type": ctype, "authorization": "Bearer t0ken"}
    )
    assert r.status_code == 422 and r.json()["detail"].startswith("unusable demonstration"), r.text


def test_regression_a_reach_longer_than_a_job_carries_is_refused_before_the_fit(input_api: Any) -> None:
    """A slowed-down demonstration reached the DMP fit, whose work grows with the reach's duration (a
    reach of hours needs gigabytes) before the JobRequest refused the duration."""
    demo = scripted_demo("box")
    slow = Demonstration(times=demo.times * 320.0, poses=demo.poses, grip=demo.grip)  # a 640 s reach
    r = input_api.post(
        "/demonstrations",
        content=to_csv(slow).encode(),
        headers={"content-type": "text/csv", "authorization": "Bearer t0ken"},
    )
    assert r.status_code == 422 and "the reach lasts 640 s" in r.json()["detail"], r.text
    ok = input_api.post(
        "/demonstrations",
        content=to_csv(demo).encode(),
        headers={"content-type": "text/csv", "authorization": "Bearer t0ken"},
    )
    assert ok.status_code == 201, ok.text
