"""A real edge process walking a contingent plan over a real Zenoh router, SIGKILLed in the
middle of the plan and restarted: it reloads the plan from its journal and finishes the walk,
with no duplicate and no missing reading (checked against the journal)."""

from __future__ import annotations

import time

import pytest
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
from protocol.messages import encode

pytestmark = pytest.mark.slow


def test_an_edge_killed_mid_plan_finishes_the_walk_once_after_a_restart(
        router, edges, ground_factory, tmp_path) -> None:  # noqa: F811
    k = keys("zt-plan-kill")
    g = ground_factory(k)
    journal = tmp_path / "edge.journal"
    # time scale 0.5: about 1 s of real arm motion per reading, so the kill lands mid-plan
    scene = ("--scene", "circle:12,17,4")  # the points of the plan are all black
    edge = EdgeProcess(router, k.instrument, journal, *scene, "--time-scale", "0.5")
    edges.append(edge)
    g.wait(lambda: g.edge_alive())
    plan = chain_plan("mp", 1, OUTSIDE[:6], white_child=False, prefix="mp.n")
    ids = [n.request_id for n in plan.nodes]
    deadline = time.monotonic() + 30
    next_send = 0.0
    while journal_counts(journal)[1].get(ids[2], 0) == 0:  # node 2 started
        assert time.monotonic() < deadline, "edge never started node 2"
        if time.monotonic() >= next_send:  # the ground re-sends until the edge has it
            g.send("measure", encode(plan))
            next_send = time.monotonic() + 1.0
        time.sleep(0.01)
    edge.kill()
    readings, started = journal_counts(journal)
    assert readings == {ids[0]: 1, ids[1]: 1} and started[ids[2]] == 1

    edge2 = EdgeProcess(router, k.instrument, journal, *scene)  # instantaneous arm now
    edges.append(edge2)
    g.wait(lambda: g.edge_alive())
    g.send("measure", encode(plan))  # a duplicate of the accepted plan: ignored
    g.wait(lambda: {r.request_id for r in g.readings} >= set(ids), timeout=45)
    readings, started = journal_counts(journal)
    assert readings == {i: 1 for i in ids}  # exactly once each, none missing
    assert started[ids[2]] == 2 and all(started[i] == 1 for i in ids if i != ids[2])
    assert {r.plan_version for r in g.readings} == {1}
    values = {r.request_id: r.value for r in g.readings}
    assert all(len({r.value for r in g.readings if r.request_id == i}) == 1 for i in ids)
    assert all(values[i] < 0.5 for i in ids)  # each black reading led to the next node
    assert [r["version"] for r in read_records(journal) if r["t"] == "plan"] == [1]
    assert edge2.stop() == 0
