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
the payload a msgpack map with ``t`` (record type) and the record's fields.  The first record is
a ``header`` (format version, creation time).

Damage (:func:`scan_journal`).  A record may be treated as *torn* -- the last write, cut short
by SIGKILL or power loss, and truncated away on open with a warning -- only when it is provably
the last thing written: no valid frame follows it anywhere in the file, and either fewer bytes
than a frame header remain, or its header is intact (magic) and its length reaches the end of
the file or points past it.  Every other damage (a bad magic, a length pointing into the file,
a CRC mismatch with valid frames after it, a record that does not decode) raises
:class:`JournalCorruptError` naming the byte offset, and the file is left as it is:
``ii journal check|dump|salvage`` (:func:`check_journal`, :func:`iter_records`,
:func:`salvage_journal`) inspect it and copy its valid records into a new file.

Write failures (a full disk): a record that cannot be written and fsync'd raises
:class:`JournalWriteError`; whatever part of it reached the file is truncated away first, so
the file never holds a partial record followed by good ones, and the in-memory state is
unchanged (the record counts as not written).
"""

from __future__ import annotations

import logging
import os
import struct
import threading
import time
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import msgpack

from protocol.messages import Reading, Rejection, decode, encode

log = logging.getLogger("edge.journal")

MAGIC = b"IJ"
HEADER = struct.Struct("<2sII")
MAX_RECORD = 1 << 20
JOURNAL_VERSION = 1
RECORD_TYPES = frozenset(
    {"header", "accepted", "started", "answer", "estop", "abort", "unabort", "conflict",
     "new_journal", "lease", "lease_end", "lease_refused", "plan", "plan_end", "mission_end"}
)


class JournalError(RuntimeError):
    """Misuse of the journal (e.g. answering a request twice)."""


class JournalCorruptError(JournalError):
    """The journal file is damaged somewhere other than a provably torn last record.

    ``offset``: byte offset of the first damaged record; ``path``: the file.
    """

    def __init__(self, message: str, *, path: str | os.PathLike | None = None,
                 offset: int | None = None) -> None:
        super().__init__(message)
        self.path = None if path is None else Path(path)
        self.offset = offset


class JournalWriteError(JournalError):
    """A record could not be written and fsync'd (``errno``: e.g. ``ENOSPC``); not written."""

    def __init__(self, message: str, *, errno: int | None = None) -> None:
        super().__init__(message)
        self.errno = errno


@dataclass(frozen=True)
class Accepted:
    """An accepted measure request: id, mission, target (cm), motion, acceptance time (Unix s).

    A node of a contingent plan (see :mod:`edge.plans`) also carries why it was executed:
    ``plan_version`` (0: a plain request), ``node`` (its index in that plan), ``parent`` (the
    index of the node whose reading led here, -1 for the root) and ``branch`` (that reading's
    outcome class; -1 for the root).
    """

    request_id: str
    mission: str
    x: float
    y: float
    motion: str
    t_received: float
    plan_version: int = 0
    node: int = -1
    parent: int = -1
    branch: int = -1


# --------------------------------------------------------------------------- scanning


@dataclass(frozen=True)
class Frame:
    """One intact frame: its byte ``offset``, total ``size`` (header included) and record."""

    offset: int
    size: int
    record: dict


@dataclass(frozen=True)
class Damage:
    """Bytes ``[offset, end)`` that are no intact frame; ``what`` says why; ``torn``: provably
    the last thing written (see the module docstring)."""

    offset: int
    end: int
    what: str
    torn: bool = False

    @property
    def size(self) -> int:
        return self.end - self.offset


@dataclass(frozen=True)
class JournalScan:
    """What a journal file holds: its intact frames and its damaged byte ranges, in order."""

    size: int
    frames: tuple[Frame, ...]
    damage: tuple[Damage, ...]

    @property
    def torn(self) -> Damage | None:
        """The torn last record, if that is the only damage."""
        if len(self.damage) == 1 and self.damage[0].torn:
            return self.damage[0]
        return None

    @property
    def corrupt(self) -> Damage | None:
        """The first damage that is not a torn last record (the edge refuses such a file)."""
        return next((d for d in self.damage if not d.torn), None)

    def frames_after(self, offset: int) -> int:
        """Intact frames starting after byte ``offset``."""
        return sum(1 for f in self.frames if f.offset > offset)


def _frame_at(data: bytes, pos: int) -> tuple[int, dict | None, str]:
    """(end, record, problem) of the frame at ``pos``; ``problem`` is "" for an intact one."""
    n = len(data)
    if n - pos < HEADER.size:
        return n, None, "truncated frame header"
    magic, length, crc = HEADER.unpack_from(data, pos)
    end = pos + HEADER.size + length
    if magic != MAGIC:
        return n, None, "bad frame magic"
    if length > MAX_RECORD:
        return n, None, f"record length {length} above the limit {MAX_RECORD}"
    if end > n:
        return n, None, f"record length {length} points past the end of the file"
    payload = data[pos + HEADER.size : end]
    if zlib.crc32(payload) != crc:
        return end, None, "CRC mismatch"
    try:
        rec = msgpack.unpackb(payload, raw=False)
    except Exception as exc:  # noqa: BLE001 - any unpacking failure is damage
        return end, None, f"unreadable record ({type(exc).__name__})"
    if not isinstance(rec, dict) or rec.get("t") not in RECORD_TYPES:
        return end, None, "unknown record"
    return end, rec, ""


def _next_frame(data: bytes, start: int) -> int | None:
    """Offset of the first intact frame at or after ``start`` (a resynchronizing search)."""
    pos = data.find(MAGIC, start)
    while pos != -1:
        if not _frame_at(data, pos)[2]:
            return pos
        pos = data.find(MAGIC, pos + 1)
    return None


def scan_journal(data: bytes) -> JournalScan:
    """Every intact frame and every damaged range of a journal's bytes (read-only).

    After a damaged record the scan resynchronizes on the next intact frame, so records after
    damage are found (and a damaged record followed by any intact one is not torn).
    """
    frames: list[Frame] = []
    damage: list[Damage] = []
    pos, n = 0, len(data)
    while pos < n:
        end, rec, problem = _frame_at(data, pos)
        if not problem:
            frames.append(Frame(pos, end - pos, rec))  # type: ignore[arg-type]
            pos = end
            continue
        nxt = _next_frame(data, pos + 1)
        if nxt is None:
            reaches_end = n - pos < HEADER.size or (
                data[pos : pos + 2] == MAGIC
                and pos + HEADER.size + HEADER.unpack_from(data, pos)[1] >= n
            )
            damage.append(Damage(pos, n, problem, torn=reaches_end))
            break
        damage.append(Damage(pos, nxt, problem))
        pos = nxt
    return JournalScan(n, tuple(frames), tuple(damage))


def corrupt_message(path: str | os.PathLike, scan: JournalScan, bad: Damage) -> str:
    """One line describing the first non-torn damage of a journal."""
    after = scan.frames_after(bad.offset)
    if after:
        why = f"{after} valid record(s) follow it, so it is not a torn last record"
    else:
        why = "its frame does not reach the end of the file, so it is not a torn last record"
    return (f"journal {path}: {bad.what} in the record at byte {bad.offset} ({bad.size} "
            f"damaged bytes; {why}); refusing to guess")


# --------------------------------------------------------------------------- the journal


@dataclass
class _Entry:
    accepted: Accepted | None = None
    target: tuple[float, float] | None = None
    mission: str | None = None
    motion: str | None = None
    attempts: int = 0
    answer: bytes | None = None
    readings: int = 0
    conflicts: int = 0


@dataclass
class _State:
    created: float | None = None
    acknowledged: float | None = None
    history: int = 0  # records other than header and new_journal
    extra: dict = field(default_factory=dict)


class Journal:
    """Append-only journal at ``path`` (created if missing, parent directories too; an empty
    file gets a header).  Raises :class:`JournalCorruptError` for a damaged file.

    ``fsync=False`` skips the fsync calls (only for throwaway benchmarks).  Thread-safe.
    """

    def __init__(self, path: str | os.PathLike, *, fsync: bool = True) -> None:
        self.path = Path(path)
        self.fsync = fsync
        self._lock = threading.RLock()
        self._entries: dict[str, _Entry] = {}
        self._order: list[str] = []  # accepted request ids, in acceptance order
        self._answered: list[str] = []  # request ids in answer order
        self._state = _State()
        self.n_readings = 0
        self.estop = False
        self.aborted_missions: set[str] = set()
        self.lease: dict | None = None
        """The last lease grant not ended (``holder``, ``mission``, ``epoch``, ``time``), or
        None; see :mod:`edge.lease`."""
        self.lease_epoch = 0
        """Number of lease grants journaled (the epoch of the last one)."""
        self.lease_holders: set[str] = set()
        """Every ground that ever held the lease."""
        self.lease_refused: dict[str, str] = {}
        """Request id -> sender of the stale requests refused because another held the lease."""
        self.ended_missions: dict[str, str] = {}
        """Mission -> the ground whose MissionStop ended it: nobody else may command it again
        (a cut-off former holder's late requests, or a worker whose replica missed the end)."""
        self.plans: dict[str, tuple[int, bytes]] = {}
        """Mission -> (version, encoded :class:`~protocol.messages.Plan`) of its newest
        accepted plan (kept after the plan ended, for the staleness of later ones)."""
        self.ended_plans: dict[str, int] = {}
        """Mission -> version of its newest plan that was ended (mission stop, abort, emergency
        stop): the edge walks no further in it."""
        self.torn_bytes = 0
        """Bytes of a torn last record found and truncated when the file was opened."""
        self.n_records = 0
        self.n_recovered = 0
        """Answers in the journal that were recovered from the protocol log (see edge.recovery)."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        new = not self.path.exists()
        self._size = self._load()
        self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
        self._dirty = False  # a failed write may have left bytes past self._size
        self._closed = False
        if self._size == 0:
            self._append({"t": "header", "version": JOURNAL_VERSION, "created": time.time()})
            if new:
                self._fsync_dir()

    # ---------------------------------------------------------------- reading the file

    def _load(self) -> int:
        """Apply every record of the file; returns the size kept (after a torn tail)."""
        if not self.path.exists():
            return 0
        data = self.path.read_bytes()
        scan = scan_journal(data)
        bad = scan.corrupt
        if bad is not None:
            raise JournalCorruptError(corrupt_message(self.path, scan, bad), path=self.path,
                                      offset=bad.offset)
        for fr in scan.frames:
            try:
                self._apply(fr.record)
            except (KeyError, TypeError, ValueError) as exc:
                raise JournalCorruptError(
                    f"journal {self.path}: unusable {fr.record.get('t')!r} record at byte "
                    f"{fr.offset} ({type(exc).__name__}: {exc})",
                    path=self.path, offset=fr.offset,
                ) from None
            self.n_records += 1
        torn = scan.torn
        if torn is None:
            return len(data)
        self.torn_bytes = torn.size
        log.warning(
            "journal %s: ignoring a torn last record (%d bytes at offset %d: %s)",
            self.path, torn.size, torn.offset, torn.what,
        )
        with open(self.path, "r+b") as f:
            f.truncate(torn.offset)
            f.flush()
            os.fsync(f.fileno())
        return torn.offset

    def _apply(self, rec: dict) -> None:
        t = rec["t"]
        st = self._state
        if t not in ("header", "new_journal"):
            st.history += 1
        if t == "header":
            if rec.get("version") != JOURNAL_VERSION:
                raise JournalCorruptError(f"unknown journal version {rec.get('version')}")
            created = rec.get("created")
            st.created = float(created) if isinstance(created, int | float) else None
        elif t == "new_journal":
            st.acknowledged = float(rec["time"])
        elif t == "accepted":
            acc = Accepted(
                rec["rid"], rec["mission"], rec["x"], rec["y"], rec["motion"], rec["t_received"],
                int(rec.get("plan_version", 0)), int(rec.get("node", -1)),
                int(rec.get("parent", -1)), int(rec.get("branch", -1)),
            )
            e = self._entries.setdefault(acc.request_id, _Entry())
            e.accepted = acc
            e.target = (acc.x, acc.y)
            e.mission, e.motion = acc.mission, acc.motion
            self._order.append(acc.request_id)
        elif t == "started":
            self._entries.setdefault(rec["rid"], _Entry()).attempts += 1
        elif t == "answer":
            e = self._entries.setdefault(rec["rid"], _Entry())
            e.answer = rec["msg"]
            if rec.get("x") is not None:
                e.target = (rec["x"], rec["y"])
            if e.mission is None and rec.get("mission") is not None:
                e.mission = rec["mission"]
            if rec["kind"] == "reading":
                e.readings += 1
                self.n_readings += 1
            if rec.get("recovered"):
                self.n_recovered += 1
            self._answered.append(rec["rid"])
        elif t == "conflict":
            self._entries.setdefault(rec["rid"], _Entry()).conflicts += 1
        elif t == "estop":
            self.estop = bool(rec["on"])
        elif t == "abort":
            self.aborted_missions.add(rec["mission"])
        elif t == "unabort":
            self.aborted_missions.discard(rec["mission"])
        elif t == "lease":
            self.lease = {k: rec[k] for k in ("holder", "mission", "epoch", "time")}
            self.lease_epoch = max(self.lease_epoch, int(rec["epoch"]))
            self.lease_holders.add(str(rec["holder"]))
        elif t == "lease_end":
            if self.lease is not None and self.lease["epoch"] == rec["epoch"]:
                self.lease = None
        elif t == "lease_refused":
            self.lease_refused[str(rec["rid"])] = str(rec["sender"])
        elif t == "mission_end":
            self.ended_missions[str(rec["mission"])] = str(rec["sender"])
        elif t == "plan":
            self.plans[rec["mission"]] = (int(rec["version"]), bytes(rec["msg"]))
        elif t == "plan_end":
            self.ended_plans[rec["mission"]] = int(rec["version"])
        else:
            raise JournalCorruptError(f"unknown record type {t!r}")

    # ---------------------------------------------------------------- writing

    def _append(self, rec: dict) -> None:
        payload = msgpack.packb(rec, use_bin_type=True)
        frame = HEADER.pack(MAGIC, len(payload), zlib.crc32(payload)) + payload
        with self._lock:
            if self._closed:
                raise JournalError(f"journal {self.path} is closed")
            try:
                if self._dirty:  # a failed write left a partial frame: drop it first
                    os.ftruncate(self._fd, self._size)
                    self._dirty = False
                view = memoryview(frame)
                while view:
                    self._dirty = True
                    view = view[os.write(self._fd, view) :]
                if self.fsync:
                    os.fsync(self._fd)
            except OSError as exc:
                self._undo_partial()
                raise JournalWriteError(
                    f"journal {self.path}: cannot write a {rec.get('t')} record "
                    f"({exc.strerror or exc}); nothing was recorded",
                    errno=exc.errno,
                ) from exc
            self._dirty = False
            self._size += len(frame)
            self._apply(rec)
            self.n_records += 1

    def _undo_partial(self) -> None:
        try:
            os.ftruncate(self._fd, self._size)
            if self.fsync:
                os.fsync(self._fd)
            self._dirty = False
        except OSError:  # retried before the next write
            log.warning("journal %s: cannot truncate a failed write yet", self.path)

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
            rec = {
                "t": "accepted",
                "rid": acc.request_id,
                "mission": acc.mission,
                "x": acc.x,
                "y": acc.y,
                "motion": acc.motion,
                "t_received": acc.t_received,
            }
            if acc.plan_version:  # why this node of a plan was executed
                rec.update(plan_version=acc.plan_version, node=acc.node, parent=acc.parent,
                           branch=acc.branch)
            self._append(rec)

    def plan(self, mission: str, version: int, msg: bytes) -> None:
        """Journal an accepted contingent plan (``msg``: the encoded
        :class:`~protocol.messages.Plan`) of ``mission``; it replaces the mission's older one."""
        with self._lock:
            old = self.plans.get(mission)
            if old is not None and old[0] >= version:
                raise JournalError(f"plan version {version} of mission {mission!r} is not above "
                                   f"the journaled {old[0]}")
            self._append({"t": "plan", "mission": mission, "version": int(version),
                          "msg": bytes(msg), "time": time.time()})

    def end_plan(self, mission: str, why: str) -> None:
        """Journal that the edge walks no further in ``mission``'s current plan (``why``:
        ``stop``, ``abort``, ``estop``); no-op without one, or if it already ended."""
        with self._lock:
            cur = self.plans.get(mission)
            if cur is None or self.ended_plans.get(mission) == cur[0]:
                return
            self._append({"t": "plan_end", "mission": mission, "version": cur[0], "why": why,
                          "time": time.time()})

    def plan_of(self, mission: str) -> tuple[int, bytes] | None:
        """(version, encoded plan) of the newest accepted plan of ``mission`` still walked, or
        None (no plan, or it ended)."""
        with self._lock:
            cur = self.plans.get(mission)
            if cur is None or self.ended_plans.get(mission) == cur[0]:
                return None
            return cur

    def plan_version(self, mission: str) -> int:
        """Version of the newest accepted plan of ``mission`` (0: none)."""
        with self._lock:
            cur = self.plans.get(mission)
            return 0 if cur is None else cur[0]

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

    def answer(self, msg: Reading | Rejection, target: tuple[float, float] | None = None, *,
               recovered: bool = False) -> None:
        """Journal the final answer of a request (once per request id, or JournalError).

        ``target`` (cm) is recorded for answers of requests that were never accepted, so a
        later duplicate with a different target is recognized as a conflict.  ``recovered``
        marks an answer taken from the protocol log after the journal lost it.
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
                rec["mission"] = msg.mission
            if recovered:
                rec["recovered"] = True
            self._append(rec)

    def conflict(self, request_id: str, mission: str, target: tuple[float, float],
                 motion: str) -> bool:
        """Journal the first reuse of a known ``request_id`` for another mission, target or
        motion (later ones are not journaled again: at most one record per request id, so a
        flood of conflicting duplicates cannot grow the file).  True if a record was written."""
        with self._lock:
            e = self._entries.get(request_id)
            if e is None or e.conflicts:
                return False
            self._append({"t": "conflict", "rid": request_id, "mission": mission,
                          "x": float(target[0]), "y": float(target[1]), "motion": motion,
                          "time": time.time()})
            return True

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

    def grant_lease(self, holder: str, mission: str) -> int:
        """Journal that ``holder`` was granted the lease for ``mission``; returns its epoch."""
        with self._lock:
            epoch = self.lease_epoch + 1
            self._append({"t": "lease", "holder": holder, "mission": mission, "epoch": epoch,
                          "time": time.time()})
            return epoch

    def end_lease(self, epoch: int, why: str) -> None:
        """Journal that the lease of ``epoch`` ended (``why``: expired, released)."""
        with self._lock:
            if self.lease is not None and self.lease["epoch"] == epoch:
                self._append({"t": "lease_end", "epoch": int(epoch), "why": why,
                              "holder": self.lease["holder"], "time": time.time()})

    def end_mission(self, mission: str, sender: str) -> None:
        """Journal that ``sender``'s MissionStop ended ``mission`` (once per mission and
        sender)."""
        with self._lock:
            if self.ended_missions.get(mission) != sender:
                self._append({"t": "mission_end", "mission": mission, "sender": sender,
                              "time": time.time()})

    def refuse_stale(self, request_id: str, sender: str, holder: str, mission: str) -> bool:
        """Journal a stale request (from a ground that no longer holds the lease), once per
        request id; True if a record was written."""
        with self._lock:
            if request_id in self.lease_refused:
                return False
            self._append({"t": "lease_refused", "rid": request_id, "sender": sender,
                          "holder": holder, "mission": mission, "time": time.time()})
            return True

    def acknowledge_new(self) -> None:
        """Journal that the operator started this journal afresh (``--new-journal``) beside an
        older protocol log: answers published before now belong to another journal."""
        self._append({"t": "new_journal", "time": time.time()})

    # ---------------------------------------------------------------- queries

    @property
    def created(self) -> float | None:
        """Creation time of the journal (Unix s, from its header), if known."""
        return self._state.created

    @property
    def epoch(self) -> float | None:
        """Start of this journal's history (Unix s): its creation, or the last ``new_journal``
        acknowledgement; answers published before it belong to another journal."""
        times = [t for t in (self._state.created, self._state.acknowledged) if t is not None]
        return max(times) if times else None

    @property
    def acknowledged(self) -> bool:
        """True if the journal was started afresh with ``--new-journal``."""
        return self._state.acknowledged is not None

    @property
    def has_history(self) -> bool:
        """True if the journal holds any record beyond its header."""
        return self._state.history > 0

    def known(self, request_id: str) -> bool:
        """True if the request id was accepted or answered."""
        with self._lock:
            return request_id in self._entries

    def target_of(self, request_id: str) -> tuple[float, float] | None:
        """Target (cm) the request id was first seen with, if recorded."""
        with self._lock:
            e = self._entries.get(request_id)
            return None if e is None else e.target

    def identity_of(self, request_id: str) -> tuple[str | None, str | None]:
        """(mission, motion) the request id was first seen with (None where not recorded)."""
        with self._lock:
            e = self._entries.get(request_id)
            if e is None:
                return None, None
            mission, motion = e.mission, e.motion
            raw = e.answer
        if (mission is None or motion is None) and raw is not None:
            msg = decode(raw, (Reading, Rejection))
            mission = msg.mission if mission is None else mission
            if motion is None and isinstance(msg, Reading):
                motion = msg.motion.value
        return mission, motion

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

    def conflicts(self, request_id: str) -> int:
        """``conflict`` records for ``request_id`` (0 or 1)."""
        with self._lock:
            e = self._entries.get(request_id)
            return 0 if e is None else e.conflicts

    def answered_ids(self) -> set[str]:
        """Request ids that have an answer."""
        with self._lock:
            return {r for r, e in self._entries.items() if e.answer is not None}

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
        """Fsync and close the file (idempotent)."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                if self._dirty:
                    os.ftruncate(self._fd, self._size)
                if self.fsync:
                    os.fsync(self._fd)
            except OSError as exc:
                log.error("journal %s: closing: %s", self.path, exc)
            finally:
                os.close(self._fd)

    def __enter__(self) -> Journal:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --------------------------------------------------------------------------- tools


def read_records(path: str | os.PathLike) -> list[dict]:
    """Every intact record of a journal file up to its first damage, in order (for tools and
    tests; read-only)."""
    scan = scan_journal(Path(path).read_bytes())
    first_bad = scan.damage[0].offset if scan.damage else scan.size
    return [f.record for f in scan.frames if f.offset < first_bad]


def check_journal(path: str | os.PathLike) -> JournalScan:
    """Scan a journal file read-only (raises OSError if it cannot be read)."""
    return scan_journal(Path(path).read_bytes())


def iter_records(path: str | os.PathLike) -> Iterator[Frame]:
    """Every intact frame of a journal file, damage skipped (read-only)."""
    yield from check_journal(path).frames


@dataclass(frozen=True)
class SalvageResult:
    """What :func:`salvage_journal` copied: records, bytes, and the damage it skipped."""

    source: Path
    output: Path
    records: int
    bytes: int
    skipped: tuple[Damage, ...]
    header_added: bool


def salvage_journal(source: str | os.PathLike, output: str | os.PathLike) -> SalvageResult:
    """Copy every intact frame of ``source`` (byte for byte, in order) into the NEW file
    ``output`` (never in place: raises FileExistsError if it exists) and fsync it.

    If the source's header record is lost, a new header (creation time 0: unknown, so that
    :mod:`edge.recovery` considers every answer of the protocol log) is written first.
    """
    source, output = Path(source), Path(output)
    if output.resolve() == source.resolve():
        raise FileExistsError(f"{output}: salvage writes a new file, never the journal itself")
    scan = check_journal(source)
    data = source.read_bytes()
    frames = list(scan.frames)
    header_added = not frames or frames[0].record.get("t") != "header"
    chunks: list[bytes] = []
    if header_added:
        payload = msgpack.packb(
            {"t": "header", "version": JOURNAL_VERSION, "created": 0.0,
             "salvaged_from": str(source)}, use_bin_type=True)
        chunks.append(HEADER.pack(MAGIC, len(payload), zlib.crc32(payload)) + payload)
    chunks += [data[f.offset : f.offset + f.size] for f in frames]
    blob = b"".join(chunks)
    output.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(output, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    try:
        view = memoryview(blob)
        while view:
            view = view[os.write(fd, view) :]
        os.fsync(fd)
    finally:
        os.close(fd)
    return SalvageResult(source, output, len(frames), len(blob), scan.damage, header_added)

