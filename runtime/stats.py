"""Per-module timing and counters of one node, summarised into `ModuleStats` over a sliding window."""

from __future__ import annotations

import resource
import threading
import time
from collections import Counter, deque
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from typing import Protocol

import numpy as np

from schemas.messages import LatencyStats, ModuleStats

MODULES = (
    "perception",
    "scorer",
    "uncertainty",
    "extrapolation",
    "injection",
    "diffusion",
    "codec",
    "transport",
    "total",
)


class Instrument(Protocol):
    """Where a per-frame step reports timings and counters: a NodeStats in a node, anything alike elsewhere."""

    def record(self, module: str, ms: float) -> None: ...

    def record_many(self, timings: Mapping[str, float]) -> None: ...

    def count(self, name: str, n: int = 1) -> None: ...


class NodeStats:
    """Thread-safe recorder of latencies (ms) per module, frame counters and reject reasons.

    Latency percentiles are over the last `max_samples` samples of each module (not a time window, so a node
    that pauses between episodes still reports its cost); FPS is the processing rate over the last `window_s`.
    """

    def __init__(self, node: str, window_s: float = 5.0, max_samples: int = 4096) -> None:
        self.node = node
        self.window_s = window_s
        self._lock = threading.Lock()
        self._lat: dict[str, deque[tuple[float, float]]] = {}
        self._frames: deque[float] = deque(maxlen=max_samples)
        self._max = max_samples
        self.frames_in = 0
        self.frames_processed = 0
        self.frames_dropped = 0
        self.rejected: Counter[str] = Counter()
        self.counters: Counter[str] = Counter()

    def record(self, module: str, ms: float) -> None:
        now = time.monotonic()
        with self._lock:
            self._lat.setdefault(module, deque(maxlen=self._max)).append((now, float(ms)))

    def record_many(self, timings: Mapping[str, float]) -> None:
        for module, ms in timings.items():
            self.record(module, ms)

    @contextmanager
    def time(self, module: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.record(module, (time.perf_counter() - t0) * 1e3)

    def frame_processed(self) -> None:
        with self._lock:
            self.frames_processed += 1
            self._frames.append(time.monotonic())

    def count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self.counters[name] += n

    def reject(self, reason: str) -> None:
        with self._lock:
            self.rejected[reason] += 1

    def snapshot(self) -> ModuleStats:
        now = time.monotonic()
        lo = now - self.window_s
        with self._lock:
            lat = {}
            for module, samples in self._lat.items():
                values = [ms for _, ms in samples]
                if values:
                    p50, p95, p99 = np.percentile(values, [50, 95, 99])
                    lat[module] = LatencyStats(
                        p50_ms=float(p50), p95_ms=float(p95), p99_ms=float(p99), count=len(values)
                    )
            recent = [t for t in self._frames if t >= lo]
            span = min(self.window_s, now - recent[0]) if len(recent) > 1 else self.window_s
            fps = (len(recent) - 1) / span if len(recent) > 1 and span > 0 else 0.0
            return ModuleStats(
                source=self.node,
                node=self.node,
                window_s=self.window_s,
                fps=fps,
                latency=lat,
                frames_in=self.frames_in,
                frames_processed=self.frames_processed,
                frames_dropped=self.frames_dropped,
                rejected=dict(self.rejected),
                counters=dict(self.counters),
                rss_mb=rss_mb(),
            )


def rss_mb() -> float:
    """Current resident set size of this process in MiB (from /proc; peak RSS where /proc is missing)."""
    try:
        with open("/proc/self/statm") as f:
            pages = int(f.read().split()[1])
        return pages * resource.getpagesize() / (1 << 20)
    except OSError:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
