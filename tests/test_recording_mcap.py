"""McapRecorder write/read round trips, metadata, split sets, recover on finished files, the CLI."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from mcap.reader import make_reader

from mimir.bench import recording as bench_recording
from mimir.cli import main as cli_main
from runtime import recording_read as recording
from runtime.recording import McapRecorder
from runtime.recording_read import iter_messages, recover, summary

TOPICS = ("mimir/default/sensors/frame", "mimir/default/guidance", "mimir/default/plan")
SCHEMA = {"type": "object", "properties": {"schema": {"type": "string"}}}
META = {"commit": "deadbeef", "config": {"k": 2, "preset": "tiny"}, "checkpoint_sha256": "ab" * 32}


def _messages(n: int, seed: int = 0) -> list[tuple[str, int, int, bytes]]:
    rng = __import__("random").Random(seed)
    out = []
    for i in range(n):
        size = rng.choice((0, 1, 17, 300, 2048))
        out.append((TOPICS[i % 3], 10_000 + 10 * i, 5_000 + 7 * i, rng.randbytes(size)))
    return out


def _record(path: Path, msgs, **kwargs) -> McapRecorder:
    with McapRecorder(path, META, **kwargs) as rec:
        for t in TOPICS:
            rec.channel(t, f"mimir.{t.rsplit('/', 1)[-1]}/1", SCHEMA)
        for seq, (topic, log_ns, pub_ns, data) in enumerate(msgs):
            rec.write(topic, data, log_ns, pub_ns, seq)
    return rec


def test_round_trip_2000_messages_three_topics(tmp_path: Path) -> None:
    msgs = _messages(2000)
    rec = _record(tmp_path / "s.mcap", msgs, chunk_size=8 * 1024)
    assert list(iter_messages(tmp_path / "s.mcap")) == msgs
    assert rec.counters()["messages_per_topic"] == {t: sum(m[0] == t for m in msgs) for t in TOPICS}
    assert rec.counters()["durable_messages"] == 2000
    assert rec.chunks_flushed > 10  # small chunks really are emitted as they fill
    only_plan = list(iter_messages(tmp_path / "s.mcap", topics=TOPICS[2]))
    assert only_plan == [m for m in msgs if m[0] == TOPICS[2]]


def test_schema_channel_encoding_and_metadata(tmp_path: Path) -> None:
    _record(tmp_path / "s.mcap", _messages(30))
    with open(tmp_path / "s.mcap", "rb") as f:
        reader = make_reader(f)
        summ = reader.get_summary()
        assert summ is not None
        assert {s.encoding for s in summ.schemas.values()} == {"jsonschema"}
        assert all(json.loads(s.data) == SCHEMA for s in summ.schemas.values())
        assert {c.message_encoding for c in summ.channels.values()} == {"msgpack"}
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    assert metadata["mimir"]["commit"] == "deadbeef"
    assert json.loads(metadata["mimir"]["config"]) == {"k": 2, "preset": "tiny"}
    info = summary(tmp_path / "s.mcap")
    assert info["message_count"] == 30
    assert info["metadata"]["mimir"]["checkpoint_sha256"] == "ab" * 32
    assert info["start_ns"] == 10_000 and info["end_ns"] == 10_000 + 10 * 29
    assert info["topics"][TOPICS[1]] == {"count": 10, "schema": "mimir.guidance/1", "message_encoding": "msgpack"}


def test_channel_is_idempotent_and_rejects_conflicts(tmp_path: Path) -> None:
    with McapRecorder(tmp_path / "s.mcap", {}) as rec:
        a = rec.channel("t", "S", SCHEMA)
        assert rec.channel("t", "S", SCHEMA) == a
        assert rec.channel("u", "S", SCHEMA) != a
        with pytest.raises(ValueError, match="already recorded"):
            rec.channel("t", "Other", SCHEMA)
        with pytest.raises(ValueError, match="no channel"):
            rec.write("nope", b"x", 1, 1)
        with pytest.raises(ValueError, match="log_time_ns"):
            rec.write("t", b"x", -1, 1)
        with pytest.raises(ValueError, match="bytes"):
            rec.write("t", "text", 1, 1)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="closed"):
        rec.write("t", b"x", 1, 1)


def test_split_by_size_gives_several_self_contained_files(tmp_path: Path) -> None:
    msgs = _messages(1500, seed=3)
    rec = _record(tmp_path / "run.mcap", msgs, chunk_size=4 * 1024, split_bytes=64 * 1024)
    files = recording.resolve_files(tmp_path / "run.mcap")
    assert len(files) >= 3 and [f.name for f in files] == [f"run_{i:03d}.mcap" for i in range(len(files))]
    assert [str(f) for f in files] == [str(p) for p in rec.files]
    for f in files:  # each file alone has schemas, channels and metadata
        info = summary(f)
        assert info["metadata"]["mimir"]["commit"] == "deadbeef"
        assert set(info["topics"]) == set(TOPICS)
        assert os.path.getsize(f) < 64 * 1024 + 32 * 1024  # limit plus at most one chunk and the summary
    assert list(iter_messages(tmp_path / "run.mcap")) == msgs  # the set reads back in order
    assert list(iter_messages(tmp_path)) == msgs  # and so does the directory
    assert summary(tmp_path / "run.mcap")["message_count"] == 1500


def test_split_by_duration_uses_log_time(tmp_path: Path) -> None:
    msgs = [(TOPICS[0], i * 100_000_000, i, b"m%d" % i) for i in range(50)]  # 10 Hz for 5 s
    _record(tmp_path / "d.mcap", msgs, split_seconds=1.0)
    files = recording.resolve_files(tmp_path / "d.mcap")
    assert len(files) == 5
    assert [summary(f)["message_count"] for f in files] == [10] * 5
    assert list(iter_messages(tmp_path / "d.mcap")) == msgs


def test_directory_target_and_write_json(tmp_path: Path) -> None:
    with McapRecorder(tmp_path, {"commit": "x"}) as rec:
        rec.write_json("viz/tf", "foxglove.FrameTransform", {"type": "object"}, {"a": 1}, 5, 6)
        with pytest.raises(ValueError, match="JSON"):
            rec.write_json("viz/tf", "foxglove.FrameTransform", {"type": "object"}, {"a": float("nan")}, 7)
    got = list(iter_messages(tmp_path / "session.mcap"))
    assert got == [("viz/tf", 5, 6, b'{"a":1}')]
    assert summary(tmp_path)["topics"]["viz/tf"]["message_encoding"] == "json"


def test_recover_finished_file_is_lossless(tmp_path: Path) -> None:
    msgs = _messages(900, seed=5)
    _record(tmp_path / "in.mcap", msgs, chunk_size=4096)
    report = recover(tmp_path / "in.mcap", tmp_path / "out.mcap")
    assert report["messages"] == 900 and not report["truncated"] and report["error"] is None
    assert list(iter_messages(tmp_path / "out.mcap")) == msgs
    assert summary(tmp_path / "out.mcap")["metadata"]["mimir"]["commit"] == "deadbeef"


def test_recover_truncated_file_keeps_whole_chunks(tmp_path: Path) -> None:
    msgs = _messages(900, seed=6)
    _record(tmp_path / "in.mcap", msgs, chunk_size=4096)
    data = (tmp_path / "in.mcap").read_bytes()
    (tmp_path / "cut.mcap").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="unfinished"):
        list(iter_messages(tmp_path / "cut.mcap"))
    report = recover(tmp_path / "cut.mcap", tmp_path / "out.mcap")
    assert report["truncated"] and report["error"]
    got = list(iter_messages(tmp_path / "out.mcap"))
    assert 0 < len(got) < 900 and got == msgs[: len(got)]


def test_recover_rejects_bad_input(tmp_path: Path) -> None:
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file at all")
    with pytest.raises(ValueError, match="not an MCAP"):
        recover(tmp_path / "junk.mcap", tmp_path / "o.mcap")
    with pytest.raises(FileNotFoundError):
        recover(tmp_path / "missing.mcap", tmp_path / "o.mcap")
    with pytest.raises(FileNotFoundError):
        list(iter_messages(tmp_path / "missing.mcap"))


def test_cli_mcap_recover(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _record(tmp_path / "in.mcap", _messages(60), chunk_size=1024)
    out, rep = tmp_path / "out.mcap", tmp_path / "r.json"
    assert cli_main(["mcap", "recover", str(tmp_path / "in.mcap"), str(out), "--json", str(rep)]) == 0
    assert "recovered 60 messages" in capsys.readouterr().out
    assert json.loads(rep.read_text())["messages"] == 60
    assert cli_main(["mcap", "recover", str(tmp_path / "none.mcap"), str(out)]) == 2
    assert "error" in capsys.readouterr().err


def test_bench_write_returns_numbers(tmp_path: Path) -> None:
    result = bench_recording.bench_write(tmp_path, n_messages=200, payload_size=64)
    assert (
        result["messages"] == 200 and result["us_per_message"] > 0 and result["file_bytes"] > 64 * 64
    )  # 64 distinct random payloads


def test_refuses_to_overwrite_unless_asked(tmp_path: Path) -> None:
    _record(tmp_path / "s.mcap", _messages(3))
    with pytest.raises(ValueError, match="already exists"):
        McapRecorder(tmp_path / "s.mcap", {})
    McapRecorder(tmp_path / "s.mcap", {}, overwrite=True).close()
    assert summary(tmp_path / "s.mcap")["message_count"] == 0


def test_flush_interval_closes_chunks_in_time(tmp_path: Path) -> None:
    with McapRecorder(tmp_path / "s.mcap", {}, flush_interval_s=1e-9) as rec:
        rec.channel("t", "S", SCHEMA)
        for i in range(5):
            rec.write("t", b"small", i, i)
            assert rec.durable_messages == i + 1  # each rare message reaches the kernel at once
    assert summary(tmp_path / "s.mcap")["chunks"] == 5


def test_a_split_onto_a_taken_name_goes_on_under_a_name_of_its_own(tmp_path: Path) -> None:
    """Another writer made session_001.mcap first: the split does not end the recording (nothing is lost); the
    series goes on as session-<pid>_001.mcap, ..., and the directory reads back every message."""
    (tmp_path / "session_001.mcap").write_bytes(b"another recorder's file")
    msgs = [(TOPICS[0], i * 100_000_000, i, b"m%d" % i) for i in range(30)]  # 10 Hz for 3 s
    with McapRecorder(tmp_path / "session.mcap", {}, split_seconds=1.0) as rec:
        rec.channel(TOPICS[0], "mimir.X", {"type": "object"})
        for topic, log_ns, pub_ns, data in msgs:
            rec.write(topic, data, log_ns, pub_ns)
        assert not rec.closed
    assert (tmp_path / "session_001.mcap").read_bytes() == b"another recorder's file"
    ours = [tmp_path / "session_000.mcap", *sorted(tmp_path.glob(f"session-{os.getpid()}_*.mcap"))]
    assert [f.name for f in ours[1:]] == [f"session-{os.getpid()}_{i:03d}.mcap" for i in (1, 2)]
    assert [m for f in ours for m in iter_messages(f)] == msgs
