"""The simulated scene: one white shape on the black field, and the light sensor that reads it.

Coordinates are field cm (the field is ``[0, 20] x [0, 30]`` by default); angles in degrees.

The noise-free *level* at a point is ``d_black + (d_white - d_black) * f`` where ``f`` is the
fraction of the sensor's footprint that sees white:

* without a point-spread function (``psf_width = 0``) ``f`` is 1 inside the shape (edges
  included) and 0 outside;
* with a Gaussian point-spread function of full width at half maximum ``psf_width`` (cm), the
  footprint is an isotropic 2-D Gaussian of standard deviation ``s = psf_width / (2 sqrt(2 ln 2))``
  centred on the point, and ``f`` is the footprint's probability mass over the shape.  It is
  computed in closed form, not by sampling: for a disc of radius ``r`` at distance ``d`` from the
  point, ``f = P[chi'^2_2(nc=(d/s)^2) <= (r/s)^2]`` (non-central chi-square CDF); for a square, the
  isotropic Gaussian factorizes along the square's own axes, so with the point at ``(u, v)`` in the
  square's frame and half-side ``h``,
  ``f = [Phi((h-u)/s) - Phi((-h-u)/s)] * [Phi((h-v)/s) - Phi((-h-v)/s)]``.

Shapes are registered by name (:func:`register_shape`, :data:`SHAPES`): :func:`parse_shape` and
:func:`make_shape` look them up, so a new simulated shape is one new registered class (any frozen
dataclass whose fields are its parameters, in the order of the ground's model of the same name,
with ``name``, ``params``, ``inside`` and, for a point-spread function, ``coverage``).

Calibration reference patches (:class:`ReferencePatch`, :data:`DEFAULT_PATCHES`): cards of known
colour, discs of radius :data:`PATCH_RADIUS` cm lying *on top* of everything, off the field and
within the arm's reach: a white one centred at (5, -10) and a black one at (15, -10) cm, 5 cm
below the field's lower edge (the ground's default mission lists the same points,
``ground.records.PATCHES``; the simulator does not import the ground).  A point sensor inside a
patch reads the patch's level.  With a footprint, the white fraction is ``f = f_shape (1 - m) +
m_white``, where ``m`` is the footprint's mass on the patches and ``m_white`` its mass on the
white ones (disc masses, non-central chi-square as above); this treats the shape and the cards
as independent within the footprint, exact where the footprint meets only one of them, which is
everywhere a mission reads (the field's points are 5 cm from a card, the cards' centres 5 cm
from their edge: at FWHM 2.5 cm the footprint's mass on the card read at its centre is
1 - 1.5e-5, at 3.5 cm 0.9965, and the mass of a field reading's footprint on a card is below
4e-4).

A reading is the level plus Gaussian noise of standard deviation ``sigma``.  :class:`Sensor` makes
reading number ``k`` from ``numpy.random.default_rng([seed, k])``, so the same seed gives the same
readings in the same order whatever process takes them (an edge restarted from its journal resumes
the same noise sequence).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol, TypeVar

import numpy as np
from scipy.special import ndtr

FWHM_PER_SIGMA = 2.0 * math.sqrt(2.0 * math.log(2.0))
"""Full width at half maximum of a Gaussian, in units of its standard deviation (~2.3548)."""


def _finite(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"scene: {name} must be finite, got {value}")
    return value


class Shape(Protocol):
    """A white shape on the field (cm, degrees): what :class:`Scene` uses of it."""

    name: str

    @property
    def params(self) -> tuple[float, ...]: ...  # pragma: no cover - protocol

    def inside(self, x: np.ndarray, y: np.ndarray) -> np.ndarray: ...  # pragma: no cover

    def coverage(self, x: np.ndarray, y: np.ndarray, s: float) -> np.ndarray:
        ...  # pragma: no cover - protocol


S = TypeVar("S", bound=type)

SHAPES: dict[str, type] = {}
"""The registered simulated shapes by name (:func:`register_shape`), in registration order."""


def register_shape(cls: S) -> S:
    """Register a shape class (a frozen dataclass) under its ``name``; a class decorator.
    The same class again is a no-op; another class under a taken name is refused."""
    name = getattr(cls, "name", None)
    if not isinstance(name, str) or not name or ":" in name:
        raise ValueError(f"scene: shape class {cls.__name__} needs a name")
    if not dataclasses.is_dataclass(cls):
        raise ValueError(f"scene: shape class {cls.__name__} must be a dataclass")
    known = SHAPES.get(name)
    if known is not None and known is not cls:
        raise ValueError(f"scene: the shape name {name!r} is taken by {known.__name__}")
    SHAPES[name] = cls
    return cls


def _syntax(cls: type) -> str:
    """``name:FIELD1,FIELD2,...`` (a class may set its own ``syntax``)."""
    own = getattr(cls, "syntax", None)
    if isinstance(own, str):
        return own
    return f"{cls.name}:" + ",".join(f.name.upper() for f in dataclasses.fields(cls))


def _or_list(items: Sequence[str]) -> str:
    items = list(items)
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + " or " + items[-1]


def make_shape(name: str, params: Sequence[float]) -> Shape:
    """The registered shape ``name`` with its parameters (extra trailing values ignored, as the
    ground's parameter vectors may carry more)."""
    cls = SHAPES.get(name)
    if cls is None:
        raise ValueError(f"scene: unknown model {name!r} ({_or_list(list(SHAPES))})")
    n = len(dataclasses.fields(cls))
    return cls(*[float(v) for v in params][:n])


@register_shape
@dataclass(frozen=True)
class CircleShape:
    """White disc of centre (x0, y0) and radius r, cm."""

    x0: float
    y0: float
    r: float

    def __post_init__(self) -> None:
        for n in ("x0", "y0", "r"):
            object.__setattr__(self, n, _finite(n, getattr(self, n)))
        if not self.r > 0:
            raise ValueError(f"scene: circle radius r must be > 0 cm, got {self.r}")

    name = "circle"

    @property
    def params(self) -> tuple[float, ...]:
        """(x0, y0, r) in cm, in the order of ground's Circle model."""
        return (self.x0, self.y0, self.r)

    def inside(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Boolean mask (m,): points inside the disc, edge included."""
        dx = np.asarray(x, dtype=float) - self.x0
        dy = np.asarray(y, dtype=float) - self.y0
        return dx * dx + dy * dy <= self.r * self.r

    def coverage(self, x: np.ndarray, y: np.ndarray, s: float) -> np.ndarray:
        """Mass (m,) of an isotropic Gaussian footprint of sd ``s`` cm over the disc."""
        # the non-central chi-square cdf with 2 degrees of freedom; scipy.special's, not
        # scipy.stats.ncx2 (the same values: importing scipy.stats costs 1.3 s of CPU)
        from scipy.special import chndtr

        dx = np.asarray(x, dtype=float) - self.x0
        dy = np.asarray(y, dtype=float) - self.y0
        nc = (dx * dx + dy * dy) / (s * s)
        return np.clip(chndtr((self.r / s) ** 2, 2, nc), 0.0, 1.0)


@register_shape
@dataclass(frozen=True)
class SquareShape:
    """White square of centre (x0, y0), half-side ``half`` (cm), rotated ``angle`` degrees."""

    x0: float
    y0: float
    half: float
    angle: float = 0.0

    def __post_init__(self) -> None:
        for n in ("x0", "y0", "half", "angle"):
            object.__setattr__(self, n, _finite(n, getattr(self, n)))
        if not self.half > 0:
            raise ValueError(f"scene: square half-side must be > 0 cm, got {self.half}")

    name = "square"
    syntax = "square:X0,Y0,HALF,ANGLE_DEG"

    @property
    def params(self) -> tuple[float, ...]:
        """(x0, y0, half, angle) in cm and degrees, in the order of ground's Square model."""
        return (self.x0, self.y0, self.half, self.angle)

    def _frame(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        dx = np.asarray(x, dtype=float) - self.x0
        dy = np.asarray(y, dtype=float) - self.y0
        a = math.radians(self.angle)
        c, s = math.cos(a), math.sin(a)
        return c * dx + s * dy, -s * dx + c * dy

    def inside(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Boolean mask (m,): points inside the square, edges included."""
        u, v = self._frame(x, y)
        return (np.abs(u) <= self.half) & (np.abs(v) <= self.half)

    def coverage(self, x: np.ndarray, y: np.ndarray, s: float) -> np.ndarray:
        """Mass (m,) of an isotropic Gaussian footprint of sd ``s`` cm over the square."""
        u, v = self._frame(x, y)
        h = self.half
        fu = ndtr((h - u) / s) - ndtr((-h - u) / s)
        fv = ndtr((h - v) / s) - ndtr((-h - v) / s)
        return np.clip(fu * fv, 0.0, 1.0)


PATCH_RADIUS = 5.0
"""Radius of a calibration reference patch, cm (large enough that a footprint of FWHM up to
2.5 cm read at its centre sees nothing else)."""
PATCH_COLOURS = ("white", "black")


@dataclass(frozen=True)
class ReferencePatch:
    """A calibration reference card of known ``colour`` (``white`` or ``black``): a disc of
    radius ``radius`` cm centred at (``x``, ``y``) cm, lying on top of the field and the shape."""

    x: float
    y: float
    colour: str
    radius: float = PATCH_RADIUS

    def __post_init__(self) -> None:
        for n in ("x", "y", "radius"):
            object.__setattr__(self, n, _finite(f"patch {n}", getattr(self, n)))
        if self.colour not in PATCH_COLOURS:
            raise ValueError(f"scene: patch colour must be white or black, got {self.colour!r}")
        if not self.radius > 0:
            raise ValueError(f"scene: patch radius must be > 0 cm, got {self.radius}")

    def inside(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Boolean mask (m,): points on the card, edge included."""
        return CircleShape(self.x, self.y, self.radius).inside(x, y)

    def coverage(self, x: np.ndarray, y: np.ndarray, s: float) -> np.ndarray:
        """Mass (m,) of an isotropic Gaussian footprint of sd ``s`` cm on the card (0 beyond
        ``radius + 8 s`` from its centre, where it is below 1e-14)."""
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        out = np.zeros(x.shape)
        near = np.hypot(x - self.x, y - self.y) < self.radius + 8.0 * s
        if near.any():
            out[near] = CircleShape(self.x, self.y, self.radius).coverage(x[near], y[near], s)
        return out

    def describe(self) -> dict:
        return {"x": self.x, "y": self.y, "colour": self.colour, "radius": self.radius}


DEFAULT_PATCHES = (ReferencePatch(5.0, -10.0, "white"), ReferencePatch(15.0, -10.0, "black"))
"""The simulated workspace's calibration patches (cm): white at (5, -10), black at (15, -10)."""


@dataclass(frozen=True)
class Scene:
    """A shape, the sensor levels on white and black, its noise sd, and its footprint width.

    ``d_white``, ``d_black``, ``sigma`` are in sensor units; ``psf_width`` is the FWHM of the
    Gaussian footprint in cm (0 = a point sensor); ``field_x``, ``field_y`` bound the field in cm;
    ``patches``: the calibration reference patches off the field (default
    :data:`DEFAULT_PATCHES`; ``()`` for none).
    """

    shape: Shape
    d_white: float = 1.0
    d_black: float = 0.0
    sigma: float = 0.1
    psf_width: float = 0.0
    field_x: tuple[float, float] = (0.0, 20.0)
    field_y: tuple[float, float] = (0.0, 30.0)
    patches: tuple[ReferencePatch, ...] = DEFAULT_PATCHES

    def __post_init__(self) -> None:
        object.__setattr__(self, "patches", tuple(self.patches))
        for p in self.patches:
            if not isinstance(p, ReferencePatch):
                raise ValueError(f"scene: patches must be ReferencePatch values, got {p!r}")
        for n in ("d_white", "d_black", "sigma", "psf_width"):
            object.__setattr__(self, n, _finite(n, getattr(self, n)))
        if self.sigma < 0:
            raise ValueError(f"scene: sigma must be >= 0, got {self.sigma}")
        if self.psf_width < 0:
            raise ValueError(f"scene: psf_width must be >= 0 cm, got {self.psf_width}")
        for n in ("field_x", "field_y"):
            lo, hi = (_finite(n, v) for v in getattr(self, n))
            if not hi > lo:
                raise ValueError(f"scene: empty {n} range [{lo}, {hi}]")
            object.__setattr__(self, n, (lo, hi))

    @property
    def psf_sd(self) -> float:
        """Standard deviation of the Gaussian footprint, cm (0 without PSF)."""
        return self.psf_width / FWHM_PER_SIGMA

    def on_field(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Boolean mask: points within the field rectangle (edges included)."""
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        return (
            (x >= self.field_x[0])
            & (x <= self.field_x[1])
            & (y >= self.field_y[0])
            & (y <= self.field_y[1])
        )

    def white_fraction(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Fraction (m,) of the footprint on white at each point (0 or 1 without PSF), the
        calibration patches on top of the shape (see the module docstring)."""
        if self.psf_width == 0:
            f = self.shape.inside(x, y).astype(float)
            for p in self.patches:
                f = np.where(p.inside(x, y), 1.0 if p.colour == "white" else 0.0, f)
            return f
        s = self.psf_sd
        f = self.shape.coverage(x, y, s)
        if self.patches:
            masses = [(p.coverage(x, y, s), p.colour) for p in self.patches]
            on = sum(m for m, _ in masses)
            white = sum(m for m, c in masses if c == "white")
            f = np.clip(f * (1.0 - on) + white, 0.0, 1.0)
        return f

    def patch_at(self, x: float, y: float) -> ReferencePatch | None:
        """The calibration patch under the point (x, y) cm, or None."""
        for p in self.patches:
            if bool(p.inside(np.asarray([x]), np.asarray([y]))[0]):
                return p
        return None

    def level(self, x: np.ndarray | float, y: np.ndarray | float) -> np.ndarray:
        """Noise-free expected reading at the points, shape of ``np.broadcast(x, y)``."""
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        shape = np.broadcast(x, y).shape
        xf, yf = np.broadcast_to(x, shape).ravel(), np.broadcast_to(y, shape).ravel()
        f = self.white_fraction(xf, yf)
        return (self.d_black + (self.d_white - self.d_black) * f).reshape(shape)

    def read(self, x: np.ndarray | float, y: np.ndarray | float, rng: np.random.Generator):
        """Noisy readings: level plus N(0, sigma^2) drawn from ``rng``."""
        lv = self.level(x, y)
        return lv + self.sigma * rng.standard_normal(lv.shape)

    def describe(self) -> dict:
        """Plain-data description (for logs and summaries)."""
        names = [f.name for f in dataclasses.fields(self.shape)]
        return {
            "shape": self.shape.name,
            "params": dict(zip(names, self.shape.params, strict=True)),
            "d_white": self.d_white,
            "d_black": self.d_black,
            "sigma": self.sigma,
            "psf_width": self.psf_width,
            "field": {"x": list(self.field_x), "y": list(self.field_y)},
            "patches": [p.describe() for p in self.patches],
        }


@dataclass
class Sensor:
    """A seeded noisy light sensor over a :class:`Scene`.

    Reading ``k`` (counting from ``start_index``) uses ``default_rng([seed, k])``; :attr:`index`
    is the number of the next reading.
    """

    scene: Scene
    seed: int = 0
    start_index: int = 0
    index: int = field(init=False)

    def __post_init__(self) -> None:
        if self.seed < 0 or self.start_index < 0:
            raise ValueError("sensor: seed and start_index must be >= 0")
        self.index = self.start_index

    def read(self, x: float, y: float) -> float:
        """One noisy reading at (x, y) cm; advances :attr:`index`."""
        rng = np.random.default_rng([self.seed, self.index])
        self.index += 1
        return float(self.scene.read(float(x), float(y), rng))


def parse_shape(text: str) -> Shape:
    """Parse a registered shape's text form, e.g. ``circle:X0,Y0,R`` or
    ``square:X0,Y0,HALF[,ANGLE_DEG]`` (cm, degrees; trailing parameters with a default may be
    left out)."""
    kind, sep, rest = str(text).partition(":")
    try:
        values = [float(v) for v in rest.split(",")] if sep else []
    except ValueError:
        raise ValueError(f"scene: bad numbers in {text!r}") from None
    cls = SHAPES.get(kind.strip().lower())
    if cls is not None:
        fields = dataclasses.fields(cls)
        required = sum(1 for f in fields if f.default is dataclasses.MISSING
                       and f.default_factory is dataclasses.MISSING)
        if required <= len(values) <= len(fields):
            return cls(*values)
    forms = _or_list([_syntax(c) for c in SHAPES.values()])
    raise ValueError(f"scene: {text!r} is not {forms} (cm, degrees)")


DEFAULT_SHAPE = CircleShape(12.0, 17.0, 4.0)
"""Default scene shape, cm (a disc fully on the field)."""
