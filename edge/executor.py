"""The edge's executor: validates commands, runs measure requests one at a time, answers each.

Transport-agnostic: :meth:`Executor.handle` takes the raw payload of a command and the channel
it came on (``"measure"``, ``"mission"`` or ``"abort"``); answers and status go out through the
``publish`` callable given at construction.  The Zenoh server (:mod:`edge.server`) is one such
transport; tests drive the executor directly too.

Rules:

* every command is decoded strictly and validated before the arm is touched: malformed payloads,
  wrong kinds, off-field targets and unreachable targets are answered with a
  :class:`~protocol.messages.Rejection` naming the reason, and the executor keeps serving;
* accepted requests are journaled (see :mod:`edge.journal`), queued, and executed in order, one
  at a time, by a worker thread; each gets one :class:`~protocol.messages.Reading` (or a
  rejection if aborted / the driver fails);
* a request id seen before is never executed again: a finished one is answered from the journal
  (``replay=True``); one still queued is ignored (its answer will come); the same id with a
  different target, mission or motion is rejected with ``duplicate_conflict`` (the first such
  reuse of an id is journaled as a ``conflict`` record; later ones only logged);
* rejections of requests that never moved the arm (off the field, out of reach) are not
  journaled: the last :attr:`Executor.max_recent_rejections` of them are kept in memory (least
  recently used dropped first) to answer duplicates and journal queries; an older one asked
  again is simply judged again (the same target gets the same answer);
* a journal write that fails (a full disk) is answered with a ``storage_error`` rejection and
  makes the status ``unhealthy``; the request is kept (in memory, in order) and its write
  retried every ``storage_retry_s`` seconds, so it is carried out and answered once the disk
  has room again -- a reading already taken is kept and published, never taken twice; a
  duplicate meanwhile is answered ``storage_error`` again;
* :class:`~protocol.messages.Abort` drops the queued requests of a mission (answered
  ``aborted``) and homes the arm; with ``emergency=True`` it halts the motors at once, latches
  the STOPPED state (journaled, so it survives restarts) and refuses everything until
  :class:`~protocol.messages.Reset`;
* with a ``lease`` (:class:`edge.lease.LeaseKeeper`), a command that would act (a new request
  that passed validation, a mission command, an abort that is no emergency stop, a reset) from a
  ground that does not hold the instrument's lease is rejected (``lease_held``, naming the
  holder); it never reaches the queue.  Duplicates of known ids are answered as before (from
  the journal: nothing runs twice); a MissionStop from the holder releases the lease.
* a :class:`~protocol.messages.Plan` (on the measure channel) is checked node by node and, once
  accepted and journaled, walked by the worker whenever nothing else is queued: see
  :mod:`edge.plans` for the walking, replacement, staleness and recovery rules.

Lengths cm, angles degrees, times seconds (Unix time for timestamps).
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import math
import threading
import time
from collections.abc import Callable, Sequence

from edge.driver import Driver, DriverError, EmergencyStopped
from edge.journal import Accepted, Journal, JournalWriteError
from edge.lease import LeaseKeeper
from edge.plans import JournalReadings, check_plan
from protocol import errors
from protocol.kinematics import Kinematics, UnreachableError
from protocol.messages import (
    Abort,
    EdgeState,
    MeasureBatch,
    MeasureRequest,
    Message,
    MissionStart,
    MissionStop,
    Motion,
    Plan,
    PlanNode,
    Reading,
    Reason,
    Rejection,
    Reset,
    Sequencer,
    Status,
    decode,
    encode,
    request_id_of,
)
from protocol.plans import expand, next_node

log = logging.getLogger("edge.executor")

CHANNEL_KINDS: dict[str, tuple[type[Message], ...]] = {
    "measure": (MeasureRequest, MeasureBatch, Plan),
    "mission": (MissionStart, MissionStop),
    "abort": (Abort, Reset),
}
"""Command channel -> message classes accepted on it (as :meth:`protocol.keys.Keys.kinds_for`)."""

ANSWER_REASONS = frozenset(
    {Reason.ABORTED, Reason.STOPPED, Reason.DRIVER_ERROR, Reason.OUT_OF_REACH, Reason.JOINT_LIMIT}
)
"""Rejection reasons that can be the journaled final answer of an accepted request (the server
fsyncs these to the protocol log before publishing; :mod:`edge.recovery` recovers them)."""

MAX_RECENT_REJECTIONS = 1024
"""Default number of recent rejections of never-accepted requests kept for duplicates."""

STORAGE_RETRY_S = 1.0
"""Default seconds between retries of a journal write that failed."""

_HOME = object()  # queue marker: return the arm home

Field = tuple[tuple[float, float], tuple[float, float]]


def _error_reason(exc: errors.ProtocolError) -> Reason:
    if isinstance(exc, errors.VersionError):
        return Reason.BAD_VERSION
    if isinstance(exc, errors.OversizeError):
        return Reason.OVERSIZE
    if isinstance(exc, errors.UnknownKindError):
        return Reason.UNEXPECTED_KIND
    return Reason.MALFORMED


@dataclasses.dataclass(frozen=True)
class _Recent:
    """A recent rejection of a request that never moved the arm, for its duplicates."""

    rejection: Rejection
    target: tuple[float, float]
    mission: str
    motion: str


@dataclasses.dataclass
class _Unwritten:
    """A journal write that failed and is retried: ``kind`` is "accept" (``acc`` not yet
    journaled), "start" (``acc`` to run again), "answer" (``msg`` to journal, then publish) or
    "state" (``write`` re-applies an estop / abort record)."""

    kind: str
    rid: str = ""
    acc: Accepted | None = None
    msg: Reading | Rejection | None = None
    write: Callable[[], None] | None = None
    notified: bool = False


class Executor:
    """Runs measure requests on ``driver``, journaling to ``journal``.

    ``publish(msg)`` is called (from any executor thread) with every outgoing, already stamped
    :class:`Reading`, :class:`Rejection` and :class:`Status`.  ``kinematics`` defaults to the
    driver's own (``driver.kinematics``) so validation and motion use one geometry.
    ``field`` bounds the targets (cm); ``patches``: discs ``(x, y, radius)`` (cm) off the field
    whose points are accepted too (calibration reference patches).  ``max_queue`` caps waiting
    requests (further ones get ``queue_full``).  ``max_recent_rejections``: rejections of
    never-accepted requests kept in memory for duplicates.  ``storage_retry_s``: seconds between
    retries of a failed journal write.
    """

    def __init__(
        self,
        driver: Driver,
        journal: Journal,
        *,
        publish: Callable[[Message], None],
        kinematics: Kinematics | None = None,
        field: Field = ((0.0, 20.0), (0.0, 30.0)),
        patches: Sequence[tuple[float, float, float]] = (),
        sequencer: Sequencer | None = None,
        max_queue: int = 4096,
        max_recent_rejections: int = MAX_RECENT_REJECTIONS,
        storage_retry_s: float = STORAGE_RETRY_S,
        lease: LeaseKeeper | None = None,
    ) -> None:
        self.driver = driver
        self.lease = lease
        """The instrument's lease (:mod:`edge.lease`); None: every sender may command."""
        self.journal = journal
        self.kinematics = kinematics or getattr(driver, "kinematics", None) or Kinematics()
        self.field = field
        self.patches = tuple((float(px), float(py), float(pr)) for px, py, pr in patches)
        self.sequencer = sequencer or Sequencer("edge")
        self.max_queue = int(max_queue)
        self.max_recent_rejections = int(max_recent_rejections)
        self.storage_retry_s = float(storage_retry_s)
        self._publish_raw = publish
        self._cv = threading.Condition(threading.RLock())
        self._queue: collections.deque[Accepted | object] = collections.deque()
        self._queued_ids: set[str] = set()
        self._current: str | None = None
        self._last_done = ""
        self._requeued: str | None = None  # a request queued again after a hardware fault
        self._mission = ""
        self._running = False
        self._thread: threading.Thread | None = None
        self.recent_rejections: collections.OrderedDict[str, _Recent] = (
            collections.OrderedDict()
        )
        """Recent rejections of never-accepted requests by request id (bounded LRU)."""
        self._unwritten: collections.deque[_Unwritten] = collections.deque()
        self._unwritten_ids: dict[str, _Unwritten] = {}
        self._next_retry = 0.0
        self._storage_problem: str | None = None
        self._estop_mem: bool | None = None  # latch not yet journaled (write failed)
        self._aborted_mem: dict[str, bool] = {}  # mission aborts not yet journaled
        self._plans: dict[str, Plan] = {}  # mission -> its accepted plan being walked
        self.rejected = 0
        """Commands rejected so far (any reason)."""
        self.storage_errors = 0
        """Journal writes that failed so far."""

    @property
    def mission(self) -> str:
        """The current mission id (from the last MissionStart; "" before any)."""
        return self._mission

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        """Recover from the journal (re-queue unanswered requests) and start the worker."""
        with self._cv:
            if self._running:
                return
            self.driver.sync_readings(self.journal.n_readings)
            for mission in list(self.journal.plans):
                cur = self.journal.plan_of(mission)
                if cur is not None:
                    plan = decode(cur[1], Plan)
                    self._plans[mission] = plan  # type: ignore[assignment]
                    log.info("reloaded plan version %d of mission %r from the journal",
                             cur[0], mission)
            pending = self.journal.pending()
            if self._stopped():
                self.driver.emergency_stop()
                for acc in pending:
                    self._answer_rejection(acc, Reason.ABORTED, "emergency stop latched")
                pending = []
            for acc in pending:
                log.info(
                    "recovering request %s from the journal (attempts so far: %d)",
                    acc.request_id,
                    self.journal.attempts(acc.request_id),
                )
                self._queue.append(acc)
                self._queued_ids.add(acc.request_id)
            self._running = True
            self._thread = threading.Thread(target=self._worker, name="edge-executor", daemon=True)
            self._thread.start()
        self.publish_status()

    def stop(self, timeout: float = 10.0) -> None:
        """Stop the worker after the request in progress (queued ones stay in the journal)."""
        with self._cv:
            self._running = False
            self._cv.notify_all()
        if self._thread is not None:
            self._thread.join(timeout)
        if self._unwritten:
            log.error("stopping with %d journal write(s) still failing; accepted requests are "
                      "redone from the journal on restart", len(self._unwritten))

    def wait_idle(self, timeout: float = 10.0) -> bool:
        """Block until nothing is queued, running or waiting for the journal; False on
        timeout."""
        deadline = time.monotonic() + timeout
        with self._cv:
            while (self._queue or self._current is not None or self._unwritten
                   or self._plan_candidate() is not None):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cv.wait(min(left, 0.05))
        return True

    # ------------------------------------------------------------------ state

    def _stopped(self) -> bool:
        """The emergency-stop latch (journaled, or set while the journal could not be written)."""
        return self.journal.estop if self._estop_mem is None else self._estop_mem

    def _aborted(self, mission: str) -> bool:
        if mission in self._aborted_mem:
            return self._aborted_mem[mission]
        return mission in self.journal.aborted_missions

    @property
    def healthy(self) -> bool:
        """False while a journal write is failing (see the module docstring)."""
        return self._storage_problem is None

    # ------------------------------------------------------------------ publishing

    def _publish(self, msg: Message, mission: str | None = None) -> None:
        stamped = self.sequencer.stamp(msg, mission=mission)
        try:
            self._publish_raw(stamped)
        except Exception:  # a transport failure must not kill the executor
            log.exception("publishing %s failed", msg.KIND)

    def _send(self, stamped: Message) -> None:
        try:
            self._publish_raw(stamped)
        except Exception:
            log.exception("publishing %s failed", stamped.KIND)

    def status(self) -> Status:
        """Current :class:`Status` (unstamped)."""
        with self._cv:
            if self._stopped():
                state = EdgeState.STOPPED
            elif not self._running:
                state = EdgeState.STOPPING if self._thread is not None else EdgeState.STARTING
            elif self._storage_problem is not None:
                state = EdgeState.UNHEALTHY
            elif self._queue or self._current is not None or self._plan_candidate():
                state = EdgeState.BUSY
            else:
                state = EdgeState.IDLE
            depth = sum(1 for q in self._queue if q is not _HOME) + len(self._unwritten_ids)
            return Status(
                mission=self._mission,
                state=state,
                queue_depth=depth,
                last_request_id=self._last_done,
                n_done=self.journal.n_readings,
                driver=self.driver.name,
            )

    def publish_status(self) -> None:
        """Publish the current status (heartbeat)."""
        self._publish(self.status())

    def reject(self, request_id: str, reason: Reason, message: str, mission: str = "") -> None:
        """Publish a (not journaled) rejection of a command the transport refused itself
        (e.g. an oversized payload)."""
        self._reject(request_id, reason, message, mission)

    def _reject(
        self, request_id: str, reason: Reason, message: str, mission: str = ""
    ) -> Rejection:
        self.rejected += 1
        log.warning("rejecting %s: %s (%s)", request_id or "<unreadable>", reason.value, message)
        rej = Rejection(mission=mission, request_id=request_id, reason=reason, message=message)
        self._publish(rej)
        return rej

    # ------------------------------------------------------------------ storage failures

    def _storage_failed(self, exc: JournalWriteError, item: _Unwritten | None) -> None:
        """Called with the lock held: a journal write failed; keep ``item`` for a retry and
        tell the requester (once per item; duplicates are told again in _on_target)."""
        self.storage_errors += 1
        first = self._storage_problem is None
        self._storage_problem = str(exc)
        self._next_retry = time.monotonic() + self.storage_retry_s
        if item is not None:
            if item.rid and item.rid in self._unwritten_ids:
                pass  # already waiting (e.g. a retried start failed again)
            else:
                self._unwritten.append(item)
                if item.rid:
                    self._unwritten_ids[item.rid] = item
            if item.rid and not item.notified:
                item.notified = True
                mission = item.acc.mission if item.acc else (item.msg.mission if item.msg else "")
                self._storage_rejection(item.rid, mission)
        if first:
            log.error("journal write failed (%s): the edge is unhealthy; retrying every %g s",
                      exc, self.storage_retry_s)
            self.publish_status()
        self._cv.notify_all()

    def _storage_rejection(self, rid: str, mission: str) -> None:
        self._reject(
            rid,
            Reason.STORAGE_ERROR,
            f"the edge cannot write its journal ({self._storage_problem}); it keeps request "
            f"{rid} and answers it once the journal can be written again",
            mission,
        )

    def _storage_ok(self) -> None:
        """Called with the lock held after a successful journal write."""
        if self._storage_problem is not None and not self._unwritten:
            self._storage_problem = None
            log.warning("journal writes succeed again: the edge is healthy")
            self.publish_status()

    def _retry_unwritten(self) -> None:
        """Retry the failed journal writes, in order, until one fails again."""
        sends: list[Message] = []
        restart: list[Accepted] = []
        wrote = False
        with self._cv:
            while self._unwritten:
                item = self._unwritten[0]
                try:
                    if item.kind == "accept":
                        self.journal.accept(item.acc)  # type: ignore[arg-type]
                        self._queue.append(item.acc)
                        self._queued_ids.add(item.rid)
                        wrote = True
                    elif item.kind == "start":
                        restart.append(item.acc)  # type: ignore[arg-type]
                    elif item.kind == "answer":
                        self.journal.answer(item.msg)  # type: ignore[arg-type]
                        sends.append(item.msg)  # type: ignore[arg-type]
                        self._queued_ids.discard(item.rid)
                        wrote = True
                    else:
                        item.write()  # type: ignore[misc]
                        wrote = True
                except JournalWriteError as exc:
                    self._storage_failed(exc, None)
                    break
                except Exception:  # e.g. answered meanwhile: nothing left to write
                    log.exception("retrying the journal write of %s failed", item.rid or item.kind)
                self._unwritten.popleft()
                self._unwritten_ids.pop(item.rid, None)
            self._queue.extendleft(reversed(restart))
            if wrote:
                self._storage_ok()
            self._next_retry = time.monotonic() + self.storage_retry_s
            self._cv.notify_all()
        for msg in sends:
            log.info("request %s answered after its journal write succeeded", msg.request_id)
            self._send(msg)

    # ------------------------------------------------------------------ answers

    def _answer_rejection(self, acc: Accepted, reason: Reason, message: str) -> None:
        """Final (journaled) rejection of an accepted request."""
        rej = Rejection(
            mission=acc.mission, request_id=acc.request_id, reason=reason, message=message
        )
        stamped = self.sequencer.stamp(rej)
        self.rejected += 1
        log.warning("request %s ended: %s (%s)", acc.request_id, reason.value, message)
        self._answer(stamped, acc)

    def _answer(self, stamped: Reading | Rejection, acc: Accepted) -> None:
        """Journal a final answer, then publish it; if the journal cannot be written, keep it
        (retried) and answer ``storage_error`` for now."""
        with self._cv:
            try:
                self.journal.answer(stamped)
            except JournalWriteError as exc:
                self._storage_failed(
                    exc, _Unwritten("answer", acc.request_id, acc=acc, msg=stamped)
                )
                return
            self._storage_ok()
        self._send(stamped)

    # ------------------------------------------------------------------ commands

    def handle(self, channel: str, payload: bytes) -> None:
        """Decode and process one command payload received on ``channel``; never raises."""
        kinds = CHANNEL_KINDS.get(channel)
        if kinds is None:
            self._reject("", Reason.UNEXPECTED_KIND, f"unknown command channel {channel!r}")
            return
        try:
            msg = decode(payload, kinds)
        except errors.ProtocolError as exc:
            self._reject(request_id_of(payload), _error_reason(exc), str(exc))
            return
        try:
            self.submit(msg)
        except Exception as exc:  # defensive: a bug must not stop the edge serving
            log.exception("processing %s failed", msg.KIND)
            rid = getattr(msg, "request_id", "")
            self._reject(rid, Reason.DRIVER_ERROR, f"internal error: {exc}", msg.mission)

    def _refused_by_state(self, rid: str, mission: str) -> bool:
        """Called with the lock held: True, after rejecting ``rid``, when a latched emergency
        stop (``stopped``) or an abort of ``mission`` (``aborted``) refuses new work."""
        if self._stopped():
            self._reject(rid, Reason.STOPPED, "emergency stop latched; send reset", mission)
            return True
        if self._aborted(mission):
            self._reject(rid, Reason.ABORTED, f"mission {mission!r} was aborted", mission)
            return True
        return False

    def _lease_refuses(self, msg: Message, rids: tuple[str, ...]) -> bool:
        """The lease hook (:mod:`edge.lease`): True, after rejecting ``rids`` with
        ``lease_held`` (the message names the holder), when another ground holds the lease."""
        if self.lease is None:
            return False
        text = self.lease.admit_command(msg, rids)
        if text is None:
            return False
        for rid in rids or ("",):
            self._reject(rid, Reason.LEASE_HELD, text, msg.mission)
        return True

    def submit(self, msg: Message) -> None:
        """Process one decoded command."""
        if isinstance(msg, MeasureRequest | MeasureBatch):
            for t in msg.targets():
                self._on_target(t.request_id, t.x, t.y, msg.mission, msg.motion, msg)
            return
        rid = getattr(msg, "request_id", "")
        if self._lease_refuses(msg, (rid,) if rid else ()):
            return
        if isinstance(msg, Plan):
            self._on_plan(msg)
        elif isinstance(msg, Abort):
            self._on_abort(msg)
        elif isinstance(msg, Reset):
            self._on_reset(msg)
        elif isinstance(msg, MissionStart):
            with self._cv:
                self._mission = msg.mission
                self._set_aborted(msg.mission, False)
            log.info("mission %r started", msg.mission)
            self.publish_status()
        elif isinstance(msg, MissionStop):
            with self._cv:
                self._end_plans(msg.mission, "stop")
                self._queue.append(_HOME)
                self._cv.notify_all()
            if self.lease is not None:
                self.lease.end_mission(msg.sender, msg.mission)
            log.info("mission %r stopped", msg.mission)
            self.publish_status()
        else:
            self._reject(
                getattr(msg, "request_id", ""), Reason.UNEXPECTED_KIND, f"{msg.KIND} is no command"
            )

    def _mismatch(self, known: tuple[tuple[float, float] | None, str | None, str | None],
                  x: float, y: float, mission: str, motion: str) -> str:
        """What differs between a request id's first use and this one ("" if nothing)."""
        target, kmission, kmotion = known
        if target is not None and (target[0] != x or target[1] != y):
            return (f"target ({target[0]:g}, {target[1]:g}) cm, not ({x:g}, {y:g}) cm")
        if kmission is not None and kmission != mission:
            return f"mission {kmission!r}, not {mission!r}"
        if kmotion is not None and kmotion != motion:
            return f"motion {kmotion!r}, not {motion!r}"
        return ""

    def _conflict(self, rid: str, mission: str, what: str) -> None:
        self._reject(rid, Reason.DUPLICATE_CONFLICT,
                     f"request id {rid!r} was already used for {what}", mission)

    def _on_target(self, rid: str, x: float, y: float, mission: str, motion: Motion,
                   msg: Message | None = None) -> None:
        motion_s = str(motion)
        with self._cv:
            waiting = self._unwritten_ids.get(rid)
            if waiting is not None:
                acc = waiting.acc
                known = (None, None, None) if acc is None else (
                    (acc.x, acc.y), acc.mission, acc.motion)
                what = self._mismatch(known, x, y, mission, motion_s)
                if what:
                    self._conflict(rid, mission, what)
                else:
                    self._storage_rejection(rid, mission)
                return
            if self.journal.known(rid):
                kmission, kmotion = self.journal.identity_of(rid)
                what = self._mismatch((self.journal.target_of(rid), kmission, kmotion),
                                      x, y, mission, motion_s)
                if what:
                    self._conflict(rid, mission, what)
                    try:
                        self.journal.conflict(rid, mission, (x, y), motion_s)
                    except JournalWriteError as exc:
                        log.warning("conflict on %s not journaled: %s", rid, exc)
                    return
                answer = self.journal.answer_of(rid)
                if answer is None:
                    log.info("duplicate of pending request %s ignored (answer will follow)", rid)
                    return
                log.info("duplicate request %s answered from the journal", rid)
                self._publish(dataclasses.replace(answer, replay=True))
                return
            recent = self.recent_rejections.get(rid)
            if recent is not None:
                self.recent_rejections.move_to_end(rid)
                what = self._mismatch((recent.target, recent.mission, recent.motion),
                                      x, y, mission, motion_s)
                if what:
                    self._conflict(rid, mission, what)
                else:
                    self._publish(dataclasses.replace(recent.rejection, replay=True))
                return
            if self._refused_by_state(rid, mission):
                return
            problem = self._target_problem(x, y)
            if problem is not None:
                self._refuse_target(rid, mission, (x, y), motion_s, *problem)
                return
            if msg is not None and self._lease_refuses(msg, (rid,)):
                return
            if len(self._queued_ids) + len(self._unwritten_ids) >= self.max_queue:
                self._reject(rid, Reason.QUEUE_FULL, f"{self.max_queue} requests waiting", mission)
                return
            acc = Accepted(rid, mission, float(x), float(y), motion_s, time.time())
            try:
                self.journal.accept(acc)
            except JournalWriteError as exc:
                self._storage_failed(exc, _Unwritten("accept", rid, acc=acc))
                return
            self._storage_ok()
            self._queue.append(acc)
            self._queued_ids.add(rid)
            self._cv.notify_all()

    def _target_problem(self, x: float, y: float) -> tuple[Reason, str] | None:
        """Why the target (x, y) cm cannot be measured (off the field and every patch, out of
        the arm's reach), or None."""
        (x0, x1), (y0, y1) = self.field
        on_patch = any(math.hypot(x - px, y - py) <= pr for px, py, pr in self.patches)
        if not (x0 <= x <= x1 and y0 <= y <= y1) and not on_patch:
            return (Reason.OFF_FIELD, f"target ({x:g}, {y:g}) cm is outside the field "
                    f"[{x0:g}, {x1:g}] x [{y0:g}, {y1:g}] cm")
        try:
            self.kinematics.inverse(x, y)
        except UnreachableError as exc:
            return exc.reason, str(exc)
        return None

    # ------------------------------------------------------------------ plans

    def _on_plan(self, plan: Plan) -> None:
        """Check, journal and adopt a contingent plan (see :mod:`edge.plans`)."""
        rid, mission = plan.request_id, plan.mission
        with self._cv:
            current = self._plans.get(mission)
            if current is not None and current.request_id == rid and \
                    current.version == plan.version:
                log.info("duplicate of the accepted plan %s (version %d) ignored", rid,
                         plan.version)
                return
            if self.journal.known(rid):  # a plan id answered before (stale), or reused
                answer = self.journal.answer_of(rid)
                if answer is not None:
                    self._publish(dataclasses.replace(answer, replay=True))
                else:
                    self._conflict(rid, mission, "a measure request")
                return
            if self._refused_by_state(rid, mission):
                return
            accepted = self.journal.plan_version(mission)
            if plan.version <= accepted:
                rej = self.sequencer.stamp(Rejection(
                    mission=mission, request_id=rid, reason=Reason.STALE_PLAN,
                    message=f"plan {rid} version {plan.version} is not above the accepted "
                            f"version {accepted} of mission {mission!r}; accepted={accepted}"))
                self.rejected += 1
                log.warning("rejecting %s: stale_plan (version %d <= %d)", rid, plan.version,
                            accepted)
                try:
                    self.journal.answer(rej)
                except JournalWriteError as exc:
                    log.warning("stale plan %s not journaled: %s", rid, exc)
                self._send(rej)
                return
            problem = check_plan(plan, self.journal, self._target_problem)
            if problem is not None:
                self._reject(rid, problem[0], problem[1], mission)
                return
            try:
                self.journal.plan(mission, plan.version, encode(plan))
            except JournalWriteError as exc:
                self._storage_failed(exc, None)
                self._reject(rid, Reason.STORAGE_ERROR, f"the edge cannot write its journal "
                             f"({exc}); send the plan again", mission)
                return
            self._storage_ok()
            self._plans[mission] = plan
            log.info("plan %s version %d of mission %r accepted (%d nodes)", rid, plan.version,
                     mission, len(plan.nodes))
            self._cv.notify_all()
        self.publish_status()

    def _end_plans(self, mission: str, why: str) -> None:
        """Called with the lock held: walk no further in ``mission``'s plan ('' = every
        mission's), journaled so a restart does not resume it."""
        for m in [m for m in self._plans if not mission or m == mission]:
            try:
                self.journal.end_plan(m, why)
            except JournalWriteError as exc:  # not resumed in memory; resumed after a restart
                log.error("the end of mission %r's plan not journaled: %s", m, exc)
            del self._plans[m]
            log.info("plan of mission %r ended (%s)", m, why)

    def _plan_candidate(self) -> tuple[str, Plan, int, PlanNode] | None:
        """Called with the lock held: the (mission, plan, node index, node) the worker would
        execute next, or None (nothing to walk, the walk waits, or the edge is stopped).  The
        nodes are the plan's, and below its tree its policy's readings
        (:func:`protocol.plans.expand`: index ``len(plan.nodes) + k`` is policy reading ``k``)."""
        if self._stopped() or not self._plans:
            return None
        readings = JournalReadings(self.journal)
        holder = self.lease.holder if self.lease is not None else ""
        for mission, plan in self._plans.items():
            if self._aborted(mission):
                continue
            if holder and plan.sender and holder != plan.sender:
                continue  # another ground holds the lease now: its plans only (an expired
                # lease, e.g. a lone ground behind a cut link, lets the walk go on)
            nodes = expand(plan, readings)
            i = next_node(nodes, readings)
            if i is None:
                continue
            rid = nodes[i].request_id
            if self.journal.known(rid) or rid in self._queued_ids or rid == self._current:
                continue  # answered by a rejection (the walk waits), or running already
            return mission, plan, i, nodes[i]
        return None

    def _plan_next(self) -> Accepted | None:
        """Called with the lock held by the idle worker: journal the next node of a plan as
        accepted (with why) and return it, or None."""
        found = self._plan_candidate()
        if found is None:
            return None
        mission, plan, i, node = found
        acc = Accepted(node.request_id, mission, float(node.x), float(node.y),
                       plan.motion.value, time.time(), plan.version, i, node.parent,
                       node.branch if node.parent >= 0 else -1)
        try:
            self.journal.accept(acc)
        except JournalWriteError as exc:  # tried again at the worker's next wake-up
            self._storage_failed(exc, None)
            return None
        self._storage_ok()
        log.info("plan version %d node %d (%s): parent %d read class %d", plan.version, i,
                 node.request_id, node.parent, acc.branch)
        return acc

    def _refuse_target(self, rid: str, mission: str, target: tuple[float, float], motion: str,
                       reason: Reason, text: str) -> None:
        """A permanent rejection of a target (off field, unreachable), kept among the recent
        rejections (bounded; not journaled: the arm never moved) so that duplicates match."""
        rej = self.sequencer.stamp(
            Rejection(mission=mission, request_id=rid, reason=reason, message=text)
        )
        self.recent_rejections[rid] = _Recent(rej, target, mission, motion)
        while len(self.recent_rejections) > self.max_recent_rejections:
            self.recent_rejections.popitem(last=False)
        self.rejected += 1
        log.warning("rejecting %s: %s (%s)", rid, reason.value, text)
        self._send(rej)

    def _set_aborted(self, mission: str, aborted: bool) -> None:
        """Journal a mission's abort latch; if the journal cannot be written, hold it in memory
        and retry the write."""
        if self._aborted(mission) == aborted:
            return
        try:
            self.journal.set_aborted(mission, aborted)
        except JournalWriteError as exc:
            self._aborted_mem[mission] = aborted

            def write() -> None:
                self.journal.set_aborted(mission, self._aborted_mem[mission])
                del self._aborted_mem[mission]

            self._storage_failed(exc, _Unwritten("state", write=write))
            return
        self._aborted_mem.pop(mission, None)
        self._storage_ok()

    def _set_estop(self, on: bool) -> None:
        """Journal the emergency-stop latch (held in memory while the journal fails)."""
        if self._stopped() == on:
            return
        try:
            self.journal.set_estop(on)
        except JournalWriteError as exc:
            self._estop_mem = on

            def write() -> None:
                self.journal.set_estop(bool(self._estop_mem))
                self._estop_mem = None

            self._storage_failed(exc, _Unwritten("state", write=write))
            return
        self._estop_mem = None
        self._storage_ok()

    def _drop_queued(self, mission: str, why: str) -> int:
        """Answer ``aborted`` to every queued request of ``mission`` ('' = all); returns count."""
        keep: collections.deque[Accepted | object] = collections.deque()
        dropped = 0
        for item in self._queue:
            if isinstance(item, Accepted) and (not mission or item.mission == mission):
                self._answer_rejection(item, Reason.ABORTED, why)
                self._queued_ids.discard(item.request_id)
                dropped += 1
            elif item is not _HOME:
                keep.append(item)
        self._queue = keep
        for item in list(self._unwritten):  # accepted (or not yet journaled) and waiting
            if item.kind in ("accept", "start") and item.acc is not None and (
                not mission or item.acc.mission == mission
            ):
                self._unwritten.remove(item)
                self._unwritten_ids.pop(item.rid, None)
                if item.kind == "start":
                    self._answer_rejection(item.acc, Reason.ABORTED, why)
                else:  # never journaled: nothing to answer for good
                    self._reject(item.rid, Reason.ABORTED, why, item.acc.mission)
                dropped += 1
        return dropped

    def _on_abort(self, msg: Abort) -> None:
        with self._cv:
            if msg.emergency:
                self.driver.emergency_stop()
                self._set_estop(True)
                self._end_plans("", "estop")
                n = self._drop_queued("", "emergency stop")
                log.error("EMERGENCY STOP (%s); %d queued request(s) dropped", msg.message, n)
            else:
                if msg.mission:
                    self._set_aborted(msg.mission, True)
                self._end_plans(msg.mission, "abort")
                n = self._drop_queued(msg.mission, f"mission aborted: {msg.message}".strip(": "))
                self._queue.append(_HOME)
                log.warning("abort of mission %r: %d queued request(s) dropped", msg.mission, n)
            self._cv.notify_all()
        self.publish_status()

    def _on_reset(self, msg: Reset) -> None:
        with self._cv:
            self._set_estop(False)
            self.driver.clear_stop()
            self._queue.append(_HOME)
            self._cv.notify_all()
        log.warning("emergency stop cleared by reset %s", msg.request_id)
        self.publish_status()

    # ------------------------------------------------------------------ worker

    def _retry_due(self) -> bool:
        return bool(self._unwritten) and time.monotonic() >= self._next_retry

    def _worker(self) -> None:
        while True:
            with self._cv:
                while self._running and not self._queue and not self._retry_due():
                    node = self._plan_next()
                    if node is not None:  # taken at once: a plan node is never queued ahead
                        self._queue.append(node)
                        self._queued_ids.add(node.request_id)
                        break
                    wait = 0.5
                    if self._unwritten:
                        wait = min(wait, max(0.0, self._next_retry - time.monotonic()))
                    self._cv.wait(wait)
                if not self._running:
                    return
                if self._retry_due():
                    item: Accepted | object | None = None
                else:
                    item = self._queue.popleft()
                    if isinstance(item, Accepted):
                        self._current = item.request_id
            if item is None:
                self._retry_unwritten()
                continue
            try:
                if item is _HOME:
                    self._home()
                else:
                    self._execute(item)  # type: ignore[arg-type]
            except Exception:
                log.exception("worker failed on %r", item)
            finally:
                with self._cv:
                    if isinstance(item, Accepted) and self._requeued != item.request_id:
                        if item.request_id not in self._unwritten_ids:
                            self._queued_ids.discard(item.request_id)
                            self._last_done = item.request_id
                    self._requeued = None
                    self._current = None
                    self._cv.notify_all()
            if isinstance(item, Accepted):
                self.publish_status()

    def _home(self) -> None:
        if self._stopped():
            return
        try:
            self.driver.home()
        except DriverError as exc:
            log.error("homing failed: %s", exc)

    def _execute(self, acc: Accepted) -> None:
        if self.journal.answer_of(acc.request_id) is not None:  # answered meanwhile (abort)
            return
        if self._stopped():
            self._answer_rejection(acc, Reason.STOPPED, "emergency stop latched")
            return
        kin = self.kinematics
        try:
            joints = kin.inverse(acc.x, acc.y)  # validated on accept; geometry is fixed
        except UnreachableError as exc:
            self._answer_rejection(acc, exc.reason, str(exc))
            return
        motors = kin.motor_rotations(joints)
        direct = acc.motion == Motion.DIRECT.value
        with self._cv:
            try:
                self.journal.start(acc.request_id)
            except JournalWriteError as exc:  # the arm has not moved: run it again later
                self._storage_failed(exc, _Unwritten("start", acc.request_id, acc=acc))
                return
            self._storage_ok()
        move_time = 0.0
        try:
            if not direct:
                move_time += self.driver.home()
            move_time += self.driver.move_to(joints, motors)
            reached = self.driver.joints()
            value = float(self.driver.read())
            t_read = time.time()
            if not direct:
                move_time += self.driver.home()
        except EmergencyStopped as exc:
            self._answer_rejection(acc, Reason.ABORTED, f"emergency stop during move: {exc}")
            return
        except DriverError as exc:
            if exc.transient:
                self._retry_after_fault(acc, exc)
                return
            self._answer_rejection(acc, exc.reason, str(exc))
            return
        if not math.isfinite(value):
            self._answer_rejection(acc, Reason.DRIVER_ERROR, f"sensor returned {value}")
            return
        rx, ry, _ = kin.forward(reached)
        try:
            reading = Reading(
                mission=acc.mission,
                request_id=acc.request_id,
                target_x=acc.x,
                target_y=acc.y,
                x=rx,
                y=ry,
                value=value,
                joints=tuple(reached),  # type: ignore[arg-type]
                motors=kin.motor_rotations(reached),
                move_time=move_time,
                t_received=acc.t_received,
                t_read=t_read,
                motion=Motion(acc.motion),
                plan_version=acc.plan_version,
            )
        except errors.ProtocolError as exc:  # e.g. a sensor value outside the reading range
            self._answer_rejection(acc, Reason.DRIVER_ERROR, f"reading out of range: {exc}")
            return
        self._answer(self.sequencer.stamp(reading), acc)

    def _retry_after_fault(self, acc: Accepted, exc: DriverError) -> None:
        """A transient hardware fault: tell the ground (a typed, unjournaled rejection), wait
        until the driver recovers, and queue the request again at the front (it is answered
        once, when it succeeds; the journal counts the attempts)."""
        self._reject(acc.request_id, exc.reason, f"{exc}; retrying when the arm is back",
                     acc.mission)
        delay = 0.5
        while True:
            with self._cv:
                if not self._running or self.journal.estop:
                    break
            try:
                self.driver.recover()
                break
            except DriverError as again:
                log.warning("arm still unavailable (%s); next try in %.1f s", again, delay)
            with self._cv:
                self._cv.wait(delay)
            delay = min(5.0, delay * 1.5)
        with self._cv:
            if acc.mission in self.journal.aborted_missions:
                self._answer_rejection(acc, Reason.ABORTED, f"mission {acc.mission!r} was "
                                       "aborted while the arm was unavailable")
            elif self.journal.answer_of(acc.request_id) is None:
                self._queue.appendleft(acc)
                self._queued_ids.add(acc.request_id)
                self._requeued = acc.request_id
            self._cv.notify_all()

    # ------------------------------------------------------------------ journal queries

    def journal_answers(
        self, ids: tuple[str, ...] = (), mission: str | None = None
    ) -> list[Reading | Rejection]:
        """Journaled answers (stamped, ``replay=True``) for a journal query, followed by the
        recent rejections of never-accepted requests that match (see the module docstring)."""
        found = self.journal.answers(ids, mission)
        with self._cv:
            wanted = set(ids)
            recent = [r.rejection for rid, r in self.recent_rejections.items()
                      if (not ids or rid in wanted) and (mission is None or r.mission == mission)]
        return [
            self.sequencer.stamp(dataclasses.replace(m, replay=True)) for m in [*found, *recent]
        ]
