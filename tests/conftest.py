"""The shared fixtures of the suite, and how its tests are told apart.

Layers (markers, set here from the table below, so `pytest -m unit` / `-m integration` / `-m e2e` select them):
- `unit`: one module or function in process, no sockets, no child processes (the default);
- `integration`: real OS processes and/or zenoh sessions on loopback (a node, the supervisor, two processes);
- `e2e`: the whole stack (world, guidance, planner, recorder) as processes, as a user runs it.
`slow` stays orthogonal (not run by default).

Fixtures: `frame_factory` (the one synthetic sensor-frame factory, mimir.standins.synthetic_frame),
`fake_checkpoints` (untrained, well-formed checkpoints of every learned planner, once per session),
`one_thread` (torch on one thread: the machine is shared). Helpers shared by several test modules: the synthetic
roads and logs of the scoring tests (`straight_road`, `curved_road`, `straight_log`, `curved_log`; no
highway-env), `write_fake_checkpoints`, `json5_load`.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import shapely
import torch
import zenoh

from fast_planner.config import PlannerConfig
from fast_planner.model import PLANNER_KIND, PlannerNet
from mimir.standins import synthetic_frame
from schemas.messages import SensorFrame
from schemas.presets import get_preset
from schemas.world_types import AGENT_FIELDS, EGO_FIELDS, EpisodeLog, Lane, RoadGeometry
from slow_guidance.config import GuidanceConfig
from slow_guidance.model import GUIDANCE_KIND, GuidanceNet
from training.baselines import baseline_kind, build_baseline
from training.checkpoint import save_checkpoint
from training.data import make_fake_arrays
from training.vocabulary import build_vocabulary

PRESET = get_preset("tiny")
VOCAB = 32

INTEGRATION = {
    "test_bench", "test_fuzz_live", "test_launcher_supervisor", "test_node", "test_overload", "test_recorder_node",
    "test_recording_crash", "test_runtime_integration", "test_training_loop", "test_workers",
}
E2E = {"test_demo", "test_faults", "test_security"}


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        module = item.module.__name__.rsplit(".", 1)[-1] if item.module else ""
        layer = "e2e" if module in E2E else "integration" if module in INTEGRATION else "unit"
        item.add_marker(getattr(pytest.mark, layer))


@pytest.fixture
def one_thread() -> None:
    torch.set_num_threads(1)


@pytest.fixture
def frame_factory() -> Callable[..., SensorFrame]:
    """synthetic_frame(n, dt_s=0.5, episode=0, *, stamp_s=None, camera=None, lidar_bev=None, scenario=...)."""
    return synthetic_frame


def write_fake_checkpoints(root: Path) -> Path:
    """Untrained but well-formed checkpoints of every learned planner (one shared vocabulary)."""
    torch.manual_seed(0)
    arrays = make_fake_arrays(64, PRESET, seed=1)
    voc = build_vocabulary(arrays["trajectory"], VOCAB, PRESET.n_anchors, seed=0)
    common = dict(preset=PRESET.name, vocab_id=voc.vocab_id, vocabulary=voc.goals, anchors=voc.anchors,
                  manifest_hash=None)

    def guidance(fname: str, **over: object) -> None:
        cfg = GuidanceConfig.from_preset(PRESET, vocab_size=VOCAB, **over)
        save_checkpoint(root / fname, kind=GUIDANCE_KIND, config=cfg.to_dict(),
                        model=GuidanceNet(cfg, voc.goals, voc.vocab_id), **common)

    def planner(fname: str, **over: object) -> None:
        cfg = PlannerConfig.from_preset(PRESET, **over)
        save_checkpoint(root / fname, kind=PLANNER_KIND, config=cfg.to_dict(),
                        model=PlannerNet(cfg, voc.anchors, voc.vocab_id), **common)

    guidance("guidance.safetensors")
    guidance("baseline_mimir-gaussian.safetensors", distribution="gaussian")
    planner("planner.safetensors")
    planner("baseline_diffusiondrive.safetensors", guidance="none")
    planner("baseline_goalflow.safetensors", guidance="deterministic")
    for name in ("mlp", "transfuser"):
        cfg, net = build_baseline(name, PRESET)
        save_checkpoint(root / f"baseline_{name}.safetensors", kind=baseline_kind(name), config=cfg.to_dict(),
                        model=net, **common)
    return root


@pytest.fixture(scope="session")
def fake_checkpoints(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One set of fake checkpoints for the whole session (evaluation, ablation and planner tests share it)."""
    return write_fake_checkpoints(tmp_path_factory.mktemp("fake_checkpoints"))


def json5_load(path: Path) -> dict:
    """Our json5 files use only comments, unquoted keys and trailing commas: zenoh parses them for us."""
    cfg = zenoh.Config.from_file(str(path))
    keys = ("mode", "scouting", "listen", "connect", "transport", "adminspace", "access_control")
    out = {}
    for k in keys:
        try:
            out[k] = json.loads(cfg.get_json(k))
        except Exception:  # noqa: BLE001 - a key the file does not set
            continue
    return out


# --- synthetic roads and logs for the scoring tests ---------------------------------------------------------
LANE_W = 4.0
DT = 0.1
GAP_AT_S = 2.0  # the lead is `lead_gap` ahead at this time (step 20, where the tests score)


def straight_road(n_lanes: int = 3, length: float = 1200.0) -> RoadGeometry:
    """One-way road along +x; lane i is centred at y = -4 i (lane 0 leftmost), two edges a:b then b:c."""
    lanes = []
    half = length / 2
    for i in range(n_lanes):
        y = -LANE_W * i
        xs1 = np.arange(-100.0, half + 1e-9, 1.0)
        xs2 = np.arange(half, length + 1e-9, 1.0)
        lanes.append(Lane(f"a:b:{i}", np.stack([xs1, np.full_like(xs1, y)], 1), LANE_W, [f"b:c:{i}"], 30.0))
        lanes.append(Lane(f"b:c:{i}", np.stack([xs2, np.full_like(xs2, y)], 1), LANE_W, [], 30.0))
    strips = [shapely.LineString(ln.centerline).buffer(LANE_W / 2, cap_style="flat") for ln in lanes]
    drivable = shapely.unary_union(strips)
    top, bottom = LANE_W / 2, -LANE_W * (n_lanes - 0.5)
    edges = [np.array([[-100.0, top], [length, top]]), np.array([[-100.0, bottom], [length, bottom]])]
    return RoadGeometry(lanes=lanes, drivable=drivable, boundaries=edges)


def curved_road(radius: float = 80.0) -> RoadGeometry:
    """One lane: 100 m straight, then a left quarter circle of `radius`, then straight north."""
    s1 = np.stack([np.arange(-100.0, 0.0, 1.0), np.zeros(100)], 1)
    th = np.linspace(0, np.pi / 2, int(radius * np.pi / 2) + 1)
    arc = np.stack([radius * np.sin(th), radius * (1 - np.cos(th))], 1)
    s3 = np.stack([np.full(200, radius), radius + np.arange(1.0, 201.0)], 1)
    line = np.concatenate([s1, arc, s3])
    lanes = [Lane("a:b:0", line, LANE_W, [], 20.0)]
    drivable = shapely.LineString(line).buffer(LANE_W / 2, cap_style="flat")
    return RoadGeometry(lanes=lanes, drivable=drivable, boundaries=[])


def straight_log(speed: float = 20.0, n_steps: int = 120, lead_gap: float | None = 30.0,
                 lead_speed: float | None = None, lane: int = 0) -> EpisodeLog:
    """Ego at constant speed in `lane`; optionally a lead vehicle `lead_gap` m ahead in the same lane."""
    t = np.arange(n_steps) * DT
    ego = np.zeros((n_steps, len(EGO_FIELDS)))
    ego[:, 0] = speed * t
    ego[:, 1] = -LANE_W * lane
    ego[:, 3] = speed
    n_agents = 1 if lead_gap is not None else 0
    agents = np.full((n_steps, n_agents, len(AGENT_FIELDS)), np.nan)
    if lead_gap is not None:
        ls = speed if lead_speed is None else lead_speed
        agents[:, 0, 0] = speed * GAP_AT_S + lead_gap + ls * (t - GAP_AT_S)
        agents[:, 0, 1] = -LANE_W * lane
        agents[:, 0, 2] = 0.0
        agents[:, 0, 3] = ls
        agents[:, 0, 4] = 5.0
        agents[:, 0, 5] = 2.0
    geometry = straight_road()
    route = ["a:b:0", "b:c:0"]
    return EpisodeLog(
        scenario="synthetic-straight", seed=0, split="test", geometry=geometry, route_lanes=route,
        route_centerline=np.concatenate([geometry.lanes[0].centerline, geometry.lanes[1].centerline]),
        ego=ego, commands=np.ones(n_steps, np.int8), agents=agents, agent_ids=np.arange(n_agents),
    )


def curved_log(speed: float = 12.0, n_steps: int = 150, radius: float = 80.0) -> EpisodeLog:
    """Ego following the curved lane's centreline at constant speed."""
    geometry = curved_road(radius)
    line = geometry.lanes[0].centerline
    seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    s_ego = 50.0 + speed * np.arange(n_steps) * DT
    heading = np.unwrap(np.arctan2(np.diff(line[:, 1]), np.diff(line[:, 0])))
    ego = np.zeros((n_steps, len(EGO_FIELDS)))
    ego[:, 0] = np.interp(s_ego, s, line[:, 0])
    ego[:, 1] = np.interp(s_ego, s, line[:, 1])
    ego[:, 2] = np.interp(s_ego, s[:-1], heading)
    ego[:, 3] = speed
    ego[:, 5] = np.gradient(ego[:, 2], DT)
    return EpisodeLog(
        scenario="synthetic-curve", seed=0, split="test", geometry=geometry, route_lanes=["a:b:0"],
        route_centerline=line, ego=ego, commands=np.ones(n_steps, np.int8),
        agents=np.full((n_steps, 0, len(AGENT_FIELDS)), np.nan), agent_ids=np.zeros(0, np.int64),
    )
