"""The shared fixtures of the suite, and how its tests are told apart.

Layers (markers, set here from the table below, so `pytest -m unit` / `-m integration` / `-m e2e` select them):
- `unit`: one module or function in process, no sockets, no child processes (the default);
- `integration`: real OS processes and/or zenoh sessions on loopback (a node, the supervisor, two processes);
- `e2e`: the whole stack (world, guidance, planner, recorder) as processes, as a user runs it.
`slow` stays orthogonal (not run by default).

Fixtures: `frame_factory` (the one synthetic sensor-frame factory, runtime.tools.standins.synthetic_frame),
`fake_checkpoints` (untrained, well-formed checkpoints of every learned planner, once per session),
`one_thread` (torch on one thread: the machine is shared).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import pytest
import torch
import zenoh

from fast_planner.config import PlannerConfig
from fast_planner.model import PLANNER_KIND, PlannerNet
from runtime.tools.standins import synthetic_frame
from schemas.messages import SensorFrame
from schemas.presets import get_preset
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
    "test_recording_crash", "test_runtime_integration", "test_training_loop",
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

    guidance("guidance.pt")
    guidance("baseline_mimir-gaussian.pt", distribution="gaussian")
    planner("planner.pt")
    planner("baseline_diffusiondrive.pt", guidance="none")
    planner("baseline_goalflow.pt", guidance="deterministic")
    for name in ("mlp", "transfuser"):
        cfg, net = build_baseline(name, PRESET)
        save_checkpoint(root / f"baseline_{name}.pt", kind=baseline_kind(name), config=cfg.to_dict(), model=net,
                        **common)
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
