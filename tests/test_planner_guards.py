"""The planner's guards on what it drives: goals checked against its predicted BEV map, and the learned
per-candidate score head (fast_planner/map_guard.py, fast_planner/score_head.py, training/score_head.py)."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from fast_planner.config import PlannerConfig
from fast_planner.map_guard import GOAL_SNAP_RADIUS_M, BevRaster, check_goal, on_map_fraction, sample_map
from fast_planner.model import PlannerNet, load_planner
from fast_planner.score_head import CandidateScoreHead, ScoreHeadConfig, load_score_head, score_head_path
from perception.sampling import ego_xy_to_pixel
from schemas.presets import get_preset
from training.data import make_fake_arrays
from training.vocabulary import build_vocabulary

PRESET = get_preset("tiny")
RASTER = BevRaster(PRESET.sensors.bev_x_range, PRESET.sensors.bev_y_range)


def _road_map(y_half_width: float = 6.0) -> np.ndarray:
    """A predicted map that is drivable where |y| <= y_half_width (a straight road ahead)."""
    h, w = PRESET.sensors.bev_hw
    res_y = (RASTER.y_range[1] - RASTER.y_range[0]) / w
    y_centres = RASTER.y_range[1] - (np.arange(w) + 0.5) * res_y
    return np.repeat((np.abs(y_centres) <= y_half_width).astype(np.float64)[None], h, axis=0)


def test_sample_map_follows_the_raster_convention() -> None:
    prob = np.zeros(PRESET.sensors.bev_hw)
    xy = torch.tensor([[30.0, -10.0]])
    row, col = (int(v) for v in ego_xy_to_pixel(xy, RASTER.x_range, RASTER.y_range, PRESET.sensors.bev_hw))
    prob[row, col] = 1.0
    res = (RASTER.x_range[1] - RASTER.x_range[0]) / prob.shape[0]
    centre = np.array([RASTER.x_range[1] - (row + 0.5) * res, RASTER.y_range[1] - (col + 0.5) * res])
    assert sample_map(prob, centre, RASTER) == pytest.approx(1.0)
    assert sample_map(prob, centre + [5 * res, 0], RASTER) == 0.0
    assert sample_map(prob, np.array([500.0, 0.0]), RASTER) == 0.0  # outside the raster: not drivable


def test_check_goal_keeps_snaps_or_drops() -> None:
    prob = _road_map()
    vocab = np.array([[40.0, 0.0], [40.0, 4.0], [40.0, 20.0], [90.0, 0.0]])
    mu, verdict = check_goal(np.array([40.0, 2.0]), prob, RASTER, vocab, 0.5)
    assert verdict == "kept" and np.allclose(mu, [40.0, 2.0])
    mu, verdict = check_goal(np.array([41.0, 10.0]), prob, RASTER, vocab, 0.5)
    assert verdict == "snapped" and np.allclose(mu, [40.0, 4.0])  # the nearest on-road vocabulary point
    far = np.array([40.0, 4.0 + GOAL_SNAP_RADIUS_M + 20.0])
    assert check_goal(far, prob, RASTER, vocab, 0.5) == (None, "dropped")
    assert check_goal(np.array([41.0, 10.0]), prob, RASTER, None, 0.5) == (None, "dropped")


def test_on_map_fraction_counts_poses_off_the_map() -> None:
    prob = _road_map()
    t = np.arange(1, 9) * 5.0
    straight = np.stack([t, np.zeros(8), np.zeros(8)], axis=1)
    swerve = np.stack([t, np.linspace(0, 16, 8), np.zeros(8)], axis=1)
    frac = on_map_fraction(np.stack([straight, swerve]), prob, RASTER, 0.5)
    assert frac[0] == 1.0 and frac[1] < 1.0


@pytest.fixture(scope="module")
def net() -> PlannerNet:
    torch.manual_seed(0)
    arrays = make_fake_arrays(128, PRESET, seed=1)
    voc = build_vocabulary(arrays["trajectory"], 64, PRESET.n_anchors, seed=0)
    net = PlannerNet(PlannerConfig.from_preset(PRESET), voc.anchors, voc.vocab_id).eval()
    net.vocabulary = voc.goals[:, :2]
    return net


def test_goal_check_reaches_the_plan(net: PlannerNet) -> None:
    sample = {k: v[0] for k, v in make_fake_arrays(1, PRESET, seed=3).items()}
    mu, b = np.array([30.0, 40.0]), np.array([1.0, 0.5])
    off = net.infer(sample, mu, b)
    assert off["goal_check"] == "off" and "bev" not in off
    net.cfg.map_goal_check = True
    try:
        out = net.infer(sample, mu, b, features=True)
    finally:
        net.cfg.map_goal_check = False
    assert out["goal_check"] in ("kept", "snapped", "dropped")
    assert out["bev"].shape[:2] == (1, net.cfg.perception.bev_channels)
    if out["goal_check"] == "dropped":
        assert out["goal"] is None
    with pytest.raises(ValueError, match="map_threshold"):
        PlannerConfig.from_preset(PRESET, map_threshold=1.5)


def _head(net: PlannerNet) -> CandidateScoreHead:
    pc = net.cfg.perception
    cfg = ScoreHeadConfig(bev_channels=pc.bev_channels, horizon=net.cfg.horizon, bev_x_range=pc.bev_x_range,
                          bev_y_range=pc.bev_y_range)
    torch.manual_seed(0)
    return CandidateScoreHead(cfg).eval()


def _write_head_beside(planner: Path, digest: str | None = None) -> None:
    """A score head file beside `planner`, tied to its bytes (or to `digest`, e.g. a planner no longer there)."""
    from fast_planner.score_head import SCORE_HEAD_KIND, file_digest
    from modelio.checkpoint import checkpoint_payload, write_checkpoint_file

    head = _head(load_planner(planner, score_head=False))
    write_checkpoint_file(score_head_path(planner), checkpoint_payload(
        SCORE_HEAD_KIND, "tiny", head.cfg.to_dict(), head, vocab_id="", vocabulary=None, anchors=None,
        manifest_hash=None, planner_digest=digest or file_digest(planner)))


def test_score_head_picks_by_its_prediction(net: PlannerNet) -> None:
    head = _head(net)
    bev = torch.zeros(1, net.cfg.perception.bev_channels, 16, 16)
    cands = np.zeros((3, 8, 3), np.float32)
    cands[..., 0] = np.arange(1, 9) * 5.0
    pred = head.predict(bev, cands, np.zeros(8, np.float32))
    assert pred.shape == (3, 3) and np.all((pred >= 0) & (pred <= 1))
    cls = np.array([0.9, 0.8, 0.7])
    predicted = np.array([[0.01, 1.0, 1.0], [0.99, 1.0, 1.0], [0.99, 1.0, 1.0]])
    assert int(np.argmax(head.selection_scores(cls, predicted))) == 1  # the top class score leaves the road
    head.cfg.w_dac = head.cfg.w_nc = head.cfg.w_ep = 0.0
    assert int(np.argmax(head.selection_scores(cls, predicted))) == 0  # zero weights: the classifier's pick


def test_attached_head_is_its_own_file(net: PlannerNet, tmp_path: Path, fake_checkpoints: Path) -> None:
    keys = set(net.state_dict())
    net.attach_score_head(_head(net))
    try:
        assert set(net.state_dict()) == keys  # the planner's weights and ONNX fingerprint do not change
    finally:
        net.attach_score_head(None)
    planner = tmp_path / "planner.safetensors"
    shutil.copy(fake_checkpoints / "planner.safetensors", planner)
    _write_head_beside(planner)
    assert score_head_path(planner).name == "planner_score_head.safetensors"
    assert load_planner(planner).score_head is not None
    other = tmp_path / "other.safetensors"
    shutil.copy(fake_checkpoints / "baseline_goalflow.safetensors", other)
    with pytest.raises(ValueError, match="trained on another planner"):
        load_score_head(score_head_path(planner), other)


def test_head_weight_variants(tmp_path: Path, fake_checkpoints: Path) -> None:
    """`@w_dac=` / `@w_nc=` / `@w_ep=` set the head's selection weights on that row only; bad values are one line."""
    from training.planners import load_planner_by_name

    ckpt = tmp_path / "ckpt"
    shutil.copytree(fake_checkpoints, ckpt)
    _write_head_beside(ckpt / "planner.safetensors")
    tuned = load_planner_by_name("mimir@w_nc=3@w_dac=0.5", ckpt)
    cfg = tuned.planner.score_head.cfg  # type: ignore[attr-defined]
    assert (cfg.w_dac, cfg.w_nc, cfg.w_ep) == (0.5, 3.0, 1.0)
    plain = load_planner_by_name("mimir", ckpt).planner.score_head.cfg  # type: ignore[attr-defined]
    assert (plain.w_dac, plain.w_nc, plain.w_ep) == (1.0, 1.0, 1.0)
    with pytest.raises(ValueError, match="w_nc must be >= 0") as e:
        load_planner_by_name("mimir@w_nc=-1", ckpt)
    assert "\n" not in str(e.value)
    with pytest.raises(ValueError, match="needs a score head"):
        load_planner_by_name("mimir@head=0@w_ep=2", ckpt)


def test_a_stale_head_stops_only_the_rows_that_read_it(tmp_path: Path, fake_checkpoints: Path) -> None:
    """A fine-tuned planner beside its old head: the row with the head refuses it in one line, while `@head=0`
    and the score-head command that retrains it (score_head=False) load the planner without reading it."""
    from training.planners import load_planner_by_name

    ckpt = tmp_path / "ckpt"
    shutil.copytree(fake_checkpoints, ckpt)
    planner = ckpt / "planner.safetensors"
    _write_head_beside(planner, digest="0" * 16)  # the digest of a planner that is no longer there
    with pytest.raises(ValueError, match="trained on another planner") as e:
        load_planner_by_name("mimir", ckpt)
    assert "\n" not in str(e.value)
    assert load_planner_by_name("mimir@head=0", ckpt).planner.score_head is None  # type: ignore[attr-defined]
    assert load_planner_by_name("mimir", ckpt, score_head=False).planner.score_head is None  # type: ignore[attr-defined]
    assert load_planner(planner, score_head=False).score_head is None


def test_closed_loop_head_states_keep_one_candidate_set_each(fake_checkpoints: Path) -> None:
    """The head's closed-loop states (`mimir checkpoint score-head --closed-seeds`) drive the shipped choice (the
    goal's and the goal-free candidates) and keep one n_anchors set per state, as the expert states do."""
    from training.score_head import closed_states_job

    out = closed_states_job({"planner": "mimir", "checkpoint_dir": str(fake_checkpoints), "scenario": "highway",
                             "seed": 1000, "index": 0})
    arrays = out["arrays"]
    n, a = arrays["cands"].shape[:2]
    assert n > 10 and a == PRESET.n_anchors
    assert arrays["cls"].shape == (n, a) and arrays["targets"].shape == (n, a, 3)


def test_closed_loop_head_states_with_both_sets_keep_the_goal_free_set_too(tmp_path: Path,
                                                                           fake_checkpoints: Path) -> None:
    """`--both-sets`: each visited state keeps the goal's and the goal-free candidates the shipped planner chooses
    among (2 n_anchors), so the head learns to judge both sets; where a goal reached the planner they differ."""
    from training.score_head import closed_states_job

    ckpt = tmp_path / "ckpt"
    shutil.copytree(fake_checkpoints, ckpt)
    _write_head_beside(ckpt / "planner.safetensors")  # `--closed-driver head`: the head drives
    out = closed_states_job({"planner": "mimir", "checkpoint_dir": str(ckpt), "scenario": "highway", "seed": 1000,
                             "index": 0, "both_sets": True})
    arrays, a = out["arrays"], PRESET.n_anchors
    n = len(arrays["cands"])
    assert n > 10 and arrays["cands"].shape[1] == 2 * a
    assert arrays["cls"].shape == (n, 2 * a) and arrays["targets"].shape == (n, 2 * a, 3)
    gap = np.abs(arrays["cands"][:, :a] - arrays["cands"][:, a:]).max(axis=(1, 2, 3))
    assert (gap > 1e-4).mean() > 0.5  # the goal moved the goal set at most states (guidance every 2nd frame)
    braked = closed_states_job({"planner": "mimir@brake=3", "checkpoint_dir": str(ckpt), "scenario": "highway",
                                "seed": 1000, "index": 0, "both_sets": True})["arrays"]
    assert braked["cands"].shape[1] == 4 * a  # both sets, then a braking copy of each
    np.testing.assert_array_equal(braked["cls"][:, 2 * a:], braked["cls"][:, :2 * a])


def test_score_head_cli_second_round_drives_with_the_head_on_both_sets(tmp_path: Path, fake_checkpoints: Path,
                                                                       capsys: pytest.CaptureFixture[str]) -> None:
    """`mimir checkpoint score-head mimir --closed-driver head --both-sets`: refuses in one line without a head to
    drive, then trains a new head on 2 n_anchors candidates per state and writes it beside the planner."""
    import json

    from fast_planner.score_head import SCORE_HEAD_KIND
    from mimir.cli import main as cli_main
    from modelio.checkpoint import read_checkpoint
    from world.dataset import write_dataset

    ckpt = tmp_path / "ckpt"
    shutil.copytree(fake_checkpoints, ckpt)
    data = tmp_path / "ds"
    write_dataset(data, "train", [("highway", 50)], duration_s=6.0, workers=1, progress=False)
    args = ["checkpoint", "score-head", "mimir", "--data", str(data), "--checkpoint-dir", str(ckpt), "--samples",
            "12", "--closed-seeds", "50000:50001", "--closed-scenarios", "highway", "--workers", "1",
            "--closed-driver", "head", "--both-sets", "--epochs", "1", "--no-progress",
            "--json", str(tmp_path / "r.json")]
    assert cli_main(args) != 0
    err = capsys.readouterr().err.strip()
    assert "needs a head beside" in err and "\n" not in err
    _write_head_beside(ckpt / "planner.safetensors")
    assert cli_main(args) == 0
    report = json.loads((tmp_path / "r.json").read_text())
    assert report["closed_loop"]["driver"] == "head" and report["closed_loop"]["states"] > 5
    assert report["train_samples"] + report["val_samples"] == report["samples"] + report["closed_loop"]["states"]
    head = read_checkpoint(score_head_path(ckpt / "planner.safetensors"), SCORE_HEAD_KIND)
    assert head["both_sets"] is True and head["brake_decels"] == []
    # --brake: the braking copies join every state's candidates and the rollouts drive with them
    assert cli_main([*args, "--brake", "3"]) == 0
    head = read_checkpoint(score_head_path(ckpt / "planner.safetensors"), SCORE_HEAD_KIND)
    assert head["brake_decels"] == [3.0]
    assert cli_main([*args, "--brake", "0.0"]) != 0
    err = capsys.readouterr().err.strip()
    assert "brake_decels must be" in err and "\n" not in err
