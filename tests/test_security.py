"""Security of the split-host deployment in deploy/, on loopback with real zenoh sessions.

Certificates come from deploy/make-certs.sh (one edge identity per instrument), configurations
from deploy/render_config.py (which hold no password: each process is given its own at start,
as ``--password-file`` does), and the router is a real process running the rendered
router.json5 on a free loopback port.

Every refusal is checked from both sides: the client sees it (zenoh.open fails, or a sample is
not delivered while the legitimate one is), and the router's log names the reason (no certificate,
unknown issuer, invalid password, the access-control decision for that session's identity).
So a test cannot pass for a reason other than the one it is about (a typo in a path, a port
nobody listens on, a subscriber not yet declared).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import selectors
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh
import zenoh.ext as zext

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"
MAKE_CERTS = DEPLOY / "make-certs.sh"
RENDER = DEPLOY / "render_config.py"

# zenoh's log on the router: TLS handshakes, session establishment (user/password) and every
# access-control decision.  The tracing subscriber writes to standard output.
ROUTER_LOG_FILTER = (
    "warn,zenoh_link_tls=debug,zenoh_transport::unicast::establishment=debug,"
    "zenoh::net::routing::interceptor::access_control=trace"
)
ROUTER_SCRIPT = """
import json
import sys
import zenoh
zenoh.init_log_from_env_or("error")
config = zenoh.Config.from_file(sys.argv[1])
if len(sys.argv) > 2:  # a router that meshes: its password (plain zenoh: it may log it)
    password = open(sys.argv[2]).read().strip()
    config.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
session = zenoh.open(config)
print("ready", file=sys.stderr, flush=True)
try:
    sys.stdin.read()
finally:
    session.close()
"""
_ANSI = re.compile(r"\x1b\[[0-9;]*m")
INSTRUMENTS = ("lab", "x", "m", "site", "secure", "A", "B")
"""The instruments of the test PKI (each edge its own certificate and user)."""
EDGES = ("lab", "x", "m", "A", "B")
"""The instruments whose edge configuration the module's deployment renders."""
WAIT_S = 5.0  # longest wait for a sample or a log line that must come (seconds)
SETTLE_S = 0.3  # extra wait before asserting that a sample did not come (seconds)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _make_certs(out: Path, *names: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        ["bash", str(MAKE_CERTS), str(out), *names], capture_output=True, text=True, timeout=60
    )


def _render(*args: str | Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, str(RENDER), *map(str, args)], capture_output=True, text=True, timeout=60
    )


class RouterProcess:
    """A zenoh router in its own process, run from a rendered config; its log goes to a file.

    ``password_file``: the password of a router that meshes.  ``ii``: run ``ii router`` (as
    ``python -m ground.cli.router``, given ``--password-file``) instead of a plain zenoh session
    opened from the file; ``log_filter``: its RUST_LOG."""

    def __init__(self, config: Path, log: Path, *, password_file: Path | None = None,
                 ii: bool = False, log_filter: str = ROUTER_LOG_FILTER) -> None:
        self.log_path = log
        self.ii = ii
        self._log = open(log, "wb")  # closed in stop()
        environ = dict(os.environ, RUST_LOG=log_filter)
        if ii:
            argv = [sys.executable, "-m", "ground.cli.router", "--config", str(config)]
            argv += ["--password-file", str(password_file)] if password_file else []
            self.proc = subprocess.Popen(argv, cwd=REPO, stdin=subprocess.DEVNULL,
                                         stdout=self._log, stderr=subprocess.STDOUT,
                                         env=environ)
        else:
            argv = [sys.executable, "-c", ROUTER_SCRIPT, str(config)]
            argv += [str(password_file)] if password_file else []
            self.proc = subprocess.Popen(argv, stdin=subprocess.PIPE, stdout=self._log,
                                         stderr=subprocess.PIPE, env=environ)
        try:
            if ii:
                self.wait_log(r"router ready zid=", 0, timeout=20.0)
            else:
                self._wait_ready(20.0)
        except BaseException:
            self.stop()
            raise

    def _wait_ready(self, timeout: float) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self.proc.stderr, selectors.EVENT_READ)
        try:
            if not sel.select(timeout):
                raise AssertionError(f"router not ready within {timeout} s")
            line = self.proc.stderr.readline().decode(errors="replace").strip()
        finally:
            sel.close()
        if line != "ready":
            rest = self.proc.stderr.read().decode(errors="replace") if self.proc.poll() else ""
            raise AssertionError(f"router failed to start: {line}\n{rest}\n{self.text()[-2000:]}")

    def text(self, since: int = 0) -> str:
        """Return the router log from byte offset ``since``, colour codes removed."""
        with open(self.log_path, "rb") as f:
            f.seek(since)
            return _ANSI.sub("", f.read().decode(errors="replace"))

    def offset(self) -> int:
        """Return the current size of the log in bytes (a mark for ``wait_log``)."""
        return self.log_path.stat().st_size

    def wait_log(self, pattern: str, since: int, timeout: float = WAIT_S) -> re.Match[str]:
        """Return the first match of ``pattern`` in the log written after ``since``; fail after
        ``timeout`` seconds with the new part of the log."""
        regex = re.compile(pattern)
        deadline = time.monotonic() + timeout
        while True:
            found = regex.search(self.text(since))
            if found:
                return found
            if time.monotonic() > deadline:
                tail = "\n".join(self.text(since).splitlines()[-30:])
                raise AssertionError(f"router log has no /{pattern}/ after mark:\n{tail}")
            time.sleep(0.05)

    def stop(self) -> None:
        """Close the router's session (end of its standard input, or SIGTERM for ``ii
        router``), kill it if it hangs."""
        if self.proc.poll() is None:
            try:
                if self.ii:
                    self.proc.terminate()
                else:
                    self.proc.stdin.close()
                self.proc.wait(timeout=10)
            except (subprocess.TimeoutExpired, BrokenPipeError):
                self.proc.kill()
                self.proc.wait(timeout=10)
        for stream in (self.proc.stdin, self.proc.stderr):
            if stream and not stream.closed:
                stream.close()
        self._log.close()


def _instruments(*names: str) -> list[str]:
    return [arg for name in names for arg in ("--instrument", name)]


def _password(pki: Path, identity: str) -> str:
    """The password of ``identity`` (``ground``, ``router`` or ``edge-NAME``)."""
    return (pki / f"{identity}.password").read_text().strip()


@dataclass
class Deployment:
    pki: Path  # make-certs.sh output: the CA, certificates, passwords
    router: RouterProcess
    port: int
    configs: dict[str, Path]  # rendered ground.json5 and edge-NAME.json5 (key "edge-NAME")


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("pki") / "tls"
    done = _make_certs(out, *INSTRUMENTS)
    assert done.returncode == 0, done.stderr
    return out


@pytest.fixture(scope="module")
def deployment(pki: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Deployment]:
    work = tmp_path_factory.mktemp("deploy")
    port = _free_port()
    configs = {}
    connect = ["--connect", f"tls/localhost:{port}"]
    for name, role, where in (
        # 127.0.0.2 is not among the router certificate's names (localhost, 127.0.0.1)
        ("router", "router", ["--listen", f"tls/127.0.0.1:{port}", "--listen",
                              f"tls/127.0.0.2:{port}", *_instruments(*INSTRUMENTS)]),
        ("ground", "ground", connect),
        *((f"edge-{i}", "edge", [*connect, *_instruments(i)]) for i in EDGES),
    ):
        configs[name] = work / f"{name}.json5"
        done = _render(role, "--tls-dir", pki, *where, "-o", configs[name])
        assert done.returncode == 0, done.stderr
    router = RouterProcess(configs["router"], work / "router.log")
    try:
        yield Deployment(pki=pki, router=router, port=port, configs=configs)
    finally:
        router.stop()


def _client_config(path: Path, timeout_ms: int, edits: dict[str, object],
                   password: str | None = None) -> zenoh.Config:
    """The rendered config ``path`` with its ``password`` (what ``--password-file`` gives the
    processes), ``connect/timeout_ms`` and ``edits``."""
    config = zenoh.Config.from_file(str(path))
    if password is not None:
        config.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    config.insert_json5("connect/timeout_ms", json.dumps(timeout_ms))
    for key, value in edits.items():
        config.insert_json5(key, json.dumps(value))
    return config


@pytest.fixture
def open_client(deployment: Deployment) -> Iterator[Callable[..., zenoh.Session]]:
    """Open a client session from the rendered config of an identity (``ground`` or
    ``edge-NAME``) with its password, with optional config edits (zenoh config path -> JSON
    value); every session opened is closed at teardown."""
    opened: list[zenoh.Session] = []

    def _open(role: str, *, timeout_ms: int = 5000, **edits: object) -> zenoh.Session:
        keyed = {k.replace("__", "/"): v for k, v in edits.items()}
        session = zenoh.open(_client_config(deployment.configs[role], timeout_ms, keyed,
                                            _password(deployment.pki, role)))
        opened.append(session)
        return session

    yield _open
    for session in reversed(opened):
        session.close()


class Inbox:
    """Thread-safe record of the samples a subscriber got: (key, payload text, kind)."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self.items: list[tuple[str, str, zenoh.SampleKind]] = []

    def __call__(self, sample: zenoh.Sample) -> None:
        with self._cond:
            self.items.append((str(sample.key_expr), sample.payload.to_string(), sample.kind))
            self._cond.notify_all()

    def payloads(self) -> list[str]:
        with self._cond:
            return [payload for _, payload, _ in self.items]

    def wait_for(self, payload: str, timeout: float = WAIT_S) -> bool:
        """Wait until a sample with ``payload`` arrived; return whether it did in ``timeout`` s."""
        with self._cond:
            return self._cond.wait_for(lambda: payload in self.payloads(), timeout)

    def wait_kind(self, key: str, kind: zenoh.SampleKind, timeout: float = WAIT_S) -> bool:
        """Wait for a sample of ``kind`` on ``key`` (liveliness PUT/DELETE)."""
        with self._cond:
            return self._cond.wait_for(
                lambda: any(k == key and sk == kind for k, _, sk in self.items), timeout
            )


def _until_delivered(send: Callable[[], None], inbox: Inbox, payload: str) -> None:
    """Send until ``payload`` arrives: the first sends may precede the subscriber's declaration
    reaching the router.  Fails after WAIT_S seconds."""
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        send()
        if inbox.wait_for(payload, 0.25):
            return
    raise AssertionError(f"{payload!r} never delivered; got {inbox.payloads()}")


# --- the tools -----------------------------------------------------------------------------------


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _x509(path: Path, *args: str) -> str:
    return subprocess.run(
        ["openssl", "x509", "-in", str(path), "-noout", *args],
        capture_output=True, text=True, check=True,
    ).stdout


def test_make_certs_is_idempotent_and_gives_each_instrument_its_own_identity(
        tmp_path: Path) -> None:
    out = tmp_path / "tls"
    assert _make_certs(out, "A", "B").returncode == 0
    files = sorted(p.name for p in out.iterdir())
    for host in ("router", "ground", "edge-A", "edge-B"):
        assert f"{host}.pem" in files and f"{host}-key.pem" in files and f"{host}.password" in files
        assert f"CN = ii-{host}" in _x509(out / f"{host}.pem", "-subject")
        sans = _x509(out / f"{host}.pem", "-ext", "subjectAltName")
        assert "DNS:localhost" in sans and "IP Address:127.0.0.1" in sans
        subprocess.run(
            ["openssl", "verify", "-CAfile", str(out / "ca.pem"), str(out / f"{host}.pem")],
            check=True, capture_output=True,
        )
    assert "edge.pem" not in files  # no identity shared by every edge
    assert oct((out / "edge-A-key.pem").stat().st_mode & 0o777) == "0o600"
    users = (out / "users.txt").read_text().splitlines()
    assert users == [f"{r}:{_password(out, r)}" for r in ("router", "ground", "submitter",
                                                          "reader", "edge-A", "edge-B")]
    assert len({_password(out, r) for r in ("router", "ground", "edge-A", "edge-B")}) == 4
    assert (out / "instruments.txt").read_text().split() == ["A", "B"]

    before = {p.name: _sha(p) for p in out.iterdir()}
    assert _make_certs(out).returncode == 0  # the instruments of the first run are kept
    assert {p.name: _sha(p) for p in out.iterdir()} == before  # nothing re-issued

    done = _make_certs(out, "router=ground.lab.example,10.0.0.7", "C")
    assert done.returncode == 0, done.stderr
    after = {p.name: _sha(p) for p in out.iterdir()}
    changed = {name for name in after if after[name] != before.get(name)}
    assert changed == {"router.pem", "router.san", "ca.srl", "instruments.txt", "users.txt",
                       "edge-C.pem", "edge-C-key.pem", "edge-C.san", "edge-C.password"}
    sans = _x509(out / "router.pem", "-ext", "subjectAltName")
    assert "DNS:ground.lab.example" in sans and "IP Address:10.0.0.7" in sans
    assert (out / "instruments.txt").read_text().split() == ["A", "B", "C"]

    bad = _make_certs(out, "toaster=x")
    assert bad.returncode == 2 and "unknown host 'toaster'" in bad.stderr
    bad = _make_certs(out, "edge=not_a_name!")
    assert bad.returncode == 2 and "neither a DNS name nor an IP address" in bad.stderr
    bad = _make_certs(out, "lab/1")
    assert bad.returncode == 2 and "'lab/1' is not an instrument name" in bad.stderr
    bad = _make_certs(tmp_path / "none")
    assert bad.returncode == 2 and "name at least one instrument" in bad.stderr


def test_rendered_configs_hold_no_password_and_bind_each_edge_to_its_instrument(
        pki: Path, tmp_path: Path) -> None:
    out = tmp_path / "edge.json5"
    done = _render("edge", "--tls-dir", pki, "--instrument", "A", "--connect",
                   "tls/ground.lab.example:7447", "-o", out)
    assert done.returncode == 0, done.stderr
    text = out.read_text()
    code = [line for line in text.splitlines() if not line.lstrip().startswith("//")]
    assert not re.search(r"@[A-Z_]+@", "\n".join(code))
    config = zenoh.Config.from_json5(text)
    assert json.loads(config.get_json("connect/endpoints")) == ["tls/ground.lab.example:7447"]
    assert json.loads(config.get_json("transport/auth/usrpwd/user")) == "edge-A"
    assert json.loads(config.get_json("transport/link/tls/connect_certificate")) == str(
        pki / "edge-A.pem"
    )
    router = tmp_path / "router.json5"
    meshing = tmp_path / "meshing.json5"
    assert _render("router", "--tls-dir", pki, "--instrument", "A", "--instrument", "B",
                   "-o", router).returncode == 0
    assert _render("router", "--tls-dir", pki, "--instrument", "A", "--connect",
                   "tls/other.example:7447", "-o", meshing).returncode == 0
    ground = tmp_path / "ground.json5"
    assert _render("ground", "--tls-dir", pki, "--connect", "tls/localhost:7447",
                   "-o", ground).returncode == 0
    passwords = [_password(pki, r) for r in ("router", "ground", *(f"edge-{i}" for i in
                                                                   INSTRUMENTS))]
    for path in (out, router, meshing, ground):
        rendered = path.read_text()
        assert not any(pw in rendered for pw in passwords), path
        usrpwd = json.loads(zenoh.Config.from_json5(rendered).get_json("transport/auth/usrpwd"))
        assert usrpwd.get("password") in (None, ""), path
    # a router that does not mesh names no user; one that meshes names its user, no password
    plain = json.loads(zenoh.Config.from_file(str(router)).get_json("transport/auth/usrpwd"))
    assert plain["user"] is None and plain["dictionary_file"] == str(pki / "users.txt")
    mesh = json.loads(zenoh.Config.from_file(str(meshing)).get_json("transport/auth/usrpwd"))
    assert mesh["user"] == "router" and mesh["password"] == ""
    acl = json.loads(zenoh.Config.from_file(str(router)).get_json("access_control"))
    subjects = {s["id"]: s for s in acl["subjects"]}
    assert subjects["edge-A"]["cert_common_names"] == ["ii-edge-A"]  # both: CN and user
    assert subjects["edge-A"]["usernames"] == ["edge-A"]
    rules = {r["id"]: r for r in acl["rules"]}
    for rid in ("edge-A-produce-in", "edge-A-produce-out", "edge-A-consume-in",
                "edge-A-consume-out"):
        assert all(k.startswith("ii/A/") for k in rules[rid]["key_exprs"]), rules[rid]
    assert not any(k.startswith("ii/*") for r in rules.values() if r["id"].startswith("edge")
                   for k in r["key_exprs"])

    for args, message in (
        (["edge", "--instrument", "A", "--connect", "tcp/ground:7447"],
         "--connect: 'tcp/ground:7447' is not a TLS"),
        (["edge", "--instrument", "A"], "--connect: the edge needs the router's endpoint"),
        (["edge", "--connect", "tls/a:1"], "--instrument: the edge needs exactly one"),
        (["router"], "--instrument: the router needs the instruments"),
        (["router", "--instrument", "a/b"], "--instrument: 'a/b' is not a valid name"),
        (["ground", "--connect", "tls/a:1", "--listen", "tls/b:2"], "--listen: only the router"),
        (["router", "--instrument", "A", "--listen", "tls/0.0.0.0:99999"],
         "--listen: 'tls/0.0.0.0:99999'"),
    ):
        done = _render(*args, "--tls-dir", pki)
        assert done.returncode == 2 and message in done.stderr, (args, done.stderr)


# --- the right roles work ------------------------------------------------------------------------


def test_right_roles_exchange_commands_data_presence_and_queries(
    deployment: Deployment, open_client: Callable[..., zenoh.Session]
) -> None:
    mark = deployment.router.offset()
    ground = open_client("ground")
    edge = open_client("edge-lab")
    deployment.router.wait_log(r"Accepted TLS connection .* Common Name: ii-ground\.", mark)
    deployment.router.wait_log(r"Accepted TLS connection .* Common Name: ii-edge-lab\.", mark)

    commands, data, status, edge_alive, ground_alive, history = (Inbox() for _ in range(6))
    entities = [
        edge.declare_subscriber("ii/lab/cmd/**", commands),
        ground.declare_subscriber("ii/lab/data/**", data),
        ground.declare_subscriber("ii/*/status", status),
        ground.liveliness().declare_subscriber("ii/lab/alive/edge", edge_alive, history=True),
        edge.liveliness().declare_subscriber("ii/lab/alive/ground", ground_alive, history=True),
        ground.liveliness().declare_token("ii/lab/alive/ground"),
    ]

    def journal(query: zenoh.Query) -> None:
        with query:  # dropping the query ends it for the caller
            query.reply("ii/lab/query/journal", f"journal:{query.parameters}")

    entities.append(edge.declare_queryable("ii/lab/query/journal", journal))
    edge_token = edge.liveliness().declare_token("ii/lab/alive/edge")
    # zenoh.ext: the advanced publisher caches, the late advanced subscriber gets the history
    adv_pub = zext.declare_advanced_publisher(
        edge, "ii/lab/data/reading", cache=zext.CacheConfig(max_samples=8),
        publisher_detection=True,
    )
    entities.append(adv_pub)
    adv_pub.put("cached-before-subscriber")
    entities.append(zext.declare_advanced_subscriber(
        ground, "ii/lab/data/reading", history,
        history=zext.HistoryConfig(detect_late_publishers=True),
    ))
    try:
        _until_delivered(lambda: ground.put("ii/lab/cmd/measure", "measure 3 4"), commands,
                         "measure 3 4")
        _until_delivered(lambda: edge.put("ii/lab/data/reading", "reading 0.93"), data,
                         "reading 0.93")
        _until_delivered(lambda: edge.put("ii/lab/status", "ok"), status, "ok")
        assert history.wait_for("cached-before-subscriber")
        assert edge_alive.wait_kind("ii/lab/alive/edge", zenoh.SampleKind.PUT)
        assert ground_alive.wait_kind("ii/lab/alive/ground", zenoh.SampleKind.PUT)
        replies = [r.ok.payload.to_string() for r in
                   ground.get("ii/lab/query/journal?id=7", timeout=WAIT_S) if r.ok]
        assert replies == ["journal:id=7"]
        assert _alive(ground, "ii/*/alive/edge") == ["ii/lab/alive/edge"]
        edge_token.undeclare()  # the ground sees the edge go
        assert edge_alive.wait_kind("ii/lab/alive/edge", zenoh.SampleKind.DELETE)
    finally:
        for entity in reversed(entities):
            entity.undeclare()


def _alive(session: zenoh.Session, key: str) -> list[str]:
    """Return the live tokens matching ``key``, asking again until some come or WAIT_S passes
    (seen once in ~40 runs on a loaded machine: an empty answer right after the token was
    already delivered to a liveliness subscriber)."""
    deadline = time.monotonic() + WAIT_S
    while True:
        alive = [str(r.ok.key_expr) for r in session.liveliness().get(key, timeout=WAIT_S) if r.ok]
        if alive or time.monotonic() > deadline:
            return alive
        time.sleep(0.1)


# --- refused at the door -------------------------------------------------------------------------


def _refused(open_client: Callable[..., zenoh.Session], role: str, **edits: object) -> None:
    with pytest.raises(zenoh.ZError, match="Unable to connect"):
        open_client(role, timeout_ms=0, **edits)


def test_client_without_certificate_is_refused(
    deployment: Deployment, open_client: Callable[..., zenoh.Session]
) -> None:
    open_client("ground", timeout_ms=0)  # control: the same config with its certificate opens
    mark = deployment.router.offset()
    # enable_mtls false: a client that has no certificate to show (with enable_mtls true and no
    # certificate, zenoh fails before connecting, which would prove nothing about the router)
    _refused(open_client, "ground", transport__link__tls__enable_mtls=False,
             transport__link__tls__connect_certificate=None,
             transport__link__tls__connect_private_key=None)
    deployment.router.wait_log(r"zenoh_link_tls::unicast: peer sent no certificates", mark)


def test_client_with_certificate_of_another_ca_is_refused(
    deployment: Deployment, open_client: Callable[..., zenoh.Session], tmp_path: Path
) -> None:
    rogue = tmp_path / "rogue"  # same CN ii-ground, same password, but its own CA
    assert _make_certs(rogue, "lab").returncode == 0
    mark = deployment.router.offset()
    _refused(open_client, "ground",
             transport__link__tls__connect_certificate=str(rogue / "ground.pem"),
             transport__link__tls__connect_private_key=str(rogue / "ground-key.pem"))
    deployment.router.wait_log(
        r"zenoh_link_tls::unicast: invalid peer certificate: (UnknownIssuer|BadSignature)", mark
    )


def test_plain_tcp_client_is_refused(
    deployment: Deployment, open_client: Callable[..., zenoh.Session]
) -> None:
    mark = deployment.router.offset()
    _refused(open_client, "ground", connect__endpoints=[f"tcp/127.0.0.1:{deployment.port}"],
             transport__link__protocols=["tcp"])
    deployment.router.wait_log(r"zenoh_link_tls::unicast: received corrupt message", mark)


@pytest.mark.parametrize(
    ("credentials", "reason"),
    [
        ({"password": "not-the-password"}, r"UsrPwd extension - Recv OpenSyn\. Invalid password"),
        ({"user": "mallory"}, r"UsrPwd extension - Recv OpenSyn\. Invalid user\."),
        ({"user": None, "password": None}, r"UsrPwd extension - Recv InitSyn\. Expected extension"),
    ],
    ids=["wrong-password", "unknown-user", "no-credentials"],
)
def test_client_with_wrong_password_is_refused(
    deployment: Deployment, open_client: Callable[..., zenoh.Session],
    credentials: dict[str, str | None], reason: str,
) -> None:
    mark = deployment.router.offset()
    _refused(open_client, "ground",
             **{f"transport__auth__usrpwd__{k}": v for k, v in credentials.items()})
    # TLS passed (the certificate is good), then the password check refused the session
    accepted = deployment.router.wait_log(r"Accepted TLS connection .* Common Name: ii-ground\.",
                                          mark)
    deployment.router.wait_log(reason, mark + len(accepted.string[: accepted.end()].encode()))


# --- refused by role -----------------------------------------------------------------------------


def _denied(router: RouterProcess, mark: int, session: zenoh.Session, identity: str,
            key: str) -> None:
    """Assert the router's ACL refused ``session``'s put on ``key`` (logged after ``mark``) and
    knows that session by ``identity`` (certificate CN and user name)."""
    zid = re.escape(str(session.info.zid()))
    router.wait_log(rf"{zid}( on \S+)? is unauthorized to Put \(ingress\) on {re.escape(key)}\b",
                    mark)
    router.wait_log(rf"{zid} on \S*{identity}", 0)


def test_wrong_role_cannot_publish_commands_or_data(
    deployment: Deployment, open_client: Callable[..., zenoh.Session]
) -> None:
    router = deployment.router
    ground, edge = open_client("ground"), open_client("edge-x")
    other_edge, other_ground = open_client("edge-x"), open_client("ground")
    commands, data = Inbox(), Inbox()
    subs = [edge.declare_subscriber("ii/x/cmd/**", commands),
            ground.declare_subscriber("ii/x/data/**", data)]
    try:
        _until_delivered(lambda: other_ground.put("ii/x/cmd/measure", "from ground"), commands,
                         "from ground")
        _until_delivered(lambda: other_edge.put("ii/x/data/reading", "from edge"), data,
                         "from edge")
        mark = router.offset()
        other_edge.put("ii/x/cmd/measure", "from edge: forged command")
        other_ground.put("ii/x/data/reading", "from ground: forged reading")
        edge_identity = r"CertCommonName\(ii-edge-x\)\+Username\(edge-x\)"
        ground_identity = r"CertCommonName\(ii-ground\)\+Username\(ground\)"
        _denied(router, mark, other_edge, edge_identity, "ii/x/cmd/measure")
        _denied(router, mark, other_ground, ground_identity, "ii/x/data/reading")
        # the legitimate ones, sent after the forged ones, still come through
        _until_delivered(lambda: other_ground.put("ii/x/cmd/measure", "again"), commands, "again")
        _until_delivered(lambda: other_edge.put("ii/x/data/reading", "again"), data, "again")
        time.sleep(SETTLE_S)
        assert "from edge: forged command" not in commands.payloads()
        assert "from ground: forged reading" not in data.payloads()
    finally:
        for sub in subs:
            sub.undeclare()


def test_certificate_and_user_of_different_roles_get_no_role(
    deployment: Deployment, open_client: Callable[..., zenoh.Session]
) -> None:
    """A ground certificate with the edge's user and password passes TLS and the password
    check, but the ACL needs both to name the same role: this session may do nothing."""
    router = deployment.router
    mark = router.offset()
    mixed = open_client("ground", transport__auth__usrpwd__user="edge-m",
                        transport__auth__usrpwd__password=_password(deployment.pki, "edge-m"))
    zid = re.escape(str(mixed.info.zid()))
    router.wait_log(r"Accepted TLS connection .* Common Name: ii-ground\.", mark)
    router.wait_log(rf"{zid} did not match any configured ACL subject\. "
                    r"Default permission `Deny` will be applied on all messages", mark)
    ground, edge = open_client("ground"), open_client("edge-m")
    commands, data, stolen = Inbox(), Inbox(), Inbox()
    subs = [edge.declare_subscriber("ii/m/cmd/**", commands),
            ground.declare_subscriber("ii/m/data/**", data),
            mixed.declare_subscriber("ii/m/data/**", stolen)]
    try:
        mixed.put("ii/m/cmd/measure", "mixed command")
        mixed.put("ii/m/data/reading", "mixed reading")
        _until_delivered(lambda: ground.put("ii/m/cmd/measure", "real command"), commands,
                         "real command")
        _until_delivered(lambda: edge.put("ii/m/data/reading", "real reading"), data,
                         "real reading")
        time.sleep(SETTLE_S)
        assert commands.payloads().count("mixed command") == 0
        assert data.payloads().count("mixed reading") == 0
        # its subscription was refused too (it only sees its own put, delivered in-session)
        assert "real reading" not in stolen.payloads()
    finally:
        for sub in subs:
            sub.undeclare()


def test_an_instruments_edge_can_neither_read_another_instruments_commands_nor_publish_its_data(
    deployment: Deployment, open_client: Callable[..., zenoh.Session]
) -> None:
    """Instrument A's edge (CN=ii-edge-A, user edge-A) subscribes to B's commands and publishes
    B's readings and status: the ground's commands to B reach B's edge only, and the router
    refuses A's puts on B's keys (its log names A's identity); A's own traffic still flows."""
    router = deployment.router
    ground = open_client("ground")
    edge_a, edge_b = open_client("edge-A"), open_client("edge-B")
    commands_b, stolen, data_b, data_a = Inbox(), Inbox(), Inbox(), Inbox()
    mark = router.offset()
    subs = [edge_b.declare_subscriber("ii/B/cmd/**", commands_b),
            edge_a.declare_subscriber("ii/B/cmd/**", stolen),
            ground.declare_subscriber("ii/B/data/**", data_b),
            ground.declare_subscriber("ii/A/data/**", data_a)]
    try:
        zid_a = re.escape(str(edge_a.info.zid()))
        # A's subscription to B's commands is refused at the router (ingress)
        router.wait_log(rf"{zid_a}( on \S+)? is unauthorized to Declare Subscriber \(ingress\) "
                        r"on ii/B/cmd/\*\*", mark)
        for i in range(10):
            _until_delivered(lambda i=i: ground.put("ii/B/cmd/measure", f"B command {i}"),
                             commands_b, f"B command {i}")
        mark = router.offset()
        for i in range(40):
            edge_a.put("ii/B/data/reading", f"forged B reading {i}")
        edge_a.put("ii/B/status", "forged B status")
        _denied(router, mark, edge_a, r"CertCommonName\(ii-edge-A\)\+Username\(edge-A\)",
                "ii/B/data/reading")
        _until_delivered(lambda: edge_b.put("ii/B/data/reading", "real B reading"), data_b,
                         "real B reading")
        _until_delivered(lambda: edge_a.put("ii/A/data/reading", "real A reading"), data_a,
                         "real A reading")
        time.sleep(SETTLE_S)
        assert stolen.payloads() == []  # 0 of 10 of B's commands reached A's edge
        assert not [p for p in data_b.payloads() if p.startswith("forged")]  # 0 of 40
    finally:
        for sub in subs:
            sub.undeclare()


CLIENT_SCRIPT = """
import json
import sys
import zenoh
zenoh.init_log_from_env_or("warn")
config = zenoh.Config.from_file(sys.argv[1])
config.insert_json5("connect/timeout_ms", "0")
config.insert_json5("connect/endpoints", sys.argv[2])
config.insert_json5("transport/auth/usrpwd/password", json.dumps(sys.argv[3]))
try:
    zenoh.open(config).close()
except zenoh.ZError:
    sys.exit(3)
"""


def test_client_refuses_a_router_under_a_name_not_in_its_certificate(
    deployment: Deployment,
) -> None:
    """The client checks the router's certificate names: the same router, reached at an
    address its certificate does not name, is refused by the client (its own log says why)."""
    def connect(host: str) -> subprocess.CompletedProcess[str]:
        endpoints = json.dumps([f"tls/{host}:{deployment.port}"])
        return subprocess.run(
            [sys.executable, "-c", CLIENT_SCRIPT, str(deployment.configs["ground"]), endpoints,
             _password(deployment.pki, "ground")],
            capture_output=True, text=True, timeout=60, env=dict(os.environ, RUST_LOG="warn"),
        )

    assert connect("127.0.0.1").returncode == 0  # control: a name in the certificate
    refused = connect("127.0.0.2")
    assert refused.returncode == 3, refused.stdout + refused.stderr
    log = _ANSI.sub("", refused.stdout + refused.stderr)
    assert 'invalid peer certificate: certificate not valid for name "127.0.0.2"' in log, log


def test_client_refuses_a_router_of_another_ca(
    deployment: Deployment, tmp_path: Path
) -> None:
    """A rogue router (its own CA, the same names) cannot pose as ours: the client checks it."""
    rogue = tmp_path / "rogue"
    assert _make_certs(rogue, "lab").returncode == 0
    port = _free_port()
    config = tmp_path / "rogue-router.json5"
    done = _render("router", "--tls-dir", rogue, "--listen", f"tls/127.0.0.1:{port}",
                   *_instruments("lab"), "-o", config)
    assert done.returncode == 0, done.stderr
    router = RouterProcess(config, tmp_path / "rogue-router.log")
    try:
        refused = subprocess.run(
            [sys.executable, "-c", CLIENT_SCRIPT, str(deployment.configs["ground"]),
             json.dumps([f"tls/localhost:{port}"]), _password(deployment.pki, "ground")],
            capture_output=True, text=True, timeout=60, env=dict(os.environ, RUST_LOG="warn"),
        )
        assert refused.returncode == 3, refused.stdout + refused.stderr
        log = _ANSI.sub("", refused.stdout + refused.stderr)
        assert re.search(r"invalid peer certificate: (UnknownIssuer|BadSignature)", log), log
        router.wait_log(r"zenoh_link_tls::unicast: received fatal alert: UnknownCA", 0)
    finally:
        router.stop()


# --- a router per site ---------------------------------------------------------------------------


def test_site_router_meshes_with_the_ground_router_and_enforces_roles(
    pki: Path, tmp_path: Path
) -> None:
    """Ground on router A, edges on router B, an ``ii router`` that connects to A as the user
    `router` with the router certificate and its password from ``--password-file``: commands and
    data cross the mesh; B refuses an edge's forged command; and B's log, with zenoh's config
    target at DEBUG, never holds its password -- whereas a plain zenoh router given the same
    password in its config (as ``zenohd`` would be) logs it (the control)."""
    port_a, port_b, port_c = _free_port(), _free_port(), _free_port()
    configs = {}
    for name, role, where in (
        ("A", "router", ["--listen", f"tls/127.0.0.1:{port_a}", *_instruments("site")]),
        ("B", "router", ["--listen", f"tls/127.0.0.1:{port_b}", "--connect",
                         f"tls/localhost:{port_a}", *_instruments("site")]),
        ("C", "router", ["--listen", f"tls/127.0.0.1:{port_c}", "--connect",
                         f"tls/localhost:{port_a}", *_instruments("site")]),
        ("ground", "ground", ["--connect", f"tls/localhost:{port_a}"]),
        ("edge-site", "edge", ["--connect", f"tls/localhost:{port_b}", *_instruments("site")]),
    ):
        configs[name] = tmp_path / f"{name}.json5"
        done = _render(role, "--tls-dir", pki, *where, "-o", configs[name])
        assert done.returncode == 0, done.stderr
    password = _password(pki, "router")
    verbose = ROUTER_LOG_FILTER + ",zenoh::api::session=trace"
    routers: list[RouterProcess] = []
    sessions: list[zenoh.Session] = []
    subs: list[object] = []
    try:
        routers.append(RouterProcess(configs["A"], tmp_path / "A.log"))
        routers.append(RouterProcess(configs["B"], tmp_path / "B.log", ii=True,
                                     password_file=pki / "router.password", log_filter=verbose))
        router_a, router_b = routers
        router_a.wait_log(r"Accepted TLS connection .* Common Name: ii-router\.", 0)
        for role in ("ground", "edge-site", "edge-site"):
            sessions.append(zenoh.open(_client_config(configs[role], 5000, {},
                                                      _password(pki, role))))
        ground, edge, forger = sessions
        commands, data = Inbox(), Inbox()
        subs += [edge.declare_subscriber("ii/site/cmd/**", commands),
                 ground.declare_subscriber("ii/site/data/**", data)]
        _until_delivered(lambda: ground.put("ii/site/cmd/measure", "across"), commands, "across")
        _until_delivered(lambda: edge.put("ii/site/data/reading", "back"), data, "back")
        mark = router_b.offset()
        forger.put("ii/site/cmd/measure", "forged at the site")
        _denied(router_b, mark, forger,
                r"CertCommonName\(ii-edge-site\)\+Username\(edge-site\)", "ii/site/cmd/measure")
        _until_delivered(lambda: ground.put("ii/site/cmd/measure", "after"), commands, "after")
        time.sleep(SETTLE_S)
        assert "forged at the site" not in commands.payloads()
        assert "did not match any configured ACL subject" not in router_a.text() + router_b.text()
        assert password not in router_b.text()
        assert "UsrPwd" in router_b.text() or "usrpwd" in router_b.text().lower()  # it logged
        # the control: the plain zenoh router, the password in its config, logs it
        routers.append(RouterProcess(configs["C"], tmp_path / "C.log",
                                     password_file=pki / "router.password", log_filter=verbose))
        routers[-1].wait_log(re.escape(password), 0)
    finally:
        for sub in subs:
            sub.undeclare()  # type: ignore[attr-defined]
        for session in reversed(sessions):
            session.close()
        for router in reversed(routers):
            router.stop()


# --- a whole mission through the secured router --------------------------------------------------


@pytest.mark.slow
def test_mission_runs_through_the_secured_router(pki: Path, tmp_path: Path) -> None:
    """`ii router` and `ii edge` (as `python -m ground.cli.router` / `python -m edge`) with the
    rendered configs, and the ground's Zenoh runtime in this process: a short mission gets every
    reading over TLS, passwords and access control, one round trip each."""
    from ground.mission.config import MissionConfig
    from ground.mission.loop import run_mission
    from ground.remote.runtime import ZenohReadingSource

    port = _free_port()
    configs = {}
    for role, where in (("router", ["--listen", f"tls/127.0.0.1:{port}",
                                    *_instruments("secure")]),
                        ("ground", ["--connect", f"tls/localhost:{port}"]),
                        ("edge", ["--connect", f"tls/localhost:{port}",
                                  *_instruments("secure")])):
        configs[role] = tmp_path / f"{role}.json5"
        done = _render(role, "--tls-dir", pki, *where, "-o", configs[role])
        assert done.returncode == 0, done.stderr
    procs: list[subprocess.Popen[bytes]] = []
    session = None
    try:
        router = subprocess.Popen(
            [sys.executable, "-m", "ground.cli.router", "--config", str(configs["router"])],
            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
        )
        procs.append(router)
        sel = selectors.DefaultSelector()
        sel.register(router.stdout, selectors.EVENT_READ)
        assert sel.select(20), "ii router printed nothing within 20 s"
        sel.close()
        ready = router.stdout.readline().decode(errors="replace")
        assert ready.startswith("router ready"), ready
        with open(tmp_path / "edge.log", "wb") as edge_log:
            procs.append(subprocess.Popen(
                [sys.executable, "-m", "edge", "--config", str(configs["edge"]),
                 "--password-file", str(pki / "edge-secure.password"),
                 "--instrument", "secure", "--journal", str(tmp_path / "edge.journal"),
                 "--scene", "circle:12,17,4", "--seed", "1"],
                cwd=REPO, stdout=edge_log, stderr=subprocess.STDOUT,
            ))
        session = zenoh.open(_client_config(configs["ground"], 10000, {},
                                            _password(pki, "ground")))
        with ZenohReadingSource(session, "secure", "secure-m1", edge_wait_s=30,
                                timeout_s=60) as source:
            assert source.edge_alive, (tmp_path / "edge.log").read_text()
            config = MissionConfig(max_measurements=4, n_live=40, seed=3,
                                   compare_models=("circle",))
            result = run_mission(config, source)
            stats = source.stats
        assert len(result.measurements) == 4
        assert stats.readings == 4 and stats.rejected == 0 and stats.duplicates == 0
    finally:
        if session is not None:
            session.close()
        for proc in reversed(procs):
            proc.terminate()
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=10)
            if proc.stdout:
                proc.stdout.close()


def test_a_submitter_may_submit_and_a_reader_may_only_read_the_fleet(
    deployment: Deployment, open_client: Callable[..., zenoh.Session]
) -> None:
    """The fleet's records (ground/remote/pool.py) through the secured router: a submitter
    (CN=ii-submitter, user submitter) puts a submission that a pool worker's replica keeps; a
    reader (CN=ii-reader) reads it back but may neither submit nor command an arm."""
    from ground.remote.pool import FleetBook, Submission, fetch_records

    def as_identity(who: str) -> zenoh.Session:
        pki = deployment.pki
        return open_client("ground", transport__link__tls__connect_certificate=str(
            pki / f"{who}.pem"), transport__link__tls__connect_private_key=str(
            pki / f"{who}-key.pem"), transport__auth__usrpwd__user=who,
            transport__auth__usrpwd__password=_password(pki, who))

    router = deployment.router
    worker = open_client("ground")
    book = FleetBook()
    entities = [worker.declare_subscriber("ii/*/fleet/**", book.on_sample),
                worker.declare_queryable("ii/*/fleet/**", book.on_query)]
    submitter, reader = as_identity("submitter"), as_identity("reader")
    commands = Inbox()
    entities.append(open_client("edge-x").declare_subscriber("ii/x/cmd/**", commands))

    def sub(mid: str) -> Submission:
        return Submission(mission_id=mid, instrument="x", config={}, nonce="0" * 32,
                          submitted=time.time())

    try:
        deadline = time.monotonic() + WAIT_S
        while "ok1" not in book.missions:
            assert time.monotonic() < deadline, "the submitter's record never reached the worker"
            submitter.put("ii/x/fleet/mission/ok1", sub("ok1").to_bytes())
            time.sleep(0.25)
        seen = FleetBook()
        deadline = time.monotonic() + WAIT_S
        while "ok1" not in seen.missions:  # the reader reads it through the worker's replica
            assert time.monotonic() < deadline, "the reader got no record"
            fetch_records(reader, seen, timeout_s=1.0)
        mark = router.offset()
        reader.put("ii/x/fleet/mission/evil", sub("evil").to_bytes())
        reader.put("ii/x/cmd/measure", b"from a reader")
        submitter.put("ii/x/cmd/measure", b"from a submitter")
        _denied(router, mark, reader, r"CertCommonName\(ii-reader\)\+Username\(reader\)",
                "ii/x/fleet/mission/evil")
        _denied(router, mark, submitter,
                r"CertCommonName\(ii-submitter\)\+Username\(submitter\)", "ii/x/cmd/measure")
        time.sleep(SETTLE_S)
        assert "evil" not in book.missions
        assert not commands.payloads()
    finally:
        for e in entities:
            e.undeclare()
