"""`mimir chaos` and `mimir soak`: the real stack (world, shipped networks, recorder) for minutes, watched.

Both start `mimir launch` with the sim units (realtime world, shipped guidance and planner checkpoints,
recorder) as a child process, exactly as a user would, on the default unix sockets; this process joins the
mesh as a tool and watches truth, plans and episodes, and follows the launcher's events.jsonl for the unit
PIDs, READY and exit events.

`mimir chaos --minutes 10 --seed 0`: every 15-45 s (seeded) one random unit gets a random fault: SIGKILL,
SIGSTOP for 2-6 s, SIGTERM, or a burst of garbage on a random topic. A SIGTERMed unit exits cleanly and, as
under systemd with Restart=on-failure, stays stopped; 3 s later the run plays the operator and starts the
target again (SIGUSR1 to `mimir launch`, which starts every unit not running). Invariants, counted:
  - whenever the planner runs, every frame gets a plan (frames while the planner is up and not stopped);
  - no plan uses guidance older than the goal cache's max age (3 frames / 1.6 s);
  - without plans the world brakes: every stretch of >= 3 frames while the planner is down (from the
    launcher's events) ends slower than it began, and one of >= 20 frames ends below 0.5 m/s;
  - the launcher never dies;
  - every recording file, including those of killed recorders, reads or recovers;
  - the run ends cleanly: SIGTERM to the launcher, exit code 0, no unit process left.

`mimir soak --minutes 60 [--runtime onnx]`: no faults; RSS of every process sampled every 10 s and its
least-squares slope after the warm-up (MiB/min with a 95 % interval), FPS of the world's frames in the first vs
the last window, restarts, and a plan for every frame. Soak and chaos reports carry the machine block of
`mimir bench` JSON and the load average sampled through the run (others' work on the same cores shows there).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from mimir import soak as standin_soak
from mimir.bench.machine import machine_block
from mimir.soak import vm_rss_kb
from modelio.runtime_options import RUNTIME_ENV, RUNTIMES, check_runtime
from runtime.node import Node
from runtime.recording import MCAP_MAGIC
from runtime.recording_read import iter_messages, recover
from runtime.transport import LocalNetwork, unix_dir_in
from schemas.service_table import PROCESSES

UNITS = {name: proc.unit for name, proc in PROCESSES.items()}  # node -> its systemd unit
PLANNER = UNITS["fast_planner"]
MAX_AGE_FRAMES, MAX_AGE_S = 3, 1.6  # the planner's goal cache defaults (fast_planner/service.py)
PLAN_HORIZON_FRAMES = 8  # a plan's 8 poses at 0.5 s: the world follows the last plan for 8 of its 0.5 s frames
GARBAGE_TOPICS = ("sensors/frame", "guidance", "plan", "truth")
RSS_EVERY_S = 10.0  # soak: RSS and load-average sampling period
SLOPE_TARGET_MIB_PER_MIN = 0.01  # issue 26: 0.6 MiB an hour, 60 MiB in a 100-hour week
FAULTS = ("sigkill", "sigstop", "sigterm", "garbage")


@dataclass
class Observation:
    """What the tool session saw: truth (one per world frame) and plans, keyed by (episode key, frame). The
    episode key is (replay, episode): a restarted world drives its interrupted episode again from frame 0,
    and that replay must not mix with the first attempt."""

    truth: dict[tuple[Any, int], tuple[float, float]] = field(default_factory=dict)  # -> (wall, speed)
    plans: dict[tuple[Any, int], tuple[float, str, int, float]] = field(default_factory=dict)
    episode: Any = -1
    replay: int = 0
    last: tuple[int, int] = (-1, -1)
    lock: threading.Lock = field(default_factory=threading.Lock)


def next_episode_key(episode: Any, last_frame: int, plan_frame: int) -> Any:
    """The episode a plan belongs to. Plans carry no episode number; truth and plans arrive on separate
    subscription threads (and the recorder logs them from separate zenoh callbacks), so under load the plan of
    a new episode's frame 0 can be seen before that episode's truth or start event. A plan for one of the first
    frames after one 5 or more frames past it is therefore the next episode's (episodes are numbered in order;
    a plan 5 frames, 2.5 s at 2 Hz, behind its episode's truth would be a fault the run reports anyway)."""
    if plan_frame <= 1 and last_frame >= plan_frame + 5:
        if isinstance(episode, tuple):
            return (episode[0], episode[1] + 1)
        return episode + 1
    return episode


class Watcher:
    """A tool zenoh session on the stack's unix sockets: records truth and plans as they arrive."""

    def __init__(self, unix_dir: str) -> None:
        self.obs = Observation()
        self.node = Node("mimir-watch", "default", LocalNetwork(unix_dir=unix_dir), listen=False, stats_period_s=0)
        self.node.subscribe("truth", self._on_truth, depth=256)
        self.node.subscribe("plan", self._on_plan, depth=256)

    def _on_truth(self, msg: Any) -> None:
        with self.obs.lock:
            if msg.episode == self.obs.last[0] and msg.frame_id <= self.obs.last[1]:
                self.obs.replay += 1  # the world restarted and drives this episode again
            self.obs.last = (msg.episode, msg.frame_id)
            self.obs.episode = (self.obs.replay, msg.episode)
            self.obs.truth[(self.obs.episode, msg.frame_id)] = (time.time(), float(msg.ego_state[3]))

    def _on_plan(self, msg: Any) -> None:
        with self.obs.lock:
            key = next_episode_key(self.obs.episode, self.obs.last[1], msg.frame_id)
            self.obs.plans[(key, msg.frame_id)] = (
                time.time(), msg.guidance_mode, msg.guidance_age_frames, msg.guidance_age_s)

    def garbage(self, topic: str, rng: random.Random, n: int = 200) -> None:
        """A burst of malformed payloads on `topic`: random bytes, truncated and wrong-schema msgpack."""
        key = f"mimir/default/{topic}"
        for i in range(n):
            choice = i % 3
            if choice == 0:
                payload = rng.randbytes(rng.randint(0, 4096))
            elif choice == 1:
                payload = msgpack.packb({"schema": "mimir.Bogus/9", "frame_id": rng.randint(-5, 10**9)})
            else:
                payload = msgpack.packb({"frame_id": i, "mono_ns": 0})[: rng.randint(1, 8)]
            self.node.session.put(key, payload)
            time.sleep(0.004)

    def close(self) -> None:
        self.node.close()


class Launch:
    """`mimir launch` as a child process; follows its events.jsonl."""

    def __init__(self, run_dir: Path, profile: Path) -> None:
        self.run_dir = run_dir
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        env.pop("MIMIR_ZENOH_BASE_PORT", None)
        self.log = open(run_dir / "launch.log", "w")  # noqa: SIM115 - closed in stop()
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "mimir", "launch", "--profile", str(profile), "--run-dir",
             str(run_dir / "launch"), "--status-every", "60"],
            cwd=Path(__file__).resolve().parents[1], env=env, stdout=self.log, stderr=subprocess.STDOUT,
            start_new_session=True)
        self._offset = 0
        self.events: list[dict[str, Any]] = []
        self.pid: dict[str, int | None] = {}
        self.all_pids: set[int] = set()

    def poll_events(self) -> None:
        path = self.run_dir / "launch" / "events.jsonl"
        if not path.is_file():
            return
        with open(path) as f:
            f.seek(self._offset)
            for line in f:
                if not line.endswith("\n"):
                    break
                self._offset += len(line.encode())
                with contextlib.suppress(ValueError):
                    ev = json.loads(line)
                    self.events.append(ev)
                    if ev["kind"] == "start" and ev.get("pid"):
                        self.pid[ev["unit"]] = ev["pid"]
                        self.all_pids.add(ev["pid"])
                    elif ev["kind"] == "exit":
                        self.pid[ev["unit"]] = None

    def ready_units(self) -> set[str]:
        return {e["unit"] for e in self.events if e["kind"] == "ready"}

    def unix_dir(self) -> str:
        return unix_dir_in(os.path.realpath(self.run_dir / "launch" / "runtime"))

    def wait_ready(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.poll_events()
            if set(UNITS.values()) <= self.ready_units():
                return
            if self.proc.poll() is not None:
                raise RuntimeError(f"the launcher exited with {self.proc.returncode}; see {self.log.name}")
            time.sleep(0.5)
        raise RuntimeError(f"the stack was not ready within {timeout_s:.0f} s; see {self.log.name}")

    def stop(self, timeout_s: float = 120.0) -> dict[str, Any]:
        """SIGTERM the launcher; its exit code, the wait, and unit processes still alive afterwards."""
        t0 = time.monotonic()
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGTERM)
        try:
            code = self.proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            code = None
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(timeout=10)
        self.log.close()
        self.poll_events()
        left = sorted(p for p in self.all_pids if _alive(p))
        for pid in left:
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGKILL)
        return {"launcher_exit_code": code, "stop_s": round(time.monotonic() - t0, 2), "processes_left": left}


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def episodes_for(minutes: float, duration: float) -> int:
    """Enough holdout episodes to keep the world driving for the whole run (it lingers after the last one, and
    an idle world would make the last FPS and RSS window meaningless); at most the 1000 holdout seeds."""
    return min(1000, max(100, int(minutes * 60 / duration * 1.2) + 10))


def write_profile(run_dir: Path, rate: float, episodes: int, duration: float, runtime: str = "eager") -> Path:
    """The sim units with the shipped checkpoints on `runtime` (the services' MIMIR_RUNTIME), a realtime world
    that drives `episodes` and lingers."""
    quiet = ["--log-level", "WARNING"]
    world = ["--rate", str(rate), "--episodes", str(episodes), "--duration", str(duration), "--seeds",
             f"900000:{900000 + episodes}", "--no-score", "--linger", "--results", str(run_dir / "episodes.jsonl"),
             *quiet]
    lines = ['name = "longrun"', 'units = ["mimir.target"]', "[env]", 'OMP_NUM_THREADS = "1"',
             f"{RUNTIME_ENV} = {json.dumps(check_runtime(runtime))}",
             f'[unit."{UNITS["world"]}"]', f"args = {json.dumps(world)}"]
    for unit in (UNITS["slow_guidance"], UNITS["fast_planner"], UNITS["recorder"]):
        lines += [f'[unit."{unit}"]', f"args = {json.dumps(quiet)}"]
    path = run_dir / "longrun.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


# -- invariants --------------------------------------------------------------------------------------------
def planner_up_windows(events: list[dict[str, Any]], stops: list[tuple[float, float]], end: float,
                       kills: list[float] | None = None) -> list[tuple[float, float]]:
    """Wall-time windows in which the planner was READY and not SIGSTOPped.

    `kills`: when this run sent the planner SIGTERM or SIGKILL; its window ends there, not at the exit event
    the launcher logs once the process is gone (a SIGTERMed planner drops the frame it was planning and takes
    a second or more to close its session)."""
    windows: list[tuple[float, float]] = []
    up: float | None = None
    for ev in events:
        if ev["unit"] != PLANNER:
            continue
        if ev["kind"] == "ready" and up is None:
            up = ev["wall"]
        elif ev["kind"] == "exit" and up is not None:
            windows.append((up, ev["wall"]))
            up = None
    if up is not None:
        windows.append((up, end))
    windows = [(a, min([b, *(k for k in kills or () if a < k < b)])) for a, b in windows]
    out: list[tuple[float, float]] = []
    for a, b in windows:  # cut the SIGSTOP intervals out
        pieces = [(a, b)]
        for s0, s1 in stops:
            pieces = [p for x, y in pieces for p in ((x, min(y, s0)), (max(x, s1), y)) if p[1] > p[0]]
        out.extend(pieces)
    return out


def check_invariants(obs: Observation, up: list[tuple[float, float]], margin_s: float = 1.5,
                     down: list[tuple[float, float]] | None = None) -> dict[str, Any]:
    """Count the plan, guidance-age and braking invariants over everything observed.

    Braking is judged on stretches of >= 3 consecutive frames without a plan: with `down` (the planner's
    down windows, from the launcher's events) the frames inside them, which certainly had no plan; without
    it the frames this tool saw no plan for (a tool session may reconnect to a restarted planner later than
    the world does, so in a live run the events are the better witness). The world follows the last plan for
    its horizon (PLAN_HORIZON_FRAMES) and may speed up along it; a stretch that outlasts the horizon must end
    slower than it was when the horizon ran out ("speed rose" counts those that did not), and one of >= 20
    frames must end below 0.5 m/s."""
    with obs.lock:
        truth = dict(obs.truth)
        plans = dict(obs.plans)
    frames_up = missing_up = 0
    missing: list[tuple[Any, int]] = []
    for key, (wall, _speed) in truth.items():
        if any(a + margin_s <= wall <= b - margin_s for a, b in up):
            frames_up += 1
            if key not in plans:
                missing_up += 1
                missing.append(key)
    too_old = [k for k, (_w, mode, age_f, age_s) in plans.items()
               if mode != "none" and (age_f > MAX_AGE_FRAMES or age_s > MAX_AGE_S + 1e-6)]

    def no_plan(key: tuple[Any, int]) -> bool:
        if down is None:
            return key not in plans
        return any(a <= truth[key][0] <= b for a, b in down)

    stretches = violations = long_stretches = long_not_stopped = within_horizon = 0
    detail: list[dict[str, Any]] = []
    by_episode: dict[Any, list[int]] = {}
    for ep, fid in truth:
        by_episode.setdefault(ep, []).append(fid)
    for ep, fids in by_episode.items():
        fids.sort()
        run: list[int] = []
        for fid in [*fids, None]:
            if fid is not None and no_plan((ep, fid)) and (not run or fid == run[-1] + 1):
                run.append(fid)
                continue
            speeds = [truth[(ep, f + 1)][1] for f in run if (ep, f + 1) in truth]
            if len(run) >= 3 and len(speeds) >= 2:
                stretches += 1
                # within the last plan's horizon the world follows that plan (it may speed up along it); past
                # it, it must be braking: judged only on stretches that outlast the horizon
                rose = len(run) > PLAN_HORIZON_FRAMES and speeds[-1] >= speeds[PLAN_HORIZON_FRAMES - 1]
                within_horizon += len(run) <= PLAN_HORIZON_FRAMES
                violations += rose
                if len(run) >= 20:
                    long_stretches += 1
                    long_not_stopped += speeds[-1] >= 0.5
                detail.append({"episode": ep, "frames": [run[0], run[-1]], "speed_start": round(speeds[0], 2),
                               "speed_end": round(speeds[-1], 2), "speed_min": round(min(speeds), 2),
                               "rose": rose})
            run = [fid] if fid is not None and no_plan((ep, fid)) else []
    return {
        "frames_seen": len(truth), "plans_seen": len(plans),
        "frames_while_planner_up": frames_up, "frames_missing_plan_while_planner_up": missing_up,
        "plans_with_guidance_too_old": len(too_old),
        "no_plan_stretches": stretches, "no_plan_stretches_within_plan_horizon": within_horizon,
        "no_plan_stretches_speed_rose": violations,
        "no_plan_stretches_ge_20_frames": long_stretches, "long_stretches_not_stopped": long_not_stopped,
        "modes": dict(Counter(m for _w, m, _a, _s in plans.values())),
        "missing_plan_frames": sorted(missing)[:20],
        "no_plan_stretch_detail": detail[:10],
    }


def down_windows(up: list[tuple[float, float]], start: float, end: float) -> list[tuple[float, float]]:
    """The complement of the planner's up windows within [start, end]."""
    out, t = [], start
    for a, b in sorted(up):
        if a > t:
            out.append((t, a))
        t = max(t, b)
    if t < end:
        out.append((t, end))
    return out


def check_recordings(directory: Path) -> dict[str, Any]:
    """Every file reads (finished) or recovers (killed recorder; side file merged)."""

    files = sorted(p for p in directory.glob("*.mcap") if not p.name.endswith(".recovered.mcap"))
    report: dict[str, Any] = {"files": len(files), "finished": 0, "recovered": 0, "failed": [], "messages": 0}
    for f in files:
        with open(f, "rb") as fh:
            fh.seek(max(0, f.stat().st_size - 8))
            finished = fh.read(8) == MCAP_MAGIC
        try:
            if finished:
                report["messages"] += sum(1 for _ in iter_messages(f))
                report["finished"] += 1
            else:
                rep = recover(f, f.with_name(f.stem + ".recovered.mcap"))
                report["messages"] += rep["messages"]
                report["recovered"] += 1
        except Exception as exc:  # noqa: BLE001 - a file that neither reads nor recovers is the finding
            report["failed"].append(f"{f.name}: {type(exc).__name__}: {exc}")
    return report


def in_episode_fps(frames: list[tuple[float, int, int]], lo: float, hi: float) -> float:
    """Frames per second between consecutive frames of one episode in [lo, hi): the world's frame rate without
    the pauses in which it sets up the next episode (those come at episode boundaries, so a window's plain
    frames/s depends on how many boundaries it holds)."""
    span = count = 0.0
    for (w0, ep0, f0), (w1, ep1, f1) in zip(frames, frames[1:], strict=False):
        if lo <= w0 and w1 < hi and ep0 == ep1 and f1 == f0 + 1:
            span += w1 - w0
            count += 1
    return count / span if span > 0 else 0.0


def plans_in_recordings(directory: Path) -> set[tuple[int, int]]:
    """(episode, frame) of every plan in the recordings (finished files and recovered copies): a second
    witness for a plan the tool session missed while reconnecting to a restarted planner."""

    found: set[tuple[int, int]] = set()
    episode, last_frame = -1, -1
    for f in sorted(directory.glob("*.mcap")):  # split files continue one another (names sort in time order)
        with contextlib.suppress(Exception):  # an unfinished file is read through its recovered copy
            for topic, _log, _pub, data in iter_messages(f):
                if not (topic.endswith("/plan") or topic.endswith("/episode")):
                    continue
                try:
                    msg = msgpack.unpackb(data, raw=False)
                    if topic.endswith("/episode"):
                        if msg.get("event") == "start":
                            episode, last_frame = int(msg["episode"]), -1
                    else:
                        fid = int(msg["frame_id"])
                        episode = next_episode_key(episode, last_frame, fid)  # a plan before its start event
                        last_frame = fid
                        found.add((episode, fid))
                except Exception:  # noqa: BLE001 - garbage a chaos burst put on the topic
                    continue
    return found


def confirm_missing(result: dict[str, Any], directory: Path) -> None:
    """Split the tool's missing plans into those the recording has (the tool missed them) and the rest."""
    recorded = plans_in_recordings(directory)
    missing = [tuple(k) for k in result.get("missing_plan_frames", [])]
    real = [k for k in missing if (k[0][1] if isinstance(k[0], (list, tuple)) else k[0], k[1]) not in recorded]
    result["missing_plan_frames_not_in_recording"] = real
    result["frames_missing_plan_confirmed"] = len(real) if result["frames_missing_plan_while_planner_up"] <= 20 \
        else None


def rss_of(pids: dict[str, int | None]) -> dict[str, int | None]:
    return {unit: (vm_rss_kb(pid) if pid else None) for unit, pid in pids.items()}


# -- the two runs ------------------------------------------------------------------------------------------
def _start(run_dir: Path | None, rate: float, minutes: float, runtime: str = "eager") -> tuple[Path, Launch, Watcher]:
    # absolute: the launcher child runs in the repository root, not where this was started
    run_dir = Path(run_dir or tempfile.mkdtemp(prefix="mimir-longrun-")).resolve()
    run_dir.mkdir(parents=True, exist_ok=True)
    launch = Launch(run_dir, write_profile(run_dir, rate, episodes_for(minutes, 15.0), 15.0, runtime))
    try:
        launch.wait_ready(300)
        watcher = Watcher(launch.unix_dir())
    except BaseException:
        launch.stop()
        raise
    return run_dir, launch, watcher


def chaos(minutes: float, seed: int, rate: float = 2.0, run_dir: Path | None = None,
          progress: bool = True, runtime: str = "eager") -> dict[str, Any]:
    rng = random.Random(seed)
    machine = machine_block()
    run_dir, launch, watcher = _start(run_dir, rate, minutes, runtime)
    faults: list[dict[str, Any]] = []
    stops: list[tuple[float, float]] = []
    launcher_deaths = 0
    t0 = time.monotonic()
    t_end = t0 + minutes * 60
    next_fault = t0 + rng.uniform(15, 45)
    try:
        while time.monotonic() < t_end:
            launch.poll_events()
            if launch.proc.poll() is not None:
                launcher_deaths += 1
                break
            if time.monotonic() >= next_fault:
                unit_key = rng.choice(list(UNITS))
                kind = rng.choice(FAULTS)
                unit = UNITS[unit_key]
                pid = launch.pid.get(unit)
                entry: dict[str, Any] = {"t_s": round(time.monotonic() - t0, 1), "wall": time.time(), "unit": unit,
                                         "kind": kind, "pid": pid}
                if kind == "garbage":
                    topic = rng.choice(GARBAGE_TOPICS)
                    entry.update(unit=None, topic=topic)
                    watcher.garbage(topic, rng)
                elif pid is None:
                    entry["skipped"] = "unit not running"
                elif kind == "sigstop":
                    hold = rng.uniform(2, 6)
                    entry["hold_s"] = round(hold, 2)
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(pid, signal.SIGSTOP)
                    time.sleep(hold)
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(pid, signal.SIGCONT)
                    if unit == PLANNER:
                        stops.append((entry["wall"], time.time()))
                else:
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(pid, signal.SIGKILL if kind == "sigkill" else signal.SIGTERM)
                    if kind == "sigterm":  # a clean stop is not restarted (Restart=on-failure): the operator's
                        time.sleep(3.0)    # `systemctl start mimir.target` is the launcher's SIGUSR1
                        os.kill(launch.proc.pid, signal.SIGUSR1)
                faults.append(entry)
                if progress:
                    print(f"chaos: {json.dumps({k: v for k, v in entry.items() if k != 'wall'})}", file=sys.stderr,
                          flush=True)
                next_fault = time.monotonic() + rng.uniform(15, 45)
            time.sleep(0.2)
        launch.poll_events()
        end_wall = time.time()
    finally:
        watcher.close()
        stopped = launch.stop()
    kills = [f["wall"] for f in faults if f["unit"] == PLANNER and f["kind"] in ("sigterm", "sigkill")]
    up = planner_up_windows(launch.events, stops, end_wall, kills)
    first_up = min((a for a, _b in up), default=end_wall)
    down = down_windows(up, first_up, end_wall)
    result = {
        "command": f"mimir chaos --minutes {minutes:g} --seed {seed} --rate {rate:g} --runtime {runtime}",
        "minutes": minutes, "seed": seed, "rate_hz": rate, "runtime": runtime, "faults": faults,
        "faults_by_kind": dict(Counter(f["kind"] for f in faults)),
        "restarts": dict(Counter(e["unit"] for e in launch.events if e["kind"] == "restart")),
        "launcher_deaths": launcher_deaths,
        **check_invariants(watcher.obs, up, down=down),
        "planner_down_s": round(sum(b - a for a, b in down), 1),
        "recordings": check_recordings(run_dir / "launch" / "state" / "mimir" / "recordings"),
        **stopped,
        "run_dir": str(run_dir),
    }
    confirm_missing(result, run_dir / "launch" / "state" / "mimir" / "recordings")
    result["clean_end"] = (result["launcher_exit_code"] == 0 and not result["processes_left"]
                           and launcher_deaths == 0)
    result["machine"] = {**machine, "load_avg_end": list(os.getloadavg())}
    return result


def rss_slope(samples: list[tuple[float, dict[str, int | None]]], since_s: float) -> dict[str, dict[str, Any]]:
    """Per unit: the least-squares slope of its RSS (MiB/min) over the samples at t >= since_s, with the 95 %
    interval of the slope (Student t on n - 2 degrees of freedom), the number of samples and the span.

    A slope, not first-versus-last: one allocation burst at either end moves a difference by its whole size
    but a fit over hundreds of samples only by its share, and the interval says whether the rest is flat."""
    from scipy import stats as sps

    out: dict[str, dict[str, Any]] = {}
    units = sorted({u for _t, rss in samples for u in rss})
    for unit in units:
        pts = [(t / 60.0, rss[unit] / 1024.0) for t, rss in samples if t >= since_s and rss.get(unit)]
        if len(pts) < 3:
            out[unit] = {"samples": len(pts), "slope_mib_per_min": None}
            continue
        x, y = np.array(pts).T
        fit = sps.linregress(x, y)
        half = float(sps.t.ppf(0.975, len(pts) - 2) * fit.stderr)
        out[unit] = {
            "slope_mib_per_min": round(float(fit.slope), 5),
            "ci95_mib_per_min": [round(float(fit.slope) - half, 5), round(float(fit.slope) + half, 5)],
            "samples": len(pts), "span_min": round(float(x[-1] - x[0]), 2),
            "rss_mib_first": round(float(y[0]), 2), "rss_mib_last": round(float(y[-1]), 2),
        }
    return out


def soak(minutes: float, rate: float = 2.0, warmup_s: float = 300.0, window_s: float = 300.0,
         run_dir: Path | None = None, progress: bool = True, runtime: str = "eager",
         slope_target: float = SLOPE_TARGET_MIB_PER_MIN) -> dict[str, Any]:
    machine = machine_block()
    run_dir, launch, watcher = _start(run_dir, rate, minutes, runtime)
    t0 = time.monotonic()
    t_end = t0 + minutes * 60
    rss_warm: dict[str, int | None] = {}
    pids_warm: dict[str, int | None] = {}
    samples: list[tuple[float, dict[str, int | None]]] = []
    load: list[tuple[float, list[float]]] = []
    try:
        next_sample = t0
        while time.monotonic() < t_end:
            launch.poll_events()
            now = time.monotonic()
            if not rss_warm and now - t0 >= warmup_s:
                pids_warm = dict(launch.pid)
                rss_warm = rss_of(pids_warm)
            if now >= next_sample:
                samples.append((round(now - t0, 1), rss_of(launch.pid)))
                load.append((round(now - t0, 1), [round(v, 2) for v in os.getloadavg()]))
                next_sample = now + RSS_EVERY_S
                if progress and len(samples) % 3 == 1:
                    with watcher.obs.lock:
                        n = len(watcher.obs.truth)
                    print(f"soak: {now - t0:.0f}s frames {n} load {load[-1][1]}", file=sys.stderr, flush=True)
            time.sleep(0.5)
        launch.poll_events()
        pids_end = dict(launch.pid)
        rss_end = rss_of(pids_end)
        end_wall = time.time()
    finally:
        watcher.close()
        stopped = launch.stop()
    with watcher.obs.lock:
        frames = sorted((w, ep, fid) for (ep, fid), (w, _s) in watcher.obs.truth.items())
    walls = [w for w, _ep, _fid in frames]
    start_wall = end_wall - (time.monotonic() - t0)
    w0 = start_wall + warmup_s
    win = min(window_s, max(1.0, (end_wall - w0) / 2))
    first = sum(1 for w in walls if w0 <= w < w0 + win) / win
    last = sum(1 for w in walls if end_wall - win <= w < end_wall) / win
    first_ep = in_episode_fps(frames, w0, w0 + win)
    last_ep = in_episode_fps(frames, end_wall - win, end_wall)
    up = planner_up_windows(launch.events, [], end_wall)
    inv = check_invariants(watcher.obs, up)
    growth = {u: (rss_end.get(u) or 0) - (v or 0) for u, v in rss_warm.items() if v}
    slopes = rss_slope(samples, warmup_s)
    worst = max((v["slope_mib_per_min"] for v in slopes.values() if v["slope_mib_per_min"] is not None),
                default=None)
    loads = [v[0] for _t, v in load]
    result = {
        "command": f"mimir soak --minutes {minutes:g} --rate {rate:g} --warmup {warmup_s:g} --window {window_s:g} "
                   f"--runtime {runtime}",
        "minutes": minutes, "rate_hz": rate, "runtime": runtime, "warmup_s": warmup_s, "window_s": round(win, 1),
        "rss_slope": slopes, "rss_slope_max_mib_per_min": worst, "rss_slope_target_mib_per_min": slope_target,
        "rss_kb_after_warmup": rss_warm, "rss_kb_end": rss_end, "rss_growth_kb": growth,
        "rss_growth_max_mib": round(max(growth.values(), default=0) / 1024, 2),
        "fps_first_window": round(first, 3), "fps_last_window": round(last, 3),
        "fps_change": round((last - first) / first, 4) if first else None,
        "fps_in_episode_first": round(first_ep, 3), "fps_in_episode_last": round(last_ep, 3),
        "fps_in_episode_change": round((last_ep - first_ep) / first_ep, 4) if first_ep else None,
        "restarts": dict(Counter(e["unit"] for e in launch.events if e["kind"] == "restart")),
        "same_pids": pids_warm == pids_end,
        **inv,
        "recordings": check_recordings(run_dir / "launch" / "state" / "mimir" / "recordings"),
        "load_avg_1min": {"min": min(loads, default=None), "median": float(np.median(loads)) if loads else None,
                          "max": max(loads, default=None)},
        "machine": machine,
        "rss_samples": samples,
        "load_avg_samples": load,
        **stopped,
        "run_dir": str(run_dir),
    }
    confirm_missing(result, run_dir / "launch" / "state" / "mimir" / "recordings")
    result["pass"] = bool(
        worst is not None and worst <= slope_target
        and result["rss_growth_max_mib"] < 20 and result["fps_in_episode_change"] is not None
        and abs(result["fps_in_episode_change"]) <= 0.05
        and not result["restarts"] and result["frames_missing_plan_confirmed"] == 0  # the recording is the
        and result["launcher_exit_code"] == 0)  # witness: a plan the tool session missed but the recorder has counts
    return result


def add_arguments(parser: argparse.ArgumentParser) -> None:
    chaos_run = parser.prog.split()[-1] == "chaos"
    parser.add_argument("--minutes", type=float, default=None,
                        help="length of the run (default: chaos 10, soak 30, soak --standins 5)")
    parser.add_argument("--rate", type=float, default=None,
                        help="world frames per wall-clock second (default 2; soak --standins 8)")
    parser.add_argument("--run-dir", type=Path, default=None, help="where the launch and recordings go")
    parser.add_argument("--json", type=Path, default=None, help="also write the report here")
    parser.add_argument("--runtime", choices=RUNTIMES, default="eager",
                        help="the networks' inference runtime in the guidance and planner units (default eager; "
                             "not for soak --standins)")
    if chaos_run:
        parser.add_argument("--seed", type=int, default=0, help="seeds the fault schedule")
    else:
        parser.add_argument("--warmup", type=float, default=300.0,
                            help="seconds before the RSS baseline and the slope fit (default 300)")
        parser.add_argument("--slope-target", type=float, default=SLOPE_TARGET_MIB_PER_MIN,
                            help="pass: every process's fitted RSS slope after the warm-up at most this "
                                 f"(MiB/min, default {SLOPE_TARGET_MIB_PER_MIN})")
        parser.add_argument("--window", type=float, default=300.0, help="seconds of the first/last FPS windows")
        parser.add_argument("--standins", action="store_true",
                            help="the lighter soak: recorder, guidance and planner under the Supervisor with "
                                 "stand-in models and synthetic frames (mimir/soak.py)")


@contextlib.contextmanager
def sigterm_as_interrupt() -> Any:
    """While the run lasts, SIGTERM raises KeyboardInterrupt in the main thread, so the run's `finally` stops
    the stack it started. SIGTERM's default action would end this process alone and leave the launcher (its
    own process group) and every unit running. A second SIGTERM during that cleanup is ignored."""

    def on_term(_signum: int, _frame: Any) -> None:
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, on_term)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def run(args: argparse.Namespace) -> int:
    with sigterm_as_interrupt():
        return _run(args)


def _run(args: argparse.Namespace) -> int:
    standins = getattr(args, "standins", False)
    if args.minutes is None:
        args.minutes = 10.0 if args._command == "chaos" else 5.0 if standins else 30.0
    if args.rate is None:
        args.rate = 8.0 if standins else 2.0
    if not args.minutes > 0 or not args.rate > 0:
        raise ValueError("--minutes and --rate must be > 0")
    if standins:
        if args.runtime != "eager":
            raise ValueError("--runtime does not apply to soak --standins (stand-in models, no networks)")
        return standin_soak.run(args)
    if args._command == "chaos":
        result = chaos(args.minutes, args.seed, args.rate, args.run_dir, runtime=args.runtime)
        ok = result["clean_end"] and not result["recordings"]["failed"]
    else:
        if args.warmup < 0 or args.window <= 0:
            raise ValueError("--warmup must be >= 0 and --window > 0")
        result = soak(args.minutes, args.rate, args.warmup, args.window, args.run_dir, runtime=args.runtime,
                      slope_target=args.slope_target)
        ok = result["pass"]
    text = json.dumps(result, indent=2)
    print(text)
    if args.json:
        args.json.write_text(text + "\n")
    return 0 if ok else 1
