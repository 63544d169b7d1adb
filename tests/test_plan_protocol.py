"""The contingent plan message and the walking rule edge and ground share (protocol/plans.py)."""

from __future__ import annotations

import msgpack
import pytest

from protocol import errors
from protocol.messages import Plan, PlanNode, Reading, decode, encode
from protocol.plans import class_of, next_node, pending, walk


def _tree() -> Plan:
    # root splits at 0.5: black (class 0) -> node 1, white (class 1) -> node 2; node 1 splits
    # in three classes, only class 2 has a child (node 3).
    nodes = (
        PlanNode(request_id="m.r1", x=1.0, y=2.0, bounds=(0.5,)),
        PlanNode(request_id="m.r2", x=3.0, y=4.0, parent=0, branch=0, bounds=(0.3, 0.7)),
        PlanNode(request_id="m.r3", x=5.0, y=6.0, parent=0, branch=1),
        PlanNode(request_id="m.r4", x=7.0, y=8.0, parent=1, branch=2),
    )
    return Plan(mission="m", request_id="m.p1", version=1, nodes=nodes)


def test_a_reading_falls_in_the_class_counted_by_the_bounds_at_or_below_it() -> None:
    assert class_of(0.2, (0.3, 0.7)) == 0
    assert class_of(0.3, (0.3, 0.7)) == 1
    assert class_of(0.9, (0.3, 0.7)) == 2
    assert class_of(5.0, ()) == 0


def test_the_walk_follows_each_readings_class_to_the_first_unread_node() -> None:
    plan = _tree()
    assert next_node(plan, {}) == 0
    assert next_node(plan, {"m.r1": 0.1}) == 1
    assert next_node(plan, {"m.r1": 0.9}) == 2
    assert walk(plan, {"m.r1": 0.1, "m.r2": 0.8}) == [0, 1, 3]
    assert next_node(plan, {"m.r1": 0.1, "m.r2": 0.8}) == 3


def test_the_walk_leaves_the_tree_at_a_read_leaf_or_at_a_class_without_a_child() -> None:
    plan = _tree()
    assert next_node(plan, {"m.r1": 0.9, "m.r3": 0.4}) is None
    assert next_node(plan, {"m.r1": 0.1, "m.r2": 0.1}) is None
    assert pending(plan, {"m.r1": 0.1, "m.r2": 0.1}) == 0


def test_pending_counts_the_deepest_branch_still_ahead() -> None:
    plan = _tree()
    assert pending(plan, {}) == 3
    assert pending(plan, {"m.r1": 0.9}) == 1


def test_readings_of_nodes_off_the_path_do_not_move_the_walk() -> None:
    plan = _tree()
    assert next_node(plan, {"m.r3": 0.9, "m.r4": 0.1}) == 0


@pytest.mark.parametrize(("nodes", "message"), [
    ((PlanNode(request_id="a", x=0, y=0, parent=0),), "root"),
    ((PlanNode(request_id="a", x=0, y=0, bounds=(0.5,)),
      PlanNode(request_id="b", x=0, y=0, parent=1)), "earlier node"),
    ((PlanNode(request_id="a", x=0, y=0, bounds=(0.5,)),
      PlanNode(request_id="b", x=0, y=0, parent=0, branch=2)), "not a class"),
    ((PlanNode(request_id="a", x=0, y=0),
      PlanNode(request_id="b", x=0, y=0, parent=0)), "not a class"),
    ((PlanNode(request_id="a", x=0, y=0, bounds=(0.5,)),
      PlanNode(request_id="b", x=0, y=0, parent=0, branch=1),
      PlanNode(request_id="c", x=0, y=0, parent=0, branch=1)), "already has a child"),
    ((PlanNode(request_id="a", x=0, y=0, bounds=(0.7, 0.2)),), "ascending"),
    ((PlanNode(request_id="a", x=0, y=0, bounds=(0.5,)),
      PlanNode(request_id="a", x=0, y=0, parent=0)), "more than once"),
])
def test_a_malformed_plan_is_refused_with_a_line_naming_the_node(nodes: tuple, message: str
                                                                 ) -> None:
    with pytest.raises(errors.FieldError, match=message):
        Plan(request_id="p", version=1, nodes=nodes)


def test_a_plan_must_have_a_version_of_at_least_one_and_a_root() -> None:
    with pytest.raises(errors.FieldError, match="version"):
        Plan(request_id="p", version=0, nodes=(PlanNode(request_id="a", x=0, y=0),))
    with pytest.raises(errors.FieldError, match="at least 1"):
        Plan(request_id="p", version=1, nodes=())


def test_a_plan_on_the_wire_with_a_bad_tree_is_rejected_by_the_decoder() -> None:
    wire = msgpack.unpackb(encode(_tree()), raw=False)
    wire["nodes"][3]["parent"] = 3
    with pytest.raises(errors.FieldError, match=r"nodes\[3\]\.parent"):
        decode(msgpack.packb(wire))
    wire = msgpack.unpackb(encode(_tree()), raw=False)
    wire["nodes"][0]["bounds"] = [float("nan")]
    with pytest.raises(errors.ProtocolError):
        decode(msgpack.packb(wire))


def _reading(**kw: object) -> Reading:
    base = dict(request_id="m.r1", target_x=1.0, target_y=2.0, x=1.0, y=2.0, value=0.5,
                joints=(0.0, 0.0, 0.0), motors=(0.0, 0.0, 0.0), move_time=0.1, t_received=1.0,
                t_read=2.0)
    base.update(kw)
    return Reading(**base)


def test_a_reading_from_a_peer_that_predates_plans_decodes_with_plan_version_zero() -> None:
    wire = msgpack.unpackb(encode(_reading(plan_version=3)), raw=False)
    assert wire["plan_version"] == 3
    del wire["plan_version"]
    back = decode(msgpack.packb(wire))
    assert isinstance(back, Reading) and back.plan_version == 0


def test_a_reading_still_needs_every_original_field_and_no_unknown_one() -> None:
    wire = msgpack.unpackb(encode(_reading()), raw=False)
    del wire["value"]
    with pytest.raises(errors.FieldError, match="missing field.*value"):
        decode(msgpack.packb(wire))
    wire = msgpack.unpackb(encode(_reading()), raw=False)
    wire["plan_node"] = 1
    with pytest.raises(errors.FieldError, match="unexpected field"):
        decode(msgpack.packb(wire))
