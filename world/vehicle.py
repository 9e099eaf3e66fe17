"""The ego vehicle under a planner: a `Plan` is tracked by the same LQR tracker + kinematic bicycle as the scorer.

Every 0.1 s the world re-runs the scorer's LQR tracker (`scoring.tracker.simulate`) from the vehicle's actual
state against the plan's 10 Hz reference and applies its first command (acceleration, steering angle) to the
highway-env vehicle: the tracker is the controller, the world is the vehicle.

With no fresh plan the vehicle keeps following the last one, shifted by its age; past its end the reference
holds the last pose, so the tracker brakes to a stop along the last plan. With no plan at all it brakes in
its lane (a reference that stays where it is).

The vehicle's pose is the box centre, which slips sideways off its heading; its rear axle moves exactly along
the heading as NAVSIM's kinematic bicycle with NAVSIM's wheel base (scoring.tracker, ExpertVehicle.step). So
the state, the plan and the reference are converted to the rear axle, the tracker runs with the scorer's
`EGO`, and the steering angle it commands is the one the world applies.
"""

from __future__ import annotations

import numpy as np

from schemas.world_types import EGO_LENGTH_M, EGO_WIDTH_M
from scoring.tracker import (
    AX,
    HEADING,
    SIM_DT_S,
    STATE_DIM,
    STEER,
    VX,
    YAW_RATE,
    X,
    Y,
    center_to_rear_axle,
    ego_params,
    reference_from_center_plan,
    simulate,
)

PLAN_DT_S = 0.5
EGO = ego_params(EGO_LENGTH_M, EGO_WIDTH_M)  # the scorer's model of the same vehicle (scene_from_log)

# The vehicle's controller: the lateral LQR weights (Q lateral error, Q heading error) it tracks a plan with.
# `lqr` is the scorer's own tracker (NAVSIM's weights), so the car does what the scorer simulated. `lqr-tight`
# weighs the lateral error 5x: NAVSIM's loose lateral weight lets the car swing ~0.3 m across the planned
# path on a curve (docs/world.md, "The vehicle's controller").
CONTROLLERS: dict[str, tuple[float, float] | None] = {"lqr": None, "lqr-tight": (5.0, 10.0)}
DEFAULT_CONTROLLER = "lqr"


def check_controller(name: str) -> str:
    """`name` if it is one of CONTROLLERS, else a one-line ValueError listing them."""
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; choose one of {', '.join(CONTROLLERS)}")
    return name


def tracker_state(ego_row: np.ndarray) -> np.ndarray:
    """schemas.world_types.EGO_FIELDS row (box centre) -> the tracker's 11-column state at the rear axle.

    The rear axle's speed is the centre's times cos(beta), beta = arctan(tan(steer) * lr / L) the side slip.
    """
    s = np.zeros(STATE_DIM)
    s[X], s[Y], s[HEADING], s[VX], s[AX], s[YAW_RATE], s[STEER] = (
        ego_row[0],
        ego_row[1],
        ego_row[2],
        max(0.0, ego_row[3]),
        ego_row[4],
        ego_row[5],
        ego_row[6],
    )
    beta = np.arctan(np.tan(s[STEER]) * EGO.rear_axle_to_center_m / EGO.wheel_base_m)
    s[VX] *= float(np.cos(beta))
    return center_to_rear_axle(s, EGO)


class PlanFollower:
    """Holds the latest plan (world-frame reference) and produces the next 10 Hz ego states."""

    def __init__(self, controller: str = DEFAULT_CONTROLLER) -> None:
        self.controller = check_controller(controller)
        self._lateral_weights = CONTROLLERS[controller]
        self._reference: np.ndarray | None = None  # (41, 3) world poses from the plan's frame time
        self._t_plan = 0.0
        self.plans_used = 0

    def set_plan(self, poses_ego: np.ndarray, pose_at_plan: np.ndarray, t_plan_s: float) -> None:
        """A plan: (8, 3) poses in the ego frame of the frame it was made for, that frame's world pose and time."""
        poses = np.asarray(poses_ego, dtype=np.float64).reshape(8, 3)
        if not np.isfinite(poses).all():
            raise ValueError("plan poses must be finite")
        origin = np.asarray(pose_at_plan, dtype=np.float64)
        self._reference = reference_from_center_plan(origin, poses[None], PLAN_DT_S, EGO)[0]  # rear axle
        self._t_plan = float(t_plan_s)
        self.plans_used += 1

    @property
    def has_plan(self) -> bool:
        return self._reference is not None

    def plan_age_s(self, t_now_s: float) -> float:
        return float("inf") if self._reference is None else t_now_s - self._t_plan

    def command(self, ego_row: np.ndarray, t_now_s: float) -> tuple[float, float]:
        """(acceleration m/s^2, steering angle rad, NAVSIM sign) for the next 0.1 s from the current state."""
        state = tracker_state(ego_row)
        n_ref = 41
        if self._reference is None:
            ref = np.repeat(state[None, [X, Y, HEADING]], n_ref, axis=0)
        else:
            offset = int(round((t_now_s - self._t_plan) / SIM_DT_S))
            idx = np.clip(np.arange(n_ref) + max(0, offset), 0, n_ref - 1)
            ref = self._reference[idx]
        nxt = simulate(state, ref[None], EGO, lateral_weights=self._lateral_weights)[0, 1]
        return float(nxt[AX]), float(nxt[STEER])
