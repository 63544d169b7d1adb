"""Reading sources: where the mission's readings come from.

:class:`Measurement` is one reading; :class:`ReadingSource` is the seam between the mission loop and
the world: anything with ``measure(x_cm, y_cm) -> Measurement`` (the in-process simulator
:class:`SceneSource`, the Zenoh runtime's :class:`ground.remote.runtime.ZenohReadingSource`, a
person with a hand-held sensor).  :func:`simulated_scene` and :func:`prior_scene` build the
simulated world's scenes.  Lengths in cm, angles in degrees.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from dataclasses import field as dfield
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ground.science.models import Field, Levels, make_model

# ----------------------------------------------------------------------------------------------
# Readings


@dataclass(frozen=True)
class Measurement:
    """One reading.

    value: the sensor reading (reading units).
    x, y: where it was actually taken (cm); None means at the requested point.
    requested_x, requested_y: the point the ground asked for (cm); the loop fills them in.
    extras: anything else the source knows (request id, joint angles, ...), plain data.
    """

    value: float
    x: float | None = None
    y: float | None = None
    requested_x: float | None = None
    requested_y: float | None = None
    extras: dict[str, Any] = dfield(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("value", "x", "y", "requested_x", "requested_y"):
            v = getattr(self, name)
            if v is None:
                if name == "value":
                    raise ValueError("measurement: value is missing")
                continue
            try:
                v = float(v)
            except (TypeError, ValueError):
                raise ValueError(f"measurement: {name} must be a number, got {v!r}") from None
            if not math.isfinite(v):
                raise ValueError(f"measurement: {name} must be finite, got {v}")
            object.__setattr__(self, name, v)

    @property
    def point(self) -> tuple[float, float]:
        """Where the reading was taken (cm): reached point, else the requested one."""
        x = self.x if self.x is not None else self.requested_x
        y = self.y if self.y is not None else self.requested_y
        if x is None or y is None:
            raise ValueError("measurement: neither a reached nor a requested point is known")
        return float(x), float(y)

    @classmethod
    def from_any(cls, obj: Measurement | Mapping[str, Any]) -> Measurement:
        """A Measurement from itself or from a plain map (e.g. a reading read back from a log);
        unknown keys (``n``, ...) are ignored."""
        if isinstance(obj, Measurement):
            return obj
        if not isinstance(obj, Mapping):
            raise ValueError(f"prior reading must be a Measurement or a map, got "
                             f"{type(obj).__name__}")
        names = {f.name for f in dataclasses.fields(cls)}
        kw = {k: v for k, v in obj.items() if k in names}
        if "value" not in kw:
            raise ValueError("prior reading: value is missing")
        kw["extras"] = dict(kw.get("extras") or {})
        return cls(**kw)


@runtime_checkable
class ReadingSource(Protocol):
    """Anything that takes a reading at a point: ``measure(x_cm, y_cm) -> Measurement``."""

    def measure(self, x_cm: float, y_cm: float) -> Measurement:  # pragma: no cover - protocol
        ...


class SceneSource:
    """The in-process source: a simulated scene's seeded sensor (:class:`sim.scene.Sensor`).

    ``SceneSource(scene, seed)`` or ``SceneSource(sensor)``; reading k uses the sensor's own
    ``default_rng([seed, k])``, so the noise does not depend on the ground's random choices.
    """

    def __init__(self, scene_or_sensor: Any, seed: int = 0) -> None:
        from sim.scene import Scene, Sensor

        if isinstance(scene_or_sensor, Sensor):
            self.sensor = scene_or_sensor
        elif isinstance(scene_or_sensor, Scene):
            self.sensor = Sensor(scene_or_sensor, seed=int(seed))
        else:
            raise ValueError(f"SceneSource needs a sim.scene.Scene or Sensor, got "
                             f"{type(scene_or_sensor).__name__}")
        self.scene = self.sensor.scene

    def measure(self, x_cm: float, y_cm: float) -> Measurement:
        value = self.sensor.read(x_cm, y_cm)
        return Measurement(value=float(value), x=float(x_cm), y=float(y_cm),
                           extras={"reading_index": self.sensor.index - 1})


SCENE_PURPOSE = 2**31 - 1
"""Scenes drawn from the prior for seed s use ``default_rng([s, SCENE_PURPOSE])``."""


def simulated_scene(model: str, theta: Sequence[float], levels: Levels | None = None,
                    fld: Field | None = None, psf_fwhm: float = 0.0) -> Any:
    """A :class:`sim.scene.Scene` with the simulated shape registered under ``model``'s name
    (:func:`sim.scene.make_shape`; ``circle``: x0, y0, r; ``square``: x0, y0, half, angle_deg;
    the parameters in the order of the ground's model; extra trailing values, e.g. a sensor
    model's parameters, are ignored), the given levels and field, and a Gaussian footprint of
    FWHM ``psf_fwhm`` cm (0: a point sensor)."""
    from sim.scene import Scene, make_shape

    lv = levels or Levels()
    fld = fld or Field()
    shape = make_shape(model, [float(v) for v in theta])
    return Scene(shape, d_white=lv.d_white, d_black=lv.d_black, sigma=lv.sigma,
                 psf_width=float(psf_fwhm), field_x=tuple(fld.x), field_y=tuple(fld.y))


def prior_scene(model: str, seed: int, levels: Levels | None = None,
                fld: Field | None = None, psf_fwhm: float = 0.0, *,
                prior: Mapping[str, tuple[float, float]] | None = None) -> Any:
    """A scene whose shape is drawn from ``model``'s prior with ``default_rng([seed,
    SCENE_PURPOSE])`` (independent of the mission's own random choices), with a footprint of
    FWHM ``psf_fwhm`` cm; ``prior``: the prior box (``{name: (lo, hi)}``, model units; the
    parameters ``model`` has replace the paper's ranges, as in
    :func:`ground.science.models.make_model`).  Without a box, or with the paper's, the same
    seed draws the same scene."""
    m = make_model(model, levels, fld, prior=prior)
    theta = m.sample_prior(1, np.random.default_rng([int(seed), SCENE_PURPOSE]))[0]
    return simulated_scene(model, theta, levels, fld, psf_fwhm)


__all__ = [
    "Measurement", "ReadingSource", "SCENE_PURPOSE", "SceneSource", "prior_scene",
    "simulated_scene",
]
