"""SIGKILL a recording child process; `recover` must return every message up to the last complete chunk."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from runtime.recording import iter_messages, recover
from runtime.tools.bench_recording import CRASH_TOPICS, bench_crash_recovery, crash_payload

ROOT = Path(__file__).resolve().parents[1]


def _check_prefix(path: Path, n: int, payload_size: int) -> None:
    got = list(iter_messages(path))
    assert len(got) == n
    for i, (topic, log_ns, pub_ns, data) in enumerate(got):
        assert (topic, log_ns, pub_ns, data) == (CRASH_TOPICS[i % 3], 1_000_000 + i, i, crash_payload(i, payload_size))


def test_sigkill_paused_child_recovers_exactly_the_flushed_messages(tmp_path: Path) -> None:
    result = bench_crash_recovery(tmp_path, n_messages=2000, chunk_size=8 * 1024, payload_size=64, timeout_s=120)
    assert result["truncated"]
    assert 0 < result["durable_reported"] < result["written"]  # some messages sat in the open chunk
    assert result["recovered"] == result["durable_reported"]  # every flushed one, and nothing invented
    _check_prefix(Path(result["recovered_path"]), result["recovered"], 64)
    with pytest.raises(ValueError, match="unfinished"):
        list(iter_messages(result["crashed_path"]))


def _read_line(proc: subprocess.Popen[str], deadline: float) -> str:
    """The child's next line (it writes without pause until killed; pytest-timeout bounds a hang). No select():
    it would miss lines already sitting in the text buffer."""
    if time.monotonic() > deadline:
        raise TimeoutError("child did not report in time")
    return proc.stdout.readline() if proc.stdout else ""


def test_sigkill_while_writing(tmp_path: Path) -> None:
    """Kill the child mid-stream (not paused): recovery gets at least what it reported flushed, at most one
    more chunk (killed between the chunk write and its report), all byte-identical and in order."""
    path = tmp_path / "busy.mcap"
    chunk, size = 8 * 1024, 64
    code = (f"from runtime.tools.bench_recording import _crash_child; "
            f"_crash_child({str(path)!r}, 200_000, {chunk}, {size}, False)")
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, cwd=ROOT, env=env)
    durable = 0
    try:
        deadline = time.monotonic() + 30
        while durable < 1500:
            line = _read_line(proc, deadline)
            assert line.startswith("durable"), f"unexpected child output {line!r}"
            durable = int(line.split()[1])
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        rest = proc.stdout.read() if proc.stdout else ""
        for line in rest.splitlines():  # whatever it reported before dying
            if line.startswith("durable"):
                durable = int(line.split()[1])
    finally:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
        if proc.stdout:
            proc.stdout.close()
    report = recover(path, tmp_path / "out.mcap")
    per_chunk = chunk // size + 2
    assert report["truncated"]
    assert durable <= report["messages"] <= durable + per_chunk
    _check_prefix(tmp_path / "out.mcap", report["messages"], size)
