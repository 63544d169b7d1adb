"""What the emulated brick is wired to: the arm's three motors, its light sensor, its battery.

Motor model (one NXT motor on each output port, shaft angle ``theta`` in degrees, speed
``omega`` in deg/s).  The motor's torque-speed line is linear: with the applied power ``u``
(-100..100, what the firmware's output module drives the H-bridge with), the battery voltage
``V`` and a load ``lam`` (fraction of the stall torque opposing positive rotation), the speed it
settles to is ``omega_ss = omega0 * (V / V_NOMINAL) * (u / 100) - omega0 * lam_eff`` with
``omega0`` = :data:`NO_LOAD_SPEED` deg/s; static friction ``friction`` holds the shaft while the
drive is weaker than it.  The speed approaches ``omega_ss`` with the time constant ``tau``
(:data:`TAU_DRIVE` driven, :data:`TAU_BRAKE` braked -- H-bridge shorted --, :data:`TAU_COAST`
floating).  The load of each joint is friction plus gravity on the links (elbow and wrist, by
the cosine of the link's elevation), referred to the motor shaft, so raising the arm is slower
than lowering it and a weak battery slows every motor.

Joint angles follow the shaft angles through the gear ratios of the arm geometry
(:class:`protocol.kinematics.ArmGeometry`): ``q_i = home_i + theta_i / gear_i``; the arm starts in
its home pose (``theta = 0``).

Light sensor (LEGO 9844 on S1): the fraction ``f`` of its footprint over white (the scene's
shape, or a reference patch) is read at the sensor position given by forward kinematics, with a
Gaussian footprint whose FWHM is the scene's ``psf_width`` at the reading height
``sensor_height`` and grows in proportion to the height above the field.  Reflectance
``r = BLACK_REFLECTANCE + (WHITE_REFLECTANCE - BLACK_REFLECTANCE) * f``; light on the
photodiode ``light = r * FLOOD (floodlight on) + ambient * (AMBIENT_DIRECT + AMBIENT_REFLECTED
* r)``; raw ADC ``raw = RAW_DARK - RAW_PER_LIGHT * light`` plus Gaussian noise, rounded and
clipped to 0..1023 (the ADC reads *lower* for more light).  The ambient-light setting thus sets
both levels: with the default ambient 0.3 and the floodlight on, white reads about 504 and black
about 714 (normalized by the firmware, about 576 and 267); brighter rooms shrink the contrast,
and without the floodlight the two are a few counts apart.  Noise: ``noise_raw`` ADC counts sd,
or, with ``noise_levels``, that many white-black contrasts (the reading units of a mission).

Times are *simulated* seconds (the server scales wall time by its speed factor).
"""

from __future__ import annotations

import dataclasses
import math
import threading
from dataclasses import dataclass, field

import numpy as np

from protocol.kinematics import ArmGeometry, Kinematics
from sim.scene import CircleShape, Scene

V_NOMINAL_MV = 9000.0
"""Battery voltage at which :data:`NO_LOAD_SPEED` holds, mV."""
NO_LOAD_SPEED = 1000.0
"""No-load speed of the NXT motor at full power and nominal voltage, deg/s (about 170 rpm)."""
TAU_DRIVE = 0.05
"""Time constant of the driven motor, s."""
TAU_BRAKE = 0.008
"""Time constant of the braked (shorted) motor, s."""
TAU_COAST = 0.06
"""Time constant of the floating motor (gearbox friction), s."""

WHITE_REFLECTANCE = 0.8
BLACK_REFLECTANCE = 0.25
FLOOD = 1.0
AMBIENT_DIRECT = 0.2
AMBIENT_REFLECTED = 0.3
RAW_DARK = 830.0
RAW_PER_LIGHT = 350.0
DEFAULT_AMBIENT = 0.3
DEFAULT_NOISE_RAW = 1.5
"""Default ADC noise sd, counts."""

REFERENCE_PATCHES: dict[str, tuple[float, float]] = {"white": (-2.0, 4.0), "black": (-2.0, 26.0)}
"""The emulator's own reference patches (cm, field frame): a white and a black disc of radius
:data:`PATCH_RADIUS` beside the field, reachable by the default arm.  ``calibrate`` reads them."""
PATCH_RADIUS = 1.5


@dataclass
class Motor:
    """One motor's physical state: shaft angle (deg), speed (deg/s), and what loads it."""

    theta: float = 0.0
    omega: float = 0.0
    friction: float = 0.06
    gravity: float = 0.0  # load fraction opposing positive rotation, set from the pose
    blocked_until: float = -1.0  # simulated time until which the shaft cannot turn

    def step(self, dt: float, t: float, u: float, mode: str, volts: float) -> None:
        """Advance ``dt`` s: ``u`` power -100..100, ``mode`` 'drive' | 'brake' | 'coast'."""
        if t < self.blocked_until:
            self.omega = 0.0
            return
        if mode == "drive":
            drive = (u / 100.0) * volts / V_NOMINAL_MV
            load = self.gravity
            if abs(drive - load) <= self.friction and abs(self.omega) < 1.0:
                target = 0.0
            else:
                net = drive - load
                net -= math.copysign(min(self.friction, abs(net)), net)
                target = NO_LOAD_SPEED * net
            tau = TAU_DRIVE
        elif mode == "brake":
            target, tau = 0.0, TAU_BRAKE
        else:
            target, tau = 0.0, TAU_COAST
        a = min(1.0, dt / tau)
        self.omega += (target - self.omega) * a
        if mode != "drive" and abs(self.omega) < 0.5:
            self.omega = 0.0
        self.theta += self.omega * dt

    def regulated_power(self, speed_deg_s: float, volts: float) -> float:
        """Power the firmware's speed regulation settles on for ``speed_deg_s`` (clamped)."""
        if speed_deg_s == 0:
            return 0.0
        net = speed_deg_s / NO_LOAD_SPEED
        drive = net + self.gravity + math.copysign(self.friction, net)
        return max(-100.0, min(100.0, 100.0 * drive * V_NOMINAL_MV / volts))


@dataclass
class LightModel:
    """Light levels on the photodiode and the ADC (see the module docstring)."""

    ambient: float = DEFAULT_AMBIENT
    noise_raw: float = DEFAULT_NOISE_RAW
    noise_levels: float | None = None

    def raw_mean(self, reflectance: np.ndarray | float, flood: bool) -> np.ndarray:
        r = np.asarray(reflectance, dtype=float)
        light = r * (FLOOD if flood else 0.0) + self.ambient * (AMBIENT_DIRECT
                                                                + AMBIENT_REFLECTED * r)
        return RAW_DARK - RAW_PER_LIGHT * light

    def contrast(self, flood: bool) -> float:
        """Raw ADC black minus white, counts."""
        lv = self.raw_mean(np.array([WHITE_REFLECTANCE, BLACK_REFLECTANCE]), flood)
        return float(lv[1] - lv[0])

    def noise_sd(self, flood: bool) -> float:
        if self.noise_levels is not None:
            return float(self.noise_levels) * abs(self.contrast(flood))
        return float(self.noise_raw)


@dataclass
class World:
    """The arm (its motors on ports A, B, C), the scene under the light sensor, the battery.

    ``geometry``: the arm (gear ratios, home pose, links); ``scene``: what lies on the field;
    ``references``: reference patches (name -> (x, y) cm; "white" is white, anything else
    black); ``seed``: noise seed (reading ``k`` uses ``default_rng([seed, k])``).
    """

    geometry: ArmGeometry = field(default_factory=ArmGeometry)
    scene: Scene | None = None
    light: LightModel = field(default_factory=LightModel)
    references: dict[str, tuple[float, float]] = field(
        default_factory=lambda: dict(REFERENCE_PATCHES))
    seed: int = 0
    battery_mv: float = 8200.0
    gravity_elbow: float = 0.12
    gravity_wrist: float = 0.06

    def __post_init__(self) -> None:
        if self.scene is None:
            from sim.scene import DEFAULT_SHAPE

            self.scene = Scene(DEFAULT_SHAPE)
        self.kinematics = Kinematics(self.geometry)
        self.motors = [Motor(friction=f) for f in (0.05, 0.06, 0.06)]
        self.readings = 0
        self.lock = threading.RLock()
        self._patches = [(CircleShape(x, y, PATCH_RADIUS), name == "white")
                         for name, (x, y) in self.references.items()]

    def joints(self) -> tuple[float, float, float]:
        """Joint angles (deg) from the shaft angles."""
        g = self.geometry
        return tuple(h + m.theta / r for h, m, r in  # type: ignore[return-value]
                     zip(g.home, self.motors, g.gear_ratios, strict=True))

    def sensor_position(self) -> tuple[float, float, float]:
        """Where the light sensor's face is (x, y, z), cm."""
        return self.kinematics.forward(self.joints())

    def update_loads(self) -> None:
        """Gravity on the elbow and wrist at the current pose, referred to their motors."""
        g = self.geometry
        _, e, w = (math.radians(v) for v in self.joints())
        self.motors[1].gravity = (self.gravity_elbow * math.cos(e)
                                  * math.copysign(1.0, g.gear_ratios[1]))
        self.motors[2].gravity = (self.gravity_wrist * math.cos(e + w)
                                  * math.copysign(1.0, g.gear_ratios[2]))

    def white_fraction(self, x: float, y: float, z: float) -> float:
        """Fraction of the footprint over white at the sensor position (cm)."""
        scene = self.scene
        assert scene is not None
        h = max(0.05, z) / max(0.05, self.geometry.sensor_height)
        width = scene.psf_width * h
        sc = dataclasses.replace(scene, psf_width=width) if width != scene.psf_width else scene
        f = float(sc.white_fraction(np.array([x]), np.array([y]))[0])
        for shape, white in self._patches:
            if width > 0:
                fp = float(shape.coverage(np.array([x]), np.array([y]), sc.psf_sd)[0])
            else:
                fp = float(shape.inside(np.array([x]), np.array([y]))[0])
            if white:
                f = max(f, fp)
            else:
                f = min(f, 1.0 - fp)
        return min(1.0, max(0.0, f))

    def raw_light(self, flood: bool) -> int:
        """One raw ADC sample of the light sensor where it is now (0..1023)."""
        x, y, z = self.sensor_position()
        f = self.white_fraction(x, y, z)
        refl = BLACK_REFLECTANCE + (WHITE_REFLECTANCE - BLACK_REFLECTANCE) * f
        rng = np.random.default_rng([self.seed, self.readings])
        self.readings += 1
        raw = float(self.light.raw_mean(refl, flood)) + self.light.noise_sd(flood) * float(
            rng.standard_normal())
        return int(min(1023, max(0, round(raw))))
