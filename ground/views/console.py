"""What a mission prints on a terminal: the scene line, one progress line per step and the final
report (estimate, evidences, the model verdict, wall time).

``ii mission`` (both runtimes) and ``ii ground`` print these; lengths in cm, angles in degrees,
information and log evidences in nats, times in seconds.
"""

from __future__ import annotations

import os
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
    """Observer printing where a mission is to ``stream`` (default stderr): per step, readings,
    estimate ± sd, the next point and its expected information (``calibration <colour> patch``
    when it is a reference patch) or the stop reason, compute time; a failed model check adds a
    line saying what failed and what to change.

    On a terminal (``tty``, default: whether ``stream`` is one) the step, reading and
    long-work lines rewrite one line in place (``\\r`` + clear, cut to the terminal's width);
    model-check lines stay, and :meth:`on_finish` (or :meth:`close`) leaves the last step line
    standing.  Elsewhere (piped, a log file) each is one line."""

    def __init__(self, stream: TextIO | None = None, *, tty: bool | None = None) -> None:
        self.stream = stream or sys.stderr
        self.tty = _isatty(self.stream) if tty is None else tty
        self._open = False  # an in-place line is showing
        self._patches: dict[tuple[float, float], str] = {}
        self._widened: dict[str, Any] = {}

    def _status(self, line: str) -> None:
        """A line that the next one replaces on a terminal."""
        if self.tty:
            width = _width(self.stream)
            if len(line) > width:
                line = line[:width - 1] + "…"
            self.stream.write("\r\x1b[K" + line)
            self._open = True
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def _keep(self, line: str) -> None:
        """A line that stays (on a terminal: the in-place line is cleared first, and the
        next status line comes below)."""
        if self._open:
            self.stream.write("\r\x1b[K")
            self._open = False
        self.stream.write(line + "\n")
        self.stream.flush()

    def close(self) -> None:
        """Leave the in-place line standing (a newline); safe to call more than once."""
        if self._open:
            self.stream.write("\n")
            self.stream.flush()
            self._open = False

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
        line = f"[{step.n:3d} readings] {step.model} {_fmt_params(step)} | {nxt} | {t:.2f} s"
        check = getattr(step, "model_check", None) or {}
        wide = dict(check.get("widened") or {})
        failed = check_line(check)
        if wide == self._widened and not failed:
            self._status(line)
            return
        self._keep(line)  # the step a model-check line speaks of stays above it
        if wide != self._widened:
            box = ",".join(f"{k}={v[0]:g}:{v[1]:g}" for k, v in wide.items())
            self._keep(f"             model check: the posterior pressed against the prior "
                       f"box; widened to {box} to see where the truth lies")
            self._widened = wide
        if failed:
            self._keep(f"             {failed}")

    def on_reading(self, n: int, measurement: Any) -> None:
        extras = getattr(measurement, "extras", None) or {}
        if extras.get("calibration"):
            self._status(f"[{n:3d} readings] calibration reading on the "
                         f"{extras.get('patch', '')} patch: {measurement.value:.3f}"
                         .replace("the  patch", "a patch"))

    def on_progress(self, n: int, text: str) -> None:
        """Long work inside a step (a confirming run, a model's evidence) is starting."""
        self._status(f"[{n:3d} readings] {text} ...")

    def on_finish(self, result: MissionResult) -> None:
        self.close()


def _isatty(stream: Any) -> bool:
    """Whether ``stream`` is a terminal (False for streams that cannot say)."""
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError, OSError):
        return False


def _width(stream: Any) -> int:
    """The terminal width of ``stream`` in characters (80 when it cannot say)."""
    try:
        return max(20, os.get_terminal_size(stream.fileno()).columns)
    except (AttributeError, ValueError, OSError):
        return 80


def check_line(check: Mapping[str, Any] | None) -> str:
    """One line for a failed model check (empty when it passed or was not made): which check
    failed, its figures, and the advice."""
    if not check or check.get("ok", True):
        return ""
    if check.get("prior_boundary"):
        kinds = {b.get("kind", "pressed") for b in check["prior_boundary"]}
        what = "PRIOR BOUNDARY" + (" (the truth lies outside the box)" if kinds == {"outside"}
                                   else " (the sensor left its calibration)"
                                   if kinds == {"calibration"} else "")
    else:
        what = (f"MODEL MISFIT (readings vs the model: p = {check['p_value']:.2g} < "
                f"{check['level']:.2g}, sum of squared standardized residuals "
                f"{check['statistic']:.1f} over {check['n']} readings)")
    return f"model check: {what}: {check.get('advice', '')}"


class Progress:
    """Where long work is, for a person waiting on it, written to ``stream`` (default stderr).

    On a terminal, one line rewritten in place (``replay: step 12/40 (12 readings)``) and left
    standing by :meth:`close`; elsewhere (piped, a log file) one line per item, so a log shows
    each.  ``what`` starts every line, ``unit`` names an item; ``total`` (None: unknown) gives
    ``i/total``.  ``tty``: force either form (default: whether ``stream`` is a terminal)."""

    def __init__(self, what: str, total: int | None = None, stream: TextIO | None = None, *,
                 unit: str = "", tty: bool | None = None) -> None:
        self.what = what
        self.unit = unit
        self.total = total
        self.stream = stream or sys.stderr
        self.tty = _isatty(self.stream) if tty is None else tty
        self.count = 0
        self._open = False  # an in-place line is showing

    def _line(self, text: str) -> str:
        of = f"/{self.total}" if self.total is not None else ""
        unit = f"{self.unit} " if self.unit else ""
        return f"{self.what}: {unit}{self.count}{of}" + (f" {text}" if text else "")

    def item(self, text: str = "") -> None:
        """One more item done (``text`` says which)."""
        self.count += 1
        if self.tty:
            self.stream.write("\r\x1b[K" + self._line(text))
            self._open = True
        else:
            self.stream.write(self._line(text) + "\n")
        self.stream.flush()

    def close(self, text: str = "") -> None:
        """End the progress: on a terminal the in-place line stays (with ``text``, if given,
        as a last line); elsewhere ``text`` is one more line."""
        if self._open:
            self.stream.write("\n")
            self._open = False
        if text:
            self.stream.write(f"{self.what}: {text}\n")
        self.stream.flush()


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
    if result.stop_reason == "inference_incomplete":
        print(f"  {(result.model_check or {}).get('advice', '')}", file=out)
    for name, p in result.estimate["params"].items():
        unsettled = "" if p.get("settled", True) else (
            f"  NOT settled: sd above the tolerance {p['tolerance']:.3f}")
        print(f"  {name:6s} = {p['mean']:8.3f} ± {p['sd']:.3f} {p['unit']}  "
              f"(95%: {p['lo95']:.3f} .. {p['hi95']:.3f}){unsettled}", file=out)
    ev = ", ".join(f"{k} {v['log_evidence']:.2f} ± {v['log_evidence_err']:.2f}"
                   for k, v in result.models.items())
    print(f"  log evidence (nats): {ev}", file=out)
    comparison = getattr(result, "comparison", None)
    decide = float(result.config.get("decide_models") or 0.0)
    if comparison:
        decide = float(comparison["decide_nats"])
    verdict = model_verdict(result.models, decide)
    if verdict:
        print(f"  model: {verdict}", file=out)
    if comparison:
        _print_comparison(result, comparison, out)
    check = getattr(result, "model_check", None)
    if check and check.get("n"):
        failed = check_line(check)
        print("  " + (failed or f"model check: ok (readings vs the model: p = "
                                f"{check['p_value']:.2g}; no prior bound pressed)"), file=out)
    t = result.timing
    print(f"  wall time {t['wall_s']:.2f} s", file=out)


def _print_comparison(result: MissionResult, c: Mapping[str, Any], out: TextIO) -> None:
    """``--model auto``: what was fitted in turn, the other models' parameters, the verdict."""
    fitted = ", then ".join(f"{p['model']} (from reading {p['from_reading']})"
                            for p in c["phases"])
    print(f"  fitted in turn: {fitted}", file=out)
    for name, m in c["models"].items():
        if name == result.estimate["model"]:
            continue
        params = "  ".join(f"{k}={p['mean']:.2f}±{p['sd']:.2f}" for k, p in m["params"].items())
        print(f"  {name} (not reported): {params}", file=out)
    if c["decided"] and c["winner"] == result.estimate["model"]:
        settled = "settled" if result.converged else "NOT all settled"
        print(f"  verdict: {c['winner']}, decided by {c['lead_nats']:.2f} nats (asked "
              f"{c['decide_nats']:g}); its parameters {settled}", file=out)
    else:
        print(f"  verdict: NOT decided ({c['verdict']}): {c['winner']} leads {c['runner_up']} "
              f"by {c['lead_nats']:.2f} nats of the {c['decide_nats']:g} asked", file=out)


def scene_line(scene: Mapping[str, Any]) -> str:
    """One line naming a simulated scene's shape and true parameters (cm, degrees), from its
    plain description (:meth:`sim.scene.Scene.describe`, ``MissionConfig.scene``)."""
    return f"scene: {scene['shape']} " + ", ".join(
        f"{k}={v:.3f}" for k, v in scene["params"].items())


__all__ = ["Progress", "ProgressPrinter", "check_line", "model_verdict", "print_report",
           "scene_line"]
