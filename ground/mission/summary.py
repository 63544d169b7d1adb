"""The mission summary JSON: a small, versioned, stable contract.

``ii mission --summary PATH.json`` writes it; scripts, CI and other runtimes read it.  Fields
(version 1)::

    version            1
    scene              {"model": "circle"|"square", "params": {name: value}, "d_white",
                        "d_black", "sigma"} when simulated, else null
    converged          bool
    stop_reason        "converged" | "max_measurements" | "uninformative"
    n_measurements     int
    estimate           {"model": name, "params": {name: {"mean", "sd", "lo95", "hi95", "unit",
                        "tolerance", "settled"}}}  (tolerance: the stopping rule's bound on sd,
                        settled: sd below it; both added within version 1)
    models             {name: {"log_evidence", "log_evidence_err"}}   (nats)
    measurements       [{"x", "y", "value"}, ...] in order (cm, reading units; where taken)
    timing             {"wall_s", "inference_s_median", "inquiry_s_median"}   (s)
    seed               int

Fields may be added in a later version; none is removed or changes meaning without a new
``version``.  The records are :class:`ground.records.Summary` and its parts.  ``scene.model``
is the true shape's name, which the mission log and ``sim.scene.Scene.describe()`` call
``shape``: the summary keeps its version 1 spelling (:data:`ground.records.SUMMARY_SCENE_SHAPE`).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from functools import cache
from pathlib import Path
from typing import Any

import numpy as np

from ground.records import (
    STOP_REASONS,
    SUMMARY_SCENE_SHAPE,
    SUMMARY_VERSION,
    Summary,
    SummaryScene,
)
from protocol.schema import load as load_schema
from protocol.schema import validate as validate_schema

REQUIRED = {
    "version": int,
    "scene": (dict, type(None)),
    "converged": bool,
    "stop_reason": str,
    "n_measurements": int,
    "estimate": dict,
    "models": dict,
    "measurements": list,
    "timing": dict,
}


def scene_summary(scene: Any) -> SummaryScene | None:
    """The ``scene`` field from a :class:`sim.scene.Scene` (or an already plain map, its shape
    named ``shape`` or ``model``; or None)."""
    if scene is None:
        return None
    if isinstance(scene, Mapping):
        d = dict(scene)
    else:
        d = scene.describe()
    shape = d.get("shape", d.get(SUMMARY_SCENE_SHAPE))
    out: dict[str, Any] = {SUMMARY_SCENE_SHAPE: shape,
                           "params": {k: float(v) for k, v in dict(d["params"]).items()}}
    for k in ("d_white", "d_black", "sigma", "psf_width"):
        if k in d:
            out[k] = float(d[k])
    return out


def _median(values: Any) -> float:
    v = list(values or [])
    return float(np.median(v)) if v else 0.0


def build_summary(result: Any, scene: Any = None) -> Summary:
    """The summary map of a :class:`ground.mission.loop.MissionResult` (and the true scene if
    known).
    """
    params = {
        name: {k: p[k] for k in ("mean", "sd", "lo95", "hi95", "unit", "tolerance", "settled")
               if k in p}
        for name, p in result.estimate["params"].items()
    }
    measurements = []
    for m in result.measurements:
        x, y = m.point
        measurements.append({"x": float(x), "y": float(y), "value": float(m.value)})
    timing = result.timing
    return {
        "version": SUMMARY_VERSION,
        "scene": scene_summary(scene),
        "converged": bool(result.converged),
        "stop_reason": str(result.stop_reason),
        "n_measurements": int(result.n_measurements),
        "estimate": {"model": result.estimate["model"], "params": params},
        "models": {
            name: {"log_evidence": float(v["log_evidence"]),
                   "log_evidence_err": float(v["log_evidence_err"])}
            for name, v in result.models.items()
        },
        "measurements": measurements,
        "timing": {
            "wall_s": float(timing["wall_s"]),
            "inference_s_median": _median(timing.get("inference_s")),
            "inquiry_s_median": _median(timing.get("inquiry_s")),
        },
        "seed": int(result.seed),
        **_comparison(result),
    }


SCHEMA_FILE = Path(__file__).resolve().parents[1] / "schemas" / "summary.json"
"""The summary's JSON Schema (versions 1 and 2), shipped for other programs and used here."""


@cache
def summary_schema() -> dict[str, Any]:
    """The summary's JSON Schema (:data:`SCHEMA_FILE`)."""
    return load_schema(SCHEMA_FILE)


def _comparison(result: Any) -> dict[str, Any]:
    """``{"comparison": ...}`` of a ``--model auto`` result (every compared model's parameters
    and evidence, the winner, its lead and the verdict), else nothing."""
    c = getattr(result, "comparison", None)
    return {} if not c else {"comparison": json.loads(json.dumps(c, default=float))}


def validate_summary(summary: Mapping[str, Any]) -> None:
    """Raise ValueError naming the first field that breaks the contract: its JSON Schema
    (:func:`summary_schema`), then what a schema cannot say."""
    validate_schema(summary, summary_schema(), "summary")
    for key, typ in REQUIRED.items():
        if key not in summary:
            raise ValueError(f"summary: missing field {key!r}")
        if not isinstance(summary[key], typ) or (typ is int and isinstance(summary[key], bool)):
            raise ValueError(f"summary: field {key!r} has type {type(summary[key]).__name__}")
    if summary["version"] != SUMMARY_VERSION:
        raise ValueError(f"summary: version {summary['version']} (this code reads "
                         f"{SUMMARY_VERSION})")
    if summary["stop_reason"] not in STOP_REASONS:
        raise ValueError(f"summary: stop_reason {summary['stop_reason']!r} not in {STOP_REASONS}")
    est = summary["estimate"]
    if "model" not in est or not isinstance(est.get("params"), dict):
        raise ValueError("summary: estimate needs 'model' and 'params'")
    for name, p in est["params"].items():
        for k in ("mean", "sd"):
            if not isinstance(p.get(k), int | float) or not math.isfinite(p[k]):
                raise ValueError(f"summary: estimate.params.{name}.{k} missing or not finite")
    for name, m in summary["models"].items():
        for k in ("log_evidence", "log_evidence_err"):
            if not isinstance(m.get(k), int | float):
                raise ValueError(f"summary: models.{name}.{k} missing")
    for i, m in enumerate(summary["measurements"]):
        for k in ("x", "y", "value"):
            if not isinstance(m.get(k), int | float):
                raise ValueError(f"summary: measurements[{i}].{k} missing")
    if len(summary["measurements"]) != summary["n_measurements"]:
        raise ValueError("summary: n_measurements differs from the number of measurements")
    for k in ("wall_s", "inference_s_median", "inquiry_s_median"):
        if not isinstance(summary["timing"].get(k), int | float):
            raise ValueError(f"summary: timing.{k} missing")


def write_summary(path: str | os.PathLike, summary: Mapping[str, Any]) -> Path:
    """Validate and write the summary as indented JSON (parent directories created)."""
    validate_summary(summary)
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".tmp")
    tmp.write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n")
    os.replace(tmp, p)
    return p


def read_summary(path: str | os.PathLike) -> dict[str, Any]:
    """Read and validate a summary file."""
    d = json.loads(Path(path).read_text())
    validate_summary(d)
    return d
