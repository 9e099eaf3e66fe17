"""Node base: typed pub/sub over a loopback mesh, reject counting, liveliness, latest-only delivery, shutdown."""

from __future__ import annotations

import contextlib
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from mimir.standins import synthetic_frame
from runtime.node import Node
from runtime.transport import LocalNetwork, check_local_endpoint, local_config
from schemas.codec import decode
from schemas.messages import ModuleStats, Plan
from schemas.service_table import key, stats_key
from tests.procs import alive, free_base_port, mimir, start, stop


def wait_until(cond, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.05)
    return False


@pytest.fixture
def network() -> LocalNetwork:
    return LocalNetwork(base_port=free_base_port(), shared_memory=False)


def test_config_refuses_non_loopback_endpoints() -> None:
    for bad in ("tcp/0.0.0.0:7447", "tcp/[::]:0", "udp/224.0.0.224:7446", "tcp/10.0.0.1:7447"):
        with pytest.raises(ValueError):
            check_local_endpoint(bad)
    cfg = local_config(["tcp/127.0.0.1:17000"], [])
    assert "false" in cfg.get_json("scouting/multicast/enabled")
    assert cfg.get_json("listen/endpoints") == '["tcp/127.0.0.1:17000"]'


def test_a_publisher_says_when_a_subscriber_is_connected(network: LocalNetwork) -> None:
    world = Node("world", network=network, stats_period_s=0)
    try:
        pub = world.publisher("sensors/frame")
        assert not pub.matched  # nobody subscribes yet: a put now would reach no one
        planner = Node("fast_planner", network=network, stats_period_s=0)
        try:
            planner.subscribe("sensors/frame", lambda _m: None, depth=1)
            assert wait_until(lambda: pub.matched)
        finally:
            planner.close()
        assert wait_until(lambda: not pub.matched)
    finally:
        world.close()


def test_typed_pubsub_rejects_and_liveliness(network: LocalNetwork) -> None:
    world = Node("world", network=network, stats_period_s=0)
    planner = Node("fast_planner", network=network, stats_period_s=0)
    got: list = []
    peers: list[tuple[str, bool]] = []
    try:
        planner.subscribe("sensors/frame", got.append, depth=16)
        planner.watch_peers(lambda n, a: peers.append((n, a)))
        assert wait_until(lambda: ("world", True) in peers)
        pub = world.publisher("sensors/frame")
        raw = world.session.declare_publisher(key("default", "sensors/frame"))
        assert wait_until(lambda: pub.matched and raw.matching_status.matching), "the planner never matched"
        pub.put(synthetic_frame(1, 0.5))
        raw.put(b"\x93garbage")
        bad = synthetic_frame(2, 0.5)
        bad.ego_pose = np.array([np.nan, 0.0, 0.0])  # bypasses construction-time validation
        pub.put(bad)
        assert wait_until(lambda: len(got) == 1 and sum(planner.stats.rejected.values()) == 2)
        assert got[0].frame_id == 1
        assert planner.stats.rejected == {"malformed": 1, "non_finite": 1}
        with pytest.raises(TypeError):
            pub.put(Plan.model_construct())
        world.close()
        assert wait_until(lambda: ("world", False) in peers), "DELETE of the token seen"
    finally:
        world.close()
        planner.close()


@contextlib.contextmanager
def busy_frame_subscriber(network: LocalNetwork) -> Iterator[tuple[Node, Node, list[int], threading.Event]]:
    """A world node and a planner node whose frame handler (ring of 1) blocks on each frame until released:
    -> (world, planner, frame ids handled, release)."""
    world = Node("world", network=network, stats_period_s=0)
    planner = Node("fast_planner", network=network, stats_period_s=0)
    got: list[int] = []
    release = threading.Event()

    def slow(msg) -> None:
        got.append(msg.frame_id)
        release.wait(5.0)

    try:
        planner.subscribe("sensors/frame", slow, depth=1)
        time.sleep(0.8)
        yield world, planner, got, release
    finally:
        release.set()
        world.close()
        planner.close()


def test_ring_channel_keeps_only_the_newest(network: LocalNetwork) -> None:
    with busy_frame_subscriber(network) as (world, planner, got, release):
        pub = world.publisher("sensors/frame")
        pub.put(synthetic_frame(0, 0.5))
        assert wait_until(lambda: got == [0])
        for n in range(1, 30):  # the handler is busy: these overwrite each other in the ring
            pub.put(synthetic_frame(n, 0.5))
        time.sleep(0.5)
        release.set()
        assert wait_until(lambda: len(got) == 2)
        time.sleep(0.3)
        assert got == [0, 29]
        # counted, not silently lost (28 if every frame arrived; the transport may itself drop some in a burst)
        assert 1 <= planner.stats.counters["superseded:sensors/frame"] <= 28


def test_garbage_flood_does_not_displace_a_valid_message(network: LocalNetwork) -> None:
    """Malformed payloads are dropped on arrival, before the ring: the valid frame waiting behind a busy handler
    is still delivered (the chaos run lost a real frame to a burst of garbage on sensors/frame)."""
    with busy_frame_subscriber(network) as (world, planner, got, release):
        pub = world.publisher("sensors/frame")
        raw = world.session.declare_publisher(key("default", "sensors/frame"))
        pub.put(synthetic_frame(0, 0.5))
        assert wait_until(lambda: got == [0])
        pub.put(synthetic_frame(1, 0.5))  # waits in the ring while the handler is busy
        for i in range(60):
            raw.put(b"\x93garbage" if i % 2 else bytes([0x81, 0xa6]) + b"schema")
        assert wait_until(lambda: sum(planner.stats.rejected.values()) == 60)
        release.set()
        assert wait_until(lambda: got == [0, 1])


def test_stats_published_at_one_hertz(network: LocalNetwork) -> None:
    world = Node("world", network=network, stats_period_s=0.2)
    tool = Node("tool", network=network, listen=False, stats_period_s=0)
    seen: list[ModuleStats] = []
    try:
        sub = tool.session.declare_subscriber(
            stats_key("default", "world"), lambda s: seen.append(decode(s.payload.to_bytes(), ModuleStats))
        )
        world.stats.record("perception", 3.0)
        world.stats.frame_processed()
        assert wait_until(lambda: len(seen) >= 2)
        assert seen[-1].node == "world" and "perception" in seen[-1].latency
        sub.undeclare()
    finally:
        world.close()
        tool.close()


def test_service_exits_cleanly_on_sigterm(tmp_path: Path) -> None:
    port = free_base_port()
    p = start(
        mimir("service", "slow_guidance", "--base-port", str(port), "--model-factory",
              "mimir.standins:make_guidance"),
        tmp_path / "g.log",
    )
    try:
        assert wait_until(lambda: "ready" in (tmp_path / "g.log").read_text(), 120), (tmp_path / "g.log").read_text()
        p.send_signal(signal.SIGTERM)
        assert p.wait(timeout=90) == 0  # exits by itself with code 0 (generous bound: shared, noisy machine)
    finally:
        stop([p])
    assert not alive(p.pid)


def test_zenoh_sessions_close_without_hanging(network: LocalNetwork) -> None:
    n = Node("recorder", network=network, stats_period_s=0.1)
    n.subscribe("plan", lambda m: None)
    t0 = time.monotonic()
    n.close()
    assert time.monotonic() - t0 < 3.0
    with pytest.raises(zenoh.ZError):
        n.session.declare_publisher("mimir/default/x").put(b"1")
