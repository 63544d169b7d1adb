"""``ii bench link``: a whole mission over Zenoh under several links, against loopback.

For each link profile a router and the ground run on the ground host and the edge (simulated
arm, moving in real time with ``time_scale`` 1: the NXT move times of :mod:`sim.arm`) on the
edge host; between the two hosts every frame crosses the userspace link emulator of
:mod:`sim.link.emulator` (network namespaces: needs root).  Each profile runs at plan depth 1
and at the chosen depth D (contingent plans, the ground handing readings to the mission every
``edge_lag`` readings while the edge walks on); the loopback profile at D = 1 runs first, in the
same bench, as the baseline.  Printed per run:

* plan depth D; ``to loop``: mission wall time / the loopback D = 1 wall time of the same
  mission (the issue's figure of merit);

* readings, mission wall time (s; from the first inference to the result, startup excluded);
* ideal = readings x one round trip (2 x one-way delay) + the ground's compute time (s), plus
  the outage's duration for the outage profile (nothing can cross the link then);
* ratio = wall / ideal (1.0 would be a link that costs nothing beyond its propagation delay);
* round trips per reading: measure requests sent (retries included) plus retry journal queries,
  per reading (1.0 on a perfect link); retries; duplicates the ground ignored;
* ping: the round trip at start (s): the mission's ``MissionStart`` answered by the edge's
  status (or an answered catch-up journal query); lost frames (both
  directions, counted by the emulator); latency request -> reading, median and max (s; for a
  plan node: from the first plan holding it being sent to the mission's taking its reading);
  delivery, median and max (s): from the edge's publishing a reading (its stamp) to the
  ground's first copy of it (``del``: the link alone; the hosts share one clock);
* readings the edge journaled for the mission that the mission did not use (``unused``: a plan
  replaced after the edge had walked on), never repeated ones.

``edge_sessions`` > 1 (``--edge-sessions N``): the edge serves the profiles' runs on N Zenoh
sessions (N TCP connections across the emulated link, every message sent on each); the
ground's copies are counted in ``dups``.

``congestion`` (``--congestion auto|host|NAME``): the TCP congestion control of both emulated
hosts' route over the link (``ip route ... congctl``).  ``auto``, the default, is deploy/README's
advice: ``cubic`` on a link of 2 s or more one way (``delay-5s``), the host's default elsewhere.
BBR, this machine's default, enters PROBE_RTT (4 packets in flight for a round trip) whenever its
10 s minimum-RTT window expires: at 5 s one way that is half the time, and the edge's readings
queued behind it (``delivery`` median 6.4-8.3 s instead of 5.0).  Rows carry the one in force.

``seeds`` (``--seeds 1,2,3``): the bench runs once per seed (its own loopback baseline each),
then prints per profile and depth the ratios of every seed, their median and the pooled ratio
(the sum of the walls over the sum of their baselines, :func:`pool_rows`): one seed's ratio
moves with its baseline (a D = 1 mission pays each step's compute in series) and with the
readings its path takes.

Without root only the ``loopback`` profile runs (router, edge and ground on 127.0.0.1).
Benchmarks print figures; they assert nothing about time.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from ground.records import PLAN_MAX_POLICY, PLAN_MAX_TAIL
from ground.remote.launcher import Child, router_argv
from protocol.session import MAX_SESSIONS, free_port, long_link_transport

PROFILES: dict[str, dict[str, Any]] = {
    "loopback": {"link": None},
    "lan-5ms": {"link": {"delay_s": 0.005}},
    "delay-250ms": {"link": {"delay_s": 0.25}},
    "delay-1s-loss-10pc": {"link": {"delay_s": 1.0, "loss": 0.10}},
    "outage-10s": {"link": {"delay_s": 0.05}, "outage_s": 10.0},
    "delay-5s": {"link": {"delay_s": 5.0}},
    "outage-60s": {"link": {"delay_s": 0.05}, "outage_s": 60.0},
}
"""Profile name -> LinkEmulator keyword arguments (None: no link) and an optional outage (s)
started when half of the readings are in."""

LONG_LINK_DELAY_S = 2.0
"""One-way delay (s) from which ``--congestion auto`` gives the link's route
:data:`LONG_LINK_CONGESTION` (deploy/README's advice): a round trip of 4 s or more holds more
than BBR's 4-packet PROBE_RTT window of readings at the arm's one per second."""
LONG_LINK_CONGESTION = "cubic"
"""The TCP congestion control advised for a link of :data:`LONG_LINK_DELAY_S` or more."""
CONGESTION_CHOICES = ("auto", "host")
"""``--congestion`` besides a kernel's algorithm names: ``auto`` (:data:`LONG_LINK_CONGESTION`
on links of :data:`LONG_LINK_DELAY_S` one way or more, the host's default elsewhere) and
``host`` (the host's default everywhere)."""


def profile_congestion(profile: str, congestion: str) -> str | None:
    """The TCP congestion control ``--congestion congestion`` gives ``profile``'s link route
    (None: the host's default; always None for ``loopback``, which has no link)."""
    link_kw = PROFILES[profile]["link"]
    if link_kw is None or congestion == "host":
        return None
    if congestion == "auto":
        long = float(link_kw.get("delay_s", 0.0)) >= LONG_LINK_DELAY_S
        return LONG_LINK_CONGESTION if long else None
    return congestion


@dataclass(frozen=True)
class LinkBenchConfig:
    """Options of ``ii bench link``.

    profiles: names of :data:`PROFILES` to run, in this order.
    scene: the edge's true shape, as its ``--scene`` text (cm, degrees).
    seed: mission and sensor seed.
    tolerance_cm: mission stopping tolerance, cm (0.7: about 10 readings).
    n_live: nested-sampling live points.
    timeout_s: give up a profile after this many seconds.
    edge_heartbeat_s: seconds between the edge's status messages (None: the edge's default).
    json_path: also write the rows as JSON here.
    keep_dir: keep each run's logs, journal and mission log under this directory.
    plan_depth: the chosen D (> 1) each profile also runs at (1: only D = 1; ``"auto"``: the
        ground chooses it from the measured round trip, move and compute times).
    edge_lag: readings of a walk handed to the mission at once with D > 1 (None: the whole walk).
    time_scale: the simulated arm's wall seconds per second of NXT motion (1: real time).
    transport: Zenoh transport of the link (``tcp``, ``tls``, ``quic``, ``udp``).
    skip_d1: run the profiles at the chosen D only (the loopback D = 1 baseline still runs).
    tcp_thin: set ``net.ipv4.tcp_thin_linear_timeouts=1`` in both host namespaces (Linux: the
        retransmission timeout of a TCP stream with fewer than 4 packets in flight is not
        doubled for its first 6 retransmissions; a host setting a deployment can make too).
    edge_sessions: Zenoh sessions the edge serves on in the profiles' runs (``ii edge
        --sessions``, the ground told ``--edge-sessions``): that many TCP connections across
        the link, each message sent on each; the loopback D = 1 baseline keeps 1 (today's
        mission).
    edge_sporadic: the edge's publishers send their sequence-number heartbeat only after
        a publication (``ii edge --sporadic-heartbeat``) in the profiles' runs.
    seeds: several seeds, each a bench of its own (its loopback baseline included), pooled at
        the end (:func:`pool_rows`); empty: ``seed`` alone.
    plan_tail: readings of the tail below each plan leaf in the D > 1 runs (``ii ground
        --plan-tail``; 0: none).
    plan_policy: readings of the policy below each plan's tree in the D > 1 runs (``ii ground
        --plan-policy``; 0: none).
    congestion: TCP congestion control of the emulated hosts' link route
        (:func:`profile_congestion`: ``auto``, ``host`` or an algorithm of this kernel).
    """

    profiles: tuple[str, ...] = tuple(PROFILES)
    scene: str = "circle:11,16,4.5"
    seed: int = 1
    tolerance_cm: float = 0.7
    n_live: int = 120
    timeout_s: float = 600.0
    edge_heartbeat_s: float | None = None
    json_path: Path | None = None
    keep_dir: Path | None = None
    plan_depth: int | str = "auto"
    edge_lag: int | None = 1
    time_scale: float = 1.0
    transport: str = "tcp"
    skip_d1: bool = False
    tcp_thin: bool = False
    edge_sessions: int = 1
    edge_sporadic: bool = False
    seeds: tuple[int, ...] = ()
    plan_tail: int = 0
    congestion: str = "auto"
    plan_policy: int = 0


TRANSPORTS = ("tcp", "tls", "quic", "udp")


@dataclass
class Row:
    """The figures of one run (times in s)."""

    profile: str
    plan_depth: int | str
    transport: str
    readings: int
    edge_readings: int
    wall_s: float
    compute_s: float
    rtt_s: float
    ideal_s: float
    ratio: float
    outage_s: float
    rt_per_reading: float
    retries: int
    duplicates: int
    ping_s: float | None
    lost_frames: int
    latency_median_s: float
    latency_max_s: float
    tree_depth: int = 1
    edge_sessions: int = 1
    delivery_median_s: float = 0.0
    delivery_max_s: float = 0.0
    loopback_wall_s: float = float("nan")
    ratio_to_loopback: float = float("nan")
    seed: int = 1
    plan_tail: int = 0
    congestion: str = "host"
    plan_policy: int = 0

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


@dataclass(frozen=True)
class Pooled:
    """One profile at one depth over several seeds (times in s): the seeds, each seed's
    readings and ratio to its own loopback baseline, the pooled ratio (the sum of the walls
    over the sum of the baselines) and the median of the ratios."""

    profile: str
    plan_depth: int | str
    seeds: tuple[int, ...]
    readings: tuple[int, ...]
    ratios: tuple[float, ...]
    wall_s: float
    loopback_wall_s: float
    pooled_ratio: float
    median_ratio: float

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def pool_rows(rows: Sequence[Row]) -> list[Pooled]:
    """The rows of several seeds' benches grouped by profile and depth, in their first order;
    the loopback D = 1 baselines (ratio 1 by definition) are left out.  Raises ValueError for a
    row without a finite baseline."""
    groups: dict[tuple[str, str], list[Row]] = {}
    for r in rows:
        if (r.profile, str(r.plan_depth)) == ("loopback", "1"):
            continue
        if not (r.loopback_wall_s > 0):
            raise ValueError(f"pool: {r.profile} (seed {r.seed}) has no loopback baseline")
        groups.setdefault((r.profile, str(r.plan_depth)), []).append(r)
    out = []
    for rs in groups.values():
        wall = sum(r.wall_s for r in rs)
        base = sum(r.loopback_wall_s for r in rs)
        ratios = tuple(r.wall_s / r.loopback_wall_s for r in rs)
        out.append(Pooled(profile=rs[0].profile, plan_depth=rs[0].plan_depth,
                          seeds=tuple(r.seed for r in rs),
                          readings=tuple(r.readings for r in rs), ratios=ratios, wall_s=wall,
                          loopback_wall_s=base, pooled_ratio=wall / base,
                          median_ratio=statistics.median(ratios)))
    return out


def format_pooled(pooled: Sequence[Pooled]) -> str:
    """The pooled table: per profile and depth, every seed's ratio, the median and the pooled
    ratio."""
    head = f"{'profile':<20} {'D':>4} {'pooled':>6} {'median':>6}  ratio to loopback per seed"
    lines = [head, "-" * len(head)]
    for g in pooled:
        per = " ".join(f"{s}:{r:.2f}" for s, r in zip(g.seeds, g.ratios, strict=True))
        lines.append(f"{g.profile:<20} {str(g.plan_depth):>4} {g.pooled_ratio:>6.2f} "
                     f"{g.median_ratio:>6.2f}  {per}")
    return "\n".join(lines)


def _can_emulate() -> str | None:
    if os.geteuid() != 0:
        return "needs root for network namespaces"
    if shutil.which("ip") is None:
        return "needs the `ip` command (iproute2)"
    return None


def _wait_progress(log_path: Path, n: int, child: Any, timeout_s: float) -> None:
    """Wait until the ground's stderr log holds the progress line of step ``n`` or a later
    one (with plans, the readings of a walk arrive together)."""
    rx = re.compile(r"^\[\s*(\d+) readings\]", re.M)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and child.alive():
        if log_path.exists() and any(int(m.group(1)) >= n for m in
                                     rx.finditer(log_path.read_text(errors="replace"))):
            return
        time.sleep(0.05)


def _edge_readings(journal: Path) -> int:
    """Readings in the edge's journal (one mission per run), counted by ``ii journal dump``
    in its own process (the ground never imports the edge)."""
    out = subprocess.run([sys.executable, "-m", "edge", "journal", "dump", str(journal)],
                         capture_output=True, text=True, timeout=120, check=False).stdout
    n = 0
    for line in out.splitlines():
        try:
            rec = json.loads(line).get("record", {})
        except ValueError:
            continue
        n += rec.get("t") == "answer" and rec.get("kind") == "reading"
    return n


MAKE_CERTS = Path(__file__).resolve().parents[2] / "deploy" / "make-certs.sh"
"""The private CA script of ``deploy/`` (the bench's TLS and QUIC runs use its certificates)."""


def _zenoh_configs(run_dir: Path, transport: str, router_host: str,
                   delay_s: float) -> tuple[Path, Path]:
    """(router config, client config) files of one run.

    ``tls/`` and ``quic/``: certificates of ``deploy/make-certs.sh`` (the router's naming
    ``router_host``), server authentication only (no access control, no passwords: the bench
    measures the transport, ``deploy/`` secures it).  Every transport: the handshake timeouts,
    the lease and a blocked send's wait scaled with the one-way delay
    (:func:`protocol.session.long_link_transport`, as ``deploy/render_config.py
    --one-way-delay`` renders them).
    """
    common = long_link_transport(delay_s)
    router: dict[str, Any] = {"transport": dict(common)}
    client: dict[str, Any] = {"transport": dict(common)}
    if transport in ("tls", "quic"):
        pki = run_dir / "pki"
        done = subprocess.run(["bash", str(MAKE_CERTS), str(pki), f"router={router_host}",
                               "sim"], capture_output=True, text=True, timeout=120, check=False)
        if done.returncode != 0:
            raise RuntimeError(f"make-certs.sh failed: {done.stderr[-500:]}")
        router["transport"]["link"] = {**common["link"], "tls": {
            "root_ca_certificate": str(pki / "ca.pem"),
            "listen_certificate": str(pki / "router.pem"),
            "listen_private_key": str(pki / "router-key.pem")}}
        client["transport"]["link"] = {**common["link"],
                                       "tls": {"root_ca_certificate": str(pki / "ca.pem")}}
    paths = run_dir / "router-zenoh.json5", run_dir / "client-zenoh.json5"
    for path, cfg in zip(paths, (router, client), strict=True):
        path.write_text(json.dumps(cfg))
    return paths


def run_profile(name: str, config: LinkBenchConfig, run_dir: Path,
                depth: int | str = 1, sessions: int | None = None) -> Row:
    """Run one mission under profile ``name`` at plan depth ``depth`` with the edge on
    ``sessions`` Zenoh sessions (None: ``config.edge_sessions``); return its figures
    (RuntimeError on failure)."""
    sessions = config.edge_sessions if sessions is None else int(sessions)
    prof = PROFILES[name]
    link_kw = prof["link"]
    congestion = profile_congestion(name, config.congestion)
    run_dir.mkdir(parents=True, exist_ok=True)
    py = sys.executable
    link = None
    children: list[Child] = []
    try:
        if link_kw is None:
            host = "127.0.0.1"
            endpoint = f"{config.transport}/{host}:{free_port(host)}"

            def argv_on(_host: str, argv: list[str]) -> list[str]:
                return argv
        else:
            from sim.link.emulator import LinkEmulator

            link = LinkEmulator(static_neighbors=True, seed=config.seed, congestion=congestion,
                                **link_kw).start()
            if config.tcp_thin:
                for h in ("ground", "edge"):
                    link.run(h, ["sysctl", "-qw", "net.ipv4.tcp_thin_linear_timeouts=1"],
                             check=True)
            endpoint = f"{config.transport}/{link.addr('ground')}:7447"

            def argv_on(h: str, argv: list[str]) -> list[str]:
                return link.exec_argv(h, argv)  # type: ignore[union-attr]

        zopts = ["--mode", "client", "--connect", endpoint, "--connect-timeout", "-1"]
        delay = float((link_kw or {}).get("delay_s", 0.0))
        rcfg, ccfg = _zenoh_configs(run_dir, config.transport,
                                    endpoint.split("/", 1)[1].rsplit(":", 1)[0], delay)
        rargv = [*router_argv(endpoint), "--config", str(rcfg)]
        zopts += ["--config", str(ccfg)]
        router = Child("router", argv_on("ground", rargv), run_dir / "router.log")
        children.append(router)
        router.wait_line("router ready", 60)
        edge = Child("edge", argv_on("edge", [
            py, "-m", "edge", *zopts, "--journal", str(run_dir / "edge.journal"),
            "--scene", config.scene, "--seed", str(config.seed), "--log-level", "WARNING",
            "--time-scale", str(config.time_scale),
            *([] if sessions == 1 else ["--sessions", str(sessions)]),
            *(["--sporadic-heartbeat"] if config.edge_sporadic and name != "loopback" else []),
            *([] if config.edge_heartbeat_s is None
              else ["--heartbeat", str(config.edge_heartbeat_s)]),
        ]), run_dir / "edge.log")
        children.append(edge)
        stats_path = run_dir / "stats.json"
        ground_log = run_dir / "ground.log"
        ground = Child("ground", argv_on("ground", [
            py, "-m", "ground", "ground", *zopts, "--scene", config.scene, "--seed",
            str(config.seed), "--tolerance", str(config.tolerance_cm), "--n-live",
            str(config.n_live),
            "--no-log", "--stats", str(stats_path),
            "--edge-wait", str(max(120.0, 60.0 * delay)),
            "--plan-depth", str(depth),
            *([] if sessions == 1 else ["--edge-sessions", str(sessions)]),
            *([] if depth == 1 or config.edge_lag is None
              else ["--edge-lag", str(config.edge_lag)]),
            *([] if depth == 1 or not config.plan_tail
              else ["--plan-tail", str(config.plan_tail)]),
            *([] if depth == 1 or not config.plan_policy
              else ["--plan-policy", str(config.plan_policy)]),
        ]), ground_log)
        children.append(ground)
        if prof.get("outage_s") and link is not None:
            _wait_progress(ground_log, 5, ground, config.timeout_s)
            link.outage(float(prof["outage_s"]))
        deadline = time.monotonic() + config.timeout_s
        while ground.alive() and time.monotonic() < deadline:
            time.sleep(0.1)
        if ground.alive():
            raise RuntimeError(f"{name}: the mission did not finish within "
                               f"{config.timeout_s:.0f} s")
        if ground.proc.returncode != 0:
            raise RuntimeError(f"{name}: ground exited with {ground.proc.returncode}\n"
                               f"{ground.tail()}\n{edge.tail()}")
        lost = 0
        if link is not None:
            lost = sum(s.lost for s in link.stats().values())
        st = json.loads(stats_path.read_text())["sim"]
        edge_n = _edge_readings(run_dir / "edge.journal")
    finally:
        for c in reversed(children):
            c.stop()
        if link is not None:
            link.close()
    n = int(st["n_measurements"])
    rtt = 2.0 * float((link_kw or {}).get("delay_s", 0.0))
    compute = float(st["compute_s"])
    wall = float(st["mission_wall_s"])
    outage = float(prof.get("outage_s") or 0.0) if link is not None else 0.0
    ideal = n * rtt + compute + outage
    lat = [float(v) for v in st.get("latencies_s") or []]
    deliv = [float(v) for v in st.get("delivery_s") or []]
    return Row(profile=name, plan_depth=depth, tree_depth=max(1, int(st.get("plan_depth_max")
                                                                     or 1)),
               transport=config.transport, readings=n, edge_sessions=sessions,
               edge_readings=edge_n, wall_s=wall, compute_s=compute, rtt_s=rtt,
               ideal_s=ideal, ratio=wall / ideal if ideal > 0 else float("nan"), outage_s=outage,
               rt_per_reading=float(st["round_trips_per_reading"]), retries=int(st["retries"]),
               duplicates=int(st["duplicates"]), ping_s=st.get("ping_s"), lost_frames=lost,
               latency_median_s=float(statistics.median(lat)) if lat else 0.0,
               latency_max_s=float(max(lat)) if lat else 0.0,
               delivery_median_s=float(statistics.median(deliv)) if deliv else 0.0,
               delivery_max_s=float(max(deliv)) if deliv else 0.0,
               plan_tail=0 if depth == 1 else config.plan_tail,
               plan_policy=0 if depth == 1 else config.plan_policy,
               congestion=congestion or "host")


def format_rows(rows: list[Row]) -> str:
    """The result table."""
    head = (f"{'profile':<20} {'D':>2} {'readings':>8} {'unused':>6} {'wall s':>8} "
            f"{'to loop':>7} {'ideal s':>8} {'ratio':>6} "
            f"{'RT/read':>7} {'retries':>7} {'dups':>5} {'ping s':>7} {'lost fr':>7} "
            f"{'lat med':>7} {'lat max':>7} {'del med':>7} {'del max':>7}")
    lines = [head, "-" * len(head)]
    for r in rows:
        ping = "-" if r.ping_s is None else f"{r.ping_s:.3f}"
        d = str(r.plan_depth) if r.plan_depth != "auto" else f"a{r.tree_depth}"
        lines.append(f"{r.profile:<20} {d:>2} {r.readings:>8d} "
                     f"{r.edge_readings - r.readings:>6d} {r.wall_s:>8.1f} "
                     f"{r.ratio_to_loopback:>7.2f} {r.ideal_s:>8.1f} "
                     f"{r.ratio:>6.2f} {r.rt_per_reading:>7.2f} {r.retries:>7d} "
                     f"{r.duplicates:>5d} {ping:>7} {r.lost_frames:>7d} "
                     f"{r.latency_median_s:>7.2f} {r.latency_max_s:>7.2f} "
                     f"{r.delivery_median_s:>7.2f} {r.delivery_max_s:>7.2f}")
    return "\n".join(lines)


def run(config: LinkBenchConfig) -> int:
    """``ii bench link``: run the profiles, print the table; exit code."""
    names = list(config.profiles)
    unknown = [n for n in names if n not in PROFILES]
    if unknown:
        print(f"ii bench link: --profiles: unknown {', '.join(unknown)} "
              f"(known: {', '.join(PROFILES)})", file=sys.stderr)
        return 2
    if isinstance(config.edge_sessions, bool) or not isinstance(config.edge_sessions, int) \
            or not 1 <= config.edge_sessions <= MAX_SESSIONS:
        print(f"ii bench link: --edge-sessions: must be within [1, {MAX_SESSIONS}], got "
              f"{config.edge_sessions!r}", file=sys.stderr)
        return 2
    for option, value, most in (("--plan-tail", config.plan_tail, PLAN_MAX_TAIL),
                                ("--plan-policy", config.plan_policy, PLAN_MAX_POLICY)):
        if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= most:
            print(f"ii bench link: {option}: must be within [0, {most}] readings, got "
                  f"{value!r}", file=sys.stderr)
            return 2
    if config.plan_policy and config.plan_tail:
        print("ii bench link: --plan-policy and --plan-tail both read below a plan's tree; give "
              "one of them", file=sys.stderr)
        return 2
    if config.congestion not in CONGESTION_CHOICES:
        from sim.link.emulator import available_congestion

        if config.congestion not in (have := available_congestion()):
            print(f"ii bench link: --congestion: {config.congestion!r} is not auto, host or a "
                  f"TCP congestion control this kernel has "
                  f"({', '.join(have) or 'none listed'})", file=sys.stderr)
            return 2
    seeds = tuple(config.seeds) or (config.seed,)
    bad = [v for v in seeds if isinstance(v, bool) or not isinstance(v, int)]
    if bad or len(set(seeds)) != len(seeds):
        print(f"ii bench link: --seeds: expected distinct integers, got "
              f"{','.join(map(str, seeds))}", file=sys.stderr)
        return 2
    why = _can_emulate()
    if why:
        dropped = [n for n in names if PROFILES[n]["link"] is not None]
        names = [n for n in names if PROFILES[n]["link"] is None]
        if dropped:
            print(f"ii bench link: link emulation {why}; skipping {', '.join(dropped)}",
                  file=sys.stderr)
    if config.transport not in TRANSPORTS:
        print(f"ii bench link: --transport: unknown {config.transport!r} (known: "
              f"{', '.join(TRANSPORTS)})", file=sys.stderr)
        return 2
    if config.plan_depth != "auto" and not (isinstance(config.plan_depth, int)
                                            and config.plan_depth >= 1):
        print(f"ii bench link: --plan-depth: must be >= 1, got {config.plan_depth!r}",
              file=sys.stderr)
        return 2
    depths = [1] if config.plan_depth == 1 else [1, config.plan_depth]
    if config.skip_d1 and config.plan_depth != 1:
        depths = [config.plan_depth]
    keep = config.keep_dir
    base = Path(keep) if keep else Path(tempfile.mkdtemp(prefix="ii-bench-link-"))
    rows: list[Row] = []
    failed: list[str] = []
    try:
        for seed in seeds:
            one = replace(config, seed=seed)
            where = base if len(seeds) == 1 else base / f"seed-{seed}"
            got, bad_runs = _run_seed(one, names, depths, where)
            failed += [f"{w} (seed {seed})" if len(seeds) > 1 else w for w in bad_runs]
            if got is None:
                return 1
            _print_seed(one, got)
            rows += got
    finally:
        if not keep:
            shutil.rmtree(base, ignore_errors=True)
    if len(seeds) > 1:
        print(f"\n{len(seeds)} seeds: pooled = the sum of the walls / the sum of their "
              f"loopback D = 1 walls; median of the ratios")
        print(format_pooled(pool_rows(rows)))
    if config.json_path:
        Path(config.json_path).write_text(
            json.dumps([r.to_dict() for r in rows], indent=2) + "\n")
    if failed:
        print(f"failed: {', '.join(failed)}")
        return 1
    return 0


def _run_seed(config: LinkBenchConfig, names: list[str], depths: list[int | str],
              base: Path) -> tuple[list[Row] | None, list[str]]:
    """The loopback D = 1 baseline, then every profile at every depth, for ``config.seed``:
    the rows (None when the baseline failed) and the runs that failed."""
    rows: list[Row] = []
    failed: list[str] = []
    runs = [("loopback", 1)] + [(n, d) for n in names for d in depths
                                if (n, d) != ("loopback", 1)]
    for name, depth in runs:
        print(f"running {name} at D = {depth} (seed {config.seed}) ...", file=sys.stderr,
              flush=True)
        try:
            sessions = 1 if (name, depth) == ("loopback", 1) else config.edge_sessions
            row = run_profile(name, config, base / f"{name}-d{depth}", depth, sessions)
        except RuntimeError as exc:  # the other runs go on; the exit code says it
            print(f"ii bench link: {exc}", file=sys.stderr)
            failed.append(f"{name} at D = {depth}")
            if not rows:  # no baseline: nothing to compare with
                return None, failed
            continue
        row.seed = config.seed
        rows.append(row)
    base_wall = rows[0].wall_s
    for r in rows:
        r.loopback_wall_s = base_wall
        r.ratio_to_loopback = r.wall_s / base_wall if base_wall > 0 else float("nan")
    if "loopback" not in names:
        rows = rows[1:]
    return rows, failed


def _print_seed(config: LinkBenchConfig, rows: list[Row]) -> None:
    """One seed's header line and table."""
    print(f"mission: scene {config.scene}, seed {config.seed}, tolerance {config.tolerance_cm} "
          f"cm, n_live {config.n_live}, arm time scale {config.time_scale:g}, transport "
          f"{config.transport}{' (thin-stream timeouts)' if config.tcp_thin else ''}"
          f", TCP congestion {config.congestion}"
          f"{f', edge sessions {config.edge_sessions}' if config.edge_sessions > 1 else ''}"
          f"{', sporadic heartbeat' if config.edge_sporadic else ''}"
          f"{'' if config.edge_heartbeat_s is None else ', edge status every '}"
          f"{'' if config.edge_heartbeat_s is None else f'{config.edge_heartbeat_s:g} s'}"
          f", edge lag "
          f"{config.edge_lag}{f', plan tail {config.plan_tail}' if config.plan_tail else ''}"
          f"{f', plan policy {config.plan_policy}' if config.plan_policy else ''}"
          f"; to loop = wall / the loopback D = 1 "
          f"wall ({rows[0].loopback_wall_s if rows else float('nan'):.1f} s); ideal = readings "
          f"x 2 x one-way delay + ground compute (+ outage)")
    print(format_rows(rows))


__all__ = ["PROFILES", "LinkBenchConfig", "Pooled", "Row", "format_pooled", "format_rows",
           "pool_rows", "run", "run_profile"]
