"""``ii mission``: locate and characterize a shape on a simulated scene in few readings.

The options are turned into typed configs once (:func:`make_scene`, :func:`make_config`: a
:class:`ground.mission.config.MissionConfig`; :func:`output_config`: a
:class:`ground.views.outputs.OutputConfig`).  By default the mission runs between separate
router, edge (simulated arm) and ground processes over Zenoh on loopback
(:func:`ground.remote.launcher.run_orchestrated`); ``--inproc`` runs it in this process
(:func:`run_inproc`: the simulated sensor is read directly), for benchmarks.  Both print the
same progress and write the same summary.  ``ii ground`` shares these options
(:mod:`ground.cli.runtime`).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
from pathlib import Path
from typing import Any

import numpy as np

from ground import records as R
from ground.cli.checks import (
    MISSION_RULES,
    check_outputs,
    check_rules,
    check_scene,
    parse_plot_steps,
)
from ground.mission.auto import run_mission
from ground.mission.config import MissionConfig, check_prior
from ground.mission.loop import StepRecorder
from ground.mission.sources import SCENE_PURPOSE, SceneSource, prior_scene, simulated_scene
from ground.mission.summary import read_summary, sensor_calibration
from ground.remote.launcher import DRIVERS, run_orchestrated
from ground.science.inquiry import InquiryConfig
from ground.science.models import MODELS, Field, Levels, parse_scene
from ground.science.sensor import Known, Patch, SensorModel
from ground.views.console import ProgressPrinter, print_report, scene_line
from ground.views.outputs import (
    EXIT_NOT_CONVERGED,
    MissionOutputs,
    OutputConfig,
    exit_code,
    write_outputs,
)

EMULATOR_SPEED_ENV = "II_NXT_EMULATOR_SPEED"
"""Environment variable: simulated seconds per wall second of the emulated brick's motors
(``--driver nxt-emulator``; default 1, real time)."""


def levels_arg(text: str) -> tuple[float, float]:
    """``--levels DW,DB`` as two floats (an argparse type: a clear error naming the option)."""
    try:
        dw, db = (float(v) for v in text.split(","))
    except ValueError:
        dw = db = math.nan
    if not (math.isfinite(dw) and math.isfinite(db)):
        raise argparse.ArgumentTypeError(
            f"expected DW,DB (reading on white, on black), got {text!r}")
    return dw, db


def _levels_option(option: str) -> Any:
    """An argparse type reading ``DW,DB`` for ``option`` (argparse names the option)."""
    def parse(text: str) -> tuple[float, float]:
        try:
            dw, db = (float(v) for v in text.split(","))
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected DW,DB (reading on white, on black), got {text!r}"
            ) from None
        return dw, db
    return parse


def prior_arg(text: str) -> dict[str, tuple[float, float]]:
    """``--prior NAME=LO:HI,...`` as ``{name: (lo, hi)}`` (an argparse type; the names are
    checked against the model in :func:`make_config`)."""
    out: dict[str, tuple[float, float]] = {}
    for part in str(text).split(","):
        name, eq, rng = part.strip().partition("=")
        lo_s, colon, hi_s = rng.partition(":")
        try:
            if not (eq and colon and name.strip()):
                raise ValueError
            lo, hi = float(lo_s), float(hi_s)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected NAME=LO:HI[,NAME=LO:HI...] (e.g. x0=-10:20), got {part!r}"
            ) from None
        name = name.strip()
        if name in out:
            raise argparse.ArgumentTypeError(f"{name} given twice")
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise argparse.ArgumentTypeError(f"{part!r} needs finite LO < HI")
        out[name] = (lo, hi)
    return out


def _scene_arg(text: str) -> tuple[str, list[float]]:
    """``--scene NAME:V1,...`` as (model name, parameters), for any registered shape."""
    try:
        return parse_scene(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


SCENE_HELP_GROUND = ("the simulated edge's true shape, for the log and the figures only: "
                     "circle:X0,Y0,R or square:X0,Y0,HALF,ANGLE_DEG (cm, deg; default: unknown, "
                     "as for a real arm)")


def add_mission_arguments(p: argparse.ArgumentParser, *, ground: bool = False) -> None:
    """The options of a mission (shared with other runtimes of ``ii mission``); ``ground``:
    for ``ii ground`` (no ``--inproc``; the scene only describes the edge's)."""
    g = p.add_argument_group("scene (simulated)")
    g.add_argument("--scene", type=_scene_arg, default=None, metavar="SHAPE",
                   help=SCENE_HELP_GROUND if ground else
                   "true shape: circle:X0,Y0,R or square:X0,Y0,HALF,ANGLE_DEG (cm, deg); "
                   "default: drawn from the --model prior with --seed")
    g.add_argument("--noise", type=float, default=R.SIGMA, metavar="SIGMA",
                   help=f"sensor noise sd, reading units (default {R.SIGMA:g})")
    g.add_argument("--levels", type=levels_arg, default=(R.D_WHITE, R.D_BLACK), metavar="DW,DB",
                   help="expected reading on white and on black "
                        f"(default {R.D_WHITE:g},{R.D_BLACK:g})")
    g.add_argument("--psf", type=float, default=0.0, metavar="FWHM",
                   help="the simulated sensor's Gaussian footprint, full width at half maximum, "
                        "cm (default 0: a point sensor)")
    g = p.add_argument_group(
        "sensor model (what the ground believes; default: the simulated truth, a calibrated "
        "instrument)")
    g.add_argument("--calibrate", action="store_true",
                   help="the ground is told nothing about its sensor and infers d_white, d_black, "
                        "sigma and psf_fwhm with the shape, over broad priors (d_white "
                        f"{R.D_WHITE_PRIOR[0]:g}-{R.D_WHITE_PRIOR[1]:g}, d_black "
                        f"{R.D_BLACK_PRIOR[0]:g}-{R.D_BLACK_PRIOR[1]:g}, sigma "
                        f"{R.SIGMA_PRIOR[0]:g}-{R.SIGMA_PRIOR[1]:g}, psf_fwhm "
                        f"{R.PSF_FWHM_PRIOR[0]:g}-{R.PSF_FWHM_PRIOR[1]:g} cm), reading the "
                        "calibration patches when that is worth it; an --assume-* option fixes "
                        "that parameter instead")
    g.add_argument("--sensor-from", default=None, metavar="SUMMARY.json",
                   help="carry the calibration of an earlier mission of this sensor (its "
                        "--summary): infer each sensor parameter that mission inferred over "
                        f"its posterior mean +- {R.SENSOR_CARRY_SD:g} sd (within the "
                        "--calibrate priors), the others as --calibrate does; each patch is "
                        "read once first to check it, and a sensor that left that calibration "
                        "since ends the mission as prior_boundary")
    g.add_argument("--assume-levels", type=_levels_option("--assume-levels"), default=None,
                   metavar="DW,DB", help="the levels on white and black the ground believes")
    g.add_argument("--assume-noise", type=float, default=None, metavar="SIGMA",
                   help="the noise sd the ground believes (reading units)")
    g.add_argument("--assume-psf", type=float, default=None, metavar="FWHM",
                   help="the footprint FWHM the ground believes, cm (0: a point sensor)")
    g.add_argument("--no-patches", action="store_true",
                   help="the arm has no calibration patches: the ground never asks for a "
                        "reading of one (default: the patches of the simulated workspace, "
                        "white at ({}, {}) and black at ({}, {}) cm)".format(
                            *R.PATCHES[0][:2], *R.PATCHES[1][:2]))
    g = p.add_argument_group("mission")
    g.add_argument("--seed", type=int, default=R.SEED, help=f"mission seed (default {R.SEED})")
    g.add_argument("--model", choices=(*MODELS, R.MODEL_AUTO), default=R.MODEL,
                   help=f"hypothesis family fitted, or {R.MODEL_AUTO}: compare "
                        f"{' and '.join(R.COMPARE_MODELS)} throughout and report the winner's "
                        f"estimate, stopping when its parameters are settled and the models "
                        f"decided (--decide-models, default {R.AUTO_DECIDE_NATS:g} nats for "
                        f"auto) or when the readings cannot decide them (default {R.MODEL})")
    g.add_argument("--prior", type=prior_arg, default=None, metavar="NAME=LO:HI,...",
                   help="the prior box of the fitted shape's parameters, e.g. "
                        "x0=-10:20,y0=0:30,r=1:15 (circle: x0, y0, r; square: x0, y0, half, "
                        "angle; cm, degrees); a parameter not named keeps the paper's range "
                        "(the centre on the field, r 1-15 cm, half 1-13 cm, angle 0-90 deg)")
    g.add_argument("--tolerance", type=float, default=R.TOLERANCE_CM, metavar="CM",
                   help="stop when every parameter's posterior sd is below this, cm "
                        f"(angles: the rotation moving the edge by this much; default "
                        f"{R.TOLERANCE_CM:g})")
    g.add_argument("--max-measurements", type=int, default=R.MAX_MEASUREMENTS, metavar="N",
                   help=f"stop after N readings (default {R.MAX_MEASUREMENTS})")
    g.add_argument("--n-live", type=int, default=R.N_LIVE, metavar="N",
                   help=f"nested-sampling live points (default {R.N_LIVE})")
    g.add_argument("--confirm-n-live", type=int, default=R.CONFIRM_N_LIVE, metavar="N",
                   help="live points of the run that confirms a stop and gives the reported "
                        f"posterior (default {R.CONFIRM_N_LIVE}; 0: no confirmation)")
    g.add_argument("--confirm-margin", type=float, default=R.CONFIRM_MARGIN, metavar="F",
                   help="also run the confirming inference, and let it decide, when every sd "
                        f"is below F times its tolerance (default {R.CONFIRM_MARGIN:g}; 1: only "
                        "when the first "
                        "run meets the stopping rule)")
    g.add_argument("--decide-models", type=float, default=R.DECIDE_MODELS, metavar="NATS",
                   help="once the parameters are settled, go on until the best compared model "
                        "leads the others' log evidence by NATS, with readings chosen to tell "
                        f"them apart (default {R.DECIDE_MODELS:g}: stop on the parameters alone)")
    g.add_argument("--spacing", type=float, default=R.SPACING_CM, metavar="CM",
                   help="candidate grid spacing, cm "
                        f"(jittered each step; default {R.SPACING_CM:g})")
    g.add_argument("--search-spacing", type=float, default=R.SEARCH_SPACING_CM, metavar="CM",
                   help="candidate grid spacing while the shape is still searched for, cm "
                        f"(default {R.SEARCH_SPACING_CM:g}; 0 = same as --spacing)")
    g.add_argument("--estimator", choices=("exact", "histogram"), default="exact",
                   help="entropy of the predicted reading: exact mixture entropy (default) or "
                        "the paper's sample-and-histogram estimate")
    g.add_argument("--criterion", choices=("hybrid", "entropy", "variance"), default="hybrid",
                   help="what a reading should gain: entropy of the reading (the paper's eq. 14), "
                        "reduction of the tolerance-scaled posterior variances, or hybrid "
                        "(entropy while searching for the shape, variance once found; default)")
    g.add_argument("--scoring", choices=("weighted", "resampled"), default="weighted",
                   help="hypotheses that score candidates: all weighted posterior samples "
                        f"(default) or the K = {R.K_HYPOTHESES} resampled ones, as in the paper")
    g.add_argument("--plan-depth", default=str(R.PLAN_DEPTH), metavar="D|auto",
                   help="readings the ground plans ahead: a contingent plan, D levels deep, of "
                        "the next point and the next after each outcome of its reading, walked "
                        "by the edge without waiting for the ground (1 to "
                        f"{R.PLAN_MAX_DEPTH}; default {R.PLAN_DEPTH}: one reading per round "
                        f"trip); {R.PLAN_DEPTH_AUTO}: from the measured round trip, move and "
                        "compute times")
    g.add_argument("--plan-tail", type=int, default=0, metavar="N",
                   help="with --plan-depth > 1: N readings fixed in advance below each leaf of "
                        "a plan, which the edge reads instead of waiting when the next plan is "
                        "late (a cut of the link, a stalled stream; 0 to "
                        f"{R.PLAN_MAX_TAIL}, default 0; with --edge-lag, so that the mission is "
                        "told readings as they come)")
    g.add_argument("--plan-policy", type=int, default=0, metavar="N",
                   help="with --plan-depth > 1: up to N readings below each plan's tree that the "
                        "edge chooses itself, each the greedy choice given its walk's readings, "
                        "from hypotheses the ground sends with the plan, instead of waiting "
                        "when the next plan is late (a point sensor with known levels; 0 to "
                        f"{R.PLAN_MAX_POLICY}, default 0; advised {R.PLAN_POLICY} for links "
                        "with cuts; with --edge-lag, as --plan-tail; not with --plan-tail)")
    if not ground:
        g.add_argument("--edge-lag", type=int, default=None, metavar="N",
                       help="with --inproc and --plan-depth > 1: readings the emulated edge "
                            "takes from a plan before the ground hears of them (default: all "
                            "the plan holds, as during an outage)")
    g = p.add_argument_group("output")
    g.add_argument("--summary", metavar="PATH.json", default=None,
                   help="write the mission summary (versioned JSON) here")
    g.add_argument("--plot", metavar="DIR", default=None,
                   help="write Figure 2 panels for chosen steps and convergence.png here")
    g.add_argument("--plot-steps", default=None, metavar="N,N,...",
                   help="readings counts of the steps to draw (default: a few telling ones)")
    g.add_argument("--plot-combined", action="store_true",
                   help="with --plot, also the six-panel figure2_combined.png")
    g.add_argument("--quiet", action="store_true", help="no progress lines")
    g.add_argument("--strict", action="store_true",
                   help=f"exit code {EXIT_NOT_CONVERGED} when the mission did not converge "
                        "(default: 0 whenever it ran)")
    if not ground:
        g.add_argument("--driver", choices=DRIVERS, default=DRIVERS[0],
                       help="the edge's arm: sim (default, the simulated arm) or nxt-emulator "
                            "(the LEGO NXT driver through nxt-python over an emulated brick, "
                            "calibrated first; needs the nxt extra; motors at "
                            f"${EMULATOR_SPEED_ENV} times real time, default 1)")
        g.add_argument("--inproc", action="store_true",
                       help="run the mission in this process against the simulator (default: "
                            "router, edge and ground processes over Zenoh on loopback)")
    add_log_arguments(p)  # --log, --no-log, --foxglove...


def add_log_arguments(p: argparse.ArgumentParser) -> None:
    """``--log``, ``--no-log``, ``--foxglove`` and friends, for ``ii mission`` / ``ii ground``."""
    g = p.add_argument_group("mission log and live view")
    g.add_argument("--log", metavar="PATH.mcap", type=Path, default=None,
                   help="write the MCAP mission log here (default: a new file under "
                        "--log-dir named by UTC time and mission id)")
    g.add_argument("--log-dir", metavar="DIR", type=Path, default=Path(R.LOG_DIR),
                   help=f"directory of the default log file (default: {R.LOG_DIR})")
    g.add_argument("--no-log", action="store_true", help="do not write a mission log")
    g.add_argument("--foxglove", action="store_true",
                   help="serve the display channels live to Foxglove over WebSocket "
                        "(ws://HOST:PORT); any --foxglove-* option below implies it")
    g.add_argument("--foxglove-host", default=None, metavar="HOST",
                   help="address of the live view server (default 127.0.0.1: this host only)")
    g.add_argument("--foxglove-port", type=int, default=None, metavar="PORT",
                   help="port of the live view server (default 8765; 0 picks a free one)")
    g.add_argument("--foxglove-wait", type=float, default=None, metavar="SECONDS",
                   help="wait up to this long for a viewer to subscribe before starting "
                        "(default 0)")
    g.add_argument("--foxglove-linger", type=float, default=None, metavar="SECONDS",
                   help="keep serving this long after the mission (default 0)")


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register ``ii mission``."""
    p = subparsers.add_parser(
        "mission",
        help="run a mission: find and measure a shape with as few readings as possible",
        description=(
            "Run a mission on a simulated scene: choose each reading by maximum-entropy inquiry "
            "(the paper's eq. 14; by the reduction of the tolerance-scaled variances once the "
            "shape is found, see --criterion), update the posterior by nested sampling, stop "
            "when every parameter's posterior sd "
            "is below --tolerance (cm) or after --max-measurements readings. Prints progress "
            "(reading count, estimate +- sd); lengths in cm, angles in degrees."
        ),
    )
    add_mission_arguments(p)
    p.set_defaults(func=run)


def make_levels(args: argparse.Namespace) -> Levels:
    """Sensor levels of ``--levels`` and ``--noise`` (ValueError naming the bad option)."""
    if args.noise is None or not (math.isfinite(args.noise) and args.noise > 0):
        raise ValueError(f"--noise must be > 0, got {args.noise}")
    dw, db = args.levels
    if dw == db:
        raise ValueError(f"--levels: reading on white and on black must differ, got {dw},{db}")
    return Levels(d_white=dw, d_black=db, sigma=args.noise)


def _psf(args: argparse.Namespace) -> float:
    psf = getattr(args, "psf", 0.0) or 0.0
    if not (math.isfinite(psf) and psf >= 0):
        raise ValueError(f"--psf must be >= 0 cm, got {psf}")
    return float(psf)


def make_prior(args: argparse.Namespace) -> dict[str, tuple[float, float]]:
    """The prior box of ``--prior``, checked against ``--model`` (ValueError naming the
    option); empty: the paper's."""
    if not getattr(args, "prior", None):
        return {}
    model = R.COMPARE_MODELS[0] if args.model == R.MODEL_AUTO else args.model
    try:
        return check_prior(args.prior, model)
    except ValueError as exc:
        raise ValueError(f"--{exc}") from None


def make_scene(args: argparse.Namespace) -> Any:
    """The simulated scene of the arguments: ``--scene`` (checked against the prior box,
    ``--prior`` included), or drawn with ``--seed`` from the prior the ground is given (the
    paper's, with the ranges ``--prior`` sets); levels, noise and the footprint ``--psf``."""
    levels = make_levels(args)
    psf = _psf(args)
    prior = make_prior(args)
    if args.scene is None and args.model == R.MODEL_AUTO:  # the shape drawn too
        rng = np.random.default_rng([int(args.seed), SCENE_PURPOSE, 1])
        kind = R.COMPARE_MODELS[int(rng.integers(len(R.COMPARE_MODELS)))]
        return prior_scene(kind, args.seed, levels, Field(), psf, prior=prior)
    if args.scene is None:
        return prior_scene(args.model, args.seed, levels, Field(), psf, prior=prior)
    kind, values = args.scene
    values, warnings = check_scene(kind, values, Field(), prior=prior)
    for w in warnings:
        print(f"warning: {w}", file=sys.stderr)
    return simulated_scene(kind, values, levels, Field(), psf)



def make_sensor(args: argparse.Namespace) -> SensorModel:
    """What the ground believes about its sensor (ValueError naming a bad option): with
    ``--calibrate`` every parameter inferred (:meth:`SensorModel.calibrating`), else the truth
    (``--levels``, ``--noise``, ``--psf``); ``--sensor-from`` narrows the inferred ones to an
    earlier summary's calibration (:meth:`SensorModel.carried`); each ``--assume-*`` fixes its
    parameter."""
    levels = make_levels(args)
    carry = getattr(args, "sensor_from", None)
    sensor = (SensorModel.calibrating() if args.calibrate or carry
              else SensorModel.from_levels(levels, psf_fwhm=_psf(args)))
    if carry:
        try:
            sensor = sensor.carried(sensor_calibration(read_summary(carry)))
        except OSError as e:
            raise ValueError(f"--sensor-from {carry}: {e.strerror or e}") from None
        except UnicodeDecodeError:
            raise ValueError(f"--sensor-from {carry}: not a JSON summary (not UTF-8 text)"
                             ) from None
        except json.JSONDecodeError as e:
            raise ValueError(f"--sensor-from {carry}: not a JSON summary ({e})") from None
        except ValueError as e:  # the summary's or the calibration's own line
            raise ValueError(f"--sensor-from {carry}: {e}") from None
    fixed: dict[str, Any] = {}
    if args.assume_levels is not None:
        dw, db = args.assume_levels
        if not (math.isfinite(dw) and math.isfinite(db)) or dw == db:
            raise ValueError(f"--assume-levels: need two different finite levels, got "
                             f"{dw:g},{db:g}")
        fixed.update(d_white=Known(dw), d_black=Known(db))
    if args.assume_noise is not None:
        if not (math.isfinite(args.assume_noise) and args.assume_noise > 0):
            raise ValueError(f"--assume-noise must be > 0, got {args.assume_noise}")
        fixed["sigma"] = Known(args.assume_noise)
    if args.assume_psf is not None:
        if not (math.isfinite(args.assume_psf) and args.assume_psf >= 0):
            raise ValueError(f"--assume-psf must be >= 0 cm, got {args.assume_psf}")
        fixed["psf_fwhm"] = Known(args.assume_psf)
    sensor = dataclasses.replace(sensor, **fixed) if fixed else sensor
    if carry and not getattr(args, "quiet", False):
        ranges = ", ".join(f"{n} {getattr(sensor, n).low:.3g}..{getattr(sensor, n).high:.3g}"
                           for n in sensor.inferred)
        print(f"sensor: calibration carried from {carry}: {ranges or 'none left'}")
    return sensor


def make_config(args: argparse.Namespace, scene: Any = None) -> MissionConfig:
    """The mission configuration of the arguments (ValueError naming a bad option)."""
    levels = make_levels(args)
    if not (math.isfinite(args.tolerance) and args.tolerance > 0):
        raise ValueError(f"--tolerance must be > 0 cm, got {args.tolerance}")
    if args.max_measurements < 0:
        raise ValueError(f"--max-measurements must be >= 0, got {args.max_measurements}")
    if not (math.isfinite(args.spacing) and args.spacing > 0):
        raise ValueError(f"--spacing must be > 0 cm, got {args.spacing}")
    if not (math.isfinite(args.search_spacing) and args.search_spacing >= 0):
        raise ValueError(f"--search-spacing must be >= 0 cm, got {args.search_spacing}")
    # a carried calibration is checked first: each patch read once before the field
    inquiry = InquiryConfig(spacing_cm=args.spacing, search_spacing_cm=args.search_spacing or None,
                            estimator=args.estimator, scoring=args.scoring,
                            criterion=args.criterion,
                            calibrate_first=bool(getattr(args, "sensor_from", None)))
    sensor = make_sensor(args)
    plan_depth = plan_depth_arg(getattr(args, "plan_depth", str(R.PLAN_DEPTH)))
    lag = getattr(args, "edge_lag", None)
    if lag is not None and lag < 1:
        raise ValueError(f"--edge-lag must be >= 1 reading, got {lag}")
    tail = getattr(args, "plan_tail", 0)
    policy = getattr(args, "plan_policy", 0)
    prior = make_prior(args)
    patches = () if args.no_patches else tuple(Patch(x, y, c) for x, y, c in R.PATCHES)
    return MissionConfig(
        model=args.model, levels=levels, tolerance_cm=args.tolerance,
        max_measurements=args.max_measurements, seed=args.seed, n_live=args.n_live,
        confirm_n_live=args.confirm_n_live, confirm_margin=args.confirm_margin,
        decide_models=args.decide_models,
        inquiry=inquiry, scene=None if scene is None else scene.describe(),
        sensor=sensor, patches=patches, prior=prior, plan_depth=plan_depth, plan_tail=tail,
        plan_policy=policy,
    )


def plan_depth_arg(text: Any) -> int | str:
    """``--plan-depth``: an integer 1 to ``PLAN_MAX_DEPTH`` or ``auto`` (ValueError naming the
    option)."""
    if str(text).strip() == R.PLAN_DEPTH_AUTO:
        return R.PLAN_DEPTH_AUTO
    try:
        depth = int(str(text))
    except ValueError:
        depth = 0
    if not 1 <= depth <= R.PLAN_MAX_DEPTH:
        raise ValueError(f"--plan-depth must be 1 to {R.PLAN_MAX_DEPTH} or "
                         f"{R.PLAN_DEPTH_AUTO}, got {text!r}")
    return depth


def _or(value: Any, default: Any) -> Any:
    """``value`` unless the option was not given (None)."""
    return default if value is None else value


def output_config(args: argparse.Namespace) -> OutputConfig:
    """The outputs of the ``output`` and log options (ValueError naming a bad option)."""
    plot_steps = parse_plot_steps(args.plot_steps)
    defaults = OutputConfig()
    live = (args.foxglove_host, args.foxglove_port, args.foxglove_wait, args.foxglove_linger)
    return OutputConfig(
        summary=None if args.summary is None else Path(args.summary),
        plot_dir=None if args.plot is None else Path(args.plot),
        plot_steps=plot_steps, progress=not args.quiet, write_log=not args.no_log,
        log_path=args.log, log_dir=args.log_dir or Path(R.LOG_DIR),
        foxglove=args.foxglove or any(v is not None for v in live),
        foxglove_host=_or(args.foxglove_host, defaults.foxglove_host),
        foxglove_port=_or(args.foxglove_port, defaults.foxglove_port),
        foxglove_wait_s=_or(args.foxglove_wait, defaults.foxglove_wait_s),
        foxglove_linger_s=_or(args.foxglove_linger, defaults.foxglove_linger_s),
        strict=args.strict, plot_combined=args.plot_combined,
    )


def run_inproc(config: MissionConfig, scene: Any, outputs: OutputConfig, *,
               edge_lag: int | None = None) -> int:
    """Run the mission ``config`` in this process against the simulated ``scene`` (a
    :class:`sim.scene.Scene`), writing ``outputs``; exit code.  With ``plan_depth > 1`` its
    plans are walked by the in-process edge emulator (:func:`ground.mission.loop.run_planned`;
    ``edge_lag``: readings per ground update, None: all a plan holds)."""
    print(scene_line(scene.describe()), file=sys.stderr)
    recorder = StepRecorder()
    try:  # the MCAP log and live view; the log observes first
        opened = MissionOutputs(outputs, config, scene)
    except (OSError, ValueError) as exc:
        print(f"ii mission: {exc}", file=sys.stderr)
        return 2
    config = opened.config
    observers: list[Any] = [*opened.observers, recorder]
    printer = ProgressPrinter() if outputs.progress else None
    if printer is not None:
        observers.append(printer)
    try:
        result = run_mission(config, SceneSource(scene, seed=config.seed), observers,
                             edge_lag=edge_lag)
    finally:  # a failure's line starts on a line of its own
        if printer is not None:
            printer.close()
    print_report(result)
    write_outputs(outputs, config, result, recorder.steps, scene)
    opened.close()
    return exit_code(result, outputs)


def run(args: argparse.Namespace) -> int:
    """``ii mission`` entry point: the options become a scene, a mission config and an output
    config, then router, edge and ground processes over Zenoh
    (:mod:`ground.remote.launcher`), or this process with ``--inproc``, run the mission."""
    try:  # every option and output path, before any work
        check_rules(args, MISSION_RULES)
        scene = make_scene(args)
        config = make_config(args, scene)
        outputs = output_config(args)
        check_outputs(outputs, config)
        for what, on in (("--plan-tail", config.plan_tail), ("--plan-policy",
                                                              config.plan_policy)):
            if on and not args.inproc:
                raise ValueError(f"{what}: the ground ii mission starts is told a plan's "
                                 "walk once it leaves the plan and would wait for the "
                                 "readings below it too (use it with ii ground --edge-lag N, "
                                 "or --inproc)")
    except ValueError as exc:
        print(f"ii mission: {exc}", file=sys.stderr)
        return 2
    if args.inproc:
        if args.driver != "sim":
            print("ii mission: --inproc runs the simulated sensor only (no --driver)",
                  file=sys.stderr)
            return 2
        return run_inproc(config, scene, outputs, edge_lag=args.edge_lag)
    if args.driver == "sim":
        return run_orchestrated(config, outputs)
    try:
        speed = float(os.environ.get(EMULATOR_SPEED_ENV, "1"))
    except ValueError:
        speed = float("nan")
    if not speed > 0:
        print(f"ii mission: ${EMULATOR_SPEED_ENV} must be a number > 0, got "
              f"{os.environ.get(EMULATOR_SPEED_ENV)!r}", file=sys.stderr)
        return 2
    return run_orchestrated(config, outputs, driver=args.driver, emulator_speed=speed)
