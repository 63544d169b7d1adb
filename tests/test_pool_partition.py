"""A pool worker behind an emulated link that is cut (root only): it keeps no lease past its
expiry, another worker takes the mission over from the edge's journal, and when the link comes
back the cut-off worker's late requests take no reading (0 readings taken twice).

Edge host: the router, the edge and worker ``near``; ground host: worker ``far``, whose every
frame crosses the userspace link emulator (``sim/link``)."""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

import pytest
from linkutil import HostProcess, emulated_link
from runtimeutil import FAST, PYTHON, edge_argv, env, exactly_once, router_argv

pytestmark = [pytest.mark.link, pytest.mark.slow]

SCENE = "circle:11,16,4.5"
SEED = 1
LEASE_S = 3.0
PORT = 17447


def _worker_argv(endpoint: str, tmp: Path, name: str) -> list[str]:
    return [PYTHON, "-m", "ground", "ground", "--pool", "--worker", name, "--mode", "client",
            "--connect", endpoint, "--log-dir", str(tmp / "logs"), "--summary-dir",
            str(tmp / "sums"), "--log-level", "WARNING"]


def _ii(link, host: str, *argv: str) -> subprocess.CompletedProcess:  # noqa: ANN001
    p = link.popen(host, [PYTHON, "-m", "ground", *argv], stdout=subprocess.PIPE,
                   stderr=subprocess.PIPE, text=True, env=env())
    out, err = p.communicate(timeout=120)
    return subprocess.CompletedProcess(p.args, p.returncode, out, err)


def test_a_cut_off_worker_keeps_no_lease_and_its_late_requests_take_no_reading(
        tmp_path: Path) -> None:
    from edge.journal import read_records
    from ground.bench.fleet import lease_requests

    journal = tmp_path / "edge.journal"
    with emulated_link(static_neighbors=True, seed=3) as link:
        endpoint = f"tcp/{link.addr('edge')}:{PORT}"
        router = HostProcess(link, "edge", router_argv(endpoint), name="router")
        router.wait_for("router ready", timeout_s=30)
        edge = HostProcess(link, "edge", edge_argv(endpoint, journal, seed=SEED, extra=[
            "--time-scale", "0.3", "--lease", str(LEASE_S)]), name="edge")
        edge.wait_for("edge ready", timeout_s=60)
        far = HostProcess(link, "ground", _worker_argv(endpoint, tmp_path, "far"), name="far")
        far.wait_for("pool worker ready", timeout_s=60, stream="err")
        got = _ii(link, "ground", "submit", "--connect", endpoint, "--instrument", "sim",
                  "--mission-id", "part", "--seed", str(SEED), "--scene", SCENE, *FAST,
                  "--tolerance", "0.5")
        assert got.returncode == 0, got.stderr
        far.wait_for("part: starting on sim", timeout_s=60, stream="err")
        near = HostProcess(link, "edge", _worker_argv(endpoint, tmp_path, "near"), name="near")
        near.wait_for("pool worker ready", timeout_s=60, stream="err")
        deadline = time.monotonic() + 120
        while sum(1 for r in read_records(journal) if r["t"] == "answer") < 3:
            assert time.monotonic() < deadline, far.tail()
            time.sleep(0.2)
        link.cut()
        t_cut = time.monotonic()
        far.wait_for("part: .*lease", timeout_s=30, stream="err")  # it fenced itself
        fenced_s = time.monotonic() - t_cut
        near.wait_for("part: taking over at reading", timeout_s=60, stream="err")
        # restore within Zenoh's transport lease (10 s), so the far worker's session survives
        # and TCP delivers what it sent into the cut: late requests, after near's grant
        link.restore()
        t_restore = time.time()
        near.wait_for("part: done after", timeout_s=240, stream="err")
        time.sleep(1.0)
        records = read_records(journal)
        far.stop()
        near.stop()
        edge.stop()
        router.stop()
    print(f"\npartition: the cut-off worker stopped commanding {fenced_s:.2f} s after the cut "
          f"(lease {LEASE_S:g} s)")
    assert fenced_s < LEASE_S
    grants = [r for r in records if r["t"] == "lease"]
    assert [g["holder"] for g in grants][:2] == ["ground/pool/far", "ground/pool/near"]
    # the far worker never held the lease again, and nothing it sent after losing it ran
    assert all(g["holder"] != "ground/pool/far" for g in grants[1:])
    refused = [r for r in records if r["t"] == "lease_refused"]
    assert all(r["sender"] == "ground/pool/far" for r in refused)
    # the far worker's lease requests sent into the cut (before the link came back) that the
    # edge received only after it had granted the lease to near: late, and refused
    near_granted = grants[1]["time"]
    late = [(req.time, got) for req, got in lease_requests(journal.with_name(
        journal.name + ".mcap")) if req.sender == "ground/pool/far" and req.time < t_restore
        and got > near_granted]
    worst = max((g - s for s, g in late), default=0.0)
    print(f"late requests of the cut-off worker: {len(late)} lease request(s) sent into the "
          f"cut reached the edge after near's grant (up to {worst:.1f} s late), refused; "
          f"{len(refused)} command(s) refused and journaled")
    assert late or refused, "no late request of the cut-off worker reached the edge"
    ids = exactly_once(journal, tmp_path / "logs" / "part.near.mcap", "part")
    summary = json.loads((tmp_path / "sums" / "part.json").read_text())
    assert summary["converged"] and summary["n_measurements"] == len(ids)
