"""Hypotheses: parameterized shapes on the field, their priors and their likelihood.

A *model* is a set of hypotheses indexed by a parameter vector ``theta``.  The prior is uniform
over a box (Knuth, Erner & Frasso 2007, eqs. 5-7).  A hypothesis predicts the light level at a
point: ``d_white`` inside the shape and ``d_black`` outside, and a reading is that level plus
Gaussian noise of standard deviation ``sigma`` (eq. 8).

Shape knowledge lives with the shape: a model class answers "draw me" (:meth:`Model.outlines`,
outline points in cm), "parse me" (:meth:`Model.parse` reads ``circle:X0,Y0,R``-style text;
:meth:`Model.syntax` writes the form), "my period" (:attr:`Model.periods`, e.g. a square's
quarter turn) and which parameter is its size (:attr:`Model.size_parameter`).  Classes are
registered by name with :func:`register_model`; :func:`make_model`, :func:`model_class` and
:func:`parse_scene` look them up, so a new shape is one new registered class here (plus, for
simulated missions, its counterpart registered with :func:`sim.scene.register_shape`).

Everything is vectorized: ``theta`` has shape ``(n, ndim)`` (n hypotheses) and the measurement
points ``x``, ``y`` have shape ``(m,)``; predictions have shape ``(n, m)``.
Lengths are in cm, angles in degrees.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TypeVar

import numpy as np

from ground.records import FIELD_X, FIELD_Y, RADIUS
from ground.science.sensor import Levels, SensorModel


@dataclass(frozen=True)
class Parameter:
    """One model parameter with a uniform prior on ``[low, high]`` in ``unit``."""

    name: str
    unit: str
    low: float
    high: float

    def __post_init__(self) -> None:
        for bound in ("low", "high"):
            if not math.isfinite(getattr(self, bound)):
                raise ValueError(f"parameter {self.name!r}: {bound} must be finite")
        if not self.high > self.low:
            raise ValueError(
                f"parameter {self.name!r}: empty prior range [{self.low}, {self.high}] "
                f"(high must exceed low)"
            )

    @property
    def width(self) -> float:
        return self.high - self.low


@dataclass(frozen=True)
class Field:
    """The rectangular field in cm."""

    x: tuple[float, float] = FIELD_X
    y: tuple[float, float] = FIELD_Y

    def __post_init__(self) -> None:
        for axis in ("x", "y"):
            lo, hi = getattr(self, axis)
            if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
                raise ValueError(f"field: empty or non-finite {axis} range [{lo}, {hi}]")

    def contains(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Boolean mask of points inside the field (edges included)."""
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        return (x >= self.x[0]) & (x <= self.x[1]) & (y >= self.y[0]) & (y <= self.y[1])


@dataclass(frozen=True)
class Data:
    """Readings ``value`` taken at points (``x``, ``y``) in cm; all arrays have shape (m,).

    ``known_f``: for a reading of a calibration patch, the known white fraction of its footprint
    (1 on a white patch, 0 on a black one), NaN for a reading of the field; None when every
    reading is of the field.
    """

    x: np.ndarray
    y: np.ndarray
    value: np.ndarray
    known_f: np.ndarray | None = None

    def __post_init__(self) -> None:
        arrays = {}
        for name in ("x", "y", "value"):
            a = np.atleast_1d(np.asarray(getattr(self, name), dtype=float))
            if a.ndim != 1:
                raise ValueError(f"data: {name} must be one-dimensional, got shape {a.shape}")
            bad = ~np.isfinite(a)
            if bad.any():
                i = int(np.flatnonzero(bad)[0])
                raise ValueError(
                    f"data: {name}[{i}] is {a[i]} (readings and points must be finite)"
                )
            arrays[name] = a
            object.__setattr__(self, name, a)
        if not (len(arrays["x"]) == len(arrays["y"]) == len(arrays["value"])):
            raise ValueError(
                f"data: x, y and value lengths differ "
                f"({len(arrays['x'])}, {len(arrays['y'])}, {len(arrays['value'])})"
            )
        if self.known_f is not None:
            k = np.atleast_1d(np.asarray(self.known_f, dtype=float))
            if k.shape != arrays["value"].shape:
                raise ValueError(f"data: known_f has shape {k.shape}, the readings "
                                 f"{arrays['value'].shape}")
            ok = np.isnan(k) | (k == 0.0) | (k == 1.0)
            if not ok.all():
                raise ValueError("data: known_f must be 1 (white patch), 0 (black patch) or NaN")
            object.__setattr__(self, "known_f", k if (~np.isnan(k)).any() else None)

    def __len__(self) -> int:
        return len(self.value)

    @classmethod
    def empty(cls) -> Data:
        return cls(np.empty(0), np.empty(0), np.empty(0))

    @property
    def n_patch(self) -> int:
        """Number of calibration-patch readings."""
        return 0 if self.known_f is None else int((~np.isnan(self.known_f)).sum())

    @property
    def on_patch(self) -> np.ndarray:
        """Boolean (m,): is reading j a calibration-patch reading."""
        if self.known_f is None:
            return np.zeros(len(self), bool)
        return ~np.isnan(self.known_f)

    def field_only(self) -> Data:
        """The readings of the field (calibration-patch readings left out)."""
        if self.known_f is None:
            return self
        keep = ~self.on_patch
        return Data(self.x[keep], self.y[keep], self.value[keep])

    def append(self, x: float, y: float, value: float, known_f: float | None = None) -> Data:
        """Return a new ``Data`` with one more reading (``known_f``: 1 or 0 for a reading of a
        white or black calibration patch, None for one of the field)."""
        kf = None
        if known_f is not None or self.known_f is not None:
            old = self.known_f if self.known_f is not None else np.full(len(self), np.nan)
            kf = np.append(old, np.nan if known_f is None else float(known_f))
        return Data(np.append(self.x, x), np.append(self.y, y), np.append(self.value, value),
                    kf)


@dataclass(frozen=True)
class Model:
    """A parameterized set of hypotheses with a uniform prior and a two-level forward model.

    Subclasses define ``name``, ``params`` and ``inside``.
    """

    levels: Levels = field(default_factory=Levels)
    field: Field = field(default_factory=Field)
    name: str = "model"
    sensor: SensorModel | None = None
    prior: tuple[tuple[str, float, float], ...] = ()
    """The prior box: ``(name, low, high)`` replacing a parameter's default range (model
    units; ``--prior x0=LO:HI``); the default box is the paper's."""

    def __post_init__(self) -> None:
        s = self.sensor
        if s is None:
            return
        if not isinstance(s, SensorModel):
            raise ValueError(f"model: sensor must be a SensorModel or None, got {s!r}")
        if s.levels is not None:
            object.__setattr__(self, "levels", s.levels)
        if s.is_point_known:  # the paper's sensor: the two-level plateau path, as without one
            object.__setattr__(self, "sensor", None)

    @property
    def params(self) -> tuple[Parameter, ...]:  # pragma: no cover - abstract
        raise NotImplementedError

    def _boxed(self, params: tuple[Parameter, ...]) -> tuple[Parameter, ...]:
        """``params`` with the ranges of :attr:`prior` (ValueError for a name the model does
        not have, or a size parameter allowed to reach 0)."""
        if not self.prior:
            return params
        box = {name: (lo, hi) for name, lo, hi in self.prior}
        unknown = sorted(set(box) - {p.name for p in params})
        if unknown:
            raise ValueError(f"prior: {self.name} has no parameter {unknown[0]!r} "
                             f"({', '.join(p.name for p in params)})")
        out = tuple(Parameter(p.name, p.unit, *box[p.name]) if p.name in box else p
                    for p in params)
        size = self.size_parameter
        for p in out:
            if p.name == size and not p.low > 0:
                raise ValueError(f"prior: {p.name} is a size and must stay > 0 {p.unit}, got "
                                 f"{p.name}={p.low:g}:{p.high:g}")
        return out

    @property
    def ndim(self) -> int:
        return len(self.params)

    @property
    def names(self) -> list[str]:
        return [p.name for p in self.params]

    @property
    def low(self) -> np.ndarray:
        return np.array([p.low for p in self.params])

    @property
    def high(self) -> np.ndarray:
        return np.array([p.high for p in self.params])

    @property
    def log_prior_volume(self) -> float:
        """log of the prior box volume (the prior density is its inverse)."""
        return float(np.sum(np.log(self.high - self.low)))

    def from_unit(self, u: np.ndarray) -> np.ndarray:
        """Map points of the unit cube, shape (n, ndim), to parameters (prior transform)."""
        u = np.asarray(u, dtype=float)
        return self.low + u * (self.high - self.low)

    def to_unit(self, theta: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`from_unit`."""
        return (np.asarray(theta, dtype=float) - self.low) / (self.high - self.low)

    def sample_prior(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` hypotheses drawn from the prior, shape (n, ndim)."""
        return self.from_unit(rng.random((n, self.ndim)))

    def inside(self, theta: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Boolean (n, m): is point j inside the shape of hypothesis i."""
        raise NotImplementedError

    def predict(self, theta: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Expected reading (n, m) of each hypothesis at each point."""
        lv = self.levels
        return np.where(self.inside(theta, x, y), lv.d_white, lv.d_black)

    def reading_log_likelihoods(self, value: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-reading log-likelihood if the point is white, and if it is black; each (m,)."""
        lv = self.levels
        value = np.asarray(value, dtype=float)
        norm = -0.5 * math.log(2.0 * math.pi) - math.log(lv.sigma)
        lw = norm - 0.5 * ((value - lv.d_white) / lv.sigma) ** 2
        lb = norm - 0.5 * ((value - lv.d_black) / lv.sigma) ** 2
        return lw, lb

    def log_likelihood(self, theta: np.ndarray, data: Data) -> np.ndarray:
        """Gaussian log-likelihood of ``data`` under each hypothesis, shape (n,) (nats; eq. 8:
        ``sum_j ln N(d_j; d_W or d_B, sigma)``, the level by whether point j is inside)."""
        theta = np.atleast_2d(np.asarray(theta, dtype=float))
        if len(data) == 0:
            return np.zeros(theta.shape[0])
        lw, lb = self.reading_log_likelihoods(data.value)
        ins = self.inside(theta, data.x, data.y)
        base = lb.sum()
        return base + (ins * (lw - lb)).sum(axis=1)

    def max_log_likelihood(self, data: Data) -> float:
        """``ln L_max = sum_i max(ln N(d_i; d_W), ln N(d_i; d_B))`` (nats): the likelihood of a
        hypothesis that explains every reading by its nearer level, which bounds
        :meth:`log_likelihood` (0 for no readings)."""
        if len(data) == 0:
            return 0.0
        lw, lb = self.reading_log_likelihoods(data.value)
        return float(np.maximum(lw, lb).sum())

    def describe(self) -> dict:
        """Plain-data description (for summaries and logs)."""
        return {
            "name": self.name,
            "params": [
                {"name": p.name, "unit": p.unit, "low": p.low, "high": p.high} for p in self.params
            ],
            "levels": {
                "d_white": self.levels.d_white,
                "d_black": self.levels.d_black,
                "sigma": self.levels.sigma,
            },
            "field": {"x": list(self.field.x), "y": list(self.field.y)},
        }

    # ---- shape knowledge: draw me, parse me, my period

    def outlines(self, theta: np.ndarray, n: int = 24) -> np.ndarray:
        """Outlines of hypotheses ``theta`` (K, ndim) as closed polygons (K, k, 2), cm: ``k``
        points in order around each shape (``n`` for a curved outline; a polygon may use its own
        corners).  Used by the Foxglove display and the figures."""
        raise NotImplementedError(f"model {self.name!r} does not draw its outline")

    def outline(self, theta: Sequence[float], n: int = 48) -> np.ndarray:
        """Outline of one hypothesis as (k, 2) points in cm (see :meth:`outlines`)."""
        return self.outlines(np.asarray(theta, dtype=float)[None, :], n)[0]

    @property
    def periods(self) -> np.ndarray:
        """Period of each parameter (nan when not periodic), model units: an angle (deg) whose
        prior spans a full turn has period 360.  A shape with a rotational symmetry overrides
        this (a square repeats every 90 degrees)."""
        out = np.full(self.ndim, np.nan)
        for i, p in enumerate(self.params):
            if p.unit == "deg" and math.isclose(p.width, 360.0):
                out[i] = p.width
        return out

    @property
    def size_parameter(self) -> str | None:
        """Name of the parameter that is the shape's reach from its centre (cm), the lever arm
        that turns an angle tolerance into an edge displacement; None if it has none."""
        return None

    @classmethod
    def syntax(cls) -> str:
        """The text form of one shape, e.g. ``circle:X0,Y0,R`` (parameter names in capitals,
        ``_DEG`` for degrees, in the order of :attr:`params`)."""
        return f"{cls.name}:" + ",".join(
            p.name.upper() + ("_DEG" if p.unit == "deg" else "") for p in cls().params)

    @classmethod
    def parse(cls, text: str) -> list[float]:
        """The parameters (model units) of a shape written as :meth:`syntax` says, e.g.
        ``circle:12,17,4``; ValueError naming the expected form otherwise."""
        kind, values = _split_scene(text)
        if kind == cls.name and values is not None and len(values) == len(cls().params):
            return values
        raise ValueError(f"expected {cls.syntax()} (cm, degrees), got {text!r}")


M = TypeVar("M", bound=type[Model])

MODELS: dict[str, type[Model]] = {}
"""The registered model classes by name (:func:`register_model`), in registration order."""


def register_model(cls: M) -> M:
    """Register a model class under its ``name`` (a class decorator; returns the class).

    Registering the same class again is a no-op; another class under a taken name, or a class
    without its own name, is refused (ValueError)."""
    name = getattr(cls, "name", None)
    if not isinstance(name, str) or not name or name == Model.name or ":" in name:
        raise ValueError(f"model: {cls.__name__} needs its own name (a dataclass field default)")
    known = MODELS.get(name)
    if known is not None and known is not cls:
        raise ValueError(f"model: the name {name!r} is taken by {known.__name__}")
    MODELS[name] = cls
    return cls


def _split_scene(text: str) -> tuple[str, list[float] | None]:
    """``NAME:V1,V2,...`` as (lower-case name, values); values None when they are not numbers."""
    kind, sep, rest = str(text).partition(":")
    try:
        values = [float(v) for v in rest.split(",")] if sep else []
    except ValueError:
        values = None
    return kind.strip().lower(), values


def _or_list(items: Sequence[str]) -> str:
    """``a``, ``a or b``, ``a, b or c``."""
    items = list(items)
    return items[0] if len(items) == 1 else ", ".join(items[:-1]) + " or " + items[-1]


def scene_forms() -> str:
    """The text forms of every registered shape, e.g. ``circle:X0,Y0,R or square:...``."""
    return _or_list([cls.syntax() for cls in MODELS.values()])


def parse_scene(text: str) -> tuple[str, list[float]]:
    """(model name, parameters) of a shape written as its class's :meth:`Model.syntax`, e.g.
    ``square:9,14,4,25``; ValueError ``expected <every form> (cm, degrees), got <text>``."""
    kind, _ = _split_scene(text)
    cls = MODELS.get(kind)
    if cls is not None:
        try:
            return kind, cls.parse(text)
        except ValueError:
            pass
    raise ValueError(f"expected {scene_forms()} (cm, degrees), got {text!r}")


def model_class(name: str) -> type[Model]:
    """The registered model class called ``name`` (ValueError naming the known ones)."""
    try:
        return MODELS[name]
    except KeyError:
        raise ValueError(f"model: unknown model {name!r}; choose one of {sorted(MODELS)}") from None


@register_model
@dataclass(frozen=True)
class Circle(Model):
    """White disc of centre (x0, y0) and radius r, in cm.  The disc may stick out of the field."""

    radius: tuple[float, float] = RADIUS
    name: str = "circle"

    @property
    def params(self) -> tuple[Parameter, ...]:
        return self._boxed((
            Parameter("x0", "cm", *self.field.x),
            Parameter("y0", "cm", *self.field.y),
            Parameter("r", "cm", *self.radius),
        ))

    def inside(self, theta: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        theta = np.atleast_2d(theta)
        dx = np.asarray(x, dtype=float)[None, :] - theta[:, 0:1]
        dy = np.asarray(y, dtype=float)[None, :] - theta[:, 1:2]
        return dx * dx + dy * dy <= theta[:, 2:3] ** 2

    def outlines(self, theta: np.ndarray, n: int = 24) -> np.ndarray:
        """``n`` points on each circle (x0, y0, r), (K, n, 2) cm."""
        theta = np.atleast_2d(np.asarray(theta, dtype=float))
        a = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
        x = theta[:, 0:1] + theta[:, 2:3] * np.cos(a)
        y = theta[:, 1:2] + theta[:, 2:3] * np.sin(a)
        return np.stack([x, y], axis=-1)

    @property
    def size_parameter(self) -> str | None:
        return "r"


@register_model
@dataclass(frozen=True)
class Square(Model):
    """White square of centre (x0, y0), half-side ``half`` (cm), rotated by ``angle`` degrees.

    A square is symmetric under 90-degree rotation, so the angle prior is [0, 90] degrees.
    The default half-side prior is 1-13 cm (largest area close to the largest circle's).
    """

    half: tuple[float, float] = (1.0, 13.0)
    angle: tuple[float, float] = (0.0, 90.0)
    name: str = "square"

    @property
    def params(self) -> tuple[Parameter, ...]:
        return self._boxed((
            Parameter("x0", "cm", *self.field.x),
            Parameter("y0", "cm", *self.field.y),
            Parameter("half", "cm", *self.half),
            Parameter("angle", "deg", *self.angle),
        ))

    def inside(self, theta: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        theta = np.atleast_2d(theta)
        dx = np.asarray(x, dtype=float)[None, :] - theta[:, 0:1]
        dy = np.asarray(y, dtype=float)[None, :] - theta[:, 1:2]
        a = np.deg2rad(theta[:, 3:4])
        c, s = np.cos(a), np.sin(a)
        u = c * dx + s * dy
        v = -s * dx + c * dy
        h = theta[:, 2:3]
        return (np.abs(u) <= h) & (np.abs(v) <= h)

    def outlines(self, theta: np.ndarray, n: int = 24) -> np.ndarray:
        """The 4 corners of each square (x0, y0, half, angle_deg), (K, 4, 2) cm (``n`` unused)."""
        theta = np.atleast_2d(np.asarray(theta, dtype=float))
        h = theta[:, 2:3]
        ang = np.deg2rad(theta[:, 3:4])
        c, s = np.cos(ang), np.sin(ang)
        u = np.array([-1.0, 1.0, 1.0, -1.0]) * h
        v = np.array([-1.0, -1.0, 1.0, 1.0]) * h
        return np.stack([theta[:, 0:1] + c * u - s * v, theta[:, 1:2] + s * u + c * v], axis=-1)

    @property
    def periods(self) -> np.ndarray:
        """The angle repeats every quarter turn: period 90 when its prior spans 90 degrees
        (360 for a full-turn prior, as any angle)."""
        out = super().periods
        for i, p in enumerate(self.params):
            if p.unit == "deg" and math.isclose(p.width, 90.0):
                out[i] = p.width
        return out

    @property
    def size_parameter(self) -> str | None:
        return "half"


def make_model(name: str, levels: Levels | None = None, field: Field | None = None,
               sensor: SensorModel | None = None, *,
               prior: Mapping[str, tuple[float, float]] | None = None) -> Model:
    """Build a registered model by name (``circle``, ``square``, ...: :data:`MODELS`) with the
    given levels, field and sensor model (None: the point sensor with ``levels`` known; a
    sensor model's known levels replace ``levels``); ``prior``: ranges ``{name: (low, high)}``
    (model units) replacing the default ones of the parameters this model has (others are
    ignored, so one box serves several models)."""
    model = model_class(name)(levels=levels or Levels(), field=field or Field(), sensor=sensor)
    if prior:
        names = set(model.names)
        box = tuple((k, float(lo), float(hi)) for k, (lo, hi) in prior.items() if k in names)
        model = dataclasses.replace(model, prior=box)
        model.params  # noqa: B018 - the box's own checks (ValueError naming what is wrong)
    return model
