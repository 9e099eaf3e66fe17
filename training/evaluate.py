"""`mimir eval`: score one planner (training.planners) on a protocol and a split, write JSON.

Protocols:
- `open` (NAVSIM v1/v2 one-stage, non-reactive): expert episodes are rolled out for the split's seeds (or
  read from a `mimir world dataset` folder with --data); every 2 Hz sample with 5 s of log ahead is planned
  from its sensors (or its scene, for rule-based planners) and scored with scoring.pdms.score_trajectory
  against the log (EC from the plan of the sample 0.5 s earlier).
- `two-stage` (Navhard-like pseudo closed loop): scoring.two_stage.two_stage_score at log steps every
  --two-stage-stride steps; synthetic stage-2 frames get sensors rendered from their start state.
- `closed`: whole episodes with world.episode.ClosedLoopEpisode, in process and in lockstep (no zenoh): the
  guidance runs every k-th frame and a fast_planner.goal_cache.GoalCache (DAC-KE by default) serves the frames
  between; every executed plan is scored with EPDMS against what the traffic did, without a human filter and
  failing DAC / NC when the ego left the road / collided while driving it (world.episode.score_executed_plans);
  the headline is the driving score, off-road rate, time and distance, collisions per km, route completion
  (counted on the route only) and PDMS (training.jobs.closed_stats), then EPDMS and guidance-mode counts.
  The live-runtime closed loop (separate processes over zenoh) is `mimir demo --mode lockstep`. Rule-based
  planners get a causal scene (the closed-loop log up to now: map, route, agents at t = 0, no future);
  `expert` follows the expert rollout of the same seed re-expressed in the current ego frame (pdm-closed
  when that rollout was dropped, counted `expert_fallback`).

Episodes run in worker processes (spawn), one torch thread each, with a progress bar. JSON keys: planner,
protocol, split, n (scored samples / two-stage groups / closed-loop replans), episodes, pdms, epdms,
metrics (mean of every sub-metric), per_scenario, timings, plus protocol extras.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from fast_planner.goal_cache import GoalCache
from fast_planner.step import plan_frame
from runtime.stats import NodeStats
from runtime.workers import add_worker_arguments, options_from_args
from schemas.features import ego_motion
from schemas.geometry import absolute_to_relative, relative_to_absolute
from schemas.messages import SensorFrame
from schemas.presets import get_preset
from scoring.pdms import score_trajectory
from scoring.reference import reference_plan
from scoring.scene import FUTURE_FRAMES, SCORING_OPTIONS, scene_from_log, scoring_mode
from scoring.tracker import AX, AY, HEADING, VX, X, Y
from scoring.two_stage import STAGE_STEPS, two_stage_score
from training.data import drivable_with_tolerance, footprints_on_map
from training.jobs import (
    EvalJob,
    closed_stats,
    episode_jobs,
    jsonable,
    load_log,
    means,
    run_jobs,
    run_jobs_info,
    spread,
)
from training.planners import (
    PLANNER_NAMES,
    StepPlanner,
    canonical_name,
    get_planner,
    guide_step,
    plan_single_rate,
)
from world.dataset import episode_samples, log_frame, sample_steps
from world.episode import ClosedLoopEpisode
from world.logs import rollout_episode
from world.sensors import renderer_for
from world.splits import SCENARIOS, SPLITS
from world.vehicle import CONTROLLERS, DEFAULT_CONTROLLER

PROTOCOLS = ("open", "two-stage", "closed")
# ------------------------------------------------------------------------------------------------ helpers
def frame_from_scene(scene: Any, command: int, spec: Any, geometry: Any) -> SensorFrame:
    """The frame a world would publish at a scoring scene's start state, sensors rendered there (stage-2 frames
    have no logged sample)."""
    st = scene.initial_state
    speed = float(st[VX])
    row = np.array([st[X], st[Y], st[HEADING], speed, st[AX], st[AY] / speed if abs(speed) > 0.1 else 0.0, 0.0])
    sensors = renderer_for(geometry, spec).render(st[[X, Y, HEADING]], scene.agents[0])
    velocity, acceleration = ego_motion(row)
    step = int(scene.meta.get("step", 0))
    return SensorFrame(frame_id=max(step, 0) // 5, source="world", ego_pose=np.asarray(st[[X, Y, HEADING]], np.float64),
                       ego_velocity=velocity, ego_acceleration=acceleration, command=command,
                       camera=sensors["camera"], lidar_bev=sensors["lidar_bev"])


def sample_from_scene(scene: Any, command: int, spec: Any, geometry: Any) -> dict[str, np.ndarray]:
    """Network inputs rendered at a scoring scene's start state."""
    return frame_from_scene(scene, command, spec, geometry).to_sample()


# ------------------------------------------------------------------------------------------------ jobs
def open_job(job: dict[str, Any]) -> dict[str, Any]:
    """Open-loop scores of every (or --max-samples-per-episode spread) sample of one episode."""

    out: dict[str, Any] = {"index": job["index"], "scenario": job["scenario"], "seed": job["seed"], "records": [],
                           "counters": {}, "plan_s": 0.0, "score_s": 0.0}
    log, reason = load_log(job)
    if log is None:
        out["dropped"] = reason
        return out
    planner = get_planner(job["planner"], job["checkpoint_dir"], job["device"])
    preset = get_preset(planner.preset or job["preset"])
    steps = [int(s) for s in sample_steps(log, preset) if s + FUTURE_FRAMES <= log.n_steps]
    samples: dict[int, dict[str, np.ndarray]] = {}
    if planner.uses_sample:
        arrays = episode_samples(log, preset)
        for k, s in enumerate(arrays["step"]):
            samples[int(s)] = {f: arrays[f][k] for f in ("camera", "lidar_bev", "ego_status")}
    plans: dict[int, np.ndarray] = {}
    scenes: dict[int, Any] = {}
    hook = NodeStats("eval")

    def scene_at(step: int) -> Any:  # one ScoringScene per step: the planner and the scorer share it
        if step not in scenes:
            scenes[step] = scene_from_log(log, step, job.get("scoring"))
        return scenes[step]

    def plan_at(step: int) -> np.ndarray | None:
        if step not in plans:
            if planner.uses_sample and step not in samples:
                return None
            scene = scene_at(step) if planner.uses_scene else None
            smp = samples.get(step)
            frame = None if smp is None else log_frame(log, step, smp["camera"], smp["lidar_bev"])
            t0 = time.perf_counter()
            plans[step] = plan_single_rate(planner, frame, scene, out["counters"], hook)
            out["plan_s"] += time.perf_counter() - t0
        return plans[step]

    for step in spread(steps, job["max_samples"]):
        prev = plan_at(step - 5) if step - 5 >= 0 else None
        poses = plan_at(step)
        t0 = time.perf_counter()
        res = score_trajectory(scene_at(step), poses, previous_poses=prev)
        out["score_s"] += time.perf_counter() - t0
        out["records"].append({"step": step, **res.as_dict()})
    out["episode_name"] = f"{log.scenario}_{log.seed}"
    return out


def two_stage_job(job: dict[str, Any]) -> dict[str, Any]:

    out: dict[str, Any] = {"index": job["index"], "scenario": job["scenario"], "seed": job["seed"], "records": [],
                           "counters": {}, "plan_s": 0.0, "score_s": 0.0}
    log, reason = load_log(job)
    if log is None:
        out["dropped"] = reason
        return out
    planner = get_planner(job["planner"], job["checkpoint_dir"], job["device"])
    spec = get_preset(planner.preset or job["preset"]).sensors
    first = 20  # HISTORY_STEPS + 5: history and the previous frame must exist
    steps = list(range(first, log.n_steps - 2 * STAGE_STEPS, job["two_stage_stride"]))

    hook = NodeStats("eval")

    def fn(scene: Any) -> np.ndarray:
        t0 = time.perf_counter()
        frame = None
        if planner.uses_sample:
            step = int(scene.meta.get("step", 0))
            command = int(log.commands[min(max(step, 0), log.n_steps - 1)])
            frame = frame_from_scene(scene, command, spec, log.geometry)
        poses = plan_single_rate(planner, frame, scene, out["counters"], hook)
        out["plan_s"] += time.perf_counter() - t0
        return poses

    for step in spread(steps, job["max_samples"]):
        t0 = time.perf_counter()
        plan_before = out["plan_s"]
        r = two_stage_score(log, step, fn, mode=job.get("scoring"))
        out["score_s"] += time.perf_counter() - t0 - (out["plan_s"] - plan_before)
        w2 = r.weights_now
        stage2 = {k: float(np.nansum([w * s.as_dict()[k] for w, s in zip(w2, r.stage2_now, strict=True)]))
                  for k in r.stage1_now.as_dict()}
        out["records"].append({"step": step, **r.stage1_now.as_dict(), "epdms": r.epdms,
                               "epdms_stage1": r.epdms_stage1, "epdms_stage2": r.epdms_stage2,
                               "stage2": stage2})
    return out


def closed_job(job: dict[str, Any], hook: Any = None) -> dict[str, Any]:
    """One closed-loop episode, lockstep and in process: the guidance step every k-th frame, the planner step
    (goal cache between) every frame: the same functions the live nodes run. `hook` (a runtime.stats.Instrument,
    default a NodeStats) sees the steps' timings, e.g. the extension latency an ablation reports."""

    out: dict[str, Any] = {"index": job["index"], "scenario": job["scenario"], "seed": job["seed"], "records": [],
                           "counters": {}, "plan_s": 0.0, "guide_s": 0.0, "score_s": 0.0}
    planner = get_planner(job["planner"], job["checkpoint_dir"], job["device"])
    spec = get_preset(planner.preset or job["preset"]).sensors
    t_start = time.perf_counter()
    ep = ClosedLoopEpisode(job["scenario"], job["seed"], spec, job["duration_s"], job["density"], episode=job["index"],
                           controller=job.get("controller", DEFAULT_CONTROLLER))
    model = StepPlanner(planner, out["counters"])
    cache = None
    if planner.guided and planner.vocabulary is not None:
        cache = GoalCache(planner.vocabulary, planner.vocab_id, extension=job["extension"],
                          use_b_next=bool(job.get("use_b_next", True)))
    hook = hook if hook is not None else NodeStats("eval")
    expert_log = None
    if planner.name == "expert":  # closed-loop expert: follow the expert rollout of the same seed
        expert_log = rollout_episode(job["scenario"], job["seed"], job["split"], job["duration_s"] + 4.5,
                                     job["density"])
    k = max(int(job["every_k"]), 1)
    goals: dict[str, int] = {}  # injected goals on / off the true drivable area, fresh and extended
    area = drivable_with_tolerance(ep.sim.geometry.drivable) if getattr(planner, "oracle_dac", False) else None
    while not ep.done:
        frame, _truth = ep.frame_messages()
        if cache is not None and frame.frame_id % k == 0:
            if area is not None:  # the privileged upper bound: the guidance's DAC verdicts from the true map
                planner.dac_verdicts = footprints_on_map(  # type: ignore[attr-defined]
                    area, np.asarray(frame.ego_pose, np.float64), planner.guidance.vocab_poses)[0]  # type: ignore[attr-defined]
            t0 = time.perf_counter()
            guide_step(cache, planner, frame, out["counters"], hook)
            out["guide_s"] += time.perf_counter() - t0
        model.scene = None
        if planner.uses_scene:
            log_now = ep.episode_log()
            model.scene = scene_from_log(log_now, log_now.n_steps - 1)
            if expert_log is not None:
                step = log_now.n_steps - 1
                if step + 40 < expert_log.n_steps:
                    model.scene.expert_poses = absolute_to_relative(
                        np.asarray(frame.ego_pose, np.float64), expert_log.ego[step + 5 : step + 41 : 5, :3])
        if planner.name == "expert" and (model.scene is None or model.scene.expert_poses is None):
            out["counters"]["expert_fallback"] = out["counters"].get("expert_fallback", 0) + 1
            model.override = reference_plan(model.scene)
        t0 = time.perf_counter()
        plan = plan_frame(model, cache, frame, hook, source="eval")
        out["plan_s"] += time.perf_counter() - t0
        if plan.guidance_mode != "none":  # privileged check, evaluation only: is the injected goal on the road?
            goal = relative_to_absolute(np.asarray(frame.ego_pose, np.float64),
                                        np.array([[float(plan.mu[0]), float(plan.mu[1]), 0.0]]))
            kind = "fresh" if plan.guidance_mode == "fresh" else "extended"
            where = "on" if bool(ep.sim.geometry.in_drivable(goal[:, :2])[0]) else "off"
            goals[f"{kind}_{where}"] = goals.get(f"{kind}_{where}", 0) + 1
        ep.take_plan(plan)
        ep.advance()
    t0 = time.perf_counter()
    out["records"] = ep.scored_plans(job.get("scoring"))
    result = ep.result(records=out["records"])
    out["score_s"] = time.perf_counter() - t0
    out["episode_s"] = time.perf_counter() - t_start
    out["episode"] = {"frames": result.frames, "crashed": bool(result.crashed), "off_road": bool(result.off_road),
                      "off_road_time_s": result.off_road_time_s, "max_off_road_m": result.max_off_road_m,
                      "off_road_events": result.off_road_events, "driving_score": result.driving_score,
                      "route_completion": float(result.route_completion), "distance_m": float(result.distance_m),
                      "route_progress_m": float(result.route_progress_m), "modes": dict(result.modes),
                      "pdms": result.mean_pdms, "epdms": result.mean_epdms, "goals": goals,
                      "ended_by": ep.ended_by or "duration"}
    return out


JOBS: dict[str, Callable[[dict[str, Any]], dict[str, Any]]] = {
    "open": open_job, "two-stage": two_stage_job, "closed": closed_job}


# ------------------------------------------------------------------------------------------------ running
def summarize(protocol: str, planner: str, results: list[dict[str, Any]]) -> dict[str, Any]:
    """The JSON report from per-episode job results."""
    records = [r for res in results for r in res["records"]]
    kept = [res for res in results if not res.get("dropped")]
    dropped: dict[str, int] = {}
    for res in results:
        if res.get("dropped"):
            dropped[res["dropped"]] = dropped.get(res["dropped"], 0) + 1
    counters: dict[str, int] = {}
    for res in results:
        for k, v in res["counters"].items():
            counters[k] = counters.get(k, 0) + v
    m = means(records)
    report: dict[str, Any] = {
        "planner": planner, "protocol": protocol, "n": len(records), "episodes": len(kept),
        "dropped": dropped, "pdms": m.get("pdms"), "epdms": m.get("epdms"),
        "metrics": {k: v for k, v in m.items() if k not in ("pdms", "epdms")}, "counters": counters,
    }
    per: dict[str, Any] = {}
    for scen in dict.fromkeys(res["scenario"] for res in kept):
        group = [res for res in kept if res["scenario"] == scen]
        recs = [r for res in group for r in res["records"]]
        ms = means(recs)
        per[scen] = {"episodes": len(group), "n": len(recs), "pdms": ms.get("pdms"), "epdms": ms.get("epdms")}
        if protocol == "closed":
            per[scen].update(closed_stats(group))
    report["per_scenario"] = per
    plan_s = sum(res.get("plan_s", 0.0) + res.get("guide_s", 0.0) for res in results)
    score_s = sum(res.get("score_s", 0.0) for res in results)
    report["timings"] = {"plan_s_total": plan_s, "score_s_total": score_s,
                         "plan_s_per_sample": plan_s / max(len(records), 1),
                         "score_s_per_sample": score_s / max(len(records), 1)}
    if protocol == "two-stage" and records:
        stage2 = [r["stage2"] for r in records]
        report["metrics_stage2"] = means(stage2)
    if protocol == "closed":
        report.update(closed_stats(kept))
        report["timings"]["s_per_episode"] = float(np.mean([res["episode_s"] for res in kept])) if kept else None
    return report


# ------------------------------------------------------------------------------------------------ CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = (
        "Score one planner on a protocol: open (NAVSIM-style log replay), two-stage (Navhard-style pseudo "
        "closed loop) or closed (whole episodes, in process and lockstep, guidance every k-th frame with the "
        "goal cache between; no zenoh: the live-runtime closed loop is `mimir demo --mode lockstep`).")
    parser.add_argument("--planner", required=True, help=f"one of {', '.join(PLANNER_NAMES)}")
    parser.add_argument("--protocol", required=True, choices=PROTOCOLS)
    parser.add_argument("--split", default="test", choices=SPLITS, help="seed split (default test)")
    parser.add_argument("--seeds", default=None, help="seed range A:B inside the split (default: its start)")
    parser.add_argument("--scenarios", default="all", help="comma list of scenarios, round-robin (default all)")
    parser.add_argument("--episodes", type=int, default=None, help="number of episodes (default: all --seeds, "
                        "else 8)")
    parser.add_argument("--data", default=None, help="open/two-stage: score the episodes of this dataset folder "
                        "instead of rolling out --split/--seeds")
    parser.add_argument("--checkpoint-dir", default=None, help="where learned planners' checkpoints are "
                        "(default checkpoints/tiny/)")
    parser.add_argument("--preset", default="tiny", help="sensor preset for rule-based planners (default tiny)")
    parser.add_argument("--device", default="cpu")
    add_worker_arguments(parser, min(2, os.cpu_count() or 1))
    parser.add_argument("--duration", type=float, default=None,
                        help="seconds per episode (default: open 20, two-stage 20, closed 15)")
    parser.add_argument("--density", type=float, default=1.0, help="traffic density factor")
    parser.add_argument("--max-samples-per-episode", type=int, default=None,
                        help="open/two-stage: score at most N samples per episode, evenly spread")
    parser.add_argument("--two-stage-stride", type=int, default=20, help="two-stage: log steps between groups")
    parser.add_argument("--every-k", type=int, default=2, help="closed: guidance every k-th frame (default 2)")
    parser.add_argument("--extension", choices=("dac", "linear", "mlp"), default="dac",
                        help="closed: goal-cache extension on frames without fresh guidance")
    parser.add_argument("--scoring", default="world", help="how plans are scored: `world` (the port's adaptations, "
                        "default), `upstream` (every upstream-exact option) or a comma list of "
                        f"{', '.join(SCORING_OPTIONS)} (docs/world.md)")
    add_controller_argument(parser)
    parser.add_argument("--json", required=True, help="write the report here")
    parser.add_argument("--no-progress", action="store_true")


def add_controller_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--controller", choices=tuple(CONTROLLERS), default=DEFAULT_CONTROLLER,
                        help="closed: the vehicle's controller; lqr = the scorer's own tracker (default), lqr-tight "
                        "= 5x its lateral weight (docs/world.md)")


DEFAULT_DURATION = {"open": 20.0, "two-stage": 20.0, "closed": 15.0}


def build_jobs(args: argparse.Namespace, planner: str) -> list[EvalJob]:
    """One job per episode from --split/--seeds/--scenarios/--episodes, or from a dataset's episodes."""
    duration = float(args.duration) if args.duration is not None else DEFAULT_DURATION[args.protocol]
    if not math.isfinite(duration) or duration <= 0:
        raise ValueError(f"--duration must be > 0, got {args.duration}")
    if args.max_samples_per_episode is not None and args.max_samples_per_episode < 1:
        raise ValueError("--max-samples-per-episode must be >= 1")
    if args.two_stage_stride < 1 or args.every_k < 1:
        raise ValueError("--two-stage-stride and --every-k must be >= 1")
    common = {"planner": planner, "checkpoint_dir": args.checkpoint_dir, "device": args.device,
              "preset": args.preset, "split": args.split, "duration_s": duration, "density": float(args.density),
              "max_samples": args.max_samples_per_episode, "two_stage_stride": int(args.two_stage_stride),
              "every_k": int(args.every_k), "extension": args.extension,
              "scoring": scoring_mode(args.scoring).name}
    controller = getattr(args, "controller", DEFAULT_CONTROLLER)
    if args.protocol == "closed" and controller != DEFAULT_CONTROLLER:  # the default keeps earlier cache keys
        common["controller"] = controller
    if args.data and args.protocol == "closed":
        raise ValueError("--data is for the open and two-stage protocols; closed runs its own episodes")
    sources = episode_jobs(args.split, args.seeds, args.scenarios, args.episodes, args.data)
    return [EvalJob(**{**common, **j}) for j in sources]  # type: ignore[typeddict-item]


def run(args: argparse.Namespace) -> int:
    planner = canonical_name(args.planner)
    options = options_from_args(args)
    if args.data:
        from datasources.openscene import is_navsim_dataset

        if is_navsim_dataset(args.data):  # converted OpenScene data: the unofficial proxy
            from training.navsim_proxy import run_proxy

            return run_proxy(args, planner)
    jobs = build_jobs(args, planner)
    loaded = get_planner(planner, args.checkpoint_dir, args.device)  # fail fast, in one line, before spawning
    if getattr(loaded, "oracle_dac", False) and args.protocol != "closed":
        raise ValueError(f"planner {planner!r}: oracle_dac=1 takes the world's map, closed loop only")
    t0 = time.perf_counter()
    results, info = run_jobs_info(JOBS[args.protocol], jobs, options, progress=not args.no_progress,
                                  desc=f"{planner} {args.protocol}")
    wall = time.perf_counter() - t0
    report = summarize(args.protocol, planner, results)
    report["scoring"] = scoring_mode(args.scoring).as_dict()  # which mode scored
    if args.protocol == "closed":
        report["controller"] = getattr(args, "controller", DEFAULT_CONTROLLER)
    report.update({"split": args.split, "seeds": args.seeds, "scenarios": sorted({j["scenario"] for j in jobs}),
                   "checkpoint_dir": args.checkpoint_dir, "preset": loaded.preset or args.preset,
                   "data": args.data, "workers": info.workers, "wall_s": wall,
                   "worker": info.as_dict()})
    if args.protocol == "closed":
        report.update({"every_k": args.every_k, "extension": args.extension if loaded.guided else None})
    report["timings"]["wall_s_per_sample"] = wall / max(report["n"], 1)
    report["episode_results"] = [
        {"index": r["index"], "scenario": r["scenario"], "seed": r["seed"], "dropped": r.get("dropped"),
         "n": len(r["records"]), **({"epdms": means(r["records"]).get("epdms")} if r["records"] else {}),
         **r.get("episode", {})} for r in results]
    path = Path(args.json)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(jsonable(report), indent=1))
    ep = report["epdms"]
    if args.protocol == "closed":  # what the car did first (docs/world.md, "Closed-loop scores")
        print(f"{planner} closed: episodes={report['episodes']} driving_score={_fmt(report.get('driving_score'))} "
              f"off_road={_fmt(report.get('off_road_rate'))} collisions_per_km={_fmt(report.get('collisions_per_km'))} "
              f"route_completion={_fmt(report.get('route_completion'))} pdms={_fmt(report['pdms'])} "
              f"epdms={_fmt(ep)} (n={report['n']} plans) in {wall:.1f} s -> {path}")
        return 0
    print(f"{planner} {args.protocol}: n={report['n']} episodes={report['episodes']} "
          f"pdms={_fmt(report['pdms'])} epdms={_fmt(ep)} in {wall:.1f} s -> {path}")
    return 0


def _fmt(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.4f}"


__all__ = ["PROTOCOLS", "SCENARIOS", "add_arguments", "run", "summarize", "run_jobs", "sample_from_scene",
           "open_job", "two_stage_job", "closed_job"]
