"""The mission loop: prior -> choose a point -> reading -> inference -> repeat.

This is the cycle of learning of Knuth, Erner & Frasso (2007): the inference engine (nested
sampling, :mod:`ground.science.nested`) turns the readings into posterior hypotheses and
evidences; the inquiry engine (:mod:`ground.science.inquiry`) picks the reading with the most
expected information (eq. 14) while the shape is searched for, and the one that most reduces the
tolerance-scaled posterior variances once it is found (``hybrid`` criterion); the loop stops when
every parameter's posterior sd is below its tolerance.

One step n (readings so far): nested sampling on readings 1..n (``n_live`` live points) gives
the posterior mean/sd/95% interval, the evidence and K = 150 equally weighted hypotheses (for
figures and logs); the stopping rule is checked (a stop, or sds within ``confirm_margin`` of
their tolerances, is redone by a finer run with ``confirm_n_live`` live points, which then
decides and is the posterior used and reported); otherwise the candidates are scored with
thousands of weighted posterior samples (see :mod:`ground.science.inquiry`) and the best is
measured.  When the mission stops, the evidence of every model in ``compare_models`` is computed
on the final readings.  With ``decide_models``, a step whose parameters are settled but whose
best model does not yet lead by that many nats measures the point that best tells the models
apart instead of stopping (criterion ``discriminate``).

Under a sensor model with a footprint or inferred sensor parameters (``MissionConfig.sensor``)
the posterior includes the inferred sensor parameters (reported beside the shape's; their
tolerance is their prior width, so the stop waits for the shape only), the candidates are
scored by the mutual information between the reading and all parameters (criterion
``information``: :func:`ground.science.inquiry.choose_point_information`), and the calibration
patches (``MissionConfig.patches``) are candidates too when a level or the noise is inferred; a
reading taken on one is marked ``extras["calibration"] = True`` (with ``extras["patch"]``, its
colour) and its step ``calibration = True``.  ``decide_models`` is not used there.

Two ways to run it
------------------
* Ask/tell: :class:`Mission` is the stepper.  ``next_point()`` runs the next step and returns the
  point to measure, ``tell(x, y, value)`` hands it the reading; the caller takes the readings
  however it likes (a person with a hand-held sensor, a notebook, another event loop)::

      mission = Mission(MissionConfig(seed=7))
      while (point := mission.next_point()) is not None:
          mission.tell(*point, read_the_sensor_at(*point))
      print(mission.result.estimate)

* ``run_mission(config, source, observers=(), prior_readings=()) -> MissionResult`` is that
  loop with a :class:`~ground.mission.sources.ReadingSource` answering the points.

Contract
--------
* ``source`` is any :class:`ReadingSource`: ``measure(x_cm, y_cm) -> Measurement``.  The loop never
  knows how a reading arrives (in-process simulator, Zenoh, a person, ...).
* ``prior_readings``: readings already taken (resume after a ground restart).  The loop replays
  them: step n is recomputed from readings 1..n exactly as in the original run and the prior
  reading n+1 is used instead of asking for one, so observers (the mission log) see the same
  steps and readings again and the loop continues with the same decisions an uninterrupted run
  would make.  Where a recomputed choice differs from the point a prior reading was requested at,
  the step number is listed in ``MissionResult.resume_divergences``.
* Determinism: every random choice of step n uses ``np.random.default_rng([seed, n, purpose])``
  (:func:`step_rng`; no RNG state carried across steps), so the same seed and readings give the
  same steps and result, bit for bit, through either way of running.
* Observers (:class:`MissionObserver`) get ``on_start(config_dict)``, ``on_step(step)``,
  ``on_reading(n, measurement)`` (n = 1, 2, ...) and ``on_finish(result)``, in that order
  (a step, then the reading at the point it chose); any of these methods may be missing.
* Evidences are named ``log_evidence`` and ``log_evidence_err`` (nats) everywhere: in
  ``Step.models``, :class:`Posterior` and ``MissionResult.models``.

Lengths in cm, angles in degrees, log evidences in nats, times in seconds.
"""

from __future__ import annotations

import dataclasses
import itertools
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from ground.mission.config import MissionConfig
from ground.mission.sources import Measurement, ReadingSource
from ground.records import (
    PLAN_DEPTH_AUTO,
    PLAN_FULL_DEPTH,
    PLAN_KEEP,
    PLAN_MAX_DEPTH,
    PLAN_MAX_NODES,
    PLAN_MIN_BRANCH,
    PLAN_POLICY_MIN_ALIVE,
    PLAN_POLICY_POINTS,
    PLAN_POLICY_SAMPLES,
    PLAN_POLICY_SPACING,
    PLAN_POLICY_STEPS,
    PLAN_REFRESH_ESS,
    PLAN_REFRESH_SIZE,
    PLAN_REFRESH_STEPS,
    PLAN_STOP_MARGIN,
    PLAN_TAIL_CANDIDATES,
    PLAN_TAIL_NODES,
    SENSOR_DLOGZ,
    SENSOR_LIVE_FRACTION,
    SENSOR_MAX_CALLS,
    SENSOR_MIN_LIVE,
    SENSOR_REUSE_ESS,
)
from ground.science import nested, reuse
from ground.science.check import (
    MAX_WIDENINGS,
    ModelCheck,
    check_model,
    outside_box,
    widened_box,
)
from ground.science.inquiry import (
    CostContext,
    Decision,
    PosteriorStats,
    ScoringSet,
    StopDecision,
    candidate_grid,
    choose_discriminating_point,
    choose_point,
    choose_point_information,
    parameter_tolerances,
    posterior_box,
    posterior_stats,
    predicted_information,
    rejection_posterior,
    stop_rule,
    top_weight_points,
)
from ground.science.models import Data, Model
from ground.science.plan import (
    TAIL_BOUNDS,
    Choice,
    Chooser,
    PlanNode,
    PlanTree,
    Policy,
    Skeleton,
    grow,
    lookahead_choice,
    node_class_probabilities,
    policy_classes,
    reading_classes,
)
from ground.science.sensor import Patch, finite_number
from protocol.messages import MAX_POLICY_COLUMNS
from protocol.plans import expand, next_node

# purposes of the per-step random generators: default_rng([seed, n, purpose])
PURPOSE_INFER = 0
PURPOSE_INQUIRE = 1
PURPOSE_HYPOTHESES = 2
PURPOSE_SCORING = 3
PURPOSE_CONFIRM = 4
PURPOSE_DISCRIMINATE = 5
PURPOSE_BOUNDARY = 6
PURPOSE_PLAN = 7  # + the node's number in the plan's growth: default_rng([seed, n, 7, k])
PURPOSE_LOOK = 8  # + the follow-up's number in the two-step lookahead
PURPOSE_REFRESH = 9  # the fresh samples of a plan's deep nodes (ground.science.plan.rejuvenate)
PURPOSE_POLICY = 11  # the hypotheses of a plan's policy (ground.science.plan.policy_classes)
PURPOSE_EVIDENCE = 10  # + index of the model in config.compare_models
PURPOSE_REWEIGHT = 40  # the levels and noise drawn again for a reweighted posterior
PURPOSE_RETRY = 1000  # + the purpose of a run that spent its likelihood-call budget
CHECK_POINTS = 2000
"""Heaviest weighted posterior points the model check averages over."""


def step_rng(seed: int, n: int, purpose: int) -> np.random.Generator:
    """The random generator of step ``n`` (readings so far) for ``purpose`` (see PURPOSE_*)."""
    return np.random.default_rng([int(seed), int(n), int(purpose)])


# ----------------------------------------------------------------------------------------------
# Configuration, steps and result


@dataclass(frozen=True)
class PosteriorSummary:
    """What a :class:`Step` and a :class:`Posterior` both say about the posterior after ``n``
    readings: the fitted model, its parameters' names and units, and per parameter (d,) the
    posterior mean, sd, central 95 % interval and the stopping rule's tolerance on the sd
    (model units: cm, degrees)."""

    n: int
    model: str
    names: list[str]
    units: list[str]
    mean: np.ndarray
    sd: np.ndarray
    lo95: np.ndarray
    hi95: np.ndarray
    tolerances: np.ndarray


@dataclass(frozen=True)
class Step(PosteriorSummary):
    """The ground's reasoning at one step (plain numpy/Python data; what logs and figures use).

    n: readings so far.  model, names, units: fitted model and its parameters.
    mean, sd, lo95, hi95: posterior summary per parameter (model units).
    tolerances: the stopping rule's tolerance on each sd (model units).
    models: per model ``{"log_evidence", "log_evidence_err"}`` (nats) computed at this step.
    hypotheses: the K equally weighted posterior hypotheses (K, d).
    candidates_x, candidates_y, entropy: every candidate scored (cm, nats); the first
        ``n_coarse`` are the jittered coarse grid (the entropy map), the rest refinements.
    information: expected information of each candidate (nats).
    chosen: the next measurement point (x, y) in cm, None when the mission stops here.
    chosen_information: its expected information (nats).
    stop, converged, stop_reason: the stopping decision (reason None while going on).
    scoring_source, scoring_size: which hypotheses scored the candidates and how many.
    criterion: the inquiry criterion used at this step (``entropy``, ``variance``,
        ``discriminate`` or ``information``).
    inference_s, inquiry_s: compute time of this step (s).
    calibration: the chosen point is a calibration reference patch (its reading is marked
        ``extras["calibration"] = True``).
    model_check: :meth:`ground.science.check.ModelCheck.to_dict` of this step's posterior
        (statistic, p-value, alarm level, prior-boundary flags, ok, advice).
    plan: with ``plan_depth > 1``, the contingent plan this step made (rooted at ``chosen``;
        :class:`ground.science.plan.PlanTree`), else None; plan_s, plan_cpu_s: its compute
        time, wall clock and this process's CPU (s).
    reweighted: with plans, the posterior the last plan predicted for this step: the samples
        that planned it reweighted by the outcome classes of the readings told since
        (``{"readings", "mean", "sd"}``, model units), beside this step's full posterior
        (``mean``, ``sd``); None without a plan.
    step_cpu_s: this process's CPU time of the step's inference and inquiry, the plan not
        included (s).
    replayed: a step of a fast replay (``replay_points``: a takeover): its inference, stopping
        rule and model check were computed, its inquiry was not (no candidates; ``chosen`` is
        the point its reading had been requested at).
    """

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
    calibration: bool = False
    model_check: dict[str, Any] | None = None
    plan: PlanTree | None = None
    plan_s: float = 0.0
    plan_cpu_s: float = 0.0
    reweighted: dict[str, Any] | None = None
    step_cpu_s: float = 0.0
    replayed: bool = False


@dataclass(frozen=True)
class MissionResult:
    """The outcome of a mission.

    converged: every sd below tolerance; stop_reason: ``converged``, ``max_measurements``,
    ``uninformative``, ``model_misfit``, ``prior_boundary`` (the model check failed) or
    ``inference_incomplete`` (the last step's nested sampling spent its likelihood-call budget
    twice, :func:`_infer`; such a step before the last neither stops the mission nor checks
    it, and chooses the next reading from its incomplete posterior); n_measurements: readings
    used (prior ones included).
    estimate: ``{"model": name, "params": {name: {"mean", "sd", "lo95", "hi95", "unit",
        "tolerance", "settled"}}}``; ``settled``: sd below the tolerance (a mission stopped as
        ``uninformative`` says here which parameters the readings cannot pin down, e.g. the
        size of a square whose far sides are all off the field).
    models: per model ``{"log_evidence", "log_evidence_err"}`` (nats) on the final data.
    measurements: every reading in order (requested and reached points filled in).
    timing: ``wall_s`` and per-step lists ``inference_s``, ``inquiry_s`` (s).
    resume_divergences: steps whose recomputed choice differed from a prior reading's request.
    seed, config: the mission's seed and plain configuration.
    comparison: with ``--model auto`` (:mod:`ground.mission.auto`), every compared model's
        parameters and evidence, the winner, its lead and the verdict
        (:class:`ground.records.ModelComparison`); None for one fitted model.
    model_check: the final step's model check (:meth:`ground.science.check.ModelCheck.to_dict`;
        ``stop_reason`` is ``model_misfit`` or ``prior_boundary`` when it failed).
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
    comparison: dict[str, Any] | None = None
    model_check: dict[str, Any] | None = None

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
           n_live: int | None = None, observers: Sequence[Any] = ()) -> Any:
    """Nested sampling on ``data`` for step ``n`` (``purpose``'s stream, ``n_live`` or the
    config's live points).  Under a sensor model that infers sensor parameters the default is
    :data:`~ground.records.SENSOR_LIVE_FRACTION` of the config's live points (at least
    :data:`~ground.records.SENSOR_MIN_LIVE`, or all of them if fewer) and the run stops at
    :data:`~ground.records.SENSOR_DLOGZ` (a known sensor keeps them: with fewer, the
    known-footprint missions took more readings).  Under any sensor model a run has a
    likelihood-call budget
    (:data:`~ground.records.SENSOR_MAX_CALLS`, scaled with the live points); a run that
    spends it (``converged`` False: its posterior misses the region it had not reached yet) is
    redone once on its own stream (``purpose + PURPOSE_RETRY``) with twice the budget, and
    that run is returned, converged or not (the caller decides: ``inference_incomplete``)."""
    if model.sensor is None:
        live = n_live or config.n_live
        return nested.run_nested(model, data, n_live=live, rng=step_rng(config.seed, n, purpose))
    if model.sensor.inferred:
        live = n_live or max(min(SENSOR_MIN_LIVE, config.n_live),
                             round(SENSOR_LIVE_FRACTION * config.n_live))
        stop = {"dlogz": SENSOR_DLOGZ}
    else:
        live, stop = n_live or config.n_live, {}
    budget = SENSOR_MAX_CALLS * live // config.n_live
    res = nested.run_nested(model, data, n_live=live, rng=step_rng(config.seed, n, purpose),
                            max_calls=budget, **stop)
    if not res.converged:
        _notify(observers, "on_progress", n, f"nested sampling spent its budget of {budget} "
                f"likelihood calls before converging: redone with {2 * budget}")
        res = nested.run_nested(model, data, n_live=live, max_calls=2 * budget,
                                rng=step_rng(config.seed, n, purpose + PURPOSE_RETRY), **stop)
    return res


def _scoring_set(model: Model, data: Data, res: Any, hypotheses: np.ndarray,
                 config: MissionConfig, n: int) -> ScoringSet:
    """Hypotheses to score candidates with (see :mod:`ground.science.inquiry`): the K resampled
    ones, or
    rejection samples (box around the nested posterior), else pooled with the dead points."""
    iq = config.inquiry
    if model.sensor is not None:  # no likelihood bound to reject under: the weighted points
        theta, w = top_weight_points(res.theta, res.log_w, iq.information_points)
        return ScoringSet(theta, w, "dead points")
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


def _tail_candidates(model: Model, choice: Decision) -> np.ndarray:
    """The field candidates of a step's choice a plan's tails choose among (k, 2) cm: the
    ``PLAN_TAIL_CANDIDATES`` most informative (the tails stay where readings inform), on the
    field only (a calibration patch's reading is not a field reading)."""
    x = np.asarray(choice.x, dtype=float)
    y = np.asarray(choice.y, dtype=float)
    on = np.flatnonzero(model.field.contains(x, y))
    info = np.asarray(choice.information, dtype=float)[on]
    order = on[np.argsort(-info, kind="stable")[:PLAN_TAIL_CANDIDATES]]
    return np.column_stack([x[order], y[order]])


def _assess(model: Model, res: Any, config: MissionConfig, n: int
            ) -> tuple[PosteriorStats, np.ndarray, StopDecision]:
    """Posterior statistics of a nested-sampling run, the tolerances and the stopping decision
    after ``n`` readings."""
    stats = posterior_stats(model, res.theta, np.exp(np.asarray(res.log_w) - np.max(res.log_w)))
    tol = parameter_tolerances(model, stats.mean, config.tolerance_cm, config.tolerances)
    return stats, tol, stop_rule(stats.sd, tol, n, config.max_measurements)


def model_lead(log_evidence: Mapping[str, float]) -> tuple[str, str, float] | None:
    """The best model, the runner-up and by how many nats the best one's log evidence leads
    (None for fewer than two models); ``log_evidence``: nats by model name."""
    z = sorted(((v, k) for k, v in log_evidence.items()), reverse=True)
    if len(z) < 2:
        return None
    return z[0][1], z[1][1], z[0][0] - z[1][0]


def models_decided(models: Mapping[str, Mapping[str, float]], nats: float) -> bool:
    """Does the best model's ``log_evidence`` lead every other's by ``nats`` or more?"""
    lead = model_lead({k: v["log_evidence"] for k, v in models.items()})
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
        [runs[k][0] for k in names], sets, [models[k]["log_evidence"] for k in names],
        step_rng(config.seed, n, PURPOSE_DISCRIMINATE), config.inquiry,
        reachable=config.reachable, context=CostContext(position=last, n=n),
    )


def _evidence(res: Any) -> dict[str, float]:
    """``{"log_evidence", "log_evidence_err"}`` (nats) of a nested-sampling run."""
    return {"log_evidence": float(res.log_z), "log_evidence_err": float(res.log_z_err)}


def _notify(observers: Sequence[Any], method: str, *args: Any) -> None:
    for obs in observers:
        fn = getattr(obs, method, None)
        if fn is not None:
            fn(*args)


class MissionObserver(Protocol):
    """What a mission tells its observers (bluesky's document subscribers, here plain calls).

    Every method is optional: an observer may define any subset, and the missing ones are not
    called.  ``on_start(config)``: the plain configuration (:meth:`MissionConfig.to_dict`), once,
    when the mission is created.  ``on_step(step)``: every :class:`Step`, ``n = 0, 1, ...``,
    including the final one.  ``on_reading(n, measurement)``: reading ``n = 1, 2, ...``, right
    after the step that asked for it.  ``on_finish(result)``: the :class:`MissionResult`, once.
    ``on_progress(n, text)``: long work of step ``n`` starts (a confirming run, a compared
    model's evidence), for a person waiting.
    """

    def on_start(self, config: dict[str, Any]) -> None: ...  # pragma: no cover - protocol

    def on_step(self, step: Step) -> None: ...  # pragma: no cover - protocol

    def on_reading(self, n: int, measurement: Measurement) -> None: ...  # pragma: no cover

    def on_finish(self, result: MissionResult) -> None: ...  # pragma: no cover - protocol


def _finite(name: str, v: Any) -> float:
    return finite_number(f"tell: {name}", v)


@dataclass(frozen=True)
class Posterior(PosteriorSummary):
    """The posterior of one step, given its first ``n`` readings (model units: cm, degrees).

    n: readings it is conditioned on.  model, names, units: the fitted model and its parameters.
    mean, sd, lo95, hi95: per parameter (d,): mean, sd and central 95% interval (periodic
        parameters, e.g. a square's angle, use circular statistics: see ``periods``).
    tolerances: the stopping rule's bound on each sd (d,); ``settled``: sd below it (d,).
    periods: period of each parameter (nan when not periodic).
    samples: K equally weighted posterior hypotheses (K, d) (``InquiryConfig.k_hypotheses``,
        150: the ones figures and logs show).
    theta, weights: every weighted point of the nested-sampling run (N, d) and (N,), weights
        summing to 1 (dead points and final live points; the full posterior).
    models: per model ``{"log_evidence", "log_evidence_err"}`` (nats) computed at this step (the
        fitted model always; the others when the mission stops or compares them).
    """

    settled: np.ndarray
    periods: np.ndarray
    samples: np.ndarray
    theta: np.ndarray
    weights: np.ndarray
    models: dict[str, dict[str, float]]


class Mission:
    """The ask/tell mission stepper: ``next_point()`` -> measure there -> ``tell(x, y, value)``.

    ``Mission(config, observers=(), prior_readings=())``: the mission of ``config`` (a
    :class:`MissionConfig`), seen by ``observers`` (:class:`MissionObserver`; ``on_start`` is
    called here), resuming from ``prior_readings`` (Measurements or maps, as
    :func:`run_mission` takes them: they are replayed by the first ``next_point()``).
    ``known_readings``: readings taken before this mission (by another model's mission on the
    same instrument, :mod:`ground.mission.auto`), kept without replaying the steps that chose
    them; the first step uses them all (``prior_readings`` follow them).
    ``replay_points``: a *fast replay* (a pool worker taking a mission over): the points the
    readings 0, 1, ... (counting the known ones) were requested at, (x_cm, y_cm).  A step ``n <
    len(replay_points)`` that does not stop runs its inference, stopping rule and model check
    (and their state, the prior box the check widened, carries over to later steps) but not
    its inquiry: it chooses ``replay_points[n]`` (:attr:`Step.replayed`; a calibration reading
    is recognized by its point being a configured patch's).  Every later step is computed as
    in an uninterrupted run: a step's computation depends only on the readings, the seed, the
    step number and the box.  What a fast replay does not check is that the inquiry would
    still choose those points (``ii replay`` of the log does).  Only with ``plan_depth`` 1 (a
    plan's node numbering needs every plan grown again): ValueError otherwise.

    * ``next_point() -> (x_cm, y_cm) | None``: runs the next step (inference on the readings
      told so far, then the choice of the next reading) and returns the point to measure, in
      cm.  It returns None once the mission has stopped (then :attr:`done` is True and
      :attr:`result` is set), and None again on every later call.  Asking twice without telling
      returns the same point without recomputing it.
    * ``tell(x_cm, y_cm, value)``: the reading (reading units) taken at (x, y) cm for the point
      last returned by ``next_point()`` (x, y: where it was actually taken, which may differ
      from the point asked for; the request is kept in the Measurement).  ``tell(measurement)``
      takes a :class:`Measurement` instead.  ValueError for a non-finite number; RuntimeError
      when no point is waiting for a reading (call ``next_point()`` first) or the mission is
      done.
    * ``posterior() -> Posterior``: the posterior given every reading told so far (when a
      reading was told since the last step, this runs that next step first, exactly as
      ``next_point()`` would, whose point ``next_point()`` then returns).
    * :attr:`done`, :attr:`result` (the :class:`MissionResult` once done, else None),
      :attr:`step` (the latest :class:`Step`), :attr:`measurements`, :attr:`readings`.

    The same config, readings and seed give the same steps and result as :func:`run_mission`,
    bit for bit (it runs on this class).  ``result.timing["wall_s"]`` counts from the creation of
    the Mission, the time readings took included.
    """

    def __init__(self, config: MissionConfig, observers: Iterable[MissionObserver] = (),
                 prior_readings: Iterable[Measurement | Mapping[str, Any]] = (), *,
                 known_readings: Iterable[Measurement | Mapping[str, Any]] = (),
                 replay_points: Sequence[tuple[float, float]] = (),
                 replay_plans: Mapping[int, tuple[int, int, bool]] | None = None) -> None:
        if replay_points and config.plan_depth != 1:
            raise ValueError("mission: a fast replay (replay_points) needs plan_depth 1")
        self.config = config
        # ``ii replay``: step n -> (plan depth, edge ahead) the logged plan was grown with
        self._replay_plans = dict(replay_plans or {})
        self._replay_points = [(float(x), float(y)) for x, y in replay_points]
        self._observers = list(observers)
        known = [Measurement.from_any(r) for r in known_readings]
        self._prior = [*known, *(Measurement.from_any(r) for r in prior_readings)]
        self._model = config.make_model()
        self._t_start = time.perf_counter()
        _notify(self._observers, "on_start", config.to_dict())
        self._data = Data.empty()
        self._measurements: list[Measurement] = []
        self._inference_s: list[float] = []
        self._inquiry_s: list[float] = []
        self._divergences: list[int] = []
        self._other_models = [m for m in config.compare_models if m != config.model]
        self._step: Step | None = None
        self._posterior: Posterior | None = None
        self._pending: tuple[float, float] | None = None
        self._pending_patch: Patch | None = None
        self._result: MissionResult | None = None
        for meas in known:  # taken before this mission (another model's): no step, no notice
            self._data = self._data.append(*meas.point, meas.value)
            self._measurements.append(meas)
        self._box = dict(config.prior)  # the prior box in force (widened by the model check)
        self._widened = 0
        # contingent plans (issue 13): the current tree, every node issued, the readings by node
        self._depth = 1 if config.plan_depth == PLAN_DEPTH_AUTO else int(config.plan_depth)
        self._plan: PlanTree | None = None
        self._plan_version = 0
        self._next_key = 0
        self._issued: dict[int, PlanNode] = {}
        # policy reading key -> its plan as the edge walks it (protocol nodes, policy; ids = keys)
        self._policy_walks: dict[int, tuple[tuple[Any, ...], Any]] = {}
        self._node_values: dict[int, float] = {}
        self._plan_ctx: tuple[Model, ScoringSet, Decision] | None = None
        self._plan_basis: tuple[Model, ScoringSet] | None = None  # the samples of the plan
        self._told: list[tuple[PlanNode, float]] = []  # plan nodes read since the last step
        self._ahead = 0  # readings the edge may have taken ahead of those told (set_edge_ahead)
        self._policy_on = True  # the plans carry config.plan_policy's policy (set_plan_policy)
        # the last step's posterior under a sensor model, its model and the effective sample
        # size of the nested run it came from: the next step may reweight it (_reused)
        self._reuse: tuple[Model, Any, float] | None = None

    # ---- state

    @property
    def done(self) -> bool:
        """True once the mission has stopped (:attr:`result` is then set)."""
        return self._result is not None

    @property
    def result(self) -> MissionResult | None:
        """The :class:`MissionResult` once :attr:`done`, else None."""
        return self._result

    @property
    def step(self) -> Step | None:
        """The latest step computed (None before the first ``next_point()``)."""
        return self._step

    @property
    def n(self) -> int:
        """Readings taken so far (prior readings included)."""
        return len(self._measurements)

    @property
    def measurements(self) -> list[Measurement]:
        """Every reading so far, in order (a copy)."""
        return list(self._measurements)

    @property
    def readings(self) -> list[tuple[float, float, float]]:
        """Every reading so far as (x_cm, y_cm, value), where it was taken (for figures)."""
        return [(*m.point, m.value) for m in self._measurements]

    # ---- ask / tell

    def next_point(self) -> tuple[float, float] | None:
        """The next point to measure, (x_cm, y_cm), or None once the mission has stopped."""
        self._advance()
        return self._pending

    def tell(self, x_cm: float | Measurement, y_cm: float | None = None,
             value: float | None = None) -> None:
        """Hand over the reading ``value`` taken at (``x_cm``, ``y_cm``) for the point last
        returned by :meth:`next_point` (or one :class:`Measurement`)."""
        if self._result is not None:
            raise RuntimeError(f"tell: the mission is done (stop: {self._result.stop_reason}); "
                               "no reading is wanted")
        if self._pending is None:
            raise RuntimeError("tell: no point is waiting for a reading; call next_point() first")
        cx, cy = self._pending
        if isinstance(x_cm, Measurement):
            if y_cm is not None or value is not None:
                raise TypeError("tell: give a Measurement alone, or x_cm, y_cm and value")
            meas = dataclasses.replace(x_cm, requested_x=cx, requested_y=cy)
        else:
            meas = Measurement(value=_finite("value", value), x=_finite("x_cm", x_cm),
                               y=_finite("y_cm", y_cm), requested_x=cx, requested_y=cy)
        if self._plan is not None and self._plan.n == self.n:  # the plan's root was read
            key = self._plan.nodes[0].key
            assert key is not None
            self._node_values[key] = meas.value
            self._told.append((self._plan.nodes[0], meas.value))
        self._record(meas)

    def posterior(self) -> Posterior:
        """The posterior given every reading told so far (see the class docstring)."""
        self._advance()
        assert self._posterior is not None
        return self._posterior

    # ---- contingent plans (issue 13)

    @property
    def plan_depth(self) -> int:
        """Readings ahead the next plan holds along each branch (1: the next point alone)."""
        return self._depth

    def set_plan_depth(self, depth: int) -> None:
        """Plan ``depth`` readings ahead from the next step on (1 to ``PLAN_MAX_DEPTH``; e.g.
        :func:`ground.science.plan.choose_depth` of the measured round trip, move and compute
        times, for ``plan_depth="auto"``).  ValueError outside that range."""
        if isinstance(depth, bool) or int(depth) != depth or not 1 <= depth <= PLAN_MAX_DEPTH:
            raise ValueError(f"plan depth must be 1 to {PLAN_MAX_DEPTH}, got {depth!r}")
        self._depth = int(depth)

    def set_edge_ahead(self, readings: int) -> None:
        """How many readings the edge may have taken beyond those told (its walk goes on while
        the ground thinks: about the round trip and the compute over the arm's time per
        reading).  When the full posterior no longer values the plan's next unread node, the
        plan keeps that many levels of its subtree (their readings may be taken already: a
        plan chosen without them would ask again what they told) and chooses anew below them;
        0 (the default): the plan is replaced from the step's choice.  ValueError below 0."""
        if isinstance(readings, bool) or int(readings) != readings or readings < 0:
            raise ValueError(f"edge ahead must be a number of readings >= 0, got {readings!r}")
        self._ahead = int(readings)

    def set_plan_policy(self, on: bool) -> None:
        """Whether the next steps' plans carry a policy (with ``config.plan_policy``; on by
        default).  The remote ground turns it off for the steps of a catch-up, whose plans it
        does not send (``ii replay`` does as the log says): with a policy configured, such a
        plan is not ``sent``, and a later plan keeps none of its nodes that the full posterior
        no longer values, however far ahead the edge walks (:meth:`set_edge_ahead`)."""
        self._policy_on = bool(on)

    def plan(self) -> PlanTree | None:
        """The contingent plan rooted at the point :meth:`next_point` returns (None once done).

        ``nodes[0]`` is that point; every node has a stable ``key`` (an int unique within the
        mission: a node kept into a later plan keeps it), its point, ``parent`` index, the
        ``branch`` (class of the parent's reading leading here) and the ``bounds`` of its own
        reading; ``version`` increases with every new plan.  With ``plan_depth`` 1 it is the
        root alone (no child: the edge waits for the next plan after one reading).

        How the remote runtime uses it: send ``protocol.messages.Plan(request_id=...,
        version=tree.version, nodes=tree.protocol_nodes(id_of))`` with ``id_of(key) -> request
        id`` (one id per key, kept for the mission); when readings arrive, hand every one not
        yet told to :meth:`tell_planned` as ``(key, Measurement)`` in the order the edge took
        them (the ids mapped back to keys), then call :meth:`plan` again and send the new tree
        if its ``version`` is new (a tree of the same version is the one already sent).
        """
        self._advance()
        if self._result is not None:
            return None
        if self._plan is None or self._plan.n != self.n:  # depth 1: the root alone, on demand
            assert self._plan_ctx is not None and self._pending is not None
            model, scoring, choice = self._plan_ctx
            patch = self._pending_patch
            root = Skeleton(None, *self._pending, -1, 0, None,
                            None if patch is None else patch.white_fraction,
                            choice.best_information)
            bounds, _ = reading_classes(model, scoring.theta, scoring.weights, root.x, root.y,
                                        root.known_f)
            node = PlanNode(key=None, x=root.x, y=root.y, parent=-1, branch=0, bounds=bounds,
                            depth=0, reach=1.0, mean=(), sd=(), known_f=root.known_f,
                            information=root.information)
            self._plan = self._issue([node])
        return self._plan

    def tell_planned(self, readings: Iterable[tuple[int, Measurement]], *,
                     plan_version: int | None = None) -> None:
        """Hand over readings of plan nodes, ``(key, Measurement)`` in the order they were taken
        (the path the edge walked; several at once after an outage).  Each is recorded as a
        reading of its node's point (``extras["plan_node"]``: the key, ``"plan_version"``: the
        plan it came from, default the current one); the next step conditions on them all.
        RuntimeError for a key no plan issued, a node already read, or a mission that is done.
        """
        if self._result is not None:
            raise RuntimeError(f"tell_planned: the mission is done (stop: "
                               f"{self._result.stop_reason}); no reading is wanted")
        version = self._plan_version if plan_version is None else int(plan_version)
        for key, meas in readings:
            if key not in self._issued and key not in self._policy_walks:
                raise RuntimeError(f"tell_planned: no plan issued a node {key!r}")
            if key in self._node_values:
                raise RuntimeError(f"tell_planned: node {key} was already read")
            node = self._issued.get(key) or self._policy_node(key, self._node_values)
            if node is None:
                raise RuntimeError(f"tell_planned: the walk of policy reading {key}'s plan "
                                   "does not reach it (a reading missing before it?)")
            if not isinstance(meas, Measurement):
                meas = Measurement.from_any(meas)
            meas = dataclasses.replace(meas, requested_x=node.x, requested_y=node.y, extras={
                **(meas.extras or {}), "plan_node": int(key), "plan_version": version})
            self._pending_patch = self._patch_at(node)
            self._node_values[key] = meas.value
            self._told.append((node, meas.value))
            self._record(meas)

    def _reweighted(self) -> dict[str, Any] | None:
        """The posterior the plan predicted for the readings told since the last step: its
        samples reweighted by ``P(class of each reading | theta)`` (mean and sd; None when no
        plan was walked)."""
        told, self._told = self._told, []
        if not told or self._plan_basis is None:
            return None
        model, scoring = self._plan_basis
        w = np.array(scoring.weights, dtype=float)
        for node, value in told:
            c = int(np.searchsorted(node.bounds, value, side="right"))
            w = w * node_class_probabilities(model, scoring.theta, node)[:, c]
        if not w.sum() > 0:
            return None
        st = posterior_stats(model, scoring.theta, w / w.sum(), intervals=False)
        return {"readings": len(told), "mean": [float(v) for v in st.mean],
                "sd": [float(v) for v in st.sd]}

    def _patch_at(self, node: PlanNode) -> Patch | None:
        """The calibration patch a plan node reads (None on the field)."""
        if node.known_f is None:
            return None
        return next((p for p in self.config.patches if (p.x_cm, p.y_cm) == (node.x, node.y)),
                    None)

    def _issue(self, nodes: Sequence[PlanNode],
               policy: tuple[np.ndarray, np.ndarray, float] | None = None) -> PlanTree:
        """Number the new nodes (and the readings of the ``policy`` below them, from
        :func:`~ground.science.plan.policy_classes`), make them the current plan (a new
        version)."""
        out = []
        for node in nodes:
            if node.key is None:
                node = dataclasses.replace(node, key=self._next_key)
                self._next_key += 1
            self._issued.setdefault(node.key, node)
            out.append(node)
        self._plan_version += 1
        pol = None
        if policy is not None:  # its readings' points are where the edge's walk takes them
            points, classes, bound = policy
            keys = tuple(range(self._next_key, self._next_key + self.config.plan_policy))
            self._next_key += len(keys)
            pol = Policy(keys, points, classes, bound, PLAN_POLICY_MIN_ALIVE)
        self._plan = PlanTree(tuple(out), self._plan_version, self.n, self._depth, self._ahead,
                              pol, sent=self._policy_on or not self.config.plan_policy)
        if pol is not None:
            walk_nodes = self._plan.protocol_nodes(str)
            walk_policy = self._plan.protocol_policy(str)[0]
            for k in pol.keys:
                self._policy_walks[k] = (walk_nodes, walk_policy)
        return self._plan

    def _policy_node(self, key: int, values: Mapping[int, float]) -> PlanNode | None:
        """The node of policy reading ``key`` where its plan's walk takes it given the
        readings by key ``values`` (:func:`protocol.plans.expand`, the edge's own rule), None
        when the walk does not reach it."""
        nodes, policy = self._policy_walks[key]
        walk_nodes = expand(nodes, {str(k): v for k, v in values.items()}, policy)
        got = next((nd for nd in walk_nodes[len(nodes):] if nd.request_id == str(key)), None)
        if got is None:
            return None
        return PlanNode(key=key, x=got.x, y=got.y, parent=-1, branch=0,
                        bounds=(policy.bound,), depth=-1, reach=0.0, mean=(), sd=())

    def _kept(self, model: Model, scoring: ScoringSet, choice: Decision) -> list[Skeleton]:
        """The root of the next plan and the nodes kept below it: the current plan's next unread
        node and its subtree when the full posterior still values its reading (expected
        information at least ``PLAN_KEEP`` of the best candidate's), else the step's choice."""
        patch = choice.chosen_patch
        fresh = [Skeleton(None, *choice.chosen, -1, 0, None,
                          None if patch is None else patch.white_fraction,
                          choice.best_information)]
        tree = self._plan
        if tree is None:
            return fresh
        nxt = tree.next_unread(self._node_values)
        if nxt is None:
            return fresh
        node = tree.nodes[nxt]
        kf = None if node.known_f is None else np.array([node.known_f])
        info = float(predicted_information(model, scoring.theta, scoring.weights,
                                           np.array([node.x]), np.array([node.y]), kf)[1][0])
        sub = tree.subtree(nxt)
        if not info >= PLAN_KEEP * choice.max_information:
            if self._ahead < 1 or not tree.sent:
                return fresh
            # the edge walks ahead: it may have read this node and the next ones already, so
            # the top ``_ahead`` levels stay (their readings are taken or being taken) and the
            # nodes below them are chosen again from the full posterior (not those of a plan
            # the edge never got: kept, they would be read for nothing after a catch-up)
            top = node.depth + self._ahead
            sub = [i for i in sub if tree.nodes[i].depth < top]
        # a tail is chosen anew with every plan: the kept nodes end above it (a kept node
        # that was read as a tail's head is classed by bounds of its own again)
        sub = [i for k, i in enumerate(sub) if k == 0 or not tree.in_tail(i)]
        where = {i: j for j, i in enumerate(sub)}
        return [Skeleton(tree.nodes[i].key, tree.nodes[i].x, tree.nodes[i].y,
                         -1 if j == 0 else where[tree.nodes[i].parent],
                         0 if j == 0 else tree.nodes[i].branch,
                         None if tree.nodes[i].bounds == TAIL_BOUNDS else tree.nodes[i].bounds,
                         tree.nodes[i].known_f, info if j == 0 else tree.nodes[i].information)
                for j, i in enumerate(sub)]

    def _look_ahead(self, model: Model, scoring: ScoringSet, data: Data, tol: np.ndarray, n: int,
                    choice: Decision) -> Decision:
        """The step's choice re-made by two-step lookahead among its ``config.lookahead`` best
        candidates by score (distinct points; the entropy floor of the variance criterion kept)
        (:func:`ground.science.plan.lookahead_choice`)."""
        floor = self.config.inquiry.entropy_floor if choice.criterion == "variance" else 0.0
        ok = choice.information >= floor * choice.max_information
        order = [int(i) for i in np.argsort(np.where(ok, choice.score, -np.inf))[::-1]
                 if ok[i]][: self.config.lookahead]
        cands = [Choice(float(choice.x[i]), float(choice.y[i]), None,
                        float(choice.information[i])) for i in order]
        best, _ = lookahead_choice(model, scoring, data, cands,
                                   choose=self._chooser(model, tol, False, purpose=PURPOSE_LOOK),
                                   n=n)
        return dataclasses.replace(choice, index=order[best])

    def _chooser(self, model: Model, tol: np.ndarray, sensed: bool, *,
                 purpose: int = PURPOSE_PLAN) -> Chooser:
        """The step's criterion for the nodes below a plan's root (its own random stream per
        node: ``default_rng([seed, n, purpose, k])``, ``PURPOSE_PLAN`` by default)."""
        config = self.config
        iq = config.inquiry
        count = itertools.count()

        def choose(scoring: ScoringSet, data: Data, n: int) -> Choice | None:
            rng = np.random.default_rng([int(config.seed), int(n), purpose, next(count)])
            ctx = CostContext(position=(float(data.x[-1]), float(data.y[-1])) if len(data)
                              else None, n=n)
            if sensed:
                d = choose_point_information(model, scoring, rng, iq, reachable=config.reachable,
                                             context=ctx, data=data, patches=config.patches,
                                             scale=tol)
            else:
                d = choose_point(model, scoring, rng, iq, reachable=config.reachable,
                                 context=ctx, scale=tol, data=data)
            if d.max_information < iq.min_information:
                return None
            p = d.chosen_patch
            return Choice(*d.chosen, None if p is None else p.white_fraction,
                          d.best_information)

        return choose

    # ---- the loop

    def _advance(self) -> None:
        """Run steps until a point waits for a reading or the mission stops (prior readings
        answer the points they can)."""
        while self._result is None and self._pending is None:
            self._run_step()
            if self._pending is not None and self._replay_planned():
                continue
            if self._pending is not None and self.n < len(self._prior):
                cx, cy = self._pending
                n = self.n
                meas = self._prior[n]
                if meas.requested_x is None or meas.requested_y is None:
                    meas = dataclasses.replace(meas, requested_x=cx, requested_y=cy)
                elif (meas.requested_x, meas.requested_y) != (cx, cy):
                    self._divergences.append(n)
                self._record(meas)

    def _replay_planned(self) -> bool:
        """Prior readings of plan nodes (``extras["plan_node"]``) told as the original mission
        was told them: the run of readings from one plan version at once.  A node this replay
        did not issue at that point is a divergence (its reading is told as a plain one)."""
        n = self.n
        if n >= len(self._prior) or self._plan is None:
            return False
        ex = self._prior[n].extras or {}
        if "plan_node" not in ex:
            return False
        version = ex.get("plan_version")
        batch = []
        while (n + len(batch) < len(self._prior)
               and (self._prior[n + len(batch)].extras or {}).get("plan_version") == version
               and "plan_node" in (self._prior[n + len(batch)].extras or {})):
            batch.append(self._prior[n + len(batch)])
        path = []
        values = dict(self._node_values)
        for meas in batch:
            key = int(meas.extras["plan_node"])
            node = self._issued.get(key) or (self._policy_node(key, values)
                                             if key in self._policy_walks else None)
            req = (meas.requested_x, meas.requested_y)
            if node is None or key in values or (req[0] is not None and req != (node.x, node.y)):
                break
            path.append((key, meas))
            values[key] = meas.value
        if len(path) < len(batch):
            self._divergences.append(n + len(path))
        if not path:
            return False
        self.tell_planned(path, plan_version=None if version is None else int(version))
        return True

    def _patch_of(self, meas: Measurement) -> Patch | None:
        """The calibration patch a reading was taken on: the pending choice's, or (a prior
        reading) the one its extras name, matched by colour and requested point."""
        if self._pending_patch is not None:
            return self._pending_patch
        ex = meas.extras or {}
        if not ex.get("calibration"):
            return None
        colour = ex.get("patch")
        req = (meas.requested_x, meas.requested_y)
        for p in self.config.patches:
            if (colour in (None, p.colour)) and req == (p.x_cm, p.y_cm):
                return p
        if colour in ("white", "black"):
            x, y = meas.point
            return Patch(x, y, colour)
        raise ValueError(f"mission: reading {self.n + 1} is marked as a calibration reading but "
                         f"names no patch colour and matches none of the configured patches")

    def _record(self, meas: Measurement) -> None:
        patch = self._patch_of(meas)
        if patch is not None:
            meas = dataclasses.replace(meas, extras={**(meas.extras or {}), "calibration": True,
                                                     "patch": patch.colour})
        px, py = meas.point
        self._data = self._data.append(px, py, meas.value,
                                       None if patch is None else patch.white_fraction)
        self._measurements.append(meas)
        self._pending = None
        self._pending_patch = None
        _notify(self._observers, "on_reading", self.n, meas)

    def _run_step(self, full_only: bool = False,
                  plan_posterior: tuple[dict[str, Any] | None] | None = None) -> None:
        """Step n = readings so far: inference, stopping rule, inquiry; notifies ``on_step``.

        ``full_only``: the inference is a nested run, not the last step's posterior reweighted
        (a step that stops on a reweighted posterior is redone so, ``plan_posterior`` then
        holding its :meth:`_reweighted`)."""
        config, model, data = self.config, self._model, self._data
        sensed = model.sensor is not None
        reweighted = self._reweighted() if plan_posterior is None else plan_posterior[0]
        # readings of a calibration patch inform only inferred sensor parameters; the two-level
        # inquiry looks at the field's readings (nested sampling adds the patches' constant)
        fdata = data if sensed else data.field_only()
        n = self.n
        if n in self._replay_plans:  # the settings the logged plan of this step was grown with
            self._depth, self._ahead, self._policy_on = self._replay_plans[n]
        other_models = self._other_models
        # ---- inference on the readings so far
        t0, c0 = time.perf_counter(), time.process_time()
        # a known sensor runs nested sampling at every step, as before (see _infer)
        may_reuse = (sensed and bool(model.sensor.inferred) and n < config.max_measurements
                     and not full_only)
        while True:
            # the last reading allowed: this posterior is the mission's, with all live points
            last_live = config.n_live if n >= config.max_measurements else None
            res = self._reused(model, data, n) if may_reuse else None
            if res is not None:
                stats, tol, decision = _assess(model, res, config, n)
                near = not decision.stop and bool(np.all(stats.sd < config.confirm_margin * tol))
                if decision.stop or near:
                    res = None  # a possible stop: the stopping rule sees a nested run
            reused = res is not None
            if not reused:
                res = _infer(model, data, config, n, PURPOSE_INFER, last_live, self._observers)
                stats, tol, decision = _assess(model, res, config, n)
            confirmed = False
            near = not decision.stop and bool(np.all(stats.sd < config.confirm_margin * tol))
            if config.confirm_n_live and (decision.converged or near) and res.converged:
                _notify(self._observers, "on_progress", n, "confirming the stop: nested "
                        f"sampling with {config.confirm_n_live} live points")
                res = _infer(model, data, config, n, PURPOSE_CONFIRM, config.confirm_n_live,
                             self._observers)
                stats, tol, decision = _assess(model, res, config, n)
                confirmed = True
            incomplete = not res.converged
            if incomplete:  # an incomplete posterior can neither stop the mission nor check it
                last_one = n >= config.max_measurements
                decision = StopDecision(last_one, False, "inference_incomplete" if last_one
                                        else None)
                check = self._incomplete_check(res, final=last_one)
                break
            check = self._check(res, stats, tol, final=decision.stop)
            if reused and not check.ok:
                may_reuse = False  # an alarm or a pressed bound is judged on a nested run
                continue
            if not self._widen(check):
                break
            model = self._model  # the box squeezed the posterior: infer again in a wider one
        if sensed:
            keep = res.converged and not confirmed
            self._reuse = (None if not keep else (model, res, self._reuse[2]) if reused
                           else (model, res, res.ess))
        hyp = np.asarray(res.posterior_samples(config.inquiry.k_hypotheses,
                                               step_rng(config.seed, n, PURPOSE_HYPOTHESES)))
        models = {config.model: _evidence(res)}
        if check.stop_reason is not None:  # the model check failed: stop, saying why
            decision = StopDecision(True, False, check.stop_reason)
        final = decision.stop
        t1 = time.perf_counter()

        # ---- inquiry
        choice: Decision | None = None
        scoring = None
        last = self._measurements[-1].point if self._measurements else None
        replayed = not final and n < len(self._replay_points)
        if replayed:  # a fast replay: the point this step chose is known
            pass
        elif not final and sensed:
            scoring = _scoring_set(model, data, res, hyp, config, n)
            choice = choose_point_information(
                model, scoring, step_rng(config.seed, n, PURPOSE_INQUIRE), config.inquiry,
                reachable=config.reachable, context=CostContext(position=last, n=n),
                data=data, patches=config.patches, scale=tol,
            )
            if choice.max_information < config.inquiry.min_information and reused:
                self._reuse = None  # a stop: judged again on a nested run
                return self._run_step(full_only=True, plan_posterior=(reweighted,))
            if choice.max_information < config.inquiry.min_information:
                decision = StopDecision(True, False, "uninformative")
                final = True
        elif not final:
            scoring = _scoring_set(model, fdata, res, hyp, config, n)
            choice = choose_point(
                model, scoring, step_rng(config.seed, n, PURPOSE_INQUIRE), config.inquiry,
                reachable=config.reachable, context=CostContext(position=last, n=n), scale=tol,
                data=fdata,
            )
            if choice.max_information < config.inquiry.min_information:
                decision = StopDecision(True, False, "uninformative")
                final = True
            elif config.lookahead:
                choice = self._look_ahead(model, scoring, fdata, tol, n, choice)
        t2 = time.perf_counter()
        deciding = (decision.converged and config.decide_models > 0 and bool(other_models)
                    and not sensed)
        runs = {config.model: (model, res)}
        if final or config.evidence_every_step or deciding:
            for name in other_models:
                idx = list(config.compare_models).index(name)
                other = dataclasses.replace(config, prior=self._box).make_model(name)
                _notify(self._observers, "on_progress", n, f"evidence of {name}")
                r = _infer(other, data, config, n, PURPOSE_EVIDENCE + idx,
                           config.confirm_n_live if confirmed else config.n_live)
                models[name] = _evidence(r)
                runs[name] = (other, r)
        t3 = time.perf_counter()
        if deciding and n < config.max_measurements and not models_decided(
                models, config.decide_models):
            choice = _discriminate(runs, models, fdata, config, n, last, {config.model: hyp})
            if choice.max_information >= config.inquiry.min_information:
                decision = StopDecision(False, True, None)
                final = False
        if incomplete and final:  # whatever ended it, the last posterior is incomplete
            decision = StopDecision(True, False, "inference_incomplete")
            check = self._incomplete_check(res, final=True)
        elif check.ok and final != check.final:  # uninformative, or going on to decide models:
            check = self._check(res, stats, tol, final=final)  # judged as what it now is
            if check.stop_reason is not None:
                decision, final = StopDecision(True, False, check.stop_reason), True
        t4, c4 = time.perf_counter(), time.process_time()
        self._inference_s.append((t1 - t0) + (t3 - t2))
        self._inquiry_s.append((t2 - t1) + (t4 - t3))
        plan = None
        chosen = None if final or choice is None else choice.chosen
        chosen_info = None if choice is None else choice.best_information
        chosen_patch = None if choice is None else choice.chosen_patch
        if replayed:
            chosen = self._replay_points[n]
            chosen_patch = next((p for p in config.patches if (p.x_cm, p.y_cm) == chosen),
                                None) if sensed else None
        if choice is not None and scoring is not None:
            self._plan_ctx = (model, scoring, choice)
        if (not final and choice is not None and scoring is not None and self._depth > 1
                and choice.criterion != "discriminate"):
            kept = self._kept(model, scoring, choice)
            nodes = grow(model, scoring, data if sensed else fdata, kept, depth=self._depth,
                         choose=self._chooser(model, tol, sensed), tolerances=tol, n=n,
                         max_measurements=config.max_measurements,
                         stop_margin=PLAN_STOP_MARGIN, min_branch=PLAN_MIN_BRANCH,
                         past_stop=config.plan_past_stop,
                         max_nodes=None if self._depth <= PLAN_FULL_DEPTH else PLAN_MAX_NODES,
                         refresh_ess=PLAN_REFRESH_ESS if self._depth <= PLAN_FULL_DEPTH
                         else 0.0, refresh_size=PLAN_REFRESH_SIZE,
                         refresh_steps=PLAN_REFRESH_STEPS,
                         rng=step_rng(config.seed, n, PURPOSE_REFRESH),
                         tail=config.plan_tail, tail_nodes=PLAN_TAIL_NODES,
                         tail_candidates=_tail_candidates(model, choice)
                         if config.plan_tail else None)
            policy = None
            if config.plan_policy and self._policy_on:
                prng = step_rng(config.seed, n, PURPOSE_POLICY)
                cx, cy = candidate_grid(model.field, PLAN_POLICY_SPACING, prng,
                                        config.reachable)
                policy = policy_classes(
                    model, np.asarray(res.theta), np.exp(np.asarray(res.log_w)
                                                         - np.max(res.log_w)),
                    fdata, np.array([(nd.x, nd.y) for nd in nodes], dtype=float).reshape(-1, 2),
                    np.column_stack([cx, cy]), prng, samples=PLAN_POLICY_SAMPLES,
                    steps=PLAN_POLICY_STEPS,
                    max_points=min(PLAN_POLICY_POINTS, MAX_POLICY_COLUMNS - len(nodes)))
            plan = self._issue(nodes, policy)
            self._plan_basis = (model, scoring)
            root = plan.nodes[0]
            chosen, chosen_info = (root.x, root.y), root.information
            chosen_patch = self._patch_at(root)
        plan_s = 0.0 if plan is None else time.perf_counter() - t4
        plan_cpu_s = 0.0 if plan is None else time.process_time() - c4
        step_cpu_s = c4 - c0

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
            chosen=chosen,
            chosen_information=chosen_info,
            stop=final, converged=decision.converged, stop_reason=decision.reason,
            scoring_source=scoring.source if scoring else "",
            scoring_size=scoring.weights.size if scoring else 0,
            criterion=choice.criterion if choice else "",
            inference_s=self._inference_s[-1], inquiry_s=self._inquiry_s[-1],
            calibration=bool(not final and chosen_patch is not None),
            model_check=check.to_dict(), plan=plan, plan_s=plan_s, plan_cpu_s=plan_cpu_s,
            reweighted=reweighted, step_cpu_s=step_cpu_s, replayed=replayed,
        )
        self._step = step
        self._posterior = Posterior(
            n=n, model=config.model, names=list(model.names), units=list(step.units),
            mean=stats.mean, sd=stats.sd, lo95=stats.lo, hi95=stats.hi, tolerances=tol,
            settled=np.asarray(stats.sd < tol), periods=stats.periods, samples=hyp,
            theta=np.asarray(res.theta), weights=np.exp(np.asarray(res.log_w)),
            models={k: dict(v) for k, v in models.items()},
        )
        _notify(self._observers, "on_step", step)
        if final:
            self._finish(stats, tol, decision, models, check)
        else:
            assert (choice is not None or replayed) and chosen is not None
            self._pending = chosen
            self._pending_patch = chosen_patch

    def _reused(self, model: Model, data: Data, n: int) -> Any:
        """The last step's posterior brought to this step's readings by importance weights
        (:func:`ground.science.reuse.reweighted`), or None: no such posterior for this
        ``model``, or the new weights' effective sample size below
        :data:`~ground.records.SENSOR_REUSE_ESS` of the nested run's it came from."""
        if self._reuse is None or self._reuse[0] is not model:
            return None
        _, prev, ess = self._reuse
        res = reuse.reweighted(model, prev, data, step_rng(self.config.seed, n, PURPOSE_REWEIGHT),
                         min_ess=max(1.0, SENSOR_REUSE_ESS * ess))
        if res is not None:
            _notify(self._observers, "on_progress", n, f"posterior reweighted by the new "
                    f"readings (effective size {res.ess:.0f} of the nested run's {ess:.0f})")
        return res

    def _check(self, res: Any, stats: PosteriorStats, tol: np.ndarray, *, final: bool
               ) -> ModelCheck:
        """The model check (:func:`ground.science.check.check_model`) of a step's posterior,
        judged as the mission's last step when ``final``."""
        theta, w = top_weight_points(res.theta, res.log_w, CHECK_POINTS)
        config = self.config
        check = check_model(self._model, self._data, theta, w, stats=stats, tolerances=tol,
                            final=final, alpha=config.misfit_alpha, n_live=config.n_live,
                            rng=step_rng(config.seed, self.n, PURPOSE_BOUNDARY + self._widened))
        if self._widened:
            check = outside_box(check, config.make_model(), self._model, res.theta,
                                np.exp(np.asarray(res.log_w) - np.max(res.log_w)))
        return check

    def _incomplete_check(self, res: Any, *, final: bool) -> ModelCheck:
        """The check of a step whose nested sampling spent its budget twice: not judged
        (level 0, as a check turned off: the posterior misses the hypotheses the run had not
        reached, so its p-value would be too small), the reason in ``advice``."""
        what = ("the estimate is not to be trusted" if final else
                "the mission goes on, the next reading chosen from this posterior")
        return ModelCheck(n=self.n, statistic=0.0, p_value=1.0, level=0.0, misfit=False,
                          final=final,
                          advice=(f"nested sampling ran out of its likelihood-call budget "
                                  f"twice ({res.n_calls} calls in the second run), so the "
                                  f"posterior is incomplete: neither the stopping rule nor the "
                                  f"model check was judged, and {what}"))

    def _widen(self, check: ModelCheck) -> bool:
        """Widen the prior box at the bounds ``check`` found pressed (at most
        ``MAX_WIDENINGS`` times a mission) so that the readings can say where the truth lies;
        False when there is nothing to widen, or no widening left."""
        pressed = [f for f in check.boundary if f.kind == "pressed"]
        if not pressed or self._widened >= MAX_WIDENINGS:
            return False
        self._box = widened_box(self._model, pressed, self._box)
        self._model = dataclasses.replace(self.config, prior=self._box).make_model()
        self._widened += 1
        return True

    def _finish(self, stats: PosteriorStats, tol: np.ndarray, decision: StopDecision,
                models: Mapping[str, Mapping[str, float]], check: ModelCheck) -> None:
        model, config = self._model, self.config
        periods = stats.periods
        params = {}
        for i, p in enumerate(model.params):
            entry = {"mean": float(stats.mean[i]), "sd": float(stats.sd[i]),
                     "lo95": float(stats.lo[i]), "hi95": float(stats.hi[i]), "unit": p.unit,
                     "tolerance": float(tol[i]), "settled": bool(stats.sd[i] < tol[i])}
            if np.isfinite(periods[i]):
                entry["period"] = float(periods[i])
            params[p.name] = entry
        self._result = MissionResult(
            converged=decision.converged,
            stop_reason=str(decision.reason),
            n_measurements=len(self._measurements),
            estimate={"model": config.model, "params": params},
            models={k: {"log_evidence": v["log_evidence"],
                        "log_evidence_err": v["log_evidence_err"]} for k, v in models.items()},
            measurements=self._measurements,
            timing={"wall_s": time.perf_counter() - self._t_start,
                    "inference_s": self._inference_s, "inquiry_s": self._inquiry_s},
            resume_divergences=self._divergences,
            seed=int(config.seed),
            config=config.to_dict(),
            model_check=check.to_dict(),
        )
        _notify(self._observers, "on_finish", self._result)


def run_mission(
    config: MissionConfig,
    source: ReadingSource | None,
    observers: Iterable[MissionObserver] = (),
    prior_readings: Iterable[Measurement | Mapping[str, Any]] = (),
    *,
    edge_lag: int | None = None,
    edge_ahead: int | None = None,
    fast_replay: bool = False,
    replay_plans: Mapping[int, tuple[int, int, bool]] | None = None,
) -> MissionResult:
    """Run a mission: choose points, take readings from ``source``, infer, until stopped.

    ``replay_plans``: step n -> (plan depth, edge ahead, with a policy) of a logged mission's
    plans, which
    the replay's steps grow theirs with (:class:`Mission`; ``ii replay``).
    ``fast_replay``: the prior readings' steps skip their inquiry (a pool worker's takeover:
    :class:`Mission`'s ``replay_points``, from :func:`replay_points_of` the prior readings);
    only with ``plan_depth`` 1.

    With ``config.plan_depth > 1`` the points are a contingent plan's, walked by the
    in-process edge emulator :func:`run_planned` (``edge_lag``: readings the edge takes per
    ground update, the plans then going through the predicted stop, ``config.plan_past_stop``,
    as the remote runtime's with ``--edge-lag``; None: the whole path the plan holds, the
    outage case; ``edge_ahead``: instead, the edge keeps that many readings ahead of the
    readings the ground was told, which it is told one per step, :func:`run_ahead`).

    The :class:`Mission` stepper, each point it asks for answered by ``source.measure(x_cm,
    y_cm)`` (a Measurement, or a map :meth:`Measurement.from_any` reads).  ``source`` may be None
    only if the prior readings already end the mission.  Returns a :class:`MissionResult`;
    observers see every step and reading (see the module docstring).
    """
    if edge_lag is not None and edge_ahead is not None:
        raise ValueError("mission: give edge_lag or edge_ahead, not both")
    if ((edge_lag is not None or edge_ahead is not None) and config.plan_depth != 1
            and not config.plan_past_stop):
        config = dataclasses.replace(config, plan_past_stop=True)  # the edge walks on
    prior = [Measurement.from_any(r) for r in prior_readings]
    mission = Mission(config, observers, prior,
                      replay_points=replay_points_of(prior) if fast_replay else (),
                      replay_plans=replay_plans)
    if mission.plan_depth > 1 and edge_ahead is not None:
        return run_ahead(mission, source, ahead=edge_ahead)
    if mission.plan_depth > 1:
        return run_planned(mission, source, edge_lag=edge_lag)
    while (point := mission.next_point()) is not None:
        if source is None:
            raise ValueError("mission: no reading source and the prior readings ran out")
        meas = source.measure(*point)
        if not isinstance(meas, Measurement):
            meas = Measurement.from_any(meas)
        mission.tell(meas)
    assert mission.result is not None
    return mission.result


def run_planned(mission: Mission, source: ReadingSource | None, *,
                edge_lag: int | None = None) -> MissionResult:
    """The mission against an in-process emulation of the edge walking its plans.

    After every plan the emulated edge walks it by the edge's own rule
    (:func:`protocol.plans.next_node`): it executes the next unread node, reads it, follows the
    child of that reading's class, and goes on until the walk leaves the tree or it has taken
    ``edge_lag`` readings (None: no limit, the edge took every reading the plan holds before
    the ground heard of any: an outage, the worst case); then the ground is told them all at
    once (:meth:`Mission.tell_planned`, in path order) and plans again.  Deterministic:
    the same seed gives the same readings, steps and result.
    """
    if edge_lag is not None and edge_lag < 1:
        raise ValueError(f"edge lag must be >= 1 reading or None, got {edge_lag}")
    while (tree := mission.plan()) is not None:
        if source is None:
            raise ValueError("mission: no reading source and the prior readings ran out")
        version = tree.version
        nodes = tree.protocol_nodes(str)
        values: dict[str, float] = {}
        batch: list[tuple[int, Measurement]] = []
        while edge_lag is None or len(batch) < edge_lag:
            i = next_node(nodes, values)
            if i is None or tree.in_tail(i):  # (an in-process edge never waits for a plan)
                break
            batch.append(_read_node(tree, nodes, i, source, values))
        mission.tell_planned(batch, plan_version=version)
    assert mission.result is not None
    return mission.result


def _read_node(tree: PlanTree, nodes: Sequence[Any], i: int, source: ReadingSource,
               values: dict[str, float]) -> tuple[int, Measurement]:
    """The in-process edge reads plan node ``i`` (``nodes``: the tree's protocol nodes): the
    reading's value goes into ``values`` under the node's request id (what
    :func:`protocol.plans.next_node` walks by); returns (node key, reading)."""
    node = tree.nodes[i]
    meas = source.measure(node.x, node.y)
    if not isinstance(meas, Measurement):
        meas = Measurement.from_any(meas)
    values[nodes[i].request_id] = meas.value
    assert node.key is not None
    return node.key, meas


def run_ahead(mission: Mission, source: ReadingSource | None, *, ahead: int) -> MissionResult:
    """The mission against an in-process edge that walks ``ahead`` readings ahead of the ground.

    The pipeline of a remote mission whose round trip and compute span ``ahead`` arm cycles
    (or, for a while, an outage): the ground is told one reading per step (the remote runtime
    with ``--edge-lag 1``), and before each step's plan is told, the edge has walked on with
    the plan it had until it holds ``ahead`` readings the ground was not told yet, or the walk
    left the tree.  A new plan reaches the edge with its own readings in hand: the nodes it read
    already (a kept subtree) are not read again, and the readings of nodes the new plan dropped
    are told all the same, in the order the edge took them (the runtime's orphans), each under
    the plan version current when it is told (as the remote runtime's later chunks: ``ii
    replay`` then tells the same readings per step).  The mission stops at the reading it
    would stop at had the readings come one by one; the readings the edge took past it go
    unused.  Deterministic for a seed.
    """
    mission.set_edge_ahead(ahead)  # ValueError below 0
    taken: list[tuple[int, Measurement]] = []  # (key, reading), in the order the edge took them
    values: dict[str, float] = {}
    told = 0
    while (tree := mission.plan()) is not None:
        nodes = tree.protocol_nodes(str)
        while len(taken) - told <= ahead:
            i = next_node(nodes, values)
            if i is None or tree.in_tail(i):
                break
            if source is None:
                raise ValueError("mission: no reading source and the prior readings ran out")
            taken.append(_read_node(tree, nodes, i, source, values))
        if told >= len(taken):
            raise RuntimeError("mission: the plan holds no node the edge can read")
        told += 1
        mission.tell_planned(taken[told - 1:told])
    assert mission.result is not None
    return mission.result


def replay_points_of(readings: Sequence[Measurement]) -> list[tuple[float, float]]:
    """The points ``readings`` were requested at (x_cm, y_cm), up to the first one that does
    not say (:class:`Mission`'s ``replay_points``)."""
    out: list[tuple[float, float]] = []
    for m in readings:
        if m.requested_x is None or m.requested_y is None:
            break
        out.append((float(m.requested_x), float(m.requested_y)))
    return out


class StepRecorder:
    """An observer that keeps every :class:`Step` (for figures)."""

    def __init__(self) -> None:
        self.steps: list[Step] = []

    def on_step(self, step: Step) -> None:
        self.steps.append(step)


__all__ = [
    "Mission", "MissionObserver", "MissionResult", "Posterior", "PosteriorSummary", "Step",
    "StepRecorder", "model_lead", "models_decided", "replay_points_of", "run_mission",
    "run_ahead", "run_planned", "step_rng",
]
