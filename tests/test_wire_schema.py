"""The committed wire schemas (``schemas/``, ``make schemas``) are what the models generate, and they accept
exactly what the receivers' decoder accepts: every message type, every field dropped, every bound met and
crossed, every unknown field, wrong types, patterns and enumerations, each judged by both."""

from __future__ import annotations

import copy
import json
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import jsonschema
import msgpack
import numpy as np
import pytest

from common import codec, keys, wire_schema
from common import messages as m
from common.scripted_operator import scripted_task_demo
from input_station.demo_files import encode_job
from input_station.steps import encode_task

SCHEMAS = Path(__file__).resolve().parent.parent / "schemas"


def test_the_committed_schemas_are_what_the_models_generate() -> None:
    for name, text in wire_schema.generate().items():
        committed = (SCHEMAS / name).read_text()
        assert committed == text, f"schemas/{name} is stale: run make schemas"


def test_the_check_mode_finds_a_stale_file(tmp_path: Path) -> None:
    assert wire_schema.main([str(tmp_path)]) == 0
    assert wire_schema.main([str(tmp_path), "--check"]) == 0
    doc = json.loads((tmp_path / "wire.schema.json").read_text())
    doc["$defs"]["DmpSpec"]["properties"]["weights"]["items"]["maxItems"] = 600  # the old 600/500 mismatch
    (tmp_path / "wire.schema.json").write_text(json.dumps(doc, indent=2) + "\n")
    assert wire_schema.main([str(tmp_path), "--check"]) == 1


def test_the_asyncapi_document_names_every_link_key_and_its_message() -> None:
    doc = json.loads((SCHEMAS / "asyncapi.json").read_text())
    assert doc["asyncapi"].startswith("3.")
    got = {
        ch["address"].replace("{job_id}", "*").replace("{site}", "*"): next(iter(ch["messages"]))
        for ch in doc["channels"].values()
    }
    assert got == {keys.PATTERN[k]: k.message_type for k in keys.Kind}
    for msg in doc["components"]["messages"].values():
        ref = msg["payload"]["$ref"].rsplit("/", 1)[1]
        assert ref in doc["components"]["schemas"]
    text = json.dumps(doc)
    assert "#/$defs/" not in text  # every reference resolves inside the document


def test_the_scene_facts_are_the_scenes() -> None:
    from common import scene

    facts = json.loads((SCHEMAS / "scene.json").read_text())
    assert facts["hand_start_pose"] == pytest.approx(list(scene.DEFAULT_HAND_POSE))
    assert facts["tool_point_height_in_top_grasp"] == scene.GRASP_CLEARANCE
    assert set(facts["objects"]) == {*scene.OBJECTS, *scene.PADS}
    box = facts["objects"]["box"]
    assert box["size"] == list(scene.OBJECTS["box"].size)
    # the top-grasp goal the facts describe is the scene's own
    pose = np.array([0.05, -0.1, box["rest_height"], 0.0, 0.0, 0.3])
    goal = scene.grasp_pose("box", pose)
    assert goal[:2] == pytest.approx(pose[:2]) and goal[2] == pytest.approx(
        facts["tool_point_height_in_top_grasp"]
    )
    assert goal[5] == pytest.approx(pose[5])


# ---------------------------------------------------------------------------------------------- the corpus
def _validator() -> jsonschema.protocols.Validator:
    """A validator of the committed schema, with its one convention: an integer is a msgpack integer."""
    schema = json.loads((SCHEMAS / "wire.schema.json").read_text())
    base = jsonschema.Draft202012Validator
    checker = base.TYPE_CHECKER.redefine(
        "integer", lambda _c, v: isinstance(v, int) and not isinstance(v, bool)
    ).redefine(
        "number", lambda _c, v: isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
    )
    cls = jsonschema.validators.extend(base, type_checker=checker)
    cls.check_schema(schema)
    return cls(schema)


def _tree(message: m.WireMessage) -> dict[str, Any]:
    """The message as a receiver's msgpack.unpackb gives it, each array read as nested lists."""
    data = codec.encode(message)
    return msgpack.unpackb(data, ext_hook=lambda _c, p: codec.unpack_array(p).tolist(), raw=False)


def _samples() -> dict[str, dict[str, Any]]:
    grasp = scripted_task_demo("grasp", target="box")
    request = encode_job(grasp.demo, "box", grasp.poses["box"], n_basis=10)
    tower_demo = scripted_task_demo("tower")
    tower = encode_task(tower_demo.demo, tower_demo.poses, n_basis=10)
    jid = keys.new_job_id()
    dmp = request.dmp
    out = {
        "JobRequest": request.model_copy(update={"object_name": "box"}),
        "JobRequest tower": tower,
        "JobCancel": m.JobCancel(job_id=jid, reason="stop"),
        "ResultAck": m.ResultAck(job_id=jid),
        "JobAck": m.JobAck(job_id=jid, duplicate=True),
        "JobStatus": m.JobStatus(
            job_id=jid,
            seq=3,
            state="rejected",
            best_cost=1.5,
            fingers=2,
            error="x",
            reason="bad_pose",
            story="s",
        ),
        "JobResult": m.JobResult(
            job_id=jid, seq=9, state="succeeded", success=True, lifted=True, fingers=4, best_cost=0.5, dmp=dmp
        ),
        "WorldState": m.WorldState(seq=1, objects={"box": np.zeros(6), "cube1": np.ones(6)}),
        "Heartbeat": m.Heartbeat(
            sender="input", seq=4, expected_delay=0.8, last_seen=2, status_seqs={jid: 3}
        ),
    }
    trees = {name: _tree(msg) for name, msg in out.items()}
    for tree in trees.values():
        tree.setdefault("schema_minor", m.SCHEMA_MINOR)
    return trees


def _accepts(tree: Any) -> tuple[bool, str]:
    try:
        codec.decode(msgpack.packb(tree, use_bin_type=True), max_size=1 << 22)
    except codec.WireError as exc:
        return False, exc.message
    return True, ""


def _paths(tree: Any, path: tuple[Any, ...] = ()) -> Iterator[tuple[tuple[Any, ...], Any]]:
    """Every (path, value) inside ``tree``: map entries and the first two items of each list."""
    if isinstance(tree, dict):
        for k, v in tree.items():
            yield (*path, k), v
            yield from _paths(v, (*path, k))
    elif isinstance(tree, list):
        for i, v in enumerate(tree[:2]):
            if isinstance(v, dict | list):
                yield (*path, i), v
                yield from _paths(v, (*path, i))


def _subschema(schema: dict[str, Any], root: dict[str, Any], tree: Any, path: tuple[Any, ...]) -> list[dict]:
    """The schemas (non-null branches) that govern the value at ``path`` of ``tree``."""
    current = [_resolve(root, schema)]
    node = tree
    for step in path:
        nxt: list[dict] = []
        for s in current:
            for b in _branches(root, s):
                if isinstance(step, str) and "properties" in b and step in b["properties"]:
                    nxt.append(_resolve(root, b["properties"][step]))
                elif isinstance(step, str) and "patternProperties" in b:
                    nxt.extend(_resolve(root, p) for p in b["patternProperties"].values())
                elif isinstance(step, int) and "items" in b:
                    nxt.append(_resolve(root, b["items"]))
        current = nxt
        node = node[step]
    return [b for s in current for b in _branches(root, s)]


def _resolve(root: dict[str, Any], s: dict[str, Any]) -> dict[str, Any]:
    while "$ref" in s:
        s = root["$defs"][s["$ref"].rsplit("/", 1)[1]]
    return s


def _branches(root: dict[str, Any], s: dict[str, Any]) -> list[dict[str, Any]]:
    if "anyOf" in s:
        return [_resolve(root, b) for b in s["anyOf"] if b.get("type") != "null"]
    return [s]


def _set(tree: dict[str, Any], path: tuple[Any, ...], value: Any) -> dict[str, Any]:
    out = copy.deepcopy(tree)
    node: Any = out
    for step in path[:-1]:
        node = node[step]
    node[path[-1]] = value
    return out


def _drop(tree: dict[str, Any], path: tuple[Any, ...]) -> dict[str, Any]:
    out = copy.deepcopy(tree)
    node: Any = out
    for step in path[:-1]:
        node = node[step]
    del node[path[-1]]
    return out


def _mutations(tree: dict[str, Any], root: dict[str, Any]) -> Iterator[tuple[str, dict[str, Any]]]:
    """Variants of one valid message, each at or beyond one rule of the schema."""
    message = root["$defs"][tree["type"]]
    yield "unknown top-level field", {**tree, "colour": 1}
    for path, value in _paths(tree):
        where = ".".join(map(str, path))
        schemas = _subschema(message, root, tree, path)
        if isinstance(path[-1], str):
            yield f"{where} dropped", _drop(tree, path)
            yield f"{where} as a string", _set(tree, path, "x")
            yield f"{where} as nil", _set(tree, path, None)
        if isinstance(value, dict):
            yield f"unknown field in {where}", _set(tree, path, {**value, "colour": 1})
        for s in schemas:
            kind = s.get("type")
            if isinstance(value, bool) or kind == "boolean":
                continue
            if kind in ("integer", "number") and isinstance(value, int | float):
                step = 1 if kind == "integer" else None
                for bound, beyond in (("minimum", -1), ("maximum", +1)):
                    if bound in s:
                        b = s[bound]
                        yield f"{where} at {bound} {b}", _set(tree, path, b)
                        off = b + beyond if step else math.nextafter(b, beyond * math.inf)
                        yield f"{where} beyond {bound} {b}", _set(tree, path, off)
                for bound in ("exclusiveMinimum", "exclusiveMaximum"):
                    if bound in s and abs(s[bound]) < 2**62:
                        yield f"{where} at {bound} {s[bound]}", _set(tree, path, s[bound])
                if kind == "integer":
                    yield f"{where} as a float", _set(tree, path, float(value))
            if kind == "string" and isinstance(value, str):
                if "maxLength" in s:
                    n = s["maxLength"]
                    yield f"{where} of {n} chars", _set(tree, path, "a" * n)
                    yield f"{where} of {n + 1} chars", _set(tree, path, "a" * (n + 1))
                if "pattern" in s:
                    yield f"{where} upper-cased", _set(tree, path, value.upper() + "Z")
                if "enum" in s or "const" in s:
                    yield f"{where} unknown value", _set(tree, path, value + "_nope")
            if kind == "array" and isinstance(value, list) and value and not isinstance(value[0], dict):
                if isinstance(value[0], list):  # weights: K columns from 1 to MAX_BASIS and one more
                    inner = s["items"]
                    for k in (inner["minItems"], inner["maxItems"], inner["maxItems"] + 1, 0):
                        yield f"{where} with {k} columns", _set(tree, path, [[0.0] * k for _ in value])
                else:
                    yield f"{where} one longer", _set(tree, path, [*value, 0.0])
                    yield f"{where} one shorter", _set(tree, path, value[:-1])
                    yield f"{where} with a nan", _set(tree, path, [math.nan, *value[1:]])
                    yield f"{where} with a string", _set(tree, path, ["x", *value[1:]])


# What the decoder refuses by a rule across fields (``x-mmt-rules``, which JSON Schema cannot state): the
# words of its refusal, and the rule of the schema that says it.
ACROSS_FIELDS = {
    "ragged nested list": "the 6 rows of weights have one length K",
    "names its first object exactly": "a task with then names object_name",
    "task has the steps": "are the steps of task_kind",
}


def _rules(root: dict[str, Any]) -> str:
    return " | ".join(r for d in root["$defs"].values() for r in d.get("x-mmt-rules", []))


def test_the_schema_and_the_decoder_agree_on_every_rule() -> None:
    validator = _validator()
    root = validator.schema
    rules = _rules(root)
    checked = across = 0
    disagreements = []
    for name, tree in _samples().items():
        assert validator.is_valid(tree), f"{name}: {next(validator.iter_errors(tree)).message}"
        assert _accepts(tree)[0], name
        for what, variant in _mutations(tree, root):
            schema_ok = validator.is_valid(variant)
            decoder_ok, why = _accepts(variant)
            checked += 1
            rule = next((r for words, r in ACROSS_FIELDS.items() if words in why), None)
            if schema_ok and not decoder_ok and rule is not None and rule in rules:
                across += 1
                continue
            if schema_ok != decoder_ok:
                disagreements.append(f"{name}: {what}: schema {schema_ok}, decoder {decoder_ok} {why[:200]}")
    assert not disagreements, "\n".join(disagreements)
    print(f"{checked} variants judged by both, {across} refused by a rule across fields")
    assert checked > 500 and across < checked / 10, (checked, across)


def test_a_message_leaving_out_demo_amplitude_gets_goal_minus_start() -> None:
    tree = _samples()["JobRequest"]
    del tree["dmp"]["demo_amplitude"]
    assert _validator().is_valid(tree)
    request = codec.decode(msgpack.packb(tree), expect=m.JobRequest)
    assert np.array_equal(request.dmp.demo_amplitude, request.dmp.goal - request.dmp.start)
    assert np.any(request.dmp.demo_amplitude)
