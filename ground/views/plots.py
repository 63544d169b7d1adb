"""Figures: the paper's Figure 2 for chosen steps, and the convergence of the posterior spread.

Figure 2 of Knuth, Erner & Frasso (2007): left, the black playing field with the white shape, the
K posterior hypotheses overlaid and crosses at past readings; right, the entropy map of the
candidate experiments (lighter = more expected information) with the chosen point marked.

Everything here works from plain data (a :class:`ground.mission.loop.Step` or the same fields as a
map, e.g. read back from a mission log), so figures can be redrawn without the simulator.
Matplotlib with the Agg backend, PNG files.  Lengths in cm, information in nats.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib import patches  # noqa: E402
from matplotlib.collections import PatchCollection  # noqa: E402

from ground.records import FIELD_X, FIELD_Y  # noqa: E402

HYP_COLOR = "#ff9f1c"
TRUTH_COLOR = "white"
CHOSEN_COLOR = "#e71d36"
CROSS_WHITE = "#2ec4b6"
CROSS_BLACK = "#ff4fa3"


def _get(obj: Any, key: str, default: Any = None) -> Any:
    if isinstance(obj, Mapping):
        return obj.get(key, default)
    return getattr(obj, key, default)


def shape_patch(model: str, params: Sequence[float], **kw: Any) -> patches.Patch:
    """A matplotlib patch for a circle (x0, y0, r) or a square (x0, y0, half, angle_deg)."""
    if model == "circle":
        x0, y0, r = params[:3]
        return patches.Circle((x0, y0), r, **kw)
    if model == "square":
        x0, y0, h, a = params[:4]
        t = math.radians(a)
        c, s = math.cos(t), math.sin(t)
        corners = [(x0 + c * u - s * v, y0 + s * u + c * v)
                   for u, v in ((-h, -h), (h, -h), (h, h), (-h, h))]
        return patches.Polygon(corners, closed=True, **kw)
    raise ValueError(f"plot: unknown model {model!r}")


def _truth_params(truth: Mapping[str, Any]) -> tuple[str, list[float]]:
    model = truth.get("model", truth.get("shape"))
    p = truth["params"]
    names = ("x0", "y0", "r") if model == "circle" else ("x0", "y0", "half", "angle")
    vals = [float(p[n]) for n in names] if isinstance(p, Mapping) else [float(v) for v in p]
    return str(model), vals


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


def _setup_field(ax: plt.Axes, fld: tuple[tuple[float, float], tuple[float, float]]) -> None:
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


def figure2(
    step: Any,
    path: str | os.PathLike,
    *,
    field: tuple[tuple[float, float], tuple[float, float]] = (FIELD_X, FIELD_Y),
    truth: Mapping[str, Any] | None = None,
    readings: Sequence[Sequence[float]] = (),
    levels: Mapping[str, float] | None = None,
    title: str | None = None,
) -> Path:
    """Draw the paper's Figure 2 pair for one step and save it as PNG; returns the path.

    ``step``: a Step (or map with its fields: n, model, hypotheses, candidates_x/_y,
    information (or entropy), n_coarse, chosen).  ``readings``: (x, y, value) of the readings
    taken before this step (cm).  ``truth``: ``{"model", "params"}`` of the true shape, if known.
    ``levels``: ``{"d_white", "d_black"}`` to colour the crosses by what they read.
    """
    n = int(_get(step, "n", 0))
    model = str(_get(step, "model", "circle"))
    hyp = np.asarray(_get(step, "hypotheses", np.empty((0, 3))), dtype=float)
    cx = np.asarray(_get(step, "candidates_x", []), dtype=float)
    cy = np.asarray(_get(step, "candidates_y", []), dtype=float)
    info = _get(step, "information", None)
    if info is None or len(info) == 0:
        ent = np.asarray(_get(step, "entropy", []), dtype=float)
        info = ent - (ent.min() if ent.size else 0.0)
    info = np.asarray(info, dtype=float)
    n_coarse = int(_get(step, "n_coarse", len(cx)) or len(cx))
    chosen = _get(step, "chosen", None)
    r, white = _readings_split(readings, levels)

    fig, (axl, axr) = plt.subplots(1, 2, figsize=(10.5, 7.2), constrained_layout=True)
    (fx0, fx1), (fy0, fy1) = field

    # ---- left: field, truth, hypotheses, past readings
    _setup_field(axl, field)
    axl.add_patch(patches.Rectangle((fx0, fy0), fx1 - fx0, fy1 - fy0, color="black", zorder=0))
    clip = patches.Rectangle((fx0, fy0), fx1 - fx0, fy1 - fy0, transform=axl.transData)
    if truth is not None:
        tm, tp = _truth_params(truth)
        t = shape_patch(tm, tp, facecolor=TRUTH_COLOR, edgecolor="none", zorder=1)
        axl.add_patch(t)
        t.set_clip_path(clip)
    if len(hyp):
        alpha = float(np.clip(40.0 / len(hyp), 0.25, 0.8))
        pc = PatchCollection([shape_patch(model, h) for h in hyp], facecolor="none",
                             edgecolor=HYP_COLOR, linewidth=0.8, alpha=alpha, zorder=2)
        axl.add_collection(pc)
        pc.set_clip_path(clip)
    if len(r):
        axl.scatter(r[~white, 0], r[~white, 1], marker="x", s=45, linewidths=1.8,
                    color=CROSS_BLACK, zorder=4, label="reading: black")
        axl.scatter(r[white, 0], r[white, 1], marker="x", s=45, linewidths=1.8,
                    color=CROSS_WHITE, zorder=4, label="reading: white")
    if chosen is not None:
        axl.scatter([chosen[0]], [chosen[1]], marker="o", s=70, facecolor=CHOSEN_COLOR,
                    edgecolor="white", linewidth=1.2, zorder=5, label="next reading")
    axl.plot([], [], color=HYP_COLOR, lw=1.2, label=f"{len(hyp)} posterior hypotheses")
    if truth is not None:
        axl.add_patch(patches.Rectangle((0, 0), 0, 0, facecolor="white", edgecolor="k",
                                        label="true shape"))
    axl.legend(loc="upper center", bbox_to_anchor=(0.5, -0.08), ncol=2, fontsize=8,
               frameon=False)
    axl.set_title(f"{n} reading{'s' if n != 1 else ''}: field and posterior hypotheses")

    # ---- right: entropy map of the coarse candidate grid
    _setup_field(axr, field)
    axr.add_patch(patches.Rectangle((fx0, fy0), fx1 - fx0, fy1 - fy0, color="black", zorder=0))
    if n_coarse >= 3:
        gx, gy, gi = cx[:n_coarse], cy[:n_coarse], info[:n_coarse]
        vmax = max(float(np.max(info)) if info.size else 0.0, 1e-3)
        cmap = plt.get_cmap("gray").with_extremes(bad="#3b4a6b")
        lat = _lattice(gx, gy)
        if lat is not None:
            x0, y0, dx, dy, img = lat
            grid = np.full(img.shape, np.nan)
            ix = np.round((gx - x0) / dx).astype(int)
            iy = np.round((gy - y0) / dy).astype(int)
            grid[iy, ix] = gi
            # one more cell on each side (nearest value) so the map reaches the field's edges
            grid = np.pad(grid, 1, mode="edge")
            im = axr.imshow(grid, origin="lower", cmap=cmap, vmin=0.0, vmax=vmax,
                            extent=(x0 - 1.5 * dx, x0 + dx * (grid.shape[1] - 1.5),
                                    y0 - 1.5 * dy, y0 + dy * (grid.shape[0] - 1.5)),
                            interpolation="nearest", zorder=1)
            im.set_clip_path(patches.Rectangle((fx0, fy0), fx1 - fx0, fy1 - fy0,
                                               transform=axr.transData))
        else:  # not a lattice (e.g. a hand-made candidate set): coloured dots
            im = axr.scatter(gx, gy, c=gi, cmap=cmap, vmin=0.0, vmax=vmax, s=12, zorder=1)
        cb = fig.colorbar(im, ax=axr, shrink=0.8, pad=0.02)
        cb.set_label("expected information of a reading (nats)")
        if len(cx) > n_coarse:
            axr.scatter(cx[n_coarse:], cy[n_coarse:], c=info[n_coarse:], cmap=cmap, vmin=0.0,
                        vmax=vmax, s=7, marker="s", edgecolors="#4da3ff", linewidths=0.4,
                        zorder=2, label="refined candidates")
    if len(r):
        axr.scatter(r[~white, 0], r[~white, 1], marker="x", s=30, linewidths=1.3,
                    color=CROSS_BLACK, zorder=3, label="reading: black")
        axr.scatter(r[white, 0], r[white, 1], marker="x", s=30, linewidths=1.3,
                    color=CROSS_WHITE, zorder=3, label="reading: white")
    if chosen is not None:
        x, y = chosen
        axr.scatter([x], [y], marker="o", s=60, facecolor=CHOSEN_COLOR, edgecolor="white",
                    linewidth=1.2, zorder=5, label="chosen point")
        span = 0.12 * (fx1 - fx0)
        sx = -1.0 if x > (fx0 + fx1) / 2 else 1.0  # arrows come from the field's inner side
        sy = -1.0 if y > (fy0 + fy1) / 2 else 1.0
        for dx, dy in ((sx * span, sy * span), (sx * span, -sy * span)):
            axr.annotate("", xy=(x, y), xytext=(x + dx, y + dy), zorder=5,
                         arrowprops={"arrowstyle": "->", "color": CHOSEN_COLOR, "lw": 1.8})
    axr.legend(loc="upper center", bbox_to_anchor=(0.5, -0.08), ncol=3, fontsize=8,
               frameon=False)
    ci = _get(step, "chosen_information", None)
    crit = _get(step, "criterion", "") or ""
    how = "; chosen by variance reduction" if crit == "variance" else ""
    sub = f" (chosen: {ci:.2f} nats{how})" if ci is not None and chosen is not None else ""
    axr.set_title(f"entropy map{sub}")
    if title:
        fig.suptitle(title)
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def convergence_plot(
    steps: Sequence[Any],
    path: str | os.PathLike,
    *,
    tolerance: float | None = None,
    title: str | None = None,
) -> Path:
    """Posterior sd of every parameter against the number of readings (log scale); PNG path."""
    if not steps:
        raise ValueError("plot: no steps to draw")
    names = list(_get(steps[0], "names"))
    units = list(_get(steps[0], "units", ["cm"] * len(names)))
    n = np.array([int(_get(s, "n")) for s in steps])
    sd = np.array([np.asarray(_get(s, "sd"), dtype=float) for s in steps])
    tols = [_get(s, "tolerances", None) for s in steps]
    fig, ax = plt.subplots(figsize=(7.5, 4.6), constrained_layout=True)
    for i, name in enumerate(names):
        (line,) = ax.plot(n, np.maximum(sd[:, i], 1e-4), marker="o", ms=3.5, lw=1.5,
                          label=f"{name} ({units[i]})")
        if units[i] != "cm" and all(t is not None for t in tols):
            t = np.array([np.asarray(v, dtype=float)[i] for v in tols])
            ax.plot(n, t, ls=":", lw=1.2, color=line.get_color(),
                    label=f"{name} tolerance ({units[i]})")
    if tolerance is not None:
        ax.axhline(tolerance, color="k", ls="--", lw=1, label=f"tolerance {tolerance:g} cm")
    ax.set_yscale("log")
    ax.set_xlabel("readings taken")
    ax.set_ylabel("posterior standard deviation")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    last = steps[-1]
    ax.set_title(title or f"{_get(last, 'model')}: {int(_get(last, 'n'))} readings, "
                 f"stop: {_get(last, 'stop_reason')}")
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def pick_steps(steps: Sequence[Any], readings: Sequence[Sequence[float]],
               levels: Mapping[str, float] | None) -> list[int]:
    """Indices of the steps to draw, in the spirit of the paper's A/C/E: after the first reading,
    right after the first white reading, half way from there to the end, and the last step that
    chose a point."""
    with_choice = [i for i, s in enumerate(steps) if _get(s, "chosen") is not None]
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
    return sorted(set(picks))


def mission_figures(
    steps: Sequence[Any],
    readings: Sequence[Sequence[float]],
    out_dir: str | os.PathLike,
    *,
    field: tuple[tuple[float, float], tuple[float, float]] = (FIELD_X, FIELD_Y),
    truth: Mapping[str, Any] | None = None,
    levels: Mapping[str, float] | None = None,
    tolerance: float | None = None,
    which: Sequence[int] | None = None,
) -> list[Path]:
    """Figure 2 for the chosen steps (by readings count ``which``, default :func:`pick_steps`)
    plus ``convergence.png``; returns the written paths."""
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
        paths.append(figure2(s, out / f"figure2_step{k:03d}.png", field=field, truth=truth,
                             readings=list(readings)[:k], levels=levels))
    paths.append(convergence_plot(steps, out / "convergence.png", tolerance=tolerance))
    return paths
