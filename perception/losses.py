"""Auxiliary perception losses (as TransFuser): Hungarian-matched agent boxes and BEV semantic cross-entropy."""

from __future__ import annotations

import torch
from scipy.optimize import linear_sum_assignment
from torch.nn import functional as F

BOX_XY_SCALE_M = 16.0  # box centre L1 is taken in units of 16 m so it is comparable with heading / size terms


def agent_losses(states: torch.Tensor, logits: torch.Tensor, gt: torch.Tensor,
                 gt_mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Hungarian matching (cost 10 * BCE + L1 on xy) per sample; returns (class BCE, box L1).

    states (B,A,5), logits (B,A), gt (B,G,5), gt_mask (B,G) bool.
    """
    b, a = logits.shape
    labels = torch.zeros_like(logits)
    matched_pred, matched_gt = [], []
    with torch.no_grad():
        prob = torch.sigmoid(logits).clamp(1e-6, 1 - 1e-6)
        cost_cls = -torch.log(prob)  # cost of calling a prediction positive
        for i in range(b):
            valid = torch.nonzero(gt_mask[i], as_tuple=False).squeeze(1)
            if valid.numel() == 0:
                continue
            xy_cost = torch.cdist(states[i, :, :2] / BOX_XY_SCALE_M, gt[i, valid, :2] / BOX_XY_SCALE_M, p=1)
            cost = 10.0 * cost_cls[i][:, None] + xy_cost
            rows, cols = linear_sum_assignment(cost.cpu().numpy())
            rows_t = torch.as_tensor(rows, device=logits.device)
            labels[i, rows_t] = 1.0
            matched_pred.append(i * a + rows_t)
            matched_gt.append(valid[torch.as_tensor(cols, device=logits.device)] + i * gt.shape[1])
    cls_loss = F.binary_cross_entropy_with_logits(logits, labels)
    if not matched_pred:
        return cls_loss, states.sum() * 0.0
    pred = states.reshape(-1, 5)[torch.cat(matched_pred)]
    tgt = gt.reshape(-1, 5)[torch.cat(matched_gt)]
    scale = torch.tensor([BOX_XY_SCALE_M, BOX_XY_SCALE_M, 1.0, 1.0, 1.0], device=states.device)
    box_loss = (torch.abs(pred - tgt) / scale).sum(-1).sum() / max(int(gt_mask.sum()), 1)
    return cls_loss, box_loss


def bev_semantic_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Cross-entropy over BEV classes; logits (B,C,H,W), target (B,H,W) integer class ids."""
    return F.cross_entropy(logits, target.long())


