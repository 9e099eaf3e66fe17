"""Mimir's networks inside NAVSIM's own training: feature and target builders, `forward`, `compute_loss` and
`get_optimizers` on a NAVSIM agent, so NAVSIM's `run_training.py` and its dataset caching train the very networks
`mimir train` trains (same configs, same training steps, same losses; docs/navsim.md).

- features (`MimirFeatureBuilder`, from the AgentInput's current frame): camera, lidar_bev and ego_status exactly
  as `mimir data navsim` converts a frame and as the live agent serves one (navsim_agent.frame_features ->
  SensorFrame -> to_sample), uint8 / float32 tensors;
- targets (`MimirTargetBuilder`, from the Scene): trajectory (8 rear-axle poses 0.5 s apart, NAVSIM's
  get_future_trajectory), agents / agents_mask / agents_future / agents_future_mask (the converter's
  agent_targets on the Scene's annotations), bev_semantic all background: no map target here, so the map-derived
  losses are masked (w_bev = w_dac = 0) as for converted data without maps;
- the loss needs the targets (the guidance net is teacher-forced on the logged goal, the planner gets synthetic
  guidance around it), so `forward` only passes the features through and `compute_loss` runs the training step
  of training.train (GuidanceStep / PlannerStep) on features + targets.

Unlike datasources/navsim_agent.py this module imports Mimir: it needs Mimir installed in NAVSIM's environment.
Serving and scoring stay with the live agent (MimirAgent); `compute_trajectory` here says so.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import nn

from datasources import navsim_agent, openscene
from schemas.presets import get_preset
from training.vocabulary import Vocabulary
from world.dataset import dataset_fields

TARGET_FIELDS = ("trajectory", "agents", "agents_mask", "agents_future", "agents_future_mask", "bev_semantic")

try:  # NAVSIM's bases when it is importable; plain ones (with the same methods) otherwise
    from navsim.agents.abstract_agent import AbstractAgent as _AgentBase
    from navsim.planning.training.abstract_feature_target_builder import (
        AbstractFeatureBuilder as _FeatureBase,
    )
    from navsim.planning.training.abstract_feature_target_builder import (
        AbstractTargetBuilder as _TargetBase,
    )
except ImportError:
    class _AgentBase(nn.Module):  # type: ignore[no-redef]
        def __init__(self, trajectory_sampling: Any = None, requires_scene: bool = False) -> None:
            super().__init__()
            self._trajectory_sampling = trajectory_sampling
            self.requires_scene = requires_scene

    class _FeatureBase:  # type: ignore[no-redef]
        pass

    class _TargetBase:  # type: ignore[no-redef]
        pass


def _tensors(arrays: dict[str, np.ndarray], keys: tuple[str, ...]) -> dict[str, torch.Tensor]:
    return {k: torch.from_numpy(np.ascontiguousarray(arrays[k])) for k in keys}


class MimirFeatureBuilder(_FeatureBase):
    """camera, lidar_bev, ego_status of the AgentInput's current frame (the live agent's and converter's code)."""

    def __init__(self, preset: str = "tiny") -> None:
        self.preset = get_preset(preset)

    def get_unique_name(self) -> str:
        return f"mimir_features_{self.preset.name}"

    def compute_features(self, agent_input: Any) -> dict[str, torch.Tensor]:
        cams = agent_input.cameras[-1]
        images = []
        for name in navsim_agent.STITCHED:
            img = getattr(cams, name).image
            if img is None or np.asarray(img).size == 0:
                raise ValueError(f"AgentInput's current frame has no {name} image; the agent's sensor config asks "
                                 "for it")
            images.append(np.asarray(img))
        lidar = agent_input.lidars[-1].lidar_pc
        if lidar is None or np.asarray(lidar).size == 0:
            lidar = np.zeros((6, 0), dtype=np.float32)
        st = agent_input.ego_statuses[-1]
        feats = navsim_agent.frame_features(images[0], images[1], images[2], lidar, st.ego_velocity,
                                            st.ego_acceleration, st.driving_command, self.preset.name)
        return _tensors(openscene.features_sample(feats, np.zeros(3)), ("camera", "lidar_bev", "ego_status"))


class MimirTargetBuilder(_TargetBase):
    """trajectory and agent targets of a NAVSIM Scene, as `mimir data navsim` writes them (no map target)."""

    def __init__(self, preset: str = "tiny") -> None:
        self.preset = get_preset(preset)

    def get_unique_name(self) -> str:
        return f"mimir_targets_{self.preset.name}"

    def compute_targets(self, scene: Any) -> dict[str, torch.Tensor]:
        h, n = int(scene.scene_metadata.num_history_frames), self.preset.horizon_poses
        future = np.asarray(scene.get_future_trajectory(n).poses, dtype=np.float64)
        window = []
        for fr in scene.frames:  # the converter's frame-dict view of each frame's annotations
            a = fr.annotations
            window.append({"anns": None if a is None else {"gt_boxes": a.boxes, "gt_names": a.names,
                                                           "track_tokens": a.track_tokens}})
        out = openscene.agent_targets(window, h, future, self.preset, n)
        fields = dataset_fields(self.preset)
        out["trajectory"] = future.astype(np.float32)
        dtype, shape = fields["bev_semantic"]
        out["bev_semantic"] = np.zeros(shape, dtype=dtype)
        return _tensors(out, TARGET_FIELDS)


class MimirTrainingAgent(_AgentBase):
    """A NAVSIM agent that trains Mimir's guidance or planner network with NAVSIM's run_training."""

    def __init__(self, vocabulary: str, network: str = "planner", preset: str = "tiny", lr: float = 6e-4,
                 weight_decay: float = 1e-4, seed: int = 0, trajectory_sampling: Any = None,
                 requires_scene: bool = False) -> None:
        navsim_agent.check_sampling(trajectory_sampling)
        try:  # NAVSIM v2's AbstractAgent takes the sampling; v1's only requires_scene
            super().__init__(trajectory_sampling=trajectory_sampling, requires_scene=requires_scene)
        except TypeError:
            super().__init__(requires_scene=requires_scene)
        if network not in ("guidance", "planner"):
            raise ValueError(f"network must be guidance or planner, got {network!r}")
        from training.train import build_step

        self.network, self.preset, self.lr, self.weight_decay = network, get_preset(preset), lr, weight_decay
        self.vocabulary = Vocabulary.load(vocabulary)
        self.cfg, self.net, self.step, self.kind, _ = build_step(network, self.preset, self.vocabulary, {})
        for k in openscene.MAP_LOSS_WEIGHTS:  # no map target from the Scene here: as converted data without maps
            if hasattr(self.cfg, k):
                setattr(self.cfg, k, 0.0)
        self._gen = torch.Generator().manual_seed(int(seed))
        self.last_parts: dict[str, Any] = {}

    # --- NAVSIM's AbstractAgent interface -----------------------------------------------------------------
    def name(self) -> str:
        return f"mimir_{self.network}_training"

    def initialize(self) -> None:
        """Nothing to load: NAVSIM's trainer owns the weights (Lightning checkpoints)."""

    def get_sensor_config(self) -> Any:
        """The three front cameras and the LiDAR of the current frame (index 3): what the features use."""
        now = [3]
        return navsim_agent.navsim_api()["SensorConfig"](
            cam_f0=now, cam_l0=now, cam_l1=False, cam_l2=False, cam_r0=now, cam_r1=False, cam_r2=False,
            cam_b0=False, lidar_pc=now)

    def get_feature_builders(self) -> list[Any]:
        return [MimirFeatureBuilder(self.preset.name)]

    def get_target_builders(self) -> list[Any]:
        return [MimirTargetBuilder(self.preset.name)]

    def forward(self, features: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """The features, passed on: Mimir's training forward needs the targets (module docstring), so it runs in
        compute_loss."""
        return dict(features)

    def compute_loss(self, features: dict[str, torch.Tensor], targets: dict[str, torch.Tensor],
                     predictions: dict[str, torch.Tensor]) -> torch.Tensor:
        """The loss `mimir train` minimises for this network, on the batch; its parts stay in `last_parts`."""
        self.step.train(self.training)
        loss, parts = self.step({**features, **targets}, self._gen)
        self.last_parts = parts
        return loss

    def get_optimizers(self) -> torch.optim.Optimizer:
        """AdamW with `mimir train`'s defaults (lr 6e-4, weight decay 1e-4)."""
        return torch.optim.AdamW(self.net.parameters(), lr=self.lr, weight_decay=self.weight_decay)

    def compute_trajectory(self, agent_input: Any, scene: Any = None) -> Any:
        raise RuntimeError("MimirTrainingAgent trains; plans come from the live stack: score with MimirAgent "
                           "(datasources/navsim_agent.py, docs/navsim.md)")
