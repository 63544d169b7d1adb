"""The common Zenoh command-line flags of every process (``ii router``, ``ii ground``,
``python -m edge``) and their conversion to a typed :class:`protocol.session.ZenohOptions`;
the argument parser whose errors are one line (:class:`Parser`) and ``--version``
(:func:`add_version_argument`), shared by the ground's and the edge's command lines.

Only command-line modules import this one; libraries take a ``ZenohOptions``.  Times in
seconds.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import os
from collections.abc import Mapping
from typing import NoReturn

from protocol.session import MODES, ZenohOptions

DIST = "intelligent-instrument"
CONFIG_ENV = "ZENOH_CONFIG"
"""The environment variable naming a Zenoh config file (zenohd's and the Zenoh examples')."""


class Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose usage errors are one line, ``<prog>: <what was wrong>
    (see <prog> --help)``, exit code 2: no usage block to scroll past."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: {message} (see `{self.prog} --help`)\n")


def version() -> str:
    """This package's installed version (``unknown`` when not installed)."""
    try:
        return importlib.metadata.version(DIST)
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def add_version_argument(p: argparse.ArgumentParser) -> None:
    """``--version``: print ``<prog> (intelligent-instrument) <version>`` and exit 0."""
    p.add_argument("--version", action="version", version=f"%(prog)s ({DIST}) {version()}")


def add_zenoh_arguments(p: argparse.ArgumentParser, *, default_mode: str | None = None) -> None:
    """Add the common Zenoh flags (``--config``, ``--mode``, ``--connect``, ``--listen``,
    ``--connect-timeout``, ``--multicast-scouting``, ``--password-file``) to ``p``;
    ``default_mode`` is the mode used when neither ``--mode`` nor ``--config`` is given (see
    :func:`zenoh_options`)."""
    z = p.add_argument_group("zenoh")
    z.add_argument("--config", metavar="FILE.json5",
                   help=f"Zenoh config file (Zenoh's format; default: the file named by "
                        f"${CONFIG_ENV}, as zenohd reads it)")
    z.add_argument(
        "--mode",
        choices=MODES,
        default=None,
        help=f"zenoh mode (default: the config file's, else {default_mode or 'zenoh default'})",
    )
    z.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        help="endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable, or comma-separated)",
    )
    z.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help="endpoint to listen on (repeatable, or comma-separated)",
    )
    z.add_argument(
        "--connect-timeout",
        type=float,
        default=None,
        metavar="S",
        help="seconds a client waits at open for its router (-1 = forever)",
    )
    z.add_argument(
        "--multicast-scouting",
        action="store_true",
        help="enable multicast scouting (off by default)",
    )
    z.add_argument(
        "--password-file",
        metavar="FILE",
        default=None,
        help="file holding the password of the config's zenoh user (keeps it out of config "
             "files and logs; under systemd: a LoadCredential= credential, %%d/NAME)",
    )
    p.set_defaults(_zenoh_default_mode=default_mode)


def zenoh_options(args: argparse.Namespace,
                  environ: Mapping[str, str] | None = None) -> ZenohOptions:
    """The :class:`ZenohOptions` of the flags added by :func:`add_zenoh_arguments`: the config
    file is ``--config``, else the one ``$ZENOH_CONFIG`` names (Zenoh's own convention; an
    empty value is none); the mode is ``--mode``, else the config file's, else the parser's
    ``default_mode``.  ``environ``: the environment (default ``os.environ``)."""
    env = os.environ if environ is None else environ
    config = args.config or env.get(CONFIG_ENV) or None
    mode = args.mode or (None if config else getattr(args, "_zenoh_default_mode", None))
    return ZenohOptions(
        config_file=config,
        mode=mode,
        connect=tuple(args.connect or ()),
        listen=tuple(args.listen or ()),
        multicast_scouting=bool(args.multicast_scouting),
        connect_timeout_s=args.connect_timeout,
        password_file=getattr(args, "password_file", None),
    )


__all__ = ["CONFIG_ENV", "Parser", "add_version_argument", "add_zenoh_arguments", "version",
           "zenoh_options"]
