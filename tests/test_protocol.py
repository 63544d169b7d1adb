"""Protocol: round-trips, strict decoding, fuzzing with hypothesis, key expressions."""

from __future__ import annotations

import base64
import dataclasses
import math
import typing
from enum import StrEnum

import msgpack
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from protocol import errors, keys, messages
from protocol.messages import (
    ID_PATTERN,
    KINDS,
    MAX_MESSAGE_BYTES,
    MESSAGE_TYPES,
    MeasureBatch,
    MeasureRequest,
    Plan,
    Reading,
    Reason,
    Rejection,
    Sequencer,
    Target,
    decode,
    encode,
)

ids = st.from_regex(r"[A-Za-z0-9_.:\-]{1,20}", fullmatch=True)
senders = st.from_regex(r"[A-Za-z0-9_.:/\-]{0,20}", fullmatch=True)
finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
texts = st.text(max_size=50)


class _Bounds:
    """The bounds of a tuple field, handed to the strategy of each of its items."""

    name = ""

    def __init__(self, metadata: typing.Mapping) -> None:
        self.metadata = {k: v for k, v in metadata.items() if k in ("min", "max")}


def strategy_for(tp: typing.Any, f: dataclasses.Field | _Bounds | None) -> st.SearchStrategy:
    meta = f.metadata if f is not None else {}
    name = f.name if f is not None else ""
    if tp is str:
        if name in ("message", "note"):
            return texts
        if name == "sender" or name == "driver":
            return senders
        if meta.get("empty", True):
            return st.one_of(st.just(""), ids)
        return ids
    if tp is float:
        if "min" in meta or "max" in meta:  # a bounded field: values within its bounds
            return st.floats(min_value=meta.get("min", -1e300), max_value=meta.get("max", 1e9))
        return finite
    if tp is int:
        return st.integers(min_value=max(meta.get("min", 0), 0),
                           max_value=meta.get("max", 2**63 - 1))
    if tp is bool:
        return st.booleans()
    if isinstance(tp, type) and issubclass(tp, StrEnum):
        return st.sampled_from(list(tp))
    if tp is Target:
        return st.builds(Target, request_id=ids, x=finite, y=finite)
    if typing.get_origin(tp) is tuple:
        args = typing.get_args(tp)
        if args[1] is Ellipsis:
            items = strategy_for(args[0], None)
            return st.lists(items, min_size=1, max_size=5, unique_by=lambda t: t.request_id).map(
                tuple
            )
        return st.tuples(*(strategy_for(a, _Bounds(f.metadata if f else {})) for a in args))
    raise AssertionError(tp)


levels = st.floats(min_value=-1024.0, max_value=2048.0)


@st.composite
def plan_nodes(draw: st.DrawFn) -> tuple[messages.PlanNode, ...]:
    """A valid plan tree: parents before children, one child per class of a parent."""
    n = draw(st.integers(min_value=1, max_value=12))
    names = draw(st.lists(ids, min_size=n, max_size=n, unique=True))
    nodes: list[messages.PlanNode] = []
    free: list[tuple[int, int]] = []  # (parent, class) slots not yet taken
    for i in range(n):
        if i and not free:
            break
        parent, branch = (-1, 0) if i == 0 else free.pop(draw(st.integers(0, len(free) - 1)))
        bounds = tuple(sorted(draw(st.lists(levels, max_size=3))))
        nodes.append(messages.PlanNode(request_id=names[i], x=draw(finite), y=draw(finite),
                                       parent=parent, branch=branch, bounds=bounds))
        free += [(i, c) for c in range(len(bounds) + 1)] if bounds else []
    return tuple(nodes)


@st.composite
def plan_policy(draw: st.DrawFn, n_nodes: int, taken: set[str]) -> messages.PlanPolicy:
    """A valid policy below a plan of ``n_nodes`` nodes whose ids (and the plan's) are
    ``taken``: its columns' classes random bits of the right length."""
    pids = draw(st.lists(ids.filter(lambda r: r not in taken), min_size=1, max_size=4,
                         unique=True))
    n_points = draw(st.integers(min_value=1, max_value=5))
    samples = draw(st.integers(min_value=1, max_value=40))
    raw = draw(st.binary(min_size=(n_nodes + n_points) * ((samples + 7) // 8),
                         max_size=(n_nodes + n_points) * ((samples + 7) // 8)))
    return messages.PlanPolicy(
        ids=tuple(pids), points=tuple(draw(st.lists(finite, min_size=2 * n_points,
                                                   max_size=2 * n_points))),
        samples=samples, classes=base64.b64encode(raw).decode(), bound=draw(levels),
        min_alive=draw(st.integers(min_value=1, max_value=samples)))


def message_strategy(cls: type) -> st.SearchStrategy:
    hints = typing.get_type_hints(cls)
    fields = {f.name: strategy_for(hints[f.name], f) for f in dataclasses.fields(cls)
              if not (cls is messages.Plan and f.name in ("nodes", "policy"))}
    if cls is messages.Plan:
        @st.composite
        def plans(draw: st.DrawFn) -> messages.Plan:
            nodes = draw(plan_nodes())
            taken = {n.request_id for n in nodes}
            kw = {k: draw(v) for k, v in fields.items() if k != "request_id"}
            rid = draw(ids.filter(lambda r: r not in taken))
            policy = draw(st.none() | plan_policy(len(nodes), {*taken, rid}))
            return messages.Plan(request_id=rid, nodes=nodes, **kw,
                                 policy=() if policy is None else (policy,))
        return plans()
    return st.builds(cls, **fields)


any_message = st.one_of(*(message_strategy(c) for c in MESSAGE_TYPES))


@pytest.mark.slow  # hundreds of fuzzed messages: the full suite runs it
@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(any_message)
def test_round_trip_every_message(msg: messages.Message) -> None:
    data = encode(msg)
    back = decode(data)
    assert back == msg
    assert type(back) is type(msg)
    assert encode(back) == data


@pytest.mark.parametrize("cls", MESSAGE_TYPES, ids=lambda c: c.KIND)
def test_each_kind_round_trips(cls: type) -> None:
    @settings(max_examples=30, deadline=None)
    @given(message_strategy(cls))
    def check(msg: messages.Message) -> None:
        assert decode(encode(msg), expect=cls) == msg

    check()


@settings(max_examples=500, deadline=None)
@given(st.binary(max_size=300))
def test_random_bytes_never_crash(data: bytes) -> None:
    try:
        msg = decode(data)
    except errors.ProtocolError:
        return
    # Accepted: then it must be a fully valid message that re-encodes to an equal one.
    assert decode(encode(msg)) == msg


def _wire(msg: messages.Message) -> dict:
    return msgpack.unpackb(encode(msg), raw=False)


bad_values = st.one_of(
    st.just(math.nan),
    st.just(math.inf),
    st.just(-math.inf),
    st.none(),
    st.just([1, 2]),
    st.just({"a": 1}),
    st.just(b"bytes"),
    st.just(True),
    st.just("x" * 5000),
    st.just(-1),
)


@pytest.mark.slow  # hundreds of fuzzed messages: the full suite runs it
@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(any_message, st.data())
def test_mutated_messages_rejected(msg: messages.Message, data: st.DataObject) -> None:
    wire = _wire(msg)
    names = [k for k in wire if k not in ("v", "kind")]
    late = {f.name for f in dataclasses.fields(msg) if f.metadata.get("since")}
    op = data.draw(st.sampled_from(["drop", "extra", "retype", "version", "kind"]))
    if op == "drop":  # a field added later (``since``) may be absent: tests/test_plan_protocol.py
        key = data.draw(st.sampled_from(["v", "kind", *(n for n in names if n not in late)]))
        del wire[key]
        expected: type = errors.ProtocolError
    elif op == "extra":
        wire[data.draw(st.sampled_from(["zz", "extra", "X"]))] = 1
        expected = errors.FieldError
    elif op == "retype":
        key = data.draw(st.sampled_from(names))
        value = data.draw(bad_values)
        # Some substitutions are legitimately valid (e.g. True for a bool field): skip those.
        try:
            dataclasses.replace(msg, **{key: value})
        except errors.ProtocolError:
            pass
        else:
            assume(False)
        wire[key] = value
        expected = errors.ProtocolError
    elif op == "version":
        wire["v"] = data.draw(st.sampled_from([0, 2, 99, -1, "1", 1.0, None, True]))
        expected = errors.VersionError
    else:
        wire["kind"] = data.draw(st.sampled_from(["", "Measure", "nope", 3, None]))
        expected = errors.UnknownKindError
    raw = msgpack.packb(wire, use_bin_type=True)
    with pytest.raises(expected):
        decode(raw)


@pytest.mark.slow  # hundreds of fuzzed messages: the full suite runs it
@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(any_message, st.data())
def test_byte_flips_never_crash(msg: messages.Message, data: st.DataObject) -> None:
    raw = bytearray(encode(msg))
    for _ in range(data.draw(st.integers(1, 4))):
        i = data.draw(st.integers(0, len(raw) - 1))
        raw[i] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(1, len(raw)))
    try:
        out = decode(bytes(raw[:cut]))
    except errors.ProtocolError:
        return
    assert decode(encode(out)) == out


def test_each_problem_has_its_own_error() -> None:
    good = _wire(MeasureRequest(request_id="r1", x=1.0, y=2.0))

    def raw(**changes: object) -> bytes:
        w = dict(good)
        for k, v in changes.items():
            if v is KeyError:
                del w[k]
            else:
                w[k] = v
        return msgpack.packb(w, use_bin_type=True)

    with pytest.raises(errors.MalformedError, match="msgpack"):
        decode(b"\xc1garbage")
    with pytest.raises(errors.MalformedError, match="map"):
        decode(msgpack.packb([1, 2, 3]))
    with pytest.raises(errors.MalformedError):
        decode(encode(MeasureRequest(request_id="r1", x=1.0, y=2.0)) + b"\x00")  # trailing bytes
    with pytest.raises(errors.OversizeError):
        decode(b"\x80" * (MAX_MESSAGE_BYTES + 1))
    with pytest.raises(errors.VersionError, match="version 7"):
        decode(raw(v=7))
    with pytest.raises(errors.VersionError, match="missing"):
        decode(raw(v=KeyError))
    with pytest.raises(errors.UnknownKindError, match="unknown"):
        decode(raw(kind="teleport"))
    with pytest.raises(errors.FieldError, match="missing field.*x"):
        decode(raw(x=KeyError))
    with pytest.raises(errors.FieldError, match="measure.y: expected a number"):
        decode(raw(y="3"))
    with pytest.raises(errors.NonFiniteError, match="measure.x"):
        decode(raw(x=math.nan))
    with pytest.raises(errors.NonFiniteError):
        decode(raw(y=-math.inf))
    with pytest.raises(errors.FieldError, match="unexpected field"):
        decode(raw(extra=1))
    with pytest.raises(errors.FieldError, match="motion"):
        decode(raw(motion="teleport"))
    with pytest.raises(errors.FieldError, match="request_id"):
        decode(raw(request_id=""))
    with pytest.raises(errors.FieldError, match="request_id"):
        decode(raw(request_id="a b/c"))
    with pytest.raises(errors.UnknownKindError, match="not expected"):
        decode(encode(Rejection(reason=Reason.OFF_FIELD)), expect=MeasureRequest)
    # ints are accepted for floats and normalized; bools are not numbers
    assert decode(raw(x=3)).x == 3.0
    with pytest.raises(errors.FieldError):
        decode(raw(x=True))
    # every error is a ValueError, so "bad input" handlers catch it
    assert issubclass(errors.ProtocolError, ValueError)


def test_construction_validates() -> None:
    with pytest.raises(errors.NonFiniteError, match="measure.x"):
        MeasureRequest(request_id="r", x=math.nan, y=0.0)
    with pytest.raises(errors.FieldError, match="move_time"):
        Reading(
            request_id="r",
            target_x=0,
            target_y=0,
            x=0,
            y=0,
            value=0,
            joints=(0, 0, 0),
            motors=(0, 0, 0),
            move_time=-1,
            t_received=0,
            t_read=0,
        )
    with pytest.raises(errors.FieldError, match="joints"):
        Reading(
            request_id="r",
            target_x=0,
            target_y=0,
            x=0,
            y=0,
            value=0,
            joints=(0, 0),
            motors=(0, 0, 0),
            move_time=1,
            t_received=0,
            t_read=0,
        )
    with pytest.raises(errors.FieldError, match="more than once"):
        MeasureBatch(points=(Target(request_id="a", x=0, y=0), Target(request_id="a", x=1, y=1)))
    with pytest.raises(errors.FieldError, match="at least"):
        MeasureBatch(points=())
    with pytest.raises(errors.OversizeError):
        MeasureBatch(
            points=tuple(
                Target(request_id=f"r{i}", x=0, y=0) for i in range(messages.MAX_BATCH + 1)
            )
        )


def test_largest_batch_fits() -> None:
    pts = tuple(
        Target(request_id=f"mission-000123-r{i:06d}", x=19.999999, y=29.123456)
        for i in range(messages.MAX_BATCH)
    )
    msg = MeasureBatch(mission="mission-000123", points=pts)
    assert decode(encode(msg)) == msg


def test_sequencer_and_kinds() -> None:
    s = Sequencer("edge/sim/abc123", start=5)
    a = s.stamp(MeasureRequest(request_id="r1", x=1, y=2), mission="m")
    b = s.stamp(Rejection(reason=Reason.STOPPED))
    assert (a.seq, b.seq) == (5, 6) and a.sender == b.sender == "edge/sim/abc123"
    assert a.mission == "m" and a.time > 0
    assert set(KINDS) == {c.KIND for c in MESSAGE_TYPES}
    assert messages.kind_of(encode(a)) == "measure"
    assert messages.kind_of(b"\xc1") is None
    assert messages.request_id_of(msgpack.packb({"request_id": "r9", "x": "bad"})) == "r9"
    assert messages.request_id_of(msgpack.packb({"request_id": "bad id"})) == ""


def test_zbytes_payload_accepted() -> None:
    import zenoh

    msg = MeasureRequest(request_id="r1", x=1, y=2)
    assert decode(zenoh.ZBytes(encode(msg))) == msg


# --------------------------------------------------------------------------- keys


def test_keys_layout() -> None:
    k = keys.keys("bench-1")
    assert k.cmd_measure == "ii/bench-1/cmd/measure"
    assert k.cmd_mission == "ii/bench-1/cmd/mission"
    assert k.cmd_abort == "ii/bench-1/cmd/abort"
    assert k.data_reading == "ii/bench-1/data/reading"
    assert k.data_rejection == "ii/bench-1/data/rejection"
    assert k.status == "ii/bench-1/status"
    assert k.alive_edge == "ii/bench-1/alive/edge"
    assert k.alive_ground == "ii/bench-1/alive/ground"
    assert k.query_journal == "ii/bench-1/query/journal"
    assert k.kinds_for(k.cmd_measure) == (MeasureRequest, MeasureBatch, Plan)
    assert keys.instrument_of(k.status) == "bench-1"


@pytest.mark.parametrize("name", ["", "a/b", "a*", "a$b", "x?y", "a b", "é", "a" * 65, "a#b"])
def test_bad_instrument_names(name: str) -> None:
    with pytest.raises(errors.KeyExprError, match="instrument"):
        keys.keys(name)


def test_key_expressions_are_valid_zenoh() -> None:
    import zenoh

    k = keys.keys("arm_7")
    for attr in (
        "cmd_measure",
        "cmd_mission",
        "cmd_abort",
        "cmd_all",
        "data_reading",
        "data_rejection",
        "data_all",
        "status",
        "alive_edge",
        "alive_ground",
        "query_journal",
    ):
        zenoh.KeyExpr(getattr(k, attr))
    zenoh.KeyExpr(keys.ALL_EDGES_ALIVE)


def test_journal_selector_round_trip() -> None:
    sel = keys.journal_selector("arm", ids=["r1", "r-2"], mission="m.1")
    assert sel == "ii/arm/query/journal?id=r1,r-2;mission=m.1"
    assert keys.parse_journal_parameters(sel.split("?", 1)[1]) == (("r1", "r-2"), "m.1")
    assert keys.parse_journal_parameters("") == ((), None)
    with pytest.raises(errors.KeyExprError, match="unknown parameter"):
        keys.parse_journal_parameters("foo=1")
    with pytest.raises(errors.KeyExprError, match="request id"):
        keys.parse_journal_parameters("id=a b")
    assert ID_PATTERN.fullmatch("abc-1.2:3_4")


@pytest.mark.parametrize(
    "data",
    [
        b"\x91" * 100_000,
        b"\xdf\xff\xff\xff\xff",
        b"\xdd\xff\xff\xff\xff",
        b"\xc7\x01\x05a",
        b"\xd6\xff\x00\x00\x00\x01",
        b"\xa3abc",
        b"\xc0",
    ],
    ids=["deep", "huge-map", "huge-array", "ext", "timestamp", "str", "nil"],
)
def test_hostile_msgpack_is_malformed(data: bytes) -> None:
    with pytest.raises(errors.MalformedError):
        decode(data)


# ------------------------------------------------------------------ strict decoding (issue 16)


def _pack_pairs(pairs: list[tuple[object, object]]) -> bytes:
    """A msgpack map written pair by pair, so that a key may appear twice."""
    p = msgpack.Packer(use_bin_type=True)
    return p.pack_map_header(len(pairs)) + b"".join(p.pack(k) + p.pack(v) for k, v in pairs)


@pytest.mark.slow  # hundreds of fuzzed messages: the full suite runs it
@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(any_message, st.data())
def test_a_duplicate_map_key_is_malformed(msg: messages.Message, data: st.DataObject) -> None:
    """A repeated key (the last one used to win) is rejected, at the top level or nested."""
    pairs = list(_wire(msg).items())
    i = data.draw(st.integers(0, len(pairs) - 1))
    key, value = pairs[i]
    again = data.draw(st.sampled_from([value, 0, "x", 1.5]))
    pairs.insert(data.draw(st.integers(0, len(pairs))), (key, again))
    with pytest.raises(errors.MalformedError, match="duplicate"):
        decode(_pack_pairs(pairs))


def test_a_duplicate_key_inside_a_batch_target_is_malformed() -> None:
    batch = MeasureBatch(points=(Target(request_id="a", x=1, y=2),))
    wire = _wire(batch)
    p = msgpack.Packer(use_bin_type=True)
    point = _pack_pairs([("request_id", "a"), ("x", 1.0), ("x", 19.0), ("y", 2.0)])
    body = b"".join(p.pack(k) + (p.pack_array_header(1) + point if k == "points" else p.pack(v))
                    for k, v in wire.items())
    with pytest.raises(errors.MalformedError, match="duplicate.*'x'"):
        decode(p.pack_map_header(len(wire)) + body)


def _reading(**changes: object) -> dict:
    r = Reading(request_id="r", target_x=1, target_y=2, x=1, y=2, value=0.5, joints=(1, 2, 3),
                motors=(4, 5, 6), move_time=1, t_received=1.7e9, t_read=1.7e9 + 1, time=1.7e9)
    return dict(_wire(r), **changes)


OUT_OF_RANGE = [
    ("time", 1e308), ("time", -1e308), ("time", -1.0), ("time", messages.MAX_TIME + 1),
    ("t_read", 1e300), ("t_received", -5.0),
    ("value", 1e308), ("value", -1e9), ("value", messages.VALUE_RANGE[1] * 1.001),
    ("joints", [0.0, 1e6, 0.0]), ("joints", [-361.0, 0.0, 0.0]),
    ("motors", [0.0, 0.0, 1e12]), ("motors", [-messages.MAX_MOTOR_DEG - 1, 0.0, 0.0]),
]


@pytest.mark.parametrize(("name", "value"), OUT_OF_RANGE)
def test_reading_fields_are_bounded_by_what_the_hardware_can_produce(name: str,
                                                                      value: object) -> None:
    with pytest.raises(errors.FieldError, match=name):
        decode(msgpack.packb(_reading(**{name: value})))


def test_times_of_every_message_are_bounded() -> None:
    wire = _wire(MeasureRequest(request_id="r1", x=1.0, y=2.0))
    for t in (1e308, -1e308, -0.5, 4.2e9):
        with pytest.raises(errors.FieldError, match="measure.time"):
            decode(msgpack.packb(dict(wire, time=t)))
    assert decode(msgpack.packb(dict(wire, time=1.7e9))).time == 1.7e9


@settings(max_examples=300, deadline=None)
@given(st.sampled_from(["time", "t_read", "t_received", "value", "joints", "motors"]),
       st.floats(allow_nan=False, allow_infinity=False), st.integers(0, 2))
def test_out_of_range_readings_never_decode(name: str, x: float, i: int) -> None:
    lo, hi = {"time": (0.0, messages.MAX_TIME), "t_read": (0.0, messages.MAX_TIME),
              "t_received": (0.0, messages.MAX_TIME), "value": messages.VALUE_RANGE,
              "joints": (-messages.MAX_JOINT_DEG, messages.MAX_JOINT_DEG),
              "motors": (-messages.MAX_MOTOR_DEG, messages.MAX_MOTOR_DEG)}[name]
    assume(not lo <= x <= hi)
    w = _reading()
    if name in ("joints", "motors"):
        v = list(w[name])
        v[i] = x
        w[name] = v
    else:
        w[name] = x
    with pytest.raises(errors.FieldError):
        decode(msgpack.packb(w))
