"""DAgger data (training.dagger) and fine-tuning from a checkpoint (`mimir train --init`)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch

from mimir.cli import main
from modelio.checkpoint import read_checkpoint, shipped_file
from schemas.geometry import absolute_to_relative
from schemas.presets import get_preset
from training.dagger import dagger_episode_job, expert_label
from training.data import write_fake_dataset
from world.dataset import SampleReader
from world.sim import WorldSim


def test_expert_label_is_the_experts_own_drive_and_leaves_the_world_alone() -> None:
    """At the start of an episode the label is exactly the expert rollout of the same seed, and labelling (a
    copy of the world) does not move the world itself."""
    sim = WorldSim("merge", 123)
    label, collided = expert_label(sim)
    assert not collided
    assert sim.steps == 0
    start = sim.ego_state()[:3].copy()
    rows = []
    for tick in range(1, 41):
        sim.step(None)
        if tick % 5 == 0:
            rows.append(sim.ego_state()[:3])
    np.testing.assert_allclose(label, absolute_to_relative(start, np.array(rows)), atol=1e-5)
    assert label[-1, 0] > 10.0  # it drives


def test_dagger_episode_relabels_the_planners_states(tmp_path) -> None:
    """One closed-loop episode of the shipped planner: samples at its own states, targets from the labellers,
    not the planner's own path."""
    job = {"index": 0, "scenario": "roundabout", "seed": 60003, "split": "train", "duration_s": 8.0,
           "density": 1.0, "preset": "tiny", "logs_dir": str(tmp_path / "logs"), "planner": "mimir@head=0",
           "checkpoint_dir": None, "labeller": "expert"}
    res = dagger_episode_job(job)
    assert res["reason"] is None
    samples = res["samples"]
    n = samples["step"].shape[0]
    assert n >= 5
    assert np.all(np.isfinite(samples["trajectory"]))
    from world.logs import load_log

    log = load_log(tmp_path / res["log"])
    own = np.stack([absolute_to_relative(log.ego[t, :3], log.ego[t + 5 : t + 41 : 5, :3]) for t in samples["step"]])
    assert np.max(np.abs(samples["trajectory"] - own)) > 0.5  # relabelled, not the planner's own future
    assert set(res["extra"]) >= {"off_road", "crashed", "label_shift_m", "label_fallback", "off_road_samples"}
    assert 0 <= res["extra"]["label_fallback"] <= n


@pytest.mark.slow
def test_dagger_cli_writes_a_dataset_that_trains(tmp_path, capsys) -> None:
    out = tmp_path / "dagger"
    assert main(["checkpoint", "dagger", "mimir", "--out", str(out), "--seeds", "61000:61002", "--duration", "8",
                 "--worker", "sequential", "--no-progress"]) == 0
    manifest = json.loads((out / "manifest.json").read_text())
    assert manifest["dagger"]["planner"] == "mimir@head=0" and manifest["dagger"]["labeller"] == "expert"
    assert len(SampleReader(out)) == manifest["n_samples"] > 0
    assert "episodes off the road" in capsys.readouterr().out


def test_dagger_cli_rejects_unknown_and_rule_based_planners(tmp_path, capsys) -> None:
    for name, says in (("nosuch", "unknown planner 'nosuch'"), ("pdm-closed", "rule-based")):
        assert main(["checkpoint", "dagger", name, "--out", str(tmp_path / "d"), "--seeds", "61000:61002"]) == 2
        assert says in capsys.readouterr().err
    assert main(["checkpoint", "dagger", "mimir", "--out", str(tmp_path / "d"), "--seeds", "61000:61002",
                 "--checkpoint-dir", str(tmp_path / "none")]) == 2
    assert "none" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()


def test_init_fine_tunes_from_a_checkpoint_and_rejects_another_config(tmp_path, capsys) -> None:
    dataset = write_fake_dataset(tmp_path / "data", 64, get_preset("tiny"), seed=2)
    out = tmp_path / "ft"
    out.mkdir()
    shutil.copy(shipped_file("vocabulary.npz"), out / "vocabulary.npz")
    planner = shipped_file("planner.safetensors")
    common = ["train", "planner", "--data", str(dataset), "--out", str(out), "--epochs", "1", "--max-steps", "1",
              "--threads", "1", "--no-progress", "--init", str(planner)]
    assert main(common) == 2
    assert "trained with another config" in capsys.readouterr().err
    assert main([*common, "--set", "infer_steps=1", "--goal-share", "1", "--goals",
                 str(shipped_file("guidance.safetensors")), "--lr", "1e-12"]) == 0
    start = read_checkpoint(planner, "planner")["state_dict"]
    tuned = read_checkpoint(out / "planner.safetensors", "planner")["state_dict"]
    # one step at a vanishing learning rate: the weights are the shipped ones, not a fresh initialisation
    # (batch-norm statistics move with the batch, so only the learned tensors are compared)
    learned = [k for k in start if "running_" not in k and "num_batches" not in k]
    assert len(learned) > 100
    worst = max(float(torch.max(torch.abs(tuned[k].float() - start[k].float()))) for k in learned)
    assert worst < 1e-4


def test_plan_drift_turns_plans_about_the_car_in_events_only() -> None:
    """The drift turns every pose about the ego origin by one angle per event, and leaves plans alone between
    events; a rate of 0 never drifts."""
    from schemas.messages import Plan
    from training.dagger import PlanDrift, parse_drift, turn_poses

    poses = np.stack([np.linspace(2, 16, 8), np.zeros(8), np.zeros(8)], 1).astype(np.float32)
    turned = turn_poses(poses, np.radians(5.0))
    np.testing.assert_allclose(np.hypot(turned[:, 0], turned[:, 1]), poses[:, 0], rtol=1e-5)
    np.testing.assert_allclose(turned[:, 2], np.radians(5.0), rtol=1e-5)
    assert turned[-1, 1] == pytest.approx(16 * np.sin(np.radians(5.0)), rel=1e-5)
    plan = lambda i: Plan(frame_id=i, poses=poses, mu=np.zeros(2, np.float32), b=np.ones(2, np.float32),  # noqa: E731
                          candidate_scores=np.zeros(1, np.float32))
    always = PlanDrift(7, (3.0, 3.0), 1.0)
    out = [always(plan(i)) for i in range(8)]
    assert [float(abs(p.poses[0, 2])) > 0 for p in out] == [False, False] + [True] * 6  # from frame 2 on
    assert always.drifted_frames == 6
    assert np.allclose(np.abs(np.degrees(out[5].poses[:, 2])), 3.0, atol=1e-4)
    never = PlanDrift(7, (3.0, 3.0), 0.0)
    assert all(np.array_equal(never(plan(i)).poses, poses) for i in range(8)) and never.drifted_frames == 0
    assert parse_drift(None) is None and parse_drift("2:6") == (2.0, 6.0)
    for bad in ("6:2", "x", "2:90", "1:2:3"):
        with pytest.raises(ValueError, match="--drift"):
            parse_drift(bad)


def test_dagger_episode_with_drift_visits_states_off_the_planners_line(tmp_path) -> None:
    """With a drift at every frame the car's path leaves the one it drives undisturbed, and the states it
    reaches are still labelled. (A racetrack: light traffic and no junctions, so neither run ends early in a
    collision, as a highway episode of the shipped planner can.)"""
    base = {"index": 0, "scenario": "racetrack", "seed": 60011, "split": "train", "duration_s": 8.0,
            "density": 1.0, "preset": "tiny", "planner": "mimir@head=0", "checkpoint_dir": None,
            "labeller": "expert"}
    from world.logs import load_log

    runs = {}
    for name, drift in (("plain", None), ("drift", (6.0, 6.0))):
        res = dagger_episode_job({**base, "logs_dir": str(tmp_path / name / "logs"), "drift": drift, "drift_rate": 1.0})
        assert res["reason"] is None, res
        runs[name] = (res, load_log(tmp_path / name / res["log"]))
    assert runs["plain"][0]["extra"]["drifted_frames"] == 0
    assert runs["drift"][0]["extra"]["drifted_frames"] >= 10
    n = min(runs["plain"][1].ego.shape[0], runs["drift"][1].ego.shape[0])
    gap = np.hypot(*(runs["plain"][1].ego[:n, :2] - runs["drift"][1].ego[:n, :2]).T)
    assert gap.max() > 1.0
    assert np.all(np.isfinite(runs["drift"][0]["samples"]["trajectory"]))
