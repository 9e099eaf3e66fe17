"""`mimir launch`: a systemd-style supervisor that runs the real units in deploy/systemd/ without systemd.

One source of truth: on a vehicle the same unit files go under systemd; on a laptop, CI or a container
this module reads them and does what systemd would do for them:

- parses unit files with systemd syntax (line continuations, repeated keys accumulate, an empty
  assignment resets a list, comments only at line start, specifiers %n %N %p %i %I %j %t %S %L %C %h %%,
  $VAR / ${VAR} substitution in ExecStart=);
- starts units in dependency order (After=/Before=), in parallel where independent; a unit whose
  Requires=/BindsTo= dependency failed to start is not started ("dependency");
- gives each unit its own NOTIFY_SOCKET (an abstract AF_UNIX datagram socket read with SO_PASSCRED, so
  NotifyAccess=main is enforced by sender pid) and waits for READY=1 up to TimeoutStartSec=;
- sets WATCHDOG_USEC/WATCHDOG_PID when WatchdogSec= is set, arms the watchdog at READY=1, and on a missed
  ping sends WatchdogSignal= (SIGABRT) to the unit's process group, then SIGKILL after TimeoutAbortSec=;
- restarts per Restart= (no/always/on-success/on-failure/on-abnormal/on-watchdog/on-abort) after
  RestartSec=, refusing once StartLimitBurst= starts happened within StartLimitIntervalSec=;
- stops in reverse dependency order with KillSignal= (SIGTERM), then SIGKILL after TimeoutStopSec=;
  stopping a unit first stops the units that Requires=/BindsTo=/PartOf= it; a BindsTo= unit is stopped
  when the unit it is bound to fails;
- runs every child in its own process group (KillMode=control-group analogue) with stdout/stderr in
  <run_dir>/logs/<unit>.log, and keeps an event log (start/ready/exit/restart/watchdog/...) with
  monotonic timestamps so fault tests can report timelines.

Deliberate differences from systemd (documented rather than hidden): no cgroups (a process that leaves
its process group escapes), only Type=notify/simple/exec, the watchdog is armed at READY=1 (not at exec),
and `mimir` as an ExecStart binary runs as `sys.executable -m runtime.cli` so it works inside a venv.
"""

from __future__ import annotations

import argparse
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
import threading
import time
import weakref
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10: the same parser under its PyPI name
    import tomli as tomllib  # type: ignore[no-redef]

REPO_ROOT = Path(__file__).resolve().parent.parent
DEFAULT_UNITS_DIR = REPO_ROOT / "deploy" / "systemd"
DEFAULT_PROFILES_DIR = REPO_ROOT / "deploy" / "profiles"

# systemd's compiled-in defaults (systemd-system.conf(5)).
DEFAULT_TIMEOUT_START_S = 90.0
DEFAULT_TIMEOUT_STOP_S = 90.0
DEFAULT_RESTART_S = 0.1
DEFAULT_START_LIMIT_INTERVAL_S = 10.0
DEFAULT_START_LIMIT_BURST = 5

RESTART_POLICIES = ("no", "always", "on-success", "on-failure", "on-abnormal", "on-watchdog", "on-abort")
SERVICE_TYPES = ("notify", "simple", "exec")
# Exit by one of these signals counts as a clean exit (systemd.service(5), "Restart=").
CLEAN_SIGNALS = frozenset({signal.SIGHUP, signal.SIGINT, signal.SIGTERM, signal.SIGPIPE})
_INHERITED_VARS_TO_DROP = ("NOTIFY_SOCKET", "WATCHDOG_USEC", "WATCHDOG_PID", "LISTEN_FDS", "LISTEN_PID",
                           "LISTEN_FDNAMES", "INVOCATION_ID")


# --------------------------------------------------------------------------------------------------
# Unit file syntax


_TIME_UNITS = {
    "us": 1e-6, "usec": 1e-6, "µs": 1e-6,
    "ms": 1e-3, "msec": 1e-3,
    "s": 1.0, "sec": 1.0, "second": 1.0, "seconds": 1.0,
    "m": 60.0, "min": 60.0, "minute": 60.0, "minutes": 60.0,
    "h": 3600.0, "hr": 3600.0, "hour": 3600.0, "hours": 3600.0,
    "d": 86400.0, "day": 86400.0, "days": 86400.0,
    "w": 604800.0, "week": 604800.0, "weeks": 604800.0,
}
_TIME_TOKEN = re.compile(r"\s*([0-9]*\.?[0-9]+)\s*([a-zµ]*)", re.IGNORECASE)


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


def parse_timespan(text: str) -> float:
    """systemd.time(7) span -> seconds: "5", "500ms", "1min 30s", "infinity" (math.inf)."""
    value = text.strip()
    if value == "":
        raise ValueError("empty time span")
    if value == "infinity":
        return math.inf
    total = 0.0
    pos = 0
    while pos < len(value):
        match = _TIME_TOKEN.match(value, pos)
        if match is None or match.end() == pos:
            raise ValueError(f"invalid time span {text!r}")
        unit = match.group(2).lower() or "s"
        if unit not in _TIME_UNITS:
            raise ValueError(f"invalid time unit {match.group(2)!r} in time span {text!r}")
        total += float(match.group(1)) * _TIME_UNITS[unit]
        pos = match.end()
        while pos < len(value) and value[pos].isspace():
            pos += 1
    return total


def parse_unit_text(text: str, origin: str = "<unit>") -> dict[str, list[tuple[str, str]]]:
    """systemd.syntax(7): sections -> ordered (key, value) assignments, repeated keys kept in order.

    Comments are whole lines starting with # or ;, a trailing backslash continues the line (comment lines
    inside a continuation are skipped), and values keep inline '#' (systemd does not strip them).
    """
    sections: dict[str, list[tuple[str, str]]] = {}
    current: list[tuple[str, str]] | None = None
    pending = ""
    pending_line = 0
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if pending and line.startswith(("#", ";")):
            continue
        if not pending and (not line or line.startswith(("#", ";"))):
            continue
        if line.endswith("\\"):
            if not pending:
                pending_line = number
            pending += line[:-1] + " "
            continue
        if pending:
            line = pending + line
            number = pending_line
            pending = ""
        if line.startswith("["):
            if not line.endswith("]") or len(line) < 3:
                raise ValueError(f"{origin}:{number}: malformed section header {line!r}")
            current = sections.setdefault(line[1:-1], [])
            continue
        if current is None:
            raise ValueError(f"{origin}:{number}: assignment outside of a section: {line!r}")
        key, sep, value = line.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"{origin}:{number}: expected KEY=VALUE, got {line!r}")
        current.append((key.strip(), value.strip()))
    if pending:
        current_section = current if current is not None else []
        key, sep, value = pending.strip().partition("=")
        if not sep:
            raise ValueError(f"{origin}: file ends inside a line continuation")
        current_section.append((key.strip(), value.strip()))
    return sections


def _last(assignments: list[tuple[str, str]], key: str) -> str | None:
    value = None
    for k, v in assignments:
        if k == key:
            value = v
    return value


def _list(assignments: list[tuple[str, str]], key: str) -> list[str]:
    """A whitespace-separated list key where repeats accumulate and an empty value resets."""
    items: list[str] = []
    for k, v in assignments:
        if k == key:
            if v == "":
                items = []
            else:
                items.extend(v.split())
    return items


def _bool(text: str, key: str) -> bool:
    lowered = text.strip().lower()
    if lowered in ("1", "yes", "y", "true", "t", "on"):
        return True
    if lowered in ("0", "no", "n", "false", "f", "off"):
        return False
    raise ValueError(f"{key}= expects a boolean, got {text!r}")


def _signal(text: str, key: str) -> int:
    name = text.strip().upper()
    if name.isdigit():
        return int(name)
    if not name.startswith("SIG"):
        name = "SIG" + name
    try:
        return int(signal.Signals[name])
    except KeyError:
        raise ValueError(f"{key}= names an unknown signal {text!r}") from None


@dataclass(frozen=True)
class Unit:
    """One parsed unit: a service the supervisor runs, or a target that only groups others."""

    name: str
    path: Path | None
    kind: str  # "service" | "target"
    description: str = ""
    after: tuple[str, ...] = ()
    before: tuple[str, ...] = ()
    requires: tuple[str, ...] = ()
    wants: tuple[str, ...] = ()
    binds_to: tuple[str, ...] = ()
    part_of: tuple[str, ...] = ()
    start_limit_interval_s: float = DEFAULT_START_LIMIT_INTERVAL_S
    start_limit_burst: int = DEFAULT_START_LIMIT_BURST
    type: str = "simple"
    exec_start: str = ""
    exec_ignore_failure: bool = False
    environment: tuple[tuple[str, str], ...] = ()
    environment_files: tuple[str, ...] = ()
    working_directory: str | None = None
    restart: str = "no"
    restart_s: float = DEFAULT_RESTART_S
    timeout_start_s: float = DEFAULT_TIMEOUT_START_S
    timeout_stop_s: float = DEFAULT_TIMEOUT_STOP_S
    timeout_abort_s: float | None = None
    watchdog_s: float = 0.0
    kill_signal: int = int(signal.SIGTERM)
    watchdog_signal: int = int(signal.SIGABRT)
    send_sigkill: bool = True
    notify_access: str = "main"
    success_exit_status: tuple[int, ...] = ()
    limit_core: str | None = None
    state_directory: tuple[str, ...] = ()
    runtime_directory: tuple[str, ...] = ()
    runtime_directory_mode: int = 0o755  # RuntimeDirectoryMode= (systemd's default 0755)
    logs_directory: tuple[str, ...] = ()
    wanted_by: tuple[str, ...] = ()
    extra_args: tuple[str, ...] = ()  # appended by a launch profile; not a systemd key

    @property
    def prefix(self) -> str:
        """Name without type suffix and instance (%p)."""
        stem = self.name.rsplit(".", 1)[0]
        return stem.split("@", 1)[0]

    @property
    def instance(self) -> str:
        """Instance string of a template instance (%i), '' for a plain unit."""
        stem = self.name.rsplit(".", 1)[0]
        return stem.split("@", 1)[1] if "@" in stem else ""

    def with_overrides(self, extra_args: Sequence[str] = (), env: Mapping[str, str] | None = None) -> Unit:
        """A copy with profile arguments appended to ExecStart and environment overrides added last."""
        merged = dict(self.environment)
        merged.update(env or {})
        return dataclasses.replace(
            self,
            extra_args=self.extra_args + tuple(extra_args),
            environment=tuple(merged.items()),
        )


def _parse_environment(values: Iterable[str], origin: str) -> tuple[tuple[str, str], ...]:
    env: dict[str, str] = {}
    for value in values:
        if value == "":
            env = {}
            continue
        for word in shlex.split(value):
            key, sep, val = word.partition("=")
            if not sep or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", key):
                raise ValueError(f"{origin}: Environment= entry {word!r} is not VAR=value")
            env[key] = val
    return tuple(env.items())


def parse_unit(text: str, name: str, path: Path | None = None) -> Unit:
    """Build a Unit from unit-file text; `name` decides the kind (.service/.target) and %i."""
    origin = str(path) if path else name
    if name.endswith(".service"):
        kind = "service"
    elif name.endswith(".target"):
        kind = "target"
    else:
        raise ValueError(f"{origin}: only .service and .target units are supported")
    sections = parse_unit_text(text, origin)
    unit_sec = sections.get("Unit", [])
    svc = sections.get("Service", [])
    install = sections.get("Install", [])
    if kind == "service" and "Service" not in sections:
        raise ValueError(f"{origin}: a .service unit needs a [Service] section")

    def timespan(assignments: list[tuple[str, str]], key: str, default: float) -> float:
        value = _last(assignments, key)
        if value is None or value == "":
            return default
        try:
            span = parse_timespan(value)
        except ValueError as exc:
            raise ValueError(f"{origin}: {key}=: {exc}") from None
        return span

    # StartLimit* belong in [Unit] (v229+); the old [Service] spelling is accepted as systemd does.
    limit_interval = timespan(svc, "StartLimitInterval", DEFAULT_START_LIMIT_INTERVAL_S)
    limit_interval = timespan(unit_sec, "StartLimitIntervalSec", limit_interval)
    burst_text = _last(unit_sec, "StartLimitBurst") or _last(svc, "StartLimitBurst")
    try:
        burst = int(burst_text) if burst_text else DEFAULT_START_LIMIT_BURST
    except ValueError:
        raise ValueError(f"{origin}: StartLimitBurst= expects an integer, got {burst_text!r}") from None

    fields: dict[str, Any] = dict(
        name=name,
        path=path,
        kind=kind,
        description=_last(unit_sec, "Description") or "",
        after=tuple(_list(unit_sec, "After")),
        before=tuple(_list(unit_sec, "Before")),
        requires=tuple(_list(unit_sec, "Requires")),
        wants=tuple(_list(unit_sec, "Wants")),
        binds_to=tuple(_list(unit_sec, "BindsTo")),
        part_of=tuple(_list(unit_sec, "PartOf")),
        start_limit_interval_s=limit_interval,
        start_limit_burst=burst,
        wanted_by=tuple(_list(install, "WantedBy")),
    )
    if kind == "target":
        return Unit(**fields)

    service_type = _last(svc, "Type") or "simple"
    if service_type not in SERVICE_TYPES:
        raise ValueError(f"{origin}: Type={service_type} is not supported (use one of {', '.join(SERVICE_TYPES)})")
    exec_lines = [v for k, v in svc if k == "ExecStart"]
    exec_lines = exec_lines[len(exec_lines) - exec_lines[::-1].index(""):] if "" in exec_lines else exec_lines
    if len(exec_lines) != 1:
        raise ValueError(f"{origin}: exactly one ExecStart= is required for Type={service_type}, "
                         f"found {len(exec_lines)}")
    exec_start = exec_lines[0]
    ignore_failure = False
    while exec_start[:1] in ("-", "+", "!", ":", "@"):
        if exec_start[0] == "@":
            raise ValueError(f"{origin}: the '@' ExecStart= prefix is not supported")
        ignore_failure = ignore_failure or exec_start[0] == "-"
        exec_start = exec_start[1:]
    if not exec_start.strip():
        raise ValueError(f"{origin}: ExecStart= is empty")

    restart = _last(svc, "Restart") or "no"
    if restart not in RESTART_POLICIES:
        raise ValueError(f"{origin}: Restart={restart} is not one of {', '.join(RESTART_POLICIES)}")
    notify_access = _last(svc, "NotifyAccess") or "main"
    if notify_access not in ("none", "main", "exec", "all"):
        raise ValueError(f"{origin}: NotifyAccess={notify_access} is not none|main|exec|all")
    timeout_all = _last(svc, "TimeoutSec")
    base_timeout = parse_timespan(timeout_all) if timeout_all else DEFAULT_TIMEOUT_START_S
    timeout_start = timespan(svc, "TimeoutStartSec", base_timeout)
    timeout_stop = timespan(svc, "TimeoutStopSec", base_timeout if timeout_all else DEFAULT_TIMEOUT_STOP_S)
    abort_text = _last(svc, "TimeoutAbortSec")
    success_status: list[int] = []
    for word in _list(svc, "SuccessExitStatus"):
        if word.isdigit():
            success_status.append(int(word))
        else:
            success_status.append(-_signal(word, "SuccessExitStatus"))
    if timeout_start == 0:
        timeout_start = math.inf
    if timeout_stop == 0:
        timeout_stop = math.inf
    fields.update(
        type=service_type,
        exec_start=exec_start.strip(),
        exec_ignore_failure=ignore_failure,
        environment=_parse_environment([v for k, v in svc if k == "Environment"], origin),
        environment_files=tuple(v for k, v in svc if k == "EnvironmentFile" and v),
        working_directory=_last(svc, "WorkingDirectory") or None,
        restart=restart,
        restart_s=timespan(svc, "RestartSec", DEFAULT_RESTART_S),
        timeout_start_s=timeout_start,
        timeout_stop_s=timeout_stop,
        timeout_abort_s=parse_timespan(abort_text) if abort_text else None,
        watchdog_s=timespan(svc, "WatchdogSec", 0.0),
        kill_signal=_signal(_last(svc, "KillSignal") or "SIGTERM", "KillSignal"),
        watchdog_signal=_signal(_last(svc, "WatchdogSignal") or "SIGABRT", "WatchdogSignal"),
        send_sigkill=_bool(_last(svc, "SendSIGKILL") or "yes", "SendSIGKILL"),
        notify_access=notify_access,
        success_exit_status=tuple(success_status),
        limit_core=_last(svc, "LimitCORE") or None,
        state_directory=tuple(_list(svc, "StateDirectory")),
        runtime_directory=tuple(_list(svc, "RuntimeDirectory")),
        runtime_directory_mode=_mode(_last(svc, "RuntimeDirectoryMode") or "0755", origin),
        logs_directory=tuple(_list(svc, "LogsDirectory")),
    )
    return Unit(**fields)


def _runtime_root(run_dir: Path) -> tuple[Path, bool]:
    """The runtime root (%t) of a run: run_dir/runtime, or, when that is too long for unix socket paths
    (sun_path is 108 bytes), a fresh 0700 directory in the temp dir that run_dir/runtime links to.
    Returns (root, made_here)."""
    runtime = run_dir / "runtime"
    if len(os.fsencode(os.path.abspath(runtime))) <= 64:  # room for /mimir/<node>.sock
        runtime.mkdir(parents=True, exist_ok=True)
        return runtime, False
    import tempfile

    short = Path(tempfile.mkdtemp(prefix="mimir-rt-"))  # mode 0700
    with contextlib.suppress(OSError):
        if runtime.is_symlink() or not runtime.exists():
            runtime.unlink(missing_ok=True)
            runtime.symlink_to(short, target_is_directory=True)
    return short, True


def _mode(text: str, origin: str) -> int:
    """An octal file mode such as 0700 (RuntimeDirectoryMode=)."""
    if not re.fullmatch(r"[0-7]{3,4}", text):
        raise ValueError(f"{origin}: RuntimeDirectoryMode={text!r} is not an octal mode like 0700")
    return int(text, 8)


def load_unit(units_dir: Path, name: str) -> Unit:
    """Read `name` from units_dir; `foo@bar.service` falls back to the template `foo@.service`."""
    path = units_dir / name
    if not path.is_file() and "@" in name:
        prefix, rest = name.split("@", 1)
        path = units_dir / f"{prefix}@.{rest.rsplit('.', 1)[1]}"
    if not path.is_file():
        raise FileNotFoundError(f"unit {name} not found in {units_dir}")
    return parse_unit(path.read_text(encoding="utf-8"), name, path)


def load_units(units_dir: Path, names: Iterable[str]) -> list[Unit]:
    """Load the named units, expanding targets into the services they Want=/Require=.

    Services reachable through Wants=/Requires= of a *target* are pulled in (that is how `mimir.target`
    groups the stack); a service's own Wants= of a unit not named is left out, so a profile decides.
    """
    loaded: dict[str, Unit] = {}
    queue = list(names)
    while queue:
        name = queue.pop(0)
        if name in loaded:
            continue
        unit = load_unit(units_dir, name)
        loaded[name] = unit
        if unit.kind == "target":
            queue.extend(unit.wants + unit.requires)
    return [u for u in loaded.values() if u.kind == "service"]


def start_order(units: Sequence[Unit]) -> list[str]:
    """Topological order by After=/Before= among the given units (stable: ties keep input order).

    Ordering against a unit that is not loaded is a no-op, as in systemd; a cycle is an error.
    """
    names = [u.name for u in units]
    known = set(names)
    edges: dict[str, set[str]] = {n: set() for n in names}  # n -> units that must start before n
    for u in units:
        for dep in u.after:
            if dep in known and dep != u.name:
                edges[u.name].add(dep)
        for later in u.before:
            if later in known and later != u.name:
                edges[later].add(u.name)
    order: list[str] = []
    remaining = list(names)
    while remaining:
        ready = [n for n in remaining if edges[n] <= set(order)]
        if not ready:
            raise ValueError("ordering cycle between units: " + ", ".join(sorted(remaining)))
        order.append(ready[0])
        remaining.remove(ready[0])
    return order


# --------------------------------------------------------------------------------------------------
# Launch profiles


@dataclass(frozen=True)
class Profile:
    """Which units a launch starts, with per-unit extra ExecStart arguments and environment."""

    name: str
    description: str
    units: tuple[str, ...]
    env: Mapping[str, str] = field(default_factory=dict)
    unit_args: Mapping[str, tuple[str, ...]] = field(default_factory=dict)
    unit_env: Mapping[str, Mapping[str, str]] = field(default_factory=dict)


def load_profile(path: Path) -> Profile:
    """Parse a profile TOML: `units = [...]`, optional `[env]`, `[unit."<name>"] args=[...] env={...}`."""
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: invalid TOML: {exc}") from None
    units = data.get("units")
    if not isinstance(units, list) or not units or not all(isinstance(u, str) for u in units):
        raise ValueError(f"{path}: 'units' must be a non-empty list of unit names")
    env = data.get("env", {})
    if not isinstance(env, dict):
        raise ValueError(f"{path}: [env] must be a table of strings")
    unit_args: dict[str, tuple[str, ...]] = {}
    unit_env: dict[str, dict[str, str]] = {}
    for name, table in (data.get("unit") or {}).items():
        if not isinstance(table, dict):
            raise ValueError(f"{path}: [unit.\"{name}\"] must be a table")
        args = table.get("args", [])
        if not isinstance(args, list) or not all(isinstance(a, str) for a in args):
            raise ValueError(f"{path}: unit {name}: 'args' must be a list of strings")
        overrides = table.get("env", {})
        if not isinstance(overrides, dict):
            raise ValueError(f"{path}: unit {name}: 'env' must be a table")
        unit_args[name] = tuple(args)
        unit_env[name] = {str(k): str(v) for k, v in overrides.items()}
    return Profile(
        name=str(data.get("name", path.stem)),
        description=str(data.get("description", "")),
        units=tuple(units),
        env={str(k): str(v) for k, v in env.items()},
        unit_args=unit_args,
        unit_env=unit_env,
    )


def resolve_profile(name_or_path: str, profiles_dir: Path = DEFAULT_PROFILES_DIR) -> Profile:
    """A profile by name (deploy/profiles/<name>.toml) or by path."""
    path = Path(name_or_path)
    if not path.suffix:
        path = profiles_dir / f"{name_or_path}.toml"
    if not path.is_file():
        available = sorted(p.stem for p in profiles_dir.glob("*.toml")) if profiles_dir.is_dir() else []
        raise ValueError(f"no launch profile {name_or_path!r} (available: {', '.join(available) or 'none'})")
    return load_profile(path)


def units_for_profile(profile: Profile, units_dir: Path = DEFAULT_UNITS_DIR) -> list[Unit]:
    """Load a profile's units and apply its arguments and environment."""
    units = load_units(units_dir, profile.units)
    names = {u.name for u in units}
    for name in list(profile.unit_args) + list(profile.unit_env):
        if name not in names:
            raise ValueError(f"profile {profile.name}: overrides for {name}, which the profile does not start")
    out = []
    for unit in units:
        env = dict(profile.env)
        env.update(profile.unit_env.get(unit.name, {}))
        out.append(unit.with_overrides(profile.unit_args.get(unit.name, ()), env))
    return out


# --------------------------------------------------------------------------------------------------
# The supervisor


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
            words = [sys.executable, "-m", "runtime.cli"] + words[1:]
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


# --------------------------------------------------------------------------------------------------
# `mimir launch`


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Arguments of `mimir launch`."""
    parser.add_argument("--profile", default="sim",
                        help="launch profile: a name in deploy/profiles/ (sim, vehicle) or a .toml path")
    parser.add_argument("--units", type=Path, default=DEFAULT_UNITS_DIR,
                        help="directory with the unit files (default: deploy/systemd)")
    parser.add_argument("--run-dir", type=Path, default=None,
                        help="where logs, state and events.jsonl go (default: runs/launch-<stamp>)")
    parser.add_argument("--duration", type=float, default=None,
                        help="stop after this many seconds (default: run until SIGINT/SIGTERM)")
    parser.add_argument("--status-every", type=float, default=5.0,
                        help="seconds between status tables (default 5)")
    parser.add_argument("--set-env", action="append", default=[], metavar="VAR=VALUE",
                        help="extra environment for every unit (repeatable)")
    parser.add_argument("--tcp", nargs="?", const=0, type=int, default=None, metavar="BASE_PORT",
                        help="loopback TCP instead of the default unix sockets in the 0700 runtime directory "
                             "(BASE_PORT, or a free range when omitted)")


def run(args: argparse.Namespace) -> int:
    """Start the profile's units, print status tables until interrupted or --duration, stop cleanly."""
    if args.duration is not None and args.duration <= 0:
        raise ValueError(f"--duration must be > 0 seconds, got {args.duration}")
    if args.status_every <= 0:
        raise ValueError(f"--status-every must be > 0 seconds, got {args.status_every}")
    if not Path(args.units).is_dir():
        raise ValueError(f"units directory {args.units} does not exist")
    env: dict[str, str] = {}
    for item in args.set_env:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ValueError(f"--set-env expects VAR=VALUE, got {item!r}")
        env[key] = value
    if args.tcp is not None:
        from runtime.transport import BASE_PORT_ENV, free_base_port

        env[BASE_PORT_ENV] = str(args.tcp or free_base_port())
    profile = resolve_profile(args.profile)
    units = units_for_profile(profile, Path(args.units))
    run_dir = args.run_dir or REPO_ROOT / "runs" / time.strftime("launch-%Y%m%d-%H%M%S")
    _check_endpoints({**os.environ, **profile.env, **env})
    stop_requested = threading.Event()
    start_requested = threading.Event()  # SIGUSR1: start every unit that is not running (`systemctl start` again)
    previous = {sig: signal.signal(sig, lambda *_: stop_requested.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    previous[signal.SIGUSR1] = signal.signal(signal.SIGUSR1, lambda *_: start_requested.set())
    try:
        with Supervisor(units, run_dir, env) as supervisor:
            print(f"mimir launch: profile {profile.name} ({', '.join(supervisor.order)}); run dir {run_dir}",
                  flush=True)
            print(f"mimir launch: endpoints: {_endpoints_line({**os.environ, **profile.env, **env}, supervisor)}",
                  flush=True)
            supervisor.start(wait=False)
            _print_table(supervisor, 0.0)
            launched = time.monotonic()
            while not stop_requested.is_set() and not supervisor.wait_for(supervisor.is_settled, 0.2):
                pass
            started = time.monotonic()  # --duration counts from the moment every unit is up (or gave up)
            print(f"mimir launch: start jobs settled after {started - launched:.1f}s", flush=True)
            next_table = started
            while not stop_requested.is_set():
                now = time.monotonic()
                if args.duration is not None and now - started >= args.duration:
                    break
                if now >= next_table:
                    _print_table(supervisor, now - started)
                    next_table = now + args.status_every
                if start_requested.is_set():
                    start_requested.clear()
                    supervisor.start(wait=False)
                stop_requested.wait(0.2)
            print("mimir launch: stopping", flush=True)
            supervisor.stop()
            _print_table(supervisor, time.monotonic() - started)
            failed = [s.name for s in supervisor.status() if s.active_state == "failed"]
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if failed:
        print(f"mimir launch: failed units: {', '.join(failed)} (logs in {run_dir / 'logs'})", file=sys.stderr)
        return 1
    return 0


def _check_endpoints(env: Mapping[str, str]) -> None:
    """Before starting anything: an explicit TCP range is valid and free."""
    from runtime.transport import BASE_PORT_ENV, check_ports_free

    if env.get(BASE_PORT_ENV):
        port = env[BASE_PORT_ENV]
        if not (port.isdigit() and 1024 <= int(port) <= 65000):
            raise ValueError(f"{BASE_PORT_ENV}={port!r} must be a port number in 1024..65000")
        check_ports_free(int(port))


def _endpoints_line(env: Mapping[str, str], supervisor: Supervisor) -> str:
    """Where tools (`mimir stats`) connect: the unix directory, or the explicit TCP ports."""
    from runtime.transport import BASE_PORT_ENV, unix_dir_in

    if env.get(BASE_PORT_ENV):
        return f"loopback TCP from 127.0.0.1:{env[BASE_PORT_ENV]} (--base-port {env[BASE_PORT_ENV]})"
    where = unix_dir_in(supervisor.runtime_root)
    return f"unix sockets in {where} (mode 0700; tools: --unix-dir {where})"


def _print_table(supervisor: Supervisor, elapsed_s: float) -> None:
    print(f"--- t={elapsed_s:7.1f}s", flush=True)
    for line in supervisor.status_lines():
        print(line, flush=True)
