"""training.planners: every adapter plans (8, 3) poses on a fake sample/scene; names, checkpoints, errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from schemas.presets import get_preset
from training.baselines import BaselineStep, build_baseline, load_baseline
from training.data import make_fake_arrays
from training.planners import (
    LEARNED_PLANNERS,
    PLANNER_NAMES,
    SCENE_PLANNERS,
    canonical_name,
    checkpoint_paths,
    load_planner_by_name,
)

torch.set_num_threads(1)
PRESET = get_preset("tiny")
VOCAB = 32


@pytest.fixture(scope="module")
def ckpt_dir(fake_checkpoints: Path) -> Path:
    return fake_checkpoints


@pytest.fixture(scope="module")
def sample() -> dict[str, np.ndarray]:
    a = make_fake_arrays(1, PRESET, seed=5)
    return {k: a[k][0] for k in ("camera", "lidar_bev", "ego_status")}


@pytest.fixture(scope="module")
def scene():
    from scoring.scene import scene_from_log
    from world.logs import rollout_episode

    log = rollout_episode("highway", 200_000, "test", 6.0)
    assert log is not None
    return scene_from_log(log, 15)


def test_names_and_aliases() -> None:
    assert set(PLANNER_NAMES) == set(SCENE_PLANNERS) | set(LEARNED_PLANNERS)
    assert canonical_name("mimir-gaussian") == "mimir-gauss" and canonical_name(" CV ") == "cv"
    with pytest.raises(ValueError, match="unknown planner 'nope'; choose one of cv"):
        canonical_name("nope")


@pytest.mark.parametrize("name", SCENE_PLANNERS)
def test_scene_planners(name: str, scene) -> None:
    p = load_planner_by_name(name)
    assert p.uses_scene and not p.uses_sample and not p.guided
    poses = p.plan(None, scene, None)
    assert poses.shape == (8, 3) and np.isfinite(poses).all()
    with pytest.raises(ValueError, match="needs the scoring scene"):
        p.plan(None, None, None)


@pytest.mark.parametrize("name", LEARNED_PLANNERS)
def test_learned_planners(name: str, ckpt_dir: Path, sample) -> None:
    p = load_planner_by_name(name, ckpt_dir)
    assert p.uses_sample and p.preset == "tiny"
    poses, mode = p.plan_frame(sample, None)
    assert poses.shape == (8, 3) and np.isfinite(poses).all()
    assert p.guided == (name in ("goalflow", "mimir-gauss", "mimir"))
    assert mode == ("fresh" if p.guided else "none")
    if p.guided:
        g = p.guide(sample)
        assert g is not None and g["mu"].shape == (2,) and (g["b"] > 0).all()
        assert p.vocabulary is not None and p.vocabulary.shape == (VOCAB, 2) and g["vocab_id"] == p.vocab_id
        free = p.plan(sample, None, None)  # goal-free (mode none) also works
        assert free.shape == (8, 3)
    else:
        assert p.guide(sample) is None
    with pytest.raises(ValueError, match="needs the sensor sample"):
        p.plan(None, None, None)


def test_goalflow_ignores_b_mimir_uses_it(ckpt_dir: Path, sample) -> None:
    gf = load_planner_by_name("goalflow", ckpt_dir)
    mu = np.array([20.0, 0.5])
    a = gf.plan(sample, None, (mu, np.array([0.3, 0.3])))
    b = gf.plan(sample, None, (mu, np.array([5.0, 5.0])))
    assert np.allclose(a, b)
    mm = load_planner_by_name("mimir", ckpt_dir)
    assert mm.plan(sample, None, (mu, np.array([0.3, 0.3]))).shape == (8, 3)


def test_missing_checkpoint_is_one_line(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError) as err:
        load_planner_by_name("diffusiondrive", tmp_path)
    msg = str(err.value)
    assert "\n" not in msg and "baseline_diffusiondrive.safetensors" in msg
    assert "mimir train baseline diffusiondrive" in msg
    assert checkpoint_paths("cv", tmp_path) == []


def test_wrong_checkpoint_kind(ckpt_dir: Path, tmp_path: Path) -> None:
    import shutil

    shutil.copy(ckpt_dir / "planner.safetensors", tmp_path / "baseline_diffusiondrive.safetensors")
    with pytest.raises(ValueError, match="diffusiondrive needs 'none'"):
        load_planner_by_name("diffusiondrive", tmp_path)


def test_baseline_step_trains_and_reloads(ckpt_dir: Path, tmp_path: Path) -> None:
    arrays = make_fake_arrays(8, PRESET, seed=2)
    batch = {k: torch.from_numpy(v) for k, v in arrays.items()}
    for name in ("mlp", "transfuser"):
        _, net = build_baseline(name, PRESET)
        loss, parts = BaselineStep(net)(batch)
        loss.backward()
        assert torch.isfinite(loss) and parts["ade_m"] > 0
        assert name != "transfuser" or {"agent_cls", "agent_box", "bev"} <= set(parts)
    model = load_baseline(ckpt_dir / "baseline_transfuser.safetensors", "transfuser", preset="tiny")
    assert model.infer({k: arrays[k][0] for k in ("camera", "lidar_bev", "ego_status")})["poses"].shape == (8, 3)
    with pytest.raises(ValueError, match="holds a 'baseline:mlp' model"):
        load_baseline(ckpt_dir / "baseline_mlp.safetensors", "transfuser")


def test_planner_variant_names() -> None:
    from training.planners import split_variant

    assert canonical_name("Mimir@noise=none@trunc_t=0") == "mimir@noise=none@trunc_t=0"
    assert split_variant("mimir@dir=runs/x@seed=frame") == ("mimir", {"dir": "runs/x", "seed": "frame"})
    with pytest.raises(ValueError, match="bad planner option"):
        canonical_name("mimir@colour=red")
    with pytest.raises(ValueError, match="diffusion planners only"):
        canonical_name("cv@noise=none")


def test_oracle_dac_picks_only_candidates_known_to_be_on_the_road(ckpt_dir: Path, sample) -> None:
    """mimir@oracle_dac=1: the guidance's DAC verdicts replaced by known ones (the closed loop's privileged
    upper bound) pick a goal among the allowed candidates, whatever the distance head prefers."""
    planner = load_planner_by_name("mimir@oracle_dac=1", ckpt_dir)
    free = planner.guidance.infer(sample)
    allowed = np.zeros(len(planner.vocabulary), bool)
    allowed[np.argsort(free["goal_scores"])[:3]] = True  # the distance head's three least liked candidates
    planner.dac_verdicts = allowed
    out = planner.guide(sample)
    assert out is not None and planner.dac_verdicts is None  # one frame's verdicts serve one call
    picked = int(np.argmin(np.linalg.norm(planner.vocabulary - out["raw_goal"], axis=1)))
    assert allowed[picked], (picked, np.nonzero(allowed)[0])
    np.testing.assert_allclose(out["dac_scores"] > 0.5, allowed)
    with pytest.raises(RuntimeError, match="needs the world's map"):
        planner.guide(sample)  # no verdicts for this frame: refused (not a ValueError, which guide_step counts)
    with pytest.raises(ValueError, match="needs a guidance network"):
        load_planner_by_name("diffusiondrive@oracle_dac=1", ckpt_dir)
    with pytest.raises(ValueError, match="oracle_dac must be 0 or 1"):
        load_planner_by_name("mimir@oracle_dac=yes", ckpt_dir)


def test_goal_free_variant_plans_as_without_a_goal(ckpt_dir: Path, sample) -> None:
    """mimir@goal=0: the guided row is handed its goal and plans as if it had none (the diagnostic that tells
    the goal's part in where the car drives); a bad value or a row without guidance is one line."""
    goal = (np.array([12.0, 3.0]), np.array([1.0, 1.0]))
    guided = load_planner_by_name("mimir@seed=0", ckpt_dir)
    free = load_planner_by_name("mimir@goal=0@seed=0", ckpt_dir)
    with_goal, without = guided.plan(sample, None, goal), guided.plan(sample, None, None)
    assert not np.allclose(with_goal, without)  # the goal moves this planner's plan
    np.testing.assert_array_equal(free.plan(sample, None, goal), without)
    with pytest.raises(ValueError, match="goal must be 0 or 1"):
        load_planner_by_name("mimir@goal=off", ckpt_dir)
    with pytest.raises(ValueError, match="goal needs a guidance network"):
        load_planner_by_name("diffusiondrive@goal=0", ckpt_dir)


def test_goal_strength_scales_the_goal_and_free_modes_join_the_choice(ckpt_dir: Path, sample) -> None:
    """goal_strength=0 decodes as goal-free; 0.5 lies between; free_modes=1 hands the choice the goal's candidates
    followed by the goal-free ones (the same noise), so the head may drive either; draws=2 two noise draws' worth
    with the goal. Bad values are one line."""
    mu, b = np.array([12.0, 3.0]), np.array([1.0, 1.0])
    net = load_planner_by_name("mimir@seed=0@free_modes=0", ckpt_dir).planner
    guided, free = net.infer(sample, mu, b), net.infer(sample, None, None)
    net.cfg.goal_strength = 0.0
    np.testing.assert_allclose(net.infer(sample, mu, b)["candidates"], free["candidates"], atol=1e-6)
    net.cfg.goal_strength = 0.5
    half = net.infer(sample, mu, b)["candidates"]
    assert not np.allclose(half, guided["candidates"]) and not np.allclose(half, free["candidates"])
    net.cfg.goal_strength, net.cfg.goal_free_modes = 1.0, True
    both = net.infer(sample, mu, b)
    a = len(guided["candidates"])
    assert both["candidates"].shape == (2 * a, *guided["candidates"].shape[1:])
    np.testing.assert_allclose(both["candidates"][:a], guided["candidates"], atol=1e-6)
    np.testing.assert_allclose(both["candidates"][a:], free["candidates"], atol=1e-6)
    np.testing.assert_array_equal(both["poses"], both["candidates"][both["best_index"]])
    assert len(net.infer(sample, None, None)["candidates"]) == a  # goal-free planning has one set only
    net.cfg.goal_free_modes, net.cfg.noise_draws = False, 2  # the control: as many candidates, all with the goal
    two = net.infer(sample, mu, b, seed=4)["candidates"]
    net.cfg.noise_draws = 1
    np.testing.assert_allclose(two[:a], net.infer(sample, mu, b, seed=4)["candidates"], atol=1e-6)
    np.testing.assert_allclose(two[a:], net.infer(sample, mu, b, seed=5)["candidates"], atol=1e-6)
    row = load_planner_by_name("mimir@free_modes=1@goal_strength=0.25", ckpt_dir)
    assert row.planner.cfg.goal_free_modes and row.planner.cfg.goal_strength == 0.25
    with pytest.raises(ValueError, match=r"goal_strength must be in \[0, 1\]"):
        load_planner_by_name("mimir@goal_strength=2", ckpt_dir)
    with pytest.raises(ValueError, match=r"draws must be in 1..8"):
        load_planner_by_name("diffusiondrive@draws=0", ckpt_dir)
    with pytest.raises(ValueError, match="free_modes must be 0 or 1"):
        load_planner_by_name("mimir@free_modes=yes", ckpt_dir)
    assert load_planner_by_name("mimir@brake=2:5", ckpt_dir).planner.cfg.brake_decels == (2.0, 5.0)
    assert load_planner_by_name("diffusiondrive@brake=0", ckpt_dir).planner.cfg.brake_decels == ()
    with pytest.raises(ValueError, match="brake_decels must be"):
        load_planner_by_name("mimir@brake=-1", ckpt_dir)
    with pytest.raises(ValueError, match="could not convert"):
        load_planner_by_name("mimir@brake=fast", ckpt_dir)
