"""Nested sampling with a sensor model against grid quadrature (ground/science/oracle.py).

As tests/test_nested.py does for the point sensor: over ``N`` runs the z-scores ``(ln Z -
ln Z_oracle) / log_z_err`` should have mean 0 (standard error ``1/sqrt(N)``) and sd 1 (``(N-1)
s^2`` chi-square with ``N-1`` degrees of freedom), bounds at about the 0.1 % level plus the
allowance of tests/test_nested.py and the oracle's own error in units of the sampler's.  The
cases: a known footprint; an inferred footprint; inferred levels (the white level integrated
analytically); inferred levels and noise (both integrated: the calibrating sensor's likelihood).
"""

from __future__ import annotations

import math
from functools import cache

import numpy as np
import pytest
from scipy.stats import chi2

from ground.mission.sources import simulated_scene
from ground.records import SENSOR_DLOGZ
from ground.science.collapse import collapsed
from ground.science.models import Data, Levels, make_model
from ground.science.nested import run_nested, weighted_quantile
from ground.science.oracle import sensor_oracle
from ground.science.sensor import Inferred, Known, SensorModel


def _z_bounds(n: int) -> tuple[float, float, float]:
    """(max |mean z|, min sd, max sd) at about the 0.1 % level for ``n`` runs (as in
    tests/test_nested.py)."""
    mean_tol = 3.3 / math.sqrt(n) + 0.05
    lo = math.sqrt(chi2.ppf(0.0005, n - 1) / (n - 1)) * 0.95
    hi = math.sqrt(chi2.ppf(0.9995, n - 1) / (n - 1)) * 1.05
    return mean_tol, lo, hi


N_RUNS = 30
N_LIVE = 100
TRUE = Levels(0.8, 0.2, 0.08)


def _data(n: int, patches: bool, seed: int = 0, *, r: float = 4.0, psf: float = 1.5,
          band: float = 1.5) -> Data:
    """Readings of a circle (10, 15, ``r``) cm seen with a ``psf`` cm (FWHM) footprint: most
    within ``band`` cm of its edge, a few inside and far outside, and (``patches``) one
    reading of each calibration patch."""
    rng = np.random.default_rng(seed)
    scene = simulated_scene("circle", (10.0, 15.0, r), TRUE, psf_fwhm=psf)
    edge = n - 6 if n >= 12 else n - 2
    rad = np.r_[rng.uniform(r - band, r + band, edge), rng.uniform(0, 1.5, (n - edge) // 2),
                rng.uniform(r + 3, r + 5, n - edge - (n - edge) // 2)]
    ang = rng.uniform(0, 2 * np.pi, n)
    x, y = 10.0 + rad * np.cos(ang), 15.0 + rad * np.sin(ang)
    v = scene.level(x, y) + TRUE.sigma * rng.standard_normal(n)
    if not patches:
        return Data(x, y, v)
    pv = np.array([TRUE.d_white, TRUE.d_black]) + TRUE.sigma * rng.standard_normal(2)
    return Data(np.r_[x, 5.0, 15.0], np.r_[y, -4.0, -4.0], np.r_[v, pv],
                np.r_[np.full(n, np.nan), 1.0, 0.0])


CASES = {
    "footprint": (SensorModel.from_levels(TRUE, 1.5), 8, False, dict(per_axis=48)),
    "psf": (SensorModel(Known(0.8), Known(0.2), Known(0.08), Inferred(0.5, 3.0)), 8, False,
            dict(per_axis=32)),
    "levels": (SensorModel(Inferred(0.3, 1.2), Inferred(-0.1, 0.6), Known(0.08), Known(1.5)),
               16, True, dict(per_axis=32, coarse=24, box="ns")),
    "levels-and-noise": (SensorModel(Inferred(0.3, 1.2), Inferred(-0.1, 0.6),
                                     Inferred(0.01, 0.3), Known(1.5)),
                         24, True, dict(per_axis=40, coarse=24, box="ns")),
    # issue 12's bench scene 2 (seed 0): a circle of r = 9.45 cm seen with a 0.39 cm
    # footprint, r/s = 57, readings nearly binary; the known ground ended 2.2-2.5 sd off the
    # truth there, its posterior the grid oracle's (the noise, not the sampler)
    "narrow-footprint": (SensorModel.from_levels(TRUE, 0.39), 14, False,
                         dict(per_axis=48, coarse=24, box="ns"),
                         dict(r=9.45, psf=0.39, band=0.4)),
}


def _ns_box(model, data: Data) -> tuple[np.ndarray, np.ndarray]:
    """The support for the oracle's fine grid: the 0.1 %-99.9 % range of a long run's
    posterior (1000 live points, its own seed) in unit-cube coordinates, grown by half its
    width each side; the oracle counts everything outside it on its coarse grid."""
    like = collapsed(model) or model
    ref = run_nested(model, data, n_live=1000, seed=7)
    cols = [model.names.index(n) for n in like.names]
    lo = np.array([model.params[i].low for i in cols])
    hi = np.array([model.params[i].high for i in cols])
    u = (ref.theta[:, cols] - lo) / (hi - lo)
    w = np.exp(ref.log_w)
    qlo = np.array([weighted_quantile(u[:, j], w, [1e-3])[0] for j in range(len(cols))])
    qhi = np.array([weighted_quantile(u[:, j], w, [1 - 1e-3])[0] for j in range(len(cols))])
    ext = qhi - qlo
    return qlo - 0.5 * ext, qhi + 0.5 * ext


@cache
def _case(name: str):
    sensor, n, patches, kw, *scene = CASES[name]
    kw = dict(kw)
    model = make_model("circle", sensor=sensor)
    data = _data(n, patches, **(scene[0] if scene else {}))
    if kw.pop("box", None) == "ns":
        kw["box"] = _ns_box(model, data)
    return model, data, sensor_oracle(model, data, **kw)


@pytest.mark.slow
@pytest.mark.parametrize("name", list(CASES))
def test_evidence_with_a_sensor_model_is_calibrated_against_the_oracle(name: str) -> None:
    _assert_calibrated(name)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["footprint", "levels-and-noise"])
def test_stopping_at_the_sensor_missions_dlogz_keeps_the_evidence_calibrated(name: str) -> None:
    # a sensor mission's steps stop nested sampling at SENSOR_DLOGZ (0.5 nats) instead of 0.01:
    # the live points left are counted as dead points, so ln Z and the posterior stay exact
    _assert_calibrated(name, dlogz=SENSOR_DLOGZ)


def _assert_calibrated(name: str, **kw: float) -> None:
    """z-scores of ``N_RUNS`` runs (``kw`` to :func:`run_nested`) against the oracle: mean 0,
    sd 1; the posterior means pooled over the runs within 0.15 oracle sds."""
    model, data, o = _case(name)
    assert o.log_z_err < 0.07 and o.outside_fraction < 1e-2
    runs = [run_nested(model, data, n_live=N_LIVE, seed=1000 + s, **kw) for s in range(N_RUNS)]
    _assert_runs_calibrated(runs, o)
    assert all(r.names == tuple(model.names) for r in runs)
    assert math.isfinite(float(np.mean([r.log_z_err for r in runs])))


def _assert_runs_calibrated(runs: list, o) -> None:
    """The runs' z-scores of ln Z against the oracle ``o``: mean 0 and sd 1 within the
    bounds of :func:`_z_bounds` (the mean's widened by the oracle's own error); the grid
    parameters' posterior means, pooled over the runs, within 0.15 oracle sds."""
    err = np.array([r.log_z_err for r in runs])
    z = (np.array([r.log_z for r in runs]) - o.log_z) / err
    mean_tol, sd_lo, sd_hi = _z_bounds(len(runs))
    mean_tol += o.log_z_err / float(np.median(err))
    assert abs(z.mean()) < mean_tol, f"mean z {z.mean():.2f} (tolerance {mean_tol:.2f})"
    assert sd_lo < z.std(ddof=1) < sd_hi, f"sd of z {z.std(ddof=1):.2f}"
    mean = np.mean([r.mean() for r in runs], axis=0)
    grid = np.isfinite(o.mean)
    assert np.all(np.abs(mean[grid] - o.mean[grid]) < 0.15 * o.sd[grid] + 1e-9)


@pytest.mark.slow
def test_a_posterior_reweighted_by_new_readings_keeps_the_evidence_calibrated() -> None:
    # a sensor mission's steps may reuse the last step's nested run, reweighted by the new
    # readings' likelihood (ground.science.reuse): over 30 runs on the readings without two of
    # them, brought to all of them, the z-scores against the oracle of all the readings have
    # mean 0 and sd 1 and the pooled posterior means lie within 0.15 oracle sds
    from ground.science.reuse import reweighted

    model, data, o = _case("levels-and-noise")
    keep = np.ones(len(data), dtype=bool)
    keep[[0, 5]] = False
    fewer = Data(data.x[keep], data.y[keep], data.value[keep], data.known_f[keep])
    runs = []
    for s in range(N_RUNS):
        first = run_nested(model, fewer, n_live=N_LIVE, seed=2000 + s, dlogz=SENSOR_DLOGZ)
        r = reweighted(model, first, data, np.random.default_rng(s), min_ess=1.0)
        assert r is not None and r.ess < first.ess
        runs.append(r)
    _assert_runs_calibrated(runs, o)
    # below the effective-size threshold there is no reweighted posterior
    assert reweighted(model, first, data, np.random.default_rng(0), min_ess=1e9) is None
