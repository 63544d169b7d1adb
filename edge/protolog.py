"""The edge's MCAP protocol log: every protocol message the edge sent or received, byte for byte.

One schemaless ``msgpack`` channel per (direction, Zenoh key), named
``/protocol/edge/<sent|received>/<key>`` like the ground's mission log
(:mod:`ground.logs.missionlog`;
the edge does not import the ground).  Each MCAP message holds the payload exactly as it was on
the wire (malformed payloads too: received bytes are logged before decoding); its log time is
when it was logged, its publish time and sequence the message's own ``time`` and ``seq`` when
it decodes as a msgpack map (else the log time and 0).

Crash safety: :meth:`ProtocolLog.log` with ``sync=True`` (the server does it for every Reading
and Rejection it sends) ends the open chunk and fsyncs, so a process killed with SIGKILL leaves
every such message readable in the file's completed chunks.  :meth:`ProtocolLog.close` finishes
the file (summary, indexes, footer).  Thread-safe.
"""

from __future__ import annotations

import importlib.metadata
import logging
import os
import threading
import time
from pathlib import Path

import msgpack
from mcap.writer import Writer

_log = logging.getLogger(__name__)

PREFIX = "/protocol/edge"
DIRECTIONS = ("sent", "received")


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
