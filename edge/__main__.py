"""``python -m edge`` (also ``ii edge``): run the edge process beside one arm.

Example, a simulated arm serving instrument ``bench`` through a router on loopback::

    python -m edge --instrument bench --connect tcp/127.0.0.1:7447 \\
        --journal /var/lib/ii/bench.journal --scene circle:12,17,4 --noise 0.1 --seed 7

Prints one line ``edge ready instrument=<name> journal=<path> log=<path>`` on stdout once
serving; logs go to stderr.  SIGTERM or SIGINT shut it down cleanly (exit code 0), finishing the
MCAP protocol log (``--log``, default ``<journal>.mcap``; an existing file is never overwritten,
the next free ``<journal>.<n>.mcap`` is used instead; ``--no-log`` for none).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import secrets
import sys
from pathlib import Path

from protocol.cli import add_zenoh_arguments, zenoh_options
from protocol.keys import DEFAULT_INSTRUMENT, keys, validate_instrument
from protocol.kinematics import ArmGeometry, Kinematics
from protocol.session import config_from_options, stop_on_signals
from sim.scene import DEFAULT_SHAPE, Scene, parse_shape

log = logging.getLogger("edge")


def _floats(text: str, n: int, what: str) -> tuple[float, ...]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{what}: expected {n} comma-separated numbers") from None
    if len(values) != n:
        raise argparse.ArgumentTypeError(f"{what}: expected {n} comma-separated numbers")
    return values


def build_parser() -> argparse.ArgumentParser:
    """The ``python -m edge`` argument parser."""
    p = argparse.ArgumentParser(
        prog="ii edge",
        description="Edge process: executes measure requests on one arm, served over Zenoh. "
        "Lengths in cm, angles in degrees, times in seconds.",
    )
    add_zenoh_arguments(p, default_mode="peer")
    p.add_argument(
        "--instrument",
        default=DEFAULT_INSTRUMENT,
        help=f"instrument name in every key (default {DEFAULT_INSTRUMENT})",
    )
    p.add_argument(
        "--journal", metavar="PATH", help="journal file (default ./ii-edge-<instrument>.journal)"
    )
    log_group = p.add_mutually_exclusive_group()
    log_group.add_argument(
        "--log",
        metavar="PATH.mcap",
        help="MCAP protocol log (default <journal>.mcap; if it exists, <journal>.<n>.mcap)",
    )
    log_group.add_argument("--no-log", action="store_true", help="write no protocol log")
    p.add_argument(
        "--driver",
        choices=("sim", "nxt"),
        default="sim",
        help="sim (default) or nxt (needs nxt-python and a brick)",
    )
    p.add_argument("--seed", type=int, default=0, help="sensor noise seed (sim)")
    p.add_argument(
        "--scene",
        default=None,
        help="circle:X0,Y0,R | square:X0,Y0,HALF,ANGLE_DEG (sim; default circle:12,17,4)",
    )
    p.add_argument("--noise", type=float, default=0.1, help="sensor noise sd (sim; default 0.1)")
    p.add_argument(
        "--levels",
        default="1,0",
        metavar="DW,DB",
        help="readings on white and on black (sim; default 1,0)",
    )
    p.add_argument(
        "--psf",
        type=float,
        default=0.0,
        metavar="WIDTH",
        help="sensor footprint FWHM in cm (sim; default 0 = point sensor)",
    )
    p.add_argument(
        "--time-scale",
        type=float,
        default=0.0,
        help="wall seconds per simulated second of arm motion (sim; default 0)",
    )
    p.add_argument(
        "--arm-config",
        metavar="FILE.json",
        help="arm geometry as JSON (keys of protocol.kinematics.ArmGeometry)",
    )
    p.add_argument(
        "--field",
        default="0,20,0,30",
        metavar="X0,X1,Y0,Y1",
        help="field rectangle in cm (default 0,20,0,30)",
    )
    p.add_argument("--heartbeat", type=float, default=1.0, help="seconds between status messages")
    p.add_argument(
        "--cache",
        type=int,
        default=10000,
        help="samples kept by the data publishers for recovery (default 10000)",
    )
    p.add_argument("--log-level", default=os.environ.get("II_LOG", "INFO"))
    return p


def main(argv: list[str] | None = None) -> int:
    """Run the edge until SIGTERM/SIGINT; returns the exit code."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=args.log_level.upper(),
        stream=sys.stderr,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    try:
        instrument = validate_instrument(args.instrument)
        if not args.heartbeat > 0:
            raise ValueError(f"--heartbeat must be > 0 s, got {args.heartbeat}")
        if not args.time_scale >= 0:
            raise ValueError(f"--time-scale must be >= 0, got {args.time_scale}")
        dw, db = _floats(args.levels, 2, "--levels")
        fx0, fx1, fy0, fy1 = _floats(args.field, 4, "--field")
        shape = parse_shape(args.scene) if args.scene else DEFAULT_SHAPE
        scene = Scene(
            shape,
            d_white=dw,
            d_black=db,
            sigma=args.noise,
            psf_width=args.psf,
            field_x=(fx0, fx1),
            field_y=(fy0, fy1),
        )
        geometry = ArmGeometry()
        if args.arm_config:
            geometry = ArmGeometry.from_dict(json.loads(Path(args.arm_config).read_text()))
    except (ValueError, argparse.ArgumentTypeError, OSError) as exc:
        print(f"ii edge: {exc}", file=sys.stderr)
        return 2
    kin = Kinematics(geometry)
    journal_path = Path(args.journal or f"ii-edge-{instrument}.journal")

    # Imports that pull in zenoh and the drivers come after argument checking.
    import zenoh

    from edge.driver import Driver, DriverError
    from edge.journal import Journal, JournalError
    from edge.protolog import ProtocolLog, free_path
    from edge.server import EdgeServer

    try:
        journal = Journal(journal_path)
    except (JournalError, OSError) as exc:
        print(f"ii edge: cannot open journal {journal_path}: {exc}", file=sys.stderr)
        return 1
    protocol_log = None
    if not args.no_log:
        log_path = free_path(args.log or journal_path.with_name(journal_path.name + ".mcap"))
        try:
            protocol_log = ProtocolLog(log_path, instrument)
        except OSError as exc:
            print(f"ii edge: cannot open protocol log {log_path}: {exc}", file=sys.stderr)
            journal.close()
            return 1

    def close_logs() -> None:
        if protocol_log is not None:
            protocol_log.close()
        journal.close()

    driver: Driver
    try:
        if args.driver == "nxt":
            from edge.nxt_driver import NxtDriver

            driver = NxtDriver(kin)
        else:
            from edge.sim_driver import SimDriver

            driver = SimDriver(scene, seed=args.seed, kinematics=kin, time_scale=args.time_scale)
    except DriverError as exc:
        print(f"ii edge: {exc}", file=sys.stderr)
        close_logs()
        return 1

    try:
        cfg = config_from_options(zenoh_options(args))
        session = zenoh.open(cfg)
    except Exception as exc:  # zenoh.ZError, config errors
        print(f"ii edge: cannot open the zenoh session: {exc}", file=sys.stderr)
        close_logs()
        driver.close()
        return 1

    stop = stop_on_signals(log)

    server = EdgeServer(
        session,
        keys(instrument),
        driver,
        journal,
        kinematics=kin,
        field=((fx0, fx1), (fy0, fy1)),
        patches=[(p.x, p.y, p.radius) for p in scene.patches],
        sender=f"edge/{instrument}/{secrets.token_hex(4)}",
        heartbeat=args.heartbeat,
        cache_samples=args.cache,
        protocol_log=protocol_log,
    )
    try:
        server.start()
        where = "none" if protocol_log is None else protocol_log.path
        print(f"edge ready instrument={instrument} journal={journal_path} log={where}", flush=True)
        while not stop.wait(0.5):
            pass
    finally:
        server.close()
        driver.close()
        close_logs()
    return 0


if __name__ == "__main__":
    sys.exit(main())
