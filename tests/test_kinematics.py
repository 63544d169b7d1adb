"""Arm kinematics: IK/FK consistency, motor rotations, reachability, limits, move times."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from protocol.kinematics import (
    ArmGeometry,
    JointLimitError,
    Kinematics,
    OutOfReachError,
    UnreachableError,
)
from protocol.messages import Reason
from sim.arm import MoveInterrupted, SimArm
from sim.scene import CircleShape, Scene, Sensor

KIN = Kinematics()


def field_grid(step: float = 0.25) -> tuple[np.ndarray, np.ndarray]:
    xs, ys = np.meshgrid(np.arange(0.0, 20.0 + 1e-9, step), np.arange(0.0, 30.0 + 1e-9, step))
    return xs.ravel(), ys.ravel()


def test_ik_then_fk_within_a_hundredth_of_a_mm_over_the_field() -> None:
    x, y = field_grid()
    q = np.array([KIN.inverse(a, b) for a, b in zip(x, y, strict=True)])
    p = KIN.forward_many(q)
    err = np.hypot(p[:, 0] - x, p[:, 1] - y)
    assert err.max() < 1e-3  # cm: 0.01 mm
    assert np.abs(p[:, 2] - KIN.geometry.sensor_height).max() < 1e-3
    # scalar FK agrees with vectorized FK
    for i in range(0, len(q), 97):
        assert np.allclose(KIN.forward(q[i]), p[i], atol=1e-12)


@pytest.mark.parametrize(
    "geometry",
    [
        ArmGeometry(),
        ArmGeometry(l1=25.0, l2=15.0, base_xy=(10.0, -8.0), base_zero_deg=90.0, pivot_height=12.0),
        ArmGeometry(
            l1=20.0,
            l2=22.0,
            base_xy=(26.0, 15.0),
            base_zero_deg=180.0,
            sensor_drop=0.0,
            sensor_height=0.5,
            gear_ratios=(3.0, -5.0, 8.0),
        ),
    ],
)
def test_ik_fk_round_trip_across_the_workspace(geometry: ArmGeometry) -> None:
    kin = Kinematics(geometry)
    rng = np.random.default_rng(1)
    reached = 0
    for x, y in rng.uniform([-40, -40], [60, 60], size=(3000, 2)):
        try:
            q = kin.inverse(x, y)
        except UnreachableError:
            continue
        reached += 1
        fx, fy, fz = kin.forward(q)
        assert np.hypot(fx - x, fy - y) < 1e-3
        assert abs(fz - geometry.sensor_height) < 1e-3
    assert reached > 300


def test_every_default_field_target_is_reachable() -> None:
    x, y = field_grid(0.1)
    corners = [(0, 0), (20, 0), (0, 30), (20, 30), (10, 15), (0, 15), (20, 15)]
    for a, b in [*zip(x, y, strict=True), *corners]:
        assert KIN.reachable(a, b), (a, b)


def test_motor_rotations_are_joint_angles_times_gear_ratios() -> None:
    g = KIN.geometry
    rng = np.random.default_rng(2)
    for x, y in rng.uniform([0, 0], [20, 30], size=(200, 2)):
        pose = KIN.solve(x, y)
        expected = [(q - h) * r for q, h, r in zip(pose.joints, g.home, g.gear_ratios, strict=True)]
        assert np.allclose(pose.motors, expected, rtol=0, atol=1e-12)
        assert np.allclose(KIN.joints_from_motors(pose.motors), pose.joints, atol=1e-9)
    assert KIN.motor_rotations(g.home) == (0.0, 0.0, 0.0)


def test_out_of_reach_refused_with_reason() -> None:
    with pytest.raises(OutOfReachError, match="beyond the arm's reach") as info:
        KIN.inverse(60.0, 15.0)
    assert info.value.reason == Reason.OUT_OF_REACH
    with pytest.raises(OutOfReachError, match="not finite"):
        KIN.inverse(float("nan"), 1.0)
    folded = Kinematics(ArmGeometry(l1=20.0, l2=10.0, wrist_limits=(-180.0, 0.0)))
    with pytest.raises(OutOfReachError, match="nearer than the folded arm"):
        folded.inverse(-6.0, 15.5)


def test_joint_limits_refuse() -> None:
    # right next to the base axis the wrist must fold to about -157 deg
    stiff = Kinematics(ArmGeometry(wrist_limits=(-140.0, 0.0), home=(0.0, 80.0, -130.0)))
    assert KIN.reachable(-5.5, 15.0)
    with pytest.raises(JointLimitError, match="wrist angle") as info:
        stiff.inverse(-5.5, 15.0)
    assert info.value.reason == Reason.JOINT_LIMIT
    narrow = Kinematics(ArmGeometry(base_limits=(-30.0, 30.0)))
    assert narrow.reachable(10.0, 15.0)
    with pytest.raises(JointLimitError, match="base angle"):
        narrow.inverse(0.0, 0.0)
    with pytest.raises(JointLimitError):
        KIN.check_limits((0.0, 200.0, -90.0))
    with pytest.raises(JointLimitError):
        SimArm().move_joints((0.0, 0.0, 10.0))


def test_bad_geometry_named() -> None:
    with pytest.raises(ValueError, match="l1"):
        ArmGeometry(l1=0.0)
    with pytest.raises(ValueError, match="gear_ratios"):
        ArmGeometry(gear_ratios=(1.0, 0.0, 1.0))
    with pytest.raises(ValueError, match="home elbow"):
        ArmGeometry(home=(0.0, 150.0, -90.0))
    with pytest.raises(ValueError, match="unknown geometry key"):
        ArmGeometry.from_dict({"l3": 4})
    g = ArmGeometry.from_dict({"l1": 19, "base_xy": [-5, 15]})
    assert g.l1 == 19.0 and g.base_xy == (-5.0, 15.0)
    assert ArmGeometry.from_dict(ArmGeometry().describe()) == ArmGeometry()


def test_move_times() -> None:
    g = KIN.geometry
    a, b = (2.0, 3.0), (18.0, 27.0)
    assert KIN.move_time(a, a) == 0.0
    assert KIN.move_time(a, b) == pytest.approx(KIN.move_time(b, a))
    qa, qb = KIN.inverse(*a), KIN.inverse(*b)
    travel = max(
        abs(m1 - m0)
        for m0, m1 in zip(KIN.motor_rotations(qa), KIN.motor_rotations(qb), strict=True)
    )
    assert KIN.move_time(a, b) == pytest.approx(travel / g.motor_speed + g.settle_time)
    # a direct hop between close points is cheaper than going through home
    c = (2.5, 3.5)
    assert KIN.move_time(a, c) < KIN.move_time(a, None) + KIN.move_time(None, c)
    with pytest.raises(UnreachableError):
        KIN.move_time(a, (80.0, 0.0))


def test_arm_visit_home_target_read_home() -> None:
    scene = Scene(CircleShape(10.0, 15.0, 5.0), sigma=0.0)
    arm = SimArm()
    v = arm.visit(10.0, 15.0, Sensor(scene))
    assert v.value == 1.0 and abs(v.x - 10.0) < 1e-9
    assert arm.joints == arm.geometry.home and arm.moves == 2
    expected = arm.move_time(None, (10.0, 15.0)) + arm.move_time((10.0, 15.0), None)
    assert v.move_time == pytest.approx(expected)
    v2 = arm.visit(1.0, 1.0, Sensor(scene), direct=True)
    assert v2.value == 0.0 and arm.moves == 3
    assert np.allclose(arm.position()[:2], (1.0, 1.0))
    v3 = arm.visit(1.5, 1.0, Sensor(scene), direct=True)
    assert v3.move_time == pytest.approx(arm.move_time((1.0, 1.0), (1.5, 1.0)))
    with pytest.raises(UnreachableError):
        arm.visit(90.0, 0.0, Sensor(scene))
    assert arm.moves == 4  # the refused target did not move the arm


def test_emergency_stop_interrupts_a_timed_move() -> None:
    stop = threading.Event()
    arm = SimArm(time_scale=1.0, stop_event=stop)
    q = arm.kinematics.inverse(18.0, 28.0)
    threading.Timer(0.1, stop.set).start()
    t0 = time.monotonic()
    with pytest.raises(MoveInterrupted) as info:
        arm.move_joints(q)
    assert time.monotonic() - t0 < 0.5
    halted = info.value.joints
    assert halted != q and halted != arm.geometry.home and arm.joints == halted
