"""The ground's Zenoh runtime with contingent plans, against an in-process EdgeServer over a
real router: walk_plan hands over the readings of the edge's walk in path order, a restarted
ground's plan below the edge's accepted version is moved above it, and ``ii ground
--plan-depth 3`` runs the same mission as the in-process planned loop."""

from __future__ import annotations

import json
import subprocess
import time
from pathlib import Path

import numpy as np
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
    ground_argv,
    processes,
    router_argv,
)
from test_runtime import InprocEdge, _wait, router  # noqa: F401 - fixture

from ground.remote.runtime import ZenohReadingSource
from ground.science.plan import PlanNode, PlanTree, Policy
from protocol.keys import new_request_nonce
from protocol.session import zenoh_config
from sim.scene import Scene, Sensor, parse_shape


def _node(key: int, x: float, y: float, parent: int = -1, branch: int = 0,
          bounds: tuple[float, ...] = (0.5,)) -> PlanNode:
    return PlanNode(key=key, x=x, y=y, parent=parent, branch=branch, bounds=bounds, depth=0,
                    reach=1.0, mean=(), sd=())


def test_walk_plan_returns_the_walk_in_path_order_and_a_stale_version_is_moved_above(
        router: str, tmp_path: Path) -> None:  # noqa: F811
    expected = Sensor(Scene(parse_shape(SCENE)), seed=1)
    edge = InprocEdge(router, tmp_path / "edge.journal")
    nonce = new_request_nonce()
    session = zenoh.open(zenoh_config(mode="client", connect=[router]))
    src = ZenohReadingSource(session, "sim", "pm", edge_wait_s=10, nonce=nonce)
    try:
        src.start()
        # (11, 16) is inside the scene's circle (white: class 1) -> key 2; (3, 5) black -> key 3
        tree = PlanTree((_node(0, 11.0, 16.0), _node(1, 18.0, 2.0, 0, 0, ()),
                         _node(2, 3.0, 5.0, 0, 1), _node(3, 4.0, 6.0, 2, 0, ())), 1, 0)
        got = src.walk_plan(tree)
        assert [k for k, _ in got] == [0, 2, 3]
        assert [m.value for _, m in got] == [expected.read(x, y)
                                             for x, y in ((11.0, 16.0), (3.0, 5.0), (4.0, 6.0))]
        assert [m.extras["request_id"] for _, m in got] == [src.plan_request_id(k)
                                                            for k in (0, 2, 3)]
        assert all(m.extras["edge_plan_version"] == 1 for _, m in got)
        assert src.stats.plan_readings == 3 and edge.driver.reads == 3
        src.close()

        # a restarted ground of the same mission numbers its plans from 1 again: the edge
        # answers stale_plan, and the ground moves its versions above the accepted one
        src = ZenohReadingSource(session, "sim", "pm", edge_wait_s=10, nonce=nonce)
        src.start()
        tree2 = PlanTree((_node(4, 5.0, 7.0, bounds=()),), 1, 3)
        ((key, m),) = src.walk_plan(tree2)
        assert key == 4 and m.extras["edge_plan_version"] == 2
        assert src.stats.stale_plans >= 1
        assert all(edge.journal.executions(src.plan_request_id(k)) == 1 for k in (0, 2, 3, 4))
        assert edge.journal.executions(src.plan_request_id(1)) == 0  # off the walk
    finally:
        src.close()
        session.close()
        edge.close()


def test_an_offered_plan_is_walked_by_a_waiting_edge_and_not_sent_again(
        router: str, tmp_path: Path) -> None:  # noqa: F811
    expected = Sensor(Scene(parse_shape(SCENE)), seed=1)
    edge = InprocEdge(router, tmp_path / "edge.journal")
    session = zenoh.open(zenoh_config(mode="client", connect=[router]))
    src = ZenohReadingSource(session, "sim", "po", edge_wait_s=10)
    try:
        src.start()
        tree = PlanTree((_node(0, 11.0, 16.0), _node(1, 18.0, 2.0, 0, 0, ()),
                         _node(2, 3.0, 5.0, 0, 1), _node(3, 4.0, 6.0, 2, 0, ())), 1, 0)
        assert [k for k, _ in src.walk_plan(tree)] == [0, 2, 3]  # the edge left the tree
        # the next plan, made while the mission still works through those readings: its root
        # is the node read last, its children are new to the edge
        tree2 = PlanTree((_node(3, 4.0, 6.0), _node(5, 5.0, 7.0, 0, 0, ()),
                          _node(6, 6.0, 8.0, 0, 1, ())), 2, 3)
        assert src.offer_plan(tree2)
        assert _wait(lambda: edge.driver.reads == 4)  # walked without walk_plan
        sent = src.stats.plans_sent
        ((key, m),) = src.walk_plan(tree2)
        assert src.stats.plans_sent == sent  # the offered version is not sent again
        values = [expected.read(x, y) for x, y in ((11.0, 16.0), (3.0, 5.0), (4.0, 6.0))]
        assert key in (5, 6) and m.value == expected.read(*{5: (5.0, 7.0), 6: (6.0, 8.0)}[key])
        assert values[2] < 0.5 and key == 5  # (4, 6) reads black: class 0 -> key 5
        assert m.extras["edge_plan_version"] == 2
        assert not src.offer_plan(tree2)  # nothing in it is new to the edge any more
        assert all(edge.journal.executions(src.plan_request_id(k)) == 1 for k in (0, 2, 3, key))
        assert edge.driver.reads == 4
    finally:
        src.close()
        session.close()
        edge.close()


def test_only_an_answered_round_trip_seeds_the_estimate_not_a_catch_up_without_replies(
        router: str, tmp_path: Path) -> None:  # noqa: F811
    edge = InprocEdge(router, tmp_path / "edge.journal")
    session = zenoh.open(zenoh_config(mode="client", connect=[router]))
    src = ZenohReadingSource(session, "sim", "rt", edge_wait_s=10)
    try:
        src.start()  # a new mission: the catch-up gets no reply, which proves no round trip
        assert src.stats.catch_ups == 1
        assert src.stats.ping_s is None and src.srtt is None
        assert src.wait_round_trip(0.2) is None  # (no MissionStart sent yet)
        t0 = time.monotonic()
        src.begin_mission()
        rtt = src.wait_round_trip(10.0)  # the edge's status naming the mission answers it
        assert rtt is not None and 0 < rtt <= time.monotonic() - t0
        assert src.stats.ping_s == rtt and src.srtt == rtt
        assert src.stats.round_trips_per_reading() == 0  # the catch-up is not a retry
        src.close()

        # a resumed ground whose edge's status names the mission already times nothing (a
        # status in flight would seem an instant answer) and does not wait
        src = ZenohReadingSource(session, "sim", "rt", edge_wait_s=10)
        src.start()
        assert _wait(lambda: src.last_status is not None and src.last_status.mission == "rt")
        src.begin_mission()
        t0 = time.monotonic()
        assert src.wait_round_trip(10.0) is None and time.monotonic() - t0 < 1.0
        assert src.stats.ping_s is None
    finally:
        src.close()
        session.close()
        edge.close()


def test_readings_of_a_replaced_plan_reach_the_mission_once_before_the_new_walk(
        router: str, tmp_path: Path) -> None:  # noqa: F811
    """The edge walks on while the ground thinks (``tell_after``); a plan that replaces the
    walked one leaves the edge's readings of the old nodes behind: the next walk_plan hands them
    over (in the order taken, each once), then the new plan's own."""
    edge = InprocEdge(router, tmp_path / "edge.journal")
    session = zenoh.open(zenoh_config(mode="client", connect=[router]))
    src = ZenohReadingSource(session, "sim", "po", edge_wait_s=10, nonce=new_request_nonce())
    try:
        src.start()
        tree = PlanTree((_node(0, 11.0, 16.0), _node(1, 18.0, 2.0, 0, 0, ()),
                         _node(2, 3.0, 5.0, 0, 1), _node(3, 4.0, 6.0, 2, 0, ())), 1, 0)
        first = src.walk_plan(tree, tell_after=1)
        assert first[0][0] == 0
        assert _wait(lambda: edge.driver.reads == 3)  # the edge walked on to the leaf
        tree2 = PlanTree((_node(5, 6.0, 8.0, bounds=()),), 2, 1)  # a fresh root replaces it
        second = src.walk_plan(tree2)
        keys = [k for k, _ in first] + [k for k, _ in second]
        assert keys == [0, 2, 3, 5]
        seqs = [m.extras["edge_seq"] for _, m in first + second]
        assert seqs == sorted(seqs)
        assert src.stats.plan_readings == 4 and edge.driver.reads == 4
        assert all(edge.journal.executions(src.plan_request_id(k)) == 1 for k in (0, 2, 3, 5))
        assert src.walk_plan(tree2) == []  # nothing left: told once
    finally:
        src.close()
        session.close()
        edge.close()


def test_a_replaced_plan_s_policy_reading_reaches_the_mission_after_the_readings_before_it(
        router: str, tmp_path: Path) -> None:  # noqa: F811
    """The edge walks plan 1's root and its child A, leaves the tree there and takes a policy
    reading; plan 2 (built when the ground knew the root only) keeps A and hangs N below it.
    The policy reading is handed over only after A, the reading its walk came through (its
    point is where plan 1's walk put it)."""
    # every hypothesis white at the root (11, 16) and at A (12, 17); they split at (3, 5)
    classes = np.array([[1, 1, 1, 1], [1, 1, 1, 1], [1, 1, 0, 0], [0, 0, 0, 0]], dtype=bool)
    policy = Policy((50,), np.array([[3.0, 5.0], [4.0, 26.0]]), classes, 0.5, 1)
    tree1 = PlanTree((_node(0, 11.0, 16.0), _node(1, 12.0, 17.0, 0, 1)), 1, 0, policy=policy)
    edge = InprocEdge(router, tmp_path / "edge.journal")
    session = zenoh.open(zenoh_config(mode="client", connect=[router]))
    src = ZenohReadingSource(session, "sim", "pp", edge_wait_s=10, nonce=new_request_nonce())
    try:
        src.start()
        edge.driver.arm.time_scale = 0.3  # a reading takes about 0.3 s: the ground keeps up
        first = src.walk_plan(tree1, tell_after=1)
        assert _wait(lambda: edge.driver.reads == 3)  # root, A, then the policy's (3, 5)
        tree2 = PlanTree((_node(1, 12.0, 17.0, bounds=(0.5,)), _node(9, 4.0, 6.0, 0, 1, ())),
                         2, 1)
        later = []
        got = dict(first)
        while batch := src.walk_plan(tree2):
            later.append([k for k, _ in batch])
            got.update(batch)
        keys = [k for k, _ in first] + [k for b in later for k in b]
        assert sorted(keys) == [0, 1, 9, 50]  # each reading once
        assert keys.index(1) < keys.index(50)  # A before the policy reading that came through it
        if [k for k, _ in first] == [0]:  # A not told with the root: the policy reading waited
            assert later == [[1, 9], [50]], later
        assert (got[50].extras["target_x"], got[50].extras["target_y"]) == (3.0, 5.0)
        assert src.stats.plan_readings == 4 and edge.driver.reads == 4
        assert all(edge.journal.executions(src.plan_request_id(k)) == 1 for k in (0, 1, 9, 50))
    finally:
        src.close()
        session.close()
        edge.close()


REFERENCE_CODE = """
import argparse, dataclasses, json, sys
from ground.cli.mission import add_mission_arguments, make_config, make_scene
from ground.mission.auto import run_mission
from ground.mission.sources import SceneSource
p = argparse.ArgumentParser()
add_mission_arguments(p)
args = p.parse_args(sys.argv[3:])
scene = make_scene(args)
config = dataclasses.replace(make_config(args, scene), plan_depth=int(sys.argv[1]))
r = run_mission(config, SceneSource(scene, seed=config.seed))
json.dump([[m.point[0], m.point[1], m.value] for m in r.measurements], open(sys.argv[2], "w"))
"""


def test_ii_ground_with_plans_runs_the_mission_of_the_in_process_planned_loop(
        tmp_path: Path) -> None:
    args = ["--scene", SCENE, "--seed", "1", *FAST, "--tolerance", "0.7"]
    ref = tmp_path / "ref.json"
    subprocess.run([PYTHON, "-c", REFERENCE_CODE, "3", str(ref), *args], check=True, env=env(),
                   cwd=tmp_path, capture_output=True, timeout=300)
    from protocol.session import free_port

    endpoint = f"tcp/127.0.0.1:{free_port('127.0.0.1')}"
    journal, log, summary = tmp_path / "e.journal", tmp_path / "m.mcap", tmp_path / "s.json"
    with processes() as procs:
        procs.append(router := Proc("router", router_argv(endpoint)))
        router.wait_for("router ready", 30)
        procs.append(Proc("edge", edge_argv(endpoint, journal)))
        procs.append(ground := Proc("ground", ground_argv(endpoint, extra=[
            "--tolerance", "0.7", "--plan-depth", "3", "--mission-id", "pr", "--log", str(log),
            "--summary", str(summary)])))
        assert ground.wait(300) == 0, ground.tail()
    got = json.loads(summary.read_text())["measurements"]
    want = json.loads(ref.read_text())
    assert len(got) == len(want)
    for m, w in zip(got, want, strict=True):  # the reached point: the edge's kinematics
        assert (m["x"], m["y"], m["value"]) == pytest.approx(tuple(w), abs=1e-9)
    exactly_once(journal, log, "pr", expected=len(want))
