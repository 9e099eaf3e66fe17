"""WorldSim: seeds/splits parsing, determinism, every scenario rolls out, frame convention, no reverse."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from highway_env.vehicle.behavior import IDMVehicle

from schemas.world_types import AGENT_FIELDS, COMMANDS, EGO_FIELDS
from world.scenarios import CATALOGUE, route_choice
from world.sim import WorldSim
from world.splits import SCENARIOS, SPLIT_SEEDS, parse_scenarios, parse_seeds, split_of_seed

REPO = Path(__file__).resolve().parents[1]


def _run(scenario: str, seed: int, steps: int) -> tuple[np.ndarray, list[np.ndarray]]:
    sim = WorldSim(scenario, seed)
    ego, agents = [], []
    for _ in range(steps):
        sim.step()
        ego.append(sim.ego_state())
        agents.append(np.concatenate([a.reshape(-1) for a in sim.agents()]).astype(np.float64))
    return np.array(ego), agents


def test_parse_seeds_and_scenarios() -> None:
    assert parse_seeds("3:7") == range(3, 7)
    assert parse_seeds("5") == range(5, 6)
    for bad in ("", "a:b", "7:3", "3:3", "-1:4", "1:2:3"):
        with pytest.raises(ValueError):
            parse_seeds(bad)
    assert parse_scenarios("merge,highway,merge") == ("merge", "highway")
    assert parse_scenarios("all") == SCENARIOS
    with pytest.raises(ValueError, match="unknown scenario"):
        parse_scenarios("highway,mars")
    with pytest.raises(ValueError):
        parse_scenarios(" , ")


def test_splits_are_disjoint_and_catalogue_matches() -> None:
    ranges = sorted(SPLIT_SEEDS.values())
    for (_a0, a1), (b0, _b1) in zip(ranges, ranges[1:], strict=False):
        assert a1 <= b0
    assert split_of_seed(SPLIT_SEEDS["val"][0]) == "val"
    assert split_of_seed(SPLIT_SEEDS["holdout"][1]) is None
    assert set(CATALOGUE) == set(SCENARIOS)
    assert len(SCENARIOS) >= 8


@pytest.mark.parametrize("scenario", ["highway", "intersection", "roundabout"])
def test_same_seed_identical(scenario: str) -> None:
    ego_a, ag_a = _run(scenario, 11, 25)
    ego_b, ag_b = _run(scenario, 11, 25)
    assert np.array_equal(ego_a, ego_b)
    assert all(np.array_equal(x, y) for x, y in zip(ag_a, ag_b, strict=True))
    ego_c, _ = _run(scenario, 12, 25)
    assert not np.array_equal(ego_a, ego_c)


def test_identical_across_processes() -> None:
    code = (
        "import hashlib, numpy as np\n"
        "from world.sim import WorldSim\n"
        "s = WorldSim('intersection', 4)\n"
        "h = hashlib.sha1()\n"
        "for _ in range(20):\n"
        "    s.step(); h.update(s.ego_state().tobytes()); h.update(s.agents()[1].tobytes())\n"
        "print(h.hexdigest())\n"
    )
    digests = []
    for hash_seed in ("1", "99"):
        env = dict(os.environ, PYTHONHASHSEED=hash_seed)
        env.pop("SDL_VIDEODRIVER", None)
        out = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True, text=True,
                             timeout=120, check=True)
        digests.append(out.stdout.strip().splitlines()[-1])
    assert digests[0] == digests[1] and len(digests[0]) == 40


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_scenario_rolls_out_on_road_without_reversing(scenario: str) -> None:
    sim = WorldSim(scenario, 3)
    assert sim.geometry.lanes and sim.route_centerline.shape[1] == 2
    assert np.all(np.linalg.norm(np.diff(sim.route_centerline, axis=0), axis=1) <= 1.0 + 1e-6)
    for _ in range(30):
        sim.step()
        state = sim.ego_state()
        assert state.shape == (len(EGO_FIELDS),) and np.all(np.isfinite(state))
        assert state[3] >= 0.0
        ids, agents = sim.agents()
        assert agents.shape == (len(ids), len(AGENT_FIELDS)) and np.all(agents[:, 3] >= 0.0)
        assert 0 <= sim.command() < len(COMMANDS)
        if sim.crashed:
            break
        assert not sim.off_road, f"{scenario}: expert left the drivable area at t={sim.time_s}"
        assert sim.geometry.in_drivable(state[None, :2]).all()
    assert sim.route_progress_m > 0.0


def test_frame_convention_heading_ccw_y_left() -> None:
    # the intersection 'left' route must turn counter-clockwise (+90 deg) and to +y of the ego's start
    seed = next(s for s in range(50) if route_choice("intersection", s).name == "left")
    sim = WorldSim("intersection", seed)
    c = sim.route_centerline
    h0 = np.arctan2(*(c[5] - c[0])[::-1])
    h1 = np.arctan2(*(c[-1] - c[-6])[::-1])
    turn = (h1 - h0 + np.pi) % (2 * np.pi) - np.pi
    assert turn == pytest.approx(np.pi / 2, abs=0.2)
    local = np.array([[np.cos(h0), np.sin(h0)], [-np.sin(h0), np.cos(h0)]]) @ (c[-1] - c[0])
    assert local[1] > 20.0  # the end of a left turn lies to the left (y > 0)
    # states: motion direction agrees with the heading, and yaw rate with the heading change
    states = []
    for _ in range(60):
        sim.step()
        states.append(sim.ego_state())
    s = np.array(states)
    vel = np.diff(s[:, :2], axis=0) / 0.1
    moving = s[1:, 3] > 1.0
    dirs = np.arctan2(vel[:, 1], vel[:, 0])
    err = (dirs - s[1:, 2] + np.pi) % (2 * np.pi) - np.pi
    assert np.all(np.abs(err[moving]) < 0.3)
    dh = (np.diff(s[:, 2]) + np.pi) % (2 * np.pi) - np.pi
    assert np.allclose(dh / 0.1, s[1:, 5], atol=1e-9)
    cmds = {COMMANDS[sim.command()]}
    assert cmds <= set(COMMANDS)


def test_left_route_gives_left_command() -> None:
    seed = next(s for s in range(50) if route_choice("intersection", s).name == "left")
    sim = WorldSim("intersection", seed)
    seen = set()
    for _ in range(60):
        seen.add(COMMANDS[sim.command()])
        sim.step()
    assert "left" in seen and "right" not in seen


def test_external_control_brakes_to_zero_not_reverse_and_can_leave_road() -> None:
    sim = WorldSim("highway", 2)
    for _ in range(80):
        sim.step((-8.0, 0.0))
        assert sim.ego_state()[3] >= 0.0
    assert sim.ego_state()[3] == 0.0
    sim = WorldSim("highway", 2)
    for _ in range(60):
        sim.step((0.0, 0.3))  # hard left, NAVSIM sign: heading must increase
        if sim.off_road:
            break
    assert sim.off_road
    with pytest.raises(ValueError):
        sim.step((float("nan"), 0.0))


def test_intersection_does_not_leak_idm_class_attributes() -> None:
    before = (IDMVehicle.DISTANCE_WANTED, IDMVehicle.COMFORT_ACC_MAX, IDMVehicle.COMFORT_ACC_MIN)
    WorldSim("intersection", 1)
    assert before == (IDMVehicle.DISTANCE_WANTED, IDMVehicle.COMFORT_ACC_MAX, IDMVehicle.COMFORT_ACC_MIN)


def test_bad_arguments_raise_value_error() -> None:
    with pytest.raises(ValueError, match="unknown scenario"):
        WorldSim("moon", 0)
    with pytest.raises(ValueError, match="seed"):
        WorldSim("highway", -3)
    with pytest.raises(ValueError, match="density"):
        WorldSim("highway", 0, density=-1.0)
