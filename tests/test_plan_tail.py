"""Plan tails: readings fixed in advance below a plan's leaves, which the edge reads instead of
waiting when the next plan is late (``--plan-tail``; :func:`ground.science.plan.tail_points`).

The greedy criterion is checked against a brute-force computation of the class entropies (the
hypotheses grouped by the classes of the readings chosen before, by tuples), the tails' shape
against the protocol's own walking rule, and the mission's use of them in process (never read:
an in-process edge never waits) and across a cut (read, told once, never kept into later
plans)."""

from __future__ import annotations

import dataclasses
from collections import Counter

import numpy as np
import pytest

from ground.mission.config import MissionConfig
from ground.mission.loop import Mission, _read_node, run_mission
from ground.mission.sources import SceneSource
from ground.records import PLAN_MAX_TAIL
from ground.science.inquiry import ScoringSet, predicted_information
from ground.science.models import Data, make_model
from ground.science.plan import TAIL_BOUNDS, TAIL_BRANCH, Choice, Skeleton, grow, tail_points
from protocol.messages import VALUE_RANGE, Plan
from protocol.plans import next_node
from sim.scene import Scene, parse_shape

SCENE = "circle:11,16,4.5"


def _samples(n: int, seed: int) -> tuple[object, np.ndarray, np.ndarray]:
    """A circle model and ``n`` weighted hypotheses near (10, 15, 5) cm."""
    model = make_model("circle")
    rng = np.random.default_rng(seed)
    theta = np.column_stack([rng.normal(10, 1.5, n), rng.normal(15, 1.5, n),
                             np.clip(rng.normal(5, 1.0, n), 1.5, 14)])
    w = rng.random(n) + 0.2
    return model, theta, w / w.sum()


def _entropy(labels: list[tuple], w: np.ndarray) -> float:
    """Entropy (nats) of the weighted distribution of ``labels``."""
    mass: Counter = Counter()
    for lab, wi in zip(labels, w, strict=True):
        mass[lab] += wi
    p = np.array([v for v in mass.values() if v > 0])
    return float(-(p * np.log(p)).sum())


def test_each_tail_point_maximizes_its_gain_computed_by_brute_force() -> None:
    model, theta, w = _samples(300, 1)
    rng = np.random.default_rng(2)
    x, y = rng.uniform(4, 16, 40), rng.uniform(9, 21, 40)
    picks = tail_points(model, theta, w, x, y, length=4)
    assert len(picks) == 4
    mu = model.predict(theta, x, y, None)
    cls = (mu >= 0.5).astype(int)  # levels 1 / 0: the midpoint
    info = predicted_information(model, theta, w, x, y)[1]
    chosen: list[int] = []
    for px, py, gain in picks:
        j = int(np.flatnonzero((x == px) & (y == py))[0])
        # H(c_j | classes of the chosen points), by grouping tuples
        brute = []
        for k in range(len(x)):
            prev = [tuple(cls[i, chosen]) for i in range(len(w))]
            both = [tuple(cls[i, [*chosen, k]]) for i in range(len(w))]
            h_cond = _entropy(both, w) - _entropy(prev, w)
            h0 = _entropy([(c,) for c in cls[:, k]], w)
            brute.append(-np.inf if k in chosen or h0 <= 1e-12 else info[k] * h_cond / h0)
        assert gain == pytest.approx(max(brute), rel=1e-9, abs=1e-12)
        assert brute[j] == pytest.approx(gain, rel=1e-9, abs=1e-12)
        chosen.append(j)


def test_a_tail_holds_more_joint_entropy_than_the_most_informative_points_alone() -> None:
    model, theta, w = _samples(2000, 3)
    rng = np.random.default_rng(4)
    x, y = rng.uniform(3, 17, 200), rng.uniform(8, 22, 200)
    k = 6
    picks = tail_points(model, theta, w, x, y, length=k)
    cls = (model.predict(theta, x, y, None) >= 0.5).astype(int)
    idx = [int(np.flatnonzero((x == px) & (y == py))[0]) for px, py, _ in picks]
    top = list(np.argsort(-predicted_information(model, theta, w, x, y)[1])[:k])
    joint_tail = _entropy([tuple(r) for r in cls[:, idx]], w)
    joint_top = _entropy([tuple(r) for r in cls[:, top]], w)
    assert joint_tail > joint_top + 0.2, (joint_tail, joint_top)
    assert len(set(idx)) == k  # a point once


def test_a_tail_stops_where_no_candidate_is_left_with_a_gain() -> None:
    model, theta, w = _samples(200, 5)
    x, y = np.array([10.0, 10.0]), np.array([15.0, 15.0])  # one point, twice
    assert len(tail_points(model, theta, w, x, y, length=5)) <= 1
    assert tail_points(model, theta, w, x, y, length=0) == []


def _grown(tail: int, tail_nodes: int, depth: int = 3) -> list:
    model, theta, w = _samples(1500, 7)
    rng = np.random.default_rng(8)
    cand = np.column_stack([rng.uniform(4, 16, 60), rng.uniform(9, 21, 60)])
    calls = iter(range(10_000))

    def choose(scoring: ScoringSet, data, n: int) -> Choice:
        i = next(calls) % len(cand)
        return Choice(float(cand[i, 0]), float(cand[i, 1]), None, 0.5)

    data = Data.empty()
    root = Skeleton(None, 10.0, 15.0, -1, 0, None)
    return grow(model, ScoringSet(theta, w, "test"), data, [root], depth=depth, choose=choose,
                tolerances=np.full(3, 0.01), n=0, max_measurements=100, past_stop=True,
                tail=tail, tail_nodes=tail_nodes, tail_candidates=cand)


def test_grow_hangs_a_tail_below_each_leaf_within_the_budget() -> None:
    from ground.science.plan import PlanTree

    plain = PlanTree(tuple(_grown(0, 0)), 1, 0)
    nodes = _grown(4, 10)
    tree = PlanTree(tuple(dataclasses.replace(n, key=k) for k, n in enumerate(nodes)), 1, 0)
    assert tree.depth == plain.depth == 3  # tails do not count as levels
    assert tree.tail_nodes == 10  # 4 + 4 + 2: the budget, the likeliest leaves first
    heads = [i for i, n in enumerate(tree.nodes) if n.bounds == TAIL_BOUNDS
             and not tree.in_tail(i)]
    assert len(heads) == 3
    for i, n in enumerate(tree.nodes):
        if tree.in_tail(i):
            assert n.branch == TAIL_BRANCH and n.bounds == TAIL_BOUNDS
            assert n.reach == tree.nodes[n.parent].reach
    # the protocol accepts it, and the edge's rule walks a tail whatever its readings read
    pn = tree.protocol_nodes(str)
    Plan(mission="m", request_id="m.plan", version=1, nodes=pn)
    head = heads[0]
    path = [0]
    while path[-1] != head:  # the readings that lead to the head
        i = next(j for j in range(len(pn)) if tree.nodes[j].parent == path[-1]
                 and head in tree.subtree(j))
        path.append(i)
    values = {}
    for a, b in zip(path, path[1:], strict=False):
        bounds = tree.nodes[a].bounds
        c = tree.nodes[b].branch
        values[pn[a].request_id] = (bounds[c - 1] + 0.01) if c else (bounds[0] - 0.01)
    walked = []
    rng = np.random.default_rng(9)
    values[pn[head].request_id] = VALUE_RANGE[0]
    while (i := next_node(pn, values)) is not None:
        walked.append(i)
        values[pn[i].request_id] = float(rng.uniform(*VALUE_RANGE))
    assert walked and all(tree.in_tail(i) for i in walked)
    assert len(walked) == len([i for i in range(len(pn)) if tree.in_tail(i)
                               and head in _ancestors(tree, i)])


def _ancestors(tree, i: int) -> list[int]:
    out = []
    while tree.nodes[i].parent >= 0:
        i = tree.nodes[i].parent
        out.append(i)
    return out


def test_plan_tail_is_checked_and_written_only_when_set() -> None:
    for bad in (-1, PLAN_MAX_TAIL + 1, True, 2.0):
        with pytest.raises(ValueError, match="plan_tail"):
            MissionConfig(plan_tail=bad)
    c = MissionConfig(plan_depth=4, plan_tail=8)
    assert c.to_dict()["plan_tail"] == 8
    assert MissionConfig.from_dict(c.to_dict()).plan_tail == 8
    assert "plan_tail" not in MissionConfig().to_dict()


@pytest.mark.slow  # about 8 s (three missions): the full suite runs it
def test_an_in_process_edge_never_reads_a_tail_or_a_policy() -> None:
    """The in-process edge never waits for a plan, so tails and policies (the readings below
    a plan's tree) change no reading."""
    scene = Scene(parse_shape(SCENE))
    base = MissionConfig(tolerance_cm=0.7, n_live=120, seed=3, plan_depth=3)
    a = run_mission(base, SceneSource(scene, seed=3), edge_lag=1)
    for below in ({"plan_tail": 6}, {"plan_policy": 8}):
        b = run_mission(dataclasses.replace(base, **below), SceneSource(scene, seed=3),
                        edge_lag=1)
        assert [(m.x, m.y, m.value) for m in a.measurements] == \
            [(m.x, m.y, m.value) for m in b.measurements], below


def _cut_mission(seed: int, observers: list) -> tuple[Mission, list[int], set[int]]:
    """A planned mission told one reading per step, except once, after 3 readings: the edge
    walks the whole plan, tail included (a cut), and the ground is told those readings one per
    step; the edge ahead setting changes on the way, as the remote ground's does."""
    scene = Scene(parse_shape(SCENE))
    cfg = MissionConfig(tolerance_cm=0.7, n_live=120, seed=seed, plan_depth=2,
                        plan_past_stop=True, plan_tail=6)
    src = SceneSource(scene, seed=seed)
    m = Mission(cfg, observers)
    m.set_edge_ahead(1)
    values: dict[str, float] = {}
    taken: list[int] = []
    cut_done = False
    old_tail_keys: set[int] = set()
    while (tree := m.plan()) is not None:
        for i, node in enumerate(tree.nodes):
            if i and node.key in old_tail_keys:
                raise AssertionError(f"plan {tree.version} kept tail node {node.key}")
        nodes = tree.protocol_nodes(str)
        batch = []
        if len(taken) >= 3 and not cut_done:  # the cut: the whole walk, tail included
            while (i := next_node(nodes, values)) is not None:
                batch.append(_read_node(tree, nodes, i, src, values))
            old_tail_keys = {n.key for j, n in enumerate(tree.nodes) if tree.in_tail(j)}
            assert sum(1 for k, _ in batch if k in old_tail_keys) == 6
            cut_done = True
        else:
            i = next_node(nodes, values)
            assert i is not None
            batch.append(_read_node(tree, nodes, i, src, values))
        taken += [k for k, _ in batch]
        m.set_edge_ahead(len(batch))
        for k in range(len(batch)):
            if k and m.plan() is None:
                break
            m.tell_planned(batch[k:k + 1])
    assert cut_done
    return m, taken, old_tail_keys


def test_a_cut_walks_the_tail_each_reading_is_told_once_and_tails_are_not_kept() -> None:
    """The edge walks a plan, tail included, as in a cut; the mission is told each reading once,
    and the next plans hold no node of an old tail except, possibly, as their root."""
    m, taken, _ = _cut_mission(2, [])
    r = m.result
    assert r is not None
    keys = [ms.extras["plan_node"] for ms in r.measurements]
    assert len(keys) == len(set(keys)) and set(keys) <= set(taken)
    assert r.stop_reason == "converged"


def test_the_log_of_a_mission_whose_settings_changed_replays_to_the_same_mission(
        tmp_path) -> None:
    """The plans record the depth and edge-ahead settings they were grown with; ``ii replay``
    grows its own so (without them this mission's plans after the cut diverge)."""
    from ground.logs.missionlog import MissionLogWriter
    from ground.logs.reader import load_mission
    from ground.logs.replay import plan_settings, replay

    log = tmp_path / "m.mcap"
    with MissionLogWriter(log, fsync=False) as w:
        m, _, _ = _cut_mission(2, [w])
    steps = load_mission(log).steps
    assert len(set(plan_settings(steps).values())) > 1  # the settings did change
    report = replay(log)
    assert not report.decision_divergences and not report.number_divergences, (
        report.decision_divergences[:5], report.number_divergences[:5])
    assert not report.result_divergences


@pytest.mark.slow  # about 11 s (a self-calibrating mission): the full suite runs it
def test_a_self_calibrating_mission_s_tails_read_the_field_never_a_patch() -> None:
    """Under ``--calibrate`` the step's candidates include the calibration patches; a tail's
    points are field points (a patch's reading is not one)."""
    import argparse

    from ground.cli.mission import add_mission_arguments, make_config, make_scene

    p = argparse.ArgumentParser()
    add_mission_arguments(p)
    args = p.parse_args(["--scene", SCENE, "--calibrate", "--seed", "4", "--n-live", "120",
                         "--tolerance", "0.7", "--max-measurements", "12"])
    scene = make_scene(args)
    cfg = dataclasses.replace(make_config(args, scene), plan_depth=2, plan_tail=4,
                              plan_past_stop=True)
    assert cfg.patches
    m = Mission(cfg)
    src = SceneSource(scene, seed=4)
    values: dict[str, float] = {}
    tails = 0
    while (tree := m.plan()) is not None:
        for i, node in enumerate(tree.nodes):
            if tree.in_tail(i):
                tails += 1
                assert node.known_f is None and m._model.field.contains(node.x, node.y)
        nodes = tree.protocol_nodes(str)
        i = next_node(nodes, values)
        m.tell_planned([_read_node(tree, nodes, i, src, values)])
    assert tails > 0
