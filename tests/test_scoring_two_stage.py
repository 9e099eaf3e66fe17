"""Two-stage protocol: weights follow the planned end point, a good planner beats a stopping one."""

from __future__ import annotations

import numpy as np
import pytest

from scoring.reference import constant_velocity_plan, stop_plan
from scoring.two_stage import gaussian_weights, two_stage_score
from tests.conftest import straight_log


def test_gaussian_weights_pick_the_nearest_start_and_fall_back_to_uniform() -> None:
    starts = np.array([[0.0, 0.0], [0.3, 0.0], [5.0, 0.0]])
    w = gaussian_weights(np.array([0.0, 0.0]), starts)
    assert w.sum() == pytest.approx(1.0) and w[0] > w[1] > w[2]
    far = gaussian_weights(np.array([100.0, 0.0]), starts)
    assert np.allclose(far, 1 / 3)


def test_two_stage_ranks_cv_above_stop_on_a_free_road() -> None:
    log = straight_log(lead_gap=None)
    cv = two_stage_score(log, 20, constant_velocity_plan, lateral_offsets=(0.0, 1.0), speed_factors=(1.0,))
    stop = two_stage_score(log, 20, stop_plan, lateral_offsets=(0.0, 1.0), speed_factors=(1.0,))
    assert cv.epdms > 0.8 and stop.epdms < cv.epdms
    assert len(cv.stage2_now) == 2 and cv.weights_now[0] > 0.99  # CV's plan ends exactly on the 0 m start
    assert 0.0 <= cv.epdms <= cv.epdms_stage1 + 1e-9


def test_two_stage_rejects_steps_without_enough_log() -> None:
    with pytest.raises(ValueError, match="8 s"):
        two_stage_score(straight_log(lead_gap=None), 100, constant_velocity_plan)
