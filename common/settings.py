"""TOML settings validated by pydantic, with errors that name the field.

Every daemon reads one TOML file into a pydantic model at start-up (docs/architecture.md#configuration).
:func:`load_toml` and
:func:`parse_toml` do that and turn any failure (unreadable file, bad TOML, a value the model refuses)
into :class:`SettingsError`, whose message names the file and each offending field as a dotted path::

    relay.toml: input.listen.0: endpoint 'tcp/127.0.0.1' has no port
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Any, TypeVar

from pydantic import BaseModel, ValidationError

T = TypeVar("T", bound=BaseModel)


class SettingsError(ValueError):
    """Settings that cannot be used; ``fields`` lists the dotted paths at fault (empty if the file itself
    is unreadable or not TOML)."""

    def __init__(self, message: str, fields: tuple[str, ...] = ()) -> None:
        super().__init__(message)
        self.fields = fields


def format_validation_error(exc: ValidationError, source: str) -> SettingsError:
    """One line per error, ``source: field.path: message``."""
    lines = []
    fields = []
    for e in exc.errors(include_url=False):
        path = ".".join(str(p) for p in e["loc"]) or "(top level)"
        fields.append(path)
        lines.append(f"{source}: {path}: {e['msg']}")
    return SettingsError("\n".join(lines), tuple(fields))


def validate(model: type[T], data: dict[str, Any], source: str = "settings") -> T:
    """``model.model_validate(data)`` with errors as :class:`SettingsError`."""
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise format_validation_error(exc, source) from None


def parse_toml(model: type[T], text: str, source: str = "settings") -> T:
    """Parse TOML text into ``model``."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise SettingsError(f"{source}: not valid TOML: {exc}") from None
    return validate(model, data, source)


def load_toml(model: type[T], path: str | Path) -> T:
    """Read and validate a TOML file into ``model``."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise SettingsError(f"{p}: cannot read: {exc}") from None
    return parse_toml(model, text, str(p))
