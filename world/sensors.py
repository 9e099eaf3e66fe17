"""Ego-centred, heading-up sensors drawn from the road geometry: BEV semantics, pseudo camera, 2D LiDAR, boxes.

Frames. Inputs are in the NAVSIM world frame (x, y, heading CCW); every output is in the current ego frame
(x forward, y left). The ego pose is the sensor origin (camera and LiDAR sit at the ego centre).

BEV grid convention (the networks sample the BEV at goal points, so this is exact and tested):
    an (H, W) image with the ego's forward direction up. Row index runs along -x, column index along -y:
    row 0 is the far front (x = bev_x_range[1]), column 0 is the far left (y = bev_y_range[1]).
    The centre of pixel (r, c) is   x = x_max - (r + 0.5) * res_x,   y = y_max - (c + 0.5) * res_y.
    `bev_pixel_of` returns continuous (row, col) whose integer values are pixel centres (the cv2 and
    `grid_sample(align_corners=False)` convention); `bev_index_of` gives the integer cell and an in-range mask;
    `ego_xy_of_pixel` is the exact inverse of `bev_pixel_of`.

How. The static road (drivable area and painted markings) is rasterised once per episode in the world frame at
a fixed resolution and warped per frame (cv2.warpAffine for the BEV, cv2.warpPerspective for the camera)
from a crop around the ego, so no polygon is re-rasterised per frame. Thin lines (centrelines, boundaries)
are drawn per frame as 1-pixel polylines from a segment index culled by distance, so they never alias away at
coarse BEV resolutions. The LiDAR casts rays against vehicle box edges and the road edges (the boundary of
the drivable area; painted lane separators are not obstacles) in one vectorised numpy pass.
Everything is deterministic: numpy and cv2 only, no randomness.
"""

from __future__ import annotations

import math
import weakref
from collections import OrderedDict
from dataclasses import dataclass

import cv2
import numpy as np
import shapely

from schemas.geometry import absolute_to_relative, wrap_angle
from schemas.presets import BEV_CLASSES, SensorSpec
from schemas.world_types import AGENT_FIELDS, MAX_AGENTS, Lane, RoadGeometry

BG, DRIVABLE, CENTRELINE, BOUNDARY, VEHICLE = (BEV_CLASSES.index(n) for n in BEV_CLASSES)

WORLD_RES_M = 0.25  # static world raster resolution (metres per pixel), coarsened for very large maps
MAX_WORLD_PIXELS = 32_000_000  # cap on the static raster (one byte per pixel); coarser beyond it
SEGMENT_MAX_LEN_M = 10.0  # segments are split to at most this length so distance culling stays tight
SIMPLIFY_TOL_M = 0.05  # polylines are simplified before indexing (straight roads become few segments)

CAMERA_PITCH_DEG = 5.0  # downward tilt so the ground fills most of the picture
CAMERA_FAR_M = 150.0  # ground beyond this distance is drawn as haze
CAMERA_NEAR_M = 0.3  # vehicle corners closer than this (along the optical axis) are not projected
VEHICLE_HEIGHT_M = 1.5
LINE_SHIFT = 4  # cv2 sub-pixel bits for polygon and line drawing

# static raster values: 0 off-road, 1 drivable, 2 painted marking (on the road: the boundary polylines)
GROUND_OFFROAD, GROUND_DRIVABLE, GROUND_MARKING = 0, 1, 2
_GROUND_RGB = np.array([[70, 110, 55], [95, 95, 100], [225, 225, 225]], dtype=np.uint8)  # camera palette
_GROUND_TO_BEV = np.array([BG, DRIVABLE, DRIVABLE], dtype=np.uint8)
_GROUND_LUT = np.zeros((256, 1, 3), dtype=np.uint8)
_GROUND_LUT[: len(_GROUND_RGB), 0] = _GROUND_RGB
SKY_RGB = (140, 185, 235)
HAZE_RGB = (170, 180, 190)
VEHICLE_RGB = (200, 45, 40)
VEHICLE_EDGE_RGB = (90, 20, 15)

_N_AGENT_FIELDS = len(AGENT_FIELDS)


# ----------------------------------------------------------------------------------------------- BEV pixels
def bev_pixel_of(xy_ego: np.ndarray, spec: SensorSpec) -> np.ndarray:
    """Ego-frame (..., 2) points -> continuous BEV (row, col); integer values are pixel centres."""
    xy = np.asarray(xy_ego, dtype=np.float64)
    if xy.shape[-1] != 2:
        raise ValueError(f"xy_ego must have a last axis of size 2, got shape {xy.shape}")
    res_x, res_y = spec.bev_resolution_m
    row = (spec.bev_x_range[1] - xy[..., 0]) / res_x - 0.5
    col = (spec.bev_y_range[1] - xy[..., 1]) / res_y - 0.5
    return np.stack([row, col], axis=-1)


def ego_xy_of_pixel(rc: np.ndarray, spec: SensorSpec) -> np.ndarray:
    """Continuous BEV (..., 2) (row, col) -> ego-frame (x, y); the exact inverse of `bev_pixel_of`."""
    rc = np.asarray(rc, dtype=np.float64)
    if rc.shape[-1] != 2:
        raise ValueError(f"rc must have a last axis of size 2, got shape {rc.shape}")
    res_x, res_y = spec.bev_resolution_m
    x = spec.bev_x_range[1] - (rc[..., 0] + 0.5) * res_x
    y = spec.bev_y_range[1] - (rc[..., 1] + 0.5) * res_y
    return np.stack([x, y], axis=-1)


def bev_index_of(xy_ego: np.ndarray, spec: SensorSpec) -> tuple[np.ndarray, np.ndarray]:
    """Ego-frame (N, 2) points -> integer (N, 2) (row, col) cells and an (N,) mask of points inside the grid."""
    rc = np.floor(bev_pixel_of(xy_ego, spec) + 0.5).astype(np.int64)
    h, w = spec.bev_hw
    inside = (rc[..., 0] >= 0) & (rc[..., 0] < h) & (rc[..., 1] >= 0) & (rc[..., 1] < w)
    return rc, inside


def _bev_from_ego_matrix(spec: SensorSpec) -> np.ndarray:
    """3x3 affine: ego (x, y, 1) -> BEV cv2 (u=col, v=row, 1) with pixel centres at integers."""
    res_x, res_y = spec.bev_resolution_m
    return np.array(
        [
            [0.0, -1.0 / res_y, spec.bev_y_range[1] / res_y - 0.5],
            [-1.0 / res_x, 0.0, spec.bev_x_range[1] / res_x - 0.5],
            [0.0, 0.0, 1.0],
        ]
    )


# ------------------------------------------------------------------------------------------------ frames
def _check_pose(ego_pose: np.ndarray) -> np.ndarray:
    pose = np.asarray(ego_pose, dtype=np.float64).reshape(-1)
    if pose.shape != (3,) or not np.all(np.isfinite(pose)):
        raise ValueError(f"ego_pose must be 3 finite numbers (x, y, heading), got {np.asarray(ego_pose)!r}")
    return pose


def _check_agents(agents: np.ndarray) -> np.ndarray:
    arr = np.asarray(agents, dtype=np.float64)
    if arr.size == 0:
        return np.zeros((0, _N_AGENT_FIELDS))
    if arr.ndim != 2 or arr.shape[1] != _N_AGENT_FIELDS:
        raise ValueError(f"agents must be (N, {_N_AGENT_FIELDS}) with columns {AGENT_FIELDS}, got {arr.shape}")
    cols = [AGENT_FIELDS.index(n) for n in ("x", "y", "heading", "length", "width")]
    present = np.all(np.isfinite(arr[:, cols]), axis=1)
    return arr[present]


def _ego_from_world_matrix(pose: np.ndarray) -> np.ndarray:
    """3x3 affine: world (x, y, 1) -> ego (x, y, 1)."""
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return np.array([[c, s, -(c * pose[0] + s * pose[1])], [-s, c, s * pose[0] - c * pose[1]], [0.0, 0.0, 1.0]])


def _box_corners(ego_boxes: np.ndarray) -> np.ndarray:
    """(N, >=5) ego-frame boxes (x, y, heading, length, width) -> (N, 4, 2) corners, counter-clockwise."""
    x, y, h, length, width = (ego_boxes[:, i] for i in range(5))
    c, s = np.cos(h), np.sin(h)
    hl, hw = length / 2.0, width / 2.0
    local = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])  # (4, 2) in (l, w) units
    lx = local[None, :, 0] * hl[:, None]
    ly = local[None, :, 1] * hw[:, None]
    cx = x[:, None] + c[:, None] * lx - s[:, None] * ly
    cy = y[:, None] + s[:, None] * lx + c[:, None] * ly
    return np.stack([cx, cy], axis=-1)


def agents_in_ego_frame(agents: np.ndarray, ego_pose: np.ndarray) -> np.ndarray:
    """Present agents (world rows of AGENT_FIELDS) -> (N, 5) ego-frame (x, y, heading, length, width)."""
    pose = _check_pose(ego_pose)
    arr = _check_agents(agents)
    ix, iy, ih, il, iw = (AGENT_FIELDS.index(n) for n in ("x", "y", "heading", "length", "width"))
    out = np.empty((arr.shape[0], 5))
    out[:, :2] = absolute_to_relative(pose, arr[:, [ix, iy]])
    out[:, 2] = wrap_angle(arr[:, ih] - pose[2])
    out[:, 3] = arr[:, il]
    out[:, 4] = arr[:, iw]
    return out


def nearest_agent_rows(agents: np.ndarray, ego_pose: np.ndarray, spec: SensorSpec) -> np.ndarray:
    """Indices into `agents` of the (at most MAX_AGENTS) present agents whose centre lies inside the BEV range,
    nearest to the ego first; ties in distance keep the input order, so the result is deterministic."""
    pose = _check_pose(ego_pose)
    arr = np.asarray(agents, dtype=np.float64)
    if arr.size == 0:
        return np.zeros(0, dtype=np.int64)
    _check_agents(arr)
    cols = [AGENT_FIELDS.index(n) for n in ("x", "y", "heading", "length", "width")]
    rows = np.flatnonzero(np.all(np.isfinite(arr[:, cols]), axis=1))
    xy = absolute_to_relative(pose, arr[rows][:, cols[:2]])
    inside = (
        (xy[:, 0] >= spec.bev_x_range[0])
        & (xy[:, 0] < spec.bev_x_range[1])
        & (xy[:, 1] >= spec.bev_y_range[0])
        & (xy[:, 1] < spec.bev_y_range[1])
    )
    rows, xy = rows[inside], xy[inside]
    order = np.argsort(np.hypot(xy[:, 0], xy[:, 1]), kind="stable")[:MAX_AGENTS]
    return rows[order]


def agent_boxes(agents: np.ndarray, ego_pose: np.ndarray, spec: SensorSpec) -> tuple[np.ndarray, np.ndarray]:
    """Agent-head target: (MAX_AGENTS, 5) float32 ego-frame boxes, nearest first, centres inside the BEV range.

    Columns (x, y, heading, length, width); unused rows are zero and False in the (MAX_AGENTS,) mask.
    Row k is agent `nearest_agent_rows(...)[k]`.
    """
    rows = nearest_agent_rows(agents, ego_pose, spec)
    out = np.zeros((MAX_AGENTS, 5), dtype=np.float32)
    mask = np.zeros((MAX_AGENTS,), dtype=bool)
    if rows.size:
        out[: rows.size] = agents_in_ego_frame(np.asarray(agents, dtype=np.float64)[rows], ego_pose)
        mask[: rows.size] = True
    return out, mask


# --------------------------------------------------------------------------------------- static geometry
class _SegmentIndex:
    """All segments of a set of polylines (simplified, split to <= SEGMENT_MAX_LEN_M), culled by distance."""

    def __init__(self, polylines: list[np.ndarray]) -> None:
        lines = []
        for line in polylines:
            pts = np.asarray(line, dtype=np.float64).reshape(-1, 2)
            pts = pts[np.all(np.isfinite(pts), axis=1)]
            if pts.shape[0] >= 2:
                lines.append(shapely.LineString(pts))
        simplified = shapely.simplify(np.array(lines, dtype=object), SIMPLIFY_TOL_M) if lines else []
        starts, ends = [np.zeros((0, 2))], [np.zeros((0, 2))]
        for geom in simplified:
            pts = shapely.get_coordinates(geom)
            starts.append(pts[:-1])
            ends.append(pts[1:])
        p, q = np.concatenate(starts), np.concatenate(ends)
        n = np.maximum(1, np.ceil(np.hypot(*(q - p).T) / SEGMENT_MAX_LEN_M)).astype(np.int64)
        idx = np.repeat(np.arange(p.shape[0]), n)
        k = np.arange(idx.size) - np.repeat(np.cumsum(n) - n, n)
        frac0, frac1 = (k / n[idx])[:, None], ((k + 1) / n[idx])[:, None]
        d = (q - p)[idx]
        self.p = p[idx] + frac0 * d
        self.q = p[idx] + frac1 * d
        self.mid = (self.p + self.q) / 2.0
        self.half_len = np.hypot(*(self.q - self.p).T) / 2.0

    def near(self, xy: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
        """Segments that may come within `radius` of xy: (S, 2) starts and ends in the world frame."""
        if not len(self.p):
            return self.p, self.q
        d = np.hypot(self.mid[:, 0] - xy[0], self.mid[:, 1] - xy[1])
        keep = d <= radius + self.half_len
        return self.p[keep], self.q[keep]


def _geometry_rings(geom: shapely.Geometry, min_hole_area_m2: float = 1.0) -> list[np.ndarray]:
    """Exterior and interior rings of a (Multi)Polygon as (N, 2) arrays; sliver holes (seams between lane
    strips smaller than `min_hole_area_m2`) are dropped because they are not road edges."""
    rings: list[np.ndarray] = []
    for poly in getattr(geom, "geoms", [geom]):
        if poly.is_empty or poly.geom_type != "Polygon":
            continue
        rings.append(np.asarray(poly.exterior.coords))
        rings.extend(np.asarray(r.coords) for r in poly.interiors if shapely.Polygon(r).area >= min_hole_area_m2)
    return rings


@dataclass
class _WorldRaster:
    """The static road raster in the world frame (GROUND_* values), north-up, one byte per pixel."""

    ground: np.ndarray  # (Hw, Ww) uint8
    x0: float  # world x of the left edge
    y1: float  # world y of the top edge
    res: float

    def raster_from_world(self) -> np.ndarray:
        """3x3 affine: world (x, y, 1) -> raster cv2 (u, v, 1), pixel centres at integers."""
        r = self.res
        return np.array([[1.0 / r, 0.0, -self.x0 / r - 0.5], [0.0, -1.0 / r, self.y1 / r - 0.5], [0, 0, 1.0]])

    def crop_for(self, world_pts: np.ndarray, pad: int = 3) -> tuple[int, int, int, int] | None:
        """Raster (r0, r1, c0, c1) window covering world points (N, 2), or None when it misses the raster."""
        m = self.raster_from_world()
        u = m[0, 0] * world_pts[:, 0] + m[0, 2]
        v = m[1, 1] * world_pts[:, 1] + m[1, 2]
        h, w = self.ground.shape
        c0 = max(0, int(math.floor(u.min())) - pad)
        c1 = min(w, int(math.ceil(u.max())) + pad + 1)
        r0 = max(0, int(math.floor(v.min())) - pad)
        r1 = min(h, int(math.ceil(v.max())) + pad + 1)
        if c0 >= c1 or r0 >= r1:
            return None
        return r0, r1, c0, c1


def _build_world_raster(geometry: RoadGeometry, res: float) -> _WorldRaster:
    """Rasterise the drivable area (fillPoly; holes by even-odd) and then the painted markings, once."""
    minx, miny, maxx, maxy = geometry.drivable.bounds if not geometry.drivable.is_empty else (0, 0, 1, 1)
    margin = 4.0
    minx, miny, maxx, maxy = minx - margin, miny - margin, maxx + margin, maxy + margin
    while math.ceil((maxx - minx) / res) * math.ceil((maxy - miny) / res) > MAX_WORLD_PIXELS:
        res *= 2.0
    w = max(1, math.ceil((maxx - minx) / res))
    h = max(1, math.ceil((maxy - miny) / res))
    raster = _WorldRaster(np.zeros((h, w), np.uint8), minx, maxy, res)
    m = raster.raster_from_world()
    scale = float(1 << LINE_SHIFT)

    def to_px(pts: np.ndarray) -> np.ndarray:
        pts = np.asarray(pts, dtype=np.float64).reshape(-1, 2)
        uv = pts @ m[:2, :2].T + m[:2, 2]
        return np.round(uv * scale).astype(np.int32)

    rings = [to_px(r) for r in _geometry_rings(geometry.drivable)]
    if rings:
        cv2.fillPoly(raster.ground, rings, GROUND_DRIVABLE, lineType=cv2.LINE_8, shift=LINE_SHIFT)
    lines = [to_px(b) for b in geometry.boundaries if len(b) >= 2]
    if lines:
        thickness = max(1, round(0.3 / res))
        cv2.polylines(
            raster.ground, lines, False, GROUND_MARKING, thickness=thickness, lineType=cv2.LINE_8, shift=LINE_SHIFT
        )
    return raster


# --------------------------------------------------------------------------------------------- renderer
class SensorRenderer:
    """All sensors for one episode's road and one SensorSpec; holds the static raster and segment indices."""

    def __init__(self, geometry: RoadGeometry, spec: SensorSpec, world_res_m: float = WORLD_RES_M) -> None:
        if world_res_m <= 0:
            raise ValueError(f"world_res_m must be > 0, got {world_res_m}")
        self.spec = spec
        self.geometry = geometry
        self.world = _build_world_raster(geometry, world_res_m)
        self.centrelines = _SegmentIndex([lane.centerline for lane in geometry.lanes])
        self.boundaries = _SegmentIndex(list(geometry.boundaries))
        self.road_edges = _SegmentIndex(_geometry_rings(geometry.drivable))
        corners = np.array(
            [[x, y] for x in spec.bev_x_range for y in spec.bev_y_range], dtype=np.float64
        )  # ego-frame BEV corners
        self._bev_corners = corners
        self._bev_radius = float(np.hypot(corners[:, 0], corners[:, 1]).max())
        self._bev_m = _bev_from_ego_matrix(spec)
        self._camera = _CameraModel(spec)

    # ---- BEV semantic
    def bev_semantic(self, ego_pose: np.ndarray, agents: np.ndarray) -> np.ndarray:
        """(H, W) uint8 class ids (BEV_CLASSES), heading-up; later classes overwrite earlier ones."""
        pose = _check_pose(ego_pose)
        h, w = self.spec.bev_hw
        bev = self._warp_static(pose)
        self._draw_lines(bev, self.centrelines, pose, CENTRELINE)
        self._draw_lines(bev, self.boundaries, pose, BOUNDARY)
        boxes = agents_in_ego_frame(agents, pose)
        if boxes.shape[0]:
            near = np.hypot(boxes[:, 0], boxes[:, 1]) <= self._bev_radius + boxes[:, 3]
            corners = _box_corners(boxes[near])
            if corners.shape[0]:
                cv2.fillPoly(bev, list(self._bev_px(corners)), VEHICLE, lineType=cv2.LINE_8, shift=LINE_SHIFT)
        assert bev.shape == (h, w)
        return bev

    def _bev_px(self, xy_ego: np.ndarray) -> np.ndarray:
        uv = xy_ego @ self._bev_m[:2, :2].T + self._bev_m[:2, 2]
        return np.round(uv * float(1 << LINE_SHIFT)).astype(np.int32)

    def _warp_static(self, pose: np.ndarray) -> np.ndarray:
        h, w = self.spec.bev_hw
        world_from_ego = np.linalg.inv(_ego_from_world_matrix(pose))
        corners_world = self._bev_corners @ world_from_ego[:2, :2].T + world_from_ego[:2, 2]
        crop = self.world.crop_for(corners_world)
        if crop is None:
            return np.zeros((h, w), np.uint8)
        r0, r1, c0, c1 = crop
        shift = np.array([[1.0, 0, -c0], [0, 1.0, -r0], [0, 0, 1.0]])
        # dst (BEV u, v) -> ego -> world -> raster crop
        m = shift @ self.world.raster_from_world() @ world_from_ego @ np.linalg.inv(self._bev_m)
        src = self.world.ground[r0:r1, c0:c1]
        warped = cv2.warpAffine(
            src,
            m[:2],
            (w, h),
            flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=0,
        )
        return _GROUND_TO_BEV[warped]

    def _draw_lines(self, img: np.ndarray, index: _SegmentIndex, pose: np.ndarray, value: int) -> None:
        p, q = index.near(pose[:2], self._bev_radius)
        if not len(p):
            return
        m = self._bev_m @ _ego_from_world_matrix(pose)
        scale = float(1 << LINE_SHIFT)
        pu = np.round((p @ m[:2, :2].T + m[:2, 2]) * scale).astype(np.int32)
        qu = np.round((q @ m[:2, :2].T + m[:2, 2]) * scale).astype(np.int32)
        segs = np.stack([pu, qu], axis=1)  # (S, 2, 2)
        cv2.polylines(img, list(segs), False, value, thickness=1, lineType=cv2.LINE_8, shift=LINE_SHIFT)

    # ---- LiDAR
    def lidar(self, ego_pose: np.ndarray, agents: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """2D LiDAR: (R_hit, 2) float32 ego-frame hit points (ray order) and the (1, H, W) uint8 hit histogram."""
        pose = _check_pose(ego_pose)
        spec = self.spec
        max_range = float(spec.lidar_max_range_m)
        p, q = self.road_edges.near(pose[:2], max_range)
        seg_p = [absolute_to_relative(pose, p)] if len(p) else []
        seg_q = [absolute_to_relative(pose, q)] if len(q) else []
        boxes = agents_in_ego_frame(agents, pose)
        if boxes.shape[0]:
            boxes = boxes[np.hypot(boxes[:, 0], boxes[:, 1]) <= max_range + boxes[:, 3]]
            corners = _box_corners(boxes)  # (N, 4, 2)
            seg_p.append(corners.reshape(-1, 2))
            seg_q.append(np.roll(corners, -1, axis=1).reshape(-1, 2))
        hits = _cast_rays(seg_p, seg_q, spec.lidar_rays, max_range)
        h, w = spec.bev_hw
        rc, inside = bev_index_of(hits, spec)
        counts = np.bincount(rc[inside, 0] * w + rc[inside, 1], minlength=h * w)
        hist = np.minimum(counts, 255).astype(np.uint8).reshape(1, h, w)
        return hits, hist

    # ---- camera
    def camera(self, ego_pose: np.ndarray, agents: np.ndarray) -> np.ndarray:
        """(H, W, 3) uint8 RGB forward pseudo camera: perspective ground raster, sky, vehicles as 3D boxes."""
        pose = _check_pose(ego_pose)
        cam = self._camera
        h, w = self.spec.camera_hw
        world_from_ego = np.linalg.inv(_ego_from_world_matrix(pose))
        foot_world = cam.footprint @ world_from_ego[:2, :2].T + world_from_ego[:2, 2]
        crop = self.world.crop_for(foot_world)
        if crop is None:
            img = np.empty((h, w, 3), np.uint8)
            img[:] = _GROUND_RGB[0]
        else:
            r0, r1, c0, c1 = crop
            shift = np.array([[1.0, 0, -c0], [0, 1.0, -r0], [0, 0, 1.0]])
            m = shift @ self.world.raster_from_world() @ world_from_ego @ cam.ground_from_image
            ground = cv2.warpPerspective(
                self.world.ground[r0:r1, c0:c1],
                m,
                (w, h),
                flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                borderMode=cv2.BORDER_CONSTANT,
                borderValue=GROUND_OFFROAD,
            )
            img = cv2.LUT(cv2.merge([ground, ground, ground]), _GROUND_LUT)  # 4x faster than fancy indexing
        img[: cam.far_row] = HAZE_RGB
        img[: cam.horizon_row] = SKY_RGB
        boxes = agents_in_ego_frame(agents, pose)
        if boxes.shape[0]:
            cam.draw_boxes(img, boxes)
        return img

    def render(self, ego_pose: np.ndarray, agents: np.ndarray) -> dict[str, np.ndarray]:
        """Every sensor for one frame (see `render_sensors`)."""
        points, hist = self.lidar(ego_pose, agents)
        return {
            "camera": self.camera(ego_pose, agents),
            "lidar_points": points,
            "lidar_bev": hist,
            "bev_semantic": self.bev_semantic(ego_pose, agents),
        }


class _CameraModel:
    """Pinhole camera at (0, 0, height) in the ego frame, looking along +x, pitched down CAMERA_PITCH_DEG."""

    def __init__(self, spec: SensorSpec) -> None:
        h, w = spec.camera_hw
        if not 0.0 < spec.camera_fov_deg < 179.0:
            raise ValueError(f"camera_fov_deg must be in (0, 179), got {spec.camera_fov_deg}")
        self.h, self.w = h, w
        self.f = (w / 2.0) / math.tan(math.radians(spec.camera_fov_deg) / 2.0)
        self.cx, self.cy = (w - 1) / 2.0, (h - 1) / 2.0
        self.height = float(spec.camera_height_m)
        th = math.radians(CAMERA_PITCH_DEG)
        self.forward = np.array([math.cos(th), 0.0, -math.sin(th)])
        self.down = np.array([-math.sin(th), 0.0, -math.cos(th)])
        self.right = np.array([0.0, -1.0, 0.0])
        c, s, f, hh = math.cos(th), math.sin(th), self.f, self.height
        # image (u, v, 1) -> ground ego (x, y, 1), from a = (u-cx)/f, b = (v-cy)/f:
        # x ~ h (c - b s), y ~ -h a, w ~ b c + s
        a_row = np.array([1.0 / f, 0.0, -self.cx / f])
        b_row = np.array([0.0, 1.0 / f, -self.cy / f])
        one = np.array([0.0, 0.0, 1.0])
        self.ground_from_image = np.stack([hh * (c * one - s * b_row), -hh * a_row, c * b_row + s * one])
        # rows: above the horizon is sky; between horizon and CAMERA_FAR_M is haze
        b_h = -s / c
        b_far = (hh / CAMERA_FAR_M - s) / c
        self.horizon_row = int(np.clip(math.floor(self.cy + f * b_h) + 1, 0, h))
        self.far_row = int(np.clip(math.floor(self.cy + f * b_far) + 1, 0, h))
        half = CAMERA_FAR_M * math.tan(math.radians(spec.camera_fov_deg) / 2.0)
        self.footprint = np.array([[0.0, 0.0], [CAMERA_FAR_M, half], [CAMERA_FAR_M, -half]])

    def draw_boxes(self, img: np.ndarray, boxes: np.ndarray) -> None:
        """Project ego-frame boxes as VEHICLE_HEIGHT_M tall prisms, farthest first (painter's algorithm)."""
        corners = _box_corners(boxes)  # (N, 4, 2)
        n = corners.shape[0]
        pts = np.concatenate(
            [
                np.concatenate([corners, np.zeros((n, 4, 1))], axis=2),
                np.concatenate([corners, np.full((n, 4, 1), VEHICLE_HEIGHT_M)], axis=2),
            ],
            axis=1,
        )  # (N, 8, 3)
        rel = pts - np.array([0.0, 0.0, self.height])
        depth = rel @ self.forward
        u = self.cx + self.f * (rel @ self.right) / np.maximum(depth, 1e-9)
        v = self.cy + self.f * (rel @ self.down) / np.maximum(depth, 1e-9)
        visible = np.all(depth > CAMERA_NEAR_M, axis=1)
        visible &= (u.max(axis=1) >= 0) & (u.min(axis=1) < self.w) & (v.max(axis=1) >= 0)
        visible &= v.min(axis=1) < self.h
        order = [i for i in np.argsort(-depth.mean(axis=1), kind="stable") if visible[i]]
        scale = float(1 << LINE_SHIFT)
        for i in order:
            uv = np.round(np.stack([u[i], v[i]], axis=1) * scale).astype(np.int32)
            hull = cv2.convexHull(uv)
            cv2.fillConvexPoly(img, hull, VEHICLE_RGB, lineType=cv2.LINE_8, shift=LINE_SHIFT)
            cv2.polylines(img, [hull], True, VEHICLE_EDGE_RGB, thickness=1, lineType=cv2.LINE_8, shift=LINE_SHIFT)
            cv2.polylines(img, [uv[4:]], True, VEHICLE_EDGE_RGB, thickness=1, lineType=cv2.LINE_8, shift=LINE_SHIFT)


def _cast_rays(seg_p: list[np.ndarray], seg_q: list[np.ndarray], n_rays: int, max_range: float) -> np.ndarray:
    """First hit of each of `n_rays` rays (angle k * 2pi / n_rays from the ego x axis) against segments.

    Each segment is tested only against the rays inside its angular span (plus one ray either side), so the
    work is proportional to the rays actually crossing segments, not rays x segments. Returns (R_hit, 2)
    float32 ego-frame points in ray order.
    """
    if not seg_p:
        return np.zeros((0, 2), dtype=np.float32)
    p = np.concatenate(seg_p)
    q = np.concatenate(seg_q)
    step = 2.0 * np.pi / n_rays
    ang_p = np.arctan2(p[:, 1], p[:, 0])
    span = wrap_angle(np.arctan2(q[:, 1], q[:, 0]) - ang_p)
    lo = np.where(span >= 0.0, ang_p, ang_p + span)
    width = np.abs(span)
    k0 = np.floor(lo / step).astype(np.int64) - 1
    count = np.floor((lo + width) / step).astype(np.int64) + 2 - k0
    count = np.where(width > np.pi - 1e-6, n_rays, np.minimum(count, n_rays))  # segment through the origin
    seg = np.repeat(np.arange(p.shape[0]), count)
    ray = (np.repeat(k0, count) + np.arange(seg.size) - np.repeat(np.cumsum(count) - count, count)) % n_rays
    angle = ray * step
    dx, dy = np.cos(angle), np.sin(angle)
    sp, se = p[seg], q[seg] - p[seg]
    denom = dx * se[:, 1] - dy * se[:, 0]  # d x e
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (sp[:, 0] * se[:, 1] - sp[:, 1] * se[:, 0]) / denom  # (p x e) / (d x e)
        u = (sp[:, 0] * dy - sp[:, 1] * dx) / denom  # (p x d) / (d x e)
    ok = (np.abs(denom) > 1e-12) & (t > 1e-6) & (t <= max_range) & (u >= 0.0) & (u <= 1.0)
    best = np.full(n_rays, np.inf)
    np.minimum.at(best, ray[ok], t[ok])
    hit = np.flatnonzero(np.isfinite(best))
    a = hit * step
    return np.stack([best[hit] * np.cos(a), best[hit] * np.sin(a)], axis=1).astype(np.float32)


# ------------------------------------------------------------------------------------------- public entry
_RENDERERS: OrderedDict[tuple[int, SensorSpec], tuple[weakref.ref, SensorRenderer]] = OrderedDict()
_MAX_CACHED = 8


def renderer_for(geometry: RoadGeometry, spec: SensorSpec) -> SensorRenderer:
    """The cached SensorRenderer of this geometry object and spec (a small LRU keyed by identity)."""
    key = (id(geometry), spec)
    hit = _RENDERERS.get(key)
    if hit is not None and hit[0]() is geometry:
        _RENDERERS.move_to_end(key)
        return hit[1]
    renderer = SensorRenderer(geometry, spec)
    _RENDERERS[key] = (weakref.ref(geometry), renderer)
    while len(_RENDERERS) > _MAX_CACHED:
        _RENDERERS.popitem(last=False)
    return renderer


def render_sensors(
    geometry: RoadGeometry, ego_pose: np.ndarray, agents: np.ndarray, spec: SensorSpec
) -> dict[str, np.ndarray]:
    """All sensors of one frame: camera (H,W,3) uint8, lidar_points (R,2) float32 ego frame (hits only),
    lidar_bev (1,H,W) uint8, bev_semantic (H,W) uint8. Agents are world rows of AGENT_FIELDS (NaN = absent).
    The static raster of `geometry` is built on first use and cached for later frames."""
    return renderer_for(geometry, spec).render(ego_pose, agents)


def synthetic_lane_geometry(centerline: np.ndarray, n_lanes: int = 3, lane_width_m: float = 4.0) -> RoadGeometry:
    """A road of `n_lanes` parallel lanes to the right of a reference centreline (for tests and benchmarks).

    The first lane follows `centerline`; lane i is offset i * lane_width_m to the right of it.
    """
    ref = np.asarray(centerline, dtype=np.float64)
    if ref.ndim != 2 or ref.shape[0] < 2 or ref.shape[1] != 2:
        raise ValueError(f"centerline must be (N>=2, 2), got {ref.shape}")
    line = shapely.LineString(ref).simplify(1e-3)  # collinear noise makes offset_curve split the line

    def offset(dist: float) -> shapely.LineString:
        off = line.offset_curve(dist) if dist else line
        if off.geom_type != "LineString":
            off = shapely.line_merge(off)
        if off.geom_type != "LineString":
            off = max(off.geoms, key=lambda g: g.length)
        return off

    lanes, strips = [], []
    for i in range(n_lanes):
        off = offset(-i * lane_width_m)
        pts = np.asarray(off.coords)
        lanes.append(Lane(lane_id=f"a:b:{i}", centerline=_resample(pts, 1.0), width_m=lane_width_m))
        strips.append(off.buffer(lane_width_m / 2.0 + 0.01, cap_style="flat"))  # overlap: no seams
    drivable = shapely.union_all(strips)
    boundaries = [
        _resample(np.asarray(offset(lane_width_m / 2.0 - k * lane_width_m).coords), 1.0) for k in range(n_lanes + 1)
    ]
    return RoadGeometry(lanes=lanes, drivable=drivable, boundaries=boundaries)


def _resample(pts: np.ndarray, step_m: float) -> np.ndarray:
    """Polyline resampled at most `step_m` apart (keeps the end points)."""
    seg = np.hypot(*np.diff(pts, axis=0).T)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(2, math.ceil(s[-1] / step_m) + 1)
    t = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(t, s, pts[:, 0]), np.interp(t, s, pts[:, 1])], axis=1)
