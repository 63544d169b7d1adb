"""A Zenoh router in this process (``ii router``): zenoh-python opens one with mode "router".

No separate ``zenohd`` binary is needed.  Routers mesh when one is given the others' endpoints
with ``--connect`` (a router per site: each site's edge and ground talk to their local router,
routers route between sites).

:func:`serve` prints one line ``router ready zid=<id> listen=<endpoints>`` on stdout once the
session is open, then waits until ``stop`` is set (SIGTERM/SIGINT in :func:`main`), then closes
the session (a session left open hangs interpreter exit).
"""

from __future__ import annotations

import argparse
import logging
import sys
import threading
from collections.abc import Sequence

log = logging.getLogger("ground.remote.router")

DEFAULT_LISTEN = "tcp/127.0.0.1:7447"


def add_router_arguments(p: argparse.ArgumentParser) -> None:
    """Flags of ``ii router`` (the common Zenoh flags; mode defaults to router)."""
    from protocol.session import add_zenoh_arguments

    add_zenoh_arguments(p, default_mode="router")
    p.add_argument("--log-level", default="WARNING", help="Python log level (default WARNING)")


def serve(cfg: object, stop: threading.Event, *, quiet: bool = False) -> int:
    """Open a router session with Zenoh config ``cfg``, serve until ``stop`` is set; exit code."""
    import zenoh

    try:
        session = zenoh.open(cfg)  # type: ignore[arg-type]
    except Exception as exc:  # zenoh.ZError: port in use, bad config ...
        print(f"ii router: cannot open the zenoh router: {exc}", file=sys.stderr)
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


def run(args: argparse.Namespace) -> int:
    """``ii router``: run until SIGTERM/SIGINT; returns the exit code."""
    from protocol.session import config_from_args, stop_on_signals

    logging.basicConfig(level=str(args.log_level).upper(), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if not args.listen and not args.config:
        args.listen = [DEFAULT_LISTEN]
    try:
        cfg = config_from_args(args)
    except Exception as exc:  # ValueError, zenoh.ZError on a bad file
        print(f"ii router: {exc}", file=sys.stderr)
        return 2
    stop = stop_on_signals(log)
    return serve(cfg, stop)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m ground.remote.router``: same as ``ii router``."""
    p = argparse.ArgumentParser(prog="ii router", description="Run a Zenoh router.")
    add_router_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
