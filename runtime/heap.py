"""Give the C heap's free pages back to the kernel, so a process's RSS follows what it really holds.

glibc's malloc returns memory to the kernel only from the top of each arena. A long-running node that frees
as much as it allocates (frames, tensors, MCAP chunks) still leaves free pages between live ones, and its RSS
creeps up for tens of minutes before it settles: the hour-long soak saw the guidance's and the recorder's
(docs/reliability.md, "Hour-long soak"). `malloc_trim(0)` hands every whole free page back (~0.5 ms in a
guidance process); the node's statistics thread calls it every TRIM_PERIOD_S, outside the frame path.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import time

TRIM_PERIOD_S = 30.0


def _load_trim() -> ctypes._CFuncPtr | None:  # type: ignore[name-defined]
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name or "libc.so.6")
        trim = libc.malloc_trim
    except (OSError, AttributeError):  # not glibc (musl, macOS): nothing to trim this way
        return None
    trim.argtypes = [ctypes.c_size_t]
    trim.restype = ctypes.c_int
    return trim


_TRIM = _load_trim()


def release_free_heap() -> float | None:
    """malloc_trim(0) where the C library has it; -> the milliseconds it took, None where it has not."""
    if _TRIM is None:
        return None
    t0 = time.perf_counter()
    _TRIM(0)
    return (time.perf_counter() - t0) * 1000.0
