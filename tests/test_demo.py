"""The main job end to end: `mimir demo` on the shipped checkpoint, one short episode, every output checked."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import msgpack

from perception.checkpoint import shipped_checkpoint
from runtime.recording import iter_messages, summary
from tests.procs import REPO


def test_demo_drives_records_and_reports(tmp_path: Path) -> None:
    assert shipped_checkpoint("guidance").is_file() and shipped_checkpoint("planner").is_file()
    proc = subprocess.run(
        [sys.executable, "-m", "runtime.cli", "demo", "--episodes", "2", "--duration", "4", "--scenarios",
         "highway,roundabout", "--out", str(tmp_path), "--pictures", "2"],
        cwd=REPO, capture_output=True, text=True, timeout=400,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    (run_dir,) = list(tmp_path.iterdir())
    report = json.loads((run_dir / "report.json").read_text())
    assert len(report["episodes"]) == 2
    assert set(report["per_scenario"]) == {"highway", "roundabout"}
    assert {"fast_planner", "slow_guidance", "world", "recorder"} <= set(report["modules"])
    assert report["modules"]["fast_planner"]["latency_ms"]["diffusion"]["p50"] > 0
    assert sum(report["guidance_modes"].values()) == sum(e["frames"] for e in report["episodes"])
    assert "fresh" in report["guidance_modes"]
    assert (run_dir / "report.md").read_text().startswith("# mimir demo")
    assert len(list((run_dir / "bev").glob("*.png"))) == report["pictures"] >= 1
    info = summary(run_dir / "session.mcap")
    for topic in ("sensors/frame", "guidance", "plan", "truth", "episode", "stats/fast_planner", "stats/world"):
        assert f"mimir/default/{topic}" in info["topics"], topic
    meta = info["metadata"]["mimir"]
    assert set(json.loads(meta["checkpoints"])) == {"guidance", "planner"} and meta["commit"]
    ids: dict[str, dict[int, list[int]]] = {"mimir/default/sensors/frame": {}, "mimir/default/plan": {}}
    episode = -1
    for topic, _log, _pub, payload in iter_messages(run_dir / "session.mcap"):
        if topic == "mimir/default/episode":
            msg = msgpack.unpackb(payload)
            if msg["event"] == "start":
                episode = msg["episode"]
        if topic in ids:
            ids[topic].setdefault(episode, []).append(msgpack.unpackb(payload)["frame_id"])
    for topic, per_episode in ids.items():
        for ep, frames in per_episode.items():
            assert frames == list(range(len(frames))), (topic, ep, frames)


def test_report_falls_back_to_the_recorded_stats(tmp_path: Path) -> None:
    """A node the monitor never reached (short-lived, started late) still gets its row from the recording."""
    from runtime.tools.demo import recorded_stats

    stats = recorded_stats(REPO / "tests" / "data" / "replay_session.mcap")
    assert {"world", "fast_planner", "slow_guidance", "recorder"} <= set(stats)
    assert stats["world"].frames_processed > 0
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(b"not an mcap file")
    assert recorded_stats(broken) == {} and recorded_stats(tmp_path / "missing.mcap") == {}
