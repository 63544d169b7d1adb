"""The mission loop: prior -> choose a point -> reading -> inference -> repeat.

This is the cycle of learning of Knuth, Erner & Frasso (2007): the inference engine (nested
sampling, :mod:`ground.science.nested`) turns the readings into posterior hypotheses and evidences;
the
inquiry engine (:mod:`ground.science.inquiry`) picks the reading with the most expected information
(eq. 14) while the shape is searched for, and the one that most reduces the tolerance-scaled
posterior variances once it is found (``hybrid`` criterion); the loop stops when every
parameter's posterior sd is below its tolerance.

One step n (readings so far): nested sampling on readings 1..n (``n_live`` live points) gives
the posterior mean/sd/95% interval, the evidence and K = 150 equally weighted hypotheses (for
figures and logs); the stopping rule is checked (a stop, or sds within ``confirm_margin`` of
their tolerances, is redone by a finer run with ``confirm_n_live`` live points, which then
decides and is the posterior used and reported); otherwise the
candidates are scored with thousands of weighted posterior samples (see
:mod:`ground.science.inquiry`) and the best is measured.  When the mission stops, the evidence of
every
model in ``compare_models`` is computed on the final readings.  With ``decide_models``, a step
whose parameters are settled but whose best model does not yet lead by that many nats measures
the point that best tells the models apart instead of stopping (criterion ``discriminate``).

Contract (PLAN.md, "Mission loop contract"):

* ``run_mission(config, source, observers=(), prior_readings=()) -> MissionResult``.
* ``source`` is any :class:`ReadingSource`: ``measure(x_cm, y_cm) -> Measurement``.  The loop never
  knows how a reading arrives (in-process simulator, Zenoh, ...).
* ``prior_readings``: readings already taken (resume after a ground restart).  The loop replays
  them: step n is recomputed from readings 1..n exactly as in the original run and the prior
  reading n+1 is used instead of asking the source, so observers (the mission log) see the same
  steps and readings again and the loop continues with the same decisions an uninterrupted run
  would make.  Where a recomputed choice differs from the point a prior reading was requested at,
  the step number is listed in ``MissionResult.resume_divergences``.
* Determinism: every random choice of step n uses ``np.random.default_rng([seed, n, purpose])``
  (no RNG state carried across steps).
* Observers get ``on_start(config_dict)``, ``on_step(step)``, ``on_reading(n, measurement)``
  (n = 1, 2, ...) and ``on_finish(result)``; any of these methods may be missing.

Lengths in cm, angles in degrees, log evidences in nats, times in seconds.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ground.mission.config import MissionConfig
from ground.mission.sources import Measurement, ReadingSource
from ground.science import nested
from ground.science.inquiry import (
    CostContext,
    Decision,
    PosteriorStats,
    ScoringSet,
    StopDecision,
    choose_discriminating_point,
    choose_point,
    parameter_tolerances,
    posterior_box,
    posterior_stats,
    rejection_posterior,
    stop_rule,
    top_weight_points,
)
from ground.science.models import Data, Model

# purposes of the per-step random generators: default_rng([seed, n, purpose])
PURPOSE_INFER = 0
PURPOSE_INQUIRE = 1
PURPOSE_HYPOTHESES = 2
PURPOSE_SCORING = 3
PURPOSE_CONFIRM = 4
PURPOSE_DISCRIMINATE = 5
PURPOSE_EVIDENCE = 10  # + index of the model in config.compare_models



def step_rng(seed: int, n: int, purpose: int) -> np.random.Generator:
    """The random generator of step ``n`` (readings so far) for ``purpose`` (see PURPOSE_*)."""
    return np.random.default_rng([int(seed), int(n), int(purpose)])


# ----------------------------------------------------------------------------------------------
# Configuration, steps and result


@dataclass(frozen=True)
class Step:
    """The ground's reasoning at one step (plain numpy/Python data; what logs and figures use).

    n: readings so far.  model, names, units: fitted model and its parameters.
    mean, sd, lo95, hi95: posterior summary per parameter (model units).
    tolerances: the stopping rule's tolerance on each sd (model units).
    models: per model ``{"log_z", "log_z_err"}`` (nats) computed at this step.
    hypotheses: the K equally weighted posterior hypotheses (K, d).
    candidates_x, candidates_y, entropy: every candidate scored (cm, nats); the first
        ``n_coarse`` are the jittered coarse grid (the entropy map), the rest refinements.
    information: expected information of each candidate (nats).
    chosen: the next measurement point (x, y) in cm, None when the mission stops here.
    chosen_information: its expected information (nats).
    stop, converged, stop_reason: the stopping decision (reason None while going on).
    scoring_source, scoring_size: which hypotheses scored the candidates and how many.
    criterion: the inquiry criterion used at this step (``entropy`` or ``variance``).
    inference_s, inquiry_s: compute time of this step (s).
    """

    n: int
    model: str
    names: list[str]
    units: list[str]
    mean: np.ndarray
    sd: np.ndarray
    lo95: np.ndarray
    hi95: np.ndarray
    tolerances: np.ndarray
    models: dict[str, dict[str, float]]
    hypotheses: np.ndarray
    candidates_x: np.ndarray
    candidates_y: np.ndarray
    entropy: np.ndarray
    information: np.ndarray
    n_coarse: int
    chosen: tuple[float, float] | None
    chosen_information: float | None
    stop: bool
    converged: bool
    stop_reason: str | None
    scoring_source: str
    scoring_size: int
    criterion: str
    inference_s: float
    inquiry_s: float


@dataclass(frozen=True)
class MissionResult:
    """The outcome of a mission.

    converged: every sd below tolerance; stop_reason: ``converged``, ``max_measurements`` or
    ``uninformative``; n_measurements: readings used (prior ones included).
    estimate: ``{"model": name, "params": {name: {"mean", "sd", "lo95", "hi95", "unit",
        "tolerance", "settled"}}}``; ``settled``: sd below the tolerance (a mission stopped as
        ``uninformative`` says here which parameters the readings cannot pin down, e.g. the
        size of a square whose far sides are all off the field).
    models: per model ``{"log_evidence", "log_evidence_err"}`` (nats) on the final data.
    measurements: every reading in order (requested and reached points filled in).
    timing: ``wall_s`` and per-step lists ``inference_s``, ``inquiry_s`` (s).
    resume_divergences: steps whose recomputed choice differed from a prior reading's request.
    seed, config: the mission's seed and plain configuration.
    """

    converged: bool
    stop_reason: str
    n_measurements: int
    estimate: dict[str, Any]
    models: dict[str, dict[str, float]]
    measurements: list[Measurement]
    timing: dict[str, Any]
    resume_divergences: list[int]
    seed: int
    config: dict[str, Any]

    def interval_covers(self, truth: Mapping[str, float] | Sequence[float]) -> dict[str, bool]:
        """Is each true parameter inside its 95% credible interval (periodic ones unwrapped)?"""
        params = self.estimate["params"]
        names = list(params)
        if not isinstance(truth, Mapping):
            truth = dict(zip(names, truth, strict=True))
        out = {}
        for name in names:
            p = params[name]
            t = float(truth[name])
            period = p.get("period")
            if period:
                t = p["mean"] + (t - p["mean"] + period / 2) % period - period / 2
            out[name] = bool(p["lo95"] <= t <= p["hi95"])
        return out


# ----------------------------------------------------------------------------------------------
# One step of reasoning


def _infer(model: Model, data: Data, config: MissionConfig, n: int, purpose: int,
           n_live: int | None = None) -> Any:
    return nested.run_nested(model, data, n_live=n_live or config.n_live,
                             rng=step_rng(config.seed, n, purpose))


def _scoring_set(model: Model, data: Data, res: Any, hypotheses: np.ndarray,
                 config: MissionConfig, n: int) -> ScoringSet:
    """Hypotheses to score candidates with (see :mod:`ground.science.inquiry`): the K resampled
    ones, or
    rejection samples (box around the nested posterior), else pooled with the dead points."""
    iq = config.inquiry
    if iq.scoring == "resampled":
        k = len(hypotheses)
        return ScoringSet(hypotheses, np.full(k, 1.0 / k), "resampled")
    theta, w = top_weight_points(res.theta, res.log_w, iq.max_weight_points)
    box = posterior_box(model, theta, w) if len(data) else None
    samples, sw = rejection_posterior(
        model, data, step_rng(config.seed, n, PURPOSE_SCORING), target=iq.rejection_target,
        budget=iq.rejection_budget, box=box, defensive=iq.rejection_defensive,
    )
    ess_r = 1.0 / np.sum(sw**2) if len(sw) else 0.0
    if ess_r >= iq.rejection_min:
        return ScoringSet(samples, sw, "rejection")
    if ess_r < 1.0:
        return ScoringSet(theta, w, "dead points")
    # pool both estimates of the posterior, each weighted by its effective size
    ess_d = 1.0 / np.sum(w**2)
    a = ess_r / (ess_r + ess_d)
    return ScoringSet(np.concatenate([samples, theta]), np.concatenate([a * sw, (1 - a) * w]),
                      "pooled")


def _assess(model: Model, res: Any, config: MissionConfig, n: int
            ) -> tuple[PosteriorStats, np.ndarray, StopDecision]:
    """Posterior statistics of a nested-sampling run, the tolerances and the stopping decision
    after ``n`` readings."""
    stats = posterior_stats(model, res.theta, np.exp(np.asarray(res.log_w) - np.max(res.log_w)))
    tol = parameter_tolerances(model, stats.mean, config.tolerance_cm, config.tolerances)
    return stats, tol, stop_rule(stats.sd, tol, n, config.max_measurements)


def model_lead(log_z: Mapping[str, float]) -> tuple[str, str, float] | None:
    """The best model, the runner-up and by how many nats the best one's log evidence leads
    (None for fewer than two models)."""
    z = sorted(((v, k) for k, v in log_z.items()), reverse=True)
    if len(z) < 2:
        return None
    return z[0][1], z[1][1], z[0][0] - z[1][0]


def models_decided(models: Mapping[str, Mapping[str, float]], nats: float) -> bool:
    """Does the best model's log evidence (``log_z``) lead every other's by ``nats`` or more?"""
    lead = model_lead({k: v["log_z"] for k, v in models.items()})
    return lead is None or lead[2] >= nats


def _discriminate(runs: Mapping[str, tuple[Model, Any]], models: Mapping[str, Mapping[str, float]],
                  data: Data, config: MissionConfig, n: int,
                  last: tuple[float, float] | None,
                  hypotheses: Mapping[str, np.ndarray]) -> Decision:
    """The reading that best tells the compared models apart, each scored with its own
    posterior samples (as the fitted model's, :func:`_scoring_set`); ``hypotheses``: the K
    resampled ones already drawn this step, by model name."""
    names = list(runs)
    sets = []
    for name in names:
        m, r = runs[name]
        hyp = hypotheses.get(name)
        if hyp is None:
            hyp = np.asarray(r.posterior_samples(config.inquiry.k_hypotheses,
                                                 step_rng(config.seed, n, PURPOSE_HYPOTHESES)))
        sets.append(_scoring_set(m, data, r, hyp, config, n))
    return choose_discriminating_point(
        [runs[k][0] for k in names], sets, [models[k]["log_z"] for k in names],
        step_rng(config.seed, n, PURPOSE_DISCRIMINATE), config.inquiry,
        reachable=config.reachable, context=CostContext(position=last, n=n),
    )


def _evidence(res: Any) -> dict[str, float]:
    return {"log_z": float(res.log_z), "log_z_err": float(res.log_z_err)}


def _notify(observers: Sequence[Any], method: str, *args: Any) -> None:
    for obs in observers:
        fn = getattr(obs, method, None)
        if fn is not None:
            fn(*args)


def run_mission(
    config: MissionConfig,
    source: ReadingSource | None,
    observers: Iterable[Any] = (),
    prior_readings: Iterable[Measurement | Mapping[str, Any]] = (),
) -> MissionResult:
    """Run a mission: choose points, take readings from ``source``, infer, until stopped.

    ``source`` may be None only if the prior readings already end the mission.
    Returns a :class:`MissionResult`; observers see every step and reading (see module doc).
    """
    observers = list(observers)
    prior = [Measurement.from_any(r) for r in prior_readings]
    model = config.make_model()
    t_start = time.perf_counter()
    _notify(observers, "on_start", config.to_dict())

    data = Data.empty()
    measurements: list[Measurement] = []
    inference_s: list[float] = []
    inquiry_s: list[float] = []
    divergences: list[int] = []
    other_models = [m for m in config.compare_models if m != config.model]
    n = 0
    while True:
        # ---- inference on the readings so far
        t0 = time.perf_counter()
        res = _infer(model, data, config, n, PURPOSE_INFER)
        stats, tol, decision = _assess(model, res, config, n)
        confirmed = False
        near = not decision.stop and bool(np.all(stats.sd < config.confirm_margin * tol))
        if config.confirm_n_live and (decision.converged or near):
            res = _infer(model, data, config, n, PURPOSE_CONFIRM, config.confirm_n_live)
            stats, tol, decision = _assess(model, res, config, n)
            confirmed = True
        hyp = np.asarray(res.posterior_samples(config.inquiry.k_hypotheses,
                                               step_rng(config.seed, n, PURPOSE_HYPOTHESES)))
        models = {config.model: _evidence(res)}
        final = decision.stop
        t1 = time.perf_counter()

        # ---- inquiry
        choice: Decision | None = None
        scoring = None
        last = measurements[-1].point if measurements else None
        if not final:
            scoring = _scoring_set(model, data, res, hyp, config, n)
            choice = choose_point(
                model, scoring, step_rng(config.seed, n, PURPOSE_INQUIRE), config.inquiry,
                reachable=config.reachable, context=CostContext(position=last, n=n), scale=tol,
                data=data,
            )
            if choice.max_information < config.inquiry.min_information:
                decision = StopDecision(True, False, "uninformative")
                final = True
        t2 = time.perf_counter()
        deciding = decision.converged and config.decide_models > 0 and bool(other_models)
        runs = {config.model: (model, res)}
        if final or config.evidence_every_step or deciding:
            for name in other_models:
                idx = list(config.compare_models).index(name)
                other = config.make_model(name)
                r = _infer(other, data, config, n, PURPOSE_EVIDENCE + idx,
                           config.confirm_n_live if confirmed else None)
                models[name] = _evidence(r)
                runs[name] = (other, r)
        t3 = time.perf_counter()
        if deciding and n < config.max_measurements and not models_decided(
                models, config.decide_models):
            choice = _discriminate(runs, models, data, config, n, last, {config.model: hyp})
            if choice.max_information >= config.inquiry.min_information:
                decision = StopDecision(False, True, None)
                final = False
        t4 = time.perf_counter()
        inference_s.append((t1 - t0) + (t3 - t2))
        inquiry_s.append((t2 - t1) + (t4 - t3))

        empty = np.empty(0)
        step = Step(
            n=n, model=config.model, names=model.names, units=[p.unit for p in model.params],
            mean=stats.mean, sd=stats.sd, lo95=stats.lo, hi95=stats.hi, tolerances=tol,
            models=models,
            hypotheses=hyp,
            candidates_x=choice.x if choice else empty,
            candidates_y=choice.y if choice else empty,
            entropy=choice.entropy if choice else empty,
            information=choice.information if choice else empty,
            n_coarse=choice.n_coarse if choice else 0,
            chosen=None if final or choice is None else choice.chosen,
            chosen_information=None if choice is None else choice.best_information,
            stop=final, converged=decision.converged, stop_reason=decision.reason,
            scoring_source=scoring.source if scoring else "",
            scoring_size=scoring.weights.size if scoring else 0,
            criterion=choice.criterion if choice else "",
            inference_s=inference_s[-1], inquiry_s=inquiry_s[-1],
        )
        _notify(observers, "on_step", step)
        if final:
            break

        # ---- the reading
        assert choice is not None
        cx, cy = choice.chosen
        if n < len(prior):
            meas = prior[n]
            if meas.requested_x is None or meas.requested_y is None:
                meas = dataclasses.replace(meas, requested_x=cx, requested_y=cy)
            elif (meas.requested_x, meas.requested_y) != (cx, cy):
                divergences.append(n)
        else:
            if source is None:
                raise ValueError("mission: no reading source and the prior readings ran out")
            meas = source.measure(cx, cy)
            if not isinstance(meas, Measurement):
                meas = Measurement.from_any(meas)
            meas = dataclasses.replace(meas, requested_x=cx, requested_y=cy)
        px, py = meas.point
        data = data.append(px, py, meas.value)
        measurements.append(meas)
        n += 1
        _notify(observers, "on_reading", n, meas)

    periods = stats.periods
    params = {}
    for i, p in enumerate(model.params):
        entry = {"mean": float(stats.mean[i]), "sd": float(stats.sd[i]),
                 "lo95": float(stats.lo[i]), "hi95": float(stats.hi[i]), "unit": p.unit,
                 "tolerance": float(tol[i]), "settled": bool(stats.sd[i] < tol[i])}
        if np.isfinite(periods[i]):
            entry["period"] = float(periods[i])
        params[p.name] = entry
    result = MissionResult(
        converged=decision.converged,
        stop_reason=str(decision.reason),
        n_measurements=len(measurements),
        estimate={"model": config.model, "params": params},
        models={k: {"log_evidence": v["log_z"], "log_evidence_err": v["log_z_err"]}
                for k, v in models.items()},
        measurements=measurements,
        timing={"wall_s": time.perf_counter() - t_start, "inference_s": inference_s,
                "inquiry_s": inquiry_s},
        resume_divergences=divergences,
        seed=int(config.seed),
        config=config.to_dict(),
    )
    _notify(observers, "on_finish", result)
    return result


class StepRecorder:
    """An observer that keeps every :class:`Step` (for figures)."""

    def __init__(self) -> None:
        self.steps: list[Step] = []

    def on_step(self, step: Step) -> None:
        self.steps.append(step)


__all__ = [
    "MissionResult", "Step", "StepRecorder", "model_lead", "models_decided", "run_mission",
    "step_rng",
]
