"""Driver for the real LEGO MINDSTORMS NXT arm, through ``nxt-python`` (3.x).

**This driver cannot be exercised here: it needs an NXT brick on USB or Bluetooth.**  The package
is an optional extra (``pip install 'intelligent-instrument[nxt]'``, i.e. ``nxt-python>=3.3``) and
is imported lazily, only when an :class:`NxtDriver` is built, so the rest of the edge never
depends on it.  Everything above the USB/Bluetooth calls -- validation, kinematics, motor
rotations, journal, executor, Zenoh serving -- is the same code the tests run with
:class:`edge.sim_driver.SimDriver`.

Wiring assumed (configurable): base motor on port A, elbow on B, wrist on C, light sensor on S1
with its floodlight on.  The arm must be in its home pose when the driver starts: the NXT
encoders are relative, so home is motor rotation 0.  ``motors`` passed to :meth:`move_to` are the
target rotations from home (deg) computed by :meth:`protocol.kinematics.Kinematics.motor_rotations`;
the three motors turn simultaneously (one thread each) by the difference from their current
encoder counts, and brake at the end.  Reading = ``Light.get_lightness()`` scaled to
``[0, 1]`` by ``scale`` (raw 0..1023 -> 0..1 by default), so its levels match the simulated
``d_white``/``d_black`` once calibrated.
"""

from __future__ import annotations

import threading
import time
from typing import Any

from edge.driver import Driver, DriverError, EmergencyStopped
from protocol.kinematics import Kinematics

INSTALL_HINT = (
    "the NXT driver needs nxt-python: pip install 'intelligent-instrument[nxt]' "
    "(and an NXT brick on USB or Bluetooth)"
)


def _import_nxt() -> Any:
    try:
        import nxt.locator  # type: ignore[import-not-found]
        import nxt.motor  # type: ignore[import-not-found]
        import nxt.sensor  # type: ignore[import-not-found]
        import nxt.sensor.generic  # type: ignore[import-not-found]
    except ImportError as exc:
        raise DriverError(f"{INSTALL_HINT} ({exc})") from None
    return nxt


class NxtDriver(Driver):
    """Three NXT motors and a light sensor on one brick (see the module docstring).

    ``power``: motor power 1-100 for moves; ``name``/``host``: optional brick name or Bluetooth
    address for ``nxt.locator.find``; ``scale``: multiplies the raw light value (0-1023).
    """

    name = "nxt"

    def __init__(
        self,
        kinematics: Kinematics | None = None,
        *,
        power: int = 60,
        brick_name: str | None = None,
        host: str | None = None,
        ports: tuple[str, str, str] = ("A", "B", "C"),
        sensor_port: str = "S1",
        scale: float = 1.0 / 1023.0,
        move_timeout: float = 30.0,
    ) -> None:
        nxt = _import_nxt()
        self.kinematics = kinematics or Kinematics()
        self.power = int(power)
        self.scale = float(scale)
        self.move_timeout = float(move_timeout)
        self._stop = threading.Event()
        kwargs = {k: v for k, v in (("name", brick_name), ("host", host)) if v}
        try:
            self._brick = nxt.locator.find(**kwargs)
            self._motors = [self._brick.get_motor(getattr(nxt.motor.Port, p)) for p in ports]
            self._light = self._brick.get_sensor(
                getattr(nxt.sensor.Port, sensor_port), nxt.sensor.generic.Light
            )
            self._light.set_illuminated(True)
            self._zero = [m.get_tacho().tacho_count for m in self._motors]
        except Exception as exc:  # nxt raises its own errors, USB errors, OSError...
            raise DriverError(f"NXT brick not available: {exc}") from exc

    def _counts(self) -> list[float]:
        return [
            m.get_tacho().tacho_count - z for m, z in zip(self._motors, self._zero, strict=True)
        ]

    def move_to(
        self, joints: tuple[float, float, float], motors: tuple[float, float, float]
    ) -> float:
        """Turn the three motors to ``motors`` (deg from home) at once; returns elapsed seconds."""
        if self._stop.is_set():
            raise EmergencyStopped("emergency stop latched")
        t0 = time.monotonic()
        errors: list[BaseException] = []
        current = self._counts()

        def turn(motor: Any, delta: float) -> None:
            if abs(delta) < 1:
                return
            try:
                motor.turn(
                    self.power if delta > 0 else -self.power,
                    abs(int(round(delta))),
                    brake=True,
                    timeout=self.move_timeout,
                    stop_turn=self._stop.is_set,
                )
            except BaseException as exc:  # noqa: BLE001 - reported below
                errors.append(exc)

        threads = [
            threading.Thread(target=turn, args=(m, target - now), daemon=True)
            for m, target, now in zip(self._motors, motors, current, strict=True)
        ]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        if self._stop.is_set():
            raise EmergencyStopped("emergency stop during move")
        if errors:
            raise DriverError(f"NXT motor failed: {errors[0]}")
        return time.monotonic() - t0

    def read(self) -> float:
        try:
            return float(self._light.get_lightness()) * self.scale
        except Exception as exc:
            raise DriverError(f"NXT light sensor failed: {exc}") from exc

    def home(self) -> float:
        return self.move_to(self.kinematics.geometry.home, (0.0, 0.0, 0.0))

    def joints(self) -> tuple[float, float, float]:
        return self.kinematics.joints_from_motors(tuple(self._counts()))  # type: ignore[arg-type]

    def emergency_stop(self) -> None:
        self._stop.set()
        for m in getattr(self, "_motors", []):
            try:
                m.brake()
            except Exception:  # noqa: BLE001 - best effort while stopping
                pass

    def clear_stop(self) -> None:
        self._stop.clear()

    def close(self) -> None:
        try:
            for m in self._motors:
                m.idle()
            self._light.set_illuminated(False)
            self._brick.close()
        except Exception:  # noqa: BLE001 - closing a lost brick must not raise
            pass
