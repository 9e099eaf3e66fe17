"""`goals` table: goal quality of a guidance net on a dataset: L2 error at 4 s of the raw and refined goal,
Spearman correlation between the predicted b and the actual error, the DAC head against the world's exact map
(how often it calls an off-road candidate on-road, and whether the chosen goal's footprint is off the road), a
b-vs-error plot and BEV pictures of confident and uncertain wrong goals."""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from schemas.messages import Guidance, Plan, Truth
from training.ablations.common import (
    STRIDE,
    fmt,
    header,
    pyplot,
)
from training.data import map_dac_targets
from training.jobs import (
    spread,
)
from training.planners import get_planner
from world.dataset import SampleReader
from world.pictures import VizFrame, draw_frame

NAME = "goals"
DAC_TOP_K = 64  # the DAC head is judged where it matters: on the candidates the distance head ranks highest


def table(args: argparse.Namespace) -> dict[str, Any]:
    """Goal quality on a dataset: raw / refined goal L2 error at 4 s, Spearman(b, error), plot, BEV examples."""
    from scipy.stats import spearmanr


    if not args.data:
        raise ValueError("the goals table needs --data DIR (a dataset with the logged 4 s trajectory)")
    reader = SampleReader(args.data)
    idx = spread(list(range(len(reader))), args.max_samples)
    report: dict[str, Any] = {"table": "goals", "data": args.data, "checkpoint_dir": args.checkpoint_dir, "rows": {}}
    on_road_by_vocab: dict[str, np.ndarray] = {}  # rows that share a vocabulary share its exact targets
    for name in [p.strip() for p in args.planners.split(",") if p.strip()]:
        pl = get_planner(name, args.checkpoint_dir, args.device)
        if not pl.guided or pl.guidance is None:
            raise ValueError(f"planner {name!r} has no guidance net")
        raw_err, mu_err, bs, err_xy, meta = [], [], [], [], []
        vid = str(pl.guidance.vocab_id)
        if vid not in on_road_by_vocab:  # (N, K): the exact map, from the logs
            on_road_by_vocab[vid] = map_dac_targets(args.data, pl.guidance.vocab_poses)
        on_road = on_road_by_vocab[vid]
        dac_top: list[np.ndarray] = []
        road_top: list[np.ndarray] = []
        chosen_off: list[bool] = []
        for i in idx:
            s = reader[i]
            out = pl.guidance.infer({k: s[k] for k in ("camera", "lidar_bev", "ego_status")})
            top = np.argsort(-np.asarray(out["goal_scores"]))[:DAC_TOP_K]  # the candidates the distance head likes
            dac_top.append(np.asarray(out["dac_scores"], np.float64)[top])
            road_top.append(on_road[i, top])
            chosen = int(np.argmin(np.linalg.norm(pl.guidance.vocabulary[:, :2] - out["raw_goal"], axis=1)))
            chosen_off.append(not bool(on_road[i, chosen]))
            truth = np.asarray(s["trajectory"][-1, :2], np.float64)
            raw_err.append(float(np.hypot(*(out["raw_goal"] - truth))))
            mu_err.append(float(np.hypot(*(out["mu"] - truth))))
            err_xy.append(np.abs(out["mu"] - truth))
            bs.append(np.asarray(out["b"], np.float64))
            meta.append((i, int(s["episode"]), int(s["step"]), out))
        b = np.array(bs)
        e = np.array(mu_err)
        exy = np.array(err_xy)
        b_mean = b.mean(axis=1)
        rho, pval = spearmanr(b_mean, e)
        rho_x = spearmanr(b[:, 0], exy[:, 0])
        rho_y = spearmanr(b[:, 1], exy[:, 1])
        row = {"n": len(idx), "raw_goal_l2_m": float(np.mean(raw_err)), "mu_l2_m": float(e.mean()),
               "raw_goal_l2_median_m": float(np.median(raw_err)), "mu_l2_median_m": float(np.median(e)),
               "b_mean": [float(v) for v in b.mean(axis=0)],
               "spearman_b_vs_err": float(rho), "spearman_p": float(pval),
               "spearman_bx_vs_errx": float(rho_x[0]), "spearman_by_vs_erry": float(rho_y[0]),
               "err_by_b_quartile_m": _by_quartile(b_mean, e),
               **dac_against_map(np.concatenate(dac_top), np.concatenate(road_top), chosen_off)}
        report["rows"][name] = row
        if args.plot_dir and name == args.planners.split(",")[-1].strip():
            report["plot"] = _plot_b_vs_err(b_mean, e, Path(args.plot_dir) / "goal_b_vs_error.png", name, rho)
            report["bev"] = _bev_examples(reader, meta, b_mean, e, Path(args.plot_dir), args.bev_examples,
                                          lambda smp, o, pl=pl: pl.plan(smp, None, (o["mu"], o["b"])))
    return report


def dac_against_map(dac: np.ndarray, on_road: np.ndarray, chosen_off: list[bool]) -> dict[str, Any]:
    """The DAC head over the top-K distance candidates against the exact map: the share of off-road candidates
    it calls on-road (p > 0.5), its AUC, and the share of chosen goals whose footprint is off the road."""
    off = ~on_road
    npos, nneg = int(on_road.sum()), int(off.sum())
    auc = None
    if npos and nneg:
        from scipy.stats import rankdata

        ranks = rankdata(dac)
        auc = float((ranks[on_road].sum() - npos * (npos + 1) / 2) / (npos * nneg))
    return {"dac_top_k": DAC_TOP_K, "dac_candidates_off_road": float(off.mean()) if off.size else None,
            "dac_false_on_road": float((dac[off] > 0.5).mean()) if nneg else None, "dac_auc": auc,
            "goal_footprint_off_road": float(np.mean(chosen_off)) if chosen_off else None}


def _by_quartile(b: np.ndarray, e: np.ndarray) -> list[dict[str, float]]:
    qs = np.quantile(b, [0, 0.25, 0.5, 0.75, 1.0])
    out = []
    for lo, hi in zip(qs[:-1], qs[1:], strict=True):
        m = (b >= lo) & (b <= hi)
        out.append({"b_lo": float(lo), "b_hi": float(hi), "n": int(m.sum()), "mean_err_m": float(e[m].mean())})
    return out


def _plot_b_vs_err(b: np.ndarray, e: np.ndarray, path: Path, name: str, rho: float) -> str:
    plt = pyplot()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(5, 4), dpi=110)
    ax.scatter(b, e, s=6, alpha=0.4)
    order = np.argsort(b)
    bins = [i for i in np.array_split(order, min(10, b.size)) if i.size]
    ax.plot([b[i].mean() for i in bins], [e[i].mean() for i in bins], "r-o", ms=3, label="decile means")
    ax.set_xlabel("predicted b (mean of b_x, b_y), m")
    ax.set_ylabel("L2 error of mu at 4 s, m")
    ax.set_title(f"{name}: b vs goal error (Spearman {rho:.2f}, n={b.size})", fontsize=9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
    return str(path)


def _bev_examples(reader: Any, meta: list, b: np.ndarray, e: np.ndarray, out_dir: Path, k: int,
                  plan_fn: Callable[[dict[str, np.ndarray], dict[str, Any]], np.ndarray]) -> list[dict[str, Any]]:
    """BEV pictures (world.pictures.draw_frame) of the samples with a wrong goal (top 10% error) and a high b,
    and of wrong goals with the lowest b (confidently wrong); the plan drawn is the planner's with that goal."""
    if k <= 0:
        return []
    wrong = e >= np.quantile(e, 0.9)
    def distinct(order: np.ndarray, n: int) -> list[int]:  # at most one picture per episode
        seen: set[int] = set()
        out: list[int] = []
        for i in order:
            if wrong[i] and meta[i][1] not in seen and len(out) < n:
                seen.add(meta[i][1])
                out.append(int(i))
        return out

    picks = [("uncertain", i) for i in distinct(np.argsort(-b), k)]
    picks += [("confident", i) for i in distinct(np.argsort(b), max(1, k // 2))]
    written = []
    for tag, i in picks:
        _ix, episode, step, out = meta[i]
        log = reader.log(episode)
        agents = np.asarray(log.agents[step], np.float64)
        present = np.all(np.isfinite(agents), axis=1)
        truth = Truth(stamp_ns=0, frame_id=step, ego_state=np.asarray(log.ego[step], np.float64),
                      agent_ids=np.asarray(log.agent_ids, np.int64)[present], agents=agents[present],
                      scenario=log.scenario)
        s = reader[int(_ix)]
        traj = np.asarray(plan_fn({k: s[k] for k in ("camera", "lidar_bev", "ego_status")}, out), np.float32)
        plan = Plan(stamp_ns=0, frame_id=step // STRIDE, poses=traj, guidance_frame=step // STRIDE,
                    guidance_mode="fresh", mu=np.asarray(out["mu"], np.float32), b=np.asarray(out["b"], np.float32),
                    candidate_scores=np.zeros(1, np.float32))
        g = Guidance(stamp_ns=0, frame_id=step // STRIDE, ego_pose=np.asarray(log.ego[step, :3], np.float64),
                     mu=np.asarray(out["mu"], np.float32), b=np.asarray(out["b"], np.float32),
                     raw_goal=np.asarray(out["raw_goal"], np.float32), vocab_id=str(out["vocab_id"])[:64],
                     dac_scores=np.asarray(out["dac_scores"], np.float16))
        frame = VizFrame(episode=episode, scenario=log.scenario, seed=int(log.seed), truth=truth, plan=plan,
                         guidance=g)
        path = out_dir / f"bev_goal_{tag}_{log.scenario}_{log.seed}_s{step}.png"
        draw_frame(frame, log.geometry, path, (-16.0, 64.0, -32.0, 32.0))
        written.append({"path": str(path), "tag": tag, "scenario": log.scenario, "seed": int(log.seed),
                        "step": step, "err_m": float(e[i]), "b": [float(v) for v in out["b"]],
                        "truth_xy": [float(v) for v in s["trajectory"][-1, :2]],
                        "mu": [float(v) for v in out["mu"]], "raw_goal": [float(v) for v in out["raw_goal"]]})
    return written


def markdown(report: dict[str, Any]) -> list[str]:
    """The markdown lines of a goals report."""
    lines = header("| guidance | n | raw goal L2 (m) | refined mu L2 (m) | median raw / mu (m) | mean b (x, y) | "
                   "Spearman(b, err) | Spearman x / y | DAC: off-road candidates called on-road | DAC AUC | "
                   "chosen goal's footprint off the road |", 11)
    for p, r in report["rows"].items():
        lines.append(f"| {p} | {r['n']} | {fmt(r['raw_goal_l2_m'], 2)} | {fmt(r['mu_l2_m'], 2)} | "
                     f"{fmt(r['raw_goal_l2_median_m'], 2)} / {fmt(r['mu_l2_median_m'], 2)} | "
                     f"{fmt(r['b_mean'][0], 2)}, {fmt(r['b_mean'][1], 2)} | {fmt(r['spearman_b_vs_err'])} "
                     f"(p={r['spearman_p']:.1g}) | {fmt(r['spearman_bx_vs_errx'])} / "
                     f"{fmt(r['spearman_by_vs_erry'])} | {fmt(r.get('dac_false_on_road'))} | {fmt(r.get('dac_auc'))} | "
                     f"{fmt(r.get('goal_footprint_off_road'))} |")
    return lines
