"""Our messages mapped onto the Foxglove SDK's well-known types, for the recording and the live view.

The SDK (`foxglove-sdk`) owns the schemas and the protobuf encoding; this module only decides what a frame
looks like. `VizBuilder.feed` turns the recorder's samples (truth, plan, sensor frame, stats, episode) into
`VizMessage`s: encoded bytes plus the schema to register, so the same bytes go into `session.mcap` (through
our recorder, which keeps its zero-drop writer and WAL) and to the live WebSocket server (runtime/live.py).

Frames: `world` (NAVSIM world frame, x/y metres, heading counter-clockwise) and `ego` (x forward, y left),
linked by a FrameTransform world -> ego per frame. Foxglove is z-up right-handed, so NAVSIM axes map as is.
Plot channels (stats, plan, episode scores) are JSON with a small JSON schema: they are ours, not Foxglove's.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from foxglove import messages as fm

from schemas.codec import M, decode, validate
from schemas.messages import Episode, ModuleStats, Plan, SensorFrame, Truth
from schemas.world_types import EGO_LENGTH_M, EGO_WIDTH_M

WORLD_FRAME = "world"
EGO_FRAME = "ego"
SCENE_TOPIC = "viz/scene"
TF_TOPIC = "viz/tf"
CAMERA_TOPIC = "viz/camera"
LIDAR_TOPIC = "viz/lidar_bev"
PLAN_TOPIC = "viz/plan_stats"
EPISODE_TOPIC = "viz/episode_scores"
STATS_TOPIC = "viz/module_stats/"  # + node name
# plot topics never end in `/plan` or `/episode` nor hold `/stats/`: tools match application topics by those
LAPLACE_SIGMA_PER_B = math.sqrt(2.0)  # a Laplace(mu, b) has standard deviation sqrt(2) * b
LIDAR_GAIN = 64  # LiDAR BEV cells hold hit counts (mostly 0-4): scaled so one hit is visible
GUIDANCE_MODES = ("fresh", "mlp", "linear", "dac", "none")  # index = the plotted `guidance_mode_index`

RGBA = tuple[float, float, float, float]
EGO_RGBA: RGBA = (0.1, 0.45, 0.95, 0.9)
AGENT_RGBA: RGBA = (0.95, 0.55, 0.1, 0.85)
LANE_RGBA: RGBA = (0.7, 0.7, 0.7, 0.8)
GOAL_RGBA: RGBA = (0.9, 0.1, 0.1, 1.0)
ELLIPSE_RGBA: RGBA = (0.9, 0.1, 0.1, 0.6)
CANDIDATE_RGBA: RGBA = (0.3, 0.8, 0.3, 0.35)
PLAN_RGBA: RGBA = (0.1, 0.9, 0.2, 1.0)


@dataclass(frozen=True)
class VizMessage:
    """One encoded visualisation message and the schema its channel is registered with."""

    topic: str  # relative to the namespace prefix, e.g. "viz/scene"
    schema_name: str
    schema_encoding: str  # "protobuf" (SDK types) or "jsonschema"
    schema_data: bytes
    message_encoding: str  # "protobuf" or "json"
    data: bytes


def sdk_message(topic: str, msg: Any) -> VizMessage:
    """Encode an SDK message with the schema the SDK ships for its type."""
    schema = type(msg).get_schema()
    return VizMessage(topic, schema.name, schema.encoding, bytes(schema.data), "protobuf", msg.encode())


def json_message(topic: str, schema: dict[str, Any], obj: dict[str, Any]) -> VizMessage:
    """A plottable JSON message; NaN/inf are refused (Foxglove's JSON decoder would choke)."""
    data = json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()
    schema_data = json.dumps(schema, sort_keys=True, separators=(",", ":")).encode()
    return VizMessage(topic, schema["title"], "jsonschema", schema_data, "json", data)


# --------------------------------------------------------------------------------------------------------
# Small builders.
# --------------------------------------------------------------------------------------------------------


def timestamp(stamp_ns: int) -> fm.Timestamp:
    """Foxglove time from integer nanoseconds."""
    if not isinstance(stamp_ns, (int, np.integer)) or isinstance(stamp_ns, bool) or stamp_ns < 0:
        raise ValueError(f"stamp_ns must be a non-negative integer, got {stamp_ns!r}")
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return fm.Timestamp(sec, nsec)


def quaternion_from_yaw(yaw: float) -> fm.Quaternion:
    """Rotation about +z (counter-clockwise heading)."""
    half = 0.5 * float(yaw)
    return fm.Quaternion(x=0.0, y=0.0, z=math.sin(half), w=math.cos(half))


def pose(x: float, y: float, z: float = 0.0, yaw: float = 0.0) -> fm.Pose:
    return fm.Pose(position=fm.Vector3(x=float(x), y=float(y), z=float(z)), orientation=quaternion_from_yaw(yaw))


def color(rgba: Sequence[float]) -> fm.Color:
    if len(rgba) != 4:
        raise ValueError(f"colour must be (r, g, b, a), got {rgba!r}")
    r, g, b, a = (float(c) for c in rgba)
    return fm.Color(r=r, g=g, b=b, a=a)


def cube(
    x: float, y: float, yaw: float, length: float, width: float, height: float, rgba: Sequence[float]
) -> fm.CubePrimitive:
    """A box centred at (x, y, height/2), `length` along its heading."""
    return fm.CubePrimitive(
        pose=pose(x, y, 0.5 * height, yaw),
        size=fm.Vector3(x=float(length), y=float(width), z=float(height)),
        color=color(rgba),
    )


def line(
    points: np.ndarray, rgba: Sequence[float], thickness: float = 0.2, loop: bool = False, z: float = 0.05
) -> fm.LinePrimitive:
    """A LINE_STRIP (or LINE_LOOP) through (N, 2) or (N, 3) points; thickness in metres."""
    pts = _finite_array(points, "line points", ndim=2)
    if pts.shape[1] not in (2, 3):
        raise ValueError(f"line points must be (N, 2) or (N, 3), got {pts.shape}")
    zs = pts[:, 2] if pts.shape[1] == 3 else np.full(len(pts), z)
    kind = fm.LinePrimitiveLineType.LineLoop if loop else fm.LinePrimitiveLineType.LineStrip
    return fm.LinePrimitive(
        type=kind,
        pose=pose(0.0, 0.0),
        thickness=float(thickness),
        color=color(rgba),
        points=[
            fm.Point3(x=float(px), y=float(py), z=float(pz))
            for px, py, pz in zip(pts[:, 0], pts[:, 1], zs, strict=True)
        ],
    )


def entity(
    entity_id: str,
    frame_id: str,
    stamp_ns: int,
    *,
    cubes: Sequence[fm.CubePrimitive] = (),
    lines: Sequence[fm.LinePrimitive] = (),
    metadata: dict[str, str] | None = None,
) -> fm.SceneEntity:
    return fm.SceneEntity(
        timestamp=timestamp(stamp_ns),
        frame_id=frame_id,
        id=entity_id,
        cubes=list(cubes),
        lines=list(lines),
        metadata=[fm.KeyValuePair(key=str(k), value=str(v)) for k, v in (metadata or {}).items()],
    )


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
# The 3D scene.
# --------------------------------------------------------------------------------------------------------


def frame_transform(
    ego_pose: np.ndarray, stamp_ns: int, parent: str = WORLD_FRAME, child: str = EGO_FRAME
) -> fm.FrameTransform:
    """world -> ego transform from the ego pose (x, y, heading) in the world frame."""
    x, y, yaw = _finite_array(ego_pose, "ego_pose", shape=(3,))
    return fm.FrameTransform(
        timestamp=timestamp(stamp_ns),
        parent_frame_id=parent,
        child_frame_id=child,
        translation=fm.Vector3(x=float(x), y=float(y), z=0.0),
        rotation=quaternion_from_yaw(yaw),
    )


def ego_entity(ego_pose: np.ndarray, stamp_ns: int) -> fm.SceneEntity:
    x, y, yaw = _finite_array(ego_pose, "ego_pose", shape=(3,))
    return entity("ego", WORLD_FRAME, stamp_ns, cubes=[cube(x, y, yaw, EGO_LENGTH_M, EGO_WIDTH_M, 1.6, EGO_RGBA)])


def agents_entity(agents: np.ndarray, stamp_ns: int) -> fm.SceneEntity:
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
    return entity("agents", WORLD_FRAME, stamp_ns, cubes=cubes, metadata={"count": str(len(cubes))})


def lanes_entity(lanes: Sequence[np.ndarray], stamp_ns: int) -> fm.SceneEntity:
    """Lane centrelines as thin line strips in the world frame."""
    lines = []
    for i, lane in enumerate(lanes):
        pts = _finite_array(lane, f"lane {i}", ndim=2)
        if pts.shape[0] < 2 or pts.shape[1] != 2:
            raise ValueError(f"lane {i} must be an (N>=2, 2) polyline, got {pts.shape}")
        lines.append(line(pts, LANE_RGBA, thickness=0.15, z=0.0))
    return entity("lanes", WORLD_FRAME, stamp_ns, lines=lines)


def ellipse_points(center: np.ndarray, semi_axes: np.ndarray, segments: int = 48) -> np.ndarray:
    """(segments, 2) points of an axis-aligned ellipse (a LINE_LOOP closes it)."""
    if segments < 8:
        raise ValueError(f"segments must be >= 8, got {segments}")
    t = np.linspace(0.0, 2.0 * np.pi, segments, endpoint=False)
    return np.stack([center[0] + semi_axes[0] * np.cos(t), center[1] + semi_axes[1] * np.sin(t)], axis=1)


def goal_entity(
    mu: np.ndarray, b: np.ndarray, stamp_ns: int, sigma_scale: float = LAPLACE_SIGMA_PER_B, cross_size: float = 1.5
) -> fm.SceneEntity:
    """Goal `mu` (ego frame) as a cross and its Laplace uncertainty as an ellipse of semi-axes
    `sigma_scale * b` (default sqrt(2) b, the 1-sigma contour)."""
    mu_arr = _finite_array(mu, "goal mu", shape=(2,))
    b_arr = _finite_array(b, "goal b", shape=(2,))
    if np.any(b_arr <= 0):
        raise ValueError(f"goal b must be > 0, got {b_arr.tolist()}")
    h = 0.5 * cross_size
    cx, cy = mu_arr
    lines = [
        line(np.array([[cx - h, cy - h], [cx + h, cy + h]]), GOAL_RGBA, thickness=0.25),
        line(np.array([[cx - h, cy + h], [cx + h, cy - h]]), GOAL_RGBA, thickness=0.25),
        line(ellipse_points(mu_arr, sigma_scale * b_arr), ELLIPSE_RGBA, thickness=0.15, loop=True),
    ]
    meta = {
        "mu": f"{cx:.3f},{cy:.3f}",
        "b": f"{b_arr[0]:.3f},{b_arr[1]:.3f}",
        "ellipse_semi_axes": f"{sigma_scale * b_arr[0]:.3f},{sigma_scale * b_arr[1]:.3f}",
    }
    return entity("goal", EGO_FRAME, stamp_ns, lines=lines, metadata=meta)


def _trajectory_points(poses: np.ndarray) -> np.ndarray:
    """Prepend the ego origin so a 4 s trajectory is drawn from the vehicle."""
    return np.vstack([np.zeros((1, 2)), poses[:, :2]])


def candidates_entity(candidates: np.ndarray, stamp_ns: int, scores: np.ndarray | None = None) -> fm.SceneEntity:
    """The diffusion candidates (K, T, 3) as faint strips; opacity follows the min-max normalised score."""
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
    return entity("candidates", EGO_FRAME, stamp_ns, lines=lines, metadata={"count": str(len(lines))})


def plan_entity(plan: np.ndarray, stamp_ns: int, mode: str | None = None) -> fm.SceneEntity:
    """The chosen plan (T, 3) as a thick strip, with the guidance mode in its metadata."""
    poses = _finite_array(plan, "plan", ndim=2)
    if poses.shape[1] != 3 or poses.shape[0] < 1:
        raise ValueError(f"plan must have shape (T, 3), got {poses.shape}")
    meta = {} if mode is None else {"guidance_mode": mode}
    return entity("plan", EGO_FRAME, stamp_ns, lines=[line(_trajectory_points(poses), PLAN_RGBA, 0.35)], metadata=meta)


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
) -> fm.SceneUpdate:
    """One SceneUpdate for a frame. A missing goal (mode `none`), candidates or plan deletes the previous one,
    so the viewer never shows a stale goal as if it were current."""
    if (goal_mu is None) != (goal_b is None):
        raise ValueError("goal_mu and goal_b must be given together")
    entities = [ego_entity(ego_pose, stamp_ns)]
    gone = []
    if agents is not None:
        entities.append(agents_entity(agents, stamp_ns))
    if lanes is not None:
        entities.append(lanes_entity(lanes, stamp_ns))
    for name, present, build in (
        ("goal", goal_mu is not None, lambda: goal_entity(goal_mu, goal_b, stamp_ns)),
        ("candidates", candidates is not None, lambda: candidates_entity(candidates, stamp_ns, candidate_scores)),
        ("plan", plan is not None, lambda: plan_entity(plan, stamp_ns, guidance_mode)),
    ):
        if present:
            entities.append(build())
        else:
            gone.append(
                fm.SceneEntityDeletion(
                    timestamp=timestamp(stamp_ns), id=name, type=fm.SceneEntityDeletionType.MatchingId
                )
            )
    return fm.SceneUpdate(entities=entities, deletions=gone)


# --------------------------------------------------------------------------------------------------------
# Images.
# --------------------------------------------------------------------------------------------------------


def camera_image(camera: np.ndarray, stamp_ns: int, quality: int = 90) -> fm.CompressedImage:
    """The front camera (H, W, 3) uint8 RGB as a JPEG CompressedImage."""
    img = np.asarray(camera)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3 or img.shape[0] < 1 or img.shape[1] < 1:
        raise ValueError(f"camera must be (H, W, 3) uint8, got {img.shape} {img.dtype}")
    ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(img, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError("camera image could not be JPEG-encoded")
    return fm.CompressedImage(
        timestamp=timestamp(stamp_ns), frame_id="camera_front", data=jpeg.tobytes(), format="jpeg"
    )


def lidar_image(lidar_bev: np.ndarray, stamp_ns: int) -> fm.CompressedImage:
    """The LiDAR BEV histogram (1, H, W) uint8 hit counts as a lossless PNG, counts scaled by LIDAR_GAIN."""
    hist = np.asarray(lidar_bev)
    if hist.dtype != np.uint8 or hist.ndim != 3 or hist.shape[0] != 1 or min(hist.shape[1:]) < 1:
        raise ValueError(f"lidar_bev must be (1, H, W) uint8, got {hist.shape} {hist.dtype}")
    picture = np.minimum(hist[0].astype(np.uint16) * LIDAR_GAIN, 255).astype(np.uint8)
    ok, png = cv2.imencode(".png", picture)
    if not ok:
        raise ValueError("lidar image could not be PNG-encoded")
    return fm.CompressedImage(timestamp=timestamp(stamp_ns), frame_id="lidar_bev", data=png.tobytes(), format="png")


# --------------------------------------------------------------------------------------------------------
# Plot channels: our stats, as JSON with a JSON schema.
# --------------------------------------------------------------------------------------------------------

_NUM = {"type": "number"}
_INT = {"type": "integer"}
_P50_P99 = {"type": "object", "properties": {"p50_ms": _NUM, "p95_ms": _NUM, "p99_ms": _NUM, "count": _INT}}
STATS_SCHEMA: dict[str, Any] = {
    "title": "mimir.viz.ModuleStats",
    "type": "object",
    "description": "Per-node FPS and per-module latency percentiles, 1 Hz",
    "properties": {
        "node": {"type": "string"},
        "fps": _NUM,
        "window_s": _NUM,
        "latency": {"type": "object", "additionalProperties": _P50_P99},
        "frames_in": _INT,
        "frames_processed": _INT,
        "frames_dropped": _INT,
        "rss_mb": _NUM,
    },
}
PLAN_SCHEMA: dict[str, Any] = {
    "title": "mimir.viz.PlanStats",
    "type": "object",
    "description": "Per-plan guidance age and mode, latencies and candidate scores",
    "properties": {
        "frame_id": _INT,
        "guidance_mode": {"type": "string", "enum": list(GUIDANCE_MODES)},
        "guidance_mode_index": _INT,
        "guidance_age_frames": _INT,
        "guidance_age_s": _NUM,
        "e2e_latency_ms": _NUM,
        "latency_ms": _NUM,
        "best_score": _NUM,
        "candidate_scores": {"type": "array", "items": _NUM},
        "valid": {"type": "boolean"},
    },
}
EPISODE_SCHEMA: dict[str, Any] = {
    "title": "mimir.viz.EpisodeScores",
    "type": "object",
    "description": "Episode start/end with the scores the world publishes (EPDMS, PDMS, route completion, ...)",
    "properties": {
        "episode": _INT,
        "event": {"type": "string"},
        "scenario": {"type": "string"},
        "seed": _INT,
        "scores": {"type": "object", "additionalProperties": _NUM},
    },
}


def _finite(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def stats_message(s: ModuleStats) -> VizMessage:
    body = {
        "node": s.node,
        "fps": _finite(s.fps),
        "window_s": s.window_s,
        "latency": {m: v.model_dump() for m, v in s.latency.items()},
        "frames_in": s.frames_in,
        "frames_processed": s.frames_processed,
        "frames_dropped": s.frames_dropped,
        "rss_mb": s.rss_mb,
    }
    return json_message(STATS_TOPIC + s.node, STATS_SCHEMA, body)


def plan_message(p: Plan) -> VizMessage:
    scores = [float(v) for v in np.asarray(p.candidate_scores, dtype=np.float64) if math.isfinite(v)]
    body = {
        "frame_id": p.frame_id,
        "guidance_mode": p.guidance_mode,
        "guidance_mode_index": GUIDANCE_MODES.index(p.guidance_mode),
        "guidance_age_frames": p.guidance_age_frames,
        "guidance_age_s": p.guidance_age_s,
        "e2e_latency_ms": p.e2e_latency_ms,
        "latency_ms": p.latency_ms,
        "candidate_scores": scores,
        "valid": p.valid,
    }
    if scores:
        body["best_score"] = max(scores)
    return json_message(PLAN_TOPIC, PLAN_SCHEMA, body)


def episode_message(e: Episode) -> VizMessage:
    scores = {k: float(v) for k, v in e.scores.items() if math.isfinite(v)}
    body = {"episode": e.episode, "event": e.event, "scenario": e.scenario, "seed": e.seed, "scores": scores}
    return json_message(EPISODE_TOPIC, EPISODE_SCHEMA, body)


# --------------------------------------------------------------------------------------------------------
# From the recorder's samples to visualisation messages.
# --------------------------------------------------------------------------------------------------------


class VizBuilder:
    """Joins a plan with its frame's truth (ego, agents) into the scene; maps every other sample on its own.

    Stateless but for the last 64 truths; one instance per recorder. Bad samples raise ValueError or
    MessageError for the caller to count, never anything else."""

    def __init__(self) -> None:
        self._truth: dict[tuple[int, int], Truth] = {}

    def feed(self, topic: str, payload: bytes | dict[str, Any]) -> list[VizMessage]:
        """`topic` is the service-table name (`plan`, `truth`, `sensors/frame`, `stats/<node>`, `episode`);
        `payload` the message's bytes, or its map already unpacked (the recorder's, so it decodes once)."""

        def message(kind: type[M]) -> M:
            return validate(payload, kind) if isinstance(payload, dict) else decode(payload, kind)

        if topic == "truth":
            t = message(Truth)
            self._truth[(t.episode, t.frame_id)] = t
            if len(self._truth) > 64:
                self._truth.pop(next(iter(self._truth)))
            return []
        if topic == "plan":
            return self._plan(message(Plan))
        if topic == "sensors/frame":
            f = message(SensorFrame)
            return [
                sdk_message(CAMERA_TOPIC, camera_image(f.camera, f.stamp_ns)),
                sdk_message(LIDAR_TOPIC, lidar_image(f.lidar_bev, f.stamp_ns)),
            ]
        if topic.startswith("stats/"):
            return [stats_message(message(ModuleStats))]
        if topic == "episode":
            return [episode_message(message(Episode))]
        return []

    def _plan(self, p: Plan) -> list[VizMessage]:
        out = [plan_message(p)]
        truth = next((t for (_e, f), t in reversed(self._truth.items()) if f == p.frame_id), None)
        if truth is None:
            return out
        goal = p.guidance_mode != "none"
        ego = np.asarray(truth.ego_state[:3])
        scene = frame_scene(
            p.stamp_ns,
            ego,
            agents=np.asarray(truth.agents),
            goal_mu=np.asarray(p.mu) if goal else None,
            goal_b=np.asarray(p.b) if goal else None,
            candidates=None if p.candidates is None else np.asarray(p.candidates),
            candidate_scores=np.asarray(p.candidate_scores) if p.candidates is not None else None,
            plan=np.asarray(p.poses),
            guidance_mode=p.guidance_mode,
        )
        return [sdk_message(TF_TOPIC, frame_transform(ego, p.stamp_ns)), sdk_message(SCENE_TOPIC, scene), *out]
