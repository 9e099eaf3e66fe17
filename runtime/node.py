"""The node base: one zenoh session per process, typed publishers/subscribers, liveliness, stats, shutdown.

Model work never runs inside zenoh callbacks: zenoh's callback only decodes and validates a sample (counting
rejects by reason) and puts the message into the subscription's LatestRing (latest-only by default); a worker
thread per subscription drains the ring and calls the handler.
"""

from __future__ import annotations

import collections
import logging
import signal
import threading
import time
from collections.abc import Callable
from typing import Any, Generic, TypeVar

import zenoh

from runtime import sdnotify
from runtime.heap import TRIM_PERIOD_S, release_free_heap
from runtime.stats import NodeStats
from runtime.transport import LocalNetwork, open_session
from schemas.arrays import MessageError
from schemas.codec import decode, encode
from schemas.messages import Message
from schemas.service_table import (
    DEFAULT_NAMESPACE,
    SERVICE_TABLE,
    alive_key,
    key,
    stats_key,
    validate_namespace,
)

M = TypeVar("M", bound=Message)
log = logging.getLogger("mimir.node")
HANDLER_STUCK_AFTER_S = 10.0  # one handler call longer than this stops the watchdog pings


class TypedPublisher(Generic[M]):
    """Publishes one message type on one key; encode time goes to the `codec` module stats."""

    def __init__(self, node: Node, key_expr: str, message: type[M]) -> None:
        self._node = node
        self._message = message
        self.key_expr = key_expr
        self._pub = node.session.declare_publisher(
            key_expr, congestion_control=zenoh.CongestionControl.DROP, express=True
        )

    def put(self, msg: M) -> None:
        if not isinstance(msg, self._message):
            raise TypeError(f"{self.key_expr} carries {self._message.__name__}, not {type(msg).__name__}")
        if not msg.source:
            msg.source = self._node.name
        t0 = time.perf_counter()
        payload = encode(msg)
        self._node.stats.record("codec", (time.perf_counter() - t0) * 1e3)
        self._pub.put(payload)

    @property
    def matched(self) -> bool:
        """Whether a subscriber is connected to this key now; a put before that reaches no one."""
        return bool(self._pub.matching_status.matching)


class LatestRing:
    """The newest `depth` messages of a subscription, oldest first; put() says whether it pushed one out."""

    def __init__(self, depth: int) -> None:
        if depth < 1:
            raise ValueError("subscription depth must be >= 1")
        self._items: collections.deque[Any] = collections.deque(maxlen=depth)
        self._cond = threading.Condition()

    def put(self, item: Any) -> bool:
        with self._cond:
            full = len(self._items) == self._items.maxlen
            self._items.append(item)
            self._cond.notify()
            return full

    def get(self, timeout_s: float) -> Any | None:
        with self._cond:
            if not self._items:
                self._cond.wait(timeout_s)
            return self._items.popleft() if self._items else None


class Node:
    """A process's presence on the bus. Use as a context manager or call close()."""

    def __init__(
        self,
        name: str,
        namespace: str = DEFAULT_NAMESPACE,
        network: LocalNetwork | None = None,
        *,
        listen: bool = True,
        stats_period_s: float = 1.0,
    ) -> None:
        self.name = name
        self.namespace = validate_namespace(namespace)
        self.network = network or LocalNetwork.from_env()
        self.session = open_session(self.network, name if listen else None)
        self.stats = NodeStats(name)
        self.shutdown = threading.Event()
        self._threads: list[threading.Thread] = []
        self._subscribers: list[Any] = []  # callback subscribers live as long as the node
        self.loops: list[sdnotify.Progress] = []  # the subscription workers' progress (the watchdog's health)
        self._closed = False
        self._last_log: dict[str, float] = {}
        self._token = self.session.liveliness().declare_token(alive_key(self.namespace, name)) if listen else None
        self._stats_pub = None
        if listen and stats_period_s > 0:
            self._stats_pub = TypedPublisher(self, stats_key(self.namespace, name), type(self.stats.snapshot()))
            self._spawn(self._stats_loop, stats_period_s, name="stats")

    # --- publish / subscribe -------------------------------------------------------------------------------
    def publisher(self, topic: str) -> TypedPublisher[Any]:
        return TypedPublisher(self, key(self.namespace, topic), SERVICE_TABLE[topic].message)

    def subscribe(
        self,
        topic: str,
        handler: Callable[[Any], None],
        *,
        depth: int = 1,
        key_expr: str | None = None,
        message: type[Message] | None = None,
    ) -> None:
        """Deliver decoded messages of `topic` to `handler` on a worker thread; keep only the newest `depth`.

        Messages are decoded and validated on arrival (zenoh's callback thread), before they enter the ring, so a
        burst of malformed payloads is counted and dropped without displacing the valid message the worker has
        not taken yet (a ring of raw samples lost a real frame to a garbage flood in the chaos run). Valid
        messages the worker did not take before newer ones arrived are counted as `superseded:<topic>`."""
        ke = key_expr or key(self.namespace, topic)
        msg_type = message or SERVICE_TABLE[topic].message
        ring = LatestRing(depth)

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                msg = self._decode(sample, msg_type, topic)
            except Exception:  # never raise into zenoh's thread; a decoder bug is counted, not fatal
                self.stats.reject("decode_error")
                log.exception("%s: decoding a sample on %s failed", self.name, topic)
                return
            if msg is not None and ring.put(msg):
                self.stats.count(f"superseded:{topic}")

        self._subscribers.append(self.session.declare_subscriber(ke, on_sample))
        progress = sdnotify.Progress(f"sub:{topic}")
        self.loops.append(progress)
        self._spawn(self._pump_ring, ring, handler, progress, name=f"sub:{topic}")

    def watch_peers(self, handler: Callable[[str, bool], None]) -> None:
        """handler(node_name, alive) on every liveliness PUT/DELETE under mimir/<ns>/alive/*."""
        prefix = alive_key(self.namespace, "")

        def on_token(sample: zenoh.Sample) -> None:
            node = str(sample.key_expr)[len(prefix) :]
            self._call(handler, node, sample.kind == zenoh.SampleKind.PUT)

        ring = zenoh.handlers.RingChannel(64)
        sub = self.session.liveliness().declare_subscriber(prefix + "*", ring, history=True)
        self._spawn(self._pump, sub, on_token, name="liveliness")

    def alive_peers(self, timeout_s: float = 1.0) -> set[str]:
        prefix = alive_key(self.namespace, "")
        replies = self.session.liveliness().get(prefix + "*", timeout=timeout_s)
        return {str(r.ok.key_expr)[len(prefix) :] for r in replies if r.ok is not None}

    # --- lifecycle ---------------------------------------------------------------------------------------------
    def install_signal_handlers(self) -> None:
        """SIGTERM/SIGINT set `shutdown`; the main loop returns and close() runs (no hang in zenoh finalizers).
        With $MIMIR_FAULT_HOOKS=1 also the test hook that freezes the loops (sdnotify.install_fault_hooks)."""

        def on_signal(signum: int, frame: Any) -> None:
            self.shutdown.set()

        signal.signal(signal.SIGTERM, on_signal)
        signal.signal(signal.SIGINT, on_signal)
        sdnotify.install_fault_hooks()

    def loops_moved(self) -> bool:
        """Every subscription worker made progress since the last check (what the watchdog ping depends on)."""
        return sdnotify.all_moved(self.loops)

    def wait(self, timeout_s: float | None = None) -> bool:
        return self.shutdown.wait(timeout_s)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self.shutdown.set()
        try:
            if self._stats_pub is not None:  # a last snapshot: a short-lived node's final counts are not lost
                self._stats_pub.put(self.stats.snapshot())
                time.sleep(0.05)  # let it leave before the session closes
            if self._token is not None:
                self._token.undeclare()
            self.session.close()
        except zenoh.ZError as exc:  # already closed by the runtime at exit
            log.debug("close: %s", exc)
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout=2.0)

    def __enter__(self) -> Node:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- internals ---------------------------------------------------------------------------------------------
    def _spawn(self, target: Callable[..., None], *args: Any, name: str) -> None:
        t = threading.Thread(target=target, args=args, name=f"{self.name}:{name}", daemon=True)
        t.start()
        self._threads.append(t)

    def _pump(self, sub: Any, fn: Callable[[zenoh.Sample], None]) -> None:
        """Worker loop of one subscription: block on the channel until the session closes."""
        while not self.shutdown.is_set():
            try:
                sample = sub.recv()
            except zenoh.ZError:  # channel closed with the session
                return
            fn(sample)

    def _pump_ring(self, ring: LatestRing, handler: Callable[[Any], None], progress: sdnotify.Progress) -> None:
        """Worker loop of one subscription: hand each decoded message to the handler until shutdown; beats its
        progress every turn (at least every 0.2 s when idle), a handler call may take HANDLER_STUCK_AFTER_S."""
        while not self.shutdown.is_set():
            progress.beat()
            msg = ring.get(timeout_s=0.2)
            if msg is not None:
                with progress.busy(HANDLER_STUCK_AFTER_S):
                    self._call(handler, msg)

    def _decode(self, sample: zenoh.Sample, msg_type: type[Message], topic: str = "") -> Any | None:
        """The sample's message, or None after counting the reason it was dropped."""
        self.stats.received(topic)
        t0 = time.perf_counter()
        try:
            msg = decode(sample.payload.to_bytes(), msg_type)
        except MessageError as exc:
            self.reject(exc.reason, str(sample.key_expr), exc.detail)
            return None
        now_ns = time.monotonic_ns()
        self.stats.record("codec", (time.perf_counter() - t0) * 1e3)
        if msg.mono_ns <= now_ns:  # one machine: CLOCK_MONOTONIC is shared by all processes
            self.stats.record("transport", (now_ns - msg.mono_ns) / 1e6)
        return msg

    def reject(self, reason: str, where: str, detail: str = "") -> None:
        """Count a dropped message by reason; log it at most once per reason per second."""
        self.stats.reject(reason)
        now = time.monotonic()
        if now - self._last_log.get(reason, 0.0) >= 1.0:
            self._last_log[reason] = now
            log.warning("%s: dropped message on %s: %s %s", self.name, where, reason, detail)

    def _call(self, handler: Callable[..., None], *args: Any) -> None:
        try:
            handler(*args)
        except Exception:  # a handler bug must not kill the worker thread silently
            self.stats.reject("handler_error")
            log.exception("%s: handler failed", self.name)

    def _stats_loop(self, period_s: float) -> None:
        next_trim = time.monotonic() + TRIM_PERIOD_S
        while not self.shutdown.wait(period_s):
            try:
                assert self._stats_pub is not None
                self._stats_pub.put(self.stats.snapshot())
                time.sleep(0.05)  # let it leave before the session closes
                if time.monotonic() >= next_trim:  # runtime/heap.py: keep RSS on what the process holds
                    next_trim = time.monotonic() + TRIM_PERIOD_S
                    took = release_free_heap()
                    if took is not None:
                        self.stats.set_gauges({"heap_trim_ms": took})
            except zenoh.ZError:
                return
            except Exception:
                log.exception("%s: stats publish failed", self.name)
