"""Stand-ins for the NAVSIM classes the agent meets, and a loader that builds AgentInputs as NAVSIM's does.

The `navsim` package cannot be installed here, so these mirror its interfaces as docs/navsim.md and NAVSIM's
own documentation describe them: SensorConfig's nine fields (bool or frame
index list), AgentInput's per-history-frame lists of EgoStatus (poses local to the last history frame), Cameras
(eight, images only where the sensor config asks) and Lidar ((6, N) float32), Trajectory's checks, and
TrajectorySampling's "any two of num_poses / time_horizon / interval_length determine the third".
Python 3.9 syntax and numpy / Pillow / pyquaternion (NAVSIM pins all three) only: the harness runs this in
NAVSIM's interpreter version. Poses take their yaw from pyquaternion as NAVSIM does, never from our reader's code.
"""

from __future__ import annotations

import pickle
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Dict, List, Optional, Union

import numpy as np

CAMERAS = ("cam_f0", "cam_l0", "cam_l1", "cam_l2", "cam_r0", "cam_r1", "cam_r2", "cam_b0")


class TrajectorySampling:
    def __init__(self, num_poses: Optional[int] = None, time_horizon: Optional[float] = None,
                 interval_length: Optional[float] = None) -> None:
        if num_poses is None:
            num_poses = int(round(time_horizon / interval_length))
        elif time_horizon is None:
            time_horizon = num_poses * interval_length
        elif interval_length is None:
            interval_length = time_horizon / num_poses
        self.num_poses, self.time_horizon, self.interval_length = int(num_poses), float(time_horizon), \
            float(interval_length)


@dataclass
class Trajectory:
    poses: np.ndarray
    trajectory_sampling: TrajectorySampling = field(
        default_factory=lambda: TrajectorySampling(time_horizon=4, interval_length=0.5))

    def __post_init__(self) -> None:
        assert self.poses.ndim == 2, "Trajectory poses should have two dimensions for samples and poses."
        assert self.poses.shape[1] == 3, "Trajectory poses should have three columns for (x, y, heading)."
        assert self.poses.shape[0] == self.trajectory_sampling.num_poses, "Trajectory poses and sampling differ."


@dataclass
class SensorConfig:
    cam_f0: Union[bool, List[int]]
    cam_l0: Union[bool, List[int]]
    cam_l1: Union[bool, List[int]]
    cam_l2: Union[bool, List[int]]
    cam_r0: Union[bool, List[int]]
    cam_r1: Union[bool, List[int]]
    cam_r2: Union[bool, List[int]]
    cam_b0: Union[bool, List[int]]
    lidar_pc: Union[bool, List[int]]

    def wants(self, sensor: str, index: int) -> bool:
        v = getattr(self, sensor)
        return bool(v) if isinstance(v, bool) else index in v


@dataclass
class Camera:
    image: Optional[np.ndarray] = None
    sensor2lidar_rotation: Optional[np.ndarray] = None
    sensor2lidar_translation: Optional[np.ndarray] = None
    intrinsics: Optional[np.ndarray] = None
    distortion: Optional[np.ndarray] = None
    camera_path: Optional[Path] = None  # NAVSIM v2: the relative data_path of a loaded image


@dataclass
class Cameras:
    cam_f0: Camera
    cam_l0: Camera
    cam_l1: Camera
    cam_l2: Camera
    cam_r0: Camera
    cam_r1: Camera
    cam_r2: Camera
    cam_b0: Camera


@dataclass
class Lidar:
    lidar_pc: Optional[np.ndarray] = None
    lidar_path: Optional[Path] = None  # NAVSIM v2


class LidarPathMissing(TypeError):
    """What NAVSIM's loader hits when the sensor config asks for LiDAR and the frame's lidar_path is None."""


@dataclass
class EgoStatus:
    ego_pose: np.ndarray
    ego_velocity: np.ndarray
    ego_acceleration: np.ndarray
    driving_command: np.ndarray
    in_global_frame: bool = False


@dataclass
class AgentInput:
    ego_statuses: List[EgoStatus]
    cameras: List[Cameras]
    lidars: List[Lidar]


@dataclass
class Annotations:
    boxes: np.ndarray  # (N, 7) x, y, z, length, width, height, heading, ego frame
    names: List[str]
    velocity_3d: np.ndarray
    instance_tokens: List[str]
    track_tokens: List[str]


@dataclass
class Frame:
    token: str
    timestamp: int
    roadblock_ids: List[str]
    traffic_lights: List[Any]
    annotations: Optional[Annotations]
    ego_status: EgoStatus  # global pose (in_global_frame True)


@dataclass
class SceneMetadata:
    log_name: str
    scene_token: str
    map_name: str
    initial_token: str
    num_history_frames: int
    num_future_frames: int


@dataclass
class Scene:
    """NAVSIM's Scene without map and sensors: metadata, frames, the future trajectory as NAVSIM cuts it."""

    scene_metadata: SceneMetadata
    frames: List[Frame]

    def get_future_trajectory(self, num_trajectory_frames: Optional[int] = None) -> Trajectory:
        h = self.scene_metadata.num_history_frames
        n = num_trajectory_frames or self.scene_metadata.num_future_frames
        origin = self.frames[h - 1].ego_status.ego_pose
        poses = np.stack([_local(origin, self.frames[h + k].ego_status.ego_pose) for k in range(n)])
        return Trajectory(poses.astype(np.float32), TrajectorySampling(num_poses=n, interval_length=0.5))


def _yaw(q: Any) -> float:
    """NAVSIM's own call: pyquaternion's Quaternion(w, x, y, z).yaw_pitch_roll[0] (not our reader's formula)."""
    from pyquaternion import Quaternion

    return float(Quaternion(*(float(v) for v in q)).yaw_pitch_roll[0])


def _local(origin: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """NAVSIM's convert_absolute_to_relative_se2_array: subtract, rotate by -origin yaw, wrap heading."""
    c, s = np.cos(origin[2]), np.sin(origin[2])
    d = pose[:2] - origin[:2]
    h = pose[2] - origin[2]
    return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], np.arctan2(np.sin(h), np.cos(h))])


class SceneLoader:
    """NAVSIM's SceneLoader for the AgentInput path: scene windows per log, AgentInput per token."""

    def __init__(self, root: str, split: str, sensor_config: SensorConfig, num_history_frames: int = 4,
                 num_future_frames: int = 10, frame_interval: Optional[int] = 1,
                 tokens: Optional[List[str]] = None) -> None:
        self.blobs = Path(root) / "sensor_blobs" / split
        self.sensor_config = sensor_config
        self.h = num_history_frames
        n = num_history_frames + num_future_frames
        self.scenes: Dict[str, List[Dict[str, Any]]] = {}
        wanted = None if tokens is None else set(tokens)
        for path in sorted((Path(root) / "navsim_logs" / split).glob("*.pkl")):
            with open(path, "rb") as f:
                frames = pickle.load(f)
            for i in range(0, len(frames) - n + 1, frame_interval or n):
                window = frames[i:i + n]
                token = window[self.h - 1]["token"]
                if len(window[self.h - 1]["roadblock_ids"]) and (wanted is None or token in wanted):
                    self.scenes[token] = window

    @property
    def tokens(self) -> List[str]:
        return list(self.scenes)

    def get_scene_from_token(self, token: str) -> Scene:
        """The scene's frames with global ego poses and annotations (no map, no sensors: not needed here)."""
        window = self.scenes[token]
        frames = []
        for f in window:
            pose = np.array([*np.asarray(f["ego2global_translation"], dtype=np.float64)[:2],
                             _yaw(f["ego2global_rotation"])])
            dyn = np.asarray(f["ego_dynamic_state"], dtype=np.float32)
            anns = f.get("anns")
            annotations = None if anns is None else Annotations(
                np.asarray(anns["gt_boxes"]), list(anns["gt_names"]), np.asarray(anns["gt_velocity_3d"]),
                list(anns["instance_tokens"]), list(anns["track_tokens"]))
            frames.append(Frame(f["token"], f["timestamp"], list(f["roadblock_ids"]), list(f["traffic_lights"]),
                                annotations, EgoStatus(pose, dyn[:2], dyn[2:], np.asarray(f["driving_command"]),
                                                       True)))
        meta = SceneMetadata(window[0]["log_name"], window[self.h - 1]["scene_token"], window[0]["map_location"],
                             token, self.h, len(window) - self.h)
        return Scene(meta, frames)

    def get_agent_input_from_token(self, token: str) -> AgentInput:
        from PIL import Image

        from datasources.pcd import read_pcd

        window = self.scenes[token][:self.h]
        poses = [np.array([*np.asarray(f["ego2global_translation"], dtype=np.float64)[:2],
                           _yaw(f["ego2global_rotation"])]) for f in window]
        statuses, cameras, lidars = [], [], []
        for j, f in enumerate(window):
            dyn = np.asarray(f["ego_dynamic_state"], dtype=np.float32)
            statuses.append(EgoStatus(_local(poses[-1], poses[j]), dyn[:2], dyn[2:],
                                      np.asarray(f["driving_command"])))
            cams = {}
            for name in CAMERAS:
                entry = f["cams"][name.upper()]
                cams[name] = Camera()
                if self.sensor_config.wants(name, j):
                    cams[name] = Camera(np.array(Image.open(self.blobs / entry["data_path"])),
                                        entry["sensor2lidar_rotation"], entry["sensor2lidar_translation"],
                                        entry["cam_intrinsic"], entry["distortion"], Path(entry["data_path"]))
            cameras.append(Cameras(**cams))
            lidar = Lidar()
            if self.sensor_config.wants("lidar_pc", j):
                if f["lidar_path"] is None:  # upstream joins the sensor root with it and fails
                    raise LidarPathMissing("frame %s has lidar_path None but the sensor config asks for LiDAR"
                                           % f["token"])
                lidar = Lidar(read_pcd((self.blobs / f["lidar_path"]).read_bytes()), Path(f["lidar_path"]))
            lidars.append(lidar)
        return AgentInput(statuses, cameras, lidars)
