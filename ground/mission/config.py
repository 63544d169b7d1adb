"""The mission's configuration: everything that decides a mission, as one frozen value.

Lengths in cm, angles in degrees, log evidences in nats.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from dataclasses import field as dfield
from typing import Any

from ground.records import (
    COMPARE_MODELS,
    CONFIRM_MARGIN,
    CONFIRM_N_LIVE,
    DECIDE_MODELS,
    LOOKAHEAD,
    MAX_MEASUREMENTS,
    MISFIT_ALPHA,
    MODEL,
    MODEL_AUTO,
    N_LIVE,
    PLAN_DEPTH,
    PLAN_DEPTH_AUTO,
    PLAN_MAX_DEPTH,
    PLAN_MAX_POLICY,
    PLAN_MAX_TAIL,
    SEED,
    TOLERANCE_CM,
)
from ground.science.inquiry import CostTerm, InquiryConfig, Reachable, travel_distance
from ground.science.models import Field, Levels, Model, make_model, model_class
from ground.science.sensor import Patch, SensorModel

DEFAULT_N_LIVE = N_LIVE


def check_prior(prior: Any, model: str) -> dict[str, tuple[float, float]]:
    """The prior box ``{name: (lo, hi)}`` checked against the fitted ``model``'s parameters
    (ValueError naming the first bad entry: an unknown name, an empty or non-finite range, a
    size that is not positive); returns it with float pairs."""
    names = model_class(model)().names
    out: dict[str, tuple[float, float]] = {}
    for name, rng in dict(prior or {}).items():
        if name not in names:
            raise ValueError(f"prior: {model} has no parameter {name!r} ({', '.join(names)})")
        try:
            lo, hi = (float(v) for v in rng)
        except (TypeError, ValueError):
            raise ValueError(f"prior: {name} needs a range (lo, hi), got {rng!r}") from None
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ValueError(f"prior: {name}={lo:g}:{hi:g} is not a range (need LO < HI, "
                             f"finite)")
        out[name] = (lo, hi)
    make_model(model, prior=out)  # the model's own checks (e.g. a size must stay > 0)
    return out


@dataclass(frozen=True)
class MissionConfig:
    """Everything that decides a mission (plain data except ``reachable``).

    model: hypothesis family fitted (a registered model: ``circle``, ``square``, ...; see
        :func:`ground.science.models.register_model`), or ``auto``: each of
        ``compare_models`` in turn until one wins (:mod:`ground.mission.auto`).
    levels, field: sensor levels and noise (reading units), field (cm).
    tolerance_cm: stop when every parameter's posterior sd is below this (angles: see
        :func:`ground.science.inquiry.parameter_tolerances`); ``tolerances`` overrides by parameter
        name.
    max_measurements: stop after this many readings.
    seed: mission seed (non-negative int); step n uses ``default_rng([seed, n, purpose])``.
    n_live: nested-sampling live points per inference (under a sensor model a step's own
        inference takes :data:`ground.records.SENSOR_LIVE_FRACTION` of them; its confirming
        run, last step and compared models' evidences all of them).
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
    sensor: what the ground believes about its sensor (:class:`ground.science.sensor.
        SensorModel`: levels, noise and footprint, each known or inferred); None means
        ``SensorModel.from_levels(levels)``, the point sensor with known levels (the plateau
        path, as before issue 12).  Inferred sensor parameters are fitted with the shape and
        reported beside its parameters.
    patches: calibration reference patches of known colour the ground may read (off the field,
        reachable); a reading of one is a candidate when some level or the noise is inferred,
        and competes with field readings on expected information per unit cost
        (``InquiryConfig.calibration_cost``).
    mission_id: optional id carried into logs.
    scene: plain description of the simulated scene (``sim.scene.Scene.describe()``), carried
        into logs and figures only; the loop never looks at it.
    misfit_alpha: false-alarm budget of the model check over the whole mission
        (:mod:`ground.science.check`; 0 turns the check off).
    prior: the prior box by parameter name, ``{"x0": (lo, hi), ...}`` (model units), for the
        fitted model and every compared model that has the parameter; a parameter not named
        keeps its default range (the paper's: the centre on the field, ``r`` in 1-15 cm).
    plan_depth: readings ahead the mission plans, 1 to ``PLAN_MAX_DEPTH`` (a contingent plan,
        :mod:`ground.science.plan`: the next point and, for each outcome class of its reading,
        the next after it, ``plan_depth`` levels deep), or ``"auto"``: 1 until the remote
        runtime measures the link (:meth:`ground.mission.loop.Mission.set_plan_depth`).  1 is the
        mission of one reading per round trip, decisions unchanged.
    lookahead: 0 (default) chooses each point by one step of the criterion; k > 0 compares the
        k best candidates by two-step lookahead (the expected information of the reading and of
        the best follow-up for each of its outcomes, :func:`ground.science.plan.
        lookahead_choice`; the point sensor with known levels only).
    plan_past_stop: with ``plan_depth`` > 1, plan through the predicted stop (a branch is not
        ended where the posterior reweighted on it meets, or nearly meets, the stopping rule:
        :func:`ground.science.plan.grow`'s ``past_stop``).  For an edge that walks on while the
        ground thinks (``--edge-lag``, which sets it): it then never waits a round trip when
        the full inference does not confirm a predicted stop; the readings it took past a
        confirmed stop go unused.  False (the default) is not written by :meth:`to_dict`.
    plan_tail: with ``plan_depth`` > 1, readings of a tail below each leaf of a plan, 0 to
        ``PLAN_MAX_TAIL`` (:func:`ground.science.plan.grow`'s ``tail``): points fixed in advance
        that an edge reads instead of waiting when the next plan is late (in process the edge
        never waits: it never reads them).  0 (the default) is not written by :meth:`to_dict`.
    plan_policy: with ``plan_depth`` > 1, readings of a policy below each plan's tree, 0 to
        ``PLAN_MAX_POLICY`` (:class:`ground.science.plan.Policy`): the edge chooses them itself,
        greedily, from hypotheses the ground sends with the plan, when the next plan is late (in
        process the edge never waits: it never reads them).  A point sensor with known levels
        only, and not with ``plan_tail``.  0 (the default) is not written by :meth:`to_dict`.
    """

    model: str = MODEL
    levels: Levels = dfield(default_factory=Levels)
    field: Field = dfield(default_factory=Field)
    tolerance_cm: float = TOLERANCE_CM
    tolerances: dict[str, float] = dfield(default_factory=dict)
    max_measurements: int = MAX_MEASUREMENTS
    seed: int = SEED
    n_live: int = N_LIVE
    confirm_n_live: int = CONFIRM_N_LIVE
    confirm_margin: float = CONFIRM_MARGIN
    decide_models: float = DECIDE_MODELS
    inquiry: InquiryConfig = dfield(default_factory=InquiryConfig)
    compare_models: tuple[str, ...] = COMPARE_MODELS
    evidence_every_step: bool = False
    reachable: Reachable | None = None
    reachable_name: str = "field"
    mission_id: str | None = None
    scene: dict[str, Any] | None = None
    sensor: SensorModel | None = None
    patches: tuple[Patch, ...] = ()

    misfit_alpha: float = MISFIT_ALPHA
    prior: dict[str, tuple[float, float]] = dfield(default_factory=dict)
    plan_depth: int | str = PLAN_DEPTH
    lookahead: int = LOOKAHEAD
    plan_past_stop: bool = False
    plan_tail: int = 0
    plan_policy: int = 0

    def __post_init__(self) -> None:
        if isinstance(self.plan_policy, bool) or not (
                isinstance(self.plan_policy, int) and 0 <= self.plan_policy <= PLAN_MAX_POLICY):
            raise ValueError(f"mission: plan_policy must be 0 to {PLAN_MAX_POLICY} readings, "
                             f"got {self.plan_policy!r}")
        if self.plan_policy and self.plan_tail:
            raise ValueError("mission: plan_policy and plan_tail both read below the tree; "
                             "give one of them")
        if self.plan_policy and not self.sensor_model.is_point_known:
            raise ValueError("mission: plan_policy needs a point sensor with known levels and "
                             "noise (a policy classes readings by colour)")
        if isinstance(self.plan_tail, bool) or not (isinstance(self.plan_tail, int)
                                                    and 0 <= self.plan_tail <= PLAN_MAX_TAIL):
            raise ValueError(f"mission: plan_tail must be 0 to {PLAN_MAX_TAIL} readings, got "
                             f"{self.plan_tail!r}")
        if isinstance(self.lookahead, bool) or not (isinstance(self.lookahead, int)
                                                    and 0 <= self.lookahead <= 50):
            raise ValueError(f"mission: lookahead must be 0 to 50 candidates, got "
                             f"{self.lookahead!r}")
        if not isinstance(self.plan_past_stop, bool):
            raise ValueError(f"mission: plan_past_stop must be true or false, got "
                             f"{self.plan_past_stop!r}")
        if self.plan_depth != PLAN_DEPTH_AUTO and not (
                isinstance(self.plan_depth, int) and not isinstance(self.plan_depth, bool)
                and 1 <= self.plan_depth <= PLAN_MAX_DEPTH):
            raise ValueError(f"mission: plan_depth must be 1 to {PLAN_MAX_DEPTH} or "
                             f"{PLAN_DEPTH_AUTO!r}, got {self.plan_depth!r}")
        prior_model = self.compare_models[0] if self.model == MODEL_AUTO else self.model
        object.__setattr__(self, "prior", check_prior(self.prior, prior_model))
        if self.sensor is not None and not isinstance(self.sensor, SensorModel):
            raise ValueError(f"mission: sensor must be a SensorModel or None, got "
                             f"{type(self.sensor).__name__}")
        object.__setattr__(self, "patches", tuple(self.patches))
        for p in self.patches:
            if not isinstance(p, Patch):
                raise ValueError(f"mission: patches must be Patch values, got {p!r}")
            if bool(self.field.contains(p.x_cm, p.y_cm)):
                raise ValueError(f"mission: patch at ({p.x_cm}, {p.y_cm}) cm lies on the field; "
                                 f"a reference patch must be off it")
        if self.model == MODEL_AUTO:  # ground.mission.auto: the compared models, in turn
            if len(self.compare_models) < 2:
                raise ValueError("mission: model auto needs two or more compare_models")
        else:
            make_model(self.model)  # raises ValueError naming an unknown model
        for m in self.compare_models:
            make_model(m)
        if not (math.isfinite(self.misfit_alpha) and 0 <= self.misfit_alpha < 1):
            raise ValueError(f"mission: misfit_alpha must be in [0, 1), got {self.misfit_alpha}")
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

    @property
    def sensor_model(self) -> SensorModel:
        """The sensor model in force: ``sensor``, or the point sensor with ``levels`` known."""
        return self.sensor if self.sensor is not None else SensorModel.from_levels(self.levels)

    def make_model(self, name: str | None = None) -> Model:
        """The model ``name`` (default: the fitted one) with this mission's sensor, field and
        prior box (the parameters of :attr:`prior` it has)."""
        return make_model(name or self.model, self.levels, self.field, sensor=self.sensor,
                          prior=self.prior)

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
            "sensor": None if self.sensor is None else self.sensor.to_dict(),
            "patches": [p.to_dict() for p in self.patches],
            "misfit_alpha": float(self.misfit_alpha),
            "prior": {k: [float(lo), float(hi)] for k, (lo, hi) in self.prior.items()},
            "plan_depth": self.plan_depth,
            "lookahead": int(self.lookahead),
            **({"plan_past_stop": True} if self.plan_past_stop else {}),
            **({"plan_tail": int(self.plan_tail)} if self.plan_tail else {}),
            **({"plan_policy": int(self.plan_policy)} if self.plan_policy else {}),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> MissionConfig:
        """Rebuild a config from its :meth:`to_dict` plain data (a mission log's config, or the
        JSON file ``ii mission`` hands its ground process): ``from_dict(c.to_dict()) == c`` for
        a config whose workspace is the field and whose costs are arm travel.

        Raises ``ValueError`` naming the field that cannot be rebuilt (an unknown cost term, a
        workspace other than the field, or a field unknown to this version).
        """
        d = dict(d)
        inq = dict(d.pop("inquiry", {}) or {})
        costs = []
        for c in inq.pop("costs", []) or []:
            name = c.get("name")
            if name in ("travel", "travel_distance", "distance"):
                costs.append(CostTerm(name, travel_distance, float(c["weight"])))
            else:
                raise ValueError(f"mission config: inquiry.costs: unknown cost term {name!r}")
        reachable_name = d.pop("reachable", "field")
        if reachable_name not in (None, "field"):
            raise ValueError(f"mission config: reachable: cannot rebuild workspace "
                             f"{reachable_name!r}")
        fld = d.pop("field", None) or {}
        levels = d.pop("levels", None) or {}
        sensor = d.pop("sensor", None)
        patches = tuple(Patch.from_dict(p) for p in d.pop("patches", None) or ())
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(k for k in d if k not in names)
        if unknown:
            raise ValueError(f"mission config: field(s) {', '.join(unknown)} unknown to this "
                             f"version's MissionConfig")
        kw: dict[str, Any] = dict(d)
        if "compare_models" in kw:
            kw["compare_models"] = tuple(kw["compare_models"])
        if "prior" in kw:
            kw["prior"] = {k: (float(v[0]), float(v[1])) for k, v in dict(kw["prior"]).items()}
        return cls(
            levels=Levels(**levels),
            field=Field(tuple(fld.get("x", (0.0, 20.0))), tuple(fld.get("y", (0.0, 30.0)))),
            inquiry=InquiryConfig(costs=tuple(costs), **inq),
            reachable=None,
            reachable_name=reachable_name or "field",
            sensor=None if sensor is None else SensorModel.from_dict(sensor),
            patches=patches,
            **kw,
        )


__all__ = ["DEFAULT_N_LIVE", "MissionConfig", "check_prior"]
