"""The NXT driver through unmodified nxt-python (socket backend, real TCP) against the emulator.

The emulator runs in this process (its servers in threads), its motors ten times faster than
real time; the driver finds it with ``nxt.locator.find(server_host=..., server_port=...)``.  What
the brick really did is read from the emulator's state (its counters, its motors' speeds), not
from the driver.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

pytest.importorskip("nxt", reason="nxt-python (the nxt extra) is not installed")

from edge.driver import EmergencyStopped  # noqa: E402
from edge.nxt_driver import (  # noqa: E402
    BrickDisconnected,
    BrickTimeout,
    LowBattery,
    MotorStalled,
    NxtDriver,
    NxtSettings,
    calibrate,
)
from protocol.kinematics import Kinematics  # noqa: E402
from protocol.messages import Reason  # noqa: E402
from sim.nxt.server import Emulator, control  # noqa: E402
from sim.nxt.world import REFERENCE_PATCHES, LightModel, World  # noqa: E402
from sim.scene import CircleShape, Scene  # noqa: E402

SPEED = 10.0
KIN = Kinematics()


@pytest.fixture
def emulator():
    world = World(scene=Scene(CircleShape(12.0, 17.0, 4.0)), seed=5,
                  light=LightModel(noise_raw=3.0))
    with Emulator(world, port=0, speed=SPEED) as em:
        yield em


def driver(em: Emulator, **kw) -> NxtDriver:
    return NxtDriver(KIN, settings=NxtSettings(server=("127.0.0.1", em.port), **kw))


def goto(d: NxtDriver, x: float, y: float) -> tuple[float, ...]:
    q = KIN.inverse(x, y)
    m = KIN.motor_rotations(q)
    d.move_to(q, m)
    return m


def test_every_motor_lands_within_one_degree_of_its_target(emulator):
    d = driver(emulator)
    rng = np.random.default_rng(11)
    landed = 0
    try:
        while landed < 8:
            x, y = rng.uniform(0, 20), rng.uniform(0, 30)
            if not KIN.reachable(x, y):
                continue
            target = goto(d, x, y)
            counts = emulator.status()["counts"]  # the brick's own counters
            assert all(abs(c - round(t)) <= 1 for c, t in zip(counts, target, strict=True)), (
                counts, target)
            sx, sy, sz = emulator.status()["sensor"]
            # one motor degree is a fifth of a joint degree: about 0.06 cm per link
            assert np.hypot(sx - x, sy - y) < 0.2 and abs(sz - 1.0) < 0.25
            landed += 1
            d.home()
            assert all(abs(c) <= 1 for c in emulator.status()["counts"])
    finally:
        d.close()


def test_a_restarted_driver_takes_the_arm_position_from_the_brick_counters(emulator):
    d = driver(emulator)
    goto(d, 10.0, 20.0)
    before = d.joints()
    d.close()  # the edge restarts; the brick (and the arm) stay where they are
    d2 = driver(emulator)
    try:
        assert np.allclose(d2.joints(), before, atol=0.3)
        assert not np.allclose(d2.joints(), KIN.geometry.home, atol=5)
        d2.home()
        assert all(abs(c) <= 1 for c in emulator.status()["counts"])
    finally:
        d2.close()


def test_the_emergency_stop_halts_a_turn_part_way_and_clears(emulator):
    d = driver(emulator, power=20)  # a slow move: 200 deg/s
    errors: list[BaseException] = []

    def move() -> None:
        try:
            goto(d, 16.0, 2.0)
        except BaseException as exc:  # noqa: BLE001 - checked below
            errors.append(exc)

    t = threading.Thread(target=move)
    t.start()
    time.sleep(0.1)
    d.emergency_stop()
    t.join(timeout=10)
    assert not t.is_alive() and len(errors) == 1 and isinstance(errors[0], EmergencyStopped)
    time.sleep(0.05)
    st = emulator.status()
    assert all(w == 0.0 for w in st["omega"]), st["omega"]  # braked: nothing turns
    target = KIN.motor_rotations(KIN.inverse(16.0, 2.0))
    assert any(abs(c - t) > 20 for c, t in zip(st["counts"], target, strict=True))
    with pytest.raises(EmergencyStopped):
        d.home()  # latched
    d.clear_stop()
    d.home()
    d.close()


def test_calibration_over_the_reference_patches_measures_levels_and_noise(emulator):
    d = driver(emulator)
    try:
        cal = calibrate(d, references=REFERENCE_PATCHES, samples=200)
    finally:
        d.close()
    light = emulator.world.light
    lv = light.raw_mean(np.array([0.8, 0.25]), flood=True)
    assert abs(cal.white_raw - lv[0]) < 1.0 and abs(cal.black_raw - lv[1]) < 1.0
    # raw sd: noise 3 counts plus rounding (1/12 count^2); sd of a sd over n=200: 5 %
    expect = np.sqrt(3.0**2 + 1 / 12)
    for sd in (cal.white_raw_sd, cal.black_raw_sd):
        assert abs(sd - expect) < 5 * 0.05 * expect
    assert cal.white > cal.black + 250  # the firmware's normalized value: brighter is larger
    assert all(abs(c) <= 1 for c in emulator.status()["counts"])  # back home


def test_each_brick_fault_raises_its_typed_error_and_recovers(emulator):
    d = driver(emulator, telegram_timeout_s=0.3, stall_s=0.3, stall_pause_s=1.0)
    try:
        control(emulator.control_port, "timeout 1")
        with pytest.raises(BrickTimeout) as exc:
            d.counts()
        assert exc.value.reason == Reason.BRICK_TIMEOUT and exc.value.transient
        d.recover()  # reconnects: a late reply cannot be mistaken for the next one
        assert d.counts() == emulator.status()["counts"]

        control(emulator.control_port, "disconnect 1.0")
        with pytest.raises(BrickDisconnected):
            goto(d, 10.0, 10.0)
        with pytest.raises(BrickDisconnected):
            d.recover()  # still switched off
        time.sleep(1.1)
        d.recover()
        goto(d, 10.0, 10.0)

        control(emulator.control_port, "stall B 1.5")
        with pytest.raises(MotorStalled, match="motor B"):
            goto(d, 15.0, 25.0)
        # every motor braked (the brake telegrams need no reply: the emulator's control port
        # can be asked before it has read them, on a loaded machine)
        deadline = time.monotonic() + 2.0
        while not all(w == 0.0 for w in emulator.status()["omega"]):
            assert time.monotonic() < deadline, emulator.status()["omega"]
            time.sleep(0.02)
        with pytest.raises(MotorStalled, match="pausing"):
            d.recover()  # not straight back against the obstacle
        time.sleep(1.5)
        d.recover()
        goto(d, 15.0, 25.0)

        control(emulator.control_port, "battery 5800")
        with pytest.raises(LowBattery, match="5800 mV"):
            d.home()
        with pytest.raises(LowBattery):
            d.recover()
        control(emulator.control_port, "battery 8100")
        d.recover()
        d.home()
        assert all(abs(c) <= 1 for c in emulator.status()["counts"])
    finally:
        d.close()
