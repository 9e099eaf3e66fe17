"""The world's vehicle controller (world.vehicle.CONTROLLERS): `lqr` is the scorer's tracker, `lqr-tight` weighs
the lateral error 5x. Where the scorer's tracker lets the expert clip a roundabout exit, the tight one does not."""

from __future__ import annotations

import numpy as np
import pytest

from scoring.tracker import EgoParams, simulate
from world.vehicle import CONTROLLERS, PlanFollower, check_controller


def expert_episode(controller: str) -> dict:
    """The closed-loop expert row's episode on roundabout seed 200511, where the scorer's tracker lets a box
    corner cross the exit's edge by 0.36 m (docs/results.md, issue 22)."""
    from training.evaluate import closed_job

    job = {"planner": "expert", "checkpoint_dir": None, "device": "cpu", "preset": "tiny", "split": "test",
           "duration_s": 15.0, "density": 1.0, "every_k": 2, "extension": "dac", "use_b_next": True, "index": 0,
           "scenario": "roundabout", "seed": 200511, "controller": controller}
    return closed_job(job)["episode"]


def test_tight_controller_keeps_the_expert_on_the_roundabout() -> None:
    loose, tight = expert_episode("lqr"), expert_episode("lqr-tight")
    assert loose["off_road"] and loose["max_off_road_m"] > 0.3
    assert not tight["off_road"] and tight["max_off_road_m"] < loose["max_off_road_m"] - 0.1
    assert tight["route_completion"] > 0.99


def test_default_is_the_scorers_tracker() -> None:
    assert CONTROLLERS["lqr"] is None and PlanFollower().controller == "lqr"
    state = np.zeros(11)
    state[3] = 5.0
    ref = np.zeros((1, 41, 3))
    ref[0, :, 0] = np.linspace(0, 20, 41)
    ref[0, :, 1] = 1.0
    same = simulate(state, ref, EgoParams(), lateral_weights=(1.0, 10.0))
    assert np.array_equal(simulate(state, ref, EgoParams()), same)  # None = NAVSIM's Q_LATERAL
    assert not np.array_equal(simulate(state, ref, EgoParams(), lateral_weights=(5.0, 10.0)), same)


def test_unknown_controller_is_one_line() -> None:
    with pytest.raises(ValueError, match="unknown controller 'pid'; choose one of lqr, lqr-tight"):
        check_controller("pid")
    with pytest.raises(ValueError, match="unknown controller"):
        PlanFollower("pid")
