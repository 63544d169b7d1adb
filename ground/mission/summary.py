"""The mission summary JSON: a small, versioned, stable contract.

``ii mission --summary PATH.json`` writes it; scripts, CI and other runtimes read it.  Fields
(version 2)::

    version            2
    scene              {"model": "circle"|"square", "params": {name: value}, "d_white",
                        "d_black", "sigma", "psf_width"} when simulated, else null
                        (psf_width: the true footprint's FWHM, cm)
    converged          bool
    stop_reason        "converged" | "max_measurements" | "uninformative" | "model_misfit" |
                        "prior_boundary" | "inference_incomplete"
    n_measurements     int
    estimate           {"model": name, "params": {name: {"mean", "sd", "lo95", "hi95", "unit",
                        "tolerance", "settled"}}}: the shape's parameters, then every inferred
                        sensor parameter, "d_white", "d_black", "sigma" (reading units) and
                        "psf_fwhm" (cm), with the same fields (tolerance: the stopping rule's
                        bound on sd, settled: sd below it)
    model_check        {"statistic", "p_value", "level", "n", "misfit", "prior_boundary": [{"name",
                        "side", "bound", "z", "beyond", "kind"}], "ok", "advice", "widened"}:
                        the final model check (ground.science.check): the posterior mean of the
                        sum of squared standardized residuals of the n readings and its
                        posterior predictive p-value, the alarm level it was held against
                        (misfit: p_value < level), the prior bounds the truth lies beyond
                        ("outside": the ground widened the box, "widened": {name: [lo, hi]}, and
                        found the posterior beyond the given bound; "pressed": a bound it could
                        not widen further), ok (neither) and what to change
    models             {name: {"log_evidence", "log_evidence_err"}}   (nats)
    measurements       [{"x", "y", "value"[, "calibration": true]}, ...] in order (cm, reading
                        units; where taken; "calibration" marks a reading of a calibration patch)
    timing             {"wall_s", "inference_s_median", "inquiry_s_median"}   (s)
    seed               int

Version 1 (before issue 12) has no ``model_check``, no sensor parameters, no ``calibration``
marks and only the first three stop reasons; :func:`read_summary` and :func:`validate_summary`
accept it as it is.  Fields may be added in a later version; none is removed or changes
meaning without a new ``version``.  The records are :class:`ground.records.Summary` and its
parts.  ``scene.model`` is the true shape's name, which the mission log and
``sim.scene.Scene.describe()`` call ``shape``: the summary keeps its version 1 spelling
(:data:`ground.records.SUMMARY_SCENE_SHAPE`).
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
    SUMMARY_VERSIONS,
    Summary,
    SummaryModelCheck,
    SummaryScene,
)
from ground.science.sensor import SENSOR_PARAMETERS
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
        row: dict[str, Any] = {"x": float(x), "y": float(y), "value": float(m.value)}
        if (m.extras or {}).get("calibration"):
            row["calibration"] = True
        measurements.append(row)
    timing = result.timing
    out: dict[str, Any] = {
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
        "model_check": model_check_summary(getattr(result, "model_check", None)),
    }
    return out  # type: ignore[return-value]


def _flag(b: Mapping[str, Any]) -> dict[str, Any]:
    out = {"name": str(b["name"]), "side": str(b["side"]), "bound": float(b["bound"]),
           "z": float(b["z"]), "kind": str(b.get("kind", "pressed"))}
    beyond = b.get("beyond")
    if beyond is not None and math.isfinite(float(beyond)):
        out["beyond"] = float(beyond)
    return out


def model_check_summary(check: Mapping[str, Any] | None) -> SummaryModelCheck:
    """The summary's ``model_check`` from a result's (a check never made, e.g. no readings,
    reads as passed with p = 1)."""
    c = dict(check or {})
    return {
        "statistic": float(c.get("statistic", 0.0)),
        "p_value": float(c.get("p_value", 1.0)),
        "level": float(c.get("level", 0.0)),
        "n": int(c.get("n", 0)),
        "misfit": bool(c.get("misfit", False)),
        "prior_boundary": [_flag(b) for b in c.get("prior_boundary", [])],
        "ok": bool(c.get("ok", True)),
        "advice": str(c.get("advice", "")),
        "widened": {str(k): [float(v[0]), float(v[1])]
                    for k, v in dict(c.get("widened") or {}).items()},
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
    version = summary["version"]
    if version not in SUMMARY_VERSIONS:
        raise ValueError(f"summary: version {version} (this code reads versions "
                         f"{', '.join(map(str, SUMMARY_VERSIONS))})")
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
        if "calibration" in m and not isinstance(m["calibration"], bool):
            raise ValueError(f"summary: measurements[{i}].calibration is not a bool")
    if version >= 2:
        _validate_check(summary.get("model_check"))
    if len(summary["measurements"]) != summary["n_measurements"]:
        raise ValueError("summary: n_measurements differs from the number of measurements")
    for k in ("wall_s", "inference_s_median", "inquiry_s_median"):
        if not isinstance(summary["timing"].get(k), int | float):
            raise ValueError(f"summary: timing.{k} missing")


def _validate_check(c: Any) -> None:
    if not isinstance(c, Mapping):
        raise ValueError("summary: model_check missing (version 2)")
    for k in ("statistic", "p_value", "level"):
        if not isinstance(c.get(k), int | float) or isinstance(c.get(k), bool) \
                or not math.isfinite(c[k]):
            raise ValueError(f"summary: model_check.{k} missing or not finite")
    if not 0.0 <= c["p_value"] <= 1.0:
        raise ValueError(f"summary: model_check.p_value {c['p_value']} is not in [0, 1]")
    for k in ("ok", "misfit"):
        if not isinstance(c.get(k), bool):
            raise ValueError(f"summary: model_check.{k} missing or not a bool")
    flags = c.get("prior_boundary")
    if not isinstance(flags, list):
        raise ValueError("summary: model_check.prior_boundary missing or not a list")
    for i, b in enumerate(flags):
        if not isinstance(b, Mapping) or not isinstance(b.get("name"), str) \
                or b.get("side") not in ("low", "high"):
            raise ValueError(f"summary: model_check.prior_boundary[{i}] needs a name and a side")
    if c["ok"] != (not c["misfit"] and not flags):
        raise ValueError("summary: model_check.ok disagrees with misfit and prior_boundary")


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
    """Read and validate a summary file (version 1 or 2; returned as it is)."""
    d = json.loads(Path(path).read_text())
    validate_summary(d)
    return d


def sensor_calibration(summary: Mapping[str, Any]) -> dict[str, dict[str, float]]:
    """The sensor parameters a mission inferred, from its (validated) ``summary``: name ->
    ``{"mean", "sd"}`` (reading units; ``psf_fwhm`` cm), for
    :meth:`ground.science.sensor.SensorModel.carried`.  ValueError when there is nothing to
    carry (the mission was told its sensor, or a version 1 summary) or when the mission's
    model check failed (its sensor estimate fits a wrong model: not a calibration)."""
    params = summary["estimate"]["params"]
    out = {n: {"mean": float(params[n]["mean"]), "sd": float(params[n]["sd"])}
           for n in SENSOR_PARAMETERS if n in params}
    if not out:
        raise ValueError(f"summary: no inferred sensor parameter ({', '.join(SENSOR_PARAMETERS)})"
                         f" in its estimate (version {summary['version']}): that mission was "
                         "told its sensor, so there is no calibration to carry")
    check = summary.get("model_check") or {}
    if not check.get("ok", False):
        raise ValueError(f"summary: its mission ended {summary['stop_reason']} with a failed "
                         f"model check: its sensor estimate is no calibration to carry")
    return out

