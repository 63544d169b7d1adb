"""``ii ground``: the ground side of a mission over Zenoh (:func:`ground.remote.ground.run_ground`).

The options become typed configs once: the mission's (:func:`mission_config`: a
:class:`ground.mission.config.MissionConfig`, from the mission options or, from ``ii mission``,
from the JSON file of the internal ``--mission-config``), the outputs'
(:func:`ground.cli.mission.output_config`) and the runtime's and Zenoh's
(:func:`runtime_config`: a :class:`ground.remote.ground.GroundRuntimeConfig`).  Lengths cm,
angles degrees, times seconds.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import sys
from pathlib import Path

from ground.cli.checks import (
    GROUND_RULES,
    MISSION_RULES,
    check_mission_id,
    check_output_file,
    check_outputs,
    check_plan_tail,
    check_rules,
)
from ground.cli.mission import add_mission_arguments, make_config, make_scene, output_config
from ground.mission.config import MissionConfig
from ground.records import EDGE_WAIT_S
from ground.remote.ground import MOTIONS, GroundRuntimeConfig, per_instrument, run_ground
from ground.remote.pool import SPREAD_S, STALL_S
from protocol.cli import add_zenoh_arguments, zenoh_options
from protocol.keys import DEFAULT_INSTRUMENT, validate_instrument
from protocol.session import MAX_SESSIONS


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register ``ii ground``."""
    g = subparsers.add_parser(
        "ground", help="run missions whose readings come from edges over Zenoh",
        description="Run the ground: one mission per --instrument, readings requested from that "
                    "instrument's edge over Zenoh (exactly once, retried through outages). "
                    "Lengths cm, angles degrees, times seconds.")
    add_ground_arguments(g)
    g.set_defaults(func=run)


def add_ground_arguments(p: argparse.ArgumentParser) -> None:
    """Flags of ``ii ground``: the mission's, the log's, Zenoh's and the runtime's."""
    add_mission_arguments(p, ground=True)
    p.add_argument("--mission-config", type=Path, default=None, help=argparse.SUPPRESS)
    # internal (``ii mission``): the MissionConfig as JSON; replaces the mission and scene options
    p.add_argument("--prog-name", default="ii ground", help=argparse.SUPPRESS)
    # internal (``ii mission``): the command named at the start of error lines
    add_zenoh_arguments(p, default_mode="client")
    r = p.add_argument_group("runtime")
    r.add_argument("--instrument", action="append", metavar="NAME",
                   help=f"instrument to run a mission on (repeatable or comma-separated: a "
                        f"fleet; default {DEFAULT_INSTRUMENT})")
    r.add_argument("--mission-id", default=None, metavar="ID",
                   help="mission id (default: a new one; with several instruments "
                        "<ID>-<instrument>)")
    r.add_argument("--resume", action="store_true",
                   help="if the --log file exists, resume the mission it holds")
    r.add_argument("--retry", type=float, default=2.0, metavar="S",
                   help="seconds before a request is sent again (backs off to 8 s; default 2)")
    r.add_argument("--reading-timeout", type=float, default=600.0, metavar="S",
                   help="give up a reading after this many seconds (default 600)")
    r.add_argument("--edge-wait", type=float, default=EDGE_WAIT_S, metavar="S",
                   help="seconds to wait for the instrument's edge to appear; then the mission "
                        f"ends with an error naming the instrument (default {EDGE_WAIT_S:g}; 0: "
                        "no wait, requests are retried until --reading-timeout)")
    r.add_argument("--motion", choices=MOTIONS, default="home",
                   help="arm motion per reading (default home, as in the paper)")
    r.add_argument("--stats", metavar="PATH.json", default=None,
                   help="write link statistics (requests, retries, latencies) here")
    r.add_argument("--log-level", default="WARNING", help="Python log level (default WARNING)")
    r.add_argument("--edge-lag", type=int, default=None, metavar="N",
                   help="with --plan-depth > 1: hand readings to the mission once N of a plan's "
                        "walk are in, while the edge walks on (hides the link); default: once the "
                        "walk leaves the plan (the readings of an in-process mission)")
    r.add_argument("--edge-sessions", type=int, default=1, metavar="N",
                   help=f"take up to N Zenoh sessions holding an edge's keys as that edge's: "
                        f"for an edge on redundant connections, ii edge --sessions N (1-"
                        f"{MAX_SESSIONS}, default 1; with N > 1 only the router's access control "
                        f"keeps another process off the edge's keys)")
    q = p.add_argument_group("pool (ii ground --pool: missions from ii submit)")
    q.add_argument("--pool", action="store_true",
                   help="run a pool worker: take submitted missions (ii submit) one lease at a "
                        "time from their edges, take over those of dead workers; the mission "
                        "options are the submissions'")
    q.add_argument("--worker", default=None, metavar="NAME",
                   help="this worker's name (default HOST-PID); its lease holder name is "
                        "ground/pool/NAME")
    q.add_argument("--summary-dir", type=Path, default=None, metavar="DIR",
                   help="with --pool: write each mission's summary here as <mission>.json")
    q.add_argument("--state-dir", type=Path, default=None, metavar="DIR",
                   help="with --pool: keep this worker's replica of the fleet's records here "
                        "(reloaded on restart)")
    q.add_argument("--max-missions", type=int, default=8, metavar="N",
                   help="with --pool: missions run at once (default 8)")
    q.add_argument("--spread", type=float, default=SPREAD_S, metavar="S",
                   help="with --pool: a worker running k missions waits k x S before taking "
                        f"another (default {SPREAD_S:g})")
    q.add_argument("--stall", type=float, default=STALL_S, metavar="S",
                   help="with --pool: a mission that shows no sign of work for S seconds (no "
                        "step, reading or wait on its edge) is stalled: release its lease so "
                        f"another worker takes it over (default {STALL_S:g})")


def instruments(args: argparse.Namespace) -> tuple[str, ...]:
    """The instruments of ``--instrument`` (repeatable, comma-separated; ValueError naming a bad
    or repeated one)."""
    names: list[str] = []
    for v in args.instrument or [DEFAULT_INSTRUMENT]:
        for n in str(v).split(","):
            n = n.strip()
            if n:
                validate_instrument(n)
                if n in names:
                    raise ValueError(f"--instrument: {n!r} given twice")
                names.append(n)
    return tuple(names)


def mission_config(args: argparse.Namespace) -> MissionConfig:
    """The mission of ``--mission-config`` (a :meth:`MissionConfig.to_dict` JSON file), else of
    the mission options, with the scene of ``--scene`` when given (a simulated edge)."""
    if args.mission_config is not None:
        return MissionConfig.from_dict(json.loads(Path(args.mission_config).read_text()))
    return make_config(args, make_scene(args) if args.scene is not None else None)


def runtime_config(args: argparse.Namespace) -> GroundRuntimeConfig:
    """The runtime and Zenoh options (a client waits for its router unless told otherwise)."""
    z = zenoh_options(args)
    if z.connect_timeout_s is None and (z.mode or "client") == "client" and not z.config_file:
        z = dataclasses.replace(z, connect_timeout_s=-1.0)
    return GroundRuntimeConfig(
        instruments=instruments(args), mission_id=args.mission_id, resume=args.resume,
        retry_s=args.retry, reading_timeout_s=args.reading_timeout, edge_wait_s=args.edge_wait,
        motion=args.motion, stats_path=None if args.stats is None else Path(args.stats),
        edge_lag=args.edge_lag, edge_sessions=args.edge_sessions, zenoh=z, prog=args.prog_name,
    )


def run_pool_worker(args: argparse.Namespace) -> int:
    """``ii ground --pool``: a pool worker (:func:`ground.remote.pool.run_pool`)."""
    from ground.remote.pool import PoolConfig, run_pool

    prog = "ii ground --pool"
    try:
        check_rules(args, GROUND_RULES)
        runtime = runtime_config(args)
        kw = {} if args.worker is None else {"worker": args.worker}
        config = PoolConfig(
            log_dir=None if args.no_log else Path(args.log_dir), summary_dir=args.summary_dir,
            state_dir=args.state_dir, max_missions=args.max_missions, spread_s=args.spread,
            stall_s=args.stall,
            retry_s=runtime.retry_s, reading_timeout_s=runtime.reading_timeout_s,
            edge_wait_s=runtime.edge_wait_s, edge_sessions=runtime.edge_sessions,
            zenoh=runtime.zenoh, prog=prog, **kw)
        for d in (config.summary_dir, config.log_dir, config.state_dir):
            if d is not None:
                d.mkdir(parents=True, exist_ok=True)
    except Exception as exc:  # noqa: BLE001 - ValueError, OSError
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    return run_pool(config)


def run(args: argparse.Namespace) -> int:
    """``ii ground``: run the missions, close everything; exit code (0 ok, 1 failed, 2 usage)."""
    logging.basicConfig(level=str(args.log_level).upper(), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if args.pool:
        return run_pool_worker(args)
    try:  # every option and output path, before any work
        check_rules(args, MISSION_RULES)
        check_rules(args, GROUND_RULES)
        check_plan_tail(args)
        check_mission_id(args.mission_id)
        runtime = runtime_config(args)
        config = mission_config(args)
        outputs = output_config(args)
        if args.stats is not None:
            check_output_file(args.stats, "--stats")
        check_outputs(outputs, config, resume=args.resume, paths=[
            dataclasses.replace(outputs, **{k: per_instrument(getattr(outputs, k), name,
                                                              runtime.fleet)
                                            for k in ("log_path", "summary", "plot_dir")})
            for name in runtime.instruments])
    except Exception as exc:  # ValueError, KeyExprError, OSError (a --mission-config file)
        print(f"{args.prog_name}: {exc}", file=sys.stderr)
        return 2
    return run_ground(config, outputs, runtime)
