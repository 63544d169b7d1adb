"""``ii bench fleet``: N simulated instruments, W pool workers, missions submitted over T s.

Starts one router, ``instruments`` simulated edges (``--time-scale`` real time by default: the
arm moves take their simulated seconds) and ``workers`` pool workers (``ii ground --pool``),
then submits one mission per instrument with ``ii submit`` (spread evenly over ``over_s``
seconds), waits until every mission is done or failed, and prints: missions converged, wall
time, missions per hour per worker, and the workers' CPU per reading (user + system CPU of the
worker processes from ``/proc``, divided by the readings they took, replays not counted).  Then
each mission is run alone (``ii mission --inproc``, same seed and scene) and its readings
compared: the fleet adds, loses and changes no reading.  ``--router-fanout`` measures one
router's deliveries per second instead; ``--replay-cost`` (:func:`replay_cost`) the CPU of a
takeover's replay in one process, full against fast.  Times in seconds.
"""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ground.remote.launcher import PYTHON, Child, child_env, router_argv
from protocol.messages import LeaseRequest, decode
from protocol.session import free_port

SCENE_SEED = 15
"""Seed of the scenes (circle centres and radii) of the benchmark's instruments."""


@dataclass(frozen=True, kw_only=True)
class FleetBenchConfig:
    """instruments: simulated edges (one mission each); workers: pool workers; over_s: the
    submissions are spread over this many seconds; seed: mission i has seed ``seed + i``;
    n_live, tolerance_cm: mission options; time_scale: the edges' wall seconds per simulated
    second of arm motion; lease_s: the edges' lease time; timeout_s: give up after this long;
    compare: also run each mission alone and compare readings; run_dir: keep the files here
    (None: a temporary directory); json_path: also write the figures as JSON."""

    instruments: int = 3
    workers: int = 2
    over_s: float = 10.0
    seed: int = 1
    n_live: int = 120
    tolerance_cm: float = 0.5
    time_scale: float = 1.0
    lease_s: float = 3.0
    timeout_s: float = 1800.0
    compare: bool = True
    run_dir: Path | None = None
    json_path: Path | None = None

    def __post_init__(self) -> None:
        if not 1 <= self.instruments <= 200:
            raise ValueError(f"--instruments must be within 1..200, got {self.instruments}")
        if not 1 <= self.workers <= 32:
            raise ValueError(f"--workers must be within 1..32, got {self.workers}")
        for name in ("over_s", "time_scale"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name}: must be >= 0, got {getattr(self, name)}")
        for name in ("n_live", "tolerance_cm", "lease_s", "timeout_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name}: must be > 0, got {getattr(self, name)}")


def scenes(n: int) -> list[str]:
    """``n`` circle scenes (``circle:X,Y,R`` cm) inside the default 20 x 30 cm field."""
    rng = np.random.default_rng(SCENE_SEED)
    out = []
    for _ in range(n):
        r = rng.uniform(3.0, 5.0)
        out.append(f"circle:{rng.uniform(r + 1, 19 - r):.2f},{rng.uniform(r + 1, 29 - r):.2f},"
                   f"{r:.2f}")
    return out


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` so far (from /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _ii(*argv: str, timeout_s: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run([PYTHON, "-m", "ground", *argv], env=child_env(), capture_output=True,
                          text=True, timeout=timeout_s)


def _mission_opts(config: FleetBenchConfig, scene: str, seed: int) -> list[str]:
    return ["--scene", scene, "--seed", str(seed), "--n-live", str(config.n_live),
            "--tolerance", f"{config.tolerance_cm:g}"]


def run_fleet(config: FleetBenchConfig, run_dir: Path) -> dict[str, Any]:
    """Run the benchmark in ``run_dir``; the figures as a map."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    zopts = ["--mode", "client", "--connect", endpoint]
    names = [f"i{k:03d}" for k in range(config.instruments)]
    scene_of = dict(zip(names, scenes(config.instruments), strict=True))
    children: list[Child] = []
    workers: list[Child] = []
    try:
        router = Child("router", router_argv(endpoint), run_dir / "router.log")
        children.append(router)
        router.wait_line("router ready", 60)
        for k, name in enumerate(names):
            e = Child(f"edge-{name}", [
                PYTHON, "-m", "edge", *zopts, "--connect-timeout", "-1", "--instrument", name,
                "--journal", str(run_dir / f"{name}.journal"), "--scene", scene_of[name],
                "--seed", str(config.seed + k), "--time-scale", f"{config.time_scale:g}",
                "--lease", f"{config.lease_s:g}", "--log-level", "WARNING"],
                run_dir / f"edge-{name}.log")
            children.append(e)
        for e in children[1:]:
            e.wait_line("edge ready", 120)
        for w in range(config.workers):
            wk = Child(f"worker-w{w}", [
                PYTHON, "-m", "ground", "ground", "--pool", "--worker", f"w{w}", *zopts,
                "--log-dir", str(run_dir / "logs"), "--summary-dir", str(run_dir / "sums"),
                "--log-level", "WARNING"], run_dir / f"worker-w{w}.log")
            workers.append(wk)
            children.append(wk)
        time.sleep(2.0)  # the workers' sessions are up (a submit waits for one to hold it)
        t0 = time.monotonic()
        gap = config.over_s / max(1, config.instruments - 1) if config.instruments > 1 else 0.0
        for k, name in enumerate(names):
            due = t0 + k * gap
            time.sleep(max(0.0, due - time.monotonic()))
            got = _ii("submit", *zopts, "--instrument", name, "--mission-id", f"fleet-{name}",
                      *_mission_opts(config, scene_of[name], config.seed + k))
            if got.returncode != 0:
                raise RuntimeError(f"ii submit for {name} failed: {got.stderr.strip()}")
        deadline = t0 + config.timeout_s
        rows: dict[str, Any] = {}
        while True:
            got = _ii("missions", *zopts, "--json")
            if got.returncode == 0:
                rows = {r["mission_id"]: r for r in json.loads(got.stdout)}
            if len(rows) >= config.instruments and all(
                    r["state"] in ("done", "failed") for r in rows.values()):
                break
            if time.monotonic() > deadline:
                raise RuntimeError(f"missions not finished after {config.timeout_s:g} s")
            time.sleep(max(2.0, config.instruments / 4))  # each look is a process
        wall = time.monotonic() - t0
        cpu = {w.name: _cpu_s(w.proc.pid) for w in workers}
    finally:
        for c in reversed(children):
            c.stop()
    sums = {n: json.loads((run_dir / "sums" / f"fleet-{n}.json").read_text())
            for n in names if (run_dir / "sums" / f"fleet-{n}.json").exists()}
    readings = sum(int(s["n_measurements"]) for s in sums.values())
    converged = sum(1 for n in names if rows.get(f"fleet-{n}", {}).get("converged"))
    per_worker: dict[str, int] = {}
    for r in rows.values():
        per_worker[r["worker"]] = per_worker.get(r["worker"], 0) + 1
    out: dict[str, Any] = {
        "instruments": config.instruments, "workers": config.workers,
        "submitted_over_s": config.over_s, "time_scale": config.time_scale,
        "n_live": config.n_live, "missions_converged": converged, "wall_s": wall,
        "readings": readings,
        "missions_per_hour_per_worker": 3600.0 * len(rows) / wall / config.workers,
        "worker_cpu_s": cpu,
        "cpu_per_reading_s": sum(cpu.values()) / max(1, readings),
        "missions_per_worker": per_worker,
        "lease_queries": lease_queries(run_dir, names, {m: r["worker"] for m, r in rows.items()}),
    }
    if config.compare:
        same = 0
        differ = []
        for k, name in enumerate(names):
            ref_path = run_dir / f"alone-{name}.json"
            _ii("mission", "--inproc", "--no-log", "--quiet", *_mission_opts(
                config, scene_of[name], config.seed + k), "--summary", str(ref_path),
                timeout_s=900)
            ref = json.loads(ref_path.read_text())
            got_s = sums.get(name)
            if got_s is not None and got_s["n_measurements"] == ref["n_measurements"] and (
                    np.allclose(_points(got_s), _points(ref), atol=1e-9, rtol=0)):
                same += 1
            else:
                differ.append(name)
        out["missions_equal_to_alone"] = same
        out["missions_differing"] = differ
    return out


def lease_requests(protocol_log: Path) -> list[tuple[LeaseRequest, float]]:
    """Every lease request an edge received, from its protocol log (``<journal>.mcap``), with
    its arrival (the log time, Unix s), in the log's order: ``(LeaseRequest, arrived_s)``.
    A payload that does not decode as one (the edge refused it) is left out."""
    from mcap.reader import make_reader

    out = []
    with protocol_log.open("rb") as f:
        for _schema, channel, message in make_reader(f).iter_messages():
            if not channel.topic.endswith("/query/lease") or "/received/" not in channel.topic:
                continue
            try:
                out.append((decode(message.data, LeaseRequest), message.log_time / 1e9))
            except Exception:  # noqa: BLE001 - a refused request is not a lease query
                continue
    return out


def lease_queries(run_dir: Path, names: list[str], holders: dict[str, str]) -> dict[str, int]:
    """Lease requests the edges received (their protocol logs ``<i>.journal.mcap``): ``total``,
    and ``standby``: those for a mission from a worker other than the one that ran it
    (``holders``: mission id -> worker name; a mission taken over counts both as holders)."""
    total = standby = 0
    for name in names:
        path = run_dir / f"{name}.journal.mcap"
        if not path.exists():
            continue
        for req, _arrived in lease_requests(path):
            total += 1
            holder = holders.get(req.mission or "")
            if holder is not None and req.sender != f"ground/pool/{holder}":
                standby += 1
    return {"total": total, "standby": standby}


def _points(summary: dict[str, Any]) -> list[tuple[float, float, float]]:
    return [(m["x"], m["y"], m["value"]) for m in summary["measurements"]]


def router_fanout(*, messages: int = 20000, subscribers: int = 3, size: int = 200,
                  timeout_s: float = 120.0) -> dict[str, Any]:
    """Push ``messages`` puts of ``size`` bytes through one ``ii router`` process to
    ``subscribers`` client sessions (all in this process: a lower bound, the Python callbacks
    share this process's core); deliveries per second and this process's CPU per delivery."""
    import threading

    import zenoh

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with tempfile.TemporaryDirectory(prefix="ii-bench-router-") as tmp:
        router = Child("router", router_argv(endpoint), Path(tmp) / "router.log")
        sessions: list[Any] = []
        try:
            router.wait_line("router ready", 60)

            def open_client() -> Any:
                cfg = zenoh.Config()
                cfg.insert_json5("mode", json.dumps("client"))
                cfg.insert_json5("connect/endpoints", json.dumps([endpoint]))
                cfg.insert_json5("scouting/multicast/enabled", "false")
                s = zenoh.open(cfg)
                sessions.append(s)
                return s

            got = [0]
            lock = threading.Lock()
            done = threading.Event()
            total = messages * subscribers

            def on_sample(_sample: Any) -> None:
                with lock:
                    got[0] += 1
                    if got[0] >= total:
                        done.set()

            subs = [open_client().declare_subscriber("ii/bench/fanout", on_sample)
                    for _ in range(subscribers)]
            pub_session = open_client()
            pub = pub_session.declare_publisher(
                "ii/bench/fanout", congestion_control=zenoh.CongestionControl.BLOCK)
            time.sleep(1.0)  # the subscriptions reach the router
            payload = b"x" * size
            r0 = _cpu_s(router.proc.pid)
            c0 = time.process_time()
            t0 = time.monotonic()
            for _ in range(messages):
                pub.put(payload)
            done.wait(timeout_s)
            wall = time.monotonic() - t0
            cpu = time.process_time() - c0
            router_cpu = _cpu_s(router.proc.pid) - r0
            for sub in subs:
                sub.undeclare()
            pub.undeclare()
        finally:
            for s in sessions:
                s.close()
            router.stop()
    return {"messages": messages, "subscribers": subscribers, "size": size,
            "delivered": got[0], "wall_s": wall,
            "deliveries_per_s": got[0] / wall, "router_cpu_s": router_cpu,
            "router_cpu_per_delivery_us": 1e6 * router_cpu / max(1, got[0]),
            "client_cpu_s": cpu}


def replay_cost(*, missions: int = 3, seed: int = 1, n_live: int = 120,
                tolerance_cm: float = 0.5) -> dict[str, Any]:
    """CPU of a takeover's replay in this process, full against fast (``replay_points``), for
    the bench's first ``missions`` missions (:func:`scenes`, seed ``seed + i``), each taken
    over at its last reading: every reading but the last replayed, then the next step computed
    in full (both ways must choose the same point).  Per mission: readings, CPU full and fast
    (s, ``time.process_time``), their ratio; and the ratio of the sums."""
    from ground.mission.config import MissionConfig
    from ground.mission.loop import Mission, run_mission
    from ground.mission.sources import Measurement, SceneSource, simulated_scene
    from ground.science.models import parse_scene

    rows = []
    for i, spec in enumerate(scenes(missions)):
        kind, theta = parse_scene(spec)
        scene = simulated_scene(kind, theta)
        config = MissionConfig(seed=seed + i, n_live=n_live, tolerance_cm=tolerance_cm)
        whole = run_mission(config, SceneSource(scene, seed=seed + i))
        k = whole.n_measurements - 1
        prior = [Measurement(value=m.value, x=m.x, y=m.y, requested_x=m.requested_x,
                             requested_y=m.requested_y) for m in whole.measurements[:k]]
        cpu = {}
        want = (whole.measurements[k].requested_x, whole.measurements[k].requested_y)
        fast = [(m.requested_x, m.requested_y) for m in prior]
        for mode, points in (("full", []), ("fast", fast)):
            c0 = time.process_time()
            point = Mission(config, prior_readings=prior, replay_points=points).next_point()
            cpu[mode] = time.process_time() - c0
            if point != want:
                raise RuntimeError(f"mission {i}: the {mode} replay chose {point}, not {want}")
        rows.append({"scene": spec, "seed": seed + i, "readings": k + 1,
                     "full_cpu_s": cpu["full"], "fast_cpu_s": cpu["fast"],
                     "ratio": cpu["fast"] / cpu["full"]})
    return {"missions": rows, "ratio": sum(r["fast_cpu_s"] for r in rows)
            / sum(r["full_cpu_s"] for r in rows)}


def format_figures(f: dict[str, Any]) -> str:
    """The figures as lines for the terminal."""
    lines = [
        f"fleet: {f['instruments']} instruments (edges at --time-scale {f['time_scale']:g}), "
        f"{f['workers']} workers, missions submitted over {f['submitted_over_s']:g} s, "
        f"--n-live {f['n_live']}",
        f"  converged            {f['missions_converged']}/{f['instruments']}",
        f"  wall (first submit -> all done)  {f['wall_s']:.1f} s",
        f"  readings             {f['readings']}",
        f"  missions/hour/worker {f['missions_per_hour_per_worker']:.1f}",
        f"  worker CPU           {sum(f['worker_cpu_s'].values()):.1f} s "
        f"({', '.join(f'{k} {v:.1f}' for k, v in f['worker_cpu_s'].items())})",
        f"  CPU per reading      {1000 * f['cpu_per_reading_s']:.0f} ms (workers' user+system "
        "CPU / readings)",
        f"  missions per worker  {f['missions_per_worker']}",
        f"  lease queries        {f['lease_queries']['total']} at the edges, "
        f"{f['lease_queries']['standby']} of them by workers not running the mission "
        f"({f['lease_queries']['standby'] / max(1, f['readings']):.2f} per reading)",
    ]
    if "missions_equal_to_alone" in f:
        lines.append(f"  equal to --inproc    {f['missions_equal_to_alone']}/{f['instruments']}"
                     + (f" (differ: {', '.join(f['missions_differing'])})"
                        if f["missions_differing"] else ""))
    return "\n".join(lines)


def run(config: FleetBenchConfig) -> int:
    """``ii bench fleet``: exit 0 if every mission converged (and equals its run alone)."""
    with tempfile.TemporaryDirectory(prefix="ii-bench-fleet-") as tmp:
        run_dir = config.run_dir or Path(tmp)
        run_dir.mkdir(parents=True, exist_ok=True)
        try:
            figures = run_fleet(config, run_dir)
        except (RuntimeError, OSError, subprocess.TimeoutExpired) as exc:
            print(f"ii bench fleet: {exc} (files in {run_dir})", file=sys.stderr)
            return 1
    print(format_figures(figures))
    if config.json_path is not None:
        config.json_path.write_text(json.dumps(dataclasses.asdict(config) | figures,
                                               indent=2, default=str) + "\n")
    ok = figures["missions_converged"] == config.instruments and (
        not config.compare or figures["missions_equal_to_alone"] == config.instruments)
    return 0 if ok else 1


__all__ = ["FleetBenchConfig", "format_figures", "replay_cost", "router_fanout", "run",
           "run_fleet", "scenes"]
