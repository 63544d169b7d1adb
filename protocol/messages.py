"""The messages exchanged between ground and edge, and their strict msgpack codec.

Every message is a frozen, keyword-only dataclass.  On the wire it is one msgpack map holding
``v`` (protocol version, :data:`PROTOCOL_VERSION`), ``kind`` (see :data:`KINDS`) and every field of
the dataclass by name, including the common envelope:

* ``mission`` -- mission id (``""`` when the message belongs to no mission);
* ``seq`` -- the sender's sequence number (increases by one per message of that sender);
* ``sender`` -- the sender's name (an edge uses ``edge/<instrument>/<boot-token>``);
* ``time`` -- sender's wall clock when sending, in seconds since the Unix epoch.

Commands (:class:`MeasureRequest`, :class:`MeasureBatch` targets, :class:`MissionStart`,
:class:`MissionStop`, :class:`Abort`, :class:`Reset`) carry a unique ``request_id``.

Lengths are in cm, angles in degrees, durations in seconds, times in Unix seconds.

:func:`encode` turns a message into bytes; :func:`decode` turns bytes into a message and is strict:
garbage bytes, oversize payloads, a map with a key written twice, an unknown version or kind, a
missing, extra or mistyped field, NaN or infinite numbers and numbers outside their documented
range each raise one :class:`~protocol.errors.ProtocolError` subclass whose message names the
problem.  Construction validates the same way, so no invalid message can be encoded.

Ranges (what the hardware can produce; see the constants): every time (``time``,
``t_received``, ``t_read``) within ``[0, MAX_TIME]`` (0 = not stamped); a reading's ``value``
within :data:`VALUE_RANGE`; its ``joints`` within +-:data:`MAX_JOINT_DEG` and ``motors`` within
+-:data:`MAX_MOTOR_DEG`.
"""

from __future__ import annotations

import base64
import binascii
import dataclasses
import math
import re
import threading
import time as _time
import typing
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any, ClassVar, TypeVar

import msgpack

from protocol.errors import (
    DuplicateKeyError,
    FieldError,
    MalformedError,
    NonFiniteError,
    OversizeError,
    ProtocolError,
    UnknownKindError,
    VersionError,
)

PROTOCOL_VERSION = 1
"""The protocol version this code writes and the only one it reads."""

MAX_MESSAGE_BYTES = 256 * 1024
"""Largest encoded message accepted by :func:`decode` (and produced by :func:`encode`), bytes."""

MAX_BATCH = 1024
"""Most targets in one :class:`MeasureBatch`."""

MAX_PLAN_NODES = 512
"""Most nodes in one :class:`Plan` (a ternary tree 5 levels deep has 121; binary 8 deep, 255)."""

MAX_PLAN_CLASSES = 8
"""Most outcome classes of one planned reading (``len(bounds) + 1``)."""

MAX_POLICY_READINGS = 64
"""Most readings a :class:`PlanPolicy` lets the edge take below its plan's tree."""

MAX_POLICY_SAMPLES = 4096
"""Most hypotheses (samples) in one :class:`PlanPolicy`."""

MAX_POLICY_COLUMNS = 512
"""Most columns of one :class:`PlanPolicy`: its plan's tree nodes plus its candidate points."""

BASE64_PATTERN = re.compile(r"[A-Za-z0-9+/]*={0,2}")
"""Standard base64 (RFC 4648, section 4) with its padding."""

MAX_ID_LEN = 128
"""Longest request id, mission id or sender name, characters."""

MAX_TEXT_LEN = 2000
"""Longest free-text field (human-readable messages), characters."""

ID_PATTERN = re.compile(r"[A-Za-z0-9_.:\-]+")
"""Characters allowed in request ids and mission ids (safe inside Zenoh selector parameters)."""

SENDER_PATTERN = re.compile(r"[A-Za-z0-9_.:/\-]+")
"""Characters allowed in sender names."""

MAX_SEQ = 2**63 - 1

MAX_TIME = 4102444800.0
"""Latest time accepted in any time field, Unix s (2100-01-01T00:00:00Z); the earliest is 0
(an unstamped message).  Bounds ``time``, ``t_received`` and ``t_read``."""

VALUE_RANGE = (-1024.0, 2048.0)
"""Range of a reading's ``value``, sensor units.  The NXT light sensor reads a raw 10-bit value,
0..1023, which the NXT driver scales (by 1/1023 by default, so 0..1); the range keeps one whole
raw range of margin below and above it for other scales and for simulated levels plus noise."""

MAX_JOINT_DEG = 360.0
"""Largest joint angle magnitude in a reading, deg: one full turn either way (the arm's own
limits, ``protocol.kinematics.ArmGeometry``, are tighter; the defaults stay within +-170)."""

MAX_MOTOR_DEG = 36000.0
"""Largest motor rotation from home in a reading, deg of motor shaft: 100 turns, i.e. two full
turns of a joint through a gear ratio of 50 (the default ratios are 7, 5 and 5)."""


class Reason(StrEnum):
    """Machine-readable reason of a :class:`Rejection`."""

    OFF_FIELD = "off_field"  # target outside the field rectangle
    OUT_OF_REACH = "out_of_reach"  # target beyond what the arm's links can reach
    JOINT_LIMIT = "joint_limit"  # reachable only by exceeding a joint limit
    MALFORMED = "malformed"  # the command could not be decoded (garbage, bad field, NaN, ...)
    BAD_VERSION = "bad_version"  # protocol version not spoken by the edge
    OVERSIZE = "oversize"  # payload too large
    UNEXPECTED_KIND = "unexpected_kind"  # a valid message sent on the wrong key
    DUPLICATE_CONFLICT = "duplicate_conflict"  # request id reused with a different target
    ABORTED = "aborted"  # accepted, then dropped by an abort before it ran
    STOPPED = "stopped"  # emergency stop is latched; send Reset first
    QUEUE_FULL = "queue_full"  # too many requests waiting
    BRICK_TIMEOUT = "brick_timeout"  # the arm's controller did not answer in time (retried)
    BRICK_DISCONNECTED = "brick_disconnected"  # the arm's controller is unreachable (retried)
    MOTOR_STALLED = "motor_stalled"  # a motor did not turn as driven (retried)
    LOW_BATTERY = "low_battery"  # the arm's battery is too low to move (retried)
    BRICK_ERROR = "brick_error"  # the arm's controller refused a command (error status)
    DRIVER_ERROR = "driver_error"  # the arm or sensor failed while executing
    STORAGE_ERROR = "storage_error"  # the edge could not write its journal (disk full?); it
    # keeps the request and answers it once a write succeeds: not final, wait (or retry)
    STALE_PLAN = "stale_plan"  # a plan whose version is not above the mission's accepted plan
    PLAN_CANCELLED = "plan_cancelled"  # a planned node dropped by a newer plan before it started
    LEASE_HELD = "lease_held"  # another ground holds the instrument's lease (the message names
    # it); final for this sender until the lease expires or is released (see edge.lease)


class EdgeState(StrEnum):
    """State of an edge process, reported in :class:`Status`."""

    STARTING = "starting"
    IDLE = "idle"
    BUSY = "busy"
    STOPPED = "stopped"  # emergency stop latched
    STOPPING = "stopping"  # shutting down
    UNHEALTHY = "unhealthy"  # its journal cannot be written (disk full?); requests wait


class Motion(StrEnum):
    """How the arm reaches a target.

    ``home``: home -> target -> read -> home, as in the paper.  ``direct``: from wherever the arm
    is straight to the target, read, and stay there (for cost-aware inquiry).
    """

    HOME = "home"
    DIRECT = "direct"


def _meta(default: Any = dataclasses.MISSING, **constraints: Any) -> Any:
    """A dataclass field with validation constraints in its metadata."""
    if default is dataclasses.MISSING:
        return field(metadata=constraints)
    return field(default=default, metadata=constraints)


# --------------------------------------------------------------------------- validation


def _check_str(where: str, value: Any, meta: dict) -> str:
    if not isinstance(value, str):
        raise FieldError(f"{where}: expected a string, got {type(value).__name__}")
    limit = meta.get("max_len", MAX_ID_LEN)
    if len(value) > limit:
        raise OversizeError(f"{where}: string of {len(value)} characters exceeds {limit}")
    if not value and not meta.get("empty", True):
        raise FieldError(f"{where}: must not be empty")
    pattern = meta.get("pattern")
    if value and pattern is not None and not pattern.fullmatch(value):
        raise FieldError(f"{where}: {value[:40]!r} has characters outside {pattern.pattern}")
    return value


def _check_float(where: str, value: Any, meta: dict) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise FieldError(f"{where}: expected a number, got {type(value).__name__}")
    try:
        value = float(value)
    except OverflowError:
        raise NonFiniteError(f"{where}: integer too large for a float") from None
    if not math.isfinite(value):
        raise NonFiniteError(f"{where}: {value} is not finite")
    if "min" in meta and value < meta["min"]:
        raise FieldError(f"{where}: {value} is below the minimum {meta['min']}")
    if "max" in meta and value > meta["max"]:
        raise FieldError(f"{where}: {value} is above the maximum {meta['max']}")
    return value


def _check_int(where: str, value: Any, meta: dict) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise FieldError(f"{where}: expected an integer, got {type(value).__name__}")
    lo = meta.get("min", 0)
    hi = meta.get("max", MAX_SEQ)
    if not lo <= value <= hi:
        raise FieldError(f"{where}: {value} outside [{lo}, {hi}]")
    return value


def _check_bool(where: str, value: Any, meta: dict) -> bool:
    if not isinstance(value, bool):
        raise FieldError(f"{where}: expected true/false, got {type(value).__name__}")
    return value


def _check_enum(where: str, value: Any, enum: type[StrEnum]) -> StrEnum:
    if not isinstance(value, str):
        raise FieldError(f"{where}: expected a string, got {type(value).__name__}")
    try:
        return enum(value)
    except ValueError:
        allowed = ", ".join(e.value for e in enum)
        raise FieldError(f"{where}: {value[:40]!r} is not one of {allowed}") from None


def _check_value(where: str, tp: Any, value: Any, meta: dict) -> Any:
    """Validate (and normalize) one value against the type annotation ``tp``."""
    if tp is str:
        return _check_str(where, value, meta)
    if tp is float:
        return _check_float(where, value, meta)
    if tp is bool:
        return _check_bool(where, value, meta)
    if tp is int:
        return _check_int(where, value, meta)
    if isinstance(tp, type) and issubclass(tp, StrEnum):
        return _check_enum(where, value, tp)
    if isinstance(tp, type) and dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, dict):
            raise FieldError(f"{where}: expected a map, got {type(value).__name__}")
        return _from_fields(tp, value, where)
    if typing.get_origin(tp) is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, list | tuple):
            raise FieldError(f"{where}: expected an array, got {type(value).__name__}")
        if len(args) == 2 and args[1] is Ellipsis:
            limit = meta.get("max_len", MAX_BATCH)
            if len(value) > limit:
                raise OversizeError(f"{where}: {len(value)} items exceed the limit {limit}")
            if len(value) < meta.get("min_len", 0):
                raise FieldError(f"{where}: needs at least {meta['min_len']} item(s)")
            item = {k: v for k, v in meta.items() if k not in ("min_len", "max_len", "since")}
            return tuple(_check_value(f"{where}[{i}]", args[0], v, item)
                         for i, v in enumerate(value))
        if len(value) != len(args):
            raise FieldError(f"{where}: expected {len(args)} items, got {len(value)}")
        pairs = enumerate(zip(args, value, strict=True))
        return tuple(_check_value(f"{where}[{i}]", a, v, meta) for i, (a, v) in pairs)
    raise TypeError(f"{where}: unsupported field type {tp!r}")  # pragma: no cover - programming


_HINTS: dict[type, dict[str, Any]] = {}


def _hints(cls: type) -> dict[str, Any]:
    if cls not in _HINTS:
        _HINTS[cls] = typing.get_type_hints(cls)
    return _HINTS[cls]


def _validate(obj: Any) -> None:
    """Validate every field of a message dataclass in place (normalizing ints to floats etc.)."""
    cls = type(obj)
    hints = _hints(cls)
    name = getattr(cls, "KIND", cls.__name__)
    for f in dataclasses.fields(obj):
        value = _check_value(f"{name}.{f.name}", hints[f.name], getattr(obj, f.name), f.metadata)
        object.__setattr__(obj, f.name, value)
    extra = getattr(obj, "_extra_checks", None)
    if extra is not None:
        extra()


def _from_fields(cls: type, data: dict, where: str) -> Any:
    """Build a dataclass ``cls`` from a map that must hold exactly its fields.

    A field added after protocol version 1 first shipped is marked ``since`` in its metadata: a
    peer that predates it omits it, and the field then takes its default.  Every other field is
    required.
    """
    fields = dataclasses.fields(cls)
    names = [f.name for f in fields]
    late = {f.name for f in fields if f.metadata.get("since")}
    missing = [n for n in names if n not in data and n not in late]
    if missing:
        raise FieldError(f"{where}: missing field(s) {', '.join(missing)}")
    extra = [str(k)[:40] for k in data if k not in names]
    if extra:
        raise FieldError(f"{where}: unexpected field(s) {', '.join(extra)}")
    return cls(**{n: data[n] for n in names if n in data})


def _to_wire(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _to_wire(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, tuple):
        return [_to_wire(v) for v in value]
    if isinstance(value, StrEnum):
        return value.value
    return value


# --------------------------------------------------------------------------- messages

_ID = {"pattern": ID_PATTERN, "empty": False}
_MISSION = {"pattern": ID_PATTERN, "empty": True}


@dataclass(frozen=True, kw_only=True)
class Target:
    """One target of a batch: its own request id and the point (x, y) in field cm."""

    request_id: str = _meta(**_ID)
    x: float
    y: float

    def __post_init__(self) -> None:
        _validate(self)


@dataclass(frozen=True, kw_only=True)
class Message:
    """Common envelope of every message (see the module docstring)."""

    KIND: ClassVar[str] = ""

    mission: str = _meta("", **_MISSION)
    seq: int = _meta(0)
    sender: str = _meta("", pattern=SENDER_PATTERN)
    time: float = _meta(0.0, min=0.0, max=MAX_TIME)

    def __post_init__(self) -> None:
        _validate(self)

    @property
    def kind(self) -> str:
        """The wire ``kind`` of this message."""
        return self.KIND


@dataclass(frozen=True, kw_only=True)
class MeasureRequest(Message):
    """Ground -> edge: move the sensor over (x, y) [cm, field frame] and take one reading."""

    KIND: ClassVar[str] = "measure"

    request_id: str = _meta(**_ID)
    x: float
    y: float
    motion: Motion = Motion.HOME

    def targets(self) -> tuple[Target, ...]:
        """This request as a one-target batch."""
        return (Target(request_id=self.request_id, x=self.x, y=self.y),)


@dataclass(frozen=True, kw_only=True)
class MeasureBatch(Message):
    """Ground -> edge: several targets, executed in order, each answered on its own."""

    KIND: ClassVar[str] = "measure_batch"

    points: tuple[Target, ...] = _meta(min_len=1, max_len=MAX_BATCH)
    motion: Motion = Motion.HOME

    def _extra_checks(self) -> None:
        ids = [t.request_id for t in self.points]
        if len(set(ids)) != len(ids):
            dup = next(i for i in ids if ids.count(i) > 1)
            raise FieldError(f"{self.KIND}.points: request id {dup!r} appears more than once")

    def targets(self) -> tuple[Target, ...]:
        """The batch's targets, in execution order."""
        return self.points


@dataclass(frozen=True, kw_only=True)
class Reading(Message):
    """Edge -> ground: the answer to one measure request.

    ``target_x, target_y``: requested point (cm).  ``x, y``: point actually reached according to
    forward kinematics of the commanded joint angles (cm).  ``value``: sensor reading (sensor
    units).  ``joints``: base, elbow, wrist angles (deg).  ``motors``: rotations commanded to the
    base, elbow and wrist motors from home (deg).  ``move_time``: arm travel time for this
    reading (s, including the return home for ``motion=home``).  ``t_received``, ``t_read``:
    edge wall clock when the request was accepted and when the sensor was read (Unix s).
    Ranges of ``value``, ``joints``, ``motors`` and the times: see the module docstring.
    ``replay``: true when this is a repeat answered from the journal (no new move).
    ``plan_version``: the :class:`Plan` version whose node this reading answers (0: a plain
    :class:`MeasureRequest` or batch target); optional on the wire (added with plans).
    """

    KIND: ClassVar[str] = "reading"

    request_id: str = _meta(**_ID)
    target_x: float
    target_y: float
    x: float
    y: float
    value: float = _meta(min=VALUE_RANGE[0], max=VALUE_RANGE[1])
    joints: tuple[float, float, float] = _meta(min=-MAX_JOINT_DEG, max=MAX_JOINT_DEG)
    motors: tuple[float, float, float] = _meta(min=-MAX_MOTOR_DEG, max=MAX_MOTOR_DEG)
    move_time: float = _meta(min=0.0)
    t_received: float = _meta(min=0.0, max=MAX_TIME)
    t_read: float = _meta(min=0.0, max=MAX_TIME)
    motion: Motion = Motion.HOME
    replay: bool = False
    plan_version: int = _meta(0, min=0, since=2)


@dataclass(frozen=True, kw_only=True)
class Rejection(Message):
    """Edge -> ground: a command refused (``request_id`` is ``""`` if it could not be read)."""

    KIND: ClassVar[str] = "rejection"

    request_id: str = _meta("", pattern=ID_PATTERN)
    reason: Reason
    message: str = _meta("", max_len=MAX_TEXT_LEN)
    replay: bool = False


@dataclass(frozen=True, kw_only=True)
class Status(Message):
    """Edge -> ground heartbeat: state, requests waiting, last request done, readings taken."""

    KIND: ClassVar[str] = "status"

    state: EdgeState
    queue_depth: int = 0
    last_request_id: str = _meta("", pattern=ID_PATTERN)
    n_done: int = 0
    driver: str = _meta("", pattern=SENDER_PATTERN)


@dataclass(frozen=True, kw_only=True)
class MissionStart(Message):
    """Ground -> edge: a mission (``mission`` id) begins; clears any previous abort."""

    KIND: ClassVar[str] = "mission_start"

    request_id: str = _meta(**_ID)
    note: str = _meta("", max_len=MAX_TEXT_LEN)


@dataclass(frozen=True, kw_only=True)
class MissionStop(Message):
    """Ground -> edge: the mission ended normally; the arm goes home."""

    KIND: ClassVar[str] = "mission_stop"

    request_id: str = _meta(**_ID)


@dataclass(frozen=True, kw_only=True)
class Abort(Message):
    """Ground -> edge: drop the queued requests of ``mission`` (all missions if ``""``).

    ``emergency=True`` also stops the motors at once and latches the STOPPED state: every command
    is then rejected with reason ``stopped`` until a :class:`Reset`.
    """

    KIND: ClassVar[str] = "abort"

    request_id: str = _meta(**_ID)
    emergency: bool = False
    message: str = _meta("", max_len=MAX_TEXT_LEN)


@dataclass(frozen=True, kw_only=True)
class Reset(Message):
    """Ground -> edge: clear a latched emergency stop; the arm re-homes."""

    KIND: ClassVar[str] = "reset"

    request_id: str = _meta(**_ID)


@dataclass(frozen=True, kw_only=True)
class PlanNode:
    """One node of a :class:`Plan`: a reading to take if the walk reaches it.

    ``request_id``: the node's id, a request id like any other (at most one reading per id).
    ``x, y``: the point (cm, field frame).  ``parent``: index of the parent node in the plan's
    ``nodes`` (-1 for the root, which is ``nodes[0]``; a parent always comes before its
    children).  ``branch``: the outcome class of the parent's reading that leads here.
    ``bounds``: ascending class boundaries of this node's own reading (sensor units): the reading
    ``v`` falls in class ``c`` = the number of bounds ``<= v`` (:func:`protocol.plans.class_of`);
    ``()`` for a leaf that has no children.
    """

    request_id: str = _meta(**_ID)
    x: float
    y: float
    parent: int = _meta(-1, min=-1, max=MAX_PLAN_NODES - 1)
    branch: int = _meta(0, min=0, max=MAX_PLAN_CLASSES - 1)
    bounds: tuple[float, ...] = _meta((), max_len=MAX_PLAN_CLASSES - 1,
                                      min=VALUE_RANGE[0], max=VALUE_RANGE[1])

    def __post_init__(self) -> None:
        _validate(self)


@dataclass(frozen=True, kw_only=True)
class PlanPolicy:
    """The walk below a :class:`Plan`'s tree, chosen by the edge from the ground's hypotheses.

    A tree that holds every outcome of ``k`` readings of maximum entropy holds ``2^k`` nodes; a
    policy holds the answers to all of them in ``samples`` x columns bits.  ``samples``
    equally weighted hypotheses of the plan root's posterior each predict the class of the
    reading (0 below ``bound``, 1 at or above it) at every *column*: the plan's tree nodes first
    (column ``i`` = node ``i``), then the candidate ``points`` (``x0, y0, x1, y1, ...`` cm).
    ``classes`` holds the predictions, base64 of the columns one after another, each
    ``ceil(samples / 8)`` bytes with hypothesis ``s`` at bit ``s % 8`` of byte ``s // 8``.

    When the walk leaves the tree, the edge keeps the hypotheses whose classes agree with every
    reading of the walk and reads the candidate whose classes split them most evenly, then goes
    on so, one id of ``ids`` per reading, until the ids are used up, fewer than ``min_alive``
    hypotheses agree, or no candidate splits them (:func:`protocol.plans.expand`, the rule edge
    and ground share).  Each such reading is a greedy maximum-entropy choice conditioned
    exactly on the walk's readings, as the tree's nodes are, made by the edge at the moment it
    needs it.
    """

    ids: tuple[str, ...] = _meta(min_len=1, max_len=MAX_POLICY_READINGS, **_ID)
    points: tuple[float, ...] = _meta(min_len=2, max_len=2 * MAX_POLICY_COLUMNS)
    samples: int = _meta(min=1, max=MAX_POLICY_SAMPLES)
    classes: str = _meta(pattern=BASE64_PATTERN,
                         max_len=4 * ((MAX_POLICY_COLUMNS * MAX_POLICY_SAMPLES // 8 + 2) // 3))
    bound: float = _meta(min=VALUE_RANGE[0], max=VALUE_RANGE[1])
    min_alive: int = _meta(1, min=1, max=MAX_POLICY_SAMPLES)

    def __post_init__(self) -> None:
        _validate(self)

    def _extra_checks(self) -> None:
        if len(self.points) % 2:
            raise FieldError(f"policy.points: {len(self.points)} numbers are not x, y pairs")
        if len(set(self.ids)) != len(self.ids):
            dup = next(i for i in self.ids if self.ids.count(i) > 1)
            raise FieldError(f"policy.ids: request id {dup!r} appears more than once")
        if self.min_alive > self.samples:
            raise FieldError(f"policy.min_alive: {self.min_alive} is above the "
                             f"{self.samples} samples")

    @property
    def columns_bytes(self) -> int:
        """Bytes of one column of ``classes``."""
        return (self.samples + 7) // 8


@dataclass(frozen=True, kw_only=True)
class Plan(Message):
    """Ground -> edge: a contingent plan, the tree of the next readings for each outcome.

    The edge walks it by itself (:func:`protocol.plans.next_node`): from the root, past every
    node it has already read (following the child of that reading's class), to the first node
    not yet read, which it executes; it waits when the walk leaves the tree.  ``version``
    increases with every plan of a mission; a plan whose version is not above the accepted one
    is stale and rejected (:attr:`Reason.STALE_PLAN`), and an accepted plan replaces the previous
    one: its nodes not yet started are dropped.  ``request_id`` names the plan itself.
    """

    KIND: ClassVar[str] = "plan"

    request_id: str = _meta(**_ID)
    version: int = _meta(min=1)
    nodes: tuple[PlanNode, ...] = _meta(min_len=1, max_len=MAX_PLAN_NODES)
    motion: Motion = Motion.HOME
    policy: tuple[PlanPolicy, ...] = _meta((), max_len=1, since=3)

    def _extra_checks(self) -> None:
        ids = [n.request_id for n in self.nodes]
        if self.policy:
            self._check_policy(self.policy[0], ids)
        if len(set(ids)) != len(ids) or self.request_id in ids:
            dup = next((i for i in ids if ids.count(i) > 1), self.request_id)
            raise FieldError(f"{self.KIND}.nodes: request id {dup!r} appears more than once")
        taken: set[tuple[int, int]] = set()
        for i, node in enumerate(self.nodes):
            where = f"{self.KIND}.nodes[{i}]"
            if list(node.bounds) != sorted(node.bounds):
                raise FieldError(f"{where}.bounds: must be ascending")
            if i == 0:
                if node.parent != -1:
                    raise FieldError(f"{where}.parent: the root (node 0) must have parent -1")
                continue
            if not 0 <= node.parent < i:
                raise FieldError(f"{where}.parent: {node.parent} is not an earlier node "
                                 f"(0..{i - 1})")
            classes = len(self.nodes[node.parent].bounds) + 1
            if len(self.nodes[node.parent].bounds) == 0 or node.branch >= classes:
                raise FieldError(f"{where}.branch: {node.branch} is not a class of node "
                                 f"{node.parent} (it has {classes - 1} bound(s))")
            if (node.parent, node.branch) in taken:
                raise FieldError(f"{where}: node {node.parent} already has a child for class "
                                 f"{node.branch}")
            taken.add((node.parent, node.branch))

    def _check_policy(self, pol: PlanPolicy, ids: list[str]) -> None:
        clash = next((i for i in pol.ids if i in ids or i == self.request_id), None)
        if clash is not None:
            raise FieldError(f"{self.KIND}.policy.ids: request id {clash!r} is also a node's "
                             "or the plan's")
        if len(self.nodes) + len(pol.ids) > MAX_PLAN_NODES:
            raise OversizeError(f"{self.KIND}.policy: {len(self.nodes)} nodes and "
                                f"{len(pol.ids)} policy readings exceed {MAX_PLAN_NODES}")
        columns = len(self.nodes) + len(pol.points) // 2
        if columns > MAX_POLICY_COLUMNS:
            raise OversizeError(f"{self.KIND}.policy: {columns} columns exceed "
                                f"{MAX_POLICY_COLUMNS}")
        want = columns * pol.columns_bytes
        if len(pol.classes) != 4 * ((want + 2) // 3):
            raise FieldError(f"{self.KIND}.policy.classes: {len(pol.classes)} base64 "
                             f"characters, not the {4 * ((want + 2) // 3)} of {columns} "
                             f"columns of {pol.samples} samples")
        try:
            raw = base64.b64decode(pol.classes, validate=True)
        except (binascii.Error, ValueError):
            raise FieldError(f"{self.KIND}.policy.classes: not valid base64") from None
        if len(raw) != want:
            raise FieldError(f"{self.KIND}.policy.classes: {len(raw)} bytes, not {want}")


@dataclass(frozen=True, kw_only=True)
class LeaseRequest(Message):
    """Ground -> edge (the payload of a query on ``ii/<i>/query/lease``): ask for, renew or
    (``release=True``) give back the instrument's lease for ``mission``.  The envelope's
    ``sender`` is the ground asking (the would-be holder)."""

    KIND: ClassVar[str] = "lease_request"

    request_id: str = _meta(**_ID)
    release: bool = False


@dataclass(frozen=True, kw_only=True)
class Lease(Message):
    """Edge -> ground (the reply to a :class:`LeaseRequest`): who holds the lease now.

    ``granted``: the asking ground holds it (after this request; false for a release).
    ``holder``: the ground holding it (``""``: nobody); ``holder_mission``: the mission it was
    granted for.  ``ttl_s``: seconds until it expires without renewal (edge clock);
    ``lease_s``: the edge's lease time, s.  ``epoch``: grant number, +1 each time the lease
    passes to a ground (journaled: a restarted edge goes on counting).
    """

    KIND: ClassVar[str] = "lease"

    request_id: str = _meta(**_ID)
    granted: bool
    holder: str = _meta("", pattern=SENDER_PATTERN)
    holder_mission: str = _meta("", **_MISSION)
    ttl_s: float = _meta(0.0, min=0.0, max=86400.0)
    lease_s: float = _meta(min=0.0, max=86400.0)
    epoch: int = 0
    message: str = _meta("", max_len=MAX_TEXT_LEN)


MESSAGE_TYPES: tuple[type[Message], ...] = (
    MeasureRequest,
    MeasureBatch,
    Reading,
    Rejection,
    Status,
    MissionStart,
    MissionStop,
    Abort,
    Reset,
    Plan,
    LeaseRequest,
    Lease,
)
KINDS: dict[str, type[Message]] = {cls.KIND: cls for cls in MESSAGE_TYPES}
"""Wire kind -> message class."""

COMMAND_TYPES: tuple[type[Message], ...] = (
    MeasureRequest,
    MeasureBatch,
    Plan,
    MissionStart,
    MissionStop,
    Abort,
    Reset,
)

M = TypeVar("M", bound=Message)


# --------------------------------------------------------------------------- codec


def encode(msg: Message) -> bytes:
    """Serialize ``msg`` to msgpack bytes (``v`` and ``kind`` first, then its fields).

    Raises :class:`OversizeError` if the result exceeds :data:`MAX_MESSAGE_BYTES`.
    """
    if not isinstance(msg, Message) or type(msg) not in MESSAGE_TYPES:
        raise TypeError(f"encode: not a protocol message: {type(msg).__name__}")
    wire = {"v": PROTOCOL_VERSION, "kind": msg.KIND}
    wire.update(_to_wire(msg))
    data = msgpack.packb(wire, use_bin_type=True)
    if len(data) > MAX_MESSAGE_BYTES:
        raise OversizeError(f"{msg.KIND}: encoded size {len(data)} exceeds {MAX_MESSAGE_BYTES} B")
    return data


def _as_bytes(data: Any) -> bytes:
    if isinstance(data, bytes):
        return data
    if isinstance(data, bytearray | memoryview):
        return bytes(data)
    to_bytes = getattr(data, "to_bytes", None)  # zenoh.ZBytes
    if callable(to_bytes):
        out = to_bytes()
        if isinstance(out, bytes):
            return out
    raise MalformedError(f"payload: expected bytes, got {type(data).__name__}")


def _unique_map(pairs: list[tuple[Any, Any]]) -> dict:
    """A decoded msgpack map, refusing a key written twice (msgpack itself lets the last win)."""
    out = dict(pairs)
    if len(out) != len(pairs):
        seen: set = set()
        for key, _ in pairs:
            if key in seen:
                raise DuplicateKeyError(f"payload: duplicate map key {str(key)[:40]!r}")
            seen.add(key)
    return out


def decode(data: Any, expect: type[M] | tuple[type[Message], ...] | None = None) -> Message:
    """Parse msgpack bytes into a message, strictly.

    ``data`` may be ``bytes``, ``bytearray``, ``memoryview`` or a ``zenoh.ZBytes``.  ``expect``
    restricts the accepted classes (a message of another kind raises
    :class:`UnknownKindError`).  Every failure raises exactly one :class:`ProtocolError`
    subclass: :class:`MalformedError` (:class:`DuplicateKeyError` for a map key written twice),
    :class:`OversizeError`, :class:`VersionError`, :class:`UnknownKindError`,
    :class:`FieldError` or :class:`NonFiniteError`.
    """
    raw = _as_bytes(data)
    if len(raw) > MAX_MESSAGE_BYTES:
        raise OversizeError(f"payload: {len(raw)} bytes exceed {MAX_MESSAGE_BYTES}")
    if not raw:
        raise MalformedError("payload: empty")
    try:
        wire = msgpack.unpackb(
            raw, raw=False, strict_map_key=True, use_list=True, object_pairs_hook=_unique_map
        )
    except DuplicateKeyError:
        raise
    except Exception as exc:  # msgpack raises many types (ExtraData, FormatError, ValueError...)
        raise MalformedError(f"payload: not valid msgpack ({type(exc).__name__}: {exc})") from None
    if not isinstance(wire, dict):
        raise MalformedError(f"payload: expected a msgpack map, got {type(wire).__name__}")
    if "v" not in wire:
        raise VersionError("payload: missing protocol version 'v'")
    version = wire["v"]
    if isinstance(version, bool) or not isinstance(version, int):
        raise VersionError(f"payload: version 'v' must be an integer, got {type(version).__name__}")
    if version != PROTOCOL_VERSION:
        raise VersionError(
            f"payload: protocol version {version} not supported (this side speaks "
            f"{PROTOCOL_VERSION})"
        )
    kind = wire.get("kind")
    if kind is None:
        raise UnknownKindError("payload: missing message 'kind'")
    if not isinstance(kind, str):
        raise UnknownKindError(f"payload: 'kind' must be a string, got {type(kind).__name__}")
    cls = KINDS.get(kind)
    if cls is None:
        raise UnknownKindError(f"payload: unknown message kind {kind[:40]!r}")
    if expect is not None:
        allowed = expect if isinstance(expect, tuple) else (expect,)
        if cls not in allowed:
            names = ", ".join(c.KIND for c in allowed)
            raise UnknownKindError(f"payload: kind {kind!r} not expected here (expected {names})")
    body = {k: v for k, v in wire.items() if k not in ("v", "kind")}
    try:
        return _from_fields(cls, body, kind)
    except ProtocolError:
        raise
    except (TypeError, ValueError) as exc:  # defensive: never leak another exception type
        raise FieldError(f"{kind}: {exc}") from None


def kind_of(data: Any) -> str | None:
    """Best-effort ``kind`` of a payload without validating it (``None`` if unreadable)."""
    try:
        wire = msgpack.unpackb(_as_bytes(data)[:MAX_MESSAGE_BYTES], raw=False)
    except Exception:
        return None
    if isinstance(wire, dict) and isinstance(wire.get("kind"), str):
        return wire["kind"]
    return None


def request_id_of(data: Any) -> str:
    """Best-effort request id of a payload that may fail to decode (``""`` if none is usable).

    Used to address a :class:`Rejection` for a malformed command to the request it came from.
    """
    try:
        wire = msgpack.unpackb(_as_bytes(data)[:MAX_MESSAGE_BYTES], raw=False)
    except Exception:
        return ""
    rid = wire.get("request_id") if isinstance(wire, dict) else None
    if isinstance(rid, str) and len(rid) <= MAX_ID_LEN and ID_PATTERN.fullmatch(rid):
        return rid
    return ""


class Sequencer:
    """Stamps outgoing messages with this sender's name, the next ``seq`` and the wall time.

    Thread-safe; ``seq`` starts at ``start``.
    """

    def __init__(self, sender: str, start: int = 0) -> None:
        _check_str("sender", sender, {"pattern": SENDER_PATTERN})
        self.sender = sender
        self._next = _check_int("start", start, {})
        self._lock = threading.Lock()

    @property
    def next_seq(self) -> int:
        """The ``seq`` the next stamped message will get."""
        return self._next

    def stamp(self, msg: M, *, mission: str | None = None) -> M:
        """Return a copy of ``msg`` with sender, seq, time (and optionally mission) set."""
        with self._lock:
            seq = self._next
            self._next += 1
        changes: dict[str, Any] = {"sender": self.sender, "seq": seq, "time": _time.time()}
        if mission is not None:
            changes["mission"] = mission
        return dataclasses.replace(msg, **changes)
