"""The common Zenoh command-line flags of every process (``ii router``, ``ii ground``,
``python -m edge``) and their conversion to a typed :class:`protocol.session.ZenohOptions`.

Only command-line modules import this one; libraries take a ``ZenohOptions``.  Times in
seconds.
"""

from __future__ import annotations

import argparse

from protocol.session import MODES, ZenohOptions


def add_zenoh_arguments(p: argparse.ArgumentParser, *, default_mode: str | None = None) -> None:
    """Add the common Zenoh flags (``--config``, ``--mode``, ``--connect``, ``--listen``,
    ``--connect-timeout``, ``--multicast-scouting``, ``--password-file``) to ``p``;
    ``default_mode`` is the mode used when neither ``--mode`` nor ``--config`` is given (see
    :func:`zenoh_options`)."""
    z = p.add_argument_group("zenoh")
    z.add_argument("--config", metavar="FILE.json5", help="Zenoh config file (Zenoh's format)")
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


def zenoh_options(args: argparse.Namespace) -> ZenohOptions:
    """The :class:`ZenohOptions` of the flags added by :func:`add_zenoh_arguments`: the mode is
    ``--mode``, else the config file's, else the parser's ``default_mode``."""
    mode = args.mode or (None if args.config else getattr(args, "_zenoh_default_mode", None))
    return ZenohOptions(
        config_file=args.config,
        mode=mode,
        connect=tuple(args.connect or ()),
        listen=tuple(args.listen or ()),
        multicast_scouting=bool(args.multicast_scouting),
        connect_timeout_s=args.connect_timeout,
        password_file=getattr(args, "password_file", None),
    )


__all__ = ["add_zenoh_arguments", "zenoh_options"]
