"""Mission control for a fleet: ``ii submit``, ``ii missions`` and a pool of ground workers
(``ii ground --pool``) with the edge's lease as the arbiter, and failover when a worker is
SIGKILLed: every mission finishes on another worker with 0 lost and 0 duplicated readings
(checked against each edge's journal), and each mission's readings equal the same mission run
alone (``ii mission --inproc``, same seed and scene)."""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

import pytest
from runtimeutil import (
    FAST,
    PYTHON,
    Proc,
    edge_argv,
    env,
    exactly_once,
    free_endpoint,
    processes,
    router_argv,
)

pytestmark = pytest.mark.slow

LEASE_S = 3.0
TOL = ["--tolerance", "0.5"]
FLEET = {"alpha": ("circle:11,16,4.5", 5), "bravo": ("circle:7,20,3.5", 6),
         "charlie": ("circle:13,10,5", 7)}


def ii(*argv: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([PYTHON, "-m", "ground", *argv], env=env(), capture_output=True,
                          text=True, timeout=timeout)


def alone(tmp: Path, scene: str, seed: int) -> dict:
    out = tmp / f"alone.{seed}.json"
    subprocess.run([PYTHON, "-m", "ground", "mission", "--inproc", "--no-log", "--quiet",
                    "--scene", scene, "--seed", str(seed), *FAST, *TOL, "--summary", str(out)],
                   check=True, env=env(), cwd=tmp, capture_output=True, timeout=300)
    return json.loads(out.read_text())


def worker(endpoint: str, tmp: Path, name: str) -> Proc:
    return Proc(name, [PYTHON, "-m", "ground", "ground", "--pool", "--worker", name, "--mode",
                       "client", "--connect", endpoint, "--log-dir", str(tmp / "logs"),
                       "--summary-dir", str(tmp / "sums"), "--log-level", "WARNING"], cwd=tmp)


def missions(endpoint: str) -> dict[str, dict]:
    got = ii("missions", "--connect", endpoint, "--json")
    assert got.returncode == 0, got.stderr
    return {r["mission_id"]: r for r in json.loads(got.stdout)}


def test_a_killed_worker_s_missions_finish_on_another_with_nothing_lost_or_taken_twice(
        tmp_path: Path) -> None:
    ref = {n: alone(tmp_path, scene, seed) for n, (scene, seed) in FLEET.items()}
    endpoint = free_endpoint()
    with processes() as procs:
        r = Proc("router", router_argv(endpoint))
        procs.append(r)
        r.wait_for("router ready")
        for name, (scene, seed) in FLEET.items():
            e = Proc(f"edge-{name}", edge_argv(endpoint, tmp_path / f"{name}.journal",
                                               instrument=name, scene=scene, seed=seed,
                                               extra=["--time-scale", "0.3", "--lease",
                                                      str(LEASE_S)]))
            procs.append(e)
            e.wait_for("edge ready")
        workers = {n: worker(endpoint, tmp_path, n) for n in ("w1", "w2")}
        procs.extend(workers.values())
        for w in workers.values():
            w.wait_for("pool worker ready", stream="err")
        # a submission while no mission option is valid is refused before any work
        bad = ii("submit", "--connect", endpoint, "--instrument", "no/such")
        assert bad.returncode == 2 and len(bad.stderr.strip().splitlines()) == 1, bad.stderr
        for name, (scene, seed) in FLEET.items():
            got = ii("submit", "--connect", endpoint, "--instrument", name, "--mission-id",
                     f"m-{name}", "--seed", str(seed), "--scene", scene, *FAST, *TOL)
            assert got.returncode == 0, got.stderr
            assert got.stdout.strip() == f"m-{name}"  # the id, at once
        # kill the worker holding a mission once that mission has 3 readings (read from the
        # edge's journal: the holder of its lease, the readings of its mission)
        from edge.journal import read_records

        victim = None
        deadline = time.monotonic() + 120
        while victim is None:
            assert time.monotonic() < deadline, "no mission got going"
            for name in FLEET:
                recs = read_records(tmp_path / f"{name}.journal")
                grants = [r for r in recs if r["t"] == "lease"]
                n = sum(1 for r in recs if r["t"] == "answer" and r["kind"] == "reading")
                if grants and n >= 3 and not any(
                        r["t"] == "lease_end" and r["epoch"] == grants[-1]["epoch"] for r in recs):
                    victim = {"worker": grants[-1]["holder"].rsplit("/", 1)[-1],
                              "mission_id": f"m-{name}"}
                    break
            else:
                time.sleep(0.1)
        workers[victim["worker"]].kill()
        t_kill = time.monotonic()
        other = workers["w2" if victim["worker"] == "w1" else "w1"]
        other.wait_for(f"{victim['mission_id']}: taking over at reading", timeout_s=60,
                       stream="err")
        grant_s = time.monotonic() - t_kill
        other.wait_for(f"{victim['mission_id']}: first new reading after the takeover",
                       timeout_s=60, stream="err")
        takeover_s = time.monotonic() - t_kill
        print(f"\nfailover: kill -> lease granted to the other worker {grant_s:.2f} s, -> first "
              f"new reading {takeover_s:.2f} s (lease {LEASE_S:g} s; goal <= {2 * LEASE_S:g} s)")
        print("\n".join(ln for ln in other.err if "after the" in ln))
        deadline = time.monotonic() + 300
        while True:
            rows = missions(endpoint)
            if all(rows.get(f"m-{n}", {}).get("state") in ("done", "failed") for n in FLEET):
                break
            assert time.monotonic() < deadline, rows
            time.sleep(1.0)
        assert other.alive()
    for name in FLEET:
        row = rows[f"m-{name}"]
        assert row["state"] == "done" and row["converged"], row
        got = json.loads((tmp_path / "sums" / f"m-{name}.json").read_text())
        assert got["n_measurements"] == ref[name]["n_measurements"], name
        for a, b in zip(got["measurements"], ref[name]["measurements"], strict=True):
            assert a["x"] == pytest.approx(b["x"], abs=1e-9)
            assert a["y"] == pytest.approx(b["y"], abs=1e-9)
            assert a["value"] == pytest.approx(b["value"], abs=1e-9)
        log = tmp_path / "logs" / f"m-{name}.{row['worker']}.mcap"
        exactly_once(tmp_path / f"{name}.journal", log, f"m-{name}",
                     expected=ref[name]["n_measurements"])
    taken = rows[victim["mission_id"]]
    assert taken["worker"] != victim["worker"] and taken["takeover_at"] >= 3
    from ground.logs.reader import load_mission

    events = [e for e in load_mission(tmp_path / "logs" / (
        f"{victim['mission_id']}.{taken['worker']}.mcap")).events if e.get("kind") == "takeover"]
    assert [e["at_reading"] for e in events] == [taken["takeover_at"]]
    # the taker's log holds the whole mission: the steps it replayed fast (no inquiry) are
    # marked, and ii replay / ii log info / ii report work on it
    taken_log = tmp_path / "logs" / f"{victim['mission_id']}.{taken['worker']}.mcap"
    logged = load_mission(taken_log)
    k = taken["takeover_at"]
    assert [bool(s.get("replayed")) for s in logged.steps][:k + 1] == [True] * k + [False]
    assert not any(s.get("replayed") for s in logged.steps[k:])
    assert all(len(s["candidates_x"]) == 0 for s in logged.steps[:k])
    rep = ii("replay", str(taken_log), timeout=300)
    assert rep.returncode == 0, rep.stdout + rep.stderr
    info = ii("log", "info", str(taken_log))
    assert info.returncode == 0, info.stderr
    assert f"takeover: at reading {k} by worker {taken['worker']}" in info.stdout, info.stdout
    figs = ii("report", str(taken_log), "--out", str(tmp_path / "figs"), "--quiet",
              timeout=300)
    assert figs.returncode == 0, figs.stderr
    assert len(list((tmp_path / "figs").glob("*.png"))) >= 2
    # the lease passes within one lease time (plus a worker tick and a query); the first new
    # reading then needs the replay of the readings so far and one arm move (printed above)
    assert grant_s <= LEASE_S + 1.0


def test_submit_wait_follows_the_mission_and_no_worker_means_exit_1(tmp_path: Path) -> None:
    endpoint = free_endpoint()
    with processes() as procs:
        r = Proc("router", router_argv(endpoint))
        procs.append(r)
        r.wait_for("router ready")
        lonely = ii("submit", "--connect", endpoint, "--instrument", "sim", "--ack-timeout",
                    "1", *FAST)
        assert lonely.returncode == 1 and "no pool worker" in lonely.stderr, lonely.stderr
        e = Proc("edge", edge_argv(endpoint, tmp_path / "sim.journal"))
        procs.append(e)
        e.wait_for("edge ready")
        w = worker(endpoint, tmp_path, "solo")
        procs.append(w)
        w.wait_for("pool worker ready", stream="err")
        got = ii("submit", "--connect", endpoint, "--instrument", "sim", "--mission-id", "mw",
                 "--wait", *FAST, *TOL, timeout=300)
        assert got.returncode == 0, got.stderr
        assert "mw done on solo" in got.stderr
        assert missions(endpoint)["mw"]["state"] == "done"


def test_a_worker_whose_mission_stalls_releases_its_lease_and_another_finishes_it(
        tmp_path: Path) -> None:
    """The lease thread of a worker renews for as long as its process lives; a mission thread
    that hangs (here: an observer of an embedding program that blocks at the 3rd reading)
    would hold its instrument for ever.  After ``stall_s`` without a step, a reading or a wait
    on the edge, the worker releases the lease; another worker takes the mission over from the
    edge's journal and finishes it, every reading taken once; the stalled thread, let go, ends
    without touching the mission's state."""
    import io
    import threading

    import zenoh

    from ground.remote.pool import PoolConfig, PoolWorker
    from protocol.session import ZenohOptions, config_from_options

    scene, seed = FLEET["alpha"]
    ref = alone(tmp_path, scene, seed)
    stall_s = 4.0
    hang, hung = threading.Event(), threading.Event()

    class Blocks:
        def on_reading(self, n: int, measurement: object) -> None:
            if n == 3:
                hung.set()
                hang.wait(300)

    endpoint = free_endpoint()
    with processes() as procs:
        r = Proc("router", router_argv(endpoint))
        procs.append(r)
        r.wait_for("router ready")
        e = Proc("edge-alpha", edge_argv(endpoint, tmp_path / "alpha.journal", instrument="alpha",
                                         scene=scene, seed=seed,
                                         extra=["--time-scale", "0.3", "--lease", str(LEASE_S)]))
        procs.append(e)
        e.wait_for("edge ready")
        session = zenoh.open(config_from_options(ZenohOptions(
            mode="client", connect=(endpoint,), connect_timeout_s=10.0)))
        err = io.StringIO()
        w1 = PoolWorker(session, PoolConfig(worker="w1", log_dir=tmp_path / "logs",
                                            summary_dir=tmp_path / "sums", stall_s=stall_s),
                        err=err, out=io.StringIO(), observers=[lambda sub: Blocks()])
        stop = threading.Event()
        serving = threading.Thread(target=w1.serve, args=(stop,), daemon=True)
        try:
            w1.start()
            serving.start()
            got = ii("submit", "--connect", endpoint, "--instrument", "alpha", "--mission-id",
                     "m-alpha", "--seed", str(seed), "--scene", scene, *FAST, *TOL)
            assert got.returncode == 0, got.stderr
            assert hung.wait(120), err.getvalue()
            t_hung = time.monotonic()
            w2 = worker(endpoint, tmp_path, "w2")  # only now: w1 alone could take the mission
            procs.append(w2)
            w2.wait_for("pool worker ready", stream="err")
            w2.wait_for("m-alpha: taking over at reading 3", timeout_s=60, stream="err")
            took_s = time.monotonic() - t_hung
            assert "stalled" in err.getvalue() and "lease released" in err.getvalue(), \
                err.getvalue()
            deadline = time.monotonic() + 300
            while missions(endpoint).get("m-alpha", {}).get("state") not in ("done", "failed"):
                assert time.monotonic() < deadline
                time.sleep(1.0)
            hang.set()  # the stalled thread goes on: it finds its source closed and leaves
            deadline = time.monotonic() + 60
            while w1.running:
                assert time.monotonic() < deadline, "the stalled mission thread did not end"
                time.sleep(0.2)
            time.sleep(1.0)
            row = missions(endpoint)["m-alpha"]
        finally:
            hang.set()
            stop.set()
            serving.join(10)
            w1.close()
            session.close()
    print(f"\nstall: hung at reading 3 -> taken over by w2 after {took_s:.2f} s "
          f"(stall {stall_s:g} s, lease {LEASE_S:g} s)")
    assert row["state"] == "done" and row["converged"] and row["worker"] == "w2", row
    assert row["takeover_at"] == 3, row
    got = json.loads((tmp_path / "sums" / "m-alpha.json").read_text())
    assert [m["value"] for m in got["measurements"]] == pytest.approx(
        [m["value"] for m in ref["measurements"]], abs=1e-9)
    exactly_once(tmp_path / "alpha.journal", tmp_path / "logs" / "m-alpha.w2.mcap", "m-alpha",
                 expected=ref["n_measurements"])
    # the lease went at the first renewal after stall_s (a third of the lease later at most),
    # then w2's next look at the queue and its lease query
    assert took_s <= stall_s + LEASE_S + 5.0
