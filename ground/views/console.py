"""What a mission prints on a terminal: the scene line, one progress line per step and the final
report (estimate, evidences, the model verdict, wall time).

``ii mission`` (both runtimes) and ``ii ground`` print these; lengths in cm, angles in degrees,
information and log evidences in nats, times in seconds.
"""

from __future__ import annotations

import sys
from collections.abc import Mapping
from typing import Any, TextIO

from ground.mission.loop import MissionResult, Step, model_lead


def _fmt_params(step: Step) -> str:
    return "  ".join(
        f"{name}={m:6.2f}±{s:5.2f}" for name, m, s in zip(step.names, step.mean, step.sd,
                                                         strict=True)
    )


class ProgressPrinter:
    """Observer printing one line per step to ``stream`` (default stderr): readings, estimate
    ± sd, the next point and its expected information (``calibration <colour> patch`` when it
    is a reference patch) or the stop reason, compute time; a failed model check adds a line
    saying what failed and what to change."""

    def __init__(self, stream: TextIO | None = None) -> None:
        self.stream = stream or sys.stderr
        self._patches: dict[tuple[float, float], str] = {}
        self._widened: dict[str, Any] = {}

    def on_start(self, config: Mapping[str, Any]) -> None:
        self._patches = {(float(p["x_cm"]), float(p["y_cm"])): str(p["colour"])
                         for p in config.get("patches") or ()}

    def on_step(self, step: Step) -> None:
        if step.chosen is not None:
            where = ""
            if getattr(step, "calibration", False):
                colour = self._patches.get((float(step.chosen[0]), float(step.chosen[1])), "")
                where = f"calibration {colour} patch ".replace("  ", " ")
            nxt = (f"next {where}({step.chosen[0]:5.2f}, {step.chosen[1]:5.2f}) "
                   f"{step.chosen_information:.2f} nats")
        else:
            nxt = f"stop: {step.stop_reason}"
            check = getattr(step, "model_check", None)
            if check and check.get("n"):
                nxt += f" (model check p = {check['p_value']:.2g})"
        t = step.inference_s + step.inquiry_s
        print(f"[{step.n:3d} readings] {step.model} {_fmt_params(step)} | {nxt} | {t:.2f} s",
              file=self.stream, flush=True)
        check = getattr(step, "model_check", None) or {}
        wide = dict(check.get("widened") or {})
        if wide != self._widened:
            box = ",".join(f"{k}={v[0]:g}:{v[1]:g}" for k, v in wide.items())
            print(f"             model check: the posterior pressed against the prior box; "
                  f"widened to {box} to see where the truth lies", file=self.stream, flush=True)
            self._widened = wide
        failed = check_line(check)
        if failed:
            print(f"             {failed}", file=self.stream, flush=True)

    def on_reading(self, n: int, measurement: Any) -> None:
        extras = getattr(measurement, "extras", None) or {}
        if extras.get("calibration"):
            print(f"[{n:3d} readings] calibration reading on the {extras.get('patch', '')} "
                  f"patch: {measurement.value:.3f}".replace("the  patch", "a patch"),
                  file=self.stream, flush=True)


def check_line(check: Mapping[str, Any] | None) -> str:
    """One line for a failed model check (empty when it passed or was not made): which check
    failed, its figures, and the advice."""
    if not check or check.get("ok", True):
        return ""
    if check.get("prior_boundary"):
        kinds = {b.get("kind", "pressed") for b in check["prior_boundary"]}
        what = "PRIOR BOUNDARY" + (" (the truth lies outside the box)" if kinds == {"outside"}
                                   else "")
    else:
        what = (f"MODEL MISFIT (readings vs the model: p = {check['p_value']:.2g} < "
                f"{check['level']:.2g}, sum of squared standardized residuals "
                f"{check['statistic']:.1f} over {check['n']} readings)")
    return f"model check: {what}: {check.get('advice', '')}"


def model_verdict(models: dict[str, dict[str, float]], decide_nats: float = 0.0,
                  decisive_nats: float = 3.0) -> str:
    """Which compared model the evidences favour, and whether that is decided: ``decided``
    when the mission was asked to wait for a lead of ``decide_nats`` and got it, ``favoured``
    for a lead of ``decisive_nats`` (about 20 to 1) without being asked, else ``NOT decided``.
    Empty for a single model."""
    ranked = model_lead({k: v["log_evidence"] for k, v in models.items()})
    if ranked is None:
        return ""
    best, second, lead = ranked
    if decide_nats and lead >= decide_nats:
        verdict, hint = "decided", ""
    elif not decide_nats and lead >= decisive_nats:
        verdict, hint = "favoured", ""
    else:
        verdict = "NOT decided by these readings"
        hint = "" if decide_nats else (
            f"; --decide-models {decisive_nats:g} goes on with readings chosen to tell the "
            "models apart")
    return f"{best} {verdict} (leads {second} by {lead:.2f} nats){hint}"


def print_report(result: MissionResult, stream: TextIO | None = None) -> None:
    """Print the outcome of a mission to ``stream`` (default stdout): estimate ± sd with 95%
    intervals, log evidences, the model verdict, wall time."""
    out = stream or sys.stdout
    state = "converged" if result.converged else "not converged"
    print(f"mission {state} after {result.n_measurements} readings "
          f"(stop: {result.stop_reason})", file=out)
    for name, p in result.estimate["params"].items():
        unsettled = "" if p.get("settled", True) else (
            f"  NOT settled: sd above the tolerance {p['tolerance']:.3f}")
        print(f"  {name:6s} = {p['mean']:8.3f} ± {p['sd']:.3f} {p['unit']}  "
              f"(95%: {p['lo95']:.3f} .. {p['hi95']:.3f}){unsettled}", file=out)
    ev = ", ".join(f"{k} {v['log_evidence']:.2f} ± {v['log_evidence_err']:.2f}"
                   for k, v in result.models.items())
    print(f"  log evidence (nats): {ev}", file=out)
    verdict = model_verdict(result.models, float(result.config.get("decide_models") or 0.0))
    if verdict:
        print(f"  model: {verdict}", file=out)
    check = getattr(result, "model_check", None)
    if check and check.get("n"):
        failed = check_line(check)
        print("  " + (failed or f"model check: ok (readings vs the model: p = "
                                f"{check['p_value']:.2g}; no prior bound pressed)"), file=out)
    t = result.timing
    print(f"  wall time {t['wall_s']:.2f} s", file=out)


def scene_line(scene: Mapping[str, Any]) -> str:
    """One line naming a simulated scene's shape and true parameters (cm, degrees), from its
    plain description (:meth:`sim.scene.Scene.describe`, ``MissionConfig.scene``)."""
    return f"scene: {scene['shape']} " + ", ".join(
        f"{k}={v:.3f}" for k, v in scene["params"].items())


__all__ = ["ProgressPrinter", "check_line", "model_verdict", "print_report", "scene_line"]
