"""One closed-loop episode of the world, pure (no zenoh): render frame n, take a plan, drive 0.5 s with the plan
tracker, and at the end score every executed plan with EPDMS against what the traffic actually did, and the
episode with the driving score (scoring/driving.py).

The world node (world/service.py) publishes it over zenoh; closed-loop evaluation (training/evaluate.py) drives
it in process with the same service steps.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from schemas.features import ego_motion
from schemas.messages import Plan, SensorFrame, Truth
from schemas.presets import SensorSpec
from schemas.world_types import AGENT_FIELDS, EpisodeLog
from scoring.driving import count_events, driving_score, with_executed_infractions
from scoring.pdms import ScoreResult, score_trajectory
from scoring.scene import FUTURE_FRAMES, scene_from_log
from world.logs import align_agent_frames
from world.sensors import render_sensors
from world.sim import DT_S, OFF_ROAD_TOLERANCE_M, WorldSim
from world.vehicle import DEFAULT_CONTROLLER, PLAN_DT_S, PlanFollower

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
    off_road_time_s: float  # simulated time with a box corner more than the tolerance outside the drivable area
    max_off_road_m: float  # the farthest any box corner got outside the drivable area
    off_road_events: int  # times the ego entered the off-road state
    route_progress_m: float  # counted only while on the route (world.sim.WorldSim.route_progress_m)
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

    @property
    def infractions(self) -> dict[str, int]:
        return {"collision": int(self.crashed), "off_road": int(self.off_road_events)}

    @property
    def driving_score(self) -> float:
        return driving_score(self.route_completion, self.infractions)

    def as_dict(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["route_completion"] = self.route_completion
        d["infractions"] = self.infractions
        d["driving_score"] = self.driving_score
        return d


class ClosedLoopEpisode:
    """One episode of the world driven by plans; every frame is 0.5 s of simulated time (2 Hz, as NAVSIM)."""

    def __init__(self, scenario: str, seed: int, spec: SensorSpec, duration_s: float = 15.0, density: float = 1.0,
                 episode: int = 0, controller: str = DEFAULT_CONTROLLER) -> None:
        if duration_s <= 0:
            raise ValueError(f"duration_s must be > 0, got {duration_s}")
        self.sim = WorldSim(scenario, seed, density)
        self.spec = spec
        self.scenario, self.seed, self.episode, self.density = scenario, int(seed), int(episode), float(density)
        self.n_frames = int(round(duration_s / PLAN_DT_S))
        self.frame_id = 0
        self.follower = PlanFollower(controller)
        self._poses_at_frame: dict[int, np.ndarray] = {}
        self._ego_rows: list[np.ndarray] = [self.sim.ego_state()]
        self._commands: list[int] = [self.sim.command()]
        self._agent_frames: list[tuple[np.ndarray, np.ndarray]] = [self.sim.agents()]
        self._off_road_m: list[float] = [self.sim.off_road_m]  # per 10 Hz tick, aligned with _ego_rows
        self._crashed: list[bool] = [self.sim.crashed]
        self.executed: list[tuple[int, np.ndarray]] = []  # (10 Hz step, plan poses) of plans used
        self.modes: dict[str, int] = {}
        self.plans_missing = 0
        self.ended_by: str | None = None

    @property
    def done(self) -> bool:
        return self.frame_id >= self.n_frames or self.ended_by is not None

    def time_s(self) -> float:
        return self.frame_id * PLAN_DT_S

    @property
    def log_step(self) -> int:
        """The 10 Hz step of `episode_log()` that the current frame is rendered at."""
        return len(self._ego_rows) - 1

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
            self.executed.append((self.log_step, poses))

    def advance(self) -> None:
        """Drive 0.5 s (5 ticks at 10 Hz), re-running the tracker every tick, then move to the next frame."""
        for tick in range(TICKS_PER_FRAME):
            t_now = self.time_s() + tick * DT_S
            accel, steer = self.follower.command(self.sim.ego_state(), t_now)
            self.sim.step((accel, steer))
            self._ego_rows.append(self.sim.ego_state())
            self._commands.append(self.sim.command())
            self._agent_frames.append(self.sim.agents())
            self._off_road_m.append(self.sim.off_road_m)
            self._crashed.append(self.sim.crashed)
            if self.sim.crashed:
                self.ended_by = "crashed"
                break
        self.frame_id += 1
        self._poses_at_frame = {k: v for k, v in self._poses_at_frame.items() if k >= self.frame_id - 16}

    def episode_log(self) -> EpisodeLog:
        """The closed-loop run as a 10 Hz EpisodeLog (what the traffic actually did), for scoring and replay."""
        ids, agents = align_agent_frames(self._agent_frames)
        return EpisodeLog(
            scenario=self.scenario, seed=self.seed, split="closed_loop", geometry=self.sim.geometry,
            route_lanes=list(self.sim.route_lanes), route_centerline=self.sim.route_centerline.copy(),
            ego=np.array(self._ego_rows), commands=np.array(self._commands, dtype=np.int8), agents=agents,
            agent_ids=ids, dt_s=DT_S,
        )

    def off_road_ticks(self) -> np.ndarray:
        """(n_ticks,) bool: the ego off the road at each 10 Hz state (world.sim.OFF_ROAD_TOLERANCE_M)."""
        return np.asarray(self._off_road_m) > OFF_ROAD_TOLERANCE_M

    def scored_plans(self, mode: Any = None) -> list[dict[str, Any]]:
        """One record per scorable executed plan (scoring.driving: what the ego did while executing it counts);
        `mode` as scoring.scene.scoring_mode."""
        return score_executed_plans(self.episode_log(), self.executed, self.off_road_ticks(),
                                    np.asarray(self._crashed, dtype=bool), mode)

    def result(self, score: bool = True, records: list[dict[str, Any]] | None = None) -> EpisodeResult:
        """The episode's outcome; `records` (from `scored_plans`) saves scoring twice."""
        ego = np.array(self._ego_rows)
        distance = float(np.sum(np.hypot(np.diff(ego[:, 0]), np.diff(ego[:, 1])))) if len(ego) > 1 else 0.0
        route = self.sim.route_centerline
        route_len = float(np.sum(np.hypot(*np.diff(route, axis=0).T))) if len(route) > 1 else 0.0
        epdms, pdms, metrics = (None, None, {})
        if records is None and score and self.executed:
            records = self.scored_plans()
        if records:
            epdms, pdms = _mean(records, "epdms"), _mean(records, "pdms")
            metrics = {k: _mean(records, k) for k in records[0] if k != "step"}
        off = self.off_road_ticks()
        return EpisodeResult(
            episode=self.episode, scenario=self.scenario, seed=self.seed, frames=self.frame_id,
            plans_received=len(self.executed), plans_missing=self.plans_missing, crashed=self.sim.crashed,
            off_road=bool(off.any()), off_road_time_s=float(off.sum() * DT_S),
            max_off_road_m=float(np.max(self._off_road_m)), off_road_events=count_events(off),
            route_progress_m=self.sim.route_progress_m,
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


def _mean(records: list[dict[str, Any]], key: str) -> float | None:
    vals = np.array([r.get(key, np.nan) for r in records], dtype=np.float64)
    vals = vals[np.isfinite(vals)]
    return float(vals.mean()) if vals.size else None


def score_executed_plans(log: EpisodeLog, executed: list[tuple[int, np.ndarray]], off_road: np.ndarray,
                         crashed: np.ndarray, mode: Any = None) -> list[dict[str, Any]]:
    """Score each executed plan against what the traffic really did, as the closed loop must (docs/world.md):

    - no human filter: the logged future is the ego's own, so it would forgive the planner its own mistakes;
    - a plan during whose execution (its 10 Hz step up to the next executed plan's) the ego left the road or
      collided fails DAC or NC (scoring.driving.with_executed_infractions);
    - a plan with less than 5 s of log after it cannot be simulated; it is kept (PDMS = EPDMS = 0, the failed
      multiplier 0, the rest NaN) only when such an infraction happened during it, so no infraction is lost.
    `off_road`, `crashed`: (log.n_steps,) per-tick flags. -> records {"step", ScoreResult fields}.
    """
    if len(off_road) != log.n_steps or len(crashed) != log.n_steps:
        raise ValueError(f"per-tick flags must have {log.n_steps} entries, got {len(off_road)} / {len(crashed)}")
    records: list[dict[str, Any]] = []
    previous = None
    for i, (step, poses) in enumerate(executed):
        end = executed[i + 1][0] if i + 1 < len(executed) else log.n_steps - 1
        window = slice(step + 1, max(end, step) + 1)  # the states this plan drove to
        was_off, collided = bool(off_road[window].any()), bool(crashed[window].any())
        if step + FUTURE_FRAMES <= log.n_steps:
            scene = scene_from_log(log, step, mode)
            scene.expert_poses = None  # no human filter in closed loop
            res = with_executed_infractions(score_trajectory(scene, poses, previous), was_off, collided)
            records.append({"step": step, **res.as_dict()})
        elif was_off or collided:
            unscored = ScoreResult(**{k: float("nan") for k in ScoreResult.__dataclass_fields__})
            records.append({"step": step, **with_executed_infractions(unscored, was_off, collided).as_dict()})
        previous = poses
    return records
