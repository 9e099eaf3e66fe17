"""CPU placement declared in the units (issue 14, part 3): CPUAffinity=, Nice=, CPUSchedulingPolicy= parsed with
one-line errors and applied by the supervisor to a real child, checked in /proc/<pid>/status and /proc/<pid>/stat."""

from __future__ import annotations

import os
import sys
import textwrap
from collections.abc import Iterator
from pathlib import Path

import pytest

from runtime import placement as pl
from runtime.placement import Placement, parse_cpu_list
from runtime.supervisor import Supervisor
from runtime.units import DEFAULT_UNITS_DIR, load_unit, load_units, parse_unit

CHILD = textwrap.dedent(
    """
    import os, time
    from runtime import sdnotify
    sdnotify.ready("placed pid %d" % os.getpid())
    time.sleep(60)
    """
)


def unit_text(service: str) -> str:
    return f"[Unit]\nDescription=placed\n[Service]\nType=simple\nExecStart=/bin/true\n{service}\n"


def test_parse_cpu_lists() -> None:
    assert parse_cpu_list("0") == (0,)
    assert parse_cpu_list("1 0") == (0, 1)
    assert parse_cpu_list("0,2-4") == (0, 2, 3, 4)
    for bad in ("", "x", "3-1", "-1", "0-", "99999"):
        with pytest.raises(ValueError, match="CPUAffinity=") as err:
            parse_cpu_list(bad)
        assert "\n" not in str(err.value)


def test_unit_placement_keys() -> None:
    u = parse_unit(unit_text("CPUAffinity=1\nCPUAffinity=0\nNice=10\nCPUSchedulingPolicy=rr"), "a.service")
    assert u.placement == Placement(cpus=(0, 1), nice=10, policy="rr", priority=1)  # rr gets priority 1
    u = parse_unit(unit_text("CPUAffinity=1\nCPUAffinity=\nCPUAffinity=0"), "a.service")
    assert u.placement.cpus == (0,)  # an empty assignment resets the list, as in systemd
    u = parse_unit(unit_text("CPUSchedulingPolicy=fifo\nCPUSchedulingPriority=20"), "a.service")
    assert u.placement.policy == "fifo" and u.placement.priority == 20
    assert parse_unit(unit_text(""), "a.service").placement.empty()


@pytest.mark.parametrize(
    ("line", "message"),
    [
        ("CPUAffinity=one", "CPUAffinity='one': 'one' is not a CPU index or range"),
        ("Nice=20", "Nice='20' is not an integer between -20 and 19"),
        ("Nice=high", "Nice='high' is not an integer between -20 and 19"),
        ("CPUSchedulingPolicy=deadline", "CPUSchedulingPolicy='deadline' is not one of other, batch, idle, fifo, rr"),
        ("CPUSchedulingPriority=100", "CPUSchedulingPriority='100' is not an integer between 1 and 99"),
        ("CPUSchedulingPriority=5", "CPUSchedulingPriority=5 needs CPUSchedulingPolicy=fifo or rr, got none"),
    ],
)
def test_bad_placement_values_are_one_line_errors(line: str, message: str) -> None:
    with pytest.raises(ValueError) as err:
        parse_unit(unit_text(line), "bad.service")
    text = str(err.value)
    assert text.startswith("bad.service: ") and message in text and "\n" not in text


def test_shipped_units_place_planner_and_guidance_apart_and_the_recorder_low() -> None:
    guidance = load_unit(DEFAULT_UNITS_DIR, "mimir-slow-guidance.service").placement
    planner = load_unit(DEFAULT_UNITS_DIR, "mimir-fast-planner.service").placement
    recorder = load_unit(DEFAULT_UNITS_DIR, "mimir-recorder.service").placement
    assert guidance.cpus and planner.cpus and not set(guidance.cpus) & set(planner.cpus)
    assert guidance.policy == planner.policy == "rr" and guidance.priority and planner.priority
    assert recorder.nice == 10 and recorder.cpus is None


def test_not_permitted_is_a_warning_and_the_rest_applies(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    calls: list[str] = []

    def refuse(pid: int, policy: int, param: os.sched_param) -> None:
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(pl.os, "sched_setscheduler", refuse)
    monkeypatch.setattr(pl.os, "sched_setaffinity", lambda pid, cpus: calls.append(f"affinity {sorted(cpus)}"))
    monkeypatch.setattr(pl.os, "setpriority", lambda which, pid, nice: calls.append(f"nice {nice}"))
    warnings = pl.apply(Placement(cpus=(0,), nice=5, policy="fifo", priority=10))
    assert calls == ["affinity [0]", "nice 5"]
    assert len(warnings) == 1 and "CPUSchedulingPolicy=fifo (priority 10) not permitted" in warnings[0]
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"mimir placement: warning: {warnings[0]}"]


def test_cpus_the_machine_lacks_are_a_warning(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(pl.os, "sched_setaffinity", lambda pid, cpus: pytest.fail("must not be called"))
    warnings = pl.apply(Placement(cpus=(4000,)), warn=False)
    assert len(warnings) == 1 and "no such CPU on this machine" in warnings[0]


def proc_status(pid: int) -> dict[str, str]:
    with open(f"/proc/{pid}/status") as f:
        return dict(line.rstrip("\n").split(":\t", 1) for line in f if ":\t" in line)


def proc_nice(pid: int) -> int:
    with open(f"/proc/{pid}/stat") as f:
        return int(f.read().rsplit(")", 1)[1].split()[16])  # field 19 of stat(5), counted after the comm


@pytest.fixture
def placed_units(tmp_path: Path) -> Iterator[tuple[Path, Path]]:
    units = tmp_path / "units"
    units.mkdir()
    script = tmp_path / "child.py"
    script.write_text(CHILD)
    yield units, script


def test_supervisor_applies_placement_to_a_real_child(placed_units: tuple[Path, Path], tmp_path: Path) -> None:
    units, script = placed_units
    cpu = max(os.sched_getaffinity(0))
    (units / "placed.service").write_text(
        f"[Service]\nType=notify\nExecStart={sys.executable} {script}\nTimeoutStartSec=20\nTimeoutStopSec=3\n"
        f"CPUAffinity={cpu}\nNice=7\nCPUSchedulingPolicy=batch\n"
    )
    sup = Supervisor(load_units(units, ["placed.service"]), tmp_path / "run", tick_s=0.01)
    try:
        assert sup.start(timeout=30), sup.status_lines()
        pid = sup.pids()["placed.service"]
        status = proc_status(pid)
        assert status["Cpus_allowed_list"] == str(cpu)
        assert proc_nice(pid) == 7
        assert os.sched_getscheduler(pid) == os.SCHED_BATCH
        assert status["Name"].startswith("python")  # the wrapper exec'd the service in place: same pid
        assert [e.detail for e in sup.events(kind="placement")] == [
            f"CPUAffinity={cpu} Nice=7 CPUSchedulingPolicy=batch"
        ]
    finally:
        sup.close(timeout=10)
    assert sup.pids() == {}


def test_placement_wrapper_refuses_bad_arguments(tmp_path: Path) -> None:
    import subprocess

    out = subprocess.run(
        [sys.executable, "-m", "runtime.placement", "--nice", "42", "--", "/bin/true"],
        capture_output=True,
        text=True,
        timeout=30,
    )
    assert out.returncode == 2
    assert out.stderr.strip() == "mimir placement: Nice='42' is not an integer between -20 and 19"


# -- the fallback when the real-time policy is not permitted (issue 26) ---------------------------------------
def test_without_permission_neither_pinning_nor_policy_is_applied() -> None:
    asked = {"planner": Placement(cpus=(1,), policy="rr", priority=10),
             "guidance": Placement(cpus=(0,), nice=-2, policy="fifo", priority=5),
             "recorder": Placement(nice=10), "pinned": Placement(cpus=(0,))}
    out, warning = pl.without_unpermitted_realtime(asked, permitted=False)
    assert out["planner"] == Placement()
    assert out["guidance"] == Placement(nice=-2)  # Nice= still applies (and warns on its own if refused)
    assert out["recorder"] == asked["recorder"] and out["pinned"] == asked["pinned"]  # asked for no RT policy
    assert warning is not None and "\n" not in warning
    assert "guidance, planner" in warning and "CAP_SYS_NICE" in warning and "as root" in warning
    assert "priority 10" in warning and "LimitRTPRIO" in warning
    assert pl.without_unpermitted_realtime(asked, permitted=True) == (asked, None)
    no_rt = {"recorder": Placement(nice=10)}
    assert pl.without_unpermitted_realtime(no_rt) == (no_rt, None)  # nothing asked: nothing probed


def test_realtime_probe_leaves_the_caller_alone() -> None:
    before = os.sched_getscheduler(0)
    assert isinstance(pl.realtime_permitted(10), bool)
    assert os.sched_getscheduler(0) == before


UNPRIVILEGED = textwrap.dedent(
    """
    import json, os, sys, time
    from pathlib import Path
    from runtime import placement as pl
    from runtime.supervisor import Supervisor
    from runtime.units import load_units
    units_dir, run_dir = sys.argv[1], sys.argv[2]
    os.setgroups([]); os.setgid(65534); os.setuid(65534)  # from here on: user nobody, no capabilities
    units = load_units(Path(units_dir), ["placed.service"])
    sup = Supervisor(units, Path(run_dir) / "run", tick_s=0.01)
    try:
        ok = sup.start(timeout=30)
        if not ok:
            log = Path(run_dir) / "run" / "logs" / "placed.service.log"
            sys.exit(" | ".join(sup.status_lines()) + " | " + (log.read_text() if log.exists() else "no log"))
        pid = sup.pids()["placed.service"]
        cpus = sorted(os.sched_getaffinity(pid))
        print(json.dumps({"uid": os.getuid(), "ok": ok, "permitted": pl.realtime_permitted(10),
                          "policy": os.sched_getscheduler(pid), "cpus": cpus,
                          "all_cpus": sorted(os.sched_getaffinity(0)),
                          "warning": sup.placement_warning,
                          "events": [e.detail for e in sup.events(kind="placement")]}))
    finally:
        sup.close(timeout=10)
    """
)


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to drop to an unprivileged uid")
def test_an_unprivileged_launch_gets_the_unpinned_behaviour(tmp_path: Path) -> None:
    """As user nobody: the unit asks CPUAffinity= and CPUSchedulingPolicy=rr; the supervisor applies neither
    (not the pinning alone) and says so in one line; as root both would apply."""
    import json
    import shutil
    import subprocess
    import tempfile

    shared = Path(tempfile.mkdtemp(prefix="mimir-unpriv-", dir="/tmp"))  # tmp_path's parents are root-only
    try:
        os.chmod(shared, 0o777)
        (shared / "units").mkdir()
        os.chmod(shared / "units", 0o755)
        cpu = max(os.sched_getaffinity(0))
        # /bin/sleep: user nobody cannot exec this venv's interpreter (it lives under root's 0700 home), and with
        # the fallback there is no placement wrapper to run either
        (shared / "units" / "placed.service").write_text(
            "[Service]\nType=simple\nExecStart=/bin/sleep 60\nTimeoutStopSec=3\n"
            f"CPUAffinity={cpu}\nCPUSchedulingPolicy=rr\nCPUSchedulingPriority=10\n")
        repo = Path(__file__).resolve().parents[1]
        out = subprocess.run([sys.executable, "-c", UNPRIVILEGED, str(shared / "units"), str(shared)],
                             capture_output=True, text=True, timeout=90, cwd=repo,
                             env={**os.environ, "PYTHONPATH": str(repo), "HOME": str(shared)})
        assert out.returncode == 0, out.stderr[-3000:]
        report = json.loads(out.stdout.strip().splitlines()[-1])
        assert report["uid"] == 65534 and report["ok"] and report["permitted"] is False
        assert report["policy"] == os.SCHED_OTHER
        assert report["cpus"] == report["all_cpus"]  # not pinned
        assert report["events"] == []  # nothing left to apply
        lines = [ln for ln in out.stderr.splitlines() if "not permitted" in ln]
        assert len(lines) == 1 and lines[0] == report["warning"] and "CAP_SYS_NICE" in lines[0]
    finally:
        shutil.rmtree(shared, ignore_errors=True)


def test_bench_launcher_variant_is_what_the_launcher_applies(monkeypatch: pytest.MonkeyPatch) -> None:
    from mimir.bench import placement_variants as pv

    monkeypatch.setattr(pl, "realtime_permitted", lambda priority=1: True)
    assert pv.variant_placements("launcher") == pv.unit_placements()
    monkeypatch.setattr(pl, "realtime_permitted", lambda priority=1: False)
    assert set(pv.variant_placements("launcher").values()) == {Placement()}  # the units' roles ask only cpus+RR
    with pytest.raises(ValueError, match="launcher"):
        pv.variant_placements("bogus")
