"""The paper's Figure 2 for a simulated mission: hypotheses, readings, entropy map, next point.

Runs a mission with :func:`ground.run_mission`, keeps its steps, and saves (in a new temporary
folder unless ``--out`` says where) one Figure 2 pair for the first step after the shape was
found, and a grid of three steps drawn on Axes of our own (``figure2(step, ax=...)``).

    python examples/figure2.py [--out DIR]
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from matplotlib.figure import Figure

from ground import (
    MissionConfig,
    SceneSource,
    StepRecorder,
    figure2,
    run_mission,
    simulated_scene,
)


def main(out: Path, *, seed: int = 3) -> list[Path]:
    """Run the mission, save the figures under ``out``; returns their paths."""
    scene = simulated_scene("square", (9.0, 14.0, 4.0, 25.0))  # x0, y0, half (cm), angle (deg)
    config = MissionConfig(model="square", seed=seed)
    steps = StepRecorder()
    result = run_mission(config, SceneSource(scene, seed=seed), [steps])
    readings = [(*m.point, m.value) for m in result.measurements]
    truth = scene.describe()
    levels = {"d_white": config.levels.d_white, "d_black": config.levels.d_black}
    chose = [s for s in steps.steps if s.chosen is not None]
    found = next((s for s in chose if any(r[2] > 0.5 for r in readings[:s.n])), chose[-1])

    # one pair, a Figure of its own, saved by figure2 itself
    one = out / f"figure2_step{found.n:03d}.png"
    figure2(found, one, truth=truth, readings=readings[:found.n], levels=levels,
            title=f"step {found.n}")

    # three steps on Axes of our own: first, the shape found, last
    picks = [chose[0], found, chose[-1]]
    fig = Figure(figsize=(10.5, 6.8 * len(picks)), layout="constrained")
    for row, step in zip(fig.subplots(len(picks), 2), picks, strict=True):
        figure2(step, ax=row, truth=truth, readings=readings[:step.n], levels=levels)
    grid = out / "figure2_steps.png"
    fig.savefig(grid, dpi=80)
    print(f"mission: {result.stop_reason} after {result.n_measurements} readings")
    print(f"saved 2 figures in {out}")
    return [one, grid]


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=None,
                        help="folder for the PNG files (default: a new temporary folder)")
    parser.add_argument("--seed", type=int, default=3, help="mission seed (default 3)")
    args = parser.parse_args()
    out_dir = args.out or Path(tempfile.mkdtemp(prefix="ii-figure2-"))
    out_dir.mkdir(parents=True, exist_ok=True)
    main(out_dir, seed=args.seed)
