"""MCAP mission logs: a crash-safe writer (a mission observer), a tolerant reader, and recovery.

A mission log is one MCAP file.  It holds, on ``msgpack`` channels (schemaless: the MCAP registry's
``msgpack`` message encoding with schema id 0):

* ``/mission/config`` -- once at the start: mission id, configuration (with the seed), software
  versions, start time (UTC);
* ``/mission/step`` -- the ground's reasoning at every step (plain data of
``ground.mission.loop.Step``:
  posterior mean/sd per parameter, log evidence per model, the K posterior hypotheses, the
  candidate points with their entropy, the chosen point, the stopping decision, timings);
* ``/mission/reading`` -- every reading the ground accepted (``n`` = 1, 2, ... plus the
  measurement's fields: value, requested and reached point in cm, extras);
* ``/mission/result`` -- once at the end;
* ``/mission/event`` -- notes such as "resumed from a log";
* ``/protocol/<side>/<direction>/<key>`` -- every protocol message a side sent or received, byte
  for byte (the protocol's own msgpack bytes), MCAP ``sequence`` = the message's ``seq`` (mod 2**32)
  and ``publish_time`` = the sender's ``time`` stamp.

Next to them, display channels with foxglove-sdk's own protobuf schemas (see ``ground/display.py``)
so a person can open the file in Foxglove.  Every MCAP message has ``log_time`` = wall clock when
written (ns since the Unix epoch); the config is also stored as an MCAP metadata record
``mission``.

Writing: the ``mcap`` package's :class:`mcap.writer.Writer` (zstd chunks) on a plain file.  We
chose it over foxglove-sdk's MCAP writer because it lets us (1) put arbitrary raw msgpack channels
next to the foxglove channels with exact control of log/publish times and sequence numbers, and
(2) close the open chunk and ``fsync`` whenever we want: after the config, after every step and
after every reading (``Writer.flush()`` ends the chunk; ``os.fsync`` makes it durable).  A process
killed with SIGKILL therefore leaves a file whose every complete chunk -- every reading up to the
kill -- can be read back by :func:`load_mission`, which reads records in order and stops quietly
at the first incomplete one.  :func:`recover` rewrites such a file into a complete MCAP (data end,
summary with schemas, channels, statistics, chunk/metadata indexes, footer).  The ground's resume
uses the same reading code (:meth:`MissionLogWriter.resume`).

Everything here is plain data in, plain data out: msgpack maps of str/int/float/bool/list/bytes.
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import enum
import importlib.metadata
import os
import platform
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import msgpack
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
from mcap.writer import CompressionType, Writer

from ground.views import display as _display
from ground.views.display import DisplayMessage

MCAP_MAGIC = b"\x89MCAP0\r\n"
MSGPACK = "msgpack"
"""MCAP message encoding of the raw channels (registered in the MCAP format registry)."""

TOPIC_CONFIG = "/mission/config"
TOPIC_STEP = "/mission/step"
TOPIC_READING = "/mission/reading"
TOPIC_RESULT = "/mission/result"
TOPIC_EVENT = "/mission/event"
PROTOCOL_PREFIX = "/protocol"
MISSION_TOPICS = (TOPIC_CONFIG, TOPIC_STEP, TOPIC_READING, TOPIC_RESULT, TOPIC_EVENT)

PROFILE = ""
"""MCAP header profile (none of the registered profiles applies)."""
LIBRARY = "intelligent-instrument missionlog"

SIDES = ("ground", "edge")
DIRECTIONS = ("sent", "received")


# --------------------------------------------------------------------------- plain data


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


def _packb(plain_obj: Any) -> bytes:
    """msgpack bytes of data that is already plain (skips the :func:`plain` walk)."""
    return msgpack.packb(plain_obj, use_bin_type=True)


def unpack(data: bytes) -> Any:
    """Inverse of :func:`pack` (maps with str keys, lists, numbers, bytes)."""
    return msgpack.unpackb(data, raw=False, strict_map_key=False)


def software_versions() -> dict[str, str]:
    """Versions of this package and of the libraries that shape a mission's results."""
    out: dict[str, str] = {"python": platform.python_version()}
    for dist in ("intelligent-instrument", "numpy", "scipy", "msgpack", "mcap", "foxglove-sdk",
                 "eclipse-zenoh"):
        try:
            out[dist] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            pass
    commit = _git_commit()
    if commit:
        out["git_commit"] = commit
    return out


def _git_commit() -> str | None:
    """HEAD commit of the source tree this package runs from, or None (read-only git call)."""
    src = Path(__file__).resolve().parents[2]
    if not (src / ".git").exists():
        return None
    try:
        out = subprocess.run(
            ["git", "-C", str(src), "rev-parse", "HEAD"],
            capture_output=True, text=True, timeout=5, check=False,
        )
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() or None if out.returncode == 0 else None


def new_mission_id() -> str:
    """A fresh mission id (12 hex digits; matches the protocol's id pattern)."""
    return uuid.uuid4().hex[:12]


def default_log_path(mission_id: str, directory: str | os.PathLike = "missions",
                     when: _dt.datetime | None = None) -> Path:
    """``missions/<UTC time>_<mission id>.mcap``, e.g. ``missions/20250101T120000Z_ab12.mcap``."""
    when = when or _dt.datetime.now(_dt.UTC)
    stamp = when.astimezone(_dt.UTC).strftime("%Y%m%dT%H%M%SZ")
    return Path(directory) / f"{stamp}_{mission_id}.mcap"


def _fsync_dir(path: Path) -> None:
    """fsync the directory holding ``path`` so the file's directory entry is durable."""
    try:
        fd = os.open(path.parent or Path("."), os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _protocol_stamp(payload: bytes) -> tuple[int | None, float | None]:
    """Best-effort ``seq`` and ``time`` of a protocol payload (None where unreadable)."""
    try:
        wire = msgpack.unpackb(payload, raw=False)
    except Exception:
        return None, None
    if not isinstance(wire, dict):
        return None, None
    seq = wire.get("seq")
    t = wire.get("time")
    seq = seq if isinstance(seq, int) and not isinstance(seq, bool) and seq >= 0 else None
    t = float(t) if isinstance(t, int | float) and not isinstance(t, bool) else None
    if t is not None and not (0.0 <= t < 1e11):
        t = None
    return seq, t


def protocol_topic(side: str, direction: str, key: str) -> str:
    """Topic of the raw protocol channel for messages ``side`` ``direction`` on Zenoh ``key``."""
    if side not in SIDES:
        raise ValueError(f"protocol log: side must be one of {SIDES}, got {side!r}")
    if direction not in DIRECTIONS:
        raise ValueError(f"protocol log: direction must be one of {DIRECTIONS}, got {direction!r}")
    if not key or not isinstance(key, str):
        raise ValueError(f"protocol log: key must be a non-empty string, got {key!r}")
    return f"{PROTOCOL_PREFIX}/{side}/{direction}/{key.strip('/')}"


# --------------------------------------------------------------------------- writer


class MissionLogWriter:
    """Writes a mission log as the mission runs; also a mission observer.

    ``path``: the MCAP file to create (parent directories are made; an existing file is an error
    unless ``overwrite``).  ``display``: also write the Foxglove display channels.
    ``fsync``: fsync after the config, every step and every reading (turn off only in tests that
    measure something else).  ``scene``: plain description of the simulated scene (the true
    shape, ``sim.scene.Scene.describe()``), logged with the config and drawn in the display;
    None for a real arm.  ``context``: other plain data worth keeping (source kind, sensor
    seed, host names).  ``close_on_finish``: :meth:`on_finish` closes the file (set False when
    the runtime still sends messages after the mission, e.g. MissionStop, and calls
    :meth:`close` itself).  ``sinks``: callables receiving every :class:`DisplayMessage`
    (the live Foxglove server uses this) with its log time in ns.

    Observer methods: :meth:`on_start`, :meth:`on_step`, :meth:`on_reading`, :meth:`on_finish`.
    Runtime hooks: :meth:`log_protocol` (raw protocol bytes), :meth:`log_event`.
    Thread-safe (one lock around the MCAP writer).
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        overwrite: bool = False,
        display: bool = True,
        fsync: bool = True,
        sinks: Iterable[Callable[[DisplayMessage, int], None]] = (),
        scene: dict[str, Any] | None = None,
        context: dict[str, Any] | None = None,
        close_on_finish: bool = True,
    ) -> None:
        self.path = Path(path)
        self.close_on_finish = close_on_finish
        self.scene = plain(scene) if scene is not None else None
        self.context = plain(context) if context is not None else {}
        self.extra_sinks: list[Callable[[DisplayMessage, int], None]] = list(sinks)
        self.display = display
        self.fsync = fsync
        self._lock = threading.RLock()
        self._closed = False
        self._seq: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._schemas: dict[tuple[str, str, bytes], int] = {}
        self._config: dict[str, Any] | None = None
        self.mission_id: str | None = None
        self.n_readings = 0
        self.n_steps = 0
        self._display_state: Any = None
        # resume bookkeeping: readings/steps already in the file (not re-written)
        self._resumed_readings: list[dict] = []
        self._resumed_steps: list[dict] = []
        self.resume_mismatches: list[str] = []
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._file: IO[bytes] = open(self.path, "wb" if overwrite else "xb")  # noqa: SIM115
        except FileExistsError:
            raise FileExistsError(
                f"mission log: {self.path} exists; choose another --log path "
                f"(or recover/resume it)"
            ) from None
        self._writer = Writer(self._file, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library=LIBRARY)
        self.sync()
        _fsync_dir(self.path)

    # ------------------------------------------------------------------ low level

    def _channel_id(self, topic: str, message_encoding: str, schema: tuple[str, str, bytes] | None,
                    metadata: dict[str, str] | None = None) -> int:
        cid = self._channels.get(topic)
        if cid is not None:
            return cid
        schema_id = 0
        if schema is not None:
            schema_id = self._schemas.get(schema, 0)
            if not schema_id:
                name, encoding, data = schema
                schema_id = self._writer.register_schema(name=name, encoding=encoding, data=data)
                self._schemas[schema] = schema_id
        cid = self._writer.register_channel(
            topic=topic, message_encoding=message_encoding, schema_id=schema_id,
            metadata=metadata or {},
        )
        self._channels[topic] = cid
        return cid

    def write_raw(
        self,
        topic: str,
        data: bytes,
        *,
        message_encoding: str = MSGPACK,
        schema: tuple[str, str, bytes] | None = None,
        metadata: dict[str, str] | None = None,
        log_time_ns: int | None = None,
        publish_time_ns: int | None = None,
        sequence: int | None = None,
    ) -> None:
        """Write one message of ``data`` bytes on ``topic`` (channel created on first use).

        Times are ns since the Unix epoch (``log_time_ns`` defaults to now, ``publish_time_ns``
        to the log time); ``sequence`` defaults to a per-topic counter 1, 2, ... and is reduced
        mod 2**32 (MCAP's field width).  Not synced: see :meth:`sync`.
        """
        with self._lock:
            if self._closed:
                raise ValueError(f"mission log: {self.path} is closed")
            cid = self._channel_id(topic, message_encoding, schema, metadata)
            now = time.time_ns() if log_time_ns is None else int(log_time_ns)
            count = self._seq.get(topic, 0) + 1
            self._seq[topic] = count
            seq = count if sequence is None else int(sequence)
            self._writer.add_message(
                channel_id=cid,
                log_time=now,
                publish_time=now if publish_time_ns is None else int(publish_time_ns),
                data=bytes(data),
                sequence=seq % 2**32,
            )

    def write(self, topic: str, obj: Any, **kw: Any) -> None:
        """Write ``plain(obj)`` as msgpack on ``topic`` (see :meth:`write_raw` for ``kw``)."""
        self.write_raw(topic, pack(obj), **kw)

    def sync(self) -> None:
        """End the open chunk, flush it to the file and fsync (if ``fsync``)."""
        with self._lock:
            if self._closed:
                return
            self._writer.flush()
            if self.fsync:
                os.fsync(self._file.fileno())

    def _write_display(self, messages: Iterable[DisplayMessage], log_time_ns: int) -> None:
        for m in messages:
            if self.display:
                schema = None
                if m.schema_name:
                    schema = (m.schema_name, m.schema_encoding, m.schema_data)
                self.write_raw(m.topic, m.data, message_encoding=m.message_encoding,
                               schema=schema, log_time_ns=log_time_ns)
            for sink in self.extra_sinks:
                sink(m, log_time_ns)

    # ------------------------------------------------------------------ runtime hooks

    def log_protocol(
        self,
        side: str,
        direction: str,
        key: str,
        payload: bytes,
        *,
        log_time_ns: int | None = None,
        sync: bool = False,
    ) -> None:
        """Log one protocol message byte for byte.

        ``side``: "ground" or "edge" (who sent or received it); ``direction``: "sent" or
        "received"; ``key``: the Zenoh key expression it travelled on; ``payload``: the exact
        bytes (malformed payloads too).  The MCAP sequence is the message's ``seq`` and the
        publish time its ``time`` stamp when they can be read, else a counter and the log time.
        """
        payload = bytes(payload)
        seq, t = _protocol_stamp(payload)
        topic = protocol_topic(side, direction, key)
        self.write_raw(
            topic, payload,
            metadata={"side": side, "direction": direction, "key": key},
            log_time_ns=log_time_ns,
            publish_time_ns=None if t is None else int(round(t * 1e9)),
            sequence=seq,
        )
        if sync:
            self.sync()

    def log_event(self, kind: str, **data: Any) -> None:
        """Log a free-form event (``kind`` plus plain data) and sync."""
        self.write(TOPIC_EVENT, {"kind": kind, "time": time.time(), **data})
        self.sync()

    # ------------------------------------------------------------------ observer

    def on_start(self, config: Any) -> None:
        """Log the mission configuration (with its seed), software versions and start time."""
        cfg = plain(config)
        if not isinstance(cfg, dict):
            raise ValueError(f"mission log: config must be a map, got {type(cfg).__name__}")
        with self._lock:
            if self._config is not None:
                # a resumed mission starts again: note it, keep the original config
                self.log_event("restart", config=cfg, same_config=(cfg == self._config))
                if cfg != self._config:
                    self.resume_mismatches.append("config differs from the logged config")
                return
            self._config = cfg
            self.mission_id = str(cfg.get("mission_id") or self.mission_id or new_mission_id())
            record = {
                "mission_id": self.mission_id,
                "config": cfg,
                "software": software_versions(),
                "started_utc": _dt.datetime.now(_dt.UTC).isoformat(),
                "argv": list(sys.argv),
                "scene": self.scene,
                "context": self.context,
            }
            self.write(TOPIC_CONFIG, record)
            self._writer.add_metadata(
                "mission",
                {
                    "mission_id": self.mission_id,
                    "seed": str(cfg.get("seed", "")),
                    "model": str(cfg.get("model", cfg.get("models", ""))),
                    "software_version": record["software"].get("intelligent-instrument", ""),
                    "started_utc": record["started_utc"],
                },
            )
            if self.display or self.extra_sinks:
                now = time.time_ns()
                self._display_state = _display.DisplayState.from_config(cfg, self.scene)
                self._write_display(self._display_state.on_start(now), now)
            self.sync()

    def on_step(self, step: Any) -> None:
        """Log one step of the ground's reasoning (and its display) and sync."""
        rec = plain(step)
        with self._lock:
            idx = self.n_steps
            self.n_steps += 1
            if idx < len(self._resumed_steps):
                self._check_resumed(f"step n={idx}", self._resumed_steps[idx], rec)
                return
            now = time.time_ns()
            n = rec.get("n") if isinstance(rec, dict) else None
            self.write_raw(TOPIC_STEP, _packb(rec), log_time_ns=now,
                       sequence=n if isinstance(n, int) else None)
            if self._display_state is not None:
                self._write_display(self._display_state.on_step(rec, now), now)
            self.sync()

    def on_reading(self, n: int, measurement: Any) -> None:
        """Log reading number ``n`` (1-based) and sync: after this returns it survives SIGKILL."""
        fields = plain(measurement)
        if not isinstance(fields, dict):
            fields = {"value": fields}
        rec = {"n": int(n), **{k: v for k, v in fields.items() if k != "n"}}
        with self._lock:
            idx = self.n_readings
            self.n_readings += 1
            if idx < len(self._resumed_readings):
                self._check_resumed(f"reading {idx + 1}", self._resumed_readings[idx], rec)
                return
            now = time.time_ns()
            self.write_raw(TOPIC_READING, _packb(rec), log_time_ns=now, sequence=int(n))
            if self._display_state is not None:
                self._write_display(self._display_state.on_reading(rec, now), now)
            self.sync()

    def on_finish(self, result: Any) -> None:
        """Log the mission result, sync, and (``close_on_finish``) close the file."""
        with self._lock:
            if self._closed:
                return
            self.write(TOPIC_RESULT, result)
            self.sync()
            if self.close_on_finish:
                self.close()

    def _check_resumed(self, what: str, logged: dict, new: Any) -> None:
        diffs = compare_records(logged, new, ignore=IGNORED_KEYS)
        if diffs:
            text = f"{what}: " + "; ".join(diffs[:5])
            self.resume_mismatches.append(text)
            self.log_event("resume_mismatch", detail=text)

    # ------------------------------------------------------------------ closing

    def close(self) -> None:
        """Finish the MCAP file (summary, indexes, footer), fsync and close.  Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._writer.finish()
            self._file.flush()
            if self.fsync:
                os.fsync(self._file.fileno())
            self._file.close()
            self._closed = True

    def __enter__(self) -> MissionLogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------ resume

    @classmethod
    def resume(cls, path: str | os.PathLike, *, display: bool = True,
               fsync: bool = True) -> tuple[MissionLogWriter, MissionLog]:
        """Reopen a (possibly truncated) mission log to continue its mission.

        Reads ``path`` with the same tolerant code as :func:`load_mission`, copies every
        complete record into a fresh file ``path`` (written beside it, then renamed over it once
        fsynced, so a crash during resume loses nothing), and returns a writer positioned after
        the last reading plus the :class:`MissionLog` read.  The mission loop is then run with
        ``prior_readings`` = the log's readings; the writer does not write again the steps and
        readings already in the file but checks they are the same (differences are collected in
        ``writer.resume_mismatches`` and logged as an event).
        """
        path = Path(path)
        log = load_mission(path)
        tmp = path.with_name(path.name + ".resume-tmp")
        if tmp.exists():
            tmp.unlink()
        w = cls(tmp, display=display, fsync=fsync)
        _copy_records(scan(path), w._writer, w)
        if log.config is not None:
            w._config = log.config
            w.mission_id = log.mission_id
            w.scene = log.scene
            w.context = log.context
            if display or w.extra_sinks:
                w._display_state = _display.DisplayState.from_config(log.config, log.scene)
                for s in log.steps:
                    w._display_state.on_step(s, emit=False)
                for r in log.readings:
                    w._display_state.on_reading(r, emit=False)
        w._resumed_readings = list(log.readings)
        w._resumed_steps = list(log.steps)
        w.log_event("resumed", readings=len(log.readings), steps=len(log.steps),
                    was_complete=log.complete, stopped_reading=log.error or "")
        os.replace(tmp, path)
        w.path = path
        _fsync_dir(path)
        return w, log


# --------------------------------------------------------------------------- reading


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


@dataclass
class MissionLog:
    """A mission log read back (complete or truncated).  All records are plain data.

    ``readings``: list of reading maps (``n``, ``value``, points in cm, extras) in order;
    ``steps``: list of step maps; ``protocol``: list of maps ``topic``, ``side``, ``direction``,
    ``key``, ``sequence``, ``log_time`` / ``publish_time`` (ns), ``data`` (the exact bytes);
    ``channels``: topic -> (message encoding, schema name, message count).
    """

    path: Path
    complete: bool
    error: str | None
    mission_id: str | None = None
    config: dict | None = None
    software: dict = field(default_factory=dict)
    started_utc: str | None = None
    scene: dict | None = None
    context: dict = field(default_factory=dict)
    readings: list[dict] = field(default_factory=list)
    steps: list[dict] = field(default_factory=list)
    result: dict | None = None
    events: list[dict] = field(default_factory=list)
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


def reading_point(r: dict) -> tuple[float, float]:
    """The point (cm) a logged reading was taken at: reached point if logged, else requested."""
    for kx, ky in (("x", "y"), ("reached_x", "reached_y"), ("requested_x", "requested_y"),
                   ("target_x", "target_y")):
        if r.get(kx) is not None and r.get(ky) is not None:
            return float(r[kx]), float(r[ky])
    raise ValueError(f"mission log: reading {r.get('n')} has no point (x, y)")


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
                obj = unpack(m.data)
            except Exception as exc:
                raise ValueError(f"mission log: {topic} message {m.sequence} does not decode "
                                 f"({exc})") from None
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


def read_readings(path: str | os.PathLike) -> list[dict]:
    """The readings of a mission log (complete or truncated), in order, as plain maps."""
    return load_mission(path).readings


# --------------------------------------------------------------------------- comparing

IGNORED_KEYS = frozenset({"timings", "inference_s", "inquiry_s", "time", "wall_s", "elapsed_s",
                          "t_received", "t_read", "move_time", "timestamp"})
"""Keys that hold wall-clock measurements, ignored when checking that two runs agree."""


def compare_records(a: Any, b: Any, *, ignore: frozenset[str] = IGNORED_KEYS,
                    rtol: float = 0.0, where: str = "") -> list[str]:
    """Differences between two plain-data records (empty list if equal).

    Floats are compared exactly unless ``rtol`` > 0; NaN equals NaN.  Map keys in ``ignore``
    are skipped.  Each difference names its path, e.g. ``chosen.x: 3.1 != 3.2``.
    """
    out: list[str] = []
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b), key=str):
            if k in ignore:
                continue
            p = f"{where}.{k}" if where else str(k)
            if k not in a or k not in b:
                out.append(f"{p}: only in {'first' if k in a else 'second'}")
                continue
            out.extend(compare_records(a[k], b[k], ignore=ignore, rtol=rtol, where=p))
        return out
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        if len(a) != len(b):
            return [f"{where}: length {len(a)} != {len(b)}"]
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            out.extend(compare_records(x, y, ignore=ignore, rtol=rtol, where=f"{where}[{i}]"))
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


# --------------------------------------------------------------------------- recovery


@dataclass(frozen=True)
class RecoveryReport:
    """Outcome of :func:`recover`: what was kept and why reading stopped."""

    source: Path
    target: Path
    was_complete: bool
    error: str | None
    messages: int
    channels: int
    schemas: int
    metadata: int
    attachments: int
    readings: int
    bytes_read: int  # size of the source file

    def describe(self) -> str:
        """One human-readable paragraph."""
        state = "complete" if self.was_complete else f"truncated ({self.error})"
        return (
            f"{self.source}: {state}, {self.bytes_read} bytes; wrote {self.target} with "
            f"{self.messages} messages ({self.readings} readings) on {self.channels} channels, "
            f"{self.schemas} schemas, {self.metadata} metadata, {self.attachments} attachments"
        )


def _copy_records(s: RecordScan, writer: Writer, owner: MissionLogWriter | None = None) -> None:
    """Copy schemas, channels, messages, metadata and attachments of ``s`` into ``writer``.

    Ids are remapped to the ones ``writer`` assigns; times and sequence numbers are kept.  If
    ``owner`` is given, its channel/schema/sequence bookkeeping is updated so it can go on
    writing the same topics.
    """
    schema_map: dict[int, int] = {0: 0}
    for sid, sc in sorted(s.schemas.items()):
        new = writer.register_schema(name=sc.name, encoding=sc.encoding, data=sc.data)
        schema_map[sid] = new
        if owner is not None:
            owner._schemas[(sc.name, sc.encoding, bytes(sc.data))] = new
    chan_map: dict[int, int] = {}
    for cid, ch in sorted(s.channels.items()):
        new = writer.register_channel(
            topic=ch.topic, message_encoding=ch.message_encoding,
            schema_id=schema_map.get(ch.schema_id, 0), metadata=dict(ch.metadata),
        )
        chan_map[cid] = new
        if owner is not None:
            owner._channels[ch.topic] = new
    topic_of = {cid: ch.topic for cid, ch in s.channels.items()}
    for md in s.metadata:
        writer.add_metadata(md.name, dict(md.metadata))
    for at in s.attachments:
        writer.add_attachment(create_time=at.create_time, log_time=at.log_time, name=at.name,
                              media_type=at.media_type, data=at.data)
    for m in s.messages:
        writer.add_message(channel_id=chan_map[m.channel_id], log_time=m.log_time,
                           publish_time=m.publish_time, data=m.data, sequence=m.sequence)
        if owner is not None:
            t = topic_of[m.channel_id]
            owner._seq[t] = owner._seq.get(t, 0) + 1


def recover(broken: str | os.PathLike, fixed: str | os.PathLike) -> RecoveryReport:
    """Rewrite a (possibly truncated) MCAP file into a complete one.

    Every complete record of ``broken`` is copied to ``fixed`` (written to a temporary file,
    fsynced, then renamed, so ``fixed`` may equal ``broken``), followed by data end, summary
    (schemas, channels, statistics, chunk and metadata indexes, summary offsets) and footer.
    Returns a :class:`RecoveryReport`.  Raises ``ValueError`` if ``broken`` is not MCAP at all.
    """
    broken, fixed = Path(broken), Path(fixed)
    s = scan(broken)
    fixed.parent.mkdir(parents=True, exist_ok=True)
    tmp = fixed.with_name(fixed.name + ".recover-tmp")
    with open(tmp, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        h = s.header
        w.start(profile=h.profile if h else PROFILE, library=h.library if h else LIBRARY)
        _copy_records(s, w)
        w.finish()
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, fixed)
    _fsync_dir(fixed)
    reading_cids = {cid for cid, ch in s.channels.items() if ch.topic == TOPIC_READING}
    return RecoveryReport(
        source=broken, target=fixed, was_complete=s.complete, error=s.error,
        messages=len(s.messages), channels=len(s.channels), schemas=len(s.schemas),
        metadata=len(s.metadata), attachments=len(s.attachments),
        readings=sum(1 for m in s.messages if m.channel_id in reading_cids),
        bytes_read=s.bytes_total,
    )


def iter_topic(path: str | os.PathLike, topic: str) -> Iterator[tuple[Message, Any]]:
    """(MCAP message, decoded plain data) of every msgpack message on ``topic`` (tolerant)."""
    s = scan(path)
    cids = {cid for cid, ch in s.channels.items() if ch.topic == topic}
    for m in s.messages:
        if m.channel_id in cids:
            yield m, unpack(m.data)
