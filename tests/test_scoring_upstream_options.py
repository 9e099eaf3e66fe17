"""Upstream-exact scoring options (scoring.scene.ScoringMode, docs/world.md): NAVSIM's Pacifica box, TTC's
intersection test at the rear axle, NAVSIM's DDC rule; `--json` states which mode scored."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import shapely

from mimir.cli import main
from scoring import metrics
from scoring.pdms import score_trajectory
from scoring.scene import UPSTREAM_SCORING, WORLD_SCORING, ScoringMode, scene_from_log, scoring_mode
from scoring.tracker import HEADING, STATE_DIM, VX, X, Y
from tests.conftest import straight_log
from world.logs import rollout_episode


def test_modes_parse_and_name_themselves() -> None:
    assert scoring_mode(None) is WORLD_SCORING and scoring_mode("world").name == "world"
    up = scoring_mode("upstream")
    assert up == UPSTREAM_SCORING and (up.pacifica_box, up.ttc_junction_at_rear_axle, up.ddc_lane_direction,
                                       up.reactive_traffic) == (True, True, False, True)
    one = scoring_mode("pacifica")
    assert one == ScoringMode(pacifica_box=True) and one.name == "pacifica" and scoring_mode(one.name) == one
    assert scoring_mode("ddc-navsim,ttc-rear-axle,pacifica,reactive") == UPSTREAM_SCORING
    with pytest.raises(ValueError, match="unknown scoring option 'moon'"):
        scoring_mode("pacifica,moon")


def test_pacifica_box_is_navsims_with_the_same_axles() -> None:
    log = straight_log(lead_gap=None)
    world, up = scene_from_log(log, 20), scene_from_log(log, 20, "pacifica")
    assert (world.ego.length_m, world.ego.width_m) == (float(log.ego_length_m), float(log.ego_width_m))
    assert (up.ego.length_m, up.ego.width_m) == (5.176, 2.297)
    assert up.ego.rear_axle_to_center_m == world.ego.rear_axle_to_center_m == 1.461
    assert up.ego.wheel_base_m == world.ego.wheel_base_m


def test_ddc_navsim_rule_drops_the_lane_direction_test() -> None:
    """Reversing along a one-way road keeps the centre inside on-route lanes: the world's extra test calls it
    driving against traffic (DDC 0), NAVSIM's rule does not (DDC 1)."""
    t = 0.5 * np.arange(1, 9)
    backwards = np.stack([-20.0 * t, np.zeros(8), np.zeros(8)], axis=1)
    log = straight_log(lead_gap=None)
    assert score_trajectory(scene_from_log(log, 20), backwards).ddc == 0.0
    assert score_trajectory(scene_from_log(log, 20, "ddc-navsim"), backwards).ddc == 1.0


def test_ttc_intersection_test_moves_to_the_rear_axle() -> None:
    log = rollout_episode("intersection", 200003, "test", duration_s=12.0)
    assert log is not None
    rows = log.ego  # box-centre x, y, heading, speed ... per 10 Hz step
    states = np.zeros((1, len(rows), STATE_DIM))
    h = rows[:, 2]
    states[0, :, X] = rows[:, 0] - 1.461 * np.cos(h)  # rear axle
    states[0, :, Y] = rows[:, 1] - 1.461 * np.sin(h)
    states[0, :, HEADING], states[0, :, VX] = h, rows[:, 3]
    world, up = scene_from_log(log, 20), scene_from_log(log, 20, "ttc-rear-axle")
    a_world, a_up = metrics.ego_areas(world, states), metrics.ego_areas(up, states)
    np.testing.assert_array_equal(a_world.ttc_in_junction, a_world.center_in_junction)
    rear = shapely.contains_xy(up.map.junctions, states[0, :, X], states[0, :, Y])
    np.testing.assert_array_equal(a_up.ttc_in_junction[0], rear)
    np.testing.assert_array_equal(a_up.center_in_junction, a_world.center_in_junction)  # DDC, LK unchanged
    assert (a_up.ttc_in_junction != a_world.ttc_in_junction).any()  # entering / leaving: 1.461 m apart


def test_eval_and_calibrate_json_state_the_scoring_mode(tmp_path: Path) -> None:
    out = tmp_path / "eval.json"
    assert main(["eval", "--planner", "cv", "--protocol", "open", "--episodes", "1", "--scenarios", "highway",
                 "--duration", "8", "--max-samples-per-episode", "2", "--workers", "1", "--scoring", "upstream",
                 "--json", str(out), "--no-progress"]) == 0
    rep = json.loads(out.read_text())
    assert rep["scoring"] == UPSTREAM_SCORING.as_dict() and rep["scoring"]["name"] == "upstream"
    assert rep["scoring"]["reactive_traffic"] is True
    cal = tmp_path / "cal.json"
    assert main(["world", "calibrate", "--scenarios", "highway", "--episodes", "1", "--duration", "8",
                 "--workers", "1", "--scoring", "pacifica", "--json", str(cal)]) == 0
    assert json.loads(cal.read_text())["scoring"]["name"] == "pacifica"
