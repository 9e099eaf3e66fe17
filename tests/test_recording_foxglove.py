"""Foxglove builders: schema-conformant SceneUpdate/FrameTransform dicts, geometry, errors, MCAP json channels."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from runtime import foxglove as fx
from runtime.recording import McapRecorder, iter_messages, summary

# Required keys as published in foxglove-sdk schemas/jsonschema (checked independently of our schema dicts).
ENTITY_REQUIRED = {
    "timestamp",
    "frame_id",
    "id",
    "lifetime",
    "frame_locked",
    "metadata",
    "arrows",
    "cubes",
    "spheres",
    "cylinders",
    "lines",
    "triangles",
    "texts",
    "models",
}
LINE_REQUIRED = {"type", "pose", "thickness", "scale_invariant", "points", "color", "colors", "indices"}
TF_REQUIRED = {"timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"}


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


def test_frame_messages_conform_to_schemas() -> None:
    msgs = fx.frame_messages(prefix="mimir/default/", **_frame())
    topics = {t: (name, schema, m) for t, name, schema, m in msgs}
    assert set(topics) == {"mimir/default/viz/tf", "mimir/default/viz/scene"}
    for name, schema, message in topics.values():
        assert schema["title"] == name
        assert fx.schema_errors(message, schema) == []
        json.dumps(message, allow_nan=False)  # JSON-able, no NaN
    tf = topics["mimir/default/viz/tf"][2]
    assert set(tf) >= TF_REQUIRED and tf["timestamp"] == {"sec": 3, "nsec": 250_000_000}
    scene = topics["mimir/default/viz/scene"][2]
    ids = [e["id"] for e in scene["entities"]]
    assert ids == ["ego", "agents", "lanes", "goal", "candidates", "plan"]
    for ent in scene["entities"]:
        assert set(ent) >= ENTITY_REQUIRED
        for ln in ent["lines"]:
            assert set(ln) >= LINE_REQUIRED and ln["type"] in (0, 1, 2)
            assert all(isinstance(p["x"], float) for p in ln["points"])
    by_id = {e["id"]: e for e in scene["entities"]}
    assert len(by_id["agents"]["cubes"]) == 2  # the NaN (absent) agent is skipped
    assert len(by_id["candidates"]["lines"]) == 20 and len(by_id["plan"]["lines"][0]["points"]) == 9
    assert by_id["goal"]["frame_id"] == "ego" and by_id["ego"]["frame_id"] == "world"
    assert {"key": "guidance_mode", "value": "dac"} in by_id["plan"]["metadata"]


def test_goal_cross_and_laplace_ellipse_geometry() -> None:
    mu, b = np.array([30.0, -2.0]), np.array([3.0, 0.8])
    ent = fx.goal_entity(mu, b, 0)
    cross_a, cross_b, ring = ent["lines"]
    centre = lambda ln: np.mean([[p["x"], p["y"]] for p in ln["points"]], axis=0)
    np.testing.assert_allclose(centre(cross_a), mu)
    np.testing.assert_allclose(centre(cross_b), mu)
    assert ring["type"] == 1  # LINE_LOOP closes the ellipse
    pts = np.array([[p["x"], p["y"]] for p in ring["points"]])
    semi = math.sqrt(2.0) * b  # 1-sigma of a Laplace is sqrt(2) b
    np.testing.assert_allclose(((pts - mu) / semi) ** 2 @ np.ones(2), 1.0, atol=1e-9)
    np.testing.assert_allclose(pts.max(axis=0) - pts.min(axis=0), 2 * semi, rtol=1e-2)


def test_cube_orientation_and_frame_transform() -> None:
    c = fx.cube(1.0, 2.0, math.pi / 2, 5.0, 2.0, 1.5, (1, 0, 0, 1))
    q = c["pose"]["orientation"]
    assert q["z"] == pytest.approx(math.sqrt(0.5)) and q["w"] == pytest.approx(math.sqrt(0.5))
    assert c["size"] == {"x": 5.0, "y": 2.0, "z": 1.5} and c["pose"]["position"]["z"] == 0.75
    tf = fx.frame_transform(np.array([10.0, 5.0, -math.pi]), 7)
    assert tf["translation"] == {"x": 10.0, "y": 5.0, "z": 0.0}
    assert abs(tf["rotation"]["z"]) == pytest.approx(1.0)


def test_missing_goal_and_plan_become_deletions() -> None:
    scene = fx.frame_scene(**_frame(goal_mu=None, goal_b=None, plan=None, candidates=None, guidance_mode=None))
    assert fx.schema_errors(scene, fx.SCENE_UPDATE_SCHEMA) == []
    assert {d["id"] for d in scene["deletions"]} == {"goal", "plan", "candidates"}
    assert all(d["type"] == 0 for d in scene["deletions"])
    assert [e["id"] for e in scene["entities"]] == ["ego", "agents", "lanes"]


def test_schema_errors_detects_non_conforming_messages() -> None:
    scene = fx.frame_scene(**_frame())
    del scene["entities"][0]["cubes"]
    scene["entities"][1]["cubes"][0]["color"]["a"] = "opaque"
    scene["entities"][2]["lines"][0]["type"] = 7
    scene["entities"][3]["timestamp"]["nsec"] = 2_000_000_000
    errors = fx.schema_errors(scene, fx.SCENE_UPDATE_SCHEMA)
    assert any("missing required 'cubes'" in e for e in errors)
    assert any("color.a: expected number" in e for e in errors)
    assert any("matches none of foxglove.LineType" in e for e in errors)
    assert any("maximum" in e for e in errors)
    assert fx.schema_errors({"x": True, "y": 0, "z": 0}, fx.SCENE_UPDATE_SCHEMA["properties"]["entities"]) != []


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


def test_scene_recorded_as_json_channel(tmp_path: Path) -> None:
    with McapRecorder(tmp_path / "viz.mcap", {"commit": "x"}) as rec:
        for k in range(3):
            frame = _frame(stamp_ns=1_000_000_000 * k, ego_pose=np.array([10.0 * k, 0.0, 0.0]))
            for topic, name, schema, message in fx.frame_messages(prefix="mimir/t/", **frame):
                rec.write_json(topic, name, schema, message, log_time_ns=frame["stamp_ns"])
    info = summary(tmp_path / "viz.mcap")
    assert info["topics"]["mimir/t/viz/scene"] == {"count": 3, "schema": fx.SCENE_UPDATE, "message_encoding": "json"}
    scenes = [json.loads(d) for t, _, _, d in iter_messages(tmp_path / "viz.mcap", topics="mimir/t/viz/scene")]
    assert [s["entities"][0]["cubes"][0]["pose"]["position"]["x"] for s in scenes] == [0.0, 10.0, 20.0]
