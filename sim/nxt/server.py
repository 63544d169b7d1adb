"""The emulator's servers: the brick over TCP as ``nxt-server`` relays it, and a control port.

**Brick port** (nxt-python's ``socket`` backend, ``nxt.locator.find(server_host=...,
server_port=...)``): the client sends raw telegrams; ``0x98`` asks for the connection type (the
emulator answers ``usb`` by default, so nxt-python calls the link ``ipusb``), ``0x99`` closes.
Telegrams whose type byte asks for a reply are answered with the reply telegram.  Unlike
``nxt-server``, which takes each ``recv`` as one telegram, the emulator splits the byte stream
by the telegrams' known lengths (a no-reply ``SETOUTPUTSTATE`` and the next command can arrive
in one TCP segment).  One client at a time, as ``nxt-server``.

**Control port** (one command per line, one JSON line back), for tests and demonstrations:

* ``status`` -- motors (tacho counts, shaft angles, speeds), joints, sensor position, battery,
  readings and telegrams so far, faults pending;
* ``timeout N`` -- the next N telegrams that want a reply get none (a lost reply: the brick
  executed the command; the connection stays up);
* ``disconnect S`` -- the client's connection is closed and the brick port refuses connections
  for S wall seconds (the brick switched off its radio, or the cable was pulled);
* ``stall PORT S`` -- motor PORT (A, B or C) cannot turn for S wall seconds (an obstacle);
* ``battery MV`` -- the battery voltage, mV (the firmware reports it, motors slow with it);
* ``ambient X`` -- the ambient light (0 dark, 0.3 default, 1 bright);
* ``quit`` -- closes this control connection.

``speed``: simulated seconds per wall second for the motors (10 makes every move ten times
faster; the firmware's timing -- 1 ms ticks, 20 ms invalid-data time -- scales with it).
"""

from __future__ import annotations

import json
import logging
import socket
import threading
import time
from typing import Any

from sim.nxt.firmware import NO_REPLY, Brick, telegram_length
from sim.nxt.world import World

log = logging.getLogger("sim.nxt")

PORTS = {"A": 0, "B": 1, "C": 2}


class Emulator:
    """A brick over a world, its clock, its faults, and its two TCP servers.

    ``host``/``port``: the brick port (0 = a free one); ``control_port``: the control port
    (0 = a free one, None = none); ``speed``: simulated seconds per wall second;
    ``connection_type``: what ``0x98`` answers (``usb`` or ``bluetooth``).
    """

    def __init__(self, world: World, *, host: str = "127.0.0.1", port: int = 0,
                 control_port: int | None = 0, speed: float = 1.0,
                 connection_type: str = "usb", name: str = "NXT") -> None:
        if not speed > 0:
            raise ValueError(f"emulator: speed must be > 0, got {speed}")
        self.world = world
        self.brick = Brick(world, name=name)
        self.host = host
        self.speed = float(speed)
        self.connection_type = connection_type
        self.lock = threading.RLock()
        self._t0 = time.monotonic()
        self._drop_replies = 0
        self._refuse_until = 0.0
        self._closing = False
        self._client: socket.socket | None = None
        self.connections = 0
        self.dropped = 0
        self._listener = self._listen(port)
        self.port = self._listener.getsockname()[1]
        self._control: socket.socket | None = None
        self.control_port: int | None = None
        if control_port is not None:
            self._control = socket.create_server((host, control_port))
            self.control_port = self._control.getsockname()[1]
        self._threads: list[threading.Thread] = []

    # ------------------------------------------------------------------ lifecycle

    def _listen(self, port: int) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind((self.host, port))
        s.listen(1)
        s.settimeout(0.2)
        return s

    def start(self) -> Emulator:
        """Serve both ports in background threads; returns self."""
        for target in (self._serve_brick, self._serve_control):
            t = threading.Thread(target=target, name=f"nxt-{target.__name__}", daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def close(self) -> None:
        """Stop serving and close every socket (idempotent)."""
        self._closing = True
        for s in (self._listener, self._control, self._client):
            if s is not None:
                try:
                    s.close()
                except OSError:
                    pass
        for t in self._threads:
            t.join(timeout=2)

    def __enter__(self) -> Emulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def now(self) -> float:
        """Simulated time, s."""
        return (time.monotonic() - self._t0) * self.speed

    # ------------------------------------------------------------------ faults and status

    def command(self, line: str) -> dict[str, Any]:
        """Run one control command (see the module docstring); returns the JSON reply."""
        words = line.split()
        if not words:
            return {"ok": False, "error": "empty command"}
        cmd, args = words[0].lower(), words[1:]
        try:
            with self.lock:
                if cmd == "status":
                    return {"ok": True, **self.status()}
                if cmd == "timeout":
                    self._drop_replies += int(args[0]) if args else 1
                elif cmd == "disconnect":
                    self._refuse_until = time.monotonic() + float(args[0])
                    self._drop_client()
                elif cmd == "stall":
                    port = PORTS[args[0].upper()]
                    self.brick.advance(self.now())
                    self.world.motors[port].blocked_until = self.now() + float(args[1]) * self.speed
                elif cmd == "battery":
                    self.world.battery_mv = float(args[0])
                elif cmd == "ambient":
                    self.world.light.ambient = float(args[0])
                else:
                    return {"ok": False, "error": f"unknown command {cmd!r}"}
        except (IndexError, KeyError, ValueError) as exc:
            return {"ok": False, "error": f"bad arguments for {cmd}: {exc}"}
        log.warning("fault injected: %s", line.strip())
        return {"ok": True}

    def status(self) -> dict[str, Any]:
        """Plain-data state of the brick and the world."""
        with self.lock:
            self.brick.advance(self.now())
            w = self.world
            x, y, z = w.sensor_position()
            return {
                "time": self.brick.t,
                "counts": [self.brick.counts(i) for i in range(3)],
                "theta": [m.theta for m in w.motors],
                "omega": [m.omega for m in w.motors],
                "run_state": [o.state for o in self.brick.outputs],
                "joints": list(w.joints()),
                "sensor": [x, y, z],
                "battery_mv": w.battery_mv,
                "readings": w.readings,
                "telegrams": self.brick.telegrams,
                "unknown_telegrams": self.brick.unknown,
                "connections": self.connections,
                "dropped_replies": self.dropped,
                "pending_timeouts": self._drop_replies,
                "refusing": time.monotonic() < self._refuse_until,
            }

    def _drop_client(self) -> None:
        c, self._client = self._client, None
        if c is not None:
            try:
                c.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
            c.close()

    # ------------------------------------------------------------------ brick port

    def _serve_brick(self) -> None:
        while not self._closing:
            if time.monotonic() < self._refuse_until:
                if self._listener.fileno() >= 0:
                    self._listener.close()  # connections are refused while "switched off"
                time.sleep(0.05)
                continue
            if self._listener.fileno() < 0:
                try:
                    self._listener = self._listen(self.port)
                except OSError:
                    time.sleep(0.1)
                    continue
            try:
                conn, _ = self._listener.accept()
            except (TimeoutError, OSError):
                continue
            conn.settimeout(None)  # blocking, whatever the process's default timeout
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self.lock:
                self._client = conn
                self.connections += 1
            try:
                self._serve_client(conn)
            finally:
                with self.lock:
                    if self._client is conn:
                        self._client = None
                try:
                    conn.close()
                except OSError:
                    pass

    def _serve_client(self, conn: socket.socket) -> None:
        buf = b""
        while not self._closing:
            try:
                data = conn.recv(1024)
            except OSError:
                return
            if not data:
                return
            buf += data
            while buf:
                code = buf[0]
                if code == 0x98:
                    buf = buf[1:]
                    conn.sendall(self.connection_type.encode("ascii"))
                    continue
                if code == 0x99:
                    return
                n = telegram_length(buf)
                if n is None:  # unknown opcode: the rest of what arrived, as nxt-server does
                    n = len(buf)
                if len(buf) < n:
                    break  # wait for the rest
                tgram, buf = buf[:n], buf[n:]
                reply = self._execute(tgram)
                if reply is not None:
                    try:
                        conn.sendall(reply)
                    except OSError:
                        return

    def _execute(self, tgram: bytes) -> bytes | None:
        with self.lock:
            self.brick.advance(self.now())
            reply = self.brick.handle(tgram)
            wants = not tgram[0] & NO_REPLY and tgram[0] & 0x7F in (0x00, 0x01)
            if wants and self._drop_replies > 0:
                self._drop_replies -= 1
                self.dropped += 1
                return None
            return reply

    # ------------------------------------------------------------------ control port

    def _serve_control(self) -> None:
        if self._control is None:
            return
        self._control.settimeout(0.2)
        while not self._closing:
            try:
                conn, _ = self._control.accept()
            except (TimeoutError, OSError):
                continue
            threading.Thread(target=self._control_client, args=(conn,), daemon=True).start()

    def _control_client(self, conn: socket.socket) -> None:
        with conn, conn.makefile("rw", encoding="utf-8", newline="\n") as f:
            for line in f:
                if line.strip().lower() == "quit" or self._closing:
                    return
                f.write(json.dumps(self.command(line)) + "\n")
                f.flush()


def control(port: int, line: str, host: str = "127.0.0.1", timeout_s: float = 5.0) -> dict:
    """Send one command to an emulator's control port; its JSON reply."""
    with socket.create_connection((host, port), timeout=timeout_s) as s, s.makefile(
            "rw", encoding="utf-8", newline="\n") as f:
        f.write(line.strip() + "\n")
        f.flush()
        return json.loads(f.readline())
