"""The fast planner: perception -> guidance injection -> truncated diffusion decoder (DiffusionDrive).

20 trajectory anchors are noised to a small timestep and denoised in 2 DDIM steps by a cascade decoder
(BEV point-sampling attention, guidance injection, agent and ego cross-attention, FFN, timestep FiLM,
per-anchor classification and trajectory regression). Guidance (mu, b) enters twice, as in the released
code: an embedding of (mu, b) added to every anchor query, and the BEV feature sampled at mu, scaled by the
confidence sigmoid(MLP(Emb(b))), added residually in every layer. mu=None plans goal-free (mode "none"),
which guidance dropout during training keeps in distribution.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import NamedTuple, TypeVar

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from fast_planner.config import PlannerConfig
from fast_planner.map_guard import BevRaster, check_goal, drivable_probability, on_map_fraction
from fast_planner.score_head import CandidateScoreHead, load_score_head, score_head_path
from modelio.checkpoint import load_weights, read_checkpoint
from perception.blocks import (
    MLP,
    WeightCache,
    attend,
    inference_fast_path,
    project_kv,
    sine_embed,
    single_key_attention,
    timestep_embed,
)
from perception.encoder import PerceptionEncoder, PerceptionOutput, check_input_shapes, prepare_inputs
from perception.sampling import sample_bev
from schemas.features import EGO_VX

PLANNER_KIND = "planner"
B_EMBED_SCALE_M = 10.0  # b is metres of spread; embed it on a 10 m scale
T = TypeVar("T")


class DDIMSchedule(nn.Module):
    """diffusers' DDIM with scaled_linear betas and prediction_type='sample', deterministic (eta = 0)."""

    def __init__(self, cfg: PlannerConfig) -> None:
        super().__init__()
        betas = torch.linspace(cfg.beta_start**0.5, cfg.beta_end**0.5, cfg.num_train_timesteps,
                               dtype=torch.float64) ** 2
        self.register_buffer("alphas_cumprod", torch.cumprod(1.0 - betas, 0).float(), persistent=False)

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        ab = self.alphas_cumprod[t].view(-1, *([1] * (x0.dim() - 1)))
        return ab.sqrt() * x0 + (1 - ab).sqrt() * noise

    def step(self, x0_hat: torch.Tensor, x_t: torch.Tensor, t: int, t_prev: int) -> torch.Tensor:
        ab_t = self.alphas_cumprod[t]
        ab_prev = self.alphas_cumprod[t_prev] if t_prev >= 0 else torch.ones_like(ab_t)
        eps = (x_t - ab_t.sqrt() * x0_hat) / (1 - ab_t).sqrt()
        return ab_prev.sqrt() * x0_hat + (1 - ab_prev).sqrt() * eps


class GuidanceInjection(nn.Module):
    """F_guidance = Phi(F_bev, mu) * sigmoid(MLP(Emb(b))); F_traj += Dropout(MLP(F_guidance))."""

    def __init__(self, cfg: PlannerConfig) -> None:
        super().__init__()
        w = cfg.perception.width
        self.cfg = cfg
        self.value = nn.Linear(cfg.perception.bev_channels, w)
        self.confidence = MLP([2 * (w // 2), w, w])
        self.out = MLP([w, w, w])
        self.drop = nn.Dropout(cfg.dropout)

    def guidance_feature(self, bev: torch.Tensor, mu: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        pc = self.cfg.perception
        sampled = F.relu(self.value(sample_bev(bev, mu[:, None], pc.bev_x_range, pc.bev_y_range)))[:, 0]
        if self.cfg.guidance == "deterministic":  # GoalFlow-like M1: the goal is taken as certain
            return sampled
        w = self.cfg.perception.width
        conf = torch.sigmoid(self.confidence(sine_embed(b, w // 2, scale_m=B_EMBED_SCALE_M)))
        return sampled * conf

    def forward(self, q: torch.Tensor, g_feat: torch.Tensor, has_goal: torch.Tensor) -> torch.Tensor:
        return q + self.drop(self.out(g_feat))[:, None] * has_goal.view(-1, 1, 1)


def diffusion_noise(shape: tuple[int, ...], kind: str, generator: torch.Generator | None) -> torch.Tensor:
    """Standard-normal noise per pose, (..., T, 2): "iid" per pose, or "smooth": an offset plus a drift that grows
    along the plan, z0 + z1 * tau with tau = (i + 1) / T, rescaled to unit variance per pose. Smooth noise moves a
    whole plan sideways or bends it, but never makes it zig-zag."""
    if kind == "iid":
        return torch.randn(shape, generator=generator, device="cpu")
    if kind == "none":
        return torch.zeros(shape)
    horizon = shape[-2]
    z = torch.randn((2, *shape[:-2], 1, shape[-1]), generator=generator, device="cpu")
    tau = (torch.arange(horizon, dtype=torch.float32) + 1) / horizon
    tau = tau.view(*([1] * (len(shape) - 2)), horizon, 1)
    return (z[0] + z[1] * tau) / torch.sqrt(1 + tau**2)


def b_features(b: torch.Tensor, w: int) -> torch.Tensor:
    """b as the network sees it: a sine embedding on a 10 m scale plus log(b), (B, 2) -> (B, w + 2)."""
    return torch.cat((sine_embed(b, w // 2, scale_m=B_EMBED_SCALE_M), torch.log(b.clamp(min=1e-3))), dim=-1)


def goal_log_likelihood(candidates: np.ndarray, mu: np.ndarray, b: np.ndarray | None) -> np.ndarray:
    """(A,) log Laplace(end | mu, b) up to a constant (b None: 1 m; b floored at 0.1 m)."""
    scale = np.maximum(np.ones(2) if b is None else np.asarray(b, np.float64).reshape(2), 0.1)
    return -(np.abs(candidates[:, -1, :2] - np.asarray(mu, np.float64).reshape(2)) / scale).sum(axis=1)


def select_mode(scores: np.ndarray, candidates: np.ndarray, mu: np.ndarray | None, b: np.ndarray | None,
                weight: float) -> int:
    """The index of the plan to drive: the top-scoring candidate, or with weight W > 0 and a goal the one
    maximising log score + W * log Laplace(end | mu, b). A confident goal then picks the mode that ends near
    it; an uncertain one (large b) leaves the classifier's choice."""
    if weight <= 0 or mu is None:
        return int(np.argmax(scores))
    ll = goal_log_likelihood(candidates, mu, b)
    return int(np.argmax(np.log(np.maximum(scores, 1e-6)) + weight * ll))


def candidate_sets(goal: T | None, seed: int, cfg: PlannerConfig) -> list[tuple[T | None, int]]:
    """(goal terms, noise seed) of each set of n_anchors candidates one inference decodes, in order: noise_draws
    draws with the goal (seed, seed + 1, ...), then with goal_free_modes and a goal the same draws goal-free.
    Eager and ONNX Runtime both decode these, so their candidates line up."""
    sets: list[tuple[T | None, int]] = [(goal, seed + i) for i in range(cfg.noise_draws)]
    if goal is not None and cfg.goal_free_modes:
        sets += [(None, seed + i) for i in range(cfg.noise_draws)]
    return sets


def braking_copies(cands: np.ndarray, speed: float, decels: tuple[float, ...], pose_dt_s: float = 0.5) -> np.ndarray:
    """(A, T, 3) candidates -> (len(decels) * A, T, 3): for each deceleration a copy of every candidate on its own
    path (the polyline from the ego at the origin through its poses), at each pose no farther along it than
    braking from `speed` at that rate reaches by then; a candidate already slower is copied unchanged."""
    a_n, t_n = cands.shape[:2]
    if not decels or a_n == 0:
        return np.zeros((0, t_n, 3), cands.dtype)
    pts = np.concatenate((np.zeros((a_n, 1, 3), cands.dtype), cands), axis=1)
    pts[..., 2] = np.unwrap(pts[..., 2], axis=1)
    seg = np.linalg.norm(np.diff(pts[..., :2], axis=1), axis=-1)
    # arc length at each point, made strictly increasing (np.interp needs it; a standing candidate repeats points)
    arc = np.concatenate((np.zeros((a_n, 1)), np.cumsum(seg, axis=1)), axis=1) + 1e-6 * np.arange(t_n + 1)
    t = pose_dt_s * np.arange(1, t_n + 1)
    v = max(float(speed), 0.0)
    out = np.empty((len(decels), a_n, t_n, 3), cands.dtype)
    for d, dec in enumerate(decels):
        reach = np.where(t < v / dec, v * t - 0.5 * dec * t**2, v * v / (2 * dec))
        target = np.minimum(arc[:, 1:], reach[None])
        for i in range(a_n):
            for k in range(3):
                out[d, i, :, k] = np.interp(target[i], arc[i], pts[i, :, k])
    return out.reshape(len(decels) * a_n, t_n, 3)


def with_braking(scores: np.ndarray, cands: np.ndarray, ego_status: np.ndarray,
                 cfg: PlannerConfig) -> tuple[np.ndarray, np.ndarray]:
    """The decoded candidates followed by their braking copies (cfg.brake_decels, from the ego's speed in
    ego_status), each copy with its candidate's classifier score: eager and ONNX Runtime both choose among these."""
    if not cfg.brake_decels:
        return scores, cands
    speed = float(np.asarray(ego_status, np.float64).reshape(-1)[EGO_VX])
    copies = braking_copies(cands, speed, cfg.brake_decels)
    return np.concatenate([scores] * (1 + len(cfg.brake_decels))), np.concatenate((cands, copies))


class DecoderLayer(nn.Module):
    """One cascade layer; returns refined query, class logits (B,A) and trajectories (B,A,T,3).

    Each layer is given the trajectories it refines (`base`: the clean references, or the noisy poses with
    output_ref="noisy", then the previous layer's output) and returns base + offset, plus, with goal_gate, a
    fraction gate(q) of the way from each plan's end to mu at every pose: a goal shift then moves the plan by
    what the network learned to trust of it (the gate sees b through the query)."""

    def __init__(self, cfg: PlannerConfig) -> None:
        super().__init__()
        w, pc = cfg.perception.width, cfg.perception
        self.cfg = cfg
        self.bev_value = nn.Linear(pc.bev_channels, w)
        self.point_weights = nn.Linear(w, cfg.horizon)
        nn.init.zeros_(self.point_weights.weight)
        nn.init.zeros_(self.point_weights.bias)
        self.bev_out = nn.Linear(w, w)
        self.norm0 = nn.LayerNorm(w)
        self.inject = GuidanceInjection(cfg) if cfg.guidance != "none" else None
        self.agent_attn = nn.MultiheadAttention(w, cfg.heads, dropout=cfg.dropout, batch_first=True)
        self.norm1 = nn.LayerNorm(w)
        self.ego_attn = nn.MultiheadAttention(w, cfg.heads, dropout=cfg.dropout, batch_first=True)
        self.norm2 = nn.LayerNorm(w)
        self.ffn = MLP([w, 2 * w, w])
        self.norm3 = nn.LayerNorm(w)
        self.film = nn.Sequential(nn.Mish(), nn.Linear(w, 2 * w))
        self.drop = nn.Dropout(cfg.dropout)
        self.cls_head = nn.Sequential(nn.Linear(w, w), nn.ReLU(inplace=True), nn.LayerNorm(w), nn.Linear(w, 1))
        nn.init.constant_(self.cls_head[-1].bias, -4.595)  # prior 0.01, as DiffusionDrive
        self.reg_head = MLP([w, w, w, cfg.horizon * 3])
        self.gate_head = None
        if cfg.goal_gate and cfg.guidance != "none":
            self.gate_head = nn.Linear(w, cfg.horizon * 2)
            nn.init.zeros_(self.gate_head.weight)
            nn.init.constant_(self.gate_head.bias, -2.0)  # starts by trusting the goal little (gate 0.12)

    def _bev_points(self, q: torch.Tensor, xy: torch.Tensor, bev: torch.Tensor, train: bool) -> torch.Tensor:
        b, a, t, _ = xy.shape
        pc = self.cfg.perception
        feats = F.relu(self.bev_value(sample_bev(bev, xy.reshape(b, a * t, 2), pc.bev_x_range,
                                                 pc.bev_y_range))).view(b, a, t, -1)
        wts = torch.softmax(self.point_weights(q), dim=-1)[..., None]
        out = self.bev_out((feats * wts).sum(2))
        return self.norm0(q + (self.drop(out) if train else out))

    def _heads(self, q: torch.Tensor, base: torch.Tensor, goal: tuple | None
               ) -> tuple[torch.Tensor, torch.Tensor]:
        b, a, t, _ = base.shape
        logits = self.cls_head(q).squeeze(-1)
        reg = self.reg_head(q).view(b, a, t, 3)
        xy = base + reg[..., :2]
        if self.gate_head is not None and goal is not None:
            mu, has_goal = goal
            gate = torch.sigmoid(self.gate_head(q)).view(b, a, t, 2)
            xy = xy + gate * (mu[:, None, None, :] - base[:, :, -1:, :]) * has_goal.view(-1, 1, 1, 1)
        return logits, torch.cat((xy, torch.pi * torch.tanh(reg[..., 2:])), dim=-1)

    def forward(self, q: torch.Tensor, xy: torch.Tensor, per: PerceptionOutput, t_emb: torch.Tensor,
                g_feat: torch.Tensor | None, has_goal: torch.Tensor | None, goal: tuple | None = None
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        q = self._bev_points(q, xy, per.bev, train=True)
        if self.inject is not None and g_feat is not None:
            q = self.inject(q, g_feat, has_goal)
        q = self.norm1(q + self.drop(self.agent_attn(q, per.agent_queries, per.agent_queries, need_weights=False)[0]))
        q = self.norm2(q + self.drop(self.ego_attn(q, per.ego_query, per.ego_query, need_weights=False)[0]))
        q = self.norm3(q + self.ffn(q))
        scale, shift = self.film(t_emb)[:, None].chunk(2, dim=-1)
        q = q * (1 + scale) + shift
        logits, traj = self._heads(q, xy, goal)
        return q, logits, traj

    def infer_context(self, per: PerceptionOutput, g_feat: torch.Tensor | None,
                      has_goal: torch.Tensor | None) -> tuple:
        """The terms of this layer that stay the same in every denoising step of one inference (eval, no grad):
        agent keys/values, the ego attention output (one key, so independent of the query) and the injected
        guidance residual."""
        k, v = project_kv(self.agent_attn, per.agent_queries)
        ego = single_key_attention(self.ego_attn, per.ego_query)
        inj = None
        if self.inject is not None and g_feat is not None:
            inj = self.inject.out(g_feat)[:, None] * has_goal.view(-1, 1, 1)
        return k, v, ego, inj

    def forward_infer(self, q: torch.Tensor, xy: torch.Tensor, bev: torch.Tensor,
                      scale_shift: tuple[torch.Tensor, torch.Tensor], ctx: tuple, goal: tuple | None = None
                      ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """`forward` in eval mode without autograd, with the step-invariant terms of `infer_context`."""
        q = self._bev_points(q, xy, bev, train=False)
        k, v, ego, inj = ctx
        if inj is not None:
            q = q + inj
        q = self.norm1(q + attend(self.agent_attn, q, k, v))
        q = self.norm2(q + ego)
        q = self.norm3(q + self.ffn(q))
        scale, shift = scale_shift
        q = q * (1 + scale) + shift
        logits, traj = self._heads(q, xy, goal)
        return q, logits, traj


class GoalTerms(NamedTuple):
    """What one inference's goal contributes: the goal (mu, b, has_goal) and the terms computed from it once.

    Not the `schemas.messages.Guidance` message: this is the planner network's view of its decoded goal.
    """

    mu: torch.Tensor
    b: torch.Tensor
    has_goal: torch.Tensor
    goal_q: torch.Tensor | None  # (B, w): the one-vector goal embedding (goal_per_anchor False)
    g_feat: torch.Tensor  # (B, w): F_guidance, the BEV at mu scaled by the confidence in b
    goal_emb: torch.Tensor | None  # (B, 2w + 2): embeddings of mu and b the per-anchor goal features share


class PlannerNet(nn.Module):
    """Perception + anchor queries (+ goal features) + truncated-diffusion cascade decoder."""

    def __init__(self, cfg: PlannerConfig, anchors: np.ndarray, vocab_id: str | None = None) -> None:
        super().__init__()
        anchors = np.asarray(anchors, dtype=np.float32)
        if anchors.shape[:2] != (cfg.n_anchors, cfg.horizon) or anchors.shape[2] < 2:
            raise ValueError(f"anchors must be ({cfg.n_anchors}, {cfg.horizon}, 2|3), got {anchors.shape}")
        self.cfg = cfg
        self.vocab_id = vocab_id
        self.attach_score_head(None)
        self.register_buffer("anchors", torch.from_numpy(anchors[..., :2].copy()))
        lo = torch.tensor([cfg.traj_x_range[0], cfg.traj_y_range[0]])
        hi = torch.tensor([cfg.traj_x_range[1], cfg.traj_y_range[1]])
        self.register_buffer("norm_lo", lo, persistent=False)
        self.register_buffer("norm_hi", hi, persistent=False)
        self.schedule = DDIMSchedule(cfg)
        self.perception = PerceptionEncoder(cfg.perception)
        w = cfg.perception.width
        self.point_dim = max(8, w // 8) // 2 * 2  # sine dims per coordinate of each anchor point
        n_pose_embeds = 2 if cfg.output_ref == "clean" else 1  # (reference, noise) or the noisy poses alone
        self.anchor_encoder = nn.Sequential(nn.Linear(cfg.horizon * 2 * self.point_dim * n_pose_embeds, w),
                                            nn.ReLU(inplace=True), nn.LayerNorm(w), nn.Linear(w, w))
        self.time_mlp = nn.Sequential(nn.Linear(w, 4 * w), nn.Mish(), nn.Linear(4 * w, w))
        self.goal_encoder = None
        if cfg.guidance != "none":
            goal_in = 3 * w + 2 if cfg.goal_per_anchor else 2 * w
            self.goal_encoder = MLP([goal_in, w, w], layer_norm=True)
        self.layers = nn.ModuleList(DecoderLayer(cfg) for _ in range(cfg.decoder_layers))
        self._cache = WeightCache()  # inference: timestep FiLM terms and normalised anchors

    # -- normalisation of xy for the diffusion process
    def normalize(self, xy: torch.Tensor) -> torch.Tensor:
        return 2 * (xy - self.norm_lo) / (self.norm_hi - self.norm_lo) - 1

    def denormalize(self, z: torch.Tensor) -> torch.Tensor:
        return (z + 1) / 2 * (self.norm_hi - self.norm_lo) + self.norm_lo

    def encode(self, inputs: dict[str, torch.Tensor], with_aux: bool = True) -> PerceptionOutput:
        return self.perception(inputs["camera"], inputs["lidar"], inputs["ego_status"], with_aux=with_aux)

    def guidance_terms(self, per: PerceptionOutput, mu: torch.Tensor | None, b: torch.Tensor | None,
                       has_goal: torch.Tensor | None) -> GoalTerms | None:
        """The goal's terms, or None for goal-free planning."""
        if self.goal_encoder is None or mu is None:
            return None
        bsz = mu.shape[0]
        if has_goal is None:
            has_goal = torch.ones(bsz, device=mu.device)
        has_goal = has_goal.float()
        if b is None or self.cfg.guidance == "deterministic":
            b = torch.zeros_like(mu)
        w, scale = self.cfg.perception.width, self.cfg.goal_embed_scale_m
        goal_q = goal_emb = None
        if self.cfg.goal_per_anchor:
            goal_emb = torch.cat((sine_embed(mu, w // 2, scale_m=scale), b_features(b, w)), dim=-1)
        else:
            emb = torch.cat((sine_embed(mu, w // 2, scale_m=scale), sine_embed(b, w // 2, scale_m=B_EMBED_SCALE_M)),
                            dim=-1)
            goal_q = self.goal_encoder(emb) * has_goal[:, None]
        g_feat = self.layers[0].inject.guidance_feature(per.bev, mu, b)
        return GoalTerms(mu, b, has_goal, goal_q, g_feat, goal_emb)

    def queries(self, noisy_xy: torch.Tensor, ref_xy: torch.Tensor, guidance: GoalTerms | None) -> torch.Tensor:
        """Anchor queries (B, A, w): the reference poses and their noise (or the noisy poses alone), plus the goal
        as seen from each reference's end."""
        b, a = noisy_xy.shape[:2]
        scale = self.cfg.pose_embed_scale_m
        if self.cfg.output_ref == "clean":
            pose = torch.cat((sine_embed(ref_xy, self.point_dim, scale_m=scale),
                              sine_embed(noisy_xy - ref_xy, self.point_dim, scale_m=scale)), dim=-1)
        else:
            pose = sine_embed(noisy_xy, self.point_dim, scale_m=scale)
        q = self.anchor_encoder(pose.reshape(b, a, -1))
        if guidance is None:
            return q
        if guidance.goal_q is not None:
            return q + guidance.goal_q[:, None]
        w, scale = self.cfg.perception.width, self.cfg.goal_embed_scale_m
        delta = guidance.mu[:, None] - ref_xy[:, :, -1]  # (B, A, 2): where the goal is from each plan's end
        emb = torch.cat((sine_embed(delta, w // 2, scale_m=scale), guidance.goal_emb[:, None].expand(-1, a, -1)),
                        dim=-1)
        return q + self.goal_encoder(emb) * guidance.has_goal.view(-1, 1, 1)

    def _goal(self, guidance: GoalTerms | None) -> tuple | None:
        return None if guidance is None else (guidance.mu, guidance.has_goal)

    def decode(self, per: PerceptionOutput, noisy_xy: torch.Tensor, ref_xy: torch.Tensor, t: torch.Tensor,
               guidance: GoalTerms | None) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """noisy_xy, ref_xy (B,A,T,2) metres, t (B,) -> per layer (logits (B,A), trajectories (B,A,T,3))."""
        q = self.queries(noisy_xy, ref_xy, guidance)
        t_emb = self.time_mlp(timestep_embed(t, self.cfg.perception.width))
        xy = ref_xy if self.cfg.output_ref == "clean" else noisy_xy
        g_feat = None if guidance is None else guidance.g_feat
        has_goal = None if guidance is None else guidance.has_goal
        outs = []
        for layer in self.layers:
            q, logits, traj = layer(q, xy, per, t_emb, g_feat, has_goal, self._goal(guidance))
            outs.append((logits, traj))
            xy = traj[..., :2].detach()
        return outs

    def _noised(self, ref_xy: torch.Tensor, t: torch.Tensor, generator: torch.Generator | None,
                noise: torch.Tensor | None = None) -> torch.Tensor:
        """ref (B,A,T,2) metres noised to timestep t in normalised space (clamped to [-1, 1]), back in metres.
        `noise` given (an exported graph takes it as an input) replaces the draw from `generator`."""
        x0 = self.normalize(ref_xy)
        if noise is None:
            noise = diffusion_noise(tuple(x0.shape), self.cfg.noise, generator).to(x0.device)
        return self.denormalize(self.schedule.add_noise(x0, noise, t).clamp(-1, 1))

    def forward_train(self, inputs: dict[str, torch.Tensor], mu: torch.Tensor | None, b: torch.Tensor | None,
                      has_goal: torch.Tensor | None, generator: torch.Generator | None = None) -> dict:
        """Noise the anchors (half of them first moved by a smooth reference jitter) to t ~ U[0, train_t_max) and
        decode; returns layer outputs and perception."""
        per = self.encode(inputs)
        bsz = inputs["ego_status"].shape[0]
        dev = self.anchors.device
        t = torch.randint(0, self.cfg.train_t_max, (bsz,), generator=generator, device="cpu").to(dev)
        ref = self.anchors[None].expand(bsz, -1, -1, -1)
        if self.cfg.ref_jitter_m > 0 and self.cfg.output_ref == "clean":
            jitter = diffusion_noise(tuple(ref.shape), "smooth", generator).to(dev) * self.cfg.ref_jitter_m
            keep = (torch.rand(bsz, generator=generator) < 0.5).to(dev).view(-1, 1, 1, 1)
            ref = ref + jitter * keep
        noisy = self._noised(ref, t, generator)
        guidance = self.guidance_terms(per, mu, b, has_goal)
        return {"layers": self.decode(per, noisy, ref, t, guidance), "perception": per}

    def sample(self, per: PerceptionOutput, mu: torch.Tensor | None, b: torch.Tensor | None,
               has_goal: torch.Tensor | None = None, generator: torch.Generator | None = None
               ) -> tuple[torch.Tensor, torch.Tensor]:
        """Truncated DDIM: anchors noised to trunc_t, infer_steps steps down to t = 0. -> (logits, trajectories)."""
        return self._sample_with(per, self.guidance_terms(per, mu, b, has_goal), generator)

    @torch.inference_mode()
    def infer(self, sample: dict[str, np.ndarray], mu: np.ndarray | None = None,
              b: np.ndarray | None = None, seed: int = 0, features: bool = False) -> dict:
        """Single-sample inference for the service; mu None = goal-free planning (mode none). The noise seed is
        fixed (0) by default, so the same inputs give the same plan in every frame and on every replay.
        `features`: also return the BEV features ("bev", (1, C, h, w)), which the score head's training reads."""
        was_training = self.training
        if was_training:  # eval()/train() walk every submodule: only when needed (~3 ms on the tiny preset)
            self.eval()
        dev = self.anchors.device
        inputs = prepare_inputs(sample, dev)
        check_input_shapes(inputs, self.cfg.perception)
        mu_t = b_t = None
        if mu is not None:
            mu_t = torch.as_tensor(np.asarray(mu, dtype=np.float32).reshape(1, 2), device=dev)
            if not torch.isfinite(mu_t).all():
                raise ValueError("mu must be finite")
            if b is not None:
                b_t = torch.as_tensor(np.asarray(b, dtype=np.float32).reshape(1, 2), device=dev)
                if not (torch.isfinite(b_t).all() and (b_t > 0).all()):
                    raise ValueError("b must be finite and > 0")
        t0 = time.perf_counter()
        per = self.encode(inputs, with_aux=False)
        t1 = time.perf_counter()
        prob = self.drivable_map(per.bev)
        mu, goal_check = self.guard_goal(mu, prob)
        if goal_check == "dropped":
            mu_t = b_t = None
        elif goal_check == "snapped":
            mu_t = torch.as_tensor(np.asarray(mu, dtype=np.float32).reshape(1, 2), device=dev)
        strength = None if mu_t is None else torch.full((1,), self.cfg.goal_strength, device=dev)
        guidance = self.guidance_terms(per, mu_t, b_t, strength)
        t2 = time.perf_counter()
        decoded = [self._sample_with(per, goal_terms, torch.Generator().manual_seed(draw_seed))
                   for goal_terms, draw_seed in candidate_sets(guidance, seed, self.cfg)]
        logits, traj = torch.cat([lg for lg, _ in decoded], dim=1), torch.cat([tr for _, tr in decoded], dim=1)
        t3 = time.perf_counter()
        if was_training:
            self.train()
        ego_status = inputs["ego_status"][0].float().cpu().numpy()
        scores, cands = with_braking(torch.sigmoid(logits[0]).cpu().numpy(), traj[0].float().cpu().numpy(),
                                     ego_status, self.cfg)
        best = self.choose(scores, cands, mu, None if mu is None else b, prob, per.bev, ego_status)
        out = {"poses": cands[best].copy(), "candidate_scores": scores, "candidates": cands,
               "best_index": best, "goal": mu, "goal_check": goal_check,
               "timings": {"perception": (t1 - t0) * 1e3, "injection": (t2 - t1) * 1e3,
                           "diffusion": (t3 - t2) * 1e3}}
        if features:
            out["bev"] = per.bev.float().cpu().numpy()
        return out

    def attach_score_head(self, head: CandidateScoreHead | None) -> None:
        """Use `head` to pick the driven candidate (None: the classifier alone). Kept outside the module tree on
        purpose: the head is its own file, so the planner's state_dict and ONNX fingerprint stay the same."""
        object.__setattr__(self, "score_head", head)

    # -- the map guard (fast_planner/map_guard.py): shared by eager and ONNX Runtime
    def drivable_map(self, bev: torch.Tensor | np.ndarray) -> np.ndarray | None:
        """(H, W) predicted drivable probability of one sample's BEV features, or None when no guard is on."""
        if not (self.cfg.map_goal_check or self.cfg.map_select):
            return None
        with torch.inference_mode():
            feat = torch.as_tensor(np.asarray(bev) if isinstance(bev, np.ndarray) else bev)
            sem = self.perception.semantic_head(feat.to(self.anchors.device, torch.float32).contiguous())
            sem = F.interpolate(sem, size=self.cfg.perception.bev_hw, mode="bilinear", align_corners=False)
        return drivable_probability(sem[0].float().cpu().numpy())

    def _raster(self) -> BevRaster:
        pc = self.cfg.perception
        return BevRaster(tuple(pc.bev_x_range), tuple(pc.bev_y_range))

    def guard_goal(self, mu: np.ndarray | None, prob: np.ndarray | None) -> tuple[np.ndarray | None, str]:
        """(goal to inject, "kept" | "snapped" | "dropped" | "off"): the goal checked against the predicted map."""
        if mu is None or prob is None or not self.cfg.map_goal_check:
            return mu, "off"
        return check_goal(mu, prob, self._raster(), getattr(self, "vocabulary", None), self.cfg.map_threshold)

    def choose(self, scores: np.ndarray, cands: np.ndarray, mu: np.ndarray | None, b: np.ndarray | None,
               prob: np.ndarray | None, bev: torch.Tensor | np.ndarray | None = None,
               ego_status: np.ndarray | None = None) -> int:
        """The candidate to drive. With a score head (fast_planner/score_head.py) the one maximising its
        selection score (plus the goal term of `select_mode`; the goal-free candidates, when a goal gave them
        company, less goal_free_margin), else `select_mode`; with map_select only among the candidates wholly on
        the predicted drivable area, when any is."""
        idx = np.arange(len(scores))
        free_penalty = np.zeros(len(scores))  # nats off each candidate's selection score
        n_goal = self.cfg.n_anchors * self.cfg.noise_draws  # the goal's candidates come first (candidate_sets),
        n_decoded = len(scores) // (1 + len(self.cfg.brake_decels))  # then the goal-free, then braking copies
        if mu is not None:
            free_penalty[(idx % n_decoded) >= n_goal] = self.cfg.goal_free_margin
        if prob is not None and self.cfg.map_select:
            ok = np.flatnonzero(on_map_fraction(cands, prob, self._raster(), self.cfg.map_threshold) >= 1.0)
            if ok.size:
                idx = ok
        head = getattr(self, "score_head", None)
        if head is not None and bev is not None and ego_status is not None:
            sel = head.selection_scores(scores[idx], head.predict(bev, cands[idx], ego_status))
            if self.cfg.goal_select_weight > 0 and mu is not None:
                sel = sel + self.cfg.goal_select_weight * goal_log_likelihood(cands[idx], mu, b)
            return int(idx[int(np.argmax(sel - free_penalty[idx]))])
        tilted = scores[idx] * np.exp(-free_penalty[idx])
        return int(idx[select_mode(tilted, cands[idx], mu, b, self.cfg.goal_select_weight)])

    def _film_terms(self, t: int) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """Per layer (scale, shift) of the timestep FiLM at timestep t, (1, 1, w) each (cached: weights only)."""
        def compute() -> list[tuple[torch.Tensor, torch.Tensor]]:
            t_emb = self.time_mlp(timestep_embed(torch.full((1,), t, device=self.anchors.device),
                                                 self.cfg.perception.width))
            return [tuple(layer.film(t_emb)[:, None].chunk(2, dim=-1)) for layer in self.layers]

        sources = [*self.time_mlp.parameters(), *(p for layer in self.layers for p in layer.film.parameters())]
        return self._cache.get(("film", t), sources, compute)

    def _steps(self) -> list[int]:
        """The DDIM timesteps, memoised per (trunc_t, infer_steps): a plain list an exporter can trace through."""
        key = (self.cfg.trunc_t, self.cfg.infer_steps)
        memo = getattr(self, "_steps_memo", None)
        if memo is None or memo[0] != key:
            memo = (key, torch.linspace(self.cfg.trunc_t, 0, self.cfg.infer_steps).round().long().tolist())
            self._steps_memo = memo
        return list(memo[1])

    def _next_step(self, traj: torch.Tensor, x_t: torch.Tensor, t: int, t_prev: int
                   ) -> tuple[torch.Tensor, torch.Tensor]:
        """DDIM from the layer output at t to t_prev: (noisy poses, their clean reference) in metres."""
        x0_hat = self.normalize(traj[..., :2]).clamp(-1, 1)
        x_prev = self.schedule.step(x0_hat, self.normalize(x_t), t, t_prev)
        return self.denormalize(x_prev), traj[..., :2]

    def _sample_fast(self, per: PerceptionOutput, guidance: GoalTerms | None, generator: torch.Generator | None,
                     noise: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """`_sample_with` for eval mode without autograd: step-invariant terms computed once per inference,
        timestep terms once per weights; the same arithmetic otherwise. `noise` as in `_noised`."""
        bsz = per.bev.shape[0]
        dev = self.anchors.device
        steps = self._steps()
        ref = self.anchors[None].expand(bsz, -1, -1, -1)
        noisy = self._noised(ref, torch.full((bsz,), steps[0], device=dev), generator, noise)
        g_feat = None if guidance is None else guidance.g_feat
        has_goal = None if guidance is None else guidance.has_goal
        ctxs = [layer.infer_context(per, g_feat, has_goal) for layer in self.layers]
        goal = self._goal(guidance)
        logits = traj = None
        for i, t in enumerate(steps):
            q = self.queries(noisy, ref, guidance)
            xy = ref if self.cfg.output_ref == "clean" else noisy
            for layer, ctx, film in zip(self.layers, ctxs, self._film_terms(t), strict=True):
                q, logits, traj = layer.forward_infer(q, xy, per.bev, film, ctx, goal)
                xy = traj[..., :2]
            if i + 1 < len(steps):
                noisy, ref = self._next_step(traj, noisy, t, steps[i + 1])
        return logits, traj

    def _sample_with(self, per: PerceptionOutput, guidance: GoalTerms | None, generator: torch.Generator
                     ) -> tuple[torch.Tensor, torch.Tensor]:
        if inference_fast_path(self):
            return self._sample_fast(per, guidance, generator)
        bsz = per.bev.shape[0]
        dev = self.anchors.device
        steps = self._steps()
        ref = self.anchors[None].expand(bsz, -1, -1, -1)
        noisy = self._noised(ref, torch.full((bsz,), steps[0], device=dev), generator)
        logits = traj = None
        for i, t in enumerate(steps):
            logits, traj = self.decode(per, noisy, ref, torch.full((bsz,), t, device=dev), guidance)[-1]
            if i + 1 < len(steps):
                noisy, ref = self._next_step(traj, noisy, t, steps[i + 1])
        return logits, traj


def load_planner(path: str | Path, preset: str | None = None, vocab_id: str | None = None,
                 device: str | torch.device = "cpu", score_head: bool = True) -> PlannerNet:
    """Load a planner checkpoint written by `mimir train planner`; ValueError / FileNotFoundError on mismatch.
    score_head=False leaves the head file beside it unread (a head about to be retrained may be stale)."""
    ckpt = read_checkpoint(path, PLANNER_KIND, preset=preset, vocab_id=vocab_id)
    cfg = PlannerConfig.from_dict(ckpt["config"])
    net = PlannerNet(cfg, ckpt["anchors"], ckpt["vocab_id"])
    load_weights(net, ckpt, path)
    if ckpt.get("vocabulary") is None:
        raise ValueError(f"{path} carries no goal vocabulary (the goal cache needs it for DAC-KE)")
    net.vocabulary = np.asarray(ckpt["vocabulary"], dtype=np.float32)[:, :2]  # the goal cache's (K, 2) points
    net.perception.channels_last_()  # inference speed only: same weights
    head_path = score_head_path(path)
    net = net.to(device).eval()
    net.attach_score_head(load_score_head(head_path, path, device) if score_head and head_path.is_file() else None)
    return net
