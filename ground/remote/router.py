"""A Zenoh router in this process (``ii router``): zenoh-python opens one with mode "router".

No separate ``zenohd`` binary is needed.  Routers mesh when one is given the others' endpoints
with ``--connect`` (a router per site: each site's edge and ground talk to their local router,
routers route between sites).

:func:`serve` prints one line ``router ready zid=<id> listen=<endpoints>`` on stdout once the
session is open, then waits until ``stop`` is set (SIGTERM/SIGINT in :func:`run_router`), then
closes the session (a session left open hangs interpreter exit).  The command line is
:mod:`ground.cli.router`.
"""

from __future__ import annotations

import dataclasses
import logging
import sys
import threading
from dataclasses import dataclass

import zenoh

from protocol.session import ZenohOptions, config_from_options, stop_on_signals, zenoh_error_text

log = logging.getLogger("ground.remote.router")

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


@dataclass(frozen=True)
class RouterConfig:
    """A router's options.

    zenoh: its Zenoh options (mode router; with neither listen endpoints nor a config file it
        listens on :data:`DEFAULT_LISTEN`).
    quiet: do not print the ``router ready`` line.
    """

    zenoh: ZenohOptions = ZenohOptions(mode="router")
    quiet: bool = False

    def zenoh_options(self) -> ZenohOptions:
        """:attr:`zenoh`, listening on :data:`DEFAULT_LISTEN` when it says nowhere to listen."""
        z = self.zenoh
        if not z.listen and not z.config_file:
            z = dataclasses.replace(z, listen=(DEFAULT_LISTEN,))
        return z


def serve(cfg: object, stop: threading.Event, *, quiet: bool = False) -> int:
    """Open a router session with Zenoh config ``cfg``, serve until ``stop`` is set; exit code."""
    try:
        session = zenoh.open(cfg)  # type: ignore[arg-type]
    except Exception as exc:  # zenoh.ZError: port in use, bad config ...
        print(f"ii router: cannot open the zenoh router: {zenoh_error_text(exc)}",
              file=sys.stderr)
        return 1
    try:
        zid = str(session.info.zid())
        try:
            listen = cfg.get_json("listen/endpoints")  # type: ignore[attr-defined]
        except Exception:  # noqa: BLE001 - informative only
            listen = "?"
        if not quiet:
            print(f"router ready zid={zid} listen={listen}", flush=True)
        log.info("router %s serving %s", zid, listen)
        while not stop.wait(0.5):
            pass
    finally:
        session.close()
    return 0


def run_router(config: RouterConfig) -> int:
    """Run a router until SIGTERM/SIGINT (call from the main thread); returns the exit code
    (2 for a bad option, 1 if the router cannot open)."""
    try:
        cfg = config_from_options(config.zenoh_options())
    except Exception as exc:  # ValueError, zenoh.ZError on a bad file
        print(f"ii router: {zenoh_error_text(exc)}", file=sys.stderr)
        return 2
    stop = stop_on_signals(log)
    return serve(cfg, stop, quiet=config.quiet)


__all__ = ["DEFAULT_LISTEN", "RouterConfig", "run_router", "serve"]
