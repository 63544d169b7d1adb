"""Sensor parameters integrated analytically (ground/science/collapse.py) against brute force."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ground.mission.sources import simulated_scene
from ground.science.collapse import (
    LevelCollapsed,
    LevelNoiseCollapsed,
    NoiseCollapsed,
    collapsed,
)
from ground.science.models import Data, Levels, make_model
from ground.science.sensor import Inferred, Known, SensorModel

TRUE = Levels(0.8, 0.2, 0.08)


def _data(n: int = 14, seed: int = 0) -> Data:
    """Readings around a circle (10, 15, 4) seen with a 1.5 cm footprint, and two patches."""
    rng = np.random.default_rng(seed)
    scene = simulated_scene("circle", (10.0, 15.0, 4.0), TRUE, psf_fwhm=1.5)
    ang = rng.uniform(0, 2 * np.pi, n)
    rad = rng.uniform(0.0, 8.0, n)
    x, y = 10.0 + rad * np.cos(ang), 15.0 + rad * np.sin(ang)
    v = scene.level(x, y) + TRUE.sigma * rng.standard_normal(n)
    patches = np.array([TRUE.d_white, TRUE.d_black]) + TRUE.sigma * rng.standard_normal(2)
    return Data(np.r_[x, 5.0, 15.0], np.r_[y, -4.0, -4.0], np.r_[v, patches],
                np.r_[np.full(n, np.nan), 1.0, 0.0])


CALIBRATING = SensorModel.calibrating()
LEVELS = SensorModel(Inferred(0.3, 1.2), Inferred(-0.1, 0.6), Known(0.08), Known(1.5))
NOISE = SensorModel(Known(0.8), Known(0.2), Inferred(0.01, 0.3), Known(1.5))


def test_the_collapsed_parameter_is_chosen_by_what_is_inferred() -> None:
    assert isinstance(collapsed(make_model("circle", sensor=CALIBRATING)), LevelNoiseCollapsed)
    assert isinstance(collapsed(make_model("circle", sensor=LEVELS)), LevelCollapsed)
    assert isinstance(collapsed(make_model("circle", sensor=NOISE)), NoiseCollapsed)
    only_psf = SensorModel(Known(1.0), Known(0.0), Known(0.1), Inferred(0.0, 3.0))
    assert collapsed(make_model("circle", sensor=only_psf)) is None
    assert collapsed(make_model("circle")) is None
    c = collapsed(make_model("circle", sensor=CALIBRATING))
    assert c.names == ["x0", "y0", "r", "d_black", "psf_fwhm"] and c.ndim == 5


def _brute(model, c, t: np.ndarray, data: Data) -> tuple[float, dict[str, tuple[float, float]]]:
    """ln of the integral of L over the collapsed parameters' priors (a fine trapezoid grid,
    sigma in log space), and their posterior mean and sd."""
    names = [n for n in model.names if n not in c.names]
    axes = []
    for n in names:
        p = model.params[model.names.index(n)]
        if n == "sigma":
            axes.append(np.exp(np.linspace(math.log(p.low), math.log(p.high), 401)))
        else:
            axes.append(np.linspace(p.low, p.high, 401))
    grids = np.meshgrid(*axes, indexing="ij")
    full = np.empty((grids[0].size, model.ndim))
    full[:, [model.names.index(n) for n in c.names]] = t
    for n, g in zip(names, grids, strict=True):
        full[:, model.names.index(n)] = g.ravel()
    ll = model.log_likelihood(full, data).reshape(grids[0].shape)
    top = ll.max()
    f = np.exp(ll - top)
    jac = grids[names.index("sigma")] if "sigma" in names else 1.0  # dsigma = sigma dln sigma
    integ = f * jac
    coords = [np.log(a) if n == "sigma" else a for n, a in zip(names, axes, strict=True)]
    z = integ
    for ax in reversed(coords):
        z = np.trapezoid(z, ax, axis=-1)
    width = np.prod([model.params[model.names.index(n)].width for n in names])
    post = integ / integ.sum()
    moments = {n: (float((post * g).sum()), float(np.sqrt((post * (g - (post * g).sum()) ** 2)
                                                          .sum())))
               for n, g in zip(names, grids, strict=True)}
    return top + math.log(float(z) / width), moments


@pytest.mark.parametrize("sensor", [CALIBRATING, LEVELS, NOISE],
                         ids=["level-and-noise", "level", "noise"])
@pytest.mark.parametrize("n", [14, 1])
def test_collapsed_likelihood_and_its_draws_match_brute_force_integration(sensor, n) -> None:
    model = make_model("circle", sensor=sensor)
    c = collapsed(model)
    data = _data(n)
    rng = np.random.default_rng(1)
    shape = {"x0": 10.2, "y0": 14.8, "r": 4.1, "d_black": 0.22, "psf_fwhm": 1.4}
    for scale in (1.0, 1.3):  # near the truth, and a worse fit
        t = np.array([shape[k] * (scale if k in ("r",) else 1.0) for k in c.names])
        want, moments = _brute(model, c, t, data)
        assert c.log_likelihood(t[None], data)[0] == pytest.approx(want, abs=2e-4)
        draws = c.complete(np.repeat(t[None], 20_000, axis=0), data, rng)
        for name, (mean, sd) in moments.items():
            got = draws[:, model.names.index(name)]
            assert abs(got.mean() - mean) < 5 * sd / math.sqrt(len(got)) + 1e-4
            assert got.std() == pytest.approx(sd, rel=0.05)


def test_partial_statistics_bound_the_likelihood_from_above() -> None:
    data = _data(14)
    for sensor in (CALIBRATING, LEVELS, NOISE):
        c = collapsed(make_model("circle", sensor=sensor))
        theta = c.from_unit(np.random.default_rng(2).random((500, c.ndim)))
        whole = c.log_likelihood(theta, data)
        for k in (3, 9, len(data)):
            part = Data(data.x[:k], data.y[:k], data.value[:k], data.known_f[:k])
            bound = c.log_likelihood_from_stats(theta, c.screen_stats(theta, part), len(data),
                                                bound=True)
            assert np.all(bound >= whole - 1e-9)
