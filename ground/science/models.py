"""Hypotheses: parameterized shapes on the field, their priors and their likelihood.

A *model* is a set of hypotheses indexed by a parameter vector ``theta``.  The prior is uniform
over a box (Knuth, Erner & Frasso 2007, eqs. 5-7).  A hypothesis predicts the light level at a
point: ``d_white`` inside the shape and ``d_black`` outside, and a reading is that level plus
Gaussian noise of standard deviation ``sigma`` (eq. 8).

With a sensor model (``Model.sensor``, :class:`ground.science.sensor.SensorModel`) the
prediction is ``d_black + (d_white - d_black) f`` with ``f`` the footprint's white fraction
(:meth:`Model.coverage`, :mod:`ground.science.footprint`), each of ``d_white``, ``d_black``,
``sigma`` and ``psf_fwhm`` known or inferred; the inferred ones follow the shape's parameters in
``theta`` (:attr:`Model.sensor_params`) and the likelihood is continuous.  The paper's sensor (a
point, everything known) is normalized to no sensor model: the two-level path.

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
import functools
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, TypeVar

import numpy as np

from ground.records import FIELD_X, FIELD_Y, RADIUS
from ground.science.footprint import disc_mass, square_mass
from ground.science.sensor import (
    FWHM_PER_SD,
    SENSOR_PARAMETERS,
    SENSOR_UNITS,
    Levels,
    SensorModel,
)

_CHUNK = 1 << 18  # hypotheses x readings evaluated at once by the sensor likelihood
_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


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

    Subclasses define ``name``, ``shape_params``, ``inside`` and, for a sensor with a
    footprint, ``coverage``.  With a :class:`~ground.science.sensor.SensorModel` (``sensor``)
    that has a footprint or inferred parameters, the inferred sensor parameters follow the
    shape's in ``params`` and the likelihood is the sensor model's (continuous); without one
    (or with the paper's point sensor, all known, to which it is normalized) the model is the
    two-level one of eq. 8.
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
    def shape_params(self) -> tuple[Parameter, ...]:  # pragma: no cover - abstract
        """The shape's own parameters (a subclass defines them)."""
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
    def sensor_params(self) -> tuple[Parameter, ...]:
        """The inferred sensor parameters, appended to the shape's (:mod:`ground.science.sensor`:
        ``d_white``, ``d_black``, ``sigma`` in reading units, ``psf_fwhm`` in cm, in that order),
        each with its uniform prior; empty without a sensor model."""
        s = self.sensor
        if s is None:
            return ()
        return tuple(Parameter(n, SENSOR_UNITS[n], getattr(s, n).low, getattr(s, n).high)
                     for n in s.inferred)

    @functools.cached_property
    def params(self) -> tuple[Parameter, ...]:
        """Every parameter: the shape's, then the inferred sensor parameters (built once per
        model: nested sampling asks for them at every likelihood batch)."""
        return self.shape_params + self.sensor_params

    @functools.cached_property
    def shape_ndim(self) -> int:
        return len(self.shape_params)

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

    def coverage(self, theta: np.ndarray, x: np.ndarray, y: np.ndarray,
                 s: np.ndarray | float) -> np.ndarray:
        """Mass (n, m) of a Gaussian footprint of sd ``s`` cm ((n, 1) or scalar, > 0) centred on
        each point over each hypothesis' shape (:mod:`ground.science.footprint`)."""
        raise NotImplementedError(f"model {self.name!r} has no footprint coverage")

    # ---- the sensor model: predicted readings and their likelihood

    def sensor_values(self, theta: np.ndarray) -> tuple[Any, Any, Any, Any]:
        """(d_white, d_black, sigma, footprint sd in cm) of each hypothesis: a float where the
        sensor model knows the value, else a column (n, 1) of ``theta``'s inferred values (the
        footprint's sd is ``psf_fwhm / FWHM_PER_SD``).  Without a sensor model: the levels and
        a point footprint."""
        s = self.sensor
        if s is None:
            lv = self.levels
            return lv.d_white, lv.d_black, lv.sigma, 0.0
        theta = np.atleast_2d(np.asarray(theta, dtype=float))
        out = []
        col = self.shape_ndim
        for name in SENSOR_PARAMETERS:
            v = s.known(name)
            if v is None:
                out.append(theta[:, col : col + 1])
                col += 1
            else:
                out.append(v)
        out[3] = out[3] / FWHM_PER_SD
        return out[0], out[1], out[2], out[3]

    def white_fraction(self, theta: np.ndarray, x: np.ndarray, y: np.ndarray,
                       known_f: np.ndarray | None = None) -> np.ndarray:
        """``f`` (n, m): the footprint's white fraction at each point under each hypothesis
        (0 or 1 for a point sensor; :meth:`coverage` for a footprint); ``known_f`` (m,), as
        :attr:`Data.known_f`, overrides it at calibration-patch readings."""
        theta = np.atleast_2d(np.asarray(theta, dtype=float))
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        on_patch = None if known_f is None else ~np.isnan(known_f)
        if on_patch is not None and on_patch.any():
            f = np.empty((len(theta), len(x)))
            f[:, on_patch] = known_f[on_patch]
            fld = ~on_patch
            if fld.any():
                f[:, fld] = self.white_fraction(theta, x[fld], y[fld])
            return f
        sd = self.sensor_values(theta)[3]
        if np.ndim(sd) == 0 and sd == 0.0:
            return self.inside(theta, x, y).astype(float)
        return self.coverage(theta, x, y, sd)

    def predict(self, theta: np.ndarray, x: np.ndarray, y: np.ndarray,
                known_f: np.ndarray | None = None) -> np.ndarray:
        """Expected reading (n, m) of each hypothesis at each point:
        ``d_black + (d_white - d_black) f`` (``known_f``: see :meth:`white_fraction`)."""
        if self.sensor is None and known_f is None:
            lv = self.levels
            return np.where(self.inside(theta, x, y), lv.d_white, lv.d_black)
        dw, db, _, _ = self.sensor_values(theta)
        return db + (dw - db) * self.white_fraction(theta, x, y, known_f)

    def reading_log_likelihoods(self, value: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per-reading log-likelihood if the point is white, and if it is black; each (m,)
        (the two-level path: levels known)."""
        lv = self.levels
        value = np.asarray(value, dtype=float)
        norm = -0.5 * math.log(2.0 * math.pi) - math.log(lv.sigma)
        lw = norm - 0.5 * ((value - lv.d_white) / lv.sigma) ** 2
        lb = norm - 0.5 * ((value - lv.d_black) / lv.sigma) ** 2
        return lw, lb

    def log_likelihood(self, theta: np.ndarray, data: Data) -> np.ndarray:
        """Gaussian log-likelihood of ``data`` under each hypothesis, shape (n,) (nats).

        Without a sensor model, eq. 8: ``sum_j ln N(d_j; d_W or d_B, sigma)``, the level by
        whether point j is inside (calibration-patch readings by their known colour).  With
        one: ``sum_j ln N(d_j; d_B + (d_W - d_B) f_ij, sigma)``, each hypothesis with its own
        inferred sensor values and ``f`` its footprint's white fraction (:meth:`white_fraction`).
        """
        theta = np.atleast_2d(np.asarray(theta, dtype=float))
        if len(data) == 0:
            return np.zeros(theta.shape[0])
        if self.sensor is not None:
            return self._sensor_log_likelihood(theta, data)
        lw, lb = self.reading_log_likelihoods(data.value)
        if data.known_f is not None:
            on = data.on_patch
            const = float(np.where(data.known_f[on] == 1.0, lw[on], lb[on]).sum())
            return const + self.log_likelihood(theta, data.field_only())
        ins = self.inside(theta, data.x, data.y)
        base = lb.sum()
        return base + (ins * (lw - lb)).sum(axis=1)

    def residuals2(self, theta: np.ndarray, data: Data) -> np.ndarray:
        """Squared residuals ``(d_j - mu_ij)^2`` (reading units squared), shape (n, m), of the
        readings about each hypothesis' predicted readings (:meth:`predict`)."""
        theta = np.atleast_2d(np.asarray(theta, dtype=float))
        dw, db, _, _ = self.sensor_values(theta)
        res = self.white_fraction(theta, data.x, data.y, data.known_f)
        res *= dw - db
        res += db
        np.subtract(data.value, res, out=res)
        res *= res
        return res

    def residual_ss(self, theta: np.ndarray, data: Data) -> np.ndarray:
        """``S_i = sum_j (d_j - mu_ij)^2`` (reading units squared), shape (n,) (they do not
        depend on the noise sd)."""
        theta = np.atleast_2d(np.asarray(theta, dtype=float))
        n, m = len(theta), len(data)
        out = np.empty(n)
        step = max(1, _CHUNK // max(m, 1))
        for i in range(0, n, step):
            out[i : i + step] = self.residuals2(theta[i : i + step], data).sum(axis=1)
        return out

    @property
    def screens_by_stats(self) -> bool:
        """Does ``ln L`` come from additive per-reading statistics that bound it from above when
        summed over part of the readings (:meth:`screen_stats`,
        :meth:`log_likelihood_from_stats`)?  True under a sensor model; nested sampling then
        screens proposals on part of the readings, exactly (see :mod:`ground.science.nested`)."""
        return self.sensor is not None and type(self).log_likelihood is Model.log_likelihood

    def screen_stats(self, theta: np.ndarray, data: Data) -> np.ndarray:
        """Additive statistics of ``data`` per hypothesis, (n, 1): the residual sum of squares."""
        return self.residual_ss(theta, data)[:, None]

    def log_likelihood_from_stats(self, theta: np.ndarray, stats: np.ndarray, m: int,
                                  bound: bool = False) -> np.ndarray:
        """``ln L`` (n,) of ``m`` Gaussian readings from :meth:`screen_stats`:
        ``-S / (2 sigma^2) - m ln(sigma sqrt(2 pi))``, each hypothesis with its noise sd; the
        same formula with ``S`` summed over part of the readings is an upper bound (the other
        readings' squared residuals are >= 0), so ``bound`` changes nothing here."""
        s = np.asarray(stats, dtype=float)[:, 0]
        sig = self.sensor_values(theta)[2]
        if np.ndim(sig) == 0:
            return -0.5 * s / sig**2 - m * (math.log(sig) + _LOG_SQRT_2PI)
        sg = sig[:, 0]
        return -0.5 * s / (sg * sg) - m * (np.log(sg) + _LOG_SQRT_2PI)

    def _sensor_log_likelihood(self, theta: np.ndarray, data: Data) -> np.ndarray:
        return self.log_likelihood_from_stats(theta, self.screen_stats(theta, data), len(data))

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
            **({} if self.sensor is None else {"sensor": self.sensor.to_dict()}),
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
    def shape_params(self) -> tuple[Parameter, ...]:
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

    def coverage(self, theta: np.ndarray, x: np.ndarray, y: np.ndarray,
                 s: np.ndarray | float) -> np.ndarray:
        """The footprint's mass over each disc: the tabulated non-central chi-square CDF
        (:func:`ground.science.footprint.disc_mass`, error <= 2.5e-5)."""
        theta = np.atleast_2d(theta)
        dx = np.asarray(x, dtype=float)[None, :] - theta[:, 0:1]
        dy = np.asarray(y, dtype=float)[None, :] - theta[:, 1:2]
        dx *= dx
        dy *= dy
        dx += dy
        # sqrt(dx^2 + dy^2), not np.hypot: 4 times faster, the same to an ulp at field sizes
        return disc_mass(np.sqrt(dx, out=dx), theta[:, 2:3], s)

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
    def shape_params(self) -> tuple[Parameter, ...]:
        return self._boxed((
            Parameter("x0", "cm", *self.field.x),
            Parameter("y0", "cm", *self.field.y),
            Parameter("half", "cm", *self.half),
            Parameter("angle", "deg", *self.angle),
        ))

    def _frame(self, theta: np.ndarray, x: np.ndarray, y: np.ndarray
               ) -> tuple[np.ndarray, np.ndarray]:
        """The points in each square's own frame, (u, v) each (n, m) cm."""
        dx = np.asarray(x, dtype=float)[None, :] - theta[:, 0:1]
        dy = np.asarray(y, dtype=float)[None, :] - theta[:, 1:2]
        a = np.deg2rad(theta[:, 3:4])
        c, s = np.cos(a), np.sin(a)
        return c * dx + s * dy, -s * dx + c * dy

    def inside(self, theta: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        theta = np.atleast_2d(theta)
        u, v = self._frame(theta, x, y)
        h = theta[:, 2:3]
        return (np.abs(u) <= h) & (np.abs(v) <= h)

    def coverage(self, theta: np.ndarray, x: np.ndarray, y: np.ndarray,
                 s: np.ndarray | float) -> np.ndarray:
        """The footprint's mass over each square: a product of normal CDF differences in its
        rotated frame (:func:`ground.science.footprint.square_mass`, exact)."""
        theta = np.atleast_2d(theta)
        u, v = self._frame(theta, x, y)
        return square_mass(u, v, theta[:, 2:3], s)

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
