"""The world's table layouts that messages, samples and networks share (so none of them imports `world/`).

Everything is in the NAVSIM world frame (x, y, heading counter-clockwise; metres, radians); `world/sim.py`
converts highway-env's y-down frame once. The road and episode-log types live here too, because
the scorer reads them and must not import the world's simulator.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import shapely
from shapely.geometry.base import BaseGeometry

# Columns of an ego state row (EpisodeLog.ego at 10 Hz, Truth.ego_state).
EGO_FIELDS = ("x", "y", "heading", "speed", "accel", "yaw_rate", "steer")
# Columns of an agent row (EpisodeLog.agents, Truth.agents); rows of absent agents are NaN.
AGENT_FIELDS = ("x", "y", "heading", "speed", "length", "width")
# Driving command (from the route ahead), as in NAVSIM; SensorFrame.command indexes it.
COMMANDS = ("left", "straight", "right", "unknown")
EGO_LENGTH_M = 5.0
EGO_WIDTH_M = 2.0
MAX_AGENTS = 20  # agent-head slots per sample (nearest first, inside the BEV range)
EGO_STATUS_DIM = 8  # command one-hot (4), velocity (2), acceleration (2): schemas.features.ego_status



@dataclass
class Lane:
    """One directed lane: a centreline sampled at most 1 m apart, in its driving direction."""

    lane_id: str  # highway-env lane index "from:to:i"
    centerline: np.ndarray  # (N, 2) float64
    width_m: float
    successors: list[str] = field(default_factory=list)
    speed_limit_mps: float = 30.0


@dataclass
class RoadGeometry:
    """Static road of one episode: lanes, drivable area (lane strips plus junction fillers), markings."""

    lanes: list[Lane]
    drivable: BaseGeometry  # shapely (Multi)Polygon
    boundaries: list[np.ndarray]  # (N, 2) polylines: road edges and lane separators

    def __post_init__(self) -> None:
        shapely.prepare(self.drivable)

    def in_drivable(self, xy: np.ndarray) -> np.ndarray:
        """Vectorised point test: (N, 2) -> (N,) bool."""
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        return shapely.contains_xy(self.drivable, xy[:, 0], xy[:, 1])


@dataclass
class EpisodeLog:
    """A 10 Hz log of one episode: the ego (driven by the expert) and every other vehicle."""

    scenario: str
    seed: int
    split: str
    geometry: RoadGeometry
    route_lanes: list[str]
    route_centerline: np.ndarray  # (M, 2) the ego's route, driving direction
    ego: np.ndarray  # (T, len(EGO_FIELDS)) float64
    commands: np.ndarray  # (T,) int8, index into COMMANDS
    agents: np.ndarray  # (T, N, len(AGENT_FIELDS)) float64, NaN where absent
    agent_ids: np.ndarray  # (N,) int64
    dt_s: float = 0.1
    ego_length_m: float = EGO_LENGTH_M
    ego_width_m: float = EGO_WIDTH_M
    meta: dict[str, object] = field(default_factory=dict)

    @property
    def n_steps(self) -> int:
        return int(self.ego.shape[0])


def sample_fields(camera_hw: tuple[int, int], bev_hw: tuple[int, int]) -> dict[str, tuple[str, tuple[int, ...]]]:
    """The arrays of one 2 Hz training sample: name -> (dtype, shape). Everything in the current ego frame.

    camera: forward pseudo-camera image; lidar_bev: ray-hit histogram on the BEV grid (clipped counts);
    bev_semantic: class index per BEV cell (schemas.presets.BEV_CLASSES); ego_status: command one-hot (4),
    velocity (vx, vy) and acceleration (ax, ay); ego_history: the last 4 poses (oldest first, current last);
    trajectory: the 8 future poses 0.5 s apart; agents: (x, y, heading, length, width) with agents_mask.
    """
    h, w = camera_hw
    bh, bw = bev_hw
    return {
        "camera": ("uint8", (h, w, 3)),
        "lidar_bev": ("uint8", (1, bh, bw)),
        "bev_semantic": ("uint8", (bh, bw)),
        "ego_status": ("float32", (EGO_STATUS_DIM,)),
        "ego_history": ("float32", (4, 3)),
        "trajectory": ("float32", (8, 3)),
        "agents": ("float32", (MAX_AGENTS, 5)),
        "agents_mask": ("bool", (MAX_AGENTS,)),
        # where the sample comes from: episode index in the shard's manifest and the 10 Hz log step
        "episode": ("int32", ()),
        "step": ("int32", ()),
    }
