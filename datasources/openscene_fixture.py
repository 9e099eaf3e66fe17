"""A small OpenScene-format tree written from the embedded world (tests, and trying `mimir data navsim` here).

`python -m datasources.openscene_fixture --out DIR` writes DIR/navsim_logs/<split>/<log>.pkl and
DIR/sensor_blobs/<split>/<log>/{CAM_*/<hex>.jpg, MergedPointCloud/<hex>.pcd} for a few expert episodes,
sub-sampled to 2 Hz, plus DIR/scene_filter.yaml in NAVSIM's SceneFilter format. Every frame carries every key of
the NAVSIM reference's checklist with its dtype, unit and frame:

- the pose is the REAR AXLE (world box centre moved back 1.461 m along the heading), ego2global_rotation the
  w, x, y, z quaternion of the heading, timestamps in microseconds 0.5 s apart, tokens 16 hex characters;
- ego_dynamic_state = rear-axle (vx, vy, ax, ay) in the rear-axle frame: (v_r, 0, a, v_r * yaw rate), v_r the
  rear-axle speed of world.vehicle.tracker_state (a kinematic bicycle's rear axle does not slip);
- anns boxes (x, y, z, l, w, h, yaw) in the rear-axle ego frame, names `vehicle`, velocities ego-frame;
- CAM_F0 / CAM_L0 / CAM_R0 are world camera renders (forward, and yawed +-55 degrees) upscaled to 1920x1080
  JPEG; the other five cameras are one grey 1920x1080 JPEG each (NAVSIM indexes all eight);
- MergedPointCloud: the world's 2-D LiDAR hits lifted to z = 1 m plus a ring of ground points at z = 0 (which
  TransFuser's z band drops), as binary PCD with fields x y z intensity ring lidar_info, in the rear-axle frame.

Pickles must load under NAVSIM's numpy 1.23: numpy 2 pickles arrays through `numpy._core`, which numpy 1.x cannot
import, so arrays are written as `numpy.ndarray(shape, dtype, buffer)` calls (`dump_numpy1`).
"""

from __future__ import annotations

import argparse
import hashlib
import io
import pickle
from pathlib import Path
from typing import Any

import numpy as np

from datasources.openscene import CAMERA_KEYS
from datasources.pcd import write_pcd

SPLIT = "mini"
MAP_LOCATION = "us-nv-las-vegas-strip"
IMAGE_HW = (1080, 1920)
SIDE_CAMERA_YAW_RAD = np.deg2rad(55.0)
FRAME_STRIDE = 5  # 10 Hz world log -> 2 Hz frames
T0_US = 1_620_000_000_000_000
BOX_HEIGHT_M = 1.6
MAP_DATA_VERSION = "9.15.1915"
UTM_CRS = "EPSG:32611"  # Las Vegas's UTM zone
UTM_ORIGIN = (664_000.0, 3_997_000.0)
LOG_SPACING_M = 5_000.0  # each log's road sits this far east of the previous one in the shared map


# -------------------------------------------------------------------------------------------- pickles
class _Numpy1Pickler(pickle.Pickler):
    """Arrays as numpy.ndarray(shape, dtype, bytearray): loadable by numpy 1.x and 2.x alike."""

    def reducer_override(self, obj: Any) -> Any:
        if isinstance(obj, np.ndarray):
            if obj.dtype.hasobject:
                raise TypeError("object arrays cannot be written numpy-1 compatible")
            a = np.ascontiguousarray(obj)
            return np.ndarray, (a.shape, a.dtype.str, bytearray(a.tobytes()))
        if isinstance(obj, np.generic):
            return type(obj.item()), (obj.item(),)
        return NotImplemented


def dump_numpy1(obj: Any) -> bytes:
    buf = io.BytesIO()
    _Numpy1Pickler(buf, protocol=pickle.HIGHEST_PROTOCOL).dump(obj)
    return buf.getvalue()


# ------------------------------------------------------------------------------------------ conversion
def _token(*parts: object) -> str:
    return hashlib.sha256("/".join(str(p) for p in parts).encode()).hexdigest()[:16]


def _quat(yaw: float) -> np.ndarray:
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def _homogeneous(pose: np.ndarray) -> np.ndarray:
    c, s = np.cos(pose[2]), np.sin(pose[2])
    m = np.eye(4)
    m[:2, :2] = [[c, -s], [s, c]]
    m[:2, 3] = pose[:2]
    return m


def rear_axle_truth(ego_rows: np.ndarray) -> np.ndarray:
    """(T, 7) world ego rows -> (T, 7): rear-axle x, y, heading, then ego_dynamic_state vx, vy, ax, ay."""
    from scoring.tracker import AX, HEADING, VX, YAW_RATE, X, Y
    from world.vehicle import tracker_state

    out = np.zeros((len(ego_rows), 7))
    for i, row in enumerate(ego_rows):
        s = tracker_state(row)
        out[i] = (s[X], s[Y], s[HEADING], s[VX], 0.0, s[AX], s[VX] * s[YAW_RATE])
    return out


def _camera_entry(path: str, yaw: float) -> dict[str, Any]:
    c, s = np.cos(yaw), np.sin(yaw)
    rot = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # optical (z fwd) -> ego (x fwd)
    yaw_m = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    k = np.array([[1545.0, 0.0, 960.0], [0.0, 1545.0, 560.0], [0.0, 0.0, 1.0]])
    return {"data_path": path, "sensor2lidar_rotation": yaw_m @ rot, "sensor2lidar_translation": np.array([1.6, 0.0,
            1.5]), "cam_intrinsic": k, "distortion": np.array([-0.35, 0.12, 0.0, 0.0, -0.02])}


def _lidar_points(hits_center: np.ndarray, rear_to_center: float, rng: np.random.Generator) -> np.ndarray:
    """World LiDAR hits (centre frame, 2-D) -> (6, N) rear-axle-frame points with z, plus ground returns."""
    hx = hits_center[:, 0] + rear_to_center
    ang = rng.uniform(-np.pi, np.pi, 200)
    rad = rng.uniform(3.0, 30.0, 200)
    x = np.concatenate([hx, rad * np.cos(ang)])
    y = np.concatenate([hits_center[:, 1], rad * np.sin(ang)])
    z = np.concatenate([np.full(len(hx), 1.0), np.zeros(200)])
    n = len(x)
    return np.stack([x, y, z, rng.uniform(0, 100, n), rng.integers(0, 64, n), rng.integers(0, 5, n)]).astype(np.float32)


def write_log(root: Path, log: Any, log_name: str, split: str = SPLIT, offset: tuple[float, float] = (0.0, 0.0)
              ) -> list[str]:
    """One EpisodeLog -> its pickle and sensor blobs; returns the frame tokens. Global poses are the world's plus
    `offset` (the log's place in the map's UTM frame)."""
    import cv2

    from schemas.presets import SensorSpec
    from scoring.tracker import REAR_AXLE_TO_CENTER_M
    from world.sensors import agents_in_ego_frame, renderer_for

    spec = SensorSpec(camera_hw=(270, 480), bev_hw=(64, 64))
    renderer = renderer_for(log.geometry, spec)
    rng = np.random.default_rng(int(_token(log_name, "rng"), 16))
    steps = list(range(0, log.n_steps, FRAME_STRIDE))
    truth = rear_axle_truth(log.ego[steps])
    blobs = root / "sensor_blobs" / split / log_name
    for cam in (*CAMERA_KEYS, "MergedPointCloud"):
        (blobs / cam).mkdir(parents=True, exist_ok=True)
    grey = cv2.imencode(".jpg", np.full((*IMAGE_HW, 3), 96, np.uint8), [cv2.IMWRITE_JPEG_QUALITY, 80])[1].tobytes()
    tokens = [_token(log_name, i) for i in range(len(steps))]
    scene_token = _token(log_name, "scene")
    frames = []
    for i, step in enumerate(steps):
        centre = log.ego[step, :3]
        agents = log.agents[step]
        cams: dict[str, Any] = {}
        for cam in CAMERA_KEYS:
            rel = f"{log_name}/{cam}/{_token(log_name, cam, i)}.jpg"
            yaw = {"CAM_F0": 0.0, "CAM_L0": SIDE_CAMERA_YAW_RAD, "CAM_R0": -SIDE_CAMERA_YAW_RAD}.get(cam)
            if yaw is None:
                (root / "sensor_blobs" / split / rel).write_bytes(grey)
                yaw = {"CAM_L1": 1.9, "CAM_L2": 2.6, "CAM_R1": -1.9, "CAM_R2": -2.6, "CAM_B0": np.pi}[cam]
            else:
                img = renderer.camera(centre + np.array([0.0, 0.0, yaw]), agents)  # RGB
                big = cv2.resize(img, (IMAGE_HW[1], IMAGE_HW[0]), interpolation=cv2.INTER_LINEAR)
                ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(big, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 85])
                (root / "sensor_blobs" / split / rel).write_bytes(jpg.tobytes())
            cams[cam] = _camera_entry(rel, yaw)
        hits, _ = renderer.lidar(centre, agents)
        lidar_rel = f"{log_name}/MergedPointCloud/{_token(log_name, 'pcd', i)}.pcd"
        write_pcd(str(root / "sensor_blobs" / split / lidar_rel), _lidar_points(hits, REAR_AXLE_TO_CENTER_M, rng))
        rear = truth[i, :3]
        glob = rear + np.array([offset[0], offset[1], 0.0])
        present = np.all(np.isfinite(agents), axis=1)
        boxes_c = agents_in_ego_frame(agents[present], rear)  # rear-axle ego frame: x, y, heading, l, w
        n = len(boxes_c)
        gt_boxes = np.zeros((n, 7))
        gt_boxes[:, [0, 1, 6, 3, 4]] = boxes_c[:, :5] if n else np.zeros((0, 5))
        gt_boxes[:, 2] = BOX_HEIGHT_M / 2
        gt_boxes[:, 5] = BOX_HEIGHT_M
        speed = agents[present, 3]
        rel_h = gt_boxes[:, 6]
        vel = np.stack([speed * np.cos(rel_h), speed * np.sin(rel_h), np.zeros(n)], axis=1)
        ids = log.agent_ids[present]
        ego2global = _homogeneous(glob)
        can_bus = np.zeros(18)
        can_bus[:3] = (glob[0], glob[1], 0.0)
        can_bus[3:7] = _quat(glob[2])
        can_bus[7:9] = truth[i, 5:7]
        can_bus[10:12] = truth[i, 3:5]
        command = np.zeros(4, dtype=np.int64)
        command[int(log.commands[step])] = 1
        frames.append({
            "token": tokens[i], "frame_idx": i, "timestamp": T0_US + i * 500_000, "log_name": log_name,
            "log_token": _token(log_name, "log"), "scene_name": f"log-{i // 40:04d}-{log.scenario}",
            "vehicle_name": "veh-00", "scene_token": scene_token, "map_location": MAP_LOCATION,
            "roadblock_ids": [str(lane) for lane in log.route_lanes], "can_bus": can_bus,
            "lidar_path": lidar_rel, "lidar2ego_translation": np.array([0.0, 0.0, 1.8]),
            "lidar2ego_rotation": [1.0, 0.0, 0.0, 0.0], "ego2global_translation": np.array([glob[0], glob[1], 0.0]),
            "ego2global_rotation": _quat(glob[2]), "ego_dynamic_state": [float(v) for v in truth[i, 3:7]],
            "traffic_lights": [], "driving_command": command, "cams": cams,
            "sample_prev": tokens[i - 1] if i > 0 else None,
            "sample_next": tokens[i + 1] if i + 1 < len(steps) else None,
            "ego2global": ego2global, "lidar2ego": np.eye(4), "lidar2global": ego2global,
            "anns": {"gt_boxes": gt_boxes, "gt_names": np.array(["vehicle"] * n), "gt_velocity_3d": vel,
                     "instance_tokens": [_token(log_name, "inst", int(a)) for a in ids],
                     "track_tokens": [_token(log_name, "track", int(a)) for a in ids]},
        })  # fmt: skip
    logs_dir = root / "navsim_logs" / split
    logs_dir.mkdir(parents=True, exist_ok=True)
    (logs_dir / f"{log_name}.pkl").write_bytes(dump_numpy1(frames))
    return tokens


def write_maps(maps_root: Path, roads: list[tuple[Any, tuple[float, float]]]) -> Path:
    """A nuPlan-style map set with one location: the logs' RoadGeometries, each shifted by its offset into the
    UTM zone of Las Vegas, stored as lon/lat (EPSG:4326) with `meta.projectedCoordSystem` = the UTM zone.
    Layers: the drivable polygons as lanes_polygons, lane centrelines as baseline_paths, boundaries as boundaries.
    """
    import json

    import geopandas as gpd
    import pandas as pd
    import pyogrio
    import pyproj
    import shapely

    from datasources.nuplan_maps import MAP_VERSION

    folder = maps_root / MAP_LOCATION / MAP_DATA_VERSION
    folder.mkdir(parents=True, exist_ok=True)
    (maps_root / f"{MAP_VERSION}.json").write_text(json.dumps({MAP_LOCATION: {"version": MAP_DATA_VERSION}}))
    tf = pyproj.Transformer.from_crs(UTM_CRS, "EPSG:4326", always_xy=True)
    rows: dict[str, list[Any]] = {"lanes_polygons": [], "baseline_paths": [], "boundaries": []}
    for road, (ox, oy) in roads:
        shift = lambda g, ox=ox, oy=oy: shapely.transform(  # noqa: E731 - world -> UTM -> lon/lat
            g, lambda xy: np.stack(tf.transform(xy[:, 0] + ox, xy[:, 1] + oy), axis=1))
        for poly in getattr(road.drivable, "geoms", [road.drivable]):
            rows["lanes_polygons"].append(shift(poly))
        rows["baseline_paths"] += [shift(shapely.LineString(lane.centerline)) for lane in road.lanes]
        rows["boundaries"] += [shift(shapely.LineString(b)) for b in road.boundaries if len(b) >= 2]
    path = folder / "map.gpkg"
    path.unlink(missing_ok=True)
    # written by GDAL's GeoPackage driver (pyogrio), as nuPlan's maps are GeoPackages any GIS library reads
    pyogrio.write_dataframe(pd.DataFrame({"key": ["geographicCoordSystem", "projectedCoordSystem"],
                                          "value": ["EPSG:4326", UTM_CRS]}), path, layer="meta", driver="GPKG")
    for layer, geoms in rows.items():
        gpd.GeoDataFrame({"fid_source": np.arange(len(geoms))}, geometry=geoms, crs="EPSG:4326").to_file(
            path, layer=layer, driver="GPKG", engine="pyogrio")
    return maps_root


def write_filter(path: Path, tokens: list[str], log_names: list[str] | None = None) -> None:
    """A scene filter YAML in NAVSIM's format (train_test_split/scene_filter/*.yaml)."""
    import yaml

    data = {"_target_": "navsim.common.dataclasses.SceneFilter", "_convert_": "all", "num_history_frames": 4,
            "num_future_frames": 10, "frame_interval": 1, "has_route": True, "max_scenes": None,
            "log_names": log_names, "tokens": tokens}
    path.write_text(yaml.safe_dump(data, sort_keys=False))


def write_fixture(out: str | Path, n_logs: int = 3, duration_s: float = 15.0, scenarios: tuple[str, ...] =
                  ("highway", "merge", "exit"), first_seed: int = 200000, maps: bool = True) -> dict[str, Any]:
    """Write the tree (and OUT/maps/, a nuPlan-style map set, unless maps=False); returns the truth:
    {log_name: {"log": EpisodeLog, "tokens": [...], "steps": [...], "offset": (x, y)}}."""
    from world.logs import rollout_episode

    root = Path(out)
    written: dict[str, Any] = {}
    seed = first_seed
    while len(written) < n_logs:
        if seed > first_seed + 50:
            raise RuntimeError("the world dropped too many fixture episodes")
        scenario = scenarios[len(written) % len(scenarios)]
        log = rollout_episode(scenario, seed, "test", duration_s)
        seed += 1
        if log is None:
            continue
        name = f"2021.05.12.22.00.38_veh-35_{seed - 1:05d}_{len(written):05d}"
        offset = (UTM_ORIGIN[0] + LOG_SPACING_M * len(written), UTM_ORIGIN[1])
        tokens = write_log(root, log, name, offset=offset)
        written[name] = {"log": log, "tokens": tokens, "steps": list(range(0, log.n_steps, FRAME_STRIDE)),
                         "offset": offset}
    if maps:
        write_maps(root / "maps", [(w["log"].geometry, w["offset"]) for w in written.values()])
    return written


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True)
    p.add_argument("--logs", type=int, default=3)
    p.add_argument("--duration", type=float, default=15.0, help="seconds per log (2 Hz frames: 2 per second)")
    args = p.parse_args(argv)
    written = write_fixture(args.out, args.logs, args.duration)
    tokens = [t for w in written.values() for t in w["tokens"][3:-10]]  # every scene token with 4/10 frames
    write_filter(Path(args.out) / "scene_filter.yaml", tokens, sorted(written))
    print(f"wrote {len(written)} logs to {args.out}, a map set in {args.out}/maps and scene_filter.yaml "
          f"({len(tokens)} tokens)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
