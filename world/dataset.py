"""Expert episodes -> 2 Hz training samples in sharded, memory-mappable files (`mimir world dataset`).

Sample at 10 Hz log step t (every 0.5 s, only where the full history and future exist), all in ego frame t:
    sensors (camera, lidar_bev, bev_semantic) from world.sensors; ego_status = command one-hot (4), velocity
    (vx, vy) and acceleration (ax, ay) (see `ego_status_of`); ego_history = poses at t-1.5, t-1.0, t-0.5 s
    and t (oldest first, the last is (0, 0, 0)); trajectory = the 8 poses at t+0.5 ... t+4 s; agents = the
    agent-head boxes with agents_mask; plus (beyond schemas.world_types.sample_fields) the agents' futures: the same
    slots' (x, y, heading) at the 8 future times with a presence mask. What scoring needs (lanes, drivable
    area, route, every agent's motion) is the episode's EpisodeLog, saved under DIR/logs/ and named in the
    manifest; each sample's `episode` is its index in manifest["episodes"] and `step` its 10 Hz log step.

On disk:
    DIR/manifest.json                  format version, preset, split, fields, shards, episodes, drops
    DIR/shards/NNNNN/<field>.npy       SHARD_SIZE samples per shard (the last one may be shorter)
    DIR/logs/<scenario>_<seed>.npz/.json   world.logs.save_log

Workers (runtime.workers: `--worker sequential|process|ray`) each roll out whole episodes; the parent writes their
results in episode order, so the files are identical for any worker and any `--workers` (the world and the
sensors are deterministic).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from runtime.workers import Runner, WorkerOptions, add_worker_arguments, options_from_args
from schemas.features import ego_motion, ego_status_of
from schemas.geometry import absolute_to_relative
from schemas.messages import SensorFrame
from schemas.presets import Preset, get_preset
from schemas.world_types import AGENT_FIELDS, EGO_FIELDS, MAX_AGENTS, EpisodeLog, sample_fields
from world.sensors import agents_in_ego_frame, nearest_agent_rows, renderer_for
from world.splits import SCENARIOS, SPLITS, parse_scenarios, parse_seeds, seed_range, split_of_seed

FORMAT_VERSION = 1
SHARD_SIZE = 256
SAMPLE_DT_S = 0.5
MANIFEST = "manifest.json"

_IX, _IY, _IH = (EGO_FIELDS.index(n) for n in ("x", "y", "heading"))


def dataset_fields(preset: Preset) -> dict[str, tuple[str, tuple[int, ...]]]:
    """Every per-sample array the writer stores: schemas.world_types.sample_fields plus the agents' futures."""
    fields = sample_fields(preset.sensors.camera_hw, preset.sensors.bev_hw)
    fields["agents_future"] = ("float32", (MAX_AGENTS, preset.horizon_poses, 3))
    fields["agents_future_mask"] = ("bool", (MAX_AGENTS, preset.horizon_poses))
    return fields


# ---------------------------------------------------------------------------------------------- samples
def log_frame(log: EpisodeLog, step: int, camera: np.ndarray, lidar_bev: np.ndarray) -> SensorFrame:
    """The SensorFrame the live world would publish at 10 Hz log step `step` (2 Hz frame id), with the sensors
    rendered for it: how open-loop evaluation feeds logged samples through the services' steps."""
    stride = int(round(SAMPLE_DT_S / log.dt_s))
    velocity, acceleration = ego_motion(log.ego[step])
    return SensorFrame(stamp_ns=int(round(step * float(log.dt_s) * 1e9)), frame_id=step // stride, source="world",
                       ego_pose=np.asarray(log.ego[step, [_IX, _IY, _IH]], np.float64), ego_velocity=velocity,
                       ego_acceleration=acceleration, command=int(log.commands[step]), camera=camera,
                       lidar_bev=lidar_bev, scenario=log.scenario)


def sample_steps(log: EpisodeLog, preset: Preset) -> np.ndarray:
    """10 Hz log steps that get a sample: every 0.5 s with full history and future inside the log."""
    stride = int(round(SAMPLE_DT_S / log.dt_s))
    if stride < 1 or abs(stride * log.dt_s - SAMPLE_DT_S) > 1e-6:
        raise ValueError(f"log dt {log.dt_s} s does not divide the {SAMPLE_DT_S} s sample spacing")
    first = (preset.history_frames - 1) * stride
    last = log.n_steps - 1 - preset.horizon_poses * stride
    return np.arange(first, last + 1, stride, dtype=np.int64)


def episode_samples(log: EpisodeLog, preset: Preset) -> dict[str, np.ndarray]:
    """All samples of one episode, stacked per field (n, ...); `episode` is left 0 for the writer to set."""
    fields = dataset_fields(preset)
    steps = sample_steps(log, preset)
    out = {k: np.zeros((steps.size, *shape), dtype=dtype) for k, (dtype, shape) in fields.items()}
    if steps.size == 0:
        return out
    stride = int(round(SAMPLE_DT_S / log.dt_s))
    spec = preset.sensors
    renderer = renderer_for(log.geometry, spec)
    hist = (np.arange(preset.history_frames) - (preset.history_frames - 1)) * stride
    fut = np.arange(1, preset.horizon_poses + 1) * stride
    ego_poses = log.ego[:, [_IX, _IY, _IH]]
    ia = [AGENT_FIELDS.index(n) for n in ("x", "y", "heading")]
    for k, t in enumerate(steps):
        pose = ego_poses[t]
        agents = log.agents[t]
        sensors = renderer.render(pose, agents)
        out["camera"][k] = sensors["camera"]
        out["lidar_bev"][k] = sensors["lidar_bev"]
        out["bev_semantic"][k] = sensors["bev_semantic"]
        out["ego_status"][k] = ego_status_of(log.ego[t], int(log.commands[t]))
        out["ego_history"][k] = absolute_to_relative(pose, ego_poses[t + hist])
        out["trajectory"][k] = absolute_to_relative(pose, ego_poses[t + fut])
        rows = nearest_agent_rows(agents, pose, spec)
        if rows.size:
            out["agents"][k, : rows.size] = agents_in_ego_frame(agents[rows], pose)
            out["agents_mask"][k, : rows.size] = True
            future = log.agents[t + fut][:, rows][:, :, ia]  # (8, K, 3) world
            present = np.all(np.isfinite(future), axis=2)
            rel = absolute_to_relative(pose, np.nan_to_num(future.reshape(-1, 3))).reshape(future.shape)
            rel[~present] = 0.0
            out["agents_future"][k, : rows.size] = rel.transpose(1, 0, 2)
            out["agents_future_mask"][k, : rows.size] = present.T
        out["step"][k] = t
    return out


# ------------------------------------------------------------------------------------------ episode plan
def plan_episodes(
    split: str, n_episodes: int | None = None, seeds: range | None = None, scenarios: tuple[str, ...] = SCENARIOS
) -> list[tuple[str, int]]:
    """(scenario, seed) per episode: scenarios round-robin, consecutive seeds from `seeds` or the split's range."""
    split_seeds = seed_range(split)
    if not scenarios:
        raise ValueError("no scenarios given")
    if seeds is None:
        if n_episodes is None:
            raise ValueError("give --episodes N or --seeds A:B")
        seeds = split_seeds
    else:
        outside = [s for s in (seeds.start, seeds.stop - 1) if split_of_seed(s) != split]
        if outside:
            raise ValueError(
                f"seeds {seeds.start}:{seeds.stop} are not all in split {split!r} "
                f"({split_seeds.start}:{split_seeds.stop}); seeds must not leak between splits"
            )
    n = len(seeds) if n_episodes is None else int(n_episodes)
    if n <= 0:
        raise ValueError(f"--episodes must be >= 1, got {n}")
    if n > len(seeds):
        raise ValueError(f"--episodes {n} needs {n} seeds but the seed range has only {len(seeds)}")
    return [(scenarios[i % len(scenarios)], int(seeds[i])) for i in range(n)]


# ------------------------------------------------------------------------------------------------ workers
def _worker_init() -> None:
    """One thread per worker process: parallelism comes from processes, not from BLAS/cv2 threads."""
    import cv2

    cv2.setNumThreads(1)


def _episode_job(job: dict[str, Any]) -> dict[str, Any]:
    """Roll out one episode, save its log, render its samples. Runs in a worker process."""
    from world import logs

    result: dict[str, Any] = {"index": job["index"], "scenario": job["scenario"], "seed": job["seed"]}
    try:
        log = logs.rollout_episode(job["scenario"], job["seed"], job["split"], job["duration_s"], job["density"])
    except Exception as exc:  # a world bug for one seed must not lose the whole dataset; it is counted
        result.update(reason=f"error:{type(exc).__name__}", message=str(exc)[:300])
        return result
    if log is None:
        result["reason"] = logs.last_drop_reason or "rejected"
        return result
    samples = episode_samples(log, get_preset(job["preset"]))
    if samples["step"].shape[0] == 0:
        result["reason"] = "too_short"
        return result
    name = f"{job['scenario']}_{job['seed']:06d}"
    logs.save_log(log, Path(job["logs_dir"]) / name)
    result.update(reason=None, log=f"logs/{name}.npz", samples=samples)
    return result


def _episode_label(job: dict[str, Any]) -> str:
    return f"episode {job['index']} ({job['scenario']} seed {job['seed']})"


# ------------------------------------------------------------------------------------------------- writer
class _ShardWriter:
    """Appends samples into fixed-capacity memory-mapped .npy shards; the last shard is trimmed on close."""

    def __init__(self, root: Path, fields: dict[str, tuple[str, tuple[int, ...]]], shard_size: int) -> None:
        self.root, self.fields, self.shard_size = root, fields, shard_size
        self.shards: list[dict[str, Any]] = []
        self._arrays: dict[str, np.memmap] = {}
        self._fill = 0
        self.total = 0

    def _open(self) -> None:
        rel = f"shards/{len(self.shards):05d}"
        (self.root / rel).mkdir(parents=True, exist_ok=True)
        self._arrays = {
            name: np.lib.format.open_memmap(
                self.root / rel / f"{name}.npy", mode="w+", dtype=np.dtype(dtype), shape=(self.shard_size, *shape)
            )
            for name, (dtype, shape) in self.fields.items()
        }
        self.shards.append({"path": rel, "n": 0})
        self._fill = 0

    def append(self, samples: dict[str, np.ndarray]) -> None:
        n = samples["step"].shape[0]
        done = 0
        while done < n:
            if not self._arrays or self._fill == self.shard_size:
                self._flush()
                self._open()
            take = min(n - done, self.shard_size - self._fill)
            for name, arr in self._arrays.items():
                arr[self._fill : self._fill + take] = samples[name][done : done + take]
            self._fill += take
            self.shards[-1]["n"] = self._fill
            done += take
        self.total += n

    def _flush(self) -> None:
        for arr in self._arrays.values():
            arr.flush()
        self._arrays = {}

    def close(self) -> None:
        """Flush, and rewrite a partly filled last shard at its exact length."""
        partial = bool(self._arrays) and self._fill < self.shard_size
        self._flush()
        if partial:
            shard = self.shards[-1]
            for name in self.fields:
                path = self.root / shard["path"] / f"{name}.npy"
                data = np.array(np.load(path, mmap_mode="r")[: shard["n"]])
                np.save(path, data)


def prepare_dataset_dir(out: str | Path, overwrite: bool, parts: tuple[str, ...], check_only: bool = False) -> Path:
    """Create `out`; an existing manifest or one of `parts` there is an error unless `overwrite` (then removed).
    `check_only`: raise that error, touch nothing (writers that stage the dataset elsewhere and swap it in)."""
    root = Path(out)
    existing = [p for p in (root / MANIFEST, *(root / name for name in parts)) if p.exists()]
    if existing and not overwrite:
        raise ValueError(f"{root} already holds a dataset ({existing[0].name}); pass --overwrite to replace it")
    if check_only:
        return root
    for p in existing:
        shutil.rmtree(p) if p.is_dir() else p.unlink()
    root.mkdir(parents=True, exist_ok=True)
    return root


def write_dataset(
    out: str | Path,
    split: str,
    episodes: list[tuple[str, int]],
    preset_name: str = "tiny",
    workers: int | WorkerOptions = 1,
    duration_s: float = 20.0,
    density: float = 1.0,
    overwrite: bool = False,
    progress: bool = True,
    shard_size: int = SHARD_SIZE,
    episode_job: Callable[[dict[str, Any]], dict[str, Any]] | None = None,
    job_extra: dict[str, Any] | None = None,
    manifest_extra: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Generate the episodes (in parallel: `workers` spawn processes, or the worker WorkerOptions name), write
    shards, logs and the manifest; returns the manifest (with `_run`: how it ran, not written to disk).

    `episode_job` (default: the expert's rollout) makes one episode's result from its job dict (plus
    `job_extra`); a result's `extra` dict goes into its manifest episode entry (training.dagger uses both);
    `manifest_extra` is merged into the manifest."""
    from tqdm import tqdm

    preset = get_preset(preset_name)
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; choose one of {', '.join(SPLITS)}")
    options = workers if isinstance(workers, WorkerOptions) else WorkerOptions(workers=int(workers))
    if not np.isfinite(duration_s) or duration_s <= 0:
        raise ValueError(f"--duration must be > 0 seconds, got {duration_s}")
    if shard_size < 1:
        raise ValueError(f"shard_size must be >= 1, got {shard_size}")
    root = prepare_dataset_dir(out, overwrite, ("shards", "logs"))
    fields = dataset_fields(preset)
    jobs = [
        {
            "index": i, "scenario": sc, "seed": seed, "split": split, "duration_s": float(duration_s),
            "density": float(density), "preset": preset.name, "logs_dir": str(root / "logs"),
        } | dict(job_extra or {})
        for i, (sc, seed) in enumerate(episodes)
    ]  # fmt: skip
    writer = _ShardWriter(root, fields, shard_size)
    kept: list[dict[str, Any]] = []
    dropped: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    bar = tqdm(total=len(jobs), unit="ep", desc=f"dataset {split} [{options.worker}]", disable=not progress,
               dynamic_ncols=True)
    runner = Runner(options, initializer=_worker_init, label=_episode_label)
    try:
        for res in runner.map(episode_job or _episode_job, jobs):
            if res["reason"] is not None:
                dropped.append({k: res[k] for k in ("scenario", "seed", "reason")} | {"message": res.get("message")})
            else:
                samples = res["samples"]
                samples["episode"][:] = len(kept)
                kept.append(
                    {
                        "scenario": res["scenario"], "seed": res["seed"], "split": split,
                        "n_samples": int(samples["step"].shape[0]), "first_sample": writer.total, "log": res["log"],
                    } | dict(res.get("extra") or {})
                )  # fmt: skip
                writer.append(samples)
            bar.update(1)
            bar.set_postfix(samples=writer.total, dropped=len(dropped))
    finally:
        bar.close()
        writer.close()
    elapsed = time.perf_counter() - t0
    manifest = {
        "format": "mimir.world.dataset",
        "format_version": FORMAT_VERSION,
        "preset": preset.name,
        "split": split,
        "sample_dt_s": SAMPLE_DT_S,
        "duration_s": float(duration_s),
        "density": float(density),
        "shard_size": shard_size,
        "fields": {k: [d, list(s)] for k, (d, s) in fields.items()},
        "n_samples": writer.total,
        "shards": writer.shards,
        "episodes": kept,
        "dropped": dict(sorted(Counter(d["reason"] for d in dropped).items())),
        "dropped_episodes": dropped,
    } | dict(manifest_extra or {})
    tmp = root / (MANIFEST + ".tmp")
    tmp.write_text(json.dumps(manifest, indent=1))
    os.replace(tmp, root / MANIFEST)
    manifest["_elapsed_s"] = elapsed  # not on disk: the file must not depend on timing (or on the worker)
    manifest["_run"] = runner.info.as_dict()
    return manifest


# ------------------------------------------------------------------------------------------------- reader
class SampleReader:
    """Random access to a written dataset: memory-mapped shards, `reader[i] -> dict of numpy arrays`."""

    def __init__(self, path: str | Path) -> None:
        self.root = Path(path)
        mpath = self.root / MANIFEST
        if not mpath.exists():
            raise FileNotFoundError(f"{mpath} not found: not a dataset written by `mimir world dataset`")
        self.manifest: dict[str, Any] = json.loads(mpath.read_text())
        if self.manifest.get("format_version") != FORMAT_VERSION:
            raise ValueError(f"{mpath}: unsupported dataset format {self.manifest.get('format_version')!r}")
        self.fields = {k: (d, tuple(s)) for k, (d, s) in self.manifest["fields"].items()}
        self._shards = [
            {name: np.load(self.root / sh["path"] / f"{name}.npy", mmap_mode="r") for name in self.fields}
            for sh in self.manifest["shards"]
        ]
        sizes = np.array([sh["n"] for sh in self.manifest["shards"]], dtype=np.int64)
        self._starts = np.concatenate([[0], np.cumsum(sizes)])
        for sh, arrays in zip(self.manifest["shards"], self._shards, strict=True):
            for name, (dtype, shape) in self.fields.items():
                a = arrays[name]
                if a.shape != (sh["n"], *shape) or a.dtype != np.dtype(dtype):
                    raise ValueError(f"{sh['path']}/{name}.npy is {a.dtype}{a.shape}, manifest says {dtype}{shape}")

    def __len__(self) -> int:
        return int(self._starts[-1])

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        n = len(self)
        j = int(i) + n if int(i) < 0 else int(i)
        if not 0 <= j < n:
            raise IndexError(f"sample {i} out of range for a dataset of {n}")
        shard = int(np.searchsorted(self._starts, j, side="right")) - 1
        off = j - int(self._starts[shard])
        return {name: np.array(arr[off]) for name, arr in self._shards[shard].items()}

    def column(self, name: str) -> np.ndarray:
        """One field of every sample, in reader order (e.g. `episode`, `step`), without reading the others."""
        if name not in self.fields:
            raise KeyError(f"{self.root} has no field {name!r}")
        if not self._shards:
            dtype, shape = self.fields[name]
            return np.zeros((0, *shape), np.dtype(dtype))
        return np.concatenate([np.asarray(arrays[name]) for arrays in self._shards])

    @property
    def episodes(self) -> list[dict[str, Any]]:
        return self.manifest["episodes"]

    @property
    def preset(self) -> Preset:
        return get_preset(self.manifest["preset"])

    def log(self, episode: int) -> EpisodeLog:
        """The EpisodeLog of manifest episode `episode` (a sample's `episode` field), for scoring."""
        from world.logs import load_log

        if not 0 <= int(episode) < len(self.episodes):
            raise IndexError(f"episode {episode} out of range for {len(self.episodes)} episodes")
        return load_log(self.root / self.episodes[int(episode)]["log"])


def reader_samples_per_s(reader: SampleReader, n: int = 2000, seed: int = 0) -> float:
    """Random-access read speed of a SampleReader (samples per second); a benchmark, not a test."""
    if len(reader) == 0:
        raise ValueError("empty dataset")
    idx = np.random.default_rng(seed).integers(0, len(reader), size=n)
    t0 = time.perf_counter()
    for i in idx:
        reader[int(i)]
    return n / (time.perf_counter() - t0)


# --------------------------------------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="output folder (manifest.json, shards/, logs/)")
    parser.add_argument("--split", required=True, choices=SPLITS, help="which seed range to draw episodes from")
    parser.add_argument("--episodes", type=int, default=None, help="number of episodes (default: all --seeds)")
    parser.add_argument("--seeds", default=None, help="seed range A:B inside the split (default: its start)")
    parser.add_argument("--scenarios", default="all", help="comma list of scenarios, round-robin (default all)")
    parser.add_argument("--preset", default="tiny", help="sensor sizes: tiny or paper (default tiny)")
    add_worker_arguments(parser, min(2, os.cpu_count() or 1))
    parser.add_argument("--duration", type=float, default=20.0, help="episode length in seconds (default 20)")
    parser.add_argument("--density", type=float, default=1.0, help="traffic density factor (default 1)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing dataset in --out")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    seeds = parse_seeds(args.seeds) if args.seeds else None
    episodes = plan_episodes(args.split, args.episodes, seeds, parse_scenarios(args.scenarios))
    manifest = write_dataset(
        args.out, args.split, episodes, preset_name=args.preset, workers=options_from_args(args),
        duration_s=args.duration, density=args.density, overwrite=args.overwrite, progress=not args.no_progress,
    )  # fmt: skip
    elapsed = manifest["_elapsed_s"]
    n = manifest["n_samples"]
    drops = ", ".join(f"{k} {v}" for k, v in manifest["dropped"].items()) or "none"
    print(
        f"wrote {n} samples from {len(manifest['episodes'])}/{len(episodes)} episodes to {args.out} "
        f"in {elapsed:.1f} s ({n / max(elapsed, 1e-9):.1f} samples/s, {manifest['_run']['worker']} worker, "
        f"{manifest['_run']['workers']} workers on {manifest['_run']['nodes']} node(s)); dropped: {drops}"
    )
    if n == 0:
        print("warning: no samples were written (every episode was dropped or too short)")
        return 1
    return 0
