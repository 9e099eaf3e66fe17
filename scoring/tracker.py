"""NAVSIM's trajectory simulation: 10 Hz reference, batch LQR tracker and kinematic bicycle (metrics ref. 1.2-1.3).

A submitted plan is never scored as drawn: it is re-interpolated to 0.1 s, tracked by an LQR controller and
integrated by a kinematic bicycle, exactly as NAVSIM does, so a physically impossible plan is penalised by
what the tracker makes of it. Everything is batched over proposals (leading axis B).

State layout (11 columns, NAVSIM's StateIndex): x, y, heading, vx, vy, ax, ay, steering, steering_rate,
yaw_rate, yaw_accel. The tracker's reference point is the REAR AXLE, as in NAVSIM. Our world's poses (logs,
plans, scene states) are the box centre, which moves at a side-slip angle off its heading; the world moves
the ego as a kinematic bicycle whose rear axle sits `rear_axle_to_center_m` behind the centre (beta =
arctan(tan(delta) lr / L), heading rate v sin(beta) / lr), so its rear axle r = p - lr (cos h, sin h) moves
exactly along its heading with yaw rate v_r tan(delta) / L: NAVSIM's kinematic bicycle with NAVSIM's wheel
base 3.089 m (`EgoParams` defaults). Centre poses are converted to rear-axle poses at the tracker's boundary
(`center_to_rear_axle`, `reference_from_center_plan`), and the footprint back (`box_corners`: box centre =
rear axle + `rear_axle_to_center_m` along the heading).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from schemas.geometry import absolute_to_relative, relative_to_absolute, wrap_angle

__all__ = ["absolute_to_relative", "relative_to_absolute", "wrap_angle"]  # the scorer's callers use these names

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
SCALAR_MAX_BATCH = 16  # up to this many proposals, track each in Python floats (faster than numpy calls)


# NAVSIM's Pacifica axle geometry; the embedded world's ego drives with it too (world/expert.py ExpertVehicle.step)
WHEEL_BASE_M = 3.089
REAR_AXLE_TO_CENTER_M = 1.461


@dataclass(frozen=True)
class EgoParams:
    """Ego box, wheel base and rear-axle offset of the tracked reference point.

    NAVSIM uses the Pacifica (5.176 x 2.297, wheel base 3.089, rear axle 1.461 m behind the centre); our
    ego is a 5 x 2 box with the Pacifica's axles (the world integrates the same bicycle).
    """

    length_m: float = 5.0
    width_m: float = 2.0
    wheel_base_m: float = WHEEL_BASE_M
    rear_axle_to_center_m: float = REAR_AXLE_TO_CENTER_M


def ego_params(length_m: float = 5.0, width_m: float = 2.0) -> EgoParams:
    """EgoParams of a world ego with this box: NAVSIM's wheel base and rear-axle offset."""
    return EgoParams(length_m=length_m, width_m=width_m)


def center_to_rear_axle(poses: np.ndarray, ego: EgoParams) -> np.ndarray:
    """(..., >=3) box-centre poses or states -> the same at the rear axle (x, y shifted back along the heading)."""
    out = np.array(poses, dtype=np.float64, copy=True)
    d = ego.rear_axle_to_center_m
    out[..., X] -= d * np.cos(out[..., HEADING])
    out[..., Y] -= d * np.sin(out[..., HEADING])
    return out


def rear_axle_to_center(poses: np.ndarray, ego: EgoParams) -> np.ndarray:
    """Inverse of `center_to_rear_axle`: rear-axle poses or states -> box-centre ones."""
    out = np.array(poses, dtype=np.float64, copy=True)
    d = ego.rear_axle_to_center_m
    out[..., X] += d * np.cos(out[..., HEADING])
    out[..., Y] += d * np.sin(out[..., HEADING])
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


def reference_from_center_plan(origin: np.ndarray, rel_poses: np.ndarray, interval_s: float = 0.5,
                               ego: EgoParams = EgoParams()) -> np.ndarray:
    """`reference_from_plan` for box-centre poses: centre origin and (B, N, 3) centre poses in its ego frame ->
    (B, 41, 3) world REAR-AXLE reference (converted before the interpolation, as NAVSIM interpolates rear axles).
    """
    rel_poses = np.asarray(rel_poses, dtype=np.float64)
    if rel_poses.ndim != 3 or rel_poses.shape[-1] != 3 or rel_poses.shape[1] < 1:
        raise ValueError(f"plan poses must have shape (B, N, 3) with N >= 1, got {rel_poses.shape}")
    if not np.all(np.isfinite(rel_poses)):
        raise ValueError("plan poses must be finite")
    origin = np.asarray(origin, dtype=np.float64)[:3]
    origin_r = center_to_rear_axle(origin, ego)
    glob_r = center_to_rear_axle(relative_to_absolute(origin, rel_poses), ego)
    return reference_from_plan(origin_r, absolute_to_relative(origin_r, glob_r), interval_s)


@lru_cache(maxsize=4)
def _profile_mats(m: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Constant pieces of the profile fits for M displacements: basis (M, M), velocity solver, curvature reg."""
    dt = SIM_DT_S
    tri = np.tril(np.ones((m, m - 1)), k=-1)  # [k, j] = 1 if j < k
    basis = np.concatenate([np.ones((m, 1)), dt * tri], axis=1)  # (M, M)
    diff = np.zeros((m - 2, m - 1))
    diff[:, 1:] += np.eye(m - 2)
    diff[:, :-1] -= np.eye(m - 2)
    r_mat = np.concatenate([np.zeros((m - 2, 1)), diff], axis=1)
    # A^T A = dt^2 basis^T basis for any headings (cos^2 + sin^2 = 1): the velocity system is constant
    vel_solver = np.linalg.pinv(dt * dt * (basis.T @ basis) + JERK_PENALTY * (r_mat.T @ r_mat))
    reg = CURVATURE_RATE_PENALTY * np.eye(m)
    reg[0, 0] = INITIAL_CURVATURE_PENALTY
    for a in (basis, vel_solver, reg):
        a.setflags(write=False)
    return basis, vel_solver, reg


def _fit_profiles(ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Regularised least-squares speed and curvature profiles of the reference (ref. 1.3 a): (B, 40) each.

    Velocity: d_k = dt (cos, sin)(th_k) (v0 + dt sum_{j<k} a_j), penalty 1e-4 |D a|^2. Curvature:
    d_th_k = v_k dt (k0 + dt sum_{j<k} kdot_j), penalties 1e-2 on kdot and 1e-10 on k0. NAVSIM solves both
    with pinv; the velocity system does not depend on the plan, and the curvature system is positive
    definite (>= the 1e-10 regulariser), so pinv equals the inverse and a linear solve gives the same result.
    """
    dt = SIM_DT_S
    d_xy = np.diff(ref[..., :2], axis=1)  # (B, M, 2)
    d_th = wrap_angle(np.diff(ref[..., 2], axis=1))  # (B, M)
    m = d_xy.shape[1]
    basis, vel_solver, reg = _profile_mats(m)
    th = ref[:, :-1, 2]
    along = dt * (np.cos(th) * d_xy[..., 0] + np.sin(th) * d_xy[..., 1])  # (B, M): A^T y per displacement
    velocity = (along @ basis) @ vel_solver.T @ basis.T  # (B, M)
    c_scale = velocity * dt  # curvature design: C = diag(v dt) basis
    lhs = np.einsum("ki,bk,kj->bij", basis, c_scale * c_scale, basis) + reg
    rhs = (c_scale * d_th) @ basis  # (B, M)
    sol = np.linalg.solve(lhs, rhs[..., None])[..., 0]
    curvature = sol @ basis.T
    return velocity, curvature


def simulate(initial_state: np.ndarray, reference: np.ndarray, ego: EgoParams = EgoParams(),
             lateral_weights: tuple[float, float] | None = None) -> np.ndarray:
    """Track (B, 41, 3) world references from an (11,) or (B, 11) initial state: returns (B, 41, 11) states.

    Everything here is at the rear axle (reference, initial state, returned states); see `center_to_rear_axle`.
    `lateral_weights` = (Q lateral error, Q heading error) of the lateral LQR; None is NAVSIM's (Q_LATERAL), which
    the scorer always uses. Only the world's vehicle controller (world/vehicle.py) tracks with other weights.

    The loop works on per-column (B,) arrays with every per-step reference quantity precomputed, since the
    per-call overhead of numpy, not arithmetic, dominates for the usual B of 1 to 30.
    """
    reference = np.asarray(reference, dtype=np.float64)
    b = reference.shape[0]
    init = np.broadcast_to(np.asarray(initial_state, dtype=np.float64), (b, STATE_DIM))
    dt, horizon, wb = SIM_DT_S, TRACKING_HORIZON, ego.wheel_base_m
    v_prof, k_prof = _fit_profiles(reference)
    n_prof = v_prof.shape[1]
    states = np.zeros((b, SIM_STEPS + 1, STATE_DIM))
    states[:, 0] = init
    b_long = horizon * dt
    # Curvature windows kappa[i : i + H] padded with kappa[ref idx], and the sums the closed form needs.
    ridx = np.minimum(np.arange(SIM_STEPS) + horizon, n_prof - 1)
    win = np.arange(SIM_STEPS)[:, None] + np.arange(horizon)[None]
    win = np.where(win < ridx[:, None], win, ridx[:, None])
    kwin = k_prof[:, win]  # (B, 40, H)
    k = np.arange(horizon, dtype=np.float64)
    after = horizon - 1 - k  # number of k' > j
    sum_after = (horizon - 1) * horizon / 2 - k * (k + 1) / 2  # sum of k' > j
    k0 = (kwin.sum(-1)).T.copy()  # per step: (40, B)
    k1 = (kwin @ k).T.copy()
    g0c = (kwin @ after).T.copy()
    g1c = (kwin @ (sum_after + k * after)).T.copy()
    g2c = (kwin @ (k * sum_after)).T.copy()
    pairs_j = [(kk, j) for kk in range(horizon) for j in range(kk)]
    p0 = float(sum(j for _, j in pairs_j))
    p1 = float(sum(j * (kk + j) for kk, j in pairs_j))
    p2 = float(sum(j * kk * j for kk, j in pairs_j))
    s0, s1, s2 = float(horizon), float(k.sum()), float((k**2).sum())
    q_lat, q_head = (float(Q_LATERAL[0, 0]), float(Q_LATERAL[1, 1])) if lateral_weights is None else lateral_weights
    ref_x = reference[:, :SIM_STEPS, 0].T.copy()  # (40, B)
    ref_y = reference[:, :SIM_STEPS, 1].T.copy()
    ref_h = reference[:, :SIM_STEPS, 2].T.copy()
    sin_r, cos_r = np.sin(ref_h), np.cos(ref_h)
    v_refs = v_prof[:, ridx].T.copy()
    two_pi, pi = 2 * np.pi, np.pi
    f_acc = dt / (dt + ACCEL_TIME_CONSTANT)
    f_steer = dt / (dt + STEERING_TIME_CONSTANT)
    coef = (b_long, s0, s1, s2, p0, p1, p2, q_lat, q_head, wb)
    if b <= SCALAR_MAX_BATCH:
        for r in range(b):
            per_step = [a[:, r].tolist() for a in (ref_x, ref_y, ref_h, sin_r, cos_r, v_refs, k0, k1, g0c, g1c, g2c)]
            _track_row_scalar(states[r], per_step, coef)
        return states
    x, y, h = init[:, X].copy(), init[:, Y].copy(), init[:, HEADING].copy()
    v, acc, steer, yaw = init[:, VX].copy(), init[:, AX].copy(), init[:, STEER].copy(), init[:, YAW_RATE].copy()
    for i in range(SIM_STEPS):
        e_lat = -(x - ref_x[i]) * sin_r[i] + (y - ref_y[i]) * cos_r[i]
        e_th = (h - ref_h[i] + pi) % two_pi - pi
        v_ref = v_refs[i]
        u = -(b_long * Q_LONGITUDINAL * (v - v_ref)) / (b_long**2 * Q_LONGITUDINAL + R_LONGITUDINAL)
        # Lateral LQR over the horizon, input held constant. The A_k = [[1, a_k, 0], [0, 1, a_k/L], [0, 0, 1]]
        # with a_k = dt (v + k dt u) compose in closed form: sums over k are polynomials in (v, u).
        du = dt * u
        sum_a = dt * (v * s0 + du * s1)
        sum_a2 = dt * dt * (v * v * s0 + 2 * v * du * s1 + du * du * s2)
        ga = sum_a / wb
        be = (sum_a * sum_a - sum_a2) / (2 * wb)
        bq = dt * dt / wb * (v * s1 + du * s2)
        bp = dt**3 / wb * (v * v * p0 + v * du * p1 + du * du * p2)
        g1 = -dt * (v * k0[i] + du * k1[i])
        g0 = -dt * dt * (v * v * g0c[i] + v * du * g1c[i] + du * du * g2c[i])
        f0 = e_lat + sum_a * e_th + be * steer + g0
        f1 = (e_th + ga * steer + g1 + pi) % two_pi - pi
        steer_rate = -(q_lat * bp * f0 + q_head * bq * f1) / (q_lat * bp * bp + q_head * bq * bq + R_LATERAL)
        stop = (v_ref <= STOPPING_VELOCITY) & (v <= STOPPING_VELOCITY)
        if stop.any():
            u = np.where(stop, -STOPPING_GAIN * (v - v_ref), u)
            steer_rate = np.where(stop, 0.0, steer_rate)
        # kinematic bicycle with first-order command lags (ref. 1.3 c), Euler step from the old state
        a_new = acc + f_acc * (u - acc)
        steer_lag = steer + f_steer * (steer + dt * steer_rate - steer)
        rate = (steer_lag - steer) / dt
        x = x + v * np.cos(h) * dt
        y = y + v * np.sin(h) * dt
        h = (h + v * np.tan(steer) / wb * dt + pi) % two_pi - pi
        v = v + a_new * dt
        steer = np.clip(steer + rate * dt, -MAX_STEERING, MAX_STEERING)
        yaw_new = v * np.tan(steer) / wb
        row = states[:, i + 1]
        row[:, X], row[:, Y], row[:, HEADING], row[:, VX] = x, y, h, v
        row[:, AX], row[:, STEER], row[:, STEER_RATE] = a_new, steer, rate
        row[:, YAW_RATE], row[:, YAW_ACCEL] = yaw_new, (yaw_new - yaw) / dt
        acc, yaw = a_new, yaw_new
    return states


def _track_row_scalar(out: np.ndarray, per_step: list[list[float]], coef: tuple[float, ...]) -> None:
    """`simulate`'s loop for one proposal in Python floats (numpy's per-call overhead dominates at small B).

    Same arithmetic in the same order as the batched loop; `out` is the (41, 11) state row, out[0] set.
    """
    ref_x, ref_y, ref_h, sin_r, cos_r, v_refs, k0, k1, g0c, g1c, g2c = per_step
    b_long, s0, s1, s2, p0, p1, p2, q_lat, q_head, wb = coef
    dt = SIM_DT_S
    two_pi, pi = 2 * math.pi, math.pi
    f_acc = dt / (dt + ACCEL_TIME_CONSTANT)
    f_steer = dt / (dt + STEERING_TIME_CONSTANT)
    denom_long = b_long**2 * Q_LONGITUDINAL + R_LONGITUDINAL
    x, y, h, v = float(out[0, X]), float(out[0, Y]), float(out[0, HEADING]), float(out[0, VX])
    acc, steer, yaw = float(out[0, AX]), float(out[0, STEER]), float(out[0, YAW_RATE])
    rows = []
    for i in range(SIM_STEPS):
        e_lat = -(x - ref_x[i]) * sin_r[i] + (y - ref_y[i]) * cos_r[i]
        e_th = (h - ref_h[i] + pi) % two_pi - pi
        v_ref = v_refs[i]
        u = -(b_long * Q_LONGITUDINAL * (v - v_ref)) / denom_long
        du = dt * u
        sum_a = dt * (v * s0 + du * s1)
        sum_a2 = dt * dt * (v * v * s0 + 2 * v * du * s1 + du * du * s2)
        ga = sum_a / wb
        be = (sum_a * sum_a - sum_a2) / (2 * wb)
        bq = dt * dt / wb * (v * s1 + du * s2)
        bp = dt**3 / wb * (v * v * p0 + v * du * p1 + du * du * p2)
        g1 = -dt * (v * k0[i] + du * k1[i])
        g0 = -dt * dt * (v * v * g0c[i] + v * du * g1c[i] + du * du * g2c[i])
        f0 = e_lat + sum_a * e_th + be * steer + g0
        f1 = (e_th + ga * steer + g1 + pi) % two_pi - pi
        steer_rate = -(q_lat * bp * f0 + q_head * bq * f1) / (q_lat * bp * bp + q_head * bq * bq + R_LATERAL)
        if v_ref <= STOPPING_VELOCITY and v <= STOPPING_VELOCITY:
            u = -STOPPING_GAIN * (v - v_ref)
            steer_rate = 0.0
        a_new = acc + f_acc * (u - acc)
        steer_lag = steer + f_steer * (steer + dt * steer_rate - steer)
        rate = (steer_lag - steer) / dt
        x_new = x + v * math.cos(h) * dt
        y_new = y + v * math.sin(h) * dt
        h = (h + v * math.tan(steer) / wb * dt + pi) % two_pi - pi
        x, y = x_new, y_new
        v = v + a_new * dt
        steer = min(max(steer + rate * dt, -MAX_STEERING), MAX_STEERING)
        yaw_new = v * math.tan(steer) / wb
        rows.append((x, y, h, v, a_new, steer, rate, yaw_new, (yaw_new - yaw) / dt))
        acc, yaw = a_new, yaw_new
    out[1:, [X, Y, HEADING, VX, AX, STEER, STEER_RATE, YAW_RATE, YAW_ACCEL]] = rows


def box_corners(states: np.ndarray, ego: EgoParams) -> np.ndarray:
    """(..., >=3) rear-axle poses (tracker states) -> (..., 4, 2) corners FL, RL, RR, FR of the ego box."""
    h = states[..., HEADING]
    c, s = np.cos(h), np.sin(h)
    cx = states[..., X] + ego.rear_axle_to_center_m * c
    cy = states[..., Y] + ego.rear_axle_to_center_m * s
    hl, hw = ego.length_m / 2, ego.width_m / 2
    local = np.array([[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]])
    xs = cx[..., None] + c[..., None] * local[:, 0] - s[..., None] * local[:, 1]
    ys = cy[..., None] + s[..., None] * local[:, 0] + c[..., None] * local[:, 1]
    return np.stack([xs, ys], axis=-1)
