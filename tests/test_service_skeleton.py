"""The one skeleton of the two network services: options and the model from an explicit argv (never sys.argv),
and the frame bookkeeping both share (stale frames, episode resets, drops)."""

from __future__ import annotations

import argparse
import sys

import pytest

from fast_planner import service as planner_service
from mimir.standins import synthetic_frame
from runtime.service_base import FrameService
from runtime.stats import NodeStats
from slow_guidance import service as guidance_service


class _Node:
    def __init__(self) -> None:
        self.stats = NodeStats("test")
        self.rejects: list[str] = []
        self.moved = True

    def loops_moved(self) -> bool:
        return self.moved

    def reject(self, reason: str, where: str, detail: str = "") -> None:
        self.rejects.append(reason)


@pytest.mark.parametrize("module", [guidance_service, planner_service], ids=lambda m: m.SERVICE.name)
def test_the_skeleton_parses_the_argv_it_is_given(module, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(sys, "argv", ["mimir", "service", "--not-an-option"])  # must not be read
    kind = module.SERVICE.kind
    parser = argparse.ArgumentParser()
    module.add_arguments(parser)
    args = parser.parse_args(["--model-factory", f"mimir.standins:make_{kind}", "--every-k", "3"])
    model = module.build_model(args)
    assert type(model).__name__.lower() == f"standin{kind}" and args.every_k == 3
    with pytest.raises(SystemExit) as exit_info:
        module.main(["--help"])
    assert exit_info.value.code == 0
    with pytest.raises(SystemExit):
        module.main(["--runtime"])  # an option without its value: argparse refuses the argv given


def test_frame_bookkeeping_rejects_stale_counts_drops_and_resets_on_a_new_episode() -> None:
    node = _Node()
    svc = FrameService(node)  # type: ignore[arg-type]
    assert svc.admit(synthetic_frame(0)) is False
    assert svc.admit(synthetic_frame(3)) is False and node.stats.frames_dropped == 2
    assert svc.admit(synthetic_frame(2)) is None and node.rejects == ["stale_frame"]
    assert svc.admit(synthetic_frame(1, episode=1)) is True  # another episode: not stale
    assert svc.admit(synthetic_frame(0, episode=1)) is True  # frame 0 again: the world restarted it
    assert node.stats.frames_in == 5 and node.stats.frames_dropped == 2
    assert svc.healthy()
    with svc.busy():
        assert svc.healthy()
    node.moved = False  # a subscription worker that made no progress since the last ping
    assert not svc.healthy()
