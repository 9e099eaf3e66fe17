"""TransFuser-style perception encoder: camera + LiDAR-BEV branches fused per stage, BEV map, agent queries.

Outputs what both networks need: a BEV feature map (for point sampling), scene tokens (BEV tokens + ego
status), the ego query and agent queries from a small transformer decoder, and the auxiliary agent-box and
BEV-semantic heads that make the BEV map mean something.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from perception.blocks import MLP, FusionTransformer, ResidualBranch
from schemas.presets import BEV_CLASSES, Preset
from schemas.world_types import MAX_AGENTS

LIDAR_HIT_CLIP = 5.0  # as TransFuser: counts clipped at 5 and divided by 5


@dataclass
class PerceptionConfig:
    camera_hw: tuple[int, int]
    bev_hw: tuple[int, int]
    bev_x_range: tuple[float, float]
    bev_y_range: tuple[float, float]
    width: int
    stage_channels: tuple[int, ...]
    stage_blocks: tuple[int, ...]
    camera_stem_stride: int
    lidar_stem_stride: int
    cam_anchor_hw: tuple[int, int]
    lidar_anchor_hw: tuple[int, int]
    fusion_layers: int
    fusion_heads: int
    bev_channels: int
    decoder_layers: int
    decoder_heads: int
    n_agents: int = MAX_AGENTS
    n_classes: int = len(BEV_CLASSES)
    backbone: str = "tiny"
    extra: dict[str, float] = field(default_factory=dict)

    @classmethod
    def from_preset(cls, preset: Preset) -> PerceptionConfig:
        s = preset.sensors
        common = dict(camera_hw=tuple(s.camera_hw), bev_hw=tuple(s.bev_hw), bev_x_range=tuple(s.bev_x_range),
                      bev_y_range=tuple(s.bev_y_range), width=preset.width, backbone=preset.backbone)
        if preset.backbone not in ("tiny", "resnet34"):
            raise ValueError(f"unknown backbone {preset.backbone!r}; expected 'tiny' or 'resnet34'")
        return cls(**common, **{f.name: getattr(preset.encoder, f.name) for f in fields(preset.encoder)})

    @classmethod
    def from_dict(cls, d: dict) -> PerceptionConfig:
        d = dict(d)
        for k in ("camera_hw", "bev_hw", "bev_x_range", "bev_y_range", "stage_channels", "stage_blocks",
                  "cam_anchor_hw", "lidar_anchor_hw"):
            d[k] = tuple(d[k])
        return cls(**d)

    def to_dict(self) -> dict:
        return asdict(self)


class PerceptionBackedConfig:
    """Serialisation shared by every network config that nests a PerceptionConfig (checkpoints store dicts)."""

    perception: PerceptionConfig

    def to_dict(self) -> dict:
        d = asdict(self)  # type: ignore[call-overload]
        d["perception"] = self.perception.to_dict()
        return d

    @classmethod
    def from_dict(cls, d: dict):  # noqa: ANN206 - returns cls
        d = dict(d)
        d["perception"] = PerceptionConfig.from_dict(d["perception"])
        return cls(**d)


@dataclass
class PerceptionOutput:
    bev: torch.Tensor  # (B, bev_channels, h, w), same extent as the BEV raster
    tokens: torch.Tensor  # (B, T, width) scene tokens (BEV tokens + status token)
    ego_query: torch.Tensor  # (B, 1, width)
    agent_queries: torch.Tensor  # (B, A, width)
    agent_states: torch.Tensor | None = None  # (B, A, 5) x, y, heading, length, width
    agent_logits: torch.Tensor | None = None  # (B, A)
    bev_semantic: torch.Tensor | None = None  # (B, n_classes, H, W) logits at raster size


class PerceptionEncoder(nn.Module):
    """Camera + LiDAR residual branches with a fusion transformer after each stage, a top-down BEV FPN,
    a transformer decoder for ego/agent queries, an agent box head and a BEV semantic head."""

    def __init__(self, cfg: PerceptionConfig) -> None:
        super().__init__()
        self.cfg = cfg
        ch, w = cfg.stage_channels, cfg.width
        self.camera = ResidualBranch(3, ch, cfg.stage_blocks, cfg.camera_stem_stride)
        self.lidar = ResidualBranch(1, ch, cfg.stage_blocks, cfg.lidar_stem_stride)
        self.fusion = nn.ModuleList(
            FusionTransformer(c, cfg.cam_anchor_hw, cfg.lidar_anchor_hw, cfg.fusion_layers, cfg.fusion_heads)
            for c in ch
        )
        bc = cfg.bev_channels
        self.lateral = nn.ModuleList(nn.Conv2d(c, bc, 1) for c in ch)
        self.smooth = nn.ModuleList(
            nn.Sequential(nn.Conv2d(bc, bc, 3, 1, 1), nn.ReLU(inplace=True)) for _ in ch[:-1]
        )
        self.token_proj = nn.Conv2d(ch[-1], w, 1)
        self.status_proj = nn.Linear(8, w)
        self.token_hw = self._last_lidar_hw()
        n_tokens = self.token_hw[0] * self.token_hw[1] + 1
        self.token_pos = nn.Parameter(torch.randn(1, n_tokens, w) * 0.02)
        self.queries = nn.Parameter(torch.randn(1, 1 + cfg.n_agents, w) * 0.02)
        layer = nn.TransformerDecoderLayer(w, cfg.decoder_heads, 2 * w if cfg.backbone == "tiny" else 4 * w,
                                           dropout=0.0, batch_first=True)
        self.decoder = nn.TransformerDecoder(layer, cfg.decoder_layers)
        self.agent_state_head = MLP([w, w, 5])
        self.agent_label_head = nn.Linear(w, 1)
        self.semantic_head = nn.Sequential(nn.Conv2d(bc, bc, 3, 1, 1), nn.ReLU(inplace=True),
                                           nn.Conv2d(bc, cfg.n_classes, 1))
        x0, x1 = cfg.bev_x_range
        y0, y1 = cfg.bev_y_range
        self.register_buffer("box_centre", torch.tensor([(x0 + x1) / 2, (y0 + y1) / 2]), persistent=False)
        self.register_buffer("box_half", torch.tensor([(x1 - x0) / 2, (y1 - y0) / 2]), persistent=False)

    def channels_last_(self) -> PerceptionEncoder:
        """Store the convolution weights channels_last, in place: same names, shapes and values (the state_dict is
        unchanged), the batch-1 CPU convolutions pick faster kernels (~10% of perception). Returns self."""
        return self.to(memory_format=torch.channels_last)

    def _last_lidar_hw(self) -> tuple[int, int]:
        h, w = self.cfg.bev_hw
        s = self.cfg.lidar_stem_stride * 2 ** (len(self.cfg.stage_channels) - 1)
        if h % s or w % s:
            raise ValueError(f"BEV size {self.cfg.bev_hw} must be divisible by the LiDAR stride {s}")
        return h // s, w // s

    def forward(self, camera: torch.Tensor, lidar: torch.Tensor, ego_status: torch.Tensor,
                with_aux: bool = True) -> PerceptionOutput:
        """camera (B,3,H,W) in [0,1], lidar (B,1,H,W) in [0,1], ego_status (B,8)."""
        cam = self.camera.stem(camera)
        lid = self.lidar.stem(lidar)
        lidar_feats = []
        for cam_stage, lid_stage, fuse in zip(self.camera.stages, self.lidar.stages, self.fusion, strict=True):
            cam, lid = fuse(cam_stage(cam), lid_stage(lid))
            lidar_feats.append(lid)
        # top-down FPN over the LiDAR (BEV) stages
        p = self.lateral[-1](lidar_feats[-1])
        for i in range(len(lidar_feats) - 2, -1, -1):
            p = F.interpolate(p, size=lidar_feats[i].shape[2:], mode="bilinear", align_corners=False)
            p = self.smooth[i](p + self.lateral[i](lidar_feats[i]))
        bev = p
        b = camera.shape[0]
        tokens = self.token_proj(lidar_feats[-1]).flatten(2).transpose(1, 2)
        tokens = torch.cat((tokens, self.status_proj(ego_status)[:, None]), dim=1) + self.token_pos
        q = self.decoder(self.queries.expand(b, -1, -1), tokens)
        out = PerceptionOutput(bev=bev, tokens=tokens, ego_query=q[:, :1], agent_queries=q[:, 1:])
        if with_aux:
            raw = self.agent_state_head(out.agent_queries)
            xy = self.box_centre + self.box_half * torch.tanh(raw[..., :2])
            heading = torch.pi * torch.tanh(raw[..., 2:3])
            out.agent_states = torch.cat((xy, heading, raw[..., 3:]), dim=-1)
            out.agent_logits = self.agent_label_head(out.agent_queries).squeeze(-1)
            sem = self.semantic_head(bev)
            out.bev_semantic = F.interpolate(sem, size=self.cfg.bev_hw, mode="bilinear", align_corners=False)
        return out


def _tensor(x: np.ndarray | torch.Tensor) -> torch.Tensor:
    """A tensor of x; read-only arrays (zero-copy message views) are copied, torch needs writable memory."""
    if isinstance(x, np.ndarray) and not x.flags.writeable:
        x = x.copy()
    return torch.as_tensor(x)


def prepare_inputs(batch: dict[str, np.ndarray | torch.Tensor], device: torch.device | str = "cpu") -> dict:
    """Convert dataset arrays (uint8 HWC camera, uint8 hit counts) to network tensors; adds a batch axis to a
    single sample. Raises ValueError on a missing field or a wrong shape."""
    out: dict[str, torch.Tensor] = {}
    for key in ("camera", "lidar_bev", "ego_status"):
        if key not in batch:
            raise ValueError(f"sample is missing field {key!r}")
    cam = _tensor(batch["camera"])
    if cam.dim() == 3:
        cam = cam[None]
    if cam.dim() != 4 or cam.shape[-1] != 3:
        raise ValueError(f"camera must be (H, W, 3) or (B, H, W, 3), got {tuple(cam.shape)}")
    out["camera"] = cam.to(device).permute(0, 3, 1, 2).float().div_(255.0)
    lid = _tensor(batch["lidar_bev"])
    if lid.dim() == 3:
        lid = lid[None]
    if lid.dim() != 4 or lid.shape[1] != 1:
        raise ValueError(f"lidar_bev must be (1, H, W) or (B, 1, H, W), got {tuple(lid.shape)}")
    out["lidar"] = lid.to(device).float().clamp_(0, LIDAR_HIT_CLIP).div_(LIDAR_HIT_CLIP)
    st = _tensor(batch["ego_status"]).to(device).float()
    if st.dim() == 1:
        st = st[None]
    if st.shape[-1] != 8:
        raise ValueError(f"ego_status must have 8 values, got {tuple(st.shape)}")
    out["ego_status"] = st
    return out


def check_input_shapes(inputs: dict[str, torch.Tensor], cfg: PerceptionConfig) -> None:
    """One clear error when a sample was made for another preset."""
    if tuple(inputs["camera"].shape[2:]) != tuple(cfg.camera_hw):
        raise ValueError(f"camera is {tuple(inputs['camera'].shape[2:])}, the model expects {cfg.camera_hw}")
    if tuple(inputs["lidar"].shape[2:]) != tuple(cfg.bev_hw):
        raise ValueError(f"lidar_bev is {tuple(inputs['lidar'].shape[2:])}, the model expects {cfg.bev_hw}")
