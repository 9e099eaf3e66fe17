"""Road geometry from a highway-env road network, converted once into the NAVSIM frame (x, -y).

highway-env knows lanes only as analytic curves; the sensors and the scorer need polylines and a drivable
polygon. The drivable area is the union of lane strips *closed* morphologically (buffer out, buffer in) so
that the notches at lane seams (roundabout entries, ramp joins) are filled and an expert that follows the
lanes is never "off-road" there. Building is cached per road layout because highway lanes are 10 km long.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np
import shapely
from highway_env.road.lane import AbstractLane, LineType
from highway_env.road.road import LaneIndex, RoadNetwork

from schemas.world_types import Lane, RoadGeometry

SAMPLE_STEP_M = 1.0  # centreline spacing (contract: <= 1 m)
SEAM_CLOSING_M = 2.0  # radius of the morphological closing that fills junction seams
DEAD_END_EXTENSION_M = 10.0  # open road ends (map edge) are prolonged so a car there is still on the road
SUCCESSOR_TOL_M = 1.0  # a lane continues into another if its end is this close to the other's start
JUNCTION_REACH_M = 10.0  # how far along the lanes meeting at a split/join node the junction filler reaches
CONNECT_GAP_M = 0.3  # consecutive route lanes further apart than this (or at an angle) get a smooth connector
CONNECT_ANGLE_RAD = 0.05
CONNECTOR_REACH_M = 8.0  # how much of each lane the connector replaces
_DEFAULT_SPEED_LIMIT = 30.0

_GEOMETRY_CACHE: dict[str, RoadGeometry] = {}


def lane_id_str(index: LaneIndex) -> str:
    """highway-env lane index (from, to, i) -> "from:to:i"."""
    return f"{index[0]}:{index[1]}:{index[2]}"


def to_navsim(xy: np.ndarray) -> np.ndarray:
    """highway-env (x, y-down) points -> NAVSIM (x, y-left)."""
    out = np.array(xy, dtype=np.float64, copy=True)
    out[..., 1] *= -1.0
    return out


def _stations(length: float, step: float = SAMPLE_STEP_M) -> np.ndarray:
    n = max(2, int(np.ceil(length / step)) + 1)
    return np.linspace(0.0, float(length), n)


def sample_lane(lane: AbstractLane, lateral: float = 0.0, step: float = SAMPLE_STEP_M) -> np.ndarray:
    """Points along a lane at a lateral offset (sim frame), at most `step` metres apart."""
    return np.array([lane.position(float(s), lateral) for s in _stations(lane.length, step)], dtype=np.float64)


def lane_successors(net: RoadNetwork) -> dict[LaneIndex, list[LaneIndex]]:
    """For every lane, the lanes of the next roads whose start meets its end (within SUCCESSOR_TOL_M).

    If none meets it (a lane that ends, e.g. a merge ramp's acceleration lane) the list is empty.
    """
    result: dict[LaneIndex, list[LaneIndex]] = {}
    for _from, tos in net.graph.items():
        for _to, lanes in tos.items():
            for i, lane in enumerate(lanes):
                end = lane.position(lane.length, 0.0)
                succ: list[LaneIndex] = []
                for nxt, nlanes in net.graph.get(_to, {}).items():
                    for j, nlane in enumerate(nlanes):
                        if np.linalg.norm(nlane.position(0.0, 0.0) - end) <= SUCCESSOR_TOL_M:
                            succ.append((_to, nxt, j))
                result[(_from, _to, i)] = succ
    return result


def _layout_key(net: RoadNetwork) -> str:
    """A hash of every lane's analytic definition, so equal layouts share one cached geometry."""
    h = hashlib.sha1()
    for _from, tos in net.graph.items():
        for _to, lanes in tos.items():
            for i, lane in enumerate(lanes):
                start = lane.position(0.0, 0.0)
                mid = lane.position(lane.length / 2, 0.0)
                h.update(f"{_from}|{_to}|{i}|{type(lane).__name__}|{lane.length:.4f}|".encode())
                h.update(np.round(np.concatenate([start, mid]), 4).tobytes())
    return h.hexdigest()


def road_geometry(road_or_net: object, use_cache: bool = True) -> RoadGeometry:
    """RoadGeometry (NAVSIM frame) of a highway-env Road or RoadNetwork; cached per layout."""
    net = getattr(road_or_net, "network", road_or_net)
    if not isinstance(net, RoadNetwork):
        raise ValueError(f"road_geometry needs a highway-env Road or RoadNetwork, got {type(road_or_net).__name__}")
    key = _layout_key(net)
    if use_cache and key in _GEOMETRY_CACHE:
        return _GEOMETRY_CACHE[key]
    geom = _build_geometry(net)
    if use_cache:
        _GEOMETRY_CACHE[key] = geom
    return geom


def _build_geometry(net: RoadNetwork) -> RoadGeometry:
    successors = lane_successors(net)
    lanes: list[Lane] = []
    strips = []
    edge_candidates: list[tuple[np.ndarray, int]] = []
    for _from, tos in net.graph.items():
        for _to, hlanes in tos.items():
            for i, lane in enumerate(hlanes):
                index = (_from, _to, i)
                width = float(lane.width_at(0.0))
                centre = sample_lane(lane)
                left = sample_lane(lane, -width / 2)  # sim lateral -w/2 (line_types[0] side)
                right = sample_lane(lane, +width / 2)
                has_pred = any(index in succ for succ in successors.values())
                if not has_pred:  # the road starts at the map edge: it continues "off-map"
                    left, right = _extend(left, lane, 0.0, -1), _extend(right, lane, 0.0, -1)
                if not successors[index]:
                    left, right = _extend(left, lane, lane.length, +1), _extend(right, lane, lane.length, +1)
                ring = np.vstack([left, right[::-1]])
                strips.append(shapely.Polygon(to_navsim(ring)).buffer(0))
                for edge, line_type in ((left, lane.line_types[0]), (right, lane.line_types[1])):
                    if line_type != LineType.NONE:
                        edge_candidates.append((to_navsim(edge), int(line_type)))
                speed = lane.speed_limit if lane.speed_limit is not None else _DEFAULT_SPEED_LIMIT
                lanes.append(
                    Lane(
                        lane_id=lane_id_str(index),
                        centerline=to_navsim(centre),
                        width_m=width,
                        successors=[lane_id_str(s) for s in successors[index]],
                        speed_limit_mps=float(speed),
                    )
                )
    union = shapely.union_all(strips + _junction_fillers(net))
    drivable = union.buffer(SEAM_CLOSING_M, join_style="mitre").buffer(-SEAM_CLOSING_M, join_style="mitre")
    drivable = shapely.union(drivable, union)  # closing never removes lane area; keep exact strips
    drivable = shapely.make_valid(drivable)
    boundaries = _road_edges(drivable) + _separators(edge_candidates, drivable)
    return RoadGeometry(lanes=lanes, drivable=drivable, boundaries=boundaries)


def _strip(lane: AbstractLane, s0: float, s1: float) -> shapely.Polygon:
    """The lane's strip between stations s0 and s1 (NAVSIM frame)."""
    st = np.linspace(s0, s1, max(2, int(np.ceil((s1 - s0) / SAMPLE_STEP_M)) + 1))
    w = float(lane.width_at(0.0))
    left = np.array([lane.position(float(s), -w / 2) for s in st])
    right = np.array([lane.position(float(s), w / 2) for s in st])
    return shapely.Polygon(to_navsim(np.vstack([left, right[::-1]]))).buffer(0)


def _junction_fillers(net: RoadNetwork) -> list[shapely.Geometry]:
    """Convex hulls over the lane ends at every node where roads split or join (the junction box).

    The union of lane strips leaves wedge-shaped holes where lanes diverge or converge (intersection box,
    roundabout entries/exits, ramp gores); the hull of the first / last JUNCTION_REACH_M of the lanes that
    meet at a node covers them without reaching far into islands.
    """
    incoming: dict[str, list[AbstractLane]] = {}
    for _from, tos in net.graph.items():
        for _to, lanes in tos.items():
            incoming.setdefault(_to, []).extend(lanes)
    n_in_roads = {node: sum(1 for f in net.graph if node in net.graph[f]) for node in incoming}
    fillers = []
    for tos in net.graph.values():
        if len(tos) >= 2:
            parts = [_strip(ln, 0.0, min(ln.length, JUNCTION_REACH_M)) for lanes in tos.values() for ln in lanes]
            fillers.append(shapely.union_all(parts).convex_hull)
    for node, lanes in incoming.items():
        if n_in_roads[node] >= 2:
            parts = [_strip(ln, max(0.0, ln.length - JUNCTION_REACH_M), ln.length) for ln in lanes]
            fillers.append(shapely.union_all(parts).convex_hull)
    return fillers


def _extend(edge: np.ndarray, lane: AbstractLane, s: float, direction: int) -> np.ndarray:
    """Prolong a lane edge straight past an open road end by DEAD_END_EXTENSION_M (sim frame)."""
    h = lane.heading_at(s)
    d = direction * DEAD_END_EXTENSION_M * np.array([np.cos(h), np.sin(h)])
    return np.vstack([edge[0] + d, edge]) if direction < 0 else np.vstack([edge, edge[-1] + d])


def _road_edges(drivable: shapely.Geometry) -> list[np.ndarray]:
    """Exterior and hole rings of the drivable area: the true road edges."""
    polys = getattr(drivable, "geoms", [drivable])
    edges: list[np.ndarray] = []
    for poly in polys:
        if not isinstance(poly, shapely.Polygon) or poly.is_empty:
            continue
        for ring in [poly.exterior, *poly.interiors]:
            edges.append(np.asarray(ring.coords, dtype=np.float64))
    return edges


def _separators(candidates: list[tuple[np.ndarray, int]], drivable: shapely.Geometry) -> list[np.ndarray]:
    """Painted lane lines that lie inside the road (not on its edge), each once."""
    outline = drivable.boundary
    shapely.prepare(outline)
    seen: set[tuple[float, float, float, float]] = set()
    out: list[np.ndarray] = []
    for line, _kind in candidates:
        probes = line[[len(line) // 4, len(line) // 2, (3 * len(line)) // 4]]
        dist = shapely.distance(outline, shapely.points(probes))
        if np.sum(dist > 0.3) < 2:
            continue  # lies on the road edge, already drawn
        a, b = np.round(line[0], 1), np.round(line[-1], 1)
        key = tuple(np.concatenate([a, b]).tolist()) if tuple(a) <= tuple(b) else tuple(np.concatenate([b, a]).tolist())
        if key in seen:
            continue
        seen.add(key)
        out.append(line)
    return out


@dataclass
class RoutePath:
    """The ego's route as a dense polyline in the *sim* frame, with arc length, heading and curvature.

    Used by the expert (speed for curves, progress) and, converted, as EpisodeLog.route_centerline.
    """

    lanes: list[LaneIndex]
    xy: np.ndarray  # (M, 2) sim frame
    s: np.ndarray  # (M,) arc length from the route start
    heading: np.ndarray  # (M,) sim frame, unwrapped
    curvature: np.ndarray  # (M,) 1/m, smoothed, sim sign
    seams: np.ndarray  # (len(lanes) - 1,) arc length where each lane hands over to the next (connector start)

    def project(self, xy: np.ndarray, hint: int = 0, window: int = 400) -> int:
        """Index of the nearest route point, searched forward from `hint` (routes may loop or fold)."""
        lo = max(0, hint - 20)
        hi = min(len(self.xy), hint + window)
        d = np.sum((self.xy[lo:hi] - np.asarray(xy)[None, :2]) ** 2, axis=1)
        return lo + int(np.argmin(d))


def _densify(xy: np.ndarray, heading: np.ndarray, step: float = SAMPLE_STEP_M) -> tuple[np.ndarray, np.ndarray]:
    """Insert points on segments longer than `step` (lane seams are not always exactly continuous)."""
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    n_sub = np.maximum(1, np.ceil(seg / step - 1e-9).astype(int))
    if np.all(n_sub == 1):
        return xy, heading
    out_xy, out_h = [xy[:1]], [heading[:1]]
    for i, n in enumerate(n_sub):
        f = (np.arange(1, n + 1) / n)[:, None]
        out_xy.append(xy[i] + f * (xy[i + 1] - xy[i]))
        out_h.append(heading[i] + f[:, 0] * (heading[i + 1] - heading[i]))
    return np.vstack(out_xy), np.concatenate(out_h)


def _connector(p0: np.ndarray, h0: float, p1: np.ndarray, h1: float, step: float = SAMPLE_STEP_M
               ) -> tuple[np.ndarray, np.ndarray]:
    """Cubic Hermite curve from pose (p0, h0) to (p1, h1), tangent length = chord: points and headings.

    Excludes both end points (they belong to the lanes on either side)."""
    chord = float(np.linalg.norm(p1 - p0))
    t0 = chord * np.array([np.cos(h0), np.sin(h0)])
    t1 = chord * np.array([np.cos(h1), np.sin(h1)])
    n = max(2, int(np.ceil(chord / step)))
    u = (np.arange(1, n) / n)[:, None]
    pos = ((2 * u**3 - 3 * u**2 + 1) * p0 + (u**3 - 2 * u**2 + u) * t0
           + (-2 * u**3 + 3 * u**2) * p1 + (u**3 - u**2) * t1)
    vel = ((6 * u**2 - 6 * u) * p0 + (3 * u**2 - 4 * u + 1) * t0
           + (-6 * u**2 + 6 * u) * p1 + (3 * u**2 - 2 * u) * t1)
    return pos, np.arctan2(vel[:, 1], vel[:, 0])


def route_path(net: RoadNetwork, lanes: list[LaneIndex]) -> RoutePath:
    """Concatenate the route lanes' centrelines into one RoutePath.

    Where consecutive lanes do not meet (highway-env's roundabout entries and exits end metres from the
    ring lane they feed, at an angle of ~0.8 rad), the last / first CONNECTOR_REACH_M of the two lanes are
    replaced by a smooth cubic connector: the line a driver takes, inside the junction filler of the
    drivable area. Without it the route has a kink of curvature ~0.12 1/m there, the expert steers through
    it at walking pace and no tracker can follow its swing.
    """
    if not lanes:
        raise ValueError("route_path needs at least one lane")
    objs = [net.get_lane(i) for i in lanes]
    cut_end = [0.0] * len(objs)  # metres trimmed from each lane's end / start for a connector
    cut_start = [0.0] * len(objs)
    for i in range(len(objs) - 1):
        a, b = objs[i], objs[i + 1]
        gap = float(np.linalg.norm(a.position(a.length, 0.0) - b.position(0.0, 0.0)))
        jump = abs(float(np.angle(np.exp(1j * (b.heading_at(0.0) - a.heading_at(a.length))))))
        if gap > CONNECT_GAP_M or jump > CONNECT_ANGLE_RAD:
            cut_end[i] = min(CONNECTOR_REACH_M, 0.4 * a.length)
            cut_start[i + 1] = min(CONNECTOR_REACH_M, 0.4 * b.length)
    pts: list[np.ndarray] = []
    heads: list[np.ndarray] = []
    seam_points: list[int] = []  # index (into the concatenation) where lane i + 1 takes over
    n_pts = 0
    for i, lane in enumerate(objs):
        s_lo, s_hi = cut_start[i], lane.length - cut_end[i]
        st = s_lo + _stations(s_hi - s_lo)
        p = np.array([lane.position(float(s), 0.0) for s in st])
        h = np.array([lane.heading_at(float(s)) for s in st])
        if i > 0:
            if cut_start[i] > 0.0:
                prev = objs[i - 1]
                s_end = prev.length - cut_end[i - 1]
                cp, ch = _connector(prev.position(s_end, 0.0), prev.heading_at(s_end), p[0], h[0])
                seam_points.append(n_pts - 1)  # the connector starts where the previous lane was cut
                p, h = np.vstack([cp, p]), np.concatenate([ch, h])
            else:
                seam_points.append(n_pts - 1)
                p, h = p[1:], h[1:]
        pts.append(p)
        heads.append(h)
        n_pts += len(p)
    xy_raw = np.vstack(pts)
    heading_raw = np.unwrap(np.concatenate(heads))
    s_raw = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy_raw, axis=0), axis=1))])
    xy, heading = _densify(xy_raw, heading_raw)
    seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    ds = np.maximum(np.gradient(s), 1e-3)
    kappa = np.gradient(heading) / ds
    kernel = np.ones(7) / 7.0
    kappa = np.convolve(np.pad(kappa, 3, mode="edge"), kernel, mode="valid")
    seams = s_raw[np.asarray(seam_points, dtype=int)] if seam_points else np.zeros(0)
    return RoutePath(lanes=list(lanes), xy=xy, s=s, heading=heading, curvature=kappa, seams=seams)


TURN_CURVATURE = 0.004  # 1/m: route points bending more than this (R < 250 m) belong to a turn
TURN_MERGE_GAP_M = 12.0  # turns closer than this are one manoeuvre (a roundabout: entry, ring, exit)
TURN_ANGLE_RAD = 0.35  # net heading change that names a turn left / right (else straight)


def route_turns(path: RoutePath) -> list[tuple[float, float, str]]:
    """The route's manoeuvres as (s_start, s_end, "left" | "straight" | "right"), NAVSIM sign.

    A manoeuvre is a maximal run of curved route points (gaps under TURN_MERGE_GAP_M joined), named by its
    *net* heading change: a roundabout's right-left-right wiggle nets to the exit it takes, an exit ramp's
    diverge to "right", a straight crossing of an intersection to nothing at all.
    """
    curved = np.abs(path.curvature) > TURN_CURVATURE
    runs: list[list[int]] = []
    for i in np.flatnonzero(curved):
        if runs and path.s[i] - path.s[runs[-1][1]] <= TURN_MERGE_GAP_M:
            runs[-1][1] = int(i)
        else:
            runs.append([int(i), int(i)])
    out: list[tuple[float, float, str]] = []
    for a, b in runs:
        turn = -float(path.heading[b] - path.heading[a])  # sim headings are clockwise: flip to NAVSIM
        name = "left" if turn > TURN_ANGLE_RAD else "right" if turn < -TURN_ANGLE_RAD else "straight"
        out.append((float(path.s[a]), float(path.s[b]), name))
    return out
