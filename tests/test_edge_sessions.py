"""An edge on redundant Zenoh sessions (``ii edge --sessions N``): each a connection of its own
to a real router, every reading and status sent on each, commands taken from any with the
other sessions' copies dropped; the journal still holds every reading once, a stale plan still
never moves the arm, and a ground takes the sessions as the edge's only when told how many
(``ii ground --edge-sessions N``)."""

from __future__ import annotations

import json
import re
import subprocess

import pytest
from runtimeutil import PYTHON, env, exactly_once, ground_argv
from test_edge_plans import OUTSIDE, chain_plan
from test_edge_zenoh import (  # noqa: F401 - fixtures
    EdgeProcess,
    edges,
    ground_factory,
    journal_counts,
    router,
)

from edge.journal import read_records
from protocol.keys import keys
from protocol.messages import MeasureRequest, Reason, encode

pytestmark = pytest.mark.slow


def test_an_edge_on_two_sessions_takes_each_command_once_and_answers_on_both(
        router, edges, ground_factory, tmp_path) -> None:  # noqa: F811
    k = keys("zt-two")
    g = ground_factory(k)
    journal = tmp_path / "edge.journal"
    edge = EdgeProcess(router, k.instrument, journal, "--sessions", "2",
                       "--scene", "circle:12,17,4")
    edges.append(edge)
    g.wait(lambda: g.edge_alive())

    g.send("measure", encode(MeasureRequest(mission="m2", request_id="r1", x=12.0, y=17.0)))
    first, second = g.reading("r1", n=2)  # one copy per session: the same message
    assert first == second and not first.replay

    plan = chain_plan("m2", 2, OUTSIDE[:3], white_child=False, prefix="m2.n")
    ids = [n.request_id for n in plan.nodes]
    g.send("measure", encode(plan))
    g.send("measure", encode(plan))  # a re-send (same bytes here): a duplicate, ignored
    for rid in ids:
        a, b = g.reading(rid, n=2)
        assert a == b and a.plan_version == 2
    # an older version afterwards: stale, refused (on both sessions), its node never read
    stale = chain_plan("m2", 1, [OUTSIDE[5]], prefix="m2.old")
    g.send("measure", encode(stale))
    g.wait(lambda: len([m for m in g.rejections if m.request_id == stale.request_id]) >= 2)
    refused = [m for m in g.rejections if m.request_id == stale.request_id]
    assert {m.reason for m in refused} == {Reason.STALE_PLAN} and refused[0] == refused[1]

    # statuses on the first session only: no two statuses with the same seq
    seqs = [m.seq for m in g.statuses]
    assert seqs and len(seqs) == len(set(seqs))
    readings, started = journal_counts(journal)
    assert readings == {"r1": 1, **{rid: 1 for rid in ids}}  # each taken once
    assert started == readings and "m2.old0" not in started
    assert sum(1 for r in read_records(journal) if r["t"] == "plan") == 1
    assert edge.stop() == 0
    text = edge.log.read_text()
    copies = int(re.search(r"(\d+) command copies dropped", text).group(1))
    # every command reached both sessions: the copy of each was dropped (5 commands, the
    # second send of the plan included -- the executor ignored that one as a duplicate)
    assert copies == 5, text[-2000:]


def ground_run(endpoint: str, extra: list[str], cwd) -> subprocess.CompletedProcess:
    argv = ground_argv(endpoint, instrument="zt-mission", extra=[
        "--tolerance", "0.7", "--log-level", "INFO", *extra])
    return subprocess.run(argv, cwd=cwd, env=env(), capture_output=True, text=True,
                          timeout=300)


def test_a_mission_with_an_edge_on_two_sessions_counts_every_reading_once(
        router, edges, tmp_path) -> None:  # noqa: F811
    journal = tmp_path / "edge.journal"
    edge = EdgeProcess(router, "zt-mission", journal, "--sessions", "2",
                       "--scene", "circle:11,16,4.5", "--seed", "1")
    edges.append(edge)
    # a ground told of one session takes nothing from two claimants: no edge appears
    refused = ground_run(router, ["--no-log", "--edge-wait", "3", "--mission-id", "mz0"],
                         tmp_path)
    assert refused.returncode == 1
    assert "2 sessions hold the edge's publisher keys" in refused.stderr
    assert "no edge of instrument 'zt-mission' appeared within 3 s" in refused.stderr

    log, stats = tmp_path / "m.mcap", tmp_path / "stats.json"
    done = ground_run(router, ["--edge-sessions", "2", "--plan-depth", "3",
                               "--mission-id", "mz1", "--log", str(log), "--stats",
                               str(stats)], tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    ids = exactly_once(journal, log, "mz1")
    got = json.loads(stats.read_text())["zt-mission"]
    assert got["n_measurements"] == len(ids) > 3
    # the other session's copy of every reading (the last one's may come after the end)
    assert got["duplicates"] >= len(ids) - 1
    assert got["not_from_edge"] == 0
    # the link's delivery per reading (edge's stamp -> first copy here; one clock): once each
    assert len(got["delivery_s"]) == len(ids) and all(0 <= d < 10 for d in got["delivery_s"])
    # the log (both sessions' copies in it) replays to the same mission
    replay = subprocess.run([PYTHON, "-m", "ground", "replay", "--quiet", str(log)], cwd=tmp_path,
                            env=env(), capture_output=True, text=True, timeout=300)
    assert replay.returncode == 0 and "OK: replay reproduces the log" in replay.stdout, (
        replay.stdout[-2000:] + replay.stderr[-2000:])
    assert edge.stop() == 0



@pytest.mark.parametrize("sporadic", [False, True], ids=["periodic", "sporadic"])
def test_a_sporadic_heartbeat_is_sent_only_after_a_publication(
        router, edges, ground_factory, tmp_path, sporadic) -> None:  # noqa: F811
    """The data publishers' sequence-number heartbeats (every 0.5 s) on an idle edge after one
    reading: the reading publisher sends 2 per second by default (the rejection publisher,
    which published nothing, none), with ``--sporadic-heartbeat`` only the one after the
    reading."""
    import threading
    import time

    k = keys(f"zt-hb-{'s' if sporadic else 'p'}")
    g = ground_factory(k)
    beats: list[str] = []
    lock = threading.Lock()

    def on_beat(sample) -> None:
        with lock:
            beats.append(str(sample.key_expr))

    sub = g.session.declare_subscriber(f"{k.base}/data/*/@adv/**", on_beat)
    try:
        edge = EdgeProcess(router, k.instrument, journal := tmp_path / "edge.journal",
                           *(["--sporadic-heartbeat"] if sporadic else []))
        edges.append(edge)
        g.wait(lambda: g.edge_alive())
        g.send("measure", encode(MeasureRequest(mission="hb", request_id="r1", x=12.0,
                                                y=17.0)))
        g.reading("r1")
        time.sleep(0.3)
        with lock:
            beats.clear()
        time.sleep(3.0)
        with lock:
            n = len(beats)
    finally:
        sub.undeclare()
    if sporadic:
        assert n <= 1, beats
    else:
        assert n >= 4, beats  # 2 per second x 3 s, less the edges
    assert journal_counts(journal)[0] == {"r1": 1}
    assert edge.stop() == 0
