"""The model checks itself (ground/science/check.py): the posterior predictive p-value against
its exact chi-square form, its calibration under the right model and its power under wrong
ones, the alarm levels of a mission, the prior-boundary test, and missions that stop as
``model_misfit`` or ``prior_boundary`` saying what to change."""

from __future__ import annotations

import dataclasses
import io
import math

import numpy as np
import pytest
from scipy import stats

from ground.mission.config import MissionConfig
from ground.mission.loop import StepRecorder, run_mission
from ground.mission.sources import SceneSource, simulated_scene
from ground.records import MISFIT_ALPHA, MISFIT_OFFSET
from ground.science import nested
from ground.science.check import (
    boundary_test,
    check_model,
    discrepancy,
    misfit_level,
    near_bounds,
    predictive_moments,
    predictive_p_value,
)
from ground.science.inquiry import parameter_tolerances, posterior_stats, top_weight_points
from ground.science.models import Data, Levels, make_model
from ground.views.console import ProgressPrinter, print_report


def test_the_p_value_of_one_hypothesis_is_the_chi_square_tail() -> None:
    rng = np.random.default_rng(0)
    mu = rng.normal(size=(3, 7))
    value = rng.normal(size=7)
    sigma = np.array([0.5, 1.0, 2.0])
    d = discrepancy(mu, sigma, value)
    want = (((value - mu) / sigma[:, None]) ** 2).sum(axis=1)
    assert d == pytest.approx(want, rel=1e-12)
    for k in range(3):
        w = np.eye(3)[k]
        assert predictive_p_value(d, w, 7) == pytest.approx(stats.chi2.sf(want[k], 7), rel=1e-9)
    w = np.array([1.0, 2.0, 1.0])
    assert predictive_p_value(d, w, 7) == pytest.approx(
        float(w @ stats.chi2.sf(want, 7) / w.sum()), rel=1e-9)
    assert predictive_p_value(d, w, 0) == 1.0


def test_the_alarm_levels_of_a_whole_mission_sum_to_at_most_alpha() -> None:
    n = np.arange(1, 200_001)
    levels = np.array([misfit_level(int(k)) for k in n])
    tail = MISFIT_ALPHA * (MISFIT_OFFSET + 1) / (n[-1] + MISFIT_OFFSET + 1)  # the rest, exactly
    assert float(levels.sum()) + tail == pytest.approx(MISFIT_ALPHA, rel=1e-9)
    assert misfit_level(0) == 0.0 and misfit_level(1) == pytest.approx(
        MISFIT_ALPHA * 11 / (11 * 12))
    assert misfit_level(5, alpha=0.1, offset=0) == pytest.approx(0.1 / 30)
    assert np.argmax(levels * n) + 1 >= MISFIT_OFFSET  # the largest shares where missions stop


def test_the_alarm_levels_hold_the_family_wise_rate_on_the_truths_chi_square_walk() -> None:
    # under the right model the standardized residuals at the truth are independent N(0, 1)
    # whatever points the inquiry chose, so their discrepancy is a chi-square random walk and a
    # rule's rate on it does not depend on the design or on when the mission stops
    walks, steps = 20_000, 200
    rng = np.random.default_rng(12)
    d = np.cumsum(rng.standard_normal((walks, steps)) ** 2, axis=1)
    n = np.arange(1, steps + 1)
    q = stats.chi2.sf(d, n[None, :])
    levels = np.array([misfit_level(int(k)) for k in n])
    rate = float(np.mean(np.any(q < levels[None, :], axis=1)))
    se = math.sqrt(MISFIT_ALPHA * (1 - MISFIT_ALPHA) / walks)
    assert rate < MISFIT_ALPHA - 4 * se  # Bonferroni: at most alpha; measured 0.011
    assert rate > 0.25 * float(np.mean(q[:, 0] < levels[0]))  # not vacuous: the first step's


def _random_readings(seed: int, levels: Levels, *, m: int = 12) -> tuple[Data, list[float]]:
    """``m`` readings of a circle drawn from the prior, half of them at points inside it (a
    design that sees both levels), the rest uniform on the field."""
    rng = np.random.default_rng([seed, 5])
    model = make_model("circle")
    theta = model.sample_prior(1, rng)[0]
    x0, y0, r = theta
    k = m // 2
    a, rho = rng.uniform(0, 2 * np.pi, k), r * np.sqrt(rng.uniform(0, 1, k))
    x = np.concatenate([x0 + rho * np.cos(a), rng.uniform(0, 20, m - k)])
    y = np.concatenate([y0 + rho * np.sin(a), rng.uniform(0, 30, m - k)])
    scene = simulated_scene("circle", theta, levels)
    v = scene.read(x, y, rng)
    return Data(x, y, v), list(theta)


def _p_value(data: Data, seed: int) -> float:
    model = make_model("circle")
    res = nested.run_nested(model, data, n_live=100, rng=np.random.default_rng([seed, 6]))
    theta, w = top_weight_points(res.theta, res.log_w, 2000)
    st = posterior_stats(model, theta, w)
    tol = parameter_tolerances(model, st.mean, 0.25)
    return check_model(model, data, theta, w, stats=st, tolerances=tol, final=False,
                       rng=np.random.default_rng(0), n_live=100).p_value


@pytest.mark.slow
def test_under_the_right_model_the_p_value_is_at_most_uniform_and_wrong_levels_are_found() -> None:
    """200 data sets of 12 readings: with the right model P(p < a) <= a within 3 standard
    errors (a posterior predictive p-value is conservative), with readings of levels 0.7/0.25
    judged as 1/0 the p-value is below 0.001 in at least 90 % of them."""
    n = 200
    right = np.array([_p_value(_random_readings(s, Levels())[0], s) for s in range(n)])
    for a in (0.01, 0.05, 0.2):
        se = math.sqrt(a * (1 - a) / n)
        assert np.mean(right < a) <= a + 3 * se, (a, np.mean(right < a))
    assert 0.3 < np.mean(right) < 0.7
    wrong = np.array([_p_value(_random_readings(s, Levels(0.7, 0.25, 0.1))[0], s)
                      for s in range(100)])
    assert np.mean(wrong < 1e-3) >= 0.9


def test_near_bounds_judges_settled_parameters_only_and_never_a_period() -> None:
    names = ["x0", "y0", "half", "angle"]
    low, high = np.array([0, 0, 1, 0.0]), np.array([20, 30, 13, 90.0])
    periods = np.array([np.nan, np.nan, np.nan, 90.0])
    tol = np.array([0.25, 0.25, 0.25, 3.0])
    mean = np.array([0.3, 29.0, 7.0, 0.5])
    sd = np.array([0.2, 0.2, 0.2, 0.5])
    flags = near_bounds(names, mean, sd, low, high, periods, tol)
    assert [(f.name, f.side) for f in flags] == [("x0", "low")]  # the angle at 0 is no bound
    assert flags[0].z == pytest.approx(1.5)
    mean[1] = 29.6
    assert ("y0", "high") in [(f.name, f.side) for f in near_bounds(names, mean, sd, low, high,
                                                                     periods, tol)]
    sd[0] = 0.6  # not settled (above 2 tolerances): not judged
    assert "x0" not in [f.name for f in near_bounds(names, mean, sd, low, high, periods, tol)]


def _mission(scene, **kw) -> tuple:
    rec = StepRecorder()
    out = io.StringIO()
    cfg = MissionConfig(seed=kw.pop("seed", 3), compare_models=("circle",), **kw)
    res = run_mission(cfg, SceneSource(scene, seed=cfg.seed), [rec, ProgressPrinter(out)])
    return res, rec.steps, out.getvalue()


def test_levels_the_ground_was_not_told_stop_the_mission_as_a_misfit_naming_the_options() -> None:
    scene = simulated_scene("circle", (12.0, 17.0, 5.0), Levels(0.7, 0.25, 0.1))
    res, steps, printed = _mission(scene)
    assert res.stop_reason == "model_misfit" and not res.converged
    assert res.n_measurements <= 6
    c = res.model_check
    assert c["misfit"] and not c["ok"] and c["p_value"] < c["level"]
    assert "--assume-levels" in c["advice"] and "--calibrate" in c["advice"]
    assert "MODEL MISFIT" in printed and "stop: model_misfit" in printed
    assert all(s.model_check["ok"] for s in steps[:-1]) and steps[-1].model_check == c
    report = io.StringIO()
    print_report(res, report)
    assert "model check: MODEL MISFIT" in report.getvalue()


def test_a_footprint_the_ground_ignores_is_a_misfit_pointing_at_the_footprint() -> None:
    scene = dataclasses.replace(simulated_scene("circle", (9.0, 14.0, 6.0)), psf_width=3.0)
    res, _, _ = _mission(scene, seed=5)
    assert res.stop_reason == "model_misfit"
    assert "--assume-psf" in res.model_check["advice"]


@pytest.mark.slow
def test_a_right_model_passes_its_check_and_reports_it() -> None:
    res, steps, _ = _mission(simulated_scene("circle", (12.0, 17.0, 4.0)))
    assert res.stop_reason == "converged"
    c = res.model_check
    assert c["ok"] and c["final"] and c["n"] == res.n_measurements and c["prior_boundary"] == []
    assert c["p_value"] >= c["level"] == pytest.approx(misfit_level(res.n_measurements))
    report = io.StringIO()
    print_report(res, report)
    assert "model check: ok" in report.getvalue()
    off = dataclasses.replace(MissionConfig(seed=3, compare_models=("circle",)), misfit_alpha=0)
    quiet = run_mission(off, SceneSource(simulated_scene("circle", (12.0, 17.0, 4.0)), seed=3))
    assert quiet.model_check["p_value"] == 1.0 and quiet.model_check["ok"]


@pytest.mark.slow
def test_a_centre_off_the_field_presses_the_paper_prior_and_a_wider_box_finds_it() -> None:
    """The goal: a circle whose centre is off the field ends ``prior_boundary`` (never
    ``converged``) under the paper's prior, naming a --prior box: the ground widened its box
    where the posterior pressed against it and found the truth beyond the given bound; under
    that box from the start it converges with the truth inside its 95 % intervals."""
    truth = (-1.6, 13.7, 7.0)
    scene = simulated_scene("circle", truth)
    res, _, printed = _mission(scene, seed=27)
    assert res.stop_reason == "prior_boundary" and not res.converged
    (flag,) = res.model_check["prior_boundary"]
    assert (flag["name"], flag["side"], flag["bound"], flag["kind"]) == ("x0", "low", 0.0,
                                                                         "outside")
    assert flag["beyond"] > 0.5 and res.model_check["widened"] == {"x0": [-10.0, 20.0]}
    assert "--prior x0=-10:20" in res.model_check["advice"] and "PRIOR BOUNDARY" in printed
    assert "widened to x0=-10:20" in printed
    # the estimate is the widened box's: the truth within 3 sd (one scene, so not the 95 %
    # interval, which a single mission misses one time in twenty)
    params = res.estimate["params"]
    for name, value in zip(("x0", "y0", "r"), truth, strict=True):
        assert abs(params[name]["mean"] - value) <= 3 * params[name]["sd"], (name, params[name])
    wide, _, _ = _mission(scene, seed=27, prior={"x0": (-10.0, 20.0)})
    assert wide.stop_reason == "converged" and wide.model_check["ok"]
    assert all(wide.interval_covers(truth).values())


def test_a_truth_just_inside_a_bound_is_not_pressed() -> None:
    """A raster of readings of a circle 0.2 cm inside the field's edge: the posterior lies
    near the bound but, the box widened, most of it stays inside."""
    model = make_model("circle")
    scene = simulated_scene("circle", (0.2, 15.0, 5.0))
    g = np.linspace(0.25, 9.75, 20)
    x, y = np.meshgrid(g, np.linspace(8.25, 21.75, 28))
    x, y = x.ravel(), y.ravel()
    data = Data(x, y, scene.read(x, y, np.random.default_rng(1)))
    res = nested.run_nested(model, data, n_live=200, rng=np.random.default_rng(2))
    w = np.exp(res.log_w - res.log_w.max())
    st = posterior_stats(model, res.theta, w)
    tol = np.full(3, 0.25)
    near = near_bounds(model.names, st.mean, st.sd, model.low, model.high, st.periods, tol)
    assert [f.name for f in near] == ["x0"]
    assert boundary_test(model, data, near, rng=np.random.default_rng(3), n_live=200) == []
    mean, sd = predictive_moments(model, data, res.theta, w)
    assert np.all(sd >= 0.1 - 1e-12) and np.mean(np.abs(data.value - mean) < 3 * sd) > 0.95


def test_the_prior_box_reaches_the_models_and_survives_the_config_json() -> None:
    cfg = MissionConfig(prior={"x0": (-10.0, 30.0), "half": (0.5, 2.0)}, model="square",
                        compare_models=("square", "circle"))
    sq, ci = cfg.make_model("square"), cfg.make_model("circle")
    assert (sq.params[0].low, sq.params[0].high, sq.params[2].low) == (-10.0, 30.0, 0.5)
    assert (ci.params[0].low, ci.params[2].low) == (-10.0, 1.0)  # no half: r keeps its range
    assert MissionConfig.from_dict(cfg.to_dict()) == cfg
    for bad, msg in (({"q": (1, 2)}, "no parameter 'q'"), ({"x0": (3, 1)}, "x0=3:1"),
                     ({"half": (0, 2)}, "must stay > 0")):
        with pytest.raises(ValueError, match=msg):
            MissionConfig(prior=bad, model="square")


def test_the_progress_line_shows_a_calibration_reading_as_such() -> None:
    from ground.mission.loop import Step

    out = io.StringIO()
    pp = ProgressPrinter(out)
    pp.on_start({"patches": [{"x_cm": 5.0, "y_cm": -10.0, "colour": "white"}]})
    z = np.zeros(3)
    step = Step(n=4, model="circle", names=["x0", "y0", "r"], units=["cm"] * 3, mean=z, sd=z,
                lo95=z, hi95=z, tolerances=z, models={}, hypotheses=np.zeros((0, 3)),
                candidates_x=z, candidates_y=z, entropy=z, information=z, n_coarse=0,
                chosen=(5.0, -10.0), chosen_information=0.3, stop=False, converged=False,
                stop_reason=None, scoring_source="", scoring_size=0, criterion="information",
                inference_s=0.1, inquiry_s=0.1, calibration=True,
                model_check={"n": 4, "p_value": 0.5, "ok": True})
    pp.on_step(step)
    from ground.mission.sources import Measurement

    pp.on_reading(5, Measurement(0.93, 5.0, -10.0, extras={"calibration": True,
                                                           "patch": "white"}))
    text = out.getvalue()
    assert "next calibration white patch ( 5.00, -10.00) 0.30 nats" in text
    assert "calibration reading on the white patch: 0.930" in text


@pytest.mark.slow  # two budget-spending nested runs per step
def test_an_inference_that_spends_its_call_budget_twice_neither_stops_nor_checks_the_mission(
        monkeypatch: pytest.MonkeyPatch) -> None:
    from ground.mission import loop
    from ground.science.sensor import SensorModel

    monkeypatch.setattr(loop, "SENSOR_MAX_CALLS", 500)  # a budget far too small
    scene = simulated_scene("circle", (12.0, 17.0, 5.0), Levels(), None, 1.5)
    res, steps, printed = _mission(scene, n_live=40, confirm_n_live=0, max_measurements=5,
                                   sensor=SensorModel.from_levels(Levels(), psf_fwhm=1.5))
    assert "spent its budget of 500 likelihood calls before converging: redone with 1000" \
        in printed
    unjudged = [s for s in steps if "incomplete" in s.model_check["advice"]]
    assert len(unjudged) >= 2 and all(s.model_check["level"] == 0.0 for s in unjudged)
    assert all(not s.stop and s.chosen is not None for s in unjudged if s.n < 5)  # went on
    assert res.n_measurements == 5  # to the cap, where the last posterior is still incomplete
    assert res.stop_reason == "inference_incomplete" and not res.converged
    c = res.model_check
    assert c["ok"] and not c["misfit"] and c["level"] == 0.0 and c["final"]
    assert "not to be trusted" in c["advice"]
    report = io.StringIO()
    print_report(res, report)
    assert "stop: inference_incomplete" in report.getvalue()
    assert "ran out of its likelihood-call budget twice" in report.getvalue()
