"""The guidance's DAC targets: the exact map test from the episode logs (dac_target = "map") against the raster."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from shapely.geometry import Point

from mimir.cli import main as cli_main
from modelio.checkpoint import read_checkpoint
from schemas.geometry import relative_to_absolute
from schemas.presets import get_preset
from slow_guidance.config import GuidanceConfig
from slow_guidance.loss import footprint_points, guidance_loss
from training.data import load_samples, map_dac_targets, write_fake_dataset
from world.dataset import SampleReader, write_dataset
from world.sim import OFF_ROAD_TOLERANCE_M

torch.set_num_threads(1)
PRESET = get_preset("tiny")


@pytest.fixture(scope="module")
def world_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    data = tmp_path_factory.mktemp("dac") / "ds"
    episodes = [("highway", 200000), ("roundabout", 200003), ("merge", 200001)]
    write_dataset(data, "test", episodes, duration_s=14.0, workers=1, progress=False)
    return data


def test_map_targets_are_the_footprint_inside_the_true_drivable_area(world_data: Path) -> None:
    # the ego's own footprint, 60 m to the left (off any highway), and a point ahead
    vocab = np.array([[0.0, 0.0, 0.0], [0.0, 60.0, 0.0], [20.0, 0.0, 0.0]], np.float32)
    got = map_dac_targets(str(world_data), vocab)
    reader = SampleReader(world_data)
    assert got.shape == (len(reader), 3) and got.dtype == bool
    assert got[:, 0].mean() > 0.9, "the expert's own footprint lies on the road (within the world's tolerance)"
    assert not got[:, 1].any(), "60 m to the side is off the road"
    # the same test done by hand for a few samples: world corners against the log's map
    pts = footprint_points(torch.from_numpy(vocab.astype(np.float64))).numpy()
    for i in (0, len(reader) // 2, len(reader) - 1):
        s = reader[i]
        log = reader.log(int(s["episode"]))
        pose = log.ego[int(s["step"]), :3]
        for k in range(3):
            rel = np.concatenate([pts[k], np.zeros((5, 1))], axis=1)
            world = relative_to_absolute(pose, rel)[:, :2]
            off_m = [log.geometry.drivable.distance(Point(*p)) for p in world]
            assert got[i, k] == bool(max(off_m) <= OFF_ROAD_TOLERANCE_M)
    # sample order and truncation follow load_samples, also for a list of datasets
    both = map_dac_targets(f"{world_data},{world_data}", vocab, max_samples=len(reader) + 2)
    assert both.shape[0] == len(reader) + 2
    np.testing.assert_array_equal(both[len(reader) :], got[:2])
    assert len(load_samples(f"{world_data},{world_data}", PRESET, len(reader) + 2)) == both.shape[0]


def test_map_targets_need_episode_logs(tmp_path: Path) -> None:
    fake = write_fake_dataset(tmp_path / "fake", 16, PRESET)
    with pytest.raises(ValueError, match="episode logs"):
        map_dac_targets(str(fake), np.zeros((4, 3), np.float32))


def test_loss_with_map_targets_needs_them() -> None:
    cfg = GuidanceConfig.from_preset(PRESET, vocab_size=4, dac_target="map")
    with pytest.raises(ValueError, match="exact targets"):
        guidance_loss(cfg, {}, {"trajectory": torch.zeros(1, 8, 3)}, torch.zeros(4, 3))
    with pytest.raises(ValueError, match="dac_target must be one of"):
        GuidanceConfig.from_preset(PRESET, vocab_size=4, dac_target="lidar")


def test_train_guidance_on_map_targets(tmp_path: Path, world_data: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    common = ["--out", str(out), "--vocab-size", "8", "--batch-size", "4", "--max-steps", "1", "--no-progress",
              "--threads", "1", "--epochs", "1", "--set", "dac_target=map"]
    assert cli_main(["train", "guidance", "--data", str(world_data), *common]) == 0
    assert "exact DAC targets" in capsys.readouterr().out
    assert read_checkpoint(out / "guidance.safetensors", "guidance")["config"]["dac_target"] == "map"
    fake = write_fake_dataset(tmp_path / "fake", 40, PRESET)
    assert cli_main(["train", "guidance", "--data", str(fake), *common]) == 2
    assert "episode logs" in capsys.readouterr().err
