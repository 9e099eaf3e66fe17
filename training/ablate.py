"""`mimir ablate`: the paper's ablation tables (Tables III, V, VI) and goal quality, as JSON and markdown.

Tables:
- `components` (Table III analog): M0 DiffusionDrive, M1 + goal injection (goalflow), M2 + Gaussian
  uncertainty (mimir-gauss), M3 + Laplace (mimir); PDMS/EPDMS open loop, EPDMS two-stage and closed loop
  (guidance every frame, k = 1).
- `extension` (Table V analog): closed loop, Gamma0 guidance every frame, Gamma1 MLP (mu_next), Gamma2 L-KE,
  Gamma3 DAC-KE, Gamma4 DAC-KE + next-step scale (b_next), guidance every 2nd frame for Gamma1-4; EPDMS and
  the extension latency (wall time of GoalCache.query on frames without fresh guidance).
- `horizon` (Table VI analog): open loop on logged frames. At frame t the guidance of frame t-n is extended to
  frame t by a GoalCache (L-KE or DAC-KE, max age large enough) whose latest plan is the planner's plan of
  frame t-1 (with fresh guidance there, like the paper's precomputed trajectories), then the planner plans
  with it and the plan is scored; n in {0, 3, 5, 10, 20} 2 Hz frames, plus the goal-free plan.
- `planners`: the open-loop table of every planner row on the same samples (one scoring scene per sample,
  shared by all planners, so the scene's reference/human metrics are computed once).
- `goal-response` (training.ablate_goal_response): one-path ADE goal-free / oracle goal / guidance goal, and the
  plan end's shift per metre of goal shift, lateral and longitudinal, at small and large b.
- `goals`: goal quality of a guidance net on a dataset: L2 error at 4 s of the raw and refined goal, Spearman
  correlation between the predicted b and the actual error, a b-vs-error plot and BEV pictures of confident
  and uncertain wrong goals.

Open-loop tables take samples from a dataset folder (--data, its logs) or roll out --split/--seeds; inputs
are rendered from the log (identical to the dataset's). Closed-loop episodes reuse training.evaluate's job
and cache each episode's result under --cache-dir, so a table can be rerun or extended cheaply.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from schemas.geometry import absolute_to_relative
from training.planners import safe_plan
from world.splits import SPLITS, parse_scenarios, parse_seeds

TABLES = ("components", "extension", "horizon", "planners", "goals", "goal-response")
COMPONENTS = (("M0", "diffusiondrive", "DiffusionDrive (no guidance)"),
              ("M1", "goalflow", "+ goal injection (raw goal)"),
              ("M2", "mimir-gauss", "+ Gaussian uncertainty"),
              ("M3", "mimir", "+ Laplace uncertainty (Mimir)"))
# name, every_k, extension, use_b_next, description
EXTENSIONS = (("Gamma0", 1, "dac", False, "guidance every frame"),
              ("Gamma1", 2, "mlp", False, "MLP head (mu_next)"),
              ("Gamma2", 2, "linear", False, "L-KE"),
              ("Gamma3", 2, "dac", False, "DAC-KE"),
              ("Gamma4", 2, "dac", True, "DAC-KE + next-step scale (b_next)"))
HORIZONS = (0, 3, 5, 10, 20)
ALL_PLANNERS = ("cv", "mlp", "transfuser", "diffusiondrive", "goalflow", "mimir-gauss", "mimir", "expert",
                "pdm-closed")
ORDERING = ("mimir", "diffusiondrive", "transfuser", "mlp", "cv")  # the paper's claimed order
STRIDE = 5  # 10 Hz log steps per 2 Hz frame
SUB_METRICS = ("nc", "dac", "ddc", "tlc", "ep", "ttc", "lk", "hc", "ec")


# ------------------------------------------------------------------------------------------------ episodes
def _source_jobs(args: argparse.Namespace) -> list[dict[str, Any]]:
    """One job per episode: a dataset episode (--data) or a rollout of --split/--seeds."""
    scenarios = parse_scenarios(args.scenarios)
    if args.data:
        from world.dataset import SampleReader

        reader = SampleReader(args.data)
        eps = [(i, e) for i, e in enumerate(reader.episodes) if e.get("scenario") in scenarios]
        eps = _spread(eps, args.episodes)
        if not eps:
            raise ValueError(f"{args.data} has no episodes of scenarios {', '.join(scenarios)}")
        return [{"index": j, "data": str(args.data), "episode": i, "scenario": e.get("scenario"),
                 "seed": e.get("seed")} for j, (i, e) in enumerate(eps)]
    from world.dataset import plan_episodes

    seeds = parse_seeds(args.seeds) if args.seeds else None
    n = args.episodes if (args.episodes is not None or seeds is not None) else 8
    plan = plan_episodes(args.split, n, seeds, scenarios)
    return [{"index": i, "scenario": s, "seed": seed, "split": args.split} for i, (s, seed) in enumerate(plan)]


def _load_log(job: dict[str, Any], duration_s: float = 20.0) -> tuple[Any, str | None]:
    if job.get("data"):
        from world.dataset import SampleReader

        return SampleReader(job["data"]).log(job["episode"]), None
    from world import logs

    log = logs.rollout_episode(job["scenario"], job["seed"], job["split"], duration_s)
    return log, (None if log is not None else (logs.last_drop_reason or "rejected"))


def _spread(items: list, limit: int | None) -> list:
    """At most `limit` items evenly spread over the list (all when limit is None)."""
    if limit is None or len(items) <= limit:
        return list(items)
    idx = np.unique(np.linspace(0, len(items) - 1, limit).round().astype(int))
    return [items[i] for i in idx]


class _Frames:
    """Network inputs, scoring scenes and poses of one log, rendered on demand and kept."""

    def __init__(self, log: Any, preset: Any) -> None:
        from world.sensors import renderer_for

        self.log = log
        self.preset = preset
        self.renderer = renderer_for(log.geometry, preset.sensors)
        self._samples: dict[int, dict[str, np.ndarray]] = {}
        self._scenes: dict[int, Any] = {}

    def sample(self, step: int) -> dict[str, np.ndarray]:
        if step not in self._samples:
            from schemas.features import ego_status_of

            log = self.log
            sensors = self.renderer.render(log.ego[step, :3], log.agents[step])
            self._samples[step] = {"camera": sensors["camera"], "lidar_bev": sensors["lidar_bev"],
                                   "ego_status": ego_status_of(log.ego[step], int(log.commands[step]))}
        return self._samples[step]

    def scene(self, step: int) -> Any:
        if step not in self._scenes:
            from scoring.scene import scene_from_log

            self._scenes[step] = scene_from_log(self.log, step)
        return self._scenes[step]

    def pose(self, step: int) -> np.ndarray:
        return np.asarray(self.log.ego[step, :3], np.float64)


def _scorable_steps(log: Any, preset: Any, back_frames: int) -> list[int]:
    """Sample steps with 5 s of log ahead whose frame `back_frames` earlier (and the previous one) is a sample."""
    from scoring.scene import FUTURE_FRAMES
    from world.dataset import sample_steps

    steps = [int(s) for s in sample_steps(log, preset)]
    if not steps:
        return []
    first = steps[0]
    return [s for s in steps if s + FUTURE_FRAMES <= log.n_steps and s - STRIDE * max(back_frames, 1) >= first]


# ------------------------------------------------------------------------------------------------ open loop
def _planners_job(job: dict[str, Any]) -> dict[str, Any]:
    """Open loop, one episode: every planner of job["planners"] on the same scenes (EC from the plan 0.5 s
    earlier)."""
    from schemas.presets import get_preset
    from scoring.pdms import score_trajectory
    from training.evaluate import get_planner

    out: dict[str, Any] = {"index": job["index"], "scenario": job["scenario"], "seed": job["seed"],
                           "records": [], "by": {p: [] for p in job["planners"]}, "counters": {}, "plan_s": {},
                           "score_s": 0.0}
    log, reason = _load_log(job, job.get("duration_s", 20.0))
    if log is None:
        out["dropped"] = reason
        return out
    planners = {p: get_planner(p, job["checkpoint_dir"]) for p in job["planners"]}
    preset = get_preset(next((pl.preset for pl in planners.values() if pl.preset), None) or "tiny")
    frames = _Frames(log, preset)
    steps = _spread(_scorable_steps(log, preset, 1), job["samples_per_episode"])
    for step in steps:
        for name, pl in planners.items():
            def plan(s: int, pl: Any = pl) -> np.ndarray:
                sample = frames.sample(s) if pl.uses_sample else None
                scene = frames.scene(s) if pl.uses_scene else None
                return safe_plan(out["counters"], lambda: pl.plan_frame(sample, scene))

            t0 = time.perf_counter()
            prev, poses = plan(step - STRIDE), plan(step)
            out["plan_s"][name] = out["plan_s"].get(name, 0.0) + time.perf_counter() - t0
            t0 = time.perf_counter()
            res = score_trajectory(frames.scene(step), poses, previous_poses=prev)
            out["score_s"] += time.perf_counter() - t0
            out["by"][name].append({"step": step, **res.as_dict()})
    return out


def _horizon_job(job: dict[str, Any]) -> dict[str, Any]:
    """Open loop, one episode: goals of frame t-n extended to frame t (L-KE / DAC-KE), planned and scored."""
    from runtime.goal_cache import GoalCache, GuidanceSample
    from schemas.presets import get_preset
    from scoring.pdms import score_trajectory
    from training.evaluate import get_planner

    horizons = [int(n) for n in job["horizons"]]
    keys = [f"{ext}@{n}" for ext in job["extensions"] for n in horizons] + ["none", "oracle"]
    out: dict[str, Any] = {"index": job["index"], "scenario": job["scenario"], "seed": job["seed"],
                           "records": [], "by": {k: [] for k in keys}, "goal_err": {k: [] for k in keys},
                           "counters": {}, "modes": {}, "score_s": 0.0}
    log, reason = _load_log(job, job.get("duration_s", 20.0))
    if log is None:
        out["dropped"] = reason
        return out
    pl = get_planner(job["planner"], job["checkpoint_dir"])
    if not pl.guided:
        raise ValueError(f"planner {pl.name!r} has no guidance; the horizon table needs a guided planner")
    frames = _Frames(log, get_preset(pl.preset or "tiny"))
    steps = _spread(_scorable_steps(log, frames.preset, max(horizons)), job["samples_per_episode"])
    guides: dict[int, dict[str, Any]] = {}
    dt = float(log.dt_s)

    def guide(step: int) -> dict[str, Any]:
        if step not in guides:
            guides[step] = pl.guide(frames.sample(step))
        return guides[step]

    for step in steps:
        g_prev = guide(step - STRIDE)
        prev = safe_plan(out["counters"], lambda s=step, g=g_prev: pl.plan(frames.sample(s - STRIDE), None,
                                                                          (g["mu"], g["b"])))
        scene = frames.scene(step)
        pose_t = frames.pose(step)
        truth = _goal_truth(log, step)
        motion = prev if job.get("plan_source", "planner") == "planner" else _logged_plan(log, step - STRIDE)
        for ext in job["extensions"]:
            for n in horizons:
                src = step - STRIDE * n
                g = guide(src)
                cache = GoalCache(pl.vocabulary, pl.vocab_id, extension=ext, max_age_frames=max(horizons) + 1,
                                  max_age_s=(max(horizons) + 1) * STRIDE * dt, use_b_next=False)
                cache.update_guidance(GuidanceSample(
                    frame_id=src // STRIDE, stamp_s=src * dt, ego_pose=frames.pose(src), mu=g["mu"], b=g["b"],
                    vocab_id=g["vocab_id"], dac_scores=np.asarray(g["dac_scores"], np.float32)))
                cache.update_plan(motion, frames.pose(step - STRIDE))
                q = cache.query(step // STRIDE, step * dt, pose_t)
                key = f"{ext}@{n}"
                out["modes"][q.mode] = out["modes"].get(q.mode, 0) + 1
                goal = None if q.mode == "none" else (q.mu, q.b)
                poses = safe_plan(out["counters"], lambda s=step, goal=goal: pl.plan(frames.sample(s), None, goal))
                t0 = time.perf_counter()
                res = score_trajectory(scene, poses, previous_poses=prev)
                out["score_s"] += time.perf_counter() - t0
                out["by"][key].append({"step": step, **res.as_dict()})
                out["goal_err"][key].append(float(np.hypot(*(np.asarray(q.mu) - truth))))
        poses = safe_plan(out["counters"], lambda s=step: pl.plan(frames.sample(s), None, None))
        res = score_trajectory(scene, poses, previous_poses=prev)
        out["by"]["none"].append({"step": step, **res.as_dict()})
        # oracle: the logged 4 s position as mu with the fresh b (does the planner follow a right goal?)
        g0 = guide(step)
        poses = safe_plan(out["counters"], lambda s=step, b=g0["b"], m=truth: pl.plan(frames.sample(s), None, (m, b)))
        res = score_trajectory(scene, poses, previous_poses=prev)
        out["by"]["oracle"].append({"step": step, **res.as_dict()})
    return out


def _logged_plan(log: Any, step: int) -> np.ndarray:
    """The logged ego poses 0.5 ... 4 s after `step`, in ego frame `step` (a privileged, smooth 'plan')."""
    ego = log.ego[:, :3]
    return absolute_to_relative(ego[step], ego[step + STRIDE * np.arange(1, 9)])


def _goal_truth(log: Any, step: int) -> np.ndarray:
    """The logged ego position 4 s after `step`, in ego frame `step`."""
    ego = log.ego[:, :3]
    return absolute_to_relative(ego[step], ego[step + 8 * STRIDE][None])[0, :2]


# ------------------------------------------------------------------------------------------------ closed loop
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


def _job_key(job: dict[str, Any]) -> str:
    text = json.dumps({k: job[k] for k in sorted(job) if k not in ("index", "cache_dir")}, sort_keys=True)
    return hashlib.sha1(text.encode()).hexdigest()[:16]


def _closed_variant_job(job: dict[str, Any]) -> dict[str, Any]:
    """training.evaluate's closed-loop episode (use_b_next as the job says) with the extension latency taken
    from the planner step's hook; the result is cached under job["cache_dir"] keyed by the job and the
    checkpoints' stamps."""
    from training import evaluate

    path = Path(job["cache_dir"]) / f"{_job_key(job)}.json" if job.get("cache_dir") else None
    if path is not None and path.is_file():
        res = json.loads(path.read_text())
        res["index"] = job["index"]
        return res
    timer = ExtensionTimer()
    res = evaluate._closed_job(job, hook=timer)
    res["query_us"] = timer.query_us
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(evaluate._jsonable(res)))
    return res


def _two_stage_cached_job(job: dict[str, Any]) -> dict[str, Any]:
    """training.evaluate's two-stage episode job, cached under job["cache_dir"] like the closed-loop ones."""
    from training import evaluate

    path = Path(job["cache_dir"]) / f"ts_{_job_key(job)}.json" if job.get("cache_dir") else None
    if path is not None and path.is_file():
        res = json.loads(path.read_text())
        res["index"] = job["index"]
        return res
    res = evaluate._two_stage_job(job)
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(evaluate._jsonable(res)))
    return res


def _closed_jobs(args: argparse.Namespace, planner: str, every_k: int, extension: str,
                 use_b_next: bool) -> list[dict[str, Any]]:
    from world.dataset import plan_episodes

    seeds = parse_seeds(args.seeds) if args.seeds else None
    n = args.closed_episodes if args.closed_episodes is not None else (args.episodes or 8)
    if seeds is not None and args.closed_episodes is None and args.episodes is None:
        n = len(seeds)
    plan = plan_episodes(args.split, n, seeds, parse_scenarios(args.scenarios))
    stamp = _checkpoint_stamp(planner, args.checkpoint_dir)
    return [{"planner": planner, "checkpoint_dir": args.checkpoint_dir, "device": "cpu", "preset": "tiny",
             "split": args.split, "duration_s": float(args.closed_duration), "density": 1.0, "max_samples": None,
             "two_stage_stride": 20, "every_k": int(every_k), "extension": extension, "use_b_next": use_b_next,
             "index": i, "scenario": s, "seed": seed, "stamp": stamp, "cache_dir": args.cache_dir}
            for i, (s, seed) in enumerate(plan)]


def _checkpoint_stamp(planner: str, checkpoint_dir: str | None) -> str:
    """Names, sizes and mtimes of a planner's checkpoint files: a changed checkpoint invalidates the cache."""
    from training.planners import checkpoint_paths

    parts = []
    for p in checkpoint_paths(planner, checkpoint_dir):
        st = p.stat()
        parts.append(f"{p.name}:{st.st_size}:{int(st.st_mtime)}")
    return ",".join(parts) + "|" + _code_stamp()


def _code_stamp() -> str:
    """Hash of the scorer's and the world's source files: a changed scorer or vehicle invalidates the cache."""
    root = Path(__file__).resolve().parent.parent
    h = hashlib.sha1()
    for folder in ("scoring", "world"):
        for f in sorted((root / folder).glob("*.py")):
            h.update(f.name.encode())
            h.update(f.read_bytes())
    return h.hexdigest()[:12]


# ------------------------------------------------------------------------------------------------ summaries
def _mean_records(records: list[dict[str, Any]]) -> dict[str, float]:
    from training.evaluate import _means

    return _means(records) if records else {}


def _row(records: list[dict[str, Any]]) -> dict[str, Any]:
    m = _mean_records(records)
    return {"n": len(records), "pdms": m.get("pdms"), "epdms": m.get("epdms"),
            "metrics": {k: v for k, v in m.items() if k not in ("pdms", "epdms")},
            "epdms_ci95": _ci95([r.get("epdms") for r in records]),
            "pdms_ci95": _ci95([r.get("pdms") for r in records])}


def _ci95(values: list[Any]) -> float | None:
    """Half-width of a normal 95% interval of the mean (None below 2 values)."""
    v = np.array([x for x in values if x is not None and math.isfinite(float(x))], np.float64)
    if v.size < 2:
        return None
    return float(1.96 * v.std(ddof=1) / math.sqrt(v.size))


def _closed_row(results: list[dict[str, Any]]) -> dict[str, Any]:
    from training.evaluate import _closed_stats

    kept = [r for r in results if not r.get("dropped")]
    row = _row([x for r in kept for x in r["records"]])
    row.update(_closed_stats(kept))
    row["episodes"] = len(kept)
    us = np.array([u for r in kept for u in r.get("query_us", [])], np.float64)
    if us.size:
        row["extension_latency_us"] = {"mean": float(us.mean()), "p50": float(np.percentile(us, 50)),
                                       "p95": float(np.percentile(us, 95)), "count": int(us.size)}
    row["episode_epdms"] = [_mean_records(r["records"]).get("epdms") for r in kept]
    return row


def _paired(a: list[float | None], b: list[float | None]) -> dict[str, Any] | None:
    """Mean and 95% half-width of the paired difference a - b (same episodes / samples)."""
    d = np.array([x - y for x, y in zip(a, b, strict=False) if x is not None and y is not None], np.float64)
    if d.size == 0:
        return None
    return {"mean": float(d.mean()), "ci95": _ci95(list(d)), "n": int(d.size),
            "wins": int((d > 0).sum()), "losses": int((d < 0).sum())}


# ------------------------------------------------------------------------------------------------ tables
def _run(fn: Callable, jobs: list[dict[str, Any]], workers: int, desc: str) -> list[dict[str, Any]]:
    from training.evaluate import run_jobs

    return run_jobs(fn, jobs, workers, progress=not getattr(_ARGS, "no_progress", False), desc=desc)


_ARGS: argparse.Namespace | None = None


def _open_common(args: argparse.Namespace) -> dict[str, Any]:
    if not (math.isfinite(args.duration) and args.duration > 0):
        raise ValueError(f"--duration must be > 0, got {args.duration}")
    return {"checkpoint_dir": args.checkpoint_dir, "samples_per_episode": int(args.samples_per_episode),
            "duration_s": float(args.duration)}


def table_planners(args: argparse.Namespace, planners: tuple[str, ...] | None = None) -> dict[str, Any]:
    """Open loop, every planner on the same samples."""
    from training.planners import canonical_name

    names = planners or tuple(canonical_name(p) for p in args.planners.split(",") if p.strip())
    jobs = [{**j, **_open_common(args), "planners": list(names)} for j in _source_jobs(args)]
    results = _run(_planners_job, jobs, args.workers, "planners open")
    rows = {}
    for p in names:
        recs = [x for r in results if not r.get("dropped") for x in r["by"][p]]
        rows[p] = _row(recs)
        rows[p]["plan_s"] = sum(r["plan_s"].get(p, 0.0) for r in results if not r.get("dropped"))
        rows[p]["episode_epdms"] = [_mean_records(r["by"][p]).get("epdms") for r in results
                                    if not r.get("dropped")]
        rows[p]["sample_pdms"] = [x.get("pdms") for x in recs]
        rows[p]["sample_epdms"] = [x.get("epdms") for x in recs]
        rows[p]["sample_hc"] = [x.get("hc") for x in recs]
        rows[p]["sample_ec"] = [x.get("ec") for x in recs]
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
    paired = {f"{a}-{b}": {k: _paired(rows[a].get(f"sample_{k}", []), rows[b].get(f"sample_{k}", []))
                           for k in ("pdms", "epdms")} for a, b in zip(chain, chain[1:], strict=False)}
    for pair in [q.strip() for q in (getattr(args, "pairs", None) or "").split(",") if q.strip()]:
        a, sep, b = pair.partition("~")
        a, b = (canonical_name(a), canonical_name(b)) if sep else (a, b)
        if not sep or a not in rows or b not in rows:
            raise ValueError(f"--pairs {pair!r}: give A~B with both planners among the rows")
        paired[f"{a}-{b}"] = {k: _paired(rows[a].get(f"sample_{k}", []), rows[b].get(f"sample_{k}", []))
                              for k in ("pdms", "epdms", "hc", "ec")}
    return {"table": "planners", "protocol": "open", "rows": rows, "merged_from": merged, "paired": paired,
            **_meta(args, results)}


def table_components(args: argparse.Namespace) -> dict[str, Any]:
    """Table III analog: M0-M3 open, two-stage and closed (k = 1)."""
    from training import evaluate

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
            jobs = [{"planner": p, "checkpoint_dir": args.checkpoint_dir, "device": "cpu", "preset": "tiny",
                     "split": args.split, "duration_s": float(args.duration), "density": 1.0,
                     "max_samples": int(args.two_stage_groups), "two_stage_stride": 20, "every_k": 1,
                     "extension": "dac", "stamp": _checkpoint_stamp(p, args.checkpoint_dir),
                     "cache_dir": args.cache_dir, **j}
                    for j in _source_jobs(_with(args, episodes=args.two_stage_episodes))]
            results = _run(_two_stage_cached_job, jobs, args.workers, f"{p} two-stage")
            s = evaluate.summarize("two-stage", p, results)
            report["rows"][m]["two_stage"] = {
                "n": s["n"], "episodes": s["episodes"], "epdms": s["epdms"], "pdms": s["pdms"],
                "metrics": s["metrics"], "metrics_stage2": s.get("metrics_stage2"),
                "epdms_ci95": _ci95([x["epdms"] for r in results for x in r["records"]]),
                "group_epdms": [x["epdms"] for r in results for x in r["records"]]}
    if "closed" in protocols:
        for m, p, _d in COMPONENTS:
            guided = p != "diffusiondrive"
            jobs = _closed_jobs(args, p, 1, "dac", False)
            results = _run(_closed_variant_job, jobs, args.workers, f"{p} closed")
            report["rows"][m]["closed"] = _closed_row(results)
            report["rows"][m]["closed"]["guided"] = guided
    rows = report["rows"]
    report["paired"] = {}
    for proto, key in (("open", "episode_epdms"), ("closed", "episode_epdms"), ("two_stage", "group_epdms")):
        if all(proto in rows[m] for m, _p, _d in COMPONENTS):
            report["paired"][proto] = {f"{a}-{b}": _paired(rows[a][proto][key], rows[b][proto][key])
                                       for a, b in (("M3", "M0"), ("M3", "M2"), ("M2", "M0"), ("M1", "M0"))}
    report.update(_meta(args, []))
    return report


def table_extension(args: argparse.Namespace) -> dict[str, Any]:
    """Table V analog: Gamma0-4 in the closed loop."""
    report: dict[str, Any] = {"table": "extension", "planner": args.planner, "rows": {}}
    for name, k, ext, bnext, desc in EXTENSIONS:
        jobs = _closed_jobs(args, args.planner, k, ext, bnext)
        results = _run(_closed_variant_job, jobs, args.workers, f"{name} closed")
        row = _closed_row(results)
        row.update({"every_k": k, "extension": ext, "use_b_next": bnext, "description": desc})
        report["rows"][name] = row
    base = report["rows"]["Gamma0"]["episode_epdms"]
    report["paired_vs_gamma0"] = {n: _paired(r["episode_epdms"], base) for n, r in report["rows"].items()
                                  if n != "Gamma0"}
    report.update(_meta(args, []))
    return report


def table_horizon(args: argparse.Namespace) -> dict[str, Any]:
    """Table VI analog: PDMS vs the age n of the extended goal, L-KE vs DAC-KE (open loop)."""
    horizons = [int(x) for x in args.horizons.split(",")]
    exts = ["linear", "dac"]
    jobs = [{**j, **_open_common(args), "planner": args.planner, "horizons": horizons, "extensions": exts,
             "plan_source": args.plan_source} for j in _source_jobs(args)]
    results = _run(_horizon_job, jobs, args.workers, "horizon open")
    kept = [r for r in results if not r.get("dropped")]
    rows: dict[str, Any] = {}
    for key in [f"{e}@{n}" for e in exts for n in horizons] + ["none", "oracle"]:
        recs = [x for r in kept for x in r["by"][key]]
        rows[key] = _row(recs)
        errs = [e for r in kept for e in r["goal_err"].get(key, [])]
        rows[key]["goal_err_m"] = float(np.mean(errs)) if errs else None
        rows[key]["sample_pdms"] = [x.get("pdms") for x in recs]
    modes: dict[str, int] = {}
    for r in kept:
        for k, v in r["modes"].items():
            modes[k] = modes.get(k, 0) + v
    paired = {f"dac-linear@{n}": _paired(rows[f"dac@{n}"]["sample_pdms"], rows[f"linear@{n}"]["sample_pdms"])
              for n in horizons if n > 0}
    return {"table": "horizon", "protocol": "open", "planner": args.planner, "horizons": horizons, "rows": rows,
            "plan_source": args.plan_source,
            "modes": modes, "paired": paired, **_meta(args, results)}


def _with(args: argparse.Namespace, **over: Any) -> argparse.Namespace:
    d = dict(vars(args))
    d.update(over)
    return argparse.Namespace(**d)


def _meta(args: argparse.Namespace, results: list[dict[str, Any]]) -> dict[str, Any]:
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


# ------------------------------------------------------------------------------------------------ goals
def table_goals(args: argparse.Namespace) -> dict[str, Any]:
    """Goal quality on a dataset: raw / refined goal L2 error at 4 s, Spearman(b, error), plot, BEV examples."""
    from scipy.stats import spearmanr

    from training.evaluate import get_planner
    from world.dataset import SampleReader

    if not args.data:
        raise ValueError("the goals table needs --data DIR (a dataset with the logged 4 s trajectory)")
    reader = SampleReader(args.data)
    idx = _spread(list(range(len(reader))), args.max_samples)
    report: dict[str, Any] = {"table": "goals", "data": args.data, "checkpoint_dir": args.checkpoint_dir, "rows": {}}
    for name in [p.strip() for p in args.planners.split(",") if p.strip()]:
        pl = get_planner(name, args.checkpoint_dir)
        if not pl.guided or pl.guidance is None:
            raise ValueError(f"planner {name!r} has no guidance net")
        raw_err, mu_err, bs, err_xy, meta = [], [], [], [], []
        for i in idx:
            s = reader[i]
            out = pl.guidance.infer({k: s[k] for k in ("camera", "lidar_bev", "ego_status")})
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
               "err_by_b_quartile_m": _by_quartile(b_mean, e)}
        report["rows"][name] = row
        if args.plot_dir and name == args.planners.split(",")[-1].strip():
            report["plot"] = _plot_b_vs_err(b_mean, e, Path(args.plot_dir) / "goal_b_vs_error.png", name, rho)
            report["bev"] = _bev_examples(reader, meta, b_mean, e, Path(args.plot_dir), args.bev_examples,
                                          lambda smp, o, pl=pl: pl.plan(smp, None, (o["mu"], o["b"])))
    return report


def _by_quartile(b: np.ndarray, e: np.ndarray) -> list[dict[str, float]]:
    qs = np.quantile(b, [0, 0.25, 0.5, 0.75, 1.0])
    out = []
    for lo, hi in zip(qs[:-1], qs[1:], strict=True):
        m = (b >= lo) & (b <= hi)
        out.append({"b_lo": float(lo), "b_hi": float(hi), "n": int(m.sum()), "mean_err_m": float(e[m].mean())})
    return out


def _plot_b_vs_err(b: np.ndarray, e: np.ndarray, path: Path, name: str, rho: float) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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
    from schemas.messages import Guidance, Plan, Truth
    from world.pictures import VizFrame, draw_frame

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


def plot_report(report: dict[str, Any], plot_dir: str | Path) -> list[str]:
    """PNG plots of a planners report (sub-metric bars per planner) or a horizon report (PDMS vs n)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(plot_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: list[str] = []
    if report["table"] == "planners":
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
    elif report["table"] == "horizon":
        hs = report["horizons"]
        fig, axes = plt.subplots(1, 2, figsize=(9, 3.6), dpi=110)
        for ext, label in (("linear", "L-KE"), ("dac", "DAC-KE")):
            rows = [report["rows"][f"{ext}@{n}"] for n in hs]
            axes[0].errorbar(hs, [r["pdms"] for r in rows], yerr=[r.get("pdms_ci95") or 0 for r in rows], marker="o",
                             capsize=3, label=label)
            axes[1].plot(hs, [r["goal_err_m"] for r in rows], marker="o", label=label)
        axes[0].axhline(report["rows"]["none"]["pdms"], color="grey", ls="--", label="goal-free")
        axes[0].set_xlabel("goal age n (2 Hz frames)")
        axes[0].set_ylabel("PDMS")
        axes[0].legend(fontsize=7)
        axes[1].set_xlabel("goal age n (2 Hz frames)")
        axes[1].set_ylabel("extended goal L2 error at 4 s (m)")
        axes[1].set_yscale("log")
        axes[1].legend(fontsize=7)
        fig.suptitle(f"Table VI analog, open loop, n={report['rows'][f'dac@{hs[0]}']['n']} samples per point",
                     fontsize=9)
        fig.tight_layout()
        path = out / ("horizon_pdms.png" if report.get("plan_source", "planner") == "planner"
                      else f"horizon_pdms_{report['plan_source']}.png")
        fig.savefig(path)
        plt.close(fig)
        written.append(str(path))
    return written


# ------------------------------------------------------------------------------------------------ markdown
def _f(v: Any, digits: int = 3, scale: float = 1.0) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    return f"{float(v) * scale:.{digits}f}"


def _metric_cols(m: dict[str, float]) -> list[str]:
    return [_f(m.get(k), 3) for k in SUB_METRICS]


def markdown(report: dict[str, Any]) -> str:
    """A markdown table for one report."""
    t = report["table"]
    lines: list[str] = []
    if t == "planners":
        lines.append("| planner | n | PDMS | EPDMS (± 95%) | " + " | ".join(k.upper() for k in SUB_METRICS) + " |")
        lines.append("|---" * (4 + len(SUB_METRICS)) + "|")
        for p, r in report["rows"].items():
            lines.append(f"| {p} | {r['n']} | {_f(r['pdms'])} | {_f(r['epdms'])} ± {_f(r['epdms_ci95'])} | "
                         + " | ".join(_metric_cols(r["metrics"])) + " |")
        for k, d in report.get("paired", {}).items():
            if d and d.get("pdms"):
                a, e = d["pdms"], d["epdms"]
                extra = "".join(f", {m.upper()} {d[m]['mean']:+.3f} ± {_f(d[m]['ci95'], 3)}" for m in ("hc", "ec")
                                if d.get(m))
                lines.append(f"\npaired {k}: PDMS {a['mean']:+.4f} ± {_f(a['ci95'], 4)}, EPDMS {e['mean']:+.4f} ± "
                             f"{_f(e['ci95'], 4)}{extra} (n={a['n']}; PDMS wins {a['wins']}, losses {a['losses']})")
    elif t == "components":
        lines.append("| model | planner | open PDMS | open EPDMS | two-stage EPDMS | closed PDMS | closed EPDMS | "
                     "closed EC | route compl. | collisions/km |")
        lines.append("|---" * 10 + "|")
        for m, r in report["rows"].items():
            o, ts, c = r.get("open", {}), r.get("two_stage", {}), r.get("closed", {})
            lines.append(f"| {m} {r['description']} | {r['planner']} | {_f(o.get('pdms'))} | "
                         f"{_f(o.get('epdms'))} ± {_f(o.get('epdms_ci95'))} (n={o.get('n', '-')}) | "
                         f"{_f(ts.get('epdms'))} ± {_f(ts.get('epdms_ci95'))} (n={ts.get('n', '-')}) | "
                         f"{_f(c.get('pdms'))} | "
                         f"{_f(c.get('epdms'))} ± {_f(c.get('epdms_ci95'))} (n={c.get('n', '-')}, "
                         f"{c.get('episodes', '-')} ep) | {_f(c.get('metrics', {}).get('ec'))} | "
                         f"{_f(c.get('route_completion'))} | {_f(c.get('collisions_per_km'), 2)} |")
        for proto, pairs in report.get("paired", {}).items():
            for k, d in pairs.items():
                if d:
                    lines.append(f"\n{proto} paired EPDMS {k}: {d['mean']:+.4f} ± {_f(d['ci95'], 4)} "
                                 f"(n={d['n']}, wins {d['wins']}, losses {d['losses']})")
    elif t == "extension":
        lines.append("| variant | k | extension | EPDMS (± 95%) | PDMS | EC | DAC | route compl. | collisions/km | "
                     "ext. latency p50 / p95 (µs) | modes |")
        lines.append("|---" * 11 + "|")
        for n, r in report["rows"].items():
            lat = r.get("extension_latency_us")
            lat_s = f"{lat['p50']:.1f} / {lat['p95']:.1f}" if lat else "-"
            modes = ", ".join(f"{k} {v}" for k, v in r.get("guidance_modes", {}).items() if v)
            lines.append(f"| {n} {r['description']} | {r['every_k']} | {r['extension']}"
                         f"{' + b_next' if r['use_b_next'] else ''} | {_f(r['epdms'])} ± {_f(r['epdms_ci95'])} "
                         f"(n={r['n']}, {r['episodes']} ep) | {_f(r['pdms'])} | {_f(r['metrics'].get('ec'))} | "
                         f"{_f(r['metrics'].get('dac'))} | {_f(r.get('route_completion'))} | "
                         f"{_f(r.get('collisions_per_km'), 2)} | {lat_s} | {modes} |")
        for n, d in report.get("paired_vs_gamma0", {}).items():
            if d:
                lines.append(f"\n{n} - Gamma0 paired per-episode EPDMS: {d['mean']:+.4f} ± {_f(d['ci95'], 4)} "
                             f"(n={d['n']} episodes, wins {d['wins']}, losses {d['losses']})")
    elif t == "horizon":
        hs = report["horizons"]
        lines.append("| extension | " + " | ".join(f"n={n}" for n in hs) + " |")
        lines.append("|---" * (1 + len(hs)) + "|")
        for ext, label in (("linear", "L-KE PDMS"), ("dac", "DAC-KE PDMS")):
            lines.append(f"| {label} | " + " | ".join(_f(report["rows"][f"{ext}@{n}"]["pdms"]) for n in hs) + " |")
        for ext, label in (("linear", "L-KE goal L2 (m)"), ("dac", "DAC-KE goal L2 (m)")):
            lines.append(f"| {label} | " + " | ".join(_f(report["rows"][f"{ext}@{n}"]["goal_err_m"], 2)
                                                      for n in hs) + " |")
        nr = report["rows"]["none"]
        n_s = report["rows"][f"dac@{hs[0]}"]["n"]
        orc = report["rows"].get("oracle", {}).get("pdms")
        lines.append(f"\nSame samples: goal-free plan PDMS {_f(nr['pdms'])}; oracle goal (logged 4 s position, "
                     f"fresh b) PDMS {_f(orc)}. Samples per cell: {n_s}; goal from the "
                     f"{report.get('plan_source', 'planner')} motion.")
        for k, d in report.get("paired", {}).items():
            if d:
                lines.append(f"\nPDMS {k}: {d['mean']:+.4f} ± {_f(d['ci95'], 4)} (n={d['n']}, wins {d['wins']}, "
                             f"losses {d['losses']})")
    elif t == "goals":
        lines.append("| guidance | n | raw goal L2 (m) | refined mu L2 (m) | median raw / mu (m) | mean b (x, y) | "
                     "Spearman(b, err) | Spearman x / y |")
        lines.append("|---" * 8 + "|")
        for p, r in report["rows"].items():
            lines.append(f"| {p} | {r['n']} | {_f(r['raw_goal_l2_m'], 2)} | {_f(r['mu_l2_m'], 2)} | "
                         f"{_f(r['raw_goal_l2_median_m'], 2)} / {_f(r['mu_l2_median_m'], 2)} | "
                         f"{_f(r['b_mean'][0], 2)}, {_f(r['b_mean'][1], 2)} | {_f(r['spearman_b_vs_err'])} "
                         f"(p={r['spearman_p']:.1g}) | {_f(r['spearman_bx_vs_errx'])} / "
                         f"{_f(r['spearman_by_vs_erry'])} |")
    return "\n".join(lines) + "\n"


# ------------------------------------------------------------------------------------------------ CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = ("The paper's ablation tables: components (Table III), extension (Table V), horizon "
                          "(Table VI), plus planners (open loop, every row) and goals (goal quality).")
    parser.add_argument("table", choices=TABLES)
    parser.add_argument("--split", default="test", choices=SPLITS)
    parser.add_argument("--seeds", default=None, help="seed range A:B inside the split")
    parser.add_argument("--scenarios", default="all")
    parser.add_argument("--episodes", type=int, default=None, help="episodes (open-loop tables; default all of "
                        "--data, else 8)")
    parser.add_argument("--data", default=None, help="open-loop tables and goals: a dataset folder (e.g. "
                        "data/test) instead of rolling out --split/--seeds")
    parser.add_argument("--duration", type=float, default=20.0, help="open loop: seconds per rolled-out episode")
    parser.add_argument("--open-from", default=None, help="components: take the open-loop rows from this "
                        "`planners` JSON report (same samples) instead of rerunning them")
    parser.add_argument("--samples-per-episode", type=int, default=2, help="open loop: scored samples per episode")
    parser.add_argument("--closed-episodes", type=int, default=None, help="closed loop: episodes (default "
                        "--episodes, else 8)")
    parser.add_argument("--closed-duration", type=float, default=15.0, help="closed loop: seconds per episode")
    parser.add_argument("--two-stage-episodes", type=int, default=8)
    parser.add_argument("--two-stage-groups", type=int, default=1, help="two-stage groups per episode")
    parser.add_argument("--protocols", default="open,two-stage,closed", help="components: which protocols")
    parser.add_argument("--planner", default="mimir", help="extension/horizon: the guided planner")
    parser.add_argument("--planners", default=",".join(ALL_PLANNERS), help="planners/goals: comma list")
    parser.add_argument("--merge-from", default=None, help="planners: keep the rows of this earlier planners "
                        "report (same samples) for planners not given in --planners")
    parser.add_argument("--pairs", default=None, help="planners: extra paired differences, comma list of A~B "
                        "(PDMS, EPDMS, HC, EC per sample)")
    parser.add_argument("--horizons", default=",".join(str(n) for n in HORIZONS))
    parser.add_argument("--plan-source", choices=("planner", "log"), default="planner",
                        help="horizon: the latest plan the cache extrapolates from: the planner's plan of frame "
                        "t-1 (default) or the logged ego motion after t-1 (privileged diagnostic)")
    parser.add_argument("--max-samples", type=int, default=None, help="goals: at most N samples, spread")
    parser.add_argument("--plot-dir", default=None, help="goals/planners/horizon: write PNG plots here")
    parser.add_argument("--bev-examples", type=int, default=4)
    parser.add_argument("--checkpoint-dir", default=None)
    parser.add_argument("--cache-dir", default="runs/ablate-cache", help="closed-loop episode results cache "
                        "('' to disable)")
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--json", required=True)
    parser.add_argument("--markdown", default=None)
    parser.add_argument("--no-progress", action="store_true")


def run(args: argparse.Namespace) -> int:
    global _ARGS
    from training.evaluate import _jsonable

    if args.workers < 1:
        raise ValueError("--workers must be >= 1")
    if args.samples_per_episode < 1:
        raise ValueError("--samples-per-episode must be >= 1")
    _ARGS = args
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    from training.ablate_goal_response import markdown_goal_response, table_goal_response

    fn = {"components": table_components, "extension": table_extension, "horizon": table_horizon,
          "planners": table_planners, "goals": table_goals, "goal-response": table_goal_response}[args.table]
    report = fn(args)
    report["wall_s"] = time.perf_counter() - t0
    path = Path(args.json)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(_jsonable(report), indent=1))
    if args.plot_dir and args.table in ("planners", "horizon"):
        report["plots"] = plot_report(report, args.plot_dir)
        path.write_text(json.dumps(_jsonable(report), indent=1))
    md = markdown_goal_response(report) if args.table == "goal-response" else markdown(report)
    if args.markdown:
        Path(args.markdown).parent.mkdir(parents=True, exist_ok=True)
        Path(args.markdown).write_text(md)
    print(md)
    print(f"ablate {args.table}: {report['wall_s']:.1f} s -> {path}")
    return 0


__all__ = ["TABLES", "add_arguments", "run", "markdown"]
