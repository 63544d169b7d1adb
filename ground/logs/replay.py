"""Replay a mission log: re-run inference and inquiry on the logged readings, check the decisions.

The mission loop is deterministic for a seed (step n draws only from
``default_rng([seed, n, purpose])``), so running :func:`ground.mission.loop.run_mission` again
with the logged configuration and the logged readings as ``prior_readings`` must reproduce every
logged step: the same posterior, the same candidates and entropies, the same chosen point and
the same stopping decision.  :func:`replay` does that and lists every divergence.  *Decisions*
(chosen point, stop, converged, stop reason, model) are always compared exactly; the other
numbers exactly by default, or within a relative tolerance ``rtol`` (for a log made on another
machine, whose floating-point library may round differently).

A log cut short by a crash is replayed up to its last reading.  A log written before a field
was renamed (:mod:`ground.records`) replays too: the reader upgrades the logged records, and each
replayed record is compared in the same spelling.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ground.logs.codec import IGNORED_KEYS, compare_records, plain
from ground.logs.reader import MissionLog, load_mission, upgrade_record
from ground.records import FIELD_X, FIELD_Y, TOPIC_RESULT, TOPIC_STEP

DECISION_KEYS = ("chosen", "stop", "converged", "stop_reason", "model")
"""Step fields that are the ground's decisions (compared exactly, always)."""

REPLAY_IGNORED = IGNORED_KEYS | {"timing", "wall_s", "argv"}


class _EndOfLog(Exception):
    """The replayed mission asked for a reading the log does not hold."""


class _LogSource:
    """A reading source that has nothing: every reading must come from the log's prior ones."""

    def measure(self, x_cm: float, y_cm: float) -> Any:
        raise _EndOfLog(f"log holds no reading for ({x_cm}, {y_cm})")


def config_from_dict(d: dict[str, Any]) -> Any:
    """Rebuild a :class:`ground.mission.config.MissionConfig` from its ``to_dict()`` plain data.

    Raises ``ValueError`` naming the field that cannot be rebuilt (an unknown cost term or a
    workspace other than the field).
    """
    from ground.mission.config import MissionConfig
    from ground.science.inquiry import CostTerm, InquiryConfig, travel_distance
    from ground.science.models import Field, Levels

    d = dict(d)
    inq = dict(d.pop("inquiry", {}) or {})
    costs = []
    for c in inq.pop("costs", []) or []:
        name = c.get("name")
        if name in ("travel", "travel_distance", "distance"):
            costs.append(CostTerm(name, travel_distance, float(c["weight"])))
        else:
            raise ValueError(f"replay: config.inquiry.costs: unknown cost term {name!r}")
    reachable_name = d.pop("reachable", "field")
    reachable = None
    if reachable_name not in (None, "field"):
        reachable = _workspace(reachable_name)
    fld = d.pop("field", None) or {}
    levels = d.pop("levels", None) or {}
    names = {f.name for f in dataclasses.fields(MissionConfig)}
    unknown = sorted(k for k in d if k not in names)
    if unknown:
        raise ValueError(f"replay: config: field(s) {', '.join(unknown)} unknown to this "
                         f"version's MissionConfig")
    kw: dict[str, Any] = dict(d)
    if "compare_models" in kw:
        kw["compare_models"] = tuple(kw["compare_models"])
    return MissionConfig(
        levels=Levels(**levels),
        field=Field(tuple(fld.get("x", FIELD_X)), tuple(fld.get("y", FIELD_Y))),
        inquiry=InquiryConfig(costs=tuple(costs), **inq),
        reachable=reachable,
        reachable_name=reachable_name or "field",
        **kw,
    )


def _workspace(name: str) -> Any:
    """The reachable(x, y) mask a logged workspace name stands for (ground.mission.loop hook)."""
    try:
        from ground.mission import loop as mission

        resolve = getattr(mission, "workspace_from_name", None)
    except ImportError:  # pragma: no cover
        resolve = None
    if resolve is None:
        raise ValueError(f"replay: config.reachable: cannot rebuild workspace {name!r}")
    return resolve(name)


@dataclass
class ReplayReport:
    """Outcome of :func:`replay`.

    ``decision_divergences``: differing decisions, ``number_divergences``: other differing
    numbers, each a line ``step n: field: logged != replayed``; ``steps_compared`` counts steps
    present in both; ``log_complete``: the log had its footer; ``stopped_early``: the replay ran
    out of logged readings before the mission stopped (a truncated log); ``wall_s``: seconds.
    """

    path: Path
    readings: int
    steps_logged: int
    steps_compared: int = 0
    decision_divergences: list[str] = field(default_factory=list)
    number_divergences: list[str] = field(default_factory=list)
    result_divergences: list[str] = field(default_factory=list)
    log_complete: bool = True
    stopped_early: bool = False
    wall_s: float = 0.0

    @property
    def ok(self) -> bool:
        """No divergence of any kind."""
        return not (self.decision_divergences or self.number_divergences
                    or self.result_divergences)

    def describe(self) -> str:
        """Human-readable report (several lines)."""
        lines = [
            f"replay of {self.path}: {self.readings} readings, {self.steps_logged} steps logged"
            f"{'' if self.log_complete else ' (truncated log)'}",
            f"  steps compared: {self.steps_compared}"
            f"{' (log ended before the mission stopped)' if self.stopped_early else ''}",
            f"  decision divergences: {len(self.decision_divergences)}",
            f"  number divergences: {len(self.number_divergences)}",
            f"  result divergences: {len(self.result_divergences)}",
        ]
        for title, items in (("decision", self.decision_divergences),
                             ("number", self.number_divergences),
                             ("result", self.result_divergences)):
            for d in items[:20]:
                lines.append(f"  [{title}] {d}")
            if len(items) > 20:
                lines.append(f"  [{title}] ... {len(items) - 20} more")
        lines.append(f"  {'OK: replay reproduces the log' if self.ok else 'DIVERGED'} "
                     f"({self.wall_s:.1f} s)")
        return "\n".join(lines)


class _Comparer:
    """Observer comparing each replayed step with the logged one."""

    def __init__(self, log: MissionLog, report: ReplayReport, rtol: float) -> None:
        self.log = log
        self.report = report
        self.rtol = rtol
        self.i = 0

    def on_step(self, step: Any) -> None:
        rec = upgrade_record(TOPIC_STEP, plain(step))  # spelled as the log read back is
        i = self.i
        self.i += 1
        if i >= len(self.log.steps):
            if self.log.complete and self.log.result is not None:
                self.report.decision_divergences.append(
                    f"step n={rec.get('n')}: replay went on past the last logged step")
            return
        logged = self.log.steps[i]
        self.report.steps_compared += 1
        label = f"step n={logged.get('n', i)}"
        for k in DECISION_KEYS:
            if k in logged or k in rec:
                d = compare_records(logged.get(k), rec.get(k), where=k)
                self.report.decision_divergences.extend(f"{label}: {x}" for x in d)
        others = {k: v for k, v in logged.items() if k not in DECISION_KEYS}
        mine = {k: v for k, v in rec.items() if k not in DECISION_KEYS}
        d = compare_records(others, mine, ignore=REPLAY_IGNORED, rtol=self.rtol)
        self.report.number_divergences.extend(f"{label}: {x}" for x in d)


def replay(path: str | Path, *, rtol: float = 0.0) -> ReplayReport:
    """Re-run the mission of the log at ``path`` on its readings; see :class:`ReplayReport`.

    ``rtol``: relative tolerance for non-decision numbers (0 = bit-exact).  Raises
    ``ValueError`` if the log has no configuration.
    """
    from ground.mission.loop import run_mission

    if not (math.isfinite(rtol) and rtol >= 0):
        raise ValueError(f"replay: rtol must be >= 0, got {rtol}")
    log = load_mission(path)
    if log.config is None:
        raise ValueError(f"replay: {path} holds no mission configuration")
    config = config_from_dict(log.config)
    report = ReplayReport(path=Path(path), readings=len(log.readings),
                          steps_logged=len(log.steps), log_complete=log.complete)
    comparer = _Comparer(log, report, rtol)
    t0 = time.perf_counter()
    result = None
    try:
        result = run_mission(config, _LogSource(), observers=[comparer],
                             prior_readings=log.readings)
    except _EndOfLog:
        report.stopped_early = True
        if log.complete and log.result is not None:
            report.decision_divergences.append(
                "replay asked for a reading beyond the log, though the logged mission had ended")
    report.wall_s = time.perf_counter() - t0
    if result is not None:
        for n in result.resume_divergences:
            report.decision_divergences.append(
                f"step n={n}: replayed choice differs from the point reading {n + 1} was "
                f"requested at")
        if log.result is not None:
            d = compare_records(log.result, upgrade_record(TOPIC_RESULT, plain(result)),
                                ignore=REPLAY_IGNORED, rtol=rtol)
            report.result_divergences.extend(d)
    return report
