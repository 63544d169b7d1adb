"""Reading mission logs back: tolerant of a cut-short file, and of records in old spellings.

:func:`scan` reads every complete record of an MCAP file in order and stops quietly at the first
incomplete one (a file whose writer was killed); :func:`load_mission` turns the records into a
:class:`MissionLog` of plain data.  Every mission record read goes through
:func:`upgrade_record`, the one place that knows the old spellings (:mod:`ground.records`): a
step's ``models`` spelled ``log_z`` / ``log_z_err`` (logs written before issue 11) come back as
``log_evidence`` / ``log_evidence_err``, and a scene whose shape is named ``model`` comes back
with ``shape``.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import McapError
from mcap.records import (
    Attachment,
    Channel,
    DataEnd,
    Footer,
    Header,
    Message,
    Metadata,
    Schema,
)
from mcap.stream_reader import StreamReader

from ground.logs.codec import decode
from ground.records import (
    MISSION_TOPICS,
    OLD_EVIDENCE_KEYS,
    OLD_SCENE_KEYS,
    PROTOCOL_PREFIX,
    TOPIC_CONFIG,
    TOPIC_READING,
    TOPIC_RESULT,
    TOPIC_STEP,
    EventRecord,
    MissionConfigRecord,
    ReadingRecord,
    ResultRecord,
    SceneRecord,
    StepRecord,
    reading_point,
)

MCAP_MAGIC = b"\x89MCAP0\r\n"


# --------------------------------------------------------------------------- old spellings


def _renamed(d: Mapping[str, Any], renames: Mapping[str, str]) -> dict[str, Any]:
    """``d`` with the old keys of ``renames`` under their new names (a current key wins)."""
    out = {k: v for k, v in d.items() if k not in renames}
    for old, new in renames.items():
        if old in d and new not in out:
            out[new] = d[old]
    return out


def upgrade_step(step: Any) -> Any:
    """A step record in the current spelling: each ``models`` entry's ``log_z`` /
    ``log_z_err`` become ``log_evidence`` / ``log_evidence_err`` (nats).  Returns ``step``
    itself when nothing is to change."""
    if not isinstance(step, dict):
        return step
    models = step.get("models")
    if not isinstance(models, dict) or not any(
            isinstance(m, dict) and not OLD_EVIDENCE_KEYS.keys().isdisjoint(m)
            for m in models.values()):
        return step
    new = {k: _renamed(m, OLD_EVIDENCE_KEYS) if isinstance(m, dict) else m
           for k, m in models.items()}
    return {**step, "models": new}


def upgrade_scene(scene: Any) -> Any:
    """A scene record in the current spelling (its shape's name under ``shape``, not
    ``model``); None and scenes already current are returned as they are."""
    if not isinstance(scene, dict) or OLD_SCENE_KEYS.keys().isdisjoint(scene):
        return scene
    return _renamed(scene, OLD_SCENE_KEYS)


def upgrade_config(config: Any) -> Any:
    """A mission configuration record in the current spelling (its ``scene``'s)."""
    if not isinstance(config, dict) or not isinstance(config.get("scene"), dict):
        return config
    scene = upgrade_scene(config["scene"])
    return config if scene is config["scene"] else {**config, "scene": scene}


def upgrade_record(topic: str, record: Any) -> Any:
    """A mission record of ``topic`` (``/mission/...``) in the current spelling of
    :mod:`ground.records`; the writer passes what it writes through here too, so a log holds
    one spelling.  Records already current are returned unchanged (the same object)."""
    if topic == TOPIC_STEP:
        return upgrade_step(record)
    if not isinstance(record, dict):
        return record
    if topic == TOPIC_CONFIG:
        new = {k: v for k, v in (("scene", upgrade_scene(record.get("scene"))),
                                 ("config", upgrade_config(record.get("config"))))
               if k in record and v is not record[k]}
        return {**record, **new} if new else record
    if topic == TOPIC_RESULT:
        cfg = upgrade_config(record.get("config"))
        return record if cfg is record.get("config") else {**record, "config": cfg}
    return record


# --------------------------------------------------------------------------- records


@dataclass(frozen=True)
class RecordScan:
    """What :func:`scan` found: records in file order and how the reading ended."""

    header: Header | None
    schemas: dict[int, Schema]
    channels: dict[int, Channel]
    messages: list[Message]
    metadata: list[Metadata]
    attachments: list[Attachment]
    complete: bool  # the footer was reached
    error: str | None  # why reading stopped early (None if complete)
    bytes_total: int


def scan(path: str | os.PathLike) -> RecordScan:
    """Read every complete record of an MCAP file in order, tolerating a truncated end.

    Chunks are validated with their CRC and are all-or-nothing: a chunk cut by a crash is
    dropped whole, and reading stops there (``error`` says why).  Works on complete files too
    (then ``complete`` is true and records repeated in the summary are not duplicated).
    """
    path = Path(path)
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    messages: list[Message] = []
    metadata: list[Metadata] = []
    attachments: list[Attachment] = []
    header: Header | None = None
    complete = False
    error: str | None = None
    in_summary = False
    with open(path, "rb") as f:
        total = os.fstat(f.fileno()).st_size
        magic = f.read(len(MCAP_MAGIC))
        if magic != MCAP_MAGIC[: len(magic)] or not magic:
            raise ValueError(f"mission log: {path} is not an MCAP file (bad magic {magic[:8]!r})")
        f.seek(0)
        reader = StreamReader(f, validate_crcs=True, record_size_limit=1 << 30)
        try:
            for rec in reader.records:
                if isinstance(rec, Header):
                    header = rec
                elif isinstance(rec, Schema):
                    schemas.setdefault(rec.id, rec)
                elif isinstance(rec, Channel):
                    channels.setdefault(rec.id, rec)
                elif isinstance(rec, Message) and not in_summary:
                    messages.append(rec)
                elif isinstance(rec, Metadata) and not in_summary:
                    metadata.append(rec)
                elif isinstance(rec, Attachment) and not in_summary:
                    attachments.append(rec)
                elif isinstance(rec, DataEnd):
                    in_summary = True
                elif isinstance(rec, Footer):
                    complete = True
        except (McapError, EOFError, ValueError, OSError, RuntimeError) as exc:
            error = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
        except Exception as exc:  # decompression errors of a torn chunk (zstd, lz4)
            error = f"{type(exc).__name__}: {exc}"
    complete = complete and error is None  # footer read, and the closing magic too
    return RecordScan(header, schemas, channels, messages, metadata, attachments,
                      complete, error, total)


# --------------------------------------------------------------------------- the mission


@dataclass
class MissionLog:
    """A mission log read back (complete or truncated).  All records are plain data, in the
    current spelling of :mod:`ground.records`.

    ``readings``: list of :class:`~ground.records.ReadingRecord` in order; ``steps``: list of
    :class:`~ground.records.StepRecord`; ``protocol``: list of maps ``topic``, ``side``,
    ``direction``, ``key``, ``sequence``, ``log_time`` / ``publish_time`` (ns), ``data`` (the
    exact bytes); ``channels``: topic -> (message encoding, schema name, message count).
    """

    path: Path
    complete: bool
    error: str | None
    mission_id: str | None = None
    config: MissionConfigRecord | None = None
    software: dict = field(default_factory=dict)
    started_utc: str | None = None
    scene: SceneRecord | None = None
    context: dict = field(default_factory=dict)
    readings: list[ReadingRecord] = field(default_factory=list)
    steps: list[StepRecord] = field(default_factory=list)
    result: ResultRecord | None = None
    events: list[EventRecord] = field(default_factory=list)
    protocol: list[dict] = field(default_factory=list)
    channels: dict[str, tuple[str, str, int]] = field(default_factory=dict)
    n_messages: int = 0
    bytes_total: int = 0

    @property
    def seed(self) -> Any:
        """The mission seed from the logged config (None if absent)."""
        return None if self.config is None else self.config.get("seed")

    def points(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Readings as arrays ``x``, ``y`` (cm, the point the reading was taken at) and value."""
        xs, ys, vs = [], [], []
        for r in self.readings:
            x, y = reading_point(r)
            xs.append(x)
            ys.append(y)
            vs.append(float(r["value"]))
        return np.array(xs, float), np.array(ys, float), np.array(vs, float)


def load_mission(path: str | os.PathLike) -> MissionLog:
    """Read a mission log, complete or cut short by a crash; see :class:`MissionLog`.

    Raises ``ValueError`` if the file is not an MCAP file or a mission message does not decode.
    """
    path = Path(path)
    s = scan(path)
    log = MissionLog(path=path, complete=s.complete, error=s.error, bytes_total=s.bytes_total)
    counts: dict[int, int] = {}
    for m in s.messages:
        counts[m.channel_id] = counts.get(m.channel_id, 0) + 1
        ch = s.channels.get(m.channel_id)
        if ch is None:
            raise ValueError(f"mission log: message on unknown channel {m.channel_id}")
        topic = ch.topic
        if topic in MISSION_TOPICS:
            try:
                obj = decode(ch.message_encoding, m.data)
            except Exception as exc:
                raise ValueError(f"mission log: {topic} message {m.sequence} does not decode "
                                 f"({exc})") from None
            obj = upgrade_record(topic, obj)
            if topic == TOPIC_CONFIG:
                log.mission_id = obj.get("mission_id")
                log.config = obj.get("config")
                log.software = obj.get("software", {})
                log.started_utc = obj.get("started_utc")
                log.scene = obj.get("scene")
                log.context = obj.get("context") or {}
            elif topic == TOPIC_STEP:
                log.steps.append(obj)
            elif topic == TOPIC_READING:
                log.readings.append(obj)
            elif topic == TOPIC_RESULT:
                log.result = obj
            else:
                log.events.append(obj)
        elif topic.startswith(PROTOCOL_PREFIX + "/"):
            log.protocol.append({
                "topic": topic,
                "side": ch.metadata.get("side"),
                "direction": ch.metadata.get("direction"),
                "key": ch.metadata.get("key"),
                "sequence": m.sequence,
                "log_time": m.log_time,
                "publish_time": m.publish_time,
                "data": m.data,
            })
    for cid, ch in s.channels.items():
        schema = s.schemas.get(ch.schema_id)
        log.channels[ch.topic] = (ch.message_encoding, schema.name if schema else "",
                                  counts.get(cid, 0))
    log.n_messages = len(s.messages)
    return log


def read_readings(path: str | os.PathLike) -> list[ReadingRecord]:
    """The readings of a mission log (complete or truncated), in order, as plain maps."""
    return load_mission(path).readings


def iter_topic(path: str | os.PathLike, topic: str) -> Iterator[tuple[Message, Any]]:
    """(MCAP message, decoded plain data) of every message on ``topic`` (msgpack, or JSON in
    a copy by ``ii log export``; tolerant; mission records in the current spelling)."""
    s = scan(path)
    encoding = {cid: ch.message_encoding for cid, ch in s.channels.items() if ch.topic == topic}
    for m in s.messages:
        if m.channel_id in encoding:
            yield m, upgrade_record(topic, decode(encoding[m.channel_id], m.data))
