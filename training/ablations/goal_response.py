"""`mimir ablate goal-response`: does the planner follow its goal? One sampling path, paired per sample.


For each sample of a dataset and each planner:
- one-path ADE and FDE (the inference path: `EvalPlanner.plan`, fixed noise seed) goal-free, with the oracle goal (the
  logged 4 s position, b = ORACLE_B) and with the planner's own guidance goal; the oracle / goal-free ratio with a
  bootstrap 95% interval, and the paired differences;
- the goal response: the oracle goal is moved sideways by +-LAT_SHIFT_M and forward/back by +-LON_SHIFT_M, and the
  plan end's shift along that axis per metre of goal shift is measured at each b in RESPONSE_B (the same b on both
  axes). 1 = the plan ends where the goal moved to, 0 = the goal is ignored. The lateral response is also reported
  over the shifted goals that lie on the true drivable area only (`resp_lat_onroad_b*`): where a goal moved off the
  road is not followed, staying on the road and following the goal pull apart, and the two are told apart.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from typing import Any

import numpy as np
from tqdm import tqdm

from training.ablations.planners import ALL_PLANNERS
from training.jobs import spread
from training.planners import check_poses, get_planner
from world.dataset import SampleReader

NAME = "goal-response"
ORACLE_B = 0.5
RESPONSE_B = (0.5, 1.0, 8.0)
LAT_SHIFT_M = 5.0
LON_SHIFT_M = 10.0
GOAL_FREE_ONLY = ("diffusiondrive",)


def _errors(poses: np.ndarray, truth: np.ndarray) -> tuple[float, float]:
    """(ADE, FDE) in metres."""
    d = np.linalg.norm(poses[:, :2] - truth[:, :2], axis=1)
    return float(d.mean()), float(d[-1])


def sample_response(pl: Any, sample: dict[str, np.ndarray], truth: np.ndarray, lat_shift_m: float = LAT_SHIFT_M,
                    lon_shift_m: float = LON_SHIFT_M,
                    on_road: Callable[[np.ndarray], bool] | None = None) -> dict[str, Any]:
    """ADE goal-free / oracle / guidance and the per-metre end shifts of one sample (see the module docstring).
    `on_road(goal_xy)` (ego frame) says whether a shifted goal lies on the drivable area; with it, the lateral
    response over the on-road shifted goals is added (NaN when neither lies on the road)."""
    def plan(goal: tuple[np.ndarray, np.ndarray] | None) -> np.ndarray:
        return check_poses(pl.plan(sample, None, goal))

    end = np.asarray(truth[-1, :2], np.float64)
    out: dict[str, Any] = {}
    out["ade_none"], out["fde_none"] = _errors(plan(None), truth)
    if not pl.guided:
        return out
    out["ade_oracle"], out["fde_oracle"] = _errors(plan((end, np.full(2, ORACLE_B))), truth)
    g = pl.guide(sample)
    out["ade_guidance"], out["fde_guidance"] = _errors(plan((np.asarray(g["mu"]), np.asarray(g["b"]))), truth)
    lat_on = None
    if on_road is not None:
        lat_on = [bool(on_road(end + np.array([0.0, sign * lat_shift_m]))) for sign in (1.0, -1.0)]
        out["lat_goals_on_road"] = int(sum(lat_on))
    for b in RESPONSE_B:
        bb = np.full(2, b)
        base = plan((end, bb))[-1, :2]
        for axis, name, shift in ((1, "lat", lat_shift_m), (0, "lon", lon_shift_m)):
            moved = []
            for sign in (1.0, -1.0):
                goal = end.copy()
                goal[axis] += sign * shift
                moved.append((plan((goal, bb))[-1, axis] - base[axis]) / (sign * shift))
            out[f"resp_{name}_b{b:g}"] = float(np.mean(moved))
            if name == "lat" and lat_on is not None:
                kept = [m for m, ok in zip(moved, lat_on, strict=True) if ok]
                out[f"resp_lat_onroad_b{b:g}"] = float(np.mean(kept)) if kept else float("nan")
    return out


def goal_on_road(reader: SampleReader, sample: dict[str, np.ndarray], logs: dict[int, Any]
                 ) -> Callable[[np.ndarray], bool]:
    """Whether an ego-frame goal of `sample` lies on its episode's true drivable area (logs cached per episode)."""
    from schemas.geometry import relative_to_absolute

    ep = int(sample["episode"])
    if ep not in logs:
        logs[ep] = reader.log(ep)
    log = logs[ep]
    pose = np.asarray(log.ego[int(sample["step"]), :3], np.float64)

    def check(goal_xy: np.ndarray) -> bool:
        world = relative_to_absolute(pose, np.array([[float(goal_xy[0]), float(goal_xy[1]), 0.0]]))
        return bool(log.geometry.in_drivable(world[:, :2])[0])

    return check


def _ratio_ci(num: np.ndarray, den: np.ndarray, seed: int = 0, n_boot: int = 2000) -> tuple[float, float, float]:
    """mean(num) / mean(den) and its paired bootstrap 95% interval."""
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(num), (n_boot, len(num)))
    boots = num[idx].mean(axis=1) / np.maximum(den[idx].mean(axis=1), 1e-9)
    return float(num.mean() / max(den.mean(), 1e-9)), float(np.quantile(boots, 0.025)), float(np.quantile(boots, 0.975))


def _mean_ci(v: np.ndarray) -> tuple[float, float]:
    return float(v.mean()), float(1.96 * v.std(ddof=1) / np.sqrt(len(v))) if len(v) > 1 else 0.0


def table(args: argparse.Namespace) -> dict[str, Any]:
    if not args.data:
        raise ValueError("the goal-response table needs --data DIR (a dataset with the logged 4 s trajectory)")
    lat, lon = (float(v if v is not None else default) for v, default in
                ((getattr(args, "lat_shift", None), LAT_SHIFT_M), (getattr(args, "lon_shift", None), LON_SHIFT_M)))
    if not (np.isfinite(lat) and np.isfinite(lon) and lat > 0 and lon > 0):
        raise ValueError(f"--lat-shift and --lon-shift must be > 0 metres, got {lat:g} and {lon:g}")
    reader = SampleReader(args.data)
    idx = spread(list(range(len(reader))), args.max_samples or 250)

    names = [p.strip() for p in args.planners.split(",") if p.strip()]
    if names == list(ALL_PLANNERS):  # the --planners default is every row; here only the learned diffusion ones
        names = ["diffusiondrive", "goalflow", "mimir"]
    report: dict[str, Any] = {"table": "goal-response", "data": args.data, "checkpoint_dir": args.checkpoint_dir,
                              "oracle_b": ORACLE_B, "response_b": list(RESPONSE_B), "lat_shift_m": lat,
                              "lon_shift_m": lon, "rows": {}}
    for name in names:
        pl = get_planner(name, args.checkpoint_dir, getattr(args, "device", "cpu"))
        if not pl.uses_sample:
            raise ValueError(f"planner {name!r} plans from the privileged scene, not from sensors: no goal to follow")
        recs = []
        logs: dict[int, Any] = {}
        for i in tqdm(idx, desc=f"goal-response {name}", disable=args.no_progress, dynamic_ncols=True):
            s = reader[i]
            sample = {k: s[k] for k in ("camera", "lidar_bev", "ego_status")}
            recs.append(sample_response(pl, sample, np.asarray(s["trajectory"], np.float64), lat, lon,
                                        goal_on_road(reader, s, logs)))
        row: dict[str, Any] = {"n": len(recs), "per_sample": recs}
        for err in ("ade", "fde"):
            none = np.array([r[f"{err}_none"] for r in recs])
            row[f"{err}_none_m"] = _mean_ci(none)
            if pl.guided:
                for key in (f"{err}_oracle", f"{err}_guidance"):
                    v = np.array([r[key] for r in recs])
                    row[f"{key}_m"] = _mean_ci(v)
                    row[f"{key}_minus_none_m"] = _mean_ci(v - none)
                    row[f"{key}_over_none"] = _ratio_ci(v, none)
            for key in recs[0]:
                if key.startswith("resp_"):
                    v = np.array([r[key] for r in recs], np.float64)
                    row[key] = _mean_ci(v[np.isfinite(v)]) if np.isfinite(v).any() else (float("nan"), 0.0)
                    if key.startswith("resp_lat_onroad_"):
                        row[f"n_{key}"] = int(np.isfinite(v).sum())
            if "lat_goals_on_road" in recs[0]:
                row["lat_goals_on_road_share"] = float(np.mean([r["lat_goals_on_road"] for r in recs]) / 2)
        report["rows"][name] = row
    return report


def _ci(v: tuple[float, float], digits: int = 2) -> str:
    return f"{v[0]:.{digits}f} ± {v[1]:.{digits}f}"


def markdown(report: dict[str, Any]) -> list[str]:
    lines = [f"Goal use on one sampling path ({report['data']}; oracle = logged 4 s position with b = "
             f"{report['oracle_b']} m; ± = 95% interval; ratio interval by paired bootstrap)", "",
             "| planner | error | n | goal-free (m) | oracle (m) | guidance (m) | oracle / goal-free | "
             "guidance - goal-free (m) |", "|---|---|---|---|---|---|---|---|"]
    for name, r in report["rows"].items():
        for err in ("ade", "fde"):
            head = f"| {name} | {err.upper()} | {r['n']} | {_ci(r[f'{err}_none_m'])} |"
            if f"{err}_oracle_m" not in r:
                lines.append(f"{head} - | - | - | - |")
                continue
            ratio, diff = r[f"{err}_oracle_over_none"], _ci(r[f"{err}_guidance_minus_none_m"])
            lines.append(f"{head} {_ci(r[f'{err}_oracle_m'])} | {_ci(r[f'{err}_guidance_m'])} | "
                         f"{ratio[0]:.2f} [{ratio[1]:.2f}, {ratio[2]:.2f}] | {diff} |")
    bs = report["response_b"]
    lines += ["", f"Goal response: plan-end shift per metre of goal shift (lateral ±{report['lat_shift_m']:g} m, "
              f"longitudinal ±{report['lon_shift_m']:g} m) at b = " + ", ".join(f"{b:g}" for b in bs) + " m", "",
              "| planner | " + " | ".join(f"lat b={b:g}" for b in bs) + " | " +
              " | ".join(f"lon b={b:g}" for b in bs) + " |", "|---|" + "---|" * (2 * len(bs))]
    for name, r in report["rows"].items():
        if f"resp_lat_b{bs[0]:g}" not in r:
            continue
        cells = [_ci(r[f"resp_{ax}_b{b:g}"]) for ax in ("lat", "lon") for b in bs]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    onroad = {n: r for n, r in report["rows"].items() if f"resp_lat_onroad_b{bs[0]:g}" in r}
    if onroad:
        lines += ["", "Lateral response over the shifted goals on the true drivable area only (n = samples with at "
                  "least one of the two on the road)", "",
                  "| planner | shifted goals on the road | " + " | ".join(f"lat b={b:g} (n)" for b in bs) + " |",
                  "|---|---|" + "---|" * len(bs)]
        for name, r in onroad.items():
            cells = [f"{_ci(r[f'resp_lat_onroad_b{b:g}'])} ({r[f'n_resp_lat_onroad_b{b:g}']})" for b in bs]
            lines.append(f"| {name} | {r['lat_goals_on_road_share']:.2f} | " + " | ".join(cells) + " |")
    return lines
