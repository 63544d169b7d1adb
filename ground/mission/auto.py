"""``--model auto``: circle or square?  The paper's task is to "identify whether the white
object is a circle or a square", so this mission compares the models throughout and reports the
estimate of the one that wins.

:class:`AutoMission` (the same ask/tell interface as :class:`ground.mission.loop.Mission`) fits
one model at a time, starting with the first of ``compare_models``, with the evidence of every
compared model computed at every step and ``decide_models`` nats (default
:data:`ground.records.AUTO_DECIDE_NATS`) asked of the best one's lead.  A phase stops as a
one-model mission does: its parameters settled and the models decided (readings chosen to tell
them apart once the parameters are settled, :func:`ground.science.inquiry.
choose_discriminating_point`), or no reading left can decide them, or the readings ran out.  If
another model then leads, a new phase fits it on the same readings (they are kept, not asked
again) and goes on until its parameters are settled too; at most
:data:`ground.records.AUTO_MAX_PHASES` phases.  The mission has converged only when the final
model's parameters are settled *and* the models are decided; otherwise it says which of the two
is missing (``stop_reason`` ``uninformative`` when no reading can decide them).

The result (:class:`ground.mission.loop.MissionResult`) carries the final model's estimate and,
in ``comparison`` (:class:`ground.records.ModelComparison`), every compared model's parameters
(the other models' from one nested-sampling run on the final readings) and evidence, the winner,
its lead and the verdict.  Observers see one mission: ``on_start`` with the ``auto``
configuration, the steps and readings of every phase, one ``on_finish``.  Deterministic for a
seed, resume included (a phase's step ``n`` draws from ``default_rng([seed, n, purpose])``).

:func:`run_mission` runs any configuration, ``auto`` or one model.  Lengths cm, angles degrees,
log evidences nats.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from ground.mission.config import MissionConfig
from ground.mission.loop import (
    Mission,
    MissionObserver,
    MissionResult,
    Posterior,
    Step,
    model_lead,
    replay_points_of,
    step_rng,
)
from ground.mission.loop import run_mission as run_one_model
from ground.mission.sources import Measurement, ReadingSource
from ground.records import AUTO_DECIDE_NATS, AUTO_MAX_PHASES, MODEL_AUTO
from ground.science import nested
from ground.science.inquiry import parameter_tolerances, posterior_stats

PURPOSE_COMPARED = 30
"""Random stream (``step_rng`` purpose, + the model's index) of the final run that gives a
model other than the final phase's its parameters."""


class _Phase:
    """Forwards a phase mission's steps, readings and progress to the auto mission's
    observers; its ``on_start`` and ``on_finish`` are the auto mission's to send.  A step
    after which another model leads the fitted one by ``switch_nats`` is held back instead
    (:attr:`switch` names that model): the auto mission then fits it, and the point that step
    chose is never measured."""

    def __init__(self, observers: list[Any], model: str, switch_nats: float | None,
                 max_measurements: int) -> None:
        self.observers = observers
        self.model = model
        self.switch_nats = switch_nats
        self.max_measurements = max_measurements
        self.switch: str | None = None
        self.times: list[tuple[float, float]] = []  # (inference_s, inquiry_s) of every step

    def _send(self, method: str, *args: Any) -> None:
        for obs in self.observers:
            fn = getattr(obs, method, None)
            if fn is not None:
                fn(*args)

    def on_step(self, step: Step) -> None:
        self.times.append((float(step.inference_s), float(step.inquiry_s)))
        ranked = model_lead({k: v["log_evidence"] for k, v in step.models.items()})
        if self.switch_nats is not None and ranked is not None and ranked[0] != self.model:
            going_on = step.chosen is not None
            if (going_on and ranked[2] >= self.switch_nats) or (
                    not going_on and step.n < self.max_measurements):
                self.switch = ranked[0]  # a stop too: the leader is fitted next
                return
        self._send("on_step", step)

    def on_reading(self, n: int, measurement: Measurement) -> None:
        self._send("on_reading", n, measurement)

    def on_progress(self, n: int, text: str) -> None:
        self._send("on_progress", n, text)


def decide_nats(config: MissionConfig) -> float:
    """The lead an auto mission waits for: ``decide_models``, else
    :data:`ground.records.AUTO_DECIDE_NATS`."""
    return float(config.decide_models) or AUTO_DECIDE_NATS


class AutoMission:
    """The ``--model auto`` mission of ``config`` (``config.model == "auto"``); see the module
    docstring.  ``next_point()``, ``tell(...)``, ``posterior()``, :attr:`done`,
    :attr:`result`, :attr:`step`, :attr:`measurements`, :attr:`readings` as
    :class:`ground.mission.loop.Mission`'s.  ``fast_replay``: the prior readings' steps skip
    their inquiry (every phase's :class:`~ground.mission.loop.Mission` gets their points as
    ``replay_points``; the evidences that decide a switch of model are still computed at every
    step); only with ``plan_depth`` 1, else a full replay."""

    def __init__(self, config: MissionConfig, observers: Iterable[MissionObserver] = (),
                 prior_readings: Iterable[Measurement | Mapping[str, Any]] = (), *,
                 fast_replay: bool = False) -> None:
        if config.model != MODEL_AUTO:
            raise ValueError(f"auto mission: config.model is {config.model!r}, not 'auto'")
        self.config = config
        self.decide_nats = decide_nats(config)
        self._observers = list(observers)
        self._t_start = time.perf_counter()
        for obs in self._observers:
            fn = getattr(obs, "on_start", None)
            if fn is not None:
                fn(config.to_dict())
        self._prior = [Measurement.from_any(r) for r in prior_readings]
        self._replay_points = (replay_points_of(self._prior)
                               if fast_replay and config.plan_depth == 1 else [])
        self._divergences: list[int] = []
        self._phases: list[dict[str, Any]] = []
        self._runs: list[tuple[Mission, _Phase]] = []
        self._result: MissionResult | None = None
        self._mission = self._start(config.compare_models[0], [])

    def _start(self, model: str, known: list[Measurement]) -> Mission:
        """A phase fitting ``model`` on the readings ``known`` (then the prior ones left)."""
        cfg = dataclasses.replace(self.config, model=model, decide_models=self.decide_nats,
                                  evidence_every_step=True)
        self._phases.append({"model": model, "from_reading": len(known)})
        last = len(self._phases) >= AUTO_MAX_PHASES
        self._phase = _Phase(self._observers, model, None if last else self.decide_nats,
                             self.config.max_measurements)
        # the prior readings are told here, one step at a time, so that a switch of model
        # happens at the same reading as when they were taken
        mission = Mission(cfg, [self._phase], known_readings=known,
                          replay_points=self._replay_points)
        self._runs.append((mission, self._phase))
        return mission

    # ---- state (as Mission's)

    @property
    def done(self) -> bool:
        return self._result is not None

    @property
    def result(self) -> MissionResult | None:
        return self._result

    @property
    def step(self) -> Step | None:
        return self._mission.step

    @property
    def n(self) -> int:
        return self._mission.n

    @property
    def measurements(self) -> list[Measurement]:
        return self._mission.measurements

    @property
    def readings(self) -> list[tuple[float, float, float]]:
        return self._mission.readings

    @property
    def model(self) -> str:
        """The model fitted now."""
        return self._mission.config.model

    # ---- ask / tell

    def next_point(self) -> tuple[float, float] | None:
        """The next point to measure (x_cm, y_cm), or None once the mission has stopped."""
        while self._result is None:
            point = self._mission.next_point()
            if self._phase.switch is not None:  # another model leads by the decision margin
                self._mission = self._start(self._phase.switch, self._mission.measurements)
                continue
            n = self._mission.n
            if point is not None and n < len(self._prior):  # resuming: answered already
                meas = self._prior[n]
                if meas.requested_x is not None and meas.requested_y is not None and (
                        meas.requested_x, meas.requested_y) != point:
                    self._divergences.append(n)
                self._mission.tell(meas)
                continue
            if point is not None:
                return point
            res = self._mission.result
            assert res is not None
            self._finish(res)
        return None

    def tell(self, x_cm: float | Measurement, y_cm: float | None = None,
             value: float | None = None) -> None:
        """Hand over a reading for the point last returned by :meth:`next_point`."""
        if self._result is not None:
            raise RuntimeError(f"tell: the mission is done (stop: {self._result.stop_reason}); "
                               "no reading is wanted")
        self._mission.tell(x_cm, y_cm, value)

    def posterior(self) -> Posterior:
        """The posterior of the model fitted now, given every reading told so far."""
        return self._mission.posterior()

    # ---- the end

    def _other_params(self, name: str, res: MissionResult) -> dict[str, Any]:
        """Posterior of model ``name`` (not the final phase's) on the final readings."""
        config = self.config
        model = config.make_model(name)
        data = self._mission._data  # the final readings, as the phase's inference saw them
        n = res.n_measurements
        idx = list(config.compare_models).index(name)
        run = nested.run_nested(model, data, n_live=config.n_live,
                                rng=step_rng(config.seed, n, PURPOSE_COMPARED + idx))
        w = np.exp(np.asarray(run.log_w) - np.max(run.log_w))
        stats = posterior_stats(model, run.theta, w)
        tol = parameter_tolerances(model, stats.mean, config.tolerance_cm, config.tolerances)
        out = {}
        for i, p in enumerate(model.params):
            entry = {"mean": float(stats.mean[i]), "sd": float(stats.sd[i]),
                     "lo95": float(stats.lo[i]), "hi95": float(stats.hi[i]), "unit": p.unit,
                     "tolerance": float(tol[i]), "settled": bool(stats.sd[i] < tol[i])}
            if np.isfinite(stats.periods[i]):
                entry["period"] = float(stats.periods[i])
            out[p.name] = entry
        return out

    def _finish(self, res: MissionResult) -> None:
        ranked = model_lead({k: v["log_evidence"] for k, v in res.models.items()})
        assert ranked is not None, "an auto mission compares two or more models"
        winner, runner_up, lead = ranked
        decided = lead >= self.decide_nats
        settled = all(p.get("settled", True) for p in res.estimate["params"].values())
        if decided and winner == self.model:
            verdict = "decided"
        elif res.stop_reason == "max_measurements":
            verdict = "the readings ran out"
        elif winner != self.model:
            verdict = "the leader kept changing"
        else:
            verdict = "no reading left can tell them apart"
        converged = bool(res.converged and settled and decided and winner == self.model)
        reason = res.stop_reason
        if converged:
            reason = "converged"
        elif reason == "converged":  # parameters settled, models not decided
            reason = "uninformative"
        models = {}
        for name, ev in res.models.items():
            params = (res.estimate["params"] if name == self.model
                      else self._other_params(name, res))
            models[name] = {"params": params, "log_evidence": float(ev["log_evidence"]),
                            "log_evidence_err": float(ev["log_evidence_err"])}
        comparison = {"models": models, "winner": winner, "runner_up": runner_up,
                      "lead_nats": float(lead), "decide_nats": self.decide_nats,
                      "decided": bool(decided), "verdict": verdict,
                      "phases": list(self._phases)}
        times = [t for _m, phase in self._runs for t in phase.times]
        timing = {"wall_s": time.perf_counter() - self._t_start,
                  "inference_s": [a for a, _b in times], "inquiry_s": [b for _a, b in times]}
        diverged = sorted(set(self._divergences))
        self._result = dataclasses.replace(
            res, converged=converged, stop_reason=reason, timing=timing,
            resume_divergences=diverged, config=self.config.to_dict(), comparison=comparison)
        for obs in self._observers:
            fn = getattr(obs, "on_finish", None)
            if fn is not None:
                fn(self._result)


def run_mission(config: MissionConfig, source: ReadingSource | None,
                observers: Iterable[MissionObserver] = (),
                prior_readings: Iterable[Measurement | Mapping[str, Any]] = (), *,
                edge_lag: int | None = None, fast_replay: bool = False,
                replay_plans: Mapping[int, tuple[int, int, bool]] | None = None) -> MissionResult:
    """Run the mission of ``config`` with ``source`` answering: an :class:`AutoMission` for
    ``model="auto"`` (one reading at a time: its phases ask and tell, whatever
    ``plan_depth``), else :func:`ground.mission.loop.run_mission` (``edge_lag``,
    ``fast_replay``, ``replay_plans``: see there); the result."""
    if config.model != MODEL_AUTO:
        return run_one_model(config, source, observers, prior_readings, edge_lag=edge_lag,
                             fast_replay=fast_replay and config.plan_depth == 1,
                             replay_plans=replay_plans)
    mission = AutoMission(config, observers, prior_readings, fast_replay=fast_replay)
    while (point := mission.next_point()) is not None:
        if source is None:
            raise ValueError("mission: no reading source and the prior readings ran out")
        meas = source.measure(*point)
        mission.tell(meas if isinstance(meas, Measurement) else Measurement.from_any(meas))
    assert mission.result is not None
    return mission.result


__all__ = ["AutoMission", "decide_nats", "run_mission"]
