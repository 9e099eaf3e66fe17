"""The slow guidance network: perception -> goal point scorer over the vocabulary -> uncertainty module.

The scorer gives every vocabulary point a distance score (which point is closest to the 4 s end point) and a
DAC score (is the ego footprint there drivable); the best combined point is the raw goal. The uncertainty
module refines it into a Laplace (or, for ablation M2, Gaussian) distribution: mu = raw goal + learned
offset, b = ELU + 1 + eps > 0. The Gamma1/Gamma4 heads predict next frame's goal and its scale so the goal
cache can serve the frame in between without running this network.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from modelio.checkpoint import load_weights, read_checkpoint
from perception.blocks import MLP, WeightCache, inference_fast_path, sine_embed, single_key_attention
from perception.encoder import PerceptionEncoder, PerceptionOutput, check_input_shapes, prepare_inputs
from perception.sampling import sample_bev
from slow_guidance.config import GuidanceConfig

GUIDANCE_KIND = "guidance"
ORACLE_DAC_LOGIT = 30.0  # a known verdict: outweighs any distance term in the selection, still finite


def positive_scale(x: torch.Tensor, min_scale: float) -> torch.Tensor:
    """b = ELU(x) + 1 + eps: strictly positive, smooth, ~linear for large x (as the released code)."""
    return F.elu(x) + 1.0 + min_scale


class GoalScorer(nn.Module):
    """Per-candidate distance and DAC logits: candidate embedding + BEV feature at the candidate + ego status,
    one cross-attention to the scene tokens, two MLP heads."""

    def __init__(self, cfg: GuidanceConfig) -> None:
        super().__init__()
        d, p = cfg.scorer_dim, cfg.perception
        self.cfg = cfg
        self.cand_embed = MLP([d, d, d])
        self.bev_proj = nn.Linear(p.bev_channels, d)
        self.status_proj = nn.Linear(8, d)
        self.mem_proj = nn.Linear(p.width, d)
        self.attn = nn.MultiheadAttention(d, cfg.scorer_heads, batch_first=True)
        self.norm1 = nn.LayerNorm(d)
        self.ffn = MLP([d, 2 * d, d])
        self.norm2 = nn.LayerNorm(d)
        self.dis_head = MLP([d, d // 2, 1])
        self.dac_head = MLP([d, d // 2, 1])
        self._cache = WeightCache()  # inference: the candidate embeddings depend on the weights only

    def candidate_embedding(self, vocab_xy: torch.Tensor) -> torch.Tensor:
        """(K, 2) vocabulary -> (K, d) embeddings; cached in inference (they do not depend on the scene)."""
        def compute() -> torch.Tensor:
            return self.cand_embed(sine_embed(vocab_xy, self.cfg.scorer_dim // 2))

        if not inference_fast_path(self):
            return compute()
        return self._cache.get("cand", [vocab_xy, *self.cand_embed.parameters()], compute)

    def forward(self, per: PerceptionOutput, ego_status: torch.Tensor,
                vocab_xy: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b = ego_status.shape[0]
        pc = self.cfg.perception
        cand = self.candidate_embedding(vocab_xy)  # (K, d)
        at_cand = sample_bev(per.bev, vocab_xy[None].expand(b, -1, -1), pc.bev_x_range, pc.bev_y_range)
        q = cand[None] + self.bev_proj(at_cand) + self.status_proj(ego_status)[:, None]
        mem = self.mem_proj(torch.cat((per.tokens, per.ego_query), dim=1))
        q = self.norm1(q + self.attn(q, mem, mem, need_weights=False)[0])
        q = self.norm2(q + self.ffn(q))
        return self.dis_head(q).squeeze(-1), self.dac_head(q).squeeze(-1)


class UncertaintyLayer(nn.Module):
    """Goal query: BEV feature at the current goal (spatial cross-attention with one point), agent and ego
    cross-attention, feed-forward; heads give the mu offset and the raw scale."""

    def __init__(self, cfg: GuidanceConfig) -> None:
        super().__init__()
        w, p = cfg.perception.width, cfg.perception
        self.cfg = cfg
        self.bev_value = nn.Linear(p.bev_channels, w)
        self.bev_out = nn.Linear(w, w)
        self.norm0 = nn.LayerNorm(w)
        self.agent_attn = nn.MultiheadAttention(w, cfg.unc_heads, dropout=cfg.dropout, batch_first=True)
        self.norm1 = nn.LayerNorm(w)
        self.ego_attn = nn.MultiheadAttention(w, cfg.unc_heads, dropout=cfg.dropout, batch_first=True)
        self.norm2 = nn.LayerNorm(w)
        self.ffn = MLP([w, 2 * w, w])
        self.norm3 = nn.LayerNorm(w)
        self.drop = nn.Dropout(cfg.dropout)
        self.shared = nn.Sequential(nn.Linear(w, w), nn.LayerNorm(w), nn.ReLU(inplace=True))
        self.mu_head = MLP([w, w, 2], layer_norm=True)
        self.scale_head = MLP([w, w, 2], layer_norm=True)

    def forward(self, q: torch.Tensor, goal: torch.Tensor, per: PerceptionOutput
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        pc = self.cfg.perception
        feat = sample_bev(per.bev, goal[:, None], pc.bev_x_range, pc.bev_y_range)  # (B,1,C)
        q = self.norm0(q + self.drop(self.bev_out(F.relu(self.bev_value(feat)))))
        q = self.norm1(q + self.agent_attn(q, per.agent_queries, per.agent_queries, need_weights=False)[0])
        if inference_fast_path(self):  # one ego key: the attention output does not depend on the query
            q = self.norm2(q + single_key_attention(self.ego_attn, per.ego_query))
        else:
            q = self.norm2(q + self.ego_attn(q, per.ego_query, per.ego_query, need_weights=False)[0])
        q = self.norm3(q + self.ffn(q))
        h = self.shared(q[:, 0])
        mu = goal + self.mu_head(h)
        scale = positive_scale(self.scale_head(h), self.cfg.min_scale)
        return q, mu, scale


class GuidanceNet(nn.Module):
    """Perception encoder + goal scorer + uncertainty module + Gamma1 (mu_next) / Gamma4 (b_next) heads."""

    def __init__(self, cfg: GuidanceConfig, vocabulary: np.ndarray, vocab_id: str) -> None:
        super().__init__()
        vocabulary = np.asarray(vocabulary, dtype=np.float32)
        if vocabulary.ndim != 2 or vocabulary.shape[0] != cfg.vocab_size or vocabulary.shape[1] < 2:
            raise ValueError(f"vocabulary must be ({cfg.vocab_size}, 2 or 3), got {vocabulary.shape}")
        self.cfg = cfg
        self.vocab_id = vocab_id
        self.register_buffer("vocab_xy", torch.from_numpy(vocabulary[:, :2].copy()))
        self.vocab_poses = vocabulary.copy()  # (K, 2 or 3): with the heading, where the DAC targets put the car
        self.perception = PerceptionEncoder(cfg.perception)
        w = cfg.perception.width
        self.scorer = GoalScorer(cfg)
        self.goal_encoder = MLP([w, w, w], layer_norm=True)
        self.layers = nn.ModuleList(UncertaintyLayer(cfg) for _ in range(cfg.unc_layers))
        self.next_head = MLP([w + w + 8, w, w, 4])  # Gamma1 (2 mu offsets) + Gamma4 (2 raw scales)

    @property
    def vocabulary(self) -> np.ndarray:
        return self.vocab_xy.cpu().numpy()

    def encode(self, inputs: dict[str, torch.Tensor], with_aux: bool = True) -> PerceptionOutput:
        return self.perception(inputs["camera"], inputs["lidar"], inputs["ego_status"], with_aux=with_aux)

    def score(self, per: PerceptionOutput, ego_status: torch.Tensor,
              dac_override: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """dac_override (B, K) bool, evaluation only: the DAC head's verdicts replaced by known ones (the
        privileged-map upper bound of `mimir ablate closed` with `mimir@oracle_dac=1`)."""
        dis, dac = self.scorer(per, ego_status, self.vocab_xy)
        if dac_override is not None:
            dac = torch.where(dac_override.to(dac.device), ORACLE_DAC_LOGIT, -ORACLE_DAC_LOGIT).to(dac.dtype)
        combined = (self.cfg.select_dis_weight * F.log_softmax(dis, dim=-1)
                    + self.cfg.select_dac_weight * F.logsigmoid(dac))
        idx = combined.argmax(dim=-1)
        return {"dis_logits": dis, "dac_logits": dac, "goal_index": idx, "raw_goal": self.vocab_xy[idx]}

    def refine(self, per: PerceptionOutput, raw_goal: torch.Tensor,
               ego_status: torch.Tensor) -> dict[str, torch.Tensor | list[torch.Tensor]]:
        w = self.cfg.perception.width
        q0 = self.goal_encoder(sine_embed(raw_goal, w // 2))[:, None]
        goal = raw_goal
        mus, scales = [], []
        q = q0
        for layer in self.layers:
            q, mu, scale = layer(q0, goal, per)  # as released: every layer starts from the goal embedding
            mus.append(mu)
            scales.append(scale)
            goal = mu.detach()
        mu, scale = mus[-1], scales[-1]
        nxt = self.next_head(torch.cat((q[:, 0], sine_embed(mu.detach(), w // 2), ego_status), dim=-1))
        mu_next = mu.detach() + nxt[:, :2]
        b_next = positive_scale(nxt[:, 2:], self.cfg.min_scale)
        return {"mu_layers": mus, "b_layers": scales, "mu": mu, "b": scale, "mu_next": mu_next, "b_next": b_next}

    def forward(self, inputs: dict[str, torch.Tensor], raw_goal: torch.Tensor | None = None,
                with_aux: bool = True) -> dict:
        """Full pass. raw_goal overrides the scorer's choice (training refines a mix of chosen and GT goals)."""
        per = self.encode(inputs, with_aux=with_aux)
        out: dict = self.score(per, inputs["ego_status"])
        goal = out["raw_goal"] if raw_goal is None else raw_goal
        out.update(self.refine(per, goal, inputs["ego_status"]))
        out["perception"] = per
        return out

    @torch.inference_mode()
    def infer(self, sample: dict[str, np.ndarray], dac_override: np.ndarray | None = None) -> dict:
        """Single-sample inference for the service: numpy outputs plus per-module wall times in ms
        (`dac_override` (K,) bool: see `score`)."""
        was_training = self.training
        if was_training:  # eval()/train() walk every submodule: only when needed
            self.eval()
        dev = self.vocab_xy.device
        inputs = prepare_inputs(sample, dev)
        check_input_shapes(inputs, self.cfg.perception)
        t0 = time.perf_counter()
        per = self.encode(inputs, with_aux=False)
        t1 = time.perf_counter()
        override = None if dac_override is None else torch.as_tensor(np.asarray(dac_override, bool))[None]
        sc = self.score(per, inputs["ego_status"], override)
        t2 = time.perf_counter()
        un = self.refine(per, sc["raw_goal"], inputs["ego_status"])
        t3 = time.perf_counter()
        if was_training:
            self.train()

        def np0(x: torch.Tensor) -> np.ndarray:
            return x[0].float().cpu().numpy()

        return {
            "raw_goal": np0(sc["raw_goal"]), "mu": np0(un["mu"]), "b": np0(un["b"]),
            "dac_scores": np0(torch.sigmoid(sc["dac_logits"])), "goal_scores": np0(F.softmax(sc["dis_logits"], -1)),
            "mu_next": np0(un["mu_next"]), "b_next": np0(un["b_next"]), "vocab_id": self.vocab_id,
            "timings": {"perception": (t1 - t0) * 1e3, "scorer": (t2 - t1) * 1e3, "uncertainty": (t3 - t2) * 1e3},
        }


def load_guidance(path: str | Path, preset: str | None = None, vocab_id: str | None = None,
                  device: str | torch.device = "cpu") -> GuidanceNet:
    """Load a guidance checkpoint written by `mimir train guidance`; ValueError / FileNotFoundError on mismatch."""
    ckpt = read_checkpoint(path, GUIDANCE_KIND, preset=preset, vocab_id=vocab_id)
    cfg = GuidanceConfig.from_dict(ckpt["config"])
    net = GuidanceNet(cfg, ckpt["vocabulary"], ckpt["vocab_id"])
    load_weights(net, ckpt, path)
    net.perception.channels_last_()  # inference speed only: same weights
    return net.to(device).eval()
