"""The Foxglove layout shipped as ``deploy/foxglove/layout.json``: the panels that show a
mission, built with foxglove-sdk's layout types (:mod:`foxglove.layouts`).

Left, a 3D panel looking down on the field (frame ``field``): the black field, the true shape
(green, simulation only), the K posterior hypotheses (pale blue) and their mean (orange), the
readings so far (grey spheres, lighter = higher reading), the next point (red), the contingent
plan's points and branches (magenta, with ``--plan-depth`` > 1) and the sensor frame of the last
reading.  Middle, a second 3D panel with the entropy grid of the candidate
readings (colour map over the ``entropy`` field, nats), the readings and the next point.
Right, three plots over the readings count: the posterior sd of every parameter (cm; a
square's angle in degrees), the log evidence of circle and square (nats), and each reading's
value; below them the latest posterior numbers as raw JSON.

``python -m ground.views.layout`` rewrites the file; ``tests/test_schemas.py`` checks it is up
to date and names only topics the mission sends.
"""

from __future__ import annotations

import sys
from pathlib import Path

import foxglove.layouts as fl

from ground import records as R
from ground.views.display import FRAME

LAYOUT_FILE = Path(__file__).resolve().parents[2] / "deploy" / "foxglove" / "layout.json"
"""Where the layout is shipped (the repository's ``deploy/foxglove/``)."""

PARAMETERS = ("x0", "y0", "r", "half", "angle")
"""Parameters plotted (a circle's and a square's; a missing one draws nothing)."""

_SCENE = (R.TOPIC_FIELD, R.TOPIC_TRUTH, R.TOPIC_HYPOTHESES, R.TOPIC_READINGS, R.TOPIC_NEXT,
          R.TOPIC_PLAN)


def _top_down(distance: float = 0.55) -> fl.ThreeDeeCameraState:
    """A camera looking straight down on the field's centre (metres: cm / 100)."""
    cx = (R.FIELD_X[0] + R.FIELD_X[1]) / 200.0
    cy = (R.FIELD_Y[0] + R.FIELD_Y[1]) / 200.0
    return fl.ThreeDeeCameraState(distance=distance, perspective=False, phi=0.0,
                                  target=(cx, cy, 0.0), target_offset=(cx, cy, 0.0),
                                  theta_offset=0.0)


TRANSFORMS = fl.BaseRendererTransforms(label_size=0.01, axis_size=0.05)
"""Frame labels and axes sized for a 0.2 x 0.3 m field (metres; the viewers' defaults are
drawn many times the field's size)."""


def _three_d(title: str, topics: dict[str, fl.BaseRendererTopicSettings]) -> fl.ThreeDeePanel:
    return fl.ThreeDeePanel(title=title, config=fl.ThreeDeeConfig(
        follow_tf=FRAME, camera_state=_top_down(), topics=topics,
        scene=fl.BaseRendererSceneSettings(background_color="#303030", transforms=TRANSFORMS)))


def _series(topic_path: str, label: str) -> fl.PlotSeries:
    return fl.PlotSeries(value=topic_path, label=label)


def mission_layout() -> fl.Layout:
    """The layout: the field panel, the entropy panel, and the plots (see the module doc)."""
    visible = fl.BaseRendererSceneUpdateTopicSettings(visible=True)
    field_panel = _three_d("field, truth, hypotheses and readings", {
        **{t: visible for t in _SCENE}, R.TOPIC_ARM: fl.BaseRendererBaseSettings(visible=True)})
    entropy_panel = _three_d("entropy of the next reading", {
        R.TOPIC_FIELD: visible, R.TOPIC_READINGS: visible, R.TOPIC_NEXT: visible,
        R.TOPIC_ENTROPY: fl.BaseRendererGridTopicSettings(
            visible=True, color_mode="colormap", color_field="entropy", color_map="turbo",
            explicit_alpha=0.9),
    })
    n = f"{R.TOPIC_PLOT_POSTERIOR}.n"
    sd = fl.PlotPanel(title="posterior sd per parameter (cm, deg)", config=fl.PlotConfig(
        paths=[_series(f"{R.TOPIC_PLOT_POSTERIOR}.sd.{p}", p) for p in PARAMETERS],
        x_axis_val="custom", x_axis_path=fl.PlotXAxisPath(value=n),
        x_axis_label="readings", show_legend=True))
    evidence = fl.PlotPanel(title="log evidence (nats)", config=fl.PlotConfig(
        paths=[_series(f"{R.TOPIC_PLOT_POSTERIOR}.log_evidence.{m}", m)
               for m in R.COMPARE_MODELS],
        x_axis_val="custom", x_axis_path=fl.PlotXAxisPath(value=n),
        x_axis_label="readings", show_legend=True))
    readings = fl.PlotPanel(title="readings", config=fl.PlotConfig(
        paths=[_series(f"{R.TOPIC_PLOT_READING}.value", "value")], x_axis_val="custom",
        x_axis_path=fl.PlotXAxisPath(value=f"{R.TOPIC_PLOT_READING}.n"),
        x_axis_label="reading", show_legend=False))
    raw = fl.RawMessagesPanel(title="posterior now", config=fl.RawMessagesConfig(
        topic_path=R.TOPIC_PLOT_POSTERIOR))
    plots = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(content=sd), fl.SplitItem(content=evidence),
        fl.SplitItem(content=readings), fl.SplitItem(content=raw, proportion=0.7)])
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(content=field_panel, proportion=1.2),
        fl.SplitItem(content=entropy_panel, proportion=1.2),
        fl.SplitItem(content=plots, proportion=1.0)]))


def layout_json() -> str:
    """The layout file's text."""
    return mission_layout().to_json() + "\n"


def main() -> int:
    """``python -m ground.views.layout``: rewrite :data:`LAYOUT_FILE`."""
    LAYOUT_FILE.parent.mkdir(parents=True, exist_ok=True)
    LAYOUT_FILE.write_text(layout_json())
    print(LAYOUT_FILE)
    return 0


if __name__ == "__main__":
    sys.exit(main())


__all__ = ["LAYOUT_FILE", "PARAMETERS", "layout_json", "mission_layout"]
