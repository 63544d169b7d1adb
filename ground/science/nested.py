"""Nested sampling over hypotheses (Skilling 2006), exact on likelihood plateaus.

Nested sampling turns the evidence ``Z = int L(theta) pi(theta) dtheta`` into a one-dimensional
integral over the enclosed prior mass ``X(lambda) = pi{L > lambda}`` (Skilling 2006, "Nested
sampling for general Bayesian computation", Bayesian Analysis 1, 833): ``Z = int_0^1 L(X) dX``.
Live points drawn uniformly from the prior under a hard constraint ``L > L*`` are removed from the
bottom; each removal shrinks the enclosed mass by a factor ``t ~ Beta(n, 1)`` (density
``n t^(n-1)``) when ``n`` points are live, so ``E[ln t] = -1/n`` and ``Var[ln t] = 1/n^2``; the
evidence is the weighted sum ``Z = sum_i L_i w_i`` with ``w_i = X_{i-1} - X_i`` and the posterior
weight of dead point ``i`` is ``p_i = L_i w_i / Z`` (Skilling 2006).

What the sampler needs of a model is the small interface :class:`Likelihood`: ``ndim``, the prior
transform ``from_unit`` (unit cube to parameters), ``log_likelihood(theta, data)`` and the
parameter ``names`` -- nestle's ``sample(loglikelihood, prior_transform, ndim)`` as one object.
For the two-level likelihood of :class:`ground.science.models.Model` (a reading is ``d_white`` or
``d_black`` plus Gaussian noise: Knuth, Erner & Frasso 2007, eq. 8) it also uses
:class:`TwoLevelLikelihood` (``inside``, ``reading_log_likelihoods``, ``max_log_likelihood``):
to stop on the highest plateau the data allow and to screen proposals reading by reading.

Plateaus (Fowlie, Handley & Su 2020)
------------------------------------
The light-sensor likelihood is piecewise constant: it depends only on which readings fall inside
the shape, so huge regions of hypotheses tie. A sampler that breaks ties arbitrarily with a fixed
live count, or accepts ``L >= L*``, mis-estimates the enclosed mass (Fowlie, Handley & Su 2020,
"Nested sampling with plateaus", arXiv:2010.13884; MNRAS 503, 1199, 2021). Here every point
carries, besides its likelihood, an independent uniform *label* ``m`` in [0, 1), and points are
ordered by ``(L, m)`` lexicographically. The extended likelihood has no ties, so nested sampling on
it is exact, and it is the same problem: the label has a uniform prior and does not enter ``L``.
Removing the ``q`` points tied on a plateau from ``n`` live ones one at a time then shrinks the
enclosed mass by ``E[ln(X_after / X_before)] = -sum_{j=0}^{q-1} 1 / (n - j)`` (Fowlie et al.
2020, their prescription for plateaus), not by the ``-q/n`` of a fixed live count.

* Removal: the ``q`` lowest points (in that order) are removed one at a time *without replacement*,
  the live count dropping ``n, n-1, ..., n-q+1``, each removal with its own compression ``t_i ~
  Beta(n_i, 1)`` -- Fowlie et al.'s prescription for a plateau of ``q`` tied points, which is
  dynamic nested sampling with a varying live count (Higson et al. 2019, Stat. Comput. 29, 891).
  Every dead point records its ``n_i``; all bookkeeping uses them.
* Replenishment: new points come from the exact constraint ``(L, m) > (L*, m*)``: ``L > L*``, or ``L
  == L*`` with a fresh label ``m > m*``. The second case keeps the part of a plateau that has not
  been removed yet (Fowlie et al. replenish from ``L > L*`` only, which is unbiased only to first
  order in ``1/k`` when ``k`` points remain above the plateau; with the labels the result stays
  exact when a plateau holds all but a handful of the live points, or all of them).
* Batches: each round removes the lowest points, as many whole likelihood levels as fit in
  ``ceil(batch * n)`` (default ``batch = 0.5``; at least the lowest level, whatever its size), then
  replenishes to ``n_live``. Only when one plateau holds every live point is it cut, by label. The
  live count runs ``n, ..., ~n/2`` and back; that costs about 4 % of efficiency against a constant
  ``n`` (variance ``1/(n ln 2)`` per nat for ``0.72 n`` dead points per nat) and removes the Python
  loop per dead point. ``batch=0`` removes exactly the lowest likelihood level per round (the
  textbook Fowlie et al. step). How many points a round removes may depend on the live likelihoods:
  removing the lowest points in order is valid whatever the stopping rule, because each removal's
  compression depends only on the count.

Constrained move: vectorized rejection sampling with a cache
------------------------------------------------------------
New points come from rejection sampling: batches of proposals uniform in a bound are evaluated in
one vectorized likelihood call and those above the threshold are accepted. Rejection sampling is
exact as long as the bound covers the whole constrained region, whatever its shape (broken up and
non-convex here, which defeats random walks).

* Bound: the unit cube (the prior, always safe) while the estimated enclosed mass is above
  ``cube_until`` (default 0.2: the cube's acceptance is then above ~20 %). Below that, a union of
  clusters of the live (and cached) points in unit-cube coordinates
  (:func:`ground.science.bounds.cluster_union`: recursive bisection after the multi-ellipsoid
  decomposition of Feroz, Hobson & Bridges 2009, each cluster's region the intersection of an
  ellipsoid, expanded by a bootstrap over ``n_boot = 5`` resamples and then by the volume factor
  ``enlarge = 1.15**ndim``, 15 % per axis, and a box pushed out by ``max(pad, 2/(k-1))`` of the
  points' extent per side, ``pad = 0.35``), clipped to the cube; see :mod:`ground.science.bounds`.
  The bound is rebuilt every round from the current points, so it adapts as the constrained
  region shrinks.
* Coverage guard: a fraction ``probe`` (default 10 %) of each batch is drawn from an outer bound
  (ellipsoid axes doubled, boxes pushed out by their extent); a probe outside the bound that still
  passes the threshold proves the bound misses part of the region: the cache is flushed, the
  ellipsoid enlargement is doubled and the box push too (to at least 0.25), a single cluster is used
  for the next two rounds, and ``NestedResult.n_bound_failures`` counts the event; after four
  failures in one round that round proposes from the whole prior (the cube). After each clean round
  the enlargement and push relax half-way (geometrically, resp. arithmetically) back to their
  defaults, so one hard phase of the run does not make the rest slow; the probes keep watching. (A
  bound that misses part of the region biases ``ln Z`` silently; the defaults were chosen so that
  ``ln Z`` is calibrated against the quadrature oracle, see tests/test_nested.py.)
* Cache: surplus accepted points are kept, with their labels. A point uniform in a covering bound
  and accepted above threshold ``T_i`` is, conditioned on being above a later ``T_j >= T_i``,
  uniform on the later constrained region, so cached points are re-checked against the new threshold
  and reused first in first out (valid while every bound used covers the region, which the guard
  checks).
* Staged likelihood (two-level models only): the readings the live points agree on are checked first
  and a proposal is dropped as soon as its accumulated loss proves it below threshold; the survivors
  get the model's own ``log_likelihood``, so values, and hence ties, are the model's. Any other
  :class:`Likelihood` (a :class:`~ground.science.models.Model` subclass with its own
  ``log_likelihood``, or any object with the interface) is evaluated whole, still vectorized.
* Adaptation: the batch size is the number of points still needed divided by the acceptance measured
  on the previous batch (times 1.3, at least 256, at most ``max_batch``).

Sensor models (a footprint, or inferred sensor parameters)
---------------------------------------------------------
The likelihood is continuous there (no plateaus).  An inferred level and an inferred noise sd are
integrated out analytically first (:mod:`ground.science.collapse`: a truncated Gaussian, an
incomplete gamma function, or a 24-point Gauss-Legendre rule in ``ln sigma`` for both), the
sampler runs on the remaining parameters, and each weighted point is then completed with draws
of the integrated ones from their exact conditional posterior; the evidence is the same.  Their
likelihood comes from additive per-reading statistics whose partial sums bound it from above, so
proposals are screened on stages of 2, 2, 4, 4, 8, ... readings (those the live points fit worst
first) and dropped as soon as the bound falls below the threshold; exact, like the two-level
screening.  Readings of a calibration patch (``Data.known_f``) enter with their known white
fraction; for a two-level model their likelihood is a constant, added to ``ln Z``.

Termination and error bar
-------------------------
The run stops when the remaining evidence is at most a fraction ``dlogz`` of the accumulated one,
``ln(1 + max(L_live) X / Z_dead) < dlogz`` (Skilling's termination rule), or as soon as every live
point sits on the highest plateau the data allow (every reading explained: ``L = sum_j max(lw_j,
lb_j)`` from :meth:`~ground.science.models.Model.reading_log_likelihoods`), where nothing can lie
above. The
final live points are then removed as dead points with counts ``n, n-1, ..., 1``; the last one also
takes the sliver of mass below it (its likelihood is a lower bound there), so the whole remaining
mass ``X`` is assigned. A region above a plateau that holds less than about one part in (proposals
drawn on that plateau) of its mass can be missed, as by any sampler.

``log_z`` uses the expected log-volumes ``ln X_i = -sum_{j<=i} 1/n_j`` and weights ``w_i = L_i
(X_{i-1} - X_i)`` (Skilling's rectangle rule). Because the live count varies, Skilling's
``sqrt(H/n)`` does not apply; ``log_z_err`` is the standard deviation of ``ln Z`` over ``n_sim``
simulated sets of shrinkage factors ``t_i ~ Beta(n_i, 1)`` (as in Higson et al. 2019), which is the
sampling distribution of nested sampling given the run's likelihood sequence. ``information`` is
Skilling's ``H = sum_i p_i ln(L_i / Z)`` in nats. Likelihoods are densities in reading units (the
readings are dimensionless light levels); parameters are in cm and degrees as in
:mod:`ground.science.models`.

Reproducibility: all randomness comes from one :class:`numpy.random.Generator` (``seed`` or
``rng``), so the same seed gives bit-identical results.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from ground.science.bounds import Region, cluster_union
from ground.science.collapse import collapsed
from ground.science.models import Data, Model

__all__ = [
    "Likelihood", "NestedResult", "TwoLevelLikelihood", "is_two_level", "log_z_from_counts",
    "run_nested",
]


class Likelihood(Protocol):
    """What :func:`run_nested` uses of a model: nestle's ``sample(loglikelihood,
    prior_transform, ndim)`` as one object.

    ``ndim``: number of parameters.  ``names``: their names (copied into the result).
    ``from_unit(u)``: the prior transform, points of the unit cube (n, ndim) to parameters
    (n, ndim), so that a uniform ``u`` is a draw from the prior.  ``log_likelihood(theta, data)``:
    ``ln L`` of each hypothesis (n,) given the readings (nats; no NaN, ``-inf`` allowed).
    """

    @property
    def ndim(self) -> int: ...  # pragma: no cover - protocol

    @property
    def names(self) -> Sequence[str]: ...  # pragma: no cover - protocol

    def from_unit(self, u: np.ndarray) -> np.ndarray: ...  # pragma: no cover - protocol

    def log_likelihood(self, theta: np.ndarray, data: Data) -> np.ndarray:
        ...  # pragma: no cover - protocol


class TwoLevelLikelihood(Likelihood, Protocol):
    """The plateau path: a :class:`Likelihood` whose ``ln L`` is the two-level one of
    :meth:`ground.science.models.Model.log_likelihood` (Knuth, Erner & Frasso 2007, eq. 8:
    ``ln L = sum_j [inside_j ln N(d_j; d_W, s) + (1 - inside_j) ln N(d_j; d_B, s)]``).

    ``inside(theta, x, y)``: bool (n, m), point j inside hypothesis i's shape.
    ``reading_log_likelihoods(value)``: (lw, lb), each (m,), the per-reading ``ln N`` on white and
    on black.  ``max_log_likelihood(data)``: ``sum_j max(lw_j, lb_j)``, the highest plateau.
    With them the sampler stops once every live point is on that plateau and screens proposals
    reading by reading (see the module docstring).  It takes this path only for a model whose
    class keeps ``Model.log_likelihood`` itself (:func:`is_two_level`), so the decomposition is
    known to be exact.
    """

    def inside(self, theta: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        ...  # pragma: no cover - protocol

    def reading_log_likelihoods(self, value: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ...  # pragma: no cover - protocol

    def max_log_likelihood(self, data: Data) -> float: ...  # pragma: no cover - protocol


def is_two_level(model: Likelihood) -> bool:
    """Does ``model`` use the two-level likelihood of :class:`ground.science.models.Model`
    (so that :class:`TwoLevelLikelihood`'s plateau path applies)?  Not with a sensor model
    (a footprint or inferred levels make the likelihood continuous)."""
    return (getattr(type(model), "log_likelihood", None) is Model.log_likelihood
            and getattr(model, "sensor", None) is None)


def _logsumexp(a: np.ndarray, axis: int | None = None) -> np.ndarray | float:
    """``ln sum exp(a)`` along ``axis``, stable for ``-inf`` entries."""
    a = np.asarray(a, dtype=float)
    m = np.max(a, axis=axis, keepdims=True)
    m = np.where(np.isfinite(m), m, 0.0)
    with np.errstate(divide="ignore"):
        out = np.log(np.sum(np.exp(a - m), axis=axis, keepdims=True)) + m
    if axis is None:
        return float(out.reshape(()))
    return np.squeeze(out, axis=axis)


def _log_widths(log_t: np.ndarray) -> np.ndarray:
    """Log prior-mass widths ``ln(X_{i-1} - X_i)`` from log shrinkage factors ``ln t_i``.

    ``log_t`` has shape (..., N); ``X_0 = 1`` and ``X_i = X_{i-1} t_i``.  The last point gets the
    whole remaining mass ``X_{N-1}`` (it bounds the likelihood of the sliver below it).
    """
    log_x = np.cumsum(log_t, axis=-1)
    log_x_prev = np.concatenate([np.zeros(log_t.shape[:-1] + (1,)), log_x[..., :-1]], axis=-1)
    with np.errstate(divide="ignore"):
        widths = log_x_prev + np.log(-np.expm1(log_t))
    widths[..., -1] = log_x_prev[..., -1]
    return widths


def log_z_from_counts(log_l: np.ndarray, n_live: np.ndarray) -> float:
    """``ln Z`` (nats) of a dead-point sequence with live counts ``n_live`` at each removal.

    Uses the expected log shrinkage ``E[ln t_i] = -1/n_i``.  Exposed so
    that tests can recompute the evidence with a different (e.g. naive, constant) live count.
    """
    log_l = np.asarray(log_l, dtype=float)
    widths = _log_widths(-1.0 / np.asarray(n_live, dtype=float))
    return float(_logsumexp(log_l + widths))


def weighted_quantile(values: np.ndarray, weights: np.ndarray, q: Sequence[float] | np.ndarray
                      ) -> np.ndarray:
    """Quantiles ``q`` (in [0, 1]) of ``values`` (n,) under ``weights`` (n,, any positive scale).

    Each point is spread over its weight on the cumulative axis and the quantile is linearly
    interpolated between point midpoints (the Hazen rule for weighted samples).
    """
    order = np.argsort(values, kind="stable")
    w = np.asarray(weights, dtype=float)[order]
    mid = (np.cumsum(w) - 0.5 * w) / w.sum()
    return np.interp(q, mid, np.asarray(values, dtype=float)[order])


@dataclass(frozen=True)
class NestedResult:
    """Outcome of :func:`run_nested`.

    Attributes:
        log_z: natural log of the evidence ``Z = int L pi dtheta`` (nats; likelihood densities in
            reading units).
        log_z_err: standard deviation of ``log_z`` from simulated shrinkage factors (nats).
        information: Skilling's information ``H`` (nats), the log prior-to-posterior compression.
        theta: dead points then final live points, shape (N, ndim), parameter units.
        log_l: their log-likelihoods, shape (N,), non-decreasing.
        log_w: normalized log posterior weights, shape (N,) (``logsumexp(log_w) == 0``).
        n_live_at: live count when each point was removed, shape (N,).
        n_calls: likelihood evaluations (hypotheses evaluated, including rejected proposals).
        n_iter: rounds of removal and replenishment.
        n_live: requested live points.
        names: parameter names.
        converged: False if ``max_calls`` stopped the run early.
        n_bound_failures: times the coverage guard found the bound too small (then enlarged).
    """

    log_z: float
    log_z_err: float
    information: float
    theta: np.ndarray
    log_l: np.ndarray
    log_w: np.ndarray
    n_live_at: np.ndarray
    n_calls: int
    n_iter: int
    n_live: int
    names: tuple[str, ...]
    converged: bool = True
    n_bound_failures: int = 0

    @property
    def weights(self) -> np.ndarray:
        """Normalized posterior weights, shape (N,), summing to 1."""
        return np.exp(self.log_w)

    @property
    def ess(self) -> float:
        """Kish effective sample size ``1 / sum w_i^2`` of the weighted points."""
        w = self.weights
        return float(1.0 / np.sum(w * w))

    def mean(self) -> np.ndarray:
        """Posterior mean of each parameter, shape (ndim,), parameter units."""
        return self.weights @ self.theta

    def sd(self) -> np.ndarray:
        """Posterior standard deviation of each parameter, shape (ndim,), parameter units."""
        w = self.weights
        mu = w @ self.theta
        var = w @ (self.theta - mu) ** 2
        return np.sqrt(np.maximum(var, 0.0))

    def quantile(self, q: float | Sequence[float]) -> np.ndarray:
        """Weighted posterior quantiles per parameter, shape (len(q), ndim) (or (ndim,)).

        Each weighted point is spread over its weight on the cumulative axis and the quantile is
        linearly interpolated between point midpoints (the Hazen rule for weighted samples).
        """
        qs = np.atleast_1d(np.asarray(q, dtype=float))
        if np.any((qs < 0) | (qs > 1)):
            raise ValueError(f"quantile: q must lie in [0, 1], got {q}")
        out = np.empty((len(qs), self.theta.shape[1]))
        for j in range(self.theta.shape[1]):
            out[:, j] = weighted_quantile(self.theta[:, j], self.weights, qs)
        return out[0] if np.ndim(q) == 0 else out

    def interval(self, level: float = 0.95) -> np.ndarray:
        """Equal-tailed credible interval per parameter, shape (ndim, 2): (low, high)."""
        if not 0 < level < 1:
            raise ValueError(f"interval: level must lie in (0, 1), got {level}")
        a = 0.5 * (1.0 - level)
        return self.quantile([a, 1.0 - a]).T

    def posterior_samples(
        self, k: int = 150, rng: np.random.Generator | int | None = None
    ) -> np.ndarray:
        """``k`` equally weighted posterior hypotheses, shape (k, ndim).

        Systematic resampling (one uniform offset, ``k`` evenly spaced positions on the weights'
        cumulative sum; Kitagawa 1996): each point appears ``floor(k w_i)`` or ``ceil(k w_i)``
        times, with less resampling noise than multinomial draws.  The rows are returned in a
        random order.  ``rng`` may be a Generator or a seed; ``None`` means seed 0 (deterministic).
        """
        if k < 1:
            raise ValueError(f"posterior_samples: k must be >= 1, got {k}")
        gen = rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng or 0)
        cdf = np.cumsum(self.weights)
        cdf /= cdf[-1]
        pos = (gen.random() + np.arange(k)) / k
        idx = np.minimum(np.searchsorted(cdf, pos, side="right"), len(cdf) - 1)
        return self.theta[gen.permutation(idx)]

    def summary(self) -> dict:
        """Plain-data summary (for logs): evidence, information, per-parameter mean and sd."""
        return {
            "log_z": self.log_z,
            "log_z_err": self.log_z_err,
            "information": self.information,
            "n_calls": self.n_calls,
            "n_iter": self.n_iter,
            "n_live": self.n_live,
            "ess": self.ess,
            "mean": dict(zip(self.names, map(float, self.mean()), strict=True)),
            "sd": dict(zip(self.names, map(float, self.sd()), strict=True)),
        }


class _OutOfCalls(Exception):
    """The likelihood-call budget ran out inside a draw."""


class _ConstrainedSampler:
    """Rejection sampler from ``{L > L*}`` in unit-cube coordinates, with a cache (see module)."""

    def __init__(
        self,
        model: Likelihood,
        data: Data,
        rng: np.random.Generator,
        *,
        enlarge: float,
        pad: float,
        n_boot: int,
        split: bool,
        probe: float,
        cube_until: float,
        max_batch: int,
        max_calls: int,
    ) -> None:
        self.model = model
        self.max_calls = max_calls
        self.data = data
        self.rng = rng
        self.d = model.ndim
        self.enlarge = enlarge
        self.pad = pad
        self.n_boot = n_boot
        self.split = split
        self.enlarge0 = enlarge
        self.pad0 = pad
        self.single_rounds = 0  # rounds left with a single cluster (after a failure)
        self.round_failures = 0
        self.probe = probe
        self.min_leaf = 2 * self.d + 2
        self.log_cube_until = math.log(cube_until) if cube_until > 0 else -math.inf
        self.max_batch = max_batch
        self.n_calls = 0
        self.n_failures = 0
        self.acceptance = 1.0
        self.region: Region | None = None
        self._flush()
        # staged evaluation for the two-level likelihood of ground.science.models.Model (see
        # _screen)
        self.staged = is_two_level(model) and len(data) >= 8
        if self.staged:
            lw, lb = model.reading_log_likelihoods(data.value)
            self.l_top = float(np.maximum(lw, lb).sum())
            self.loss_in = np.maximum(lw, lb) - lw  # loss against l_top if the point is inside
            self.loss_out = np.maximum(lw, lb) - lb
            self.order = np.arange(len(data))
        # staged evaluation for a likelihood that decreases with the residual sum of squares
        # (a sensor model): a partial sum over some readings bounds ln L from above
        self.ss_staged = (not self.staged and len(data) >= 8
                          and bool(getattr(model, "screens_by_stats", False)))
        if self.ss_staged:
            self._set_stages(np.arange(len(data)))

    def _full(self, theta: np.ndarray) -> np.ndarray:
        logl = np.asarray(self.model.log_likelihood(theta, self.data), dtype=float)
        if logl.shape != (len(theta),):
            raise ValueError(f"log_likelihood returned shape {logl.shape}, want ({len(theta)},)")
        if np.isnan(logl).any():
            raise ValueError("log_likelihood returned NaN")
        return logl

    def loglike(self, theta: np.ndarray, threshold: float = -math.inf) -> np.ndarray:
        """Log-likelihood of each hypothesis, or ``-inf`` where it is proven ``<= threshold``.

        Every hypothesis counts as one likelihood call.  For the two-level likelihood the
        readings are visited in stages (most decisive first) and a hypothesis is dropped as soon
        as its accumulated loss ``sum_j [max(lw_j, lb_j) - l_j]`` exceeds ``l_top - threshold``
        (plus a float margin); the survivors get the model's own ``log_likelihood``, so values
        and ties are exactly the model's.
        """
        self.n_calls += len(theta)
        if self.ss_staged and math.isfinite(threshold) and len(theta) >= 64:
            return self._screen_ss(theta, threshold)
        if not self.staged or not math.isfinite(threshold) or len(theta) < 64:
            return self._full(theta)
        budget = self.l_top - threshold + 1e-9 * (1.0 + abs(threshold))
        alive = np.arange(len(theta))
        loss = np.zeros(len(theta))
        m = len(self.order)
        start, step = 0, 3
        while start < m - step and len(alive):
            idx = self.order[start : start + step]
            ins = self.model.inside(theta[alive], self.data.x[idx], self.data.y[idx])
            loss[alive] += np.where(ins, self.loss_in[idx], self.loss_out[idx]).sum(axis=1)
            alive = alive[loss[alive] < budget]
            start += step
            step *= 2
        out = np.full(len(theta), -math.inf)
        if len(alive):
            out[alive] = self._full(theta[alive])
        return out

    def _set_stages(self, order: np.ndarray) -> None:
        """Readings in stages of 2, 2, 4, 4, 8, 8, ... in ``order`` (the last takes the rest)."""
        d = self.data
        cuts, start, k = [], 0, 0
        while start < len(order):
            step = 2 ** (1 + k // 2)
            cuts.append(order[start : start + step] if start + 2 * step < len(order)
                        else order[start:])
            start += len(cuts[-1])
            k += 1
        kf = d.known_f
        self.stages = [Data(d.x[c], d.y[c], d.value[c], None if kf is None else kf[c])
                       for c in cuts]

    def _screen_ss(self, theta: np.ndarray, threshold: float) -> np.ndarray:
        """``ln L`` by stages of readings, ``-inf`` where the statistics of the readings seen so
        far already prove ``ln L <= threshold`` (the model's cheap bound from them; exact)."""
        model: Any = self.model
        m = len(self.data)
        margin = 1e-9 * (1.0 + abs(threshold))
        alive = np.arange(len(theta))
        stats: np.ndarray | None = None
        out = np.full(len(theta), -math.inf)
        for stage in self.stages:
            part = model.screen_stats(theta[alive], stage)
            if stats is None:
                stats = part
            else:
                stats[alive] += part
            bound = model.log_likelihood_from_stats(theta[alive], stats[alive], m, bound=True)
            alive = alive[bound > threshold - margin]
            if not len(alive):
                return out
        assert stats is not None
        out[alive] = model.log_likelihood_from_stats(theta[alive], stats[alive], m)
        return out

    def _rank_readings(self, live_theta: np.ndarray, threshold: float) -> None:
        """Order readings so that those on which the live points agree come first."""
        if self.ss_staged and math.isfinite(threshold):
            # the readings the live points fit worst first: they reject most proposals
            r2 = self.model.residuals2(live_theta, self.data)  # type: ignore[attr-defined]
            self._set_stages(np.argsort(-r2.mean(axis=0), kind="stable"))
            return
        if not self.staged or not math.isfinite(threshold):
            return
        ins = self.model.inside(live_theta, self.data.x, self.data.y)
        p = ins.mean(axis=0)
        wrong = np.where(p >= 0.5, self.loss_out, self.loss_in)  # cost of the minority state
        score = np.minimum(p, 1.0 - p) - 1e-3 * np.minimum(wrong, 1e3)
        self.order = np.argsort(score, kind="stable")

    def _make_region(self, points: np.ndarray, log_x: float) -> Region | None:
        """The region to propose from, or None for the unit cube (the prior)."""
        if log_x > self.log_cube_until:
            return None
        if len(points) < self.min_leaf:
            return self.region  # too few points to trust a new bound: keep the previous one
        if self.round_failures >= 4:
            return None  # the bound keeps missing parts of the region: the prior for this round
        return cluster_union(points, self.rng, pad=self.pad, min_leaf=self.min_leaf,
                             split=self.split and self.single_rounds == 0,
                             enlarge=self.enlarge, n_boot=self.n_boot)

    def _failed(self) -> None:
        """Coverage failure: grow the bound, one cluster, flush the cache (see module doc)."""
        self.n_failures += 1
        self.round_failures += 1
        self.enlarge *= 2.0
        self.pad = max(2.0 * self.pad, 0.25)
        self.single_rounds = 2
        self._flush()

    def _relax(self) -> None:
        """A new round: after a clean round, let the bound settle back towards the defaults."""
        if self.round_failures == 0:
            self.enlarge = max(self.enlarge0, self.enlarge**0.5 * self.enlarge0**0.5)
            self.pad = max(self.pad0, 0.5 * (self.pad + self.pad0))
            self.single_rounds = max(0, self.single_rounds - 1)
        self.round_failures = 0

    def _flush(self) -> None:
        self.cu = np.empty((0, self.d))
        self.ct = np.empty((0, self.d))
        self.cl = np.empty(0)
        self.cm = np.empty(0)

    def draw(
        self, n: int, threshold: tuple[float, float], live_u: np.ndarray, log_x: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``n`` points uniform on ``{(L, label) > threshold}``: (u, theta, log_l, label).

        The order is lexicographic: ``L > L*``, or ``L == L*`` and ``label > label*``; labels
        are independent uniforms drawn with each proposal (see the module docstring).
        """
        lstar, mstar = threshold
        keep = (self.cl > lstar) | ((self.cl == lstar) & (self.cm > mstar))
        self.cu, self.ct, self.cl, self.cm = (a[keep] for a in (self.cu, self.ct, self.cl, self.cm))
        if n <= 0:
            return np.empty((0, self.d)), np.empty((0, self.d)), np.empty(0), np.empty(0)
        self._relax()
        pts = np.concatenate([live_u, self.cu]) if len(self.cu) else live_u
        self.region = self._make_region(pts, log_x)
        self._rank_readings(self.model.from_unit(live_u), lstar)
        while len(self.cl) < n:
            if self.n_calls >= self.max_calls:
                raise _OutOfCalls
            need = n - len(self.cl)
            size = int(min(self.max_batch, max(256, math.ceil(1.3 * need / self.acceptance))))
            region = self.region
            if region is None:
                u = self.rng.random((size, self.d))
            else:
                if self.probe > 0:
                    # coverage guard: probes from the outer region that fall outside the region
                    up = region.outer().sample(max(1, int(round(self.probe * size))), self.rng)
                    up = up[region.count(up) == 0]
                    if len(up):
                        lp = self.loglike(self.model.from_unit(up), lstar)
                        mp = self.rng.random(len(up))
                        if np.any((lp > lstar) | ((lp == lstar) & (mp > mstar))):
                            self._failed()
                            self.region = self._make_region(pts, log_x)
                            continue
                u = region.sample(size, self.rng)
            theta = self.model.from_unit(u)
            logl = self.loglike(theta, lstar)
            lab = self.rng.random(len(u))
            ok = (logl > lstar) | ((logl == lstar) & (lab > mstar))
            if region is not None and region.n > 1 and ok.any():
                idx = np.flatnonzero(ok)
                c = region.count(u[idx])
                ok[idx[self.rng.random(len(idx)) * c >= 1.0]] = False
            self.acceptance = max(int(ok.sum()) / size, 1e-5)  # per requested draw
            self.cu = np.concatenate([self.cu, u[ok]])
            self.ct = np.concatenate([self.ct, theta[ok]])
            self.cl = np.concatenate([self.cl, logl[ok]])
            self.cm = np.concatenate([self.cm, lab[ok]])
        out = self.cu[:n], self.ct[:n], self.cl[:n], self.cm[:n]
        self.cu, self.ct, self.cl, self.cm = self.cu[n:], self.ct[n:], self.cl[n:], self.cm[n:]
        return out


def _max_log_likelihood(model: Likelihood, data: Data) -> float | None:
    """Largest log-likelihood any hypothesis could reach (every reading explained), or None.

    Known only for models using the two-level likelihood (:func:`is_two_level`).
    """
    if not is_two_level(model):
        return None
    return model.max_log_likelihood(data)  # type: ignore[attr-defined]


def _make_rng(seed, rng) -> np.random.Generator:
    if rng is not None and seed is not None:
        raise ValueError("run_nested: give seed or rng, not both")
    if rng is not None:
        if not isinstance(rng, np.random.Generator):
            raise ValueError("run_nested: rng must be a numpy.random.Generator")
        return rng
    return np.random.default_rng(seed)


def run_nested(
    model: Likelihood,
    data: Data,
    *,
    n_live: int = 500,
    seed: int | Sequence[int] | None = None,
    rng: np.random.Generator | None = None,
    batch: float = 0.5,
    dlogz: float = 0.01,
    enlarge: float | None = None,
    pad: float = 0.35,
    n_boot: int = 5,
    split: bool = True,
    probe: float = 0.1,
    cube_until: float = 0.2,
    n_sim: int = 200,
    max_calls: int = 20_000_000,
    max_batch: int = 200_000,
) -> NestedResult:
    """Nested sampling of ``model``'s posterior given ``data`` (see the module docstring).

    Args:
        model: the hypotheses: any :class:`Likelihood` (prior transform, log-likelihood, ndim,
            names), e.g. a :class:`ground.science.models.Model` (uniform prior over its
            ``params``); the plateau path needs a :class:`TwoLevelLikelihood`.
        data: the readings.
        n_live: live points after each replenishment (>= 2).
        seed, rng: source of randomness (one of them); same seed, bit-identical result.
        batch: fraction of live points removed per round, in [0, 1); 0 removes the lowest
            likelihood level (all points tied there) per round.
        dlogz: stop when the remaining evidence could add at most ``dlogz`` nats to ``ln Z``.
        enlarge: volume factor on each bootstrap-expanded cluster ellipsoid (>= 1); default
            ``1.15**ndim`` (15 % per axis).
        pad: cluster box push per side, as a fraction of the points' extent per axis.
        n_boot: bootstrap resamples for each ellipsoid's expansion (0: none).
        split: allow more than one cluster.
        probe: fraction of each batch of proposals used as the coverage guard.
        cube_until: propose from the whole prior while the enclosed mass exceeds this.
        n_sim: simulated shrinkage sequences for ``log_z_err``.
        max_calls: stop (``converged=False``) after this many likelihood evaluations.
        max_batch: largest batch of proposals evaluated at once (memory: ``max_batch x m``).

    Returns:
        A :class:`NestedResult`.
    """
    if n_live < 2:
        raise ValueError(f"run_nested: n_live must be >= 2, got {n_live}")
    if not 0 <= batch < 1:
        raise ValueError(f"run_nested: batch must lie in [0, 1), got {batch}")
    if not dlogz > 0:
        raise ValueError(f"run_nested: dlogz must be > 0, got {dlogz}")
    if enlarge is None:
        enlarge = 1.15**model.ndim  # 15 % per axis: 1.52 in volume for 3 parameters, 1.75 for 4
    if not enlarge >= 1:
        raise ValueError(f"run_nested: enlarge must be >= 1 (a volume factor), got {enlarge}")
    if not pad >= 0:
        raise ValueError(f"run_nested: pad must be >= 0, got {pad}")
    if n_boot < 0:
        raise ValueError(f"run_nested: n_boot must be >= 0, got {n_boot}")
    if not 0 <= probe < 1:
        raise ValueError(f"run_nested: probe must lie in [0, 1), got {probe}")
    if n_sim < 2:
        raise ValueError(f"run_nested: n_sim must be >= 2, got {n_sim}")
    kw = dict(n_live=n_live, batch=batch, dlogz=dlogz, enlarge=enlarge, pad=pad, n_boot=n_boot,
              split=split, probe=probe, cube_until=cube_until, n_sim=n_sim, max_calls=max_calls,
              max_batch=max_batch)
    inner = collapsed(model) if isinstance(model, Model) else None
    if inner is not None:
        # an inferred level or noise sd integrated analytically (ground.science.collapse), then
        # drawn for every point from its conditional: same evidence, exact samples
        gen = _make_rng(seed, rng)
        res = run_nested(inner, data, rng=gen, **kw)
        return dataclasses.replace(res, theta=inner.complete(res.theta, data, gen),
                                   names=tuple(model.names))
    if is_two_level(model) and getattr(data, "known_f", None) is not None:
        # calibration-patch readings of a two-level model: their likelihood does not depend
        # on theta, so sample on the field's readings and add it as a constant
        th0 = np.zeros((1, model.ndim))
        const = float(model.log_likelihood(th0, data)[0]
                      - model.log_likelihood(th0, data.field_only())[0])
        res = run_nested(model, data.field_only(), seed=seed, rng=rng, **kw)
        return dataclasses.replace(res, log_z=res.log_z + const, log_l=res.log_l + const)
    gen = _make_rng(seed, rng)
    d = model.ndim
    sampler = _ConstrainedSampler(
        model,
        data,
        gen,
        enlarge=enlarge,
        pad=pad,
        n_boot=n_boot,
        split=split,
        probe=probe,
        cube_until=cube_until,
        max_batch=max_batch,
        max_calls=max_calls,
    )
    l_top = _max_log_likelihood(model, data)
    top_tol = 1e-9 * (1.0 + abs(l_top)) if l_top is not None else 0.0

    u = gen.random((n_live, d))
    theta = model.from_unit(u)
    logl = sampler.loglike(theta)
    lab = gen.random(n_live)

    dead_t: list[np.ndarray] = []
    dead_l: list[np.ndarray] = []
    dead_n: list[np.ndarray] = []
    threshold = (-math.inf, 0.0)
    log_x = 0.0
    log_z_dead = -math.inf
    n_iter = 0
    converged = True

    while True:
        if sampler.n_calls >= max_calls:
            converged = False
            break
        n_cur = len(logl)
        lmax = float(logl.max())
        if lmax == -math.inf:
            raise ValueError("run_nested: the likelihood is zero at every point drawn")
        if float(logl.min()) == lmax and l_top is not None and lmax >= l_top - top_tol:
            break  # every live point on the highest plateau the data allow: nothing is above
        if log_z_dead > -math.inf and np.logaddexp(0.0, lmax + log_x - log_z_dead) < dlogz:
            break
        order = np.lexsort((lab, logl))
        ls = logl[order]
        target = max(1, math.ceil(batch * n_cur))
        edges = np.flatnonzero(ls[1:] > ls[:-1]) + 1  # removing edges[j] points ends a level
        if len(edges) == 0:
            r = min(target, n_cur - 1)  # one plateau holds every live point: cut by label
        else:
            # whole likelihood levels only (a cut inside a plateau would make its remaining
            # part cost 1/(1 - m*) proposals per point); at least the lowest level
            below = edges[edges <= target]
            r = int(below[-1]) if len(below) else int(edges[0])
        idx = order[:r]
        counts = n_cur - np.arange(r)
        dead_t.append(theta[idx])
        dead_l.append(ls[:r])
        dead_n.append(counts)
        log_t = -1.0 / counts
        lx = log_x + np.cumsum(log_t)
        lx_prev = np.concatenate([[log_x], lx[:-1]])
        log_z_dead = float(
            np.logaddexp(log_z_dead, _logsumexp(ls[:r] + lx_prev + np.log(-np.expm1(log_t))))
        )
        log_x = float(lx[-1])
        threshold = (float(ls[r - 1]), float(lab[order[r - 1]]))
        keep = order[r:]
        u, theta, logl, lab = u[keep], theta[keep], logl[keep], lab[keep]
        try:
            nu, nt, nl, nm = sampler.draw(n_live - len(keep), threshold, u, log_x)
        except _OutOfCalls:
            converged = False
            break
        u = np.concatenate([u, nu])
        theta = np.concatenate([theta, nt])
        logl = np.concatenate([logl, nl])
        lab = np.concatenate([lab, nm])
        n_iter += 1

    # the final live points, removed with counts n, n-1, ..., 1 (the last takes the remainder)
    order = np.lexsort((lab, logl))
    n_cur = len(order)
    dead_t.append(theta[order])
    dead_l.append(logl[order])
    dead_n.append(n_cur - np.arange(n_cur))
    all_t = np.concatenate(dead_t)
    all_l = np.concatenate(dead_l)
    all_n = np.concatenate(dead_n).astype(float)

    log_wt = all_l + _log_widths(-1.0 / all_n)
    log_z = float(_logsumexp(log_wt))
    log_w = log_wt - log_z
    p = np.exp(log_w)
    finite = p > 0
    information = float(np.sum(p[finite] * (all_l[finite] - log_z)))

    # ln t with t ~ Beta(n, 1) is -E/n with E standard exponential; only points that carry
    # weight need their widths (the others still shrink the volume through the cumulative sum)
    log_t = -gen.standard_exponential((n_sim, len(all_n)), dtype=np.float32) / all_n.astype(
        np.float32
    )  # float32: the sums reach ~10 nats over ~1e4 terms, rounding ~1e-5 nats, fine for an sd
    cum = np.cumsum(log_t, axis=1)
    heavy = np.flatnonzero(log_w > -40.0)
    prev = cum[:, np.maximum(heavy - 1, 0)].astype(float)
    prev[:, heavy == 0] = 0.0
    with np.errstate(divide="ignore"):
        widths = prev + np.log(-np.expm1(log_t[:, heavy].astype(float)))
    if heavy[-1] == len(all_n) - 1:
        widths[:, -1] = prev[:, -1]  # the last point takes the whole remaining mass
    sim_log_z = _logsumexp(all_l[heavy] + widths, axis=1)
    log_z_err = float(np.std(sim_log_z, ddof=1))

    return NestedResult(
        log_z=log_z,
        log_z_err=log_z_err,
        information=information,
        theta=all_t,
        log_l=all_l,
        log_w=log_w,
        n_live_at=all_n.astype(int),
        n_calls=int(sampler.n_calls),
        n_iter=n_iter,
        n_live=n_live,
        names=tuple(model.names),
        converged=converged,
        n_bound_failures=sampler.n_failures,
    )
