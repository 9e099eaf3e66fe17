"""The world as a node: sensor frames and ground truth out, plans in, traffic advanced at 10 Hz (DESIGN 3, 6).

`ClosedLoopEpisode` is the pure part (no zenoh): it renders frame n, takes a plan, drives 0.5 s with the plan
tracker, and at the end scores every executed plan with EPDMS against what the traffic actually did.
`WorldService` publishes it over zenoh in `lockstep` (publish frame n, wait bounded for plan n) or `realtime`
(publish on a wall-clock rate, drive with whatever plan arrived last).
"""

from __future__ import annotations

import argparse
import json
import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from schemas.features import ego_motion
from schemas.messages import Episode, Plan, SensorFrame, Truth
from schemas.presets import SensorSpec, get_preset
from schemas.world_types import AGENT_FIELDS, EpisodeLog
from world.sensors import render_sensors
from world.sim import DT_S, WorldSim
from world.splits import SCENARIOS, parse_scenarios, parse_seeds, seed_range
from world.vehicle import PLAN_DT_S, PlanFollower

log = logging.getLogger("mimir.world")
TICKS_PER_FRAME = int(round(PLAN_DT_S / DT_S))


@dataclass
class EpisodeResult:
    episode: int
    scenario: str
    seed: int
    frames: int
    plans_received: int
    plans_missing: int
    crashed: bool
    off_road: bool
    route_progress_m: float
    route_length_m: float
    expert_progress_m: float  # how far the expert gets along the route in the same time: completion's 100%
    distance_m: float
    mean_epdms: float | None
    mean_pdms: float | None
    metrics: dict[str, float] = field(default_factory=dict)
    modes: dict[str, int] = field(default_factory=dict)

    @property
    def route_completion(self) -> float:
        """Progress along the route relative to the expert's in the same time (routes can be 10 km long)."""
        target = min(self.route_length_m, self.expert_progress_m)
        return min(1.0, max(0.0, self.route_progress_m) / target) if target > 0 else 0.0

    def as_dict(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["route_completion"] = self.route_completion
        return d


class ClosedLoopEpisode:
    """One episode of the world driven by plans; every frame is 0.5 s of simulated time (2 Hz, as NAVSIM)."""

    def __init__(self, scenario: str, seed: int, spec: SensorSpec, duration_s: float = 15.0, density: float = 1.0,
                 episode: int = 0) -> None:
        if duration_s <= 0:
            raise ValueError(f"duration_s must be > 0, got {duration_s}")
        self.sim = WorldSim(scenario, seed, density)
        self.spec = spec
        self.scenario, self.seed, self.episode, self.density = scenario, int(seed), int(episode), float(density)
        self.n_frames = int(round(duration_s / PLAN_DT_S))
        self.frame_id = 0
        self.follower = PlanFollower()
        self._poses_at_frame: dict[int, np.ndarray] = {}
        self._ego_rows: list[np.ndarray] = [self.sim.ego_state()]
        self._commands: list[int] = [self.sim.command()]
        self._agent_frames: list[tuple[np.ndarray, np.ndarray]] = [self.sim.agents()]
        self.executed: list[tuple[int, np.ndarray]] = []  # (10 Hz step, plan poses) of plans used
        self.modes: dict[str, int] = {}
        self.plans_missing = 0
        self.ended_by: str | None = None

    @property
    def done(self) -> bool:
        return self.frame_id >= self.n_frames or self.ended_by is not None

    def time_s(self) -> float:
        return self.frame_id * PLAN_DT_S

    def frame_messages(self) -> tuple[SensorFrame, Truth]:
        ego = self.sim.ego_state()
        ids, agents = self.sim.agents()
        sensors = render_sensors(self.sim.geometry, ego[:3], agents, self.spec)
        stamp_ns = int(round(self.time_s() * 1e9))
        velocity, acceleration = ego_motion(ego)
        self._poses_at_frame[self.frame_id] = ego[:3].copy()
        frame = SensorFrame(
            stamp_ns=stamp_ns,
            frame_id=self.frame_id,
            source="world",
            ego_pose=ego[:3].astype(np.float64),
            ego_velocity=velocity,
            ego_acceleration=acceleration,
            command=int(self.sim.command()),
            camera=sensors["camera"],
            lidar_bev=sensors["lidar_bev"],
            scenario=self.scenario,
            episode=self.episode,
        )
        truth = Truth(
            stamp_ns=stamp_ns,
            frame_id=self.frame_id,
            source="world",
            ego_state=ego.astype(np.float64),
            agent_ids=ids.astype(np.int64),
            agents=agents.astype(np.float64).reshape(-1, len(AGENT_FIELDS)),
            scenario=self.scenario,
            episode=self.episode,
            route_progress_m=self.sim.route_progress_m,
            crashed=self.sim.crashed,
            off_road=bool(self.sim.off_road),
        )
        return frame, truth

    def take_plan(self, plan: Plan | None) -> None:
        """Use `plan` (made for one of this episode's frames) from now on; None = no new plan this frame."""
        if plan is None or plan.frame_id not in self._poses_at_frame:
            self.plans_missing += 1
            return
        poses = np.asarray(plan.poses, dtype=np.float64)
        self.follower.set_plan(poses, self._poses_at_frame[plan.frame_id], plan.frame_id * PLAN_DT_S)
        self.modes[plan.guidance_mode] = self.modes.get(plan.guidance_mode, 0) + 1
        if plan.frame_id == self.frame_id:
            self.executed.append((len(self._ego_rows) - 1, poses))

    def advance(self) -> None:
        """Drive 0.5 s (5 ticks at 10 Hz), re-running the tracker every tick, then move to the next frame."""
        for tick in range(TICKS_PER_FRAME):
            t_now = self.time_s() + tick * DT_S
            accel, steer = self.follower.command(self.sim.ego_state(), t_now)
            self.sim.step((accel, steer))
            self._ego_rows.append(self.sim.ego_state())
            self._commands.append(self.sim.command())
            self._agent_frames.append(self.sim.agents())
            if self.sim.crashed:
                self.ended_by = "crashed"
                break
        self.frame_id += 1
        self._poses_at_frame = {k: v for k, v in self._poses_at_frame.items() if k >= self.frame_id - 16}

    def episode_log(self) -> EpisodeLog:
        """The closed-loop run as a 10 Hz EpisodeLog (what the traffic actually did), for scoring and replay."""
        from world.logs import align_agent_frames

        ids, agents = align_agent_frames(self._agent_frames)
        return EpisodeLog(
            scenario=self.scenario, seed=self.seed, split="closed_loop", geometry=self.sim.geometry,
            route_lanes=list(self.sim.route_lanes), route_centerline=self.sim.route_centerline.copy(),
            ego=np.array(self._ego_rows), commands=np.array(self._commands, dtype=np.int8), agents=agents,
            agent_ids=ids, dt_s=DT_S,
        )

    def result(self, score: bool = True) -> EpisodeResult:
        ego = np.array(self._ego_rows)
        distance = float(np.sum(np.hypot(np.diff(ego[:, 0]), np.diff(ego[:, 1])))) if len(ego) > 1 else 0.0
        route = self.sim.route_centerline
        route_len = float(np.sum(np.hypot(*np.diff(route, axis=0).T))) if len(route) > 1 else 0.0
        epdms, pdms, metrics = (None, None, {})
        if score and self.executed:
            epdms, pdms, metrics = score_executed_plans(self.episode_log(), self.executed)
        return EpisodeResult(
            episode=self.episode, scenario=self.scenario, seed=self.seed, frames=self.frame_id,
            plans_received=len(self.executed), plans_missing=self.plans_missing, crashed=self.sim.crashed,
            off_road=bool(self.sim.off_road), route_progress_m=self.sim.route_progress_m,
            route_length_m=route_len, expert_progress_m=expert_progress_m(self.scenario, self.seed, self.density,
                                                                          self.frame_id * PLAN_DT_S),
            distance_m=distance, mean_epdms=epdms, mean_pdms=pdms, metrics=metrics,
            modes=dict(self.modes),
        )


def expert_progress_m(scenario: str, seed: int, density: float, duration_s: float) -> float:
    """Route progress of the expert driving the same world for `duration_s` (it may crash: then until then)."""
    sim = WorldSim(scenario, seed, density)
    for _ in range(int(round(duration_s / DT_S))):
        sim.step()
        if sim.crashed:
            break
    return sim.route_progress_m


def score_executed_plans(
    log: EpisodeLog, executed: list[tuple[int, np.ndarray]]
) -> tuple[float | None, float | None, dict[str, float]]:
    """Mean EPDMS / PDMS of the plans the vehicle executed, each scored against the traffic's real future."""
    from scoring.pdms import score_trajectory
    from scoring.scene import FUTURE_FRAMES, scene_from_log

    epdms, pdms, subs = [], [], {}
    previous = None
    for step, poses in executed:
        if step + FUTURE_FRAMES > log.n_steps:  # not enough future left to score against
            previous = poses
            continue
        res = score_trajectory(scene_from_log(log, step), poses, previous)
        epdms.append(res.epdms)
        pdms.append(res.pdms)
        for k, v in res.as_dict().items():
            if np.isfinite(v):
                subs.setdefault(k, []).append(v)
        previous = poses
    if not epdms:
        return None, None, {}
    return float(np.mean(epdms)), float(np.mean(pdms)), {k: float(np.mean(v)) for k, v in subs.items()}


def episode_plan(scenarios: list[str], seeds: list[int], episodes: int) -> list[tuple[str, int]]:
    """Round-robin over scenarios with consecutive seeds: episode i -> (scenarios[i % S], seeds[i])."""
    if episodes <= 0:
        raise ValueError("--episodes must be > 0")
    if len(seeds) < episodes:
        raise ValueError(f"{episodes} episodes need at least as many seeds, got {len(seeds)}")
    return [(scenarios[i % len(scenarios)], seeds[i]) for i in range(episodes)]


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

    def wait_for_peers(self, names: set[str], timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while names - self.node.alive_peers(0.5):
            if time.monotonic() > deadline or self.node.shutdown.is_set():
                return False
            time.sleep(0.2)
        time.sleep(0.5)  # let declarations propagate both ways
        return True

    def run_episode(self, index: int, scenario: str, seed: int, duration_s: float, density: float,
                    score: bool = True) -> EpisodeResult:
        ep = ClosedLoopEpisode(scenario, seed, self.spec, duration_s, density, episode=index)
        with self._cond:
            self._plans.clear()
            self._episode = index
        self._episode_pub.put(Episode(event="start", episode=index, scenario=scenario, seed=seed))
        t_next = time.monotonic()
        last_used = -1
        while not ep.done and not self.node.shutdown.is_set():
            t0 = time.perf_counter()
            frame, truth = ep.frame_messages()
            self.node.stats.record("sensors", (time.perf_counter() - t0) * 1e3)
            self._truth_pub.put(truth)
            self._frame_pub.put(frame)
            n = frame.frame_id
            with self._cond:
                if self.mode == "lockstep":
                    self._cond.wait_for(lambda n=n: n in self._plans or self.node.shutdown.is_set(),
                                        timeout=self.plan_timeout_s)
                else:
                    t_next += self.period_s
                    self._cond.wait_for(lambda n=n: n in self._plans or self.node.shutdown.is_set(),
                                        timeout=max(0.0, t_next - time.monotonic()))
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
                time.sleep(max(0.0, t_next - time.monotonic()))
        result = ep.result(score=score)
        scores = {"route_completion": result.route_completion, "crashed": float(result.crashed),
                  "off_road": float(result.off_road)}
        if result.mean_epdms is not None:
            scores["epdms"] = result.mean_epdms
            scores["pdms"] = result.mean_pdms or 0.0
        self._episode_pub.put(Episode(event="end", episode=index, scenario=scenario, seed=seed, scores=scores,
                                      reason=ep.ended_by or "duration"))
        return result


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
    from runtime.service_base import add_common_arguments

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
    from runtime import sdnotify
    from runtime.node import Node
    from runtime.service_base import network_from_args, setup_process

    setup_process(args, "world")
    spec = get_preset(args.preset).sensors
    scenarios = list(parse_scenarios(args.scenarios)) if args.scenarios else list(SCENARIOS)
    seeds = list(parse_seeds(args.seeds)) if args.seeds else list(seed_range("test"))
    plan = episode_plan(scenarios, seeds, args.episodes)
    node = Node("world", args.namespace, network_from_args(args))
    node.install_signal_handlers()
    watchdog = sdnotify.Watchdog(lambda: True).start()
    service = WorldService(node, spec, args.mode, args.rate)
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
            node.wait()
    finally:
        sdnotify.notify("STOPPING=1")
        watchdog.stop()
        node.close()
    return 0

