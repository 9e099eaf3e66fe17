"""The two-stage pseudo-closed-loop protocol (NAVSIM v2 Navhard, metrics ref. 4), adapted to our logs.

Stage 1 scores the real frame at `step` and its predecessor 0.5 s earlier. NAVSIM's stage 2 uses synthetic
follow-up frames rendered 4 s (and 3.5 s) later around pre-computed rollouts; we build them from the
stage-1 outcome: the simulated state of the submitted plan at 4.0 s (now_k) and 3.5 s (prev_k), perturbed
laterally and in speed, with the log's agents from that time (replayed by default; with the `reactive` scoring
option, IDM in both stages as NAVSIM) and a fresh map/centreline/reference per synthetic frame. Each pair is
weighted by the Gaussian (sigma^2 = 0.1 m^2) of the distance between its start and the submitted plan's
planned end point, uniform when those weights underflow.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from schemas.world_types import EpisodeLog
from scoring.pdms import ScoreResult, score_trajectory, simulate_plans
from scoring.scene import (
    HISTORY_STEPS,
    ScoringMode,
    ScoringScene,
    first_appearance_stopped,
    interpolated_history,
    remove_overlapping,
    route_centerline,
    scene_from_log,
)
from scoring.tracker import (
    AY,
    STEER,
    STEER_RATE,
    VX,
    YAW_ACCEL,
    YAW_RATE,
    rear_axle_to_center,
    relative_to_absolute,
)

Planner = Callable[[ScoringScene], np.ndarray]
SIGMA2 = 0.1
LATERAL_OFFSETS_M = (-1.0, -0.5, 0.0, 0.5, 1.0)
SPEED_FACTORS = (0.9, 1.0, 1.1)
STAGE_STEPS = 40  # 4 s at 10 Hz


@dataclass
class TwoStageResult:
    """Scores of both stages and the combined (Navhard-style) EPDMS."""

    stage1_now: ScoreResult
    stage1_prev: ScoreResult
    stage2_now: list[ScoreResult]
    stage2_prev: list[ScoreResult]
    weights_now: np.ndarray
    weights_prev: np.ndarray
    epdms_stage1: float
    epdms_stage2: float
    epdms: float


def _with_ec(res: ScoreResult, ec: float) -> ScoreResult:
    """EC of a (now, prev) pair is written to both frames; recompute EPDMS with it."""
    mult = res.nc_v2 * res.dac_v2 * res.ddc * res.tlc
    weighted = 5 * res.ep_v2 + 5 * res.ttc_v2 + 2 * res.lk + 2 * res.hc
    epdms = mult * weighted / 14 if np.isnan(ec) else mult * (weighted + 2 * ec) / 16
    return replace(res, ec=ec, epdms=float(epdms))


def gaussian_weights(end_xy: np.ndarray, starts_xy: np.ndarray) -> np.ndarray:
    """w_k ~ exp(-|e - s_k|^2 / (2 sigma^2)), normalised; uniform if the sum is ~0 or NaN (quirk 7)."""
    w = np.exp(-np.sum((starts_xy - end_xy[None]) ** 2, axis=1) / (2 * SIGMA2))
    total = w.sum()
    if not np.isfinite(total) or np.isclose(total, 0.0, atol=1e-8):
        return np.full(len(w), 1.0 / len(w))
    return w / total


def _perturbed(state: np.ndarray, lateral: float, speed_factor: float) -> np.ndarray:
    out = state.copy()
    out[0] += -np.sin(state[2]) * lateral
    out[1] += np.cos(state[2]) * lateral
    out[VX] = max(state[VX] * speed_factor, 0.0)
    out[[AY, STEER, STEER_RATE, YAW_RATE, YAW_ACCEL]] = 0.0  # as NAVSIM builds an initial state
    return out


def synthetic_scene(base: ScoringScene, state: np.ndarray, history: np.ndarray | None,
                    prev_state: np.ndarray | None) -> ScoringScene:
    """A stage-2 frame: `base`'s map and replayed agents, a new ego start, its own centreline and reference."""
    centerline, limit = route_centerline(base.map, state[:3])
    agents = remove_overlapping(base.agents, state, base.ego)
    return ScoringScene(
        initial_state=state, ego=base.ego, agents=agents, agent_ids=base.agent_ids,
        agent_stopped=first_appearance_stopped(agents), map=base.map, centerline=centerline,
        speed_limit_mps=limit, history=history, prev_state=prev_state, expert_poses=None, synthetic=True,
        meta={**base.meta, "synthetic": True}, mode=base.mode,
    )


def two_stage_score(log: EpisodeLog, step: int, planner: Planner,
                    lateral_offsets: tuple[float, ...] = LATERAL_OFFSETS_M,
                    speed_factors: tuple[float, ...] = SPEED_FACTORS, mode: str | ScoringMode | None = None
                    ) -> TwoStageResult:
    """Two-stage EPDMS of `planner` (scene -> (8, 3) ego-frame plan) from log step `step`; `mode` as
    scoring.scene.scoring_mode."""
    prev_step = step - 5
    if prev_step < HISTORY_STEPS:
        raise ValueError(f"step must be >= {HISTORY_STEPS + 5} (history and previous frame), got {step}")
    if step + 2 * STAGE_STEPS >= log.n_steps:
        raise ValueError(f"step {step} leaves less than 8 s of log (log has {log.n_steps} steps)")
    if not lateral_offsets or not speed_factors:
        raise ValueError("need at least one lateral offset and one speed factor")
    now, prev = scene_from_log(log, step, mode), scene_from_log(log, prev_step, mode)
    plan_now, plan_prev = np.asarray(planner(now), np.float64), np.asarray(planner(prev), np.float64)
    s1_now = score_trajectory(now, plan_now, previous_poses=plan_prev)
    s1_prev = _with_ec(score_trajectory(prev, plan_prev), s1_now.ec)
    # stage-1 outcome of the current frame's plan: its simulated states at 3.5 s and 4.0 s
    sim = rear_axle_to_center(simulate_plans(now, plan_now[None])[0], now.ego)  # scenes hold box-centre states
    base_now = scene_from_log(log, step + STAGE_STEPS, mode)
    base_prev = scene_from_log(log, step + STAGE_STEPS - 5, mode)
    s2_now, s2_prev, starts_now, starts_prev = [], [], [], []
    for lat in lateral_offsets:
        for sf in speed_factors:
            st_now = _perturbed(sim[STAGE_STEPS], lat, sf)
            st_prev = _perturbed(sim[STAGE_STEPS - 5], lat, sf)
            shift = st_now[:2] - sim[STAGE_STEPS, :2]
            hist = interpolated_history(sim[STAGE_STEPS - HISTORY_STEPS : STAGE_STEPS + 1])
            hist[:, :2] += shift
            hist_prev = interpolated_history(sim[STAGE_STEPS - 5 - HISTORY_STEPS : STAGE_STEPS - 4])
            hist_prev[:, :2] += shift
            sc_now = synthetic_scene(base_now, st_now, hist, st_prev)
            sc_prev = synthetic_scene(base_prev, st_prev, hist_prev, None)
            p_prev = np.asarray(planner(sc_prev), np.float64)
            r_now = score_trajectory(sc_now, planner(sc_now), previous_poses=p_prev)
            s2_now.append(r_now)
            s2_prev.append(_with_ec(score_trajectory(sc_prev, p_prev), r_now.ec))
            starts_now.append(st_now[:2])
            starts_prev.append(st_prev[:2])
    end_now = relative_to_absolute(now.pose, plan_now[-1])[:2]
    end_prev = relative_to_absolute(prev.pose, plan_prev[-1])[:2]
    w_now = gaussian_weights(end_now, np.array(starts_now))
    w_prev = gaussian_weights(end_prev, np.array(starts_prev))
    s2_now_mean = float(np.dot(w_now, [r.epdms for r in s2_now]))
    s2_prev_mean = float(np.dot(w_prev, [r.epdms for r in s2_prev]))
    combined = 0.5 * (s1_now.epdms * s2_now_mean + s1_prev.epdms * s2_prev_mean)
    return TwoStageResult(
        stage1_now=s1_now, stage1_prev=s1_prev, stage2_now=s2_now, stage2_prev=s2_prev,
        weights_now=w_now, weights_prev=w_prev,
        epdms_stage1=0.5 * (s1_now.epdms + s1_prev.epdms), epdms_stage2=0.5 * (s2_now_mean + s2_prev_mean),
        epdms=float(combined),
    )
