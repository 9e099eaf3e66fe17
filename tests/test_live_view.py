"""The live view: a real WebSocket client speaking Foxglove's protocol against the recorder's live server.

The SDK's server speaks the Foxglove WebSocket protocol (ws-protocol) under its current subprotocol name
`foxglove.sdk.v1`; it refuses the older name `foxglove.websocket.v1` for the same protocol, which is why the
client offers both and the server picks the new one.
"""

from __future__ import annotations

import asyncio
import base64
import json
import socket
import struct
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import websockets

from mimir.standins import synthetic_frame
from runtime import foxglove as fx
from runtime.live import LiveView, check_loopback, port_from_env
from runtime.node import Node
from runtime.recorder import Recorder
from runtime.recording_read import iter_messages
from runtime.transport import LocalNetwork
from schemas.messages import LatencyStats, ModuleStats, Plan, Truth
from tests.foxglove_decode import decoder
from tests.procs import free_base_port

SUBPROTOCOLS = ["foxglove.sdk.v1", "foxglove.websocket.v1"]
WANT = ("viz/scene", "viz/camera", "viz/lidar_bev", "viz/module_stats/fast_planner", "viz/plan_stats")


def _plan(n: int) -> Plan:
    rng = np.random.default_rng(n)
    return Plan(
        frame_id=n,
        stamp_ns=n * 500_000_000,
        poses=np.cumsum(np.full((8, 3), 1.5, np.float32), axis=0),
        mu=np.array([12.0, 1.0], np.float32),
        b=np.array([2.0, 0.5], np.float32),
        guidance_mode="fresh",
        candidate_scores=rng.random(20).astype(np.float32),
        candidates=rng.random((20, 8, 3)).astype(np.float32),
        e2e_latency_ms=9.0,
    )


def _truth(n: int) -> Truth:
    return Truth(
        frame_id=n,
        stamp_ns=n * 500_000_000,
        ego_state=np.array([2.0 * n, 0.0, 0.0, 10, 0, 0, 0]),
        agent_ids=np.arange(1),
        agents=np.array([[2.0 * n + 20, 3.5, 0.0, 9.0, 4.5, 1.9]]),
    )


class Feeder(threading.Thread):
    """Publishes frames, truth, plans and stats over zenoh until stopped (as world + planner would)."""

    def __init__(self, node: Node) -> None:
        super().__init__(daemon=True)
        self.node, self.stop = node, threading.Event()
        self.pubs = {t: node.publisher(t) for t in ("sensors/frame", "truth")}
        self.plan_pub = node.session.declare_publisher("mimir/default/plan")
        self.plan_bytes: list[bytes] = []  # exactly what went out, to compare with the recording
        self.stats = node.session.declare_publisher("mimir/default/stats/fast_planner")
        self.sent = 0

    def wait_matched(self, timeout_s: float = 20.0) -> None:
        """Block until the recorder's subscribers are connected: a put before that reaches no one."""
        deadline = time.monotonic() + timeout_s
        while not (all(p.matched for p in self.pubs.values())
                   and self.plan_pub.matching_status.matching and self.stats.matching_status.matching):
            if time.monotonic() > deadline:
                raise TimeoutError(f"no subscriber matched the feeder's publishers within {timeout_s} s")
            time.sleep(0.05)

    def run(self) -> None:
        from schemas.codec import encode

        n = 0
        while not self.stop.is_set() and n < 400:
            self.pubs["truth"].put(_truth(n))
            self.pubs["sensors/frame"].put(synthetic_frame(n))
            payload = encode(_plan(n))
            self.plan_bytes.append(payload)
            self.plan_pub.put(payload)
            ms = ModuleStats(
                node="fast_planner",
                window_s=1.0,
                fps=20.0 + n,
                latency={"total": LatencyStats(p50_ms=30.0, p95_ms=40.0, p99_ms=50.0, count=20)},
            )
            self.stats.put(encode(ms))
            n += 1
            self.sent = n
            self.stop.wait(0.1)


async def _watch(url: str, timeout_s: float = 30.0) -> dict[str, list[dict]]:
    """Connect, subscribe to the WANT channels once advertised, decode two messages of each."""
    got: dict[str, list[dict]] = {}
    async with websockets.connect(url, subprotocols=SUBPROTOCOLS, max_size=None) as ws:
        assert ws.subprotocol == "foxglove.sdk.v1"
        info = json.loads(await asyncio.wait_for(ws.recv(), 10))
        assert info["op"] == "serverInfo"
        channels: dict[int, dict] = {}
        subs: dict[int, tuple[str, object]] = {}
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not all(len(got.get(t, [])) >= 2 for t in WANT):
            try:
                raw = await asyncio.wait_for(ws.recv(), 2)
            except asyncio.TimeoutError:
                continue
            if isinstance(raw, str):
                msg = json.loads(raw)
                if msg["op"] != "advertise":
                    continue
                new = []
                for ch in msg["channels"]:
                    short = ch["topic"].removeprefix("mimir/default/")
                    if short in WANT and ch["id"] not in channels:
                        channels[ch["id"]] = ch
                        sub_id = len(subs) + 1
                        schema = (
                            ch["schema"].encode()
                            if ch["schemaEncoding"] == "jsonschema"
                            else base64.b64decode(ch["schema"])
                        )
                        subs[sub_id] = (short, decoder(ch["schemaName"], ch["schemaEncoding"], schema, ch["encoding"]))
                        new.append({"id": sub_id, "channelId": ch["id"]})
                if new:
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
            elif raw[0] == 0x01:  # Message Data: opcode, subscription id u32, log time u64, payload
                sub_id, _log_ns = struct.unpack_from("<IQ", raw, 1)
                short, decode = subs[sub_id]
                got.setdefault(short, []).append(decode(raw[13:]))
    return got


def test_a_foxglove_client_watches_the_live_view(tmp_path: Path) -> None:
    network = LocalNetwork(base_port=free_base_port(), shared_memory=False)
    rec_node = Node("recorder", network=network, stats_period_s=0)
    src = Node("world", network=network, stats_period_s=0)
    live = LiveView(port=0)
    recorder = Recorder(rec_node, tmp_path / "rec", live=live)
    feeder = Feeder(src)
    try:
        feeder.wait_matched()
        feeder.start()
        got = asyncio.run(_watch(live.url))
        feeder.stop.set()
        feeder.join(timeout=10)
        deadline = time.monotonic() + 10  # let the last plans in flight reach the recorder before it closes
        while time.monotonic() < deadline and min(
                recorder.mcap.counters()["messages_per_topic"].get(t, 0)
                for t in ("mimir/default/viz/plan_stats", "mimir/default/plan")) < feeder.sent:
            time.sleep(0.05)  # both the application channel and its viz channel (they arrive independently)
    finally:
        feeder.stop.set()
        feeder.join(timeout=10)
        recorder.close()
        src.close()
        rec_node.close()
    for topic in WANT:
        assert len(got.get(topic, [])) >= 2, (topic, {k: len(v) for k, v in got.items()})
    scene = got["viz/scene"][-1]
    assert {e["id"] for e in scene["entities"]} >= {"ego", "agents", "goal", "candidates", "plan"}
    cam = got["viz/camera"][-1]
    assert cam["format"] == "jpeg" and base64.b64decode(cam["data"])[:2] == b"\xff\xd8"
    assert got["viz/lidar_bev"][-1]["format"] == "png"
    assert got["viz/module_stats/fast_planner"][-1]["latency"]["total"]["p99_ms"] == 50.0
    plan_stats = got["viz/plan_stats"][-1]
    assert plan_stats["guidance_mode"] == "fresh" and len(plan_stats["candidate_scores"]) == 20
    # the same channels went into the recording, next to every application message
    recorded = list(iter_messages(tmp_path / "rec" / "session.mcap"))
    topics = [t for t, _l, _p, _d in recorded]
    assert topics.count("mimir/default/plan") == feeder.sent == topics.count("mimir/default/viz/plan_stats")
    # the msgpack application channel holds the published bytes unchanged
    assert [d for t, _l, _p, d in recorded if t == "mimir/default/plan"] == feeder.plan_bytes


def test_the_old_subprotocol_name_alone_is_refused_and_nothing_breaks() -> None:
    live = LiveView(port=0)

    async def old() -> None:
        async with websockets.connect(live.url, subprotocols=["foxglove.websocket.v1"]):
            pass

    try:
        with pytest.raises(websockets.exceptions.InvalidStatus):
            asyncio.run(old())
    finally:
        live.close()


def _listening_addresses(port: int) -> list[str]:
    """Local addresses of the LISTEN sockets on `port`, from /proc/net/tcp and tcp6."""
    found = []
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            rows = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for row in rows:
            local, state = row.split()[1], row.split()[3]
            addr, hex_port = local.split(":")
            if int(hex_port, 16) == port and state == "0A":
                found.append(addr)
    return found


def _outward_address() -> str | None:
    """This host's address on its default route (a UDP connect sends nothing), or None."""
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.connect(("10.255.255.255", 9))
            return s.getsockname()[0]
    except OSError:
        return None


def test_the_live_socket_is_loopback_only() -> None:
    for bad in ("0.0.0.0", "::", "192.168.1.10", "localhost", "example.org"):
        with pytest.raises(ValueError, match="loopback only"):
            LiveView(port=0, host=bad)
    assert check_loopback("::1") == "::1"
    live = LiveView(port=0)
    try:
        addrs = _listening_addresses(live.port)
        assert addrs == ["0100007F"], addrs  # 127.0.0.1, little-endian hex; nothing on 0.0.0.0 or ::
        others = {
            a
            for a in (*socket.gethostbyname_ex(socket.gethostname())[2], _outward_address())
            if a and not a.startswith("127.")
        }
        for addr in others:  # a non-loopback address of this host cannot reach it
            with pytest.raises(OSError), socket.create_connection((addr, live.port), timeout=2):
                pass
    finally:
        live.close()


def test_bad_live_ports_are_one_line_errors(monkeypatch: pytest.MonkeyPatch) -> None:
    with pytest.raises(ValueError, match="0..65535"):
        LiveView(port=70000)
    monkeypatch.setenv("MIMIR_LIVE_PORT", "eighty")
    with pytest.raises(ValueError, match="must be a port number"):
        port_from_env()
    monkeypatch.setenv("MIMIR_LIVE_PORT", "")
    assert port_from_env(None) is None
    busy = LiveView(port=0)
    try:
        with pytest.raises(ValueError, match="cannot start the live view"):
            LiveView(port=busy.port)
    finally:
        busy.close()


def test_a_slow_viewer_loses_frames_instead_of_queueing_them() -> None:
    """A viewer that stops reading gets a bounded backlog: logging never waits, the excess is dropped."""
    live = LiveView(port=0, backlog=4)
    rng = np.random.default_rng(0)
    msg = fx.sdk_message(fx.CAMERA_TOPIC, fx.camera_image(rng.integers(0, 255, (256, 512, 3), np.uint8), 1))
    sent = 600  # ~100 KB each of noise: far more than the kernel's socket buffers hold

    async def slow() -> int:
        async with websockets.connect(live.url, subprotocols=SUBPROTOCOLS, max_size=None, max_queue=1) as ws:
            live.log("mimir/default/viz/camera", msg, 0)  # advertise
            channel = None
            while channel is None:
                m = json.loads(await asyncio.wait_for(ws.recv(), 10))
                if m["op"] == "advertise":
                    channel = m["channels"][0]["id"]
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": channel}]}))
            await asyncio.sleep(0.5)
            for i in range(sent):  # returns at once each time although nobody reads
                live.log("mimir/default/viz/camera", msg, i + 1)
            received = 0
            while True:
                try:
                    raw = await asyncio.wait_for(ws.recv(), 3)
                except asyncio.TimeoutError:
                    return received
                received += isinstance(raw, bytes) and raw[0] == 0x01

    try:
        received = asyncio.run(slow())
    finally:
        live.close()
    print(f"slow viewer: {received} of {sent} frames")
    assert 0 < received < sent, received


def test_launch_and_demo_pass_the_live_port_to_the_recorder_unit() -> None:
    from runtime.live import RECORDER_UNIT, with_live
    from runtime.profiles import resolve_profile, units_for_profile

    for name in ("sim", "vehicle"):
        units = {u.name: u for u in units_for_profile(with_live(resolve_profile(name), 8799))}
        assert units[RECORDER_UNIT].extra_args[-2:] == ("--live-port", "8799"), name
        assert all("--live-port" not in u.extra_args for n, u in units.items() if n != RECORDER_UNIT)
    plain = {u.name: u for u in units_for_profile(resolve_profile("sim"))}
    rec = plain[RECORDER_UNIT]
    assert "--live-port" not in rec.extra_args and "--live-port" not in rec.exec_start  # off by default
