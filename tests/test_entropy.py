"""Entropy of the predicted reading (eq. 14): table and histogram estimators vs quadrature."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import quad

from ground.science.entropy import (
    MixtureEntropy,
    binary_entropy,
    direct_mixture_entropy,
    expected_noise_entropy,
    histogram_entropy,
    mixture_information,
    noise_entropy,
)
from ground.science.models import Levels

LEVELS = [
    Levels(),  # the paper's setting: well separated levels
    Levels(d_white=1.0, d_black=0.0, sigma=0.5),  # overlapping readings
    Levels(d_white=0.3, d_black=0.7, sigma=1.0),  # barely informative, white darker than black
    Levels(d_white=55.0, d_black=12.0, sigma=0.02),  # NXT-like raw levels, very separated
]
W = [0.0, 1e-7, 1e-4, 0.003, 0.02, 0.1, 0.25, 0.5, 0.61, 0.9, 0.999, 1.0]


def independent_entropy(w: float, lv: Levels) -> float:
    """-int p log p of w N(dW, s) + (1-w) N(dB, s), straight from the definition with scipy."""
    s = lv.sigma

    def p(d: float) -> float:
        a = w * math.exp(-0.5 * ((d - lv.d_white) / s) ** 2)
        b = (1 - w) * math.exp(-0.5 * ((d - lv.d_black) / s) ** 2)
        return (a + b) / (s * math.sqrt(2 * math.pi))

    def f(d: float) -> float:
        v = p(d)
        return -v * math.log(v) if v > 0 else 0.0

    pts = sorted([lv.d_white, lv.d_black])
    lo, hi = pts[0] - 14 * s, pts[1] + 14 * s
    breaks = sorted({pts[0], pts[1], *(np.linspace(lo, hi, 41).tolist())})
    return sum(quad(f, a, b, limit=200, epsabs=1e-13)[0] for a, b in zip(breaks, breaks[1:],
                                                                          strict=False))


@pytest.mark.parametrize("lv", LEVELS, ids=lambda lv: f"dW{lv.d_white}-dB{lv.d_black}-s{lv.sigma}")
def test_table_matches_direct_integration(lv: Levels) -> None:
    me = MixtureEntropy(lv)
    got = me(np.array(W))
    want = np.array([independent_entropy(w, lv) for w in W])
    np.testing.assert_allclose(got, want, atol=2e-6, rtol=0)
    # the module's own scipy reference agrees too
    np.testing.assert_allclose([direct_mixture_entropy(w, lv) for w in W], want, atol=1e-8)


def test_limits_and_shape() -> None:
    lv = Levels()
    me = MixtureEntropy(lv)
    # w = 0 or 1: just the noise; well separated levels: noise + binary entropy
    assert me(np.array([0.0]))[0] == pytest.approx(noise_entropy(lv.sigma), abs=1e-9)
    assert me(np.array([1.0]))[0] == pytest.approx(noise_entropy(lv.sigma), abs=1e-9)
    w = np.linspace(0, 1, 101)
    np.testing.assert_allclose(me.information(w), binary_entropy(w), atol=2e-6)
    assert me.max_information == pytest.approx(math.log(2), abs=1e-6)
    # symmetric in w <-> 1 - w, maximal at 1/2, shape preserved
    np.testing.assert_allclose(me(w), me(1 - w), atol=1e-9)
    assert np.argmax(me(w)) == 50
    assert me(np.zeros((3, 4))).shape == (3, 4)


def test_random_w_interpolation_error_is_small() -> None:
    """Between the table's nodes, too: random w for a mid separation."""
    lv = Levels(d_white=1.0, d_black=0.0, sigma=0.3)
    rng = np.random.default_rng(1)
    w = np.concatenate([rng.random(30), 10 ** rng.uniform(-8, -1, 10)])
    got = MixtureEntropy(lv)(w)
    want = [direct_mixture_entropy(float(v), lv) for v in w]
    np.testing.assert_allclose(got, want, atol=2e-6)


def test_bad_input_is_refused() -> None:
    with pytest.raises(ValueError, match="w"):
        MixtureEntropy()(np.array([np.nan]))
    with pytest.raises(ValueError, match="n_nodes"):
        MixtureEntropy(n_nodes=3)
    with pytest.raises(ValueError, match="inside"):
        histogram_entropy(np.zeros(5, bool), Levels(), np.random.default_rng(0))


@pytest.mark.parametrize("lv", LEVELS[:3], ids=["separated", "overlap", "weak"])
def test_histogram_estimator_is_consistent(lv: Levels) -> None:
    """The paper's estimator approaches the exact entropy with many draws (bias from the bins
    is O(bin width^2): use a fine bin) and stays within its own sampling error."""
    rng = np.random.default_rng(7)
    w = np.array([0.0, 0.1, 0.3, 0.5, 0.8])
    n = 4000
    inside = rng.random((n, len(w))) < w  # hypotheses x candidates, fraction ~ w inside
    frac = inside.mean(axis=0)
    exact = np.array([direct_mixture_entropy(float(f), lv) for f in frac])
    h = histogram_entropy(inside, lv, rng, draws=20, bin_width=lv.sigma / 8)
    np.testing.assert_allclose(h, exact, atol=0.02)


def test_histogram_estimator_weights_and_coarse_bins() -> None:
    """Weighted hypotheses count by weight; the paper's coarse version (K = 150, one draw, bins
    of one sigma) is noisy but ranks w = 0.5 above w = 0.02."""
    lv = Levels()
    rng = np.random.default_rng(3)
    inside = np.zeros((10, 1), bool)
    inside[0] = True
    wts = np.full(10, 0.5 / 9)
    wts[0] = 0.5  # half the weight inside
    h = histogram_entropy(inside, lv, rng, weights=wts, draws=3000, bin_width=lv.sigma / 3)
    assert h[0] == pytest.approx(direct_mixture_entropy(0.5, lv), abs=0.03)
    k = 150
    ins = np.zeros((k, 2), bool)
    ins[:75, 0] = True
    ins[:3, 1] = True
    hs = np.array([histogram_entropy(ins, lv, np.random.default_rng(s)) for s in range(20)])
    assert np.all(hs[:, 0] > hs[:, 1])


# --------------------------------------------------------------------------------------------
# The many-Gaussian predictive of a sensor model: mutual information


def brute_mixture_entropy(mu: np.ndarray, sigma: np.ndarray, w: np.ndarray) -> float:
    """-int p log p of sum_i w_i N(mu_i, sigma_i), straight from the definition with scipy."""
    w = w / w.sum()
    norm = w / (sigma * math.sqrt(2 * math.pi))

    def f(d: float) -> float:
        v = float(np.sum(norm * np.exp(-0.5 * ((d - mu) / sigma) ** 2)))
        return -v * math.log(v) if v > 0 else 0.0

    lo, hi = mu.min() - 12 * sigma.max(), mu.max() + 12 * sigma.max()
    edges = np.linspace(lo, hi, 300)
    return sum(quad(f, a, b, limit=200, epsabs=1e-13)[0] for a, b in zip(edges, edges[1:],
                                                                          strict=False))


@pytest.mark.parametrize("spread", [1.0, 1.6, 30.0], ids=["one-sd", "narrow-sds", "prior-sds"])
def test_mixture_information_matches_brute_force_integration(spread: float) -> None:
    rng = np.random.default_rng(int(spread * 10))
    n, m = 25, 3
    mu = rng.uniform(0.0, 1.0, (n, m))
    mu[:, 2] = np.where(rng.random(n) < 0.5, 0.8, 0.2)  # two clusters of predictions
    sigma = 0.01 * np.exp(rng.uniform(0.0, math.log(spread), n)) if spread > 1 else np.full(n, 0.07)
    w = rng.random(n)
    h, info = mixture_information(mu, sigma, w)
    noise = expected_noise_entropy(sigma, w / w.sum())
    tol = 5e-4 if spread > 20 else 1e-4  # the stated accuracy: coarser nodes for a wide spread
    for j in range(m):
        want = brute_mixture_entropy(mu[:, j], sigma, w)
        assert h[j] == pytest.approx(want, abs=tol)
        assert info[j] == pytest.approx(want - noise, abs=tol)
        assert info[j] >= -tol


def test_mixture_information_with_constant_noise_is_eq_14() -> None:
    """Two levels and one noise sd: the mutual information is the tabulated two-level one."""
    for lv in LEVELS[:3]:
        table = MixtureEntropy(lv)
        ws = np.array([0.003, 0.1, 0.5, 0.9])
        mu = np.array([[lv.d_white] * len(ws), [lv.d_black] * len(ws)])
        info = np.array([mixture_information(mu[:, [k]], lv.sigma, np.array([x, 1 - x]))[1][0]
                         for k, x in enumerate(ws)])
        np.testing.assert_allclose(info, table.information(ws), atol=2e-5)


def test_mixture_information_refuses_bad_input() -> None:
    with pytest.raises(ValueError, match="weights"):
        mixture_information(np.zeros((3, 2)), 0.1, np.ones(2))
    with pytest.raises(ValueError, match="sigma"):
        mixture_information(np.zeros((3, 2)), np.array([0.1, 0.0, 0.1]), np.ones(3))
