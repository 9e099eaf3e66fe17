"""Bad configuration gets one line and an exit code, never a traceback (issue 16, deliverable 6).

Every case runs the real `mimir` command in a child process and checks its exit code, that its last stderr
line names the problem, and that no Python traceback was printed. The full-disk case records under a small
file-size limit (RLIMIT_FSIZE; Python ignores SIGXFSZ, so writes fail with EFBIG like on a full disk) and
then reads the file the recorder left.
"""

from __future__ import annotations

import os
import resource
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch

from mimir.standins import synthetic_frame
from modelio.checkpoint import SHIPPED_DIR, checkpoint_payload, write_checkpoint_file
from runtime.node import Node
from runtime.recording_read import iter_messages, recover
from runtime.transport import NODE_INDEX, LocalNetwork
from tests.procs import free_base_port

ROOT = Path(__file__).resolve().parents[1]


def mimir(*args: str, timeout: float = 120, **kw) -> subprocess.CompletedProcess:  # noqa: ANN003
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    env.pop("MIMIR_ZENOH_BASE_PORT", None)
    return subprocess.run([sys.executable, "-m", "mimir", *args], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=timeout, **kw)


def one_line_error(res: subprocess.CompletedProcess, *needles: str, code: int = 2) -> str:
    """Exit `code`, no traceback, and a last stderr line that contains every needle."""
    out = res.stdout + res.stderr
    assert "Traceback" not in out, out[-3000:]
    assert res.returncode == code, (res.returncode, out[-2000:])
    last = res.stderr.strip().splitlines()[-1]
    for needle in needles:
        assert needle in last, last
    return last


@pytest.fixture
def short_dir() -> Iterator[Path]:
    """A short directory for unix sockets (sun_path is 108 bytes; pytest's tmp_path can be longer)."""
    d = Path(tempfile.mkdtemp(prefix="mimir-bc-", dir="/tmp"))
    yield d
    shutil.rmtree(d, ignore_errors=True)


def test_broken_unit_file(tmp_path: Path) -> None:
    units = tmp_path / "units"
    shutil.copytree(ROOT / "deploy" / "systemd", units)
    text = (units / "mimir-recorder.service").read_text().replace("Restart=on-failure", "Restart=sometimes")
    (units / "mimir-recorder.service").write_text(text)
    one_line_error(mimir("launch", "--profile", "vehicle", "--units", str(units), "--duration", "1"),
                   "mimir-recorder.service", "Restart=sometimes")
    (units / "mimir-recorder.service").write_text("[Service]\nExecStart=/bin/true\nthis line is not a key\n")
    one_line_error(mimir("launch", "--profile", "vehicle", "--units", str(units), "--duration", "1"),
                   "expected KEY=VALUE")


def test_unknown_profile() -> None:
    one_line_error(mimir("launch", "--profile", "nope"), "no launch profile 'nope'", "sim", "vehicle")


def _small_checkpoint(path: Path, kind: str, vocab_id: str) -> Path:
    net = torch.nn.Linear(2, 2)
    voc = np.zeros((4, 3), np.float32)
    return write_checkpoint_file(path, checkpoint_payload(kind, "tiny", {}, net, vocab_id, None, voc, None))


def test_missing_corrupt_and_mismatched_checkpoints(tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    one_line_error(mimir("demo", "--checkpoint-dir", str(empty), "--episodes", "1"), "no guidance checkpoint")
    one_line_error(mimir("service", "fast_planner", "--checkpoint", str(tmp_path / "gone.safetensors")),
                   "checkpoint not found", "gone.safetensors")
    data = (SHIPPED_DIR / "tiny" / "planner.safetensors").read_bytes()
    (tmp_path / "cut.safetensors").write_bytes(data[: len(data) // 3])
    one_line_error(mimir("service", "fast_planner", "--checkpoint", str(tmp_path / "cut.safetensors")),
                   "cut.safetensors", "truncated")
    torch.save({"format": "mimir-checkpoint/1"}, tmp_path / "old.pt")
    one_line_error(mimir("service", "slow_guidance", "--checkpoint", str(tmp_path / "old.pt")),
                   "old.pt", "legacy pickle", "mimir checkpoint convert")
    (tmp_path / "renamed.safetensors").write_bytes(data)  # an old `.pt` path whose file now has the new name
    one_line_error(mimir("service", "fast_planner", "--checkpoint", str(tmp_path / "renamed.pt")),
                   "renamed.pt", "named *.safetensors now", "did you mean")
    shipped_planner = SHIPPED_DIR / "tiny" / "planner.safetensors"
    one_line_error(mimir("service", "slow_guidance", "--checkpoint", str(shipped_planner)),
                   "planner.safetensors", "expected 'guidance'")
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    shutil.copy(SHIPPED_DIR / "tiny" / "guidance.safetensors", mixed / "guidance.safetensors")
    _small_checkpoint(mixed / "planner.safetensors", "planner", "0000000000000000")
    one_line_error(mimir("demo", "--checkpoint-dir", str(mixed), "--episodes", "1"),
                   "uses vocabulary", "0000000000000000", "one training run")


def test_port_already_in_use(short_dir: Path) -> None:
    base = free_base_port()
    holder = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    holder.bind(("127.0.0.1", base + NODE_INDEX["recorder"]))
    holder.listen(1)
    try:
        one_line_error(mimir("launch", "--profile", "vehicle", "--tcp", str(base), "--duration", "1",
                             "--run-dir", str(short_dir / "run")), f"127.0.0.1:{base + 3}", "already in use")
        one_line_error(mimir("service", "recorder", "--base-port", str(base), "--out", str(short_dir / "rec")),
                       "cannot open the zenoh session of recorder", f"tcp/127.0.0.1:{base + 3}")
    finally:
        holder.close()


def test_unwritable_recording_directory(tmp_path: Path, short_dir: Path) -> None:
    (tmp_path / "a-file").write_text("x")
    one_line_error(mimir("service", "recorder", "--unix-dir", str(short_dir / "s"),
                         "--out", str(tmp_path / "a-file" / "recordings")),
                   "cannot create recording directory", "a-file")
    if os.geteuid() != 0:  # root writes through permission bits; everyone else gets the read-only case too
        ro = tmp_path / "ro"
        ro.mkdir(mode=0o500)
        one_line_error(mimir("service", "recorder", "--unix-dir", str(short_dir / "s"), "--out", str(ro)),
                       "not writable")


def _limit_file_size(limit: int):  # noqa: ANN202 - a preexec_fn
    def apply() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
        os.setsid()

    return apply


def test_full_disk_while_recording_closes_a_readable_file(short_dir: Path) -> None:
    """RLIMIT_FSIZE 256 KiB: the recorder stops with one line, exit 2, and leaves a sealed, readable file, or,
    when the last whole chunk leaves no room for the 50-byte seal, a file `mimir mcap recover` salvages."""
    limit = 256 * 1024
    unix = short_dir / "s"
    out = short_dir / "rec"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    env.pop("MIMIR_ZENOH_BASE_PORT", None)
    proc = subprocess.Popen([sys.executable, "-m", "mimir", "service", "recorder", "--unix-dir", str(unix),
                             "--out", str(out), "--no-viz", "--log-level", "WARNING", "--chunk-kb", "16"],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=_limit_file_size(limit))
    world = Node("world", network=LocalNetwork(unix_dir=str(unix)), stats_period_s=0)
    try:
        pub = world.publisher("sensors/frame")
        deadline = time.monotonic() + 90
        n = 0
        while proc.poll() is None and time.monotonic() < deadline:
            pub.put(synthetic_frame(n, 0.01))
            n += 1
            time.sleep(0.004)
        assert proc.poll() is not None, "the recorder kept running on a full disk"
        stdout, stderr = proc.communicate(timeout=30)
    finally:
        world.close()
        if proc.poll() is None:
            proc.kill()
            proc.communicate(timeout=10)
    res = subprocess.CompletedProcess(proc.args, proc.returncode, stdout, stderr)
    last = one_line_error(res, "recording stopped", "disk full")
    files = sorted(out.glob("*.mcap"))
    assert len(files) == 1 and files[0].stat().st_size <= limit
    readable = files[0]
    if "closed readable" not in last:  # the last whole chunk ended < 50 bytes below the limit: no room for the seal
        assert "left unfinished (salvage it with `mimir mcap recover`)" in last, last
        readable = short_dir / "recovered.mcap"
        recover(files[0], readable)
    frames = [m for m in iter_messages(readable) if m[0].endswith("/sensors/frame")]
    assert len(frames) > 50, len(frames)
