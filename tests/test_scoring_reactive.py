"""The `reactive` scoring option (scoring/reactive.py, docs/world.md): NAVSIM v2's IDM traffic against each plan,
on hand-made scenes where the right answer is known."""

from __future__ import annotations

import numpy as np

from schemas.world_types import AGENT_FIELDS, EGO_FIELDS, EpisodeLog
from scoring.overlap import boxes_overlap
from scoring.pdms import score_many, score_trajectory, simulate_plans
from scoring.reactive import IDM_DECEL_MAX, IDM_MIN_GAP_M, reactive_agents, reactive_setup
from scoring.reference import constant_velocity_plan
from scoring.scene import WORLD_SCORING, ScoringMode, ScoringScene, agent_corners, scene_from_log, scoring_mode
from scoring.tracker import box_corners
from scoring.two_stage import two_stage_score
from tests.conftest import LANE_W, curved_log, straight_log, straight_road

STEP = 20  # scored log step: t = 2 s


def two_car_log(ego_v: float, agent_v: float, agent_x0: float, agent_lane: int, n_steps: int = 120) -> EpisodeLog:
    """Ego in lane 0 at `ego_v`; one vehicle in `agent_lane` at `agent_v`, at x = `agent_x0` when t = 2 s.
    Every lane's speed limit is the vehicle's speed, so IDM's free-road target keeps it near its logged speed."""
    t = np.arange(n_steps) * 0.1
    ego = np.zeros((n_steps, len(EGO_FIELDS)))
    ego[:, 0], ego[:, 3] = ego_v * t, ego_v
    agents = np.full((n_steps, 1, len(AGENT_FIELDS)), np.nan)
    agents[:, 0, 0] = agent_x0 + agent_v * (t - 2.0)
    agents[:, 0, 1] = -LANE_W * agent_lane
    agents[:, 0, 2:] = [0.0, agent_v, 5.0, 2.0]
    geometry = straight_road()
    for lane in geometry.lanes:
        lane.speed_limit_mps = float(agent_v)
    route = ["a:b:0", "b:c:0", "a:b:1", "b:c:1"]
    return EpisodeLog(scenario="synthetic-two-cars", seed=0, split="test", geometry=geometry, route_lanes=route,
                      route_centerline=geometry.lanes[0].centerline, ego=ego, commands=np.ones(n_steps, np.int8),
                      agents=agents, agent_ids=np.arange(1))


def test_option_parses_and_upstream_includes_it() -> None:
    mode = scoring_mode("reactive")
    assert mode == ScoringMode(reactive_traffic=True) and mode.name == "reactive"
    assert mode.as_dict()["reactive_traffic"] is True and WORLD_SCORING.as_dict()["reactive_traffic"] is False
    assert scoring_mode("upstream").reactive_traffic and scoring_mode(mode.name) == mode
    assert scoring_mode("pacifica,reactive").name == "pacifica,reactive"


def test_follower_brakes_behind_a_stopping_ego() -> None:
    """Ego at 10 m/s stops within the horizon; a follower 30 m behind at 10 m/s. Log replay drives it through the
    ego; IDM brakes it (never harder than b), keeps at least its minimum gap and never touches the ego."""
    log = two_car_log(ego_v=10.0, agent_v=10.0, agent_x0=-10.0, agent_lane=0)
    scene = scene_from_log(log, STEP, "reactive")
    stop = np.stack([np.minimum(10.0 * 0.5 * np.arange(1, 9), 8.0), np.zeros(8), np.zeros(8)], axis=1)
    states = simulate_plans(scene, stop[None])
    agents = reactive_agents(scene, states)[0]
    ego_c = box_corners(states[0], scene.ego)  # (41, 4, 2)
    replay_hit = boxes_overlap(ego_c, agent_corners(scene.agents[:41, 0]))
    idm_hit = boxes_overlap(ego_c, agent_corners(agents[:41, 0]))
    assert replay_hit.any() and not idm_hit.any()
    v = agents[:41, 0, 3]
    assert v[-1] < 5.0 and np.all(np.diff(v) >= -IDM_DECEL_MAX * 0.1 - 1e-9)
    gap = (states[0, :, 0] + 1.461 - 2.5) - (agents[:41, 0, 0] + 2.5)  # ego rear - agent front along x
    assert gap.min() >= IDM_MIN_GAP_M - 0.3  # Euler at 0.1 s may dip slightly under s0
    np.testing.assert_array_equal(agents[0], scene.agents[0])  # frame 0 is the log's


def test_cut_in_collision_becomes_a_yield() -> None:
    """The ego (5 m/s) swerves 3 m towards the lane of a 13 m/s vehicle 35 m behind: replayed, the vehicle runs
    into the ego while it straddles both lanes (at fault: NC 0, TTC 0); reacting, it brakes and the plan passes."""
    log = two_car_log(ego_v=5.0, agent_v=13.0, agent_x0=10.0 - 35.0, agent_lane=1)
    t = 0.5 * np.arange(1, 9)
    cut_in = np.stack([5.0 * t, -3.0 * np.clip(t / 0.5, 0, 1), np.zeros(8)], axis=1)
    world = score_trajectory(scene_from_log(log, STEP), cut_in)
    reactive_scene = scene_from_log(log, STEP, "reactive")
    reactive = score_trajectory(reactive_scene, cut_in)
    assert (world.nc, world.ttc_v2) == (0.0, 0.0)
    assert (reactive.nc, reactive.ttc_v2) == (1.0, 1.0) and reactive.epdms > world.epdms
    agents = reactive_agents(reactive_scene, simulate_plans(reactive_scene, cut_in[None]))[0]
    assert agents[:41, 0, 3].min() < 11.0  # it did brake


def test_far_ego_leaves_vehicles_on_their_logged_path() -> None:
    """With the ego two lanes away, nothing is in the vehicle's corridor: it stays on its logged path and near its
    logged speed (the lane limit is its speed), and every plan sees the same traffic."""
    log = two_car_log(ego_v=20.0, agent_v=20.0, agent_x0=60.0, agent_lane=2)
    scene = scene_from_log(log, STEP, "reactive")
    t = 0.5 * np.arange(1, 9)
    plans = np.stack([np.stack([v * t, np.zeros(8), np.zeros(8)], axis=1) for v in (10.0, 20.0)])
    agents = reactive_agents(scene, simulate_plans(scene, plans))
    np.testing.assert_array_equal(agents[0], agents[1])
    np.testing.assert_allclose(agents[0, :, 0, 1], -2 * LANE_W)  # on the logged line
    np.testing.assert_allclose(agents[0, :, 0, 2], 0.0)
    assert np.abs(agents[0, :41, 0, 3] - 20.0).max() < 0.5
    assert np.all(np.diff(agents[0, :, 0, 0]) > 0)
    setup = reactive_setup(scene)
    assert setup.cols.tolist() == [0] and setup.static_cols.size == 0 and setup.v_target.tolist() == [20.0]


def test_reactive_without_agents_scores_as_world() -> None:
    """Nothing to react: the option changes no score (plan, reference and human filter share the same empty
    traffic), and the default mode stays the world's."""
    log = curved_log()
    t = 0.5 * np.arange(1, 9)
    plans = [np.stack([v * t, np.zeros(8), np.zeros(8)], axis=1) for v in (8.0, 12.0)]
    world = score_many(scene_from_log(log, STEP), plans)
    reactive = score_many(scene_from_log(log, STEP, "reactive"), plans)
    np.testing.assert_equal([r.as_dict() for r in world], [r.as_dict() for r in reactive])  # NaN EC == NaN EC
    assert scene_from_log(log, STEP).mode == WORLD_SCORING and not WORLD_SCORING.reactive_traffic


def test_two_stage_scores_both_stages_with_reactive_traffic() -> None:
    """The mode reaches every frame of the two-stage protocol (real and synthetic), as NAVSIM's run_pdm_score."""
    log = straight_log(lead_gap=30.0, lead_speed=15.0)
    seen: list[tuple[bool, bool]] = []

    def cv(scene: ScoringScene) -> np.ndarray:
        seen.append((scene.synthetic, scene.mode.reactive_traffic))
        return constant_velocity_plan(scene)

    react = two_stage_score(log, 20, cv, lateral_offsets=(0.0,), speed_factors=(1.0,), mode="reactive")
    assert {s for s, _ in seen} == {False, True} and all(r for _, r in seen)
    world = two_stage_score(log, 20, constant_velocity_plan, lateral_offsets=(0.0,), speed_factors=(1.0,))
    assert 0.0 <= react.epdms <= 1.0 and 0.0 <= world.epdms <= 1.0
