"""Goal-cache latency benchmark (called by `mimir bench`): how long the planner waits for a stale goal.

Each trial does what the planner does around an odd frame: `update_guidance` with the guidance of even
frame k (new random goal, ego pose, DAC scores), `update_plan` with the plan of frame k, then the timed
`query` of frame k + 1. DAC scores are spatially structured like real ones (a drivable corridor of a few
lanes around a curving road, plus noise), so some linear points land off-road and the masked search runs.
Timings use time.perf_counter_ns; the query alone gives the `*_us_*` keys, update_guidance is reported
separately (it runs once per guidance, not once per frame).
"""

from __future__ import annotations

import json
import math
import time

import numpy as np

from runtime.goal_cache import GoalCache, GuidanceSample


def _percentiles_us(samples_ns: list[int]) -> tuple[float, float]:
    arr = np.asarray(samples_ns, dtype=np.float64) / 1e3
    return float(np.percentile(arr, 50)), float(np.percentile(arr, 99))


def _random_vocabulary(rng: np.random.Generator, size: int) -> np.ndarray:
    """Goal points like 4 s endpoints: mostly ahead (0-110 m), spread laterally (+-30 m)."""
    x = rng.uniform(0.0, 110.0, size)
    y = rng.normal(0.0, 10.0, size).clip(-30.0, 30.0)
    return np.stack([x, y], axis=1)


def _dac_scores(rng: np.random.Generator, vocab: np.ndarray) -> np.ndarray:
    """DAC probabilities: high inside a curved corridor of random width and curvature, noisy elsewhere."""
    curvature = rng.uniform(-0.004, 0.004)
    half_width = rng.uniform(4.0, 12.0)
    offset = vocab[:, 1] - curvature * vocab[:, 0] ** 2
    inside = np.abs(offset) < half_width
    noise = rng.uniform(0.0, 0.3, vocab.shape[0])
    return np.where(inside, 1.0 - noise, noise).astype(np.float16)


def bench_goal_cache(vocab_size: int = 8192, n_queries: int = 2000, seed: int = 0) -> dict:
    """p50/p99 microseconds of `query` on a stale (odd) frame for the linear and DAC extensions."""
    if vocab_size < 1 or n_queries < 1:
        raise ValueError(f"vocab_size and n_queries must be >= 1; got {vocab_size}, {n_queries}")
    rng = np.random.default_rng(seed)
    vocab = _random_vocabulary(rng, vocab_size)
    result: dict[str, float | int] = {"vocab_size": vocab_size, "n_queries": n_queries}
    frame_dt_s = 0.5
    for extension in ("linear", "dac"):
        cache = GoalCache(vocab, "bench", extension=extension)
        query_ns: list[int] = []
        update_ns: list[int] = []
        snapped = 0
        pose = np.zeros(3)
        for trial in range(n_queries):
            k = 2 * trial
            speed = rng.uniform(5.0, 35.0)
            pose = pose + np.array(
                [speed * frame_dt_s * math.cos(pose[2]), speed * frame_dt_s * math.sin(pose[2]), rng.normal(0.0, 0.05)]
            )
            guidance = GuidanceSample(
                frame_id=k,
                stamp_s=k * frame_dt_s,
                ego_pose=pose.copy(),
                mu=np.array([speed * 4.0 + rng.normal(0, 3.0), rng.normal(0.0, 6.0)]),
                b=rng.uniform(0.2, 3.0, 2),
                vocab_id="bench",
                dac_scores=_dac_scores(rng, vocab),
            )
            t0 = time.perf_counter_ns()
            status = cache.update_guidance(guidance)
            update_ns.append(time.perf_counter_ns() - t0)
            if status != "accepted":
                raise RuntimeError(f"bench guidance rejected: {status}")
            t_plan = np.arange(1, 9) * frame_dt_s
            accel = rng.normal(0.0, 1.0)
            plan = np.stack([speed * t_plan + 0.5 * accel * t_plan**2, rng.normal(0, 0.3) * t_plan, np.zeros(8)], 1)
            cache.update_plan(plan, pose)
            next_pose = pose + np.array(
                [speed * frame_dt_s * math.cos(pose[2]), speed * frame_dt_s * math.sin(pose[2]), 0.0]
            )
            t0 = time.perf_counter_ns()
            answer = cache.query(k + 1, (k + 1) * frame_dt_s, next_pose)
            query_ns.append(time.perf_counter_ns() - t0)
            if answer.mode != extension:
                raise RuntimeError(f"bench query served {answer.mode!r}, expected {extension!r}")
            snapped += answer.vocab_index >= 0
        p50, p99 = _percentiles_us(query_ns)
        u50, u99 = _percentiles_us(update_ns)
        result[f"{extension}_us_p50"] = p50
        result[f"{extension}_us_p99"] = p99
        result[f"{extension}_update_guidance_us_p50"] = u50
        result[f"{extension}_update_guidance_us_p99"] = u99
        if extension == "dac":
            result["dac_snapped_fraction"] = snapped / n_queries
    return result


if __name__ == "__main__":
    print(json.dumps(bench_goal_cache(), indent=2))
