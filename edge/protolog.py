"""The edge's MCAP protocol log: every protocol message the edge sent or received, byte for byte.

One schemaless ``msgpack`` channel per (direction, Zenoh key), named
``/protocol/edge/<sent|received>/<key>`` like the ground's mission log
(:mod:`ground.logs.missionlog`;
the edge does not import the ground).  Each MCAP message holds the payload exactly as it was on
the wire (malformed payloads too: received bytes are logged before decoding); its log time is
when it was logged, its publish time and sequence the message's own ``time`` and ``seq`` when
it decodes as a msgpack map (else the log time and 0).

A received payload larger than :data:`~protocol.messages.MAX_MESSAGE_BYTES` is not logged byte
for byte: :meth:`ProtocolLog.log_oversize` logs its size and SHA-256 on
``/protocol/edge/oversize/<key>`` (a msgpack map ``{"size", "sha256"}``), so a flood of huge
payloads cannot fill the disk.

Crash safety: :meth:`ProtocolLog.log` with ``sync=True`` (the server does it for every answer
it sends: each Reading, and each Rejection that ends an accepted request) ends the open chunk
and fsyncs, so a process killed with SIGKILL leaves every such message readable in the file's
completed chunks.  :meth:`ProtocolLog.close` finishes the file (summary, indexes, footer).
Thread-safe.

Reading back (:func:`protocol_log_paths`, :func:`read_sent`): the edge reads its earlier logs
at start-up, finished or cut short by a kill, to recover answers its journal lost
(:mod:`edge.recovery`).
"""

from __future__ import annotations

import importlib.metadata
import logging
import os
import re
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
from mcap.records import Channel, Message, Metadata
from mcap.stream_reader import StreamReader
from mcap.writer import Writer

_log = logging.getLogger(__name__)

PREFIX = "/protocol/edge"
DIRECTIONS = ("sent", "received", "oversize")
"""Channel groups: messages sent, payloads received, and oversized payloads (size + hash)."""


def software_version() -> str:
    """The installed ``intelligent-instrument`` version (or "unknown")."""
    try:
        return importlib.metadata.version("intelligent-instrument")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def free_path(path: str | os.PathLike) -> Path:
    """``path`` if it does not exist, else ``<stem>.<n><suffix>`` for the first free ``n``."""
    path = Path(path)
    n = 1
    candidate = path
    while candidate.exists():
        candidate = path.with_name(f"{path.stem}.{n}{path.suffix}")
        n += 1
    return candidate


def _stamp(payload: bytes, log_time: int) -> tuple[int, int]:
    """(publish time ns, sequence) from the message's ``time``/``seq``; else (log time, 0)."""
    try:
        wire = msgpack.unpackb(payload, raw=False)
    except Exception:  # noqa: BLE001 - malformed bytes are logged as they are
        return log_time, 0
    if not isinstance(wire, dict):
        return log_time, 0
    t, seq = wire.get("time"), wire.get("seq")
    ok_t = isinstance(t, int | float) and not isinstance(t, bool) and 0.0 <= t < 1e11
    ok_seq = isinstance(seq, int) and not isinstance(seq, bool) and seq >= 0
    return (round(t * 1e9) if ok_t else log_time), (seq % 2**32 if ok_seq else 0)


class ProtocolLog:
    """MCAP protocol log of one edge process at ``path`` (an existing file is never overwritten:
    see :func:`free_path`).  ``instrument`` goes into a metadata record with the software
    version."""

    def __init__(self, path: str | os.PathLike, instrument: str, *, fsync: bool = True) -> None:
        self.path = Path(path)
        self.fsync = fsync
        self._lock = threading.Lock()
        self._channels: dict[str, int] = {}
        self._closed = False
        self.failures = 0
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.path, "xb")  # noqa: SIM115 - closed in close()
        self._writer = Writer(self._file)
        self._writer.start(profile="", library="intelligent-instrument edge")
        self._writer.add_metadata(
            "edge",
            {"instrument": instrument, "software_version": software_version(), "side": "edge"},
        )
        self._sync()

    def log(self, direction: str, key: str, payload: bytes, *, sync: bool = False) -> None:
        """Log ``payload`` as ``direction`` ("sent"/"received") on Zenoh ``key``; never raises
        for a closed log (late messages at shutdown are dropped)."""
        if direction not in DIRECTIONS:
            raise ValueError(f"protocol log: direction must be one of {DIRECTIONS}")
        payload = bytes(payload)
        now = time.time_ns()
        publish_time, seq = _stamp(payload, now)
        topic = f"{PREFIX}/{direction}/{key.strip('/')}"
        with self._lock:
            if self._closed:
                return
            try:
                self._write(topic, direction, key, payload, now, publish_time, seq, sync)
            except OSError as exc:  # a full disk must not stop the edge serving: say so, go on
                self.failures += 1
                _log.error("protocol log %s: write failed (%s); message not logged", self.path, exc)

    def log_oversize(self, key: str, size: int, sha256: str) -> None:
        """Log a received payload too large to keep as its ``size`` (bytes) and ``sha256`` (hex
        digest) on ``/protocol/edge/oversize/<key>`` instead of its bytes."""
        self.log("oversize", key, msgpack.packb({"size": int(size), "sha256": str(sha256)}))

    def _write(self, topic: str, direction: str, key: str, payload: bytes, now: int,
               publish_time: int, seq: int, sync: bool) -> None:
        cid = self._channels.get(topic)
        if cid is None:
            cid = self._writer.register_channel(
                topic=topic,
                message_encoding="msgpack",
                schema_id=0,
                metadata={"side": "edge", "direction": direction, "key": key},
            )
            self._channels[topic] = cid
        self._writer.add_message(
            channel_id=cid,
            log_time=now,
            data=payload,
            publish_time=publish_time,
            sequence=seq,
        )
        if sync:
            self._sync()

    def _sync(self) -> None:
        self._writer.flush()  # ends the open chunk and writes it out
        self._file.flush()
        if self.fsync:
            os.fsync(self._file.fileno())

    def close(self) -> None:
        """Finish the file (summary, indexes, footer), fsync and close.  Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                self._writer.finish()
                self._file.flush()
                if self.fsync:
                    os.fsync(self._file.fileno())
            finally:
                self._file.close()


# --------------------------------------------------------------------------- reading back


def protocol_log_paths(base: str | os.PathLike) -> list[Path]:
    """The existing protocol logs of one edge configuration, oldest first: ``base`` and the
    numbered ``<stem>.<n><suffix>`` that :func:`free_path` created beside it (ascending n)."""
    base = Path(base)
    rx = re.compile(re.escape(base.stem) + r"\.(\d+)" + re.escape(base.suffix) + "$")
    numbered = []
    if base.parent.is_dir():
        for p in base.parent.iterdir():
            m = rx.fullmatch(p.name)
            if m and p.is_file():
                numbered.append((int(m.group(1)), p))
    return ([base] if base.is_file() else []) + [p for _, p in sorted(numbered)]


@dataclass
class SentLog:
    """What :func:`read_sent` found in one protocol log."""

    path: Path
    instrument: str | None = None
    messages: list[tuple[str, bytes]] = field(default_factory=list)
    """(Zenoh key, payload) of every message sent on the keys asked for, in file order."""
    complete: bool = True
    """False if the file ended early or damaged (e.g. the edge was killed); ``problem`` says."""
    problem: str = ""


def read_sent(path: str | os.PathLike, keys: set[str] | frozenset[str]) -> SentLog:
    """Every message a protocol log holds as *sent* on one of the Zenoh ``keys``, reading the
    file record by record (a log cut short by SIGKILL yields its completed chunks)."""
    out = SentLog(Path(path))
    topics = {f"{PREFIX}/sent/{k.strip('/')}": k for k in keys}
    wanted: dict[int, str] = {}
    try:
        with open(path, "rb") as f:
            reader = StreamReader(f, validate_crcs=True, record_size_limit=256 << 20)
            for rec in reader.records:
                if isinstance(rec, Message):
                    key = wanted.get(rec.channel_id)
                    if key is not None:
                        out.messages.append((key, rec.data))
                elif isinstance(rec, Channel) and rec.topic in topics:
                    wanted[rec.id] = topics[rec.topic]
                elif isinstance(rec, Metadata) and rec.name == "edge":
                    out.instrument = rec.metadata.get("instrument")
    except Exception as exc:  # noqa: BLE001 - an unfinished or damaged file: keep what was read
        out.complete = False
        out.problem = f"{type(exc).__name__}: {exc}"[:200]
    return out


def iter_sent(paths: list[Path], keys: set[str] | frozenset[str]) -> Iterator[SentLog]:
    """:func:`read_sent` of each of ``paths``."""
    for p in paths:
        yield read_sent(p, keys)
