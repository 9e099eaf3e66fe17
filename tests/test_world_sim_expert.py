"""Expert quality and junction commands: u-turn stays on road comfortably, roundabout is regulated and
names one exit, agent-frame alignment."""

from __future__ import annotations

import numpy as np
from highway_env.road.regulation import RegulatedRoad

from schemas.world_types import AGENT_FIELDS, COMMANDS
from world.logs import align_agent_frames, expert_comfort_stats, rollout_episode
from world.scenarios import route_choice
from world.sim import WorldSim


def test_align_agent_frames_sorts_ids_and_fills_nan() -> None:
    row = np.arange(len(AGENT_FIELDS), dtype=np.float64)
    frames = [(np.array([5, 2]), np.stack([row, row + 10])), (np.array([7]), row[None] + 20),
              (np.array([], dtype=np.int64), np.zeros((0, len(AGENT_FIELDS))))]
    ids, agents = align_agent_frames(frames)
    assert ids.tolist() == [2, 5, 7] and ids.dtype == np.int64
    assert agents.shape == (3, 3, len(AGENT_FIELDS))
    assert np.array_equal(agents[0, 1], row) and np.array_equal(agents[0, 0], row + 10)
    assert np.isnan(agents[0, 2]).all() and np.array_equal(agents[1, 2], row + 20) and np.isnan(agents[2]).all()
    ids, agents = align_agent_frames([])
    assert ids.shape == (0,) and agents.shape == (0, 0, len(AGENT_FIELDS))


def test_u_turn_expert_stays_on_road_comfortably() -> None:
    log = rollout_episode("u-turn", 100000, "val", duration_s=20.0)
    assert log is not None  # was off-road in the tight turn before the slip-compensated controller
    stats = expert_comfort_stats([log])
    assert stats["p99_abs_lat_acc"] < 3.0 and stats["p99_abs_jerk"] < 4.13 and stats["p99_abs_yaw_rate"] < 0.95
    assert stats["min_speed"] >= 0.0


def test_roundabout_is_regulated_and_names_one_exit() -> None:
    for name in ("left", "right"):
        seed = next(s for s in range(100) if route_choice("roundabout", s).name == name)
        sim = WorldSim("roundabout", seed)
        assert isinstance(sim.road, RegulatedRoad)
        assert all(v.road is sim.road for v in sim.road.vehicles)
        seen = set()
        for _ in range(150):
            seen.add(COMMANDS[sim.command()])
            sim.step()
            assert not sim.crashed and not sim.off_road
        assert seen <= {name, "straight"} and name in seen


def test_world_ego_moves_as_the_scorers_bicycle() -> None:
    """One world step from a logged state equals one kinematic-bicycle step of the scorer (rear axle, 3.089 m)."""
    from scoring.tracker import HEADING, SIM_DT_S, X, Y, center_to_rear_axle
    from world.vehicle import EGO, tracker_state

    log = rollout_episode("racetrack", 100001, "val", duration_s=8.0)
    assert log is not None
    steers = np.abs(log.ego[:, 6])
    assert steers.max() > 0.05  # the check needs curves
    worst_lat, worst_yaw = 0.0, 0.0
    for t in range(5, log.n_steps - 1):
        row = log.ego[t].copy()
        row[6] = log.ego[t + 1, 6]  # the steering applied during step t -> t + 1 (sets the rear axle's speed)
        s = tracker_state(row)
        h = s[HEADING]
        pred_xy = s[[X, Y]] + s[3] * SIM_DT_S * np.array([np.cos(h), np.sin(h)])
        pred_h = h + s[3] * np.tan(row[6]) / EGO.wheel_base_m * SIM_DT_S
        nxt = center_to_rear_axle(np.r_[log.ego[t + 1, :3], np.zeros(8)], EGO)
        d = nxt[[X, Y]] - pred_xy
        worst_lat = max(worst_lat, abs(float(-np.sin(h) * d[0] + np.cos(h) * d[1])))
        worst_yaw = max(worst_yaw, abs(float(np.angle(np.exp(1j * (nxt[HEADING] - pred_h))))))
    # the centre's Euler step moves the rear axle along its heading up to a second-order term (lr dh^2 / 2)
    assert worst_lat < 1e-4 and worst_yaw < 1e-9


def test_roundabout_route_has_smooth_connectors_and_stays_in_lane_margin() -> None:
    """highway-env's ring entries end metres from the ring lane: the route bridges them smoothly (curvature
    well under the 0.12 1/m of the raw kink) and the expert drives them without leaving the road."""
    sim = WorldSim("roundabout", 200001)
    assert len(sim.path.seams) == len(sim.path.lanes) - 1
    assert np.abs(sim.path.curvature).max() < 0.08
    steps = np.linalg.norm(np.diff(sim.path.xy, axis=0), axis=1)
    assert np.all(steps > 0) and np.all(steps <= 1.0 + 1e-9)
    for _ in range(150):
        sim.step()
        assert not sim.crashed and not sim.off_road
