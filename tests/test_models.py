"""The hypotheses (ground/models.py): validation, geometry, likelihood."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from ground.science.models import Circle, Data, Field, Levels, Parameter, Square, make_model


@pytest.mark.parametrize(
    ("make", "field_name"),
    [
        (lambda: Parameter("x0", "cm", 5.0, 5.0), "x0"),
        (lambda: Parameter("r", "cm", 3.0, 1.0), "r"),
        (lambda: Parameter("r", "cm", 1.0, math.inf), "high"),
        (lambda: Levels(sigma=0.0), "sigma"),
        (lambda: Levels(sigma=-0.1), "sigma"),
        (lambda: Levels(d_white=math.nan), "d_white"),
        (lambda: Levels(d_white=0.5, d_black=0.5), "d_white"),
        (lambda: Field(x=(0.0, 0.0)), "x"),
        (lambda: Field(y=(30.0, 0.0)), "y"),
        (lambda: Circle(radius=(4.0, 2.0)), "r"),
        (lambda: Square(half=(2.0, 2.0)), "half"),
        (lambda: Square(angle=(90.0, 0.0)).params, "angle"),
        (lambda: Data([1.0, 2.0], [1.0, 2.0], [0.1, math.nan]), "value[1]"),
        (lambda: Data([1.0, math.inf], [1.0, 2.0], [0.1, 0.2]), "x[1]"),
        (lambda: Data([1.0, 2.0], [1.0], [0.1, 0.2]), "lengths"),
        (lambda: make_model("triangle"), "triangle"),
    ],
)
def test_bad_configuration_names_the_field(make, field_name: str) -> None:
    with pytest.raises(ValueError, match=re.escape(field_name)):
        obj = make()
        # models build their parameters lazily: touching them validates the ranges
        getattr(obj, "params", None)


def test_defaults_match_the_paper() -> None:
    c = make_model("circle")
    assert c.names == ["x0", "y0", "r"]
    np.testing.assert_array_equal(c.low, [0.0, 0.0, 1.0])
    np.testing.assert_array_equal(c.high, [20.0, 30.0, 15.0])
    assert c.levels == Levels(1.0, 0.0, 0.1)
    s = make_model("square")
    assert s.names == ["x0", "y0", "half", "angle"]
    assert s.ndim == 4
    assert s.log_prior_volume == pytest.approx(math.log(20 * 30 * 12 * 90))


def test_unit_cube_round_trip() -> None:
    s = make_model("square")
    u = np.random.default_rng(0).random((50, 4))
    np.testing.assert_allclose(s.to_unit(s.from_unit(u)), u, atol=1e-12)
    th = s.sample_prior(1000, np.random.default_rng(1))
    assert np.all(th >= s.low) and np.all(th <= s.high)


def test_circle_inside_geometry() -> None:
    c = make_model("circle")
    theta = np.array([[10.0, 15.0, 3.0], [0.5, 0.5, 2.0]])
    x = np.array([10.0, 13.0, 13.01, 10.0, 12.1, 0.0, 2.5])
    y = np.array([15.0, 15.0, 15.0, 17.99, 17.1, 0.0, 0.5])
    ins = c.inside(theta, x, y)
    assert ins.shape == (2, 7)
    # centre, on the rim (edges included), just outside, inside near the top, 3.0 > d = 2.97?
    np.testing.assert_array_equal(ins[0], [True, True, False, True, True, False, False])
    # a circle sticking out of the field still covers field points near its centre
    np.testing.assert_array_equal(ins[1], [False, False, False, False, False, True, True])


def test_square_inside_geometry_with_rotation() -> None:
    s = make_model("square")
    h = 2.0
    axis = np.array([[10.0, 15.0, h, 0.0]])
    diamond = np.array([[10.0, 15.0, h, 45.0]])
    r2 = h * math.sqrt(2.0)
    x = np.array([11.9, 11.9, 10.0 + 0.99 * r2, 10.0 + 1.01 * r2, 10.0, 12.1])
    y = np.array([16.9, 17.1, 15.0, 15.0, 15.0 + 0.99 * r2, 15.0])
    np.testing.assert_array_equal(
        s.inside(axis, x, y)[0], [True, False, False, False, False, False]
    )
    # rotated by 45 degrees the corners point along the axes: (r2, 0) is just reachable
    np.testing.assert_array_equal(
        s.inside(diamond, x, y)[0], [False, False, True, False, True, True]
    )
    # 90-degree symmetry: angle and angle + 90 describe the same square
    rng = np.random.default_rng(2)
    th = s.sample_prior(200, rng)
    px, py = rng.uniform(0, 20, 300), rng.uniform(0, 30, 300)
    th90 = th.copy()
    th90[:, 3] += 90.0
    np.testing.assert_array_equal(s.inside(th, px, py), s.inside(th90, px, py))


def test_likelihood_against_hand_computation() -> None:
    lv = Levels(d_white=1.0, d_black=0.0, sigma=0.1)
    c = Circle(levels=lv)
    data = Data([10.0, 0.0, 10.5], [15.0, 0.0, 15.0], [0.93, 0.04, 0.2])
    theta = np.array([[10.0, 15.0, 1.0], [19.0, 29.0, 1.0]])

    def normal(v: float, mu: float) -> float:
        return -0.5 * math.log(2 * math.pi) - math.log(0.1) - 0.5 * ((v - mu) / 0.1) ** 2

    # hypothesis 0 covers readings 0 and 2 (white), not 1; hypothesis 1 covers none
    want0 = normal(0.93, 1.0) + normal(0.04, 0.0) + normal(0.2, 1.0)
    want1 = normal(0.93, 0.0) + normal(0.04, 0.0) + normal(0.2, 0.0)
    got = c.log_likelihood(theta, data)
    np.testing.assert_allclose(got, [want0, want1], rtol=1e-12)
    np.testing.assert_array_equal(c.predict(theta, data.x, data.y), [[1, 0, 1], [0, 0, 0]])
    # no data: the likelihood is 1 everywhere
    np.testing.assert_array_equal(c.log_likelihood(theta, Data.empty()), [0.0, 0.0])


def test_data_append_and_describe() -> None:
    d = Data.empty().append(1.0, 2.0, 0.5).append(3.0, 4.0, 0.1)
    assert len(d) == 2
    np.testing.assert_array_equal(d.x, [1.0, 3.0])
    desc = make_model("square").describe()
    assert desc["name"] == "square"
    assert [p["name"] for p in desc["params"]] == ["x0", "y0", "half", "angle"]
    assert desc["params"][3]["unit"] == "deg"
