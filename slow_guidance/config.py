"""Guidance network configuration: perception + goal scorer + uncertainty module + Gamma1/Gamma4 heads."""

from __future__ import annotations

from dataclasses import dataclass

from perception.encoder import PerceptionBackedConfig, PerceptionConfig
from schemas.presets import Preset

DISTRIBUTIONS = ("laplace", "gaussian")
DAC_TARGETS = ("bev", "map")


@dataclass
class GuidanceConfig(PerceptionBackedConfig):
    perception: PerceptionConfig
    vocab_size: int
    scorer_dim: int
    scorer_heads: int
    unc_layers: int
    unc_heads: int
    distribution: str = "laplace"  # "gaussian" is ablation M2
    min_scale: float = 1e-3  # b = ELU(x) + 1 + min_scale
    select_dis_weight: float = 1.0  # goal selection: w1 log softmax(dis) + w2 log sigmoid(dac)
    select_dac_weight: float = 1.0
    pred_goal_prob: float = 0.5  # training: share of samples refining the scorer's own (detached) goal
    dropout: float = 0.1
    # what the DAC head learns: "bev", the footprint on the BEV raster's road cells; "map", the footprint inside
    # the world's exact drivable area (the episode logs' map, training.data.map_dac_targets)
    dac_target: str = "bev"
    # loss weights
    w_dis: float = 1.0
    w_dac: float = 1.0
    w_unc: float = 1.0
    w_next: float = 0.5
    w_bev: float = 1.0
    w_agent_cls: float = 1.0
    w_agent_box: float = 0.2

    def __post_init__(self) -> None:
        if self.distribution not in DISTRIBUTIONS:
            raise ValueError(f"distribution must be one of {DISTRIBUTIONS}, got {self.distribution!r}")
        if self.dac_target not in DAC_TARGETS:
            raise ValueError(f"dac_target must be one of {DAC_TARGETS}, got {self.dac_target!r}")
        if self.vocab_size < 2:
            raise ValueError(f"vocab_size must be >= 2, got {self.vocab_size}")

    @classmethod
    def from_preset(cls, preset: Preset, **overrides: object) -> GuidanceConfig:
        per = PerceptionConfig.from_preset(preset)
        h = preset.heads
        cfg = dict(perception=per, vocab_size=preset.vocab_size, scorer_dim=h.scorer_dim, scorer_heads=h.scorer_heads,
                   unc_layers=h.unc_layers, unc_heads=h.unc_heads)
        cfg.update(overrides)
        return cls(**cfg)  # type: ignore[arg-type]

