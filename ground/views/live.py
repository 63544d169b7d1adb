"""Live Foxglove view of a running mission: foxglove-sdk's WebSocket server on localhost.

:class:`LiveDisplay` is a mission observer.  It serves the display channels of
:mod:`ground.views.display` (the same messages the MCAP log holds) over the Foxglove WebSocket
protocol, so an operator can open Foxglove, connect to ``ws://127.0.0.1:<port>`` and watch the
field, the posterior hypotheses, the entropy map and the readings as they arrive.
foxglove-sdk's server speaks the subprotocol ``foxglove.sdk.v1`` only (the successor of
``foxglove.websocket.v1``, the same messages under a new name; a client offering only the old
name is refused with HTTP 400).

Channels: those every mission sends are advertised when the server starts, so a client can
subscribe before the first reading; the true shape only when the scene is known, and the
channels sent only sometimes (``/display/entropy_points``, ``/display/joints``) when their
first message is sent -- nothing is advertised that is never sent.  The scene channels are
latched: a client that subscribes late gets the last message of each (the field, the true
shape, the hypotheses, the readings so far, ...) at once instead of waiting for the next one,
or forever for the static ones; the ``/plot/*`` series are not repeated.  ``linger`` keeps the
server up that many seconds after the mission.  The server binds to 127.0.0.1 by default; pass
another ``host`` only on a trusted network (there is no authentication).
"""

from __future__ import annotations

import queue
import threading
import time
from typing import Any

import foxglove
from foxglove import messages as fm

from ground import records
from ground.logs.codec import plain
from ground.logs.reader import upgrade_config, upgrade_scene, upgrade_step
from ground.logs.schemas import plot_schema
from ground.views.display import DisplayMessage, DisplayState

DEFAULT_PORT = 8765
SUBSCRIBE_GRACE_S = 0.3
"""Seconds :meth:`LiveDisplay.on_start` waits after the first subscription for the others."""

_CHANNEL_TYPES: dict[str, type | None] = {
    records.TOPIC_FIELD: fm.SceneUpdate,
    records.TOPIC_TRUTH: fm.SceneUpdate,
    records.TOPIC_HYPOTHESES: fm.SceneUpdate,
    records.TOPIC_READINGS: fm.SceneUpdate,
    records.TOPIC_NEXT: fm.SceneUpdate,
    records.TOPIC_ENTROPY: fm.Grid,
    records.TOPIC_ARM: fm.FrameTransforms,
    records.TOPIC_PLOT_POSTERIOR: None,  # JSON, with its JSON Schema
    records.TOPIC_PLOT_READING: None,  # JSON, with its JSON Schema
}
"""The channels advertised at start (``/display/truth`` only with a known scene)."""

LATCHED = frozenset(t for t in records.DISPLAY_TOPICS if not t.startswith("/plot/"))
"""Topics whose last message a new subscriber gets at once."""


class _Listener:
    """foxglove ServerListener: remembers which topics have at least one subscriber, and queues
    each new subscription's topic (for the latched re-send)."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.subscribed: dict[str, int] = {}
        self.new: queue.SimpleQueue[str | None] = queue.SimpleQueue()

    def on_subscribe(self, client: Any, channel: Any) -> None:
        with self.cond:
            self.subscribed[channel.topic] = self.subscribed.get(channel.topic, 0) + 1
            self.cond.notify_all()
        self.new.put(channel.topic)

    def on_unsubscribe(self, client: Any, channel: Any) -> None:
        with self.cond:
            left = self.subscribed.get(channel.topic, 0) - 1
            if left > 0:
                self.subscribed[channel.topic] = left
            else:
                self.subscribed.pop(channel.topic, None)
            self.cond.notify_all()


class LiveDisplay:
    """A Foxglove WebSocket server showing a mission live; a mission observer.

    ``host``/``port``: where to listen (port 0 picks a free port; see :attr:`port`).
    ``wait_for_subscriber``: seconds :meth:`on_start` waits for a client to subscribe to
    anything (plus :data:`SUBSCRIBE_GRACE_S` for its other subscriptions) before the mission
    goes on (0: do not wait).  ``linger``: seconds the server keeps serving after the mission
    (so a viewer sees the end, and a late one still gets the latched channels): with it,
    :meth:`on_finish` leaves the server up and :meth:`close` waits that long first.
    ``scene``: plain description of the simulated scene (true shape), default the config's.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = DEFAULT_PORT, *,
                 name: str = "intelligent-instrument", wait_for_subscriber: float = 0.0,
                 linger: float = 0.0, scene: dict[str, Any] | None = None) -> None:
        self.context = foxglove.Context()
        self._listener = _Listener()
        self.wait_s = float(wait_for_subscriber)
        self.linger_s = float(linger)
        self._channels: dict[str, foxglove.Channel] = {}
        self._latest: dict[str, tuple[bytes, int]] = {}  # latched topic -> (data, log time)
        for topic, cls in _CHANNEL_TYPES.items():
            if topic == records.TOPIC_TRUTH and scene is None:
                continue
            if cls is not None:
                self._channel(topic, cls.get_schema(), "protobuf")
            else:
                js = plot_schema(topic)
                self._channel(topic, None if js is None else foxglove.Schema(
                    name=js[0], encoding="jsonschema", data=js[1]), "json")
        try:
            self.server = foxglove.start_server(
                name=name, host=host, port=port, context=self.context,
                server_listener=self._listener,
            )
        except RuntimeError as exc:  # FoxgloveError: Failed to bind port: ...
            why = str(exc).removeprefix("FoxgloveError: ")
            raise OSError(f"--foxglove-port: cannot serve the live view on {host}:{port}: "
                          f"{why}") from None
        self.host = host
        self.scene = upgrade_scene(plain(scene)) if scene is not None else None
        self._state: DisplayState | None = None
        self._closed = False
        self._lock = threading.Lock()
        self._resender = threading.Thread(target=self._resend_latched, name="live-latch",
                                          daemon=True)
        self._resender.start()

    @property
    def port(self) -> int:
        """The TCP port the server listens on."""
        return int(self.server.port)

    @property
    def closed(self) -> bool:
        """True once the server has been stopped."""
        return self._closed

    @property
    def url(self) -> str:
        """``ws://host:port`` to give Foxglove's "Open connection"."""
        return f"ws://{self.host}:{self.port}"

    def _channel(self, topic: str, schema: Any, message_encoding: str) -> foxglove.Channel:
        """The channel of ``topic``, advertised on first use."""
        ch = self._channels.get(topic)
        if ch is None:
            ch = foxglove.Channel(topic, schema=schema, message_encoding=message_encoding,
                                  context=self.context)
            self._channels[topic] = ch
        return ch

    def send(self, msg: DisplayMessage, log_time_ns: int | None = None) -> None:
        """Publish one display message to every subscribed client."""
        if self._closed:
            return
        schema = None
        if msg.schema_name:
            schema = foxglove.Schema(name=msg.schema_name, encoding=msg.schema_encoding,
                                     data=msg.schema_data)
        ch = self._channel(msg.topic, schema, msg.message_encoding)
        t = log_time_ns if log_time_ns is not None else time.time_ns()
        if msg.topic in LATCHED:
            self._latest[msg.topic] = (msg.data, t)
        ch.log(msg.data, log_time=t)

    def _resend_latched(self) -> None:
        """Give each new subscriber the last message of a latched topic (every subscriber of
        that channel gets it again: a SceneUpdate of the same entities changes nothing)."""
        while True:
            topic = self._listener.new.get()
            if topic is None or self._closed:
                return
            last = self._latest.get(topic)
            ch = self._channels.get(topic)
            if last is not None and ch is not None:
                ch.log(last[0], log_time=last[1])

    def wait_subscribed(self, timeout: float, topic: str | None = None) -> bool:
        """Wait up to ``timeout`` s for a subscriber (to ``topic``, or to any channel)."""
        deadline = time.monotonic() + timeout
        with self._listener.cond:
            while True:
                subs = self._listener.subscribed
                if (topic in subs) if topic is not None else bool(subs):
                    return True
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._listener.cond.wait(left)

    # ------------------------------------------------------------------ observer

    def on_start(self, config: Any) -> None:
        """Show the field and truth; optionally wait for a viewer to subscribe."""
        cfg = upgrade_config(plain(config))
        with self._lock:
            self._state = DisplayState.from_config(cfg if isinstance(cfg, dict) else {},
                                                   self.scene)
            now = time.time_ns()
            msgs = self._state.on_start(now)
        if self.wait_s > 0 and self.wait_subscribed(self.wait_s):
            time.sleep(SUBSCRIBE_GRACE_S)  # a viewer subscribes to its panels' topics in a burst
        for m in msgs:
            self.send(m, now)

    def on_step(self, step: Any) -> None:
        """Show hypotheses, entropy map and next point of one step."""
        if self._state is None:
            return
        now = time.time_ns()
        with self._lock:
            msgs = self._state.on_step(upgrade_step(plain(step)), now)
        for m in msgs:
            self.send(m, now)

    def on_reading(self, n: int, measurement: Any) -> None:
        """Show reading ``n``."""
        if self._state is None:
            return
        rec = plain(measurement)
        rec = {"n": int(n), **(rec if isinstance(rec, dict) else {"value": rec})}
        now = time.time_ns()
        with self._lock:
            msgs = self._state.on_reading(rec, now)
        for m in msgs:
            self.send(m, now)

    def on_finish(self, result: Any) -> None:
        """Stop the server, unless it lingers (then :meth:`close` does, after ``linger``)."""
        if self.linger_s <= 0:
            self.close()

    def close(self) -> None:
        """Keep serving ``linger`` seconds (if the server still runs), then stop it
        (idempotent)."""
        if self._closed:
            return
        try:
            if self.linger_s > 0:
                time.sleep(self.linger_s)
        finally:
            self._closed = True
            self._listener.new.put(None)
            self.server.stop()

    def __enter__(self) -> LiveDisplay:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
