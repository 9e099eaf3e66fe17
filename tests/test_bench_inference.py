"""The inference fast paths (eval + no grad) give the outputs of the training-mode arithmetic, and their
weight caches follow in-place weight changes."""

from __future__ import annotations

import numpy as np
import torch

from mimir.bench.multirate import FrameSource, guidance_net, planner_net
from perception.blocks import WeightCache, attend, project_kv, single_key_attention


def test_attention_helpers_match_multihead_attention() -> None:
    torch.manual_seed(0)
    attn = torch.nn.MultiheadAttention(32, 4, batch_first=True).eval()
    q, kv, one = torch.randn(2, 7, 32), torch.randn(2, 5, 32), torch.randn(2, 1, 32)
    with torch.no_grad():
        ref = attn(q, kv, kv, need_weights=False)[0]
        assert torch.allclose(attend(attn, q, *project_kv(attn, kv)), ref, atol=1e-5)
        ref1 = attn(q, one, one, need_weights=False)[0]
        assert torch.allclose(single_key_attention(attn, one).expand_as(ref1), ref1, atol=1e-5)


def test_weight_cache_recomputes_after_in_place_change() -> None:
    w = torch.ones(3)
    cache, calls = WeightCache(), []
    get = lambda: cache.get("x", [w], lambda: calls.append(1) or w.sum().item())  # noqa: E731
    assert get() == 3.0 and get() == 3.0 and len(calls) == 1
    with torch.no_grad():
        w.mul_(2)
    assert get() == 6.0 and len(calls) == 2


def test_fast_paths_match_the_autograd_paths() -> None:
    """Eval mode with grad enabled takes the plain path; under no_grad/inference_mode the fast one."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # two OpenMP threads on a shared 2-core machine stall for seconds
    try:
        _compare_paths()
    finally:
        torch.set_num_threads(threads)


def _compare_paths() -> None:
    g, p = guidance_net("tiny"), planner_net("tiny")
    sample = FrameSource("tiny").frame(3).to_sample()
    fast_g = g.infer(sample)
    fast_p = p.infer(sample, fast_g["mu"], fast_g["b"], seed=2)
    from perception.encoder import prepare_inputs

    inputs = prepare_inputs(sample)
    with torch.enable_grad():
        slow = g(inputs, with_aux=False)
        per = p.encode(inputs, with_aux=False)
        mu = torch.as_tensor(fast_g["mu"][None])
        b = torch.as_tensor(fast_g["b"][None])
        logits, traj = p.sample(per, mu, b, generator=torch.Generator().manual_seed(2))
    np.testing.assert_allclose(fast_g["mu"], slow["mu"][0].detach().numpy(), atol=1e-4)
    np.testing.assert_allclose(fast_g["dac_scores"], torch.sigmoid(slow["dac_logits"][0]).detach().numpy(), atol=1e-4)
    a = p.cfg.n_anchors  # the goal's candidates (the goal-free set follows them)
    np.testing.assert_allclose(fast_p["candidates"][:a], traj[0].detach().numpy(), atol=1e-4)
    np.testing.assert_allclose(fast_p["candidate_scores"][:a], torch.sigmoid(logits[0]).detach().numpy(), atol=1e-4)


def test_channels_last_keeps_state_dict_and_outputs() -> None:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        g = guidance_net("tiny")  # channels_last, as load_guidance
        plain = type(g)(g.cfg, g.vocabulary, g.vocab_id).eval()
        plain.load_state_dict(g.state_dict())
        assert {k: v.shape for k, v in plain.state_dict().items()} == {k: v.shape for k, v in g.state_dict().items()}
        sample = FrameSource("tiny").frame(1).to_sample()
        a, b = g.infer(sample), plain.infer(sample)
        for key in ("mu", "b", "dac_scores", "mu_next"):
            np.testing.assert_allclose(a[key], b[key], atol=1e-4)
    finally:
        torch.set_num_threads(threads)
