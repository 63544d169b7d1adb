"""The edge as a real process over a real Zenoh router: serving, bad input, SIGKILL + restart.

Every test opens its own router on a free loopback port (multicast scouting off, so concurrent
test runs do not meet), starts ``python -m edge`` processes, and tears all of them down.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import msgpack
import pytest
import zenoh
import zenoh.ext as zext

from edge.journal import read_records
from protocol.keys import Keys, journal_selector, keys
from protocol.messages import (
    Abort,
    EdgeState,
    MeasureBatch,
    MeasureRequest,
    Reading,
    Reason,
    Rejection,
    Reset,
    Status,
    Target,
    decode,
    encode,
)

pytestmark = pytest.mark.slow
REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def config(mode: str, *, listen: str | None = None, connect: str | None = None) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    if listen:
        c.insert_json5("listen/endpoints", json.dumps([listen]))
    if connect:
        c.insert_json5("connect/endpoints", json.dumps([connect]))
    return c


@pytest.fixture
def router() -> Iterator[str]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = zenoh.open(config("router", listen=endpoint))
    try:
        yield endpoint
    finally:
        session.close()


class Ground:
    """A minimal ground: publishes commands, collects readings, rejections and statuses."""

    def __init__(self, endpoint: str, k: Keys) -> None:
        self.k = k
        self.session = zenoh.open(config("client", connect=endpoint))
        self.cv = threading.Condition()
        self.readings: list[Reading] = []
        self.rejections: list[Rejection] = []
        self.statuses: list[Status] = []
        history = zext.HistoryConfig(detect_late_publishers=True, max_samples=1000)
        recovery = zext.RecoveryConfig(heartbeat=True)
        self.subs = [
            zext.declare_advanced_subscriber(
                self.session,
                k.data_all,
                self._on_data,
                history=history,
                recovery=recovery,
                subscriber_detection=True,
            ),
            self.session.declare_subscriber(k.status, self._on_status),
        ]
        self.pubs = {
            name: self.session.declare_publisher(
                getattr(k, f"cmd_{name}"), congestion_control=zenoh.CongestionControl.BLOCK
            )
            for name in ("measure", "mission", "abort")
        }

    def _on_data(self, sample: zenoh.Sample) -> None:
        msg = decode(sample.payload.to_bytes(), (Reading, Rejection))
        with self.cv:
            (self.readings if isinstance(msg, Reading) else self.rejections).append(msg)
            self.cv.notify_all()

    def _on_status(self, sample: zenoh.Sample) -> None:
        msg = decode(sample.payload.to_bytes(), Status)
        with self.cv:
            self.statuses.append(msg)
            self.cv.notify_all()

    def send(self, channel: str, payload: bytes) -> None:
        self.pubs[channel].put(payload)

    def wait(self, pred: Callable[[], object], timeout: float = 45.0) -> object:
        deadline = time.monotonic() + timeout
        with self.cv:
            while True:
                value = pred()
                if value:
                    return value
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AssertionError("timed out waiting for the edge")
                self.cv.wait(left)

    def reading(self, rid: str, n: int = 1, timeout: float = 45.0) -> list[Reading]:
        return self.wait(  # type: ignore[return-value]
            lambda: (r := [m for m in self.readings if m.request_id == rid])[n - 1 :] and r,
            timeout,
        )

    def rejection(self, pred: Callable[[Rejection], bool], timeout: float = 45.0) -> Rejection:
        return self.wait(  # type: ignore[return-value]
            lambda: next((m for m in self.rejections if pred(m)), None), timeout
        )

    def edge_alive(self) -> bool:
        replies = self.session.liveliness().get(self.k.alive_edge, timeout=2.0)
        return any(r.ok is not None for r in replies)

    def close(self) -> None:
        for e in [*self.subs, *self.pubs.values()]:
            e.undeclare()
        self.session.close()


class EdgeProcess:
    """``python -m edge`` in a subprocess; waits for its ready line."""

    def __init__(self, endpoint: str, instrument: str, journal: Path, *extra: str) -> None:
        self.log = journal.with_suffix(f".{time.monotonic_ns()}.log")
        self._log = open(self.log, "wb")  # noqa: SIM115 - closed in stop()
        cmd = [
            sys.executable,
            "-m",
            "edge",
            "--connect",
            endpoint,
            "--instrument",
            instrument,
            "--journal",
            str(journal),
            "--heartbeat",
            "0.2",
            "--seed",
            "3",
            *extra,
        ]
        env = dict(os.environ, PYTHONPATH=str(REPO))
        self.proc = subprocess.Popen(
            cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=self._log, env=env
        )
        line = self._readline(30.0)
        if not line.startswith(b"edge ready"):
            self.stop()
            raise AssertionError(f"edge did not start: {line!r}\n{self.log.read_text()}")

    def _readline(self, timeout: float) -> bytes:
        out: list[bytes] = []
        t = threading.Thread(target=lambda: out.append(self.proc.stdout.readline()), daemon=True)
        t.start()
        t.join(timeout)
        return out[0] if out else b""

    def kill(self) -> None:
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(10)
        self._log.close()

    def stop(self, timeout: float = 15.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
                raise AssertionError(f"edge ignored SIGTERM\n{self.log.read_text()}") from None
        self._log.close()
        return self.proc.returncode


@pytest.fixture
def edges() -> Iterator[list[EdgeProcess]]:
    started: list[EdgeProcess] = []
    try:
        yield started
    finally:
        for e in started:
            if e.proc.poll() is None:
                e.proc.kill()
                e.proc.wait(5)


@pytest.fixture
def ground_factory(router: str) -> Iterator[Callable[[Keys], Ground]]:
    grounds: list[Ground] = []

    def make(k: Keys) -> Ground:
        g = Ground(router, k)
        grounds.append(g)
        return g

    try:
        yield make
    finally:
        for g in grounds:
            g.close()


def journal_counts(path: Path) -> tuple[dict[str, int], dict[str, int]]:
    """(readings per request id, started records per request id) from the journal file."""
    readings: dict[str, int] = {}
    started: dict[str, int] = {}
    for rec in read_records(path):
        if rec["t"] == "answer" and rec["kind"] == "reading":
            readings[rec["rid"]] = readings.get(rec["rid"], 0) + 1
        elif rec["t"] == "started":
            started[rec["rid"]] = started.get(rec["rid"], 0) + 1
    return readings, started


def test_edge_serves_over_zenoh(router, edges, ground_factory, tmp_path) -> None:
    k = keys("zt-serve")
    g = ground_factory(k)
    journal = tmp_path / "edge.journal"
    edge = EdgeProcess(router, k.instrument, journal)
    edges.append(edge)
    g.wait(lambda: g.edge_alive())
    g.wait(lambda: g.statuses)

    g.send("measure", encode(MeasureRequest(mission="m1", request_id="r1", x=12.0, y=17.0)))
    (r1,) = g.reading("r1")
    assert (r1.target_x, r1.target_y) == (12.0, 17.0)
    assert abs(r1.x - 12.0) < 1e-6 and abs(r1.y - 17.0) < 1e-6
    assert r1.mission == "m1" and not r1.replay and r1.move_time > 0
    assert r1.sender.startswith("edge/zt-serve/")

    # duplicate: the same reading again, from the journal, without a second move
    g.send("measure", encode(MeasureRequest(mission="m1", request_id="r1", x=12.0, y=17.0)))
    first, again = g.reading("r1", n=2)
    assert again.replay and again.value == first.value and again.joints == first.joints
    assert again.t_read == first.t_read and again.seq > first.seq

    # garbage, wrong version, NaN, off field, unreachable-by-conflict: rejected, edge keeps serving
    g.send("measure", b"\x00\xffnot msgpack")
    g.rejection(lambda m: m.reason == Reason.MALFORMED and m.request_id == "")
    bad_version = msgpack.unpackb(encode(MeasureRequest(request_id="rv", x=1.0, y=1.0)))
    bad_version["v"] = 99
    g.send("measure", msgpack.packb(bad_version))
    g.rejection(lambda m: m.reason == Reason.BAD_VERSION and m.request_id == "rv")
    nan = dict(bad_version, v=1, x=float("nan"), request_id="rn")
    g.send("measure", msgpack.packb(nan))
    g.rejection(lambda m: m.reason == Reason.MALFORMED and m.request_id == "rn")
    g.send("measure", b"\x80" * (300 * 1024))  # oversize
    g.rejection(lambda m: m.reason == Reason.OVERSIZE)
    g.send("measure", encode(MeasureRequest(request_id="off", x=25.0, y=3.0)))
    off = g.rejection(lambda m: m.request_id == "off")
    assert off.reason == Reason.OFF_FIELD and "outside the field" in off.message
    g.send("measure", encode(MeasureRequest(request_id="r1", x=3.0, y=3.0)))
    g.rejection(lambda m: m.request_id == "r1" and m.reason == Reason.DUPLICATE_CONFLICT)
    g.send("mission", encode(MeasureRequest(request_id="wrongkey", x=3.0, y=3.0)))
    g.rejection(lambda m: m.request_id == "wrongkey" and m.reason == Reason.UNEXPECTED_KIND)

    # still serving: a batch, answered in order
    batch = MeasureBatch(
        mission="m1",
        points=tuple(Target(request_id=f"b{i}", x=2.0 + 4 * i, y=5.0 + 5 * i) for i in range(3)),
    )
    g.send("measure", encode(batch))
    g.reading("b2")
    order = [m.request_id for m in g.readings if m.request_id.startswith("b")]
    assert order == ["b0", "b1", "b2"]

    # journal query: every answer of mission m1 (consolidation NONE: replies share one key)
    replies = g.session.get(
        journal_selector(k.instrument, mission="m1"),
        timeout=5.0,
        consolidation=zenoh.ConsolidationMode.NONE,
    )
    got = [decode(r.ok.payload.to_bytes()) for r in replies if r.ok is not None]
    assert [m.request_id for m in got] == ["r1", "b0", "b1", "b2"]
    assert all(m.replay for m in got) and got[0].value == first.value
    t0 = time.monotonic()
    replies = list(g.session.get(journal_selector(k.instrument, ids=["nope"]), timeout=5.0))
    assert replies == [] and time.monotonic() - t0 < 2.0  # the query was dropped promptly

    # emergency stop latches; reset clears it
    g.send("abort", encode(Abort(request_id="a1", emergency=True, message="test")))
    g.wait(lambda: g.statuses[-1].state == EdgeState.STOPPED)
    g.send("measure", encode(MeasureRequest(request_id="r2", x=5.0, y=5.0)))
    g.rejection(lambda m: m.request_id == "r2" and m.reason == Reason.STOPPED)
    g.send("abort", encode(Reset(request_id="reset1")))
    g.wait(lambda: g.statuses[-1].state == EdgeState.IDLE)
    g.send("measure", encode(MeasureRequest(request_id="r2", x=5.0, y=5.0)))
    g.reading("r2")

    readings, _ = journal_counts(journal)
    assert readings == {"r1": 1, "b0": 1, "b1": 1, "b2": 1, "r2": 1}
    assert edge.stop() == 0
    g.wait(lambda: not g.edge_alive(), timeout=10)


def test_sigkill_between_accept_and_answer(router, edges, ground_factory, tmp_path) -> None:
    """Killed mid-move with a second request queued: after restart each is executed once."""
    k = keys("zt-kill")
    g = ground_factory(k)
    journal = tmp_path / "edge.journal"
    # time scale 1: each request takes ~1.9 s of real arm motion, so the kill lands mid-move
    edge = EdgeProcess(router, k.instrument, journal, "--time-scale", "1.0")
    edges.append(edge)
    g.wait(lambda: g.edge_alive())
    req1 = MeasureRequest(mission="mk", request_id="k1", x=18.0, y=28.0)
    req2 = MeasureRequest(mission="mk", request_id="k2", x=2.0, y=2.0)
    deadline = time.monotonic() + 15
    next_send = 0.0
    while journal_counts(journal)[1].get("k1", 0) == 0 or not any(
        r["t"] == "accepted" and r["rid"] == "k2" for r in read_records(journal)
    ):
        assert time.monotonic() < deadline, "edge never started k1"
        if time.monotonic() >= next_send:
            # A ground retries with the same ids until the edge has them (a put can race the
            # router's propagation of the edge's subscriber); the edge ignores the duplicates.
            g.send("measure", encode(req1))
            g.send("measure", encode(req2))
            next_send = time.monotonic() + 1.0
        time.sleep(0.01)
    edge.kill()  # k1 is between accepted/started and answered; k2 is accepted, not started
    readings, started = journal_counts(journal)
    assert readings == {} and started == {"k1": 1}
    assert g.readings == []

    edge2 = EdgeProcess(router, k.instrument, journal)
    edges.append(edge2)
    g.wait(lambda: g.edge_alive())
    # the ground retries with the same ids, as it does until it has a reading
    for req in (req1, req2):
        g.send("measure", encode(req))
    r1 = g.reading("k1")
    r2 = g.reading("k2")
    assert len({m.value for m in r1}) == 1 and len({m.value for m in r2}) == 1
    readings, started = journal_counts(journal)
    assert readings == {"k1": 1, "k2": 1}  # exactly once each
    assert started == {"k1": 2, "k2": 1}  # k1 was retried after the interrupted attempt

    # killed after answering: a retry after restart is answered from the journal
    g.send("measure", encode(MeasureRequest(mission="mk", request_id="k3", x=10.0, y=10.0)))
    (r3,) = g.reading("k3")
    edge2.kill()
    edge3 = EdgeProcess(router, k.instrument, journal)
    edges.append(edge3)
    g.wait(lambda: g.edge_alive())
    g.send("measure", encode(MeasureRequest(mission="mk", request_id="k3", x=10.0, y=10.0)))
    _, again = g.reading("k3", n=2)
    assert again.replay and again.value == r3.value
    readings, started = journal_counts(journal)
    assert readings == {"k1": 1, "k2": 1, "k3": 1} and started["k3"] == 1
    assert edge3.stop() == 0


def test_reading_published_while_router_down_reaches_the_ground(edges, tmp_path) -> None:
    """The edge starts before its router; the router dies mid-request and comes back: the
    reading published meanwhile reaches the ground's advanced subscriber (cache + recovery)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    k = keys("zt-outage")
    journal = tmp_path / "edge.journal"
    edge = EdgeProcess(endpoint, k.instrument, journal, "--time-scale", "1.0")  # no router yet
    edges.append(edge)
    router = zenoh.open(config("router", listen=endpoint))
    g = Ground(endpoint, k)
    try:
        g.wait(lambda: g.edge_alive())
        g.send("measure", encode(MeasureRequest(request_id="o1", x=18.0, y=28.0)))
        deadline = time.monotonic() + 10
        while journal_counts(journal)[1].get("o1", 0) == 0:
            assert time.monotonic() < deadline
            time.sleep(0.01)
        router.close()  # the client ground is cut off while the arm moves and reads
        while journal_counts(journal)[0].get("o1", 0) == 0:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        assert g.readings == []
        router = zenoh.open(config("router", listen=endpoint))
        (r,) = g.reading("o1", timeout=20.0)
        assert not r.replay and journal_counts(journal)[0] == {"o1": 1}
        assert edge.stop() == 0
    finally:
        g.close()
        router.close()
