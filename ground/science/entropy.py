"""Entropy of the predicted reading: the score of a candidate experiment.

Knuth, Erner & Frasso (2007), following Loredo (2003), choose the measurement position that
maximizes the entropy of the predicted reading (eq. 14)::

    (x_e, y_e) = argmax  - integral dd p(d | D, (x_e, y_e)) log p(d | D, (x_e, y_e))

where the predictive density is the posterior average of the likelihood (eq. 11).  For the
two-level sensor model (eq. 8) every hypothesis predicts either ``N(d_white, sigma)`` or
``N(d_black, sigma)`` at a point, so the predictive density is the two-component Gaussian mixture

    p(d) = w N(d; d_white, sigma) + (1 - w) N(d; d_black, sigma)

with ``w`` the posterior probability that the point is inside the shape.  Its entropy depends on
``w`` and on the separation ``|d_white - d_black| / sigma`` only (plus ``log sigma``), so it is
tabulated once per set of levels by quadrature and interpolated: exact to ~1e-6 nats and
vectorized over any number of candidates.

Because the noise entropy ``0.5 log(2 pi e sigma^2)`` does not depend on the position (the
condition Loredo states for eq. 14), ``h(w) - h_noise`` is the expected information gain (mutual
information between the reading and the hypotheses) in nats; it is 0 where all hypotheses agree
and at most ``log 2`` nats (one binary question) for well separated levels.

The paper's own estimator (draw one reading per posterior hypothesis, histogram, entropy of the
histogram) is kept as :func:`histogram_entropy` so that both can be compared.

All entropies are differential entropies in nats of a reading expressed in reading units.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from ground.science.models import Levels

_WINDOW = 12.0  # integrate each Gaussian component over +-12 sd (tails below 1e-30)
_STEP = 0.05  # trapezoid step in units of sigma (spectrally accurate for this smooth integrand)
_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


def noise_entropy(sigma: float) -> float:
    """Differential entropy (nats) of one Gaussian reading of sd ``sigma``: 0.5 log(2 pi e s^2)."""
    if not sigma > 0:
        raise ValueError(f"sigma must be > 0, got {sigma}")
    return 0.5 * math.log(2.0 * math.pi * math.e * sigma * sigma)


def binary_entropy(w: np.ndarray) -> np.ndarray:
    """Entropy (nats) of a yes/no answer with probability ``w``: -w log w - (1-w) log(1-w)."""
    w = np.clip(np.asarray(w, dtype=float), 0.0, 1.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        a = np.where(w > 0, -w * np.log(w), 0.0)
        b = np.where(w < 1, -(1 - w) * np.log1p(-w), 0.0)
    return a + b


def _unit_mixture_entropy(w: np.ndarray, delta: float) -> np.ndarray:
    """Entropy (nats) of ``w N(delta, 1) + (1 - w) N(0, 1)`` by trapezoid quadrature, for each w.

    ``w`` has shape (k,).  The reading axis is cut into one window of +-12 sd around each
    component (merged when they overlap), so a large separation costs no more than a small one.
    """
    w = np.asarray(w, dtype=float)[:, None]
    if delta <= 2 * _WINDOW:
        windows = [(-_WINDOW, delta + _WINDOW)]
    else:
        windows = [(-_WINDOW, _WINDOW), (delta - _WINDOW, delta + _WINDOW)]
    with np.errstate(divide="ignore"):
        log_w, log_1w = np.log(w), np.log1p(-w)
    total = np.zeros(w.shape[0])
    for lo, hi in windows:
        n = int(math.ceil((hi - lo) / _STEP)) + 1
        z = np.linspace(lo, hi, n)[None, :]
        log_p = np.logaddexp(
            log_w - 0.5 * (z - delta) ** 2 - _LOG_SQRT_2PI,
            log_1w - 0.5 * z**2 - _LOG_SQRT_2PI,
        )
        total += np.trapezoid(-np.exp(log_p) * log_p, z, axis=1)
    return total


def _unit_learned_fraction(w: np.ndarray, delta: float) -> np.ndarray:
    """``w (1-w) int (phi_W - phi_B)^2 / p dz`` for unit-sd components ``delta`` apart.

    By the law of total variance, a reading at a point where a fraction ``w`` of the posterior
    is inside removes, in expectation, ``delta_k^2 / (w (1 - w)) * f(w)`` of the posterior
    variance of a parameter whose covariance with the inside-indicator is ``delta_k``; ``f`` is
    1 for noiseless readings and smaller when the two levels overlap.
    """
    w = np.asarray(w, dtype=float)[:, None]
    if delta <= 2 * _WINDOW:
        windows = [(-_WINDOW, delta + _WINDOW)]
    else:
        windows = [(-_WINDOW, _WINDOW), (delta - _WINDOW, delta + _WINDOW)]
    total = np.zeros(w.shape[0])
    for lo, hi in windows:
        n = int(math.ceil((hi - lo) / _STEP)) + 1
        z = np.linspace(lo, hi, n)[None, :]
        la = -0.5 * (z - delta) ** 2 - _LOG_SQRT_2PI
        lb = -0.5 * z**2 - _LOG_SQRT_2PI
        pa, pb = np.exp(la), np.exp(lb)
        p = w * pa + (1 - w) * pb
        with np.errstate(divide="ignore", invalid="ignore"):
            f = np.where(p > 0, (pa - pb) ** 2 / p, 0.0)
        total += np.trapezoid(f, z, axis=1)
    return np.clip(w[:, 0] * (1 - w[:, 0]) * total, 0.0, 1.0)


@lru_cache(maxsize=64)
def _table(delta: float, n_nodes: int, kind: str = "entropy") -> tuple[np.ndarray, np.ndarray]:
    """Nodes w_k (Chebyshev-spaced, dense near 0 and 1) and the tabulated function there:
    ``entropy`` (unit-sd mixture entropy) or ``learned`` (see :func:`_unit_learned_fraction`)."""
    k = np.arange(n_nodes + 1)
    nodes = 0.5 * (1.0 - np.cos(np.pi * k / n_nodes))
    nodes[0], nodes[-1] = 0.0, 1.0
    fn = _unit_mixture_entropy if kind == "entropy" else _unit_learned_fraction
    values = np.empty_like(nodes)
    chunk = 256
    for i in range(0, len(nodes), chunk):
        values[i : i + chunk] = fn(nodes[i : i + chunk], delta)
    if kind == "learned":  # 0 * inf at w = 0, 1: use the limit from inside
        values[0], values[-1] = values[1], values[-2]
    return nodes, values


@dataclass(frozen=True)
class MixtureEntropy:
    """Exact entropy of the two-level predicted reading as a function of ``w`` (eq. 14 integrand).

    ``h(w)`` is the differential entropy (nats) of ``w N(d_white, sigma) + (1-w) N(d_black,
    sigma)``.  It is tabulated at ``n_nodes + 1`` Chebyshev nodes in w (spacing ~6e-7 near 0 and 1,
    ~8e-4 at w = 0.5 for the default 2048) by quadrature and interpolated linearly; the
    interpolation error is below 1e-6 nats.  The table is cached per separation
    ``|d_white - d_black| / sigma``.
    """

    levels: Levels = field(default_factory=Levels)
    n_nodes: int = 2048

    def __post_init__(self) -> None:
        if self.n_nodes < 16:
            raise ValueError(f"n_nodes must be >= 16, got {self.n_nodes}")

    @property
    def separation(self) -> float:
        """Level separation ``|d_white - d_black| / sigma`` (dimensionless)."""
        lv = self.levels
        return abs(lv.d_white - lv.d_black) / lv.sigma

    @property
    def noise_entropy(self) -> float:
        """Entropy (nats) of the reading when the answer is known (w = 0 or 1)."""
        return noise_entropy(self.levels.sigma)

    @property
    def max_information(self) -> float:
        """Largest possible information gain of one reading (nats), reached at w = 0.5."""
        return float(self.information(np.array([0.5]))[0])

    def __call__(self, w: np.ndarray) -> np.ndarray:
        """Differential entropy h(w) in nats, same shape as ``w`` (values clipped to [0, 1])."""
        w = np.asarray(w, dtype=float)
        bad = ~np.isfinite(w)
        if bad.any():
            raise ValueError("w: fraction of hypotheses inside must be finite")
        nodes, values = _table(round(self.separation, 12), self.n_nodes)
        g = np.interp(np.clip(w, 0.0, 1.0), nodes, values)
        return g + math.log(self.levels.sigma)

    def information(self, w: np.ndarray) -> np.ndarray:
        """Expected information gain h(w) - h_noise (nats, >= 0): the mutual information."""
        return np.maximum(self(w) - self.noise_entropy, 0.0)

    def learned_fraction(self, w: np.ndarray) -> np.ndarray:
        """Fraction f(w) in [0, 1] of the between-group variance a noisy reading removes.

        A reading at a point with inside-probability ``w`` splits the posterior into the
        hypotheses that put the point inside and those that do not; the expected posterior
        variance of a parameter drops by ``f(w) * w (1 - w) (mu_in - mu_out)^2`` (law of total
        variance).  ``f = 1`` for noiseless readings; it is tabulated by quadrature like h(w).
        """
        w = np.asarray(w, dtype=float)
        nodes, values = _table(round(self.separation, 12), self.n_nodes, "learned")
        return np.interp(np.clip(w, 0.0, 1.0), nodes, values)


def direct_mixture_entropy(w: float, levels: Levels) -> float:
    """Entropy (nats) of the two-level mixture by adaptive quadrature (scipy), no table.

    Slow reference implementation (one ``w`` at a time) used to check :class:`MixtureEntropy`.
    """
    from scipy.integrate import quad

    lv = levels
    s = lv.sigma

    def log_p(d: float) -> float:
        a = -0.5 * ((d - lv.d_white) / s) ** 2
        b = -0.5 * ((d - lv.d_black) / s) ** 2
        la = math.log(w) + a if w > 0 else -math.inf
        lb = math.log1p(-w) + b if w < 1 else -math.inf
        m = max(la, lb)
        return m + math.log(math.exp(la - m) + math.exp(lb - m)) - _LOG_SQRT_2PI - math.log(s)

    def integrand(d: float) -> float:
        lp = log_p(d)
        return -math.exp(lp) * lp

    total = 0.0
    for mu in sorted({lv.d_white, lv.d_black}):
        val, _ = quad(integrand, mu - _WINDOW * s, mu + _WINDOW * s, limit=200)
        total += val
    lo, hi = sorted((lv.d_white, lv.d_black))
    if hi - lo > 2 * _WINDOW * s:  # the gap between the two windows (density < 1e-30 there)
        val, _ = quad(integrand, lo + _WINDOW * s, hi - _WINDOW * s, limit=200)
        total += val
    else:  # windows overlap: the overlap was counted twice
        val, _ = quad(integrand, hi - _WINDOW * s, lo + _WINDOW * s, limit=200)
        total -= val
    return total


def histogram_entropy(
    inside: np.ndarray,
    levels: Levels,
    rng: np.random.Generator,
    *,
    weights: np.ndarray | None = None,
    draws: int = 1,
    bin_width: float | None = None,
) -> np.ndarray:
    """The paper's estimator of eq. 14: simulated readings, histogram, entropy (nats).

    For each candidate (column of ``inside``, shape (n hypotheses, m candidates)) one reading per
    hypothesis (``draws`` per hypothesis) is drawn from the likelihood, the readings are binned
    on a fixed grid of width ``bin_width`` (default sigma, reading units) over
    ``[min level - 5 sigma, max level + 5 sigma]`` and the histogram's entropy is returned as a
    differential entropy (discrete entropy + log bin width), so it is comparable with
    :class:`MixtureEntropy`.  ``weights`` (n,) weight the hypotheses (default equal).
    Returns shape (m,).
    """
    inside = np.asarray(inside, dtype=bool)
    if inside.ndim != 2:
        raise ValueError(f"inside must be (hypotheses, candidates), got shape {inside.shape}")
    n, m = inside.shape
    if draws < 1:
        raise ValueError(f"draws must be >= 1, got {draws}")
    lv = levels
    width = lv.sigma if bin_width is None else float(bin_width)
    if not width > 0:
        raise ValueError(f"bin_width must be > 0, got {bin_width}")
    lo = min(lv.d_white, lv.d_black) - 5 * lv.sigma
    hi = max(lv.d_white, lv.d_black) + 5 * lv.sigma
    n_bins = int(math.ceil((hi - lo) / width))
    if weights is None:
        wts = np.full(n, 1.0 / n)
    else:
        wts = np.asarray(weights, dtype=float)
        if wts.shape != (n,):
            raise ValueError(f"weights must have shape ({n},), got {wts.shape}")
        wts = wts / wts.sum()
    mean = np.where(inside, lv.d_white, lv.d_black)
    hist = np.zeros(m * n_bins)
    cols = np.arange(m)[None, :] * n_bins
    for _ in range(draws):
        d = mean + lv.sigma * rng.standard_normal((n, m))
        b = np.clip(((d - lo) / width).astype(np.int64), 0, n_bins - 1)
        hist += np.bincount(
            (b + cols).ravel(), weights=np.broadcast_to(wts[:, None], (n, m)).ravel(),
            minlength=m * n_bins,
        )
    p = hist.reshape(m, n_bins) / draws
    with np.errstate(divide="ignore", invalid="ignore"):
        h = -np.where(p > 0, p * np.log(p), 0.0).sum(axis=1)
    return h + math.log(width)
