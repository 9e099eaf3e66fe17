"""Planner network configuration: perception + guidance injection + truncated diffusion decoder."""

from __future__ import annotations

from dataclasses import dataclass

from perception.encoder import PerceptionBackedConfig, PerceptionConfig
from schemas.presets import Preset

GUIDANCE_KINDS = ("uncertainty", "deterministic", "none")  # Mimir (M2/M3), GoalFlow-like (M1), DiffusionDrive (M0)


@dataclass
class PlannerConfig(PerceptionBackedConfig):
    perception: PerceptionConfig
    n_anchors: int = 20
    horizon: int = 8
    decoder_layers: int = 2
    heads: int = 4
    guidance: str = "uncertainty"
    guidance_dropout: float = 0.2  # share of training samples planned goal-free (mode "none")
    dropout: float = 0.1
    num_train_timesteps: int = 1000
    train_t_max: int = 50  # training timesteps drawn from [0, 50)
    trunc_t: int = 8  # inference: anchors noised to t = 8
    infer_steps: int = 2
    beta_start: float = 1e-4
    beta_end: float = 0.02
    traj_x_range: tuple[float, float] = (-16.0, 112.0)  # diffusion normalisation of x, y to [-1, 1]
    traj_y_range: tuple[float, float] = (-32.0, 32.0)
    goal_noise_b_range: tuple[float, float] = (0.3, 8.0)  # training guidance: mu = gt + Laplace(b), b log-uniform
    # loss weights (DiffusionDrive: cls 10, reg 8 per layer)
    w_cls: float = 10.0
    w_reg: float = 8.0
    w_traj: float = 1.0
    w_bev: float = 10.0
    w_agent_cls: float = 10.0
    w_agent_box: float = 1.0

    def __post_init__(self) -> None:
        if self.guidance not in GUIDANCE_KINDS:
            raise ValueError(f"guidance must be one of {GUIDANCE_KINDS}, got {self.guidance!r}")
        if not 0 <= self.trunc_t < self.num_train_timesteps or self.infer_steps < 1:
            raise ValueError("need 0 <= trunc_t < num_train_timesteps and infer_steps >= 1")
        self.traj_x_range = tuple(self.traj_x_range)  # type: ignore[assignment]
        self.traj_y_range = tuple(self.traj_y_range)  # type: ignore[assignment]
        self.goal_noise_b_range = tuple(self.goal_noise_b_range)  # type: ignore[assignment]

    @classmethod
    def from_preset(cls, preset: Preset, **overrides: object) -> PlannerConfig:
        per = PerceptionConfig.from_preset(preset)
        cfg: dict = dict(perception=per, n_anchors=preset.n_anchors, horizon=preset.horizon_poses,
                         heads=4 if preset.backbone == "tiny" else 8)
        cfg.update(overrides)
        return cls(**cfg)

