"""msgpack codec for the messages: one encode, one decode that validates or raises `MessageError`.

Decode checks, in order: payload size, msgpack well-formedness, that it is a map, the schema name and version
against the expected type, then the model's own validation (array dtype/shape/size/finiteness, ranges).
Every failure is a `MessageError` with a stable `reason` so nodes can count drops per reason.
"""

from __future__ import annotations

from typing import Any, TypeVar

import msgpack
import numpy as np
from pydantic import ValidationError

from schemas.arrays import MessageError, to_wire
from schemas.messages import Message

M = TypeVar("M", bound=Message)

MAX_PAYLOAD_BYTES = 32 << 20

# msgpack interns every map key it decodes. A key that nothing else in the process holds (a stats module name, a
# counter, a score) dies with its message and leaves a dead slot in CPython's table of interned strings; when
# the slots run out the table is rebuilt, sized from its live strings, and in a process with ~27k of them (the
# recorder, after its imports) that rebuild doubles it to 1.9 MB: the recorder's one-time RSS step at ~16 min
# of the hour-long soak (docs/reliability.md). Holding each key once keeps it in the table, so decoding the
# same keys again adds nothing. Bounded, so that a stream of ever-new keys cannot grow it.
KEPT_KEYS_MAX = 4096
_kept_keys: set[str | bytes] = set()


def keep_map_keys(d: dict[Any, Any]) -> dict[Any, Any]:
    """msgpack `object_hook`: remember the map's keys (up to KEPT_KEYS_MAX in all) and return the map as it is."""
    if len(_kept_keys) < KEPT_KEYS_MAX:
        _kept_keys.update(d)
    return d


def _wire_value(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return to_wire(value)
    if isinstance(value, dict):
        return {k: _wire_value(v) for k, v in value.items()}
    if hasattr(value, "model_dump"):
        return value.model_dump()
    return value


def encode(msg: Message) -> bytes:
    """Message -> msgpack bytes. Walks `__dict__` directly (faster than model_dump for array payloads)."""
    d = {k: _wire_value(v) for k, v in msg.__dict__.items()}
    d["schema"] = d.pop("schema_id")
    return msgpack.packb(d, use_bin_type=True)


def decode(payload: bytes | bytearray | memoryview, expected: type[M]) -> M:
    """msgpack bytes -> validated message of type `expected`, or MessageError(reason)."""
    return validate(unpack(payload), expected)


def unpack(payload: bytes | bytearray | memoryview) -> dict[str, Any]:
    """msgpack bytes -> the message's map, not yet validated (the recorder reads its envelope from it, then
    validates the same map for the Foxglove channels), or MessageError(reason)."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise MessageError("oversized", f"payload {len(payload)} bytes")
    try:
        d = msgpack.unpackb(payload, raw=False, strict_map_key=True, max_bin_len=MAX_PAYLOAD_BYTES,
                            object_hook=keep_map_keys)
    except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError, TypeError) as exc:
        raise MessageError("malformed", type(exc).__name__) from None
    except Exception as exc:  # msgpack raises assorted errors on truncated input
        raise MessageError("malformed", type(exc).__name__) from None
    if not isinstance(d, dict):
        raise MessageError("malformed", "not a map")
    return d


def validate(d: dict[str, Any], expected: type[M]) -> M:
    """An unpacked map -> validated message of type `expected`, or MessageError(reason)."""
    schema = d.get("schema")
    if schema != expected.SCHEMA:
        name = str(schema)[:64]
        if isinstance(schema, str) and schema.split("/")[0] == expected.SCHEMA.split("/")[0]:
            raise MessageError("unknown_version", f"{name} (want {expected.SCHEMA})")
        raise MessageError("wrong_schema", f"{name} (want {expected.SCHEMA})")
    try:
        return expected.model_validate(d)
    except MessageError:
        raise
    except ValidationError as exc:
        raise _reason_of(exc) from None


def _reason_of(exc: ValidationError) -> MessageError:
    """Map pydantic's error list to our drop reasons (array errors keep their own reason)."""
    err = exc.errors(include_url=False)[0]
    ctx_error = (err.get("ctx") or {}).get("error")
    if isinstance(ctx_error, MessageError):
        return ctx_error
    loc = ".".join(str(p) for p in err.get("loc", ()))
    kind = err.get("type", "invalid")
    reason = {
        "missing": "missing_field",
        "extra_forbidden": "unknown_field",
    }.get(kind, "invalid_field")
    return MessageError(reason, f"{loc}: {err.get('msg', '')}"[:200])
