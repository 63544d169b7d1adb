"""Simulated scene and sensor: geometry, point-spread function, seeded noise."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.scene import (
    FWHM_PER_SIGMA,
    CircleShape,
    Scene,
    Sensor,
    SquareShape,
    parse_shape,
)


def test_circle_inside_and_levels() -> None:
    s = Scene(CircleShape(10.0, 15.0, 3.0), d_white=0.8, d_black=0.2)
    x = np.array([10.0, 13.0, 13.01, 10.0, 0.0])
    y = np.array([15.0, 15.0, 15.0, 18.0, 0.0])
    assert s.shape.inside(x, y).tolist() == [True, True, False, True, False]
    assert s.level(x, y).tolist() == [0.8, 0.8, 0.2, 0.8, 0.2]
    assert s.level(10.0, 15.0).shape == ()


def test_square_rotation() -> None:
    sq = SquareShape(10.0, 15.0, 2.0, 45.0)
    # a 45-degree square reaches 2*sqrt(2) along the axes, and not 2.1 along the diagonal
    assert sq.inside(np.array([10.0 + 2.8]), np.array([15.0]))[0]
    assert not sq.inside(np.array([10.0 + 2.1 / math.sqrt(2)]) + 1.5, np.array([15.0 + 1.5]))[0]
    plain = SquareShape(10.0, 15.0, 2.0, 0.0)
    assert plain.inside(np.array([12.0, 12.0]), np.array([17.0, 17.01])).tolist() == [True, False]
    # symmetric under 90 degrees
    rng = np.random.default_rng(0)
    x, y = rng.uniform(5, 15, 500), rng.uniform(10, 20, 500)
    a, b = SquareShape(10, 15, 3, 20), SquareShape(10, 15, 3, 110)
    assert (a.inside(x, y) == b.inside(x, y)).all()


def _mc_fraction(shape, x: float, y: float, s: float, n: int = 400_000) -> tuple[float, float]:
    rng = np.random.default_rng(5)
    px = x + s * rng.standard_normal(n)
    py = y + s * rng.standard_normal(n)
    f = shape.inside(px, py).mean()
    return float(f), math.sqrt(max(f * (1 - f), 1e-12) / n)


@pytest.mark.parametrize(
    "shape",
    [CircleShape(10.0, 15.0, 3.0), SquareShape(10.0, 15.0, 2.5, 30.0)],
    ids=["circle", "square"],
)
def test_psf_closed_form_matches_monte_carlo(shape) -> None:
    width = 2.0
    scene = Scene(shape, psf_width=width)
    s = width / FWHM_PER_SIGMA
    assert scene.psf_sd == pytest.approx(s)
    points = [(10.0, 15.0), (12.5, 15.0), (13.0, 16.0), (7.0, 13.0), (16.0, 20.0), (10.0, 18.2)]
    x = np.array([p[0] for p in points])
    y = np.array([p[1] for p in points])
    f = scene.white_fraction(x, y)
    for (px, py), fi in zip(points, f, strict=True):
        mc, se = _mc_fraction(shape, px, py, s)
        assert abs(fi - mc) < 5 * se + 1e-4, (px, py, fi, mc)


def test_psf_limits() -> None:
    big = Scene(CircleShape(0.0, 0.0, 1000.0), psf_width=1.0)
    assert big.white_fraction(np.array([1000.0]), np.array([0.0]))[0] == pytest.approx(
        0.5, abs=1e-3
    )
    sq = Scene(SquareShape(0.0, 0.0, 100.0), psf_width=1.0)
    assert sq.white_fraction(np.array([100.0]), np.array([100.0]))[0] == pytest.approx(0.25)
    assert sq.white_fraction(np.array([0.0]), np.array([0.0]))[0] == pytest.approx(1.0)
    # a narrow PSF tends to the sharp edge
    sharp = Scene(CircleShape(10, 15, 3), psf_width=1e-4)
    x = np.array([12.9, 13.1])
    assert sharp.level(x, np.array([15.0, 15.0])).tolist() == pytest.approx([1.0, 0.0])


def test_noise_statistics_and_seeding() -> None:
    scene = Scene(CircleShape(10, 15, 3), sigma=0.1)
    n = 4000
    a = Sensor(scene, seed=11)
    values = np.array([a.read(10.0, 15.0) for _ in range(n)])
    assert abs(values.mean() - 1.0) < 5 * 0.1 / math.sqrt(n)
    # sd of the sample sd is about sigma / sqrt(2 n)
    assert abs(values.std(ddof=1) - 0.1) < 5 * 0.1 / math.sqrt(2 * n)
    b = Sensor(scene, seed=11)
    assert [b.read(10.0, 15.0) for _ in range(5)] == values[:5].tolist()
    c = Sensor(scene, seed=11, start_index=3)
    assert c.read(10.0, 15.0) == values[3]
    assert Sensor(scene, seed=12).read(10.0, 15.0) != values[0]


def test_parse_shape_and_errors() -> None:
    assert parse_shape("circle:1,2,3") == CircleShape(1, 2, 3)
    assert parse_shape("square:1,2,3,45") == SquareShape(1, 2, 3, 45)
    assert parse_shape("square:1,2,3") == SquareShape(1, 2, 3, 0)
    for bad in ("triangle:1,2,3", "circle:1,2", "circle:a,b,c", "circle"):
        with pytest.raises(ValueError, match="scene"):
            parse_shape(bad)
    with pytest.raises(ValueError, match="radius"):
        CircleShape(1, 2, -1)
    with pytest.raises(ValueError, match="psf_width"):
        Scene(CircleShape(1, 2, 3), psf_width=-1)
    with pytest.raises(ValueError, match="finite"):
        Scene(CircleShape(1, 2, 3), sigma=math.nan)
    d = Scene(SquareShape(1, 2, 3, 4)).describe()
    assert d["shape"] == "square" and d["params"] == {"x0": 1, "y0": 2, "half": 3, "angle": 4}


def test_calibration_patches_read_their_own_colour_on_top_of_the_shape() -> None:
    """The reference cards: a point sensor on one reads its level whatever lies under it; a
    footprint of FWHM 2.5 cm read at a card's centre sees only the card; a field reading's
    footprint (FWHM 3.5 cm) at the field's lower edge does not see the cards."""
    from ground.records import PATCHES
    from protocol.kinematics import Kinematics
    from sim.scene import DEFAULT_PATCHES, PATCH_RADIUS

    assert [(p.x, p.y, p.colour) for p in DEFAULT_PATCHES] == list(PATCHES)
    kin = Kinematics()
    for p in DEFAULT_PATCHES:
        assert kin.reachable(p.x, p.y)
        assert p.y + p.radius < 0.0  # off the field
    big = Scene(CircleShape(10.0, 2.0, 14.0), d_white=0.8, d_black=0.1)  # covers both cards
    wx, wy = DEFAULT_PATCHES[0].x, DEFAULT_PATCHES[0].y
    bx, by = DEFAULT_PATCHES[1].x, DEFAULT_PATCHES[1].y
    assert big.level(wx, wy) == 0.8 and big.level(bx, by) == 0.1
    assert big.patch_at(bx, by).colour == "black" and big.patch_at(10.0, 15.0) is None
    blur = dataclasses_replace(big, psf_width=2.5)
    assert blur.level(wx, wy) == pytest.approx(0.8, abs=1e-4)
    assert blur.level(bx, by) == pytest.approx(0.1, abs=1e-4)
    edge = Scene(CircleShape(10.0, 15.0, 3.0), psf_width=3.5)
    bare = dataclasses_replace(edge, patches=())
    x = np.linspace(0.0, 20.0, 41)
    assert np.max(np.abs(edge.level(x, np.zeros_like(x)) - bare.level(x, 0.0))) < 1e-3
    assert edge.level(wx, wy) > 0.99 and PATCH_RADIUS == 5.0
    assert edge.describe()["patches"][0] == {"x": wx, "y": wy, "colour": "white",
                                             "radius": 5.0}
    with pytest.raises(ValueError, match="white or black"):
        from sim.scene import ReferencePatch

        ReferencePatch(0.0, -10.0, "grey")


def dataclasses_replace(obj, **kw):
    import dataclasses

    return dataclasses.replace(obj, **kw)
