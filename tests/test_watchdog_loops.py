"""Watchdogs that watch the loop, not the process (issue 26): a service whose main loop stops while the process
lives on (its watchdog thread, zenoh, signal handling all running) stops pinging, and the supervisor kills and
restarts it. The freeze is the fault hook of runtime.sdnotify ($MIMIR_FAULT_HOOKS=1, then SIGUSR2): every
Progress loop of the process blocks at its next beat."""

from __future__ import annotations

import dataclasses
import os
import signal
import time
from pathlib import Path

import pytest

from runtime import sdnotify
from runtime.profiles import resolve_profile, units_for_profile
from runtime.supervisor import Supervisor
from runtime.units import DEFAULT_UNITS_DIR
from tests.procs import free_base_port

WORLD, PLANNER, RECORDER = "mimir-world.service", "mimir-fast-planner.service", "mimir-recorder.service"
WATCHDOG_S = 3.0  # shorter than the units' 5-15 s, so the test is quick


def _state(pid: int) -> str:
    with open(f"/proc/{pid}/stat") as f:
        return f.read().rsplit(")", 1)[1].split()[0]


def test_progress_moves_only_with_beats_or_within_busy() -> None:
    p = sdnotify.Progress("loop")
    assert not p.moved()
    p.beat()
    assert p.moved() and not p.moved()  # "since the last ping": the mark advances with each question
    with p.busy(60.0):
        assert p.moved() and p.moved()
    assert p.moved()  # the end of the work is a beat
    with p.busy(0.0):
        assert not p.moved()  # work past its limit is a stuck loop
    q = sdnotify.Progress("other")
    p.beat()
    assert not sdnotify.all_moved([p, q]) and not p.moved()  # every loop was asked


def test_a_frozen_loop_is_restarted_by_the_watchdog(tmp_path: Path) -> None:
    port = free_base_port()
    profile = tmp_path / "freeze.toml"
    profile.write_text(
        f'units = ["{RECORDER}", "{PLANNER}", "{WORLD}"]\n'
        f'[env]\nMIMIR_ZENOH_BASE_PORT = "{port}"\n{sdnotify.FAULT_HOOKS_ENV} = "1"\n'
        f'[unit."{PLANNER}"]\nargs = ["--model-factory", "mimir.standins:make_planner", "--log-level", "WARNING"]\n'
        f'[unit."{RECORDER}"]\nargs = ["--no-viz", "--log-level", "WARNING"]\n'
        f'[unit."{WORLD}"]\nargs = ["--episodes", "50", "--duration", "5", "--no-score", "--linger", '
        '"--log-level", "WARNING"]\n'
    )
    units = [dataclasses.replace(u, watchdog_s=WATCHDOG_S, timeout_abort_s=3.0)
             for u in units_for_profile(resolve_profile(str(profile)), DEFAULT_UNITS_DIR)]
    with Supervisor(units, tmp_path / "run") as sup:
        assert sup.start(timeout=150), "\n".join(sup.status_lines())
        time.sleep(2 * WATCHDOG_S)  # healthy loops keep pinging: nothing restarts
        assert all(s.restarts == 0 for s in sup.status()), sup.status_lines()
        for unit in (WORLD, RECORDER, PLANNER):
            pid = sup.pids()[unit]
            frozen_at = time.time()
            os.kill(pid, signal.SIGUSR2)
            time.sleep(0.5)
            assert _state(pid) in "RSD", f"{unit}: the process itself must keep running"
            assert sup.wait_for(lambda u=unit, p=pid: sup.restart_count(u) >= 1 and sup.pids().get(u) not in
                                (None, p) and any(s.name == u and s.active_state == "active" for s in sup.status()),
                                90), "\n".join(sup.status_lines())
            watchdog = [e for e in sup.events(unit=unit, kind="watchdog") if e.wall >= frozen_at]
            exits = [e for e in sup.events(unit=unit, kind="exit") if e.wall >= frozen_at]
            assert watchdog and exits and "result=watchdog" in exits[0].detail, [str(e) for e in sup.events(unit)]
        assert {u: sup.restart_count(u) for u in (WORLD, RECORDER, PLANNER)} == dict.fromkeys(
            (WORLD, RECORDER, PLANNER), 1)


@pytest.mark.parametrize("hooks", ["0", None])
def test_fault_hook_is_off_by_default(monkeypatch: pytest.MonkeyPatch, hooks: str | None) -> None:
    if hooks is None:
        monkeypatch.delenv(sdnotify.FAULT_HOOKS_ENV, raising=False)
    else:
        monkeypatch.setenv(sdnotify.FAULT_HOOKS_ENV, hooks)
    before = signal.getsignal(signal.SIGUSR2)
    assert sdnotify.install_fault_hooks() is False
    assert signal.getsignal(signal.SIGUSR2) is before
