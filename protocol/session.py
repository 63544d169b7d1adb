"""One Zenoh ``Config`` builder for every process (router, edge, ground).

Start from a Zenoh config file (``--config FILE.json5``, Zenoh's own format, e.g. the TLS/ACL
configs under ``deploy/zenoh``) or from Zenoh's defaults, then apply the common overrides:

* ``mode``: ``peer``, ``client`` or ``router``;
* ``connect`` / ``listen``: endpoints such as ``tcp/127.0.0.1:7447``;
* multicast scouting: **off** unless asked for -- on a shared host (CI, loopback tests) it would
  pair unrelated sessions with each other;
* ``connect_timeout`` (seconds, -1 = forever) sets ``connect/timeout_ms``.  zenoh-python 1.10: a
  *client* whose router is down fails at open unless this says to wait; a *peer* opens anyway
  and keeps retrying its connect endpoints;
* ``password_file``: the password of the Zenoh user (``transport/auth/usrpwd/password``), read
  from a file at start, so that no config file holds it (under systemd: a ``LoadCredential=``
  credential, ``--password-file %d/NAME``).  Zenoh logs its whole config, password included, at
  DEBUG on ``zenoh::api::session``; with a password that target is kept at INFO whatever
  ``RUST_LOG`` says, so the password never reaches a log.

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

MAX_SESSIONS = 8
"""Most redundant Zenoh sessions of one edge (``ii edge --sessions``, ``ii ground
--edge-sessions``): each is its own connection to the router."""

CONFIG_LOG_TARGET = "zenoh::api::session"
"""Zenoh's log target that prints the whole config (password included) at DEBUG."""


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
    password_file: file holding the password of the config's Zenoh user (None: the config's).
    """

    config_file: str | None = None
    mode: str | None = None
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    multicast_scouting: bool = False
    connect_timeout_s: float | None = None
    password_file: str | None = None


def read_password(path: str | os.PathLike) -> str:
    """The password in file ``path`` (surrounding whitespace stripped); ValueError naming the
    file when it cannot be read, is empty, or holds more than one line."""
    try:
        text = open(path, encoding="utf-8").read().strip()  # noqa: SIM115 - read at once
    except (OSError, UnicodeDecodeError) as exc:
        why = exc.strerror if isinstance(exc, OSError) else "not UTF-8 text"
        raise ValueError(f"--password-file: cannot read {path}: {why}") from None
    if not text or "\n" in text:
        raise ValueError(f"--password-file: {path} must hold one password on one line")
    return text


def _log_filter_without_config(spec: str) -> str:
    """``RUST_LOG`` filter ``spec`` with :data:`CONFIG_LOG_TARGET` capped at INFO."""
    keep = [d for d in spec.split(",")
            if d.strip() and not d.strip().startswith(CONFIG_LOG_TARGET)]
    return ",".join([*keep, f"{CONFIG_LOG_TARGET}=info"])


def _init_zenoh_log(secret: bool) -> None:
    """Turn on Zenoh's log from ``RUST_LOG`` (if set); with a ``secret`` in the config, never
    at DEBUG on the target that prints the config."""
    spec = os.environ.get("RUST_LOG")
    if not spec or not secret:
        zenoh.try_init_log_from_env()
        return
    os.environ["RUST_LOG"] = _log_filter_without_config(spec)
    try:
        zenoh.try_init_log_from_env()
    finally:
        os.environ["RUST_LOG"] = spec


def _usrpwd(cfg: zenoh.Config, what: str) -> Any:
    try:
        return json.loads(cfg.get_json(f"transport/auth/usrpwd/{what}"))
    except Exception:  # noqa: BLE001 - absent in the config
        return None


def config_from_options(options: ZenohOptions) -> zenoh.Config:
    """The Zenoh config of ``options`` (ValueError naming a bad option; zenoh errors from a bad
    config file).

    Also turns on Zenoh's own log (to stdout) when ``RUST_LOG`` is set, e.g. ``RUST_LOG=info``,
    so a service's journal shows why a link was refused -- never with the password (see the
    module doc).  ``password_file`` is read and put in the config; a config that names a Zenoh
    user but holds no password (``""``, as ``deploy/``'s rendered configs do) and gets none
    raises ValueError saying so."""
    password = None if options.password_file is None else read_password(options.password_file)
    cfg = zenoh_config(
        options.config_file,
        mode=options.mode,
        connect=options.connect,
        listen=options.listen,
        multicast_scouting=options.multicast_scouting,
        connect_timeout=options.connect_timeout_s,
    )
    if password is not None:
        cfg.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    user = _usrpwd(cfg, "user")
    has_password = bool(_usrpwd(cfg, "password"))
    if password is not None and not user:
        raise ValueError("--password-file: the config names no zenoh user "
                         "(transport/auth/usrpwd/user) to log in with")
    if user and not has_password:  # deploy/'s configs name the user, password ""
        raise ValueError(f"the config names the zenoh user {user!r} but no password: give "
                         "--password-file FILE")
    _init_zenoh_log(secret=has_password)
    return cfg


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


def long_link_transport(one_way_s: float) -> dict[str, Any]:
    """Zenoh ``transport`` settings for a link of ``one_way_s`` seconds one way (a satellite
    hop, a congested uplink): the session handshake's open/accept timeouts (Zenoh's 10 s) raised
    to 10 s + 8 one-way delays (the handshake takes a few round trips: at 5 s one way it never
    completes within 10 s), the lease (10 s: a session that hears nothing for that long is
    closed) to 10 s + 4 one-way delays, and a blocked send's wait before the link is closed
    (5 s) to 5 s + 4 one-way delays.  With Zenoh's defaults at 5 s one way the edge's session was
    closed after the first step and not back within 3 min (``ii bench link``).  Returns the
    ``transport`` map (times in Zenoh's units: ms, and us for ``wait_before_close``); ValueError
    for a negative or non-finite delay."""
    d = float(one_way_s)
    if not (d >= 0.0 and d < 3600.0):
        raise ValueError(f"one-way delay must be within [0, 3600) s, got {one_way_s}")
    handshake_ms = int(1000 * (10.0 + 8.0 * d))
    return {"unicast": {"open_timeout": handshake_ms, "accept_timeout": handshake_ms},
            "link": {"tx": {"lease": int(1000 * (10.0 + 4.0 * d)),
                            "queue": {"congestion_control": {"block": {
                                "wait_before_close": int(1e6 * (5.0 + 4.0 * d))}}}}}}


__all__ = ["CONFIG_LOG_TARGET", "MAX_SESSIONS", "MODES", "ZenohOptions", "check_not_template",
           "config_from_options", "free_port", "long_link_transport", "read_password",
           "stop_on_signals", "zenoh_config", "zenoh_error_text"]
