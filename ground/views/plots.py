"""Figures: the paper's Figure 2 for chosen steps, and the convergence of the posterior spread.

Figure 2 of Knuth, Erner & Frasso (2007): left, the black playing field with the white shape, the
K posterior hypotheses overlaid and crosses at past readings; right, the entropy map of the
candidate experiments (lighter = more expected information) with the chosen point marked.

Everything here works from plain data (a :class:`ground.mission.loop.Step` or the same fields as a
map, e.g. read back from a mission log), so figures can be redrawn without the simulator.  Shapes
are drawn by their model class (:meth:`ground.science.models.Model.outlines`), so any registered
shape can be drawn.  Figures are made with :class:`matplotlib.figure.Figure` directly (no pyplot
state, no backend chosen here): :func:`figure2` returns its Figure, draws on Axes it is given,
and saves PNG files.  Lengths in cm, information in nats.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import matplotlib
import numpy as np
from matplotlib import patches
from matplotlib.axes import Axes
from matplotlib.collections import PolyCollection
from matplotlib.figure import Figure

from ground.records import FIELD_X, FIELD_Y, plan_nodes
from ground.science.models import model_class

HYP_COLOR = "#ff9f1c"
MEAN_COLOR = "#ffd166"
BAND_COLOR = "#ff9f1c"
TRUTH_COLOR = "white"
PLAN_COLOR = "#e040c0"
"""The contingent plan's points and branches (Figure 2's field panel)."""
CHOSEN_COLOR = "#e71d36"
CROSS_WHITE = "#2ec4b6"
CROSS_BLACK = "#ff4fa3"
READING_CMAP = "viridis"
"""Colour map of the readings' values (the colour bar says which value is which)."""
OUTLINE_POINTS = 96
"""Points on a curved outline (a circle's) in the figures."""
BAND_GRID_CM = 0.25
"""Spacing of the grid the credible band is computed on, cm."""
BAND = (0.025, 0.975)
"""The credible band: where between 2.5 % and 97.5 % of the posterior hypotheses hold the
point inside the shape (the edge's 95 % band)."""
LEGEND_FACE = "#bdbdbd"
"""Legend background: grey, so the white true-shape swatch shows."""

CRITERIA = {
    "entropy": ("entropy map", "by maximum entropy, eq. 14"),
    "variance": ("information map", "by variance reduction"),
    "discriminate": ("model-discrimination map", "to tell the models apart"),
}
"""Step criterion -> (what the right panel shows, how the point was chosen)."""

FieldRanges = tuple[tuple[float, float], tuple[float, float]]
Panel = Literal["field", "entropy"]


def _get(obj: Any, key: str, default: Any = None) -> Any:
    if isinstance(obj, Mapping):
        return obj.get(key, default)
    return getattr(obj, key, default)


def _shape_of(model: str) -> Any:
    try:
        return model_class(model)()
    except ValueError:
        raise ValueError(f"plot: unknown model {model!r}") from None


def shape_patch(model: str, params: Sequence[float], **kw: Any) -> patches.Patch:
    """A matplotlib patch (a closed polygon, cm) for one shape of a registered model, e.g. a
    circle (x0, y0, r) or a square (x0, y0, half, angle_deg); ``kw`` go to the patch."""
    xy = _shape_of(model).outline(params, OUTLINE_POINTS)
    return patches.Polygon(xy, closed=True, **kw)


def _truth_params(truth: Mapping[str, Any]) -> tuple[str, list[float]]:
    model = str(truth.get("model", truth.get("shape")))
    p = truth["params"]
    if isinstance(p, Mapping):
        vals = [float(p[n]) for n in _shape_of(model).names]
    else:
        vals = [float(v) for v in p]
    return model, vals


def _lattice(x: np.ndarray, y: np.ndarray
             ) -> tuple[float, float, float, float, np.ndarray] | None:
    """(x0, y0, dx, dy, empty image) if the points sit on a regular lattice (holes allowed)."""
    ux, uy = np.unique(np.round(x, 9)), np.unique(np.round(y, 9))
    if len(ux) < 2 or len(uy) < 2:
        return None
    dx, dy = float(np.min(np.diff(ux))), float(np.min(np.diff(uy)))
    ix, iy = (x - ux[0]) / dx, (y - uy[0]) / dy
    if max(np.max(np.abs(ix - np.round(ix))), np.max(np.abs(iy - np.round(iy)))) > 1e-3:
        return None
    nx, ny = int(np.round(ix).max()) + 1, int(np.round(iy).max()) + 1
    if nx * ny > 4 * len(x) + 16:
        return None
    return float(ux[0]), float(uy[0]), dx, dy, np.zeros((ny, nx))


def _setup_field(ax: Axes, fld: FieldRanges) -> None:
    (x0, x1), (y0, y1) = fld
    pad = 0.03 * max(x1 - x0, y1 - y0)
    ax.set_xlim(x0 - pad, x1 + pad)
    ax.set_ylim(y0 - pad, y1 + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("x (cm)")
    ax.set_ylabel("y (cm)")
    ax.set_facecolor("#d9d9d9")


def _readings_split(readings: Sequence[Sequence[float]], levels: Mapping[str, float] | None
                    ) -> tuple[np.ndarray, np.ndarray]:
    r = np.asarray(readings, dtype=float).reshape(-1, 3)
    if levels is None:
        white = np.zeros(len(r), bool)
    else:
        dw, db = float(levels["d_white"]), float(levels["d_black"])
        white = np.abs(r[:, 2] - dw) < np.abs(r[:, 2] - db)
    return r, white


def _calibration_mask(r: np.ndarray, calibration: Sequence[bool] | None) -> np.ndarray:
    if calibration is None:
        return np.zeros(len(r), bool)
    c = np.asarray(list(calibration)[:len(r)], dtype=bool)
    return np.concatenate([c, np.zeros(len(r) - len(c), bool)])


def _include_points(ax: Axes, fld: FieldRanges, points: np.ndarray) -> None:
    """Widen the limits of a field panel so that ``points`` (k, 2) off the field show."""
    if not len(points):
        return
    (x0, x1), (y0, y1) = fld
    pad = 0.03 * max(x1 - x0, y1 - y0) + 1.5
    ax.set_xlim(min(x0 - pad, points[:, 0].min() - pad), max(x1 + pad, points[:, 0].max() + pad))
    ax.set_ylim(min(y0 - pad, points[:, 1].min() - pad), max(y1 + pad, points[:, 1].max() + pad))


def _draw_calibration(ax: Axes, r: np.ndarray, cal: np.ndarray, white: np.ndarray,
                      s: float) -> list[Any]:
    """Calibration readings (reference patches off the field) as squares, white or black by
    what they read; returns the artists (for the legend)."""
    out: list[Any] = []
    for mask, colour, what in ((cal & white, CROSS_WHITE, "white"),
                               (cal & ~white, CROSS_BLACK, "black")):
        if mask.any():
            out.append(ax.scatter(r[mask, 0], r[mask, 1], marker="s", s=s, facecolor="none",
                                  edgecolor=colour, linewidths=1.6, zorder=4,
                                  label=f"calibration reading: {what}"))
    return out


def _field_rect(fld: FieldRanges, **kw: Any) -> patches.Rectangle:
    (fx0, fx1), (fy0, fy1) = fld
    return patches.Rectangle((fx0, fy0), fx1 - fx0, fy1 - fy0, **kw)


def _value_range(r: np.ndarray, levels: Mapping[str, float] | None) -> tuple[float, float]:
    """The colour scale of the readings: the levels (black .. white), widened to the values."""
    lo, hi = (0.0, 1.0) if levels is None else sorted(
        (float(levels["d_black"]), float(levels["d_white"])))
    if len(r):
        lo, hi = min(lo, float(np.min(r[:, 2]))), max(hi, float(np.max(r[:, 2])))
    return lo, hi


def _draw_readings(ax: Axes, r: np.ndarray, vrange: tuple[float, float], size: float) -> Any:
    """The readings so far, each a dot coloured by its value (the colour bar's scale)."""
    return ax.scatter(r[:, 0], r[:, 1], c=r[:, 2], cmap=READING_CMAP, vmin=vrange[0],
                      vmax=vrange[1], marker="o", s=size, edgecolors="white", linewidths=0.9,
                      zorder=4, label="reading (colour: value)")


def inside_fraction(model: str, hypotheses: np.ndarray, fld: FieldRanges,
                    spacing: float = BAND_GRID_CM) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The fraction of the posterior ``hypotheses`` (K, d) that put each point of a grid over
    the field (``spacing`` cm) inside the shape: x (nx,), y (ny,) in cm and the fraction
    (ny, nx).  Its 0.5 contour is where the posterior puts the edge; between
    :data:`BAND` lies the 95 % credible band of the edge."""
    (x0, x1), (y0, y1) = fld
    gx = np.arange(x0 + spacing / 2, x1, spacing)
    gy = np.arange(y0 + spacing / 2, y1, spacing)
    xx, yy = np.meshgrid(gx, gy)
    inside = _shape_of(model).inside(np.atleast_2d(hypotheses), xx.ravel(), yy.ravel())
    return gx, gy, inside.mean(axis=0).reshape(xx.shape)


def _draw_field(ax: Axes, step: Any, fld: FieldRanges, truth: Mapping[str, Any] | None,
                r: np.ndarray, vrange: tuple[float, float], cal: np.ndarray | None = None) -> None:
    """The left panel: field, true shape, posterior hypotheses with their mean and credible
    band, past readings coloured by value (calibration readings off the field as squares), next
    point."""
    cal = np.zeros(len(r), bool) if cal is None else cal
    rc = r
    r = r[~cal]
    n = int(_get(step, "n", 0))
    model = str(_get(step, "model", "circle"))
    hyp = np.asarray(_get(step, "hypotheses", np.empty((0, 3))), dtype=float)
    chosen = _get(step, "chosen", None)
    mean = _get(step, "mean", None)
    _setup_field(ax, fld)
    ax.add_patch(_field_rect(fld, color="black", zorder=0))
    clip = _field_rect(fld, transform=ax.transData)
    handles: list[Any] = []
    if truth is not None:
        tm, tp = _truth_params(truth)
        t = shape_patch(tm, tp, facecolor=TRUTH_COLOR, edgecolor="none", zorder=1)
        ax.add_patch(t)
        t.set_clip_path(clip)
        handles.append(patches.Patch(facecolor=TRUTH_COLOR, edgecolor="none",
                                     label="true shape"))
    if len(hyp):
        alpha = float(np.clip(20.0 / len(hyp), 0.12, 0.6))
        polys = _shape_of(model).outlines(hyp, OUTLINE_POINTS)
        pc = PolyCollection(list(polys), closed=True, facecolor="none", edgecolor=HYP_COLOR,
                            linewidth=0.6, alpha=alpha, zorder=2)
        ax.add_collection(pc)
        pc.set_clip_path(clip)
        handles.append(plt_line(HYP_COLOR, f"{len(hyp)} posterior hypotheses", lw=0.8))
        gx, gy, frac = inside_fraction(model, hyp, fld)
        if np.any((frac > BAND[0]) & (frac < BAND[1])):
            ax.contourf(gx, gy, frac, levels=[BAND[0], BAND[1]], colors=[BAND_COLOR],
                        alpha=0.25, zorder=2.5)
            ax.contour(gx, gy, frac, levels=list(BAND), colors=[BAND_COLOR], linewidths=0.9,
                       zorder=2.6)
            handles.append(patches.Patch(facecolor=BAND_COLOR, alpha=0.4, edgecolor=BAND_COLOR,
                                         label="95% credible band of the edge"))
    if mean is not None and len(hyp):
        mvals = list(mean.values()) if isinstance(mean, Mapping) else list(mean)
        m = shape_patch(model, mvals, facecolor="none", edgecolor=MEAN_COLOR, linewidth=2.2,
                        linestyle="--", zorder=3)
        ax.add_patch(m)
        m.set_clip_path(clip)
        handles.append(plt_line(MEAN_COLOR, f"posterior mean {model}", lw=2.2, ls="--"))
    if len(r):
        sc = _draw_readings(ax, r, vrange, 55)
        handles.append(sc)
        cb = ax.figure.colorbar(sc, ax=ax, shrink=0.8, pad=0.02)
        cb.set_label("reading (sensor units)")
    if cal.any():
        white = rc[:, 2] > 0.5 * (vrange[0] + vrange[1])
        handles += _draw_calibration(ax, rc, cal, white, 55)
    if chosen is not None:
        calib = bool(_get(step, "calibration", False))
        handles.append(ax.scatter([chosen[0]], [chosen[1]], marker="s" if calib else "o", s=70,
                                  facecolor=CHOSEN_COLOR, edgecolor="white", linewidth=1.2,
                                  zorder=5,
                                  label="next reading: calibration" if calib else "next reading"))
    nodes = plan_nodes(step) if chosen is not None else []
    if len(nodes) > 1:
        handles += _draw_plan(ax, nodes)
    off = [rc[cal, :2]]
    if chosen is not None:
        off.append(np.asarray([chosen], dtype=float))
    pts = np.concatenate(off)
    _include_points(ax, fld, pts[~_field_mask(fld, pts)])
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.08), ncol=2,
              fontsize=8, frameon=True, facecolor=LEGEND_FACE, edgecolor="none")
    what = "final state" if chosen is None else "field and posterior hypotheses"
    ax.set_title(f"{n} reading{'s' if n != 1 else ''}: {what}")


def _draw_plan(ax: Axes, nodes: Sequence[tuple[float, float, int, float]]) -> list[Any]:
    """The contingent plan's points below the root (hollow rings, more opaque the likelier the
    walk reaches them) and its branches (thin lines from each node to its children); returns
    the legend handles."""
    from matplotlib.collections import LineCollection

    segs = [[nodes[p][:2], (x, y)] for x, y, p, _ in nodes if 0 <= p < len(nodes)]
    ax.add_collection(LineCollection(segs, colors=PLAN_COLOR, linewidths=0.8, alpha=0.7,
                                     linestyles="--", zorder=4.5))
    below = np.array([(x, y, r) for x, y, p, r in nodes if p >= 0], dtype=float)
    colors = np.tile(matplotlib.colors.to_rgba(PLAN_COLOR), (len(below), 1))
    colors[:, 3] = 0.3 + 0.7 * np.clip(below[:, 2], 0.0, 1.0)
    ax.scatter(below[:, 0], below[:, 1], s=40, facecolor="none", edgecolor=colors,
               linewidth=1.4, zorder=4.6)
    depth = 1
    level = {0: 0}
    for i, (_, _, p, _) in enumerate(nodes):
        if p >= 0:
            level[i] = level[p] + 1
            depth = max(depth, level[i] + 1)
    return [ax.scatter([], [], s=40, facecolor="none", edgecolor=PLAN_COLOR, linewidth=1.4,
                       label=f"planned points ({len(nodes) - 1}, {depth} levels)")]


def plt_line(color: str, label: str, **kw: Any) -> Any:
    """A legend handle: a line of ``color``."""
    from matplotlib.lines import Line2D

    return Line2D([], [], color=color, label=label, **kw)


def _field_mask(fld: FieldRanges, pts: np.ndarray) -> np.ndarray:
    (x0, x1), (y0, y1) = fld
    pts = np.asarray(pts, dtype=float).reshape(-1, 2)
    return ((pts[:, 0] >= x0) & (pts[:, 0] <= x1) & (pts[:, 1] >= y0) & (pts[:, 1] <= y1))


def _draw_entropy(ax: Axes, step: Any, fld: FieldRanges, r: np.ndarray,
                  vrange: tuple[float, float], cal: np.ndarray | None = None) -> None:
    """The right panel: the expected information of a reading over the coarse candidate grid,
    refinements, readings and the chosen point; the title says the criterion that chose it
    (calibration readings are in the field panel only)."""
    if cal is not None:
        r = r[~cal]
    cx = np.asarray(_get(step, "candidates_x", []), dtype=float)
    cy = np.asarray(_get(step, "candidates_y", []), dtype=float)
    info = _get(step, "information", None)
    if info is None or len(info) == 0:
        ent = np.asarray(_get(step, "entropy", []), dtype=float)
        info = ent - (ent.min() if ent.size else 0.0)
    info = np.asarray(info, dtype=float)
    n_coarse = int(_get(step, "n_coarse", len(cx)) or len(cx))
    chosen = _get(step, "chosen", None)
    (fx0, fx1), (fy0, fy1) = fld
    _setup_field(ax, fld)
    ax.add_patch(_field_rect(fld, color="black", zorder=0))
    if n_coarse >= 3:
        gx, gy, gi = cx[:n_coarse], cy[:n_coarse], info[:n_coarse]
        vmax = max(float(np.max(info)) if info.size else 0.0, 1e-3)
        cmap = matplotlib.colormaps["gray"].with_extremes(bad="#3b4a6b")
        lat = _lattice(gx, gy)
        if lat is not None:
            x0, y0, dx, dy, img = lat
            grid = np.full(img.shape, np.nan)
            ix = np.round((gx - x0) / dx).astype(int)
            iy = np.round((gy - y0) / dy).astype(int)
            grid[iy, ix] = gi
            # one more cell on each side (nearest value) so the map reaches the field's edges
            grid = np.pad(grid, 1, mode="edge")
            im = ax.imshow(grid, origin="lower", cmap=cmap, vmin=0.0, vmax=vmax,
                           extent=(x0 - 1.5 * dx, x0 + dx * (grid.shape[1] - 1.5),
                                   y0 - 1.5 * dy, y0 + dy * (grid.shape[0] - 1.5)),
                           interpolation="nearest", zorder=1)
            im.set_clip_path(_field_rect(fld, transform=ax.transData))
        else:  # not a lattice (e.g. a hand-made candidate set): coloured dots
            im = ax.scatter(gx, gy, c=gi, cmap=cmap, vmin=0.0, vmax=vmax, s=12, zorder=1)
        cb = ax.figure.colorbar(im, ax=ax, shrink=0.8, pad=0.02)
        cb.set_label("expected information about the model (nats)"
                     if _get(step, "criterion", "") == "discriminate"
                     else "expected information of a reading (nats)")
        if len(cx) > n_coarse:
            ax.scatter(cx[n_coarse:], cy[n_coarse:], c=info[n_coarse:], cmap=cmap, vmin=0.0,
                       vmax=vmax, s=7, marker="s", edgecolors="#4da3ff", linewidths=0.4,
                       zorder=2, label="refined candidates")
    if len(r):
        _draw_readings(ax, r, vrange, 30)
    if chosen is not None and not bool(_field_mask(fld, np.asarray(chosen))[0]):
        chosen = None  # a calibration patch: drawn in the field panel
        ax.text(0.5, 0.98, "chosen: a calibration patch (see the field panel)",
                transform=ax.transAxes, ha="center", va="top", fontsize=8, color=CHOSEN_COLOR)
    if chosen is not None:
        x, y = chosen
        ax.scatter([x], [y], marker="o", s=60, facecolor=CHOSEN_COLOR, edgecolor="white",
                   linewidth=1.2, zorder=5, label="chosen point")
        span = 0.12 * (fx1 - fx0)
        sx = -1.0 if x > (fx0 + fx1) / 2 else 1.0  # arrows come from the field's inner side
        sy = -1.0 if y > (fy0 + fy1) / 2 else 1.0
        for dx, dy in ((sx * span, sy * span), (sx * span, -sy * span)):
            ax.annotate("", xy=(x, y), xytext=(x + dx, y + dy), zorder=5,
                        arrowprops={"arrowstyle": "->", "color": CHOSEN_COLOR, "lw": 1.8})
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.08), ncol=3, fontsize=8,
              frameon=False)
    ci = _get(step, "chosen_information", None)
    crit = str(_get(step, "criterion", "") or "entropy")
    what, how = CRITERIA.get(crit, (f"{crit} map", f"by {crit}"))
    if _get(step, "replayed", False):  # a takeover's fast replay: no inquiry at this step
        ax.set_title("replayed at a takeover: no inquiry\n(chosen: where its reading was "
                     "requested)")
    elif chosen is not None and ci is not None:
        ax.set_title(f"{what} (chosen: {ci:.2f} nats,\n{how})")
    elif chosen is None:
        ax.set_title(f"{what}\n(stopped: {_get(step, 'stop_reason', None) or 'no choice'})")
    else:
        ax.set_title(what)


def _save(fig: Figure, path: str | os.PathLike) -> Path:
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    # "tight": the saved image takes in every title, legend and colour bar (none clipped)
    fig.savefig(out, dpi=110, bbox_inches="tight", pad_inches=0.15)
    return out


def figure2(
    step: Any,
    path: str | os.PathLike | None = None,
    *,
    ax: Axes | Sequence[Axes] | None = None,
    panel: Panel | None = None,
    field: FieldRanges = (FIELD_X, FIELD_Y),
    truth: Mapping[str, Any] | None = None,
    readings: Sequence[Sequence[float]] = (),
    levels: Mapping[str, float] | None = None,
    title: str | None = None,
    caption: str | None = None,
    calibration: Sequence[bool] | None = None,
) -> Figure:
    """The paper's Figure 2 for one step: the field with the posterior hypotheses, the readings
    and the next point, and the entropy map of the candidates with the chosen point.

    ``step``: a Step (or map with its fields: n, model, hypotheses, candidates_x/_y,
    information (or entropy), n_coarse, chosen), e.g. ``Mission.step``.  ``readings``: (x, y,
    value) of the readings taken before this step (cm).  ``truth``: ``{"model", "params"}`` (or
    ``{"shape", "params"}``, as ``sim.scene.Scene.describe()`` gives) of the true shape, if known.
    ``levels``: ``{"d_white", "d_black"}`` to colour the crosses by what they read.  ``field``:
    its x and y ranges (cm).  ``calibration``: per reading, was it of a calibration reference
    patch (off the field); those are drawn as squares in the field panel, whose limits then
    take them in.

    Where it draws: ``ax=None`` makes a new Figure with both panels side by side; ``ax`` a pair
    of Axes draws the field panel on the first and the entropy map on the second; ``ax`` one
    Axes draws one panel, ``panel="field"`` (default) or ``"entropy"``.  ``title``: the
    figure's suptitle; ``caption`` (e.g. :func:`caption_of`) a line under it.  ``path``: also
    save the figure there as PNG (110 dpi; folders made).

    The field panel shows the readings as dots coloured by their value (with a colour bar),
    the K hypotheses, their posterior-mean shape (dashed) and the 95 % credible band of the
    edge (:func:`inside_fraction`); a step that stopped is titled "final state".  The right
    panel's title names the criterion that chose the point (maximum entropy, variance
    reduction, or telling the models apart).

    Returns the Figure drawn on (``ax``'s own figure when ``ax`` is given).
    """
    r = np.asarray(readings, dtype=float).reshape(-1, 3)
    vrange = _value_range(r, levels)
    cal = _calibration_mask(r, calibration)
    if ax is None:
        fig = Figure(figsize=(11.5, 7.6), layout="constrained")
        axl, axr = fig.subplots(1, 2)
        panels: list[tuple[Axes, Panel]] = [(axl, "field"), (axr, "entropy")]
    elif isinstance(ax, Axes):
        if panel not in (None, "field", "entropy"):
            raise ValueError(f"figure2: panel must be 'field' or 'entropy', got {panel!r}")
        panels = [(ax, panel or "field")]
        fig = ax.figure
    else:
        axes = list(np.asarray(ax, dtype=object).ravel())
        if len(axes) != 2 or not all(isinstance(a, Axes) for a in axes):
            raise ValueError("figure2: ax must be one Axes or a pair of Axes")
        panels = [(axes[0], "field"), (axes[1], "entropy")]
        fig = axes[0].figure
    for a, which in panels:
        if which == "field":
            _draw_field(a, step, field, truth, r, vrange, cal)
        else:
            _draw_entropy(a, step, field, r, vrange, cal)
    if title or caption:
        fig.suptitle("\n".join(t for t in (title, caption) if t), fontsize=10)
    if path is not None:
        _save(fig, path)
    return fig


def convergence_plot(
    steps: Sequence[Any],
    path: str | os.PathLike,
    *,
    tolerance: float | None = None,
    title: str | None = None,
    caption: str | None = None,
) -> Path:
    """:func:`convergence_figure` saved as a PNG at ``path``; the path."""
    return _save(convergence_figure(steps, tolerance=tolerance, title=title, caption=caption),
                 path)


def convergence_figure(
    steps: Sequence[Any],
    *,
    tolerance: float | None = None,
    title: str | None = None,
    caption: str | None = None,
) -> Figure:
    """Posterior sd of every parameter against the number of readings (log scale): one line
    per model and parameter.  A log that ends before the mission stopped (a crash) is titled
    so, not "stop: None"."""
    if not steps:
        raise ValueError("plot: no steps to draw")
    # one series per (model, parameter): a --model auto mission fits its models in turn
    series: dict[tuple[str, str], tuple[str, list[int], list[float], list[float | None]]] = {}
    for st in steps:
        names = list(_get(st, "names"))
        units = list(_get(st, "units", ["cm"] * len(names)))
        tols = _get(st, "tolerances", None)
        for i, name in enumerate(names):
            key = (str(_get(st, "model")), name)
            unit, ns, sds, ts = series.setdefault(key, (units[i], [], [], []))
            ns.append(int(_get(st, "n")))
            sds.append(float(np.asarray(_get(st, "sd"), dtype=float)[i]))
            ts.append(None if tols is None else float(np.asarray(tols, dtype=float)[i]))
    several = len({model for model, _name in series}) > 1
    fig = Figure(figsize=(7.5, 4.6), layout="constrained")
    ax = fig.subplots()
    for (model, name), (unit, ns, sds, ts) in series.items():
        tag = f" [{model}]" if several else ""
        (line,) = ax.plot(ns, np.maximum(sds, 1e-4), marker="o", ms=3.5, lw=1.5,
                          label=f"{name} ({unit}){tag}")
        if unit != "cm" and all(t is not None for t in ts):
            ax.plot(ns, ts, ls=":", lw=1.2, color=line.get_color(),
                    label=f"{name} tolerance ({unit}){tag}")
    if tolerance is not None:
        ax.axhline(tolerance, color="k", ls="--", lw=1, label=f"tolerance {tolerance:g} cm")
    ax.set_yscale("log")
    ax.set_xlabel("readings taken")
    ax.set_ylabel("posterior standard deviation")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    last = steps[-1]
    reason = _get(last, "stop_reason")
    end = f"stop: {reason}" if reason else "no stop: the log ends here"
    ax.set_title(title or f"{_get(last, 'model')}: {int(_get(last, 'n'))} readings, {end}")
    if caption:
        fig.suptitle(caption, fontsize=9)
    return fig


def pick_steps(steps: Sequence[Any], readings: Sequence[Sequence[float]],
               levels: Mapping[str, float] | None) -> list[int]:
    """Indices of the steps to draw, in the spirit of the paper's A/C/E: after the first reading,
    right after the first white reading, half way from there to the end, the last step that
    chose a point, and the final state (the step that stopped, every reading in)."""
    with_choice = [i for i, s in enumerate(steps) if _get(s, "chosen") is not None]
    final = [len(steps) - 1] if steps and _get(steps[-1], "chosen") is None else []
    if not with_choice:
        return [len(steps) - 1] if steps else []
    r, white = _readings_split(readings, levels)
    picks = [with_choice[0]]
    if len(with_choice) > 1:
        picks.append(with_choice[1])
    if white.any():
        first_white_n = int(np.flatnonzero(white)[0]) + 1  # readings taken when it was seen
        idx = [i for i in with_choice if int(_get(steps[i], "n")) >= first_white_n]
        if idx:
            picks.append(idx[0])
            picks.append(idx[len(idx) // 2])
    picks.append(with_choice[-1])
    return sorted(set(picks + final))


def caption_of(scene: Mapping[str, Any] | None, seed: int | None,
               mission_id: str | None) -> str:
    """A figure's caption: the scene (true shape and parameters, when known), the seed and the
    mission id."""
    parts = []
    if scene and scene.get("params"):
        shape = scene.get("shape", scene.get("model"))
        params = scene["params"]
        vals = params.values() if isinstance(params, Mapping) else params
        parts.append(f"scene {shape}:" + ",".join(f"{float(v):g}" for v in vals))
    else:
        parts.append("scene unknown")
    parts.append(f"seed {seed}" if seed is not None else "seed ?")
    parts.append(f"mission {mission_id}" if mission_id else "mission ?")
    return " | ".join(parts)


def combined_figure(steps: Sequence[Any], readings: Sequence[Sequence[float]],
                    path: str | os.PathLike | None = None, *,
                    field: FieldRanges = (FIELD_X, FIELD_Y),
                    truth: Mapping[str, Any] | None = None,
                    levels: Mapping[str, float] | None = None,
                    caption: str | None = None) -> Figure:
    """The paper's Figure 2 as one six-panel figure: three steps (the first, one half way and
    the final one, as its panels A-F), each a field panel and its map side by side.  ``steps``:
    the mission's steps (three are chosen from them).  Returns the Figure (saved at ``path``
    when given)."""
    if not steps:
        raise ValueError("plot: no steps to draw")
    idx = sorted({0, len(steps) // 2, len(steps) - 1})
    fig = Figure(figsize=(11.5, 7.2 * len(idx)), layout="constrained")
    rows = np.atleast_2d(fig.subplots(len(idx), 2))
    for row, i in zip(rows, idx, strict=True):
        k = int(_get(steps[i], "n"))
        figure2(steps[i], ax=row, field=field, truth=truth, readings=list(readings)[:k],
                levels=levels)
    letters = "ABCDEF"
    for j, a in enumerate(rows.ravel()):
        a.set_title(f"{letters[j]}: {a.get_title()}", loc="center")
    if caption:
        fig.suptitle(caption, fontsize=11)
    if path is not None:
        _save(fig, path)
    return fig


def mission_figures(
    steps: Sequence[Any],
    readings: Sequence[Sequence[float]],
    out_dir: str | os.PathLike,
    *,
    field: FieldRanges = (FIELD_X, FIELD_Y),
    truth: Mapping[str, Any] | None = None,
    levels: Mapping[str, float] | None = None,
    tolerance: float | None = None,
    which: Sequence[int] | None = None,
    progress: Callable[[int, int, Path], None] | None = None,
    caption: str | None = None,
    calibration: Sequence[bool] | None = None,
    combined: bool = False,
) -> list[Path]:
    """Figure 2 for the chosen steps (by readings count ``which``, default :func:`pick_steps`:
    the final state included) plus ``convergence.png`` (and, with ``combined``,
    ``figure2_combined.png``: :func:`combined_figure`); returns the written paths.
    ``caption``: a line on every figure (:func:`caption_of`).  ``progress(i, total, path)`` is
    called after each file (i = 1, 2, ...).  ``calibration``: per reading, was it of a
    calibration patch (see :func:`figure2`)."""
    out = Path(out_dir)
    if which is None:
        idx = pick_steps(steps, readings, levels)
    else:
        want = set(int(w) for w in which)
        idx = [i for i, s in enumerate(steps) if int(_get(s, "n")) in want]
    paths = []
    for i in idx:
        s = steps[i]
        k = int(_get(s, "n"))
        png = out / f"figure2_step{k:03d}.png"
        figure2(s, png, field=field, truth=truth, readings=list(readings)[:k], levels=levels,
                caption=caption,
                calibration=None if calibration is None else list(calibration)[:k])
        paths.append(png)
        if progress is not None:
            progress(len(paths), len(idx) + 1 + combined, png)
    paths.append(convergence_plot(steps, out / "convergence.png", tolerance=tolerance,
                                  caption=caption))
    if progress is not None:
        progress(len(paths), len(idx) + 1 + combined, paths[-1])
    if combined:
        paths.append(out / "figure2_combined.png")
        combined_figure(steps, readings, paths[-1], field=field, truth=truth, levels=levels,
                        caption=caption)
        if progress is not None:
            progress(len(paths), len(idx) + 2, paths[-1])
    return paths


def predicted_vs_measured(
    values: Sequence[float],
    fits: Sequence[tuple[str, Sequence[float], Sequence[float]]],
    path: str | os.PathLike | None = None,
    *,
    calibration: Sequence[bool] | None = None,
    checks: Sequence[Mapping[str, Any] | None] | None = None,
    title: str | None = None,
) -> Figure:
    """Measured readings against the readings the posterior predicts, one panel per fit.

    ``values``: the m readings (reading units); ``fits``: ``(label, mean, sd)`` per panel, the
    posterior predictive mean and sd of each reading
    (:func:`ground.science.check.predictive_moments`); a model that fits puts the points on the
    diagonal within their error bars.  ``calibration``: per reading, a calibration-patch
    reading (drawn as squares); ``checks``: per fit, its model check
    (:meth:`ground.science.check.ModelCheck.to_dict`), whose p-value goes in the panel title.
    Saves a PNG at ``path`` (110 dpi) when given; returns the Figure.
    """
    v = np.asarray(values, dtype=float)
    cal = _calibration_mask(v.reshape(-1, 1).repeat(3, 1), calibration)
    fig = Figure(figsize=(4.2 * len(fits) + 0.4, 4.4), layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(fits), sharex=True, sharey=True))
    lo = min(float(v.min()), *(float(np.min(m)) for _, m, _ in fits)) - 0.1
    hi = max(float(v.max()), *(float(np.max(m)) for _, m, _ in fits)) + 0.1
    for k, (ax, (label, mean, sd)) in enumerate(zip(axes, fits, strict=True)):
        mean, sd = np.asarray(mean, dtype=float), np.asarray(sd, dtype=float)
        ax.plot([lo, hi], [lo, hi], color="0.5", lw=1, ls="--", zorder=1)
        for mask, marker, what in ((~cal, "o", "field reading"),
                                   (cal, "s", "calibration reading")):
            if mask.any():
                ax.errorbar(mean[mask], v[mask], xerr=2 * sd[mask], fmt=marker, ms=4.5,
                            color="#1f5aa6" if marker == "o" else "#e07b00", ecolor="0.7",
                            elinewidth=1, capsize=0, zorder=2, label=what)
        check = None if checks is None else checks[k]
        sub = ""
        if check and check.get("n"):
            sub = (f"\nmodel check p = {check['p_value']:.2g}"
                   + ("" if check.get("ok", True) else ": MISFIT"))
        ax.set_title(f"{label}{sub}", fontsize=10)
        ax.set_xlabel("predicted reading (posterior mean ± 2 sd)")
        ax.set_xlim(lo, hi)
        ax.set_ylim(lo, hi)
        ax.set_aspect("equal")
        ax.grid(True, alpha=0.3)
    axes[0].set_ylabel("measured reading")
    axes[0].legend(fontsize=8, loc="upper left")
    if title:
        fig.suptitle(title)
    if path is not None:
        _save(fig, path)
    return fig

