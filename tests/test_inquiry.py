"""Inquiry engine: candidates, scoring hypotheses, the chosen point, costs, stopping."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from ground.science.entropy import MixtureEntropy
from ground.science.inquiry import (
    CostContext,
    CostTerm,
    InquiryConfig,
    ScoringSet,
    best_candidate,
    candidate_grid,
    choose_discriminating_point,
    choose_point,
    inside_fraction,
    model_information,
    parameter_periods,
    parameter_tolerances,
    posterior_stats,
    rejection_posterior,
    stop_rule,
    top_weight_points,
    travel_distance,
    variance_gain,
)
from ground.science.models import Circle, Data, Field, Levels, Square

CIRCLE = Circle()


def _data(points: list[tuple[float, float]], truth: tuple[float, float, float], seed: int = 0
          ) -> Data:
    """Noisy readings of a true circle at the points (sigma 0.1, levels 1/0)."""
    rng = np.random.default_rng(seed)
    x = np.array([p[0] for p in points], float)
    y = np.array([p[1] for p in points], float)
    ins = CIRCLE.inside(np.array([truth]), x, y)[0]
    return Data(x, y, ins.astype(float) + 0.1 * rng.standard_normal(len(x)))


def test_candidate_grid_is_jittered_and_inside_the_reachable_field() -> None:
    fld = Field()
    reach = lambda x, y: (x - 20.0) ** 2 + y**2 <= 22.0**2  # noqa: E731 - arm at a corner
    seen = set()
    for s in range(5):
        x, y = candidate_grid(fld, 1.5, np.random.default_rng(s), reach)
        assert len(x) > 100
        assert np.all(fld.contains(x, y)) and np.all(reach(x, y))
        dx = np.diff(np.unique(np.round(x, 9)))
        np.testing.assert_allclose(dx, 1.5, atol=1e-9)
        seen.add((round(float(x.min()), 6), round(float(y.min()), 6)))
    assert len(seen) == 5  # the alignment moves every time
    with pytest.raises(ValueError, match="spacing"):
        candidate_grid(fld, 0.0, np.random.default_rng(0))


def test_choose_point_never_leaves_the_workspace() -> None:
    """Refined candidates too stay in the field and in the arm's reach, even when the most
    informative region is outside it."""
    data = _data([(15.0, 20.0)], (15.0, 20.0, 3.0))
    theta, w = rejection_posterior(CIRCLE, data, np.random.default_rng(1), target=3000,
                                   budget=200_000)
    sc = ScoringSet(theta, w, "rejection")
    reach = lambda x, y: x <= 14.0  # noqa: E731 - the shape's found region is out of reach
    for s in range(5):
        d = choose_point(CIRCLE, sc, np.random.default_rng(s), InquiryConfig(), reachable=reach)
        assert np.all(d.x <= 14.0) and np.all(Field().contains(d.x, d.y))
        assert d.chosen[0] <= 14.0
    nowhere = lambda x, y: np.zeros(np.shape(x), bool)  # noqa: E731
    with pytest.raises(ValueError, match="reachable"):
        choose_point(CIRCLE, sc, np.random.default_rng(0), InquiryConfig(), reachable=nowhere)


def test_inside_fraction_matches_brute_force() -> None:
    rng = np.random.default_rng(2)
    theta = CIRCLE.sample_prior(700, rng)
    w = rng.random(700)
    w /= w.sum()
    x, y = rng.uniform(0, 20, 50), rng.uniform(0, 30, 50)
    want = np.array([sum(w[i] for i in range(700) if (x[j] - theta[i, 0]) ** 2
                         + (y[j] - theta[i, 1]) ** 2 <= theta[i, 2] ** 2) for j in range(50)])
    np.testing.assert_allclose(inside_fraction(CIRCLE, theta, w, x, y), want, atol=1e-12)


def test_rejection_posterior_is_the_restricted_prior() -> None:
    """With black readings only, the posterior is the prior restricted to circles that avoid
    every reading (sigma 0.1: the likelihood ratio is e^-50 per covered point).  The rejection
    samples avoid them and their radius distribution matches the restricted prior's."""
    pts = [(10.0, 15.0), (5.0, 8.0), (15.0, 24.0)]
    data = _data(pts, (1.0, 1.0, 1.0))  # a circle that covers none of them
    rng = np.random.default_rng(3)
    s, w = rejection_posterior(CIRCLE, data, rng, target=4000, budget=400_000)
    assert len(s) == 4000
    np.testing.assert_allclose(w, 1 / 4000)  # no box: plain rejection from the prior
    px, py = np.array(pts).T
    assert not CIRCLE.inside(s, px, py).any()
    ref = CIRCLE.sample_prior(400_000, np.random.default_rng(4))
    ref = ref[~CIRCLE.inside(ref, px, py).any(axis=1)]
    p_ref = np.mean(ref[:, 2] < 4.0)
    p = np.mean(s[:, 2] < 4.0)
    assert abs(p - p_ref) < 4 * math.sqrt(p_ref * (1 - p_ref) / len(s))
    # the work budget ends the sampling: one batch of proposals, fewer samples than asked
    few, _ = rejection_posterior(CIRCLE, data, rng, target=10**9, budget=1)
    assert 0 < len(few) <= 20_000


def test_box_proposal_stays_exact_even_when_the_box_is_wrong() -> None:
    """Defensive mixture: a box around the right region speeds rejection up, a box that misses
    half the posterior leaves the weighted samples unbiased (only less even)."""
    pts = [(10.0, 15.0), (4.0, 6.0), (16.0, 24.0), (4.0, 24.0), (16.0, 6.0)]
    data = _data(pts, (1.0, 1.0, 1.0))
    ref, _ = rejection_posterior(CIRCLE, data, np.random.default_rng(20), target=20_000,
                                 budget=2_000_000)
    p_ref = np.mean(ref[:, 2] < 3.0)
    for box in [(np.array([0.0, 0.0, 0.0]), np.array([1.0, 1.0, 0.5])),  # covers the support
                (np.array([0.0, 0.0, 0.0]), np.array([1.0, 1.0, 0.1]))]:  # cuts it (r < 2.4)
        s, w = rejection_posterior(CIRCLE, data, np.random.default_rng(21), target=20_000,
                                   budget=2_000_000, box=box)
        ess = 1 / np.sum(w**2)
        p = float(w @ (s[:, 2] < 3.0))
        assert abs(p - p_ref) < 4 * math.sqrt(p_ref * (1 - p_ref) * (1 / ess + 1 / len(ref)))
    with pytest.raises(ValueError, match="box"):
        rejection_posterior(CIRCLE, data, np.random.default_rng(0), target=5, budget=5,
                            box=(np.ones(3), np.ones(3)))


def test_top_weight_points_keeps_the_mass() -> None:
    log_w = np.log(np.array([0.5, 0.3, 0.2, 1e-12, 1e-13]))
    theta = np.arange(10.0).reshape(5, 2)
    t, w = top_weight_points(theta, log_w, max_points=10)
    assert len(t) == 3 and w.sum() == pytest.approx(1.0)
    t, w = top_weight_points(theta, log_w, max_points=2)
    np.testing.assert_allclose(t, theta[:2])


@pytest.mark.parametrize("criterion", ["entropy", "hybrid"])
def test_after_a_white_reading_the_point_splits_the_hypotheses(criterion: str) -> None:
    """Once a white reading is in, the chosen point is where the posterior hypotheses disagree
    (w close to 1/2, almost one bit of expected information), at the edge of the found circle,
    not inside the settled white region nor far out on the settled black field.  Checked with an
    independent, much larger posterior sample."""
    truth = (9.0, 14.0, 4.0)
    pts = [(10.0, 15.0), (3.0, 26.0), (17.0, 5.0), (9.5, 13.0)]
    data = _data(pts, truth)
    model = CIRCLE
    ref, _ = rejection_posterior(model, data, np.random.default_rng(99), target=20_000,
                                 budget=4_000_000)
    me = MixtureEntropy(model.levels)
    for s in range(6):
        rng = np.random.default_rng([s, 1])
        theta, w = rejection_posterior(model, data, rng, target=4000, budget=400_000)
        sc = ScoringSet(theta, w, "rejection")
        d = choose_point(model, sc, np.random.default_rng([s, 2]),
                         InquiryConfig(criterion=criterion), data=data,
                         scale=np.full(3, 0.25))
        assert d.criterion == ("entropy" if criterion == "entropy" else "variance")
        cx, cy = d.chosen
        w_ref = inside_fraction(model, ref, np.full(len(ref), 1 / len(ref)), np.array([cx]),
                                np.array([cy]))[0]
        assert 0.3 < w_ref < 0.7, (s, cx, cy, w_ref)
        assert me.information(np.array([w_ref]))[0] > 0.6
        # settled regions: inside every hypothesis, or outside all of them
        ins = model.inside(ref, np.array([cx]), np.array([cy]))[:, 0]
        assert 0 < ins.mean() < 1
        # near the edge of the found circle: within the spread of the hypotheses' edges
        dist = np.hypot(cx - ref[:, 0], cy - ref[:, 1]) - ref[:, 2]
        assert np.quantile(dist, 0.05) < 0 < np.quantile(dist, 0.95)


def test_histogram_estimator_picks_an_informative_point_too() -> None:
    data = _data([(10.0, 15.0)], (10.0, 15.0, 5.0))
    theta, _ = rejection_posterior(CIRCLE, data, np.random.default_rng(5), target=150,
                                   budget=100_000)
    sc = ScoringSet(theta, np.full(len(theta), 1 / len(theta)), "resampled")
    cfg = InquiryConfig(estimator="histogram", scoring="resampled", refine_levels=0)
    d = choose_point(CIRCLE, sc, np.random.default_rng(6), cfg)
    w = inside_fraction(CIRCLE, theta, sc.weights, np.array([d.chosen[0]]),
                        np.array([d.chosen[1]]))[0]
    assert 0.25 < w < 0.75
    assert d.n_coarse == len(d.x)  # no refinement


def test_costs_enter_the_utility_without_changing_the_core() -> None:
    """A travel cost pulls the choice towards the sensor; information alone is unchanged."""
    data = _data([(10.0, 15.0)], (10.0, 15.0, 6.0))
    theta, w = rejection_posterior(CIRCLE, data, np.random.default_rng(7), target=3000,
                                   budget=300_000)
    sc = ScoringSet(theta, w, "rejection")
    here = CostContext(position=(2.0, 2.0), n=1)
    free = choose_point(CIRCLE, sc, np.random.default_rng(8), InquiryConfig(), context=here)
    cost = InquiryConfig(costs=(CostTerm("travel", travel_distance, weight=0.05),))
    paid = choose_point(CIRCLE, sc, np.random.default_rng(8), cost, context=here)
    d_free = math.dist(free.chosen, here.position)
    d_paid = math.dist(paid.chosen, here.position)
    assert d_paid < d_free
    np.testing.assert_allclose(paid.score[: paid.n_coarse],
                               paid.information[: paid.n_coarse]
                               - 0.05 * travel_distance(paid.x[: paid.n_coarse],
                                                        paid.y[: paid.n_coarse], here))
    with pytest.raises(ValueError, match="weight"):
        CostTerm("bad", travel_distance, weight=-1.0)


def test_posterior_stats_and_periodic_angles() -> None:
    sq = Square()
    assert np.isnan(parameter_periods(sq)[:3]).all() and parameter_periods(sq)[3] == 90.0
    assert np.isnan(parameter_periods(CIRCLE)).all()
    rng = np.random.default_rng(9)
    n = 20_000
    angle = (rng.normal(0.0, 2.0, n)) % 90.0  # straddles the 0/90 identification
    theta = np.column_stack([rng.normal(5, 0.2, n), rng.normal(6, 0.3, n),
                             rng.normal(3, 0.1, n), angle])
    st = posterior_stats(sq, theta, np.ones(n))
    assert min(st.mean[3], 90 - st.mean[3]) < 0.1
    assert st.sd[3] == pytest.approx(2.0, rel=0.05)
    assert st.sd[0] == pytest.approx(0.2, rel=0.05)
    assert st.hi[1] - st.lo[1] == pytest.approx(2 * 1.96 * 0.3, rel=0.05)
    assert st.covers([5.0, 6.0, 3.0, 89.5]).all()
    assert not st.covers([5.0, 6.0, 3.0, 45.0])[3]


def test_stop_rule_and_tolerances() -> None:
    tol = parameter_tolerances(Square(), np.array([5.0, 5.0, 2.5, 10.0]), 0.25)
    assert tol[:3].tolist() == [0.25, 0.25, 0.25]
    assert tol[3] == pytest.approx(math.degrees(0.25 / 2.5))
    tol2 = parameter_tolerances(CIRCLE, np.zeros(3), 0.25, {"r": 0.1})
    assert tol2.tolist() == [0.25, 0.25, 0.1]
    with pytest.raises(ValueError, match="unknown parameter"):
        parameter_tolerances(CIRCLE, np.zeros(3), 0.25, {"z": 1.0})
    assert stop_rule(np.array([0.1, 0.2, 0.2]), tol2[:3] * 0 + 0.25, 5, 100).reason == "converged"
    s = stop_rule(np.array([0.1, 0.3, 0.2]), np.full(3, 0.25), 100, 100)
    assert s.stop and not s.converged and s.reason == "max_measurements"
    assert not stop_rule(np.array([0.1, 0.3, 0.2]), np.full(3, 0.25), 99, 100).stop


def test_config_validation_names_the_field() -> None:
    with pytest.raises(ValueError, match="spacing_cm"):
        InquiryConfig(spacing_cm=-1)
    with pytest.raises(ValueError, match="estimator"):
        InquiryConfig(estimator="guess")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="scoring"):
        InquiryConfig(scoring="all")  # type: ignore[arg-type]
    for bad in (-0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="entropy_floor"):
            InquiryConfig(entropy_floor=bad)
    assert InquiryConfig(costs=(CostTerm("t", travel_distance, 0.1),)).to_dict()["costs"] == [
        {"name": "t", "weight": 0.1}
    ]


def test_levels_other_than_default() -> None:
    """Raw NXT-like levels with white darker than black still give a sensible choice."""
    model = Circle(levels=Levels(d_white=20.0, d_black=60.0, sigma=3.0))
    rng = np.random.default_rng(10)
    x, y = np.array([10.0]), np.array([15.0])
    data = Data(x, y, np.array([21.0]))  # white
    theta, w = rejection_posterior(model, data, rng, target=3000, budget=300_000)
    sc = ScoringSet(theta, w, "rejection")
    d = choose_point(model, sc, np.random.default_rng(11), InquiryConfig())
    assert 0.25 < d.w[d.index] < 0.75


def test_stop_aware_variance_gain_counts_a_finished_outcome_as_nothing_left() -> None:
    """One parameter, four equally weighted hypotheses at 0, 0.2 (inside the candidate) and 3, 5
    (outside).  Tolerance 0.5: the inside outcome leaves variance 0.01 < 0.25 (the mission would
    stop), the outside one 1.0.  The plain gain is the hand-computed drop of Var / tol^2; the
    stop-aware gain is larger by exactly w * Var_in / tol^2."""
    c = np.array([0.0, 0.2, 3.0, 5.0])
    wts = np.full(4, 0.25)
    c = c - wts @ c
    ins = np.array([1.0, 1.0, 0.0, 0.0])
    w = np.array([wts @ ins])
    delta = np.array([[wts @ (c * ins)]])
    second = np.array([[wts @ (c**2 * ins)]])
    total = np.array([wts @ c**2])
    scale = np.array([0.5])
    learned = np.ones(1)
    plain = variance_gain(w, delta, second, total, scale, learned)
    aware = variance_gain(w, delta, second, total, scale, learned, stop_aware=True)
    var_in, var_out = 0.01, 1.0
    now = total[0] / 0.25
    assert plain[0] == pytest.approx(now - 0.5 * var_in / 0.25 - 0.5 * var_out / 0.25)
    assert aware[0] - plain[0] == pytest.approx(0.5 * var_in / 0.25)


def test_search_for_a_small_shape_uses_the_fine_grid() -> None:
    """While nothing white has been seen and no coarse candidate is inside the shape with
    probability 0.3 or more (small circles hiding between black readings), the coarse grid is
    the search spacing (0.5 cm: about 4 times the points of the 1 cm grid); once a white reading
    is in, the ordinary grid is back."""
    xs, ys = np.meshgrid(np.arange(1.0, 20.0, 2.5), np.arange(1.0, 30.0, 2.5))
    black = [(float(a), float(b)) for a, b in zip(xs.ravel(), ys.ravel(), strict=True)]
    data = _data(black, truth=(30.0, 40.0, 1.0))  # far away: every reading black
    theta, w = rejection_posterior(CIRCLE, data, np.random.default_rng(5), target=4000,
                                   budget=3_000_000)
    sc = ScoringSet(theta, w, "rejection")
    d = choose_point(CIRCLE, sc, np.random.default_rng(6), InquiryConfig(), data=data,
                     scale=np.full(3, 0.25))
    assert d.criterion == "entropy"
    assert d.n_coarse > 2000, d.n_coarse
    plain = choose_point(CIRCLE, sc, np.random.default_rng(6),
                         InquiryConfig(search_spacing_cm=None), data=data, scale=np.full(3, 0.25))
    assert plain.n_coarse < 700
    # the fine search finds a hole at least as likely to hold the circle
    assert d.w[d.index] >= plain.w[plain.index] - 0.01
    found = _data([(10.0, 15.0), *black[:3]], truth=(9.0, 14.0, 4.0))
    theta, w = rejection_posterior(CIRCLE, found, np.random.default_rng(7), target=4000,
                                   budget=3_000_000)
    d = choose_point(CIRCLE, ScoringSet(theta, w, "rejection"), np.random.default_rng(8),
                     InquiryConfig(), data=found, scale=np.full(3, 0.25))
    assert d.criterion == "variance" and d.n_coarse < 700


def test_best_candidate_keeps_to_the_informative_ones() -> None:
    score = np.array([3.0, 2.0, 1.0, 0.5])
    info = np.array([0.2, 0.6, 0.69, 0.1])
    assert best_candidate(score, info) == 0
    assert best_candidate(score, info, 0.85) == 1      # 0.6 >= 0.85 * 0.69, 0.2 is not
    assert best_candidate(score, info, 0.95) == 2
    assert best_candidate(score, info, 1.0) == 2


def test_entropy_floor_bounds_the_chosen_information() -> None:
    """With the variance criterion the chosen point carries at least ``entropy_floor`` of the
    best candidate's expected information, and without the floor it may carry less (same
    candidates: same random draws)."""
    truth = (4.0, 5.0, 9.0)
    pts = [(10.0, 15.0), (3.0, 26.0), (4.0, 4.0), (12.0, 6.0), (1.0, 12.0)]
    data = _data(pts, truth)
    below = 0
    for s in range(8):
        theta, w = rejection_posterior(CIRCLE, data, np.random.default_rng([s, 1]), target=4000,
                                       budget=400_000)
        sc = ScoringSet(theta, w, "rejection")
        for floor in (0.0, 0.85):
            d = choose_point(CIRCLE, sc, np.random.default_rng([s, 2]),
                             InquiryConfig(criterion="variance", entropy_floor=floor),
                             data=data, scale=np.full(3, 0.25))
            ratio = d.best_information / d.max_information
            if floor:
                assert ratio >= 0.85 - 1e-12, (s, ratio)
            else:
                below += ratio < 0.85
    assert below > 0


def test_model_information_is_the_mutual_information() -> None:
    """Against direct numerical integration of H(mixture of models) - sum p H(model)."""
    from scipy.integrate import quad
    from scipy.stats import norm

    lv = Levels(sigma=0.3)
    me = MixtureEntropy(lv)
    w = np.array([[0.9, 0.2, 0.5], [0.1, 0.2, 0.0]])
    p = np.array([0.3, 0.7])

    def h(wi: float) -> float:
        f = lambda v: wi * norm.pdf(v, 1, 0.3) + (1 - wi) * norm.pdf(v, 0, 0.3)  # noqa: E731
        return quad(lambda v: -f(v) * np.log(max(f(v), 1e-300)), -3, 4, limit=200)[0]

    got = model_information(me, w, p)
    for j in range(3):
        want = h(p @ w[:, j]) - sum(p[k] * h(w[k, j]) for k in range(2))
        assert got[j] == pytest.approx(want, abs=2e-3), j
    assert got[1] == pytest.approx(0.0, abs=1e-9)          # both models predict alike


def test_discriminating_point_is_where_the_models_disagree() -> None:
    """Two hypothesis sets that agree everywhere except around one corner of a square: the
    chosen point is there, and carries nearly the largest possible information."""
    sq = Square()
    square = np.array([[10.0, 15.0, 4.0, 0.0]])
    circle = np.array([[10.0, 15.0, 4.0]])
    d = choose_discriminating_point(
        [sq, CIRCLE], [ScoringSet(square, np.ones(1), "t"), ScoringSet(circle, np.ones(1), "t")],
        [0.0, 0.0], np.random.default_rng(1), InquiryConfig())
    x, y = d.chosen
    assert sq.inside(square, np.array([x]), np.array([y]))[0, 0]
    assert not CIRCLE.inside(circle, np.array([x]), np.array([y]))[0, 0]
    assert d.criterion == "discriminate"
    assert d.best_information > 0.9 * np.log(2)
    with pytest.raises(ValueError, match="two models"):
        choose_discriminating_point([sq], [ScoringSet(square, np.ones(1), "t")], [0.0],
                                    np.random.default_rng(1), InquiryConfig())


def test_shape_information_is_the_grouped_mutual_information_when_the_levels_are_gaussian(
) -> None:
    """With the levels Gaussian and independent of the shape, ``p(d | shape)`` is a Gaussian and
    ``information_target="shape"`` is exact: it matches ``H[p(d)] - mean_k H[p(d | shape_k)]``
    computed from the product set of shapes x level draws, each conditional the mixture over the
    level draws; it is below the joint information, and a calibration patch tells about 0."""
    from ground.science.entropy import mixture_information
    from ground.science.inquiry import predicted_information
    from ground.science.models import make_model
    from ground.science.sensor import Inferred, Known, SensorModel

    sensor = SensorModel(Inferred(0.3, 1.2), Inferred(-0.1, 0.6), Known(0.08), Known(1.5))
    model = make_model("circle", sensor=sensor)
    rng = np.random.default_rng(3)
    k, j = 25, 300
    shapes = np.column_stack([rng.normal(10, 0.6, k), rng.normal(15, 0.6, k),
                              rng.normal(4, 0.4, k)])
    levels = rng.multivariate_normal([0.8, 0.2], [[0.03**2, 0.0004], [0.0004, 0.025**2]], j)
    theta = np.column_stack([np.repeat(shapes, j, axis=0), np.tile(levels, (k, 1))])
    w = np.full(len(theta), 1.0 / len(theta))
    x = np.r_[np.linspace(5.0, 15.0, 12), 10.0]
    y = np.r_[np.full(12, 15.0), 19.0]
    h_all, joint = predicted_information(model, theta, w, x, y)
    h_shape, shape = predicted_information(model, theta, w, x, y, target="shape")
    assert np.array_equal(h_all, h_shape)
    mu = model.predict(theta, x, y)
    cond = np.mean([mixture_information(mu[i * j:(i + 1) * j], 0.08, w[:j])[0]
                    for i in range(k)], axis=0)
    exact = h_all - cond
    assert exact.max() > 0.3  # the edge points do tell about the shape
    np.testing.assert_allclose(shape, exact, atol=0.01)
    assert np.all(shape <= joint + 1e-9)
    _, patch = predicted_information(model, theta, w, np.array([5.0, 15.0]),
                                     np.array([-10.0, -10.0]), np.array([1.0, 0.0]),
                                     target="shape")
    _, patch_all = predicted_information(model, theta, w, np.array([5.0, 15.0]),
                                         np.array([-10.0, -10.0]), np.array([1.0, 0.0]))
    assert np.all(patch < 0.01) and np.all(patch_all > 0.03)
    from ground.science.inquiry import score_information

    scored = score_information(model, ScoringSet(theta, w, "dead points"), x, y,
                               InquiryConfig(information_target="shape"), CostContext())
    np.testing.assert_allclose(scored.information, joint)  # the stop looks at all of it
    np.testing.assert_allclose(scored.score, shape + 0.05 * joint)
    # everything inferred (a noise sd per hypothesis): the levels' covariance given the shape
    calibrating = make_model("circle", sensor=SensorModel.calibrating())
    full = np.column_stack([theta[:, :5], rng.uniform(0.07, 0.09, len(theta)),
                            rng.uniform(1.4, 1.6, len(theta))])
    both = [score_information(calibrating, ScoringSet(full, w, "dead points"), x, y,
                              InquiryConfig(information_target=t), CostContext())
            for t in ("all", "shape")]
    np.testing.assert_allclose(both[1].information, both[0].information)
    assert np.all(both[1].gain <= both[0].gain + 1e-9) and both[1].gain.max() > 0.3
    with pytest.raises(ValueError, match="information_target"):
        InquiryConfig(information_target="sensor")


def _calibrating_posterior(n: int, seed: int) -> tuple[object, np.ndarray, np.ndarray]:
    """A calibrating circle model and ``n`` weighted hypotheses around (10, 15, 4) cm with their
    levels, noise sd and footprint spread as after a few readings."""
    from ground.science.models import make_model
    from ground.science.sensor import SensorModel

    model = make_model("circle", sensor=SensorModel.calibrating())
    rng = np.random.default_rng(seed)
    theta = np.column_stack([rng.normal(10, 0.8, n), rng.normal(15, 0.8, n),
                             rng.normal(4, 0.5, n), rng.uniform(0.6, 0.9, n),
                             rng.uniform(0.05, 0.3, n), rng.uniform(0.04, 0.1, n),
                             rng.uniform(0.5, 2.0, n)])
    return model, theta, rng.dirichlet(np.ones(n))


def test_the_sensor_variance_gain_is_the_law_of_total_variance_by_brute_force_quadrature(
) -> None:
    """Without the stop's shortcut, a reading's expected decrease of ``sum_k Var_k / tol_k^2``
    over the shape's parameters is ``sum_k Var_d(E[theta_k | d]) / tol_k^2``; adaptive
    quadrature of that over the predictive (scipy) matches the trapezoid nodes, the levels,
    noise and footprint playing no part in the sum; a patch tells the shape only through its
    correlation with the levels, and a point far off the shape almost nothing."""
    import math

    from scipy import integrate

    from ground.science.inquiry import parameter_tolerances, sensor_variance_gain

    model, theta, w = _calibrating_posterior(80, 4)
    theta[:, 3] += 0.1 * (theta[:, 2] - 4.0)  # d_white correlated with r: a patch tells r
    tol = parameter_tolerances(model, w @ theta, 0.25)
    x, y = np.array([14.0, 10.0, 10.0, 1.0]), np.array([15.0, 19.2, 15.0, 1.0])
    gain = sensor_variance_gain(model, theta, w, x, y, tol, stop_aware=False, nodes=400)
    mu = model.predict(theta, x, y)
    sig = model.sensor_values(theta)[2].ravel()
    c = theta[:, :3] - w @ theta[:, :3]
    exact = []
    for j in range(len(x)):
        def integrand(d: float, j: int = j) -> float:
            dens = np.exp(-0.5 * ((d - mu[:, j]) / sig) ** 2) / (sig * math.sqrt(2 * math.pi))
            return float(np.sum(((w * dens) @ c) ** 2 / (w @ dens) / tol[:3] ** 2))
        exact.append(integrate.quad(integrand, mu[:, j].min() - 1.0, mu[:, j].max() + 1.0,
                                    limit=400)[0])
    np.testing.assert_allclose(gain, exact, rtol=1e-4, atol=1e-6)
    assert gain[0] > 3 and gain[1] > 3  # the edges
    assert gain[3] < 0.05 * gain[0]  # far off: black, telling the shape through d_black alone
    default = sensor_variance_gain(model, theta, w, x, y, tol, stop_aware=False)
    np.testing.assert_allclose(default, exact, rtol=0.02, atol=1e-6)
    patch = sensor_variance_gain(model, theta, w, np.array([5.0]), np.array([-10.0]), tol,
                                 known_f=np.array([1.0]), stop_aware=False)
    assert 0 < patch[0] < 0.2 * gain[0]


def test_an_outcome_that_settles_the_shape_counts_as_no_variance_left() -> None:
    """``stop_aware``: with tolerances larger than any sd the reading may leave, every outcome
    ends the mission, so the gain is all of today's scaled variance."""
    from ground.science.inquiry import parameter_tolerances, sensor_variance_gain

    model, theta, w = _calibrating_posterior(60, 5)
    tol = parameter_tolerances(model, w @ theta, 5.0)
    c = theta[:, :3] - w @ theta[:, :3]
    now = float(np.sum((w @ c**2) / tol[:3] ** 2))
    gain = sensor_variance_gain(model, theta, w, np.array([14.0]), np.array([15.0]), tol)
    assert gain[0] == pytest.approx(now, rel=1e-9)
    plain = sensor_variance_gain(model, theta, w, np.array([14.0]), np.array([15.0]), tol,
                                 stop_aware=False)
    assert plain[0] < 0.9 * now


def test_the_hybrid_sensor_criterion_chooses_by_the_shapes_variance_once_the_shape_is_found(
) -> None:
    """``sensor_criterion="hybrid"``: with the shape found (a reading inside it) the choice is
    by variance among the best-informing candidates, and is not the information's argmax here;
    while searching by information; the default ``information`` keeps the information."""
    from ground.science.inquiry import choose_point_information, parameter_tolerances

    model, theta, w = _calibrating_posterior(400, 6)
    scoring = ScoringSet(theta, w, "dead points")
    tol = parameter_tolerances(model, w @ theta, 0.25)
    hybrid = InquiryConfig(spacing_cm=2.0, refine_levels=1, sensor_criterion="hybrid")
    inside = Data(np.array([10.0]), np.array([15.0]), np.array([0.8]))
    outside = Data(np.array([1.0]), np.array([1.0]), np.array([0.1]))

    def choose(config: InquiryConfig, data: Data):
        return choose_point_information(model, scoring, np.random.default_rng(1), config,
                                        data=data, scale=tol)

    found = choose(hybrid, inside)
    assert found.criterion == "variance"
    assert found.score[found.index] >= hybrid.entropy_floor * found.score.max()
    plain = choose(InquiryConfig(spacing_cm=2.0, refine_levels=1), inside)
    assert plain.criterion == "information" and plain.index == int(np.argmax(plain.score))
    assert np.array_equal(plain.x, found.x) and found.index != plain.index
    assert choose(hybrid, outside).criterion == "information"
    with pytest.raises(ValueError, match="sensor_criterion"):
        InquiryConfig(sensor_criterion="variance")


def test_calibrate_first_reads_each_patch_once_before_the_field_then_lets_the_score_choose(
) -> None:
    """``calibrate_first``: with no reading yet the white patch is chosen although a field point
    scores more, then the black one; once both are read (or a field reading is taken) the
    choice is the best score again, and a model that infers no level is never sent to a
    patch."""
    from ground.science.inquiry import choose_point_information
    from ground.science.models import make_model
    from ground.science.sensor import Patch, SensorModel

    model, theta, w = _calibrating_posterior(400, 6)
    scoring = ScoringSet(theta, w, "dead points")
    patches = (Patch(5.0, -10.0, "white"), Patch(15.0, -10.0, "black"))
    first = InquiryConfig(spacing_cm=2.0, refine_levels=1, calibrate_first=True)

    def choose(config: InquiryConfig, data: Data, m=model):
        return choose_point_information(m, scoring, np.random.default_rng(1), config,
                                        data=data, patches=patches)

    d0 = choose(first, Data.empty())
    assert d0.chosen_patch == patches[0] and d0.criterion == "calibrate-first"
    assert d0.score[d0.index] < d0.score.max()  # the greedy score would read the field
    white = Data(np.array([5.0]), np.array([-10.0]), np.array([0.8]), np.array([1.0]))
    assert choose(first, white).chosen_patch == patches[1]
    both = Data(np.array([5.0, 15.0]), np.array([-10.0, -10.0]), np.array([0.8, 0.2]),
                np.array([1.0, 0.0]))
    field = Data(np.array([10.0]), np.array([15.0]), np.array([0.8]))
    for data in (both, field):
        d = choose(first, data)
        plain = choose(InquiryConfig(spacing_cm=2.0, refine_levels=1), data)
        assert d.index == plain.index == int(np.argmax(d.score))
        assert d.criterion == "information"
    # two rounds: white, black, white, black, then the score
    twice = dataclasses.replace(first, calibrate_rounds=2)
    assert choose(twice, both).chosen_patch == patches[0]
    three = Data(np.array([5.0, 15.0, 5.0]), np.array([-10.0, -10.0, -10.0]),
                 np.array([0.8, 0.2, 0.8]), np.array([1.0, 0.0, 1.0]))
    assert choose(twice, three).chosen_patch == patches[1]
    four = Data(np.r_[three.x, 15.0], np.r_[three.y, -10.0], np.r_[three.value, 0.2],
                np.r_[three.known_f, 0.0])
    assert choose(twice, four).criterion == "information"
    with pytest.raises(ValueError, match="calibrate_rounds"):
        InquiryConfig(calibrate_rounds=0)
    known = make_model("circle", sensor=SensorModel.from_levels(model.levels, psf_fwhm=1.0))
    kt = theta[:, :3]
    d = choose_point_information(known, ScoringSet(kt, w, "dead points"),
                                 np.random.default_rng(1), first, data=Data.empty(),
                                 patches=patches)
    assert d.chosen_patch is None


@pytest.mark.slow
def test_bounding_the_information_scores_the_best_candidates_as_scoring_all_of_them() -> None:
    """``score_information(..., exact_top=k)`` scores exactly only the candidates whose Gaussian
    entropy bound could reach the k best: over several posteriors and jittered 600-point grids,
    the k best candidates and their scores are those of scoring every candidate exactly (within
    the mixture entropy's own numerical error, 1e-4 nats), every bound is above its exact value,
    and fewer than all candidates are scored exactly on at least one of them."""
    from ground.science.inquiry import bounded_information, score_information

    pruned = 0
    for seed in range(3):
        model, theta, w = _calibrating_posterior(500, seed)
        rng = np.random.default_rng(100 + seed)
        x, y = rng.uniform(0.0, 20.0, 600), rng.uniform(0.0, 30.0, 600)
        scoring = ScoringSet(theta, w, "dead points")
        full = score_information(model, scoring, x, y, InquiryConfig(), CostContext())
        for k in (1, 6):
            part = score_information(model, scoring, x, y, InquiryConfig(), CostContext(),
                                     exact_top=k)
            top = np.argsort(full.score)[::-1][:k]
            assert set(np.argsort(part.score)[::-1][:k]) == set(top)
            np.testing.assert_allclose(part.score[top], full.score[top], atol=1e-4)
            assert np.all(part.information >= full.information - 1e-4)
        _, _, exact = bounded_information(model, theta, w, x, y, lambda i: i, 6)
        pruned += int(exact.sum() < len(x))
    assert pruned >= 1


def test_edge_information_marginalizes_the_footprint_as_the_grouped_mutual_information() -> None:
    """``information_target="edge"`` treats the footprint as a nuisance too: with the FWHM
    drawn independently of the shape (a small spread, where the linearization of ``f`` in it
    holds), it matches ``H[p(d)] - mean_k H[p(d | shape_k)]`` of the product set of shapes x
    FWHM draws, each conditional the mixture over the FWHM draws; it is below the ``shape``
    target's information (which counts what a reading tells of the footprint) where the
    footprint matters, and a calibration patch tells about 0."""
    from ground.science.entropy import mixture_information
    from ground.science.inquiry import predicted_information
    from ground.science.models import make_model
    from ground.science.sensor import Inferred, Known, SensorModel

    sensor = SensorModel(Known(0.8), Known(0.2), Known(0.05), Inferred(0.0, 3.5))
    model = make_model("circle", sensor=sensor)
    rng = np.random.default_rng(5)
    k, j = 25, 200
    shapes = np.column_stack([rng.normal(10, 0.3, k), rng.normal(15, 0.3, k),
                              rng.normal(4, 0.3, k)])
    fwhm = rng.normal(1.5, 0.12, j)
    theta = np.column_stack([np.repeat(shapes, j, axis=0), np.tile(fwhm, k)])
    w = np.full(len(theta), 1.0 / len(theta))
    x = np.r_[np.linspace(4.0, 16.0, 25), 10.0]
    y = np.r_[np.full(25, 15.0), 19.0]
    h_all, joint = predicted_information(model, theta, w, x, y)
    _, with_psf = predicted_information(model, theta, w, x, y, target="shape")
    h_edge, edge = predicted_information(model, theta, w, x, y, target="edge")
    assert np.array_equal(h_all, h_edge)
    mu = model.predict(theta, x, y)
    cond = np.mean([mixture_information(mu[i * j:(i + 1) * j], 0.05, w[:j])[0]
                    for i in range(k)], axis=0)
    exact = np.maximum(h_all - cond, 0.0)
    assert exact.max() > 0.3  # the edge points do tell about the shape
    np.testing.assert_allclose(edge, exact, atol=0.004)  # measured: 4e-4
    # the ``shape`` target counts what the readings tell of the footprint (0.024 nats more)
    assert np.all(edge <= with_psf + 1e-9) and np.max(with_psf - exact) > 0.015
    _, patch = predicted_information(model, theta, w, np.array([5.0]), np.array([-10.0]),
                                     np.array([1.0]), target="edge")
    assert np.all(patch < 1e-9)
    assert InquiryConfig(information_target="edge").information_target == "edge"
