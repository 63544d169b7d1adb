"""Driver for the real LEGO MINDSTORMS NXT arm, through ``nxt-python`` (3.x).

The package is an optional extra (``pip install 'intelligent-instrument[nxt]'``, i.e.
``nxt-python>=3.3``), imported when an :class:`NxtDriver` is built, so the rest of the edge never
depends on it.  The brick is found by nxt-python's own configuration (``nxt.locator.find``: USB,
Bluetooth, ``~/.nxt-python.conf``) or, with ``server=(host, port)``, through its ``socket``
backend (``nxt-server``, or the emulator ``python -m sim.nxt``).  Every move and reading goes
through nxt-python's own calls (``Brick.set_output_state`` / ``get_output_state``,
``Motor.brake``, ``Light.get_valid_input_values``, ``Brick.get_battery_level``).

Wiring (configurable): base motor on port A, elbow on B, wrist on C, light sensor on S1 with its
floodlight on.  Motor positions are the brick's **rotation counters** (whole motor degrees since
the brick was switched on, or since ``RESETMOTORPOSITION``): switch the brick on with the arm in
its home pose; the counters survive a restart of the edge (the brick keeps counting), unlike a
zero taken when the driver starts.  ``motors`` passed to :meth:`move_to` are the target rotations
from home (deg) of :meth:`protocol.kinematics.Kinematics.motor_rotations`; a positive motor
rotation is positive power (the brick's counters count up), so the signs of the arm's
``gear_ratios`` say which way each joint turns.

**Moves** (what the first runs against the emulator found, see README "Run it on a real NXT"):
``Motor.turn`` stops once the count is within 15-80 degrees of its goal (its "threshold" for the
link type) and polls every 0.1 s, so it cannot land within a degree; its ``timeout`` is the time
without progress before ``BlockedException``, not a bound on the move; three ``turn`` threads
each brake only their own motor when one fails; and a telegram that gets no answer blocks the
socket backend forever (it sets no timeout), holding the brick's lock, so even the emergency
stop hangs.  This driver instead runs the three motors from one loop: each motor moves in
segments, each a speed-regulated run with a tacho limit, which the firmware ends within a
millisecond of the count crossing it (then the motor coasts); the limit is shortened by the
coasting distance learned from the previous segments, and the last segments run at low power,
until the count is within ``tolerance`` (1) degree of the target; then the motor is braked
(held).  Every telegram has ``telegram_timeout_s``; the loop checks the emergency stop between
telegrams and brakes every motor; a motor whose count does not change for ``stall_s`` while
driven is a stall: every motor is braked and :class:`MotorStalled` is raised.

**Faults** are typed (:class:`edge.driver.TransientDriverError` with a protocol ``reason``):
:class:`BrickTimeout` (no reply), :class:`BrickDisconnected` (link lost, garbled or empty reply,
brick not found), :class:`MotorStalled`, :class:`LowBattery` (below ``min_battery_mv`` before a
move); the executor reports them to the ground and calls :meth:`NxtDriver.recover`
(reconnects, checks the battery) until the arm is back.  A firmware error status is a
:class:`BrickError` (final).

**Readings**: the light sensor's scaled value in RAW mode (the firmware's normalized 0-1023,
larger = brighter; ``Light.get_lightness``), mapped by the calibration (``calibrate``: white and
black levels) to the mission's levels ``d_black + (d_white - d_black) * (L - L_black) /
(L_white - L_black)``.  Uncalibrated, the driver refuses to read.

Lengths cm, angles degrees, times seconds (wall clock), voltages mV.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import socket
import statistics
import struct
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from edge.driver import Driver, DriverError, EmergencyStopped, TransientDriverError
from protocol.kinematics import Kinematics
from protocol.messages import Reason

log = logging.getLogger("edge.nxt")

INSTALL_HINT = (
    "the NXT driver needs nxt-python: pip install 'intelligent-instrument[nxt]' "
    "(and an NXT brick on USB or Bluetooth, or an nxt-server / emulator address)"
)
SPEED_PER_POWER = 10.0
"""Speed regulation's target, deg/s per unit of power (the firmware counts per 100 ms)."""


class BrickTimeout(TransientDriverError):
    """The brick did not answer a telegram within the timeout."""

    reason = Reason.BRICK_TIMEOUT


class BrickDisconnected(TransientDriverError):
    """The brick cannot be reached (not found, link closed, garbled or empty reply)."""

    reason = Reason.BRICK_DISCONNECTED


class MotorStalled(TransientDriverError):
    """A driven motor's count did not change for ``stall_s``."""

    reason = Reason.MOTOR_STALLED


class LowBattery(TransientDriverError):
    """The battery is below ``min_battery_mv``: no move is started."""

    reason = Reason.LOW_BATTERY


class BrickError(DriverError):
    """The firmware answered a command with an error status (a bug or a wiring mistake)."""

    reason = Reason.BRICK_ERROR


def _import_nxt() -> Any:
    try:
        import nxt.brick  # type: ignore[import-not-found]
        import nxt.error  # type: ignore[import-not-found]
        import nxt.locator  # type: ignore[import-not-found]
        import nxt.motor  # type: ignore[import-not-found]
        import nxt.sensor  # type: ignore[import-not-found]
        import nxt.sensor.analog  # type: ignore[import-not-found]
        import nxt.sensor.generic  # type: ignore[import-not-found]
    except ImportError as exc:
        raise DriverError(f"{INSTALL_HINT} ({exc})") from None
    return nxt


@dataclass(frozen=True)
class LightCalibration:
    """Light levels measured on white and black: the sensor's scaled value (0-1023, RAW mode)
    and raw ADC value, means and standard deviations over ``n`` samples each."""

    white: float
    black: float
    white_sd: float
    black_sd: float
    white_raw: float
    black_raw: float
    white_raw_sd: float
    black_raw_sd: float
    n: int

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not math.isfinite(float(v)):
                raise ValueError(f"calibration: {f.name} is not finite ({v})")
        if not self.white - self.black > 0:
            raise ValueError(f"calibration: white ({self.white:.1f}) must read brighter than "
                             f"black ({self.black:.1f}): check the floodlight, the sensor port "
                             "and the arm's gear_ratios signs and ports")

    @property
    def contrast(self) -> float:
        """White minus black, sensor units."""
        return self.white - self.black

    def noise(self) -> float:
        """Pooled noise sd in contrasts (the reading units of levels 1, 0)."""
        return math.sqrt((self.white_sd**2 + self.black_sd**2) / 2.0) / self.contrast

    def to_dict(self) -> dict[str, float | int]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> LightCalibration:
        names = {f.name for f in dataclasses.fields(cls)}
        missing = sorted(names - set(d))
        if missing:
            raise ValueError(f"calibration: missing {missing}")
        return cls(**{k: (int(d[k]) if k == "n" else float(d[k])) for k in names})


@dataclass(frozen=True)
class NxtSettings:
    """How the driver reaches the brick and drives it.

    ``server``: (host, port) of an ``nxt-server`` (socket backend) or None for nxt-python's
    usual search (``brick_name`` / ``bt_host`` filter it); ``ports``: motor ports of base,
    elbow, wrist; ``sensor_port``: the light sensor; ``power``: top speed of moves (1-100;
    speed regulation makes it ``10 * power`` deg/s); ``tolerance``: motor degrees a move must
    land within; ``stall_s``: seconds without a count change while driven; ``move_timeout_s``:
    longest move; ``telegram_timeout_s``: longest wait for a reply; ``min_battery_mv``: no move
    below it; ``levels``: (d_white, d_black), the readings on white and black;
    ``stall_pause_s``: after a stall, :meth:`NxtDriver.recover` refuses for this long, so the
    arm does not push against the obstacle again at once.
    """

    server: tuple[str, int] | None = None
    brick_name: str | None = None
    bt_host: str | None = None
    ports: tuple[str, str, str] = ("A", "B", "C")
    sensor_port: str = "S1"
    power: int = 60
    tolerance: int = 1
    stall_s: float = 0.6
    move_timeout_s: float = 60.0
    telegram_timeout_s: float = 1.0
    min_battery_mv: float = 6300.0
    levels: tuple[float, float] = (1.0, 0.0)
    poll_s: float = 0.003
    settle_s: float = 0.03
    stall_pause_s: float = 2.0

    def __post_init__(self) -> None:
        if not 1 <= int(self.power) <= 100:
            raise ValueError(f"nxt: power must be 1-100, got {self.power}")
        if int(self.tolerance) < 1:
            raise ValueError(f"nxt: tolerance must be >= 1 degree, got {self.tolerance}")
        for n in ("stall_s", "move_timeout_s", "telegram_timeout_s", "poll_s", "settle_s"):
            if not float(getattr(self, n)) > 0:
                raise ValueError(f"nxt: {n} must be > 0 s, got {getattr(self, n)}")
        if self.levels[0] == self.levels[1]:
            raise ValueError("nxt: the white and black levels must differ")


@dataclass
class _Axis:
    """One motor's move in progress."""

    index: int
    port: Any
    target: int
    phase: str = "ready"  # ready -> starting -> moving -> settling -> ready ... -> done
    direction: int = 1
    power: int = 0
    start_count: int = 0
    speed: float = 0.0
    planned: int = 0
    count: int = 0
    changed_at: float = 0.0
    segments: int = 0


class NxtDriver(Driver):
    """Three NXT motors and a light sensor on one brick (see the module docstring)."""

    name = "nxt"

    def __init__(self, kinematics: Kinematics | None = None, *,
                 settings: NxtSettings | None = None,
                 calibration: LightCalibration | None = None) -> None:
        self._nxt = _import_nxt()
        self.kinematics = kinematics or Kinematics()
        self.settings = settings or NxtSettings()
        self.calibration = calibration
        self._stop = threading.Event()
        self._brick: Any = None
        self._motors: list[Any] = []
        self._light: Any = None
        self._link_ok = False
        self._coast_s = [0.05, 0.05, 0.05]  # learned coasting time constant per motor, s
        self.segments = 0
        """Tacho-limited segments run so far (all motors)."""
        self._stalled_at: float | None = None
        self.last_errors: tuple[int, int, int] = (0, 0, 0)
        """Target minus count of each motor after the last move, degrees."""
        self._connect()

    # ------------------------------------------------------------------ the link

    def _connect(self) -> None:
        nxt, s = self._nxt, self.settings
        kwargs: dict[str, Any] = {}
        if s.server is not None:
            kwargs.update(backends=["socket"], server_host=s.server[0],
                          server_port=int(s.server[1]), config=None)
        if s.brick_name:
            kwargs["name"] = s.brick_name
        if s.bt_host:
            kwargs["host"] = s.bt_host
        self._close_brick()  # first: a relay serves one client at a time
        # nxt-python's socket backend connects and waits for the relay's hello without a
        # timeout; bound it (the default applies to the sockets created meanwhile)
        default = socket.getdefaulttimeout()
        socket.setdefaulttimeout(3 * s.telegram_timeout_s)
        try:
            brick = nxt.locator.find(**kwargs)
        except Exception as exc:  # BrickNotFoundError, USB and socket errors
            raise BrickDisconnected(f"NXT brick not found ({exc})") from exc
        finally:
            socket.setdefaulttimeout(default)
        self._brick = brick
        _tune_transport(brick, s.telegram_timeout_s)
        try:
            prot, fw = brick.get_firmware_version()
            self._motors = [brick.get_motor(getattr(nxt.motor.Port, p)) for p in s.ports]
            self._light = brick.get_sensor(getattr(nxt.sensor.Port, s.sensor_port),
                                           nxt.sensor.generic.Light, True)
        except Exception as exc:
            self._link_ok = False
            raise self._fault(exc, "connecting") from exc
        self._link_ok = True
        log.info("NXT brick connected (%s): protocol %d.%d, firmware %d.%d", brick._sock,
                 prot[0], prot[1], fw[0], fw[1])

    def _close_brick(self) -> None:
        brick, self._brick = self._brick, None
        if brick is not None:
            try:
                brick.close()
            except Exception:  # noqa: BLE001 - a lost link may not close cleanly
                # nxt-python's close sends a goodbye byte first; on a dead link that raises
                # before it forgets the transport, and Brick.__del__ would raise it again
                inner = getattr(getattr(brick, "_sock", None), "_sock", None)
                if inner is not None:
                    inner.close()
                brick._sock = None

    def _fault(self, exc: BaseException, what: str) -> DriverError:
        """The typed driver error for an exception raised by nxt-python (or its transport)."""
        nxt = self._nxt
        if isinstance(exc, DriverError):
            return exc
        name = type(exc).__name__
        if isinstance(exc, TimeoutError) or "Timeout" in name:
            self._link_ok = False
            return BrickTimeout(f"{what}: no reply from the brick within "
                                f"{self.settings.telegram_timeout_s:g} s")
        if isinstance(exc, nxt.error.ProtocolError) and type(exc) is not nxt.error.ProtocolError:
            return BrickError(f"{what}: the brick answered with an error: {exc}")
        if isinstance(exc, nxt.sensor.analog.InvalidReading):
            return BrickError(f"{what}: the light sensor's data never became valid "
                              f"(is it on {self.settings.sensor_port}?)")
        if isinstance(exc, OSError | ValueError | struct.error | IndexError
                      | nxt.error.ProtocolError | nxt.locator.BrickNotFoundError):
            # a closed link gives an empty reply, which nxt-python parses as garbage
            self._link_ok = False
            return BrickDisconnected(f"{what}: link to the brick lost ({name}: {exc})")
        return DriverError(f"{what}: NXT failure ({name}: {exc})")

    def _call(self, what: str, fn: Callable[..., Any], *args: Any) -> Any:
        if not self._link_ok or self._brick is None:
            raise BrickDisconnected(f"{what}: no link to the brick")
        try:
            return fn(*args)
        except Exception as exc:
            raise self._fault(exc, what) from exc

    def recover(self) -> None:
        """Reconnect if the link was lost, then check the battery; raises while not usable."""
        if self._stalled_at is not None:
            left = self.settings.stall_pause_s - (time.monotonic() - self._stalled_at)
            if left > 0:  # do not push against the obstacle again at once
                raise MotorStalled(f"pausing {left:.1f} s after a stall")
            self._stalled_at = None
        if not self._link_ok:
            log.warning("reconnecting to the NXT brick")
            self._connect()
        self._check_battery()

    def battery_mv(self) -> int:
        """The brick's battery voltage, mV."""
        return int(self._call("battery", self._brick.get_battery_level))

    def _check_battery(self) -> None:
        mv = self.battery_mv()
        if mv < self.settings.min_battery_mv:
            raise LowBattery(f"battery at {mv} mV, below {self.settings.min_battery_mv:g} mV: "
                             "charge or replace it")

    # ------------------------------------------------------------------ motors

    def _state(self, i: int) -> tuple[int, int]:
        """(rotation count, run state) of motor ``i``: one GETOUTPUTSTATE."""
        v = self._call("reading a motor", self._brick.get_output_state, self._motors[i].port)
        return int(v[9]), int(v[5].value)

    def counts(self) -> list[int]:
        """Rotation counters of the three motors (motor degrees from home)."""
        return [self._state(i)[0] for i in range(3)]

    def _run(self, axis: _Axis, power: int, limit: int) -> None:
        nxt = self._nxt
        m = nxt.motor
        self._call("driving a motor", self._brick.set_output_state, axis.port, power,
                   m.Mode.ON | m.Mode.BRAKE | m.Mode.REGULATED, m.RegulationMode.SPEED, 0,
                   m.RunState.RUNNING, limit)

    def _brake_all(self) -> None:
        for mot in self._motors:
            try:
                self._call("braking", mot.brake)
            except DriverError as exc:
                log.warning("braking failed: %s", exc)

    def _start_segment(self, axis: _Axis, now: float) -> None:
        """Start the motor towards its target without a limit: while it runs unlimited, the
        firmware's running target follows the count, so the limit set once it has moved
        (:meth:`_limit_segment`) counts from there -- whether the firmware adds a limit to the
        count or to its previous target (it does the latter)."""
        s = self.settings
        e = axis.target - axis.count
        axis.direction = 1 if e > 0 else -1
        power = s.power if abs(e) > 30 else max(1, min(s.power, round(abs(e) / 3)))
        axis.power = power
        axis.speed = SPEED_PER_POWER * power
        self._run(axis, axis.direction * power, 0)
        axis.start_count = axis.count
        axis.phase = "starting"
        axis.changed_at = now
        axis.segments += 1
        self.segments += 1

    def _limit_segment(self, axis: _Axis) -> None:
        """The motor has started: limit the run so that it coasts onto the target."""
        e = (axis.target - axis.count) * axis.direction
        lead = round(axis.speed * self._coast_s[axis.index])
        if e <= 0:  # already there (or past it): stop here
            self._call("braking", self._motors[axis.index].brake)
            axis.planned = axis.count
            axis.phase = "settling"
            return
        limit = max(1, e - lead)
        self._run(axis, axis.direction * axis.power, limit)
        axis.planned = axis.count + axis.direction * limit
        axis.phase = "moving"

    def _stall_text(self, a: _Axis) -> str:
        return (f"motor {self.settings.ports[a.index]} ({('base', 'elbow', 'wrist')[a.index]}) "
                f"did not turn for {self.settings.stall_s:g} s at count {a.count} "
                f"(target {a.target})")

    def _learn_coast(self, axis: _Axis) -> None:
        over = (axis.count - axis.planned) * axis.direction
        if axis.speed >= 50:  # slow segments teach little (one count is a large fraction)
            tau = min(0.3, max(0.0, over / axis.speed))
            i = axis.index
            self._coast_s[i] = 0.5 * self._coast_s[i] + 0.5 * tau

    def _drive(self, targets: list[int]) -> None:
        s = self.settings
        axes = [_Axis(i, m.port, t) for i, (m, t) in enumerate(zip(self._motors, targets,
                                                                  strict=True))]
        t0 = time.monotonic()
        try:
            while True:
                if self._stop.is_set():
                    raise EmergencyStopped("emergency stop during move")
                now = time.monotonic()
                if now - t0 > s.move_timeout_s:
                    raise DriverError(f"move not finished after {s.move_timeout_s:g} s "
                                      f"(targets {targets}, counts {[a.count for a in axes]})")
                active = [a for a in axes if a.phase != "done"]
                if not active:
                    return
                for a in active:
                    count, run_state = self._state(a.index)
                    if count != a.count:
                        a.changed_at = now
                    a.count = count
                    if a.phase == "ready":
                        if abs(a.target - a.count) <= s.tolerance:
                            a.phase = "done"
                            self._call("braking", self._motors[a.index].brake)
                        else:
                            self._start_segment(a, now)
                    elif a.phase == "starting":
                        if count != a.start_count:
                            self._limit_segment(a)
                        elif now - a.changed_at > s.stall_s:
                            raise MotorStalled(self._stall_text(a))
                    elif a.phase == "moving":
                        if run_state == 0:  # IDLE: the firmware reached the limit
                            a.phase = "settling"
                        elif now - a.changed_at > s.stall_s:
                            raise MotorStalled(self._stall_text(a))
                    elif a.phase == "settling" and now - a.changed_at >= s.settle_s:
                        self._learn_coast(a)
                        a.phase = "ready"
                time.sleep(s.poll_s)
        except BaseException as exc:
            self._brake_all()
            if isinstance(exc, MotorStalled):
                self._stalled_at = time.monotonic()
            raise
        finally:
            self.last_errors = tuple(a.target - a.count for a in axes)  # type: ignore[assignment]

    def move_to(
        self, joints: tuple[float, float, float], motors: tuple[float, float, float]
    ) -> float:
        """Turn the three motors to ``motors`` (deg from home) at once; returns elapsed seconds.

        Raises :class:`EmergencyStopped`, or a typed :class:`DriverError` (see the module doc).
        """
        if self._stop.is_set():
            raise EmergencyStopped("emergency stop latched")
        t0 = time.monotonic()
        self._check_battery()
        self._drive([int(round(m)) for m in motors])
        return time.monotonic() - t0

    def home(self) -> float:
        return self.move_to(self.kinematics.geometry.home, (0.0, 0.0, 0.0))

    def joints(self) -> tuple[float, float, float]:
        return self.kinematics.joints_from_motors(tuple(self.counts()))  # type: ignore[arg-type]

    def emergency_stop(self) -> None:
        """Latch the stop and brake every motor now (from any thread; each telegram waits at
        most ``telegram_timeout_s`` for the brick's lock)."""
        self._stop.set()
        if self._link_ok:
            self._brake_all()

    def clear_stop(self) -> None:
        self._stop.clear()

    # ------------------------------------------------------------------ light

    def sample(self) -> tuple[int, int]:
        """One light sample: (scaled value 0-1023, brighter = larger; raw ADC value)."""
        v = self._call("reading the light sensor", self._light.get_valid_input_values)
        return int(v.scaled_value), int(v.raw_value)

    def read(self) -> float:
        """One reading in the mission's units (see the module docstring)."""
        cal = self.calibration
        if cal is None:
            raise DriverError("the light sensor is not calibrated: run "
                              "`ii edge --driver nxt calibrate` first")
        scaled, _ = self.sample()
        dw, db = self.settings.levels
        return db + (dw - db) * (scaled - cal.black) / cal.contrast

    def close(self) -> None:
        if self._link_ok and self._brick is not None:
            try:
                for m in self._motors:
                    m.idle()
                self._light.set_illuminated(False)
            except Exception:  # noqa: BLE001 - closing a lost brick must not raise
                pass
        self._link_ok = False
        self._close_brick()


def _tune_transport(brick: Any, seconds: float) -> None:
    """Give the brick's transport a reply timeout (nxt-python's socket and Bluetooth backends
    set none, so a lost reply would block forever; pyusb reads time out after its
    ``default_timeout``, set here too), and switch off Nagle's algorithm on a TCP link: a
    no-reply telegram (``SETOUTPUTSTATE``) followed by a request otherwise waits for the
    relay's delayed ACK, 40 ms on Linux, per command.  The device-file backend cannot time
    out."""
    sock = getattr(brick, "_sock", None)
    inner = getattr(sock, "_sock", None)
    if inner is not None and hasattr(inner, "settimeout"):
        inner.settimeout(seconds)
        if getattr(inner, "family", None) in (socket.AF_INET, socket.AF_INET6):
            inner.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    dev = getattr(sock, "_dev", None)
    if dev is not None and hasattr(dev, "default_timeout"):
        dev.default_timeout = int(seconds * 1000)


def calibrate(driver: NxtDriver, *, references: Mapping[str, tuple[float, float]] | None = None,
              samples: int = 30, ask: Callable[[str], None] | None = None) -> LightCalibration:
    """Measure the light levels on white and black.

    With ``references`` (name -> (x, y) cm, ``white`` and ``black``: patches the arm can reach),
    the arm puts the sensor over each in turn; without, ``ask(message)`` is called so that the
    operator places white, then black, under the sensor.  ``samples`` readings each; the arm
    returns home.  Returns the :class:`LightCalibration` (raises ValueError if white does not
    read brighter than black).
    """
    if samples < 2:
        raise ValueError(f"calibrate: samples must be >= 2, got {samples}")
    kin = driver.kinematics
    got: dict[str, list[tuple[int, int]]] = {}
    moved = False
    for name in ("white", "black"):
        if references and name in references:
            x, y = references[name]
            q = kin.inverse(x, y)
            driver.move_to(q, kin.motor_rotations(q))
            moved = True
        elif ask is not None:
            ask(f"place {name.upper()} under the light sensor, then press Enter")
        else:
            raise ValueError(f"calibrate: no {name} reference patch and nobody to ask")
        got[name] = [driver.sample() for _ in range(samples)]
    if moved:
        driver.home()

    def stats(name: str, k: int) -> tuple[float, float]:
        v = [s[k] for s in got[name]]
        return statistics.fmean(v), statistics.stdev(v)

    (w, wsd), (b, bsd) = stats("white", 0), stats("black", 0)
    (wr, wrsd), (br, brsd) = stats("white", 1), stats("black", 1)
    return LightCalibration(white=w, black=b, white_sd=wsd, black_sd=bsd, white_raw=wr,
                            black_raw=br, white_raw_sd=wrsd, black_raw_sd=brsd, n=samples)
