"""The edge's on-disk, append-only journal: what was accepted, started and answered.

It is what makes "every accepted request is done exactly once" hold across crashes:

* a request is journaled ``accepted`` (and fsync'd) before the edge queues it;
* ``started`` is journaled (fsync'd) just before the arm moves for it;
* its ``answer`` (the encoded :class:`~protocol.messages.Reading` or
  :class:`~protocol.messages.Rejection`) is journaled (fsync'd) before it is published.

A repeated request id is answered from the journal without moving.  On restart, requests that
were accepted but have no answer are executed again, in their original order; one that was
``started`` but not answered was interrupted before its reading was recorded, so the reading is
taken (once) on the retry: each request id gets at most one reading, ever
(:meth:`Journal.executions` counts them; :meth:`Journal.attempts` counts ``started`` records).

File format: a sequence of frames ``b"IJ" | u32 length | u32 crc32 | payload`` (little endian),
the payload a msgpack map with ``t`` (record type) and the record's fields.  A frame cut short or
with a bad CRC at the end of the file (a write torn by SIGKILL or power loss) is detected,
ignored and truncated away on open; a bad frame followed by more data is corruption and raises
:class:`JournalCorruptError` rather than guessing.
"""

from __future__ import annotations

import logging
import os
import struct
import threading
import time
import zlib
from dataclasses import dataclass
from pathlib import Path

import msgpack

from protocol.messages import Reading, Rejection, decode, encode

log = logging.getLogger("edge.journal")

MAGIC = b"IJ"
HEADER = struct.Struct("<2sII")
MAX_RECORD = 1 << 20
JOURNAL_VERSION = 1


class JournalError(RuntimeError):
    """Misuse of the journal (e.g. answering a request twice)."""


class JournalCorruptError(JournalError):
    """The journal file is damaged somewhere other than its last record."""


@dataclass(frozen=True)
class Accepted:
    """An accepted measure request: id, mission, target (cm), motion, acceptance time (Unix s)."""

    request_id: str
    mission: str
    x: float
    y: float
    motion: str
    t_received: float


@dataclass
class _Entry:
    accepted: Accepted | None = None
    target: tuple[float, float] | None = None
    attempts: int = 0
    answer: bytes | None = None
    readings: int = 0


class Journal:
    """Append-only journal at ``path`` (created if missing; parent directories too).

    ``fsync=False`` skips the fsync calls (only for throwaway benchmarks).  Thread-safe.
    """

    def __init__(self, path: str | os.PathLike, *, fsync: bool = True) -> None:
        self.path = Path(path)
        self.fsync = fsync
        self._lock = threading.RLock()
        self._entries: dict[str, _Entry] = {}
        self._order: list[str] = []  # accepted request ids, in acceptance order
        self._answered: list[str] = []  # request ids in answer order
        self.n_readings = 0
        self.estop = False
        self.aborted_missions: set[str] = set()
        self.torn_bytes = 0
        """Bytes of a torn last record found and truncated when the file was opened."""
        self.n_records = 0
        self.path.parent.mkdir(parents=True, exist_ok=True)
        new = not self.path.exists()
        self._load()
        self._file = open(self.path, "ab")  # noqa: SIM115 - kept open for appends
        if new:
            self._append({"t": "header", "version": JOURNAL_VERSION, "created": time.time()})
            self._fsync_dir()

    # ---------------------------------------------------------------- reading the file

    def _load(self) -> None:
        if not self.path.exists():
            return
        data = self.path.read_bytes()
        pos, good = 0, 0
        while pos < len(data):
            if len(data) - pos < HEADER.size:
                break  # torn header
            magic, length, crc = HEADER.unpack_from(data, pos)
            end = pos + HEADER.size + length
            if magic != MAGIC or length > MAX_RECORD:
                self._corrupt_or_torn(pos, end, len(data), "bad frame header")
                break
            if end > len(data):
                break  # torn payload
            payload = data[pos + HEADER.size : end]
            if zlib.crc32(payload) != crc:
                self._corrupt_or_torn(pos, end, len(data), "CRC mismatch")
                break
            try:
                rec = msgpack.unpackb(payload, raw=False)
                self._apply(rec)
            except Exception as exc:
                raise JournalCorruptError(
                    f"journal {self.path}: unreadable record at byte {pos}: {exc}"
                ) from None
            self.n_records += 1
            pos = good = end
        if good < len(data):
            self.torn_bytes = len(data) - good
            log.warning(
                "journal %s: ignoring a torn last record (%d bytes at offset %d)",
                self.path,
                self.torn_bytes,
                good,
            )
            with open(self.path, "r+b") as f:
                f.truncate(good)
                f.flush()
                os.fsync(f.fileno())

    def _corrupt_or_torn(self, pos: int, end: int, size: int, what: str) -> None:
        if end < size:  # more data follows: not a torn tail
            raise JournalCorruptError(
                f"journal {self.path}: {what} in the record at byte {pos}, with "
                f"{size - end} more bytes after it (not a torn last record); refusing to guess"
            )

    def _apply(self, rec: dict) -> None:
        t = rec["t"]
        if t == "header":
            if rec.get("version") != JOURNAL_VERSION:
                raise JournalCorruptError(f"unknown journal version {rec.get('version')}")
        elif t == "accepted":
            acc = Accepted(
                rec["rid"], rec["mission"], rec["x"], rec["y"], rec["motion"], rec["t_received"]
            )
            e = self._entries.setdefault(acc.request_id, _Entry())
            e.accepted = acc
            e.target = (acc.x, acc.y)
            self._order.append(acc.request_id)
        elif t == "started":
            self._entries.setdefault(rec["rid"], _Entry()).attempts += 1
        elif t == "answer":
            e = self._entries.setdefault(rec["rid"], _Entry())
            e.answer = rec["msg"]
            if rec.get("x") is not None:
                e.target = (rec["x"], rec["y"])
            if rec["kind"] == "reading":
                e.readings += 1
                self.n_readings += 1
            self._answered.append(rec["rid"])
        elif t == "estop":
            self.estop = bool(rec["on"])
        elif t == "abort":
            self.aborted_missions.add(rec["mission"])
        elif t == "unabort":
            self.aborted_missions.discard(rec["mission"])
        else:
            raise JournalCorruptError(f"unknown record type {t!r}")

    # ---------------------------------------------------------------- writing

    def _append(self, rec: dict) -> None:
        payload = msgpack.packb(rec, use_bin_type=True)
        frame = HEADER.pack(MAGIC, len(payload), zlib.crc32(payload)) + payload
        with self._lock:
            self._file.write(frame)
            self._file.flush()
            if self.fsync:
                os.fsync(self._file.fileno())
            self._apply(rec)
            self.n_records += 1

    def _fsync_dir(self) -> None:
        if not self.fsync:
            return
        try:
            fd = os.open(self.path.parent, os.O_RDONLY)
        except OSError:
            return
        try:
            os.fsync(fd)
        finally:
            os.close(fd)

    def accept(self, acc: Accepted) -> None:
        """Journal an accepted request (raises JournalError if its id is already known)."""
        with self._lock:
            if acc.request_id in self._entries:
                raise JournalError(f"request {acc.request_id!r} is already in the journal")
            self._append(
                {
                    "t": "accepted",
                    "rid": acc.request_id,
                    "mission": acc.mission,
                    "x": acc.x,
                    "y": acc.y,
                    "motion": acc.motion,
                    "t_received": acc.t_received,
                }
            )

    def start(self, request_id: str) -> int:
        """Journal that the arm is about to move for ``request_id``; returns the attempt number."""
        with self._lock:
            e = self._entries.get(request_id)
            if e is None or e.accepted is None:
                raise JournalError(f"request {request_id!r} was never accepted")
            if e.answer is not None:
                raise JournalError(f"request {request_id!r} is already answered")
            self._append({"t": "started", "rid": request_id, "time": time.time()})
            return e.attempts

    def answer(self, msg: Reading | Rejection, target: tuple[float, float] | None = None) -> None:
        """Journal the final answer of a request (once per request id, or JournalError).

        ``target`` (cm) is recorded for rejections of requests that were never accepted, so a
        later duplicate with a different target is recognized as a conflict.
        """
        if not isinstance(msg, Reading | Rejection) or not msg.request_id:
            raise JournalError("only readings and rejections with a request id are journaled")
        with self._lock:
            e = self._entries.get(msg.request_id)
            if e is not None and e.answer is not None:
                raise JournalError(f"request {msg.request_id!r} is already answered")
            rec: dict = {
                "t": "answer",
                "rid": msg.request_id,
                "kind": msg.KIND,
                "msg": encode(msg),
            }
            if target is not None:
                rec["x"], rec["y"] = float(target[0]), float(target[1])
            self._append(rec)

    def set_estop(self, on: bool) -> None:
        """Journal the emergency-stop latch (survives restarts)."""
        with self._lock:
            if self.estop != on:
                self._append({"t": "estop", "on": bool(on), "time": time.time()})

    def set_aborted(self, mission: str, aborted: bool) -> None:
        """Journal that ``mission`` was aborted (new requests refused) or restarted."""
        with self._lock:
            if aborted and mission not in self.aborted_missions:
                self._append({"t": "abort", "mission": mission, "time": time.time()})
            elif not aborted and mission in self.aborted_missions:
                self._append({"t": "unabort", "mission": mission, "time": time.time()})

    # ---------------------------------------------------------------- queries

    def known(self, request_id: str) -> bool:
        """True if the request id was accepted or answered."""
        with self._lock:
            return request_id in self._entries

    def target_of(self, request_id: str) -> tuple[float, float] | None:
        """Target (cm) the request id was first seen with, if recorded."""
        with self._lock:
            e = self._entries.get(request_id)
            return None if e is None else e.target

    def answer_of(self, request_id: str) -> Reading | Rejection | None:
        """The journaled answer of ``request_id`` (as originally sent), or None."""
        with self._lock:
            e = self._entries.get(request_id)
            raw = None if e is None else e.answer
        return None if raw is None else decode(raw, (Reading, Rejection))  # type: ignore[return-value]

    def accepted_of(self, request_id: str) -> Accepted | None:
        with self._lock:
            e = self._entries.get(request_id)
            return None if e is None else e.accepted

    def pending(self) -> list[Accepted]:
        """Accepted requests without an answer, in acceptance order."""
        with self._lock:
            return [
                self._entries[r].accepted  # type: ignore[misc]
                for r in self._order
                if self._entries[r].answer is None
            ]

    def executions(self, request_id: str) -> int:
        """Readings journaled for ``request_id`` (0 or 1 if exactly-once holds)."""
        with self._lock:
            e = self._entries.get(request_id)
            return 0 if e is None else e.readings

    def attempts(self, request_id: str) -> int:
        """``started`` records for ``request_id`` (more than 1 only after a crash mid-move)."""
        with self._lock:
            e = self._entries.get(request_id)
            return 0 if e is None else e.attempts

    def answers(
        self, ids: tuple[str, ...] | list[str] = (), mission: str | None = None
    ) -> list[Reading | Rejection]:
        """Journaled answers, in answer order, filtered by request ids and/or mission."""
        with self._lock:
            order = list(self._answered)
        if ids:
            wanted = set(ids)
            order = [r for r in order if r in wanted]
        out = []
        for rid in order:
            msg = self.answer_of(rid)
            if msg is not None and (mission is None or msg.mission == mission):
                out.append(msg)
        return out

    def close(self) -> None:
        """Flush and close the file (idempotent)."""
        with self._lock:
            if not self._file.closed:
                self._file.flush()
                if self.fsync:
                    os.fsync(self._file.fileno())
                self._file.close()

    def __enter__(self) -> Journal:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def read_records(path: str | os.PathLike) -> list[dict]:
    """Every intact record of a journal file, in order (for tools and tests; read-only)."""
    data = Path(path).read_bytes()
    out, pos = [], 0
    while pos + HEADER.size <= len(data):
        magic, length, crc = HEADER.unpack_from(data, pos)
        end = pos + HEADER.size + length
        if magic != MAGIC or end > len(data):
            break
        payload = data[pos + HEADER.size : end]
        if zlib.crc32(payload) != crc:
            break
        out.append(msgpack.unpackb(payload, raw=False))
        pos = end
    return out
