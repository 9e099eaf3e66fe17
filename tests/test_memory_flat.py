"""The planner's per-frame path must not grow the Python heap (issue 26).

The 30-minute soak saw the planner's RSS climb 0.19 MiB/min; an hour-long soak cannot be a unit test, so this
runs the planner service's frame step (guidance in, frame in, plan out through a real zenoh session and the
node's stats) N times in process and bounds tracemalloc's growth per step after a warm-up. The cause found was
NodeStats keeping its sliding windows as deques of (time, value) tuples: ~110 bytes per sample until a window
held its 4096 samples, about 1.1 kB per frame over the planner's modules (measured here with the stand-ins),
which at 2 Hz kept growing for over half an hour. BOUND_B_PER_STEP is ~1/5 of what the deques cost and well
above what the fixed code shows.
"""

from __future__ import annotations

import argparse
import gc
import json
import subprocess
import sys
import threading
import time
import tracemalloc
from collections.abc import Callable
from pathlib import Path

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
    """tracemalloc's net growth per step over the second of two runs of `n` steps after `warmup`, and the top
    growing lines. The first traced run lets what is bounded but traced late settle (free lists, the last
    messages in flight), so what the second one adds grows with the number of steps."""
    for i in range(warmup):
        step(i)
    tracemalloc.start(1)
    try:
        for i in range(warmup, warmup + n):
            step(i)
        gc.collect()
        before = tracemalloc.take_snapshot()
        for i in range(warmup + n, warmup + 2 * n):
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
        per_step, top = growth_per_step(step, warmup=300, n=750)
    finally:
        node.close()
    assert per_step < BOUND_B_PER_STEP, f"{per_step:.0f} B/step:\n{top}"


@pytest.mark.slow
@pytest.mark.parametrize("runtime", ["eager", "onnx"])
def test_planner_step_heap_is_flat_shipped_networks(tmp_path, runtime: str) -> None:
    """The same with the shipped tiny checkpoints (slow: an eager step under tracemalloc takes ~0.8 s; with 80
    steps per window the bounded part alone came to 420-450 B/step; with 250, eager 67 and onnx 94 B/step)."""
    from fast_planner.service import SERVICE as PLANNER
    from slow_guidance.service import SERVICE as GUIDANCE

    def build(service: object) -> object:
        parser = argparse.ArgumentParser()
        service.add_arguments(parser)  # type: ignore[attr-defined]
        return service.build_model(parser.parse_args(["--runtime", runtime]))  # type: ignore[attr-defined]

    sensors = random_sensors("tiny", np.random.default_rng(0))
    step, node = planner_step(build(PLANNER), build(GUIDANCE), str(tmp_path), sensors)
    try:
        per_step, top = growth_per_step(step, warmup=60, n=250)  # fewer steps amortise the bounded part too little
    finally:
        node.close()
    assert per_step < BOUND_B_PER_STEP, f"{per_step:.0f} B/step:\n{top}"


def test_sample_ring_keeps_the_newest() -> None:
    ring = SampleRing(4)
    for i in range(6):
        ring.append(float(i), 10.0 * i)
    assert len(ring) == 4
    assert sorted(ring.values().tolist()) == [20.0, 30.0, 40.0, 50.0]
    assert ring.times_since(3.0).tolist() == [3.0, 4.0, 5.0]
    assert ring.count_since(4.5) == 1
    assert SampleRing(3).times_since(0.0).size == 0


_RING_FILL_SCRIPT = """
from runtime.stats import NodeStats

def rss_kb():
    with open('/proc/self/status') as f:
        return next(int(line.split()[1]) for line in f if line.startswith('VmRSS'))

stats = NodeStats('fast_planner')
modules = [f'module{i}' for i in range(40)]
for frame in range(4200):
    stats.record_many({m: 1.0 for m in modules})
    stats.frame_processed()
    if frame == 300:
        start = rss_kb()
print(rss_kb() - start)
"""


def test_stats_rings_take_their_memory_at_creation() -> None:
    """A node's statistics rings must not fault their pages in as they fill: at 2 Hz a ring of 4096 samples
    fills for 34 minutes, and `np.empty` rings did so page by page (41 rings of 64 kB: ~1.7 MB from frame
    300 to 4200 here; the planner's and the guidance's early rise in the hour-long soak). Measured in a
    fresh interpreter, whose RSS nothing else moves."""
    out = subprocess.run([sys.executable, "-c", _RING_FILL_SCRIPT], capture_output=True, text=True, timeout=60,
                         cwd=Path(__file__).resolve().parents[1], check=True)
    grown_kb = int(out.stdout.strip().splitlines()[-1])
    assert grown_kb < 256, f"RSS grew {grown_kb} kB while the rings filled"


def _recorder_growth(tmp_path, split_seconds: float | None) -> float:
    """tracemalloc growth (bytes per chunk) of an McapRecorder over its second 6,000 messages (4 kB chunks,
    log time 20 ms apart)."""
    from runtime.recording import McapRecorder

    rec = McapRecorder(tmp_path / f"s{split_seconds}.mcap", {}, chunk_size=4096, split_seconds=split_seconds,
                       wal=False)
    topics = [f"mimir/default/t{i}" for i in range(12)]
    for t in topics:
        rec.channel(t, "mimir.X", {"type": "object"})
    payload = bytes(900)
    t_ns = [0]

    def write(n: int) -> None:
        for i in range(n):
            t_ns[0] += 20_000_000
            rec.write(topics[i % len(topics)], payload, t_ns[0], t_ns[0])

    try:
        write(6000)  # a split recorder has rolled over several files by now
        gc.collect()
        tracemalloc.start(1)
        try:
            before, chunks = tracemalloc.take_snapshot(), rec.chunks_flushed
            write(6000)
            gc.collect()
            after = tracemalloc.take_snapshot()
        finally:
            tracemalloc.stop()
        grown = sum(d.size_diff for d in after.compare_to(before, "lineno"))
        return grown / max(1, rec.chunks_flushed - chunks)
    finally:
        rec.close()


def test_split_recording_bounds_the_writer_index(tmp_path) -> None:
    """An MCAP writer keeps every chunk's index until its file is finished (~1.4 kB a chunk here): one file for a
    shift grows without end, a file per --split-s (the recorder unit's 300 s) does not."""
    whole = _recorder_growth(tmp_path, None)
    split = _recorder_growth(tmp_path, 20.0)  # 1,000 messages a file
    assert whole > 500, whole  # the cost the split removes is there (else this test proves nothing)
    assert split < 0.3 * whole, (split, whole)  # what is left: the open file's own index


class _WorldNode:
    """What WorldService needs of a Node, without zenoh: publishers that drop, no plans coming in."""

    def __init__(self) -> None:
        self.stats = NodeStats("world")
        self.shutdown = threading.Event()

    def publisher(self, topic: str) -> object:
        return type("Pub", (), {"put": lambda self, msg: None})()

    def subscribe(self, topic: str, handler: Callable[[object], None], **kw: object) -> None:
        pass


def test_world_episode_leaves_no_cyclic_garbage() -> None:
    """A finished episode's highway-env world is a web of reference cycles that CPython's collector reached only
    in its rare full collections (none in 80 episodes of an in-process world at 20 Hz: the world's malloc in use
    grew ~65 kB an episode, RSS 35 kB an episode in the hour-long soak); the world service now collects each
    episode's garbage when it ends, so nothing is left for the collector after run_episode."""
    from schemas.presets import get_preset
    from world.service import WorldService

    service = WorldService(_WorldNode(), get_preset("tiny").sensors, "lockstep", plan_timeout_s=0.0)
    gc.collect()
    gc.disable()  # only what run_episode itself frees counts
    try:
        result = service.run_episode(0, "highway", 900000, 2.0, 1.0, score=False)
        left = gc.collect()
    finally:
        gc.enable()
    assert result.frames == 4
    assert left < 50, f"{left} unreachable objects left by one episode (one highway-env world is ~400)"


def test_recorder_python_heap_is_flat_with_the_foxglove_channels(tmp_path) -> None:
    """The recorder's own path (envelope, MCAP, the Foxglove channels: scene, JPEG camera, PNG LiDAR, stats)
    keeps no Python memory per message: tracemalloc growth over its third 600 frames (each a frame, a truth,
    a plan, and a stats message every 10th) is under 60 B per frame; measured 16-22, the last 64 truths the scene
    joins with (bounded) turning over. One kept object per frame would fail it; the hour-long soak's recorder rise,
    at 2 Hz, would be about 200 B per frame if it grew with the messages (docs/reliability.md, "Hour-long soak")."""
    from runtime.recorder import Recorder
    from schemas.codec import encode
    from schemas.messages import LatencyStats, ModuleStats, Plan, Truth

    node = Node("recorder", network=LocalNetwork(unix_dir=str(tmp_path / "sock")), stats_period_s=0)
    rng = np.random.default_rng(0)
    cam = rng.integers(0, 255, (64, 256, 3), dtype=np.uint8)
    bev = rng.integers(0, 255, (1, 64, 64), dtype=np.uint8)
    stats = encode(ModuleStats(node="fast_planner", window_s=1.0, fps=2.0,
                               latency={"total": LatencyStats(p50_ms=30.0, p95_ms=40.0, p99_ms=50.0, count=2)}))
    rec = Recorder(node, tmp_path / "rec", split_seconds=30)
    t0 = time.time_ns()

    def frame(n: int) -> None:
        ep, log_ns = n // 30, t0 + n * 100_000_000  # log time 0.1 s apart: a split every 300 frames
        truth = Truth(frame_id=n, stamp_ns=n * 100_000_000, episode=ep, agent_ids=np.arange(3),
                      ego_state=np.array([2.0 * n, 0, 0, 10, 0, 0, 0]), agents=rng.random((3, 6)))
        plan = Plan(frame_id=n, stamp_ns=n * 100_000_000, poses=np.cumsum(np.full((8, 3), 1.5, np.float32), axis=0),
                    mu=np.array([12.0, 1.0], np.float32), b=np.array([2.0, 0.5], np.float32), guidance_mode="fresh",
                    candidate_scores=rng.random(20).astype(np.float32),
                    candidates=rng.random((20, 8, 3)).astype(np.float32), e2e_latency_ms=9.0)
        rec._write("mimir/default/truth", encode(truth), log_ns)
        sensors = synthetic_frame(n, 0.1, episode=ep, camera=cam, lidar_bev=bev)
        rec._write("mimir/default/sensors/frame", encode(sensors), log_ns)
        rec._write("mimir/default/plan", encode(plan), log_ns)
        if n % 10 == 0:
            rec._write("mimir/default/stats/fast_planner", stats, log_ns)

    try:
        per_frame, top = growth_per_step(frame, warmup=600, n=600)
    finally:
        rec.close()
        node.close()
    assert len(rec.mcap.files) >= 6  # splits happened inside the measured frames too
    assert per_frame < 60, f"{per_frame:.0f} B/frame:\n{top}"


def test_decoding_the_same_keys_again_leaves_the_interned_string_table_alone() -> None:
    """msgpack interns every map key it decodes; keys that die with their message (a stats module name, a
    counter) fill CPython's interned-string table with dead slots until it is rebuilt, in the recorder at twice
    the size (its +0.9-1.9 MB step at ~16 min of the hour-long soak). 20,000 decodes of one ModuleStats with 40
    such keys (800,000 re-interned keys without the fix, more than any table here has room for) must allocate
    no large block from the decoder, and the kept keys stay bounded however many new keys arrive."""
    import msgpack

    from schemas import codec
    from schemas.codec import KEPT_KEYS_MAX, decode, encode, keep_map_keys
    from schemas.messages import ModuleStats

    names = [f"churn_module_{i:02d}_step" for i in range(20)]
    payload = encode(ModuleStats(node="planner", window_s=1.0, fps=2.0, counters={n: 1 for n in names},
                                 gauges={n + "_gauge": 1.0 for n in names}))
    decode(payload, ModuleStats)  # the first decode keeps the keys
    gc.collect()
    tracemalloc.start(1)
    try:
        for _ in range(20_000):
            decode(payload, ModuleStats)
        snap = tracemalloc.take_snapshot()
    finally:
        tracemalloc.stop()
    big = [t for t in snap.traces if t.size >= 64 << 10 and t.traceback[0].filename.endswith("codec.py")]
    assert not big, [f"{t.size} B at {t.traceback[0]}" for t in big]
    for i in range(2 * KEPT_KEYS_MAX):
        msgpack.unpackb(msgpack.packb({f"ever_new_{i}": i}), object_hook=keep_map_keys)
    assert len(codec._kept_keys) <= KEPT_KEYS_MAX


_REPLAY_AGAIN = """
import json, os, sys
import torch
torch.set_num_threads(1)
from fast_planner.model import load_planner
from mimir.replay import replay_planner
from mimir.soak import vm_rss_kb
from modelio.checkpoint import shipped_checkpoint
from runtime.heap import release_free_heap

def rss_kb():
    release_free_heap()  # as every node does every 30 s: RSS then counts what the process holds
    return vm_rss_kb(os.getpid())

model = load_planner(shipped_checkpoint('planner', 'tiny'))
path, warmup, passes = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
first = replay_planner(path, model).compared
for _ in range(warmup - 1):
    replay_planner(path, model)
start = rss_kb()
for _ in range(passes):
    replay_planner(path, model)
print(json.dumps({"plans_per_pass": first, "growth_kb": rss_kb() - start}))
"""


def test_the_same_frames_again_grow_no_native_memory() -> None:
    """The soak's eager planner still steps up a few hundred kB now and then (docs/reliability.md). Replaying
    that hour's recording through one in-process eager planner, the network call grew ~3 MB over the first
    pass and 0 kB over a second pass of the same frames: a high-water mark of the C heap, not a leak. This
    keeps it so: after 5 passes over the regression recording (12 plans each), 40 more may not grow the
    process's RSS by more than 1 MiB. Measured here: 8-12 kB a pass for the first ~40 passes (per-pass goal
    caches and stats settling), then 0-4; a planner that kept each frame's candidates (1.3 kB) would exceed
    it."""
    growth_bound_kb = 1024
    out = subprocess.run([sys.executable, "-c", _REPLAY_AGAIN, str(Path(__file__).parent / "data" /
                          "replay_session.mcap"), "5", "40"], capture_output=True, text=True, timeout=300,
                         check=True)
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["plans_per_pass"] >= 10
    assert result["growth_kb"] <= growth_bound_kb, result
