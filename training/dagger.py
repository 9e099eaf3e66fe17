"""`mimir checkpoint dagger NAME`: one DAgger round's data -- the states a learned planner drives itself into,
labelled by a driver that was not it.

The planner NAME drives closed-loop episodes on train-split seeds (guidance every 2nd frame, DAC-KE; a
diffusion row's classifier picks the candidate, `@head=0`, as the score head's own rollouts do, so the recipe
does not depend on a head trained for the old weights). Every 0.5 s state of the run that has 4 s of logged
traffic after it becomes a training sample, rendered as `mimir world dataset` renders the expert's (sensors,
ego status and history, agents and their futures), except the target: `trajectory` is what the expert -- the
teacher of data/train -- drives from that very state, in a copy of the world in which it takes the wheel for
4 s. Where that copy collides or leaves the drivable area (the expert does not find its way back from far off
its lane), the label is pdm-closed's plan from the same state (scoring.reference.reference_plan), which steers
back to the route; `--labeller pdm-closed` uses pdm-closed everywhere. So a state off the road or about to
collide is labelled with a way back, not with the log of the planner's own mistake.

`--drift A:B` adds states the planner does not drive itself into (DART-style noise in the executed plan, the
SimScale line's off-log states): at a rate of `--drift-rate` per frame a drift event starts, lasting 1-3
frames, in which the planner's plan is turned by A-B degrees (either side) about the car before the tracker
drives it, so the car heads for a lane or road edge as a steering bias would take it. The labels stay the
expert's from the drifted state: the way back.

The output is a dataset directory like `mimir world dataset`'s (manifest, shards, the closed-loop logs), with
a `dagger` block in the manifest and per-episode outcomes; train on it next to the expert data with
`mimir train planner --data data/train,DIR --init CKPT`.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Any

import numpy as np

from runtime.workers import add_worker_arguments, options_from_args
from world.splits import parse_scenarios, parse_seeds

LABELLERS = ("expert", "pdm-closed")
EVERY_K = 2
EXTENSION = "dac"
TRAIN_SCENARIOS = "highway,merge,exit,roundabout,intersection,racetrack,two-way"  # as the Makefile's dataset


def expert_label(sim: Any, horizon_ticks: int = 40, stride: int = 5) -> tuple[np.ndarray, bool]:
    """The expert's 4 s from the sim's current state: a copy of the world in which the ego's ExpertVehicle
    drives itself (no external control) for `horizon_ticks`; (8, 3) poses in the ego frame of now, and whether
    the expert collided in the copy. The road geometry is shared, not copied (it is never written)."""
    import copy

    from schemas.geometry import absolute_to_relative

    twin = copy.deepcopy(sim, memo={id(sim.geometry): sim.geometry})
    pose = twin.ego_state()[:3].copy()
    rows = []
    for tick in range(1, horizon_ticks + 1):
        twin.step(None)
        if tick % stride == 0:
            rows.append(twin.ego_state()[:3])
    return absolute_to_relative(pose, np.array(rows)).astype(np.float32), bool(twin.crashed)


def _on_road(log: Any, step: int, label: np.ndarray) -> bool:
    """Every pose of the label (ego frame of `step`) on the drivable area."""
    from schemas.geometry import relative_to_absolute

    poses = relative_to_absolute(np.asarray(log.ego[step, :3], np.float64), label.astype(np.float64))
    return bool(np.all(log.geometry.in_drivable(poses[:, :2])))


class PlanDrift:
    """Turns plans about the car during drift events (see the module docstring); counts the frames it turned."""

    def __init__(self, seed: int, degrees: tuple[float, float], rate: float, frames: tuple[int, int] = (1, 3),
                 first_frame: int = 2) -> None:
        self.rng = np.random.default_rng([seed, 0xD1F7])
        self.degrees, self.rate, self.frames, self.first_frame = degrees, rate, frames, first_frame
        self.left = 0
        self.angle = 0.0
        self.drifted_frames = 0

    def __call__(self, plan: Any) -> Any:
        if self.left == 0 and plan.frame_id >= self.first_frame and self.rng.random() < self.rate:
            self.left = int(self.rng.integers(self.frames[0], self.frames[1] + 1))
            self.angle = float(np.radians(self.rng.uniform(*self.degrees)) * self.rng.choice([-1.0, 1.0]))
        if self.left == 0:
            return plan
        self.left -= 1
        self.drifted_frames += 1
        return plan.model_copy(update={"poses": turn_poses(np.asarray(plan.poses), self.angle)})


def turn_poses(poses: np.ndarray, angle: float) -> np.ndarray:
    """(N, 3) ego-frame poses turned by `angle` radians about the ego origin."""
    c, s = np.cos(angle), np.sin(angle)
    x, y = poses[:, 0].astype(np.float64), poses[:, 1].astype(np.float64)
    return np.stack([c * x - s * y, s * x + c * y, poses[:, 2] + angle], axis=1).astype(np.float32)


def parse_drift(text: str | None) -> tuple[float, float] | None:
    """'A:B' degrees -> (A, B); None stays None; anything else is a one-line ValueError."""
    if text is None:
        return None
    try:
        a, b = (float(v) for v in text.split(":"))
    except ValueError:
        raise ValueError(f"--drift {text!r}: expected A:B in degrees, e.g. 2:6") from None
    if not 0.0 <= a <= b <= 45.0:
        raise ValueError(f"--drift {text!r}: need 0 <= A <= B <= 45 degrees")
    return a, b


def pdm_label(log: Any, step: int) -> np.ndarray:
    """pdm-closed's plan (scoring.reference.reference_plan) from the log's state at `step`."""
    from scoring.reference import reference_plan
    from scoring.scene import scene_from_log

    return reference_plan(scene_from_log(log, int(step))).astype(np.float32)


def dagger_episode_job(job: dict[str, Any]) -> dict[str, Any]:
    """One closed-loop episode of the planner, its log saved and its states rendered and relabelled (a
    world.dataset episode job: the same result keys). With the expert labeller, a state whose expert copy
    collides or leaves the drivable area is labelled by pdm-closed instead (counted): the expert does not
    recover from far off its lane (a roundabout exit it missed), pdm-closed steers back to the route."""
    import torch

    torch.set_num_threads(1)  # parallelism comes from the worker processes
    result: dict[str, Any] = {"index": job["index"], "scenario": job["scenario"], "seed": job["seed"]}
    try:
        return _dagger_episode(job, result)
    except (FileNotFoundError, ImportError):
        raise  # a missing checkpoint or package fails every episode: stop with its one line
    except Exception as exc:  # a world bug for one seed must not lose the whole round; it is counted
        result.update(reason=f"error:{type(exc).__name__}", message=str(exc)[:300])
        return result


def _dagger_episode(job: dict[str, Any], result: dict[str, Any]) -> dict[str, Any]:
    from runtime.stats import NodeStats
    from schemas.presets import get_preset
    from training.planners import StepPlanner, drive_closed_episode, get_planner
    from world import logs
    from world.dataset import episode_samples
    from world.episode import TICKS_PER_FRAME, ClosedLoopEpisode

    planner = get_planner(job["planner"], job["checkpoint_dir"], "cpu")
    preset = get_preset(job["preset"])
    ep = ClosedLoopEpisode(job["scenario"], job["seed"], preset.sensors, job["duration_s"], job["density"],
                           episode=job["index"])
    counters: dict[str, int] = {}
    expert_labels: dict[int, tuple[np.ndarray, bool]] = {}
    stride = TICKS_PER_FRAME  # 10 Hz log steps per 2 Hz frame, the dataset's sample spacing
    first = (preset.history_frames - 1) * stride  # world.dataset.sample_steps: only these states become samples
    last = ep.n_frames * stride - preset.horizon_poses * stride

    def label(step: int) -> None:
        if job["labeller"] == "expert" and first <= step <= last:
            expert_labels[step] = expert_label(ep.sim)

    drift = None
    if job.get("drift") is not None:
        drift = PlanDrift(job["seed"], tuple(job["drift"]), job["drift_rate"])
    drive_closed_episode(ep, planner, StepPlanner(planner, counters), NodeStats("dagger"), counters, EVERY_K,
                         EXTENSION, "dagger", label, perturb=drift)
    log = ep.episode_log()
    samples = episode_samples(log, preset)
    if samples["step"].shape[0] == 0:
        result["reason"] = "too_short"
        return result
    shift = np.zeros(samples["step"].shape[0], np.float32)
    fallback = 0
    for k, step in enumerate(samples["step"]):
        label, collided = expert_labels.get(int(step), (None, True))
        if label is None or collided or not _on_road(log, int(step), label):
            label = pdm_label(log, int(step))
            fallback += job["labeller"] == "expert"
        shift[k] = float(np.hypot(*(label[-1, :2] - samples["trajectory"][k, -1, :2])))
        samples["trajectory"][k] = label
    off = ep.off_road_ticks()
    name = f"{job['scenario']}_{job['seed']:06d}"
    logs.save_log(log, Path(job["logs_dir"]) / name)
    result.update(reason=None, log=f"logs/{name}.npz", samples=samples,
                  extra={"off_road": bool(off.any()), "crashed": bool(ep.sim.crashed),
                         "label_shift_m": float(np.mean(shift)), "label_fallback": int(fallback),
                         "off_road_samples": int(np.sum(off[samples["step"]])),
                         "drifted_frames": 0 if drift is None else drift.drifted_frames})
    return result


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = __doc__.splitlines()[0]
    parser.add_argument("name", help="the learned planner that drives, with variants (a diffusion row's "
                        "classifier picks its candidate: NAME@head=0 unless NAME has a @head= variant)")
    parser.add_argument("--out", required=True, help="output dataset folder (manifest.json, shards/, logs/)")
    parser.add_argument("--checkpoint-dir", default=None, help="where the planner's checkpoints are "
                        "(default checkpoints/tiny/)")
    parser.add_argument("--seeds", required=True, metavar="A:B", help="train-split seeds to drive")
    parser.add_argument("--episodes", type=int, default=None, help="number of episodes (default: all --seeds)")
    parser.add_argument("--scenarios", default=TRAIN_SCENARIOS, help="comma list, round-robin (default: the "
                        "training scenarios)")
    parser.add_argument("--labeller", choices=LABELLERS, default="expert", help="who labels each visited state: "
                        "the expert driving a copy of the world from it (the teacher of data/train; default; "
                        "pdm-closed where that copy collides or leaves the road), or pdm-closed alone")
    parser.add_argument("--drift", default=None, metavar="A:B", help="turn the executed plan by A-B degrees "
                        "during drift events (states off the planner's own line; default: none)")
    parser.add_argument("--drift-rate", type=float, default=0.1, help="chance per frame that a drift event "
                        "starts (1-3 frames long; default 0.1)")
    parser.add_argument("--preset", default="tiny")
    parser.add_argument("--duration", type=float, default=20.0, help="episode length in seconds (default 20)")
    parser.add_argument("--density", type=float, default=1.0)
    add_worker_arguments(parser, min(2, os.cpu_count() or 1))
    parser.add_argument("--overwrite", action="store_true", help="replace an existing dataset in --out")
    parser.add_argument("--no-progress", action="store_true")


def run(args: argparse.Namespace) -> int:
    from training.planners import SCENE_PLANNERS, canonical_name, load_planner_by_name, split_variant
    from training.score_head import DIFFUSION_ROWS
    from world.dataset import plan_episodes, write_dataset

    drift = parse_drift(args.drift)
    if not 0.0 <= args.drift_rate <= 1.0:
        raise ValueError(f"--drift-rate {args.drift_rate}: need a probability in [0, 1]")
    base, opts = split_variant(args.name)
    base = canonical_name(base)  # an unknown planner: one line, before any episode runs
    if base in SCENE_PLANNERS:
        raise ValueError(f"{base} is a rule-based planner; DAgger rolls out a learned one")
    name = f"{args.name}@head=0" if base in DIFFUSION_ROWS and "head" not in opts else args.name
    load_planner_by_name(name, args.checkpoint_dir)  # a missing or broken checkpoint: one line, before any episode
    episodes = plan_episodes("train", args.episodes, parse_seeds(args.seeds), parse_scenarios(args.scenarios))
    extra_job = {"planner": name, "checkpoint_dir": args.checkpoint_dir, "labeller": args.labeller,
                 "drift": drift, "drift_rate": args.drift_rate}
    manifest = write_dataset(
        args.out, "train", episodes, preset_name=args.preset, workers=options_from_args(args),
        duration_s=args.duration, density=args.density, overwrite=args.overwrite, progress=not args.no_progress,
        episode_job=dagger_episode_job, job_extra=extra_job,
        manifest_extra={"dagger": {"planner": name, "labeller": args.labeller, "every_k": EVERY_K,
                                   "extension": EXTENSION, "drift_degrees": drift,
                                   "drift_rate": args.drift_rate if drift else None}},
    )  # fmt: skip
    eps = manifest["episodes"]
    n = manifest["n_samples"]
    rate = lambda key: float(np.mean([e.get(key, False) for e in eps])) if eps else 0.0  # noqa: E731
    off_samples = sum(e.get("off_road_samples", 0) for e in eps)
    fallback = sum(e.get("label_fallback", 0) for e in eps)
    drifted = sum(e.get("drifted_frames", 0) for e in eps)
    shift = float(np.average([e["label_shift_m"] for e in eps], weights=[e["n_samples"] for e in eps])) if eps else 0
    print(f"wrote {n} samples from {len(eps)}/{len(episodes)} episodes of {name} to {args.out} in "
          f"{manifest['_elapsed_s']:.1f} s; episodes off the road {rate('off_road'):.2f}, crashed "
          f"{rate('crashed'):.2f}; samples off the road {off_samples}; {args.labeller} label vs the planner's own "
          f"path at 4 s: {shift:.2f} m mean; labelled by pdm-closed where the expert's copy collided or left the "
          f"road: {fallback}" + (f"; frames driven with a drift: {drifted}" if drift else ""))
    if n == 0:
        print("warning: no samples were written (every episode was dropped or too short)")
        return 1
    return 0
