"""Foxglove mapping: SDK-typed scene/transform/images and JSON plot channels, decoded from their own schemas."""

from __future__ import annotations

import base64
import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from runtime import foxglove as fx
from runtime.recording import McapRecorder
from runtime.recording_read import iter_messages, recover, summary
from runtime.wal import WalChannel, WalWriter, read_wal, wal_path
from schemas.arrays import MessageError
from schemas.codec import encode
from schemas.messages import Episode, LatencyStats, ModuleStats, Plan, Truth
from tests.foxglove_decode import decoder


def _frame(**overrides):
    rng = np.random.default_rng(0)
    scene = {
        "stamp_ns": 3_250_000_000,
        "ego_pose": np.array([100.0, -4.0, 0.2]),
        "agents": np.array([[120.0, -4.0, 0.1, 25.0, 5.0, 2.0], [np.nan] * 6, [90.0, 0.0, 0.0, 20.0, 4.5, 1.9]]),
        "lanes": [np.array([[0.0, 0.0], [200.0, 0.0]]), np.array([[0.0, -4.0], [100.0, -4.0], [200.0, -4.5]])],
        "goal_mu": np.array([42.0, 1.5]),
        "goal_b": np.array([2.0, 0.5]),
        "candidates": np.cumsum(rng.uniform(0, 3, size=(20, 8, 3)), axis=1),
        "plan": np.cumsum(np.full((8, 3), 2.0), axis=0),
        "candidate_scores": rng.uniform(size=20),
        "guidance_mode": "dac",
    }
    scene.update(overrides)
    return scene


def _decode(msg: fx.VizMessage) -> dict:
    return decoder(msg.schema_name, msg.schema_encoding, msg.schema_data, msg.message_encoding)(msg.data)


def _points(line: dict) -> np.ndarray:
    return np.array([[p.get("x", 0.0), p.get("y", 0.0)] for p in line["points"]])


def test_scene_uses_the_sdk_schema_and_decodes() -> None:
    msg = fx.sdk_message(fx.SCENE_TOPIC, fx.frame_scene(**_frame()))
    assert (msg.schema_name, msg.schema_encoding, msg.message_encoding) == (
        "foxglove.SceneUpdate",
        "protobuf",
        "protobuf",
    )
    scene = _decode(msg)
    by_id = {e["id"]: e for e in scene["entities"]}
    assert list(by_id) == ["ego", "agents", "lanes", "goal", "candidates", "plan"]
    assert len(by_id["agents"]["cubes"]) == 2  # the NaN (absent) agent is skipped
    assert len(by_id["candidates"]["lines"]) == 20 and len(by_id["plan"]["lines"][0]["points"]) == 9
    assert by_id["goal"]["frame_id"] == "ego" and by_id["ego"]["frame_id"] == "world"
    assert {"key": "guidance_mode", "value": "dac"} in by_id["plan"]["metadata"]
    assert by_id["ego"]["timestamp"] in ("1970-01-01T00:00:03.250Z",)  # protobuf Timestamp as JSON
    assert scene.get("deletions", []) == []


def test_goal_cross_and_laplace_ellipse_geometry() -> None:
    mu, b = np.array([30.0, -2.0]), np.array([3.0, 0.8])
    scene = _decode(fx.sdk_message("t", fx.frame_scene(**_frame(goal_mu=mu, goal_b=b))))
    ent = next(e for e in scene["entities"] if e["id"] == "goal")
    cross_a, cross_b, ring = ent["lines"]
    np.testing.assert_allclose(_points(cross_a).mean(axis=0), mu)
    np.testing.assert_allclose(_points(cross_b).mean(axis=0), mu)
    assert ring["type"] == "LINE_LOOP"  # closes the ellipse
    pts = _points(ring)
    semi = math.sqrt(2.0) * b  # 1-sigma of a Laplace is sqrt(2) b
    np.testing.assert_allclose(((pts - mu) / semi) ** 2 @ np.ones(2), 1.0, atol=1e-6)


def test_cube_orientation_and_frame_transform() -> None:
    tf = _decode(fx.sdk_message(fx.TF_TOPIC, fx.frame_transform(np.array([10.0, 5.0, math.pi / 2]), 7)))
    assert (tf["parent_frame_id"], tf["child_frame_id"]) == ("world", "ego")
    assert tf["translation"] == {"x": 10.0, "y": 5.0}  # protobuf JSON leaves out zero fields
    assert tf["rotation"]["z"] == pytest.approx(math.sqrt(0.5)) and tf["rotation"]["w"] == pytest.approx(math.sqrt(0.5))
    scene = _decode(fx.sdk_message("t", fx.frame_scene(**_frame(ego_pose=np.array([1.0, 2.0, math.pi / 2])))))
    ego = scene["entities"][0]["cubes"][0]
    assert ego["pose"]["position"]["x"] == 1.0 and ego["pose"]["orientation"]["z"] == pytest.approx(math.sqrt(0.5))


def test_missing_goal_and_plan_become_deletions() -> None:
    update = fx.frame_scene(**_frame(goal_mu=None, goal_b=None, plan=None, candidates=None, guidance_mode=None))
    scene = _decode(fx.sdk_message("t", update))
    assert {d["id"] for d in scene["deletions"]} == {"goal", "plan", "candidates"}
    assert [e["id"] for e in scene["entities"]] == ["ego", "agents", "lanes"]


@pytest.mark.parametrize(
    ("override", "match"),
    [
        ({"ego_pose": np.zeros(2)}, "ego_pose must have shape"),
        ({"agents": np.zeros((3, 5))}, "agents must have shape"),
        ({"goal_b": np.array([1.0, 0.0])}, "goal b must be > 0"),
        ({"goal_mu": np.array([np.nan, 0.0])}, "NaN"),
        ({"goal_b": None}, "together"),
        ({"candidates": np.zeros((20, 8, 2))}, "candidates must have shape"),
        ({"plan": np.zeros(8)}, "plan must have 2 dimensions"),
        ({"lanes": [np.zeros((1, 2))]}, "lane 0"),
        ({"candidate_scores": np.zeros(3)}, "candidate scores must have shape"),
        ({"stamp_ns": -5}, "stamp_ns"),
    ],
)
def test_bad_inputs_give_clear_errors(override: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        fx.frame_scene(**_frame(**override))


def test_images_are_compressed_images_that_decode_back() -> None:
    camera = np.zeros((64, 256, 3), np.uint8)
    camera[:32] = (140, 185, 235)  # sky, RGB
    cam = _decode(fx.sdk_message(fx.CAMERA_TOPIC, fx.camera_image(camera, 5)))
    assert cam["format"] == "jpeg"
    bgr = cv2.imdecode(np.frombuffer(base64.b64decode(cam["data"]), np.uint8), cv2.IMREAD_COLOR)
    assert bgr.shape == (64, 256, 3) and abs(int(bgr[5, 5, 0]) - 235) < 8  # blue channel of the sky
    hist = np.zeros((1, 64, 64), np.uint8)
    hist[0, 10, 20] = 2
    lid = _decode(fx.sdk_message(fx.LIDAR_TOPIC, fx.lidar_image(hist, 5)))
    gray = cv2.imdecode(np.frombuffer(base64.b64decode(lid["data"]), np.uint8), cv2.IMREAD_UNCHANGED)
    assert lid["format"] == "png" and gray[10, 20] == 2 * fx.LIDAR_GAIN and gray.sum() == 2 * fx.LIDAR_GAIN
    with pytest.raises(ValueError, match="camera must be"):
        fx.camera_image(np.zeros((4, 4), np.uint8), 0)
    with pytest.raises(ValueError, match="lidar_bev must be"):
        fx.lidar_image(np.zeros((2, 4, 4), np.uint8), 0)


def _truth_and_plan(frame_id: int = 3) -> tuple[Truth, Plan]:
    rng = np.random.default_rng(1)
    truth = Truth(
        frame_id=frame_id,
        ego_state=np.array([5.0, 1.0, 0.1, 10, 0, 0, 0]),
        agent_ids=np.arange(2),
        agents=np.array([[20.0, 1.0, 0.0, 9.0, 4.5, 1.9], [30.0, 4.0, 0.0, 9.0, 4.5, 1.9]]),
    )
    plan = Plan(
        frame_id=frame_id,
        stamp_ns=1_500_000_000,
        poses=rng.random((8, 3)).astype(np.float32),
        mu=np.ones(2, np.float32),
        b=np.ones(2, np.float32),
        guidance_mode="linear",
        guidance_age_frames=1,
        guidance_age_s=0.5,
        candidate_scores=rng.random(20).astype(np.float32),
        candidates=rng.random((20, 8, 3)).astype(np.float32),
        e2e_latency_ms=12.5,
    )
    return truth, plan


def test_viz_builder_maps_every_sample(frame_factory) -> None:
    builder = fx.VizBuilder()
    truth, plan = _truth_and_plan()
    assert builder.feed("truth", encode(truth)) == []
    out = {m.topic: m for m in builder.feed("plan", encode(plan))}
    assert set(out) == {fx.TF_TOPIC, fx.SCENE_TOPIC, fx.PLAN_TOPIC}
    stats = _decode(out[fx.PLAN_TOPIC])
    assert stats["guidance_mode"] == "linear" and stats["guidance_mode_index"] == 2
    assert stats["e2e_latency_ms"] == 12.5 and len(stats["candidate_scores"]) == 20
    assert stats["best_score"] == pytest.approx(float(np.max(plan.candidate_scores)))
    frame_msgs = builder.feed("sensors/frame", encode(frame_factory(4)))
    assert [m.topic for m in frame_msgs] == [fx.CAMERA_TOPIC, fx.LIDAR_TOPIC]
    assert all(m.schema_name == "foxglove.CompressedImage" for m in frame_msgs)
    ms = ModuleStats(
        node="fast_planner",
        window_s=1.0,
        fps=19.5,
        latency={"total": LatencyStats(p50_ms=30.0, p95_ms=40.0, p99_ms=50.0, count=20)},
    )
    (s,) = builder.feed("stats/fast_planner", encode(ms))
    assert s.topic == "viz/module_stats/fast_planner"
    assert _decode(s)["latency"]["total"]["p99_ms"] == 50.0 and _decode(s)["fps"] == 19.5
    (e,) = builder.feed(
        "episode",
        encode(
            Episode(event="end", episode=2, scenario="exit", seed=9, scores={"epdms": 0.7, "route_completion": 0.9})
        ),
    )
    assert _decode(e)["scores"] == {"epdms": 0.7, "route_completion": 0.9}
    lone = builder.feed("plan", encode(_truth_and_plan(frame_id=77)[1]))  # no truth for it: plot only
    assert [m.topic for m in lone] == [fx.PLAN_TOPIC]
    assert builder.feed("guidance", b"") == []
    with pytest.raises(MessageError):
        builder.feed("plan", b"\x00garbage")


def test_protobuf_channels_recorded_and_recovered_from_the_wal(tmp_path: Path) -> None:
    """SDK schemas are binary descriptor sets: registered as `protobuf`, kept through the WAL and `recover`."""
    path = tmp_path / "viz.mcap"
    rec = McapRecorder(path, {"commit": "x"}, wal=True)
    for k in range(3):
        msg = fx.sdk_message(fx.SCENE_TOPIC, fx.frame_scene(**_frame(ego_pose=np.array([10.0 * k, 0.0, 0.0]))))
        rec.raw_channel(
            "mimir/t/viz/scene", msg.schema_name, msg.schema_encoding, msg.schema_data, msg.message_encoding
        )
        rec.write("mimir/t/viz/scene", msg.data, log_time_ns=k + 1, publish_time_ns=k + 1)
    # no close(): as if the recorder was SIGKILLed with everything still in the open chunk
    wal = read_wal(wal_path(path))
    assert not wal.torn and len(wal.messages) == 3
    assert next(iter(wal.channels.values())).schema_data == msg.schema_data
    report = recover(path, tmp_path / "fixed.mcap")
    assert report["messages"] == 3
    info = summary(tmp_path / "fixed.mcap")
    assert info["topics"]["mimir/t/viz/scene"]["message_encoding"] == "protobuf"
    xs = [
        _decode(fx.VizMessage("t", msg.schema_name, "protobuf", msg.schema_data, "protobuf", d))["entities"][0]
        for _t, _l, _p, d in iter_messages(tmp_path / "fixed.mcap")
    ]
    assert [e["cubes"][0]["pose"]["position"].get("x", 0.0) for e in xs] == [0.0, 10.0, 20.0]


def test_wal_keeps_text_and_binary_schemas(tmp_path: Path) -> None:
    w = WalWriter(tmp_path / "x.wal")
    w.channel(WalChannel(1, "a", "mimir.Plan/1", "jsonschema", b'{"type":"object"}', "msgpack"))
    w.channel(WalChannel(2, "b", "foxglove.SceneUpdate", "protobuf", bytes(range(256)), "protobuf"))
    w.close(delete=False)
    chans = read_wal(tmp_path / "x.wal").channels
    assert chans[1].schema_data == b'{"type":"object"}' and chans[2].schema_data == bytes(range(256))


def test_raw_channel_refuses_unknown_encodings(tmp_path: Path) -> None:
    with McapRecorder(tmp_path / "r.mcap", {}) as rec, pytest.raises(ValueError, match="encodings must be"):
        rec.raw_channel("x", "foxglove.SceneUpdate", "ros2msg", b"", "cdr")


def test_the_recorder_unpacks_each_payload_once(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The envelope's publish time and the Foxglove channels come from one msgpack unpack of each payload (the
    recorder's hour-long soak paid for two); the viz channels are the same as the builder's from the bytes."""
    import msgpack

    from runtime.node import Node
    from runtime.recorder import Recorder
    from runtime.recording_read import iter_messages
    from runtime.transport import LocalNetwork
    from schemas.service_table import prefix
    from tests.procs import free_base_port

    truth, plan = _truth_and_plan()
    builder = fx.VizBuilder()
    builder.feed("truth", encode(truth))
    want = sorted(m.topic for m in builder.feed("plan", encode(plan)))
    node = Node("recorder", network=LocalNetwork(base_port=free_base_port(), shared_memory=False), stats_period_s=0)
    recorder = Recorder(node, tmp_path / "rec")
    calls = []
    unpackb = msgpack.unpackb
    monkeypatch.setattr(msgpack, "unpackb", lambda *a, **k: calls.append(1) or unpackb(*a, **k))
    try:
        for name, msg in (("truth", truth), ("plan", plan)):
            recorder._write(f"{prefix(node.namespace)}{name}", encode(msg), 1)
    finally:
        monkeypatch.undo()
        recorder.close()
        node.close()
    assert len(calls) == 2  # one per payload
    topics = sorted({topic for topic, *_ in iter_messages(tmp_path / "rec")})
    assert [t for t in topics if "/viz/" in t] == [prefix(node.namespace) + t for t in want]
