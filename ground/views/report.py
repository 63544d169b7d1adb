"""``ii report``: the mission's figures from its MCAP log alone (no simulator, no re-run).

Reads the logged steps and readings (:func:`ground.logs.reader.load_mission`, which also works
on a log cut short by a crash, and on logs in old spellings) and draws, with the mission helper's
:mod:`ground.views.plots`, the paper's Figure 2 panels for a few steps and the convergence plot,
plus ``log_info.json`` (what ``ii log info --json`` prints).  Lengths in cm, information in nats.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Sequence
from pathlib import Path

from ground.logs.info import info_dict
from ground.logs.reader import load_mission
from ground.records import FIELD_X, FIELD_Y, reading_point


def write_report(path: str | os.PathLike, out_dir: str | os.PathLike,
                 which: Sequence[int] | None = None,
                 progress: Callable[[int, int, Path], None] | None = None,
                 combined: bool = False) -> list[Path]:
    """Write Figure 2 PNGs (steps ``which`` by readings count, default a representative few),
    ``convergence.png`` and ``log_info.json`` into ``out_dir``; returns the paths written.
    ``progress(i, total, path)``: called after each figure; ``combined``: also the six-panel
    ``figure2_combined.png``.  Every figure is captioned with the scene, seed and mission id.

    Raises ``ValueError`` if the log holds no step.
    """
    from ground.views import plots

    log = load_mission(path)
    if not log.steps:
        raise ValueError(f"report: {path} holds no mission step to draw")
    cfg = log.config or {}
    fld = cfg.get("field") or {"x": FIELD_X, "y": FIELD_Y}
    field = ((float(fld["x"][0]), float(fld["x"][1])), (float(fld["y"][0]), float(fld["y"][1])))
    readings = [(*reading_point(r), float(r["value"])) for r in log.readings]
    truth = log.scene if isinstance(log.scene, dict) and log.scene.get("params") else None
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = plots.mission_figures(
        log.steps, readings, out, field=field, truth=truth, levels=cfg.get("levels"),
        tolerance=cfg.get("tolerance_cm"), which=which, progress=progress, combined=combined,
        caption=plots.caption_of(truth, cfg.get("seed"), log.mission_id),
        calibration=[bool((r.get("extras") or {}).get("calibration")) for r in log.readings],
    )
    info = out / "log_info.json"
    info.write_text(json.dumps(info_dict(Path(path)), indent=2,
                               default=lambda o: o.hex() if isinstance(o, bytes) else str(o)))
    return [*paths, info]
