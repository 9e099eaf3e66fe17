"""The one job layer (runtime/workers.py): the three workers agree bit for bit, a killed worker costs only its items
(retried, bounded, then named), the result cache survives a kill, Ray stays on loopback."""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from mimir.cli import main as cli_main
from runtime.workers import JobFailed, Runner, WorkerOptions, WorkerSetupError, import_ray
from tests.procs import descendants, hex_ip, is_loopback, listening_sockets
from tests.worker_items import items, square
from training import jobs

ROOT = Path(__file__).resolve().parents[1]
HAS_RAY = importlib.util.find_spec("ray") is not None
needs_ray = pytest.mark.skipif(not HAS_RAY, reason="ray is not installed (pip install -e '.[ray]')")
# what may differ between workers: how long things took and how they were run
RUN_FIELDS = {"wall_s", "workers", "worker", "timings"}


# ------------------------------------------------------------------------------------------------ the layer
@pytest.mark.parametrize("worker", ["sequential", "process"])
def test_every_item_once_in_item_order(worker: str, tmp_path: Path) -> None:
    runner = Runner(WorkerOptions(worker=worker, workers=2))
    out = list(runner.map(square, items(5, tmp_path)))
    assert [r["value"] for r in out] == [0, 1, 4, 9, 16]
    assert runner.info.items == 5 and runner.info.resubmitted == 0 and runner.info.wall_s > 0
    pids = {r["pid"] for r in out}
    if worker == "sequential":
        assert pids == {os.getpid()}
    else:  # in worker processes; how many of the 2 got an item depends on the machine's load
        assert os.getpid() not in pids and 1 <= len(pids) <= 2


def test_killed_worker_costs_only_a_retry(tmp_path: Path) -> None:
    """A worker SIGKILLed mid-item breaks the pool (BrokenProcessPool, not a hang); the lost items go to a fresh
    pool and the run completes with every result."""
    runner = Runner(WorkerOptions(worker="process", workers=2, retries=2))
    out = list(runner.map(square, items(4, tmp_path, **{"1": {"kill": True}})))
    assert [r["value"] for r in out] == [0, 1, 4, 9]
    assert runner.info.resubmitted >= 1
    # the killed worker (SIGKILL), named first; rarely only the siblings the pool then ended are still seen
    assert runner.info.dead_workers and "killed by" in runner.info.dead_workers[0], runner.info.dead_workers


def test_item_that_always_kills_its_worker_is_named(tmp_path: Path) -> None:
    runner = Runner(WorkerOptions(worker="process", workers=2, retries=1))
    with pytest.raises(JobFailed) as err:
        list(runner.map(square, items(3, tmp_path, **{"2": {"kill": True, "always": True}})))
    text = str(err.value)
    assert "seed 102" in text and "worker process died" in text and "SIGKILL" in text and "retries 1" in text
    assert "\n" not in text


@pytest.mark.parametrize("worker", ["sequential", "process"])
def test_an_exception_is_not_retried_and_names_its_item(worker: str, tmp_path: Path) -> None:
    runner = Runner(WorkerOptions(worker=worker, workers=2), label=lambda it: f"episode {it['index']}")
    with pytest.raises(JobFailed, match=r"^episode 1 failed: ValueError: bad item 1$"):
        list(runner.map(square, items(3, tmp_path, **{"1": {"raise": True}})))


def test_bad_options_are_one_line() -> None:
    with pytest.raises(ValueError, match="needs --worker ray"):
        WorkerOptions(worker="process", ray_address="auto")
    with pytest.raises(ValueError, match="--workers must be >= 1"):
        WorkerOptions(workers=0)
    with pytest.raises(ValueError, match="--worker must be one of"):
        WorkerOptions(worker="threads")


def test_missing_ray_names_the_fix(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(WorkerSetupError, match=r"pip install 'mimir-runtime\[ray\]'"):
        import_ray()


@needs_ray
def test_bad_ray_address_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    rc = cli_main(["eval", "--planner", "cv", "--protocol", "open", "--seeds", "200000:200001", "--scenarios",
                   "highway", "--duration", "7", "--worker", "ray", "--ray-address", "127.0.0.1:9",
                   "--no-progress", "--json", str(tmp_path / "x.json")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1
    assert "--ray-address 127.0.0.1:9" in err and "nothing answers" in err


# ------------------------------------------------------------------------------------------------ the cache
def test_cache_is_written_atomically_and_a_truncated_entry_is_recomputed(tmp_path: Path,
                                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    calls: list[int] = []

    def fn(job: dict[str, Any]) -> dict[str, Any]:
        calls.append(job["index"])
        return {"index": job["index"], "value": 7.5, "records": []}

    job = {"index": 0, "scenario": "highway", "seed": 1, "cache_dir": str(tmp_path)}
    assert jobs.cached(fn, job)["value"] == 7.5
    (entry,) = tmp_path.glob("*.json")
    assert jobs.cached(fn, job)["value"] == 7.5 and calls == [0]  # read back, not recomputed
    entry.write_text(entry.read_text()[:5])  # what a kill during a write in place used to leave
    assert jobs.cached(fn, job)["value"] == 7.5 and calls == [0, 0]  # unreadable = missing: recomputed
    assert json.loads(entry.read_text())["value"] == 7.5  # and rewritten whole
    entry.write_bytes(b"\xff\xfe not json")
    assert jobs.cached(fn, job)["value"] == 7.5 and calls == [0, 0, 0]

    def crash(src: Any, dst: Any) -> None:  # a kill between writing the temporary file and the rename
        raise KeyboardInterrupt

    before = entry.read_text()
    monkeypatch.setattr(jobs.os, "replace", crash)
    with pytest.raises(KeyboardInterrupt):
        jobs.write_atomic(entry, '{"index": 0, "value": 1.0}')
    assert entry.read_text() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == [entry.name]  # no temporary file left behind


# ------------------------------------------------------------------------------------------------ identical JSON
def _eval(tmp_path: Path, worker: str, *extra: str) -> dict[str, Any]:
    path = tmp_path / f"{worker}.json"
    rc = cli_main(["eval", "--planner", "mimir", "--protocol", "open", "--seeds", "200000:200003", "--scenarios",
                   "highway,exit,roundabout", "--duration", "7", "--max-samples-per-episode", "2", "--worker", worker,
                   "--workers", "2", "--no-progress", "--json", str(path), *extra])
    assert rc == 0
    return json.loads(path.read_text())


def _scores(report: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in report.items() if k not in RUN_FIELDS}


def test_cache_stamp_of_a_learned_planner_follows_its_inference_code(tmp_path: Path, fake_checkpoints: Path) -> None:
    """A learned row's cache stamp hashes the code that runs it (a changed inference default is a new row); a
    rule-based row's stamp does not, so its cached episodes survive a planner change."""
    (tmp_path / "pkg").mkdir()
    (tmp_path / "pkg" / "a.py").write_text("X = 1\n")
    (tmp_path / "b.py").write_text("Y = 1\n")
    before = jobs.source_hash(("pkg", "b.py"), root=tmp_path)
    (tmp_path / "pkg" / "a.py").write_text("X = 2\n")
    assert jobs.source_hash(("pkg", "b.py"), root=tmp_path) != before
    learned = jobs.checkpoint_stamp("mimir", str(fake_checkpoints))
    assert learned.endswith("|" + jobs.source_hash(jobs.INFERENCE_SOURCES))
    assert jobs.checkpoint_stamp("expert", None) == "|" + jobs.code_stamp()


def test_eval_json_is_identical_sequential_and_process(tmp_path: Path) -> None:
    """The shipped planner (torch) on three episodes, one per worker process or all in this process: the same
    bytes once the run fields (wall time, worker) are left out."""
    seq, proc = _eval(tmp_path, "sequential"), _eval(tmp_path, "process")
    assert seq["n"] == 6 and seq["worker"]["worker"] == "sequential" and proc["worker"]["worker"] == "process"
    assert proc["worker"]["workers"] == 2 and proc["worker"]["nodes"] == 1 and proc["worker"]["wall_s"] > 0
    assert json.dumps(_scores(seq), sort_keys=True) == json.dumps(_scores(proc), sort_keys=True)


@needs_ray
def test_eval_json_is_identical_on_a_local_ray(tmp_path: Path) -> None:
    seq, ray_report = _eval(tmp_path, "sequential"), _eval(tmp_path, "ray")
    assert ray_report["worker"]["worker"] == "ray" and ray_report["worker"]["nodes"] == 1
    assert ray_report["worker"]["workers"] == 2
    assert json.dumps(_scores(seq), sort_keys=True) == json.dumps(_scores(ray_report), sort_keys=True)


# ------------------------------------------------------------------------------------------------ loopback only
def test_socket_listing_sees_a_wildcard_bind() -> None:
    """The checker below can fail: a socket bound to every interface shows up as non-loopback."""
    import socket

    with socket.socket() as s:
        s.bind(("0.0.0.0", 0))
        s.listen()
        port = s.getsockname()[1]
        mine = listening_sockets({os.getpid()})
    assert (os.getpid(), "0.0.0.0", port) in mine and not is_loopback("0.0.0.0") and is_loopback("127.0.0.1")


@needs_ray
def test_local_ray_listens_on_loopback_only() -> None:
    """Every socket of every process the local Ray start spawned (GCS, raylet, agents, workers) and of this
    driver is on 127.0.0.1; the node address is 127.0.0.1; no dashboard."""
    from runtime.workers import connect_ray

    ray = import_ray()
    assert connect_ray(ray, WorkerOptions(worker="ray", workers=2))
    try:

        @ray.remote
        def pid() -> int:
            return os.getpid()

        worker_pids = set(ray.get([pid.remote() for _ in range(4)]))
        assert {n["NodeManagerAddress"] for n in ray.nodes()} == {"127.0.0.1"}
        pids = descendants(os.getpid()) | worker_pids
        assert len(pids) >= 4  # this driver, the GCS, the raylet, a worker at least
        socks = listening_sockets(pids)
        assert socks, "no listening sockets found: the checker sees nothing"
        bad = [s for s in socks if not is_loopback(s[1])]
        assert not bad, f"Ray sockets on non-loopback addresses: {bad}"
        assert all(port != 8265 for _, _, port in socks)  # no dashboard
    finally:
        ray.shutdown()


def _can_unshare() -> bool:
    if shutil.which("unshare") is None or shutil.which("ip") is None:
        return False
    return subprocess.run(["unshare", "-n", "true"], capture_output=True, timeout=10).returncode == 0


DRIVER = """
import json, sys
from pathlib import Path
from runtime.workers import Runner, WorkerOptions
from tests.worker_items import items, square
runner = Runner(WorkerOptions(worker="ray", ray_address=sys.argv[1]))
out = list(runner.map(square, items(6, Path(sys.argv[2]))))
Path(sys.argv[2], "driver.json").write_text(json.dumps({"values": [r["value"] for r in out],
    "pids": sorted({r["pid"] for r in out}), "info": runner.info.as_dict()}))
"""


@needs_ray
@pytest.mark.slow
def test_two_node_cluster_joined_by_address_is_loopback_only(tmp_path: Path) -> None:
    """deploy/ray/loopback-cluster.sh: a head and a worker node (`ray start`, one CPU each) in a loopback-only
    network namespace, joined with --ray-address; every item runs, on two nodes, and every socket listening in the
    namespace while the driver ran was on loopback."""
    if not _can_unshare():
        pytest.skip("needs unshare -n (root) and ip")
    port = "6397"
    env = {**os.environ, "RAY": str(Path(sys.executable).with_name("ray")), "RAY_LOGS": str(tmp_path),
           "RAY_PORT": port, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    cmd = ["unshare", "-n", str(ROOT / "deploy/ray/loopback-cluster.sh"), sys.executable, "-c", DRIVER,
           f"127.0.0.1:{port}", str(tmp_path)]
    proc = subprocess.Popen(cmd, env=env, cwd=tmp_path, start_new_session=True, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)
    try:
        log, _ = proc.communicate(timeout=280)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)
    assert proc.returncode == 0, log[-2000:]
    out = json.loads((tmp_path / "driver.json").read_text())
    assert out["values"] == [0, 1, 4, 9, 16, 25]
    assert out["info"]["nodes"] == 2 and out["info"]["workers"] == 2
    listening = {line.strip() for line in (tmp_path / "listening.txt").read_text().splitlines() if line.strip()}
    assert len(listening) >= 4, listening  # GCS, two raylets, workers at least
    bad = [a for a in listening if not is_loopback(hex_ip(a.split(":")[0]))]
    assert not bad, f"cluster sockets on non-loopback addresses: {bad}"


def test_ray_results_come_back_writable() -> None:
    """Ray maps numpy results read-only from its object store; the runner hands them back writable, as the other
    workers do (the dataset writer numbers each episode's samples in place)."""
    import numpy as np

    from runtime.workers import _writable

    frozen = np.zeros(3)
    frozen.flags.writeable = False
    out = _writable({"samples": {"episode": frozen}, "rows": [frozen], "n": 1})
    out["samples"]["episode"][:] = 7
    out["rows"][0][:] = 1
    assert out["n"] == 1 and out["samples"]["episode"].tolist() == [7, 7, 7] and frozen.tolist() == [0, 0, 0]


@needs_ray
@pytest.mark.slow
def test_world_dataset_files_identical_on_ray(tmp_path: Path) -> None:
    from world.dataset import write_dataset

    episodes = [("highway", 200000), ("exit", 200001)]
    for worker in ("sequential", "ray"):
        write_dataset(tmp_path / worker, "test", episodes, workers=WorkerOptions(worker=worker, workers=2),
                      duration_s=6.0, progress=False)

    def files(root: Path) -> dict[str, bytes]:
        return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}

    seq, ray_files = files(tmp_path / "sequential"), files(tmp_path / "ray")
    assert len(seq) > 5 and seq == ray_files
