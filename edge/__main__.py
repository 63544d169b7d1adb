"""``python -m edge`` (also ``ii edge``): run the edge process beside one arm.

Example, a simulated arm serving instrument ``bench`` through a router on loopback::

    python -m edge --instrument bench --connect tcp/127.0.0.1:7447 \\
        --journal /var/lib/ii/bench.journal --scene circle:12,17,4 --noise 0.1 --seed 7

The real LEGO NXT arm: ``--driver nxt`` finds the brick by nxt-python's usual configuration
(USB, Bluetooth, ``~/.nxt-python.conf``) or, with ``--nxt-server HOST:PORT``, through its socket
backend (``nxt-server``, or the emulator ``python -m sim.nxt``).  ``ii edge --driver nxt
calibrate`` measures the light sensor on white and black -- over the reference patches of
``--arm-config`` (or ``--reference-white/--reference-black``), else by asking the operator to
place them -- prints the levels and noise and writes them to ``--driver-config`` (default
``ii-edge-<instrument>.nxt.json``), which ``ii edge --driver nxt`` then reads.

Prints one line ``edge ready instrument=<name> journal=<path> log=<path>`` on stdout once
serving; logs go to stderr.  SIGTERM or SIGINT shut it down cleanly (exit code 0), finishing the
MCAP protocol log (``--log``, default ``<journal>.mcap``; an existing file is never overwritten,
the next free ``<journal>.<n>.mcap`` is used instead; ``--no-log`` for none).

Before serving, the journal is checked against the protocol logs at that path
(:mod:`edge.recovery`): answers it lost are journaled again from them, and a missing, empty or
replaced journal beside logs of answers is refused unless ``--new-journal`` is given.
``python -m edge journal check|dump|salvage PATH`` inspects a journal (:mod:`edge.journal_cli`).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import secrets
import sys
import time
from pathlib import Path
from typing import Any

from edge.lease import LEASE_S
from protocol.cli import Parser, add_version_argument, add_zenoh_arguments, zenoh_options
from protocol.keys import DEFAULT_INSTRUMENT, keys, validate_instrument
from protocol.kinematics import ArmConfig, Kinematics, load_arm_config
from protocol.messages import VALUE_RANGE
from protocol.session import (
    MAX_SESSIONS,
    config_from_options,
    stop_on_signals,
    zenoh_error_text,
)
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


def _nxt_options(args: argparse.Namespace, path: Path,
                 levels: tuple[float, float]) -> tuple[Any, Any]:
    """The NXT driver's settings (options over the driver config file) and calibration."""
    from edge.nxt_driver import LightCalibration, NxtSettings

    stored: dict[str, Any] = {}
    if path.exists():
        try:
            stored = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise ValueError(f"{path}: not valid JSON ({exc})") from None
        if not isinstance(stored, dict):
            raise ValueError(f"{path}: expected a JSON object")
    server = None
    if args.nxt_server:
        host, sep, port = args.nxt_server.rpartition(":")
        if not sep or not host or not port.isdigit():
            raise ValueError(f"--nxt-server: expected HOST:PORT, got {args.nxt_server!r}")
        server = (host, int(port))
    kw: dict[str, Any] = {k: stored[k] for k in ("power", "ports", "sensor_port",
                                                 "min_battery_mv", "stall_s",
                                                 "telegram_timeout_s") if k in stored}
    if "ports" in kw:
        kw["ports"] = tuple(kw["ports"])
    if args.nxt_power is not None:
        kw["power"] = args.nxt_power
    settings = NxtSettings(server=server, brick_name=args.nxt_name, bt_host=args.nxt_host,
                           levels=levels, **kw)
    cal = stored.get("calibration")
    calibration = LightCalibration.from_dict(cal) if cal else None
    return settings, calibration


def _calibrate(kin: Kinematics, settings: Any, references: dict[str, tuple[float, ...]],
               path: Path, samples: int) -> int:
    """``ii edge --driver nxt calibrate``: measure, report, write the driver config."""
    from edge.driver import DriverError
    from edge.nxt_driver import NxtDriver, calibrate

    def ask(message: str) -> None:
        print(message, flush=True)
        sys.stdin.readline()

    refs = {k: (float(v[0]), float(v[1])) for k, v in references.items()}
    try:
        driver = NxtDriver(kin, settings=settings)
    except DriverError as exc:
        print(f"ii edge: {exc}", file=sys.stderr)
        return 1
    try:
        where = ", ".join(f"{k} at ({x:g}, {y:g}) cm" for k, (x, y) in refs.items())
        print(f"calibrating over {where}" if refs else "calibrating by hand", flush=True)
        cal = calibrate(driver, references=refs or None, samples=samples, ask=ask)
    except (DriverError, ValueError) as exc:
        print(f"ii edge: calibration failed: {exc}", file=sys.stderr)
        return 1
    finally:
        driver.close()
    stored: dict[str, Any] = {}
    if path.exists():
        try:
            stored = json.loads(path.read_text())
        except json.JSONDecodeError:
            stored = {}
    stored["calibration"] = cal.to_dict()
    stored["calibrated_at"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(stored, indent=2) + "\n")
    os.replace(tmp, path)
    print(f"white: light {cal.white:.1f} +- {cal.white_sd:.2f} (raw ADC {cal.white_raw:.1f} "
          f"+- {cal.white_raw_sd:.2f})")
    print(f"black: light {cal.black:.1f} +- {cal.black_sd:.2f} (raw ADC {cal.black_raw:.1f} "
          f"+- {cal.black_raw_sd:.2f})")
    print(f"contrast {cal.contrast:.1f}; noise {cal.noise():.4f} of the contrast "
          f"(n = {cal.n} each)")
    print(f"calibration written to {path}", flush=True)
    return 0


def build_parser() -> argparse.ArgumentParser:
    """The ``python -m edge`` argument parser."""
    p = Parser(
        prog="ii edge",
        description="Edge process: executes measure requests on one arm, served over Zenoh. "
        "Lengths in cm, angles in degrees, times in seconds.",
    )
    add_version_argument(p)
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
        "action",
        nargs="?",
        choices=("serve", "calibrate"),
        default="serve",
        help="serve (default): run the edge; calibrate: measure the light sensor on white and "
        "black and write the levels to --driver-config (--driver nxt)",
    )
    p.add_argument(
        "--new-journal",
        action="store_true",
        help="start a new journal (missing, empty or header-only) even though protocol logs "
        "beside it hold answers published under an earlier journal",
    )
    p.add_argument(
        "--driver",
        choices=("sim", "nxt"),
        default="sim",
        help="sim (default) or nxt (needs nxt-python and a brick)",
    )
    g = p.add_argument_group("LEGO NXT (--driver nxt)")
    g.add_argument(
        "--nxt-server",
        metavar="HOST:PORT",
        help="reach the brick through nxt-python's socket backend (nxt-server or the emulator "
        "python -m sim.nxt); default: nxt-python's usual search (USB, Bluetooth, config file)",
    )
    g.add_argument("--nxt-name", metavar="NAME", help="brick name to look for (e.g. NXT)")
    g.add_argument("--nxt-host", metavar="ADDRESS", help="brick Bluetooth address to look for")
    g.add_argument(
        "--driver-config",
        metavar="FILE.json",
        help="the NXT driver's settings and light calibration (default "
        "ii-edge-<instrument>.nxt.json; written by calibrate)",
    )
    g.add_argument("--nxt-power", type=int, default=None, metavar="P",
                   help="top motor power of moves, 1-100 (default 60: about 600 deg/s)")
    g.add_argument("--samples", type=int, default=30,
                   help="readings on each of white and black (calibrate; default 30)")
    g.add_argument("--reference-white", metavar="X,Y",
                   help="white reference patch, cm (calibrate; default: from --arm-config)")
    g.add_argument("--reference-black", metavar="X,Y",
                   help="black reference patch, cm (calibrate; default: from --arm-config)")
    p.add_argument("--seed", type=int, default=0, help="sensor noise seed (sim)")
    p.add_argument(
        "--scene",
        default=None,
        help="circle:X0,Y0,R | square:X0,Y0,HALF,ANGLE_DEG (sim; default circle:12,17,4, "
        "a fixed scene: the edge knows no prior; `ii mission` draws its scene from the prior "
        "with --seed and hands it over with --scene)",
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
        help="arm geometry, limits and reference patches as JSON (protocol.kinematics."
        "load_arm_config; example deploy/nxt-arm.json)",
    )
    p.add_argument(
        "--field",
        default="0,20,0,30",
        metavar="X0,X1,Y0,Y1",
        help="field rectangle in cm (default 0,20,0,30)",
    )
    p.add_argument("--heartbeat", type=float, default=1.0, help="seconds between status messages")
    p.add_argument(
        "--lease",
        type=float,
        default=LEASE_S,
        metavar="S",
        help=f"lease time: a ground's lease on this instrument expires this many seconds after "
        f"its last command or renewal (default {LEASE_S:g}; 0: no lease, every ground may "
        f"command; see edge/lease.py)",
    )
    p.add_argument(
        "--cache",
        type=int,
        default=10000,
        help="samples kept by the data publishers for recovery (default 10000)",
    )
    p.add_argument(
        "--sessions",
        type=int,
        default=1,
        metavar="N",
        help=f"Zenoh sessions to serve on, each its own connection to the router (1-"
        f"{MAX_SESSIONS}, default 1): readings and rejections go out on each (statuses on the "
        "first), commands are taken from any (copies dropped); over a lossy link a message "
        "then stalls only while every connection stalls on it. The ground must accept them: "
        "ii ground --edge-sessions N",
    )
    p.add_argument(
        "--sporadic-heartbeat",
        action="store_true",
        help="the data publishers' sequence-number heartbeat (every 0.5 s, for the ground's "
        "last-sample recovery) goes out only when a reading or rejection was published since "
        "the last one, not always: over a lossy link fewer segments stall each TCP stream",
    )
    p.add_argument("--log-level", default=os.environ.get("II_LOG", "INFO"))
    return p


def build_journal_parser() -> argparse.ArgumentParser:
    """The ``python -m edge journal`` (``ii journal``) argument parser."""
    p = argparse.ArgumentParser(
        prog="ii journal",
        description="Inspect an edge journal: verify it, print it as JSON, or copy its valid "
        "records into a new file. Never changes the journal.",
    )
    sub = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    check = sub.add_parser("check", help="verify every record; exit 1 if the edge would refuse it")
    check.add_argument("path", type=Path, help="journal file")
    dump = sub.add_parser("dump", help="print every valid record as a JSON line")
    dump.add_argument("path", type=Path, help="journal file")
    salvage = sub.add_parser("salvage", help="copy every valid record into a NEW file")
    salvage.add_argument("path", type=Path, help="journal file")
    salvage.add_argument(
        "--output", "-o", type=Path, metavar="NEW",
        help="file to create (default PATH.salvaged; must not exist)",
    )
    return p


def journal_main(argv: list[str]) -> int:
    """``python -m edge journal check|dump|salvage PATH``; returns the exit code (see
    :mod:`edge.journal_cli`)."""
    from edge import journal_cli

    args = build_journal_parser().parse_args(argv)
    if args.action == "check":
        return journal_cli.check(args.path)
    if args.action == "dump":
        return journal_cli.dump(args.path)
    return journal_cli.salvage(args.path, args.output)


def main(argv: list[str] | None = None) -> int:
    """Run the edge until SIGTERM/SIGINT (or ``journal ...``: see :mod:`edge.journal_cli`);
    returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "journal":
        return journal_main(argv[1:])
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=args.log_level.upper(),
        stream=sys.stderr,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    if args.log_level.upper() != "DEBUG":
        # nxt-python logs a traceback for each backend that finds no brick; the driver says
        # it in one line
        logging.getLogger("nxt").setLevel(logging.CRITICAL)
    try:
        instrument = validate_instrument(args.instrument)
        if not args.heartbeat > 0:
            raise ValueError(f"--heartbeat must be > 0 s, got {args.heartbeat}")
        if not 0 <= args.lease <= 86400:
            raise ValueError(f"--lease must be within [0, 86400] s, got {args.lease}")
        if not args.time_scale >= 0:
            raise ValueError(f"--time-scale must be >= 0, got {args.time_scale}")
        if not 1 <= args.sessions <= MAX_SESSIONS:
            raise ValueError(f"--sessions must be within [1, {MAX_SESSIONS}], got "
                             f"{args.sessions}")
        if args.sessions > 1 and args.listen:
            raise ValueError("--sessions: several sessions cannot all listen on --listen's "
                             "endpoints; connect them to a router (--connect)")
        dw, db = _floats(args.levels, 2, "--levels")
        lo, hi = VALUE_RANGE
        if not (lo <= dw <= hi and lo <= db <= hi):
            raise ValueError(f"--levels: readings must lie within [{lo:g}, {hi:g}] sensor units")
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
        arm = load_arm_config(args.arm_config) if args.arm_config else ArmConfig()
        references = dict(arm.references)
        for name, text in (("white", args.reference_white), ("black", args.reference_black)):
            if text:
                references[name] = _floats(text, 2, f"--reference-{name}")
        driver_config = Path(args.driver_config or f"ii-edge-{instrument}.nxt.json")
        nxt_settings = None
        calibration = None
        if args.driver == "nxt":
            nxt_settings, calibration = _nxt_options(args, driver_config, (dw, db))
            if args.action == "serve" and calibration is None:
                raise ValueError(f"no light calibration in {driver_config}: run "
                                 "`ii edge --driver nxt calibrate` first (same options)")
        elif args.action == "calibrate":
            raise ValueError("calibrate needs --driver nxt")
        try:  # before the journal is made
            cfg = config_from_options(zenoh_options(args))
        except Exception as exc:  # zenoh.ZError from a bad config file
            raise ValueError(zenoh_error_text(exc)) from None
    except (ValueError, argparse.ArgumentTypeError, OSError) as exc:
        print(f"ii edge: {exc}", file=sys.stderr)
        return 2
    kin = Kinematics(arm.geometry)
    if args.action == "calibrate":
        return _calibrate(kin, nxt_settings, references, driver_config, args.samples)
    journal_path = Path(args.journal or f"ii-edge-{instrument}.journal")

    # Imports that pull in zenoh and the drivers come after argument checking.
    import zenoh

    sessions: list[Any] = []
    try:  # before the journal and the log are made: a failed start leaves neither behind
        for _ in range(args.sessions):
            sessions.append(zenoh.open(cfg))
    except Exception as exc:  # zenoh.ZError, config errors
        for s in sessions:
            s.close()
        print(f"ii edge: {_session_option(args, exc)}cannot open the zenoh session: "
              f"{zenoh_error_text(exc)}", file=sys.stderr)
        return 1
    try:
        return _serve(args, sessions, instrument=instrument, journal_path=journal_path,
                      scene=scene, kin=kin, nxt_settings=nxt_settings, calibration=calibration,
                      field=((fx0, fx1), (fy0, fy1)))
    finally:
        for s in sessions:
            s.close()


def _session_option(args: argparse.Namespace, exc: BaseException) -> str:
    """``--listen: `` or ``--connect: `` when the Zenoh session failed on that option's
    endpoint (a port in use, a router that does not answer), else nothing."""
    text = str(exc)
    if args.listen and "listener" in text:
        return "--listen: "
    if args.connect and ("connect" in text.lower() or "scout" in text.lower()):
        return "--connect: "
    return ""


def _serve(args: argparse.Namespace, sessions: list[Any], *, instrument: str, journal_path: Path,
           scene: Scene, kin: Kinematics, nxt_settings: Any, calibration: Any,
           field: tuple[tuple[float, float], tuple[float, float]]) -> int:
    """Open the journal (recovered from the protocol logs), the protocol log and the driver,
    then serve on the open Zenoh ``sessions`` (the first one holds the queryables and the
    liveliness token) until SIGTERM/SIGINT; exit code.  ``field``: the
    reachable field ((x0, x1), (y0, y1)) in cm."""
    from edge.driver import Driver, DriverError
    from edge.journal import JournalCorruptError, JournalError
    from edge.protolog import ProtocolLog, free_path, protocol_log_paths
    from edge.recovery import open_journal
    from edge.server import EdgeServer

    log_base = Path(args.log or journal_path.with_name(journal_path.name + ".mcap"))
    try:
        journal, recovery = open_journal(
            journal_path,
            instrument=instrument,
            logs=protocol_log_paths(log_base),
            new_journal=args.new_journal,
        )
    except JournalCorruptError as exc:
        print(f"ii edge: {exc}; inspect it with `ii journal check`, copy its valid records out "
              f"with `ii journal salvage`, or move it away and start with --new-journal",
              file=sys.stderr)
        return 1
    except JournalError as exc:  # refused, or not writable: the message names the journal
        print(f"ii edge: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:
        print(f"ii edge: cannot open journal {journal_path}: {exc}", file=sys.stderr)
        return 1
    for note in recovery.notes:
        log.info("%s", note)
    if recovery.recovered:
        log.warning("recovered %d answer(s) the journal had lost from the protocol log",
                    len(recovery.recovered))
    protocol_log = None
    if not args.no_log:
        log_path = free_path(log_base)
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

            driver = NxtDriver(kin, settings=nxt_settings, calibration=calibration)
        else:
            from edge.sim_driver import SimDriver

            driver = SimDriver(scene, seed=args.seed, kinematics=kin, time_scale=args.time_scale)
    except DriverError as exc:
        print(f"ii edge: {exc}", file=sys.stderr)
        close_logs()
        return 1

    stop = stop_on_signals(log)

    server = EdgeServer(
        sessions[0],
        keys(instrument),
        driver,
        journal,
        kinematics=kin,
        field=field,
        patches=[(p.x, p.y, p.radius) for p in scene.patches],
        sender=f"edge/{instrument}/{secrets.token_hex(4)}",
        heartbeat=args.heartbeat,
        cache_samples=args.cache,
        protocol_log=protocol_log,
        lease_s=args.lease or None,
        extra_sessions=sessions[1:],
        sporadic_heartbeat=args.sporadic_heartbeat,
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
