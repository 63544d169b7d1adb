"""Userspace link emulator: two host network namespaces joined through a lossy, slow middle.

This machine's kernel has no ``netem`` qdisc, so the bad link is emulated in userspace::

    [ns <prefix>-NAME-ground]           [ns <prefix>-NAME-mid]             [ns <prefix>-NAME-edge]
      link0 10.77.0.1/24 ==veth== to-ground  <-forwarder->  to-edge ==veth== link0 10.77.0.2/24

Both hosts sit on one private /24 (the middle has no address at all); every Ethernet frame a host
sends, ARP included, reaches the middle namespace, where a forwarder process reads it from an
``AF_PACKET`` raw socket and writes it to the other veth after applying, for each direction
independently: a scheduled outage or a runtime cut (frame dropped), random loss (Bernoulli,
seeded), a rate limit (a FIFO bottleneck of ``rate_bytes_s`` bytes/s with a tail-drop queue of
``queue_bytes`` bytes), then a one-way propagation delay of ``delay_s`` seconds plus normal jitter
of standard deviation ``jitter_s`` seconds (clipped at zero; frames keep their order unless
``reorder``).  NIC offloads are switched off on every veth so frames never exceed the MTU and
carry finished checksums.  Nothing is routed anywhere else: the namespaces have no default route.

Use it as a context manager (teardown kills every process started in the namespaces, stops the
forwarder and deletes the namespaces, also when the body raises)::

    with LinkEmulator(delay_s=0.25, loss=0.1) as link:
        listen = f"tcp/{link.addr('ground')}:7447"
        router = link.popen("ground", ["ii", "router", "--listen", listen])
        link.outage(5.0)                       # cut both directions for 5 s, now
        print(link.stats()["ground->edge"].lost)

The forwarder runs as ``python -m sim.link forward --state-dir DIR`` and enters the middle
namespace itself; a UNIX socket ``DIR/control.sock`` takes JSON-line commands (stats, cut,
restore, outage, set, stop).  If the process that made the link dies without tearing it down, the
forwarder notices within 0.5 s and tears the link down itself; :func:`cleanup_stale` removes any
leftovers of dead owners.  Needs root.
"""

from __future__ import annotations

import atexit
import dataclasses
import gc
import heapq
import ipaddress
import json
import os
import random
import re
import secrets
import select
import shutil
import signal
import socket
import struct
import subprocess
import sys
import time
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sim.link import netns

PREFIX = "iilink"
RUN_DIR = Path(os.environ.get("II_LINK_RUN_DIR", "/run/ii-link"))
HOST_IFACE = "link0"
DEFAULT_HOSTS = ("ground", "edge")
DEFAULT_SUBNET = "10.77.0.0/24"
_HOST_RE = re.compile(r"^[a-z][a-z0-9]{0,11}$")
_NAME_RE = re.compile(r"^[a-z0-9][a-z0-9_]{0,23}$")

ETH_P_ALL = 0x0003
SOL_PACKET = 263
PACKET_STATISTICS = 6
PACKET_IGNORE_OUTGOING = 23
PACKET_OUTGOING = 4
SO_RCVBUFFORCE = 33
SO_SNDBUFFORCE = 32
ETH_OVERHEAD = 18  # Ethernet header (14) plus one VLAN tag (4): largest frame is MTU + this


# --------------------------------------------------------------------------- profile and stats


@dataclass(frozen=True)
class LinkProfile:
    """How one direction of the link misbehaves.

    delay_s: one-way propagation delay, seconds.
    jitter_s: standard deviation of a normal variation added to ``delay_s``, seconds (the total
        delay is clipped at 0; frames are not reordered unless ``reorder``).
    loss: probability in [0, 1) that a frame is dropped (independently per frame).
    rate_bytes_s: bottleneck rate in bytes per second of Ethernet frame (header included), or
        None for no limit.  Frames wait in a FIFO queue for the bottleneck.
    queue_bytes: bottleneck queue capacity in bytes (tail drop); None = half a second of traffic
        at ``rate_bytes_s`` (at least 16 KiB).  Ignored without a rate.
    outages: scheduled outages as (start_s, duration_s) pairs, seconds after the link came up;
        frames entering during an outage are dropped (frames already in flight still arrive).
    reorder: let jitter reorder frames (netem style) instead of keeping them in order.
    """

    delay_s: float = 0.0
    jitter_s: float = 0.0
    loss: float = 0.0
    rate_bytes_s: float | None = None
    queue_bytes: int | None = None
    outages: tuple[tuple[float, float], ...] = ()
    reorder: bool = False

    def __post_init__(self) -> None:
        for name in ("delay_s", "jitter_s"):
            v = getattr(self, name)
            if not isinstance(v, int | float) or not v >= 0 or v != v or v == float("inf"):
                raise ValueError(f"{name} must be a finite number of seconds >= 0, got {v!r}")
        if not isinstance(self.loss, int | float) or not 0 <= self.loss < 1:
            raise ValueError(f"loss must be a fraction in [0, 1), got {self.loss!r}")
        if self.rate_bytes_s is not None and not (
            isinstance(self.rate_bytes_s, int | float) and 0 < self.rate_bytes_s < float("inf")
        ):
            raise ValueError(f"rate_bytes_s must be > 0 bytes/s or None, got {self.rate_bytes_s!r}")
        if self.queue_bytes is not None and not (
            isinstance(self.queue_bytes, int) and self.queue_bytes >= 1
        ):
            raise ValueError(
                f"queue_bytes must be a positive integer or None, got {self.queue_bytes!r}"
            )
        outages = []
        for item in self.outages:
            try:
                start, dur = (float(x) for x in item)
            except (TypeError, ValueError):
                raise ValueError(
                    f"outages must be (start_s, duration_s) pairs, got {item!r}"
                ) from None
            if not (start >= 0 and dur > 0):
                raise ValueError(f"outages: need start_s >= 0 and duration_s > 0, got {item!r}")
            outages.append((start, dur))
        object.__setattr__(self, "outages", tuple(outages))

    @property
    def queue_limit_bytes(self) -> float:
        """Bottleneck queue capacity in bytes actually used (infinite without a rate)."""
        if self.rate_bytes_s is None:
            return float("inf")
        if self.queue_bytes is not None:
            return float(self.queue_bytes)
        return max(16384.0, 0.5 * self.rate_bytes_s)

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form (lists for the outages)."""
        d = dataclasses.asdict(self)
        d["outages"] = [list(o) for o in self.outages]
        return d

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> LinkProfile:
        """Inverse of :meth:`to_dict`; unknown keys raise ValueError naming them."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown link profile field(s): {', '.join(sorted(unknown))}")
        d = dict(d)
        if "outages" in d:
            d["outages"] = tuple(tuple(o) for o in d["outages"])
        return cls(**d)


STAT_FIELDS = (
    "rx_frames",  # frames that entered this direction
    "rx_bytes",
    "tx_frames",  # frames delivered to the far host
    "tx_bytes",
    "lost",  # dropped by random loss
    "outage_drops",  # dropped because the direction was down (outage or cut)
    "queue_drops",  # dropped because the bottleneck queue was full
    "oversize_drops",  # frames larger than MTU + 18 bytes (offloads not off?)
    "send_errors",  # the kernel refused to take a frame on the far veth
    "socket_drops",  # frames the kernel dropped before the forwarder read them
)


@dataclass(frozen=True)
class DirectionStats:
    """Counters of one direction (frames and bytes since the link came up) and its state."""

    rx_frames: int = 0
    rx_bytes: int = 0
    tx_frames: int = 0
    tx_bytes: int = 0
    lost: int = 0
    outage_drops: int = 0
    queue_drops: int = 0
    oversize_drops: int = 0
    send_errors: int = 0
    socket_drops: int = 0
    in_flight: int = 0
    down: bool = False
    profile: LinkProfile = field(default_factory=LinkProfile)

    @property
    def dropped(self) -> int:
        """All frames dropped on purpose or by accident."""
        return (
            self.lost
            + self.outage_drops
            + self.queue_drops
            + self.oversize_drops
            + self.send_errors
            + self.socket_drops
        )

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> DirectionStats:
        """Build from the forwarder's JSON reply."""
        kw = {k: int(d.get(k, 0)) for k in STAT_FIELDS}
        return cls(
            **kw,
            in_flight=int(d.get("in_flight", 0)),
            down=bool(d.get("down", False)),
            profile=LinkProfile.from_dict(d.get("profile", {})),
        )


# --------------------------------------------------------------------------- forwarder process


class _Direction:
    """One direction of the forwarder: ingress policy, delay line, egress."""

    def __init__(
        self, name: str, profile: LinkProfile, seed: str, tx: socket.socket, max_frame: int,
        t0: float,
    ) -> None:
        self.name = name
        self.tx = tx
        self.max_frame = max_frame
        self.t0 = t0
        self.rng = random.Random(seed)
        self.heap: list[tuple[float, int, bytes]] = []
        self.seq = 0
        self.tx_free = 0.0  # time the bottleneck finishes its queue, monotonic seconds
        self.last_t = 0.0  # latest scheduled delivery, for in-order delivery
        self.cut = False
        self.cut_until = 0.0
        self.stats = dict.fromkeys(STAT_FIELDS, 0)
        self.set_profile(profile)

    def set_profile(self, profile: LinkProfile) -> None:
        self.profile = profile
        self.windows = [(self.t0 + s, self.t0 + s + d) for s, d in profile.outages]
        self.queue_limit = profile.queue_limit_bytes

    def is_down(self, now: float) -> bool:
        if self.cut or now < self.cut_until:
            return True
        return any(a <= now < b for a, b in self.windows)

    def ingress(self, frame: bytes, now: float) -> None:
        st = self.stats
        n = len(frame)
        st["rx_frames"] += 1
        st["rx_bytes"] += n
        if n > self.max_frame:
            st["oversize_drops"] += 1
            return
        if self.is_down(now):
            st["outage_drops"] += 1
            return
        p = self.profile
        if p.loss and self.rng.random() < p.loss:
            st["lost"] += 1
            return
        depart = now
        if p.rate_bytes_s:
            backlog_s = self.tx_free - now
            if backlog_s < 0.0:
                backlog_s = 0.0
            if backlog_s * p.rate_bytes_s + n > self.queue_limit:
                st["queue_drops"] += 1
                return
            depart = self.tx_free = now + backlog_s + n / p.rate_bytes_s
        delay = p.delay_s
        if p.jitter_s:
            delay = max(0.0, self.rng.gauss(delay, p.jitter_s))
        t = depart + delay
        if not p.reorder:
            if t < self.last_t:
                t = self.last_t
            self.last_t = t
        self.seq += 1
        heapq.heappush(self.heap, (t, self.seq, frame))

    def egress(self, now: float) -> None:
        heap = self.heap
        st = self.stats
        while heap and heap[0][0] <= now:
            frame = heapq.heappop(heap)[2]
            try:
                self.tx.send(frame)
            except OSError:
                st["send_errors"] += 1
                continue
            st["tx_frames"] += 1
            st["tx_bytes"] += len(frame)

    def report(self, now: float) -> dict[str, Any]:
        return {
            **self.stats,
            "in_flight": len(self.heap),
            "down": self.is_down(now),
            "profile": self.profile.to_dict(),
        }


def available_congestion() -> tuple[str, ...]:
    """The TCP congestion controls this kernel has (``net.ipv4.tcp_available_congestion_control``;
    empty where it cannot be read)."""
    try:
        text = Path("/proc/sys/net/ipv4/tcp_available_congestion_control").read_text()
    except OSError:
        return ()
    return tuple(text.split())


def _open_packet_socket(ifname: str) -> socket.socket:
    """Raw socket that receives every frame arriving on ``ifname`` and sends frames out of it."""
    s = socket.socket(socket.AF_PACKET, socket.SOCK_RAW, 0)  # receives nothing until bound
    try:
        s.setsockopt(SOL_PACKET, PACKET_IGNORE_OUTGOING, 1)
    except OSError:
        pass  # older kernels: outgoing frames are skipped by their pkttype instead
    for force, plain in ((SO_RCVBUFFORCE, socket.SO_RCVBUF), (SO_SNDBUFFORCE, socket.SO_SNDBUF)):
        try:
            s.setsockopt(socket.SOL_SOCKET, force, 8 << 20)
        except OSError:
            s.setsockopt(socket.SOL_SOCKET, plain, 8 << 20)
    s.bind((ifname, ETH_P_ALL))
    s.setblocking(False)
    return s


def _socket_drops(s: socket.socket) -> int:
    """Frames the kernel dropped on ``s`` since the last call (the counter resets on read)."""
    try:
        _packets, drops = struct.unpack("II", s.getsockopt(SOL_PACKET, PACKET_STATISTICS, 8))
    except OSError:
        return 0
    return drops


class _Stop(Exception):
    pass


def _raise_stop(signum: int, frame: object) -> None:
    raise _Stop()


def run_forwarder(state_dir: Path) -> int:
    """Body of the forwarder process; returns the exit code."""
    cfg = json.loads((state_dir / "forwarder.json").read_text())
    name = cfg["name"]
    owner_pid, owner_start = cfg.get("owner_pid"), cfg.get("owner_start")
    netns.setns(cfg["mid_netns"])  # single-threaded: the whole process moves
    ifaces = cfg["ifaces"]
    socks = [_open_packet_socket(i) for i in ifaces]
    max_frame = int(cfg["mtu"]) + ETH_OVERHEAD
    t0 = time.monotonic()
    dirs: list[_Direction] = []
    for k, dcfg in enumerate(cfg["directions"]):
        dirs.append(
            _Direction(
                dcfg["name"],
                LinkProfile.from_dict(dcfg["profile"]),
                f"{cfg['seed']}:{k}",
                socks[1 - k],
                max_frame,
                t0,
            )
        )
    by_name = {d.name: d for d in dirs}
    rx_dir = {socks[0].fileno(): dirs[0], socks[1].fileno(): dirs[1]}
    rx_sock = {socks[0].fileno(): socks[0], socks[1].fileno(): socks[1]}

    ctl_path = state_dir / "control.sock"
    try:
        ctl_path.unlink()
    except FileNotFoundError:
        pass
    ctl = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    ctl.bind(str(ctl_path))
    ctl.listen(16)
    ctl.setblocking(False)

    def select_dirs(names: Iterable[str] | None) -> list[_Direction]:
        if names is None:
            return dirs
        out = []
        for n in names:
            if n not in by_name:
                raise ValueError(f"unknown direction {n!r}; have {', '.join(by_name)}")
            out.append(by_name[n])
        return out

    def handle(req: dict[str, Any]) -> dict[str, Any]:
        op = req.get("op")
        now = time.monotonic()
        if op == "ping":
            return {"ok": True, "pid": os.getpid(), "uptime_s": now - t0}
        if op == "stats":
            for d, s in zip(dirs, socks, strict=True):
                d.stats["socket_drops"] += _socket_drops(s)  # kernel resets on read
            return {
                "ok": True,
                "uptime_s": now - t0,
                "directions": {d.name: d.report(now) for d in dirs},
            }
        if op == "cut":
            for d in select_dirs(req.get("directions")):
                d.cut = True
            return {"ok": True}
        if op == "restore":
            for d in select_dirs(req.get("directions")):
                d.cut = False
                d.cut_until = 0.0
            return {"ok": True}
        if op == "outage":
            seconds = float(req["seconds"])
            if not seconds > 0:
                raise ValueError(f"seconds must be > 0, got {seconds!r}")
            for d in select_dirs(req.get("directions")):
                d.cut_until = max(d.cut_until, now + seconds)
            return {"ok": True, "until_uptime_s": now - t0 + seconds}
        if op == "set":
            changes = dict(req.get("profile", {}))
            for d in select_dirs(req.get("directions")):
                merged = {**d.profile.to_dict(), **changes}
                d.set_profile(LinkProfile.from_dict(merged))
            return {"ok": True}
        if op == "stop":
            raise _Stop()
        raise ValueError(f"unknown op {op!r}")

    def serve_control() -> None:
        try:
            conn, _ = ctl.accept()
        except BlockingIOError:
            return
        with conn:
            conn.settimeout(1.0)
            data = b""
            try:
                while not data.endswith(b"\n") and len(data) < 65536:
                    chunk = conn.recv(4096)
                    if not chunk:
                        break
                    data += chunk
                try:
                    reply = handle(json.loads(data or b"{}"))
                except _Stop:
                    conn.sendall(b'{"ok": true}\n')
                    raise
                except (ValueError, KeyError, TypeError) as exc:
                    reply = {"ok": False, "error": str(exc)}
                conn.sendall(json.dumps(reply).encode() + b"\n")
            except OSError:
                pass

    signal.signal(signal.SIGTERM, _raise_stop)
    signal.signal(signal.SIGINT, _raise_stop)
    print(f"forwarder {name} pid {os.getpid()} up: {' <-> '.join(ifaces)}", flush=True)
    gc.collect()
    gc.freeze()
    fds = [socks[0].fileno(), socks[1].fileno(), ctl.fileno()]
    ctl_fd = ctl.fileno()
    next_watch = t0 + 0.5
    owner_gone = False
    try:
        while True:
            now = time.monotonic()
            timeout = next_watch - now
            for d in dirs:
                if d.heap:
                    due = d.heap[0][0] - now
                    if due < timeout:
                        timeout = due
            ready, _, _ = select.select(fds, [], [], max(0.0, timeout))
            now = time.monotonic()
            for fd in ready:
                if fd == ctl_fd:
                    serve_control()
                    continue
                sock, d = rx_sock[fd], rx_dir[fd]
                for _ in range(512):
                    try:
                        frame, addr = sock.recvfrom(65536)
                    except (BlockingIOError, InterruptedError):
                        break
                    if addr[2] == PACKET_OUTGOING:
                        continue
                    d.ingress(frame, now)
            now = time.monotonic()
            for d in dirs:
                if d.heap:
                    d.egress(now)
            if now >= next_watch:
                next_watch = now + 0.5
                if owner_pid and not netns.is_alive(owner_pid, owner_start):
                    owner_gone = True
                    break
    except _Stop:
        pass
    finally:
        now = time.monotonic()
        final = {d.name: d.report(now) for d in dirs}
        print(f"forwarder {name} stopping; stats {json.dumps(final)}", flush=True)
        for s in (*socks, ctl):
            s.close()
    if owner_gone:
        print(f"forwarder {name}: owner pid {owner_pid} is gone; tearing the link down", flush=True)
        teardown_instance(name)
    return 0


# --------------------------------------------------------------------------- control client


def control(state_dir: Path | str, request: Mapping[str, Any], timeout_s: float = 5.0) -> dict:
    """Send one JSON request to a forwarder's control socket; return its reply.

    Raises ValueError with the forwarder's message when it rejects the request, OSError when it
    cannot be reached within ``timeout_s`` seconds.
    """
    path = str(Path(state_dir) / "control.sock")
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout_s)
        s.connect(path)
        s.sendall(json.dumps(dict(request)).encode() + b"\n")
        data = b""
        while not data.endswith(b"\n"):
            chunk = s.recv(65536)
            if not chunk:
                break
            data += chunk
    if not data:
        raise OSError(f"forwarder at {path} closed the connection without a reply")
    reply = json.loads(data)
    if not reply.get("ok"):
        raise ValueError(reply.get("error", "forwarder refused the request"))
    return reply


# --------------------------------------------------------------------------- instances


def netns_name(instance: str, host: str, prefix: str = PREFIX) -> str:
    """Namespace name of ``host`` (or ``"mid"``) in link ``instance``."""
    return f"{prefix}-{instance}-{host}"


def instance_dir(instance: str) -> Path:
    """Runtime directory of link ``instance`` (state.json, control.sock, forwarder.log)."""
    return RUN_DIR / instance


def read_state(instance: str) -> dict[str, Any] | None:
    """The saved state of link ``instance`` or None when there is none (or it is unreadable)."""
    try:
        return json.loads((instance_dir(instance) / "state.json").read_text())
    except (OSError, ValueError):
        return None


def _write_state(instance: str, state: Mapping[str, Any]) -> None:
    path = instance_dir(instance) / "state.json"
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(state, indent=1))
    os.replace(tmp, path)


def _state_alive(state: Mapping[str, Any] | None) -> bool:
    if not state:
        return False
    return netns.is_alive(state.get("owner_pid"), state.get("owner_start")) or netns.is_alive(
        state.get("forwarder_pid"), state.get("forwarder_start")
    )


def list_instances(prefix: str = PREFIX) -> list[str]:
    """Names of the link instances that have a namespace or a runtime directory, sorted."""
    names = set()
    for ns in netns.list_netns(prefix + "-"):
        names.add(ns[len(prefix) + 1 :].rsplit("-", 1)[0])
    if RUN_DIR.is_dir():
        names.update(p.name for p in RUN_DIR.iterdir() if (p / "state.json").exists())
    return sorted(names)


def instance_namespaces(instance: str, prefix: str = PREFIX) -> list[str]:
    """Existing namespaces of link ``instance``: the hosts' first, the middle one last."""
    mine = [
        ns
        for ns in netns.list_netns(f"{prefix}-{instance}-")
        if ns[len(prefix) + 1 :].rsplit("-", 1)[0] == instance
    ]
    mid = netns_name(instance, "mid", prefix)
    return [n for n in mine if n != mid] + [n for n in mine if n == mid]


def teardown_instance(instance: str, prefix: str = PREFIX) -> list[str]:
    """Kill every process in link ``instance``'s namespaces, delete them and its runtime directory.

    Host namespaces are emptied first, then the forwarder's.  Returns a list of problems
    (processes that would not die, namespaces that would not go); empty on success.
    """
    problems: list[str] = []
    names = instance_namespaces(instance, prefix)
    hosts = [n for n in names if not n.endswith("-mid")]
    mids = [n for n in names if n.endswith("-mid")]
    for group in (hosts, mids):
        left = netns.kill_all(group)
        if left:
            problems.append(f"processes still alive in {', '.join(group)}: {left}")
    for ns in names:
        try:
            netns.delete(ns)
        except netns.NetnsError as exc:
            problems.append(str(exc))
    shutil.rmtree(instance_dir(instance), ignore_errors=True)
    problems += [f"namespace {n} still exists" for n in names if netns.exists(n)]
    return problems


def cleanup_stale(prefix: str = PREFIX) -> list[str]:
    """Tear down link instances whose owner and forwarder are both dead; return their names.

    Live instances (a running owner process, or a running forwarder for detached ones) are left
    alone, so parallel runs do not disturb each other.
    """
    removed = []
    for instance in list_instances(prefix):
        if _state_alive(read_state(instance)):
            continue
        teardown_instance(instance, prefix)
        removed.append(instance)
    return removed


def _terminate(proc: subprocess.Popen[Any], grace_s: float = 2.0) -> None:
    """Stop ``proc`` (its whole process group if it leads one): SIGTERM, then SIGKILL."""
    if proc.poll() is not None:
        return
    try:
        own_group = os.getpgid(proc.pid) == proc.pid
    except ProcessLookupError:
        own_group = False
    for sig, wait_s in ((signal.SIGTERM, grace_s), (signal.SIGKILL, 5.0)):
        try:
            if own_group:
                os.killpg(proc.pid, sig)
            else:
                proc.send_signal(sig)
        except ProcessLookupError:
            pass
        try:
            proc.wait(timeout=wait_s)
            return
        except subprocess.TimeoutExpired:
            continue


class LinkEmulator:
    """Two host namespaces joined by an emulated link; a context manager.

    Parameters (all times in seconds, rates in bytes/s, loss as a fraction):

    profile: the ``hosts[0] -> hosts[1]`` direction as a :class:`LinkProfile`; alternatively pass
        its fields as keyword arguments (``delay_s=0.25, loss=0.1, ...``).
    reverse: the ``hosts[1] -> hosts[0]`` direction; default: the same as ``profile``.
    hosts: names of the two hosts ([a-z][a-z0-9]{0,11}); their namespaces are
        ``iilink-<name>-<host>``, their interface is ``link0``.
    subnet: private IPv4 network of the hosts; hosts get its first addresses (``.1``, ``.2``).
    mtu: MTU of the veths, bytes.
    seed: seeds loss and jitter (each direction has its own stream).
    name: instance name ([a-z0-9_], <= 24 chars); default a random one.
    static_neighbors: install permanent ARP entries so no ARP crosses the link (ARP is forwarded
        like everything else otherwise).
    detached: the link outlives this process (used by ``ii link up``); otherwise the forwarder
        tears the link down by itself if this process dies without closing it.
    congestion: TCP congestion control of the hosts' route over the link (``ip route ...
        congctl NAME``, one of :func:`available_congestion`), which every TCP connection across
        the link then uses; None: the kernel's default.  A long round trip needs it: BBR (some
        machines' default) enters PROBE_RTT, a congestion window of 4 packets for a round
        trip, whenever its 10 s minimum-RTT window expires, so at 5 s one way it holds 4
        packets half the time and a stream of more than 4 small messages per round trip queues
        (README, "Link emulation").
    """

    def __init__(
        self,
        profile: LinkProfile | None = None,
        *,
        reverse: LinkProfile | None = None,
        hosts: Sequence[str] = DEFAULT_HOSTS,
        subnet: str = DEFAULT_SUBNET,
        mtu: int = 1500,
        seed: int = 0,
        name: str | None = None,
        static_neighbors: bool = False,
        detached: bool = False,
        congestion: str | None = None,
        python: str = sys.executable,
        startup_timeout_s: float = 10.0,
        **profile_fields: Any,
    ) -> None:
        if profile is not None and profile_fields:
            raise ValueError(
                "give either profile= or its fields "
                f"({', '.join(sorted(profile_fields))}), not both"
            )
        if profile is None:
            profile = LinkProfile.from_dict(profile_fields)
        if not isinstance(profile, LinkProfile):
            raise ValueError(f"profile must be a LinkProfile, got {type(profile).__name__}")
        if reverse is not None and not isinstance(reverse, LinkProfile):
            raise ValueError(f"reverse must be a LinkProfile, got {type(reverse).__name__}")
        hosts = tuple(hosts)
        if len(hosts) != 2 or hosts[0] == hosts[1]:
            raise ValueError(f"hosts must be two distinct names, got {hosts!r}")
        for h in hosts:
            if not _HOST_RE.match(h) or h == "mid":
                raise ValueError(f"hosts: {h!r} is not [a-z][a-z0-9]{{0,11}} (and not 'mid')")
        try:
            net = ipaddress.IPv4Network(subnet)
        except ValueError as exc:
            raise ValueError(f"subnet: {exc}") from None
        if not net.is_private or net.prefixlen > 30:
            raise ValueError(
                f"subnet must be a private IPv4 network of /30 or larger, got {subnet}"
            )
        if not isinstance(mtu, int) or not 576 <= mtu <= 9000:
            raise ValueError(f"mtu must be an integer in [576, 9000] bytes, got {mtu!r}")
        if congestion is not None and congestion not in (have := available_congestion()):
            raise ValueError(f"congestion: {congestion!r} is not a TCP congestion control this "
                             f"kernel has ({', '.join(have) or 'none listed'})")
        if name is None:
            name = secrets.token_hex(4)
        if not _NAME_RE.match(name):
            raise ValueError(f"name must match [a-z0-9][a-z0-9_]{{0,23}}, got {name!r}")
        self.name = name
        self.hosts: tuple[str, str] = hosts  # type: ignore[assignment]
        self.profiles = {hosts[0]: profile, hosts[1]: reverse if reverse is not None else profile}
        self.network = net
        self.addresses: dict[str, str] = {h: str(net[i + 1]) for i, h in enumerate(hosts)}
        self.mtu = mtu
        self.seed = int(seed)
        self.static_neighbors = static_neighbors
        self.detached = detached
        self.congestion = congestion
        self.python = python
        self.startup_timeout_s = startup_timeout_s
        self.state_dir = instance_dir(name)
        self.final_stats: dict[str, DirectionStats] | None = None
        self._procs: list[subprocess.Popen[Any]] = []
        self._forwarder: subprocess.Popen[Any] | None = None
        self._started = False
        self._closed = False
        self._owner_pid = os.getpid()

    # ---- naming

    @property
    def directions(self) -> tuple[str, str]:
        """Direction names: ``"<hosts[0]>-><hosts[1]>"`` and the reverse."""
        a, b = self.hosts
        return (f"{a}->{b}", f"{b}->{a}")

    def netns(self, host: str) -> str:
        """Namespace name of ``host`` (``"mid"`` for the forwarder's)."""
        if host != "mid":
            self._check_host(host)
        return netns_name(self.name, host)

    @property
    def namespaces(self) -> list[str]:
        """All namespaces of this link: hosts first, the middle last."""
        return [self.netns(h) for h in self.hosts] + [self.netns("mid")]

    def addr(self, host: str) -> str:
        """IPv4 address of ``host`` inside its namespace, e.g. ``"10.77.0.1"``."""
        self._check_host(host)
        return self.addresses[host]

    def peer(self, host: str) -> str:
        """The other host."""
        self._check_host(host)
        return self.hosts[1] if host == self.hosts[0] else self.hosts[0]

    def _check_host(self, host: str) -> None:
        if host not in self.hosts:
            raise ValueError(f"host must be one of {', '.join(self.hosts)}, got {host!r}")

    # ---- life cycle

    def __enter__(self) -> LinkEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start(self) -> LinkEmulator:
        """Create the namespaces, veths and forwarder; return self once frames flow.

        Also removes stale instances of dead owners first.  On any failure everything created
        so far is torn down before the exception propagates.
        """
        if self._started:
            raise RuntimeError(f"link {self.name} already started")
        cleanup_stale()
        RUN_DIR.mkdir(parents=True, exist_ok=True)
        if netns.list_netns(f"{PREFIX}-{self.name}-"):
            raise ValueError(f"name: namespaces of a link named {self.name!r} already exist")
        try:
            self.state_dir.mkdir()
        except FileExistsError:
            raise ValueError(f"name: a link named {self.name!r} already exists") from None
        self._started = True  # from here on, close() owns what exists under this name
        if not self.detached:
            atexit.register(self.close)
        try:
            self._state = {
                "name": self.name,
                "hosts": list(self.hosts),
                "addresses": self.addresses,
                "prefixlen": self.network.prefixlen,
                "namespaces": {h: self.netns(h) for h in (*self.hosts, "mid")},
                "iface": HOST_IFACE,
                "directions": {
                    d: self.profiles[h].to_dict()
                    for d, h in zip(self.directions, self.hosts, strict=True)
                },
                "mtu": self.mtu,
                "seed": self.seed,
                "detached": self.detached,
                # this process owns the link while it sets it up; a detached link is then
                # owned by its forwarder alone
                "owner_pid": os.getpid(),
                "owner_start": netns.proc_start_time(os.getpid()),
                "created_unix_s": time.time(),
            }
            _write_state(self.name, self._state)
            self._build()
            self._start_forwarder()
        except BaseException:
            self.close()
            raise
        return self

    def _build(self) -> None:
        mid = self.netns("mid")
        for ns in self.namespaces:
            netns.add(ns)
        netns.write_sysctl(mid, "net.ipv6.conf.all.disable_ipv6", "1")
        netns.write_sysctl(mid, "net.ipv6.conf.default.disable_ipv6", "1")
        macs = {}
        for h in self.hosts:
            ns = self.netns(h)
            mac = "02:" + ":".join(f"{b:02x}" for b in secrets.token_bytes(5))
            mid_mac = "02:" + ":".join(f"{b:02x}" for b in secrets.token_bytes(5))
            macs[h] = mac
            netns.ip(
                "link", "add", "name", HOST_IFACE, "netns", ns, "address", mac,
                "mtu", str(self.mtu), "type", "veth",
                "peer", "name", f"to-{h}", "netns", mid, "address", mid_mac,
                "mtu", str(self.mtu),
            )  # fmt: skip
            netns.write_sysctl(ns, f"net.ipv6.conf.{HOST_IFACE}.disable_ipv6", "1")
            netns.disable_offloads(ns, HOST_IFACE)
            netns.disable_offloads(mid, f"to-{h}")
            netns.ip("-n", ns, "link", "set", "dev", "lo", "up")
            netns.ip(
                "-n", ns, "addr", "add", f"{self.addresses[h]}/{self.network.prefixlen}",
                "dev", HOST_IFACE,
            )  # fmt: skip
            netns.ip("-n", mid, "link", "set", "dev", f"to-{h}", "arp", "off", "up")
        for h in self.hosts:
            netns.ip("-n", self.netns(h), "link", "set", "dev", HOST_IFACE, "up")
            if self.static_neighbors:
                p = self.peer(h)
                netns.ip(
                    "-n", self.netns(h), "neigh", "replace", self.addresses[p],
                    "lladdr", macs[p], "dev", HOST_IFACE, "nud", "permanent",
                )  # fmt: skip
            if self.congestion is not None:  # the link's own route, as the kernel made it
                netns.ip(
                    "-n", self.netns(h), "route", "change", str(self.network), "dev", HOST_IFACE,
                    "proto", "kernel", "scope", "link", "src", self.addresses[h],
                    "congctl", self.congestion,
                )  # fmt: skip
        self._macs = macs

    def _start_forwarder(self) -> None:
        cfg = {
            "name": self.name,
            "mid_netns": self.netns("mid"),
            "ifaces": [f"to-{h}" for h in self.hosts],
            "mtu": self.mtu,
            "seed": self.seed,
            "owner_pid": None if self.detached else os.getpid(),
            "owner_start": None if self.detached else netns.proc_start_time(os.getpid()),
            "directions": [
                {"name": d, "profile": self.profiles[h].to_dict()}
                for d, h in zip(self.directions, self.hosts, strict=True)
            ],
        }
        (self.state_dir / "forwarder.json").write_text(json.dumps(cfg, indent=1))
        env = dict(os.environ)
        root = str(Path(__file__).resolve().parents[2])
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        log = open(self.state_dir / "forwarder.log", "ab")
        try:
            self._forwarder = subprocess.Popen(
                [self.python, "-m", "sim.link", "forward", "--state-dir",
                 str(self.state_dir)],
                stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                start_new_session=True, env=env, cwd="/",
            )  # fmt: skip
        finally:
            log.close()
        deadline = time.monotonic() + self.startup_timeout_s
        while True:
            if self._forwarder.poll() is not None:
                raise netns.NetnsError(
                    f"link forwarder exited with code {self._forwarder.returncode}: "
                    + (self.state_dir / "forwarder.log").read_text(errors="replace")[-2000:]
                )
            try:
                control(self.state_dir, {"op": "ping"}, timeout_s=1.0)
                break
            except OSError:
                if time.monotonic() > deadline:
                    raise netns.NetnsError(
                        f"link forwarder did not answer within {self.startup_timeout_s} s"
                    ) from None
                time.sleep(0.02)
        self._state["forwarder_pid"] = self._forwarder.pid
        self._state["forwarder_start"] = netns.proc_start_time(self._forwarder.pid)
        if self.detached:
            self._state["owner_pid"] = None
            self._state["owner_start"] = None
        _write_state(self.name, self._state)

    def close(self) -> None:
        """Tear everything down: processes started here, anything else running in the
        namespaces, the forwarder, the namespaces and the runtime directory.  Idempotent.

        Raises :class:`sim.link.netns.NetnsError` if something could not be removed (after trying
        everything).  The last counters are kept in :attr:`final_stats`.
        """
        if os.getpid() != self._owner_pid:
            return  # a forked child (e.g. exiting through atexit) must not tear down our link
        if self._closed or not self._started:
            self._closed = True
            return
        self._closed = True
        atexit.unregister(self.close)
        if self._forwarder is not None and self._forwarder.poll() is None:
            try:
                reply = control(self.state_dir, {"op": "stats"}, timeout_s=2.0)
                self.final_stats = {
                    k: DirectionStats.from_dict(v) for k, v in reply["directions"].items()
                }
            except (OSError, ValueError):
                pass
        for p in self._procs:
            _terminate(p)
        problems = netns.kill_all([self.netns(h) for h in self.hosts])
        if self._forwarder is not None:
            _terminate(self._forwarder)
        problems += teardown_instance(self.name)
        if problems:
            raise netns.NetnsError(f"link {self.name} teardown: {'; '.join(map(str, problems))}")

    def __del__(self) -> None:  # last resort; normal use closes explicitly or via `with`
        if getattr(self, "_started", False) and not self._closed and not self.detached:
            try:
                self.close()
            except Exception:
                pass

    # ---- processes

    def exec_argv(self, host: str, argv: Sequence[str]) -> list[str]:
        """``argv`` prefixed so that it runs inside ``host``'s namespace (``ip netns exec``)."""
        if isinstance(argv, str):
            raise ValueError("argv must be a list of arguments, not a string")
        return ["ip", "netns", "exec", self.netns(host), *map(str, argv)]

    def popen(self, host: str, argv: Sequence[str], **kwargs: Any) -> subprocess.Popen[Any]:
        """Start ``argv`` in ``host``'s namespace (``subprocess.Popen`` keyword arguments pass
        through; a new session by default).  Teardown stops it."""
        if not self._started or self._closed:
            raise RuntimeError(f"link {self.name} is not running")
        kwargs.setdefault("start_new_session", True)
        proc = subprocess.Popen(self.exec_argv(host, argv), **kwargs)
        self._procs.append(proc)
        return proc

    def run(
        self, host: str, argv: Sequence[str], timeout_s: float = 60.0, **kwargs: Any
    ) -> subprocess.CompletedProcess[Any]:
        """Run ``argv`` to completion in ``host``'s namespace (``subprocess.run`` keywords)."""
        return subprocess.run(self.exec_argv(host, argv), timeout=timeout_s, **kwargs)

    def pids(self, host: str) -> list[int]:
        """Process ids running in ``host``'s namespace (``"mid"``: the forwarder's)."""
        return netns.pids(self.netns(host))

    def kill_host(self, host: str) -> None:
        """SIGKILL every process in ``host``'s namespace (a host crash)."""
        netns.kill_all([self.netns(host)])

    @property
    def forwarder_pid(self) -> int | None:
        """Process id of the forwarder, or None before start."""
        return None if self._forwarder is None else self._forwarder.pid

    # ---- runtime control

    def _dirs(self, direction: str | None) -> list[str] | None:
        if direction is None:
            return None
        if direction not in self.directions:
            raise ValueError(
                f"direction must be one of {', '.join(self.directions)} or None, got {direction!r}"
            )
        return [direction]

    def _control(self, request: Mapping[str, Any]) -> dict:
        if not self._started or self._closed:
            raise RuntimeError(f"link {self.name} is not running")
        return control(self.state_dir, request)

    def cut(self, direction: str | None = None) -> None:
        """Cut the link (one direction or both) until :meth:`restore`."""
        self._control({"op": "cut", "directions": self._dirs(direction)})

    def restore(self, direction: str | None = None) -> None:
        """Undo :meth:`cut` and any running :meth:`outage` (scheduled outages stay)."""
        self._control({"op": "restore", "directions": self._dirs(direction)})

    def outage(self, seconds: float, direction: str | None = None) -> None:
        """Cut the link now for ``seconds`` seconds; returns at once (the forwarder restores)."""
        if not seconds > 0:
            raise ValueError(f"seconds must be > 0, got {seconds!r}")
        self._control(
            {"op": "outage", "seconds": float(seconds), "directions": self._dirs(direction)}
        )

    def set_profile(self, direction: str | None = None, **fields: Any) -> None:
        """Change profile fields (``delay_s=...``, ``loss=...``) of one direction or both, now."""
        LinkProfile.from_dict(fields)  # validate names and values before sending
        self._control({"op": "set", "profile": fields, "directions": self._dirs(direction)})

    def stats(self) -> dict[str, DirectionStats]:
        """Counters per direction name (see :data:`directions`)."""
        reply = self._control({"op": "stats"})
        return {k: DirectionStats.from_dict(v) for k, v in reply["directions"].items()}

    def leftovers(self) -> list[str]:
        """Namespaces of this link that still exist and processes started here still running
        (empty after a clean teardown)."""
        out = [f"namespace {n}" for n in self.namespaces if netns.exists(n)]
        out += [f"process {p.pid}" for p in self._procs if p.poll() is None]
        if self._forwarder is not None and self._forwarder.poll() is None:
            out.append(f"forwarder {self._forwarder.pid}")
        return out
