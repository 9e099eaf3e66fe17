"""Foxglove visualisation messages (JSON, Foxglove's well-known schemas) built from plain numpy inputs.

The recorder writes these as `json` channels with schema encoding `jsonschema` and the schema names
`foxglove.SceneUpdate` / `foxglove.FrameTransform`, which is what Foxglove's 3D panel recognises (runtime
reference section 5). Application topics stay msgpack; only these channels are JSON.

Frames: `world` (NAVSIM world frame, x/y metres, heading counter-clockwise) and `ego` (x forward, y left),
linked by a FrameTransform world -> ego per frame. Foxglove is z-up right-handed, so NAVSIM axes map as is.
Schema dicts follow the field structure of foxglove-sdk `schemas/jsonschema/*.json` (written out here, no
external `$ref`, which Foxglove does not resolve).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from schemas.world_types import EGO_LENGTH_M, EGO_WIDTH_M

SCENE_UPDATE = "foxglove.SceneUpdate"
FRAME_TRANSFORM = "foxglove.FrameTransform"
WORLD_FRAME = "world"
EGO_FRAME = "ego"
SCENE_TOPIC = "viz/scene"
TF_TOPIC = "viz/tf"
LAPLACE_SIGMA_PER_B = math.sqrt(2.0)  # a Laplace(mu, b) has standard deviation sqrt(2) * b

RGBA = tuple[float, float, float, float]
EGO_RGBA: RGBA = (0.1, 0.45, 0.95, 0.9)
AGENT_RGBA: RGBA = (0.95, 0.55, 0.1, 0.85)
LANE_RGBA: RGBA = (0.7, 0.7, 0.7, 0.8)
GOAL_RGBA: RGBA = (0.9, 0.1, 0.1, 1.0)
ELLIPSE_RGBA: RGBA = (0.9, 0.1, 0.1, 0.6)
CANDIDATE_RGBA: RGBA = (0.3, 0.8, 0.3, 0.35)
PLAN_RGBA: RGBA = (0.1, 0.9, 0.2, 1.0)

# --------------------------------------------------------------------------------------------------------
# JSON schemas (field structure of foxglove-sdk schemas/jsonschema).
# --------------------------------------------------------------------------------------------------------


def _obj(title: str, properties: dict[str, Any], required: Sequence[str] | None = None) -> dict[str, Any]:
    return {
        "title": title,
        "type": "object",
        "properties": properties,
        "required": list(properties if required is None else required),
    }


def _num() -> dict[str, str]:
    return {"type": "number"}


def _array(items: dict[str, Any]) -> dict[str, Any]:
    return {"type": "array", "items": items}


def _enum(title: str, values: dict[str, int]) -> dict[str, Any]:
    return {"title": title, "oneOf": [{"title": k, "const": v} for k, v in values.items()]}


def _time_schema(title: str = "time", signed_sec: bool = False) -> dict[str, Any]:
    sec: dict[str, Any] = {"type": "integer"} if signed_sec else {"type": "integer", "minimum": 0}
    return {
        "type": "object",
        "title": title,
        "properties": {"sec": sec, "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999}},
        "required": ["sec", "nsec"],
    }


def _vector3() -> dict[str, Any]:
    return _obj("foxglove.Vector3", {"x": _num(), "y": _num(), "z": _num()})


def _point3() -> dict[str, Any]:
    return _obj("foxglove.Point3", {"x": _num(), "y": _num(), "z": _num()})


def _quaternion() -> dict[str, Any]:
    return _obj("foxglove.Quaternion", {"x": _num(), "y": _num(), "z": _num(), "w": _num()})


def _pose() -> dict[str, Any]:
    return _obj("foxglove.Pose", {"position": _vector3(), "orientation": _quaternion()})


def _color() -> dict[str, Any]:
    return _obj("foxglove.Color", {"r": _num(), "g": _num(), "b": _num(), "a": _num()})


def _primitive_schemas() -> dict[str, dict[str, Any]]:
    index = _array({"type": "integer", "minimum": 0})
    return {
        "arrows": _obj(
            "foxglove.ArrowPrimitive",
            {
                "pose": _pose(),
                "shaft_length": _num(),
                "shaft_diameter": _num(),
                "head_length": _num(),
                "head_diameter": _num(),
                "color": _color(),
            },
        ),
        "cubes": _obj("foxglove.CubePrimitive", {"pose": _pose(), "size": _vector3(), "color": _color()}),
        "spheres": _obj("foxglove.SpherePrimitive", {"pose": _pose(), "size": _vector3(), "color": _color()}),
        "cylinders": _obj(
            "foxglove.CylinderPrimitive",
            {"pose": _pose(), "size": _vector3(), "bottom_scale": _num(), "top_scale": _num(), "color": _color()},
        ),
        "lines": _obj(
            "foxglove.LinePrimitive",
            {
                "type": _enum("foxglove.LineType", {"LINE_STRIP": 0, "LINE_LOOP": 1, "LINE_LIST": 2}),
                "pose": _pose(),
                "thickness": _num(),
                "scale_invariant": {"type": "boolean"},
                "points": _array(_point3()),
                "color": _color(),
                "colors": _array(_color()),
                "indices": index,
            },
        ),
        "triangles": _obj(
            "foxglove.TriangleListPrimitive",
            {
                "pose": _pose(),
                "points": _array(_point3()),
                "color": _color(),
                "colors": _array(_color()),
                "indices": index,
            },
        ),
        "texts": _obj(
            "foxglove.TextPrimitive",
            {
                "pose": _pose(),
                "billboard": {"type": "boolean"},
                "font_size": _num(),
                "scale_invariant": {"type": "boolean"},
                "color": _color(),
                "text": {"type": "string"},
            },
        ),
        "models": _obj(
            "foxglove.ModelPrimitive",
            {
                "pose": _pose(),
                "scale": _vector3(),
                "color": _color(),
                "override_color": {"type": "boolean"},
                "url": {"type": "string"},
                "media_type": {"type": "string"},
                "data": {"type": "string", "contentEncoding": "base64"},
            },
        ),
    }


def scene_update_schema() -> dict[str, Any]:
    """JSON schema of foxglove.SceneUpdate (deletions + entities with every primitive list)."""
    entity_props: dict[str, Any] = {
        "timestamp": _time_schema(),
        "frame_id": {"type": "string"},
        "id": {"type": "string"},
        "lifetime": _time_schema("duration", signed_sec=True),
        "frame_locked": {"type": "boolean"},
        "metadata": _array(_obj("foxglove.KeyValuePair", {"key": {"type": "string"}, "value": {"type": "string"}})),
    }
    entity_props.update({name: _array(schema) for name, schema in _primitive_schemas().items()})
    deletion = _obj(
        "foxglove.SceneEntityDeletion",
        {
            "timestamp": _time_schema(),
            "type": _enum("foxglove.SceneEntityDeletionType", {"MATCHING_ID": 0, "ALL": 1}),
            "id": {"type": "string"},
        },
    )
    schema = _obj(
        SCENE_UPDATE,
        {"deletions": _array(deletion), "entities": _array(_obj("foxglove.SceneEntity", entity_props))},
    )
    schema["description"] = "An update to the entities displayed in a 3D scene"
    return schema


def frame_transform_schema() -> dict[str, Any]:
    """JSON schema of foxglove.FrameTransform."""
    return _obj(
        FRAME_TRANSFORM,
        {
            "timestamp": _time_schema(),
            "parent_frame_id": {"type": "string"},
            "child_frame_id": {"type": "string"},
            "translation": _vector3(),
            "rotation": _quaternion(),
        },
    )


SCENE_UPDATE_SCHEMA = scene_update_schema()
FRAME_TRANSFORM_SCHEMA = frame_transform_schema()
SCHEMAS: dict[str, dict[str, Any]] = {SCENE_UPDATE: SCENE_UPDATE_SCHEMA, FRAME_TRANSFORM: FRAME_TRANSFORM_SCHEMA}


def schema_errors(obj: Any, schema: dict[str, Any], where: str = "$") -> list[str]:
    """Check `obj` against the JSON-schema subset used above (type, properties, required, items, oneOf/const,
    minimum/maximum); returns readable errors, empty when it conforms. No `jsonschema` dependency needed."""
    errors: list[str] = []
    if "oneOf" in schema:
        if not any(not schema_errors(obj, option, where) for option in schema["oneOf"]):
            errors.append(f"{where}: {obj!r} matches none of {schema.get('title', 'oneOf')}")
        return errors
    if "const" in schema:
        if obj != schema["const"] or isinstance(obj, bool) != isinstance(schema["const"], bool):
            errors.append(f"{where}: expected {schema['const']!r}, got {obj!r}")
        return errors
    kind = schema.get("type")
    checks = {
        "object": lambda v: isinstance(v, dict),
        "array": lambda v: isinstance(v, list),
        "string": lambda v: isinstance(v, str),
        "boolean": lambda v: isinstance(v, bool),
        "integer": lambda v: isinstance(v, int) and not isinstance(v, bool),
        "number": lambda v: isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v),
    }
    if kind is not None and not checks[kind](obj):
        return [f"{where}: expected {kind}, got {type(obj).__name__}"]
    if kind in ("integer", "number"):
        if "minimum" in schema and obj < schema["minimum"]:
            errors.append(f"{where}: {obj} < minimum {schema['minimum']}")
        if "maximum" in schema and obj > schema["maximum"]:
            errors.append(f"{where}: {obj} > maximum {schema['maximum']}")
    if kind == "object":
        for key in schema.get("required", []):
            if key not in obj:
                errors.append(f"{where}: missing required {key!r}")
        for key, sub in schema.get("properties", {}).items():
            if key in obj:
                errors.extend(schema_errors(obj[key], sub, f"{where}.{key}"))
    if kind == "array" and "items" in schema:
        for i, item in enumerate(obj):
            errors.extend(schema_errors(item, schema["items"], f"{where}[{i}]"))
    return errors


# --------------------------------------------------------------------------------------------------------
# Small builders.
# --------------------------------------------------------------------------------------------------------


def timestamp(stamp_ns: int) -> dict[str, int]:
    """Foxglove time {sec, nsec} from integer nanoseconds."""
    if not isinstance(stamp_ns, (int, np.integer)) or isinstance(stamp_ns, bool) or stamp_ns < 0:
        raise ValueError(f"stamp_ns must be a non-negative integer, got {stamp_ns!r}")
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def quaternion_from_yaw(yaw: float) -> dict[str, float]:
    """Rotation about +z (counter-clockwise heading)."""
    half = 0.5 * float(yaw)
    return {"x": 0.0, "y": 0.0, "z": math.sin(half), "w": math.cos(half)}


def pose(x: float, y: float, z: float = 0.0, yaw: float = 0.0) -> dict[str, Any]:
    return {"position": {"x": float(x), "y": float(y), "z": float(z)}, "orientation": quaternion_from_yaw(yaw)}


def color(rgba: Sequence[float]) -> dict[str, float]:
    if len(rgba) != 4:
        raise ValueError(f"colour must be (r, g, b, a), got {rgba!r}")
    r, g, b, a = (float(c) for c in rgba)
    return {"r": r, "g": g, "b": b, "a": a}


def cube(
    x: float, y: float, yaw: float, length: float, width: float, height: float, rgba: Sequence[float]
) -> dict[str, Any]:
    """A box centred at (x, y, height/2), `length` along its heading."""
    return {
        "pose": pose(x, y, 0.5 * height, yaw),
        "size": {"x": float(length), "y": float(width), "z": float(height)},
        "color": color(rgba),
    }


def line(
    points: np.ndarray, rgba: Sequence[float], thickness: float = 0.2, loop: bool = False, z: float = 0.05
) -> dict[str, Any]:
    """A LINE_STRIP (or LINE_LOOP) through (N, 2) or (N, 3) points; thickness in metres."""
    pts = _finite_array(points, "line points", ndim=2)
    if pts.shape[1] not in (2, 3):
        raise ValueError(f"line points must be (N, 2) or (N, 3), got {pts.shape}")
    zs = pts[:, 2] if pts.shape[1] == 3 else np.full(len(pts), z)
    return {
        "type": 1 if loop else 0,
        "pose": pose(0.0, 0.0),
        "thickness": float(thickness),
        "scale_invariant": False,
        "points": [
            {"x": float(px), "y": float(py), "z": float(pz)}
            for px, py, pz in zip(pts[:, 0], pts[:, 1], zs, strict=True)
        ],
        "color": color(rgba),
        "colors": [],
        "indices": [],
    }


def text(x: float, y: float, label: str, rgba: Sequence[float] = (1, 1, 1, 1), font_size: float = 14.0) -> dict:
    return {
        "pose": pose(x, y, 2.0),
        "billboard": True,
        "font_size": float(font_size),
        "scale_invariant": True,
        "color": color(rgba),
        "text": str(label),
    }


def entity(
    entity_id: str,
    frame_id: str,
    stamp_ns: int,
    *,
    cubes: Iterable[dict] = (),
    lines: Iterable[dict] = (),
    texts: Iterable[dict] = (),
    metadata: dict[str, str] | None = None,
    lifetime_ns: int = 0,
) -> dict[str, Any]:
    """A SceneEntity with every primitive list present (the schema requires them all)."""
    return {
        "timestamp": timestamp(stamp_ns),
        "frame_id": frame_id,
        "id": entity_id,
        "lifetime": timestamp(lifetime_ns),
        "frame_locked": False,
        "metadata": [{"key": str(k), "value": str(v)} for k, v in (metadata or {}).items()],
        "arrows": [],
        "cubes": list(cubes),
        "spheres": [],
        "cylinders": [],
        "lines": list(lines),
        "triangles": [],
        "texts": list(texts),
        "models": [],
    }


def deletion(entity_id: str, stamp_ns: int) -> dict[str, Any]:
    """Delete entity `entity_id` (MATCHING_ID) on the same topic."""
    return {"timestamp": timestamp(stamp_ns), "type": 0, "id": entity_id}


def scene_update(entities: Iterable[dict], deletions: Iterable[dict] = ()) -> dict[str, Any]:
    return {"deletions": list(deletions), "entities": list(entities)}


def _finite_array(value: Any, name: str, shape: tuple[int | None, ...] | None = None, ndim: int | None = None):
    arr = np.asarray(value, dtype=np.float64)
    if ndim is not None and arr.ndim != ndim:
        raise ValueError(f"{name} must have {ndim} dimensions, got shape {arr.shape}")
    if shape is not None and (
        arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape, strict=True))
    ):
        want = "x".join("N" if s is None else str(s) for s in shape)
        raise ValueError(f"{name} must have shape ({want}), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf")
    return arr


# --------------------------------------------------------------------------------------------------------
# Scene pieces from the runtime's numpy data.
# --------------------------------------------------------------------------------------------------------


def frame_transform(ego_pose: np.ndarray, stamp_ns: int, parent: str = WORLD_FRAME, child: str = EGO_FRAME) -> dict:
    """world -> ego transform from the ego pose (x, y, heading) in the world frame."""
    x, y, yaw = _finite_array(ego_pose, "ego_pose", shape=(3,))
    return {
        "timestamp": timestamp(stamp_ns),
        "parent_frame_id": parent,
        "child_frame_id": child,
        "translation": {"x": float(x), "y": float(y), "z": 0.0},
        "rotation": quaternion_from_yaw(yaw),
    }


def ego_entity(
    ego_pose: np.ndarray, stamp_ns: int, length: float = EGO_LENGTH_M, width: float = EGO_WIDTH_M
) -> dict[str, Any]:
    """The ego box in the world frame."""
    x, y, yaw = _finite_array(ego_pose, "ego_pose", shape=(3,))
    return entity("ego", WORLD_FRAME, stamp_ns, cubes=[cube(x, y, yaw, length, width, 1.6, EGO_RGBA)])


def agents_entity(agents: np.ndarray, stamp_ns: int, frame_id: str = WORLD_FRAME) -> dict[str, Any]:
    """One box per agent row (x, y, heading, speed, length, width); NaN rows (absent agents) are skipped."""
    arr = np.asarray(agents, dtype=np.float64)
    if arr.size == 0:
        arr = arr.reshape(0, 6)
    if arr.ndim != 2 or arr.shape[1] != 6:
        raise ValueError(f"agents must have shape (N, 6), got {arr.shape}")
    present = arr[~np.isnan(arr).any(axis=1)]
    if not np.all(np.isfinite(present)):
        raise ValueError("agents contain inf")
    cubes = [cube(a[0], a[1], a[2], a[4], a[5], 1.5, AGENT_RGBA) for a in present]
    return entity("agents", frame_id, stamp_ns, cubes=cubes, metadata={"count": str(len(cubes))})


def lanes_entity(lanes: Sequence[np.ndarray], stamp_ns: int, frame_id: str = WORLD_FRAME) -> dict[str, Any]:
    """Lane centrelines (or boundaries) as thin line strips."""
    lines = []
    for i, lane in enumerate(lanes):
        pts = _finite_array(lane, f"lane {i}", ndim=2)
        if pts.shape[0] < 2 or pts.shape[1] != 2:
            raise ValueError(f"lane {i} must be an (N>=2, 2) polyline, got {pts.shape}")
        lines.append(line(pts, LANE_RGBA, thickness=0.15, z=0.0))
    return entity("lanes", frame_id, stamp_ns, lines=lines)


def ellipse_points(center: np.ndarray, semi_axes: np.ndarray, segments: int = 48) -> np.ndarray:
    """(segments, 2) points of an axis-aligned ellipse (a LINE_LOOP closes it)."""
    if segments < 8:
        raise ValueError(f"segments must be >= 8, got {segments}")
    t = np.linspace(0.0, 2.0 * np.pi, segments, endpoint=False)
    return np.stack([center[0] + semi_axes[0] * np.cos(t), center[1] + semi_axes[1] * np.sin(t)], axis=1)


def goal_entity(
    mu: np.ndarray,
    b: np.ndarray,
    stamp_ns: int,
    frame_id: str = EGO_FRAME,
    sigma_scale: float = LAPLACE_SIGMA_PER_B,
    cross_size: float = 1.5,
    segments: int = 48,
) -> dict[str, Any]:
    """Goal `mu` as a cross and its Laplace uncertainty as an ellipse with semi-axes `sigma_scale * b`
    (default sqrt(2) b, i.e. the 1-sigma contour; pass 1.0 for the b contour)."""
    mu_arr = _finite_array(mu, "goal mu", shape=(2,))
    b_arr = _finite_array(b, "goal b", shape=(2,))
    if np.any(b_arr <= 0):
        raise ValueError(f"goal b must be > 0, got {b_arr.tolist()}")
    if not sigma_scale > 0:
        raise ValueError(f"sigma_scale must be > 0, got {sigma_scale}")
    h = 0.5 * cross_size
    cx, cy = mu_arr
    cross = [
        line(np.array([[cx - h, cy - h], [cx + h, cy + h]]), GOAL_RGBA, thickness=0.25),
        line(np.array([[cx - h, cy + h], [cx + h, cy - h]]), GOAL_RGBA, thickness=0.25),
    ]
    ring = line(ellipse_points(mu_arr, sigma_scale * b_arr, segments), ELLIPSE_RGBA, thickness=0.15, loop=True)
    meta = {
        "mu": f"{cx:.3f},{cy:.3f}",
        "b": f"{b_arr[0]:.3f},{b_arr[1]:.3f}",
        "ellipse_semi_axes": f"{sigma_scale * b_arr[0]:.3f},{sigma_scale * b_arr[1]:.3f}",
    }
    return entity("goal", frame_id, stamp_ns, lines=[*cross, ring], metadata=meta)


def _trajectory_points(poses: np.ndarray) -> np.ndarray:
    """Prepend the ego origin so a 4 s trajectory is drawn from the vehicle."""
    return np.vstack([np.zeros((1, 2)), poses[:, :2]])


def candidates_entity(
    candidates: np.ndarray, stamp_ns: int, scores: np.ndarray | None = None, frame_id: str = EGO_FRAME
) -> dict[str, Any]:
    """The diffusion candidates (K, T, 3) as faint strips; with scores, opacity follows the min-max
    normalised score so the better ones stand out."""
    cands = _finite_array(candidates, "candidates", ndim=3)
    if cands.shape[2] != 3 or cands.shape[1] < 1:
        raise ValueError(f"candidates must have shape (K, T, 3), got {cands.shape}")
    alphas = np.full(len(cands), CANDIDATE_RGBA[3])
    if scores is not None:
        s = _finite_array(scores, "candidate scores", shape=(len(cands),))
        span = float(s.max() - s.min()) if len(s) else 0.0
        alphas = 0.1 + 0.6 * ((s - s.min()) / span if span > 0 else np.ones_like(s))
    r, g, bl, _ = CANDIDATE_RGBA
    lines = [
        line(_trajectory_points(c), (r, g, bl, float(a)), thickness=0.1) for c, a in zip(cands, alphas, strict=True)
    ]
    return entity("candidates", frame_id, stamp_ns, lines=lines, metadata={"count": str(len(lines))})


def plan_entity(plan: np.ndarray, stamp_ns: int, mode: str | None = None, frame_id: str = EGO_FRAME) -> dict:
    """The chosen plan (T, 3) as a thick strip, with the guidance mode in its metadata."""
    poses = _finite_array(plan, "plan", ndim=2)
    if poses.shape[1] != 3 or poses.shape[0] < 1:
        raise ValueError(f"plan must have shape (T, 3), got {poses.shape}")
    meta = {} if mode is None else {"guidance_mode": mode}
    return entity("plan", frame_id, stamp_ns, lines=[line(_trajectory_points(poses), PLAN_RGBA, 0.35)], metadata=meta)


def frame_scene(
    stamp_ns: int,
    ego_pose: np.ndarray,
    agents: np.ndarray | None = None,
    lanes: Sequence[np.ndarray] | None = None,
    goal_mu: np.ndarray | None = None,
    goal_b: np.ndarray | None = None,
    candidates: np.ndarray | None = None,
    plan: np.ndarray | None = None,
    candidate_scores: np.ndarray | None = None,
    guidance_mode: str | None = None,
) -> dict[str, Any]:
    """One SceneUpdate for a frame. A missing goal (mode `none`) or plan deletes the previous one, so the
    viewer never shows a stale goal as if it were current."""
    if (goal_mu is None) != (goal_b is None):
        raise ValueError("goal_mu and goal_b must be given together")
    entities = [ego_entity(ego_pose, stamp_ns)]
    deletions = []
    if agents is not None:
        entities.append(agents_entity(agents, stamp_ns))
    if lanes is not None:
        entities.append(lanes_entity(lanes, stamp_ns))
    if goal_mu is not None:
        entities.append(goal_entity(goal_mu, goal_b, stamp_ns))
    else:
        deletions.append(deletion("goal", stamp_ns))
    if candidates is not None:
        entities.append(candidates_entity(candidates, stamp_ns, candidate_scores))
    else:
        deletions.append(deletion("candidates", stamp_ns))
    if plan is not None:
        entities.append(plan_entity(plan, stamp_ns, guidance_mode))
    else:
        deletions.append(deletion("plan", stamp_ns))
    return scene_update(entities, deletions)


def frame_messages(prefix: str = "", **scene: Any) -> list[tuple[str, str, dict[str, Any], dict[str, Any]]]:
    """(topic, schema name, schema, message) for a frame, ready for `McapRecorder.write_json`:
    the world -> ego transform and the SceneUpdate. `scene` takes `frame_scene`'s arguments."""
    if "stamp_ns" not in scene or "ego_pose" not in scene:
        raise ValueError("frame_messages needs stamp_ns and ego_pose")
    tf = frame_transform(scene["ego_pose"], scene["stamp_ns"])
    return [
        (f"{prefix}{TF_TOPIC}", FRAME_TRANSFORM, FRAME_TRANSFORM_SCHEMA, tf),
        (f"{prefix}{SCENE_TOPIC}", SCENE_UPDATE, SCENE_UPDATE_SCHEMA, frame_scene(**scene)),
    ]
