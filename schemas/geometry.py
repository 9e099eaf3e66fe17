"""SE(2) frame helpers in the NAVSIM convention (x forward, y left, heading counter-clockwise; m, rad).

Vectorised numpy, float64 throughout. Every function accepts points `(2,)`/`(N, 2)` or poses
`(3,)`/`(N, 3)` (a pose carries a heading, which is rotated too and wrapped to [-pi, pi)); frame poses
may be `(3,)` (one frame for all rows) or `(N, 3)` (one frame per row). Bad shapes or non-finite values
raise ValueError with a reason, so a bad message fails at the boundary and not deep inside a model.

`relative_to_absolute` / `absolute_to_relative` are the unchecked forms (any leading dimensions, NaN rows
pass through) for hot paths such as the scorer; `ego_to_world` / `world_to_ego` validate first. This is the
one place the project writes these transforms. The scalar functions at the end (`se2_apply_xy`,
`se2_apply_inverse_xy`) are the same maths on Python floats for hot paths such as the goal cache, where
numpy's per-call overhead on 2-vectors dominates.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

TWO_PI = 2.0 * math.pi


def wrap_angle(angle: ArrayLike) -> np.ndarray | float:
    """Wrap angles to [-pi, pi); a scalar in gives a float out, an array gives an array (float64)."""
    a = np.asarray(angle, dtype=np.float64)
    wrapped = np.mod(a + math.pi, TWO_PI) - math.pi
    if wrapped.ndim == 0:
        return float(wrapped)
    return wrapped


def _as_points_or_poses(values: ArrayLike, name: str) -> np.ndarray:
    """Validate a (2,), (N,2), (3,) or (N,3) array and return it as float64."""
    arr = np.asarray(values, dtype=np.float64)
    if arr.ndim not in (1, 2) or arr.shape[-1] not in (2, 3):
        raise ValueError(f"{name} must have shape (2,), (N,2), (3,) or (N,3); got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains non-finite values")
    return arr


def _as_frame_poses(poses: ArrayLike, name: str, rows: int | None) -> np.ndarray:
    """Validate frame poses (3,) or (N,3); with N rows it must match the data's row count."""
    arr = np.asarray(poses, dtype=np.float64)
    if arr.ndim not in (1, 2) or arr.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (3,) or (N,3) (x, y, heading); got {arr.shape}")
    if arr.ndim == 2 and rows is not None and arr.shape[0] != rows:
        raise ValueError(f"{name} has {arr.shape[0]} rows but the data has {rows}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains non-finite values")
    return arr


def _rows(arr: np.ndarray) -> int | None:
    return arr.shape[0] if arr.ndim == 2 else None


def relative_to_absolute(origin: ArrayLike, rel: ArrayLike) -> np.ndarray:
    """Unchecked SE(2) composition: points/poses (..., 2|3) in the frame of `origin` (..., 3) -> world.

    The hot-path form (no validation; NaN rows pass through, as the scorer's absent agents need). Leading
    dimensions broadcast, so one frame serves every row or each row has its own."""
    o = np.asarray(origin, dtype=np.float64)
    r = np.asarray(rel, dtype=np.float64)
    c, s = np.cos(o[..., 2]), np.sin(o[..., 2])
    x = o[..., 0] + c * r[..., 0] - s * r[..., 1]
    y = o[..., 1] + s * r[..., 0] + c * r[..., 1]
    if r.shape[-1] == 3:
        return np.stack(np.broadcast_arrays(x, y, wrap_angle(o[..., 2] + r[..., 2])), axis=-1)
    return np.stack(np.broadcast_arrays(x, y), axis=-1)


def absolute_to_relative(origin: ArrayLike, poses: ArrayLike) -> np.ndarray:
    """Unchecked inverse of `relative_to_absolute`: world points/poses (..., 2|3) -> the frame of `origin`."""
    o = np.asarray(origin, dtype=np.float64)
    p = np.asarray(poses, dtype=np.float64)
    c, s = np.cos(o[..., 2]), np.sin(o[..., 2])
    dx, dy = p[..., 0] - o[..., 0], p[..., 1] - o[..., 1]
    x = c * dx + s * dy
    y = -s * dx + c * dy
    if p.shape[-1] == 3:
        return np.stack(np.broadcast_arrays(x, y, wrap_angle(p[..., 2] - o[..., 2])), axis=-1)
    return np.stack(np.broadcast_arrays(x, y), axis=-1)


def ego_to_world(points_or_poses: ArrayLike, ego_pose: ArrayLike) -> np.ndarray:
    """Express points/poses given in the ego frame of `ego_pose` in the world frame (validated)."""
    values = _as_points_or_poses(points_or_poses, "points_or_poses")
    frame = _as_frame_poses(ego_pose, "ego_pose", _rows(values))
    return relative_to_absolute(frame, values)


def world_to_ego(points_or_poses: ArrayLike, ego_pose: ArrayLike) -> np.ndarray:
    """Express world-frame points/poses in the ego frame of `ego_pose` (inverse of `ego_to_world`, validated)."""
    values = _as_points_or_poses(points_or_poses, "points_or_poses")
    frame = _as_frame_poses(ego_pose, "ego_pose", _rows(values))
    return absolute_to_relative(frame, values)


def relative_pose(pose_from: ArrayLike, pose_to: ArrayLike) -> np.ndarray:
    """`pose_to` expressed in the frame of `pose_from` (both world poses, (3,) or (N,3))."""
    to = np.asarray(pose_to, dtype=np.float64)
    if to.ndim not in (1, 2) or to.shape[-1] != 3:
        raise ValueError(f"pose_to must have shape (3,) or (N,3); got {to.shape}")
    return world_to_ego(to, pose_from)


def rotate_vectors(vectors: ArrayLike, heading: float) -> np.ndarray:
    """Rotate free vectors (velocities, displacements; (2,) or (N,2)) by `heading`, no translation."""
    vec = np.asarray(vectors, dtype=np.float64)
    if vec.ndim not in (1, 2) or vec.shape[-1] != 2:
        raise ValueError(f"vectors must have shape (2,) or (N,2); got {vec.shape}")
    if not (np.all(np.isfinite(vec)) and math.isfinite(heading)):
        raise ValueError("vectors/heading contain non-finite values")
    c, s = math.cos(heading), math.sin(heading)
    out = np.empty_like(vec)
    out[..., 0] = c * vec[..., 0] - s * vec[..., 1]
    out[..., 1] = s * vec[..., 0] + c * vec[..., 1]
    return out


def se2_apply_xy(x: float, y: float, pose_x: float, pose_y: float, cos_h: float, sin_h: float) -> tuple[float, float]:
    """Scalar ego -> world for one point, with the frame's cos/sin precomputed (hot-path helper)."""
    return cos_h * x - sin_h * y + pose_x, sin_h * x + cos_h * y + pose_y


def se2_apply_inverse_xy(
    x: float, y: float, pose_x: float, pose_y: float, cos_h: float, sin_h: float
) -> tuple[float, float]:
    """Scalar world -> ego for one point, with the frame's cos/sin precomputed (hot-path helper)."""
    dx, dy = x - pose_x, y - pose_y
    return cos_h * dx + sin_h * dy, -sin_h * dx + cos_h * dy
