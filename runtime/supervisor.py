"""The supervisor behind `mimir launch` (see runtime/launcher.py for what it does and how it differs from
systemd): dependency-ordered start, NOTIFY_SOCKET readiness and watchdog, restart policy with start limits,
ordered stop with SIGTERM then SIGKILL, one process group and one log file per unit, an event timeline."""


from __future__ import annotations

import array
import atexit
import contextlib
import dataclasses
import json
import math
import os
import re
import secrets
import selectors
import shlex
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
import weakref
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

from runtime.placement import without_unpermitted_realtime
from runtime.units import REPO_ROOT, Unit, start_order

# Exit by one of these signals counts as a clean exit (systemd.service(5), "Restart=").
CLEAN_SIGNALS = frozenset({signal.SIGHUP, signal.SIGINT, signal.SIGTERM, signal.SIGPIPE})
_INHERITED_VARS_TO_DROP = ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID", "LISTEN_FDS", "LISTEN_PID",
                           "LISTEN_FDNAMES", "INVOCATION_ID")


def start_process(argv: Sequence[str], log_path: Path, env: Mapping[str, str] | None = None,
                  mode: str = "w") -> subprocess.Popen:
    """Start `python argv...` from the repository in its own session (so `stop_process_groups` reaches its
    children), unbuffered, one OpenMP thread, output to `log_path`. The one way tools and tests start a
    process outside the Supervisor."""
    full_env = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1", **(env or {})}
    with open(log_path, mode + "b") as log:  # the child keeps its own descriptor
        return subprocess.Popen([sys.executable, *argv], cwd=REPO_ROOT, env=full_env, stdout=log,
                                stderr=subprocess.STDOUT, start_new_session=True)


def stop_process_groups(procs: Sequence[subprocess.Popen], timeout_s: float = 5.0) -> None:
    """SIGTERM every process group (processes started with start_new_session), then SIGKILL what is
    left after `timeout_s`; reap all. For tools and tests that start services without the Supervisor."""
    for p in procs:
        if p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGTERM)
    deadline = time.monotonic() + timeout_s
    for p in procs:
        try:
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(p.pid, signal.SIGKILL)
            p.wait(timeout=5.0)



@dataclass(frozen=True)
class Event:
    """One entry in the supervisor's timeline; `t` is seconds since the supervisor was created."""

    t: float
    wall: float
    unit: str
    kind: str  # start ready status exit restart watchdog start-timeout sigkill stop start-limit ...
    pid: int | None = None
    detail: str = ""


@dataclass(frozen=True)
class UnitStatus:
    """A snapshot of one unit for status tables and tests."""

    name: str
    active_state: str  # inactive | activating | active | deactivating | failed
    sub_state: str  # dead | start | running | stop-sigterm | stop-sigkill | stop-watchdog | auto-restart | failed
    pid: int | None
    restarts: int
    result: str  # success | exit-code | signal | timeout | watchdog | start-limit-hit | dependency | resources
    last_status: str
    exit_code: int | None

    def line(self) -> str:
        """One status line: name, state, pid, restarts, result, last STATUS=."""
        pid = str(self.pid) if self.pid else "-"
        state = f"{self.active_state} ({self.sub_state})"
        return (f"{self.name:<30} {state:<26} pid {pid:>7}  restarts {self.restarts:<3} "
                f"{self.result:<15} {self.last_status}").rstrip()


@dataclass
class _Run:
    """Mutable per-unit state, touched only under the supervisor lock."""

    unit: Unit
    sock: socket.socket
    address: str
    log_path: Path
    active: str = "inactive"
    sub: str = "dead"
    job: str | None = None  # "start" | "stop"
    proc: subprocess.Popen[bytes] | None = None
    log: IO[bytes] | None = None
    restarts: int = 0
    starts: deque[float] = field(default_factory=deque)
    result: str = "success"
    last_status: str = ""
    exit_code: int | None = None
    killed_by: str | None = None  # "watchdog" | "timeout" | "stop"
    sigkilled: bool = False
    watchdog_s: float = 0.0
    watchdog_deadline: float = math.inf
    start_deadline: float = math.inf
    kill_deadline: float = math.inf
    kill_sent: float = 0.0
    restart_at: float = math.inf
    watchdog_pings: int = 0


_SETPRIV = shutil.which("setpriv")  # util-linux; optional
def _placement_fallback(units: list[Unit]) -> tuple[list[Unit], str | None]:
    """The units with the placement this user may apply (runtime.placement.without_unpermitted_realtime),
    checked once per launch; the warning line, printed here, when something was dropped."""
    placements, warning = without_unpermitted_realtime({u.name: u.placement for u in units})
    if warning is not None:
        print(warning, file=sys.stderr, flush=True)
    return [dataclasses.replace(u, placement=placements[u.name]) for u in units], warning


def _runtime_root(run_dir: Path) -> tuple[Path, bool]:
    """The runtime root (%t) of a run: run_dir/runtime, or, when that is too long for unix socket paths
    (sun_path is 108 bytes), a fresh 0700 directory in the temp dir that run_dir/runtime links to.
    Returns (root, made_here)."""
    runtime = run_dir / "runtime"
    if len(os.fsencode(os.path.abspath(runtime))) <= 64:  # room for /mimir/<node>.sock
        runtime.mkdir(parents=True, exist_ok=True)
        return runtime, False
    short = Path(tempfile.mkdtemp(prefix="mimir-rt-"))  # mode 0700
    with contextlib.suppress(OSError):
        if runtime.is_symlink() or not runtime.exists():
            runtime.unlink(missing_ok=True)
            runtime.symlink_to(short, target_is_directory=True)
    return short, True


_LIVE_SUPERVISORS: weakref.WeakSet[Supervisor] = weakref.WeakSet()


@atexit.register
def _kill_leftovers() -> None:
    """Last resort if a program exits without stop(): never leave unit process groups behind."""
    for supervisor in list(_LIVE_SUPERVISORS):
        supervisor._kill_all_now()


class Supervisor:
    """Run a set of units like systemd would; see the module docstring for the semantics.

    All process and socket work happens on one background thread; the public methods post jobs and
    wait (bounded) for the state they need. Use as a context manager or call close().
    """

    def __init__(
        self,
        units: Sequence[Unit],
        run_dir: Path | str,
        env_overrides: Mapping[str, str] | None = None,
        *,
        default_cwd: Path | str = REPO_ROOT,
        tick_s: float = 0.02,
    ) -> None:
        services = [u for u in units if u.kind == "service"]
        if not services:
            raise ValueError("no service units to supervise")
        names = [u.name for u in services]
        if len(set(names)) != len(names):
            raise ValueError("a unit is listed twice: " + ", ".join(sorted({n for n in names if names.count(n) > 1})))
        known = set(names)
        for u in services:
            for dep in u.requires + u.binds_to:
                if dep not in known and not dep.endswith(".target"):
                    raise ValueError(f"{u.name} requires {dep}, which is not among the units to launch")
        self.order = start_order(services)
        services, self.placement_warning = _placement_fallback(services)
        self.run_dir = Path(run_dir)
        self.default_cwd = Path(default_cwd)
        self.env_overrides = dict(env_overrides or {})
        self.tick_s = tick_s
        for sub in ("logs", "state", "cache"):
            (self.run_dir / sub).mkdir(parents=True, exist_ok=True)
        self.runtime_root, self._own_runtime = _runtime_root(self.run_dir)  # %t: where unit sockets live
        self._t0 = time.monotonic()
        self._lock = threading.RLock()
        self._changed = threading.Condition(self._lock)
        self._events: deque[Event] = deque(maxlen=20000)
        self._events_file = open(self.run_dir / "events.jsonl", "a", encoding="utf-8")  # noqa: SIM115
        self._selector = selectors.DefaultSelector()
        self._runs: dict[str, _Run] = {}
        token = secrets.token_hex(4)
        by_name = {u.name: u for u in services}
        for name in self.order:
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_PASSCRED, 1)
            sock.setblocking(False)
            address = f"@mimir-launch/{os.getpid()}/{token}/{name}"
            sock.bind("\0" + address[1:])
            self._selector.register(sock, selectors.EVENT_READ, name)
            self._runs[name] = _Run(unit=by_name[name], sock=sock, address=address,
                                    log_path=self.run_dir / "logs" / f"{name}.log")
        self._closing = False
        self._closed = False
        self._thread = threading.Thread(target=self._loop, name="mimir-supervisor", daemon=True)
        self._thread.start()
        _LIVE_SUPERVISORS.add(self)

    # ---- public API ------------------------------------------------------------------------------

    def start(self, names: Iterable[str] | None = None, *, wait: bool = True,
              timeout: float | None = None) -> bool:
        """Queue start jobs (dependency order is honoured); with wait, block until every job settled.

        A unit counts as settled once it is active (READY=1 for Type=notify) or has given up (failed /
        inactive after its restarts); returns True when every requested unit is active at the end.
        """
        targets = self._select(names)
        with self._lock:
            if self._closing:
                raise RuntimeError("supervisor is shutting down")
            for name in targets:
                run = self._runs[name]
                if run.active in ("inactive", "failed"):
                    run.job = "start"
                    if run.result == "start-limit-hit":
                        run.starts.clear()  # an explicit start acts as `systemctl reset-failed`
            self._changed.notify_all()
        if not wait:
            return False
        if timeout is None:
            finite = [self._runs[n].unit.timeout_start_s for n in targets
                      if math.isfinite(self._runs[n].unit.timeout_start_s)]
            timeout = sum(finite) + 10.0
        self.wait_for(lambda: self.is_settled(targets), timeout)
        with self._lock:
            return all(self._runs[n].active == "active" for n in targets)

    def is_settled(self, names: Iterable[str] | None = None) -> bool:
        """No start/stop job pending and every unit active, failed or inactive (not mid-(re)start)."""
        with self._lock:
            return all(self._runs[n].job is None and self._runs[n].active in ("active", "failed", "inactive")
                       for n in self._select(names))

    def stop(self, names: Iterable[str] | None = None, *, timeout: float | None = None) -> bool:
        """Stop units (and, first, whatever Requires=/BindsTo=/PartOf= them); reverse dependency order.

        Returns True if everything asked for reached inactive/failed within the timeout.
        """
        with self._lock:
            targets = self._stop_closure(self._select(names))
            for name in targets:
                self._runs[name].job = "stop"
            self._changed.notify_all()
        if timeout is None:
            timeout = sum(self._stop_budget(self._runs[n].unit) for n in targets) + 5.0
        return self.wait_for(lambda: all(self._runs[n].job is None for n in targets), timeout)

    def close(self, timeout: float | None = None) -> None:
        """Stop everything, then end the supervisor thread and release sockets (idempotent)."""
        if self._closed:
            return
        with self._lock:
            self._closing = True
        self.stop(timeout=timeout)
        self._kill_all_now()
        with self._lock:
            self._closed = True
            self._changed.notify_all()
        self._thread.join(timeout=5.0)
        for run in self._runs.values():
            with contextlib.suppress(Exception):
                self._selector.unregister(run.sock)
            run.sock.close()
            if run.log is not None:
                run.log.close()
                run.log = None
        self._selector.close()
        self._events_file.close()
        if self._own_runtime:  # a short private directory made for the sockets: nothing in it outlives the run
            shutil.rmtree(self.runtime_root, ignore_errors=True)
        _LIVE_SUPERVISORS.discard(self)

    def __enter__(self) -> Supervisor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def status(self) -> list[UnitStatus]:
        """One snapshot per unit, in start order."""
        with self._lock:
            return [
                UnitStatus(name=n, active_state=r.active, sub_state=r.sub,
                           pid=r.proc.pid if r.proc is not None else None, restarts=r.restarts,
                           result=r.result, last_status=r.last_status, exit_code=r.exit_code)
                for n, r in ((n, self._runs[n]) for n in self.order)
            ]

    def status_lines(self) -> list[str]:
        """The status table: one line per unit."""
        return [s.line() for s in self.status()]

    def events(self, unit: str | None = None, kind: str | None = None) -> list[Event]:
        """The timeline so far, optionally filtered by unit and/or kind."""
        with self._lock:
            return [e for e in self._events if (unit is None or e.unit == unit) and (kind is None or e.kind == kind)]

    def restart_count(self, name: str) -> int:
        """Automatic restarts (by Restart= policy) of a unit so far."""
        with self._lock:
            return self._runs[self._check_name(name)].restarts

    def pids(self) -> dict[str, int]:
        """Main pid of every running unit."""
        with self._lock:
            return {n: r.proc.pid for n, r in self._runs.items() if r.proc is not None}

    def wait_for(self, predicate: Callable[[], bool], timeout: float) -> bool:
        """Block until predicate() (evaluated under the lock) holds, at most `timeout` seconds."""
        deadline = time.monotonic() + timeout
        with self._changed:
            while not predicate():
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._changed.wait(min(left, 0.1))
            return True

    def wait_state(self, name: str, active_state: str, timeout: float) -> bool:
        """Block until a unit is in `active_state` (e.g. "active", "failed")."""
        run = self._runs[self._check_name(name)]
        return self.wait_for(lambda: run.active == active_state, timeout)

    # ---- helpers ----------------------------------------------------------------------------------

    def _check_name(self, name: str) -> str:
        if name not in self._runs:
            raise ValueError(f"unknown unit {name!r} (known: {', '.join(self.order)})")
        return name

    def _select(self, names: Iterable[str] | None) -> list[str]:
        if names is None:
            return list(self.order)
        chosen = {self._check_name(n) for n in names}
        return [n for n in self.order if n in chosen]

    def _stop_closure(self, names: list[str]) -> list[str]:
        """Add units that Requires=/BindsTo=/PartOf= any unit being stopped (transitively)."""
        chosen = set(names)
        grew = True
        while grew:
            grew = False
            for n, r in self._runs.items():
                u = r.unit
                if n not in chosen and chosen & set(u.requires + u.binds_to + u.part_of):
                    chosen.add(n)
                    grew = True
        return [n for n in self.order if n in chosen]

    @staticmethod
    def _stop_budget(unit: Unit) -> float:
        stop = unit.timeout_stop_s if math.isfinite(unit.timeout_stop_s) else 90.0
        return stop + 1.0

    def _record(self, run: _Run, kind: str, detail: str = "", pid: int | None = None) -> None:
        now = time.monotonic()
        event = Event(t=round(now - self._t0, 6), wall=time.time(), unit=run.unit.name, kind=kind,
                      pid=pid if pid is not None else (run.proc.pid if run.proc is not None else None),
                      detail=detail)
        self._events.append(event)
        with contextlib.suppress(ValueError, OSError):
            self._events_file.write(json.dumps(dataclasses.asdict(event)) + "\n")
            self._events_file.flush()

    def _kill_all_now(self) -> None:
        """SIGKILL every unit process group still present (used at close and at interpreter exit)."""
        with self._lock:
            self._closing = True
            for run in self._runs.values():
                if run.proc is not None:
                    with contextlib.suppress(ProcessLookupError, PermissionError):
                        os.killpg(run.proc.pid, signal.SIGKILL)
                    with contextlib.suppress(subprocess.TimeoutExpired):
                        run.proc.wait(timeout=5.0)
                    self._on_exit(run, run.proc.returncode if run.proc.returncode is not None else -9)

    # ---- the loop ---------------------------------------------------------------------------------

    def _loop(self) -> None:
        while True:
            with self._lock:
                if self._closed:
                    return
            try:
                ready = self._selector.select(self.tick_s)
            except (OSError, ValueError):
                return
            with self._lock:
                if self._closed:
                    return
                for key, _mask in ready:
                    self._read_notify(self._runs[key.data])
                now = time.monotonic()
                for name in self.order:
                    self._step(self._runs[name], now)
                self._changed.notify_all()

    def _read_notify(self, run: _Run) -> None:
        cred_size = socket.CMSG_SPACE(struct.calcsize("iII"))
        while True:
            try:
                data, ancdata, _flags, _addr = run.sock.recvmsg(4096, cred_size)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            sender = None
            for level, ctype, cdata in ancdata:
                if level == socket.SOL_SOCKET and ctype == socket.SCM_CREDENTIALS:
                    sender = array.array("i", cdata[:4])[0]
            access = run.unit.notify_access
            if access == "none" or run.proc is None:
                continue
            if access in ("main", "exec") and sender is not None and sender != run.proc.pid:
                continue
            self._handle_notify(run, data.decode("utf-8", errors="replace"))

    def _handle_notify(self, run: _Run, message: str) -> None:
        now = time.monotonic()
        assignments = dict(line.split("=", 1) for line in message.split("\n") if "=" in line)
        if "STATUS" in assignments:
            run.last_status = assignments["STATUS"].strip()
            self._record(run, "status", run.last_status)
        if assignments.get("WATCHDOG_USEC", "").isdigit():
            run.watchdog_s = int(assignments["WATCHDOG_USEC"]) / 1e6
            if run.active == "active" and run.watchdog_s > 0:
                run.watchdog_deadline = now + run.watchdog_s
        if "EXTEND_TIMEOUT_USEC" in assignments and run.sub == "start":
            with contextlib.suppress(ValueError):
                run.start_deadline = max(run.start_deadline, now + int(assignments["EXTEND_TIMEOUT_USEC"]) / 1e6)
        if assignments.get("READY") == "1" and run.sub == "start":
            run.active, run.sub = "active", "running"
            run.start_deadline = math.inf
            self._record(run, "ready", run.last_status)
            if run.watchdog_s > 0:
                run.watchdog_deadline = now + run.watchdog_s
        if assignments.get("STOPPING") == "1" and run.active == "active":
            run.sub = "stopping"
        watchdog = assignments.get("WATCHDOG")
        if watchdog == "1" and run.active == "active" and run.watchdog_s > 0:
            run.watchdog_pings += 1
            run.watchdog_deadline = now + run.watchdog_s
        elif watchdog == "trigger" and run.active == "active":
            run.watchdog_deadline = now

    def _step(self, run: _Run, now: float) -> None:
        proc = run.proc
        if proc is not None and proc.poll() is not None:
            self._on_exit(run, proc.returncode)
            proc = None
        if proc is not None:
            if run.sub == "start" and now >= run.start_deadline and run.killed_by is None:
                self._record(run, "start-timeout", f"no READY=1 within {run.unit.timeout_start_s:g}s")
                self._signal(run, run.unit.kill_signal, "timeout", run.unit.timeout_stop_s)
            elif run.active == "active" and now >= run.watchdog_deadline and run.killed_by is None:
                self._record(run, "watchdog", f"no WATCHDOG=1 within {run.watchdog_s:g}s; "
                                              f"sending {signal.Signals(run.unit.watchdog_signal).name}")
                abort = run.unit.timeout_abort_s
                self._signal(run, run.unit.watchdog_signal, "watchdog",
                             abort if abort is not None else run.unit.timeout_stop_s)
                run.sub = "stop-watchdog"
            if run.killed_by is not None and now >= run.kill_deadline and not run.sigkilled:
                if run.unit.send_sigkill:
                    self._record(run, "sigkill", f"still running after {run.kill_deadline - run.kill_sent:g}s")
                    with contextlib.suppress(ProcessLookupError, PermissionError):
                        os.killpg(proc.pid, signal.SIGKILL)
                    run.sub = "stop-sigkill"
                run.sigkilled = True
        if run.sub == "auto-restart" and now >= run.restart_at:
            if self._closing or run.job == "stop":
                run.active, run.sub = ("failed" if run.result != "success" else "inactive"), "dead"
            else:
                if not self._start_limit_hit(run, now):
                    run.restarts += 1
                    self._record(run, "restart", f"restart #{run.restarts} after {run.result}")
                self._spawn(run, now)
        if run.job == "start":
            self._try_start(run, now)
        elif run.job == "stop":
            self._try_stop(run)

    def _try_start(self, run: _Run, now: float) -> None:
        if run.active in ("active", "activating") and run.sub != "auto-restart":
            if run.sub != "start":
                run.job = None
            return
        deps = self._ordering_deps(run.unit)
        if any(self._runs[d].job == "start" or self._runs[d].active in ("activating", "deactivating") for d in deps):
            return  # an earlier unit is still starting (or restarting): its outcome decides ours
        for dep in run.unit.requires + run.unit.binds_to:
            dep_run = self._runs.get(dep)
            if dep_run is not None and dep in deps and dep_run.active != "active":
                run.job = None
                run.active, run.sub, run.result = "failed", "dead", "dependency"
                self._record(run, "dependency-failed", f"{dep} is {dep_run.active} ({dep_run.result})")
                return
        run.job = None
        self._spawn(run, now)

    def _try_stop(self, run: _Run) -> None:
        # Units ordered after this one stop first (reverse order), as their stop jobs finish.
        for other in self._runs.values():
            if other is not run and run.unit.name in self._ordering_deps(other.unit) and (
                other.job == "stop" or other.active == "deactivating"
            ):
                return
        if run.proc is None:
            if run.sub == "auto-restart":
                run.active, run.sub = ("failed" if run.result != "success" else "inactive"), "dead"
            run.job = None
            return
        if run.killed_by is None:
            self._record(run, "stop", f"sending {signal.Signals(run.unit.kill_signal).name}")
            self._signal(run, run.unit.kill_signal, "stop", run.unit.timeout_stop_s)

    def _ordering_deps(self, unit: Unit) -> set[str]:
        deps = {d for d in unit.after if d in self._runs}
        deps |= {n for n, r in self._runs.items() if unit.name in r.unit.before}
        deps.discard(unit.name)
        return deps

    def _signal(self, run: _Run, signum: int, reason: str, escalate_after_s: float) -> None:
        assert run.proc is not None
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(run.proc.pid, signum)
            if signum not in (signal.SIGKILL, signal.SIGCONT):  # as systemd: a stopped (hung) process must
                os.killpg(run.proc.pid, signal.SIGCONT)  # see the signal now, not only SIGKILL later
        run.killed_by = reason
        run.kill_sent = time.monotonic()
        run.kill_deadline = run.kill_sent + escalate_after_s
        run.active = "deactivating"
        run.sub = "stop-sigterm"

    @staticmethod
    def _start_limit_hit(run: _Run, now: float) -> bool:
        """StartLimitBurst= starts already happened within StartLimitIntervalSec= (0 disables)."""
        unit = run.unit
        if unit.start_limit_interval_s <= 0 or unit.start_limit_burst <= 0:
            return False
        while run.starts and now - run.starts[0] > unit.start_limit_interval_s:
            run.starts.popleft()
        return len(run.starts) >= unit.start_limit_burst

    def _spawn(self, run: _Run, now: float) -> None:
        unit = run.unit
        if self._start_limit_hit(run, now):
            run.active, run.sub, run.result = "failed", "dead", "start-limit-hit"
            self._record(run, "start-limit", f"{len(run.starts)} starts within "
                                             f"{unit.start_limit_interval_s:g}s; not restarting")
            self._propagate_failure(run)
            return
        run.starts.append(now)
        # Drop notifications that a previous instance left in the socket.
        with contextlib.suppress(BlockingIOError, OSError):
            while run.sock.recv(4096):
                pass
        try:
            service_argv, env, cwd = self._command(run)
            argv = self._wrap(unit, service_argv)
        except (ValueError, FileNotFoundError) as exc:
            run.active, run.sub, run.result = "failed", "dead", "resources"
            self._record(run, "exec-failed", str(exc))
            self._propagate_failure(run)
            return
        if run.log is None:
            run.log = open(run.log_path, "ab", buffering=0)  # noqa: SIM115
        run.log.write(f"--- {time.strftime('%Y-%m-%d %H:%M:%S')} start: {shlex.join(argv)}\n".encode())
        try:
            run.proc = subprocess.Popen(argv, env=env, cwd=cwd, stdin=subprocess.DEVNULL, stdout=run.log,
                                        stderr=subprocess.STDOUT, start_new_session=True, close_fds=True)
        except OSError as exc:
            run.proc = None
            run.active, run.sub, run.result = "failed", "dead", "resources"
            self._record(run, "exec-failed", f"{argv[0]}: {exc.strerror or exc}")
            self._propagate_failure(run)
            return
        run.killed_by, run.sigkilled, run.exit_code = None, False, None
        run.kill_deadline = math.inf
        run.watchdog_s = unit.watchdog_s
        run.watchdog_deadline = math.inf
        run.restart_at = math.inf
        run.result = "success"
        self._record(run, "start", shlex.join(service_argv))
        if not unit.placement.empty():
            self._record(run, "placement", unit.placement.describe())
        if unit.type == "notify":
            run.active, run.sub = "activating", "start"
            run.start_deadline = now + unit.timeout_start_s
        else:
            run.active, run.sub = "active", "running"
            run.start_deadline = math.inf
            if run.watchdog_s > 0:
                run.watchdog_deadline = now + run.watchdog_s

    def _on_exit(self, run: _Run, returncode: int) -> None:
        """Account for the main process ending: result, leftover group members, restart policy."""
        proc = run.proc
        assert proc is not None
        run.proc = None
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, signal.SIGKILL)  # KillMode=control-group: nothing outlives the main pid
        run.exit_code = returncode
        unit = run.unit
        clean_exit = (
            returncode == 0
            or returncode in unit.success_exit_status
            or (returncode < 0 and -returncode in CLEAN_SIGNALS)
            or unit.exec_ignore_failure
        )
        if run.killed_by == "watchdog":
            result = "watchdog"
        elif run.killed_by == "timeout":
            result = "timeout"
        elif run.killed_by == "stop":
            result = "timeout" if run.sigkilled else "success"
        elif clean_exit:
            result = "success"
        elif returncode < 0:
            result = "core-dump" if -returncode in (signal.SIGABRT, signal.SIGSEGV, signal.SIGQUIT) else "signal"
        else:
            result = "exit-code"
        if result == "success" and run.sub == "start":
            result = "protocol"  # Type=notify exited without READY=1
        run.result = result
        how = f"status={returncode}" if returncode >= 0 else f"signal={signal.Signals(-returncode).name}"
        self._record(run, "exit", f"{how} result={result}", pid=proc.pid)
        stopping = run.killed_by == "stop" or run.job == "stop" or self._closing
        if run.killed_by == "stop":
            run.job = None
        run.killed_by = None
        run.start_deadline = run.watchdog_deadline = run.kill_deadline = math.inf
        if not stopping and self._should_restart(unit.restart, result):
            run.active, run.sub = "activating", "auto-restart"
            run.restart_at = time.monotonic() + unit.restart_s
            return
        run.active = "inactive" if result == "success" else "failed"
        run.sub = "dead"
        if not stopping:
            self._propagate_failure(run)

    @staticmethod
    def _should_restart(policy: str, result: str) -> bool:
        failure = result != "success"
        return {
            "no": False,
            "always": True,
            "on-success": not failure,
            "on-failure": failure,
            "on-abnormal": result in ("signal", "core-dump", "timeout", "watchdog"),
            "on-watchdog": result == "watchdog",
            "on-abort": result == "core-dump",
        }[policy]

    def _propagate_failure(self, run: _Run) -> None:
        """BindsTo=: a unit bound to one that ended unexpectedly is stopped too."""
        for other in self._runs.values():
            if run.unit.name in other.unit.binds_to and other.active in ("active", "activating"):
                other.job = "stop"
                self._record(other, "bound-stop", f"{run.unit.name} went {run.active} ({run.result})")

    def _command(self, run: _Run) -> tuple[list[str], dict[str, str], str]:
        """ExecStart argv, environment and working directory for one start of a unit."""
        unit = run.unit
        dirs = {key: self.run_dir / key for key in ("state", "logs", "cache")}
        dirs["runtime"] = self.runtime_root
        spec = {
            "n": unit.name, "N": unit.name.rsplit(".", 1)[0], "p": unit.prefix, "i": unit.instance,
            "I": unit.instance, "j": unit.prefix.rsplit("-", 1)[-1], "t": str(dirs["runtime"]),
            "S": str(dirs["state"]), "L": str(dirs["logs"]), "C": str(dirs["cache"]),
            "h": str(Path.home()), "u": os.environ.get("USER", str(os.getuid())), "U": str(os.getuid()),
            "H": socket.gethostname(), "%": "%",
        }

        def expand(text: str) -> str:
            def one(match: re.Match[str]) -> str:
                key = match.group(1)
                if key not in spec:
                    raise ValueError(f"{unit.name}: unsupported specifier %{key} in {text!r}")
                return spec[key]

            return re.sub(r"%(.)", one, text)

        env = {k: v for k, v in os.environ.items() if k not in _INHERITED_VARS_TO_DROP}
        env["PYTHONPATH"] = os.pathsep.join([str(REPO_ROOT)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
        env["INVOCATION_ID"] = secrets.token_hex(16)
        for var, key, names in (("RUNTIME_DIRECTORY", "runtime", unit.runtime_directory),
                                ("STATE_DIRECTORY", "state", unit.state_directory),
                                ("LOGS_DIRECTORY", "logs", unit.logs_directory)):
            if names:
                paths = [dirs[key] / expand(n) for n in names]
                for p in paths:
                    p.mkdir(parents=True, exist_ok=True)
                    if key == "runtime":  # the unix sockets live here: 0700 keeps other users out
                        os.chmod(p, unit.runtime_directory_mode)
                env[var] = ":".join(str(p) for p in paths)
        for env_file in unit.environment_files:
            optional = env_file.startswith("-")
            path = Path(expand(env_file.lstrip("-")))
            if not path.is_file():
                if optional:
                    continue
                raise FileNotFoundError(f"{unit.name}: EnvironmentFile {path} not found")
            for line in path.read_text(encoding="utf-8").splitlines():
                line = line.strip()
                if line and not line.startswith(("#", ";")) and "=" in line:
                    key, _, val = line.partition("=")
                    env[key.strip()] = val.strip().strip("\"'")
        for key, val in unit.environment:
            env[key] = expand(val)
        env.update(self.env_overrides)
        if unit.notify_access != "none":
            env["NOTIFY_SOCKET"] = run.address
        if unit.watchdog_s > 0:
            env["WATCHDOG_USEC"] = str(int(round(unit.watchdog_s * 1e6)))

        words: list[str] = []
        for word in shlex.split(expand(unit.exec_start)):
            whole = re.fullmatch(r"\$([A-Za-z_][A-Za-z0-9_]*)", word)
            if whole:
                words.extend(env.get(whole.group(1), "").split())
                continue
            word = re.sub(r"\$\{([A-Za-z_][A-Za-z0-9_]*)\}", lambda m: env.get(m.group(1), ""), word)
            words.append(word.replace("$$", "$"))
        words.extend(unit.extra_args)
        if not words:
            raise ValueError(f"{unit.name}: ExecStart= expands to nothing")
        if Path(words[0]).name == "mimir":
            words = [sys.executable, "-m", "mimir"] + words[1:]
        elif not os.path.isabs(words[0]):
            raise ValueError(f"{unit.name}: ExecStart= needs an absolute path, got {words[0]!r}")
        cwd = str(self.default_cwd)
        if unit.working_directory:
            optional = unit.working_directory.startswith("-")
            wanted = expand(unit.working_directory.lstrip("-"))
            if wanted == "~":
                wanted = str(Path.home())
            if Path(wanted).is_dir():
                cwd = wanted
            elif not optional:
                raise FileNotFoundError(f"{unit.name}: WorkingDirectory {wanted} does not exist")
        return words, env, cwd

    @staticmethod
    def _wrap(unit: Unit, words: list[str]) -> list[str]:
        """Exec wrappers for what Popen cannot set after fork; each execs in place (pid and group kept)."""
        if not unit.placement.empty():
            # CPUAffinity=/Nice=/CPUSchedulingPolicy=: set in the child while it has one thread, then exec (a
            # preexec_fn is not safe here: the supervisor has threads)
            words = [sys.executable, "-m", "runtime.placement", *unit.placement.argv(), "--"] + words
        if unit.watchdog_s > 0 or unit.limit_core is not None:
            # WATCHDOG_PID must be the service's own pid, known only after fork: a shell sets it, then
            # execs the service in place (same pid, same process group).
            prelude = "export WATCHDOG_PID=$$; " if unit.watchdog_s > 0 else ""
            if unit.limit_core is not None:
                limit = "0" if unit.limit_core in ("0", "0:0") else "unlimited"
                prelude += f"ulimit -c {limit}; "
            words = ["/bin/sh", "-c", prelude + 'exec "$@"', "sh"] + words
        if _SETPRIV is not None:
            # If the supervisor itself is SIGKILLed there is no stop(); the kernel then kills the unit's
            # main process (PR_SET_PDEATHSIG survives exec). systemd needs no such thing: it is pid 1.
            words = [_SETPRIV, "--pdeathsig", "KILL", "--"] + words
        return words
