"""Roundabout entries/exits are junctions (expert not flagged as oncoming); HC history as NAVSIM builds it."""

from __future__ import annotations

import numpy as np
import pytest

from scoring.pdms import score_many
from scoring.scene import HISTORY_STEPS, interpolated_history, log_state, merges_and_diverges, scene_from_log
from scoring.tracker import AX, HEADING

T = 0.5 * np.arange(1, 9)


@pytest.fixture(scope="module")
def roundabout_log():  # noqa: ANN201
    from world.logs import rollout_episode
    from world.splits import seed_range

    for seed in seed_range("test")[:4]:
        log = rollout_episode("roundabout", seed, "test", duration_s=14.0)
        if log is not None:
            return log
    pytest.skip("every roundabout episode was dropped")


def test_ring_entries_and_exits_are_found(roundabout_log) -> None:  # noqa: ANN001
    smap = scene_from_log(roundabout_log, HISTORY_STEPS).map
    merges, diverges = merges_and_diverges(smap.lanes, smap.lane_paths)
    assert len(merges) >= 4 and len(diverges) >= 4  # four entries merge into, four exits leave the ring
    entry = next(i for i, ln in enumerate(smap.lanes) if ln.lane_id == roundabout_log.route_lanes[1])
    assert smap.successors[smap.lanes[entry].lane_id]  # the entry now leads onto the ring
    assert smap.junctions.area > 50.0


def test_expert_is_not_driving_against_traffic_in_the_roundabout(roundabout_log) -> None:  # noqa: ANN001
    log = roundabout_log
    ddc, reversed_ddc = [], []
    for step in range(HISTORY_STEPS, log.n_steps - 40, 5):
        scene = scene_from_log(log, step)
        back = np.stack([-4.0 * T, np.zeros(8), np.zeros(8)], axis=1)
        expert, rev = score_many(scene, [scene.expert_poses, back])
        ddc.append(expert.ddc)
        reversed_ddc.append(rev.ddc)
    assert np.mean(np.asarray(ddc) == 1.0) >= 0.9, ddc
    assert min(reversed_ddc) < 1.0  # reversing around the ring is still caught


def test_history_is_interpolated_from_2hz_states() -> None:
    rows = np.zeros((HISTORY_STEPS + 1, 11))
    rows[:, AX] = np.random.default_rng(0).normal(0.0, 1.0, HISTORY_STEPS + 1)  # noisy 10 Hz accel
    rows[:, HEADING] = np.linspace(3.0, 3.6, HISTORY_STEPS + 1)  # crosses +-pi
    rows[:, HEADING] = (rows[:, HEADING] + np.pi) % (2 * np.pi) - np.pi
    hist = interpolated_history(rows)
    assert hist.shape == (HISTORY_STEPS - 1, 11)
    assert np.allclose(hist[::5, AX], rows[:HISTORY_STEPS - 1:5, AX])  # knots at -1.5, -1.0, -0.5 s kept
    assert np.allclose(hist[1:5, AX], np.interp(np.arange(1, 5), [0, 5], rows[[0, 5], AX]))  # linear between
    unwrapped = np.unwrap(hist[:, HEADING])
    assert np.allclose(np.diff(unwrapped), 0.6 / HISTORY_STEPS, atol=1e-9)
    with pytest.raises(ValueError):
        interpolated_history(rows[:-1])


def test_scene_history_uses_the_interpolation() -> None:
    from tests.conftest import curved_log

    log = curved_log()
    scene = scene_from_log(log, 40)
    want = interpolated_history(np.stack([log_state(r) for r in log.ego[40 - HISTORY_STEPS : 41]]))
    assert np.array_equal(scene.history, want)
