"""Per-module timing and counters of one node, summarised into `ModuleStats` over a sliding window."""

from __future__ import annotations

import resource
import threading
import time
from collections import Counter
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


class SampleRing:
    """The newest `size` (time, value) pairs in two preallocated float64 arrays.

    A deque of tuples grew by ~110 bytes per sample until it held `size` of them: at 2 Hz the planner's
    windows took over half an hour to fill, which the 30-minute soak saw as a steady RSS climb (issue 26).
    Here the memory is taken once, when the module first reports, and recording a sample allocates nothing
    that outlives the call. The arrays are written through at creation: pages that malloc hands out fresh
    are mapped only when first written, so `np.empty` rings (64 kB a module or topic; 14 in the planner) faulted
    in page by page as they filled, which at 2 Hz the hour-long soak saw as a rise over the first half hour."""

    __slots__ = ("_t", "_v", "_next", "_n")

    def __init__(self, size: int) -> None:
        self._t = np.full(size, np.nan, dtype=np.float64)
        self._v = np.full(size, np.nan, dtype=np.float64)
        self._next = 0
        self._n = 0

    def append(self, t: float, value: float) -> None:
        i = self._next
        self._t[i] = t
        self._v[i] = value
        self._next = (i + 1) % self._t.shape[0]
        self._n = min(self._n + 1, self._t.shape[0])

    def __len__(self) -> int:
        return self._n

    def values(self) -> np.ndarray:
        """The values held (unordered: percentiles and counts do not need the order)."""
        return self._v[: self._n]

    def count_since(self, t: float) -> int:
        return int(np.count_nonzero(self._t[: self._n] >= t))

    def times_since(self, t: float) -> np.ndarray:
        """The times >= t, oldest first."""
        times = self._t[: self._n]
        if self._n == self._t.shape[0]:
            times = np.roll(times, -self._next)
        return times[times >= t]


class NodeStats:
    """Thread-safe recorder of latencies (ms) per module, frame counters and reject reasons.

    Latency percentiles are over the last `max_samples` samples of each module (not a time window, so a node
    that pauses between episodes still reports its cost); FPS is the processing rate over the last `window_s`.
    Samples live in fixed-size SampleRings, so a node's memory does not grow with the number of frames.
    """

    def __init__(
        self, node: str, window_s: float = 5.0, max_samples: int = 4096, expected_hz: Mapping[str, float] | None = None
    ) -> None:
        self.node = node
        # declared rates of the topics this node subscribes to (default: its row of the process table)
        self.expected_hz = dict(expected_rates(node) if expected_hz is None else expected_hz)
        self._received: dict[str, SampleRing] = {}
        self._first_received: dict[str, float] = {}
        self.window_s = window_s
        self._lock = threading.Lock()
        self._lat: dict[str, SampleRing] = {}
        self._frames = SampleRing(max_samples)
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
            ring = self._lat.get(module)
            if ring is None:
                ring = self._lat[module] = SampleRing(self._max)
            ring.append(now, ms)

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
            self._frames.append(time.monotonic(), 0.0)

    def received(self, topic: str) -> None:
        """A message of `topic` arrived (the live frequency check compares its rate with the table's)."""
        if topic not in self.expected_hz:
            return
        now = time.monotonic()
        with self._lock:
            ring = self._received.get(topic)
            if ring is None:
                self._first_received[topic] = now
                ring = self._received[topic] = SampleRing(self._max)
            ring.append(now, 0.0)

    def topic_rates(self, now: float) -> tuple[dict[str, float], list[str]]:
        """(Hz per received topic over the window, topics below MIN_RATE_RATIO of their declared rate). A topic
        is judged once it has been received for a whole window, so a node that just started is not flagged."""
        lo = now - self.window_s
        hz, slow = {}, []
        for topic, times in self._received.items():
            hz[topic] = times.count_since(lo) / self.window_s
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
                values = samples.values()
                if len(values):
                    p50, p95, p99 = np.percentile(values, [50, 95, 99])
                    lat[module] = LatencyStats(
                        p50_ms=float(p50), p95_ms=float(p95), p99_ms=float(p99), count=len(values)
                    )
            recent = self._frames.times_since(lo)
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
