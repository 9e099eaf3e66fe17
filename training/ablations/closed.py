"""`closed` table: every planner of --planners driven closed-loop on the same episodes (guidance every 2nd frame,
DAC-KE), judged by what it did: driving score, off-road, collisions, route completion, then PDMS / EPDMS, with
paired per-episode differences (docs/world.md, "Closed-loop scores")."""

from __future__ import annotations

import argparse
from typing import Any

import numpy as np

from training.ablations.common import closed_jobs, closed_row, closed_variant_job, fmt, header, meta, run
from training.jobs import ci95
from training.planners import canonical_name
from world.vehicle import DEFAULT_CONTROLLER

NAME = "closed"
EVERY_K = 2
EXTENSION = "dac"
BASE = "diffusiondrive"
# per-episode quantities the paired differences are taken of (episode dict key, label)
EPISODE_KEYS = (("driving_score", "driving score"), ("off_road", "off-road"), ("crashed", "collision"),
                ("route_completion", "route completion"), ("pdms", "PDMS"), ("epdms", "EPDMS"))


def _episode_values(results: list[dict[str, Any]]) -> dict[tuple[str, int], dict[str, float]]:
    out = {}
    for r in results:
        e = r.get("episode")
        if e is None or r.get("dropped"):
            continue
        out[(r["scenario"], int(r["seed"]))] = {k: None if e.get(k) is None else float(e[k]) for k, _l in EPISODE_KEYS}
    return out


def paired_episodes(a: dict[tuple[str, int], dict[str, float]], b: dict[tuple[str, int], dict[str, float]]
                    ) -> dict[str, Any]:
    """a - b per quantity over the episodes both drove: mean, 95% half-width, n."""
    keys = sorted(set(a) & set(b))
    out: dict[str, Any] = {}
    for k, _label in EPISODE_KEYS:
        d = [a[e][k] - b[e][k] for e in keys if a[e][k] is not None and b[e][k] is not None]
        out[k] = {"mean": float(np.mean(d)) if d else None, "ci95": ci95(d), "n": len(d)}
    return out


def _pairs(args: argparse.Namespace, names: list[str]) -> list[tuple[str, str]]:
    if args.pairs:
        pairs = []
        for item in args.pairs.split(","):
            a, sep, b = item.partition("~")
            if not sep:
                raise ValueError(f"bad pair {item!r}; use A~B")
            a, b = canonical_name(a.strip()), canonical_name(b.strip())
            if a not in names or b not in names:
                raise ValueError(f"pair {item!r}: both planners must be in --planners")
            pairs.append((a, b))
        return pairs
    return [(n, BASE) for n in names if n != BASE] if BASE in names else []


def table(args: argparse.Namespace) -> dict[str, Any]:
    names = [canonical_name(p.strip()) for p in args.planners.split(",") if p.strip()]
    if not names:
        raise ValueError("--planners is empty")
    pairs = _pairs(args, names)
    report: dict[str, Any] = {"table": NAME, "every_k": EVERY_K, "extension": EXTENSION,
                              "controller": getattr(args, "controller", DEFAULT_CONTROLLER), "rows": {}, "paired": {}}
    per_episode = {}
    for name in names:
        results = run(closed_variant_job, closed_jobs(args, name, EVERY_K, EXTENSION, True), args, f"{name} closed")
        row = closed_row(results)
        row["episode_results"] = [{"scenario": r["scenario"], "seed": r["seed"], **r.get("episode", {})}
                                  for r in results if not r.get("dropped")]
        report["rows"][name] = row
        per_episode[name] = _episode_values(results)
    for a, b in pairs:
        report["paired"][f"{a}~{b}"] = paired_episodes(per_episode[a], per_episode[b])
    report.update(meta(args, []))
    return report


def markdown(report: dict[str, Any]) -> list[str]:
    """The closed-loop table, driving first, then the paired differences."""
    lines = header("| planner | episodes | driving score | off-road episodes | off-road s / ep | max off-road m | "
                   "collisions / km [95%] | route compl. | PDMS | EPDMS | per-plan DAC | goals off the road "
                   "(fresh / extended) |", 12)
    for name, r in report["rows"].items():
        ci = r.get("collisions_per_km_ci95")
        ci_s = f" [{ci[0]:.2f}, {ci[1]:.2f}]" if ci else ""
        lines.append(
            f"| {name} | {r.get('episodes', '-')} | {fmt(r.get('driving_score'))} ± {fmt(r.get('driving_score_ci95'))}"
            f" | {fmt(r.get('off_road_rate'))} ± {fmt(r.get('off_road_rate_ci95'))} | "
            f"{fmt(r.get('off_road_time_s'), 2)} | {fmt(r.get('max_off_road_m'), 2)} | "
            f"{fmt(r.get('collisions_per_km'), 2)}{ci_s} | {fmt(r.get('route_completion'))} | "
            f"{fmt(r.get('episode_pdms'))} | {fmt(r.get('epdms'))} | {fmt(r.get('metrics', {}).get('dac'))} | "
            f"{fmt(r.get('goals_off_road'))} ({fmt(r.get('fresh_goals_off_road'))} / "
            f"{fmt(r.get('extended_goals_off_road'))}) |")
    for pair, d in report.get("paired", {}).items():
        parts = [f"{label} {d[k]['mean']:+.3f} ± {fmt(d[k]['ci95'])}" for k, label in EPISODE_KEYS
                 if d.get(k, {}).get("mean") is not None]
        n = max((d[k]["n"] for k, _l in EPISODE_KEYS if k in d), default=0)
        lines.append(f"\n{pair.replace('~', ' - ')} paired per episode (n={n}): " + ", ".join(parts))
    return lines
