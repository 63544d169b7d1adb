"""Messages and Zenoh key expressions shared by edge and ground.

This package imports neither ``edge`` nor ``ground`` (nor ``sim``): both sides depend on it.

* :mod:`protocol.messages` -- message dataclasses, :func:`encode`, strict :func:`decode`.
* :mod:`protocol.keys` -- every Zenoh key expression (``protocol.keys.keys(name)``),
  instrument-name validation.
* :mod:`protocol.plans` -- walking a contingent plan (the rule edge and ground share).
* :mod:`protocol.errors` -- the typed :class:`ProtocolError` family.
"""

from protocol.errors import (
    FieldError,
    KeyExprError,
    MalformedError,
    NonFiniteError,
    OversizeError,
    ProtocolError,
    UnknownKindError,
    VersionError,
)
from protocol.keys import Keys, validate_instrument
from protocol.messages import (
    KINDS,
    MAX_BATCH,
    MAX_MESSAGE_BYTES,
    MAX_PLAN_NODES,
    MESSAGE_TYPES,
    PROTOCOL_VERSION,
    Abort,
    EdgeState,
    Lease,
    LeaseRequest,
    MeasureBatch,
    MeasureRequest,
    Message,
    MissionStart,
    MissionStop,
    Motion,
    Plan,
    PlanNode,
    PlanPolicy,
    Reading,
    Reason,
    Rejection,
    Reset,
    Sequencer,
    Status,
    Target,
    decode,
    encode,
)

__all__ = [
    "KINDS",
    "MAX_BATCH",
    "MAX_MESSAGE_BYTES",
    "MAX_PLAN_NODES",
    "MESSAGE_TYPES",
    "PROTOCOL_VERSION",
    "Abort",
    "EdgeState",
    "FieldError",
    "KeyExprError",
    "Keys",
    "Lease",
    "LeaseRequest",
    "MalformedError",
    "MeasureBatch",
    "MeasureRequest",
    "Message",
    "MissionStart",
    "MissionStop",
    "Motion",
    "NonFiniteError",
    "OversizeError",
    "Plan",
    "PlanNode",
    "PlanPolicy",
    "ProtocolError",
    "Reading",
    "Reason",
    "Rejection",
    "Reset",
    "Sequencer",
    "Status",
    "Target",
    "UnknownKindError",
    "VersionError",
    "decode",
    "encode",
    "validate_instrument",
]
