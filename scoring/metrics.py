"""The PDMS / EPDMS sub-metrics on simulated ego states (metrics reference sections 2 and 3).

Every function takes the (B, 41, 11) states of B proposals and returns (B,) values; geometric tests are
vectorised (separating-axis box overlap, shapely point-in-polygon) and only actual contacts fall back to a
short Python loop, because NC's and TTC's ignore lists make them order-dependent.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
import shapely
from scipy.signal import savgol_filter

from scoring.overlap import bounding_circles, boxes_overlap
from scoring.scene import ScoringScene, agent_corners
from scoring.tracker import AX, AY, HEADING, SIM_DT_S, VX, VY, YAW_ACCEL, YAW_RATE, X, Y, box_corners

STOPPED_SPEED = 0.05
TTC_OFFSETS = (0, 3, 6, 9)
TTC_MIN_SPEED = 5e-3
AHEAD_DEG, BEHIND_DEG = 30.0, 150.0
DDC_HORIZON_STEPS = 10
DDC_COMPLIANCE_M, DDC_VIOLATION_M = 2.0, 6.0
LK_LIMIT_M, LK_STEPS = 0.5, 20
PROGRESS_THRESHOLD_M = 5.0
# comfort bounds (strict)
MIN_LON_ACC, MAX_LON_ACC = -4.05, 2.40
MAX_LAT_ACC, MAX_JERK, MAX_LON_JERK = 4.89, 8.37, 4.13
MAX_YAW_ACC, MAX_YAW_RATE = 1.93, 0.95
# extended comfort (inclusive)
EC_ACC, EC_JERK, EC_YAW_RATE, EC_YAW_ACC = 0.7, 0.5, 0.1, 0.1


def _angle_to(origin: np.ndarray, target_xy: np.ndarray) -> float:
    ang = np.arctan2(target_xy[1] - origin[1], target_xy[0] - origin[0]) - origin[2]
    return abs(float((ang + np.pi) % (2 * np.pi) - np.pi))


def is_agent_ahead(ego_pose: np.ndarray, agent_xy: np.ndarray) -> bool:
    return _angle_to(ego_pose, agent_xy) < np.deg2rad(AHEAD_DEG)


def is_agent_behind(ego_pose: np.ndarray, agent_xy: np.ndarray) -> bool:
    return _angle_to(ego_pose, agent_xy) > np.deg2rad(BEHIND_DEG)


@dataclass
class EgoAreas:
    """Per-step map flags of section 2.0, each (B, 41) bool."""

    multiple_lanes: np.ndarray
    non_drivable: np.ndarray
    oncoming: np.ndarray
    center_in_junction: np.ndarray
    ttc_in_junction: np.ndarray  # TTC's intersection test: the centre's, or the rear axle's (ScoringMode)
    corners: np.ndarray  # (B, 41, 4, 2)
    centers: np.ndarray  # (B, 41, 2)
    cache: dict[str, object] = field(default_factory=dict, repr=False)  # shared by TTC v1 and v2


def ego_areas(scene: ScoringScene, states: np.ndarray) -> EgoAreas:
    """MULTIPLE_LANES, NON_DRIVABLE_AREA, ONCOMING_TRAFFIC and the junction test, per step.

    ONCOMING_TRAFFIC is NAVSIM's (centre outside every on-route lane) plus one adaptation unless the scene's
    mode turns it off (ddc_lane_direction): our lane strips of one roadblock carry their direction, so a centre
    inside on-route lanes whose direction is against the ego's motion (reversing along a one-way road) also
    counts as oncoming. TTC's junction test is at the centre, or at the rear axle (ttc_junction_at_rear_axle).
    """
    b, t = states.shape[:2]
    corners = box_corners(states, scene.ego)
    c = scene.ego.rear_axle_to_center_m
    centers = states[..., :2] + c * np.stack([np.cos(states[..., HEADING]), np.sin(states[..., HEADING])], -1)
    pts = np.concatenate([corners, centers[:, :, None]], axis=2).reshape(-1, 2)  # (B*T*5, 2)
    smap = scene.map
    in_lane = smap.lanes_containing(pts).reshape(len(smap.lanes), b, t, 5)
    corner_in = in_lane[..., :4]
    n_touch = corner_in.any(-1).sum(0)
    any_full = corner_in.all(-1).any(0)
    multiple = (n_touch > 1) & ~any_full
    drv = shapely.contains_xy(smap.drivable, pts[:, 0], pts[:, 1]).reshape(b, t, 5)
    non_drivable = ~drv[..., :4].all(-1)
    center_in = in_lane[..., 4]  # (L, B, T)
    motion = states[..., HEADING] + np.where(states[..., VX] < 0, np.pi, 0.0)
    agree = np.zeros((b, t), dtype=bool)
    for i in np.flatnonzero(smap.on_route):
        mask = center_in[i]
        if not mask.any():
            continue
        if not scene.mode.ddc_lane_direction:  # NAVSIM: inside any on-route lane is not oncoming
            agree |= mask
            continue
        lane_h = smap.lane_paths[i].tangent(centers[mask])
        agree[mask] |= np.cos(motion[mask] - lane_h) >= 0.0
    junction = shapely.contains_xy(smap.junctions, centers[..., 0].ravel(), centers[..., 1].ravel()).reshape(b, t)
    ttc_junction = junction
    if scene.mode.ttc_junction_at_rear_axle:
        ttc_junction = shapely.contains_xy(smap.junctions, states[..., X].ravel(), states[..., Y].ravel()
                                           ).reshape(b, t)
    return EgoAreas(multiple, non_drivable, ~agree, junction, ttc_junction, corners, centers)


def agent_boxes(scene: ScoringScene) -> np.ndarray:
    """(FUTURE_FRAMES, N, 4, 2) corners of the replayed agents (cached per scene)."""
    if "agent_corners" not in scene.cache:
        scene.cache["agent_corners"] = agent_corners(scene.agents)
    return scene.cache["agent_corners"]  # type: ignore[return-value]


def agent_circles(scene: ScoringScene) -> tuple[np.ndarray, np.ndarray]:
    """Bounding circles of `agent_boxes`: centres (FUTURE_FRAMES, N, 2), radii (FUTURE_FRAMES, N) (cached)."""
    if "agent_circles" not in scene.cache:
        scene.cache["agent_circles"] = bounding_circles(agent_boxes(scene))
    return scene.cache["agent_circles"]  # type: ignore[return-value]


def _ego_circles(scene: ScoringScene, areas: EgoAreas, shift: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Bounding circles of the ego boxes (B, T), optionally translated by (B, T, 2)."""
    ego = scene.ego
    radius = 0.5 * float(np.hypot(ego.length_m, ego.width_m))
    c = areas.centers if shift is None else areas.centers + shift
    return c, np.full(c.shape[:-1], radius)


def no_at_fault_collision(scene: ScoringScene, states: np.ndarray, areas: EgoAreas) -> np.ndarray:
    """NC (2.1): 0 on an at-fault contact with a vehicle, else 1 (all our objects are vehicles)."""
    b, t = states.shape[:2]
    boxes = agent_boxes(scene)[:t]  # (T, N, 4, 2)
    ac, ar = agent_circles(scene)
    ec, er = _ego_circles(scene, areas)
    hits = boxes_overlap(areas.corners[:, :, None], boxes[None], (ec[:, :, None], er[:, :, None]),
                         (ac[None, :t], ar[None, :t]))  # (B, T, N)
    nc = np.ones(b)
    for p in np.flatnonzero(hits.any(axis=(1, 2))):
        ignored: set[int] = set()
        for ti, ni in zip(*np.nonzero(hits[p]), strict=True):
            if ni in ignored:
                continue
            s = states[p, ti]
            if np.hypot(s[VX], s[VY]) <= STOPPED_SPEED:
                ignored.add(ni)
                continue
            agent = scene.agents[ti, ni]
            if scene.agent_stopped[ni]:
                at_fault = True
            elif is_agent_behind(s[:3], agent[:2]):
                ignored.add(ni)
                continue
            else:
                front = shapely.LineString(areas.corners[p, ti, [0, 3]])
                if shapely.intersects(front, shapely.Polygon(boxes[ti, ni])):
                    at_fault = True
                else:
                    at_fault = bool(areas.multiple_lanes[p, ti] or areas.non_drivable[p, ti])
                    if not at_fault:
                        ignored.add(ni)
                        continue
            nc[p] = 0.0
            break
    return nc


def drivable_area_compliance(areas: EgoAreas) -> np.ndarray:
    """DAC (2.2): 0 if any corner leaves the drivable area at any step."""
    return np.where(areas.non_drivable.any(axis=1), 0.0, 1.0)


def time_to_collision(scene: ScoringScene, states: np.ndarray, areas: EgoAreas, last_step: int) -> np.ndarray:
    """TTC (2.3) over steps 0..last_step (40 in v1, 31 in v2)."""
    b = states.shape[0]
    steps = np.arange(last_step + 1)
    hits_all, speed_all = _ttc_hits(scene, states, areas)
    hits, speed = hits_all[:, steps], speed_all[:, steps]  # (B, S, F, N), (B, S)
    ttc = np.ones(b)
    for p in np.flatnonzero(hits.any(axis=(1, 2, 3))):
        ignored: set[int] = set()
        done = False
        for ti in steps:
            if speed[p, ti] < TTC_MIN_SPEED or not hits[p, ti].any():
                continue
            ego_pose = states[p, ti, :3]
            risky_area = areas.multiple_lanes[p, ti] or areas.non_drivable[p, ti] or areas.ttc_in_junction[p, ti]
            for fi, f in enumerate(TTC_OFFSETS):
                for ni in np.flatnonzero(hits[p, ti, fi]):
                    if ni in ignored:
                        continue
                    xy = scene.agents[ti + f, ni, :2]
                    if is_agent_ahead(ego_pose, xy) or (risky_area and not is_agent_behind(ego_pose, xy)):
                        ttc[p] = 0.0
                        done = True
                        break
                    ignored.add(ni)
                if done:
                    break
            if done:
                break
    return ttc


def _ttc_hits(scene: ScoringScene, states: np.ndarray, areas: EgoAreas) -> tuple[np.ndarray, np.ndarray]:
    """Projected-ego vs agent overlaps for every step and offset, (B, T, F, N), and ego speed (B, T); cached."""
    hit = areas.cache.get("ttc_hits")
    if hit is None:
        boxes = agent_boxes(scene)
        n_frames = boxes.shape[0]
        steps = np.arange(states.shape[1])
        speed = np.hypot(states[:, :, VX], states[:, :, VY])  # (B, T)
        heading = states[:, :, HEADING]
        direction = np.stack([np.cos(heading), np.sin(heading)], -1)  # (B, T, 2)
        ac, ar = agent_circles(scene)
        hits_by_f = []
        for f in TTC_OFFSETS:
            dt = f * SIM_DT_S
            shift = speed[..., None] * dt * direction
            moved = areas.corners + shift[:, :, None, :]
            ec, er = _ego_circles(scene, areas, shift)
            idx = np.minimum(steps + f, n_frames - 1)
            h = boxes_overlap(moved[:, :, None], boxes[idx][None], (ec[:, :, None], er[:, :, None]),
                              (ac[idx][None], ar[idx][None]))  # (B, T, N)
            h[:, steps + f >= n_frames] = False
            hits_by_f.append(h)
        hit = areas.cache["ttc_hits"] = (np.stack(hits_by_f, axis=2), speed)
    return hit  # type: ignore[return-value]


def driving_direction_compliance(areas: EgoAreas, exclude_junctions: bool = True) -> np.ndarray:
    """DDC (3.1): metres driven against traffic within any 1 s window -> 1 / 0.5 / 0."""
    step = np.linalg.norm(np.diff(areas.centers, axis=1), axis=-1)  # (B, 40)
    flag = areas.oncoming[:, 1:]
    if exclude_junctions:
        flag = flag & ~areas.center_in_junction[:, 1:]
    o = np.concatenate([np.zeros((step.shape[0], 1)), np.where(flag, step, 0.0)], axis=1)
    cs = np.cumsum(o, axis=1)
    lagged = np.concatenate([np.zeros((o.shape[0], DDC_HORIZON_STEPS + 1)), cs[:, : -DDC_HORIZON_STEPS - 1]], 1)
    window = cs - lagged[:, : cs.shape[1]]
    worst = window.max(axis=1)
    return np.where(worst < DDC_COMPLIANCE_M, 1.0, np.where(worst < DDC_VIOLATION_M, 0.5, 0.0))


def lane_keeping(scene: ScoringScene, areas: EgoAreas) -> np.ndarray:
    """LK (3.3): 0 if the centre stays > 0.5 m off the centreline for 20 consecutive non-junction steps."""
    b, t = areas.centers.shape[:2]
    dev = scene.path.distance(areas.centers.reshape(-1, 2)).reshape(b, t)
    over = ~areas.center_in_junction & (dev > LK_LIMIT_M)
    reset = ~areas.center_in_junction & ~over  # junction steps neither count nor reset
    count = np.cumsum(over, axis=1)
    base = np.maximum.accumulate(np.where(reset, count, 0), axis=1)
    return np.where((count - base).max(axis=1) >= LK_STEPS, 0.0, 1.0)


def raw_progress(scene: ScoringScene, areas: EgoAreas) -> np.ndarray:
    """Metres along the PDM centreline between the first and last simulated centre (>= 0)."""
    ends = areas.centers[:, [0, -1]].reshape(-1, 2)
    s = scene.path.project(ends).reshape(-1, 2)
    return np.maximum(0.0, s[:, 1] - s[:, 0])


@lru_cache(maxsize=64)
def _sg_matrix(n: int, window: int, order: int, deriv: int) -> np.ndarray:
    """scipy's savgol_filter(mode='interp') is linear in x: precompute its (n, n) matrix once per shape."""
    w = min(window, n)
    return savgol_filter(np.eye(n), window_length=w, polyorder=min(order, w - 1), deriv=deriv, delta=SIM_DT_S,
                         mode="interp", axis=0)


def _sg(x: np.ndarray, window: int, order: int, deriv: int = 0) -> np.ndarray:
    """Savitzky-Golay along the last axis, as NAVSIM calls it (delta 0.1 s, mode 'interp')."""
    return x @ _sg_matrix(x.shape[-1], window, order, deriv).T


def _unwrap(h: np.ndarray) -> np.ndarray:
    """NAVSIM's `_phase_unwrap`."""
    adj = np.concatenate([np.zeros(h.shape[:-1] + (1,)), np.cumsum(np.round(np.diff(h, axis=-1) / (2 * np.pi)),
                                                                      axis=-1)], axis=-1)
    return h - 2 * np.pi * adj


def _within(x: np.ndarray, lo: float, hi: float) -> np.ndarray:
    x = np.round(x, 8)
    return ((x > lo) & (x < hi)).all(axis=-1)


def comfort(states: np.ndarray, v2: bool, rear_axle_to_center: float = 0.0) -> np.ndarray:
    """C (v1, windows 41/41/41) or the HC signal set (v2, windows 8/8/15) on (B, T, 11): 1 if comfortable."""
    ax, ay = states[..., AX], states[..., AY]
    heading = _unwrap(states[..., HEADING])
    if v2:
        d = rear_axle_to_center
        lon = ax + d * states[..., YAW_RATE] ** 2 + d * states[..., YAW_ACCEL]
        w_acc, w_jerk = 8, 15
    else:
        lon = ax
        w_acc, w_jerk = 41, 41
    ok = _within(_sg(lon, w_acc, 2), MIN_LON_ACC, MAX_LON_ACC)
    ok &= _within(np.abs(_sg(ay, w_acc, 2)), -np.inf, MAX_LAT_ACC)
    jerk = _sg(_sg(np.hypot(ax, ay), 8, 2), w_jerk, 2, 1)
    ok &= _within(np.abs(jerk), -np.inf, MAX_JERK)
    lon_jerk = _sg(_sg(lon, 8, 2), w_jerk, 2, 1)
    ok &= _within(np.abs(lon_jerk), -np.inf, MAX_LON_JERK)
    ok &= _within(np.abs(_sg(heading, 5, 3, 2)), -np.inf, MAX_YAW_ACC)
    ok &= _within(np.abs(_sg(heading, 5, 2, 1)), -np.inf, MAX_YAW_RATE)
    return ok.astype(np.float64)


def history_comfort(scene: ScoringScene, states: np.ndarray) -> np.ndarray:
    """HC (3.5): v2 comfort on [logged history (14) | simulated (41)]; 1 without history."""
    if scene.history is None:
        return np.ones(states.shape[0])
    hist = np.broadcast_to(scene.history, (states.shape[0],) + scene.history.shape)
    return comfort(np.concatenate([hist, states], axis=1), v2=True, rear_axle_to_center=scene.ego.rear_axle_to_center_m)


def extended_comfort(current: np.ndarray, previous: np.ndarray, offset: int = 5) -> np.ndarray:
    """EC (3.6): RMS difference of acceleration, jerk, yaw rate, yaw acceleration over the 3.5 s overlap."""
    cur = current[:, : current.shape[1] - offset]
    prev = previous[:, offset:]

    def feats(s: np.ndarray) -> list[np.ndarray]:
        acc = _sg(np.hypot(s[..., AX], s[..., AY]), 8, 2)
        h = _unwrap(s[..., HEADING])
        return [acc, _sg(acc, 15, 2, 1), _sg(h, 5, 2, 1), _sg(h, 5, 2, 2)]

    limits = (EC_ACC, EC_JERK, EC_YAW_RATE, EC_YAW_ACC)
    ok = np.ones(current.shape[0], dtype=bool)
    for fc, fp, lim in zip(feats(cur), feats(prev), limits, strict=True):
        ok &= np.sqrt(np.mean((fc - fp) ** 2, axis=-1)) <= lim
    return ok.astype(np.float64)

