"""Simulated plans and their raw sub-metrics: the part of PDMS that needs no other planner.

`simulate_plans` tracks a batch of plans (LQR + bicycle), `raw_metrics` computes every sub-metric that does
not compare proposals, `ego_progress` normalises progress against a reference. Both the PDM-Closed-like
reference (scoring/reference.py) and the scorer (scoring/pdms.py) build on it, so neither imports the other
the wrong way.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scoring import metrics as m
from scoring.scene import ScoringScene
from scoring.tracker import SIM_STEPS, center_to_rear_axle, reference_from_center_plan, simulate

PLAN_INTERVAL_S = 0.5
TTC_LAST_STEP_V1 = SIM_STEPS
TTC_LAST_STEP_V2 = SIM_STEPS - max(m.TTC_OFFSETS)


@dataclass
class RawMetrics:
    """Unnormalised per-proposal metrics (B,) arrays, before EP normalisation and the human filter."""

    nc: np.ndarray
    dac: np.ndarray
    ddc: np.ndarray
    ddc_v1: np.ndarray
    tlc: np.ndarray
    ttc_v1: np.ndarray
    ttc_v2: np.ndarray
    lk: np.ndarray
    c: np.ndarray
    hc: np.ndarray
    progress: np.ndarray

    @property
    def mult_v1(self) -> np.ndarray:
        return self.nc * self.dac

    @property
    def mult_v2(self) -> np.ndarray:
        return self.nc * self.dac * self.ddc * self.tlc


def as_batch(poses_list: list[np.ndarray] | np.ndarray) -> np.ndarray:
    batch = np.asarray(poses_list, dtype=np.float64)
    if batch.ndim == 2:
        batch = batch[None]
    if batch.ndim != 3 or batch.shape[-1] != 3 or batch.shape[1] < 1 or batch.shape[0] < 1:
        raise ValueError(f"plans must be (N, 3) poses each (N >= 1), got array of shape {batch.shape}")
    if not np.all(np.isfinite(batch)):
        raise ValueError("plan poses must be finite (no NaN/inf)")
    return batch


def simulate_plans(scene: ScoringScene, poses: np.ndarray, interval_s: float = PLAN_INTERVAL_S,
                   initial_state: np.ndarray | None = None) -> np.ndarray:
    """(B, N, 3) ego-frame plans -> (B, 41, 11) simulated world states (LQR + bicycle).

    Plans and `initial_state` (default the scene's) are box-centre poses, as everywhere in the scene; the
    tracker runs at the rear axle, so the returned states are REAR-AXLE states (`box_corners` and the metrics
    take them as such; `scoring.tracker.rear_axle_to_center` converts them back).
    """
    state0 = scene.initial_state if initial_state is None else initial_state
    ref = reference_from_center_plan(state0[:3], as_batch(poses), interval_s, scene.ego)
    return simulate(center_to_rear_axle(state0, scene.ego), ref, scene.ego)


def raw_metrics(scene: ScoringScene, states: np.ndarray, with_history: bool = True) -> RawMetrics:
    """All sub-metrics that do not need other proposals (everything but EP and EC)."""
    areas = m.ego_areas(scene, states)
    b = states.shape[0]
    return RawMetrics(
        nc=m.no_at_fault_collision(scene, states, areas),
        dac=m.drivable_area_compliance(areas),
        ddc=m.driving_direction_compliance(areas, exclude_junctions=True),
        ddc_v1=m.driving_direction_compliance(areas, exclude_junctions=False),
        tlc=np.ones(b),  # no traffic lights in the embedded world
        ttc_v1=m.time_to_collision(scene, states, areas, TTC_LAST_STEP_V1),
        ttc_v2=m.time_to_collision(scene, states, areas, TTC_LAST_STEP_V2),
        lk=m.lane_keeping(scene, areas),
        c=m.comfort(states, v2=False),
        hc=m.history_comfort(scene, states) if with_history else np.ones(b),
        progress=m.raw_progress(scene, areas),
    )


def ego_progress(raw: RawMetrics, ref_masked_v1: float | np.ndarray, ref_masked_v2: float | np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray]:
    """EP v1 (masked, ref. 2.4) and v2 (unmasked, clipped, ref. 3.4) against the reference's masked progress
    (one per scene, or one per plan where each plan has its own reactive traffic)."""
    masked1 = raw.progress * raw.mult_v1
    mx1 = np.maximum(ref_masked_v1, masked1)
    ep1 = np.where(mx1 > m.PROGRESS_THRESHOLD_M, masked1 / np.maximum(mx1, 1e-9), np.where(raw.mult_v1 > 0, 1.0, 0.0))
    mx2 = np.maximum(ref_masked_v2, raw.progress * raw.mult_v2)
    ep2 = np.where(mx2 > m.PROGRESS_THRESHOLD_M, np.clip(raw.progress / np.maximum(mx2, 1e-9), 0, 1), 1.0)
    return ep1, ep2
