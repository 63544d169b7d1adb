"""One Zenoh ``Config`` builder for every process (router, edge, ground).

Start from a Zenoh config file (``--config FILE.json5``, Zenoh's own format, e.g. the TLS/ACL
configs under ``deploy/zenoh``) or from Zenoh's defaults, then apply the common overrides:

* ``mode``: ``peer``, ``client`` or ``router``;
* ``connect`` / ``listen``: endpoints such as ``tcp/127.0.0.1:7447``;
* multicast scouting: **off** unless asked for -- on a shared host (CI, loopback tests) it would
  pair unrelated sessions with each other;
* ``connect_timeout`` (seconds, -1 = forever) sets ``connect/timeout_ms``.  zenoh-python 1.10: a
  *client* whose router is down fails at open unless this says to wait; a *peer* opens anyway
  and keeps retrying its connect endpoints.

The options come as a typed :class:`ZenohOptions` (:func:`config_from_options`); their
command-line flags are in :mod:`protocol.cli`.  This module imports zenoh but neither ``edge``
nor ``ground`` (nor ``sim``).
"""

from __future__ import annotations

import json
import logging
import os
import re
import signal
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

MODES = ("peer", "client", "router")


def _endpoints(values: Sequence[str] | str | None, what: str) -> list[str]:
    """Split comma-separated / repeated endpoint arguments; ValueError naming ``what``."""
    if values is None:
        return []
    if isinstance(values, str):
        values = [values]
    out: list[str] = []
    for v in values:
        for e in str(v).split(","):
            e = e.strip()
            if not e:
                continue
            if "/" not in e:
                raise ValueError(
                    f"{what}: endpoint {e!r} is not of the form PROTO/ADDRESS "
                    "(e.g. tcp/127.0.0.1:7447)"
                )
            out.append(e)
    return out


def zenoh_config(
    config_file: str | None = None,
    *,
    mode: str | None = None,
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    multicast_scouting: bool = False,
    connect_timeout: float | None = None,
    extra: dict[str, Any] | None = None,
) -> zenoh.Config:
    """Build a Zenoh config: ``config_file`` (JSON5, Zenoh's format) then the overrides.

    ``connect``/``listen``: endpoints such as ``tcp/127.0.0.1:7447`` (``listen`` replaces the
    file's listen endpoints, ``connect`` its connect endpoints).  Multicast scouting is off
    unless ``multicast_scouting``.  ``connect_timeout`` (s, -1 = wait forever) sets
    ``connect/timeout_ms``.  ``extra``: further ``{json5 path: value}`` overrides.
    Raises ``ValueError`` naming a bad option (unknown mode, malformed endpoint).
    """
    if mode is not None and mode not in MODES:
        raise ValueError(f"mode: {mode!r} is not one of {', '.join(MODES)}")
    connect = _endpoints(connect, "connect")
    listen = _endpoints(listen, "listen")
    if config_file:
        check_not_template(config_file)
    cfg = zenoh.Config.from_file(str(config_file)) if config_file else zenoh.Config()
    if mode:
        cfg.insert_json5("mode", json.dumps(mode))
    if connect:
        cfg.insert_json5("connect/endpoints", json.dumps(connect))
    if listen:
        cfg.insert_json5("listen/endpoints", json.dumps(listen))
    if not multicast_scouting:
        cfg.insert_json5("scouting/multicast/enabled", "false")
    if connect_timeout is not None:
        ms = -1 if connect_timeout < 0 else int(connect_timeout * 1000)
        cfg.insert_json5("connect/timeout_ms", json.dumps(ms))
    for path, value in (extra or {}).items():
        cfg.insert_json5(path, json.dumps(value))
    return cfg


_PLACEHOLDER = re.compile(r"@[A-Z][A-Z0-9_]*@")
_COMMENT = re.compile(r"(^|\s)//.*$", re.MULTILINE)


def check_not_template(config_file: str | os.PathLike) -> None:
    """Refuse a Zenoh config template (``deploy/zenoh/*.json5``: placeholders such as
    ``@LISTEN@`` or ``@PASSWORD@`` outside comments), with a ValueError naming
    ``deploy/render_config.py``: loaded as it is, it fails with a Zenoh parse error, or worse,
    runs with the placeholder as a password.  An unreadable file is left to Zenoh to report."""
    try:
        text = Path(config_file).read_text(errors="replace")
    except OSError:
        return
    found = sorted(set(_PLACEHOLDER.findall(_COMMENT.sub("", text))))
    if found:
        raise ValueError(f"config: {config_file} is a template (placeholders "
                         f"{', '.join(found)}); render it first with deploy/render_config.py "
                         f"(see deploy/README.md)")


@dataclass(frozen=True)
class ZenohOptions:
    """The common Zenoh options of a process (what ``--config``, ``--mode``, ``--connect``,
    ``--listen``, ``--connect-timeout`` and ``--multicast-scouting`` say).

    config_file: Zenoh config file (JSON5, Zenoh's format), or None for Zenoh's defaults.
    mode: ``peer``, ``client`` or ``router``; None keeps the file's (or Zenoh's default).
    connect, listen: endpoints such as ``tcp/127.0.0.1:7447`` (an item may hold several,
        comma-separated).
    multicast_scouting: enable multicast scouting (off by default).
    connect_timeout_s: seconds a client waits at open for its router (-1 = forever; None: the
        file's or Zenoh's default).
    """

    config_file: str | None = None
    mode: str | None = None
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    multicast_scouting: bool = False
    connect_timeout_s: float | None = None


def config_from_options(options: ZenohOptions) -> zenoh.Config:
    """The Zenoh config of ``options`` (ValueError naming a bad option; zenoh errors from a bad
    config file).

    Also turns on Zenoh's own log (to stdout) when ``RUST_LOG`` is set, e.g. ``RUST_LOG=info``,
    so a service's journal shows why a link was refused."""
    zenoh.try_init_log_from_env()
    return zenoh_config(
        options.config_file,
        mode=options.mode,
        connect=options.connect,
        listen=options.listen,
        multicast_scouting=options.multicast_scouting,
        connect_timeout=options.connect_timeout_s,
    )


def stop_on_signals(log: logging.Logger) -> threading.Event:
    """An event set on SIGTERM or SIGINT (each logged on ``log``): a serving process waits on it
    and shuts down cleanly instead of dying mid-write.  Call from the main thread."""
    stop = threading.Event()

    def on_signal(signum: int, _frame: object) -> None:
        log.info("signal %d: shutting down", signum)
        stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    return stop


_RUST_SOURCE = re.compile(r"\s*\bat \S+\.rs:\d+\.?")


def zenoh_error_text(exc: BaseException | str) -> str:
    """A Zenoh error as one line for a person: without the Rust source locations
    (``at /root/.cargo/git/checkouts/.../tcp.rs:61.``) and the brackets around nested causes
    that zenoh-python puts in its messages."""
    text = _RUST_SOURCE.sub("", str(exc))
    text = text.replace("[", "").replace("]", "")
    return " ".join(text.split()).rstrip(".")


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free on ``host`` a moment ago (bind to port 0, read, close)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


__all__ = ["MODES", "ZenohOptions", "check_not_template", "config_from_options", "free_port",
           "stop_on_signals", "zenoh_config", "zenoh_error_text"]
