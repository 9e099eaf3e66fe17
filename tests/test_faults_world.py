"""What the world's vehicle does while the planner is down (fault c): world.vehicle.PlanFollower on its own.

No plan at all: it brakes in its lane. A plan that gets old: it keeps following the plan shifted by its age and,
past the plan's 4 s end, brakes to a stop along it (the reference holds the last pose).
"""

from __future__ import annotations

import numpy as np
import pytest

from world.service import RealtimePacer
from world.vehicle import PlanFollower

DT = 0.1


def straight_plan(speed: float) -> np.ndarray:
    t = np.arange(1, 9) * 0.5
    return np.stack([speed * t, np.zeros(8), np.zeros(8)], axis=1)


def drive(follower: PlanFollower, ego: np.ndarray, t0: float, seconds: float) -> list[np.ndarray]:
    """Integrate a point-mass along x with the follower's acceleration command (enough for a straight plan)."""
    rows = []
    t = t0
    for _ in range(int(round(seconds / DT))):
        acc, steer = follower.command(ego, t)
        speed = max(0.0, ego[3] + acc * DT)
        ego = ego.copy()
        ego[0] += speed * DT * np.cos(ego[2])
        ego[1] += speed * DT * np.sin(ego[2])
        ego[3], ego[4], ego[6] = speed, acc, steer
        t += DT
        rows.append(ego)
    return rows


def test_no_plan_brakes_in_lane() -> None:
    f = PlanFollower()
    assert not f.has_plan and f.plan_age_s(3.0) == float("inf")
    ego = np.array([0.0, 0.0, 0.0, 10.0, 0.0, 0.0, 0.0])
    acc, steer = f.command(ego, 0.0)
    assert acc < -1.0 and abs(steer) < 0.05
    rows = drive(f, ego, 0.0, 8.0)
    assert rows[-1][3] < 0.5, "comes to a stop"
    assert abs(rows[-1][1]) < 0.1, "stays in its lane"


def test_fresh_plan_is_followed_at_speed() -> None:
    f = PlanFollower()
    f.set_plan(straight_plan(10.0), np.zeros(3), 0.0)
    ego = np.array([0.0, 0.0, 0.0, 10.0, 0.0, 0.0, 0.0])
    acc, _ = f.command(ego, 0.0)
    assert abs(acc) < 1.0


def test_old_plan_is_followed_then_the_vehicle_stops_along_it() -> None:
    """The planner died at t=0 after one plan: the vehicle keeps going along it, then brakes before its end."""
    f = PlanFollower()
    f.set_plan(straight_plan(10.0), np.zeros(3), 0.0)
    ego = np.array([0.0, 0.0, 0.0, 10.0, 0.0, 0.0, 0.0])
    rows = drive(f, ego, 0.0, 12.0)
    speeds = np.array([r[3] for r in rows])
    xs = np.array([r[0] for r in rows])
    assert speeds[5] > 7.0, "first it keeps following the plan"
    assert speeds[-1] < 0.5, "then it stops"
    assert np.all(np.diff(speeds[speeds.argmax():]) <= 1e-6), "decelerating, never speeding up again"
    assert xs[-1] < 40.0 + 3.0, "it stops at the plan's end (40 m) without running past it"
    assert max(abs(r[1]) for r in rows) < 0.1, "along the plan"
    assert f.plan_age_s(12.0) == 12.0


def test_plan_age_shifts_the_reference() -> None:
    """An aged plan is read from its age on: 3.5 s into a 4 s plan only its held end is left, so it brakes."""
    f = PlanFollower()
    f.set_plan(straight_plan(10.0), np.zeros(3), 0.0)
    on_time = np.array([0.0, 0.0, 0.0, 10.0, 0.0, 0.0, 0.0])
    late = np.array([35.0, 0.0, 0.0, 10.0, 0.0, 0.0, 0.0])
    acc_fresh, _ = f.command(on_time, 0.0)
    acc_late, _ = f.command(late, 3.5)
    assert acc_late < acc_fresh - 1.0


def test_realtime_world_resyncs_after_a_stall_instead_of_bursting() -> None:
    """A stalled realtime world (SIGSTOP) publishes the next frame at once, then one per period: no burst of
    overdue frames the planner could not plan (chaos run, frames 21-24 of one episode)."""
    now = [100.0]
    pacer = RealtimePacer(0.5, clock=lambda: now[0])
    waits = []
    for _ in range(3):  # on schedule: each frame waits out the rest of its period
        pacer.advance()
        now[0] += 0.1
        waits.append(pacer.wait_s())
        now[0] += waits[-1]
    assert waits == [pytest.approx(0.4)] * 3 and pacer.resyncs == 0
    pacer.advance()
    now[0] += 4.4  # stopped for 4.4 s inside this frame
    assert pacer.wait_s() == 0.0 and pacer.resyncs == 1 and pacer.dropped_periods == 7
    pacer.advance()
    now[0] += 0.1
    wait = pacer.wait_s()
    assert wait == pytest.approx(0.4)  # back to one frame per period, not 8 frames back to back
    now[0] += wait
    pacer.advance()
    now[0] += 1.2  # a frame that took 1.2 s: 0.7 s behind, more than one period, so resynced too
    assert pacer.wait_s() == 0.0 and pacer.resyncs == 2
