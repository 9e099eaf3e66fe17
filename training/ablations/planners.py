"""`planners` table: the open-loop table of every planner row on the same samples (one scoring scene per sample,
shared by all planners, so the scene's reference/human metrics are computed once)."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from runtime.stats import NodeStats
from schemas.presets import get_preset
from scoring.pdms import score_trajectory
from training.ablations.common import (
    STRIDE,
    SUB_METRICS,
    Frames,
    fmt,
    mean_records,
    meta,
    metric_cols,
    open_common,
    pyplot,
    row,
    run,
    scorable_steps,
    source_jobs,
)
from training.jobs import (
    load_log,
    paired,
    spread,
)
from training.planners import canonical_name, get_planner, plan_single_rate

NAME = "planners"
ALL_PLANNERS = ("cv", "mlp", "transfuser", "diffusiondrive", "goalflow", "mimir-gauss", "mimir", "expert",
                "pdm-closed")
ORDERING = ("mimir", "diffusiondrive", "transfuser", "mlp", "cv")  # the paper's claimed order


def planners_job(job: dict[str, Any]) -> dict[str, Any]:
    """Open loop, one episode: every planner of job["planners"] on the same scenes (EC from the plan 0.5 s
    earlier)."""

    out: dict[str, Any] = {"index": job["index"], "scenario": job["scenario"], "seed": job["seed"],
                           "records": [], "by": {p: [] for p in job["planners"]}, "counters": {}, "plan_s": {},
                           "score_s": 0.0}
    log, reason = load_log(job)
    if log is None:
        out["dropped"] = reason
        return out
    planners = {p: get_planner(p, job["checkpoint_dir"], job.get("device", "cpu")) for p in job["planners"]}
    preset = get_preset(next((pl.preset for pl in planners.values() if pl.preset), None) or "tiny")
    frames = Frames(log, preset)
    steps = spread(scorable_steps(log, preset, 1), job["samples_per_episode"])
    hook = NodeStats("ablate")
    for step in steps:
        for name, pl in planners.items():
            def plan(s: int, pl: Any = pl) -> np.ndarray:
                frame = frames.frame(s) if pl.uses_sample else None
                scene = frames.scene(s) if pl.uses_scene else None
                return plan_single_rate(pl, frame, scene, out["counters"], hook)

            t0 = time.perf_counter()
            prev = plan(step - STRIDE)
            mode_prev = getattr(pl, "last_mode", None)
            poses = plan(step)
            mode_now = getattr(pl, "last_mode", None)
            out["plan_s"][name] = out["plan_s"].get(name, 0.0) + time.perf_counter() - t0
            t0 = time.perf_counter()
            res = score_trajectory(frames.scene(step), poses, previous_poses=prev)
            out["score_s"] += time.perf_counter() - t0
            # did the driven mode (anchor) change from the plan 0.5 s earlier? (diffusion rows: does it explain EC?)
            switch = None if mode_prev is None or mode_now is None else float(mode_prev != mode_now)
            out["by"][name].append({"step": step, **res.as_dict(), "mode_switch": switch})
    return out


def mode_switch_summary(recs: list[dict[str, Any]]) -> dict[str, Any] | None:
    """How often the driven mode changed from the plan 0.5 s earlier, and EC with and without a change (None for
    planners without modes)."""
    pairs = [(x["mode_switch"], x.get("ec")) for x in recs if x.get("mode_switch") is not None]
    if not pairs:
        return None
    sw = np.array([s for s, _ in pairs])
    ec = np.array([np.nan if e is None else e for _, e in pairs], dtype=np.float64)

    def ec_where(mask: np.ndarray) -> float | None:
        v = ec[mask & np.isfinite(ec)]
        return float(v.mean()) if v.size else None

    return {"n": int(sw.size), "rate": float(sw.mean()), "ec_kept": ec_where(sw == 0),
            "ec_switched": ec_where(sw == 1)}


def table(args: argparse.Namespace, planners: tuple[str, ...] | None = None) -> dict[str, Any]:
    """Open loop, every planner on the same samples."""

    names = planners or tuple(canonical_name(p) for p in args.planners.split(",") if p.strip())
    jobs = [{**j, **open_common(args), "planners": list(names)} for j in source_jobs(args)]
    results = run(planners_job, jobs, args, "planners open")
    rows = {}
    for p in names:
        recs = [x for r in results if not r.get("dropped") for x in r["by"][p]]
        rows[p] = row(recs)
        rows[p]["plan_s"] = sum(r["plan_s"].get(p, 0.0) for r in results if not r.get("dropped"))
        episode_means = [mean_records(r["by"][p]) for r in results if not r.get("dropped")]
        rows[p]["episode_epdms"] = [m.get("epdms") for m in episode_means]
        rows[p]["episode_pdms"] = [m.get("pdms") for m in episode_means]
        rows[p]["sample_pdms"] = [x.get("pdms") for x in recs]
        rows[p]["sample_epdms"] = [x.get("epdms") for x in recs]
        rows[p]["sample_hc"] = [x.get("hc") for x in recs]
        rows[p]["sample_ec"] = [x.get("ec") for x in recs]
        rows[p]["mode_switch"] = mode_switch_summary(recs)
    merged = getattr(args, "merge_from", None) if planners is None else None
    if merged:  # rows of planners scored earlier on the same samples (same source, seeds and sample count)
        old = json.loads(Path(merged).read_text())
        if old.get("table") != "planners" or old.get("data") != args.data or old.get("seeds") != args.seeds:
            raise ValueError(f"{merged} is not a planners report over the same --data/--seeds")
        for p, r in old["rows"].items():
            rows.setdefault(p, r)
        order = {p: i for i, p in enumerate(ALL_PLANNERS)}
        rows = dict(sorted(rows.items(), key=lambda kv: order.get(kv[0], len(order))))
    chain = [p for p in ORDERING if p in rows]
    pairs = {f"{a}-{b}": {k: paired(rows[a].get(f"sample_{k}", []), rows[b].get(f"sample_{k}", []))
                           for k in ("pdms", "epdms")} for a, b in zip(chain, chain[1:], strict=False)}
    for pair in [q.strip() for q in (getattr(args, "pairs", None) or "").split(",") if q.strip()]:
        a, sep, b = pair.partition("~")
        a, b = (canonical_name(a), canonical_name(b)) if sep else (a, b)
        if not sep or a not in rows or b not in rows:
            raise ValueError(f"--pairs {pair!r}: give A~B with both planners among the rows")
        pairs[f"{a}-{b}"] = {k: paired(rows[a].get(f"sample_{k}", []), rows[b].get(f"sample_{k}", []))
                             for k in ("pdms", "epdms", "hc", "ec")}
        # samples of one episode are correlated: the same difference over episode means is the honest interval
        pairs[f"{a}-{b}"].update({f"episode_{k}": paired(rows[a].get(f"episode_{k}", []),
                                                          rows[b].get(f"episode_{k}", [])) for k in ("pdms", "epdms")})
    return {"table": "planners", "protocol": "open", "rows": rows, "merged_from": merged, "paired": pairs,
            **meta(args, results)}


def markdown(report: dict[str, Any]) -> list[str]:
    """The markdown lines of a planners report."""
    lines: list[str] = []
    lines.append("| planner | n | PDMS | EPDMS (± 95%) | " + " | ".join(k.upper() for k in SUB_METRICS) + " |")
    lines.append("|---" * (4 + len(SUB_METRICS)) + "|")
    for p, r in report["rows"].items():
        lines.append(f"| {p} | {r['n']} | {fmt(r['pdms'])} | {fmt(r['epdms'])} ± {fmt(r['epdms_ci95'])} | "
                     + " | ".join(metric_cols(r["metrics"])) + " |")
    switches = [(p, r["mode_switch"]) for p, r in report["rows"].items() if r.get("mode_switch")]
    if switches:
        lines.append("\n| planner | mode switches (vs 0.5 s earlier) | EC, mode kept | EC, mode switched |")
        lines.append("|---|---|---|---|")
        for p, m in switches:
            lines.append(f"| {p} | {m['rate']:.2f} (n = {m['n']}) | {fmt(m['ec_kept'])} | {fmt(m['ec_switched'])} |")
    for k, d in report.get("paired", {}).items():
        if d and d.get("pdms"):
            a, e = d["pdms"], d["epdms"]
            extra = "".join(f", {m.upper()} {d[m]['mean']:+.3f} ± {fmt(d[m]['ci95'], 3)}" for m in ("hc", "ec")
                            if d.get(m))
            ep = ""
            if d.get("episode_pdms") and d.get("episode_epdms"):
                ea, ee = d["episode_pdms"], d["episode_epdms"]
                ep = (f"; over episode means: PDMS {ea['mean']:+.4f} ± {fmt(ea['ci95'], 4)}, EPDMS {ee['mean']:+.4f} "
                      f"± {fmt(ee['ci95'], 4)} (n={ea['n']} episodes)")
            lines.append(f"\npaired {k}: PDMS {a['mean']:+.4f} ± {fmt(a['ci95'], 4)}, EPDMS {e['mean']:+.4f} ± "
                         f"{fmt(e['ci95'], 4)}{extra} (n={a['n']}; PDMS wins {a['wins']}, losses {a['losses']}){ep}")
    return lines


def plot(report: dict[str, Any], out: Path) -> list[str]:
    """PNG plots of a planners report."""
    plt = pyplot()
    written: list[str] = []
    rows = report["rows"]
    keys = ["pdms", "epdms", *SUB_METRICS]
    fig, ax = plt.subplots(figsize=(12, 4.6), dpi=110)
    width = 0.8 / max(len(rows), 1)
    for j, (name, r) in enumerate(rows.items()):
        vals = [r.get(k) if k in ("pdms", "epdms") else r["metrics"].get(k) for k in keys]
        vals = [np.nan if v is None else v for v in vals]
        ax.bar(np.arange(len(keys)) + (j - (len(rows) - 1) / 2) * width, vals, width, label=f"{name} (n={r['n']})")
    ax.set_xticks(np.arange(len(keys)), [k.upper() for k in keys])
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("score")
    where = report.get("data") or f"{report.get('split')} {report.get('seeds') or ''}"
    ax.set_title(f"open loop, {where}: PDMS, EPDMS and sub-metrics per planner", fontsize=9)
    ax.legend(fontsize=7, ncol=9, loc="upper center", bbox_to_anchor=(0.5, -0.08), frameon=False)
    fig.tight_layout()
    tag = Path(str(report.get("data") or report.get("split"))).name
    path = out / f"planners_submetrics_{tag}.png"
    fig.savefig(path)
    plt.close(fig)
    written.append(str(path))
    return written
