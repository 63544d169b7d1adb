"""The executor with the simulated driver, without Zenoh: validation, ordering, duplicates,
abort and emergency stop, recovery from the journal."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import msgpack
import pytest

from edge.driver import Driver, DriverError, TransientDriverError
from edge.executor import Executor
from edge.journal import Accepted, Journal
from edge.sim_driver import SimDriver
from protocol.kinematics import ArmGeometry, Kinematics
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
    Status,
    Target,
    encode,
)
from sim.scene import CircleShape, Scene


class Outbox:
    def __init__(self) -> None:
        self.msgs: list[Message] = []
        self.cv = threading.Condition()

    def __call__(self, msg: Message) -> None:
        with self.cv:
            self.msgs.append(msg)
            self.cv.notify_all()

    def of(self, cls: type) -> list:
        with self.cv:
            return [m for m in self.msgs if isinstance(m, cls)]

    def wait(self, pred, timeout: float = 10.0):
        deadline = time.monotonic() + timeout
        with self.cv:
            while not (v := pred()):
                left = deadline - time.monotonic()
                assert left > 0, "timed out"
                self.cv.wait(min(left, 0.005))  # also polls conditions nobody notifies
            return v


SCENE = Scene(CircleShape(12.0, 17.0, 4.0), sigma=0.1)


def make(tmp_path: Path, *, time_scale: float = 0.0, seed: int = 1, name: str = "j", **kw):
    out = Outbox()
    journal = Journal(tmp_path / name)
    driver = SimDriver(SCENE, seed=seed, time_scale=time_scale)
    ex = Executor(driver, journal, publish=out, **kw)
    ex.start()
    return ex, driver, journal, out


def measure(rid: str, x: float, y: float, **kw) -> bytes:
    return encode(MeasureRequest(request_id=rid, x=x, y=y, **kw))


def test_reading_contents_and_duplicate_from_journal(tmp_path: Path) -> None:
    ex, drv, j, out = make(tmp_path)
    ex.handle("measure", measure("r1", 12.0, 17.0, mission="m"))
    ex.wait_idle()
    (r,) = out.of(Reading)
    kin = Kinematics()
    assert r.request_id == "r1" and r.mission == "m" and not r.replay
    assert r.joints == pytest.approx(kin.inverse(12.0, 17.0))
    assert r.motors == pytest.approx(kin.motor_rotations(r.joints))
    assert abs(r.x - 12.0) < 1e-9 and abs(r.y - 17.0) < 1e-9
    assert r.move_time == pytest.approx(kin.move_time(None, (12, 17)) * 2)
    assert r.t_received <= r.t_read and abs(r.value - 1.0) < 0.5
    moves = drv.arm.moves
    for _ in range(3):
        ex.handle("measure", measure("r1", 12.0, 17.0, mission="m"))
    ex.wait_idle()
    again = out.of(Reading)[1:]
    assert len(again) == 3 and all(a.replay for a in again)
    assert all(a.value == r.value and a.t_read == r.t_read for a in again)
    assert drv.arm.moves == moves and j.executions("r1") == 1 and drv.reads == 1
    ex.stop()


def test_invalid_commands_rejected_and_serving_continues(tmp_path: Path) -> None:
    ex, drv, j, out = make(tmp_path)
    wire = msgpack.unpackb(measure("ok", 1.0, 1.0))
    cases = [
        ("measure", b"", Reason.MALFORMED, ""),
        ("measure", b"\xc1\xc1", Reason.MALFORMED, ""),
        ("measure", msgpack.packb([1, 2]), Reason.MALFORMED, ""),
        ("measure", msgpack.packb(dict(wire, v=2, request_id="v2")), Reason.BAD_VERSION, "v2"),
        (
            "measure",
            msgpack.packb(dict(wire, x=float("inf"), request_id="inf")),
            Reason.MALFORMED,
            "inf",
        ),
        (
            "measure",
            msgpack.packb(dict(wire, kind="zap", request_id="zap")),
            Reason.UNEXPECTED_KIND,
            "zap",
        ),
        ("mission", measure("wk", 1.0, 1.0), Reason.UNEXPECTED_KIND, "wk"),
        ("teleport", measure("ch", 1.0, 1.0), Reason.UNEXPECTED_KIND, ""),
        ("measure", measure("off", -0.1, 5.0), Reason.OFF_FIELD, "off"),
        ("measure", measure("off2", 5.0, 30.5), Reason.OFF_FIELD, "off2"),
    ]
    for channel, payload, reason, rid in cases:
        ex.handle(channel, payload)
        last = out.of(Rejection)[-1]
        assert (last.reason, last.request_id) == (reason, rid), (channel, payload)
        assert last.message
    assert drv.arm.moves == 0
    ex.handle("measure", measure("ok", 1.0, 1.0))
    ex.wait_idle()
    assert [r.request_id for r in out.of(Reading)] == ["ok"]
    # a permanent rejection is journaled: a duplicate gets it again; a conflicting reuse is refused
    ex.handle("measure", measure("off", -0.1, 5.0))
    assert out.of(Rejection)[-1].replay and out.of(Rejection)[-1].reason == Reason.OFF_FIELD
    ex.handle("measure", measure("ok", 2.0, 1.0))
    assert out.of(Rejection)[-1].reason == Reason.DUPLICATE_CONFLICT
    assert j.executions("ok") == 1
    ex.stop()


def test_unreachable_target_on_the_field(tmp_path: Path) -> None:
    # a short arm that cannot reach the far side of the field
    kin = Kinematics(ArmGeometry(l1=12.0, l2=12.0))
    ex, drv, j, out = make(tmp_path, kinematics=kin)
    ex.handle("measure", measure("far", 20.0, 30.0))
    (rej,) = out.of(Rejection)
    assert rej.reason == Reason.OUT_OF_REACH and "reach" in rej.message
    stiff = Kinematics(ArmGeometry(base_limits=(-20.0, 20.0)))
    ex2, _, _, out2 = make(tmp_path, kinematics=stiff, name="j2")
    ex2.handle("measure", measure("side", 1.0, 1.0))
    assert out2.of(Rejection)[0].reason == Reason.JOINT_LIMIT
    assert drv.arm.moves == 0
    ex.stop()
    ex2.stop()


def test_batch_in_order_one_at_a_time(tmp_path: Path) -> None:
    ex, drv, j, out = make(tmp_path)
    pts = tuple(Target(request_id=f"b{i}", x=float(i), y=float(2 * i)) for i in range(10))
    ex.handle("measure", encode(MeasureBatch(mission="m", points=pts, motion=Motion.DIRECT)))
    ex.wait_idle()
    got = out.of(Reading)
    assert [r.request_id for r in got] == [f"b{i}" for i in range(10)]
    assert all(r.motion == Motion.DIRECT for r in got)
    # direct moves: each priced from the previous point
    kin = Kinematics()
    assert got[3].move_time == pytest.approx(kin.move_time((2.0, 4.0), (3.0, 6.0)))
    assert drv.arm.moves == 10
    statuses = out.of(Status)
    assert statuses[-1].n_done == 10 and statuses[-1].last_request_id == "b9"
    ex.stop()


def test_abort_drops_queued_requests_of_the_mission(tmp_path: Path) -> None:
    ex, drv, j, out = make(tmp_path, time_scale=0.2)
    ex.handle("mission", encode(MissionStart(mission="m", request_id="s1")))
    for i in range(5):
        ex.handle("measure", measure(f"q{i}", 10.0, 10.0 + i, mission="m"))
    out.wait(lambda: j.attempts("q0"))
    ex.handle("abort", encode(Abort(mission="m", request_id="a1", message="enough")))
    ex.wait_idle()
    readings = [r.request_id for r in out.of(Reading)]
    aborted = [r.request_id for r in out.of(Rejection) if r.reason == Reason.ABORTED]
    assert readings == ["q0"] and aborted == ["q1", "q2", "q3", "q4"]
    assert all(j.answer_of(f"q{i}").reason == Reason.ABORTED for i in range(1, 5))
    assert drv.arm.joints == drv.arm.geometry.home
    ex.handle("measure", measure("late", 10.0, 10.0, mission="m"))
    assert out.of(Rejection)[-1].reason == Reason.ABORTED and not j.known("late")
    ex.handle("mission", encode(MissionStart(mission="m", request_id="s2")))
    ex.handle("measure", measure("late", 10.0, 10.0, mission="m"))
    ex.wait_idle()
    assert out.of(Reading)[-1].request_id == "late"
    ex.stop()


def test_emergency_stop_latches_across_restart_until_reset(tmp_path: Path) -> None:
    ex, drv, j, out = make(tmp_path, time_scale=1.0)
    ex.handle("measure", measure("e0", 18.0, 28.0))
    ex.handle("measure", measure("e1", 2.0, 2.0))
    out.wait(lambda: j.attempts("e0"))
    time.sleep(0.05)
    t0 = time.monotonic()
    ex.handle("abort", encode(Abort(request_id="stop", emergency=True)))
    ex.wait_idle()
    assert time.monotonic() - t0 < 0.5  # the move was cut short
    reasons = {r.request_id: r.reason for r in out.of(Rejection)}
    assert reasons == {"e0": Reason.ABORTED, "e1": Reason.ABORTED}
    assert out.of(Status)[-1].state == EdgeState.STOPPED
    assert drv.arm.joints != drv.arm.geometry.home  # halted where it was
    ex.handle("measure", measure("e2", 5.0, 5.0))
    assert out.of(Rejection)[-1].reason == Reason.STOPPED
    ex.stop()
    j.close()
    # restart: still stopped
    ex, drv, j, out = make(tmp_path)
    assert ex.status().state == EdgeState.STOPPED
    ex.handle("measure", measure("e2", 5.0, 5.0))
    assert out.of(Rejection)[-1].reason == Reason.STOPPED
    ex.handle("abort", encode(Reset(request_id="reset")))
    ex.handle("measure", measure("e2", 5.0, 5.0))
    ex.wait_idle()
    assert out.of(Reading)[-1].request_id == "e2" and ex.status().state == EdgeState.IDLE
    ex.handle("mission", encode(MissionStop(mission="", request_id="stop2")))
    ex.wait_idle()
    ex.stop()


def test_recovery_executes_pending_once_and_continues_noise(tmp_path: Path) -> None:
    # uninterrupted reference run
    ref, _, _, ref_out = make(tmp_path, name="ref", seed=4)
    for i in range(4):
        ref.handle("measure", measure(f"p{i}", 3.0 + i, 20.0))
    ref.wait_idle()
    ref.stop()
    expected = [r.value for r in ref_out.of(Reading)]

    # a run that "crashed" after reading p0 and accepting p1, p2 (p1 even started)
    ex, drv, j, out = make(tmp_path, name="crash", seed=4)
    ex.handle("measure", measure("p0", 3.0, 20.0))
    ex.wait_idle()
    ex.stop()
    j.accept(Accepted("p1", "", 4.0, 20.0, "home", time.time()))
    j.start("p1")
    j.accept(Accepted("p2", "", 5.0, 20.0, "home", time.time()))
    j.close()

    ex, drv, j, out = make(tmp_path, name="crash", seed=4)
    ex.handle("measure", measure("p1", 4.0, 20.0))  # the ground's retry: ignored, still pending
    ex.handle("measure", measure("p3", 6.0, 20.0))
    ex.wait_idle()
    # the retry of p1 is either still pending (ignored) or, if the recovered p1 was answered
    # first, answered again from the journal (replay): never executed twice
    replays = [r for r in out.of(Reading) if r.replay]
    got = [r for r in out.of(Reading) if not r.replay]
    assert [r.request_id for r in got] == ["p1", "p2", "p3"]
    assert [(r.request_id, r.value) for r in replays] in ([], [("p1", got[0].value)])
    assert all(j.executions(f"p{i}") == 1 for i in range(4))
    assert j.attempts("p1") == 2
    assert [r.value for r in got] == expected[1:]  # same noise as the uninterrupted run
    ex.stop()


class FailingDriver(SimDriver):
    def read(self) -> float:
        raise DriverError("light sensor unplugged")


def test_driver_failure_answered_and_journaled(tmp_path: Path) -> None:
    out = Outbox()
    j = Journal(tmp_path / "j")
    ex = Executor(FailingDriver(SCENE), j, publish=out)
    ex.start()
    ex.handle("measure", measure("f1", 5.0, 5.0))
    ex.wait_idle()
    (rej,) = out.of(Rejection)
    assert rej.reason == Reason.DRIVER_ERROR and "unplugged" in rej.message
    assert j.answer_of("f1").reason == Reason.DRIVER_ERROR and j.executions("f1") == 0
    ex.stop()


class FlakyDriver(SimDriver):
    """A simulated arm whose sensor link drops for the first two attempts: the executor must
    report a typed, transient rejection, wait for ``recover``, and run the request again."""

    def __init__(self, *args, **kw) -> None:
        super().__init__(*args, **kw)
        self.failures = 2
        self.recovered = 0

    def read(self) -> float:
        if self.failures:
            self.failures -= 1
            err = TransientDriverError("light sensor link lost")
            err.reason = Reason.BRICK_DISCONNECTED
            raise err
        return super().read()

    def recover(self) -> None:
        self.recovered += 1


def test_a_transient_driver_fault_is_reported_typed_and_the_request_runs_again(
        tmp_path: Path) -> None:
    out = Outbox()
    j = Journal(tmp_path / "j")
    drv = FlakyDriver(SCENE)
    ex = Executor(drv, j, publish=out)
    ex.start()
    ex.handle("measure", measure("t1", 5.0, 5.0))
    ex.handle("measure", measure("t1", 5.0, 5.0))  # the ground's retry meanwhile: ignored
    reading = out.wait(lambda: out.of(Reading))[0]
    ex.wait_idle()
    rejs = out.of(Rejection)
    assert [r.reason for r in rejs] == [Reason.BRICK_DISCONNECTED] * 2
    assert reading.request_id == "t1" and j.answer_of("t1") == reading
    assert j.executions("t1") == 1 and j.attempts("t1") == 3 and drv.recovered == 2
    ex.stop()


def test_publish_failure_does_not_stop_serving(tmp_path: Path) -> None:
    calls: list[Message] = []

    def flaky(msg: Message) -> None:
        calls.append(msg)
        if isinstance(msg, Reading) and len(calls) < 4:
            raise RuntimeError("link down")

    j = Journal(tmp_path / "j")
    ex = Executor(SimDriver(SCENE), j, publish=flaky)
    ex.start()
    ex.handle("measure", measure("x1", 5.0, 5.0))
    ex.wait_idle()
    ex.handle("measure", measure("x1", 5.0, 5.0))  # the retry gets it from the journal
    ex.wait_idle()
    replays = [m for m in calls if isinstance(m, Reading) and m.replay]
    assert len(replays) == 1 and j.executions("x1") == 1
    ex.stop()


def test_driver_interface_is_abstract() -> None:
    with pytest.raises(TypeError):
        Driver()  # type: ignore[abstract]


def test_nxt_driver_explains_missing_package() -> None:
    from edge import nxt_driver

    try:
        import nxt  # type: ignore[import-not-found]  # noqa: F401
    except ImportError:
        with pytest.raises(DriverError, match="nxt-python"):
            nxt_driver.NxtDriver()
    else:  # pragma: no cover - only where nxt-python is installed (and no brick)
        with pytest.raises(DriverError):
            nxt_driver.NxtDriver()


# --------------------------------------------------------------------------- issue 16


def test_a_repeated_request_id_is_checked_against_its_mission_and_motion(tmp_path: Path) -> None:
    ex, drv, j, out = make(tmp_path)
    ex.handle("measure", measure("m.r1", 12.0, 17.0, mission="m"))
    ex.wait_idle()
    moves = drv.arm.moves
    ex.handle("measure", measure("m.r1", 12.0, 17.0, mission="intruder"))
    rej = out.of(Rejection)[-1]
    assert (rej.request_id, rej.reason) == ("m.r1", Reason.DUPLICATE_CONFLICT)
    assert "mission" in rej.message and rej.mission == "intruder"
    ex.handle("measure", measure("m.r1", 12.0, 17.0, mission="m", motion=Motion.DIRECT))
    assert out.of(Rejection)[-1].reason == Reason.DUPLICATE_CONFLICT
    assert "motion" in out.of(Rejection)[-1].message
    # the same request again is still answered from the journal, and nothing moved
    ex.handle("measure", measure("m.r1", 12.0, 17.0, mission="m"))
    assert out.of(Reading)[-1].replay and drv.arm.moves == moves and j.executions("m.r1") == 1
    # the conflict is journaled once per request id (bounded), and survives a reopen
    for i in range(50):
        ex.handle("measure", measure("m.r1", 12.0, 17.0, mission=f"x{i}"))
    assert j.conflicts("m.r1") == 1
    ex.stop()
    j.close()
    assert Journal(tmp_path / "j").conflicts("m.r1") == 1


@pytest.mark.slow
def test_rejections_that_never_moved_the_arm_are_bounded(tmp_path: Path) -> None:
    """10,000 off-field requests with new ids: the journal does not grow, the recent rejections
    kept for duplicates stay within their bound, and a recent one is still answered again."""
    ex, drv, j, out = make(tmp_path)
    size0 = j.path.stat().st_size
    for i in range(10_000):
        ex.handle("measure", measure(f"off.{i}", 500.0 + i, -3.0, mission="flood"))
    assert j.path.stat().st_size == size0
    assert len(ex.recent_rejections) <= ex.max_recent_rejections
    ex.handle("measure", measure("off.9999", 10499.0, -3.0, mission="flood"))
    again = out.of(Rejection)[-1]
    assert again.replay and again.reason == Reason.OFF_FIELD
    ex.handle("measure", measure("off.9999", 1.0, 1.0, mission="flood"))
    assert out.of(Rejection)[-1].reason == Reason.DUPLICATE_CONFLICT
    assert drv.arm.moves == 0
    # the journal query still confirms a recent final rejection (the ground relies on it)
    assert [m.reason for m in ex.journal_answers(("off.9998",))] == [Reason.OFF_FIELD]
def test_a_calibration_patch_off_the_field_is_a_valid_target(tmp_path: Path) -> None:
    """The edge accepts a target on a reference patch (off the field) and reads the patch;
    another off-field point is still refused."""
    from sim.scene import DEFAULT_PATCHES

    discs = [(p.x, p.y, p.radius) for p in DEFAULT_PATCHES]
    ex, drv, j, out = make(tmp_path, patches=discs)
    white = DEFAULT_PATCHES[0]
    ex.handle("measure", measure("cal", white.x, white.y, mission="m"))
    ex.handle("measure", measure("off", 25.0, -10.0, mission="m"))
    ex.wait_idle()
    (r,) = out.of(Reading)
    assert r.request_id == "cal" and abs(r.value - SCENE.d_white) < 0.5
    assert abs(r.x - white.x) < 1e-9 and abs(r.y - white.y) < 1e-9
    assert out.of(Rejection)[-1].reason == Reason.OFF_FIELD
    ex.stop()
