"""``ii bench measurements`` helpers: scene families, the fixed raster, bad options."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from ground.bench.measurements import (
    SceneResult,
    bench_scene,
    final_bits,
    fixed_raster,
    raster_points,
)
from ground.cli.bench import parse_range
from ground.mission.config import MissionConfig
from ground.mission.loop import run_mission
from ground.mission.sources import SceneSource
from ground.science.models import Data, Field, Levels
from ground.science.oracle import oracle

II = [sys.executable, "-m", "ground"]


def test_scene_size_family_keeps_the_prior_centre_and_draws_the_size() -> None:
    lv = Levels()
    sizes = [bench_scene("circle", s, lv, (1.0, 2.0)).shape.r for s in range(200)]
    assert 1.0 <= min(sizes) and max(sizes) <= 2.0
    assert np.std(sizes) == pytest.approx(1 / np.sqrt(12), rel=0.2)
    a = bench_scene("circle", 3, lv).shape
    b = bench_scene("circle", 3, lv, (1.0, 2.0)).shape
    assert (a.x0, a.y0) == (b.x0, b.y0)
    assert bench_scene("square", 3, lv, (2.0, 3.0)).shape.half <= 3.0


def test_parse_range_names_the_option() -> None:
    assert parse_range("1,2", "--scene-size") == (1.0, 2.0)
    for bad in ("2,1", "1", "a,b", "0,1", "1,inf"):
        with pytest.raises(ValueError, match="--scene-size"):
            parse_range(bad, "--scene-size")


def test_fixed_raster_is_the_finest_per_scene_spacing() -> None:
    rows = [SceneResult("raster", i, [], 0, True, {}, extra={"spacing_cm": s})
            for i, s in enumerate((2.0, 1.25, 1.5))]
    spacing, count = fixed_raster(rows, Field())
    assert spacing == 1.25
    assert count == len(raster_points(Field(), 1.25)[0]) == 16 * 24
    rows.append(SceneResult("raster", 3, [], 9600, False, {}, extra={"spacing_cm": 0.25}))
    assert fixed_raster(rows, Field()) is None


@pytest.mark.slow
def test_bench_cli_runs_a_small_family_and_refuses_bad_options() -> None:
    p = subprocess.run([*II, "bench", "measurements", "--scenes", "1", "--strategies", "ours",
                        "--scene-size", "6,8", "--quiet"], capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr
    assert "size in [6.0, 8.0] cm" in p.stdout and "\nours " in p.stdout
    p = subprocess.run([*II, "bench", "measurements", "--scene-size", "8,6"],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "--scene-size" in p.stderr


@pytest.mark.slow
def test_final_bits_is_the_log_volume_ratio_of_the_final_region() -> None:
    """``final_bits`` from the mission's own (nested-sampling) evidence agrees with the exact
    quadrature evidence within the sampler's error bar, and with log2(prior / region volume)
    where the region is known exactly: no reading yet (0 bits)."""
    cfg = MissionConfig(seed=4, compare_models=("circle",), max_measurements=60)
    scene = bench_scene("circle", 4, cfg.levels)
    res = run_mission(cfg, SceneSource(scene, seed=4))
    model = cfg.make_model()
    data = Data.empty()
    for m in res.measurements:
        data = data.append(*m.point, m.value)
    exact = oracle(model, data)
    want = (model.max_log_likelihood(data) - exact.log_z) / np.log(2)
    err = 3 * res.models["circle"]["log_evidence_err"] / np.log(2) + 0.01
    assert final_bits(res, cfg) == pytest.approx(want, abs=err)
    # Binary readings at sigma 0.1 carry about a bit each at best; a mission that hunts for its
    # circle (this one took 35 readings for 14.4 bits) carries less, never none.
    assert 0.25 * res.n_measurements < want < 1.4 * res.n_measurements
    start = dataclasses.replace(cfg, max_measurements=0)
    assert final_bits(run_mission(start, None), start) == pytest.approx(0.0, abs=1e-9)


def test_sensor_families_draw_their_truths_and_grounds_believe_what_they_say() -> None:
    from ground.bench.measurements import (
        WIDE_PRIOR,
        MeasurementsBenchConfig,
        family_scene,
        ground_config,
    )

    cfg = MeasurementsBenchConfig(family="levels", strategies=("calibrate",))
    for s in range(40):
        t = family_scene("levels", s).truth
        assert 0.5 <= t["d_white"] <= 0.9 and 0.05 <= t["d_black"] <= 0.4
        assert 0.03 <= t["sigma"] <= 0.12 and 0.3 <= t["psf_fwhm"] <= 2.5 and t["r"] >= 2
        fp = family_scene("footprint", s)
        assert 1.0 <= fp.truth["psf_fwhm"] <= 2.5 and fp.scene.psf_width == fp.truth["psf_fwhm"]
        off = family_scene("offfield", s).truth
        inside = (0 <= off["x0"] <= 20) and (0 <= off["y0"] <= 30)
        assert not inside and all(lo < off[k] < hi for k, (lo, hi) in WIDE_PRIOR.items())
    fs = family_scene("footprint", 3)
    known = ground_config("footprint", "known", fs, 3, cfg).sensor
    assert known.psf_fwhm.value == fs.truth["psf_fwhm"] and not known.inferred
    assert ground_config("footprint", "inferred", fs, 3, cfg).sensor.inferred == ("psf_fwhm",)
    point = ground_config("footprint", "point", fs, 3, cfg)
    assert point.sensor.is_point_known and len(point.patches) == 2
    assert ground_config("levels", "calibrate", fs, 3, cfg).sensor.inferred == (
        "d_white", "d_black", "sigma", "psf_fwhm")
    assert ground_config("offfield", "wide", fs, 3, cfg).prior == WIDE_PRIOR
    cal = MeasurementsBenchConfig(family="calibrate", strategies=("calibrate",))
    assert ground_config("calibrate", "calibrate", fs, 3,
                         cal).inquiry.sensor_criterion == "information"
    assert ground_config("calibrate", "calibrate-var", fs, 3,
                         cal).inquiry.sensor_criterion == "hybrid"
    assert ground_config("calibrate", "calibrate-first", fs, 3, cal).inquiry.calibrate_first
    assert not ground_config("calibrate", "calibrate", fs, 3, cal).inquiry.calibrate_first
    with pytest.raises(ValueError, match="grounds of levels"):
        MeasurementsBenchConfig(family="levels", strategies=("ours",))


@pytest.mark.slow
def test_bench_cli_runs_a_sensor_family_beside_the_point_ground(tmp_path: Path) -> None:
    import json

    from ground.science.check import misfit_level

    out = tmp_path / "m.json"
    p = subprocess.run([*II, "bench", "measurements", "--family", "misfit-levels", "--scenes",
                        "2", "--strategies", "point", "--quiet", "--json", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert "misfit-levels scenes" in p.stdout and "model_misfit=1.00" in p.stdout
    for scene in json.loads(out.read_text())["scenes"]["point"]:
        checks = scene["extra"]["checks"]  # every step's [n, p, level]: the last one alarmed
        assert [int(c[0]) for c in checks] == list(range(scene["n"] + 1))
        assert all(c[2] == pytest.approx(misfit_level(int(c[0]))) for c in checks)
        assert checks[-1][1] < checks[-1][2] and all(c[1] >= c[2] for c in checks[:-1])
    p = subprocess.run([*II, "bench", "measurements", "--family", "levels", "--strategies",
                        "ours"], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "--strategies" in p.stderr


def test_the_calibrate_goals_say_the_measured_figures_and_whether_each_is_met() -> None:
    from ground.bench.measurements import SceneResult, calibrate_goals

    def row(ground: str, n: int, ok: bool, step: float, cpu: float) -> SceneResult:
        covered = {k: ok for k in ("x0", "y0", "r", "d_white", "d_black", "sigma")}
        return SceneResult(ground, 0, [1.0, 2.0, 3.0], n, True, covered, [step] * (n + 1),
                           {"stop_reason": "converged", "calibration_readings": 1,
                            "cpu_s": cpu * (n + 1), "steps": n + 1,
                            "step_cpu_s": [cpu / 4] * (n + 1)})

    cal = [row("calibrate", n, True, 0.5, 2.0) for n in (18, 22, 30)]
    paper = [row("paper", 16, True, 0.25, 0.5)]
    lines = calibrate_goals(cal, paper)
    assert lines[0].startswith("goal median readings <= 20: 22.0 (range 18-30) NOT met")
    assert "converged >= 0.95: 1.00 met" in lines[1]
    assert "within 2 sd in >= 0.90 of the scenes: worst 1.00 (x0) met" in lines[2]
    # the goal is on the steps' CPU median (0.5 s here; paper's 0.125 s: ratio 4), the mean
    # CPU per step and the wall median beside it
    assert lines[3].startswith("goal median CPU s/step <= 0.3 at 15-25 readings: 0.500 NOT met")
    assert "median CPU 0.125 s/step, ratio 4.00" in lines[3]
    assert "median wall s/step 0.500" in lines[3] and "ratio 2.00" in lines[3]
    fast = [row("calibrate", n, True, 0.5, 1.0) for n in (18, 22, 30)]
    assert "0.250 met" in calibrate_goals(fast, paper)[3]
    cal[0].covered["d_black"] = False
    line = calibrate_goals(cal, None)[2]
    assert "worst 0.67 (d_black) NOT met" in line and "all five at once 0.67" in line
    cal = [row("calibrate", 18, True, 0.5, 2.0) for _ in range(10)]
    cal[0].covered["d_black"] = cal[1].covered["x0"] = False  # each 0.90, all five 0.80
    line = calibrate_goals(cal, None)[2]
    assert "worst 0.90 (x0) met" in line and "all five at once 0.80" in line


def test_a_sensor_family_draws_squares_with_the_circles_centres_and_sensors() -> None:
    from ground.bench.measurements import (
        SQUARE_HALF,
        MeasurementsBenchConfig,
        _wrapped,
        family_scene,
        ground_config,
    )

    for s in range(40):
        c, q = family_scene("footprint", s), family_scene("footprint", s, "square")
        assert q.scene.describe()["shape"] == "square"
        assert list(q.truth)[:4] == ["x0", "y0", "half", "angle"]
        assert SQUARE_HALF[0] <= q.truth["half"] <= SQUARE_HALF[1]
        assert 0 <= q.truth["angle"] < 90 and q.scene.psf_width == q.truth["psf_fwhm"]
        assert (q.truth["x0"], q.truth["y0"], q.truth["psf_fwhm"]) == (
            c.truth["x0"], c.truth["y0"], c.truth["psf_fwhm"])
    cfg = MeasurementsBenchConfig(family="footprint", model="square", strategies=("known",))
    mc = ground_config("footprint", "known", q, 3, cfg)
    assert mc.model == "square" and mc.make_model().names == ["x0", "y0", "half", "angle"]
    assert _wrapped(89.0 - 1.0, 90.0) == pytest.approx(-2.0) and _wrapped(3.0, None) == 3.0
    with pytest.raises(ValueError, match="circles or squares"):
        family_scene("footprint", 0, "triangle")


@pytest.mark.slow
def test_a_calibrate_scene_keeps_a_trace_of_every_steps_sds_and_where_its_reading_went() -> None:
    from ground.bench.measurements import MeasurementsBenchConfig, family_scene, run_ground

    config = MeasurementsBenchConfig(family="calibrate", scenes=1, strategies=("calibrate",),
                                     max_measurements=6, n_live=200)
    fs = family_scene("calibrate", 7)
    res = run_ground("calibrate", "calibrate", fs, 0, 7, config)
    trace = res.extra["trace"]
    assert [row["n"] for row in trace] == list(range(res.n + 1))
    names = ["x0", "y0", "r", "d_white", "d_black", "sigma", "psf_fwhm"]
    assert all(list(row["sd"]) == names for row in trace)
    # the sds fall from the prior's (r: width 14 cm, sd ~4) as the readings come in
    assert trace[0]["sd"]["r"] > 2.0 and trace[-1]["sd"]["r"] < trace[0]["sd"]["r"]
    assert [row["next"] for row in trace[:-1]].count("patch") == \
        res.extra["calibration_readings"]
    assert trace[-1]["next"] is None and trace[-1]["information"] is None
    assert all(row["information"] > 0 for row in trace[:-1])
