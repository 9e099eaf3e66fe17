"""What the ablation tables share on top of training.jobs: the frames of a log, the rows of a report, closed-loop
and two-stage episode jobs (cached), the extension-latency hook, markdown number formatting."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from typing import Any

import numpy as np

from runtime.workers import options_from_args
from schemas.features import ego_status_of
from schemas.messages import SensorFrame
from scoring.scene import FUTURE_FRAMES, scene_from_log
from training import evaluate
from training.jobs import (
    EvalJob,
    cached,
    checkpoint_stamp,
    ci95,
    closed_stats,
    episode_jobs,
    means,
    run_jobs_info,
)
from world.dataset import log_frame, plan_episodes, sample_steps
from world.sensors import renderer_for
from world.splits import parse_scenarios, parse_seeds
from world.vehicle import DEFAULT_CONTROLLER

STRIDE = 5  # 10 Hz log steps per 2 Hz frame
SUB_METRICS = ("nc", "dac", "ddc", "tlc", "ep", "ttc", "lk", "hc", "ec")


def source_jobs(args: argparse.Namespace) -> list[EvalJob]:
    """One job per episode: a dataset episode (--data, --episodes spread over it) or a rollout of --split/--seeds."""
    return episode_jobs(args.split, args.seeds, args.scenarios, args.episodes, args.data, pick="spread")


class Frames:
    """Network inputs, scoring scenes and poses of one log, rendered on demand and kept."""

    def __init__(self, log: Any, preset: Any) -> None:
        self.log = log
        self.preset = preset
        self.renderer = renderer_for(log.geometry, preset.sensors)
        self._samples: dict[int, dict[str, np.ndarray]] = {}
        self._scenes: dict[int, Any] = {}

    def sample(self, step: int) -> dict[str, np.ndarray]:
        if step not in self._samples:
            log = self.log
            sensors = self.renderer.render(log.ego[step, :3], log.agents[step])
            self._samples[step] = {"camera": sensors["camera"], "lidar_bev": sensors["lidar_bev"],
                                   "ego_status": ego_status_of(log.ego[step], int(log.commands[step]))}
        return self._samples[step]

    def frame(self, step: int) -> SensorFrame:
        """The SensorFrame the live world would publish at log step `step` (2 Hz frame id step // STRIDE)."""
        sample = self.sample(step)
        return log_frame(self.log, step, sample["camera"], sample["lidar_bev"])

    def scene(self, step: int) -> Any:
        if step not in self._scenes:
            self._scenes[step] = scene_from_log(self.log, step)
        return self._scenes[step]

    def pose(self, step: int) -> np.ndarray:
        return np.asarray(self.log.ego[step, :3], np.float64)


def scorable_steps(log: Any, preset: Any, back_frames: int) -> list[int]:
    """Sample steps with 5 s of log ahead whose frame `back_frames` earlier (and the previous one) is a sample."""
    steps = [int(s) for s in sample_steps(log, preset)]
    if not steps:
        return []
    first = steps[0]
    return [s for s in steps if s + FUTURE_FRAMES <= log.n_steps and s - STRIDE * max(back_frames, 1) >= first]


class ExtensionTimer:
    """A step hook (runtime.stats.Instrument) that keeps the goal cache's query time (µs) of every frame served
    by an extension (not `fresh`, not `none`): the planner step records `extrapolation`, then counts the mode."""

    def __init__(self) -> None:
        self.query_us: list[float] = []
        self._last_ms = 0.0

    def record(self, module: str, ms: float) -> None:
        if module == "extrapolation":
            self._last_ms = float(ms)

    def record_many(self, timings: Any) -> None:
        pass

    def count(self, name: str, n: int = 1) -> None:
        if name in ("mode_linear", "mode_dac", "mode_mlp"):
            self.query_us.append(self._last_ms * 1e3)


def closed_variant_job(job: EvalJob) -> dict[str, Any]:
    """training.evaluate's closed-loop episode (use_b_next as the job says) with the extension latency taken from
    the planner step's hook; cached under job["cache_dir"] keyed by the job and the checkpoints' stamps."""
    return cached(_timed_closed_job, job)


def _timed_closed_job(job: EvalJob) -> dict[str, Any]:
    timer = ExtensionTimer()
    res = evaluate.closed_job(job, hook=timer)
    res["query_us"] = timer.query_us
    return res


def two_stage_cached_job(job: EvalJob) -> dict[str, Any]:
    """training.evaluate's two-stage episode job, cached under job["cache_dir"] like the closed-loop ones."""
    return cached(evaluate.two_stage_job, job, prefix="ts_")


def parse_seed_ranges(text: str) -> list[range]:
    """Parse `A:B[,C:D...]` into ranges, refusing overlaps (an episode would be counted twice when pooled).

    Here, not in world/splits.py: the closed-loop cache keys hash world/ (training.jobs.code_stamp)."""
    ranges = [parse_seeds(part) for part in text.split(",")]
    ordered = sorted(ranges, key=lambda r: r.start)
    for a, b in zip(ordered, ordered[1:], strict=False):
        if b.start < a.stop:
            raise ValueError(f"bad --seeds {text!r}; ranges {a.start}:{a.stop} and {b.start}:{b.stop} overlap")
    return ranges


def closed_jobs(args: argparse.Namespace, planner: str, every_k: int, extension: str,
                use_b_next: bool) -> list[EvalJob]:
    """Closed-loop episode jobs of one table row (keys unchanged, so earlier cached episodes stay valid)."""
    ranges = parse_seed_ranges(args.seeds) if args.seeds else []
    if len(ranges) > 1:  # pooled seed sets: each range planned as its own table would plan it, then joined
        plan = [ep for r in ranges for ep in plan_episodes(args.split, None, r, parse_scenarios(args.scenarios))]
        if args.closed_episodes is not None and args.closed_episodes != len(plan):
            raise ValueError(f"--seeds {args.seeds} gives {len(plan)} episodes, not --closed-episodes "
                             f"{args.closed_episodes}; several ranges drive every seed of each")
    else:
        seeds = ranges[0] if ranges else None
        n = args.closed_episodes if args.closed_episodes is not None else (args.episodes or 8)
        if seeds is not None and args.closed_episodes is None and args.episodes is None:
            n = len(seeds)
        plan = plan_episodes(args.split, n, seeds, parse_scenarios(args.scenarios))
    stamp = checkpoint_stamp(planner, args.checkpoint_dir)
    controller = getattr(args, "controller", DEFAULT_CONTROLLER)
    extra = {} if controller == DEFAULT_CONTROLLER else {"controller": controller}  # default: cache keys unchanged
    return [{"planner": planner, "checkpoint_dir": args.checkpoint_dir, "device": args.device, "preset": "tiny",
             "split": args.split, "duration_s": float(args.closed_duration), "density": 1.0, "max_samples": None,
             "two_stage_stride": 20, "every_k": int(every_k), "extension": extension, "use_b_next": use_b_next,
             "index": i, "scenario": s, "seed": seed, "stamp": stamp, "cache_dir": args.cache_dir, **extra}
            for i, (s, seed) in enumerate(plan)]


def mean_records(records: list[dict[str, Any]]) -> dict[str, float]:
    return means(records) if records else {}


def row(records: list[dict[str, Any]]) -> dict[str, Any]:
    m = mean_records(records)
    return {"n": len(records), "pdms": m.get("pdms"), "epdms": m.get("epdms"),
            "metrics": {k: v for k, v in m.items() if k not in ("pdms", "epdms")},
            "epdms_ci95": ci95([r.get("epdms") for r in records]),
            "pdms_ci95": ci95([r.get("pdms") for r in records])}


def closed_row(results: list[dict[str, Any]]) -> dict[str, Any]:
    kept = [r for r in results if not r.get("dropped")]
    out = row([x for r in kept for x in r["records"]])
    out.update(closed_stats(kept))
    out["episodes"] = len(kept)
    us = np.array([u for r in kept for u in r.get("query_us", [])], np.float64)
    if us.size:
        out["extension_latency_us"] = {"mean": float(us.mean()), "p50": float(np.percentile(us, 50)),
                                       "p95": float(np.percentile(us, 95)), "count": int(us.size)}
    out["episode_epdms"] = [mean_records(r["records"]).get("epdms") for r in kept]
    return out


def run(fn: Callable, jobs: list[EvalJob], args: argparse.Namespace, desc: str) -> list[dict[str, Any]]:
    """training.jobs.run_jobs with the table's --worker, --workers, --ray-address and --no-progress; how it ran is
    added to args.run_infos when the command keeps that list (the report's `worker` block)."""
    results, info = run_jobs_info(fn, jobs, options_from_args(args), progress=not getattr(args, "no_progress", False),
                                  desc=desc)
    if isinstance(getattr(args, "run_infos", None), list):
        args.run_infos.append(info)
    return results


def open_common(args: argparse.Namespace) -> dict[str, Any]:
    if not (math.isfinite(args.duration) and args.duration > 0):
        raise ValueError(f"--duration must be > 0, got {args.duration}")
    return {"checkpoint_dir": args.checkpoint_dir, "device": args.device,
            "samples_per_episode": int(args.samples_per_episode), "duration_s": float(args.duration)}


def with_args(args: argparse.Namespace, **over: Any) -> argparse.Namespace:
    d = dict(vars(args))
    d.update(over)
    return argparse.Namespace(**d)


def meta(args: argparse.Namespace, results: list[dict[str, Any]]) -> dict[str, Any]:
    dropped: dict[str, int] = {}
    for r in results:
        if r.get("dropped"):
            dropped[r["dropped"]] = dropped.get(r["dropped"], 0) + 1
    counters: dict[str, int] = {}
    for r in results:
        for k, v in r.get("counters", {}).items():
            counters[k] = counters.get(k, 0) + v
    return {"split": args.split, "seeds": args.seeds, "data": args.data, "checkpoint_dir": args.checkpoint_dir,
            "episodes": len([r for r in results if not r.get("dropped")]) if results else None,
            "dropped": dropped, "counters": counters,
            "score_s": sum(r.get("score_s", 0.0) for r in results)}


def fmt(v: Any, digits: int = 3, scale: float = 1.0) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{float(v) * scale:.{digits}f}"


def metric_cols(m: dict[str, float]) -> list[str]:
    return [fmt(m.get(k), 3) for k in SUB_METRICS]


def paired_text(d: dict[str, Any]) -> str:
    """A paired difference as the tables print it: mean ± 95% half-width (n, wins, losses)."""
    return f"{d['mean']:+.4f} ± {fmt(d['ci95'], 4)} (n={d['n']}, wins {d['wins']}, losses {d['losses']})"


def header(columns: str, n: int) -> list[str]:
    """A markdown table header of `n` columns (`columns` is the first line, pipes included)."""
    return [columns, "|---" * n + "|"]


def pyplot() -> Any:
    """matplotlib.pyplot on the Agg backend (no display needed); imported only by tables that plot."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt
