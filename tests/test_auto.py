"""``--model auto``: circle or square.  The mission compares the models throughout, fits the
one that leads, and reports the winner's estimate with every compared model's parameters and
evidence, the verdict and the lead; ``--strict`` makes a mission that did not converge exit
non-zero.  (How often auto names the true shape over 20 + 20 scenes, and its extra readings,
is measured by ``ii bench models``.)"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from ground.logs.replay import replay
from ground.logs.writer import MissionLogWriter
from ground.mission.auto import AutoMission, run_mission
from ground.mission.config import MissionConfig
from ground.mission.loop import StepRecorder
from ground.mission.sources import SceneSource, simulated_scene
from ground.mission.summary import build_summary, validate_summary
from ground.views.console import print_report
from ground.views.outputs import EXIT_NOT_CONVERGED

II = [sys.executable, "-m", "ground"]


class _Calls:
    def __init__(self) -> None:
        self.calls: list[str] = []

    def on_start(self, config) -> None:
        self.calls.append(f"start {config['model']}")

    def on_finish(self, result) -> None:
        self.calls.append("finish")


def _auto(shape: str, params: tuple[float, ...], seed: int, tmp_path: Path):
    scene = simulated_scene(shape, params)
    config = MissionConfig(model="auto", seed=seed, n_live=120, confirm_n_live=0,
                           scene=scene.describe())
    steps, calls = StepRecorder(), _Calls()
    log = tmp_path / f"{shape}.mcap"
    with MissionLogWriter(log, scene=scene.describe(), fsync=False) as w:
        result = run_mission(config, SceneSource(scene, seed=seed), [w, steps, calls])
    return scene, result, steps.steps, calls.calls, log


@pytest.mark.parametrize(("shape", "params", "seed"), [
    ("square", (10.0, 15.0, 5.0, 30.0), 1),
    ("circle", (9.0, 14.0, 5.0), 2),
])
def test_auto_names_the_true_shape_and_reports_its_estimate(shape, params, seed,
                                                            tmp_path: Path) -> None:
    scene, result, steps, calls, log = _auto(shape, params, seed, tmp_path)
    c = result.comparison
    assert c is not None and c["winner"] == shape and result.estimate["model"] == shape
    assert c["decided"] and c["lead_nats"] >= c["decide_nats"] == 3.0
    assert result.converged and result.stop_reason == "converged"
    assert c["verdict"] == "decided" and c["phases"][0] == {"model": "circle",
                                                             "from_reading": 0}
    assert c["phases"][-1]["model"] == shape
    # every compared model's parameters and evidence, the winner's being the estimate
    assert set(c["models"]) == {"circle", "square"}
    assert c["models"][shape]["params"] == result.estimate["params"]
    other = "circle" if shape == "square" else "square"
    assert set(c["models"][other]["params"]) == {"circle": {"x0", "y0", "r"},
                                                 "square": {"x0", "y0", "half", "angle"}}[other]
    for name, m in c["models"].items():
        assert m["log_evidence"] == result.models[name]["log_evidence"]
    # the estimate is of the true shape (within a few sds: n_live is small here)
    for (name, p), truth in zip(result.estimate["params"].items(), params, strict=True):
        assert abs(p["mean"] - truth) < 5 * p["sd"] + 0.5, (name, p, truth)
    # one mission for the observers: one start (auto), steps one per readings count, one finish
    assert calls == ["start auto", "finish"]
    ns = [s.n for s in steps]
    assert ns == list(range(len(ns))) and ns[-1] == result.n_measurements
    assert {s.model for s in steps} == {p["model"] for p in c["phases"]}
    assert all(set(s.models) == {"circle", "square"} for s in steps)  # compared throughout
    # the summary carries the comparison (and passes its schema)
    summary = build_summary(result, scene)
    validate_summary(summary)
    assert summary["comparison"]["winner"] == shape
    assert summary["comparison"]["models"][other]["params"]
    # the log replays to the same decisions
    rep = replay(log)
    assert rep.ok, rep.describe()


def test_auto_says_when_the_readings_cannot_decide(tmp_path: Path) -> None:
    """Ten readings cannot settle a shape and tell circle from square: not converged, and the
    verdict says why."""
    scene = simulated_scene("square", (10.0, 15.0, 5.0, 30.0))
    config = MissionConfig(model="auto", seed=1, n_live=120, confirm_n_live=0,
                           max_measurements=10, scene=scene.describe())
    result = run_mission(config, SceneSource(scene, seed=1))
    c = result.comparison
    assert not result.converged and result.stop_reason == "max_measurements"
    assert c["verdict"] == "the readings ran out" and result.n_measurements == 10
    lines: list[str] = []

    class Out:
        def write(self, text: str) -> None:
            lines.append(text)

    print_report(result, Out())  # type: ignore[arg-type]
    text = "".join(lines)
    assert "verdict: NOT decided (the readings ran out)" in text and "fitted in turn" in text


def test_the_auto_stepper_refuses_a_one_model_config() -> None:
    with pytest.raises(ValueError, match="not 'auto'"):
        AutoMission(MissionConfig())
    with pytest.raises(ValueError, match="two or more compare_models"):
        MissionConfig(model="auto", compare_models=("circle",))


def test_strict_exits_non_zero_when_the_mission_did_not_converge(tmp_path: Path) -> None:
    base = [*II, "mission", "--inproc", "--quiet", "--no-log", "--max-measurements", "2",
            "--n-live", "60", "--summary", str(tmp_path / "s.json")]
    p = subprocess.run([*base, "--strict"], capture_output=True, text=True, timeout=120)
    assert p.returncode == EXIT_NOT_CONVERGED, p.stderr
    assert "not converged (max_measurements): exit code 3 (--strict)" in p.stderr
    assert json.loads((tmp_path / "s.json").read_text())["converged"] is False
    p = subprocess.run(base, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
