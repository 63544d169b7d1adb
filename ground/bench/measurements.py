"""``ii bench measurements``: how many readings each inquiry strategy needs.

Seeded scenes are drawn from the prior of ``--model`` (default circle); every strategy runs on the
same scenes with the same sensor noise sequence, until every parameter's posterior sd is below
``--tolerance`` (cm) or a cap on readings.  Strategies:

* ``ours``: the default inquiry (``hybrid`` criterion: exact mixture entropy while searching,
  tolerance-scaled variance reduction once found; scored with thousands of weighted posterior
  samples; coarse-to-fine candidate grid).
* ``ours-entropy``: the same with the entropy criterion throughout (paper eq. 14, exact).
* ``ours-nostop``: ``ours`` without the stop-aware variance target (ablation).
* ``ours-k150``: ``ours`` scored with the K = 150 resampled hypotheses only (ablation: what
  scoring with many weighted samples buys).
* ``paper``: the paper's inquiry: K = 150 equally weighted hypotheses, one simulated reading per
  hypothesis, histogram entropy, a single jittered grid (no refinement).
* ``ours-d4``: ``ours`` planning 4 readings ahead (issue 13: :mod:`ground.science.plan`), its
  plans walked by the in-process edge emulator to their leaves before the ground hears of any
  reading (the outage, worst case); ``ours-d4-lag1``: the same edge telling every reading
  before it goes on (the plan kept and extended while the full posterior agrees with it).
* ``ours-d4-ahead2``, ``ours-d12-ahead9``: the remote mission's pipeline (issue 13): the edge
  walks 2 (9: a 10 s cut at the arm's 1 s per reading, or a 5 s one-way link) readings ahead of
  the readings the ground was told, which it is told one per step
  (:func:`ground.mission.loop.run_ahead`); the readings past the stop go unused.
* ``ours-look2``: ``ours`` choosing each point by two-step lookahead among its 4 best
  candidates (the expected information of the reading and of the best follow-up for each
  outcome; optional part of issue 13).
* ``random``: readings at uniformly random points of the field.  Inference is run only on a
  geometric schedule of reading counts and then bisected, so the reported count is the first
  count on that search at which the posterior meets the tolerance.
* ``raster``: a full raster of the field at spacings from 2 cm down to 0.25 cm (see
  ``RASTER_SPACINGS``); per scene the coarsest one whose posterior meets the tolerance counts
  (its number of points).  A scanning instrument cannot choose its spacing per scene, so the
  finest of these spacings (the one raster that serves every scene) is printed too
  (:func:`fixed_raster`, assuming a finer raster never loses a scene).

Printed per strategy: median, mean, 90th percentile and maximum readings (over all scenes, a
scene that did not converge counts with its cap), fraction converged, fraction of scenes whose
truth lies inside the 95% credible interval of every parameter (and per parameter), median
compute per step (inference + inquiry, s) and, for the adaptive strategies, the information the
readings carried (:func:`final_bits`: median bits, and median bits per reading).  Readings
needed = bits at the stop / bits per reading: the first is set by the shape of the final
region, the second by how evenly each reading splits the hypotheses.  Nothing is asserted.

Sensor families (``--family``, :data:`FAMILIES`; issue 12).  Each draws seeded circle scenes
(centre from the prior, ``r`` uniform in 2-15 cm unless said) with a true sensor drawn from the
family's ranges, and runs several *grounds*, each a sensor model the ground believes, on the
same scenes and the same sensor noise sequence; the point-sensor ground (``point``: levels 1/0,
sigma 0.1, no footprint) runs beside the others:

* ``footprint``: FWHM 1-2.5 cm, levels 1/0, sigma 0.1; grounds ``known`` (told the footprint),
  ``inferred`` (infers the FWHM over ``PSF_FWHM_PRIOR``, told the levels) and ``point``;
* ``levels``: d_white 0.5-0.9, d_black 0.05-0.4, sigma 0.03-0.12, FWHM 0.3-2.5 cm; grounds
  ``calibrate`` (``--calibrate``: everything inferred, the calibration patches on offer) and
  ``point``; ``calibrate`` is the same family (the same scenes) with issue 12's goals for the
  self-calibrating ground printed after the table (:func:`calibrate_goals`: median readings,
  converged fraction, ``x0, y0, r, d_white, d_black`` within 2 sd, the median of the steps' CPU,
  ``step_cpu_s``, at 15-25 readings and over all steps with its ratio to the point sensor's,
  beside the mean CPU per step and the median wall s/step) and a third ground,
  ``calibrate-shape``: the same, its readings chosen by their information about the shape alone,
  the levels and noise marginalized (``InquiryConfig(information_target="shape")``), and
  ``paper``: the point ground on the same circle seen by the paper's sensor (a point, levels
  1/0, sigma 0.1), the point sensor's own case, whose compute per step is the goals' baseline
  when it runs (else the ``point`` ground's, which stops early as ``model_misfit`` on these
  scenes); and ``calibrate-var``: ``calibrate`` choosing, once the shape is found, by the
  expected reduction of the shape's variances (``InquiryConfig(sensor_criterion="hybrid")``);
  and ``calibrate-first``: ``calibrate`` reading each calibration patch once before the field
  (``InquiryConfig(calibrate_first=True)``); and ``known``: told the true sensor (levels,
  noise and footprint), the floor a calibrating ground can approach on the same scenes; and
  ``calibrate-edge``: ``calibrate`` choosing by the information about the shape alone, the
  levels, noise and footprint marginalized (``InquiryConfig(information_target="edge")``);
  ``calibrate-first2``: ``calibrate`` reading each patch twice, in turn, before the field
  (``calibrate_rounds=2``), and ``calibrate-edge2``: the same with the ``edge`` target;
  ``carried``: a ground that calibrated on an earlier mission of the same sensor
  (:func:`earlier_scene`: another circle, the same true sensor; a ``calibrate`` mission) and
  carries that calibration (``--sensor-from``: :meth:`SensorModel.carried` of the earlier
  summary), reading each patch once first to check it (as ``--sensor-from`` does), the earlier
  mission's readings in its ``extra`` (``first_readings``);
* ``misfit-psf``: FWHM 2.5-3.5 cm, levels 1/0; ``misfit-levels``: levels 0.7/0.25, a point
  sensor; ground ``point`` (is the misfit reported?) beside ``known`` (the right model: is an
  alarm raised?);
* ``offfield``: the circle's centre 1-3 cm off the field on a random side, ``r`` 4-8 cm, a point
  sensor; grounds ``point`` (the paper's prior: should end ``prior_boundary``) and ``wide``
  (``--prior x0=-10:30,y0=-10:40``, which holds the truth: should converge and cover it).

Printed per ground: readings (median, mean, p90, max), the fraction converged, the stop
reasons, the fraction of scenes whose every true parameter lies within 2 posterior sd (and per
parameter, the inferred sensor parameters included), the median compute per step (wall time:
inference + inquiry) and its ratio to the point-sensor ground's in the same run, and the CPU time
per step (the mission's process time over its steps, mean; less noisy on a loaded machine) and
its ratio.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from ground.mission.config import DEFAULT_N_LIVE, MissionConfig
from ground.mission.loop import run_mission, step_rng
from ground.mission.sources import SCENE_PURPOSE, SceneSource, prior_scene, simulated_scene
from ground.mission.summary import build_summary, sensor_calibration
from ground.records import D_BLACK, D_WHITE, PATCHES, PSF_FWHM_PRIOR, SIGMA
from ground.science import nested
from ground.science.inquiry import InquiryConfig, parameter_tolerances, posterior_stats
from ground.science.models import Data, Field, Levels, make_model
from ground.science.sensor import SENSOR_PARAMETERS, Inferred, Known, Patch, SensorModel
from ground.views.console import Progress

ADAPTIVE: dict[str, InquiryConfig] = {
    "ours": InquiryConfig(),
    "ours-entropy": InquiryConfig(criterion="entropy"),
    "ours-nostop": InquiryConfig(stop_aware=False),
    "ours-k150": InquiryConfig(scoring="resampled"),
    "paper": InquiryConfig(criterion="entropy", estimator="histogram", scoring="resampled",
                           refine_levels=0, search_spacing_cm=None),
    "ours-d4": InquiryConfig(),
    "ours-d4-lag1": InquiryConfig(),
    "ours-look2": InquiryConfig(),
    "ours-d4-ahead2": InquiryConfig(),
    "ours-d12-ahead9": InquiryConfig(),
}
PLANNED: dict[str, tuple[int, int | None]] = {"ours-d4": (4, None), "ours-d4-lag1": (4, 1)}
AHEAD: dict[str, tuple[int, int]] = {"ours-d4-ahead2": (4, 2), "ours-d12-ahead9": (12, 9)}
"""Strategies whose edge walks ahead of the ground: (plan depth, readings ahead)."""
LOOKAHEADS: dict[str, int] = {"ours-look2": 4}
"""Strategies that choose each point by two-step lookahead among this many candidates."""
"""Strategies that plan ahead (issue 13): (plan depth, the emulated edge's readings per ground
update, None: the whole path a plan holds, the outage case; see
:func:`ground.mission.loop.run_planned`)."""
STRATEGIES = (*ADAPTIVE, "random", "raster")
WIDE_PRIOR = {"x0": (-10.0, 30.0), "y0": (-10.0, 40.0)}
"""The ``offfield`` family's ``wide`` ground's prior box (cm): it holds every off-field centre
the family draws."""
FAMILIES: dict[str, tuple[str, ...]] = {
    "prior": STRATEGIES,
    "footprint": ("known", "inferred", "point"),
    "levels": ("calibrate", "point"),
    "calibrate": ("calibrate", "point", "calibrate-shape", "paper", "calibrate-var",
                  "calibrate-first", "known", "calibrate-edge", "calibrate-first2",
                  "calibrate-edge2", "carried"),
    "misfit-psf": ("point", "known"),
    "misfit-levels": ("point", "known"),
    "offfield": ("point", "wide"),
}
"""The scene families and the grounds (strategies for ``prior``) each runs, in order."""
_FAMILY_PURPOSE = 91
RASTER_SPACINGS = (2.0, 1.75, 1.5, 1.25, 1.0, 0.85, 0.7, 0.6, 0.5, 0.4, 0.3, 0.25)
_RANDOM_PURPOSE = 77


@dataclass(frozen=True)
class MeasurementsBenchConfig:
    """Options of ``ii bench measurements``.

    scenes: number of scenes; seed: base seed of the scenes (:func:`scene_seed`).
    strategies: subset of :data:`STRATEGIES`, run in this order.
    model: scene prior and fitted model.
    scene_size: draw the scenes' size (circle r, square half, cm) uniformly in [lo, hi] instead
        of from the prior (the fitted model's prior is unchanged); None: the prior.
    tolerance_cm: posterior sd tolerance, cm.
    levels: sensor levels and noise sd (reading units).
    max_measurements: cap for the adaptive strategies; random_max: cap for random points.
    n_live: nested-sampling live points.
    json_path: also write per-scene results here.
    quiet: no per-scene lines.
    family: the scene family (:data:`FAMILIES`; ``prior``: the scenes and strategies above,
        else a sensor family whose grounds ``strategies`` names, default all of them).
    """

    scenes: int = 50
    seed: int = 0
    strategies: tuple[str, ...] = STRATEGIES
    model: str = "circle"
    scene_size: tuple[float, float] | None = None
    tolerance_cm: float = 0.25
    levels: Levels = field(default_factory=Levels)
    max_measurements: int = 200
    random_max: int = 1500
    n_live: int = DEFAULT_N_LIVE
    json_path: Path | None = None
    quiet: bool = False
    family: str = "prior"

    def __post_init__(self) -> None:
        if self.family not in FAMILIES:
            raise ValueError(f"bench measurements: unknown family {self.family!r}; choose from "
                             f"{list(FAMILIES)}")
        known = FAMILIES[self.family]
        bad = [s for s in self.strategies if s not in known]
        if bad:
            what = "strategies" if self.family == "prior" else f"grounds of {self.family}"
            raise ValueError(f"bench measurements: unknown {what} {bad}; choose from "
                             f"{list(known)}")
        if self.scenes < 1:
            raise ValueError(f"bench measurements: scenes must be >= 1, got {self.scenes}")

    def to_dict(self) -> dict[str, Any]:
        """Plain data (the ``args`` of the ``--json`` file)."""
        d = asdict(self)
        d["strategies"] = list(self.strategies)
        d["scene_size"] = None if self.scene_size is None else list(self.scene_size)
        d["json_path"] = None if self.json_path is None else str(self.json_path)
        return d


@dataclass
class SceneResult:
    """One strategy on one scene: readings used, converged, coverage per parameter, compute."""

    strategy: str
    scene: int
    truth: list[float]
    n: int
    converged: bool
    covered: dict[str, bool]
    step_s: list[float] = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)


def bench_scene(model: str, seed: int, levels: Levels,
                size: tuple[float, float] | None = None) -> Any:
    """Scene ``seed`` drawn from ``model``'s prior; with ``size`` (cm), its size parameter
    (``r`` or ``half``, index 2) redrawn uniformly in that range from the same generator."""
    if size is None:
        return prior_scene(model, seed, levels, Field())
    m = make_model(model, levels, Field())
    rng = np.random.default_rng([int(seed), SCENE_PURPOSE])
    theta = m.sample_prior(1, rng)[0]
    theta[2] = rng.uniform(*size)
    return simulated_scene(model, theta, levels, Field())


def scene_seed(base: int, i: int) -> int:
    """Mission/sensor/scene seed of scene ``i`` of a run with base seed ``base``."""
    return int(base) * 100_003 + int(i)


def _covers(model: Any, theta: np.ndarray, weights: np.ndarray, truth: Sequence[float]
            ) -> tuple[dict[str, bool], np.ndarray]:
    st = posterior_stats(model, theta, weights)
    cov = st.covers(truth)
    return dict(zip(model.names, map(bool, cov), strict=True)), st.sd


def run_adaptive(name: str, scene: Any, i: int, seed: int, config: MeasurementsBenchConfig
                 ) -> SceneResult:
    """An adaptive strategy on one scene: a full mission (planned ones: :data:`PLANNED`)."""
    depth, lag = PLANNED.get(name, (1, None))
    depth, ahead = AHEAD.get(name, (depth, None))
    cfg = MissionConfig(model=config.model, levels=config.levels,
                        tolerance_cm=config.tolerance_cm,
                        max_measurements=config.max_measurements, seed=seed,
                        n_live=config.n_live, inquiry=ADAPTIVE[name],
                        compare_models=(config.model,), plan_depth=depth,
                        lookahead=LOOKAHEADS.get(name, 0))
    res = run_mission(cfg, SceneSource(scene, seed=seed), edge_lag=lag, edge_ahead=ahead)
    truth = list(scene.shape.params)
    step_s = list(np.add(res.timing["inference_s"], res.timing["inquiry_s"]))
    return SceneResult(name, i, truth, res.n_measurements, res.converged,
                       res.interval_covers(truth), step_s,
                       {"bits": final_bits(res, cfg), "stop_reason": res.stop_reason})


def final_bits(res: Any, config: MissionConfig) -> float:
    """Information of a mission's readings, ``log2(L_max / Z)`` bits (``Z`` the fitted model's
    final evidence, ``L_max`` :meth:`ground.science.models.Model.max_log_likelihood`).  With the
    levels
    many sigma apart the likelihood is ``L_max`` on the region the readings leave and about 0
    elsewhere, so this is ``log2(prior volume / final region volume)``: what the readings
    told, against the at most 1 bit a binary reading can carry."""
    model = config.make_model()
    data = Data.empty()
    for m in res.measurements:
        data = data.append(*m.point, m.value)
    log_z = res.models[config.model]["log_evidence"]
    return float((model.max_log_likelihood(data) - log_z) / math.log(2))


def _infer_check(model: Any, data: Data, seed: int, n: int, tol_cm: float, n_live: int
                 ) -> tuple[bool, Any, Any, float]:
    t = time.perf_counter()
    m = max(len(data), 1)
    res = nested.run_nested(model, data, n_live=n_live, rng=step_rng(seed, n, 0),
                            max_batch=max(500, int(4_000_000 // m)))
    w = np.exp(res.log_w - res.log_w.max())
    st = posterior_stats(model, res.theta, w)
    tol = parameter_tolerances(model, st.mean, tol_cm)
    return bool(np.all(st.sd < tol)), res, w, time.perf_counter() - t


def run_random(scene: Any, i: int, seed: int, config: MeasurementsBenchConfig) -> SceneResult:
    """Uniform random points: geometric schedule of counts, then bisection."""
    from sim.scene import Sensor

    model = make_model(config.model, config.levels, Field())
    fld = model.field
    rng = np.random.default_rng([seed, _RANDOM_PURPOSE])
    cap = int(config.random_max)
    xy = np.column_stack([rng.uniform(*fld.x, cap), rng.uniform(*fld.y, cap)])
    sensor = Sensor(scene, seed=seed)
    values = np.array([sensor.read(x, y) for x, y in xy])
    truth = list(scene.shape.params)
    times: list[float] = []
    cache: dict[int, tuple[bool, Any, Any]] = {}

    def check(n: int) -> bool:
        if n not in cache:
            ok, res, w, dt = _infer_check(model, Data(xy[:n, 0], xy[:n, 1], values[:n]), seed,
                                          n, config.tolerance_cm, config.n_live)
            times.append(dt)
            cache[n] = (ok, res, w)
        return cache[n][0]

    lo, hi = 0, None
    n = 8
    while n <= cap:
        if check(n):
            hi = n
            break
        lo = n
        n = cap if n == cap else min(cap, int(math.ceil(n * 1.5)))
        if lo == cap:
            break
    if hi is None:
        cov, _ = _covers(model, cache[lo][1].theta, cache[lo][2], truth)
        return SceneResult("random", i, truth, cap, False, cov, times)
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if check(mid):
            hi = mid
        else:
            lo = mid
    cov, _ = _covers(model, cache[hi][1].theta, cache[hi][2], truth)
    return SceneResult("random", i, truth, hi, True, cov, times)


def raster_points(fld: Field, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """A raster of the field at ``spacing`` cm, centred (half a spacing in from the edges)."""
    nx = max(1, int(math.floor((fld.x[1] - fld.x[0]) / spacing)))
    ny = max(1, int(math.floor((fld.y[1] - fld.y[0]) / spacing)))
    xs = fld.x[0] + (fld.x[1] - fld.x[0] - (nx - 1) * spacing) / 2 + spacing * np.arange(nx)
    ys = fld.y[0] + (fld.y[1] - fld.y[0] - (ny - 1) * spacing) / 2 + spacing * np.arange(ny)
    gx, gy = np.meshgrid(xs, ys)
    return gx.ravel(), gy.ravel()


def run_raster(scene: Any, i: int, seed: int, config: MeasurementsBenchConfig) -> SceneResult:
    """The coarsest raster whose posterior meets the tolerance."""
    from sim.scene import Sensor

    model = make_model(config.model, config.levels, Field())
    truth = list(scene.shape.params)
    times: list[float] = []
    last = None
    for s in RASTER_SPACINGS:
        x, y = raster_points(model.field, s)
        sensor = Sensor(scene, seed=seed)
        v = np.array([sensor.read(a, b) for a, b in zip(x, y, strict=True)])
        ok, res, w, dt = _infer_check(model, Data(x, y, v), seed, len(x), config.tolerance_cm,
                                      config.n_live)
        times.append(dt)
        last = (len(x), res, w, s)
        if ok:
            cov, _ = _covers(model, res.theta, w, truth)
            return SceneResult("raster", i, truth, len(x), True, cov, times, {"spacing_cm": s})
    n, res, w, s = last
    cov, _ = _covers(model, res.theta, w, truth)
    return SceneResult("raster", i, truth, n, False, cov, times, {"spacing_cm": s})


def fixed_raster(rows: Sequence[SceneResult], fld: Field) -> tuple[float, int] | None:
    """The raster a scanning instrument would have to use on these scenes: the finest of the
    per-scene coarsest sufficient spacings (every scene's posterior meets the tolerance at it or
    coarser), and its number of points.  None if some scene met it at no spacing tried."""
    if not rows or not all(r.converged for r in rows):
        return None
    spacing = min(float(r.extra["spacing_cm"]) for r in rows)
    return spacing, len(raster_points(fld, spacing)[0])


def summarize(rows: Sequence[SceneResult]) -> dict[str, Any]:
    """Figures of one strategy over its scenes."""
    n = np.array([r.n for r in rows], dtype=float)
    steps = [t for r in rows for t in r.step_s]
    names = list(rows[0].covered) if rows else []
    has_bits = np.array(["bits" in r.extra for r in rows], dtype=bool)
    bits = np.array([r.extra["bits"] for r in rows if "bits" in r.extra], dtype=float)
    return {
        "scenes": len(rows),
        "median": float(np.median(n)),
        "mean": float(np.mean(n)),
        "p90": float(np.percentile(n, 90)),
        "max": float(np.max(n)),
        "converged": float(np.mean([r.converged for r in rows])),
        "coverage_all": float(np.mean([all(r.covered.values()) for r in rows])),
        "coverage": {k: float(np.mean([r.covered[k] for r in rows])) for k in names},
        "step_s_median": float(np.median(steps)) if steps else float("nan"),
        "bits_median": float(np.median(bits)) if bits.size else float("nan"),
        "bits_per_reading_median": (float(np.median(bits / n[has_bits])) if bits.size
                                    else float("nan")),
        "misfit": float(np.mean([r.extra.get("stop_reason") == "model_misfit" for r in rows])),
        "prior_boundary": float(np.mean([r.extra.get("stop_reason") == "prior_boundary"
                                         for r in rows])),
    }


def _num(v: float, width: int, digits: int) -> str:
    return f"{v:{width}.{digits}f}" if math.isfinite(v) else f"{'-':>{width}s}"


def _extras(extra: dict[str, Any]) -> str:
    """A scene's extra figures as ``key=value`` words (numbers to 2 decimals)."""
    return " ".join(f"{k}={v:.2f}" if isinstance(v, float) else f"{k}={v}"
                    for k, v in extra.items())
# ----------------------------------------------------------------------------------------------
# Sensor families (issue 12)


@dataclass(frozen=True)
class FamilyScene:
    """A scene of a sensor family: the simulated scene (its true sensor included) and the true
    values of every parameter a ground may infer (shape, then sensor)."""

    scene: Any
    truth: dict[str, float]


SQUARE_HALF = (2.0, 10.0)
"""The half-side range (cm) of a sensor family's square scenes (``--model square``)."""


def family_scene(family: str, seed: int, model: str = "circle") -> FamilyScene:
    """Scene ``seed`` of a sensor ``family`` (see the module docstring), drawn with
    ``default_rng([seed, 91])``; ``model``: its shape, ``circle`` or ``square`` (the same
    centre and sensor as the circle of that seed, the half-side uniform in
    :data:`SQUARE_HALF` (``offfield``: 4-8 cm) and the angle uniform in 0-90 degrees)."""
    if model not in ("circle", "square"):
        raise ValueError(f"bench measurements: a sensor family's scenes are circles or "
                         f"squares, not {model!r}")
    rng = np.random.default_rng([int(seed), _FAMILY_PURPOSE])
    fld = Field()
    x0, y0 = rng.uniform(*fld.x), rng.uniform(*fld.y)
    r = rng.uniform(2.0, 15.0) if model == "circle" else rng.uniform(*SQUARE_HALF)
    dw, db, sigma, psf = 1.0, 0.0, 0.1, 0.0
    if family == "footprint":
        psf = rng.uniform(1.0, 2.5)
    elif family in ("levels", "calibrate"):
        dw, db = rng.uniform(0.5, 0.9), rng.uniform(0.05, 0.4)
        sigma, psf = rng.uniform(0.03, 0.12), rng.uniform(0.3, 2.5)
    elif family == "misfit-psf":
        psf = rng.uniform(2.5, 3.5)
    elif family == "misfit-levels":
        dw, db = 0.7, 0.25
    elif family == "offfield":
        r, side, off = rng.uniform(4.0, 8.0), int(rng.integers(4)), rng.uniform(1.0, 3.0)
        x0, y0 = rng.uniform(2.0, 18.0), rng.uniform(2.0, 28.0)
        x0, y0 = ((fld.x[0] - off, y0), (fld.x[1] + off, y0), (x0, fld.y[0] - off),
                  (x0, fld.y[1] + off))[side]
    elif family != "prior":
        raise ValueError(f"bench measurements: unknown family {family!r}")
    shape = {"x0": x0, "y0": y0, "r": r}
    if model == "square":
        shape = {"x0": x0, "y0": y0, "half": r, "angle": rng.uniform(0.0, 90.0)}
    scene = simulated_scene(model, tuple(shape.values()), Levels(dw, db, sigma), fld, psf)
    truth = {**shape, "d_white": dw, "d_black": db, "sigma": sigma, "psf_fwhm": psf}
    return FamilyScene(scene, truth)


def paper_scene(fs: FamilyScene) -> FamilyScene:
    """``fs``'s circle seen by the paper's sensor (a point, levels 1/0, noise sd 0.1): the
    ``paper`` ground's scene, the point sensor's own case, whose compute per step is the
    baseline of the calibrating ground's."""
    t = {**fs.truth, "d_white": D_WHITE, "d_black": D_BLACK, "sigma": SIGMA, "psf_fwhm": 0.0}
    scene = simulated_scene("circle", (t["x0"], t["y0"], t["r"]), Levels(), Field(), 0.0)
    return FamilyScene(scene, t)


EARLIER_SEED = 5000
"""Offset of the seed of the earlier mission a ``carried`` ground calibrated on
(:func:`earlier_scene`)."""


def earlier_scene(fs: FamilyScene, seed: int) -> FamilyScene:
    """The scene of the earlier mission a ``carried`` ground calibrated on: the circle of
    family scene ``seed + EARLIER_SEED`` seen by ``fs``'s true sensor (the same instrument)."""
    other = family_scene("calibrate", seed + EARLIER_SEED).truth
    t = {**other, **{k: fs.truth[k] for k in SENSOR_PARAMETERS}}
    scene = simulated_scene("circle", (t["x0"], t["y0"], t["r"]),
                            Levels(t["d_white"], t["d_black"], t["sigma"]), Field(),
                            t["psf_fwhm"])
    return FamilyScene(scene, t)


def belief_sensor(belief: str, truth: dict[str, float]) -> SensorModel:
    """What a ground believes of a family scene's sensor (``truth``: the scene's true
    ``d_white``, ``d_black``, ``sigma``, ``psf_fwhm``): ``known``, the truth; ``inferred``, the
    truth but the footprint's width, inferred over :data:`~ground.records.PSF_FWHM_PRIOR`;
    ``levels``, the footprint known, the levels and noise inferred; ``calibrate``, everything
    inferred (:meth:`~ground.science.sensor.SensorModel.calibrating`'s default priors)."""
    levels = Levels(truth["d_white"], truth["d_black"], truth["sigma"])
    if belief == "known":
        return SensorModel.from_levels(levels, psf_fwhm=truth["psf_fwhm"])
    if belief == "inferred":
        return dataclasses.replace(SensorModel.from_levels(levels),
                                   psf_fwhm=Inferred(*PSF_FWHM_PRIOR))
    if belief == "levels":
        return dataclasses.replace(SensorModel.calibrating(), psf_fwhm=Known(truth["psf_fwhm"]))
    if belief == "calibrate":
        return SensorModel.calibrating()
    raise ValueError(f"bench: unknown sensor belief {belief!r}")


def ground_config(family: str, ground: str, fs: FamilyScene, seed: int,
                  config: MeasurementsBenchConfig) -> MissionConfig:
    """The mission a ``ground`` of ``family`` runs on scene ``fs``: what it believes about its
    sensor (``point``: the paper's point sensor, levels 1/0, sigma 0.1), its prior box and the
    calibration patches on offer."""
    t = fs.truth
    truth_levels = Levels(t["d_white"], t["d_black"], t["sigma"])
    prior: dict[str, tuple[float, float]] = {}
    if ground in ("point", "paper"):
        sensor = SensorModel.from_levels(Levels())
    elif ground in ("known", "inferred"):
        sensor = belief_sensor(ground, t)
    elif ground.startswith("calibrate") or ground == "carried":
        sensor = belief_sensor("calibrate", t)
    elif ground == "wide":
        sensor, prior = SensorModel.from_levels(truth_levels), dict(WIDE_PRIOR)
    else:
        raise ValueError(f"bench measurements: unknown ground {ground!r}")
    target = {"calibrate-shape": "shape", "calibrate-edge": "edge",
              "calibrate-edge2": "edge"}.get(ground, "all")
    rounds = 2 if ground in ("calibrate-first2", "calibrate-edge2") else 1
    inquiry = InquiryConfig(information_target=target,
                            sensor_criterion="hybrid" if ground == "calibrate-var"
                            else "information",
                            calibrate_first=(ground in ("calibrate-first", "carried")
                                             or rounds > 1),
                            calibrate_rounds=rounds)
    return MissionConfig(model=config.model, levels=truth_levels,
                         tolerance_cm=config.tolerance_cm,
                         max_measurements=config.max_measurements, seed=seed,
                         n_live=config.n_live, compare_models=("circle",), sensor=sensor,
                         patches=tuple(Patch(x, y, c) for x, y, c in PATCHES), prior=prior,
                         inquiry=inquiry)


class CheckTrace:
    """An observer keeping every step's model check as ``[n, p_value, level]`` (readings, the
    posterior predictive p-value, the alarm level it was held against): the ``checks`` of a
    scene in the ``--json`` file, from which any other spending of the alarm level over the
    steps can be evaluated on the same missions (a mission follows the same steps whatever the
    levels until its first alarm)."""

    def __init__(self) -> None:
        self.rows: list[list[float]] = []

    def on_step(self, step: Any) -> None:
        c = step.model_check or {}
        self.rows.append([int(step.n), float(c.get("p_value", 1.0)), float(c.get("level", 0.0))])


class StepCpuTrace:
    """An observer that keeps every step's ``step_cpu_s`` (s: this process's CPU for the step's
    inference and inquiry, :class:`ground.mission.loop.Step`), for the bench's CPU median per
    step (the wall times are the mission's ``timing``)."""

    def __init__(self) -> None:
        self.cpu_s: list[float] = []

    def on_step(self, step: Any) -> None:
        self.cpu_s.append(float(step.step_cpu_s))


class SdTrace:
    """An observer keeping, per step, where the mission stood and where its next reading went:
    ``{"n", "sd": {name: sd}, "next": "field" | "patch" | None, "information"}`` (readings so
    far; every parameter's posterior sd, model units, the inferred sensor parameters included;
    the next reading's target, None at the stop; its expected information, nats): the
    ``trace`` of a scene in the ``--json`` file, which shows what a mission waited for (e.g.
    the shape's sds held above the tolerance while the footprint's stays wide)."""

    def __init__(self) -> None:
        self.rows: list[dict[str, Any]] = []

    def on_step(self, step: Any) -> None:
        info = step.chosen_information
        nxt = None if step.chosen is None else "patch" if step.calibration else "field"
        sd = {k: round(float(v), 5) for k, v in zip(step.names, step.sd, strict=True)}
        self.rows.append({"n": int(step.n), "sd": sd,
                          "next": nxt,
                          "information": None if info is None else round(float(info), 5)})


def _wrapped(d: float, period: float | None) -> float:
    """A difference ``d`` taken into ``[-period / 2, period / 2)`` (unchanged without one)."""
    return (d + period / 2) % period - period / 2 if period else d


def run_ground(family: str, ground: str, fs: FamilyScene, i: int, seed: int,
               config: MeasurementsBenchConfig) -> SceneResult:
    """One ground on one scene of a family: a full mission; ``extra`` holds the stop reason,
    the calibration readings, every step's model check (``checks``, :class:`CheckTrace`),
    sds and next reading (``trace``, :class:`SdTrace`) and CPU (``step_cpu_s``); ``covered``
    says per inferred parameter whether the truth is within 2 sd."""
    if ground == "paper":  # the same circle seen by the paper's sensor: point, levels 1/0, 0.1
        fs = paper_scene(fs)
    cfg = ground_config(family, ground, fs, seed, config)
    earlier: dict[str, Any] = {}
    if ground == "carried":  # the earlier mission of the same sensor, then its calibration
        first = earlier_scene(fs, seed)
        first_seed = seed + EARLIER_SEED
        r1 = run_mission(ground_config(family, "calibrate", first, first_seed, config),
                         SceneSource(first.scene, seed=first_seed))
        earlier = {"first_readings": r1.n_measurements, "first_stop": r1.stop_reason}
        try:
            cfg = replace(cfg, sensor=cfg.sensor.carried(
                sensor_calibration(build_summary(r1, first.scene))))
        except ValueError as e:  # nothing to carry: it calibrates afresh
            earlier["not_carried"] = str(e)
        earlier["prior"] = cfg.sensor.to_dict()
    checks = CheckTrace()
    step_cpu = StepCpuTrace()
    sds = SdTrace()
    cpu = time.process_time()
    res = run_mission(cfg, SceneSource(fs.scene, seed=seed), [checks, step_cpu, sds])
    cpu = time.process_time() - cpu
    params = res.estimate["params"]
    within = {k: bool(abs(_wrapped(fs.truth[k] - p["mean"], p.get("period"))) <= 2.0 * p["sd"])
              for k, p in params.items() if k in fs.truth}
    step_s = list(np.add(res.timing["inference_s"], res.timing["inquiry_s"]))
    n_cal = sum(1 for m in res.measurements if (m.extras or {}).get("calibration"))
    truth = [fs.truth[k] for k in cfg.make_model().names if k in fs.truth]
    return SceneResult(ground, i, truth, res.n_measurements, res.converged, within, step_s,
                       {"stop_reason": res.stop_reason, "calibration_readings": n_cal,
                        "p_value": (res.model_check or {}).get("p_value"),
                        "cpu_s": cpu, "steps": len(step_s), "step_cpu_s": step_cpu.cpu_s,
                        "checks": checks.rows, "trace": sds.rows,
                        "truth_sensor": {k: fs.truth[k] for k in SENSOR_PARAMETERS},
                        **earlier})


def summarize_ground(rows: Sequence[SceneResult]) -> dict[str, Any]:
    """Figures of one ground over a family's scenes (``within2``: every true parameter within
    2 posterior sd; per parameter in ``within2_by``)."""
    n = np.array([r.n for r in rows], dtype=float)
    steps = [t for r in rows for t in r.step_s]
    reasons: dict[str, int] = {}
    for r in rows:
        reasons[r.extra["stop_reason"]] = reasons.get(r.extra["stop_reason"], 0) + 1
    names = list(dict.fromkeys(k for r in rows for k in r.covered))
    return {
        "scenes": len(rows),
        "median": float(np.median(n)), "mean": float(np.mean(n)),
        "p90": float(np.percentile(n, 90)), "max": float(np.max(n)),
        "converged": float(np.mean([r.converged for r in rows])),
        "stop_reasons": {k: v / len(rows) for k, v in sorted(reasons.items())},
        "within2": float(np.mean([all(r.covered.values()) for r in rows])),
        "within2_by": {k: float(np.mean([r.covered[k] for r in rows if k in r.covered]))
                       for k in names},
        "calibration_readings_median": float(np.median(
            [r.extra["calibration_readings"] for r in rows])),
        "step_s_median": float(np.median(steps)) if steps else float("nan"),
        "step_s_median_near": _near_median(rows),
        "step_cpu_s_median": _cpu_median(rows),
        "step_cpu_s_median_near": _cpu_median(rows, NEAR_READINGS),
        "cpu_s_per_step": (float(sum(r.extra["cpu_s"] for r in rows)
                                 / max(sum(r.extra["steps"] for r in rows), 1))),
    }


NEAR_READINGS = (15, 25)
"""Readings counts of the steps :func:`_near_median` times (``at about 20 readings``)."""


def _near_median(rows: Sequence[SceneResult]) -> float:
    """Median compute (s, wall) of the steps taken with 15-25 readings (:data:`NEAR_READINGS`;
    step n of a mission has n readings), over every scene that reached them (nan if none)."""
    lo, hi = NEAR_READINGS
    steps = [t for r in rows for t in r.step_s[lo : hi + 1]]
    return float(np.median(steps)) if steps else float("nan")


def _cpu_median(rows: Sequence[SceneResult], near: tuple[int, int] | None = None) -> float:
    """Median of the steps' CPU (s, ``extra["step_cpu_s"]``: this process's CPU for each step's
    inference and inquiry), over every step or, with ``near = (lo, hi)``, those taken with lo-hi
    readings (step n of a mission has n readings); nan if none."""
    lo, hi = near if near is not None else (0, None)
    steps = [t for r in rows for t in r.extra.get("step_cpu_s", [])[lo : None if hi is None
                                                                     else hi + 1]]
    return float(np.median(steps)) if steps else float("nan")


CALIBRATE_GOALS = {"median_readings": 20.0, "converged": 0.95, "within2": 0.90,
                   "step_s": 0.3}
"""Issue 12's goals for the self-calibrating ground: median readings at most 20, converged in
at least 95 % of the scenes, each of ``x0, y0, r, d_white, d_black`` within 2 sd in at least
90 % of them (the issue: "each of x0, y0, r within 2 sd of the truth in >= 90 % of scenes, and
the same for d_white and d_black"; the fraction with all five at once is printed beside), and
a median compute per step of at most 0.3 s at about 20 readings (the steps' CPU, ``step_cpu_s``:
the machine is shared, so wall times depend on the others' load)."""
CALIBRATE_WITHIN = ("x0", "y0", "r", "d_white", "d_black")
"""The parameters the goal's ``within 2 sd`` asks for."""


def calibrate_goals(rows: Sequence[SceneResult], point: Sequence[SceneResult] | None
                    ) -> list[str]:
    """Lines saying, for each goal of :data:`CALIBRATE_GOALS`, the measured figure and whether
    it is met (``point``: the point-sensor ground's rows of the same run, for the ratios)."""
    t = summarize_ground(rows)
    g = CALIBRATE_GOALS
    within = float(np.mean([all(r.covered.get(k, False) for k in CALIBRATE_WITHIN)
                            for r in rows]))
    near = t["step_s_median_near"]
    by = {k: float(np.mean([r.covered.get(k, False) for r in rows])) for k in CALIBRATE_WITHIN}
    worst_name = min(CALIBRATE_WITHIN, key=lambda k: by[k])
    worst = by[worst_name]

    def verdict(ok: bool) -> str:
        return "met" if ok else "NOT met"

    lines = [
        f"goal median readings <= {g['median_readings']:.0f}: {t['median']:.1f} "
        f"(range {min(r.n for r in rows)}-{max(r.n for r in rows)}) "
        f"{verdict(t['median'] <= g['median_readings'])}",
        f"goal converged >= {g['converged']:.2f}: {t['converged']:.2f} "
        f"{verdict(t['converged'] >= g['converged'])}",
        f"goal each of {', '.join(CALIBRATE_WITHIN)} within 2 sd in >= {g['within2']:.2f} of "
        f"the scenes: worst {worst:.2f} ({worst_name}) {verdict(worst >= g['within2'])} (per "
        "parameter: "
        + " ".join(f"{k}={by[k]:.2f}" for k in CALIBRATE_WITHIN)
        + f"; all five at once {within:.2f})",
    ]
    cpu_near = t["step_cpu_s_median_near"]
    ratio = ""
    if point:
        p = summarize_ground(point)
        ratio = (f"; point sensor ({point[0].strategy}) median CPU {p['step_cpu_s_median']:.3f} "
                 f"s/step, ratio {t['step_cpu_s_median'] / p['step_cpu_s_median']:.2f}; mean CPU "
                 f"per step {t['cpu_s_per_step']:.3f} s vs {p['cpu_s_per_step']:.3f} s, ratio "
                 f"{t['cpu_s_per_step'] / p['cpu_s_per_step']:.2f}; median wall "
                 f"{t['step_s_median']:.3f} s/step vs {p['step_s_median']:.3f} s, ratio "
                 f"{t['step_s_median'] / p['step_s_median']:.2f}")
    lines.append(f"goal median CPU s/step <= {g['step_s']} at {NEAR_READINGS[0]}-"
                 f"{NEAR_READINGS[1]} readings: {_num(cpu_near, 0, 3)} "
                 f"{verdict(cpu_near <= g['step_s'])} (all steps {t['step_cpu_s_median']:.3f}; "
                 f"median wall s/step {_num(near, 0, 3)} at {NEAR_READINGS[0]}-{NEAR_READINGS[1]} "
                 f"readings{ratio})")
    return lines


def _finish(config: MeasurementsBenchConfig, table: dict[str, Any],
            results: dict[str, list[SceneResult]], t_all: float) -> int:
    """The end of a bench's table: its total wall time (from ``t_all``, a
    ``time.perf_counter()`` in s) and, with ``config.json_path``, the table and every scene's
    result as JSON; exit code 0."""
    print(f"total {time.perf_counter() - t_all:.1f} s")
    if config.json_path:
        out = {"args": config.to_dict(), "table": table,
               "scenes": {k: [replace(r).__dict__ for r in v] for k, v in results.items()}}
        with open(config.json_path, "w") as f:
            json.dump(out, f, indent=1, default=float)
    return 0


def run_family(config: MeasurementsBenchConfig) -> int:
    """Run a sensor family's grounds on its scenes and print the table; exit code 0."""
    family = config.family
    grounds = [g for g in FAMILIES[family] if g in config.strategies]
    scenes = [family_scene(family, scene_seed(config.seed, i), config.model)
              for i in range(config.scenes)]
    print(f"# {config.scenes} {family} scenes ({config.model}s, base seed {config.seed}), grounds "
          f"{', '.join(grounds)}; tolerance {config.tolerance_cm} cm, n_live {config.n_live}, "
          f"{os.cpu_count()} cpus")
    results: dict[str, list[SceneResult]] = {g: [] for g in grounds}
    spent = dict.fromkeys(grounds, 0.0)
    t_all = time.perf_counter()
    # scene by scene, every ground in turn: the grounds see the same load on a shared machine
    # (their compute ratios stay fair) and a run cut short still compares them on its scenes
    for i, fs in enumerate(scenes):
        for ground in grounds:
            t0 = time.perf_counter()
            r = run_ground(family, ground, fs, i, scene_seed(config.seed, i), config)
            spent[ground] += time.perf_counter() - t0
            results[ground].append(r)
            if not config.quiet:
                seen = paper_scene(fs) if ground == "paper" else fs
                truth = ", ".join(f"{k}={v:.2f}" for k, v in seen.truth.items())
                miss = "".join("y" if c else "n" for c in r.covered.values())
                print(f"  {ground:9s} scene {i:3d} ({truth}): {r.n:4d} readings "
                      f"{r.extra['stop_reason']:16s} within2sd={miss} "
                      f"cal={r.extra['calibration_readings']} "
                      f"cpu/step={r.extra['cpu_s'] / max(r.extra['steps'], 1):.3f}"
                      + (f" earlier={r.extra['first_readings']}" if "first_readings" in r.extra
                         else ""), flush=True)
    for ground in grounds:
        print(f"# {ground}: {spent[ground]:.1f} s", flush=True)
    table = {g: summarize_ground(rows) for g, rows in results.items()}
    ref = table.get("paper") or table.get("point", {})  # the point sensor's own case first
    base = ref.get("step_s_median")
    cpu_base = ref.get("cpu_s_per_step")
    print()
    print(f"{'ground':10s} {'median':>6s} {'mean':>6s} {'p90':>6s} {'max':>5s} {'conv':>5s} "
          f"{'in2sd':>6s} {'cal':>4s} {'s/step':>7s} {'x point':>7s} {'cpu/st':>7s} "
          f"{'x point':>7s} {'cpu med':>7s} {'x point':>7s}  stop reasons; per-parameter within "
          "2 sd")
    for g, t in table.items():
        reasons = " ".join(f"{k}={v:.2f}" for k, v in t["stop_reasons"].items())
        per = " ".join(f"{k}={v:.2f}" for k, v in t["within2_by"].items())
        ratio = t["step_s_median"] / base if base else float("nan")
        cpu_ratio = t["cpu_s_per_step"] / cpu_base if cpu_base else float("nan")
        med_base = ref.get("step_cpu_s_median")
        med_ratio = t["step_cpu_s_median"] / med_base if med_base else float("nan")
        print(f"{g:10s} {t['median']:6.1f} {t['mean']:6.1f} {t['p90']:6.1f} {t['max']:5.0f} "
              f"{t['converged']:5.2f} {t['within2']:6.2f} "
              f"{t['calibration_readings_median']:4.0f} {t['step_s_median']:7.3f} "
              f"{_num(ratio, 7, 2)} {t['cpu_s_per_step']:7.3f} {_num(cpu_ratio, 7, 2)} "
              f"{_num(t['step_cpu_s_median'], 7, 3)} {_num(med_ratio, 7, 2)}  {reasons}; {per}")
    for g in results:
        if g.startswith("calibrate") or g == "carried":
            print(f"\nissue 12's goals, ground {g}"
                  + (" (told an earlier mission's calibration: not --calibrate's case)"
                     if g == "carried" else "") + ":")
            base = results.get("paper") or results.get("point")
            for line in calibrate_goals(results[g], base):
                print(f"  {line}")
    return _finish(config, table, results, t_all)


def run(config: MeasurementsBenchConfig) -> int:
    """Run the benchmark and print the table; exit code 0."""
    if config.family != "prior":
        return run_family(config)
    levels = config.levels
    dw, db = levels.d_white, levels.d_black
    size = config.scene_size
    scenes = [bench_scene(config.model, scene_seed(config.seed, i), levels, size)
              for i in range(config.scenes)]
    what = "from the prior" if size is None else f"from the prior, size in {list(size)} cm"
    print(f"# {config.scenes} {config.model} scenes {what} (base seed {config.seed}), "
          f"tolerance {config.tolerance_cm} cm, sigma {levels.sigma}, levels {dw},{db}, "
          f"n_live {config.n_live}, {os.cpu_count()} cpus")
    results: dict[str, list[SceneResult]] = {}
    t_all = time.perf_counter()
    sw = max(len("strategy"), *(len(n) for n in config.strategies))
    for name in config.strategies:
        rows = []
        t0 = time.perf_counter()
        # --quiet: no per-scene lines, only where the bench is (stderr)
        progress = Progress(f"bench {name}", len(scenes), unit="scene") if config.quiet else None
        for i, sc in enumerate(scenes):
            seed = scene_seed(config.seed, i)
            if name in ADAPTIVE:
                r = run_adaptive(name, sc, i, seed, config)
            elif name == "random":
                r = run_random(sc, i, seed, config)
            else:
                r = run_raster(sc, i, seed, config)
            rows.append(r)
            if progress is not None:
                progress.item(f"{r.n} readings")
            else:
                truth = ", ".join(f"{v:.2f}" for v in r.truth)
                print(f"  {name:{sw}s} scene {i + 1:3d}/{len(scenes)} ({truth}): {r.n:5d} "
                      f"readings {'converged' if r.converged else 'NOT converged'} "
                      f"covered={''.join('y' if c else 'n' for c in r.covered.values())}"
                      + (f" {_extras(r.extra)}" if r.extra else ""), flush=True)
        if progress is not None:
            progress.close()
        results[name] = rows
        print(f"# {name}: {time.perf_counter() - t0:.1f} s", flush=True)
    table = {name: summarize(rows) for name, rows in results.items()}
    pers = {name: " ".join(f"{k}={v:.2f}" for k, v in t["coverage"].items())
            for name, t in table.items()}
    cw = max(len("per-parameter coverage"), *(len(p) for p in pers.values()))
    print()
    print(f"{'strategy':{sw}s} {'median':>7s} {'mean':>7s} {'p90':>7s} {'max':>7s} "
          f"{'conv':>6s} {'cover':>6s}  {'per-parameter coverage':{cw}s} {'s/step':>7s} "
          f"{'bits':>6s} {'b/read':>6s} {'misfit':>6s} {'bound':>6s}")
    for name, t in table.items():
        per = pers[name]
        print(f"{name:{sw}s} {t['median']:7.1f} {t['mean']:7.1f} {t['p90']:7.1f} "
              f"{t['max']:7.0f} {t['converged']:6.2f} {t['coverage_all']:6.2f}  {per:{cw}s} "
              f"{t['step_s_median']:7.3f} {_num(t['bits_median'], 6, 2)} "
              f"{_num(t['bits_per_reading_median'], 6, 3)} {t['misfit']:6.2f} "
              f"{t['prior_boundary']:6.2f}")
    print("bits: median information of a mission's readings, log2(L_max / Z), which is "
          "log2(prior volume / final region volume) when the levels are many sigma apart;\n"
          "b/read: median of bits / readings (a binary reading carries at most 1 bit);\n"
          "misfit, bound: fraction of missions the model check stopped as model_misfit, "
          "prior_boundary (adaptive strategies; the model is right here: false alarms)")
    if "raster" in table and "ours" in table:
        ratio = table["raster"]["median"] / table["ours"]["median"]
        print(f"\nraster at each scene's own coarsest sufficient spacing / ours (medians): "
              f"{ratio:.1f}x")
        fixed = fixed_raster(results["raster"], Field())
        if fixed is None:
            print("no raster spacing tried reaches the tolerance on every scene")
        else:
            spacing, count = fixed
            print(f"one raster spacing for every scene (a scanning instrument cannot know the "
                  f"scene first): {spacing} cm, {count} readings = "
                  f"{count / table['ours']['median']:.1f}x ours' median, "
                  f"{count / table['ours']['mean']:.1f}x ours' mean")
    return _finish(config, table, results, t_all)
