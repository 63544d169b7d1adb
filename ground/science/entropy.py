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


# ----------------------------------------------------------------------------------------------
# Mutual information of a reading whose predictive is a mixture of many Gaussians

_MI_STEP = 0.25  # reading-grid step, in units of the narrowest noise sd
_MI_RATIO = 1.05  # ratio of successive noise-sd nodes
_MI_MARGIN = 8.0  # grid margin beyond the extreme predicted means, in widest noise sds
_MI_MAX_GRID = 8192
_MI_MAX_NODES = 48  # a wider spread of sds (a broad prior) gets a larger node ratio
_MI_CHUNK = 1 << 20  # candidates x sd nodes x grid points held at once
_MI_POINTS = 1 << 17  # hypotheses x candidates binned at once (temporaries stay in cache)


def expected_noise_entropy(sigma: np.ndarray | float, weights: np.ndarray) -> float:
    """``sum_i w_i 0.5 ln(2 pi e sigma_i^2)`` (nats): the expected entropy of a reading given the
    hypothesis, for noise sds ``sigma`` (n,) (or one scalar) and weights (n,) summing to 1."""
    w = np.asarray(weights, dtype=float)
    s = np.broadcast_to(np.asarray(sigma, dtype=float), w.shape)
    return float(w @ (0.5 * np.log(2.0 * math.pi * math.e * s * s)))


def mixture_information(mu: np.ndarray, sigma: np.ndarray | float, weights: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Entropy of the predicted reading and its mutual information with the parameters.

    The predicted reading at candidate j is the mixture ``p_j(d) = sum_i w_i N(d; mu_ij,
    sigma_i)`` over the hypotheses i (eq. 11 with the sensor model's likelihood); the mutual
    information between the reading and the parameters is ``I_j = H[p_j] - sum_i w_i
    0.5 ln(2 pi e sigma_i^2)`` (entropy of the prediction minus the expected noise entropy,
    Loredo 2003).  With one noise sd for every hypothesis the second term is a constant and
    maximizing ``I`` is eq. 14; with an inferred sd it is not, and ``I`` stays the right
    criterion.

    Method (vectorized over candidates):

    1. Noise sds: geometric nodes ``s_k`` from the smallest to the largest ``sigma_i``, ratio
       1.05 (at most 48 nodes: a wider spread, such as the broad prior before any reading, gets
       a larger ratio, 1.075 for the default prior's 30-fold range); each hypothesis' weight is
       split between the two nodes around it so that its variance is kept (``a s_k^2 + (1 - a)
       s_{k+1}^2 = sigma_i^2``), which changes only the fourth and higher moments.

    Accuracy (against adaptive quadrature of the exact mixture, tests/test_entropy.py): better
    than 1e-4 nats for noise sds spread up to 1.6-fold (ratio 1.05), 5e-4 nats for a 30-fold
    spread (ratio 1.075); 1e-5 nats for one common sd.
    2. Means: the weights are binned onto a reading grid of step ``delta = s / 4`` by
       quadratic (triangular-shaped-cloud) assignment to the three nearest nodes, which keeps
       each component's mean and adds exactly ``delta^2 / 4`` to its variance whatever its
       position; the noise kernel is narrowed by that much, so the first two moments of every
       component are exact (the third and fourth are off by ``O(delta^3)``, ``O(delta^4)``).
       Nodes within a factor 2 share a grid whose step is a quarter of the octave's smallest
       sd: each octave up halves the grid.
    3. Each node's histogram is convolved with its Gaussian in Fourier space (the grids share
       one span, 8 of the widest sds beyond the extreme means, so wrap-around is below 1e-28,
       and a coarse grid's spectrum is the fine grid's at the same frequencies), the nodes
       summed, transformed back on the finest grid, and ``H = -sum_g delta p_g ln p_g`` (the
       trapezoid rule, spectrally accurate for a density this smooth at 4 points per sd).

    Checked against adaptive quadrature of the exact mixture in tests/test_entropy.py.
    mu: (n, m) predicted readings (reading units); sigma: (n,) noise sds or a scalar (> 0);
    weights: (n,), normalized here.  Returns (entropy, information), each (m,), nats.
    """
    from scipy.fft import irfft, next_fast_len, rfft

    mu = np.atleast_2d(np.asarray(mu, dtype=float))
    n, m = mu.shape
    w = np.asarray(weights, dtype=float)
    if w.shape != (n,):
        raise ValueError(f"weights must have shape ({n},), got {w.shape}")
    w = w / w.sum()
    sig = np.asarray(sigma, dtype=float).reshape(-1)
    sig = np.broadcast_to(sig if sig.size > 1 else sig[0], (n,))
    if not np.all(sig > 0):
        raise ValueError("sigma must be > 0")
    keep = w > 0
    mu, w, sig = mu[keep], w[keep], sig[keep]
    noise = expected_noise_entropy(sig, w)
    s_lo, s_hi = float(sig.min()), float(sig.max())
    # 1. noise-sd nodes and each hypothesis' variance-keeping split between two of them
    if s_hi <= s_lo * (1.0 + 1e-12):
        nodes = np.array([s_lo])
        k0 = np.zeros(len(w), np.intp)
        a = np.ones(len(w))
    else:
        ratio = max(_MI_RATIO, (s_hi / s_lo) ** (1.0 / (_MI_MAX_NODES - 1)))
        n_nodes = int(math.ceil(math.log(s_hi / s_lo) / math.log(ratio) - 1e-9)) + 1
        nodes = s_lo * (s_hi / s_lo) ** (np.arange(n_nodes) / (n_nodes - 1))
        pos = np.log(sig / s_lo) / math.log(s_hi / s_lo) * (n_nodes - 1)
        k0 = np.minimum(pos.astype(np.intp), n_nodes - 2)
        v0, v1 = nodes[k0] ** 2, nodes[k0 + 1] ** 2
        a = np.clip((v1 - sig * sig) / (v1 - v0), 0.0, 1.0)
    n_nodes = len(nodes)
    group = np.floor(np.log2(nodes / s_lo) + 1e-9).astype(np.intp)
    n_groups = int(group.max()) + 1
    # 2. the grids: one span; octave g has step delta0 * 2^g
    lo = float(mu.min()) - _MI_MARGIN * s_hi
    span = float(mu.max()) + _MI_MARGIN * s_hi - lo
    coarse = 2 ** (n_groups - 1)
    delta0 = _MI_STEP * s_lo
    n_c = next_fast_len(int(math.ceil(span / (delta0 * coarse))) + 4, real=True)
    if n_c * coarse > _MI_MAX_GRID:
        n_c = max(_MI_MAX_GRID // coarse, 8)
        delta0 = span / ((n_c - 4) * coarse)
    size0 = n_c * coarse
    length = size0 * delta0
    groups = []
    for g in range(n_groups):
        members = np.flatnonzero(group == g)
        if not len(members):
            continue
        dg = delta0 * 2**g
        size = size0 >> g
        freq = np.arange(size // 2 + 1) / length
        width2 = np.maximum(nodes[members] ** 2 - dg * dg / 4.0, (0.5 * nodes[members]) ** 2)
        kernel = np.exp(-2.0 * math.pi**2 * width2[:, None] * freq[None, :] ** 2)
        local = np.full(n_nodes, -1, np.intp)
        local[members] = np.arange(len(members))
        slots = []
        for node, share in ((k0, w * a), (k0 + 1, w * (1.0 - a))):
            if node is not k0 and n_nodes == 1:
                continue
            rows = np.flatnonzero((group[np.minimum(node, n_nodes - 1)] == g) & (share > 0))
            if len(rows):
                slots.append((rows, local[node[rows]], share[rows][:, None]))
        groups.append((dg, size, len(members), kernel, slots))
    per_cand = sum(k * sz for _, sz, k, _, _ in groups)
    h = np.empty(m)
    step = max(1, min(_MI_CHUNK // per_cand, _MI_POINTS // len(w)))
    for c in range(0, m, step):
        cols = slice(c, min(m, c + step))
        mc = cols.stop - cols.start
        spec = np.zeros((mc, size0 // 2 + 1), complex)
        for dg, size, k_g, kernel, slots in groups:
            # every slot's three TSC nodes in one bincount (one pass over the histogram)
            index, mass = [], []
            for rows, loc, share in slots:
                g = (mu[rows, cols] - lo) * (1.0 / dg) + 0.5
                j = g.astype(np.intp)  # nearest node (>= 2 by the margin)
                e = g - j - 0.5  # offset from it, in [-1/2, 1/2)
                # quadratic (TSC) weights on nodes j-1, j, j+1: mean e, variance e^2 + 1/4
                e2 = e * e
                base = (np.arange(mc)[None, :] * k_g + loc[:, None]) * size + j
                for off, frac in ((-1, 0.5 * (e2 - e + 0.25)), (0, 0.75 - e2),
                                  (1, 0.5 * (e2 + e + 0.25))):
                    index.append((base + off).ravel())
                    mass.append((share * frac).ravel())
            hist = np.bincount(np.concatenate(index), weights=np.concatenate(mass),
                               minlength=mc * k_g * size) if index else np.zeros(mc * k_g * size)
            # 3. each node convolved with its noise kernel, the octave's nodes summed
            part = rfft(hist.reshape(mc, k_g, size), axis=-1)
            part *= kernel  # in place: no second complex (mc, k_g, size) array
            part = part.sum(axis=1)
            spec[:, : size // 2 + 1] += part
        p = irfft(spec, n=size0, axis=-1) * (1.0 / delta0)
        np.maximum(p, 1e-300, out=p)
        h[cols] = -delta0 * (p * np.log(p)).sum(axis=1)
    return h, h - noise
