"""Numpy arrays inside pydantic messages: raw bytes + dtype + shape on the wire, validated on the way in.

An array field is declared as `Annotated[np.ndarray, ArraySpec("float32", (8, 3))]`; `None` in a shape means
"any length on this axis". Decoding checks dtype, shape, byte size, a size cap and (for floats) finiteness,
and wraps the received buffer with `np.frombuffer` (a read-only view, no copy).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pydantic_core import core_schema


class MessageError(ValueError):
    """A message failed to decode or validate; `reason` is a short stable key used for drop counters."""

    def __init__(self, reason: str, detail: str = "") -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.detail = detail


@dataclass(frozen=True)
class ArraySpec:
    dtype: str
    shape: tuple[int | None, ...]
    max_bytes: int = 64 << 20
    finite: bool = True
    np_dtype: np.dtype = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "np_dtype", np.dtype(self.dtype))

    def check(self, arr: np.ndarray, name: str = "array") -> np.ndarray:
        if arr.dtype != self.np_dtype:
            raise MessageError("bad_dtype", f"{name}: {arr.dtype} (want {self.dtype})")
        if len(arr.shape) != len(self.shape) or any(
            want is not None and got != want for got, want in zip(arr.shape, self.shape, strict=True)
        ):
            raise MessageError("bad_shape", f"{name}: {tuple(arr.shape)} (want {self.shape})")
        if arr.nbytes > self.max_bytes:
            raise MessageError("oversized", f"{name}: {arr.nbytes} bytes > {self.max_bytes}")
        if self.finite and self.np_dtype.kind == "f" and not _all_finite(arr):
            raise MessageError("non_finite", f"{name} has NaN or inf")
        return arr

    def from_wire(self, value: Any, name: str = "array") -> np.ndarray:
        if isinstance(value, np.ndarray):
            return self.check(value, name)
        if not isinstance(value, dict) or set(value) != {"dtype", "shape", "data"}:
            raise MessageError("bad_array", f"{name}: expected {{dtype, shape, data}}")
        dtype, shape, data = value["dtype"], value["shape"], value["data"]
        if not isinstance(dtype, str) or not isinstance(data, bytes | bytearray | memoryview):
            raise MessageError("bad_array", f"{name}: dtype must be str and data bytes")
        if not isinstance(shape, list | tuple) or not all(isinstance(s, int) and s >= 0 for s in shape):
            raise MessageError("bad_shape", f"{name}: shape {shape!r}")
        if dtype != self.dtype:
            raise MessageError("bad_dtype", f"{name}: {dtype} (want {self.dtype})")
        n = math.prod(shape)
        itemsize = self.np_dtype.itemsize
        if n * itemsize > self.max_bytes:
            raise MessageError("oversized", f"{name}: {n * itemsize} bytes > {self.max_bytes}")
        if len(data) != n * itemsize:
            raise MessageError("bad_size", f"{name}: {len(data)} bytes for shape {tuple(shape)} {dtype}")
        try:  # e.g. a zero-size shape with a dimension beyond int64, or more than 64 dimensions
            arr = np.frombuffer(data, dtype=self.np_dtype).reshape(shape)
        except (ValueError, TypeError, OverflowError):
            raise MessageError("bad_shape", f"{name}: shape {tuple(shape)!r:.80}") from None
        return self.check(arr, name)

    def __get_pydantic_core_schema__(self, source: Any, handler: Any) -> core_schema.CoreSchema:
        def validate(value: Any, info: core_schema.ValidationInfo) -> np.ndarray:
            return self.from_wire(value, info.field_name or "array")

        return core_schema.with_info_plain_validator_function(
            validate,
            serialization=core_schema.plain_serializer_function_ser_schema(to_wire, when_used="always"),
        )

    def __get_pydantic_json_schema__(self, schema: Any, handler: Any) -> dict[str, Any]:
        shape = [s if s is not None else -1 for s in self.shape]
        return {
            "type": "object",
            "description": f"raw array: dtype {self.dtype}, shape {shape} (-1 = any), data little-endian bytes",
            "properties": {
                "dtype": {"type": "string", "const": self.dtype},
                "shape": {"type": "array", "items": {"type": "integer"}},
                "data": {"type": "string", "contentEncoding": "base64"},
            },
            "required": ["dtype", "shape", "data"],
        }


def to_wire(arr: np.ndarray) -> dict[str, Any]:
    """The wire form of an array (bytes are copied once, contiguous)."""
    arr = np.ascontiguousarray(arr)
    return {"dtype": arr.dtype.name, "shape": list(arr.shape), "data": arr.tobytes()}


def _all_finite(arr: np.ndarray) -> bool:
    """NaN/inf test without a temporary bool array per element for large arrays.

    float16: an all-ones exponent marks inf/NaN, so one integer max over the bits decides it. Wider floats: a
    sum propagates NaN and inf; only when it is not finite (NaN/inf, or an overflow of huge finite values)
    is the exact elementwise test run.
    """
    if arr.size <= 64:
        return bool(np.isfinite(arr).all())
    if arr.dtype == np.float16:
        return int((arr.view(np.uint16) & 0x7C00).max()) != 0x7C00
    with np.errstate(invalid="ignore", over="ignore"):  # inf - inf in the sum is exactly what we look for
        return bool(np.isfinite(arr.sum())) or bool(np.isfinite(arr).all())
