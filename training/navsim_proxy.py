"""Open-loop scores on converted OpenScene data: an UNOFFICIAL proxy, never a PDMS.

`mimir eval --protocol open --data DIR` lands here when DIR was written by `mimir data navsim`. Our scorer does not
build NAVSIM's metric cache from nuPlan maps (the converter reads maps only for the BEV target), so NAVSIM's DAC,
DDC, TLC, LK and EP (centreline progress against PDM-Closed) are not computed, NC and TTC only as a map-free
contact check, and no PDMS or EPDMS is reported. What is computed, per sample, from the logged rear-axle
trajectory and the logged vehicle boxes:

- l2_{1,2,3,4}s_m, ade_m, fde_m: distance of the plan's poses to the logged ones;
- collision_free: 0 if the ego box (NAVSIM's Pacifica, 5.176 x 2.297 m, rear axle 1.461 m behind its centre)
  along the tracked plan touches a logged vehicle box at any of the 8 future frames (any contact, not at-fault);
- comfort: NAVSIM v1's C on the plan as NAVSIM tracks it (LQR + kinematic bicycle, scoring.tracker).
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from scoring import metrics
from scoring.tracker import AX, AY, STATE_DIM, VX, VY, EgoParams, box_corners, reference_from_plan, simulate

PACIFICA = EgoParams(length_m=5.176, width_m=2.297)
MISSING = ("no_at_fault_collisions (NC, needs the map's lane/intersection classes)", "drivable_area_compliance",
           "driving_direction_compliance", "traffic_light_compliance", "ego_progress",
           "time_to_collision_within_bound", "lane_keeping", "history_comfort", "two_frame_extended_comfort")
SIM_STEPS_PER_POSE = 5  # 0.5 s poses on the tracker's 0.1 s grid


def sample_scores(plan: np.ndarray, sample: dict[str, np.ndarray]) -> dict[str, float]:
    """The proxy sub-scores of one plan (8, 3) against one converted sample (module docstring)."""
    gt = sample["trajectory"].astype(np.float64)
    err = np.linalg.norm(plan[:, :2] - gt[:, :2], axis=1)
    out = {f"l2_{k}s_m": float(err[2 * k - 1]) for k in (1, 2, 3, 4)}
    out.update(ade_m=float(err.mean()), fde_m=float(err[-1]))
    state0 = np.zeros(STATE_DIM)
    st = sample["ego_status"].astype(np.float64)
    state0[VX], state0[VY], state0[AX], state0[AY] = st[4], st[5], st[6], st[7]
    states = simulate(state0, reference_from_plan(np.zeros(3), plan[None]), PACIFICA)  # (1, 41, 11), rear axle
    out["comfort"] = float(metrics.comfort(states, v2=False)[0])
    ego = box_corners(states[0, SIM_STEPS_PER_POSE::SIM_STEPS_PER_POSE], PACIFICA)  # (8, 4, 2)
    hit = False
    for slot in np.nonzero(sample["agents_mask"])[0]:
        length, width = float(sample["agents"][slot, 3]), float(sample["agents"][slot, 4])
        seen = sample["agents_future_mask"][slot]
        if not seen.any():
            continue
        box = EgoParams(length_m=length, width_m=width, rear_axle_to_center_m=0.0)
        corners = box_corners(sample["agents_future"][slot].astype(np.float64), box)
        if metrics.boxes_overlap(ego[seen], corners[seen]).any():
            hit = True
            break
    out["collision_free"] = 0.0 if hit else 1.0
    return out


def load_planner(data: str, planner_name: str, checkpoint_dir: str | None, device: str) -> tuple[Any, Any]:
    """(SampleReader of converted OpenScene data, a learned planner of the data's preset), or a one-line error."""
    from training.planners import get_planner
    from world.dataset import SampleReader

    reader = SampleReader(data)
    planner = get_planner(planner_name, checkpoint_dir, device)
    if not planner.uses_sample:
        raise ValueError(f"planner {planner_name!r} plans from the scoring scene, which needs nuPlan maps; on "
                         "converted OpenScene data use a learned planner")
    if planner.preset and planner.preset != reader.manifest["preset"]:
        raise ValueError(f"planner {planner_name!r} expects preset {planner.preset!r}, {data} holds "
                         f"{reader.manifest['preset']!r} samples (convert with --preset {planner.preset})")
    return reader, planner


def planned_samples(reader: Any, planner: Any, episodes: list[dict[str, Any]], max_per_episode: int | None,
                    counters: dict[str, int]) -> Any:
    """(token, log name, step, plan (8, 3), sample) for the samples of `episodes`, in log then step (timestamp)
    order; a garbage plan is the stop plan, counted in `counters` (training.planners.safe_plan)."""
    from training.jobs import spread
    from training.planners import safe_plan

    for e in episodes:
        idx = list(range(e["first_sample"], e["first_sample"] + e["n_samples"]))
        for i in spread(idx, max_per_episode):
            s = reader[i]
            plan = safe_plan(counters, planner.plan_frame, {k: s[k] for k in ("camera", "lidar_bev", "ego_status")},
                             None)
            yield e["tokens"][i - e["first_sample"]], e.get("log_name", ""), int(s["step"]), plan, s


def run_proxy(args: argparse.Namespace, planner_name: str) -> int:
    """`mimir eval --protocol open --data <navsim dataset>`: proxy scores to --json, a one-line summary."""
    from training.jobs import jsonable

    if args.protocol != "open":
        raise ValueError(f"{args.data} is converted OpenScene data: only --protocol open works on it (no maps, so "
                         "no synthetic stage-2 scenes and no closed loop)")
    reader, planner = load_planner(args.data, planner_name, args.checkpoint_dir, args.device)
    episodes = reader.episodes[: args.episodes] if args.episodes is not None else reader.episodes
    t0 = time.perf_counter()
    counters: dict[str, int] = {}
    records = [{"token": token, **sample_scores(plan, s)}
               for token, _, _, plan, s in planned_samples(reader, planner, episodes, args.max_samples_per_episode,
                                                           counters)]
    wall = time.perf_counter() - t0
    keys = [k for k in records[0] if k != "token"] if records else []
    means = {k: float(np.mean([r[k] for r in records])) for k in keys}
    report = {"planner": planner_name, "protocol": "open", "official": False,
              "proxy": "converted OpenScene data: displacement, contact with logged vehicle boxes, comfort",
              "n": len(records), "episodes": len(episodes), "pdms": None, "epdms": None, "metrics": means,
              "missing_sub_scores": list(MISSING), "counters": counters, "data": args.data,
              "checkpoint_dir": args.checkpoint_dir, "preset": reader.manifest["preset"], "wall_s": wall,
              "records": records}
    path = Path(args.json)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(jsonable(report), indent=1))
    shown = " ".join(f"{k}={v:.3f}" for k, v in means.items() if math.isfinite(v))
    print(f"{planner_name} open on {args.data}: n={len(records)} UNOFFICIAL proxy (not a PDMS: no metric cache "
          f"from nuPlan maps here; NAVSIM's run_pdm_score gives the official one): "
          f"{shown} in {wall:.1f} s -> {path}")
    print("missing sub-scores: " + ", ".join(m.split(" ")[0] for m in MISSING))
    return 0
