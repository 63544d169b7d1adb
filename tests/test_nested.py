"""Nested sampling (ground/nested.py) against the quadrature oracle, over many seeds.

Statistical tolerances come from the sampler's own error estimates: over ``N`` independent runs
the z-scores ``(ln Z - ln Z_oracle) / log_z_err`` should have mean 0 (standard error
``1/sqrt(N)``) and standard deviation 1 (``(N-1) s^2`` is chi-square with ``N-1`` degrees of
freedom).  Bounds are set at about the 0.1 % level, plus a small allowance for the oracle's own
error and for the noise of ``log_z_err`` itself (estimated from 200 simulated runs, ~5 %).
"""

from __future__ import annotations

import math
from functools import cache

import numpy as np
import pytest
from scipy.stats import chi2

from ground.bench.inference import comparison_datasets, datasets
from ground.science.bounds import cluster_union
from ground.science.models import Data, Levels, make_model
from ground.science.nested import (
    Likelihood,
    NestedResult,
    TwoLevelLikelihood,
    is_two_level,
    log_z_from_counts,
    run_nested,
)
from ground.science.oracle import OracleResult, oracle

N_RUNS = 40
N_LIVE = 100


@cache
def _case(name: str):
    model, data = datasets()[name]
    return model, data, oracle(model, data)


def _z_bounds(n: int) -> tuple[float, float, float]:
    """(max |mean z|, min sd, max sd) at about the 0.1 % level for ``n`` runs."""
    mean_tol = 3.3 / math.sqrt(n) + 0.05
    lo = math.sqrt(chi2.ppf(0.0005, n - 1) / (n - 1)) * 0.95
    hi = math.sqrt(chi2.ppf(0.9995, n - 1) / (n - 1)) * 1.05
    return mean_tol, lo, hi


def _runs(model, data, n: int, n_live: int, **kw) -> list[NestedResult]:
    return [run_nested(model, data, n_live=n_live, seed=1000 + s, **kw) for s in range(n)]


# --------------------------------------------------------------------------------------------
# API, reproducibility, bad input


def test_result_shapes_and_invariants() -> None:
    model, data, _ = _case("circle-found")
    r = run_nested(model, data, n_live=N_LIVE, seed=1)
    n = len(r.log_l)
    assert r.theta.shape == (n, 3) and r.log_w.shape == (n,) and r.n_live_at.shape == (n,)
    assert r.names == ("x0", "y0", "r")
    assert np.all(np.diff(r.log_l) >= 0), "dead points come out in likelihood order"
    assert _logsumexp(r.log_w) == pytest.approx(0.0, abs=1e-12)
    assert r.n_calls >= n and r.n_iter >= 1 and r.converged
    assert 0 < r.log_z_err < 1 and r.information > 0
    assert np.all(r.theta >= model.low) and np.all(r.theta <= model.high)
    # the final live points are removed with counts n, n-1, ..., 1
    np.testing.assert_array_equal(r.n_live_at[-N_LIVE:], np.arange(N_LIVE, 0, -1))
    assert r.mean().shape == (3,) and np.all(r.sd() > 0)
    assert r.ess > 20
    ci = r.interval(0.9)
    assert ci.shape == (3, 2)
    assert np.all(ci[:, 0] < r.mean()) and np.all(r.mean() < ci[:, 1])
    q = r.quantile([0.1, 0.5, 0.9])
    assert q.shape == (3, 3) and np.all(np.diff(q, axis=0) >= 0)
    assert r.summary()["mean"].keys() == {"x0", "y0", "r"}


def test_posterior_samples_are_systematic_resampling() -> None:
    model, data, _ = _case("circle-found")
    r = run_nested(model, data, n_live=N_LIVE, seed=2)
    k = 150
    s = r.posterior_samples(k, rng=np.random.default_rng(5))
    assert s.shape == (k, 3)
    np.testing.assert_array_equal(s, r.posterior_samples(k, rng=5))
    # systematic resampling: point i appears floor(k w_i) or ceil(k w_i) times
    rows = {tuple(t): i for i, t in enumerate(r.theta)}
    counts = np.bincount([rows[tuple(t)] for t in s], minlength=len(r.theta))
    kw = k * r.weights
    assert np.all(counts >= np.floor(kw) - 1e-9) and np.all(counts <= np.ceil(kw) + 1e-9)


def test_same_seed_bit_identical_and_rng_equivalent() -> None:
    model, data, _ = _case("square-found")
    a = run_nested(model, data, n_live=60, seed=7)
    b = run_nested(model, data, n_live=60, seed=7)
    c = run_nested(model, data, n_live=60, rng=np.random.default_rng(7))
    d = run_nested(model, data, n_live=60, seed=8)
    for other in (b, c):
        assert other.log_z == a.log_z and other.log_z_err == a.log_z_err
        assert other.n_calls == a.n_calls
        np.testing.assert_array_equal(other.theta, a.theta)
        np.testing.assert_array_equal(other.log_w, a.log_w)
    assert d.log_z != a.log_z


def test_no_data_is_the_prior() -> None:
    model = make_model("circle")
    r = run_nested(model, Data.empty(), n_live=200, seed=3)
    assert r.log_z == pytest.approx(0.0, abs=1e-12)
    assert r.log_z_err < 1e-5  # simulated in float32: rounding only
    assert r.n_iter == 0
    # the posterior is the prior: sample means within 4 standard errors
    se = (model.high - model.low) / math.sqrt(12 * 200)
    np.testing.assert_array_less(np.abs(r.mean() - 0.5 * (model.low + model.high)), 4 * se)


class _Gaussian:
    """Not a Model: only what the sampler's Likelihood interface asks for (nestle's
    loglikelihood, prior_transform and ndim, plus the parameter names)."""

    ndim = 2
    names = ("a", "b")

    def from_unit(self, u: np.ndarray) -> np.ndarray:
        return 10.0 * np.asarray(u) - 5.0  # uniform prior on [-5, 5]^2

    def log_likelihood(self, theta: np.ndarray, data: Data) -> np.ndarray:
        return -0.5 * np.sum(np.asarray(theta) ** 2, axis=1) - math.log(2.0 * math.pi)


def test_any_object_with_the_likelihood_interface_can_be_sampled() -> None:
    g: Likelihood = _Gaussian()
    assert not is_two_level(g)
    r = run_nested(g, Data.empty(), n_live=300, seed=2)
    # a unit Gaussian over a prior of area 100 (its mass outside +-5 is ~1e-6): ln Z = -ln 100
    assert abs(r.log_z + math.log(100.0)) < 4 * r.log_z_err + 0.01
    assert r.names == ("a", "b") and r.theta.shape[1] == 2
    np.testing.assert_array_less(np.abs(r.mean()), 0.2)


def test_models_take_the_plateau_path_unless_they_bring_their_own_likelihood() -> None:
    circle: TwoLevelLikelihood = make_model("circle")
    assert is_two_level(circle)

    class Tilted(type(circle)):
        def log_likelihood(self, theta, data):
            return super().log_likelihood(theta, data)

    assert not is_two_level(Tilted())


def test_cluster_union_covers_the_points_it_was_built_from() -> None:
    rng = np.random.default_rng(4)
    pts = np.concatenate([rng.normal(0.25, 0.03, (60, 3)), rng.normal(0.7, 0.05, (60, 3))])
    pts = np.clip(pts, 0.0, 1.0)
    region = cluster_union(pts, rng, pad=0.35, min_leaf=8, split=True, enlarge=1.5, n_boot=5)
    assert region.n == 2, "two well separated groups make two clusters"
    assert np.all(region.count(pts) >= 1)
    drawn = region.sample(2000, rng)
    assert np.all(region.count(drawn) >= 1) and region.volume < 0.5


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"n_live": 1}, "n_live"),
        ({"batch": 1.0}, "batch"),
        ({"dlogz": 0.0}, "dlogz"),
        ({"enlarge": 0.5}, "enlarge"),
        ({"pad": -1.0}, "pad"),
        ({"probe": 1.5}, "probe"),
        ({"n_sim": 1}, "n_sim"),
        ({"seed": 1, "rng": np.random.default_rng(1)}, "seed or rng"),
        ({"rng": 5}, "rng"),
    ],
)
def test_bad_arguments_name_the_field(kwargs: dict, field: str) -> None:
    model, data, _ = _case("circle-plateau")
    with pytest.raises(ValueError, match=field):
        run_nested(model, data, **kwargs)


def test_result_helpers_refuse_bad_levels() -> None:
    model, data, _ = _case("circle-plateau")
    r = run_nested(model, data, n_live=50, seed=1)
    with pytest.raises(ValueError, match="level"):
        r.interval(1.0)
    with pytest.raises(ValueError, match="q"):
        r.quantile(1.5)
    with pytest.raises(ValueError, match="k"):
        r.posterior_samples(0)


# --------------------------------------------------------------------------------------------
# calibration against the oracle


def _logsumexp(a: np.ndarray) -> float:
    m = float(np.max(a))
    return m + math.log(float(np.sum(np.exp(a - m))))


def _check_calibration(results: list[NestedResult], orc: OracleResult) -> None:
    z = np.array([(r.log_z - orc.log_z) / r.log_z_err for r in results])
    mean_tol, sd_lo, sd_hi = _z_bounds(len(z))
    msg = f"z mean {z.mean():+.3f}, sd {z.std(ddof=1):.3f} over {len(z)} runs"
    assert abs(z.mean()) < mean_tol, msg
    assert sd_lo < z.std(ddof=1) < sd_hi, msg
    # posterior mean and sd: each run's error is ~ sd / sqrt(ESS); average over the runs
    n = len(results)
    inv_ess = np.mean([1.0 / r.ess for r in results])
    dev = np.array([(r.mean() - orc.mean) / orc.sd for r in results])
    ratio = np.array([r.sd() / orc.sd for r in results])
    tol_mean = 4.0 * math.sqrt(inv_ess / n) + 0.01
    tol_sd = 4.0 * math.sqrt(inv_ess / (2 * n)) + 0.02  # + the O(1/ESS) low bias of a sample sd
    np.testing.assert_array_less(np.abs(dev.mean(axis=0)), tol_mean, err_msg=f"means: {msg}")
    np.testing.assert_array_less(np.abs(ratio.mean(axis=0) - 1), tol_sd, err_msg=f"sds: {msg}")
    # and no single run is wildly off
    assert np.all(np.abs(z) < 5), msg


@pytest.mark.slow
@pytest.mark.parametrize(
    "name", ["circle-plateau", "circle-found", "square-plateau", "square-found"]
)
def test_evidence_and_posterior_calibrated_against_oracle(name: str) -> None:
    """Plateau (only black readings) and found (some white) cases, for circle and square."""
    model, data, orc = _case(name)
    _check_calibration(_runs(model, data, N_RUNS, N_LIVE), orc)


def test_only_black_readings_give_the_oracle_evidence() -> None:
    """The pure plateau case, quickly: the average of 20 runs within its standard error."""
    model, data, orc = _case("circle-plateau")
    rs = _runs(model, data, 20, 200)
    err = np.array([r.log_z - orc.log_z for r in rs])
    sigma = np.mean([r.log_z_err for r in rs])
    assert abs(err.mean()) < 3.3 * sigma / math.sqrt(20) + 0.01
    # every run ends on the top plateau (no reading inside the circle), certified exact
    for r in rs:
        assert r.log_l[-1] == pytest.approx(r.log_l[-200:].min())


# --------------------------------------------------------------------------------------------
# plateaus: the bookkeeping matters


def _one_white_among_blacks() -> tuple:
    """One white reading and four black ones 3 cm away: ~95 % of the prior ties at the bottom."""
    model = make_model("circle")
    data = Data(
        [10.0, 13.0, 7.0, 10.0, 10.0],
        [15.0, 15.0, 15.0, 18.0, 12.0],
        [1.02, 0.03, -0.05, 0.08, 0.01],
    )
    return model, data, oracle(model, data)


def _naive_counts(n_live_at: np.ndarray) -> np.ndarray:
    """Textbook counts: every point of a round removed with the round's starting count."""
    out = n_live_at.astype(float).copy()
    starts = np.flatnonzero(np.r_[True, n_live_at[1:] != n_live_at[:-1] - 1])
    for a, b in zip(starts[:-1], starts[1:], strict=True):
        out[a:b] = n_live_at[a]
    return out


@pytest.mark.slow
def test_plateau_bookkeeping_naive_ties_are_biased() -> None:
    """Removing a big tie one point at a time with a fixed live count overstates the mass above.

    With ``batch=0`` every round removes exactly one likelihood level (a tie group).  Our counts
    ``n, n-1, ...`` (Fowlie et al. 2020) agree with the oracle; recomputing the same runs with
    the textbook constant count is off by several nats.
    """
    model, data, orc = _one_white_among_blacks()
    rs = _runs(model, data, 30, N_LIVE, batch=0.0)
    ours = np.array([(r.log_z - orc.log_z) / r.log_z_err for r in rs])
    naive = np.array([log_z_from_counts(r.log_l, _naive_counts(r.n_live_at)) for r in rs])
    mean_tol, _, sd_hi = _z_bounds(len(rs))
    assert abs(ours.mean()) < mean_tol and ours.std(ddof=1) < sd_hi
    assert np.mean(naive - orc.log_z) > 2.0  # nats; many reported sigmas off
    assert np.mean(naive - orc.log_z) > 8 * np.mean([r.log_z_err for r in rs]) / math.sqrt(30)


@pytest.mark.slow
def test_plateau_holding_almost_every_live_point_is_calibrated() -> None:
    """The default batched sampler on the same huge tie: calibrated over seeds."""
    model, data, orc = _one_white_among_blacks()
    _check_calibration(_runs(model, data, N_RUNS, N_LIVE), orc)


def test_coverage_guard_detects_a_bound_that_is_too_small() -> None:
    """A bound shrunk onto the live points (no enlargement, no bootstrap, no box push) misses
    parts of the allowed region (its conical tips); the probes from the outer bound see that."""
    model, data, _ = _case("circle-found")
    tight = {"enlarge": 1.0, "pad": 0.0, "n_boot": 0}
    blind = _runs(model, data, 10, N_LIVE, probe=0.0, **tight)
    assert all(r.n_bound_failures == 0 for r in blind)  # silent without the guard
    guarded = _runs(model, data, 10, N_LIVE, probe=0.1, **tight)
    assert sum(r.n_bound_failures > 0 for r in guarded) >= 5
    assert all(r.converged for r in guarded)


# --------------------------------------------------------------------------------------------
# model comparison


@pytest.mark.slow
@pytest.mark.parametrize("source", ["circle", "square"])
def test_evidence_picks_the_shape_that_made_the_data(source: str) -> None:
    data = comparison_datasets()[source]
    other = "square" if source == "circle" else "circle"
    rs = {m: run_nested(make_model(m), data, n_live=300, seed=11) for m in (source, other)}
    diff = rs[source].log_z - rs[other].log_z
    sigma = math.hypot(rs[source].log_z_err, rs[other].log_z_err)
    assert diff > 3 * sigma, f"ln Z({source}) - ln Z({other}) = {diff:.2f} +- {sigma:.2f}"
    want = oracle(make_model(source), data).log_z - oracle(make_model(other), data).log_z
    assert abs(diff - want) < 4 * sigma


@pytest.mark.slow
def test_levels_other_than_default() -> None:
    """Levels enter through the model only: a dimmer sensor still gives the oracle evidence."""
    model = make_model("circle", levels=Levels(d_white=0.8, d_black=0.2, sigma=0.15))
    base_model, base_data, _ = _case("circle-found")
    lvl = np.where(base_data.value > 0.5, 0.8, 0.2)
    data = Data(base_data.x, base_data.y, lvl + 0.15 * np.random.default_rng(0).standard_normal(20))
    orc = oracle(model, data)
    rs = _runs(model, data, 10, 200)
    err = np.array([r.log_z - orc.log_z for r in rs])
    assert abs(err.mean()) < 3.3 * np.mean([r.log_z_err for r in rs]) / math.sqrt(10) + 0.02


def test_termination_check_survives_a_huge_likelihood_range():
    """Sixty sharp readings: the live points' L exceeds the dead points' Z by > e^709.

    The termination test once computed exp() of that ratio and overflowed.
    """
    from ground.science.models import Circle, Data, Levels
    from ground.science.nested import run_nested

    rng = np.random.default_rng(0)
    x = rng.uniform(0, 20, 60)
    y = rng.uniform(0, 30, 60)
    inside = (x - 10) ** 2 + (y - 15) ** 2 <= 36
    v = np.where(inside, 1.0, 0.0) + 0.01 * rng.standard_normal(60)
    res = run_nested(Circle(levels=Levels(sigma=0.01)), Data(x, y, v), n_live=200, seed=1)
    assert np.isfinite(res.log_z) and res.log_z_err > 0
    assert np.all(np.abs(res.mean() - [10, 15, 6]) < 4 * res.sd() + 0.5)
