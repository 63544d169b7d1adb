"""Kinematics of the paper's LEGO MINDSTORMS NXT arm.

The arm has three motors:

* **base** -- turns the whole arm about a vertical axis standing at ``base_xy`` (field cm);
* **elbow** -- a horizontal axis at height ``pivot_height`` (cm above the field) on top of the
  base column; it sets the elevation of the first link (length ``l1``) above horizontal;
* **wrist** -- a horizontal axis at the end of the first link; it sets the angle of the second
  link (length ``l2``) relative to the first.

The light sensor hangs from the end of the second link on a mount that keeps it pointing
straight down (as on the paper's arm); its face is ``sensor_drop`` cm below the link end and must
sit ``sensor_height`` cm above the field when reading.

Joint angles (degrees), ``q = (base, elbow, wrist)``:

* ``base``: azimuth of the arm's vertical plane, measured counter-clockwise from ``base_zero_deg``
  (field frame: 0 deg = +x, 90 deg = +y);
* ``elbow``: elevation of link 1 above horizontal (positive = up);
* ``wrist``: angle of link 2 relative to link 1 (negative = folding down).

Forward kinematics: with ``rho = l1 cos(e) + l2 cos(e + w)`` (horizontal distance from the base
axis) and ``z = pivot_height + l1 sin(e) + l2 sin(e + w) - sensor_drop`` (sensor-face height), the
sensor is at ``base_xy + rho (cos a, sin a)``, ``a = base_zero_deg + base``.
Inverse kinematics uses the elbow-up solution of the planar two-link chain (the only one that
keeps link 1 above the field).

Motor rotations are measured from the home pose (the NXT motors' encoders are relative):
``motor_i = (q_i - home_i) * gear_i`` degrees.  Motors run simultaneously at ``motor_speed`` deg/s
(motor shaft), so a move takes ``max_i |delta motor_i| / motor_speed + settle_time`` seconds
(zero if nothing moves).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from protocol.messages import Reason

JOINTS = ("base", "elbow", "wrist")


class UnreachableError(ValueError):
    """A target the arm cannot reach; :attr:`reason` is a protocol :class:`Reason`."""

    reason: Reason = Reason.OUT_OF_REACH

    def __init__(self, message: str, reason: Reason | None = None) -> None:
        super().__init__(message)
        if reason is not None:
            self.reason = reason


class OutOfReachError(UnreachableError):
    """The target is farther (or nearer) than the links can stretch (or fold)."""

    reason = Reason.OUT_OF_REACH


class JointLimitError(UnreachableError):
    """The target needs a joint angle outside its limits."""

    reason = Reason.JOINT_LIMIT


def _pair(name: str, v: tuple[float, float]) -> tuple[float, float]:
    lo, hi = float(v[0]), float(v[1])
    if not (math.isfinite(lo) and math.isfinite(hi) and hi >= lo):
        raise ValueError(f"arm: {name} must be a finite range (low <= high), got {v}")
    return lo, hi


@dataclass(frozen=True)
class ArmGeometry:
    """Geometry and drive of the arm.  Lengths cm, angles degrees, speeds deg/s, times s.

    The defaults reach the whole 20 cm x 30 cm field from a base 6 cm left of its middle.
    """

    l1: float = 18.0
    l2: float = 18.0
    base_xy: tuple[float, float] = (-6.0, 15.0)
    base_zero_deg: float = 0.0
    pivot_height: float = 10.0
    sensor_drop: float = 2.0
    sensor_height: float = 1.0
    base_limits: tuple[float, float] = (-110.0, 110.0)
    elbow_limits: tuple[float, float] = (-20.0, 110.0)
    wrist_limits: tuple[float, float] = (-170.0, 0.0)
    gear_ratios: tuple[float, float, float] = (7.0, 5.0, 5.0)
    motor_speed: float = 600.0
    settle_time: float = 0.1
    home: tuple[float, float, float] = (0.0, 80.0, -150.0)
    limits: tuple[tuple[float, float], ...] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        for n in ("l1", "l2", "motor_speed"):
            v = float(getattr(self, n))
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"arm: {n} must be > 0, got {v}")
            object.__setattr__(self, n, v)
        for n in ("base_zero_deg", "pivot_height", "sensor_drop", "sensor_height", "settle_time"):
            v = float(getattr(self, n))
            if not math.isfinite(v):
                raise ValueError(f"arm: {n} must be finite, got {v}")
            object.__setattr__(self, n, v)
        if self.settle_time < 0:
            raise ValueError(f"arm: settle_time must be >= 0 s, got {self.settle_time}")
        bx, by = (float(v) for v in self.base_xy)
        if not (math.isfinite(bx) and math.isfinite(by)):
            raise ValueError(f"arm: base_xy must be finite, got {self.base_xy}")
        object.__setattr__(self, "base_xy", (bx, by))
        lims = tuple(_pair(f"{j}_limits", getattr(self, f"{j}_limits")) for j in JOINTS)
        for j, lim in zip(JOINTS, lims, strict=True):
            object.__setattr__(self, f"{j}_limits", lim)
        object.__setattr__(self, "limits", lims)
        gears = tuple(float(g) for g in self.gear_ratios)
        if len(gears) != 3 or not all(math.isfinite(g) and g != 0 for g in gears):
            raise ValueError(f"arm: gear_ratios must be 3 finite non-zero numbers, got {gears}")
        object.__setattr__(self, "gear_ratios", gears)
        home = tuple(float(h) for h in self.home)
        if len(home) != 3:
            raise ValueError(f"arm: home must have 3 joint angles, got {self.home}")
        for j, h, (lo, hi) in zip(JOINTS, home, lims, strict=True):
            if not lo <= h <= hi:
                raise ValueError(f"arm: home {j} angle {h} deg outside its limits [{lo}, {hi}]")
        object.__setattr__(self, "home", home)

    @classmethod
    def from_dict(cls, d: dict) -> ArmGeometry:
        """Build from a plain mapping (e.g. a JSON config); unknown keys raise ValueError."""
        names = {f.name for f in cls.__dataclass_fields__.values() if f.init}
        extra = sorted(set(d) - names)
        if extra:
            raise ValueError(f"arm: unknown geometry key(s) {extra}; known: {sorted(names)}")
        conv = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
        return cls(**conv)

    def describe(self) -> dict:
        """Plain-data description."""
        return {
            f.name: (
                list(getattr(self, f.name))
                if isinstance(getattr(self, f.name), tuple)
                else getattr(self, f.name)
            )
            for f in self.__dataclass_fields__.values()
            if f.init
        }


@dataclass(frozen=True)
class ArmConfig:
    """An arm configuration file: the geometry and the reference patches beside the field.

    ``references``: name -> (x, y) cm of calibration patches the sensor can be put over
    (``white`` and ``black``), empty when the file names none.
    """

    geometry: ArmGeometry = field(default_factory=ArmGeometry)
    references: Mapping[str, tuple[float, float]] = field(default_factory=dict)

    @classmethod
    def from_dict(cls, d: Mapping) -> ArmConfig:
        """Build from the file's mapping: the keys of :class:`ArmGeometry`, optionally
        ``reference_patches`` (``{"white": [x, y], "black": [x, y]}``, cm); keys starting with
        ``_`` are documentation and ignored.  Raises ValueError naming what is wrong."""
        if not isinstance(d, Mapping):
            raise ValueError("arm: the configuration must be a JSON object")
        body = {k: v for k, v in d.items() if not str(k).startswith("_")}
        refs_in = body.pop("reference_patches", {}) or {}
        if not isinstance(refs_in, Mapping):
            raise ValueError("arm: reference_patches must map a name to [x, y] (cm)")
        refs: dict[str, tuple[float, float]] = {}
        for name, xy in refs_in.items():
            try:
                x, y = (float(v) for v in xy)
            except (TypeError, ValueError):
                raise ValueError(f"arm: reference patch {name!r} must be [x, y] in cm, "
                                 f"got {xy!r}") from None
            if not (math.isfinite(x) and math.isfinite(y)):
                raise ValueError(f"arm: reference patch {name!r} is not finite: {xy!r}")
            refs[str(name)] = (x, y)
        return cls(geometry=ArmGeometry.from_dict(body), references=refs)


def load_arm_config(path: str | Path) -> ArmConfig:
    """Read an arm configuration JSON file (see :meth:`ArmConfig.from_dict` and the example
    ``deploy/nxt-arm.json``).  Raises ValueError (bad content) or OSError (unreadable), with
    the file's name in the message."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON ({exc})") from None
    try:
        return ArmConfig.from_dict(data)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{path}: {exc}") from None


@dataclass(frozen=True)
class Pose:
    """A solved arm pose: joint angles and motor rotations from home (deg), sensor point (cm)."""

    joints: tuple[float, float, float]
    motors: tuple[float, float, float]
    x: float
    y: float
    z: float


class Kinematics:
    """Inverse and forward kinematics, motor rotations and move times of an :class:`ArmGeometry`."""

    def __init__(self, geometry: ArmGeometry | None = None) -> None:
        self.geometry = geometry or ArmGeometry()

    # ---- forward

    def forward(
        self, joints: tuple[float, float, float] | np.ndarray
    ) -> tuple[float, float, float]:
        """Sensor-face position (x, y, z) in cm for joint angles (deg)."""
        g = self.geometry
        b, e, w = (math.radians(float(v)) for v in joints)
        rho = g.l1 * math.cos(e) + g.l2 * math.cos(e + w)
        z = g.pivot_height + g.l1 * math.sin(e) + g.l2 * math.sin(e + w) - g.sensor_drop
        a = math.radians(g.base_zero_deg) + b
        return g.base_xy[0] + rho * math.cos(a), g.base_xy[1] + rho * math.sin(a), z

    def forward_many(self, joints: np.ndarray) -> np.ndarray:
        """Vectorized :meth:`forward`: joints (n, 3) deg -> positions (n, 3) cm."""
        g = self.geometry
        q = np.radians(np.asarray(joints, dtype=float).reshape(-1, 3))
        b, e, w = q[:, 0], q[:, 1], q[:, 2]
        rho = g.l1 * np.cos(e) + g.l2 * np.cos(e + w)
        z = g.pivot_height + g.l1 * np.sin(e) + g.l2 * np.sin(e + w) - g.sensor_drop
        a = math.radians(g.base_zero_deg) + b
        return np.stack([g.base_xy[0] + rho * np.cos(a), g.base_xy[1] + rho * np.sin(a), z], 1)

    # ---- inverse

    def inverse(self, x: float, y: float) -> tuple[float, float, float]:
        """Joint angles (deg) putting the sensor face over (x, y) cm at ``sensor_height``.

        Raises :class:`OutOfReachError` or :class:`JointLimitError` (both
        :class:`UnreachableError`, a ``ValueError``) naming the problem.
        """
        g = self.geometry
        x, y = float(x), float(y)
        if not (math.isfinite(x) and math.isfinite(y)):
            raise OutOfReachError(f"target ({x}, {y}) is not finite")
        dx, dy = x - g.base_xy[0], y - g.base_xy[1]
        rho = math.hypot(dx, dy)
        dz = g.sensor_height + g.sensor_drop - g.pivot_height
        d2 = rho * rho + dz * dz
        c = (d2 - g.l1 * g.l1 - g.l2 * g.l2) / (2.0 * g.l1 * g.l2)
        if c > 1.0 + 1e-12:
            raise OutOfReachError(
                f"target ({x:.3f}, {y:.3f}) cm is {math.sqrt(d2):.3f} cm from the elbow pivot, "
                f"beyond the arm's reach l1 + l2 = {g.l1 + g.l2:.3f} cm"
            )
        if c < -1.0 - 1e-12:
            raise OutOfReachError(
                f"target ({x:.3f}, {y:.3f}) cm is {math.sqrt(d2):.3f} cm from the elbow pivot, "
                f"nearer than the folded arm reaches |l1 - l2| = {abs(g.l1 - g.l2):.3f} cm"
            )
        c = min(1.0, max(-1.0, c))
        w = -math.acos(c)  # elbow-up: link 2 folds down
        e = math.atan2(dz, rho) - math.atan2(g.l2 * math.sin(w), g.l1 + g.l2 * math.cos(w))
        if rho > 1e-12:
            b = math.atan2(dy, dx) - math.radians(g.base_zero_deg)
            b = (b + math.pi) % (2.0 * math.pi) - math.pi  # wrap to [-180, 180)
        else:  # straight above the base axis: any azimuth works, keep the current zero
            b = 0.0
        q = (math.degrees(b), math.degrees(e), math.degrees(w))
        self.check_limits(q, target=(x, y))
        return q

    def check_limits(
        self, joints: tuple[float, float, float], target: tuple[float, float] | None = None
    ) -> None:
        """Raise :class:`JointLimitError` if any joint angle (deg) is outside its limits."""
        where = f" for target ({target[0]:.3f}, {target[1]:.3f}) cm" if target else ""
        for name, q, (lo, hi) in zip(JOINTS, joints, self.geometry.limits, strict=True):
            if not lo - 1e-9 <= q <= hi + 1e-9:
                raise JointLimitError(
                    f"{name} angle {q:.3f} deg{where} is outside its limits [{lo}, {hi}] deg"
                )

    def reachable(self, x: float, y: float) -> bool:
        """True if :meth:`inverse` succeeds for (x, y) cm."""
        try:
            self.inverse(x, y)
        except UnreachableError:
            return False
        return True

    # ---- motors and time

    def motor_rotations(self, joints: tuple[float, float, float]) -> tuple[float, float, float]:
        """Motor rotations from home (deg of motor shaft): (joint - home) * gear ratio."""
        g = self.geometry
        return tuple(  # type: ignore[return-value]
            (q - h) * r for q, h, r in zip(joints, g.home, g.gear_ratios, strict=True)
        )

    def joints_from_motors(self, motors: tuple[float, float, float]) -> tuple[float, float, float]:
        """Inverse of :meth:`motor_rotations`: joint angles (deg) from motor rotations (deg)."""
        g = self.geometry
        return tuple(  # type: ignore[return-value]
            h + m / r for m, h, r in zip(motors, g.home, g.gear_ratios, strict=True)
        )

    def joint_move_time(
        self, q_from: tuple[float, float, float], q_to: tuple[float, float, float]
    ) -> float:
        """Seconds to move between two joint poses (deg): slowest motor + settle, 0 if still."""
        m0 = self.motor_rotations(q_from)
        m1 = self.motor_rotations(q_to)
        travel = max(abs(b - a) for a, b in zip(m0, m1, strict=True))
        if travel == 0.0:
            return 0.0
        return travel / self.geometry.motor_speed + self.geometry.settle_time

    def move_time(
        self, p_from: tuple[float, float] | None, p_to: tuple[float, float] | None
    ) -> float:
        """Seconds to move the sensor from point ``p_from`` to ``p_to`` (cm; ``None`` = home).

        Raises :class:`UnreachableError` if either point is unreachable.
        """
        q0 = self.geometry.home if p_from is None else self.inverse(*p_from)
        q1 = self.geometry.home if p_to is None else self.inverse(*p_to)
        return self.joint_move_time(q0, q1)

    def solve(self, x: float, y: float) -> Pose:
        """Full pose for target (x, y) cm: joints, motor rotations, reached point (by FK)."""
        q = self.inverse(x, y)
        fx, fy, fz = self.forward(q)
        return Pose(joints=q, motors=self.motor_rotations(q), x=fx, y=fy, z=fz)
