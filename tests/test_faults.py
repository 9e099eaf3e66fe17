"""Process faults in realtime mode under the launcher's Supervisor (issue "Reliability and security", item 1).

The shipped units of the `vehicle` profile (recorder, slow guidance, fast planner) run with stand-in models on
a free loopback port range; this test process plays the world: it publishes `mimir.frame_source` frames at
8 Hz, records every plan it receives (frame, guidance mode, receive time) and watches the liveliness tokens.
One stack serves the whole module; every test first waits until guidance is fresh again, injects one fault
by PID and then reads the timeline from the plans and the supervisor's events. Each test prints its timeline
(pytest -s) and appends it to $MIMIR_FAULT_REPORT when that is set (docs/reliability.md quotes the numbers).
"""

from __future__ import annotations

import json
import os
import random
import signal
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from mimir.standins import synthetic_frame
from runtime.node import Node
from runtime.profiles import resolve_profile, units_for_profile
from runtime.recording_read import iter_messages, recover
from runtime.supervisor import Event, Supervisor
from runtime.transport import LocalNetwork
from runtime.units import DEFAULT_UNITS_DIR
from schemas.messages import ModuleStats, Plan
from schemas.service_table import stats_key
from tests.procs import alive, free_base_port

RATE_HZ = 8.0
PERIOD_S = 1.0 / RATE_HZ
GUIDANCE = "mimir-slow-guidance.service"
PLANNER = "mimir-fast-planner.service"
RECORDER = "mimir-recorder.service"
MAX_AGE_FRAMES = 3  # the planner's default


@dataclass
class PlanRow:
    frame: int
    mode: str
    guidance_frame: int
    age_frames: int
    wall: float
    e2e_ms: float


@dataclass
class World:
    """The test process as the world node: publishes frames at RATE_HZ, collects plans and liveliness."""

    port: int
    plans: dict[int, PlanRow] = field(default_factory=dict)
    published: dict[int, float] = field(default_factory=dict)  # frame -> wall time of publish
    peers: list[tuple[float, str, bool]] = field(default_factory=list)
    planner_stats: list[tuple[float, ModuleStats]] = field(default_factory=list)  # (wall, the planner's own)
    lock: threading.Lock = field(default_factory=threading.Lock)
    stop: threading.Event = field(default_factory=threading.Event)

    def __post_init__(self) -> None:
        self.node = Node("world", network=LocalNetwork(base_port=self.port), stats_period_s=0)
        self.node.subscribe("plan", self._on_plan, depth=512)
        self.node.watch_peers(self._on_peer)
        self.node.subscribe("stats/*", self._on_stats, depth=64, key_expr=stats_key(self.node.namespace, "*"))
        self._thread: threading.Thread | None = None

    def _on_plan(self, msg: Plan) -> None:
        with self.lock:
            self.plans[msg.frame_id] = PlanRow(
                msg.frame_id, msg.guidance_mode, msg.guidance_frame, msg.guidance_age_frames, time.time(),
                msg.e2e_latency_ms,
            )

    def _on_stats(self, msg: ModuleStats) -> None:
        if msg.node == "fast_planner":
            with self.lock:
                self.planner_stats.append((time.time(), msg))

    def planner_dropped(self, since: float, until: float) -> int:
        """Frames the planner counted as dropped (skipped by its newest-only ring) between two wall times, from
        its statistics (published once a second): the last report before `since` to the first after `until`."""
        with self.lock:
            reports = list(self.planner_stats)
        before = [s.frames_dropped for t, s in reports if t <= since] or [0]  # the counter starts at 0
        after = [s.frames_dropped for t, s in reports if t >= until]
        assert after, "no planner statistics after the window"
        return after[0] - before[-1]

    def _on_peer(self, name: str, is_alive: bool) -> None:
        with self.lock:
            self.peers.append((time.time(), name, is_alive))

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="world:frames", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        pub = self.node.publisher("sensors/frame")
        t0 = time.monotonic()
        n = 0
        while not self.stop.is_set():
            with self.lock:
                self.published[n] = time.time()
            pub.put(synthetic_frame(n, PERIOD_S))
            n += 1
            self.stop.wait(max(0.0, t0 + n * PERIOD_S - time.monotonic()))

    @property
    def last_frame(self) -> int:
        with self.lock:
            return max(self.published, default=-1)

    def rows(self, lo: int, hi: int) -> list[PlanRow]:
        with self.lock:
            return [self.plans[n] for n in range(lo, hi + 1) if n in self.plans]

    def wait_fresh(self, timeout_s: float, after_frame: int = -1, count: int = 3) -> int | None:
        """Wait until `count` plans with mode fresh arrived for frames after `after_frame`; the first such frame."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            with self.lock:
                fresh = sorted(n for n, r in self.plans.items() if n > after_frame and r.mode == "fresh")
            if len(fresh) >= count:
                return fresh[0]
            time.sleep(0.05)
        return None

    def close(self) -> None:
        self.stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        self.node.close()


@dataclass
class Stack:
    sup: Supervisor
    world: World
    run_dir: Path

    def pid(self, unit: str) -> int:
        return self.sup.pids()[unit]

    def events_since(self, unit: str, wall: float) -> list[Event]:
        return [e for e in self.sup.events(unit=unit) if e.wall >= wall and e.kind != "status"]

    def ready(self, timeout_s: float = 60.0) -> None:
        """Every unit active and guidance fresh again."""
        assert self.sup.wait_for(
            lambda: all(s.active_state == "active" for s in self.sup.status()), timeout_s
        ), "\n".join(self.sup.status_lines())
        assert self.world.wait_fresh(timeout_s, self.world.last_frame) is not None, "guidance never fresh"


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    tmp = tmp_path_factory.mktemp("faults")
    port = free_base_port()
    profile = tmp / "faults.toml"
    profile.write_text(
        f'units = ["{RECORDER}", "{GUIDANCE}", "{PLANNER}"]\n'
        f'[env]\nMIMIR_ZENOH_BASE_PORT = "{port}"\n'
        f'[unit."{GUIDANCE}"]\nargs = ["--model-factory", "mimir.standins:make_guidance", '
        '"--log-level", "WARNING"]\n'
        f'[unit."{PLANNER}"]\nargs = ["--model-factory", "mimir.standins:make_planner", '
        '"--log-level", "WARNING"]\n'
        f'[unit."{RECORDER}"]\nargs = ["--no-viz", "--log-level", "WARNING"]\n'
    )
    units = units_for_profile(resolve_profile(str(profile)), DEFAULT_UNITS_DIR)
    sup = Supervisor(units, tmp / "run")
    world = None
    try:
        assert sup.start(timeout=150), "\n".join(sup.status_lines())
        world = World(port)
        world.start()
        yield Stack(sup, world, tmp / "run")
    finally:
        started = {e.pid for e in sup.events(kind="start") if e.pid}
        if world is not None:
            world.close()
        sup.close(timeout=30)
        left = [pid for pid in started if alive(pid)]
        assert left == [], f"processes left running: {left}"


def report(name: str, data: dict[str, object]) -> None:
    line = json.dumps({"fault": name, **data})
    print(line)
    path = os.environ.get("MIMIR_FAULT_REPORT")
    if path:
        with open(path, "a") as f:
            f.write(line + "\n")


def first(events: list[Event], kind: str) -> Event:
    found = [e for e in events if e.kind == kind]
    assert found, f"no {kind!r} event in {[(e.kind, e.detail) for e in events]}"
    return found[0]


def kill_guidance_and_check(stack: Stack, name: str, wait_frames: int = 2) -> dict[str, object]:
    """SIGKILL guidance right after a frame, then check the planner's modes frame by frame until fresh again."""
    world = stack.world
    stack.ready()
    target = world.last_frame + wait_frames
    while world.last_frame < target:
        time.sleep(0.005)
    pid = stack.pid(GUIDANCE)
    t_kill = time.time()
    kill_frame = world.last_frame
    os.kill(pid, signal.SIGKILL)
    back = world.wait_fresh(40.0, kill_frame)
    assert back is not None, "guidance did not come back: " + "\n".join(stack.sup.status_lines())
    time.sleep(3 * PERIOD_S)
    t_window_end = time.time()
    time.sleep(1.5)  # the planner's next statistics report, which counts the window's drops
    ev = stack.events_since(GUIDANCE, t_kill)
    exit_ev, restart_ev = first(ev, "exit"), first(ev, "restart")
    ready_ev = first(ev, "ready")
    assert "SIGKILL" in exit_ev.detail and "result=signal" in exit_ev.detail
    rows = world.rows(kill_frame - 4, back)
    frames = [r.frame for r in rows]
    missing = sorted(set(range(kill_frame - 4, back + 1)) - set(frames))
    # every frame gets a plan or is a counted drop: on an overloaded machine (load >> cores) the planner's
    # newest-only ring may skip a frame, and then its own statistics say so (never a silent loss)
    dropped = world.planner_dropped(world.published[kill_frame - 4] - 0.1, t_window_end)
    assert len(missing) <= dropped, f"frames without a plan: {missing}, dropped by the planner: {dropped}"
    # The last guidance the planner had: the newest fresh frame at or before the kill.
    last_g = max(r.guidance_frame for r in rows if r.frame <= kill_frame + 1 and r.mode == "fresh")
    outage = [r for r in rows if last_g < r.frame < back]
    for r in outage:
        if r.guidance_frame > last_g:  # the restarted guidance's first goal arrived after its own frame was planned
            assert r.mode in ("dac", "linear") and r.age_frames == r.frame - r.guidance_frame, (r, last_g)
            continue
        if r.frame - last_g <= MAX_AGE_FRAMES:
            assert r.mode in ("dac", "linear"), (r, last_g)
            assert r.guidance_frame == last_g and r.age_frames == r.frame - last_g
        else:
            assert r.mode == "none", (r, last_g)
    modes = [r.mode for r in outage]
    assert "none" in modes, "the outage outlasted max_age, so the planner must have run goal-free"
    t_back = world.plans[back].wall
    deletes = [t for t, n, a in world.peers if n == "slow_guidance" and not a and t >= t_kill]
    timeline = {
        "kill_frame": kill_frame,
        "last_guidance_frame": last_g,
        "frames_extrapolated": sum(m != "none" for m in modes),
        "frames_goal_free": modes.count("none"),
        "frames_without_fresh": len(outage),
        "first_fresh_frame": back,
        "frames_missing_plan": len(missing),
        "frames_dropped_by_planner": dropped,
        "liveliness_delete_s": round(deletes[0] - t_kill, 3) if deletes else None,
        "exit_event_s": round(exit_ev.wall - t_kill, 3),
        "restart_event_s": round(restart_ev.wall - t_kill, 3),
        "ready_event_s": round(ready_ev.wall - t_kill, 3),
        "recover_s": round(t_back - t_kill, 3),
    }
    report(name, timeline)
    return timeline


def test_a_sigkill_guidance_planner_degrades_then_recovers(stack: Stack) -> None:
    t = kill_guidance_and_check(stack, "sigkill_guidance")
    assert t["liveliness_delete_s"] is not None and t["liveliness_delete_s"] < 1.0  # kernel closes the socket
    assert t["exit_event_s"] < 1.0
    assert t["frames_extrapolated"] <= MAX_AGE_FRAMES


def test_b_sigstop_guidance_watchdog_kills_and_restarts(stack: Stack) -> None:
    """A hung guidance: liveliness DELETE after the zenoh lease (2 s), the watchdog (WatchdogSec=5) aborts it."""
    world = stack.world
    stack.ready()
    unit = next(u for u in stack.sup.status() if u.name == GUIDANCE)
    watchdog_s = next(r for r in units_for_profile(resolve_profile("vehicle")) if r.name == GUIDANCE).watchdog_s
    pid = unit.pid
    assert pid
    t_stop = time.time()
    stop_frame = world.last_frame
    os.kill(pid, signal.SIGSTOP)
    try:
        back = world.wait_fresh(45.0, stop_frame)
    finally:
        if alive(pid):
            os.kill(pid, signal.SIGCONT)
    assert back is not None, "guidance did not come back: " + "\n".join(stack.sup.status_lines())
    ev = stack.events_since(GUIDANCE, t_stop)
    wd, exit_ev, ready_ev = first(ev, "watchdog"), first(ev, "exit"), first(ev, "ready")
    assert "result=watchdog" in exit_ev.detail, exit_ev
    deletes = [t for t, n, a in world.peers if n == "slow_guidance" and not a and t >= t_stop]
    assert deletes, "the planner side never saw the liveliness DELETE"
    log = (stack.run_dir / "logs" / f"{PLANNER}.log").read_text()
    assert "guidance died (liveliness token deleted)" in log
    rows = world.rows(stop_frame + 1, back - 1)
    timeline = {
        "stop_frame": stop_frame,
        "watchdog_s": watchdog_s,
        "liveliness_delete_s": round(deletes[0] - t_stop, 3),
        "watchdog_event_s": round(wd.wall - t_stop, 3),
        "exit_event_s": round(exit_ev.wall - t_stop, 3),
        "exit": exit_ev.detail,
        "ready_event_s": round(ready_ev.wall - t_stop, 3),
        "frames_without_fresh": len(rows),
        "frames_goal_free": sum(r.mode == "none" for r in rows),
        "frames_missing_plan": (back - 1 - stop_frame) - len(rows),
        "recover_s": round(world.plans[back].wall - t_stop, 3),
    }
    report("sigstop_guidance", timeline)
    assert 1.0 < timeline["liveliness_delete_s"] < 4.0  # lease 2 s
    # pings go out every WatchdogSec/2, so the deadline passes between WatchdogSec/2 and WatchdogSec after the stop
    assert watchdog_s / 2 - 0.5 < timeline["watchdog_event_s"] < watchdog_s + 1.5
    # systemd sends SIGCONT after the watchdog signal, so a stopped process dies at once, not after
    # TimeoutAbortSec/TimeoutStopSec (10 s) with SIGKILL.
    assert timeline["exit_event_s"] - timeline["watchdog_event_s"] < 2.0, timeline
    assert timeline["frames_missing_plan"] <= max(1, len(rows) // 20)


def test_c_sigkill_planner_is_restarted(stack: Stack) -> None:
    """The planner dies: no plans until its restart (the world keeps following/brakes: test_plan_follower_*)."""
    world = stack.world
    stack.ready()
    pid = stack.pid(PLANNER)
    t_kill = time.time()
    kill_frame = world.last_frame
    os.kill(pid, signal.SIGKILL)
    deadline = time.monotonic() + 40
    first_plan = None
    while time.monotonic() < deadline and first_plan is None:
        with world.lock:
            after = [r for n, r in world.plans.items() if n > kill_frame + 1]
        first_plan = min(after, key=lambda r: r.frame) if after else None
        time.sleep(0.05)
    assert first_plan is not None, "\n".join(stack.sup.status_lines())
    back = world.wait_fresh(20.0, kill_frame)
    assert back is not None
    ev = stack.events_since(PLANNER, t_kill)
    exit_ev, ready_ev = first(ev, "exit"), first(ev, "ready")
    timeline = {
        "kill_frame": kill_frame,
        "exit_event_s": round(exit_ev.wall - t_kill, 3),
        "ready_event_s": round(ready_ev.wall - t_kill, 3),
        "first_plan_frame": first_plan.frame,
        "first_plan_mode": first_plan.mode,
        "frames_without_plan": first_plan.frame - kill_frame - 1,
        "first_plan_s": round(first_plan.wall - t_kill, 3),
        "first_fresh_s": round(world.plans[back].wall - t_kill, 3),
    }
    # the guidance process was untouched: no guidance exit in that window
    assert not [e for e in stack.events_since(GUIDANCE, t_kill) if e.kind == "exit"]
    report("sigkill_planner", timeline)
    assert timeline["exit_event_s"] < 1.0


def test_d_sigkill_recorder_recovers_every_written_frame(stack: Stack) -> None:
    world = stack.world
    stack.ready()
    rec_dir = stack.run_dir / "state" / "mimir" / "recordings"
    before = set(rec_dir.glob("*.mcap"))
    assert len(before) == 1
    crashed = next(iter(before))
    time.sleep(2.0)
    t_kill = time.time()
    with world.lock:
        published = {n: t for n, t in world.published.items()}
    os.kill(stack.pid(RECORDER), signal.SIGKILL)
    # The restarted recorder must not fail on the file its killed predecessor left (Restart=on-failure).
    assert stack.sup.wait_for(lambda: bool(first_ready(stack, t_kill)), 40), "\n".join(stack.sup.status_lines())
    out = stack.run_dir / "recovered.mcap"
    rep = recover(crashed, out)
    assert rep["truncated"]
    frames = sorted(
        _frame_id(data)
        for topic, _log, _pub, data in iter_messages(out)
        if topic.endswith("/sensors/frame")
    )
    assert frames, rep
    sent = sorted(n for n, t in published.items() if t < t_kill - 0.05)
    assert frames == list(range(frames[0], frames[-1] + 1)), "recovered frames are a gap-free prefix"
    lost = [n for n in sent if n > frames[-1]]
    first_sent = frames[0]
    share = len(frames) / len([n for n in sent if n >= first_sent])
    timeline = {
        "frames_sent_before_kill": len([n for n in sent if n >= first_sent]),
        "frames_recovered": len(frames),
        "frames_lost_tail": len(lost),
        "lost_tail_s": round(len(lost) * PERIOD_S, 3),
        "recovered_share": round(share, 4),
        "messages_recovered": rep["messages"],
        "per_topic": rep["per_topic"],
        "restarted_ready_s": round(first_ready(stack, t_kill)[0].wall - t_kill, 3),
    }
    timeline["wal_messages"] = rep["wal_messages"]
    report("sigkill_recorder", timeline)
    # the write-ahead side file holds the open chunk: only what was still in flight to the writer may be lost
    assert rep["wal_gap"] == 0, timeline  # (wal_messages may be 0 when the kill follows a chunk flush)
    assert len(lost) <= 1, timeline


def first_ready(stack: Stack, wall: float) -> list[Event]:
    return [e for e in stack.events_since(RECORDER, wall) if e.kind == "ready"]


def _frame_id(payload: bytes) -> int:
    import msgpack

    return int(msgpack.unpackb(payload, raw=False)["frame_id"])


@pytest.mark.slow
def test_e_sigkill_guidance_at_a_random_frame(stack: Stack) -> None:
    seed = time.time_ns() % 1_000_000
    print(f"random kill seed {seed}")
    wait = random.Random(seed).randint(1, 24)
    t = kill_guidance_and_check(stack, f"sigkill_guidance_random(seed={seed}, wait={wait})", wait_frames=wait)
    assert t["frames_extrapolated"] <= MAX_AGE_FRAMES
