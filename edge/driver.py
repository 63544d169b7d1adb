"""The driver interface between the edge's executor and one physical (or simulated) arm.

A driver knows nothing about the protocol or the journal: it moves the three joints to given
angles, reads the light sensor, returns home, and stops on an emergency.  The executor computes
joint angles and motor rotations with :class:`protocol.kinematics.Kinematics` and validates every
target *before* calling the driver.

Angles are degrees, times seconds.
"""

from __future__ import annotations

import abc

from protocol.messages import Reason


class DriverError(RuntimeError):
    """The arm or sensor failed (communication lost, motor stalled, ...).

    :attr:`reason` is the protocol :class:`~protocol.messages.Reason` the request is rejected
    with; a :attr:`transient` error (the brick may come back) is not a final answer: the
    executor tells the ground, waits for :meth:`Driver.recover` and runs the request again.
    """

    reason: Reason = Reason.DRIVER_ERROR
    transient: bool = False


class TransientDriverError(DriverError):
    """A fault the hardware recovers from (link timeout, disconnection, stall, low battery)."""

    transient = True


class EmergencyStopped(DriverError):
    """A move was cut short by :meth:`Driver.emergency_stop`."""


class Driver(abc.ABC):
    """One arm with a light sensor.  Methods are called from a single executor thread, except
    :meth:`emergency_stop`, which may be called from any thread at any time."""

    name: str = "driver"

    @abc.abstractmethod
    def move_to(
        self, joints: tuple[float, float, float], motors: tuple[float, float, float]
    ) -> float:
        """Move to joint angles ``joints`` (deg), i.e. motor rotations ``motors`` from home (deg).

        Returns the travel time in seconds.  Raises :class:`EmergencyStopped` if stopped part-way,
        :class:`DriverError` on a hardware fault.
        """

    @abc.abstractmethod
    def read(self) -> float:
        """One light reading where the sensor is now (sensor units)."""

    @abc.abstractmethod
    def home(self) -> float:
        """Return to the home pose; returns the travel time in seconds."""

    @abc.abstractmethod
    def joints(self) -> tuple[float, float, float]:
        """Current joint angles (deg), as measured (encoders) or simulated."""

    @abc.abstractmethod
    def emergency_stop(self) -> None:
        """Halt every motor now (thread-safe); later moves fail until :meth:`clear_stop`."""

    @abc.abstractmethod
    def clear_stop(self) -> None:
        """Allow moves again after an emergency stop."""

    def sync_readings(self, n: int) -> None:  # noqa: B027 - optional hook
        """Told at start-up how many readings the journal already holds (default: ignored).

        The simulated driver continues its seeded noise sequence from there, so a restarted edge
        produces the same values an uninterrupted one would have.
        """

    def recover(self) -> None:  # noqa: B027 - optional hook
        """Re-establish the hardware after a :class:`TransientDriverError` (reconnect, check the
        battery); raises one while it is still not usable (default: nothing to do)."""

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release the hardware (default: nothing to release)."""
