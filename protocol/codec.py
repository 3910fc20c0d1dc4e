"""msgpack wire format of corridor messages, with full validation on decode.

A payload is a msgpack map: `schema` (int, `SCHEMA_VERSION`), `type` (str, a key of
`MESSAGE_TYPES`) and exactly the fields of that message's dataclass. Decoding order, cheapest
check first: size limit (before any parsing), msgpack structure (bounded lengths), schema version,
type, unknown or missing fields (a field with a default may be absent), then the dataclass's own
validation (types, finiteness, ranges,
lengths, cross-field rules). Any failure raises a `ProtocolError` subclass naming the problem.
"""

from __future__ import annotations

from dataclasses import MISSING, fields
from typing import Any, TypeVar, cast

import msgpack

from corridor.protocol.errors import FieldError, PayloadTooLarge, ProtocolError, SchemaMismatch
from corridor.protocol.messages import MESSAGE_TYPES, SCHEMA_VERSION, Message

M = TypeVar("M", bound=Message)

# Per-type size limits; the default covers scans, states, commands and status.
DEFAULT_MAX_BYTES = 64 * 1024
MAX_BYTES: dict[str, int] = {
    "plan_command": 4 * 1024 * 1024,
    "plan_reply": 4 * 1024 * 1024,
    "reservations_reply": 8 * 1024 * 1024,
}
ABSOLUTE_MAX_BYTES = max(MAX_BYTES.values())


def encode(message: Message) -> bytes:
    body: dict[str, Any] = {"schema": SCHEMA_VERSION, "type": message.TYPE}
    for spec in fields(message):
        value = getattr(message, spec.name)
        body[spec.name] = list(value) if isinstance(value, tuple) else value
    payload = msgpack.packb(body, use_bin_type=True)
    assert isinstance(payload, bytes)
    return payload


def decode(payload: bytes | bytearray | memoryview, *, expect: type[M] | None = None) -> M:
    """Decode and validate one message; with `expect`, anything else is a ProtocolError too.

    Error handling: raises ProtocolError (PayloadTooLarge, SchemaMismatch, FieldError) and nothing else.
    """
    size = len(payload)
    if size > ABSOLUTE_MAX_BYTES:
        raise PayloadTooLarge(f"payload of {size} bytes exceeds the limit of {ABSOLUTE_MAX_BYTES}")
    try:
        body = msgpack.unpackb(
            bytes(payload),
            raw=False,
            strict_map_key=True,
            max_str_len=1024 * 1024,
            max_bin_len=0,
            max_array_len=200_000,
            max_map_len=64,
            max_ext_len=0,
        )
    except (ValueError, TypeError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError) as error:
        # msgpack's messages can embed the payload itself: keep ours short.
        raise ProtocolError(f"not a msgpack message ({type(error).__name__}: {str(error)[:80]})") from None
    if not isinstance(body, dict):
        raise ProtocolError(f"expected a msgpack map, got {type(body).__name__}")
    schema = body.pop("schema", None)
    if isinstance(schema, bool) or not isinstance(schema, int):
        raise SchemaMismatch("missing or non-integer 'schema'")
    if schema != SCHEMA_VERSION:
        raise SchemaMismatch(f"schema version {schema} is not supported (this build speaks {SCHEMA_VERSION})")
    type_name = body.pop("type", None)
    if not isinstance(type_name, str) or type_name not in MESSAGE_TYPES:
        raise ProtocolError(f"unknown message type {type_name!r}")
    cls = MESSAGE_TYPES[type_name]
    if expect is not None and cls is not expect:
        raise ProtocolError(f"expected a {expect.TYPE} message, got {type_name}")
    limit = MAX_BYTES.get(type_name, DEFAULT_MAX_BYTES)
    if size > limit:
        raise PayloadTooLarge(f"{type_name} payload of {size} bytes exceeds the limit of {limit}")
    names = {spec.name for spec in fields(cls)}
    unknown = sorted(set(body) - names)
    if unknown:
        raise FieldError(type_name, unknown[0], "unknown field")
    # a field with a default (added later, e.g. `incarnation`) may be absent: older senders decode
    required = {spec.name for spec in fields(cls) if spec.default is MISSING and spec.default_factory is MISSING}
    missing = sorted(required - set(body))
    if missing:
        raise FieldError(type_name, missing[0], "missing")
    kwargs: dict[str, Any] = {key: tuple(value) if isinstance(value, list) else value for key, value in body.items()}
    try:
        message = cls(**kwargs)
    except ProtocolError:
        raise
    except (TypeError, ValueError) as error:  # e.g. an unhashable nested value
        raise ProtocolError(f"{type_name}: {error}") from None
    return cast(M, message)
