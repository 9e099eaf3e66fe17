"""Calibration table: PDMS / EPDMS of the expert, the PDM-Closed-like reference, CV and stop, per scenario.

If the scorer and the world are right, the expert and the reference score highest and the baselines far
lower. Run: `mimir world calibrate --split test --episodes N`.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from runtime.workers import Runner, add_worker_arguments, options_from_args
from scoring.pdms import score_trajectory
from scoring.reference import constant_velocity_plan, expert_plan, reference_plan, stop_plan
from scoring.scene import SCORING_OPTIONS, ScoringScene, scene_from_log, scoring_mode
from world.logs import rollout_episode
from world.splits import SPLITS, parse_scenarios, parse_seeds, seed_range

PLANNERS: dict[str, Callable[[ScoringScene], np.ndarray]] = {
    "expert": expert_plan, "reference": reference_plan, "cv": constant_velocity_plan, "stop": stop_plan,
}
FIRST_STEP = 15  # 1.5 s of history for HC
SAMPLE_EVERY = 20  # one scene every 2 s of log


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--split", default="test", help="seed split (default test)")
    parser.add_argument("--episodes", type=int, default=4, help="episodes per scenario (default 4)")
    parser.add_argument("--seeds", default="", help="seed range A:B instead of the split's first seeds; any seeds, "
                        "also outside every split (the first --episodes of them are used)")
    parser.add_argument("--scenarios", default="all", help="comma-separated scenarios (default all)")
    parser.add_argument("--duration", type=float, default=12.0, help="episode length in seconds (default 12)")
    add_worker_arguments(parser, 2, "worker processes (default 2), CPUs of a local Ray")
    parser.add_argument("--json", dest="json_path", default="", help="write the raw table as JSON here")
    parser.add_argument("--markdown", default="", help="write the markdown table here")
    parser.add_argument("--scoring", default="world", help="`world` (the port's adaptations, default), `upstream` "
                        f"(every upstream-exact option) or a comma list of {', '.join(SCORING_OPTIONS)}")


def score_episode(job: tuple[str, int, str, float, str]) -> list[dict[str, object]]:
    """Every planner on every sampled scene of one expert episode (empty if the episode is dropped)."""
    scenario, seed, split, duration, mode = job
    log = rollout_episode(scenario, seed, split, duration_s=duration)
    if log is None:
        return []
    rows: list[dict[str, object]] = []
    for step in range(FIRST_STEP, log.n_steps - 40, SAMPLE_EVERY):
        scene = scene_from_log(log, step, mode)
        prev_scene = scene_from_log(log, step - 5, mode)
        for name, planner in PLANNERS.items():
            res = score_trajectory(scene, planner(scene), previous_poses=planner(prev_scene))
            rows.append({"scenario": scenario, "seed": seed, "step": step, "planner": name, **res.as_dict()})
    return rows


def summarise(rows: list[dict[str, object]]) -> dict[str, dict[str, dict[str, float]]]:
    """scenario (and 'overall') -> planner -> mean of every metric (x100) and the scene count."""
    out: dict[str, dict[str, dict[str, float]]] = {}
    keys = [k for k in rows[0] if k not in ("scenario", "seed", "step", "planner")] if rows else []
    for scope in sorted({str(r["scenario"]) for r in rows}) + ["overall"]:
        sel = [r for r in rows if scope == "overall" or r["scenario"] == scope]
        out[scope] = {}
        for planner in PLANNERS:
            pr = [r for r in sel if r["planner"] == planner]
            if not pr:
                continue
            stats = {k: float(np.nanmean([float(r[k]) for r in pr])) * (1 if k == "progress_m" else 100)
                     for k in keys}
            stats["scenes"] = float(len(pr))
            out[scope][planner] = stats
    return out


def markdown(summary: dict[str, dict[str, dict[str, float]]]) -> str:
    cols = ["pdms", "epdms", "nc", "dac", "ttc", "ep", "c", "ddc", "lk", "hc", "ec"]
    lines = ["| scenario | planner | scenes | " + " | ".join(c.upper() for c in cols) + " |",
             "|---|---|---|" + "---|" * len(cols)]
    for scope, planners in summary.items():
        for planner, st in planners.items():
            vals = " | ".join(f"{st[c]:.1f}" for c in cols)
            lines.append(f"| {scope} | {planner} | {int(st['scenes'])} | {vals} |")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    if args.split not in SPLITS:
        raise ValueError(f"unknown split {args.split!r}; choose one of {', '.join(SPLITS)}")
    if args.episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
    options = options_from_args(args)
    if args.duration < 6.0:
        raise ValueError(f"--duration must be >= 6 s (1.5 s history + 4 s future), got {args.duration}")
    scenarios = parse_scenarios(args.scenarios)
    seeds = parse_seeds(args.seeds) if args.seeds else seed_range(args.split)
    if args.episodes > len(seeds):
        raise ValueError(f"--episodes {args.episodes} needs {args.episodes} seeds but --seeds has {len(seeds)}")
    mode = scoring_mode(args.scoring)
    jobs = [(s, seeds[i], args.split, args.duration, mode.name) for s in scenarios for i in range(args.episodes)]
    parts: list[list[dict[str, object]]] = [[] for _ in jobs]
    t0 = time.perf_counter()
    runner = Runner(options, label=lambda job: f"{job[0]} seed {job[1]}")
    for k, (pos, part) in enumerate(runner.map_unordered(score_episode, jobs), 1):
        parts[pos] = part
        print(f"\r{k}/{len(jobs)} episodes scored ({time.perf_counter() - t0:.0f} s)", end="", file=sys.stderr)
    print(file=sys.stderr)
    rows = [r for part in parts for r in part]  # job order, whichever worker finished first
    if not rows:
        raise ValueError("every episode was dropped; nothing to score")
    summary = summarise(rows)
    table = markdown(summary)
    print(f"scoring: {mode.name}")
    print(table)
    if args.json_path:
        Path(args.json_path).write_text(json.dumps({"scoring": mode.as_dict(), "summary": summary, "rows": rows,
                                                    "worker": runner.info.as_dict()},
                                                   indent=1))
    if args.markdown:
        Path(args.markdown).write_text(table + "\n")
    return 0
