"""JSON Schemas of the records this project writes: a small validator, the schema files, and
the generators that write them from the typed definitions.

The protocol's messages (msgpack on Zenoh, byte for byte on a mission log's ``/protocol/...``
channels) have one schema each in ``protocol/schemas/<kind>.json``, written by
:func:`message_schema` from the message dataclasses (``python -m protocol.schema`` rewrites
them; ``tests/test_schemas.py`` checks the files are up to date and that real messages pass).
The ground's records (``/mission/*``, ``/plot/*``, the summary) have theirs in
``ground/schemas/``, written from :mod:`ground.records`' TypedDicts with
:func:`typed_dict_schema`.  A msgpack map is validated as the JSON value it maps to.

:func:`validate` implements the part of JSON Schema (draft 2020-12) these files use, so that
the package needs no validator at run time: ``type``, ``enum``, ``const``, ``properties``,
``required``, ``additionalProperties``, ``items``, ``minItems``, ``maxItems``, ``minimum``,
``maximum``, ``minLength``, ``maxLength``, ``pattern``, ``anyOf``, ``allOf``, ``if`` /
``then``, and ``$ref`` to ``#/$defs/...``; annotations (``title``, ``description``, ``$id``,
``$schema``) are ignored.  One deliberate difference: a number must be finite (JSON has no
NaN).  The tests check it agrees with the ``jsonschema`` package on the schemas and records.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import sys
import types
import typing
from collections.abc import Mapping
from enum import StrEnum
from pathlib import Path
from typing import Any

DRAFT = "https://json-schema.org/draft/2020-12/schema"
SCHEMA_DIR = Path(__file__).resolve().parent / "schemas"
"""The protocol messages' schema files, one per message kind."""


class SchemaError(ValueError):
    """A value does not match its schema; the message names where (``a.b[2].c``) and why."""


# --------------------------------------------------------------------------- validation

_TYPES: dict[str, Any] = {
    "object": lambda v: isinstance(v, Mapping),
    "array": lambda v: isinstance(v, list | tuple),
    "string": lambda v: isinstance(v, str),
    "integer": lambda v: (isinstance(v, int) and not isinstance(v, bool))
    or (isinstance(v, float) and v.is_integer()),
    "number": lambda v: isinstance(v, int | float) and not isinstance(v, bool),
    "boolean": lambda v: isinstance(v, bool),
    "null": lambda v: v is None,
}


def _kind(v: Any) -> str:
    for name in ("null", "boolean", "integer", "number", "string", "array", "object"):
        if _TYPES[name](v):
            return name
    return type(v).__name__


def _errors(v: Any, s: Any, where: str, root: Mapping[str, Any]) -> list[str]:
    """Every way ``v`` breaks schema ``s`` (first ones first), as ``where: why`` lines."""
    if s is True or s == {}:
        return []
    if s is False:
        return [f"{where}: not allowed here"]
    if "$ref" in s:
        ref = s["$ref"]
        if not ref.startswith("#/$defs/"):
            raise ValueError(f"schema: only #/$defs/ references are supported, got {ref!r}")
        return _errors(v, root["$defs"][ref[len("#/$defs/"):]], where, root)
    t = s.get("type")
    if t is not None:
        names = [t] if isinstance(t, str) else list(t)
        if not any(_TYPES[n](v) for n in names):
            return [f"{where}: expected {' or '.join(names)}, got {_kind(v)}"]
    if isinstance(v, float) and not math.isfinite(v):
        return [f"{where}: {v} is not a finite number"]
    if "const" in s and v != s["const"]:
        return [f"{where}: must be {s['const']!r}, got {v!r}"]
    if "enum" in s and v not in s["enum"]:
        return [f"{where}: {v!r} is not one of {', '.join(map(repr, s['enum']))}"]
    out: list[str] = []
    if _TYPES["number"](v):
        if "minimum" in s and v < s["minimum"]:
            out.append(f"{where}: {v} is below the minimum {s['minimum']}")
        if "maximum" in s and v > s["maximum"]:
            out.append(f"{where}: {v} is above the maximum {s['maximum']}")
    if isinstance(v, str):
        if "minLength" in s and len(v) < s["minLength"]:
            out.append(f"{where}: shorter than {s['minLength']} characters")
        if "maxLength" in s and len(v) > s["maxLength"]:
            out.append(f"{where}: longer than {s['maxLength']} characters")
        if "pattern" in s and not re.search(s["pattern"], v):
            out.append(f"{where}: {v[:40]!r} does not match {s['pattern']}")
    if _TYPES["array"](v):
        if "minItems" in s and len(v) < s["minItems"]:
            out.append(f"{where}: fewer than {s['minItems']} items")
        if "maxItems" in s and len(v) > s["maxItems"]:
            out.append(f"{where}: more than {s['maxItems']} items")
        if "items" in s:
            for i, item in enumerate(v):
                out += _errors(item, s["items"], f"{where}[{i}]", root)
    if isinstance(v, Mapping):
        props = s.get("properties", {})
        for key in s.get("required", ()):
            if key not in v:
                out.append(f"{where}: missing field {key!r}")
        extra = s.get("additionalProperties", True)
        for key, item in v.items():
            if key in props:
                out += _errors(item, props[key], f"{where}.{key}", root)
            elif extra is False:
                out.append(f"{where}: unexpected field {str(key)[:40]!r}")
            else:
                out += _errors(item, extra, f"{where}.{key}", root)
    for sub in s.get("allOf", ()):
        out += _errors(v, sub, where, root)
    if "anyOf" in s:
        tried = [_errors(v, sub, where, root) for sub in s["anyOf"]]
        if all(tried):  # say why the branch of the right type failed, if one is
            out += min(tried, key=lambda e: (e[0].startswith(f"{where}: expected "), len(e)))
    if "if" in s and not _errors(v, s["if"], where, root):
        out += _errors(v, s.get("then", True), where, root)
    return out


def errors(value: Any, schema: Mapping[str, Any], where: str = "") -> list[str]:
    """Every way ``value`` breaks ``schema``, as ``where: why`` lines (empty: it is valid)."""
    return _errors(value, schema, where or str(schema.get("title", "value")), schema)


def validate(value: Any, schema: Mapping[str, Any], where: str = "") -> None:
    """Raise :class:`SchemaError` naming the first place ``value`` breaks ``schema``."""
    found = errors(value, schema, where)
    if found:
        raise SchemaError(found[0])


def load(path: str | Path) -> dict[str, Any]:
    """A schema file."""
    return json.loads(Path(path).read_text())


def message_schema_file(kind: str) -> Path:
    """The schema file of the protocol message ``kind`` (``measure``, ``reading``, ...)."""
    return SCHEMA_DIR / f"{kind}.json"


# --------------------------------------------------------------------------- generators


def _doc(obj: Any) -> str:
    """The first paragraph of a docstring, on one line."""
    text = (obj.__doc__ or "").strip().split("\n\n")[0]
    return " ".join(text.split())


def _field_schema(tp: Any, meta: Mapping[str, Any], defs: dict[str, Any]) -> dict[str, Any]:
    """The schema of one protocol message field (see ``protocol.messages._check_value``)."""
    if tp is str:
        out: dict[str, Any] = {"type": "string", "maxLength": meta.get("max_len", 128)}
        if not meta.get("empty", True):
            out["minLength"] = 1
        if meta.get("pattern") is not None:
            out["pattern"] = f"^(?:{meta['pattern'].pattern})?$"
        return out
    if tp is float:
        out = {"type": "number"}
        if "min" in meta:
            out["minimum"] = meta["min"]
        return out
    if tp is int:
        return {"type": "integer", "minimum": meta.get("min", 0),
                "maximum": meta.get("max", 2**63 - 1)}
    if tp is bool:
        return {"type": "boolean"}
    if isinstance(tp, type) and issubclass(tp, StrEnum):
        return {"type": "string", "enum": [e.value for e in tp]}
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        if tp.__name__ not in defs:
            defs[tp.__name__] = _object_schema(tp, defs)
        return {"$ref": f"#/$defs/{tp.__name__}"}
    if typing.get_origin(tp) is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            out = {"type": "array", "items": _field_schema(args[0], {}, defs),
                   "maxItems": meta.get("max_len", 1024)}
            if meta.get("min_len"):
                out["minItems"] = meta["min_len"]
            return out
        if len(set(args)) != 1:
            raise TypeError(f"schema: mixed tuple {tp!r} is not supported")
        return {"type": "array", "items": _field_schema(args[0], meta, defs),
                "minItems": len(args), "maxItems": len(args)}
    raise TypeError(f"schema: unsupported field type {tp!r}")


def _object_schema(cls: type, defs: dict[str, Any]) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    fields = dataclasses.fields(cls)
    props = {f.name: _field_schema(hints[f.name], f.metadata, defs) for f in fields}
    return {"type": "object", "description": _doc(cls), "properties": props,
            "required": [f.name for f in fields if not f.metadata.get("since")],
            "additionalProperties": False}


def message_schema(cls: type, *, version: int, kind: str) -> dict[str, Any]:
    """The JSON Schema of protocol message class ``cls`` on the wire: the map holding ``v``
    (``version``), ``kind`` and every field by name, no other (as ``protocol.messages.decode``
    demands)."""
    defs: dict[str, Any] = {}
    body = _object_schema(cls, defs)
    props = {"v": {"const": version, "description": "protocol version"},
             "kind": {"const": kind, "description": "message kind"}, **body["properties"]}
    out: dict[str, Any] = {
        "$schema": DRAFT, "title": f"protocol.{kind}", "description": body["description"],
        "type": "object", "properties": props, "required": ["v", "kind", *body["required"]],
        "additionalProperties": False,
    }
    if defs:
        out["$defs"] = defs
    return out


def _type_schema(tp: Any, defs: dict[str, Any]) -> dict[str, Any]:
    """The schema of a TypedDict field's type."""
    if tp is Any:
        return {}
    if tp is type(None):
        return {"type": "null"}
    if tp is str:
        return {"type": "string"}
    if tp is bool:
        return {"type": "boolean"}
    if tp is int:
        return {"type": "integer"}
    if tp is float:
        return {"type": "number"}
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin is typing.Literal:
        return {"enum": list(args)}
    if origin in (typing.Union, types.UnionType):
        subs = [_type_schema(a, defs) for a in args]
        simple = [s["type"] for s in subs if list(s) == ["type"]]
        if len(simple) == len(subs):
            return {"type": simple}
        return {"anyOf": subs}
    if origin is list:
        return {"type": "array", "items": _type_schema(args[0], defs) if args else {}}
    if origin is dict:
        return {"type": "object", "additionalProperties": _type_schema(args[1], defs)}
    if isinstance(tp, type) and typing.is_typeddict(tp):
        if tp.__name__ not in defs:
            defs[tp.__name__] = {}  # placeholder: recursive records
            defs[tp.__name__] = _typed_dict_body(tp, defs)
        return {"$ref": f"#/$defs/{tp.__name__}"}
    raise TypeError(f"schema: unsupported record type {tp!r}")


def _typed_dict_body(td: type, defs: dict[str, Any]) -> dict[str, Any]:
    # NotRequired is read from the hints: Python 3.11 misses it in ``__required_keys__`` when
    # the annotations are postponed (``from __future__ import annotations``)
    hints = typing.get_type_hints(td, include_extras=True)
    props: dict[str, Any] = {}
    required: list[str] = []
    for k, t in hints.items():
        origin = typing.get_origin(t)
        if origin in (typing.NotRequired, typing.Required):
            if origin is typing.Required:
                required.append(k)
            t = typing.get_args(t)[0]
        elif td.__total__:
            required.append(k)
        props[k] = _type_schema(t, defs)
    out: dict[str, Any] = {"type": "object", "description": _doc(td), "properties": props}
    if required:
        out["required"] = required
    return out


def typed_dict_schema(td: type, *, title: str) -> dict[str, Any]:
    """The JSON Schema of a record described by the TypedDict ``td``: its fields typed, the
    required ones required, other fields allowed (a record may gain fields)."""
    defs: dict[str, Any] = {}
    body = _typed_dict_body(td, defs)
    out = {"$schema": DRAFT, "title": title, **body}
    if defs:
        out["$defs"] = defs
    return out


def dump(schema: Mapping[str, Any]) -> str:
    """A schema file's text (indented, keys in their order, newline at the end)."""
    return json.dumps(schema, indent=2, ensure_ascii=False) + "\n"


def message_schemas() -> dict[str, dict[str, Any]]:
    """Every protocol message's schema by kind (what ``protocol/schemas/`` holds)."""
    from protocol.messages import KINDS, PROTOCOL_VERSION

    return {kind: message_schema(cls, version=PROTOCOL_VERSION, kind=kind)
            for kind, cls in KINDS.items()}


def main(argv: list[str] | None = None) -> int:
    """``python -m protocol.schema``: rewrite ``protocol/schemas/*.json``."""
    SCHEMA_DIR.mkdir(exist_ok=True)
    for kind, schema in message_schemas().items():
        message_schema_file(kind).write_text(dump(schema))
        print(message_schema_file(kind))
    return 0


if __name__ == "__main__":
    sys.exit(main())


__all__ = ["DRAFT", "SCHEMA_DIR", "SchemaError", "dump", "errors", "load", "message_schema",
           "message_schema_file", "message_schemas", "typed_dict_schema", "validate"]
