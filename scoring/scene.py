"""What the scorer needs about one sample of a log: the NAVSIM metric cache, rebuilt from our EpisodeLog.

NAVSIM precomputes a metric cache per scene (ego state, interpolated future boxes, drivable map, PDM-Closed
centreline and trajectory, human future and past). `scene_from_log` builds the same from a 10 Hz log, so the
scorer never touches highway-env. The road map (lane strips, on-route roadblocks, junction fillers) is built
once per RoadGeometry and shared by every scene of the episode.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import shapely
from shapely.geometry import LineString, MultiPoint, Polygon
from shapely.geometry.base import BaseGeometry

from schemas.world_types import EpisodeLog, Lane, RoadGeometry
from scoring.overlap import boxes_overlap
from scoring.polyline import Polyline
from scoring.tracker import (
    AX,
    AY,
    HEADING,
    STATE_DIM,
    VX,
    VY,
    EgoParams,
    X,
    Y,
    absolute_to_relative,
    box_corners,
    center_to_rear_axle,
    ego_params,
    wrap_angle,
)

FUTURE_FRAMES = 51  # 5 s of agents at 10 Hz: NAVSIM v1 keeps one extra second for TTC
HISTORY_STEPS = 15  # HC history: 1.5 s of logged ego states
EXPERT_STRIDE = 5  # 0.5 s at 10 Hz
FILLER_REACH_M = 4.0  # how much of each lane end goes into a junction filler hull
CENTERLINE_MIN_LENGTH_M = 300.0
MERGE_MAX_ANGLE_RAD = np.deg2rad(70.0)  # highway-env's roundabout entries meet the ring at ~60 degrees
MERGE_MARGIN_M = 1.0  # a merge/diverge point must lie this far inside the other lane (not at its seams)


PACIFICA_BOX_M = (5.176, 2.297)  # NAVSIM's ego: nuPlan's Chrysler Pacifica, length x width


@dataclass(frozen=True)
class ScoringMode:
    """Where the port may follow upstream NAVSIM exactly instead of the world's adaptations (docs/world.md).

    `pacifica_box`: score with NAVSIM's 5.176 x 2.297 m ego box instead of the world ego's own (5 x 2 m; the
    axles are NAVSIM's either way). `ttc_junction_at_rear_axle`: TTC's "ego in an intersection" test at the rear
    axle, as NAVSIM, instead of the box centre. `ddc_lane_direction`: the world's extra ONCOMING_TRAFFIC test (the
    centre in an on-route lane whose direction is against the motion); off is NAVSIM's rule (centre outside every
    on-route lane). `reactive_traffic`: NAVSIM v2's reactive traffic instead of log replay: the vehicles present
    at t = 0 drive their logged paths under IDM and react to each scored plan (scoring/reactive.py)."""

    pacifica_box: bool = False
    ttc_junction_at_rear_axle: bool = False
    ddc_lane_direction: bool = True
    reactive_traffic: bool = False

    @property
    def name(self) -> str:
        if self == WORLD_SCORING:
            return "world"
        if self == UPSTREAM_SCORING:
            return "upstream"
        return ",".join(k for k, v in SCORING_OPTIONS.items() if getattr(self, v[0]) == v[1])

    def as_dict(self) -> dict[str, object]:
        return {"name": self.name, "pacifica_box": self.pacifica_box,
                "ttc_junction_at_rear_axle": self.ttc_junction_at_rear_axle,
                "ddc_lane_direction": self.ddc_lane_direction, "reactive_traffic": self.reactive_traffic}


# option name -> (field, its upstream-exact value)
SCORING_OPTIONS = {"pacifica": ("pacifica_box", True), "ttc-rear-axle": ("ttc_junction_at_rear_axle", True),
                   "ddc-navsim": ("ddc_lane_direction", False), "reactive": ("reactive_traffic", True)}
WORLD_SCORING = ScoringMode()
UPSTREAM_SCORING = ScoringMode(pacifica_box=True, ttc_junction_at_rear_axle=True, ddc_lane_direction=False,
                               reactive_traffic=True)


def scoring_mode(spec: str | ScoringMode | None) -> ScoringMode:
    """`world` (default), `upstream` (every upstream-exact option) or a comma list of SCORING_OPTIONS."""
    if isinstance(spec, ScoringMode):
        return spec
    if spec is None or spec == "world":
        return WORLD_SCORING
    if spec == "upstream":
        return UPSTREAM_SCORING
    values = {}
    for part in (p.strip() for p in str(spec).split(",") if p.strip()):
        if part not in SCORING_OPTIONS:
            raise ValueError(f"unknown scoring option {part!r}; use world, upstream or a comma list of "
                             f"{', '.join(SCORING_OPTIONS)}")
        fld, value = SCORING_OPTIONS[part]
        values[fld] = value
    return ScoringMode(**values)


@dataclass
class ScoringMap:
    """Lane strips, which of them are on the route, drivable area with junction fillers, junction areas."""

    lanes: list[Lane]
    lane_polygons: list[Polygon]
    on_route: np.ndarray  # (L,) bool: lane belongs to a roadblock (from:to) of the route
    drivable: BaseGeometry
    junctions: BaseGeometry  # where lanes branch or merge: NAVSIM's INTERSECTION polygons
    lane_index: dict[str, int]
    route_blocks: list[str]
    lane_paths: list[Polyline] = field(default_factory=list)  # centreline of each lane, for projections
    successors: dict[str, list[str]] = field(default_factory=dict)  # the lane graph, with inferred links
    cache: dict[object, object] = field(default_factory=dict, repr=False)  # per-episode results (centrelines)

    def __post_init__(self) -> None:
        if not self.lane_paths:
            self.lane_paths = [Polyline(ln.centerline) for ln in self.lanes]
        if not self.successors:
            self.successors = {ln.lane_id: list(ln.successors) for ln in self.lanes}
        self.lane_bounds = np.array([p.bounds for p in self.lane_polygons], dtype=np.float64).reshape(-1, 4)

    def lanes_containing(self, xy: np.ndarray) -> np.ndarray:
        """(P, 2) points -> (L, P) bool, strict interior as NAVSIM's `shapely.vectorized.contains`.

        Only the points inside a lane's bounding box are tested against its polygon.
        """
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        out = np.zeros((len(self.lane_polygons), xy.shape[0]), dtype=bool)
        if xy.shape[0] == 0:
            return out
        lo, hi = xy.min(axis=0), xy.max(axis=0)
        bb = self.lane_bounds
        near = (bb[:, 0] <= hi[0]) & (bb[:, 2] >= lo[0]) & (bb[:, 1] <= hi[1]) & (bb[:, 3] >= lo[1])
        for i in np.flatnonzero(near):
            x0, y0, x1, y1 = bb[i]
            cand = np.flatnonzero((xy[:, 0] >= x0) & (xy[:, 0] <= x1) & (xy[:, 1] >= y0) & (xy[:, 1] <= y1))
            if cand.size:
                out[i, cand] = shapely.contains_xy(self.lane_polygons[i], xy[cand, 0], xy[cand, 1])
        return out


def _block(lane_id: str) -> str:
    """Roadblock key of a highway-env lane id "from:to:i" (all parallel lanes of one edge)."""
    parts = lane_id.split(":")
    return ":".join(parts[:2]) if len(parts) >= 3 else lane_id


def _strip(lane: Lane) -> Polygon:
    line = LineString(lane.centerline)
    return line.buffer(lane.width_m / 2.0, cap_style="flat", join_style="round")


def _end_piece(lane: Lane, at_end: bool) -> np.ndarray:
    """Corner points of the first/last FILLER_REACH_M of a lane strip (for junction filler hulls)."""
    c = lane.centerline
    seg = np.linalg.norm(np.diff(c, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    keep = s >= s[-1] - FILLER_REACH_M if at_end else s <= FILLER_REACH_M
    pts = c[keep] if keep.sum() >= 2 else (c[-2:] if at_end else c[:2])
    d = np.diff(pts, axis=0)
    d = np.concatenate([d, d[-1:]], axis=0)
    n = np.stack([-d[:, 1], d[:, 0]], axis=1) / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    hw = lane.width_m / 2.0
    return np.concatenate([pts + hw * n, pts - hw * n], axis=0)


def _piece(path: Polyline, width: float, s_lo: float, s_hi: float) -> np.ndarray:
    """Corner points of a lane strip between arc lengths s_lo and s_hi (clipped to the lane)."""
    s_lo, s_hi = max(0.0, s_lo), min(path.length, s_hi)
    ss = np.concatenate([[s_lo], path.s[(path.s > s_lo) & (path.s < s_hi)], [s_hi]])
    pts = np.stack([np.interp(ss, path.s, path.xy[:, 0]), np.interp(ss, path.s, path.xy[:, 1])], axis=1)
    h = path.seg_heading[np.clip(np.searchsorted(path.s, ss, side="right") - 1, 0, path.n_segments - 1)]
    n = np.stack([-np.sin(h), np.cos(h)], axis=1)
    return np.concatenate([pts + width / 2 * n, pts - width / 2 * n], axis=0)


def merges_and_diverges(lanes: list[Lane], paths: list[Polyline]
                        ) -> tuple[list[tuple[int, int, float]], list[tuple[int, int, float]]]:
    """Lanes that end inside another lane part-way along it (merges, (lane, into, s)) or start inside one
    (diverges, (lane, from, s)), within a lane width and at less than 70 degrees.

    highway-env's roundabout entries end on the ring and its exits start on it without any link in the lane
    graph; ordinary seams (a lane's successor or predecessor roadblocks, its own roadblock) do not count.
    """
    blocks = [_block(ln.lane_id) for ln in lanes]
    index = {ln.lane_id: i for i, ln in enumerate(lanes)}
    near = [{blocks[i]} | {_block(x) for x in ln.successors} for i, ln in enumerate(lanes)]
    for ln in lanes:
        for x in ln.successors:
            if x in index:
                near[index[x]].add(_block(ln.lane_id))
    ends = np.array([p.xy[-1] for p in paths])
    starts = np.array([p.xy[0] for p in paths])
    end_h = np.array([p.seg_heading[-1] for p in paths])
    start_h = np.array([p.seg_heading[0] for p in paths])
    merges: list[tuple[int, int, float]] = []
    diverges: list[tuple[int, int, float]] = []
    for j, path in enumerate(paths):
        for pts, heads, out in ((ends, end_h, merges), (starts, start_h, diverges)):
            seg, t, dist = path.nearest(pts)
            s = path.s[seg] + t * path.seg_len[seg]
            dh = np.abs((heads - path.seg_heading[seg] + np.pi) % (2 * np.pi) - np.pi)
            hit = (dist <= lanes[j].width_m) & (dh < MERGE_MAX_ANGLE_RAD) & (s > MERGE_MARGIN_M)
            hit &= s < path.length - MERGE_MARGIN_M
            out.extend((int(i), j, float(s[i])) for i in np.flatnonzero(hit) if blocks[j] not in near[i])
    return merges, diverges


def build_map(geometry: RoadGeometry, route_lanes: list[str]) -> ScoringMap:
    """Lane strips plus junction fillers (convex hulls over each lane end and its successors' starts).

    The union of lane strips is narrower than the road at seams (highway-env's roundabout entries), which
    would fail the expert on DAC; the fillers close those gaps, as NAVSIM's roadblock/intersection polygons do.
    Junctions (NAVSIM's INTERSECTION polygons) are the fillers where lanes branch or merge, plus the
    merge/diverge zones of lanes that end or start part-way along another (`merges_and_diverges`): a lane
    ending on the roundabout ring is linked to the ring lane's successors, and the ring from a little before
    the merge point to its end is junction; likewise for exits, from the ring lane's start to just past the
    diverge point. Without this, entering or leaving the ring counts as driving against traffic.
    """
    lanes = list(geometry.lanes)
    if not lanes:
        raise ValueError("road geometry has no lanes")
    index = {ln.lane_id: i for i, ln in enumerate(lanes)}
    polys = [_strip(ln) for ln in lanes]
    paths = [Polyline(ln.centerline) for ln in lanes]
    links = {ln.lane_id: [x for x in ln.successors if x in index] for ln in lanes}
    preds0: dict[str, list[str]] = {}
    for ln in lanes:
        for succ in links[ln.lane_id]:
            preds0.setdefault(succ, []).append(ln.lane_id)
    succ0 = {k: list(v) for k, v in links.items()}
    junctions = []
    merges, diverges = merges_and_diverges(lanes, paths)
    for i, j, s in merges:
        into = lanes[j].lane_id
        pts = [_end_piece(lanes[i], True), _piece(paths[j], lanes[j].width_m, s - FILLER_REACH_M, np.inf)]
        for nxt in succ0[into]:
            pts.append(_end_piece(lanes[index[nxt]], False))
            if nxt not in links[lanes[i].lane_id]:
                links[lanes[i].lane_id].append(nxt)
        junctions.append(MultiPoint(np.concatenate(pts)).convex_hull)
    for i, j, s in diverges:
        src = lanes[j].lane_id
        pts = [_end_piece(lanes[i], False), _piece(paths[j], lanes[j].width_m, 0.0, s + FILLER_REACH_M)]
        for prv in preds0.get(src, []):
            pts.append(_end_piece(lanes[index[prv]], True))
            if lanes[i].lane_id not in links[prv]:
                links[prv].append(lanes[i].lane_id)
        junctions.append(MultiPoint(np.concatenate(pts)).convex_hull)
    preds: dict[str, list[str]] = {}
    for lid, succs in links.items():
        for succ in succs:
            preds.setdefault(succ, []).append(lid)
    fillers = []
    for ln in lanes:
        for succ in links[ln.lane_id]:
            hull = MultiPoint(
                np.concatenate([_end_piece(ln, True), _end_piece(lanes[index[succ]], False)])
            ).convex_hull
            fillers.append(hull)
            if len(ln.successors) > 1 or len(links[ln.lane_id]) > 1 or len(preds.get(succ, [])) > 1:
                junctions.append(hull)
    drivable = shapely.unary_union([geometry.drivable, *polys, *fillers]).buffer(0.01)
    shapely.prepare(drivable)
    junction_area = shapely.unary_union(junctions) if junctions else Polygon()
    shapely.prepare(junction_area)
    for p in polys:
        shapely.prepare(p)
    route_blocks = []
    for lid in route_lanes:
        b = _block(lid)
        if b not in route_blocks:
            route_blocks.append(b)
    on_route = np.array([_block(ln.lane_id) in route_blocks for ln in lanes], dtype=bool)
    if not on_route.any():
        raise ValueError("none of the route lanes is in the road geometry")
    return ScoringMap(lanes, polys, on_route, drivable, junction_area, index, route_blocks, lane_paths=paths,
                      successors=links)


_MAP_CACHE: dict[tuple[int, tuple[str, ...]], tuple[RoadGeometry, ScoringMap]] = {}


def map_for(geometry: RoadGeometry, route_lanes: list[str]) -> ScoringMap:
    """`build_map`, cached per (geometry object, route): every scene of an episode shares one map."""
    key = (id(geometry), tuple(route_lanes))
    hit = _MAP_CACHE.get(key)
    if hit is not None and hit[0] is geometry:
        return hit[1]
    if len(_MAP_CACHE) > 32:
        _MAP_CACHE.clear()
    smap = build_map(geometry, route_lanes)
    _MAP_CACHE[key] = (geometry, smap)
    return smap


def _lane_heading_at(path: Polyline, xy: np.ndarray) -> tuple[float, float]:
    """(distance to centreline, heading of the nearest centreline segment) at a point."""
    seg, _, dist = path.nearest(xy)
    return float(dist[0]), float(path.seg_heading[seg[0]])


def route_centerline(smap: ScoringMap, pose: np.ndarray) -> tuple[np.ndarray, float]:
    """PDM-Closed's centreline (ref. 5): start on the best on-route lane, follow on-route successors.

    Returns the (K, 2) polyline and the starting lane's speed limit.
    """
    path, limit = route_centerline_path(smap, pose)
    return path.xy, limit


def route_centerline_path(smap: ScoringMap, pose: np.ndarray) -> tuple[Polyline, float]:
    """`route_centerline` as a Polyline; the chain of lanes it follows is built once per map and start lane."""
    xy = np.asarray(pose[:2], np.float64)[None]
    inside = smap.lanes_containing(xy)[:, 0]
    best, best_key = -1, (np.inf, np.inf)
    for i in np.flatnonzero(smap.on_route):
        dist, heading = _lane_heading_at(smap.lane_paths[i], xy)
        herr = abs(float((heading - pose[2] + np.pi) % (2 * np.pi) - np.pi))
        # lanes containing the point first (smallest heading error), then the nearest one
        key = (0.0, herr) if inside[i] else (1.0, dist + 5.0 * herr)
        if key < best_key:
            best, best_key = i, key
    if best < 0:
        raise ValueError("no on-route lane to build the centreline from")
    best = int(best)
    key = ("centerline", best)
    hit = smap.cache.get(key)
    if hit is None:
        hit = smap.cache[key] = Polyline(_chain_line(smap, best))
    return hit, float(smap.lanes[best].speed_limit_mps)  # type: ignore[return-value]


def _chain_line(smap: ScoringMap, best: int) -> np.ndarray:
    """The start lane `best` followed by on-route successors (route order) up to CENTERLINE_MIN_LENGTH_M."""
    chain = [best]
    length = smap.lane_paths[best].length
    while length < CENTERLINE_MIN_LENGTH_M:
        succs = [smap.lane_index[s] for s in smap.successors[smap.lanes[chain[-1]].lane_id] if s in smap.lane_index]
        succs = [s for s in succs if s not in chain]
        if not succs:
            break
        on = [s for s in succs if smap.on_route[s]]
        pick = (on or succs)[0]
        if len(on) > 1:  # prefer the roadblock the route names next
            order = {b: k for k, b in enumerate(smap.route_blocks)}
            pick = min(on, key=lambda s: order.get(_block(smap.lanes[s].lane_id), 1 << 30))
        chain.append(pick)
        length += smap.lane_paths[pick].length
    pts = [smap.lanes[chain[0]].centerline]
    for i in chain[1:]:
        c = smap.lanes[i].centerline
        if np.linalg.norm(c[0] - pts[-1][-1]) < 1e-6:
            c = c[1:]
        pts.append(c)
    return np.concatenate(pts, axis=0)


def log_state(ego_row: np.ndarray) -> np.ndarray:
    """One log row (EGO_FIELDS) -> an 11-state as NAVSIM builds it: steering and yaw rates zeroed."""
    s = np.zeros(STATE_DIM)
    s[X], s[Y], s[HEADING] = ego_row[0], ego_row[1], ego_row[2]
    s[VX] = ego_row[3]
    s[AX] = ego_row[4]
    s[AY] = ego_row[3] * ego_row[5]  # logged lateral acceleration: v * yaw_rate
    return s


def interpolated_history(rows: np.ndarray) -> np.ndarray:
    """HC's history as NAVSIM builds it (metrics ref. 3.5) from (16, 11) 10 Hz states at t = -1.5 .. 0 s.

    NAVSIM keeps the past ego states at 2 Hz (-1.5, -1.0, -0.5, 0.0 s) and interpolates them linearly
    (heading unwrapped) at 0.1 s, dropping the last sample: 14 states t = -1.5 .. -0.2 s, with yaw rate,
    yaw acceleration and steering lost (0). Using the raw 10 Hz log instead fed the comfort filters the
    finite-difference noise of the logged acceleration and yaw rate.
    """
    rows = np.asarray(rows, np.float64)
    if rows.shape != (HISTORY_STEPS + 1, STATE_DIM):
        raise ValueError(f"history needs ({HISTORY_STEPS + 1}, {STATE_DIM}) states, got {rows.shape}")
    knots = rows[::EXPERT_STRIDE]  # t = -1.5, -1.0, -0.5, 0.0
    t_knots = np.arange(knots.shape[0]) * EXPERT_STRIDE
    t = np.arange(HISTORY_STEPS - 1, dtype=np.float64)  # 0.1 s units from -1.5 s: -1.5 .. -0.2
    out = np.zeros((t.size, STATE_DIM))
    for col in (X, Y, VX, VY, AX, AY):
        out[:, col] = np.interp(t, t_knots, knots[:, col])
    out[:, HEADING] = wrap_angle(np.interp(t, t_knots, np.unwrap(knots[:, HEADING])))
    return out


@dataclass
class ScoringScene:
    """One scored sample: the metric cache of NAVSIM for our world (everything in the world frame)."""

    initial_state: np.ndarray  # (11,) box-centre state (simulate_plans converts it to the rear axle)
    ego: EgoParams
    agents: np.ndarray  # (FUTURE_FRAMES, N, 6) AGENT_FIELDS, NaN where absent, t = 0 .. 5 s
    agent_ids: np.ndarray  # (N,)
    agent_stopped: np.ndarray  # (N,) bool, from each agent's first appearance
    map: ScoringMap
    centerline: np.ndarray  # (K, 2)
    speed_limit_mps: float
    history: np.ndarray | None = None  # (14, 11) ego states t = -1.5 .. -0.2 s for HC (`interpolated_history`)
    prev_state: np.ndarray | None = None  # (11,) logged ego state 0.5 s earlier, to simulate the previous plan
    expert_poses: np.ndarray | None = None  # (8, 3) logged future in the ego frame (human filter, calibration)
    synthetic: bool = False  # stage-2 scenes: no human filter
    mode: ScoringMode = WORLD_SCORING  # the world's adaptations or upstream-exact options
    meta: dict[str, object] = field(default_factory=dict)
    cache: dict[str, object] = field(default_factory=dict, repr=False)
    centerline_path: Polyline | None = field(default=None, repr=False)  # built from `centerline` when None

    def __post_init__(self) -> None:
        if self.centerline_path is None or self.centerline_path.xy is not self.centerline:
            self.centerline_path = Polyline(self.centerline)

    @property
    def path(self) -> Polyline:
        """The centreline as a Polyline (EP, LK and the reference project onto it)."""
        assert self.centerline_path is not None
        return self.centerline_path

    @property
    def pose(self) -> np.ndarray:
        return self.initial_state[:3]

    def to_ego(self, world_poses: np.ndarray) -> np.ndarray:
        """World poses -> this scene's ego frame."""
        return absolute_to_relative(self.pose, np.asarray(world_poses, np.float64))


def _agents_window(log: EpisodeLog, step: int) -> np.ndarray:
    n = log.agents.shape[1]
    out = np.full((FUTURE_FRAMES, n, log.agents.shape[2]), np.nan)
    stop = min(step + FUTURE_FRAMES, log.n_steps)
    out[: stop - step] = log.agents[step:stop]
    return out


def remove_overlapping(agents: np.ndarray, ego_state: np.ndarray, ego: EgoParams) -> np.ndarray:
    """Non-reactive policy: an agent overlapping the ego at t = 0 is removed from every frame.

    `ego_state` is the scene's box-centre state (its footprint is the box around it).
    """
    if agents.shape[1] == 0:
        return agents
    ego_c = box_corners(center_to_rear_axle(np.asarray(ego_state)[None, None], ego), ego)  # (1, 1, 4, 2)
    ag_c = agent_corners(agents[:1])  # (1, N, 4, 2)
    hit = boxes_overlap(ego_c[:, :, None], ag_c[None])[0, 0]  # (N,)
    agents = agents.copy()
    agents[:, hit] = np.nan
    return agents


def agent_corners(agents: np.ndarray) -> np.ndarray:
    """(..., 6) agent rows -> (..., 4, 2) box corners FL, RL, RR, FR (NaN rows stay NaN)."""
    c, s = np.cos(agents[..., 2]), np.sin(agents[..., 2])
    hl, hw = agents[..., 4] / 2, agents[..., 5] / 2
    lx = np.stack([hl, -hl, -hl, hl], axis=-1)
    ly = np.stack([hw, hw, -hw, -hw], axis=-1)
    xs = agents[..., 0, None] + c[..., None] * lx - s[..., None] * ly
    ys = agents[..., 1, None] + s[..., None] * lx + c[..., None] * ly
    return np.stack([xs, ys], axis=-1)


def first_appearance_stopped(agents: np.ndarray) -> np.ndarray:
    """NAVSIM quirk 4: whether an object is 'stopped' is decided at its first appearance in the window."""
    present = ~np.isnan(agents[..., 0])
    first = np.argmax(present, axis=0)
    speed = agents[first, np.arange(agents.shape[1]), 3]
    return np.where(present.any(axis=0), np.abs(np.nan_to_num(speed, nan=0.0)) <= 0.05, False)


def scene_from_log(log: EpisodeLog, step: int, mode: str | ScoringMode | None = None) -> ScoringScene:
    """The scoring scene of `log` at 10 Hz step `step` (the ego frame of that step is the plan's frame); `mode`
    (scoring_mode) picks the world's adaptations (default) or upstream-exact options."""
    if not 0 <= step < log.n_steps:
        raise ValueError(f"step {step} outside the log's 0..{log.n_steps - 1}")
    mode = scoring_mode(mode)
    box = PACIFICA_BOX_M if mode.pacifica_box else (float(log.ego_length_m), float(log.ego_width_m))
    ego = ego_params(*box)
    state0 = log_state(log.ego[step])
    smap = map_for(log.geometry, list(log.route_lanes))
    path, limit = route_centerline_path(smap, state0[:3])
    agents = remove_overlapping(_agents_window(log, step), state0, ego)
    history = None
    if step >= HISTORY_STEPS:
        history = interpolated_history(np.stack([log_state(r) for r in log.ego[step - HISTORY_STEPS : step + 1]]))
    prev = log_state(log.ego[step - EXPERT_STRIDE]) if step >= EXPERT_STRIDE else None
    expert = None
    last = step + 8 * EXPERT_STRIDE
    if last < log.n_steps:
        fut = log.ego[step + EXPERT_STRIDE : last + 1 : EXPERT_STRIDE, :3]
        expert = absolute_to_relative(state0[:3], fut)
    return ScoringScene(
        initial_state=state0,
        ego=ego,
        agents=agents,
        agent_ids=np.asarray(log.agent_ids),
        agent_stopped=first_appearance_stopped(agents),
        map=smap,
        centerline=path.xy,
        centerline_path=path,
        speed_limit_mps=limit,
        history=history,
        prev_state=prev,
        expert_poses=expert,
        meta={"scenario": log.scenario, "seed": log.seed, "split": log.split, "step": step},
        mode=mode,
    )
