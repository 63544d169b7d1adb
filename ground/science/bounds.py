"""Bounds for nested sampling's constrained draws: unions of ellipsoid-and-box clusters.

The constrained move of :mod:`ground.science.nested` draws new points uniformly on ``{L > L*}`` by
rejection from a *bound* that must cover that region (then the draw is exact whatever the
region's shape; Skilling 2006 leaves the constrained move to the implementation). The bounds sit
here, as dynesty's sit in its ``bounding.py``. All coordinates are those of the unit cube (the
prior after the model's transform ``from_unit``), so a bound is dimensionless.

A bound is a :class:`Region`, a union of clusters of the live points, each cluster's region the
intersection ``R_b = E_b & B_b & [0, 1]^d`` of

* an ellipsoid ``E_b = {u : (u - c_b)^T A_b^{-1} (u - c_b) <= 1}``: the points' covariance scaled
  to enclose them (:func:`enclosing_ellipsoid`), expanded by a bootstrap over the points
  (:func:`bootstrap_expansion`; Feroz, Hobson & Bridges 2009, MNRAS 398, 1601; Buchner 2016,
  Stat. Comput. 26, 383) and by a volume factor ``enlarge``, and
* a box ``B_b``: the points' extent pushed out per side (:func:`bounding_box`).

The clusters come from recursive bisection (:func:`split_clusters`: 2-means or a median cut,
kept when the children's volumes sum to less than half the parent's; after the multi-ellipsoid
decomposition of Feroz et al. 2009). :func:`cluster_union` builds the whole bound from the points.
Sampling the union uniformly: cluster ``b`` is picked with probability ``V_b / sum V`` (``V_b``
the volume of the smaller of its ellipsoid and its box), a point is drawn uniformly in that one
and kept if it lies in ``R_b``, and finally kept with probability ``1 / c(u)`` where ``c(u)`` is
the number of clusters holding it (:meth:`Region.count`), which makes the density uniform on the
union. The unit ball's volume is ``V_d = pi^(d/2) / Gamma(d/2 + 1)`` (:func:`log_unit_ball`), so
``V(E_b) = V_d sqrt(det A_b)``.

Every function is deterministic given its ``rng``; the sampler relies on the exact order of the
random draws for its bit-identical results.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "Region", "bootstrap_expansion", "bounding_box", "cluster_union", "enclosing_ellipsoid",
    "fit_cluster", "log_unit_ball", "split_clusters", "two_means",
]


def bounding_box(p: np.ndarray, pad: float, outer: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Bounding box of points ``p`` (k, d) pushed out per side and clipped to the unit cube.

    The push per side is ``max(pad, 2/(k-1))`` times the points' extent along each axis (``k``
    uniform points on an interval leave about ``1/(k-1)`` of their extent empty beyond each
    extreme).  The outer (probe) box is pushed by twice that plus half the extent.
    """
    lo = p.min(axis=0)
    hi = p.max(axis=0)
    w = np.maximum(hi - lo, 1e-9)
    f = max(pad, 2.0 / max(len(p) - 1, 1))
    if outer:
        f = 2.0 * f + 0.5
    return np.clip(lo - f * w, 0.0, 1.0), np.clip(hi + f * w, 0.0, 1.0)


def enclosing_ellipsoid(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Smallest scaled-covariance ellipsoid ``(u - c)^T A^{-1} (u - c) <= 1`` enclosing ``p``."""
    k, d = p.shape
    c = p.mean(axis=0)
    x = p - c
    cov = x.T @ x / max(k - 1, 1)
    cov += 1e-12 * max(float(np.trace(cov)), 1e-12) * np.eye(d)
    inv = np.linalg.inv(cov)
    scale = float(np.einsum("ni,ij,nj->n", x, inv, x).max())
    return c, cov * max(scale, 1e-12)


def bootstrap_expansion(p: np.ndarray, rng: np.random.Generator, n_boot: int) -> float:
    """Factor on ``A`` (squared axes) that makes the ellipsoid of ``p`` cover left-out points.

    As in MultiNest (Feroz, Hobson & Bridges 2009) and Buchner (2016): fit the ellipsoid on each of
    ``n_boot`` resamples (with replacement) and measure how far out, in units of its own scale,
    the points left out of the resample fall; the largest such ratio (at least 1) is returned.
    All resamples are processed at once.
    """
    k, d = p.shape
    if n_boot <= 0 or k <= d + 1:
        return 1.0
    idx = rng.integers(k, size=(n_boot, k))
    counts = np.zeros((n_boot, k))
    np.add.at(counts, (np.arange(n_boot)[:, None], idx), 1.0)
    cb = counts @ p / k
    x = p[None, :, :] - cb[:, None, :]
    cov = np.einsum("bk,bki,bkj->bij", counts, x, x) / (k - 1)
    cov += 1e-12 * np.eye(d) * np.maximum(np.trace(cov, axis1=1, axis2=2), 1e-12)[:, None, None]
    m2 = np.einsum("bki,bij,bkj->bk", x, np.linalg.inv(cov), x)
    inside = counts > 0
    out_max = np.where(inside, -np.inf, m2).max(axis=1)
    in_max = np.where(inside, m2, -np.inf).max(axis=1)
    ok = np.isfinite(out_max) & (in_max > 0)
    if not ok.any():
        return 1.0
    return max(1.0, float((out_max[ok] / in_max[ok]).max()))


class Region:
    """A union of clusters, each ``R_b = ellipsoid_b & box_b & unit cube`` (unit-cube coords).

    Uniform sampling on the union: pick cluster ``b`` with probability ``V_b / sum V``, where
    ``V_b`` is the volume of the smaller of its ellipsoid and its box, draw uniformly in that
    one, keep the point if it lies in ``R_b``; the kept points have density proportional to the
    number ``c(u)`` of clusters containing them, so a point is finally kept with probability
    ``1/c(u)``.  That thinning does not depend on the likelihood and is applied only to points
    that passed ``L > L*``.
    """

    def __init__(self, centres: np.ndarray, shapes: np.ndarray, lo: np.ndarray, hi: np.ndarray):
        self.c = np.asarray(centres, dtype=float)
        self.a = np.asarray(shapes, dtype=float)
        self.lo = np.asarray(lo, dtype=float)
        self.hi = np.asarray(hi, dtype=float)
        self.chol = np.linalg.cholesky(self.a)
        self.inv = np.linalg.inv(self.a)
        ell = log_unit_ball(self.c.shape[1]) + np.log(np.diagonal(self.chol, axis1=1, axis2=2)).sum(
            axis=1
        )
        with np.errstate(divide="ignore"):
            box = np.log(self.hi - self.lo).sum(axis=1)
        self.from_box = box <= ell
        self.log_vol = np.minimum(box, ell)
        w = np.exp(self.log_vol - self.log_vol.max())
        self.prob = w / w.sum()

    @property
    def n(self) -> int:
        return len(self.c)

    @property
    def volume(self) -> float:
        """Sum of the proposal volumes (an upper bound of the union's volume, unit-cube units)."""
        return float(np.exp(self.log_vol).sum())

    def outer(self) -> Region:
        """Probe region: ellipsoid axes doubled, boxes pushed out as in :func:`bounding_box`
        (``outer``)."""
        w = self.hi - self.lo
        return Region(
            self.c, 4.0 * self.a, np.clip(self.lo - w, 0.0, 1.0), np.clip(self.hi + w, 0.0, 1.0)
        )

    def _inside(self, u: np.ndarray, b: int) -> np.ndarray:
        """Mask of points inside cluster ``b``'s ellipsoid and box."""
        x = u - self.c[b]
        ok = np.einsum("ni,ij,nj->n", x, self.inv[b], x) <= 1.0
        return ok & np.all((u >= self.lo[b]) & (u <= self.hi[b]), axis=1)

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """Up to ``n`` points from the mixture, in random order (those outside R_b dropped)."""
        d = self.c.shape[1]
        counts = [n] if self.n == 1 else rng.multinomial(n, self.prob)
        out = []
        for b, nb in enumerate(counts):
            if nb == 0:
                continue
            if self.from_box[b]:
                u = self.lo[b] + rng.random((nb, d)) * (self.hi[b] - self.lo[b])
            else:
                z = rng.standard_normal((nb, d))
                z *= (rng.random(nb) ** (1.0 / d) / np.linalg.norm(z, axis=1))[:, None]
                u = self.c[b] + z @ self.chol[b].T
                u = u[np.all((u >= 0.0) & (u <= 1.0), axis=1)]
            out.append(u[self._inside(u, b)])
        if len(out) == 1:
            return out[0]
        u = np.concatenate(out)
        return u[rng.permutation(len(u))]

    def count(self, u: np.ndarray) -> np.ndarray:
        """Number of clusters whose region contains each point, shape (n,)."""
        c = np.zeros(len(u), dtype=int)
        for b in range(self.n):
            c += self._inside(u, b)
        return c


def log_unit_ball(d: int) -> float:
    """log volume of the unit ball in ``d`` dimensions."""
    return 0.5 * d * math.log(math.pi) - math.lgamma(0.5 * d + 1.0)


def fit_cluster(
    p: np.ndarray, pad: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    """(centre, shape, box lo, box hi, log proposal volume) of one cluster, not yet expanded."""
    c, a = enclosing_ellipsoid(p)
    lo, hi = bounding_box(p, pad)
    ell = log_unit_ball(p.shape[1]) + 0.5 * float(np.linalg.slogdet(a)[1])
    with np.errstate(divide="ignore"):
        box = float(np.log(hi - lo).sum())
    return c, a, lo, hi, min(ell, box)


def two_means(p: np.ndarray) -> np.ndarray | None:
    """Labels (0/1) of a 2-means split in coordinates whitened by the points' covariance."""
    k, d = p.shape
    x = p - p.mean(axis=0)
    cov = x.T @ x / (k - 1) + 1e-12 * np.eye(d)
    z = x @ np.linalg.cholesky(np.linalg.inv(cov))
    _, _, vt = np.linalg.svd(z, full_matrices=False)
    proj = z @ vt[0]
    cen = np.stack([z[np.argmin(proj)], z[np.argmax(proj)]])
    lab = np.zeros(k, dtype=int)
    for it in range(20):
        new = np.argmin(((z[:, None, :] - cen[None]) ** 2).sum(axis=2), axis=1)
        if it and np.array_equal(new, lab):
            break
        lab = new
        if lab.min() == lab.max():
            return None
        cen = np.stack([z[lab == j].mean(axis=0) for j in (0, 1)])
    return lab


def split_clusters(
    p: np.ndarray,
    pad: float,
    min_leaf: int,
    split: bool,
    shrink: float = 0.5,
    depth: int = 0,
    here: tuple | None = None,
) -> list[np.ndarray]:
    """Recursive bisection of points into clusters (after Feroz et al. 2009).

    Candidate bisections: 2-means (started from the ends of the principal axis, in coordinates
    whitened by the cluster's covariance), and a cut at the median of the parameter with the
    largest spread (which follows regions curved along one parameter, e.g. a square's position
    drifting with its angle).  The candidate whose children's proposal volumes (smaller of
    ellipsoid and box) sum lowest is kept if that sum is below ``shrink`` times the cluster's
    own; then recurse.  Returns the point sets.
    """
    here = here or fit_cluster(p, pad)
    k, d = p.shape
    if not split or k < 2 * min_leaf or depth >= 5:
        return [p]
    j = int(np.argmax(p.std(axis=0)))
    cands = [two_means(p), (p[:, j] > np.median(p[:, j])).astype(int)]
    best = None
    for lab in cands:
        if lab is None:
            continue
        n1 = int(lab.sum())
        if min(n1, k - n1) < min_leaf:
            continue
        p0, p1 = p[lab == 0], p[lab == 1]
        f0, f1 = fit_cluster(p0, pad), fit_cluster(p1, pad)
        v = float(np.logaddexp(f0[4], f1[4]))
        if best is None or v < best[0]:
            best = (v, p0, p1, f0, f1)
    if best is None or best[0] >= math.log(shrink) + here[4]:
        return [p]
    _, p0, p1, f0, f1 = best
    args = (pad, min_leaf, split, shrink, depth + 1)
    return split_clusters(p0, *args, here=f0) + split_clusters(p1, *args, here=f1)



def cluster_union(points: np.ndarray, rng: np.random.Generator, *, pad: float, min_leaf: int,
                  split: bool, enlarge: float, n_boot: int) -> Region:
    """The bound around ``points`` (k, d) in unit-cube coordinates: their clusters
    (:func:`split_clusters`, one only unless ``split``), each ellipsoid expanded by the bootstrap
    factor (``n_boot`` resamples drawn from ``rng``) times ``enlarge**(2/d)`` on ``A`` (a volume
    factor ``enlarge``), each box pushed out by ``pad`` (a fraction of the extent per side)."""
    groups = split_clusters(points, pad, min_leaf, split)
    cs, shapes, los, his = [], [], [], []
    d = points.shape[1]
    for g in groups:
        c, a = enclosing_ellipsoid(g)
        grow = bootstrap_expansion(g, rng, n_boot) * enlarge ** (2.0 / d)
        lo, hi = bounding_box(g, pad)
        cs.append(c)
        shapes.append(a * grow)
        los.append(lo)
        his.append(hi)
    return Region(np.array(cs), np.array(shapes), np.array(los), np.array(his))
