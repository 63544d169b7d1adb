"""Plain data of mission records: conversion from Python objects, msgpack bytes, comparison.

Everything in a mission log is plain data: msgpack maps of str/int/float/bool/list/bytes.
:func:`plain` turns the mission's objects (dataclasses, numpy arrays, enums) into it,
:func:`pack` / :func:`unpack` to and from msgpack bytes, and :func:`compare_records` lists the
differences between two records (resume and replay check their steps with it).
"""

from __future__ import annotations

import dataclasses
import enum
import json
import os
from typing import Any

import msgpack
import numpy as np


def plain(obj: Any) -> Any:
    """Convert ``obj`` to msgpack-ready plain data.

    Dataclasses become maps of their fields, numpy arrays nested lists, numpy scalars Python
    numbers, tuples/sets lists, enums their value, paths strings; map keys become strings.
    ``bytes`` stay bytes (msgpack bin).  Objects with a ``to_dict()`` method are converted with it.
    Anything else raises ``TypeError`` naming its type.
    """
    if obj is None or isinstance(obj, bool | int | float | str | bytes):
        return obj
    if isinstance(obj, enum.Enum):
        return plain(obj.value)
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple | set | frozenset):
        return [plain(v) for v in obj]
    if isinstance(obj, bytearray | memoryview):
        return bytes(obj)
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    to_dict = getattr(obj, "to_dict", None)
    if callable(to_dict):
        return plain(to_dict())
    raise TypeError(f"plain: cannot log a {type(obj).__name__} as plain data")


def pack(obj: Any) -> bytes:
    """msgpack bytes of ``plain(obj)`` (floats as float64, so numbers round-trip exactly)."""
    return msgpack.packb(plain(obj), use_bin_type=True)


def pack_plain(plain_obj: Any) -> bytes:
    """msgpack bytes of data that is already plain (skips the :func:`plain` walk)."""
    return msgpack.packb(plain_obj, use_bin_type=True)


def unpack(data: bytes) -> Any:
    """Inverse of :func:`pack` (maps with str keys, lists, numbers, bytes)."""
    return msgpack.unpackb(data, raw=False, strict_map_key=False)


def decode(encoding: str, data: bytes) -> Any:
    """A record's plain data from its MCAP message bytes: ``msgpack`` (a mission log) or
    ``json`` (its copy by ``ii log export``)."""
    if encoding == "json":
        return json.loads(data)
    return unpack(data)


IGNORED_KEYS = frozenset({"timings", "inference_s", "inquiry_s", "time", "wall_s", "elapsed_s",
                          "t_received", "t_read", "move_time", "timestamp", "plan_s",
                          "plan_cpu_s", "step_cpu_s"})
"""Keys that hold wall-clock measurements, ignored when checking that two runs agree."""


def compare_records(a: Any, b: Any, *, ignore: frozenset[str] = IGNORED_KEYS,
                    rtol: float = 0.0, where: str = "", newer_b: bool = False) -> list[str]:
    """Differences between two plain-data records (empty list if equal).

    Floats are compared exactly unless ``rtol`` > 0; NaN equals NaN.  Map keys in ``ignore``
    are skipped.  ``newer_b``: ``b`` was written by a newer version than ``a`` (a replay of an
    older log), so a map key only in ``b`` is a field added since, not a difference.  Each
    difference names its path, e.g. ``chosen.x: 3.1 != 3.2``.
    """
    out: list[str] = []
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b), key=str):
            if k in ignore:
                continue
            p = f"{where}.{k}" if where else str(k)
            if k not in a and newer_b:
                continue
            if k not in a or k not in b:
                out.append(f"{p}: only in {'first' if k in a else 'second'}")
                continue
            out.extend(compare_records(a[k], b[k], ignore=ignore, rtol=rtol, where=p,
                                       newer_b=newer_b))
        return out
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        if len(a) != len(b):
            return [f"{where}: length {len(a)} != {len(b)}"]
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            out.extend(compare_records(x, y, ignore=ignore, rtol=rtol, where=f"{where}[{i}]",
                                       newer_b=newer_b))
            if len(out) > 20:
                break
        return out
    if isinstance(a, float | int) and isinstance(b, float | int) and not (
        isinstance(a, bool) or isinstance(b, bool)
    ):
        fa, fb = float(a), float(b)
        if fa == fb or (fa != fa and fb != fb):
            return []
        if rtol > 0 and abs(fa - fb) <= rtol * max(abs(fa), abs(fb)):
            return []
        return [f"{where}: {a!r} != {b!r}"]
    if a != b:
        return [f"{where}: {_short(a)} != {_short(b)}"]
    return []


def _short(v: Any) -> str:
    s = repr(v)
    return s if len(s) <= 60 else s[:57] + "..."
