"""The default driver: the simulated NXT arm of :mod:`sim.arm` over a :mod:`sim.scene` scene."""

from __future__ import annotations

import threading

from edge.driver import Driver, EmergencyStopped
from protocol.kinematics import Kinematics
from sim.arm import MoveInterrupted, SimArm
from sim.scene import DEFAULT_SHAPE, Scene, Sensor


class SimDriver(Driver):
    """Simulated arm and light sensor.

    ``scene``: what the sensor sees; ``seed``: noise seed (reading ``k`` uses
    ``default_rng([seed, k])``); ``time_scale``: wall seconds per simulated second of motion
    (0 = instantaneous).  :attr:`arm` exposes the simulated arm (``arm.moves`` counts moves).
    """

    name = "sim"

    def __init__(
        self,
        scene: Scene | None = None,
        *,
        seed: int = 0,
        kinematics: Kinematics | None = None,
        time_scale: float = 0.0,
    ) -> None:
        self.scene = scene or Scene(DEFAULT_SHAPE)
        self._stop = threading.Event()
        self.arm = SimArm(kinematics, time_scale=time_scale, stop_event=self._stop)
        self.sensor = Sensor(self.scene, seed=seed)
        self.reads = 0

    @property
    def kinematics(self) -> Kinematics:
        """The simulated arm's kinematics."""
        return self.arm.kinematics

    def move_to(
        self, joints: tuple[float, float, float], motors: tuple[float, float, float]
    ) -> float:
        """Move the simulated joints (deg); returns simulated travel seconds."""
        try:
            return self.arm.move_joints(joints)
        except MoveInterrupted as exc:
            raise EmergencyStopped(str(exc)) from None

    def read(self) -> float:
        """Noisy reading at the sensor's current (x, y)."""
        x, y, _ = self.arm.position()
        self.reads += 1
        return self.sensor.read(x, y)

    def home(self) -> float:
        try:
            return self.arm.home()
        except MoveInterrupted as exc:
            raise EmergencyStopped(str(exc)) from None

    def joints(self) -> tuple[float, float, float]:
        return self.arm.joints

    def emergency_stop(self) -> None:
        self._stop.set()

    def clear_stop(self) -> None:
        self._stop.clear()

    def sync_readings(self, n: int) -> None:
        self.sensor.index = self.sensor.start_index + int(n)
