"""The planner's per-frame path must not grow the Python heap (issue 26).

The 30-minute soak saw the planner's RSS climb 0.19 MiB/min; an hour-long soak cannot be a unit test, so this
runs the planner service's frame step (guidance in, frame in, plan out through a real zenoh session and the
node's stats) N times in process and bounds tracemalloc's growth per step after a warm-up. The cause found was
NodeStats keeping its sliding windows as deques of (time, value) tuples: ~110 bytes per sample until a window
held its 4096 samples, about 1.1 kB per frame over the planner's modules (measured here with the stand-ins),
which at 2 Hz kept growing for over half an hour. BOUND_B_PER_STEP is ~5x what the fixed code shows (30-50 B
per step, one-time allocations amortised) and ~1/5 of what the deques cost.
"""

from __future__ import annotations

import argparse
import gc
import time
import tracemalloc
from collections.abc import Callable

import numpy as np
import pytest

from fast_planner.service import PlannerService
from mimir.standins import make_guidance, make_planner, random_sensors, synthetic_frame
from runtime.node import Node
from runtime.stats import NodeStats, SampleRing
from runtime.transport import LocalNetwork
from slow_guidance.step import compute_guidance

BOUND_B_PER_STEP = 200
EPISODE_FRAMES = 30  # the step crosses episode boundaries too (cache and budget resets)


def planner_step(planner: object, guidance: object, unix_dir: str,
                 sensors: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[Callable[[int], None], Node]:
    """(step(n), node): step n hands the service frame n's guidance (every other frame) and then the frame,
    exactly as its subscriptions would; the plan goes out on the node's publisher."""
    node = Node("fast_planner", network=LocalNetwork(unix_dir=unix_dir), stats_period_s=0.5)
    service = PlannerService(node, planner, mode="realtime", guidance_budget_s=0.0)  # type: ignore[arg-type]
    gstats = NodeStats("slow_guidance")
    camera, lidar = sensors if sensors is not None else (None, None)

    def step(n: int) -> None:
        frame = synthetic_frame(n % EPISODE_FRAMES, 0.5, episode=n // EPISODE_FRAMES, camera=camera,
                                lidar_bev=lidar)
        frame.mono_ns = time.monotonic_ns()
        if n % 2 == 0:
            service.on_guidance(compute_guidance(guidance, frame, gstats))  # type: ignore[arg-type]
        service.on_frame(frame)

    return step, node


def growth_per_step(step: Callable[[int], None], warmup: int, n: int) -> tuple[float, str]:
    """tracemalloc's net growth per step over `n` steps after `warmup`, and the top growing lines."""
    for i in range(warmup):
        step(i)
    gc.collect()
    tracemalloc.start(1)
    try:
        before = tracemalloc.take_snapshot()
        for i in range(warmup, warmup + n):
            step(i)
        gc.collect()
        after = tracemalloc.take_snapshot()
    finally:
        tracemalloc.stop()
    diff = after.compare_to(before, "lineno")
    top = "\n".join(str(d) for d in diff[:5])
    return sum(d.size_diff for d in diff) / n, top


def test_planner_step_heap_is_flat(tmp_path) -> None:
    step, node = planner_step(make_planner(), make_guidance(), str(tmp_path))
    try:
        per_step, top = growth_per_step(step, warmup=300, n=1500)
    finally:
        node.close()
    assert per_step < BOUND_B_PER_STEP, f"{per_step:.0f} B/step:\n{top}"


@pytest.mark.slow
@pytest.mark.parametrize("runtime", ["eager", "onnx"])
def test_planner_step_heap_is_flat_shipped_networks(tmp_path, runtime: str) -> None:
    """The same with the shipped tiny checkpoints (slow: a real step under tracemalloc takes ~0.8 s)."""
    from fast_planner.service import SERVICE as PLANNER
    from slow_guidance.service import SERVICE as GUIDANCE

    def build(service: object) -> object:
        parser = argparse.ArgumentParser()
        service.add_arguments(parser)  # type: ignore[attr-defined]
        return service.build_model(parser.parse_args(["--runtime", runtime]))  # type: ignore[attr-defined]

    sensors = random_sensors("tiny", np.random.default_rng(0))
    step, node = planner_step(build(PLANNER), build(GUIDANCE), str(tmp_path), sensors)
    try:
        per_step, top = growth_per_step(step, warmup=60, n=150)
    finally:
        node.close()
    # fewer steps amortise the one-time allocations less: a looser bound, still 1/2 of the deques' cost
    assert per_step < 2.5 * BOUND_B_PER_STEP, f"{per_step:.0f} B/step:\n{top}"


def test_sample_ring_keeps_the_newest() -> None:
    ring = SampleRing(4)
    for i in range(6):
        ring.append(float(i), 10.0 * i)
    assert len(ring) == 4
    assert sorted(ring.values().tolist()) == [20.0, 30.0, 40.0, 50.0]
    assert ring.times_since(3.0).tolist() == [3.0, 4.0, 5.0]
    assert ring.count_since(4.5) == 1
    assert SampleRing(3).times_since(0.0).size == 0
