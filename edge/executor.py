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
  different target is rejected with ``duplicate_conflict``;
* :class:`~protocol.messages.Abort` drops the queued requests of a mission (answered
  ``aborted``) and homes the arm; with ``emergency=True`` it halts the motors at once, latches
  the STOPPED state (journaled, so it survives restarts) and refuses everything until
  :class:`~protocol.messages.Reset`.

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
from edge.journal import Accepted, Journal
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
    Reading,
    Reason,
    Rejection,
    Reset,
    Sequencer,
    Status,
    decode,
    request_id_of,
)

log = logging.getLogger("edge.executor")

CHANNEL_KINDS: dict[str, tuple[type[Message], ...]] = {
    "measure": (MeasureRequest, MeasureBatch),
    "mission": (MissionStart, MissionStop),
    "abort": (Abort, Reset),
}
"""Command channel -> message classes accepted on it (as :meth:`protocol.keys.Keys.kinds_for`)."""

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


class Executor:
    """Runs measure requests on ``driver``, journaling to ``journal``.

    ``publish(msg)`` is called (from any executor thread) with every outgoing, already stamped
    :class:`Reading`, :class:`Rejection` and :class:`Status`.  ``kinematics`` defaults to the
    driver's own (``driver.kinematics``) so validation and motion use one geometry.
    ``field`` bounds the targets (cm); ``patches``: discs ``(x, y, radius)`` (cm) off the field
    whose points are accepted too (calibration reference patches).  ``max_queue`` caps waiting
    requests (further ones get ``queue_full``).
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
    ) -> None:
        self.driver = driver
        self.journal = journal
        self.kinematics = kinematics or getattr(driver, "kinematics", None) or Kinematics()
        self.field = field
        self.patches = tuple((float(px), float(py), float(pr)) for px, py, pr in patches)
        self.sequencer = sequencer or Sequencer("edge")
        self.max_queue = int(max_queue)
        self._publish_raw = publish
        self._cv = threading.Condition(threading.RLock())
        self._queue: collections.deque[Accepted | object] = collections.deque()
        self._queued_ids: set[str] = set()
        self._current: str | None = None
        self._last_done = ""
        self._mission = ""
        self._running = False
        self._thread: threading.Thread | None = None
        self.rejected = 0
        """Commands rejected so far (any reason)."""

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        """Recover from the journal (re-queue unanswered requests) and start the worker."""
        with self._cv:
            if self._running:
                return
            self.driver.sync_readings(self.journal.n_readings)
            pending = self.journal.pending()
            if self.journal.estop:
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

    def wait_idle(self, timeout: float = 10.0) -> bool:
        """Block until nothing is queued or running; False on timeout."""
        deadline = time.monotonic() + timeout
        with self._cv:
            while self._queue or self._current is not None:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cv.wait(left)
        return True

    # ------------------------------------------------------------------ publishing

    def _publish(self, msg: Message, mission: str | None = None) -> None:
        stamped = self.sequencer.stamp(msg, mission=mission)
        try:
            self._publish_raw(stamped)
        except Exception:  # a transport failure must not kill the executor
            log.exception("publishing %s failed", msg.KIND)

    def status(self) -> Status:
        """Current :class:`Status` (unstamped)."""
        with self._cv:
            if self.journal.estop:
                state = EdgeState.STOPPED
            elif not self._running:
                state = EdgeState.STOPPING if self._thread is not None else EdgeState.STARTING
            elif self._queue or self._current is not None:
                state = EdgeState.BUSY
            else:
                state = EdgeState.IDLE
            depth = sum(1 for q in self._queue if q is not _HOME)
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

    def _reject(
        self, request_id: str, reason: Reason, message: str, mission: str = ""
    ) -> Rejection:
        self.rejected += 1
        log.warning("rejecting %s: %s (%s)", request_id or "<unreadable>", reason.value, message)
        rej = Rejection(mission=mission, request_id=request_id, reason=reason, message=message)
        self._publish(rej)
        return rej

    def _answer_rejection(self, acc: Accepted, reason: Reason, message: str) -> None:
        """Final (journaled) rejection of an accepted request."""
        rej = Rejection(
            mission=acc.mission, request_id=acc.request_id, reason=reason, message=message
        )
        stamped = self.sequencer.stamp(rej)
        self.journal.answer(stamped)
        self.rejected += 1
        log.warning("request %s ended: %s (%s)", acc.request_id, reason.value, message)
        try:
            self._publish_raw(stamped)
        except Exception:
            log.exception("publishing rejection failed")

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

    def submit(self, msg: Message) -> None:
        """Process one decoded command."""
        if isinstance(msg, MeasureRequest | MeasureBatch):
            for t in msg.targets():
                self._on_target(t.request_id, t.x, t.y, msg.mission, msg.motion)
        elif isinstance(msg, Abort):
            self._on_abort(msg)
        elif isinstance(msg, Reset):
            self._on_reset(msg)
        elif isinstance(msg, MissionStart):
            with self._cv:
                self._mission = msg.mission
                self.journal.set_aborted(msg.mission, False)
            log.info("mission %r started", msg.mission)
            self.publish_status()
        elif isinstance(msg, MissionStop):
            with self._cv:
                self._queue.append(_HOME)
                self._cv.notify_all()
            log.info("mission %r stopped", msg.mission)
            self.publish_status()
        else:
            self._reject(
                getattr(msg, "request_id", ""), Reason.UNEXPECTED_KIND, f"{msg.KIND} is no command"
            )

    def _on_target(self, rid: str, x: float, y: float, mission: str, motion: Motion) -> None:
        with self._cv:
            if self.journal.known(rid):
                known = self.journal.target_of(rid)
                if known is not None and (known[0] != x or known[1] != y):
                    self._reject(
                        rid,
                        Reason.DUPLICATE_CONFLICT,
                        f"request id {rid!r} was already used for target "
                        f"({known[0]:g}, {known[1]:g}) cm, not ({x:g}, {y:g}) cm",
                        mission,
                    )
                    return
                answer = self.journal.answer_of(rid)
                if answer is None:
                    log.info("duplicate of pending request %s ignored (answer will follow)", rid)
                    return
                log.info("duplicate request %s answered from the journal", rid)
                self._publish(dataclasses.replace(answer, replay=True))
                return
            if self.journal.estop:
                self._reject(rid, Reason.STOPPED, "emergency stop latched; send reset", mission)
                return
            if mission in self.journal.aborted_missions:
                self._reject(rid, Reason.ABORTED, f"mission {mission!r} was aborted", mission)
                return
            (x0, x1), (y0, y1) = self.field
            on_patch = any(math.hypot(x - px, y - py) <= pr for px, py, pr in self.patches)
            if not (x0 <= x <= x1 and y0 <= y <= y1) and not on_patch:
                self._final_rejection(
                    rid,
                    mission,
                    (x, y),
                    Reason.OFF_FIELD,
                    f"target ({x:g}, {y:g}) cm is outside the field "
                    f"[{x0:g}, {x1:g}] x [{y0:g}, {y1:g}] cm",
                )
                return
            try:
                self.kinematics.inverse(x, y)
            except UnreachableError as exc:
                self._final_rejection(rid, mission, (x, y), exc.reason, str(exc))
                return
            if len(self._queued_ids) >= self.max_queue:
                self._reject(rid, Reason.QUEUE_FULL, f"{self.max_queue} requests waiting", mission)
                return
            acc = Accepted(rid, mission, float(x), float(y), str(motion), time.time())
            self.journal.accept(acc)
            self._queue.append(acc)
            self._queued_ids.add(rid)
            self._cv.notify_all()

    def _final_rejection(
        self, rid: str, mission: str, target: tuple[float, float], reason: Reason, text: str
    ) -> None:
        """A permanent rejection (off field, unreachable): journaled so duplicates match."""
        rej = self.sequencer.stamp(
            Rejection(mission=mission, request_id=rid, reason=reason, message=text)
        )
        self.journal.answer(rej, target=target)
        self.rejected += 1
        log.warning("rejecting %s: %s (%s)", rid, reason.value, text)
        try:
            self._publish_raw(rej)
        except Exception:
            log.exception("publishing rejection failed")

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
        return dropped

    def _on_abort(self, msg: Abort) -> None:
        with self._cv:
            if msg.emergency:
                self.driver.emergency_stop()
                self.journal.set_estop(True)
                n = self._drop_queued("", "emergency stop")
                log.error("EMERGENCY STOP (%s); %d queued request(s) dropped", msg.message, n)
            else:
                if msg.mission:
                    self.journal.set_aborted(msg.mission, True)
                n = self._drop_queued(msg.mission, f"mission aborted: {msg.message}".strip(": "))
                self._queue.append(_HOME)
                log.warning("abort of mission %r: %d queued request(s) dropped", msg.mission, n)
            self._cv.notify_all()
        self.publish_status()

    def _on_reset(self, msg: Reset) -> None:
        with self._cv:
            self.journal.set_estop(False)
            self.driver.clear_stop()
            self._queue.append(_HOME)
            self._cv.notify_all()
        log.warning("emergency stop cleared by reset %s", msg.request_id)
        self.publish_status()

    # ------------------------------------------------------------------ worker

    def _worker(self) -> None:
        while True:
            with self._cv:
                while self._running and not self._queue:
                    self._cv.wait(0.5)
                if not self._running:
                    return
                item = self._queue.popleft()
                if isinstance(item, Accepted):
                    self._current = item.request_id
            try:
                if item is _HOME:
                    self._home()
                else:
                    self._execute(item)  # type: ignore[arg-type]
            except Exception:
                log.exception("worker failed on %r", item)
            finally:
                with self._cv:
                    if isinstance(item, Accepted):
                        self._queued_ids.discard(item.request_id)
                        self._last_done = item.request_id
                    self._current = None
                    self._cv.notify_all()
            if isinstance(item, Accepted):
                self.publish_status()

    def _home(self) -> None:
        if self.journal.estop:
            return
        try:
            self.driver.home()
        except DriverError as exc:
            log.error("homing failed: %s", exc)

    def _execute(self, acc: Accepted) -> None:
        if self.journal.answer_of(acc.request_id) is not None:  # answered meanwhile (abort)
            return
        if self.journal.estop:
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
        self.journal.start(acc.request_id)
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
            self._answer_rejection(acc, Reason.DRIVER_ERROR, str(exc))
            return
        if not math.isfinite(value):
            self._answer_rejection(acc, Reason.DRIVER_ERROR, f"sensor returned {value}")
            return
        rx, ry, _ = kin.forward(reached)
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
        )
        stamped = self.sequencer.stamp(reading)
        self.journal.answer(stamped)
        try:
            self._publish_raw(stamped)
        except Exception:
            log.exception("publishing reading failed")

    # ------------------------------------------------------------------ journal queries

    def journal_answers(
        self, ids: tuple[str, ...] = (), mission: str | None = None
    ) -> list[Reading | Rejection]:
        """Journaled answers (stamped, ``replay=True``) for a journal query."""
        return [
            self.sequencer.stamp(dataclasses.replace(m, replay=True))
            for m in self.journal.answers(ids, mission)
        ]
