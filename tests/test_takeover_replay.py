"""A takeover's fast replay (``run_mission(..., fast_replay=True)``, :class:`Mission`'s
``replay_points``): the prior readings' steps run inference, stopping rule and model check but
no inquiry, and the mission goes on exactly as the uninterrupted one -- same readings, same
later steps, same result -- for one model, a calibrating sensor (a patch reading known only by
its point: the journal's readings carry no extras), ``--model auto`` and a mission whose model
check widened the prior box before the takeover (the box carries over)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from ground.mission.auto import run_mission
from ground.mission.config import MissionConfig
from ground.mission.loop import Mission, StepRecorder
from ground.mission.sources import Measurement, SceneSource, simulated_scene
from ground.records import PATCHES
from ground.science.inquiry import InquiryConfig
from ground.science.sensor import Patch, SensorModel

SCENE = simulated_scene("circle", (12.0, 17.0, 4.0))
QUICK = InquiryConfig(spacing_cm=4.0, search_spacing_cm=None, refine_levels=0,
                      information_points=200)
CASES = {
    "circle": MissionConfig(seed=5, n_live=60, max_measurements=12),
    "calibrating": MissionConfig(
        seed=3, n_live=40, confirm_n_live=0, max_measurements=6,
        sensor=SensorModel.calibrating(), patches=tuple(Patch(*p) for p in PATCHES),
        inquiry=dataclasses.replace(QUICK, calibration_cost=1e-3)),
    "auto": MissionConfig(seed=2, n_live=60, model="auto", max_measurements=10),
    # a centre off the field: the check widens the box at step 15 (of 20) for this seed
    "widened": MissionConfig(seed=27, n_live=120, compare_models=("circle",)),
}
SCENES = {"widened": simulated_scene("circle", (-1.6, 13.7, 7.0))}


def _takeover_at(case: str, n: int) -> int:
    """Readings already taken when the mission is taken over."""
    return {"calibrating": n - 1, "widened": n - 3}.get(case, n // 2)


def _journal_copy(m: Measurement) -> Measurement:
    """A reading as a pool worker gets it from the edge's journal: value, reached and
    requested points, none of the ground's extras (no calibration mark)."""
    return Measurement(value=m.value, x=m.x, y=m.y, requested_x=m.requested_x,
                       requested_y=m.requested_y)


@pytest.mark.parametrize("case", [pytest.param(c, marks=pytest.mark.slow) if c == "widened"
                                  else c for c in sorted(CASES)])
def test_a_fast_replay_goes_on_exactly_as_the_uninterrupted_mission(case: str) -> None:
    config = CASES[case]
    scene = SCENES.get(case, SCENE)
    rec = StepRecorder()
    whole = run_mission(config, SceneSource(scene, seed=config.seed), [rec])
    n = whole.n_measurements
    assert n >= 3, whole.stop_reason
    k = _takeover_at(case, n)
    if case == "calibrating":
        assert any(m.extras.get("calibration") for m in whole.measurements[:k])
    if case == "widened":  # widened before the takeover
        assert rec.steps[k - 1].model_check.get("widened"), [s.model_check for s in rec.steps]
    prior = [_journal_copy(m) for m in whole.measurements[:k]]
    source = SceneSource(scene, seed=config.seed)
    source.sensor.index = k  # the edge goes on with its noise sequence
    rec2 = StepRecorder()
    again = run_mission(config, source, [rec2], prior, fast_replay=True)
    assert again.resume_divergences == []
    assert [(m.point, m.value) for m in again.measurements] == [
        (m.point, m.value) for m in whole.measurements]
    assert [bool(m.extras.get("calibration")) for m in again.measurements] == [
        bool(m.extras.get("calibration")) for m in whole.measurements]
    assert again.estimate == whole.estimate and again.models == whole.models
    assert again.stop_reason == whole.stop_reason
    assert len(rec2.steps) == len(rec.steps)
    replayed = [s for s in rec2.steps if s.replayed]
    assert len(replayed) >= k  # auto: a phase switch replays a step again
    for a, b in zip(rec.steps, rec2.steps, strict=True):
        assert a.n == b.n and a.chosen == b.chosen and a.stop == b.stop
        assert a.calibration == b.calibration
        np.testing.assert_array_equal(a.mean, b.mean)
        np.testing.assert_array_equal(a.hypotheses, b.hypotheses)
        assert a.model_check == b.model_check
        if b.replayed:  # no inquiry: no candidates
            assert b.n < k and len(b.candidates_x) == 0 and b.inquiry_s < a.inquiry_s
        else:
            assert b.n >= k
            np.testing.assert_array_equal(a.candidates_x, b.candidates_x)
            np.testing.assert_array_equal(a.information, b.information)


def test_a_fast_replay_stops_where_the_readings_say_so_and_needs_plain_steps() -> None:
    """A replayed step whose posterior stops the mission stops it (the points after it are
    not taken); plans cannot be replayed fast."""
    config = CASES["circle"]
    whole = run_mission(config, SceneSource(SCENE, seed=config.seed))
    prior = [_journal_copy(m) for m in whole.measurements]
    done = Mission(config, prior_readings=prior,
                   replay_points=[(m.requested_x, m.requested_y) for m in prior] + [(1.0, 1.0)])
    assert done.next_point() is None
    assert done.result.estimate == whole.estimate
    with pytest.raises(ValueError, match="plan_depth 1"):
        Mission(dataclasses.replace(config, plan_depth=2), replay_points=[(1.0, 1.0)])
