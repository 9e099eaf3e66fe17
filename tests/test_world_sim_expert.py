"""Expert quality and junction commands: u-turn stays on road comfortably, roundabout is regulated and
names one exit, agent-frame alignment."""

from __future__ import annotations

import numpy as np
from highway_env.road.regulation import RegulatedRoad

from world.logs import align_agent_frames, expert_comfort_stats, rollout_episode
from world.scenarios import route_choice
from world.sim import WorldSim
from world.types import AGENT_FIELDS, COMMANDS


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
