"""The edge process's Zenoh side: serves one arm's :class:`~edge.executor.Executor` over Zenoh.

Declared entities (keys from :mod:`protocol.keys`):

* subscriber on ``ii/<i>/cmd/*``: measure and mission commands go through one dispatcher thread
  (never blocking Zenoh's callback threads) from two bounded inboxes: the *mission* inbox, for
  mission commands and for commands of the current mission (the id of the last MissionStart),
  is always served first; every other command waits in the *other* inbox, so a flood from
  elsewhere cannot delay the mission (each inbox in arrival order, at most ``max_inbox``
  commands and ``max_inbox_bytes`` bytes each; a command arriving at a full inbox is dropped,
  logged and counted in :attr:`EdgeServer.dropped`); ``cmd/abort`` is handled at once
  in the callback, so an emergency stop does not wait behind a long batch;
* advanced publishers (congestion control BLOCK) on ``ii/<i>/data/reading`` and
  ``ii/<i>/data/rejection`` with a cache of
  ``cache_samples`` samples, sample-miss detection (periodic heartbeat) and publisher detection,
  so a ground :func:`zenoh.ext.declare_advanced_subscriber` with ``history`` and ``recovery``
  gets what was published while the link was down;
* publisher on ``ii/<i>/status``: a :class:`~protocol.messages.Status` every ``heartbeat``
  seconds and on every change;
* liveliness token ``ii/<i>/alive/edge``;
* queryable ``ii/<i>/query/lease``: a :class:`~protocol.messages.LeaseRequest` answered with a
  :class:`~protocol.messages.Lease` (see :mod:`edge.lease`; ``lease_s=None`` serves without
  a lease);
* queryable ``ii/<i>/query/journal``: replies with journaled answers (see :mod:`protocol.keys`;
  every reply has the same key, so query with ``consolidation=zenoh.ConsolidationMode.NONE``).

Redundant sessions (``extra_sessions``, ``ii edge --sessions N``): the edge may serve on several
open Zenoh sessions, each its own connection to the router (over a lossy link each TCP stream
has its own losses and its own retransmission timer, so a message stalls only while every
stream stalls on it).  Every reading and rejection is published on each session (an advanced
publisher per session, so the ground's recovery works per connection), statuses on the first
only (on the others each would be one more segment that can stall a stream); commands are
taken from each: a copy already received on another session (the same bytes: the ground stamps
every send of its own anew, so a ground's re-send is never a copy) is dropped before it is
logged or handled and counted in :attr:`EdgeServer.copies`.  The queryables (journal, lease),
the liveliness token and the ground's presence stay on the first session: a query is answered
once.  The ground must accept that many sessions as the edge's (``ii ground --edge-sessions
N``).

A command payload larger than :data:`~protocol.messages.MAX_MESSAGE_BYTES` is refused at once
(``oversize``), before it is logged, queued or decoded.

With a ``protocol_log`` (:class:`edge.protolog.ProtocolLog`) every command payload is logged as
received (before decoding; an oversized one as its size and SHA-256 only) and every message
published or replied as sent; an answer (a Reading, or a Rejection ending an accepted request:
:data:`edge.executor.ANSWER_REASONS`) is fsynced to the log before it is published.

:meth:`EdgeServer.close` undeclares everything and closes the sessions (a session left open
hangs interpreter exit).
"""

from __future__ import annotations

import collections
import hashlib
import logging
import threading
from collections.abc import Sequence

import msgpack
import zenoh
import zenoh.ext as zext

from edge.driver import Driver
from edge.executor import ANSWER_REASONS, Executor, Field
from edge.journal import Journal
from edge.lease import LEASE_S, LeaseKeeper
from edge.protolog import ProtocolLog
from protocol.errors import KeyExprError, ProtocolError
from protocol.keys import Keys, parse_journal_parameters
from protocol.kinematics import Kinematics
from protocol.messages import (
    MAX_MESSAGE_BYTES,
    LeaseRequest,
    Message,
    Reading,
    Reason,
    Rejection,
    Sequencer,
    Status,
    decode,
    encode,
)
from protocol.session import (
    MAX_SESSIONS,
    zenoh_config,  # noqa: F401 - re-exported for callers
)

log = logging.getLogger("edge.server")

COPY_WINDOW = 4096
"""With several sessions: digests of this many recent command payloads are kept to drop the
copies the other sessions deliver (a mission sends a few hundred commands)."""


class EdgeServer:
    """One edge: executor + journal + driver, served on an open Zenoh ``session``.

    ``heartbeat``: seconds between status messages; ``cache_samples``: samples kept by each
    advanced publisher for recovery (readings of the last missions); ``miss_heartbeat``: seconds
    between the publishers' sequence-number heartbeats (last-sample miss detection);
    ``max_inbox``, ``max_inbox_bytes``: bounds of each command inbox (count, bytes).
    ``extra_sessions``: further open sessions to serve on (redundant connections, see the
    module doc; at most :data:`MAX_SESSIONS` in all), closed by :meth:`close`.
    ``sporadic_heartbeat``: the data publishers' sequence-number heartbeat goes out every
    ``miss_heartbeat`` seconds only if a sample was published since the last one (False: every
    period, always; on a lossy link each heartbeat is one more segment that can stall a TCP
    stream).
    """

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        driver: Driver,
        journal: Journal,
        *,
        kinematics: Kinematics | None = None,
        field: Field = ((0.0, 20.0), (0.0, 30.0)),
        patches: Sequence[tuple[float, float, float]] = (),
        sender: str | None = None,
        heartbeat: float = 1.0,
        cache_samples: int = 10000,
        miss_heartbeat: float = 0.5,
        max_inbox: int = 10000,
        max_inbox_bytes: int = 64 << 20,
        protocol_log: ProtocolLog | None = None,
        lease_s: float | None = LEASE_S,
        extra_sessions: Sequence[zenoh.Session] = (),
        sporadic_heartbeat: bool = False,
    ) -> None:
        if 1 + len(extra_sessions) > MAX_SESSIONS:
            raise ValueError(f"sessions: at most {MAX_SESSIONS}, got {1 + len(extra_sessions)}")
        self.session = session
        self.sessions: tuple[zenoh.Session, ...] = (session, *extra_sessions)
        """Every session served on, the first one (``session``) first."""
        self.copies = 0
        """Command copies dropped: received already on another session."""
        self._seen: collections.OrderedDict[bytes, None] = collections.OrderedDict()
        self._seen_lock = threading.Lock()
        self.protocol_log = protocol_log
        self.keys = keys
        self.heartbeat = float(heartbeat)
        self.cache_samples = int(cache_samples)
        self.miss_heartbeat = float(miss_heartbeat)
        self.sporadic_heartbeat = bool(sporadic_heartbeat)
        self.sequencer = Sequencer(sender or f"edge/{keys.instrument}")
        self.executor = Executor(
            driver,
            journal,
            publish=self._publish,
            kinematics=kinematics,
            field=field,
            patches=patches,
            sequencer=self.sequencer,
            lease=None if lease_s is None else LeaseKeeper(journal, lease_s=lease_s),
        )
        self.max_inbox = int(max_inbox)
        self.max_inbox_bytes = int(max_inbox_bytes)
        self._inbox_cv = threading.Condition()
        self._mission_inbox: collections.deque[tuple[str, bytes]] = collections.deque()
        self._other_inbox: collections.deque[tuple[str, bytes]] = collections.deque()
        self._inbox_bytes = {id(self._mission_inbox): 0, id(self._other_inbox): 0}
        self.dropped = 0
        """Commands dropped because their inbox was full."""
        self.oversize = 0
        """Oversized command payloads refused."""
        self._stop = threading.Event()
        self._closed = False
        self._lock = threading.Lock()
        self._entities: list = []
        self._threads: list[threading.Thread] = []
        self._pub_reading = self._pub_rejection = self._pub_status = None
        self._subscriber = None
        self._subscribers: list = []
        self._mirrors: list[tuple] = []  # per session: (reading, rejection[, status: the first])
        self.ground_alive = False
        """True while a ground's liveliness token for this instrument is seen."""

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        """Declare publishers, token and queryable, start the executor, then subscribe."""
        k = self.keys
        cache = zext.CacheConfig(max_samples=self.cache_samples)
        miss = (zext.MissDetectionConfig(sporadic_heartbeat=self.miss_heartbeat)
                if self.sporadic_heartbeat else
                zext.MissDetectionConfig(heartbeat=self.miss_heartbeat))
        block = zenoh.CongestionControl.BLOCK  # answers are never dropped for congestion

        def advanced(session: zenoh.Session, key: str) -> object:
            return zext.declare_advanced_publisher(
                session,
                key,
                congestion_control=block,
                cache=cache,
                sample_miss_detection=miss,
                publisher_detection=True,
            )

        for i, session in enumerate(self.sessions):
            self._mirrors.append((advanced(session, k.data_reading),
                                  advanced(session, k.data_rejection),
                                  *([session.declare_publisher(k.status)] if i == 0 else [])))
        self._pub_reading, self._pub_rejection, self._pub_status = self._mirrors[0]
        self._queryable = self.session.declare_queryable(k.query_journal, self._on_query)
        self._lease_queryable = self.session.declare_queryable(k.query_lease,
                                                               self._on_lease_query)
        # presence of the ground (its liveliness token): logged when it comes and goes
        self._ground_presence = self.session.liveliness().declare_subscriber(
            k.alive_ground, self._on_ground_alive, history=True
        )
        self._entities = [
            *(pub for pubs in self._mirrors for pub in pubs),
            self._queryable,
            self._lease_queryable,
            self._ground_presence,
        ]
        self.executor.start()
        for target, name in ((self._dispatch, "edge-dispatch"), (self._beat, "edge-heartbeat")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        self._subscribers = [session.declare_subscriber(k.cmd_all, self._on_command)
                             for session in self.sessions]
        self._subscriber = self._subscribers[0]
        # the liveliness token last: a ground that sees the edge alive can command it (the
        # router has the subscriber's declaration before the token's, on the same session);
        # before, a command sent at the first sight of the token could reach no subscriber
        self._token = self.session.liveliness().declare_token(k.alive_edge)
        self._entities.append(self._token)
        log.info("edge serving %s (journal %s)", k.base, self.executor.journal.path)

    def close(self) -> None:
        """Stop serving: unsubscribe, finish the request in progress, undeclare all, close."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        for sub in self._subscribers:
            self._undeclare(sub)
        self._stop.set()
        with self._inbox_cv:
            self._inbox_cv.notify_all()
        for t in self._threads:
            t.join(5.0)
        self.executor.stop()
        with self._lock:
            entities, self._entities = self._entities, []
            self._pub_reading = self._pub_rejection = self._pub_status = None
            self._mirrors = []
        for e in reversed(entities):
            self._undeclare(e)
        for session in self.sessions:
            try:
                session.close()
            except Exception:  # noqa: BLE001 - closing must not raise
                log.exception("closing the zenoh session failed")
        if len(self.sessions) > 1:
            log.info("edge %s: %d command copies dropped (received on another of its %d "
                     "sessions first)", self.keys.base, self.copies, len(self.sessions))
        log.info("edge %s closed", self.keys.base)

    def _on_ground_alive(self, sample: zenoh.Sample) -> None:
        online = sample.kind == zenoh.SampleKind.PUT
        self.ground_alive = online
        if online:
            log.info("ground online (%s)", sample.key_expr)
        else:
            log.warning("ground offline (%s)", sample.key_expr)

    @staticmethod
    def _undeclare(entity: object) -> None:
        try:
            entity.undeclare()  # type: ignore[attr-defined]
        except Exception:  # noqa: BLE001 - best effort at shutdown
            log.debug("undeclare failed", exc_info=True)

    # ------------------------------------------------------------------ traffic

    def _publish(self, msg: Message) -> None:
        with self._lock:
            if isinstance(msg, Reading):
                which = 0
            elif isinstance(msg, Rejection):
                which = 1
            elif isinstance(msg, Status):
                which = 2
            else:
                raise TypeError(f"edge does not publish {msg.KIND}")
            if not self._mirrors:
                log.debug("not publishing %s: server closed", msg.KIND)
                return
            # statuses on the first session only: on the others each would be one more
            # segment that can stall the stream the next reading takes
            mirrors = self._mirrors if which < 2 else self._mirrors[:1]
            pubs = [mirror[which] for mirror in mirrors]
            data = encode(msg)
            if self.protocol_log is not None:  # logged (and synced) before the ground can see it
                self.protocol_log.log("sent", str(pubs[0].key_expr), data, sync=_is_answer(msg))
            for pub in pubs:  # one message, sent on every session (one log record)
                pub.put(data)

    def _copy(self, payload: bytes) -> bool:
        """With several sessions: True for a command payload received already on another
        session (counted in :attr:`copies`); False for a new one (remembered)."""
        digest = hashlib.blake2b(payload, digest_size=16).digest()
        with self._seen_lock:
            if digest in self._seen:
                self.copies += 1
                return True
            self._seen[digest] = None
            if len(self._seen) > COPY_WINDOW:
                self._seen.popitem(last=False)
        return False

    def _on_command(self, sample: zenoh.Sample) -> None:
        if len(self.sessions) > 1 and self._copy(sample.payload.to_bytes()):
            return
        key = str(sample.key_expr)
        channel = key.rsplit("/", 1)[-1] if key.startswith(self.keys.base + "/cmd/") else key
        size = len(sample.payload)
        if size > MAX_MESSAGE_BYTES:  # before logging, queueing or decoding anything
            self._refuse_oversize(key, sample.payload.to_bytes())
            return
        payload = sample.payload.to_bytes()
        if self.protocol_log is not None:
            self.protocol_log.log("received", key, payload)
        if channel == "abort":
            self.executor.handle("abort", payload)
            return
        current = self.executor.mission
        urgent = channel == "mission" or (bool(current) and _mission_of(payload) == current)
        inbox = self._mission_inbox if urgent else self._other_inbox
        with self._inbox_cv:
            held = self._inbox_bytes[id(inbox)]
            full = len(inbox) >= self.max_inbox or held + size > self.max_inbox_bytes
            if full:
                self.dropped += 1
            else:
                inbox.append((channel, payload))
                self._inbox_bytes[id(inbox)] = held + size
                self._inbox_cv.notify()
        if full:
            log.error("command inbox (%s) full: dropping a %d-byte command on %s",
                      "mission" if urgent else "other", size, key)

    def _refuse_oversize(self, key: str, payload: bytes) -> None:
        self.oversize += 1
        digest = hashlib.sha256(payload).hexdigest()
        if self.protocol_log is not None:
            self.protocol_log.log_oversize(key, len(payload), digest)
        self.executor.reject(
            "", Reason.OVERSIZE,
            f"payload: {len(payload)} bytes exceed {MAX_MESSAGE_BYTES} (sha256 {digest[:16]}...)",
        )

    def _dispatch(self) -> None:
        while True:
            with self._inbox_cv:
                while not (self._mission_inbox or self._other_inbox or self._stop.is_set()):
                    self._inbox_cv.wait(0.5)
                if self._stop.is_set():
                    return
                inbox = self._mission_inbox or self._other_inbox
                item = inbox.popleft()
                self._inbox_bytes[id(inbox)] -= len(item[1])
            self.executor.handle(*item)

    def _beat(self) -> None:
        while not self._stop.wait(self.heartbeat):
            self.executor.publish_status()

    def _on_query(self, query: zenoh.Query) -> None:
        with query:  # a query must be dropped, or the caller waits its whole timeout
            try:
                ids, mission = parse_journal_parameters(str(query.parameters))
            except KeyExprError as exc:
                query.reply_err(str(exc).encode())
                return
            for msg in self.executor.journal_answers(ids, mission):
                data = encode(msg)
                query.reply(self.keys.query_journal, data)
                if self.protocol_log is not None:
                    self.protocol_log.log("sent", self.keys.query_journal, data)


    def _on_lease_query(self, query: zenoh.Query) -> None:
        """A :class:`LeaseRequest` (the query's payload) answered with a :class:`Lease`."""
        with query:
            lease = self.executor.lease
            payload = b"" if query.payload is None else query.payload.to_bytes()
            if self.protocol_log is not None:
                self.protocol_log.log("received", self.keys.query_lease,
                                      payload[:MAX_MESSAGE_BYTES])
            try:
                req = decode(payload, LeaseRequest)
            except ProtocolError as exc:
                query.reply_err(f"lease request: {exc}"[:2000].encode())
                return
            if lease is None:
                query.reply_err(b"lease request: this edge runs without a lease (--lease 0)")
                return
            data = encode(self.sequencer.stamp(lease.request(req)))  # type: ignore[arg-type]
            query.reply(self.keys.query_lease, data)
            if self.protocol_log is not None:
                self.protocol_log.log("sent", self.keys.query_lease, data)


def _is_answer(msg: Message) -> bool:
    """True for a message that answers a request for good (fsynced to the protocol log)."""
    if isinstance(msg, Reading):
        return not msg.replay
    return isinstance(msg, Rejection) and not msg.replay and msg.reason in ANSWER_REASONS


def _mission_of(payload: bytes) -> str | None:
    """Best-effort ``mission`` of a command payload (None if unreadable), to pick its inbox."""
    try:
        wire = msgpack.unpackb(payload, raw=False)
    except Exception:  # noqa: BLE001 - malformed: decoded (and rejected) later
        return None
    mission = wire.get("mission") if isinstance(wire, dict) else None
    return mission if isinstance(mission, str) else None
