"""Bytes on the wire: msgpack with NumPy arrays, a size limit, and one error type for every bad input.

A message is one msgpack map with ``str`` keys: the model's fields (``schema_version`` and ``type`` among
them; ``schema_minor`` left out when it is 0, so a 1.0 or 2.0 message is byte for byte what builds before
minors wrote), nested models as maps, and arrays as msgpack extension type 1 holding the raw little-endian
bytes (docs/wire.md#encoding)::

    ext 1 payload = dtype code (u8) · ndim (u8) · ndim × length (u32 LE) · C-order data

so a ``(6, 50)`` float64 weight matrix costs its 2400 bytes plus 12, never a per-element encoding. dtype
codes: 0 float64, 1 float32, 2 int64, 3 int32, 4 uint8.

Errors. :func:`decode` turns *any* bad input into :class:`WireError` and never raises anything else; its
``reason`` is a :class:`Reason` (machine-readable), its ``message`` says what was wrong in words and
``field`` which field, when one is to blame:

=================  ==============================================================================
reason             when
=================  ==============================================================================
``too_large``      more bytes than the limit (checked before parsing; also refused by :func:`encode`)
``malformed``      not bytes, not msgpack, truncated, trailing bytes, non-UTF-8 text, bad array payload
``not_a_message``  the top level is not a map
``schema_version`` ``schema_version`` missing or not one of :data:`~common.messages.SUPPORTED_VERSIONS`,
                   or ``schema_minor`` not a non-negative integer
``unknown_type``   ``type`` missing or not a known message class
``unexpected_type`` a known message, but not one the caller said it expects
``bad_array``      an array of the wrong shape or dtype (e.g. weights that are not ``(6, K)``)
``non_finite``     NaN or infinity in any number or array
``invalid``        anything else the model refuses: missing field, wrong type, out of range, bad id
``unencodable``    (:func:`encode` only) not a message, or a value msgpack cannot carry
=================  ==============================================================================

Versions (docs/wire.md#versions): a message of a newer minor of a major this build reads than the build
knows (:data:`~common.messages.KNOWN_MINORS`) may carry optional fields this build does not know: they are
dropped before validation, and each (message type, field path) is logged once per process. A message of
a minor this build knows is held to its fields exactly (an unknown field is ``invalid``).
"""

from __future__ import annotations

import logging
import struct
import threading
from enum import StrEnum
from typing import Any, Final, TypeVar, overload

import msgpack
import numpy as np
from pydantic import ValidationError

from common.messages import KNOWN_MINORS, MAX_MINOR, MESSAGE_TYPES, SUPPORTED_VERSIONS, WireMessage, WireModel

log = logging.getLogger(__name__)

DEFAULT_MAX_SIZE: Final = 64 * 1024
"""Default limit on an encoded message, bytes. A K = 50 JobRequest is about 3.5 KB."""
ENCODING: Final = "application/msgpack"
"""The Zenoh encoding of our payloads; :func:`encoding_for` adds the message type as its schema."""

_EXT_NDARRAY: Final = 1
_DTYPES: Final[dict[int, np.dtype[Any]]] = {
    0: np.dtype("<f8"),
    1: np.dtype("<f4"),
    2: np.dtype("<i8"),
    3: np.dtype("<i4"),
    4: np.dtype("u1"),
}
_MAX_NDIM: Final = 8

M = TypeVar("M", bound=WireMessage)


class Reason(StrEnum):
    TOO_LARGE = "too_large"
    MALFORMED = "malformed"
    NOT_A_MESSAGE = "not_a_message"
    SCHEMA_VERSION = "schema_version"
    UNKNOWN_TYPE = "unknown_type"
    UNEXPECTED_TYPE = "unexpected_type"
    BAD_ARRAY = "bad_array"
    NON_FINITE = "non_finite"
    INVALID = "invalid"
    UNENCODABLE = "unencodable"


class WireError(Exception):
    """A message that cannot be encoded or decoded. ``reason`` is machine-readable, ``message`` is for
    people (and fit for a ``rejected`` status), ``field`` is the dotted path of the field at fault."""

    def __init__(self, reason: Reason, message: str, field: str | None = None) -> None:
        super().__init__(f"{reason.value}: {message}")
        self.reason = reason
        self.message = message
        self.field = field


# ---------------------------------------------------------------------------------------------- encode
def encode(message: WireMessage, *, max_size: int = DEFAULT_MAX_SIZE) -> bytes:
    """The msgpack bytes of ``message``; :class:`WireError` if it is not a message or exceeds ``max_size``."""
    if not isinstance(message, WireMessage):
        raise WireError(Reason.UNENCODABLE, f"not a wire message: {type(message).__name__}")
    fields = message.model_dump()
    if fields.get("schema_minor") == 0:
        del fields["schema_minor"]
    try:
        data = msgpack.packb(fields, default=_pack_default, use_bin_type=True)
    except (TypeError, ValueError, OverflowError) as exc:
        raise WireError(Reason.UNENCODABLE, f"cannot encode {type(message).__name__}: {exc}") from exc
    if len(data) > max_size:
        raise WireError(
            Reason.TOO_LARGE,
            f"{type(message).__name__} is {len(data)} bytes, over the {max_size}-byte limit",
        )
    return data


def encoding_for(message: WireMessage | type[WireMessage]) -> str:
    """``application/msgpack;<MessageType>``: the Zenoh encoding string to publish ``message`` with."""
    cls = message if isinstance(message, type) else type(message)
    return f"{ENCODING};{cls.__name__}"


def _pack_default(obj: Any) -> Any:
    if isinstance(obj, np.ndarray):
        return msgpack.ExtType(_EXT_NDARRAY, pack_array(obj))
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot encode a {type(obj).__name__}")


def pack_array(a: np.ndarray) -> bytes:
    """The extension payload of one array (header and raw little-endian C-order bytes)."""
    dt = a.dtype.newbyteorder("<")
    code = next((c for c, d in _DTYPES.items() if d == dt), None)
    if code is None:
        raise TypeError(
            f"arrays of dtype {a.dtype} are not carried (only {sorted(str(d) for d in _DTYPES.values())})"
        )
    if a.ndim > _MAX_NDIM:
        raise TypeError(f"arrays of more than {_MAX_NDIM} dimensions are not carried")
    body = np.ascontiguousarray(a, dtype=dt).tobytes()
    return struct.pack(f"<BB{a.ndim}I", code, a.ndim, *a.shape) + body


def unpack_array(payload: bytes) -> np.ndarray:
    """Inverse of :func:`pack_array`; :class:`WireError` (``malformed``) on any inconsistency."""
    if len(payload) < 2:
        raise WireError(Reason.MALFORMED, "array payload shorter than its header")
    code, ndim = payload[0], payload[1]
    dt = _DTYPES.get(code)
    if dt is None:
        raise WireError(Reason.MALFORMED, f"unknown array dtype code {code}")
    if ndim > _MAX_NDIM:
        raise WireError(Reason.MALFORMED, f"array of {ndim} dimensions (at most {_MAX_NDIM})")
    head = 2 + 4 * ndim
    if len(payload) < head:
        raise WireError(Reason.MALFORMED, "array payload shorter than its header")
    shape = struct.unpack_from(f"<{ndim}I", payload, 2)
    n = 1
    for s in shape:
        n *= s
    if len(payload) - head != n * dt.itemsize:
        raise WireError(
            Reason.MALFORMED,
            f"array of shape {shape} and dtype {dt} needs {n * dt.itemsize} bytes, got {len(payload) - head}",
        )
    return np.frombuffer(payload, dtype=dt, offset=head).reshape(shape).astype(dt.newbyteorder("="))


# ---------------------------------------------------------------------------------------------- decode
@overload
def decode(data: bytes | bytearray | memoryview, *, max_size: int = ...) -> WireMessage: ...
@overload
def decode(
    data: bytes | bytearray | memoryview, *, expect: type[M] | tuple[type[M], ...], max_size: int = ...
) -> M: ...
def decode(
    data: bytes | bytearray | memoryview,
    *,
    expect: type[M] | tuple[type[M], ...] | None = None,
    max_size: int = DEFAULT_MAX_SIZE,
) -> M | WireMessage:
    """Parse and validate one message. ``expect`` (a class or a tuple of classes) refuses other known
    types with ``unexpected_type``. Raises only :class:`WireError`."""
    try:
        return _decode(data, expect, max_size)
    except WireError:
        raise
    except Exception as exc:  # the contract: nothing but WireError leaves this function
        raise WireError(Reason.INVALID, f"undecodable input ({type(exc).__name__}: {exc})") from exc


def _decode(data: Any, expect: Any, max_size: int) -> Any:
    if not isinstance(data, bytes | bytearray | memoryview):
        raise WireError(Reason.MALFORMED, f"expected bytes, got {type(data).__name__}")
    size = len(memoryview(data).cast("B"))
    if size > max_size:
        raise WireError(Reason.TOO_LARGE, f"{size} bytes, over the {max_size}-byte limit")
    try:
        obj = msgpack.unpackb(
            data,
            raw=False,
            strict_map_key=True,
            use_list=True,
            ext_hook=_ext_hook,
        )
    except WireError:
        raise
    except msgpack.ExtraData as exc:
        raise WireError(Reason.MALFORMED, "trailing bytes after the message") from exc
    except Exception as exc:  # UnpackValueError, FormatError, StackError, UnicodeDecodeError, ValueError
        raise WireError(Reason.MALFORMED, f"not valid msgpack ({type(exc).__name__}: {exc})") from exc
    if not isinstance(obj, dict):
        raise WireError(Reason.NOT_A_MESSAGE, f"a message is a map, got a {type(obj).__name__}")
    _check_keys(obj, "")
    version = obj.get("schema_version")
    if type(version) is not int or version not in SUPPORTED_VERSIONS:
        supported = ", ".join(map(str, SUPPORTED_VERSIONS))
        what = "missing" if version is None else f"{version!r}"
        if type(version) is int:
            what = f"{version} (a major this build does not read; a different major is incompatible)"
        raise WireError(
            Reason.SCHEMA_VERSION,
            f"schema_version {what} is not one of the supported majors {supported}",
            "schema_version",
        )
    minor = obj.get("schema_minor", 0)
    if type(minor) is not int or not 0 <= minor <= MAX_MINOR:
        raise WireError(
            Reason.SCHEMA_VERSION,
            f"schema_minor {minor!r} is not an integer from 0 to {MAX_MINOR}",
            "schema_minor",
        )
    tag = obj.get("type")
    cls = MESSAGE_TYPES.get(tag) if isinstance(tag, str) else None
    if cls is None:
        hint = " (sent as msgpack bin; text is str)" if isinstance(tag, bytes) else ""
        raise WireError(Reason.UNKNOWN_TYPE, f"unknown message type {str(tag)[:64]!r}{hint}", "type")
    if expect is not None and not issubclass(cls, expect):
        names = [c.__name__ for c in (expect if isinstance(expect, tuple) else (expect,))]
        raise WireError(Reason.UNEXPECTED_TYPE, f"got {cls.__name__}, expected {' or '.join(names)}", "type")
    if minor > KNOWN_MINORS[version]:
        obj = _drop_unknown(cls, obj, cls.__name__, f"{version}.{minor}")
    try:
        return cls.model_validate(obj)
    except ValidationError as exc:
        raise _from_validation(cls.__name__, exc) from exc


def _check_keys(obj: Any, path: str, depth: int = 0) -> None:
    """Every map key is text: a msgpack ``bin`` key (bytes) is ``malformed``, named, never mistaken for a
    missing field."""
    if depth > 64:
        return  # msgpack's own nesting limit stops deeper input; the model refuses what is left
    if isinstance(obj, dict):
        for k, v in obj.items():
            if not isinstance(k, str):
                kind = "msgpack bin (bytes)" if isinstance(k, bytes) else type(k).__name__
                where = f" in {path}" if path else ""
                raise WireError(
                    Reason.MALFORMED,
                    f"map key {str(k)[:64]}{where} is {kind}; map keys must be msgpack str (UTF-8 text)",
                    path or None,
                )
            _check_keys(v, f"{path}.{k}" if path else k, depth + 1)
    elif isinstance(obj, list):
        for i, v in enumerate(obj[:MAX_CHECKED_ITEMS]):
            _check_keys(v, f"{path}.{i}", depth + 1)


MAX_CHECKED_ITEMS: Final = 4096

_ignored_lock = threading.Lock()
_ignored: set[tuple[str, str]] = set()
"""(message type, field path) of every unknown field already logged (each is logged once)."""


def _drop_unknown(model: type[WireModel], obj: dict[str, Any], path: str, version: str) -> dict[str, Any]:
    """``obj`` without the fields ``model`` does not know, at every level (a newer minor's optional
    fields), each logged the first time it is seen."""
    out: dict[str, Any] = {}
    for key, value in obj.items():
        field = model.model_fields.get(key)
        if field is None:
            _log_ignored(path.split(".", 1)[0], f"{path}.{key}", version)
            continue
        nested = _nested_model(field.annotation)
        if nested is not None and isinstance(value, dict):
            value = _drop_unknown(nested, value, f"{path}.{key}", version)
        elif nested is not None and isinstance(value, list):
            value = [
                _drop_unknown(nested, v, f"{path}.{key}", version) if isinstance(v, dict) else v
                for v in value
            ]
        out[key] = value
    return out


def _nested_model(annotation: Any) -> type[WireModel] | None:
    """The wire model a field holds (itself, optional, or in a tuple), or None."""
    if isinstance(annotation, type) and issubclass(annotation, WireModel):
        return annotation
    for arg in getattr(annotation, "__args__", ()) or ():
        found = _nested_model(arg)
        if found is not None:
            return found
    origin = getattr(annotation, "__origin__", None)
    return _nested_model(origin) if origin is not None and origin is not annotation else None


def _log_ignored(type_name: str, field: str, version: str) -> None:
    with _ignored_lock:
        if (type_name, field) in _ignored or len(_ignored) > 10_000:
            return
        _ignored.add((type_name, field))
    log.warning(
        "ignored field %s of a %s message: version %s is newer than this build knows, and a newer minor's "
        "fields are optional (logged once)",
        field[:200],
        type_name,
        version,
    )


def _ext_hook(code: int, payload: bytes) -> Any:
    if code != _EXT_NDARRAY:
        raise WireError(Reason.MALFORMED, f"unknown msgpack extension type {code}")
    return unpack_array(payload)


_NON_FINITE_ERRORS: Final = frozenset({"non_finite", "finite_number"})
_ARRAY_ERRORS: Final = frozenset({"array_shape", "array_dtype"})


def _from_validation(type_name: str, exc: ValidationError) -> WireError:
    errors = exc.errors(include_url=False, include_input=False)
    kinds: frozenset[str] = frozenset(e["type"] for e in errors)
    if kinds & _NON_FINITE_ERRORS:
        reason, pick = Reason.NON_FINITE, _NON_FINITE_ERRORS
    elif kinds & _ARRAY_ERRORS:
        reason, pick = Reason.BAD_ARRAY, _ARRAY_ERRORS
    else:
        reason, pick = Reason.INVALID, kinds
    first = next(e for e in errors if e["type"] in pick)
    field = ".".join(str(p) for p in first["loc"]) or None
    parts = [f"{'.'.join(str(p) for p in e['loc']) or '(message)'}: {e['msg']}" for e in errors[:5]]
    more = f" (and {len(errors) - 5} more)" if len(errors) > 5 else ""
    return WireError(reason, f"invalid {type_name}: " + "; ".join(parts) + more, field)
