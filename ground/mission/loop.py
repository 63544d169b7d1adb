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
import math
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from dataclasses import field as dfield
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ground.science import nested
from ground.science.inquiry import (
    CostContext,
    Decision,
    InquiryConfig,
    PosteriorStats,
    Reachable,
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
from ground.science.models import Data, Field, Levels, Model, make_model

# purposes of the per-step random generators: default_rng([seed, n, purpose])
PURPOSE_INFER = 0
PURPOSE_INQUIRE = 1
PURPOSE_HYPOTHESES = 2
PURPOSE_SCORING = 3
PURPOSE_CONFIRM = 4
PURPOSE_DISCRIMINATE = 5
PURPOSE_EVIDENCE = 10  # + index of the model in config.compare_models

DEFAULT_N_LIVE = 400


def step_rng(seed: int, n: int, purpose: int) -> np.random.Generator:
    """The random generator of step ``n`` (readings so far) for ``purpose`` (see PURPOSE_*)."""
    return np.random.default_rng([int(seed), int(n), int(purpose)])


# ----------------------------------------------------------------------------------------------
# Readings


@dataclass(frozen=True)
class Measurement:
    """One reading.

    value: the sensor reading (reading units).
    x, y: where it was actually taken (cm); None means at the requested point.
    requested_x, requested_y: the point the ground asked for (cm); the loop fills them in.
    extras: anything else the source knows (request id, joint angles, ...), plain data.
    """

    value: float
    x: float | None = None
    y: float | None = None
    requested_x: float | None = None
    requested_y: float | None = None
    extras: dict[str, Any] = dfield(default_factory=dict)

    def __post_init__(self) -> None:
        for name in ("value", "x", "y", "requested_x", "requested_y"):
            v = getattr(self, name)
            if v is None:
                if name == "value":
                    raise ValueError("measurement: value is missing")
                continue
            try:
                v = float(v)
            except (TypeError, ValueError):
                raise ValueError(f"measurement: {name} must be a number, got {v!r}") from None
            if not math.isfinite(v):
                raise ValueError(f"measurement: {name} must be finite, got {v}")
            object.__setattr__(self, name, v)

    @property
    def point(self) -> tuple[float, float]:
        """Where the reading was taken (cm): reached point, else the requested one."""
        x = self.x if self.x is not None else self.requested_x
        y = self.y if self.y is not None else self.requested_y
        if x is None or y is None:
            raise ValueError("measurement: neither a reached nor a requested point is known")
        return float(x), float(y)

    @classmethod
    def from_any(cls, obj: Measurement | Mapping[str, Any]) -> Measurement:
        """A Measurement from itself or from a plain map (e.g. a reading read back from a log);
        unknown keys (``n``, ...) are ignored."""
        if isinstance(obj, Measurement):
            return obj
        if not isinstance(obj, Mapping):
            raise ValueError(f"prior reading must be a Measurement or a map, got "
                             f"{type(obj).__name__}")
        names = {f.name for f in dataclasses.fields(cls)}
        kw = {k: v for k, v in obj.items() if k in names}
        if "value" not in kw:
            raise ValueError("prior reading: value is missing")
        kw["extras"] = dict(kw.get("extras") or {})
        return cls(**kw)


@runtime_checkable
class ReadingSource(Protocol):
    """Anything that takes a reading at a point: ``measure(x_cm, y_cm) -> Measurement``."""

    def measure(self, x_cm: float, y_cm: float) -> Measurement:  # pragma: no cover - protocol
        ...


class SceneSource:
    """The in-process source: a simulated scene's seeded sensor (:class:`sim.scene.Sensor`).

    ``SceneSource(scene, seed)`` or ``SceneSource(sensor)``; reading k uses the sensor's own
    ``default_rng([seed, k])``, so the noise does not depend on the ground's random choices.
    """

    def __init__(self, scene_or_sensor: Any, seed: int = 0) -> None:
        from sim.scene import Scene, Sensor

        if isinstance(scene_or_sensor, Sensor):
            self.sensor = scene_or_sensor
        elif isinstance(scene_or_sensor, Scene):
            self.sensor = Sensor(scene_or_sensor, seed=int(seed))
        else:
            raise ValueError(f"SceneSource needs a sim.scene.Scene or Sensor, got "
                             f"{type(scene_or_sensor).__name__}")
        self.scene = self.sensor.scene

    def measure(self, x_cm: float, y_cm: float) -> Measurement:
        value = self.sensor.read(x_cm, y_cm)
        return Measurement(value=float(value), x=float(x_cm), y=float(y_cm),
                           extras={"reading_index": self.sensor.index - 1})


SCENE_PURPOSE = 2**31 - 1
"""Scenes drawn from the prior for seed s use ``default_rng([s, SCENE_PURPOSE])``."""


def simulated_scene(model: str, theta: Sequence[float], levels: Levels | None = None,
                    fld: Field | None = None) -> Any:
    """A :class:`sim.scene.Scene` with a shape of ``model`` (``circle``: x0, y0, r;
    ``square``: x0, y0, half, angle_deg) and the given levels and field."""
    from sim.scene import CircleShape, Scene, SquareShape

    lv = levels or Levels()
    fld = fld or Field()
    theta = [float(v) for v in theta]
    if model == "circle":
        shape: Any = CircleShape(*theta[:3])
    elif model == "square":
        shape = SquareShape(*theta[:4])
    else:
        raise ValueError(f"scene: unknown model {model!r} (circle or square)")
    return Scene(shape, d_white=lv.d_white, d_black=lv.d_black, sigma=lv.sigma,
                 field_x=tuple(fld.x), field_y=tuple(fld.y))


def prior_scene(model: str, seed: int, levels: Levels | None = None,
                fld: Field | None = None) -> Any:
    """A scene whose shape is drawn from ``model``'s prior with ``default_rng([seed,
    SCENE_PURPOSE])`` (independent of the mission's own random choices)."""
    m = make_model(model, levels, fld)
    theta = m.sample_prior(1, np.random.default_rng([int(seed), SCENE_PURPOSE]))[0]
    return simulated_scene(model, theta, levels, fld)


# ----------------------------------------------------------------------------------------------
# Configuration, steps and result


@dataclass(frozen=True)
class MissionConfig:
    """Everything that decides a mission (plain data except ``reachable``).

    model: hypothesis family fitted (``circle`` or ``square``).
    levels, field: sensor levels and noise (reading units), field (cm).
    tolerance_cm: stop when every parameter's posterior sd is below this (angles: see
        :func:`ground.science.inquiry.parameter_tolerances`); ``tolerances`` overrides by parameter
        name.
    max_measurements: stop after this many readings.
    seed: mission seed (non-negative int); step n uses ``default_rng([seed, n, purpose])``.
    n_live: nested-sampling live points per inference.
    confirm_n_live: when a step's inference meets the stopping rule, it is redone with this many
        live points (its own random stream) and the mission stops only if that finer posterior
        meets the rule too; the finer posterior is the one reported, and the final evidences
        use it as well.  0 disables the confirmation.  (Measured: with 400 live points the 95%
        intervals came out a little narrower than an exact rejection sample's in 3 of 39
        borderline parameter checks; the stop is also where the sd's own Monte Carlo noise is
        selected on.)
    confirm_margin: the finer run is also made, and decides, when every sd is below
        ``confirm_margin`` times its tolerance without meeting the rule (the 400-point sd has a
        Monte Carlo error of about 3 %, measured over 20 runs on final data sets, so a stop
        that waits for both runs to agree is delayed; 1 confirms only stops the first run
        meets).
    decide_models: when every sd is below its tolerance, go on until the best of
        ``compare_models`` leads the others' log evidence by this many nats (0: do not wait;
        3 is about 20 to 1), with readings chosen to tell the models apart
        (:func:`ground.science.inquiry.choose_discriminating_point`), or until no reading can.
        Readings
        chosen to pin down one model's parameters need not tell it from another: a square
        whose corners were never probed fits a circle as well.
    inquiry: candidate grid and scoring (see :class:`ground.science.inquiry.InquiryConfig`).
    compare_models: models whose evidence is computed at the end (the fitted one at every step).
    evidence_every_step: compute every compared model's evidence at every step (slower).
    reachable: ``reachable(x, y) -> bool mask`` of the arm's workspace (default: the field);
        ``reachable_name`` describes it in logs.
    mission_id: optional id carried into logs.
    scene: plain description of the simulated scene (``sim.scene.Scene.describe()``), carried
        into logs and figures only; the loop never looks at it.
    """

    model: str = "circle"
    levels: Levels = dfield(default_factory=Levels)
    field: Field = dfield(default_factory=Field)
    tolerance_cm: float = 0.25
    tolerances: dict[str, float] = dfield(default_factory=dict)
    max_measurements: int = 200
    seed: int = 0
    n_live: int = DEFAULT_N_LIVE
    confirm_n_live: int = 4 * DEFAULT_N_LIVE
    confirm_margin: float = 1.1
    decide_models: float = 0.0
    inquiry: InquiryConfig = dfield(default_factory=InquiryConfig)
    compare_models: tuple[str, ...] = ("circle", "square")
    evidence_every_step: bool = False
    reachable: Reachable | None = None
    reachable_name: str = "field"
    mission_id: str | None = None
    scene: dict[str, Any] | None = None

    def __post_init__(self) -> None:
        make_model(self.model)  # raises ValueError naming an unknown model
        for m in self.compare_models:
            make_model(m)
        if not (math.isfinite(self.tolerance_cm) and self.tolerance_cm > 0):
            raise ValueError(f"mission: tolerance_cm must be > 0, got {self.tolerance_cm}")
        if int(self.max_measurements) != self.max_measurements or self.max_measurements < 0:
            raise ValueError(
                f"mission: max_measurements must be a non-negative integer, got "
                f"{self.max_measurements}"
            )
        if int(self.seed) != self.seed or self.seed < 0:
            raise ValueError(f"mission: seed must be a non-negative integer, got {self.seed}")
        if self.n_live < 10:
            raise ValueError(f"mission: n_live must be >= 10, got {self.n_live}")
        if self.confirm_n_live != 0 and self.confirm_n_live < 10:
            raise ValueError(f"mission: confirm_n_live must be 0 or >= 10, got "
                             f"{self.confirm_n_live}")
        if not (math.isfinite(self.decide_models) and self.decide_models >= 0):
            raise ValueError(f"mission: decide_models must be >= 0 nats, got "
                             f"{self.decide_models}")
        if not (math.isfinite(self.confirm_margin) and self.confirm_margin >= 1):
            raise ValueError(f"mission: confirm_margin must be >= 1, got {self.confirm_margin}")

    def make_model(self, name: str | None = None) -> Model:
        return make_model(name or self.model, self.levels, self.field)

    def to_dict(self) -> dict[str, Any]:
        """Plain-data description (what ``on_start`` observers receive)."""
        return {
            "model": self.model,
            "levels": dataclasses.asdict(self.levels),
            "field": {"x": list(self.field.x), "y": list(self.field.y)},
            "tolerance_cm": self.tolerance_cm,
            "tolerances": dict(self.tolerances),
            "max_measurements": int(self.max_measurements),
            "seed": int(self.seed),
            "n_live": int(self.n_live),
            "confirm_n_live": int(self.confirm_n_live),
            "confirm_margin": float(self.confirm_margin),
            "decide_models": float(self.decide_models),
            "inquiry": self.inquiry.to_dict(),
            "compare_models": list(self.compare_models),
            "evidence_every_step": self.evidence_every_step,
            "reachable": self.reachable_name,
            "mission_id": self.mission_id,
            "scene": self.scene,
        }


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
    "DEFAULT_N_LIVE", "Measurement", "MissionConfig", "MissionResult", "ReadingSource",
    "SceneSource", "Step", "StepRecorder", "prior_scene", "run_mission", "simulated_scene",
    "step_rng",
]
