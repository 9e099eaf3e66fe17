"""Networks, losses, BEV sampling convention, checkpoints (synthetic batches, tiny preset)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from fast_planner.config import LEGACY_DEFAULTS, PlannerConfig
from fast_planner.loss import planner_loss
from fast_planner.model import PlannerNet, braking_copies, diffusion_noise, load_planner, select_mode
from perception.encoder import prepare_inputs
from perception.sampling import ego_xy_to_grid, sample_bev
from schemas.features import EGO_VX
from schemas.presets import get_preset
from slow_guidance.config import GuidanceConfig
from slow_guidance.loss import dac_targets, gaussian_nll, guidance_loss, laplace_nll
from slow_guidance.model import GuidanceNet, load_guidance
from training.checkpoint import save_checkpoint
from training.data import make_fake_arrays
from training.vocabulary import build_vocabulary

torch.set_num_threads(1)
PRESET = get_preset("tiny")
K = 64


@pytest.fixture(scope="module")
def data() -> dict[str, np.ndarray]:
    return make_fake_arrays(200, PRESET, seed=1)


@pytest.fixture(scope="module")
def vocab(data):
    return build_vocabulary(data["trajectory"], K, 20, seed=0)


def _batch(data, n=8):
    return {k: torch.from_numpy(v[:n]) for k, v in data.items()}


def test_bev_sampling_follows_raster_convention() -> None:
    s = PRESET.sensors
    h, w = 8, 4
    res_x = (s.bev_x_range[1] - s.bev_x_range[0]) / h
    res_y = (s.bev_y_range[1] - s.bev_y_range[0]) / w
    feat = torch.arange(h * w, dtype=torch.float32).view(1, 1, h, w)
    for r, c in [(0, 0), (0, 3), (7, 0), (3, 2)]:
        x = s.bev_x_range[1] - (r + 0.5) * res_x
        y = s.bev_y_range[1] - (c + 0.5) * res_y
        got = sample_bev(feat, torch.tensor([[[x, y]]]), s.bev_x_range, s.bev_y_range)
        assert got.item() == pytest.approx(r * w + c)
    corners = ego_xy_to_grid(torch.tensor([[s.bev_x_range[1], s.bev_y_range[1]],
                                           [s.bev_x_range[0], s.bev_y_range[0]]]), s.bev_x_range, s.bev_y_range)
    assert torch.allclose(corners, torch.tensor([[-1.0, -1.0], [1.0, 1.0]]))
    outside = sample_bev(feat + 1, torch.tensor([[[500.0, 0.0]]]), s.bev_x_range, s.bev_y_range)
    assert outside.item() == 0.0


def test_laplace_and_gaussian_nll_formulas() -> None:
    v, mu, b = torch.tensor([[1.0, -2.0]]), torch.tensor([[0.5, 0.0]]), torch.tensor([[2.0, 0.5]])
    expected = np.log(4.0) + 0.5 / 2.0 + np.log(1.0) + 2.0 / 0.5
    assert laplace_nll(v, mu, b).item() == pytest.approx(expected, rel=1e-6)
    g = 2 * 0.5 * np.log(2 * np.pi) + np.log(2.0) + np.log(0.5) + 0.25 / 8 + 4.0 / 0.5
    assert gaussian_nll(v, mu, b).item() == pytest.approx(g, rel=1e-6)


def test_dac_targets_footprint() -> None:
    s = PRESET.sensors
    sem = torch.zeros(1, *s.bev_hw, dtype=torch.uint8)
    sem[0, :, 28:36] = 1  # columns around y = 0 are drivable (2 m cells: y in (-8, 8])
    vocab = torch.tensor([[40.0, 0.0, 0.0], [40.0, 30.0, 0.0], [40.0, 0.0, np.pi / 2], [200.0, 0.0, 0.0]])
    got = dac_targets(vocab, sem, s.bev_x_range, s.bev_y_range)[0].tolist()
    assert got == [1.0, 0.0, 1.0, 0.0]


def test_guidance_forward_infer_and_positive_scale(data, vocab) -> None:
    net = GuidanceNet(GuidanceConfig.from_preset(PRESET, vocab_size=K), vocab.goals, vocab.vocab_id)
    out = net(prepare_inputs(_batch(data)))
    assert out["dis_logits"].shape == (8, K) and out["dac_logits"].shape == (8, K)
    assert out["mu"].shape == (8, 2) and (out["b"] > 0).all() and (out["b_next"] > 0).all()
    res = net.infer({k: v[0] for k, v in data.items()})
    for key, shape in [("raw_goal", (2,)), ("mu", (2,)), ("b", (2,)), ("dac_scores", (K,)),
                       ("goal_scores", (K,)), ("mu_next", (2,)), ("b_next", (2,))]:
        assert res[key].shape == shape and res[key].dtype == np.float32, key
    assert ((res["dac_scores"] >= 0) & (res["dac_scores"] <= 1)).all()
    assert set(res["timings"]) == {"perception", "scorer", "uncertainty"}
    with pytest.raises(ValueError, match="camera"):
        net.infer({**{k: v[0] for k, v in data.items()}, "camera": np.zeros((32, 32, 3), np.uint8)})


def test_guidance_loss_decreases_on_fixed_batch(data, vocab) -> None:
    torch.manual_seed(0)
    net = GuidanceNet(GuidanceConfig.from_preset(PRESET, vocab_size=K, dropout=0.0), vocab.goals, vocab.vocab_id)
    batch = _batch(data, 16)
    inputs = prepare_inputs(batch)
    opt = torch.optim.Adam(net.parameters(), 2e-3)
    losses = []
    for _ in range(8):
        out = net(inputs, raw_goal=batch["trajectory"][:, -1, :2] + 3.0)
        loss, parts = guidance_loss(net.cfg, out, batch, torch.from_numpy(vocab.goals))
        assert all(np.isfinite(v) for v in parts.values())
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.8 * losses[0]


def test_planner_forward_infer_and_loss_decreases(data, vocab) -> None:
    torch.manual_seed(0)
    net = PlannerNet(PlannerConfig.from_preset(PRESET, dropout=0.0), vocab.anchors, vocab.vocab_id)
    batch = _batch(data, 16)
    inputs = prepare_inputs(batch)
    gt_goal = batch["trajectory"][:, -1, :2]
    opt = torch.optim.Adam(net.parameters(), 2e-3)
    losses = []
    for i in range(8):
        out = net.forward_train(inputs, gt_goal, torch.ones(16, 2), torch.ones(16),
                                generator=torch.Generator().manual_seed(i))
        loss, parts = planner_loss(net.cfg, out, batch, net.anchors)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < 0.8 * losses[0]
    sample = {k: v[0] for k, v in data.items()}
    res = net.infer(sample, mu=np.array([40.0, 0.0]), b=np.array([1.0, 1.0]))
    assert res["poses"].shape == (8, 3) and res["candidates"].shape == (40, 8, 3)  # the goal's 20, then goal-free
    assert res["candidate_scores"].shape == (40,)
    assert set(res["timings"]) == {"perception", "injection", "diffusion"}
    free = net.infer(sample, mu=None)
    assert np.isfinite(free["poses"]).all()
    with pytest.raises(ValueError, match="b must be"):
        net.infer(sample, mu=np.array([1.0, 0.0]), b=np.array([0.0, 1.0]))


def test_guidance_changes_plan_only_when_given(data, vocab) -> None:
    net = PlannerNet(PlannerConfig.from_preset(PRESET), vocab.anchors, vocab.vocab_id).eval()
    sample = {k: v[0] for k, v in data.items()}
    a = net.infer(sample, mu=None)["candidates"]
    b = net.infer(sample, mu=None)["candidates"]
    c = net.infer(sample, mu=np.array([60.0, 10.0]), b=np.array([0.5, 0.5]))["candidates"]
    np.testing.assert_array_equal(a, b)  # deterministic for a seed
    assert not np.allclose(a, c[: len(a)])  # the goal's candidates move
    np.testing.assert_allclose(c[len(a):], a, atol=1e-6)  # and the goal-free ones join them unchanged


def test_checkpoint_round_trip_and_mismatch(tmp_path, data, vocab) -> None:
    cfg = GuidanceConfig.from_preset(PRESET, vocab_size=K)
    net = GuidanceNet(cfg, vocab.goals, vocab.vocab_id).eval()
    path = save_checkpoint(tmp_path / "g.safetensors", kind="guidance", preset="tiny", config=cfg.to_dict(), model=net,
                           vocab_id=vocab.vocab_id, vocabulary=vocab.goals, anchors=vocab.anchors,
                           manifest_hash="abc")
    loaded = load_guidance(path, preset="tiny", vocab_id=vocab.vocab_id)
    sample = {k: v[0] for k, v in data.items()}
    np.testing.assert_allclose(loaded.infer(sample)["mu"], net.infer(sample)["mu"], rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="preset"):
        load_guidance(path, preset="paper")
    with pytest.raises(ValueError, match="vocabulary"):
        load_guidance(path, vocab_id="deadbeef")
    with pytest.raises(ValueError, match="expected 'planner'"):
        load_planner(path)
    with pytest.raises(FileNotFoundError):
        load_guidance(tmp_path / "missing.safetensors")
    (tmp_path / "junk.safetensors").write_bytes(b"not a checkpoint")
    with pytest.raises(ValueError, match="truncated or not a checkpoint"):
        load_guidance(tmp_path / "junk.safetensors")


def test_smooth_diffusion_noise_does_not_zigzag() -> None:
    gen = torch.Generator().manual_seed(0)
    iid = diffusion_noise((512, 20, 8, 2), "iid", gen)
    smooth = diffusion_noise((512, 20, 8, 2), "smooth", gen)
    assert abs(float(smooth.std()) - 1.0) < 0.05  # unit variance per pose, as the DDIM schedule assumes
    second = lambda z: (z[..., 2:, :] - 2 * z[..., 1:-1, :] + z[..., :-2, :]).abs().mean()  # noqa: E731
    assert float(second(smooth)) < 0.1 * float(second(iid))


def test_clean_reference_output_is_not_the_input_noise(data, vocab) -> None:
    """output_ref='clean': the plans are reference + offset, so re-seeding the noise moves them far less than the
    noise itself; output_ref='noisy' passes the noise through (the first planner's zig-zag)."""
    sample = {k: v[0] for k, v in data.items()}
    moved = {}
    for ref in ("clean", "noisy"):
        torch.manual_seed(0)
        cfg = PlannerConfig.from_preset(PRESET, output_ref=ref, noise="iid", trunc_t=50)
        net = PlannerNet(cfg, vocab.anchors, vocab.vocab_id).eval()
        a, b = (net.infer(sample, seed=s)["candidates"][..., :2] for s in (1, 2))
        moved[ref] = float(np.abs(a - b).mean())
    assert moved["clean"] < 0.25 * moved["noisy"]


def test_goal_gate_pulls_the_plan_end_onto_mu(data, vocab) -> None:
    torch.manual_seed(0)
    net = PlannerNet(PlannerConfig.from_preset(PRESET, dropout=0.0), vocab.anchors, vocab.vocab_id).eval()
    with torch.no_grad():
        for layer in net.layers:  # no offsets, full trust in the goal: every plan must end on mu
            layer.reg_head.net[-1].weight.zero_()
            layer.reg_head.net[-1].bias.zero_()
            layer.gate_head.bias.fill_(30.0)
    sample = {k: v[0] for k, v in data.items()}
    for mu in (np.array([30.0, 6.0]), np.array([45.0, -8.0])):
        cands = net.infer(sample, mu=mu, b=np.array([0.5, 0.5]))["candidates"][:20]  # the goal's (then goal-free)
        np.testing.assert_allclose(cands[:, -1, :2], np.broadcast_to(mu, (20, 2)), atol=1e-3)
    free = net.infer(sample, mu=None)["candidates"]
    assert not np.allclose(free[:, -1, :2], 30.0)


def test_a_goal_free_candidate_must_win_by_the_margin(vocab) -> None:
    """goal_free_margin: with a goal, the goal-free set (after the goal's 20) is driven only when it beats the goal's
    best by more than the margin, in log score; without a goal no candidate is held back."""
    net = PlannerNet(PlannerConfig.from_preset(PRESET), vocab.anchors, vocab.vocab_id).eval()
    cands = np.zeros((40, 8, 3))
    scores = np.full(40, 0.1)
    scores[3], scores[30] = 0.5, 0.9  # the free set's best is log(0.9 / 0.5) = 0.59 nats ahead
    mu = np.array([10.0, 0.0])
    assert net.choose(scores, cands, mu, None, None) == 30
    net.cfg.goal_free_margin = 0.5
    assert net.choose(scores, cands, mu, None, None) == 30
    net.cfg.goal_free_margin = 1.0
    assert net.choose(scores, cands, mu, None, None) == 3
    assert net.choose(scores, cands, None, None, None) == 30  # no goal: nothing is held back
    with pytest.raises(ValueError, match="goal_free_margin"):
        PlannerConfig.from_preset(PRESET, goal_free_margin=-1.0)


def test_braking_copies_keep_the_path_and_brake_from_the_ego_speed() -> None:
    """A braking copy runs along its candidate's own path, never ahead of it, and gets no farther than braking
    from the ego's speed at that deceleration; a candidate slower than the braking profile is copied unchanged."""
    t = 0.5 * np.arange(1, 9)
    fast = np.stack((10.0 * t, 0.1 * t**2, 0.02 * t), axis=-1)  # 10 m/s, a gentle left curve
    slow = np.stack((1.0 * t, np.zeros(8), np.zeros(8)), axis=-1)
    out = braking_copies(np.stack((fast, slow)), 10.0, (2.0, 5.0))
    assert out.shape == (4, 8, 3)
    stop_at = [10.0 * 4.0 - 2.0 * 4.0**2 / 2, 10.0**2 / (2 * 5.0)]  # 24 m by the last pose (4 s); stopped at 10 m
    for d, copy in enumerate((out[0], out[2])):
        arc = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(np.vstack(([0, 0], copy[:, :2])), axis=0),
                                                              axis=1))))
        assert arc[-1] == pytest.approx(stop_at[d], abs=0.05) and np.all(np.diff(arc) >= -1e-9)
        # on the path: the curve's y is the same function of x as the candidate's
        np.testing.assert_allclose(copy[:, 1], 0.1 * (copy[:, 0] / 10.0) ** 2, atol=0.02)
    np.testing.assert_allclose(out[1], slow, atol=1e-5)  # at 1 m/s braking from 10 m/s never binds
    np.testing.assert_allclose(out[3], slow, atol=1e-5)
    assert braking_copies(np.stack((fast,)), 0.0, (3.0,))[0, :, :2] == pytest.approx(np.zeros((8, 2)), abs=1e-5)
    assert braking_copies(np.stack((fast,)), 10.0, ()).shape == (0, 8, 3)


def test_braking_copies_join_the_choice_behind_the_decoded_sets(data, vocab) -> None:
    """brake_decels: the decoded candidates, then one braking copy of each per deceleration with its classifier
    score; goal_free_margin still holds back the goal-free candidates and their copies, not the goal's copies."""
    torch.manual_seed(0)
    net = PlannerNet(PlannerConfig.from_preset(PRESET, brake_decels=[3.0]), vocab.anchors, vocab.vocab_id).eval()
    assert net.cfg.brake_decels == (3.0,)
    sample = {k: v[0] for k, v in data.items()}
    mu, b = np.array([20.0, 1.0]), np.array([1.0, 1.0])
    out = net.infer(sample, mu=mu, b=b)
    n = 2 * PRESET.n_anchors
    assert out["candidates"].shape[0] == 2 * n
    np.testing.assert_array_equal(out["candidate_scores"][n:], out["candidate_scores"][:n])
    speed = float(sample["ego_status"][EGO_VX])
    np.testing.assert_allclose(out["candidates"][n:], braking_copies(out["candidates"][:n], speed, (3.0,)))
    cands = np.zeros((80, 8, 3))
    scores = np.full(80, 0.1)
    scores[65] = 0.9  # the braking copy of goal-free candidate 25
    scores[45] = 0.5  # the braking copy of goal candidate 5
    net.cfg.goal_free_margin = 1.0
    assert net.choose(scores, cands, mu, None, None) == 45
    net.cfg.goal_free_margin = 0.0
    assert net.choose(scores, cands, mu, None, None) == 65
    with pytest.raises(ValueError, match="brake_decels"):
        PlannerConfig.from_preset(PRESET, brake_decels=(0.0,))


def test_goal_term_in_mode_selection_follows_a_confident_goal_only() -> None:
    cands = np.zeros((3, 8, 3))
    cands[:, -1, :2] = [[40.0, 0.0], [40.0, 4.0], [40.0, -4.0]]
    scores = np.array([0.6, 0.3, 0.1])
    mu = np.array([40.0, 3.5])
    assert select_mode(scores, cands, mu, np.array([0.5, 0.5]), 0.0) == 0  # weight 0: the top score
    assert select_mode(scores, cands, None, None, 1.0) == 0  # no goal: the top score
    assert select_mode(scores, cands, mu, np.array([0.5, 0.5]), 1.0) == 1  # confident goal: the mode ending there
    assert select_mode(scores, cands, mu, np.array([50.0, 50.0]), 1.0) == 0  # uncertain goal: the classifier's


def test_goal_select_weight_reaches_the_plan(data, vocab) -> None:
    torch.manual_seed(0)
    net = PlannerNet(PlannerConfig.from_preset(PRESET), vocab.anchors, vocab.vocab_id).eval()
    sample = {k: v[0] for k, v in data.items()}
    mu, b = np.array([30.0, 6.0]), np.array([0.3, 0.3])
    top = net.infer(sample, mu=mu, b=b)
    net.cfg.goal_select_weight = 5.0
    out = net.infer(sample, mu=mu, b=b)
    ends = out["candidates"][:, -1, :2]
    assert out["best_index"] == select_mode(out["candidate_scores"], out["candidates"], mu, b, 5.0)
    assert np.abs(ends[out["best_index"]] - mu).sum() <= np.abs(ends[top["best_index"]] - mu).sum()
    np.testing.assert_array_equal(out["poses"], out["candidates"][out["best_index"]])
    with pytest.raises(ValueError, match="goal_select_weight"):
        PlannerConfig.from_preset(PRESET, goal_select_weight=-1.0)


def test_legacy_planner_config_keeps_its_behaviour() -> None:
    cfg = PlannerConfig.from_preset(PRESET)
    old = {k: v for k, v in cfg.to_dict().items() if k not in LEGACY_DEFAULTS}
    legacy = PlannerConfig.from_dict(old)
    assert legacy.output_ref == "noisy" and legacy.pose_embed_scale_m == 100.0 and not legacy.goal_gate
    assert PlannerConfig.from_dict(cfg.to_dict()) == cfg
