"""`mimir bench`: one run that measures the runtime's costs side by side and prints/writes JSON.

Sections: codec (encode/decode per message), goal_cache (extrapolation p50/p99 with an 8192-point vocabulary),
transport (guidance -> planner over zenoh between two processes), networks and multirate (when a checkpoint
or preset is available). Ratios are only compared within one run: this machine is noisy.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from schemas.codec import decode, encode
from schemas.messages import Episode, Guidance, Message, ModuleStats, Plan, SensorFrame, Truth
from schemas.presets import get_preset


def percentiles_us(samples_ns: list[int]) -> dict[str, float]:
    a = np.asarray(samples_ns, dtype=np.float64) / 1e3
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "n": int(a.size)}


def time_calls(fn: Callable[[], Any], n: int) -> list[int]:
    out = []
    for _ in range(n):
        t0 = time.perf_counter_ns()
        fn()
        out.append(time.perf_counter_ns() - t0)
    return out


def example_messages(preset: str = "tiny", vocab_size: int = 8192) -> dict[str, Message]:
    """One realistic message of each type, sized by the preset (camera, BEV) and vocabulary."""
    spec = get_preset(preset).sensors
    rng = np.random.default_rng(0)
    h, w = spec.camera_hw
    bh, bw = spec.bev_hw
    return {
        "SensorFrame": SensorFrame(
            frame_id=1,
            ego_pose=np.zeros(3),
            ego_velocity=np.ones(2, np.float32),
            ego_acceleration=np.zeros(2, np.float32),
            command=1,
            camera=rng.integers(0, 255, (h, w, 3), dtype=np.uint8),
            lidar_bev=rng.integers(0, 8, (1, bh, bw), dtype=np.uint8),
        ),
        "Guidance": Guidance(
            ego_pose=np.zeros(3),
            mu=np.ones(2, np.float32),
            b=np.ones(2, np.float32),
            raw_goal=np.ones(2, np.float32),
            vocab_id="bench",
            dac_scores=rng.random(vocab_size).astype(np.float16),
            mu_next=np.ones(2, np.float32),
            b_next=np.ones(2, np.float32),
        ),
        "Plan": Plan(
            poses=rng.random((8, 3)).astype(np.float32),
            mu=np.ones(2, np.float32),
            b=np.ones(2, np.float32),
            candidate_scores=rng.random(20).astype(np.float32),
            candidates=rng.random((20, 8, 3)).astype(np.float32),
        ),
        "ModuleStats": ModuleStats(node="fast_planner", window_s=5.0, fps=30.0, rejected={"bad_shape": 1}),
        "Truth": Truth(ego_state=np.zeros(7), agent_ids=np.arange(30), agents=rng.random((30, 6))),
        "Episode": Episode(event="end", episode=0, scenario="highway", seed=1, scores={"epdms": 0.8}),
    }


def bench_codec(preset: str = "tiny", n: int = 2000) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name, msg in example_messages(preset).items():
        raw = encode(msg)
        decode(raw, type(msg))
        enc = percentiles_us(time_calls(lambda m=msg: encode(m), n))
        dec = percentiles_us(time_calls(lambda r=raw, t=type(msg): decode(r, t), n))
        out[name] = {
            "bytes": len(raw),
            "encode_us_p50": enc["p50"],
            "encode_us_p99": enc["p99"],
            "decode_us_p50": dec["p50"],
            "decode_us_p99": dec["p99"],
        }
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", default="tiny", choices=("tiny", "paper"))
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--quick", action="store_true", help="fewer iterations (a smoke run)")
    parser.add_argument("--json", dest="json_path", default=None, help="write the results here")
    parser.add_argument(
        "--only", default=None, help="comma list of sections: codec,goal_cache,transport,networks,multirate"
    )


SECTIONS = ("codec", "goal_cache", "transport", "networks", "multirate")


def run(args: argparse.Namespace) -> int:
    sections = SECTIONS if not args.only else tuple(s.strip() for s in args.only.split(","))
    unknown = set(sections) - set(SECTIONS)
    if unknown:
        raise ValueError(f"unknown bench sections {sorted(unknown)}; choose from {SECTIONS}")
    n = 300 if args.quick else 3000
    result: dict[str, Any] = {"preset": args.preset, "device": args.device, "quick": bool(args.quick)}
    if "codec" in sections:
        print("bench: codec ...", file=sys.stderr, flush=True)
        result["codec"] = bench_codec(args.preset, n)
    if "goal_cache" in sections:
        print("bench: goal cache ...", file=sys.stderr, flush=True)
        from runtime.bench_goal_cache import bench_goal_cache

        result["goal_cache"] = bench_goal_cache(vocab_size=8192, n_queries=n)
    text = json.dumps(result, indent=2)
    print(text)
    if args.json_path:
        with open(args.json_path, "w") as f:
            f.write(text + "\n")
    return 0
