"""``ii mission``: locate and characterize a shape on a simulated scene in few readings.

By default the mission runs between separate router, edge (simulated arm) and ground processes
over Zenoh on loopback (:func:`ground.remote.launcher.run_orchestrated`); ``--inproc`` runs it in
this
process (:func:`run_inproc`: the simulated sensor is read directly), for benchmarks.  Both print
the same progress and write the same summary.
"""

from __future__ import annotations

import argparse
import math
import sys
from typing import Any, TextIO

from ground.cli.log import MissionOutputs, add_log_arguments
from ground.mission.config import DEFAULT_N_LIVE, MissionConfig
from ground.mission.loop import MissionResult, Step, StepRecorder, model_lead, run_mission
from ground.mission.sources import SceneSource, prior_scene, simulated_scene
from ground.science.inquiry import InquiryConfig
from ground.science.models import MODELS, Field, Levels, parse_scene


def levels_arg(text: str) -> tuple[float, float]:
    """``--levels DW,DB`` as two floats (an argparse type: a clear error naming the option)."""
    try:
        dw, db = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--levels: expected DW,DB (reading on white, on black), got {text!r}"
        ) from None
    return dw, db


def _scene_arg(text: str) -> tuple[str, list[float]]:
    """``--scene NAME:V1,...`` as (model name, parameters), for any registered shape."""
    try:
        return parse_scene(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"--scene: {exc}") from None


def add_mission_arguments(p: argparse.ArgumentParser) -> None:
    """The options of a mission (shared with other runtimes of ``ii mission``)."""
    g = p.add_argument_group("scene (simulated)")
    g.add_argument("--scene", type=_scene_arg, default=None, metavar="SHAPE",
                   help="true shape: circle:X0,Y0,R or square:X0,Y0,HALF,ANGLE_DEG (cm, deg); "
                        "default: drawn from the --model prior with --seed")
    g.add_argument("--noise", type=float, default=0.1, metavar="SIGMA",
                   help="sensor noise sd, reading units (default 0.1)")
    g.add_argument("--levels", type=levels_arg, default=(1.0, 0.0), metavar="DW,DB",
                   help="expected reading on white and on black (default 1,0)")
    g = p.add_argument_group("mission")
    g.add_argument("--seed", type=int, default=0, help="mission seed (default 0)")
    g.add_argument("--model", choices=tuple(MODELS), default="circle",
                   help="hypothesis family fitted (default circle)")
    g.add_argument("--tolerance", type=float, default=0.25, metavar="CM",
                   help="stop when every parameter's posterior sd is below this, cm "
                        "(angles: the rotation moving the edge by this much; default 0.25)")
    g.add_argument("--max-measurements", type=int, default=200, metavar="N",
                   help="stop after N readings (default 200)")
    g.add_argument("--n-live", type=int, default=DEFAULT_N_LIVE, metavar="N",
                   help=f"nested-sampling live points (default {DEFAULT_N_LIVE})")
    g.add_argument("--confirm-n-live", type=int, default=4 * DEFAULT_N_LIVE, metavar="N",
                   help="live points of the run that confirms a stop and gives the reported "
                        f"posterior (default {4 * DEFAULT_N_LIVE}; 0: no confirmation)")
    g.add_argument("--confirm-margin", type=float, default=1.1, metavar="F",
                   help="also run the confirming inference, and let it decide, when every sd "
                        "is below F times its tolerance (default 1.1; 1: only when the first "
                        "run meets the stopping rule)")
    g.add_argument("--decide-models", type=float, default=0.0, metavar="NATS",
                   help="once the parameters are settled, go on until the best compared model "
                        "leads the others' log evidence by NATS, with readings chosen to tell "
                        "them apart (default 0: stop on the parameters alone)")
    g.add_argument("--spacing", type=float, default=1.0, metavar="CM",
                   help="candidate grid spacing, cm (jittered each step; default 1)")
    g.add_argument("--search-spacing", type=float, default=0.5, metavar="CM",
                   help="candidate grid spacing while the shape is still searched for, cm "
                        "(default 0.5; 0 = same as --spacing)")
    g.add_argument("--estimator", choices=("exact", "histogram"), default="exact",
                   help="entropy of the predicted reading: exact mixture entropy (default) or "
                        "the paper's sample-and-histogram estimate")
    g.add_argument("--criterion", choices=("hybrid", "entropy", "variance"), default="hybrid",
                   help="what a reading should gain: entropy of the reading (the paper's eq. 14), "
                        "reduction of the tolerance-scaled posterior variances, or hybrid "
                        "(entropy while searching for the shape, variance once found; default)")
    g.add_argument("--scoring", choices=("weighted", "resampled"), default="weighted",
                   help="hypotheses that score candidates: all weighted posterior samples "
                        "(default) or the K = 150 resampled ones, as in the paper")
    g = p.add_argument_group("output")
    g.add_argument("--summary", metavar="PATH.json", default=None,
                   help="write the mission summary (versioned JSON) here")
    g.add_argument("--plot", metavar="DIR", default=None,
                   help="write Figure 2 panels for chosen steps and convergence.png here")
    g.add_argument("--plot-steps", default=None, metavar="N,N,...",
                   help="readings counts of the steps to draw (default: a few telling ones)")
    g.add_argument("--quiet", action="store_true", help="no progress lines")
    g.add_argument("--inproc", action="store_true",
                   help="run the mission in this process against the simulator (default: "
                        "router, edge and ground processes over Zenoh on loopback)")
    add_log_arguments(p)  # --log, --no-log, --foxglove... (ground/cli_log.py)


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


def make_scene(args: argparse.Namespace) -> Any:
    """The simulated scene of the arguments (``--scene`` or drawn from the prior)."""
    levels = make_levels(args)
    if args.scene is None:
        return prior_scene(args.model, args.seed, levels, Field())
    kind, values = args.scene
    return simulated_scene(kind, values, levels, Field())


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
    inquiry = InquiryConfig(spacing_cm=args.spacing, search_spacing_cm=args.search_spacing or None,
                            estimator=args.estimator, scoring=args.scoring,
                            criterion=args.criterion)
    return MissionConfig(
        model=args.model, levels=levels, tolerance_cm=args.tolerance,
        max_measurements=args.max_measurements, seed=args.seed, n_live=args.n_live,
        confirm_n_live=args.confirm_n_live, confirm_margin=args.confirm_margin,
        decide_models=args.decide_models,
        inquiry=inquiry, scene=None if scene is None else scene.describe(),
    )


def _fmt_params(step: Step) -> str:
    return "  ".join(
        f"{name}={m:6.2f}±{s:5.2f}" for name, m, s in zip(step.names, step.mean, step.sd,
                                                         strict=True)
    )


class ProgressPrinter:
    """Observer printing one line per step: readings, estimate ± sd, next point."""

    def __init__(self, stream: TextIO | None = None) -> None:
        self.stream = stream or sys.stderr

    def on_step(self, step: Step) -> None:
        if step.chosen is not None:
            nxt = (f"next ({step.chosen[0]:5.2f}, {step.chosen[1]:5.2f}) "
                   f"{step.chosen_information:.2f} nats")
        else:
            nxt = f"stop: {step.stop_reason}"
        t = step.inference_s + step.inquiry_s
        print(f"[{step.n:3d} readings] {step.model} {_fmt_params(step)} | {nxt} | {t:.2f} s",
              file=self.stream, flush=True)


def model_verdict(models: dict[str, dict[str, float]], decide_nats: float = 0.0,
                  decisive_nats: float = 3.0) -> str:
    """Which compared model the evidences favour, and whether that is decided: ``decided``
    when the mission was asked to wait for a lead of ``decide_nats`` and got it, ``favoured``
    for a lead of ``decisive_nats`` (about 20 to 1) without being asked, else ``NOT decided``.
    Empty for a single model."""
    ranked = model_lead({k: v["log_evidence"] for k, v in models.items()})
    if ranked is None:
        return ""
    best, second, lead = ranked
    if decide_nats and lead >= decide_nats:
        verdict, hint = "decided", ""
    elif not decide_nats and lead >= decisive_nats:
        verdict, hint = "favoured", ""
    else:
        verdict = "NOT decided by these readings"
        hint = "" if decide_nats else (
            f"; --decide-models {decisive_nats:g} goes on with readings chosen to tell the "
            "models apart")
    return f"{best} {verdict} (leads {second} by {lead:.2f} nats){hint}"


def report(result: MissionResult, stream: TextIO | None = None) -> None:
    """Print the outcome of a mission (estimate, evidences, timing)."""
    out = stream or sys.stdout
    state = "converged" if result.converged else "not converged"
    print(f"mission {state} after {result.n_measurements} readings "
          f"(stop: {result.stop_reason})", file=out)
    for name, p in result.estimate["params"].items():
        unsettled = "" if p.get("settled", True) else (
            f"  NOT settled: sd above the tolerance {p['tolerance']:.3f}")
        print(f"  {name:6s} = {p['mean']:8.3f} ± {p['sd']:.3f} {p['unit']}  "
              f"(95%: {p['lo95']:.3f} .. {p['hi95']:.3f}){unsettled}", file=out)
    ev = ", ".join(f"{k} {v['log_evidence']:.2f} ± {v['log_evidence_err']:.2f}"
                   for k, v in result.models.items())
    print(f"  log evidence (nats): {ev}", file=out)
    verdict = model_verdict(result.models, float(result.config.get("decide_models") or 0.0))
    if verdict:
        print(f"  model: {verdict}", file=out)
    t = result.timing
    print(f"  wall time {t['wall_s']:.2f} s", file=out)


def run_inproc(args: argparse.Namespace) -> int:
    """Run the mission of ``args`` in this process against the simulated scene; exit code."""
    try:
        scene = make_scene(args)
        config = make_config(args, scene)
    except ValueError as exc:
        print(f"ii mission: {exc}", file=sys.stderr)
        return 2
    print(scene_line(scene), file=sys.stderr)
    recorder = StepRecorder()
    try:  # the MCAP log and live view (ground/cli_log.py); the log observes first
        outputs = MissionOutputs(args, config, scene)
    except (OSError, ValueError) as exc:
        print(f"ii mission: {exc}", file=sys.stderr)
        return 2
    config = outputs.config
    observers: list[Any] = [*outputs.observers, recorder]
    if not args.quiet:
        observers.append(ProgressPrinter())
    result = run_mission(config, SceneSource(scene, seed=args.seed), observers)
    report(result)
    write_outputs(args, config, result, recorder.steps, scene)
    outputs.close()
    return 0


def scene_line(scene: Any) -> str:
    """One line naming a simulated scene's shape and true parameters (cm, degrees)."""
    shape = scene.describe()
    return f"scene: {shape['shape']} " + ", ".join(
        f"{k}={v:.3f}" for k, v in shape["params"].items())


def write_outputs(args: argparse.Namespace, config: MissionConfig, result: MissionResult,
                  steps: list[Step], scene: Any = None, stream: TextIO | None = None) -> None:
    """After a mission: the summary JSON (``--summary``) and Figure 2 panels (``--plot``,
    ``--plot-steps``), each path printed to ``stream`` (default stdout)."""
    out = stream or sys.stdout
    if args.summary:
        from ground.mission.summary import build_summary, write_summary

        path = write_summary(args.summary, build_summary(result, scene))
        print(f"summary: {path}", file=out)
    if args.plot:
        from ground.views.plots import mission_figures

        readings = [(*m.point, m.value) for m in result.measurements]
        which = None
        if args.plot_steps:
            which = [int(v) for v in args.plot_steps.split(",") if v.strip()]
        paths = mission_figures(
            steps, readings, args.plot, field=(config.field.x, config.field.y),
            truth=None if scene is None else scene.describe(),
            levels={"d_white": config.levels.d_white, "d_black": config.levels.d_black},
            tolerance=config.tolerance_cm, which=which,
        )
        print(f"figures: {', '.join(str(p) for p in paths)}", file=out)


def run(args: argparse.Namespace) -> int:
    """``ii mission`` entry point: router, edge and ground processes over Zenoh
    (:mod:`ground.remote.launcher`), or in this process with ``--inproc``."""
    if args.inproc:
        return run_inproc(args)
    from ground.remote.launcher import run_orchestrated

    return run_orchestrated(args)
