"""PDMS (NAVSIM v1) and EPDMS (NAVSIM v2) of submitted plans on a ScoringScene (metrics ref. 2.7, 3.8).

`score_many` is the workhorse: it simulates every proposal in one batch and shares the per-scene work
(agent boxes, map, the PDM-Closed-like reference's progress, the human-filter run), so the reference
planner and candidate rankers score many plans cheaply. TLC is always 1: the embedded world has no
traffic lights, so no red-light polygon can ever be entered.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from scoring import metrics as m
from scoring.scene import ScoringScene
from scoring.tracker import SIM_STEPS, center_to_rear_axle, reference_from_center_plan, simulate

PLAN_INTERVAL_S = 0.5
TTC_LAST_STEP_V1 = SIM_STEPS
TTC_LAST_STEP_V2 = SIM_STEPS - max(m.TTC_OFFSETS)


@dataclass
class ScoreResult:
    """Every sub-metric of one plan. v1 fields feed `pdms`; `*_v2` and the new metrics feed `epdms`.

    The v2 columns are human-filtered on real scenes (ref. 3.7); the v1 columns never are (v1.1 has no filter).
    """

    nc: float
    dac: float
    ttc: float
    ep: float
    c: float
    ddc_v1: float  # reported, weight 0 in PDMS
    nc_v2: float
    dac_v2: float
    ddc: float
    tlc: float
    ep_v2: float
    ttc_v2: float
    lk: float
    hc: float
    ec: float  # NaN without a previous plan; EPDMS then drops its weight
    progress_m: float
    pdms: float
    epdms: float

    def as_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in asdict(self).items()}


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


def _as_batch(poses_list: list[np.ndarray] | np.ndarray) -> np.ndarray:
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
    ref = reference_from_center_plan(state0[:3], _as_batch(poses), interval_s, scene.ego)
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


def ego_progress(raw: RawMetrics, ref_masked_v1: float, ref_masked_v2: float) -> tuple[np.ndarray, np.ndarray]:
    """EP v1 (masked, ref. 2.4) and v2 (unmasked, clipped, ref. 3.4) against the reference's masked progress."""
    masked1 = raw.progress * raw.mult_v1
    mx1 = np.maximum(ref_masked_v1, masked1)
    ep1 = np.where(mx1 > m.PROGRESS_THRESHOLD_M, masked1 / np.maximum(mx1, 1e-9), np.where(raw.mult_v1 > 0, 1.0, 0.0))
    mx2 = np.maximum(ref_masked_v2, raw.progress * raw.mult_v2)
    ep2 = np.where(mx2 > m.PROGRESS_THRESHOLD_M, np.clip(raw.progress / np.maximum(mx2, 1e-9), 0, 1), 1.0)
    return ep1, ep2


def reference_progress(scene: ScoringScene) -> tuple[float, float]:
    """Masked progress (v1, v2) of the PDM-Closed-like reference, computed once per scene."""
    if "ref_progress" not in scene.cache:
        from scoring.reference import reference_states

        states = reference_states(scene)
        raw = raw_metrics(scene, states, with_history=False)
        scene.cache["ref_progress"] = (float(raw.progress[0] * raw.mult_v1[0]),
                                       float(raw.progress[0] * raw.mult_v2[0]))
    return scene.cache["ref_progress"]  # type: ignore[return-value]


def human_metrics(scene: ScoringScene) -> RawMetrics | None:
    """The human filter's run (ref. 3.7): the logged future, simulated and scored alone, without history."""
    if scene.synthetic or scene.expert_poses is None:
        return None
    if "human" not in scene.cache:
        states = simulate_plans(scene, scene.expert_poses[None])
        scene.cache["human"] = raw_metrics(scene, states, with_history=False)
    return scene.cache["human"]  # type: ignore[return-value]


def score_many(scene: ScoringScene, poses_list: list[np.ndarray] | np.ndarray,
               previous_poses: list[np.ndarray | None] | None = None,
               interval_s: float = PLAN_INTERVAL_S) -> list[ScoreResult]:
    """Score B plans on one scene; `previous_poses[i]` is plan i's predecessor 0.5 s earlier (for EC)."""
    batch = _as_batch(poses_list)
    if previous_poses is not None and len(previous_poses) != batch.shape[0]:
        raise ValueError(f"previous_poses has {len(previous_poses)} entries for {batch.shape[0]} plans")
    states = simulate_plans(scene, batch, interval_s)
    raw = raw_metrics(scene, states)
    ref1, ref2 = reference_progress(scene)
    ep1, ep2 = ego_progress(raw, ref1, ref2)
    ec = np.full(batch.shape[0], np.nan)
    if previous_poses is not None and any(p is not None for p in previous_poses):
        if scene.prev_state is None:
            raise ValueError("previous plans given but the scene has no ego state 0.5 s earlier")
        idx = [i for i, p in enumerate(previous_poses) if p is not None]
        prev_states = simulate_plans(scene, np.stack([previous_poses[i] for i in idx]), interval_s,
                                     initial_state=scene.prev_state)
        ec[idx] = m.extended_comfort(states[idx], prev_states)
    v2 = {"nc": raw.nc.copy(), "dac": raw.dac.copy(), "ddc": raw.ddc.copy(), "tlc": raw.tlc.copy(),
          "ep": ep2.copy(), "ttc": raw.ttc_v2.copy(), "lk": raw.lk.copy(), "hc": raw.hc.copy()}
    human = human_metrics(scene)
    if human is not None:
        human_cols = {"nc": human.nc, "dac": human.dac, "ddc": human.ddc, "tlc": human.tlc, "ep": np.ones(1),
                      "ttc": human.ttc_v2, "lk": human.lk, "hc": np.ones(1)}
        for key, hval in human_cols.items():
            if float(hval[0]) == 0.0:
                v2[key][:] = 1.0
    pdms = raw.nc * raw.dac * (5 * raw.ttc_v1 + 5 * ep1 + 2 * raw.c) / 12
    weighted = 5 * v2["ep"] + 5 * v2["ttc"] + 2 * v2["lk"] + 2 * v2["hc"]
    mult2 = v2["nc"] * v2["dac"] * v2["ddc"] * v2["tlc"]
    epdms = np.where(np.isnan(ec), mult2 * weighted / 14, mult2 * (weighted + 2 * np.nan_to_num(ec)) / 16)
    out = []
    for i in range(batch.shape[0]):
        out.append(ScoreResult(
            nc=raw.nc[i], dac=raw.dac[i], ttc=raw.ttc_v1[i], ep=ep1[i], c=raw.c[i], ddc_v1=raw.ddc_v1[i],
            nc_v2=v2["nc"][i], dac_v2=v2["dac"][i], ddc=v2["ddc"][i], tlc=v2["tlc"][i], ep_v2=v2["ep"][i],
            ttc_v2=v2["ttc"][i], lk=v2["lk"][i], hc=v2["hc"][i], ec=ec[i], progress_m=raw.progress[i],
            pdms=pdms[i], epdms=epdms[i],
        ))
    return out


def score_trajectory(scene: ScoringScene, poses: np.ndarray, previous_poses: np.ndarray | None = None
                     ) -> ScoreResult:
    """Score one (8, 3) ego-frame plan (0.5 s apart); `previous_poses` is the plan of 0.5 s earlier (EC)."""
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 2 or poses.shape[1] != 3:
        raise ValueError(f"poses must have shape (N, 3), got {poses.shape}")
    return score_many(scene, poses[None], None if previous_poses is None else [previous_poses])[0]
