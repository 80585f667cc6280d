"""A small JSON Schema checker for tests (the venv has no ``jsonschema``): the keywords Foxglove's
and safesec's schemas use (type incl. lists of types, properties, required, items, enum, const,
oneOf, minimum, maximum, minItems, maxItems). Returns the list of violations (empty: valid).
Not a test module; imported by tests as ``support.jsonschema_lite``."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

__all__ = ["violations"]

_TYPES = {
    "object": lambda v: isinstance(v, dict),
    "array": lambda v: isinstance(v, list),
    "string": lambda v: isinstance(v, str),
    "boolean": lambda v: isinstance(v, bool),
    "integer": lambda v: isinstance(v, int) and not isinstance(v, bool),
    "number": lambda v: isinstance(v, int | float) and not isinstance(v, bool),
    "null": lambda v: v is None,
}


def violations(schema: Mapping[str, Any], v: Any, path: str = "$") -> list[str]:
    out: list[str] = []
    t = schema.get("type")
    if t is not None:
        types = [t] if isinstance(t, str) else list(t)
        if not any(_TYPES[x](v) for x in types):
            return [f"{path}: {v!r:.60} is not {t}"]
    if "const" in schema and v != schema["const"]:
        out.append(f"{path}: {v!r} != const {schema['const']!r}")
    if "enum" in schema and v not in schema["enum"]:
        out.append(f"{path}: {v!r} not in enum")
    if "oneOf" in schema:
        n = sum(1 for s in schema["oneOf"] if not violations(s, v, path))
        if n != 1:
            out.append(f"{path}: {v!r:.60} matches {n} of oneOf")
    if _TYPES["number"](v):
        if "minimum" in schema and v < schema["minimum"]:
            out.append(f"{path}: {v} < minimum {schema['minimum']}")
        if "maximum" in schema and v > schema["maximum"]:
            out.append(f"{path}: {v} > maximum {schema['maximum']}")
    if isinstance(v, dict):
        for k in schema.get("required", []):
            if k not in v:
                out.append(f"{path}: missing required {k!r}")
        for k, s in schema.get("properties", {}).items():
            if k in v:
                out.extend(violations(s, v[k], f"{path}.{k}"))
    if isinstance(v, list):
        if "minItems" in schema and len(v) < schema["minItems"]:
            out.append(f"{path}: fewer than {schema['minItems']} items")
        if "maxItems" in schema and len(v) > schema["maxItems"]:
            out.append(f"{path}: more than {schema['maxItems']} items")
        if "items" in schema:
            for i, x in enumerate(v):
                out.extend(violations(schema["items"], x, f"{path}[{i}]"))
    return out
