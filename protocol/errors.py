"""corridor's protocol errors.

    ProtocolError               a payload that is not a valid corridor message
    ├── PayloadTooLarge         bigger than the limit for its kind, rejected before decoding
    ├── SchemaMismatch          a `schema` version this build does not speak
    └── FieldError              one field is missing, of the wrong type, not finite, out of range
    TransportError              a Zenoh session could not be opened or a config file is unusable
    ├── RouterStartError        a router could not start (port in use, unreadable certificate)
    └── FleetTaken              another host already serves this fleet (its `alive/host` token)

Every message names what was wrong (`field 'ranges_m': expected 16 values, got 15`), so a host log
line is enough to find the sender's bug.
"""

from __future__ import annotations


class ProtocolError(ValueError):
    """A payload that is not a valid corridor message."""


class PayloadTooLarge(ProtocolError):
    pass


class SchemaMismatch(ProtocolError):
    pass


class FieldError(ProtocolError):
    def __init__(self, message_type: str, field: str, problem: str) -> None:
        super().__init__(f"{message_type}: field {field!r}: {problem}")
        self.message_type = message_type
        self.field = field
        self.problem = problem


class TransportError(RuntimeError):
    """A Zenoh session could not be opened, or a config file is unusable."""


class RouterStartError(TransportError):
    """A router could not start (port in use, unreadable certificate, ...)."""


class FleetTaken(TransportError):
    """Another host already holds this fleet's `alive/host` liveliness token."""
