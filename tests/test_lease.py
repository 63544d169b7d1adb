"""The instrument's lease at the edge (edge.lease), with the real executor, journal and
simulated driver, and a settable clock: one ground at a time commands the arm."""

from __future__ import annotations

import threading
import time
from pathlib import Path

from edge.executor import Executor
from edge.journal import Journal, read_records
from edge.lease import LeaseKeeper
from edge.sim_driver import SimDriver
from protocol.messages import (
    Abort,
    LeaseRequest,
    MeasureRequest,
    Message,
    Reading,
    Reason,
    Rejection,
    decode,
    encode,
)
from sim.scene import CircleShape, Scene

SCENE = Scene(CircleShape(12.0, 17.0, 4.0), sigma=0.1)


class Clock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


class Outbox:
    def __init__(self) -> None:
        self.msgs: list[Message] = []
        self.cv = threading.Condition()

    def __call__(self, msg: Message) -> None:
        with self.cv:
            self.msgs.append(msg)
            self.cv.notify_all()

    def answers(self, rid: str) -> list[Message]:
        with self.cv:
            return [m for m in self.msgs if getattr(m, "request_id", None) == rid
                    and isinstance(m, Reading | Rejection)]

    def wait_answer(self, rid: str, timeout: float = 10.0) -> Message:
        deadline = time.monotonic() + timeout
        with self.cv:
            while not self.answers(rid):
                assert time.monotonic() < deadline, f"no answer for {rid}"
                self.cv.wait(0.01)
            return self.answers(rid)[0]


def make(tmp_path: Path, clock: Clock, lease_s: float = 3.0):
    journal = Journal(tmp_path / "j")
    out = Outbox()
    lease = LeaseKeeper(journal, lease_s=lease_s, clock=clock)
    ex = Executor(SimDriver(SCENE, seed=1), journal, publish=out, lease=lease)
    ex.start()
    return ex, journal, lease, out


def measure(rid: str, sender: str, mission: str = "m") -> bytes:
    return encode(MeasureRequest(request_id=rid, x=12.0, y=17.0, mission=mission,
                                 sender=sender))


def test_a_lone_ground_acquires_the_lease_with_its_first_command(tmp_path: Path) -> None:
    clock = Clock()
    ex, journal, lease, out = make(tmp_path, clock)
    try:
        ex.handle("measure", measure("m.r00000", "ground/a"))
        assert isinstance(out.wait_answer("m.r00000"), Reading)
        assert lease.holder == "ground/a"
        clock.t += 2.0
        ex.handle("measure", measure("m.r00001", "ground/a"))  # renews
        clock.t += 2.0
        assert lease.holder == "ground/a"
        assert isinstance(out.wait_answer("m.r00001"), Reading)
    finally:
        ex.stop()
        journal.close()


def test_another_grounds_command_is_rejected_naming_the_holder(tmp_path: Path) -> None:
    clock = Clock()
    ex, journal, lease, out = make(tmp_path, clock)
    try:
        ex.handle("measure", measure("m.r00000", "ground/a"))
        out.wait_answer("m.r00000")
        ex.handle("measure", measure("m2.r00000", "ground/b", mission="m2"))
        rej = out.wait_answer("m2.r00000")
        assert isinstance(rej, Rejection) and rej.reason is Reason.LEASE_HELD
        assert "ground/a" in rej.message
        assert not journal.known("m2.r00000")  # never accepted, never executed
        assert ex.wait_idle(5.0)
        assert journal.n_readings == 1
    finally:
        ex.stop()
        journal.close()


def test_the_lease_passes_after_expiry_and_a_stale_request_is_journaled_never_run(
        tmp_path: Path) -> None:
    clock = Clock()
    ex, journal, lease, out = make(tmp_path, clock)
    try:
        ex.handle("measure", measure("m.r00000", "ground/a"))
        out.wait_answer("m.r00000")
        clock.t += 3.01  # a's lease expired: b may take it
        grant = lease.request(LeaseRequest(request_id="m.lease", mission="m", sender="ground/b"))
        assert grant.granted and grant.holder == "ground/b" and grant.epoch == 2
        ex.handle("measure", measure("m.r00001", "ground/a"))  # a's late request
        rej = out.wait_answer("m.r00001")
        assert isinstance(rej, Rejection) and rej.reason is Reason.LEASE_HELD
        assert "ground/b" in rej.message
        assert journal.lease_refused == {"m.r00001": "ground/a"}
        assert not journal.known("m.r00001")
        ex.handle("measure", measure("m.r00001", "ground/b"))
        assert ex.wait_idle(5.0)
        assert [type(m) for m in out.answers("m.r00001")] == [Rejection, Reading]
        assert journal.executions("m.r00001") == 1
        types = [r["t"] for r in read_records(tmp_path / "j")]
        assert types.count("lease") == 2 and "lease_end" in types and "lease_refused" in types
    finally:
        ex.stop()
        journal.close()


def test_a_restarted_edge_keeps_the_holder_until_expiry(tmp_path: Path) -> None:
    clock = Clock()
    journal = Journal(tmp_path / "j")
    lease = LeaseKeeper(journal, clock=clock)
    assert lease.request(LeaseRequest(request_id="x.l", mission="x", sender="ground/a")).granted
    journal.close()
    journal = Journal(tmp_path / "j")  # the edge restarts
    try:
        again = LeaseKeeper(journal, clock=clock)
        b = again.request(LeaseRequest(request_id="y.l", mission="y", sender="ground/b"))
        assert not b.granted and b.holder == "ground/a" and b.ttl_s > 2.9
        clock.t += 3.01
        b = again.request(LeaseRequest(request_id="y.l", mission="y", sender="ground/b"))
        assert b.granted and b.epoch == 2
    finally:
        journal.close()


def test_a_released_lease_is_free_at_once_and_an_emergency_stop_needs_none(
        tmp_path: Path) -> None:
    clock = Clock()
    ex, journal, lease, out = make(tmp_path, clock)
    try:
        assert lease.request(LeaseRequest(request_id="m.l", mission="m", sender="ground/a")).granted
        gone = lease.request(LeaseRequest(request_id="m.l", mission="m", sender="ground/a",
                                          release=True))
        assert not gone.granted and gone.holder == ""
        assert lease.request(LeaseRequest(request_id="n.l", mission="n", sender="ground/b")).granted
        ex.handle("abort", encode(Abort(request_id="e1", emergency=True, sender="ground/z")))
        assert ex.status().state.value == "stopped"
        # the Lease reply round-trips through the strict codec
        reply = lease.request(LeaseRequest(request_id="n.l", mission="n", sender="ground/b"))
        assert decode(encode(reply)) == reply
    finally:
        ex.stop()
        journal.close()


def test_a_mission_its_holder_stopped_is_refused_to_every_other_ground_also_after_a_restart(
        tmp_path: Path) -> None:
    from protocol.messages import MissionStop

    clock = Clock()
    ex, journal, lease, out = make(tmp_path, clock)
    try:
        assert lease.request(LeaseRequest(request_id="m.l", mission="m", sender="ground/a")).granted
        ex.handle("measure", measure("m.r00000", "ground/a"))
        out.wait_answer("m.r00000")
        ex.handle("mission", encode(MissionStop(request_id="m.stop", mission="m",
                                                sender="ground/a")))
        assert ex.wait_idle(5.0)
        assert lease.holder == ""  # released by the stop
        # a worker whose replica missed the end asks for the free lease: refused, not granted
        b = lease.request(LeaseRequest(request_id="m.l", mission="m", sender="ground/b"))
        assert not b.granted and b.holder == "" and "ended" in b.message
        assert "ground/a" in b.message
        # the cut-off former holder's late request (it held the lease before): refused,
        # journaled as stale, never run
        assert lease.request(LeaseRequest(request_id="n.l", mission="n", sender="ground/c")).granted
        lease.request(LeaseRequest(request_id="n.l", mission="n", sender="ground/c",
                                   release=True))
        ex.handle("measure", measure("m.r00001", "ground/c"))
        rej = out.wait_answer("m.r00001")
        assert isinstance(rej, Rejection) and rej.reason is Reason.LEASE_HELD
        assert "ended" in rej.message
        assert journal.lease_refused == {"m.r00001": "ground/c"}
        assert not journal.known("m.r00001")
        assert lease.holder == ""  # the refusal granted nothing
        # the ground that ended it may take it up again (a lone ground re-running its mission)
        ex.handle("measure", measure("m.r00001", "ground/a"))
        assert ex.wait_idle(5.0)
        assert journal.executions("m.r00001") == 1
    finally:
        ex.stop()
        journal.close()
    journal = Journal(tmp_path / "j")  # the edge restarts: the end is journaled
    try:
        again = LeaseKeeper(journal, clock=clock)
        clock.t += 10.0
        b = again.request(LeaseRequest(request_id="m.l", mission="m", sender="ground/b"))
        assert not b.granted and "ended" in b.message
    finally:
        journal.close()
