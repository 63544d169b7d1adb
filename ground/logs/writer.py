"""The mission log writer: crash-safe, a mission observer, with channels plugged in.

:class:`MissionLogWriter` writes the mission's own records (:mod:`ground.records`: config, steps,
readings, result, events, and protocol messages byte for byte) on schemaless ``msgpack``
channels.  Other channels plug into it the way foxglove/mcap's ``mcap-protobuf-support`` writer
plugs an encoding into the base MCAP writer: a :class:`LogChannels` object turns the same records
into already encoded messages (:class:`EncodedMessage`: topic, schema, bytes), and the writer
registers their schemas and channels and writes them next to the record they came from.  The
Foxglove display channels are such a plug-in (``ground.views.display.FoxgloveChannels``), so the
logs never import the views.

Writing: the ``mcap`` package's :class:`mcap.writer.Writer` (zstd chunks) on a plain file.  We
chose it over foxglove-sdk's MCAP writer because it lets us (1) put arbitrary raw msgpack channels
next to the plug-ins' channels with exact control of log/publish times and sequence numbers, and
(2) close the open chunk and ``fsync`` whenever we want: after the config, after every step and
after every reading (``Writer.flush()`` ends the chunk; ``os.fsync`` makes it durable).  A process
killed with SIGKILL therefore leaves a file whose every complete chunk -- every reading up to the
kill -- can be read back by :func:`ground.logs.reader.load_mission`.  The ground's resume
(:meth:`MissionLogWriter.resume`) uses the same reading code.

A failed write (``ENOSPC``: the log's disk is full, or any other ``OSError``) raises
:class:`LogWriteError` naming the file.  The writer then cuts the file back to its last synced
record, so it holds every record synced before and nothing half written, and refuses further
writes (``close`` is then a no-op): the mission can be resumed from it once space is back.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import errno as _errno
import importlib.metadata
import os
import platform
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import IO, Any, Protocol

import msgpack
from mcap.writer import CompressionType, Writer

from ground.logs.codec import IGNORED_KEYS, compare_records, pack, pack_plain, plain
from ground.logs.reader import (
    MissionLog,
    load_mission,
    scan,
    upgrade_config,
    upgrade_record,
    upgrade_scene,
)
from ground.logs.recover import copy_records, fsync_dir
from ground.records import (
    DIRECTIONS,
    LIBRARY,
    LOG_DIR,
    MESSAGE_ENCODING,
    METADATA_MISSION,
    PROFILE,
    PROTOCOL_PREFIX,
    SIDES,
    TOPIC_CONFIG,
    TOPIC_EVENT,
    TOPIC_READING,
    TOPIC_RESULT,
    TOPIC_STEP,
    MissionConfigRecord,
    ReadingRecord,
    SceneRecord,
    StepRecord,
)


class LogWriteError(OSError):
    """Writing the mission log ``path`` failed with ``cause`` (e.g. ENOSPC, its disk is full).

    ``readings``: readings in the file when it failed (every record synced before is kept).
    ``str()`` is one line naming the file and the problem.
    """

    def __init__(self, path: str | os.PathLike, cause: OSError, *, readings: int = 0,
                 doing: str = "cannot write") -> None:
        super().__init__(cause.errno, cause.strerror or str(cause), str(path))
        self.path = Path(path)
        self.readings = int(readings)
        self.doing = doing

    def __str__(self) -> str:
        code = _errno.errorcode.get(self.errno or 0, "")
        return (f"mission log {self.path}: {self.doing}: {self.strerror}"
                f"{f' ({code})' if code else ''}")


# --------------------------------------------------------------------------- plug-ins


class EncodedMessage(Protocol):
    """One message a :class:`LogChannels` plug-in hands the writer, already encoded.

    ``schema_name`` is "" for a schemaless channel (then ``schema_encoding`` and
    ``schema_data`` are empty); ``message_encoding`` is e.g. ``protobuf`` or ``json``.
    ``ground.views.display.DisplayMessage`` is one.
    """

    @property
    def topic(self) -> str: ...
    @property
    def schema_name(self) -> str: ...
    @property
    def schema_encoding(self) -> str: ...
    @property
    def schema_data(self) -> bytes: ...
    @property
    def message_encoding(self) -> str: ...
    @property
    def data(self) -> bytes: ...


class LogChannels(Protocol):
    """Channels plugged into a :class:`MissionLogWriter` beside the mission's own records.

    Each hook gets a record as the writer logs it (plain data in the spelling of
    :mod:`ground.records`) and the log time in ns since the Unix epoch, and returns the messages
    to write with that log time.  :meth:`on_resume` rebuilds the plug-in's state from a log being
    resumed, without writing (the loop then replays the logged steps and readings, which the
    writer does not write again).
    """

    def on_start(self, config: MissionConfigRecord, scene: SceneRecord | None,
                 log_time_ns: int) -> Iterable[EncodedMessage]: ...

    def on_step(self, step: StepRecord, log_time_ns: int) -> Iterable[EncodedMessage]: ...

    def on_reading(self, reading: ReadingRecord,
                   log_time_ns: int) -> Iterable[EncodedMessage]: ...

    def on_resume(self, config: MissionConfigRecord, scene: SceneRecord | None,
                  steps: Sequence[StepRecord], readings: Sequence[ReadingRecord]) -> None: ...


# --------------------------------------------------------------------------- small helpers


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


def default_log_path(mission_id: str, directory: str | os.PathLike = LOG_DIR,
                     when: _dt.datetime | None = None) -> Path:
    """``missions/<UTC time>_<mission id>.mcap``, e.g. ``missions/20250101T120000Z_ab12.mcap``."""
    when = when or _dt.datetime.now(_dt.UTC)
    stamp = when.astimezone(_dt.UTC).strftime("%Y%m%dT%H%M%SZ")
    return Path(directory) / f"{stamp}_{mission_id}.mcap"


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
    unless ``overwrite``).  ``channels``: :class:`LogChannels` plug-ins whose messages are
    written too (e.g. ``[ground.views.display.FoxgloveChannels()]`` for the Foxglove display;
    none by default).  ``fsync``: fsync after the config, every step and every reading (turn
    off only in tests that measure something else).  ``scene``: plain description of the
    simulated scene (the true shape, ``sim.scene.Scene.describe()``), logged with the config;
    None for a real arm.  ``context``: other plain data worth keeping (source kind, sensor
    seed, host names).  ``close_on_finish``: :meth:`on_finish` closes the file (set False when
    the runtime still sends messages after the mission, e.g. MissionStop, and calls
    :meth:`close` itself).

    Observer methods: :meth:`on_start`, :meth:`on_step`, :meth:`on_reading`, :meth:`on_finish`.
    Runtime hooks: :meth:`log_protocol` (raw protocol bytes), :meth:`log_event`.
    Thread-safe (one lock around the MCAP writer; plug-ins are called under it).
    """

    def __init__(
        self,
        path: str | os.PathLike,
        *,
        overwrite: bool = False,
        channels: Sequence[LogChannels] = (),
        fsync: bool = True,
        scene: dict[str, Any] | None = None,
        context: dict[str, Any] | None = None,
        close_on_finish: bool = True,
    ) -> None:
        self.path = Path(path)
        self.close_on_finish = close_on_finish
        self.scene = upgrade_scene(plain(scene)) if scene is not None else None
        self.context = plain(context) if context is not None else {}
        self.channels: list[LogChannels] = list(channels)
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
        # resume bookkeeping: readings/steps already in the file (not re-written)
        self._resumed_readings: list[Any] = []
        self._resumed_steps: list[Any] = []
        self.resume_mismatches: list[str] = []
        self._failed: LogWriteError | None = None
        self._synced = 0  # bytes of the file known to be on disk (after the last sync)
        self._readings_synced = 0  # readings counted at the last sync
        self.path.parent.mkdir(parents=True, exist_ok=True)
        try:
            self._file: IO[bytes] = open(self.path, "wb" if overwrite else "xb")  # noqa: SIM115
        except FileExistsError:
            raise FileExistsError(
                f"mission log: {self.path} exists; choose another --log path "
                f"(or recover/resume it)"
            ) from None
        except OSError as exc:
            raise LogWriteError(self.path, exc, doing="cannot create") from exc
        try:
            self._writer = Writer(self._file, compression=CompressionType.ZSTD)
            self._writer.start(profile=PROFILE, library=LIBRARY)
            self.sync()
            fsync_dir(self.path)
        except OSError as exc:  # nothing of value in it yet: remove what we created
            self._discard_file()
            with contextlib.suppress(OSError):
                self.path.unlink()
            if isinstance(exc, LogWriteError):
                raise
            raise LogWriteError(self.path, exc, doing="cannot create") from exc

    # ------------------------------------------------------------------ failures

    @contextlib.contextmanager
    def _io(self) -> Iterator[None]:
        """Run a write; an OSError fails the writer (see :meth:`_fail`) as a LogWriteError."""
        if self._failed is not None:
            raise self._failed
        try:
            yield
        except LogWriteError:
            raise
        except OSError as exc:
            raise self._fail(exc) from exc

    def _discard_file(self) -> None:
        """Close the file without writing what Python still buffers for it (that would append
        a half-written chunk at a stale offset): point its descriptor at /dev/null first."""
        try:
            fd = self._file.fileno()
            null = os.open(os.devnull, os.O_WRONLY)
            try:
                os.dup2(null, fd)
            finally:
                os.close(null)
            self._file.close()
        except (OSError, ValueError):
            pass

    def _fail(self, exc: OSError) -> LogWriteError:
        """Cut the file back to its last synced byte, close it, refuse later writes."""
        err = LogWriteError(self.path, exc, readings=self._readings_synced)
        with self._lock:
            if self._failed is not None:
                return self._failed
            self._failed = err
            self._closed = True
            try:
                os.ftruncate(self._file.fileno(), self._synced)
                os.fsync(self._file.fileno())
            except (OSError, ValueError):
                pass
            self._discard_file()
        return err

    @property
    def failed(self) -> LogWriteError | None:
        """The write error that stopped this writer, or None."""
        return self._failed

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
        message_encoding: str = MESSAGE_ENCODING,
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
        with self._lock, self._io():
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
        with self._lock, self._io():
            if self._closed:
                return
            self._writer.flush()
            if self.fsync:
                os.fsync(self._file.fileno())
            self._synced = self._file.tell()
            self._readings_synced = self.n_readings

    def _write_encoded(self, messages: Iterable[EncodedMessage], log_time_ns: int) -> None:
        """Write a plug-in's messages (their schemas and channels registered on first use)."""
        for m in messages:
            schema = None
            if m.schema_name:
                schema = (m.schema_name, m.schema_encoding, bytes(m.schema_data))
            self.write_raw(m.topic, m.data, message_encoding=m.message_encoding,
                           schema=schema, log_time_ns=log_time_ns)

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
        """Log a free-form event (``kind`` plus plain data, :class:`~ground.records.EventRecord`)
        and sync."""
        self.write(TOPIC_EVENT, {"kind": kind, "time": time.time(), **data})
        self.sync()

    # ------------------------------------------------------------------ observer

    def on_start(self, config: Any) -> None:
        """Log the mission configuration (with its seed), software versions and start time."""
        cfg = plain(config)
        if not isinstance(cfg, dict):
            raise ValueError(f"mission log: config must be a map, got {type(cfg).__name__}")
        cfg = upgrade_config(cfg)
        with self._lock, self._io():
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
                METADATA_MISSION,
                {
                    "mission_id": self.mission_id,
                    "seed": str(cfg.get("seed", "")),
                    "model": str(cfg.get("model", cfg.get("models", ""))),
                    "software_version": record["software"].get("intelligent-instrument", ""),
                    "started_utc": record["started_utc"],
                },
            )
            if self.channels:
                now = time.time_ns()
                for ch in self.channels:
                    self._write_encoded(ch.on_start(cfg, self.scene, now), now)
            self.sync()

    def on_step(self, step: Any) -> None:
        """Log one step of the ground's reasoning (and the plug-ins' messages) and sync."""
        rec = upgrade_record(TOPIC_STEP, plain(step))
        with self._lock:
            idx = self.n_steps
            self.n_steps += 1
            if idx < len(self._resumed_steps):
                self._check_resumed(f"step n={idx}", self._resumed_steps[idx], rec)
                return
            now = time.time_ns()
            n = rec.get("n") if isinstance(rec, dict) else None
            self.write_raw(TOPIC_STEP, pack_plain(rec), log_time_ns=now,
                           sequence=n if isinstance(n, int) else None)
            for ch in self.channels:
                self._write_encoded(ch.on_step(rec, now), now)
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
            self.write_raw(TOPIC_READING, pack_plain(rec), log_time_ns=now, sequence=int(n))
            for ch in self.channels:
                self._write_encoded(ch.on_reading(rec, now), now)
            self.sync()

    def on_finish(self, result: Any) -> None:
        """Log the mission result, sync, and (``close_on_finish``) close the file."""
        with self._lock:
            if self._failed is not None:
                raise self._failed
            if self._closed:
                return
            self.write_raw(TOPIC_RESULT, pack_plain(upgrade_record(TOPIC_RESULT, plain(result))))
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
        """Finish the MCAP file (summary, indexes, footer), fsync and close.  Idempotent; a
        no-op after a :class:`LogWriteError` (the file was cut back and closed then)."""
        with self._lock:
            if self._closed:
                return
            with self._io():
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
    def resume(cls, path: str | os.PathLike, *, channels: Sequence[LogChannels] = (),
               fsync: bool = True) -> tuple[MissionLogWriter, MissionLog]:
        """Reopen a (possibly truncated) mission log to continue its mission.

        Reads ``path`` with the same tolerant code as :func:`ground.logs.reader.load_mission`,
        copies every complete record into a fresh file ``path`` (written beside it, then renamed
        over it once fsynced, so a crash during resume loses nothing), and returns a writer
        positioned after the last reading plus the :class:`MissionLog` read.  ``channels``:
        plug-ins to go on writing (pass the ones the log was written with, e.g. the Foxglove
        display's); each is brought up to date with :meth:`LogChannels.on_resume`.  The
        mission loop is then run with ``prior_readings`` = the log's readings; the writer does
        not write again the steps and readings already in the file but checks they are the same
        (differences are collected in ``writer.resume_mismatches`` and logged as an event).
        """
        path = Path(path)
        log = load_mission(path)
        tmp = path.with_name(path.name + ".resume-tmp")
        if tmp.exists():
            tmp.unlink()
        try:
            w = cls(tmp, channels=channels, fsync=fsync)
        except LogWriteError as exc:
            raise LogWriteError(path, exc, readings=len(log.readings),
                                doing=f"cannot resume (its copy {tmp.name} needs about its size "
                                      "free; the log is unchanged)") from exc
        try:
            with w._io():
                ids = copy_records(scan(path), w._writer)
            w._schemas.update(ids.schemas)
            w._channels.update(ids.channels)
            for topic, count in ids.messages.items():
                w._seq[topic] = w._seq.get(topic, 0) + count
            if log.config is not None:
                w._config = log.config
                w.mission_id = log.mission_id
                w.scene = log.scene
                w.context = log.context
                for ch in w.channels:
                    ch.on_resume(log.config, log.scene, log.steps, log.readings)
            w._resumed_readings = list(log.readings)
            w._resumed_steps = list(log.steps)
            w.log_event("resumed", readings=len(log.readings), steps=len(log.steps),
                        was_complete=log.complete, stopped_reading=log.error or "")
        except LogWriteError as exc:
            with contextlib.suppress(OSError):
                tmp.unlink()
            raise LogWriteError(path, exc, readings=len(log.readings),
                                doing=f"cannot resume (its copy {tmp.name} needs about its size "
                                      "free; the log is unchanged)") from exc
        os.replace(tmp, path)
        w.path = path
        fsync_dir(path)
        return w, log
