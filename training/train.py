"""`mimir train {guidance|planner|baseline NAME}`: training loop with validation, checkpoints and resume.

Data-parallel with torchrun (DDP; gloo on CPU, nccl on GPU): every rank takes a strided share of the same
seeded permutation, so a run is deterministic for a seed and world size. The vocabulary (goal points and
anchors) is clustered once into OUT/vocabulary.npz and its id goes into every checkpoint.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

from fast_planner.config import PlannerConfig
from fast_planner.loss import planner_loss
from fast_planner.model import PLANNER_KIND, PlannerNet
from modelio.checkpoint import load_weights
from perception.encoder import prepare_inputs
from schemas.presets import PRESETS, get_preset
from slow_guidance.config import GuidanceConfig
from slow_guidance.loss import guidance_loss
from slow_guidance.model import GUIDANCE_KIND, GuidanceNet
from training.baselines import BASELINE_NETWORKS, BaselineStep, baseline_kind, build_baseline
from training.checkpoint import load_resume, save_checkpoint
from training.data import SampleSet, load_samples, map_dac_targets, split_by_episode
from training.vocabulary import VOCAB_FILE, Vocabulary, build_vocabulary

# baseline name -> (network, config overrides). cv has nothing to train.
BASELINES: dict[str, tuple[str, dict]] = {
    "diffusiondrive": ("planner", {"guidance": "none"}),  # M0
    "goalflow": ("planner", {"guidance": "deterministic"}),  # M1
    "mimir-gaussian": ("guidance", {"distribution": "gaussian"}),  # M2 (its planner is the M3 planner)
    "mimir": ("planner", {}),  # M3
    "mlp": ("mlp", {}),  # ego-status MLP (training.baselines)
    "transfuser": ("transfuser", {}),  # TransFuser (training.baselines)
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("target", nargs="+", help="guidance | planner | baseline NAME "
                        f"(NAME in {', '.join(sorted(BASELINES))})")
    parser.add_argument("--preset", default="tiny", choices=sorted(PRESETS))
    parser.add_argument("--data", required=True, help="dataset directory (manifest.json + samples)")
    parser.add_argument("--out", required=True, help="output directory for vocabulary and checkpoints")
    parser.add_argument("--epochs", type=int, default=3)
    parser.add_argument("--batch-size", type=int, default=32, help="per process")
    parser.add_argument("--lr", type=float, default=6e-4)
    parser.add_argument("--weight-decay", type=float, default=1e-4)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N")
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads per process (0 = default)")
    parser.add_argument("--val-fraction", type=float, default=0.1)
    parser.add_argument("--max-samples", type=int, default=None, help="use only the first N samples")
    parser.add_argument("--vocab-size", type=int, default=None, help="override the preset's vocabulary size")
    parser.add_argument("--resume", action="store_true", help="continue from OUT/<name>_last.safetensors")
    parser.add_argument("--init", default=None, metavar="CKPT", help="start from this checkpoint's weights (same "
                        "network, config and vocabulary; a fine-tune, e.g. a DAgger round: training.dagger); "
                        "the optimizer and schedule start fresh")
    parser.add_argument("--max-steps", type=int, default=None, help="stop each epoch after N steps (smoke runs)")
    parser.add_argument("--goals", default=None, help="planner: train on this guidance checkpoint's own (mu, b) "
                        "for each sample (precomputed once into OUT/<name>_goals.npz), as Mimir does")
    parser.add_argument("--goal-share", type=float, default=1.0, help="with --goals: share of samples planned "
                        "with the guidance goal (the rest: synthetic GT + Laplace goals)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="config_set",
                        help="override a network config field (repeatable; VALUE as JSON, else a string), e.g. "
                        "--set noise=iid --set pose_embed_scale_m=100: the training-time ablations")
    parser.add_argument("--no-progress", action="store_true")


def parse_target(words: list[str]) -> tuple[str, str, dict]:
    """-> (run name, network 'guidance'|'planner', config overrides)."""
    if words == ["guidance"]:
        return "guidance", "guidance", {}
    if words == ["planner"]:
        return "planner", "planner", {}
    if len(words) == 2 and words[0] == "baseline":
        name = words[1]
        if name == "cv":
            raise ValueError("baseline cv (constant velocity) has no parameters to train")
        if name not in BASELINES:
            raise ValueError(f"unknown baseline {name!r}; choose one of {sorted(BASELINES)} (or cv, untrained)")
        net, overrides = BASELINES[name]
        return f"baseline_{name}", net, dict(overrides)
    raise ValueError(f"bad target {' '.join(words)!r}; expected guidance, planner or baseline NAME")


class GuidanceStep(nn.Module):
    """One training forward of the guidance net, wrapped so DDP sees a plain forward()."""

    def __init__(self, net: GuidanceNet, vocab: torch.Tensor) -> None:
        super().__init__()
        self.net = net
        self.register_buffer("vocab", vocab, persistent=False)

    def forward(self, batch: dict[str, torch.Tensor], gen: torch.Generator) -> tuple[torch.Tensor, dict]:
        net = self.net
        inputs = prepare_inputs(batch, self.vocab.device)
        per = net.encode(inputs)
        out = net.score(per, inputs["ego_status"])
        gt = batch["trajectory"][:, -1, :2].float()
        nearest = net.vocab_xy[torch.cdist(gt, net.vocab_xy).argmin(-1)]
        use_pred = (torch.rand(gt.shape[0], generator=gen) < net.cfg.pred_goal_prob).to(gt.device)
        goal = torch.where(use_pred[:, None], out["raw_goal"].detach(), nearest) if self.training else out["raw_goal"]
        out.update(net.refine(per, goal, inputs["ego_status"]))
        out["perception"] = per
        return guidance_loss(net.cfg, out, batch, self.vocab)


def synthetic_guidance(gt_goal: torch.Tensor, cfg: PlannerConfig, gen: torch.Generator
                       ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Planner training guidance: mu = GT goal + Laplace(0, b) noise with b per axis, and guidance dropout.

    With `goal_b_median` set, 70% of the b are log-normal around the median the trained guidance network
    predicts (the goals the planner meets at inference), the rest log-uniform over goal_noise_b_range, so b keeps
    its meaning from "certain" to "no idea". The planner thereby learns how far to trust each goal."""
    n = gt_goal.shape[0]
    lo, hi = math.log(cfg.goal_noise_b_range[0]), math.log(cfg.goal_noise_b_range[1])
    b = torch.exp(lo + (hi - lo) * torch.rand(n, 2, generator=gen))
    if cfg.goal_b_median is not None:
        typical = torch.tensor(cfg.goal_b_median).log() + 0.6 * torch.randn(n, 2, generator=gen)
        use = torch.rand(n, 1, generator=gen) < 0.7
        b = torch.where(use, typical.exp().clamp(0.1, math.exp(hi)), b)
    u = torch.rand(n, 2, generator=gen) - 0.5
    noise = -b * torch.sign(u) * torch.log1p(-2 * u.abs().clamp(max=0.4999))
    has_goal = (torch.rand(n, generator=gen) >= cfg.guidance_dropout).float()
    dev = gt_goal.device
    return gt_goal + noise.to(dev), b.to(dev), has_goal.to(dev)


ORACLE_B_M = 0.5  # b given with the logged 4 s position in the one-path "oracle" validation


class PlannerStep(nn.Module):
    def __init__(self, net: PlannerNet) -> None:
        super().__init__()
        self.net = net

    def forward(self, batch: dict[str, torch.Tensor], gen: torch.Generator) -> tuple[torch.Tensor, dict]:
        net = self.net
        inputs = prepare_inputs(batch, net.anchors.device)
        gt_goal = batch["trajectory"][:, -1, :2].float()
        mu, b, has_goal = synthetic_guidance(gt_goal, net.cfg, gen)
        if not self.training:
            has_goal = torch.ones_like(has_goal)
        elif "goal_mu" in batch and net.cfg.guidance_goal_share > 0:
            use = (torch.rand(mu.shape[0], generator=gen) < net.cfg.guidance_goal_share).to(mu.device)[:, None]
            mu = torch.where(use, batch["goal_mu"].float(), mu)
            b = torch.where(use, batch["goal_b"].float(), b)
        if net.cfg.guidance == "none":
            mu = b = has_goal = None
        out = net.forward_train(inputs, mu, b, has_goal, generator=gen)
        loss, parts = planner_loss(net.cfg, out, batch, net.anchors)
        if not self.training:
            guided = (batch["goal_mu"].float(), batch["goal_b"].float()) if "goal_mu" in batch else None
            parts.update(one_path_ade(net, out["perception"], batch["trajectory"].float(), mu, b, guided))
        return loss, parts


@torch.no_grad()
def one_path_ade(net: PlannerNet, per, gt: torch.Tensor, mu: torch.Tensor | None,  # noqa: ANN001 - PerceptionOutput
                 b: torch.Tensor | None, guided: tuple[torch.Tensor, torch.Tensor] | None = None
                 ) -> dict[str, float]:
    """ADE and FDE of the inference path (`sample`, fixed noise seed) goal-free, with the oracle goal (the logged 4 s
    position, b = ORACLE_B_M), with the synthetic training goal and, when known, the guidance network's goal:
    one path, so they compare."""
    parts: dict[str, float] = {}

    def errors(name: str, m: torch.Tensor | None, s: torch.Tensor | None) -> None:
        logits, traj = net.sample(per, m, s, generator=torch.Generator().manual_seed(0))
        best = traj[torch.arange(gt.shape[0]), logits.argmax(-1)]
        d = torch.linalg.norm(best[..., :2] - gt[..., :2], dim=-1)
        parts[f"ade_{name}_m"], parts[f"fde_{name}_m"] = float(d.mean()), float(d[:, -1].mean())

    errors("none", None, None)
    if net.cfg.guidance != "none":
        errors("oracle", gt[:, -1, :2], torch.full_like(gt[:, -1, :2], ORACLE_B_M))
        errors("goal", mu, b)
        if guided is not None:
            errors("guidance", *guided)
    return parts


@torch.no_grad()
def guidance_goals(samples: SampleSet, path: Path, preset: str, vocab_id: str, device: torch.device,
                   cache: Path, show: bool, batch: int = 64) -> dict[str, np.ndarray]:
    """The trained guidance network's (mu, b) on every sample, cached by dataset and checkpoint."""
    import hashlib

    from slow_guidance.model import load_guidance

    key = f"{samples.manifest_hash}-{hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]}"
    if cache.exists():
        with np.load(cache) as z:
            if str(z["key"]) == key:
                return {"goal_mu": z["goal_mu"], "goal_b": z["goal_b"]}
    net = load_guidance(path, preset=preset, vocab_id=vocab_id, device=device)
    mus, bs = [], []
    bar = _progress((len(samples) + batch - 1) // batch, f"guidance goals from {path}", show)
    for start in range(0, len(samples), batch):
        idx = np.arange(start, min(start + batch, len(samples)))
        out = net(prepare_inputs(samples.batch(idx, device), device), with_aux=False)
        mus.append(out["mu"].float().cpu().numpy())
        bs.append(out["b"].float().cpu().numpy())
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    goals = {"goal_mu": np.concatenate(mus).astype(np.float32), "goal_b": np.concatenate(bs).astype(np.float32)}
    np.savez(cache, key=key, **goals)
    return goals


def _dist_info() -> tuple[int, int]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    return rank, world


def _vocabulary(out_dir: Path, train: SampleSet, vocab_size: int, n_anchors: int, seed: int, rank: int,
                world: int) -> Vocabulary:
    path = out_dir / VOCAB_FILE
    if rank == 0 and not path.exists():
        build_vocabulary(train.arrays["trajectory"], vocab_size, n_anchors, seed).save(path)
    if world > 1:
        dist.barrier()
    voc = Vocabulary.load(path)
    if voc.goals.shape[0] != vocab_size:
        raise ValueError(f"{path} has {voc.goals.shape[0]} goal points, this run wants {vocab_size}; "
                         "use another --out or the matching --vocab-size")
    return voc


def parse_config_set(pairs: list[str], network: str) -> dict[str, object]:
    """`--set KEY=VALUE` pairs -> config overrides; KEY must be a field of the network's config (one-line error)."""
    cls = {"guidance": GuidanceConfig, "planner": PlannerConfig}.get(network)
    known = {f.name for f in dataclasses.fields(cls)} if cls else None
    out: dict[str, object] = {}
    for pair in pairs:
        key, sep, raw = pair.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ValueError(f"--set wants KEY=VALUE, got {pair!r}")
        if known is not None and key not in known:
            raise ValueError(f"--set {key}: not a {cls.__name__} field (fields: {', '.join(sorted(known))})")
        try:
            value: object = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        out[key] = tuple(value) if isinstance(value, list) else value
    return out


def run(args: argparse.Namespace) -> int:
    name, network, overrides = parse_target(list(args.target))
    overrides.update(parse_config_set(getattr(args, "config_set", []), network))
    if args.epochs < 1 or args.batch_size < 1:
        raise ValueError("--epochs and --batch-size must be >= 1")
    rank, world = _dist_info()
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError("--device cuda requested but CUDA is not available")
    if world > 1:
        if device.type == "cuda":
            device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
            torch.cuda.set_device(device)
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    try:
        return _train(args, name, network, overrides, rank, world, device)
    finally:
        if world > 1 and dist.is_initialized():
            dist.destroy_process_group()


def build_step(network: str, preset: Any, voc: Vocabulary, overrides: dict
               ) -> tuple[Any, nn.Module, nn.Module, str, str]:
    """(config, network, its training step module, checkpoint kind, key validation metric) of guidance, planner
    or a baseline: what `mimir train` and NAVSIM's run_training (training.navsim_training) both train."""
    if network == "guidance":
        cfg: Any = GuidanceConfig.from_preset(preset, vocab_size=int(voc.goals.shape[0]), **overrides)
        net: nn.Module = GuidanceNet(cfg, voc.goals, voc.vocab_id)
        return cfg, net, GuidanceStep(net, torch.from_numpy(voc.goals)), GUIDANCE_KIND, "goal_err_m"
    if network in BASELINE_NETWORKS:
        cfg, net = build_baseline(network, preset, overrides)
        return cfg, net, BaselineStep(net), baseline_kind(network), "ade_m"  # type: ignore[arg-type]
    cfg = PlannerConfig.from_preset(preset, **overrides)
    net = PlannerNet(cfg, voc.anchors, voc.vocab_id)
    return cfg, net, PlannerStep(net), PLANNER_KIND, "ade_m"


def init_weights(net: nn.Module, config: dict[str, Any], path: Path, kind: str, preset: str, vocab_id: str) -> None:
    """Load `path`'s weights into `net` for a fine-tune; a checkpoint of another kind, preset, vocabulary or
    config (keys both have that differ) is one ValueError line."""
    ck = load_resume(path, kind, preset, vocab_id)
    theirs = json.loads(json.dumps(ck.get("config") or {}))
    ours = json.loads(json.dumps(config))
    differ = sorted(k for k in ours if k in theirs and theirs[k] != ours[k])
    if differ:
        shown = ", ".join(f"{k}={theirs[k]!r} there, {ours[k]!r} here" for k in differ[:4])
        raise ValueError(f"--init {path}: trained with another config ({shown}); use the same --set options")
    load_weights(net, ck, path)


def _train(args: argparse.Namespace, name: str, network: str, overrides: dict, rank: int, world: int,
           device: torch.device) -> int:
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)
    preset = get_preset(args.preset)
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)
    samples = load_samples(args.data, preset, args.max_samples)
    vocab_size = args.vocab_size or preset.vocab_size
    voc = _vocabulary(out_dir, split_by_episode(samples, args.val_fraction, args.seed)[0], vocab_size,
                      preset.n_anchors, args.seed, rank, world)
    if args.goals:
        if network != "planner" or overrides.get("guidance") == "none":
            raise ValueError("--goals applies to a goal-conditioned planner (planner, baseline mimir or goalflow)")
        if not 0 < args.goal_share <= 1:
            raise ValueError("--goal-share must be in (0, 1]")
        overrides["guidance_goal_share"] = args.goal_share
        samples.arrays.update(guidance_goals(samples, Path(args.goals), preset.name, voc.vocab_id, device,
                                             out_dir / f"{name}_goals.npz", rank == 0 and not args.no_progress))
    if network == "guidance" and overrides.get("dac_target") == "map":
        samples.arrays["vocab_on_road"] = map_dac_targets(args.data, voc.goals, args.max_samples)
        if rank == 0:
            print(f"{name}: exact DAC targets from the episode logs, {samples.arrays['vocab_on_road'].mean():.3f} "
                  "of the vocabulary's footprints on the road", flush=True)
    train, val = split_by_episode(samples, args.val_fraction, args.seed)
    cfg, net, step, kind, key_metric = build_step(network, preset, voc, overrides)
    from datasources.openscene import mask_map_losses

    masked = mask_map_losses(cfg, args.data)  # data without a map target (OpenScene without nuPlan maps)
    if masked and rank == 0:
        print(f"{name}: {args.data} has no BEV map target: map-head losses masked ({', '.join(masked)} = 0)",
              flush=True)
    if args.init:
        init_weights(net, cfg.to_dict(), Path(args.init), kind, preset.name, voc.vocab_id)
    step.to(device)
    opt = torch.optim.AdamW(net.parameters(), lr=args.lr, weight_decay=args.weight_decay)
    per_rank = len(train) // world
    batch = min(args.batch_size, max(per_rank, 1))
    steps_per_epoch = max(per_rank // batch, 1)
    if args.max_steps:
        steps_per_epoch = min(steps_per_epoch, args.max_steps)
    total = steps_per_epoch * args.epochs
    warm = max(1, min(100, total // 20))
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: min(1.0, (s + 1) / warm) * (0.02 + 0.98 * 0.5 * (1 + math.cos(math.pi * min(s / total, 1)))))
    start_epoch, best = 0, math.inf
    last_path, best_path = out_dir / f"{name}_last.safetensors", out_dir / f"{name}.safetensors"
    if args.resume and last_path.exists():
        ck = load_resume(last_path, kind, preset.name, voc.vocab_id)
        if ck["config"] != cfg.to_dict():
            raise ValueError(f"{last_path} was trained with another config; use a fresh --out")
        net.load_state_dict(ck["state_dict"])
        opt.load_state_dict(ck["optimizer"])
        sched.load_state_dict(ck["scheduler"])
        start_epoch, best = int(ck["epoch"]), float(ck["metrics"].get("best", math.inf))
    model: nn.Module = step
    if world > 1:
        model = nn.parallel.DistributedDataParallel(step, device_ids=[device.index] if device.type == "cuda"
                                                    else None, find_unused_parameters=True)
    gen = torch.Generator().manual_seed(args.seed * 1000 + rank)
    show = rank == 0 and not args.no_progress
    for epoch in range(start_epoch, args.epochs):
        gen.manual_seed(args.seed * 1000 + rank + 7919 * epoch)
        perm = np.random.default_rng(args.seed + epoch).permutation(len(train))[: per_rank * world]
        mine = perm[rank::world]
        model.train()
        running: dict[str, float] = {}
        t0 = time.perf_counter()
        bar = _progress(steps_per_epoch, f"{name} epoch {epoch + 1}/{args.epochs}", show)
        for i in range(steps_per_epoch):
            b = train.batch(mine[i * batch:(i + 1) * batch], device)
            loss, parts = model(b, gen)
            if not torch.isfinite(loss):
                raise ValueError(f"non-finite loss at epoch {epoch + 1} step {i}: {parts}")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            torch.nn.utils.clip_grad_norm_(net.parameters(), 10.0)
            opt.step()
            sched.step()
            for k, v in parts.items():
                running[k] = v if k not in running else 0.9 * running[k] + 0.1 * v
            if bar is not None:
                bar.set_postfix({k: f"{running[k]:.3g}" for k in ("loss", key_metric) if k in running})
                bar.update(1)
        if bar is not None:
            bar.close()
        train_sps = steps_per_epoch * batch * world / max(time.perf_counter() - t0, 1e-9)
        metrics = _validate(step, val, batch, device, gen) if rank == 0 else {}
        if rank == 0:
            metrics["train_samples_per_s"] = train_sps
            improved = metrics.get("loss", math.inf) < best
            best = min(best, metrics.get("loss", math.inf))
            metrics["best"] = best
            common = dict(kind=kind, preset=preset.name, config=cfg.to_dict(), model=net, vocab_id=voc.vocab_id,
                          vocabulary=voc.goals, anchors=voc.anchors, manifest_hash=samples.manifest_hash,
                          epoch=epoch + 1, metrics=metrics)
            save_checkpoint(last_path, optimizer=opt, scheduler=sched, **common)
            if improved:
                save_checkpoint(best_path, **common)
            print(f"{name} epoch {epoch + 1}: " + " ".join(f"{k}={v:.4g}" for k, v in metrics.items()), flush=True)
        if world > 1:
            dist.barrier()
    return 0


@torch.no_grad()
def _validate(step: nn.Module, val: SampleSet, batch: int, device: torch.device,
              gen: torch.Generator) -> dict[str, float]:
    step.eval()
    sums: dict[str, float] = {}
    n = 0
    for start in range(0, len(val), batch):
        idx = np.arange(start, min(start + batch, len(val)))
        _, parts = step(val.batch(idx, device), gen)
        for k, v in parts.items():
            sums[k] = sums.get(k, 0.0) + v * len(idx)
        n += len(idx)
    step.train()
    return {f"val_{k}" if k != "loss" else "loss": v / max(n, 1) for k, v in sums.items()}


def _progress(total: int, desc: str, show: bool):  # noqa: ANN202 - tqdm or None
    if not show:
        return None
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, dynamic_ncols=True, leave=True)
