"""`extension` table (Table V analog): closed loop, Gamma0 guidance every frame, Gamma1 MLP (mu_next), Gamma2 L-KE,
Gamma3 DAC-KE, Gamma4 DAC-KE + next-step scale (b_next), guidance every 2nd frame for Gamma1-4; EPDMS and the
extension latency (the planner step's cache query time on frames without fresh guidance)."""

from __future__ import annotations

import argparse
from typing import Any

from training.ablations.common import (
    closed_jobs,
    closed_row,
    closed_variant_job,
    fmt,
    header,
    meta,
    run,
)
from training.jobs import paired

NAME = "extension"
EXTENSIONS = (("Gamma0", 1, "dac", False, "guidance every frame"),
              ("Gamma1", 2, "mlp", False, "MLP head (mu_next)"),
              ("Gamma2", 2, "linear", False, "L-KE"),
              ("Gamma3", 2, "dac", False, "DAC-KE"),
              ("Gamma4", 2, "dac", True, "DAC-KE + next-step scale (b_next)"))


def table(args: argparse.Namespace) -> dict[str, Any]:
    """Table V analog: Gamma0-4 in the closed loop."""
    report: dict[str, Any] = {"table": "extension", "planner": args.planner, "rows": {}}
    for name, k, ext, bnext, desc in EXTENSIONS:
        jobs = closed_jobs(args, args.planner, k, ext, bnext)
        results = run(closed_variant_job, jobs, args, f"{name} closed")
        row = closed_row(results)
        row.update({"every_k": k, "extension": ext, "use_b_next": bnext, "description": desc})
        report["rows"][name] = row
    base = report["rows"]["Gamma0"]["episode_epdms"]
    report["paired_vs_gamma0"] = {n: paired(r["episode_epdms"], base) for n, r in report["rows"].items()
                                  if n != "Gamma0"}
    report.update(meta(args, []))
    return report


def markdown(report: dict[str, Any]) -> list[str]:
    """The markdown lines of a extension report."""
    lines = header("| variant | k | extension | EPDMS (± 95%) | PDMS | EC | DAC | route compl. | collisions/km | "
                 "ext. latency p50 / p95 (µs) | modes |", 11)
    for n, r in report["rows"].items():
        lat = r.get("extension_latency_us")
        lat_s = f"{lat['p50']:.1f} / {lat['p95']:.1f}" if lat else "-"
        modes = ", ".join(f"{k} {v}" for k, v in r.get("guidance_modes", {}).items() if v)
        lines.append(f"| {n} {r['description']} | {r['every_k']} | {r['extension']}"
                     f"{' + b_next' if r['use_b_next'] else ''} | {fmt(r['epdms'])} ± {fmt(r['epdms_ci95'])} "
                     f"(n={r['n']}, {r['episodes']} ep) | {fmt(r['pdms'])} | {fmt(r['metrics'].get('ec'))} | "
                     f"{fmt(r['metrics'].get('dac'))} | {fmt(r.get('route_completion'))} | "
                     f"{fmt(r.get('collisions_per_km'), 2)} | {lat_s} | {modes} |")
    for n, d in report.get("paired_vs_gamma0", {}).items():
        if d:
            lines.append(f"\n{n} - Gamma0 paired per-episode EPDMS: {d['mean']:+.4f} ± {fmt(d['ci95'], 4)} "
                         f"(n={d['n']} episodes, wins {d['wins']}, losses {d['losses']})")
    return lines
