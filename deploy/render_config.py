#!/usr/bin/env python3
"""Render a Zenoh configuration template of deploy/zenoh/ for one host.

    python deploy/render_config.py ROLE [--instrument NAME ...] [--tls-dir DIR]
        [--listen EP ...] [--connect EP ...] [-o OUT]

ROLE is ``router``, ``ground`` or ``edge``.  The template ``deploy/zenoh/ROLE.json5`` has
placeholders that are replaced as follows:

- ``@TLS_DIR@``: ``--tls-dir``, the directory that holds the certificates, keys and (router)
  ``users.txt`` *as the process sees it*: under the systemd units of deploy/systemd, the
  unit's credentials directory ``/run/credentials/UNIT`` (default
  /etc/intelligent-instrument/tls, for a process run by hand);
- ``"@LISTEN@"`` (router): the ``--listen`` endpoints (default ``tls/[::]:7447``);
- ``"@CONNECT@"``: the ``--connect`` endpoints: for ground and edge the router (required), for
  the router other routers to mesh with (default none);
- ``@INSTRUMENT@`` (edge): its ``--instrument`` (exactly one): the edge's certificate
  ``edge-NAME.pem`` and its Zenoh user ``edge-NAME``;
- ``@MESH_USER@`` (router): the Zenoh user ``router`` when the router meshes (``--connect``),
  nothing otherwise;
- ``@UNICAST@``, ``@LINK_TX@`` (every role): with ``--one-way-delay S`` (a link of S seconds
  one way: a satellite hop), the session handshake's timeouts, the lease and a blocked send's
  wait scaled with it (``protocol.session.long_link_transport``: at 5 s one way Zenoh's defaults
  closed the session after the first step); without it, nothing (Zenoh's defaults);
- ``"@EDGE_RULES@"``, ``"@EDGE_SUBJECTS@"``, ``"@EDGE_POLICIES@"`` (router): for each
  ``--instrument NAME`` (at least one), the access control of that instrument's edge: the subject
  CN=ii-edge-NAME and user edge-NAME may produce ``ii/NAME/data/**``, ``ii/NAME/status``,
  ``ii/NAME/query/**`` and ``ii/NAME/alive/edge`` and consume ``ii/NAME/cmd/**`` and
  ``ii/NAME/alive/ground`` -- nothing of another instrument, in either direction.

No rendered configuration holds a password: the clients (and a router that meshes) name their
user with an empty password, and each process reads its password at start with
``--password-file`` (under systemd a ``LoadCredential=`` credential).  Every endpoint must be
``tls/HOST:PORT``: the configurations speak only TLS.  The result is checked by parsing it with
zenoh (when importable) and written with mode 0640.  Returns exit code 0, or 2 with a message
naming the bad argument.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import sys
from pathlib import Path

ROLES = ("router", "ground", "edge")
TEMPLATES = Path(__file__).resolve().parent / "zenoh"
DEFAULT_TLS_DIR = "/etc/intelligent-instrument/tls"
DEFAULT_LISTEN = "tls/[::]:7447"
INSTRUMENT = re.compile(r"^[A-Za-z0-9_-]{1,56}$")
"""Instrument names with an identity: as protocol.keys allows, at most 56 characters (so that
the certificate's CN=ii-edge-NAME fits X.509's 64)."""
_ENDPOINT = re.compile(r"^tls/(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9.-]+):[0-9]{1,5}$")

EDGE_PRODUCES = ("data/**", "data/**/@adv/**", "status", "status/@adv/**", "query/**",
                 "alive/edge")
"""Keys (under ii/NAME/) the edge of instrument NAME owns."""
EDGE_CONSUMES = ("cmd/**", "cmd/**/@adv/**", "alive/ground")
"""Keys (under ii/NAME/) the edge of instrument NAME reads."""
PRODUCE = ["put", "delete", "declare_queryable", "reply", "liveliness_token"]
CONSUME = ["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"]


def check_endpoint(endpoint: str, option: str) -> str:
    """Return ``endpoint`` if it is ``tls/HOST:PORT`` (port 0-65535); raise ValueError naming
    ``option`` otherwise."""
    if not _ENDPOINT.match(endpoint) or not 0 <= int(endpoint.rsplit(":", 1)[1]) <= 65535:
        raise ValueError(
            f"{option}: {endpoint!r} is not a TLS endpoint tls/HOST:PORT "
            "(these configurations speak only TLS)"
        )
    return endpoint


def check_instrument(name: str) -> str:
    """Return ``name`` if it is a valid instrument name for an identity, else ValueError."""
    if not INSTRUMENT.match(name):
        raise ValueError(f"--instrument: {name[:80]!r} is not a valid name (1-56 characters of "
                         "A-Z a-z 0-9 _ -)")
    return name


def _endpoint_list(endpoints: list[str]) -> str:
    return ", ".join(json.dumps(e) for e in endpoints)


def edge_acl(instrument: str) -> tuple[list[dict], dict, dict]:
    """The access control of ``instrument``'s edge: its four rules (produce/consume, ingress
    from it and egress to it), its subject (certificate CN and user name, both required) and
    its policy."""
    name = check_instrument(instrument)
    own = [f"ii/{name}/{k}" for k in EDGE_PRODUCES]
    read = [f"ii/{name}/{k}" for k in EDGE_CONSUMES]
    who = f"edge-{name}"
    rules = [
        {"id": f"{who}-produce-in", "permission": "allow", "flows": ["ingress"],
         "messages": PRODUCE, "key_exprs": own},
        {"id": f"{who}-produce-out", "permission": "allow", "flows": ["egress"],
         "messages": CONSUME, "key_exprs": own},
        {"id": f"{who}-consume-in", "permission": "allow", "flows": ["ingress"],
         "messages": CONSUME, "key_exprs": read},
        {"id": f"{who}-consume-out", "permission": "allow", "flows": ["egress"],
         "messages": PRODUCE, "key_exprs": read},
    ]
    subject = {"id": who, "cert_common_names": [f"ii-{who}"], "usernames": [who]}
    policy = {"id": who, "rules": [r["id"] for r in rules], "subjects": [who]}
    return rules, subject, policy


def _objects(items: list[dict], indent: str) -> str:
    return (",\n" + indent).join(json.dumps(i) for i in items)


def render(
    role: str,
    *,
    tls_dir: str = DEFAULT_TLS_DIR,
    instruments: list[str] | None = None,
    listen: list[str] | None = None,
    connect: list[str] | None = None,
    one_way_delay_s: float = 0.0,
) -> str:
    """Return the text of ``deploy/zenoh/<role>.json5`` with its placeholders filled in.

    ``one_way_delay_s``: the link's one-way delay, s (0: Zenoh's transport defaults).

    ``instruments``: the router's (at least one; each gets its edge's access control) or the
    edge's (exactly one); none for the ground.  ``listen`` applies to the router only (default
    ``[tls/[::]:7447]``); ``connect`` is required for ground and edge.  Raises ValueError naming
    the offending argument.
    """
    if role not in ROLES:
        raise ValueError(f"role: {role!r} is not one of {', '.join(ROLES)}")
    if not tls_dir or '"' in tls_dir or "\\" in tls_dir:
        raise ValueError(f"--tls-dir: {tls_dir!r} must be a non-empty path without quotes")
    tls_dir = tls_dir.rstrip("/") or "/"
    names = [check_instrument(n) for n in (instruments or [])]
    if len(set(names)) != len(names):
        raise ValueError(f"--instrument: a name is given twice in {names}")
    connect = [check_endpoint(e, "--connect") for e in (connect or [])]
    if role == "router":
        listen = [check_endpoint(e, "--listen") for e in (listen or [DEFAULT_LISTEN])]
        if not names:
            raise ValueError("--instrument: the router needs the instruments whose edges it "
                             "admits (repeatable), e.g. --instrument lab1")
    else:
        if listen:
            raise ValueError(f"--listen: only the router listens, not the {role}")
        if not connect:
            raise ValueError(f"--connect: the {role} needs the router's endpoint, e.g. "
                             "tls/ground.example.org:7447")
        if role == "edge" and len(names) != 1:
            raise ValueError("--instrument: the edge needs exactly one, its own")
        if role == "ground" and names:
            raise ValueError("--instrument: the ground's configuration serves every instrument "
                             "(name them to ii ground, not here)")
    if not (one_way_delay_s >= 0.0 and one_way_delay_s < 3600.0):
        raise ValueError(f"--one-way-delay: must be within [0, 3600) s, got {one_way_delay_s}")
    long_link = {}
    if one_way_delay_s > 0.0:
        from protocol.session import long_link_transport  # the project's own rule

        t = long_link_transport(one_way_delay_s)
        long_link = {"@UNICAST@": f"unicast: {json.dumps(t['unicast'])},",
                     "@LINK_TX@": f"tx: {json.dumps(t['link']['tx'])},"}
    acl = [edge_acl(n) for n in names] if role == "router" else []
    values = {
        '"@LISTEN@"': _endpoint_list(listen or []),
        '"@CONNECT@"': _endpoint_list(connect),
        "@TLS_DIR@": tls_dir,
        "@INSTRUMENT@": names[0] if role == "edge" else "",
    }
    blocks = {
        '"@EDGE_RULES@"': [r for rules, _, _ in acl for r in rules],
        '"@EDGE_SUBJECTS@"': [subject for _, subject, _ in acl],
        '"@EDGE_POLICIES@"': [policy for _, _, policy in acl],
    }
    lines = []
    for line in (TEMPLATES / f"{role}.json5").read_text().splitlines(keepends=True):
        if not line.lstrip().startswith("//"):  # comments keep naming the placeholders
            stripped = line.strip().rstrip(",")
            indent = line[: len(line) - len(line.lstrip())]
            if stripped == "@MESH_USER@":
                if not connect:
                    continue
                # the password is given at start (ii router --password-file); "" here
                line = f'{indent}user: "router", password: "",\n'
            elif stripped in ("@UNICAST@", "@LINK_TX@"):
                if stripped not in long_link:
                    continue
                line = f"{indent}{long_link[stripped]}\n"
            elif stripped in blocks:
                line = indent + _objects(blocks[stripped], indent) + ",\n"
            for placeholder, value in values.items():
                line = line.replace(placeholder, value)
            left = re.findall(r"@[A-Z_]+@", line)
            if left:
                raise ValueError(f"template {role}.json5: unknown placeholder {left[0]}")
        lines.append(line)
    return "".join(lines)


def _validate_with_zenoh(text: str) -> None:
    try:
        import zenoh
    except ImportError:  # rendering on a machine without zenoh is fine
        return
    try:
        zenoh.Config.from_json5(text)
    except Exception as exc:  # zenoh raises its own error type
        raise ValueError(f"rendered configuration rejected by zenoh: {exc}") from exc


def main(argv: list[str] | None = None) -> int:
    """Command line entry point; returns the exit code (0 on success, 2 on bad input)."""
    parser = argparse.ArgumentParser(
        prog="render_config.py",
        description="Render deploy/zenoh/ROLE.json5 for one host.",
    )
    parser.add_argument("role", choices=ROLES)
    parser.add_argument("--instrument", action="append", default=[], metavar="NAME",
                        help="router: an instrument whose edge it admits (repeatable, at least "
                             "one); edge: its own instrument (exactly one)")
    parser.add_argument("--tls-dir", default=DEFAULT_TLS_DIR,
                        help="directory of certificates and keys as the process sees it (under "
                             f"systemd /run/credentials/UNIT; default {DEFAULT_TLS_DIR})")
    parser.add_argument("--listen", action="append", default=[], metavar="EP",
                        help=f"router: endpoint to listen on (default {DEFAULT_LISTEN}); "
                             "repeatable")
    parser.add_argument("--connect", action="append", default=[], metavar="EP",
                        help="ground/edge: the router's endpoint tls/HOST:PORT (required); router: "
                             "another router to mesh with; repeatable")
    parser.add_argument("--one-way-delay", type=float, default=0.0, metavar="S",
                        help="the link's one-way delay in seconds (a satellite hop): scale the "
                             "session handshake's timeouts, the lease and a blocked send's wait "
                             "with it (default 0: Zenoh's defaults)")
    parser.add_argument("-o", "--output", type=Path,
                        help="write here (mode 0640) instead of standard output")
    args = parser.parse_args(argv)
    try:
        text = render(
            args.role,
            tls_dir=args.tls_dir,
            instruments=args.instrument,
            listen=args.listen,
            connect=args.connect,
            one_way_delay_s=args.one_way_delay,
        )
        _validate_with_zenoh(text)
    except ValueError as exc:
        print(f"render_config.py: {exc}", file=sys.stderr)
        return 2
    if args.output is None:
        sys.stdout.write(text)
        return 0
    args.output.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(args.output, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o640)
    with os.fdopen(fd, "w") as out:
        out.write(text)
    os.chmod(args.output, 0o640)
    print(f"wrote {args.output}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
