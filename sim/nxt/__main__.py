"""``python -m sim.nxt``: run the NXT brick emulator (see :mod:`sim.nxt.server`).

Example: an emulated brick over the default scene, motors ten times faster than real time::

    python -m sim.nxt --port 2727 --scene circle:12,17,4 --seed 7 --speed 10

then ``ii edge --driver nxt --nxt-server 127.0.0.1:2727`` (or any nxt-python program with
``nxt.locator.find(server_host="127.0.0.1", server_port=2727)``).  Prints one line
``nxt emulator ready port=P control=C white=X,Y black=X,Y`` (the control port and the
reference patches, cm) once serving; SIGTERM or SIGINT stop it (exit code 0).
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
from pathlib import Path

from protocol.kinematics import load_arm_config
from sim.nxt.server import Emulator
from sim.nxt.world import DEFAULT_AMBIENT, DEFAULT_NOISE_RAW, REFERENCE_PATCHES, LightModel, World
from sim.scene import DEFAULT_SHAPE, Scene, parse_shape


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m sim.nxt",
        description="LEGO NXT brick emulator for nxt-python's socket backend (lengths cm, "
                    "angles degrees, times s).")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=2727, help="brick port (0: a free one)")
    p.add_argument("--control-port", type=int, default=0,
                   help="control port for fault injection (0: a free one; -1: none)")
    p.add_argument("--scene", default=None, help="circle:X0,Y0,R | square:X0,Y0,HALF,ANGLE_DEG")
    p.add_argument("--psf", type=float, default=0.0, metavar="WIDTH",
                   help="light sensor footprint FWHM at the reading height, cm (default 0)")
    p.add_argument("--seed", type=int, default=0, help="sensor noise seed")
    noise = p.add_mutually_exclusive_group()
    noise.add_argument("--noise", type=float, default=None, metavar="SIGMA",
                       help="noise sd in white-black contrasts (a mission's reading units)")
    noise.add_argument("--noise-raw", type=float, default=DEFAULT_NOISE_RAW, metavar="COUNTS",
                       help=f"noise sd in raw ADC counts (default {DEFAULT_NOISE_RAW:g})")
    p.add_argument("--ambient", type=float, default=DEFAULT_AMBIENT,
                   help=f"ambient light, 0 dark .. 1 bright (default {DEFAULT_AMBIENT:g})")
    p.add_argument("--battery", type=float, default=8200.0, metavar="MV",
                   help="battery voltage, mV (default 8200)")
    p.add_argument("--arm-config", metavar="FILE.json",
                   help="arm geometry and reference patches (protocol.kinematics)")
    p.add_argument("--speed", type=float, default=1.0,
                   help="simulated seconds per wall second for the motors (default 1)")
    p.add_argument("--connection", choices=("usb", "bluetooth"), default="usb",
                   help="link type the relay reports (default usb)")
    p.add_argument("--name", default="NXT", help="brick name (default NXT)")
    p.add_argument("--log-level", default="WARNING")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        shape = parse_shape(args.scene) if args.scene else DEFAULT_SHAPE
        scene = Scene(shape, psf_width=args.psf)
        arm = load_arm_config(Path(args.arm_config)) if args.arm_config else None
        refs = dict(REFERENCE_PATCHES)
        if arm is not None and arm.references:
            refs = dict(arm.references)
        light = LightModel(ambient=args.ambient, noise_raw=args.noise_raw,
                           noise_levels=args.noise)
        world = World(geometry=arm.geometry if arm else World().geometry, scene=scene,
                      light=light, references=refs, seed=args.seed, battery_mv=args.battery)
        emulator = Emulator(world, host=args.host, port=args.port,
                            control_port=None if args.control_port < 0 else args.control_port,
                            speed=args.speed, connection_type=args.connection, name=args.name)
    except (ValueError, OSError, json.JSONDecodeError) as exc:
        print(f"sim.nxt: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    with emulator:
        where = " ".join(f"{k}={v[0]:g},{v[1]:g}" for k, v in refs.items())
        print(f"nxt emulator ready port={emulator.port} control={emulator.control_port} "
              f"{where}", flush=True)
        while not stop.wait(0.5):
            pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
