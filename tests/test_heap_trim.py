"""runtime/heap.py: the free pages a long-running node leaves between live ones go back to the kernel."""

from __future__ import annotations

import pytest

from runtime.heap import _TRIM, release_free_heap


def rss_anon_kb() -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("RssAnon:"):
                return int(line.split()[1])
    raise AssertionError("no RssAnon in /proc/self/status")


@pytest.mark.skipif(_TRIM is None, reason="the C library has no malloc_trim (not glibc)")
def test_freed_heap_below_a_live_block_is_returned() -> None:
    blocks = [bytearray(2048) for _ in range(40_000)]  # ~80 MiB of malloc'd (not pymalloc) blocks
    pin = bytearray(2048)  # above them: malloc alone cannot give anything back from the top of the heap
    del blocks
    held = rss_anon_kb()
    took = release_free_heap()
    released = held - rss_anon_kb()
    assert took is not None and took >= 0.0
    assert released > 40_000, f"only {released} kB of ~80,000 freed returned"
    assert len(pin) == 2048
