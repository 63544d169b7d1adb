"""The model checks itself: a posterior predictive check of the readings, and a prior-boundary
check.

An instrument that is confidently wrong is worse than one that says it does not know.  After
every inference the mission asks two questions of its posterior:

Do the readings look like the model's readings?  (posterior predictive check)
    The discrepancy of the readings ``d_1..d_m`` under a hypothesis ``theta`` is the sum of
    squared standardized residuals

        ``D(d, theta) = sum_j ((d_j - mu_j(theta)) / sigma_j(theta))^2``,

    with ``mu_j`` the reading hypothesis ``theta`` predicts at reading j (its level, or the
    footprint's blend of the levels) and ``sigma_j`` its noise sd.  If the model is right,
    readings replicated under ``theta`` have ``D(d_rep, theta) ~ chi^2_m`` exactly (Gaussian
    noise, eq. 8 of Knuth, Erner & Frasso 2007), so the posterior predictive p-value (Gelman,
    Meng & Stern 1996, eq. 2.8 with a discrepancy that depends on the parameters)

        ``p = P(D(d_rep, theta) >= D(d, theta) | d) = E_theta|d [ Q_chi2(D(d, theta); m) ]``

    is a posterior average of chi-square tail probabilities ``Q``: no replicated data need be
    simulated.  It is computed over the weighted posterior points of the step's nested-sampling
    run.  A posterior predictive p-value is conservative (under the model it is more
    concentrated around 1/2 than a uniform one, Meng 1994), so a small one is a real signal.

    Multiple testing.  The check runs after every inference, so a mission makes many
    correlated tests, and it stops at a step its readings chose.  The alarm level is spent
    over the steps (Bonferroni over every step ``n >= 1``, valid whatever the dependence):
    step ``n`` (readings so far) tests at ``alpha (k + 1) / ((n + k) (n + k + 1))``
    (:func:`misfit_level`, ``k = MISFIT_OFFSET`` = 10), which sums to ``alpha`` over all ``n``,
    *the step that ends the mission included*: that step is tested at its own ``n``'s level like
    any other, so the bound holds under optional stopping.  A mission whose model is right
    therefore ends as ``model_misfit`` with probability at most ``alpha`` (default 0.05).

    Why not a larger level at the last step (before: ``alpha / 2`` there, ``alpha / 2 / (n (n +
    1))`` before it)?  The step that ends a mission is chosen by the readings, and missions
    whose noise happened to be extreme take longer to settle, so their p-value at the stop is
    not uniform: measured on 85 right-model missions (46 of the ``misfit-psf`` family, ground
    told the footprint, 39 of the ``footprint`` family, footprint inferred), 4 ended with p <
    0.025 at their last step (4.7 %; p = 0.0043, 0.0155, 0.0105, 0.0189 at 37, 14, 29, 12
    readings, median 12-13), and their discrepancy at the *true* parameters had chi-square tails
    of 0.0045, 0.025, 0.0008, 0.0115: the model was right, the noise extreme.  Under the levels
    above, 1 of the 85 alarms (at 21 readings).  The discrepancy at the truth is a chi-square
    random walk (the standardized residuals are independent N(0, 1) whatever points the inquiry
    chose), so a rule's family-wise rate on it does not depend on the design or the stopping
    rule: over 20000 simulated walks of 200 readings, tail probabilities below these levels at
    some step occurred in 1.1 % (k = 10; 3.3 % for k = 0, whose level at ``n = 1`` alone is
    ``alpha / 2``), below the 5 % bound because successive steps' tests are strongly correlated
    (the p-value, a posterior average, follows the truth's tail closely at the stop: see the
    figures above).  ``k = 10`` puts the largest levels (about ``alpha / (4 n)``, 1.3e-3 at ``n
    = 10``, 5.9e-4 at 20) where missions stop; a grossly wrong model (levels off by several
    sigma) is still caught within a few readings, a subtle one as the readings add up.

Does the posterior press against a bound of the prior?  (prior-boundary check)
    When the truth lies outside the prior box (a circle whose centre is off the field, under
    the paper's prior that keeps the centre on it), the posterior squeezes against the bound:
    the readings the mission chose are those that tell the hypotheses *inside* the box apart,
    and they fit the best of them well enough (measured: such missions converge, with p-values
    like any other), so the predictive check alone cannot see it.  The test is a sensitivity
    analysis.  A bound is a candidate when a settled parameter (``sd < BOUNDARY_SD_FACTOR *
    tolerance``, so early multimodal posteriors are not judged) has its posterior mean within
    ``BOUNDARY_Z`` sds of it; the readings are then inferred again with every candidate bound
    widened (by half the range, :func:`widened`), and a bound is *pressed* when more than
    ``BOUNDARY_MASS`` (1/2) of that posterior lies beyond it (:func:`boundary_test`).  It costs
    one nested-sampling run, made only at the step that would end the mission (or raises a
    misfit) and only near a bound.  Periodic parameters (a square's angle) have no bound, and
    only the shape's parameters (those ``--prior`` sets) are judged, with the sensor's bounds
    that a calibration set (``--sensor-from``: a range narrower than the broad default prior,
    :data:`BROAD_SENSOR`): the broad priors' own bounds are wide by design and some are
    physical (a footprint of FWHM 0 is a point).  A calibration's bound is widened out to the
    broad prior's, and it is pressed (``kind="calibration"``) when the readings also favour the
    outside by a Bayes factor of :data:`CALIBRATION_ODDS` (a sensor parameter the readings
    hardly inform spreads over the widened range by volume alone); it is not widened further:
    it ends the mission as ``prior_boundary``, since the sensor changed since its calibration.

    Pressed is not yet outside.  The readings were chosen under the box, so a truth just inside
    a bound and one just outside give the same readings (measured: circles whose centres were
    0.05 cm inside the field's edge and 0.5 cm outside it gave identical missions for 3 of 4
    seeds).  So the mission does not
    stop at a pressed bound: it widens the box there (:func:`widened_box`, at most
    ``BOUNDARY_WIDENINGS`` times) and goes on, its inquiry now asking where the truth lies.  At
    its end, the posterior in the widened box decides (:func:`outside_box`): more than
    ``BOUNDARY_MASS`` of it beyond a bound of the box the mission was given ends it as
    ``prior_boundary`` (the estimate reported is the widened box's, which holds the truth);
    otherwise it ends as it would have (``converged``), its check recording the box it used.  A
    bound still pressed when no widening is left ends it as ``prior_boundary`` too.

Both are computed by :func:`check_model`; :class:`ModelCheck` holds the result and says what
to change (``--assume-psf`` / ``--calibrate`` for a misfit, ``--prior NAME=LO:HI`` for a
bound).  Readings in the model's units; lengths cm.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.special import chdtrc

from ground.records import (
    BOUNDARY_MASS,
    BOUNDARY_SD_FACTOR,
    BOUNDARY_WIDENINGS,
    BOUNDARY_Z,
    MISFIT_ALPHA,
    MISFIT_OFFSET,
)
from ground.science import nested
from ground.science.sensor import SENSOR_PARAMETERS, Inferred, SensorModel

CALIBRATION_ODDS = 20.0
"""A calibration's bound is pressed when, widened to the broad prior's, the readings put more
than half the posterior beyond it *and* favour beyond over inside by this Bayes factor
(:func:`calibration_odds`; 20: "strong" on Kass and Raftery's scale)."""
BROAD_SENSOR = SensorModel.calibrating()
"""The broad default priors of the sensor parameters: a bound of an inferred sensor parameter
that is not theirs is a calibration's (``--sensor-from``, :meth:`SensorModel.carried`) and is
judged as a shape's bound is, widened out to the broad prior's (``kind="calibration"``)."""
MAX_WIDENINGS = BOUNDARY_WIDENINGS
"""How many times a mission may widen its prior box (:func:`widened_box`)."""

# ----------------------------------------------------------------------------------------------
# The posterior predictive check


def discrepancy(mu: np.ndarray, sigma: np.ndarray | float, value: np.ndarray) -> np.ndarray:
    """``D(d, theta_k) = sum_j ((d_j - mu_kj) / sigma_kj)^2`` for each hypothesis k: ``mu``
    (K, m) predicted readings, ``sigma`` their noise sd (scalar, (K,) or (K, m)), ``value`` (m,)
    the readings.  Returns (K,) (dimensionless)."""
    mu = np.atleast_2d(np.asarray(mu, dtype=float))
    sig = np.asarray(sigma, dtype=float)
    if sig.ndim == 1:
        sig = sig[:, None]
    z = (np.asarray(value, dtype=float)[None, :] - mu) / sig
    return np.einsum("kj,kj->k", z, z)


def predictive_p_value(d: np.ndarray, weights: np.ndarray, m: int) -> float:
    """Posterior predictive p-value ``sum_k w_k Q_chi2(D_k; m)`` of discrepancies ``d`` (K,)
    of ``m`` readings under hypotheses of posterior weights ``weights`` (K,) (normalized here).
    1 for no readings."""
    if m <= 0:
        return 1.0
    w = np.asarray(weights, dtype=float)
    w = w / w.sum()
    return float(np.clip(w @ chdtrc(float(m), np.asarray(d, dtype=float)), 0.0, 1.0))


def misfit_level(n: int, alpha: float = MISFIT_ALPHA, *, offset: int = MISFIT_OFFSET) -> float:
    """Alarm level of the check at step ``n`` (readings so far), the mission's last step
    included: ``alpha (k + 1) / ((n + k) (n + k + 1))`` with ``k = offset`` (0 for ``n = 0``);
    the levels of all steps ``n >= 1`` sum to ``alpha`` (see the module docstring)."""
    if n <= 0:
        return 0.0
    k = float(offset)
    return float(alpha) * (k + 1.0) / ((n + k) * (n + k + 1.0))


# ----------------------------------------------------------------------------------------------
# The prior-boundary check


@dataclass(frozen=True)
class BoundaryFlag:
    """One prior bound the posterior presses against.

    name: parameter; side: ``low`` or ``high``; bound: the prior bound (model units); z: the
    posterior mean's distance from it in posterior sds; mean, sd: the posterior's; beyond: the
    posterior mass beyond the bound once the box is widened there (:func:`boundary_test`; nan
    before that run).  kind: ``pressed`` (the posterior presses against a bound of the box in
    force) or ``outside`` (the box was widened, and the final posterior lies beyond the bound
    of the box the mission was given: :func:`outside_box`; ``mean``, ``sd`` and ``z`` are then
    the widened posterior's).
    """

    name: str
    side: str
    bound: float
    z: float
    mean: float
    sd: float
    beyond: float = math.nan
    kind: str = "pressed"

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "side": self.side, "bound": self.bound, "z": self.z,
                "mean": self.mean, "sd": self.sd, "beyond": self.beyond, "kind": self.kind}


def near_bounds(names: Sequence[str], mean: np.ndarray, sd: np.ndarray, low: np.ndarray,
                high: np.ndarray, periods: np.ndarray, tolerances: np.ndarray, *,
                z_max: float = BOUNDARY_Z, sd_factor: float = BOUNDARY_SD_FACTOR
                ) -> list[BoundaryFlag]:
    """The bounds a settled posterior lies near: parameter i's ``low`` (``high``) when
    ``(mean - low) / sd`` (``(high - mean) / sd``) is below ``z_max`` while ``sd <
    sd_factor * tolerance`` (model units; periodic parameters, ``periods`` finite, have no
    bound)."""
    out = []
    for i, name in enumerate(names):
        s = float(sd[i])
        if np.isfinite(periods[i]) or not (0 < s < sd_factor * float(tolerances[i])):
            continue
        for side, bound, dist in (("low", float(low[i]), float(mean[i]) - float(low[i])),
                                  ("high", float(high[i]), float(high[i]) - float(mean[i]))):
            z = dist / s
            if z < z_max:
                out.append(BoundaryFlag(name, side, bound, z, float(mean[i]), s))
    return out


def widened(name: str, side: str, low: float, high: float, size: bool = False
            ) -> tuple[float, float]:
    """A prior range for parameter ``name`` (``[low, high]``) whose ``side`` bound moves out by
    half the range, at least 5 units (a ``size`` stays positive: its low bound halves)."""
    step = max(0.5 * (high - low), 5.0)
    if side == "low":
        return (0.5 * low if size else low - step), high
    return low, high + step


def boundary_test(model: Any, data: Any, near: Sequence[BoundaryFlag], *,
                  rng: np.random.Generator, n_live: int,
                  mass: float = BOUNDARY_MASS) -> list[BoundaryFlag]:
    """Which of the ``near`` bounds does the posterior really press against?

    The readings are inferred again (nested sampling, ``n_live`` live points, ``rng``) with
    every near bound widened (:func:`widened`); a bound is pressed when more than ``mass`` of
    that posterior lies beyond it: the readings prefer the outside, which the box forbade.  A
    truth just inside the bound leaves most of the mass inside (the check's false alarms then
    come from the truths within about a posterior sd of a bound); a truth outside, whose
    posterior the box had squeezed against the bound, moves out.  Returns the pressed flags,
    ``beyond`` filled in."""
    if not near:
        return []
    params = {p.name: p for p in model.params}
    box = {p.name: (p.low, p.high) for p in model.params}
    sensor: dict[str, Inferred] = {}
    for f in near:
        lo, hi = box[f.name]
        if f.name in SENSOR_PARAMETERS:  # a calibration's range: out to the broad prior's
            broad = getattr(BROAD_SENSOR, f.name)
            box[f.name] = (broad.low, hi) if f.side == "low" else (lo, broad.high)
            sensor[f.name] = Inferred(*box[f.name])
        else:
            box[f.name] = widened(f.name, f.side, lo, hi, size=f.name == model.size_parameter)
    prior = tuple((k, *box[k]) for k in box if (params[k].low, params[k].high) != box[k]
                  and k not in SENSOR_PARAMETERS)
    merged = {k: (lo, hi) for k, lo, hi in getattr(model, "prior", ())}
    merged.update({k: (lo, hi) for k, lo, hi in prior})
    wide = dataclasses.replace(model, prior=tuple((k, lo, hi) for k, (lo, hi) in merged.items()))
    if sensor:
        wide = dataclasses.replace(wide, sensor=dataclasses.replace(model.sensor, **sensor))
    res = nested.run_nested(wide, data, n_live=n_live, rng=rng)
    w = np.exp(np.asarray(res.log_w) - np.max(res.log_w))
    w /= w.sum()
    theta = np.asarray(res.theta)
    names = wide.names
    out = []
    for f in near:
        col = theta[:, names.index(f.name)]
        out_mass = float(w @ (col < f.bound) if f.side == "low" else w @ (col > f.bound))
        if f.name in SENSOR_PARAMETERS:  # a calibration's bound: do the readings move out?
            if out_mass > mass and calibration_odds(out_mass, f, *box[f.name]) > CALIBRATION_ODDS:
                out.append(dataclasses.replace(f, beyond=out_mass, kind="calibration"))
        elif out_mass > mass:
            out.append(dataclasses.replace(f, beyond=out_mass))
    return out


def calibrated(model: Any) -> list[str]:
    """The inferred sensor parameters of ``model`` whose range a calibration narrowed (a bound
    strictly inside the broad prior's, :func:`_calibration_bound`), in
    :data:`SENSOR_PARAMETERS` order."""
    sensor = getattr(model, "sensor", None)
    if sensor is None:
        return []
    return [n for n in sensor.inferred
            if _calibration_bound(n, "low", getattr(sensor, n).low)
            or _calibration_bound(n, "high", getattr(sensor, n).high)]


def _calibration_bound(name: str, side: str, bound: float) -> bool:
    """Sensor parameter ``name``'s ``side`` bound ``bound`` lies strictly inside the broad
    prior's range: a calibration set it (:data:`BROAD_SENSOR`)."""
    broad = getattr(BROAD_SENSOR, name)
    return broad.low < bound if side == "low" else bound < broad.high


def calibration_odds(beyond: float, flag: BoundaryFlag, low: float, high: float) -> float:
    """The Bayes factor of "beyond ``flag``'s bound" against "inside it" once the range is
    widened to ``[low, high]``: the posterior odds ``beyond / (1 - beyond)`` over the uniform
    prior's odds of the same event.  A sensor parameter the readings hardly inform (a
    footprint's width after a few readings) has a posterior close to its widened prior, whose
    mass beyond the bound can exceed 1/2 by volume alone; its odds stay near 1 (inf: no
    posterior mass inside)."""
    prior = (flag.bound - low if flag.side == "low" else high - flag.bound) / (high - low)
    if beyond >= 1.0:
        return math.inf
    return (beyond / (1.0 - beyond)) / (prior / (1.0 - prior))


def widened_box(model: Any, pressed: Sequence[BoundaryFlag],
                 box: dict[str, tuple[float, float]]) -> dict[str, tuple[float, float]]:
    """The prior box ``box`` (``{name: (lo, hi)}``, the ranges given; others are the model's
    defaults) with every ``pressed`` bound moved out (:func:`widened`)."""
    out = dict(box)
    params = {p.name: p for p in model.params}
    for f in pressed:
        lo, hi = out.get(f.name, (params[f.name].low, params[f.name].high))
        out[f.name] = widened(f.name, f.side, lo, hi, size=f.name == model.size_parameter)
    return out


def outside_box(check: ModelCheck, given: Any, current: Any, theta: np.ndarray,
                weights: np.ndarray, *, mass: float = BOUNDARY_MASS) -> ModelCheck:
    """The check of a mission whose box was widened (``given``: the model with the box the
    mission was given, ``current``: with the wider box in force; ``theta``, ``weights``: the
    posterior under it): records the wider box in ``widened`` and, at the mission's last step
    (``check.final``) without a bound pressed again, flags (``kind="outside"``) each bound of
    the given box beyond which more than ``mass`` of the posterior lies: the truth is outside
    the box the mission was given, and the estimate is the wider box's."""
    wide = {p.name: (p.low, p.high) for p, q in zip(current.params, given.params, strict=True)
            if (p.low, p.high) != (q.low, q.high)}
    check = dataclasses.replace(check, widened=wide)
    if not check.final or check.boundary or check.misfit:
        return check
    theta = np.atleast_2d(np.asarray(theta, dtype=float))
    w = np.asarray(weights, dtype=float)
    w = w / w.sum()
    names = current.names
    flags = []
    for q in given.params:
        if q.name not in wide:
            continue
        i = names.index(q.name)
        col = theta[:, i]
        m_, s_ = float(w @ col), float(np.sqrt(max(w @ (col - w @ col) ** 2, 0.0)))
        for side, bound, beyond in (("low", q.low, col < q.low), ("high", q.high, col > q.high)):
            out_mass = float(w @ beyond)
            if out_mass > mass:
                z = (m_ - bound) / s_ if side == "low" else (bound - m_) / s_
                flags.append(BoundaryFlag(q.name, side, float(bound), float(z) if s_ else 0.0,
                                          m_, s_, out_mass, "outside"))
    if not flags:
        return check
    box = ",".join(f"{k}={_fmt(lo)}:{_fmt(hi)}" for k, (lo, hi) in wide.items())
    where = ", ".join(f"{f.name} = {_fmt(f.mean)} ± {_fmt(f.sd)} beyond its {f.side} bound "
                      f"{_fmt(f.bound)}" for f in flags)
    return dataclasses.replace(
        check, boundary=tuple(flags),
        advice=(f"the truth lies outside the prior box ({where}, with probability "
                f"{min(f.beyond for f in flags):.2f}): the ground widened the box to find it; "
                f"give it, e.g. --prior {box}"))


# ----------------------------------------------------------------------------------------------
# Both checks together


@dataclass(frozen=True)
class ModelCheck:
    """The model check of one step.

    n: readings checked; statistic: posterior mean of the discrepancy ``D`` (chi-square like,
    about ``n`` when the model is right); p_value: the posterior predictive p-value; level:
    the alarm level it was held against (:func:`misfit_level`); misfit: ``p_value < level``;
    boundary: the prior bounds pressed against (:class:`BoundaryFlag`); ok: neither;
    advice: what to change, one line (empty when ok); final: judged as the mission's last step;
    widened: the prior ranges the ground widened (``{name: (lo, hi)}``; empty: the box given).
    """

    n: int
    statistic: float
    p_value: float
    level: float
    misfit: bool
    boundary: tuple[BoundaryFlag, ...] = field(default_factory=tuple)
    advice: str = ""
    final: bool = False
    widened: dict[str, tuple[float, float]] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.misfit and not self.boundary

    @property
    def stop_reason(self) -> str | None:
        """``prior_boundary`` (a bound is pressed: the model cannot reach the truth there, so
        that is what to fix first), ``model_misfit``, or None when ok."""
        if self.boundary:
            return "prior_boundary"
        if self.misfit:
            return "model_misfit"
        return None

    def to_dict(self) -> dict[str, Any]:
        """The step's, the result's and the summary's ``model_check`` (plain data)."""
        return {"n": self.n, "statistic": self.statistic, "p_value": self.p_value,
                "level": self.level, "misfit": self.misfit,
                "prior_boundary": [b.to_dict() for b in self.boundary], "ok": self.ok,
                "advice": self.advice, "final": self.final,
                "widened": {k: [lo, hi] for k, (lo, hi) in self.widened.items()}}


def _fmt(v: float) -> str:
    return f"{v:.4g}"


_RECALIBRATE = ("the sensor changed since that calibration; calibrate it again (--calibrate, "
                "without --sensor-from)")


def advice_for(model: Any, misfit: bool, boundary: Sequence[BoundaryFlag],
               residual_median: float) -> str:
    """One line naming what to change: for pressed bounds a ``--prior`` box that widens them
    (:func:`widened`), for a misfit the sensor-model options (the levels and noise when the
    best hypothesis's median standardized residual ``residual_median`` is 1 or more, i.e. the
    readings sit off the levels, else the footprint)."""
    calibration = [b for b in boundary if b.kind == "calibration"]
    if calibration:
        where = ", ".join(f"{b.name} = {_fmt(b.mean)} ± {_fmt(b.sd)} against its {b.side} bound "
                          f"{_fmt(b.bound)}" for b in calibration)
        return (f"the sensor lies outside the calibration the ground was given ({where}; "
                f"beyond it once widened: probability {min(b.beyond for b in calibration):.2f}):"
                f" {_RECALIBRATE}")
    if boundary:
        box = {p.name: (p.low, p.high) for p in model.params}
        for b in boundary:
            box[b.name] = widened(b.name, b.side, *box[b.name],
                                  size=b.name == model.size_parameter)
        names = list(dict.fromkeys(b.name for b in boundary))
        wide = ",".join(f"{k}={_fmt(box[k][0])}:{_fmt(box[k][1])}" for k in names)
        pressed = ", ".join(f"{b.name} against its {b.side} bound {_fmt(b.bound)}"
                            for b in boundary)
        return (f"the posterior presses against the prior box ({pressed}): the truth may lie "
                f"outside it; widen the box, e.g. --prior {wide}")
    carried = calibrated(model)
    if misfit and carried:
        return (f"the readings do not fit the calibration the ground was given "
                f"({', '.join(carried)} narrowed by --sensor-from): {_RECALIBRATE}")
    if misfit:
        if abs(residual_median) >= 1.0:
            return ("the readings do not fit the sensor model (they sit off its levels): give "
                    "the true levels and noise (--assume-levels DW,DB, --assume-noise SIGMA) "
                    "or let the ground infer them (--calibrate)")
        return ("the readings do not fit the sensor model (readings between its levels: a "
                "footprint?): give the sensor's footprint (--assume-psf FWHM) or let the ground "
                "infer it (--calibrate)")
    return ""


def predict_readings(model: Any, theta: np.ndarray, data: Any
                     ) -> tuple[np.ndarray, np.ndarray | float]:
    """Predicted readings (K, m) and their noise sd (scalar, (K,) or (K, m)) of hypotheses
    ``theta`` at ``data``'s readings (the model's ``predict_readings`` when it has one)."""
    own = getattr(model, "predict_readings", None)
    if callable(own):
        return own(theta, data)
    kf = getattr(data, "known_f", None)
    values = getattr(model, "sensor_values", None)
    if callable(values):  # a sensor model: each hypothesis its own levels, noise and footprint
        sig = np.asarray(values(theta)[2], dtype=float)
        return model.predict(theta, data.x, data.y, kf), sig[:, 0] if sig.ndim == 2 else sig
    mu = model.predict(theta, data.x, data.y)
    if kf is not None:  # a calibration patch reads its own colour's level
        lv = model.levels
        on = ~np.isnan(kf)
        mu[:, on] = lv.d_black + (lv.d_white - lv.d_black) * kf[on]
    return mu, float(model.levels.sigma)


def predictive_moments(model: Any, data: Any, theta: np.ndarray, weights: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Posterior predictive mean and sd (m,) of each of ``data``'s readings (reading units):
    ``E[mu_j]`` and ``sqrt(Var[mu_j] + E[sigma_j^2])`` over the weighted posterior points
    ``theta`` (K, d), ``weights`` (K,) (law of total variance)."""
    theta = np.atleast_2d(np.asarray(theta, dtype=float))
    w = np.asarray(weights, dtype=float)
    w = w / w.sum()
    mu, sig = predict_readings(model, theta, data)
    sig = np.broadcast_to(np.asarray(sig, dtype=float).reshape(
        (-1, 1) if np.ndim(sig) == 1 else np.shape(sig)), mu.shape)
    mean = w @ mu
    var = w @ (mu - mean) ** 2 + w @ sig**2
    return mean, np.sqrt(var)


def check_model(model: Any, data: Any, theta: np.ndarray, weights: np.ndarray, *,
                stats: Any, tolerances: np.ndarray, final: bool, rng: np.random.Generator,
                n_live: int, alpha: float = MISFIT_ALPHA) -> ModelCheck:
    """Both checks on the posterior of one step.

    ``model``: the fitted model; ``data``: its readings; ``theta`` (K, d), ``weights`` (K,):
    weighted posterior points; ``stats``: their :class:`ground.science.inquiry.PosteriorStats`;
    ``tolerances``: the stopping rule's (d,); ``final``: this step would end the mission
    (the misfit is tested at the step's share of ``alpha``, :func:`misfit_level`, whether
    final or not).
    The prior-boundary test (:func:`boundary_test`, one more nested-sampling run with
    ``n_live`` live points and ``rng``) is made at a final step, or with a misfit (a truth
    outside the box can make the readings misfit as well; the bound is then what to fix), and
    only when a settled parameter lies near a bound.  ``alpha = 0`` turns both checks off.
    """
    m = len(data)
    if alpha <= 0 or m == 0:
        return ModelCheck(n=m, statistic=0.0, p_value=1.0, level=0.0, misfit=False,
                          final=final)
    theta = np.atleast_2d(np.asarray(theta, dtype=float))
    w = np.asarray(weights, dtype=float)
    w = w / w.sum()
    mu, sig = predict_readings(model, theta, data)
    d = discrepancy(mu, sig, data.value)
    stat = float(w @ d)
    p = predictive_p_value(d, w, m)
    level = misfit_level(m, alpha)
    misfit = bool(p < level)
    flags: list[BoundaryFlag] = []
    if final or misfit:
        shape = set(model.names) - set(SENSOR_PARAMETERS)
        near = [f for f in near_bounds(model.names, stats.mean, stats.sd, model.low, model.high,
                                       stats.periods, tolerances)
                if f.name in shape or _calibration_bound(f.name, f.side, f.bound)]
        flags = boundary_test(model, data, near, rng=rng, n_live=n_live)
    best = int(np.argmin(d))
    sb = np.asarray(sig, dtype=float)
    sb = sb[best] if sb.ndim >= 1 and sb.shape[0] == len(theta) else sb
    resid_med = float(np.median((np.asarray(data.value) - mu[best]) / sb))
    return ModelCheck(n=m, statistic=stat, p_value=p, level=level, misfit=misfit,
                      boundary=tuple(flags), advice=advice_for(model, misfit, flags, resid_med),
                      final=final)


__all__ = ["MAX_WIDENINGS", "BoundaryFlag", "ModelCheck", "advice_for", "boundary_test",
           "check_model", "outside_box", "widened_box",
           "discrepancy", "misfit_level", "near_bounds", "predict_readings",
           "predictive_moments", "predictive_p_value", "widened"]
