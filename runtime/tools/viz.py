"""`mimir viz FILE --out DIR`: BEV pictures in the paper's style from any recording.

Ego-centred and heading-up (x forward drawn upwards, y left drawn leftwards): the drivable area, lane
centrelines, other vehicles, the ego, the 20 diffusion candidates (faint), the chosen plan, and the injected
goal as a cross with its Laplace uncertainty as an ellipse of semi-axes 2b (about 86% of the mass per axis).
The road is rebuilt from the episode's (scenario, seed), which is exact because the world is deterministic.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from runtime.recording import iter_messages
from schemas.arrays import MessageError
from schemas.codec import decode
from schemas.geometry import world_to_ego
from schemas.messages import Episode, Guidance, Plan, Truth

MODE_COLOURS = {"fresh": "#d62728", "dac": "#ff7f0e", "linear": "#9467bd", "mlp": "#8c564b", "none": "#7f7f7f"}


@dataclass
class VizFrame:
    episode: int
    scenario: str
    seed: int
    truth: Truth
    plan: Plan
    guidance: Guidance | None


def frames_of_recording(path: str | Path) -> Iterator[VizFrame]:
    """Join truth, plan and guidance of each frame (by episode and frame id) in recording order."""
    episodes: dict[int, tuple[str, int]] = {}
    truth: dict[tuple[int, int], Truth] = {}
    guidance: dict[int, Guidance] = {}
    current = 0
    for topic, _log_ns, _pub_ns, payload in iter_messages(path):
        suffix = topic.split("/", 2)[-1]
        try:
            if suffix == "episode":
                ep = decode(payload, Episode)
                if ep.event == "start":
                    episodes[ep.episode] = (ep.scenario, ep.seed)
                    current = ep.episode
                    guidance.clear()
            elif suffix == "truth":
                t = decode(payload, Truth)
                truth[(t.episode, t.frame_id)] = t
            elif suffix == "guidance":
                g = decode(payload, Guidance)
                guidance[g.frame_id] = g
            elif suffix == "plan":
                p = decode(payload, Plan)
                t = truth.pop((current, p.frame_id), None)
                if t is None or current not in episodes:
                    continue
                scenario, seed = episodes[current]
                yield VizFrame(current, scenario, seed, t, p, guidance.get(p.guidance_frame))
        except MessageError:
            continue  # a bad message in a recording is skipped, like the nodes do


class RoadCache:
    """Road geometry per (scenario, seed), rebuilt once from the deterministic world."""

    def __init__(self) -> None:
        self._cache: dict[tuple[str, int], Any] = {}

    def get(self, scenario: str, seed: int) -> Any:
        key = (scenario, seed)
        if key not in self._cache:
            from world.sim import WorldSim

            self._cache[key] = WorldSim(scenario, seed).geometry
        return self._cache[key]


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


def render_recording(path: str | Path, out_dir: str | Path, every: int = 10, max_pictures: int = 24,
                     extent_m: tuple[float, float, float, float] = (-16.0, 112.0, -40.0, 40.0)) -> list[Path]:
    """Pictures of every `every`-th plan (at most `max_pictures`), named <scenario>_ep<E>_f<frame>.png."""
    if every <= 0 or max_pictures <= 0:
        raise ValueError("--every and --max must be > 0")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    roads = RoadCache()
    written: list[Path] = []
    for frame in frames_of_recording(path):
        if frame.plan.frame_id % every != 0:
            continue
        target = out / f"{frame.scenario}_ep{frame.episode}_f{frame.plan.frame_id:03d}.png"
        draw_frame(frame, roads.get(frame.scenario, frame.seed), target, extent_m)
        written.append(target)
        if len(written) >= max_pictures:
            break
    return written


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", help="an MCAP recording (file, split base name or directory)")
    parser.add_argument("--out", required=True, help="directory for the PNG pictures")
    parser.add_argument("--every", type=int, default=10, help="one picture every N frames")
    parser.add_argument("--max", type=int, default=24, dest="max_pictures", help="at most this many pictures")


def run(args: argparse.Namespace) -> int:
    written = render_recording(args.file, args.out, args.every, args.max_pictures)
    if not written:
        print(f"mimir viz: no frame with truth and plan in {args.file}", file=sys.stderr)
        return 1
    print(f"wrote {len(written)} pictures to {args.out}")
    return 0
