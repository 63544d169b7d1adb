"""``ii bench``: benchmarks that print figures (they assert nothing about time).

Each bench's options are turned into its typed config here
(:class:`ground.bench.inference.InferenceBenchConfig`,
:class:`ground.bench.measurements.MeasurementsBenchConfig`,
:class:`ground.bench.link.LinkBenchConfig`) and its ``run(config)`` is called with it.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Callable
from pathlib import Path

from ground import records as R
from ground.bench import bound, fleet, inference, link, measurements, models, plan
from ground.bench.bound import BOUND_FAMILIES, BoundBenchConfig
from ground.bench.inference import InferenceBenchConfig
from ground.bench.link import PROFILES, TRANSPORTS, LinkBenchConfig
from ground.bench.measurements import FAMILIES, STRATEGIES, MeasurementsBenchConfig
from ground.bench.plan import PlanBenchConfig
from ground.cli.mission import levels_arg, make_levels

# --------------------------------------------------------------------------- inference


def add_inference_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``ii bench inference``."""
    parser.add_argument(
        "--seeds", type=int, default=30, help="runs of our sampler per data set (default 30)"
    )
    parser.add_argument(
        "--n-live",
        type=int,
        default=700,
        help="live points of our sampler (default 700: about the ln Z error bar of dynesty's "
        "default 500 live points)",
    )
    parser.add_argument(
        "--dynesty-seeds",
        type=int,
        default=2,
        help="dynesty runs per data set; 0 skips dynesty (default 2; 1-60 s each)",
    )
    parser.add_argument(
        "--dynesty-n-live",
        type=int,
        default=None,
        help="dynesty live points (default: dynesty's own default, 500)",
    )
    parser.add_argument(
        "--cases",
        nargs="*",
        default=None,
        help="data sets to run (default all: circle-plateau circle-found "
        "square-plateau square-found)",
    )


def run_inference(args: argparse.Namespace) -> int:
    """``ii bench inference``."""
    return inference.run(InferenceBenchConfig(
        seeds=args.seeds, n_live=args.n_live, dynesty_seeds=args.dynesty_seeds,
        dynesty_n_live=args.dynesty_n_live,
        cases=None if args.cases is None else tuple(args.cases)))


# --------------------------------------------------------------------------- measurements


def add_measurements_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``ii bench measurements``."""
    strategies = ",".join(STRATEGIES)
    p.add_argument("--scenes", type=int, default=50, help="number of scenes (default 50)")
    p.add_argument("--seed", type=int, default=0, help="base seed of the scenes (default 0)")
    p.add_argument("--family", choices=tuple(FAMILIES), default="prior",
                   help="scene family: prior (default: scenes from the prior, the strategies "
                        "below) or a sensor family run by several grounds on the same scenes "
                        "and noise: footprint (FWHM 1-2.5 cm; grounds known, inferred, point), "
                        "levels (unknown levels, noise and footprint; calibrate, point), "
                        "calibrate (the levels scenes with issue 12's goals checked; "
                        "calibrate, point, calibrate-shape, paper, calibrate-var, "
                        "calibrate-first, known: told the true sensor), "
                        "misfit-psf (FWHM 2.5-3.5 cm; point, known), misfit-levels (levels "
                        "0.7/0.25; point, known), offfield (the centre off the field; point, "
                        "wide)")
    p.add_argument("--strategies", default=None,
                   help=f"comma-separated subset of {strategies} (default all), or of the "
                        "family's grounds")
    p.add_argument("--model", choices=("circle", "square"), default="circle",
                   help="scene prior and fitted model (default circle); with a sensor "
                        "--family, the shape of its scenes (a square's half-side 2-10 cm, "
                        "angle 0-90 degrees)")
    p.add_argument("--scene-size", default=None, metavar="LO,HI",
                   help="draw the scenes' size (circle r, square half, cm) uniformly in [LO, HI] "
                        "instead of from the prior, e.g. 1,2 for tiny circles; the fitted "
                        "model's prior is unchanged")
    p.add_argument("--tolerance", type=float, default=R.TOLERANCE_CM, metavar="CM",
                   help=f"posterior sd tolerance, cm (default {R.TOLERANCE_CM:g})")
    p.add_argument("--noise", type=float, default=R.SIGMA, metavar="SIGMA",
                   help=f"sensor noise sd (default {R.SIGMA:g})")
    p.add_argument("--levels", type=levels_arg, default=(R.D_WHITE, R.D_BLACK), metavar="DW,DB",
                   help=f"reading on white and on black (default {R.D_WHITE:g},{R.D_BLACK:g})")
    p.add_argument("--max-measurements", type=int, default=R.MAX_MEASUREMENTS, metavar="N",
                   help=f"cap for the adaptive strategies (default {R.MAX_MEASUREMENTS})")
    p.add_argument("--random-max", type=int, default=1500, metavar="N",
                   help="cap for random points (default 1500)")
    p.add_argument("--n-live", type=int, default=R.N_LIVE, help="nested-sampling live points")
    p.add_argument("--json", metavar="PATH", default=None, help="also write per-scene results")
    p.add_argument("--quiet", action="store_true", help="no per-scene lines")


def parse_range(text: str, option: str) -> tuple[float, float]:
    """``LO,HI`` as two finite floats with LO < HI (ValueError naming ``option``)."""
    try:
        lo, hi = (float(v) for v in str(text).split(","))
    except ValueError:
        raise ValueError(f"{option}: expected LO,HI, got {text!r}") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
        raise ValueError(f"{option}: need 0 < LO < HI, got {text!r}")
    return lo, hi


def measurements_config(args: argparse.Namespace) -> MeasurementsBenchConfig:
    """The bench's config of the options (ValueError naming a bad option)."""
    levels = make_levels(args)
    family = getattr(args, "family", "prior")
    known = FAMILIES[family]
    wanted = known if args.strategies is None else tuple(
        s.strip() for s in args.strategies.split(",") if s.strip())
    bad = [s for s in wanted if s not in known]
    if bad:
        raise ValueError(f"--strategies: unknown {bad} for --family {family}; choose from "
                         f"{list(known)}")
    if args.scenes < 1:
        raise ValueError("--scenes must be >= 1")
    size = parse_range(args.scene_size, "--scene-size") if args.scene_size else None
    return MeasurementsBenchConfig(
        scenes=args.scenes, seed=args.seed, strategies=wanted, model=args.model,
        scene_size=size, tolerance_cm=args.tolerance, levels=levels,
        max_measurements=args.max_measurements, random_max=args.random_max, n_live=args.n_live,
        json_path=None if args.json is None else Path(args.json), quiet=args.quiet,
        family=family)


def run_measurements(args: argparse.Namespace) -> int:
    """``ii bench measurements`` (exit code 2 on bad options)."""
    try:
        config = measurements_config(args)
    except ValueError as exc:
        print(f"ii bench measurements: {exc}", file=sys.stderr)
        return 2
    return measurements.run(config)


# --------------------------------------------------------------------------- link


def add_link_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``ii bench link``."""
    p.add_argument("--profiles", default=",".join(PROFILES),
                   help=f"comma-separated profiles (default all: {', '.join(PROFILES)})")
    p.add_argument("--scene", default="circle:11,16,4.5", help="true shape (cm), edge side")
    p.add_argument("--seed", type=int, default=None,
                   help="mission and sensor seed (default 1)")
    p.add_argument("--seeds", default=None, metavar="LIST",
                   help="several seeds (e.g. 1,2,3,4 or 1-4), each a bench with its own loopback "
                        "baseline, then every profile's ratios, median and pooled ratio (the sum "
                        "of the walls over the sum of the baselines); instead of --seed")
    p.add_argument("--tolerance", type=float, default=0.7, metavar="CM",
                   help="mission stopping tolerance, cm (default 0.7: about 10 readings)")
    p.add_argument("--n-live", type=int, default=120, help="nested-sampling live points")
    p.add_argument("--timeout", type=float, default=600.0, metavar="S",
                   help="give up a profile after this many seconds")
    p.add_argument("--edge-heartbeat", type=float, default=None, metavar="S",
                   help="seconds between the edge's status messages (edge default if unset)")
    p.add_argument("--json", metavar="PATH", default=None, help="also write the rows as JSON")
    p.add_argument("--keep", metavar="DIR", default=None,
                   help="keep each run's logs, journal and mission log under DIR")
    p.add_argument("--plan-depth", default="auto", metavar="D|auto",
                   help="each profile also runs with contingent plans D readings deep "
                        "(default auto: chosen by the ground from the measured round trip, move "
                        "and compute times; 1: D = 1 only)")
    p.add_argument("--edge-lag", default="1", metavar="N|none",
                   help="with D > 1, readings handed to the mission at once while the edge "
                        "walks on (default 1; none: the whole walk, the edge waits at the leaves)")
    p.add_argument("--time-scale", type=float, default=1.0, metavar="X",
                   help="the simulated arm's wall seconds per second of NXT motion (default 1: "
                        "real time)")
    p.add_argument("--transport", default="tcp", choices=TRANSPORTS,
                   help="Zenoh transport between the hosts (default tcp)")
    p.add_argument("--skip-d1", action="store_true",
                   help="run the profiles at the chosen depth only (the loopback D = 1 baseline "
                        "still runs)")
    p.add_argument("--tcp-thin", action="store_true",
                   help="set net.ipv4.tcp_thin_linear_timeouts=1 on both emulated hosts (TCP's "
                        "retransmission timeout does not back off for a stream with few packets "
                        "in flight)")
    p.add_argument("--congestion", default="auto", metavar="auto|host|NAME",
                   help="TCP congestion control of both emulated hosts' route over the link: "
                        "auto (default: cubic at 2 s one way or more, as deploy/README advises, "
                        "the host's default elsewhere), host, or an algorithm of this kernel "
                        "(cubic, bbr, reno, ...)")
    p.add_argument("--edge-sessions", type=int, default=1, metavar="N",
                   help="the edge serves on N redundant Zenoh sessions (ii edge --sessions N, "
                        "ii ground --edge-sessions N: N TCP connections across the link) in the "
                        "profiles' runs; the loopback D = 1 baseline keeps 1 (default 1)")
    p.add_argument("--edge-sporadic", action="store_true",
                   help="the edge's data publishers send their sequence-number heartbeat only "
                        "after a publication (ii edge --sporadic-heartbeat) in the profiles' "
                        "runs")
    p.add_argument("--plan-tail", type=int, default=0, metavar="N",
                   help="with D > 1, N readings fixed in advance below each plan leaf (ii "
                        "ground --plan-tail N), read by the edge when the next plan is late "
                        "(default 0)")
    p.add_argument("--plan-policy", type=int, default=0, metavar="N",
                   help="with D > 1, up to N readings below each plan's tree that the edge "
                        "chooses itself from the hypotheses sent with the plan (ii ground "
                        "--plan-policy N) when the next plan is late (default 0)")


def _plan_depth(text: str) -> int | str:
    if str(text) == "auto":
        return "auto"
    try:
        return int(text)
    except ValueError:
        raise ValueError(f"--plan-depth: expected a depth >= 1 or auto, got {text!r}") from None


def _edge_lag(text: str) -> int | None:
    if str(text).lower() == "none":
        return None
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        raise ValueError(f"--edge-lag: expected a number of readings >= 1 or none, got {text!r}")
    return n


def _seeds(text: str | None, seed: int | None) -> tuple[int, ...]:
    """``--seeds``: comma-separated integers or ranges ``A-B`` (inclusive), distinct; () when
    not given.  Raises ValueError with the option's name."""
    if text is None:
        return ()
    if seed is not None:
        raise ValueError("--seed and --seeds: give one of them")
    out: list[int] = []
    try:
        for part in str(text).split(","):
            lo, sep, hi = part.strip().partition("-")
            if sep and lo:  # a range (a leading "-" is a negative seed)
                a, b = int(lo), int(hi)
                if b < a:
                    raise ValueError
                out += range(a, b + 1)
            else:
                out.append(int(part))
    except ValueError:
        raise ValueError(f"--seeds: expected integers or ranges like 1,2,5-8, got {text!r}"
                         ) from None
    if len(set(out)) != len(out):
        raise ValueError(f"--seeds: a seed is given twice in {text!r}")
    return tuple(out)


def run_link(args: argparse.Namespace) -> int:
    """``ii bench link``."""
    try:
        depth, lag = _plan_depth(args.plan_depth), _edge_lag(args.edge_lag)
        seeds = _seeds(args.seeds, args.seed)
    except ValueError as exc:
        print(f"ii bench link: {exc}", file=sys.stderr)
        return 2
    return link.run(LinkBenchConfig(
        profiles=tuple(n.strip() for n in str(args.profiles).split(",") if n.strip()),
        scene=args.scene, seed=1 if args.seed is None else args.seed, seeds=seeds,
        tolerance_cm=args.tolerance, n_live=args.n_live,
        timeout_s=args.timeout, edge_heartbeat_s=args.edge_heartbeat,
        json_path=None if args.json is None else Path(args.json),
        keep_dir=None if args.keep is None else Path(args.keep),
        plan_depth=depth, edge_lag=lag,
        time_scale=args.time_scale, transport=args.transport, skip_d1=args.skip_d1,
        tcp_thin=args.tcp_thin, edge_sessions=args.edge_sessions,
        edge_sporadic=args.edge_sporadic, plan_tail=args.plan_tail,
        congestion=args.congestion, plan_policy=args.plan_policy))


# --------------------------------------------------------------------------- models


def add_models_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``ii bench models``."""
    p.add_argument("--scenes", type=int, default=20, help="scenes per shape (default 20)")
    p.add_argument("--seed", type=int, default=0, help="scene i of a shape uses seed + i")
    p.add_argument("--decide-models", type=float, default=0.0, metavar="NATS",
                   help="the lead auto waits for (default 0: auto's own, "
                        f"{R.AUTO_DECIDE_NATS:g})")
    p.add_argument("--shapes", default=",".join(R.COMPARE_MODELS),
                   help=f"true shapes of the scenes (default {','.join(R.COMPARE_MODELS)})")
    p.add_argument("--json", metavar="PATH", default=None, help="also write the rows as JSON")


def run_models(args: argparse.Namespace) -> int:
    """``ii bench models`` (exit code 2 on bad options)."""
    try:
        config = models.ModelsBenchConfig(
            scenes=args.scenes, seed=args.seed, decide_nats=args.decide_models,
            json_path=None if args.json is None else Path(args.json),
            shapes=tuple(s.strip() for s in args.shapes.split(",") if s.strip()))
    except ValueError as exc:
        print(f"ii bench models: {exc}", file=sys.stderr)
        return 2
    return models.run(config)


# --------------------------------------------------------------------------- fleet


def add_fleet_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``ii bench fleet``."""
    p.add_argument("--instruments", type=int, default=3,
                   help="simulated instruments, one mission each (default 3; the issue's "
                        "goal: 20)")
    p.add_argument("--workers", type=int, default=2, help="pool workers (default 2; goal: 3)")
    p.add_argument("--over", type=float, default=10.0, metavar="S",
                   help="submit the missions evenly over this many seconds (default 10)")
    p.add_argument("--seed", type=int, default=1, help="mission i has seed SEED + i")
    p.add_argument("--n-live", type=int, default=120, help="live points (default 120)")
    p.add_argument("--tolerance", type=float, default=0.5, metavar="CM",
                   help="mission tolerance, cm (default 0.5)")
    p.add_argument("--time-scale", type=float, default=1.0,
                   help="the edges' wall seconds per simulated second of motion (default 1)")
    p.add_argument("--lease", type=float, default=3.0, metavar="S",
                   help="the edges' lease time (default 3)")
    p.add_argument("--timeout", type=float, default=1800.0, metavar="S",
                   help="give up after this long (default 1800)")
    p.add_argument("--no-compare", action="store_true",
                   help="do not run each mission alone (--inproc) to compare readings")
    p.add_argument("--run-dir", type=Path, default=None, help="keep the run's files here")
    p.add_argument("--router-fanout", type=int, default=0, metavar="MESSAGES",
                   help="instead: push MESSAGES 200-byte puts through one router to "
                        "--workers subscribers; deliveries/s and router CPU per delivery")
    p.add_argument("--replay-cost", type=int, default=0, metavar="MISSIONS",
                   help="instead: CPU of a takeover's replay in one process, full against "
                        "fast, for the first MISSIONS missions, each taken over at its last "
                        "reading")
    p.add_argument("--json", metavar="PATH", default=None, help="also write the figures here")


def run_fleet(args: argparse.Namespace) -> int:
    """``ii bench fleet`` (exit code 2 on bad options)."""
    if args.replay_cost:
        if not 1 <= args.replay_cost <= 200 or not args.n_live > 0 or not args.tolerance > 0:
            print("ii bench fleet: --replay-cost must be within 1..200, --n-live and "
                  "--tolerance > 0", file=sys.stderr)
            return 2
        r = fleet.replay_cost(missions=args.replay_cost, seed=args.seed, n_live=args.n_live,
                              tolerance_cm=args.tolerance)
        for row in r["missions"]:
            print(f"replay of {row['scene']} seed {row['seed']} taken over at reading "
                  f"{row['readings'] - 1}: CPU full {row['full_cpu_s']:.2f} s, fast "
                  f"{row['fast_cpu_s']:.2f} s, ratio {row['ratio']:.3f}")
        print(f"replay cost: fast / full CPU = {r['ratio']:.3f} over {len(r['missions'])} "
              f"mission(s) (--n-live {args.n_live})")
        if args.json:
            Path(args.json).write_text(json.dumps(r, indent=2) + "\n")
        return 0
    if args.router_fanout:
        if not 1 <= args.router_fanout <= 10_000_000 or not 1 <= args.workers <= 64:
            print("ii bench fleet: --router-fanout must be within 1..1e7 and --workers within "
                  "1..64", file=sys.stderr)
            return 2
        f = fleet.router_fanout(messages=args.router_fanout, subscribers=args.workers)
        print(f"router fan-out: {f['messages']} puts of {f['size']} B to {f['subscribers']} "
              f"subscribers: {f['delivered']} delivered in {f['wall_s']:.2f} s = "
              f"{f['deliveries_per_s']:.0f} deliveries/s; router CPU {f['router_cpu_s']:.2f} s "
              f"= {f['router_cpu_per_delivery_us']:.1f} us per delivery")
        return 0 if f["delivered"] == f["messages"] * f["subscribers"] else 1
    try:
        config = fleet.FleetBenchConfig(
            instruments=args.instruments, workers=args.workers, over_s=args.over,
            seed=args.seed, n_live=args.n_live, tolerance_cm=args.tolerance,
            time_scale=args.time_scale, lease_s=args.lease, timeout_s=args.timeout,
            compare=not args.no_compare, run_dir=args.run_dir,
            json_path=None if args.json is None else Path(args.json))
    except ValueError as exc:
        print(f"ii bench fleet: {exc}", file=sys.stderr)
        return 2
    return fleet.run(config)
# --------------------------------------------------------------------------- plan


def add_plan_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``ii bench plan``."""
    p.add_argument("--scenes", type=int, default=3, help="scenes from the prior (default 3)")
    p.add_argument("--seed", type=int, default=0, help="base seed of the scenes (default 0)")
    p.add_argument("--depth", type=int, default=4,
                   help=f"plan depth, 2 to {R.PLAN_MAX_DEPTH} (default 4)")
    p.add_argument("--tolerance", type=float, default=R.TOLERANCE_CM, metavar="CM",
                   help=f"posterior sd tolerance, cm (default {R.TOLERANCE_CM:g})")
    p.add_argument("--n-live", type=int, default=R.N_LIVE, help="nested-sampling live points")
    p.add_argument("--json", metavar="PATH", default=None, help="also write the per-step rows")


def run_plan(args: argparse.Namespace) -> int:
    """``ii bench plan`` (exit code 2 on bad options)."""
    try:
        config = PlanBenchConfig(scenes=args.scenes, seed=args.seed, depth=args.depth,
                                 n_live=args.n_live, tolerance_cm=args.tolerance,
                                 json_path=None if args.json is None else Path(args.json))
    except ValueError as exc:
        print(f"ii bench plan: {exc}", file=sys.stderr)
        return 2
    return plan.run(config)


# --------------------------------------------------------------------------- bound


def add_bound_arguments(p: argparse.ArgumentParser) -> None:
    """Options of ``ii bench bound``."""
    p.add_argument("--family", default="calibrate",
                   help=f"sensor family of the scenes: {', '.join(BOUND_FAMILIES)} (default "
                        "calibrate: the sensor known against inferred; footprint: its width "
                        "known against inferred)")
    p.add_argument("--scenes", type=int, default=12, help="scenes (default 12)")
    p.add_argument("--seed", type=int, default=0, help="base seed of the scenes (default 0)")
    p.add_argument("--model", default="circle", help="circle (default) or square")
    p.add_argument("--tolerance", type=float, default=R.TOLERANCE_CM, metavar="CM",
                   help=f"posterior sd tolerance, cm (default {R.TOLERANCE_CM:g})")
    p.add_argument("--grid", type=float, default=0.25, metavar="CM",
                   help="the candidates' grid cell, cm (default 0.25)")
    p.add_argument("--json", metavar="PATH", default=None, help="also write the per-scene rows")


def run_bound(args: argparse.Namespace) -> int:
    """``ii bench bound`` (exit code 2 on bad options)."""
    try:
        config = BoundBenchConfig(family=args.family, scenes=args.scenes, seed=args.seed,
                                  model=args.model, tolerance_cm=args.tolerance,
                                  grid_cm=args.grid,
                                  json_path=None if args.json is None else Path(args.json))
    except ValueError as exc:
        print(f"ii bench bound: {exc}", file=sys.stderr)
        return 2
    return bound.run(config)


# --------------------------------------------------------------------------- ii bench

# name -> (add its options, run it, help)
BENCHES: dict[str, tuple[Callable[[argparse.ArgumentParser], None],
                         Callable[[argparse.Namespace], int], str]] = {
    "inference": (
        add_inference_arguments, run_inference,
        "nested sampling vs grid-quadrature oracle (and dynesty when installed): "
        "wall time, likelihood calls, log Z error and calibration over seeds",
    ),
    "measurements": (
        add_measurements_arguments, run_measurements,
        "readings needed per inquiry strategy (ours, the paper's histogram, random, raster) "
        "over seeded scenes from the prior: median/mean/p90/max, converged, coverage, compute",
    ),
    "models": (
        add_models_arguments, run_models,
        "--model auto against the true model on circle and square scenes from the priors: "
        "how often auto names the true shape and its extra readings",
    ),
    "bound": (
        add_bound_arguments, run_bound,
        "readings the locally optimal design needs (Cramer-Rao, a certified lower bound) on "
        "the sensor families' scenes, the sensor known against inferred (issue 12)",
    ),
    "plan": (
        add_plan_arguments, run_plan,
        "what a contingent plan costs the ground: compute of one plan extension (2^(D-1) new "
        "leaves) against an ordinary step, missions on scenes from the prior (issue 13)",
    ),
    "link": (
        add_link_arguments, run_link,
        "a mission over Zenoh (router, edge, ground processes) under emulated links: wall "
        "time and round trips per reading, as a ratio to the ideal (readings x RTT + compute)",
    ),
    "fleet": (
        add_fleet_arguments, run_fleet,
        "N simulated instruments and W pool workers (ii ground --pool), missions submitted "
        "over T s: converged, missions per hour per worker, CPU per reading, equal to --inproc",
    ),
}


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register ``ii bench`` and its benches."""
    p = subparsers.add_parser("bench", help="benchmarks that print figures")
    sub = p.add_subparsers(dest="bench", metavar="BENCH", required=True)
    for name, (add_arguments, run, help_) in BENCHES.items():
        bp = sub.add_parser(name, help=help_, description=help_)
        add_arguments(bp)
        bp.set_defaults(func=run)

