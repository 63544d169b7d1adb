"""The ground's Zenoh runtime: a :class:`~ground.mission.sources.ReadingSource` that asks an edge.

:class:`ZenohReadingSource` takes readings from the edge of one instrument over an open Zenoh
session (several sources may share one session: a fleet, one ground serving several
instruments, each on its own keys ``ii/<instrument>/...``).

Exactly-once, end to end:

* the request id of reading ``index`` (0-based, counting prior readings) of mission ``m`` is
  :func:`protocol.keys.request_id` ``(m, index, nonce=...)`` -- deterministic for the mission's
  request nonce (:attr:`ZenohReadingSource.nonce`, kept in the mission log), so a restarted
  ground re-asks the same id, and unguessable without it, so nobody can pre-send an id the
  ground will use;
* the ground publishes a :class:`~protocol.messages.MeasureRequest` and, until it has the
  reading, re-publishes it **with the same id** (every :attr:`retry_s`, backing off, and at once
  when the edge's liveliness token comes back or a transport reopens) and asks the edge's
  journal queryable for it; the edge executes an id at most once and answers duplicates from
  its journal;
* readings arrive through an advanced subscriber (history with late-publisher detection, and
  heartbeat recovery) so readings published while the link was down are recovered, and through
  journal-query replies; a reading is accepted once: the first answer for the pending id whose
  target matches the request; later copies (replays, recovered samples, query replies) are
  counted in :attr:`LinkStats.duplicates` and ignored;
* readings that arrive before they are asked for (a resumed ground receives the edge's cached
  readings of its mission) are kept and used without a new request -- only for the next
  :data:`EARLY_WINDOW` ids of the mission (so the "early" set is bounded); a reading for an id
  this ground never issued is dropped and counted (:attr:`LinkStats.unissued`);
* if the edge's journal holds the pending id's reading for another target (the edge answers the
  request with ``duplicate_conflict``; e.g. a ground restarted with different code chose
  another point), the journaled reading is used: it was taken once for this id and is counted
  once, at the point where it was taken.

Contingent plans (:meth:`ZenohReadingSource.walk_plan`, issue 13): the ground sends the edge a
:class:`~protocol.messages.Plan` (a tree of the next readings for each outcome class; node
``key`` -> request id :meth:`ZenohReadingSource.plan_request_id`, one id per key for the whole
mission) and receives the readings the edge takes while walking it, by the same paths as a
plain request's (advanced subscriber, journal-query replies: after an outage several arrive at
once).  A plan is re-sent with the same version until its readings come (the edge ignores a
duplicate of its accepted plan); a ``stale_plan`` answer (a resumed ground whose versions
restart below the edge's) moves this ground's versions above the edge's accepted one.  Each
node's reading is accepted once, for its node's point; copies are counted as duplicates.
:meth:`ZenohReadingSource.offer_plan` sends a plan without waiting for its readings (one the
mission made while working through readings that came together), when the edge has left the
tree it was last sent.

Presence: the ground declares the liveliness token ``ii/<i>/alive/ground`` and follows
``ii/<i>/alive/edge`` (history on), so it sees the edge come and go (events go to the log).

Whose data: the edge is the Zenoh session (its ZenohId) that holds the liveliness token of the
edge's advanced reading publisher, ``ii/<i>/data/reading/@adv/pub/<zid>/...``.  A sample is
taken only if Zenoh's source info names that session, a journal reply only if its replier is
that session, and only on the exact keys ``ii/<i>/data/reading``, ``.../data/rejection`` and
``.../query/journal``; a message's own ``sender`` field is never trusted.  While more
sessions claim the edge's keys than ``edge_sessions`` (1 by default; an edge serving on
redundant sessions, ``ii edge --sessions N``, holds N), nothing is taken (and a warning says
so); up to ``edge_sessions`` claimants are each taken as the edge's (their copies of a message
are duplicates, counted and ignored).  Messages from any
other session are dropped before decoding and counted (:attr:`LinkStats.not_from_edge`).  On an
unauthenticated Zenoh (the loopback default) this stops other local processes that merely put
on the edge's keys; one that copies the edge's source info into its own samples is stopped only
by a router's access control (``deploy/``: only the instrument's edge may put on its keys).

Hostile or malformed messages on the data keys (garbage, wrong version, wrong kind, a reading
for another target, replayed ids) are rejected, logged (warnings rate-limited) and counted;
serving goes on.  The edge's refusals that are retried (queue full, emergency stop latched,
``storage_error``: its journal could not be written) are reported through ``notice`` (``ii
ground`` prints them) with the edge's own message, once per request and reason.

Times in seconds, lengths in cm.  :meth:`ZenohReadingSource.close` undeclares everything it
declared (the caller closes the session: a session left open hangs interpreter exit).
"""

from __future__ import annotations

import hashlib
import logging
import math
import re
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import zenoh
import zenoh.ext as zext

from ground.mission.sources import Measurement
from ground.science.plan import PlanTree
from protocol import errors
from protocol.keys import (
    Keys,
    journal_selector,
    keys,
    new_request_nonce,
    request_id,
    request_index,
)
from protocol.messages import (
    MeasureRequest,
    MissionStart,
    MissionStop,
    Motion,
    Plan,
    PlanPolicy,
    Reading,
    Reason,
    Rejection,
    Sequencer,
    Status,
    decode,
    encode,
)
from protocol.plans import expand, next_node, walk
from protocol.session import MAX_SESSIONS

log = logging.getLogger("ground.remote.runtime")

ProtocolLog = Callable[[str, str, str, bytes], None]
"""``protocol_log(side, direction, key, payload)``: e.g. ``MissionLogWriter.log_protocol``."""
EventLog = Callable[..., None]
"""``event_log(kind, **data)``: e.g. ``MissionLogWriter.log_event``."""
Notice = Callable[[str], None]
"""``notice(text)``: one line for the operator (``ii ground`` prints it on stderr)."""

IGNORED_REASONS = frozenset({Reason.MALFORMED, Reason.BAD_VERSION, Reason.OVERSIZE,
                             Reason.UNEXPECTED_KIND})
"""Rejections of a *payload* the ground never sends: they cannot be about its own requests."""
TRANSIENT_REASONS = frozenset({Reason.QUEUE_FULL, Reason.STOPPED, Reason.STORAGE_ERROR})
"""Rejections after which the same request is retried later (the edge's own message is passed
to ``notice``: e.g. its journal's disk is full)."""
HARDWARE_REASONS = frozenset({Reason.BRICK_TIMEOUT, Reason.BRICK_DISCONNECTED,
                              Reason.MOTOR_STALLED, Reason.LOW_BATTERY})
"""Hardware faults the edge reports while it keeps the request and runs it again once the arm
is back: the ground logs them (and the mission log keeps them) and waits for the reading."""
UNCONFIRMED_LIMIT = 3
"""Attempts of one request answered by final rejections unconfirmed by the edge journal, after
which the request is given up."""
EARLY_WINDOW = 8
"""Readings that arrive before they are asked for are kept only for the next this-many request
ids of the mission (a resumed ground gets the one it was waiting for); so at most this many."""
MAX_PLAN_READINGS = 4096
"""Most plan-node readings kept by one source (those of nodes not issued yet included: a resumed
ground receives the edge's readings of the plan it re-issues)."""
PLAN_GAP_RTT = 0.5
"""A new plan version waits for this many smoothed round trips after the last one went out, or
for the next reading, whichever comes first (at once when the edge's walk has left the tree
sent, as far as the ground knows, or the edge asks): on a long link a plan per reading (7 KB at
63 nodes) outruns a young TCP window and queues in front of the readings; the edge walks the
plan it has meanwhile.  (Measured as such; holding the version back also when readings are
ready, a stricter throttle, was not tried.)"""
WARN_EVERY = 1000
"""Repeated warnings of one kind (dropped messages) are logged at the 1st, 2nd, ... 10th, then
every this-many-th occurrence."""


def reading_measurement(answer: Reading, **extras: Any) -> Measurement:
    """The :class:`Measurement` of an edge's reading: value at the reached point (cm), with the
    request id, target (cm), joints and motors (deg), move time (s), read time (Unix s) and the
    edge's sender and seq in its extras, plus ``extras`` (e.g. attempts, latency_s)."""
    return Measurement(
        value=answer.value, x=answer.x, y=answer.y,
        extras={
            "request_id": answer.request_id,
            "target_x": answer.target_x,
            "target_y": answer.target_y,
            "joints": list(answer.joints),
            "motors": list(answer.motors),
            "move_time": answer.move_time,
            "t_read": answer.t_read,
            "edge_sender": answer.sender,
            "edge_seq": answer.seq,
            **({"edge_plan_version": answer.plan_version} if answer.plan_version else {}),
            **extras,
        },
    )


class LinkError(RuntimeError):
    """The edge refused a request for good, or no reading came within the timeout."""


class ReadingRejected(LinkError):
    """The edge answered a request with a final rejection (``reason``, ``request_id``)."""

    def __init__(self, rejection: Rejection) -> None:
        self.rejection = rejection
        self.reason = rejection.reason
        self.request_id = rejection.request_id
        super().__init__(f"edge rejected request {rejection.request_id}: "
                         f"{rejection.reason.value} ({rejection.message})")


class ReadingTimeout(LinkError, TimeoutError):
    """No reading for a request within ``timeout_s``."""


@dataclass
class LinkStats:
    """Counters of one source (all plain ints/floats; ``latencies_s`` per reading, s:
    from the first send of its request or plan to the mission's taking it; ``delivery_s`` per
    reading, s: from the edge's stamp on it (``Reading.time``, when it was published) to its
    first copy's arrival here -- the link's delivery time when both hosts' clocks agree, as in
    ``ii bench link``, where they are one clock)."""

    readings: int = 0
    requests_sent: int = 0  # MeasureRequest publications, retries included
    retries: int = 0  # re-publications of a request already sent
    journal_queries: int = 0
    catch_ups: int = 0  # of them, the catch-up queries at start
    early: int = 0  # readings used without a request (received before they were asked for)
    via_query: int = 0  # readings accepted from a journal-query reply
    duplicates: int = 0  # copies of readings already accepted (replays, recovery, replies)
    foreign: int = 0  # readings/rejections of other missions
    rejected: int = 0  # data messages refused as malformed or inconsistent
    not_from_edge: int = 0  # data messages from a session that is not the edge's: dropped
    unissued: int = 0  # readings/rejections for ids of this mission never issued: dropped
    early_peak: int = 0  # most readings held at once before they were asked for
    deferred: int = 0  # retried refusals by the edge (queue full, stopped, storage error)
    misses: int = 0  # samples the advanced subscriber reported as missed
    target_mismatch: int = 0  # journaled readings used although taken for another target
    edge_online: int = 0  # edge liveliness token appeared
    edge_offline: int = 0  # edge liveliness token disappeared
    ping_s: float | None = None  # round trip at start (answered catch-up, or MissionStart), s
    plans_sent: int = 0  # Plan publications, re-sends included
    plan_readings: int = 0  # readings of plan nodes accepted
    plan_batches: int = 0  # walks handed to the mission (one per plan version told)
    plan_batch_max: int = 0  # most readings handed over at once
    plan_depth_max: int = 0  # deepest plan tree sent (levels)
    stale_plans: int = 0  # stale_plan answers to this ground's plans
    latencies_s: list[float] = field(default_factory=list)
    delivery_s: list[float] = field(default_factory=list)

    def round_trips_per_reading(self) -> float:
        """Request publications plus retry journal queries per reading (1.0 on a perfect
        link; the catch-up query at start is not counted)."""
        extra = self.journal_queries - self.catch_ups
        return (self.requests_sent + self.plans_sent + max(0, extra)) / max(1, self.readings)

    def to_dict(self) -> dict[str, Any]:
        d = {k: v for k, v in self.__dict__.items() if k not in ("latencies_s", "delivery_s")}
        d["latencies_s"] = list(self.latencies_s)
        d["delivery_s"] = list(self.delivery_s)
        d["round_trips_per_reading"] = self.round_trips_per_reading()
        return d


class ZenohReadingSource:
    """A :class:`~ground.mission.sources.ReadingSource` over Zenoh for one instrument and mission.

    ``session``: an open Zenoh session (not closed here).  ``instrument``: edge name in the keys.
    ``mission_id``: id in every request and reading.  ``start_index``: readings already taken
    (the mission loop's ``prior_readings``; the first new request has this index).
    ``retry_s``: first re-send interval (s); later ones back off by ``backoff`` up to
    ``max_retry_s``, but never below ``rtt_factor`` x the smoothed answer latency.
    ``timeout_s``: give up on one reading after this long (None: wait forever).
    ``edge_wait_s``: :meth:`start` waits this long for the edge's liveliness token, then raises
    :class:`LinkError` naming the instrument (0: no wait, requests are retried until answered).
    ``motion``: how the arm moves (``home`` as in the paper, or ``direct``).
    ``nonce``: the mission's request nonce (:func:`protocol.keys.new_request_nonce`; None:
    a new one -- a resumed mission must pass the one it started with, see :attr:`nonce`; ``""``:
    legacy predictable ids, for missions logged before ids had a nonce).
    ``protocol_log``/``event_log``: optional hooks (the mission log's ``log_protocol`` and
    ``log_event``); their exceptions are swallowed (the log may already be closed).
    ``notice``: optional hook for operator lines (the edge's retried refusals, with its reason).
    ``edge_sessions``: how many Zenoh sessions claiming the edge's keys are taken as the
    edge's (1: one, as an edge serves by default; N for ``ii edge --sessions N``: up to N
    sessions, each a connection of the same edge -- a further process holding the edge's keys
    is then taken too unless the router's access control stops it, see the module doc).
    """

    def __init__(
        self,
        session: zenoh.Session,
        instrument: str,
        mission_id: str,
        *,
        start_index: int = 0,
        retry_s: float = 2.0,
        max_retry_s: float = 8.0,
        backoff: float = 1.5,
        rtt_factor: float = 3.0,
        timeout_s: float | None = 600.0,
        edge_wait_s: float = 30.0,
        motion: Motion | str = Motion.HOME,
        sender: str | None = None,
        nonce: str | None = None,
        protocol_log: ProtocolLog | None = None,
        event_log: EventLog | None = None,
        notice: Notice | None = None,
        edge_sessions: int = 1,
    ) -> None:
        if isinstance(edge_sessions, bool) or not isinstance(edge_sessions, int) or not (
                1 <= edge_sessions <= MAX_SESSIONS):
            raise ValueError(f"edge_sessions: must be a whole number within [1, "
                             f"{MAX_SESSIONS}], got {edge_sessions!r}")
        nonce = new_request_nonce() if nonce is None else nonce
        request_id(mission_id, start_index, nonce=nonce)  # validates all three
        for name, v in (("retry_s", retry_s), ("max_retry_s", max_retry_s)):
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name}: must be > 0 s, got {v}")
        if timeout_s is not None and not timeout_s > 0:
            raise ValueError(f"timeout_s: must be > 0 s or None, got {timeout_s}")
        self.session = session
        self.keys: Keys = keys(instrument)
        self.instrument = self.keys.instrument
        self.mission_id = mission_id
        self.nonce = nonce
        """The request nonce of the mission (store it with the mission to resume it)."""
        self.index = int(start_index)
        self.retry_s = float(retry_s)
        self.max_retry_s = float(max_retry_s)
        self.backoff = float(backoff)
        self.rtt_factor = float(rtt_factor)
        self.timeout_s = timeout_s
        self.edge_wait_s = float(edge_wait_s)
        self.motion = Motion(motion)
        self.sequencer = Sequencer(sender or f"ground/{self.instrument}")
        self.protocol_log = protocol_log
        self.event_log = event_log
        self.notice = notice
        self.stats = LinkStats()
        self.edge_sessions = edge_sessions
        self.srtt: float | None = None
        """Smoothed latency request -> reading (from the first send, capped at ``max_retry_s``)
        or the catch-up query's round trip, s (None until measured)."""
        self.edge_alive = False
        self.last_status: Status | None = None
        self.busy_at = time.monotonic()
        """When this source last waited on the edge for its caller (monotonic s): a mission
        thread blocked here is waiting, not stalled (:data:`ground.remote.pool.STALL_S`)."""
        self._cv = threading.Condition()
        self._pending: tuple[str, float, float] | None = None
        self._answer: Reading | Rejection | None = None
        self._early: dict[str, Reading] = {}  # ids index .. index + EARLY_WINDOW - 1
        self._consumed: set[str] = set()
        self._edge_tokens: dict[str, str] = {}  # edge-publisher token key -> its ZenohId
        self._warned: Counter[str] = Counter()
        self._refusals: list[tuple[str, str]] = []  # (reason, message) of the pending request
        self._kick = False  # resend now (edge or transport came back)
        self._confirm = False  # query the journal now (a rejection to confirm)
        self._unconfirmed = 0  # attempts answered by an unconfirmed final rejection
        self._unconfirmed_attempt = 0
        self._attempt = 0  # attempts (sends) of the pending request so far
        self._entities: list[Any] = []
        self._pubs: dict[str, Any] = {}
        self._querier: Any = None
        self._closed = False
        self._started = False
        # contingent plans: issued node ids -> key, readings received by node id, when each id
        # was first sent (monotonic s), ids told to the mission, the plan last sent
        self._plan_ids: dict[str, int] = {}
        self._plan_points: dict[str, tuple[float, float]] = {}
        self._plan_got: dict[str, Reading] = {}
        self._plan_sent_at: dict[str, float] = {}
        self._plan_told: set[str] = set()
        self._plan_offset = 0  # wire version = tree version + offset (see stale_plan)
        self._plan_failure: Rejection | None = None
        self._plan_resend = False
        self._told_values: dict[str, float] = {}  # values of plan nodes told to the mission
        self._seen_read = 0
        self._plan_walking: set[str] = set()  # ids of the plan being walked and its nodes
        self._plan_due = 0.0  # monotonic s before which a new plan version waits (PLAN_GAP_RTT)
        # nodes and policy of the plan last sent
        self._plan_last: tuple[tuple[Any, ...], Any] | None = None
        # policy reading id -> its plan's nodes and policy (the walk that chose it)
        self._policy_plans: dict[str, tuple[tuple[Any, ...], PlanPolicy]] = {}
        self._start_sent: float | None = None  # monotonic s of the timed MissionStart
        self._plan_offered: tuple[int, str] | None = None  # (version, digest) offer_plan sent

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> ZenohReadingSource:
        """Declare publishers, subscribers, token and listeners; wait for the edge (up to
        ``edge_wait_s``; :class:`LinkError` if it does not appear).  Returns self."""
        if self._started:
            return self
        k = self.keys
        s = self.session
        # who the edge is: the session holding the edge's reading-publisher token (first, so
        # that it is known before the first reading arrives)
        edge_pubs = f"{k.data_reading}/@adv/pub/**"
        try:
            for reply in s.liveliness().get(edge_pubs, timeout=2.0):
                if reply.ok is not None:
                    self._on_edge_publisher(reply.ok)
        except Exception as exc:  # noqa: BLE001 - the subscriber below catches up
            log.debug("%s: edge publisher query failed: %s", self.instrument, exc)
        publishers = s.liveliness().declare_subscriber(edge_pubs, self._on_edge_publisher,
                                                       history=True)
        self._pubs = {
            k.cmd_measure: s.declare_publisher(k.cmd_measure),
            k.cmd_mission: s.declare_publisher(k.cmd_mission),
        }
        # History without max_samples: the edge's whole cache is fetched when the edge's
        # publisher is (re)detected -- a small history would turn a recoverable gap into a
        # reported miss.  Heartbeat recovery pairs with the edge's miss-detection heartbeat.
        history = zext.HistoryConfig(detect_late_publishers=True)
        recovery = zext.RecoveryConfig(heartbeat=True)
        subs = []
        for key in (k.data_reading, k.data_rejection):
            sub = zext.declare_advanced_subscriber(
                s, key, self._on_sample, history=history, recovery=recovery,
            )
            subs.append(sub)
            subs.append(sub.sample_miss_listener(self._on_miss))
        self._querier = s.declare_querier(k.query_journal,
                                          consolidation=zenoh.ConsolidationMode.NONE)
        subs.append(self._querier)
        status = s.declare_subscriber(k.status, self._on_status)
        token = s.liveliness().declare_token(k.alive_ground)
        alive = s.liveliness().declare_subscriber(k.alive_edge, self._on_alive, history=True)
        transport = s.info.declare_transport_events_listener(self._on_transport)
        self._entities = [publishers, *self._pubs.values(), *subs, status, token, alive,
                          transport]
        self._started = True
        seen = self.wait_edge(self.edge_wait_s)
        if not seen and self.edge_wait_s > 0:
            raise LinkError(f"no edge of instrument {self.instrument!r} appeared within "
                            f"{self.edge_wait_s:g} s (--edge-wait); is `ii edge --instrument "
                            f"{self.instrument}` running, on the same router?")
        if seen:  # (--edge-wait 0 does not wait: requests are retried until answered)
            self.catch_up()
        return self

    def catch_up(self, timeout_s: float = 20.0) -> int:
        """Ask the edge's journal for every answer of this mission (a resumed mission gets the
        readings it will re-ask for) and time the query: the round trip ground -> edge ->
        ground seeds :attr:`srtt` (s) and is kept in :attr:`LinkStats.ping_s`.  Returns the
        number of replies."""
        selector = journal_selector(self.instrument, mission=self.mission_id)
        t0 = time.monotonic()
        n = 0
        try:
            replies = self.session.get(selector, consolidation=zenoh.ConsolidationMode.NONE,
                                       timeout=timeout_s)
            for reply in replies:
                n += 1
                self._on_reply(reply)
        except Exception as exc:  # noqa: BLE001
            log.warning("%s: journal catch-up failed: %s", self.instrument, exc)
            return n
        rtt = time.monotonic() - t0
        self.stats.journal_queries += 1
        self.stats.catch_ups += 1
        # Only an answered query timed a round trip: one that returned no reply may never have
        # reached the edge (at 5 s one way it returned in 1 ms: the router did not know the
        # edge's queryable yet), and its time would seed the estimate of a link without delay.
        if n and rtt < timeout_s * 0.9:
            self._seed_round_trip(rtt)
        log.info("%s: journal catch-up: %d answer(s) in %.3f s", self.instrument, n, rtt)
        return n

    def _seed_round_trip(self, rtt_s: float) -> None:
        """A real round trip ground -> edge -> ground (s) measured at the start: kept in
        :attr:`LinkStats.ping_s` and seeding :attr:`srtt` (if not measured yet)."""
        with self._cv:
            if self.stats.ping_s is None:
                self.stats.ping_s = rtt_s
            if self.srtt is None:
                self.srtt = rtt_s
            self._cv.notify_all()

    def wait_round_trip(self, timeout_s: float) -> float | None:
        """Wait up to ``timeout_s`` seconds until a round trip to the edge has been measured
        (an answered catch-up query, or :meth:`begin_mission`'s ``MissionStart`` answered by
        the edge's status naming this mission); return :attr:`srtt` (s), None if none was.
        Returns at once when nothing is being timed (no ``MissionStart`` sent, or the edge's
        status named this mission already: a resumed ground)."""
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while self.srtt is None and self._start_sent is not None and not self._closed:
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._cv.wait(left)
            return self.srtt

    def close(self) -> None:
        """Undeclare every entity this source declared (idempotent; the session stays open)."""
        with self._cv:
            if self._closed:
                return
            self._closed = True
            entities, self._entities = self._entities, []
            self._pubs = {}
            self._querier = None
            self._cv.notify_all()
        for e in reversed(entities):
            try:
                e.undeclare()
            except Exception:  # noqa: BLE001 - best effort at shutdown
                log.debug("undeclare failed", exc_info=True)

    def __enter__(self) -> ZenohReadingSource:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def wait_edge(self, timeout_s: float) -> bool:
        """Wait until the edge's liveliness token is seen, the edge's session is known (one
        session holds its reading-publisher token), and a subscriber matches the
        measure-command publisher and a queryable the journal querier (so the first request
        and the catch-up query are not sent into the void); True if all happened within
        ``timeout_s`` seconds."""
        deadline = time.monotonic() + timeout_s
        with self._cv:
            while not (self.edge_alive and self._edge_zids()) and not self._closed:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cv.wait(min(left, 0.5))
                self.busy_at = time.monotonic()
            pub = self._pubs.get(self.keys.cmd_measure)
            querier = self._querier
        while pub is not None and not self._closed:
            try:
                # matching_status is a MatchingStatus object (always truthy): read .matching
                if pub.matching_status.matching and (
                        querier is None or querier.matching_status.matching):
                    return True
            except Exception:  # noqa: BLE001 - undeclared meanwhile
                return False
            if time.monotonic() > deadline:
                return False
            time.sleep(0.01)
        return self.edge_alive

    # ------------------------------------------------------------------ mission commands

    def begin_mission(self, note: str = "") -> None:
        """Tell the edge a mission starts (``MissionStart``; harmless when repeated).  The
        first one is timed: the edge's first status naming this mission after it (the edge
        publishes one on a ``MissionStart``) is a round trip, which seeds :attr:`srtt` when no
        answered catch-up did (:meth:`wait_round_trip`)."""
        with self._cv:
            last = self.last_status
            if (self._start_sent is None and self.srtt is None
                    and (last is None or last.mission != self.mission_id)):
                self._start_sent = time.monotonic()
        self._send(self.keys.cmd_mission, MissionStart(
            mission=self.mission_id, request_id=f"{self.mission_id}.start", note=note[:2000]))

    def end_mission(self) -> None:
        """Tell the edge the mission ended (``MissionStop``: the arm goes home)."""
        self._send(self.keys.cmd_mission, MissionStop(
            mission=self.mission_id, request_id=f"{self.mission_id}.stop"))

    # ------------------------------------------------------------------ the reading source

    def request_id(self, index: int) -> str:
        """The request id of reading ``index`` of this mission (with its nonce)."""
        return request_id(self.mission_id, index, nonce=self.nonce)

    def measure(self, x_cm: float, y_cm: float) -> Measurement:
        """Reading ``self.index`` at (x, y) cm from the edge, exactly once; see the module doc.

        Raises :class:`ReadingRejected` on a final rejection, :class:`ReadingTimeout` after
        ``timeout_s``.
        """
        if not self._started:
            self.start()
        x, y = float(x_cm), float(y_cm)
        rid = self.request_id(self.index)
        req = MeasureRequest(mission=self.mission_id, request_id=rid, x=x, y=y,
                             motion=self.motion)
        t0 = time.monotonic()
        attempts = 0
        interval = self._first_interval()
        with self._cv:
            self._pending = (rid, x, y)
            self._answer = None
            self._unconfirmed = 0
            self._unconfirmed_attempt = 0
            self._attempt = 0
            self._confirm = False
            self._refusals = []
            early = self._early.pop(rid, None)
            if early is not None and self._matches(early, x, y):
                self._answer = early
                self.stats.early += 1
            elif early is not None:
                self._reject_data(early, "target differs from the request")
        next_send = t0  # when to (re)send the request
        try:
            while True:
                with self._cv:
                    while (self._answer is None and not self._closed and not self._kick
                           and not self._confirm):
                        left = next_send - time.monotonic()
                        if left <= 0:
                            break
                        self._cv.wait(min(left, 0.5))
                        self.busy_at = time.monotonic()
                    answer = self._answer
                    closed = self._closed
                    confirm, self._confirm = self._confirm, False
                    self._kick = False
                if answer is not None:
                    break
                if confirm:
                    self._query_journal(rid)
                    continue
                if closed:
                    raise LinkError(f"{self.instrument}: source closed while waiting for {rid}")
                if self.timeout_s is not None and time.monotonic() - t0 > self.timeout_s:
                    with self._cv:
                        said = self._refusals[-1] if self._refusals else None
                    why = "" if said is None else (f"; the edge last refused it: {said[0]}: "
                                                   f"{said[1][:200]}")
                    raise ReadingTimeout(f"{self.instrument}: no reading for {rid} after "
                                         f"{self.timeout_s:.0f} s ({attempts} attempts{why})")
                if attempts:
                    self.stats.retries += 1
                    self._query_journal(rid)
                    log.info("%s: no answer for %s yet; sending again (attempt %d)",
                             self.instrument, rid, attempts + 1)
                attempts += 1
                with self._cv:
                    self._attempt = attempts
                self._send(self.keys.cmd_measure, req)
                self.stats.requests_sent += 1
                next_send = time.monotonic() + interval
                interval = min(self.max_retry_s, interval * self.backoff)
        finally:
            with self._cv:
                self._pending = None
                self._answer = None
                refusals, self._refusals = self._refusals, []
        if isinstance(answer, Rejection):
            raise ReadingRejected(answer)
        if refusals:
            self._notice(f"edge answered {rid} after {len(refusals)} refusal(s) "
                         f"(last: {refusals[-1][0]})")
        latency = time.monotonic() - t0
        with self._cv:
            self._consumed.add(rid)
            self.stats.readings += 1
            self.stats.latencies_s.append(latency)
            # latency from the first send: after retries it over-estimates the round trip
            # (never under-estimates it), which only makes later retries less eager
            if attempts:  # not for readings that were there before being asked for
                sample = min(latency, self.max_retry_s)
                self.srtt = sample if self.srtt is None else 0.8 * self.srtt + 0.2 * sample
            self.index += 1
            for old in [r for r in self._early
                        if (request_index(r, self.mission_id, nonce=self.nonce) or 0)
                        < self.index]:
                del self._early[old]
        return reading_measurement(answer, attempts=attempts, latency_s=latency)

    # ------------------------------------------------------------------ contingent plans

    def plan_request_id(self, key: int) -> str:
        """The request id of plan node ``key`` (a :class:`~ground.science.plan.PlanNode` key,
        unique in the mission): :func:`protocol.keys.request_id` of the mission id + ``.p``,
        so node ids never meet the plain requests' ids and are as unguessable."""
        return request_id(f"{self.mission_id}.p", key, nonce=self.nonce)

    def _plan_key(self, rid: str) -> int | None:
        return request_index(rid, f"{self.mission_id}.p", nonce=self.nonce)

    def _plan_reading(self, msg: Reading, via_query: bool) -> bool:
        """Called with the lock held: keep a reading of a plan node (True if it is one)."""
        rid = msg.request_id
        key = self._plan_ids.get(rid)
        if key is None:
            key = self._plan_key(rid)
            if key is None:
                return False
        if rid in self._plan_got or rid in self._plan_told:
            self.stats.duplicates += 1
            return True
        point = self._plan_points.get(rid)
        if point is not None and not self._matches(msg, *point):
            self._reject_data(msg, "target differs from the plan node's point")
            return True
        if len(self._plan_got) >= MAX_PLAN_READINGS:
            self._warn("plan_full", "dropped a reading of plan node %s: %d held", rid,
                       len(self._plan_got))
            return True
        self._plan_got[rid] = msg
        self.stats.delivery_s.append(time.time() - msg.time)
        if via_query:
            self.stats.via_query += 1
        self._cv.notify_all()
        return True

    def _plan_rejection(self, rej: Rejection) -> bool:
        """Called with the lock held: a rejection of this ground's plan or of a plan node (True
        if it is one).  ``stale_plan`` moves the versions above the edge's accepted one and
        re-sends; a final rejection of a plan or node ends :meth:`walk_plan`."""
        rid = rej.request_id
        ours = rid.startswith(f"{self.mission_id}.plan") or rid in self._plan_ids
        if not ours:
            return False
        if rid not in self._plan_walking:  # about an older plan or node: nothing to do now
            self.stats.duplicates += 1
            return True
        if rej.reason == Reason.STALE_PLAN:
            self.stats.stale_plans += 1
            m = re.search(r"accepted=(\d+)", rej.message)
            sent = re.search(r"\.plan(\d+)\.", rid)
            if m and sent:
                accepted, version = int(m.group(1)), int(sent.group(1))
                self._plan_offset = max(self._plan_offset, self._plan_offset + accepted + 1
                                        - version)
            self._plan_resend = True
        elif rej.reason in TRANSIENT_REASONS or rej.reason in HARDWARE_REASONS:
            self.stats.deferred += 1
            log.warning("%s: %s delayed: %s (%s)", self.instrument, rid, rej.reason.value,
                        rej.message[:200])
        elif rej.reason not in IGNORED_REASONS:
            self._plan_failure = rej
        self._cv.notify_all()
        return True

    def walk_plan(self, tree: PlanTree, *, tell_after: int | None = None
                  ) -> list[tuple[int, Measurement]]:
        """Send ``tree`` to the edge (as a :class:`~protocol.messages.Plan`, unless this
        version was sent already) and wait for the readings of its walk: returns
        ``[(key, Measurement), ...]`` of the nodes read along the path, in path order, once the
        walk has left the tree (the edge waits there) -- or, with ``tell_after``, as soon as
        that many are in (the edge walks on meanwhile; the caller plans again from them).

        Readings of nodes of earlier plans that arrive meanwhile (the edge took them before it
        accepted the plan replacing theirs) come first, in the order the edge took them: each
        reading the edge took for a node this ground issued reaches the mission exactly once.

        Raises :class:`ReadingRejected` when the edge refuses the plan or a node for good,
        :class:`ReadingTimeout` when no new reading comes within ``timeout_s``.
        """
        if not self._started:
            self.start()
        if tell_after is not None and tell_after < 1:
            raise ValueError(f"tell_after: must be >= 1 reading or None, got {tell_after}")
        nodes, policy, digest = self._issue_plan(tree)
        now = time.monotonic()
        with self._cv:
            self._plan_failure = None
            self._plan_walking = {pn.request_id for pn in nodes}
            if policy is not None:
                self._plan_walking.update(policy.ids)
            walking = frozenset(self._plan_walking)
            offered = self._plan_offered
            self._plan_offered = None
        t0 = now
        last_news = now
        interval = self._plan_interval()
        next_send = now
        sent_version = -1
        n_sent = 0
        if offered is not None and offered == (tree.version + self._plan_offset, digest):
            sent_version = offered[0]  # sent by offer_plan: the edge has it (or will)
            n_sent = 1
            next_send = now + interval
            with self._cv:
                self._plan_walking.add(f"{self.mission_id}.plan{sent_version}.{digest}")
        while True:
            with self._cv:
                values = {rid: r.value for rid, r in self._plan_got.items()}
                values.update({rid: v for rid, v in self._told_values.items()})
                exp = self._policy_walk(nodes, policy, values)
                path = walk(exp, values)
                read = [i for i in path if exp[i].request_id in values
                        and exp[i].request_id not in self._plan_told]
                handover = self._handover(walking, exp, read)
                left_tree = next_node(exp, values) is None
                failure = self._plan_failure
                resend, self._plan_resend = self._plan_resend, False
                kick, self._kick = self._kick, False
                closed = self._closed
                count = len(handover)
                ready = count > 0 and (left_tree or (tell_after is not None
                                                     and count >= tell_after))
                if ready and sent_version == tree.version + self._plan_offset:
                    break  # (a new version is sent first: the edge walks on with it)
                if count > self._seen_read:
                    last_news = time.monotonic()
                self._seen_read = count
            if failure is not None:
                raise ReadingRejected(failure)
            if closed:
                raise LinkError(f"{self.instrument}: source closed while walking plan "
                                f"{tree.version}")
            if left_tree and not count:  # nothing to read: the tree's nodes are all told
                return []
            if self.timeout_s is not None and time.monotonic() - last_news > self.timeout_s:
                raise ReadingTimeout(f"{self.instrument}: no reading of plan {tree.version} "
                                     f"after {self.timeout_s:.0f} s ({n_sent} sends)")
            version = tree.version + self._plan_offset
            now = time.monotonic()
            with self._cv:  # the edge (as far as the ground knows) still walks the last sent
                walks_on = self._walks_on(values)
            defer = (version != sent_version and not (resend or kick) and now < self._plan_due
                     and walks_on)
            if defer and not ready:  # a plan went out less than half a round trip ago: wait
                next_send = self._plan_due  # for the due time or the next reading
            elif version != sent_version or resend or kick or now >= next_send:
                if version == sent_version and not resend:
                    self.stats.retries += 1
                    nxt = next_node(exp, values)
                    if nxt is not None:  # the catch-up path: ask the journal for it
                        self._query_journal(exp[nxt].request_id)
                self._send_plan(version, nodes, policy, digest, new=version != sent_version)
                n_sent += 1
                if version != sent_version:
                    interval = self._plan_interval()
                sent_version = version
                next_send = time.monotonic() + interval
                interval = min(self._plan_interval(cap=True), interval * self.backoff)
            if ready:  # this version is sent: hand the readings over
                break
            with self._cv:
                self._cv.wait(max(0.0, min(0.5, next_send - time.monotonic())))
            self.busy_at = time.monotonic()
        out: list[tuple[int, Measurement]] = []
        t_now = time.monotonic()
        with self._cv:
            for rid in self._handover(walking, exp, read):
                answer = self._plan_got.pop(rid)
                self._plan_told.add(rid)
                self._told_values[rid] = answer.value
                latency = t_now - self._plan_sent_at.get(rid, t0)
                self._seen_read = 0
                self.stats.readings += 1
                self.stats.plan_readings += 1
                self.stats.latencies_s.append(latency)
                key = self._plan_ids[rid]
                out.append((key, reading_measurement(answer, attempts=n_sent,
                                                     latency_s=latency)))
            self.stats.plan_batches += 1
            self.stats.plan_batch_max = max(self.stats.plan_batch_max, len(out))
            if n_sent and self.srtt is None:
                self.srtt = min(t_now - t0, self.max_retry_s)
        return out

    def offer_plan(self, tree: PlanTree) -> bool:
        """Send ``tree`` to the edge now, without waiting for readings: a plan the mission made
        while it works through readings that arrived together (after an outage, a stall),
        which the edge may walk on with meanwhile -- its nodes below the readings already taken
        are new to the edge.  Sent only when the edge, as far as the ground knows, has left the
        tree it was last sent (else it still has work and a plan per reading would queue in
        front of the readings; see :data:`PLAN_GAP_RTT`).  :meth:`walk_plan` of the same tree
        does not send it again.  True if it was sent."""
        if not self._started:
            self.start()
        nodes, policy, digest = self._issue_plan(tree)
        with self._cv:
            values = {rid: r.value for rid, r in self._plan_got.items()}
            values.update(self._told_values)
            idle = not self._walks_on(values)
            news = next_node(expand(nodes, values, policy), values) is not None
        if not (idle and news):
            return False
        version = tree.version + self._plan_offset
        self._send_plan(version, nodes, policy, digest, new=True)
        with self._cv:
            self._plan_offered = (version, digest)
        return True

    def _issue_plan(self, tree: PlanTree) -> tuple[tuple[Any, ...], PlanPolicy | None, str]:
        """Register ``tree``'s nodes (ids, points, first-sent times) and its policy's reading
        ids; (protocol nodes, protocol policy or None, digest of their content)."""
        nodes = tree.protocol_nodes(self.plan_request_id)
        policies = tree.protocol_policy(self.plan_request_id)
        policy = policies[0] if policies else None
        digest = hashlib.sha256(repr((nodes, policy)).encode()).hexdigest()[:8]
        now = time.monotonic()
        with self._cv:
            if policy is not None and tree.policy is not None:
                for rid, key in zip(policy.ids, tree.policy.keys, strict=True):
                    self._plan_ids[rid] = int(key)
                    self._policy_plans[rid] = (tuple(nodes), policy)
                    self._plan_sent_at.setdefault(rid, now)
            self.stats.plan_depth_max = max(self.stats.plan_depth_max, tree.depth)
            for pn, node in zip(nodes, tree.nodes, strict=True):
                self._plan_ids[pn.request_id] = int(node.key)  # type: ignore[arg-type]
                self._plan_points[pn.request_id] = (pn.x, pn.y)
                early = self._plan_got.get(pn.request_id)
                if early is not None and not self._matches(early, pn.x, pn.y):
                    del self._plan_got[pn.request_id]  # kept before its node was issued
                    self._reject_data(early, "target differs from the plan node's point")
                self._plan_sent_at.setdefault(pn.request_id, now)
        return tuple(nodes), policy, digest

    def _walks_on(self, values: dict[str, float]) -> bool:
        """Called with the lock held: the edge, as far as the ground knows from the readings
        ``values``, still walks the plan last sent (its tree or its policy)."""
        if self._plan_last is None:
            return False
        nodes, policy = self._plan_last
        return next_node(expand(nodes, values, policy), values) is not None

    def _policy_walk(self, nodes: tuple[Any, ...], policy: PlanPolicy | None,
                     values: dict[str, float]) -> tuple[Any, ...]:
        """Called with the lock held: the plan's nodes and the policy readings its walk has
        reached (:func:`protocol.plans.expand`).  A reading of a policy id taken at another
        point than the walk's choice there is dropped, rejected and logged (the edge and this
        ground disagree about the rule; the walk then waits at that reading)."""
        exp = expand(nodes, values, policy)
        for node in exp[len(nodes):]:
            if self._misplaced(node):
                values.pop(node.request_id, None)
                return expand(nodes, values, policy)
        return exp

    def _misplaced(self, node: Any) -> bool:
        """Called with the lock held: whether the reading held for policy node ``node`` (the
        walk's choice there) was taken at another point; if so it is dropped, rejected and
        logged."""
        got = self._plan_got.get(node.request_id)
        if got is None or self._matches(got, node.x, node.y):
            return False
        del self._plan_got[node.request_id]
        self._reject_data(got, "target differs from the plan policy's choice")
        return True

    def _send_plan(self, version: int, nodes: tuple[Any, ...], policy: PlanPolicy | None,
                   digest: str, *, new: bool) -> None:
        """Publish plan ``version`` (``new``: not sent before: it becomes the plan last sent)."""
        # the id names the content too: a resumed ground's different tree under a version the
        # edge accepted already is stale, not a duplicate
        plan_rid = f"{self.mission_id}.plan{version}.{digest}"
        msg = Plan(mission=self.mission_id, request_id=plan_rid, version=version,
                   nodes=nodes, motion=self.motion, policy=() if policy is None else (policy,))
        with self._cv:
            self._plan_walking.add(plan_rid)
        self._send(self.keys.cmd_measure, msg)
        self.stats.plans_sent += 1
        if new:
            self._plan_due = time.monotonic() + PLAN_GAP_RTT * (self.srtt or 0.0)
            self._plan_last = (nodes, policy)

    def _handover(self, walking: frozenset[str], exp: tuple[Any, ...], read: list[int]
                  ) -> list[str]:
        """Called with the lock held: the ids of the readings to hand to the mission now: the
        earlier plans' (:meth:`_orphans`), then the walk's read nodes ``read`` (indices into its
        nodes ``exp``).  A reading of an earlier plan's policy waits until the readings its
        walk took before it are told or handed over before it (a tree node kept into the plan
        being walked may be one), and it must lie where that walk put it (else it is dropped,
        rejected and logged)."""
        values = dict(self._told_values)
        out = []
        for rid in [*self._orphans(walking), *(exp[i].request_id for i in read)]:
            owner = self._policy_plans.get(rid) if rid not in walking else None
            if owner is not None:
                nodes, policy = owner
                node = next((n for n in expand(nodes, values, policy)[len(nodes):]
                             if n.request_id == rid), None)
                if node is None or self._misplaced(node):
                    continue
            out.append(rid)
            values[rid] = self._plan_got[rid].value
        return out

    def _orphans(self, walking: frozenset[str]) -> list[str]:
        """Called with the lock held: ids of readings of nodes this ground issued in an earlier
        plan, not in the plan being walked (``walking``), and not told yet -- the edge took them
        before it accepted the plan that replaced theirs.  A reading is a reading: each is
        handed to the mission once, like the walk's, in the order the edge took them (its
        ``seq``)."""
        ids = [rid for rid in self._plan_got
               if rid in self._plan_ids and rid not in walking and rid not in self._plan_told]
        return sorted(ids, key=lambda rid: self._plan_got[rid].seq)

    def _plan_interval(self, *, cap: bool = False) -> float:
        """Seconds before a plan is sent again (``cap``: the most, after backing off): as a
        request's, but never below two smoothed round trips -- on a long link (5 s one way) a
        re-send before the first could be answered only queues bytes in front of the
        readings and keep-alives."""
        floor = 0.0 if self.srtt is None else 2.0 * self.srtt
        return max(floor, self.max_retry_s if cap else self._first_interval())

    def _first_interval(self) -> float:
        base = self.retry_s
        if self.srtt is not None:
            base = max(base, self.rtt_factor * self.srtt)
        return min(base, self.max_retry_s)

    # ------------------------------------------------------------------ sending

    def _send(self, key: str, msg: Any) -> None:
        stamped = self.sequencer.stamp(msg)
        payload = encode(stamped)
        with self._cv:
            pub = self._pubs.get(key)
        if pub is None:
            return
        try:
            pub.put(payload)
        except Exception as exc:  # noqa: BLE001 - the session may be reconnecting
            log.warning("%s: publishing %s failed: %s", self.instrument, msg.KIND, exc)
        self._log_protocol("sent", key, payload)

    def _query_journal(self, rid: str) -> None:
        """Ask the edge's journal for ``rid`` (replies are handled like samples)."""
        self.stats.journal_queries += 1
        selector = journal_selector(self.instrument, ids=[rid])
        try:
            self.session.get(selector, self._on_reply,
                             consolidation=zenoh.ConsolidationMode.NONE,
                             timeout=max(2.0, self.max_retry_s))
        except Exception as exc:  # noqa: BLE001
            log.warning("%s: journal query failed: %s", self.instrument, exc)

    # ------------------------------------------------------------------ receiving

    def _log_protocol(self, direction: str, key: str, payload: bytes) -> None:
        if self.protocol_log is None:
            return
        try:
            self.protocol_log("ground", direction, key, payload)
        except Exception:  # noqa: BLE001 - the log may be closed after the mission
            pass

    def _event(self, kind: str, **data: Any) -> None:
        if self.event_log is None:
            return
        try:
            self.event_log(kind, instrument=self.instrument, **data)
        except Exception:  # noqa: BLE001
            pass

    def _notice(self, text: str) -> None:
        log.info("%s: %s", self.instrument, text)
        if self.notice is None:
            return
        try:
            self.notice(text)
        except Exception:  # noqa: BLE001 - a closed stream must not stop the mission
            pass

    def _warn(self, what: str, fmt: str, *args: Any) -> None:
        """A warning of kind ``what``, rate-limited (see :data:`WARN_EVERY`)."""
        self._warned[what] += 1
        n = self._warned[what]
        if n <= 10 or n % WARN_EVERY == 0:
            log.warning("%s: " + fmt + (f" [{n} so far]" if n > 1 else ""), self.instrument,
                        *args)

    @staticmethod
    def _matches(reading: Reading, x: float, y: float) -> bool:
        return reading.target_x == x and reading.target_y == y

    def _reject_data(self, msg: Any, why: str) -> None:
        self.stats.rejected += 1
        rid = getattr(msg, "request_id", "")
        self._warn("rejected", "data message %s refused: %s", rid or "<unreadable>", why)

    def _edge_zids(self) -> frozenset[str]:
        """The ZenohIds of the edge's sessions: those holding the edge's reading publisher
        token (empty while there is none, or more than :attr:`edge_sessions`)."""
        zids = frozenset(self._edge_tokens.values())
        return zids if len(zids) <= self.edge_sessions else frozenset()

    def _on_edge_publisher(self, sample: zenoh.Sample) -> None:
        try:
            # <data_reading>/@adv/pub/<zid>/<eid>/<metadata>
            key = str(sample.key_expr)
            zid = key[len(self.keys.data_reading) + len("/@adv/pub/"):].split("/", 1)[0]
            if not zid:
                return
            with self._cv:
                before = set(self._edge_tokens.values())
                if sample.kind == zenoh.SampleKind.PUT:
                    self._edge_tokens[key] = zid
                else:
                    self._edge_tokens.pop(key, None)
                after = set(self._edge_tokens.values())
                self._cv.notify_all()
            if after != before:
                if len(after) > self.edge_sessions:
                    log.warning("%s: %d sessions hold the edge's publisher keys (%s): no "
                                "reading is taken until %s remain%s", self.instrument,
                                len(after), ", ".join(sorted(after)),
                                "one" if self.edge_sessions == 1 else
                                f"at most {self.edge_sessions}",
                                "s" if self.edge_sessions == 1 else "")
                    self._event("edge_claimants", zids=sorted(after))
                else:
                    log.info("%s: edge session%s %s", self.instrument,
                             "s" if len(after) > 1 else "",
                             ", ".join(sorted(after)) if after else "gone")
        except Exception:  # noqa: BLE001
            log.exception("%s: edge publisher token handling failed", self.instrument)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            info = sample.source_info
            source = None if info is None else str(info.source_id.zid)
            self._handle(str(sample.key_expr), sample.payload.to_bytes(), via_query=False,
                         source=source)
        except Exception:  # noqa: BLE001 - never let a callback raise into zenoh
            log.exception("%s: handling a data sample failed", self.instrument)

    def _on_reply(self, reply: zenoh.Reply) -> None:
        try:
            replier = reply.replier_id
            source = None if replier is None else str(replier.zid)
            if reply.ok is None:
                with self._cv:
                    edges = self._edge_zids()
                if source is not None and source in edges:
                    err = reply.err
                    text = err.payload.to_bytes()[:200] if err is not None else b""
                    log.warning("%s: journal query error: %r", self.instrument, text)
                return
            self._handle(str(reply.ok.key_expr), reply.ok.payload.to_bytes(), via_query=True,
                         source=source)
        except Exception:  # noqa: BLE001
            log.exception("%s: handling a journal reply failed", self.instrument)

    def _handle(self, key: str, payload: bytes, *, via_query: bool,
                source: str | None) -> None:
        """One data message: ``source`` is the ZenohId of the session that published it
        (Zenoh's source info of a sample, the replier of a journal reply)."""
        k = self.keys
        exact = (k.query_journal,) if via_query else (k.data_reading, k.data_rejection)
        if key not in exact:
            self.stats.rejected += 1
            self._warn("key", "refused a message on %s (not this instrument's data key)", key)
            return
        with self._cv:
            edges = self._edge_zids()
        if source is None or source not in edges:
            with self._cv:
                self.stats.not_from_edge += 1
            self._warn("not_from_edge", "dropped a %d-byte message on %s from session %s: not "
                       "the edge's (%s)", len(payload), key, source or "<unknown>",
                       ", ".join(sorted(edges)) or "edge not known yet")
            return
        self._log_protocol("received", key, payload)
        expect = (Reading, Rejection)
        if not via_query:
            expect = (Rejection,) if key == k.data_rejection else (Reading,)
        try:
            msg = decode(payload, expect)
        except errors.ProtocolError as exc:
            self.stats.rejected += 1
            self._warn("malformed", "refused a %d-byte message on %s: %s", len(payload), key,
                       exc)
            return
        if not msg.sender.startswith(f"edge/{self.instrument}"):
            # not a trust decision (the session was checked above): a consistency check
            self._reject_data(msg, f"sender {msg.sender!r} is not this instrument's edge")
            return
        if isinstance(msg, Rejection):
            with self._cv:
                text = self._on_rejection(msg, self._pending, via_query)
            if text:
                self._notice(text)
            return
        with self._cv:
            if msg.mission != self.mission_id:
                self.stats.foreign += 1
                return
            rid = msg.request_id
            if rid in self._consumed:
                self.stats.duplicates += 1
                return
            if self._plan_reading(msg, via_query):
                return
            pending = self._pending
            if pending is not None and pending[0] == rid:
                if self._answer is not None:
                    self.stats.duplicates += 1
                    return
                if not self._matches(msg, pending[1], pending[2]):
                    if not via_query:
                        self._reject_data(msg, "target differs from the request")
                        return
                    # The edge's journal holds this id's reading, taken for another target (a
                    # ground restarted with different code chose another point): that reading
                    # exists and is this mission's; use it (taken where it was taken) rather
                    # than lose it or take a second one under the same id.
                    self.stats.target_mismatch += 1
                    log.warning("%s: the edge journal holds %s for target (%g, %g) cm, not "
                                "(%g, %g) cm; using that reading", self.instrument, rid,
                                msg.target_x, msg.target_y, pending[1], pending[2])
                self._answer = msg
                self.stats.delivery_s.append(time.time() - msg.time)
                if via_query:
                    self.stats.via_query += 1
                self._cv.notify_all()
                return
            index = request_index(rid, self.mission_id, nonce=self.nonce)
            if index is None or index >= self.index + EARLY_WINDOW:
                self.stats.unissued += 1
                self._warn("unissued", "dropped a reading for %s: not an id this ground "
                           "issued", rid[:80])
            elif index < self.index or rid in self._early:
                self.stats.duplicates += 1  # e.g. the edge's cache of a resumed mission
            else:
                self._early[rid] = msg  # asked for later (e.g. by a resumed mission)
                self.stats.early_peak = max(self.stats.early_peak, len(self._early))

    def _on_rejection(self, rej: Rejection, pending: tuple[str, float, float] | None,
                      via_query: bool) -> str | None:
        """Called with the lock held; returns a line for :attr:`notice` (or None).

        A final rejection is believed when the edge's journal confirms it (it arrives as a
        journal-query reply), or when :data:`UNCONFIRMED_LIMIT` successive attempts (sends) of
        the request were each answered by one (the edge does not journal every refusal, e.g. of
        an aborted mission's requests): forged rejections, however many, between two attempts
        count once, so they cannot end a mission that the edge is serving.
        """
        if rej.mission != self.mission_id:
            self.stats.foreign += 1
            return None
        if rej.request_id in self._consumed:
            self.stats.duplicates += 1
            return None
        if self._plan_rejection(rej):
            return None
        if pending is None or rej.request_id != pending[0] or self._answer is not None:
            if request_index(rej.request_id, self.mission_id, nonce=self.nonce) is None:
                self.stats.unissued += 1
            else:
                self.stats.foreign += 1
            return None
        if rej.reason in IGNORED_REASONS:
            self._warn("ignored", "ignoring a %s rejection addressed to %s (the ground sends no "
                       "such payload)", rej.reason.value, rej.request_id)
            self.stats.rejected += 1
            return None
        if rej.reason in TRANSIENT_REASONS:
            self.stats.deferred += 1
            said = (rej.reason.value, rej.message)
            first = said not in self._refusals
            self._refusals.append(said)
            if not first:  # once per request and reason: retries repeat it every few seconds
                return None
            return (f"edge refused {rej.request_id} for now: {rej.reason.value}: "
                    f"{rej.message[:300] or '(no message)'}; retrying")
        if rej.reason in HARDWARE_REASONS:
            log.warning("%s: %s delayed by the arm: %s (%s); the edge retries it",
                        self.instrument, rej.request_id, rej.reason.value, rej.message[:200])
            self._event("hardware_fault", request_id=rej.request_id, reason=rej.reason.value,
                        message=rej.message[:200])
            return None
        if not via_query and self._attempt > self._unconfirmed_attempt:
            self._unconfirmed_attempt = self._attempt  # count at most one per attempt
            self._unconfirmed += 1
        if via_query or self._unconfirmed >= UNCONFIRMED_LIMIT:
            self._answer = rej
            self._cv.notify_all()
            return None
        log.warning("%s: %s rejected (%s: %s); asking the journal to confirm", self.instrument,
                    rej.request_id, rej.reason.value, rej.message[:200])
        self._confirm = True
        self._cv.notify_all()
        return None

    def _on_status(self, sample: zenoh.Sample) -> None:
        try:
            payload = sample.payload.to_bytes()
            msg = decode(payload, Status)
        except errors.ProtocolError as exc:
            self.stats.rejected += 1
            log.warning("%s: refused a status message: %s", self.instrument, exc)
            return
        except Exception:  # noqa: BLE001
            log.exception("%s: status handling failed", self.instrument)
            return
        self.last_status = msg  # type: ignore[assignment]
        info = sample.source_info
        source = None if info is None else str(info.source_id.zid)
        with self._cv:
            sent, edges = self._start_sent, self._edge_zids()
            # (a plain put carries no source info: a status naming another session is not
            # the edge's; this times the link only, it decides nothing about data)
            timed = (sent is not None and msg.mission == self.mission_id  # type: ignore[attr-defined]
                     and (source is None or source in edges))
            if timed:
                self._start_sent = None
        if timed:
            rtt = time.monotonic() - sent  # type: ignore[operator]
            self._seed_round_trip(rtt)
            log.info("%s: MissionStart answered by the edge's status in %.3f s",
                     self.instrument, rtt)

    def _on_miss(self, miss: Any) -> None:
        self.stats.misses += int(getattr(miss, "nb", 1))
        log.warning("%s: %d sample(s) reported missed; asking the journal", self.instrument,
                    getattr(miss, "nb", 1))
        with self._cv:
            pending = self._pending
            self._kick = pending is not None
            self._cv.notify_all()

    def _on_alive(self, sample: zenoh.Sample) -> None:
        try:
            online = sample.kind == zenoh.SampleKind.PUT
            with self._cv:
                changed = online != self.edge_alive
                self.edge_alive = online
                if online:
                    self.stats.edge_online += 1
                    self._kick = self._pending is not None and self.stats.edge_online > 1
                else:
                    self.stats.edge_offline += 1
                self._cv.notify_all()
            if changed:
                what = "edge_online" if online else "edge_offline"
                (log.info if online else log.warning)("%s: %s", self.instrument,
                                                      what.replace("_", " "))
                self._event(what, key=str(sample.key_expr))
        except Exception:  # noqa: BLE001
            log.exception("liveliness handling failed")

    def _on_transport(self, event: Any) -> None:
        try:
            opened = event.kind == zenoh.SampleKind.PUT
            log.info("%s: transport to %s %s", self.instrument, event.transport.whatami,
                     "opened" if opened else "closed")
            if opened:
                with self._cv:
                    self._kick = self._pending is not None
                    self._cv.notify_all()
        except Exception:  # noqa: BLE001
            log.exception("transport event handling failed")


__all__ = [
    "EARLY_WINDOW", "LinkError", "LinkStats", "ReadingRejected", "ReadingTimeout",
    "ZenohReadingSource", "reading_measurement", "request_id",
]
