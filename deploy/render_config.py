#!/usr/bin/env python3
"""Render a Zenoh configuration template of deploy/zenoh/ for one host.

    python deploy/render_config.py ROLE [--tls-dir DIR] [--listen EP ...] [--connect EP ...]
        [--password-file FILE] [-o OUT]

ROLE is ``router``, ``ground`` or ``edge``.  The template ``deploy/zenoh/ROLE.json5`` has
placeholders that are replaced as follows:

- ``@TLS_DIR@``: ``--tls-dir``, the directory that holds the certificates, keys and (router)
  ``users.txt`` *on the host that runs the process* (default /etc/intelligent-instrument/tls);
- ``"@LISTEN@"`` (router): the ``--listen`` endpoints (default ``tls/[::]:7447``);
- ``"@CONNECT@"``: the ``--connect`` endpoints: for ground and edge the router (required), for
  the router other routers to mesh with (default none);
- ``@PASSWORD@``: the content of ``--password-file`` (default ``TLS_DIR/ROLE.password``), read now,
  on the machine that renders.

Every endpoint must be ``tls/HOST:PORT``: the configurations speak only TLS.  The result is checked
by parsing it with zenoh (when importable) and written with mode 0600, since it holds a password.
Returns exit code 0, or 2 with a message naming the bad argument.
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
_ENDPOINT = re.compile(r"^tls/(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9.-]+):[0-9]{1,5}$")
_PASSWORD = re.compile(r"^[\x21-\x7e]+$")


def check_endpoint(endpoint: str, option: str) -> str:
    """Return ``endpoint`` if it is ``tls/HOST:PORT`` (port 0-65535); raise ValueError naming
    ``option`` otherwise."""
    if not _ENDPOINT.match(endpoint) or not 0 <= int(endpoint.rsplit(":", 1)[1]) <= 65535:
        raise ValueError(
            f"{option}: {endpoint!r} is not a TLS endpoint tls/HOST:PORT "
            "(these configurations speak only TLS)"
        )
    return endpoint


def read_password(path: Path) -> str:
    """Return the password stored in ``path`` (surrounding whitespace stripped); raise ValueError
    when the file is missing, empty or holds characters that do not fit a user:password line."""
    try:
        text = path.read_text().strip()
    except OSError as exc:
        raise ValueError(f"--password-file: cannot read {path}: {exc.strerror}") from exc
    if not text or not _PASSWORD.match(text) or ":" in text:
        raise ValueError(
            f"--password-file: {path} must hold one password of printable ASCII without spaces "
            "or ':'"
        )
    return text


def _endpoint_list(endpoints: list[str]) -> str:
    return ", ".join(json.dumps(e) for e in endpoints)


def render(
    role: str,
    *,
    tls_dir: str = DEFAULT_TLS_DIR,
    password: str,
    listen: list[str] | None = None,
    connect: list[str] | None = None,
) -> str:
    """Return the text of ``deploy/zenoh/<role>.json5`` with its placeholders filled in.

    ``listen`` applies to the router only (default ``[tls/[::]:7447]``); ``connect`` is required
    for ground and edge.  Raises ValueError naming the offending argument.
    """
    if role not in ROLES:
        raise ValueError(f"role: {role!r} is not one of {', '.join(ROLES)}")
    if not tls_dir or '"' in tls_dir or "\\" in tls_dir:
        raise ValueError(f"--tls-dir: {tls_dir!r} must be a non-empty path without quotes")
    tls_dir = tls_dir.rstrip("/") or "/"
    connect = [check_endpoint(e, "--connect") for e in (connect or [])]
    if role == "router":
        listen = [check_endpoint(e, "--listen") for e in (listen or [DEFAULT_LISTEN])]
    else:
        if listen:
            raise ValueError(f"--listen: only the router listens, not the {role}")
        if not connect:
            raise ValueError(f"--connect: the {role} needs the router's endpoint, e.g. "
                             "tls/ground.example.org:7447")
    if not _PASSWORD.match(password) or ":" in password:
        raise ValueError("password: printable ASCII without spaces or ':' expected")
    values = {
        '"@LISTEN@"': _endpoint_list(listen or []),
        '"@CONNECT@"': _endpoint_list(connect),
        "@TLS_DIR@": tls_dir,
        "@PASSWORD@": password,
    }
    lines = []
    for line in (TEMPLATES / f"{role}.json5").read_text().splitlines(keepends=True):
        if not line.lstrip().startswith("//"):  # comments keep naming the placeholders
            for placeholder, value in values.items():
                line = line.replace(placeholder, value)
            left = re.findall(r"@[A-Z_]+@", line)
            if left:
                raise ValueError(f"template {role}.json5: unknown placeholder {left[0]}")
        lines.append(line)
    text = "".join(lines)
    return text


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
    parser.add_argument("--tls-dir", default=DEFAULT_TLS_DIR,
                        help="directory of certificates and keys on the target host "
                             f"(default {DEFAULT_TLS_DIR})")
    parser.add_argument("--listen", action="append", default=[], metavar="EP",
                        help=f"router: endpoint to listen on (default {DEFAULT_LISTEN}); "
                             "repeatable")
    parser.add_argument("--connect", action="append", default=[], metavar="EP",
                        help="ground/edge: the router's endpoint tls/HOST:PORT (required); router: "
                             "another router to mesh with; repeatable")
    parser.add_argument("--password-file", type=Path,
                        help="file holding this role's password (default TLS_DIR/ROLE.password)")
    parser.add_argument("-o", "--output", type=Path,
                        help="write here (mode 0600) instead of standard output")
    args = parser.parse_args(argv)
    password_file = args.password_file or Path(args.tls_dir) / f"{args.role}.password"
    try:
        text = render(
            args.role,
            tls_dir=args.tls_dir,
            password=read_password(password_file),
            listen=args.listen,
            connect=args.connect,
        )
        _validate_with_zenoh(text)
    except ValueError as exc:
        print(f"render_config.py: {exc}", file=sys.stderr)
        return 2
    if args.output is None:
        sys.stdout.write(text)
        return 0
    args.output.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(args.output, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as out:
        out.write(text)
    os.chmod(args.output, 0o600)
    print(f"wrote {args.output}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
