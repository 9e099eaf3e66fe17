"""PDMS (NAVSIM v1) and EPDMS (NAVSIM v2) of submitted plans on a ScoringScene (metrics ref. 2.7, 3.8).

`score_many` is the workhorse: it simulates every proposal in one batch and shares the per-scene work
(agent boxes, map, the PDM-Closed-like reference's progress, the human-filter run), so the reference
planner and candidate rankers score many plans cheaply. TLC is always 1: the embedded world has no
traffic lights, so no red-light polygon can ever be entered.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace

import numpy as np

from scoring import metrics as m
from scoring.reactive import reactive_agents
from scoring.reference import reference_states
from scoring.rollout import PLAN_INTERVAL_S, RawMetrics, as_batch, ego_progress, raw_metrics, simulate_plans
from scoring.scene import ScoringScene

__all__ = ["ScoreResult", "human_metrics", "reference_progress", "score_many", "score_trajectory", "simulate_plans"]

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


def reference_progress(scene: ScoringScene) -> tuple[float, float]:
    """Masked progress (v1, v2) of the PDM-Closed-like reference, computed once per scene."""
    if "ref_progress" not in scene.cache:
        states = reference_states(scene)
        raw = raw_metrics(scene, states, with_history=False)
        scene.cache["ref_progress"] = (float(raw.progress[0] * raw.mult_v1[0]),
                                       float(raw.progress[0] * raw.mult_v2[0]))
    return scene.cache["ref_progress"]  # type: ignore[return-value]


def human_metrics(scene: ScoringScene) -> RawMetrics | None:
    """The human filter's run (ref. 3.7): the logged future, simulated and scored alone, without history
    (with reactive traffic, against the traffic's reaction to the human's run, as upstream)."""
    if scene.synthetic or scene.expert_poses is None:
        return None
    if "human" not in scene.cache:
        states = simulate_plans(scene, scene.expert_poses[None])
        view = with_agents(scene, reactive_agents(scene, states)[0]) if scene.mode.reactive_traffic else scene
        scene.cache["human"] = raw_metrics(view, states, with_history=False)
    return scene.cache["human"]  # type: ignore[return-value]


def with_agents(scene: ScoringScene, agents: np.ndarray) -> ScoringScene:
    """`scene` with other agent rows (one plan's reactive traffic) and a fresh cache for their boxes."""
    return replace(scene, agents=agents, cache={})


def _reactive_raw(scene: ScoringScene, states: np.ndarray) -> tuple[RawMetrics, np.ndarray, np.ndarray]:
    """Raw metrics of B plans, each against the traffic's reaction to it, and the reference's masked progress
    (v1, v2) in that same traffic: upstream scores PDM-Closed next to the agent in the agent's environment."""
    ref = reference_states(scene)
    agents = reactive_agents(scene, states)
    plans, ref1, ref2 = [], np.zeros(states.shape[0]), np.zeros(states.shape[0])
    for i in range(states.shape[0]):
        raw = raw_metrics(with_agents(scene, agents[i]), np.concatenate([states[i : i + 1], ref]))
        plans.append(raw)
        ref1[i], ref2[i] = raw.progress[1] * raw.mult_v1[1], raw.progress[1] * raw.mult_v2[1]
    joined = RawMetrics(**{f.name: np.array([getattr(r, f.name)[0] for r in plans]) for f in fields(RawMetrics)})
    return joined, ref1, ref2


def score_many(scene: ScoringScene, poses_list: list[np.ndarray] | np.ndarray,
               previous_poses: list[np.ndarray | None] | None = None,
               interval_s: float = PLAN_INTERVAL_S) -> list[ScoreResult]:
    """Score B plans on one scene; `previous_poses[i]` is plan i's predecessor 0.5 s earlier (for EC)."""
    batch = as_batch(poses_list)
    if previous_poses is not None and len(previous_poses) != batch.shape[0]:
        raise ValueError(f"previous_poses has {len(previous_poses)} entries for {batch.shape[0]} plans")
    states = simulate_plans(scene, batch, interval_s)
    if scene.mode.reactive_traffic:
        raw, ref1_b, ref2_b = _reactive_raw(scene, states)
        ep1, ep2 = ego_progress(raw, ref1_b, ref2_b)
    else:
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
