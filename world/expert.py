"""The expert ego driver: route-following IDM + MOBIL, tuned to be comfortable, never reversing.

Why not highway-env's IDMVehicle as it is: its lateral gains give ~9 m/s^2 lateral acceleration in lane
changes, its heading controller ignores the bicycle model's slip (a steady inward offset on tight curves),
it drives 10 m/s through 9 m-radius turns, it can reverse, it never yields at junctions and it never moves
over for an exit. This subclass adds (1) a curvature speed profile along the route (lateral acceleration
<= A_LAT_MAX, braking into curves at DECEL_CURVE), (2) a course controller with a curvature feed-forward and
a lateral-acceleration budget for corrections and lane changes, (3) rate limits on steering and acceleration
(jerk) and a smooth stop, (4) yielding at crossings (gap acceptance against the other vehicles' predicted
routes, respecting lane priorities), (5) mandatory lane changes toward the lanes that continue along the
route, (6) speed >= 0 and (7) NAVSIM's axle geometry instead of highway-env's axles at the box ends (`step`).
On a route lane it steers along the route path (world.geometry.route_path: smooth connectors where lanes do
not meet); on any lane it keeps it aims a little inside on curves. The same vehicle can be driven
externally (`external_control`), in which case only (6) and (7) apply.
"""

from __future__ import annotations

import numpy as np
from highway_env import utils
from highway_env.road.road import LaneIndex, Road
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from scoring.tracker import REAR_AXLE_TO_CENTER_M, WHEEL_BASE_M
from world.geometry import RoutePath

DT = 0.1


class ExpertVehicle(IDMVehicle):
    """Comfortable route-following IDM/MOBIL ego (sim frame inside; the sim converts to NAVSIM)."""

    # kinematics (step): NAVSIM's axles, the scorer's bicycle
    WHEEL_BASE = WHEEL_BASE_M
    REAR_TO_CENTER = REAR_AXLE_TO_CENTER_M
    # longitudinal (IDM) -- inside the NAVSIM comfort bounds lon acc in [-4.05, 2.40], |jerk| < 4.13
    ACC_MAX = 2.0
    COMFORT_ACC_MAX = 1.5
    COMFORT_ACC_MIN = -3.0
    BRAKE_MAX = 4.0
    JERK_MAX = 3.0  # |jerk| cap on every change of acceleration ...
    JERK_EMERGENCY = 6.0  # ... except a braking onset when IDM asks for more than BRAKE_EMERGENCY
    BRAKE_EMERGENCY = 3.5
    TIME_WANTED = 1.5
    DISTANCE_WANTED = 8.0
    # lateral -- softer than the defaults (KP_LATERAL 1/0.6, KP_HEADING 5)
    KP_LATERAL = 1 / 1.2
    KP_HEADING = 2.5
    TAU_PURSUIT = 0.3
    YAW_ACC_MAX = 1.0  # rad/s^2: sets the (speed-dependent) steering rate limit
    A_LAT_CORRECTION = 0.9  # m/s^2: lateral acceleration budget of lane changes, on top of curves
    A_LAT_KEEP = 1.5  # m/s^2: the same for lane keeping (seams where lanes join at an angle need more)
    # curve speed profile
    A_LAT_MAX = 1.8
    DECEL_CURVE = 1.2
    K_SPEED = 1.0  # 1/s: gain of the curve-speed tracking
    MIN_CURVE_SPEED = 3.0
    CURVE_CUT_GAIN_M2 = 8.0  # inward offset on curves (any lane kept) = gain x curvature (0.33 m at R = 24 m) ...
    CURVE_CUT_MAX_M = 0.4  # ... at most this
    ROUTE_END_MARGIN_M = 6.0
    # junctions: yield to anyone who reaches a crossing point of our route before we have cleared it
    CONFLICT_RADIUS_M = 3.0
    CONFLICT_HORIZON_S = 5.0
    CONFLICT_LOOKAHEAD_M = 45.0
    YIELD_GAP_S = 1.5
    CLEAR_ACCEL = 1.0  # m/s^2 assumed when judging whether we clear a crossing point in time
    STOP_MARGIN_M = 3.0
    STOP_LINE_REACH_M = 15.0
    YIELD_DECEL_MAX = 3.0  # never brake harder than this to give way (commit instead)
    # lane changes
    LANE_CHANGE_DELAY = 2.0
    MANDATORY_CHANGE_DELAY = 0.5
    MERGE_DECEL_MAX = 2.0  # braking allowed to line up behind the target lane's leader
    POLITENESS = 0.3
    LANE_CHANGE_MIN_ACC_GAIN = 0.4
    NO_CHANGE_CURVATURE = 0.01  # 1/m: no discretionary lane change where the route is this curved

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
        self.yield_at_junctions = False  # the sim turns it on for scenarios with crossings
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

    def settle_start(self, max_brake: float = 1.5) -> None:
        """Make the start state consistent: at most cruise speed, slow enough that the leader needs no hard
        braking (the envs start the ego at 30 m/s on 20 m/s roads or 25 m behind slower traffic), and the
        acceleration memory at the acceleration the expert wants (no jerk spike on the first tick)."""
        v_max = min(float(self.speed), self.cruise_speed, self.curve_speed())
        front, _ = self.road.neighbour_vehicles(self, self.lane_index)
        for v in np.arange(v_max, -0.25, -0.5):
            self.speed = float(max(v, 0.0))
            if front is None or self.acceleration(ego_vehicle=self, front_vehicle=front) >= -max_brake:
                break
        acc = self.acceleration(ego_vehicle=self, front_vehicle=front)
        acc = min(acc, self.curve_acceleration(), self.route_end_acceleration())
        self._prev_acc = float(np.clip(acc, -max_brake, self.COMFORT_ACC_MAX))

    # ---- longitudinal ---------------------------------------------------------------------------------
    # ---- longitudinal ---------------------------------------------------------------------------------
    def _profile_speed(self) -> tuple[float, bool]:
        """(speed the curves ahead allow after braking at DECEL_CURVE, whether the binding curve lies ahead)."""
        if self.path is None:
            return self.cruise_speed, False
        self.path_index = self.path.project(self.position, self.path_index)
        i0 = self.path_index
        i1 = min(len(self.path.s), i0 + 250)
        kappa = np.abs(self.path.curvature[i0:i1])
        radius = getattr(self.lane, "radius", None)
        if radius:  # on a circular lane other than the route's (inner lane): its own curvature here
            kappa[:10] = np.maximum(kappa[:10], 1.0 / float(radius))
        v_allowed = np.sqrt(self.A_LAT_MAX / np.maximum(kappa, 1e-6))
        dist = np.maximum(self.path.s[i0:i1] - self.path.s[i0] - self.LENGTH / 2, 0.0)
        reach = np.sqrt(v_allowed**2 + 2 * self.DECEL_CURVE * dist)
        j = int(np.argmin(reach))
        v = float(max(self.MIN_CURVE_SPEED, min(self.cruise_speed, reach[j])))
        return v, bool(dist[j] > 0.5 and reach[j] < self.cruise_speed)

    def curve_speed(self) -> float:
        """Highest speed from which every curve ahead can be taken at A_LAT_MAX after braking at DECEL_CURVE."""
        return self._profile_speed()[0]

    def curve_acceleration(self) -> float:
        """Track the curve speed profile: feed-forward braking at DECEL_CURVE on its slope, plus a P term."""
        v_prof, braking = self._profile_speed()
        if self.speed < v_prof - 2.0:
            return self.ACC_MAX
        ff = -self.DECEL_CURVE if braking else 0.0
        return float(ff + self.K_SPEED * (v_prof - self.speed))

    def merge_acceleration(self) -> float:
        """While a mandatory lane change is pending, also follow the target lane's leader (gently), so the
        ego slots in behind slower traffic there instead of driving past every gap (exit ramps)."""
        good = self.good_lanes.get(self.lane_index[:2])
        current = self.lane_index[2]
        if not good or current in good or self.lane_index != self.target_lane_index:
            return self.ACC_MAX
        step = 1 if min(good, key=lambda g: abs(g - current)) > current else -1
        cand = (self.lane_index[0], self.lane_index[1], current + step)
        if not self._lane_exists(cand):
            return self.ACC_MAX
        front, _ = self.road.neighbour_vehicles(self, cand)
        if front is None:
            return self.ACC_MAX
        return max(float(self.acceleration(ego_vehicle=self, front_vehicle=front)), -self.MERGE_DECEL_MAX)

    def stop_acceleration(self, distance: float) -> float:
        """IDM braking toward a standing point `distance` metres ahead of the front bumper."""
        if distance <= 0.5:
            return -self.BRAKE_MAX if self.speed > 0.05 else 0.0
        gap = self.DISTANCE_WANTED * 0.3 + self.speed * self.TIME_WANTED + self.speed**2 / (
            2 * np.sqrt(self.COMFORT_ACC_MAX * -self.COMFORT_ACC_MIN))
        return float(-self.COMFORT_ACC_MAX * (gap / distance) ** 2 + self.COMFORT_ACC_MAX)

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
        return self.stop_acceleration(remaining)

    def junction_acceleration(self) -> float:
        """Yield at crossings: IDM-stop before the first conflict point of the route ahead, if we must give way.

        A conflict is another vehicle whose constant-speed prediction along its own route passes within
        CONFLICT_RADIUS_M of our route ahead. We give way when it gets there before we would have cleared the
        point (plus YIELD_GAP_S), unless its lane has lower priority and it can still stop (RegulatedRoad
        makes it yield), or we can no longer stop before the point (then we commit).
        """
        if self.path is None or not self.yield_at_junctions:
            return self.ACC_MAX
        i0 = self.path_index
        i1 = int(np.searchsorted(self.path.s, self.path.s[i0] + self.CONFLICT_LOOKAHEAD_M))
        ahead = self.path.xy[i0:i1]
        if len(ahead) < 2:
            return self.ACC_MAX
        s_ahead = self.path.s[i0:i1] - self.path.s[i0]
        times = np.arange(0.0, self.CONFLICT_HORIZON_S + 1e-9, 0.25)
        my_priority = getattr(self.lane, "priority", 0)
        forward = np.array([np.cos(self.heading), np.sin(self.heading)])
        best = self.ACC_MAX
        for other in self.road.vehicles:
            if other is self or np.linalg.norm(other.position - self.position) > self.CONFLICT_LOOKAHEAD_M + 40:
                continue
            d_now = np.linalg.norm(ahead - other.position[None, :], axis=1)
            k_now = int(np.argmin(d_now))
            dh = abs(float(utils.wrap_to_pi(other.heading - self.path.heading[i0 + k_now])))
            if d_now[k_now] < self.CONFLICT_RADIUS_M and dh < np.pi / 4:
                continue  # already on our route, same direction: a leader, IDM handles it
            rel = other.position - self.position
            if np.linalg.norm(rel) < 3 * self.LENGTH and float(np.dot(rel, forward)) < 0:
                continue  # behind us
            pos = self._predict(other, times)
            hit = np.linalg.norm(pos[:, None, :] - ahead[None, :, :], axis=2) < self.CONFLICT_RADIUS_M  # (T, M)
            if not hit.any():
                continue
            t_idx = int(np.argmax(hit.any(axis=1)))
            d_conflict = float(s_ahead[int(np.argmax(hit[t_idx]))]) - self.LENGTH / 2
            t_other = float(times[t_idx])
            clear = max(d_conflict + 2 * self.CONFLICT_RADIUS_M + self.LENGTH, 0.0)
            a = self.CLEAR_ACCEL  # we would clear it accelerating gently from the current speed
            t_clear = (-self.speed + np.sqrt(self.speed**2 + 2 * a * clear)) / a
            if t_other > t_clear + self.YIELD_GAP_S:
                continue
            stop_at = self._stop_line(d_conflict - self.STOP_MARGIN_M, s_ahead)
            if self.speed**2 / (2 * self.YIELD_DECEL_MAX) > stop_at + 1.0:
                continue  # too late to stop comfortably before it: commit
            other_priority = getattr(getattr(other, "lane", None), "priority", 0)
            if other_priority < my_priority and other.speed * t_other > other.speed**2 / (2 * 5.0) + 2.0:
                continue  # it has to give way and still can
            best = min(best, max(self.stop_acceleration(stop_at), -self.YIELD_DECEL_MAX))
        return best

    def _stop_line(self, limit: float, s_ahead: np.ndarray) -> float:
        """Where to wait for a conflict `limit` metres ahead: the last lane seam of the route before it (the
        junction entry) if there is one within STOP_LINE_REACH_M, -inf if we have just passed one (inside the
        junction: commit), else `limit` itself."""
        assert self.path is not None
        s0 = float(self.path.s[self.path_index])
        seams = [b - s0 for b in self._seams if 0.0 <= b - s0 - self.LENGTH / 2 <= limit]
        if seams and limit - (seams[-1] - self.LENGTH / 2) <= self.STOP_LINE_REACH_M:
            return seams[-1] - self.LENGTH / 2
        passed = [b - s0 for b in self._seams if -self.STOP_LINE_REACH_M <= b - s0 - self.LENGTH / 2 < 0.0]
        if passed and limit - (passed[-1] - self.LENGTH / 2) <= self.STOP_LINE_REACH_M:
            return -np.inf  # already past the junction entry: never wait inside the junction, clear it
        return limit

    @property
    def _seams(self) -> list[float]:
        """Arc lengths of the route's lane seams (where a connector starts, if the lanes do not meet)."""
        assert self.path is not None
        return [float(b) for b in self.path.seams]

    def predict_trajectory_constant_speed(self, times: np.ndarray) -> tuple[list[np.ndarray], list[float]]:
        """Constant-speed positions along our RoutePath (RegulatedRoad's conflict test asks every vehicle).

        highway-env's version walks the lane route with the current lane id, which fails where the next
        road has fewer lanes (roundabout ring -> exit)."""
        if self.path is None:
            return super().predict_trajectory_constant_speed(times)
        s = self.path.s[self.path_index] + float(self.speed) * np.asarray(times, dtype=np.float64)
        j = np.clip(np.searchsorted(self.path.s, s), 0, len(self.path.s) - 1)
        return [self.path.xy[k].copy() for k in j], [float(self.path.heading[k]) for k in j]

    @staticmethod
    def _predict(other: Vehicle, times: np.ndarray) -> np.ndarray:
        """(T, 2) constant-speed positions of `other` along its route (straight ahead if it has none)."""
        if getattr(other, "route", None) and hasattr(other, "predict_trajectory_constant_speed"):
            try:
                pos, _ = other.predict_trajectory_constant_speed(times[1:])
                return np.vstack([other.position[None, :], np.asarray(pos)])
            except (IndexError, KeyError, ValueError):
                pass  # a route whose lane ids do not match the network
        direction = np.array([np.cos(other.heading), np.sin(other.heading)])
        return other.position[None, :] + times[:, None] * float(other.speed) * direction[None, :]

    def steering_control(self, target_lane_index: LaneIndex) -> float:
        """Lane-keeping controller on the target lane: slip-compensated heading loop plus curvature feed-forward.

        highway-env's controller aims the *body* heading at the lane heading 0.3 s ahead, but the bicycle
        model moves along heading + slip; on a tight curve both bias the car inward (off-road in the u-turn).
        Here the heading reference is the lane heading at the current station minus the steady slip the
        curve needs (the feed-forward uses the curvature slightly ahead), and the feedback's lateral
        acceleration is capped so that lane changes and corrections stay comfortable.
        """
        changing = target_lane_index[:2] == self.lane_index[:2] and target_lane_index != self.lane_index
        ref = None if changing else self._route_reference(target_lane_index)
        if ref is None:
            lane = self.road.network.get_lane(target_lane_index)
            s, r = lane.local_coordinates(self.position)
            s = max(float(s), 0.0)  # before a lane's start, not its (circular) extrapolation backwards
            s_ahead = s + self.speed * self.TAU_PURSUIT
            kappa = float(utils.wrap_to_pi(lane.heading_at(s_ahead + 1.0) - lane.heading_at(s_ahead - 1.0))) / 2.0
            lane_heading = float(lane.heading_at(s))
        else:
            lane_heading, r, kappa = ref
        if not changing:
            # drivers cut curves a little: aim inside the centreline (positive r is toward the centre of a
            # kappa > 0 turn, on lanes and on the route path alike)
            r -= float(np.sign(kappa)) * min(self.CURVE_CUT_MAX_M, self.CURVE_CUT_GAIN_M2 * abs(kappa))
        speed = max(float(self.speed), 1.0)
        # body heading that makes the course follow the lane: minus the steady slip the curve needs
        slip_ss = float(np.arcsin(np.clip(self.REAR_TO_CENTER * kappa, -1, 1)))
        course_cmd = np.arcsin(np.clip(-self.KP_LATERAL * r / speed, -1, 1))
        heading_ref = lane_heading - slip_ss + float(np.clip(course_cmd, -np.pi / 6, np.pi / 6))
        feedback = self.KP_HEADING * float(utils.wrap_to_pi(heading_ref - self.heading))
        # budget: tight for a lane change (same road), looser for keeping, none at a badly joined lane seam
        error = abs(float(utils.wrap_to_pi(lane_heading - self.heading)))
        budget = self.A_LAT_CORRECTION if changing else (self.A_LAT_KEEP if error < 0.3 else 10.0)
        cap = budget / speed
        heading_rate = self.speed * kappa + float(np.clip(feedback, -cap, cap))
        slip = np.arcsin(np.clip(self.REAR_TO_CENTER / speed * heading_rate, -1, 1))
        steer = np.arctan(self.WHEEL_BASE / self.REAR_TO_CENTER * np.tan(slip))
        return float(np.clip(steer, -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE))

    def follow_road(self) -> None:
        """highway-env's lane hand-over, but onto the next road's lane we are physically in.

        highway-env picks the next road's lane closest to the end of the current lane's centreline; where a
        ramp ends between two lanes that can be the farther one, which starts a lane change nobody checked
        (a crash into traffic from behind on a merge). Here the lane nearest the car is taken, and lane
        changes are left to `change_lane_policy`, with its safety check."""
        before = self.target_lane_index
        super().follow_road()
        after = self.target_lane_index
        if after[:2] != before[:2]:
            lanes = self.road.network.graph[after[0]][after[1]]
            nearest = min(range(len(lanes)), key=lambda i: lanes[i].distance(self.position))
            self.target_lane_index = (after[0], after[1], nearest)

    def _route_reference(self, target_lane_index: LaneIndex) -> tuple[float, float, float] | None:
        """(heading, lateral offset, curvature ahead) on the route path, when the ego keeps a route lane.

        The route path differs from the lanes only at connectors (lanes that do not meet); following it
        there is what makes the roundabout entry and exit smooth. Off the route (another lane of a
        multi-lane road) the lane itself is the reference."""
        if self.path is None or target_lane_index not in self._route_lanes:
            return None
        k = self.path.project(self.position, self.path_index)
        base = self.path.xy[k]
        h = float(self.path.heading[k])
        d = np.asarray(self.position, dtype=np.float64) - base
        along = float(d[0] * np.cos(h) + d[1] * np.sin(h))
        r = float(-d[0] * np.sin(h) + d[1] * np.cos(h))
        if abs(r) > 2.0 or abs(along) > 1.5:
            return None  # not near the route here (the projection found another part of it)
        s_ahead = float(self.path.s[k]) + self.speed * self.TAU_PURSUIT
        j = min(int(np.searchsorted(self.path.s, s_ahead)), len(self.path.s) - 1)
        return h, r, float(self.path.curvature[j])

    @property
    def _route_lanes(self) -> set[LaneIndex]:
        assert self.path is not None
        if getattr(self, "_route_lane_set", None) is None:
            self._route_lane_set = set(self.path.lanes)
        return self._route_lane_set

    def _smooth(self, acc: float, steer: float) -> tuple[float, float]:
        acc = float(np.clip(acc, -self.BRAKE_MAX, self.ACC_MAX))
        emergency = acc < -self.BRAKE_EMERGENCY and self.speed > 3.0
        jerk_down = self.JERK_EMERGENCY if emergency else self.JERK_MAX
        acc = float(np.clip(acc, self._prev_acc - jerk_down * DT, self._prev_acc + self.JERK_MAX * DT))
        # stop smoothly: braking fades out as the speed goes to zero (|a| <= sqrt(2 J v)), no step at standstill
        if acc < 0:
            acc = max(acc, -float(np.sqrt(2 * self.JERK_MAX * max(float(self.speed), 0.0))))
        # yaw rate = v tan(steer) / L, so yaw acc ~ v / L * d(steer)/dt: the wheel rate limit falls with speed
        rate = float(np.clip(self.YAW_ACC_MAX * self.WHEEL_BASE / max(self.speed, 1.0), 0.2, 1.5))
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
        self.target_speed = self.cruise_speed
        steer = float(np.clip(self.steering_control(self.target_lane_index),
                              -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE))
        front, rear = self.road.neighbour_vehicles(self, self.lane_index)
        acc = self.acceleration(ego_vehicle=self, front_vehicle=front, rear_vehicle=rear)
        if self.lane_index != self.target_lane_index:
            front, rear = self.road.neighbour_vehicles(self, self.target_lane_index)
            acc = min(acc, self.acceleration(ego_vehicle=self, front_vehicle=front, rear_vehicle=rear))
        acc = min(acc, self.curve_acceleration(), self.route_end_acceleration(), self.junction_acceleration(),
                  self.merge_acceleration())
        if self.speed <= 0.05 and acc < 0:
            acc = 0.0  # standing: never roll backwards
        acc, steer = self._smooth(acc, steer)
        self._prev_acc, self._prev_steer = acc, steer
        Vehicle.act(self, {"acceleration": acc, "steering": steer})

    def step(self, dt: float) -> None:
        """highway-env's bicycle with NAVSIM's axles instead of axles at the box ends, and no reversing.

        highway-env moves the box centre at beta = arctan(tan(delta) / 2) with heading rate v sin(beta) / (L/2):
        a 5 m wheel base for a 5 m car, so sluggish that NAVSIM's LQR (tuned for 3.089 m) lags every curve.
        The same equations with the rear axle `REAR_TO_CENTER` behind the centre and `WHEEL_BASE` between
        the axles are NAVSIM's rear-axle kinematic bicycle (scoring.tracker); this Euler step of the centre and
        the tracker's Euler step of the rear axle agree to second order (2e-5 m per 0.1 s step in curves).
        """
        self.timer += dt  # IDMVehicle.step's decision timer (lane-change cadence)
        # a stopped car with a braking command would reverse in the bicycle model: stop exactly instead
        if self.speed + self.action["acceleration"] * dt < 0:
            self.action["acceleration"] = -self.speed / dt
        self.clip_actions()
        delta = float(self.action["steering"])
        beta = float(np.arctan(self.REAR_TO_CENTER / self.WHEEL_BASE * np.tan(delta)))
        self.position += self.speed * np.array([np.cos(self.heading + beta), np.sin(self.heading + beta)]) * dt
        if self.impact is not None:
            self.position += self.impact
            self.crashed = True
            self.impact = None
        self.heading += self.speed * np.sin(beta) / self.REAR_TO_CENTER * dt
        self.speed = max(0.0, float(self.speed + self.action["acceleration"] * dt))
        self.on_state_update()

    # ---- lateral --------------------------------------------------------------------------------------
    def change_lane_policy(self) -> None:
        """MOBIL between route-good lanes; a mandatory change toward them when in a lane that leaves the route."""
        if self.lane_index != self.target_lane_index:
            super().change_lane_policy()  # ongoing change: keep highway-env's abort logic
            return
        road_key = self.lane_index[:2]
        good = self.good_lanes.get(road_key)
        current = self.lane_index[2]
        mandatory = bool(good) and current not in good
        if not utils.do_every(self.MANDATORY_CHANGE_DELAY if mandatory else self.LANE_CHANGE_DELAY, self.timer):
            return
        self.timer = 0
        if abs(self.speed) < 1:
            return
        if mandatory:
            step = 1 if min(good, key=lambda g: abs(g - current)) > current else -1
            cand = (road_key[0], road_key[1], current + step)
            if self._lane_exists(cand) and self._safe_to_enter(cand):
                self.target_lane_index = cand
            return
        if self._route_curved_ahead():
            return  # no discretionary change in a curve or a junction
        for lane_index in self.road.network.side_lanes(self.lane_index):
            if good is not None and lane_index[2] not in good:
                continue
            if not self.road.network.get_lane(lane_index).is_reachable_from(self.position):
                continue
            if self.mobil(lane_index):
                self.target_lane_index = lane_index
                return

    def _route_curved_ahead(self, horizon_s: float = 4.0) -> bool:
        """Whether the route within the next `horizon_s` seconds (at least 30 m) bends noticeably."""
        if self.path is None:
            return False
        i0 = self.path_index
        i1 = int(np.searchsorted(self.path.s, self.path.s[i0] + max(30.0, self.speed * horizon_s)))
        return bool(np.any(np.abs(self.path.curvature[i0:i1 + 1]) > self.NO_CHANGE_CURVATURE))

    def _clear_behind(self, lane_index: LaneIndex, reach_m: float = 60.0, min_ttc_s: float = 3.0) -> bool:
        """Nobody behind us in that lane (or in the road before it, which neighbour_vehicles does not see)
        is closer than a car length + 3 m or closing in under `min_ttc_s`."""
        lane = self.road.network.get_lane(lane_index)
        s_me = float(lane.local_coordinates(self.position)[0])
        for other in self.road.vehicles:
            if other is self:
                continue
            s, r = (float(c) for c in lane.local_coordinates(other.position))
            if not (s_me - reach_m < s <= s_me) or abs(r) > lane.width_at(s) / 2 + 0.5:
                continue
            gap = s_me - s - self.LENGTH
            closing = float(other.speed) - float(self.speed)
            if gap < self.LENGTH + 3.0 or (closing > 0 and gap / closing < min_ttc_s):
                return False
        return True

    def _lane_exists(self, index: LaneIndex) -> bool:
        lanes = self.road.network.graph.get(index[0], {}).get(index[1], [])
        return 0 <= index[2] < len(lanes)

    def _safe_to_enter(self, lane_index: LaneIndex) -> bool:
        """MOBIL's safety criterion only (no incentive): nobody has to brake hard, including us."""
        if not self.road.network.get_lane(lane_index).is_reachable_from(self.position):
            return False
        if not self._clear_behind(lane_index):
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
