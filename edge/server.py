"""The edge process's Zenoh side: serves one arm's :class:`~edge.executor.Executor` over Zenoh.

Declared entities (keys from :mod:`protocol.keys`):

* subscriber on ``ii/<i>/cmd/*``: measure and mission commands go through one dispatcher thread
  (in arrival order, never blocking Zenoh's callback threads); ``cmd/abort`` is handled at once
  in the callback, so an emergency stop does not wait behind a long batch;
* advanced publishers (congestion control BLOCK) on ``ii/<i>/data/reading`` and
  ``ii/<i>/data/rejection`` with a cache of
  ``cache_samples`` samples, sample-miss detection (periodic heartbeat) and publisher detection,
  so a ground :func:`zenoh.ext.declare_advanced_subscriber` with ``history`` and ``recovery``
  gets what was published while the link was down;
* publisher on ``ii/<i>/status``: a :class:`~protocol.messages.Status` every ``heartbeat``
  seconds and on every change;
* liveliness token ``ii/<i>/alive/edge``;
* queryable ``ii/<i>/query/journal``: replies with journaled answers (see :mod:`protocol.keys`;
  every reply has the same key, so query with ``consolidation=zenoh.ConsolidationMode.NONE``).

With a ``protocol_log`` (:class:`edge.protolog.ProtocolLog`) every command payload is logged as
received (before decoding) and every message published or replied as sent; a Reading or
Rejection is fsynced to the log before it is published.

:meth:`EdgeServer.close` undeclares everything and closes the session (a session left open
hangs interpreter exit).
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Sequence

import zenoh
import zenoh.ext as zext

from edge.driver import Driver
from edge.executor import Executor, Field
from edge.journal import Journal
from edge.protolog import ProtocolLog
from protocol.errors import KeyExprError
from protocol.keys import Keys, parse_journal_parameters
from protocol.kinematics import Kinematics
from protocol.messages import Message, Reading, Rejection, Sequencer, Status, encode
from protocol.session import zenoh_config  # noqa: F401 - re-exported for callers

log = logging.getLogger("edge.server")


class EdgeServer:
    """One edge: executor + journal + driver, served on an open Zenoh ``session``.

    ``heartbeat``: seconds between status messages; ``cache_samples``: samples kept by each
    advanced publisher for recovery (readings of the last missions); ``miss_heartbeat``: seconds
    between the publishers' sequence-number heartbeats (last-sample miss detection).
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
        protocol_log: ProtocolLog | None = None,
    ) -> None:
        self.session = session
        self.protocol_log = protocol_log
        self.keys = keys
        self.heartbeat = float(heartbeat)
        self.cache_samples = int(cache_samples)
        self.miss_heartbeat = float(miss_heartbeat)
        self.sequencer = Sequencer(sender or f"edge/{keys.instrument}")
        self.executor = Executor(
            driver,
            journal,
            publish=self._publish,
            kinematics=kinematics,
            field=field,
            patches=patches,
            sequencer=self.sequencer,
        )
        self._inbox: queue.Queue[tuple[str, bytes] | None] = queue.Queue(max_inbox)
        self._stop = threading.Event()
        self._closed = False
        self._lock = threading.Lock()
        self._entities: list = []
        self._threads: list[threading.Thread] = []
        self._pub_reading = self._pub_rejection = self._pub_status = None
        self._subscriber = None
        self.ground_alive = False
        """True while a ground's liveliness token for this instrument is seen."""

    # ------------------------------------------------------------------ lifecycle

    def start(self) -> None:
        """Declare publishers, token and queryable, start the executor, then subscribe."""
        k = self.keys
        cache = zext.CacheConfig(max_samples=self.cache_samples)
        miss = zext.MissDetectionConfig(heartbeat=self.miss_heartbeat)
        block = zenoh.CongestionControl.BLOCK  # answers are never dropped for congestion
        self._pub_reading = zext.declare_advanced_publisher(
            self.session,
            k.data_reading,
            congestion_control=block,
            cache=cache,
            sample_miss_detection=miss,
            publisher_detection=True,
        )
        self._pub_rejection = zext.declare_advanced_publisher(
            self.session,
            k.data_rejection,
            congestion_control=block,
            cache=cache,
            sample_miss_detection=miss,
            publisher_detection=True,
        )
        self._pub_status = self.session.declare_publisher(k.status)
        self._token = self.session.liveliness().declare_token(k.alive_edge)
        self._queryable = self.session.declare_queryable(k.query_journal, self._on_query)
        # presence of the ground (its liveliness token): logged when it comes and goes
        self._ground_presence = self.session.liveliness().declare_subscriber(
            k.alive_ground, self._on_ground_alive, history=True
        )
        self._entities = [
            self._pub_reading,
            self._pub_rejection,
            self._pub_status,
            self._token,
            self._queryable,
            self._ground_presence,
        ]
        self.executor.start()
        for target, name in ((self._dispatch, "edge-dispatch"), (self._beat, "edge-heartbeat")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        self._subscriber = self.session.declare_subscriber(k.cmd_all, self._on_command)
        log.info("edge serving %s (journal %s)", k.base, self.executor.journal.path)

    def close(self) -> None:
        """Stop serving: unsubscribe, finish the request in progress, undeclare all, close."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        if self._subscriber is not None:
            self._undeclare(self._subscriber)
        self._stop.set()
        try:
            self._inbox.put_nowait(None)
        except queue.Full:
            pass
        for t in self._threads:
            t.join(5.0)
        self.executor.stop()
        with self._lock:
            entities, self._entities = self._entities, []
            self._pub_reading = self._pub_rejection = self._pub_status = None
        for e in reversed(entities):
            self._undeclare(e)
        try:
            self.session.close()
        except Exception:  # noqa: BLE001 - closing must not raise
            log.exception("closing the zenoh session failed")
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
                pub = self._pub_reading
            elif isinstance(msg, Rejection):
                pub = self._pub_rejection
            elif isinstance(msg, Status):
                pub = self._pub_status
            else:
                raise TypeError(f"edge does not publish {msg.KIND}")
            if pub is None:
                log.debug("not publishing %s: server closed", msg.KIND)
                return
            data = encode(msg)
            if self.protocol_log is not None:  # logged (and synced) before the ground can see it
                sync = not isinstance(msg, Status)
                self.protocol_log.log("sent", str(pub.key_expr), data, sync=sync)
            pub.put(data)

    def _on_command(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        channel = key.rsplit("/", 1)[-1] if key.startswith(self.keys.base + "/cmd/") else key
        payload = sample.payload.to_bytes()
        if self.protocol_log is not None:
            self.protocol_log.log("received", key, payload)
        if channel == "abort":
            self.executor.handle("abort", payload)
            return
        try:
            self._inbox.put_nowait((channel, payload))
        except queue.Full:
            log.error("command inbox full: dropping a %d-byte command on %s", len(payload), key)

    def _dispatch(self) -> None:
        while True:
            item = self._inbox.get()
            if item is None or self._stop.is_set():
                return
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
