"""Shape knowledge lives with the shape: a third shape, defined here only, works end to end.

The ellipse below is one model class (ground side) and one simulated shape (sim side), each
registered; nothing else in the project is told about it.  It is parsed from text, drawn (the
Foxglove outlines and Figure 2), given its angle's period, and flown on a short mission.
"""

from __future__ import annotations

import argparse
import math
from dataclasses import dataclass

import numpy as np
import pytest

from ground.cli.mission import add_mission_arguments, make_config, make_scene
from ground.mission.config import MissionConfig
from ground.mission.loop import StepRecorder, run_mission
from ground.mission.sources import SceneSource, simulated_scene
from ground.mission.summary import build_summary, validate_summary
from ground.science.inquiry import parameter_periods, parameter_tolerances
from ground.science.models import (
    MODELS,
    Circle,
    Model,
    Parameter,
    Square,
    make_model,
    model_class,
    parse_scene,
    register_model,
    scene_forms,
)
from ground.views.display import outline, outlines
from ground.views.plots import figure2, shape_patch
from sim.scene import SHAPES, Scene, make_shape, parse_shape, register_shape


@dataclass(frozen=True)
class Ellipse(Model):
    """White ellipse of centre (x0, y0), semi-axes a (along the angle) and b, in cm, rotated by
    ``angle`` degrees; symmetric under a half turn."""

    semi: tuple[float, float] = (1.0, 10.0)
    angle: tuple[float, float] = (0.0, 180.0)
    name: str = "ellipse"

    @property
    def shape_params(self) -> tuple[Parameter, ...]:
        return (Parameter("x0", "cm", *self.field.x), Parameter("y0", "cm", *self.field.y),
                Parameter("a", "cm", *self.semi), Parameter("b", "cm", *self.semi),
                Parameter("angle", "deg", *self.angle))

    def inside(self, theta: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        theta = np.atleast_2d(theta)
        dx = np.asarray(x, dtype=float)[None, :] - theta[:, 0:1]
        dy = np.asarray(y, dtype=float)[None, :] - theta[:, 1:2]
        t = np.deg2rad(theta[:, 4:5])
        u = np.cos(t) * dx + np.sin(t) * dy
        v = -np.sin(t) * dx + np.cos(t) * dy
        return (u / theta[:, 2:3]) ** 2 + (v / theta[:, 3:4]) ** 2 <= 1.0

    def outlines(self, theta: np.ndarray, n: int = 24) -> np.ndarray:
        theta = np.atleast_2d(np.asarray(theta, dtype=float))
        s = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
        u, v = theta[:, 2:3] * np.cos(s), theta[:, 3:4] * np.sin(s)
        t = np.deg2rad(theta[:, 4:5])
        return np.stack([theta[:, 0:1] + np.cos(t) * u - np.sin(t) * v,
                         theta[:, 1:2] + np.sin(t) * u + np.cos(t) * v], axis=-1)

    @property
    def periods(self) -> np.ndarray:
        out = super().periods
        out[4] = 180.0 if math.isclose(self.params[4].width, 180.0) else out[4]
        return out

    @property
    def size_parameter(self) -> str | None:
        return "a"


@dataclass(frozen=True)
class EllipseShape:
    """The simulated ellipse (no point-spread function here)."""

    x0: float
    y0: float
    a: float
    b: float
    angle: float = 0.0

    name = "ellipse"
    syntax = "ellipse:X0,Y0,A,B,ANGLE_DEG"

    @property
    def params(self) -> tuple[float, ...]:
        return (self.x0, self.y0, self.a, self.b, self.angle)

    def inside(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        theta = np.array([self.params])
        return Ellipse().inside(theta, np.atleast_1d(x), np.atleast_1d(y))[0].reshape(np.shape(x))

    def coverage(self, x: np.ndarray, y: np.ndarray, s: float) -> np.ndarray:
        raise NotImplementedError("no point-spread function for the test ellipse")


TRUTH = (10.0, 15.0, 6.0, 3.0, 30.0)
FORMS = "circle:X0,Y0,R, square:X0,Y0,HALF,ANGLE_DEG or ellipse:X0,Y0,A,B,ANGLE_DEG"


@pytest.fixture
def ellipse():
    """The third shape, registered on both sides for one test, then removed."""
    register_model(Ellipse)
    register_shape(EllipseShape)
    try:
        yield Ellipse()
    finally:
        MODELS.pop("ellipse", None)
        SHAPES.pop("ellipse", None)


def test_the_two_shapes_are_registered_and_know_their_text_form() -> None:
    assert list(MODELS) == ["circle", "square"] and model_class("square") is Square
    assert Circle.syntax() == "circle:X0,Y0,R" and Square.syntax() == "square:X0,Y0,HALF,ANGLE_DEG"
    assert scene_forms() == "circle:X0,Y0,R or square:X0,Y0,HALF,ANGLE_DEG"
    assert parse_scene(" Square:9,14,4,25") == ("square", [9.0, 14.0, 4.0, 25.0])
    assert Circle.parse("circle:1,2,3") == [1.0, 2.0, 3.0]
    for bad in ("circle:1,2", "square:1,2,3", "circle:a,b,c", "triangle:1,2,3", "circle"):
        with pytest.raises(ValueError, match=r"^expected circle:X0,Y0,R or square:X0,Y0,HALF,"
                                             r"ANGLE_DEG \(cm, degrees\), got "):
            parse_scene(bad)
    np.testing.assert_array_equal(Square().periods, [np.nan, np.nan, np.nan, 90.0])
    assert np.isnan(Circle().periods).all()
    assert Circle().size_parameter == "r" and Square().size_parameter == "half"


def test_the_registry_refuses_a_taken_name_and_a_nameless_class() -> None:
    assert register_model(Circle) is Circle  # the same class again: a no-op

    @dataclass(frozen=True)
    class Impostor(Circle):
        pass

    with pytest.raises(ValueError, match="taken by Circle"):
        register_model(Impostor)

    @dataclass(frozen=True)
    class Nameless(Model):
        pass

    with pytest.raises(ValueError, match="needs its own name"):
        register_model(Nameless)
    with pytest.raises(ValueError, match="unknown model 'ellipse'"):
        make_model("ellipse")
    assert list(MODELS) == ["circle", "square"]


def test_a_third_shape_is_parsed_from_its_text_form(ellipse: Ellipse) -> None:
    assert Ellipse.syntax() == "ellipse:X0,Y0,A,B,ANGLE_DEG"
    assert parse_scene("ellipse:10,15,6,3,30") == ("ellipse", list(TRUTH))
    with pytest.raises(ValueError, match=f"^expected {FORMS}"):
        parse_scene("ellipse:10,15,6")
    assert parse_shape("ellipse:10,15,6,3,30") == EllipseShape(*TRUTH)
    assert parse_shape("ellipse:10,15,6,3") == EllipseShape(10, 15, 6, 3, 0)
    with pytest.raises(ValueError, match="ellipse:X0,Y0,A,B,ANGLE_DEG"):
        parse_shape("ellipse:1")
    # the CLI: --model choices and --scene come from the registries
    p = argparse.ArgumentParser()
    add_mission_arguments(p)
    args = p.parse_args(["--model", "ellipse", "--scene", "ellipse:10,15,6,3,30"])
    assert args.scene == ("ellipse", list(TRUTH))
    scene = make_scene(args)
    assert scene.describe()["params"] == dict(zip(("x0", "y0", "a", "b", "angle"), TRUTH,
                                                  strict=True))
    assert make_config(args, scene).model == "ellipse"


def test_a_third_shape_draws_its_outline(ellipse: Ellipse) -> None:
    theta = np.array([TRUTH, (4.0, 20.0, 2.0, 1.0, 0.0)])
    polys = outlines("ellipse", theta, n=40)
    assert polys.shape == (2, 40, 2)
    # every outline point lies on its ellipse
    for th, poly in zip(theta, polys, strict=True):
        t = math.radians(th[4])
        dx, dy = poly[:, 0] - th[0], poly[:, 1] - th[1]
        u = math.cos(t) * dx + math.sin(t) * dy
        v = -math.sin(t) * dx + math.cos(t) * dy
        np.testing.assert_allclose((u / th[2]) ** 2 + (v / th[3]) ** 2, 1.0)
    assert outline("ellipse", TRUTH).shape == (48, 2)
    assert outlines("ellipse", theta[:, :3]) is None, "too few parameters"
    assert outlines("hexagon", theta) is None
    assert len(shape_patch("ellipse", TRUTH).get_xy()) >= 96


def test_a_third_shape_knows_its_period_and_angle_tolerance(ellipse: Ellipse) -> None:
    np.testing.assert_array_equal(parameter_periods(ellipse), [np.nan] * 4 + [180.0])
    tol = parameter_tolerances(ellipse, np.array(TRUTH), 0.25)
    assert tol[:4].tolist() == [0.25] * 4
    assert tol[4] == pytest.approx(math.degrees(0.25 / 6.0)), "the lever arm is a"


def test_a_third_shape_flies_a_short_mission(ellipse: Ellipse) -> None:
    scene = simulated_scene("ellipse", TRUTH)
    assert isinstance(scene, Scene) and make_shape("ellipse", TRUTH) == scene.shape
    cfg = MissionConfig(model="ellipse", compare_models=("ellipse", "circle"), seed=2,
                        max_measurements=4, n_live=60, confirm_n_live=0,
                        scene=scene.describe())
    steps = StepRecorder()
    res = run_mission(cfg, SceneSource(scene, seed=2), [steps])
    assert res.n_measurements == 4 and res.stop_reason == "max_measurements"
    assert list(res.estimate["params"]) == ["x0", "y0", "a", "b", "angle"]
    assert res.estimate["params"]["angle"]["period"] == 180.0
    assert set(res.models) == {"ellipse", "circle"}
    assert steps.steps[0].hypotheses.shape == (150, 5)
    validate_summary(build_summary(res, scene))
    readings = [(*m.point, m.value) for m in res.measurements]
    fig = figure2(steps.steps[2], truth=scene.describe(), readings=readings[:2],
                  levels={"d_white": 1.0, "d_black": 0.0})
    assert len(fig.axes) >= 2
