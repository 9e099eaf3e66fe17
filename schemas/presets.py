"""Model/sensor presets (DESIGN section 10): one table that the world, the networks and the services share.

Sensor geometry lives here (not in world/) because message validation, the sensors and the networks must
agree on it. The BEV grid is ego-centred, heading-up, NAVSIM axes (x forward, y left) and shifted forward:
highway speeds put the 4 s goal up to ~110 m ahead, so it spans x in [-16, 112) and y in [-64, 64).
"""

from __future__ import annotations

from dataclasses import dataclass, field

# BEV semantic classes, in drawing priority (later overwrite earlier).
BEV_CLASSES = ("background", "drivable", "centreline", "boundary", "vehicle")


@dataclass(frozen=True)
class SensorSpec:
    camera_hw: tuple[int, int]
    bev_hw: tuple[int, int]
    bev_x_range: tuple[float, float] = (-16.0, 112.0)
    bev_y_range: tuple[float, float] = (-64.0, 64.0)
    lidar_rays: int = 720
    lidar_max_range_m: float = 110.0
    camera_fov_deg: float = 90.0
    camera_height_m: float = 1.6

    @property
    def bev_resolution_m(self) -> tuple[float, float]:
        """Metres per BEV pixel along (x, y)."""
        h, w = self.bev_hw
        return (
            (self.bev_x_range[1] - self.bev_x_range[0]) / h,
            (self.bev_y_range[1] - self.bev_y_range[0]) / w,
        )


@dataclass(frozen=True)
class Preset:
    name: str
    sensors: SensorSpec
    vocab_size: int
    width: int
    backbone: str  # "tiny" (own residual stacks) or "resnet34"
    n_anchors: int = 20
    horizon_poses: int = 8
    pose_dt_s: float = 0.5
    history_frames: int = 4
    guidance_every_k: int = 2
    extras: dict[str, float] = field(default_factory=dict)


PRESETS: dict[str, Preset] = {
    "tiny": Preset(
        name="tiny",
        sensors=SensorSpec(camera_hw=(64, 256), bev_hw=(64, 64)),
        vocab_size=2048,
        width=128,
        backbone="tiny",
    ),
    "paper": Preset(
        name="paper",
        sensors=SensorSpec(camera_hw=(256, 1024), bev_hw=(256, 256)),
        vocab_size=8192,
        width=256,
        backbone="resnet34",
    ),
}


def get_preset(name: str) -> Preset:
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}") from None
