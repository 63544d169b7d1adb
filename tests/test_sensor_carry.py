"""A calibration carried from an earlier mission of the same sensor (``--sensor-from``):
:meth:`SensorModel.carried`, :func:`ground.mission.summary.sensor_calibration` and the CLI."""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import pytest

from ground.mission.summary import read_summary, sensor_calibration
from ground.records import D_BLACK_PRIOR, PSF_FWHM_PRIOR, SENSOR_CARRY_SD, SIGMA_PRIOR
from ground.science.check import CALIBRATION_ODDS, BoundaryFlag, calibration_odds
from ground.science.sensor import Inferred, Known, SensorModel

REPO = Path(__file__).resolve().parent.parent

EARLIER = {"x0": {"mean": 10.0, "sd": 0.2}, "d_white": {"mean": 0.7, "sd": 0.02},
           "d_black": {"mean": 0.0, "sd": 0.05}, "sigma": {"mean": 0.05, "sd": 0.01},
           "psf_fwhm": {"mean": 1.2, "sd": 0.5}}


def test_a_carried_calibration_is_the_earlier_posterior_within_k_sds_of_its_mean() -> None:
    s = SensorModel.calibrating().carried(EARLIER)
    k = SENSOR_CARRY_SD
    assert s.d_white == Inferred(0.7 - k * 0.02, 0.7 + k * 0.02)
    assert s.d_black == Inferred(max(D_BLACK_PRIOR[0], -k * 0.05), k * 0.05)
    assert s.sigma == Inferred(max(SIGMA_PRIOR[0], 0.05 - k * 0.01), 0.05 + k * 0.01)
    assert s.psf_fwhm == Inferred(max(PSF_FWHM_PRIOR[0], 1.2 - k * 0.5), 1.2 + k * 0.5)
    wide = SensorModel.calibrating().carried(EARLIER, k_sd=5.0)  # clipped to the broad ranges
    assert wide.d_black.low == D_BLACK_PRIOR[0] and wide.psf_fwhm.low == PSF_FWHM_PRIOR[0]
    assert wide.sigma.low == SIGMA_PRIOR[0]
    assert s.inferred == ("d_white", "d_black", "sigma", "psf_fwhm")
    # what is known stays known, and what the earlier mission did not infer stays as it was
    told = SensorModel(Inferred(0.3, 1.2), Known(0.1), Inferred(0.01, 0.3), Known(0.0))
    t = told.carried({"d_white": EARLIER["d_white"]})
    assert t.d_black == Known(0.1) and t.psf_fwhm == Known(0.0)
    assert t.sigma == Inferred(0.01, 0.3)
    assert math.isclose(t.d_white.width, 2 * SENSOR_CARRY_SD * 0.02)
    one = SensorModel.calibrating().carried(EARLIER, k_sd=1.0).d_white
    assert math.isclose(one.low, 0.68) and math.isclose(one.high, 0.72)


@pytest.mark.parametrize(("posterior", "message"), [
    ({"d_white": {"mean": 2.0, "sd": 0.01}}, "carried d_white = 2 .* misses its prior range"),
    ({"sigma": {"mean": 0.05, "sd": 0.0}}, "carried sigma's sd must be > 0"),
    ({"d_black": {"mean": float("nan"), "sd": 0.1}}, "carried d_black's mean must be a finite"),
    ({"d_black": {"sd": 0.1}}, "carried d_black's mean must be a finite number, got None"),
    ({"psf_fwhm": 1.0}, "carried psf_fwhm must be a map with mean and sd"),
])
def test_a_carried_calibration_that_cannot_be_read_is_refused_naming_the_parameter(
        posterior: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        SensorModel.calibrating().carried(posterior)


def test_the_calibration_check_weighs_the_posterior_beyond_a_bound_against_the_prior() -> None:
    """A footprint the readings hardly inform spreads over its widened range by volume alone
    (the false alarm this guards against: 0.53 of the posterior beyond a bound that holds 0.52
    of the widened prior); levels read far outside the calibration are beyond by any odds."""
    psf = BoundaryFlag("psf_fwhm", "high", 1.8, 1.8, 1.25, 0.3)
    assert calibration_odds(0.53, psf, 0.2, 3.5) == pytest.approx(
        (0.53 / 0.47) / ((1.7 / 3.3) / (1.6 / 3.3)))
    assert calibration_odds(0.53, psf, 0.2, 3.5) < 2
    white = BoundaryFlag("d_white", "low", 0.72, 0.5, 0.725, 0.01)
    assert calibration_odds(1.0, white, 0.3, 0.88) == math.inf
    assert calibration_odds(0.99, white, 0.3, 0.88) > CALIBRATION_ODDS
    assert calibration_odds(0.7, white, 0.3, 0.88) < CALIBRATION_ODDS  # 0.72 of the prior


def _summary(params: dict, *, ok: bool = True) -> dict:
    check = {"statistic": 3.0, "p_value": 0.5 if ok else 1e-6, "level": 0.001, "n": 3,
             "misfit": not ok, "prior_boundary": [], "ok": ok, "advice": ""}
    return {"version": 2, "scene": None, "converged": ok,
            "stop_reason": "converged" if ok else "model_misfit", "n_measurements": 0,
            "estimate": {"model": "circle",
                         "params": {k: {**v, "lo95": 0.0, "hi95": 1.0, "unit": "cm",
                                        "tolerance": 1.0, "settled": True}
                                    for k, v in params.items()}},
            "models": {"circle": {"log_evidence": 0.0, "log_evidence_err": 0.1}},
            "measurements": [], "timing": {"wall_s": 1.0, "inference_s_median": 0.1,
                                            "inquiry_s_median": 0.1},
            "seed": 0, "model_check": check}


def test_a_summary_that_holds_no_calibration_carries_nothing() -> None:
    assert sensor_calibration(_summary(EARLIER)) == {
        k: v for k, v in EARLIER.items() if k != "x0"}
    with pytest.raises(ValueError, match="no inferred sensor parameter .* told its sensor"):
        sensor_calibration(_summary({"x0": EARLIER["x0"]}))
    with pytest.raises(ValueError, match="ended model_misfit with a failed model check"):
        sensor_calibration(_summary(EARLIER, ok=False))


def _ii(*argv: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ground", *argv], cwd=cwd,
                          capture_output=True, text=True, timeout=300,
                          env={"PYTHONPATH": str(REPO), "PATH": "/usr/bin:/bin"})


@pytest.mark.parametrize(("params", "ok", "expected"), [
    ({"x0": EARLIER["x0"]}, True, "no inferred sensor parameter"),
    (EARLIER, False, "ended model_misfit with a failed model check"),
    ({"d_white": {"mean": 5.0, "sd": 0.01}}, True, "carried d_white = 5 .* misses"),
])
def test_the_cli_refuses_a_summary_with_no_calibration_to_carry_in_one_line(
        tmp_path: Path, params: dict, ok: bool, expected: str) -> None:
    (tmp_path / "s.json").write_text(json.dumps(_summary(params, ok=ok)))
    p = _ii("mission", "--inproc", "--no-log", "--sensor-from", "s.json", cwd=tmp_path)
    lines = p.stderr.strip().splitlines()
    assert p.returncode == 2 and len(lines) == 1, p.stderr
    assert lines[0].startswith("ii mission: --sensor-from s.json: ")
    assert re.search(expected, lines[0]), lines[0]
    assert sorted(x.name for x in tmp_path.iterdir()) == ["s.json"]


@pytest.mark.slow
def test_a_mission_carries_an_earlier_calibration_checks_it_first_and_stops_if_the_sensor_left_it(
        tmp_path: Path) -> None:
    """The earlier mission's calibration (a summary) is carried: the next mission reads both
    patches first, infers the levels within the carried range, converges and covers the
    truth; a sensor whose white has since dimmed from 0.8 to 0.45 is caught at those patch
    readings: the mission ends there (``model_misfit``, or ``prior_boundary`` of kind
    ``calibration``) saying that the sensor changed and what to do."""
    earlier = {"d_white": {"mean": 0.8, "sd": 0.02}, "d_black": {"mean": 0.1, "sd": 0.02},
               "sigma": {"mean": 0.05, "sd": 0.01}, "psf_fwhm": {"mean": 1.0, "sd": 0.2}}
    (tmp_path / "a.json").write_text(json.dumps(_summary(earlier)))
    common = ["mission", "--inproc", "--no-log", "--tolerance", "0.5", "--confirm-n-live", "0",
              "--sensor-from", "a.json", "--noise", "0.05", "--psf", "1",
              "--scene", "circle:7,19,4"]
    same = _ii(*common, "--levels", "0.8,0.1", "--summary", "b.json", cwd=tmp_path)
    assert same.returncode == 0, same.stderr
    k = SENSOR_CARRY_SD
    assert same.stdout.splitlines()[0] == (
        f"sensor: calibration carried from a.json: d_white {0.8 - k * 0.02:.3g}.."
        f"{0.8 + k * 0.02:.3g}, d_black {0.1 - k * 0.02:.3g}..{0.1 + k * 0.02:.3g}, "
        f"sigma {0.05 - k * 0.01:.3g}..{0.05 + k * 0.01:.3g}, psf_fwhm {1 - k * 0.2:.3g}.."
        f"{1 + k * 0.2:.3g}")
    b = read_summary(tmp_path / "b.json")
    assert b["converged"] and b["model_check"]["ok"], b["stop_reason"]
    assert [m.get("calibration", False) for m in b["measurements"][:3]] == [True, True, False]
    for name, truth in (("d_white", 0.8), ("d_black", 0.1), ("x0", 7.0), ("y0", 19.0),
                        ("r", 4.0)):
        p = b["estimate"]["params"][name]
        assert abs(p["mean"] - truth) <= 3 * p["sd"], (name, p)
    assert 0.8 - k * 0.02 <= b["estimate"]["params"]["d_white"]["lo95"]
    changed = _ii(*common, "--levels", "0.45,0.1", "--summary", "c.json", cwd=tmp_path)
    assert changed.returncode == 0, changed.stderr
    c = read_summary(tmp_path / "c.json")
    assert c["stop_reason"] in ("model_misfit", "prior_boundary") and not c["converged"]
    assert c["n_measurements"] <= 2 and not c["model_check"]["ok"]
    if c["stop_reason"] == "prior_boundary":
        flags = c["model_check"]["prior_boundary"]
        assert {f.get("kind") for f in flags} == {"calibration"}, flags
    assert "the sensor changed since that calibration" in c["model_check"]["advice"]
    assert "calibrate it again (--calibrate, without --sensor-from)" in changed.stdout
