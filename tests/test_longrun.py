"""The chaos/soak invariant counters on hand-made timelines (the runs themselves: `mimir chaos`, `mimir soak`)."""

from __future__ import annotations

import os
from pathlib import Path

import msgpack
import pytest

from mimir.longrun import (
    PLANNER,
    Observation,
    check_invariants,
    check_recordings,
    down_windows,
    planner_up_windows,
)
from runtime.recording import McapRecorder


def _obs(speeds: list[float], planned: set[int], ages: dict[int, tuple[str, int, float]] | None = None) -> Observation:
    obs = Observation()
    for i, v in enumerate(speeds):
        obs.truth[(0, i)] = (100.0 + i, v)
    for i in planned:
        mode, age_f, age_s = (ages or {}).get(i, ("fresh", 0, 0.0))
        obs.plans[(0, i)] = (100.0 + i, mode, age_f, age_s)
    return obs


def test_planner_windows_cut_out_stops_and_downtime() -> None:
    events = [{"unit": PLANNER, "kind": "ready", "wall": 10.0}, {"unit": PLANNER, "kind": "exit", "wall": 20.0},
              {"unit": "other", "kind": "ready", "wall": 12.0}, {"unit": PLANNER, "kind": "ready", "wall": 25.0}]
    up = planner_up_windows(events, [(30.0, 33.0)], 40.0)
    assert up == [(10.0, 20.0), (25.0, 30.0), (33.0, 40.0)]
    # a SIGTERM sent at 18.5 ends the window there, not at the exit event 1.5 s later
    assert planner_up_windows(events, [], 40.0, kills=[18.5, 50.0])[:1] == [(10.0, 18.5)]
    assert down_windows(up, 10.0, 41.0) == [(20.0, 25.0), (30.0, 33.0), (40.0, 41.0)]


def test_missing_plans_old_guidance_and_braking_are_counted() -> None:
    speeds = [10.0] * 10 + [9.0, 8.0, 7.0, 7.5, 6.0] + [5.0] * 5  # frames 10..14 have no plan; it slows down
    planned = set(range(20)) - {10, 11, 12, 13, 14}
    ages = {3: ("dac", 4, 0.5), 4: ("dac", 2, 2.0), 5: ("none", 9, 9.0)}
    inv = check_invariants(_obs(speeds, planned, ages), [(0.0, 1000.0)], margin_s=0.0)
    assert inv["frames_while_planner_up"] == 20 and inv["frames_missing_plan_while_planner_up"] == 5
    assert inv["plans_with_guidance_too_old"] == 2  # frames-old and seconds-old; mode none does not count
    assert inv["no_plan_stretches"] == 1 and inv["no_plan_stretches_speed_rose"] == 0
    assert inv["no_plan_stretches_within_plan_horizon"] == 1
    faster = speeds[:11] + [9.0, 10.0, 11.0, 12.0] + [12.0] * 5  # speeds up along the last plan, within its
    inv = check_invariants(_obs(faster, planned), [], margin_s=0.0)  # horizon: followed as designed, not judged
    assert inv["no_plan_stretches_speed_rose"] == 0 and inv["no_plan_stretches_within_plan_horizon"] == 1
    # 12 frames without a plan, still speeding up after the last plan's 8 frames ran out: a violation
    beyond = [10.0] * 4 + [10.0 + 0.5 * i for i in range(12)] + [16.0] * 4
    inv = check_invariants(_obs(beyond, set(range(20)) - set(range(4, 16))), [], margin_s=0.0)
    assert inv["no_plan_stretches_speed_rose"] == 1 and inv["no_plan_stretches_within_plan_horizon"] == 0
    # with the planner's down windows as the witness, frames in them count even if a plan was seen
    inv = check_invariants(_obs(beyond, set(range(20))), [], margin_s=0.0, down=[(103.5, 115.5)])
    assert inv["no_plan_stretches"] == 1 and inv["no_plan_stretches_speed_rose"] == 1
    inv = check_invariants(_obs(speeds, planned), [(0.0, 105.0)], margin_s=0.0)
    assert inv["frames_while_planner_up"] == 6 and inv["frames_missing_plan_while_planner_up"] == 0


def test_a_long_stretch_must_end_stopped() -> None:
    speeds = [8.0] * 5 + [max(0.0, 8.0 - 0.5 * i) for i in range(30)]
    inv = check_invariants(_obs(speeds, set(range(5))), [], margin_s=0.0)
    assert inv["no_plan_stretches_ge_20_frames"] == 1 and inv["long_stretches_not_stopped"] == 0
    speeds = [8.0] * 5 + [max(2.0, 8.0 - 0.1 * i) for i in range(30)]
    inv = check_invariants(_obs(speeds, set(range(5))), [], margin_s=0.0)
    assert inv["long_stretches_not_stopped"] == 1 and inv["no_plan_stretches_speed_rose"] == 0


def test_recordings_read_or_recover(tmp_path: Path) -> None:
    with McapRecorder(tmp_path / "a.mcap", {}) as rec:
        rec.channel("t", "mimir.T/1", {"type": "object"})
        rec.write("t", b"x", 1, 1)
    killed = McapRecorder(tmp_path / "b.mcap", {}, wal=True)
    killed.channel("t", "mimir.T/1", {"type": "object"})
    killed.write("t", b"y", 1, 1)  # never closed: as a SIGKILLed recorder leaves it
    (tmp_path / "c.mcap").write_bytes(b"not mcap")
    rep = check_recordings(tmp_path)
    assert rep["files"] == 3 and rep["finished"] == 1 and rep["recovered"] == 1 and rep["messages"] == 2
    assert len(rep["failed"]) == 1 and rep["failed"][0].startswith("c.mcap")


def test_in_episode_fps_ignores_episode_boundaries() -> None:
    from mimir.longrun import in_episode_fps

    frames = [(100.0 + 0.5 * i, 0, i) for i in range(10)] + [(110.0 + 0.5 * i, 1, i) for i in range(10)]
    assert abs(in_episode_fps(frames, 0.0, 1e9) - 2.0) < 1e-9  # the 5.5 s setup gap does not count
    assert in_episode_fps(frames, 200.0, 300.0) == 0.0


def test_long_runs_get_enough_episodes_to_keep_the_world_driving() -> None:
    from mimir.longrun import episodes_for

    assert episodes_for(3, 15.0) == 100
    assert episodes_for(30, 15.0) * 15.0 > 30 * 60  # the 30-minute soak never idles in its last window
    assert episodes_for(10_000, 15.0) == 1000  # never past the holdout seeds


def test_rss_slope_fits_after_the_warmup_with_an_interval() -> None:
    from mimir.longrun import rss_slope

    # 1 MiB/min after a 60 s warm-up that jumped 50 MiB; a sample of a unit that is gone is skipped
    samples = [(t, {"a": int((100 + (50 if t >= 60 else 0) + t / 60.0) * 1024), "b": 2048 if t < 200 else None})
               for t in range(0, 600, 10)]
    fit = rss_slope(samples, since_s=60)
    assert abs(fit["a"]["slope_mib_per_min"] - 1.0) < 1e-3
    lo, hi = fit["a"]["ci95_mib_per_min"]
    assert lo <= 1.0 <= hi and hi - lo < 1e-2
    assert fit["a"]["samples"] == 54
    assert fit["b"]["slope_mib_per_min"] == 0.0 and fit["b"]["samples"] == 14


def test_soak_profile_sets_the_runtime(tmp_path) -> None:
    import tomllib

    from mimir.longrun import write_profile

    text = write_profile(tmp_path, 2.0, 10, 15.0, runtime="onnx").read_text()
    assert tomllib.loads(text)["env"]["MIMIR_RUNTIME"] == "onnx"
    with pytest.raises(ValueError, match="unknown runtime"):
        write_profile(tmp_path, 2.0, 10, 15.0, runtime="tensorrt")


def test_a_new_episodes_first_plan_seen_before_its_start_counts_for_it(tmp_path: Path) -> None:
    """Under load the recorder (and the tool session) can get a new episode's first plan before that episode's
    start event or truth; it belongs to the new episode, not to frame 0 of the old one. Split files continue
    one another."""
    from mimir.longrun import next_episode_key, plans_in_recordings

    assert next_episode_key((0, 3), 29, 0) == (0, 4) and next_episode_key(3, 29, 1) == 4
    assert next_episode_key(3, 2, 0) == 3  # the current episode's own late plan
    d = tmp_path / "rec"
    d.mkdir()
    files = [McapRecorder(d / f"session_{i:03d}.mcap", {}) for i in range(2)]
    for rec in files:
        rec.channel("mimir/default/episode", "mimir.Episode", {"type": "object"})
        rec.channel("mimir/default/plan", "mimir.Plan", {"type": "object"})
    t = [0]

    def put(rec: McapRecorder, topic: str, msg: dict) -> None:
        t[0] += 1
        rec.write(f"mimir/default/{topic}", msgpack.packb(msg), t[0], t[0])

    put(files[0], "episode", {"event": "start", "episode": 0})
    for f in range(30):
        put(files[0], "plan", {"frame_id": f})
    put(files[0], "plan", {"frame_id": 0})  # episode 1's first plan, before its start event
    put(files[0], "episode", {"event": "start", "episode": 1})
    for f in range(1, 4):
        put(files[1], "plan", {"frame_id": f})  # the next file: no start event of its own
    for rec in files:
        rec.close()
    assert plans_in_recordings(d) == {(0, f) for f in range(30)} | {(1, f) for f in range(4)}


def test_a_sigtermed_soak_stops_its_stack_and_keeps_its_recording(tmp_path: Path) -> None:
    """SIGTERM to `mimir soak` (what a shell's kill, a CI timeout or systemd sends) stops the stack it started,
    exits 130 with one line, and leaves finished recordings; it used to die alone and leave every unit running."""
    import signal
    import subprocess
    import sys
    import time

    from tests.procs import alive, descendants

    run_dir = tmp_path / "soak"
    proc = subprocess.Popen([sys.executable, "-m", "mimir", "soak", "--standins", "--minutes", "3", "--run-dir",
                             str(run_dir)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    units: list[int] = []
    try:
        deadline = time.monotonic() + 120
        recordings = run_dir / "run" / "state" / "mimir" / "recordings"
        while time.monotonic() < deadline and proc.poll() is None:
            units = [p for p in descendants(proc.pid) - {proc.pid} if alive(p)]
            if len(units) >= 3 and any(recordings.glob("*.mcap")):
                break
            time.sleep(0.5)
        assert len(units) >= 3 and proc.poll() is None, proc.stderr.read() if proc.poll() is not None else units
        time.sleep(3.0)  # frames flow into the recording
        proc.send_signal(signal.SIGTERM)
        _out, err = proc.communicate(timeout=90)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
        for pid in units:  # never leave a unit behind, whatever failed above
            if alive(pid):
                os.kill(pid, signal.SIGKILL)
    assert proc.returncode == 130, err
    assert "interrupted" in err
    assert not [p for p in units if alive(p)]
    checked = check_recordings(recordings)
    assert checked["files"] >= 1 and checked["finished"] == checked["files"] and checked["messages"] > 0, checked
