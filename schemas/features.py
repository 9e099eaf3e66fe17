"""The feature builders training and serving share: one `ego_status`, so the two cannot drift apart.

The dataset writer (from a logged ego row), the world service (into a SensorFrame) and the network input of a
live frame (`SensorFrame.to_sample`) all go through these functions.
"""

from __future__ import annotations

import numpy as np

from schemas.world_types import COMMANDS, EGO_FIELDS, EGO_STATUS_DIM

_SPEED, _ACCEL, _YAW_RATE = (EGO_FIELDS.index(n) for n in ("speed", "accel", "yaw_rate"))
EGO_VX = 4  # ego_status index of the ego-frame longitudinal speed (the velocity follows the command one-hot)


def ego_motion(ego_row: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Ego-frame velocity (speed, 0) and acceleration (longitudinal accel, centripetal speed * yaw_rate), float32,
    from an EGO_FIELDS row. Uses only the current state, so the live world builds the same values."""
    row = np.asarray(ego_row, dtype=np.float64)
    velocity = np.array([row[_SPEED], 0.0], dtype=np.float32)
    acceleration = np.array([row[_ACCEL], row[_SPEED] * row[_YAW_RATE]], dtype=np.float32)
    return velocity, acceleration


def ego_status(command: int, velocity: np.ndarray, acceleration: np.ndarray) -> np.ndarray:
    """(8,) float32 network input: command one-hot (COMMANDS), velocity (vx, vy), acceleration (ax, ay)."""
    if not 0 <= int(command) < len(COMMANDS):
        raise ValueError(f"command must index COMMANDS {COMMANDS}, got {command!r}")
    out = np.zeros(EGO_STATUS_DIM, dtype=np.float32)
    out[int(command)] = 1.0
    out[EGO_VX:EGO_VX + 2] = velocity
    out[6:8] = acceleration
    return out


def ego_status_of(ego_row: np.ndarray, command: int) -> np.ndarray:
    """`ego_status` of a logged EGO_FIELDS row (what the dataset stores for a sample)."""
    return ego_status(command, *ego_motion(ego_row))
