"""Measure an emulated link from inside its namespaces: round trips, one-way delays, loss, rate.

Small UDP/TCP tools run as ``python -m sim.link TOOL ...`` in a host namespace, and Python
helpers that start them through a :class:`sim.link.emulator.LinkEmulator` and parse their JSON
output.
All namespaces share the machine's ``CLOCK_MONOTONIC``, so a timestamp written by the sender and
read by the receiver gives the one-way delay of each direction exactly (no clock sync needed).

Tools (each prints ``ready`` once listening, when it is a server, then one JSON line at the end):

- ``echo --bind A --port P``: UDP echo that stamps its receive time into the reply.
- ``probe --to A --port P --count N --interval S``: round-trip probes against ``echo``.
- ``send --to A --port P --count N --interval S``: one-way numbered datagrams.
- ``sink --bind A --port P --idle S``: receives ``send``'s datagrams, reports seq and delays.
- ``tcp-sink --bind A --port P`` / ``tcp-send --to A --port P --bytes N``: one bulk transfer.

Times are seconds (``time.monotonic``), sizes bytes.
"""

from __future__ import annotations

import json
import os
import select
import socket
import struct
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from sim.link.emulator import LinkEmulator

_PROBE = struct.Struct("!Qdd")  # seq, sender's send time, echo's receive time (s)


def _out(obj: Any) -> None:
    print(json.dumps(obj), flush=True)


# --------------------------------------------------------------------------- tools


def run_echo(bind: str, port: int, duration_s: float) -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((bind, port))
        print("ready", flush=True)
        end = time.monotonic() + duration_s
        n = 0
        while (left := end - time.monotonic()) > 0:
            s.settimeout(min(left, 1.0))
            try:
                data, addr = s.recvfrom(65536)
            except TimeoutError:
                continue
            now = time.monotonic()
            if len(data) >= _PROBE.size:
                seq, t_send, _ = _PROBE.unpack_from(data)
                data = _PROBE.pack(seq, t_send, now) + data[_PROBE.size :]
            s.sendto(data, addr)
            n += 1
        _out({"echoed": n})
    return 0


def run_probe(to: str, port: int, count: int, interval_s: float, size: int, wait_s: float) -> int:
    pad = b"\0" * max(0, size - _PROBE.size)
    rtt: dict[int, tuple[float, float]] = {}
    sent_at: dict[int, float] = {}
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.connect((to, port))
        s.setblocking(False)
        t0 = time.monotonic()
        i = 0
        last_send = t0
        while True:
            now = time.monotonic()
            if i < count and now >= t0 + i * interval_s:
                try:
                    s.send(_PROBE.pack(i, now, 0.0) + pad)
                    sent_at[i] = now
                except OSError:
                    pass  # e.g. EHOSTUNREACH while ARP fails during an outage: a lost probe
                last_send = now
                i += 1
                continue
            if i >= count and (now - last_send > wait_s or len(rtt) == count):
                break
            nxt = t0 + i * interval_s if i < count else last_send + wait_s
            r, _, _ = select.select([s], [], [], max(0.0, nxt - now))
            if r:
                try:
                    data = s.recv(65536)
                except OSError:
                    continue
                t_back = time.monotonic()
                seq, t_send, t_remote = _PROBE.unpack_from(data)
                rtt[seq] = (t_remote - t_send, t_back - t_remote)
    seqs = sorted(rtt)
    _out(
        {
            "sent": count,
            "seqs": seqs,
            "t_send": [sent_at.get(k, float("nan")) for k in seqs],
            "forward_s": [rtt[k][0] for k in seqs],
            "reverse_s": [rtt[k][1] for k in seqs],
        }
    )
    return 0


def run_send(to: str, port: int, count: int, interval_s: float, size: int) -> int:
    pad = b"\0" * max(0, size - _PROBE.size)
    errors = 0
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.connect((to, port))
        t0 = time.monotonic()
        for i in range(count):
            delay = t0 + i * interval_s - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            try:
                s.send(_PROBE.pack(i, time.monotonic(), 0.0) + pad)
            except OSError:
                errors += 1
        _out({"sent": count, "send_errors": errors, "t_first": t0, "t_last": time.monotonic()})
    return 0


def run_sink(bind: str, port: int, idle_s: float, duration_s: float, expect: int) -> int:
    seqs: list[int] = []
    t_send: list[float] = []
    t_recv: list[float] = []
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        s.bind((bind, port))
        print("ready", flush=True)
        end = time.monotonic() + duration_s
        last = None
        while True:
            now = time.monotonic()
            limit = end if last is None else min(end, last + idle_s)
            if now >= limit or (expect and len(seqs) >= expect):
                break
            s.settimeout(limit - now)
            try:
                data = s.recv(65536)
            except TimeoutError:
                continue
            last = time.monotonic()
            seq, ts, _ = _PROBE.unpack_from(data)
            seqs.append(seq)
            t_send.append(ts)
            t_recv.append(last)
    _out({"seqs": seqs, "t_send": t_send, "t_recv": t_recv})
    return 0


def run_tcp_sink(bind: str, port: int, duration_s: float) -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as ls:
        ls.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        ls.bind((bind, port))
        ls.listen(1)
        ls.settimeout(duration_s)
        print("ready", flush=True)
        conn, _ = ls.accept()
        n = 0
        t_first = t_last = None
        with conn:
            conn.settimeout(duration_s)
            while True:
                chunk = conn.recv(1 << 16)
                if not chunk:
                    break
                t_last = time.monotonic()
                if t_first is None:
                    t_first = t_last
                n += len(chunk)
    _out({"bytes": n, "t_first": t_first, "t_last": t_last})
    return 0


def run_tcp_send(to: str, port: int, nbytes: int, timeout_s: float) -> int:
    block = b"\x55" * 65536
    t0 = time.monotonic()
    with socket.create_connection((to, port), timeout=timeout_s) as s:
        t_conn = time.monotonic()
        left = nbytes
        while left > 0:
            k = s.send(block[: min(left, len(block))])
            left -= k
        s.shutdown(socket.SHUT_WR)
        s.recv(1)  # wait for the sink to close: everything arrived
    _out({"bytes": nbytes, "t_start": t0, "t_connected": t_conn, "t_done": time.monotonic()})
    return 0


# --------------------------------------------------------------------------- Python helpers


def _tool_argv(link: LinkEmulator, tool: str, *args: Any) -> list[str]:
    return [link.python, "-m", "sim.link", tool, *map(str, args)]


def _start_server(
    link: LinkEmulator, host: str, argv: list[str], timeout_s: float = 10.0
) -> subprocess.Popen[str]:
    proc = link.popen(host, argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                      env=_env())
    r, _, _ = select.select([proc.stdout], [], [], timeout_s)
    line = proc.stdout.readline() if r else ""
    if line.strip() != "ready":
        proc.kill()
        err = proc.stderr.read() if proc.poll() is not None else ""
        raise RuntimeError(f"{argv[3]} server in {host} did not start: {line!r} {err[-500:]}")
    return proc


def _env() -> dict[str, str]:
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def _finish(proc: subprocess.Popen[Any], timeout_s: float) -> dict[str, Any]:
    out, err = proc.communicate(timeout=timeout_s)
    lines = [ln for ln in out.splitlines() if ln.startswith("{")]
    if proc.returncode != 0 or not lines:
        raise RuntimeError(f"probe tool failed (exit {proc.returncode}): {err[-500:]}")
    return json.loads(lines[-1])


@dataclass(frozen=True)
class ProbeResult:
    """Round-trip probes from ``src`` to ``dst``: per answered probe its seq, its send time and
    the one-way delays of the way out (``forward_s``) and back (``reverse_s``), seconds."""

    sent: int
    seqs: list[int]
    t_send: list[float]
    forward_s: list[float]
    reverse_s: list[float]

    @property
    def rtt_s(self) -> list[float]:
        """Round-trip times of the answered probes, seconds."""
        return [f + r for f, r in zip(self.forward_s, self.reverse_s, strict=True)]

    @property
    def loss_fraction(self) -> float:
        """Fraction of probes without an answer (either way lost)."""
        return 1.0 - len(self.seqs) / self.sent if self.sent else 0.0


@dataclass(frozen=True)
class Burst:
    """Numbered UDP datagrams from one host to another: ``count`` of them, one every
    ``interval_s`` seconds, ``size`` bytes each, to UDP ``port``."""

    count: int = 20
    interval_s: float = 0.05
    size: int = 64
    port: int = 47000

    def __post_init__(self) -> None:
        if self.count < 1 or not self.interval_s >= 0 or self.size < _PROBE.size:
            raise ValueError(f"a burst needs count >= 1, interval_s >= 0 s and size >= "
                             f"{_PROBE.size} bytes, got {self}")
        if not 0 < self.port < 65536:
            raise ValueError(f"a burst's port must be 1 .. 65535, got {self.port}")

    def sender(self, link: LinkEmulator, tool: str, src: str, dst: str,
               *extra: Any) -> subprocess.Popen[str]:
        """Start the sending ``tool`` (``probe`` or ``send``) in host ``src``, addressed to
        host ``dst``, with this burst's options and ``extra`` ones."""
        argv = _tool_argv(link, tool, "--to", link.addr(dst), "--port", self.port, "--count",
                          self.count, "--interval", self.interval_s, "--size", self.size,
                          *extra)
        return link.popen(src, argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                          env=_env())


def measure_rtt(link: LinkEmulator, src: str, dst: str, *, burst: Burst = Burst(),
                wait_s: float | None = None) -> ProbeResult:
    """Send ``burst``'s probes from host ``src`` to an echo in host ``dst`` and return the
    delays measured.  ``wait_s``: how long to wait for late answers after the last probe
    (default: 4 x the configured delays + 1 s)."""
    if wait_s is None:
        p = link.profiles
        wait_s = 1.0 + 4 * sum(p[h].delay_s + 3 * p[h].jitter_s for h in link.hosts)
    echo = _start_server(link, dst, _tool_argv(link, "echo", "--bind", link.addr(dst),
                                                "--port", burst.port))
    try:
        probe = burst.sender(link, "probe", src, dst, "--wait", wait_s)
        res = _finish(probe, timeout_s=burst.count * burst.interval_s + wait_s + 30)
    finally:
        echo.kill()
        echo.communicate()
    return ProbeResult(res["sent"], res["seqs"], res["t_send"], res["forward_s"],
                       res["reverse_s"])


@dataclass(frozen=True)
class OneWayResult:
    """Datagrams ``send`` -> ``sink``: how many were sent, and seq / send time / receive time
    (seconds, shared monotonic clock) of each one received, in arrival order."""

    sent: int
    seqs: list[int]
    t_send: list[float]
    t_recv: list[float]
    t_first: float
    t_last: float

    @property
    def delays_s(self) -> list[float]:
        """One-way delay of each received datagram, seconds."""
        return [r - s for s, r in zip(self.t_send, self.t_recv, strict=True)]

    @property
    def loss_fraction(self) -> float:
        """Fraction of the sent datagrams that never arrived."""
        return 1.0 - len(set(self.seqs)) / self.sent if self.sent else 0.0


def one_way(link: LinkEmulator, src: str, dst: str, *,
            burst: Burst = Burst(count=100, interval_s=0.01, port=47001),
            idle_s: float | None = None) -> OneWayResult:
    """Send ``burst``'s datagrams from host ``src`` to host ``dst`` and return what arrived.
    The sink stops ``idle_s`` seconds after the last arrival (default: 1 s + 3 x the
    configured delay and jitter of that direction)."""
    prof = link.profiles[src]
    if idle_s is None:
        idle_s = 1.0 + 3 * (prof.delay_s + 3 * prof.jitter_s)
    sink = _start_server(link, dst, _tool_argv(link, "sink", "--bind", link.addr(dst), "--port",
                                                burst.port, "--idle", idle_s, "--expect",
                                                burst.count))
    try:
        sender = burst.sender(link, "send", src, dst)
        span = burst.count * burst.interval_s
        sres = _finish(sender, timeout_s=span + 30)
        rres = _finish(sink, timeout_s=span + idle_s + 60)
    finally:
        if sink.poll() is None:
            sink.kill()
            sink.communicate()
    return OneWayResult(sres["sent"], rres["seqs"], rres["t_send"], rres["t_recv"],
                        sres["t_first"], sres["t_last"])


def tcp_throughput(
    link: LinkEmulator, src: str, dst: str, nbytes: int, port: int = 47002
) -> dict[str, float]:
    """Send ``nbytes`` over one TCP connection ``src`` -> ``dst``; return ``bytes``,
    ``seconds`` (receiver's first to last byte) and ``bytes_per_s`` (goodput)."""
    sink = _start_server(link, dst, _tool_argv(link, "tcp-sink", "--bind", link.addr(dst),
                                                "--port", port))
    try:
        sender = link.popen(src, _tool_argv(link, "tcp-send", "--to", link.addr(dst),
                                            "--port", port, "--bytes", nbytes),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env())
        _finish(sender, timeout_s=300)
        rres = _finish(sink, timeout_s=30)
    finally:
        if sink.poll() is None:
            sink.kill()
            sink.communicate()
    seconds = rres["t_last"] - rres["t_first"]
    return {"bytes": float(rres["bytes"]), "seconds": seconds,
            "bytes_per_s": rres["bytes"] / seconds if seconds > 0 else float("inf")}

