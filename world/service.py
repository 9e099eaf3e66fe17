"""The world as a node: sensor frames and ground truth out, plans in, traffic advanced at 10 Hz.

`world.episode.ClosedLoopEpisode` is the pure part (no zenoh). `WorldService` publishes it over zenoh in
`lockstep` (publish frame n, wait bounded for plan n) or `realtime`
(publish on a wall-clock rate, drive with whatever plan arrived last).
"""

from __future__ import annotations

import argparse
import gc
import json
import logging
import threading
import time
from pathlib import Path
from typing import Any

from runtime import sdnotify
from runtime.node import Node
from runtime.service_base import add_common_arguments, network_from_args, setup_process
from schemas.messages import Episode, Plan
from schemas.presets import SensorSpec, get_preset
from world.episode import ClosedLoopEpisode, EpisodeResult
from world.sim import DT_S
from world.splits import SCENARIOS, parse_scenarios, parse_seeds, seed_range
from world.vehicle import PLAN_DT_S

log = logging.getLogger("mimir.world")
TICKS_PER_FRAME = int(round(PLAN_DT_S / DT_S))
WORK_LIMIT_S = 60.0  # setting an episode up or scoring it may take this long before the watchdog pings stop


def episode_plan(scenarios: list[str], seeds: list[int], episodes: int) -> list[tuple[str, int]]:
    """Round-robin over scenarios with consecutive seeds: episode i -> (scenarios[i % S], seeds[i])."""
    if episodes <= 0:
        raise ValueError("--episodes must be > 0")
    if len(seeds) < episodes:
        raise ValueError(f"{episodes} episodes need at least as many seeds, got {len(seeds)}")
    return [(scenarios[i % len(scenarios)], seeds[i]) for i in range(episodes)]


class RealtimePacer:
    """The realtime world's frame schedule: one frame per period of wall time, never a burst to catch up.

    A world that stalled (SIGSTOP, a slow episode setup) and then published its overdue frames back to back
    would drive several simulated frames in a few milliseconds, faster than any realtime planner can plan
    them (the planner keeps only the newest frame), so those frames would go unplanned. Instead, a schedule
    more than one period behind is re-anchored at now and the dropped periods are counted."""

    def __init__(self, period_s: float, clock: Any = time.monotonic) -> None:
        self.period_s, self._clock = period_s, clock
        self.next_s = clock()
        self.resyncs = 0
        self.dropped_periods = 0

    def advance(self) -> float:
        """Move to the next frame's slot; -> when it is due (the plan wait's deadline)."""
        self.next_s += self.period_s
        return self.next_s

    def wait_s(self) -> float:
        """Seconds to sleep before the next frame; re-anchors the schedule after a stall."""
        now = self._clock()
        behind = now - self.next_s
        if behind > self.period_s:
            self.resyncs += 1
            self.dropped_periods += int(behind // self.period_s)
            self.next_s = now
        return max(0.0, self.next_s - now)


class WorldService:
    def __init__(self, node: Any, spec: SensorSpec, mode: str = "lockstep", rate_hz: float = 2.0,
                 plan_timeout_s: float = 30.0) -> None:
        if mode not in ("lockstep", "realtime"):
            raise ValueError(f"mode must be lockstep or realtime, got {mode!r}")
        if rate_hz <= 0:
            raise ValueError("--rate must be > 0")
        self.node, self.spec, self.mode = node, spec, mode
        self.period_s = 1.0 / rate_hz
        self.plan_timeout_s = plan_timeout_s
        self._plans: dict[int, Plan] = {}
        self._cond = threading.Condition()
        self._episode = -1
        # the episode loop's progress: a frame, a slice of a wait, or setup/scoring within WORK_LIMIT_S
        self.loop = sdnotify.Progress("episodes")
        self._frame_pub = node.publisher("sensors/frame")
        self._truth_pub = node.publisher("truth")
        self._episode_pub = node.publisher("episode")
        node.subscribe("plan", self.on_plan, depth=16)

    def on_plan(self, plan: Plan) -> None:
        with self._cond:
            self._plans[plan.frame_id] = plan
            if len(self._plans) > 64:
                self._plans.pop(min(self._plans))
            self._cond.notify_all()

    def healthy(self) -> bool:
        """The watchdog's question before each ping: did the episode loop and the plan worker move since?"""
        loop = self.loop.moved()
        return self.node.loops_moved() and loop

    def _wait_for_plan(self, n: int, timeout_s: float) -> None:
        """Wait up to `timeout_s` for plan `n` (or shutdown), in slices of at most a second with a beat between
        them, outside the lock: a lockstep wait of --plan-timeout is progress, a stuck loop is not."""
        deadline = time.monotonic() + timeout_s
        while True:
            with self._cond:
                left = deadline - time.monotonic()
                got = self._cond.wait_for(lambda: n in self._plans or self.node.shutdown.is_set(),
                                          timeout=max(0.0, min(1.0, left)))
            if got or left <= 1.0:
                return
            self.loop.beat()

    def wait_for_peers(self, names: set[str], timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while names - self.node.alive_peers(0.5):
            if time.monotonic() > deadline or self.node.shutdown.is_set():
                return False
            self.loop.beat()
            time.sleep(0.2)
        time.sleep(0.5)  # let declarations propagate both ways
        return True

    def run_episode(self, index: int, scenario: str, seed: int, duration_s: float, density: float,
                    score: bool = True) -> EpisodeResult:
        with self.loop.busy(WORK_LIMIT_S):
            ep = ClosedLoopEpisode(scenario, seed, self.spec, duration_s, density, episode=index)
        with self._cond:
            self._plans.clear()
            self._episode = index
        self._episode_pub.put(Episode(event="start", episode=index, scenario=scenario, seed=seed))
        pacer = RealtimePacer(self.period_s)
        last_used = -1
        while not ep.done and not self.node.shutdown.is_set():
            self.loop.beat()
            t0 = time.perf_counter()
            frame, truth = ep.frame_messages()
            self.node.stats.record("sensors", (time.perf_counter() - t0) * 1e3)
            self._truth_pub.put(truth)
            self._frame_pub.put(frame)
            n = frame.frame_id
            if self.mode == "lockstep":
                self._wait_for_plan(n, self.plan_timeout_s)
            else:
                due = pacer.advance()
                self._wait_for_plan(n, max(0.0, due - time.monotonic()))
            with self._cond:
                newest = max((k for k in self._plans if k <= n), default=-1)
                plan = self._plans.get(newest) if newest > last_used else None
            if plan is not None:
                last_used = plan.frame_id
            elif self.mode == "lockstep":
                self.node.stats.count("plan_timeouts")
            ep.take_plan(plan)
            ep.advance()
            self.node.stats.frame_processed()
            if self.mode == "realtime":
                resyncs = pacer.resyncs
                time.sleep(pacer.wait_s())
                if pacer.resyncs > resyncs:
                    self.node.stats.count("realtime_resyncs")
        with self.loop.busy(WORK_LIMIT_S):
            result = ep.result(score=score)
        scores = {"driving_score": result.driving_score, "route_completion": result.route_completion,
                  "crashed": float(result.crashed), "off_road": float(result.off_road),
                  "off_road_time_s": result.off_road_time_s, "max_off_road_m": result.max_off_road_m}
        if result.mean_epdms is not None:
            scores["epdms"] = result.mean_epdms
            scores["pdms"] = result.mean_pdms or 0.0
        self._episode_pub.put(Episode(event="end", episode=index, scenario=scenario, seed=seed, scores=scores,
                                      reason=ep.ended_by or "duration"))
        del ep
        with self.loop.busy(WORK_LIMIT_S):
            free_episode_garbage()
        return result


def free_episode_garbage() -> int:
    """Collect what a finished episode leaves to the cyclic garbage collector; -> objects freed.

    A highway-env world is a web of reference cycles (the road and its vehicles point at each other), so a
    finished episode's simulation is freed only by the cyclic collector, and by then it is old: it lived
    through the young collections that the frame and plan messages set off into the oldest generation, which
    CPython collects only once the objects added there since the last full collection reach a quarter of those
    it already holds (a world process tracks ~160,000). In an in-process world at 20 Hz that took more than
    80 episodes (no full collection in 80), and every finished simulation stayed in memory until then: malloc's
    bytes in use grew ~65 kB an episode, the hour-long soak's world RSS ~35 kB (docs/reliability.md). One
    full collection per episode (~0.1 s, between episodes) frees each one when it ends.
    """
    return gc.collect()


def finished_episodes(results_path: Path | None) -> set[int]:
    """Episodes already driven by a previous run of this world (a restart resumes instead of redriving)."""
    if results_path is None or not results_path.is_file():
        return set()
    done = set()
    for line in results_path.read_text().splitlines():
        try:
            done.add(int(json.loads(line)["episode"]))
        except (ValueError, KeyError, TypeError):
            continue  # a line cut short by a kill: that episode is driven again
    return done


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_common_arguments(parser)
    parser.add_argument("--preset", default="tiny", help="sensor sizes (schemas.presets)")
    parser.add_argument("--scenarios", default="highway,exit,roundabout,intersection")
    parser.add_argument("--seeds", default=None, help="A:B (default: the test split)")
    parser.add_argument("--episodes", type=int, default=4)
    parser.add_argument("--duration", type=float, default=15.0, help="seconds of simulated time per episode")
    parser.add_argument("--density", type=float, default=1.0)
    parser.add_argument("--rate", type=float, default=2.0, help="realtime: frames per wall-clock second")
    parser.add_argument("--results", default=None, help="write per-episode results (JSON lines) here")
    parser.add_argument("--wait-peers", type=float, default=120.0, help="wait this long for guidance + planner")
    parser.add_argument("--no-score", action="store_true", help="skip EPDMS of executed plans")
    parser.add_argument("--linger", action="store_true", help="stay up after the last episode until SIGTERM")


def run(args: argparse.Namespace) -> int:
    setup_process(args, "world")
    spec = get_preset(args.preset).sensors
    scenarios = list(parse_scenarios(args.scenarios)) if args.scenarios else list(SCENARIOS)
    seeds = list(parse_seeds(args.seeds)) if args.seeds else list(seed_range("test"))
    plan = episode_plan(scenarios, seeds, args.episodes)
    node = Node("world", args.namespace, network_from_args(args))
    node.install_signal_handlers()
    service = WorldService(node, spec, args.mode, args.rate)
    watchdog = sdnotify.Watchdog(service.healthy).start()
    sdnotify.ready(f"{args.mode}: {len(plan)} episodes")
    results_path = Path(args.results) if args.results else None
    done = finished_episodes(results_path)
    if done:
        log.warning("resuming after a restart: episodes %s are already in %s", sorted(done), results_path)
    try:
        if not service.wait_for_peers({"fast_planner"}, args.wait_peers):
            log.error("the planner did not come up within %.0f s", args.wait_peers)
            return 3
        for i, (scenario, seed) in enumerate(plan):
            if node.shutdown.is_set():
                break
            if i in done:
                continue
            sdnotify.status(f"episode {i + 1}/{len(plan)}: {scenario} seed {seed}")
            res = service.run_episode(i, scenario, seed, args.duration, args.density, score=not args.no_score)
            log.info("episode %d %s seed %d: %s", i, scenario, seed, json.dumps(res.as_dict()))
            if results_path is not None:
                with results_path.open("a") as f:
                    f.write(json.dumps(res.as_dict()) + "\n")
        if args.linger:
            while not node.wait(1.0):
                service.loop.beat()
    finally:
        sdnotify.notify("STOPPING=1")
        watchdog.stop()
        node.close()
    return 0

