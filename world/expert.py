"""The expert ego driver: route-following IDM + MOBIL, tuned to be comfortable, never reversing.

Why not highway-env's IDMVehicle as it is: its lateral gains give ~9 m/s^2 lateral acceleration in lane
changes, it drives 10 m/s through 9 m-radius turns, it can reverse, and it never moves over for an exit.
This subclass adds (1) a curvature speed profile along the route (lateral acceleration <= A_LAT_MAX, braking
into curves at DECEL_CURVE), (2) softer lane-keeping gains and rate limits on steering and acceleration
(jerk), (3) mandatory lane changes toward the lanes that continue along the route, and (4) speed >= 0.
The same vehicle can be driven externally (`external_control`), in which case only (4) applies.
"""

from __future__ import annotations

import numpy as np
from highway_env import utils
from highway_env.road.road import LaneIndex, Road
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from world.geometry import RoutePath

DT = 0.1


class ExpertVehicle(IDMVehicle):
    """Comfortable route-following IDM/MOBIL ego (sim frame inside; the sim converts to NAVSIM)."""

    # longitudinal (IDM) -- inside the NAVSIM comfort bounds lon acc in [-4.05, 2.40], |jerk| < 4.13
    ACC_MAX = 2.0
    COMFORT_ACC_MAX = 1.5
    COMFORT_ACC_MIN = -3.0
    BRAKE_MAX = 4.0
    JERK_MAX = 3.5
    TIME_WANTED = 1.5
    DISTANCE_WANTED = 8.0
    # lateral -- softer than the defaults (KP_LATERAL 1/0.6, KP_HEADING 5)
    KP_LATERAL = 1 / 1.2
    KP_HEADING = 2.5
    TAU_PURSUIT = 0.3
    YAW_ACC_MAX = 1.0  # rad/s^2: sets the (speed-dependent) steering rate limit
    # curve speed profile
    A_LAT_MAX = 2.0
    DECEL_CURVE = 1.2
    MIN_CURVE_SPEED = 3.0
    ROUTE_END_MARGIN_M = 6.0
    # lane changes
    LANE_CHANGE_DELAY = 2.0
    POLITENESS = 0.3
    LANE_CHANGE_MIN_ACC_GAIN = 0.4

    def __init__(self, road: Road, position: np.ndarray, heading: float = 0.0, speed: float = 0.0,
                 target_lane_index: LaneIndex | None = None, target_speed: float | None = None,
                 route: list | None = None) -> None:
        super().__init__(road, position, heading, speed, target_lane_index, target_speed, route,
                         enable_lane_change=True, timer=0.0)
        self.path: RoutePath | None = None
        self.path_index = 0
        self.good_lanes: dict[tuple[str, str], set[int]] = {}
        self.cruise_speed = float(target_speed or speed or 20.0)
        self.external_control: tuple[float, float] | None = None  # (accel, sim steering) for one tick
        self._prev_acc = 0.0
        self._prev_steer = 0.0

    @classmethod
    def take_over(cls, vehicle: Vehicle, route: list[LaneIndex], path: RoutePath,
                  good_lanes: dict[tuple[str, str], set[int]], cruise_speed: float) -> ExpertVehicle:
        """A new expert at `vehicle`'s exact state, following `route` (lane ids left free for MOBIL)."""
        ego = cls(vehicle.road, np.array(vehicle.position, dtype=np.float64), float(vehicle.heading),
                  max(0.0, float(vehicle.speed)), route=[(f, t, None) for f, t, _ in route])
        ego.lane_index = vehicle.road.network.get_closest_lane_index(ego.position, ego.heading)
        ego.lane = vehicle.road.network.get_lane(ego.lane_index)
        ego.target_lane_index = ego.lane_index
        ego.path = path
        ego.good_lanes = good_lanes
        ego.cruise_speed = float(cruise_speed)
        ego.target_speed = float(cruise_speed)
        return ego

    # ---- longitudinal ---------------------------------------------------------------------------------
    def curve_speed(self) -> float:
        """Highest speed from which every curve ahead can be taken at A_LAT_MAX after braking at DECEL_CURVE."""
        if self.path is None:
            return self.cruise_speed
        self.path_index = self.path.project(self.position, self.path_index)
        i0 = self.path_index
        i1 = min(len(self.path.s), i0 + 250)
        kappa = np.abs(self.path.curvature[i0:i1])
        v_allowed = np.sqrt(self.A_LAT_MAX / np.maximum(kappa, 1e-6))
        dist = np.maximum(self.path.s[i0:i1] - self.path.s[i0] - self.LENGTH / 2, 0.0)
        reach = np.sqrt(v_allowed**2 + 2 * self.DECEL_CURVE * dist)
        return float(max(self.MIN_CURVE_SPEED, min(self.cruise_speed, reach.min())))

    def route_end_acceleration(self) -> float:
        """IDM braking toward a standing point ROUTE_END_MARGIN_M before the route's end (arrive and stop).

        Without it highway-env's follow_road picks any next road at the end of the route -- at the
        intersection that is the opposite lane, a U-turn across the kerb.
        """
        if self.path is None:
            return self.ACC_MAX
        remaining = float(self.path.s[-1] - self.path.s[self.path_index]) - self.ROUTE_END_MARGIN_M
        if remaining > 120.0:
            return self.ACC_MAX
        if remaining <= 0.5:
            return -self.BRAKE_MAX if self.speed > 0 else 0.0
        gap = self.DISTANCE_WANTED * 0.3 + self.speed * self.TIME_WANTED + self.speed**2 / (
            2 * np.sqrt(self.COMFORT_ACC_MAX * -self.COMFORT_ACC_MIN))
        return float(-self.COMFORT_ACC_MAX * (gap / remaining) ** 2 + self.COMFORT_ACC_MAX)

    def steering_control(self, target_lane_index: LaneIndex) -> float:
        """highway-env's cascaded lateral/heading controller plus a curvature feed-forward term.

        The feed-forward (yaw rate = v * lane curvature) lets the heading gain stay soft (comfort) without
        the car drifting to the outside of roundabouts and turns.
        """
        lane = self.road.network.get_lane(target_lane_index)
        s, r = lane.local_coordinates(self.position)
        s_ahead = s + self.speed * self.TAU_PURSUIT
        heading_lane = lane.heading_at(s_ahead)
        kappa = float(utils.wrap_to_pi(lane.heading_at(s_ahead + 1.0) - lane.heading_at(s_ahead - 1.0))) / 2.0
        speed = utils.not_zero(self.speed)
        heading_cmd = np.arcsin(np.clip(-self.KP_LATERAL * r / speed, -1, 1))
        heading_ref = heading_lane + np.clip(heading_cmd, -np.pi / 4, np.pi / 4)
        heading_rate = self.speed * kappa + self.KP_HEADING * utils.wrap_to_pi(heading_ref - self.heading)
        slip = np.arcsin(np.clip(self.LENGTH / 2 / speed * heading_rate, -1, 1))
        return float(np.clip(np.arctan(2 * np.tan(slip)), -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE))

    def _smooth(self, acc: float, steer: float) -> tuple[float, float]:
        acc = float(np.clip(acc, -self.BRAKE_MAX, self.ACC_MAX))
        # jerk limit, but never delay braking that is harder than comfortable (a safety override)
        jerk_cap = self.JERK_MAX * DT if acc > self.COMFORT_ACC_MIN else 3 * self.JERK_MAX * DT
        acc = float(np.clip(acc, self._prev_acc - jerk_cap, self._prev_acc + self.JERK_MAX * DT))
        # yaw acc ~ v / (L/2) * d(beta)/dt and beta ~ steer / 2, so the wheel rate limit falls with speed
        rate = float(np.clip(self.YAW_ACC_MAX * self.LENGTH / max(self.speed, 1.0), 0.2, 1.5))
        steer = float(np.clip(steer, self._prev_steer - rate * DT, self._prev_steer + rate * DT))
        return acc, steer

    def act(self, action: dict | str | None = None) -> None:
        if self.external_control is not None:
            acc, steer = self.external_control
            self.external_control = None
            Vehicle.act(self, {"acceleration": float(acc), "steering": float(steer)})
            self._prev_acc, self._prev_steer = float(acc), float(steer)
            self.follow_road()
            return
        if self.crashed:
            return
        self.follow_road()
        self.change_lane_policy()
        self.target_speed = self.curve_speed()
        steer = float(np.clip(self.steering_control(self.target_lane_index),
                              -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE))
        front, rear = self.road.neighbour_vehicles(self, self.lane_index)
        acc = self.acceleration(ego_vehicle=self, front_vehicle=front, rear_vehicle=rear)
        if self.lane_index != self.target_lane_index:
            front, rear = self.road.neighbour_vehicles(self, self.target_lane_index)
            acc = min(acc, self.acceleration(ego_vehicle=self, front_vehicle=front, rear_vehicle=rear))
        acc = min(acc, self.route_end_acceleration())
        if self.speed <= 0.05 and acc < 0:
            acc = 0.0  # standing: never roll backwards
        acc, steer = self._smooth(acc, steer)
        self._prev_acc, self._prev_steer = acc, steer
        Vehicle.act(self, {"acceleration": acc, "steering": steer})

    def step(self, dt: float) -> None:
        # a stopped car with a braking command would reverse in the bicycle model: stop exactly instead
        if self.speed + self.action["acceleration"] * dt < 0:
            self.action["acceleration"] = -self.speed / dt
        super().step(dt)
        self.speed = max(0.0, float(self.speed))

    # ---- lateral --------------------------------------------------------------------------------------
    def change_lane_policy(self) -> None:
        """MOBIL between route-good lanes; a mandatory change toward them when in a lane that leaves the route."""
        if self.lane_index != self.target_lane_index:
            super().change_lane_policy()  # ongoing change: keep highway-env's abort logic
            return
        if not utils.do_every(self.LANE_CHANGE_DELAY, self.timer):
            return
        self.timer = 0
        if abs(self.speed) < 1:
            return
        road_key = self.lane_index[:2]
        good = self.good_lanes.get(road_key)
        current = self.lane_index[2]
        if good and current not in good:
            step = 1 if min(good, key=lambda g: abs(g - current)) > current else -1
            cand = (road_key[0], road_key[1], current + step)
            if self._lane_exists(cand) and self._safe_to_enter(cand):
                self.target_lane_index = cand
            return
        for lane_index in self.road.network.side_lanes(self.lane_index):
            if good is not None and lane_index[2] not in good:
                continue
            if not self.road.network.get_lane(lane_index).is_reachable_from(self.position):
                continue
            if self.mobil(lane_index):
                self.target_lane_index = lane_index
                return

    def _lane_exists(self, index: LaneIndex) -> bool:
        lanes = self.road.network.graph.get(index[0], {}).get(index[1], [])
        return 0 <= index[2] < len(lanes)

    def _safe_to_enter(self, lane_index: LaneIndex) -> bool:
        """MOBIL's safety criterion only (no incentive): nobody has to brake hard, including us."""
        if not self.road.network.get_lane(lane_index).is_reachable_from(self.position):
            return False
        new_front, new_rear = self.road.neighbour_vehicles(self, lane_index)
        if new_rear is not None:
            if self.acceleration(ego_vehicle=new_rear, front_vehicle=self) < -self.LANE_CHANGE_MAX_BRAKING_IMPOSED:
                return False
            if abs(self.lane_distance_to(new_rear)) < self.LENGTH + 3.0:
                return False
        if new_front is not None:
            if self.acceleration(ego_vehicle=self, front_vehicle=new_front) < self.COMFORT_ACC_MIN:
                return False
            if abs(self.lane_distance_to(new_front)) < self.LENGTH + 3.0:
                return False
        return True
