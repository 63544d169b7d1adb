"""The mission loop: contract (observers, resume, determinism), statistics, summary, CLI."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import binom

from ground.mission.config import MissionConfig
from ground.mission.loop import (
    PURPOSE_CONFIRM,
    PURPOSE_INFER,
    Step,
    StepRecorder,
    run_mission,
    step_rng,
)
from ground.mission.sources import Measurement, SceneSource, prior_scene, simulated_scene
from ground.mission.summary import (
    SUMMARY_VERSION,
    build_summary,
    read_summary,
    validate_summary,
    write_summary,
)
from ground.science import nested
from ground.science.inquiry import posterior_stats
from ground.science.models import Data, Levels

II = [sys.executable, "-m", "ground"]


class Recorder:
    """Observer keeping every call in order."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, object]] = []

    def on_start(self, cfg: dict) -> None:
        self.calls.append(("start", cfg))

    def on_step(self, step: Step) -> None:
        self.calls.append(("step", step))

    def on_reading(self, n: int, m: Measurement) -> None:
        self.calls.append(("reading", (n, m)))

    def on_finish(self, result: object) -> None:
        self.calls.append(("finish", result))


class Refusing:
    """A source that must not be asked (the prior readings should suffice)."""

    def measure(self, x_cm: float, y_cm: float) -> Measurement:
        raise AssertionError(f"asked for a reading at ({x_cm}, {y_cm})")


class Sloppy:
    """A source whose arm misses the requested point by a fixed offset (cm)."""

    def __init__(self, scene, seed: int) -> None:
        self.inner = SceneSource(scene, seed)

    def measure(self, x_cm: float, y_cm: float) -> Measurement:
        x, y = min(x_cm + 0.05, 20.0), y_cm
        m = self.inner.measure(x, y)
        return Measurement(value=m.value, x=x, y=y, extras={"arm": "sloppy"})


SCENE = simulated_scene("circle", (12.0, 17.0, 4.0))
CFG = MissionConfig(seed=5, max_measurements=60, compare_models=("circle", "square"))


@pytest.fixture(scope="module")
def base_run():
    rec = Recorder()
    res = run_mission(CFG, SceneSource(SCENE, seed=5), [rec])
    return res, rec


@pytest.mark.slow
def test_observers_see_the_whole_mission(base_run) -> None:
    res, rec = base_run
    kinds = [k for k, _ in rec.calls]
    assert kinds[0] == "start" and kinds[-1] == "finish"
    cfg = rec.calls[0][1]
    assert cfg["seed"] == 5 and cfg["model"] == "circle"
    json.dumps(cfg)  # plain data
    steps = [v for k, v in rec.calls if k == "step"]
    readings = [v for k, v in rec.calls if k == "reading"]
    assert [s.n for s in steps] == list(range(res.n_measurements + 1))
    assert [n for n, _ in readings] == list(range(1, res.n_measurements + 1))
    # each step is followed by the reading at the point it chose
    for s, (_, m) in zip(steps, readings, strict=False):
        assert (m.requested_x, m.requested_y) == s.chosen
        assert s.hypotheses.shape == (150, 3)
        assert len(s.candidates_x) == len(s.entropy) >= s.n_coarse > 0
    last = steps[-1]
    assert last.stop and last.chosen is None and last.stop_reason == res.stop_reason
    assert set(last.models) == {"circle", "square"}
    assert set(res.models) == {"circle", "square"}
    assert res.converged and res.stop_reason == "converged"
    assert res.n_measurements < 40


def _stats(model, data: Data, n_live: int, rng: np.random.Generator):
    r = nested.run_nested(model, data, n_live=n_live, rng=rng)
    return posterior_stats(model, r.theta, np.exp(r.log_w - r.log_w.max()))


def test_the_finer_run_decides_near_the_tolerance(base_run) -> None:
    """Within ``confirm_margin`` of the tolerances the finer run replaces the first one (here a
    huge margin makes every step near); a step stopped by ``max_measurements`` keeps the first
    run.  Replayed from the base run's readings and recomputed independently."""
    res, _ = base_run
    cfg = dataclasses.replace(CFG, confirm_margin=1e6, max_measurements=4)
    rec = StepRecorder()
    run_mission(cfg, Refusing(), [rec], prior_readings=res.measurements[:4])
    model = cfg.make_model()
    for n, n_live, purpose in ((2, cfg.confirm_n_live, PURPOSE_CONFIRM),
                               (4, cfg.n_live, PURPOSE_INFER)):
        data = Data.empty()
        for m in res.measurements[:n]:
            data = data.append(*m.point, m.value)
        st = _stats(model, data, n_live, step_rng(cfg.seed, n, purpose))
        assert list(rec.steps[n].sd) == pytest.approx(list(st.sd), abs=1e-12), n
    assert rec.steps[4].stop_reason == "max_measurements"
    with pytest.raises(ValueError, match="confirm_margin"):
        MissionConfig(confirm_margin=0.9)
    with pytest.raises(ValueError, match="decide_models"):
        MissionConfig(decide_models=-1.0)


def test_the_reported_posterior_is_the_confirming_run(base_run) -> None:
    """A stop found with ``n_live`` points is redone with ``confirm_n_live`` on the same readings
    (its own random stream); the reported estimate and evidence are that finer run's, recomputed
    here independently."""
    res, _ = base_run
    assert res.converged and res.config["confirm_n_live"] == 4 * res.config["n_live"]
    model = CFG.make_model()
    data = Data.empty()
    for m in res.measurements:
        data = data.append(*m.point, m.value)
    n = res.n_measurements
    fine = nested.run_nested(model, data, n_live=CFG.confirm_n_live,
                             rng=step_rng(CFG.seed, n, PURPOSE_CONFIRM))
    st = posterior_stats(model, fine.theta, np.exp(fine.log_w - fine.log_w.max()))
    est = res.estimate["params"]
    assert [est[k]["mean"] for k in model.names] == pytest.approx(list(st.mean), abs=1e-12)
    assert [est[k]["sd"] for k in model.names] == pytest.approx(list(st.sd), abs=1e-12)
    assert res.models["circle"]["log_evidence"] == pytest.approx(fine.log_z, abs=1e-12)
    assert all(v["settled"] for v in est.values())


@pytest.mark.slow
def test_resume_from_prior_readings_reaches_the_same_decisions(base_run) -> None:
    res, rec = base_run
    k = res.n_measurements // 2
    prior = [dataclasses.asdict(m) | {"n": i + 1} for i, m in enumerate(res.measurements[:k])]
    rec2 = Recorder()
    sensor = SceneSource(SCENE, seed=5)
    sensor.sensor.index = k  # the edge continues its noise sequence
    res2 = run_mission(CFG, sensor, [rec2], prior_readings=prior)
    assert res2.resume_divergences == []
    assert [m.point for m in res2.measurements] == [m.point for m in res.measurements]
    assert res2.n_measurements == res.n_measurements
    assert res2.estimate == res.estimate
    steps1 = [v for kk, v in rec.calls if kk == "step"]
    steps2 = [v for kk, v in rec2.calls if kk == "step"]
    for a, b in zip(steps1, steps2, strict=True):
        assert a.chosen == b.chosen
        np.testing.assert_array_equal(a.hypotheses, b.hypotheses)
        np.testing.assert_array_equal(a.entropy, b.entropy)
    # all readings known: the loop never asks the source
    full = [dataclasses.asdict(m) for m in res.measurements]
    res3 = run_mission(CFG, Refusing(), prior_readings=full)
    assert res3.n_measurements == res.n_measurements and res3.converged


@pytest.mark.slow
def test_loop_uses_where_the_reading_was_taken() -> None:
    cfg = MissionConfig(seed=2, max_measurements=40, compare_models=("circle",))
    res = run_mission(cfg, Sloppy(SCENE, 2))
    for m in res.measurements:
        assert m.x == pytest.approx(min(m.requested_x + 0.05, 20.0))
        assert m.extras == {"arm": "sloppy"}
    assert res.converged


def test_mission_stays_in_the_arm_workspace() -> None:
    """A workspace smaller than the field: no reading is ever requested outside it."""
    reach = lambda x, y: np.hypot(np.asarray(x) - 20.0, np.asarray(y)) <= 25.0  # noqa: E731
    cfg = MissionConfig(seed=4, max_measurements=12, compare_models=("circle",),
                        reachable=reach, reachable_name="disc r=25 cm around (20, 0)")
    rec = StepRecorder()
    res = run_mission(cfg, SceneSource(SCENE, 4), [rec])
    pts = np.array([(m.requested_x, m.requested_y) for m in res.measurements])
    assert np.all(reach(pts[:, 0], pts[:, 1]))
    for s in rec.steps:
        if len(s.candidates_x):
            assert np.all(reach(s.candidates_x, s.candidates_y))
    assert res.config["reachable"] == "disc r=25 cm around (20, 0)"


def test_max_measurements_and_bad_input() -> None:
    res = run_mission(dataclasses.replace(CFG, max_measurements=3), SceneSource(SCENE, 1))
    assert res.n_measurements == 3 and not res.converged
    assert res.stop_reason == "max_measurements"
    s = build_summary(res, SCENE)
    validate_summary(s)
    assert s["stop_reason"] == "max_measurements" and not s["converged"]
    with pytest.raises(ValueError, match="seed"):
        MissionConfig(seed=-1)
    with pytest.raises(ValueError, match="tolerance_cm"):
        MissionConfig(tolerance_cm=0)
    with pytest.raises(ValueError, match="unknown model"):
        MissionConfig(model="triangle")
    with pytest.raises(ValueError, match="value"):
        Measurement(value=float("nan"))
    with pytest.raises(ValueError, match="value is missing"):
        run_mission(CFG, Refusing(), prior_readings=[{"x": 1.0, "y": 2.0}])


def test_summary_contract(base_run, tmp_path: Path) -> None:
    res, _ = base_run
    s = build_summary(res, SCENE)
    for key in ("version", "scene", "converged", "stop_reason", "n_measurements", "estimate",
                "models", "measurements", "timing"):
        assert key in s
    assert s["version"] == SUMMARY_VERSION
    assert s["scene"]["model"] == "circle"
    assert s["scene"]["params"] == {"x0": 12.0, "y0": 17.0, "r": 4.0}
    assert s["estimate"]["model"] == "circle"
    assert set(s["estimate"]["params"]) == {"x0", "y0", "r"}
    for p in s["estimate"]["params"].values():
        assert {"mean", "sd", "tolerance", "settled"} <= set(p)
        assert p["settled"] == (p["sd"] < p["tolerance"])
    for m in s["models"].values():
        assert {"log_evidence", "log_evidence_err"} == set(m)
    assert len(s["measurements"]) == s["n_measurements"] == res.n_measurements
    assert set(s["measurements"][0]) == {"x", "y", "value"}
    assert {"wall_s", "inference_s_median", "inquiry_s_median"} <= set(s["timing"])
    path = write_summary(tmp_path / "out" / "s.json", s)
    assert read_summary(path) == json.loads(json.dumps(s))
    bad = dict(s)
    del bad["models"]
    with pytest.raises(ValueError, match="models"):
        validate_summary(bad)
    with pytest.raises(ValueError, match="stop_reason"):
        validate_summary({**s, "stop_reason": "tired"})


@pytest.mark.slow
def test_missions_converge_and_intervals_cover_at_the_expected_rate() -> None:
    """Scenes drawn from the prior (so the posterior is calibrated on average): most missions
    converge within the cap, and the truth lies inside the 95% interval of each parameter about
    95% of the time (binomial lower bound at the 0.1% level over all scene x parameter pairs)."""
    n_scenes = 16
    covered, total, converged, readings = 0, 0, 0, []
    for i in range(n_scenes):
        seed = 1000 + i
        scene = prior_scene("circle", seed)
        cfg = MissionConfig(seed=seed, max_measurements=70, compare_models=("circle",))
        res = run_mission(cfg, SceneSource(scene, seed))
        cov = res.interval_covers(scene.shape.params)
        covered += sum(cov.values())
        total += len(cov)
        converged += res.converged
        readings.append(res.n_measurements)
    lo = binom.ppf(0.001, total, 0.95)
    assert covered >= lo, (covered, total, readings)
    # r < 1.5 cm circles may need more than the cap to be found at all (p = 0.036 each)
    assert converged >= n_scenes - 2, readings
    assert np.median(readings) <= 20, readings


@pytest.mark.slow
def test_square_mission_and_other_levels() -> None:
    """A square scene fitted with the square model, NXT-like levels (white darker).  The
    readings that settle the square's parameters fit a circle as well (measured: circle ahead
    by 0.7 nats); with ``decide_models`` the mission goes on with readings chosen to tell the
    two apart until the square leads by 3 nats."""
    lv = Levels(d_white=30.0, d_black=60.0, sigma=2.0)
    scene = simulated_scene("square", (9.0, 14.0, 4.0, 25.0), lv)
    cfg = MissionConfig(model="square", levels=lv, seed=3, max_measurements=80,
                        decide_models=3.0)
    rec = StepRecorder()
    res = run_mission(cfg, SceneSource(scene, 3), [rec])
    assert res.converged and res.stop_reason == "converged", res.n_measurements
    cov = res.interval_covers(scene.shape.params)
    assert sum(cov.values()) >= 3, res.estimate
    z = {k: v["log_evidence"] for k, v in res.models.items()}
    assert z["square"] - z["circle"] >= 3.0, z
    asked = [s for s in rec.steps if s.criterion == "discriminate"]
    assert asked and all(s.converged and not s.stop for s in asked)
    assert rec.steps[-1].stop and rec.steps[-1].converged


@pytest.mark.slow
def test_square_with_one_corner_on_the_field_stops_and_says_what_is_unknown() -> None:
    """A square (centre 19, 29; half 8; angle 0) shows only its corner at (11, 21): the two
    edges through it fix the angle and that corner, but not the size.  With the centre in the
    field (the prior), half is only known to lie in [4.5, 9] (right edge x0 + half >= 20 with
    x0 = 11 + half <= 20).  The mission must stop as uninformative, not run to its cap, keep the
    angle settled, report half as not settled, and its 95% interval must span that range."""
    scene = simulated_scene("square", (19.0, 29.0, 8.0, 0.0))
    cfg = MissionConfig(model="square", seed=5, max_measurements=80, compare_models=("square",))
    res = run_mission(cfg, SceneSource(scene, 5))
    assert res.stop_reason == "uninformative" and not res.converged, res.n_measurements
    p = res.estimate["params"]
    assert p["angle"]["settled"] and not p["half"]["settled"]
    assert p["half"]["lo95"] < 5.0 and p["half"]["hi95"] > 8.5, p["half"]
    assert 4.3 < p["half"]["mean"] < 7.2
    assert all(res.interval_covers(scene.shape.params).values()), p


def _run_cli(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([*II, *args], cwd=cwd, capture_output=True, text=True, timeout=300)


@pytest.mark.slow
def test_cli_end_to_end(tmp_path: Path) -> None:
    out = tmp_path / "run"
    p = _run_cli("mission", "--inproc", "--scene", "circle:8,20,5", "--seed", "4",
                 "--summary", str(out / "summary.json"), "--plot", str(out / "fig"),
                 cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    assert "readings]" in p.stderr  # progress lines
    assert "converged" in p.stdout
    s = read_summary(out / "summary.json")
    assert s["converged"] and s["scene"]["params"] == {"x0": 8.0, "y0": 20.0, "r": 5.0}
    pngs = sorted((out / "fig").glob("*.png"))
    names = {q.name for q in pngs}
    assert "convergence.png" in names and any(n.startswith("figure2_step") for n in names)
    for q in pngs:
        assert q.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and q.stat().st_size > 10_000
    # a random scene from the square prior, square model, chosen figure steps
    p = _run_cli("mission", "--inproc", "--model", "square", "--seed", "2",
                 "--max-measurements", "12",
                 "--noise", "0.2", "--levels", "0.8,0.1", "--plot", str(out / "sq"),
                 "--plot-steps", "1,5", "--quiet", "--summary", str(out / "sq.json"),
                 cwd=tmp_path)
    assert p.returncode == 0, p.stderr
    s = read_summary(out / "sq.json")
    assert s["scene"]["model"] == "square" and s["estimate"]["model"] == "square"
    assert s["n_measurements"] <= 12
    assert {q.name for q in (out / "sq").glob("*.png")} == {
        "figure2_step001.png", "figure2_step005.png", "convergence.png"}


@pytest.mark.slow
def test_cli_rejects_bad_options(tmp_path: Path) -> None:
    p = _run_cli("mission", "--inproc", "--scene", "triangle:1,2", cwd=tmp_path)
    assert p.returncode == 2 and "--scene" in p.stderr
    p = _run_cli("mission", "--inproc", "--levels", "1", cwd=tmp_path)
    assert p.returncode == 2 and "--levels" in p.stderr
    p = _run_cli("mission", "--inproc", "--noise", "-1", "--max-measurements", "1",
                 cwd=tmp_path)
    assert p.returncode == 2 and "noise" in p.stderr


def test_measurement_from_log_map() -> None:
    m = Measurement.from_any({"n": 3, "value": 0.9, "x": 1.0, "y": 2.0, "requested_x": 1.0,
                              "requested_y": 2.0, "extras": {"request_id": "ab"}})
    assert m.point == (1.0, 2.0) and m.extras["request_id"] == "ab"
    assert Measurement(value=1.0, requested_x=3.0, requested_y=4.0).point == (3.0, 4.0)
    assert math.isclose(Measurement(value="0.5").value, 0.5)


def test_model_verdict_says_whether_the_models_were_decided() -> None:
    from ground.views.console import model_verdict

    def ev(c: float, s: float) -> dict:
        return {"circle": {"log_evidence": c}, "square": {"log_evidence": s}}

    assert model_verdict({"circle": {"log_evidence": 1.0}}) == ""
    assert model_verdict(ev(5.0, 1.0)).startswith("circle favoured (leads square by 4.00")
    close = model_verdict(ev(5.0, 6.0))
    assert close.startswith("square NOT decided") and "--decide-models 3" in close
    assert model_verdict(ev(5.0, 1.0), 3.0).startswith("circle decided")
    asked = model_verdict(ev(5.0, 1.0), 6.0)
    assert asked.startswith("circle NOT decided") and "--decide-models" not in asked


@pytest.mark.slow
def test_summary_version_2_holds_the_model_check_and_marks_calibration_readings(
        base_run, tmp_path: Path) -> None:
    res, _ = base_run
    s = build_summary(res, SCENE)
    assert s["version"] == SUMMARY_VERSION == 2
    c = s["model_check"]
    assert set(c) == {"statistic", "p_value", "level", "n", "misfit", "prior_boundary", "ok",
                      "advice", "widened"}
    assert c["ok"] and c["p_value"] == res.model_check["p_value"] and c["n"] == res.n_measurements
    cal = dataclasses.replace(res, measurements=[
        *res.measurements, Measurement(0.97, 5.0, -10.0, 5.0, -10.0,
                                       {"calibration": True, "patch": "white"})],
        n_measurements=res.n_measurements + 1)
    s2 = build_summary(cal, SCENE)
    assert s2["measurements"][-1] == {"x": 5.0, "y": -10.0, "value": 0.97, "calibration": True}
    assert all("calibration" not in m for m in s2["measurements"][:-1])
    assert read_summary(write_summary(tmp_path / "v2.json", s2)) == json.loads(json.dumps(s2))
    for bad in ({k: v for k, v in s.items() if k != "model_check"},
                {**s, "model_check": {**c, "ok": False}},
                {**s, "model_check": {**c, "p_value": 1.5}}):
        with pytest.raises(ValueError, match="model_check"):
            validate_summary(bad)


def test_a_version_1_summary_is_still_read_as_it_is(base_run, tmp_path: Path) -> None:
    res, _ = base_run
    s = build_summary(res, SCENE)
    v1 = {k: v for k, v in s.items() if k != "model_check"} | {"version": 1}
    path = tmp_path / "v1.json"
    path.write_text(json.dumps(v1))
    assert read_summary(path) == v1
    with pytest.raises(ValueError, match=r"version\W+3"):
        validate_summary({**s, "version": 3})
