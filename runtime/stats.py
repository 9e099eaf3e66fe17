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
from schemas.service_table import MIN_RATE_RATIO, expected_rates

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

    def __init__(
        self, node: str, window_s: float = 5.0, max_samples: int = 4096, expected_hz: Mapping[str, float] | None = None
    ) -> None:
        self.node = node
        # declared rates of the topics this node subscribes to (default: its row of the process table)
        self.expected_hz = dict(expected_rates(node) if expected_hz is None else expected_hz)
        self._received: dict[str, deque[float]] = {}
        self._first_received: dict[str, float] = {}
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
        self.gauges: dict[str, float] = {}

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

    def received(self, topic: str) -> None:
        """A message of `topic` arrived (the live frequency check compares its rate with the table's)."""
        if topic not in self.expected_hz:
            return
        now = time.monotonic()
        with self._lock:
            self._first_received.setdefault(topic, now)
            self._received.setdefault(topic, deque(maxlen=self._max)).append(now)

    def topic_rates(self, now: float) -> tuple[dict[str, float], list[str]]:
        """(Hz per received topic over the window, topics below MIN_RATE_RATIO of their declared rate). A topic
        is judged once it has been received for a whole window, so a node that just started is not flagged."""
        lo = now - self.window_s
        hz, slow = {}, []
        for topic, times in self._received.items():
            hz[topic] = sum(1 for t in times if t >= lo) / self.window_s
            if (
                now - self._first_received[topic] >= self.window_s
                and hz[topic] < MIN_RATE_RATIO * self.expected_hz[topic]
            ):
                slow.append(topic)
        return hz, sorted(slow)

    def count(self, name: str, n: int = 1) -> None:
        with self._lock:
            self.counters[name] += n

    def set_gauges(self, values: Mapping[str, float]) -> None:
        """Latest values of derived quantities (the planner's guidance budget, fresh fraction, worst wait)."""
        with self._lock:
            self.gauges.update({k: float(v) for k, v in values.items()})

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
            topic_hz, slow = self.topic_rates(now)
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
                gauges=dict(self.gauges),
                rss_mb=rss_mb(),
                topic_hz=topic_hz,
                slow_topics=slow,
            )


def rss_mb() -> float:
    """Current resident set size of this process in MiB (from /proc; peak RSS where /proc is missing)."""
    try:
        with open("/proc/self/statm") as f:
            pages = int(f.read().split()[1])
        return pages * resource.getpagesize() / (1 << 20)
    except OSError:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
