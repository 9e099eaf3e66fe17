"""The fast planner process: a `Plan` for every sensor frame, goal from the goal cache (DESIGN sections 5-6).

lockstep: on a frame that is due for guidance (n % k == 0) the planner waits, bounded, for that frame's guidance
unless the guidance node is known dead (its liveliness token was deleted). realtime: it never waits longer than
a small grace (a fraction of the frame period) and serves every frame from whatever the cache holds.
"""

from __future__ import annotations

import argparse
import logging
import threading
import time

from fast_planner.step import PlannerModel, guidance_sample, plan_frame
from perception.runtime_options import add_runtime_arguments, check_runtime, require_onnxruntime
from runtime.goal_cache import GoalCache
from runtime.node import Node
from runtime.service_base import (
    add_common_arguments,
    load_factory,
    network_from_args,
    serve,
    set_torch_threads,
    setup_process,
)
from schemas.messages import Guidance, SensorFrame

log = logging.getLogger("mimir.fast_planner")
STUCK_AFTER_S = 10.0


class PlannerService:
    def __init__(
        self,
        node: Node,
        model: PlannerModel,
        *,
        mode: str = "lockstep",
        every_k: int = 2,
        extension: str = "dac",
        lockstep_wait_s: float = 5.0,
        realtime_grace_s: float = 0.02,
        max_age_frames: int = 3,
        max_age_s: float = 1.6,
    ) -> None:
        if mode not in ("lockstep", "realtime"):
            raise ValueError(f"mode must be lockstep or realtime, got {mode!r}")
        self.node = node
        self.model = model
        self.mode = mode
        self.every_k = every_k
        self.cache = GoalCache(
            model.vocabulary, model.vocab_id, extension=extension, max_age_frames=max_age_frames, max_age_s=max_age_s
        )
        self.wait_s = lockstep_wait_s if mode == "lockstep" else realtime_grace_s
        self._cond = threading.Condition()
        self._latest_guidance = -1
        self._guidance_alive = True
        self._last_frame = -1
        self._last_episode: int | None = None
        self._busy_since: float | None = None
        self.mode_counts: dict[str, int] = {}
        self._pub = node.publisher("plan")
        node.subscribe("guidance", self.on_guidance, depth=4)
        node.subscribe("sensors/frame", self.on_frame, depth=1)
        node.watch_peers(self.on_peer)

    def healthy(self) -> bool:
        busy = self._busy_since
        return busy is None or time.monotonic() - busy < STUCK_AFTER_S

    # --- inputs ------------------------------------------------------------------------------------------------
    def on_peer(self, name: str, alive: bool) -> None:
        if name != "slow_guidance":
            return
        with self._cond:
            self._guidance_alive = alive
            self._cond.notify_all()
        log.warning("guidance %s", "is alive" if alive else "died (liveliness token deleted)")

    def on_guidance(self, msg: Guidance) -> None:
        if not msg.valid:
            self.node.reject("invalid_guidance", "guidance")
            return
        sample = guidance_sample(msg)
        with self._cond:
            verdict = self.cache.update_guidance(sample)
            if verdict == "accepted":
                self._latest_guidance = max(self._latest_guidance, msg.frame_id)
                self._cond.notify_all()
        if verdict != "accepted":
            self.node.reject(f"guidance_{verdict}", "guidance", f"frame {msg.frame_id}")

    def _wait_for_guidance(self, frame_id: int) -> None:
        if self.every_k == 0 or frame_id % self.every_k != 0:
            return
        deadline = time.monotonic() + self.wait_s
        with self._cond:
            while self._latest_guidance < frame_id and self._guidance_alive:
                left = deadline - time.monotonic()
                if left <= 0:
                    self.node.stats.count("guidance_wait_timeouts")
                    return
                self._cond.wait(left)

    # --- the frame loop ----------------------------------------------------------------------------------------
    def on_frame(self, frame: SensorFrame) -> None:
        stats = self.node.stats
        stats.frames_in += 1
        # a new episode, or the world restarted it (frame 0 again): start over, do not reject as stale
        new_episode = self._last_episode is not None and (frame.episode != self._last_episode or frame.frame_id == 0)
        if not new_episode and frame.frame_id <= self._last_frame:
            self.node.reject("stale_frame", "sensors/frame", f"frame {frame.frame_id} after {self._last_frame}")
            return
        if new_episode:  # guidance and plans of the previous episode must not leak into this one
            with self._cond:
                self.cache.reset()
                self._latest_guidance = -1
        elif self._last_frame >= 0 and frame.frame_id > self._last_frame + 1:
            stats.frames_dropped += frame.frame_id - self._last_frame - 1
        self._last_frame = frame.frame_id
        self._last_episode = frame.episode
        self._busy_since = time.monotonic()
        try:
            self._plan(frame)
        finally:
            self._busy_since = None

    def _plan(self, frame: SensorFrame) -> None:
        t_wait = time.perf_counter()
        self._wait_for_guidance(frame.frame_id)
        self.node.stats.record("guidance_wait", (time.perf_counter() - t_wait) * 1e3)
        with self._cond:  # the guidance thread updates the cache concurrently
            plan = plan_frame(self.model, self.cache, frame, self.node.stats, lock=self._cond)
        self.mode_counts[plan.guidance_mode] = self.mode_counts.get(plan.guidance_mode, 0) + 1
        self._pub.put(plan)
        self.node.stats.frame_processed()


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_common_arguments(parser)
    parser.add_argument("--checkpoint", default=None, help="planner checkpoint (default: the shipped one)")
    parser.add_argument("--preset", default="tiny", help="the checkpoint's preset (checked on load)")
    add_runtime_arguments(parser)
    parser.add_argument("--model-factory", default=None, help="module:function returning a PlannerModel")
    parser.add_argument("--extension", choices=("dac", "linear", "mlp"), default="dac", help="goal extension")
    parser.add_argument("--max-age-frames", type=int, default=3)
    parser.add_argument("--lockstep-wait", type=float, default=5.0, help="lockstep: max wait for guidance (s)")
    parser.add_argument("--realtime-grace", type=float, default=0.02, help="realtime: max wait for guidance (s)")


def build_model(args: argparse.Namespace) -> PlannerModel:
    """The planner network (checkpoint or factory), on the chosen runtime (eager: as loaded)."""
    if check_runtime(args.runtime) == "onnx":
        require_onnxruntime()  # before loading the checkpoint: a missing package is a one-line error
    if args.model_factory:
        model = load_factory(args.model_factory)()
    else:
        from fast_planner.model import load_planner
        from perception.checkpoint import shipped_checkpoint

        model = load_planner(args.checkpoint or shipped_checkpoint("planner", args.preset), preset=args.preset)
    if args.runtime == "onnx":
        from fast_planner.onnx_model import OnnxPlanner

        return OnnxPlanner(model, onnx_dir=args.onnx_dir, threads=args.threads)
    return model


def run(args: argparse.Namespace) -> int:
    setup_process(args, "fast_planner")
    set_torch_threads(args.threads)
    model = build_model(args)
    node = Node("fast_planner", args.namespace, network_from_args(args))
    service = PlannerService(
        node,
        model,
        mode=args.mode,
        every_k=args.every_k,
        extension=args.extension,
        lockstep_wait_s=args.lockstep_wait,
        realtime_grace_s=args.realtime_grace,
        max_age_frames=args.max_age_frames,
    )
    serve(
        node,
        f"{args.mode}, extension {args.extension}, vocab {model.vocab_id}, runtime {args.runtime}",
        service.healthy,
    )
    return 0
