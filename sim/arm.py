"""The simulated arm: kinematics plus state (where the joints are) and the time moves take.

:class:`SimArm` keeps the current joint angles, moves between poses (optionally in scaled real
time, interruptible by an emergency stop), and takes readings with a :class:`~sim.scene.Sensor`
at the point its forward kinematics says the sensor is over.

:meth:`SimArm.visit` runs the paper's cycle -- home -> target -> read -> home -- or, with
``direct=True``, a point-to-point move from wherever the arm is.  :meth:`SimArm.move_time`
prices a move between two points without making it (for cost-aware inquiry).

Lengths cm, angles degrees, times seconds.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

from protocol.kinematics import ArmGeometry, Kinematics
from sim.scene import Sensor


class MoveInterrupted(RuntimeError):
    """A move stopped part-way by an emergency stop; :attr:`joints` is where the arm halted."""

    def __init__(self, message: str, joints: tuple[float, float, float]) -> None:
        super().__init__(message)
        self.joints = joints


@dataclass(frozen=True)
class Visit:
    """Outcome of one visit: pose, reached point (cm), reading, and travel time (s)."""

    joints: tuple[float, float, float]
    motors: tuple[float, float, float]
    x: float
    y: float
    value: float
    move_time: float


class SimArm:
    """A simulated NXT arm.

    ``time_scale``: wall seconds slept per simulated second of motion (0 = instantaneous moves,
    1 = real time).  ``stop_event``: when set, a move in progress halts at an interpolated pose and
    raises :class:`MoveInterrupted`.
    """

    def __init__(
        self,
        kinematics: Kinematics | None = None,
        *,
        time_scale: float = 0.0,
        stop_event: threading.Event | None = None,
    ) -> None:
        if not time_scale >= 0:
            raise ValueError(f"arm: time_scale must be >= 0, got {time_scale}")
        self.kinematics = kinematics or Kinematics()
        self.time_scale = float(time_scale)
        self.stop_event = stop_event or threading.Event()
        self.joints: tuple[float, float, float] = self.kinematics.geometry.home
        self.moves = 0
        """Number of (non-zero) moves made, for tests that count physical motion."""

    @property
    def geometry(self) -> ArmGeometry:
        return self.kinematics.geometry

    def position(self) -> tuple[float, float, float]:
        """Current sensor-face position (x, y, z), cm."""
        return self.kinematics.forward(self.joints)

    def move_joints(self, target: tuple[float, float, float]) -> float:
        """Move to joint angles ``target`` (deg, checked against limits); return seconds taken."""
        target = tuple(float(q) for q in target)  # type: ignore[assignment]
        self.kinematics.check_limits(target)
        duration = self.kinematics.joint_move_time(self.joints, target)
        if duration == 0.0:
            return 0.0
        start = self.joints
        if self.time_scale > 0:
            wall = duration * self.time_scale
            t0 = time.monotonic()
            while True:
                elapsed = time.monotonic() - t0
                if self.stop_event.wait(timeout=min(0.02, max(0.0, wall - elapsed))):
                    frac = min(1.0, elapsed / wall)
                    self.joints = tuple(  # type: ignore[assignment]
                        a + frac * (b - a) for a, b in zip(start, target, strict=True)
                    )
                    self.moves += 1
                    raise MoveInterrupted("emergency stop during move", self.joints)
                if time.monotonic() - t0 >= wall:
                    break
        elif self.stop_event.is_set():
            raise MoveInterrupted("emergency stop before move", self.joints)
        self.joints = target
        self.moves += 1
        return duration

    def home(self) -> float:
        """Move to the home pose; return seconds taken."""
        return self.move_joints(self.geometry.home)

    def move_time(
        self, p_from: tuple[float, float] | None, p_to: tuple[float, float] | None
    ) -> float:
        """Seconds to move between points (cm, ``None`` = home) without moving."""
        return self.kinematics.move_time(p_from, p_to)

    def visit(self, x: float, y: float, sensor: Sensor, *, direct: bool = False) -> Visit:
        """Go to (x, y) cm, read, and (unless ``direct``) return home, as in the paper.

        Raises :class:`~protocol.kinematics.UnreachableError` before moving if (x, y) is
        unreachable.
        """
        pose = self.kinematics.solve(x, y)
        t = 0.0
        if not direct:
            t += self.home()
        t += self.move_joints(pose.joints)
        rx, ry, _ = self.position()
        value = sensor.read(rx, ry)
        if not direct:
            t += self.home()
        return Visit(pose.joints, pose.motors, rx, ry, value, t)
