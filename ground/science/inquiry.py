"""The inquiry engine: which reading to take next, and when to stop.

Candidate experiments are points of a grid over the part of the field the arm can reach, its
alignment randomly jittered at every step so that a mission considers many locations (Knuth,
Erner & Frasso 2007, "The Inquiry Engine").  Each candidate is scored by the entropy of its
predicted reading under the posterior (Loredo's maximum-entropy sampling, eq. 14), computed
exactly for the two-level mixture by :class:`ground.science.entropy.MixtureEntropy`, or with the
paper's
sample-and-histogram estimator.  The best coarse candidates are then refined on finer jittered
grids around them (coarse-to-fine search of the entropy map).

Criterion.  Maximum entropy (eq. 14) maximizes the information of a reading about all the
parameters jointly.  The stopping rule, however, asks for every parameter's marginal sd below a
tolerance; once the shape is found, the default ``hybrid`` criterion therefore switches to the
expected reduction of the tolerance-scaled marginal variances (law of total variance, exact for
the two-level mixture: :func:`variance_gain`).  It chooses cuts across the widest, most correlated
directions (shapes partly off the field) and saves readings; while searching, entropy is kept,
because the variance criterion alone probes unlikely far-off places (measured in
``ii bench measurements``: ``ours`` vs ``ours-entropy``).  The figures still show the entropy
map.

Hypotheses used for scoring.  The entropy needs only ``w``, the posterior probability that a
candidate is inside the shape, so it can use many more hypotheses than the K = 150 equally
weighted ones the paper draws (those are still produced for figures and logs):

* exact posterior samples drawn by rejection under the bound ``L_max = prod_i max(N(d_i; d_W),
  N(d_i; d_B))``, proposed from a box around the nested-sampling posterior mixed with the whole
  prior (defensive importance sampling, so a box too small cannot bias them); thousands of them
  represent small shapes well while the shape is still searched for, which K = 150 do not;
* if rejection yields too few samples within its budget, all weighted dead points of the
  nested-sampling run (typically thousands).

Utility with costs.  The score is ``gain - sum_k lambda_k cost_k(x, y)`` (gain: information in
nats, or the scaled variance reduction; cost in its own units; lambda in gain per unit), so arm
travel time or energy can be added (paper eq. 12: "other utility functions could be used")
without changing the core.

Stopping rule: every parameter's posterior sd below its tolerance (default 0.25 cm; an angle's
tolerance is the rotation that moves the shape's edge by that length), or a maximum number of
readings, or no candidate left with any expected information.

Lengths in cm, angles in degrees, information in nats, times in seconds.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np

from ground.records import CALIBRATION_COST, K_HYPOTHESES, SEARCH_SPACING_CM, SPACING_CM
from ground.science.entropy import (
    MixtureEntropy,
    expected_noise_entropy,
    histogram_entropy,
    mixture_information,
)
from ground.science.models import Data, Field, Model
from ground.science.nested import weighted_quantile
from ground.science.sensor import Patch

Reachable = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""``reachable(x_cm, y_cm) -> bool mask``: points the arm can put its sensor on."""

_CHUNK = 65_536  # hypotheses x points evaluated at once (temporaries stay in cache)


# ----------------------------------------------------------------------------------------------
# Costs (utility = information - sum lambda * cost)


@dataclass(frozen=True)
class CostContext:
    """What a cost may depend on: the sensor position now (cm, None before the first reading)
    and the number of readings taken so far."""

    position: tuple[float, float] | None = None
    n: int = 0


CostFunction = Callable[[np.ndarray, np.ndarray, CostContext], np.ndarray]


@dataclass(frozen=True)
class CostTerm:
    """One cost of an experiment: ``fn(x, y, context) -> (m,)`` in its own unit, and ``weight``
    (lambda, nats of information one unit of cost is worth)."""

    name: str
    fn: CostFunction
    weight: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.weight) and self.weight >= 0):
            raise ValueError(f"cost {self.name!r}: weight must be finite and >= 0")


def travel_distance(x: np.ndarray, y: np.ndarray, context: CostContext) -> np.ndarray:
    """Straight-line distance (cm) from the current sensor position to each candidate
    (0 before the first reading).  A simple stand-in for arm travel time."""
    x = np.asarray(x, dtype=float)
    if context.position is None:
        return np.zeros_like(x)
    px, py = context.position
    return np.hypot(x - px, np.asarray(y, dtype=float) - py)


# ----------------------------------------------------------------------------------------------
# Configuration


Estimator = Literal["exact", "histogram"]
Scoring = Literal["weighted", "resampled"]
Criterion = Literal["entropy", "variance", "hybrid"]
InformationTarget = Literal["all", "shape", "edge"]
SensorCriterion = Literal["information", "hybrid"]


@dataclass(frozen=True)
class InquiryConfig:
    """How candidates are made and scored.

    spacing_cm: coarse candidate grid spacing (cm), jittered every step.
    refine_levels, refine_factor, refine_top: after scoring the coarse grid, the ``refine_top``
        best candidates get a jittered local grid ``refine_factor`` times finer over their cell,
        ``refine_levels`` times (0 = the paper's single grid).
    estimator: ``exact`` (tabulated mixture entropy) or ``histogram`` (the paper's estimator).
    criterion: ``entropy`` (eq. 14: maximize the information of the reading), ``variance``
        (maximize the expected reduction of the posterior variances, each scaled by its
        tolerance: the stopping rule's own target; see :meth:`MixtureEntropy.learned_fraction`)
        or ``hybrid``: entropy while the shape is being searched for, variance once it is found
        (posterior probability > ``found_probability`` that some reading is inside the shape).
    found_probability: threshold of the ``hybrid`` switch (and of the search phase below).
    search_spacing_cm, search_refine_top: coarse spacing and refined candidates while the shape
        is still searched for (posterior probability <= ``found_probability`` that a reading so
        far is inside it) and no coarse candidate is inside it with probability
        ``search_max_w`` or more: the hunt for a small shape in the narrow holes left between
        black readings, whose best points a coarse grid misses (measured in ``ii bench
        measurements --seed 0``: a 1.05 cm circle took 177 readings with the 1 cm grid, 97 with
        these defaults, 47 with the 0.5 cm grid from the start of the search).  None: no
        separate search grid.  Used from the start of the search, the fine grid cost about 0.8
        readings per typical scene (seeds 0 and 7, 50 scenes each), hence ``search_max_w``.
    variance_power: p of the ``variance`` criterion's target ``sum_k (Var_k / tol_k^2)^p``
        (1: total scaled variance; larger p weighs the worst parameter more).
    stop_aware: in the ``variance`` criterion, an outcome after which every sd is below its
        tolerance counts as no variance left (see :func:`variance_gain`).
    scoring: ``weighted`` (rejection samples from the prior while possible, else all weighted
        dead points) or ``resampled`` (the K equally weighted posterior hypotheses, as the paper).
    k_hypotheses: K, the equally weighted posterior hypotheses for figures and logs (150).
    rejection_target, rejection_budget, rejection_min, rejection_defensive: rejection sampling
        wants ``rejection_target`` accepted samples for at most ``rejection_budget`` (proposal,
        reading) likelihood terms, proposing a fraction ``rejection_defensive`` from the whole
        prior and the rest from a box around the nested-sampling posterior; the accepted
        samples are used alone if their effective size is at least ``rejection_min``, else
        pooled with the weighted dead points.
    max_weight_points: cap on weighted dead points used for scoring (largest weights kept).
    histogram_bin_width, histogram_draws: the histogram estimator's bin width (reading units,
        default sigma) and readings simulated per hypothesis.
    min_information: stop as uninformative when no candidate expects more (nats).
    entropy_floor: with the ``variance`` criterion, only candidates whose expected information
        is at least this fraction of the best candidate's are chosen from: a lopsided cut (w far
        from 1/2) may promise more variance reduction for one step but tells less, and the
        readings a mission needs are its bits at the stop over its bits per reading (measured
        in ``ii bench measurements`` over seeds 0, 7, 9 and 11, 200 scenes: 0.17 +- 0.06 fewer
        readings per scene, paired, than no floor; 0.75 and 0.95 did no better on seeds 0
        and 7).  0: no floor.
    costs: cost terms of the utility (default none: pure information).
    calibration_cost: cost of a reading of a calibration reference patch, in field readings
        (:data:`ground.records.CALIBRATION_COST`, 1: the arm's time per reading is its move and
        settle either way, and the patches lie beside the field).  Under a sensor model with
        inferred parameters every candidate's score is its expected information per unit cost,
        ``information / cost_in_readings - sum_k lambda_k cost_k`` (a field reading costs 1),
        so a patch is read when it is worth ``calibration_cost`` field readings.
    information_points: under a sensor model (footprint or inferred parameters), the heaviest
        weighted posterior points the mutual information is computed from (at most).
    information_target: under a sensor model, what the mutual information is about: ``all``
        the parameters (the default), or ``shape``: the shape and the footprint, with the
        inferred levels and noise sd marginalized (:func:`predicted_information`), so that no
        reading is chosen for what it tells about the nuisance alone (a calibration patch then
        scores about 0), or ``edge``: the shape alone, the inferred footprint marginalized too
        (:func:`predicted_information`; on the ``calibrate`` bench's 12 scenes of seed 0 it
        took a median of 28.5 readings against the default's 27, bench ground
        ``calibrate-edge``).  The score is then that information plus
        ``nuisance_weight`` times
        the information about all the parameters (which the stopping rule's ``uninformative``
        test and the maps keep using): where the shape's information is nil everywhere the
        sensor's decides, and a patch keeps a small value.
    sensor_criterion: under a sensor model, ``information`` (every step the candidate of most
        mutual information per unit cost) or ``hybrid``: so while the shape is searched for;
        once it is found (posterior probability > ``found_probability`` that a field reading
        so far is inside it), among the candidates whose information is at least
        ``entropy_floor`` times the best's, the one of largest expected reduction of the
        shape's tolerance-scaled variances (:func:`sensor_variance_gain`, the stopping rule's
        own target; the levels, noise and footprint marginalized exactly).  Default
        ``information``: on the 6 ``calibrate`` scenes of seed 0 ``hybrid`` took 13 16 32 31
        41 16 readings against 12 15 30 31 50 16 (bench grounds ``calibrate-var`` and
        ``calibrate``), no better at the median, and on seed 1's first 3 16 35 136 against
        17 34 51 (the 136: a quarter circle in the field's corner).
    variance_nodes: reading-quadrature nodes per candidate of :func:`sensor_variance_gain`
        (at most; fewer when the predicted readings span fewer noise sds).
    calibrate_first: under a sensor model whose levels or noise are inferred, read every
        calibration patch once before the first field reading (in the order given), whatever
        its score: the readings of the search are then interpreted with the levels known to
        about one noise sd, which the greedy criterion, scoring a patch by its own information
        alone, does not value.  Default False: on the ``calibrate`` bench scenes 0-5 of seeds
        0 and 2 it took 29 15 34 38 28 16 and 21 37 31 49 46 28 readings against 42 17 28 28
        60 15 and 20 38 25 48 39 27 (372 against 387, every one covered), shorter on 4 scenes
        and longer on 8, the median worse on both seeds (bench ground ``calibrate-first``).
    calibrate_rounds: with ``calibrate_first``, how many times each patch is read before the
        field, the patches in turn (white, black, white, black for 2): two rounds tell the
        noise sd too (a reading of each patch alone tells only the levels).  On the
        ``calibrate`` bench's 12 scenes of seed 0 two rounds took 22 16 32 32 46 16 19 22 59 28
        69 19 readings (median 25, bench ground ``calibrate-first2``) against the default's
        36 15 42 31 29 16 19 25 81 24 67 15 (27): shorter on 4, longer on 6; on seed 100's
        scenes 0-5, 36 39 27 134 28 21 against 32 41 30 90 28 14 (median 32 against 31).
    """

    spacing_cm: float = SPACING_CM
    refine_levels: int = 2
    refine_factor: int = 4
    refine_top: int = 6
    estimator: Estimator = "exact"
    criterion: Criterion = "hybrid"
    found_probability: float = 0.9
    search_spacing_cm: float | None = SEARCH_SPACING_CM
    search_max_w: float = 0.3
    search_refine_top: int = 12
    variance_power: float = 1.0
    stop_aware: bool = True
    scoring: Scoring = "weighted"
    k_hypotheses: int = K_HYPOTHESES
    rejection_target: int = 4000
    rejection_budget: int = 3_000_000
    rejection_min: int = 1000
    rejection_defensive: float = 0.1
    max_weight_points: int = 6000
    histogram_bin_width: float | None = None
    histogram_draws: int = 1
    min_information: float = 1e-4
    entropy_floor: float = 0.85
    costs: tuple[CostTerm, ...] = ()
    calibration_cost: float = CALIBRATION_COST
    information_points: int = 1500
    information_target: InformationTarget = "all"
    nuisance_weight: float = 0.05
    sensor_criterion: SensorCriterion = "information"
    variance_nodes: int = 96
    calibrate_first: bool = False
    calibrate_rounds: int = 1

    def __post_init__(self) -> None:
        if not (math.isfinite(self.nuisance_weight) and self.nuisance_weight >= 0):
            raise ValueError(f"inquiry: nuisance_weight must be >= 0, got {self.nuisance_weight}")
        if self.sensor_criterion not in ("information", "hybrid"):
            raise ValueError(f"inquiry: sensor_criterion must be 'information' or 'hybrid', "
                             f"got {self.sensor_criterion!r}")
        if self.variance_nodes < 8:
            raise ValueError(f"inquiry: variance_nodes must be >= 8, got {self.variance_nodes}")
        if self.calibrate_rounds < 1:
            raise ValueError(f"inquiry: calibrate_rounds must be >= 1, got "
                             f"{self.calibrate_rounds}")
        if self.information_target not in ("all", "shape", "edge"):
            raise ValueError(f"inquiry: information_target must be 'all', 'shape' or 'edge', "
                             f"got {self.information_target!r}")
        if not (math.isfinite(self.calibration_cost) and self.calibration_cost > 0):
            raise ValueError(f"inquiry: calibration_cost must be > 0 readings, got "
                             f"{self.calibration_cost}")
        if self.information_points < 10:
            raise ValueError(f"inquiry: information_points must be >= 10, got "
                             f"{self.information_points}")
        if not (math.isfinite(self.spacing_cm) and self.spacing_cm > 0):
            raise ValueError(f"inquiry: spacing_cm must be > 0, got {self.spacing_cm}")
        if self.refine_levels < 0 or self.refine_factor < 2 or self.refine_top < 1:
            raise ValueError(
                "inquiry: refine_levels must be >= 0, refine_factor >= 2 and refine_top >= 1"
            )
        if self.estimator not in ("exact", "histogram"):
            raise ValueError(f"inquiry: estimator must be 'exact' or 'histogram', got "
                             f"{self.estimator!r}")
        if self.criterion not in ("entropy", "variance", "hybrid"):
            raise ValueError(f"inquiry: criterion must be 'entropy', 'variance' or 'hybrid', "
                             f"got {self.criterion!r}")
        if self.scoring not in ("weighted", "resampled"):
            raise ValueError(f"inquiry: scoring must be 'weighted' or 'resampled', got "
                             f"{self.scoring!r}")
        if self.search_spacing_cm is not None and not (
                math.isfinite(self.search_spacing_cm) and self.search_spacing_cm > 0):
            raise ValueError(f"inquiry: search_spacing_cm must be > 0 or None, got "
                             f"{self.search_spacing_cm}")
        if self.search_refine_top < 1:
            raise ValueError("inquiry: search_refine_top must be >= 1")
        if not (math.isfinite(self.variance_power) and self.variance_power > 0):
            raise ValueError(f"inquiry: variance_power must be > 0, got {self.variance_power}")
        if not (0.0 <= self.entropy_floor <= 1.0):
            raise ValueError(f"inquiry: entropy_floor must be in [0, 1], got "
                             f"{self.entropy_floor}")
        if self.k_hypotheses < 2:
            raise ValueError(f"inquiry: k_hypotheses must be >= 2, got {self.k_hypotheses}")

    def to_dict(self) -> dict:
        """Plain-data description (costs by name and weight)."""
        d = {k: getattr(self, k) for k in self.__dataclass_fields__ if k != "costs"}
        d["costs"] = [{"name": c.name, "weight": c.weight} for c in self.costs]
        return d


# ----------------------------------------------------------------------------------------------
# Candidates


def field_reachable(fld: Field) -> Reachable:
    """The default workspace: every point of the field."""
    return fld.contains


def _allowed(fld: Field, reachable: Reachable | None, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    ok = fld.contains(x, y)
    if reachable is not None and ok.any():
        r = np.asarray(reachable(x, y), dtype=bool)
        if r.shape != x.shape:
            raise ValueError(f"reachable must return a mask of shape {x.shape}, got {r.shape}")
        ok &= r
    return ok


def candidate_grid(
    fld: Field, spacing_cm: float, rng: np.random.Generator, reachable: Reachable | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Points of a square grid of ``spacing_cm`` over the field, alignment jittered uniformly
    within one cell, keeping only points in the field and reachable.  Returns (x, y) in cm."""
    if not spacing_cm > 0:
        raise ValueError(f"spacing_cm must be > 0, got {spacing_cm}")
    ox, oy = rng.random(2) * spacing_cm
    xs = np.arange(fld.x[0] + ox, fld.x[1] + 1e-12, spacing_cm)
    ys = np.arange(fld.y[0] + oy, fld.y[1] + 1e-12, spacing_cm)
    gx, gy = np.meshgrid(xs, ys, indexing="xy")
    gx, gy = gx.ravel(), gy.ravel()
    keep = _allowed(fld, reachable, gx, gy)
    return gx[keep], gy[keep]


def _local_grid(
    cx: np.ndarray, cy: np.ndarray, cell: float, factor: int, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """A jittered ``factor x factor`` grid of spacing ``cell / factor`` over the cell of side
    ``cell`` centred on each (cx, cy)."""
    fine = cell / factor
    off = (np.arange(factor) - (factor - 1) / 2) * fine
    jx, jy = (rng.random((2, len(cx))) - 0.5) * fine
    ux, uy = np.meshgrid(off, off, indexing="xy")
    x = (cx + jx)[:, None] + ux.ravel()[None, :]
    y = (cy + jy)[:, None] + uy.ravel()[None, :]
    return x.ravel(), y.ravel()


# ----------------------------------------------------------------------------------------------
# Hypotheses for scoring


@dataclass(frozen=True)
class ScoringSet:
    """Weighted hypotheses the entropy is computed from: ``theta`` (n, d), ``weights`` (n,)
    summing to 1, and where they came from (``rejection``, ``dead points`` or ``resampled``)."""

    theta: np.ndarray
    weights: np.ndarray
    source: str

    @property
    def effective_size(self) -> float:
        """Kish effective sample size 1 / sum w^2."""
        return float(1.0 / np.sum(self.weights**2))

    def centred(self, model: Model) -> np.ndarray:
        """``theta - mean`` (n, d), periodic parameters unwrapped around their circular mean."""
        st = posterior_stats(model, self.theta, self.weights)
        u = st.unwrap(self.theta)
        return u - self.weights @ u


def _accept(model: Model, theta: np.ndarray, data: Data, log_u: np.ndarray,
            pen_w: np.ndarray, pen_b: np.ndarray) -> tuple[np.ndarray, int]:
    """Indices of ``theta`` with ``log u < log L(theta) - log L_max``, and the number of
    (hypothesis, reading) pairs evaluated.

    ``pen_w``/``pen_b`` (m,) are each reading's log-likelihood loss (<= 0) if the point is white
    / black.  The partial sums only decrease, so a proposal is dropped as soon as it falls below
    its ``log u``: readings are visited in chunks and mostly few are needed.  Exact.
    """
    alive = np.arange(len(theta))
    acc = np.zeros(len(theta))
    m = len(data)
    j = 0
    step = 8
    cost = 0
    while j < m and len(alive):
        k = min(m, j + step)
        ins = model.inside(theta[alive], data.x[j:k], data.y[j:k])
        cost += ins.size
        acc[alive] += np.where(ins, pen_w[j:k], pen_b[j:k]).sum(axis=1)
        alive = alive[acc[alive] > log_u[alive]]
        j = k
        step = min(4 * step, 256)
    return alive, cost


def rejection_posterior(
    model: Model,
    data: Data,
    rng: np.random.Generator,
    *,
    target: int,
    budget: int,
    box: tuple[np.ndarray, np.ndarray] | None = None,
    defensive: float = 0.1,
) -> tuple[np.ndarray, np.ndarray]:
    """Posterior samples by rejection, with importance weights (at most ``target`` samples).

    Proposals ``u`` (unit-cube coordinates of the prior) come from the defensive mixture
    ``q = defensive * U(cube) + (1 - defensive) * U(box)`` (just the prior when ``box`` is
    None); one is accepted with probability ``L(theta) / L_max`` where ``L_max = prod_i
    max(N(d_i; d_W, s), N(d_i; d_B, s))`` bounds the likelihood (eq. 8), and carries the weight
    ``prior / q``.  The weighted samples represent the posterior exactly whatever the box (the
    cube component covers everything; a box that misses part of the posterior only makes the
    weights uneven).  ``budget`` caps the work: proposals times readings evaluated (a proposal
    is dropped at the first readings that rule it out, so most cost far fewer than all).

    Returns (theta (k, d), weights (k,) summing to 1); k may be 0.
    """
    d = model.ndim
    if box is None:
        lo, hi, frac = np.zeros(d), np.ones(d), 0.0
    else:
        lo = np.clip(np.asarray(box[0], float), 0.0, 1.0)
        hi = np.clip(np.asarray(box[1], float), 0.0, 1.0)
        if np.any(hi <= lo):
            raise ValueError("rejection_posterior: empty box")
        frac = 1.0 - float(defensive)
    vol = float(np.prod(hi - lo))
    if len(data):
        lw, lb = model.reading_log_likelihoods(data.value)
        best = np.maximum(lw, lb)
        pen_w, pen_b = lw - best, lb - best
    out_t: list[np.ndarray] = []
    out_w: list[np.ndarray] = []
    got, spent = 0, 0
    n = 20_000
    while got < target and spent < budget:
        u = rng.random((n, d))
        in_box_draw = rng.random(n) < frac
        u[in_box_draw] = lo + u[in_box_draw] * (hi - lo)
        theta = model.from_unit(u)
        if len(data):
            keep, cost = _accept(model, theta, data, np.log(rng.random(n)), pen_w, pen_b)
        else:
            keep, cost = np.arange(n), n
        spent += cost
        if len(keep):
            uk = u[keep]
            inside_box = np.all((uk >= lo) & (uk <= hi), axis=1)
            q = (1.0 - frac) + frac * inside_box / vol
            out_t.append(theta[keep])
            out_w.append(1.0 / q)
            got += len(keep)
    if not out_t:
        return np.empty((0, d)), np.empty(0)
    theta = np.concatenate(out_t)[:target]
    w = np.concatenate(out_w)[:target]
    return theta, w / w.sum()


def posterior_box(model: Model, theta: np.ndarray, weights: np.ndarray, *,
                  enlarge: float = 0.5, margin: float = 0.02
                  ) -> tuple[np.ndarray, np.ndarray]:
    """An axis-aligned box in unit-cube coordinates around posterior points: their extent,
    pushed out by ``enlarge`` times the extent plus ``margin`` on each side, clipped to the cube.
    A proposal region for :func:`rejection_posterior` (which stays exact if it is too small)."""
    u = model.to_unit(np.atleast_2d(theta)[np.asarray(weights) > 0])
    lo, hi = u.min(axis=0), u.max(axis=0)
    ext = hi - lo
    return np.clip(lo - enlarge * ext - margin, 0, 1), np.clip(hi + enlarge * ext + margin, 0, 1)


def top_weight_points(
    theta: np.ndarray, log_w: np.ndarray, max_points: int, mass: float = 1.0 - 1e-6
) -> tuple[np.ndarray, np.ndarray]:
    """The heaviest weighted points that hold ``mass`` of the posterior (at most ``max_points``).
    Returns (theta (k, d), weights (k,) renormalized)."""
    log_w = np.asarray(log_w, dtype=float)
    w = np.exp(log_w - np.max(log_w))
    w /= w.sum()
    order = np.argsort(w)[::-1]
    cum = np.cumsum(w[order])
    k = int(min(max_points, np.searchsorted(cum, mass) + 1, len(w)))
    idx = order[:k]
    ww = w[idx]
    return np.asarray(theta)[idx], ww / ww.sum()


# ----------------------------------------------------------------------------------------------
# Scoring


def inside_fraction(
    model: Model, theta: np.ndarray, weights: np.ndarray, x: np.ndarray, y: np.ndarray
) -> np.ndarray:
    """``w`` per candidate: the weighted fraction of hypotheses that put the point inside the
    shape, i.e. the posterior probability of a white reading there.  Shape (m,)."""
    theta = np.atleast_2d(theta)
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    return inside_moments(model, theta, weights, x, y)[0]


def variance_gain(
    w: np.ndarray, delta: np.ndarray, second: np.ndarray, total: np.ndarray,
    scale: np.ndarray, learned: np.ndarray, power: float = 1.0, stop_aware: bool = False,
) -> np.ndarray:
    """Expected decrease of ``J = sum_k (Var_k / scale_k^2)^power`` from one reading, per candidate.

    The reading splits the posterior into the hypotheses that put the point inside (weight
    ``w``, moments ``delta``, ``second``) and the rest (``total`` = sum_i w_i c_ik^2 is each
    parameter's variance).  Noiseless, the posterior variance becomes the inside group's with
    probability w and the outside group's otherwise; a noisy reading moves it only the fraction
    ``learned`` (see :meth:`MixtureEntropy.learned_fraction`) of the way, which is exact in
    expectation for ``power = 1`` (law of total variance).

    ``stop_aware``: the stopping rule's own target.  An outcome after which every sd is below
    its scale (the mission stops) counts ``J = 0``: the reading is worth all the variance it
    leaves unfinished, so a reading that may end the mission beats one that merely shrinks it.
    Returns shape (m,), >= 0 for power 1.
    """
    ok = (w > 0) & (w < 1)
    wi = np.where(ok, w, 0.5)
    tot = total[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        var_in = second / wi - (delta / wi) ** 2
        var_out = (tot - second) / (1 - wi) - (delta / (1 - wi)) ** 2
    var_in = tot + learned * (np.maximum(var_in, 0.0) - tot)
    var_out = tot + learned * (np.maximum(var_out, 0.0) - tot)
    s2 = (np.asarray(scale, dtype=float) ** 2)[:, None]
    now, j_in, j_out = (np.sum((v / s2) ** power, axis=0) for v in (tot, var_in, var_out))
    if stop_aware:
        j_in = np.where(np.all(var_in < s2, axis=0), 0.0, j_in)
        j_out = np.where(np.all(var_out < s2, axis=0), 0.0, j_out)
    return np.where(ok, now - (wi * j_in + (1 - wi) * j_out), 0.0)


def inside_moments(
    model: Model,
    theta: np.ndarray,
    weights: np.ndarray,
    x: np.ndarray,
    y: np.ndarray,
    centred: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    """``w`` (m,) as :func:`inside_fraction`, and, given ``centred = theta - mu`` (n, d)
    (periodic parameters unwrapped), the first and second moments of each parameter over the
    hypotheses that put the point inside: ``delta = sum_i w_i c_ik [inside]`` and
    ``second = sum_i w_i c_ik^2 [inside]``, each (d, m).  One pass over hypotheses x
    candidates, in cache-sized chunks."""
    theta = np.atleast_2d(theta)
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    w = np.zeros(len(x))
    delta = second = None
    if centred is not None:
        delta = np.zeros((theta.shape[1], len(x)))
        second = np.zeros((theta.shape[1], len(x)))
    step = max(1, _CHUNK // max(len(x), 1))
    for i in range(0, len(theta), step):
        ins = model.inside(theta[i : i + step], x, y).astype(float)
        wt = weights[i : i + step]
        w += wt @ ins
        if centred is not None:
            cw = centred[i : i + step] * wt[:, None]
            delta += cw.T @ ins
            second += (cw * centred[i : i + step]).T @ ins
    return np.clip(w, 0.0, 1.0), delta, second


@dataclass(frozen=True)
class Scored:
    """Scores of candidates, all shape (m,): ``w``; entropy h (nats); information h - h_noise
    (nats); ``gain``, the criterion (information for ``entropy``, expected scaled variance
    reduction for ``variance``); total cost (already multiplied by lambda, in gain units) and
    score = gain - cost."""

    x: np.ndarray
    y: np.ndarray
    w: np.ndarray
    entropy: np.ndarray
    information: np.ndarray
    gain: np.ndarray
    cost: np.ndarray
    score: np.ndarray


def score_candidates(
    model: Model,
    scoring: ScoringSet,
    x: np.ndarray,
    y: np.ndarray,
    config: InquiryConfig,
    rng: np.random.Generator,
    context: CostContext,
    table: MixtureEntropy | None = None,
    scale: np.ndarray | None = None,
    centred: np.ndarray | None = None,
) -> Scored:
    """Score candidate points (x, y) (cm) by eq. 14 with the configured estimator and costs.

    For ``criterion="variance"``, ``scale`` (d,) is the tolerance per parameter (default 1) and
    ``centred`` is ``scoring.centred(model)`` (computed here if not given).
    """
    table = table or MixtureEntropy(model.levels)
    if config.criterion == "variance" and centred is None:
        centred = scoring.centred(model)
    elif config.criterion != "variance":
        centred = None
    w, delta, second = inside_moments(model, scoring.theta, scoring.weights, x, y, centred)
    if config.estimator == "exact":
        h = table(w)
    else:
        h = np.empty(len(x))
        step = max(1, _CHUNK // max(len(scoring.theta), 1))
        for i in range(0, len(x), step):
            ins = model.inside(scoring.theta, x[i : i + step], y[i : i + step])
            h[i : i + step] = histogram_entropy(
                ins, model.levels, rng, weights=scoring.weights,
                draws=config.histogram_draws, bin_width=config.histogram_bin_width,
            )
    info = h - table.noise_entropy
    if delta is None or second is None or centred is None:
        gain = info
    else:
        sc = np.ones(len(delta)) if scale is None else np.asarray(scale, dtype=float)
        total = scoring.weights @ centred**2
        gain = variance_gain(w, delta, second, total, sc, table.learned_fraction(w),
                             config.variance_power, config.stop_aware)
    cost = total_cost(config, x, y, context)
    return Scored(x, y, w, h, info, gain, cost, gain - cost)


_MI_CHUNK = 1 << 19  # hypotheses x candidates of predicted readings held at once


def predicted_information(model: Model, theta: np.ndarray, weights: np.ndarray, x: np.ndarray,
                          y: np.ndarray, known_f: np.ndarray | None = None, *,
                          target: InformationTarget = "all"
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Entropy of the predicted reading and its mutual information with the parameters (nats),
    per candidate point (m,), under ``model``'s sensor model.

    Each weighted hypothesis ``theta`` (n, d) predicts ``N(d_B + (d_W - d_B) f, sigma)`` at a
    point (its own inferred sensor values; :meth:`~ground.science.models.Model.predict`), so the
    predicted reading is a mixture of n Gaussians and the information is
    :func:`ground.science.entropy.mixture_information` of it.  ``known_f`` (m,): the known white
    fraction of a calibration-patch candidate (1 or 0; NaN for a field point), where the
    prediction is ``d_W`` or ``d_B`` of each hypothesis.

    ``target="shape"``: the information about the shape and the footprint only, the inferred
    levels and noise sd marginalized, ``I(d; shape) = H[p(d)] - E_shape H[p(d | shape)]``.
    Given a hypothesis' shape and footprint (white fraction ``f``), the reading ``d_B + (d_W -
    d_B) f + noise`` is linear in the levels, so ``p(d | shape)`` has the variance ``E[sigma^2]
    + (1 - f)^2 Var d_B + f^2 Var d_W + 2 f (1 - f) Cov(d_W, d_B)``, the levels' (co)variances
    given the shape taken from the posterior points as those of a Gaussian
    (:func:`_level_covariance`), and its entropy is taken as that of a Gaussian of this
    variance (an upper bound, so the information is at worst understated).  Information is
    clipped at 0 (nats).

    ``target="edge"``: the information about the shape alone, the inferred footprint
    marginalized as well: given the shape, ``f`` varies with the footprint's FWHM ``p`` by
    about ``f_p (p - E[p | shape])`` (``f_p``: the derivative of each hypothesis' ``f`` in its
    FWHM, by central differences of :data:`_EDGE_DP_CM`), so ``p(d | shape)`` has the variance
    ``E[sigma^2] + g C g`` with ``g = (f, 1 - f, (d_W - d_B) f_p)`` and ``C`` the conditional
    covariance of ``(d_white, d_black, psf_fwhm)`` given the shape (a known one has variance
    0); its entropy again the Gaussian's.  The readings it values locate the edge whatever the
    footprint (``f_p`` is 0 where a hypothesis puts the edge), not those that tell the
    footprint's width.
    """
    theta = np.atleast_2d(np.asarray(theta, dtype=float))
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    dw, db, sig, _ = model.sensor_values(theta)
    inferred = set(model.sensor.inferred) if model.sensor is not None else set()
    edge = target == "edge" and "psf_fwhm" in inferred
    marginal = edge or (target in ("shape", "edge") and bool(
        {"d_white", "d_black", "sigma"} & inferred))
    if marginal:
        w = np.asarray(weights, dtype=float) / np.sum(weights)
        if edge:
            c3 = _nuisance_covariance(model, theta, w, ("d_white", "d_black", "psf_fwhm"),
                                      ("d_white", "d_black", "sigma", "psf_fwhm"))
            (var_w, cov), (_, var_b) = c3[:2, :2]
        else:
            (var_w, cov), (_, var_b) = _level_covariance(model, theta, w)
        s2 = np.broadcast_to(np.asarray(sig, dtype=float).reshape(-1) ** 2, (len(theta),))
        noise2 = float(w @ s2)
    h = np.empty(len(x))
    info = np.empty(len(x))
    step = max(1, _MI_CHUNK // max(len(theta), 1))
    for i in range(0, len(x), step):
        sl = slice(i, i + step)
        kf = None if known_f is None else np.asarray(known_f, dtype=float)[sl]
        if not marginal:
            h[sl], info[sl] = mixture_information(model.predict(theta, x[sl], y[sl], kf), sig,
                                                   weights)
        else:
            f = model.white_fraction(theta, x[sl], y[sl], kf)
            h[sl] = mixture_information(db + (dw - db) * f, sig, weights)[0]
            v = noise2 + (1.0 - f) ** 2 * var_b + f * f * var_w + 2.0 * f * (1.0 - f) * cov
            if edge:
                gp = (dw - db) * _footprint_slope(model, theta, x[sl], y[sl], kf)
                v = v + gp * (2.0 * f * c3[0, 2] + 2.0 * (1.0 - f) * c3[1, 2] + gp * c3[2, 2])
            cond = w @ (0.5 * np.log(2.0 * math.pi * math.e * np.maximum(v, 1e-300)))
            info[sl] = np.maximum(h[sl] - cond, 0.0)
    return h, info


def _level_covariance(model: Model, theta: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The covariance (2, 2) of ``(d_white, d_black)`` given the other parameters except the
    noise sd (shape, footprint), reading units^2: the weighted posterior covariance's Schur
    complement ``S_LL - S_LS S_SS^-1 S_SL`` (the conditional covariance of a Gaussian; a
    known level has variance 0).  ``theta`` (n, d) and weights ``w`` (n,) summing to 1."""
    return _nuisance_covariance(model, theta, w, ("d_white", "d_black"),
                                ("d_white", "d_black", "sigma"))


_EDGE_DP_CM = 0.05  # FWHM step (cm) of the footprint slope's central differences


def _footprint_slope(model: Model, theta: np.ndarray, x: np.ndarray, y: np.ndarray,
                     known_f: np.ndarray | None) -> np.ndarray:
    """``df/dp`` (n, m), 1/cm: each hypothesis' white fraction's derivative in its footprint's
    FWHM ``p`` by central differences of :data:`_EDGE_DP_CM` (one-sided at ``p`` = 0; 0 on a
    calibration patch)."""
    col = model.names.index("psf_fwhm")
    lo, hi = theta.copy(), theta.copy()
    lo[:, col] = np.maximum(theta[:, col] - _EDGE_DP_CM, 0.0)
    hi[:, col] = theta[:, col] + _EDGE_DP_CM
    step = (hi[:, col] - lo[:, col])[:, None]
    return (model.white_fraction(hi, x, y, known_f) - model.white_fraction(lo, x, y, known_f)
            ) / step


def _nuisance_covariance(model: Model, theta: np.ndarray, w: np.ndarray,
                         nuisance: tuple[str, ...], free: tuple[str, ...]) -> np.ndarray:
    """The covariance (k, k) of the parameters named ``nuisance`` given every parameter not in
    ``free`` (their units squared; a name the model knows has variance 0): the weighted
    posterior covariance's Schur complement ``S_LL - S_LS S_SS^-1 S_SL`` (the conditional
    covariance of a Gaussian).  ``theta`` (n, d) and weights ``w`` (n,) summing to 1."""
    names = model.names
    lev = [names.index(k) if k in names else -1 for k in nuisance]
    other = [i for i, k in enumerate(names) if k not in free]
    rows = [i for i in lev if i >= 0]
    c = theta - w @ theta
    cov = (c * w[:, None]).T @ c
    out = np.zeros((len(nuisance), len(nuisance)))
    if not rows:
        return out
    s_ll = cov[np.ix_(rows, rows)]
    s_ls = cov[np.ix_(rows, other)]
    s_ss = cov[np.ix_(other, other)]
    cond = s_ll - s_ls @ np.linalg.lstsq(s_ss, s_ls.T, rcond=1e-12)[0]
    cond = 0.5 * (cond + cond.T)
    np.fill_diagonal(cond, np.maximum(np.diag(cond), 0.0))
    keep = [j for j, i in enumerate(lev) if i >= 0]
    out[np.ix_(keep, keep)] = cond
    return out


_BOUND_BATCH = 16  # candidates scored exactly per round of :func:`bounded_information`
_BOUND_SLACK = 1e-3  # nats added to the Gaussian bound: the mixture entropy's numerical error


def bounded_information(model: Model, theta: np.ndarray, weights: np.ndarray, x: np.ndarray,
                        y: np.ndarray, bound_score: Callable[[np.ndarray], np.ndarray],
                        exact_top: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`predicted_information` (target ``all``) computed exactly only where it can
    matter: (entropy, information, exact), each (m,), nats (``exact``: bool).

    The predicted reading at candidate j has the variance ``V_j = Var_i(mu_ij) + E_i[sigma_i^2]``
    (law of total variance) and no density of that variance has more entropy than the
    Gaussian's, so ``H_j <= 0.5 ln(2 pi e V_j)`` (Cover & Thomas, thm 8.6.5), plus
    ``_BOUND_SLACK`` (1e-3 nats) for the mixture entropy's own numerical error.  Candidates are
    scored exactly (:func:`ground.science.entropy.mixture_information`) in batches of
    ``_BOUND_BATCH``, highest bound first, until the ``exact_top``-th best exact score
    ``bound_score(information)`` is at least the bound of every candidate left: then the
    ``exact_top`` best candidates, and so the best one, are those of scoring all of them (up to
    ties within the slack).  The others keep the bound as their entropy and information (an
    upper bound, below the best exact scores).  ``bound_score`` maps information (m,) to score
    (m,) and must be increasing in it (information per unit cost minus the cost)."""
    theta = np.atleast_2d(np.asarray(theta, dtype=float))
    w = np.asarray(weights, dtype=float)
    w = w / w.sum()
    sig = np.asarray(model.sensor_values(theta)[2], dtype=float).reshape(-1)
    sig = np.broadcast_to(sig if sig.size > 1 else sig[0], (len(theta),))
    mu = model.predict(theta, np.asarray(x, dtype=float), np.asarray(y, dtype=float))
    mean = w @ mu
    var = w @ (mu - mean) ** 2 + float(w @ (sig * sig))
    noise = expected_noise_entropy(sig, w)
    h = 0.5 * np.log(2.0 * math.pi * math.e * np.maximum(var, 1e-300)) + _BOUND_SLACK
    ub = bound_score(h - noise)
    order = np.argsort(-ub, kind="stable")
    exact = np.zeros(len(h), dtype=bool)
    done = 0
    while done < len(order):
        take = order[done : done + _BOUND_BATCH]
        h[take] = mixture_information(mu[:, take], sig, w)[0]
        exact[take] = True
        done += len(take)
        sc = np.sort(bound_score(h - noise)[exact])
        if done < len(order) and len(sc) >= exact_top and sc[-exact_top] >= ub[order[done]]:
            break
    return h, h - noise, exact


def score_information(model: Model, scoring: ScoringSet, x: np.ndarray, y: np.ndarray,
                      config: InquiryConfig, context: CostContext, *, cost_readings: float = 1.0,
                      known_f: np.ndarray | None = None, exact_top: int = 0) -> Scored:
    """Score candidates by their mutual information per unit cost (:func:`predicted_information`):
    ``gain / cost_readings - sum_k lambda_k cost_k`` (``cost_readings``: the reading's
    cost in field readings, ``config.calibration_cost`` for a patch); ``gain`` is the
    information about all the parameters, or with ``config.information_target="shape"`` the
    shape's plus ``config.nuisance_weight`` times it (``information`` stays all of it).
    ``w`` is the posterior probability that the point is inside the shape (0 for a patch).
    ``exact_top`` > 0 (field candidates, target ``all``): only the candidates that can be among
    the ``exact_top`` best are scored exactly, the others get an upper bound
    (:func:`bounded_information`); 0: every one exactly."""
    shape = config.information_target in ("shape", "edge")
    cost = total_cost(config, x, y, context)
    if exact_top > 0 and not shape and known_f is None and len(x) > _BOUND_BATCH:
        h, info, _ = bounded_information(model, scoring.theta, scoring.weights, x, y,
                                         lambda i: i / cost_readings - cost, exact_top)
    else:
        h, info = predicted_information(model, scoring.theta, scoring.weights, x, y, known_f,
                                        target=config.information_target)
    gain = info
    if shape:  # the shape's information, the sensor's a little; the stop looks at all of it
        sig = np.asarray(model.sensor_values(scoring.theta)[2], dtype=float).reshape(-1)
        wts = scoring.weights / scoring.weights.sum()
        info = np.maximum(h - expected_noise_entropy(sig if sig.size > 1 else sig[0], wts), 0.0)
        gain = gain + config.nuisance_weight * info
    if known_f is None:
        w = inside_moments(model, scoring.theta, scoring.weights, x, y)[0]
    else:
        w = np.zeros(len(x))
    return Scored(x, y, w, h, info, gain, cost, gain / cost_readings - cost)


_VG_CANDIDATES = 8  # candidates whose hypotheses x reading nodes are held at once


def sensor_variance_gain(model: Model, theta: np.ndarray, weights: np.ndarray, x: np.ndarray,
                         y: np.ndarray, scale: np.ndarray, *, known_f: np.ndarray | None = None,
                         nodes: int = 96, stop_aware: bool = True) -> np.ndarray:
    """Expected decrease of ``J = sum_k Var_k / scale_k^2`` over the shape's parameters k (the
    model's own, not its sensor's) from one reading at each candidate (m,), under ``model``'s
    sensor model (dimensionless: variances in units of their tolerances squared).

    Each weighted hypothesis ``theta`` (n, d) predicts ``N(d; mu_ij, sigma_i)`` at candidate j
    (:meth:`~ground.science.models.Model.predict`: its own levels, noise sd and footprint, so
    these are marginalized exactly).  After a reading d the hypotheses' weights become
    ``w_i N(d; mu_ij, sigma_i) / p_j(d)``; ``J(d)`` is computed from those weights' first and
    second moments of the centred shape parameters, and its expectation over the predictive
    ``p_j(d)`` by the trapezoid rule on ``nodes`` readings from 5 of the largest sds below the
    smallest mean to 5 above the largest (a step of at most ~1.5 of the smallest sd is
    spectrally accurate for sums of Gaussians; the nodes' mass renormalizes it).
    ``stop_aware``: an outcome after which every shape sd is below its ``scale`` counts
    ``J = 0`` (the mission stops there), as :func:`variance_gain`.  ``known_f``: a calibration
    patch's known white fraction per candidate (NaN for a field point).  ``scale`` (d,): the
    stopping rule's tolerance per parameter (model units).  Returns the gain (m,), >= 0 up to
    quadrature error for ``stop_aware=False`` (law of total variance).
    """
    theta = np.atleast_2d(np.asarray(theta, dtype=float))
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    w = np.asarray(weights, dtype=float)
    w = w / w.sum()
    nuisance = {p.name for p in model.sensor_params}
    shape = [i for i, k in enumerate(model.names) if k not in nuisance]
    st = posterior_stats(model, theta, w, intervals=False)
    u = st.unwrap(theta)[:, shape]
    c = u - w @ u
    s2 = np.asarray(scale, dtype=float)[shape] ** 2
    j_now = float(np.sum((w @ (c * c)) / s2))
    sig = np.asarray(model.sensor_values(theta)[2], dtype=float).reshape(-1)
    inv = 1.0 / np.broadcast_to(sig if sig.size > 1 else sig[0], (len(theta),))
    sig_max = 1.0 / float(inv.min())
    # rows: the predictive's density, then each shape parameter's first and second moment
    a = np.concatenate([w[None, :], (w[:, None] * c).T, (w[:, None] * c * c).T])
    k = len(shape)
    gain = np.empty(len(x))
    norm = (inv / math.sqrt(2.0 * math.pi))[:, None, None]
    for i0 in range(0, len(x), _VG_CANDIDATES):
        sl = slice(i0, i0 + _VG_CANDIDATES)
        kf = None if known_f is None else np.asarray(known_f, dtype=float)[sl]
        mu = model.predict(theta, x[sl], y[sl], kf)  # (n, mc)
        mc = mu.shape[1]
        lo = mu.min(axis=0) - 5.0 * sig_max
        hi = mu.max(axis=0) + 5.0 * sig_max
        # a step of at most 0.75 of the smallest sd (the trapezoid rule's error on a Gaussian
        # is ~exp(-2 pi^2 sd^2 / step^2)), at most ``nodes``
        g_n = int(min(nodes, max(16, math.ceil(float(np.max(hi - lo)) * inv.max() / 0.75) + 1)))
        g = np.linspace(0.0, 1.0, g_n)
        d = lo[:, None] + (hi - lo)[:, None] * g[None, :]  # (mc, G)
        dens = d[None, :, :] - mu[:, :, None]
        dens *= inv[:, None, None]
        np.square(dens, out=dens)
        dens *= -0.5
        np.exp(dens, out=dens)
        dens *= norm
        mom = (a @ dens.reshape(len(theta), -1)).reshape(1 + 2 * k, mc, g_n)
        p = np.maximum(mom[0], 1e-300)
        m1 = mom[1: 1 + k] / p
        var = np.maximum(mom[1 + k:] / p - m1 * m1, 0.0)  # (k, mc, G)
        j_d = np.sum(var / s2[:, None, None], axis=0)
        if stop_aware:
            j_d = np.where(np.all(var < s2[:, None, None], axis=0), 0.0, j_d)
        mass = p * ((hi - lo) / (g_n - 1))[:, None]
        mass[:, [0, -1]] *= 0.5
        gain[sl] = j_now - np.sum(mass * j_d, axis=1) / np.sum(mass, axis=1)
    return gain


def calibration_informs(model: Model) -> bool:
    """Can a calibration-patch reading inform ``model``: does its sensor model infer a level or
    the noise?"""
    s = model.sensor
    return s is not None and bool({"d_white", "d_black", "sigma"} & set(s.inferred))


def choose_point_information(
    model: Model,
    scoring: ScoringSet,
    rng: np.random.Generator,
    config: InquiryConfig,
    *,
    reachable: Reachable | None = None,
    context: CostContext | None = None,
    data: Data | None = None,
    patches: Sequence[Patch] = (),
    scale: np.ndarray | None = None,
) -> Decision:
    """The next reading under a sensor model (footprint or inferred sensor parameters): the
    candidate of most mutual information per unit cost (:func:`score_information`), or with
    the ``hybrid`` sensor criterion (``config.sensor_criterion``) once the shape is found, of
    the candidates within ``config.entropy_floor`` of the best score the one of most expected
    reduction of the shape's variances scaled by ``scale`` (the stopping rule's tolerances,
    (d,), model units; :func:`sensor_variance_gain`) per unit cost (criterion ``variance``).

    Field candidates as :func:`choose_point` makes them (jittered coarse grid, the finer search
    grid while the shape is searched for, refined around the best), then every calibration
    ``patch`` when it can inform the model (:func:`calibration_informs`), at a cost of
    ``config.calibration_cost`` readings each; the patches are the last candidates of the
    :class:`Decision` (criterion ``information``).  Raises ValueError when no field candidate is
    reachable.
    """
    context = context or CostContext()
    fdata = data.field_only() if data is not None else None
    found = found_probability(model, scoring, fdata) if fdata is not None else 0.0
    searching = found <= config.found_probability
    fld = model.field

    level = [0]  # 0 while scoring the coarse grid, then the refinement level

    def score(fx: np.ndarray, fy: np.ndarray) -> Scored:
        # the refinement needs the refine_top best exactly, the last level only its best; the
        # hybrid criterion all those near the best, so it scores every candidate exactly
        top = config.refine_top if level[0] < config.refine_levels else 1
        if level[0]:
            level[0] += 1
        top = top if config.sensor_criterion != "hybrid" else 0
        return score_information(model, scoring, fx, fy, config, context, exact_top=top)

    coarse = score(*_coarse_grid(fld, config.spacing_cm, rng, reachable))
    if (searching and config.search_spacing_cm is not None
            and float(np.max(coarse.w)) < config.search_max_w):
        fx, fy = candidate_grid(fld, config.search_spacing_cm, rng, reachable)
        if len(fx):
            config = replace(config, spacing_cm=config.search_spacing_cm,
                             refine_top=config.search_refine_top)
            coarse = score(fx, fy)
    level[0] = 1
    parts = _refined(coarse, score, fld, config, rng, reachable)
    used = tuple(patches) if calibration_informs(model) else ()
    if used:
        px = np.array([p.x_cm for p in used])
        py = np.array([p.y_cm for p in used])
        kf = np.array([p.white_fraction for p in used])
        parts.append(score_information(model, scoring, px, py, config, context,
                                       cost_readings=config.calibration_cost, known_f=kf))
    cat = _joined(parts)
    index, criterion = int(np.argmax(cat["score"])), "information"
    unread = (_unread_patch(used, data, config.calibrate_rounds) if config.calibrate_first
              else None)
    if unread is not None:
        index, criterion = len(cat["score"]) - len(used) + unread, "calibrate-first"
    elif config.sensor_criterion == "hybrid" and not searching and scale is not None:
        index = _variance_choice(model, scoring, cat, used, config, scale)
        criterion = "variance"
    return Decision(**cat, n_coarse=len(coarse.x), index=index,
                    scoring_source=scoring.source, scoring_size=len(scoring.weights),
                    criterion=criterion, patches=used)


def _unread_patch(patches: Sequence[Patch], data: Data | None, rounds: int = 1) -> int | None:
    """Index in ``patches`` of the next one to read while no field reading has been taken yet:
    the first whose colour has fewer readings in ``data`` than the round under way, of
    ``rounds`` (None otherwise: every patch read ``rounds`` times, or the field begun)."""
    if not patches:
        return None
    on = np.zeros(0, bool) if data is None else data.on_patch
    if (~on).any():
        return None
    read = [] if data is None or data.known_f is None else data.known_f[on].tolist()
    for k in range(rounds):
        for i, p in enumerate(patches):
            if read.count(p.white_fraction) <= k:
                return i
    return None


_VARIANCE_CANDIDATES = 64  # at most this many of the best-scoring candidates get the variance


def _variance_choice(model: Model, scoring: ScoringSet, cat: dict[str, np.ndarray],
                     patches: Sequence[Patch], config: InquiryConfig, scale: np.ndarray) -> int:
    """The index in ``cat`` of the candidate of most expected variance reduction
    (:func:`sensor_variance_gain`) per unit cost (a patch costs ``config.calibration_cost``
    readings) among those whose score is at least ``config.entropy_floor`` times the best (at
    most :data:`_VARIANCE_CANDIDATES` of the best)."""
    score = cat["score"]
    best = float(np.max(score))
    order = np.argsort(-score, kind="stable")[:_VARIANCE_CANDIDATES]
    keep = order[score[order] >= config.entropy_floor * best] if best > 0 else order[:1]
    n_field = len(score) - len(patches)
    kf = np.full(len(keep), np.nan)
    cost = np.ones(len(keep))
    for j, i in enumerate(keep):
        if i >= n_field:
            kf[j] = patches[i - n_field].white_fraction
            cost[j] = config.calibration_cost
    gain = sensor_variance_gain(model, scoring.theta, scoring.weights, cat["x"][keep],
                                cat["y"][keep], scale, known_f=kf, nodes=config.variance_nodes,
                                stop_aware=config.stop_aware)
    return int(keep[int(np.argmax(gain / cost))])


def total_cost(config: InquiryConfig, x: np.ndarray, y: np.ndarray, context: CostContext
               ) -> np.ndarray:
    """``sum_k lambda_k cost_k(x, y)`` of the configured cost terms, per candidate (m,)."""
    cost = np.zeros(len(x))
    for term in config.costs:
        c = np.asarray(term.fn(x, y, context), dtype=float)
        if c.shape != cost.shape:
            raise ValueError(f"cost {term.name!r} returned shape {c.shape}, expected {cost.shape}")
        cost += term.weight * c
    return cost


@dataclass(frozen=True)
class Decision:
    """The inquiry's answer for one step.

    x, y, entropy: every candidate scored (coarse grid first, then refinements), cm and nats.
    n_coarse: how many of them are the coarse grid (the entropy map).
    w, information, score: per candidate (see :class:`Scored`).
    index: the chosen candidate; chosen: its (x, y) in cm; scoring_source and scoring_size:
    which hypotheses scored it and how many; criterion: the criterion used at this step.
    patches: calibration reference patches scored as candidates; they are the last
    ``len(patches)`` candidates (after the field's), in order.
    """

    x: np.ndarray
    y: np.ndarray
    entropy: np.ndarray
    w: np.ndarray
    information: np.ndarray
    score: np.ndarray
    n_coarse: int
    index: int
    scoring_source: str
    scoring_size: int
    criterion: str = "entropy"
    patches: tuple[Patch, ...] = ()

    @property
    def chosen(self) -> tuple[float, float]:
        return float(self.x[self.index]), float(self.y[self.index])

    @property
    def chosen_patch(self) -> Patch | None:
        """The calibration patch chosen, or None when the chosen point is on the field."""
        k = self.index - (len(self.x) - len(self.patches))
        return self.patches[k] if k >= 0 else None

    @property
    def best_information(self) -> float:
        """Expected information of the chosen point (nats)."""
        return float(self.information[self.index])

    @property
    def max_information(self) -> float:
        """Largest expected information of any candidate (nats)."""
        return float(np.max(self.information))


def choose_point(
    model: Model,
    scoring: ScoringSet,
    rng: np.random.Generator,
    config: InquiryConfig,
    *,
    reachable: Reachable | None = None,
    context: CostContext | None = None,
    scale: np.ndarray | None = None,
    data: Data | None = None,
) -> Decision:
    """Choose the next measurement point: jittered coarse grid, scored, refined around the best.

    ``scale``: tolerance per parameter for the ``variance`` criterion; ``data``: the readings so
    far (for the ``hybrid`` criterion's switch).  Raises ValueError when no candidate point is
    reachable.
    """
    context = context or CostContext()
    found = found_probability(model, scoring, data) if data is not None else 0.0
    searching = found <= config.found_probability
    criterion = config.criterion
    if criterion == "hybrid":
        criterion = "entropy" if searching else "variance"
    if criterion != config.criterion:
        config = replace(config, criterion=criterion)
    centred = scoring.centred(model) if criterion == "variance" else None
    fld = model.field
    table = MixtureEntropy(model.levels)
    x, y = _coarse_grid(fld, config.spacing_cm, rng, reachable)
    coarse = score_candidates(model, scoring, x, y, config, rng, context, table, scale, centred)
    if (searching and config.search_spacing_cm is not None
            and float(np.max(coarse.w)) < config.search_max_w):
        fx, fy = candidate_grid(fld, config.search_spacing_cm, rng, reachable)
        if len(fx):
            config = replace(config, spacing_cm=config.search_spacing_cm,
                             refine_top=config.search_refine_top)
            coarse = score_candidates(model, scoring, fx, fy, config, rng, context, table,
                                      scale, centred)
    parts = _refined(
        coarse, lambda fx, fy: score_candidates(model, scoring, fx, fy, config, rng, context,
                                                table, scale, centred),
        fld, config, rng, reachable)
    cat = _joined(parts)
    return Decision(
        **cat, n_coarse=len(coarse.x),
        index=best_candidate(cat["score"], cat["information"],
                             config.entropy_floor if criterion == "variance" else 0.0),
        scoring_source=scoring.source,
        scoring_size=len(scoring.weights), criterion=criterion,
    )


def _coarse_grid(fld: Field, spacing_cm: float, rng: np.random.Generator,
                 reachable: Reachable | None) -> tuple[np.ndarray, np.ndarray]:
    """:func:`candidate_grid`, refusing an empty one (ValueError)."""
    x, y = candidate_grid(fld, spacing_cm, rng, reachable)
    if len(x) == 0:
        raise ValueError(
            f"inquiry: no reachable candidate on a {spacing_cm} cm grid over the field"
        )
    return x, y


def _refined(first: Scored, score: Callable[[np.ndarray, np.ndarray], Scored], fld: Field,
             config: InquiryConfig, rng: np.random.Generator, reachable: Reachable | None,
             need_gain: bool = True) -> list[Scored]:
    """``first`` (scored on a grid of ``config.spacing_cm``) and, ``config.refine_levels``
    times, ``score`` on jittered grids ``config.refine_factor`` times finer around the
    ``config.refine_top`` best candidates of the previous level; stops early when no reachable
    point is left or (``need_gain``) none of those best candidates has any gain."""
    parts = [first]
    cell = config.spacing_cm
    for _ in range(config.refine_levels):
        current = parts[-1]
        top = np.argsort(current.score)[::-1][: config.refine_top]
        if need_gain and not np.any(current.gain[top] > 0):
            break
        fx, fy = _local_grid(current.x[top], current.y[top], cell, config.refine_factor, rng)
        keep = _allowed(fld, reachable, fx, fy)
        if not keep.any():
            break
        parts.append(score(fx[keep], fy[keep]))
        cell /= config.refine_factor
    return parts


def _joined(parts: Sequence[Scored]) -> dict[str, np.ndarray]:
    """The candidates of every level, coarse first: the arrays a :class:`Decision` holds."""
    return {k: np.concatenate([getattr(p, k) for p in parts])
            for k in ("x", "y", "w", "entropy", "information", "score")}


def best_candidate(score: np.ndarray, information: np.ndarray, floor: float = 0.0) -> int:
    """Index of the highest ``score`` among the candidates whose expected ``information``
    (nats) is at least ``floor`` times the largest; ``floor = 0``: plain argmax."""
    if floor <= 0:
        return int(np.argmax(score))
    ok = information >= floor * np.max(information)
    return int(np.argmax(np.where(ok, score, -np.inf)))


def model_information(table: MixtureEntropy, w: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Expected information (nats) of a reading about which model is true, per candidate: the
    mutual information ``H(sum_k p_k f_k) - sum_k p_k H(f_k)`` between the reading and the model
    indicator, where ``f_k`` is model k's predictive two-level mixture (``w`` (k, m): its
    probability of white at each candidate) and ``p`` (k,) the models' posterior probabilities.
    Exact, from the mixture-entropy table (Box & Hill's discrimination criterion)."""
    w = np.atleast_2d(np.asarray(w, dtype=float))
    p = np.asarray(p, dtype=float)
    return np.maximum(table(p @ w) - p @ table(w), 0.0)


def choose_discriminating_point(
    models: Sequence[Model],
    scorings: Sequence[ScoringSet],
    log_evidence: Sequence[float],
    rng: np.random.Generator,
    config: InquiryConfig,
    *,
    reachable: Reachable | None = None,
    context: CostContext | None = None,
) -> Decision:
    """The point whose reading best tells the ``models`` apart (:func:`model_information`, each
    model's posterior given by its scoring set, the models weighted by their log evidences
    ``log_evidence``, nats), on the jittered coarse grid refined around the best, minus the
    configured costs.
    All models must share one field.  Raises ValueError when no candidate is reachable."""
    if len(models) < 2 or len(models) != len(scorings) or len(models) != len(log_evidence):
        raise ValueError("choose_discriminating_point: need one scoring set and one evidence "
                         "for each of at least two models")
    context = context or CostContext()
    lz = np.asarray(log_evidence, dtype=float)
    p = np.exp(lz - lz.max())
    p /= p.sum()
    table = MixtureEntropy(models[0].levels)
    fld = models[0].field

    def score(x: np.ndarray, y: np.ndarray) -> Scored:
        w = np.array([inside_fraction(m, sc.theta, sc.weights, x, y)
                      for m, sc in zip(models, scorings, strict=True)])
        info = model_information(table, w, p)
        cost = total_cost(config, x, y, context)
        return Scored(x, y, p @ w, table(p @ w), info, info, cost, info - cost)

    first = score(*_coarse_grid(fld, config.spacing_cm, rng, reachable))
    cat = _joined(_refined(first, score, fld, config, rng, reachable, need_gain=False))
    return Decision(**cat, n_coarse=len(first.x), index=int(np.argmax(cat["score"])),
                    scoring_source=scorings[0].source, scoring_size=len(scorings[0].weights),
                    criterion="discriminate")


def found_probability(model: Model, scoring: ScoringSet, data: Data) -> float:
    """Posterior probability that at least one reading so far lies inside the shape."""
    if len(data) == 0:
        return 0.0
    hit = np.zeros(len(scoring.theta), bool)
    step = max(1, _CHUNK // len(data))
    for i in range(0, len(scoring.theta), step):
        hit[i : i + step] = model.inside(scoring.theta[i : i + step], data.x, data.y).any(axis=1)
    return float(scoring.weights @ hit)


# ----------------------------------------------------------------------------------------------
# Posterior statistics and stopping


def parameter_periods(model: Model) -> np.ndarray:
    """Period of each parameter (nan when not periodic), model units: the model's own
    :attr:`~ground.science.models.Model.periods` (a square's angle repeats every 90 degrees, any
    angle whose prior spans a full turn every 360)."""
    return np.asarray(model.periods, dtype=float)


@dataclass(frozen=True)
class PosteriorStats:
    """Weighted posterior mean, sd and central 95% interval per parameter (model units).

    Periodic parameters (angles) use circular statistics: the mean is the circular mean (reduced
    to the prior range), and sd/interval are computed after unwrapping the samples to within half
    a period of it.
    """

    names: list[str]
    mean: np.ndarray
    sd: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    periods: np.ndarray
    low: np.ndarray

    def unwrap(self, theta: np.ndarray) -> np.ndarray:
        """Map values (..., d) of periodic parameters to within half a period of the mean."""
        theta = np.array(theta, dtype=float)
        for i, p in enumerate(self.periods):
            if np.isfinite(p):
                theta[..., i] = self.mean[i] + (theta[..., i] - self.mean[i] + p / 2) % p - p / 2
        return theta

    def covers(self, truth: Sequence[float]) -> np.ndarray:
        """Is each true parameter value inside its 95% interval? bool (d,)."""
        t = self.unwrap(np.asarray(truth, dtype=float))
        return (t >= self.lo) & (t <= self.hi)


def posterior_stats(model: Model, theta: np.ndarray, weights: np.ndarray, *,
                    intervals: bool = True) -> PosteriorStats:
    """Weighted statistics of posterior points ``theta`` (n, d) with ``weights`` (n,);
    ``intervals=False`` skips the 95% interval (``lo = hi = mean``: the mean and sd alone, for
    the many posteriors a plan reweights)."""
    theta = np.atleast_2d(np.asarray(theta, dtype=float))
    wts = np.asarray(weights, dtype=float)
    wts = wts / wts.sum()
    periods = parameter_periods(model)
    low = model.low
    mean = wts @ theta
    for i, p in enumerate(periods):
        if np.isfinite(p):
            phi = 2 * np.pi * (theta[:, i] - low[i]) / p
            m = math.atan2(float(wts @ np.sin(phi)), float(wts @ np.cos(phi)))
            mean[i] = low[i] + (m % (2 * np.pi)) * p / (2 * np.pi)
    stats = PosteriorStats(model.names, mean, np.zeros_like(mean), mean.copy(), mean.copy(),
                           periods, low)
    u = stats.unwrap(theta)
    mu = wts @ u
    sd = np.sqrt(np.maximum(wts @ (u - mu) ** 2, 0.0))
    if not intervals:
        return PosteriorStats(model.names, mean, sd, mean.copy(), mean.copy(), periods, low)
    lo = np.empty_like(mean)
    hi = np.empty_like(mean)
    for i in range(theta.shape[1]):
        lo[i], hi[i] = weighted_quantile(u[:, i], wts, (0.025, 0.975))
    return PosteriorStats(model.names, mean, sd, lo, hi, periods, low)


def parameter_tolerances(
    model: Model, mean: np.ndarray, tolerance_cm: float, overrides: dict[str, float] | None = None
) -> np.ndarray:
    """Tolerance on each parameter's posterior sd: ``tolerance_cm`` for lengths; for an angle
    (degrees) the rotation that moves the shape's edge by ``tolerance_cm`` at the distance of its
    :attr:`~ground.science.models.Model.size_parameter` (a square's ``half``) from the centre
    (1 cm if it has none); for an inferred sensor parameter its prior width, which never binds
    (the sensor is a nuisance: the stop waits for the shape).  ``overrides`` set values by
    name."""
    tol = np.full(model.ndim, float(tolerance_cm))
    names = model.names
    size = names.index(model.size_parameter) if model.size_parameter in names else None
    nuisance = {p.name for p in model.sensor_params}
    for i, p in enumerate(model.params):
        if p.name in nuisance:
            tol[i] = p.width  # never binding: the stop asks for the shape, not the sensor
        elif p.unit == "deg":
            scale = max(float(mean[size]), tolerance_cm) if size is not None else 1.0
            tol[i] = math.degrees(tolerance_cm / scale)
    for name, value in (overrides or {}).items():
        if name not in names:
            raise ValueError(f"tolerance: unknown parameter {name!r}; model has {names}")
        tol[names.index(name)] = float(value)
    return tol


@dataclass(frozen=True)
class StopDecision:
    """``stop``: end the mission now; ``converged``: every sd below tolerance; ``reason``:
    ``converged``, ``max_measurements`` or ``uninformative`` (None while going on)."""

    stop: bool
    converged: bool
    reason: str | None


def stop_rule(
    sd: np.ndarray, tolerances: np.ndarray, n: int, max_measurements: int
) -> StopDecision:
    """Converged when every parameter's sd is below its tolerance; otherwise stop at
    ``max_measurements`` readings."""
    if np.all(np.asarray(sd) < np.asarray(tolerances)):
        return StopDecision(True, True, "converged")
    if n >= max_measurements:
        return StopDecision(True, False, "max_measurements")
    return StopDecision(False, False, None)


__all__ = [
    "CostContext", "CostTerm", "Decision", "InquiryConfig", "PosteriorStats", "Reachable",
    "Scored", "ScoringSet", "StopDecision", "best_candidate", "candidate_grid",
    "calibration_informs", "choose_discriminating_point", "choose_point",
    "choose_point_information", "field_reachable", "found_probability",
    "predicted_information", "score_information",
    "inside_fraction", "model_information", "parameter_periods", "parameter_tolerances",
    "posterior_stats",
    "posterior_box", "rejection_posterior", "score_candidates", "sensor_variance_gain",
    "stop_rule", "top_weight_points",
    "total_cost", "travel_distance",
]
