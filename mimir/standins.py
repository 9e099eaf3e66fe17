"""Deterministic stand-ins: models for runtime tests, soak and benches (the services accept any object that
satisfies the model protocol), and the one synthetic sensor-frame factory that tests and benches share.

The world is a straight corridor along +x; the stand-in guidance puts the goal 4 s ahead at the current speed,
and the stand-in planner drives straight towards the injected goal (or straight ahead without one).
"""

from __future__ import annotations

import hashlib
from typing import Any

import numpy as np

from schemas.features import EGO_VX
from schemas.messages import SensorFrame
from schemas.presets import get_preset

CORRIDOR_HALF_WIDTH_M = 4.0


def standin_vocabulary() -> np.ndarray:
    xs, ys = np.meshgrid(np.arange(0.0, 120.0, 2.0), np.arange(-12.0, 12.5, 1.5))
    return np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float32)


VOCABULARY = standin_vocabulary()
VOCAB_ID = hashlib.sha256(VOCABULARY.tobytes()).hexdigest()[:16]


class StandinGuidance:
    vocab_id = VOCAB_ID

    def __init__(self) -> None:
        self.vocabulary = VOCABULARY
        self._dac = (np.abs(VOCABULARY[:, 1]) <= CORRIDOR_HALF_WIDTH_M).astype(np.float32)

    def infer(self, sample: dict[str, np.ndarray]) -> dict[str, Any]:
        speed = float(max(sample["ego_status"][EGO_VX], 1.0))
        goal = np.array([4.0 * speed, 0.5], dtype=np.float32)
        return {
            "raw_goal": goal,
            "mu": goal + np.array([0.5, -0.5], dtype=np.float32),
            "b": np.array([1.5, 0.5], dtype=np.float32),
            "dac_scores": self._dac,
            "mu_next": goal + np.array([speed * 0.5, 0.0], dtype=np.float32),
            "b_next": np.array([1.6, 0.6], dtype=np.float32),
            "timings": {"perception": 0.1, "scorer": 0.1, "uncertainty": 0.1},
        }


class StandinPlanner:
    vocab_id = VOCAB_ID

    def __init__(self) -> None:
        self.vocabulary = VOCABULARY

    def infer(self, sample: dict[str, np.ndarray], mu: np.ndarray | None, b: np.ndarray | None) -> dict[str, Any]:
        speed = float(max(sample["ego_status"][EGO_VX], 1.0))
        t = np.arange(1, 9, dtype=np.float32) * 0.5
        end = np.array([4.0 * speed, 0.0]) if mu is None else np.asarray(mu, dtype=np.float64)
        poses = np.zeros((8, 3), dtype=np.float32)
        poses[:, 0] = t / 4.0 * end[0]
        poses[:, 1] = t / 4.0 * end[1]
        poses[:, 2] = np.arctan2(end[1], end[0])
        return {
            "poses": poses,
            "candidate_scores": np.linspace(0, 1, 20, dtype=np.float32),
            "timings": {"perception": 0.1, "injection": 0.05, "diffusion": 0.2},
        }


def make_guidance() -> StandinGuidance:
    return StandinGuidance()


def make_planner() -> StandinPlanner:
    return StandinPlanner()


SPEED_MPS = 10.0


def random_sensors(preset: str, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """A random camera image and LiDAR BEV of the preset's sizes (for codec, transport and inference benches)."""
    spec = get_preset(preset).sensors
    camera = rng.integers(0, 255, (*spec.camera_hw, 3), dtype=np.uint8)
    lidar = rng.integers(0, 8, (1, *spec.bev_hw), dtype=np.uint8)
    return camera, lidar


def synthetic_frame(n: int, dt_s: float = 0.5, episode: int = 0, *, stamp_s: float | None = None,
                    camera: np.ndarray | None = None, lidar_bev: np.ndarray | None = None,
                    scenario: str = "corridor") -> SensorFrame:
    """Frame `n` of an ego driving along +x at SPEED_MPS (time n * dt_s unless `stamp_s`); tiny blank sensors
    unless `camera`/`lidar_bev` are given."""
    t = n * dt_s if stamp_s is None else stamp_s
    return SensorFrame(
        stamp_ns=int(round(t * 1e9)),
        frame_id=n,
        source="world",
        ego_pose=np.array([SPEED_MPS * t, 0.0, 0.0]),
        ego_velocity=np.array([SPEED_MPS, 0.0], dtype=np.float32),
        ego_acceleration=np.zeros(2, dtype=np.float32),
        command=1,
        camera=np.zeros((8, 32, 3), dtype=np.uint8) if camera is None else camera,
        lidar_bev=np.zeros((1, 8, 8), dtype=np.uint8) if lidar_bev is None else lidar_bev,
        scenario=scenario,
        episode=episode,
    )
