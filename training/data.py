"""Dataset loading for training: a directory of samples (schemas.world_types.sample_fields) -> stacked arrays.

Reads with world.dataset.SampleReader when that module is present; otherwise (and for tests) reads the
plain shard format written by `write_shards`: manifest.json + shard_*.npz holding stacked fields. Samples
are held in memory as numpy arrays (20k tiny samples ~ 1.2 GB) and batched by index, which is faster and
simpler to make deterministic than a DataLoader on 2 cores.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from schemas.presets import Preset
from schemas.world_types import MAX_AGENTS, sample_fields

MANIFEST = "manifest.json"
TRAIN_FIELDS = ("camera", "lidar_bev", "bev_semantic", "ego_status", "ego_history", "trajectory", "agents",
                "agents_mask", "episode")


@dataclass
class SampleSet:
    arrays: dict[str, np.ndarray]
    manifest_hash: str

    def __len__(self) -> int:
        return int(len(self.arrays["trajectory"]))

    def subset(self, index: np.ndarray) -> SampleSet:
        return SampleSet({k: v[index] for k, v in self.arrays.items()}, self.manifest_hash)

    def batch(self, index: np.ndarray, device: torch.device | str = "cpu") -> dict[str, torch.Tensor]:
        return {k: torch.from_numpy(np.ascontiguousarray(v[index])).to(device) for k, v in self.arrays.items()}


def manifest_hash(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16]


def _stack(samples: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.stack([s[k] for s in samples]) for k in TRAIN_FIELDS if k in samples[0]}


def load_samples(path: str | Path, preset: Preset, max_samples: int | None = None) -> SampleSet:
    """Load every sample under `path` (or a comma-separated list of dataset directories, concatenated with
    episode indices kept distinct), checking fields, dtypes and shapes against the preset."""
    if isinstance(path, str) and "," in path:
        sets = [_load_one(p, preset, None) for p in path.split(",") if p.strip()]
        arrays: dict[str, list[np.ndarray]] = {}
        offset = 0
        for part in sets:
            for k, v in part.arrays.items():
                if k == "episode":
                    v = v + offset
                arrays.setdefault(k, []).append(v)
            if "episode" in part.arrays and len(part.arrays["episode"]):
                offset += int(part.arrays["episode"].max()) + 1
        joined = {k: np.concatenate(v) for k, v in arrays.items()}
        if max_samples is not None:
            joined = {k: v[:max_samples] for k, v in joined.items()}
        digest = hashlib.sha256("".join(p.manifest_hash for p in sets).encode()).hexdigest()[:16]
        return SampleSet(joined, digest)
    return _load_one(path, preset, max_samples)


def _load_one(path: str | Path, preset: Preset, max_samples: int | None = None) -> SampleSet:
    root = Path(path)
    man = root / MANIFEST
    if not root.is_dir():
        raise FileNotFoundError(f"dataset directory not found: {root}")
    if not man.is_file():
        raise FileNotFoundError(f"{root} has no {MANIFEST}; generate one with `mimir world dataset`")
    shards = sorted(root.glob("shard_*.npz"))
    if shards:
        parts: dict[str, list[np.ndarray]] = {}
        for shard in shards:
            with np.load(shard) as z:
                for k in TRAIN_FIELDS:
                    if k in z:
                        parts.setdefault(k, []).append(z[k])
        arrays = {k: np.concatenate(v) for k, v in parts.items()}
    else:
        try:
            from world.dataset import SampleReader  # type: ignore[import-not-found]
        except ImportError:
            raise ValueError(f"{root} has no shard_*.npz files and world.dataset is not available") from None
        reader = SampleReader(root)
        samples = []
        for i, s in enumerate(reader):
            if max_samples is not None and i >= max_samples:
                break
            samples.append(s)
        if not samples:
            raise ValueError(f"{root} holds no samples")
        arrays = _stack(samples)
    if max_samples is not None:
        arrays = {k: v[:max_samples] for k, v in arrays.items()}
    _validate(arrays, preset)
    return SampleSet(arrays, manifest_hash(man))


def _validate(arrays: dict[str, np.ndarray], preset: Preset) -> None:
    spec = sample_fields(preset.sensors.camera_hw, preset.sensors.bev_hw)
    n = None
    for k in TRAIN_FIELDS:
        if k not in arrays:
            raise ValueError(f"dataset is missing field {k!r}")
        dtype, shape = spec[k]
        a = arrays[k]
        if tuple(a.shape[1:]) != tuple(shape):
            raise ValueError(f"field {k!r} has per-sample shape {tuple(a.shape[1:])}, preset {preset.name!r} "
                             f"expects {tuple(shape)}")
        if a.dtype != np.dtype(dtype):
            raise ValueError(f"field {k!r} has dtype {a.dtype}, expected {dtype}")
        if n is not None and len(a) != n:
            raise ValueError(f"field {k!r} has {len(a)} samples, others have {n}")
        n = len(a)
    if not np.isfinite(arrays["trajectory"]).all():
        raise ValueError("dataset trajectories contain non-finite values")


def footprints_on_map(area: Any, poses: np.ndarray, vocab: np.ndarray) -> np.ndarray:
    """(N, K) bool: the ego footprint (slow_guidance.loss.footprint_points: centre and 4 corners, with the
    vocabulary heading) placed at every vocabulary point, seen from each ego pose (N, 3: x, y, heading), lies
    inside `area` at all 5 points. `area` is a prepared shapely geometry: the true drivable area grown by the
    world's OFF_ROAD_TOLERANCE_M is the world's own off-road rule."""
    from shapely import contains_xy

    from schemas.geometry import relative_to_absolute
    from slow_guidance.loss import footprint_points

    vocab = np.asarray(vocab, np.float64)
    pts = footprint_points(torch.from_numpy(vocab)).numpy().reshape(-1, 2)
    local = np.concatenate([pts, np.zeros((len(pts), 1))], axis=1)
    poses = np.asarray(poses, np.float64).reshape(-1, 3)
    world = relative_to_absolute(poses[:, None, :], local[None])[..., :2].reshape(-1, 2)
    return contains_xy(area, world[:, 0], world[:, 1]).reshape(len(poses), len(vocab), 5).all(axis=-1)


def drivable_with_tolerance(drivable: Any) -> Any:
    """The drivable area grown by the world's off-road tolerance, prepared for many point tests."""
    from shapely import prepare

    from world.sim import OFF_ROAD_TOLERANCE_M  # type: ignore[import-not-found]

    area = drivable.buffer(OFF_ROAD_TOLERANCE_M)
    prepare(area)
    return area


def map_dac_targets(path: str | Path, vocab: np.ndarray, max_samples: int | None = None) -> np.ndarray:
    """The guidance's exact DAC targets: (N, K) bool, True where the ego footprint placed at vocabulary point k,
    seen from sample n's ego pose, passes the world's own off-road rule (`footprints_on_map`). Read from each
    episode's log (its map and the ego's 10 Hz states), in the sample order of `load_samples(path, ...,
    max_samples)`; only datasets written by `mimir world dataset` have logs."""
    try:
        from world.dataset import SampleReader  # type: ignore[import-not-found]
    except ImportError:
        raise ValueError("exact DAC targets need world.dataset (the episode logs)") from None
    k = int(np.asarray(vocab).shape[0])
    parts = []
    for one in (p for p in str(path).split(",") if p.strip()):
        root = Path(one)
        if any(root.glob("shard_*.npz")):
            raise ValueError(f"{root}: exact DAC targets need a dataset written by `mimir world dataset` (episode "
                             "logs); this one has plain shards")
        reader = SampleReader(root)
        episodes, steps = reader.column("episode"), reader.column("step")
        out = np.zeros((len(episodes), k), bool)
        for ep in np.unique(episodes):
            rows = np.nonzero(episodes == ep)[0]
            log = reader.log(int(ep))
            out[rows] = footprints_on_map(drivable_with_tolerance(log.geometry.drivable), log.ego[steps[rows], :3],
                                          vocab)
        parts.append(out)
    targets = np.concatenate(parts) if parts else np.zeros((0, k), bool)
    return targets[:max_samples] if max_samples is not None else targets


def split_by_episode(samples: SampleSet, val_fraction: float, seed: int = 0) -> tuple[SampleSet, SampleSet]:
    """Hold out whole episodes (no leakage between neighbouring frames); falls back to a sample split."""
    if not 0 < val_fraction < 1:
        raise ValueError(f"val_fraction must be in (0, 1), got {val_fraction}")
    ep = samples.arrays["episode"]
    uniq = np.unique(ep)
    rng = np.random.default_rng(seed)
    if len(uniq) >= 4:
        n_val = max(1, round(len(uniq) * val_fraction))
        val_eps = rng.permutation(uniq)[:n_val]
        is_val = np.isin(ep, val_eps)
    else:
        is_val = np.zeros(len(samples), dtype=bool)
        is_val[rng.permutation(len(samples))[: max(1, round(len(samples) * val_fraction))]] = True
    return samples.subset(np.nonzero(~is_val)[0]), samples.subset(np.nonzero(is_val)[0])


def write_shards(root: str | Path, arrays: dict[str, np.ndarray], shard_size: int = 4096,
                 meta: dict | None = None) -> Path:
    """Write stacked sample arrays in the plain shard format (used by tests and `write_fake_dataset`)."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    n = len(arrays["trajectory"])
    names = []
    for i, start in enumerate(range(0, n, shard_size)):
        name = f"shard_{i:04d}.npz"
        np.savez(root / name, **{k: v[start:start + shard_size] for k, v in arrays.items()})
        names.append(name)
    (root / MANIFEST).write_text(json.dumps({"format": "mimir-shards/1", "samples": n, "shards": names,
                                             **(meta or {})}, indent=1))
    return root


def make_fake_arrays(n: int, preset: Preset, seed: int = 0) -> dict[str, np.ndarray]:
    """Synthetic but learnable samples: straight roads whose drivable band and the trajectory follow the
    ego speed and lateral drift, so losses can fall in a few steps. For tests and smoke runs only."""
    rng = np.random.default_rng(seed)
    s = preset.sensors
    (h, w), (bh, bw) = s.camera_hw, s.bev_hw
    speed = rng.uniform(5, 28, n)
    drift = rng.uniform(-1.5, 1.5, n)
    t = np.arange(1, 9) * 0.5
    traj = np.zeros((n, 8, 3), np.float32)
    traj[:, :, 0] = speed[:, None] * t
    traj[:, :, 1] = drift[:, None] * t**2
    traj[:, :, 2] = np.arctan2(2 * drift[:, None] * t, speed[:, None])
    xs = s.bev_x_range[1] - (np.arange(bh) + 0.5) * s.bev_resolution_m[0]
    ys = s.bev_y_range[1] - (np.arange(bw) + 0.5) * s.bev_resolution_m[1]
    centre = drift[:, None] * (np.clip(xs, 0, None)[None] / np.maximum(speed[:, None], 1)) ** 2
    sem = (np.abs(ys[None, None] - centre[:, :, None]) < 7.0).astype(np.uint8)
    lidar = np.where(sem == 0, rng.integers(0, 3, (n, bh, bw)), 0).astype(np.uint8)[:, None]
    cam = np.zeros((n, h, w, 3), np.uint8)
    cam[..., 0] = (speed[:, None, None] * 8).astype(np.uint8)
    cam[..., 1] = ((drift[:, None, None] + 1.5) * 80).astype(np.uint8)
    status = np.zeros((n, 8), np.float32)
    status[np.arange(n), rng.integers(0, 4, n)] = 1
    status[:, 4] = speed
    agents = np.zeros((n, MAX_AGENTS, 5), np.float32)
    mask = np.zeros((n, MAX_AGENTS), bool)
    n_ag = rng.integers(0, 4, n)
    for i in range(n):
        for j in range(n_ag[i]):
            agents[i, j] = (rng.uniform(5, 80), rng.uniform(-6, 6), 0, 5, 2)
            mask[i, j] = True
    hist = np.zeros((n, 4, 3), np.float32)
    hist[:, :, 0] = -speed[:, None] * np.array([1.5, 1.0, 0.5, 0.0])
    return {"camera": cam, "lidar_bev": lidar, "bev_semantic": sem, "ego_status": status, "ego_history": hist,
            "trajectory": traj, "agents": agents, "agents_mask": mask,
            "episode": (np.arange(n) // 10).astype(np.int32), "step": (np.arange(n) % 10).astype(np.int32)}


def write_fake_dataset(root: str | Path, n: int, preset: Preset, seed: int = 0) -> Path:
    return write_shards(root, make_fake_arrays(n, preset, seed), meta={"fake": True, "preset": preset.name})
