"""OpenScene / NAVSIM logs -> our dataset shards (`mimir data navsim`).

Reads `ROOT/navsim_logs/<split>/*.pkl` (one pickled list of 2 Hz frame dicts per nuPlan log) and
`ROOT/sensor_blobs/<split>/`, cuts scenes as NAVSIM's SceneLoader does (windows of num_history + num_future frames,
every frame_interval frames, the scene token is the last history frame's; `has_route` drops scenes whose current
frame has no roadblock ids; a scene filter YAML restricts log names and tokens), and writes one sample per scene
in the shard format of world/dataset.py (manifest.json + shards/NNNNN/<field>.npy), so `mimir train` and
`SampleReader` take it as they take the embedded world's data:

- camera: TransFuser's cut and stitch of CAM_L0 | CAM_F0 | CAM_R0, resized to the preset
  (datasources.navsim_agent.stitch_cameras, the code the live NAVSIM agent runs);
- lidar_bev: the merged point cloud (ego frame, TransFuser's z band) as hit counts on the preset's BEV grid;
- ego_status: SensorFrame.to_sample() on the frame's velocity, acceleration (ego_dynamic_state, rear-axle frame)
  and driving command, i.e. the one builder the live planner uses;
- ego_history / trajectory: rear-axle poses of the 4 history frames and the next 8 frames (4 s at 2 Hz) in the
  current rear-axle frame (x forward, y left), headings wrapped, as NAVSIM's get_future_trajectory;
- agents / agents_future: the nearest `vehicle` boxes inside the BEV grid (x, y, heading, length, width) and the
  same tracks' poses at the 8 future frames (matched by track token);
- bev_semantic: with nuPlan maps (--maps or NUPLAN_MAPS_ROOT), drivable area, centrelines, boundaries and the
  frame's vehicle boxes drawn by world.sensors from the log's map (datasources.nuplan_maps), around the rear axle;
  without maps all background, the manifest says `map_target: false` and `mimir train` masks the map-derived losses
  (BEV semantic and DAC) for such data and says so.

Errors (a missing folder, a pickle that is not a list of frame dicts, a frame lacking a key NAVSIM uses) are one
line naming the file. A scene that cannot be converted -- a missing sensor blob (navtrain ships partial blobs), a
truncated JPEG or PCD, a frame value NAVSIM would choke on (NaN or zero quaternion, NaN dynamics, `roadblock_ids`
None, boxes not (N, 7)) -- is dropped, counted by reason and listed with a one-line message (file, frame token, key,
what was expected) in the summary and `skipped.txt`; with --strict the first such message is the error. The
dataset is staged beside --out and swapped in at the end, so a failed run leaves --out as it was.
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import shutil
import time
import warnings
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from datasources import navsim_agent
from datasources.pcd import PcdError, read_pcd
from datasources.safe_pickle import RefusedGlobal, restricted_load
from modelio.extras import require
from runtime.workers import Runner, WorkerOptions, add_worker_arguments, options_from_args
from schemas.geometry import absolute_to_relative
from schemas.messages import SensorFrame
from schemas.presets import Preset, get_preset
from schemas.world_types import MAX_AGENTS
from world.dataset import (
    FORMAT_VERSION,
    MANIFEST,
    SHARD_SIZE,
    _ShardWriter,
    dataset_fields,
    prepare_dataset_dir,
)

FORMAT = "mimir.navsim.dataset"
CAMERA_KEYS = ("CAM_F0", "CAM_L0", "CAM_L1", "CAM_L2", "CAM_R0", "CAM_R1", "CAM_R2", "CAM_B0")
CAMERA_FIELDS = ("data_path", "sensor2lidar_rotation", "sensor2lidar_translation", "cam_intrinsic", "distortion")
# The frame keys NAVSIM's SceneLoader / AgentInput / Scene read (reference 1.3 "used"); `anns` is optional.
FRAME_KEYS = ("token", "timestamp", "log_name", "scene_token", "map_location", "roadblock_ids", "lidar_path",
              "ego2global_translation", "ego2global_rotation", "ego_dynamic_state", "traffic_lights",
              "driving_command", "cams")
ANN_KEYS = ("gt_boxes", "gt_names", "gt_velocity_3d", "instance_tokens", "track_tokens")
MAP_LOCATIONS = ("us-nv-las-vegas-strip", "us-ma-boston", "us-pa-pittsburgh-hazelwood", "sg-one-north", "las_vegas")
MAP_VERSION = "nuplan-maps-v1.0"
SKIPPED = "skipped.txt"  # one line per scene not converted: token, file, frame, key, what was expected
OUTPUT_PARTS = ("shards", SKIPPED)  # what a conversion writes besides the manifest


class LayoutError(ValueError):
    """The tree or a file is not what NAVSIM reads; the message is one line naming the file."""


@dataclass
class SceneFilter:
    """NAVSIM's SceneFilter fields that decide which scenes exist (v2's synthetic-scene fields are ignored)."""

    num_history_frames: int = 4
    num_future_frames: int = 10
    frame_interval: int | None = None
    has_route: bool = True
    max_scenes: int | None = None
    log_names: list[str] | None = None
    tokens: list[str] | None = None
    source: str = "all scenes"
    ignored: list[str] = field(default_factory=list)

    @property
    def num_frames(self) -> int:
        return self.num_history_frames + self.num_future_frames


def load_filter(path: str | Path | None) -> SceneFilter:
    """A scene filter YAML as NAVSIM's train_test_split/scene_filter/*.yaml (None: NAVSIM's all_scenes)."""
    if path is None:
        return SceneFilter()
    yaml = require("yaml", "navsim", "a NAVSIM scene filter")

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"scene filter {p} not found")
    try:
        data = yaml.safe_load(p.read_text(encoding="utf-8"))
    except yaml.YAMLError as exc:
        raise LayoutError(f"{p}: not valid YAML ({str(exc).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise LayoutError(f"{p}: a scene filter is a mapping of SceneFilter fields")
    known = {"num_history_frames", "num_future_frames", "frame_interval", "has_route", "max_scenes", "log_names",
             "tokens"}
    f = SceneFilter(source=str(p), ignored=sorted(k for k in data if k not in known and not k.startswith("_")))
    for key in known & set(data):
        value = data[key]
        if key in ("log_names", "tokens") and value is not None:
            if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
                raise LayoutError(f"{p}: {key} must be a list of strings or null")
            value = list(value)
        elif key in ("num_history_frames", "num_future_frames", "frame_interval", "max_scenes") and value is not None:
            if not isinstance(value, int) or isinstance(value, bool) or value < (0 if key == "num_future_frames"
                                                                                 else 1):
                raise LayoutError(f"{p}: {key} must be a positive integer, got {value!r}")
        elif key == "has_route" and not isinstance(value, bool):
            raise LayoutError(f"{p}: has_route must be true or false")
        setattr(f, key, value)
    return f


# ------------------------------------------------------------------------------------------------- logs
def frame_where(path: Path, index: int, frame: dict[str, Any]) -> str:
    """How every message names a frame: the log file, the frame's index and its token."""
    return f"{path} frame {index} (token {frame.get('token', '?')})"


def load_log(path: Path, trust_pickle: bool = False) -> list[dict[str, Any]]:
    """One log pickle -> its frames, checked for the structure NAVSIM relies on (a list of frame dicts with every key
    it uses and all eight cameras); a one-line LayoutError otherwise. Bad values are frame_faults'.

    Unpickled with datasources.safe_pickle (builtins and numpy arrays only: a log from elsewhere cannot run
    code here) unless `trust_pickle` (--trust-pickle), which runs the full unpickler."""
    try:
        with open(path, "rb") as fh, warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)  # numpy 1.x pickles (all real logs) name numpy.core
            frames = pickle.load(fh) if trust_pickle else restricted_load(fh)
    except RefusedGlobal as exc:
        raise LayoutError(f"{path}: refused to unpickle global {exc.name} (a log holds only builtins and numpy "
                          "arrays; --trust-pickle loads it anyway, only for a file you trust)") from None
    except (pickle.UnpicklingError, EOFError, AttributeError, ImportError, ModuleNotFoundError, ValueError) as exc:
        raise LayoutError(f"{path}: not a readable log pickle ({type(exc).__name__}: {str(exc)[:120]})") from None
    if not isinstance(frames, list) or not all(isinstance(fr, dict) for fr in frames):
        raise LayoutError(f"{path}: a log pickle holds a list of frame dicts, got {type(frames).__name__}")
    for i, fr in enumerate(frames):
        where = frame_where(path, i, fr)
        missing = [k for k in FRAME_KEYS if k not in fr]
        if missing:
            raise LayoutError(f"{where} lacks key {missing[0]!r}" + (f" (+{len(missing) - 1} more)"
                                                                      if len(missing) > 1 else ""))
        cams = fr["cams"]
        if not isinstance(cams, dict) or any(c not in cams for c in CAMERA_KEYS):
            lacking = [c for c in CAMERA_KEYS if not isinstance(cams, dict) or c not in cams]
            raise LayoutError(f"{where}: cams lacks {', '.join(lacking)} (NAVSIM indexes all eight)")
        for c in CAMERA_KEYS:
            if not isinstance(cams[c], dict) or "data_path" not in cams[c]:
                raise LayoutError(f"{where}: cams[{c!r}] lacks 'data_path'")
        if fr["map_location"] not in MAP_LOCATIONS:
            raise LayoutError(f"{where}: unknown map_location {fr['map_location']!r}")
    return frames


def _finite(value: Any, n: int) -> bool:
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        return False
    return a.shape == (n,) and bool(np.all(np.isfinite(a)))


def _shape(value: Any) -> str:
    return str(np.shape(value)) if value is not None else "None"


def value_fault(frame: dict[str, Any]) -> str | None:
    """What is wrong with a frame's values NAVSIM computes with ("key: expected ..., got ..."), or None. A NaN or
    zero quaternion would give NaN trajectories, a None route a TypeError in scene cutting, a wrong box layout a
    reshape error."""
    q = frame["ego2global_rotation"]
    if not _finite(q, 4) or float(np.linalg.norm(np.asarray(q, dtype=np.float64))) < 1e-12:
        return f"ego2global_rotation: expected a finite w, x, y, z quaternion of non-zero norm, got {_short(q)}"
    if not _finite(frame["ego2global_translation"], 3):
        return f"ego2global_translation: expected 3 finite metres, got {_short(frame['ego2global_translation'])}"
    if not _finite(frame["ego_dynamic_state"], 4):
        return f"ego_dynamic_state: expected 4 finite values vx, vy, ax, ay, got {_short(frame['ego_dynamic_state'])}"
    if not _finite(frame["driving_command"], 4):
        return f"driving_command: expected a 4-value one-hot, got {_short(frame['driving_command'])}"
    rb = frame["roadblock_ids"]
    if isinstance(rb, (str, bytes)) or not isinstance(rb, (list, tuple, np.ndarray)):
        return f"roadblock_ids: expected a list of roadblock id strings (empty without a route), got {_short(rb)}"
    if frame["lidar_path"] is not None and not isinstance(frame["lidar_path"], str):
        return f"lidar_path: expected a relative path string or None, got {type(frame['lidar_path']).__name__}"
    anns = frame.get("anns")
    if anns is not None:
        if not isinstance(anns, dict) or any(k not in anns for k in ANN_KEYS):
            lacking = [k for k in ANN_KEYS if not isinstance(anns, dict) or k not in anns]
            return f"anns: expected the keys {', '.join(ANN_KEYS)}, lacks {lacking[0]!r}"
        boxes = np.asarray(anns["gt_boxes"])
        n = len(anns["gt_names"])
        if not (boxes.ndim == 2 and boxes.shape[1] == 7) and not (boxes.size == 0 and n == 0):
            return (f"anns['gt_boxes']: expected (N, 7) x, y, z, length, width, height, yaw, got shape "
                    f"{_shape(anns['gt_boxes'])}")
        if boxes.size and not np.all(np.isfinite(boxes.astype(np.float64))):
            return "anns['gt_boxes']: expected finite values, got NaN or inf"
        if boxes.reshape(-1, 7).shape[0] != n or len(anns["track_tokens"]) != n:
            return (f"anns: expected gt_boxes, gt_names and track_tokens of equal length, got "
                    f"{boxes.reshape(-1, 7).shape[0]}, {n}, {len(anns['track_tokens'])}")
    return None


def _short(value: Any) -> str:
    if value is None:
        return "None"
    try:
        return str(np.round(np.asarray(value, dtype=np.float64), 4).tolist())[:80]
    except (TypeError, ValueError):
        return f"{type(value).__name__} {str(value)[:60]}"


def frame_faults(path: Path, frames: list[dict[str, Any]]) -> dict[int, str]:
    """{frame index: one-line message naming file, frame token, key and what was expected} for every frame whose
    values cannot be used; scenes containing one are skipped (or, with --strict, the first is the error)."""
    out = {}
    for i, fr in enumerate(frames):
        fault = value_fault(fr)
        if fault is not None:
            out[i] = f"{frame_where(path, i, fr)}: {fault}"
    return out


def quaternion_yaw(q: Any) -> float:
    """Yaw of a w, x, y, z quaternion exactly as NAVSIM takes it: pyquaternion's `yaw_pitch_roll[0]`, which
    normalises first and then gives atan2(2 (w z - x y), 1 - 2 (y^2 + z^2)). On real logs (a few degrees of roll and
    pitch) the naive unnormalised atan2(2 (w z + x y), ...) is off by about a milliradian, 5 cm at 4 s."""
    v = np.asarray(q, dtype=np.float64).reshape(-1)
    norm = float(np.sqrt(v @ v)) if v.size == 4 else float("nan")
    if not np.isfinite(norm) or norm < 1e-12:
        raise ValueError(f"a w, x, y, z quaternion of finite, non-zero norm, got {v.tolist()}")
    w, x, y, z = v / norm
    return float(np.arctan2(2.0 * (w * z - x * y), 1.0 - 2.0 * (y * y + z * z)))


def global_pose(frame: dict[str, Any]) -> np.ndarray:
    """(x, y, yaw) of the rear axle in the map frame: translation x, y and the quaternion's yaw (quaternion_yaw)."""
    t = np.asarray(frame["ego2global_translation"], dtype=np.float64)
    return np.array([t[0], t[1], quaternion_yaw(frame["ego2global_rotation"])])


class SkipScene(Exception):
    """A scene that cannot be converted: `reason` is the counter's key, the message one line naming file, frame
    token, key and what was expected. Dropped and counted, or with --strict the error."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


def cut_scenes(frames: list[dict[str, Any]], flt: SceneFilter, faults: dict[int, str] | None = None
               ) -> tuple[list[int], Counter, list[tuple[str, str]]]:
    """Start indices of the scenes NAVSIM's SceneLoader cuts from one log, why others were not taken, and (scene
    token, message) of the scenes skipped for a bad frame (`faults` from frame_faults)."""
    n, h = flt.num_frames, flt.num_history_frames
    step = flt.frame_interval or n
    starts, why, skipped = [], Counter(), []
    faults = faults or {}
    tokens = None if flt.tokens is None else set(flt.tokens)
    if len(frames) < n:
        why["log_shorter_than_a_scene"] += 1
    for i in range(0, len(frames) - n + 1, step):
        current = frames[i + h - 1]
        bad = [faults[j] for j in range(i, i + n) if j in faults]
        if bad:
            if tokens is None or current["token"] in tokens:
                why["bad_frame"] += 1
                skipped.append((str(current["token"]), bad[0]))
            continue
        if flt.has_route and len(current["roadblock_ids"]) == 0:
            why["no_route"] += 1
            continue
        if tokens is not None and current["token"] not in tokens:
            continue  # not asked for: not a drop
        starts.append(i)
    return starts, why, skipped


# ----------------------------------------------------------------------------------------------- samples
def _read_image(path: Path, where: str, key: str) -> np.ndarray:
    """A camera JPEG as NAVSIM's PIL load gives it (uint8 RGB); a truncated or undecodable file is a SkipScene
    (PIL refuses truncated files; OpenCV would decode the first rows and grey the rest)."""
    import cv2

    if not path.is_file():
        raise SkipScene("missing_camera", f"{where}: {key} {path} not found")
    data = path.read_bytes()
    img = None
    if data[:2] == b"\xff\xd8" and b"\xff\xd9" in data[-64:]:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise SkipScene("corrupt_camera", f"{where}: {key} {path}: expected a complete JPEG image, got "
                        f"{len(data)} bytes that do not decode (truncated?)")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def frame_sample(frame: dict[str, Any], blobs: Path, preset: Preset, where: str = "") -> dict[str, np.ndarray]:
    """camera, lidar_bev, ego_status of one frame, through the same SensorFrame the live agent publishes. `where`
    (frame_where) names the frame in SkipScene messages."""
    where = where or f"frame (token {frame.get('token', '?')})"
    images = [_read_image(blobs / frame["cams"][cam]["data_path"], where, f"cams[{cam!r}]['data_path']")
              for cam in ("CAM_L0", "CAM_F0", "CAM_R0")]
    if frame["lidar_path"] is None:
        raise SkipScene("missing_lidar", f"{where}: lidar_path is None (no LiDAR for this frame)")
    lpath = blobs / frame["lidar_path"]
    if not lpath.is_file():
        raise SkipScene("missing_lidar", f"{where}: lidar_path {lpath} not found")
    try:
        points = read_pcd(lpath.read_bytes())
    except PcdError as exc:
        raise SkipScene("corrupt_lidar", f"{where}: lidar_path {lpath}: expected a binary PCD, {exc}") from None
    dyn = np.asarray(frame["ego_dynamic_state"], dtype=np.float32)
    feats = navsim_agent.frame_features(images[0], images[1], images[2], points, dyn[:2], dyn[2:],
                                        frame["driving_command"], preset.name)
    return features_sample(feats, global_pose(frame))


def features_sample(feats: dict[str, Any], pose: np.ndarray) -> dict[str, np.ndarray]:
    """navsim_agent.frame_features -> the SensorFrame the live agent publishes -> its network sample (camera,
    lidar_bev, ego_status): the one builder of converted data, NAVSIM-side training features and serving."""
    msg = SensorFrame(ego_pose=np.asarray(pose, np.float64), ego_velocity=feats["ego_velocity"],
                      ego_acceleration=feats["ego_acceleration"], command=feats["command"], camera=feats["camera"],
                      lidar_bev=feats["lidar_bev"], scenario="navsim")
    return msg.to_sample()


def _boxes(frame: dict[str, Any]) -> tuple[np.ndarray, np.ndarray, list[str]]:
    """(N, 7) ego-frame boxes, (N,) names, track tokens of a frame (empty without anns)."""
    anns = frame.get("anns")
    if anns is None:
        return np.zeros((0, 7)), np.zeros(0, dtype=str), []
    return (np.asarray(anns["gt_boxes"], dtype=np.float64).reshape(-1, 7), np.asarray(anns["gt_names"]).astype(str),
            [str(t) for t in anns["track_tokens"]])


def agent_targets(window: list[dict[str, Any]], h: int, poses_now: np.ndarray, preset: Preset, horizon: int
                  ) -> dict[str, np.ndarray]:
    """agents (MAX_AGENTS, 5), agents_mask, agents_future (MAX_AGENTS, horizon, 3), agents_future_mask."""
    out = {"agents": np.zeros((MAX_AGENTS, 5), np.float32), "agents_mask": np.zeros(MAX_AGENTS, bool),
           "agents_future": np.zeros((MAX_AGENTS, horizon, 3), np.float32),
           "agents_future_mask": np.zeros((MAX_AGENTS, horizon), bool)}
    boxes, names, tracks = _boxes(window[h - 1])
    s = preset.sensors
    keep = ((names == "vehicle") & (boxes[:, 0] >= s.bev_x_range[0]) & (boxes[:, 0] < s.bev_x_range[1])
            & (boxes[:, 1] >= s.bev_y_range[0]) & (boxes[:, 1] < s.bev_y_range[1]))
    idx = np.nonzero(keep)[0]
    idx = idx[np.argsort(np.hypot(boxes[idx, 0], boxes[idx, 1]), kind="stable")][:MAX_AGENTS]
    for slot, j in enumerate(idx):
        b = boxes[j]
        out["agents"][slot] = (b[0], b[1], np.arctan2(np.sin(b[6]), np.cos(b[6])), b[3], b[4])
        out["agents_mask"][slot] = True
    for k in range(horizon):
        fb, _, ft = _boxes(window[h + k])
        where = {t: r for r, t in enumerate(ft)}
        for slot, j in enumerate(idx):
            r = where.get(tracks[j])
            if r is None:
                continue
            p = navsim_agent.compose(poses_now[k], fb[r, [0, 1, 6]])  # future ego frame -> current ego frame
            out["agents_future"][slot, k] = p
            out["agents_future_mask"][slot, k] = True
    return out


def world_agents(frame: dict[str, Any], pose: np.ndarray) -> np.ndarray:
    """The frame's `vehicle` boxes as world rows of schemas.world_types.AGENT_FIELDS (x, y, heading, speed,
    length, width)."""
    boxes, names, _ = _boxes(frame)
    boxes = boxes[names == "vehicle"]
    rows = np.zeros((len(boxes), 6))
    for i, b in enumerate(boxes):
        rows[i, :3] = navsim_agent.compose(pose, b[[0, 1, 6]])
        rows[i, 4:] = b[3], b[4]
    return rows


def scene_sample(window: list[dict[str, Any]], flt: SceneFilter, blobs: Path, preset: Preset,
                 fields: dict[str, tuple[str, tuple[int, ...]]], road: Any = None,
                 map_origin: np.ndarray | None = None, where: str = "") -> dict[str, np.ndarray]:
    """One scene (history + future frames) -> one sample of `fields` (episode/step set by the caller). `road` is
    the log's RoadGeometry from the map, shifted by `map_origin` (None: no map target); `where` names the current
    frame in SkipScene messages."""
    h = flt.num_history_frames
    poses = np.stack([global_pose(fr) for fr in window])
    origin = poses[h - 1]
    sample = {k: np.zeros(shape, dtype=dtype) for k, (dtype, shape) in fields.items()}
    sample.update(frame_sample(window[h - 1], blobs, preset, where))
    if road is not None:
        from world.sensors import renderer_for

        local = origin - np.array([map_origin[0], map_origin[1], 0.0])
        sample["bev_semantic"] = renderer_for(road, preset.sensors).bev_semantic(
            local, world_agents(window[h - 1], local))
    hist = absolute_to_relative(origin, poses[h - preset.history_frames : h])
    future = absolute_to_relative(origin, poses[h : h + preset.horizon_poses])
    sample["ego_history"] = hist.astype(np.float32)
    sample["trajectory"] = future.astype(np.float32)
    sample.update(agent_targets(window, h, future, preset, preset.horizon_poses))
    return sample


def skip_examples(skipped: list[tuple[str, str]], per_reason: int = 2) -> list[str]:
    """A few (reason, message) skips for the summary: the first `per_reason` of each reason."""
    seen: Counter = Counter()
    out = []
    for reason, line in skipped:
        if seen[reason] < per_reason:
            out.append(f"{reason}: {line}")
        seen[reason] += 1
    return out


def _log_job(job: dict[str, Any]) -> dict[str, Any]:
    """All samples of one log (runs in a worker process when --workers > 1)."""
    path = Path(job["path"])
    flt: SceneFilter = job["filter"]
    preset = get_preset(job["preset"])
    fields = dataset_fields(preset)
    out: dict[str, Any] = {"index": job["index"], "log": path.stem, "drops": Counter(), "tokens": [], "steps": [],
                           "samples": [], "no_anns": 0, "error": None, "skipped": []}
    try:
        frames = load_log(path, job.get("trust_pickle", False))
        faults = frame_faults(path, frames)
        starts, why, bad = cut_scenes(frames, flt, faults)
        if bad and job["strict"]:
            raise LayoutError(bad[0][1])
        out["drops"].update(why)
        out["skipped"] += [("bad_frame", f"scene {token}: {msg}") for token, msg in bad]
        out["n_frames"] = len(frames)
        out["map_location"] = frames[0]["map_location"] if frames else None
        road = map_origin = None
        if job["maps"] and starts:
            road, map_origin = log_road(job["maps"], [f for j, f in enumerate(frames) if j not in faults], preset)
        for i in starts:
            window = frames[i : i + flt.num_frames]
            current = window[flt.num_history_frames - 1]
            try:
                s = scene_sample(window, flt, Path(job["blobs"]), preset, fields, road, map_origin,
                                 frame_where(path, i + flt.num_history_frames - 1, current))
            except SkipScene as exc:
                if job["strict"]:
                    raise LayoutError(str(exc)) from None
                out["drops"][exc.reason] += 1
                out["skipped"].append((exc.reason, f"scene {current['token']}: {exc}"))
                continue
            if current.get("anns") is None:
                out["no_anns"] += 1
            out["tokens"].append(str(current["token"]))
            out["steps"].append(i + flt.num_history_frames - 1)
            out["samples"].append(s)
    except (LayoutError, ValueError, FileNotFoundError) as exc:  # MapError is a ValueError
        out["error"] = str(exc)
    return out


def log_road(maps: str, frames: list[dict[str, Any]], preset: Preset) -> tuple[Any, np.ndarray]:
    """The log's road from the map: every feature within the BEV's reach of any ego pose, shifted to the first
    pose (small numbers for the raster); returns (RoadGeometry, origin xy)."""
    from datasources.nuplan_maps import MapSet

    xy = np.stack([global_pose(f)[:2] for f in frames])
    s = preset.sensors
    reach = float(np.hypot(max(abs(v) for v in s.bev_x_range), max(abs(v) for v in s.bev_y_range))) + 10.0
    origin = np.round(xy[0])
    lo, hi = xy.min(axis=0) - reach, xy.max(axis=0) + reach
    road = MapSet(maps).road_geometry(frames[0]["map_location"], (lo[0], lo[1], hi[0], hi[1]), (origin[0], origin[1]))
    return road, origin


# ---------------------------------------------------------------------------------------------- converter
def find_maps(maps_root: str | None) -> Path | None:
    """The nuPlan maps folder when it looks complete (nuplan-maps-v1.0.json present), else None."""
    root = maps_root or os.environ.get("NUPLAN_MAPS_ROOT")
    if not root:
        return None
    p = Path(root)
    return p if (p / f"{MAP_VERSION}.json").is_file() else None


def convert(root: str | Path, split: str, out: str | Path, flt: SceneFilter, preset_name: str = "tiny",
            maps_root: str | None = None, workers: int | WorkerOptions = 1, overwrite: bool = False,
            strict: bool = False,
            progress: bool = True, shard_size: int = SHARD_SIZE, trust_pickle: bool = False) -> dict[str, Any]:
    """Convert one split; returns the manifest (plus `_elapsed_s` and `_notes`, not written to disk).
    `trust_pickle` reads the logs with the full unpickler (load_log)."""
    from tqdm import tqdm

    preset = get_preset(preset_name)
    if preset.horizon_poses > flt.num_future_frames:
        raise ValueError(f"the scene filter has {flt.num_future_frames} future frames; the trajectory target needs "
                         f"{preset.horizon_poses} (4 s)")
    if preset.history_frames > flt.num_history_frames:
        raise ValueError(f"the scene filter has {flt.num_history_frames} history frames; ego_history needs "
                         f"{preset.history_frames}")
    root = Path(root)
    logs_dir, blobs = root / "navsim_logs" / split, root / "sensor_blobs" / split
    if not root.is_dir():
        raise FileNotFoundError(f"OpenScene root {root} not found")
    if not logs_dir.is_dir():
        raise LayoutError(f"{logs_dir} not found: ROOT must hold navsim_logs/<split>/*.pkl and sensor_blobs/<split>/ "
                          "(OPENSCENE_DATA_ROOT's layout)")
    if not blobs.is_dir():
        raise LayoutError(f"{blobs} not found: sensors go to sensor_blobs/<split>/<log>/CAM_*/ and MergedPointCloud/")
    paths = sorted(logs_dir.glob("*.pkl"))
    absent: list[str] = []
    if flt.log_names is not None:
        wanted = set(flt.log_names)
        absent = sorted(wanted - {p.stem for p in paths})
        paths = [p for p in paths if p.stem in wanted]
    if not paths:
        raise LayoutError(f"{logs_dir} holds no log pickles" + (" named in the filter" if flt.log_names else ""))
    out = prepare_dataset_dir(out, overwrite, OUTPUT_PARTS, check_only=True)
    fields = dataset_fields(preset)
    maps = find_maps(maps_root)
    if maps_root and maps is None:
        raise LayoutError(f"--maps {maps_root}: no {MAP_VERSION}.json there (NUPLAN_MAPS_ROOT's layout)")
    if maps is not None:
        from datasources.nuplan_maps import MapSet

        MapSet(maps)  # a broken map set is one line now, not one per worker
    jobs = [{"index": i, "path": str(p), "blobs": str(blobs), "filter": flt, "preset": preset.name, "strict": strict,
             "maps": str(maps) if maps else None, "trust_pickle": trust_pickle} for i, p in enumerate(paths)]
    # everything is written to a staging folder beside --out and swapped in at the end: an error or Ctrl-C leaves
    # --out as it was (no half-written shards next to an old manifest)
    stage = out.parent / f".{out.name}.partial-{os.getpid()}"
    if stage.exists():
        shutil.rmtree(stage)
    stage.mkdir(parents=True)
    writer = _ShardWriter(stage, fields, shard_size)
    episodes: list[dict[str, Any]] = []
    drops: Counter = Counter()
    skipped: list[tuple[str, str]] = []  # (reason, message) of every scene not converted
    no_anns = frames_read = 0
    t0 = time.perf_counter()
    bar = tqdm(total=len(jobs), unit="log", desc=f"navsim {split}", disable=not progress, dynamic_ncols=True)
    try:
        options = workers if isinstance(workers, WorkerOptions) else WorkerOptions(workers=int(workers))
        runner = Runner(options, label=lambda job: f"log {Path(job['path']).name}")
        for res in runner.map(_log_job, jobs):
            bar.update(1)
            if res["error"] is not None:
                raise LayoutError(res["error"])
            frames_read += res.get("n_frames", 0)
            drops.update(res["drops"])
            skipped += res["skipped"]
            no_anns += res["no_anns"]
            room = None if flt.max_scenes is None else flt.max_scenes - writer.total
            samples = res["samples"][:room] if room is not None else res["samples"]
            if samples:
                stacked = {k: np.stack([s[k] for s in samples]) for k in fields}
                stacked["episode"][:] = len(episodes)
                stacked["step"][:] = res["steps"][: len(samples)]
                episodes.append({"scenario": "navsim", "log_name": res["log"], "map_location": res["map_location"],
                                 "n_samples": len(samples), "first_sample": writer.total,
                                 "tokens": res["tokens"][: len(samples)]})
                writer.append(stacked)
            bar.set_postfix(samples=writer.total, dropped=sum(drops.values()))
            if flt.max_scenes is not None and writer.total >= flt.max_scenes:
                break
        writer.close()
    except BaseException:
        writer.close()
        shutil.rmtree(stage, ignore_errors=True)
        raise
    finally:
        bar.close()
    notes = [f"map target: drawn from the nuPlan maps at {maps}" if maps else
             "map target: no nuPlan maps (NUPLAN_MAPS_ROOT / --maps); bev_semantic is background and `mimir train` "
             "masks the BEV-semantic and DAC losses"]
    if no_anns:
        notes.append(f"{no_anns} scenes had no `anns` (test-style metadata): no agent targets")
    if absent:
        notes.append(f"{len(absent)} log names of the filter have no pickle in {logs_dir} (e.g. {absent[0]})")
    if flt.ignored:
        notes.append(f"filter fields not used by this reader: {', '.join(flt.ignored)}")
    manifest = {
        "format": FORMAT, "format_version": FORMAT_VERSION, "preset": preset.name, "split": split,
        "sample_dt_s": navsim_agent.POSE_DT_S, "shard_size": shard_size,
        "fields": {k: [d, list(s)] for k, (d, s) in fields.items()}, "n_samples": writer.total,
        "shards": writer.shards, "episodes": episodes, "dropped": dict(sorted(drops.items())),
        "map_target": maps is not None, "maps_root": str(maps) if maps else None,
        "source": {"root": str(root.resolve()), "split": split, "filter": flt.source, "logs": len(paths),
                   "frames": frames_read, "num_history_frames": flt.num_history_frames,
                   "num_future_frames": flt.num_future_frames, "frame_interval": flt.frame_interval,
                   "has_route": flt.has_route},
        "skipped_examples": skip_examples(skipped), "skipped_file": SKIPPED if skipped else None,
        "frames": "rear axle, NAVSIM ego frame (x forward, y left); trajectory 8 poses at 0.5 s",
        "notes": notes,
    }
    try:
        if skipped:
            (stage / SKIPPED).write_text("".join(f"{r}: {line}\n" for r, line in skipped), encoding="utf-8")
        (stage / MANIFEST).write_text(json.dumps(manifest, indent=1))
        prepare_dataset_dir(out, overwrite, OUTPUT_PARTS)  # the old dataset goes only now
        for part in (*OUTPUT_PARTS, MANIFEST):  # the manifest last: it is what makes --out a dataset
            if (stage / part).exists():
                os.replace(stage / part, out / part)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    manifest["_elapsed_s"] = time.perf_counter() - t0
    return manifest


def is_navsim_dataset(path: str | Path) -> bool:
    """True for a folder written by `mimir data navsim`."""
    man = Path(path) / MANIFEST
    try:
        return json.loads(man.read_text()).get("format") == FORMAT
    except (OSError, ValueError):
        return False


def lacks_map_target(data: str) -> list[str]:
    """The dataset folders of a --data list whose manifests say they carry no BEV map target."""
    out = []
    for part in str(data).split(","):
        part = part.strip()
        if not part:
            continue
        try:
            man = json.loads((Path(part) / MANIFEST).read_text())
        except (OSError, ValueError):
            continue
        if man.get("map_target") is False:
            out.append(part)
    return out


MAP_LOSS_WEIGHTS = ("w_bev", "w_dac")  # the losses whose targets come from the map: BEV semantic, DAC


def mask_map_losses(cfg: Any, data: str) -> list[str]:
    """Zero the map-derived loss weights of a training config when any --data folder lacks a map target; returns
    the names set to 0. Model and loss definitions are unchanged, and the config saved with the checkpoint says it."""
    if not lacks_map_target(data):
        return []
    masked = [k for k in MAP_LOSS_WEIGHTS if hasattr(cfg, k)]
    for k in masked:
        setattr(cfg, k, 0.0)
    return masked


# --------------------------------------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--root", required=True, help="OPENSCENE_DATA_ROOT: holds navsim_logs/ and sensor_blobs/")
    parser.add_argument("--split", required=True, help="log folder under navsim_logs/ (mini, trainval, test, ...)")
    parser.add_argument("--filter", default=None, help="scene filter YAML (NAVSIM's scene_filter/*.yaml, e.g. "
                        "navtest.yaml); default: every scene (4 history, 10 future frames, non-overlapping)")
    parser.add_argument("--out", required=True, help="output dataset folder")
    parser.add_argument("--preset", default="tiny", help="sensor sizes: tiny or paper (default tiny)")
    parser.add_argument("--maps", default=None, help="nuPlan maps root (default $NUPLAN_MAPS_ROOT)")
    parser.add_argument("--max-scenes", type=int, default=None, help="stop after N scenes (overrides the filter)")
    add_worker_arguments(parser, 1, "worker processes, one log each (default 1), CPUs of a local Ray")
    parser.add_argument("--strict", action="store_true", help="a scene that cannot be converted (missing or corrupt "
                        "sensor blob, NaN or malformed frame values) is an error, not a counted drop")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing dataset in --out")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--trust-pickle", action="store_true",
                        help="unpickle the logs with the full unpickler (it can run code a file names); by default "
                             "only builtins and numpy arrays are allowed and anything else is refused")


def run(args: argparse.Namespace) -> int:
    options = options_from_args(args)
    flt = load_filter(args.filter)
    if args.max_scenes is not None:
        if args.max_scenes < 1:
            raise ValueError("--max-scenes must be >= 1")
        flt.max_scenes = args.max_scenes
    man = convert(args.root, args.split, args.out, flt, args.preset, args.maps, options, args.overwrite,
                  args.strict, not args.no_progress, trust_pickle=args.trust_pickle)
    src, n = man["source"], man["n_samples"]
    drops = ", ".join(f"{k} {v}" for k, v in man["dropped"].items()) or "none"
    print(f"read {src['logs']} logs ({src['frames']} frames) of {args.split} with filter {src['filter']}; wrote {n} "
          f"samples from {len(man['episodes'])} logs to {args.out} in {man['_elapsed_s']:.1f} s; not taken: {drops}")
    for ex in man["skipped_examples"]:
        print(f"  skipped {ex}")
    if man["skipped_file"]:
        print(f"  every skipped scene and why: {Path(args.out) / man['skipped_file']}")
    for note in man["notes"]:
        print(f"note: {note}")
    if n == 0:
        print("warning: no samples were written")
        return 1
    return 0
