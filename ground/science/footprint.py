"""The footprint's mass over a shape: the white fraction ``f`` a Gaussian-footprint sensor sees.

The sensor's footprint is an isotropic 2-D Gaussian of standard deviation ``s`` cm centred on the
reading point (``s = psf_fwhm / FWHM_PER_SD``; Malakar, Gladkov & Knuth 2013 found a single
Gaussian enough for the LEGO light sensor).  ``f`` is its probability mass over the white shape.

Disc (radius ``r``, point at distance ``d`` from its centre)
    ``f = P[chi'^2_2(nc = (d/s)^2) <= (r/s)^2]``, the non-central chi-square CDF
    (:func:`disc_mass_exact`, ``scipy.special.chndtr``, about 0.5 us per value).  It depends only
    on ``(d/s, r/s)``, so :func:`disc_mass` tabulates it once per process and interpolates
    bilinearly, about ten times faster.  Table coordinates: the depth inside the edge in
    footprint sds, ``t = (r - d)/s``, on ``[-8.5, 8.5]`` in steps of 0.0125 (beyond it ``f``
    is 0 or 1 to better than 1e-16), and the curvature coordinate ``z = c/(c + r/s)``, ``c = 3``,
    on ``[0, 1]`` in 1024 steps (``z = 0`` is the straight edge, ``f = Phi(t)``; ``z = 1`` a
    disc of radius 0).  ``z`` depends only on the hypothesis, so its weights cost nothing per
    reading point.  Error bound: :data:`DISC_ERROR_BOUND` = 2.5e-5 (absolute, in ``f``): the
    bilinear bound ``(h_t^2 max|f_tt| + h_z^2 max|f_zz|) / 8`` from the table's own second
    differences (over the entries interpolation reaches) is 2.3e-5, and the largest error
    measured against the exact CDF, over random points and the cell midpoints where bilinear
    interpolation is worst, is 1.0e-5 (tests/test_footprint.py checks both).  A reading error of
    ``(d_white - d_black) * 2.5e-5`` is 1/400 of the smallest noise sd the default priors allow
    (0.01).
Square (half-side ``h``, the point at ``(u, v)`` in the square's own frame)
    The isotropic Gaussian factorizes along the square's axes:
    ``f = [Phi((h - u)/s) - Phi((-h - u)/s)] [Phi((h - v)/s) - Phi((-h - v)/s)]``, exact to the
    rounding of ``scipy.special.ndtr`` (:func:`square_mass`).

Everything is vectorized over hypotheses x points: ``d``, ``u``, ``v`` have shape (n, m), the
shape's size and ``s`` (n, 1) (or scalars).  Lengths in cm.
"""

from __future__ import annotations

from functools import cache

import numpy as np
from scipy.special import chndtr, ndtr

__all__ = [
    "DISC_ERROR_BOUND", "DISC_T", "disc_mass", "disc_mass_exact", "disc_table", "square_mass",
]

DISC_T = 8.5
"""Half-width of the table's depth axis, footprint sds: beyond it the disc's ``f`` is 0 or 1."""
DISC_ERROR_BOUND = 2.5e-5
"""Bound on ``|disc_mass - disc_mass_exact|`` (absolute error of ``f``)."""
_NT = 1361  # depth nodes: step 17 / 1360 = 0.0125 sd
_NZ = 1025  # curvature nodes: step 1 / 1024
_C = 3.0  # z = c / (c + r/s): spreads the small discs (r ~ s), where f changes fastest, over z
_S_MIN = 1e-9  # cm: a narrower footprint is a point (t clips to +-DISC_T)


@cache
def disc_table() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(t nodes, z nodes, f table (nz, nt), its differences along t (nz, nt)), built once.

    Only entries that interpolation can reach are computed exactly (``t <= r/s`` plus two
    cells: a point is never deeper than the centre); the others are set to those at the
    centre's depth so that the table stays smooth.
    """
    t = np.linspace(-DISC_T, DISC_T, _NT)
    z = np.linspace(0.0, 1.0, _NZ)
    with np.errstate(divide="ignore"):
        b = np.where(z > 0, _C * (1.0 - z) / z, np.inf)  # r / s per row
    f = np.empty((_NZ, _NT))
    f[0] = ndtr(t)  # the straight edge
    f[-1] = 0.0  # a disc of radius 0
    step = t[1] - t[0]
    for j in range(1, _NZ - 1):
        reach = t <= b[j] + 2 * step
        a = b[j] - t[reach]
        f[j, reach] = chndtr(b[j] ** 2, 2, a * a)
        f[j, ~reach] = f[j, reach][-1]
    np.clip(f, 0.0, 1.0, out=f)
    dif = np.zeros_like(f)
    dif[:, :-1] = np.diff(f, axis=1)
    return t, z, f, dif


def disc_mass(d: np.ndarray, r: np.ndarray | float, s: np.ndarray | float) -> np.ndarray:
    """Footprint mass over a disc by the table (error <= :data:`DISC_ERROR_BOUND`).

    d: distances (n, m), cm, from each hypothesis' centre to each point; r: radii (n, 1) cm;
    s: footprint sds (n, 1) or a scalar, cm (below 1e-9 cm: a point, ``f`` 0 or 1).
    Returns ``f`` (n, m) in [0, 1].
    """
    _, _, tab, dif = disc_table()
    tab_flat, dif_flat = tab.ravel(), dif.ravel()
    d = np.asarray(d, dtype=float)
    r = np.asarray(r, dtype=float)
    s = np.maximum(np.asarray(s, dtype=float), _S_MIN)
    ht = 2.0 * DISC_T / (_NT - 1)
    # index along t: (t + T) / h_t with t = (r - d) / s, as c0 - d * c1 per hypothesis
    c1 = 1.0 / (s * ht)
    c0 = (r + DISC_T * s) * c1
    it = c0 - d * c1
    np.clip(it, 0.0, _NT - 1.000001, out=it)
    i0 = it.astype(np.intp)
    it -= i0  # now the fraction along t
    jz = np.clip(_C * s / (_C * s + r) * (_NZ - 1), 0.0, _NZ - 1.000001)
    j0 = jz.astype(np.intp)
    be = jz - j0
    i0 += j0 * _NT
    f0 = tab_flat[i0]
    f0 += it * dif_flat[i0]
    i0 += _NT
    f1 = tab_flat[i0]
    f1 += it * dif_flat[i0]
    f1 -= f0
    f1 *= be
    f0 += f1
    return f0


def disc_mass_exact(d: np.ndarray, r: np.ndarray | float, s: np.ndarray | float) -> np.ndarray:
    """Footprint mass over a disc, exact: the non-central chi-square CDF with 2 degrees of
    freedom, ``chndtr((r/s)^2, 2, (d/s)^2)`` (arguments as :func:`disc_mass`)."""
    d = np.asarray(d, dtype=float)
    s = np.asarray(s, dtype=float)
    return np.clip(chndtr((np.asarray(r, dtype=float) / s) ** 2, 2, (d / s) ** 2), 0.0, 1.0)


def square_mass(u: np.ndarray, v: np.ndarray, h: np.ndarray | float,
                s: np.ndarray | float) -> np.ndarray:
    """Footprint mass over a square of half-side ``h`` (n, 1) cm, the points at (u, v) (n, m)
    cm in its own frame, footprint sd ``s`` (n, 1) or scalar cm (> 0):
    ``[Phi((h-u)/s) - Phi((-h-u)/s)] [Phi((h-v)/s) - Phi((-h-v)/s)]``, exact."""
    inv = 1.0 / np.maximum(np.asarray(s, dtype=float), _S_MIN)
    hs = np.asarray(h, dtype=float) * inv
    us = np.asarray(u, dtype=float) * inv
    vs = np.asarray(v, dtype=float) * inv
    fu = ndtr(hs - us) - ndtr(-hs - us)
    fv = ndtr(hs - vs) - ndtr(-hs - vs)
    return np.clip(fu * fv, 0.0, 1.0)
