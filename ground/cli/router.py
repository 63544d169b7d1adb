"""``ii router`` (also ``python -m ground.cli.router``): run a Zenoh router in this process
(:func:`ground.remote.router.run_router`)."""

from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence

from ground.remote.router import RouterConfig, run_router
from protocol.cli import Parser, add_zenoh_arguments, zenoh_options


def add_router_arguments(p: argparse.ArgumentParser) -> None:
    """Flags of ``ii router`` (the common Zenoh flags; mode defaults to router)."""
    add_zenoh_arguments(p, default_mode="router")
    p.add_argument("--log-level", default="WARNING", help="Python log level (default WARNING)")


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register ``ii router``."""
    p = subparsers.add_parser(
        "router", help="run a Zenoh router (mesh routers with --connect: a router per site)",
        description="Run a Zenoh router in this process (mode router; default listen "
                    "tcp/127.0.0.1:7447). Prints 'router ready ...' once serving; SIGTERM or "
                    "SIGINT stop it cleanly.")
    add_router_arguments(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """``ii router``: run until SIGTERM/SIGINT; returns the exit code."""
    logging.basicConfig(level=str(args.log_level).upper(), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    return run_router(RouterConfig(zenoh=zenoh_options(args)))


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m ground.cli.router``: same as ``ii router``."""
    p = Parser(prog="ii router", description="Run a Zenoh router.")
    add_router_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
