"""Every Zenoh key expression of the instrument, in one place.

Layout (``<i>`` is the instrument name, validated against :data:`INSTRUMENT_PATTERN`)::

    ii/<i>/cmd/measure     ground -> edge  MeasureRequest, MeasureBatch, Plan
    ii/<i>/cmd/mission     ground -> edge  MissionStart, MissionStop
    ii/<i>/cmd/abort       ground -> edge  Abort, Reset
    ii/<i>/data/reading    edge -> ground  Reading       (advanced publisher, cached)
    ii/<i>/data/rejection  edge -> ground  Rejection     (advanced publisher, cached)
    ii/<i>/status          edge -> ground  Status        (heartbeat)
    ii/<i>/alive/edge      liveliness token of the edge
    ii/<i>/alive/ground    liveliness token of the ground
    ii/<i>/query/journal   edge queryable: journaled answers by request id or mission
    ii/<i>/query/lease     edge queryable: LeaseRequest payload -> Lease reply (edge.lease)
    ii/<i>/fleet/mission/<m>  a submitted mission's record (ground.remote.pool; put by
                           ``ii submit``, stored and answered by every pool worker)
    ii/<i>/fleet/state/<m>    a mission's state (queued/running/done/failed), put by workers

Request ids (:func:`request_id`): reading ``index`` of mission ``m`` is
``<m>.r<index:05d>.<tag>``, where ``tag`` is 16 hex digits of HMAC-SHA256 keyed with a random
per-mission secret, the *request nonce* (:func:`new_request_nonce`, 128 bits, kept in the
ground's mission log and never sent).  So ids are deterministic for the mission (a resumed
ground re-asks the same ids, which the edge's journal answers by id) yet unguessable: seeing
request ``k`` tells nothing about request ``k + 1``, and nobody can pre-send an id the ground
will use.  :func:`request_index` checks that an id is one of the mission's.

Journal queries use selector parameters: ``id=<rid>[,<rid>...]`` and/or ``mission=<mission id>``
(see :func:`journal_selector` / :func:`parse_journal_parameters`); with neither, every journaled
answer is returned.  Each reply is one encoded :class:`~protocol.messages.Reading` or
:class:`~protocol.messages.Rejection` with ``replay=True``.  All replies carry the same key, so
query with ``consolidation=zenoh.ConsolidationMode.NONE``: Zenoh's default consolidation keeps
only the last reply per key.
"""

from __future__ import annotations

import hashlib
import hmac
import re
import secrets
from dataclasses import dataclass

from protocol.errors import KeyExprError
from protocol.messages import (
    ID_PATTERN,
    MAX_ID_LEN,
    Abort,
    MeasureBatch,
    MeasureRequest,
    Message,
    MissionStart,
    MissionStop,
    Plan,
    Reading,
    Rejection,
    Reset,
    Status,
)

ROOT = "ii"
"""First chunk of every key."""

INSTRUMENT_PATTERN = re.compile(r"[A-Za-z0-9_\-]{1,64}")
"""Allowed instrument names (no ``/``, wildcards or selector characters)."""

DEFAULT_INSTRUMENT = "sim"


def validate_instrument(name: str) -> str:
    """Return ``name`` if it is a valid instrument name, else raise :class:`KeyExprError`."""
    if not isinstance(name, str):
        raise KeyExprError(f"instrument: expected a string, got {type(name).__name__}")
    if not INSTRUMENT_PATTERN.fullmatch(name):
        raise KeyExprError(
            f"instrument: {name[:80]!r} is not a valid name (1-64 characters of A-Z a-z 0-9 _ -)"
        )
    return name


@dataclass(frozen=True)
class Keys:
    """The key expressions of one instrument (build with :func:`keys`)."""

    instrument: str

    def __post_init__(self) -> None:
        validate_instrument(self.instrument)

    @property
    def base(self) -> str:
        return f"{ROOT}/{self.instrument}"

    @property
    def cmd_measure(self) -> str:
        return f"{self.base}/cmd/measure"

    @property
    def cmd_mission(self) -> str:
        return f"{self.base}/cmd/mission"

    @property
    def cmd_abort(self) -> str:
        return f"{self.base}/cmd/abort"

    @property
    def cmd_all(self) -> str:
        """Wildcard matching every command key."""
        return f"{self.base}/cmd/*"

    @property
    def data_reading(self) -> str:
        return f"{self.base}/data/reading"

    @property
    def data_rejection(self) -> str:
        return f"{self.base}/data/rejection"

    @property
    def data_all(self) -> str:
        """Wildcard matching every data key."""
        return f"{self.base}/data/*"

    @property
    def status(self) -> str:
        return f"{self.base}/status"

    @property
    def alive_edge(self) -> str:
        return f"{self.base}/alive/edge"

    @property
    def alive_ground(self) -> str:
        return f"{self.base}/alive/ground"

    @property
    def query_journal(self) -> str:
        return f"{self.base}/query/journal"

    @property
    def query_lease(self) -> str:
        return f"{self.base}/query/lease"

    def fleet_mission(self, mission: str) -> str:
        """Key of the submission record of ``mission`` (see :mod:`ground.remote.pool`)."""
        return f"{self.base}/fleet/mission/{_check_id(mission)}"

    def fleet_state(self, mission: str) -> str:
        """Key of the state record of ``mission``."""
        return f"{self.base}/fleet/state/{_check_id(mission)}"

    def kinds_for(self, key: str) -> tuple[type[Message], ...]:
        """Message classes allowed on ``key`` (empty tuple for keys that carry none)."""
        return {
            self.cmd_measure: (MeasureRequest, MeasureBatch, Plan),
            self.cmd_mission: (MissionStart, MissionStop),
            self.cmd_abort: (Abort, Reset),
            self.data_reading: (Reading,),
            self.data_rejection: (Rejection,),
            self.status: (Status,),
        }.get(str(key), ())


def keys(instrument: str = DEFAULT_INSTRUMENT) -> Keys:
    """The :class:`Keys` of ``instrument`` (validated)."""
    return Keys(instrument)


def _check_id(mission: str) -> str:
    if not isinstance(mission, str) or not ID_PATTERN.fullmatch(mission) or len(
            mission) > MAX_ID_LEN:
        raise KeyExprError(f"mission id {str(mission)[:80]!r} is not valid ({ID_PATTERN.pattern})")
    return mission


FLEET_MISSIONS = f"{ROOT}/*/fleet/mission/*"
"""Every submission record of the fleet."""

FLEET_STATES = f"{ROOT}/*/fleet/state/*"
"""Every mission-state record of the fleet."""

FLEET_ALL = f"{ROOT}/*/fleet/**"
"""Submission and state records of the fleet."""


def fleet_record_of(key: str) -> tuple[str, str, str]:
    """``(instrument, "mission"|"state", mission id)`` of a concrete fleet key; KeyExprError."""
    parts = str(key).split("/")
    if len(parts) != 5 or parts[0] != ROOT or parts[2] != "fleet" or parts[3] not in (
            "mission", "state"):
        raise KeyExprError(f"key {str(key)[:80]!r} is no fleet record key")
    return validate_instrument(parts[1]), parts[3], _check_id(parts[4])


ALL_EDGES_ALIVE = f"{ROOT}/*/alive/edge"
"""Liveliness wildcard: every edge of the fleet."""

ALL_GROUNDS_ALIVE = f"{ROOT}/*/alive/ground"
"""Liveliness wildcard: every ground of the fleet."""


def instrument_of(key: str) -> str:
    """The instrument name in a concrete key ``ii/<instrument>/...``; raises KeyExprError."""
    parts = str(key).split("/")
    if len(parts) < 3 or parts[0] != ROOT:
        raise KeyExprError(f"key {str(key)[:80]!r} is not of the form {ROOT}/<instrument>/...")
    return validate_instrument(parts[1])


REQUEST_NONCE_PATTERN = re.compile(r"[0-9a-f]{32}")
"""A request nonce: 32 lower-case hex digits (128 random bits)."""

REQUEST_TAG_DIGITS = 16
"""Hex digits of the HMAC tag in a request id (64 bits)."""


def new_request_nonce() -> str:
    """A fresh request nonce for a new mission: 128 bits from :mod:`secrets`, as 32 hex digits."""
    return secrets.token_hex(16)


def _check_nonce(nonce: str) -> str:
    if not isinstance(nonce, str) or (nonce and not REQUEST_NONCE_PATTERN.fullmatch(nonce)):
        raise ValueError("nonce: expected 32 lower-case hex digits (new_request_nonce()) or "
                         "'' for the legacy predictable ids")
    return nonce


def _tag(mission_id: str, index: int, nonce: str) -> str:
    mac = hmac.new(bytes.fromhex(nonce), f"{mission_id}/{index}".encode(), hashlib.sha256)
    return mac.hexdigest()[:REQUEST_TAG_DIGITS]


def request_id(mission_id: str, index: int, *, nonce: str) -> str:
    """The request id of reading ``index`` (0-based) of mission ``mission_id``.

    ``<mission>.r<index:05d>.<tag>`` with ``tag`` = the first :data:`REQUEST_TAG_DIGITS` hex
    digits of HMAC-SHA256(key = ``nonce``, message = ``"<mission>/<index>"``).  Deterministic
    for a (mission, index, nonce), so a restarted ground with the mission's nonce re-asks the
    reading it was waiting for and the edge answers from its journal; unguessable without the
    nonce.  ``nonce=""`` gives the legacy id ``<mission>.r<index:05d>`` (predictable: only for
    resuming a mission logged before ids had a nonce).  Raises ValueError naming a bad argument
    or an id longer than :data:`~protocol.messages.MAX_ID_LEN` characters.
    """
    if not isinstance(mission_id, str) or not ID_PATTERN.fullmatch(mission_id):
        raise ValueError(f"mission_id: {str(mission_id)[:40]!r} is not a valid id "
                         f"({ID_PATTERN.pattern})")
    if isinstance(index, bool) or int(index) != index or index < 0:
        raise ValueError(f"index: must be a non-negative integer, got {index!r}")
    index = int(index)
    rid = f"{mission_id}.r{index:05d}"
    if _check_nonce(nonce):
        rid += "." + _tag(mission_id, index, nonce)
    if len(rid) > MAX_ID_LEN:
        raise ValueError(f"mission_id: {mission_id[:40]!r} is too long: its request ids would "
                         f"exceed {MAX_ID_LEN} characters")
    return rid


def request_index(rid: str, mission_id: str, *, nonce: str) -> int | None:
    """``index`` if ``rid`` is :func:`request_id` ``(mission_id, index, nonce=nonce)``, else
    None (wrong mission, malformed, or a tag that the nonce did not make; compared in constant
    time)."""
    prefix = f"{mission_id}.r"
    if not isinstance(rid, str) or not rid.startswith(prefix) or len(rid) > MAX_ID_LEN:
        return None
    digits, dot, tag = rid[len(prefix):].partition(".")
    if not digits.isdigit() or not digits.isascii() or len(digits) < 5:
        return None
    index = int(digits)
    if f"{index:05d}" != digits:
        return None
    if not _check_nonce(nonce):
        return index if not dot else None
    if not dot or not hmac.compare_digest(tag, _tag(mission_id, index, nonce)):
        return None
    return index


def journal_selector(
    instrument: str, ids: list[str] | tuple[str, ...] = (), mission: str | None = None
) -> str:
    """Selector string for a journal query (``ii/<i>/query/journal?id=a,b;mission=m``)."""
    base = keys(instrument).query_journal
    params = []
    for rid in ids:
        if not ID_PATTERN.fullmatch(rid):
            raise KeyExprError(f"journal query: bad request id {rid[:80]!r}")
    if ids:
        params.append("id=" + ",".join(ids))
    if mission:
        if not ID_PATTERN.fullmatch(mission):
            raise KeyExprError(f"journal query: bad mission id {mission[:80]!r}")
        params.append(f"mission={mission}")
    return base + ("?" + ";".join(params) if params else "")


def parse_journal_parameters(parameters: str) -> tuple[tuple[str, ...], str | None]:
    """Parse journal-query parameters (``"id=a,b;mission=m"``) to ``(ids, mission)``.

    Raises :class:`KeyExprError` naming the bad parameter.
    """
    ids: list[str] = []
    mission: str | None = None
    text = str(parameters or "")
    if len(text) > 64 * 1024:
        raise KeyExprError("journal query: parameters too long")
    for item in filter(None, text.split(";")):
        name, sep, value = item.partition("=")
        if name == "id":
            for rid in filter(None, value.split(",")):
                if not ID_PATTERN.fullmatch(rid) or len(rid) > 128:
                    raise KeyExprError(f"journal query: bad request id {rid[:80]!r}")
                ids.append(rid)
        elif name == "mission":
            if not ID_PATTERN.fullmatch(value) or len(value) > 128:
                raise KeyExprError(f"journal query: bad mission id {value[:80]!r}")
            mission = value
        else:
            raise KeyExprError(f"journal query: unknown parameter {name[:40]!r}")
    return tuple(ids), mission
