"""Ego-frame (x, y) -> BEV grid_sample coordinates, following the fixed raster convention.

Row index runs along x with row 0 = far front (x = x_max); column index runs along y with column 0 = left
(y = y_max). Pixel (r, c) centre is x = x_max - (r + 0.5) * res_x, y = y_max - (c + 0.5) * res_y. Any feature
map that covers the same extent (at any resolution) shares these normalised coordinates.
"""

from __future__ import annotations

import torch
from torch.nn import functional as F


def ego_xy_to_grid(xy: torch.Tensor, x_range: tuple[float, float], y_range: tuple[float, float]) -> torch.Tensor:
    """(..., 2) ego (x, y) metres -> (..., 2) grid_sample (u, v) in [-1, 1] for align_corners=False.

    u (width axis) comes from y: u = -1 at y = y_max (left edge), +1 at y = y_min. v (height axis) comes
    from x: v = -1 at x = x_max (front edge), +1 at x = x_min.
    """
    x_min, x_max = x_range
    y_min, y_max = y_range
    u = 2.0 * (y_max - xy[..., 1]) / (y_max - y_min) - 1.0
    v = 2.0 * (x_max - xy[..., 0]) / (x_max - x_min) - 1.0
    return torch.stack((u, v), dim=-1)


def ego_xy_to_pixel(xy: torch.Tensor, x_range: tuple[float, float], y_range: tuple[float, float],
                    hw: tuple[int, int]) -> tuple[torch.Tensor, torch.Tensor]:
    """(..., 2) ego (x, y) -> integer (row, col) of the raster cell containing the point (may be out of range)."""
    h, w = hw
    res_x = (x_range[1] - x_range[0]) / h
    res_y = (y_range[1] - y_range[0]) / w
    row = torch.floor((x_range[1] - xy[..., 0]) / res_x).long()
    col = torch.floor((y_range[1] - xy[..., 1]) / res_y).long()
    return row, col


def sample_bev(feature: torch.Tensor, xy: torch.Tensor, x_range: tuple[float, float],
               y_range: tuple[float, float]) -> torch.Tensor:
    """Bilinearly sample a BEV map (B, C, H, W) at ego points (B, N, 2) -> (B, N, C); zeros outside the grid."""
    if xy.dim() != 3 or xy.shape[-1] != 2 or xy.shape[0] != feature.shape[0]:
        raise ValueError(f"xy must be (B, N, 2) matching the feature batch, got {tuple(xy.shape)}")
    grid = ego_xy_to_grid(xy, x_range, y_range).unsqueeze(2)  # (B, N, 1, 2)
    out = F.grid_sample(feature, grid.to(feature.dtype), mode="bilinear", padding_mode="zeros", align_corners=False)
    return out.squeeze(3).transpose(1, 2)
