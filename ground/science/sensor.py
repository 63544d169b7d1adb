"""The sensor model: what the ground knows, or infers, about its light sensor.

A reading at a point is ``d_black + (d_white - d_black) * f`` plus Gaussian noise of standard
deviation ``sigma`` (reading units), where ``f`` is the mass of the sensor's footprint over the
white shape: ``f`` is 0 or 1 for a point sensor (``psf_fwhm = 0``, the paper's eq. 8), and for a
Gaussian footprint of full width at half maximum ``psf_fwhm`` (cm) it is the footprint's
probability mass over the shape (Malakar, Gladkov & Knuth 2013, "Modeling a Sensor to Improve
Its Efficacy", J. Sensors; the mass itself is computed in :mod:`ground.science.footprint`).

Each of the four sensor parameters is either :class:`Known` (a fixed value the ground is told)
or :class:`Inferred` (a uniform prior range the ground infers it over).  An inferred parameter is
appended to the shape model's parameter vector, in the order :data:`SENSOR_PARAMETERS`
(``d_white``, ``d_black``, ``sigma``, ``psf_fwhm``), so nested sampling marginalizes it with
the shape.  A point sensor whose levels and noise are all known is the plateau path of
:mod:`ground.science.nested` (:attr:`SensorModel.is_point_known`): the likelihood is piecewise
constant there and the sampler treats its ties exactly.

A :class:`Patch` is a calibration reference of known colour at a known reachable point off the
field: a reading there has ``f = 1`` (white) or ``f = 0`` (black) whatever the shape, so it
informs ``d_white`` or ``d_black`` and ``sigma`` and nothing else.

Units: readings in the sensor's units, lengths in cm.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

from ground.records import (
    D_BLACK,
    D_BLACK_PRIOR,
    D_WHITE,
    D_WHITE_PRIOR,
    PSF_FWHM_PRIOR,
    SENSOR_CARRY_SD,
    SIGMA,
    SIGMA_PRIOR,
)

__all__ = [
    "FWHM_PER_SD", "Inferred", "Known", "Levels", "Patch", "SENSOR_PARAMETERS", "SENSOR_UNITS",
    "SensorModel", "finite_number",
]

SENSOR_PARAMETERS = ("d_white", "d_black", "sigma", "psf_fwhm")
"""The sensor parameters, in the order inferred ones are appended to a model's parameters."""
SENSOR_UNITS = {"d_white": "reading", "d_black": "reading", "sigma": "reading", "psf_fwhm": "cm"}
"""Unit of each sensor parameter (``reading``: the sensor's own units)."""
FWHM_PER_SD = 2.0 * math.sqrt(2.0 * math.log(2.0))
"""Full width at half maximum of a Gaussian in units of its standard deviation (~2.3548): the
footprint's sd is ``psf_fwhm / FWHM_PER_SD`` cm."""


@dataclass(frozen=True)
class Levels:
    """Sensor levels: expected reading on white and on black, and the noise sd (reading units)."""

    d_white: float = D_WHITE
    d_black: float = D_BLACK
    sigma: float = SIGMA

    def __post_init__(self) -> None:
        for name in ("d_white", "d_black", "sigma"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"levels: {name} must be finite, got {getattr(self, name)}")
        if not self.sigma > 0:
            raise ValueError(f"levels: sigma must be > 0, got {self.sigma}")
        if self.d_white == self.d_black:
            raise ValueError(
                "levels: d_white and d_black must differ, or no reading is informative"
            )


def finite_number(what: str, v: Any) -> float:
    """``v`` as a finite float; ValueError ``"{what} must be a finite number, got {v!r}"``
    otherwise (``what`` names the value and its owner, e.g. ``"tell: x_cm"``)."""
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise ValueError(f"{what} must be a finite number, got {v!r}") from None
    if not math.isfinite(f):
        raise ValueError(f"{what} must be a finite number, got {v!r}")
    return f


def _number(what: str, v: Any) -> float:
    return finite_number(f"sensor: {what}", v)


@dataclass(frozen=True)
class Known:
    """A sensor parameter the ground is told: ``value`` (its parameter's unit)."""

    value: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "value", _number("a known value", self.value))

    def to_dict(self) -> dict[str, float]:
        return {"value": self.value}


@dataclass(frozen=True)
class Inferred:
    """A sensor parameter the ground infers, with a uniform prior on [``low``, ``high``]."""

    low: float
    high: float

    def __post_init__(self) -> None:
        object.__setattr__(self, "low", _number("a prior's low end", self.low))
        object.__setattr__(self, "high", _number("a prior's high end", self.high))
        if not self.high > self.low:
            raise ValueError(f"sensor: empty prior range [{self.low}, {self.high}] "
                             f"(high must exceed low)")

    @property
    def width(self) -> float:
        return self.high - self.low

    def to_dict(self) -> dict[str, float]:
        return {"low": self.low, "high": self.high}


Belief = Known | Inferred


def _belief_from(name: str, d: Any) -> Belief:
    if isinstance(d, (Known, Inferred)):
        return d
    if isinstance(d, Mapping):
        if set(d) == {"value"}:
            return Known(d["value"])
        if set(d) == {"low", "high"}:
            return Inferred(d["low"], d["high"])
    raise ValueError(f"sensor: {name} must be {{'value': V}} (known) or {{'low': LO, 'high': "
                     f"HI}} (inferred), got {d!r}")


@dataclass(frozen=True)
class SensorModel:
    """What the ground believes about its sensor: each parameter :class:`Known` or
    :class:`Inferred`.

    d_white, d_black: expected reading on white and on black (reading units).
    sigma: noise sd (reading units, > 0).
    psf_fwhm: FWHM of the Gaussian footprint, cm (0: a point sensor; >= 0).

    The default is the paper's sensor: a point with levels 1/0 and noise 0.1, all known.
    """

    d_white: Belief = Known(D_WHITE)
    d_black: Belief = Known(D_BLACK)
    sigma: Belief = Known(SIGMA)
    psf_fwhm: Belief = Known(0.0)

    def __post_init__(self) -> None:
        for name in SENSOR_PARAMETERS:
            v = getattr(self, name)
            if not isinstance(v, (Known, Inferred)):
                raise ValueError(f"sensor: {name} must be Known(value) or Inferred(low, high), "
                                 f"got {v!r}")
        s = self.sigma
        if (s.value if isinstance(s, Known) else s.low) <= 0:
            raise ValueError(f"sensor: sigma must be > 0 (its prior too), got {s}")
        p = self.psf_fwhm
        if (p.value if isinstance(p, Known) else p.low) < 0:
            raise ValueError(f"sensor: psf_fwhm must be >= 0 cm (its prior too), got {p}")
        w, b = self.d_white, self.d_black
        if isinstance(w, Known) and isinstance(b, Known) and w.value == b.value:
            raise ValueError("sensor: d_white and d_black must differ, or no reading is "
                             "informative")

    @classmethod
    def from_levels(cls, levels: Levels, psf_fwhm: float = 0.0) -> SensorModel:
        """Everything known: the levels and noise of ``levels`` and a footprint of FWHM
        ``psf_fwhm`` cm (0: a point sensor)."""
        return cls(Known(levels.d_white), Known(levels.d_black), Known(levels.sigma),
                   Known(psf_fwhm))

    @classmethod
    def calibrating(cls) -> SensorModel:
        """Nothing known (``--calibrate``): every parameter inferred over its broad default
        prior, :data:`ground.records.D_WHITE_PRIOR` (0.3-1.2), :data:`~ground.records.D_BLACK_PRIOR`
        (-0.1-0.6), :data:`~ground.records.SIGMA_PRIOR` (0.01-0.3, reading units) and
        :data:`~ground.records.PSF_FWHM_PRIOR` (0-3.5 cm)."""
        return cls(Inferred(*D_WHITE_PRIOR), Inferred(*D_BLACK_PRIOR), Inferred(*SIGMA_PRIOR),
                   Inferred(*PSF_FWHM_PRIOR))

    def carried(self, posterior: Mapping[str, Any], *,
                k_sd: float = SENSOR_CARRY_SD) -> SensorModel:
        """This belief with a calibration carried from an earlier mission of the same sensor:
        each parameter inferred here and in ``posterior`` (an earlier summary's
        ``estimate.params``: name -> ``{"mean", "sd"}``, reading units or cm; its shape
        parameters are ignored) is inferred over ``mean +- k_sd * sd`` clipped to its range
        here; known parameters and those ``posterior`` lacks stay as they are.  The earlier
        posterior, approximated by a uniform range (its sd is ``k_sd / sqrt(3)`` times the
        earlier sd, the price of keeping the prior a box), becomes this mission's prior, so a
        mission after the first pays for the levels only what is still unknown.  Returns the
        new belief; ValueError naming the parameter whose mean or sd is not a finite number
        (sd > 0), or whose carried range misses its range here."""
        if not (math.isfinite(k_sd) and k_sd > 0):
            raise ValueError(f"sensor: a carried calibration's width must be > 0 sds, got {k_sd}")
        out: dict[str, Belief] = {}
        for name in self.inferred:
            p = posterior.get(name)
            if p is None:
                continue
            if not isinstance(p, Mapping):
                raise ValueError(f"sensor: carried {name} must be a map with mean and sd, got "
                                 f"{p!r}")
            mean = _number(f"carried {name}'s mean", p.get("mean"))
            sd = _number(f"carried {name}'s sd", p.get("sd"))
            if not sd > 0:
                raise ValueError(f"sensor: carried {name}'s sd must be > 0, got {sd}")
            here = getattr(self, name)
            lo, hi = max(here.low, mean - k_sd * sd), min(here.high, mean + k_sd * sd)
            if not hi > lo:
                raise ValueError(f"sensor: carried {name} = {mean:g} +- {k_sd:g} x {sd:g} misses "
                                 f"its prior range {here.low:g}..{here.high:g}")
            out[name] = Inferred(lo, hi)
        return dataclasses.replace(self, **out) if out else self

    @property
    def inferred(self) -> tuple[str, ...]:
        """Names of the inferred parameters, in the order of :data:`SENSOR_PARAMETERS`."""
        return tuple(n for n in SENSOR_PARAMETERS if isinstance(getattr(self, n), Inferred))

    @property
    def is_point_known(self) -> bool:
        """A point sensor (psf Known(0)) with known levels and noise: the plateau path."""
        p = self.psf_fwhm
        return not self.inferred and isinstance(p, Known) and p.value == 0.0

    @property
    def levels(self) -> Levels | None:
        """The levels and noise as :class:`Levels` when all three are known, else None."""
        w, b, s = self.d_white, self.d_black, self.sigma
        if isinstance(w, Known) and isinstance(b, Known) and isinstance(s, Known):
            return Levels(w.value, b.value, s.value)
        return None

    def known(self, name: str) -> float | None:
        """The value of parameter ``name`` if known, else None."""
        v = getattr(self, name)
        return v.value if isinstance(v, Known) else None

    def to_dict(self) -> dict[str, dict[str, float]]:
        """Plain data: each parameter as ``{"value": V}`` (known) or ``{"low": LO, "high": HI}``
        (inferred), in its unit (:data:`SENSOR_UNITS`)."""
        return {n: getattr(self, n).to_dict() for n in SENSOR_PARAMETERS}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> SensorModel:
        """Inverse of :meth:`to_dict` (a missing parameter takes its default); ValueError naming
        the parameter that cannot be read."""
        if not isinstance(d, Mapping):
            raise ValueError(f"sensor: expected a map of {', '.join(SENSOR_PARAMETERS)}, got "
                             f"{type(d).__name__}")
        unknown = sorted(set(d) - set(SENSOR_PARAMETERS))
        if unknown:
            raise ValueError(f"sensor: unknown parameter(s) {', '.join(unknown)}; the sensor "
                             f"model has {', '.join(SENSOR_PARAMETERS)}")
        return cls(**{n: _belief_from(n, d[n]) for n in SENSOR_PARAMETERS if n in d})


Colour = Literal["white", "black"]


@dataclass(frozen=True)
class Patch:
    """A calibration reference patch of known ``colour`` centred at (``x_cm``, ``y_cm``), a
    reachable point off the field; it is large enough that the whole footprint sees it."""

    x_cm: float
    y_cm: float
    colour: Colour

    def __post_init__(self) -> None:
        object.__setattr__(self, "x_cm", _number("patch x_cm", self.x_cm))
        object.__setattr__(self, "y_cm", _number("patch y_cm", self.y_cm))
        if self.colour not in ("white", "black"):
            raise ValueError(f"patch: colour must be 'white' or 'black', got {self.colour!r}")

    @property
    def white_fraction(self) -> float:
        """``f`` of a reading on this patch: 1 on white, 0 on black."""
        return 1.0 if self.colour == "white" else 0.0

    def to_dict(self) -> dict[str, Any]:
        return {"x_cm": self.x_cm, "y_cm": self.y_cm, "colour": self.colour}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> Patch:
        try:
            return cls(d["x_cm"], d["y_cm"], d["colour"])
        except (KeyError, TypeError):
            raise ValueError(f"patch: expected {{'x_cm', 'y_cm', 'colour'}}, got {d!r}") from None
