"""The footprint's white fraction (ground/science/footprint.py) against exact answers."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.special import ndtr

from ground.science.footprint import (
    DISC_ERROR_BOUND,
    DISC_T,
    disc_mass,
    disc_mass_exact,
    disc_table,
    square_mass,
)
from ground.science.models import Circle, Square
from sim.scene import CircleShape, SquareShape


def test_the_disc_table_keeps_its_stated_error_bound_on_random_points() -> None:
    rng = np.random.default_rng(12)
    n = 200_000
    r = rng.uniform(0.5, 15.0, n)
    s = np.exp(rng.uniform(np.log(0.02), np.log(1.6), n))
    d = rng.uniform(0.0, 1.0, n) * (r + 9.0 * s)
    err = np.abs(disc_mass(d, r, s) - disc_mass_exact(d, r, s))
    assert err.max() <= DISC_ERROR_BOUND


def test_the_disc_table_keeps_its_bound_at_cell_midpoints_where_interpolation_is_worst() -> None:
    t, z, tab, _ = disc_table()
    ht, hz = t[1] - t[0], z[1] - z[0]
    rng = np.random.default_rng(3)
    i = rng.integers(0, len(t) - 1, 50_000)
    j = rng.integers(1, len(z) - 2, 50_000)
    tm, zm = t[i] + ht / 2, z[j] + hz / 2
    s = 1.0
    r = 3.0 * (1.0 - zm) / zm * s  # z = c / (c + r/s), c = 3
    d = r - tm * s
    ok = d >= 0  # a point is never deeper than the centre
    err = np.abs(disc_mass(d[ok], r[ok], s) - disc_mass_exact(d[ok], r[ok], s))
    assert err.max() <= DISC_ERROR_BOUND
    # and the bilinear bound (h_t^2 max|f_tt| + h_z^2 max|f_zz|) / 8 from the table itself,
    # over the entries interpolation can reach
    b = np.where(z > 0, 3.0 * (1.0 - z) / np.maximum(z, 1e-300), np.inf)[:, None]
    reach = t[None, :] <= b + 2 * ht
    ftt = np.abs(np.diff(tab, 2, axis=1)) / ht**2
    fzz = np.abs(np.diff(tab, 2, axis=0)) / hz**2
    bound = (ht**2 * ftt[reach[:, 1:-1]].max() + hz**2 * fzz[reach[1:-1]].max()) / 8
    assert bound <= DISC_ERROR_BOUND


def test_disc_limits_a_point_footprint_and_a_straight_edge() -> None:
    d = np.array([[0.0, 3.9, 4.1, 8.0]])
    np.testing.assert_allclose(disc_mass(d, 4.0, 1e-12), [[1.0, 1.0, 0.0, 0.0]], atol=1e-15)
    # a huge disc seen from near its edge: the straight-edge limit Phi(depth / s)
    depth = np.linspace(-3.0, 3.0, 13)
    f = disc_mass(1e6 - depth[None, :], 1e6, 1.0)
    np.testing.assert_allclose(f[0], ndtr(depth), atol=DISC_ERROR_BOUND)
    assert disc_mass(np.array([[20.0]]), 1.0, 1.0)[0, 0] < 1e-15  # beyond DISC_T sds
    assert DISC_T < 19.0


def test_model_coverage_matches_the_simulators_closed_form() -> None:
    rng = np.random.default_rng(5)
    x, y = rng.uniform(0, 20, 300), rng.uniform(0, 30, 300)
    s = 1.2
    circle = CircleShape(9.0, 14.0, 3.5)
    got = Circle().coverage(np.array([[9.0, 14.0, 3.5]]), x, y, s)[0]
    np.testing.assert_allclose(got, circle.coverage(x, y, s), atol=DISC_ERROR_BOUND)
    square = SquareShape(9.0, 14.0, 4.0, 25.0)
    got = Square().coverage(np.array([[9.0, 14.0, 4.0, 25.0]]), x, y, s)[0]
    np.testing.assert_allclose(got, square.coverage(x, y, s), atol=1e-12)


def test_square_mass_against_two_dimensional_quadrature() -> None:
    from scipy.integrate import dblquad

    h, s = 2.0, 0.9
    for u, v in ((0.0, 0.0), (1.7, -0.4), (2.5, 2.2)):
        def density(b: float, a: float, u: float = u, v: float = v) -> float:
            return np.exp(-((a - u) ** 2 + (b - v) ** 2) / (2 * s * s)) / (2 * np.pi * s * s)

        exact, _ = dblquad(density, -h, h, -h, h, epsabs=1e-12)
        got = square_mass(np.array([[u]]), np.array([[v]]), h, s)[0, 0]
        assert got == pytest.approx(exact, abs=1e-9)
