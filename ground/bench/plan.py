"""``ii bench plan``: what a contingent plan costs the ground (issue 13).

Missions on seeded scenes from the prior plan ``--depth`` readings ahead while the emulated edge
tells every reading before it goes on (``edge_lag=1``, :func:`ground.mission.loop.run_planned`):
the receding horizon of a link that holds.  Each reading then prunes the branches not taken, and
the ground, after its full inference, keeps the surviving subtree (when the full posterior still
values its next node) and extends its leaves by one level: an *extension* adds ``2^(D-1)``
leaves to a binary plan.  Printed per scene and over all: the number of extensions, the median,
90th percentile and maximum compute of one extension (wall clock and this process's CPU, s), the
median compute of the same missions' ordinary steps (inference + inquiry, wall clock and CPU,
s), and their ratios; also the fresh plans (a whole tree of ``2^D - 1`` nodes, made when the
plan was replaced or the walk had left it).  The machine's load moves the wall-clock figures;
the ratios compare two things measured in the same process at the same time.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ground.bench.measurements import bench_scene, scene_seed
from ground.mission.config import MissionConfig
from ground.mission.loop import StepRecorder, run_mission
from ground.mission.sources import SceneSource
from ground.records import N_LIVE, PLAN_MAX_DEPTH, TOLERANCE_CM
from ground.science.models import Levels


@dataclass(frozen=True)
class PlanBenchConfig:
    """Options of ``ii bench plan``: ``scenes`` from the prior (circle; scene i's seed is
    :func:`ground.bench.measurements.scene_seed` of ``seed`` and i), plan ``depth`` (2 to
    ``PLAN_MAX_DEPTH``), nested-sampling ``n_live``, stopping ``tolerance_cm`` (cm), and an
    optional ``json_path`` for the per-step rows."""

    scenes: int = 3
    seed: int = 0
    depth: int = 4
    n_live: int = N_LIVE
    tolerance_cm: float = TOLERANCE_CM
    json_path: Path | None = None

    def __post_init__(self) -> None:
        if self.scenes < 1:
            raise ValueError(f"--scenes must be >= 1, got {self.scenes}")
        if not 2 <= self.depth <= PLAN_MAX_DEPTH:
            raise ValueError(f"--depth must be 2 to {PLAN_MAX_DEPTH}, got {self.depth}")
        if self.n_live < 10:
            raise ValueError(f"--n-live must be >= 10, got {self.n_live}")
        if not self.tolerance_cm > 0:
            raise ValueError(f"--tolerance must be > 0 cm, got {self.tolerance_cm}")


def step_rows(steps: list[Any]) -> list[dict[str, Any]]:
    """One row per step that made a plan: readings ``n``, its nodes, how many are new (not in
    an earlier plan), ``kind`` (``extension``: a kept subtree grown by new leaves; ``fresh``:
    all new), the plan's compute (``plan_s`` wall, ``plan_cpu_s`` CPU) and the step's ordinary
    compute ``step_s`` (inference + inquiry, wall), seconds."""
    seen: set[int] = set()
    rows = []
    for s in steps:
        if s.plan is None:
            continue
        keys = [n.key for n in s.plan.nodes]
        new = sum(1 for k in keys if k not in seen)
        seen.update(keys)
        rows.append({"n": s.n, "nodes": len(keys), "new": new,
                     "kind": "fresh" if new == len(keys) else "extension",
                     "plan_s": s.plan_s, "plan_cpu_s": s.plan_cpu_s,
                     "step_s": s.inference_s + s.inquiry_s, "step_cpu_s": s.step_cpu_s})
    return rows


def _figures(rows: list[dict[str, Any]], leaves: int, steps_s: list[float],
             steps_cpu_s: list[float]) -> str:
    ext = [r for r in rows if r["kind"] == "extension" and r["new"] == leaves]
    fresh = [r for r in rows if r["kind"] == "fresh" and r["new"] > 1]
    med_step = float(np.median(steps_s)) if steps_s else float("nan")
    med_cpu = float(np.median(steps_cpu_s)) if steps_cpu_s else float("nan")
    parts = []
    if ext:
        wall = np.array([r["plan_s"] for r in ext])
        cpu = np.array([r["plan_cpu_s"] for r in ext])
        parts.append(f"extensions of {leaves} leaves: {len(ext)}, wall median "
                     f"{np.median(wall):.3f} s (p90 {np.percentile(wall, 90):.3f}, max "
                     f"{wall.max():.3f}), CPU median {np.median(cpu):.3f} s (max "
                     f"{cpu.max():.3f}); ordinary step median {med_step:.3f} s wall, "
                     f"{med_cpu:.3f} s CPU; ratio {np.median(wall) / med_step:.2f} wall, "
                     f"{np.median(cpu) / med_cpu:.2f} CPU")
    else:
        parts.append(f"no extension of {leaves} leaves; ordinary step median {med_step:.3f} s")
    if fresh:
        fw = np.array([r["plan_s"] for r in fresh])
        parts.append(f"fresh plans: {len(fresh)}, wall median {np.median(fw):.3f} s "
                     f"({np.median([r['new'] for r in fresh]):.0f} nodes)")
    return "; ".join(parts)


def run(config: PlanBenchConfig) -> int:
    """Run the benchmark and print its figures; exit code 0."""
    leaves = 2 ** (config.depth - 1)
    print(f"# {config.scenes} circle scenes from the prior (base seed {config.seed}), plan depth "
          f"{config.depth}, the edge telling each reading (edge lag 1), tolerance "
          f"{config.tolerance_cm} cm, n_live {config.n_live}, {os.cpu_count()} cpus")
    all_rows: list[dict[str, Any]] = []
    all_steps: list[float] = []
    all_cpu: list[float] = []
    for i in range(config.scenes):
        seed = scene_seed(config.seed, i)
        scene = bench_scene("circle", seed, Levels(), None)
        cfg = MissionConfig(seed=seed, n_live=config.n_live, tolerance_cm=config.tolerance_cm,
                            compare_models=("circle",), plan_depth=config.depth)
        rec = StepRecorder()
        res = run_mission(cfg, SceneSource(scene, seed=seed), [rec], edge_lag=1)
        rows = step_rows(rec.steps)
        steps_s = [s.inference_s + s.inquiry_s for s in rec.steps]
        steps_cpu = [s.step_cpu_s for s in rec.steps]
        for r in rows:
            r["scene"] = i
        all_rows += rows
        all_steps += steps_s
        all_cpu += steps_cpu
        print(f"scene {i + 1}/{config.scenes} {scene.describe()['params']}: "
              f"{res.n_measurements} readings, {res.stop_reason}; "
              f"{_figures(rows, leaves, steps_s, steps_cpu)}", flush=True)
    print(f"all: {_figures(all_rows, leaves, all_steps, all_cpu)}")
    if config.json_path is not None:
        config.json_path.write_text(json.dumps({"config": {**asdict(config), "json_path": str(
            config.json_path)}, "rows": all_rows}, indent=1) + "\n")
    return 0


__all__ = ["PlanBenchConfig", "run", "step_rows"]
