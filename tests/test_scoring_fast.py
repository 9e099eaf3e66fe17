"""The fast paths of the scorer give the same numbers as the straightforward ones, and are fast.

`GOLDEN` holds PDMS, EPDMS and raw progress of fixed synthetic scenes, computed with the scorer before its
vectorised rewrite (shapely projections, per-pair SAT, numpy-only tracker): any change beyond float noise
in the polyline projection, the collision prefilter, the tracker or the caching shows up here.
The entries were recomputed at two deliberate changes of the model: the rear-axle reference with the
highway-env wheel base (5 m; before: box-centre reference, 3.089 m), and the world ego's move to NAVSIM's
axles (wheel base 3.089 m, rear axle 1.461 m behind the centre).
"""

from __future__ import annotations

import time

import numpy as np
import pytest
import shapely

from scoring.overlap import boxes_overlap
from scoring.pdms import score_trajectory
from scoring.polyline import Polyline
from scoring.reference import constant_velocity_plan, reference_plan, stop_plan
from scoring.scene import agent_corners, scene_from_log
from scoring.tracker import VX, reference_from_plan, simulate
from tests.conftest import curved_log, curved_road, straight_log, straight_road

T = 0.5 * np.arange(1, 9)
GOLDEN = {
    "straight_lead/ref": (1, 0.875, 58.630016),
    "straight_lead/cv": (0, 1, 80.000000),
    "straight_lead/stop": (0.572453426, 0.55434007, 21.882156),
    "straight_lead/expert": (0, 1, 80.000000),
    "straight_lead/swerve": (0, 0, 65.211619),
    "straight_lead/reverse": (0.481188642, 0.242945741, 9.062901),
    "straight_free/ref": (0.999714997, 0.874786248, 88.111578),
    "straight_free/cv": (0.961382779, 0.971037084, 80.000000),
    "straight_free/stop": (0.52007338, 0.515055035, 21.882156),
    "straight_free/expert": (0.961382779, 0.971037084, 80.000000),
    "straight_free/swerve": (0, 0, 65.211619),
    "straight_free/reverse": (0.459494475, 0.234810428, 9.062901),
    "curve/ref": (0.999416134, 0.8745621, 56.644548),
    "curve/cv": (0, 0, 46.169697),
    "curve/stop": (0.513133071, 0.509849803, 13.132713),
    "curve/expert": (0.936195979, 0.952146984, 48.037902),
    "curve/swerve": (0, 0, 54.891604),
    "curve/reverse": (0.420706904, 0.220265089, 0.550028),
    "curve_late/ref": (0.999471494, 0.999603621, 56.432222),
    "curve_late/cv": (0, 0, 43.431239),
    "curve_late/stop": (0, 0, 13.032382),
    "curve_late/expert": (0.937453167, 0.828089875, 48.021957),
    "curve_late/swerve": (0, 0, 51.455214),
    "curve_late/reverse": (0.420722768, 0.220271038, 0.550045),
}


def _plans(scene) -> dict[str, np.ndarray]:  # noqa: ANN001
    return {"ref": reference_plan(scene), "cv": constant_velocity_plan(scene), "stop": stop_plan(scene),
            "expert": scene.expert_poses, "swerve": np.stack([15 * T, 0.2 * T**2, 0.05 * T], 1),
            "reverse": np.stack([-5 * T, 0 * T, 0 * T], 1)}


CASES = {"straight_lead": (lambda: straight_log(lead_gap=25.0, lead_speed=12.0, lane=1), 25),
         "straight_free": (lambda: straight_log(lead_gap=None), 40), "curve": (curved_log, 30),
         "curve_late": (curved_log, 80)}


@pytest.mark.parametrize("case", sorted(CASES))
def test_scores_match_the_pre_vectorisation_scorer(case: str) -> None:
    make, step = CASES[case]
    log = make()
    scene, prev = scene_from_log(log, step), scene_from_log(log, step - 5)
    prev_plans = _plans(prev)
    for name, plan in _plans(scene).items():
        res = score_trajectory(scene, plan, previous_poses=prev_plans[name])
        want = GOLDEN[f"{case}/{name}"]
        assert (res.pdms, res.epdms, res.progress_m) == pytest.approx(want, abs=1e-6), name


def test_polyline_matches_shapely_projection_and_distance() -> None:
    rng = np.random.default_rng(0)
    lines = [curved_road().lanes[0].centerline, straight_road(length=3000.0).lanes[0].centerline]
    th = np.linspace(0, 4 * np.pi, 3000)
    lines.append(np.stack([30 * th * np.cos(th), 30 * th * np.sin(th)], 1))  # a spiral: near-ties everywhere
    for xy in lines:
        poly, line = Polyline(xy), shapely.LineString(xy)
        pts = xy[rng.integers(0, len(xy), 500)] + rng.normal(0, 6, (500, 2))
        pts = np.concatenate([pts, rng.normal(0, 400, (20, 2))])  # and some far away
        geos = shapely.points(pts)
        assert np.allclose(poly.project(pts), shapely.line_locate_point(line, geos), atol=1e-9)
        assert np.allclose(poly.distance(pts), shapely.distance(line, geos), atol=1e-9)


def test_circle_prefiltered_overlap_matches_plain_separating_axes() -> None:
    rng = np.random.default_rng(1)
    rows = np.zeros((2, 60, 6))
    rows[..., :2] = rng.uniform(-15, 15, (2, 60, 2))
    rows[..., 2] = rng.uniform(-3, 3, (2, 60))
    rows[..., 4:] = rng.uniform(1, 6, (2, 60, 2))
    rows[1, :5] = np.nan
    a, b = agent_corners(rows[0])[:, None], agent_corners(rows[1])[None]
    aa, bb = np.broadcast_to(a, (60, 60, 4, 2)), np.broadcast_to(b, (60, 60, 4, 2))
    axes = np.concatenate([aa[..., 1:3, :] - aa[..., 0:2, :], bb[..., 1:3, :] - bb[..., 0:2, :]], axis=-2)
    pa, pb = np.einsum("...kd,...cd->...kc", axes, aa), np.einsum("...kd,...cd->...kc", axes, bb)
    plain = ~((pa.max(-1) < pb.min(-1)) | (pb.max(-1) < pa.min(-1))).any(-1) & np.isfinite(bb).all(axis=(-1, -2))
    assert plain.sum() > 20
    assert np.array_equal(boxes_overlap(a, b), plain)
    square = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])
    assert boxes_overlap(square, square + [2.0, 0.0])  # touching counts


def test_scalar_and_batched_tracking_agree() -> None:
    rng = np.random.default_rng(2)
    plans = np.stack([np.stack([s * T, rng.normal(0, 0.5, 8), rng.normal(0, 0.1, 8)], 1)
                      for s in rng.uniform(-2, 25, 20)])
    plans[0] = 0.0
    s0 = np.zeros(11)
    s0[:3], s0[VX] = (5.0, -2.0, 0.4), 9.0
    ref = reference_from_plan(s0[:3], plans)
    batched = simulate(s0, ref)  # 20 > SCALAR_MAX_BATCH: numpy loop
    rows = np.concatenate([simulate(s0, ref[i : i + 1]) for i in range(len(ref))])  # Python floats
    assert np.abs(batched - rows).max() < 1e-9


def test_scene_cost_stays_small_on_a_long_road() -> None:
    """A 12 km road (~10^4 centreline vertices per lane): the shapely projections took ~0.8 s per scene."""
    log = straight_log(lead_gap=30.0)
    log.geometry = straight_road(length=12000.0)
    scene_from_log(log, 20)  # the map, once per episode
    t0 = time.process_time()
    for step in (25, 30, 35):
        scene = scene_from_log(log, step)
        assert score_trajectory(scene, scene.expert_poses).pdms > 0.9
    assert (time.process_time() - t0) / 3 < 0.25
