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
line naming the file; a scene with a missing sensor blob is dropped and counted (navtrain ships partial blobs),
or is an error with --strict.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import pickle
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
def load_log(path: Path, trust_pickle: bool = False) -> list[dict[str, Any]]:
    """One log pickle -> its frames, checked for every key NAVSIM uses (one-line LayoutError otherwise).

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
        where = f"{path.name} frame {i} (token {fr.get('token', '?')})"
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
        t, q = np.asarray(fr["ego2global_translation"]), np.asarray(fr["ego2global_rotation"])
        if t.shape != (3,) or q.shape != (4,):
            raise LayoutError(f"{where}: ego2global_translation must be (3,) and ego2global_rotation (4,) w,x,y,z")
        if np.asarray(fr["ego_dynamic_state"]).shape != (4,) or np.asarray(fr["driving_command"]).shape != (4,):
            raise LayoutError(f"{where}: ego_dynamic_state and driving_command must have 4 values")
        if fr["map_location"] not in MAP_LOCATIONS:
            raise LayoutError(f"{where}: unknown map_location {fr['map_location']!r}")
        anns = fr.get("anns")
        if anns is not None:
            lacking = [k for k in ANN_KEYS if k not in anns]
            if lacking:
                raise LayoutError(f"{where}: anns lacks {lacking[0]!r}")
            n = len(anns["gt_names"])
            if np.asarray(anns["gt_boxes"]).reshape(-1, 7).shape[0] != n or len(anns["track_tokens"]) != n:
                raise LayoutError(f"{where}: anns arrays differ in length")
    return frames


def global_pose(frame: dict[str, Any]) -> np.ndarray:
    """(x, y, yaw) of the rear axle in the map frame: translation x, y and the yaw of the w, x, y, z quaternion."""
    t = np.asarray(frame["ego2global_translation"], dtype=np.float64)
    w, x, y, z = (float(v) for v in frame["ego2global_rotation"])
    return np.array([t[0], t[1], np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))])


def cut_scenes(frames: list[dict[str, Any]], flt: SceneFilter) -> tuple[list[int], Counter]:
    """Start indices of the scenes NAVSIM's SceneLoader cuts from one log, and why others were not taken."""
    n, h = flt.num_frames, flt.num_history_frames
    step = flt.frame_interval or n
    starts, why = [], Counter()
    tokens = None if flt.tokens is None else set(flt.tokens)
    if len(frames) < n:
        why["log_shorter_than_a_scene"] += 1
    for i in range(0, len(frames) - n + 1, step):
        current = frames[i + h - 1]
        if flt.has_route and len(current["roadblock_ids"]) == 0:
            why["no_route"] += 1
            continue
        if tokens is not None and current["token"] not in tokens:
            continue  # not asked for: not a drop
        starts.append(i)
    return starts, why


# ----------------------------------------------------------------------------------------------- samples
def _read_image(path: Path) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise FileNotFoundError(path)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)  # NAVSIM loads images with PIL: RGB


class MissingBlob(Exception):
    def __init__(self, reason: str, path: Path) -> None:
        super().__init__(f"{reason}: {path}")
        self.reason, self.path = reason, path


def frame_sample(frame: dict[str, Any], blobs: Path, preset: Preset) -> dict[str, np.ndarray]:
    """camera, lidar_bev, ego_status of one frame, through the same SensorFrame the live agent publishes."""
    images = []
    for cam in ("CAM_L0", "CAM_F0", "CAM_R0"):
        path = blobs / frame["cams"][cam]["data_path"]
        if not path.is_file():
            raise MissingBlob("missing_camera", path)
        images.append(_read_image(path))
    if frame["lidar_path"] is None:
        raise MissingBlob("missing_lidar", blobs / "<lidar_path None>")
    lpath = blobs / frame["lidar_path"]
    if not lpath.is_file():
        raise MissingBlob("missing_lidar", lpath)
    try:
        points = read_pcd(lpath.read_bytes())
    except PcdError as exc:
        raise LayoutError(f"{lpath}: {exc}") from None
    dyn = np.asarray(frame["ego_dynamic_state"], dtype=np.float32)
    feats = navsim_agent.frame_features(images[0], images[1], images[2], points, dyn[:2], dyn[2:],
                                        frame["driving_command"], preset.name)
    msg = SensorFrame(ego_pose=global_pose(frame), ego_velocity=feats["ego_velocity"],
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
                 map_origin: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """One scene (history + future frames) -> one sample of `fields` (episode/step set by the caller). `road` is
    the log's RoadGeometry from the map, shifted by `map_origin` (None: no map target)."""
    h = flt.num_history_frames
    poses = np.stack([global_pose(fr) for fr in window])
    origin = poses[h - 1]
    sample = {k: np.zeros(shape, dtype=dtype) for k, (dtype, shape) in fields.items()}
    sample.update(frame_sample(window[h - 1], blobs, preset))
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


def _log_job(job: dict[str, Any]) -> dict[str, Any]:
    """All samples of one log (runs in a worker process when --workers > 1)."""
    path = Path(job["path"])
    flt: SceneFilter = job["filter"]
    preset = get_preset(job["preset"])
    fields = dataset_fields(preset)
    out: dict[str, Any] = {"index": job["index"], "log": path.stem, "drops": Counter(), "tokens": [], "steps": [],
                           "samples": [], "no_anns": 0, "error": None, "missing": []}
    try:
        frames = load_log(path, job.get("trust_pickle", False))
        starts, why = cut_scenes(frames, flt)
        out["drops"].update(why)
        out["n_frames"] = len(frames)
        out["map_location"] = frames[0]["map_location"] if frames else None
        road = map_origin = None
        if job["maps"] and starts:
            road, map_origin = log_road(job["maps"], frames, preset)
        for i in starts:
            window = frames[i : i + flt.num_frames]
            try:
                s = scene_sample(window, flt, Path(job["blobs"]), preset, fields, road, map_origin)
            except MissingBlob as exc:
                if job["strict"]:
                    raise LayoutError(f"{exc.path} not found (scene {window[flt.num_history_frames - 1]['token']})"
                                      ) from None
                out["drops"][exc.reason] += 1
                if len(out["missing"]) < 3:
                    out["missing"].append(str(exc.path))
                continue
            current = window[flt.num_history_frames - 1]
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


def _run_jobs(jobs: list[dict[str, Any]], workers: int):  # noqa: ANN202 - iterator of job results
    if workers <= 1 or len(jobs) <= 1:
        for job in jobs:
            yield _log_job(job)
        return
    with mp.get_context("spawn").Pool(processes=min(workers, len(jobs))) as pool:
        yield from pool.imap(_log_job, jobs, chunksize=1)


# ---------------------------------------------------------------------------------------------- converter
def find_maps(maps_root: str | None) -> Path | None:
    """The nuPlan maps folder when it looks complete (nuplan-maps-v1.0.json present), else None."""
    root = maps_root or os.environ.get("NUPLAN_MAPS_ROOT")
    if not root:
        return None
    p = Path(root)
    return p if (p / f"{MAP_VERSION}.json").is_file() else None


def convert(root: str | Path, split: str, out: str | Path, flt: SceneFilter, preset_name: str = "tiny",
            maps_root: str | None = None, workers: int = 1, overwrite: bool = False, strict: bool = False,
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
    out = prepare_dataset_dir(out, overwrite, ("shards",))
    fields = dataset_fields(preset)
    maps = find_maps(maps_root)
    if maps_root and maps is None:
        raise LayoutError(f"--maps {maps_root}: no {MAP_VERSION}.json there (NUPLAN_MAPS_ROOT's layout)")
    if maps is not None:
        from datasources.nuplan_maps import MapSet

        MapSet(maps)  # a broken map set is one line now, not one per worker
    jobs = [{"index": i, "path": str(p), "blobs": str(blobs), "filter": flt, "preset": preset.name, "strict": strict,
             "maps": str(maps) if maps else None, "trust_pickle": trust_pickle} for i, p in enumerate(paths)]
    writer = _ShardWriter(out, fields, shard_size)
    episodes: list[dict[str, Any]] = []
    drops: Counter = Counter()
    missing_examples: list[str] = []
    no_anns = frames_read = 0
    t0 = time.perf_counter()
    bar = tqdm(total=len(jobs), unit="log", desc=f"navsim {split}", disable=not progress, dynamic_ncols=True)
    try:
        for res in _run_jobs(jobs, workers):
            bar.update(1)
            if res["error"] is not None:
                raise LayoutError(res["error"])
            frames_read += res.get("n_frames", 0)
            drops.update(res["drops"])
            missing_examples += res["missing"][: max(0, 3 - len(missing_examples))]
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
    finally:
        bar.close()
        writer.close()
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
                   "has_route": flt.has_route, "missing_examples": missing_examples},
        "frames": "rear axle, NAVSIM ego frame (x forward, y left); trajectory 8 poses at 0.5 s",
        "notes": notes,
    }
    tmp = out / (MANIFEST + ".tmp")
    tmp.write_text(json.dumps(manifest, indent=1))
    os.replace(tmp, out / MANIFEST)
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
    parser.add_argument("--workers", type=int, default=1, help="worker processes, one log each (default 1)")
    parser.add_argument("--strict", action="store_true", help="a missing sensor blob is an error, not a drop")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing dataset in --out")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--trust-pickle", action="store_true",
                        help="unpickle the logs with the full unpickler (it can run code a file names); by default "
                             "only builtins and numpy arrays are allowed and anything else is refused")


def run(args: argparse.Namespace) -> int:
    if args.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {args.workers}")
    flt = load_filter(args.filter)
    if args.max_scenes is not None:
        if args.max_scenes < 1:
            raise ValueError("--max-scenes must be >= 1")
        flt.max_scenes = args.max_scenes
    man = convert(args.root, args.split, args.out, flt, args.preset, args.maps, args.workers, args.overwrite,
                  args.strict, not args.no_progress, trust_pickle=args.trust_pickle)
    src, n = man["source"], man["n_samples"]
    drops = ", ".join(f"{k} {v}" for k, v in man["dropped"].items()) or "none"
    print(f"read {src['logs']} logs ({src['frames']} frames) of {args.split} with filter {src['filter']}; wrote {n} "
          f"samples from {len(man['episodes'])} logs to {args.out} in {man['_elapsed_s']:.1f} s; not taken: {drops}")
    for ex in src["missing_examples"]:
        print(f"  e.g. missing {ex}")
    for note in man["notes"]:
        print(f"note: {note}")
    if n == 0:
        print("warning: no samples were written")
        return 1
    return 0
