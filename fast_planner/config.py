"""Planner network configuration: perception + guidance injection + truncated diffusion decoder."""

from __future__ import annotations

from dataclasses import dataclass

from perception.encoder import PerceptionBackedConfig, PerceptionConfig
from schemas.presets import Preset

GUIDANCE_KINDS = ("uncertainty", "deterministic", "none")  # Mimir (M2/M3), GoalFlow-like (M1), DiffusionDrive (M0)
NOISE_KINDS = ("iid", "smooth", "none")  # "none": decode the references themselves (an inference ablation)
OUTPUT_REFS = ("noisy", "clean")

# What a config dict written before these fields existed meant (the first shipped planner): old checkpoints
# load with the behaviour they were trained with, so they stay scorable next to the new ones.
LEGACY_DEFAULTS: dict[str, object] = {
    "traj_x_range": (-16.0, 112.0), "traj_y_range": (-32.0, 32.0), "pose_embed_scale_m": 100.0,
    "goal_embed_scale_m": 100.0, "output_ref": "noisy", "noise": "iid", "goal_per_anchor": False,
    "goal_gate": False, "ref_jitter_m": 0.0, "w_traj": 1.0, "goal_b_median": None,
    "guidance_goal_share": 0.0,
}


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
    traj_x_range: tuple[float, float] = (-4.0, 124.0)  # diffusion normalisation of x, y to [-1, 1]
    traj_y_range: tuple[float, float] = (-24.0, 24.0)  # (t = 8 noise: about 2.0 m std in x, 0.8 m in y)
    # The decoder's view of poses and goals: sine embeddings whose shortest wavelength is this many metres
    # (1.0 = DiffusionDrive's 2*pi per metre; the first planner used 100 m and could not see its noise).
    pose_embed_scale_m: float = 1.0
    goal_embed_scale_m: float = 1.0
    output_ref: str = "clean"  # trajectories = reference + offset: "clean" (the pre-noise reference) or "noisy"
    noise: str = "smooth"  # diffusion noise per pose: "iid" or "smooth" (an offset plus a drift along the plan)
    goal_per_anchor: bool = True  # goal features relative to each anchor's end (else one vector for all anchors)
    goal_gate: bool = True  # each layer may pull its poses toward mu by a learned, b-dependent fraction
    ref_jitter_m: float = 1.5  # training: half the references are moved by a smooth offset of this std
    goal_noise_b_range: tuple[float, float] = (0.3, 8.0)  # training guidance: mu = gt + Laplace(b), b log-uniform
    # Training guidance b: with this median (x, y) per axis, log-normal (sigma 0.6) on 70% of the samples,
    # the rest log-uniform in goal_noise_b_range (so b keeps its meaning up to "no idea"). None: all log-uniform.
    goal_b_median: tuple[float, float] | None = (1.0, 0.5)
    # Share of training samples planned with the trained guidance network's own (mu, b) on that sample (Mimir's
    # recipe; `mimir train planner --goals guidance.safetensors`), the rest with the synthetic goals above.
    guidance_goal_share: float = 0.0
    # Inference: a goal term in mode selection. W > 0 picks the candidate maximising log score + W * log
    # Laplace(end | mu, b) instead of the top score (GoalFlow picks the candidate nearest its goal); 0 = top score.
    goal_select_weight: float = 0.0
    # Inference: how much of the goal the decoder is handed, the has_goal factor of every goal term (1 as trained;
    # 0 decodes goal-free, which guidance dropout trains; then with goal_select_weight > 0 the goal acts in the
    # choice of the driven candidate only).
    goal_strength: float = 1.0
    # Inference: with a goal, also decode the goal-free candidates and choose among both sets (2 x n_anchors, the
    # goal's first). The goal gate pulls every candidate toward mu, so a goal whose plans the score head judges
    # unsafe left it nothing else to pick; with these the scene's own plans stay in the choice. On by default since
    # it measurably keeps the guided rows on the road (docs/results.md, "The goal-free candidates join the choice").
    goal_free_modes: bool = True
    # Inference: with goal_free_modes, a goal-free candidate is driven only when its selection score beats the best
    # goal candidate's by this many nats (0: the best of all 40). Fewer switches between the sets keep consecutive
    # plans alike (EC) and the goal's pull, while a goal the head judges clearly unsafe is still refused.
    goal_free_margin: float = 0.0
    # Inference: decode this many noise draws (seeds seed, seed + 1, ...) and choose among all their candidates;
    # 2 is the control that tells more candidates from goal-free ones.
    noise_draws: int = 1
    # Inference: for each deceleration here (m/s^2), a braking copy of every decoded candidate joins the choice:
    # the same path, driven no faster than braking from the ego's speed at that rate (the planner's candidates
    # rarely slow down for crossing traffic; PDM-Closed proposes several speeds for the same reason). Empty:
    # none. Each copy keeps its candidate's classifier score; the score head judges it.
    brake_decels: tuple[float, ...] = ()
    # Inference: the planner's own predicted BEV map guards what it drives (fast_planner/map_guard.py). A goal off
    # the predicted drivable area is moved to the nearest on-map vocabulary point or dropped; with map_select the
    # best-scored candidate whose every pose is on the map is driven (else the usual choice).
    map_goal_check: bool = False
    map_select: bool = False
    map_threshold: float = 0.5
    # loss weights (DiffusionDrive: cls 10, reg 8 per layer, trajectory x 12)
    w_cls: float = 10.0
    w_reg: float = 8.0
    w_traj: float = 4.0
    w_bev: float = 10.0
    w_agent_cls: float = 10.0
    w_agent_box: float = 1.0

    def __post_init__(self) -> None:
        if self.guidance not in GUIDANCE_KINDS:
            raise ValueError(f"guidance must be one of {GUIDANCE_KINDS}, got {self.guidance!r}")
        self.traj_x_range = tuple(self.traj_x_range)  # type: ignore[assignment]
        self.traj_y_range = tuple(self.traj_y_range)  # type: ignore[assignment]
        self.goal_noise_b_range = tuple(self.goal_noise_b_range)  # type: ignore[assignment]
        if self.goal_b_median is not None:
            self.goal_b_median = tuple(self.goal_b_median)  # type: ignore[assignment]
        self.brake_decels = tuple(float(a) for a in self.brake_decels)  # type: ignore[assignment]
        self.check_inference_options()
        if self.noise not in NOISE_KINDS or self.output_ref not in OUTPUT_REFS:
            raise ValueError(f"noise must be one of {NOISE_KINDS} and output_ref one of {OUTPUT_REFS}")

    def check_inference_options(self) -> None:
        """ValueError (one line) for an inference option out of range: at construction, and again after an
        evaluation variant (training/planners.py) set one on a loaded planner."""
        if not 0 <= self.trunc_t < self.num_train_timesteps or self.infer_steps < 1:
            raise ValueError(f"need 0 <= trunc_t < {self.num_train_timesteps} and infer_steps >= 1, got trunc_t "
                             f"{self.trunc_t!r}, infer_steps {self.infer_steps!r}")
        if not 0.0 < self.map_threshold < 1.0:
            raise ValueError(f"map_threshold must be in (0, 1), got {self.map_threshold!r}")
        if not 1 <= self.noise_draws <= 8:
            raise ValueError(f"noise_draws must be in 1..8, got {self.noise_draws!r}")
        if not self.goal_free_margin >= 0:
            raise ValueError(f"goal_free_margin must be >= 0, got {self.goal_free_margin!r}")
        if not 0.0 <= self.goal_strength <= 1.0:
            raise ValueError(f"goal_strength must be in [0, 1], got {self.goal_strength!r}")
        if not self.goal_select_weight >= 0:
            raise ValueError(f"goal_select_weight must be >= 0, got {self.goal_select_weight!r}")
        if len(self.brake_decels) > 4 or not all(0.0 < a <= 10.0 for a in self.brake_decels):
            raise ValueError(f"brake_decels must be at most 4 decelerations in (0, 10] m/s^2, got "
                             f"{self.brake_decels!r}")

    @classmethod
    def from_dict(cls, d: dict) -> PlannerConfig:
        return super().from_dict({**LEGACY_DEFAULTS, **d})

    @classmethod
    def from_preset(cls, preset: Preset, **overrides: object) -> PlannerConfig:
        per = PerceptionConfig.from_preset(preset)
        cfg: dict = dict(perception=per, n_anchors=preset.n_anchors, horizon=preset.horizon_poses,
                         heads=preset.heads.planner_heads)
        cfg.update(overrides)
        return cls(**cfg)

