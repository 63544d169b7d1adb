"""Typed errors raised by the protocol codec and key helpers.

Every decoding failure raises exactly one :class:`ProtocolError` subclass whose message names the
problem (and the field, where there is one).  ``ProtocolError`` derives from ``ValueError`` so
callers that only want "bad input" can catch ``ValueError``.
"""

from __future__ import annotations


class ProtocolError(ValueError):
    """Base class: a message (or key expression) is not acceptable."""


class MalformedError(ProtocolError):
    """The bytes are not a msgpack map (garbage, truncated data, trailing bytes, ext types)."""


class DuplicateKeyError(MalformedError):
    """A msgpack map holds the same key twice (it is rejected, not "last one wins")."""


class OversizeError(ProtocolError):
    """The payload (or a string / batch inside it) exceeds the protocol limits."""


class VersionError(ProtocolError):
    """The protocol version is missing, mistyped or not one this code speaks."""


class UnknownKindError(ProtocolError):
    """The message kind is missing, mistyped, unknown, or not one the receiver expects."""


class FieldError(ProtocolError):
    """A field is missing, unexpected, of the wrong type or out of its allowed range."""


class NonFiniteError(FieldError):
    """A number is NaN or infinite."""


class KeyExprError(ProtocolError):
    """An instrument name or Zenoh key expression is invalid."""
