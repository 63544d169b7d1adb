"""``ii bench bound``: the locally optimal design's readings (Cramer-Rao), certified."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from ground.bench.bound import candidates, design_bound, mean_gradients, scene_bounds
from ground.bench.measurements import family_scene, scene_seed
from ground.science.models import make_model
from ground.science.sensor import Levels, SensorModel


def test_a_straight_line_fit_gets_the_textbook_design_and_readings() -> None:
    # y = a + b x on [-1, 1]: half the readings at each end gives var(a) = var(b) = sigma^2 / n
    x = np.linspace(-1.0, 1.0, 201)
    b = design_bound(np.c_[np.ones_like(x), x], sigma=0.1, targets=np.array([0, 1]),
                     tolerances=np.array([0.01, 0.01]))
    assert b.lower <= 100.0 <= b.upper
    assert b.upper / b.lower < 1.002
    assert b.weights[np.abs(x) > 0.95].sum() > 0.99
    assert np.allclose(b.sd, 0.01, rtol=1e-3)


def test_the_certified_lower_bound_is_below_every_design_s_readings() -> None:
    rng = np.random.default_rng(5)
    g = rng.normal(size=(40, 4)) * rng.uniform(0.1, 2.0, size=4)
    tol = np.array([0.1, 0.2, 0.05])
    b = design_bound(g, sigma=0.3, targets=np.array([0, 1, 2]), tolerances=tol)
    assert 0 < b.lower <= b.upper
    for _ in range(200):
        xi = rng.dirichlet(np.full(len(g), 0.3))
        m = (g / 0.3).T @ ((g / 0.3) * xi[:, None])
        need = (np.diag(np.linalg.inv(m))[:3] / tol**2).max()
        assert need >= b.lower * (1 - 1e-9)


def test_a_parameter_no_reading_informs_is_refused() -> None:
    g = np.c_[np.ones(10), np.zeros(10)]
    with pytest.raises(ValueError, match="informed by no candidate"):
        design_bound(g, sigma=0.1, targets=np.array([0]), tolerances=np.array([0.1]))


def test_a_point_sensor_scene_has_no_bound() -> None:
    with pytest.raises(ValueError, match="point"):
        scene_bounds(family_scene("prior", scene_seed(0, 0)))


def test_least_squares_at_the_design_reaches_the_cramer_rao_sds() -> None:
    """The bound's Fisher information (gradients of the ground's own predicted reading) is what
    a least-squares fit of readings simulated at the design achieves: over 200 datasets, each
    shape parameter's sd within the sampling error of an sd estimate (4 standard errors)."""
    fs = family_scene("footprint", scene_seed(0, 1))
    t = fs.truth
    model = make_model("circle", sensor=SensorModel.from_levels(
        Levels(t["d_white"], t["d_black"], t["sigma"]), psf_fwhm=t["psf_fwhm"]))
    theta = np.array([t[n] for n in model.names])
    b = scene_bounds(fs, sensors=("known",))["known"]
    x, y, _ = candidates(model.field, 0.25)
    x, y = x[:-2], y[:-2]  # the field only, as the known sensor's bound
    n = 4000
    counts = np.floor(b.weights * n + 0.5).astype(int)
    keep = counts > 0
    xs, ys = np.repeat(x[keep], counts[keep]), np.repeat(y[keep], counts[keep])
    g, _ = mean_gradients(model, theta, xs, ys)
    crb = np.sqrt(np.diag(np.linalg.inv(g.T @ g / t["sigma"] ** 2)))
    mu0 = model.predict(theta[None, :], xs, ys)[0]
    rng = np.random.default_rng(11)
    fits = []
    for _ in range(200):
        value = mu0 + rng.normal(0.0, t["sigma"], size=len(xs))
        est = theta.copy()
        for _ in range(3):  # Gauss-Newton from the truth (the fit's noise is what is measured)
            ge, _ = mean_gradients(model, est, xs, ys)
            resid = value - model.predict(est[None, :], xs, ys)[0]
            est = est + np.linalg.lstsq(ge, resid, rcond=None)[0]
        fits.append(est)
    sd = np.std(np.array(fits), axis=0, ddof=1)
    se = 1.0 / np.sqrt(2 * (len(fits) - 1))  # relative standard error of a normal sd
    assert np.all(np.abs(sd / crb - 1.0) < 4 * se), (sd, crb)
    # and the design meets the tolerance with the readings it says, to its rounding
    assert np.all(crb * np.sqrt(n / b.upper) < 0.25 * 1.02)


def test_inferring_the_sensor_never_needs_fewer_readings() -> None:
    b = scene_bounds(family_scene("calibrate", scene_seed(0, 0)))
    assert b["calibrate"].upper >= b["known"].lower
    assert b["inferred"].upper >= b["known"].lower
    for v in b.values():
        assert 0 < v.lower <= v.upper < 1.05 * v.lower


def test_ii_bench_bound_prints_each_scene_s_bounds_and_writes_its_rows(tmp_path) -> None:
    out = tmp_path / "bound.json"
    p = subprocess.run([sys.executable, "-m", "ground", "bench", "bound", "--family",
                        "footprint", "--scenes", "2", "--grid", "0.5", "--json", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert p.stdout.count("  scene ") == 2 and "# lower bounds: known median" in p.stdout
    rows = json.loads(out.read_text())["rows"]
    assert [r["scene"] for r in rows] == [0, 1]
    for r in rows:
        for k in ("known", "inferred"):
            assert 0 < r[k]["lower"] <= r[k]["upper"]
        assert r["inferred"]["ratio"] == pytest.approx(r["inferred"]["lower"]
                                                       / r["known"]["upper"])
