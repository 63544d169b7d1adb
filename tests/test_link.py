"""The userspace link emulator (sim/link.py): delay, jitter, loss, rate, outages, zenoh, teardown.

Tests marked ``link`` need root (network namespaces); tests/conftest.py skips them otherwise.
Times are seconds.  Tolerances: statistical checks use 4 standard errors of the quantity
measured; timing checks allow a few ms of scheduling latency on this shared 2-core machine.
"""

from __future__ import annotations

import json
import math
import os
import re
import signal
import statistics
import subprocess
import sys
import time

import pytest
from linkutil import HostProcess, emulated_link, host_env, leftovers, python_argv

from ground.cli import build_parser
from sim.link import cli as link_cli
from sim.link import netns
from sim.link import probe as linkprobe
from sim.link.emulator import PREFIX, LinkEmulator, LinkProfile, cleanup_stale, control, read_state

SCHED = 0.005  # allowance for wake-up latency of the forwarder and the probes, s

# --------------------------------------------------------------------------- no root needed


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"delay_s": -0.1}, "delay_s"),
        ({"delay_s": float("nan")}, "delay_s"),
        ({"jitter_s": -1}, "jitter_s"),
        ({"loss": 1.0}, "loss"),
        ({"loss": -0.01}, "loss"),
        ({"rate_bytes_s": 0}, "rate_bytes_s"),
        ({"queue_bytes": 0}, "queue_bytes"),
        ({"outages": [(1.0,)]}, "outages"),
        ({"outages": [(1.0, 0.0)]}, "outages"),
    ],
)
def test_profile_rejects_bad_values_naming_the_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        LinkProfile(**kwargs)


def test_profile_round_trips_and_rejects_unknown_fields() -> None:
    p = LinkProfile(delay_s=0.25, jitter_s=0.01, loss=0.1, rate_bytes_s=1e5, outages=[(1, 2)])
    assert LinkProfile.from_dict(json.loads(json.dumps(p.to_dict()))) == p
    assert p.outages == ((1.0, 2.0),)
    assert p.queue_limit_bytes == 50_000  # half a second at 100 kB/s
    assert LinkProfile().queue_limit_bytes == math.inf
    with pytest.raises(ValueError, match="delay_ms"):
        LinkProfile.from_dict({"delay_ms": 3})


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"hosts": ("ground",)}, "hosts"),
        ({"hosts": ("ground", "ground")}, "hosts"),
        ({"hosts": ("ground", "mid")}, "hosts"),
        ({"hosts": ("Ground", "edge")}, "hosts"),
        ({"subnet": "8.8.8.0/24"}, "subnet"),
        ({"subnet": "10.77.0.0/31"}, "subnet"),
        ({"subnet": "nonsense"}, "subnet"),
        ({"name": "Bad-Name"}, "name"),
        ({"mtu": 100}, "mtu"),
        ({"profile": LinkProfile(), "delay_s": 1.0}, "not both"),
        ({"reverse": 0.5}, "reverse"),
        ({"congestion": "nosuch"}, "congestion: 'nosuch' is not a TCP congestion control"),
    ],
)
def test_emulator_rejects_bad_arguments(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        LinkEmulator(**kwargs)


def test_emulator_names_and_addresses_without_starting() -> None:
    link = LinkEmulator(
        delay_s=0.1, reverse=LinkProfile(loss=0.2), name="abc", subnet="10.77.5.0/24"
    )
    assert link.addresses == {"ground": "10.77.5.1", "edge": "10.77.5.2"}
    assert link.directions == ("ground->edge", "edge->ground")
    assert link.netns("edge") == f"{PREFIX}-abc-edge"
    assert link.exec_argv("edge", ["true"]) == ["ip", "netns", "exec", f"{PREFIX}-abc-edge", "true"]
    assert link.profiles["edge"].loss == 0.2 and link.profiles["ground"].delay_s == 0.1
    with pytest.raises(ValueError, match="host"):
        link.addr("sky")
    link.close()  # never started: nothing to do, no error


@pytest.mark.parametrize(
    ("text", "seconds"),
    [("250ms", 0.25), ("1.5s", 1.5), ("2", 2.0), ("2min", 120.0), ("500us", 5e-4), ("0", 0.0)],
)
def test_parse_duration(text: str, seconds: float) -> None:
    assert link_cli.parse_duration(text) == pytest.approx(seconds)


@pytest.mark.parametrize(
    ("text", "bytes_s"),
    [("1mbit", 125_000), ("512kbit", 64_000), ("100kB", 100_000), ("1MB/s", 1e6),
     ("64KiB", 65_536), ("125000", 125_000), ("8mbps", 1e6)],
)
def test_parse_rate(text: str, bytes_s: float) -> None:
    assert link_cli.parse_rate(text) == pytest.approx(bytes_s)


@pytest.mark.parametrize(
    ("func", "text"),
    [(link_cli.parse_duration, "fast"), (link_cli.parse_duration, "3parsecs"),
     (link_cli.parse_rate, "0kB"), (link_cli.parse_rate, "lots"),
     (link_cli.parse_fraction, "1.5"), (link_cli.parse_fraction, "x"),
     (link_cli.parse_outage, "5s"), (link_cli.parse_outage, "5s:0")],
)
def test_cli_parsers_reject_bad_input(func, text: str) -> None:
    import argparse

    with pytest.raises(argparse.ArgumentTypeError):
        func(text)


def test_cli_builds_profiles_from_options() -> None:
    argv = ["link", "run", "--delay", "250ms", "--loss", "10%", "--reverse-delay", "1s",
            "--outage", "5s:10s", "--rate", "1mbit", "--", "a", "x", ":::", "b"]
    a = build_parser().parse_args(argv)
    kw = link_cli._link_kwargs(a)
    assert kw["profile"] == LinkProfile(delay_s=0.25, loss=0.1, rate_bytes_s=125_000,
                                        outages=((5.0, 10.0),))
    assert kw["reverse"] == LinkProfile(delay_s=1.0, loss=0.1, rate_bytes_s=125_000,
                                        outages=((5.0, 10.0),))
    assert link_cli._split_commands(a.commands) == [["a", "x"], ["b"]]
    assert link_cli._substitute(["tcp/{ground}:7447"], {"ground": "10.77.0.1"}) == [
        "tcp/10.77.0.1:7447"
    ]


# --------------------------------------------------------------------------- link tests


@pytest.mark.link
def test_one_way_delay_each_direction_jitter_and_arp() -> None:
    fwd = LinkProfile(delay_s=0.08, jitter_s=0.01)
    rev = LinkProfile(delay_s=0.15)
    n = 33
    with emulated_link(fwd, reverse=rev, seed=5) as link:  # dynamic ARP: it crosses the link
        r = linkprobe.measure_rtt(link, "ground", "edge",
                                  burst=linkprobe.Burst(count=n, interval_s=0.1))
        stats = link.stats()
    assert r.seqs == list(range(n)), "no loss configured: every probe answered"
    # probe 0 waited for ARP: request out (0.08 +- jitter), reply back (0.15), then itself out;
    # probes 1 and 2 (sent 0.1 s and 0.2 s later) may have waited too
    assert r.forward_s[0] > 0.08 + 0.15 + 0.08 - 4 * 0.01 * math.sqrt(2)
    f, b = r.forward_s[3:], r.reverse_s
    se = 0.01 / math.sqrt(len(f))
    assert abs(statistics.fmean(f) - 0.08) < 4 * se + SCHED, f
    assert 0.01 * 0.45 < statistics.stdev(f) < 0.01 * 1.6 + SCHED, f
    assert min(b) >= 0.15 - 5e-4, b  # a delay is never shortened
    assert statistics.median(b) < 0.15 + SCHED, b
    assert max(b) < 0.15 + 0.05, b
    for s in stats.values():
        assert s.dropped == 0 and s.rx_frames == s.tx_frames >= n + 1  # + ARP


@pytest.mark.link
@pytest.mark.slow
def test_loss_fraction_is_binomial_and_seeded() -> None:
    n, p = 1500, 0.1
    lost_sets = {}
    for run, seed in enumerate((1, 1, 2)):
        with emulated_link(LinkProfile(loss=p), reverse=LinkProfile(), seed=seed,
                           static_neighbors=True) as link:
            r = linkprobe.one_way(link, "ground", "edge", idle_s=0.5, burst=linkprobe.Burst(
                count=n, interval_s=5e-4, port=47001))
            st = link.stats()["ground->edge"]
        lost = set(range(n)) - set(r.seqs)
        assert len(r.seqs) == len(set(r.seqs)), "no duplicates"
        assert st.lost == len(lost), "every missing datagram was dropped by the emulated loss"
        assert st.dropped == st.lost and st.rx_frames == n
        assert abs(len(lost) / n - p) < 4 * math.sqrt(p * (1 - p) / n), len(lost)
        lost_sets[run] = lost
    assert lost_sets[0] == lost_sets[1], "same seed, same frames: same losses"
    assert lost_sets[0] != lost_sets[2]


@pytest.mark.link
def test_jitter_keeps_order_unless_reorder_is_set() -> None:
    n = 300
    for reorder in (False, True):
        prof = LinkProfile(delay_s=0.02, jitter_s=0.01, reorder=reorder)
        with emulated_link(prof, static_neighbors=True) as link:
            r = linkprobe.one_way(link, "ground", "edge", idle_s=0.3, burst=linkprobe.Burst(
                count=n, interval_s=1e-3, port=47001))
        assert sorted(r.seqs) == list(range(n))
        inversions = sum(1 for a, b in zip(r.seqs, r.seqs[1:], strict=False) if b < a)
        if reorder:
            assert inversions > 20  # 10 ms jitter over 1 ms spacing reorders a lot
        else:
            assert inversions == 0
            assert min(r.delays_s) >= 0.0


@pytest.mark.link
@pytest.mark.slow
def test_rate_limit_spacing_queue_drops_and_tcp_goodput() -> None:
    rate = 200_000.0
    with emulated_link(LinkProfile(rate_bytes_s=rate, queue_bytes=1_000_000), reverse=LinkProfile(),
                       static_neighbors=True) as link:
        # 1000-byte frames (958 B payload + 42 B of headers) offered at 1 MB/s, 5 x the rate:
        # they leave the bottleneck one per 1000 / rate = 5 ms
        r = linkprobe.one_way(link, "ground", "edge", idle_s=0.5, burst=linkprobe.Burst(
            count=150, interval_s=1e-3, size=958, port=47001))
        assert r.seqs == list(range(150))
        gaps = [b - a for a, b in zip(r.t_recv, r.t_recv[1:], strict=False)]
        assert statistics.median(gaps) == pytest.approx(1000 / rate, rel=0.03)
        assert r.t_recv[-1] - r.t_recv[0] == pytest.approx(149 * 1000 / rate, rel=0.03)

        # a 10 kB queue takes 10 frames; then 1 in 5 offered fits: ~ 10 + 150 ms x 200 B/ms
        link.set_profile("ground->edge", queue_bytes=10_000)
        before = link.stats()["ground->edge"]
        r = linkprobe.one_way(link, "ground", "edge", idle_s=0.5, burst=linkprobe.Burst(
            count=150, interval_s=1e-3, size=958, port=47011))
        st = link.stats()["ground->edge"]
        drops = st.queue_drops - before.queue_drops
        assert drops + len(r.seqs) == 150
        assert 30 <= len(r.seqs) <= 50, len(r.seqs)

        # TCP through a 400 kB/s bottleneck: goodput is the rate times payload/frame, 1448/1514
        link.set_profile("ground->edge", rate_bytes_s=400_000.0, queue_bytes=None)
        tp = linkprobe.tcp_throughput(link, "ground", "edge", 1_000_000)
        stats = link.stats()
    assert tp["bytes_per_s"] == pytest.approx(400_000 * 1448 / 1514, rel=0.06)
    for s in stats.values():
        assert s.oversize_drops == 0, "offloads are off: no frame above the MTU"
        assert s.send_errors == 0 and s.socket_drops == 0


def _window_hits(t: float, windows: list[tuple[float, float]], margin: float) -> bool:
    return any(a - margin <= t <= b + margin for a, b in windows)


@pytest.mark.link
@pytest.mark.slow
def test_outages_cut_traffic_then_it_resumes() -> None:
    interval, n = 0.01, 350
    with emulated_link(outages=[(2.0, 0.4)], static_neighbors=True) as link:
        t0 = time.monotonic() - control(link.state_dir, {"op": "ping"})["uptime_s"]
        sink = HostProcess(link, "edge", [sys.executable, "-m", "sim.link", "sink",
                                          "--bind", link.addr("edge"), "--port", "47020",
                                          "--idle", "0.5", "--expect", str(n)])
        sink.wait_for("ready", 10)
        sender = HostProcess(link, "ground", [sys.executable, "-m", "sim.link", "send",
                                              "--to", link.addr("edge"), "--port", "47020",
                                              "--count", str(n), "--interval", str(interval)])
        time.sleep(max(0.0, t0 + 1.0 - time.monotonic()))
        a0 = time.monotonic()
        link.outage(0.3)  # runtime outage: [a0, a0 + 0.3]
        a1 = time.monotonic()
        assert link.stats()["ground->edge"].down
        time.sleep(max(0.0, t0 + 2.8 - time.monotonic()))
        c0 = time.monotonic()
        link.cut()
        time.sleep(0.2)
        link.restore()
        c1 = time.monotonic()
        assert not link.stats()["ground->edge"].down
        sent = json.loads(sender.wait_for(r"^\{", 20))
        got = json.loads(sink.wait_for(r"^\{", 20))
        st = link.stats()["ground->edge"]
    assert sent["t_first"] < t0 + 0.9 and sent["t_last"] > t0 + 3.2, "sends span all outages"
    windows = [(a0, a1 + 0.3), (t0 + 2.0, t0 + 2.4), (c0, c1)]
    received = set(got["seqs"])
    lost = sorted(set(range(n)) - received)
    assert st.lost == 0 and st.outage_drops == len(lost) > 0
    margin = 0.015
    for seq in lost:  # the sender keeps an absolute schedule: seq i leaves at t_first + i * dt
        t = sent["t_first"] + seq * interval
        assert _window_hits(t, windows, margin), (seq, t - t0)
    for ts in got["t_send"]:  # nothing sent deep inside an outage came through
        assert not _window_hits(ts, [(a + margin, b - margin) for a, b in windows], 0.0), ts - t0
    for a, b in windows:
        in_window = [s for s in lost if a - margin <= sent["t_first"] + s * interval <= b + margin]
        assert abs(len(in_window) - (b - a) / interval) <= 3, (a - t0, b - t0, len(in_window))
    assert max(received) == n - 1, "traffic resumed after the last outage"


ZENOH_ROUTER_SUB = r"""
import json, sys, time, zenoh
addr, n, timeout = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
conf = {"mode": "router", "listen": {"endpoints": [f"tcp/{addr}:7447"]},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}}}
got = []
with zenoh.open(zenoh.Config.from_json5(json.dumps(conf))) as s:
    sub = s.declare_subscriber("iitest/link/seq",
                               lambda sm: got.append(int(sm.payload.to_string())))
    print("ready", flush=True)
    end = time.monotonic() + timeout
    while len(got) < n and time.monotonic() < end:
        time.sleep(0.02)
    sub.undeclare()
    print(json.dumps({"got": got}), flush=True)
"""

ZENOH_PUB = r"""
import json, sys, time, zenoh
addr, n, interval = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
conf = {"mode": "client", "connect": {"endpoints": [f"tcp/{addr}:7447"], "timeout_ms": -1},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}}}
with zenoh.open(zenoh.Config.from_json5(json.dumps(conf))) as s:
    pub = s.declare_publisher("iitest/link/seq", reliability=zenoh.Reliability.RELIABLE,
                              congestion_control=zenoh.CongestionControl.BLOCK)
    while not pub.matching_status.matching:
        time.sleep(0.02)
    print("matched", flush=True)
    for i in range(n):
        pub.put(str(i))
        time.sleep(interval)
    print("published", flush=True)
    time.sleep(300)  # keep the session (and its unsent data) until the test ends it
"""


@pytest.mark.link
@pytest.mark.slow
def test_zenoh_reliable_pub_sub_in_order_under_delay_and_loss() -> None:
    n = 200
    with emulated_link(delay_s=0.2, loss=0.1, seed=1) as link:
        router = HostProcess(link, "ground", python_argv(ZENOH_ROUTER_SUB, link.addr("ground"),
                                                         n, 60), name="router+sub")
        router.wait_for("ready", 20)
        pub = HostProcess(link, "edge", python_argv(ZENOH_PUB, link.addr("ground"), n, 0.01),
                          name="client pub")
        got = json.loads(router.wait_for(r"^\{", 90))["got"]
        stats = link.stats()
        assert "published" in pub.stdout_lines, pub.tail()
    missing = sorted(set(range(n)) - set(got))[:10]
    assert got == list(range(n)), f"{len(got)} samples, in order: {got == sorted(got)}; {missing}"
    for d, s in stats.items():
        assert s.lost > 0, f"{d}: the loss really hit the session"


TCP_PAIR = """
import socket, sys, time
if sys.argv[1] == "serve":
    s = socket.create_server((sys.argv[2], 47100))
    print("listening", flush=True)
    c, _ = s.accept()
else:
    c = socket.create_connection((sys.argv[2], 47100))
print("connected", flush=True)
time.sleep(30)
"""


def _tcp_algorithms(link: LinkEmulator, host: str) -> list[str]:
    """The congestion control of each established TCP connection in ``host``'s namespace."""
    out = link.run(host, ["ss", "-tin", "state", "established"], capture_output=True,
                   text=True, check=True).stdout
    return re.findall(r"^\s+(?:ts |sack |ecn |ecnseen |fastopen )*([a-z]+) wscale", out, re.M)


@pytest.mark.link
def test_congestion_sets_the_tcp_algorithm_of_every_connection_across_the_link() -> None:
    default = open("/proc/sys/net/ipv4/tcp_congestion_control").read().strip()
    other = "reno" if default != "reno" else "cubic"
    for congestion, expect in ((other, other), (None, default)):
        with emulated_link(delay_s=0.01, congestion=congestion, static_neighbors=True) as link:
            server = HostProcess(link, "ground", python_argv(TCP_PAIR, "serve",
                                                             link.addr("ground")))
            server.wait_for("listening", timeout_s=10)
            client = HostProcess(link, "edge", python_argv(TCP_PAIR, "connect",
                                                           link.addr("ground")))
            client.wait_for("connected", timeout_s=10)
            server.wait_for("connected", timeout_s=10)
            # both ends: the connecting socket and the one the listener accepted
            assert _tcp_algorithms(link, "edge") == [expect]
            assert _tcp_algorithms(link, "ground") == [expect]


@pytest.mark.link
def test_teardown_kills_everything_even_when_the_body_raises() -> None:
    seen: dict = {}
    with pytest.raises(RuntimeError, match="boom"):
        with emulated_link(delay_s=0.01) as link:
            seen["tracked"] = link.popen("ground", ["sleep", "300"])
            seen["untracked"] = subprocess.Popen(link.exec_argv("edge", ["sleep", "300"]))
            link.run("ground", ["sh", "-c", "sleep 300 >/dev/null 2>&1 &"])  # a daemon
            deadline = time.monotonic() + 5
            while len(link.pids("ground")) < 2 and time.monotonic() < deadline:
                time.sleep(0.02)
            seen["pids"] = link.pids("ground") + link.pids("edge") + link.pids("mid")
            seen["forwarder"] = link.forwarder_pid
            seen["link"] = link
            assert len(seen["pids"]) == 4 and seen["forwarder"] in seen["pids"]
            raise RuntimeError("boom")
    link = seen["link"]
    assert seen["untracked"].wait(timeout=5) == -signal.SIGKILL
    assert seen["tracked"].poll() is not None
    deadline = time.monotonic() + 5
    while any(netns.is_alive(p) for p in seen["pids"]) and time.monotonic() < deadline:
        time.sleep(0.02)
    assert not [p for p in seen["pids"] if netns.is_alive(p)]
    assert leftovers(link) == []
    assert link.final_stats is not None and set(link.final_stats) == set(link.directions)
    assert read_state(link.name) is None


OWNER = r"""
import subprocess, sys, time
from sim.link.emulator import LinkEmulator
link = LinkEmulator(name=sys.argv[1]).start()
p = subprocess.Popen(link.exec_argv("ground", ["sleep", "300"]))
print(link.forwarder_pid, p.pid, flush=True)
time.sleep(300)
"""


@pytest.mark.link
def test_owner_killed_forwarder_tears_down_and_stale_cleanup() -> None:
    name = f"owner{os.getpid()}"
    owner = subprocess.Popen(python_argv(OWNER, name), stdout=subprocess.PIPE, text=True,
                             env=host_env())
    try:
        fwd_pid, sleep_pid = map(int, owner.stdout.readline().split())
        assert netns.list_netns(f"{PREFIX}-{name}-")
        owner.kill()  # no teardown by the owner: the forwarder notices within 0.5 s
        owner.wait()
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and (
            netns.list_netns(f"{PREFIX}-{name}-") or netns.is_alive(fwd_pid)
        ):
            time.sleep(0.05)
        assert not netns.list_netns(f"{PREFIX}-{name}-")
        assert not netns.is_alive(fwd_pid) and not netns.is_alive(sleep_pid)
        assert read_state(name) is None
    finally:
        owner.kill()
        owner.wait()
        cleanup_stale()

    # leftovers with no live owner go; a live link is left alone
    stale = f"stale{os.getpid()}"
    netns.add(f"{PREFIX}-{stale}-ground")
    netns.add(f"{PREFIX}-{stale}-mid")
    with emulated_link(name=f"live{os.getpid()}") as live:
        removed = cleanup_stale()
        assert live.name not in removed  # (stale ones may go by a parallel run's clean-up)
        assert not netns.list_netns(f"{PREFIX}-{stale}-")
        assert all(netns.exists(ns) for ns in live.namespaces)
        assert control(live.state_dir, {"op": "ping"})["ok"]


def _ii(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "ground", *args], capture_output=True, text=True,
                          timeout=timeout, env=host_env())


@pytest.mark.link
def test_cli_up_status_exec_cut_down_and_run() -> None:
    name = f"cli{os.getpid()}"
    try:
        up = _ii("link", "up", "--name", name, "--delay", "10ms", "--reverse-loss", "0.5")
        assert up.returncode == 0, up.stderr
        assert "10.77.0.1" in up.stdout and f"ii link down {name}" in up.stdout
        ex = _ii("link", "exec", name, "edge", "--", "ip", "-4", "-o", "addr", "show", "dev",
                 "link0")
        assert ex.returncode == 0 and "10.77.0.2/24" in ex.stdout, ex.stderr
        # long enough to outlast a slow ``status`` on a loaded machine (restored below)
        assert _ii("link", "cut", name, "--for", "120s").returncode == 0
        st = json.loads(_ii("link", "status", name, "--json").stdout)[name]
        dirs = st["stats"]["directions"]
        assert dirs["ground->edge"]["down"] and dirs["edge->ground"]["profile"]["loss"] == 0.5
        assert dirs["ground->edge"]["profile"]["delay_s"] == 0.01
        assert _ii("link", "restore", name).returncode == 0
        cp = _ii("link", "set", name, "--loss", "0.2", "--direction", "ground->edge")
        assert cp.returncode == 0, cp.stderr
        st = json.loads(_ii("link", "status", name, "--json").stdout)[name]
        assert not st["stats"]["directions"]["ground->edge"]["down"]
        assert st["stats"]["directions"]["ground->edge"]["profile"]["loss"] == 0.2
        assert "ground->edge" in _ii("link", "status").stdout
        down = _ii("link", "down", name)
        assert down.returncode == 0, down.stderr
        assert not netns.list_netns(f"{PREFIX}-{name}-") and read_state(name) is None
        assert _ii("link", "down", name).returncode == 1  # no such link any more
    finally:
        _ii("link", "down", name)

    py = sys.executable
    run = _ii("link", "run", "--delay", "20ms", "--reverse-delay", "40ms", "--",
              py, "-m", "sim.link", "echo", "--bind", "{ground}", "--port", "47030",
              ":::", "sh", "-c", f"sleep 0.5; {py} -m sim.link probe --to "
              "$II_LINK_ADDR_GROUND --port 47030 --count 5 --interval 0.1 --wait 0.5")
    assert run.returncode == 0, run.stderr
    res = json.loads([ln for ln in run.stdout.splitlines() if ln.startswith('{"sent"')][0])
    assert res["seqs"] == [0, 1, 2, 3, 4]
    # never early; late by at most 0.1 s (a userspace forwarder on a loaded machine: 0.02 s
    # held at load 3, not at load 15)
    assert all(0.04 - 5e-4 <= d < 0.04 + 0.1 for d in res["forward_s"][1:])  # edge -> ground
    assert all(0.02 - 5e-4 <= d < 0.02 + 0.1 for d in res["reverse_s"])
    assert sorted(res["forward_s"][1:])[len(res["forward_s"][1:]) // 2] > sorted(
        res["reverse_s"])[len(res["reverse_s"]) // 2]  # the two directions' delays differ
    assert "edge->ground: frames in" in run.stderr
    run_name = re.search(r"\[ii link\] link (\w+) up", run.stderr).group(1)
    assert not netns.list_netns(f"{PREFIX}-{run_name}-") and read_state(run_name) is None
