"""`components` table (Table III analog): M0 DiffusionDrive, M1 + goal injection (goalflow), M2 + Gaussian
uncertainty (mimir-gauss), M3 + Laplace (mimir); PDMS/EPDMS open loop, EPDMS two-stage and closed loop (guidance
every frame, k = 1)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from training import evaluate
from training.ablations.common import (
    closed_jobs,
    closed_row,
    closed_variant_job,
    fmt,
    header,
    meta,
    paired_text,
    run,
    source_jobs,
    two_stage_cached_job,
    with_args,
)
from training.ablations.planners import table as table_planners
from training.jobs import checkpoint_stamp, ci95, paired

NAME = "components"
COMPONENTS = (("M0", "diffusiondrive", "DiffusionDrive (no guidance)"),
              ("M1", "goalflow", "+ goal injection (raw goal)"),
              ("M2", "mimir-gauss", "+ Gaussian uncertainty"),
              ("M3", "mimir", "+ Laplace uncertainty (Mimir)"))


def table(args: argparse.Namespace) -> dict[str, Any]:
    """Table III analog: M0-M3 open, two-stage and closed (k = 1)."""

    protocols = [p.strip() for p in args.protocols.split(",") if p.strip()]
    names = tuple(p for _m, p, _d in COMPONENTS)
    report: dict[str, Any] = {"table": "components", "protocols": protocols, "rows": {}}
    for m, p, d in COMPONENTS:
        report["rows"][m] = {"planner": p, "description": d}
    if "open" in protocols:
        if args.open_from:  # reuse a `planners` report over the same samples
            op = json.loads(Path(args.open_from).read_text())
            missing = [p for p in names if p not in op.get("rows", {})]
            if op.get("table") != "planners" or missing:
                raise ValueError(f"{args.open_from} is not a planners report with {', '.join(missing or names)}")
        else:
            op = table_planners(args, names)
        report["open_meta"] = {k: v for k, v in op.items() if k not in ("rows",)}
        for m, p, _d in COMPONENTS:
            report["rows"][m]["open"] = op["rows"][p]
    if "two-stage" in protocols:
        for m, p, _d in COMPONENTS:
            stamp = checkpoint_stamp(p, args.checkpoint_dir)  # once per row: it hashes the row's files and code
            jobs = [{"planner": p, "checkpoint_dir": args.checkpoint_dir, "device": args.device, "preset": "tiny",
                     "split": args.split, "duration_s": float(args.duration), "density": 1.0,
                     "max_samples": int(args.two_stage_groups), "two_stage_stride": 20, "every_k": 1,
                     "extension": "dac", "stamp": stamp,
                     "cache_dir": args.cache_dir, **j}
                    for j in source_jobs(with_args(args, episodes=args.two_stage_episodes))]
            results = run(two_stage_cached_job, jobs, args, f"{p} two-stage")
            s = evaluate.summarize("two-stage", p, results)
            report["rows"][m]["two_stage"] = {
                "n": s["n"], "episodes": s["episodes"], "epdms": s["epdms"], "pdms": s["pdms"],
                "metrics": s["metrics"], "metrics_stage2": s.get("metrics_stage2"),
                "epdms_ci95": ci95([x["epdms"] for r in results for x in r["records"]]),
                "group_epdms": [x["epdms"] for r in results for x in r["records"]]}
    if "closed" in protocols:
        for m, p, _d in COMPONENTS:
            guided = p != "diffusiondrive"
            jobs = closed_jobs(args, p, 1, "dac", False)
            results = run(closed_variant_job, jobs, args, f"{p} closed")
            report["rows"][m]["closed"] = closed_row(results)
            report["rows"][m]["closed"]["guided"] = guided
    rows = report["rows"]
    report["paired"] = {}
    for proto, key in (("open", "episode_epdms"), ("closed", "episode_epdms"), ("two_stage", "group_epdms")):
        if all(proto in rows[m] for m, _p, _d in COMPONENTS):
            report["paired"][proto] = {f"{a}-{b}": paired(rows[a][proto][key], rows[b][proto][key])
                                       for a, b in (("M3", "M0"), ("M3", "M2"), ("M2", "M0"), ("M1", "M0"))}
    report.update(meta(args, []))
    return report


def markdown(report: dict[str, Any]) -> list[str]:
    """The markdown lines of a components report."""
    lines = header("| model | planner | open PDMS | open EPDMS | two-stage EPDMS | closed PDMS | closed EPDMS | "
                 "closed EC | route compl. | collisions/km |", 10)
    for m, r in report["rows"].items():
        o, ts, c = r.get("open", {}), r.get("two_stage", {}), r.get("closed", {})
        lines.append(f"| {m} {r['description']} | {r['planner']} | {fmt(o.get('pdms'))} | "
                     f"{fmt(o.get('epdms'))} ± {fmt(o.get('epdms_ci95'))} (n={o.get('n', '-')}) | "
                     f"{fmt(ts.get('epdms'))} ± {fmt(ts.get('epdms_ci95'))} (n={ts.get('n', '-')}) | "
                     f"{fmt(c.get('pdms'))} | "
                     f"{fmt(c.get('epdms'))} ± {fmt(c.get('epdms_ci95'))} (n={c.get('n', '-')}, "
                     f"{c.get('episodes', '-')} ep) | {fmt(c.get('metrics', {}).get('ec'))} | "
                     f"{fmt(c.get('route_completion'))} | {fmt(c.get('collisions_per_km'), 2)} |")
    for proto, pairs in report.get("paired", {}).items():
        for k, d in pairs.items():
            if d:
                lines.append(f"\n{proto} paired EPDMS {k}: {paired_text(d)}")
    return lines
