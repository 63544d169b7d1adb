"""The ask/tell mission stepper (ground.mission.loop.Mission) and run_mission built on it."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from ground.mission.config import MissionConfig
from ground.mission.loop import Mission, MissionObserver, MissionResult, Step, run_mission
from ground.mission.sources import Measurement, SceneSource, simulated_scene

SCENE = simulated_scene("circle", (11.0, 16.0, 4.5))
# small and quick: few live points, no confirming run, one compared model besides the fitted one
CFG = MissionConfig(seed=4, max_measurements=7, n_live=60, confirm_n_live=0,
                    compare_models=("circle", "square"))


class Recorder:
    """An observer with every method, keeping the calls in order."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, object]] = []

    def on_start(self, config: dict) -> None:
        self.calls.append(("start", config))

    def on_step(self, step: Step) -> None:
        self.calls.append(("step", step))

    def on_reading(self, n: int, measurement: Measurement) -> None:
        self.calls.append(("reading", (n, measurement)))

    def on_finish(self, result: MissionResult) -> None:
        self.calls.append(("finish", result))


class StepsOnly:
    """An observer with one method only (the others are optional)."""

    def __init__(self) -> None:
        self.n: list[int] = []

    def on_step(self, step: Step) -> None:
        self.n.append(step.n)


def _same_steps(a: list[Step], b: list[Step]) -> None:
    assert len(a) == len(b)
    for sa, sb in zip(a, b, strict=True):
        for f in dataclasses.fields(Step):
            if f.name in ("inference_s", "inquiry_s", "plan_s", "plan_cpu_s", "step_cpu_s"):
                continue
            va, vb = getattr(sa, f.name), getattr(sb, f.name)
            if isinstance(va, np.ndarray):
                np.testing.assert_array_equal(va, vb, err_msg=f"step {sa.n}: {f.name}")
            else:
                assert va == vb, f"step {sa.n}: {f.name}"


def _same_results(a: MissionResult, b: MissionResult) -> None:
    for f in dataclasses.fields(MissionResult):
        if f.name != "timing":
            assert getattr(a, f.name) == getattr(b, f.name), f.name
    assert len(a.timing["inference_s"]) == len(b.timing["inference_s"])


def _steps(rec: Recorder) -> list[Step]:
    return [v for k, v in rec.calls if k == "step"]


@pytest.fixture(scope="module")
def reference():
    rec = Recorder()
    res = run_mission(CFG, SceneSource(SCENE, seed=4), [rec])
    return res, rec


def test_ask_tell_gives_run_mission_bit_for_bit(reference) -> None:
    ref, ref_rec = reference
    rec = Recorder()
    mission = Mission(CFG, [rec])
    sensor = SceneSource(SCENE, seed=4)
    while (point := mission.next_point()) is not None:
        mission.tell(*point, sensor.measure(*point).value)
    assert mission.done and mission.result is not None
    _same_steps(_steps(rec), _steps(ref_rec))
    _same_results(mission.result, dataclasses.replace(ref, measurements=[
        dataclasses.replace(m, extras={}) for m in ref.measurements]))
    assert [k for k, _ in rec.calls] == [k for k, _ in ref_rec.calls]
    assert ref.stop_reason == "max_measurements" and ref.n_measurements == 7
    assert set(ref.models) == {"circle", "square"}
    assert set(ref.models["circle"]) == {"log_evidence", "log_evidence_err"}


def test_telling_measurements_keeps_what_the_source_said(reference) -> None:
    ref, _ = reference
    mission = Mission(CFG)
    sensor = SceneSource(SCENE, seed=4)
    while (point := mission.next_point()) is not None:
        mission.tell(sensor.measure(*point))
    _same_results(mission.result, ref)


def test_resume_from_prior_readings_then_ask_tell(reference) -> None:
    ref, ref_rec = reference
    rec = Recorder()
    mission = Mission(CFG, [rec], prior_readings=ref.measurements[:4])
    sensor = SceneSource(SCENE, seed=4)
    sensor.sensor.index = 4  # the sensor's noise stream goes on where the first run left it
    first = mission.next_point()
    assert mission.n == 4, "the prior readings answer the first points"
    assert first == ref.measurements[4].point
    point = first
    while point is not None:
        mission.tell(sensor.measure(*point))
        point = mission.next_point()
    _same_steps(_steps(rec), _steps(ref_rec))
    _same_results(mission.result, ref)
    assert mission.result.resume_divergences == []


def test_a_prior_reading_requested_elsewhere_is_a_divergence(reference) -> None:
    ref, _ = reference
    prior = list(ref.measurements[:3])
    prior[1] = dataclasses.replace(prior[1], requested_x=prior[1].requested_x + 1.0)
    cfg = dataclasses.replace(CFG, max_measurements=3)
    mission = Mission(cfg, prior_readings=prior)
    assert mission.next_point() is None, "the prior readings end this mission"
    via_loop = run_mission(cfg, None, prior_readings=prior)
    assert mission.result.resume_divergences == via_loop.resume_divergences == [1]
    _same_results(mission.result, via_loop)
    assert mission.posterior().n == 3


def test_next_point_after_done_returns_none_and_tell_refuses() -> None:
    cfg = dataclasses.replace(CFG, max_measurements=1, compare_models=("circle",))
    mission = Mission(cfg)
    point = mission.next_point()
    assert point is not None and not mission.done and mission.result is None
    assert mission.next_point() == point, "asking again without telling: the same point"
    mission.tell(*point, 0.0)
    assert mission.next_point() is None
    assert mission.done and mission.result.stop_reason == "max_measurements"
    assert mission.next_point() is None and mission.next_point() is None
    with pytest.raises(RuntimeError, match="done"):
        mission.tell(*point, 1.0)
    assert mission.result.n_measurements == 1


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf, None, "dark"])
def test_tell_rejects_a_value_that_is_not_a_finite_number(bad) -> None:
    mission = Mission(dataclasses.replace(CFG, max_measurements=2))
    x, y = mission.next_point()
    with pytest.raises(ValueError, match="tell: value must be a finite number"):
        mission.tell(x, y, bad)
    with pytest.raises(ValueError, match="tell: x_cm must be a finite number"):
        mission.tell(math.nan, y, 1.0)
    assert mission.n == 0 and mission.next_point() == (x, y), "nothing was recorded"


def test_tell_needs_a_point_asked_for_first() -> None:
    mission = Mission(CFG)
    with pytest.raises(RuntimeError, match="next_point"):
        mission.tell(1.0, 2.0, 0.0)
    x, y = mission.next_point()
    with pytest.raises(TypeError, match="Measurement alone"):
        mission.tell(Measurement(value=0.0), y, 1.0)


def test_a_reading_taken_elsewhere_is_used_where_it_was_taken() -> None:
    mission = Mission(CFG)
    x, y = mission.next_point()
    mission.tell(x + 0.1, y, 1.0)
    m = mission.measurements[0]
    assert (m.x, m.y, m.requested_x, m.requested_y) == (x + 0.1, y, x, y)
    assert mission.readings == [(x + 0.1, y, 1.0)]


def test_posterior_is_given_every_reading_told() -> None:
    obs = StepsOnly()
    mission = Mission(CFG, [obs])
    prior = mission.posterior()  # before any point: the prior, step 0 computed
    assert prior.n == 0 and obs.n == [0]
    assert prior.samples.shape == (150, 3) and prior.theta.shape[0] == prior.weights.shape[0]
    assert prior.weights.sum() == pytest.approx(1.0)
    assert prior.names == ["x0", "y0", "r"] and prior.units == ["cm", "cm", "cm"]
    assert set(prior.models["circle"]) == {"log_evidence", "log_evidence_err"}
    point = mission.next_point()
    assert obs.n == [0], "next_point() returns the point the posterior's step chose"
    assert point == mission.step.chosen
    mission.tell(*point, 1.0)
    post = mission.posterior()
    assert post.n == 1 and obs.n == [0, 1]
    assert mission.next_point() == mission.step.chosen and obs.n == [0, 1]
    assert post.sd.shape == (3,) and post.settled.dtype == bool
    assert np.all(post.lo95 <= post.mean) and np.all(post.mean <= post.hi95)


def test_observers_may_implement_any_part_of_the_protocol(reference) -> None:
    ref, ref_rec = reference
    full: MissionObserver = Recorder()
    partial = StepsOnly()
    bare = object()  # no method at all
    res = run_mission(CFG, SceneSource(SCENE, seed=4), [full, partial, bare])
    assert partial.n == list(range(res.n_measurements + 1))
    kinds = [k for k, _ in full.calls]
    assert kinds[0] == "start" and kinds[-1] == "finish"
    assert kinds[1:-1] == ["step", "reading"] * res.n_measurements + ["step"]
    _same_results(res, ref)


def test_a_source_may_answer_with_a_map() -> None:
    class MapSource:
        def __init__(self) -> None:
            self.inner = SceneSource(SCENE, seed=4)

        def measure(self, x_cm: float, y_cm: float) -> dict:
            m = self.inner.measure(x_cm, y_cm)
            return {"value": m.value, "x": m.x, "y": m.y}

    cfg = dataclasses.replace(CFG, max_measurements=2, compare_models=("circle",))
    res = run_mission(cfg, MapSource())
    assert all(isinstance(m, Measurement) for m in res.measurements)
    assert res.measurements[0].requested_x is not None
