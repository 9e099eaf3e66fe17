"""SE(2) helpers: known values, round trips, broadcasting, and one-line errors on bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from schemas.geometry import (
    ego_to_world,
    relative_pose,
    rotate_vectors,
    se2_apply_inverse_xy,
    se2_apply_xy,
    world_to_ego,
    wrap_angle,
)

coord = st.floats(-1e3, 1e3, allow_nan=False)
angle = st.floats(-20.0, 20.0, allow_nan=False)
pose_st = st.tuples(coord, coord, angle).map(np.array)


def points_st(width: int) -> st.SearchStrategy[np.ndarray]:
    return st.integers(1, 6).flatmap(lambda n: arrays(np.float64, (n, width), elements=coord))


def angle_close(a: np.ndarray, b: np.ndarray) -> bool:
    return bool(np.all(np.abs(wrap_angle(np.asarray(a) - np.asarray(b))) < 1e-9))


def test_known_values_point_and_pose() -> None:
    ego = np.array([1.0, 2.0, math.pi / 2])  # facing +y in the world
    np.testing.assert_allclose(ego_to_world(np.array([1.0, 0.0]), ego), [1.0, 3.0], atol=1e-12)
    np.testing.assert_allclose(ego_to_world(np.array([0.0, 1.0]), ego), [0.0, 2.0], atol=1e-12)  # left = -x
    out = ego_to_world(np.array([1.0, 0.0, math.pi]), ego)
    np.testing.assert_allclose(out[:2], [1.0, 3.0], atol=1e-12)
    assert angle_close(out[2], -math.pi / 2)
    np.testing.assert_allclose(world_to_ego(np.array([1.0, 3.0]), ego), [1.0, 0.0], atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(points=points_st(2), ego=pose_st)
def test_points_round_trip(points: np.ndarray, ego: np.ndarray) -> None:
    back = world_to_ego(ego_to_world(points, ego), ego)
    np.testing.assert_allclose(back, points, atol=1e-8)
    assert ego_to_world(points, ego).dtype == np.float64


@settings(max_examples=100, deadline=None)
@given(poses=points_st(3), ego=pose_st)
def test_poses_round_trip_and_wrap(poses: np.ndarray, ego: np.ndarray) -> None:
    world = ego_to_world(poses, ego)
    assert np.all((world[:, 2] >= -math.pi) & (world[:, 2] < math.pi))
    back = world_to_ego(world, ego)
    np.testing.assert_allclose(back[:, :2], poses[:, :2], atol=1e-8)
    assert angle_close(back[:, 2], poses[:, 2])


@settings(max_examples=100, deadline=None)
@given(a=pose_st, b=pose_st)
def test_relative_pose_composes_back(a: np.ndarray, b: np.ndarray) -> None:
    rel = relative_pose(a, b)
    np.testing.assert_allclose(ego_to_world(rel, a)[:2], b[:2], atol=1e-8)
    assert angle_close(ego_to_world(rel, a)[2], b[2])
    np.testing.assert_allclose(relative_pose(a, a), [0.0, 0.0, 0.0], atol=1e-9)


@settings(max_examples=100, deadline=None)
@given(x=coord, y=coord, ego=pose_st)
def test_scalar_helpers_match_vectorised(x: float, y: float, ego: np.ndarray) -> None:
    c, s = math.cos(ego[2]), math.sin(ego[2])
    np.testing.assert_allclose(se2_apply_xy(x, y, ego[0], ego[1], c, s), ego_to_world([x, y], ego), atol=1e-9)
    np.testing.assert_allclose(se2_apply_inverse_xy(x, y, ego[0], ego[1], c, s), world_to_ego([x, y], ego), atol=1e-9)


@given(a=st.floats(-1e4, 1e4, allow_nan=False))
def test_wrap_angle_range_and_equivalence(a: float) -> None:
    w = wrap_angle(a)
    assert isinstance(w, float)
    assert -math.pi <= w < math.pi
    assert abs(math.sin(w) - math.sin(a)) < 1e-6 and abs(math.cos(w) - math.cos(a)) < 1e-6


def test_wrap_angle_array_and_boundary() -> None:
    out = wrap_angle(np.array([math.pi, -math.pi, 3 * math.pi, 0.0]))
    assert isinstance(out, np.ndarray)
    np.testing.assert_allclose(out, [-math.pi, -math.pi, -math.pi, 0.0], atol=1e-12)


def test_per_row_frames_and_broadcast() -> None:
    frames = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, math.pi / 2], [0.0, 5.0, math.pi]])
    one_point = np.array([1.0, 0.0])
    out = ego_to_world(one_point, frames)
    np.testing.assert_allclose(out, [[1.0, 0.0], [10.0, 1.0], [-1.0, 5.0]], atol=1e-12)
    rows = ego_to_world(np.array([[1.0, 0.0], [1.0, 0.0], [1.0, 0.0]]), frames)
    np.testing.assert_allclose(rows, out, atol=1e-12)
    np.testing.assert_allclose(relative_pose(frames, frames), np.zeros((3, 3)), atol=1e-12)


def test_rotate_vectors_has_no_translation() -> None:
    np.testing.assert_allclose(rotate_vectors([2.0, 0.0], math.pi / 2), [0.0, 2.0], atol=1e-12)
    np.testing.assert_allclose(rotate_vectors([[1.0, 1.0]], math.pi), [[-1.0, -1.0]], atol=1e-12)


@pytest.mark.parametrize(
    ("values", "frame", "match"),
    [
        (np.zeros(4), np.zeros(3), "shape"),
        (np.zeros((2, 2, 2)), np.zeros(3), "shape"),
        (np.zeros(2), np.zeros(2), "ego_pose"),
        (np.zeros((3, 2)), np.zeros((2, 3)), "rows"),
        (np.array([np.nan, 0.0]), np.zeros(3), "non-finite"),
        (np.zeros(2), np.array([0.0, np.inf, 0.0]), "non-finite"),
    ],
)
def test_bad_input_raises_value_error(values: np.ndarray, frame: np.ndarray, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        ego_to_world(values, frame)
    with pytest.raises(ValueError, match=match):
        world_to_ego(values, frame)


def test_relative_pose_needs_poses() -> None:
    with pytest.raises(ValueError, match="pose_to"):
        relative_pose(np.zeros(3), np.zeros(2))
