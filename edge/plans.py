"""The edge's side of contingent plans: checking a :class:`~protocol.messages.Plan` before it is
accepted, and the readings a walk sees (from the journal).

The executor (:mod:`edge.executor`) holds one plan per mission, the newest accepted version.
After every reading, and whenever a plan is accepted, its worker walks each plan with
:func:`protocol.plans.next_node` over the readings the journal holds for the plan's node ids
(:class:`JournalReadings`) and executes the node the walk ends on, if any:

* a node is journaled ``accepted`` (with the plan version, its index, its parent and the
  parent's reading class: why it was executed) only at the moment the worker takes it, so a
  plan node is never queued ahead; a newer plan therefore never has started nodes to cancel
  except the one executing, which finishes (its reading carries the older ``plan_version``).
  Nodes of the older plan that were not started are dropped silently: none was announced, so
  none is answered ``plan_cancelled``;
* a node id gets at most one reading (node ids are request ids: the journal refuses a second
  ``accepted``); a node already read is walked past with its journaled reading, so a newer plan
  that re-uses the ids of the surviving nodes goes on where the walk stands;
* a node answered by a rejection (e.g. an aborted mission, a driver failure) stops the walk
  there: the edge waits for a newer plan;
* a plan whose version is not above the mission's accepted one is stale: answered
  ``stale_plan`` (journaled), and it never moves the arm;
* MissionStop, Abort of the mission and an emergency stop end the walk (a ``plan_end`` journal
  record); a newer plan starts it again.

After a restart the executor reloads each mission's newest accepted plan that has not ended
from the journal and goes on walking: the node interrupted by the crash is the journal's
pending request (executed once, as every accepted request), the next ones follow the walk.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping

from edge.journal import Journal
from protocol.messages import Plan, Reading, Reason

TargetCheck = Callable[[float, float], "tuple[Reason, str] | None"]
"""``check(x_cm, y_cm)``: why a target cannot be measured (reason, text), or None."""


class JournalReadings(Mapping[str, float]):
    """The journaled reading values (sensor units) by request id, read lazily: a walk looks up
    only the nodes on its path.  A request answered by a rejection is not *read*."""

    def __init__(self, journal: Journal) -> None:
        self.journal = journal

    def __getitem__(self, rid: str) -> float:
        msg = self.journal.answer_of(rid)
        if not isinstance(msg, Reading):
            raise KeyError(rid)
        return float(msg.value)

    def __contains__(self, rid: object) -> bool:
        return isinstance(rid, str) and isinstance(self.journal.answer_of(rid), Reading)

    def __iter__(self) -> Iterator[str]:  # not used by the walk; every read id
        return iter(r for r in sorted(self.journal.answered_ids()) if r in self)

    def __len__(self) -> int:
        return sum(1 for _ in self)


def _used_for(journal: Journal, rid: str, plan: Plan,
              points: set[tuple[float, float]], where: str) -> str:
    """What request id ``rid``, known to the journal, was used for if not one of ``points`` of
    ``plan``'s mission and motion ("" when it matches; ``where`` names the points)."""
    target = journal.target_of(rid)
    mission, motion = journal.identity_of(rid)
    if target is not None and (target[0], target[1]) not in points:
        return f"target ({target[0]:g}, {target[1]:g}) cm, not {where}"
    if mission is not None and mission != plan.mission:
        return f"mission {mission!r}, not {plan.mission!r}"
    if motion is not None and motion != plan.motion.value:
        return f"motion {motion!r}, not {plan.motion.value!r}"
    return ""


def check_plan(plan: Plan, journal: Journal,
               check_target: TargetCheck) -> tuple[Reason, str] | None:
    """Why ``plan`` cannot be accepted as a whole (reason, one line naming the node), or None.

    Every node must be a target the arm can measure (``check_target``, as for a batch target),
    and a node id the journal already knows must have been used for the same point, mission
    and motion (else ``duplicate_conflict``); so must every point of the plan's policy, and a
    policy id the journal knows must have been used for one of them.
    """
    for i, node in enumerate(plan.nodes):
        problem = check_target(node.x, node.y)
        if problem is not None:
            reason, text = problem
            return reason, f"plan {plan.request_id} node {i} ({node.request_id}): {text}"
        if journal.known(node.request_id):
            what = _used_for(journal, node.request_id, plan, {(node.x, node.y)},
                             f"({node.x:g}, {node.y:g})")
            if what:
                return (Reason.DUPLICATE_CONFLICT, f"plan {plan.request_id} node {i}: request id "
                        f"{node.request_id!r} was already used for {what}")
    for policy in plan.policy:
        points = set(zip(policy.points[::2], policy.points[1::2], strict=True))
        for k, (x, y) in enumerate(sorted(points)):
            problem = check_target(x, y)
            if problem is not None:
                reason, text = problem
                return reason, f"plan {plan.request_id} policy point {k}: {text}"
        for k, rid in enumerate(policy.ids):
            what = (_used_for(journal, rid, plan, points, "a point of the policy")
                    if journal.known(rid) else "")
            if what:
                return (Reason.DUPLICATE_CONFLICT, f"plan {plan.request_id} policy reading {k}: "
                        f"request id {rid!r} was already used for {what}")
    return None


__all__ = ["JournalReadings", "TargetCheck", "check_plan"]
