"""Item functions for tests/test_workers.py, in a module of their own: spawn workers import it, and it imports
nothing heavy, so a fresh pool starts in a fraction of a second."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path
from typing import Any


def square(item: dict[str, Any]) -> dict[str, Any]:
    """An item's result; with `kill`, SIGKILLs its own worker the first time (or every time, with `always`)."""
    if item.get("kill"):
        marker = Path(item["dir"]) / f"killed_{item['index']}"
        if item.get("always") or not marker.exists():
            marker.touch()
            time.sleep(0.6)  # long enough to be seen running
            os.kill(os.getpid(), signal.SIGKILL)
    if item.get("raise"):
        raise ValueError(f"bad item {item['index']}")
    return {"index": item["index"], "value": item["index"] ** 2, "pid": os.getpid()}


def items(n: int, folder: Path, **extra_of: dict[str, Any]) -> list[dict[str, Any]]:
    """n items (seeds 100...) with per-index extras: items(3, d, **{"1": {"kill": True}})."""
    return [{"index": i, "dir": str(folder), "seed": 100 + i, **extra_of.get(str(i), {})} for i in range(n)]
