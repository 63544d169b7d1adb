"""The ``ii`` command line.

Each subcommand lives in the module that holds its job; this file only wires them together.
Only these command-line modules see ``argparse``: each turns its ``Namespace`` into typed
configs once and calls the libraries with them.
A module listed in ``SUBCOMMANDS`` provides ``add_parser(subparsers)``, which registers its
parser and sets ``func`` (a callable taking the parsed ``argparse.Namespace`` and returning an
exit code).  Subcommands that belong to the edge side (``ii edge``, ``ii journal``) run the
``edge`` package as its own process (``python -m edge [journal] ...``), so that ``ground``
never imports ``edge``.
"""

from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys

from protocol.cli import Parser, add_version_argument

SUBCOMMANDS: list[str] = [
    "ground.cli.mission",
    "ground.cli.bench",
    "ground.cli.log",
    "sim.link.cli",
    "ground.cli.router",
    "ground.cli.runtime",
    "ground.cli.fleet",
]


def _add_edge(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "edge",
        help="run the edge process beside the arm (same as `python -m edge`)",
        add_help=False,
    )
    p.set_defaults(func=None, exec_module="edge")
    p = subparsers.add_parser(
        "journal",
        help="check, dump or salvage an edge journal (same as `python -m edge journal`)",
        add_help=False,
    )
    p.set_defaults(func=None, exec_module="edge")


EDGE_COMMANDS: dict[str, tuple[str, ...]] = {"edge": (), "journal": ("journal",)}
"""``ii`` subcommand -> leading arguments of ``python -m edge`` that it runs."""


def build_parser() -> argparse.ArgumentParser:
    """Return the top-level ``ii`` parser with every subcommand registered (usage errors are
    one line: :class:`protocol.cli.Parser`)."""
    parser = Parser(
        prog="ii",
        description=(
            "Intelligent Instrument: locate and characterize a white shape on a black field "
            "with as few light readings as possible. Lengths are in cm, angles in degrees, "
            "times in seconds."
        ),
    )
    add_version_argument(parser)
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in SUBCOMMANDS:
        importlib.import_module(name).add_parser(sub)
    _add_edge(sub)
    return parser


def _innermost(parser: argparse.ArgumentParser,
               args: argparse.Namespace) -> argparse.ArgumentParser:
    """The (sub)parser of the subcommand ``args`` selected (``ii log info``'s for ``log info``)."""
    while True:
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        if not subs:
            return parser
        name = getattr(args, subs[0].dest, None)
        if name not in subs[0].choices:
            return parser
        parser = subs[0].choices[name]


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``ii`` console script; returns the process exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in EDGE_COMMANDS:
        lead = EDGE_COMMANDS[argv[0]]
        os.execv(sys.executable, [sys.executable, "-m", "edge", *lead, *argv[1:]])
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if extra:  # said by the subcommand that was given them, not by `ii`
        _innermost(parser, args).error(f"unrecognized arguments: {' '.join(extra)}")
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 2
    try:
        code = int(args.func(args) or 0)
        sys.stdout.flush()
    except BrokenPipeError:
        # the reader went away (`ii log info --json | head`): end quietly, as `cat` does
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 128 + signal.SIGPIPE
    return code


if __name__ == "__main__":
    sys.exit(main())
