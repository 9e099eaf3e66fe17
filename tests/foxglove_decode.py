"""Decode Foxglove channels the way a viewer does: from the schema the channel advertises, nothing else.

Protobuf channels carry a FileDescriptorSet (what the Foxglove SDK registers); JSON channels a JSON schema,
checked here for the subset we use (type, properties, items, additionalProperties, enum).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, json_format, message_factory


def decoder(schema_name: str, schema_encoding: str, schema_data: bytes, message_encoding: str) -> Callable:
    """A function bytes -> dict for one channel, built only from its advertised schema."""
    if schema_encoding == "protobuf" and message_encoding == "protobuf":
        files = descriptor_pb2.FileDescriptorSet.FromString(schema_data)
        pool = descriptor_pool.DescriptorPool()
        for fd in files.file:
            pool.Add(fd)
        cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema_name))

        def decode_pb(data: bytes) -> dict[str, Any]:
            msg = cls.FromString(data)
            return json_format.MessageToDict(msg, preserving_proto_field_name=True)

        return decode_pb
    if schema_encoding == "jsonschema" and message_encoding == "json":
        schema = json.loads(schema_data)

        def decode_json(data: bytes) -> dict[str, Any]:
            obj = json.loads(data)
            errors = json_errors(obj, schema)
            if errors:
                raise ValueError(f"{schema_name}: {errors[:3]}")
            return obj

        return decode_json
    raise ValueError(f"no decoder for {schema_encoding}/{message_encoding}")


def json_errors(obj: Any, schema: dict[str, Any], where: str = "$") -> list[str]:
    """Errors of `obj` against the JSON-schema subset of runtime/foxglove.py's plot schemas."""
    kinds = {
        "object": dict,
        "array": list,
        "string": str,
        "boolean": bool,
        "integer": int,
        "number": (int, float),
    }
    kind = schema.get("type")
    if obj is None and kind == "number":
        return []  # non-finite values are written as null
    if kind is not None and (not isinstance(obj, kinds[kind]) or (kind != "boolean" and isinstance(obj, bool))):
        return [f"{where}: expected {kind}, got {type(obj).__name__}"]
    if "enum" in schema and obj not in schema["enum"]:
        return [f"{where}: {obj!r} not in {schema['enum']}"]
    errors: list[str] = []
    if kind == "object":
        props = schema.get("properties", {})
        for key, value in obj.items():
            sub = props.get(key, schema.get("additionalProperties"))
            if sub is None:
                errors.append(f"{where}: unexpected key {key!r}")
            else:
                errors.extend(json_errors(value, sub, f"{where}.{key}"))
    if kind == "array" and "items" in schema:
        for i, item in enumerate(obj):
            errors.extend(json_errors(item, schema["items"], f"{where}[{i}]"))
    return errors
