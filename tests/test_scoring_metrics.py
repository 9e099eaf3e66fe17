"""The scorer's checks: off-road -> DAC 0, ramming the lead -> NC 0, reversing on a one-way road -> DDC 0,
a zig-zag fails comfort, the expert's own future scores high; tracker sanity."""

from __future__ import annotations

import numpy as np
import pytest

from scoring.pdms import score_many, score_trajectory, simulate_plans
from scoring.reference import constant_velocity_plan, reference_plan, stop_plan
from scoring.scene import scene_from_log
from scoring.tracker import VX, reference_from_center_plan, reference_from_plan, simulate
from tests.conftest import curved_log, straight_log

T = 0.5 * np.arange(1, 9)


def _straight(speed: float, lateral: float = 0.0) -> np.ndarray:
    return np.stack([speed * T, np.full(8, lateral), np.zeros(8)], axis=1)


def test_tracker_follows_a_straight_line() -> None:
    s0 = np.zeros(11)
    s0[VX] = 15.0
    ref = reference_from_plan(np.zeros(3), _straight(15.0)[None])
    states = simulate(s0, ref)
    assert np.abs(states[0, :, :3] - ref[0]).max() < 1e-6
    assert np.allclose(states[0, :, VX], 15.0)


def test_tracker_follows_the_curve_closely() -> None:
    scene = scene_from_log(curved_log(), 30)
    states = simulate_plans(scene, scene.expert_poses[None])  # rear-axle states
    ref = reference_from_center_plan(scene.pose, scene.expert_poses[None], 0.5, scene.ego)  # rear-axle reference
    assert np.linalg.norm(states[0, :, :2] - ref[0, :, :2], axis=1).max() < 1.0


def test_expert_future_scores_high() -> None:
    for log, step in ((straight_log(), 20), (curved_log(), 30)):
        scene = scene_from_log(log, step)
        res = score_trajectory(scene, scene.expert_poses)
        assert res.nc == 1 and res.dac == 1 and res.ddc == 1 and res.ttc == 1
        assert res.pdms > 0.9 and res.epdms > 0.9


def test_off_road_plan_gets_dac_zero() -> None:
    scene = scene_from_log(straight_log(lead_gap=None), 20)
    # veer left off the leftmost lane (road edge 2 m left of the ego lane centre)
    plan = np.stack([20.0 * T, 1.5 * T**2, np.arctan(3.0 * T / 20.0)], axis=1)
    res = score_trajectory(scene, plan)
    assert res.dac == 0 and res.pdms == 0 and res.epdms == 0
    assert score_trajectory(scene, _straight(20.0)).dac == 1


def test_ramming_the_lead_vehicle_gets_nc_zero() -> None:
    scene = scene_from_log(straight_log(lead_gap=25.0, lead_speed=5.0), 20)
    res = score_trajectory(scene, _straight(20.0))
    assert res.nc == 0 and res.pdms == 0
    # braking behind it is fine
    assert score_trajectory(scene, _straight(5.0) * [0.8, 1, 1]).nc == 1


def test_rear_end_by_a_faster_follower_is_not_at_fault() -> None:
    log = straight_log(lead_gap=-12.0, lead_speed=30.0)  # an agent from behind drives into the ego
    scene = scene_from_log(log, 20)
    assert score_trajectory(scene, _straight(20.0)).nc == 1


def test_reversed_plan_on_one_way_road_gets_ddc_zero() -> None:
    scene = scene_from_log(straight_log(lead_gap=None), 20)
    reversed_plan = _straight(-20.0)
    res = score_trajectory(scene, reversed_plan)
    assert res.ddc == 0 and res.epdms == 0
    assert score_trajectory(scene, _straight(20.0)).ddc == 1


def test_zig_zag_fails_comfort() -> None:
    # middle lane, so the +-1.5 m swerves stay on the road and only comfort can fail
    scene = scene_from_log(straight_log(speed=12.0, lead_gap=None, lane=1), 20)
    sign = np.where(np.arange(8) % 2 == 0, 1.0, -1.0)
    zig = np.stack([12.0 * T, 1.5 * sign, 0.5 * sign], axis=1)
    res = score_trajectory(scene, zig)
    assert res.c == 0 and res.hc == 0 and res.dac == 1
    smooth = score_trajectory(scene, _straight(12.0))
    assert smooth.c == 1 and smooth.hc == 1


def test_extended_comfort_compares_with_the_previous_plan() -> None:
    scene = scene_from_log(straight_log(lead_gap=None), 20)
    same = score_trajectory(scene, _straight(20.0), previous_poses=_straight(20.0))
    assert same.ec == 1
    jerky_prev = _straight(20.0)
    jerky_prev[:, 1] = 1.5 * np.sin(np.arange(8) * 2.0)
    assert score_trajectory(scene, _straight(20.0), previous_poses=jerky_prev).ec == 0
    assert np.isnan(score_trajectory(scene, _straight(20.0)).ec)


def test_lane_keeping_fails_when_driving_between_lanes() -> None:
    scene = scene_from_log(straight_log(lead_gap=None), 20)
    assert score_trajectory(scene, _straight(20.0, lateral=-2.0)).lk == 0
    assert score_trajectory(scene, _straight(20.0)).lk == 1


def test_baselines_rank_below_reference() -> None:
    scene = scene_from_log(straight_log(lead_gap=40.0, lead_speed=20.0), 20)
    ref = score_trajectory(scene, reference_plan(scene))
    stop = score_trajectory(scene, stop_plan(scene))
    assert ref.pdms > 0.9 and stop.pdms < ref.pdms and stop.ep < 0.5
    assert score_trajectory(scene, constant_velocity_plan(scene)).pdms > 0.9


def test_batched_scores_match_single() -> None:
    scene = scene_from_log(straight_log(lead_gap=25.0, lead_speed=5.0), 20)
    plans = [_straight(20.0), _straight(5.0), _straight(-20.0)]
    batch = score_many(scene, plans)
    for plan, res in zip(plans, batch, strict=True):
        assert res.as_dict() == pytest.approx(score_trajectory(scene, plan).as_dict(), nan_ok=True)


@pytest.mark.parametrize("bad", [np.zeros((8, 2)), np.full((8, 3), np.nan), np.zeros((0, 3))])
def test_bad_plans_are_rejected_with_a_reason(bad: np.ndarray) -> None:
    scene = scene_from_log(straight_log(lead_gap=None), 20)
    with pytest.raises(ValueError):
        score_trajectory(scene, bad)


def test_bad_step_is_rejected() -> None:
    with pytest.raises(ValueError, match="outside"):
        scene_from_log(straight_log(), 10_000)
