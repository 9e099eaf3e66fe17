"""Small shared building blocks: sine embeddings, MLPs, residual conv stacks, the fusion transformer.

Both networks (guidance and planner) are built from these, so a change here changes both on purpose.
"""

from __future__ import annotations

import math

import torch
from torch import nn
from torch.nn import functional as F


def sine_embed(values: torch.Tensor, dim: int, scale_m: float = 100.0, temperature: float = 10000.0) -> torch.Tensor:
    """Sinusoidal embedding of each coordinate: (..., n) -> (..., n * dim).

    Unlike the reference code (2*pi * raw metres, which aliases at tens of metres) the values are divided by
    `scale_m` first, so a highway goal 110 m ahead stays in the low-frequency, well-conditioned range.
    """
    if dim % 2:
        raise ValueError(f"sine embedding dim must be even, got {dim}")
    half = dim // 2
    freqs = temperature ** (torch.arange(half, device=values.device, dtype=torch.float32) * 2.0 / dim)
    x = values.float()[..., None] * (2.0 * math.pi / scale_m) / freqs  # (..., n, half)
    emb = torch.stack((x.sin(), x.cos()), dim=-1).flatten(-2)  # (..., n, dim)
    return emb.flatten(-2)


def timestep_embed(t: torch.Tensor, dim: int) -> torch.Tensor:
    """Standard diffusion timestep embedding (SinusoidalPosEmb): (B,) -> (B, dim)."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=t.device, dtype=torch.float32) / max(half - 1, 1))
    x = t.float()[:, None] * freqs[None]
    return torch.cat((x.sin(), x.cos()), dim=-1)


class MLP(nn.Module):
    """Linear-ReLU stack; the last layer is plain linear."""

    def __init__(self, dims: list[int], layer_norm: bool = False) -> None:
        super().__init__()
        layers: list[nn.Module] = []
        for i in range(len(dims) - 1):
            layers.append(nn.Linear(dims[i], dims[i + 1]))
            if i < len(dims) - 2:
                if layer_norm:
                    layers.append(nn.LayerNorm(dims[i + 1]))
                layers.append(nn.ReLU(inplace=True))
        self.net = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class BasicBlock(nn.Module):
    """ResNet basic block (two 3x3 convs, BatchNorm, identity or 1x1 shortcut)."""

    def __init__(self, cin: int, cout: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.short: nn.Module = nn.Identity()
        if stride != 1 or cin != cout:
            self.short = nn.Sequential(nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = F.relu(self.bn1(self.conv1(x)), inplace=True)
        y = self.bn2(self.conv2(y))
        return F.relu(y + self.short(x), inplace=True)


class ResidualBranch(nn.Module):
    """A ResNet-style branch exposed stage by stage, so fusion can run between stages.

    blocks=(3, 4, 6, 3) with channels (64, 128, 256, 512) and stem_stride=4 is ResNet-34.
    """

    def __init__(self, in_ch: int, channels: tuple[int, ...], blocks: tuple[int, ...], stem_stride: int) -> None:
        super().__init__()
        if len(channels) != len(blocks):
            raise ValueError("channels and blocks must have the same length")
        if stem_stride == 4:
            self.stem = nn.Sequential(
                nn.Conv2d(in_ch, channels[0], 7, 2, 3, bias=False),
                nn.BatchNorm2d(channels[0]),
                nn.ReLU(inplace=True),
                nn.MaxPool2d(3, 2, 1),
            )
        elif stem_stride in (1, 2):
            self.stem = nn.Sequential(
                nn.Conv2d(in_ch, channels[0], 3, stem_stride, 1, bias=False),
                nn.BatchNorm2d(channels[0]),
                nn.ReLU(inplace=True),
            )
        else:
            raise ValueError(f"stem_stride must be 1, 2 or 4, got {stem_stride}")
        stages = []
        cin = channels[0]
        for i, (c, n) in enumerate(zip(channels, blocks, strict=True)):
            stride = 1 if i == 0 else 2
            layers = [BasicBlock(cin, c, stride)] + [BasicBlock(c, c) for _ in range(n - 1)]
            stages.append(nn.Sequential(*layers))
            cin = c
        self.stages = nn.ModuleList(stages)


class FusionTransformer(nn.Module):
    """TransFuser's per-stage 'GPT': pooled camera and LiDAR tokens attend to each other, results added back."""

    def __init__(
        self,
        channels: int,
        cam_anchor_hw: tuple[int, int],
        lidar_anchor_hw: tuple[int, int],
        n_layers: int,
        n_heads: int,
        dropout: float = 0.1,
    ) -> None:
        super().__init__()
        self.cam_hw = cam_anchor_hw
        self.lidar_hw = lidar_anchor_hw
        n_tokens = cam_anchor_hw[0] * cam_anchor_hw[1] + lidar_anchor_hw[0] * lidar_anchor_hw[1]
        self.pos = nn.Parameter(torch.zeros(1, n_tokens, channels))
        nn.init.normal_(self.pos, std=0.02)
        heads = n_heads if channels % n_heads == 0 else 1
        layer = nn.TransformerEncoderLayer(
            channels, heads, 4 * channels, dropout, activation="relu", batch_first=True, norm_first=True
        )
        self.encoder = nn.TransformerEncoder(layer, n_layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(channels)
        self.drop = nn.Dropout(dropout)

    def forward(self, cam: torch.Tensor, lidar: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        b, c = cam.shape[:2]
        cam_tok = F.adaptive_avg_pool2d(cam, self.cam_hw).flatten(2)
        lid_tok = F.adaptive_avg_pool2d(lidar, self.lidar_hw).flatten(2)
        tokens = torch.cat((cam_tok, lid_tok), dim=2).transpose(1, 2)
        tokens = self.norm(self.encoder(self.drop(tokens + self.pos)))
        n_cam = cam_tok.shape[2]
        cam_out = tokens[:, :n_cam].transpose(1, 2).reshape(b, c, *self.cam_hw)
        lid_out = tokens[:, n_cam:].transpose(1, 2).reshape(b, c, *self.lidar_hw)
        cam = cam + F.interpolate(cam_out, size=cam.shape[2:], mode="bilinear", align_corners=False)
        lidar = lidar + F.interpolate(lid_out, size=lidar.shape[2:], mode="bilinear", align_corners=False)
        return cam, lidar


# --- inference-only fast paths (same weights, same outputs within float rounding) -----------------------------


def inference_fast_path(module: nn.Module) -> bool:
    """True when a module may take its inference shortcuts: eval mode and no autograd (dropout off, nothing to
    differentiate, cached weight-derived tensors are safe to reuse)."""
    return not module.training and not torch.is_grad_enabled()


class WeightCache:
    """Memo of tensors derived only from weights (and fixed buffers), for inference.

    An entry is keyed on the storage pointer and version counter of every tensor it was computed from, so any
    in-place change (optimizer step, load_state_dict) or move (`.to(device)`) recomputes it. Not a module: it
    adds nothing to the state_dict.
    """

    def __init__(self) -> None:
        self._store: dict[object, tuple[tuple, object]] = {}

    def get(self, name: object, sources: list[torch.Tensor], compute):  # noqa: ANN001, ANN201 - any value
        if torch.compiler.is_compiling():  # torch.export / torch.compile trace fake tensors: no storage to key on
            return compute()
        key = tuple((t.data_ptr(), t._version) for t in sources)
        hit = self._store.get(name)
        if hit is not None and hit[0] == key:
            return hit[1]
        value = compute()
        self._store[name] = (key, value)
        return value


def _mha_check(attn: nn.MultiheadAttention) -> None:
    if not attn._qkv_same_embed_dim or attn.bias_k is not None or attn.add_zero_attn or not attn.batch_first:
        raise ValueError("the inference fast path supports plain batch_first self-sized attention only")


def single_key_attention(attn: nn.MultiheadAttention, kv: torch.Tensor) -> torch.Tensor:
    """`attn(q, kv, kv)` when kv holds one token (B, 1, E): softmax over a single key is exactly 1, so the output
    is out_proj(v_proj(kv)) for every query; returns (B, 1, E), which broadcasts over the queries."""
    _mha_check(attn)
    e = attn.embed_dim
    bias = None if attn.in_proj_bias is None else attn.in_proj_bias[2 * e :]
    return attn.out_proj(F.linear(kv, attn.in_proj_weight[2 * e :], bias))


def project_kv(attn: nn.MultiheadAttention, kv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Key and value projections of `attn` for memory kv (B, S, E), split in heads: 2 x (B, H, S, E/H)."""
    _mha_check(attn)
    e, h = attn.embed_dim, attn.num_heads
    bsz, s = kv.shape[:2]
    w = attn.in_proj_weight[e:]
    bias = None if attn.in_proj_bias is None else attn.in_proj_bias[e:]
    k, v = F.linear(kv, w, bias).view(bsz, s, 2, h, e // h).permute(2, 0, 3, 1, 4).unbind(0)
    return k, v


def attend(attn: nn.MultiheadAttention, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """`attn(q, kv, kv)[0]` (no mask, no dropout) with k, v from `project_kv`: q (B, L, E) -> (B, L, E)."""
    e, h = attn.embed_dim, attn.num_heads
    bsz, n = q.shape[:2]
    bias = None if attn.in_proj_bias is None else attn.in_proj_bias[:e]
    qh = F.linear(q, attn.in_proj_weight[:e], bias).view(bsz, n, h, e // h).transpose(1, 2)
    out = F.scaled_dot_product_attention(qh, k, v)
    return attn.out_proj(out.transpose(1, 2).reshape(bsz, n, e))
