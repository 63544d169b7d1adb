"""Replay a mission log: re-run inference and inquiry on the logged readings, check the decisions.

The mission loop is deterministic for a seed (step n draws only from
``default_rng([seed, n, purpose])``), so running :func:`ground.mission.loop.run_mission` again
with the logged configuration and the logged readings as ``prior_readings`` must reproduce every
logged step: the same posterior, the same candidates and entropies, the same chosen point and
the same stopping decision.  :func:`replay` does that and lists every divergence.  *Decisions*
(chosen point, stop, converged, stop reason, model) are always compared exactly; the other
numbers exactly by default, or within a relative tolerance ``rtol`` (for a log made on another
machine, whose floating-point library may round differently).

A pool worker's log of a mission it took over holds the steps it replayed fast (``replayed``:
no inquiry, :class:`ground.mission.loop.Mission`'s ``replay_points``): their chosen points,
posteriors and checks are compared, their inquiry fields are not (the replay recomputes the
inquiry, so a chosen point the original run would not have chosen is a decision divergence).

A log cut short by a crash is replayed up to its last reading.  A log written before a field
was renamed (:mod:`ground.records`) replays too: the reader upgrades the logged records, and each
replayed record is compared in the same spelling.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ground.logs.codec import IGNORED_KEYS, compare_records, plain
from ground.logs.reader import MissionLog, load_mission, upgrade_record
from ground.mission.config import MissionConfig
from ground.records import TOPIC_RESULT, TOPIC_STEP

DECISION_KEYS = ("chosen", "stop", "converged", "stop_reason", "model")
"""Step fields that are the ground's decisions (compared exactly, always)."""

REPLAY_IGNORED = IGNORED_KEYS | {"timing", "wall_s", "argv"}

INQUIRY_KEYS = frozenset({"candidates_x", "candidates_y", "entropy", "information", "n_coarse",
                          "chosen_information", "scoring_source", "scoring_size", "criterion",
                          "replayed"})
"""Step fields of the inquiry, which a takeover's fast replay did not compute (a logged step
with ``replayed: true``): the replay checks its chosen point, posterior and check only."""


class _EndOfLog(Exception):
    """The replayed mission asked for a reading the log does not hold."""


class _LogSource:
    """A reading source that has nothing: every reading must come from the log's prior ones."""

    def measure(self, x_cm: float, y_cm: float) -> Any:
        raise _EndOfLog(f"log holds no reading for ({x_cm}, {y_cm})")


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
        skip = set(DECISION_KEYS) | (INQUIRY_KEYS if logged.get("replayed") else set())
        others = {k: v for k, v in logged.items() if k not in skip}
        mine = {k: v for k, v in rec.items() if k not in skip}
        # fields added since an older log was written are not differences
        d = compare_records(others, mine, ignore=REPLAY_IGNORED, rtol=self.rtol, newer_b=True)
        self.report.number_divergences.extend(f"{label}: {x}" for x in d)


def plan_settings(steps: Sequence[Mapping[str, Any]]) -> dict[int, tuple[int, int, bool]]:
    """Step n -> (plan depth, edge ahead, with a policy) each logged plan was grown with (the
    remote ground sets them as it goes: the depth and edge ahead from the link, no policy for
    the steps of a catch-up whose plans it does not send; logs before they were recorded give
    none, and a plan logged before policies has its mission's)."""
    out: dict[int, tuple[int, int, bool]] = {}
    for step in steps:
        plan = step.get("plan")
        if isinstance(plan, Mapping) and "plan_depth" in plan:
            out[int(step["n"])] = (int(plan["plan_depth"]), int(plan.get("edge_ahead", 0)),
                                   "policy" not in plan or plan["policy"] is not None)
    return out


def replay(path: str | Path, *, rtol: float = 0.0,
           observers: Sequence[Any] = ()) -> ReplayReport:
    """Re-run the mission of the log at ``path`` on its readings; see :class:`ReplayReport`.

    ``rtol``: relative tolerance for non-decision numbers (0 = bit-exact).  ``observers``:
    more mission observers of the replayed mission (e.g. progress for a person).  Raises
    ``ValueError`` if the log has no configuration.
    """
    from ground.mission.auto import run_mission  # auto or one model

    if not (math.isfinite(rtol) and rtol >= 0):
        raise ValueError(f"replay: rtol must be >= 0, got {rtol}")
    log = load_mission(path)
    if log.config is None:
        raise ValueError(f"replay: {path} holds no mission configuration")
    config = MissionConfig.from_dict(log.config)
    report = ReplayReport(path=Path(path), readings=len(log.readings),
                          steps_logged=len(log.steps), log_complete=log.complete)
    comparer = _Comparer(log, report, rtol)
    t0 = time.perf_counter()
    result = None
    try:
        result = run_mission(config, _LogSource(), observers=[comparer, *observers],
                             prior_readings=log.readings, replay_plans=plan_settings(log.steps))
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
                                ignore=REPLAY_IGNORED, rtol=rtol, newer_b=True)
            report.result_divergences.extend(d)
    return report
