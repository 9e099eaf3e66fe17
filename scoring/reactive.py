"""NAVSIM v2's reactive traffic (metrics ref. 1.4): vehicles driven by IDM against each scored plan.

Upstream (`navsim_IDM_traffic_agents.py` on nuPlan's `IDMAgentManager`) builds one IDM agent per vehicle present
at t = 0 on the lane graph, and propagates it at 10 Hz (forward Euler) for the 4 s horizon behind the nearest
object in its path corridor: the simulated ego box of the plan being scored or another IDM agent. The scorer
then replaces the log's vehicles by these rollouts for every metric (NC, TTC, and through them EP's
reference). Here each vehicle follows its own logged path instead of a lane-graph route (the world's logs are
the only "map rail" that says where a vehicle was going; see docs/world.md for the remaining differences):
the polyline of its logged positions every 0.5 s (NAVSIM's 2 Hz annotations) from t = 0, extended straight
past its last logged pose so that the path to go stays longer than upstream's minimum route length.

`reactive_agents` returns (B, FUTURE_FRAMES, N, 6) agent rows for B plans, the scene's column layout, so the
metrics read them exactly like the replayed agents.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scoring.overlap import boxes_overlap
from scoring.scene import ScoringScene, agent_corners
from scoring.tracker import HEADING, SIM_DT_S, SIM_STEPS, VX, VY, X, Y, box_corners, wrap_angle

# NAVSIM's reactive policy (traffic_agents_policy/reactive.yaml on nuPlan's IDMPolicy)
IDM_TARGET_VELOCITY_MPS = 10.0  # used only where the vehicle's lane has no speed limit (as upstream)
IDM_MIN_GAP_M = 1.0
IDM_HEADWAY_S = 1.5
IDM_ACCEL_MAX = 1.0
IDM_DECEL_MAX = 2.0
IDM_EXPONENT = 4  # nuPlan's IDMPolicy (PDM-Closed's own IDM uses 10)
RADIUS_M = 100.0  # agents farther than this from the ego are dropped, for good (nuPlan's range filter)
SNAP_THRESHOLD_M = 3.0  # farther than this from every lane centreline: not simulated, kept where it is at t = 0
MIN_PATH_LENGTH_M = 20.0  # nuPlan extends an agent's route while less than this + v0 * T is left to go
KNOT_STRIDE = 5  # path knots every 0.5 s of the 10 Hz log
MIN_KNOT_SPACING_M = 0.01


@dataclass
class ReactiveSetup:
    """What the IDM rollout needs about a scene, built once per scene: paths, sizes, speeds, who is simulated."""

    cols: np.ndarray  # (A,) scene agent columns simulated by IDM
    static_cols: np.ndarray  # (S,) columns kept open-loop at their t = 0 pose (off every lane)
    knots: np.ndarray  # (A, M, 2) padded path knots
    knot_s: np.ndarray  # (A, M) arc length at each knot (padded with the path length)
    knot_heading: np.ndarray  # (A, M) unwrapped heading at each knot
    n_seg: np.ndarray  # (A,) real segments per path
    length_path: np.ndarray  # (A,)
    v_init: np.ndarray  # (A,) speed at t = 0
    v_target: np.ndarray  # (A,) IDM target speed: the lane's limit, else IDM_TARGET_VELOCITY_MPS
    length: np.ndarray  # (A,) box length
    width: np.ndarray  # (A,) box width

    def __post_init__(self) -> None:
        self.seg_dx = np.diff(self.knots[..., 0], axis=1)  # (A, M - 1)
        self.seg_dy = np.diff(self.knots[..., 1], axis=1)
        len2 = self.seg_dx**2 + self.seg_dy**2
        self.seg_len = np.sqrt(len2)
        self.seg_inv_len2 = np.where(len2 > 0, 1.0 / np.maximum(len2, 1e-300), 0.0)


def _path(rows: np.ndarray, v_target: float) -> tuple[np.ndarray, np.ndarray]:
    """Knots (K, 2) and unwrapped headings (K,) of one vehicle's logged path from t = 0, extended straight."""
    present = ~np.isnan(rows[:, 0])
    last = int(np.argmin(present)) if not present.all() else rows.shape[0]  # first absent frame after t = 0
    idx = np.unique(np.concatenate([np.arange(0, last, KNOT_STRIDE), [last - 1]]))
    pts, heads = [rows[0, :2]], [float(rows[0, 2])]
    for i in idx[1:]:
        if np.linalg.norm(rows[i, :2] - pts[-1]) >= MIN_KNOT_SPACING_M:
            pts.append(rows[i, :2])
            heads.append(float(rows[i, 2]))
    h_end = heads[-1]
    # beyond the log: straight on, far enough that the path to go never drops under upstream's minimum
    reach = MIN_PATH_LENGTH_M + v_target * IDM_HEADWAY_S + (max(v_target, abs(float(rows[0, 3]))) + 1.0) * (
        rows.shape[0] * SIM_DT_S)
    pts.append(pts[-1] + reach * np.array([np.cos(h_end), np.sin(h_end)]))
    heads.append(h_end)
    return np.asarray(pts, np.float64), np.unwrap(np.asarray(heads, np.float64))


def reactive_setup(scene: ScoringScene) -> ReactiveSetup:
    """The IDM agents of a scene (cached): every vehicle present at t = 0 within the radius, on a lane and not
    overlapping one taken before it (upstream's builder order); off-lane ones stay put as open-loop objects."""
    hit = scene.cache.get("reactive_setup")
    if hit is not None:
        return hit  # type: ignore[return-value]
    now = scene.agents[0]
    ego_xy = scene.initial_state[:2]
    present = ~np.isnan(now[:, 0]) & (np.hypot(now[:, 0] - ego_xy[0], now[:, 1] - ego_xy[1]) <= RADIUS_M)
    cand = np.flatnonzero(present)
    cols, static, paths, heads, targets = [], [], [], [], []
    lane_dist = np.full((len(scene.map.lanes), cand.size), np.inf)
    for li, lp in enumerate(scene.map.lane_paths):
        if cand.size:
            lane_dist[li] = lp.distance(now[cand, :2])
    corners = agent_corners(now)
    for k, col in enumerate(cand):
        li = int(np.argmin(lane_dist[:, k]))
        if lane_dist[li, k] > SNAP_THRESHOLD_M:
            static.append(col)
            continue
        if cols and boxes_overlap(corners[col][None], corners[np.array(cols)]).any():
            continue  # upstream skips a vehicle whose box hits one already built (it vanishes after t = 0)
        limit = float(scene.map.lanes[li].speed_limit_mps)
        target = limit if limit > 0 else IDM_TARGET_VELOCITY_MPS
        pts, hd = _path(scene.agents[:, col], target)
        cols.append(col)
        paths.append(pts)
        heads.append(hd)
        targets.append(target)
    a = len(cols)
    m = max((len(p) for p in paths), default=2)
    knots = np.zeros((a, m, 2))
    knot_s = np.zeros((a, m))
    knot_h = np.zeros((a, m))
    n_seg = np.zeros(a, np.int64)
    for i, (p, h) in enumerate(zip(paths, heads, strict=True)):
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))])
        knots[i, : len(p)], knots[i, len(p):] = p, p[-1]
        knot_s[i, : len(p)], knot_s[i, len(p):] = s, s[-1]
        knot_h[i, : len(p)], knot_h[i, len(p):] = h, h[-1]
        n_seg[i] = len(p) - 1
    idx = np.asarray(cols, np.int64)
    setup = ReactiveSetup(
        cols=idx, static_cols=np.asarray(static, np.int64), knots=knots, knot_s=knot_s, knot_heading=knot_h,
        n_seg=n_seg, length_path=knot_s[:, -1].copy(), v_init=np.abs(now[idx, 3]), v_target=np.asarray(targets),
        length=now[idx, 4].copy(), width=now[idx, 5].copy(),
    )
    scene.cache["reactive_setup"] = setup
    return setup


def _poses_at(setup: ReactiveSetup, progress: np.ndarray) -> np.ndarray:
    """(B, A) arc lengths -> (B, A, 3) poses on each agent's path (heading interpolated between knots)."""
    p = np.clip(progress, 0.0, setup.length_path[None])
    seg = np.minimum((setup.knot_s[None, :, 1:] < p[..., None]).sum(-1), setup.n_seg[None] - 1)  # (B, A)
    ai = np.broadcast_to(np.arange(p.shape[1])[None], p.shape)
    s0, s1 = setup.knot_s[ai, seg], setup.knot_s[ai, seg + 1]
    frac = np.clip((p - s0) / np.maximum(s1 - s0, 1e-12), 0.0, 1.0)
    a, b = setup.knots[ai, seg], setup.knots[ai, seg + 1]
    xy = a + frac[..., None] * (b - a)
    h = setup.knot_heading[ai, seg] + frac * (setup.knot_heading[ai, seg + 1] - setup.knot_heading[ai, seg])
    return np.concatenate([xy, h[..., None]], axis=-1)


def _frenet(setup: ReactiveSetup, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(B, K, 2) points -> arc length and signed lateral offset (left positive) on every agent's path, (B, A, K).

    Nearest segment (first on ties) as scoring.polyline; x and y kept apart and the gathers flat, because numpy
    spends its time on call overhead and on reductions over a last axis of 2 here, not on arithmetic."""
    b, n_pts = pts.shape[:2]
    a_n, n_seg = setup.knots.shape[0], setup.knots.shape[1] - 1
    ax, ay = setup.knots[None, :, None, :-1, 0], setup.knots[None, :, None, :-1, 1]  # (1, A, 1, S)
    bx, by = setup.seg_dx[None, :, None], setup.seg_dy[None, :, None]
    rx = (pts[:, None, :, None, 0] - ax).reshape(-1, n_seg)  # (B*A*K, S)
    ry = (pts[:, None, :, None, 1] - ay).reshape(-1, n_seg)
    bx = np.broadcast_to(bx, (b, a_n, n_pts, n_seg)).reshape(-1, n_seg)
    by = np.broadcast_to(by, (b, a_n, n_pts, n_seg)).reshape(-1, n_seg)
    inv = np.broadcast_to(setup.seg_inv_len2[None, :, None], (b, a_n, n_pts, n_seg)).reshape(-1, n_seg)
    t = np.clip((rx * bx + ry * by) * inv, 0.0, 1.0)
    dx, dy = rx - t * bx, ry - t * by
    d2 = dx * dx + dy * dy
    k = np.argmin(d2, axis=1)
    rows = np.arange(k.size)
    cross = bx[rows, k] * ry[rows, k] - by[rows, k] * rx[rows, k]
    dist = np.sqrt(d2[rows, k])
    seg_a = np.repeat(np.tile(np.arange(a_n), b), n_pts)  # each row's agent
    s = setup.knot_s[seg_a, k] + t[rows, k] * setup.seg_len[seg_a, k]
    return s.reshape(b, a_n, n_pts), np.where(cross < 0, -dist, dist).reshape(b, a_n, n_pts)


def _ego_track(states: np.ndarray, n: int) -> np.ndarray:
    """(B, 41, 11) rear-axle ego states -> (B, n, 11) steps 0..n-1; past the simulated horizon, moved on at
    constant velocity (v1 TTC looks up to 0.9 s beyond it)."""
    if n <= SIM_STEPS + 1:
        return states[:, :n]
    last = states[:, SIM_STEPS]
    extra = np.repeat(last[:, None], n - SIM_STEPS - 1, axis=1)
    dt = np.arange(1, n - SIM_STEPS) * SIM_DT_S  # (E,)
    speed = np.hypot(last[:, VX], last[:, VY])[:, None]
    extra[..., X] += speed * dt * np.cos(last[:, None, HEADING])
    extra[..., Y] += speed * dt * np.sin(last[:, None, HEADING])
    return np.concatenate([states, extra], axis=1)


def _agent_rows(setup: ReactiveSetup, pose: np.ndarray, vel: np.ndarray) -> np.ndarray:
    """(B, A, 3) path poses and (B, A) speeds -> (B, A, 6) agent rows in the scene's layout (x, y, heading, speed,
    length, width)."""
    shape = vel.shape
    return np.concatenate([pose, vel[..., None], np.broadcast_to(setup.length, shape)[..., None],
                           np.broadcast_to(setup.width, shape)[..., None]], axis=-1)


def reactive_agents(scene: ScoringScene, states: np.ndarray) -> np.ndarray:
    """(B, 41, 11) simulated rear-axle ego states -> (B, F, N, 6) agent rows with IDM vehicles (F, N as scene.agents).

    Frame 0 is the log's t = 0 for everyone present. Frame k propagates every IDM agent from frame k-1 behind
    its leader at frame k-1 (the ego at step k-1, as upstream feeds the ego state one step behind): the
    nearest object, ego box or other IDM agent, that overlaps its corridor (its path from its centre on,
    half its width to either side) ahead of its centre; gap from its front to that object's nearest corner
    along the path, leader speed projected on its heading. With nothing ahead there is no leader: upstream
    takes the end of the lanes nuPlan has planned for it (extended while under 20 m + v0 T ahead) as a
    standing leader, which depends on nuPlan's lane lengths; with a logged path it would only be an artefact.
    Off-lane vehicles stay at their t = 0 pose (and, as upstream, are no agent's leader); vehicles absent at
    t = 0, overlapping an earlier one or beyond 100 m of the ego vanish after frame 0.
    """
    states = np.asarray(states, np.float64)
    b = states.shape[0]
    n_frames, n_agents = scene.agents.shape[:2]
    out = np.full((b, n_frames, n_agents, scene.agents.shape[2]), np.nan)
    out[:, 0] = scene.agents[0]
    setup = reactive_setup(scene)
    if setup.static_cols.size:
        out[:, 1:, setup.static_cols] = scene.agents[0, setup.static_cols]
    a = setup.cols.size
    if a == 0:
        return out
    prog = np.zeros((b, a))
    vel = np.broadcast_to(setup.v_init, (b, a)).copy()
    alive = np.ones((b, a), dtype=bool)
    hl, hw = setup.length / 2, setup.width / 2
    sqrt_ab = np.sqrt(IDM_ACCEL_MAX * IDM_DECEL_MAX)
    pose = _poses_at(setup, prog)  # (B, A, 3)
    self_mask = np.eye(a, 1 + a, 1, dtype=bool)[None]  # (1, A, 1 + A): an agent is not its own leader
    track = _ego_track(states, n_frames - 1)
    track_c = box_corners(track, scene.ego)  # (B, F - 1, 4, 2)
    track_v = np.hypot(track[..., VX], track[..., VY])
    bi = np.arange(b)[:, None]
    for k in range(1, n_frames):
        ego_c = track_c[:, k - 1]  # (B, 4, 2)
        ego_center = ego_c.mean(axis=1)
        alive &= np.hypot(pose[..., 0] - ego_center[:, None, 0], pose[..., 1] - ego_center[:, None, 1]) <= RADIUS_M
        ag_c = agent_corners(_agent_rows(setup, pose, vel))  # (B, A, 4, 2)
        objs = np.concatenate([ego_c[:, None], ag_c], axis=1)  # (B, 1 + A, 4, 2): ego first
        s, lat = _frenet(setup, objs.reshape(b, -1, 2))
        s = s.reshape(b, a, 1 + a, 4)
        lat = lat.reshape(b, a, 1 + a, 4)
        obj_alive = np.concatenate([np.ones((b, 1), bool), alive], axis=1)[:, None]  # (B, 1, 1 + A)
        ahead = s.max(-1) > prog[..., None]
        in_corridor = (lat.min(-1) < hw[None, :, None]) & (lat.max(-1) > -hw[None, :, None])
        cand = ahead & in_corridor & obj_alive & ~self_mask
        gap = np.where(cand, np.maximum(s.min(-1) - (prog + hl[None])[..., None], 0.0), np.inf)
        lead = np.argmin(gap, axis=-1)  # (B, A)
        gap_lead = gap[bi, np.arange(a)[None], lead]
        has_lead = np.isfinite(gap_lead)
        obj_v = np.concatenate([track_v[:, k - 1, None], vel], axis=1)  # (B, 1 + A)
        obj_h = np.concatenate([track[:, k - 1, HEADING, None], pose[..., 2]], axis=1)
        v_lead = obj_v[bi, lead] * np.cos(obj_h[bi, lead] - pose[..., 2])
        v_lead = np.where(has_lead, v_lead, 0.0)
        s_star = IDM_MIN_GAP_M + vel * IDM_HEADWAY_S + vel * (vel - v_lead) / (2 * sqrt_ab)
        # free road: no interaction term (upstream's leader there is the end of its planned lanes, see docstring)
        s_alpha = np.where(has_lead, np.maximum(gap_lead, IDM_MIN_GAP_M), np.inf)  # gap from the agent's front
        acc = IDM_ACCEL_MAX * (1 - (vel / setup.v_target[None]) ** IDM_EXPONENT - (s_star / s_alpha) ** 2)
        acc = np.clip(acc, -IDM_DECEL_MAX, IDM_ACCEL_MAX)
        prog = np.minimum(prog + SIM_DT_S * vel, setup.length_path[None])
        vel = np.maximum(vel + SIM_DT_S * acc, 0.0)
        pose = _poses_at(setup, prog)
        frame = _agent_rows(setup, pose, vel)
        frame[..., 2] = wrap_angle(frame[..., 2])
        frame[~alive] = np.nan
        out[:, k, setup.cols] = frame
    return out
