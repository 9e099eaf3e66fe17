"""A PDM-Closed-like reference planner over our lane graph (metrics ref. 5), plus the CV and stop baselines.

EP is normalised by the progress of this reference, as NAVSIM normalises by PDM-Closed: 3 paths (route
centreline, +-1 m offsets) x 5 IDM target speeds (fractions of the starting lane's speed limit), each
simulated with the LQR + bicycle and scored with the v1 scorer; the best PDMS wins (first index on ties).

Approximation (documented): the IDM leader search works in path coordinates (object corners projected on
the path, lateral overlap with the ego's half width) instead of polygon distance on a buffered corridor.
"""

from __future__ import annotations

import numpy as np

from scoring.polyline import Polyline
from scoring.rollout import ego_progress, raw_metrics, simulate_plans
from scoring.scene import ScoringScene, agent_corners
from scoring.tracker import SIM_DT_S, SIM_STEPS, wrap_angle

SPEED_FRACTIONS = (0.2, 0.4, 0.6, 0.8, 1.0)
LATERAL_OFFSETS = (0.0, -1.0, 1.0)
FALLBACK_SPEED_MPS = 15.0
IDM_MIN_GAP_M = 1.0
IDM_HEADWAY_S = 1.5
IDM_ACCEL_MAX = 1.5
IDM_DECEL_MAX = 3.0
IDM_DELTA = 10.0
LEADER_REFRESH_STEPS = 2
FORECAST_HORIZON_S = 5.0


def _offset_path(line: np.ndarray, offset: float) -> np.ndarray:
    """Parallel polyline at `offset` metres to the left (heading + pi/2)."""
    if offset == 0.0:
        return line
    d = np.gradient(line, axis=0)
    n = np.stack([-d[:, 1], d[:, 0]], axis=1) / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    return line + offset * n


class _Path:
    """Arc-length interpolator of a polyline (NAVSIM's PDMPath)."""

    def __init__(self, xy: np.ndarray) -> None:
        keep = np.concatenate([[True], np.linalg.norm(np.diff(xy, axis=0), axis=1) > 1e-6])
        self.xy = xy[keep]
        seg = np.diff(self.xy, axis=0)
        self.s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(seg, axis=1))])
        self.heading = np.unwrap(np.arctan2(seg[:, 1], seg[:, 0]))
        self.length = float(self.s[-1])
        self.line = Polyline(self.xy)

    def poses(self, s: np.ndarray) -> np.ndarray:
        s = np.clip(s, 0.0, self.length)
        x = np.interp(s, self.s, self.xy[:, 0])
        y = np.interp(s, self.s, self.xy[:, 1])
        k = np.clip(np.searchsorted(self.s, s, side="right") - 1, 0, len(self.heading) - 1)
        return np.stack([x, y, wrap_angle(self.heading[k])], axis=-1)

    def frenet(self, xy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(P, 2) -> arc length and signed lateral offset (left positive)."""
        s = self.line.project(xy)
        base = self.poses(s)
        d = xy - base[:, :2]
        lat = -np.sin(base[:, 2]) * d[:, 0] + np.cos(base[:, 2]) * d[:, 1]
        return s, lat


def _forecast(scene: ScoringScene, times: np.ndarray) -> np.ndarray:
    """Constant-velocity forecast of the agents present at t = 0: (T, N, 6) rows (NAVSIM's PDM observation)."""
    now = scene.agents[0]
    present = ~np.isnan(now[:, 0])
    now = now[present]
    out = np.repeat(now[None], len(times), axis=0)
    out[..., 0] += now[None, :, 3] * np.cos(now[None, :, 2]) * times[:, None]
    out[..., 1] += now[None, :, 3] * np.sin(now[None, :, 2]) * times[:, None]
    return out


def _idm_progress(scene: ScoringScene, path: _Path, targets: np.ndarray) -> np.ndarray:
    """IDM rollouts along one path for each target speed: (S, 40) arc lengths at t = 0.1 .. 4.0 s."""
    ego = scene.ego
    dt = SIM_DT_S
    s0, _ = path.frenet(scene.initial_state[None, :2])
    n_s = len(targets)
    x = np.full(n_s, float(s0[0]))
    v = np.full(n_s, max(float(scene.initial_state[3]), 0.0))
    corridor_len = float(targets.max()) * FORECAST_HORIZON_S
    refresh = np.arange(1, SIM_STEPS, LEADER_REFRESH_STEPS)
    fc = _forecast(scene, refresh * dt)
    n_agents = fc.shape[1]
    if n_agents:
        corners = agent_corners(fc)  # (R, N, 4, 2)
        cs, clat = path.frenet(corners.reshape(-1, 2))
        cs = cs.reshape(corners.shape[:3])
        clat = clat.reshape(corners.shape[:3])
        c_s = cs.mean(-1)
        heading_at = path.poses(c_s.ravel())[:, 2].reshape(c_s.shape)
        v_proj = fc[..., 3] * np.cos(fc[..., 2] - heading_at)
    hw, hl = ego.width_m / 2, ego.length_m / 2
    x_lead = np.zeros(n_s)  # NAVSIM quirk: the zero-initialised leader is used on the first step
    v_lead = np.zeros(n_s)
    l_lead = np.zeros(n_s)
    out = np.zeros((n_s, SIM_STEPS))
    sqrt_ab = np.sqrt(IDM_ACCEL_MAX * IDM_DECEL_MAX)
    for k in range(SIM_STEPS):
        if k in refresh:
            r = int(np.searchsorted(refresh, k))
            x_lead = np.full(n_s, path.length)
            l_lead = np.full(n_s, hl)
            v_lead = np.zeros(n_s)
            if n_agents:
                lat_hit = (clat[r].min(-1) < hw) & (clat[r].max(-1) > -hw)
                for j in range(n_s):
                    ahead = lat_hit & (c_s[r] > x[j]) & (cs[r].min(-1) < x[j] + hl + corridor_len)
                    if not ahead.any():
                        continue
                    gap = np.maximum(cs[r].min(-1) - (x[j] + hl), 0.0)
                    gap = np.where(ahead, gap, np.inf)
                    i = int(np.argmin(gap))
                    x_lead[j], l_lead[j], v_lead[j] = x[j] + gap[i], 0.0, max(float(v_proj[r, i]), 0.0)
        s_star = IDM_MIN_GAP_M + v * IDM_HEADWAY_S + v * (v - v_lead) / (2 * sqrt_ab)
        s_alpha = np.maximum(x_lead - x - l_lead, IDM_MIN_GAP_M)
        acc = IDM_ACCEL_MAX * (1 - (v / targets) ** IDM_DELTA - (s_star / s_alpha) ** 2)
        acc = np.clip(acc, -IDM_DECEL_MAX, IDM_ACCEL_MAX)
        x = x + dt * v
        v = np.maximum(v + dt * acc, 0.0)
        out[:, k] = x
    return out


def reference_proposals(scene: ScoringScene) -> np.ndarray:
    """The 15 PDM-Closed proposals, path-major: (15, 40, 3) ego-frame poses at 0.1 s."""
    limit = scene.speed_limit_mps if scene.speed_limit_mps > 0 else FALLBACK_SPEED_MPS
    targets = np.maximum(np.asarray(SPEED_FRACTIONS) * limit, 0.1)
    props = []
    for off in LATERAL_OFFSETS:
        path = scene.path.derived.get(("offset", off))  # shared by every scene on the same centreline
        if path is None:
            path = scene.path.derived[("offset", off)] = _Path(_offset_path(scene.centerline, off))
        assert isinstance(path, _Path)
        prog = _idm_progress(scene, path, targets)
        props.append(scene.to_ego(path.poses(prog.ravel()).reshape(len(targets), SIM_STEPS, 3)))
    return np.concatenate(props, axis=0)


def _choose(scene: ScoringScene) -> tuple[np.ndarray, np.ndarray]:
    """Best proposal by v1 PDMS among the 15 (cached): its 0.1 s ego-frame poses and simulated states."""
    if "reference" not in scene.cache:
        props = reference_proposals(scene)
        states = simulate_plans(scene, props, interval_s=SIM_DT_S)
        raw = raw_metrics(scene, states, with_history=False)
        best_masked = float((raw.progress * raw.mult_v1).max())
        ep1, _ = ego_progress(raw, best_masked, best_masked)
        pdms = raw.nc * raw.dac * (5 * raw.ttc_v1 + 5 * ep1 + 2 * raw.c) / 12
        best = int(np.argmax(pdms))
        scene.cache["reference"] = (props[best], states[best : best + 1])
    return scene.cache["reference"]  # type: ignore[return-value]


def reference_states(scene: ScoringScene) -> np.ndarray:
    """(1, 41, 11) simulated states of the chosen reference proposal (EP's normaliser)."""
    return _choose(scene)[1]


def reference_plan(scene: ScoringScene) -> np.ndarray:
    """The PDM-Closed-like plan as a submitted trajectory: (8, 3) ego-frame poses 0.5 s apart."""
    poses = _choose(scene)[0]
    return poses[4::5].copy()


def constant_velocity_plan(scene: ScoringScene) -> np.ndarray:
    """NAVSIM's constant-velocity agent: current speed straight along the current heading."""
    t = 0.5 * np.arange(1, 9)
    speed = float(scene.initial_state[3])
    return np.stack([speed * t, np.zeros(8), np.zeros(8)], axis=-1)


def stop_plan(scene: ScoringScene) -> np.ndarray:
    """A planner that stops where it is: every pose at the current one."""
    return np.zeros((8, 3))


def expert_plan(scene: ScoringScene) -> np.ndarray:
    """The logged future (the human/expert agent); ValueError when the log ends within 4 s."""
    if scene.expert_poses is None:
        raise ValueError("scene has no logged 4 s future (too close to the end of the log)")
    return scene.expert_poses.copy()

