"""Process replay of the committed recording: the regression test of the models and the goal cache.

tests/data/replay_session.mcap was recorded by `mimir demo` (lockstep) on the shipped checkpoint; replaying
it through the planner (with the recorded guidance, through the cache) and through the guidance must
reproduce every recorded output. After retraining the checkpoint, refresh it with `make refresh-replay`.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from fast_planner.model import load_planner
from mimir.replay import replay_guidance, replay_planner
from modelio.checkpoint import shipped_checkpoint
from runtime.recording_read import summary

RECORDING = Path(__file__).parent / "data" / "replay_session.mcap"


pytestmark = pytest.mark.usefixtures("one_thread")


def test_recording_is_small_and_complete() -> None:
    info = summary(RECORDING)
    assert RECORDING.stat().st_size <= 2 * 1024 * 1024
    for topic in ("sensors/frame", "guidance", "plan"):
        assert info["topics"][f"mimir/default/{topic}"]["count"] > 0


def test_planner_replay_has_zero_mismatches() -> None:
    report = replay_planner(RECORDING, load_planner(shipped_checkpoint("planner"), preset="tiny"))
    assert report.compared == summary(RECORDING)["topics"]["mimir/default/plan"]["count"]
    assert report.mismatches == []


def test_guidance_replay_has_zero_mismatches() -> None:
    from slow_guidance.model import load_guidance

    report = replay_guidance(RECORDING, load_guidance(shipped_checkpoint("guidance"), preset="tiny"))
    assert report.compared == summary(RECORDING)["topics"]["mimir/default/guidance"]["count"]
    assert report.mismatches == []


def test_replay_detects_a_different_model(tmp_path: Path) -> None:
    net = load_planner(shipped_checkpoint("planner"), preset="tiny")
    with torch.no_grad():
        for p in net.parameters():
            p.add_(0.05 * torch.randn_like(p))
    report = replay_planner(RECORDING, net)
    assert report.mismatches, "a perturbed planner must not replay cleanly"


def test_causal_order_puts_each_input_before_its_output() -> None:
    """The recorder's arrival order is not causal (a plan can arrive before its frame); the replay's order is."""
    from mimir.replay import causal_order
    from runtime.recording_read import iter_messages
    from schemas.codec import decode
    from schemas.messages import Plan, SensorFrame

    def first_plan_before_frame(messages) -> bool:
        seen: set[int] = set()
        for topic, payload in messages:
            if topic.endswith("sensors/frame"):
                seen.add(decode(payload, SensorFrame).frame_id)
            elif topic.endswith("/plan") and decode(payload, Plan).frame_id not in seen:
                return True
        return False

    arrival = [(t, p) for t, _log, _pub, p in iter_messages(RECORDING)]
    ordered = list(causal_order(RECORDING))
    assert sorted(ordered) == sorted(arrival)  # nothing lost or added
    assert not first_plan_before_frame(ordered)


def test_a_different_candidate_count_is_a_mismatch_not_a_crash() -> None:
    """The recording's plans carry the goal's and the goal-free candidates; a planner without the free set
    replays with half as many, which is reported per frame with both shapes."""
    net = load_planner(shipped_checkpoint("planner"), preset="tiny")
    net.cfg.goal_free_modes = False
    report = replay_planner(RECORDING, net)
    shapes = [m for m in report.mismatches if "recorded_shape" in m]
    assert shapes and shapes[0]["recorded_shape"][0] == 2 * shapes[0]["replayed_shape"][0]
