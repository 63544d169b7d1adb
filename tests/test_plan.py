"""Contingent plans on the ground (issue 13): the planner (ground.science.plan), the mission's
plan API (Mission.plan / tell_planned) and the in-process edge emulator (run_planned)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from scipy.special import ndtr
from test_missionlog import _pb_fields

from ground.mission.config import MissionConfig
from ground.mission.loop import Mission, StepRecorder, run_mission, run_planned
from ground.mission.sources import SceneSource, simulated_scene
from ground.science.inquiry import ScoringSet
from ground.science.models import Data, make_model
from ground.science.plan import (
    Choice,
    PlanTree,
    Skeleton,
    choose_depth,
    class_probabilities,
    grow,
    predictive_bounds,
    reading_classes,
)
from protocol.messages import Plan
from protocol.plans import next_node

SCENE = simulated_scene("circle", (11.0, 16.0, 4.5))
# small and quick: few live points, no confirming run, a loose tolerance (about 10 readings)
CFG = MissionConfig(seed=4, n_live=80, confirm_n_live=0, tolerance_cm=0.8,
                    compare_models=("circle",))


def test_class_probabilities_are_the_gaussian_mass_between_the_bounds() -> None:
    mu = np.array([0.0, 1.0, 0.4])
    p = class_probabilities(mu, 0.1, (0.3, 0.7))
    np.testing.assert_allclose(p.sum(axis=1), 1.0)
    np.testing.assert_allclose(p[:, 0], ndtr((0.3 - mu) / 0.1))
    np.testing.assert_allclose(p[:, 2], 1.0 - ndtr((0.7 - mu) / 0.1))


def test_predictive_bounds_split_the_mixture_into_equally_probable_classes() -> None:
    rng = np.random.default_rng(1)
    mu = rng.uniform(0.0, 1.0, 500)
    w = rng.random(500)
    b = predictive_bounds(mu, 0.05, w, classes=3)
    p = (w / w.sum()) @ class_probabilities(mu, 0.05, b)
    np.testing.assert_allclose(p, 1 / 3, atol=1e-6)


def test_reweighting_on_a_class_is_the_posterior_given_that_event() -> None:
    """Prior samples reweighted by P(class | theta) against samples selected by simulating the
    reading and keeping those that fell in the class (the event's exact posterior), over 20
    seeds: z-scores of the mean within the Monte Carlo error."""
    model = make_model("circle")
    x, y = 10.0, 15.0
    z = []
    for seed in range(20):
        rng = np.random.default_rng(seed)
        theta = model.sample_prior(20_000, rng)
        w = np.full(len(theta), 1 / len(theta))
        bounds, p = reading_classes(model, theta, w, x, y)
        assert bounds == (0.5,)
        w1 = w * p[:, 1]
        w1 /= w1.sum()
        mean_rw = w1 @ theta
        # the event simulated on fresh prior samples
        t2 = model.sample_prior(20_000, rng)
        v = model.predict(t2, np.array([x]), np.array([y]))[:, 0] + 0.1 * rng.standard_normal(
            len(t2))
        sel = t2[v >= bounds[0]]
        sd = sel.std(axis=0) * np.sqrt(1 / len(sel) + np.sum(w1**2))
        z.append((sel.mean(axis=0) - mean_rw) / sd)
    z = np.array(z)
    assert abs(z.mean()) < 0.6
    assert 0.5 < z.std() < 1.6


def _posterior(model, n_samples=4000, seed=0):
    rng = np.random.default_rng(seed)
    theta = model.sample_prior(n_samples, rng)
    return ScoringSet(theta, np.full(n_samples, 1 / n_samples), "resampled")


def _grid_chooser(points):
    """A criterion over a fixed list of points: the one whose white probability is nearest 1/2."""
    model = make_model("circle")

    def choose(scoring, data, n):
        ins = model.inside(scoring.theta, points[:, 0], points[:, 1])
        w = scoring.weights @ ins
        k = int(np.argmin(abs(w - 0.5)))
        return Choice(float(points[k, 0]), float(points[k, 1]), None, float(1 - abs(w[k] - .5)))

    return choose


def test_a_plan_of_depth_d_is_a_valid_protocol_tree_with_a_child_per_class() -> None:
    model = make_model("circle")
    sc = _posterior(model)
    pts = np.array([(x, y) for x in range(1, 20, 3) for y in range(1, 30, 3)], float)
    nodes = grow(model, sc, Data.empty(), [Skeleton(None, 10.0, 15.0, -1, 0, None)], depth=4,
                 choose=_grid_chooser(pts), tolerances=np.full(3, 0.25), n=0,
                 max_measurements=200)
    assert len(nodes) == 15  # 1 + 2 + 4 + 8: nothing is near the stop yet
    assert max(n.depth for n in nodes) == 3
    numbered = [dataclasses.replace(n, key=i) for i, n in enumerate(nodes)]
    tree = PlanTree(tuple(numbered), 1, 0)
    plan = Plan(request_id="p1", version=1, nodes=tree.protocol_nodes(lambda k: f"n{k}"))
    # every path of readings walks to a leaf and then leaves the tree
    for cls in range(8):
        values: dict[str, float] = {}
        for level in range(4):
            i = next_node(plan, values)
            assert i is not None and nodes[i].depth == level
            values[plan.nodes[i].request_id] = 1.0 if (cls >> level) & 1 else 0.0
        assert next_node(plan, values) is None
    # children reach probabilities add up to their parent's
    for i, n in enumerate(nodes):
        kids = [c for c in nodes if c.parent == i]
        if kids:
            assert sum(k.reach for k in kids) == pytest.approx(n.reach, rel=1e-9)


def test_a_branch_whose_reweighted_posterior_meets_the_stop_gets_no_child() -> None:
    model = make_model("circle")
    sc = _posterior(model)
    pts = np.array([(10.0, 15.0), (5.0, 5.0)])
    nodes = grow(model, sc, Data.empty(), [Skeleton(None, 10.0, 15.0, -1, 0, None)], depth=4,
                 choose=_grid_chooser(pts), tolerances=np.full(3, 100.0), n=0,
                 max_measurements=200)
    assert len(nodes) == 1
    # and at the reading cap: one reading left, so the root is the last
    nodes = grow(model, sc, Data.empty(), [Skeleton(None, 10.0, 15.0, -1, 0, None)], depth=4,
                 choose=_grid_chooser(pts), tolerances=np.full(3, 0.25), n=199,
                 max_measurements=200)
    assert len(nodes) == 1


def test_a_plan_past_the_stop_goes_on_where_the_reweighted_posterior_meets_it() -> None:
    """With ``past_stop`` the branches that the stopping rule would end go on (the edge walks on
    while the ground confirms the stop); only the reading cap ends them."""
    model = make_model("circle")
    sc = _posterior(model)
    pts = np.array([(x, y) for x in range(1, 20, 3) for y in range(1, 30, 3)], float)
    root = [Skeleton(None, 10.0, 15.0, -1, 0, None)]
    kw = dict(depth=3, choose=_grid_chooser(pts), tolerances=np.full(3, 100.0), n=0)
    assert len(grow(model, sc, Data.empty(), root, max_measurements=200, **kw)) == 1
    assert len(grow(model, sc, Data.empty(), root, max_measurements=200, past_stop=True,
                    **kw)) == 7
    assert len(grow(model, sc, Data.empty(), root, max_measurements=2, past_stop=True,
                    **kw)) == 3  # the root and its children: the second reading is the last


def test_a_plan_with_a_node_budget_is_grown_best_first_along_the_likely_paths() -> None:
    """``max_nodes``: the tree holds at most that many nodes, parents before children, and every
    node expanded was at least as probable as every open node left unexpanded (best first), so
    a deep plan goes deeper than the full tree of the same size along its likely branches."""
    model = make_model("circle")
    sc = _posterior(model)
    pts = np.array([(x, y) for x in range(1, 20, 3) for y in range(1, 30, 3)], float)
    nodes = grow(model, sc, Data.empty(), [Skeleton(None, 3.0, 3.0, -1, 0, None)], depth=12,
                 choose=_grid_chooser(pts), tolerances=np.full(3, 0.25), n=0,
                 max_measurements=200, max_nodes=15)
    assert len(nodes) == 15
    assert all(n.parent < i for i, n in enumerate(nodes))
    parents = {n.parent for n in nodes}
    expanded = [n.reach for i, n in enumerate(nodes) if i in parents]
    leaves = [n.reach for i, n in enumerate(nodes) if i not in parents]
    assert min(expanded) >= max(leaves) * (1 - 1e-12) or max(n.depth for n in nodes) == 11
    assert max(n.depth for n in nodes) > 3  # a full tree of 15 nodes is 4 levels deep
    with pytest.raises(ValueError, match="max_nodes"):
        grow(model, sc, Data.empty(), [Skeleton(None, 3.0, 3.0, -1, 0, None)], depth=3,
             choose=_grid_chooser(pts), tolerances=np.full(3, 0.25), n=0,
             max_measurements=200, max_nodes=0)


def test_a_kept_subtree_keeps_its_points_keys_and_bounds_and_gains_a_level() -> None:
    model = make_model("circle")
    sc = _posterior(model)
    pts = np.array([(x, y) for x in range(1, 20, 3) for y in range(1, 30, 3)], float)
    kept = [Skeleton(7, 10.0, 15.0, -1, 0, (0.5,)), Skeleton(8, 4.0, 4.0, 0, 1, (0.5,))]
    nodes = grow(model, sc, Data.empty(), kept, depth=3, choose=_grid_chooser(pts),
                 tolerances=np.full(3, 0.25), n=0, max_measurements=200)
    assert (nodes[0].key, nodes[0].x, nodes[0].y) == (7, 10.0, 15.0)
    kid = [n for n in nodes if n.parent == 0 and n.branch == 1]
    assert len(kid) == 1 and (kid[0].key, kid[0].x, kid[0].y) == (8, 4.0, 4.0)
    assert len(nodes) == 7 and sum(n.key is None for n in nodes) == 5


def test_choose_depth_covers_the_round_trip_and_the_compute_with_readings() -> None:
    assert choose_depth(rtt_s=0.0, move_s=1.0, compute_s=0.0, max_depth=6) == 1
    assert choose_depth(rtt_s=2.0, move_s=1.0, compute_s=0.5, max_depth=6) == 4
    assert choose_depth(rtt_s=10.0, move_s=1.0, compute_s=0.5, max_depth=6) == 6
    with pytest.raises(ValueError, match="rtt_s"):
        choose_depth(rtt_s=-1.0, move_s=1.0, compute_s=0.0, max_depth=6)


def test_depth_one_plans_change_no_decision() -> None:
    """Walking the 1-deep plans (the root alone) gives the same readings and result as the
    ask/tell loop."""
    cfg = dataclasses.replace(CFG, max_measurements=5)
    a = run_mission(cfg, SceneSource(SCENE, seed=4))
    m = Mission(cfg)
    b = run_planned(m, SceneSource(SCENE, seed=4))
    assert [(r.x, r.y, r.value) for r in a.measurements] == [
        (r.x, r.y, r.value) for r in b.measurements]
    assert a.estimate == b.estimate and a.models == b.models


@pytest.mark.slow
def test_a_planned_mission_reads_each_node_once_and_replays_from_its_readings() -> None:
    cfg = dataclasses.replace(CFG, plan_depth=3)
    rec = StepRecorder()
    res = run_mission(cfg, SceneSource(SCENE, seed=4), [rec])
    assert res.converged
    keys = [m.extras["plan_node"] for m in res.measurements]
    assert len(keys) == len(set(keys))
    planned = [s for s in rec.steps if s.plan is not None]
    assert planned and all(s.plan.depth <= 3 for s in planned)
    assert any(s.plan.depth == 3 for s in planned)
    assert len(rec.steps) < res.n_measurements  # several readings per ground update
    # every reading's point is its node's point, in the plan of the version it names
    trees = {s.plan.version: s.plan for s in planned}
    for m in res.measurements:
        node = next(n for n in trees[m.extras["plan_version"]].nodes
                    if n.key == m.extras["plan_node"])
        assert (m.requested_x, m.requested_y) == (node.x, node.y)
    # resumed from its readings, the mission makes the same plans and result
    rec2 = StepRecorder()
    again = run_mission(cfg, None, [rec2], prior_readings=res.measurements)
    assert again.resume_divergences == []
    assert again.estimate == res.estimate
    assert [s.plan.version for s in rec2.steps if s.plan] == [s.plan.version for s in planned]


def test_tell_planned_refuses_an_unknown_node_and_a_node_read_twice() -> None:
    m = Mission(dataclasses.replace(CFG, plan_depth=2))
    tree = m.plan()
    assert tree is not None and tree.nodes[0].key is not None
    meas = SceneSource(SCENE, seed=4).measure(tree.nodes[0].x, tree.nodes[0].y)
    with pytest.raises(RuntimeError, match="no plan issued"):
        m.tell_planned([(999, meas)])
    m.tell_planned([(tree.nodes[0].key, meas)])
    with pytest.raises(RuntimeError, match="already read"):
        m.tell_planned([(tree.nodes[0].key, meas)])


def test_a_plan_depth_outside_its_range_is_refused() -> None:
    with pytest.raises(ValueError, match="plan_depth"):
        MissionConfig(plan_depth=0)
    with pytest.raises(ValueError, match="plan_depth"):
        MissionConfig(plan_depth="deep")
    assert MissionConfig(plan_depth="auto").plan_depth == "auto"
    with pytest.raises(ValueError, match="lookahead"):
        MissionConfig(lookahead=-1)
    cfg = MissionConfig(plan_depth=3, lookahead=4)
    assert MissionConfig.from_dict(cfg.to_dict()) == cfg


@pytest.mark.slow
def test_a_planned_mission_log_passes_its_schemas_and_replays(tmp_path) -> None:
    import msgpack
    from mcap.reader import make_reader

    from ground.logs import schemas as gs
    from ground.logs.reader import load_mission
    from ground.logs.replay import replay
    from ground.logs.writer import MissionLogWriter
    from ground.records import TOPIC_PLAN
    from ground.views.display import FoxgloveChannels
    from protocol import schema as ps

    path = tmp_path / "planned.mcap"
    cfg = dataclasses.replace(CFG, plan_depth=3, scene=SCENE.describe())
    writer = MissionLogWriter(path, scene=SCENE.describe(), channels=[FoxgloveChannels()],
                              fsync=False)
    result = run_mission(cfg, SceneSource(SCENE, seed=4), [writer])
    writer.close()
    checked = 0
    plan_entities = []
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            if channel.topic == TOPIC_PLAN:
                plan_entities += [_pb_fields(e) for e in _pb_fields(message.data).get(2, [])]
            s = gs.topic_schema(channel.topic)
            if s is None or channel.message_encoding == "json":
                continue
            rec = msgpack.unpackb(message.data, raw=False)
            assert ps.errors(rec, s) == [], channel.topic
            checked += 1
    assert checked
    # Foxglove (foxglove.SceneUpdate: entities = 2; SceneEntity: id = 3, spheres = 9,
    # lines = 11; LinePrimitive: points = 5): the plan's points below the root as spheres,
    # its branches as one line list, two points per branch
    assert plan_entities and all(e[3] == [b"plan"] for e in plan_entities)
    assert any(len(e.get(9, [])) >= 2
               and len(_pb_fields(e[11][0])[5]) == 2 * len(e[9]) for e in plan_entities)
    log = load_mission(path)
    plans = [s["plan"] for s in log.steps if s.get("plan")]
    assert plans and all(p["nodes"][0]["parent"] == -1 for p in plans)
    assert [p["version"] for p in plans] == sorted({p["version"] for p in plans})
    # every reading names its node; the step after a walked plan holds its reweighted posterior
    assert all("plan_node" in r["extras"] for r in log.readings)
    assert any(s.get("reweighted") for s in log.steps)
    assert len(log.readings) == result.n_measurements
    report = replay(path)
    assert report.ok, report
    assert report.steps_compared == len(log.steps)


def test_figure_2_draws_the_planned_points_of_the_current_tree() -> None:
    import matplotlib

    matplotlib.use("Agg")
    from ground.views.plots import figure2

    rec = StepRecorder()
    run_mission(dataclasses.replace(CFG, plan_depth=3, max_measurements=4),
                SceneSource(SCENE, seed=4), [rec])
    step = next(s for s in rec.steps if s.plan is not None and len(s.plan.nodes) > 1)
    fig = figure2(step)
    labels = [t.get_text() for ax in fig.axes if ax.get_legend()
              for t in ax.get_legend().get_texts()]
    assert f"planned points ({len(step.plan.nodes) - 1}, {step.plan.depth} levels)" in labels
    ax = fig.axes[0]
    rings = [c for c in ax.collections if c.get_offsets().shape[0] == len(step.plan.nodes) - 1]
    assert rings
    np.testing.assert_allclose(sorted(map(tuple, rings[0].get_offsets())),
                               sorted((n.x, n.y) for n in step.plan.nodes[1:]))


def test_a_footprint_reading_branches_on_three_equally_probable_classes() -> None:
    from ground.science.models import Levels
    from ground.science.sensor import SensorModel

    model = make_model("circle", sensor=SensorModel.from_levels(Levels(), psf_fwhm=2.0))
    sc = _posterior(model, n_samples=1000)
    pts = np.array([(x, y) for x in range(1, 20, 3) for y in range(1, 30, 3)], float)
    nodes = grow(model, sc, Data.empty(), [Skeleton(None, 10.0, 15.0, -1, 0, None)], depth=2,
                 choose=_grid_chooser(pts), tolerances=np.full(3, 0.25), n=0,
                 max_measurements=200)
    assert len(nodes[0].bounds) == 2 and len(nodes) == 4
    assert sorted(n.branch for n in nodes[1:]) == [0, 1, 2]
    np.testing.assert_allclose([n.reach for n in nodes[1:]], 1 / 3, atol=1e-6)


@pytest.mark.slow
def test_a_planned_mission_with_a_sensor_model_plans_with_its_criterion() -> None:
    from ground.science.models import Levels
    from ground.science.sensor import SensorModel

    scene = simulated_scene("circle", (11.0, 16.0, 4.5), Levels(), psf_fwhm=2.0)
    cfg = dataclasses.replace(CFG, plan_depth=2, max_measurements=4,
                              sensor=SensorModel.from_levels(Levels(), psf_fwhm=2.0))
    rec = StepRecorder()
    res = run_mission(cfg, SceneSource(scene, seed=4), [rec])
    assert res.n_measurements == 4
    plans = [s.plan for s in rec.steps if s.plan is not None]
    assert plans and all(len(p.nodes[0].bounds) == 2 for p in plans)
    assert all(s.criterion == "information" for s in rec.steps if s.plan is not None)



def test_two_step_lookahead_prefers_the_root_whose_follow_up_tells_more() -> None:
    """Two candidates with the same information: the one whose outcomes leave a better
    follow-up wins, and the totals add the follow-ups' information weighted by the outcome
    probabilities."""
    from ground.science.plan import lookahead_choice

    model = make_model("circle")
    sc = _posterior(model, n_samples=2000)
    follow = {"a": 0.5, "b": 0.1}

    def choose(scoring, data, n):
        first = "a" if data.x[-1] < 10 else "b"
        return Choice(1.0, 1.0, None, follow[first])

    cands = [Choice(15.0, 15.0, None, 0.6), Choice(5.0, 15.0, None, 0.6)]
    best, totals = lookahead_choice(model, sc, Data.empty(), cands, choose=choose, n=0)
    assert best == 1
    np.testing.assert_allclose(totals, [0.6 + 0.1, 0.6 + 0.5], atol=2e-3)


@pytest.mark.slow
def test_an_edge_walking_ahead_has_each_reading_told_once_and_the_mission_replays() -> None:
    """The pipeline of a remote mission (the edge 3 readings ahead of the readings told, one
    told per step): every reading the mission counts is of a node it issued, none twice, the
    edge read at most 3 past the stop, and the mission resumed from its readings makes the same
    plans and result."""
    cfg = dataclasses.replace(CFG, plan_depth=5)
    rec = StepRecorder()
    src = SceneSource(SCENE, seed=4)
    res = run_mission(cfg, src, [rec], edge_ahead=3)
    assert res.converged
    keys = [m.extras["plan_node"] for m in res.measurements]
    assert len(keys) == len(set(keys))
    assert len(rec.steps) == res.n_measurements + 1  # one reading told per step
    rec2 = StepRecorder()
    again = run_mission(dataclasses.replace(cfg, plan_past_stop=True), None, [rec2],
                        prior_readings=res.measurements)
    assert again.resume_divergences == []
    assert again.estimate == res.estimate
    assert [s.plan.version for s in rec2.steps if s.plan] == [
        s.plan.version for s in rec.steps if s.plan]
    with pytest.raises(ValueError, match="not both"):
        run_mission(cfg, src, edge_lag=1, edge_ahead=1)


def test_a_replaced_plan_keeps_the_levels_an_edge_ahead_may_have_read(monkeypatch) -> None:
    """When the full posterior no longer values the plan's next node (here: never, PLAN_KEEP
    above 1), a mission whose edge is not ahead makes a fresh plan; one whose edge may be 2
    readings ahead keeps the next node and the level below it and chooses anew only deeper."""
    import ground.mission.loop as loop

    monkeypatch.setattr(loop, "PLAN_KEEP", 2.0)
    src = SceneSource(SCENE, seed=4)
    kept = {}
    for ahead in (0, 2):
        m = Mission(dataclasses.replace(CFG, plan_depth=4))
        m.set_edge_ahead(ahead)
        tree = m.plan()
        root = tree.nodes[0]
        meas = src.measure(root.x, root.y)
        m.tell_planned([(root.key, meas)])
        nxt = tree.child(0, meas.value)
        old = {n.key: n for n in tree.nodes}
        new = m.plan()
        kept[ahead] = [n.depth for n in new.nodes if n.key in old]
        if ahead:
            assert new.nodes[0].key == tree.nodes[nxt].key
    assert kept[0] == []
    assert kept[2] and max(kept[2]) == 1 and 0 in kept[2]
    with pytest.raises(ValueError, match="edge ahead"):
        Mission(CFG).set_edge_ahead(-1)


def test_rejuvenated_samples_of_a_deep_node_are_its_posterior_and_no_longer_few() -> None:
    """Five outcome events deep (white at one point, black at four), the reweighted prior
    samples keep a few dozen; rejuvenate's 2000 samples satisfy every event, are mostly
    distinct, and their mean agrees with the event posterior of 400 000 prior samples reweighted
    (z-scores of the mean over 10 seeds, the error from the rejuvenated samples' own spread
    and their autocorrelated copies: a generous factor 3 on 1/sqrt(n))."""
    from ground.science.plan import PlanNode, node_class_probabilities, rejuvenate

    model = make_model("circle")
    pts = [(10.0, 15.0, 1), (4.0, 6.0, 0), (16.0, 24.0, 0), (4.0, 24.0, 0), (16.0, 6.0, 0)]
    path = [(PlanNode(key=None, x=x, y=y, parent=-1, branch=0, bounds=(0.5,), depth=0,
                      reach=1.0, mean=(), sd=()), c) for x, y, c in pts]

    def weights(theta):
        w = np.ones(len(theta))
        for node, c in path:
            w *= node_class_probabilities(model, theta, node)[:, c]
        return w

    big = model.sample_prior(400_000, np.random.default_rng(99))
    wb = weights(big)
    exact = (wb / wb.sum()) @ big
    z = []
    for seed in range(10):
        rng = np.random.default_rng(seed)
        theta = model.sample_prior(1000, rng)
        w = weights(theta)
        assert 1.0 / np.sum((w / w.sum()) ** 2) < 200  # few samples left
        th, w2 = rejuvenate(model, theta, w, Data.empty(), path, rng, size=2000, steps=5)
        assert th.shape == (2000, 3) and np.allclose(w2, 1 / 2000)
        assert weights(th).min() > 0.5  # every event holds for every sample
        assert len(np.unique(th[:, 0])) > 1000
        z.append((th.mean(axis=0) - exact) / (3 * th.std(axis=0) / np.sqrt(len(np.unique(
            np.flatnonzero(w > 1e-6))) + 1)))
    z = np.array(z)
    assert np.all(np.abs(z.mean(axis=0)) < 1.0), z
