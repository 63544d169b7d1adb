"""The ground's Zenoh runtime: exactly-once readings, presence, restarts, default `ii mission`.

Real Zenoh sessions and real processes on loopback (multicast scouting off, a free port per
test).  In-process tests run an :class:`edge.server.EdgeServer` in the test process; the others
start ``ii router`` / ``python -m edge`` / ``ii ground`` processes and kill them with SIGKILL.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from runtimeutil import (
    FAST,
    PYTHON,
    SCENE,
    Proc,
    edge_argv,
    env,
    exactly_once,
    free_endpoint,
    ground_argv,
    processes,
    progress_lines,
    router_argv,
)

from ground.remote.runtime import ReadingRejected, ZenohReadingSource
from protocol.keys import keys, new_request_nonce, request_id, request_index
from protocol.messages import MeasureRequest, Reason, encode
from protocol.session import zenoh_config

TOL = ["--tolerance", "0.5"]


# --------------------------------------------------------------------------- unit


def test_request_id_is_deterministic_per_nonce_unguessable_and_validated() -> None:
    n = new_request_nonce()
    rid = request_id("abc123", 7, nonce=n)
    assert rid == request_id("abc123", 7, nonce=n) and rid.startswith("abc123.r00007.")
    assert rid != request_id("abc123", 8, nonce=n)
    assert rid != request_id("abc124", 7, nonce=n)
    assert rid != request_id("abc123", 7, nonce=new_request_nonce())  # another mission's nonce
    assert request_index(rid, "abc123", nonce=n) == 7
    assert request_index(rid, "abc123", nonce=new_request_nonce()) is None
    assert request_index("abc123.r00007", "abc123", nonce=n) is None  # the old predictable id
    assert request_index(rid[:-1] + ("0" if rid[-1] != "0" else "1"), "abc123", nonce=n) is None
    assert request_id("abc123", 7, nonce="") == "abc123.r00007"  # legacy logs only
    with pytest.raises(ValueError, match="mission_id"):
        request_id("bad id", 0, nonce=n)
    with pytest.raises(ValueError, match="index"):
        request_id("m", -1, nonce=n)
    with pytest.raises(ValueError, match="nonce"):
        request_id("m", 0, nonce="guessable")
    with pytest.raises(ValueError, match="too long"):
        request_id("m" * 110, 0, nonce=n)


def test_zenoh_config_rejects_bad_options() -> None:
    with pytest.raises(ValueError, match="mode"):
        zenoh_config(mode="hub")
    with pytest.raises(ValueError, match="connect"):
        zenoh_config(connect=["127.0.0.1:7447"])
    cfg = zenoh_config(mode="client", connect=["tcp/127.0.0.1:1"], connect_timeout=-1)
    assert json.loads(cfg.get_json("connect/timeout_ms")) == -1
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False


# --------------------------------------------------------------------------- in-process edge


@pytest.fixture
def router() -> Iterator[str]:
    endpoint = free_endpoint()
    session = zenoh.open(zenoh_config(mode="router", listen=[endpoint]))
    try:
        yield endpoint
    finally:
        session.close()


class InprocEdge:
    """An EdgeServer with a simulated arm on its own client session."""

    def __init__(self, endpoint: str, journal: Path, instrument: str = "sim") -> None:
        from edge.journal import Journal
        from edge.server import EdgeServer
        from edge.sim_driver import SimDriver
        from sim.scene import Scene, parse_shape

        self.session = zenoh.open(zenoh_config(mode="client", connect=[endpoint]))
        self.journal = Journal(journal, fsync=False)
        self.driver = SimDriver(Scene(parse_shape(SCENE)), seed=1)
        self.server = EdgeServer(self.session, keys(instrument), self.driver, self.journal,
                                 sender=f"edge/{instrument}/{uuid.uuid4().hex[:6]}",
                                 heartbeat=0.2)
        self.server.start()

    def close(self) -> None:
        self.server.close()  # closes the session too
        self.driver.close()
        self.journal.close()


def _wait(cond, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.02)
    return bool(cond())


@pytest.mark.slow
def test_source_exactly_once_presence_and_resume(router: str, tmp_path: Path) -> None:
    from sim.scene import Scene, Sensor, parse_shape

    expected = Sensor(Scene(parse_shape(SCENE)), seed=1)
    journal = tmp_path / "edge.journal"
    edge = InprocEdge(router, journal)
    ground = zenoh.open(zenoh_config(mode="client", connect=[router]))
    events: list[str] = []
    src = ZenohReadingSource(ground, "sim", "m1", edge_wait_s=10,
                             event_log=lambda kind, **_: events.append(kind))
    try:
        src.start()
        assert src.edge_alive
        assert _wait(lambda: edge.server.ground_alive)  # and the edge sees the ground
        points = [(5.0, 5.0), (11.0, 16.0), (12.5, 18.0)]
        got = [src.measure(x, y) for x, y in points]
        assert [m.extras["request_id"] for m in got] == [src.request_id(i) for i in range(3)]
        assert [m.value for m in got] == [expected.read(x, y) for x, y in points]
        assert src.stats.requests_sent == 3 and src.stats.readings == 3

        # a duplicate request (same id, same target) is answered from the journal, not re-run,
        # and the ground does not count the replayed reading
        pub = ground.declare_publisher(keys("sim").cmd_measure)
        pub.put(encode(MeasureRequest(mission="m1", request_id=src.request_id(1),
                                      x=11.0, y=16.0, sender="ground/sim")))
        assert _wait(lambda: src.stats.duplicates >= 1)
        pub.undeclare()
        assert src.stats.readings == 3
        assert edge.journal.executions(src.request_id(1)) == 1
        assert edge.driver.reads == 3

        # presence: the ground sees the edge go and come back; the mission goes on
        edge.close()
        assert _wait(lambda: not src.edge_alive)
        edge = InprocEdge(router, journal)
        assert _wait(lambda: src.edge_alive)
        m = src.measure(8.0, 20.0)
        assert m.value == expected.read(8.0, 20.0)  # noise index restored from the journal
        assert events[:3] == ["edge_online", "edge_offline", "edge_online"]
        assert _wait(lambda: edge.server.ground_alive)  # the new edge sees the ground too
        src.close()
        assert _wait(lambda: not edge.server.ground_alive)  # ... go

        # a restarted ground re-asks reading 3: it arrives from the edge's cache (history)
        # before it is asked for, and is used without sending a request
        src = ZenohReadingSource(ground, "sim", "m1", start_index=3, nonce=src.nonce).start()
        assert _wait(lambda: edge.server.ground_alive)  # ... and come back
        assert _wait(lambda: src.request_id(3) in src._early)
        again = src.measure(8.0, 20.0)
        assert again.value == m.value and again.extras["request_id"] == src.request_id(3)
        assert src.stats.requests_sent == 0 and src.stats.early == 1
        assert all(edge.journal.executions(src.request_id(i)) == 1 for i in range(4))
    finally:
        src.close()
        ground.close()
        edge.close()


@pytest.mark.slow
def test_used_id_asked_for_another_target_gets_its_journaled_reading(router: str,
                                                                      tmp_path: Path) -> None:
    """A restarted ground that chooses another point for a reading already taken gets that
    reading (exactly once), never a second one under the same id; a reading with another
    target on the data key (not from the journal) is refused."""
    edge = InprocEdge(router, tmp_path / "edge.journal")
    ground = zenoh.open(zenoh_config(mode="client", connect=[router]))
    src = ZenohReadingSource(ground, "sim", "m2").start()
    try:
        first = src.measure(5.0, 5.0)
        src.close()
        src = ZenohReadingSource(ground, "sim", "m2", start_index=0, timeout_s=20,
                                 nonce=src.nonce).start()
        again = src.measure(6.0, 6.0)
        assert again.value == first.value and (again.x, again.y) == (first.x, first.y)
        assert again.extras["target_x"] == 5.0
        assert src.stats.target_mismatch == 1 and src.stats.rejected >= 1
        assert edge.journal.executions(src.request_id(0)) == 1 and edge.driver.reads == 1
        with pytest.raises(ReadingRejected) as err:  # a final rejection stays final
            src.measure(500.0, 5.0)
        assert err.value.reason == Reason.OFF_FIELD
    finally:
        src.close()
        ground.close()
        edge.close()


# --------------------------------------------------------------------------- processes


def _inproc_summary(tmp: Path, *args: str) -> dict:
    out = tmp / "inproc.json"
    subprocess.run([PYTHON, "-m", "ground", "mission", "--inproc", "--no-log", "--quiet",
                    "--summary", str(out), *args], check=True, env=env(), cwd=tmp,
                   capture_output=True, timeout=300)
    return json.loads(out.read_text())


def _same_readings(a: dict, b: dict) -> None:
    assert a["n_measurements"] == b["n_measurements"]
    for ra, rb in zip(a["measurements"], b["measurements"], strict=True):
        assert ra["x"] == pytest.approx(rb["x"], abs=1e-9)
        assert ra["y"] == pytest.approx(rb["y"], abs=1e-9)
        assert ra["value"] == pytest.approx(rb["value"], abs=1e-9)


def _procs_with_marker(marker: str) -> list[int]:
    pids = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            if marker.encode() in (d / "environ").read_bytes():
                pids.append(int(d.name))
        except OSError:
            continue
    return pids


@pytest.mark.slow
def test_default_mission_runs_over_zenoh_like_inproc(tmp_path: Path) -> None:
    """``ii mission`` (router, edge, ground processes) prints the same progress and writes the
    same summary as ``ii mission --inproc``; every process is gone afterwards.  Non-default
    sensor levels and inquiry options check that the ground child runs the very MissionConfig
    it was handed (``--mission-config``) and the edge senses with the same levels."""
    args = ["--scene", SCENE, "--seed", "2", *FAST, *TOL, "--levels", "0.9,0.05",
            "--search-spacing", "0.75", "--confirm-n-live", "240"]
    marker = f"II_TEST_MARK={uuid.uuid4().hex}"
    key, value = marker.split("=")
    runs = {}
    for mode in ("inproc", "zenoh"):
        extra = ["--inproc"] if mode == "inproc" else []
        t0 = time.monotonic()
        p = subprocess.run([PYTHON, "-m", "ground", "mission", *extra, *args,
                            "--summary", str(tmp_path / f"{mode}.json"),
                            "--log", str(tmp_path / f"{mode}.mcap")],
                           env=env(**{key: value}), cwd=tmp_path, capture_output=True, text=True,
                           timeout=300)
        assert p.returncode == 0, p.stderr[-3000:]
        runs[mode] = (p, time.monotonic() - t0)
    a, b = runs["inproc"][0], runs["zenoh"][0]
    assert progress_lines(a.stderr.splitlines()) == progress_lines(b.stderr.splitlines())
    assert progress_lines(b.stderr.splitlines())
    strip = [ln for ln in a.stdout.splitlines() if "wall time" not in ln and ".mcap" not in ln
             and "summary" not in ln]
    assert strip == [ln for ln in b.stdout.splitlines() if "wall time" not in ln
                     and ".mcap" not in ln and "summary" not in ln]
    sa = json.loads((tmp_path / "inproc.json").read_text())
    sb = json.loads((tmp_path / "zenoh.json").read_text())
    _same_readings(sa, sb)
    for k in ("scene", "converged", "stop_reason", "n_measurements", "seed"):
        assert sa[k] == sb[k]
    for name, pa in sa["estimate"]["params"].items():
        assert sb["estimate"]["params"][name]["mean"] == pytest.approx(pa["mean"], abs=1e-6)
    assert sorted(sa) == sorted(sb)
    assert not _procs_with_marker(marker), "processes left behind by ii mission"
    print(f"ii mission --inproc {runs['inproc'][1]:.1f} s, over zenoh {runs['zenoh'][1]:.1f} s")


@pytest.mark.slow
def test_router_cli_serves_and_stops_on_sigterm(tmp_path: Path) -> None:
    endpoint = free_endpoint()
    with processes() as procs:
        r = Proc("router", [PYTHON, "-m", "ground", "router", "--listen", endpoint])
        procs.append(r)
        r.wait_for("router ready")
        s = zenoh.open(zenoh_config(mode="client", connect=[endpoint]))
        s.close()
        t0 = time.monotonic()
        r.proc.send_signal(signal.SIGTERM)
        assert r.wait(10) == 0
        assert time.monotonic() - t0 < 5
    bad = subprocess.run([PYTHON, "-m", "ground", "router", "--listen", "nonsense"],
                         env=env(), capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "listen" in bad.stderr


def _start_mission(tmp: Path, procs: list, endpoint: str, mission: str,
                   ground_first: bool = False) -> tuple[Proc, Proc | None, list[str]]:
    journal = tmp / "edge.journal"
    gargv = ground_argv(endpoint, seed=2, extra=[*TOL, "--mission-id", mission, "--log",
                                                 str(tmp / "m.mcap"), "--resume",
                                                 "--summary", str(tmp / "s.json"),
                                                 "--retry", "1", "--log-level", "INFO"])
    if ground_first:
        g = Proc("ground", gargv, cwd=tmp)
        procs.append(g)
        return g, None, gargv
    r = Proc("router", router_argv(endpoint))
    procs.append(r)
    r.wait_for("router ready")
    e = Proc("edge", edge_argv(endpoint, journal, seed=2))
    procs.append(e)
    g = Proc("ground", gargv, cwd=tmp)
    procs.append(g)
    return g, e, gargv


@pytest.mark.slow
def test_ground_killed_and_restarted_resumes_from_its_log(tmp_path: Path) -> None:
    ref = _inproc_summary(tmp_path, "--scene", SCENE, "--seed", "2", *FAST, *TOL)
    endpoint = free_endpoint()
    with processes() as procs:
        g, _e, gargv = _start_mission(tmp_path, procs, endpoint, "mground")
        g.wait_for(r"^\[\s*5 readings\]", stream="err")
        g.kill()  # SIGKILL mid-mission
        g2 = Proc("ground2", gargv, cwd=tmp_path)
        procs.append(g2)
        assert g2.wait(180) == 0, g2.tail()
        assert any("resuming mission mground" in ln for ln in g2.err), g2.tail()
    got = json.loads((tmp_path / "s.json").read_text())
    _same_readings(ref, got)
    exactly_once(tmp_path / "edge.journal", tmp_path / "m.mcap", "mground",
                 expected=ref["n_measurements"])


@pytest.mark.slow
def test_edge_killed_and_restarted_resumes_from_its_journal(tmp_path: Path) -> None:
    ref = _inproc_summary(tmp_path, "--scene", SCENE, "--seed", "2", *FAST, *TOL)
    endpoint = free_endpoint()
    with processes() as procs:
        g, e, _ = _start_mission(tmp_path, procs, endpoint, "medge")
        g.wait_for(r"^\[\s*4 readings\]", stream="err")
        e.kill()
        time.sleep(1.0)
        e2 = Proc("edge2", edge_argv(endpoint, tmp_path / "edge.journal", seed=2))
        procs.append(e2)
        assert g.wait(180) == 0, g.tail() + e2.tail()
    got = json.loads((tmp_path / "s.json").read_text())
    _same_readings(ref, got)
    exactly_once(tmp_path / "edge.journal", tmp_path / "m.mcap", "medge",
                 expected=ref["n_measurements"])


@pytest.mark.slow
def test_client_ground_waits_for_a_router_that_starts_later(tmp_path: Path) -> None:
    """zenoh-python 1.10: a client fails at open when its router is down unless
    connect/timeout_ms says to wait; ``ii ground`` waits."""
    endpoint = free_endpoint()
    with processes() as procs:
        g, _, _ = _start_mission(tmp_path, procs, endpoint, "mlate", ground_first=True)
        time.sleep(2.0)
        assert g.alive(), g.tail()
        r = Proc("router", router_argv(endpoint))
        procs.append(r)
        e = Proc("edge", edge_argv(endpoint, tmp_path / "edge.journal", seed=2))
        procs.append(e)
        assert g.wait(180) == 0, g.tail()
    exactly_once(tmp_path / "edge.journal", tmp_path / "m.mcap", "mlate")


def test_ground_rejects_bad_options() -> None:
    p = subprocess.run([PYTHON, "-m", "ground", "ground", "--instrument", "bad/name",
                        "--no-log"], env=env(), capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "instrument" in p.stderr
    p = subprocess.run([PYTHON, "-m", "ground", "ground", "--connect", "nowhere", "--no-log"],
                       env=env(), capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "connect" in p.stderr
    assert os.environ.get("II_TEST_MARK") is None


@pytest.mark.slow
def test_ground_stops_cleanly_on_sigterm_while_waiting_for_its_edge(tmp_path: Path) -> None:
    from ground.logs.reader import load_mission

    endpoint = free_endpoint()
    with processes() as procs:
        r = Proc("router", router_argv(endpoint))
        procs.append(r)
        r.wait_for("router ready")
        g = Proc("ground", ground_argv(endpoint, extra=["--log", str(tmp_path / "m.mcap"),
                                                       "--edge-wait", "60"]), cwd=tmp_path)
        procs.append(g)
        g.wait_for(r"^scene:", stream="err")  # its mission started (under load, a fixed
        time.sleep(1.0)  # sleep could signal it while Python still imports): waiting for an edge
        t0 = time.monotonic()
        g.proc.send_signal(signal.SIGTERM)
        assert g.wait(20) == 128 + signal.SIGTERM, g.tail()
        assert time.monotonic() - t0 < 10, "ground hung at exit"
    log = load_mission(tmp_path / "m.mcap")
    assert log.complete and log.readings == []


def _children(pid: int) -> list[int]:
    out: list[int] = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            out += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            continue
    return out


@pytest.mark.slow
def test_default_mission_stops_everything_when_its_edge_dies(tmp_path: Path) -> None:
    marker = uuid.uuid4().hex
    with processes() as procs:
        m = Proc("ii mission", [PYTHON, "-m", "ground", "mission", "--scene", SCENE, "--seed",
                                "2", "--no-log"], cwd=tmp_path, environ=env(II_TEST_MARK=marker))
        procs.append(m)
        m.wait_for(r"^\[\s*3 readings\]", stream="err")
        edges = [c for c in _children(m.pid)
                 if b"edge" in Path(f"/proc/{c}/cmdline").read_bytes().split(b"\0")[2:3][0]]
        assert len(edges) == 1
        os.kill(edges[0], signal.SIGKILL)
        assert m.wait(30) == 1
        assert any("edge process exited early" in ln for ln in m.err), m.tail()
    assert not _procs_with_marker(f"II_TEST_MARK={marker}")


def test_the_edges_lease_query_grants_one_ground_names_it_to_others_and_refuses_garbage(
        router: str, tmp_path: Path) -> None:
    from edge.journal import Journal, read_records
    from edge.server import EdgeServer
    from edge.sim_driver import SimDriver
    from ground.remote.pool import request_lease
    from sim.scene import Scene, parse_shape

    edge_session = zenoh.open(zenoh_config(mode="client", connect=[router]))
    journal = Journal(tmp_path / "edge.journal", fsync=False)
    driver = SimDriver(Scene(parse_shape(SCENE)), seed=1)
    server = EdgeServer(edge_session, keys("sim"), driver, journal, lease_s=2.0,
                        sender=f"edge/sim/{uuid.uuid4().hex[:6]}")
    server.start()
    ground = zenoh.open(zenoh_config(mode="client", connect=[router]))
    try:
        deadline = time.monotonic() + 20
        while (a := request_lease(ground, "sim", "m1", "ground/pool/a")) is None:
            assert time.monotonic() < deadline, "the edge's lease queryable never answered"
        assert a.granted and a.holder == "ground/pool/a" and a.lease_s == 2.0 and a.epoch == 1
        b = request_lease(ground, "sim", "m2", "ground/pool/b")
        assert b is not None and not b.granted and b.holder == "ground/pool/a"
        assert "ground/pool/a" in b.message and b.ttl_s > 1.0
        gone = request_lease(ground, "sim", "m1", "ground/pool/a", release=True)
        assert gone is not None and not gone.granted and gone.holder == ""
        b = request_lease(ground, "sim", "m2", "ground/pool/b")
        assert b is not None and b.granted and b.epoch == 2
        errors = [r.err.payload.to_bytes() for r in ground.get(
            keys("sim").query_lease, payload=b"\xc1garbage", timeout=5.0) if r.err is not None]
        assert len(errors) == 1 and errors[0].startswith(b"lease request: ")
        types = [r["t"] for r in read_records(tmp_path / "edge.journal")]
        assert types.count("lease") == 2 and types.count("lease_end") == 1
    finally:
        ground.close()
        server.close()
        driver.close()
        journal.close()
