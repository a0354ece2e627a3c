"""The machine-readable wire contract, generated from the models (``make schemas``; docs/wire.md#schemas).

Three files under ``schemas/``, committed, and compared with what this module generates by
``tests/test_wire_schema.py`` (so a model change that is not regenerated fails the suite):

- ``wire.schema.json``: a JSON Schema (draft 2020-12) of every message **in its msgpack form**: the map a
  receiver gets from ``msgpack.unpackb`` once each array (msgpack extension type 1, docs/wire.md#arrays)
  is read as the nested list of its numbers. It states what the daemons enforce: ``schema_version`` and
  ``type`` required, the same bounds (e.g. at most :data:`~common.messages.MAX_BASIS` basis functions),
  the canonical job id pattern, no unknown fields. Two conventions JSON Schema cannot say are keywords of
  their own: ``integer`` means a msgpack integer (``1.0`` is refused), and ``x-mmt-rules`` lists the
  rules across fields (``dt ≤ duration``, a task's steps) that the receiver checks too.
- ``asyncapi.json``: an AsyncAPI 3.0 document of the key expressions (``common.keys``), which message each
  carries, and who sends it, with the same schemas as components.
- ``scene.json``: the facts a client needs that are not messages: each object's size and default pose, the
  tool point's height in a top grasp, the hand's start pose, the workspace.

``python -m common.wire_schema [DIR]`` writes them (default ``schemas``); ``--check`` exits 1 when the
files differ from what it would write.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Final

from pydantic.json_schema import models_json_schema

from common import keys
from common import messages as m

SCHEMA_DIR: Final = Path(__file__).resolve().parent.parent / "schemas"
FILES: Final = ("wire.schema.json", "asyncapi.json", "scene.json")
VERSION: Final = f"{m.SCHEMA_VERSION}.{m.SCHEMA_MINOR}"
UUID_PATTERN: Final = r"^[0-9a-f]{8}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{12}$"
"""A canonical UUID (lower-case, hyphenated): exactly what ``common.keys.validate_job_id`` accepts."""
SITE_PATTERN: Final = r"^[a-z][a-z0-9_\-]{0,31}$"

MESSAGES: Final = tuple(m.MESSAGE_TYPES.values())
RULES: Final[dict[str, list[str]]] = {
    "DmpSpec": [
        "the 6 rows of weights have one length K",
        "dt <= duration",
        f"duration / dt <= {m.MAX_STEPS} (roll-out steps)",
        f"duration / dt * K <= {m.MAX_BASIS_STEPS} (roll-out steps times basis functions)",
        "demo_amplitude absent: goal - start of this DmpSpec",
        "the receiver rebuilds the DMP and rolls it out: start, goal and roll-out within the workspace "
        "(scene.json) widened by its recording slack, else the job is rejected (bad_pose, bad_dmp)",
    ],
    "JobRequest": [
        "the key's job id equals job_id (else id_mismatch)",
        "schema_version 1 carries a single grasp: task_kind 'grasp', no object_name, no then",
        f"1 + len(then) <= {m.MAX_TASK_STEPS} steps",
        "object_name, when given, is an object of kind object_kind; a task with then names object_name",
        "step kinds alternate grasp, place, ... and are the steps of task_kind (grasp: [grasp]; place: "
        "[grasp, place]; tower: [grasp, place, grasp, place])",
        "a grasp's reference is graspable and nothing stands on it; a place's reference is not the held "
        "object; in a tower each place puts its object on the one placed before",
        "object_pose and every reference_pose lie in the workspace (scene.json), else bad_pose",
    ],
    "JobCancel": ["the key's job id equals job_id"],
    "ResultAck": ["the key's job id equals job_id"],
    "JobAck": ["the key's job id equals job_id"],
    "JobStatus": ["the key's job id equals job_id"],
    "JobResult": ["the key's job id equals job_id"],
    "Heartbeat": ["the key's site equals sender"],
}


# ---------------------------------------------------------------------------------------------- JSON Schema
def wire_schema() -> dict[str, Any]:
    """The JSON Schema of every message in its msgpack form (module docstring)."""
    _, top = models_json_schema([(cls, "validation") for cls in MESSAGES], ref_template="#/$defs/{model}")
    defs: dict[str, Any] = top["$defs"]
    for name, schema in defs.items():
        _fix_model(name, schema)
    for cls in MESSAGES:
        schema = defs[cls.__name__]
        schema["required"] = sorted({"schema_version", "type", *schema.get("required", [])})
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "$id": f"mmt-wire-{VERSION}",
        "title": f"mmt wire messages, schema {VERSION} (msgpack form)",
        "description": (
            "Each message is one msgpack map with str keys; validate the map msgpack.unpackb gives, with "
            "every ext-type-1 array read as the nested list of its numbers (docs/wire.md). 'integer' means "
            "a msgpack integer: a float is refused even when integral. x-mmt-rules lists the rules across "
            "fields the receiver also checks. A message of a newer minor of the same major may carry "
            "fields not listed here: a receiver ignores them (docs/wire.md#versions)."
        ),
        "x-mmt-version": VERSION,
        "x-mmt-reads-majors": list(m.SUPPORTED_VERSIONS),
        "x-mmt-reject-reasons": dict(m.REJECT_REASONS),
        "oneOf": [{"$ref": f"#/$defs/{cls.__name__}"} for cls in MESSAGES],
        "$defs": dict(sorted(defs.items())),
    }


def _fix_model(name: str, schema: dict[str, Any]) -> None:
    """One model's schema as the receiver enforces it."""
    schema.pop("title", None)
    cls = getattr(m, name, None)
    computed: dict[str, str] = getattr(cls, "_computed", {}) if isinstance(cls, type) else {}
    if computed:
        schema["required"] = [f for f in schema.get("required", []) if f not in computed]
    for field, prop in schema.get("properties", {}).items():
        _fix_property(prop)
        if field in computed:
            prop["x-mmt-absent"] = computed[field]
    if name in RULES:
        schema["x-mmt-rules"] = RULES[name]
    if name in m.MESSAGE_TYPES:
        schema["properties"]["schema_version"] = {
            "enum": list(m.SUPPORTED_VERSIONS),
            "description": "The major version (docs/wire.md#versions).",
        }
        minor = schema["properties"]["schema_minor"]
        minor.pop("default", None)
        minor["description"] = f"The minor version; absent: 0. This build writes {m.SCHEMA_MINOR}."


def _fix_property(prop: dict[str, Any]) -> None:
    """Titles off (they are pydantic's field names again); recurse into unions and items."""
    prop.pop("title", None)
    if "patternProperties" in prop and "additionalProperties" not in prop:
        prop["additionalProperties"] = False  # a key outside the pattern is refused (a bad id or name)
    for key in ("anyOf", "oneOf", "allOf", "prefixItems"):
        for sub in prop.get(key, []):
            _fix_property(sub)
    for key in ("items", "additionalProperties", "propertyNames"):
        if isinstance(prop.get(key), dict):
            _fix_property(prop[key])


# ---------------------------------------------------------------------------------------------- AsyncAPI
_CHANNELS: Final[dict[keys.Kind, tuple[str, str, str]]] = {
    # kind: (address with parameters, who sends it, what it is for)
    keys.Kind.JOB_REQUEST: (
        "mmt/up/jobs/{job_id}",
        "input",
        "a job; re-sent until a JobAck (or status) arrives",
    ),
    keys.Kind.JOB_CANCEL: ("mmt/up/cancel/{job_id}", "input", "stop a job"),
    keys.Kind.RESULT_ACK: (
        "mmt/up/acks/{job_id}",
        "input",
        "the final JobResult is stored: stop re-sending it",
    ),
    keys.Kind.HEARTBEAT_UP: ("mmt/up/heartbeat/{site}", "input", "liveness of the operator's site"),
    keys.Kind.JOB_ACK: (
        "mmt/down/acks/{job_id}",
        "avatar",
        "custody of the job taken (also for a rejection)",
    ),
    keys.Kind.JOB_STATUS: ("mmt/down/jobs/{job_id}/status", "avatar", "a whole snapshot of a job, with seq"),
    keys.Kind.JOB_RESULT: (
        "mmt/down/jobs/{job_id}/result",
        "avatar",
        "the final outcome; re-sent until a ResultAck",
    ),
    keys.Kind.WORLD: ("mmt/down/world", "avatar", "object poses as the avatar perceives them"),
    keys.Kind.HEARTBEAT_DOWN: ("mmt/down/heartbeat/{site}", "avatar", "liveness of the avatar's site"),
}


def asyncapi(schema: dict[str, Any]) -> dict[str, Any]:
    """The AsyncAPI 3.0 document of the link keys, with ``schema``'s definitions as its components."""
    components = json.loads(json.dumps(schema["$defs"]).replace("#/$defs/", "#/components/schemas/"))
    channels: dict[str, Any] = {}
    operations: dict[str, Any] = {}
    for kind, (address, sender, summary) in _CHANNELS.items():
        assert keys.PATTERN[kind] == address.replace("{job_id}", "*").replace("{site}", "*"), kind
        name = kind.value
        params: dict[str, Any] = {}
        if "{job_id}" in address:
            params["job_id"] = {"description": f"the job id: a canonical UUID ({UUID_PATTERN})"}
        if "{site}" in address:
            params["site"] = {"description": f"the sending site's name ({SITE_PATTERN}), equal to sender"}
        channel: dict[str, Any] = {
            "address": address,
            "summary": summary,
            "messages": {kind.message_type: {"$ref": f"#/components/messages/{kind.message_type}"}},
        }
        if params:
            channel["parameters"] = params
        channels[name] = channel
        operations[f"{sender}_sends_{name}"] = {
            "action": "send",
            "channel": {"$ref": f"#/channels/{name}"},
            "summary": f"the {sender} station publishes on {address}",
            "x-mmt-sender": sender,
        }
    messages = {
        cls.__name__: {
            "name": cls.__name__,
            "contentType": f"{'application/msgpack'};{cls.__name__}",
            "summary": (cls.__doc__ or "").strip().split("\n\n")[0].replace("\n", " "),
            "payload": {"$ref": f"#/components/schemas/{cls.__name__}"},
        }
        for cls in MESSAGES
    }
    return {
        "asyncapi": "3.0.0",
        "info": {
            "title": "mmt link",
            "version": VERSION,
            "description": (
                "The keys the two mmt stations use across the delayed link (Zenoh pub/sub; the relay "
                "forwards mmt/up/** from the input site to the avatar site and mmt/down/** back). Payloads "
                "are msgpack (docs/wire.md); custody rules in docs/wire.md#custody."
            ),
        },
        "defaultContentType": "application/msgpack",
        "channels": channels,
        "operations": operations,
        "components": {"messages": messages, "schemas": components},
    }


# ---------------------------------------------------------------------------------------------- scene facts
def scene_facts() -> dict[str, Any]:
    """What a client needs to demonstrate in the avatar's scene (docs/wire.md#the-scene)."""
    from common import scene, workspace

    def r(x: float) -> float:
        return round(float(x), 6)

    objects: dict[str, dict[str, Any]] = {
        name: {
            "kind": spec.kind,
            "shape": spec.shape,
            "size": [r(v) for v in spec.size],
            "size_meaning": "half-extents x, y, z (m)" if spec.shape == "box" else "radius, half-height (m)",
            "rest_height": r(spec.rest_height),
            "default_pose": [r(v) for v in spec.default_pose],
            "graspable": True,
        }
        for name, spec in scene.OBJECTS.items()
    }
    for name, pad in scene.PADS.items():
        objects[name] = {
            "kind": None,
            "shape": pad.shape,
            "size": [r(v) for v in pad.size],
            "size_meaning": "half-extents x, y, z (m)",
            "rest_height": r(pad.rest_height),
            "default_pose": [r(v) for v in pad.default_pose],
            "graspable": False,
        }
    return {
        "version": VERSION,
        "frame": "world = table frame: origin at the table top's centre, z up, metres and radians; a pose "
        "is (x, y, z, roll, pitch, yaw) of the body's centre (an object's centre rests rest_height above "
        "the top)",
        "commanded_frame": "the tool point: between the open fingertips, centred in x and y; a DMP drives it",
        "tool_point_height_in_top_grasp": r(scene.GRASP_CLEARANCE),
        "top_grasp_goal": "tool point at (x, y) of the object's centre, z = tool_point_height_in_top_grasp "
        "above the table, the hand's yaw equal to the object's (finger row along the object's x axis)",
        "palm_above_tool_point": r(scene.PALM_HEIGHT),
        "hand_start_pose": [r(v) for v in scene.DEFAULT_HAND_POSE],
        "workspace": {
            "low": [r(v) for v in workspace.WORKSPACE_LOW],
            "high": [r(v) for v in workspace.WORKSPACE_HIGH],
            "max_angle": r(workspace.MAX_ANGLE),
            "recording_slack": r(workspace.RECORDING_SLACK),
        },
        "objects": objects,
    }


# ---------------------------------------------------------------------------------------------- files
def generate() -> dict[str, str]:
    """Each file's text, as ``make schemas`` writes it."""
    schema = wire_schema()
    docs = {"wire.schema.json": schema, "asyncapi.json": asyncapi(schema), "scene.json": scene_facts()}
    return {name: json.dumps(doc, indent=2, ensure_ascii=False) + "\n" for name, doc in docs.items()}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="write (or --check) the wire contract's schemas")
    parser.add_argument("dir", nargs="?", type=Path, default=SCHEMA_DIR)
    parser.add_argument("--check", action="store_true", help="exit 1 if the files differ from the models")
    args = parser.parse_args(argv)
    stale = []
    for name, text in generate().items():
        path = args.dir / name
        if args.check:
            if not path.exists() or path.read_text() != text:
                stale.append(name)
            continue
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
        print(f"wrote {path}")
    if stale:
        print(f"stale (run make schemas): {', '.join(stale)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
