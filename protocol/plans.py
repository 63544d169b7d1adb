"""Walking a contingent :class:`~protocol.messages.Plan`: the one rule edge and ground share.

A plan is a tree of readings.  Each node names a point and, through its ``bounds``, splits its
own reading into outcome classes; the child whose ``branch`` is the class of the reading is the
next node.  The edge executes :func:`next_node` after every reading and every accepted plan; the
ground's in-process emulation of the edge (``ii mission --inproc --plan-depth D``) and its replay
call the same function, so that both sides agree on which node comes next from the readings alone.

Readings are passed as a map from node request id to reading value (sensor units); a node is
*read* when its id is in the map.  Nothing here touches hardware, clocks or the network.
"""

from __future__ import annotations

import bisect
from collections.abc import Mapping, Sequence

from protocol.messages import Plan, PlanNode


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


__all__ = ["children", "class_of", "next_node", "pending", "walk"]
