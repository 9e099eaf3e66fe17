"""`mimir viz FILE --out DIR`: BEV pictures in the paper's style from any recording.

Ego-centred and heading-up (x forward drawn upwards, y left drawn leftwards): the drivable area, lane
centrelines, other vehicles, the ego, the diffusion candidates (faint; 40 with a goal), the chosen plan, and the
injected goal as a cross with its Laplace uncertainty as an ellipse of semi-axes 2b (about 86% of the mass per axis).
The road is rebuilt from the episode's (scenario, seed), which is exact because the world is deterministic.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from runtime.recording_read import iter_messages
from schemas.arrays import MessageError
from schemas.codec import decode
from schemas.messages import Episode, Guidance, Plan, Truth
from world.pictures import VizFrame, draw_frame
from world.sim import WorldSim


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
            self._cache[key] = WorldSim(scenario, seed).geometry
        return self._cache[key]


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
