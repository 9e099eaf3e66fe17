"""`mimir bench`: one run that measures the runtime's costs side by side and prints/writes JSON.

Every JSON carries `machine` (CPU, cores, versions, threads) and `calibration` (1-thread matmul GFLOP/s, numpy's
(8192, 2) operations) from mimir/bench/machine.py, so a number can be told apart by the machine it ran on.
Sections: codec (encode/decode per message), goal_cache (extrapolation p50/p99 with an 8192-point vocabulary, the
vocabulary search alone, and the legacy (K, 2) search beside both),
networks (per-module latency and FPS of the guidance and planner networks, one thread each on CPU; keys
`slow_guidance` and `fast_planner`), transport (one-way guidance/sensor-frame latency over zenoh between two
processes, shared memory off and on), multirate (k=1 vs k=2 vs asynchronous guidance with the real services
as processes, plus the recorder check at 10 Hz) and, on request, scaling (cost against vocabulary size and
number of anchors; `--plot PNG`) and runtimes (eager vs ONNX Runtime vs torch.compile vs int8 dynamic
quantisation, interleaved, plans compared; mimir/bench/runtimes.py). Networks are the shipped checkpoints
of the preset when present, else
`--checkpoint-dir`, else untrained weights of the preset. Ratios are only compared within one run: this
machine is noisy, so the network section also reports thread CPU time, which other processes do not inflate.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from fast_planner.guidance_budget import parse_budget
from mimir.bench import multirate as mr
from mimir.bench.budget import bench_guidance_budget
from mimir.bench.goal_cache import bench_goal_cache
from mimir.bench.inference import bench_inference
from mimir.bench.machine import calibration_block, machine_block
from mimir.bench.multirate import bench_multirate
from mimir.bench.placement import bench_placement
from mimir.bench.recording import bench_crash_recovery, bench_write
from mimir.bench.runtimes import VARIANTS as RUNTIME_VARIANTS
from mimir.bench.runtimes import bench_runtimes
from mimir.bench.sensors import bench_sensors
from mimir.bench.transport import bench_transport
from mimir.standins import random_sensors, synthetic_frame
from modelio.checkpoint import checkpoint_dirs
from modelio.runtime_options import ONNX_DIR_ENV, RUNTIME_ENV, RUNTIMES, check_runtime
from schemas.codec import decode, encode
from schemas.messages import Episode, Guidance, Message, ModuleStats, Plan, Truth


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
    rng = np.random.default_rng(0)
    camera, lidar = random_sensors(preset, rng)
    return {
        "SensorFrame": synthetic_frame(1, camera=camera, lidar_bev=lidar),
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


def _pct(values: list[float]) -> dict[str, float]:
    a = np.asarray(values, dtype=np.float64)
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99))}


def resolve_checkpoint_dir(preset: str, checkpoint_dir: str | None) -> str | None:
    """--checkpoint-dir, else the shipped checkpoints of the preset when both exist, else None (untrained)."""
    if checkpoint_dir:
        for kind in ("guidance", "planner"):
            if not os.path.isfile(os.path.join(checkpoint_dir, f"{kind}.safetensors")):
                raise FileNotFoundError(f"{checkpoint_dir} has no {kind}.safetensors")
        return checkpoint_dir
    for shipped in (d / preset for d in checkpoint_dirs()):
        if (shipped / "guidance.safetensors").is_file() and (shipped / "planner.safetensors").is_file():
            return str(shipped)
    return None


def _time_model(fn: Callable[[], dict[str, Any]], n: int, warmup: int) -> dict[str, Any]:
    """Latency of one inference (wall and thread CPU time) and of its modules (the model's own timings)."""
    for _ in range(warmup):
        fn()
    wall, cpu, modules = [], [], {}
    for _ in range(n):
        t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
        out = fn()
        cpu.append((time.thread_time_ns() - c0) / 1e6)
        wall.append((time.perf_counter_ns() - t0) / 1e6)
        for k, v in out.get("timings", {}).items():
            modules.setdefault(k, []).append(v)
    total = _pct(wall)
    return {
        "fps": 1e3 / total["p50"],
        "ms_p50": total["p50"],
        "ms_p99": total["p99"],
        "cpu_ms_p50": float(np.median(cpu)),
        "fps_cpu": 1e3 / float(np.median(cpu)),
        "modules_ms": {k: _pct(v) for k, v in modules.items()},
        "n": n,
    }


def bench_networks(preset: str, device: str, checkpoint_dir: str | None, n: int, runtime: str = "eager",
                   onnx_dir: str | None = None) -> dict[str, Any]:
    """Guidance and planner inference on frames of the preset, one torch thread, one model at a time, on the
    services' runtime `runtime` (eager PyTorch, or ONNX Runtime as `--runtime onnx` runs them)."""
    import torch

    torch.set_num_threads(1)
    guidance = mr.guidance_net(preset, checkpoint_dir=checkpoint_dir, device=device)
    planner = mr.planner_net(preset, checkpoint_dir=checkpoint_dir, device=device)
    if check_runtime(runtime) == "onnx":
        if device != "cpu":
            raise ValueError("--runtime onnx runs on the CPU only; use --device cpu")
        from fast_planner.onnx_model import OnnxPlanner
        from slow_guidance.onnx_model import OnnxGuidance

        guidance, planner = OnnxGuidance(guidance, onnx_dir=onnx_dir), OnnxPlanner(planner, onnx_dir=onnx_dir)
    frames = [mr.FrameSource(preset).frame(i).to_sample() for i in range(4)]
    goal = guidance.infer(frames[0])
    it = iter(range(10**9))
    warm = max(3, n // 10)
    g = _time_model(lambda: guidance.infer(frames[next(it) % 4]), n, warm)
    p = _time_model(lambda: planner.infer(frames[next(it) % 4], goal["mu"], goal["b"]), n, warm)
    source = f"checkpoint {checkpoint_dir}" if checkpoint_dir else f"untrained {preset} (seeded)"
    return {"slow_guidance": {**g, "weights": source, "threads": 1, "runtime": runtime},
            "fast_planner": {**p, "weights": source, "threads": 1, "runtime": runtime}}


def bench_scaling(preset: str, n: int, vocab_sizes: tuple[int, ...] = (1024, 2048, 4096, 8192),
                  anchors: tuple[int, ...] = (10, 20, 40)) -> dict[str, Any]:
    """Guidance scorer and goal-cache DAC cost against vocabulary size; planner diffusion against anchors."""
    import torch


    torch.set_num_threads(1)
    frames = [mr.FrameSource(preset).frame(i).to_sample() for i in range(4)]
    vocab: dict[str, Any] = {}
    for k in vocab_sizes:
        net = mr.guidance_net(preset, vocab_size=k)
        t = _time_model(lambda net=net: net.infer(frames[0]), n, 3)
        gc = bench_goal_cache(vocab_size=k, n_queries=max(200, 4 * n))
        vocab[str(k)] = {"scorer_ms_p50": t["modules_ms"]["scorer"]["p50"], "guidance_ms_p50": t["ms_p50"],
                         "dac_us_p50": gc["dac_us_p50"], "dac_us_p99": gc["dac_us_p99"],
                         "dac_update_us_p50": gc["dac_update_guidance_us_p50"]}
    anch: dict[str, Any] = {}
    mu, b = np.array([30.0, 1.0]), np.array([1.0, 0.5])
    for a in anchors:
        net = mr.planner_net(preset, n_anchors=a)
        t = _time_model(lambda net=net: net.infer(frames[0], mu, b), n, 3)
        anch[str(a)] = {"diffusion_ms_p50": t["modules_ms"]["diffusion"]["p50"], "planner_ms_p50": t["ms_p50"]}
    return {"vocab_size": vocab, "anchors": anch}


def plot_scaling(scaling: dict[str, Any], path: str, title: str = "") -> None:
    """Two panels: scorer + goal-cache DAC against vocabulary size; diffusion against anchors."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 4))
    ks = [int(k) for k in scaling["vocab_size"]]
    v = scaling["vocab_size"]
    ax1.plot(ks, [v[str(k)]["scorer_ms_p50"] for k in ks], "o-", label="guidance scorer (ms)")
    ax1.plot(ks, [v[str(k)]["dac_us_p50"] / 1e3 for k in ks], "s-", label="goal cache DAC-KE query (ms)")
    ax1.plot(ks, [v[str(k)]["dac_update_us_p50"] / 1e3 for k in ks], "^--", label="goal cache update (ms)")
    ax1.set_xscale("log", base=2)
    ax1.set_yscale("log")
    ax1.set_xticks(ks, [str(k) for k in ks])
    ax1.set_xlabel("vocabulary size")
    ax1.set_ylabel("p50 latency (ms)")
    ax1.legend(fontsize=8)
    ax1.grid(alpha=0.3)
    a = scaling["anchors"]
    ns = [int(x) for x in a]
    ax2.plot(ns, [a[str(x)]["diffusion_ms_p50"] for x in ns], "o-", label="planner diffusion (ms)")
    ax2.plot(ns, [a[str(x)]["planner_ms_p50"] for x in ns], "s--", label="planner total (ms)")
    ax2.set_xticks(ns)
    ax2.set_xlabel("number of anchors")
    ax2.set_ylabel("p50 latency (ms)")
    ax2.set_ylim(bottom=0)
    ax2.legend(fontsize=8)
    ax2.grid(alpha=0.3)
    fig.suptitle(title or "cost against vocabulary size and anchors (one CPU thread)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", default=None, choices=("tiny", "paper"),
                        help="model/sensor preset (default: tiny on cpu, paper on cuda)")
    parser.add_argument("--device", default="cpu", choices=("cpu", "cuda"))
    parser.add_argument("--quick", action="store_true", help="fewer iterations (a smoke run)")
    parser.add_argument("--json", dest="json_path", default=None, help="write the results here")
    parser.add_argument("--only", default=None, help=f"comma list of sections: {','.join(ALL_SECTIONS)}")
    parser.add_argument("--checkpoint-dir", default=None,
                        help="guidance.safetensors + planner.safetensors (default: the shipped ones of the preset, "
                             "else untrained)")
    parser.add_argument("--standins", action="store_true",
                        help="multirate: the stand-in models of mimir/standins.py instead of the networks")
    parser.add_argument("--frames", type=int, default=None, help="multirate: measured frames per schedule")
    parser.add_argument("--recorder-seconds", type=float, default=None, help="recorder check duration (0: skip)")
    parser.add_argument("--plot", default=None, help="scaling: write the plot PNG here")
    parser.add_argument("--runtime", default="eager", help=f"networks and multirate: the services' inference runtime "
                        f"({' or '.join(RUNTIMES)}; eager is the reference)")
    parser.add_argument("--runtimes", default=",".join(RUNTIME_VARIANTS),
                        help="runtimes section: comma list of variants compared with eager")
    parser.add_argument("--onnx-dir", default=None, help="ONNX export directory (default: the cache)")
    parser.add_argument("--placement-variants", default="none,units",
                        help="placement: comma list of none, units, launcher, affinity, nice-10, affinity_nice-10, "
                        "affinity_rr")
    parser.add_argument("--multirate-placement", default="units", choices=("units", "none"),
                        help="multirate: start guidance and planner with the units' CPU placement (default) or none")
    parser.add_argument("--schedules", default=None,
                        help="multirate: comma list of k1,k2,k2_overlap,k1_overlap,async (default: all)")
    parser.add_argument("--budget-rates", default="2,10", help="guidance_budget: world rates (Hz), comma list")
    parser.add_argument("--budget-compare", default="0.02",
                        help="guidance_budget: fixed budgets (s) to run beside auto, comma list ('' for none)")
    parser.add_argument("--budget-seconds", type=float, default=None,
                        help="guidance_budget: measured seconds per rate (default 60, --quick 15)")
    parser.add_argument("--rounds", type=int, default=2, help="placement: interleaved rounds of all variants")
    parser.add_argument("--placement-loads", default="2",
                        help="placement: comma list of busy-loop counts to run every variant under (e.g. 2,0: "
                             "loaded and quiet in the same run; default 2)")



SECTIONS = ("codec", "goal_cache", "networks", "transport", "multirate")
ALL_SECTIONS = (*SECTIONS, "scaling", "sensors", "inference", "recording", "runtimes", "placement",
                "guidance_budget")  # all but SECTIONS: only with --only


def _progress(text: str) -> None:
    print(f"bench: {text} ...", file=sys.stderr, flush=True)


def run(args: argparse.Namespace) -> int:
    sections = SECTIONS if not args.only else tuple(s.strip() for s in args.only.split(",") if s.strip())
    unknown = set(sections) - set(ALL_SECTIONS)
    if unknown:
        raise ValueError(f"unknown bench sections {sorted(unknown)}; choose from {ALL_SECTIONS}")
    if args.device == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise ValueError("--device cuda: CUDA is not available on this machine")
    preset = args.preset or ("paper" if args.device == "cuda" else "tiny")
    quick = bool(args.quick)
    n = 300 if quick else 3000
    runtime = check_runtime(args.runtime)
    variants = tuple(v.strip() for v in args.runtimes.split(",") if v.strip())
    bad = set(variants) - set(RUNTIME_VARIANTS)
    if bad:
        raise ValueError(f"unknown --runtimes {sorted(bad)}; choose from {','.join(RUNTIME_VARIANTS)}")
    if args.onnx_dir is not None and not os.path.isdir(args.onnx_dir):
        raise FileNotFoundError(f"--onnx-dir {args.onnx_dir} is not a directory")
    result: dict[str, Any] = {"preset": preset, "device": args.device, "quick": quick, "runtime": runtime,
                              "load_avg_start": list(os.getloadavg())}
    _progress("machine and calibration")
    result["machine"] = machine_block()
    result["calibration"] = calibration_block(quick)
    needs_models = {"networks", "multirate", "runtimes"} & set(sections)
    ckpt = resolve_checkpoint_dir(preset, args.checkpoint_dir) if needs_models else None
    if "codec" in sections:
        _progress("codec")
        result["codec"] = bench_codec(preset, n)
    if "goal_cache" in sections:
        _progress("goal cache")

        result["goal_cache"] = bench_goal_cache(vocab_size=8192, n_queries=n)
    if "networks" in sections:
        _progress(f"networks ({preset}, {args.device}, {'checkpoint' if ckpt else 'untrained'})")
        result.update(bench_networks(preset, args.device, ckpt, 30 if quick else 300, runtime, args.onnx_dir))
    if "transport" in sections:
        _progress("transport (two processes over zenoh)")

        result["transport"] = bench_transport(preset, n=50 if quick else 1000)
    if "multirate" in sections:
        if runtime != "eager":  # the service processes read their default --runtime from the environment
            os.environ[RUNTIME_ENV] = runtime
            if args.onnx_dir:
                os.environ[ONNX_DIR_ENV] = args.onnx_dir
            if "networks" not in sections:  # export before the services start, not inside their start timeout
                bench_networks(preset, args.device, ckpt, 1, runtime, args.onnx_dir)

        frames = args.frames or (30 if quick else 200)
        rec_s = args.recorder_seconds if args.recorder_seconds is not None else (3.0 if quick else 10.0)
        result["multirate"] = bench_multirate(preset, frames, standins=args.standins, device=args.device,
                                              placement=args.multirate_placement,
                                              checkpoint_dir=ckpt, recorder_s=rec_s, progress=_progress)
    if "scaling" in sections:
        _progress("scaling (vocabulary size, anchors)")
        result["scaling"] = bench_scaling(preset, 10 if quick else 60)
        if args.plot:
            plot_scaling(result["scaling"], args.plot, f"{preset} preset, {args.device}, one thread")
    if "sensors" in sections:
        _progress("sensors (ms per frame, synthetic highway)")
        result["sensors"] = bench_sensors((preset,), 10 if quick else 50)
    if "inference" in sections:
        _progress("inference and training step of both networks (untrained, one thread)")
        result["inference"] = bench_inference(preset, iters=5 if quick else 30)
    if "runtimes" in sections:
        _progress(f"network runtimes ({','.join(variants)}; ONNX export and torch.compile take a minute)")
        result["runtimes"] = bench_runtimes(preset, ckpt, variants, rounds=20 if quick else 150,
                                            onnx_dir=args.onnx_dir)
    if "placement" in sections:
        placements = tuple(v.strip() for v in args.placement_variants.split(",") if v.strip())
        if args.rounds < 1:
            raise ValueError(f"--rounds must be >= 1, got {args.rounds}")
        try:
            loads = tuple(int(n) for n in args.placement_loads.split(",") if n.strip())
        except ValueError:
            raise ValueError(f"--placement-loads must be a comma list of counts, got {args.placement_loads!r}") \
                from None
        if not loads or min(loads) < 0:
            raise ValueError(f"--placement-loads must be counts >= 0, got {args.placement_loads!r}")
        result["placement"] = bench_placement(
            placements, rounds=args.rounds, loads=loads, n_transport=100 if quick else 500,
            e2e_seconds=4.0 if quick else 10.0,
            standins=args.standins, checkpoint_dir=resolve_checkpoint_dir(preset, args.checkpoint_dir),
            progress=_progress)
    if "guidance_budget" in sections:
        try:
            rates = tuple(float(r) for r in args.budget_rates.split(",") if r.strip())
        except ValueError:
            raise ValueError(f"--budget-rates must be a comma list of Hz, got {args.budget_rates!r}") from None
        if not rates or min(rates) <= 0:
            raise ValueError(f"--budget-rates must be positive rates in Hz, got {args.budget_rates!r}")
        seconds = args.budget_seconds if args.budget_seconds is not None else (15.0 if quick else 60.0)
        if seconds <= 0:
            raise ValueError(f"--budget-seconds must be > 0, got {seconds}")
        compare = tuple(b.strip() for b in args.budget_compare.split(",") if b.strip())
        for b in compare:
            parse_budget(b)  # one line on a bad value, before any process starts
        result["guidance_budget"] = bench_guidance_budget(rates, seconds, budgets=("auto", *compare),
                                                          progress=_progress)
    if "recording" in sections:
        _progress("recorder write cost and crash recovery")
        with tempfile.TemporaryDirectory(prefix="mimir-bench-recording-") as tmp:
            result["recording"] = {"write": bench_write(tmp, n_messages=200 if quick else 2000),
                                   "crash": bench_crash_recovery(tmp, n_messages=500 if quick else 3000)}
    result["load_avg_end"] = list(os.getloadavg())
    text = json.dumps(result, indent=2)
    print(text)
    if args.json_path:
        with open(args.json_path, "w") as f:
            f.write(text + "\n")
    return 0
