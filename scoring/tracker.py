"""NAVSIM's trajectory simulation: 10 Hz reference, batch LQR tracker and kinematic bicycle (metrics ref. 1.2-1.3).

A submitted plan is never scored as drawn: it is re-interpolated to 0.1 s, tracked by an LQR controller and
integrated by a kinematic bicycle, exactly as NAVSIM does, so a physically impossible plan is penalised by
what the tracker makes of it. Everything is batched over proposals (leading axis B).

State layout (11 columns, NAVSIM's StateIndex): x, y, heading, vx, vy, ax, ay, steering, steering_rate,
yaw_rate, yaw_accel. Our world's pose is the highway-env box centre, so the reference point is the centre
(`EgoParams.rear_axle_to_center_m = 0`); the wheel base keeps NAVSIM's Pacifica value.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

X, Y, HEADING, VX, VY, AX, AY, STEER, STEER_RATE, YAW_RATE, YAW_ACCEL = range(11)
STATE_DIM = 11

SIM_DT_S = 0.1
SIM_STEPS = 40  # 41 states, t = 0.0 .. 4.0 s
# LQR (nuPlan / NAVSIM BatchLQRTracker defaults)
Q_LONGITUDINAL = 10.0
R_LONGITUDINAL = 1.0
Q_LATERAL = np.diag([1.0, 10.0, 0.0])
R_LATERAL = 1.0
TRACKING_HORIZON = 10
JERK_PENALTY = 1e-4
CURVATURE_RATE_PENALTY = 1e-2
INITIAL_CURVATURE_PENALTY = 1e-10
STOPPING_GAIN = 0.5
STOPPING_VELOCITY = 0.2
# Kinematic bicycle (BatchKinematicBicycleModel defaults)
MAX_STEERING = np.pi / 3
ACCEL_TIME_CONSTANT = 0.2
STEERING_TIME_CONSTANT = 0.05


@dataclass(frozen=True)
class EgoParams:
    """Ego box and wheel base. NAVSIM uses the Pacifica (5.176 x 2.297, rear-axle reference, 1.461 m offset)."""

    length_m: float = 5.0
    width_m: float = 2.0
    wheel_base_m: float = 3.089
    rear_axle_to_center_m: float = 0.0


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Principal value in [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def relative_to_absolute(origin: np.ndarray, rel: np.ndarray) -> np.ndarray:
    """SE(2) composition: poses (..., 3) in the frame of `origin` (x, y, heading) -> world poses."""
    c, s = np.cos(origin[2]), np.sin(origin[2])
    out = np.empty_like(rel, dtype=np.float64)
    out[..., 0] = origin[0] + c * rel[..., 0] - s * rel[..., 1]
    out[..., 1] = origin[1] + s * rel[..., 0] + c * rel[..., 1]
    out[..., 2] = wrap_angle(origin[2] + rel[..., 2])
    return out


def absolute_to_relative(origin: np.ndarray, poses: np.ndarray) -> np.ndarray:
    """Inverse of `relative_to_absolute`: world poses (..., 3) -> frame of `origin`."""
    c, s = np.cos(origin[2]), np.sin(origin[2])
    dx, dy = poses[..., 0] - origin[0], poses[..., 1] - origin[1]
    out = np.empty_like(poses, dtype=np.float64)
    out[..., 0] = c * dx + s * dy
    out[..., 1] = -s * dx + c * dy
    out[..., 2] = wrap_angle(poses[..., 2] - origin[2])
    return out


def reference_from_plan(origin: np.ndarray, rel_poses: np.ndarray, interval_s: float = 0.5) -> np.ndarray:
    """(B, N, 3) ego-frame poses at `interval_s` -> (B, 41, 3) world reference at 0.1 s (ref. 1.2).

    The true initial pose is prepended, headings are unwrapped then interpolated linearly, and times beyond
    the plan's end hold its last pose.
    """
    rel_poses = np.asarray(rel_poses, dtype=np.float64)
    if rel_poses.ndim != 3 or rel_poses.shape[-1] != 3 or rel_poses.shape[1] < 1:
        raise ValueError(f"plan poses must have shape (B, N, 3) with N >= 1, got {rel_poses.shape}")
    if not np.all(np.isfinite(rel_poses)):
        raise ValueError("plan poses must be finite")
    b, n, _ = rel_poses.shape
    glob = relative_to_absolute(origin, rel_poses)
    full = np.concatenate([np.broadcast_to(np.asarray(origin, np.float64), (b, 1, 3)), glob], axis=1)
    full[..., 2] = np.unwrap(full[..., 2], axis=1)
    knots = np.arange(n + 1) * interval_s
    times = np.minimum(np.arange(SIM_STEPS + 1) * SIM_DT_S, knots[-1])
    idx = np.clip(np.searchsorted(knots, times, side="right") - 1, 0, n - 1)
    frac = ((times - knots[idx]) / interval_s)[None, :, None]
    out = full[:, idx] * (1 - frac) + full[:, idx + 1] * frac
    out[..., 2] = wrap_angle(out[..., 2])
    return out


def _fit_profiles(ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Regularised least-squares speed and curvature profiles of the reference (ref. 1.3 a): (B, 40) each."""
    b = ref.shape[0]
    dt = SIM_DT_S
    d_xy = np.diff(ref[..., :2], axis=1)  # (B, M, 2)
    d_th = wrap_angle(np.diff(ref[..., 2], axis=1))  # (B, M)
    m = d_xy.shape[1]
    th = ref[:, :-1, 2]
    # velocity: d_k = dt*(cos, sin)(th_k) * (v0 + dt * sum_{j<k} a_j)
    tri = np.tril(np.ones((m, m - 1)), k=-1)  # [k, j] = 1 if j < k
    basis = np.concatenate([np.ones((m, 1)), dt * tri], axis=1)  # (M, M)
    cs = np.stack([np.cos(th), np.sin(th)], axis=-1) * dt  # (B, M, 2)
    a_mat = (cs[..., None] * basis[None, :, None, :]).reshape(b, 2 * m, m)
    diff = np.zeros((m - 2, m - 1))
    diff[:, 1:] += np.eye(m - 2)
    diff[:, :-1] -= np.eye(m - 2)
    r_mat = np.concatenate([np.zeros((m - 2, 1)), diff], axis=1)
    lhs = np.einsum("bki,bkj->bij", a_mat, a_mat) + JERK_PENALTY * (r_mat.T @ r_mat)
    rhs = np.einsum("bki,bk->bi", a_mat, d_xy.reshape(b, 2 * m))
    sol = np.einsum("bij,bj->bi", np.linalg.pinv(lhs), rhs)
    velocity = sol @ basis.T  # (B, M)
    # curvature: d_th_k = v_k dt (k0 + dt * sum_{j<k} kdot_j)
    c_mat = velocity[..., None] * dt * basis[None]  # (B, M, M)
    reg = CURVATURE_RATE_PENALTY * np.eye(m)
    reg[0, 0] = INITIAL_CURVATURE_PENALTY
    lhs = np.einsum("bki,bkj->bij", c_mat, c_mat) + reg
    rhs = np.einsum("bki,bk->bi", c_mat, d_th)
    sol = np.einsum("bij,bj->bi", np.linalg.pinv(lhs), rhs)
    curvature = sol @ basis.T
    return velocity, curvature


def simulate(initial_state: np.ndarray, reference: np.ndarray, ego: EgoParams = EgoParams()) -> np.ndarray:
    """Track (B, 41, 3) world references from one (11,) initial state: returns (B, 41, 11) states."""
    reference = np.asarray(reference, dtype=np.float64)
    b = reference.shape[0]
    dt, horizon, wb = SIM_DT_S, TRACKING_HORIZON, ego.wheel_base_m
    v_prof, k_prof = _fit_profiles(reference)
    n_prof = v_prof.shape[1]
    states = np.zeros((b, SIM_STEPS + 1, STATE_DIM))
    states[:, 0] = initial_state
    b_long = horizon * dt
    # Curvature windows kappa[i : i + H] padded with kappa[ref idx], and the sums the closed form needs.
    ridx = np.minimum(np.arange(SIM_STEPS) + horizon, n_prof - 1)
    win = np.arange(SIM_STEPS)[:, None] + np.arange(horizon)[None]
    win = np.where(win < ridx[:, None], win, ridx[:, None])
    kwin = k_prof[:, win]  # (B, 40, H)
    k = np.arange(horizon, dtype=np.float64)
    after = horizon - 1 - k  # number of k' > j
    sum_after = (horizon - 1) * horizon / 2 - k * (k + 1) / 2  # sum of k' > j
    k0 = kwin.sum(-1)
    k1 = kwin @ k
    g0c = kwin @ after
    g1c = kwin @ (sum_after + k * after)
    g2c = kwin @ (k * sum_after)
    pairs_j = [(kk, j) for kk in range(horizon) for j in range(kk)]
    p0 = float(sum(j for _, j in pairs_j))
    p1 = float(sum(j * (kk + j) for kk, j in pairs_j))
    p2 = float(sum(j * kk * j for kk, j in pairs_j))
    s0, s1, s2 = float(horizon), float(k.sum()), float((k**2).sum())
    q_head = Q_LATERAL[1, 1]
    q_lat = Q_LATERAL[0, 0]
    for i in range(SIM_STEPS):
        st = states[:, i]
        r = reference[:, i]
        sin_r, cos_r = np.sin(r[:, 2]), np.cos(r[:, 2])
        e_lat = -(st[:, X] - r[:, 0]) * sin_r + (st[:, Y] - r[:, 1]) * cos_r
        e_th = wrap_angle(st[:, HEADING] - r[:, 2])
        v = st[:, VX]
        v_ref = v_prof[:, ridx[i]]
        u = -(b_long * Q_LONGITUDINAL * (v - v_ref)) / (b_long**2 * Q_LONGITUDINAL + R_LONGITUDINAL)
        # Lateral LQR over the horizon, input held constant. The A_k = [[1, a_k, 0], [0, 1, a_k/L], [0, 0, 1]]
        # with a_k = dt (v + k dt u) compose in closed form: sums over k are polynomials in (v, u).
        du = dt * u
        sum_a = dt * (v * s0 + du * s1)
        sum_a2 = dt * dt * (v * v * s0 + 2 * v * du * s1 + du * du * s2)
        al = sum_a
        ga = sum_a / wb
        be = (sum_a * sum_a - sum_a2) / (2 * wb)
        bq = dt * dt / wb * (v * s1 + du * s2)
        bp = dt**3 / wb * (v * v * p0 + v * du * p1 + du * du * p2)
        g1 = -dt * (v * k0[:, i] + du * k1[:, i])
        g0 = -dt * dt * (v * v * g0c[:, i] + v * du * g1c[:, i] + du * du * g2c[:, i])
        x2 = st[:, STEER]
        f0 = e_lat + al * e_th + be * x2 + g0
        f1 = wrap_angle(e_th + ga * x2 + g1)
        steer_rate = -(q_lat * bp * f0 + q_head * bq * f1) / (q_lat * bp * bp + q_head * bq * bq + R_LATERAL)
        stop = (v_ref <= STOPPING_VELOCITY) & (v <= STOPPING_VELOCITY)
        if stop.any():
            u = np.where(stop, -STOPPING_GAIN * (v - v_ref), u)
            steer_rate = np.where(stop, 0.0, steer_rate)
        states[:, i + 1] = _bicycle_step(st, u, steer_rate, wb)
    return states


def _bicycle_step(s: np.ndarray, accel_cmd: np.ndarray, steer_rate_cmd: np.ndarray, wb: float) -> np.ndarray:
    """One Euler step of NAVSIM's kinematic bicycle with first-order command lags (ref. 1.3 c)."""
    dt = SIM_DT_S
    a_new = s[:, AX] + dt / (dt + ACCEL_TIME_CONSTANT) * (accel_cmd - s[:, AX])
    steer_ideal = s[:, STEER] + dt * steer_rate_cmd
    steer_lag = s[:, STEER] + dt / (dt + STEERING_TIME_CONSTANT) * (steer_ideal - s[:, STEER])
    steer_rate = (steer_lag - s[:, STEER]) / dt
    v = s[:, VX]
    out = np.zeros_like(s)
    out[:, X] = s[:, X] + v * np.cos(s[:, HEADING]) * dt
    out[:, Y] = s[:, Y] + v * np.sin(s[:, HEADING]) * dt
    out[:, HEADING] = wrap_angle(s[:, HEADING] + v * np.tan(s[:, STEER]) / wb * dt)
    out[:, VX] = v + a_new * dt
    out[:, STEER] = np.clip(s[:, STEER] + steer_rate * dt, -MAX_STEERING, MAX_STEERING)
    out[:, YAW_RATE] = out[:, VX] * np.tan(out[:, STEER]) / wb
    out[:, YAW_ACCEL] = (out[:, YAW_RATE] - s[:, YAW_RATE]) / dt
    out[:, AX] = a_new
    out[:, STEER_RATE] = steer_rate
    return out


def box_corners(states: np.ndarray, ego: EgoParams) -> np.ndarray:
    """(..., >=3) poses -> (..., 4, 2) corners FL, RL, RR, FR of the ego box."""
    h = states[..., HEADING]
    c, s = np.cos(h), np.sin(h)
    cx = states[..., X] + ego.rear_axle_to_center_m * c
    cy = states[..., Y] + ego.rear_axle_to_center_m * s
    hl, hw = ego.length_m / 2, ego.width_m / 2
    local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
    xs = cx[..., None] + c[..., None] * local[:, 0] - s[..., None] * local[:, 1]
    ys = cy[..., None] + s[..., None] * local[:, 0] + c[..., None] * local[:, 1]
    return np.stack([xs, ys], axis=-1)
