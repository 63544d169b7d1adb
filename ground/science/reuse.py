"""Sequential reuse: a posterior updated by importance weights instead of a new nested run.

A mission's readings only ever grow.  Nested sampling on readings ``D`` leaves weighted points
``theta_i`` with normalized posterior weights ``p_i`` and the evidence ``Z(D)``; for readings
``D' = D + new`` the posterior is ``p(theta | D') = p(theta | D) L'(theta) / L(theta) * Z(D) /
Z(D')`` exactly (Bayes' rule), so the same points with the weights

    q_i = p_i r_i / sum_k p_k r_k,     r_i = L(theta_i | D') / L(theta_i | D)

estimate it (importance sampling with the old posterior as the proposal), and the evidence
``Z(D') = Z(D) sum_i p_i r_i`` (the mean importance weight under the old posterior; Neal 2001's
annealed importance sampling with one step, or a sequential Monte Carlo reweighting without
resampling; Chopin 2002, Biometrika 89, 539).  Both estimates are consistent; they degrade as the
new readings move the posterior away from the old one, which the effective sample size ``ESS =
1 / sum q_i^2`` measures: :func:`reweighted` returns None when it falls below ``min_ess``, and
the caller runs nested sampling again.

What is reweighted is the likelihood nested sampling itself was given: under a calibrating
sensor model the collapsed one (:func:`ground.science.collapse.collapsed`, a level and the noise
sd integrated in closed form or by quadrature), on the sampled parameters; the integrated ones
are then drawn again from their exact conditional given all the readings
(:meth:`~ground.science.collapse.Collapsed.complete`), so every returned point is completed as a
nested run's would be.  ``log_l`` of the result holds the collapsed log-likelihoods on ``D'``,
so a result can be reweighted again.

Error bar: the evidence's sd is that of the run reweighted (``log_z_err``) and that of the log
of the mean weight, ``Var[ln mean r] ~ (E_p[r^2] / E_p[r]^2 - 1) / ESS_p = (sum_i q_i^2 / p_i -
1) / ESS_p`` (the delta method, the old points taken as ``ESS_p`` independent draws), added in
quadrature.  Checked against the grid oracle with z-scores over many seeds in
tests/test_sensor_inference.py.  Likelihoods in reading units, evidences in nats.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from ground.science.collapse import collapsed
from ground.science.models import Data, Model
from ground.science.nested import NestedResult

__all__ = ["reweighted"]


def _logsumexp(a: np.ndarray) -> float:
    m = float(np.max(a))
    if not math.isfinite(m):
        return m
    return m + math.log(float(np.sum(np.exp(a - m))))


def reweighted(model: Model, res: NestedResult, data: Data, rng: np.random.Generator, *,
               min_ess: float) -> NestedResult | None:
    """``res`` (a nested run of ``model``, or a result of this function, on readings that
    ``data`` extends) brought to the readings ``data`` by importance weights (see the module
    docstring), or None when the effective sample size of the new weights is below ``min_ess``
    (points) or no point has any weight left.

    ``rng``: draws of the integrated parameters (levels, noise sd) from their conditional
    given ``data``.  ``n_calls`` of the result is the number of points reweighted (one
    likelihood evaluation each); ``n_iter`` is 0.
    """
    if not min_ess >= 1:
        raise ValueError(f"reweighted: min_ess must be >= 1, got {min_ess}")
    inner = collapsed(model)
    like = inner if inner is not None else model
    cols = [list(model.names).index(k) for k in like.names]
    sampled = np.asarray(res.theta, dtype=float)[:, cols]
    old_w = np.asarray(res.log_w, dtype=float)
    live = old_w > -50.0  # points below e^-50 of the total weight cannot carry any
    log_l = np.full(len(old_w), -math.inf)
    log_l[live] = like.log_likelihood(sampled[live], data)
    with np.errstate(invalid="ignore"):
        log_r = np.where(live, log_l - np.asarray(res.log_l, dtype=float), -math.inf)
    lw = old_w + log_r
    log_mean = _logsumexp(lw)
    if not math.isfinite(log_mean):
        return None
    log_w = lw - log_mean
    q = np.exp(log_w)
    ess = float(1.0 / np.sum(q * q))
    if ess < min_ess:
        return None
    p = np.exp(old_w)
    heavy = q > 0
    ess_p = float(1.0 / np.sum(p * p))
    var_is = max(float(np.sum(q[heavy] ** 2 / p[heavy])) - 1.0, 0.0) / ess_p
    log_z = float(res.log_z) + log_mean
    with np.errstate(invalid="ignore"):
        information = float(np.sum(q[heavy] * (log_l[heavy] - log_z)))
    theta = inner.complete(sampled, data, rng) if inner is not None else sampled
    return dataclasses.replace(
        res, log_z=log_z, log_z_err=math.hypot(float(res.log_z_err), math.sqrt(var_is)),
        information=information, theta=theta, log_l=log_l, log_w=log_w,
        n_calls=int(live.sum()), n_iter=0)
