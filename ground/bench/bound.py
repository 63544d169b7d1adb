"""``ii bench bound``: how few readings could any design need?  The Cramer-Rao bound of the
locally optimal design (issue 12).

A design that knew the truth ``theta`` would put its readings where they inform the shape most.
For ``n`` readings spread over the candidate points by a design ``xi`` (weights summing to 1),
the Fisher information of the Gaussian sensor model is ``n M(xi)``,
``M(xi) = sum_j xi_j g_j g_j^T / sigma^2``, with ``g_j`` the gradient of the predicted reading
``d_black + (d_white - d_black) f`` at candidate ``j`` with respect to the parameters (the noise
sd ``sigma`` drops out: the mean does not depend on it, so its block of the Fisher matrix is
separate).  An unbiased estimate's sd of parameter ``i`` is then at least
``sqrt([M^-1]_ii / n)`` (Cramer-Rao), so reaching every shape parameter's tolerance ``t_i``
takes at least

    n* = min_xi max_i [M(xi)^-1]_ii / t_i^2

readings (the minimax design; the shape's parameters only: the sensor's are nuisances, as in the
mission's stop).  Inferring the sensor adds parameters and can only raise ``n*``; the ratio of
``n*`` with the sensor inferred to ``n*`` with it known is what self-calibration must cost any
design, however clever, near the truth.

Computed by the multiplicative algorithm for weighted A-optimality (Silvey, Titterington &
Torsney 1978; square-root exponent, Yu 2010), with the weights ``lambda_i`` over the shape
parameters moved toward the worst one (a softmax whose temperature rises), and certified by the
equivalence theorem: for any ``lambda`` in the simplex and any ``xi``,
``n* >= min_xi' phi_lambda(xi') >= 2 phi_lambda(xi) - max_j d_j(xi)``, where
``phi_lambda = sum_i lambda_i [M^-1]_ii / t_i^2`` and ``d_j = g_j^T M^-1 L M^-1 g_j / sigma^2``
(``L = diag(lambda_i / t_i^2)``) is its derivative toward candidate ``j`` (convexity of
``phi_lambda``).  :func:`design_bound` returns that certified ``lower`` bound and the ``upper``
value of the best design it found; their gap says how well the optimum is pinned.

What the bound is not: it is asymptotic (the Cramer-Rao bound of a design that already knows
where the edge is), so it holds no search and no nonlinearity, and a continuous design may need
fewer readings than it has parameters (a design needs at least as many distinct points).  Its
use is the *ratio* between sensor models on the same scene.  The point sensor's reading is a step
of the parameters and has no Fisher information (its families are refused).

Candidates: the field on a grid of ``grid_cm`` cells (centres), and the calibration patches
(:data:`ground.records.PATCHES`, counted as one reading each).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ground.bench.measurements import FamilyScene, belief_sensor, family_scene, scene_seed
from ground.records import PATCHES, TOLERANCE_CM
from ground.science.inquiry import parameter_tolerances
from ground.science.models import Field, Model, make_model
from ground.science.sensor import Patch

__all__ = [
    "BOUND_FAMILIES", "BOUND_SENSORS", "BoundBenchConfig", "DesignBound", "design_bound",
    "mean_gradients", "run", "scene_bounds",
]

BOUND_FAMILIES = ("footprint", "calibrate")
"""Sensor families of ``ii bench measurements`` whose sensor has a footprint (the bound needs
one)."""
BOUND_SENSORS = ("known", "inferred", "levels", "calibrate")
"""What the design's model is told of the sensor: everything (``known``), all but the
footprint's width (``inferred``), only the footprint (``levels``: d_white, d_black and sigma
inferred), nothing (``calibrate``); each inferred parameter with the mission's default prior."""
GRADIENT_STEP = 1e-3
"""Central-difference step of the gradients, as a fraction of each parameter's prior width."""


@dataclass(frozen=True)
class DesignBound:
    """The locally optimal design's readings: ``lower``, the certified lower bound on ``n*``;
    ``upper``, ``n*`` of the best design found (``lower <= n* <= upper``); ``weights``, that
    design over the candidates (sums to 1); ``sd``, the shape parameters' Cramer-Rao sds at
    ``upper`` readings of it (model units); ``iterations`` run."""

    lower: float
    upper: float
    weights: np.ndarray
    sd: np.ndarray
    iterations: int


def design_bound(gradients: np.ndarray, *, sigma: float, targets: np.ndarray,
                 tolerances: np.ndarray, iterations: int = 4000, rtol: float = 1e-3
                 ) -> DesignBound:
    """Readings the locally optimal design needs (module docstring's ``n*``).

    ``gradients`` (m, p): the predicted reading's gradient at each of m candidates, reading units
    per parameter unit; ``sigma``: the noise sd (reading units); ``targets``: indices of the
    parameters whose sds must reach ``tolerances`` (same length, parameter units).  Stops when
    ``upper / lower - 1 < rtol`` or after ``iterations``.  ValueError when the information
    matrix of all candidates together is singular (a parameter no reading informs).
    """
    g = np.asarray(gradients, dtype=float)
    targets = np.asarray(targets, dtype=int)
    tol = np.asarray(tolerances, dtype=float)
    if g.ndim != 2 or not np.all(np.isfinite(g)):
        raise ValueError("bound: gradients must be a finite (m, p) array")
    if not sigma > 0 or len(targets) != len(tol) or not np.all(tol > 0):
        raise ValueError("bound: sigma and every tolerance must be > 0, one tolerance a target")
    m, p = g.shape
    g = g / sigma
    full = g.T @ g / m
    if np.linalg.matrix_rank(full, tol=1e-10 * max(np.abs(full).max(), 1e-300)) < p:
        raise ValueError("bound: a parameter is informed by no candidate (singular Fisher "
                         "information): the model has no gradient there (a point sensor?)")
    xi = np.full(m, 1.0 / m)
    scale = np.zeros(p)
    best_lower, best_upper, best_xi = -math.inf, math.inf, xi
    it = 0
    for it in range(1, iterations + 1):  # noqa: B007 - reported
        mi = np.linalg.inv(g.T @ (g * xi[:, None]))
        c = np.diag(mi)[targets] / tol**2
        if c.max() < best_upper:
            best_upper, best_xi = float(c.max()), xi.copy()
        beta = 2.0 + 0.02 * it  # the softmax's temperature rises toward the worst parameter
        lam = np.exp(beta * (c / c.max() - 1.0))
        lam /= lam.sum()
        scale[:] = 0.0
        scale[targets] = lam / tol**2
        a = mi @ (scale[:, None] * mi)
        d = np.einsum("jp,pq,jq->j", g, a, g)
        phi = float(lam @ c)
        best_lower = max(best_lower, 2.0 * phi - float(d.max()))
        if best_lower > 0 and best_upper / best_lower - 1.0 < rtol:
            break
        xi = xi * np.sqrt(d / phi)
        xi /= xi.sum()
    mi = np.linalg.inv(g.T @ (g * best_xi[:, None]))
    sd = np.sqrt(np.diag(mi)[targets] / best_upper)
    return DesignBound(lower=max(best_lower, 0.0), upper=best_upper, weights=best_xi, sd=sd,
                       iterations=it)


def mean_gradients(model: Model, theta: np.ndarray, x: np.ndarray, y: np.ndarray,
                   known_f: np.ndarray | None = None) -> tuple[np.ndarray, list[str]]:
    """Gradient (m, q) of the predicted reading (:meth:`~ground.science.models.Model.predict`)
    at points ``x``, ``y`` (cm; ``known_f``: white fraction at calibration patches, nan on the
    field) with respect to every parameter of ``model`` but ``sigma``, at ``theta`` (model
    units), by central differences of :data:`GRADIENT_STEP` prior widths; and the names of those
    q parameters, in the model's order."""
    theta = np.asarray(theta, dtype=float)
    names = [n for n in model.names if n != "sigma"]
    cols = [model.names.index(n) for n in names]
    h = GRADIENT_STEP * (model.high - model.low)
    pert = np.repeat(theta[None, :], 2 * len(cols), axis=0)
    for k, i in enumerate(cols):
        pert[2 * k, i] += h[i]
        pert[2 * k + 1, i] -= h[i]
    mu = model.predict(pert, x, y, known_f)
    grads = (mu[0::2] - mu[1::2]) / (2.0 * h[cols])[:, None]
    return grads.T, names


def candidates(field: Field, grid_cm: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``x``, ``y`` (cm) and ``known_f`` of the bound's candidates: the centres of the field's
    ``grid_cm`` cells (``known_f`` nan), then the calibration patches (1 white, 0 black)."""
    xs = np.arange(field.x[0] + grid_cm / 2, field.x[1], grid_cm)
    ys = np.arange(field.y[0] + grid_cm / 2, field.y[1], grid_cm)
    gx, gy = np.meshgrid(xs, ys)
    patches = [Patch(px, py, c) for px, py, c in PATCHES]
    x = np.concatenate([gx.ravel(), [p.x_cm for p in patches]])
    y = np.concatenate([gy.ravel(), [p.y_cm for p in patches]])
    kf = np.concatenate([np.full(gx.size, np.nan), [p.white_fraction for p in patches]])
    return x, y, kf


def scene_bounds(fs: FamilyScene, *, sensors: tuple[str, ...] = BOUND_SENSORS,
                 tolerance_cm: float = TOLERANCE_CM, grid_cm: float = 0.25,
                 model: str = "circle") -> dict[str, DesignBound]:
    """:func:`design_bound` of a family scene ``fs`` for each ``sensors`` belief (one of
    :data:`BOUND_SENSORS`): the shape's parameters to ``tolerance_cm`` (angles as the mission's
    stop scales them), over :func:`candidates` with cells of ``grid_cm``."""
    t = fs.truth
    if not t["psf_fwhm"] > 0:
        raise ValueError("bench bound: the scene's sensor is a point (psf_fwhm 0): its reading "
                         "is a step of the shape and has no Fisher information")
    unknown = [w for w in sensors if w not in BOUND_SENSORS]
    if unknown:
        raise ValueError(f"bench bound: unknown sensor belief {unknown[0]!r}; "
                         f"one of {', '.join(BOUND_SENSORS)}")
    cx, cy, ckf = candidates(Field(), grid_cm)  # the models' field (make_model's default)
    out = {}
    for which in sensors:
        m = make_model(model, sensor=belief_sensor(which, t))
        theta = np.array([t[n] for n in m.names])
        x, y, kf = cx, cy, ckf
        if which == "known":  # no inferred level: the patches tell nothing (and cost nothing)
            x, y, kf = x[np.isnan(kf)], y[np.isnan(kf)], None
        g, names = mean_gradients(m, theta, x, y, kf)
        shape = [p.name for p in m.shape_params]
        tol = parameter_tolerances(m, theta, tolerance_cm)
        out[which] = design_bound(g, sigma=t["sigma"],
                                  targets=np.array([names.index(n) for n in shape]),
                                  tolerances=tol[[m.names.index(n) for n in shape]])
    return out


@dataclass(frozen=True)
class BoundBenchConfig:
    """Options of ``ii bench bound``: ``scenes`` of sensor ``family`` (one of
    :data:`BOUND_FAMILIES`; scene i's seed is :func:`~ground.bench.measurements.scene_seed` of
    ``seed`` and i), the shape ``model``, the stop's ``tolerance_cm`` (cm), the candidates'
    ``grid_cm`` (cm), and an optional ``json_path`` for the per-scene rows."""

    family: str = "calibrate"
    scenes: int = 12
    seed: int = 0
    model: str = "circle"
    tolerance_cm: float = TOLERANCE_CM
    grid_cm: float = 0.25
    json_path: Path | None = None

    def __post_init__(self) -> None:
        if self.family not in BOUND_FAMILIES:
            raise ValueError(f"--family must be one of {', '.join(BOUND_FAMILIES)} (a sensor "
                             f"with a footprint), got {self.family!r}")
        if self.scenes < 1:
            raise ValueError(f"--scenes must be >= 1, got {self.scenes}")
        if self.model not in ("circle", "square"):
            raise ValueError(f"--model must be circle or square, got {self.model!r}")
        if not (math.isfinite(self.tolerance_cm) and self.tolerance_cm > 0):
            raise ValueError(f"--tolerance must be > 0 cm, got {self.tolerance_cm}")
        if not (math.isfinite(self.grid_cm) and 0.05 <= self.grid_cm <= 2.0):
            raise ValueError(f"--grid must be 0.05 to 2 cm, got {self.grid_cm}")


def run(config: BoundBenchConfig) -> int:
    """Print each scene's bounds (lower bound on the readings, per sensor belief) and their
    ratios to ``known``, then the medians; exit code 0."""
    sensors = (("known", "levels", "calibrate") if config.family == "calibrate"
               else ("known", "inferred"))
    print(f"# {config.scenes} {config.family} scenes ({config.model}s, base seed {config.seed}): "
          f"readings the locally optimal design needs for sd <= {config.tolerance_cm:g} cm "
          f"(Cramer-Rao, certified lower bound; candidates on a {config.grid_cm:g} cm grid and "
          f"the patches), the sensor {', '.join(sensors)}; ratio: a belief's lower bound over "
          f"known's upper; {os.cpu_count()} cpus")
    rows: list[dict[str, Any]] = []
    for i in range(config.scenes):
        fs = family_scene(config.family, scene_seed(config.seed, i), config.model)
        b = scene_bounds(fs, sensors=sensors, tolerance_cm=config.tolerance_cm,
                         grid_cm=config.grid_cm, model=config.model)
        row: dict[str, Any] = {"scene": i, "truth": fs.truth}
        for k, v in b.items():
            row[k] = {"lower": v.lower, "upper": v.upper, "iterations": v.iterations,
                      "ratio": v.lower / b["known"].upper,
                      "patch_weight": 0.0 if k == "known"
                      else float(v.weights[-len(PATCHES):].sum())}
        rows.append(row)
        truth = ", ".join(f"{k}={v:.2f}" for k, v in fs.truth.items())
        cells = "  ".join(f"{k} {v.lower:7.2f}" + ("" if k == "known" else
                                                   f" (x{row[k]['ratio']:.2f})")
                          for k, v in b.items())
        print(f"  scene {i:3d} ({truth}): {cells}", flush=True)
    parts = []
    for k in sensors:
        low = np.array([r[k]["lower"] for r in rows])
        text = f"{k} median {np.median(low):.2f}"
        if k != "known":
            ratio = np.array([r[k]["ratio"] for r in rows])
            text += (f" (ratio median {np.median(ratio):.2f}, range {ratio.min():.2f}-"
                     f"{ratio.max():.2f})")
        parts.append(text)
    print(f"# lower bounds: {'; '.join(parts)}")
    if config.json_path is not None:
        args = {k: str(v) if isinstance(v, Path) else v for k, v in vars(config).items()}
        config.json_path.write_text(json.dumps({"args": args, "rows": rows}, indent=1))
    return 0
