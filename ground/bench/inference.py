"""``ii bench inference``: our nested sampler against the quadrature oracle (and dynesty).

The same data sets (20 readings each) go through :func:`ground.science.nested.run_nested` and, when
the
``bench`` extra is installed, through dynesty's static sampler with its default bounds, in one
process.  For each sampler and data set the bench prints the wall time per inference (seconds),
the likelihood evaluations per inference, the log-evidence error against
:func:`ground.science.oracle.oracle` (nats), and the calibration over seeds: bias (mean error,
nats),
scatter (sd of the error, nats), mean reported sigma (nats), and the mean and sd of the z-scores
``(ln Z - ln Z_oracle) / sigma``.  It asserts nothing about time.

Data sets (``datasets()``), noise sigma = 0.1 on levels 0 (black) / 1 (white):

* ``plateau``: 20 black readings on a 4 x 5 grid over the field (x 2.5-17.5 cm, y 3-27 cm): the
  shape is not found yet, the likelihood is one huge plateau with holes around each reading;
* ``found``: 20 readings on a 5 x 4 grid at 2.5 cm spacing around the shape, some of them white.

For ``circle`` the truth is (x0, y0, r) = (9.3, 16.2, 4.2) cm; for ``square`` it is
(x0, y0, half, angle) = (9.5 cm, 15.8 cm, 3.6 cm, 25 deg).
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field

import numpy as np

from ground.science.models import Data, Model, make_model
from ground.science.nested import run_nested
from ground.science.oracle import oracle

TRUTH = {"circle": (9.3, 16.2, 4.2), "square": (9.5, 15.8, 3.6, 25.0)}


def grid_readings(
    model: Model,
    truth: tuple[float, ...],
    centre: tuple[float, float],
    shape: tuple[int, int],
    spacing: tuple[float, float],
    seed: int,
) -> Data:
    """Readings of the shape ``truth`` on a regular grid, with the model's Gaussian noise.

    Args:
        model: the model whose forward model and noise simulate the readings.
        truth: the true parameters (model units: cm, degrees).
        centre: grid centre (cm).
        shape: points along x and along y.
        spacing: grid spacing along x and y (cm).
        seed: noise seed.
    """
    nx, ny = shape
    xs = centre[0] + spacing[0] * (np.arange(nx) - (nx - 1) / 2)
    ys = centre[1] + spacing[1] * (np.arange(ny) - (ny - 1) / 2)
    gx, gy = np.meshgrid(xs, ys)
    x, y = gx.ravel(), gy.ravel()
    level = model.predict(np.array([truth]), x, y)[0]
    noise = model.levels.sigma * np.random.default_rng(seed).standard_normal(len(x))
    return Data(x, y, level + noise)


def datasets() -> dict[str, tuple[Model, Data]]:
    """The benchmark cases: name -> (model, data); see the module docstring."""
    out: dict[str, tuple[Model, Data]] = {}
    for name in ("circle", "square"):
        model = make_model(name)
        black = grid_readings(
            model,
            (0.0, 0.0, 1.0) + (0.0,) * (model.ndim - 3),
            (10.0, 15.0),
            (4, 5),
            (5.0, 6.0),
            seed=3,
        )
        # the dummy truth above sits at a corner, away from every grid point: all readings black
        assert not (black.value > 0.5).any()
        out[f"{name}-plateau"] = (model, black)
        out[f"{name}-found"] = (
            model,
            grid_readings(model, TRUTH[name], (10.0, 15.0), (5, 4), (2.5, 2.5), seed=1),
        )
    return out


def _noisy(model: Model, truth: tuple[float, ...], x: np.ndarray, y: np.ndarray, seed: int) -> Data:
    level = model.predict(np.array([truth]), x, y)[0]
    noise = model.levels.sigma * np.random.default_rng(seed).standard_normal(len(x))
    return Data(x, y, level + noise)


def comparison_datasets(seed: int = 4) -> dict[str, Data]:
    """Readings around a found shape, for circle-vs-square model comparison (24 each).

    ``circle``: the circle :data:`TRUTH` read on two rings, 0.6 cm inside and outside its rim,
    at 12 angles.  ``square``: the square :data:`TRUTH` read 0.6 cm inside and outside each
    side, at the side's middle and at 80 % of the way to both corners.  Readings near the
    boundary are what an inquiry engine asks for once the shape is found.
    """
    circle = make_model("circle")
    square = make_model("square")
    x0, y0, r = TRUTH["circle"]
    a = 2.0 * np.pi * (np.arange(12) + 0.5) / 12
    rad = np.concatenate([np.full(12, r - 0.6), np.full(12, r + 0.6)])
    ang = np.concatenate([a, a])
    cdata = _noisy(circle, TRUTH["circle"], x0 + rad * np.cos(ang), y0 + rad * np.sin(ang), seed)
    sx, sy, h, deg = TRUTH["square"]
    t = np.deg2rad(deg)
    local = []
    for tt in (-0.8, 0.0, 0.8):
        for off in (-0.6, 0.6):
            local += [(h + off, tt * h), (tt * h, h + off), (-h - off, tt * h), (tt * h, -h - off)]
    loc = np.array(local)
    px = sx + np.cos(t) * loc[:, 0] - np.sin(t) * loc[:, 1]
    py = sy + np.sin(t) * loc[:, 0] + np.cos(t) * loc[:, 1]
    return {"circle": cdata, "square": _noisy(square, TRUTH["square"], px, py, seed)}


@dataclass
class _Stats:
    times: list[float] = field(default_factory=list)
    cpu: list[float] = field(default_factory=list)
    calls: list[int] = field(default_factory=list)
    err: list[float] = field(default_factory=list)
    sigma: list[float] = field(default_factory=list)

    def add(self, wall: float, cpu: float, calls: int, err: float, sigma: float) -> None:
        self.times.append(wall)
        self.cpu.append(cpu)
        self.calls.append(calls)
        self.err.append(err)
        self.sigma.append(sigma)

    def line(self, label: str) -> str:
        e = np.array(self.err)
        s = np.array(self.sigma)
        z = e / s
        zsd = float(np.std(z, ddof=1)) if len(z) > 1 else math.nan
        esd = float(np.std(e, ddof=1)) if len(e) > 1 else math.nan
        return (
            f"  {label:<11} runs {len(e):3d}  wall {np.mean(self.times):8.4f} s "
            f"(median {np.median(self.times):.4f})  cpu {np.mean(self.cpu):8.4f} s  "
            f"calls {np.mean(self.calls):8.0f}\n"
            f"  {'':<11} |err| {np.mean(np.abs(e)):.3f}  bias {e.mean():+.3f}  "
            f"scatter {esd:.3f}  mean sigma {s.mean():.3f}  z mean {z.mean():+.2f} sd {zsd:.2f}"
        )


def _run_ours(model: Model, data: Data, log_z_true: float, seeds: int, n_live: int) -> _Stats:
    st = _Stats()
    run_nested(model, data, n_live=n_live, seed=10_000)  # warm-up (imports, caches)
    for seed in range(seeds):
        t0, c0 = time.perf_counter(), time.process_time()
        r = run_nested(model, data, n_live=n_live, seed=seed)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        st.add(wall, cpu, r.n_calls, r.log_z - log_z_true, r.log_z_err)
    return st


def _run_dynesty(
    model: Model, data: Data, log_z_true: float, seeds: int, n_live: int | None
) -> _Stats | None:
    try:
        import dynesty
    except ImportError:
        return None
    st = _Stats()

    def loglike(theta: np.ndarray) -> float:
        return float(model.log_likelihood(theta[None, :], data)[0])

    def prior_transform(u: np.ndarray) -> np.ndarray:
        return model.from_unit(u)

    for seed in range(seeds):
        kwargs = {} if n_live is None else {"nlive": n_live}
        t0, c0 = time.perf_counter(), time.process_time()
        sampler = dynesty.NestedSampler(
            loglike, prior_transform, model.ndim, rstate=np.random.default_rng(seed), **kwargs
        )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # dynesty warns when it stops on a plateau
            sampler.run_nested(print_progress=False)
        res = sampler.results
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        st.add(
            wall,
            cpu,
            int(np.sum(res.ncall)),
            float(res.logz[-1]) - log_z_true,
            float(res.logzerr[-1]),
        )
    return st


@dataclass(frozen=True)
class InferenceBenchConfig:
    """Options of ``ii bench inference``.

    seeds: runs of our sampler per data set.
    n_live: live points of our sampler (700: about the ln Z error bar of dynesty's default 500
        live points).
    dynesty_seeds: dynesty runs per data set (0 skips dynesty; 1-60 s each).
    dynesty_n_live: dynesty live points (None: dynesty's own default, 500).
    cases: data sets to run (None: all of :func:`datasets`).
    """

    seeds: int = 30
    n_live: int = 700
    dynesty_seeds: int = 2
    dynesty_n_live: int | None = None
    cases: tuple[str, ...] | None = None


def run(config: InferenceBenchConfig) -> int:
    """Run the benchmark and print its figures; returns 0 (2 on a bad option)."""
    cases = datasets()
    names = list(config.cases or cases)
    unknown = [n for n in names if n not in cases]
    if unknown:
        print(f"unknown case(s) {unknown}; choose from {sorted(cases)}")
        return 2
    if config.seeds < 2 or config.n_live < 2 or config.dynesty_seeds < 0:
        print("--seeds and --n-live must be >= 2 and --dynesty-seeds >= 0")
        return 2
    print("ii bench inference: wall and cpu time per inference (s), likelihood calls per")
    print("inference, ln Z error vs the quadrature oracle (nats: mean |err|, bias = mean err,")
    print("scatter = sd of err), mean reported sigma (nats), z = err / sigma over seeds")
    for name in names:
        model, data = cases[name]
        t0 = time.perf_counter()
        orc = oracle(model, data)
        t_orc = time.perf_counter() - t0
        white = int(np.sum(data.value > 0.5))
        print(
            f"\n{name}: {len(data)} readings ({white} white); oracle ln Z = {orc.log_z:.4f} "
            f"+- {orc.log_z_err:.1e} ({t_orc:.1f} s)"
        )
        ours = _run_ours(model, data, orc.log_z, config.seeds, config.n_live)
        print(ours.line(f"ours/{config.n_live}"))
        if config.dynesty_seeds:
            dyn = _run_dynesty(model, data, orc.log_z, config.dynesty_seeds, config.dynesty_n_live)
            if dyn is None:
                print("  dynesty  not installed (pip install '.[bench]')")
            else:
                print(dyn.line("dynesty"))
                ratio = np.mean(dyn.times) / np.mean(ours.times)
                cratio = np.mean(dyn.cpu) / np.mean(ours.cpu)
                print(f"  speed ratio dynesty/ours: {ratio:.0f}x wall, {cratio:.0f}x cpu")
    return 0
