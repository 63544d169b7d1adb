"""Network namespace plumbing for the link emulator: namespaces, veth pairs, processes inside them.

Everything here is a thin layer over the kernel: ``ip`` (iproute2) creates namespaces and veth
pairs; the ``setns`` system call (through ctypes, Python 3.11 has no ``os.setns``) lets one thread
enter a namespace to switch off NIC offloads with the legacy ethtool ioctls and write per-namespace
sysctls; ``/proc/*/ns/net`` tells which processes live in a namespace.  No address outside the
namespaces is touched: the only interfaces created are the veth ends inside them.

Needs root (CAP_SYS_ADMIN and CAP_NET_ADMIN).
"""

from __future__ import annotations

import ctypes
import errno
import fcntl
import os
import signal
import socket
import struct
import subprocess
import threading
import time
from collections.abc import Callable, Iterable
from typing import TypeVar

NETNS_DIR = "/run/netns"
CLONE_NEWNET = 0x40000000
SIOCETHTOOL = 0x8946

# Legacy ethtool "set" commands (struct ethtool_value) for the offloads that make the kernel hand
# a veth more than one MTU-sized frame at a time (TSO/GSO/GRO super-frames) or leave checksums
# to be filled in later (tx checksum offload): a raw-socket forwarder must see finished frames.
_ETHTOOL_SET = {
    "tx-checksum": 0x17,  # ETHTOOL_STXCSUM
    "scatter-gather": 0x19,  # ETHTOOL_SSG
    "tso": 0x1F,  # ETHTOOL_STSO
    "gso": 0x24,  # ETHTOOL_SGSO
    "gro": 0x2C,  # ETHTOOL_SGRO
}
_ETHTOOL_GET = {
    "tx-checksum": 0x16,
    "scatter-gather": 0x18,
    "tso": 0x1E,
    "gso": 0x23,
    "gro": 0x2B,
}

_libc = ctypes.CDLL(None, use_errno=True)
T = TypeVar("T")


class NetnsError(RuntimeError):
    """An ``ip`` command or a namespace operation failed; the message holds the command's stderr."""


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    """Run ``ip ARGS...``; raise :class:`NetnsError` with its stderr when it fails and ``check``."""
    cp = subprocess.run(["ip", *args], capture_output=True, text=True)
    if check and cp.returncode != 0:
        raise NetnsError(f"ip {' '.join(args)}: {cp.stderr.strip() or f'exit {cp.returncode}'}")
    return cp


def exists(name: str) -> bool:
    """True when the named network namespace exists (``/run/netns/NAME``)."""
    return os.path.exists(os.path.join(NETNS_DIR, name))


def list_netns(prefix: str = "") -> list[str]:
    """Names of the named network namespaces that start with ``prefix``, sorted."""
    try:
        names = os.listdir(NETNS_DIR)
    except FileNotFoundError:
        return []
    return sorted(n for n in names if n.startswith(prefix))


def add(name: str) -> None:
    """Create the named network namespace ``name`` (``ip netns add``)."""
    ip("netns", "add", name)


def delete(name: str) -> None:
    """Delete the named namespace if it exists; its veth ends are destroyed with it."""
    if exists(name):
        cp = ip("netns", "delete", name, check=False)
        if cp.returncode != 0 and exists(name):
            raise NetnsError(f"ip netns delete {name}: {cp.stderr.strip()}")


def setns(name: str) -> None:
    """Move the calling *thread* into namespace ``name`` (the whole process if single-threaded)."""
    fd = os.open(os.path.join(NETNS_DIR, name), os.O_RDONLY | os.O_CLOEXEC)
    try:
        if _libc.setns(fd, CLONE_NEWNET) != 0:
            err = ctypes.get_errno()
            raise OSError(err, f"setns({name}): {os.strerror(err)}")
    finally:
        os.close(fd)


def run_in(name: str, func: Callable[[], T]) -> T:
    """Call ``func()`` in a short-lived thread inside namespace ``name``; return its value.

    Sockets opened by ``func`` belong to that namespace, and ``/proc/sys/net`` opened there shows
    that namespace's sysctls.  The calling thread's own namespace is never changed.
    """
    box: dict[str, object] = {}

    def body() -> None:
        try:
            setns(name)
            box["value"] = func()
        except BaseException as exc:  # handed back to the caller below
            box["error"] = exc

    t = threading.Thread(target=body, name=f"netns-{name}", daemon=True)
    t.start()
    t.join()
    if "error" in box:
        raise box["error"]  # type: ignore[misc]
    return box["value"]  # type: ignore[return-value]


def _ethtool(sock: socket.socket, ifname: str, cmd: int, data: int = 0) -> int:
    buf = ctypes.create_string_buffer(struct.pack("II", cmd, data), 8)
    ifr = struct.pack("16sP", ifname.encode(), ctypes.addressof(buf)).ljust(40, b"\0")
    fcntl.ioctl(sock, SIOCETHTOOL, ifr)
    return struct.unpack("II", buf.raw)[1]


def disable_offloads(name: str, ifname: str) -> dict[str, int]:
    """Switch off checksum/TSO/GSO/GRO/scatter-gather offloads of ``ifname`` in namespace ``name``.

    Returns the feature states read back afterwards (0 = off) by feature name.  Features the
    driver cannot change are left as they are (their read-back value shows it).
    """

    def work() -> dict[str, int]:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            # tso and gso before scatter-gather and checksum: the kernel ties them together.
            for feature in ("gro", "tso", "gso", "scatter-gather", "tx-checksum"):
                try:
                    _ethtool(s, ifname, _ETHTOOL_SET[feature], 0)
                except OSError as exc:
                    if exc.errno not in (errno.EOPNOTSUPP, errno.EINVAL):
                        raise
            return {f: _ethtool(s, ifname, cmd) for f, cmd in _ETHTOOL_GET.items()}

    return run_in(name, work)


def write_sysctl(name: str, key: str, value: str) -> None:
    """Write ``value`` to the sysctl ``key`` (dotted, e.g. ``net.ipv6.conf.all.disable_ipv6``)
    as seen inside namespace ``name``."""
    path = "/proc/sys/" + key.replace(".", "/")

    def work() -> None:
        with open(path, "w") as f:
            f.write(value)

    run_in(name, work)


def _netns_id(path: str) -> tuple[int, int] | None:
    try:
        st = os.stat(path)
    except OSError:
        return None
    return (st.st_dev, st.st_ino)


def pids(name: str) -> list[int]:
    """Process ids whose (main thread's) network namespace is ``name`` (like ``ip netns pids``),
    excluding the calling process."""
    target = _netns_id(os.path.join(NETNS_DIR, name))
    if target is None:
        return []
    me = os.getpid()
    found = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit() or int(entry) == me:
            continue
        if _netns_id(f"/proc/{entry}/ns/net") == target:
            found.append(int(entry))
    return sorted(found)


def proc_start_time(pid: int) -> int | None:
    """Start time of process ``pid`` in clock ticks since boot (field 22 of ``/proc/PID/stat``),
    or None when no such process exists.  A (pid, start time) pair names a process uniquely."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            stat = f.read()
    except OSError:
        return None
    fields = stat[stat.rindex(")") + 2 :].split()
    if fields and fields[0] == "Z":
        return None  # a zombie has already exited
    return int(fields[19])


def is_alive(pid: int | None, start_time: int | None = None) -> bool:
    """True when ``pid`` runs (and, if given, started at ``start_time``: not a recycled pid)."""
    if not pid:
        return False
    st = proc_start_time(pid)
    return st is not None and (start_time is None or st == start_time)


def kill_all(names: Iterable[str], timeout_s: float = 3.0) -> list[int]:
    """SIGKILL every process inside the given namespaces until none is left, for ``timeout_s``
    seconds at most.  Returns the pids still found at the end (empty on success)."""
    names = list(names)
    deadline = time.monotonic() + timeout_s
    while True:
        left = [p for n in names for p in pids(n)]
        if not left or time.monotonic() > deadline:
            return left
        for p in left:
            try:
                os.kill(p, signal.SIGKILL)
            except ProcessLookupError:
                pass
        time.sleep(0.02)
