"""Foxglove's well-known jsonschemas, derived from the protobuf descriptors the installed
``foxglove-sdk`` package ships (``foxglove.messages.<Name>.get_schema()``, a ``FileDescriptorSet``),
with the conventions of Foxglove's published jsonschemas (github.com/foxglove/foxglove-sdk,
``schemas/jsonschema/*.json``): time and duration ``{sec, nsec}``, enums ``oneOf`` of ``const``
integers, bytes base64 strings, every field required except proto3 ``optional`` ones.

A small protobuf wire decoder reads the descriptor set; nothing else of protobuf is needed.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from typing import Any

__all__ = ["foxglove_jsonschema"]



def _varint(b: bytes, i: int) -> tuple[int, int]:
    v = shift = 0
    while True:
        c = b[i]
        i += 1
        v |= (c & 0x7F) << shift
        if c < 0x80:
            return v, i
        shift += 7


def _fields(b: bytes) -> Iterator[tuple[int, int | bytes]]:
    """(field number, value) of one protobuf message: varints as int, length-delimited as bytes."""
    i = 0
    while i < len(b):
        key, i = _varint(b, i)
        num, wire = key >> 3, key & 7
        if wire == 0:
            v, i = _varint(b, i)
            yield num, v
        elif wire == 2:
            n, i = _varint(b, i)
            yield num, b[i : i + n]
            i += n
        elif wire == 1:
            i += 8
        elif wire == 5:
            i += 4
        else:
            raise ValueError(f"protobuf descriptor: wire type {wire}")


def _str(v: int | bytes) -> str:
    return v.decode("utf-8") if isinstance(v, bytes) else str(v)


def _descriptors(fds: bytes) -> tuple[dict[str, list[dict[str, Any]]], dict[str, list[tuple[str, int]]]]:
    """Messages (full name -> fields) and enums (full name -> values) of a FileDescriptorSet."""
    messages: dict[str, list[dict[str, Any]]] = {}
    enums: dict[str, list[tuple[str, int]]] = {}

    def enum(prefix: str, b: bytes) -> None:
        name, values = "", []
        for n, v in _fields(b):
            if n == 1:
                name = _str(v)
            elif n == 2 and isinstance(v, bytes):
                vn, vv = "", 0
                for n2, v2 in _fields(v):
                    if n2 == 1:
                        vn = _str(v2)
                    elif n2 == 2 and isinstance(v2, int):
                        vv = v2
                values.append((vn, vv))
        enums[f"{prefix}.{name}"] = values

    def message(prefix: str, b: bytes) -> None:
        parts = list(_fields(b))
        name = next(_str(v) for n, v in parts if n == 1)
        full = f"{prefix}.{name}"
        fields = []
        for n, v in parts:
            if n == 2 and isinstance(v, bytes):
                f: dict[str, Any] = {"label": 1, "optional": False, "type_name": ""}
                for n2, v2 in _fields(v):
                    if n2 == 1:
                        f["name"] = _str(v2)
                    elif n2 == 4:
                        f["label"] = v2
                    elif n2 == 5:
                        f["type"] = v2
                    elif n2 == 6:
                        f["type_name"] = _str(v2)
                    elif n2 == 17:
                        f["optional"] = bool(v2)
                fields.append(f)
            elif n == 3 and isinstance(v, bytes):
                message(full, v)
            elif n == 4 and isinstance(v, bytes):
                enum(full, v)
        messages[full] = fields

    for n, v in _fields(fds):
        if n != 1 or not isinstance(v, bytes):
            continue
        parts = list(_fields(v))
        package = next((_str(x) for m, x in parts if m == 2), "")
        prefix = f".{package}" if package else ""
        for m, x in parts:
            if m == 4 and isinstance(x, bytes):
                message(prefix, x)
            elif m == 5 and isinstance(x, bytes):
                enum(prefix, x)
    return messages, enums


_TIME = {
    "type": "object",
    "title": "time",
    "properties": {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
    },
}
_DURATION = {
    "type": "object",
    "title": "duration",
    "properties": {
        "sec": {"type": "integer"},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999},
    },
}
_SCALARS: Mapping[int, dict[str, Any]] = {
    1: {"type": "number"},
    2: {"type": "number"},
    3: {"type": "integer"},
    4: {"type": "integer", "minimum": 0},
    5: {"type": "integer"},
    6: {"type": "integer", "minimum": 0},
    7: {"type": "integer", "minimum": 0},
    8: {"type": "boolean"},
    9: {"type": "string"},
    12: {"type": "string", "contentEncoding": "base64"},
    13: {"type": "integer", "minimum": 0},
    15: {"type": "integer"},
    16: {"type": "integer"},
    17: {"type": "integer"},
    18: {"type": "integer"},
}


def _schema_of(full: str, messages: Mapping[str, list[dict[str, Any]]], enums: Mapping[str, Any]) -> dict[str, Any]:
    props: dict[str, Any] = {}
    required = []
    for f in messages[full]:
        t, tn = f["type"], f["type_name"]
        if tn == ".google.protobuf.Timestamp":
            s: dict[str, Any] = dict(_TIME)
        elif tn == ".google.protobuf.Duration":
            s = dict(_DURATION)
        elif t == 11:
            s = _schema_of(tn, messages, enums)
        elif t == 14:
            s = {"title": tn.lstrip("."), "oneOf": [{"title": n, "const": v} for n, v in enums[tn]]}
        else:
            s = dict(_SCALARS[t])
        props[f["name"]] = {"type": "array", "items": s} if f["label"] == 3 else s
        if not f["optional"]:
            required.append(f["name"])
    return {"title": full.lstrip("."), "type": "object", "properties": props, "required": required}


_SCHEMA_CACHE: dict[str, dict[str, Any]] = {}


def foxglove_jsonschema(name: str) -> dict[str, Any]:
    """Foxglove's jsonschema of the well-known schema ``name`` (e.g. ``"foxglove.SceneUpdate"``),
    from the descriptor the installed foxglove-sdk ships (module docstring)."""
    if name not in _SCHEMA_CACHE:
        import foxglove.messages as fm

        short = name.removeprefix("foxglove.")
        cls = getattr(fm, short, None)
        if cls is None or not hasattr(cls, "get_schema"):
            raise ValueError(f"foxglove-sdk has no well-known schema {name!r}")
        sch = cls.get_schema()
        if sch.encoding != "protobuf":
            raise ValueError(f"foxglove-sdk schema {name}: encoding {sch.encoding!r}, not protobuf")
        messages, enums = _descriptors(bytes(sch.data))
        out = _schema_of(f".{name}", messages, enums)
        out["$comment"] = f"derived from foxglove-sdk's {name} protobuf descriptor"
        _SCHEMA_CACHE[name] = out
    return _SCHEMA_CACHE[name]
