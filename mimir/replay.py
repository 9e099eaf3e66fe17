"""`mimir replay FILE --node fast_planner|slow_guidance`: process replay, the regression test of models and cache.

The recorded inputs of one node are fed, in the order they were made (`causal_order`), through the same
per-frame functions the node runs (`fast_planner.step.plan_frame`, `slow_guidance.step.compute_guidance`),
and every output is compared with the recorded one within tolerances; timing fields (mono_ns, latencies)
are ignored. For the planner the recorded guidance is replayed too, and each frame is planned at the point
where its recorded plan queried the cache, so the cache holds exactly the guidance the live planner had.
"""

from __future__ import annotations

import argparse
import contextlib
import heapq
import json
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fast_planner.goal_cache import GoalCache
from fast_planner.model import load_planner
from fast_planner.step import guidance_sample, plan_frame
from modelio.checkpoint import shipped_checkpoint
from runtime.recording_read import iter_messages
from runtime.stats import NodeStats
from schemas.arrays import MessageError
from schemas.codec import decode
from schemas.messages import Episode, Guidance, Plan, SensorFrame
from schemas.service_table import PROCESSES
from slow_guidance.model import load_guidance
from slow_guidance.step import compute_guidance


@dataclass(frozen=True)
class ReplayConfig:
    """How one process is replayed, as openpilot's process replay: inputs, outputs, what is not compared."""

    node: str
    pubs: tuple[str, ...]  # topics fed from the recording: the process's subscriptions (schemas.service_table)
    subs: tuple[str, ...]  # topics compared: the process's publications
    ignore: tuple[str, ...]  # fields never compared (timing)
    tolerance: dict[str, float]  # field -> max abs difference of an array field
    markers: tuple[str, ...] = ("episode",)  # recorded topics read as episode boundaries only


def _config(node: str, ignore: tuple[str, ...], tolerance: dict[str, float]) -> ReplayConfig:
    proc = PROCESSES[node]
    return ReplayConfig(node, proc.subscribes, proc.publishes, ignore, tolerance)


REPLAY_CONFIGS: dict[str, ReplayConfig] = {
    "fast_planner": _config("fast_planner", ("mono_ns", "latency_ms", "e2e_latency_ms"),
                            {"poses": 1e-3, "mu": 1e-3, "b": 1e-3, "candidate_scores": 1e-3}),
    "slow_guidance": _config("slow_guidance", ("mono_ns", "latency_ms"),
                             {"raw_goal": 1e-3, "mu": 1e-3, "b": 1e-3, "dac_scores": 2e-3,  # float16 on the wire
                              "mu_next": 1e-3}),
}
NODES = tuple(REPLAY_CONFIGS)


@dataclass
class ReplayReport:
    node: str
    compared: int = 0
    mismatches: list[dict[str, Any]] = field(default_factory=list)
    max_abs: dict[str, float] = field(default_factory=dict)

    def note(self, name: str, value: float) -> None:
        self.max_abs[name] = max(self.max_abs.get(name, 0.0), float(value))

    def as_dict(self) -> dict[str, Any]:
        return {"node": self.node, "compared": self.compared, "mismatches": len(self.mismatches),
                "first_mismatches": self.mismatches[:20], "max_abs_diff": self.max_abs}


def _diff(report: ReplayReport, frame: int, name: str, a: np.ndarray | None, b: np.ndarray | None,
          tol: float) -> None:
    if a is None or b is None:
        if (a is None) != (b is None):
            report.mismatches.append({"frame": frame, "field": name, "recorded": a is not None})
        return
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape != b.shape:  # e.g. a recording made before the goal-free candidates joined the choice
        report.mismatches.append({"frame": frame, "field": name, "recorded_shape": list(a.shape),
                                  "replayed_shape": list(b.shape)})
        return
    d = float(np.max(np.abs(a - b))) if a.size else 0.0
    report.note(name, d)
    if not d <= tol:
        report.mismatches.append({"frame": frame, "field": name, "max_abs_diff": d, "tolerance": tol})


def _compare(report: ReplayReport, cfg: ReplayConfig, frame: int, recorded: Any, got: Any) -> None:
    for name, tol in cfg.tolerance.items():
        _diff(report, frame, name, getattr(recorded, name), getattr(got, name), tol)


REORDER_WINDOW_NS = 2_000_000_000  # how far a message may arrive behind one published after it


def causal_order(path: str | Path) -> Iterator[tuple[str, bytes]]:
    """(topic, payload) of a recording in the order the messages were made, not received.

    The recorder writes in arrival order, which is not causal when it runs on a busier core than the planner
    (the shipped units give it Nice=10): a planner's plan of frame n can arrive before frame n, or before the
    guidance it used. Messages are ordered by their senders' monotonic publish time instead (one machine, one
    clock); a plan by the moment the planner queried its cache (publish time minus its model time), since
    guidance arriving while the network ran was not used. A bounded buffer (REORDER_WINDOW_NS of publish
    time) keeps long recordings streaming."""
    heap: list[tuple[int, int, str, bytes]] = []
    newest = 0
    for seq, (topic, _log_ns, pub_ns, payload) in enumerate(iter_messages(path)):
        newest = max(newest, pub_ns)
        key = pub_ns
        if topic.endswith("/plan"):
            with contextlib.suppress(MessageError):
                key = pub_ns - int(decode(payload, Plan).latency_ms * 1e6)
        heapq.heappush(heap, (key, seq, topic, payload))
        while heap and heap[0][0] < newest - REORDER_WINDOW_NS:
            _k, _s, t, p = heapq.heappop(heap)
            yield t, p
    while heap:
        _k, _s, t, p = heapq.heappop(heap)
        yield t, p


def replay_planner(path: str | Path, model: Any, every_k: int = 2, extension: str = "dac",
                   cfg: ReplayConfig = REPLAY_CONFIGS["fast_planner"]) -> ReplayReport:
    report = ReplayReport("fast_planner")
    cache = GoalCache(model.vocabulary, model.vocab_id, extension=extension)
    stats = NodeStats("replay")
    frames: dict[int, SensorFrame] = {}
    episode = None
    for topic, payload in causal_order(path):
        suffix = topic.split("/", 2)[-1]
        try:
            if suffix == "episode":
                ep = decode(payload, Episode)
                if ep.event == "start" and ep.episode != episode:
                    episode = ep.episode
                    cache.reset()
                    frames.clear()
            elif suffix == "sensors/frame":
                f = decode(payload, SensorFrame)
                frames[f.frame_id] = f
            elif suffix == "guidance":
                cache.update_guidance(guidance_sample(decode(payload, Guidance)))
            elif suffix == "plan":
                recorded = decode(payload, Plan)
                frame = frames.pop(recorded.frame_id, None)
                if frame is None:
                    report.mismatches.append({"frame": recorded.frame_id, "field": "input frame missing"})
                    continue
                got = plan_frame(model, cache, frame, stats)
                report.compared += 1
                fid = recorded.frame_id
                if got.guidance_mode != recorded.guidance_mode or got.guidance_frame != recorded.guidance_frame:
                    report.mismatches.append({"frame": fid, "field": "guidance_mode",
                                              "recorded": recorded.guidance_mode, "replayed": got.guidance_mode})
                _compare(report, cfg, fid, recorded, got)
        except MessageError as exc:
            report.mismatches.append({"topic": topic, "field": "undecodable", "reason": exc.reason})
    return report


def replay_guidance(path: str | Path, model: Any,
                    cfg: ReplayConfig = REPLAY_CONFIGS["slow_guidance"]) -> ReplayReport:
    report = ReplayReport("slow_guidance")
    stats = NodeStats("replay")
    frames: dict[tuple[int, int], SensorFrame] = {}
    for topic, payload in causal_order(path):
        suffix = topic.split("/", 2)[-1]
        try:
            if suffix == "sensors/frame":
                f = decode(payload, SensorFrame)
                frames[(f.episode, f.frame_id)] = f
                if len(frames) > 64:
                    frames.pop(next(iter(frames)))
            elif suffix == "guidance":
                recorded = decode(payload, Guidance)
                frame = next((f for (e, n), f in reversed(frames.items()) if n == recorded.frame_id), None)
                if frame is None:
                    report.mismatches.append({"frame": recorded.frame_id, "field": "input frame missing"})
                    continue
                got = compute_guidance(model, frame, stats)
                report.compared += 1
                fid = recorded.frame_id
                if got.vocab_id != recorded.vocab_id:
                    report.mismatches.append({"frame": fid, "field": "vocab_id"})
                _compare(report, cfg, fid, recorded, got)
        except MessageError as exc:
            report.mismatches.append({"topic": topic, "field": "undecodable", "reason": exc.reason})
    return report


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", help="MCAP recording of a live stack (e.g. runs/<stamp>/session.mcap)")
    parser.add_argument("--node", choices=NODES, required=True)
    parser.add_argument("--checkpoint", default=None, help="the node's checkpoint (default: the shipped one)")
    parser.add_argument("--preset", default="tiny")
    parser.add_argument("--every-k", type=int, default=2)
    parser.add_argument("--extension", choices=("dac", "linear", "mlp"), default="dac")
    parser.add_argument("--json", dest="json_path", default=None)


def run(args: argparse.Namespace) -> int:
    import torch


    torch.set_num_threads(1)
    if args.node == "fast_planner":
        model = load_planner(args.checkpoint or shipped_checkpoint("planner", args.preset), preset=args.preset)
        report = replay_planner(args.file, model, args.every_k, args.extension)
    else:
        model = load_guidance(args.checkpoint or shipped_checkpoint("guidance", args.preset), preset=args.preset)
        report = replay_guidance(args.file, model)
    from mimir.bench.machine import machine_block

    result = {**report.as_dict(), "machine": machine_block()}
    text = json.dumps(result, indent=2)
    print(text)
    if args.json_path:
        Path(args.json_path).write_text(text + "\n")
    if report.compared == 0:
        print(f"mimir replay: nothing to compare for {args.node} in {args.file}", file=sys.stderr)
        return 1
    return 0 if not report.mismatches else 1
