"""The executor walking contingent plans, without Zenoh: the walk follows each reading's class,
a bad node rejects the whole plan, a stale plan never moves the arm, a newer plan replaces the
rest of the walk, stop/abort/e-stop end it, and a restarted executor goes on from its journal."""

from __future__ import annotations

import base64
import dataclasses
import time
from pathlib import Path

import numpy as np
import pytest
from test_edge_executor import SCENE, Outbox

from edge.executor import Executor
from edge.journal import Journal, read_records
from edge.sim_driver import SimDriver
from protocol.messages import (
    Abort,
    MissionStop,
    Plan,
    PlanNode,
    PlanPolicy,
    Reading,
    Reason,
    Rejection,
    Reset,
    encode,
)
from protocol.plans import expand, next_node, walk

INSIDE = (12.0, 17.0)  # the scene's circle: a white reading (about 1)
OUTSIDE = [(3.0, 5.0), (4.0, 6.0), (5.0, 7.0), (6.0, 8.0), (3.0, 25.0), (4.0, 26.0),
           (17.0, 26.0), (17.0, 5.0)]  # black readings (about 0)


def make(tmp_path: Path, *, time_scale: float = 0.0, name: str = "j"):
    out = Outbox()
    journal = Journal(tmp_path / name)
    driver = SimDriver(SCENE, seed=1, time_scale=time_scale)
    ex = Executor(driver, journal, publish=out)
    ex.start()
    return ex, driver, journal, out


def chain_plan(mission: str, version: int, points: list[tuple[float, float]], *,
               prefix: str = "n", white_child: bool = True, rid: str | None = None) -> Plan:
    """A chain: node k splits at 0.5 and its child for class 1 (white) if ``white_child`` else
    class 0 (black) is node k + 1; the other class has no child (the walk would stop there)."""
    nodes = [PlanNode(request_id=f"{prefix}0", x=points[0][0], y=points[0][1], bounds=(0.5,))]
    for k, (x, y) in enumerate(points[1:], start=1):
        last = k == len(points) - 1
        nodes.append(PlanNode(request_id=f"{prefix}{k}", x=x, y=y, parent=k - 1,
                              branch=1 if white_child else 0, bounds=() if last else (0.5,)))
    return Plan(mission=mission, request_id=rid or f"{mission}.plan{version}", version=version,
                nodes=tuple(nodes))


def readings(out: Outbox) -> list[Reading]:
    return [r for r in out.of(Reading) if not r.replay]


def test_the_edge_walks_the_branch_of_each_readings_class_and_waits_at_the_leaf(
        tmp_path: Path) -> None:
    ex, drv, j, out = make(tmp_path)
    # root inside (white, class 1) -> node 1 (black point) -> its class-0 child -> ...
    nodes = (
        PlanNode(request_id="a", x=12.0, y=17.0, bounds=(0.5,)),
        PlanNode(request_id="b-black", x=3.0, y=5.0, parent=0, branch=0),
        PlanNode(request_id="c-white", x=4.0, y=6.0, parent=0, branch=1, bounds=(0.5,)),
        PlanNode(request_id="d", x=5.0, y=7.0, parent=2, branch=0),
        PlanNode(request_id="e", x=13.0, y=17.0, parent=2, branch=1),
    )
    plan = Plan(mission="m", request_id="m.p1", version=1, nodes=nodes)
    ex.handle("measure", encode(plan))
    out.wait(lambda: len(readings(out)) == 3)
    assert ex.wait_idle()
    time.sleep(0.2)
    got = readings(out)
    assert [r.request_id for r in got] == ["a", "c-white", "d"]  # white, then black
    assert all(r.plan_version == 1 for r in got)
    assert drv.reads == 3 and not out.of(Rejection)
    why = {r["rid"]: r for r in read_records(j.path) if r["t"] == "accepted"}
    assert (why["c-white"]["node"], why["c-white"]["parent"], why["c-white"]["branch"]) == (2, 0, 1)
    assert why["d"]["plan_version"] == 1 and why["a"]["parent"] == -1
    assert [r["version"] for r in read_records(j.path) if r["t"] == "plan"] == [1]
    ex.stop()


def _policy_off_field() -> Plan:
    """A plan whose policy (readings the edge would choose below the tree) has a point off
    the field."""
    classes = base64.b64encode(np.packbits(np.ones((3, 8), dtype=bool), axis=1,
                                           bitorder="little").tobytes()).decode()
    policy = PlanPolicy(ids=("p0",), points=(*OUTSIDE[0], 25.0, 5.0), samples=8,
                        classes=classes, bound=0.5)
    return dataclasses.replace(chain_plan("m", 1, [INSIDE]), policy=(policy,))


@pytest.mark.parametrize(("plan", "named"), [
    (chain_plan("m", 1, [INSIDE, (25.0, 5.0), OUTSIDE[0]]), "node 1 (n1)"),
    (_policy_off_field(), "policy point 1"),
], ids=["node", "policy"])
def test_a_node_out_of_reach_rejects_the_whole_plan_naming_it_and_nothing_moves(
        tmp_path: Path, plan: Plan, named: str) -> None:
    ex, drv, j, out = make(tmp_path)
    ex.handle("measure", encode(plan))
    (rej,) = out.wait(lambda: out.of(Rejection))
    assert rej.request_id == "m.plan1" and rej.reason == Reason.OFF_FIELD
    assert named in rej.message
    time.sleep(0.3)
    assert drv.reads == 0 and drv.arm.moves == 0 and j.plan_version("m") == 0
    ex.stop()


def test_a_stale_plan_never_moves_the_arm_even_after_its_replacement(tmp_path: Path) -> None:
    ex, drv, j, out = make(tmp_path)
    ex.handle("measure", encode(chain_plan("m", 2, [INSIDE], prefix="v2.")))
    out.wait(lambda: len(readings(out)) == 1)
    ex.wait_idle()
    moves = drv.arm.moves
    ex.handle("measure", encode(chain_plan("m", 1, [OUTSIDE[0], OUTSIDE[1]], prefix="v1.")))
    ex.handle("measure", encode(chain_plan("m", 2, [OUTSIDE[2]], prefix="w.", rid="other2")))
    rejs = out.wait(lambda: len(out.of(Rejection)) == 2 and out.of(Rejection))
    assert [r.reason for r in rejs] == [Reason.STALE_PLAN, Reason.STALE_PLAN]
    assert "accepted version 2" in rejs[0].message
    time.sleep(0.3)
    assert drv.arm.moves == moves and len(readings(out)) == 1
    stale = [r for r in read_records(j.path) if r["t"] == "answer" and r["kind"] == "rejection"]
    assert {r["rid"] for r in stale} == {"m.plan1", "other2"}  # journaled
    # the same stale plan again: answered from the journal, still no move
    ex.handle("measure", encode(chain_plan("m", 1, [OUTSIDE[0], OUTSIDE[1]], prefix="v1.")))
    out.wait(lambda: len(out.of(Rejection)) == 3)
    assert out.of(Rejection)[-1].replay and drv.arm.moves == moves
    ex.stop()


def test_a_newer_plan_replaces_the_rest_and_the_walk_goes_on_past_nodes_already_read(
        tmp_path: Path) -> None:
    ex, drv, j, out = make(tmp_path, time_scale=0.05)
    pts = OUTSIDE[:6]
    ex.handle("measure", encode(chain_plan("m", 1, pts, white_child=False)))
    out.wait(lambda: len(readings(out)) >= 2)
    # version 2 re-uses the ids n0..n3 (same points) and changes what follows n3
    v2_pts = [*pts[:4], (17.0, 26.0), (17.0, 5.0)]
    v2 = chain_plan("m", 2, v2_pts, white_child=False)
    v2 = Plan(mission="m", request_id="m.plan2", version=2, nodes=(
        *v2.nodes[:4],
        PlanNode(request_id="x4", x=17.0, y=26.0, parent=3, branch=0, bounds=(0.5,)),
        PlanNode(request_id="x5", x=17.0, y=5.0, parent=4, branch=0)))
    ex.handle("measure", encode(v2))
    out.wait(lambda: any(r.request_id == "x5" for r in readings(out)), timeout=30)
    assert ex.wait_idle(20)
    time.sleep(0.2)
    ids = [r.request_id for r in readings(out)]
    assert len(ids) == len(set(ids)) == 6  # no id read twice, the walk did not restart
    assert ids[:2] == ["n0", "n1"] and ids[-2:] == ["x4", "x5"]
    assert "n4" not in ids and "n5" not in ids  # dropped by the replacement
    assert {r.plan_version for r in readings(out) if r.request_id in ("x4", "x5")} == {2}
    assert all(j.executions(i) == 1 for i in ids)
    assert not out.of(Rejection)
    ex.stop()


def test_mission_stop_abort_and_emergency_stop_end_the_walk(tmp_path: Path) -> None:
    ex, drv, j, out = make(tmp_path, time_scale=0.05)
    pts = OUTSIDE
    ex.handle("measure", encode(chain_plan("m", 1, pts, white_child=False)))
    out.wait(lambda: len(readings(out)) >= 1)
    ex.handle("mission", encode(MissionStop(mission="m", request_id="m.stop")))
    ex.wait_idle(20)
    n = len(readings(out))
    assert n < len(pts)
    time.sleep(0.3)
    assert len(readings(out)) == n
    assert [r["why"] for r in read_records(j.path) if r["t"] == "plan_end"] == ["stop"]
    # a newer plan walks again, from where the readings stand
    ex.handle("measure", encode(chain_plan("m", 2, pts, white_child=False)))
    out.wait(lambda: len(readings(out)) > n)
    ex.handle("abort", encode(Abort(request_id="e", emergency=True)))
    ex.wait_idle(20)
    k = len(readings(out))
    time.sleep(0.3)
    assert len(readings(out)) == k < len(pts)
    ex.handle("abort", encode(Reset(request_id="reset")))
    time.sleep(0.3)
    assert len(readings(out)) == k  # the ended plan is not resumed by the reset
    ids = [r.request_id for r in readings(out)]
    assert len(ids) == len(set(ids))
    ex.stop()


def _policy_walk_plan() -> tuple[Plan, list[PlanNode]]:
    """A root inside the circle (white: the tree ends there) and a policy of 256 random
    hypotheses over the black points; the nodes the edge walks (every policy point black)."""
    bits = np.random.default_rng(2).random((1 + len(OUTSIDE), 256)) < 0.5
    bits[0] = True  # every hypothesis predicts the root white
    classes = base64.b64encode(np.packbits(bits, axis=1, bitorder="little").tobytes()).decode()
    policy = PlanPolicy(ids=tuple(f"p{k}" for k in range(len(OUTSIDE))),
                        points=tuple(v for p in OUTSIDE for v in p), samples=256,
                        classes=classes, bound=0.5)
    plan = dataclasses.replace(chain_plan("m", 1, [INSIDE]), policy=(policy,))
    values = {"n0": 1.0}
    while (i := next_node(exp := expand(plan, values), values)) is not None:
        values[exp[i].request_id] = 0.0
    return plan, list(expand(plan, values))


def _chain_walk_plan() -> tuple[Plan, list[PlanNode]]:
    plan = chain_plan("m", 1, OUTSIDE[:7], white_child=False)
    return plan, list(plan.nodes)


@pytest.mark.parametrize("make_plan", [_chain_walk_plan, _policy_walk_plan],
                         ids=["tree", "policy"])
def test_a_restarted_executor_reloads_the_plan_and_finishes_the_walk_once(
        tmp_path: Path, make_plan) -> None:
    """Also below the tree: the policy's choices are made again from the journal's readings,
    the same ones, so the walk goes on where it stood."""
    plan, want = make_plan()
    assert len(want) >= 5
    ex, drv, j, out = make(tmp_path, time_scale=0.05)
    ex.handle("measure", encode(plan))
    out.wait(lambda: len(readings(out)) >= 2)
    ex.stop()  # after the node in progress
    j.close()
    first = [r.request_id for r in readings(out)]
    assert 2 <= len(first) < len(want)
    ex2, drv2, j2, out2 = make(tmp_path, time_scale=0.0)
    out2.wait(lambda: len(readings(out2)) + len(first) == len(want))
    assert ex2.wait_idle()
    second = readings(out2)
    assert first + [r.request_id for r in second] == [n.request_id for n in want]
    assert [(r.target_x, r.target_y) for r in second] == [(n.x, n.y) for n in want[len(first):]]
    assert all(j2.executions(n.request_id) == 1 for n in want)
    values = {r.request_id: r.value for r in readings(out) + second}
    assert walk(expand(plan, values), values) == list(range(len(want)))
    ex2.stop()
