"""CPU placement under a bounded background load (`mimir bench --only placement`, issue 14 part 3).

For each variant, interleaved over `rounds` so a change of the machine's other load hits all of them alike:

1. start `load_procs` busy-loop processes at nice 0, unpinned (the "other jobs" on the two cores), for the
   duration of the variant only, stopped by PID afterwards;
2. guidance transport: the bench process publishes Guidance (16.8 kB, 8192 DAC scores) over unix sockets with
   shared memory (how the stack runs) to a subscriber child; the publisher takes the guidance unit's placement,
   the subscriber the planner unit's (through `python -m runtime.placement`, as the supervisor starts units);
3. end to end: the guidance and planner services (realtime, k = 2, `--guidance-budget auto`) with the same
   placements, the bench plays the world at `rate_hz`, and each Plan's `e2e_latency_ms` (frame creation to
   plan) is collected, with the fresh fraction of the scheduled frames.

Variants: `none` (no placement: what the stack did before), `units` (what deploy/systemd declares, as far as
this user may apply it: without CAP_SYS_NICE only the pinning), `launcher` (what `mimir launch` applies of the
units for this user: everything as root, nothing without a permitted real-time policy), and any of
PLACEMENT_VARIANTS given by name (to compare a stronger or weaker placement in the same run). `loads` runs every
variant under each number of busy loops (e.g. 2 and 0: loaded and quiet in the same run). Each stack run
reports the plans per frame, the guidance modes and the oldest guidance an extended plan used.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import threading
import time
from collections import Counter
from pathlib import Path
from typing import Any

from mimir.bench import multirate as mr
from mimir.bench.budget import latency_summary
from mimir.bench.placement_variants import placed_self, unit_placements, variant_placements, wrapper
from mimir.bench.transport import _one_config, transport_messages
from runtime.node import Node
from runtime.placement import Placement, realtime_permitted, without_unpermitted_realtime
from runtime.supervisor import start_process, stop_process_groups
from runtime.transport import LocalNetwork, free_base_port
from schemas.messages import Plan

BUSY_LOOP = "while True:\n    pass\n"


@contextlib.contextmanager
def background_load(n: int, log_dir: Path) -> Any:
    """`n` busy-loop processes at nice 0, unpinned, for the duration of the block; stopped by PID."""
    procs = [start_process(["-c", BUSY_LOOP], log_dir / f"load{i}.log") for i in range(n)]
    try:
        time.sleep(0.3)  # the loops are spinning before anything is measured
        yield [p.pid for p in procs]
    finally:
        stop_process_groups(procs, timeout_s=2.0)


def transport_under(places: dict[str, Placement], n: int, gap_s: float = 0.002) -> dict[str, Any]:
    """Guidance transport (unix sockets, shared memory) with the publisher and subscriber placed."""
    msgs = transport_messages("tiny")
    with placed_self(places["guidance"]) as warnings:
        stats = _one_config(msgs, ["guidance"], True, n, 20, gap_s, 120.0, "unix", wrapper(places["planner"]))
    return {**stats["guidance"], "warnings": warnings}


def e2e_under(
    places: dict[str, Placement],
    seconds: float,
    rate_hz: float,
    *,
    standins: bool,
    checkpoint_dir: str | None,
    log_dir: Path,
    start_timeout_s: float = 120.0,
) -> dict[str, Any]:
    """Realtime guidance + planner (k = 2, auto budget) placed; the bench publishes frames at `rate_hz`."""
    base = free_base_port()
    env = {mr.PRESET_ENV: "tiny", mr.DEVICE_ENV: "cpu"}
    if checkpoint_dir:
        env[mr.CKPT_ENV] = checkpoint_dir
    source = mr.FrameSource("tiny")
    plans: dict[int, tuple[float, str, float]] = {}
    lock = threading.Lock()

    def on_plan(msg: Plan) -> None:
        with lock:
            plans[msg.frame_id] = (float(msg.e2e_latency_ms), msg.guidance_mode, float(msg.guidance_age_s))

    with mr.Stack(base, log_dir, env) as stack:
        stack.start(
            "slow_guidance",
            "--mode",
            "realtime",
            "--every-k",
            "2",
            *mr._model_args("guidance", standins),
            wrapper=wrapper(places["guidance"]),
        )
        stack.start(
            "fast_planner",
            "--mode",
            "realtime",
            "--every-k",
            "2",
            "--guidance-budget",
            "auto",
            *mr._model_args("planner", standins),
            wrapper=wrapper(places["planner"]),
        )
        node = Node("world", network=LocalNetwork(base_port=base), stats_period_s=0)
        try:
            node.subscribe("plan", on_plan, depth=256)
            mr._wait_peers(node, {"slow_guidance", "fast_planner"}, stack, start_timeout_s)
            pub = node.publisher("sensors/frame")
            warmup = int(rate_hz * 2)
            total = warmup + int(seconds * rate_hz)
            with placed_self(places.get("world", Placement())):  # the bench plays the world unit
                t0 = time.monotonic()
                for n in range(total):
                    pub.put(source.frame(n))
                    time.sleep(max(0.0, t0 + (n + 1) / rate_hz - time.monotonic()))
            time.sleep(0.5)
            stack.check()
        finally:
            node.close()
    with lock:
        measured = {f: v for f, v in plans.items() if f >= warmup}
    scheduled = [v for f, v in measured.items() if f % 2 == 0]
    fresh = sum(1 for _, mode, _age in scheduled if mode == "fresh")
    extended = [age for _, mode, age in measured.values() if mode not in ("fresh", "none")]
    return {
        "rate_hz": rate_hz,
        "frames": total - warmup,
        "plans": len(measured),
        "e2e_ms": latency_summary([e for e, _m, _a in measured.values()]),
        "fresh_fraction_scheduled": fresh / len(scheduled) if scheduled else None,
        "modes": dict(Counter(mode for _, mode, _age in measured.values())),
        "extended_age_s_max": max(extended, default=None),
        "period_ms": 1e3 / rate_hz,
    }


def bench_placement(
    variants: tuple[str, ...] = ("none", "units"),
    rounds: int = 2,
    load_procs: int = 2,
    n_transport: int = 500,
    e2e_seconds: float = 10.0,
    rate_hz: float = 10.0,
    *,
    loads: tuple[int, ...] | None = None,
    standins: bool = False,
    checkpoint_dir: str | None = None,
    progress: Any = None,
) -> dict[str, Any]:
    """Every variant under each background load (`loads`, default just `load_procs`), interleaved over `rounds`;
    see the module docstring."""
    loads = loads if loads is not None else (load_procs,)
    placements = {v: variant_placements(v) for v in variants}
    result: dict[str, Any] = {
        "load": f"{'/'.join(map(str, loads))} busy-loop processes at nice 0, unpinned, during each measurement",
        "loads": list(loads),
        "uid": os.getuid(),
        "realtime_permitted": realtime_permitted(10),
        "launcher_warning": without_unpermitted_realtime(unit_placements())[1],
        "rounds": rounds,
        "cpus": sorted(os.sched_getaffinity(0)),
        "load_avg_start": list(os.getloadavg()),
        "models": "standins" if standins else (f"checkpoint {checkpoint_dir}" if checkpoint_dir else "untrained tiny"),
        "placements": {v: {role: p.describe() for role, p in placements[v].items()} for v in variants},
        "runs": [],
    }
    with tempfile.TemporaryDirectory(prefix="mimir-bench-placement-") as tmp:
        for r in range(rounds):
            for v, n_load in ((v, n) for n in loads for v in variants):
                if progress:
                    progress(f"placement round {r + 1}/{rounds}: {v}, {n_load} busy loops")
                log_dir = Path(tmp) / f"{v}-{n_load}-{r}"
                log_dir.mkdir()
                with background_load(n_load, log_dir):
                    t = transport_under(placements[v], n_transport)
                    e = e2e_under(
                        placements[v],
                        e2e_seconds,
                        rate_hz,
                        standins=standins,
                        checkpoint_dir=checkpoint_dir,
                        log_dir=log_dir,
                    )
                result["runs"].append(
                    {
                        "variant": v,
                        "load_procs": n_load,
                        "round": r,
                        "transport_guidance_us": t,
                        "stack": e,
                        "load_avg": list(os.getloadavg()),
                    }
                )
    for v, n_load in ((v, n) for n in loads for v in variants):
        runs = [x for x in result["runs"] if x["variant"] == v and x["load_procs"] == n_load]
        summary = {
            "transport_guidance_us_p99": [x["transport_guidance_us"].get("us_p99") for x in runs],
            "transport_guidance_us_p50": [x["transport_guidance_us"].get("us_p50") for x in runs],
            "e2e_ms_p99": [x["stack"]["e2e_ms"].get("p99") for x in runs],
            "fresh_fraction_scheduled": [x["stack"]["fresh_fraction_scheduled"] for x in runs],
            "plans_per_frame": [x["stack"]["plans"] / max(1, x["stack"]["frames"]) for x in runs],
            "extended_age_s_max": [x["stack"]["extended_age_s_max"] for x in runs],
        }
        # one load keeps the old layout (result[variant]); several key each variant's summary by its load
        result[v if len(loads) == 1 else f"{v}@load{n_load}"] = summary
    result["load_avg_end"] = list(os.getloadavg())
    return result
