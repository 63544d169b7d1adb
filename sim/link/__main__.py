"""``python -m sim.link``: the link emulator's internal entry points, run inside namespaces.

``python -m sim.link forward --state-dir DIR`` runs the frame forwarder of a link (started by
:class:`sim.link.emulator.LinkEmulator`); ``python -m sim.link TOOL ...`` runs one of the small
UDP/TCP tools of :mod:`sim.link.probe` (echo, sink, tcp-sink servers; probe, send, tcp-send
clients), which print one JSON line.  Times in seconds.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from sim.link import emulator, probe


def main(argv: list[str] | None = None) -> int:
    """Command-line entry: ``python -m sim.link forward|TOOL ...`` (see the module docstring)."""
    p = argparse.ArgumentParser(prog="python -m sim.link", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="tool", required=True)
    fwd = sub.add_parser("forward", help="run the frame forwarder of a link (internal)")
    fwd.add_argument("--state-dir", required=True, type=Path)
    for tool in ("echo", "sink", "tcp-sink"):
        t = sub.add_parser(tool)
        t.add_argument("--bind", required=True, help="address to listen on")
        t.add_argument("--port", type=int, required=True)
        t.add_argument("--duration", type=float, default=120.0, help="give up after, s")
        if tool == "sink":
            t.add_argument("--idle", type=float, default=2.0, help="stop after silence, s")
            t.add_argument("--expect", type=int, default=0, help="stop after N datagrams")
    for tool in ("probe", "send", "tcp-send"):
        t = sub.add_parser(tool)
        t.add_argument("--to", required=True, help="address of the server")
        t.add_argument("--port", type=int, required=True)
        if tool == "tcp-send":
            t.add_argument("--bytes", type=int, required=True)
            t.add_argument("--timeout", type=float, default=60.0, help="s")
        else:
            t.add_argument("--count", type=int, default=20)
            t.add_argument("--interval", type=float, default=0.05, help="between datagrams, s")
            t.add_argument("--size", type=int, default=64, help="datagram payload, bytes")
        if tool == "probe":
            t.add_argument("--wait", type=float, default=3.0, help="wait for late replies, s")
    a = p.parse_args(argv)
    if a.tool == "forward":
        return emulator.run_forwarder(a.state_dir)
    if a.tool == "echo":
        return probe.run_echo(a.bind, a.port, a.duration)
    if a.tool == "probe":
        return probe.run_probe(a.to, a.port, a.count, a.interval, a.size, a.wait)
    if a.tool == "send":
        return probe.run_send(a.to, a.port, a.count, a.interval, a.size)
    if a.tool == "sink":
        return probe.run_sink(a.bind, a.port, a.idle, a.duration, a.expect)
    if a.tool == "tcp-sink":
        return probe.run_tcp_sink(a.bind, a.port, a.duration)
    return probe.run_tcp_send(a.to, a.port, a.bytes, a.timeout)


if __name__ == "__main__":
    sys.exit(main())
