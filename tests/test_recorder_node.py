"""The recorder node: a live stack recorded to MCAP, every topic, no frame gaps, metadata, clean finish."""

from __future__ import annotations

import json
import time
from pathlib import Path

import msgpack

from runtime.recording_read import iter_messages, summary
from tests.procs import alive, free_base_port, mimir, start, stop


def test_recorder_captures_a_live_stack(tmp_path: Path) -> None:
    port = free_base_port()
    common = ["--base-port", str(port), "--log-level", "WARNING"]
    out = tmp_path / "rec"
    procs = [
        start(mimir("service", "recorder", *common, "--out", str(out), "--metadata", '{"run": "test"}'),
              tmp_path / "rec.log"),
        start(mimir("service", "slow_guidance", *common, "--model-factory", "mimir.standins:make_guidance"),
              tmp_path / "g.log"),
        start(mimir("service", "fast_planner", *common, "--model-factory", "mimir.standins:make_planner"),
              tmp_path / "p.log"),
    ]
    try:
        time.sleep(1.0)
        src = start(["-m", "mimir.frame_source", "--base-port", str(port), "--frames", "16",
                     "--out", str(tmp_path / "plans.json")], tmp_path / "src.log")
        procs.append(src)
        assert src.wait(timeout=90) == 0, (tmp_path / "src.log").read_text()
        time.sleep(1.5)  # stats are 1 Hz
    finally:
        stop(procs, timeout_s=15)
    assert all(not alive(p.pid) for p in procs)
    info = summary(out / "session.mcap")
    topics = set(info["topics"])
    for t in ("sensors/frame", "guidance", "plan", "stats/slow_guidance", "stats/fast_planner"):
        assert f"mimir/default/{t}" in topics, topics
    assert info["metadata"]["mimir"]["run"] == "test"
    assert "mimir/default/viz/scene" not in topics  # no truth in this stack, so no viz
    frames = {"mimir/default/sensors/frame": [], "mimir/default/plan": []}
    for topic, log_ns, pub_ns, payload in iter_messages(out / "session.mcap"):
        if topic in frames:
            frames[topic].append(msgpack.unpackb(payload)["frame_id"])
            assert pub_ns > 0 and log_ns > 0
    for topic, ids in frames.items():
        assert ids == list(range(16)), (topic, ids)
    plans = json.loads((tmp_path / "plans.json").read_text())
    assert len(plans) == 16


def test_a_restarted_split_recorder_keeps_the_old_files(tmp_path: Path) -> None:
    """The unit records with --split-s: a recorder restarted into that directory finds session_000.mcap there and
    starts a new, named series instead of refusing to overwrite it (a crash loop) or overwriting it."""
    from runtime.node import Node
    from runtime.recorder import Recorder
    from runtime.transport import LocalNetwork

    out = tmp_path / "rec"
    out.mkdir()
    (out / "session_000.mcap").write_bytes(b"left by a killed recorder")
    node = Node("recorder", network=LocalNetwork(unix_dir=str(tmp_path / "sock")), stats_period_s=0)
    try:
        rec = Recorder(node, out, split_seconds=300, viz=False, wal=False)
        rec.close()
    finally:
        node.close()
    assert (out / "session_000.mcap").read_bytes() == b"left by a killed recorder"
    new = sorted(p.name for p in out.glob("session-*_000.mcap"))
    assert len(new) == 1, sorted(p.name for p in out.iterdir())
    assert isinstance(summary(out / new[0]), dict)  # finished and readable


def test_the_writer_backlog_high_water_mark_is_published(tmp_path: Path) -> None:
    """A writer that falls behind shows it: ModuleStats.gauges["queue_high"] is the most messages ever waiting."""
    import threading
    import types

    from runtime.node import Node
    from runtime.recorder import Recorder
    from runtime.transport import LocalNetwork

    node = Node("recorder", network=LocalNetwork(unix_dir=str(tmp_path / "sock")), stats_period_s=0)
    release = threading.Event()
    try:
        rec = Recorder(node, tmp_path / "rec", viz=False, wal=False)
        real_write = rec._write
        rec._write = lambda *a: (release.wait(10), real_write(*a))  # type: ignore[method-assign]

        def sample(i: int) -> types.SimpleNamespace:
            payload = types.SimpleNamespace(to_bytes=lambda: b"raw")
            return types.SimpleNamespace(key_expr=f"mimir/default/unknown/{i}", payload=payload)

        for i in range(6):
            rec._on_sample(sample(i))  # type: ignore[arg-type]
        assert 5 <= rec.queue_high <= 6  # the writer may have taken the first one off the queue
        assert node.stats.gauges["queue_high"] == rec.queue_high
        release.set()
        rec.close()
        assert rec.written == 6 and node.stats.gauges["queue_high"] == rec.queue_high  # a high-water mark stays
    finally:
        release.set()
        node.close()


def test_a_split_that_cannot_open_its_file_stops_the_recorder_with_one_line(tmp_path: Path) -> None:
    """The files before are valid, but nothing more can be written: the node stops (and is restarted by its
    unit, into a new series) instead of logging a failed write for every message that follows."""
    import time

    from runtime.node import Node
    from runtime.recorder import Recorder
    from runtime.transport import LocalNetwork

    node = Node("recorder", network=LocalNetwork(unix_dir=str(tmp_path / "sock")), stats_period_s=0)
    try:
        rec = Recorder(node, tmp_path / "rec", split_seconds=1, viz=False, wal=False)

        def cannot_open() -> None:
            raise ValueError("cannot create recording: Permission denied")

        rec.mcap._open_file = cannot_open  # type: ignore[method-assign]
        t0 = time.time_ns()
        for i in range(3):  # the second message is 2 s of log time later: it splits
            rec._queue.put(("mimir/default/unknown", b"raw", t0 + i * 2_000_000_000))
        assert node.shutdown.wait(10)
        assert rec.failure is not None and "split" in rec.failure
        rec.close()
    finally:
        node.close()
    assert node.stats.rejected.get("write_error", 0) >= 1
