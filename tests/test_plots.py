"""Figure 2 (ground.views.plots.figure2): a Figure returned, drawn on given Axes, saved."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from matplotlib.figure import Figure

from ground.views.plots import figure2, mission_figures

PNG = b"\x89PNG\r\n\x1a\n"


def _step(n: int = 3, chosen: tuple[float, float] | None = (7.5, 12.0)) -> dict:
    rng = np.random.default_rng(0)
    gx, gy = np.meshgrid(np.arange(0.5, 20.0, 1.0), np.arange(0.5, 30.0, 1.0))
    gx, gy = gx.ravel(), gy.ravel()
    hyp = np.column_stack([rng.uniform(8, 12, 20), rng.uniform(12, 18, 20),
                           rng.uniform(3, 5, 20)])
    info = np.exp(-((gx - 7.5) ** 2 + (gy - 12.0) ** 2) / 20.0)
    return {"n": n, "model": "circle", "hypotheses": hyp, "candidates_x": gx,
            "candidates_y": gy, "information": info, "n_coarse": len(gx), "chosen": chosen,
            "chosen_information": 0.6, "criterion": "entropy", "names": ["x0", "y0", "r"],
            "units": ["cm"] * 3, "sd": [1.0, 1.0, 0.5], "stop_reason": None}


READINGS = [(10.0, 15.0, 0.98), (3.0, 4.0, 0.02), (15.0, 25.0, -0.05)]
TRUTH = {"shape": "circle", "params": {"x0": 10.0, "y0": 15.0, "r": 4.0}}
LEVELS = {"d_white": 1.0, "d_black": 0.0}


def test_figure2_returns_a_figure_with_both_panels() -> None:
    fig = figure2(_step(), truth=TRUTH, readings=READINGS, levels=LEVELS, title="a step")
    assert isinstance(fig, Figure)
    titles = [ax.get_title() for ax in fig.axes]
    assert any("field and posterior hypotheses" in t for t in titles)
    assert any(t.startswith("entropy map (chosen: 0.60 nats") for t in titles)
    assert fig._suptitle.get_text() == "a step"


def test_figure2_draws_on_the_axes_it_is_given() -> None:
    fig = Figure()
    left, right = fig.subplots(1, 2)
    assert figure2(_step(), ax=left, readings=READINGS, levels=LEVELS) is fig
    assert "field" in left.get_title() and left.collections, "hypotheses and readings drawn"
    assert right.get_title() == "" and not right.collections, "the other Axes untouched"
    figure2(_step(), ax=right, panel="entropy")
    assert right.get_title().startswith("entropy map")
    grid = Figure()
    axes = grid.subplots(2, 2)
    for row, n in zip(axes, (1, 2), strict=True):
        assert figure2(_step(n), ax=row, truth=TRUTH) is grid
    assert axes[1, 0].get_title().startswith("2 readings")
    with pytest.raises(ValueError, match="panel"):
        figure2(_step(), ax=left, panel="both")
    with pytest.raises(ValueError, match="pair of Axes"):
        figure2(_step(), ax=[left])


def test_figure2_saves_when_given_a_path(tmp_path: Path) -> None:
    path = tmp_path / "deep" / "fig.png"
    fig = figure2(_step(chosen=None), path, truth=TRUTH, readings=READINGS)
    assert isinstance(fig, Figure)
    assert path.read_bytes()[:8] == PNG
    fig2 = Figure()
    ax = fig2.subplots()
    figure2(_step(), tmp_path / "one.png", ax=ax)
    assert (tmp_path / "one.png").read_bytes()[:8] == PNG


def test_mission_figures_still_writes_figure2_panels_and_convergence(tmp_path: Path) -> None:
    steps = [_step(0, (10.0, 15.0)), _step(1), _step(2), _step(3, None)]
    steps[-1]["stop_reason"] = "converged"
    paths = mission_figures(steps, READINGS, tmp_path, truth=TRUTH, levels=LEVELS,
                            tolerance=0.25)
    names = sorted(p.name for p in paths)
    assert "convergence.png" in names and "figure2_step000.png" in names
    for p in paths:
        assert p.read_bytes()[:8] == PNG


def test_calibration_readings_are_drawn_as_such_off_the_field(tmp_path: Path) -> None:
    readings = [*READINGS, (5.0, -10.0, 0.97), (15.0, -10.0, 0.04)]
    step = {**_step(5, chosen=(5.0, -10.0)), "calibration": True}
    fig = figure2(step, tmp_path / "f.png", readings=readings, levels=LEVELS, truth=TRUTH,
                  calibration=[False, False, False, True, True])
    field, entropy = fig.axes[0], fig.axes[1]
    assert field.get_ylim()[0] < -10.0 < 0.0 <= entropy.get_ylim()[0] + 1.0
    labels = field.get_legend_handles_labels()[1]
    assert "calibration reading: white" in labels and "calibration reading: black" in labels
    assert "next reading: calibration" in labels
    plain = figure2(_step(), readings=READINGS, levels=LEVELS)
    assert plain.axes[0].get_ylim()[0] > -2.0  # no calibration: the field's own limits


def test_predicted_versus_measured_draws_one_panel_per_fit(tmp_path: Path) -> None:
    from ground.views.plots import predicted_vs_measured

    v = np.array([0.1, 0.5, 0.9, 0.95])
    fits = [("footprint", v + 0.01, np.full(4, 0.1)), ("point", np.array([0, 0, 1, 1.0]),
                                                        np.full(4, 0.1))]
    fig = predicted_vs_measured(v, fits, tmp_path / "pvm.png", calibration=[0, 0, 0, 1],
                                checks=[{"n": 4, "p_value": 0.4, "ok": True},
                                        {"n": 4, "p_value": 1e-6, "ok": False}])
    assert len(fig.axes) == 2 and (tmp_path / "pvm.png").read_bytes().startswith(PNG)
    assert "MISFIT" in fig.axes[1].get_title() and "MISFIT" not in fig.axes[0].get_title()
