"""``ii submit`` and ``ii missions``: mission control for a pool of grounds
(:mod:`ground.remote.pool`; the workers are ``ii ground --pool``).

``ii submit --instrument NAME [mission options]`` puts one submission record (the mission's
whole :class:`~ground.mission.config.MissionConfig`, serialized once) and prints the mission id
as soon as a pool worker holds it; ``--wait`` then follows the mission to its end (exit 0 only
if it converged).  ``ii missions`` lists every mission the workers know: instrument, state
(queued, running on worker G, done, failed) and reading count.  Both take the Zenoh options of
``ii edge`` and ``ii ground``; a client waits :data:`~ground.records.FLEET_CONNECT_TIMEOUT_S`
for its router unless ``--connect-timeout`` says otherwise, then exits 1 with one line naming
the address.  Times in seconds.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time

from ground.cli.checks import MISSION_RULES, check_mission_id, check_rules
from ground.cli.mission import add_mission_arguments, make_config, make_scene
from ground.logs.missionlog import new_mission_id
from ground.records import FLEET_CONNECT_TIMEOUT_S
from protocol.cli import add_zenoh_arguments, zenoh_options
from protocol.keys import new_request_nonce, validate_instrument

EXIT_NOT_CONVERGED = 3
"""``ii submit --wait``: the mission ended without converging (1: it failed; 2: bad usage)."""


def add_parser(subparsers: argparse._SubParsersAction) -> None:
    """Register ``ii submit`` and ``ii missions``."""
    p = subparsers.add_parser(
        "submit", help="submit a mission to the pool of grounds (ii ground --pool)",
        description="Submit a mission for --instrument to the pool of ground workers; prints "
                    "the mission id once a worker holds the submission. A client waits up to "
                    f"{FLEET_CONNECT_TIMEOUT_S:g} s for its router (--connect-timeout). Lengths "
                    "cm, times s.")
    add_mission_arguments(p, ground=True)
    add_zenoh_arguments(p, default_mode="client")
    r = p.add_argument_group("submission")
    r.add_argument("--instrument", required=True, metavar="NAME",
                   help="the instrument whose edge takes the readings")
    r.add_argument("--mission-id", default=None, metavar="ID",
                   help="mission id (default: a new one)")
    r.add_argument("--motion", choices=("home", "direct"), default="home",
                   help="arm motion per reading (default home)")
    r.add_argument("--wait", action="store_true",
                   help=f"follow the mission to its end: exit 0 if it converged, "
                        f"{EXIT_NOT_CONVERGED} if not, 1 if it failed")
    r.add_argument("--wait-timeout", type=float, default=3600.0, metavar="S",
                   help="with --wait, give up after this many seconds (default 3600)")
    r.add_argument("--ack-timeout", type=float, default=10.0, metavar="S",
                   help="seconds to wait for a pool worker to hold the submission (default 10)")
    p.set_defaults(func=run_submit)

    q = subparsers.add_parser(
        "missions", help="list the pool's missions (state, worker, readings)",
        description="List every mission the pool workers know: instrument, state (queued, "
                    "running on worker G, done, failed) and reading count. A client waits up to "
                    f"{FLEET_CONNECT_TIMEOUT_S:g} s for its router (--connect-timeout).")
    add_zenoh_arguments(q, default_mode="client")
    q.add_argument("--json", action="store_true", help="one JSON list instead of a table")
    q.add_argument("--timeout", type=float, default=3.0, metavar="S",
                   help="seconds to wait for the workers' answers (default 3)")
    q.set_defaults(func=run_missions)


def _open(args: argparse.Namespace, prog: str):  # noqa: ANN202 - a zenoh.Session or None
    """The Zenoh session of ``args``, or None after one line on stderr saying why not."""
    import dataclasses

    import zenoh

    from protocol.session import config_from_options, zenoh_error_text

    z = zenoh_options(args)
    client = (z.mode or "client") == "client" and not z.config_file
    if z.connect_timeout_s is None and client:
        z = dataclasses.replace(z, connect_timeout_s=FLEET_CONNECT_TIMEOUT_S)
    try:
        return zenoh.open(config_from_options(z))
    except Exception as exc:  # noqa: BLE001
        text = zenoh_error_text(exc)
        if client and z.connect and "unable to connect" in text.lower():
            text = (f"no Zenoh router answered at {', '.join(z.connect)} within "
                    f"{z.connect_timeout_s:g} s (--connect-timeout S waits longer)")
        print(f"{prog}: cannot open the zenoh session: {text}", file=sys.stderr)
        return None


def run_submit(args: argparse.Namespace) -> int:
    """``ii submit``: exit 0 (submitted; with --wait: converged), 1, 2 (usage), 3."""
    from ground.remote.pool import (
        TERMINAL,
        FleetBook,
        Submission,
        fetch_records,
        submit_mission,
    )

    prog = "ii submit"
    try:  # every option, before any work
        check_rules(args, MISSION_RULES)
        validate_instrument(args.instrument)
        check_mission_id(args.mission_id)
        for name in ("wait_timeout", "ack_timeout"):
            if not getattr(args, name) > 0:
                raise ValueError(f"--{name.replace('_', '-')} must be > 0 s")
        mission_id = args.mission_id or new_mission_id()
        config = make_config(args, make_scene(args) if args.scene is not None else None)
        sub = Submission(mission_id=mission_id, instrument=args.instrument,
                         config={**config.to_dict(), "mission_id": mission_id},
                         nonce=new_request_nonce(), submitted=time.time(), motion=args.motion,
                         submitter="ii-submit")
        sub.mission_config()  # it must rebuild on the workers
    except Exception as exc:  # noqa: BLE001 - ValueError, KeyExprError
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    session = _open(args, prog)
    if session is None:
        return 1
    try:
        replicas = submit_mission(session, sub, wait_s=args.ack_timeout)
        if not replicas:
            print(f"{prog}: no pool worker (ii ground --pool) took the submission within "
                  f"{args.ack_timeout:g} s", file=sys.stderr)
            return 1
        print(mission_id, flush=True)
        print(f"{prog}: {mission_id} held by {replicas} worker(s)", file=sys.stderr, flush=True)
        if not args.wait:
            return 0
        from protocol.keys import keys

        done = threading.Event()
        book = FleetBook()

        def on_state(sample) -> None:  # noqa: ANN001
            book.on_sample(sample)
            if book.state_of(mission_id) in TERMINAL:
                done.set()

        sub_state = session.declare_subscriber(keys(args.instrument).fleet_state(mission_id),
                                               on_state)
        deadline = time.monotonic() + args.wait_timeout
        try:
            while not done.wait(2.0):  # the subscriber, and now and then the replicas
                fetch_records(session, book, timeout_s=1.0,
                              selector=keys(args.instrument).fleet_state(mission_id))
                if book.state_of(mission_id) in TERMINAL:
                    break
                if time.monotonic() > deadline:
                    print(f"{prog}: {mission_id} still {book.state_of(mission_id)} after "
                          f"{args.wait_timeout:g} s", file=sys.stderr)
                    return 1
        finally:
            sub_state.undeclare()
        st = book.states[mission_id]
        print(f"{prog}: {mission_id} {st.state} on {st.worker} after {st.readings} readings "
              f"(converged: {st.converged})", file=sys.stderr)
        if st.state == "failed":
            return 1
        return 0 if st.converged else EXIT_NOT_CONVERGED
    except KeyboardInterrupt:
        return 130
    finally:
        session.close()


def run_missions(args: argparse.Namespace) -> int:
    """``ii missions``: print the missions; exit 0, 1 (no session), 2 (usage)."""
    from ground.remote.pool import FleetBook, fetch_records, mission_rows

    prog = "ii missions"
    if not args.timeout > 0:
        print(f"{prog}: --timeout must be > 0 s", file=sys.stderr)
        return 2
    session = _open(args, prog)
    if session is None:
        return 1
    try:
        book = FleetBook()
        fetch_records(session, book, timeout_s=args.timeout)
    finally:
        session.close()
    rows = mission_rows(book)
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    print(f"{'MISSION':40} {'INSTRUMENT':14} {'STATE':24} READINGS")
    for r in rows:
        state = r["state"] + (f" on {r['worker']}" if r["state"] == "running" else "")
        if r["state"] == "done":
            state += " (converged)" if r["converged"] else " (not converged)"
        print(f"{r['mission_id']:40} {r['instrument']:14} {state:24} {r['readings']}")
    return 0
