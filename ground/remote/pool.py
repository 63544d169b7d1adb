"""Mission control for a fleet: submitted missions, a pool of ground workers, failover.

``ii submit`` puts a *submission record* (:class:`Submission`: the mission id, instrument, its
whole :class:`~ground.mission.config.MissionConfig` as one ``to_dict`` map, and its request
nonce) on ``ii/<i>/fleet/mission/<m>``.  Every pool worker (``ii ground --pool``,
:class:`PoolWorker`) subscribes to ``ii/*/fleet/**``, keeps a replica of every submission and
state record (:class:`FleetBook`; also in its ``--state-dir`` when given) and answers a
queryable on the same keys, so a late joiner (a new or restarted worker, ``ii missions``) asks
the others.  ``ii submit`` returns once at least one worker answers for the record (it prints
how many hold it: the replicas).

Who runs a mission: the instrument's edge.  A worker that sees a mission with no terminal state
asks that instrument's edge for its lease (:func:`request_lease`, :mod:`edge.lease`); the edge
grants it to one ground at a time, so exactly one worker runs a mission at a time.  Load
spreads because a worker running ``k`` missions waits ``k`` x ``spread_s`` before asking for
another one.  The holder renews the lease every third of the lease time; when the edge says it
no longer holds it, or no renewal succeeded for 0.8 of the lease time (a partition), the worker
stops commanding (it closes the mission's reading source) and leaves the mission to others.

Failover: when the lease expires (its holder died, or is cut off), the next worker to ask gets
it.  It fetches every reading of the mission from the edge's journal queryable, replays them
fast (``fast_replay``: each replayed step runs its inference, stopping rule and model check,
whose state -- the prior box the check widened -- carries over, but not its inquiry: it
chooses the point its reading was requested at, the journal's target; see
:class:`ground.mission.loop.Mission`'s ``replay_points``) and goes on with the next request id,
computing every later step as an uninterrupted run would; the in-flight request of the dead
worker has the same id and target, so the edge answers it once.  Its MCAP log holds the whole
mission, with a ``takeover`` event at the reading where it took over and the replayed steps
marked ``replayed`` (``ii replay`` of the log recomputes their inquiry and checks their
points).  Missions with contingent plans (``plan_depth`` other than 1) are replayed in full.

Why the lease is not renewed by liveliness: see the fleet section of README.md (a worker whose
process is alive but stuck would keep it for ever, a lost host would keep it for Zenoh's
transport lease more, and the holder's fence would no longer come from its own failed
renewals).

State records (:class:`MissionState`, on ``ii/<i>/fleet/state/<m>``): ``running`` (with the
worker and the reading count, put at every reading), ``done`` or ``failed`` (terminal: never
replaced by a later ``running``).  A mission with no state record is ``queued``.

What survives which failure:

* a worker dies: its lease expires after the edge's lease time, another worker takes the
  mission over from the edge's journal (0 readings lost, 0 taken twice); its replicas are held
  by the other workers;
* the submitter dies: the submission is already held by every worker that answered;
* an edge restarts: its journal keeps every reading and the lease holder (for one lease time);
* every worker dies at once: submissions and states survive in the workers' ``--state-dir``
  (a restarted worker reloads its file); without one, queued submissions are lost and running
  ones are left at the edges (their readings are in the journals);
* a router dies: with a router mesh (``deploy/``), sessions reconnect to another one.

Times in seconds; lengths cm.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import socket
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, Self, TextIO

import zenoh

from ground.mission.config import MissionConfig
from ground.records import EDGE_WAIT_S, LOG_DIR
from ground.remote.ground import GroundRuntimeConfig, _LinePrefixer, _Mission, _prepare, _run_one
from ground.remote.runtime import reading_measurement
from ground.views.outputs import OutputConfig
from protocol import errors
from protocol.keys import (
    FLEET_ALL,
    fleet_record_of,
    journal_selector,
    keys,
    request_index,
    validate_instrument,
)
from protocol.messages import (
    ID_PATTERN,
    SENDER_PATTERN,
    Lease,
    LeaseRequest,
    Reading,
    Sequencer,
    decode,
    encode,
)
from protocol.session import ZenohOptions

log = logging.getLogger("ground.remote.pool")

RECORD_VERSION = 1
"""Version of the submission and state records (JSON maps with ``v``)."""
STATES = ("queued", "running", "done", "failed")
"""A mission's states (``queued``: submitted, no state record yet)."""
TERMINAL = frozenset({"done", "failed"})
SPREAD_S = 1.0
"""Default: a worker running ``k`` missions waits ``k`` x this before asking for another."""
TICK_S = 0.25
"""Default seconds between a worker's looks at the queue."""
FENCE_FRACTION = 0.8
"""A holder that renewed no lease for this fraction of the lease time stops commanding."""
HEARD_FRACTION = 2 / 3
"""A standby worker does not ask for a held lease within this fraction of the lease time after
a new ``running`` state of its holder came: a live holder renews every third of the lease time
(and its commands renew it), so the lease cannot have expired before then; the query would only
be refused.  This removes the standbys' W-fold lease queries while missions run."""
MAX_RECORD_BYTES = 1 << 20
RESYNC_S = 10.0
"""A worker asks the other replicas for every record this often (s): anti-entropy for records
put while it was cut off."""
STALL_S = 300.0
"""Default (s): a mission whose thread showed no sign of work for this long (no step, reading
or long-work notice, and no wait on the edge) is stalled; its worker releases the lease and
leaves the mission to another worker, since its lease thread would otherwise renew it for ever."""


def _check(cond: bool, text: str) -> None:
    if not cond:
        raise ValueError(f"fleet record: {text}")


class _Record:
    """A fleet record's JSON form: ``v``, ``kind`` (:attr:`KIND`) and the dataclass's fields,
    every one required on reading."""

    KIND: ClassVar[str]

    def to_bytes(self) -> bytes:
        return json.dumps({"v": RECORD_VERSION, "kind": self.KIND,
                           **dataclasses.asdict(self)}).encode()  # type: ignore[call-overload]

    @classmethod
    def from_bytes(cls, data: bytes) -> Self:
        """Strict: ValueError naming the problem."""
        d = _load(data, cls.KIND)
        names = {f.name for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
        _check(set(d) == names, f"{cls.KIND} fields {sorted(d)} are not {sorted(names)}")
        return cls(**d)


@dataclass(frozen=True, kw_only=True)
class Submission(_Record):
    """A submitted mission: id, instrument, config (``MissionConfig.to_dict``), request nonce
    (32 hex digits), submission time (Unix s), arm motion and the submitter's name."""

    KIND: ClassVar[str] = "submission"
    mission_id: str
    instrument: str
    config: dict[str, Any]
    nonce: str
    submitted: float
    motion: str = "home"
    submitter: str = ""

    def __post_init__(self) -> None:
        _check(isinstance(self.mission_id, str) and bool(ID_PATTERN.fullmatch(self.mission_id))
               and len(self.mission_id) <= 100, f"bad mission id {str(self.mission_id)[:80]!r}")
        validate_instrument(self.instrument)
        _check(isinstance(self.config, dict), "config must be a map")
        _check(isinstance(self.nonce, str) and len(self.nonce) == 32 and all(
            c in "0123456789abcdef" for c in self.nonce), "nonce must be 32 hex digits")
        _check(self.motion in ("home", "direct"), f"motion {self.motion!r}")

    def mission_config(self) -> MissionConfig:
        """The mission's config (ValueError naming what cannot be rebuilt)."""
        return MissionConfig.from_dict({**self.config, "mission_id": self.mission_id})



@dataclass(frozen=True, kw_only=True)
class MissionState(_Record):
    """A mission's state: ``running`` (on ``worker``), ``done`` or ``failed``; ``readings``
    so far; ``updated`` (Unix s); ``converged`` (terminal states); ``takeover_at``: the
    reading count where ``worker`` took the mission over (None: it started it)."""

    KIND: ClassVar[str] = "state"
    mission_id: str
    instrument: str
    state: str
    worker: str
    readings: int
    updated: float
    converged: bool | None = None
    takeover_at: int | None = None
    message: str = ""

    def __post_init__(self) -> None:
        _check(self.state in STATES[1:], f"state {self.state!r}")
        _check(isinstance(self.readings, int) and self.readings >= 0, "readings")
        validate_instrument(self.instrument)

    def newer_than(self, other: MissionState | None) -> bool:
        """Replaces ``other``: a terminal state is never replaced by a non-terminal one."""
        if other is None:
            return True
        if other.state in TERMINAL and self.state not in TERMINAL:
            return False
        if self.state in TERMINAL and other.state not in TERMINAL:
            return True
        return (self.updated, self.readings) > (other.updated, other.readings)


def _load(data: bytes, kind: str) -> dict[str, Any]:
    _check(len(data) <= MAX_RECORD_BYTES, f"{len(data)} bytes")
    try:
        d = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"fleet record: not JSON ({exc})") from None
    _check(isinstance(d, dict), "not a map")
    _check(d.pop("v", None) == RECORD_VERSION, "unknown version")
    _check(d.pop("kind", None) == kind, f"not a {kind} record")
    return d


class FleetBook:
    """A replica of the fleet's submission and state records (thread-safe); with ``state_dir``
    every record is also written there (one file per key) and reloaded at start."""

    def __init__(self, state_dir: Path | None = None) -> None:
        self.state_dir = state_dir
        self._lock = threading.Lock()
        self.missions: dict[str, Submission] = {}
        self.states: dict[str, MissionState] = {}
        self._heard: dict[str, float] = {}  # mission -> when its newest running state came (s)
        self.rejected = 0
        if state_dir is not None:
            state_dir.mkdir(parents=True, exist_ok=True)
            for p in sorted(state_dir.glob("*.json")):
                try:
                    self.add(p.stem.replace("~", "/"), p.read_bytes(), persist=False)
                except (OSError, ValueError, errors.KeyExprError) as exc:
                    log.warning("state dir: %s ignored: %s", p, exc)

    def add(self, key: str, payload: bytes, *, persist: bool = True) -> bool:
        """Take one record put on ``key``; True if it changed the book (ValueError if bad)."""
        instrument, what, mission = fleet_record_of(key)
        if what == "mission":
            sub = Submission.from_bytes(payload)
            _check(sub.instrument == instrument and sub.mission_id == mission,
                   "key and record disagree")
            with self._lock:
                if mission in self.missions:
                    return False
                self.missions[mission] = sub
        else:
            st = MissionState.from_bytes(payload)
            _check(st.instrument == instrument and st.mission_id == mission,
                   "key and record disagree")
            with self._lock:
                if not st.newer_than(self.states.get(mission)):
                    return False
                self.states[mission] = st
                if st.state == "running" and persist:
                    self._heard[mission] = time.monotonic()
        if persist and self.state_dir is not None:
            tmp = self.state_dir / (key.replace("/", "~") + ".tmp")
            tmp.write_bytes(payload)
            os.replace(tmp, self.state_dir / (key.replace("/", "~") + ".json"))
        return True

    def records(self) -> list[tuple[str, bytes]]:
        """Every record as (key, payload)."""
        with self._lock:
            out = [(keys(s.instrument).fleet_mission(m), s.to_bytes())
                   for m, s in self.missions.items()]
            out += [(keys(s.instrument).fleet_state(m), s.to_bytes())
                    for m, s in self.states.items()]
        return out

    def state_of(self, mission: str) -> str:
        with self._lock:
            st = self.states.get(mission)
        return "queued" if st is None else st.state

    def running_heard(self, mission: str, *, other_than: str) -> float | None:
        """When (monotonic s) the newest state of ``mission`` came, if it is ``running`` on a
        worker other than ``other_than`` and came while this replica served (not reloaded
        from its state directory); else None."""
        with self._lock:
            st, heard = self.states.get(mission), self._heard.get(mission)
        if st is None or st.state != "running" or st.worker == other_than:
            return None
        return heard

    def waiting(self) -> list[Submission]:
        """Per instrument, its oldest mission that is not done or failed, oldest first."""
        with self._lock:
            subs = [s for m, s in self.missions.items()
                    if (self.states.get(m) is None or self.states[m].state not in TERMINAL)]
        first: dict[str, Submission] = {}
        for s in sorted(subs, key=lambda s: (s.submitted, s.mission_id)):
            first.setdefault(s.instrument, s)
        return sorted(first.values(), key=lambda s: (s.submitted, s.mission_id))

    def on_sample(self, sample: zenoh.Sample) -> None:
        try:
            self.add(str(sample.key_expr), sample.payload.to_bytes())
        except (ValueError, errors.KeyExprError, OSError) as exc:
            self.rejected += 1
            log.warning("fleet record on %s refused: %s", sample.key_expr, exc)

    def on_reply(self, reply: zenoh.Reply) -> None:
        if reply.ok is not None:
            self.on_sample(reply.ok)

    def on_query(self, query: zenoh.Query) -> None:
        with query:
            want = zenoh.KeyExpr(str(query.key_expr))
            for key, payload in self.records():
                if want.intersects(zenoh.KeyExpr(key)):
                    query.reply(key, payload)


def fetch_records(session: zenoh.Session, book: FleetBook, *, timeout_s: float = 3.0,
                  selector: str = FLEET_ALL) -> set[str]:
    """Ask every replica (workers) for the records on ``selector`` into ``book``; returns the
    ZenohIds that replied."""
    repliers: set[str] = set()
    for reply in session.get(selector, consolidation=zenoh.ConsolidationMode.NONE,
                             timeout=timeout_s):
        if reply.ok is not None:
            if reply.replier_id is not None:
                repliers.add(str(reply.replier_id.zid))
            book.on_sample(reply.ok)
    return repliers


# --------------------------------------------------------------------------- the edge's lease


def request_lease(session: zenoh.Session, instrument: str, mission: str, sender: str, *,
                  release: bool = False, timeout_s: float = 1.0,
                  sequencer: Sequencer | None = None) -> Lease | None:
    """Ask ``instrument``'s edge for its lease for ``mission`` as ``sender`` (or release it);
    the edge's :class:`Lease`, or None when no edge answered within ``timeout_s`` s."""
    seq = sequencer or Sequencer(sender)
    req = seq.stamp(LeaseRequest(request_id=f"{mission}.lease", release=release),
                    mission=mission)
    try:
        replies = session.get(keys(instrument).query_lease, payload=encode(req),
                              timeout=timeout_s)
        for reply in replies:
            if reply.ok is None:
                log.warning("%s: lease request refused: %r", instrument,
                            reply.err.payload.to_bytes()[:200] if reply.err else b"")
                continue
            try:
                lease = decode(reply.ok.payload.to_bytes(), Lease)
            except errors.ProtocolError as exc:
                log.warning("%s: bad lease reply: %s", instrument, exc)
                continue
            if lease.sender.startswith(f"edge/{instrument}") and lease.request_id == req.request_id:
                return lease  # type: ignore[return-value]
    except Exception as exc:  # noqa: BLE001 - zenoh errors while reconnecting
        log.warning("%s: lease request failed: %s", instrument, exc)
    return None


class LeaseHolder:
    """Renews a held lease every third of its time; calls ``on_lost`` once when the edge gives
    it to another ground, when no renewal succeeded for :data:`FENCE_FRACTION` of it, or when
    ``progress_at()`` (monotonic s of the mission's last sign of work) is more than ``stall_s``
    s old: then it releases the lease first, so another worker takes the mission at once."""

    def __init__(self, session: zenoh.Session, sub: Submission, sender: str, lease: Lease,
                 on_lost: Any, *, asked_at: float | None = None,
                 progress_at: Callable[[], float] | None = None,
                 stall_s: float = STALL_S) -> None:
        self.session, self.sub, self.sender = session, sub, sender
        self.lease_s = max(0.3, lease.lease_s)
        self.on_lost = on_lost
        self.lost = False
        self.progress_at, self.stall_s = progress_at, stall_s
        # when the request that got the lease was sent (monotonic s): the edge's lease runs
        # from its arrival, later, so fencing from here stops this worker first
        self._last_ok = time.monotonic() if asked_at is None else asked_at
        self._stop = threading.Event()
        self._seq = Sequencer(sender, start=1 << 20)
        self._thread = threading.Thread(target=self._run, daemon=True,
                                        name=f"lease-{sub.mission_id}")
        self._thread.start()

    def _lose(self, why: str) -> None:
        if self._stop.is_set():
            return
        self.lost = True
        log.warning("%s: lease lost (%s): this worker stops commanding", self.sub.mission_id,
                    why)
        try:
            self.on_lost(why)
        except Exception:  # noqa: BLE001
            log.exception("lease-loss handler failed")

    def _run(self) -> None:
        period = self.lease_s / 3
        next_renew = self._last_ok + period
        while True:
            fence_at = self._last_ok + FENCE_FRACTION * self.lease_s
            if self._stop.wait(max(0.0, min(next_renew, fence_at) - time.monotonic())):
                return
            sent = time.monotonic()
            if sent >= fence_at:
                self._lose(f"no lease renewal for {sent - self._last_ok:.1f} s")
                return
            idle = 0.0 if self.progress_at is None else sent - self.progress_at()
            if idle > self.stall_s:
                request_lease(self.session, self.sub.instrument, self.sub.mission_id,
                              self.sender, release=True, sequencer=self._seq)
                self._lose(f"the mission showed no sign of work for {idle:.1f} s (stalled; "
                           f"--stall {self.stall_s:g}): lease released")
                return
            lease = request_lease(self.session, self.sub.instrument, self.sub.mission_id,
                                  self.sender, timeout_s=max(0.05, min(period, fence_at - sent)),
                                  sequencer=self._seq)
            if lease is not None and lease.granted:
                self._last_ok = sent
                next_renew = sent + period
            elif lease is not None:
                self._lose(f"the edge gave the lease to {lease.holder or 'nobody'}")
                return
            else:
                next_renew = time.monotonic() + 0.1 * self.lease_s

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5.0)


def journal_readings(session: zenoh.Session, sub: Submission, *,
                     timeout_s: float = 10.0) -> list[Reading]:
    """The mission's readings in the edge's journal, in request-index order, up to the first
    gap (readings 0..k-1 of the mission, checked against its request nonce)."""
    by_index: dict[int, Reading] = {}
    selector = journal_selector(sub.instrument, mission=sub.mission_id)
    for reply in session.get(selector, consolidation=zenoh.ConsolidationMode.NONE,
                             timeout=timeout_s):
        if reply.ok is None:
            continue
        try:
            msg = decode(reply.ok.payload.to_bytes(), Reading)
        except errors.ProtocolError:
            continue  # rejections (e.g. of another ground's stale requests) are no readings
        if not msg.sender.startswith(f"edge/{sub.instrument}"):
            continue
        index = request_index(msg.request_id, sub.mission_id, nonce=sub.nonce)
        if index is not None:
            by_index.setdefault(index, msg)  # type: ignore[arg-type]
    out: list[Reading] = []
    while len(out) in by_index:
        out.append(by_index[len(out)])
    return out


# --------------------------------------------------------------------------- the worker


@dataclass(frozen=True, kw_only=True)
class PoolConfig:
    """A pool worker (``ii ground --pool``).

    worker: its name (``ground/pool/<worker>`` is its sender, the edge's lease holder).
    log_dir: MCAP logs, ``<mission>.<worker>.mcap`` (None: no log).  summary_dir: summaries,
    ``<mission>.json`` (None: none).  state_dir: the replica of the fleet's records on disk.
    max_missions: missions at once.  spread_s, tick_s, stall_s: see :data:`SPREAD_S`,
    :data:`TICK_S`, :data:`STALL_S`.
    retry_s, reading_timeout_s, edge_wait_s, edge_sessions: as for ``ii ground``.  zenoh:
    session options.
    """

    worker: str = dataclasses.field(
        default_factory=lambda: f"{socket.gethostname().split('.')[0]}-{os.getpid()}")
    log_dir: Path | None = Path(LOG_DIR)
    summary_dir: Path | None = None
    state_dir: Path | None = None
    max_missions: int = 8
    spread_s: float = SPREAD_S
    tick_s: float = TICK_S
    stall_s: float = STALL_S
    retry_s: float = 2.0
    reading_timeout_s: float = 600.0
    edge_wait_s: float = EDGE_WAIT_S
    edge_sessions: int = 1
    zenoh: ZenohOptions = ZenohOptions(mode="client")
    prog: str = "ii ground --pool"

    def __post_init__(self) -> None:
        if not SENDER_PATTERN.fullmatch(self.worker) or len(self.worker) > 64:
            raise ValueError(f"--worker: {self.worker[:80]!r} is not a valid name")
        if self.max_missions < 1:
            raise ValueError(f"--max-missions must be >= 1, got {self.max_missions}")
        for name in ("spread_s", "tick_s", "stall_s", "retry_s", "reading_timeout_s"):
            if not getattr(self, name) > 0:  # named as the option of ii ground --pool
                raise ValueError(f"--{name[:-2].replace('_', '-')} must be > 0 s, got "
                                 f"{getattr(self, name):g}")

    @property
    def sender(self) -> str:
        return f"ground/pool/{self.worker}"


class _StateObserver:
    """Puts the mission's ``running`` state (reading count) at every reading; prints the first
    new reading after a takeover; keeps the time of the mission's last sign of work
    (:meth:`progress_at`, monotonic s: a step, a reading, a long-work notice, or its reading
    source waiting on the edge)."""

    def __init__(self, worker: PoolWorker, sub: Submission, takeover_at: int | None,
                 t_granted: float) -> None:
        self.worker, self.sub, self.takeover_at = worker, sub, takeover_at
        self.t_granted = t_granted
        self.n = 0
        self.beat = t_granted
        self.mission: _Mission | None = None

    def progress_at(self) -> float:
        src = None if self.mission is None else self.mission.source
        return max(self.beat, 0.0 if src is None else src.busy_at)

    def on_step(self, step: Any) -> None:
        self.beat = time.monotonic()

    def on_progress(self, n: int, text: str) -> None:
        self.beat = time.monotonic()

    def on_reading(self, n: int, measurement: Any) -> None:
        self.beat = time.monotonic()
        self.n = n
        if self.takeover_at is not None and n == self.takeover_at + 1:
            self.worker.say(f"{self.sub.mission_id}: first new reading after the takeover "
                            f"(reading {n}, {time.monotonic() - self.t_granted:.2f} s after "
                            "the lease was granted)")
        self.worker.put_state(self.sub, "running", n, takeover_at=self.takeover_at)


class PoolWorker:
    """One pool worker on an open Zenoh ``session`` (see the module docstring).

    ``observers``: for an embedding program, callables that make one more observer
    (:class:`ground.mission.loop.MissionObserver`) for each mission this worker runs, given its
    :class:`Submission` (called in the mission's thread; an observer that blocks stalls the
    mission, which the worker then leaves to another after ``stall_s``)."""

    def __init__(self, session: zenoh.Session, config: PoolConfig, *,
                 err: TextIO | None = None, out: TextIO | None = None,
                 observers: Sequence[Callable[[Submission], Any]] = ()) -> None:
        self.session = session
        self.config = config
        self.observers = tuple(observers)
        self.err = err or sys.stderr
        self.out = out or sys.stdout
        self.book = FleetBook(config.state_dir)
        self.running: dict[str, threading.Thread] = {}  # mission id -> its thread
        self._instruments: dict[str, str] = {}  # instrument -> mission run here
        self._eligible: dict[str, float] = {}
        self._next_try: dict[str, float] = {}
        self._lease_s: dict[str, float] = {}  # mission -> its edge's lease time (a refusal's)
        self._lock = threading.Lock()
        self._entities: list[Any] = []
        self._missions: dict[str, _Mission] = {}
        self.closing = False
        self.finished: list[str] = []

    def say(self, text: str) -> None:
        print(f"{self.config.prog}: {self.config.worker}: {text}", file=self.err, flush=True)

    def put_state(self, sub: Submission, state: str, readings: int, *,
                  converged: bool | None = None, takeover_at: int | None = None,
                  message: str = "") -> None:
        st = MissionState(mission_id=sub.mission_id, instrument=sub.instrument, state=state,
                          worker=self.config.worker, readings=int(readings),
                          updated=time.time(), converged=converged, takeover_at=takeover_at,
                          message=message[:500])
        key = keys(sub.instrument).fleet_state(sub.mission_id)
        payload = st.to_bytes()
        try:
            self.book.add(key, payload)
        except (OSError, ValueError) as exc:
            log.warning("state of %s not stored: %s", sub.mission_id, exc)
        try:
            self.session.put(key, payload)
        except Exception as exc:  # noqa: BLE001
            log.warning("state of %s not published: %s", sub.mission_id, exc)

    def start(self) -> None:
        s = self.session
        self._entities = [s.declare_subscriber(FLEET_ALL, self.book.on_sample),
                          s.declare_queryable(FLEET_ALL, self.book.on_query)]
        self._refresh(timeout_s=3.0)
        self.say(f"pool worker ready ({len(self.book.missions)} mission(s) known)")

    def close(self) -> None:
        """Stop: leave the running missions (their leases released at once, so another worker
        takes them over from the edge's journal), undeclare everything."""
        self.closing = True
        with self._lock:
            missions = list(self._missions.values())
            threads = list(self.running.values())
        for m in missions:
            if m.source is not None:
                m.source.close()
        for t in threads:
            t.join(10.0)
        for e in reversed(self._entities):
            try:
                e.undeclare()
            except Exception:  # noqa: BLE001
                pass
        self._entities = []

    def _jitter(self, mission: str) -> float:
        h = hashlib.sha256(f"{self.config.worker}/{mission}".encode()).digest()
        return self.config.tick_s * h[0] / 255.0

    def tick(self) -> None:
        """One look at the queue: ask for the lease of missions this worker could run."""
        now = time.monotonic()
        with self._lock:
            busy = set(self._instruments)
            load = len(self.running)
        for sub in self.book.waiting():
            if load >= self.config.max_missions:
                return
            mid = sub.mission_id
            if sub.instrument in busy or mid in self.running:
                continue
            since = self._eligible.setdefault(mid, now)
            if now - since < load * self.config.spread_s + self._jitter(mid):
                continue
            if now < self._next_try.get(mid, 0.0):
                continue
            if self.holder_heard(mid, now):
                continue
            asked_at = time.monotonic()
            lease = request_lease(self.session, sub.instrument, mid, self.config.sender)
            if lease is None or not lease.granted:
                # held by another: it cannot pass before its expiry (unless released, when
                # the mission's state turns terminal or a next mission waits), so ask again then
                wait = 2.0 if lease is None else max(self.config.tick_s, lease.ttl_s)
                if lease is not None:
                    self._lease_s[mid] = lease.lease_s
                if lease is not None and not lease.holder:
                    # free, yet refused (the mission ended, e.g. while this worker was cut
                    # off and its replica missed the end): ask the other replicas
                    self._refresh(keys(sub.instrument).fleet_state(mid))
                    wait = 2.0
                self._next_try[mid] = now + wait
                continue
            self._eligible.pop(mid, None)
            self._launch(sub, lease, asked_at)
            load += 1
            busy.add(sub.instrument)

    def holder_heard(self, mission: str, now: float) -> bool:
        """True while another worker's ``running`` state of ``mission`` came less than
        :data:`HEARD_FRACTION` of the edge's lease time ago (known from a refusal)."""
        lease_s = self._lease_s.get(mission)
        heard = self.book.running_heard(mission, other_than=self.config.worker)
        return (lease_s is not None and heard is not None
                and now - heard < HEARD_FRACTION * lease_s)

    def _launch(self, sub: Submission, lease: Lease, asked_at: float) -> None:
        t = threading.Thread(target=self._run, args=(sub, lease, asked_at), daemon=True,
                             name=f"pool-{sub.mission_id}")
        with self._lock:
            self.running[sub.mission_id] = t
            self._instruments[sub.instrument] = sub.mission_id
        t.start()

    def _run(self, sub: Submission, lease: Lease, asked_at: float) -> None:
        mid = sub.mission_id
        t_granted = time.monotonic()
        holder: LeaseHolder | None = None
        m: _Mission | None = None
        try:
            def lost(why: str) -> None:
                self.say(f"{mid}: {why}; leaving the mission to another worker")
                if m is not None and m.source is not None:
                    m.source.close()

            state = _StateObserver(self, sub, None, t_granted)
            holder = LeaseHolder(self.session, sub, self.config.sender, lease, lost,
                                 asked_at=asked_at, progress_at=state.progress_at,
                                 stall_s=self.config.stall_s)
            config = sub.mission_config()
            prior = [dataclasses.replace(reading_measurement(r), requested_x=r.target_x,
                                         requested_y=r.target_y)
                     for r in journal_readings(self.session, sub)]
            takeover_at = len(prior) if prior else None
            state.takeover_at = takeover_at
            if takeover_at is not None:
                self.say(f"{mid}: taking over at reading {takeover_at} (from the edge's "
                         f"journal, {time.monotonic() - t_granted:.2f} s after the grant)")
            else:
                self.say(f"{mid}: starting on {sub.instrument}")
            self.put_state(sub, "running", len(prior), takeover_at=takeover_at)
            c = self.config
            outputs = OutputConfig(
                summary=None if c.summary_dir is None else c.summary_dir / f"{mid}.json",
                progress=False, write_log=c.log_dir is not None,
                log_path=None if c.log_dir is None else c.log_dir / f"{mid}.{c.worker}.mcap",
                log_dir=c.log_dir or Path(LOG_DIR))
            runtime = GroundRuntimeConfig(
                instruments=(sub.instrument,), mission_id=mid, retry_s=c.retry_s,
                reading_timeout_s=c.reading_timeout_s, edge_wait_s=c.edge_wait_s,
                edge_sessions=c.edge_sessions, motion=sub.motion, zenoh=c.zenoh, prog=c.prog)
            m = _Mission(sub.instrument, config, outputs, runtime, mid,
                         _LinePrefixer(self.out, f"[{mid}] "),
                         _LinePrefixer(self.err, f"[{mid}] "), nonce=sub.nonce,
                         sender=c.sender, takeover=prior, fast_replay=True,
                         context={"pool_worker": c.worker, "takeover_at": takeover_at})
            state.mission = m
            with self._lock:
                self._missions[mid] = m
            _prepare(m, self.session)
            assert m.opened is not None
            if m.writer is not None and takeover_at is not None:
                m.writer.log_event("takeover", at_reading=takeover_at, worker=c.worker,
                                   instrument=sub.instrument)
            m.opened.observers.append(state)
            m.opened.observers.extend(make(sub) for make in self.observers)
            _run_one(m)
            if holder.lost or self.closing:
                return  # another worker holds (or will hold) the mission: not ours to end
            r = m.result
            n = 0 if r is None else int(r.n_measurements)
            ok = r is not None and m.error is None
            self.put_state(sub, "done" if ok else "failed", n,
                           converged=None if r is None else bool(r.converged),
                           takeover_at=takeover_at,
                           message="" if m.error is None else str(m.error)[:500])
            self.say(f"{mid}: {'done' if ok else 'failed'} after {n} readings"
                     + ("" if r is None else f" (converged: {bool(r.converged)})"))
        except Exception as exc:  # noqa: BLE001 - one mission's failure must not stop the pool
            log.exception("%s: mission failed", mid)
            if not self.closing and (holder is None or not holder.lost):
                self.put_state(sub, "failed", 0, message=str(exc)[:500])
            self.say(f"{mid}: failed: {exc}")
        finally:
            if holder is not None:
                holder.stop()
                if not holder.lost:
                    request_lease(self.session, sub.instrument, mid, self.config.sender,
                                  release=True)
            with self._lock:
                self._missions.pop(mid, None)
                self.running.pop(mid, None)
                self._instruments.pop(sub.instrument, None)
                self.finished.append(mid)

    def _refresh(self, selector: str = FLEET_ALL, *, timeout_s: float = 1.0) -> None:
        """Ask the other replicas for the records on ``selector`` (at start, and for records
        put while this worker was cut off, which reached no subscriber of it), waiting at most
        ``timeout_s`` s."""
        try:
            fetch_records(self.session, self.book, timeout_s=timeout_s, selector=selector)
        except Exception as exc:  # noqa: BLE001
            log.warning("fetching the fleet's records failed: %s", exc)

    def serve(self, stop: threading.Event) -> None:
        """Look at the queue every ``tick_s`` until ``stop`` is set; every :data:`RESYNC_S`
        ask the other replicas for every record."""
        resync_at = time.monotonic() + RESYNC_S
        while not stop.wait(self.config.tick_s):
            try:
                if time.monotonic() >= resync_at:
                    self._refresh()
                    resync_at = time.monotonic() + RESYNC_S
                self.tick()
            except Exception:  # noqa: BLE001
                log.exception("pool tick failed")


def submit_mission(session: zenoh.Session, sub: Submission, *,
                   wait_s: float = 10.0) -> int:
    """Put ``sub`` and wait (up to ``wait_s`` s) until pool workers hold it; returns how many
    answered for it (0: no worker stored it -- it is lost unless one starts and a submitter
    puts it again)."""
    key = keys(sub.instrument).fleet_mission(sub.mission_id)
    payload = sub.to_bytes()
    deadline = time.monotonic() + wait_s
    while True:
        session.put(key, payload)
        book = FleetBook()
        try:
            holders = fetch_records(session, book, timeout_s=1.0, selector=key)
        except Exception:  # noqa: BLE001
            holders = set()
        if holders and sub.mission_id in book.missions:
            time.sleep(0.3)  # the other workers' subscribers: count them too
            try:
                holders |= fetch_records(session, FleetBook(), timeout_s=1.0, selector=key)
            except Exception:  # noqa: BLE001
                pass
            return len(holders)
        if time.monotonic() >= deadline:
            return 0
        time.sleep(0.2)


def mission_rows(book: FleetBook) -> list[dict[str, Any]]:
    """One row per known mission: id, instrument, state, worker, readings, converged,
    submitted (Unix s), takeover_at; oldest first."""
    rows = []
    for mid, sub in sorted(book.missions.items(), key=lambda kv: (kv[1].submitted, kv[0])):
        st = book.states.get(mid)
        rows.append({
            "mission_id": mid, "instrument": sub.instrument,
            "state": "queued" if st is None else st.state,
            "worker": None if st is None else st.worker,
            "readings": 0 if st is None else st.readings,
            "converged": None if st is None else st.converged,
            "takeover_at": None if st is None else st.takeover_at,
            "submitted": sub.submitted,
        })
    return rows


def run_pool(config: PoolConfig) -> int:
    """``ii ground --pool``: serve submitted missions until SIGTERM/SIGINT; exit code."""
    import signal

    from protocol.session import config_from_options, zenoh_error_text

    try:
        cfg = config_from_options(config.zenoh)
    except Exception as exc:  # noqa: BLE001
        print(f"{config.prog}: {zenoh_error_text(exc)}", file=sys.stderr)
        return 2
    try:
        session = zenoh.open(cfg)
    except Exception as exc:  # noqa: BLE001
        print(f"{config.prog}: cannot open the zenoh session: {zenoh_error_text(exc)}",
              file=sys.stderr)
        return 1
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        stop.set()

    old = [signal.signal(s, on_signal) for s in (signal.SIGTERM, signal.SIGINT)]
    worker = PoolWorker(session, config)
    try:
        worker.start()
        worker.serve(stop)
    finally:
        for s, h in zip((signal.SIGTERM, signal.SIGINT), old, strict=True):
            signal.signal(s, h)
        worker.close()
        session.close()
    return 0


__all__ = [
    "FleetBook", "LeaseHolder", "MissionState", "PoolConfig", "PoolWorker", "STATES",
    "Submission", "fetch_records", "journal_readings", "mission_rows", "request_lease",
    "run_pool", "submit_mission",
]
