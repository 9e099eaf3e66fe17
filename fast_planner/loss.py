"""Planner losses (DiffusionDrive): per layer, focal classification of the anchor nearest the GT (clean-anchor
distance) and L1 regression of that anchor's trajectory; plus the auxiliary perception losses."""

from __future__ import annotations

import torch
from torch.nn import functional as F

from fast_planner.config import PlannerConfig
from perception.losses import agent_losses, bev_semantic_loss


def focal_loss(logits: torch.Tensor, targets: torch.Tensor, alpha: float = 0.25, gamma: float = 2.0) -> torch.Tensor:
    """Sigmoid focal loss, mean over all elements."""
    p = torch.sigmoid(logits)
    ce = F.binary_cross_entropy_with_logits(logits, targets, reduction="none")
    p_t = p * targets + (1 - p) * (1 - targets)
    a_t = alpha * targets + (1 - alpha) * (1 - targets)
    return (a_t * (1 - p_t) ** gamma * ce).mean()


def positive_anchor(anchors: torch.Tensor, gt_traj: torch.Tensor) -> torch.Tensor:
    """Index of the clean anchor closest (mean L2 over poses) to each GT trajectory: (B,)."""
    d = torch.linalg.norm(anchors[None] - gt_traj[:, None, :, :2], dim=-1).mean(-1)
    return d.argmin(dim=-1)


def trajectory_loss(cfg: PlannerConfig, layers: list[tuple[torch.Tensor, torch.Tensor]], gt_traj: torch.Tensor,
                    anchors: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
    pos = positive_anchor(anchors, gt_traj)
    bsz = gt_traj.shape[0]
    target = F.one_hot(pos, anchors.shape[0]).float()
    l_cls = l_reg = gt_traj.new_zeros(())
    for logits, traj in layers:
        l_cls = l_cls + focal_loss(logits, target)
        l_reg = l_reg + F.l1_loss(traj[torch.arange(bsz), pos], gt_traj)
    total = cfg.w_traj * (cfg.w_cls * l_cls + cfg.w_reg * l_reg)
    return total, {"cls": float(l_cls.detach()), "reg": float(l_reg.detach())}


def planner_loss(cfg: PlannerConfig, out: dict, batch: dict[str, torch.Tensor],
                 anchors: torch.Tensor) -> tuple[torch.Tensor, dict[str, float]]:
    gt = batch["trajectory"].float()
    l_traj, parts = trajectory_loss(cfg, out["layers"], gt, anchors)
    per = out["perception"]
    l_bev = bev_semantic_loss(per.bev_semantic, batch["bev_semantic"])
    l_acls, l_abox = agent_losses(per.agent_states, per.agent_logits, batch["agents"].float(), batch["agents_mask"])
    total = l_traj + cfg.w_bev * l_bev + cfg.w_agent_cls * l_acls + cfg.w_agent_box * l_abox
    with torch.no_grad():
        logits, traj = out["layers"][-1]
        best = traj[torch.arange(gt.shape[0]), logits.argmax(-1)]
        ade = torch.linalg.norm(best[..., :2] - gt[..., :2], dim=-1).mean()
    named = {"loss": total, "traj": l_traj, "bev": l_bev, "agent_cls": l_acls, "agent_box": l_abox, "ade_m": ade}
    parts.update({k: float(v.detach()) for k, v in named.items()})
    return total, parts
