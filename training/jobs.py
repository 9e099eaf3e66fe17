"""The job layer that evaluation (`mimir eval`) and every ablation table share.

A job is one episode's work: a typed dict (`EvalJob`, so it pickles to spawn workers and Ray tasks and hashes into a
cache key as it is), run by `run_jobs` on the worker the command chose (runtime.workers: sequential, process or ray)
with one progress bar over all episodes, and optionally cached on disk by `cached` under a key of the job, the
checkpoints it uses and the scorer's and world's code. A cache entry is written to a temporary file and renamed,
so a killed run leaves no truncated entry; one that cannot be read anyway is computed again. Episode sources
(`episode_jobs`, `load_log`) and the small statistics every report uses (`means`, `ci95`, `paired`) live here
too, so no table reaches into another module's private functions.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypedDict

import numpy as np

from runtime.workers import RunInfo, Runner, WorkerOptions
from training.planners import checkpoint_paths
from world import logs
from world.dataset import SampleReader, plan_episodes
from world.splits import parse_scenarios, parse_seeds

DEFAULT_EPISODES = 8


class EvalJob(TypedDict, total=False):
    """One episode of work. Source: (scenario, seed, split) to roll out, or (data, episode) of a dataset."""

    index: int
    scenario: str
    seed: int
    split: str
    data: str
    episode: int
    # the planner and how it runs
    planner: str
    planners: list[str]
    checkpoint_dir: str | None
    device: str
    preset: str
    duration_s: float
    density: float
    every_k: int
    extension: str
    use_b_next: bool
    scoring: str  # scoring.scene.scoring_mode: world, upstream or upstream-exact options
    controller: str  # closed loop: the vehicle's controller (world.vehicle.CONTROLLERS)
    # protocol / table parameters
    max_samples: int | None
    samples_per_episode: int
    two_stage_stride: int
    horizons: list[int]
    extensions: list[str]
    plan_source: str
    # cache
    stamp: str
    cache_dir: str | None


Result = dict[str, Any]


def spread(items: list, limit: int | None) -> list:
    """At most `limit` items evenly spread over the list (all when limit is None)."""
    if limit is None or len(items) <= limit:
        return list(items)
    idx = np.unique(np.linspace(0, len(items) - 1, limit).round().astype(int))
    return [items[i] for i in idx]


def episode_jobs(split: str, seeds: str | None, scenarios: str, episodes: int | None, data: str | None = None,
                 pick: str = "first") -> list[EvalJob]:
    """One job per episode: a dataset's episodes of `scenarios` (the first or an evenly `spread` `episodes` of
    them), or rollouts of `split`/`seeds` (all of --seeds, else `episodes`, else DEFAULT_EPISODES)."""
    names = parse_scenarios(scenarios)
    if data:
        reader = SampleReader(data)
        eps = [(i, e) for i, e in enumerate(reader.episodes) if e.get("scenario") in names]
        eps = spread(eps, episodes) if pick == "spread" else (eps if episodes is None else eps[:episodes])
        if not eps:
            raise ValueError(f"{data} has no episodes of scenarios {', '.join(names)}")
        return [EvalJob(index=j, data=str(data), episode=i, scenario=e.get("scenario"), seed=e.get("seed"),
                        split=split) for j, (i, e) in enumerate(eps)]
    seed_range = parse_seeds(seeds) if seeds else None
    n = episodes if (episodes is not None or seed_range is not None) else DEFAULT_EPISODES
    plan = plan_episodes(split, n, seed_range, names)
    return [EvalJob(index=i, scenario=s, seed=seed, split=split) for i, (s, seed) in enumerate(plan)]


def load_log(job: EvalJob) -> tuple[Any, str | None]:
    """(EpisodeLog, None), or (None, drop reason) when the expert rollout was dropped or failed."""
    if job.get("data"):
        return SampleReader(job["data"]).log(job["episode"]), None
    try:
        log = logs.rollout_episode(job["scenario"], job["seed"], job["split"], job.get("duration_s", 20.0),
                                   job.get("density", 1.0))
    except Exception as exc:  # noqa: BLE001 - one broken seed is counted, not fatal
        return None, f"error:{type(exc).__name__}"
    return log, (None if log is not None else (logs.last_drop_reason or "rejected"))


# ------------------------------------------------------------------------------------------------ running
def worker_init() -> None:
    """One thread per worker (and in the parent for the sequential worker, so every worker computes alike):
    parallelism comes from processes, not from BLAS/cv2 threads."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import cv2
    import torch

    cv2.setNumThreads(1)
    torch.set_num_threads(1)


def job_label(job: EvalJob) -> str:
    """How a failed job is named: its episode."""
    where = f"data {job['data']} episode {job['episode']}" if job.get("data") else \
        f"{job.get('scenario')} seed {job.get('seed')}"
    return f"episode {job.get('index')} ({where}{', ' + job['planner'] if job.get('planner') else ''})"


def run_jobs(fn: Callable[[EvalJob], Result], jobs: list[EvalJob], workers: WorkerOptions | int,
             progress: bool = True, desc: str = "eval") -> list[Result]:
    """`run_jobs_info` without the RunInfo."""
    return run_jobs_info(fn, jobs, workers, progress, desc)[0]


def run_jobs_info(fn: Callable[[EvalJob], Result], jobs: list[EvalJob], workers: WorkerOptions | int,
                  progress: bool = True, desc: str = "eval") -> tuple[list[Result], RunInfo]:
    """Run jobs on the chosen worker (an int: that many spawn processes) with one bar over all of them; results
    in job order, whichever worker finished them, and how they were run."""
    options = workers if isinstance(workers, WorkerOptions) else WorkerOptions(workers=max(int(workers), 1))
    runner = Runner(options, initializer=worker_init, label=job_label)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), desc=f"{desc} [{options.worker}]", unit="ep", dynamic_ncols=True)
    results: list[Result] = []
    try:
        for _, res in runner.map_unordered(fn, jobs):
            results.append(res)
            if bar is not None:
                done = [r for r in results if r.get("records")]
                if done:
                    bar.set_postfix(epdms=f"{np.mean([x['epdms'] for r in done for x in r['records']]):.3f}")
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    return sorted(results, key=lambda r: r["index"]), runner.info


# ------------------------------------------------------------------------------------------------ cache
def job_key(job: EvalJob) -> str:
    text = json.dumps({k: v for k, v in sorted(job.items()) if k not in ("index", "cache_dir")}, sort_keys=True)
    return hashlib.sha1(text.encode()).hexdigest()[:16]


def cached(fn: Callable[[EvalJob], Result], job: EvalJob, prefix: str = "") -> Result:
    """fn(job), read from / written to job["cache_dir"]/<prefix><key>.json when a cache dir is set; an entry that
    cannot be read (truncated, not JSON, not a result) counts as missing and is computed and written again."""
    path = Path(job["cache_dir"]) / f"{prefix}{job_key(job)}.json" if job.get("cache_dir") else None
    if path is not None:
        res = read_cache_entry(path)
        if res is not None:
            res["index"] = job["index"]
            return res
    res = fn(job)
    if path is not None:
        write_atomic(path, json.dumps(jsonable(res)))
    return res


def read_cache_entry(path: Path) -> Result | None:
    """The cached result at `path`, or None when there is none or it cannot be read."""
    try:
        res = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError):
        return None
    return res if isinstance(res, dict) else None


def write_atomic(path: Path, text: str) -> None:
    """Write `text` to `path` through a temporary file in the same folder and a rename: readers (and a rerun after
    a kill) see the old file or the whole new one, never part of it."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def checkpoint_stamp(planner: str, checkpoint_dir: str | None) -> str:
    """Names, sizes and mtimes of a planner's checkpoint files: a changed checkpoint invalidates the cache. A learned
    planner's stamp also hashes the code that runs it (its inference defaults live there: a new default is a new
    row, not the old row's cached episodes)."""
    parts = []
    for p in checkpoint_paths(planner, checkpoint_dir):
        st = p.stat()
        parts.append(f"{p.name}:{st.st_size}:{int(st.st_mtime)}")
    stamp = ",".join(parts) + "|" + code_stamp()
    return f"{stamp}|{source_hash(INFERENCE_SOURCES)}" if parts else stamp


REPO_ROOT = Path(__file__).resolve().parent.parent
SCORER_SOURCES = ("scoring", "world")
INFERENCE_SOURCES = ("fast_planner", "slow_guidance", "perception", "training/planners.py", "training/baselines.py")


def code_stamp() -> str:
    """Hash of the scorer's and the world's source files: a changed scorer or vehicle invalidates the cache."""
    return source_hash(SCORER_SOURCES)


def source_hash(sources: tuple[str, ...], root: Path = REPO_ROOT) -> str:
    """sha1 (12 hex) of the named folders' *.py files (sorted) and files, relative to `root`."""
    h = hashlib.sha1()
    for name in sources:
        path = root / name
        for f in sorted(path.glob("*.py")) if path.is_dir() else [path]:
            h.update(f.name.encode())
            h.update(f.read_bytes())
    return h.hexdigest()[:12]


# ------------------------------------------------------------------------------------------------ statistics
def means(records: list[dict[str, Any]], skip: tuple[str, ...] = ("step", "stage2")) -> dict[str, float]:
    """Mean of every finite numeric field over the records."""
    keys = [k for k in records[0] if k not in skip] if records else []
    out = {}
    for k in keys:
        vals = np.array([r[k] for r in records], dtype=np.float64)
        vals = vals[np.isfinite(vals)]
        if vals.size:
            out[k] = float(vals.mean())
    return out


def ci95(values: list[Any]) -> float | None:
    """Half-width of a normal 95% interval of the mean (None below 2 values)."""
    v = np.array([x for x in values if x is not None and math.isfinite(float(x))], np.float64)
    if v.size < 2:
        return None
    return float(1.96 * v.std(ddof=1) / math.sqrt(v.size))


def paired(a: list[float | None], b: list[float | None]) -> dict[str, Any] | None:
    """Mean and 95% half-width of the paired difference a - b (same episodes / samples)."""
    d = np.array([x - y for x, y in zip(a, b, strict=False) if x is not None and y is not None], np.float64)
    if d.size == 0:
        return None
    return {"mean": float(d.mean()), "ci95": ci95(list(d)), "n": int(d.size),
            "wins": int((d > 0).sum()), "losses": int((d < 0).sum())}


def collisions_per_km_ci(crashes: np.ndarray, km: np.ndarray, n_boot: int = 2000, seed: int = 0
                         ) -> tuple[float, float] | None:
    """95% bootstrap interval (over episodes, fixed seed: the same report every run) of sum(crashes) / sum(km)."""
    if crashes.size < 2:
        return None
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, crashes.size, size=(n_boot, crashes.size))
    total_km = km[idx].sum(axis=1)
    rate = np.where(total_km > 0, crashes[idx].sum(axis=1) / np.maximum(total_km, 1e-9), 0.0)
    return float(np.percentile(rate, 2.5)), float(np.percentile(rate, 97.5))


def closed_stats(results: list[Result]) -> dict[str, Any]:
    """The closed-loop headline of episodes, driving first (docs/world.md, "Closed-loop scores"): driving score,
    off-road rate, time and farthest distance off the road, collisions per km (with intervals), route
    completion, v1 PDMS; then the guidance modes. EPDMS stays in the report, after these."""
    eps = [res["episode"] for res in results if "episode" in res]
    if not eps:
        return {}
    km_each = np.array([e["distance_m"] for e in eps], np.float64) / 1000.0
    crash_each = np.array([float(e["crashed"]) for e in eps])
    km, crashes = float(km_each.sum()), int(crash_each.sum())
    modes: dict[str, int] = {}
    for e in eps:
        for k, v in e["modes"].items():
            modes[k] = modes.get(k, 0) + v

    def col(key: str, default: float = 0.0) -> list[float]:
        return [float(e.get(key, default)) for e in eps]

    ds = [e["driving_score"] for e in eps if e.get("driving_score") is not None]
    goals: dict[str, int] = {}
    for e in eps:
        for k, v in e.get("goals", {}).items():
            goals[k] = goals.get(k, 0) + v

    def off_share(kinds: tuple[str, ...]) -> float | None:
        off = sum(goals.get(f"{k}_off", 0) for k in kinds)
        total = off + sum(goals.get(f"{k}_on", 0) for k in kinds)
        return off / total if total else None

    pdms_ep = [e["pdms"] for e in eps if e.get("pdms") is not None]
    return {"driving_score": float(np.mean(ds)) if ds else None, "driving_score_ci95": ci95(ds),
            "off_road_rate": float(np.mean([e["off_road"] for e in eps])),
            "off_road_rate_ci95": ci95([float(e["off_road"]) for e in eps]),
            "off_road_time_s": float(np.mean(col("off_road_time_s"))),
            "max_off_road_m": float(np.max(col("max_off_road_m"))),
            "collisions": crashes, "distance_km": km,
            "collisions_per_km": crashes / km if km > 0 else (math.inf if crashes else 0.0),
            "collisions_per_km_ci95": collisions_per_km_ci(crash_each, km_each),
            "route_completion": float(np.mean([e["route_completion"] for e in eps])),
            "route_completion_ci95": ci95([e["route_completion"] for e in eps]),
            "episode_pdms": float(np.mean(pdms_ep)) if pdms_ep else None,
            "goals_off_road": off_share(("fresh", "extended")), "fresh_goals_off_road": off_share(("fresh",)),
            "extended_goals_off_road": off_share(("extended",)), "goal_counts": goals,
            "guidance_modes": modes}


def jsonable(x: Any) -> Any:
    """Plain JSON: NaN/inf become null, numpy scalars become Python numbers."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(float(x)) else None
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x
