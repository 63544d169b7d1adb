"""A JSON copy of a mission (or edge protocol) log, for tools that cannot read msgpack.

A mission log's ``/mission/*`` and ``/protocol/*`` channels are msgpack, for which MCAP
registers no schema encoding, so ``mcap cat --json``, Foxglove's raw message panel and
``@mcap/core`` readers cannot decode them.  :func:`export_json` writes a copy of the log whose
every msgpack channel is a ``json`` channel carrying its JSON Schema (encoding ``jsonschema``):
the shipped schemas of :mod:`ground.logs.schemas` for ``/mission/*`` (records upgraded to the
current spelling first, as :mod:`ground.logs.reader` reads them), and, for ``/protocol/*``,
one schema accepting any protocol message (each message is checked against its own kind's file
in ``protocol/schemas/``).  Every other channel (the Foxglove protobuf and ``/plot/*`` JSON
channels), the metadata and the attachments are copied as they are; times and sequence
numbers are kept.  The source log is never changed, and its msgpack bytes stay the record.

A msgpack message that is not JSON of its schema (not msgpack, holding bytes or a NaN, or
failing the schema: a malformed command an edge logged, say) is not dropped: it goes to
``/export/unconverted`` (:class:`ground.records.UnconvertedRecord`) with the reason and its
bytes in base64.
"""

from __future__ import annotations

import base64
import dataclasses
import json
import os
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

from mcap.records import Channel, Message, Schema
from mcap.writer import CompressionType, Writer

from ground import records as R
from ground.logs.codec import unpack
from ground.logs.reader import RecordScan, scan, upgrade_record
from ground.logs.recover import copy_records, fsync_dir
from ground.logs.schemas import schema, schema_bytes
from protocol.messages import KINDS
from protocol.schema import DRAFT, SchemaError, dump, load, message_schema_file, validate

SCHEMA_ENCODING = "jsonschema"
"""MCAP schema encoding of the exported channels' schemas."""

MISSION_SCHEMAS: dict[str, str] = {
    R.TOPIC_CONFIG: "mission.config", R.TOPIC_STEP: "mission.step",
    R.TOPIC_READING: "mission.reading", R.TOPIC_RESULT: "mission.result",
    R.TOPIC_EVENT: "mission.event",
}
"""Mission record topic -> its schema in ``ground/schemas``."""

PROTOCOL_SCHEMA_NAME = "intelligent_instrument.protocol.Message"
"""Schema name of every exported ``/protocol/*`` channel (any protocol message)."""


@cache
def protocol_channel_schema() -> bytes:
    """One JSON Schema accepting any protocol message: ``anyOf`` the shipped schema of each
    kind (``protocol/schemas/<kind>.json``), their ``$defs`` shared."""
    defs: dict[str, Any] = {}
    branches = []
    for kind in sorted(KINDS):
        s = load(message_schema_file(kind))
        for name, d in s.get("$defs", {}).items():
            if defs.setdefault(name, d) != d:
                raise ValueError(f"protocol schemas: two different $defs named {name!r}")
        defs[f"protocol.{kind}"] = {k: v for k, v in s.items() if k not in ("$defs", "$schema")}
        branches.append({"$ref": f"#/$defs/protocol.{kind}"})
    return dump({"$schema": DRAFT, "title": "protocol message (any kind)",
                 "description": "A message of the instrument protocol; `kind` says which.",
                 "anyOf": branches, "$defs": defs}).encode()


@cache
def _kind_schema(kind: str) -> dict[str, Any]:
    return load(message_schema_file(kind))


def _record_name(topic: str) -> str:
    return f"intelligent_instrument.{topic.strip('/').replace('/', '.')}"


def _target_schema(topic: str) -> tuple[str, bytes] | None:
    """(schema name, JSON Schema bytes) a msgpack channel ``topic`` is exported with; None for
    a topic without a shipped schema (exported with the empty schema: any JSON)."""
    if topic in MISSION_SCHEMAS:
        return _record_name(topic), schema_bytes(MISSION_SCHEMAS[topic])
    if topic.startswith(R.PROTOCOL_PREFIX + "/"):
        return PROTOCOL_SCHEMA_NAME, protocol_channel_schema()
    return None


def _to_json(topic: str, data: bytes) -> bytes:
    """The JSON bytes of msgpack message ``data`` on ``topic``, checked against its schema;
    ValueError saying why it cannot be."""
    try:
        value = unpack(data)
    except Exception as exc:  # msgpack's ExtraData, FormatError, StackError, ...
        raise ValueError(f"not msgpack ({type(exc).__name__}: {exc})") from None
    if topic in MISSION_SCHEMAS:
        value = upgrade_record(topic, value)
        target = schema(MISSION_SCHEMAS[topic])
    elif topic.startswith(R.PROTOCOL_PREFIX + "/"):
        kind = value.get("kind") if isinstance(value, dict) else None
        if kind not in KINDS:
            raise ValueError(f"not a protocol message (kind {kind!r})")
        target = _kind_schema(kind)
    else:
        target = {}
    try:
        text = json.dumps(value, allow_nan=False, separators=(",", ":"), ensure_ascii=False)
    except (TypeError, ValueError) as exc:  # bytes, NaN
        raise ValueError(f"not JSON: {exc}") from None
    try:
        validate(value, target)
    except SchemaError as exc:
        raise ValueError(f"fails its schema: {exc}") from None
    return text.encode()


@dataclass(frozen=True)
class ExportReport:
    """Outcome of :func:`export_json`: the files, the source's state, what was converted."""

    source: Path
    target: Path
    source_complete: bool
    messages: int
    converted: dict[str, int]  # msgpack topic -> messages written as JSON
    unconverted: int  # messages written to /export/unconverted instead

    def describe(self) -> str:
        """One line for a person."""
        state = "complete" if self.source_complete else "truncated (its complete records)"
        return (f"{self.source} ({state}): wrote {self.target} with {self.messages} messages; "
                f"{sum(self.converted.values())} msgpack messages on {len(self.converted)} "
                f"channels as JSON with their JSON Schemas, {self.unconverted} unconverted "
                f"(on {R.TOPIC_UNCONVERTED})")


def _convert(s: RecordScan) -> tuple[RecordScan, dict[str, int], int]:
    """``s`` with its msgpack channels as JSON (see the module docstring)."""
    schemas = dict(s.schemas)
    channels = dict(s.channels)
    next_schema = max(schemas, default=0) + 1
    by_name: dict[tuple[str, bytes], int] = {}

    def schema_id(name: str, data: bytes) -> int:
        nonlocal next_schema
        if (name, data) not in by_name:
            schemas[next_schema] = Schema(id=next_schema, name=name, encoding=SCHEMA_ENCODING,
                                          data=data)
            by_name[(name, data)] = next_schema
            next_schema += 1
        return by_name[(name, data)]

    msgpack_cids = {cid for cid, ch in s.channels.items()
                    if ch.message_encoding == R.MESSAGE_ENCODING}
    for cid in sorted(msgpack_cids):
        ch = s.channels[cid]
        target = _target_schema(ch.topic)
        sid = 0 if target is None else schema_id(*target)
        channels[cid] = Channel(id=cid, topic=ch.topic, message_encoding=R.EXPORT_ENCODING,
                                schema_id=sid, metadata=dict(ch.metadata))
    unconverted_cid = max(channels, default=0) + 1
    converted: dict[str, int] = {}
    messages: list[Message] = []
    n_bad = 0
    for m in s.messages:
        if m.channel_id not in msgpack_cids:
            messages.append(m)
            continue
        topic = s.channels[m.channel_id].topic
        try:
            data = _to_json(topic, m.data)
        except ValueError as exc:
            record: R.UnconvertedRecord = {
                "topic": topic, "error": str(exc)[:2000],
                "data_base64": base64.b64encode(m.data).decode("ascii")}
            messages.append(Message(channel_id=unconverted_cid, sequence=m.sequence,
                                    log_time=m.log_time, publish_time=m.publish_time,
                                    data=json.dumps(record).encode()))
            n_bad += 1
            continue
        messages.append(Message(channel_id=m.channel_id, sequence=m.sequence,
                                log_time=m.log_time, publish_time=m.publish_time, data=data))
        converted[topic] = converted.get(topic, 0) + 1
    if n_bad:
        sid = schema_id(_record_name(R.TOPIC_UNCONVERTED), schema_bytes("export.unconverted"))
        channels[unconverted_cid] = Channel(id=unconverted_cid, topic=R.TOPIC_UNCONVERTED,
                                            message_encoding=R.EXPORT_ENCODING, schema_id=sid,
                                            metadata={})
    for cid in msgpack_cids:  # a channel none of whose messages converted keeps its topic
        converted.setdefault(s.channels[cid].topic, 0)
    return (dataclasses.replace(s, schemas=schemas, channels=channels, messages=messages),
            converted, n_bad)


def export_json(source: str | os.PathLike, target: str | os.PathLike) -> ExportReport:
    """Write the JSON copy of mission log ``source`` (complete or truncated: its complete
    records) to ``target``, a new file (written beside it, fsynced, then renamed).  Raises
    ``ValueError`` if ``source`` is not MCAP, ``FileExistsError`` if ``target`` exists."""
    source, target = Path(source), Path(target)
    if target.exists():
        raise FileExistsError(f"{target} exists; choose another path")
    s = scan(source)
    out, converted, n_bad = _convert(s)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.with_name(target.name + ".export-tmp")
    try:
        with open(tmp, "wb") as f:
            w = Writer(f, compression=CompressionType.ZSTD)
            h = s.header
            w.start(profile=h.profile if h else R.PROFILE, library=h.library if h else R.LIBRARY)
            copy_records(out, w)
            w.finish()
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, target)
    finally:
        tmp.unlink(missing_ok=True)
    fsync_dir(target)
    return ExportReport(source=source, target=target, source_complete=s.complete,
                        messages=len(out.messages), converted=converted, unconverted=n_bad)


__all__ = ["MISSION_SCHEMAS", "PROTOCOL_SCHEMA_NAME", "SCHEMA_ENCODING", "ExportReport",
           "export_json", "protocol_channel_schema"]
