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
            "units": ["cm"] * 3, "sd": [1.0, 1.0, 0.5], "stop_reason": None,
            "mean": [10.0, 15.0, 4.0]}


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


@pytest.mark.slow
def test_mission_figures_still_writes_figure2_panels_and_convergence(tmp_path: Path) -> None:
    steps = [_step(0, (10.0, 15.0)), _step(1), _step(2), _step(3, None)]
    steps[-1]["stop_reason"] = "converged"
    paths = mission_figures(steps, READINGS, tmp_path, truth=TRUTH, levels=LEVELS,
                            tolerance=0.25)
    names = sorted(p.name for p in paths)
    assert "convergence.png" in names and "figure2_step000.png" in names
    for p in paths:
        assert p.read_bytes()[:8] == PNG


# --------------------------------------------------------------------------- figures that tell
# the truth (issue 14)


def _texts_extent(fig: Figure):
    """Union of the display extents (px) of every title, legend and label of ``fig``."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.transforms import Bbox

    FigureCanvasAgg(fig).draw()  # lay out (constrained) as a save does
    renderer = fig.canvas.get_renderer()
    boxes = []
    for ax in fig.axes:
        for t in (ax.title, ax._left_title, ax._right_title, ax.xaxis.label, ax.yaxis.label):
            if t.get_text():
                boxes.append(t.get_window_extent(renderer))
        leg = ax.get_legend()
        if leg is not None:
            boxes.append(leg.get_window_extent(renderer))
    if fig._suptitle is not None:
        boxes.append(fig._suptitle.get_window_extent(renderer))
    return Bbox.union(boxes)


def test_readings_are_coloured_by_value_with_a_colour_bar_and_the_estimate_is_drawn() -> None:
    from ground.views import plots

    fig = figure2(_step(), truth=TRUTH, readings=READINGS, levels=LEVELS)
    field = fig.axes[0]
    values = [c.get_array() for c in field.collections if c.get_array() is not None
              and len(c.get_array()) == len(READINGS)]
    assert values and list(values[0]) == [v for _x, _y, v in READINGS]
    labels = [a.get_ylabel() for a in fig.axes]
    assert "reading (sensor units)" in labels  # the field panel's colour bar
    legend = [t.get_text() for t in field.get_legend().get_texts()]
    assert "reading: white" not in legend and "reading (colour: value)" in legend
    assert "posterior mean circle" in legend and "95% credible band of the edge" in legend
    mean = [p for p in field.patches if p.get_linestyle() == "--"]
    assert len(mean) == 1 and np.allclose(mean[0].get_xy()[:, 0].mean(), 10.0, atol=0.2)
    # the true shape's swatch: white, on a grey legend (not white on white)
    handle = field.get_legend().legend_handles[legend.index("true shape")]
    assert handle.get_facecolor()[:3] == (1.0, 1.0, 1.0)
    assert field.get_legend().get_frame().get_facecolor()[:3] != (1.0, 1.0, 1.0)
    # the band is where the hypotheses disagree about a point being inside
    hyp = np.array([[10.0, 15.0, 4.0], [10.0, 15.0, 6.0]])
    gx, gy, frac = plots.inside_fraction("circle", hyp, ((0.0, 20.0), (0.0, 30.0)))
    xx, yy = np.meshgrid(gx, gy)
    d = np.hypot(xx - 10.0, yy - 15.0)
    assert np.array_equal(frac, np.where(d <= 4.0, 1.0, np.where(d <= 6.0, 0.5, 0.0)))


def test_the_map_title_names_the_criterion_that_chose_the_point() -> None:
    titles = {}
    for crit in ("entropy", "variance", "discriminate"):
        step = {**_step(), "criterion": crit}
        titles[crit] = figure2(step, readings=READINGS).axes[1].get_title()
    assert titles["entropy"].startswith("entropy map (chosen: 0.60 nats")
    assert "maximum entropy" in titles["entropy"]
    assert titles["variance"].startswith("information map") and "variance reduction" in \
        titles["variance"] and "entropy" not in titles["variance"]
    assert titles["discriminate"].startswith("model-discrimination map") and \
        "tell the models apart" in titles["discriminate"]
    final = figure2({**_step(chosen=None), "stop_reason": "converged"}, readings=READINGS)
    assert final.axes[0].get_title() == "3 readings: final state"
    assert "stopped: converged" in final.axes[1].get_title()


def test_nothing_is_clipped_from_a_saved_figure(tmp_path: Path) -> None:
    import matplotlib.image as mpimg

    path = tmp_path / "f.png"
    fig = figure2(_step(), path, truth=TRUTH, readings=READINGS, levels=LEVELS,
                  title="a long title", caption="scene circle:10,15,4 | seed 1 | mission m1")
    extent = _texts_extent(fig)
    height, width = mpimg.imread(path).shape[:2]
    scale = 110 / fig.dpi  # saved at 110 dpi
    assert height >= extent.height * scale and width >= extent.width * scale


@pytest.mark.slow
def test_captions_final_state_combined_figure_and_a_truncated_logs_title(tmp_path: Path) -> None:
    from matplotlib.figure import Figure as Fig

    from ground.views import plots

    caption = plots.caption_of(TRUTH, 7, "abc123")
    assert caption == "scene circle:10,15,4 | seed 7 | mission abc123"
    assert plots.caption_of(None, None, None) == "scene unknown | seed ? | mission ?"
    fig = figure2(_step(), caption=caption)
    assert fig._suptitle.get_text() == caption
    steps = [_step(0, (10.0, 15.0)), _step(1), _step(2), _step(3, None)]
    steps[-1]["stop_reason"] = "converged"
    assert plots.pick_steps(steps, READINGS, LEVELS)[-1] == 3  # the final state is drawn
    paths = mission_figures(steps, READINGS, tmp_path, truth=TRUTH, levels=LEVELS,
                            caption=caption, combined=True)
    names = [p.name for p in paths]
    assert "figure2_step003.png" in names and names[-1] == "figure2_combined.png"
    six = plots.combined_figure(steps, READINGS, truth=TRUTH, levels=LEVELS, caption=caption)
    assert isinstance(six, Fig)
    titled = [a.get_title() for a in six.axes if a.get_title()]
    assert [t[:2] for t in titled] == ["A:", "B:", "C:", "D:", "E:", "F:"]
    assert "final state" in titled[4]
    # a log cut before the mission stopped: its last step has no stop reason
    cut = [_step(0, (10.0, 15.0)), _step(1)]
    title = plots.convergence_figure(cut).axes[0].get_title()
    assert title == "circle: 1 readings, no stop: the log ends here" and "None" not in title
    assert "stop: converged" in plots.convergence_figure(steps).axes[0].get_title()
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
