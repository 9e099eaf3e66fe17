"""Guidance losses: soft-CE distance score, BCE DAC score, Laplace (or Gaussian) NLL, Gamma heads, aux losses."""

from __future__ import annotations

import math

import torch
from torch.nn import functional as F

from perception.losses import agent_losses, bev_semantic_loss
from perception.sampling import ego_xy_to_pixel
from schemas.world_types import EGO_LENGTH_M, EGO_WIDTH_M
from slow_guidance.config import GuidanceConfig

POSE_DT_S = 0.5


def laplace_nll(target: torch.Tensor, mu: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Paper eq.: sum over x, y of log(2 b_i) + |v_i - mu_i| / b_i; mean over the batch."""
    b = b.clamp_min(1e-6)
    return (torch.log(2.0 * b) + torch.abs(target - mu) / b).sum(-1).mean()


def gaussian_nll(target: torch.Tensor, mu: torch.Tensor, sigma: torch.Tensor) -> torch.Tensor:
    """Ablation M2: sum over x, y of log(sqrt(2 pi) sigma) + (v - mu)^2 / (2 sigma^2); mean over the batch."""
    sigma = sigma.clamp_min(1e-6)
    return (0.5 * math.log(2 * math.pi) + torch.log(sigma) + (target - mu) ** 2 / (2 * sigma**2)).sum(-1).mean()


def distance_targets(vocab_xy: torch.Tensor, goal_xy: torch.Tensor) -> torch.Tensor:
    """softmax_i(-||g_i - g_gt||^2) over the vocabulary: (B, K)."""
    return F.softmax(-torch.cdist(goal_xy, vocab_xy) ** 2, dim=-1)


def footprint_points(vocab: torch.Tensor) -> torch.Tensor:
    """The ego footprint (centre + 4 corners, heading from the vocabulary when it has one) placed at each
    vocabulary point: (K, 5, 2) in the ego frame. Both kinds of DAC target test these points."""
    k = vocab.shape[0]
    heading = vocab[:, 2] if vocab.shape[1] > 2 else torch.zeros(k, device=vocab.device, dtype=vocab.dtype)
    hl, hw = EGO_LENGTH_M / 2, EGO_WIDTH_M / 2
    local = torch.tensor([[0, 0], [hl, hw], [hl, -hw], [-hl, hw], [-hl, -hw]], device=vocab.device,
                         dtype=vocab.dtype)
    c, s = torch.cos(heading)[:, None], torch.sin(heading)[:, None]
    return torch.stack((vocab[:, None, 0] + c * local[:, 0] - s * local[:, 1],
                        vocab[:, None, 1] + s * local[:, 0] + c * local[:, 1]), dim=-1)


def dac_targets(vocab: torch.Tensor, bev_semantic: torch.Tensor, x_range: tuple[float, float],
                y_range: tuple[float, float]) -> torch.Tensor:
    """1 where the ego footprint (`footprint_points`) placed at the candidate lies on non-background BEV
    cells, else 0 (also outside the grid). (B, K) float. The raster's cells are coarse (2 m in the tiny
    preset), so a point up to a cell off the road can count as on it: `dac_target = "map"` trains on the
    world's exact map test instead (training.data.map_dac_targets)."""
    k = vocab.shape[0]
    pts = footprint_points(vocab)
    h, w = bev_semantic.shape[-2:]
    row, col = ego_xy_to_pixel(pts, x_range, y_range, (h, w))
    inside = (row >= 0) & (row < h) & (col >= 0) & (col < w)
    flat = (row.clamp(0, h - 1) * w + col.clamp(0, w - 1)).reshape(-1)
    cls = bev_semantic.reshape(bev_semantic.shape[0], -1)[:, flat].reshape(-1, k, 5)
    ok = (cls > 0) & inside[None]
    return ok.all(dim=-1).float()


def next_goal_target(trajectory: torch.Tensor) -> torch.Tensor:
    """Target for Gamma1: the 4 s goal seen from the next frame = the GT trajectory extended by 0.5 s with
    constant acceleration from its last three poses (the released cal_9th_point), in the current ego frame."""
    p6, p7, p8 = trajectory[:, -3, :2], trajectory[:, -2, :2], trajectory[:, -1, :2]
    v = (p8 - p7) / POSE_DT_S
    a = (p8 - 2 * p7 + p6) / POSE_DT_S**2
    return p8 + v * POSE_DT_S + 0.5 * a * POSE_DT_S**2


def guidance_loss(cfg: GuidanceConfig, out: dict, batch: dict[str, torch.Tensor],
                  vocab: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
    """Total weighted loss and its parts. batch needs trajectory, bev_semantic, agents, agents_mask."""
    gt_goal = batch["trajectory"][:, -1, :2].float()
    pc = cfg.perception
    nll = laplace_nll if cfg.distribution == "laplace" else gaussian_nll
    if cfg.dac_target == "map":
        if "vocab_on_road" not in batch:
            raise ValueError("dac_target 'map' needs the exact targets (training.data.map_dac_targets) in the batch")
        y_dac = batch["vocab_on_road"].float()
    else:
        y_dac = dac_targets(vocab, batch["bev_semantic"], pc.bev_x_range, pc.bev_y_range)
    y_dis = distance_targets(vocab[:, :2], gt_goal)
    l_dis = -(y_dis * F.log_softmax(out["dis_logits"], dim=-1)).sum(-1).mean()
    l_dac = F.binary_cross_entropy_with_logits(out["dac_logits"], y_dac)
    l_unc = sum(nll(gt_goal, mu, b) for mu, b in zip(out["mu_layers"], out["b_layers"], strict=True))
    nxt = next_goal_target(batch["trajectory"].float())
    l_next = F.l1_loss(out["mu_next"], nxt) + nll(nxt, out["mu_next"].detach(), out["b_next"])
    per = out["perception"]
    l_bev = bev_semantic_loss(per.bev_semantic, batch["bev_semantic"])
    l_acls, l_abox = agent_losses(per.agent_states, per.agent_logits, batch["agents"].float(), batch["agents_mask"])
    total = (cfg.w_dis * l_dis + cfg.w_dac * l_dac + cfg.w_unc * l_unc + cfg.w_next * l_next + cfg.w_bev * l_bev
             + cfg.w_agent_cls * l_acls + cfg.w_agent_box * l_abox)
    with torch.no_grad():
        goal_err = torch.linalg.norm(out["mu"] - gt_goal, dim=-1).mean()
    named = {"loss": total, "dis": l_dis, "dac": l_dac, "unc": l_unc, "next": l_next, "bev": l_bev,
             "agent_cls": l_acls, "agent_box": l_abox, "goal_err_m": goal_err}
    parts = {k: float(v.detach()) for k, v in named.items()}
    return total, parts
