"""Contingent plans: the mission's greedy inquiry made D readings ahead (issue 13).

A plan is a tree of readings.  Its root is the point the mission would measure now; each node
splits its own reading into outcome classes at ``bounds`` (class ``c`` = the number of bounds
``<= value``, :func:`protocol.plans.class_of`), and the child for class ``c`` is the point the
same criterion chooses once the posterior is conditioned on the event "the reading fell in
class c".  That conditioning is an exact Bayesian update of weighted posterior samples:

    w_i  <-  w_i * P(class c | theta_i),    P(c | theta) = Phi((b_hi - mu)/s) - Phi((b_lo - mu)/s)

with ``mu`` the reading hypothesis ``theta`` predicts at the node's point and ``s`` its noise sd
(:func:`class_probabilities`).  A point sensor with known levels predicts ``d_white`` or
``d_black``: one bound at their midpoint, two classes (black, white).  Under a sensor model
(footprint, inferred levels or noise) the predicted reading is continuous: three classes with
bounds at the predictive distribution's terciles (:func:`predictive_bounds`), black / edge /
white.

A branch gets no child (the walk leaves the tree there and the edge waits for the ground) when
its outcome is improbable (``min_branch`` of the reach), when the reweighted posterior already
meets the stopping rule, or nearly (every sd below ``stop_margin`` times its tolerance: the
ground's full inference, which confirms stops, decides there), or when the criterion finds no
informative point.

A *tail* (:func:`tail_points`) hangs below a leaf: a chain of readings fixed in advance,
the same whatever they read, that the edge walks only when the next plan is late (a cut of
the link, a stalled stream) instead of waiting idle.  Its points are chosen greedily for the
information they hold together, not each alone.

A *policy* (:class:`Policy`, :func:`policy_classes`) goes on below the tree adaptively: the
plan carries hypotheses of the root's posterior and their predicted colours at the tree's nodes
and at candidate points, and the edge itself chooses each next reading as the greedy split of
the hypotheses that agree with its walk (:func:`protocol.plans.expand`), when the next plan is
late.  A point sensor with known levels only (its reading's class is a colour).

Nothing here does I/O or keeps state; the mission (:mod:`ground.mission.loop`) supplies the
criterion as a callable and assigns the nodes' keys.  Vectorized over samples and candidates.
Lengths in cm, readings in sensor units, probabilities in [0, 1].
"""

from __future__ import annotations

import base64
import dataclasses
import heapq
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.special import ndtr

from ground.science.inquiry import ScoringSet, posterior_stats, predicted_information, stop_rule
from ground.science.models import Data, Model
from ground.science.sensor import Levels
from protocol.messages import PlanNode as ProtocolNode
from protocol.messages import PlanPolicy as ProtocolPolicy
from protocol.plans import CHAIN_BOUNDS, CHAIN_BRANCH, next_node

PRUNE_WEIGHT = 1e-9
"""Reweighted samples below this fraction of the total are dropped before a child is chosen
(their influence on any expectation is below that fraction)."""
TAIL_BOUNDS: tuple[float, ...] = CHAIN_BOUNDS
"""The bounds of a node whose reading, whatever it is, leads to the same child (every reading
is at least ``VALUE_RANGE[0]``: class 1, :data:`TAIL_BRANCH`): a leaf of the tree with a tail
below it, and each node of the tail (the protocol's :data:`protocol.plans.CHAIN_BOUNDS`, which
the edge's policy readings have too)."""
TAIL_BRANCH = CHAIN_BRANCH
"""The class every reading of a :data:`TAIL_BOUNDS` node falls in: its child's ``branch``."""


@dataclass(frozen=True)
class Choice:
    """What the criterion picked for a node: point (cm), the white fraction a calibration patch
    has there (None on the field), and the expected information of its reading (nats)."""

    x: float
    y: float
    known_f: float | None = None
    information: float = 0.0


Chooser = Callable[[ScoringSet, Data, int], Choice | None]
"""``choose(scoring, data, n) -> Choice | None``: the mission's criterion applied to weighted
samples ``scoring`` with the readings ``data`` (the hypothetical path's points appended, values
irrelevant) after ``n`` readings; None when no point is informative."""


@dataclass(frozen=True)
class PlanNode:
    """One node of a :class:`PlanTree` (plain data; what logs, figures and the remote runtime use).

    key: stable local id of the node within the mission (None for a node not yet numbered).
    x, y: the point (cm).  parent: index of the parent node in the tree (-1 for the root);
    branch: outcome class of the parent's reading that leads here.  bounds: ascending class
    boundaries of this node's own reading (sensor units).  depth: 0 at the root.
    reach: predicted probability that the walk reaches this node from the root.
    mean, sd: the reweighted posterior this node was chosen with (model units).
    known_f: white fraction of a calibration patch at the node (None on the field).
    information: expected information of the node's reading (nats).
    """

    key: int | None
    x: float
    y: float
    parent: int
    branch: int
    bounds: tuple[float, ...]
    depth: int
    reach: float
    mean: tuple[float, ...]
    sd: tuple[float, ...]
    known_f: float | None = None
    information: float = 0.0


@dataclass(frozen=True)
class PlanTree:
    """A contingent plan: ``nodes`` (parents before children, ``nodes[0]`` the root),
    ``version`` (increases with every plan of a mission, from 1) and ``n``, the readings the
    root's posterior was conditioned on; ``plan_depth`` and ``edge_ahead``: the mission's
    settings it was grown with (:meth:`ground.mission.loop.Mission.set_plan_depth`,
    :meth:`~ground.mission.loop.Mission.set_edge_ahead`: ``ii replay`` grows it again so);
    ``policy``: the :class:`Policy` the edge walks below the tree (None: it waits there);
    ``sent``: whether the edge gets it (False for the steps of a remote catch-up with a policy
    configured, :meth:`~ground.mission.loop.Mission.set_plan_policy`: no node of it is read
    before a later plan keeps it)."""

    nodes: tuple[PlanNode, ...]
    version: int
    n: int
    plan_depth: int = 1
    edge_ahead: int = 0
    policy: Policy | None = None
    sent: bool = True

    @property
    def depth(self) -> int:
        """Levels of the tree (1: the root alone), its tails not counted."""
        return 1 + max(n.depth for i, n in enumerate(self.nodes) if not self.in_tail(i))

    @property
    def tail_nodes(self) -> int:
        """Nodes in the tree's tails."""
        return sum(1 for i in range(len(self.nodes)) if self.in_tail(i))

    @property
    def leaves(self) -> int:
        """Nodes without a child."""
        parents = {n.parent for n in self.nodes}
        return sum(1 for i in range(len(self.nodes)) if i not in parents)

    def in_tail(self, index: int) -> bool:
        """Whether node ``index`` is a tail node (below a node of :data:`TAIL_BOUNDS`): a
        reading the edge takes only while it waits for the next plan."""
        parent = self.nodes[index].parent
        return parent >= 0 and self.nodes[parent].bounds == TAIL_BOUNDS

    def index_of(self, key: int) -> int | None:
        """Index of the node with ``key`` (None if the tree has none)."""
        return next((i for i, n in enumerate(self.nodes) if n.key == key), None)

    def child(self, index: int, value: float) -> int | None:
        """Index of the child the reading ``value`` at node ``index`` leads to (None: none)."""
        c = int(np.searchsorted(self.nodes[index].bounds, value, side="right"))
        return next((i for i, n in enumerate(self.nodes) if n.parent == index and n.branch == c),
                    None)

    def subtree(self, index: int) -> list[int]:
        """Indices of node ``index`` and its descendants, parents before children."""
        out = [index]
        for i in range(index + 1, len(self.nodes)):
            if self.nodes[i].parent in out:
                out.append(i)
        return out

    def protocol_nodes(self, request_id_of: Callable[[int], str]) -> tuple[ProtocolNode, ...]:
        """The nodes as :class:`protocol.messages.PlanNode` values, each node's request id
        ``request_id_of(key)`` (one id per key for the whole mission)."""
        return tuple(ProtocolNode(request_id=request_id_of(_key(n)), x=n.x, y=n.y,
                                  parent=n.parent, branch=n.branch, bounds=n.bounds)
                     for n in self.nodes)

    def protocol_policy(self, request_id_of: Callable[[int], str]
                        ) -> tuple[ProtocolPolicy, ...]:
        """The plan's policy as the :class:`protocol.messages.Plan`'s ``policy`` field (empty
        without one)."""
        return () if self.policy is None else (self.policy.protocol_policy(request_id_of),)

    def next_unread(self, values: Mapping[int, float]) -> int | None:
        """Index of the node the edge executes next given the readings by node key ``values``
        (:func:`protocol.plans.next_node`, the edge's own rule), None when the walk has left
        the tree."""
        return next_node(self.protocol_nodes(str), {str(k): v for k, v in values.items()})

    def points(self) -> np.ndarray:
        """Every node's point (k, 2), cm."""
        return np.array([(n.x, n.y) for n in self.nodes], dtype=float).reshape(-1, 2)


class Policy:
    """The policy below a plan's tree (:class:`protocol.messages.PlanPolicy`): the edge's own
    greedy choices, from hypotheses the ground drew, once the walk has left the tree.

    keys: the mission keys of its readings, in walk order (one per reading it may take).
    points: its candidate points (C, 2) cm.  classes: each hypothesis' predicted class at the
    tree's nodes, then at the points ((N + C, S) bool, True = white).  bound: the class
    boundary (sensor units).  min_alive: the walk ends with fewer agreeing hypotheses.
    Logged by :meth:`to_dict` without its classes (``ii replay`` draws them again).
    """

    __slots__ = ("_packed", "bound", "classes", "keys", "min_alive", "points")

    def __init__(self, keys: Sequence[int], points: np.ndarray, classes: np.ndarray,
                 bound: float, min_alive: int) -> None:
        self.keys = tuple(int(k) for k in keys)
        self.points = np.asarray(points, dtype=float).reshape(-1, 2)
        self.classes = np.asarray(classes, dtype=bool)
        self.bound = float(bound)
        self.min_alive = int(min_alive)
        self._packed: str | None = None  # the classes as PlanPolicy.classes, made once

    def to_dict(self) -> dict[str, Any]:
        """The log's record of it (``ground.records.PolicyRecord``)."""
        return {"keys": list(self.keys), "points": self.points.tolist(),
                "samples": int(self.classes.shape[1]), "bound": self.bound,
                "min_alive": self.min_alive}

    def protocol_policy(self, request_id_of: Callable[[int], str]) -> ProtocolPolicy:
        """As a :class:`protocol.messages.PlanPolicy`, reading ``k``'s id
        ``request_id_of(keys[k])``."""
        if self._packed is None:  # the mission's walk and the runtime's message share it
            packed = np.packbits(self.classes, axis=1, bitorder="little")
            self._packed = base64.b64encode(packed.tobytes()).decode("ascii")
        return ProtocolPolicy(ids=tuple(request_id_of(k) for k in self.keys),
                              points=tuple(float(v) for v in self.points.ravel()),
                              samples=int(self.classes.shape[1]), classes=self._packed,
                              bound=float(self.bound), min_alive=int(self.min_alive))


def policy_classes(model: Model, theta: np.ndarray, weights: np.ndarray, data: Data,
                   tree_points: np.ndarray, candidates: np.ndarray, rng: np.random.Generator, *,
                   samples: int, steps: int, max_points: int
                   ) -> tuple[np.ndarray, np.ndarray, float] | None:
    """The hypotheses and candidate points of a plan's policy (:class:`Policy`), for a point
    sensor with known levels (None otherwise: its reading is not a colour).

    ``samples`` equally weighted hypotheses of the posterior given ``data``
    (:func:`rejuvenate` of the weighted points ``theta``, ``weights``, ``steps`` Metropolis
    steps), each predicting the colour at the tree's points ``tree_points`` (N, 2) and at the
    ``candidates`` (m, 2) cm.  A candidate where every hypothesis predicts the same colour can
    never split those that agree with later readings, so only the others are kept, at most
    ``max_points`` of them (a uniform draw, in candidate order: spread over the whole band the
    posterior leaves open, not its currently best points, which the walk soon reads or
    exhausts).  Returns (points (C, 2) cm, classes (N + C, samples) bool, bound) or None."""
    point = _known_levels(model)
    if point is None:
        return None
    bound = 0.5 * (point.d_white + point.d_black)
    th, _ = rejuvenate(model, theta, weights, data, [], rng, size=samples, steps=steps)
    xy = np.concatenate([np.asarray(tree_points, dtype=float).reshape(-1, 2),
                         np.asarray(candidates, dtype=float).reshape(-1, 2)])
    white = np.asarray(model.predict(th, xy[:, 0], xy[:, 1], None)) >= bound  # (S, N + m)
    n_tree = len(np.asarray(tree_points).reshape(-1, 2))
    n1 = white[:, n_tree:].sum(axis=0)
    open_ = np.flatnonzero((n1 > 0) & (n1 < samples))
    if len(open_) > max_points:
        open_ = np.sort(rng.choice(open_, size=max_points, replace=False))
    cols = np.concatenate([np.arange(n_tree), n_tree + open_])
    return xy[n_tree + open_], np.ascontiguousarray(white[:, cols].T), bound


def _key(node: PlanNode) -> int:
    if node.key is None:
        raise ValueError("plan: a node without a key cannot be sent (number it first)")
    return node.key


def class_probabilities(mu: np.ndarray, sigma: np.ndarray | float,
                        bounds: Sequence[float]) -> np.ndarray:
    """``P(class c | theta_i)`` (n, C) of a reading ``N(mu_i, sigma_i)`` (sensor units) against
    ascending ``bounds`` (C = len(bounds) + 1; class c lies between bounds c-1 and c)."""
    mu = np.asarray(mu, dtype=float).reshape(-1, 1)
    s = np.broadcast_to(np.asarray(sigma, dtype=float).reshape(-1, 1), mu.shape)
    b = np.asarray(bounds, dtype=float).reshape(1, -1)
    cdf = ndtr((b - mu) / s)
    ones = np.ones_like(mu)
    return np.diff(np.concatenate([0 * ones, cdf, ones], axis=1), axis=1)


def predictive_bounds(mu: np.ndarray, sigma: np.ndarray | float, weights: np.ndarray,
                      classes: int = 3) -> tuple[float, ...]:
    """Bounds splitting the predictive mixture ``sum_i w_i N(mu_i, sigma_i)`` into ``classes``
    equally probable classes (its quantiles ``1/classes, 2/classes, ...``), sensor units.
    Bisection on the mixture's CDF, vectorized over the quantiles."""
    mu = np.asarray(mu, dtype=float).ravel()
    s = np.broadcast_to(np.asarray(sigma, dtype=float).ravel(), mu.shape)
    w = np.asarray(weights, dtype=float)
    w = w / w.sum()
    q = np.arange(1, classes) / classes
    lo = np.full(q.shape, float(np.min(mu - 6 * s)))
    hi = np.full(q.shape, float(np.max(mu + 6 * s)))
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        cdf = w @ ndtr((mid[None, :] - mu[:, None]) / s[:, None])
        below = cdf < q
        lo = np.where(below, mid, lo)
        hi = np.where(below, hi, mid)
    out = 0.5 * (lo + hi)
    return tuple(float(v) for v in np.maximum.accumulate(out))


def _known_levels(model: Model) -> Levels | None:
    """The levels of a point sensor whose levels and noise are known (its reading's class is
    the hypothesis' colour there), else None (a footprint, inferred levels or noise)."""
    if model.sensor is None:
        return model.levels
    return model.sensor.levels if model.sensor.is_point_known else None


def reading_classes(model: Model, theta: np.ndarray, weights: np.ndarray, x: float, y: float,
                    known_f: float | None = None) -> tuple[tuple[float, ...], np.ndarray]:
    """The class bounds of a reading at (x, y) cm and ``P(class | theta_i)`` (n, C).

    A point sensor with known levels: one bound at the midpoint of ``d_white`` and ``d_black``.
    Otherwise (footprint, inferred levels or noise) the terciles of the predictive reading
    under ``weights`` (:func:`predictive_bounds`).  ``known_f``: the white fraction of a
    calibration patch there."""
    kf = None if known_f is None else np.array([float(known_f)])
    mu = model.predict(theta, np.array([x]), np.array([y]), kf)[:, 0]
    sigma = model.sensor_values(theta)[2]
    point = _known_levels(model)
    if point is not None:
        bounds: tuple[float, ...] = (0.5 * (point.d_white + point.d_black),)
    else:
        bounds = predictive_bounds(mu, sigma, weights)
    return bounds, class_probabilities(mu, sigma, bounds)


def node_class_probabilities(model: Model, theta: np.ndarray, node: PlanNode) -> np.ndarray:
    """``P(class | theta_i)`` (n, C) of the reading at ``node`` against its own bounds."""
    kf = None if node.known_f is None else np.array([node.known_f])
    mu = model.predict(theta, np.array([node.x]), np.array([node.y]), kf)[:, 0]
    return class_probabilities(mu, model.sensor_values(theta)[2], node.bounds)


def rejuvenate(model: Model, theta: np.ndarray, weights: np.ndarray, data: Data,
               path: Sequence[tuple[PlanNode, int]], rng: np.random.Generator, *,
               size: int, steps: int) -> tuple[np.ndarray, np.ndarray]:
    """A fresh equally weighted sample of a plan node's posterior, whose reweighted samples
    have become few (each binary branch halves their effective size).

    The target is the posterior given the readings ``data`` and the events of the path, each
    ``(node, class)``: ``prior(theta) L(theta | data) prod_k P(class_k | theta)``
    (:meth:`Model.log_likelihood`, :func:`node_class_probabilities`).  ``size`` samples are
    drawn from ``theta`` (n, d) by their ``weights`` and moved by ``steps`` Metropolis random-walk
    steps in the prior's unit cube (the prior uniform there; the step's sd per coordinate half
    the samples' own, at least 1e-3), which leave that target invariant and spread the copies
    of the few heavy samples.  Vectorized over the samples; cost ``(steps + 1) * size`` likelihood
    evaluations of ``len(data) + len(path)`` readings.  Returns (theta (size, d), weights)."""
    w = np.asarray(weights, dtype=float)
    pick = rng.choice(len(w), size=size, p=w / w.sum())
    u = np.asarray(model.to_unit(np.asarray(theta)[pick]), dtype=float)

    def log_target(uu: np.ndarray) -> np.ndarray:
        th = model.from_unit(uu)
        ll = np.asarray(model.log_likelihood(th, data), dtype=float).copy()
        for node, c in path:
            ll += np.log(np.maximum(node_class_probabilities(model, th, node)[:, c], 1e-300))
        return ll

    cur = log_target(u)
    scale = 0.5 * np.maximum(u.std(axis=0), 1e-3)
    for _ in range(steps):
        prop = u + rng.normal(size=u.shape) * scale
        ok = np.all((prop >= 0.0) & (prop <= 1.0), axis=1)
        new = np.full(size, -np.inf)
        if ok.any():
            new[ok] = log_target(prop[ok])
        acc = np.log(rng.random(size)) < new - cur
        u[acc], cur[acc] = prop[acc], new[acc]
    return np.asarray(model.from_unit(u)), np.full(size, 1.0 / size)


@dataclass(frozen=True)
class Skeleton:
    """A node kept from an earlier plan (the surviving subtree re-rooted at index 0): its key,
    point (cm), parent index (-1 root), branch, bounds and the patch white fraction there."""

    key: int | None
    x: float
    y: float
    parent: int
    branch: int
    bounds: tuple[float, ...] | None
    known_f: float | None = None
    information: float = 0.0


def grow(model: Model, scoring: ScoringSet, data: Data, kept: Sequence[Skeleton], *,
         depth: int, choose: Chooser, tolerances: np.ndarray, n: int, max_measurements: int,
         stop_margin: float = 1.0, min_branch: float = 1e-3, past_stop: bool = False,
         max_nodes: int | None = None, refresh_ess: float = 0.0, refresh_size: int = 2000,
         refresh_steps: int = 5, rng: np.random.Generator | None = None, tail: int = 0,
         tail_nodes: int = 0, tail_candidates: np.ndarray | None = None) -> list[PlanNode]:
    """The plan ``depth`` levels deep below ``kept[0]`` (the root: the next point to measure).

    ``scoring``: weighted posterior samples after ``n`` readings ``data``; ``kept``: nodes of
    an earlier plan that survive (``kept[0]`` the root, parents before children; a root alone
    for a fresh plan); each keeps its point, bounds and key.  Every class of every node above
    the last level gets a child unless the outcome reaches the node with probability below
    ``min_branch``, or the posterior reweighted on the path already meets the stopping rule
    (sd < tolerance, or ``n + readings >= max_measurements``) or has every sd below
    ``stop_margin`` times its tolerance, or ``choose`` finds nothing informative.  A kept node
    below such a branch is dropped with its subtree.

    ``past_stop``: plan through the predicted stop -- a branch is not ended by the stopping
    rule or ``stop_margin`` of its reweighted posterior (only by ``max_measurements``): an edge
    that walks on while the ground confirms the stop then never waits for a round trip when
    the full inference does not confirm it (its readings past a confirmed stop go unused).
    ``max_nodes``: a budget of nodes: nodes are then expanded best first, the most probable
    (largest ``reach``) first, until the tree holds ``max_nodes`` (kept nodes count), so that a
    deep plan follows the likely paths (None: every node above the last level is expanded,
    level by level).

    ``refresh_ess``: a new node whose reweighted samples' effective size (Kish) falls below
    this many chooses instead from ``refresh_size`` samples of its posterior moved by
    ``refresh_steps`` Metropolis steps (:func:`rejuvenate`, drawing from ``rng``), and its
    children are reweighted from those (0: never; the samples of a binary plan halve per level).

    ``tail``: readings of a tail below each leaf (:func:`tail_points` from ``tail_candidates``
    (k, 2) cm, on the leaf's reweighted samples), the likeliest leaves first, within
    ``tail_nodes`` tail nodes in all; the leaf's and the tail nodes' bounds are
    :data:`TAIL_BOUNDS` (0: no tail).

    Returns the nodes (new ones with ``key`` None), parents before children.  Cost: one
    ``choose`` per new node, on the samples whose reweighted weight is not negligible.
    """
    if tail < 0 or tail_nodes < 0:
        raise ValueError(f"plan: tail and tail_nodes must be >= 0, got {tail}, {tail_nodes}")
    if depth < 1:
        raise ValueError(f"plan: depth must be >= 1, got {depth}")
    if not kept or kept[0].parent != -1:
        raise ValueError("plan: the kept nodes must start with the root (parent -1)")
    if refresh_ess > 0 and rng is None:
        raise ValueError("plan: refresh_ess needs an rng")
    tol = np.asarray(tolerances, dtype=float)
    out: list[PlanNode] = []
    # per output node: (samples, normalized weights, data along the path, (node, class) events)
    state: list[tuple[np.ndarray, np.ndarray, Data, tuple[tuple[PlanNode, int], ...]]] = []
    kids_of: dict[int, dict[int, int]] = {}
    for k, s in enumerate(kept[1:], 1):
        kids_of.setdefault(s.parent, {})[s.branch] = k

    def add(s: Skeleton | Choice, parent: int, branch: int, th: np.ndarray, w: np.ndarray,
            path: Data, events: tuple[tuple[PlanNode, int], ...], reach: float,
            key: int | None, bounds: tuple[float, ...] | None) -> int:
        kf = s.known_f
        if bounds is None:
            bounds, _ = reading_classes(model, th, w, s.x, s.y, kf)
        st = posterior_stats(model, th, w, intervals=False)
        out.append(PlanNode(key=key, x=float(s.x), y=float(s.y), parent=parent, branch=branch,
                            bounds=tuple(bounds), depth=0 if parent < 0 else
                            out[parent].depth + 1, reach=float(reach),
                            mean=tuple(float(v) for v in st.mean),
                            sd=tuple(float(v) for v in st.sd), known_f=kf,
                            information=float(s.information)))
        state.append((th, w, path.append(s.x, s.y, 0.0, kf), events))
        return len(out) - 1

    w0 = np.asarray(scoring.weights, dtype=float)
    idx0 = np.flatnonzero(w0 > PRUNE_WEIGHT * w0.sum())
    root = kept[0]
    add(root, -1, 0, np.asarray(scoring.theta)[idx0], w0[idx0] / w0[idx0].sum(), data, (), 1.0,
        root.key, root.bounds)
    src_of = {0: 0}  # output index -> kept index
    if max_nodes is not None and max_nodes < 1:
        raise ValueError(f"plan: max_nodes must be >= 1, got {max_nodes}")

    def expand(i: int) -> None:
        """Add the children of node ``i`` (one per class that passes the rules above)."""
        node = out[i]
        th, w, path, events = state[i]
        prob = node_class_probabilities(model, th, node)
        reads = n + node.depth + 1  # readings once this node is read
        kept_kids = kids_of.get(src_of.get(i, -1), {}) if i in src_of else {}
        for c in range(len(node.bounds) + 1):
            wc = w * prob[:, c]
            pc = float(wc.sum())
            reach = node.reach * pc
            if reach < min_branch or pc <= 0:
                continue
            if max_nodes is not None and len(out) >= max_nodes:
                return
            keep = wc > PRUNE_WEIGHT * pc
            cth, cw = th[keep], wc[keep] / wc[keep].sum()
            cev = (*events, (node, c))
            if refresh_ess > 0 and 1.0 / float(np.sum(cw**2)) < refresh_ess:
                assert rng is not None
                cth, cw = rejuvenate(model, cth, cw, data, cev, rng, size=refresh_size,
                                     steps=refresh_steps)
            if past_stop:
                if reads >= max_measurements:
                    continue
            else:
                st = posterior_stats(model, cth, cw, intervals=False)
                if (stop_rule(st.sd, tol, reads, max_measurements).stop
                        or bool(np.all(st.sd < stop_margin * tol))):
                    continue
            if c in kept_kids:
                s = kept[kept_kids[c]]
                j = add(s, i, c, cth, cw, path, cev, reach, s.key, s.bounds)
                src_of[j] = kept_kids[c]
                continue
            picked = choose(ScoringSet(cth, cw, scoring.source), path, reads)
            if picked is None:
                continue
            add(picked, i, c, cth, cw, path, cev, reach, None, None)

    def with_tails() -> list[PlanNode]:
        """``out`` with a tail below each leaf, the likeliest first, within the budget."""
        if tail < 1 or tail_nodes < 1 or tail_candidates is None or not len(tail_candidates):
            return out
        parents = {node.parent for node in out}
        leaves = sorted((i for i in range(len(out)) if i not in parents),
                        key=lambda i: -out[i].reach)
        budget = tail_nodes
        cx = np.asarray(tail_candidates, dtype=float)[:, 0]
        cy = np.asarray(tail_candidates, dtype=float)[:, 1]
        for i in leaves:
            if budget < 1:
                break
            th, w, _, _ = state[i]
            picks = tail_points(model, th, w, cx, cy, length=min(tail, budget))
            if not picks:
                continue
            leaf = out[i] = dataclasses.replace(out[i], bounds=TAIL_BOUNDS)
            parent = i
            for k, (x, y, info) in enumerate(picks, 1):
                out.append(PlanNode(key=None, x=x, y=y, parent=parent, branch=TAIL_BRANCH,
                                    bounds=TAIL_BOUNDS, depth=leaf.depth + k, reach=leaf.reach,
                                    mean=leaf.mean, sd=leaf.sd, information=info))
                parent = len(out) - 1
            budget -= len(picks)
        return out

    if max_nodes is None:  # level by level: every node above the last level
        i = 0
        while i < len(out):
            if out[i].depth < depth - 1:
                expand(i)
            i += 1
        return with_tails()
    # best first: the open node the walk most probably reaches (ties: the older)
    heap = [(-out[0].reach, 0)]
    while heap and len(out) < max_nodes:
        _, i = heapq.heappop(heap)
        before = len(out)
        expand(i)
        for j in range(before, len(out)):
            if out[j].depth < depth - 1:
                heapq.heappush(heap, (-out[j].reach, j))
    return with_tails()


def tail_points(model: Model, theta: np.ndarray, weights: np.ndarray, x: np.ndarray,
                y: np.ndarray, *, length: int) -> list[tuple[float, float, float]]:
    """A tail: ``length`` field points among the candidates ``(x, y)`` (m,) cm, to be read one
    after another whatever their readings, chosen greedily for the information they hold
    together under the weighted samples ``theta`` (n, d), ``weights`` (n,).

    Each candidate's reading is classed per hypothesis by its predicted mean: against the
    midpoint of the levels for a point sensor with known levels (then exact: the reading's
    class is the hypothesis' colour there), else at the terciles of the predicted means.  The
    next point maximizes ``I_j H(c_j | c_1..c_k) / H(c_j)``: its own mutual information
    (:func:`~ground.science.inquiry.predicted_information`, nats) scaled by the part of its class
    entropy the readings already chosen do not explain (hypotheses grouped by their classes
    there; for binary noise-free readings the ratio times ``I_j`` is the joint-entropy gain of
    greedy batch design).  Returns ``[(x, y, information), ...]`` (cm, cm, nats; information
    the scaled gain when chosen), shorter when no candidate is left with a gain.  Cost:
    one prediction of the m candidates and ``length`` weighted counts over n x m classes."""
    x = np.asarray(x, dtype=float).ravel()
    y = np.asarray(y, dtype=float).ravel()
    w = np.asarray(weights, dtype=float)
    w = w / w.sum()
    if length < 1 or not len(x):
        return []
    mu = np.asarray(model.predict(theta, x, y, None), dtype=float)  # (n, m)
    info = np.asarray(predicted_information(model, theta, w, x, y)[1], dtype=float)
    point = _known_levels(model)
    if point is not None:
        classes = 2
        cls = (mu >= 0.5 * (point.d_white + point.d_black)).astype(np.int64)
    else:  # the terciles of the predicted means under w, per candidate
        classes = 3
        order = np.argsort(mu, axis=0, kind="stable")
        ws = w[order]
        mid = np.cumsum(ws, axis=0) - 0.5 * ws
        sorted_cls = np.minimum((mid * classes).astype(np.int64), classes - 1)
        cls = np.empty_like(sorted_cls)
        np.put_along_axis(cls, order, sorted_cls, axis=0)
    n, m = cls.shape
    wide = np.broadcast_to(w[:, None], (n, m)).ravel()

    def class_entropy(group: np.ndarray, groups: int) -> np.ndarray:
        """H(c_j | group) per candidate (nats)."""
        flat = ((np.arange(m)[None, :] * groups + group[:, None]) * classes + cls).ravel()
        tab = np.bincount(flat, weights=wide, minlength=m * groups * classes)
        tab = tab.reshape(m, groups, classes)
        pg = tab.sum(axis=2, keepdims=True)
        with np.errstate(divide="ignore", invalid="ignore"):
            terms = np.where(tab > 0, tab * np.log(np.where(tab > 0, tab, 1.0) /
                                                    np.where(pg > 0, pg, 1.0)), 0.0)
        return -terms.sum(axis=(1, 2))

    h0 = class_entropy(np.zeros(n, dtype=np.int64), 1)
    group = np.zeros(n, dtype=np.int64)
    groups = 1
    out: list[tuple[float, float, float]] = []
    taken = np.zeros(m, dtype=bool)
    for _ in range(length):
        h = class_entropy(group, groups)
        with np.errstate(divide="ignore", invalid="ignore"):
            gain = np.where(h0 > 1e-12, np.maximum(info, 0.0) * h / h0, 0.0)
        gain[taken] = -np.inf
        j = int(np.argmax(gain))
        if not gain[j] > 1e-9:
            break
        taken[j] = True
        out.append((float(x[j]), float(y[j]), float(gain[j])))
        _, group = np.unique(group * classes + cls[:, j], return_inverse=True)
        group = group.ravel().astype(np.int64)
        groups = int(group.max()) + 1
    return out


def lookahead_choice(model: Model, scoring: ScoringSet, data: Data,
                     candidates: Sequence[Choice], *, choose: Chooser, n: int,
                     min_branch: float = 1e-3) -> tuple[int, list[float]]:
    """Two-step lookahead: the candidate root whose reading, followed by the best next reading
    for its outcome, expects the most information (nats): ``I(root) + sum_c P(c) I(best
    follow-up | c)``, each follow-up chosen by ``choose`` on the samples reweighted by
    ``P(c | theta)`` (outcomes less probable than ``min_branch`` count 0).  Returns the index of
    the best candidate and every candidate's two-step information.  Cost: one ``choose`` per
    candidate and outcome class."""
    if not candidates:
        raise ValueError("lookahead: no candidate")
    theta = np.asarray(scoring.theta)
    w = np.asarray(scoring.weights, dtype=float)
    totals = []
    for cand in candidates:
        _, prob = reading_classes(model, theta, w, cand.x, cand.y, cand.known_f)
        path = data.append(cand.x, cand.y, 0.0, cand.known_f)
        total = float(cand.information)
        for c in range(prob.shape[1]):
            wc = w * prob[:, c]
            pc = float(wc.sum())
            if pc < min_branch:
                continue
            keep = wc > PRUNE_WEIGHT * pc
            picked = choose(ScoringSet(theta[keep], wc[keep] / wc[keep].sum(), scoring.source),
                            path, n + 1)
            total += pc * (0.0 if picked is None else float(picked.information))
        totals.append(total)
    return int(np.argmax(totals)), totals


def choose_depth(*, rtt_s: float, move_s: float, compute_s: float, max_depth: int,
                 outage_s: float = 0.0) -> int:
    """Plan depth that keeps the edge busy while a reading goes to the ground, is thought about
    and its plan comes back: ``1 + ceil((rtt_s + compute_s + outage_s) / move_s)`` readings
    ahead (rtt_s: round trip, move_s: the arm's time per reading, compute_s: the ground's per
    step, outage_s: a cut of the link the edge should read through; seconds), capped at
    ``max_depth``.  1 when the link and the compute cost nothing."""
    for name, v in (("rtt_s", rtt_s), ("move_s", move_s), ("compute_s", compute_s),
                    ("outage_s", outage_s)):
        if not (np.isfinite(v) and v >= 0):
            raise ValueError(f"plan depth: {name} must be a finite time >= 0 s, got {v}")
    if max_depth < 1:
        raise ValueError(f"plan depth: max_depth must be >= 1, got {max_depth}")
    wait = rtt_s + compute_s + outage_s
    if wait <= 0:
        return 1
    if move_s <= 0:
        return max_depth
    return int(min(max_depth, 1 + np.ceil(wait / move_s)))


__all__ = ["TAIL_BOUNDS", "TAIL_BRANCH", "Choice", "Chooser", "PlanNode", "PlanTree", "Skeleton",
           "choose_depth",
           "class_probabilities", "grow", "lookahead_choice", "node_class_probabilities",
           "predictive_bounds", "reading_classes", "rejuvenate", "tail_points"]
