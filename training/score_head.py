"""`mimir checkpoint score-head NAME`: train a diffusion planner's per-candidate score head (fast_planner/score_head.py)
on its own candidates, scored by the world's scorer.

For a subset of a dataset's samples (the expert's states) the frozen planner proposes its 20 candidates --
with the goals its guidance gives it (M3, M2: mu and b; M1: the raw goal), a share of them goal-free as
guidance dropout trains, and none at all for DiffusionDrive -- and `scoring.pdms.score_many` scores every
candidate against the log: DAC, NC and EP (v1) are the targets. The planner's BEV features are cached once,
then the head is fitted with binary cross-entropy on the three targets and written beside the planner's
checkpoint as `<planner stem>_score_head<suffix>` (validated on held-out episodes: per-target accuracy, and
how often the head's pick passes DAC and NC against the classifier's pick).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch.nn import functional as F

from fast_planner.model import with_braking
from fast_planner.score_head import (
    SCORE_HEAD_KIND,
    TARGETS,
    CandidateScoreHead,
    ScoreHeadConfig,
    file_digest,
    load_score_head,
    score_head_path,
)
from modelio.checkpoint import checkpoint_info, checkpoint_payload, write_checkpoint_file
from perception.encoder import prepare_inputs
from runtime.workers import add_worker_arguments, options_from_args
from scoring.pdms import score_many
from scoring.scene import scene_from_log
from training.planners import DiffusionPlanner, canonical_name, checkpoint_paths, load_planner_by_name
from world.dataset import SampleReader

# mimir-gauss (M2) drives the M3 planner file, so it shares M3's head
DIFFUSION_ROWS = ("diffusiondrive", "goalflow", "mimir")
TRAIN_SCENARIOS = ("highway", "merge", "exit", "roundabout", "intersection", "racetrack", "two-way")  # as the Makefile
CLOSED_EVERY_K = 2
CLOSED_DURATION_S = 15.0
GOAL_FREE_SHARE = 0.2  # as guidance dropout: a fifth of the candidates sets is proposed without a goal
CLOSED_DRIVERS = ("classifier", "head")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.description = __doc__.splitlines()[0]
    parser.add_argument("name", choices=DIFFUSION_ROWS, help="the diffusion planner row whose head to train")
    parser.add_argument("--data", required=True, help="dataset directory (`mimir world dataset`)")
    parser.add_argument("--checkpoint-dir", default=None, help="where the planner's checkpoints are "
                        "(default checkpoints/tiny/); the head is written beside the planner's file")
    parser.add_argument("--samples", type=int, default=6000, help="dataset samples (expert states) to propose and "
                        "score (default 6000)")
    parser.add_argument("--closed-seeds", default=None, metavar="A:B", help="also roll the planner out closed-loop "
                        "on these train-split seeds (guidance every 2nd frame, DAC-KE, its classifier picking the "
                        "candidate) and score its candidates at every state it visits: the states it drives into, "
                        "not only the expert's (one DAgger round, labelled by the scorer)")
    parser.add_argument("--closed-scenarios", default=",".join(TRAIN_SCENARIOS),
                        help="scenarios of the closed-loop rollouts, round-robin (default: the training scenarios)")
    parser.add_argument("--closed-driver", choices=CLOSED_DRIVERS, default="classifier",
                        help="who picks the driven candidate in the closed-loop rollouts: the planner's classifier "
                        "(the first head's recipe) or its current head file, which must match the planner (a "
                        "second round: the states the shipped choice drives into)")
    parser.add_argument("--brake", default=None, metavar="A[:B]",
                        help="decelerations (m/s^2) of the braking copies the planner is to choose among "
                        "(fast_planner/config.py brake_decels; NAME@brake=A:B): every state's candidates get their "
                        "copies, scored like the rest, and the rollouts drive with them")
    parser.add_argument("--both-sets", action="store_true",
                        help="a guided planner's candidates at every state are both sets the shipped planner "
                        "chooses among (fast_planner/config.py goal_free_modes): the goal's n_anchors and the "
                        "goal-free n_anchors on the same noise, instead of one set (goal-free for a fifth of the "
                        "expert states)")
    add_worker_arguments(parser, 2, "processes for the closed-loop rollouts (process worker), CPUs of a local Ray")
    parser.add_argument("--epochs", type=int, default=30)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--lr", type=float, default=1e-3)
    parser.add_argument("--val-fraction", type=float, default=0.1, help="share of episodes held out")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--json", default=None, help="write the training report here too")
    parser.add_argument("--no-progress", action="store_true")


def _progress(total: int, desc: str, show: bool) -> Any:
    if not show:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, dynamic_ncols=True)


def propose_and_score(planner: DiffusionPlanner, reader: SampleReader, index: np.ndarray, seed: int,
                      show: bool, batch: int = 32, both_sets: bool = False) -> dict[str, np.ndarray]:
    """BEV features, candidates, ego status and scorer targets (DAC, NC, EP) of the samples `index`; with
    `both_sets` a guided planner proposes its goal's and its goal-free candidates at each state (2 n_anchors),
    and with the planner's brake_decels each candidate's braking copies follow."""
    net = planner.planner
    gen = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)
    logs: dict[int, Any] = {}
    out: dict[str, list[np.ndarray]] = {"bev": [], "cands": [], "cls": [], "ego_status": [], "targets": [],
                                        "episode": []}
    bar = _progress(len(index), f"{planner.name}: candidates scored", show)
    for start in range(0, len(index), batch):
        idx = index[start:start + batch]
        samples = [reader[int(i)] for i in idx]
        arrays = {k: np.stack([s[k] for s in samples]) for k in ("camera", "lidar_bev", "ego_status")}
        with torch.inference_mode():
            inputs = prepare_inputs(arrays)
            per = net.encode(inputs, with_aux=False)
            mu = b = has_goal = None
            if planner.guidance is not None:
                g = planner.guidance(inputs, with_aux=False)
                if planner.goal_source == "raw":
                    mu, b = g["raw_goal"].float(), None
                else:
                    mu, b = g["mu"].float(), g["b"].float()
                has_goal = torch.from_numpy((rng.random(len(idx)) >= GOAL_FREE_SHARE).astype(np.float32))
            if both_sets and mu is not None:
                noise = gen.get_state()  # the goal-free set on the same noise, as fast_planner.model.candidate_sets
                logits, traj = net.sample(per, mu, b, torch.ones(len(idx)), gen)
                gen.set_state(noise)
                free_logits, free_traj = net.sample(per, mu, b, torch.zeros(len(idx)), gen)
                logits, traj = torch.cat((logits, free_logits), dim=1), torch.cat((traj, free_traj), dim=1)
            else:
                logits, traj = net.sample(per, mu, b, has_goal, gen)
        cands, cls = traj.float().numpy(), torch.sigmoid(logits).float().numpy()
        if net.cfg.brake_decels:
            braked = [with_braking(c, t, e, net.cfg) for c, t, e in zip(cls, cands, arrays["ego_status"], strict=True)]
            cls, cands = np.stack([c for c, _ in braked]), np.stack([t for _, t in braked])
        for j, sample in enumerate(samples):
            ep = int(sample["episode"])
            if ep not in logs:
                logs[ep] = reader.log(ep)
            scene = scene_from_log(logs[ep], int(sample["step"]))
            res = score_many(scene, cands[j].astype(np.float64))
            out["targets"].append(np.array([[r.dac, r.nc, r.ep] for r in res], np.float32))
            out["episode"].append(np.int32(ep))
        out["bev"].append(per.bev.float().numpy())
        out["cands"].append(cands)
        out["cls"].append(cls)
        out["ego_status"].append(arrays["ego_status"].astype(np.float32))
        if bar is not None:
            bar.update(len(idx))
    if bar is not None:
        bar.close()
    return {k: (np.concatenate(v) if k in ("bev", "cands", "cls", "ego_status") else np.stack(v))
            for k, v in out.items()}


class _RecordingModel:
    """The planner step's model around a DiffusionPlanner: plans as it does and keeps what the head trains on."""

    def __init__(self, planner: DiffusionPlanner, both_sets: bool = False) -> None:
        self.planner = planner
        self.both_sets = both_sets
        self.vocab_id = planner.vocab_id
        self.vocabulary = planner.vocabulary if planner.vocabulary is not None else np.zeros((0, 2))
        self.last: dict[str, Any] | None = None

    def infer(self, sample: dict[str, np.ndarray], mu: np.ndarray | None, b: np.ndarray | None) -> dict[str, Any]:
        if mu is not None and self.planner.goal_source == "raw":
            b = None  # GoalFlow-like: the goal is taken as certain, as DiffusionPlanner.plan does
        out = self.planner.planner.infer(sample, mu, b, seed=0, features=True)
        # one set of n_anchors per state, as at the expert states: with goal_free_modes the goal's set (the
        # goal-free set follows it; the expert states' sets are goal-free for a fifth of the samples); with
        # both_sets the two sets, or the goal-free set twice where no goal reached the planner (a state's
        # candidate count is the same throughout); then the braking copies of those, as at the expert states
        cfg = self.planner.planner.cfg
        a = cfg.n_anchors
        decoded = len(out["candidates"]) // (1 + len(cfg.brake_decels))  # the decoded sets, before their copies
        cands, cls = out["candidates"][:decoded], out["candidate_scores"][:decoded]
        if not (self.both_sets and self.planner.guidance is not None):
            cands, cls = cands[:a], cls[:a]
        elif decoded == a:  # no goal reached the planner: its one goal-free set stands for both
            cands, cls = np.concatenate((cands, cands)), np.concatenate((cls, cls))
        ego_status = np.asarray(sample["ego_status"], np.float32).reshape(-1)
        cls, cands = with_braking(cls, cands, ego_status, cfg)
        self.last = {"bev": out["bev"][0], "cands": cands, "cls": cls, "ego_status": ego_status}
        return out


def closed_states_job(job: dict[str, Any]) -> dict[str, Any]:
    """One closed-loop episode of the planner; its candidates at every visited state, scored after the episode
    against what the traffic did (the same steps the live nodes run: training.evaluate.closed_job)."""
    from runtime.stats import NodeStats
    from schemas.presets import get_preset
    from scoring.scene import FUTURE_FRAMES
    from training.planners import drive_closed_episode, get_planner
    from world.episode import ClosedLoopEpisode

    planner = get_planner(job["planner"], job["checkpoint_dir"], "cpu")  # NAME@head=0: the classifier drives
    spec = get_preset(planner.preset or "tiny").sensors
    ep = ClosedLoopEpisode(job["scenario"], job["seed"], spec, CLOSED_DURATION_S, 1.0, episode=job["index"])
    model = _RecordingModel(planner, bool(job.get("both_sets", False)))
    visited: list[tuple[int, dict[str, Any]]] = []

    def keep(step: int) -> None:
        if model.last is not None:
            visited.append((step, model.last))

    drive_closed_episode(ep, planner, model, NodeStats("score-head"), {}, CLOSED_EVERY_K, "dac", "score-head", keep)
    log = ep.episode_log()
    out: dict[str, list[np.ndarray]] = {"bev": [], "cands": [], "cls": [], "ego_status": [], "targets": []}
    for step, rec in visited:
        if step + FUTURE_FRAMES > log.n_steps:
            continue
        res = score_many(scene_from_log(log, step), rec["cands"].astype(np.float64))
        out["targets"].append(np.array([[r.dac, r.nc, r.ep] for r in res], np.float32))
        for k in ("bev", "cands", "cls", "ego_status"):
            out[k].append(rec[k])
    arrays = {k: np.stack(v) for k, v in out.items()} if out["targets"] else {}
    return {"index": job["index"], "records": [], "arrays": arrays, "off_road": bool(ep.off_road_ticks().any())}


def closed_loop_states(name: str, checkpoint_dir: str | None, seeds: range, scenarios: tuple[str, ...],
                       workers: Any, show: bool, driver: str = "classifier", both_sets: bool = False,
                       variant: str = "") -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """The head's training data from closed-loop rollouts of `name` on `seeds` (train split), driven by its
    classifier or (`driver="head"`) by its current head."""
    from training.jobs import run_jobs
    from world.dataset import plan_episodes

    if driver not in CLOSED_DRIVERS:
        raise ValueError(f"closed-loop driver must be one of {CLOSED_DRIVERS}, got {driver!r}")
    plan = plan_episodes("train", len(seeds), seeds, scenarios)
    row = (f"{name}@head=0" if driver == "classifier" else name) + variant  # variant: e.g. "@brake=3"
    jobs = [{"planner": row, "checkpoint_dir": checkpoint_dir, "index": i, "scenario": s, "seed": int(seed),
             "both_sets": both_sets} for i, (s, seed) in enumerate(plan)]
    results = run_jobs(closed_states_job, jobs, workers, progress=show, desc=f"{name}: closed-loop states")
    parts = [r["arrays"] for r in results if r["arrays"]]
    data = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]} if parts else {}
    if data:
        data["episode"] = np.concatenate([np.full(len(p["targets"]), -1 - r["index"], np.int32)
                                          for r, p in zip([r for r in results if r["arrays"]], parts, strict=True)])
    return data, {"episodes": len(results), "off_road_rate": float(np.mean([r["off_road"] for r in results]))}


def _evaluate(head: CandidateScoreHead, data: dict[str, np.ndarray], idx: np.ndarray) -> dict[str, float]:
    """Per-target accuracy (0.5 threshold; NC as 'no collision'), and the pass rates of the picked candidate."""
    with torch.inference_mode():
        pred = torch.sigmoid(head(torch.from_numpy(data["bev"][idx]), torch.from_numpy(data["cands"][idx]),
                                  torch.from_numpy(data["ego_status"][idx]))).numpy()
    tgt = data["targets"][idx]
    report: dict[str, float] = {}
    for k, name in enumerate(TARGETS):
        if name == "ep":
            report["ep_mae"] = float(np.abs(pred[..., k] - tgt[..., k]).mean())
        else:
            report[f"{name}_accuracy"] = float(((pred[..., k] >= 0.5) == (tgt[..., k] >= 0.75)).mean())
    cls_pick = data["cls"][idx].argmax(axis=1)
    head_pick = np.array([int(np.argmax(head.selection_scores(c, p))) for c, p in zip(data["cls"][idx], pred,
                                                                                       strict=True)])
    rows = np.arange(len(idx))
    for label, pick in (("classifier", cls_pick), ("head", head_pick)):
        chosen = tgt[rows, pick]
        report[f"{label}_pick_dac"] = float(chosen[:, 0].mean())
        report[f"{label}_pick_nc"] = float((chosen[:, 1] >= 1.0).mean())
        report[f"{label}_pick_ep"] = float(chosen[:, 2].mean())
    report["oracle_dac"] = float(tgt[..., 0].max(axis=1).mean())
    return report


def train_head(data: dict[str, np.ndarray], cfg: ScoreHeadConfig, train_idx: np.ndarray, val_idx: np.ndarray,
               epochs: int, batch: int, lr: float, seed: int, show: bool) -> tuple[CandidateScoreHead, dict]:
    torch.manual_seed(seed)
    head = CandidateScoreHead(cfg)
    opt = torch.optim.AdamW(head.parameters(), lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(1, epochs))
    rng = np.random.default_rng(seed)
    tensors = {k: torch.from_numpy(np.ascontiguousarray(data[k])) for k in ("bev", "cands", "ego_status", "targets")}
    history = []
    bar = _progress(epochs, "score head epochs", show)
    for epoch in range(epochs):
        head.train()
        order = rng.permutation(train_idx)
        total, n = 0.0, 0
        for start in range(0, len(order), batch):
            b = torch.from_numpy(order[start:start + batch])
            logits = head(tensors["bev"][b], tensors["cands"][b], tensors["ego_status"][b])
            loss = F.binary_cross_entropy_with_logits(logits, tensors["targets"][b].clamp(0, 1))
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(b)
            n += len(b)
        sched.step()
        head.eval()
        history.append({"epoch": epoch, "train_bce": total / max(n, 1)})
        if bar is not None:
            bar.set_postfix(bce=f"{total / max(n, 1):.4f}")
            bar.update(1)
    if bar is not None:
        bar.close()
    return head.eval(), {"history": history, "val": _evaluate(head, data, val_idx),
                         "train": _evaluate(head, data, train_idx[: len(val_idx) * 2])}


def run(args: argparse.Namespace) -> int:
    name = canonical_name(args.name)
    if args.samples < 10 or args.epochs < 1 or args.batch_size < 1:
        raise ValueError("--samples must be >= 10, --epochs and --batch-size >= 1")
    if not 0.0 < args.val_fraction < 0.5:
        raise ValueError("--val-fraction must be in (0, 0.5)")
    torch.set_num_threads(max(1, int(args.threads)))
    show = not args.no_progress
    # without the head it replaces (which may be stale): the classifier alone proposes
    planner = load_planner_by_name(name, args.checkpoint_dir, "cpu", score_head=False)
    if not isinstance(planner, DiffusionPlanner):
        raise ValueError(f"{name!r} is not a diffusion planner; a score head needs candidates")
    variant = ""
    if args.brake:
        planner.apply_options({"brake": args.brake})  # a one-line error for a bad value, before any work
        variant = f"@brake={args.brake}"
    planner_file = next(p for p in checkpoint_paths(name, args.checkpoint_dir)
                        if checkpoint_info(p)["kind"] == "planner")
    if args.closed_driver == "head":  # checked before any work: a one-line error, not one in every rollout worker
        if not args.closed_seeds:
            raise ValueError("--closed-driver head needs --closed-seeds (the rollouts it drives)")
        if not score_head_path(planner_file).is_file():
            raise ValueError(f"--closed-driver head needs a head beside {planner_file} to drive; train one first "
                             "(the default --closed-driver classifier needs none)")
        load_score_head(score_head_path(planner_file), planner_file)  # and that head must be this planner's
    reader = SampleReader(args.data)
    rng = np.random.default_rng(args.seed)
    index = np.sort(rng.choice(len(reader), size=min(args.samples, len(reader)), replace=False))
    t0 = time.perf_counter()
    data = propose_and_score(planner, reader, index, args.seed, show, both_sets=args.both_sets)
    closed_info: dict[str, Any] = {}
    if args.closed_seeds:
        from world.splits import parse_scenarios, parse_seeds, seed_range

        seeds = parse_seeds(args.closed_seeds)
        train = seed_range("train")
        if seeds.start < train.start or seeds.stop > train.stop:
            raise ValueError(f"--closed-seeds {args.closed_seeds} must lie in the train split "
                             f"{train.start}:{train.stop}")
        closed, closed_info = closed_loop_states(name, args.checkpoint_dir, seeds,
                                                 parse_scenarios(args.closed_scenarios), options_from_args(args), show,
                                                 args.closed_driver, args.both_sets, variant)
        closed_info["driver"] = args.closed_driver
        closed_info["states"] = int(len(closed.get("targets", [])))
        if closed:
            data = {k: np.concatenate([data[k], closed[k]]) for k in data}
    t_score = time.perf_counter() - t0
    episodes = np.unique(data["episode"])
    val_eps = set(rng.choice(episodes, size=max(1, int(round(args.val_fraction * len(episodes)))), replace=False))
    is_val = np.array([e in val_eps for e in data["episode"]])
    train_idx, val_idx = np.flatnonzero(~is_val), np.flatnonzero(is_val)
    pc = planner.planner.cfg.perception
    cfg = ScoreHeadConfig(bev_channels=int(data["bev"].shape[1]), horizon=int(data["cands"].shape[2]),
                          bev_x_range=tuple(pc.bev_x_range), bev_y_range=tuple(pc.bev_y_range))
    head, report = train_head(data, cfg, train_idx, val_idx, args.epochs, args.batch_size, args.lr, args.seed, show)
    out = score_head_path(planner_file)
    payload = checkpoint_payload(SCORE_HEAD_KIND, planner.preset or "tiny", cfg.to_dict(), head,
                                 vocab_id=str(planner.planner.vocab_id or ""), vocabulary=None, anchors=None,
                                 manifest_hash=None, planner_digest=file_digest(planner_file), planner=name,
                                 samples=int(len(index)), both_sets=bool(args.both_sets),
                                 brake_decels=list(planner.planner.cfg.brake_decels))
    write_checkpoint_file(out, payload)
    report.update({"planner": name, "planner_file": str(planner_file), "head_file": str(out),
                   "samples": int(len(index)), "train_samples": int(len(train_idx)), "val_samples": int(len(val_idx)),
                   "closed_loop": closed_info, "score_s": t_score, "wall_s": time.perf_counter() - t0,
                   "target_means": {t: float(data["targets"][..., k].mean()) for k, t in enumerate(TARGETS)}})
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(report, indent=1))
    v = report["val"]
    print(f"{name} score head -> {out}: val DAC acc {v['dac_accuracy']:.3f}, picked DAC {v['classifier_pick_dac']:.3f} "
          f"(classifier) -> {v['head_pick_dac']:.3f} (head), oracle {v['oracle_dac']:.3f}; "
          f"{report['wall_s'] / 60:.1f} min")
    return 0


__all__ = ["DIFFUSION_ROWS", "add_arguments", "propose_and_score", "run", "train_head"]
