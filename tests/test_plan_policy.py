"""Plan policies: below a plan's tree, the edge chooses its own readings from hypotheses the
ground sent with the plan (``--plan-policy``; :class:`protocol.messages.PlanPolicy`,
:func:`protocol.plans.expand`, :class:`ground.science.plan.Policy`).

The edge's rule is checked against a brute-force numpy computation of the greedy split; the
message against strict decoding; the mission's policies against the protocol's walk (in process
as in a cut: every reading told once, where the rule put it, and the log replays to the same
mission); and the real executor walking a policy and journaling why (its restart:
``tests/test_edge_plans.py``; the runtime's hand-over: ``tests/test_plan_runtime.py``)."""

from __future__ import annotations

import base64
import dataclasses
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
from test_edge_executor import SCENE as EDGE_SCENE
from test_edge_executor import Outbox

from edge.executor import Executor
from edge.journal import Journal, read_records
from edge.sim_driver import SimDriver
from ground.mission.config import MissionConfig
from ground.mission.loop import Mission
from ground.mission.sources import Measurement, SceneSource
from ground.records import (
    PLAN_KEEP,
    PLAN_MAX_POLICY,
    PLAN_POLICY,
    PLAN_POLICY_POINTS,
    PLAN_POLICY_SAMPLES,
)
from ground.science.inquiry import predicted_information
from ground.science.sensor import Inferred, SensorModel
from protocol.errors import FieldError, OversizeError, ProtocolError
from protocol.messages import (
    MAX_MESSAGE_BYTES,
    MAX_POLICY_COLUMNS,
    Plan,
    PlanNode,
    PlanPolicy,
    Reading,
    Rejection,
    decode,
    encode,
)
from protocol.plans import CHAIN_BOUNDS, CHAIN_BRANCH, expand, next_node, walk
from sim.scene import Scene, parse_shape

SCENE = "circle:11,16,4.5"


def _classes(bits: np.ndarray) -> str:
    """``PlanPolicy.classes`` of a (columns, samples) bool array."""
    return base64.b64encode(np.packbits(bits, axis=1, bitorder="little").tobytes()).decode()


def _policy(bits: np.ndarray, points: list[tuple[float, float]], ids: list[str], *,
            min_alive: int = 1) -> PlanPolicy:
    return PlanPolicy(ids=tuple(ids), points=tuple(v for p in points for v in p),
                      samples=bits.shape[1], classes=_classes(bits), bound=0.5,
                      min_alive=min_alive)


def _reference_picks(bits: np.ndarray, n_tree: int, path_classes: list[tuple[int, int]],
                     policy_values: list[float], n_ids: int, min_alive: int) -> list[int]:
    """The greedy rule written out in numpy: the candidates (by index) a policy walk picks,
    given the tree path's (column, class) and the values its policy readings read (in
    order)."""
    alive = np.ones(bits.shape[1], dtype=bool)
    used = set()
    for col, c in path_classes:
        alive &= bits[col] == bool(c)
        used.add(col)
    picks: list[int] = []
    for k in range(n_ids):
        n = int(alive.sum())
        if n < min_alive:
            break
        n1 = bits[:, alive].sum(axis=1)
        split = np.minimum(n1, n - n1).astype(float)
        split[:n_tree] = -1
        split[sorted(used)] = -1
        j = int(np.argmax(split))
        if split[j] <= 0:
            break
        picks.append(j - n_tree)
        used.add(j)
        if k >= len(policy_values):
            break
        alive &= bits[j] == (policy_values[k] >= 0.5)
    return picks


def test_the_policy_walk_is_the_greedy_split_of_the_hypotheses_agreeing_with_it() -> None:
    """Over many random policies and walks, ``expand`` picks what the numpy rule picks: the
    candidate splitting the hypotheses that agree with every reading most evenly."""
    rng = np.random.default_rng(5)
    checked = 0
    for case in range(200):
        s = int(rng.integers(3, 300))
        n_tree = int(rng.integers(1, 4))
        c = int(rng.integers(2, 40))
        bits = rng.random((n_tree + c, s)) < rng.uniform(0.1, 0.9)
        points = [(float(i), float(case)) for i in range(c)]
        n_ids = int(rng.integers(1, 12))
        min_alive = int(rng.integers(1, 4))
        ids = [f"q{k}" for k in range(n_ids)]
        # the tree: a chain whose nodes each lead on for one class
        nodes = [PlanNode(request_id="t0", x=50.0, y=0.0, bounds=(0.5,))]
        tree_classes = [int(rng.integers(0, 2)) for _ in range(n_tree)]
        for i in range(1, n_tree):
            nodes.append(PlanNode(request_id=f"t{i}", x=50.0 + i, y=0.0, parent=i - 1,
                                  branch=tree_classes[i - 1], bounds=(0.5,)))
        plan = Plan(mission="m", request_id="m.plan1", version=1, nodes=tuple(nodes),
                    policy=(_policy(bits, points, ids, min_alive=min_alive),))
        values = {f"t{i}": float(tree_classes[i]) for i in range(n_tree)}
        taken: list[float] = []
        while True:  # the walk, one reading after another, as the edge takes them
            exp = expand(plan, values)
            i = next_node(exp, values)
            if i is None:
                break
            assert i >= n_tree and exp[i].bounds == CHAIN_BOUNDS
            v = float(rng.integers(0, 2)) + float(rng.normal(0, 0.1))
            values[exp[i].request_id] = v
            taken.append(v)
        exp = expand(plan, values)
        got = [int(round(nd.x)) for nd in exp[n_tree:]]
        want = _reference_picks(bits, n_tree, list(enumerate(tree_classes)), taken, n_ids,
                                min_alive)
        assert got == want, case
        assert len(taken) == len(got)
        # each policy node hangs below the previous (the first below the tree's leaf)
        for k, nd in enumerate(exp[n_tree:]):
            assert nd.request_id == ids[k]
            assert nd.parent == (n_tree - 1 if k == 0 else n_tree + k - 1)
            assert nd.branch == (tree_classes[-1] if k == 0 else CHAIN_BRANCH)
        assert walk(exp, values)[-1] == len(exp) - 1
        checked += len(got)
    assert checked > 300


def test_a_policy_starts_only_where_the_walk_leaves_the_tree_and_ends_with_too_few_alive(
        ) -> None:
    # 4 hypotheses; columns 0-1 are the tree's nodes, columns 2-4 the candidates
    bits = np.array([[1, 1, 1, 0],    # root: hypothesis 3 predicts black there
                     [0, 0, 0, 0],    # the tree's child
                     [1, 0, 0, 1],    # candidate a
                     [1, 1, 0, 0],    # candidate b
                     [0, 0, 0, 0]], dtype=bool)  # candidate c splits none
    child = PlanNode(request_id="t1", x=9.0, y=9.0, parent=0, branch=0)
    root = PlanNode(request_id="t0", x=8.0, y=8.0, bounds=(0.5,))
    pol = _policy(bits, [(1.0, 1.0), (2.0, 2.0), (3.0, 3.0)], ["p0", "p1", "p2"], min_alive=2)
    plan = Plan(mission="m", request_id="m.plan1", version=1, nodes=(root, child), policy=(pol,))
    assert expand(plan, {}) == plan.nodes  # the tree's root comes first
    assert expand(plan, {"t0": 0.1}) == plan.nodes  # black: the tree's child is next
    # white at the root: the tree has no child there, so the policy goes on
    exp = expand(plan, {"t0": 0.9})
    assert [(n.request_id, n.x) for n in exp[2:]] == [("p0", 1.0)]  # a and b split 1 of 3
    assert exp[2].parent == 0 and exp[2].branch == 1
    exp = expand(plan, {"t0": 0.9, "p0": 0.1})  # black at a: hypotheses 1 and 2 left
    assert [(n.request_id, n.x) for n in exp[2:]] == [("p0", 1.0), ("p1", 2.0)]
    exp = expand(plan, {"t0": 0.9, "p0": 0.1, "p1": 0.1})  # one left: below min_alive
    assert len(exp) == 4 and next_node(exp, {"t0": 0.9, "p0": 0.1, "p1": 0.1}) is None


def _plan_with(bits_cols: int, n_samples: int, **policy_kw) -> dict:
    bits = np.zeros((bits_cols, n_samples), dtype=bool)
    pol = dict(ids=["p0"], points=[1.0, 2.0] * (bits_cols - 1), samples=n_samples,
               classes=_classes(bits), bound=0.5, min_alive=1)
    pol.update(policy_kw)
    return {"v": 1, "kind": "plan", "mission": "m", "seq": 0, "sender": "", "time": 0.0,
            "request_id": "m.plan1", "version": 1, "motion": "home",
            "nodes": [{"request_id": "t0", "x": 1.0, "y": 1.0, "parent": -1, "branch": 0,
                       "bounds": []}], "policy": [pol]}


@pytest.mark.parametrize(("change", "error", "text"), [
    ({"points": [1.0, 2.0, 3.0]}, FieldError, "not x, y pairs"),
    ({"ids": ["p0", "p0"]}, FieldError, "appears more than once"),
    ({"ids": ["t0"]}, FieldError, "also a node's or the plan's"),
    ({"ids": ["m.plan1"]}, FieldError, "also a node's or the plan's"),
    ({"min_alive": 9}, FieldError, "above the 8 samples"),
    ({"classes": "AAAAAAAA"}, FieldError, "8 base64 characters, not the 4 of 3 columns"),
    ({"classes": "AA=="}, FieldError, "1 bytes, not 3"),
    ({"classes": "AA*="}, FieldError, "outside"),
    ({"samples": 0}, FieldError, "outside"),
    ({"bound": float("nan")}, ProtocolError, "not finite"),
    ({"ids": []}, FieldError, "at least 1"),
    ({"ids": [f"p{k}" for k in range(65)]}, OversizeError, "exceed the limit 64"),
])
def test_a_malformed_policy_is_refused_naming_what_is_wrong(change, error, text) -> None:
    wire = _plan_with(3, 8, **change)
    with pytest.raises(error, match=text):
        decode(msgpack.packb(wire, use_bin_type=True))


def test_a_policy_of_too_many_columns_is_refused_and_a_plan_from_before_policies_decodes(
        ) -> None:
    with pytest.raises(OversizeError, match=f"columns exceed {MAX_POLICY_COLUMNS}"):
        decode(msgpack.packb(_plan_with(MAX_POLICY_COLUMNS + 1, 8), use_bin_type=True))
    wire = _plan_with(3, 8)
    del wire["policy"]  # a ground that predates policies
    plan = decode(msgpack.packb(wire, use_bin_type=True))
    assert isinstance(plan, Plan) and plan.policy == ()
    good = decode(msgpack.packb(_plan_with(3, 8), use_bin_type=True))
    assert decode(encode(good)) == good


def test_the_advised_policy_fits_in_one_message() -> None:
    cols = MAX_POLICY_COLUMNS
    bits = np.random.default_rng(0).random((cols, PLAN_POLICY_SAMPLES)) < 0.5
    nodes = tuple(PlanNode(request_id=f"t{i}", x=1.0, y=1.0, parent=i - 1 if i else -1,
                           branch=1 if i else 0, bounds=(0.5,)) for i in range(63))
    pol = _policy(bits, [(1.5, 2.5)] * (cols - 63), [f"p{k}" for k in range(PLAN_MAX_POLICY)])
    data = encode(Plan(mission="m", request_id="m.plan1", version=1, nodes=nodes,
                       policy=(pol,)))
    assert len(data) <= MAX_MESSAGE_BYTES
    assert PLAN_POLICY_POINTS + 63 <= MAX_POLICY_COLUMNS


def test_plan_policy_is_checked_and_written_only_when_set() -> None:
    for bad in (-1, PLAN_MAX_POLICY + 1, True, 2.0):
        with pytest.raises(ValueError, match="plan_policy"):
            MissionConfig(plan_policy=bad)
    with pytest.raises(ValueError, match="plan_policy and plan_tail"):
        MissionConfig(plan_depth=3, plan_policy=4, plan_tail=4)
    sensor = dataclasses.replace(SensorModel.from_levels(MissionConfig().levels),
                                 psf_fwhm=Inferred(0.0, 3.0))
    with pytest.raises(ValueError, match="point sensor with known levels"):
        MissionConfig(plan_depth=3, plan_policy=4, sensor=sensor)
    c = MissionConfig(plan_depth=4, plan_policy=12)
    assert c.to_dict()["plan_policy"] == 12
    assert MissionConfig.from_dict(c.to_dict()).plan_policy == 12
    assert "plan_policy" not in MissionConfig().to_dict()


def _walk(m: Mission, src: SceneSource, limit: int | None = None
          ) -> list[tuple[int, Measurement]]:
    """The readings of the current plan's walk, tree and policy, as the edge takes them (the
    protocol's rule), up to ``limit`` of them (None: to its end), none told."""
    tree = m.plan()
    assert tree is not None
    plan = Plan(mission="m", request_id=f"m.plan{tree.version}", version=tree.version,
                nodes=tree.protocol_nodes(str), policy=tree.protocol_policy(str))
    values = {str(k): v for k, v in m._node_values.items()}
    batch: list[tuple[int, Measurement]] = []
    while ((limit is None or len(batch) < limit)
           and (i := next_node(exp := expand(plan, values), values)) is not None):
        meas = src.measure(exp[i].x, exp[i].y)
        values[exp[i].request_id] = meas.value
        batch.append((int(exp[i].request_id), meas))
    return batch


def _outage_mission(seed: int, observers: list, *, tolerance: float = 0.7
                    ) -> tuple[Mission, list[int]]:
    """A mission whose edge walks every plan to its end, tree and policy, before the ground
    hears of a reading (the outage at every step), by the protocol's own rule."""
    scene = Scene(parse_shape(SCENE))
    cfg = MissionConfig(tolerance_cm=tolerance, n_live=120, seed=seed, plan_depth=2,
                        plan_past_stop=True, plan_policy=10)
    src = SceneSource(scene, seed=seed)
    m = Mission(cfg, observers)
    policy_reads: list[int] = []
    while (tree := m.plan()) is not None:
        assert tree.policy is not None
        # the policy's columns: the tree's nodes, then field candidates only
        assert tree.policy.classes.shape == (len(tree.nodes) + len(tree.policy.points),
                                             PLAN_POLICY_SAMPLES)
        assert np.all(m.config.field.contains(tree.policy.points[:, 0],
                                              tree.policy.points[:, 1]))
        n1 = tree.policy.classes[len(tree.nodes):].sum(axis=1)
        assert np.all((n1 > 0) & (n1 < PLAN_POLICY_SAMPLES))  # each splits the hypotheses
        batch = _walk(m, src)
        policy_reads += [k for k, _ in batch if k in tree.policy.keys]
        m.set_edge_ahead(len(batch))
        m.tell_planned(batch)
    return m, policy_reads


def test_a_policy_reading_the_walk_does_not_reach_is_refused() -> None:
    scene = Scene(parse_shape(SCENE))
    cfg = MissionConfig(tolerance_cm=0.7, n_live=120, seed=4, plan_depth=2, plan_policy=6)
    m = Mission(cfg)
    tree = m.plan()
    assert tree is not None and tree.policy is not None
    src = SceneSource(scene, seed=4)
    second = tree.policy.keys[1]  # the policy's second reading, before its first
    with pytest.raises(RuntimeError, match="does not reach it"):
        m.tell_planned([(second, src.measure(5.0, 5.0))])
    with pytest.raises(RuntimeError, match="no plan issued"):
        m.tell_planned([(10**6, Measurement(value=0.0, x=1.0, y=1.0))])


def test_after_a_catch_up_the_plan_sent_keeps_no_spent_node_of_a_plan_never_sent() -> None:
    """A cut's readings told one step at a time, as the remote ground does, its steps' plans
    withheld (no policy, not sent): the plan it then sends starts where the full posterior
    values a reading, even with the edge 3 ahead.  Before the fix it started at a withheld
    plan's node the edge never got, worth 0.33 of the step's best candidate's expected
    information by then in this mission, and the edge read it."""
    cfg = MissionConfig(seed=1, tolerance_cm=0.25, n_live=400, plan_depth=4,
                        plan_past_stop=True, plan_policy=PLAN_POLICY)
    src = SceneSource(Scene(parse_shape(SCENE)), seed=1)
    m = Mission(cfg)
    m.set_edge_ahead(3)
    while m.n < 8:
        m.tell_planned(_walk(m, src, 1))
    batch = _walk(m, src, 8)  # the edge reads on through the cut, policy included
    assert len(batch) == 8
    withheld = []
    for k, item in enumerate(batch):
        if k:
            m.set_plan_policy(False)
            tree = m.plan()
            assert tree is not None and tree.policy is None and not tree.sent
            withheld.append(tree)
        m.tell_planned([item])
    m.set_plan_policy(True)
    after = m.plan()
    assert after is not None and after.sent and after.policy is not None
    step = m.step
    assert step is not None
    best = float(np.max(step.information))
    post = m.posterior()
    root = after.nodes[0]
    info = predicted_information(m._model, post.theta, post.weights, np.array([root.x]),
                                 np.array([root.y]))[1][0]
    assert info >= PLAN_KEEP * best, (info / best, root.key in {
        nd.key for t in withheld for nd in t.nodes})


@pytest.mark.slow  # about 27 s: the full suite runs it
def test_through_cuts_the_edge_walks_the_policy_each_reading_told_once_and_the_log_replays(
        tmp_path) -> None:
    """Every plan walked to its end, policy included, before the ground hears of a reading:
    the mission converges, each reading is told once, at the point the rule chose, and the
    log replays to the same mission."""
    from ground.logs.missionlog import MissionLogWriter
    from ground.logs.reader import load_mission
    from ground.logs.replay import replay

    log = tmp_path / "m.mcap"
    with MissionLogWriter(log, fsync=False) as w:
        m, policy_reads = _outage_mission(3, [w])
    r = m.result
    assert r is not None and r.stop_reason == "converged"
    assert len(policy_reads) >= 3
    keys = [ms.extras["plan_node"] for ms in r.measurements]
    assert len(keys) == len(set(keys)) and set(policy_reads) <= set(keys)
    for ms in r.measurements:  # a policy reading is recorded at the point the rule chose
        assert (ms.requested_x, ms.requested_y) == (ms.x, ms.y)
    steps = load_mission(log).steps
    logged = [s["plan"]["policy"] for s in steps if s.get("plan")]
    assert logged and all(p["samples"] == PLAN_POLICY_SAMPLES and p["keys"] for p in logged)
    report = replay(log)
    assert not report.decision_divergences and not report.number_divergences, (
        report.decision_divergences[:5], report.number_divergences[:5])
    assert not report.result_divergences


# ---------------------------------------------------------------------------- the executor

INSIDE = (12.0, 17.0)  # white in the executor tests' scene
OUTSIDE = [(3.0, 5.0), (4.0, 6.0), (5.0, 7.0), (6.0, 8.0), (3.0, 25.0), (4.0, 26.0),
           (17.0, 26.0), (17.0, 5.0)]  # black


def _make(tmp_path: Path, *, time_scale: float = 0.0):
    out = Outbox()
    journal = Journal(tmp_path / "j")
    driver = SimDriver(EDGE_SCENE, seed=1, time_scale=time_scale)
    ex = Executor(driver, journal, publish=out)
    ex.start()
    return ex, driver, journal, out


def _readings(out: Outbox) -> list[Reading]:
    return [r for r in out.of(Reading) if not r.replay]


def _edge_plan(samples: int, seed: int, *, min_alive: int = 1) -> Plan:
    """A root inside the circle (white: the tree ends there) and a policy over the black
    points, whose hypotheses disagree at random."""
    bits = np.random.default_rng(seed).random((1 + len(OUTSIDE), samples)) < 0.5
    bits[0] = True  # every hypothesis predicts the root white
    root = PlanNode(request_id="t0", x=INSIDE[0], y=INSIDE[1], bounds=(0.5,))
    pol = _policy(bits, OUTSIDE, [f"p{k}" for k in range(len(OUTSIDE))], min_alive=min_alive)
    return Plan(mission="m", request_id="m.plan1", version=1, nodes=(root,), policy=(pol,))


def _expected_walk(plan: Plan) -> list[PlanNode]:
    """The nodes the edge walks when every policy point reads black."""
    values = {"t0": 1.0}
    while (i := next_node(exp := expand(plan, values), values)) is not None:
        values[exp[i].request_id] = 0.0
    return list(expand(plan, values))


def test_the_executor_walks_the_policy_below_the_tree_and_journals_why(tmp_path: Path) -> None:
    plan = _edge_plan(64, 1)
    want = _expected_walk(plan)
    assert len(want) >= 4
    ex, drv, j, out = _make(tmp_path)
    ex.handle("measure", encode(plan))
    out.wait(lambda: len(_readings(out)) == len(want))
    assert ex.wait_idle()
    time.sleep(0.2)
    got = _readings(out)
    assert [r.request_id for r in got] == [n.request_id for n in want]
    assert [(r.target_x, r.target_y) for r in got] == [(n.x, n.y) for n in want]
    assert drv.reads == len(want) and not out.of(Rejection)
    why = {r["rid"]: r for r in read_records(j.path) if r["t"] == "accepted"}
    for k, node in enumerate(want[1:], start=1):
        rec = why[node.request_id]
        assert (rec["node"], rec["parent"], rec["branch"]) == (k, k - 1, 1)
    ex.stop()
