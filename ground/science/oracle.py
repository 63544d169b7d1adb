"""Exact answers for small data sets: the evidence and posterior moments by quadrature.

The nested sampler is checked against this oracle, so the oracle must be accurate far beyond the
sampler's own error bar (a few tenths of a nat).

Method
------
For both shapes a reading point is inside the shape exactly when a *distance* from the shape's
centre to the point is at most the shape's size parameter ``s``:

* circle ``(x0, y0, r)``: ``d_j = |p_j - c|`` (Euclidean), ``s = r``;
* square ``(x0, y0, half, angle)``: ``d_j = max(|u_j|, |v_j|)`` with ``(u_j, v_j)`` the point in the
  square's rotated frame (Chebyshev distance), ``s = half``.

So for fixed "outer" parameters (``x0, y0`` and, for the square, ``angle``) the likelihood is a step
function of ``s``: with the distances sorted, ``d_(1) <= ... <= d_(m)``, exactly the ``k`` nearest
points are inside for ``d_(k) < s < d_(k+1)``, and ``ln L_k = sum_j ln N(v_j; d_B, sigma) +
sum_{i<=k} [ln N(v_(i); d_W) - ln N(v_(i); d_B)]``. The integral over ``s`` (and its first two
moments) is therefore computed *exactly* as a sum over the ``m + 1`` intervals clipped to the prior
range of ``s``.

What remains is an integral over 2 (circle) or 3 (square) outer dimensions of a function that is
continuous (the breakpoints move continuously with the centre) and piecewise smooth, so the midpoint
rule converges as ``h^2``. Two passes (see :func:`oracle`): a coarse grid over the whole prior
locates the support (everything within ``margin`` = 40 nats of the peak, grown by two cells); then
two midpoint grids on that box, with ``N`` and ``N / 2^D`` points, give ``Z_N`` and ``Z_{N/2}``. (An
adaptive cell-splitting scheme was tried first and rejected: its local ``|I_2 - I_1|`` test accepted
cells whose samples all missed a narrow ridge, and it was off by 0.02 nats while claiming 1e-4.)

Accuracy
--------
``log_z_err = |Z_N - Z_{N/2}| / (3 Z)``, the Richardson estimate of the error of ``Z_N`` for an
``h^2`` rule. Measured on the benchmark data sets (20 readings): about 1e-4 nats for the circle (N =
62 500) and 1e-3 nats for the square (N = 250 000), confirmed by grids 4 times finer
(tests/test_oracle.py; 16 times for the circle by hand); both far below the nested sampler's error
bars (> 0.1 nats). The posterior means and sds are integrated on the same grid (the size moments
exactly, the outer coordinates by the midpoint rule with the within-cell ``h^2/12`` term); they
agree with the finer grids to better than 1 % of a posterior sd. The mass outside the support box is
added from the coarse grid (below ``exp(-40)`` of the peak per cell).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ground.science.models import Circle, Data, Model, Square

__all__ = ["OracleResult", "oracle", "sensor_oracle"]


@dataclass(frozen=True)
class OracleResult:
    """Quadrature answer.

    Attributes:
        log_z: natural log of the evidence (nats), same convention as the nested sampler.
        log_z_err: quadrature error bound on ``log_z`` (nats).
        mean: posterior mean per parameter, shape (ndim,), parameter units.
        sd: posterior standard deviation per parameter, shape (ndim,).
        names: parameter names.
        n_evals: points of the outer parameters evaluated (each integrates the size exactly).
        box_low, box_high: the support box of the outer parameters (x0, y0[, angle]); for
            :func:`sensor_oracle`, of the grid parameters in unit-cube coordinates.
        outside_fraction: the share of the evidence counted on the coarse grid outside the box.
    """

    log_z: float
    log_z_err: float
    mean: np.ndarray
    sd: np.ndarray
    names: tuple[str, ...]
    n_evals: int
    box_low: np.ndarray
    box_high: np.ndarray
    outside_fraction: float = 0.0


def _distances(model: Model, outer: np.ndarray, data: Data) -> np.ndarray:
    """Distance (cm) from each hypothesis centre to each reading point, shape (n, m)."""
    dx = data.x[None, :] - outer[:, 0:1]
    dy = data.y[None, :] - outer[:, 1:2]
    if isinstance(model, Circle):
        return np.hypot(dx, dy)
    a = np.deg2rad(outer[:, 2:3])
    c, s = np.cos(a), np.sin(a)
    return np.maximum(np.abs(c * dx + s * dy), np.abs(-s * dx + c * dy))


def _size_integral(
    model: Model, outer: np.ndarray, data: Data, s_lo: float, s_hi: float, chunk: int = 32768
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact integral of L over the size parameter for each outer point.

    Returns ``(log_i, m1, m2)``: ``ln int_{s_lo}^{s_hi} L ds`` (s in its units) and the first two
    moments of ``s`` under ``L`` on that interval, each shape (n,).
    """
    lw, lb = model.reading_log_likelihoods(data.value)
    delta = lw - lb
    base = float(lb.sum())
    n = len(outer)
    log_i = np.empty(n)
    m1 = np.empty(n)
    m2 = np.empty(n)
    for start in range(0, n, chunk):
        sl = slice(start, min(n, start + chunk))
        if len(data) == 0:
            log_i[sl] = math.log(s_hi - s_lo)
            m1[sl] = 0.5 * (s_lo + s_hi)
            m2[sl] = (s_hi**2 + s_hi * s_lo + s_lo**2) / 3.0
            continue
        dist = _distances(model, outer[sl], data)
        order = np.argsort(dist, axis=1)
        ds = np.take_along_axis(dist, order, axis=1)
        dl = delta[order]
        k = len(ds)
        log_l = base + np.concatenate([np.zeros((k, 1)), np.cumsum(dl, axis=1)], axis=1)
        b = np.clip(
            np.concatenate([np.full((k, 1), s_lo), ds, np.full((k, 1), s_hi)], axis=1), s_lo, s_hi
        )
        a0, a1 = b[:, :-1], b[:, 1:]
        length = a1 - a0
        with np.errstate(divide="ignore"):
            lt = log_l + np.log(length)
        mx = lt.max(axis=1, keepdims=True)
        w = np.exp(lt - mx)
        tot = w.sum(axis=1)
        log_i[sl] = mx[:, 0] + np.log(tot)
        w /= tot[:, None]
        m1[sl] = np.sum(w * 0.5 * (a0 + a1), axis=1)
        m2[sl] = np.sum(w * (a0 * a0 + a0 * a1 + a1 * a1) / 3.0, axis=1)
    return log_i, m1, m2


def _grid_sum(
    model: Model,
    data: Data,
    lo: np.ndarray,
    hi: np.ndarray,
    counts: np.ndarray,
    s_lo: float,
    s_hi: float,
    ref: float | None,
    chunk: int = 32768,
) -> tuple[float, float, np.ndarray, np.ndarray, float, float, float]:
    """Midpoint sums over a regular grid of the outer parameters on the box ``[lo, hi]``.

    Returns ``(ref, z, c1, c2, s1, s2, vmax)``: sums scaled by ``exp(-ref)`` of the mass, mass times
    the outer coordinates and their squares (with the within-cell ``h^2/12`` term), mass times the
    first and second size moments; ``vmax`` is the largest log integrand seen.
    """
    D = len(lo)
    h = (hi - lo) / counts
    axes = [lo[i] + h[i] * (np.arange(counts[i]) + 0.5) for i in range(D)]
    shape = tuple(int(c) for c in counts)
    total = int(np.prod(shape))
    vol = float(np.prod(h))
    z, s1, s2, vmax = 0.0, 0.0, 0.0, -math.inf
    c1 = np.zeros(D)
    c2 = np.zeros(D)
    # points are visited in chunks of flat indices so that memory stays bounded
    for start in range(0, total, chunk):
        flat = np.arange(start, min(total, start + chunk))
        idx = np.unravel_index(flat, shape)
        pts = np.stack([axes[i][idx[i]] for i in range(D)], axis=1)
        log_v, m1, m2 = _size_integral(model, pts, data, s_lo, s_hi)
        cmax = float(log_v.max())
        if ref is None or cmax > ref + 300.0:
            new = cmax
            if ref is not None:
                scale = math.exp(ref - new)
                z, s1, s2 = z * scale, s1 * scale, s2 * scale
                c1 *= scale
                c2 *= scale
            ref = new
        vmax = max(vmax, cmax)
        w = np.exp(log_v - ref) * vol
        z += float(w.sum())
        c1 += w @ pts
        c2 += w @ (pts * pts)
        s1 += float(w @ m1)
        s2 += float(w @ m2)
    c2 = c2 + z * h * h / 12.0
    return ref, z, c1, c2, s1, s2, vmax


def oracle(
    model: Model,
    data: Data,
    *,
    n_points: int | None = None,
    coarse: tuple[int, ...] | None = None,
    margin: float = 40.0,
) -> OracleResult:
    """Evidence and posterior mean/sd of a circle or square model by quadrature.

    Two passes over the outer parameters (x0, y0[, angle]); the size is integrated exactly.

    1. A coarse midpoint grid over the whole prior (``coarse`` cells per axis, default 80 x 120
       (x 36), i.e. 0.25 cm and 2.5 degrees) finds the support: the cells whose log integrand is
       within ``margin`` nats of the largest, grown by two cells on every side.  Cells outside
       that bounding box keep their coarse midpoint value (each below ``exp(-margin)`` of the
       peak, negligible).
    2. Inside the box, midpoint grids with ``N`` and ``N / 2^D`` points (``N = n_points``, default
       250 000 for the circle and 2 000 000 for the square; equal counts per axis) give ``Z_N``
       and ``Z_{N/2}``.  The midpoint rule on this continuous, piecewise-smooth integrand
       converges as ``h^2``, so the error of ``Z_N`` is about ``|Z_N - Z_{N/2}| / 3``, reported
       as ``log_z_err`` (nats).

    Args:
        model: a :class:`~ground.science.models.Circle` or :class:`~ground.science.models.Square`.
        data: the readings (cost grows linearly with their number).
        n_points: fine-grid points (outer parameters).
        coarse: coarse cells per outer axis.
        margin: support threshold below the peak (nats).

    Returns:
        An :class:`OracleResult`.
    """
    if not isinstance(model, (Circle, Square)):
        raise ValueError(f"oracle: model must be a circle or a square, got {type(model).__name__}")
    if model.sensor is not None:
        raise ValueError("oracle: the model has a sensor model; use sensor_oracle()")
    outer_idx = [0, 1] if isinstance(model, Circle) else [0, 1, 3]
    D = len(outer_idx)
    if n_points is None:
        n_points = 62_500 if D == 2 else 250_000
    if n_points < 16**D:
        raise ValueError(f"oracle: n_points must be >= {16**D}, got {n_points}")
    if coarse is None:
        coarse = (80, 120) if D == 2 else (40, 60, 18)
    if len(coarse) != D or min(coarse) < 2:
        raise ValueError(f"oracle: coarse must be {D} counts >= 2, got {coarse}")
    if not margin > 0:
        raise ValueError(f"oracle: margin must be > 0 nats, got {margin}")
    low, high = model.low, model.high
    olo, ohi = low[outer_idx], high[outer_idx]
    s_lo, s_hi = float(low[2]), float(high[2])

    # pass 1: coarse grid over the prior, support box
    cn = np.asarray(coarse)
    ch = (ohi - olo) / cn
    axes = [olo[i] + ch[i] * (np.arange(cn[i]) + 0.5) for i in range(D)]
    grid = np.stack([g.ravel() for g in np.meshgrid(*axes, indexing="ij")], axis=1)
    log_c, _, _ = _size_integral(model, grid, data, s_lo, s_hi)
    peak = float(log_c.max())
    sup = np.flatnonzero(log_c >= peak - margin)
    ijk = np.stack(np.unravel_index(sup, tuple(cn)), axis=1)
    i_lo = np.maximum(ijk.min(axis=0) - 2, 0)
    i_hi = np.minimum(ijk.max(axis=0) + 3, cn)
    blo = olo + ch * i_lo
    bhi = olo + ch * i_hi
    inside_box = np.all((grid >= blo) & (grid <= bhi), axis=1)
    outside = ~inside_box

    # pass 2: two fine grids on the support box
    per_axis = max(16, int(round(n_points ** (1.0 / D))))
    fine = np.full(D, per_axis)
    half = np.maximum(fine // 2, 8)
    ref, z, c1, c2, s1, s2, _ = _grid_sum(model, data, blo, bhi, fine, s_lo, s_hi, None)
    _, z_half, *_ = _grid_sum(model, data, blo, bhi, half, s_lo, s_hi, ref)
    # the coarse cells outside the box (negligible, but counted)
    vol_c = float(np.prod(ch))
    w_out = np.exp(log_c[outside] - ref) * vol_c
    z_out = float(w_out.sum())
    z_tot = z + z_out
    c1 = c1 + w_out @ grid[outside]
    c2 = c2 + w_out @ (grid[outside] ** 2)
    log_z = ref + math.log(z_tot) - model.log_prior_volume
    err = abs(z - z_half) / 3.0 / z_tot
    mean = np.empty(model.ndim)
    second = np.empty(model.ndim)
    mean[outer_idx] = c1 / z_tot
    second[outer_idx] = c2 / z_tot
    mean[2] = s1 / z
    second[2] = s2 / z
    sd = np.sqrt(np.maximum(second - mean**2, 0.0))
    n_evals = len(grid) + int(np.prod(fine)) + int(np.prod(half))
    return OracleResult(
        log_z=float(log_z),
        log_z_err=float(err),
        mean=mean,
        sd=sd,
        names=tuple(model.names),
        n_evals=n_evals,
        box_low=blo,
        box_high=bhi,
    )


# ----------------------------------------------------------------------------------------------
# Sensor models: grid quadrature of a smooth likelihood


def sensor_oracle(
    model: Model,
    data: Data,
    *,
    per_axis: int = 24,
    coarse: int = 12,
    margin: float = 8.0,
    tail: float = 1e-9,
    zooms: int = 4,
    box: tuple[np.ndarray, np.ndarray] | None = None,
    chunk: int = 1 << 15,
) -> OracleResult:
    """Evidence and posterior means/sds of a model with a sensor model, by grid quadrature.

    The integrand is the likelihood nested sampling itself is given
    (:func:`ground.science.collapse.collapsed`: an inferred level, and an inferred noise sd, are
    integrated in closed form or by Gauss-Legendre, checked against brute-force quadrature in
    tests/test_collapse.py), over the remaining parameters in the unit cube of their uniform
    prior.  With a footprint the integrand is smooth, so the midpoint rule converges fast (for
    an integrand that has fallen to nothing at the box's faces, spectrally).

    1. Coarse midpoint grids of ``coarse`` cells per axis find the support: the first over the
       whole prior, each next one (at most ``zooms`` in all, while the box shrinks to less than
       half) over the bounding box of the previous grid's heaviest cells, those holding all but
       ``tail`` of its mass and every cell within ``margin`` nats of the largest value seen,
       grown by one cell each side (a likelihood with an integrated noise sd has heavy,
       Student-t-like tails, so a box by value alone would stay as wide as the prior); the
       cells left out keep their coarse value (together below ``tail`` of the mass).  When
       the coarse grids cannot resolve the peak (a narrow posterior in several dimensions: its
       cells then look no heavier than the tails) the support ``box`` (unit-cube corners) may
       be given instead, snapped out to the coarse cells; those outside it count at their
       coarse value, ``outside_fraction`` of the result says how much that was, and half of it
       is added to ``log_z_err``.
    2. On that box, midpoint grids of ``per_axis`` and ``per_axis / 2`` cells per axis give
       ``Z_N`` and ``Z_{N/2}``; ``log_z_err = |Z_N - Z_{N/2}| / (3 Z)`` (Richardson, for an
       ``h^2`` rule; the cells outside the box keep their coarse value).

    Means and sds are those of the grid parameters (the collapsed ones are reported as nan).
    Cost: ``coarse^D + per_axis^D (1 + 2^-D)`` likelihood evaluations for ``D`` grid dimensions.
    """
    from ground.science.collapse import collapsed

    if model.sensor is None:
        raise ValueError("sensor_oracle: the model has no sensor model (use oracle())")
    inner = collapsed(model)
    like: Any = inner if inner is not None else model
    d = like.ndim
    if per_axis < 4 or coarse < 2:
        raise ValueError("sensor_oracle: per_axis must be >= 4 and coarse >= 2")

    def log_f(u: np.ndarray) -> np.ndarray:
        out = np.empty(len(u))
        for i in range(0, len(u), chunk):
            out[i : i + chunk] = like.log_likelihood(like.from_unit(u[i : i + chunk]), data)
        return out

    def grid(lo: np.ndarray, hi: np.ndarray, counts: int) -> tuple[np.ndarray, float]:
        h = (hi - lo) / counts
        axes = [lo[i] + h[i] * (np.arange(counts) + 0.5) for i in range(d)]
        pts = np.stack([g.ravel() for g in np.meshgrid(*axes, indexing="ij")], axis=1)
        return pts, float(np.prod(h))

    # pass 1: the support, zooming in: each coarse grid keeps the cells within ``margin`` nats
    # of the largest seen, grown by one cell; the cells left out are counted at that grid
    blo, bhi = np.zeros(d), np.ones(d)
    peak = -math.inf
    outs: list[tuple[np.ndarray, float]] = []
    n_evals = 0
    if box is not None:  # the support given, snapped out to the coarse cells: they count the rest
        blo = np.floor(np.clip(box[0], 0.0, 1.0) * coarse) / coarse
        bhi = np.ceil(np.clip(box[1], 0.0, 1.0) * coarse) / coarse
        cpts, cvol = grid(np.zeros(d), np.ones(d), coarse)
        out = ~np.all((cpts >= blo) & (cpts <= bhi), axis=1)
        lc = log_f(cpts[out])
        n_evals += int(out.sum())
        if len(lc):
            peak = float(lc.max())
        outs.append((lc, cvol))
    for _ in range(0 if box is not None else zooms):
        cpts, cvol = grid(blo, bhi, coarse)
        lc = log_f(cpts)
        n_evals += len(cpts)
        peak = max(peak, float(lc.max()))
        # the heaviest cells holding all but ``tail`` of this grid's mass, and every cell
        # within ``margin`` nats of the peak
        order = np.argsort(lc)[::-1]
        cum = np.cumsum(np.exp(lc[order] - peak))
        heavy = order[: int(np.searchsorted(cum, (1.0 - tail) * cum[-1])) + 1]
        keep = np.union1d(heavy, np.flatnonzero(lc >= peak - margin))
        idx = np.stack(np.unravel_index(keep, (coarse,) * d), axis=1)
        h = (bhi - blo) / coarse
        nlo = blo + h * np.maximum(idx.min(axis=0) - 1, 0)
        nhi = blo + h * np.minimum(idx.max(axis=0) + 2, coarse)
        out = ~np.all((cpts >= nlo - 1e-12) & (cpts <= nhi + 1e-12), axis=1)
        outs.append((lc[out], cvol))
        shrunk = float(np.prod((nhi - nlo) / (bhi - blo)))
        blo, bhi = nlo, nhi
        if shrunk > 0.5:
            break
    # pass 2: two fine grids on the box
    sums = []
    for counts in (per_axis, max(per_axis // 2, 2)):
        pts, vol = grid(blo, bhi, counts)
        lf = log_f(pts)
        ref = max(float(lf.max()), peak)
        w = np.exp(lf - ref) * vol
        sums.append((ref, float(w.sum()), w, pts))
    ref, z, w, pts = sums[0]
    z_half = sums[1][1] * math.exp(sums[1][0] - ref)
    z_out = float(sum((np.exp(lo_c - ref) * vol_c).sum() for lo_c, vol_c in outs))
    z_tot = z + z_out
    log_z = ref + math.log(z_tot)
    err = abs(z - z_half) / 3.0 / z_tot
    if box is not None:  # the coarse outside, counted as uncertain by half its value
        err += 0.5 * z_out / z_tot
    theta = like.from_unit(pts)
    p = w / w.sum()
    mean_g = p @ theta
    sd_g = np.sqrt(np.maximum(p @ (theta - mean_g) ** 2, 0.0))
    mean = np.full(model.ndim, np.nan)
    sd = np.full(model.ndim, np.nan)
    names = list(like.names)
    for i, n in enumerate(model.names):
        if n in names:
            mean[i] = mean_g[names.index(n)]
            sd[i] = sd_g[names.index(n)]
    return OracleResult(
        log_z=float(log_z), log_z_err=float(err), mean=mean, sd=sd, names=tuple(model.names),
        n_evals=n_evals + per_axis**d + max(per_axis // 2, 2) ** d, box_low=blo, box_high=bhi,
        outside_fraction=z_out / z_tot,
    )
