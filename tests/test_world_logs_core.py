"""Episode logs: shapes, save/load round trip, dropped episodes counted, comfort stats."""

from __future__ import annotations

import numpy as np
import pytest

from schemas.world_types import AGENT_FIELDS, EGO_FIELDS
from world import logs
from world.logs import expert_comfort_stats, load_log, rollout_episode, save_log


def test_rollout_shapes_and_roundtrip(tmp_path) -> None:
    log = rollout_episode("highway", 5, "train", duration_s=3.0)
    assert log is not None and logs.last_drop_reason is None
    assert log.ego.shape == (31, len(EGO_FIELDS)) and log.commands.shape == (31,)
    assert log.agents.shape == (31, len(log.agent_ids), len(AGENT_FIELDS))
    assert len(set(log.agent_ids.tolist())) == len(log.agent_ids)
    assert np.all(log.ego[:, 3] >= 0)
    assert log.geometry.in_drivable(log.ego[:, :2]).all()
    path = save_log(log, tmp_path / "ep")
    back = load_log(path)
    assert np.array_equal(back.ego, log.ego) and np.array_equal(back.commands, log.commands)
    assert np.array_equal(back.agents, log.agents, equal_nan=True)
    assert back.route_lanes == log.route_lanes and back.meta == log.meta
    assert back.geometry.drivable.equals(log.geometry.drivable)
    stats = expert_comfort_stats([log, back])
    assert stats["episodes"] == 2 and stats["p99_abs_lat_acc"] >= 0 and stats["min_speed"] >= 0


def test_dropped_episode_is_counted_with_reason(monkeypatch: pytest.MonkeyPatch) -> None:
    # the expert should not crash any more, so force a crash (and an off-road) after a few ticks
    class CrashingSim(logs.WorldSim):
        @property
        def crashed(self) -> bool:
            return self.steps >= 5 and self.seed % 2 == 0

        def step(self, control: tuple[float, float] | None = None) -> None:
            super().step(control)
            if self.steps >= 7:
                self.off_road = True

    monkeypatch.setattr(logs, "WorldSim", CrashingSim)
    before = dict(logs.DROP_COUNTS)
    results = [rollout_episode("highway", s, "train", duration_s=2.0) for s in range(2)]
    assert results == [None, None]
    assert logs.DROP_COUNTS["crashed"] == before.get("crashed", 0) + 1
    assert logs.DROP_COUNTS["off_road"] == before.get("off_road", 0) + 1
    assert logs.last_drop_reason == "off_road"
    assert set(logs.DROP_COUNTS) <= {"crashed", "off_road"}


def test_bad_inputs(tmp_path) -> None:
    with pytest.raises(ValueError, match="split"):
        rollout_episode("highway", 0, "training")
    with pytest.raises(ValueError, match="duration"):
        rollout_episode("highway", 0, "train", duration_s=0.0)
    with pytest.raises(FileNotFoundError):
        load_log(tmp_path / "missing")
    with pytest.raises(ValueError):
        expert_comfort_stats([])
