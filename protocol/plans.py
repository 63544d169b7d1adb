"""Walking a contingent :class:`~protocol.messages.Plan`: the one rule edge and ground share.

A plan is a tree of readings.  Each node names a point and, through its ``bounds``, splits its
own reading into outcome classes; the child whose ``branch`` is the class of the reading is the
next node.  The edge executes :func:`next_node` after every reading and every accepted plan; the
ground's in-process emulation of the edge (``ii mission --inproc --plan-depth D``) and its replay
call the same function, so that both sides agree on which node comes next from the readings alone.

Readings are passed as a map from node request id to reading value (sensor units); a node is
*read* when its id is in the map.  Nothing here touches hardware, clocks or the network.

A plan with a :class:`~protocol.messages.PlanPolicy` goes on below its tree: :func:`expand`
gives the tree's nodes followed by the policy's readings the walk has reached, as plain nodes
(each policy reading a chain node: whatever it reads, the next one follows), so that
:func:`walk` and :func:`next_node` treat both alike.  The policy's choices are integer counts
of hypotheses, the same on every machine.
"""

from __future__ import annotations

import base64
import bisect
import functools
from collections.abc import Mapping, Sequence

from protocol.messages import VALUE_RANGE, Plan, PlanNode, PlanPolicy

CHAIN_BOUNDS: tuple[float, ...] = (VALUE_RANGE[0],)
"""The bounds of a policy reading's node: every reading is at least ``VALUE_RANGE[0]``, so it is
class 1 (:data:`CHAIN_BRANCH`) and the next policy reading follows whatever it read."""
CHAIN_BRANCH = 1


def class_of(value: float, bounds: Sequence[float]) -> int:
    """Outcome class of a reading ``value`` (sensor units) against ascending ``bounds``: the
    number of bounds ``<= value``, so 0 .. ``len(bounds)``."""
    return bisect.bisect_right(list(bounds), float(value))


def children(nodes: Sequence[PlanNode]) -> dict[int, dict[int, int]]:
    """``parent index -> {class: child index}`` of a plan's nodes."""
    out: dict[int, dict[int, int]] = {}
    for i, node in enumerate(nodes):
        if i:
            out.setdefault(node.parent, {})[node.branch] = i
    return out


def walk(plan: Plan | Sequence[PlanNode], readings: Mapping[str, float]) -> list[int]:
    """The path the readings take through the plan: node indices from the root, each one read
    except possibly the last, which is the next node to execute if it is unread.

    Returns ``[]`` only for an empty node list.
    """
    nodes = plan.nodes if isinstance(plan, Plan) else tuple(plan)
    if not nodes:
        return []
    kids = children(nodes)
    path = [0]
    while True:
        node = nodes[path[-1]]
        if node.request_id not in readings:
            return path
        child = kids.get(path[-1], {}).get(class_of(readings[node.request_id], node.bounds))
        if child is None:
            return path
        path.append(child)


def next_node(plan: Plan | Sequence[PlanNode], readings: Mapping[str, float]) -> int | None:
    """Index of the node to execute next given the readings taken so far, or ``None`` when the
    walk has left the tree (its last node is read and has no child for that reading's class):
    the edge then waits for a newer plan."""
    path = walk(plan, readings)
    if not path:
        return None
    nodes = plan.nodes if isinstance(plan, Plan) else tuple(plan)
    last = path[-1]
    return None if nodes[last].request_id in readings else last


def pending(plan: Plan | Sequence[PlanNode], readings: Mapping[str, float]) -> int:
    """Most readings the plan can still yield from here: the unread nodes on the deepest
    branch below the next node (0 when the walk has left the tree)."""
    nodes = plan.nodes if isinstance(plan, Plan) else tuple(plan)
    start = next_node(nodes, readings)
    if start is None:
        return 0
    kids = children(nodes)

    def depth(i: int) -> int:
        below = kids.get(i, {})
        return 1 + max((depth(c) for c in below.values()), default=0)

    return depth(start)


@functools.lru_cache(maxsize=16)
def _columns(policy: PlanPolicy, n_nodes: int) -> tuple[int, ...]:
    """The policy's columns as integers, bit ``s`` = hypothesis ``s``'s class there."""
    raw = base64.b64decode(policy.classes)
    size = policy.columns_bytes
    return tuple(int.from_bytes(raw[j * size:(j + 1) * size], "little")
                 for j in range(n_nodes + len(policy.points) // 2))


def _agree(alive: int, column: int, value: float, policy: PlanPolicy, mask: int) -> int:
    """The hypotheses of ``alive`` whose class at ``column`` is the reading ``value``'s."""
    return alive & (column if class_of(value, (policy.bound,)) else mask & ~column)


def policy_pick(policy: PlanPolicy, columns: Sequence[int], alive: int, used: set[int],
                first: int) -> int | None:
    """The candidate column (index ``>= first``, not in ``used``) whose classes split the
    hypotheses ``alive`` most evenly -- the largest ``min(n_1, n - n_1)``, ``n_1`` the alive
    hypotheses of class 1 there; the binary entropy of the predicted class is increasing in it
    -- the lowest such index on a tie; None when fewer than ``policy.min_alive`` are alive or no
    candidate splits them."""
    n = alive.bit_count()
    if n < policy.min_alive:
        return None
    best, best_j = 0, None
    for j in range(first, len(columns)):
        if j in used:
            continue
        n1 = (alive & columns[j]).bit_count()
        split = min(n1, n - n1)
        if split > best:
            best, best_j = split, j
    return best_j


def expand(plan: Plan | Sequence[PlanNode], readings: Mapping[str, float],
           policy: PlanPolicy | None = None) -> tuple[PlanNode, ...]:
    """The plan's nodes, and once the walk has left its tree, the policy's readings it has
    reached since, as nodes: each a chain node (:data:`CHAIN_BOUNDS`) whose parent is the
    previous one (the first's is the tree node the walk left, by that reading's class), the
    last one unread unless the policy has ended (ids used up, fewer than ``min_alive``
    hypotheses agreeing with the walk, or no candidate splitting them).  ``policy``: with a
    node sequence instead of a :class:`Plan` (a Plan brings its own).  The hypotheses agree with
    the walk's tree nodes (columns ``0 ..``) and its policy readings, each classed against the
    policy's ``bound``; node ``len(nodes) + k`` takes ``policy.ids[k]``."""
    if isinstance(plan, Plan):
        nodes = plan.nodes
        policy = plan.policy[0] if plan.policy else None
    else:
        nodes = tuple(plan)
    path = walk(nodes, readings) if policy is not None else []
    if not path or nodes[path[-1]].request_id not in readings:  # (next_node's test)
        return tuple(nodes)
    columns = _columns(policy, len(nodes))
    mask = (1 << policy.samples) - 1
    alive = mask
    for i in path:
        alive = _agree(alive, columns[i], readings[nodes[i].request_id], policy, mask)
    used = set(path)
    leaf = nodes[path[-1]]
    out = list(nodes)
    parent, branch = path[-1], class_of(readings[leaf.request_id], leaf.bounds)
    for rid in policy.ids:
        j = policy_pick(policy, columns, alive, used, len(nodes))
        if j is None:
            break
        used.add(j)
        c = 2 * (j - len(nodes))
        out.append(PlanNode(request_id=rid, x=policy.points[c], y=policy.points[c + 1],
                            parent=parent, branch=branch, bounds=CHAIN_BOUNDS))
        if rid not in readings:
            break
        alive = _agree(alive, columns[j], readings[rid], policy, mask)
        parent, branch = len(out) - 1, CHAIN_BRANCH
    return tuple(out)


__all__ = ["CHAIN_BOUNDS", "CHAIN_BRANCH", "children", "class_of", "expand", "next_node",
           "pending", "policy_pick", "walk"]
