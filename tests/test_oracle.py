"""The quadrature oracle (ground/oracle.py) against exact and Monte Carlo answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ground.bench.inference import datasets
from ground.science.models import Data, make_model
from ground.science.oracle import oracle


def _uniform_sd(lo: float, hi: float) -> float:
    return (hi - lo) / math.sqrt(12.0)


@pytest.mark.parametrize("name", ["circle", "square"])
def test_no_data_gives_the_prior(name: str) -> None:
    m = make_model(name)
    o = oracle(m, Data.empty())
    assert o.log_z == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(o.mean, 0.5 * (m.low + m.high), rtol=1e-9)
    want_sd = [_uniform_sd(p.low, p.high) for p in m.params]
    np.testing.assert_allclose(o.sd, want_sd, rtol=1e-6)


@pytest.mark.parametrize("name", ["circle", "square"])
def test_agrees_with_monte_carlo(name: str) -> None:
    """Three readings, one white: a broad posterior that plain prior sampling integrates well."""
    m = make_model(name)
    data = Data([10.0, 4.0, 16.0], [15.0, 20.0, 8.0], [0.97, 0.05, -0.08])
    o = oracle(m, data)
    rng = np.random.default_rng(0)
    n = 1_000_000
    th = m.sample_prior(n, rng)
    ll = m.log_likelihood(th, data)
    top = ll.max()
    w = np.exp(ll - top)
    z_mc = w.mean()
    se_log = w.std() / math.sqrt(n) / z_mc  # standard error of ln Z_mc
    assert abs(top + math.log(z_mc) - o.log_z) < 5 * se_log + o.log_z_err
    p = w / w.sum()
    ess = 1.0 / np.sum(p * p)
    mean = p @ th
    sd = np.sqrt(p @ (th - mean) ** 2)
    np.testing.assert_array_less(np.abs(mean - o.mean), 5 * o.sd / math.sqrt(ess))
    np.testing.assert_array_less(np.abs(sd / o.sd - 1.0), 5 / math.sqrt(2 * ess))


@pytest.mark.slow
@pytest.mark.parametrize("case", ["circle-found", "circle-plateau", "square-found"])
def test_error_estimate_against_a_finer_grid(case: str) -> None:
    """The reported quadrature error bounds the change when the grid gets 4x (8x) finer."""
    model, data = datasets()[case]
    base = oracle(model, data)
    fine_points = 250_000 if model.ndim == 3 else 1_000_000
    fine = oracle(model, data, n_points=fine_points)
    assert base.log_z_err < 2e-3
    assert abs(base.log_z - fine.log_z) <= 2.0 * base.log_z_err + 1e-5
    np.testing.assert_allclose(base.mean, fine.mean, atol=0.01 * base.sd.max())
    np.testing.assert_allclose(base.sd, fine.sd, rtol=0.01)


def test_bad_input_is_refused() -> None:
    with pytest.raises(ValueError, match="model"):
        oracle(object(), Data.empty())  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="n_points"):
        oracle(make_model("circle"), Data.empty(), n_points=10)
    with pytest.raises(ValueError, match="coarse"):
        oracle(make_model("square"), Data.empty(), coarse=(10, 10))
    with pytest.raises(ValueError, match="margin"):
        oracle(make_model("circle"), Data.empty(), margin=0.0)
