"""The sensor model's plain values (ground/science/sensor.py) and how a mission carries them."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ground.mission.config import MissionConfig
from ground.mission.loop import Mission
from ground.records import D_BLACK_PRIOR, D_WHITE_PRIOR, PATCHES, PSF_FWHM_PRIOR, SIGMA_PRIOR
from ground.science.models import Circle, Data, Levels, make_model
from ground.science.sensor import Inferred, Known, Patch, SensorModel


def test_the_default_sensor_is_the_papers_point_sensor() -> None:
    s = SensorModel()
    assert s == SensorModel.from_levels(Levels())
    assert s.is_point_known and s.inferred == ()
    assert s.levels == Levels()


def test_calibrating_infers_everything_over_the_documented_priors() -> None:
    s = SensorModel.calibrating()
    assert s.inferred == ("d_white", "d_black", "sigma", "psf_fwhm")
    assert not s.is_point_known and s.levels is None
    assert (s.d_white.low, s.d_white.high) == D_WHITE_PRIOR
    assert (s.d_black.low, s.d_black.high) == D_BLACK_PRIOR
    assert (s.sigma.low, s.sigma.high) == SIGMA_PRIOR
    assert (s.psf_fwhm.low, s.psf_fwhm.high) == PSF_FWHM_PRIOR


def test_inferred_names_keep_the_parameter_order() -> None:
    s = SensorModel(d_white=Known(0.8), d_black=Inferred(0.0, 0.3), sigma=Known(0.05),
                    psf_fwhm=Inferred(0.0, 2.0))
    assert s.inferred == ("d_black", "psf_fwhm")
    assert not s.is_point_known
    footprint = SensorModel.from_levels(Levels(), psf_fwhm=1.5)
    assert footprint.inferred == () and not footprint.is_point_known
    assert footprint.levels == Levels()


@pytest.mark.parametrize("sensor", [
    SensorModel(), SensorModel.calibrating(),
    SensorModel(Known(0.7), Inferred(0.1, 0.4), Known(0.08), Known(2.0)),
])
def test_to_dict_round_trips_through_json(sensor: SensorModel) -> None:
    d = json.loads(json.dumps(sensor.to_dict()))
    assert SensorModel.from_dict(d) == sensor


@pytest.mark.parametrize("make, field", [
    (lambda: Inferred(1.0, 1.0), "empty prior"),
    (lambda: Known(float("nan")), "finite"),
    (lambda: SensorModel(sigma=Known(0.0)), "sigma"),
    (lambda: SensorModel(sigma=Inferred(0.0, 0.2)), "sigma"),
    (lambda: SensorModel(psf_fwhm=Known(-1.0)), "psf_fwhm"),
    (lambda: SensorModel(d_white=Known(0.5), d_black=Known(0.5)), "differ"),
    (lambda: SensorModel(d_white=0.5), "d_white"),
    (lambda: SensorModel.from_dict({"gain": {"value": 1}}), "gain"),
    (lambda: SensorModel.from_dict({"sigma": {"value": 1, "low": 0}}), "sigma"),
    (lambda: Patch(1.0, 2.0, "grey"), "colour"),
])
def test_bad_sensor_values_name_what_is_wrong(make, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        make()


def test_a_model_told_the_papers_sensor_is_the_plateau_model() -> None:
    told = make_model("circle", sensor=SensorModel.from_levels(Levels(0.8, 0.1, 0.05)))
    assert told == Circle(levels=Levels(0.8, 0.1, 0.05))
    assert told.sensor is None


def test_mission_config_carries_sensor_and_patches() -> None:
    patches = tuple(Patch(*p) for p in PATCHES)
    c = MissionConfig(sensor=SensorModel.calibrating(), patches=patches)
    d = json.loads(json.dumps(c.to_dict()))
    assert d["sensor"]["sigma"] == {"low": SIGMA_PRIOR[0], "high": SIGMA_PRIOR[1]}
    assert d["patches"][0] == {"x_cm": PATCHES[0][0], "y_cm": PATCHES[0][1], "colour": "white"}
    assert MissionConfig.from_dict(d) == c
    plain = MissionConfig()
    assert plain.sensor_model == SensorModel() and plain.to_dict()["sensor"] is None
    old = plain.to_dict()
    del old["sensor"], old["patches"]  # a config written before issue 12
    assert MissionConfig.from_dict(old) == plain
    with pytest.raises(ValueError, match="off"):
        MissionConfig(patches=(Patch(3.0, 3.0, "white"),))


def test_data_keeps_which_readings_are_of_a_patch() -> None:
    d = Data.empty().append(1.0, 2.0, 0.1).append(5.0, -4.0, 0.9, known_f=1.0)
    assert d.n_patch == 1 and d.on_patch.tolist() == [False, True]
    np.testing.assert_array_equal(d.field_only().value, [0.1])
    assert Data.empty().append(1.0, 2.0, 0.1).known_f is None
    with pytest.raises(ValueError, match="known_f"):
        Data([0.0], [0.0], [0.0], known_f=[0.5])


def test_a_prior_calibration_reading_stays_marked_and_off_the_plateau_data() -> None:
    config = MissionConfig(max_measurements=2, n_live=50, confirm_n_live=0,
                           patches=(Patch(5.0, -4.0, "white"),))
    prior = [{"value": 0.95, "x": 5.0, "y": -4.0, "requested_x": 5.0, "requested_y": -4.0,
              "extras": {"calibration": True}},
             {"value": 0.02, "x": 3.0, "y": 3.0}]
    mission = Mission(config, prior_readings=prior)
    assert mission.next_point() is None
    ms = mission.result.measurements
    assert ms[0].extras == {"calibration": True, "patch": "white"}
    assert "calibration" not in ms[1].extras
    assert mission.step.calibration is False


def _calibrating(cost: float, **kw) -> MissionConfig:
    from ground.science.inquiry import InquiryConfig

    inquiry = InquiryConfig(spacing_cm=4.0, search_spacing_cm=None, refine_levels=0,
                            information_points=200, calibration_cost=cost)
    return MissionConfig(sensor=SensorModel.calibrating(), n_live=40, confirm_n_live=0,
                         patches=(Patch(5.0, -4.0, "white"), Patch(15.0, -4.0, "black")),
                         inquiry=inquiry, **kw)


def test_a_calibrating_mission_reads_a_patch_worth_it_and_marks_the_reading() -> None:
    mission = Mission(_calibrating(1e-3, max_measurements=2))
    point = mission.next_point()
    step = mission.step
    assert step.criterion == "information" and step.calibration
    assert point in {(5.0, -4.0), (15.0, -4.0)}
    n_field = len(step.candidates_x) - 2
    assert (step.candidates_x[n_field:].tolist(), step.candidates_y[n_field:].tolist()) == (
        [5.0, 15.0], [-4.0, -4.0])
    mission.tell(*point, 0.85 if point == (5.0, -4.0) else 0.15)
    mission.tell(*mission.next_point(), 0.1)
    assert mission.next_point() is None
    first = mission.result.measurements[0]
    assert first.extras["calibration"] is True
    assert first.extras["patch"] == ("white" if point == (5.0, -4.0) else "black")
    params = mission.result.estimate["params"]
    assert list(params) == ["x0", "y0", "r", "d_white", "d_black", "sigma", "psf_fwhm"]
    assert params["sigma"]["unit"] == "reading" and params["psf_fwhm"]["unit"] == "cm"
    assert params["d_white"]["tolerance"] == pytest.approx(D_WHITE_PRIOR[1] - D_WHITE_PRIOR[0])


def test_a_patch_not_worth_its_cost_is_not_read() -> None:
    mission = Mission(_calibrating(1e6, max_measurements=1))
    point = mission.next_point()
    assert not mission.step.calibration and point not in {(5.0, -4.0), (15.0, -4.0)}


def test_a_sensor_told_its_levels_never_reads_a_patch() -> None:
    from ground.science.inquiry import InquiryConfig

    config = MissionConfig(sensor=SensorModel.from_levels(Levels(), psf_fwhm=1.5), n_live=40,
                           confirm_n_live=0, max_measurements=1,
                           patches=(Patch(5.0, -4.0, "white"),),
                           inquiry=InquiryConfig(spacing_cm=4.0, search_spacing_cm=None,
                                                 refine_levels=0, calibration_cost=1e-6))
    mission = Mission(config)
    mission.next_point()
    step = mission.step
    assert step.criterion == "information" and not step.calibration
    assert 5.0 not in step.candidates_x.tolist() or -4.0 not in step.candidates_y.tolist()


class _Progress:
    """Keeps every step's progress lines and stop decision, by readings count."""

    def __init__(self) -> None:
        self.lines: dict[int, list[str]] = {}
        self.steps: dict[int, bool] = {}

    def on_progress(self, n: int, text: str) -> None:
        self.lines.setdefault(n, []).append(text)

    def on_step(self, step) -> None:
        self.steps[int(step.n)] = bool(step.stop)


@pytest.mark.slow
def test_a_calibrating_mission_reweights_between_nested_runs_but_stops_on_a_nested_run() -> None:
    from ground.mission.loop import run_mission
    from ground.mission.sources import SceneSource, simulated_scene

    scene = simulated_scene("circle", (10.0, 15.0, 6.0), Levels(0.8, 0.2, 0.06), psf_fwhm=1.0)
    config = _calibrating(1.0, max_measurements=14, tolerance_cm=1.5)
    runs = []
    for _ in range(2):
        seen = _Progress()
        res = run_mission(config, SceneSource(scene, seed=3), [seen])
        runs.append((res, seen))
    (res, seen), (again, _) = runs
    reused = [n for n, lines in seen.lines.items()
              if any(t.startswith("posterior reweighted") for t in lines)]
    assert reused, "no step reused the last step's posterior"
    last = max(seen.steps)
    assert seen.steps[last] and last not in reused  # the stop was judged on a nested run
    assert [m.point for m in res.measurements] == [m.point for m in again.measurements]
    assert res.estimate == again.estimate
