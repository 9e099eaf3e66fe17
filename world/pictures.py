"""BEV pictures in the paper's style of one frame: road, vehicles, candidates, plan, goal and its uncertainty.

Ego-centred and heading-up (x forward drawn upwards, y left drawn leftwards): the drivable area, lane
centrelines, other vehicles, the ego, the 20 diffusion candidates (faint), the chosen plan, and the injected
goal as a cross with its Laplace uncertainty as an ellipse of semi-axes 2b (about 86% of the mass per axis).
Used by `mimir viz` (from a recording) and by the goal-quality ablation (from a dataset).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from schemas.geometry import world_to_ego
from schemas.messages import Guidance, Plan, Truth

MODE_COLOURS = {"fresh": "#d62728", "dac": "#ff7f0e", "linear": "#9467bd", "mlp": "#8c564b", "none": "#7f7f7f"}

@dataclass
class VizFrame:
    episode: int
    scenario: str
    seed: int
    truth: Truth
    plan: Plan
    guidance: Guidance | None



def draw_frame(frame: VizFrame, geometry: Any, path: Path, extent_m: tuple[float, float, float, float]) -> None:
    """One BEV picture. extent = (x_min, x_max, y_min, y_max) in the ego frame."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Ellipse, Polygon

    ego = np.asarray(frame.truth.ego_state[:3], dtype=np.float64)
    x0, x1, y0, y1 = extent_m

    def to_plot(xy_world: np.ndarray) -> np.ndarray:
        e = world_to_ego(np.asarray(xy_world, dtype=np.float64).reshape(-1, 2), ego)
        return np.stack([-e[:, 1], e[:, 0]], axis=1)  # plot x = -y (left is left), plot y = x (forward is up)

    fig, ax = plt.subplots(figsize=(5, 6.5), dpi=110)
    ax.set_facecolor("#f4f4f4")
    if geometry is not None:
        import shapely

        window = shapely.Point(ego[0], ego[1]).buffer(max(abs(x0), x1, abs(y0), y1) * 1.5)
        area = geometry.drivable.intersection(window)
        for poly in getattr(area, "geoms", [area]):
            if poly.is_empty or not hasattr(poly, "exterior"):
                continue
            ax.add_patch(Polygon(to_plot(np.asarray(poly.exterior.coords)), closed=True, fc="#d9d9d9", ec="none"))
            for hole in poly.interiors:
                ax.add_patch(Polygon(to_plot(np.asarray(hole.coords)), closed=True, fc="#f4f4f4", ec="none"))
        for lane in geometry.lanes:
            pts = to_plot(lane.centerline)
            ax.plot(pts[:, 0], pts[:, 1], color="white", lw=0.8, ls=(0, (4, 4)), zorder=1)
    agents = np.asarray(frame.truth.agents)
    for row in agents:
        if not np.isfinite(row).all():
            continue
        ax.add_patch(Polygon(to_plot(_box(row[0], row[1], row[2], row[4], row[5])), closed=True, fc="#4c72b0",
                             ec="#2b4a7a", lw=0.6, zorder=3))
    ax.add_patch(Polygon(to_plot(_box(ego[0], ego[1], ego[2], 5.0, 2.0)), closed=True, fc="#2ca02c", ec="#145214",
                         lw=0.8, zorder=4))
    plan = frame.plan
    if plan.candidates is not None:
        for cand in np.asarray(plan.candidates):
            ax.plot(-cand[:, 1], cand[:, 0], color="#555555", lw=0.6, alpha=0.35, zorder=5)
    colour = MODE_COLOURS.get(plan.guidance_mode, "black")
    poses = np.asarray(plan.poses)
    ax.plot(np.r_[0, -poses[:, 1]], np.r_[0, poses[:, 0]], color=colour, lw=2.2, marker="o", ms=2.5, zorder=6,
            label=f"plan ({plan.guidance_mode}, age {plan.guidance_age_frames})")
    if plan.guidance_mode != "none":
        mu, b = np.asarray(plan.mu), np.asarray(plan.b)
        ax.add_patch(Ellipse((-mu[1], mu[0]), width=4 * b[1], height=4 * b[0], fc=colour, alpha=0.18, ec=colour,
                             lw=1.0, zorder=6))
        ax.plot(-mu[1], mu[0], marker="x", color=colour, ms=10, mew=2.5, zorder=7, label="goal mu, ellipse 2b")
    if frame.guidance is not None and plan.guidance_mode == "fresh":
        raw = np.asarray(frame.guidance.raw_goal)
        ax.plot(-raw[1], raw[0], marker="+", color="black", ms=9, mew=1.5, zorder=7, label="raw goal (scorer)")
    ax.set_xlim(-y1, -y0)
    ax.set_ylim(x0, x1)
    ax.set_aspect("equal")
    ax.set_xlabel("left  <-  y (m)  ->  right")
    ax.set_ylabel("x forward (m)")
    ax.set_title(f"{frame.scenario} seed {frame.seed}  ep {frame.episode}  frame {plan.frame_id}", fontsize=9)
    ax.legend(loc="lower left", fontsize=7, framealpha=0.8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _box(x: float, y: float, h: float, length: float, width: float) -> np.ndarray:
    c, s = np.cos(h), np.sin(h)
    dx = np.array([1, 1, -1, -1]) * length / 2
    dy = np.array([1, -1, -1, 1]) * width / 2
    return np.stack([x + c * dx - s * dy, y + s * dx + c * dy], axis=1)
