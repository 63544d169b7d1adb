"""Whole missions between two network namespaces over an emulated bad link (root only).

Ground host: the router (``ii router`` on 10.77.0.1:7447) and the ground; edge host: the edge
with its simulated arm.  Every frame between them crosses the userspace link emulator
(``sim/link.py``).  Faults: (a) 250 ms one-way delay, (b) 1 s delay and 10 % loss, (c) a 10 s
outage in the middle of the mission, (d) the edge process killed (SIGKILL) and restarted,
(e) the ground process killed (SIGKILL) and restarted from its mission log, (g) as (b) with
the edge on two Zenoh sessions (``--sessions 2``: two TCP connections across the link), (h) as
(c) with the edge on five quiet sessions (``--sessions 5 --sporadic-heartbeat``), (i) a 10 s
outage with a plan tail (``--plan-tail 6``) or a plan policy (``--plan-policy 8``): the edge
reads on past the tree's leaves.

Each mission must end with exactly the readings of the same mission run in process without any
link (same count, points and values), each reading taken once by the edge (journal) and counted
once by the ground (mission log); ``emulated_link`` asserts that no namespace and no process is
left behind, also when a test fails.  Budget: a fixed easy scene with few readings and small
nested-sampling settings; faults are triggered by the ground's progress lines.

Every test runs twice: D = 1 (one reading per round trip) and D = 4 (contingent plans: the edge
walks each plan to its leaves by itself, the ground tells the mission the walk's readings at
once; its in-process reference is ``run_mission`` with ``plan_depth`` 4, whose emulated edge
walks the same way). (i) runs at D = 3 with a tail, then with a policy: its readings are not
an in-process mission's (an in-process edge never reads below the tree), so it checks
exactly-once and the replay.
"""

from __future__ import annotations

import json
import re
import subprocess
import time
from collections.abc import Callable
from pathlib import Path

import pytest
from linkutil import HostProcess, emulated_link
from runtimeutil import (
    PYTHON,
    edge_argv,
    env,
    exactly_once,
    ground_argv,
    journal_readings,
    log_request_ids,
    router_argv,
)

pytestmark = [pytest.mark.link, pytest.mark.slow]

SCENE = "circle:11,16,4.5"
SEED = 1
MISSION_ARGS = ["--tolerance", "0.7"]  # with runtimeutil.FAST (n_live 120): about 10 readings
PORT = 7447

# the in-process mission of ``ii mission --inproc`` with a plan depth (argv[1]), its summary
# written to argv[2]; the mission options follow
REFERENCE_CODE = """
import argparse, dataclasses, sys
from pathlib import Path
from ground.cli.mission import add_mission_arguments, make_config, make_scene
from ground.mission.auto import run_mission
from ground.mission.sources import SceneSource
from ground.mission.summary import build_summary, write_summary
p = argparse.ArgumentParser()
add_mission_arguments(p)
args = p.parse_args(sys.argv[3:])
scene = make_scene(args)
config = dataclasses.replace(make_config(args, scene), plan_depth=int(sys.argv[1]))
result = run_mission(config, SceneSource(scene, seed=config.seed))
write_summary(Path(sys.argv[2]), build_summary(result, scene))
"""


@pytest.fixture(scope="module", params=[1, 4], ids=["D1", "D4"])
def reference(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> dict:
    """The same mission in process, without any link, at plan depth 1 or 4 (``depth``)."""
    tmp = tmp_path_factory.mktemp("ref")
    out = tmp / "ref.json"
    depth = int(request.param)
    subprocess.run([PYTHON, "-c", REFERENCE_CODE, str(depth), str(out), "--scene", SCENE,
                    "--seed", str(SEED), "--n-live", "120", *MISSION_ARGS], check=True,
                   env=env(), cwd=tmp, capture_output=True, timeout=300)
    return {**json.loads(out.read_text()), "depth": depth}


def wait_progress(p: HostProcess, n: int, timeout_s: float = 180.0) -> None:
    """Wait until ``p`` printed the progress line of step ``n`` or a later one (``[  k
    readings]``, k >= n: with plans, the readings of a walk arrive together)."""
    deadline = time.monotonic() + timeout_s
    tag = f"[{n:3d} readings]"
    rx = re.compile(r"^\[\s*(\d+) readings\]")
    while time.monotonic() < deadline:
        if any((m := rx.match(line)) and int(m.group(1)) >= n for line in list(p.stderr_lines)):
            return
        if p.proc.poll() is not None:
            break
        time.sleep(0.05)
    raise AssertionError(f"{p.name}: no {tag!r} line within {timeout_s} s\n{p.tail()}")


Fault = Callable[[object, dict], None]


def run_link_mission(tmp: Path, reference: dict, mission: str, link_kwargs: dict,
                     fault: Fault | None = None, timeout_s: float = 300.0,
                     edge_extra: tuple[str, ...] = (),
                     ground_extra: tuple[str, ...] = ()) -> dict:
    """Run the mission across an emulated link, apply ``fault(link, state)`` (it may replace
    ``state["ground"]`` / ``state["edge"]``), check the outcome; return figures."""
    journal = tmp / "edge.journal"
    log = tmp / "m.mcap"
    stats_path = tmp / "stats.json"
    summary = tmp / "s.json"
    t0 = time.monotonic()
    with emulated_link(static_neighbors=True, seed=3, **link_kwargs) as link:
        endpoint = f"tcp/{link.addr('ground')}:{PORT}"
        router = HostProcess(link, "ground", router_argv(endpoint), name="router")
        router.wait_for("router ready", timeout_s=30)
        state: dict = {"tmp": tmp, "endpoint": endpoint, "journal": journal}
        state["edge_argv"] = edge_argv(endpoint, journal, seed=SEED, extra=edge_extra)
        state["ground_argv"] = ground_argv(endpoint, scene=SCENE, seed=SEED, extra=[
            *MISSION_ARGS, "--plan-depth", str(reference["depth"]),
            "--mission-id", mission, "--log", str(log), "--resume",
            "--summary", str(summary), "--stats", str(stats_path), "--edge-wait", "120",
            "--log-level", "INFO", *ground_extra])
        state["edge"] = HostProcess(link, "edge", state["edge_argv"], name="edge")
        state["ground"] = HostProcess(link, "ground", state["ground_argv"], name="ground")
        state["reference"] = reference
        try:
            if fault is not None:
                fault(link, state)
            rc = state["ground"].wait(timeout_s)
            assert rc == 0, state["ground"].tail() + "\n" + state["edge"].tail()
        except BaseException:
            print(state["ground"].tail(60))
            print(state["edge"].tail(30))
            raise
        link_stats = link.stats()
        state["edge"].stop()
        router.stop()
    wall = time.monotonic() - t0
    got = json.loads(summary.read_text())
    assert got["n_measurements"] == reference["n_measurements"]
    for a, b in zip(got["measurements"], reference["measurements"], strict=True):
        assert a["x"] == pytest.approx(b["x"], abs=1e-9)
        assert a["y"] == pytest.approx(b["y"], abs=1e-9)
        assert a["value"] == pytest.approx(b["value"], abs=1e-9)
    exactly_once(journal, log, mission, expected=reference["n_measurements"])
    stats = json.loads(stats_path.read_text())["sim"]
    figures = {"test_wall_s": round(wall, 1), "mission_wall_s": round(got["timing"]["wall_s"], 1),
               "readings": got["n_measurements"], "requests_sent": stats["requests_sent"],
               "retries": stats["retries"], "duplicates_ignored": stats["duplicates"],
               "rt_per_reading": round(stats["round_trips_per_reading"], 2),
               "ping_s": stats["ping_s"], "not_from_edge": stats["not_from_edge"],
               "lost_frames": {k: v.lost for k, v in link_stats.items()}}
    print(f"{mission}: {figures}")
    return figures


def test_a_250ms_delay(tmp_path: Path, reference: dict) -> None:
    f = run_link_mission(tmp_path, reference, "link-a", {"delay_s": 0.25})
    # the start's round trip (MissionStart answered by the edge's status) crossed the link
    # twice; a catch-up that got no reply seeds nothing (it returned in 1 ms at 5 s one way)
    assert f["ping_s"] is not None and f["ping_s"] >= 0.5


def test_b_1s_delay_and_10pc_loss(tmp_path: Path, reference: dict) -> None:
    f = run_link_mission(tmp_path, reference, "link-b", {"delay_s": 1.0, "loss": 0.10},
                         timeout_s=400)
    assert sum(f["lost_frames"].values()) > 0  # the loss did happen


def test_g_1s_delay_and_10pc_loss_over_two_edge_sessions(tmp_path: Path,
                                                         reference: dict) -> None:
    """The edge on two sessions (two TCP connections across the lossy link): the same mission,
    every reading once in the journal and the log, the other session's copies ignored."""
    f = run_link_mission(tmp_path, reference, "link-g", {"delay_s": 1.0, "loss": 0.10},
                         timeout_s=400, edge_extra=("--sessions", "2"),
                         ground_extra=("--edge-sessions", "2"))
    assert sum(f["lost_frames"].values()) > 0
    # the other session's copies came and were ignored (a copy stalled behind a lost segment
    # may come after the mission's end: 9 of 11 readings' copies came in time in one run, 5 of
    # 12 in another); run_link_mission has checked every reading once in journal and log.  A
    # copy may come before the ground has seen its session's publisher token: dropped as not
    # the edge's, as in (h) (1 of 12 in one full-suite run, whose ping was 4.0 s against 2.0 s
    # alone; 0 in two runs alone)
    assert f["duplicates_ignored"] >= 1 and f["not_from_edge"] <= 3


def _edge_reading_times(journal: Path, mission: str) -> list[float]:
    from edge.journal import read_records
    from protocol.messages import decode

    out = []
    for rec in read_records(journal):
        if rec.get("t") == "answer" and rec.get("kind") == "reading":
            msg = decode(rec["msg"])
            if msg.mission == mission:
                out.append(msg.t_read)
    return out


def wait_reading_underway(journal: Path, mission: str, timeout_s: float = 120.0, *,
                          min_plan_version: int = 0) -> None:
    """Wait until the edge journaled the start of a reading of ``mission`` (its arm about to
    move) that it has not answered yet (of a plan node of version ``min_plan_version`` or
    later, if > 0)."""
    from edge.journal import read_records

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        accepted, started, answered = set(), [], set()
        for rec in read_records(journal):
            if (rec.get("t") == "accepted" and rec.get("mission") == mission
                    and int(rec.get("plan_version") or 0) >= min_plan_version):
                accepted.add(rec["rid"])
            elif rec.get("t") == "started":
                started.append(rec["rid"])
            elif rec.get("t") == "answer":
                answered.add(rec.get("rid"))
        if started and started[-1] in accepted and started[-1] not in answered:
            return
        time.sleep(0.02)
    raise AssertionError(f"no reading of {mission} underway within {timeout_s} s")


def _outage_mid_mission(tmp_path: Path, reference: dict, mission: str, outage_s: float,
                        edge_extra: tuple[str, ...] = (), ground_extra: tuple[str, ...] = ()
                        ) -> tuple[dict, list[float]]:
    """The mission with the link down for ``outage_s`` (both directions) from the moment a
    reading is underway after half the readings (the edge's arm at time scale 1.5: the sensor
    is read about 0.8 s after the request arrives); returns its figures and the edge's reading
    times (journal) inside the cut."""
    state_box: dict = {}

    def outage(link, state: dict) -> None:
        wait_progress(state["ground"], reference["n_measurements"] // 2)
        # with plans the edge may be waiting at a plan's leaves when that line is printed (the
        # ground still computing the extension, e.g. on a loaded machine): cut when a reading
        # is underway, the arm moving for it (about 0.8 s at time scale 1.5)
        wait_reading_underway(state["journal"], mission)
        state_box["outage_at"] = time.time()
        link.outage(outage_s)

    f = run_link_mission(tmp_path, reference, mission, {"delay_s": 0.05}, outage,
                         edge_extra=("--time-scale", "1.5", *edge_extra),
                         ground_extra=ground_extra)
    t0 = state_box["outage_at"]
    during = [t for t in _edge_reading_times(tmp_path / "edge.journal", mission)
              if t0 < t < t0 + outage_s]
    return f, during


def test_c_10s_outage_in_the_middle(tmp_path: Path, reference: dict) -> None:
    """The link goes down (both directions, 10 s) just after a request left the ground; the
    edge's arm moves in real time (time scale 1.5: the sensor is read about 0.8 s after the
    request arrives), so that reading is taken during the outage; it reaches the ground after."""
    outage_s = 10.0
    f, during = _outage_mid_mission(tmp_path, reference, "link-c", outage_s)
    assert during, "no reading was taken while the link was down"
    assert f["mission_wall_s"] >= outage_s


def test_h_10s_outage_with_the_edge_on_five_quiet_sessions(tmp_path: Path,
                                                           reference: dict) -> None:
    """As (c), with the lossy-link options of deploy/README (five sessions, the sequence
    heartbeat only after a publication, statuses every 5 s): the reading taken during the cut
    reaches the ground after it, the same mission, every reading once.  (When the cut outlasts
    the sessions' lease, a session that comes back may deliver messages before the ground sees
    its publisher token again: those are dropped as not the edge's, ``not_from_edge`` 3 in one
    fresh-clone run, and the readings still arrive once each, which the harness checks.)"""
    outage_s = 10.0
    f, during = _outage_mid_mission(
        tmp_path, reference, "link-h", outage_s,
        edge_extra=("--sessions", "5", "--sporadic-heartbeat", "--heartbeat", "5"),
        ground_extra=("--edge-sessions", "5"))
    assert during, "no reading was taken while the link was down"
    assert f["mission_wall_s"] >= outage_s and f["duplicates_ignored"] >= 1


def test_f_a_long_outage_the_edge_walks_its_plan_alone(tmp_path: Path, reference: dict) -> None:
    """With plans (D = 4), a 30 s outage from the first progress line on: the edge goes on
    taking the planned readings while the link is down (the arm in real time), then waits at the
    plan's leaves; the readings reach the ground when the link returns, nothing lost, nothing
    repeated, the same mission as in process."""
    if reference["depth"] == 1:
        pytest.skip("one reading per round trip: the edge has nothing planned to walk alone")
    outage_s = 30.0
    box: dict = {}

    def outage(link, state: dict) -> None:
        wait_progress(state["ground"], 1)
        # the edge walking the plan that followed the first readings (not waiting at the first
        # plan's leaves for it: on a loaded machine the cut could catch that plan in the link)
        wait_reading_underway(state["journal"], "link-f", min_plan_version=2)
        box["at"] = time.time()
        link.outage(outage_s)

    run_link_mission(tmp_path, reference, "link-f", {"delay_s": 0.05}, outage,
                     edge_extra=("--time-scale", "1"), timeout_s=400)
    t0 = box["at"]
    during = [t for t in _edge_reading_times(tmp_path / "edge.journal", "link-f")
              if t0 < t < t0 + outage_s]
    assert len(during) >= 2, f"{len(during)} reading(s) taken while the link was down"


@pytest.mark.parametrize("below", [("--plan-tail", "6"), ("--plan-policy", "8")],
                         ids=["tail", "policy"])
def test_i_a_10s_outage_the_edge_reads_below_its_plan_s_tree(tmp_path: Path,
                                                              below: tuple[str, str]) -> None:
    """With plans 3 deep and a tail of 6 (``--edge-lag 1 --plan-tail 6``) or a policy of 8
    (``--plan-policy 8``: the edge chooses those readings itself), a 10 s cut in the middle:
    the edge reads on past the tree's leaves instead of waiting; every reading reaches the
    ground once (journal and mission log), the mission converges, and its log replays to the
    same mission."""
    mission, outage_s = "link-i", 10.0
    journal, log, summary = tmp_path / "edge.journal", tmp_path / "m.mcap", tmp_path / "s.json"
    with emulated_link(static_neighbors=True, seed=3, delay_s=0.05) as link:
        endpoint = f"tcp/{link.addr('ground')}:{PORT}"
        router = HostProcess(link, "ground", router_argv(endpoint), name="router")
        router.wait_for("router ready", timeout_s=30)
        edge = HostProcess(link, "edge", edge_argv(endpoint, journal, seed=SEED,
                                                   extra=("--time-scale", "1")), name="edge")
        ground = HostProcess(link, "ground", ground_argv(endpoint, scene=SCENE, seed=SEED, extra=[
            *MISSION_ARGS, "--plan-depth", "3", "--edge-lag", "1", *below,
            "--mission-id", mission, "--log", str(log), "--summary", str(summary),
            "--edge-wait", "120"]), name="ground")
        try:
            wait_progress(ground, 3)
            wait_reading_underway(journal, mission)
            t0 = time.time()
            link.outage(outage_s)
            assert ground.wait(300) == 0, ground.tail() + "\n" + edge.tail()
        except BaseException:
            print(ground.tail(60))
            print(edge.tail(30))
            raise
        edge.stop()
        router.stop()
    during = [t for t in _edge_reading_times(journal, mission) if t0 < t < t0 + outage_s]
    got = json.loads(summary.read_text())
    print(f"{mission}: {len(during)} readings in the cut, {got['n_measurements']} used, "
          f"wall {got['timing']['wall_s']:.1f} s")
    assert len(during) >= 5, f"{len(during)} reading(s) in the cut: the tree holds 3 at most"
    assert got["stop_reason"] == "converged"
    taken = journal_readings(journal, mission)
    ids = log_request_ids(log)
    assert all(n == 1 for n in taken.values()), taken
    assert len(ids) == len(set(ids)) == got["n_measurements"] and set(ids) <= set(taken)
    # the log, readings below the tree and all, replays to the same mission
    replay = subprocess.run([PYTHON, "-m", "ground", "replay", "--quiet", str(log)], cwd=tmp_path,
                            env=env(), capture_output=True, text=True, timeout=300)
    assert replay.returncode == 0 and "OK: replay reproduces the log" in replay.stdout, (
        replay.stdout[-2000:] + replay.stderr[-2000:])


def test_d_edge_killed_and_restarted(tmp_path: Path, reference: dict) -> None:
    def kill_edge(link, state: dict) -> None:
        wait_progress(state["ground"], reference["n_measurements"] // 2)
        state["edge"].proc.kill()
        state["edge"].proc.wait(10)
        time.sleep(1.0)
        state["edge"] = HostProcess(link, "edge", state["edge_argv"], name="edge2")
        state_box["ground"] = state["ground"]

    state_box: dict = {}
    f = run_link_mission(tmp_path, reference, "link-d", {"delay_s": 0.05}, kill_edge)
    err = "\n".join(state_box["ground"].stderr_lines)
    assert "edge offline" in err and err.count("edge online") >= 2  # presence seen
    assert f["retries"] >= 1  # the request sent while the edge was down was sent again


def test_e_ground_killed_and_restarted(tmp_path: Path, reference: dict) -> None:
    def kill_ground(link, state: dict) -> None:
        wait_progress(state["ground"], reference["n_measurements"] // 2)
        state["ground"].proc.kill()
        state["ground"].proc.wait(10)
        state["ground"] = HostProcess(link, "ground", state["ground_argv"], name="ground2")
        state_box["ground"] = state["ground"]

    state_box: dict = {}
    run_link_mission(tmp_path, reference, "link-e", {"delay_s": 0.05}, kill_ground)
    err = state_box["ground"].stderr_lines
    assert any("resuming mission link-e" in ln for ln in err)
    prior = json.loads((tmp_path / "stats.json").read_text())["sim"]["prior_readings"]
    assert prior >= reference["n_measurements"] // 2


def test_bench_link_smoke(tmp_path: Path) -> None:
    """``ii bench link`` runs and reports one row per profile with sane figures."""
    out = tmp_path / "rows.json"
    p = subprocess.run([PYTHON, "-m", "ground", "bench", "link", "--profiles",
                        "loopback,lan-5ms", "--plan-depth", "3", "--time-scale", "0.5",
                        "--edge-sessions", "2", "--json", str(out)], env=env(), cwd=tmp_path,
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    rows = json.loads(out.read_text())
    assert [(r["profile"], r["plan_depth"], r["edge_sessions"]) for r in rows] == [
        ("loopback", 1, 1), ("loopback", 3, 2), ("lan-5ms", 1, 2), ("lan-5ms", 3, 2)]
    for r in rows:
        assert r["readings"] > 0 and r["wall_s"] > 0 and r["edge_readings"] >= r["readings"]
        assert r["loopback_wall_s"] == rows[0]["wall_s"]
        assert r["ratio_to_loopback"] == pytest.approx(r["wall_s"] / rows[0]["wall_s"])
        assert r["ratio"] >= 0.5
        if r["plan_depth"] == 1:
            assert r["rt_per_reading"] >= 1.0 and r["tree_depth"] == 1
        else:
            assert r["tree_depth"] == 3  # plans were sent
    assert "to loop" in p.stdout and "lan-5ms" in p.stdout and "edge sessions 2" in p.stdout
    assert all(r["duplicates"] > 0 for r in rows[1:])  # the second session's copies


def test_bench_link_configs_scale_the_lease_and_the_blocked_send_wait_with_the_delay(
        tmp_path: Path) -> None:
    """At 5 s one way with Zenoh's 10 s lease and 5 s blocked-send wait, the edge's session was
    closed after the first step and was not back within 3 min: the bench's configs scale both
    with the one-way delay, and Zenoh reads them back."""
    import zenoh

    from ground.bench.link import _zenoh_configs

    for delay, lease_ms in ((0.0, 10_000), (5.0, 30_000)):
        run_dir = tmp_path / f"d{delay:g}"
        run_dir.mkdir()
        for path in _zenoh_configs(run_dir, "tcp", "10.77.0.1", delay):
            cfg = zenoh.Config.from_file(str(path))
            assert json.loads(cfg.get_json("transport/link/tx/lease")) == lease_ms
            block = json.loads(cfg.get_json("transport/link/tx/queue/congestion_control/block"))
            assert block["wait_before_close"] == int(1e6 * (5.0 + 4.0 * delay))
            assert json.loads(cfg.get_json("transport/unicast/open_timeout")) == int(
                1000 * (10.0 + 8.0 * delay))
