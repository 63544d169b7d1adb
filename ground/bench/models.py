"""``ii bench models``: does ``--model auto`` name the true shape, and at what price in readings?

For ``scenes`` circle scenes and as many square scenes drawn from the priors (scene ``i`` of a
shape: seed ``seed + i``, the mission's seed too), a ``--model auto`` mission and a mission of
the true model (``--model <true>``, the default stopping rule) run on the same scene with the
same seed.  Printed per scene: the model auto named, whether it was decided, its verdict, the
readings of both and the extra readings of auto; then per shape and overall the fraction named
right (decided or not), the fraction decided, and the median, mean and maximum of the extra
readings.  Figures, not asserts.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ground.mission.auto import run_mission
from ground.mission.config import MissionConfig
from ground.mission.sources import SceneSource, prior_scene
from ground.records import COMPARE_MODELS, MODEL_AUTO
from ground.science.models import Levels


@dataclass(frozen=True)
class ModelsBenchConfig:
    """scenes: scenes per shape; seed: scene ``i`` uses ``seed + i``; decide_nats: the lead
    auto waits for (0: its default); json_path: also write every row there; shapes: the true
    shapes to draw scenes of."""

    scenes: int = 20
    seed: int = 0
    decide_nats: float = 0.0
    json_path: Path | None = None
    shapes: tuple[str, ...] = COMPARE_MODELS

    def __post_init__(self) -> None:
        if self.scenes < 1:
            raise ValueError("--scenes must be >= 1")
        bad = [s for s in self.shapes if s not in COMPARE_MODELS]
        if bad or not self.shapes:
            raise ValueError(f"--shapes: choose from {', '.join(COMPARE_MODELS)}, got "
                             f"{', '.join(self.shapes) or 'none'}")


def _one(shape: str, i: int, config: ModelsBenchConfig) -> dict[str, Any]:
    seed = config.seed + i
    scene = prior_scene(shape, seed, Levels())
    base = MissionConfig(seed=seed, scene=scene.describe(), decide_models=config.decide_nats)
    t0 = time.perf_counter()
    auto = run_mission(dataclasses.replace(base, model=MODEL_AUTO),
                       SceneSource(scene, seed=seed))
    t1 = time.perf_counter()
    true = run_mission(dataclasses.replace(base, model=shape, decide_models=0.0),
                       SceneSource(scene, seed=seed))
    t2 = time.perf_counter()
    c = auto.comparison or {}
    return {"shape": shape, "scene": i, "seed": seed,
            "params": {k: round(float(v), 3) for k, v in scene.describe()["params"].items()},
            "named": c.get("winner"), "decided": bool(c.get("decided")),
            "verdict": c.get("verdict"), "lead_nats": c.get("lead_nats"),
            "auto_n": auto.n_measurements, "auto_converged": auto.converged,
            "true_n": true.n_measurements, "true_converged": true.converged,
            "extra": auto.n_measurements - true.n_measurements,
            "auto_s": t1 - t0, "true_s": t2 - t1}


def _summary(rows: list[dict[str, Any]]) -> str:
    right = np.mean([r["named"] == r["shape"] for r in rows])
    decided = np.mean([r["decided"] for r in rows])
    extra = np.array([r["extra"] for r in rows], dtype=float)
    return (f"named right {right:.0%} ({sum(r['named'] == r['shape'] for r in rows)}/"
            f"{len(rows)}), decided {decided:.0%}; extra readings over --model <true>: median "
            f"{np.median(extra):.1f}, mean {np.mean(extra):.1f}, max {np.max(extra):.0f}")


def run(config: ModelsBenchConfig) -> int:
    """Run the bench and print its figures; exit code 0."""
    rows: list[dict[str, Any]] = []
    t_all = time.perf_counter()
    print(f"# --model auto vs --model <true> on {config.scenes} scenes per shape from the "
          f"priors (seeds {config.seed}..{config.seed + config.scenes - 1})", flush=True)
    for shape in config.shapes:
        for i in range(config.scenes):
            r = _one(shape, i, config)
            rows.append(r)
            params = ",".join(f"{v:g}" for v in r["params"].values())
            print(f"  {shape:6s} {i + 1:3d}/{config.scenes} {shape}:{params}: auto named "
                  f"{r['named']} ({r['verdict']}, lead {r['lead_nats']:.1f} nats) in "
                  f"{r['auto_n']} readings, --model {shape} {r['true_n']}: extra "
                  f"{r['extra']:+d} ({r['auto_s']:.0f} s, {r['true_s']:.0f} s)", flush=True)
    print()
    for shape in config.shapes:
        print(f"{shape:7s}: {_summary([r for r in rows if r['shape'] == shape])}")
    print(f"all    : {_summary(rows)}")
    print(f"total {time.perf_counter() - t_all:.0f} s")
    if config.json_path is not None:
        config.json_path.write_text(json.dumps(rows, indent=1) + "\n")
    return 0


__all__ = ["ModelsBenchConfig", "run"]
